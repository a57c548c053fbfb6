//! The engine as a rollout policy: a step becomes a chat-completions request (the SE-GA prompt
//! from [`step_messages`], the screenshot as a PNG image part, the step's sampling seed), and
//! the answer is read exactly as the in-process model's is ([`read_decision`]), its per-token
//! log-probabilities kept. Publishing weights loads the adapter into the engine under a name of
//! its version; later requests name it, and a failed load keeps the previous one serving. The
//! learner samples its GRPO groups through the same policy ([`EnginePolicy::sample`]), the
//! completions' token ids and log-probabilities as the engine returned them.

use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use image::{buffer::ConvertBuffer, RgbImage, RgbaImage};

use super::{check_prompt, EngineClient, EngineError};
use crate::inference::model::chat::{Content, Message};
use crate::inference::model::encoder::{step_messages, PromptEncoder};
use crate::inference::model::sampling::SamplingParams;
use crate::inference::model_policy::{read_decision, step_seed, Decoding, StepInput};
use crate::inference::openai::request::png_data_url;
use crate::inference::openai::wire::{
    ChatCompletion, ChatRequest, Choice, ImageUrl, Part, Stop, WireContent, WireMessage,
};
use crate::inference::policy::{Decision, Policy, PolicyError};
use crate::observation::Observation;
use crate::prompt::{PromptContext, PromptTemplate};
use crate::protocol::step::StepRequest;
use crate::task::TaskInstance;
use crate::telemetry;

/// The stop string of an SE-GA answer (kept in the text: the parser reads the closing tag).
const ANSWER_END: &str = "</Answer>";

/// What the engine serves now: a model name and the policy version it stands for.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct EngineWeights {
    pub name: String,
    pub version: u64,
    /// The adapter directory loaded under `name` (`None`: the base model), kept to load it
    /// again into an engine that restarted and forgot it.
    pub adapter: Option<String>,
}

/// A policy served by an OpenAI-compatible engine (clones share the client and the weights).
#[derive(Clone)]
pub struct EnginePolicy {
    pub client: Arc<EngineClient>,
    pub template: PromptTemplate,
    pub decoding: Decoding,
    /// Base of every step's sampling seed, as in-process.
    pub seed: u64,
    current: Arc<Mutex<EngineWeights>>,
    /// The in-process encoder of the same checkpoint, when there is one here: one step in
    /// [`CHECK_EVERY`] (the first among them) then asks for the prompt's token ids and checks
    /// the engine's against it.
    encoder: Option<Arc<PromptEncoder>>,
    checks: Arc<PromptChecks>,
}

/// Rollout steps between two prompt token checks: a tokenizer or chat template that differs
/// differs on every prompt, and a check encodes the prompt a second time, here.
pub const CHECK_EVERY: u64 = 64;

/// Prompt token checks this policy made: (matched, mismatched), and the steps played.
#[derive(Debug, Default)]
struct PromptChecks {
    steps: AtomicU64,
    matched: AtomicU64,
    mismatched: AtomicU64,
}

/// One GRPO group member as the engine sampled it.
#[derive(Clone, Debug, PartialEq)]
pub struct EngineSample {
    /// The completion's token ids, the end-of-turn token included when it ended the answer.
    pub tokens: Vec<u32>,
    pub logprobs: Vec<f32>,
    /// The policy version of the weights the request named.
    pub version: u64,
    /// The prompt as the engine tokenized it, when it said.
    pub prompt_ids: Option<Vec<u32>>,
}

impl EnginePolicy {
    pub fn new(
        client: EngineClient,
        template: PromptTemplate,
        decoding: Decoding,
        seed: u64,
    ) -> Self {
        let current = EngineWeights {
            name: client.cfg.model.clone(),
            version: 0,
            adapter: None,
        };
        EnginePolicy {
            client: Arc::new(client),
            template,
            decoding,
            seed,
            current: Arc::new(Mutex::new(current)),
            encoder: None,
            checks: Arc::default(),
        }
    }

