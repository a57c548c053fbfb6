//! The command line: clap derive, doc comments as help.

use std::path::PathBuf;

use clap::{Args, Parser, Subcommand, ValueEnum};

/// segactl: collect GUI-agent trajectories on Android apps (or SimWorld, the embedded
/// simulated phone) and improve the policy from them (SE-GA).
#[derive(Debug, Parser)]
#[command(name = "segactl", version, about, long_about = None)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Collect episodes: play task instances with a policy and record them in a run directory.
    Rollout(Box<RolloutArgs>),
    /// Benchmarks that measure against a baseline in the same run.
    Bench {
        #[command(subcommand)]
        command: BenchCommand,
    },
    /// Evaluate on ScreenSpot, AndroidControl, GUIOdyssey (offline) or the SimWorld suite.
    Eval(Box<crate::commands::eval::EvalArgs>),
    /// SimWorld tools: list the task suite, render a screen.
    Sim {
        #[command(subcommand)]
        command: SimCommand,
    },
    /// TTME memory directories: stats, export, import, rebuild.
    Memory {
        #[command(subcommand)]
        command: MemoryCommand,
    },
    /// MASE training: Stage I SFT or Stage II GRPO, resumable from checkpoints.
    Train {
        #[command(subcommand)]
        command: crate::commands::train::TrainCommand,
    },
    /// The self-evolution datasets (D_ground, D_evolve with D_GS) built from run directories.
    Data {
        #[command(subcommand)]
        command: crate::commands::data::DataCommand,
    },
    /// Multi-round self-evolution from a scenario file (`scenarios/`): rollout with TTME,
    /// goal-shifting, datasets, SFT, GRPO and evaluation, round after round, resumable.
    Campaign {
        #[command(subcommand)]
        command: crate::commands::campaign::CampaignCommand,
    },
    /// The policy model: create sega-tiny, inspect a checkpoint.
    Model {
        #[command(subcommand)]
        command: crate::commands::model::ModelCommand,
    },
    /// Serve the policy model behind an OpenAI-compatible API (chat completions with images and
    /// log-probabilities, LoRA adapters loaded at run time) on loopback.
    Serve(Box<crate::commands::serve::ServeArgs>),
    /// Serve a SimWorld phone over the ADB protocol (`adb connect 127.0.0.1:7555`).
    Simdevice(crate::commands::simdevice::SimdeviceArgs),
    /// Host environments for a rollout head on another process or machine: N devices join the
    /// head (`segactl rollout --listen-nodes`) over ractor_cluster and play its episodes.
    Node(Box<crate::commands::node::NodeArgs>),
}

/// Which policy chooses actions.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PolicyKind {
    /// The SimWorld oracle: a scripted expert that reads the UI tree (the ceiling, and the
    /// source of demonstrations).
    Oracle,
    /// Uniform random actions (the floor).
    Random,
    /// A Qwen2.5-VL checkpoint (`--model DIR`) on the SE-GA prompt.
    Model,
    /// Served by cluster nodes (`segactl node --serve-inference`): each step's request goes to
    /// a node's Inference actor. Needs `--listen-nodes`.
    Remote,
}

/// How much realism SimWorld adds (settle delays, pop-ups, jitter, permission prompts).
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RealismKind {
    /// Screens that settle late, random pop-ups, layout jitter, permission prompts.
    Default,
    /// A tame phone: none of the above.
    None,
}

/// Mutual TLS for the cluster's sessions (`segactl rollout --listen-nodes`, `segactl node`):
/// all three files or none. Every member presents a certificate the CA signed and checks its
/// peer's against it; the cookie still authenticates each node.
#[derive(Debug, Args, Clone, Default)]
pub struct TlsFlags {
    /// This member's certificate chain (PEM). The head's must name the host nodes give
    /// `--join` (an IP address or a DNS name).
    #[arg(long, requires_all = ["tls_key", "tls_ca"])]
    pub tls_cert: Option<PathBuf>,
    /// Its private key (PEM: PKCS#8, PKCS#1 or SEC1).
    #[arg(long, requires_all = ["tls_cert", "tls_ca"])]
    pub tls_key: Option<PathBuf>,
    /// The cluster's CA certificate (PEM).
    #[arg(long, requires_all = ["tls_cert", "tls_key"])]
    pub tls_ca: Option<PathBuf>,
}

impl TlsFlags {
    /// Whether any TLS flag was given.
    pub fn given(&self) -> bool {
        self.tls_cert.is_some() || self.tls_key.is_some() || self.tls_ca.is_some()
    }

