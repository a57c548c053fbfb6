//! Qwen2.5-VL `config.json`, in both layouts users have: the published checkpoints
//! (Qwen2.5-VL-3B/7B, UI-TARS-1.5) keep the text fields at the top level with
//! `rope_scaling: {"type": "mrope", "mrope_section": [...]}`, while transformers 5 writes a
//! nested `text_config` with `rope_parameters`. Both parse into one typed [`Config`], checked
//! once so the layers never re-check shapes.

use std::path::Path;

use candle_nn::Activation;
use serde::{Deserialize, Serialize};
use serde_json::Value;

use super::ModelError;

const PARSE: &str = "parse Qwen2.5-VL config";

/// The Qwen2 decoder's settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TextConfig {
    pub vocab_size: usize,
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    pub num_key_value_heads: usize,
    pub hidden_act: Activation,
    pub max_position_embeddings: usize,
    pub rms_norm_eps: f64,
    pub rope_theta: f64,
    /// Rotary frequencies given to the temporal, height and width positions; they sum to
    /// `head_dim / 2`.
    pub mrope_section: [usize; 3],
}

impl TextConfig {
    pub fn head_dim(&self) -> usize {
        self.hidden_size / self.num_attention_heads
    }
}

/// The vision tower's settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct VisionConfig {
    pub depth: usize,
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub num_heads: usize,
    pub in_channels: usize,
    pub patch_size: usize,
    pub spatial_merge_size: usize,
    pub temporal_patch_size: usize,
    /// Side of an attention window in pixels (112 in the published checkpoints).
    pub window_size: usize,
    /// Blocks that attend over the whole image; the others attend within windows.
    pub fullatt_block_indexes: Vec<usize>,
    pub out_hidden_size: usize,
    pub hidden_act: Activation,
    pub rope_theta: f64,
    pub tokens_per_second: f64,
}

impl VisionConfig {
    pub fn head_dim(&self) -> usize {
        self.hidden_size / self.num_heads
    }

    /// Input values per patch: channels x temporal x patch x patch.
    pub fn patch_dim(&self) -> usize {
        self.in_channels * self.temporal_patch_size * self.patch_size * self.patch_size
    }
}

/// A whole Qwen2.5-VL.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Config {
    pub text: TextConfig,
    pub vision: VisionConfig,
    pub image_token_id: u32,
    pub video_token_id: u32,
    pub vision_start_token_id: u32,
    pub vision_end_token_id: u32,
    pub tie_word_embeddings: bool,
    /// Tokens that end a generation by default (`eos_token_id`, one or a list).
    pub eos_token_ids: Vec<u32>,
}

impl Config {
    /// Reads and validates a `config.json`.
    pub fn from_file(path: &Path) -> Result<Config, ModelError> {
        let text = super::read_text(PARSE, path)?;
        Config::from_json_str(&text, path)
    }

