//! A rollout's configuration: timeouts (one per purpose), the restart policy, batching, the
//! memory and the learner. Plain data, read by the supervisor and handed to each actor.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use crate::emulator::factory::EnvFactory;
use crate::inference::factory::PolicyFactory;
use crate::inference::model::device::DeviceSpec;
use crate::inference::model::lora::LoraConfig;
use crate::learner::evolve::GrpoConfig;
use crate::prompt::PromptTemplate;
use crate::task::TaskInstance;

/// Timeouts on every wait, and the restart policy.
#[derive(Clone, Debug, PartialEq)]
pub struct Timeouts {
    /// One env call (reset, step+observe+probe); past it the worker counts as hung.
    pub step: Duration,
    /// One inference request.
    pub inference: Duration,
    /// One memory request (a step's retrieval, an episode's lesson).
    pub memory: Duration,
    /// Verification and recording of one episode.
    pub verify: Duration,
    pub record: Duration,
    /// A control message (dispatcher, stats).
    pub control: Duration,
}

impl Default for Timeouts {
    fn default() -> Timeouts {
        Timeouts {
            step: Duration::from_secs(30),
            inference: Duration::from_secs(60),
            memory: Duration::from_secs(60),
            verify: Duration::from_secs(30),
            record: Duration::from_secs(60),
            control: Duration::from_secs(10),
        }
    }
}

/// Restart behaviour of the supervisor.
#[derive(Clone, Debug, PartialEq)]
pub struct RestartPolicy {
    /// First backoff; doubles per consecutive failure.
    pub backoff: Duration,
    pub max_backoff: Duration,
    /// A worker failing this many times in a row (no episode recorded in between) is retired.
    pub retire_after: u32,
    /// Attempts of one episode on fresh environments before it is given up (or its group is
    /// requeued whole).
    pub max_attempts: u32,
}

impl Default for RestartPolicy {
    fn default() -> RestartPolicy {
        RestartPolicy {
            backoff: Duration::from_millis(50),
            max_backoff: Duration::from_secs(2),
            retire_after: 8,
            max_attempts: 4,
        }
    }
}

/// A model's dynamic batching (its server's largest batch and longest wait to fill one); a
/// scripted policy answers each step as it comes.
#[derive(Clone, Debug, PartialEq)]
pub struct BatchConfig {
    pub max_batch: usize,
    pub max_wait: Duration,
}

impl Default for BatchConfig {
    fn default() -> BatchConfig {
        BatchConfig {
            max_batch: 16,
            max_wait: Duration::from_millis(2),
        }
    }
}

/// Everything a rollout needs.
pub struct RolloutConfig {
    pub run_dir: PathBuf,
    pub tasks: Vec<TaskInstance>,
    pub group_size: u32,
    pub workers: usize,
    pub screenshots: bool,
    pub env: Arc<dyn EnvFactory>,
    pub policy: Arc<dyn PolicyFactory>,
    pub timeouts: Timeouts,
    pub restart: RestartPolicy,
    /// TTME's long-term memory; `None` runs without memory contexts.
    pub memory: Option<MemorySetup>,
    /// Online GRPO beside the rollout (a model policy only): the Learner trains on every
    /// recorded episode and publishes adapters to the model thread rollouts are served from.
    pub learner: Option<LearnerConfig>,
}

/// The Memory actor's configuration and encoders (loaded once, shared across restarts).
#[derive(Clone)]
pub struct MemorySetup {
    pub cfg: crate::memory::bank::MemoryConfig,
    pub text: Arc<dyn crate::memory::encoders::TextEncoder>,
    pub image: Arc<dyn crate::memory::encoders::ImageEncoder>,
}

/// How the learner trains and publishes.
#[derive(Clone, Debug)]
pub struct LearnerConfig {
    /// The base checkpoint (the model the server serves under the adapters).
    pub model: PathBuf,
    /// Checkpoints (`step-N/`), published adapters (`published/vN/`), `metrics.jsonl`, `LOCK`.
    pub out: PathBuf,
    pub lora: LoraConfig,
    pub template: PromptTemplate,
    /// Attach each context's screenshot to its prompt: the rollout's `Decoding::image`, so the
    /// learner samples and scores the prompt the worker's model acted on.
    pub image: bool,
    pub grpo: GrpoConfig,
    /// GRPO steps per published version (each publication is preceded by a checkpoint).
    pub publish_every: u64,
    /// Largest learner version − data version admitted (ARCHITECTURE.md: default 1).
    pub max_staleness: u64,
    /// Contexts held waiting for a step at most; beyond it the oldest are dropped.
    pub max_pending: usize,
    /// How long a generation or a weight swap may take on the server.
    pub server_timeout: Duration,
    /// How long a new learner waits for the one it replaces to release `out/LOCK`.
    pub lock_wait: Duration,
    /// Where it trains (the rollout's `--device`).
    pub device: DeviceSpec,
}

impl LearnerConfig {
    /// The paper's GRPO settings over `model`, writing into `out`.
    pub fn new(model: PathBuf, out: PathBuf) -> LearnerConfig {
        LearnerConfig {
            model,
            out,
            lora: LoraConfig::paper(),
            template: PromptTemplate::default(),
            image: true,
            grpo: GrpoConfig::default(),
            publish_every: 1,
            max_staleness: 1,
            max_pending: 4096,
            server_timeout: Duration::from_secs(600),
            lock_wait: Duration::from_secs(600),
            device: DeviceSpec::Cpu,
        }
    }
}
