//! Learner checkpoints, one directory per saved step:
//!
//! ```text
//! <root>/step-00000040/
//!   adapter_config.json, adapter_model.safetensors   LoRA runs: the PEFT layout
//!   model.safetensors, config.json, tokenizer.json    full fine-tuning: an HF checkpoint
//!   optimizer.safetensors                             AdamW moments (<var>.exp_avg, .exp_avg_sq)
//!   trainer_state.json                                step, seed, schedule position, versions
//! ```
//!
//! A checkpoint is written into `step-N.tmp`, fsynced, and renamed when complete (the rename
//! fsynced too), so a kill or a power cut mid-write leaves the previous one as the latest.
//! [`prune`] deletes all but the newest few. Random state is not stored because there is none
//! to store: every draw (batch order, dropout, sampling seeds) is derived from (seed, step).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};

use super::optim::AdamW;
use super::policy::TrainPolicy;
use super::LearnerError;

/// Everything besides tensors that a resumed run needs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainerState {
    /// `sft` or `grpo`.
    pub stage: String,
    /// Training steps taken.
    pub step: u64,
    /// AdamW updates taken (fewer than `step` when a GRPO step had no signal to update on).
    pub optimizer_step: u64,
    pub seed: u64,
    /// The ε schedule's position k and length K (GRPO; 0 for SFT).
    pub schedule_k: u64,
    pub schedule_total: u64,
    /// The adapter version last published to inference.
    pub policy_version: u64,
    /// The examples the run trains on (a resumed run must see the same dataset).
    pub dataset_len: usize,
}

const SAVE: &str = "save checkpoint";
const LOAD: &str = "load checkpoint";

/// The directory of step `step` under `root`.
pub fn step_dir(root: &Path, step: u64) -> PathBuf {
    root.join(format!("step-{step:08}"))
}

/// Writes a checkpoint of `policy`, `opt` and `state` under `root`; returns its directory.
pub fn save(
    root: &Path,
    policy: &TrainPolicy,
    opt: &AdamW,
    state: &TrainerState,
) -> Result<PathBuf, LearnerError> {
    let fin = step_dir(root, state.step);
    let tmp = fin.with_extension("tmp");
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(LearnerError::io(SAVE, &tmp))?;
    }
    std::fs::create_dir_all(&tmp).map_err(LearnerError::io(SAVE, &tmp))?;
    let candle_err = |path: &Path| {
        let path = path.to_path_buf();
        move |e: candle_core::Error| LearnerError::checkpoint_from(SAVE, path, e)
    };
    if let Some(lora) = policy.lora() {
        lora.save(&tmp, &policy.dir.display().to_string())
            .map_err(LearnerError::model(SAVE))?;
    } else {
        let path = tmp.join("model.safetensors");
        crate::inference::model::weights::save_safetensors(&policy.weights(), &path)
            .map_err(candle_err(&path))?;
        for f in ["config.json", "tokenizer.json", "preprocessor_config.json"] {
            let src = policy.dir.join(f);
            if src.is_file() {
                std::fs::copy(&src, tmp.join(f)).map_err(LearnerError::io(SAVE, &src))?;
            }
        }
    }
    let path = tmp.join("optimizer.safetensors");
    crate::inference::model::weights::save_safetensors(&opt.state(), &path)
        .map_err(candle_err(&path))?;
    let path = tmp.join("trainer_state.json");
    let json = serde_json::to_string_pretty(state).expect("trainer state serialises");
    std::fs::write(&path, json + "\n").map_err(LearnerError::io(SAVE, &path))?;
    // On disk before it is named: a power cut after the rename must not leave a complete-looking
    // checkpoint of empty or partial files.
    sync_files(&tmp)?;
    if fin.exists() {
        std::fs::remove_dir_all(&fin).map_err(LearnerError::io(SAVE, &fin))?;
    }
    std::fs::rename(&tmp, &fin).map_err(LearnerError::io(SAVE, &fin))?;
    sync_dir(root)?;
    Ok(fin)
}

/// fsyncs every file in `dir` (flat), then `dir` itself.
fn sync_files(dir: &Path) -> Result<(), LearnerError> {
    for entry in std::fs::read_dir(dir).map_err(LearnerError::io(SAVE, dir))? {
        let path = entry.map_err(LearnerError::io(SAVE, dir))?.path();
        if path.is_file() {
            std::fs::File::open(&path)
                .and_then(|f| f.sync_all())
                .map_err(LearnerError::io(SAVE, &path))?;
        }
    }
    sync_dir(dir)
}

/// fsyncs a directory, so the names in it (a rename) are durable.
fn sync_dir(dir: &Path) -> Result<(), LearnerError> {
    std::fs::File::open(dir)
        .and_then(|f| f.sync_all())
        .map_err(LearnerError::io(SAVE, dir))
}

