//! The Qwen2-VL image processor: smart resize (both sides multiples of patch x merge, the area
//! kept between `min_pixels` and `max_pixels`), CLIP mean/std normalisation, and patchify into
//! (patches, channels x temporal x patch x patch) rows in block-major order with the grid.
//!
//! Resampling uses the image crate's Catmull-Rom filter, the same cubic (a = -0.5) as PIL's
//! BICUBIC; PIL rounds to 8 bits between its two passes, so resized pixels can differ from the
//! reference by a grey level. An image already at its target size is not resampled.

use std::path::Path;

use candle_core::{Device, Tensor};
use image::imageops::FilterType;
use image::RgbImage;
use serde_json::Value;

use super::vision::{block_major, Grid};
use super::ModelError;

const PREPROCESS: &str = "preprocess image";
const LOAD: &str = "load image processor config";

/// CLIP's normalisation constants (OPENAI_CLIP_MEAN / STD).
pub const CLIP_MEAN: [f32; 3] = [0.481_454_66, 0.457_827_5, 0.408_210_73];
pub const CLIP_STD: [f32; 3] = [0.268_629_54, 0.261_302_6, 0.275_777_1];

/// The processor's settings (`preprocessor_config.json`, or the `image_processor` object of
/// transformers 5's `processor_config.json`).
#[derive(Clone, Debug, PartialEq)]
pub struct ImageProcessor {
    pub min_pixels: usize,
    pub max_pixels: usize,
    pub patch_size: usize,
    pub merge_size: usize,
    pub temporal_patch_size: usize,
    pub mean: [f32; 3],
    pub std: [f32; 3],
}

impl Default for ImageProcessor {
    fn default() -> Self {
        ImageProcessor {
            min_pixels: 56 * 56,
            max_pixels: 28 * 28 * 1280,
            patch_size: 14,
            merge_size: 2,
            temporal_patch_size: 2,
            mean: CLIP_MEAN,
            std: CLIP_STD,
        }
    }
}

/// A preprocessed image: pixel rows ready for the vision tower, and its patch grid.
#[derive(Clone, Debug)]
pub struct PreparedImage {
    /// (patches, channels x temporal x patch x patch), f32.
    pub pixels: Tensor,
    pub grid: Grid,
}

impl PreparedImage {
    /// Image tokens this image becomes in the prompt.
    pub fn tokens(&self, merge_size: usize) -> usize {
        self.grid.iter().product::<usize>() / (merge_size * merge_size)
    }
}

impl ImageProcessor {
    /// Reads the processor settings from a checkpoint directory; defaults when it has none.
    pub fn from_dir(dir: &Path) -> Result<ImageProcessor, ModelError> {
        for name in ["preprocessor_config.json", "processor_config.json"] {
            let path = dir.join(name);
            if !path.is_file() {
                continue;
            }
            let text = super::read_text(LOAD, &path)?;
            let err = |detail: String| ModelError::Config {
                op: LOAD,
                path: path.clone(),
                detail,
            };
            let v: Value = serde_json::from_str(&text).map_err(|e| err(e.to_string()))?;
            let v = v.get("image_processor").unwrap_or(&v);
            return ImageProcessor::from_json(v).map_err(err);
        }
        Ok(ImageProcessor::default())
    }

    fn from_json(v: &Value) -> Result<ImageProcessor, String> {
        let d = ImageProcessor::default();
        let int = |name: &str, dflt: usize| -> Result<usize, String> {
            match v.get(name) {
                None | Some(Value::Null) => Ok(dflt),
                Some(x) => x
                    .as_u64()
                    .map(|x| x as usize)
                    .ok_or_else(|| format!("field `{name}` is not a non-negative integer")),
            }
        };
        let triple = |name: &str, dflt: [f32; 3]| -> Result<[f32; 3], String> {
            match v.get(name) {
                None | Some(Value::Null) => Ok(dflt),
                Some(x) => {
                    serde_json::from_value(x.clone()).map_err(|e| format!("field `{name}`: {e}"))
                }
            }
        };
        // Published configs give min/max_pixels; transformers 5 writes size.{shortest,longest}_edge
        // holding the same pixel counts.
        let size = v.get("size");
        let edge = |key: &str| {
            size.and_then(|s| s.get(key))
                .and_then(Value::as_u64)
                .map(|x| x as usize)
        };
        let p = ImageProcessor {
            min_pixels: int("min_pixels", edge("shortest_edge").unwrap_or(d.min_pixels))?,
            max_pixels: int("max_pixels", edge("longest_edge").unwrap_or(d.max_pixels))?,
            patch_size: int("patch_size", d.patch_size)?,
            merge_size: int("merge_size", d.merge_size)?,
            temporal_patch_size: int("temporal_patch_size", d.temporal_patch_size)?,
            mean: triple("image_mean", d.mean)?,
            std: triple("image_std", d.std)?,
        };
        if p.patch_size == 0
            || p.merge_size == 0
            || p.temporal_patch_size == 0
            || p.min_pixels > p.max_pixels
        {
            return Err(format!("inconsistent sizes: {p:?}"));
        }
        Ok(p)
    }

