//! `segactl serve`: the embedded model behind an OpenAI-compatible API (chat completions with
//! image parts and log-probabilities, `/v1/models`, vLLM's `/v1/load_lora_adapter`, `/health`),
//! batching every client's requests on the one model thread. Loopback unless told otherwise;
//! an optional bearer token from `SEGA_API_KEY` or `--api-key-file`, never a flag value.
//! Also the engine backend's settings (`segactl rollout --inference openai:URL`).

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::Context;
use clap::Args;
use sega_actors::inference::engine::policy::EnginePolicy;
use sega_actors::inference::engine::{EngineClient, EngineConfig, EngineFlavor, RetryPolicy};
use sega_actors::inference::model::encoder::PromptEncoder;
use sega_actors::inference::model::server::{Scheduling, ServeConfig};
use sega_actors::inference::openai::request::Limits;
use sega_actors::inference::openai::serve::{self, ServeOptions};
use serde::{Deserialize, Serialize};

use super::model::ModelSettings;
use crate::cli::{EngineFlags, ModelFlags};

/// The environment variable that holds the bearer token (server and client).
pub const API_KEY_ENV: &str = "SEGA_API_KEY";

#[derive(Debug, Args)]
pub struct ServeArgs {
    #[command(flatten)]
    pub model: ModelFlags,
    /// Where to listen; a port of 0 picks a free one (the address is printed)
    /// [default: 127.0.0.1:8000].
    #[arg(long, default_value = "127.0.0.1:8000")]
    pub listen: SocketAddr,
    /// The base model's name in requests and `/v1/models`.
    #[arg(long, default_value = "sega")]
    pub served_model_name: String,
    /// A file holding the bearer token clients must send (else `SEGA_API_KEY`; neither: none).
    #[arg(long)]
    pub api_key_file: Option<PathBuf>,
    /// Largest batch on the model thread.
    #[arg(long, default_value_t = 16)]
    pub max_batch: usize,
    /// Longest wait for an idle batch to fill, ms.
    #[arg(long, default_value_t = 2)]
    pub max_wait_ms: u64,
    /// Largest request body, MiB (screenshots travel inside it).
    #[arg(long, default_value_t = 32)]
    pub max_body_mib: usize,
    /// Largest `max_tokens` a request may ask for.
    #[arg(long, default_value_t = 4096)]
    pub max_tokens: usize,
    /// Serve Prometheus metrics here [default: off].
    #[arg(long, default_value = "off")]
    pub metrics_addr: String,
}

/// The bearer token: the file's first line when `file` is given, else `SEGA_API_KEY`.
pub fn api_key(file: Option<&Path>) -> anyhow::Result<Option<String>> {
    let key = match file {
        Some(f) => Some(
            std::fs::read_to_string(f)
                .with_context(|| format!("--api-key-file {}", f.display()))?
                .lines()
                .next()
                .unwrap_or_default()
                .trim()
                .to_string(),
        ),
        None => std::env::var(API_KEY_ENV).ok(),
    };
    match key {
        Some(k) if k.is_empty() => anyhow::bail!("the API key is empty"),
        k => Ok(k),
    }
}

pub fn run(args: ServeArgs) -> anyhow::Result<()> {
    let mut settings = ModelSettings::default();
    settings.apply(&args.model);
    let spec = settings
        .policy(0, args.max_batch, Duration::from_millis(args.max_wait_ms))?
        .spec;
    let key = api_key(args.api_key_file.as_deref())?;
    if key.is_none() && !args.listen.ip().is_loopback() {
        eprintln!(
            "warning: serving on {} without a bearer token ({API_KEY_ENV} or --api-key-file)",
            args.listen
        );
    }
    let opts = ServeOptions {
        name: args.served_model_name.clone(),
        adapter: spec.adapter.clone(),
        api_key: key,
        limits: Limits {
            max_tokens: args.max_tokens,
            ..Limits::default()
        },
        body_limit: args.max_body_mib << 20,
        serve: ServeConfig {
            scheduling: Scheduling::Continuous,
            ..spec.serve.clone()
        },
    };
    let device = spec.device.open().context("--device")?;
    let (state, _thread) = serve::start(&spec.dir, &device, &opts)
        .with_context(|| format!("loading {}", spec.dir.display()))?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    runtime.block_on(async move {
        super::rollout::install_metrics(&args.metrics_addr)?;
        let listener = tokio::net::TcpListener::bind(args.listen)
            .await
            .with_context(|| format!("cannot listen on {}", args.listen))?;
        let addr = listener.local_addr()?;
        outln!("listening on http://{addr}/v1 (model {:?})", opts.name)?;
        axum::serve(listener, serve::router(state, opts.body_limit))
            .await
            .context("serving")
    })
}

