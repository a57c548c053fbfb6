//! `segactl serve`: the embedded model behind the OpenAI-compatible API. The handlers are thin:
//! they check the bearer token, hand the body to [`parse_chat`](super::request::parse_chat) and
//! the prompt work to the blocking pool, queue the request on the model thread (the same
//! continuously batching [`ModelServer`] rollouts use) and wait for it off the executor.
//!
//! Routes: `POST /v1/chat/completions`, `GET /v1/models`, `POST /v1/load_lora_adapter` (and
//! SGLang's `POST /load_lora_adapter`),
//! `GET /health` (the only one without the token).

use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Instant, SystemTime, UNIX_EPOCH};

use axum::body::Bytes;
use axum::extract::{DefaultBodyLimit, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use candle_core::Device;
use tokenizers::Tokenizer;

use super::registry::Registry;
use super::request::{authorized, parse_chat, ApiError, ChatInput, Limits};
use super::response::completion;
use super::wire::{ChatCompletion, ErrorBody, ErrorDetail, LoadLora, ModelCard, ModelList};
use crate::inference::model::chat;
use crate::inference::model::generate::GenerationRequest;
use crate::inference::model::processor::ImageProcessor;
use crate::inference::model::server::{ModelServer, ServeConfig};
use crate::inference::model::vlm::Prompt;
use crate::inference::model::ModelError;
use crate::inference::model_policy::load_checkpoint;
use crate::telemetry;

/// How `segactl serve` serves.
#[derive(Clone, Debug)]
pub struct ServeOptions {
    /// The base model's name in `model` fields and `/v1/models`.
    pub name: String,
    /// An adapter served from the start, under its directory's name.
    pub adapter: Option<PathBuf>,
    /// Requests must carry `Authorization: Bearer <key>`.
    pub api_key: Option<String>,
    pub limits: Limits,
    /// Largest request body, bytes.
    pub body_limit: usize,
    pub serve: ServeConfig,
}

/// What the handlers share.
pub struct ServeState {
    server: ModelServer,
    tokenizer: Tokenizer,
    processor: ImageProcessor,
    merge_size: usize,
    stop_tokens: Vec<u32>,
    device: Device,
    registry: tokio::sync::Mutex<Registry>,
    api_key: Option<String>,
    limits: Limits,
    ids: AtomicU64,
}

/// Loads the checkpoint (and adapter) and starts its model thread.
pub fn start(
    dir: &std::path::Path,
    device: &Device,
    opts: &ServeOptions,
) -> Result<(Arc<ServeState>, std::thread::JoinHandle<()>), ModelError> {
    let ck = load_checkpoint(dir, opts.adapter.as_deref(), device)?;
    let (tokenizer, processor) = (ck.tokenizer.clone(), ck.processor.clone());
    let merge_size = ck.model.config.vision.spatial_merge_size;
    let stop_tokens = ck.model.config.eos_token_ids.clone();
    let version = u64::from(opts.adapter.is_some());
    let (server, thread) =
        ModelServer::spawn(ck, opts.serve.clone(), version).map_err(|source| ModelError::Io {
            op: "start the model thread",
            path: dir.to_path_buf(),
            source,
        })?;
    let adapter = opts.adapter.as_ref().map(|a| (adapter_name(a), a.clone()));
    let state = ServeState {
        server,
        tokenizer,
        processor,
        merge_size,
        stop_tokens,
        device: device.clone(),
        registry: tokio::sync::Mutex::new(Registry::new(&opts.name, adapter)),
        api_key: opts.api_key.clone(),
        limits: opts.limits.clone(),
        ids: AtomicU64::new(0),
    };
    Ok((Arc::new(state), thread))
}

/// An adapter directory's served name: its last path component.
pub fn adapter_name(dir: &std::path::Path) -> String {
    dir.file_name()
        .map_or_else(|| "adapter".into(), |n| n.to_string_lossy().into_owned())
}

/// The API's routes over `state`.
pub fn router(state: Arc<ServeState>, body_limit: usize) -> Router {
    Router::new()
        .route("/health", get(|| async { "ok" }))
        .route("/v1/models", get(models))
        .route("/v1/chat/completions", post(chat_completions))
        .route("/v1/load_lora_adapter", post(load_lora_adapter))
        // SGLang's path for the same request, so `--engine-flavor sglang` is tested here.
        .route("/load_lora_adapter", post(load_lora_adapter))
        .layer(DefaultBodyLimit::max(body_limit))
        .with_state(state)
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let code = self.status();
        metrics::counter!(telemetry::SERVE_ERRORS, "kind" => self.kind()).increment(1);
        let body = ErrorBody {
            error: ErrorDetail {
                message: self.to_string(),
                kind: self.kind().into(),
                code,
            },
        };
        let status = StatusCode::from_u16(code).unwrap_or(StatusCode::INTERNAL_SERVER_ERROR);
        (status, Json(body)).into_response()
    }
}

impl ServeState {
    fn authorize(&self, headers: &HeaderMap) -> Result<(), ApiError> {
        match &self.api_key {
            None => Ok(()),
            Some(key) => authorized(
                headers.get(header::AUTHORIZATION).map(|v| v.as_bytes()),
                key,
            )
            .then_some(())
            .ok_or(ApiError::Unauthorized),
        }
    }

