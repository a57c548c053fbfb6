//! Safetensors files: finding a checkpoint's weight files (one file or the shards its index
//! names), memory-mapping them into a `VarBuilder`, writing tensors with the umask's mode, and
//! the dtype a device runs best. The layer under [`super::weights`], which builds models and
//! checkpoints from these.

use std::collections::{BTreeSet, HashMap};
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;

use super::ModelError;

pub(super) const LOAD: &str = "load Qwen2.5-VL checkpoint";

/// Writes `tensors` to `path` as safetensors, with the mode any other file the process writes
/// gets (0666 less the umask). The safetensors crate writes through a temporary file, created
/// 0600, that it renames into place; checkpoints would otherwise be private to their writer in
/// model directories that users share.
pub fn save_safetensors(tensors: &HashMap<String, Tensor>, path: &Path) -> candle_core::Result<()> {
    candle_core::safetensors::save(tensors, path)?;
    share_like_other_files(path)?;
    Ok(())
}

/// Gives `path` the mode `File::create` would have given it.
#[cfg(unix)]
fn share_like_other_files(path: &Path) -> std::io::Result<()> {
    use std::os::unix::fs::PermissionsExt;
    let mode = 0o666 & !umask(path)?;
    std::fs::set_permissions(path, std::fs::Permissions::from_mode(mode))
}

#[cfg(not(unix))]
fn share_like_other_files(_: &Path) -> std::io::Result<()> {
    Ok(())
}

/// The process's umask: Linux reports it in /proc/self/status; elsewhere a file created
/// beside `path` shows it (umask(2) itself cannot be read without changing it for every
/// thread).
#[cfg(unix)]
fn umask(path: &Path) -> std::io::Result<u32> {
    use std::os::unix::fs::PermissionsExt;
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    let reported = status
        .lines()
        .find_map(|l| l.strip_prefix("Umask:"))
        .and_then(|m| u32::from_str_radix(m.trim(), 8).ok());
    if let Some(m) = reported {
        return Ok(m);
    }
    let probe = path.with_extension("mode-probe");
    let created = std::fs::File::create(&probe).and_then(|f| f.metadata());
    let _ = std::fs::remove_file(&probe);
    Ok(!created?.permissions().mode() & 0o777)
}

/// The dtype a device runs best: f32 on the CPU, bf16 on CUDA.
pub fn default_dtype(device: &Device) -> DType {
    if device.is_cuda() {
        DType::BF16
    } else {
        DType::F32
    }
}

/// The safetensors files of a checkpoint, in a stable order.
pub fn weight_files(dir: &Path) -> Result<Vec<PathBuf>, ModelError> {
    let index = dir.join("model.safetensors.index.json");
    if index.is_file() {
        let text = super::read_text(LOAD, &index)?;
        let err = |detail: String| ModelError::Config {
            op: LOAD,
            path: index.clone(),
            detail,
        };
        let v: serde_json::Value = serde_json::from_str(&text).map_err(|e| err(e.to_string()))?;
        let map = v
            .get("weight_map")
            .and_then(|m| m.as_object())
            .ok_or_else(|| err("missing field `weight_map` (an object)".into()))?;
        let mut files = BTreeSet::new();
        for (tensor, file) in map {
            let file = file
                .as_str()
                .ok_or_else(|| err(format!("`weight_map.{tensor}` is not a file name")))?;
            if file.contains('/') || file.contains('\\') || file == ".." {
                return Err(err(format!(
                    "`weight_map.{tensor}` names {file:?} outside the directory"
                )));
            }
            files.insert(file.to_string());
        }
        let files: Vec<PathBuf> = files.into_iter().map(|f| dir.join(f)).collect();
        for f in &files {
            if !f.is_file() {
                return Err(ModelError::MissingFile {
                    op: LOAD,
                    path: f.clone(),
                });
            }
        }
        return Ok(files);
    }
    let single = dir.join("model.safetensors");
    if single.is_file() {
        Ok(vec![single])
    } else {
        Err(ModelError::MissingFile {
            op: LOAD,
            path: single,
        })
    }
}

/// Memory-maps the checkpoint's weights.
pub fn var_builder(
    dir: &Path,
    dtype: DType,
    device: &Device,
) -> Result<VarBuilder<'static>, ModelError> {
    let files = weight_files(dir)?;
    // SAFETY: the files are mapped read-only; a checkpoint is not modified while loaded.
    unsafe { VarBuilder::from_mmaped_safetensors(&files, dtype, device) }
        .map_err(ModelError::candle(LOAD))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Checkpoints (learner steps, LoRA adapters, `model init`) share this writer: its file
    /// gets the mode a plain write gets, not the temporary file's 0600.
    #[cfg(unix)]
    #[test]
    fn saved_weights_get_the_mode_of_other_files() {
        use std::os::unix::fs::PermissionsExt;
        let dir = std::env::temp_dir().join(format!("segactl-weights-mode-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let t = Tensor::zeros((2, 3), DType::F32, &Device::Cpu).unwrap();
        let path = dir.join("model.safetensors");
        save_safetensors(&HashMap::from([("w".to_string(), t)]), &path).unwrap();
        std::fs::write(dir.join("config.json"), "{}").unwrap();
        let mode = |f: &str| std::fs::metadata(dir.join(f)).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode("model.safetensors"), mode("config.json"));
        assert!(!dir.join("model.mode-probe").exists());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
