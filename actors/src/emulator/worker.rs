//! The EnvWorker actor: owns one environment and plays the episodes the dispatcher hands it.
//!
//! Env calls block (rendering, adb round trips), so each runs on the blocking pool with the env
//! moved into the call and back; a call past the step timeout marks the worker hung — the env
//! stays with the stuck thread, the worker fails, and the supervisor starts a fresh one. A
//! panic inside the env resurfaces as the worker's own panic. Either way the dispatcher retries
//! the episode on a fresh env, and the recorder's ledger keeps it from being recorded twice.

use std::sync::Arc;
use std::time::{Duration, Instant};

use ractor::rpc::CallResult;
use ractor::{Actor, ActorProcessingErr, ActorRef, ActorStatus, RpcReplyPort};
use thiserror::Error;

use crate::action::Action;
use crate::dispatcher::actor::{DispatcherMessage, Work};
use crate::dispatcher::ledger::Assignment;
use crate::emulator::env::{EmulatorError, Env, StepOutcome};
use crate::inference::actor::{Decision, InferenceMessage};
use crate::learner::actor::{LearnerMessage, TrainingContext};
use crate::learner::dataset::Example;
use crate::learner::reward::Reference;
use crate::memory::actor::{MemoryMessage, Retrieval};
use crate::memory::encoders::MemoryError;
use crate::memory::episodic::{describe_screen, target_label, EpisodicWindow};
use crate::memory::StepContext;
use crate::observation::Observation;
use crate::prompt::PromptContext;
use crate::recorder::{Appended, RecorderMessage};
use crate::rollout::{EnvFactory, PeerRefs, Peers, Timeouts};
use crate::supervisor::SupervisorMessage;
use crate::task::StateProbe;
use crate::telemetry;
use crate::trajectory::{EpisodeRecord, Outcome, RunDir, Step, StepMemory};
use crate::verifier::{summary, VerifierMessage};

/// Why a worker failed (its supervisor restarts it and labels the restart with [`cause`]).
///
/// [`cause`]: WorkerFailure::cause
#[derive(Debug, Error)]
pub enum WorkerFailure {
    #[error("env {op} hung past {ms} ms")]
    Hang { op: &'static str, ms: u64 },
    #[error("env {op} failed: {source}")]
    Env {
        op: &'static str,
        source: EmulatorError,
    },
    #[error("inference: {0}")]
    Inference(String),
    #[error("{peer}: {detail}")]
    Peer { peer: &'static str, detail: String },
}

impl WorkerFailure {
    pub fn cause(&self) -> &'static str {
        match self {
            WorkerFailure::Hang { .. } => "hang",
            WorkerFailure::Env { .. } => "env_error",
            WorkerFailure::Inference(_) => "inference",
            WorkerFailure::Peer { .. } => "peer",
        }
    }
}

pub enum EnvWorkerMessage {
    /// Ask the dispatcher for work and play it.
    Pull,
}

pub struct EnvWorkerArgs {
    pub slot: usize,
    pub incarnation: u32,
    pub env: Arc<dyn EnvFactory>,
    pub peers: Peers,
    pub timeouts: Timeouts,
    pub screenshots: bool,
    pub policy: &'static str,
    /// H of the episodic window when the rollout has a memory.
    pub horizon: Option<usize>,
    /// Qualifies episode ids in the memory, which outlives runs (`<run>/<episode>`).
    pub run_id: Arc<str>,
}

pub struct EnvWorkerActor;

pub struct EnvWorkerState {
    slot: usize,
    env: Option<Box<dyn Env>>,
    peers: Peers,
    timeouts: Timeouts,
    screenshots: bool,
    policy: &'static str,
    horizon: Option<usize>,
    run_id: Arc<str>,
}

/// Attempts of a memory request before the step fails (the Memory actor may be restarting).
const MEMORY_ATTEMPTS: u32 = 4;

/// Asks the Memory actor (whichever incarnation is current) with retries and backoff, so a
/// memory restart delays the step instead of failing the episode.
async fn ask_memory<T: Send + 'static>(
    peers: &Peers,
    timeout: Duration,
    msg: impl Fn(ractor::RpcReplyPort<Result<T, MemoryError>>) -> MemoryMessage,
) -> Result<T, WorkerFailure> {
    let mut last = String::from("not running");
    for attempt in 0..MEMORY_ATTEMPTS {
        if attempt > 0 {
            tokio::time::sleep(Duration::from_millis(50 << (2 * attempt))).await;
        }
        let Some(memory) = peers.get().memory else {
            continue;
        };
        match memory.call(&msg, Some(timeout)).await {
            Ok(CallResult::Success(Ok(t))) => return Ok(t),
            Ok(CallResult::Success(Err(e))) => {
                metrics::counter!(telemetry::MEMORY_ERRORS, "kind" => e.kind()).increment(1);
                return Err(WorkerFailure::Peer {
                    peer: "memory",
                    detail: e.to_string(),
                });
            }
            Ok(CallResult::Timeout) => last = "timed out".into(),
            Ok(CallResult::SenderError) => last = "dropped the request".into(),
            Err(e) => last = e.to_string(),
        }
    }
    Err(WorkerFailure::Peer {
        peer: "memory",
        detail: last,
    })
}

