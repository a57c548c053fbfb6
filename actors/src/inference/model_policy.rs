//! The policy model as a rollout policy: `segactl rollout --policy model --model DIR`.
//!
//! A step's prompt is the SE-GA template ([`crate::prompt`]) filled with the instruction, the
//! model's own `<History_Summary>` from the previous step and TTME's contexts, with the
//! screenshot attached to the user turn, chat-templated for Qwen2.5-VL. The model's thread
//! ([`ModelServer`]) batches the steps of every worker continuously; the answer is read by the
//! tolerant parser. Output that does not parse is a *format failure*: the step is recorded with
//! the raw output, `format_ok: false` and the reason, and the device is left alone for that step
//! (a `wait`), so a malformed answer costs a step of budget and never a worker.
//!
//! The weights served are the checkpoint plus the adapter last published
//! ([`ModelPolicy::publish`]); a restarted Inference actor reloads exactly that, so a crash never
//! silently rolls the policy back to its base.

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::Duration;

use serde::{Deserialize, Serialize};
use tokenizers::Tokenizer;

use super::model::device::DeviceSpec;
use super::model::encoder::PromptEncoder;
use super::model::generate::{Generation, GenerationRequest};
use super::model::sampling::SamplingParams;
use super::model::server::{Completion, ModelServer, Scheduling, ServeConfig};
use super::model::vlm::Prompt;
use super::model::weights::{default_dtype, Checkpoint};
use super::model::ModelError;
use super::policy::{Decision, Policy, PolicyError};
use crate::action::Action;
use crate::memory::StepContext;
use crate::observation::Observation;
use crate::prompt::{PromptContext, PromptTemplate};
use crate::task::{splitmix64, TaskInstance};
use crate::telemetry;

/// How the model samples an answer.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Decoding {
    /// 1 samples from the policy itself, so the recorded log-probs are π_old's (GRPO); 0 is
    /// greedy (evaluation).
    pub temperature: f32,
    pub top_p: f32,
    /// 0 keeps every token.
    pub top_k: usize,
    pub max_new_tokens: usize,
    /// Attach the screenshot to the prompt (a VLM's normal input; off only for ablations).
    pub image: bool,
}

impl Default for Decoding {
    fn default() -> Decoding {
        Decoding {
            temperature: 1.0,
            top_p: 1.0,
            top_k: 0,
            max_new_tokens: 384,
            image: true,
        }
    }
}

/// Everything needed to serve a checkpoint as a policy.
#[derive(Clone, Debug)]
pub struct ModelSpec {
    /// An HF checkpoint directory (config.json, safetensors, tokenizer.json).
    pub dir: PathBuf,
    /// A PEFT adapter to serve over it from the start.
    pub adapter: Option<PathBuf>,
    pub decoding: Decoding,
    pub template: PromptTemplate,
    pub serve: ServeConfig,
    /// Base of every step's sampling seed (the episode and step are mixed in).
    pub seed: u64,
    /// Where the model is served (`--device`).
    pub device: DeviceSpec,
}

impl ModelSpec {
    pub fn new(dir: &Path) -> ModelSpec {
        ModelSpec {
            dir: dir.to_path_buf(),
            adapter: None,
            decoding: Decoding::default(),
            template: PromptTemplate::default(),
            serve: ServeConfig {
                max_batch: 16,
                max_wait: Duration::from_millis(2),
                scheduling: Scheduling::Continuous,
                kv_budget_bytes: ServeConfig::DEFAULT_KV_BUDGET_BYTES,
                prefix_cache: true,
            },
            seed: 0,
            device: DeviceSpec::Cpu,
        }
    }
}

/// The weights the policy serves: a version and the adapter that makes it.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Published {
    pub version: u64,
    pub adapter: Option<PathBuf>,
}

/// Turns a step into the model's input and its output into a [`Decision`].
pub struct Prompter {
    tokenizer: Tokenizer,
    encoder: PromptEncoder,
    stop_tokens: Vec<u32>,
    decoding: Decoding,
}

/// What one step gives the model.
pub struct StepInput<'a> {
    pub instruction: &'a str,
    pub obs: &'a Observation,
    pub context: Option<&'a StepContext>,
    /// The model's `<History_Summary>` from the previous step.
    pub history: Option<String>,
    /// The step's sampling seed.
    pub seed: u64,
}

impl StepInput<'_> {
    /// The prompt context of the step (what the template fills).
    pub fn context(&self) -> PromptContext {
        PromptContext::of_step(self.instruction, self.history.clone(), self.context)
            .on_screen(self.obs)
    }
}

