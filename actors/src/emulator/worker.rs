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
use ractor::{Actor, ActorProcessingErr, ActorRef};
use thiserror::Error;

use crate::action::Action;
use crate::dispatcher::actor::{DispatcherMessage, Work};
use crate::dispatcher::ledger::Assignment;
use crate::emulator::env::{EmulatorError, Env, StepOutcome};
use crate::inference::actor::InferenceMessage;
use crate::observation::Observation;
use crate::recorder::RecorderMessage;
use crate::rollout::{EnvFactory, Peers, Timeouts};
use crate::supervisor::SupervisorMessage;
use crate::task::StateProbe;
use crate::telemetry;
use crate::trajectory::{EpisodeRecord, Outcome, RunDir, Step};
use crate::verifier::VerifierMessage;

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
}

pub struct EnvWorkerActor;

pub struct EnvWorkerState {
    slot: usize,
    env: Option<Box<dyn Env>>,
    peers: Peers,
    timeouts: Timeouts,
    screenshots: bool,
    policy: &'static str,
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

impl EnvWorkerActor {
    async fn play(&self, state: &mut EnvWorkerState, a: Assignment) -> Result<(), WorkerFailure> {
        let started = Instant::now();
        let peers = state.peers.get();
        let missing = |peer| WorkerFailure::Peer {
            peer,
            detail: "not running".into(),
        };
        let inference = peers
            .inference
            .clone()
            .ok_or_else(|| missing("inference"))?;
        let t = &state.timeouts;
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
        for index in 0..task.step_budget {
            let t0 = Instant::now();
            let decision = peer_err(
                "inference",
                inference
                    .call(
                        |reply| InferenceMessage::Generate {
                            episode: session.clone(),
                            task: task.clone(),
                            obs: obs.clone(),
                            reply,
                        },
                        Some(t.inference),
                    )
                    .await,
            )?
            .map_err(|e| WorkerFailure::Inference(e.to_string()))?;
            phase("inference", t0);
            metrics::histogram!(telemetry::STALENESS).record(0.0);
            let screenshot = if state.screenshots {
                if let Some(r) = &peers.recorder {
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
                format_ok: true,
                effective: outcome.effective,
                time_ms: obs.time_ms,
                elapsed_ms: outcome.elapsed_ms,
                policy_version: decision.version,
                screenshot,
            });
            after = probe;
            match next {
                Some(n) if !outcome.done => obs = n,
                _ => break,
            }
        }
        let _ = inference.cast(InferenceMessage::End { episode: session });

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
        let verifier = peers.verifier.clone().ok_or_else(|| missing("verifier"))?;
        let mut record = peer_err(
            "verifier",
            verifier
                .call(
                    |reply| VerifierMessage::Verify {
                        record: Box::new(draft),
                        before: Box::new(before),
                        after: Box::new(after),
                        reply,
                    },
                    Some(t.verify),
                )
                .await,
        )?
        .map_err(|e| WorkerFailure::Peer {
            peer: "verifier",
            detail: e.to_string(),
        })?;
        record.wall_ms = started.elapsed().as_millis() as u64;
        let t0 = Instant::now();
        let recorder = peers.recorder.clone().ok_or_else(|| missing("recorder"))?;
        let success = record.outcome == Outcome::Success;
        peer_err(
            "recorder",
            recorder
                .call(
                    |reply| RecorderMessage::Append { record, reply },
                    Some(t.record),
                )
                .await,
        )?
        .map_err(|e| WorkerFailure::Peer {
            peer: "recorder",
            detail: e.to_string(),
        })?;
        phase("record", t0);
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
