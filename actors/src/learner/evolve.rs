//! Stage II, self-evolution GRPO (§4.2), on a fixed set of contexts D_evolve: each step takes
//! the next contexts, samples G completions of each from π_old (the current weights, one
//! batched generation), scores them with the hierarchical reward, and takes one AdamW step on
//! the token-level clipped objective ([`super::grpo`]) with ε_cur from the cosine schedule at
//! this step. π_ref is the checkpoint the run started from, frozen.
//!
//! Like SFT, every draw is derived from (seed, step): contexts, sampling seeds and dropout, so a
//! resumed run repeats the uninterrupted one.

use std::time::Instant;

use candle_core::DType;
use candle_nn::ParamsAdamW;
use serde::{Deserialize, Serialize};

use super::dataset::Example;
use super::grpo::{group_advantages, group_loss, ClipRange, Completion, LossStats};
use super::optim::{accumulate, AdamW};
use super::policy::TrainPolicy;
use super::reward::{reward_on, Reference, RewardBreakdown, RewardConfig};
use super::schedule::CosineSchedule;
use super::LearnerError;
use crate::inference::model::config::Config;
use crate::inference::model::sampling::SamplingParams;
use crate::inference::model::train::{completion_logprobs, Scored};
use crate::inference::model::vlm::{Prompt, Qwen25Vl};
use crate::inference::model::weights::var_builder;
use crate::inference::model::Kernels;
use crate::task::splitmix64;

/// Stage II settings. Defaults: the paper's lr 2e-5, G 16 and global batch 256 completions
/// (16 contexts x 16); β 0.001, ε 0.2, ε_init 0.3, ε_end 0.2 from the released code, since the
/// paper gives no values.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GrpoConfig {
    pub lr: f64,
    pub group_size: usize,
    /// Contexts per optimizer step (global batch = contexts x G completions).
    pub contexts_per_step: usize,
    pub beta: f64,
    /// ε of the lower bound 1 − ε.
    pub eps_low: f64,
    /// ε_cur of the upper bound, over `schedule.total_steps` optimizer steps.
    pub schedule: CosineSchedule,
    pub max_new_tokens: usize,
    pub temperature: f32,
    pub reward: RewardConfig,
    pub seed: u64,
    /// Completions per training forward: a larger group is split and its gradients summed
    /// (the token-level normalisation stays over the whole group). With the paper's prompt,
    /// 16 completions in one forward outgrow a 24 GB CPU machine even for sega-tiny.
    #[serde(default = "default_micro_batch")]
    pub micro_batch: usize,
}

fn default_micro_batch() -> usize {
    16
}

impl Default for GrpoConfig {
    fn default() -> Self {
        GrpoConfig {
            lr: 2e-5,
            group_size: 16,
            contexts_per_step: 16,
            beta: 0.001,
            eps_low: 0.2,
            schedule: CosineSchedule::released(1000),
            max_new_tokens: 1024,
            temperature: 1.0,
            reward: RewardConfig::paper(),
            seed: 0,
            micro_batch: default_micro_batch(),
        }
    }
}

/// One sampled completion: its tokens, log π_old per token, and its reward.
/// What a GRPO step's micro-batches add up: the trained variables, their summed gradients and
/// the loss statistics.
struct Accumulated {
    vars: Vec<candle_core::Var>,
    grads: Option<candle_core::backprop::GradStore>,
    stats: LossStats,
}

/// How a part's −J enters the step's loss: over the groups with signal, and by its share of
/// its group's tokens where the group was split.
#[derive(Clone, Copy)]
struct Weight {
    signal: usize,
    group_tokens: usize,
    whole: bool,
}

pub type Sampled = (Vec<u32>, Vec<f32>, RewardBreakdown);

/// Mean and standard deviation of one reward component over a step's completions.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct MeanStd {
    pub mean: f64,
    pub std: f64,
}

impl MeanStd {
    fn of(xs: &[f64]) -> MeanStd {
        let n = xs.len().max(1) as f64;
        let mean = xs.iter().sum::<f64>() / n;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n;
        MeanStd {
            mean,
            std: var.sqrt(),
        }
    }
}