impl Prompter {
    pub fn new(ck: &Checkpoint, template: PromptTemplate, decoding: Decoding) -> Prompter {
        let config = &ck.model.config;
        Prompter {
            tokenizer: ck.tokenizer.clone(),
            encoder: PromptEncoder::new(
                ck.tokenizer.clone(),
                ck.processor.clone(),
                config.vision.spatial_merge_size,
                template,
                decoding.image,
            )
            .on(ck.model.device().clone()),
            stop_tokens: config.eos_token_ids.clone(),
            decoding,
        }
    }

    /// The chat-templated prompt of a step, its screenshot preprocessed.
    pub fn prompt(&self, step: &StepInput) -> Result<Prompt, ModelError> {
        self.encoder
            .encode(&step.context(), Some(step.obs.screenshot.as_ref()))
    }

    /// The generation request of a step.
    pub fn request(&self, step: &StepInput) -> Result<GenerationRequest, ModelError> {
        Ok(GenerationRequest {
            prompt: self.prompt(step)?,
            sampling: SamplingParams {
                temperature: self.decoding.temperature,
                top_p: self.decoding.top_p,
                top_k: self.decoding.top_k,
                seed: step.seed,
            },
            max_new_tokens: self.decoding.max_new_tokens,
            stop_tokens: self.stop_tokens.clone(),
            stop_strings: vec!["</Answer>".into()],
        })
    }

    /// A greedy, text-only completion request of a chat (a reflection), stopping at the end of
    /// the turn or a blank line.
    pub fn chat_request(
        &self,
        system: &str,
        user: &str,
        max_new_tokens: usize,
    ) -> Result<GenerationRequest, ModelError> {
        Ok(GenerationRequest {
            prompt: self.encoder.encode_chat(system, user)?,
            sampling: SamplingParams {
                temperature: 0.0,
                top_p: 1.0,
                top_k: 0,
                seed: 0,
            },
            max_new_tokens,
            stop_tokens: self.stop_tokens.clone(),
            stop_strings: vec!["\n\n".into()],
        })
    }

    /// The text of a generation (the end-of-turn token dropped).
    pub fn text(&self, generation: &Generation) -> String {
        let ids: Vec<u32> = generation
            .tokens
            .iter()
            .copied()
            .filter(|t| !self.stop_tokens.contains(t))
            .collect();
        self.tokenizer.decode(&ids, true).unwrap_or_default()
    }

    /// Reads a completion of a step on `obs`: the parsed action, or a recorded format failure.
    /// A label-grounded template's taps resolve against `obs`'s elements.
    pub fn decide(&self, completion: &Completion, obs: &Observation) -> Decision {
        read_decision(
            &self.encoder.template,
            self.text(&completion.generation),
            obs,
            completion.version,
            Some(completion.generation.logprobs.clone()),
        )
    }
}

/// Reads a model's answer on `obs` into a [`Decision`]: the parsed action, or a recorded format
/// failure (a `wait`), with the version and token log-probabilities that produced it. The
/// in-process prompter and the engine backend both read answers so.
pub fn read_decision(
    template: &PromptTemplate,
    output: String,
    obs: &Observation,
    version: u64,
    logprobs: Option<Vec<f32>>,
) -> Decision {
    match template.read(&output, obs) {
        Ok(parsed) => Decision {
            action: parsed.action,
            output: Some(output),
            version,
            format_error: None,
            summary: parsed.history_summary,
            logprobs,
        },
        Err(e) => {
            metrics::counter!(telemetry::FORMAT_FAILURES, "kind" => e.kind()).increment(1);
            Decision {
                action: Action::Wait,
                output: Some(output),
                version,
                format_error: Some(e.to_string()),
                summary: None,
                logprobs,
            }
        }
    }
}

/// The sampling seed of one step of one episode.
pub fn step_seed(base: u64, episode: &str, step: u32) -> u64 {
    let h = episode.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3)
    });
    splitmix64(base ^ splitmix64(h ^ u64::from(step)))
}

/// A checkpoint served on its own thread.
pub struct Served {
    pub server: ModelServer,
    pub prompter: Arc<Prompter>,
    pub thread: std::thread::JoinHandle<()>,
}

/// Loads the checkpoint with the adapter `published` names and starts the model thread.
pub fn serve(spec: &ModelSpec, published: &Published) -> Result<Served, ModelError> {
    let device = spec.device.open()?;
    let ck = load_checkpoint(&spec.dir, published.adapter.as_deref(), &device)?;
    let prompter = Arc::new(Prompter::new(
        &ck,
        spec.template.clone(),
        spec.decoding.clone(),
    ));
    let (server, thread) =
        ModelServer::spawn(ck, spec.serve.clone(), published.version).map_err(|source| {
            ModelError::Io {
                op: "start the model thread",
                path: spec.dir.clone(),
                source,
            }
        })?;
    Ok(Served {
        server,
        prompter,
        thread,
    })
}

