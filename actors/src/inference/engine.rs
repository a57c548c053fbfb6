//! The engine backend: the policy's steps sent to an OpenAI-compatible chat-completions server
//! (vLLM, SGLang, llama.cpp's server, `segactl serve`) instead of the embedded model. The
//! prompt is the one [`PromptEncoder`](crate::inference::model::encoder) builds, sent as chat
//! messages with the screenshot as an image part; the per-token log-probabilities come back
//! with the answer (GRPO's π_old). The batching is the engine's; this side bounds the requests
//! in flight, times each out and retries transient failures with backoff ([`retry`]).

pub mod policy;
pub mod retry;

use std::time::{Duration, Instant};

use serde::Serialize;
use thiserror::Error;
use tokio::sync::Semaphore;

use crate::inference::openai::wire::{ChatCompletion, ChatRequest, LoadLora};
use crate::telemetry;
pub use retry::RetryPolicy;

/// Why a request to the engine failed.
#[derive(Debug, Error)]
pub enum EngineError {
    #[error("{op}: cannot reach the engine at {url}: {source}")]
    Unreachable {
        op: &'static str,
        url: String,
        #[source]
        source: reqwest::Error,
    },
    #[error("{op}: the engine did not answer in time")]
    Timeout { op: &'static str },
    #[error("{op}: the engine answered HTTP {code}: {body}")]
    Status {
        op: &'static str,
        code: u16,
        body: String,
    },
    #[error("the engine's answer is not a usable completion: {0}")]
    Malformed(String),
    #[error("{op}: gave up after {attempts} attempts")]
    Exhausted {
        op: &'static str,
        attempts: u32,
        #[source]
        last: Box<EngineError>,
    },
    #[error("building the step's request: {0}")]
    Prompt(String),
    #[error("the engine client cannot be built: {0}")]
    Client(String),
    #[error("{op}: {why}")]
    Unsupported { op: &'static str, why: &'static str },
}

impl EngineError {
    /// A low-cardinality label for metrics.
    pub fn kind(&self) -> &'static str {
        match self {
            EngineError::Unreachable { .. } => "unreachable",
            EngineError::Timeout { .. } => "timeout",
            EngineError::Status { code, .. } if *code >= 500 => "status_5xx",
            EngineError::Status { .. } => "status_4xx",
            EngineError::Malformed(_) => "malformed",
            EngineError::Exhausted { .. } => "exhausted",
            EngineError::Prompt(_) => "prompt",
            EngineError::Client(_) => "client",
            EngineError::Unsupported { .. } => "unsupported",
        }
    }

    /// Whether trying again may help: the engine was away, slow, overloaded or garbled.
    pub fn retryable(&self) -> bool {
        match self {
            EngineError::Unreachable { .. }
            | EngineError::Timeout { .. }
            | EngineError::Malformed(_) => true,
            EngineError::Status { code, .. } => *code >= 500 || *code == 429,
            _ => false,
        }
    }
}

/// Where the engine is and how to talk to it.
#[derive(Clone, Debug)]
pub struct EngineConfig {
    /// The API's base, ending in `/v1`.
    pub base_url: String,
    /// The served model's name (the base; adapters are named as they are loaded).
    pub model: String,
    /// Where weight sync loads adapters.
    pub flavor: EngineFlavor,
    pub api_key: Option<String>,
    /// One attempt's limit.
    pub timeout: Duration,
    pub retry: RetryPolicy,
    /// Requests in flight at once (the engine batches them).
    pub max_in_flight: usize,
}

impl EngineConfig {
    /// The base URL of an `--inference openai:http://HOST:PORT/v1` spec.
    pub fn parse_spec(spec: &str) -> Result<String, String> {
        let url = spec
            .strip_prefix("openai:")
            .ok_or_else(|| format!("{spec:?}: expected openai:http://HOST:PORT/v1"))?;
        if !(url.starts_with("http://") || url.starts_with("https://")) {
            return Err(format!("{url:?} is not an http(s) URL"));
        }
        Ok(url.trim_end_matches('/').to_string())
    }
}

/// Which engine's dialect of the API to speak: where weight sync loads adapters (vLLM's and
/// SGLang's take the same `{"lora_name", "lora_path"}` body at different paths), and what a
/// request must say for the engine to sample the policy's distribution and return its
/// log-probabilities.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum EngineFlavor {
    /// vLLM (and `segactl serve`): `POST {base}/load_lora_adapter`, under `/v1`.
    #[default]
    Vllm,
    /// SGLang: `POST /load_lora_adapter` at the server's root, with no `/v1` prefix.
    Sglang,
    /// llama.cpp's server as `llama-cpp-python[server]` runs it: no run-time adapter loading,
    /// log-probabilities only with `top_logprobs`, and sampling filters on by default
    /// (`top_k` 40, `min_p` 0.05, `repeat_penalty` 1.1) that requests turn off.
    LlamaCpp,
}