/// What one GRPO step did.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GrpoStep {
    pub step: u64,
    pub eps_cur: f64,
    pub loss: f64,
    pub reward: MeanStd,
    pub format: MeanStd,
    pub type_match: MeanStd,
    pub param: MeanStd,
    pub groups: usize,
    pub zero_spread_groups: usize,
    pub kl_mean: f64,
    pub clip_low: f64,
    pub clip_high: f64,
    pub completion_tokens: usize,
    pub sample_s: f64,
    pub update_s: f64,
}

/// The Stage II loop.
pub struct GrpoTrainer {
    pub policy: TrainPolicy,
    reference: Qwen25Vl,
    pub opt: AdamW,
    pub cfg: GrpoConfig,
    /// Each context's prompt, reference, and the screen its label-grounded taps resolve
    /// against ([`PromptTemplate::label_screen`](crate::prompt::PromptTemplate::label_screen)).
    contexts: Vec<(Prompt, Reference, Option<String>)>,
    pub step: u64,
}

impl GrpoTrainer {
    /// `examples` give the contexts (their targets are unused: the reward judges against the
    /// reference).
    pub fn new(
        policy: TrainPolicy,
        examples: &[Example],
        cfg: GrpoConfig,
    ) -> Result<GrpoTrainer, LearnerError> {
        if examples.is_empty() {
            return Err(LearnerError::data(
                "GRPO config".into(),
                "D_evolve has no contexts".into(),
            ));
        }
        let mut t = GrpoTrainer::online(policy, cfg)?;
        t.contexts = examples
            .iter()
            .map(|e| {
                let screen = t.policy.prompts.template.label_screen(&e.context);
                Ok((
                    t.policy.encode_example(e)?,
                    e.reference.clone(),
                    screen.map(str::to_string),
                ))
            })
            .collect::<Result<Vec<_>, LearnerError>>()?;
        Ok(t)
    }

    /// A trainer without a fixed D_evolve: its caller samples the completions elsewhere (the
    /// Learner actor, from the model server) and calls [`GrpoTrainer::update_prompts`].
    pub fn online(policy: TrainPolicy, mut cfg: GrpoConfig) -> Result<GrpoTrainer, LearnerError> {
        cfg.reward.format = cfg
            .reward
            .format
            .for_output(policy.prompts.template.output());
        cfg.reward
            .validate()
            .map_err(|e| LearnerError::data_from("GRPO config".into(), e))?;
        if cfg.group_size < 2 || cfg.contexts_per_step == 0 {
            return Err(LearnerError::data(
                "GRPO config".into(),
                "needs `group_size` >= 2 and `contexts_per_step` >= 1".into(),
            ));
        }
        let op = "load the reference policy";
        let config =
            Config::from_file(&policy.dir.join("config.json")).map_err(LearnerError::model(op))?;
        let vb = var_builder(&policy.dir, DType::F32, policy.device())
            .map_err(LearnerError::model(op))?;
        let reference = Qwen25Vl::new(&config, vb).map_err(LearnerError::model(op))?;
        let opt = AdamW::new(
            policy.vars().to_vec(),
            ParamsAdamW {
                lr: cfg.lr,
                weight_decay: 0.0,
                ..ParamsAdamW::default()
            },
        )
        .map_err(LearnerError::candle("create the optimizer"))?;
        Ok(GrpoTrainer {
            policy,
            reference,
            opt,
            cfg,
            contexts: Vec::new(),
            step: 0,
        })
    }

    /// Contexts in D_evolve.
    pub fn len(&self) -> usize {
        self.contexts.len()
    }

    pub fn is_empty(&self) -> bool {
        self.contexts.is_empty()
    }

    /// The context indices of `step` (cycling through D_evolve in order).
    pub fn step_contexts(&self, step: u64) -> Vec<usize> {
        let n = self.contexts.len();
        (0..self.cfg.contexts_per_step)
            .map(|j| (step as usize * self.cfg.contexts_per_step + j) % n)
            .collect()
    }

