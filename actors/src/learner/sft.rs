//! Stage I, grounding SFT (§4.2): memory-aware behaviour cloning,
//!
//! L_SFT = −E_(x,y)~D_ground [ 1/|y| Σ_t log π_θ(y_t | o_t, Q, M, y_<t) ],
//!
//! prompt tokens masked (only completion tokens are scored), each sample's NLL averaged over
//! its own target tokens, samples averaged over the global batch. A global batch that does not
//! fit is split into micro-batches whose gradients are summed before one optimizer step.
//!
//! The batch order is a function of (seed, step) alone — each epoch a seeded permutation — and
//! LoRA dropout is reseeded from (seed, step), so a run resumed from a checkpoint at step k
//! draws exactly what the uninterrupted run drew from step k on.

use std::time::Instant;

use candle_core::{Tensor, D};
use candle_nn::ParamsAdamW;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::dataset::Example;
use super::optim::{accumulate, AdamW};
use super::policy::TrainPolicy;
use super::schedule::LrSchedule;
use super::LearnerError;
use crate::inference::model::sampling::SamplingParams;
use crate::inference::model::train::Scored;
use crate::inference::model::vlm::Prompt;
use crate::prompt;
use crate::task::splitmix64;

/// Greedy evaluation generates this many sequences per batch (batched decode is several times
/// faster than one at a time on the CPU).
const EVAL_BATCH: usize = 16;

/// Stage I settings; defaults are the paper's (lr 2e-6, global batch 16).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SftConfig {
    pub lr: f64,
    pub global_batch: usize,
    /// Samples per forward; the global batch is accumulated over ⌈global/micro⌉ of them.
    pub micro_batch: usize,
    pub weight_decay: f64,
    pub seed: u64,
    /// The learning rate along the run: `lr` is its peak.
    #[serde(default)]
    pub lr_schedule: LrSchedule,
}

impl Default for SftConfig {
    fn default() -> Self {
        SftConfig {
            lr: 2e-6,
            global_batch: 16,
            micro_batch: 4,
            weight_decay: 0.0,
            seed: 0,
            lr_schedule: LrSchedule::default(),
        }
    }
}

/// One example as token ids.
#[derive(Clone, Debug)]
pub struct Encoded {
    pub prompt: Prompt,
    pub target: Vec<u32>,
}

impl Encoded {
    /// The example as the model scores it: its target as the completion.
    fn scored(&self) -> Scored {
        Scored {
            prompt: self.prompt.clone(),
            completion: self.target.clone(),
        }
    }
}

/// What one optimizer step did.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SftStep {
    pub step: u64,
    /// Mean over the batch of each sample's mean target NLL.
    pub loss: f64,
    pub target_tokens: usize,
    pub tokens_per_s: f64,
    /// The learning rate this step's update used.
    #[serde(default)]
    pub lr: f64,
}

/// Held-out figures.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SftEval {
    pub examples: usize,
    /// Mean per-sample target NLL (teacher-forced).
    pub loss: f64,
    /// Greedy generations whose parsed action has the reference's type.
    pub type_accuracy: f64,
    /// Greedy generations that parse at all.
    pub format_rate: f64,
}

/// The Stage I loop over a fixed dataset.
pub struct SftTrainer {
    pub policy: TrainPolicy,
    pub opt: AdamW,
    pub cfg: SftConfig,
    data: Vec<Encoded>,
    /// Optimizer steps taken.
    pub step: u64,
}

/// Encodes examples with the policy's template and tokenizer.
pub fn encode_all(
    policy: &TrainPolicy,
    examples: &[Example],
) -> Result<Vec<Encoded>, LearnerError> {
    examples
        .iter()
        .map(|e| {
            Ok(Encoded {
                prompt: policy.encode_example(e)?,
                target: policy.encode_example_target(e)?,
            })
        })
        .collect()
}

impl SftTrainer {
    pub fn new(
        policy: TrainPolicy,
        examples: &[Example],
        cfg: SftConfig,
    ) -> Result<SftTrainer, LearnerError> {
        if examples.is_empty() {
            return Err(LearnerError::data(
                "SFT dataset".into(),
                "no examples".into(),
            ));
        }
        if cfg.global_batch == 0 || cfg.micro_batch == 0 {
            return Err(LearnerError::data(
                "SFT config".into(),
                "`global_batch` and `micro_batch` must be positive".into(),
            ));
        }
        if let Err(e) = cfg.lr_schedule.validate() {
            return Err(LearnerError::data("SFT config".into(), e));
        }
        let data = encode_all(&policy, examples)?;
        let opt = AdamW::new(
            policy.vars().to_vec(),
            ParamsAdamW {
                lr: cfg.lr,
                weight_decay: cfg.weight_decay,
                ..ParamsAdamW::default()
            },
        )
        .map_err(LearnerError::candle("create the optimizer"))?;
        Ok(SftTrainer {
            policy,
            opt,
            cfg,
            data,
            step: 0,
        })
    }