    /// The model's input for a checked request: the chat template over its messages, each
    /// image preprocessed and expanded into its vision tokens (as the in-process encoder does).
    fn prompt(&self, input: &ChatInput) -> Result<Prompt, ApiError> {
        let model = |e: ModelError| ApiError::BadRequest(e.to_string());
        let images = input
            .images
            .iter()
            .map(|img| self.processor.preprocess(img, &self.device))
            .collect::<Result<Vec<_>, _>>()
            .map_err(model)?;
        let text = chat::render(&input.messages, true);
        let ids = chat::encode(&self.tokenizer, &text, &images, self.merge_size).map_err(model)?;
        Ok(Prompt { ids, images })
    }
}

/// Waits for a model-thread answer on the blocking pool.
async fn wait<T: Send + 'static>(
    rx: crossbeam_channel::Receiver<Result<T, ModelError>>,
) -> Result<Result<T, ModelError>, ApiError> {
    tokio::task::spawn_blocking(move || rx.recv())
        .await
        .map_err(|_| ApiError::Closed)?
        .map_err(|_| ApiError::Closed)
}

async fn chat_completions(
    State(s): State<Arc<ServeState>>,
    headers: HeaderMap,
    body: Bytes,
) -> Result<Json<ChatCompletion>, ApiError> {
    s.authorize(&headers)?;
    let started = Instant::now();
    let this = s.clone();
    let (input, prompt) = tokio::task::spawn_blocking(move || {
        let input = parse_chat(&body, &this.limits)?;
        let prompt = this.prompt(&input)?;
        Ok::<_, ApiError>((input, prompt))
    })
    .await
    .map_err(|_| ApiError::Closed)??;
    let prompt_ids = prompt.ids.clone();
    let request = GenerationRequest {
        prompt,
        sampling: input.sampling.clone(),
        max_new_tokens: input.max_tokens,
        stop_tokens: s.stop_tokens.clone(),
        stop_strings: input.stop.clone(),
    };
    // The swap and the request are queued together, under the lock: requests queued before
    // the swap finish under the old weights, this one runs under the new.
    let (swap, answer) = {
        let mut reg = s.registry.lock().await;
        let w = reg.resolve(&input.model)?.clone();
        let swap = reg.needs_swap(&w).then(|| {
            reg.set_active(&w.name);
            s.server.update_weights(w.version, w.adapter.clone())
        });
        (swap, s.server.generate(request))
    };
    if let Some(rx) = swap {
        if let Err(e) = wait(rx).await? {
            // The thread kept its previous weights: the next request must swap again.
            s.registry.lock().await.set_active("");
            return Err(ApiError::Model(format!(
                "swapping in {:?}: {e}",
                input.model
            )));
        }
    }
    let done = wait(answer)
        .await?
        .map_err(|e| ApiError::Model(e.to_string()))?;
    metrics::histogram!(telemetry::SERVE_LATENCY).record(started.elapsed().as_secs_f64());
    let id = s.ids.fetch_add(1, Ordering::Relaxed);
    let created = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    Ok(Json(completion(
        &input,
        &done,
        &s.tokenizer,
        &s.stop_tokens,
        &prompt_ids,
        (id, created),
    )))
}

async fn models(
    State(s): State<Arc<ServeState>>,
    headers: HeaderMap,
) -> Result<Json<ModelList>, ApiError> {
    s.authorize(&headers)?;
    let reg = s.registry.lock().await;
    let card = |id: &str, parent: Option<String>| ModelCard {
        id: id.to_string(),
        object: "model".into(),
        owned_by: "segactl".into(),
        parent,
    };
    let base = reg.base().name.clone();
    let data = std::iter::once(card(&base, None))
        .chain(
            reg.adapters()
                .iter()
                .map(|a| card(&a.name, Some(base.clone()))),
        )
        .collect();
    Ok(Json(ModelList {
        object: "list".into(),
        data,
    }))
}

async fn load_lora_adapter(
    State(s): State<Arc<ServeState>>,
    headers: HeaderMap,
    body: Bytes,
) -> Result<String, ApiError> {
    s.authorize(&headers)?;
    let req: LoadLora = serde_json::from_slice(&body).map_err(|e| {
        ApiError::BadRequest(format!("expected {{\"lora_name\", \"lora_path\"}}: {e}"))
    })?;
    let path = PathBuf::from(&req.lora_path);
    if req.lora_name.is_empty() || !path.join("adapter_config.json").is_file() {
        return Err(ApiError::BadRequest(format!(
            "lora_name must be non-empty and lora_path {:?} a PEFT adapter directory \
             (adapter_config.json)",
            req.lora_path
        )));
    }
    let mut reg = s.registry.lock().await;
    if req.lora_name == reg.base().name {
        return Err(ApiError::BadRequest(format!(
            "{:?} is the base model's name",
            req.lora_name
        )));
    }
    let w = reg.prepare(&req.lora_name, path);
    match wait(s.server.update_weights(w.version, w.adapter.clone())).await? {
        Ok(_) => {
            reg.commit(w);
            Ok(format!(
                "Success: LoRA adapter '{}' added successfully.",
                req.lora_name
            ))
        }
        // Nothing was swapped: the previous weights still serve.
        Err(e) => Err(ApiError::BadRequest(format!(
            "loading adapter {:?}: {e}",
            req.lora_name
        ))),
    }
}