    /// Samples G completions for each of `contexts` and scores them; returns, per context,
    /// (tokens, old log-probs, reward breakdowns).
    pub fn sample(&self, contexts: &[usize], step: u64) -> Result<Vec<Vec<Sampled>>, LearnerError> {
        let g = self.cfg.group_size;
        let mut prompts = Vec::new();
        let mut sampling = Vec::new();
        for (ci, &c) in contexts.iter().enumerate() {
            for i in 0..g {
                prompts.push(self.contexts[c].0.clone());
                sampling.push(SamplingParams {
                    temperature: self.cfg.temperature,
                    top_p: 1.0,
                    top_k: 0,
                    seed: self.sampling_seed(step, ci * g + i),
                });
            }
        }
        let gens = self
            .policy
            .generate(&prompts, &sampling, self.cfg.max_new_tokens)?;
        let mut out: Vec<Vec<_>> = vec![Vec::with_capacity(g); contexts.len()];
        for (k, gen) in gens.into_iter().enumerate() {
            let c = contexts[k / g];
            let text = self.policy.decode(&gen.tokens);
            let (_, reference, screen) = &self.contexts[c];
            let r = reward_on(&self.cfg.reward, &text, reference, screen.as_deref());
            out[k / g].push((gen.tokens, gen.logprobs, r));
        }
        Ok(out)
    }

    /// Mean total reward of greedy answers on `contexts` (a learning curve's y axis).
    pub fn greedy_reward(&self, contexts: &[usize]) -> Result<f64, LearnerError> {
        let prompts: Vec<Prompt> = contexts
            .iter()
            .map(|&c| self.contexts[c].0.clone())
            .collect();
        let sampling = vec![SamplingParams::greedy(); prompts.len()];
        let gens = self
            .policy
            .generate(&prompts, &sampling, self.cfg.max_new_tokens)?;
        let total: f64 = gens
            .iter()
            .zip(contexts)
            .map(|(g, &c)| {
                let (_, reference, screen) = &self.contexts[c];
                let text = self.policy.decode(&g.tokens);
                reward_on(&self.cfg.reward, &text, reference, screen.as_deref()).total
            })
            .sum();
        Ok(total / contexts.len().max(1) as f64)
    }

    /// One GRPO step: sample the step's contexts, then [`GrpoTrainer::update`].
    pub fn train_step(&mut self) -> Result<GrpoStep, LearnerError> {
        let contexts = self.step_contexts(self.step);
        let t0 = Instant::now();
        let groups = self.sample(&contexts, self.step)?;
        let sample_s = t0.elapsed().as_secs_f64();
        let mut s = self.update(&contexts, &groups)?;
        s.sample_s = sample_s;
        Ok(s)
    }

    /// The sampling seed of completion `k` (context-major) of `step`.
    pub fn sampling_seed(&self, step: u64, k: usize) -> u64 {
        splitmix64(self.cfg.seed ^ splitmix64(step) ^ (k as u64) << 20)
    }

    /// The update half of a step on completions already sampled (and scored) for `contexts`
    /// of D_evolve.
    pub fn update(
        &mut self,
        contexts: &[usize],
        groups: &[Vec<Sampled>],
    ) -> Result<GrpoStep, LearnerError> {
        let prompts: Vec<Prompt> = contexts
            .iter()
            .map(|&c| self.contexts[c].0.clone())
            .collect();
        self.update_prompts(&prompts, groups)
    }