    /// Examples in the dataset.
    pub fn len(&self) -> usize {
        self.data.len()
    }

    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// The dataset indices of the global batch at `step`.
    pub fn batch_indices(&self, step: u64) -> Vec<usize> {
        let n = self.data.len();
        let b = self.cfg.global_batch;
        let mut out = Vec::with_capacity(b);
        let mut epoch_cache: Option<(u64, Vec<usize>)> = None;
        for j in 0..b {
            let pos = step as usize * b + j;
            let epoch = (pos / n) as u64;
            if epoch_cache.as_ref().is_none_or(|(e, _)| *e != epoch) {
                let mut perm: Vec<usize> = (0..n).collect();
                perm.shuffle(&mut ChaCha8Rng::seed_from_u64(splitmix64(
                    self.cfg.seed ^ epoch.wrapping_mul(0x9e37_79b9),
                )));
                epoch_cache = Some((epoch, perm));
            }
            out.push(epoch_cache.as_ref().expect("just filled").1[pos % n]);
        }
        out
    }

    /// One optimizer step over the next global batch.
    pub fn train_step(&mut self) -> Result<SftStep, LearnerError> {
        let started = Instant::now();
        let indices = self.batch_indices(self.step);
        self.policy
            .set_dropout(Some(splitmix64(self.cfg.seed ^ 0x5f7 ^ self.step)));
        let vars: Vec<_> = self.policy.vars().iter().map(|(_, v)| v.clone()).collect();
        let global = indices.len() as f64;
        let mut grads = None;
        let mut loss_sum = 0.0;
        let mut tokens = 0;
        for chunk in indices.chunks(self.cfg.micro_batch) {
            let batch: Vec<Scored> = chunk.iter().map(|&i| self.data[i].scored()).collect();
            tokens += batch.iter().map(|b| b.completion.len()).sum::<usize>();
            let (loss, value) = batch_nll(&self.policy, &batch)?;
            loss_sum += value;
            let loss = (loss / global).map_err(LearnerError::candle("SFT loss"))?;
            let g = loss
                .backward()
                .map_err(LearnerError::candle("SFT backward"))?;
            accumulate(&mut grads, &vars, g)
                .map_err(LearnerError::candle("accumulate gradients"))?;
        }
        let grads = grads.expect("a global batch has at least one micro-batch");
        let lr = self.cfg.lr * self.cfg.lr_schedule.factor(self.step);
        self.opt.set_learning_rate(lr);
        self.opt
            .step(&grads)
            .map_err(LearnerError::candle("SFT optimizer step"))?;
        self.policy.set_dropout(None);
        self.step += 1;
        let secs = started.elapsed().as_secs_f64();
        Ok(SftStep {
            step: self.step,
            loss: loss_sum / global,
            target_tokens: tokens,
            tokens_per_s: tokens as f64 / secs.max(1e-9),
            lr,
        })
    }

    /// Teacher-forced loss and greedy type accuracy on `examples` (no update).
    pub fn evaluate(
        &self,
        examples: &[Example],
        max_new_tokens: usize,
    ) -> Result<SftEval, LearnerError> {
        let enc = encode_all(&self.policy, examples)?;
        let mut loss = 0.0;
        for chunk in enc.chunks(self.cfg.micro_batch.max(1)) {
            let batch: Vec<Scored> = chunk.iter().map(Encoded::scored).collect();
            loss += batch_nll(&self.policy, &batch)?.1;
        }
        let prompts: Vec<Prompt> = enc.iter().map(|e| e.prompt.clone()).collect();
        let greedy = vec![SamplingParams::greedy(); prompts.len()];
        let mut right = 0;
        let mut parsed = 0;
        for (ci, (chunk, s)) in prompts
            .chunks(EVAL_BATCH)
            .zip(greedy.chunks(EVAL_BATCH))
            .enumerate()
        {
            let start = ci * EVAL_BATCH;
            for (k, g) in self
                .policy
                .generate(chunk, s, max_new_tokens)?
                .iter()
                .enumerate()
            {
                let e = &examples[start + k];
                let screen = self.policy.prompts.template.label_screen(&e.context);
                if let Ok(p) = prompt::parse_on(&self.policy.decode(&g.tokens), screen) {
                    parsed += 1;
                    if p.action.kind() == e.kind() {
                        right += 1;
                    }
                }
            }
        }
        let n = examples.len().max(1) as f64;
        Ok(SftEval {
            examples: examples.len(),
            loss: loss / n,
            type_accuracy: right as f64 / n,
            format_rate: parsed as f64 / n,
        })
    }
}

/// Σ over the batch of each sample's mean target NLL, on the graph, and its value.
pub fn batch_nll(policy: &TrainPolicy, batch: &[Scored]) -> Result<(Tensor, f64), LearnerError> {
    let logps = policy.logprobs(batch)?;
    let mut per_sample = Vec::with_capacity(logps.len());
    for lp in &logps {
        per_sample.push(
            lp.mean(D::Minus1)
                .and_then(|m| m.neg())
                .map_err(LearnerError::candle("SFT loss"))?,
        );
    }
    let total = Tensor::stack(&per_sample, 0)
        .and_then(|t| t.sum_all())
        .map_err(LearnerError::candle("SFT loss"))?;
    let value = total
        .to_scalar::<f32>()
        .map_err(LearnerError::candle("SFT loss"))? as f64;
    Ok((total, value))
}
