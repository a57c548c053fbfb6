//! Loading a Hugging Face checkpoint directory: `config.json` (either layout), the weights
//! (`model.safetensors`, or the shards that `model.safetensors.index.json` names, memory
//! mapped), `tokenizer.json` through the tokenizers crate, and the image processor settings.

use std::collections::{BTreeSet, HashMap};
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use tokenizers::Tokenizer;

use super::config::Config;
use super::processor::ImageProcessor;
use super::vlm::Qwen25Vl;
use super::ModelError;

const LOAD: &str = "load Qwen2.5-VL checkpoint";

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

/// A loaded checkpoint: the model and what turns chats and images into its inputs.
pub struct Checkpoint {
    pub model: Qwen25Vl,
    pub tokenizer: Tokenizer,
    pub processor: ImageProcessor,
    pub dir: PathBuf,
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

/// Builds the model from trainable copies of every checkpoint weight (full fine-tuning, and
/// the gradient checks): the returned `VarMap` holds one `Var` per tensor the model uses.
pub fn trainable(
    dir: &Path,
    config: &Config,
    dtype: DType,
    device: &Device,
) -> Result<(Qwen25Vl, VarMap), ModelError> {
    let files = weight_files(dir)?;
    // SAFETY: as in `var_builder`.
    let st = unsafe { candle_core::safetensors::MmapedSafetensors::multi(&files) }
        .map_err(ModelError::candle(LOAD))?;
    let varmap = VarMap::new();
    // Building from an empty VarMap creates a Var per tensor the layers ask for; each then
    // takes the checkpoint's values.
    let model = Qwen25Vl::new(config, VarBuilder::from_varmap(&varmap, dtype, device))?;
    {
        let data = varmap
            .data()
            .lock()
            .expect("a fresh varmap's lock is not poisoned");
        for (name, var) in data.iter() {
            let t = st
                .load(name, device)
                .and_then(|t| t.to_dtype(dtype))
                .map_err(ModelError::candle(LOAD))?;
            var.set(&t).map_err(ModelError::candle(LOAD))?;
        }
    }
    Ok((model, varmap))
}

/// Loads a tokenizer.json.
pub fn load_tokenizer(path: &Path) -> Result<Tokenizer, ModelError> {
    if !path.is_file() {
        return Err(ModelError::MissingFile {
            op: LOAD,
            path: path.to_path_buf(),
        });
    }
    Tokenizer::from_file(path).map_err(|e| ModelError::Tokenizer {
        op: LOAD,
        path: path.to_path_buf(),
        detail: e.to_string(),
    })
}

impl Checkpoint {
    /// Loads everything from a checkpoint directory, ready for serving.
    pub fn load(dir: &Path, device: &Device, dtype: DType) -> Result<Checkpoint, ModelError> {
        let cfg_path = dir.join("config.json");
        if !cfg_path.is_file() {
            return Err(ModelError::MissingFile {
                op: LOAD,
                path: cfg_path,
            });
        }
        let config = Config::from_file(&cfg_path)?;
        let vb = var_builder(dir, dtype, device)?;
        let mut model = Qwen25Vl::new(&config, vb)?;
        // Memory-mapped weights never change: serve from transposed copies.
        model.prepare_inference()?;
        let tokenizer = load_tokenizer(&dir.join("tokenizer.json"))?;
        let processor = ImageProcessor::from_dir(dir)?;
        Ok(Checkpoint {
            model,
            tokenizer,
            processor,
            dir: dir.to_path_buf(),
        })
    }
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