/// How often a worker looks for a singleton peer the supervisor is bringing back.
const PEER_POLL: Duration = Duration::from_millis(25);

/// The current incarnation of a singleton peer, waiting up to `patience` while it is down
/// (killed, and not yet respawned after its backoff): a peer's restart should delay an episode,
/// not burn one of its attempts.
async fn live<M: ractor::Message>(
    peers: &Peers,
    peer: &'static str,
    patience: Duration,
    pick: impl Fn(PeerRefs) -> Option<ActorRef<M>>,
) -> Result<ActorRef<M>, WorkerFailure> {
    let deadline = Instant::now() + patience;
    loop {
        if let Some(r) = pick(peers.get()) {
            if r.get_status() == ActorStatus::Running {
                return Ok(r);
            }
        }
        if Instant::now() >= deadline {
            return Err(WorkerFailure::Peer {
                peer,
                detail: format!("not running after {} ms", patience.as_millis()),
            });
        }
        tokio::time::sleep(PEER_POLL).await;
    }
}

/// Calls a peer whose request can be repeated (the verifier judges a record, the recorder
/// refuses duplicates), again on its successor when it dies holding the request, for up to
/// `timeout` in all. A timeout is not repeated: that peer is alive and stuck.
async fn call_again<M: ractor::Message, T: Send + 'static>(
    peers: &Peers,
    peer: &'static str,
    timeout: Duration,
    pick: impl Fn(PeerRefs) -> Option<ActorRef<M>>,
    msg: impl Fn(RpcReplyPort<T>) -> M,
) -> Result<T, WorkerFailure> {
    let deadline = Instant::now() + timeout;
    loop {
        let patience = deadline.saturating_duration_since(Instant::now());
        let r = live(peers, peer, patience, &pick).await?;
        match r.call(&msg, Some(timeout)).await {
            Ok(CallResult::Success(t)) => return Ok(t),
            Ok(CallResult::SenderError) | Err(_) if Instant::now() < deadline => {
                tokio::time::sleep(PEER_POLL).await;
            }
            other => return peer_err(peer, other),
        }
    }
}

/// Runs `f` on the env on the blocking pool, with a timeout.
async fn blocking<T: Send + 'static>(
    env: &mut Option<Box<dyn Env>>,
    timeout: Duration,
    op: &'static str,
    f: impl FnOnce(&mut Box<dyn Env>) -> Result<T, EmulatorError> + Send + 'static,
) -> Result<T, WorkerFailure> {
    let mut e = env.take().ok_or(WorkerFailure::Hang { op, ms: 0 })?;
    let handle = tokio::task::spawn_blocking(move || {
        let r = f(&mut e);
        (e, r)
    });
    match tokio::time::timeout(timeout, handle).await {
        Err(_) => Err(WorkerFailure::Hang {
            op,
            ms: timeout.as_millis() as u64,
        }),
        Ok(Err(join)) if join.is_panic() => std::panic::resume_unwind(join.into_panic()),
        Ok(Err(join)) => Err(WorkerFailure::Peer {
            peer: "blocking pool",
            detail: join.to_string(),
        }),
        Ok(Ok((e, r))) => {
            *env = Some(e);
            r.map_err(|source| WorkerFailure::Env { op, source })
        }
    }
}

