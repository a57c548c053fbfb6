//! The memory's encoders: φ turns instructions and queries into vectors ([`TextEncoder`]), ψ
//! turns screenshots into vectors ([`ImageEncoder`]). Every encoder returns L2-normalised
//! vectors, so a dot product is a cosine similarity, and works on batches: the Memory actor
//! hands it whole batches on a thread of its own (these calls are synchronous and CPU-bound).
//!
//! - [`text::MiniLmEncoder`]: all-MiniLM-L6-v2 through candle's BERT, pooled and normalised
//!   as sentence-transformers does; [`text::HashedNgramEncoder`]: the weight-free fallback.
//! - [`image::ScreenDescriptorEncoder`]: the weight-free screenshot descriptor (the default);
//!   [`image::ClipVisionEncoder`]: CLIP or SigLIP vision towers for users who have weights;
//!   [`policy::PolicyVisionEncoder`]: the policy checkpoint's own vision tower, pooled.

pub mod image;
pub mod policy;
pub mod text;
pub mod vision;

use std::path::{Path, PathBuf};

pub use self::image::ScreenDescriptorEncoder;
pub use self::policy::PolicyVisionEncoder;
pub use self::text::{HashedNgramEncoder, MiniLmEncoder};
pub use self::vision::ClipVisionEncoder;

/// φ: embeds instructions and queries.
pub trait TextEncoder: Send + Sync {
    /// Length of every vector this encoder returns.
    fn dim(&self) -> usize;
    /// One unit-norm vector per text, in order (an empty text may give the zero vector).
    fn encode_batch(&self, texts: &[&str]) -> Result<Vec<Vec<f32>>, MemoryError>;
    /// A stable name for logs, metrics and stored indexes (vectors of two encoders never mix).
    fn name(&self) -> &str;
}

/// ψ: embeds screenshots.
pub trait ImageEncoder: Send + Sync {
    /// Length of every vector this encoder returns.
    fn dim(&self) -> usize;
    /// One unit-norm vector per screenshot, in order.
    fn encode_batch(&self, images: &[&::image::RgbaImage]) -> Result<Vec<Vec<f32>>, MemoryError>;
    /// A stable name for logs, metrics and stored indexes.
    fn name(&self) -> &str;
}