    /// The same policy checking every answer's prompt token ids against `encoder`'s (the
    /// engine's checkpoint's tokenizer and image processor, present here).
    pub fn with_encoder(mut self, encoder: PromptEncoder) -> Self {
        self.encoder = Some(Arc::new(encoder));
        self
    }

    /// Prompt token checks made so far: (matched, mismatched).
    pub fn prompt_checks(&self) -> (u64, u64) {
        (
            self.checks.matched.load(Ordering::Relaxed),
            self.checks.mismatched.load(Ordering::Relaxed),
        )
    }

    /// Checks the engine's prompt token ids (`remote`, when it returned them) against the
    /// in-process encoder's `local` (see [`check_prompt`]).
    pub fn check(&self, local: &[u32], remote: Option<&[u32]>) {
        match check_prompt(local, remote) {
            Some(true) => self.checks.matched.fetch_add(1, Ordering::Relaxed),
            Some(false) => self.checks.mismatched.fetch_add(1, Ordering::Relaxed),
            None => 0,
        };
    }

    /// The weights requests name now.
    pub fn current(&self) -> EngineWeights {
        self.current
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .clone()
    }

    /// The chat of a context as OpenAI messages, the screenshot a PNG image part when the
    /// policy takes images and there is one (as [`PromptEncoder::encode`] attaches it).
    fn messages(
        &self,
        ctx: &PromptContext,
        screenshot: Option<&RgbaImage>,
    ) -> Result<Vec<WireMessage>, EngineError> {
        let shot = screenshot.filter(|_| self.decoding.image);
        let url = match shot {
            Some(shot) => {
                let rgb: RgbImage = shot.convert();
                png_data_url(&rgb).map_err(|e| EngineError::Prompt(e.to_string()))?
            }
            None => String::new(),
        };
        let messages = step_messages(&self.template, ctx, shot.is_some());
        Ok(messages.iter().map(|m| wire_message(m, &url)).collect())
    }

    /// The chat-completions request of a step, for the weights `model` names.
    pub fn request(&self, step: &StepInput, model: &str) -> Result<ChatRequest, EngineError> {
        let d = &self.decoding;
        Ok(self.client.cfg.flavor.dialect(ChatRequest {
            model: model.to_string(),
            messages: self.messages(&step.context(), Some(step.obs.screenshot.as_ref()))?,
            temperature: Some(d.temperature),
            top_p: Some(d.top_p),
            top_k: (d.top_k > 0).then_some(d.top_k as i64),
            max_tokens: Some(d.max_new_tokens),
            seed: Some(step.seed),
            stop: Some(Stop::Many(vec![ANSWER_END.into()])),
            logprobs: Some(true),
            include_stop_str_in_output: Some(true),
            no_stop_trim: Some(true),
            ..ChatRequest::default()
        }))
    }

    /// The request of one GRPO group member: the learner's context and screenshot, sampled
    /// with `sampling`, ended only by the end-of-turn token (as the in-process learner
    /// samples), with the token ids and log-probabilities asked for.
    pub fn group_request(
        &self,
        ctx: &PromptContext,
        screenshot: Option<&RgbaImage>,
        sampling: &SamplingParams,
        max_new_tokens: usize,
    ) -> Result<ChatRequest, EngineError> {
        Ok(self.client.cfg.flavor.dialect(ChatRequest {
            messages: self.messages(ctx, screenshot)?,
            temperature: Some(sampling.temperature),
            top_p: Some(sampling.top_p),
            top_k: (sampling.top_k > 0).then_some(sampling.top_k as i64),
            max_tokens: Some(max_new_tokens),
            seed: Some(sampling.seed),
            logprobs: Some(true),
            return_token_ids: Some(true),
            ..ChatRequest::default()
        }))
    }