fn peer_err<T>(
    peer: &'static str,
    r: Result<CallResult<T>, impl std::fmt::Display>,
) -> Result<T, WorkerFailure> {
    match r {
        Ok(CallResult::Success(t)) => Ok(t),
        Ok(CallResult::Timeout) => Err(WorkerFailure::Peer {
            peer,
            detail: "timed out".into(),
        }),
        Ok(CallResult::SenderError) => Err(WorkerFailure::Peer {
            peer,
            detail: "dropped the request".into(),
        }),
        Err(e) => Err(WorkerFailure::Peer {
            peer,
            detail: e.to_string(),
        }),
    }
}

fn phase(name: &'static str, since: Instant) {
    metrics::histogram!(telemetry::STEP_LATENCY, "phase" => name)
        .record(since.elapsed().as_secs_f64());
}

type StepResult = (StepOutcome, StateProbe, Option<Observation>);

/// A step as the learner trains on it: the prompt context and screenshot the policy was given,
/// the action it chose as the reference (its box from the UI tree), and, as the data's
/// version, the oldest policy among the steps so far (they wrote the history in the prompt).
fn training_context(
    episode: &str,
    index: u32,
    context: PromptContext,
    obs: &Observation,
    decision: &Decision,
    oldest: u64,
) -> TrainingContext {
    TrainingContext {
        example: Example {
            episode: episode.to_string(),
            step: index,
            context,
            target: decision.output.clone().unwrap_or_default(),
            reference: Reference::on_screen(decision.action.clone(), obs),
            screenshot: Some(obs.screenshot.clone()),
        },
        policy_version: oldest,
    }
}