    /// The update half of a step on completions already sampled (and scored), one group per
    /// prompt: advantages per group, the clipped objective with ε_cur of this step, one AdamW
    /// step.
    pub fn update_prompts(
        &mut self,
        prompts: &[Prompt],
        groups: &[Vec<Sampled>],
    ) -> Result<GrpoStep, LearnerError> {
        if prompts.len() != groups.len() {
            return Err(LearnerError::data(
                "GRPO update".into(),
                format!("{} prompts for {} groups", prompts.len(), groups.len()),
            ));
        }
        let step = self.step;
        let sample_s = 0.0;
        let t1 = Instant::now();
        let eps_cur = self.cfg.schedule.at(step);
        let clip = ClipRange {
            low: self.cfg.eps_low,
            high: eps_cur,
        };
        let all: Vec<&RewardBreakdown> = groups.iter().flatten().map(|c| &c.2).collect();
        let comp = |f: fn(&RewardBreakdown) -> f64| {
            MeanStd::of(&all.iter().map(|r| f(r)).collect::<Vec<_>>())
        };
        let advs: Vec<_> = groups
            .iter()
            .map(|g| group_advantages(&g.iter().map(|c| c.2.total).collect::<Vec<_>>()))
            .collect();
        let signal = advs.iter().filter(|a| !a.zero_spread).count();
        let mut acc = Accumulated {
            vars: self.policy.vars().iter().map(|(_, v)| v.clone()).collect(),
            grads: None,
            stats: LossStats::default(),
        };
        self.policy
            .set_dropout(Some(splitmix64(self.cfg.seed ^ 0xd20 ^ step)));
        let mut loss_sum = 0.0;
        let micro = self.cfg.micro_batch.max(1);
        for ((group, adv), prompt) in groups.iter().zip(&advs).zip(prompts) {
            if adv.zero_spread {
                continue;
            }
            // A group too large for one forward is split; each part's −J is over its own
            // tokens, so it is reweighted by its share of the group's Σ|y_i| (the sum of the
            // parts' gradients is then the whole group's).
            let group_tokens: usize = group.iter().map(|c| c.0.len()).sum();
            for (k, part) in group.chunks(micro).enumerate() {
                let advantages = &adv.advantages[k * micro..k * micro + part.len()];
                let weight = Weight {
                    signal,
                    group_tokens,
                    whole: part.len() == group.len(),
                };
                loss_sum += self.backward_part(prompt, part, advantages, clip, weight, &mut acc)?;
            }
        }
        let Accumulated { grads, stats, .. } = acc;
        if let Some(grads) = grads {
            self.opt
                .step(&grads)
                .map_err(LearnerError::candle("GRPO optimizer step"))?;
        }
        self.policy.set_dropout(None);
        self.step += 1;
        Ok(GrpoStep {
            step: self.step,
            eps_cur,
            loss: loss_sum,
            reward: comp(|r| r.total),
            format: comp(|r| r.format),
            type_match: comp(|r| r.type_match),
            param: comp(|r| r.param),
            groups: groups.len(),
            zero_spread_groups: groups.len() - signal,
            kl_mean: stats.kl_mean(),
            clip_low: stats.clip_fraction_low(),
            clip_high: stats.clip_fraction_high(),
            completion_tokens: groups.iter().flatten().map(|c| c.0.len()).sum(),
            sample_s,
            update_s: t1.elapsed().as_secs_f64(),
        })
    }

    /// One micro-batch `part` of a group: its −J, weighted into the step's loss, is
    /// backpropagated into `acc`; returns the weighted loss.
    fn backward_part(
        &mut self,
        prompt: &Prompt,
        part: &[Sampled],
        advantages: &[f32],
        clip: ClipRange,
        weight: Weight,
        acc: &mut Accumulated,
    ) -> Result<f64, LearnerError> {
        let scored: Vec<Scored> = part
            .iter()
            .map(|(tokens, _, _)| Scored {
                prompt: prompt.clone(),
                completion: tokens.clone(),
            })
            .collect();
        let ref_lp = completion_logprobs(&self.reference, &scored, Kernels::Differentiable)
            .map_err(LearnerError::model("score under the reference"))?
            .iter()
            .map(|t| t.to_vec1::<f32>())
            .collect::<candle_core::Result<Vec<_>>>()
            .map_err(LearnerError::candle("reference log-probs"))?;
        let logps = self.policy.logprobs(&scored)?;
        let completions: Vec<Completion> = logps
            .iter()
            .zip(part)
            .zip(&ref_lp)
            .map(|((lp, (_, old, _)), r)| Completion {
                logp: lp,
                old_logp: old,
                ref_logp: r,
            })
            .collect();
        let (loss, s) = group_loss(&completions, advantages, clip, self.cfg.beta)
            .map_err(LearnerError::candle("GRPO loss"))?;
        acc.stats.add(&s);
        let signal = weight.signal as f64;
        let loss = if weight.whole {
            loss / signal
        } else {
            loss * (s.tokens as f64 / weight.group_tokens.max(1) as f64 / signal)
        }
        .map_err(LearnerError::candle("GRPO loss"))?;
        let value = loss
            .to_scalar::<f32>()
            .map_err(LearnerError::candle("GRPO loss"))? as f64;
        let g = loss
            .backward()
            .map_err(LearnerError::candle("GRPO backward"))?;
        accumulate(&mut acc.grads, &acc.vars, g)
            .map_err(LearnerError::candle("accumulate gradients"))?;
        Ok(value)
    }
}