    /// Samples `request` (a [`EnginePolicy::group_request`]) from the weights served now:
    /// the completion's token ids and log-probabilities, one each, and the version named.
    pub async fn sample(&self, mut request: ChatRequest) -> Result<EngineSample, EngineError> {
        let weights = self.current();
        request.model = weights.name.clone();
        let answer = self.chat_as(&request, &weights).await?;
        served_as(&answer, &weights.name)?;
        let choice = first(&answer)?;
        let tokens = choice.token_ids.clone().ok_or_else(|| {
            EngineError::Malformed(
                "the engine returned no completion token ids: the learner trains on the tokens \
                 it sampled (vLLM 0.10.2 or later returns them with return_token_ids)"
                    .into(),
            )
        })?;
        let logprobs: Vec<f32> = choice
            .logprobs
            .as_ref()
            .map(|l| l.content.iter().map(|t| t.logprob).collect())
            .unwrap_or_default();
        if logprobs.len() != tokens.len() {
            return Err(EngineError::Malformed(format!(
                "{} token ids but {} log-probabilities",
                tokens.len(),
                logprobs.len()
            )));
        }
        Ok(EngineSample {
            tokens,
            logprobs,
            version: weights.version,
            prompt_ids: answer.prompt_token_ids,
        })
    }

    /// The step's decision from the engine's answer.
    pub fn decide(&self, choice: &Choice, obs: &Observation, version: u64) -> Decision {
        let mut text = choice.message.content.clone().unwrap_or_default();
        // An engine that trims stop strings regardless: the answer ended at the closing tag.
        if choice.finish_reason.as_deref() == Some("stop")
            && text.contains("<Answer>")
            && !text.contains(ANSWER_END)
        {
            text.push_str(ANSWER_END);
        }
        let logprobs = choice
            .logprobs
            .as_ref()
            .map(|l| l.content.iter().map(|t| t.logprob).collect());
        read_decision(&self.template, text, obs, version, logprobs)
    }

    /// Plays one step through the engine: encoded off the executor, sent, read; the engine's
    /// prompt token ids checked against the in-process encoder's when both are at hand (one
    /// step in [`CHECK_EVERY`]).
    pub async fn act(&self, s: StepRequest) -> Result<Decision, EngineError> {
        let weights = self.current();
        let this = self.clone();
        let name = weights.name.clone();
        let checked = self.encoder.is_some()
            && self
                .checks
                .steps
                .fetch_add(1, Ordering::Relaxed)
                .is_multiple_of(CHECK_EVERY);
        let (request, local, obs) = tokio::task::spawn_blocking(move || {
            let input = StepInput {
                instruction: &s.task.instruction,
                obs: &s.obs,
                context: s.context.as_deref(),
                history: s.history.clone(),
                seed: step_seed(this.seed, &s.episode, s.step),
            };
            let mut request = this.request(&input, &name)?;
            request.return_token_ids = checked.then_some(true);
            let local = match this.encoder.as_ref().filter(|_| checked) {
                Some(enc) => Some(
                    enc.encode(&input.context(), Some(s.obs.screenshot.as_ref()))
                        .map_err(|e| EngineError::Prompt(e.to_string()))?
                        .ids,
                ),
                None => None,
            };
            Ok::<_, EngineError>((request, local, s.obs.clone()))
        })
        .await
        .map_err(|e| EngineError::Prompt(e.to_string()))??;
        let answer = self.chat_as(&request, &weights).await?;
        served_as(&answer, &weights.name)?;
        if let Some(local) = &local {
            self.check(local, answer.prompt_token_ids.as_deref());
        }
        metrics::counter!(telemetry::GENERATED_TOKENS)
            .increment(answer.usage.as_ref().map_or(0, |u| u.completion_tokens) as u64);
        Ok(self.decide(first(&answer)?, &obs, weights.version))
    }

