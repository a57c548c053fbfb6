//! A campaign's phases, where each writes, and the `segactl` command line that runs it.
//!
//! Every phase is one child `segactl` process (the same binary): a rollout, a dataset build, a
//! training stage or an evaluation, each resumable on its own (`rollout --resume`, `train`
//! from its newest checkpoint, `data build` and `model init` renaming a finished directory into
//! place, `eval` played again from scratch). A phase is done when its marker
//! (`<phase>.done.json`) is: the marker is written, fsynced and renamed after the child exits
//! 0, so a campaign killed at any point finds every phase either marked or to be (re)run.

use std::ffi::OsString;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::scenario::{Base, MemoryScope, RoundSettings, RunScope, Scenario, Variant};
use crate::commands::learner::{LearnerSettings, RewardKind};

/// What a round does, in order.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Phase {
    /// The base model (`segactl model init`), once per campaign.
    Init,
    Rollout,
    Data,
    Sft,
    Grpo,
    /// A LoRA stage's adapter folded into the round's model (`segactl model merge`).
    Merge,
    Eval,
}

impl Phase {
    pub const ROUND: [Phase; 5] = [
        Phase::Rollout,
        Phase::Data,
        Phase::Sft,
        Phase::Grpo,
        Phase::Eval,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            Phase::Init => "init",
            Phase::Rollout => "rollout",
            Phase::Data => "data",
            Phase::Sft => "sft",
            Phase::Grpo => "grpo",
            Phase::Merge => "merge",
            Phase::Eval => "eval",
        }
    }
}

/// A finished phase, as its marker records it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Marker {
    pub phase: Phase,
    pub variant: String,
    pub round: u32,
    /// Wall-clock seconds of the phase's last (completing) attempt.
    pub wall_s: f64,
    /// The model a later phase starts from, where this phase made one.
    pub model: Option<PathBuf>,
    /// What the phase produced (episodes, rows, losses, success rates).
    pub summary: serde_json::Value,
}

/// Paths of one campaign directory.
#[derive(Clone, Debug)]
pub struct Layout {
    pub root: PathBuf,
}

impl Layout {
    /// The resolved scenario the directory was started with.
    pub fn scenario(&self) -> PathBuf {
        self.root.join("campaign.json")
    }

    /// The prompt template file every phase reads.
    pub fn prompt(&self) -> PathBuf {
        self.root.join("prompt.json")
    }

    /// Round 0 (the base model and its evaluation) is shared by every variant.
    pub fn round(&self, variant: &str, round: u32) -> PathBuf {
        if round == 0 {
            self.root.join("base")
        } else {
            self.root.join(variant).join(format!("round-{round}"))
        }
    }

    pub fn marker(&self, variant: &str, round: u32, phase: Phase) -> PathBuf {
        self.round(variant, round)
            .join(format!("{}.done.json", phase.as_str()))
    }

    pub fn memory(&self, variant: &str, round: u32, scope: MemoryScope) -> PathBuf {
        match scope {
            MemoryScope::Carry => self.root.join(variant).join("memory"),
            MemoryScope::Round => self.round(variant, round).join("memory"),
        }
    }

    /// The run directory of a round's rollout. Its name is the run id, which qualifies
    /// episode ids in the memory: each round's differs, so a carried memory keeps every
    /// round's experiences (one id for all rounds made the Memory skip later rounds' as held).
    pub fn rollout(&self, variant: &str, round: u32) -> PathBuf {
        self.round(variant, round).join(rollout_id(round))
    }

    /// The run directory of an online Stage II's rollout (its own run id, as for
    /// [`Layout::rollout`]: the memory it grows is the campaign's).
    pub fn grpo_rollout(&self, variant: &str, round: u32) -> PathBuf {
        self.round(variant, round)
            .join(format!("grpo-{}", rollout_id(round)))
    }

    pub fn base_model(&self, scenario: &Scenario) -> PathBuf {
        match &scenario.base {
            Base::Init(_) => self.round("", 0).join("model"),
            Base::Checkpoint(p) => p.clone(),
        }
    }

    pub fn results_csv(&self) -> PathBuf {
        self.root.join("results.csv")
    }
}

/// A round's rollout run id (and directory name).
pub fn rollout_id(round: u32) -> String {
    format!("rollout-r{round}")
}

