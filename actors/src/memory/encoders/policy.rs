//! ψ from the policy's own eyes: the Qwen2.5-VL checkpoint's vision tower, its merged image
//! tokens mean-pooled and L2-normalised. Screens the policy sees alike get keys alike, with no
//! second vision model to load (only the tower's weights are read from the memory-mapped
//! checkpoint).
//!
//! The tower is the *base* checkpoint's, never an adapter's: keys already stored must stay
//! comparable with new ones while the learner keeps changing the adapter.

use std::path::Path;

use candle_core::{Device, D};
use image::buffer::ConvertBuffer;
use image::{RgbImage, RgbaImage};

use super::{ImageEncoder, MemoryError};
use crate::inference::model::processor::ImageProcessor;
use crate::inference::model::vlm::VisionTower;

const LOAD: &str = "load the policy's vision tower";
const ENCODE: &str = "encode screenshots with the policy's vision tower";

/// Screens per forward: the tower's attention is per image, so chunks bound memory only.
const CHUNK: usize = 8;

pub struct PolicyVisionEncoder {
    tower: VisionTower,
    processor: ImageProcessor,
    name: String,
    device: Device,
}

impl PolicyVisionEncoder {
    /// The tower of the checkpoint in `dir` (config.json, safetensors, the processor config).
    pub fn load(dir: &Path) -> Result<PolicyVisionEncoder, MemoryError> {
        PolicyVisionEncoder::load_on(dir, &Device::Cpu)
    }

    /// The tower of `dir` on `device` (the policy's `--device`).
    pub fn load_on(dir: &Path, device: &Device) -> Result<PolicyVisionEncoder, MemoryError> {
        let unsupported = |reason: String| MemoryError::Unsupported {
            op: LOAD,
            path: dir.to_path_buf(),
            reason,
        };
        let tower = VisionTower::load(dir, device).map_err(|e| unsupported(e.to_string()))?;
        let processor = ImageProcessor::from_dir(dir).map_err(|e| unsupported(e.to_string()))?;
        let tag = dir
            .file_name()
            .map_or_else(|| "checkpoint".into(), |n| n.to_string_lossy().into_owned());
        Ok(PolicyVisionEncoder {
            name: format!(
                "qwen25vl-vision:{tag}:{}",
                tower.config.vision.out_hidden_size
            ),
            tower,
            processor,
            device: device.clone(),
        })
    }
}

impl ImageEncoder for PolicyVisionEncoder {
    fn dim(&self) -> usize {
        self.tower.config.vision.out_hidden_size
    }

    fn encode_batch(&self, images: &[&RgbaImage]) -> Result<Vec<Vec<f32>>, MemoryError> {
        let invalid = |e: String| MemoryError::Invalid(format!("{ENCODE}: {e}"));
        let mut out = Vec::with_capacity(images.len());
        for chunk in images.chunks(CHUNK) {
            let prepared = chunk
                .iter()
                .map(|img| {
                    let rgb: RgbImage = (*img).convert();
                    self.processor.preprocess(&rgb, &self.device)
                })
                .collect::<Result<Vec<_>, _>>()
                .map_err(|e| invalid(e.to_string()))?;
            let tokens = self
                .tower
                .forward(&prepared)
                .map_err(|e| invalid(e.to_string()))?;
            for t in tokens {
                let pooled = t
                    .mean(0)
                    .and_then(|m| {
                        let norm = m.sqr()?.sum_keepdim(D::Minus1)?.sqrt()?;
                        m.broadcast_div(&(norm + 1e-12)?)
                    })
                    .and_then(|m| m.to_vec1::<f32>())
                    .map_err(|source| MemoryError::Model { op: ENCODE, source })?;
                out.push(pooled);
            }
        }
        Ok(out)
    }

    fn name(&self) -> &str {
        &self.name
    }
}