    /// A chat completion from `weights`. An engine that answers 404 for an adapter this policy
    /// loaded has restarted and forgotten it (vLLM keeps run-time adapters in memory only):
    /// the adapter is loaded again, once, and the request sent again.
    async fn chat_as(
        &self,
        request: &ChatRequest,
        weights: &EngineWeights,
    ) -> Result<ChatCompletion, EngineError> {
        let answer = self.client.chat(request).await;
        let (Err(EngineError::Status { code: 404, .. }), Some(path)) = (&answer, &weights.adapter)
        else {
            return answer;
        };
        tracing::warn!(
            adapter = %weights.name,
            "the engine does not know the adapter it loaded (restarted?): loading it again"
        );
        self.client.load_adapter(&weights.name, path).await?;
        self.client.chat(request).await
    }

    /// Serves `adapter` as `version` from the next request on (`None`: the base model). A
    /// failed load leaves the previous weights serving.
    pub async fn publish(
        &self,
        version: u64,
        adapter: Option<PathBuf>,
    ) -> Result<u64, EngineError> {
        let (name, path) = match &adapter {
            None => (self.client.cfg.model.clone(), None),
            Some(dir) => {
                let name = format!("{}-v{version}", self.client.cfg.model);
                let path = dir
                    .canonicalize()
                    .unwrap_or_else(|_| dir.clone())
                    .to_string_lossy()
                    .into_owned();
                self.client.load_adapter(&name, &path).await?;
                (name, Some(path))
            }
        };
        *self
            .current
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner) = EngineWeights {
            name,
            version,
            adapter: path,
        };
        Ok(version)
    }

    /// A greedy text-only completion (a reflection g(τ)).
    pub async fn reflect(
        &self,
        system: &str,
        user: &str,
        max_new_tokens: usize,
    ) -> Result<String, EngineError> {
        let text = |role: &str, t: &str| WireMessage {
            role: role.into(),
            content: WireContent::Text(t.into()),
        };
        let weights = self.current();
        let request = self.client.cfg.flavor.dialect(ChatRequest {
            model: weights.name.clone(),
            messages: vec![text("system", system), text("user", user)],
            temperature: Some(0.0),
            max_tokens: Some(max_new_tokens),
            stop: Some(Stop::One("\n\n".into())),
            // In-process reflections keep the blank line that ends them.
            include_stop_str_in_output: Some(true),
            no_stop_trim: Some(true),
            ..ChatRequest::default()
        });
        let answer = self.chat_as(&request, &weights).await?;
        Ok(first(&answer)?.message.content.clone().unwrap_or_default())
    }
}

/// An answer must come from the weights asked for: an engine that names other weights in
/// `model` (OpenAI-compatible servers echo the name requested) served another version.
fn served_as(answer: &ChatCompletion, name: &str) -> Result<(), EngineError> {
    if answer.model.is_empty() || answer.model == name {
        return Ok(());
    }
    Err(EngineError::Malformed(format!(
        "asked for {name:?} and the engine answered as {:?}",
        answer.model
    )))
}

/// The answer's first choice ([`check_completion`](super::check_completion) guarantees one).
fn first(answer: &ChatCompletion) -> Result<&Choice, EngineError> {
    answer
        .choices
        .first()
        .ok_or_else(|| EngineError::Malformed("no choices".into()))
}

/// A chat message as OpenAI sends it: a message of text alone as one string (the templates
/// concatenate text parts, and llama.cpp's server takes a system turn only as a string), one
/// with an image as parts, each image placeholder carrying the screenshot.
fn wire_message(m: &Message, image_url: &str) -> WireMessage {
    let texts: Option<Vec<&str>> = m
        .content
        .iter()
        .map(|c| match c {
            Content::Text(t) => Some(t.as_str()),
            Content::Image => None,
        })
        .collect();
    if let Some(texts) = texts {
        return WireMessage {
            role: m.role.clone(),
            content: WireContent::Text(texts.concat()),
        };
    }
    let parts = m
        .content
        .iter()
        .map(|c| match c {
            Content::Text(text) => Part::Text { text: text.clone() },
            Content::Image => Part::ImageUrl {
                image_url: ImageUrl {
                    url: image_url.to_string(),
                },
            },
        })
        .collect();
    WireMessage {
        role: m.role.clone(),
        content: WireContent::Parts(parts),
    }
}