/// Why weight sync cannot go through llama.cpp's server.
const LLAMA_CPP_NO_ADAPTERS: &str = "llama.cpp's server loads no adapters at run time (serve \
                                     a merged GGUF instead, or use vLLM, SGLang or segactl serve)";

impl EngineFlavor {
    pub fn parse(s: &str) -> Result<EngineFlavor, String> {
        match s {
            "vllm" => Ok(EngineFlavor::Vllm),
            "sglang" => Ok(EngineFlavor::Sglang),
            "llama-cpp" => Ok(EngineFlavor::LlamaCpp),
            other => Err(format!("{other:?}: expected vllm, sglang or llama-cpp")),
        }
    }

    /// The adapter-loading URL of an engine whose API base is `base_url` (ending in `/v1`),
    /// or why the engine has none.
    pub fn load_url(self, base_url: &str) -> Result<String, EngineError> {
        match self {
            EngineFlavor::Vllm => Ok(format!("{base_url}/load_lora_adapter")),
            EngineFlavor::Sglang => {
                let root = base_url.strip_suffix("/v1").unwrap_or(base_url);
                Ok(format!("{root}/load_lora_adapter"))
            }
            EngineFlavor::LlamaCpp => Err(EngineError::Unsupported {
                op: "load adapter",
                why: LLAMA_CPP_NO_ADAPTERS,
            }),
        }
    }

    /// `request` as this engine must read it. llama.cpp's server returns log-probabilities
    /// only when `top_logprobs` is set, and filters what it samples unless told not to: the
    /// policy's temperature, top-p and top-k alone, as in-process (the log-probabilities it
    /// returns are the model's, unfiltered, so filtered samples would not be π_old's).
    pub fn dialect(self, mut request: ChatRequest) -> ChatRequest {
        if self == EngineFlavor::LlamaCpp {
            if request.logprobs == Some(true) {
                request.top_logprobs.get_or_insert(0);
            }
            request.top_k.get_or_insert(0);
            request.min_p.get_or_insert(0.0);
            request.repeat_penalty.get_or_insert(1.0);
        }
        request
    }
}

/// An HTTP client of one engine.
pub struct EngineClient {
    pub cfg: EngineConfig,
    http: reqwest::Client,
    slots: Semaphore,
}

impl EngineClient {
    pub fn new(cfg: EngineConfig) -> Result<EngineClient, EngineError> {
        let http = reqwest::Client::builder()
            .timeout(cfg.timeout)
            .build()
            .map_err(|e| EngineError::Client(e.to_string()))?;
        let slots = Semaphore::new(cfg.max_in_flight.max(1));
        Ok(EngineClient { cfg, http, slots })
    }

    /// One attempt: POSTs `body` to `path` under the API base; the answer's body on a 2xx.
    async fn post(
        &self,
        op: &'static str,
        path: &str,
        body: &impl Serialize,
    ) -> Result<Vec<u8>, EngineError> {
        self.post_to(op, format!("{}{path}", self.cfg.base_url), body)
            .await
    }

    /// One attempt: POSTs `body` to `url`; the answer's body on a 2xx.
    async fn post_to(
        &self,
        op: &'static str,
        url: String,
        body: &impl Serialize,
    ) -> Result<Vec<u8>, EngineError> {
        let mut req = self.http.post(&url).json(body);
        if let Some(key) = &self.cfg.api_key {
            req = req.bearer_auth(key);
        }
        let fail = |source: reqwest::Error| {
            if source.is_timeout() {
                EngineError::Timeout { op }
            } else {
                EngineError::Unreachable {
                    op,
                    url: url.clone(),
                    source,
                }
            }
        };
        let resp = req.send().await.map_err(fail)?;
        let code = resp.status().as_u16();
        let bytes = resp.bytes().await.map_err(fail)?;
        if !(200..300).contains(&code) {
            let body = String::from_utf8_lossy(&bytes[..bytes.len().min(500)]).into_owned();
            return Err(EngineError::Status { op, code, body });
        }
        Ok(bytes.to_vec())
    }

