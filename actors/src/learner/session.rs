//! A training run on disk: steps until a target, a checkpoint every N steps, one metrics line
//! per step (`metrics.jsonl`), and resumption from the newest checkpoint after a kill. A resumed
//! run refuses a checkpoint of another stage, seed or dataset, and drops the metrics lines of
//! steps it will redo, so the file ends as an uninterrupted run's would.

use std::io::Write;
use std::path::Path;

use serde::Serialize;

use super::actor::record_grpo;
use super::checkpoint::{self, TrainerState};
use super::evolve::GrpoTrainer;
use super::optim::AdamW;
use super::policy::TrainPolicy;
use super::sft::SftTrainer;
use super::LearnerError;
use crate::telemetry;

/// What a session drives: SFT or GRPO.
pub trait Stage {
    /// `sft` or `grpo` (checkpoints record it).
    fn name(&self) -> &'static str;
    fn step(&self) -> u64;
    fn set_step(&mut self, step: u64);
    fn seed(&self) -> u64;
    fn dataset_len(&self) -> usize;
    fn schedule_total(&self) -> u64;
    /// One step; its metrics as JSON.
    fn train_step(&mut self) -> Result<serde_json::Value, LearnerError>;
    fn parts(&mut self) -> (&TrainPolicy, &mut AdamW);
}

fn json<T: Serialize>(v: &T) -> serde_json::Value {
    serde_json::to_value(v).expect("step metrics serialise")
}

impl Stage for SftTrainer {
    fn name(&self) -> &'static str {
        "sft"
    }
    fn step(&self) -> u64 {
        self.step
    }
    fn set_step(&mut self, step: u64) {
        self.step = step;
    }
    fn seed(&self) -> u64 {
        self.cfg.seed
    }
    fn dataset_len(&self) -> usize {
        self.len()
    }
    fn schedule_total(&self) -> u64 {
        0
    }
    fn train_step(&mut self) -> Result<serde_json::Value, LearnerError> {
        let s = SftTrainer::train_step(self)?;
        metrics::counter!(telemetry::LEARNER_STEPS, "stage" => "sft").increment(1);
        metrics::gauge!(telemetry::LEARNER_LOSS, "stage" => "sft").set(s.loss);
        metrics::gauge!(telemetry::LEARNER_TOKENS_PER_S, "stage" => "sft").set(s.tokens_per_s);
        Ok(json(&s))
    }
    fn parts(&mut self) -> (&TrainPolicy, &mut AdamW) {
        (&self.policy, &mut self.opt)
    }
}

impl Stage for GrpoTrainer {
    fn name(&self) -> &'static str {
        "grpo"
    }
    fn step(&self) -> u64 {
        self.step
    }
    fn set_step(&mut self, step: u64) {
        self.step = step;
    }
    fn seed(&self) -> u64 {
        self.cfg.seed
    }
    fn dataset_len(&self) -> usize {
        self.len()
    }
    fn schedule_total(&self) -> u64 {
        self.cfg.schedule.total_steps
    }
    fn train_step(&mut self) -> Result<serde_json::Value, LearnerError> {
        let s = GrpoTrainer::train_step(self)?;
        record_grpo(&s);
        Ok(json(&s))
    }
    fn parts(&mut self) -> (&TrainPolicy, &mut AdamW) {
        (&self.policy, &mut self.opt)
    }
}

fn state_of<S: Stage>(s: &mut S) -> TrainerState {
    let (name, step, seed, len, total) = (
        s.name(),
        s.step(),
        s.seed(),
        s.dataset_len(),
        s.schedule_total(),
    );
    let (_, opt) = s.parts();
    TrainerState {
        stage: name.into(),
        step,
        optimizer_step: opt.step_count(),
        seed,
        schedule_k: if total > 0 { step } else { 0 },
        schedule_total: total,
        policy_version: step,
        dataset_len: len,
    }
}

