//! CLIP / SigLIP vision towers as ψ, for users who bring Hugging Face weights (no such weights
//! can be downloaded here; the tests build tiny random ones).

use std::path::Path;

use candle_core::{Device, Module, Tensor};
use candle_nn::Linear;
use candle_transformers::models::clip::text_model::Activation as ClipActivation;
use candle_transformers::models::clip::vision_model::{ClipVisionConfig, ClipVisionTransformer};
use candle_transformers::models::siglip;
use image::RgbaImage;

use super::{l2_normalize, mmap_weights, read_json, safetensors_files, ImageEncoder, MemoryError};

const LOAD: &str = "load vision encoder";
const ENCODE: &str = "encode screenshots with the vision encoder";
/// Screenshots per forward pass.
pub const VISION_CHUNK: usize = 16;
/// OpenAI CLIP's pixel statistics (SigLIP uses 0.5 / 0.5), verbatim from its preprocessing.
#[allow(clippy::excessive_precision)]
const CLIP_MEAN: [f32; 3] = [0.481_454_66, 0.457_827_5, 0.408_210_73];
#[allow(clippy::excessive_precision)]
const CLIP_STD: [f32; 3] = [0.268_629_54, 0.261_302_58, 0.275_777_11];

/// The `vision_config` of a Hugging Face CLIP checkpoint, with transformers' defaults.
#[derive(Debug, Clone, serde::Deserialize)]
pub struct ClipVisionFileConfig {
    #[serde(default = "defaults::hidden_size")]
    pub hidden_size: usize,
    #[serde(default = "defaults::intermediate_size")]
    pub intermediate_size: usize,
    #[serde(default = "defaults::layers")]
    pub num_hidden_layers: usize,
    #[serde(default = "defaults::heads")]
    pub num_attention_heads: usize,
    #[serde(default = "defaults::channels")]
    pub num_channels: usize,
    #[serde(default = "defaults::image_size")]
    pub image_size: usize,
    #[serde(default = "defaults::patch_size")]
    pub patch_size: usize,
    #[serde(default = "defaults::hidden_act")]
    pub hidden_act: String,
    pub projection_dim: Option<usize>,
}

mod defaults {
    pub fn hidden_size() -> usize {
        768
    }
    pub fn intermediate_size() -> usize {
        3072
    }
    pub fn layers() -> usize {
        12
    }
    pub fn heads() -> usize {
        12
    }
    pub fn channels() -> usize {
        3
    }
    pub fn image_size() -> usize {
        224
    }
    pub fn patch_size() -> usize {
        32
    }
    pub fn hidden_act() -> String {
        "quick_gelu".to_string()
    }
}

/// `preprocessor_config.json`: only the pixel statistics are read.
#[derive(serde::Deserialize)]
struct Preprocessor {
    image_mean: Option<[f32; 3]>,
    image_std: Option<[f32; 3]>,
}

enum Tower {
    Clip {
        model: ClipVisionTransformer,
        projection: Option<Linear>,
    },
    Siglip(siglip::VisionModel),
}

/// A CLIP or SigLIP vision tower from a Hugging Face directory (`config.json`, safetensors,
/// optionally `preprocessor_config.json`), run on the CPU.
///
/// `model_type` `clip` / `clip_vision_model` gives the pooled CLS output through
/// `visual_projection` when the checkpoint has one; `siglip` / `siglip_vision_model` gives the
/// attention-pooling head's output. Screenshots are resized to the square input (squashed, not
/// centre-cropped: a crop would cut a tall phone screen's top and bottom) and normalised with
/// the checkpoint's pixel statistics.
pub struct ClipVisionEncoder {
    tower: Tower,
    image_size: u32,
    filter: image::imageops::FilterType,
    mean: [f32; 3],
    std: [f32; 3],
    dim: usize,
    name: String,
}