    /// The TLS settings, read and checked now (before any session), or `None` without flags.
    pub fn load(&self) -> anyhow::Result<Option<sega_actors::cluster::tls::Tls>> {
        let (Some(cert), Some(key), Some(ca)) = (&self.tls_cert, &self.tls_key, &self.tls_ca)
        else {
            return Ok(None);
        };
        let files = sega_actors::cluster::tls::TlsFiles {
            cert: cert.clone(),
            key: key.clone(),
            ca: ca.clone(),
        };
        Ok(Some(sega_actors::cluster::tls::Tls::load(&files)?))
    }
}

/// Options shared by commands that build SimWorld devices.
#[derive(Debug, Args, Clone)]
pub struct SimArgs {
    /// Screen width in pixels.
    #[arg(long, default_value_t = 1080, env = "SEGACTL_WIDTH")]
    pub width: u32,
    /// Screen height in pixels.
    #[arg(long, default_value_t = 2400, env = "SEGACTL_HEIGHT")]
    pub height: u32,
    /// Realism knobs.
    #[arg(long, value_enum, default_value_t = RealismKind::Default)]
    pub realism: RealismKind,
}

/// `segactl rollout` flags. Each overrides the same key of `--config FILE.toml` (and of a
/// resumed run's manifest), which overrides the defaults shown.
#[derive(Debug, Args, Default)]
pub struct RolloutArgs {
    /// A TOML file with any of the keys below (snake_case, e.g. `workers = 8`).
    #[arg(long, env = "SEGACTL_CONFIG")]
    pub config: Option<PathBuf>,
    /// Continue the run in this directory after a crash or kill: episodes already recorded are
    /// not played again; its manifest supplies the settings.
    #[arg(long)]
    pub resume: Option<PathBuf>,
    /// Environment workers, one SimWorld device each [default: 8].
    #[arg(long, short = 'w', env = "SEGACTL_WORKERS")]
    pub workers: Option<usize>,
    /// The policy [default: model, the trained checkpoint shipped in models/sega-tiny-settings
    /// with its rollout.toml; `oracle` is the scripted ceiling, `random` the floor].
    #[arg(long, value_enum)]
    pub policy: Option<PolicyKind>,
    /// Task instances per template [default: 2].
    #[arg(long)]
    pub per_template: Option<u32>,
    /// Replicas of each task instance; a GRPO group is 16 [default: 1].
    #[arg(long)]
    pub group_size: Option<u32>,
    /// Cap every episode at this many steps; 0 keeps each task's budget (10x its complexity)
    /// [default: 0].
    #[arg(long)]
    pub max_steps: Option<u32>,
    /// Train online beside the rollout (GRPO; a model policy only; the `--learn-*` flags and
    /// the config's `[learner]` section set it, the paper's settings by default): checkpoints
    /// and published adapters go to this directory, and every adapter is served to the workers
    /// as a new policy version.
    #[arg(long)]
    pub learn: Option<PathBuf>,
    /// Only templates whose name starts with one of these, comma-separated
    /// (`contacts.,settings.wifi`) [default: all].
    #[arg(long, value_delimiter = ',')]
    pub tasks: Option<Vec<String>>,
    /// Suite seed: task instances derive their seeds from it [default: 0].
    #[arg(long)]
    pub seed: Option<u64>,
    /// Where run directories are created [default: runs].
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// The run's name [default: run-<unix time>].
    #[arg(long)]
    pub run_id: Option<String>,
    /// Do not save a screenshot per step.
    #[arg(long)]
    pub no_screenshots: bool,
    /// Serve Prometheus metrics here (`off` to disable) [default: 127.0.0.1:9464].
    #[arg(long, env = "SEGACTL_METRICS_ADDR")]
    pub metrics_addr: Option<String>,
    /// Inject seeded faults: a rate for every environment kind (`0.1`) or per kind
    /// (`panic=0.1,hang=0.1,slow=0.1,error=0.1,memory=0.01,seed=7`), per episode; `memory`
    /// panics the Memory actor's thread [default: none].
    #[arg(long)]
    pub chaos: Option<String>,
    /// A step taking longer than this counts as a hung worker [default: 30000].
    #[arg(long)]
    pub step_timeout_ms: Option<u64>,
    /// How long a chaos hang lasts [default: 60000].
    #[arg(long)]
    pub chaos_hang_ms: Option<u64>,
    /// Extra simulated device latency per step, like a slow emulator [default: 0].
    #[arg(long)]
    pub step_delay_ms: Option<u64>,
    /// Largest batch of the model's steps [default: 16].
    #[arg(long)]
    pub max_batch: Option<usize>,
    /// Longest wait for a model batch to fill, ms; scripted policies answer each step as it
    /// comes [default: 2].
    #[arg(long)]
    pub max_wait_ms: Option<u64>,
    /// Screen width in pixels [default: 1080].
    #[arg(long)]
    pub width: Option<u32>,
    /// Screen height in pixels [default: 2400].
    #[arg(long)]
    pub height: Option<u32>,
    /// SimWorld realism [default: default].
    #[arg(long, value_enum)]
    pub realism: Option<RealismKind>,
    #[command(flatten)]
    pub memory: MemoryFlags,
    #[command(flatten)]
    pub model: ModelFlags,
    #[command(flatten)]
    pub engine: EngineFlags,
    #[command(flatten)]
    pub learner: crate::commands::learner::LearnerFlags,
    /// No progress bar (logs and the summary only).
    #[arg(long)]
    pub quiet: bool,
    /// Make this rollout a cluster head: nodes (`segactl node --join`) connect here and their
    /// devices play its episodes. Port 0 picks a free port (printed). Nodes authenticate with
    /// the cookie; the traffic is encrypted only with `--tls-cert/--tls-key/--tls-ca`, so
    /// without them bind a non-loopback address only on a network you trust. With it,
    /// `--workers 0` runs no local device.
    #[arg(long, requires = "cookie_file")]
    pub listen_nodes: Option<std::net::SocketAddr>,
    /// The cluster cookie: the first line of this file (every node must read the same).
    #[arg(long)]
    pub cookie_file: Option<PathBuf>,
    #[command(flatten)]
    pub tls: TlsFlags,
    /// Where episodes run: `sim` (SimWorld in-process) or `adb` (devices) [default: sim].
    #[arg(long, value_enum)]
    pub env: Option<EnvKind>,
    /// adb devices, one worker each (`emulator-5554,127.0.0.1:7555`).
    #[arg(long, value_delimiter = ',')]
    pub serial: Option<Vec<String>>,
    /// The adb server, or `direct` for adb_client's own TCP transport to each `host:port`
    /// serial [default: 127.0.0.1:5037].
    #[arg(long)]
    pub adb_server: Option<String>,
    /// How adb devices are reset before each episode: `auto` (simworld on a segactl
    /// simdevice, clear elsewhere), `simworld`, `snapshot:NAME` (emulator console `avd
    /// snapshot load NAME`) or `clear` (home, force-stop + pm clear the task's apps, write its
    /// settings) [default: auto].
    #[arg(long)]
    pub adb_reset: Option<String>,
}

