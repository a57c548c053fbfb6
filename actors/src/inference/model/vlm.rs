//! Qwen2.5-VL: the vision tower's image tokens spliced into the decoder's embeddings at the
//! `<|image_pad|>` positions, then the decoder over a packed batch.

use candle_core::{Device, Tensor};
use candle_nn::VarBuilder;

use super::chat::rope_positions;
use super::config::Config;
use super::lora::{merge_all, LoraAdapters, LoraConfig, Proj};
use super::prefix::{image_salt, Salt};
use super::processor::PreparedImage;
use super::text::{KvCache, Positions, TextModel};
use super::vision::VisionModel;
use super::{Kernels, ModelError};

const FORWARD: &str = "Qwen2.5-VL forward";

/// Where a checkpoint keeps its parts: the published layout (`model.*`, `visual.*`) or the
/// one transformers 4.52+ uses in memory (`model.language_model.*`, `model.visual.*`).
fn prefixes(vb: &VarBuilder) -> (&'static str, &'static str) {
    if vb.contains_tensor("model.language_model.embed_tokens.weight") {
        ("model.language_model", "model.visual")
    } else {
        ("model", "visual")
    }
}

/// The vision tower alone (its weights memory-mapped, the decoder's never read): the policy's
/// own screen features, e.g. TTME's ψ.
pub struct VisionTower {
    pub config: Config,
    vision: VisionModel,
}

impl VisionTower {
    /// The tower of the checkpoint in `dir`.
    pub fn load(dir: &std::path::Path, device: &Device) -> Result<VisionTower, ModelError> {
        let config = Config::from_file(&dir.join("config.json"))?;
        let vb = super::tensors::var_builder(dir, candle_core::DType::F32, device)?;
        let (_, vision_prefix) = prefixes(&vb);
        let mut vision = VisionModel::new(&config.vision, vb.pp(vision_prefix))
            .map_err(ModelError::candle("build the Qwen2.5-VL vision tower"))?;
        vision
            .prepare_inference()
            .map_err(ModelError::candle("prepare the vision tower"))?;
        Ok(VisionTower { config, vision })
    }

    /// Merged image tokens of each image, (tokens_i, out_hidden) per image, in order.
    pub fn forward(&self, images: &[PreparedImage]) -> Result<Vec<Tensor>, ModelError> {
        let err = ModelError::candle("run the vision tower");
        if images.is_empty() {
            return Ok(Vec::new());
        }
        let grids: Vec<_> = images.iter().map(|i| i.grid).collect();
        let pixels =
            Tensor::cat(&images.iter().map(|i| &i.pixels).collect::<Vec<_>>(), 0).map_err(err)?;
        let rows = self
            .vision
            .forward(&pixels, &grids, Kernels::Fused)
            .map_err(ModelError::candle("run the vision tower"))?;
        let merge = self.config.vision.spatial_merge_size;
        let mut at = 0;
        let mut out = Vec::with_capacity(images.len());
        for img in images {
            let n = img.tokens(merge);
            out.push(
                rows.narrow(0, at, n)
                    .map_err(ModelError::candle("run the vision tower"))?,
            );
            at += n;
        }
        Ok(out)
    }
}

/// The whole model.
pub struct Qwen25Vl {
    pub config: Config,
    vision: VisionModel,
    text: TextModel,
}

/// One sequence's prompt, ready for prefill.
#[derive(Clone, Debug)]
pub struct Prompt {
    pub ids: Vec<u32>,
    pub images: Vec<PreparedImage>,
}

impl Qwen25Vl {
    pub fn new(config: &Config, vb: VarBuilder) -> Result<Qwen25Vl, ModelError> {
        let (text_prefix, vision_prefix) = prefixes(&vb);
        let build = ModelError::candle("build Qwen2.5-VL from weights");
        let vision = VisionModel::new(&config.vision, vb.pp(vision_prefix));
        let vision = vision.map_err(build)?;
        let text = TextModel::new(
            &config.text,
            config.tie_word_embeddings,
            vb.pp(text_prefix),
            vb.pp("lm_head"),
        )
        .map_err(ModelError::candle("build Qwen2.5-VL from weights"))?;
        Ok(Qwen25Vl {
            config: config.clone(),
            vision,
            text,
        })
    }