/// Reads a phase's marker, if it was written.
pub fn read_marker(path: &Path) -> anyhow::Result<Option<Marker>> {
    match std::fs::read_to_string(path) {
        Ok(text) => serde_json::from_str(&text)
            .map(Some)
            .map_err(|e| anyhow::anyhow!("marker {} is damaged: {e}", path.display())),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(anyhow::anyhow!("reading marker {}: {e}", path.display())),
    }
}

/// Writes `marker` so that it is either absent or whole: a temporary file, fsynced, renamed,
/// and the directory fsynced.
pub fn write_marker(path: &Path, marker: &Marker) -> anyhow::Result<()> {
    use std::io::Write as _;
    let dir = path.parent().expect("a marker has a directory");
    std::fs::create_dir_all(dir)?;
    let tmp = path.with_extension("tmp");
    let mut f = std::fs::File::create(&tmp)?;
    f.write_all(serde_json::to_string_pretty(marker)?.as_bytes())?;
    f.write_all(b"\n")?;
    f.sync_all()?;
    std::fs::rename(&tmp, path)?;
    std::fs::File::open(dir)?.sync_all()?;
    Ok(())
}

/// What a phase's command needs to know besides the scenario.
pub struct Ctx<'a> {
    pub scenario: &'a Scenario,
    pub layout: &'a Layout,
    pub variant: &'a Variant,
    pub round: u32,
    pub settings: RoundSettings,
    /// The model this phase starts from.
    pub model: PathBuf,
    /// Pass `--quiet` to rollouts (no progress bars).
    pub quiet: bool,
}

fn os(args: &[String]) -> Vec<OsString> {
    args.iter().map(OsString::from).collect()
}

fn path(p: &Path) -> String {
    p.display().to_string()
}

