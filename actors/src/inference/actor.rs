//! The Inference actor: owns the policy on a thread of its own and batches requests from all
//! workers (dynamic batching: up to `max_batch` requests or `max_wait`). Scripted policies keep
//! per-episode state, so the thread holds one policy session per episode. Every answer carries
//! the policy version that produced it.

use std::collections::HashMap;
use std::panic::AssertUnwindSafe;
use std::sync::Arc;
use std::time::Instant;

use crossbeam_channel::Sender;
use ractor::{Actor, ActorProcessingErr, ActorRef, RpcReplyPort};
use thiserror::Error;

use crate::action::Action;
use crate::inference::batcher::next_batch;
use crate::inference::policy::Policy;
use crate::memory::StepContext;
use crate::observation::Observation;
use crate::rollout::{BatchConfig, PolicyFactory};
use crate::task::TaskInstance;
use crate::telemetry;

#[derive(Debug, Error)]
pub enum InferenceError {
    #[error("policy {policy} failed on {episode}: {detail}")]
    Policy {
        policy: &'static str,
        episode: String,
        detail: String,
    },
    #[error("the inference thread is gone")]
    Closed,
}

/// A policy's answer.
#[derive(Clone, Debug, PartialEq)]
pub struct Decision {
    pub action: Action,
    /// Raw model output, when the policy produces text.
    pub output: Option<String>,
    pub version: u64,
}

pub enum InferenceMessage {
    /// The next action for an episode's current observation.
    Generate {
        episode: String,
        task: Arc<TaskInstance>,
        obs: Observation,
        /// TTME's contexts for this step (scripted policies do not read them).
        context: Option<Arc<StepContext>>,
        reply: RpcReplyPort<Result<Decision, InferenceError>>,
    },
    /// The episode is over: drop its session.
    End { episode: String },
}

enum Request {
    Generate {
        episode: String,
        task: Arc<TaskInstance>,
        obs: Observation,
        reply: RpcReplyPort<Result<Decision, InferenceError>>,
        queued: Instant,
    },
    End {
        episode: String,
    },
}

pub struct InferenceArgs {
    pub policy: Arc<dyn PolicyFactory>,
    pub batch: BatchConfig,
    pub version: u64,
}

pub struct InferenceActor;

pub struct InferenceState {
    tx: Sender<Request>,
    thread: Option<std::thread::JoinHandle<()>>,
}

fn serve(
    rx: crossbeam_channel::Receiver<Request>,
    factory: Arc<dyn PolicyFactory>,
    batch: BatchConfig,
    version: u64,
) {
    let mut sessions: HashMap<String, Box<dyn Policy>> = HashMap::new();
    let mut streams: u64 = 0;
    metrics::gauge!(telemetry::POLICY_VERSION).set(version as f64);
    while let Some(reqs) = next_batch(&rx, batch.max_batch, batch.max_wait) {
        let size = reqs
            .iter()
            .filter(|r| matches!(r, Request::Generate { .. }))
            .count();
        if size > 0 {
            metrics::histogram!(telemetry::BATCH_SIZE).record(size as f64);
        }
        let started = Instant::now();
        for req in reqs {
            match req {
                Request::End { episode } => {
                    sessions.remove(&episode);
                }
                Request::Generate {
                    episode,
                    task,
                    obs,
                    reply,
                    queued,
                } => {
                    metrics::histogram!(telemetry::BATCH_WAIT)
                        .record(started.duration_since(queued).as_secs_f64());
                    let policy = match sessions.get_mut(&episode) {
                        Some(p) => p,
                        None => {
                            streams += 1;
                            let mut p = factory.create(streams);
                            if let Err(e) = p.begin(&task) {
                                let _ = reply.send(Err(InferenceError::Policy {
                                    policy: factory.name(),
                                    episode,
                                    detail: e.to_string(),
                                }));
                                continue;
                            }
                            sessions.entry(episode.clone()).or_insert(p)
                        }
                    };
                    let result = std::panic::catch_unwind(AssertUnwindSafe(|| policy.act(&obs)));
                    let answer = match result {
                        Ok(Ok(action)) => Ok(Decision {
                            action,
                            output: None,
                            version,
                        }),
                        Ok(Err(e)) => Err(InferenceError::Policy {
                            policy: factory.name(),
                            episode: episode.clone(),
                            detail: e.to_string(),
                        }),
                        Err(_) => Err(InferenceError::Policy {
                            policy: factory.name(),
                            episode: episode.clone(),
                            detail: "the policy panicked".into(),
                        }),
                    };
                    if answer.is_err() {
                        sessions.remove(&episode);
                    }
                    let _ = reply.send(answer);
                }
            }
        }
    }
}

impl Actor for InferenceActor {
    type Msg = InferenceMessage;
    type State = InferenceState;
    type Arguments = InferenceArgs;

    async fn pre_start(
        &self,
        _myself: ActorRef<Self::Msg>,
        args: InferenceArgs,
    ) -> Result<InferenceState, ActorProcessingErr> {
        let (tx, rx) = crossbeam_channel::unbounded();
        let thread = std::thread::Builder::new()
            .name("inference".into())
            .spawn(move || serve(rx, args.policy, args.batch, args.version))?;
        Ok(InferenceState {
            tx,
            thread: Some(thread),
        })
    }

    async fn post_stop(
        &self,
        _myself: ActorRef<Self::Msg>,
        state: &mut InferenceState,
    ) -> Result<(), ActorProcessingErr> {
        // Closing the channel ends the thread once it has answered what it holds.
        let (dead, _) = crossbeam_channel::bounded(0);
        state.tx = dead;
        if let Some(t) = state.thread.take() {
            let _ = tokio::task::spawn_blocking(move || t.join()).await;
        }
        Ok(())
    }

    async fn handle(
        &self,
        _myself: ActorRef<Self::Msg>,
        message: InferenceMessage,
        state: &mut InferenceState,
    ) -> Result<(), ActorProcessingErr> {
        let req = match message {
            InferenceMessage::Generate {
                episode,
                task,
                obs,
                context: _,
                reply,
            } => Request::Generate {
                episode,
                task,
                obs,
                reply,
                queued: Instant::now(),
            },
            InferenceMessage::End { episode } => Request::End { episode },
        };
        if state.tx.send(req).is_err() {
            return Err("the inference thread is gone".into());
        }
        Ok(())
    }
}