    /// A chat completion, retried as [`RetryPolicy`] says; counted by outcome and timed.
    pub async fn chat(&self, request: &ChatRequest) -> Result<ChatCompletion, EngineError> {
        let _slot = self
            .slots
            .acquire()
            .await
            .map_err(|_| EngineError::Client("the client is closed".into()))?;
        let started = Instant::now();
        let answer = self
            .cfg
            .retry
            .run("chat completion", |_| async {
                let bytes = self
                    .post("chat completion", "/chat/completions", request)
                    .await?;
                check_completion(&bytes, request.logprobs == Some(true))
            })
            .await;
        record("chat", &answer, started);
        answer
    }

    /// Loads a PEFT adapter into the engine as `name`, at the flavor's endpoint (vLLM's
    /// `/v1/load_lora_adapter` or SGLang's `/load_lora_adapter`; `segactl serve` answers
    /// both). An answer saying `"success": false` (SGLang's way) is a failed load.
    pub async fn load_adapter(&self, name: &str, path: &str) -> Result<(), EngineError> {
        let body = LoadLora {
            lora_name: name.to_string(),
            lora_path: path.to_string(),
        };
        let started = Instant::now();
        let url = match self.cfg.flavor.load_url(&self.cfg.base_url) {
            Ok(url) => url,
            Err(e) => {
                let answer = Err(e);
                record("load_adapter", &answer, started);
                return answer;
            }
        };
        let answer = self
            .cfg
            .retry
            .run("load adapter", |_| async {
                let bytes = self.post_to("load adapter", url.clone(), &body).await?;
                refused_load(&bytes).map_or(Ok(()), Err)
            })
            .await;
        record("load_adapter", &answer, started);
        answer
    }
}

/// A 2xx answer to an adapter load that still says it failed: `{"success": false, ...}`.
fn refused_load(bytes: &[u8]) -> Option<EngineError> {
    let v: serde_json::Value = serde_json::from_slice(bytes).ok()?;
    (v.get("success") == Some(&serde_json::Value::Bool(false))).then(|| EngineError::Status {
        op: "load adapter",
        code: 200,
        body: String::from_utf8_lossy(&bytes[..bytes.len().min(500)]).into_owned(),
    })
}

fn record<T>(op: &'static str, answer: &Result<T, EngineError>, started: Instant) {
    metrics::counter!(telemetry::ENGINE_REQUESTS, "op" => op).increment(1);
    metrics::histogram!(telemetry::ENGINE_LATENCY, "op" => op)
        .record(started.elapsed().as_secs_f64());
    if let Err(e) = answer {
        metrics::counter!(telemetry::ENGINE_ERRORS, "op" => op, "kind" => e.kind()).increment(1);
    }
}

/// Whether the engine tokenized the prompt as the in-process encoder did (`local`), when it
/// returned its prompt token ids (vLLM's `return_token_ids`; `None` when it did not). Counted
/// by result; the first mismatch in a process is also a warning, since every later one is the
/// same tokenizer or chat-template disagreement.
pub fn check_prompt(local: &[u32], remote: Option<&[u32]>) -> Option<bool> {
    static WARNED: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);
    let remote = remote?;
    let same = remote == local;
    let result = if same { "match" } else { "mismatch" };
    metrics::counter!(telemetry::ENGINE_PROMPT_CHECKS, "result" => result).increment(1);
    if !same && !WARNED.swap(true, std::sync::atomic::Ordering::Relaxed) {
        let at = local
            .iter()
            .zip(remote)
            .position(|(a, b)| a != b)
            .unwrap_or(local.len().min(remote.len()));
        tracing::warn!(
            local = local.len(),
            engine = remote.len(),
            first_difference = at,
            "the engine tokenized the prompt differently from the in-process encoder: what it \
             samples is not what the learner scores (checked on every answer, warned once)"
        );
    }
    Some(same)
}