/// Where episodes run.
#[derive(
    Clone, Copy, Debug, Default, PartialEq, Eq, ValueEnum, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "snake_case")]
pub enum EnvKind {
    /// SimWorld, in-process.
    #[default]
    Sim,
    /// Android devices or emulators over adb (or `segactl simdevice`).
    Adb,
}

#[derive(Debug, Subcommand)]
pub enum SimCommand {
    /// List the task suite (templates, families, kinds, an example instruction).
    Tasks {
        /// One JSON object per template instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Render a task instance's screen to a PNG (optionally after some oracle steps).
    Show {
        /// Template name (see `segactl sim tasks`).
        #[arg(long)]
        task: String,
        /// Suite seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Instance index within the template.
        #[arg(long, default_value_t = 0)]
        index: u32,
        /// Play this many oracle steps before rendering.
        #[arg(long, default_value_t = 0)]
        steps: u32,
        /// Output PNG.
        #[arg(long, default_value = "shot.png")]
        out: PathBuf,
        /// Also print the UI tree.
        #[arg(long)]
        tree: bool,
        #[command(flatten)]
        sim: SimArgs,
    },
}

#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// The actor runtime against plain threads (same envs and policy), latency hiding with a
    /// simulated slow device, and the inference batch sizes.
    Rollout(BenchArgs),
    /// The ADB path: framebuffer vs `screencap -p`, and a step through adb vs the direct backend.
    Adb(crate::commands::bench::adb::BenchAdbArgs),
    /// A long rollout under chaos watched from outside: RSS, threads and open files over
    /// episodes (growth net of the memory's entries), restarts by cause, exactly-once, panics.
    Soak(crate::commands::bench::soak::BenchSoakArgs),
    /// The same self-evolution work (episodes at a simulated device latency feeding GRPO steps)
    /// lock-step (collect, stop, train, publish, resume) and asynchronously (`rollout --learn`).
    Evolve(Box<crate::commands::bench::evolve::BenchEvolveArgs>),
    /// One head and N nodes (processes on loopback) against one process with the same total
    /// workers at a simulated device latency: throughput ratio and bytes per step on the wire.
    Cluster(crate::commands::bench::cluster::BenchClusterArgs),
}