/// The engine backend's settings, as a rollout's manifest records them (never the key).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EngineSettings {
    /// `openai:http://HOST:PORT/v1`; `None` serves the model in-process.
    pub inference: Option<String>,
    pub model: String,
    pub api_key_file: Option<PathBuf>,
    /// `--engine-flavor`, checked when the engine policy is built.
    pub flavor_name: Option<String>,
    pub timeout_ms: u64,
    pub retries: u32,
    pub max_in_flight: usize,
}

impl Default for EngineSettings {
    fn default() -> EngineSettings {
        EngineSettings {
            inference: None,
            model: "sega".into(),
            api_key_file: None,
            flavor_name: None,
            timeout_ms: 60_000,
            retries: 3,
            max_in_flight: 64,
        }
    }
}

impl EngineSettings {
    pub fn apply(&mut self, f: &EngineFlags) {
        if let Some(i) = &f.inference {
            self.inference = (i != "local").then(|| i.clone());
        }
        if let Some(m) = &f.engine_model {
            self.model = m.clone();
        }
        if let Some(p) = &f.api_key_file {
            self.api_key_file = Some(p.clone());
        }
        if let Some(v) = &f.engine_flavor {
            self.flavor_name = Some(v.clone());
        }
        if let Some(t) = f.engine_timeout_ms {
            self.timeout_ms = t;
        }
        if let Some(r) = f.engine_retries {
            self.retries = r;
        }
        if let Some(n) = f.engine_max_in_flight {
            self.max_in_flight = n;
        }
    }

    /// The engine policy, when `--inference` names an engine: the prompt template and
    /// decoding from the model settings, the seed of the run.
    pub fn policy(&self, model: &ModelSettings, seed: u64) -> anyhow::Result<Option<EnginePolicy>> {
        let Some(spec) = &self.inference else {
            return Ok(None);
        };
        let base_url =
            EngineConfig::parse_spec(spec).map_err(|e| anyhow::anyhow!("--inference {e}"))?;
        anyhow::ensure!(
            self.timeout_ms >= 1,
            "--engine-timeout-ms must be at least 1"
        );
        anyhow::ensure!(
            self.max_in_flight >= 1,
            "--engine-max-in-flight must be at least 1"
        );
        model.check_decoding()?;
        let flavor = match &self.flavor_name {
            Some(v) => {
                EngineFlavor::parse(v).map_err(|e| anyhow::anyhow!("--engine-flavor {e}"))?
            }
            None => EngineFlavor::default(),
        };
        let client = EngineClient::new(EngineConfig {
            base_url,
            model: self.model.clone(),
            flavor,
            api_key: api_key(self.api_key_file.as_deref())?,
            timeout: Duration::from_millis(self.timeout_ms),
            retry: RetryPolicy {
                retries: self.retries,
                ..RetryPolicy::default()
            },
            max_in_flight: self.max_in_flight,
        })?;
        let template = model.template()?;
        let policy = EnginePolicy::new(client, template.clone(), model.decoding.clone(), seed);
        // With the checkpoint here too, every answer's prompt token ids (where the engine
        // returns them, as vLLM does) are checked against the in-process encoder's.
        let Some(dir) = &model.dir else {
            return Ok(Some(policy));
        };
        let encoder = PromptEncoder::from_dir(dir, template, model.decoding.image)
            .with_context(|| format!("--model {}: its prompt encoder", dir.display()))?;
        Ok(Some(policy.with_encoder(encoder)))
    }
}