    /// (height, width) after smart resize, as HF's `smart_resize` computes it.
    pub fn smart_resize(&self, height: usize, width: usize) -> Result<(usize, usize), ModelError> {
        let factor = (self.patch_size * self.merge_size) as f64;
        let (h, w) = (height as f64, width as f64);
        if height == 0 || width == 0 || h.max(w) / h.min(w) > 200.0 {
            return Err(ModelError::Input {
                op: PREPROCESS,
                detail: format!("image {width}x{height}: aspect ratio must be below 200"),
            });
        }
        // Python's round() rounds halves to even.
        let round = |x: f64| x.round_ties_even();
        let mut hb = round(h / factor) * factor;
        let mut wb = round(w / factor) * factor;
        if hb * wb > self.max_pixels as f64 {
            let beta = (h * w / self.max_pixels as f64).sqrt();
            hb = factor.max((h / beta / factor).floor() * factor);
            wb = factor.max((w / beta / factor).floor() * factor);
        } else if hb * wb < self.min_pixels as f64 {
            let beta = (self.min_pixels as f64 / (h * w)).sqrt();
            hb = (h * beta / factor).ceil() * factor;
            wb = (w * beta / factor).ceil() * factor;
        }
        Ok((hb as usize, wb as usize))
    }

    /// Resize, normalise and patchify one image (a still image fills the temporal patch by
    /// repetition, as the reference does).
    pub fn preprocess(&self, img: &RgbImage, device: &Device) -> Result<PreparedImage, ModelError> {
        let (h, w) = self.smart_resize(img.height() as usize, img.width() as usize)?;
        let resized;
        let img = if (img.height() as usize, img.width() as usize) == (h, w) {
            img
        } else {
            resized = image::imageops::resize(img, w as u32, h as u32, FilterType::CatmullRom);
            &resized
        };
        let (p, m, tp) = (self.patch_size, self.merge_size, self.temporal_patch_size);
        let (gh, gw) = (h / p, w / p);
        let row = 3 * tp * p * p;
        let mut data = Vec::with_capacity(gh * gw * row);
        // Normalised planes, channel-major.
        let mut planes = vec![0f32; 3 * h * w];
        for (x, y, px) in img.enumerate_pixels() {
            for c in 0..3 {
                let v = px.0[c] as f32 / 255.0;
                planes[c * h * w + y as usize * w + x as usize] = (v - self.mean[c]) / self.std[c];
            }
        }
        for (r, col) in block_major(gh, gw, m) {
            for c in 0..3 {
                for _ in 0..tp {
                    for dy in 0..p {
                        let base = c * h * w + (r * p + dy) * w + col * p;
                        data.extend_from_slice(&planes[base..base + p]);
                    }
                }
            }
        }
        let pixels = Tensor::from_vec(data, (gh * gw, row), device)
            .map_err(ModelError::candle(PREPROCESS))?;
        Ok(PreparedImage {
            pixels,
            grid: [1, gh, gw],
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn smart_resize_matches_the_reference_rules() {
        let p = ImageProcessor::default();
        assert_eq!(p.smart_resize(112, 84).unwrap(), (112, 84));
        // Rounded to multiples of 28.
        assert_eq!(p.smart_resize(100, 150).unwrap(), (112, 140));
        // Halves round to even, as Python does: 42/28 = 1.5 -> 2, 70/28 = 2.5 -> 2.
        assert_eq!(p.smart_resize(70, 42).unwrap(), (56, 56));
        // Too small: scaled up to min_pixels.
        assert_eq!(p.smart_resize(45, 60).unwrap(), (56, 56));
        // Too large: scaled down under max_pixels.
        let (h, w) = p.smart_resize(2400, 1080).unwrap();
        assert!(
            h * w <= p.max_pixels && h % 28 == 0 && w % 28 == 0,
            "{h}x{w}"
        );
        assert!(p.smart_resize(1, 300).is_err());
    }

    #[test]
    fn processor_config_reads_both_layouts() {
        let v: Value =
            serde_json::json!({"min_pixels": 3136, "max_pixels": 12845056, "patch_size": 14});
        let p = ImageProcessor::from_json(&v).unwrap();
        assert_eq!((p.min_pixels, p.max_pixels), (3136, 12845056));
        let v: Value = serde_json::json!({"size": {"shortest_edge": 100, "longest_edge": 5000}});
        let p = ImageProcessor::from_json(&v).unwrap();
        assert_eq!((p.min_pixels, p.max_pixels), (100, 5000));
        let v: Value = serde_json::json!({"patch_size": "14"});
        assert!(ImageProcessor::from_json(&v)
            .unwrap_err()
            .contains("patch_size"));
    }
}
