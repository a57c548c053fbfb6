//! The online learner's settings for `segactl rollout --learn DIR`: the `[learner]` section of
//! the rollout's config file and the `--learn-*` flags over it, recorded in the run's manifest.
//! Defaults are the paper's GRPO settings, which take minutes a step on a small CPU machine;
//! the flags let a user size a step to the hardware.

use std::path::PathBuf;

use clap::Args;
use sega_actors::inference::model::lora::LoraConfig;
use sega_actors::learner::actor::LearnerConfig;
use sega_actors::learner::evolve::GrpoConfig;
use sega_actors::learner::reward::RewardConfig;
use serde::{Deserialize, Serialize};

/// The hierarchical reward's variant (as `segactl train grpo --reward`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RewardKind {
    /// The paper's: exact or numeric text matching.
    #[default]
    Paper,
    /// The released code's: graded Levenshtein text matching.
    Released,
}

impl RewardKind {
    fn config(self) -> RewardConfig {
        match self {
            RewardKind::Paper => RewardConfig::paper(),
            RewardKind::Released => RewardConfig::released(),
        }
    }

    fn name(self) -> &'static str {
        match self {
            RewardKind::Paper => "paper",
            RewardKind::Released => "released",
        }
    }
}

/// The learner's settings, as the manifest records them (`settings.learner`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LearnerSettings {
    /// G: completions sampled per context.
    pub group_size: usize,
    /// Contexts per GRPO step (the global batch is contexts x G completions).
    pub contexts_per_step: usize,
    /// Longest sampled completion, in tokens.
    pub max_new_tokens: usize,
    pub lr: f64,
    /// The KL penalty's weight against π_ref (the policy's checkpoint).
    pub beta: f64,
    /// Sampling temperature of the G completions.
    pub temperature: f32,
    /// LoRA rank; alpha is twice it, as `segactl train` sets it.
    pub lora_rank: usize,
    /// GRPO steps per published adapter.
    pub publish_every: u64,
    /// Largest learner version − data version trained on; older data is dropped.
    pub max_staleness: u64,
    /// Contexts held waiting for a step at most; beyond it the oldest are dropped.
    pub max_pending: usize,
    pub seed: u64,
    pub reward: RewardKind,
}

impl Default for LearnerSettings {
    /// The paper's settings: `LearnerConfig::new`'s.
    fn default() -> LearnerSettings {
        let paper = LearnerConfig::new(PathBuf::new(), PathBuf::new());
        LearnerSettings {
            group_size: paper.grpo.group_size,
            contexts_per_step: paper.grpo.contexts_per_step,
            max_new_tokens: paper.grpo.max_new_tokens,
            lr: paper.grpo.lr,
            beta: paper.grpo.beta,
            temperature: paper.grpo.temperature,
            lora_rank: paper.lora.r,
            publish_every: paper.publish_every,
            max_staleness: paper.max_staleness,
            max_pending: paper.max_pending,
            seed: paper.grpo.seed,
            reward: RewardKind::Paper,
        }
    }
}

/// The online learner of `--learn DIR` (each overrides the same key of the config file's
/// `[learner]` section; defaults are the paper's).
#[derive(Debug, Default, Args)]
pub struct LearnerFlags {
    /// G: completions sampled per context, at least 2 [default: 16].
    #[arg(long)]
    pub learn_group_size: Option<usize>,
    /// Contexts (recorded steps) per GRPO step [default: 16].
    #[arg(long)]
    pub learn_contexts_per_step: Option<usize>,
    /// Longest completion the learner samples, in tokens [default: 1024].
    #[arg(long)]
    pub learn_max_new_tokens: Option<usize>,
    /// The learner's learning rate [default: 2e-5].
    #[arg(long)]
    pub learn_lr: Option<f64>,
    /// LoRA rank of the trained adapter (alpha = 2 x rank) [default: 32].
    #[arg(long)]
    pub learn_lora_rank: Option<usize>,
    /// GRPO steps per published adapter (policy version) [default: 1].
    #[arg(long)]
    pub learn_publish_every: Option<u64>,
    /// Largest learner version − data version trained on; staler data is dropped
    /// [default: 1].
    #[arg(long)]
    pub learn_max_staleness: Option<u64>,
}

