//! The policy as the learner holds it: the checkpoint's model with its trainable tensors (every
//! weight for full fine-tuning, or LoRA adapters in the PEFT layout over a frozen base), the
//! tokenizer, and the prompt template. It turns examples into token ids, scores completions on
//! the autograd graph, and generates from a detached view of the same weights.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use image::RgbaImage;
use tokenizers::Tokenizer;

use super::dataset::Example;
use super::LearnerError;
use crate::inference::model::config::Config;
use crate::inference::model::device::DeviceSpec;
use crate::inference::model::encoder::PromptEncoder;
use crate::inference::model::generate::{generate, Generation, GenerationRequest};
use crate::inference::model::lora::{LoraAdapters, LoraConfig};
use crate::inference::model::processor::ImageProcessor;
use crate::inference::model::sampling::SamplingParams;
use crate::inference::model::train::{completion_logprobs, Scored};
use crate::inference::model::vlm::{Prompt, Qwen25Vl};
use crate::inference::model::weights::{load_tokenizer, trainable, var_builder};
use crate::inference::model::Kernels;
use crate::prompt::{PromptContext, PromptTemplate};

/// What the learner trains.
#[derive(Clone, Debug, PartialEq)]
pub enum Trainable {
    /// Every weight (Stage I on a small model).
    Full,
    /// LoRA adapters over the frozen base (Stage II, the paper's setting).
    Lora(LoraConfig),
}

/// The trainable policy.
pub struct TrainPolicy {
    pub config: Config,
    pub tokenizer: Tokenizer,
    /// The rollout's prompt encoder: template, chat template and screenshot.
    pub prompts: PromptEncoder,
    /// The model on the autograd graph.
    model: Qwen25Vl,
    /// Full fine-tuning: the same weights, detached (generation records no graph).
    snapshot: Option<Qwen25Vl>,
    varmap: Option<VarMap>,
    lora: Option<LoraAdapters>,
    vars: Vec<(String, Var)>,
    pub dir: PathBuf,
}

const LOAD: &str = "load the policy for training";

impl TrainPolicy {
    /// Loads `dir` (an HF checkpoint) on the CPU in f32; LoRA adapters start fresh from `seed`.
    pub fn load(
        dir: &Path,
        what: Trainable,
        template: PromptTemplate,
        seed: u64,
    ) -> Result<TrainPolicy, LearnerError> {
        TrainPolicy::load_on(dir, what, template, seed, DeviceSpec::Cpu)
    }

    /// Loads `dir` on `device`. Weights stay f32 on every device: they are the optimiser's
    /// master copies (serving follows `default_dtype`: bf16 on CUDA).
    pub fn load_on(
        dir: &Path,
        what: Trainable,
        template: PromptTemplate,
        seed: u64,
        device: DeviceSpec,
    ) -> Result<TrainPolicy, LearnerError> {
        let device = device
            .open()
            .map_err(|e| LearnerError::model(LOAD)(e.into()))?;
        let config =
            Config::from_file(&dir.join("config.json")).map_err(LearnerError::model(LOAD))?;
        let tokenizer =
            load_tokenizer(&dir.join("tokenizer.json")).map_err(LearnerError::model(LOAD))?;
        let processor = ImageProcessor::from_dir(dir).map_err(LearnerError::model(LOAD))?;
        let prompts = PromptEncoder::new(
            tokenizer.clone(),
            processor,
            config.vision.spatial_merge_size,
            template,
            true,
        )
        .on(device.clone());
        let (model, snapshot, varmap, lora, vars) = match what {
            Trainable::Full => {
                let (model, varmap) = trainable(dir, &config, DType::F32, &device)
                    .map_err(LearnerError::model(LOAD))?;
                let snapshot = detached_model(&config, &varmap)?;
                let mut vars: Vec<(String, Var)> = varmap
                    .data()
                    .lock()
                    .expect("varmap lock is not poisoned")
                    .iter()
                    .map(|(k, v)| (k.clone(), v.clone()))
                    .collect();
                vars.sort_by(|a, b| a.0.cmp(&b.0));
                (model, Some(snapshot), Some(varmap), None, vars)
            }
            Trainable::Lora(cfg) => {
                let vb =
                    var_builder(dir, DType::F32, &device).map_err(LearnerError::model(LOAD))?;
                let mut model = Qwen25Vl::new(&config, vb).map_err(LearnerError::model(LOAD))?;
                let adapters = model
                    .init_lora(cfg, seed)
                    .map_err(LearnerError::model(LOAD))?;
                model
                    .attach_lora(&adapters)
                    .map_err(LearnerError::model(LOAD))?;
                let vars = adapters.vars();
                (model, None, None, Some(adapters), vars)
            }
        };
        Ok(TrainPolicy {
            config,
            tokenizer,
            prompts,
            model,
            snapshot,
            varmap,
            lora,
            vars,
            dir: dir.to_path_buf(),
        })
    }

    /// The device the policy lives on.
    pub fn device(&self) -> &Device {
        self.model.device()
    }

    /// The trainable tensors, in a stable order.
    pub fn vars(&self) -> &[(String, Var)] {
        &self.vars
    }

    pub fn lora(&self) -> Option<&LoraAdapters> {
        self.lora.as_ref()
    }

    /// Turns LoRA dropout on with a seed, or off.
    pub fn set_dropout(&self, seed: Option<u64>) {
        if let Some(l) = &self.lora {
            l.rng.set(seed);
        }
    }

