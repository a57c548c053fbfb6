//! Loading a Hugging Face checkpoint directory: `config.json` (either layout), the weights
//! (`model.safetensors`, or the shards that `model.safetensors.index.json` names, memory
//! mapped), `tokenizer.json` through the tokenizers crate, and the image processor settings.

use std::path::{Path, PathBuf};

use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};
use tokenizers::Tokenizer;

use super::config::Config;
use super::processor::ImageProcessor;
use super::vlm::Qwen25Vl;
use super::ModelError;

use super::tensors::LOAD;
pub use super::tensors::{default_dtype, save_safetensors, var_builder, weight_files};

/// A loaded checkpoint: the model and what turns chats and images into its inputs.
pub struct Checkpoint {
    pub model: Qwen25Vl,
    pub tokenizer: Tokenizer,
    pub processor: ImageProcessor,
    pub dir: PathBuf,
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
        if device.is_cpu() {
            super::device::fix_cpu_threads();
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