impl EnvWorkerActor {
    async fn play(&self, state: &mut EnvWorkerState, a: Assignment) -> Result<(), WorkerFailure> {
        let started = Instant::now();
        let t = &state.timeouts;
        // Every peer is looked up when it is needed, so one restarted meanwhile is found.
        live(&state.peers, "inference", t.inference, |p| p.inference).await?;
        let task = a.task.clone();
        let session = format!("{}~{}", a.episode_id, a.attempt);

        let reset_task = task.clone();
        let t0 = Instant::now();
        let (mut obs, before) = blocking(&mut state.env, t.step, "reset", move |e| {
            let obs = e.reset(&reset_task)?;
            let probe = e.probe()?;
            Ok((obs, probe))
        })
        .await?;
        phase("env", t0);
        let mut after = before.clone();
        let mut steps = Vec::new();
        // The probe after every step: adb sub-goals are judged on them, SimWorld's replay is
        // checked against them.
        let mut states = Vec::new();
        let mut window = state.horizon.map(EpisodicWindow::new);
        // Σ ψ(o_t) over the episode: k^task of the experience it leaves.
        let mut screen_sum: Vec<f32> = Vec::new();
        // The model's own summary of its progress, fed back at the next step.
        let mut history: Option<String> = None;
        // With a learner: each step's context exactly as the policy saw it.
        let mut learn = state.peers.get().learner.is_some().then(Vec::new);
        let mut oldest = u64::MAX;
        for index in 0..task.step_budget {
            let mut context = None;
            let mut step_memory = None;
            if let Some(window) = &window {
                let t0 = Instant::now();
                let (instruction, shot) = (task.instruction.clone(), obs.screenshot.clone());
                let r: Retrieval =
                    ask_memory(&state.peers, t.inference, |reply| MemoryMessage::Retrieve {
                        instruction: instruction.clone(),
                        screenshot: shot.clone(),
                        reply,
                    })
                    .await?;
                phase("retrieval", t0);
                if screen_sum.is_empty() {
                    screen_sum = vec![0.0; r.screen_key.len()];
                }
                for (s, v) in screen_sum.iter_mut().zip(r.screen_key.iter()) {
                    *s += v;
                }
                step_memory = Some(StepMemory {
                    semantic: crate::memory::bank::ids(&r.context.semantic),
                    experiential: crate::memory::bank::ids(&r.context.experiential),
                });
                context = Some(Arc::new(StepContext {
                    episodic: window.context(),
                    memory: r.context,
                }));
            }
            let t0 = Instant::now();
            // Asked again of a restarted Inference: a model keeps no per-episode state, and a
            // scripted policy's successor refuses a session it never began (the episode is
            // then retried).
            let decision = call_again(
                &state.peers,
                "inference",
                t.inference,
                |p| p.inference,
                |reply| InferenceMessage::Generate {
                    episode: session.clone(),
                    task: task.clone(),
                    obs: obs.clone(),
                    context: context.clone(),
                    step: index,
                    history: history.clone(),
                    reply,
                },
            )
            .await?
            .map_err(|e| WorkerFailure::Inference(e.to_string()))?;
            phase("inference", t0);
            if let Some(learn) = &mut learn {
                oldest = oldest.min(decision.version);
                let ctx =
                    PromptContext::of_step(&task.instruction, history.clone(), context.as_deref());
                learn.push(training_context(
                    &a.episode_id,
                    index,
                    ctx,
                    &obs,
                    &decision,
                    oldest,
                ));
            }
            history = decision.summary.clone();
            let screenshot = if state.screenshots {
                if let Some(r) = &state.peers.get().recorder {
                    let _ = r.cast(RecorderMessage::Shot {
                        episode_id: a.episode_id.clone(),
                        step: index,
                        image: obs.screenshot.clone(),
                    });
                }
                Some(RunDir::shot_relative(&a.episode_id, index))
            } else {
                None
            };
            let action: Action = decision.action.clone();
            let t0 = Instant::now();
            let act = action.clone();
            let (outcome, probe, next): StepResult =
                blocking(&mut state.env, t.step, "step", move |e| {
                    let o = e.step(&act)?;
                    let p = e.probe()?;
                    let n = if o.done { None } else { Some(e.observe()?) };
                    Ok((o, p, n))
                })
                .await?;
            phase("env", t0);
            metrics::counter!(telemetry::STEPS).increment(1);
            steps.push(Step {
                index,
                action,
                output: decision.output,
                format_ok: decision.format_error.is_none(),
                format_error: decision.format_error,
                effective: outcome.effective,
                time_ms: obs.time_ms,
                elapsed_ms: outcome.elapsed_ms,
                policy_version: decision.version,
                screenshot,
                target: target_label(&obs, &decision.action),
                screen: Some(describe_screen(&obs)),
                memory: step_memory,
            });
            states.push(probe.clone());
            after = probe;
            match next {
                Some(n) if !outcome.done => {
                    if let Some(w) = &mut window {
                        w.push(&obs, &decision.action, &n);
                    }
                    obs = n
                }
                _ => break,
            }
        }
        if let Some(inference) = state.peers.get().inference {
            let _ = inference.cast(InferenceMessage::End { episode: session });
        }
        // How far behind the policy that ended the episode each step's policy was: weight
        // updates that landed mid-episode make its early steps off-policy.
        let newest = steps.iter().map(|s| s.policy_version).max().unwrap_or(0);
        for s in &steps {
            metrics::histogram!(telemetry::STALENESS).record((newest - s.policy_version) as f64);
        }

        let states = Arc::new(states);
        let draft = EpisodeRecord {
            episode_id: a.episode_id.clone(),
            task: (*task).clone(),
            replica: a.replica,
            policy: state.policy.to_string(),
            steps,
            outcome: Outcome::Error,
            score: 0.0,
            reward: 0.0,
            answer: None,
            completed: false,
            parts: Vec::new(),
            subgoals: Vec::new(),
            error: None,
            wall_ms: 0,
        };
        let mut record = call_again(
            &state.peers,
            "verifier",
            t.verify,
            |p| p.verifier,
            |reply| VerifierMessage::Verify {
                record: Box::new(draft.clone()),
                before: Box::new(before.clone()),
                after: Box::new(after.clone()),
                states: states.clone(),
                reply,
            },
        )
        .await?
        .map_err(|e| WorkerFailure::Peer {
            peer: "verifier",
            detail: e.to_string(),
        })?;
        record.wall_ms = started.elapsed().as_millis() as u64;
        let t0 = Instant::now();
        let success = record.outcome == Outcome::Success;
        let lesson = window.is_some().then(|| {
            let norm = screen_sum.iter().map(|x| x * x).sum::<f32>().sqrt();
            let key = if norm > 0.0 {
                screen_sum.iter().map(|x| x / norm).collect()
            } else {
                screen_sum.clone()
            };
            let mut experience = summary::experience(&record, key);
            experience.episode_id = format!("{}/{}", state.run_id, record.episode_id);
            let mut rule = summary::navigation_rule(&record);
            if let Some(crate::memory::semantic::RuleSource::Learned { episode }) =
                rule.as_mut().map(|r| &mut r.source)
            {
                *episode = experience.episode_id.clone();
            }
            (experience, rule)
        });
        let appended = call_again(
            &state.peers,
            "recorder",
            t.record,
            |p| p.recorder,
            |reply| RecorderMessage::Append {
                record: record.clone(),
                reply,
            },
        )
        .await?
        .map_err(|e| WorkerFailure::Peer {
            peer: "recorder",
            detail: e.to_string(),
        })?;
        phase("record", t0);
        if appended == Appended::Recorded {
            // Recorded once, trained on once: a retry's duplicate never reaches the learner.
            if let (Some(l), Some(contexts)) = (state.peers.get().learner, learn) {
                let _ = l.cast(LearnerMessage::Contexts(contexts));
            }
        }
        if let Some((experience, rule)) = lesson {
            // After the recorder's ack: memory never holds an episode the log lacks. A worker
            // lost between the two loses this experience only; a retried message adds nothing
            // twice (the Memory actor skips episodes it holds).
            let remembered = ask_memory(&state.peers, t.record, |reply| MemoryMessage::Remember {
                experiences: vec![experience.clone()],
                rules: rule.clone().into_iter().collect(),
                reply,
            })
            .await;
            if let Err(e) = remembered {
                tracing::warn!("{}: recorded, but not remembered: {e}", a.episode_id);
            }
        }
        let peers = state.peers.get();
        if let Some(d) = &peers.dispatcher {
            let _ = d.cast(DispatcherMessage::Completed {
                episode_id: a.episode_id.clone(),
                success,
            });
        }
        if let Some(s) = &peers.supervisor {
            let _ = s.cast(SupervisorMessage::EpisodeRecorded { slot: state.slot });
        }
        Ok(())
    }
}