impl ClipVisionEncoder {
    pub fn load(dir: impl AsRef<Path>) -> Result<ClipVisionEncoder, MemoryError> {
        let dir = dir.as_ref();
        let config_path = dir.join("config.json");
        let config: serde_json::Value = read_json(LOAD, &config_path)?;
        let model_type = config
            .get("model_type")
            .and_then(|t| t.as_str())
            .unwrap_or("")
            .to_string();
        let section = config.get("vision_config").unwrap_or(&config).clone();
        let bad_config = |source| MemoryError::Config {
            op: LOAD,
            path: config_path.clone(),
            source,
        };
        let unsupported = |reason: String| MemoryError::Unsupported {
            op: LOAD,
            path: config_path.clone(),
            reason,
        };

        let files = safetensors_files(LOAD, dir)?;
        let vb = mmap_weights(LOAD, &files)?;
        let weights_err = |source| MemoryError::Weights {
            op: LOAD,
            path: files[0].clone(),
            source,
        };
        if !vb.contains_tensor("vision_model.embeddings.patch_embedding.weight") {
            return Err(unsupported(
                "the weights hold no vision_model.embeddings.patch_embedding.weight".into(),
            ));
        }

        let (tower, image_size, dim, filter, mean, std) = match model_type.as_str() {
            "clip" | "clip_vision_model" => {
                let c: ClipVisionFileConfig =
                    serde_json::from_value(section).map_err(bad_config)?;
                if c.hidden_act != "quick_gelu" {
                    return Err(unsupported(format!(
                        "hidden_act {:?} (candle's CLIP supports quick_gelu only)",
                        c.hidden_act
                    )));
                }
                // candle substitutes a random class embedding when the tensor is missing, which
                // would make every load embed differently.
                if !vb.contains_tensor("vision_model.embeddings.class_embedding") {
                    return Err(unsupported(
                        "the weights hold no vision_model.embeddings.class_embedding".into(),
                    ));
                }
                let projection_dim = config
                    .get("projection_dim")
                    .and_then(|p| p.as_u64())
                    .map(|p| p as usize)
                    .or(c.projection_dim)
                    .unwrap_or(c.hidden_size);
                let candle_cfg = ClipVisionConfig {
                    embed_dim: c.hidden_size,
                    activation: ClipActivation::QuickGelu,
                    intermediate_size: c.intermediate_size,
                    num_hidden_layers: c.num_hidden_layers,
                    num_attention_heads: c.num_attention_heads,
                    projection_dim,
                    num_channels: c.num_channels,
                    image_size: c.image_size,
                    patch_size: c.patch_size,
                };
                let model = ClipVisionTransformer::new(vb.pp("vision_model"), &candle_cfg)
                    .map_err(weights_err)?;
                let (projection, dim) = if vb.contains_tensor("visual_projection.weight") {
                    let p = candle_nn::linear_no_bias(
                        c.hidden_size,
                        projection_dim,
                        vb.pp("visual_projection"),
                    )
                    .map_err(weights_err)?;
                    (Some(p), projection_dim)
                } else {
                    (None, c.hidden_size)
                };
                (
                    Tower::Clip { model, projection },
                    c.image_size,
                    dim,
                    image::imageops::FilterType::CatmullRom,
                    CLIP_MEAN,
                    CLIP_STD,
                )
            }
            "siglip" | "siglip_vision_model" => {
                let c: siglip::VisionConfig =
                    serde_json::from_value(section).map_err(bad_config)?;
                if !vb.contains_tensor("vision_model.head.probe") {
                    return Err(unsupported(
                        "a SigLIP checkpoint without its pooling head (vision_model.head.*)".into(),
                    ));
                }
                let model =
                    siglip::VisionModel::new(&c, true, vb.pp("vision_model")).map_err(weights_err)?;
                (
                    Tower::Siglip(model),
                    c.image_size,
                    c.hidden_size,
                    image::imageops::FilterType::Triangle,
                    [0.5; 3],
                    [0.5; 3],
                )
            }
            other => {
                return Err(unsupported(format!(
                    "model_type {other:?} (expected clip, clip_vision_model, siglip or siglip_vision_model)"
                )))
            }
        };

        let pre_path = dir.join("preprocessor_config.json");
        let (mean, std) = if pre_path.is_file() {
            let p: Preprocessor = read_json(LOAD, &pre_path)?;
            (p.image_mean.unwrap_or(mean), p.image_std.unwrap_or(std))
        } else {
            (mean, std)
        };
        let name = format!(
            "{model_type}:{}",
            dir.file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default()
        );
        Ok(ClipVisionEncoder {
            tower,
            image_size: u32::try_from(image_size).map_err(|_| unsupported("image_size".into()))?,
            filter,
            mean,
            std,
            dim,
            name,
        })
    }