/// Resumes from the newest checkpoint under `out` (if any); returns the step resumed at.
pub fn resume<S: Stage>(stage: &mut S, out: &Path) -> Result<u64, LearnerError> {
    let metrics = out.join("metrics.jsonl");
    let Some(dir) = checkpoint::latest(out)? else {
        // Killed before the first checkpoint: the steps it logged are trained again from 0.
        truncate_metrics(&metrics, 0)?;
        return Ok(0);
    };
    let state = checkpoint::read_state(&dir)?;
    let mismatch = |what: &str, got: String, want: String| {
        LearnerError::checkpoint(
            "resume",
            dir.join("trainer_state.json"),
            format!("{what} is {got} but this run has {want}"),
        )
    };
    if state.stage != stage.name() {
        return Err(mismatch("stage", state.stage, stage.name().into()));
    }
    if state.seed != stage.seed() {
        return Err(mismatch(
            "seed",
            state.seed.to_string(),
            stage.seed().to_string(),
        ));
    }
    if state.dataset_len != stage.dataset_len() {
        return Err(mismatch(
            "dataset_len",
            state.dataset_len.to_string(),
            stage.dataset_len().to_string(),
        ));
    }
    let (policy, opt) = stage.parts();
    let state = checkpoint::restore(&dir, policy, opt)?;
    stage.set_step(state.step);
    truncate_metrics(&metrics, state.step)?;
    Ok(state.step)
}

/// Keeps the metrics lines of steps ≤ `step`.
fn truncate_metrics(path: &Path, step: u64) -> Result<(), LearnerError> {
    if !path.is_file() {
        return Ok(());
    }
    let err =
        |e: std::io::Error| LearnerError::checkpoint_from("resume metrics", path.to_path_buf(), e);
    let text = std::fs::read_to_string(path).map_err(err)?;
    let kept: String = text
        .lines()
        .filter(|l| {
            serde_json::from_str::<serde_json::Value>(l)
                .ok()
                .and_then(|v| v.get("step").and_then(|s| s.as_u64()))
                .is_some_and(|s| s <= step)
        })
        .map(|l| format!("{l}\n"))
        .collect();
    // Replaced whole (write aside, rename), so a kill here keeps either file, not half of one.
    let tmp = path.with_extension("jsonl.tmp");
    std::fs::write(&tmp, kept).map_err(err)?;
    std::fs::rename(&tmp, path).map_err(err)
}

/// Runs `stage` until `steps`, checkpointing every `every` steps and at the end, keeping the
/// newest `keep` checkpoints (0: all); `on_step` sees each step's metrics.
pub fn run<S: Stage>(
    stage: &mut S,
    out: &Path,
    steps: u64,
    every: u64,
    keep: usize,
    mut on_step: impl FnMut(&serde_json::Value),
) -> Result<(), LearnerError> {
    std::fs::create_dir_all(out).map_err(|e| {
        LearnerError::checkpoint_from("create the run directory", out.to_path_buf(), e)
    })?;
    let metrics = out.join("metrics.jsonl");
    let mut file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&metrics)
        .map_err(|e| LearnerError::checkpoint_from("open metrics", metrics.clone(), e))?;
    while stage.step() < steps {
        let m = stage.train_step()?;
        // One write per line: a kill leaves whole lines and at most one cut tail, which
        // `resume` drops.
        file.write_all(format!("{m}\n").as_bytes())
            .map_err(|e| LearnerError::checkpoint_from("write metrics", metrics.clone(), e))?;
        on_step(&m);
        let step = stage.step();
        if step.is_multiple_of(every.max(1)) || step == steps {
            let state = state_of(stage);
            let (policy, opt) = stage.parts();
            checkpoint::save(out, policy, opt, &state)?;
            // Not a reason to stop training: the new checkpoint is on disk.
            if let Err(e) = checkpoint::prune(out, keep) {
                tracing::warn!(error = %e, "old checkpoints left in place");
            }
        }
    }
    Ok(())
}
