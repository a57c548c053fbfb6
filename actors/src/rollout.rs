//! A rollout: the supervised actor tree that collects episodes.
//!
//! [`start`] builds the tree under a [`supervisor::RolloutSupervisor`]: the Recorder (which
//! reads back what a resumed run already holds), the Verifier, the Inference actor, the
//! Dispatcher and N EnvWorkers. Actors find each other through [`Peers`], which the supervisor
//! updates when it restarts one, so a restart is invisible to the others.

use std::collections::BTreeSet;
use std::path::PathBuf;
use std::sync::{Arc, RwLock};
use std::time::Duration;

use ractor::{Actor, ActorRef};
use thiserror::Error;

use crate::dispatcher::actor::{DispatcherMessage, Progress};
use crate::emulator::chaos::{ChaosConfig, ChaosEnv};
use crate::emulator::env::{EmulatorError, Env, TaskJudge};
use crate::emulator::sim::{SimConfig, SimWorld};
use crate::inference::actor::InferenceMessage;
use crate::inference::policy::{OraclePolicy, Policy, RandomPolicy};
use crate::recorder::RecorderMessage;
use crate::supervisor::{RolloutSupervisor, SupervisorArgs, SupervisorMessage};
use crate::task::TaskInstance;
use crate::trajectory::{read_episodes, RunDir, RunDirError};
use crate::verifier::VerifierMessage;

/// Builds environments for workers and judges for the verifier.
pub trait EnvFactory: Send + Sync + 'static {
    /// A fresh environment for worker `slot`, incarnation `incarnation` (restarts count up).
    fn env(&self, slot: usize, incarnation: u32) -> Result<Box<dyn Env>, EmulatorError>;
    /// Judges task instances for the verifier.
    fn judge(&self) -> Box<dyn TaskJudge + Send>;
    /// How the verifier establishes the sub-goals an episode reached (goal-shifting); none by
    /// default.
    fn hindsight(&self) -> crate::verifier::hindsight::Hindsight {
        crate::verifier::hindsight::Hindsight::Off
    }
}

/// Builds policies for the inference actor (one per episode: scripted policies keep
/// per-episode state).
pub trait PolicyFactory: Send + Sync + 'static {
    fn name(&self) -> &'static str;
    fn create(&self, stream: u64) -> Box<dyn Policy>;
    /// A model policy: the Inference actor then serves it on its model thread, batching every
    /// worker's steps together, instead of running one session per episode.
    fn model(&self) -> Option<&crate::inference::model_policy::ModelPolicy> {
        None
    }
}

/// SimWorld devices, optionally with injected faults.
pub struct SimFactory {
    pub sim: SimConfig,
    pub chaos: ChaosConfig,
    /// Extra simulated device latency per step (emulators are slow; the benchmark uses this).
    pub step_delay: Duration,
}

/// SimWorld with a fixed extra latency per step.
struct Delayed<E> {
    inner: E,
    delay: Duration,
}

impl<E: Env> Env for Delayed<E> {
    fn reset(
        &mut self,
        task: &TaskInstance,
    ) -> Result<crate::observation::Observation, EmulatorError> {
        self.inner.reset(task)
    }
    fn observe(&mut self) -> Result<crate::observation::Observation, EmulatorError> {
        self.inner.observe()
    }
    fn step(
        &mut self,
        action: &crate::action::Action,
    ) -> Result<crate::emulator::env::StepOutcome, EmulatorError> {
        std::thread::sleep(self.delay);
        self.inner.step(action)
    }
    fn probe(&mut self) -> Result<crate::task::StateProbe, EmulatorError> {
        self.inner.probe()
    }
    fn close(&mut self) -> Result<(), EmulatorError> {
        self.inner.close()
    }
}