    /// The batch as a normalised `(n, 3, s, s)` tensor.
    fn pixels(&self, images: &[&RgbaImage]) -> candle_core::Result<Tensor> {
        let s = self.image_size;
        let plane = (s * s) as usize;
        let mut data = Vec::with_capacity(images.len() * 3 * plane);
        for img in images {
            let small = image::imageops::resize(*img, s, s, self.filter);
            let start = data.len();
            data.resize(start + 3 * plane, 0.0f32);
            for (i, p) in small.pixels().enumerate() {
                for (c, &v) in p.0[..3].iter().enumerate() {
                    data[start + c * plane + i] =
                        (f32::from(v) / 255.0 - self.mean[c]) / self.std[c];
                }
            }
        }
        Tensor::from_vec(
            data,
            (images.len(), 3, s as usize, s as usize),
            &Device::Cpu,
        )
    }

    fn forward_chunk(&self, images: &[&RgbaImage]) -> candle_core::Result<Vec<Vec<f32>>> {
        let pixels = self.pixels(images)?;
        let out = match &self.tower {
            Tower::Clip { model, projection } => {
                let pooled = model.forward(&pixels)?;
                match projection {
                    Some(p) => p.forward(&pooled)?,
                    None => pooled,
                }
            }
            Tower::Siglip(model) => model.forward(&pixels)?,
        };
        let mut rows = out.to_vec2::<f32>()?;
        rows.iter_mut().for_each(|r| l2_normalize(r));
        Ok(rows)
    }
}

impl ImageEncoder for ClipVisionEncoder {
    fn dim(&self) -> usize {
        self.dim
    }

    fn encode_batch(&self, images: &[&RgbaImage]) -> Result<Vec<Vec<f32>>, MemoryError> {
        let mut out = Vec::with_capacity(images.len());
        for chunk in images.chunks(VISION_CHUNK) {
            out.extend(
                self.forward_chunk(chunk)
                    .map_err(|source| MemoryError::Model { op: ENCODE, source })?,
            );
        }
        Ok(out)
    }