    /// Whether prompts attach the step's screenshot (on by default, as a rollout's are; off
    /// for a rollout run with `--no-image`, and for text-only ablations).
    pub fn with_image(mut self, image: bool) -> TrainPolicy {
        self.prompts.image = image;
        self
    }

    /// The chat-templated prompt of a step: system and user turns (the screenshot first in the
    /// user turn), then the assistant header. The same encoder as the rollout's, so the tokens
    /// are exactly those the worker's model saw.
    pub fn encode_prompt(
        &self,
        ctx: &PromptContext,
        screenshot: Option<&RgbaImage>,
    ) -> Result<Prompt, LearnerError> {
        self.prompts
            .encode(ctx, screenshot)
            .map_err(LearnerError::model("encode a prompt"))
    }

    /// The prompt of an example, with its screenshot.
    pub fn encode_example(&self, e: &Example) -> Result<Prompt, LearnerError> {
        self.encode_prompt(&e.context, e.screenshot.as_deref())
    }

    /// The target's tokens followed by the end-of-turn token, so the model learns to stop.
    /// `target` is a full rendered output; the template keeps what it asks for (the
    /// `<Answer>` section alone for an answer-only template).
    pub fn encode_target(&self, target: &str) -> Result<Vec<u32>, LearnerError> {
        self.tokenize_target(self.prompts.template.target(target))
    }

    /// [`TrainPolicy::encode_target`] of an example, written for its screen: a label-grounded
    /// template's taps name their label ([`PromptTemplate::target_for`]).
    ///
    /// [`PromptTemplate::target_for`]: crate::prompt::PromptTemplate::target_for
    pub fn encode_example_target(&self, e: &Example) -> Result<Vec<u32>, LearnerError> {
        self.tokenize_target(&self.prompts.template.target_for(&e.target, &e.context))
    }

    fn tokenize_target(&self, target: &str) -> Result<Vec<u32>, LearnerError> {
        let enc = self
            .tokenizer
            .encode(target, false)
            .map_err(|e| LearnerError::Data {
                what: "encode an SFT target".into(),
                detail: e.to_string(),
                source: Some(e),
            })?;
        let mut ids = enc.get_ids().to_vec();
        ids.extend(self.config.eos_token_ids.first().copied());
        Ok(ids)
    }

    /// log π_θ of each completion token, on the graph.
    pub fn logprobs(&self, scored: &[Scored]) -> Result<Vec<Tensor>, LearnerError> {
        completion_logprobs(&self.model, scored, Kernels::Differentiable)
            .map_err(LearnerError::model("score completions"))
    }

    /// Generates from the current weights (greedy or sampled), one static batch.
    pub fn generate(
        &self,
        prompts: &[Prompt],
        sampling: &[SamplingParams],
        max_new_tokens: usize,
    ) -> Result<Vec<Generation>, LearnerError> {
        let requests = prompts
            .iter()
            .zip(sampling)
            .map(|(p, s)| GenerationRequest {
                prompt: p.clone(),
                sampling: s.clone(),
                max_new_tokens,
                stop_tokens: self.config.eos_token_ids.clone(),
                stop_strings: Vec::new(),
            })
            .collect();
        let model = self.snapshot.as_ref().unwrap_or(&self.model);
        generate(model, None, requests).map_err(LearnerError::model("generate"))
    }

    /// The text of generated tokens (the end-of-turn token dropped).
    pub fn decode(&self, tokens: &[u32]) -> String {
        let ids: Vec<u32> = tokens
            .iter()
            .copied()
            .filter(|t| !self.config.eos_token_ids.contains(t))
            .collect();
        self.tokenizer.decode(&ids, true).unwrap_or_default()
    }

    /// The trainable tensors by name (checkpoints).
    pub fn weights(&self) -> HashMap<String, Tensor> {
        self.vars
            .iter()
            .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
            .collect()
    }

    /// Sets every trainable tensor from `weights` (a checkpoint), all or nothing.
    pub fn set_weights(&self, weights: &HashMap<String, Tensor>) -> Result<(), String> {
        for (k, v) in &self.vars {
            let t = weights.get(k).ok_or_else(|| format!("weights lack {k}"))?;
            if t.dims() != v.dims() {
                return Err(format!(
                    "{k} has shape {:?}, expected {:?}",
                    t.dims(),
                    v.dims()
                ));
            }
        }
        for (k, v) in &self.vars {
            v.set(&weights[k])
                .map_err(|e| format!("setting {k}: {e}"))?;
        }
        Ok(())
    }

    /// Whether the weights are fully trainable (full fine-tuning) rather than adapters.
    pub fn is_full(&self) -> bool {
        self.varmap.is_some()
    }
}

/// A model over detached views of `varmap`'s tensors: same storage (updates show), no graph.
fn detached_model(config: &Config, varmap: &VarMap) -> Result<Qwen25Vl, LearnerError> {
    let tensors: HashMap<String, Tensor> = varmap
        .data()
        .lock()
        .expect("varmap lock is not poisoned")
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().detach()))
        .collect();
    let device = tensors
        .values()
        .next()
        .map_or(Device::Cpu, |t| t.device().clone());
    let vb = VarBuilder::from_tensors(tensors, DType::F32, &device);
    Qwen25Vl::new(config, vb).map_err(LearnerError::model(LOAD))
}