    /// Parses either layout; `path` only names the file in errors.
    pub fn from_json_str(json: &str, path: &Path) -> Result<Config, ModelError> {
        let err = |detail: String| ModelError::Config {
            op: PARSE,
            path: path.to_path_buf(),
            detail,
        };
        let root: Value = serde_json::from_str(json).map_err(|e| err(e.to_string()))?;
        let root = root
            .as_object()
            .ok_or_else(|| err("not a JSON object".into()))?;
        // transformers 5 nests the decoder's fields; the published layout has them at the top.
        let text = match root.get("text_config") {
            Some(Value::Object(t)) => t,
            Some(_) => return Err(err("`text_config` is not an object".into())),
            None => root,
        };
        let vision = match root.get("vision_config") {
            Some(Value::Object(v)) => v,
            _ => return Err(err("missing field `vision_config` (an object)".into())),
        };
        let fields = Fields { err: &err };

        let rope = text
            .get("rope_parameters")
            .or_else(|| text.get("rope_scaling"))
            .or_else(|| root.get("rope_scaling"))
            .and_then(Value::as_object);
        let mrope: Vec<usize> = match rope.and_then(|r| r.get("mrope_section")) {
            Some(v) => serde_json::from_value(v.clone())
                .map_err(|e| err(format!("field `mrope_section`: {e}")))?,
            None => return Err(err("missing field `rope_scaling.mrope_section` (or `text_config.rope_parameters.mrope_section`)".into())),
        };
        let mrope_section: [usize; 3] = mrope.try_into().map_err(|v: Vec<usize>| {
            err(format!(
                "field `mrope_section` has {} entries, not 3",
                v.len()
            ))
        })?;
        let rope_theta = match rope.and_then(|r| r.get("rope_theta")) {
            Some(v) => v.as_f64(),
            None => text.get("rope_theta").and_then(Value::as_f64),
        }
        .unwrap_or(1_000_000.0);

        let heads: usize = fields.get(text, "num_attention_heads")?;
        let text_cfg = TextConfig {
            vocab_size: fields.get(text, "vocab_size")?,
            hidden_size: fields.get(text, "hidden_size")?,
            intermediate_size: fields.get(text, "intermediate_size")?,
            num_hidden_layers: fields.get(text, "num_hidden_layers")?,
            num_attention_heads: heads,
            num_key_value_heads: fields.opt(text, "num_key_value_heads")?.unwrap_or(heads),
            hidden_act: fields.opt(text, "hidden_act")?.unwrap_or(Activation::Silu),
            max_position_embeddings: fields
                .opt(text, "max_position_embeddings")?
                .unwrap_or(32768),
            rms_norm_eps: fields.opt(text, "rms_norm_eps")?.unwrap_or(1e-6),
            rope_theta,
            mrope_section,
        };
        let vision_rope_theta = vision
            .get("rope_parameters")
            .and_then(|r| r.get("rope_theta"))
            .and_then(Value::as_f64)
            .unwrap_or(10_000.0);
        let vision_cfg = VisionConfig {
            depth: fields.get(vision, "depth")?,
            hidden_size: fields.get(vision, "hidden_size")?,
            intermediate_size: fields.get(vision, "intermediate_size")?,
            num_heads: fields.get(vision, "num_heads")?,
            // The published checkpoints spell it `in_chans`.
            in_channels: match fields.opt(vision, "in_channels")? {
                Some(c) => c,
                None => fields.opt(vision, "in_chans")?.unwrap_or(3),
            },
            patch_size: fields.opt(vision, "patch_size")?.unwrap_or(14),
            spatial_merge_size: fields.opt(vision, "spatial_merge_size")?.unwrap_or(2),
            temporal_patch_size: fields.opt(vision, "temporal_patch_size")?.unwrap_or(2),
            window_size: fields.opt(vision, "window_size")?.unwrap_or(112),
            fullatt_block_indexes: fields
                .opt(vision, "fullatt_block_indexes")?
                .unwrap_or_else(|| vec![7, 15, 23, 31]),
            out_hidden_size: fields.get(vision, "out_hidden_size")?,
            hidden_act: fields
                .opt(vision, "hidden_act")?
                .unwrap_or(Activation::Silu),
            rope_theta: vision_rope_theta,
            tokens_per_second: fields.opt(vision, "tokens_per_second")?.unwrap_or(2.0),
        };
        let eos: Option<Value> = text
            .get("eos_token_id")
            .or_else(|| root.get("eos_token_id"))
            .cloned();
        let eos_token_ids =
            match eos {
                None | Some(Value::Null) => Vec::new(),
                Some(Value::Array(ids)) => serde_json::from_value(Value::Array(ids))
                    .map_err(|e| err(format!("field `eos_token_id`: {e}")))?,
                Some(v) => vec![serde_json::from_value(v)
                    .map_err(|e| err(format!("field `eos_token_id`: {e}")))?],
            };
        let tie = root
            .get("tie_word_embeddings")
            .or_else(|| text.get("tie_word_embeddings"))
            .and_then(Value::as_bool)
            .unwrap_or(false);
        let config = Config {
            text: text_cfg,
            vision: vision_cfg,
            image_token_id: fields.opt(root, "image_token_id")?.unwrap_or(151_655),
            video_token_id: fields.opt(root, "video_token_id")?.unwrap_or(151_656),
            vision_start_token_id: fields
                .opt(root, "vision_start_token_id")?
                .unwrap_or(151_652),
            vision_end_token_id: fields.opt(root, "vision_end_token_id")?.unwrap_or(151_653),
            tie_word_embeddings: tie,
            eos_token_ids,
        };
        config.validate().map_err(err)?;
        Ok(config)
    }

    /// The shape rules the layers rely on.
    pub fn validate(&self) -> Result<(), String> {
        let t = &self.text;
        let v = &self.vision;
        if t.num_attention_heads == 0 || !t.hidden_size.is_multiple_of(t.num_attention_heads) {
            return Err(format!(
                "`hidden_size` {} is not a multiple of `num_attention_heads` {}",
                t.hidden_size, t.num_attention_heads
            ));
        }
        if t.num_key_value_heads == 0
            || !t.num_attention_heads.is_multiple_of(t.num_key_value_heads)
        {
            return Err(format!(
                "`num_attention_heads` {} is not a multiple of `num_key_value_heads` {}",
                t.num_attention_heads, t.num_key_value_heads
            ));
        }
        if t.mrope_section.iter().sum::<usize>() * 2 != t.head_dim() {
            return Err(format!(
                "`mrope_section` {:?} must sum to head_dim / 2 = {}",
                t.mrope_section,
                t.head_dim() / 2
            ));
        }
        if v.num_heads == 0
            || !v.hidden_size.is_multiple_of(v.num_heads)
            || !v.head_dim().is_multiple_of(4)
        {
            return Err(format!(
                "vision `hidden_size` {} / `num_heads` {} must give a head_dim divisible by 4",
                v.hidden_size, v.num_heads
            ));
        }
        if v.out_hidden_size != t.hidden_size {
            return Err(format!(
                "vision `out_hidden_size` {} differs from the text `hidden_size` {}",
                v.out_hidden_size, t.hidden_size
            ));
        }
        let unit = v.spatial_merge_size * v.patch_size;
        if v.spatial_merge_size == 0 || v.window_size < unit || !v.window_size.is_multiple_of(unit)
        {
            return Err(format!(
                "vision `window_size` {} must be a positive multiple of spatial_merge_size x patch_size = {unit}",
                v.window_size
            ));
        }
        if let Some(&b) = v.fullatt_block_indexes.iter().find(|&&b| b >= v.depth) {
            return Err(format!(
                "`fullatt_block_indexes` names block {b} of {}",
                v.depth
            ));
        }
        for (name, id) in [
            ("image_token_id", self.image_token_id),
            ("vision_start_token_id", self.vision_start_token_id),
            ("vision_end_token_id", self.vision_end_token_id),
        ] {
            if id as usize >= t.vocab_size {
                return Err(format!(
                    "`{name}` {id} is outside the vocabulary ({})",
                    t.vocab_size
                ));
            }
        }
        Ok(())
    }
}