impl Ctx<'_> {
    fn dir(&self) -> PathBuf {
        self.layout.round(&self.variant.name, self.round)
    }

    fn screen(&self) -> Vec<String> {
        let s = &self.scenario.screen;
        vec![
            "--width".into(),
            s.width.to_string(),
            "--height".into(),
            s.height.to_string(),
        ]
    }

    /// The policy flags shared by rollout and evaluation.
    fn model_flags(&self, max_new_tokens: usize) -> Vec<String> {
        let mut a = self.image_flag();
        a.extend([
            "--policy".into(),
            "model".into(),
            "--model".into(),
            path(&self.model),
            "--prompt-template".into(),
            path(&self.layout.prompt()),
            "--max-new-tokens".into(),
            max_new_tokens.to_string(),
            "--device".into(),
            self.scenario.device.to_string(),
        ]);
        a
    }

    fn image_flag(&self) -> Vec<String> {
        if self.scenario.image {
            Vec::new()
        } else {
            vec!["--no-image".into()]
        }
    }

    /// `segactl rollout` for this round, or `--resume` of its run directory when a killed
    /// attempt left one with a manifest.
    pub fn rollout(&self) -> Vec<OsString> {
        self.play(
            &self.layout.rollout(&self.variant.name, self.round),
            Vec::new(),
        )
    }

    /// Stage II online: the round's tasks played again by the SFT model (`self.model`) with
    /// the learner beside the rollout (`--learn`, into the round's `grpo/`), its settings in
    /// `config` (the text of [`Ctx::online_learner`]); or `--resume` of that run.
    pub fn grpo_online(&self, config: &Path) -> Vec<OsString> {
        let learn = self.dir().join(Phase::Grpo.as_str());
        self.play(
            &self.layout.grpo_rollout(&self.variant.name, self.round),
            vec![
                "--config".into(),
                path(config),
                "--learn".into(),
                path(&learn),
            ],
        )
    }

    /// `[learner]` of the online stage's rollout config: the scenario's `[grpo]` settings.
    pub fn online_learner(&self) -> String {
        #[derive(Serialize)]
        struct File {
            learner: LearnerSettings,
        }
        let g = &self.settings.grpo;
        let learner = LearnerSettings {
            group_size: g.group_size,
            contexts_per_step: g.contexts_per_step,
            max_new_tokens: g.max_new_tokens,
            lr: g.lr,
            beta: g.beta,
            temperature: g.temperature,
            lora_rank: g.lora_rank,
            seed: self.scenario.seed ^ u64::from(self.round),
            reward: match g.reward.as_str() {
                "released" => RewardKind::Released,
                _ => RewardKind::Paper,
            },
            ..LearnerSettings::default()
        };
        toml::to_string(&File { learner }).expect("learner settings serialise to TOML")
    }

    /// A rollout of the round's tasks by `self.model` into `run` (its parent is `--out`, its
    /// name the run id), with `extra` flags; `--resume` where a killed attempt left a manifest.
    fn play(&self, run: &Path, extra: Vec<String>) -> Vec<OsString> {
        let mut a: Vec<String> = vec!["rollout".into(), "--metrics-addr".into(), "off".into()];
        if self.quiet {
            a.push("--quiet".into());
        }
        if run.join("manifest.json").is_file() {
            a.extend(["--resume".into(), path(run)]);
            return os(&a);
        }
        let r = &self.settings.rollout;
        let memory = if r.ttme {
            path(&self.layout.memory(&self.variant.name, self.round, r.memory))
        } else {
            "off".into()
        };
        let (out, id) = (
            run.parent().unwrap_or(run),
            run.file_name().unwrap_or_default(),
        );
        a.extend(self.model_flags(r.max_new_tokens));
        a.extend([
            "--out".into(),
            path(out),
            "--run-id".into(),
            id.to_string_lossy().into_owned(),
            "--seed".into(),
            self.scenario.seed.to_string(),
            "--per-template".into(),
            r.per_template.to_string(),
            "--group-size".into(),
            r.group_size.to_string(),
            "--workers".into(),
            r.workers.to_string(),
            "--max-steps".into(),
            r.max_steps.to_string(),
            "--temperature".into(),
            r.temperature.to_string(),
            "--memory".into(),
            memory,
        ]);
        if !r.tasks.is_empty() {
            a.extend(["--tasks".into(), r.tasks.join(",")]);
        }
        a.extend(self.screen());
        a.extend(extra);
        os(&a)
    }

    /// The rollouts a round's dataset draws from.
    pub fn data_runs(&self) -> Vec<PathBuf> {
        match self.settings.data.runs {
            RunScope::Round => vec![self.layout.rollout(&self.variant.name, self.round)],
            RunScope::All => (1..=self.round)
                .map(|r| self.layout.rollout(&self.variant.name, r))
                .collect(),
        }
    }

    /// `segactl data build` into the round's `data/`.
    pub fn data(&self) -> Vec<OsString> {
        let d = &self.settings.data;
        let mut a: Vec<String> = vec!["data".into(), "build".into()];
        for run in self.data_runs() {
            a.extend(["--run".into(), path(&run)]);
        }
        a.extend([
            "--out".into(),
            path(&self.dir().join("data")),
            "--ground".into(),
            d.ground.to_string(),
            "--evolve".into(),
            d.evolve.to_string(),
            "--grounding-share".into(),
            d.grounding_share.to_string(),
            "--per-screen".into(),
            d.per_screen.to_string(),
            "--seed".into(),
            (self.scenario.seed ^ u64::from(self.round)).to_string(),
        ]);
        if !self.settings.goal_shift.enabled {
            a.push("--no-gs".into());
        }
        let r = &self.settings.rollout;
        if d.recall && r.ttme {
            let memory = self.layout.memory(&self.variant.name, self.round, r.memory);
            a.extend(["--memory".into(), path(&memory)]);
        }
        a.extend(self.screen());
        os(&a)
    }

    fn train_common(
        &self,
        stage: &str,
        steps: u64,
        lr: f64,
        batch: usize,
        rank: usize,
        every: u64,
    ) -> Vec<String> {
        vec![
            "train".into(),
            stage.into(),
            "--model".into(),
            path(&self.model),
            "--data".into(),
            path(&self.dir().join("data")),
            "--out".into(),
            path(&self.dir().join(stage)),
            "--steps".into(),
            steps.to_string(),
            "--lr".into(),
            lr.to_string(),
            "--global-batch".into(),
            batch.to_string(),
            "--lora-rank".into(),
            rank.to_string(),
            "--checkpoint-every".into(),
            every.to_string(),
            "--seed".into(),
            (self.scenario.seed ^ u64::from(self.round)).to_string(),
            "--template".into(),
            path(&self.layout.prompt()),
            "--metrics-addr".into(),
            "off".into(),
            "--device".into(),
            self.scenario.device.to_string(),
        ]
        .into_iter()
        .chain(self.image_flag())
        .collect()
    }

    /// `segactl train sft` on the round's data; it resumes from its newest checkpoint.
    pub fn sft(&self) -> Vec<OsString> {
        let s = &self.settings.sft;
        let mut a = self.train_common(
            "sft",
            s.steps,
            s.lr,
            s.global_batch,
            s.lora_rank,
            s.checkpoint_every,
        );
        a.extend([
            "--micro-batch".into(),
            s.micro_batch.to_string(),
            "--warmup-steps".into(),
            s.warmup_steps.to_string(),
            "--lr-decay".into(),
            s.lr_decay.as_str().into(),
            "--lr-min-ratio".into(),
            s.lr_min_ratio.to_string(),
        ]);
        os(&a)
    }

    /// `segactl train grpo` on the round's data, from the SFT model.
    pub fn grpo(&self) -> Vec<OsString> {
        let g = &self.settings.grpo;
        let mut a = self.train_common(
            "grpo",
            g.steps,
            g.lr,
            g.contexts_per_step,
            g.lora_rank,
            g.checkpoint_every,
        );
        a.extend([
            "--group-size".into(),
            g.group_size.to_string(),
            "--max-new-tokens".into(),
            g.max_new_tokens.to_string(),
            "--temperature".into(),
            g.temperature.to_string(),
            "--beta".into(),
            g.beta.to_string(),
            "--reward".into(),
            g.reward.clone(),
        ]);
        os(&a)
    }

    /// `segactl eval --suite sim` of the model on the held-out suite (greedy), written afresh
    /// into `out`.
    pub fn eval(&self, out: &Path) -> Vec<OsString> {
        let e = &self.settings.eval;
        let mut a: Vec<String> = vec!["eval".into(), "--suite".into(), "sim".into()];
        a.extend(self.model_flags(e.max_new_tokens));
        a.extend([
            "--out".into(),
            path(out),
            "--seed".into(),
            e.seed.to_string(),
            "--per-template".into(),
            e.per_template.to_string(),
            "--workers".into(),
            e.workers.to_string(),
        ]);
        if !e.tasks.is_empty() {
            a.extend(["--tasks".into(), e.tasks.join(",")]);
        }
        for r in 1..=self.round {
            a.extend([
                "--train-runs".into(),
                path(&self.layout.rollout(&self.variant.name, r)),
            ]);
        }
        a.extend(self.screen());
        os(&a)
    }

    /// `segactl eval --bench B --data D` of the model (offline, teacher-forced).
    pub fn offline_eval(&self, bench: &str, data: &Path, out: &Path) -> Vec<OsString> {
        let mut a: Vec<String> = vec![
            "eval".into(),
            "--bench".into(),
            bench.into(),
            "--data".into(),
            path(data),
            "--out".into(),
            path(out),
        ];
        a.extend(self.model_flags(self.settings.eval.max_new_tokens));
        os(&a)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn flag(args: &[OsString], name: &str) -> String {
        let i = args.iter().position(|a| a == name).expect("flag present");
        args[i + 1].to_string_lossy().into_owned()
    }

    /// Round `round` of the full variant, from the model at `/model`.
    fn ctx<'a>(
        scenario: &'a Scenario,
        layout: &'a Layout,
        full: &'a Variant,
        round: u32,
    ) -> Ctx<'a> {
        Ctx {
            scenario,
            layout,
            variant: full,
            round,
            settings: full.round(scenario, round),
            model: PathBuf::from("/model"),
            quiet: true,
        }
    }

    /// The memory qualifies episode ids by the run directory's name: rounds sharing a carried
    /// memory must not share it, or the later rounds' experiences are skipped as held.
    #[test]
    fn rounds_carrying_one_memory_roll_out_under_run_ids_of_their_own() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios");
        let scenario = Scenario::load(&dir.join("cpu.toml")).unwrap();
        let layout = Layout {
            root: PathBuf::from("/campaign"),
        };
        let full = Variant::full();
        let args = |round: u32| {
            let run = layout.rollout(&full.name, round);
            (ctx(&scenario, &layout, &full, round).rollout(), run)
        };
        let (one, run_one) = args(1);
        let (two, run_two) = args(2);
        assert_eq!(
            flag(&one, "--memory"),
            flag(&two, "--memory"),
            "memory carried"
        );
        for (a, run) in [(&one, &run_one), (&two, &run_two)] {
            assert_eq!(Path::new(&flag(a, "--out")).join(flag(a, "--run-id")), *run);
        }
        assert_ne!(run_one.file_name(), run_two.file_name());
        // With `recall`, the round's dataset recalls C^sem / C^exp from the memory its rollout
        // grew; cpu.toml turns it off (its SFT budget).
        let data = ctx(&scenario, &layout, &full, 2).data();
        assert!(!data.iter().any(|a| a == "--memory"), "{data:?}");
        let mut on = scenario.clone();
        for r in &mut on.rounds {
            r.data.recall = true;
        }
        let data = ctx(&on, &layout, &full, 2).data();
        assert_eq!(flag(&data, "--memory"), flag(&two, "--memory"));
    }

    /// The scenario's learning-rate schedule reaches `segactl train sft`, a round's override
    /// included.
    #[test]
    fn the_sft_schedule_of_each_round_reaches_the_trainer() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios");
        let mut scenario = Scenario::load(&dir.join("smoke.toml")).unwrap();
        scenario.rounds[0].sft.warmup_steps = 7;
        scenario.rounds[0].sft.lr_decay = sega_actors::learner::schedule::LrDecay::Cosine;
        let layout = Layout {
            root: PathBuf::from("/campaign"),
        };
        let full = Variant::full();
        let args = |round: u32| ctx(&scenario, &layout, &full, round).sft();
        let (one, two) = (args(1), args(2));
        assert_eq!(flag(&one, "--warmup-steps"), "7");
        assert_eq!(flag(&one, "--lr-decay"), "cosine");
        assert_eq!(flag(&one, "--lr-min-ratio"), "0.1");
        assert_eq!(flag(&two, "--warmup-steps"), "0");
        assert_eq!(flag(&two, "--lr-decay"), "constant");
    }

    /// Online Stage II plays the round's tasks again with the SFT model and the learner beside
    /// it, the learner's settings being the scenario's `[grpo]`; a killed attempt resumes.
    #[test]
    fn an_online_stage_two_rolls_out_the_sft_model_with_the_learner_beside_it() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios");
        let mut scenario = Scenario::load(&dir.join("smoke.toml")).unwrap();
        scenario.rounds[0].grpo.mode = super::super::scenario::GrpoMode::Online;
        let root = std::env::temp_dir().join(format!("segactl-online-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let layout = Layout { root: root.clone() };
        let full = Variant::full();
        let ctx = Ctx {
            scenario: &scenario,
            layout: &layout,
            variant: &full,
            round: 1,
            settings: full.round(&scenario, 1),
            model: PathBuf::from("/sft-model"),
            quiet: true,
        };
        let config = root.join("grpo.toml");
        let args = ctx.grpo_online(&config);
        let run = layout.grpo_rollout("full", 1);
        assert_eq!(flag(&args, "--model"), "/sft-model");
        assert_eq!(flag(&args, "--config"), config.display().to_string());
        assert_eq!(
            PathBuf::from(flag(&args, "--learn")),
            layout.round("full", 1).join("grpo")
        );
        assert_eq!(
            Path::new(&flag(&args, "--out")).join(flag(&args, "--run-id")),
            run
        );
        assert_ne!(run, layout.rollout("full", 1), "a run id of its own");
        let text = ctx.online_learner();
        let learner: LearnerSettings = toml::from_str::<toml::Table>(&text).unwrap()["learner"]
            .clone()
            .try_into()
            .unwrap();
        let g = &ctx.settings.grpo;
        assert_eq!(
            (
                learner.group_size,
                learner.contexts_per_step,
                learner.lora_rank
            ),
            (g.group_size, g.contexts_per_step, g.lora_rank)
        );
        assert_eq!((learner.lr, learner.beta), (g.lr, g.beta));
        learner.validate().unwrap();
        std::fs::create_dir_all(&run).unwrap();
        std::fs::write(run.join("manifest.json"), "{}").unwrap();
        let again = ctx.grpo_online(&config);
        assert_eq!(flag(&again, "--resume"), run.display().to_string());
        assert!(
            !again.iter().any(|a| a == "--learn"),
            "the manifest keeps it"
        );
        std::fs::remove_dir_all(&root).unwrap();
    }
}