#[derive(Debug, Args)]
pub struct BenchArgs {
    /// Workers (and plain threads for the baseline).
    #[arg(long, default_value_t = 8)]
    pub workers: usize,
    /// Episodes for the efficiency comparison.
    #[arg(long, default_value_t = 160)]
    pub episodes: usize,
    /// Rounds of the efficiency comparison, each one plain-threads run then one actor run, so
    /// the machine's drift falls on both sides alike.
    #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u32).range(1..))]
    pub rounds: u32,
    /// Episodes for the latency-hiding comparison (the 1-worker run plays 1/workers of them).
    #[arg(long, default_value_t = 48)]
    pub latency_episodes: usize,
    /// Simulated device latency per step for the latency-hiding comparison, ms.
    #[arg(long, default_value_t = 200)]
    pub delay_ms: u64,
    /// Suite seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// φ for the memory-overhead comparison (MiniLM directory); hashed n-grams without it.
    #[arg(long, env = "SEGA_TEXT_ENCODER")]
    pub text_encoder: Option<PathBuf>,
    #[command(flatten)]
    pub sim: SimArgs,
    /// With `--model DIR`: (e) the model policy's rollout steps/s, N workers against 1.
    #[command(flatten)]
    pub model: ModelFlags,
    /// Episodes of the model-policy comparison.
    #[arg(long, default_value_t = 16)]
    pub model_episodes: usize,
    /// Steps per episode of the model-policy comparison (random weights never finish).
    #[arg(long, default_value_t = 4)]
    pub model_steps: u32,
    /// With `--model DIR`: also (f), the same N-worker model rollout through `segactl serve`'s
    /// HTTP API on loopback against in-process, in this run (the HTTP overhead as a ratio).
    #[arg(long)]
    pub through_serve: bool,
    /// Skip (a)-(d), the scripted-policy parts.
    #[arg(long)]
    pub model_only: bool,
    /// Run (a) alone, the orchestration efficiency (repeated runs of it are quick).
    #[arg(long, conflicts_with = "model_only")]
    pub efficiency_only: bool,
}

/// Where the model policy is served: in-process, or by an OpenAI-compatible engine.
#[derive(Debug, Default, Args)]
pub struct EngineFlags {
    /// `local` (the embedded model) or `openai:http://HOST:PORT/v1` (vLLM, SGLang, llama.cpp's
    /// server, `segactl serve`); the bearer token comes from SEGA_API_KEY or --api-key-file
    /// [default: local].
    #[arg(long)]
    pub inference: Option<String>,
    /// The engine's name of the base model (`--served-model-name`) [default: sega].
    #[arg(long)]
    pub engine_model: Option<String>,
    /// A file holding the engine's bearer token (else SEGA_API_KEY).
    #[arg(long)]
    pub api_key_file: Option<PathBuf>,
    /// The engine's dialect: `vllm` (adapters load at `/v1/load_lora_adapter`, also `segactl
    /// serve`), `sglang` (`/load_lora_adapter` at the server's root) or `llama-cpp` (llama.cpp's
    /// server: log-probabilities through `top_logprobs`, its default sampling filters turned
    /// off; no adapters, no `--learn`) [default: vllm].
    #[arg(long)]
    pub engine_flavor: Option<String>,
    /// One engine attempt's limit, ms [default: 60000].
    #[arg(long)]
    pub engine_timeout_ms: Option<u64>,
    /// Retries of a transient engine failure, with exponential backoff [default: 3].
    #[arg(long)]
    pub engine_retries: Option<u32>,
    /// Engine requests in flight at once [default: 64].
    #[arg(long)]
    pub engine_max_in_flight: Option<usize>,
}