impl LearnerFlags {
    /// The first flag given, for "needs --learn DIR".
    pub fn first_given(&self) -> Option<&'static str> {
        [
            ("--learn-group-size", self.learn_group_size.is_some()),
            (
                "--learn-contexts-per-step",
                self.learn_contexts_per_step.is_some(),
            ),
            (
                "--learn-max-new-tokens",
                self.learn_max_new_tokens.is_some(),
            ),
            ("--learn-lr", self.learn_lr.is_some()),
            ("--learn-lora-rank", self.learn_lora_rank.is_some()),
            ("--learn-publish-every", self.learn_publish_every.is_some()),
            ("--learn-max-staleness", self.learn_max_staleness.is_some()),
        ]
        .into_iter()
        .find_map(|(name, given)| given.then_some(name))
    }
}

impl LearnerSettings {
    /// Flags over what is already set.
    pub fn apply(&mut self, f: &LearnerFlags) {
        macro_rules! set {
            ($($flag:ident => $field:ident),*) => {
                $( if let Some(v) = f.$flag { self.$field = v; } )*
            };
        }
        set!(
            learn_group_size => group_size,
            learn_contexts_per_step => contexts_per_step,
            learn_max_new_tokens => max_new_tokens,
            learn_lr => lr,
            learn_lora_rank => lora_rank,
            learn_publish_every => publish_every,
            learn_max_staleness => max_staleness
        );
    }

    /// Each bound names the flag and the config key that set the value.
    pub fn validate(&self) -> anyhow::Result<()> {
        let check = |ok: bool, key: &str, rule: &str, value: String| {
            let name = match flag_of(key) {
                Some(flag) => format!("{flag} (learner.{key})"),
                None => format!("[learner] {key}"),
            };
            anyhow::ensure!(ok, "{name} {rule}, not {value}");
            Ok(())
        };
        check(
            self.group_size >= 2,
            "group_size",
            "must be at least 2 (GRPO's advantages compare completions within a group)",
            self.group_size.to_string(),
        )?;
        check(
            self.contexts_per_step >= 1,
            "contexts_per_step",
            "must be at least 1",
            self.contexts_per_step.to_string(),
        )?;
        check(
            self.max_new_tokens >= 1,
            "max_new_tokens",
            "must be at least 1",
            self.max_new_tokens.to_string(),
        )?;
        check(
            self.lr > 0.0 && self.lr.is_finite(),
            "lr",
            "must be a positive number",
            self.lr.to_string(),
        )?;
        check(
            self.beta >= 0.0 && self.beta.is_finite(),
            "beta",
            "must be a number at least 0",
            self.beta.to_string(),
        )?;
        check(
            self.temperature > 0.0 && self.temperature.is_finite(),
            "temperature",
            "must be above 0 (greedy completions of one context are all alike)",
            self.temperature.to_string(),
        )?;
        check(
            self.lora_rank >= 1,
            "lora_rank",
            "must be at least 1 (the learner publishes LoRA adapters)",
            self.lora_rank.to_string(),
        )?;
        check(
            self.publish_every >= 1,
            "publish_every",
            "must be at least 1",
            self.publish_every.to_string(),
        )?;
        check(
            self.max_pending >= self.contexts_per_step,
            "max_pending",
            "must hold at least one step's contexts (contexts_per_step)",
            self.max_pending.to_string(),
        )?;
        RewardConfig::validate(&self.reward.config())
            .map_err(|e| anyhow::anyhow!("[learner] reward {}: {}", self.reward.name(), e.0))?;
        Ok(())
    }