/// What went wrong in the memory room; each message names the operation that failed.
#[derive(Debug, thiserror::Error)]
pub enum MemoryError {
    #[error("{op}: {} not found", path.display())]
    MissingFile { op: &'static str, path: PathBuf },
    #[error("{op}: cannot read {}", path.display())]
    Io {
        op: &'static str,
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{op}: {} is not a valid config", path.display())]
    Config {
        op: &'static str,
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    #[error("{op}: cannot load weights from {}", path.display())]
    Weights {
        op: &'static str,
        path: PathBuf,
        #[source]
        source: candle_core::Error,
    },
    #[error("{op}: tokenizer {}", path.display())]
    Tokenizer {
        op: &'static str,
        path: PathBuf,
        #[source]
        source: tokenizers::Error,
    },
    #[error("{op}: model forward pass failed")]
    Model {
        op: &'static str,
        #[source]
        source: candle_core::Error,
    },
    #[error("{op}: unsupported model in {}: {reason}", path.display())]
    Unsupported {
        op: &'static str,
        path: PathBuf,
        reason: String,
    },
    #[error("{}: {detail}", path.display())]
    Corrupt { path: PathBuf, detail: String },
    #[error("memory index: {0}")]
    Index(#[from] crate::memory::index::IndexError),
    #[error("{0}")]
    Invalid(String),
    #[error("the memory actor is gone")]
    Closed,
}

impl MemoryError {
    /// A low-cardinality label for metrics.
    pub fn kind(&self) -> &'static str {
        match self {
            MemoryError::MissingFile { .. } => "missing_file",
            MemoryError::Io { .. } => "io",
            MemoryError::Config { .. } => "config",
            MemoryError::Weights { .. } => "weights",
            MemoryError::Tokenizer { .. } => "tokenizer",
            MemoryError::Model { .. } => "model",
            MemoryError::Unsupported { .. } => "unsupported",
            MemoryError::Corrupt { .. } => "corrupt",
            MemoryError::Index(_) => "index",
            MemoryError::Invalid(_) => "invalid",
            MemoryError::Closed => "closed",
        }
    }
}

/// Reads and parses a JSON config file, naming the file on failure.
pub fn read_json<T: serde::de::DeserializeOwned>(
    op: &'static str,
    path: &Path,
) -> Result<T, MemoryError> {
    let text = read_text(op, path)?;
    serde_json::from_str(&text).map_err(|source| MemoryError::Config {
        op,
        path: path.to_path_buf(),
        source,
    })
}

/// Reads a text file, telling a missing file apart from an unreadable one.
pub fn read_text(op: &'static str, path: &Path) -> Result<String, MemoryError> {
    std::fs::read_to_string(path).map_err(|source| {
        if source.kind() == std::io::ErrorKind::NotFound {
            MemoryError::MissingFile {
                op,
                path: path.to_path_buf(),
            }
        } else {
            MemoryError::Io {
                op,
                path: path.to_path_buf(),
                source,
            }
        }
    })
}

/// The safetensors files of a model directory: `model.safetensors`, or else every
/// `*.safetensors` shard in name order.
pub(crate) fn safetensors_files(op: &'static str, dir: &Path) -> Result<Vec<PathBuf>, MemoryError> {
    let single = dir.join("model.safetensors");
    if single.is_file() {
        return Ok(vec![single]);
    }
    let entries = std::fs::read_dir(dir).map_err(|source| MemoryError::Io {
        op,
        path: dir.to_path_buf(),
        source,
    })?;
    let mut shards: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "safetensors"))
        .collect();
    if shards.is_empty() {
        return Err(MemoryError::MissingFile { op, path: single });
    }
    shards.sort();
    Ok(shards)
}

/// Memory-maps safetensors weights on the CPU as f32.
pub(crate) fn mmap_weights(
    op: &'static str,
    files: &[PathBuf],
) -> Result<candle_nn::VarBuilder<'static>, MemoryError> {
    // SAFETY: the files are mapped read-only; like every candle loader we rely on nobody
    // truncating a checkpoint while a model built from it is alive.
    unsafe {
        candle_nn::VarBuilder::from_mmaped_safetensors(
            files,
            candle_core::DType::F32,
            &candle_core::Device::Cpu,
        )
    }
    .map_err(|source| MemoryError::Weights {
        op,
        path: files[0].clone(),
        source,
    })
}

/// Scales `v` to unit L2 norm in place (the zero vector stays zero).
pub fn l2_normalize(v: &mut [f32]) {
    let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    if norm > 0.0 {
        v.iter_mut().for_each(|x| *x /= norm);
    }
}

/// Dot product; the cosine similarity of two unit vectors.
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn missing_config_names_the_file_and_kind() {
        let dir = std::env::temp_dir().join(format!("sega-enc-missing-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        let err = read_json::<serde_json::Value>("load test", &dir.join("config.json"))
            .expect_err("no config there");
        assert_eq!(err.kind(), "missing_file");
        assert!(err.to_string().contains("config.json"), "{err}");
        assert!(err.to_string().starts_with("load test"), "{err}");
        std::fs::write(dir.join("config.json"), "{ not json").expect("write");
        let err = read_json::<serde_json::Value>("load test", &dir.join("config.json"))
            .expect_err("bad json");
        assert_eq!(err.kind(), "config");
        assert!(safetensors_files("load test", &dir).is_err());
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn normalize_gives_unit_norm_and_keeps_zero() {
        let mut v = vec![3.0, 4.0];
        l2_normalize(&mut v);
        assert!((dot(&v, &v) - 1.0).abs() < 1e-6);
        let mut z = vec![0.0; 4];
        l2_normalize(&mut z);
        assert_eq!(z, vec![0.0; 4]);
    }
}