/// The policy model of `--policy model`.
#[derive(Debug, Default, Args)]
pub struct ModelFlags {
    /// The checkpoint: an HF Qwen2.5-VL directory (config.json, safetensors, tokenizer.json),
    /// e.g. from `segactl model init`.
    #[arg(long, env = "SEGACTL_MODEL")]
    pub model: Option<PathBuf>,
    /// A PEFT LoRA adapter to serve over it (e.g. a `segactl train` checkpoint).
    #[arg(long)]
    pub adapter: Option<PathBuf>,
    /// Sampling temperature; 0 is greedy [default: 1 for rollouts, 0 for eval].
    #[arg(long)]
    pub temperature: Option<f32>,
    /// Nucleus sampling mass [default: 1].
    #[arg(long)]
    pub top_p: Option<f32>,
    /// Keep the k most likely tokens, 0 for all [default: 0].
    #[arg(long)]
    pub top_k: Option<usize>,
    /// Longest answer, in tokens [default: 384].
    #[arg(long)]
    pub max_new_tokens: Option<usize>,
    /// A prompt template JSON (`{"system": …, "user": …}`) instead of the paper's.
    #[arg(long)]
    pub prompt_template: Option<PathBuf>,
    /// Leave the screenshot out of the prompt (an ablation).
    #[arg(long)]
    pub no_image: bool,
    /// Where the model runs (serving, the online learner, `--image-encoder policy`): cpu,
    /// cuda:N (a build with `--features cuda`) or metal [default: cpu].
    #[arg(long, env = "SEGACTL_DEVICE")]
    pub device: Option<sega_actors::inference::model::device::DeviceSpec>,
    /// The KV cache's budget in MiB: sequences beyond it wait for room rather than fail
    /// (prompt + new tokens x the model's KV bytes per token) [default: 2048].
    #[arg(long)]
    pub kv_budget_mib: Option<u64>,
    /// Prefill every prompt whole: no reuse of the keys and values of prompt blocks shared
    /// across requests (the SE-GA system text, a group's context). The prefix cache gives the
    /// same tokens; turning it off is for measuring it.
    #[arg(long)]
    pub no_prefix_cache: bool,
}

/// TTME settings of a rollout (paper §4.1; defaults are the released SE-GA code's).
#[derive(Debug, Default, Args)]
pub struct MemoryFlags {
    /// Memory directory, shared by runs so experience accumulates; `off` runs without memory
    /// [default: <out>/memory].
    #[arg(long)]
    pub memory: Option<String>,
    /// φ: a sentence-embedding model directory (all-MiniLM-L6-v2 layout: config.json,
    /// model.safetensors, tokenizer.json); without it, weight-free hashed n-grams.
    #[arg(long, env = "SEGA_TEXT_ENCODER")]
    pub text_encoder: Option<PathBuf>,
    /// ψ: `screen` (the weight-free screen descriptor), `policy` (the `--model` checkpoint's
    /// vision tower, pooled) or `clip:DIR` (a CLIP/SigLIP vision tower) [default: screen].
    #[arg(long)]
    pub image_encoder: Option<String>,
    /// H: transitions in the episodic window [default: 10].
    #[arg(long)]
    pub memory_horizon: Option<usize>,
    /// K: rules and experiences retrieved per step [default: 3].
    #[arg(long)]
    pub memory_k: Option<usize>,
    /// λ of the experiential score (text vs screen similarity) [default: 0.7].
    #[arg(long)]
    pub memory_lambda: Option<f32>,
    /// Experiential retrieval: top-k, mixed, mixed:SHARE or success-only [default: top-k].
    #[arg(long)]
    pub memory_strategy: Option<String>,
}

#[derive(Debug, Subcommand)]
pub enum MemoryCommand {
    /// Counts per tier, encoders, what was discarded on open.
    Stats {
        dir: PathBuf,
        #[arg(long, env = "SEGA_TEXT_ENCODER")]
        text_encoder: Option<PathBuf>,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// Write entries (with their vectors) as JSONL, to stdout or --out.
    Export {
        dir: PathBuf,
        #[arg(long, env = "SEGA_TEXT_ENCODER")]
        text_encoder: Option<PathBuf>,
        /// semantic, experiential or all.
        #[arg(long, default_value = "all")]
        tier: String,
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Add entries from a JSONL file (as export writes them; rules may omit their vector, or
    /// be a rules TOML file). Validates every line before writing any.
    Import {
        dir: PathBuf,
        file: PathBuf,
        #[arg(long, env = "SEGA_TEXT_ENCODER")]
        text_encoder: Option<PathBuf>,
    },
    /// Re-embed every text key with the given text encoder (e.g. after switching from hashed
    /// n-grams to MiniLM) into a fresh directory, then swap it in; the old one is kept as
    /// DIR.before-rebuild.
    Rebuild {
        dir: PathBuf,
        #[arg(long, env = "SEGA_TEXT_ENCODER")]
        text_encoder: Option<PathBuf>,
    },
}