    /// The learner actor's configuration over the policy's checkpoint `model`.
    pub fn config(&self, model: PathBuf, out: PathBuf) -> LearnerConfig {
        let paper = LearnerConfig::new(model, out);
        LearnerConfig {
            lora: LoraConfig {
                r: self.lora_rank,
                lora_alpha: 2.0 * self.lora_rank as f64,
                ..paper.lora.clone()
            },
            grpo: GrpoConfig {
                lr: self.lr,
                beta: self.beta,
                group_size: self.group_size,
                contexts_per_step: self.contexts_per_step,
                max_new_tokens: self.max_new_tokens,
                temperature: self.temperature,
                reward: self.reward.config(),
                seed: self.seed,
                ..paper.grpo.clone()
            },
            publish_every: self.publish_every,
            max_staleness: self.max_staleness,
            max_pending: self.max_pending,
            ..paper
        }
    }

    /// For the startup line.
    pub fn describe(&self) -> String {
        format!(
            "G {}, {} context{}/step, ≤{} new tokens, lr {}, β {}, temperature {}, LoRA r{}, publish every \
             {} step{}, staleness ≤ {}, reward {}{}",
            self.group_size,
            self.contexts_per_step,
            if self.contexts_per_step == 1 { "" } else { "s" },
            self.max_new_tokens,
            self.lr,
            self.beta,
            self.temperature,
            self.lora_rank,
            self.publish_every,
            if self.publish_every == 1 { "" } else { "s" },
            self.max_staleness,
            self.reward.name(),
            if *self == LearnerSettings::default() {
                "; the paper's settings"
            } else {
                ""
            }
        )
    }
}

/// The flag that sets config key `key`, where there is one.
fn flag_of(key: &str) -> Option<&'static str> {
    Some(match key {
        "group_size" => "--learn-group-size",
        "contexts_per_step" => "--learn-contexts-per-step",
        "max_new_tokens" => "--learn-max-new-tokens",
        "lr" => "--learn-lr",
        "lora_rank" => "--learn-lora-rank",
        "publish_every" => "--learn-publish-every",
        "max_staleness" => "--learn-max-staleness",
        _ => return None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_the_learner_actors_paper_settings() {
        let s = LearnerSettings::default();
        s.validate().unwrap();
        let ours = s.config("m".into(), "o".into());
        let paper = LearnerConfig::new("m".into(), "o".into());
        assert_eq!(format!("{ours:?}"), format!("{paper:?}"));
        assert_eq!((s.group_size, s.lora_rank, s.lr), (16, 32, 2e-5));
    }

    #[test]
    fn flags_override_and_bad_values_name_their_flag() {
        let mut s = LearnerSettings::default();
        s.apply(&LearnerFlags {
            learn_group_size: Some(2),
            learn_lora_rank: Some(4),
            ..LearnerFlags::default()
        });
        let cfg = s.config("m".into(), "o".into());
        assert_eq!((cfg.grpo.group_size, cfg.lora.r), (2, 4));
        assert_eq!(cfg.lora.lora_alpha, 8.0);
        assert_eq!(cfg.grpo.contexts_per_step, 16);
        s.group_size = 1;
        let e = s.validate().unwrap_err().to_string();
        assert!(e.contains("--learn-group-size (learner.group_size)"), "{e}");
        s.group_size = 2;
        s.temperature = 0.0;
        let e = s.validate().unwrap_err().to_string();
        assert!(e.starts_with("[learner] temperature"), "{e}");
    }

    #[test]
    fn a_config_section_parses_strictly() {
        let s: LearnerSettings = toml::from_str("group_size = 4\nreward = \"released\"\n").unwrap();
        assert_eq!((s.group_size, s.reward), (4, RewardKind::Released));
        assert!(toml::from_str::<LearnerSettings>("group = 4").is_err());
        assert!(toml::from_str::<LearnerSettings>("reward = \"best\"").is_err());
    }
}