/// Typed field access with errors that name the field.
struct Fields<'a, E: Fn(String) -> ModelError> {
    err: &'a E,
}

impl<E: Fn(String) -> ModelError> Fields<'_, E> {
    fn opt<T: serde::de::DeserializeOwned>(
        &self,
        obj: &serde_json::Map<String, Value>,
        name: &str,
    ) -> Result<Option<T>, ModelError> {
        match obj.get(name) {
            None | Some(Value::Null) => Ok(None),
            Some(v) => serde_json::from_value(v.clone())
                .map(Some)
                .map_err(|e| (self.err)(format!("field `{name}`: {e}"))),
        }
    }

    fn get<T: serde::de::DeserializeOwned>(
        &self,
        obj: &serde_json::Map<String, Value>,
        name: &str,
    ) -> Result<T, ModelError> {
        self.opt(obj, name)?
            .ok_or_else(|| (self.err)(format!("missing field `{name}`")))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const NESTED: &str = include_str!("../../../tests/fixtures/qwen25vl-tiny/model/config.json");
    const FLAT: &str = include_str!("../../../tests/fixtures/qwen25vl-tiny/config-flat.json");

    #[test]
    fn both_layouts_parse_to_the_same_config() {
        let nested = Config::from_json_str(NESTED, Path::new("nested.json")).unwrap();
        let flat = Config::from_json_str(FLAT, Path::new("flat.json")).unwrap();
        assert_eq!(nested, flat);
        assert_eq!(nested.text.mrope_section, [2, 3, 3]);
        assert_eq!(nested.vision.fullatt_block_indexes, vec![1]);
        assert_eq!(nested.eos_token_ids, vec![402]);
    }

    #[test]
    fn both_layouts_of_the_second_fixture_parse_to_its_config() {
        let nested = Config::from_json_str(
            include_str!("../../../tests/fixtures/qwen25vl-tiny2/model/config.json"),
            Path::new("nested.json"),
        )
        .unwrap();
        let flat = Config::from_json_str(
            include_str!("../../../tests/fixtures/qwen25vl-tiny2/config-flat.json"),
            Path::new("flat.json"),
        )
        .unwrap();
        assert_eq!(nested, flat);
        assert_eq!(nested.text.mrope_section, [4, 6, 2]);
        assert_eq!(nested.text.rope_theta, 1e6);
        assert_eq!(
            nested.vision.rope_theta, 1e4,
            "the tower keeps its own theta"
        );
        assert_eq!(nested.vision.fullatt_block_indexes, vec![1, 3]);
        assert_eq!(nested.vision.window_size, 56);
    }

    #[test]
    fn bad_configs_name_the_field() {
        let mut v: Value = serde_json::from_str(NESTED).unwrap();
        v["text_config"]["hidden_size"] = Value::from("wide");
        let e = Config::from_json_str(&v.to_string(), Path::new("c.json")).unwrap_err();
        assert!(e.to_string().contains("`hidden_size`"), "{e}");
        assert!(e.to_string().contains("c.json"), "{e}");

        let mut v: Value = serde_json::from_str(NESTED).unwrap();
        v["text_config"]["rope_parameters"]["mrope_section"] = serde_json::json!([2, 3, 4]);
        let e = Config::from_json_str(&v.to_string(), Path::new("c.json")).unwrap_err();
        assert!(e.to_string().contains("mrope_section"), "{e}");

        let mut v: Value = serde_json::from_str(NESTED).unwrap();
        v.as_object_mut().unwrap().remove("vision_config");
        let e = Config::from_json_str(&v.to_string(), Path::new("c.json")).unwrap_err();
        assert!(e.to_string().contains("vision_config"), "{e}");
    }
}