    /// Every adaptable linear layer: the vision blocks' then the decoder's.
    pub fn projs(&self) -> Vec<&Proj> {
        let mut p = self.vision.projs();
        p.extend(self.text.projs());
        p
    }

    fn projs_mut(&mut self) -> Vec<&mut Proj> {
        let mut p = self.vision.projs_mut();
        p.extend(self.text.projs_mut());
        p
    }

    /// Fresh LoRA adapters for this model (B zero: the output is unchanged until trained).
    pub fn init_lora(&self, config: LoraConfig, seed: u64) -> Result<LoraAdapters, ModelError> {
        let dtype = self.text.dtype();
        LoraAdapters::init(config, &self.projs(), seed, self.device(), dtype)
    }

    /// Loads a PEFT adapter directory saved for this model.
    pub fn load_lora(&self, dir: &std::path::Path) -> Result<LoraAdapters, ModelError> {
        LoraAdapters::load(dir, &self.projs(), self.device(), self.text.dtype())
    }

    /// Routes the matching layers through `adapters` (sharing their tensors: training updates
    /// show without re-attaching).
    pub fn attach_lora(&mut self, adapters: &LoraAdapters) -> Result<(), ModelError> {
        adapters.attach(self.projs_mut())
    }

    /// Serving mode: transposed weight copies that make batched decode fast on the CPU. Only
    /// for models whose base weights no longer change (not a model built from trainable Vars).
    pub fn prepare_inference(&mut self) -> Result<(), ModelError> {
        let err = ModelError::candle("prepare model for inference");
        self.vision
            .prepare_inference()
            .map_err(ModelError::candle("prepare model for inference"))?;
        self.text.prepare_inference().map_err(err)
    }

    /// Back to the bare base model (a no-op on merged adapters, which are part of the base).
    pub fn detach_lora(&mut self) -> Result<(), ModelError> {
        for p in self.projs_mut() {
            p.detach();
        }
        Ok(())
    }

    /// Folds attached adapters into the base weights, for inference at base speed.
    pub fn merge_lora(&mut self) -> Result<(), ModelError> {
        merge_all(self.projs_mut())
    }

    pub fn text(&self) -> &TextModel {
        &self.text
    }

    pub fn device(&self) -> &Device {
        self.text.device()
    }

    /// A fresh, empty cache for one sequence.
    pub fn new_cache(&self) -> KvCache {
        KvCache::new(self.text.num_layers())
    }

    /// A fresh cache for a sequence of at most `tokens` tokens (its storage grows no further).
    pub fn new_cache_for(&self, tokens: usize) -> KvCache {
        KvCache::with_limit(self.text.num_layers(), tokens)
    }

    /// The prompt's embeddings, (tokens, hidden), with image tokens replaced by the tower's
    /// output, and its rotary positions and next free position.
    pub fn embed_prompt(
        &self,
        prompt: &Prompt,
        kernels: Kernels,
    ) -> Result<(Tensor, Positions, u32), ModelError> {
        let grids: Vec<_> = prompt.images.iter().map(|i| i.grid).collect();
        let (pos, next) = rope_positions(&self.config, &prompt.ids, &grids)?;
        let err = ModelError::candle(FORWARD);
        let text = self.text.embed(&prompt.ids).map_err(err)?;
        if prompt.images.is_empty() {
            return Ok((text, pos, next));
        }
        let pixels = Tensor::cat(
            &prompt.images.iter().map(|i| &i.pixels).collect::<Vec<_>>(),
            0,
        )
        .map_err(ModelError::candle(FORWARD))?;
        let vis = self
            .vision
            .forward(&pixels, &grids, kernels)
            .map_err(ModelError::candle(FORWARD))?;
        // Row i of the result: text row i, or the k-th vision row for the k-th image token.
        let n = prompt.ids.len() as u32;
        let mut k = 0u32;
        let index: Vec<u32> = prompt
            .ids
            .iter()
            .enumerate()
            .map(|(i, &id)| {
                if id == self.config.image_token_id {
                    k += 1;
                    n + k - 1
                } else {
                    i as u32
                }
            })
            .collect();
        let rows = vis.dim(0).map_err(ModelError::candle(FORWARD))?;
        if k as usize != rows {
            return Err(ModelError::Input {
                op: FORWARD,
                detail: format!("{k} image tokens in the prompt but the images give {rows}"),
            });
        }
        let index =
            Tensor::new(index.as_slice(), self.device()).map_err(ModelError::candle(FORWARD))?;
        let all = Tensor::cat(
            &[
                &text,
                &vis.to_dtype(text.dtype())
                    .map_err(ModelError::candle(FORWARD))?,
            ],
            0,
        )
        .and_then(|t| t.index_select(&index, 0))
        .map_err(ModelError::candle(FORWARD))?;
        Ok((all, pos, next))
    }