/// The newest complete checkpoint under `root`, if any (`*.tmp` directories are ignored).
pub fn latest(root: &Path) -> Result<Option<PathBuf>, LearnerError> {
    if !root.is_dir() {
        return Ok(None);
    }
    let mut best: Option<(u64, PathBuf)> = None;
    for entry in std::fs::read_dir(root).map_err(LearnerError::io(LOAD, root))? {
        let path = entry.map_err(LearnerError::io(LOAD, root))?.path();
        let Some(step) = path
            .file_name()
            .and_then(|n| n.to_str())
            .and_then(|n| n.strip_prefix("step-"))
            .and_then(|n| n.parse::<u64>().ok())
        else {
            continue;
        };
        if path.join("trainer_state.json").is_file() && best.as_ref().is_none_or(|(s, _)| step > *s)
        {
            best = Some((step, path));
        }
    }
    Ok(best.map(|(_, p)| p))
}

/// Deletes all but the newest `keep` complete checkpoints under `root` (0 keeps every one), and
/// what a kill left of an earlier deletion. Each is renamed out of the `step-N` namespace
/// before its files go, so a kill mid-deletion never leaves a partial directory that
/// [`latest`] could take for a checkpoint. The newest is never deleted.
pub fn prune(root: &Path, keep: usize) -> Result<(), LearnerError> {
    const PRUNE: &str = "prune checkpoints";
    let mut complete = Vec::new();
    for entry in std::fs::read_dir(root).map_err(LearnerError::io(PRUNE, root))? {
        let path = entry.map_err(LearnerError::io(PRUNE, root))?.path();
        let Some(name) = path.file_name().and_then(|n| n.to_str()) else {
            continue;
        };
        let Some(rest) = name.strip_prefix("step-") else {
            continue;
        };
        if rest.ends_with(".old") {
            std::fs::remove_dir_all(&path).map_err(LearnerError::io(PRUNE, &path))?;
        } else if let Ok(step) = rest.parse::<u64>() {
            if path.join("trainer_state.json").is_file() {
                complete.push((step, path));
            }
        }
    }
    if keep == 0 || complete.len() <= keep {
        return Ok(());
    }
    complete.sort();
    for (_, path) in &complete[..complete.len() - keep] {
        let old = path.with_extension("old");
        std::fs::rename(path, &old).map_err(LearnerError::io(PRUNE, path))?;
        std::fs::remove_dir_all(&old).map_err(LearnerError::io(PRUNE, &old))?;
    }
    Ok(())
}

/// Reads a checkpoint's state file.
pub fn read_state(dir: &Path) -> Result<TrainerState, LearnerError> {
    let path = dir.join("trainer_state.json");
    let text = std::fs::read_to_string(&path).map_err(LearnerError::io(LOAD, &path))?;
    serde_json::from_str(&text).map_err(|e| LearnerError::checkpoint_from(LOAD, path, e))
}

fn read_tensors(path: &Path) -> Result<HashMap<String, Tensor>, LearnerError> {
    if !path.is_file() {
        return Err(LearnerError::checkpoint(
            LOAD,
            path.to_path_buf(),
            "missing".into(),
        ));
    }
    candle_core::safetensors::load(path, &Device::Cpu)
        .map_err(|e| LearnerError::checkpoint_from(LOAD, path.to_path_buf(), e))
}

/// Restores weights and optimizer state from `dir` into `policy` and `opt`; returns the state.
pub fn restore(
    dir: &Path,
    policy: &TrainPolicy,
    opt: &mut AdamW,
) -> Result<TrainerState, LearnerError> {
    let state = read_state(dir)?;
    let bad = |path: PathBuf| move |detail: String| LearnerError::checkpoint(LOAD, path, detail);
    let weights = if policy.lora().is_some() {
        let path = dir.join("adapter_model.safetensors");
        let t = read_tensors(&path)?;
        t.into_iter()
            .map(|(k, v)| {
                let k = k
                    .strip_prefix(crate::inference::model::lora::PEFT_PREFIX)
                    .map(str::to_string)
                    .unwrap_or(k);
                (k, v)
            })
            .collect()
    } else {
        read_tensors(&dir.join("model.safetensors"))?
    };
    let wpath = dir.to_path_buf();
    policy.set_weights(&weights).map_err(bad(wpath))?;
    let opath = dir.join("optimizer.safetensors");
    let moments = read_tensors(&opath)?;
    opt.restore(&moments, state.optimizer_step)
        .map_err(bad(opath))?;
    Ok(state)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::error::Error as _;

    #[test]
    fn a_broken_state_file_is_refused_with_the_parsers_error_as_its_source() {
        let dir = std::env::temp_dir().join(format!("sega-ckpt-state-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let err = read_state(&dir).unwrap_err();
        let io = err
            .source()
            .and_then(|s| s.downcast_ref::<std::io::Error>());
        assert_eq!(
            io.map(|e| e.kind()),
            Some(std::io::ErrorKind::NotFound),
            "{err}"
        );

        std::fs::write(dir.join("trainer_state.json"), "{\"step\": ").unwrap();
        let err = read_state(&dir).unwrap_err();
        assert!(err.to_string().contains("trainer_state.json"), "{err}");
        let source = err.source().expect("the parser's error is kept");
        assert!(
            source.downcast_ref::<serde_json::Error>().is_some(),
            "{source}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