impl EnvFactory for SimFactory {
    fn env(&self, slot: usize, incarnation: u32) -> Result<Box<dyn Env>, EmulatorError> {
        let sim = SimWorld::new(self.sim.clone());
        let stream = ((slot as u64) << 32) | u64::from(incarnation);
        let env: Box<dyn Env> = match (self.chaos.is_active(), self.step_delay.is_zero()) {
            (false, true) => Box::new(sim),
            (false, false) => Box::new(Delayed {
                inner: sim,
                delay: self.step_delay,
            }),
            (true, true) => Box::new(ChaosEnv::new(sim, self.chaos.clone(), stream)),
            (true, false) => Box::new(ChaosEnv::new(
                Delayed {
                    inner: sim,
                    delay: self.step_delay,
                },
                self.chaos.clone(),
                stream,
            )),
        };
        Ok(env)
    }

    fn judge(&self) -> Box<dyn TaskJudge + Send> {
        Box::new(SimWorld::new(self.sim.clone()))
    }

    fn hindsight(&self) -> crate::verifier::hindsight::Hindsight {
        crate::verifier::hindsight::Hindsight::Replay(self.sim.clone())
    }
}

/// The scripted policies, by name.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ScriptedPolicy {
    Oracle,
    Random { seed: u64 },
}

impl PolicyFactory for ScriptedPolicy {
    fn name(&self) -> &'static str {
        match self {
            ScriptedPolicy::Oracle => "oracle",
            ScriptedPolicy::Random { .. } => "random",
        }
    }

    fn create(&self, stream: u64) -> Box<dyn Policy> {
        match self {
            ScriptedPolicy::Oracle => Box::new(OraclePolicy::new()),
            ScriptedPolicy::Random { seed } => Box::new(RandomPolicy::new(seed ^ stream)),
        }
    }
}

/// Timeouts on every wait, and the restart policy.
#[derive(Clone, Debug, PartialEq)]
pub struct Timeouts {
    /// One env call (reset, step+observe+probe); past it the worker counts as hung.
    pub step: Duration,
    /// One inference request.
    pub inference: Duration,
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

/// Inference batching.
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
    pub batch: BatchConfig,
    /// TTME's long-term memory; `None` runs without memory contexts.
    pub memory: Option<MemorySetup>,
    /// Online GRPO beside the rollout (a model policy only): the Learner trains on every
    /// recorded episode and publishes adapters to the model thread rollouts are served from.
    pub learner: Option<crate::learner::actor::LearnerConfig>,
}

/// The Memory actor's configuration and encoders (loaded once, shared across restarts).
#[derive(Clone)]
pub struct MemorySetup {
    pub cfg: crate::memory::bank::MemoryConfig,
    pub text: Arc<dyn crate::memory::encoders::TextEncoder>,
    pub image: Arc<dyn crate::memory::encoders::ImageEncoder>,
}

/// Live references to the singleton actors, updated by the supervisor on restart.
#[derive(Clone, Default)]
pub struct Peers {
    inner: Arc<RwLock<PeerRefs>>,
}

#[derive(Clone, Default)]
pub struct PeerRefs {
    pub supervisor: Option<ActorRef<SupervisorMessage>>,
    pub dispatcher: Option<ActorRef<DispatcherMessage>>,
    pub inference: Option<ActorRef<InferenceMessage>>,
    pub verifier: Option<ActorRef<VerifierMessage>>,
    pub recorder: Option<ActorRef<RecorderMessage>>,
    pub memory: Option<ActorRef<crate::memory::actor::MemoryMessage>>,
    pub learner: Option<ActorRef<crate::learner::actor::LearnerMessage>>,
}

impl Peers {
    pub fn get(&self) -> PeerRefs {
        self.inner
            .read()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .clone()
    }

    pub fn update(&self, f: impl FnOnce(&mut PeerRefs)) {
        let mut g = self
            .inner
            .write()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        f(&mut g);
    }
}