/// A checkpoint on `device` in its default dtype, with `adapter` attached when given.
pub fn load_checkpoint(
    dir: &Path,
    adapter: Option<&Path>,
    device: &candle_core::Device,
) -> Result<Checkpoint, ModelError> {
    let mut ck = Checkpoint::load(dir, device, default_dtype(device))?;
    if let Some(adapter) = adapter {
        let adapters = ck.model.load_lora(adapter)?;
        ck.model.attach_lora(&adapters)?;
    }
    Ok(ck)
}

/// The model policy: a [`PolicyFactory`] whose Inference actor serves a checkpoint.
pub struct ModelPolicy {
    pub spec: ModelSpec,
    published: Mutex<Published>,
    /// The model thread the current Inference incarnation serves from (the learner samples
    /// from and publishes to it); `None` while Inference restarts.
    current: Mutex<Option<ModelServer>>,
    /// The model thread of synchronous sessions ([`PolicyFactory::create`]), started on first use.
    shared: OnceLock<Result<Arc<Served>, String>>,
}

impl ModelPolicy {
    pub fn new(spec: ModelSpec) -> ModelPolicy {
        let published = Published {
            version: 0,
            adapter: spec.adapter.clone(),
        };
        ModelPolicy {
            spec,
            published: Mutex::new(published),
            current: Mutex::new(None),
            shared: OnceLock::new(),
        }
    }

    /// The weights a (re)started model thread must serve.
    pub fn published(&self) -> Published {
        self.published
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .clone()
    }

    /// Records new weights as the ones to serve from now on (the Inference actor swaps them in).
    pub fn publish(&self, weights: Published) {
        *self
            .published
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner) = weights;
    }

    /// The model thread rollouts are served from now, if Inference is up.
    pub fn server(&self) -> Option<ModelServer> {
        self.current
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .clone()
    }

    /// Set by the Inference actor when it starts serving, cleared when it stops.
    pub fn set_server(&self, server: Option<ModelServer>) {
        *self
            .current
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner) = server;
    }

    /// Loads the checkpoint of synchronous sessions now, so a bad one fails before any step.
    pub fn warm(&self) -> Result<(), String> {
        self.shared().map(|_| ())
    }

    /// A policy session on this model, for one episode (what its factory creates).
    pub fn session(&self) -> Box<dyn Policy> {
        Box::new(ModelSession {
            served: self.shared(),
            seed: self.spec.seed,
            episode: None,
        })
    }

    fn shared(&self) -> Result<Arc<Served>, String> {
        self.shared
            .get_or_init(|| {
                serve(&self.spec, &self.published())
                    .map(Arc::new)
                    .map_err(|e| e.to_string())
            })
            .clone()
    }
}

struct Episode {
    instruction: String,
    id: String,
    step: u32,
    history: Option<String>,
}

/// One episode played synchronously through the shared model thread (the thread-per-worker
/// baseline and other callers of [`PolicyFactory::create`]); the Inference actor does not use it.
struct ModelSession {
    served: Result<Arc<Served>, String>,
    seed: u64,
    episode: Option<Episode>,
}

impl Policy for ModelSession {
    fn name(&self) -> &'static str {
        "model"
    }

    fn begin(&mut self, task: &TaskInstance) -> Result<(), PolicyError> {
        self.episode = Some(Episode {
            instruction: task.instruction.clone(),
            id: format!("{}#{}", task.template, task.seed),
            step: 0,
            history: None,
        });
        Ok(())
    }

    fn act(&mut self, obs: &Observation) -> Result<Action, PolicyError> {
        let served = self
            .served
            .as_ref()
            .map_err(|e| PolicyError::Model(e.clone()))?;
        let ep = self
            .episode
            .as_mut()
            .ok_or(PolicyError::NoEpisode("model"))?;
        let input = StepInput {
            instruction: &ep.instruction,
            obs,
            context: None,
            history: ep.history.take(),
            seed: step_seed(self.seed, &ep.id, ep.step),
        };
        let request = served
            .prompter
            .request(&input)
            .map_err(|e| PolicyError::Model(e.to_string()))?;
        let completion = served
            .server
            .generate(request)
            .recv()
            .map_err(|_| PolicyError::Model("the model thread is gone".into()))?
            .map_err(|e| PolicyError::Model(e.to_string()))?;
        let decision = served.prompter.decide(&completion, obs);
        ep.step += 1;
        ep.history = decision.summary;
        Ok(decision.action)
    }
}