impl Actor for EnvWorkerActor {
    type Msg = EnvWorkerMessage;
    type State = EnvWorkerState;
    type Arguments = EnvWorkerArgs;

    async fn pre_start(
        &self,
        _myself: ActorRef<Self::Msg>,
        args: EnvWorkerArgs,
    ) -> Result<EnvWorkerState, ActorProcessingErr> {
        // Opening a device blocks (an adb connection, waiting for a rebooting phone).
        let (factory, slot, incarnation) = (args.env.clone(), args.slot, args.incarnation);
        let env = tokio::task::spawn_blocking(move || factory.env(slot, incarnation)).await??;
        Ok(EnvWorkerState {
            slot: args.slot,
            env: Some(env),
            peers: args.peers,
            timeouts: args.timeouts,
            screenshots: args.screenshots,
            policy: args.policy,
            horizon: args.horizon,
            run_id: args.run_id,
        })
    }

    async fn post_stop(
        &self,
        _myself: ActorRef<Self::Msg>,
        state: &mut EnvWorkerState,
    ) -> Result<(), ActorProcessingErr> {
        if let Some(mut env) = state.env.take() {
            tokio::task::spawn_blocking(move || {
                let _ = env.close();
            });
        }
        Ok(())
    }

    async fn handle(
        &self,
        myself: ActorRef<Self::Msg>,
        message: EnvWorkerMessage,
        state: &mut EnvWorkerState,
    ) -> Result<(), ActorProcessingErr> {
        match message {
            EnvWorkerMessage::Pull => {
                let Some(d) = state.peers.get().dispatcher else {
                    myself.send_after(Duration::from_millis(100), || EnvWorkerMessage::Pull);
                    return Ok(());
                };
                let slot = state.slot;
                let work = d
                    .call(
                        |reply| DispatcherMessage::Next {
                            worker: slot,
                            reply,
                        },
                        Some(state.timeouts.control),
                    )
                    .await;
                match work {
                    Ok(CallResult::Success(Work::Episode(a))) => {
                        self.play(state, *a).await?;
                        myself.cast(EnvWorkerMessage::Pull)?;
                    }
                    Ok(CallResult::Success(Work::Finished)) => {}
                    Ok(CallResult::Success(Work::Wait)) => {
                        myself.send_after(Duration::from_millis(20), || EnvWorkerMessage::Pull);
                    }
                    _ => {
                        myself.send_after(Duration::from_millis(100), || EnvWorkerMessage::Pull);
                    }
                }
            }
        }
        Ok(())
    }
}