/// Why a rollout could not run.
#[derive(Debug, Error)]
pub enum RolloutError {
    #[error("run directory: {0}")]
    RunDir(#[from] RunDirError),
    #[error("starting the actor tree: {0}")]
    Spawn(String),
    #[error("the rollout stopped before finishing: {0}")]
    Aborted(String),
}

/// A running rollout.
pub struct RolloutHandle {
    pub supervisor: ActorRef<SupervisorMessage>,
    pub join: tokio::task::JoinHandle<()>,
    pub peers: Peers,
    /// Episodes already recorded when the run started (resume).
    pub resumed: usize,
    /// The log's torn last line was discarded on resume.
    pub torn_tail: bool,
}

impl RolloutHandle {
    /// Progress, if the dispatcher answers.
    pub async fn progress(&self) -> Option<Progress> {
        let d = self.peers.get().dispatcher?;
        d.call(
            |reply| DispatcherMessage::Stats { reply },
            Some(Duration::from_secs(2)),
        )
        .await
        .ok()?
        .success_or_none()
    }

    /// Waits for the supervisor to stop (all episodes recorded, or the run aborted).
    pub async fn wait(self) -> Result<RolloutOutcome, RolloutError> {
        let sup = self.supervisor.clone();
        let outcome = sup
            .call(|reply| SupervisorMessage::WaitFinished { reply }, None)
            .await
            .map_err(|e| RolloutError::Aborted(e.to_string()))?;
        let _ = self.join.await;
        match outcome {
            ractor::rpc::CallResult::Success(o) => o.map_err(RolloutError::Aborted),
            other => Err(RolloutError::Aborted(format!("{other:?}"))),
        }
    }
}

/// How a finished rollout ended (`segactl rollout` writes it to the run's `outcome.json`).
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RolloutOutcome {
    /// Episodes in the log (a resumed run's earlier ones included).
    pub recorded: usize,
    pub restarts: u64,
    /// Restarts by (actor, cause).
    pub restarts_by: Vec<(String, String, u64)>,
    pub retired_workers: usize,
}

trait SuccessOrNone<T> {
    fn success_or_none(self) -> Option<T>;
}

impl<T> SuccessOrNone<T> for ractor::rpc::CallResult<T> {
    fn success_or_none(self) -> Option<T> {
        match self {
            ractor::rpc::CallResult::Success(t) => Some(t),
            _ => None,
        }
    }
}

/// Starts the actor tree. The run directory is created (or resumed: its episodes are read
/// back, a torn last line discarded, and those episodes are not played again).
pub async fn start(cfg: RolloutConfig) -> Result<RolloutHandle, RolloutError> {
    let run = RunDir::new(&cfg.run_dir);
    run.create()?;
    let log = read_episodes(&run.episodes())?;
    if log.torn_tail {
        tracing::warn!(
            "{}: discarded a torn last line (the previous run was killed mid-write)",
            run.episodes().display()
        );
        truncate(&run.episodes(), log.valid_len)?;
    }
    let relabels =
        crate::trajectory::read_jsonl::<crate::verifier::hindsight::Relabel>(&run.relabels())?;
    if relabels.torn_tail {
        tracing::warn!("{}: discarded a torn last line", run.relabels().display());
        truncate(&run.relabels(), relabels.valid_len)?;
    }
    let done: BTreeSet<String> = log.records.iter().map(|r| r.episode_id.clone()).collect();
    let peers = Peers::default();
    let args = SupervisorArgs {
        cfg: Arc::new(cfg),
        peers: peers.clone(),
        already_done: done.clone(),
    };
    let (supervisor, join) = Actor::spawn(None, RolloutSupervisor, args)
        .await
        .map_err(|e| RolloutError::Spawn(e.to_string()))?;
    Ok(RolloutHandle {
        supervisor,
        join,
        peers,
        resumed: done.len(),
        torn_tail: log.torn_tail,
    })
}

fn truncate(path: &std::path::Path, len: u64) -> Result<(), RolloutError> {
    let f = std::fs::OpenOptions::new()
        .write(true)
        .open(path)
        .and_then(|f| f.set_len(len).and_then(|_| f.sync_all()));
    f.map_err(|source| {
        RolloutError::RunDir(RunDirError::Io {
            op: "truncate the torn tail of",
            path: path.to_path_buf(),
            source,
        })
    })
}