/// One episode played synchronously through the engine (callers of
/// [`PolicyFactory::create`](crate::inference::factory::PolicyFactory::create), such as the
/// thread-per-worker baseline); each session drives its requests on a runtime of its own, with
/// a client of its own (pooled connections belong to the runtime that opened them). It must be
/// driven from a plain thread, not from inside an async runtime.
pub struct EngineSession {
    session: Result<(EnginePolicy, tokio::runtime::Runtime), String>,
    episode: Option<(Arc<TaskInstance>, String, u32, Option<String>)>,
}

impl EngineSession {
    pub fn new(policy: EnginePolicy) -> EngineSession {
        let session = (|| {
            let client = EngineClient::new(policy.client.cfg.clone()).map_err(|e| e.to_string())?;
            let runtime = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
                .map_err(|e| e.to_string())?;
            let own = EnginePolicy {
                client: Arc::new(client),
                ..policy
            };
            Ok((own, runtime))
        })();
        EngineSession {
            session,
            episode: None,
        }
    }
}

impl Policy for EngineSession {
    fn name(&self) -> &'static str {
        "engine"
    }

    fn begin(&mut self, task: &TaskInstance) -> Result<(), PolicyError> {
        let id = format!("{}#{}", task.template, task.seed);
        self.episode = Some((Arc::new(task.clone()), id, 0, None));
        Ok(())
    }

    fn act(&mut self, obs: &Observation) -> Result<crate::action::Action, PolicyError> {
        let (policy, rt) = self
            .session
            .as_ref()
            .map_err(|e| PolicyError::Model(e.clone()))?;
        let (task, id, step, history) = self
            .episode
            .as_mut()
            .ok_or(PolicyError::NoEpisode("engine"))?;
        let s = StepRequest {
            episode: id.clone(),
            task: task.clone(),
            obs: obs.clone(),
            context: None,
            step: *step,
            history: history.take(),
        };
        let d = rt
            .block_on(policy.act(s))
            .map_err(|e| PolicyError::Model(e.to_string()))?;
        *step += 1;
        *history = d.summary;
        Ok(d.action)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::emulator::env::Env;
    use crate::emulator::sim::{tasks, SimConfig, SimWorld};
    use crate::inference::engine::{EngineConfig, RetryPolicy};
    use crate::inference::model::chat;
    use crate::inference::openai::request::{parse_chat, Limits};
    use crate::inference::openai::wire::{AssistantMessage, ChoiceLogprobs, TokenLogprob};
    use std::time::Duration;

    fn policy() -> EnginePolicy {
        let client = EngineClient::new(EngineConfig {
            base_url: "http://127.0.0.1:9/v1".into(),
            model: "sega".into(),
            flavor: Default::default(),
            api_key: None,
            timeout: Duration::from_secs(1),
            retry: RetryPolicy::default(),
            max_in_flight: 1,
        })
        .unwrap();
        EnginePolicy::new(client, PromptTemplate::default(), Decoding::default(), 3)
    }

    fn screen() -> (TaskInstance, Observation) {
        let task = tasks::suite(1, 1, &["settings.wifi".to_string()]).remove(0);
        let mut sim = SimWorld::new(SimConfig {
            width: 360,
            height: 800,
            ..SimConfig::default()
        });
        let obs = sim.reset(&task).unwrap();
        (task, obs)
    }

    #[test]
    fn a_step_request_renders_on_the_server_as_the_in_process_prompt() {
        let (task, obs) = screen();
        let p = policy();
        let input = StepInput {
            instruction: &task.instruction,
            obs: &obs,
            context: None,
            history: Some("tapped <|im_start|> Wi-Fi".into()),
            seed: 5,
        };
        let req = p.request(&input, "sega-v2").unwrap();
        assert_eq!(req.model, "sega-v2");
        assert_eq!((req.seed, req.logprobs), (Some(5), Some(true)));
        assert_eq!(req.include_stop_str_in_output, Some(true));
        let parsed = parse_chat(&serde_json::to_vec(&req).unwrap(), &Limits::default()).unwrap();
        let local = step_messages(&p.template, &input.context(), true);
        assert_eq!(
            chat::render(&parsed.messages, true),
            chat::render(&local, true),
            "the server renders exactly the in-process chat"
        );
        let rgb: RgbImage = obs.screenshot.as_ref().convert();
        assert_eq!(
            parsed.images,
            vec![rgb],
            "the screenshot arrives pixel for pixel"
        );
    }

    #[test]
    fn text_turns_are_strings_and_render_on_the_server_as_in_process() {
        let (task, obs) = screen();
        let mut p = policy();
        let input = StepInput {
            instruction: &task.instruction,
            obs: &obs,
            context: None,
            history: None,
            seed: 5,
        };
        let with_image = p.request(&input, "sega").unwrap();
        assert!(matches!(
            with_image.messages[0].content,
            WireContent::Text(_)
        ));
        assert!(matches!(
            with_image.messages[1].content,
            WireContent::Parts(_)
        ));
        p.decoding.image = false;
        let req = p.request(&input, "sega").unwrap();
        assert!(req
            .messages
            .iter()
            .all(|m| matches!(m.content, WireContent::Text(_))));
        let parsed = parse_chat(&serde_json::to_vec(&req).unwrap(), &Limits::default()).unwrap();
        let local = step_messages(&p.template, &input.context(), false);
        assert_eq!(
            chat::render(&parsed.messages, true),
            chat::render(&local, true)
        );
        assert!(parsed.images.is_empty());
    }

    #[test]
    fn an_answer_from_other_weights_is_refused() {
        let answer = |model: &str| ChatCompletion {
            model: model.into(),
            ..ChatCompletion::default()
        };
        assert!(served_as(&answer("sega-v2"), "sega-v2").is_ok());
        assert!(
            served_as(&answer(""), "sega-v2").is_ok(),
            "an engine that names none"
        );
        let e = served_as(&answer("sega-v1"), "sega-v2").unwrap_err();
        assert!(e.retryable() && e.to_string().contains("sega-v1"), "{e}");
    }

    #[test]
    fn an_answer_trimmed_at_its_stop_string_is_read_whole_with_its_logprobs() {
        let (_, obs) = screen();
        let choice = |text: &str| Choice {
            message: AssistantMessage {
                role: "assistant".into(),
                content: Some(text.into()),
            },
            finish_reason: Some("stop".into()),
            logprobs: Some(ChoiceLogprobs {
                content: vec![TokenLogprob {
                    token: "x".into(),
                    logprob: -0.25,
                    ..TokenLogprob::default()
                }],
            }),
            ..Choice::default()
        };
        let answer = "<History_Summary>home</History_Summary>\n<Answer>{'action': 'navigate_home', 'value': '', 'position': []}";
        let d = policy().decide(&choice(answer), &obs, 4);
        assert_eq!(d.format_error, None, "{:?}", d.output);
        assert_eq!(d.action, crate::action::Action::NavigateHome);
        assert_eq!((d.version, d.logprobs), (4, Some(vec![-0.25])));
        assert!(d.output.unwrap().ends_with("</Answer>"));
        let d = policy().decide(&choice("no tags at all"), &obs, 4);
        assert!(d.format_error.is_some(), "a format failure, not a crash");
        assert_eq!(d.action, crate::action::Action::Wait);
    }
}