    /// [`Qwen25Vl::embed_prompt`] from token `start` on (the tokens before it are cached):
    /// the embeddings and positions of the rest of the prompt, and the next free position.
    /// The vision tower runs only if an image token is among the rest.
    pub fn embed_prompt_from(
        &self,
        prompt: &Prompt,
        start: usize,
        kernels: Kernels,
    ) -> Result<(Tensor, Positions, u32), ModelError> {
        let n = prompt.ids.len();
        if start == 0 || start > n {
            return self.embed_prompt(prompt, kernels);
        }
        let rest = &prompt.ids[start..];
        if !rest.contains(&self.config.image_token_id) {
            let grids: Vec<_> = prompt.images.iter().map(|i| i.grid).collect();
            let (pos, next) = rope_positions(&self.config, &prompt.ids, &grids)?;
            let e = self.text.embed(rest).map_err(ModelError::candle(FORWARD))?;
            return Ok((e, pos.tail(start), next));
        }
        let (all, pos, next) = self.embed_prompt(prompt, kernels)?;
        let rest = all
            .narrow(0, start, n - start)
            .map_err(ModelError::candle(FORWARD))?;
        Ok((rest, pos.tail(start), next))
    }

    /// The prompt's salts for prefix-cache keys: at each image's first token, the hash of
    /// that image's grid and pixels (image tokens share one id, so the ids alone cannot tell
    /// two screenshots apart).
    pub fn prefix_salts(&self, prompt: &Prompt) -> Result<Vec<Salt>, ModelError> {
        let merge = self.config.vision.spatial_merge_size;
        let mut images = prompt.images.iter();
        let mut left = 0usize;
        let mut salts = Vec::with_capacity(prompt.images.len());
        for (index, &id) in prompt.ids.iter().enumerate() {
            if id != self.config.image_token_id {
                continue;
            }
            if left == 0 {
                let Some(img) = images.next() else {
                    break; // more image tokens than images: embed_prompt refuses the prompt
                };
                let pixels = img
                    .pixels
                    .to_dtype(candle_core::DType::F32)
                    .and_then(|p| p.flatten_all())
                    .and_then(|p| p.to_vec1::<f32>())
                    .map_err(ModelError::candle("hash an image for the prefix cache"))?;
                let value = image_salt(&img.grid, &pixels);
                salts.push(Salt { index, value });
                left = img.tokens(merge);
            }
            left = left.saturating_sub(1);
        }
        Ok(salts)
    }

    /// Logits at every position of one prompt, (tokens, vocab), from a fresh cache.
    pub fn forward_logits(&self, prompt: &Prompt, kernels: Kernels) -> Result<Tensor, ModelError> {
        let (embeds, pos, _) = self.embed_prompt(prompt, kernels)?;
        let err = ModelError::candle(FORWARD);
        let seg = self.text.segment(&pos).map_err(err)?;
        let mut cache = self.new_cache();
        let hidden = self
            .text
            .forward(
                &embeds,
                std::slice::from_ref(&seg),
                &mut [&mut cache],
                kernels,
            )
            .map_err(ModelError::candle(FORWARD))?;
        self.text
            .logits(&hidden)
            .map_err(ModelError::candle(FORWARD))
    }
}