    fn name(&self) -> &str {
        &self.name
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::memory::encoders::dot;
    use candle_core::DType;
    use candle_nn::{VarBuilder, VarMap};

    /// A screenshot-shaped test image: a coloured header over a striped body.
    fn synthetic(seed: u8) -> RgbaImage {
        RgbaImage::from_fn(90, 200, |x, y| {
            if y < 30 {
                image::Rgba([seed.wrapping_mul(37), 80, 200u8.wrapping_sub(seed), 255])
            } else if (y / 12 + u32::from(seed)) % 3 == 0 {
                image::Rgba([230, 230, 230, 255])
            } else {
                image::Rgba([255, (x * 2) as u8, 255, 255])
            }
        })
    }

    fn temp_dir(tag: &str) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("sega-{tag}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        dir
    }

    /// Writes a tiny random CLIP checkpoint (HF names) into `dir`.
    fn write_tiny_clip(dir: &Path) {
        let config = serde_json::json!({
            "model_type": "clip",
            "projection_dim": 16,
            "vision_config": {
                "hidden_size": 32, "intermediate_size": 64, "num_hidden_layers": 2,
                "num_attention_heads": 4, "image_size": 32, "patch_size": 8,
                "hidden_act": "quick_gelu"
            }
        });
        std::fs::write(dir.join("config.json"), config.to_string()).expect("config");
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        vb.pp("vision_model.embeddings")
            .get_with_hints(
                32,
                "class_embedding",
                candle_nn::Init::Randn {
                    mean: 0.0,
                    stdev: 1.0,
                },
            )
            .expect("class embedding");
        let cfg = ClipVisionConfig {
            embed_dim: 32,
            activation: ClipActivation::QuickGelu,
            intermediate_size: 64,
            num_hidden_layers: 2,
            num_attention_heads: 4,
            projection_dim: 16,
            num_channels: 3,
            image_size: 32,
            patch_size: 8,
        };
        ClipVisionTransformer::new(vb.pp("vision_model"), &cfg).expect("tiny clip");
        candle_nn::linear_no_bias(32, 16, vb.pp("visual_projection")).expect("projection");
        varmap.save(dir.join("model.safetensors")).expect("save");
    }

    fn check_tower(enc: &ClipVisionEncoder, again: &ClipVisionEncoder, dim: usize) {
        assert_eq!(enc.dim(), dim);
        let imgs: Vec<RgbaImage> = (0..5).map(synthetic).collect();
        let refs: Vec<&RgbaImage> = imgs.iter().collect();
        let v = enc.encode_batch(&refs).expect("encode");
        assert_eq!(v.len(), 5);
        for x in &v {
            assert_eq!(x.len(), dim);
            assert!((dot(x, x) - 1.0).abs() < 1e-5, "not unit norm");
        }
        assert_eq!(v, enc.encode_batch(&refs).expect("encode again"));
        let reloaded = again.encode_batch(&refs).expect("reloaded");
        let worst = v
            .iter()
            .flatten()
            .zip(reloaded.iter().flatten())
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        assert!(worst < 1e-6, "a reload embeds differently by {worst}");
        for (i, img) in refs.iter().enumerate() {
            let one = enc.encode_batch(&[*img]).expect("single").remove(0);
            let d = one
                .iter()
                .zip(&v[i])
                .map(|(a, b)| (a - b).abs())
                .fold(0.0f32, f32::max);
            assert!(d < 1e-5, "batch differs from single by {d}");
        }
        assert!(dot(&v[0], &v[1]) < 0.9999, "different images embed alike");
    }

    #[test]
    fn tiny_random_clip_loads_and_embeds() {
        let dir = temp_dir("tiny-clip");
        write_tiny_clip(&dir);
        let enc = ClipVisionEncoder::load(&dir).expect("load");
        let again = ClipVisionEncoder::load(&dir).expect("load again");
        assert_eq!(
            enc.name(),
            format!("clip:{}", dir.file_name().unwrap().to_string_lossy())
        );
        check_tower(&enc, &again, 16);
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn tiny_random_siglip_loads_and_embeds() {
        let dir = temp_dir("tiny-siglip");
        let vision = serde_json::json!({
            "hidden_size": 32, "intermediate_size": 64, "num_hidden_layers": 2,
            "num_attention_heads": 4, "image_size": 32, "patch_size": 8
        });
        let config = serde_json::json!({ "model_type": "siglip", "vision_config": vision });
        std::fs::write(dir.join("config.json"), config.to_string()).expect("config");
        let cfg: siglip::VisionConfig = serde_json::from_value(vision).expect("vision config");
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        // candle reads these with `get`, which a VarMap fills with zeros: the pooled output
        // would not depend on the image.
        let randn = candle_nn::Init::Randn {
            mean: 0.0,
            stdev: 0.2,
        };
        let head = vb.pp("vision_model.head");
        head.get_with_hints((1, 1, 32), "probe", randn)
            .expect("probe");
        head.get_with_hints((96, 32), "attention.in_proj_weight", randn)
            .expect("in_proj");
        siglip::VisionModel::new(&cfg, true, vb.pp("vision_model")).expect("tiny siglip");
        varmap.save(dir.join("model.safetensors")).expect("save");
        let enc = ClipVisionEncoder::load(&dir).expect("load");
        let again = ClipVisionEncoder::load(&dir).expect("load again");
        check_tower(&enc, &again, 32);
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn vision_load_errors_are_clear() {
        let dir = temp_dir("bad-vision");
        let err = ClipVisionEncoder::load(&dir).err().expect("empty dir");
        assert_eq!(err.kind(), "missing_file");
        assert!(err.to_string().contains("config.json"), "{err}");
        std::fs::write(dir.join("config.json"), r#"{"model_type":"clip"}"#).expect("config");
        let err = ClipVisionEncoder::load(&dir).err().expect("no weights");
        assert_eq!(err.kind(), "missing_file");
        assert!(err.to_string().contains("model.safetensors"), "{err}");
        std::fs::write(dir.join("model.safetensors"), b"garbage").expect("weights");
        let err = ClipVisionEncoder::load(&dir).err().expect("bad weights");
        assert_eq!(err.kind(), "weights");
        assert!(err.to_string().contains("model.safetensors"), "{err}");
        write_tiny_clip(&dir);
        std::fs::write(dir.join("config.json"), r#"{"model_type":"vit"}"#).expect("config");
        let err = ClipVisionEncoder::load(&dir)
            .err()
            .expect("unknown model type");
        assert_eq!(err.kind(), "unsupported");
        assert!(err.to_string().contains("\"vit\""), "{err}");
        let gelu = r#"{"model_type":"clip","vision_config":{"hidden_act":"gelu"}}"#;
        std::fs::write(dir.join("config.json"), gelu).expect("config");
        let err = ClipVisionEncoder::load(&dir)
            .err()
            .expect("unsupported activation");
        assert_eq!(err.kind(), "unsupported");
        std::fs::remove_dir_all(&dir).ok();
    }
}