/// A completion body that can be used: JSON of the right shape, one choice with text, and
/// per-token log-probabilities when they were asked for.
pub fn check_completion(bytes: &[u8], logprobs: bool) -> Result<ChatCompletion, EngineError> {
    let c: ChatCompletion = serde_json::from_slice(bytes).map_err(|e| {
        let head = String::from_utf8_lossy(&bytes[..bytes.len().min(120)]).into_owned();
        EngineError::Malformed(format!("{e} (body starts {head:?})"))
    })?;
    let choice = c
        .choices
        .first()
        .ok_or_else(|| EngineError::Malformed("no choices".into()))?;
    if choice.message.content.is_none() {
        return Err(EngineError::Malformed("the choice has no text".into()));
    }
    if logprobs
        && choice
            .logprobs
            .as_ref()
            .is_none_or(|l| l.content.is_empty())
    {
        return Err(EngineError::Malformed(
            "log-probabilities were asked for and not returned (vLLM and SGLang return them \
             for `logprobs: true`; llama.cpp's server needs `--engine-flavor llama-cpp`)"
                .into(),
        ));
    }
    Ok(c)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn specs_name_an_http_base() {
        assert_eq!(
            EngineConfig::parse_spec("openai:http://127.0.0.1:8000/v1/").unwrap(),
            "http://127.0.0.1:8000/v1"
        );
        assert!(EngineConfig::parse_spec("http://x/v1").is_err());
        assert!(EngineConfig::parse_spec("openai:ftp://x").is_err());
    }

    #[test]
    fn each_flavor_loads_adapters_where_its_engine_listens() {
        let base = "http://gpu:30000/v1";
        assert_eq!(
            EngineFlavor::Vllm.load_url(base).unwrap(),
            "http://gpu:30000/v1/load_lora_adapter"
        );
        assert_eq!(
            EngineFlavor::Sglang.load_url(base).unwrap(),
            "http://gpu:30000/load_lora_adapter"
        );
        let e = EngineFlavor::LlamaCpp.load_url(base).unwrap_err();
        assert_eq!(e.kind(), "unsupported");
        assert!(!e.retryable() && e.to_string().contains("llama.cpp"), "{e}");
        assert_eq!(EngineFlavor::parse("sglang"), Ok(EngineFlavor::Sglang));
        assert_eq!(EngineFlavor::parse("llama-cpp"), Ok(EngineFlavor::LlamaCpp));
        assert!(EngineFlavor::parse("tgi").is_err());
    }

    #[test]
    fn the_llama_cpp_dialect_asks_for_logprobs_and_unfiltered_sampling() {
        let asked = ChatRequest {
            logprobs: Some(true),
            top_k: Some(5),
            ..ChatRequest::default()
        };
        let r = EngineFlavor::LlamaCpp.dialect(asked.clone());
        assert_eq!((r.top_logprobs, r.top_k), (Some(0), Some(5)));
        assert_eq!((r.min_p, r.repeat_penalty), (Some(0.0), Some(1.0)));
        let r = EngineFlavor::LlamaCpp.dialect(ChatRequest::default());
        assert_eq!((r.top_logprobs, r.top_k), (None, Some(0)));
        for flavor in [EngineFlavor::Vllm, EngineFlavor::Sglang] {
            assert_eq!(flavor.dialect(asked.clone()), asked, "{flavor:?} as built");
        }
    }

    #[test]
    fn a_load_answered_200_with_success_false_is_refused_and_not_retried() {
        let err = refused_load(br#"{"success": false, "error_message": "rank too large"}"#)
            .expect("a refusal");
        assert!(err.to_string().contains("rank too large"), "{err}");
        assert!(!err.retryable());
        assert!(refused_load(br#"{"success": true}"#).is_none());
        assert!(refused_load(b"Success: LoRA adapter 'a' added successfully.").is_none());
    }

    #[test]
    fn garbage_and_partial_answers_are_malformed_and_retryable() {
        for (body, lp) in [
            (&b"<html>502</html>"[..], false),
            (br#"{"choices":[]}"#, false),
            (br#"{"choices":[{"message":{"role":"assistant"}}]}"#, false),
            (br#"{"choices":[{"message":{"content":"x"}}]}"#, true),
        ] {
            let e = check_completion(body, lp).unwrap_err();
            assert_eq!(e.kind(), "malformed");
            assert!(e.retryable());
        }
        let ok = br#"{"choices":[{"message":{"content":"x"},"logprobs":{"content":[{"token":"x","logprob":-0.5}]}}]}"#;
        let c = check_completion(ok, true).unwrap();
        assert_eq!(
            c.choices[0].logprobs.as_ref().unwrap().content[0].logprob,
            -0.5
        );
    }

    #[test]
    fn prompt_ids_are_checked_only_when_the_engine_returns_them() {
        assert_eq!(check_prompt(&[1, 2, 3], None), None);
        assert_eq!(check_prompt(&[1, 2, 3], Some(&[1, 2, 3])), Some(true));
        assert_eq!(check_prompt(&[1, 2, 3], Some(&[1, 2])), Some(false));
        assert_eq!(check_prompt(&[1, 2, 3], Some(&[1, 5, 3])), Some(false));
    }

    #[test]
    fn only_transient_failures_are_retryable() {
        let status = |code| EngineError::Status {
            op: "x",
            code,
            body: String::new(),
        };
        assert!(status(503).retryable() && status(429).retryable());
        assert!(!status(400).retryable() && !status(401).retryable());
        assert!(EngineError::Timeout { op: "x" }.retryable());
        assert!(!EngineError::Prompt("x".into()).retryable());
    }
}
