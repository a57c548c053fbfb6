//! The Inference actor: owns the policy on a thread of its own and batches requests from all
//! workers. Every answer carries the policy version that produced it.
//!
//! Two backends:
//! - scripted policies (oracle, random) keep per-episode state, so the thread holds one policy
//!   session per episode and answers whatever is queued (up to `max_batch` requests) without
//!   waiting for more: a scripted policy acts request by request, so a batching wait would only
//!   hold every worker back (`max_wait` is the model's);
//! - a remote policy (`--policy remote`) sends each step to a cluster node's inference host
//!   ([`RemoteInference`]), each request a task on the executor;
//! - a model policy ([`ModelPolicy`]) runs on its model thread ([`ModelServer`]), which admits
//!   every worker's step into the running batch between decode steps (continuous batching).
//!   Prompts are built and answers parsed off the executor, on the blocking pool, so the actor
//!   only routes. `UpdateWeights` swaps an adapter in between batches without dropping queued
//!   requests, and is remembered so that a restarted actor serves the same weights.

use std::sync::Arc;
use std::time::Instant;

use ractor::{Actor, ActorProcessingErr, ActorRef, RpcReplyPort};

use crate::config::BatchConfig;
use crate::inference::batcher::next_batch;
use crate::inference::engine::policy::EnginePolicy;
use crate::inference::factory::PolicyFactory;
use crate::inference::model::generate::GenerationRequest;
use crate::inference::model::server::{Completion, ModelServer};
use crate::inference::model::ModelError;
use crate::inference::model_policy::{self, Published, Served, StepInput};
use crate::inference::remote::RemoteInference;
use crate::inference::sessions::ScriptedSessions;
use crate::observation::Observation;
use crate::task::TaskInstance;
use crate::telemetry;
use crate::thread_shell::ThreadShell;

pub use crate::protocol::inference::{Decision, InferenceError, InferenceMessage};
use crate::protocol::learner::SamplingServer;

enum Request {
    Generate {
        episode: String,
        task: Arc<TaskInstance>,
        obs: Observation,
        step: u32,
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
    backend: Backend,
}

enum Backend {
    Scripted {
        shell: ThreadShell<Request>,
    },
    /// An OpenAI-compatible engine: each request is a task on the executor, awaiting HTTP.
    Engine {
        policy: Arc<dyn PolicyFactory>,
    },
    /// Cluster nodes serving inference: each request is a task on the executor, awaiting the
    /// node.
    Remote {
        policy: Arc<dyn PolicyFactory>,
    },
    Model {
        policy: Arc<dyn PolicyFactory>,
        served: Option<Served>,
    },
}

fn serve(
    rx: crossbeam_channel::Receiver<Request>,
    factory: Arc<dyn PolicyFactory>,
    batch: BatchConfig,
    version: u64,
) {
    let mut sessions = ScriptedSessions::new(factory, version);
    metrics::gauge!(telemetry::POLICY_VERSION).set(version as f64);
    // No wait: with fewer workers than `max_batch`, every batch would wait out `max_wait`,
    // and the workers, all held at once, would leave the cores idle.
    while let Some(reqs) = next_batch(&rx, batch.max_batch, std::time::Duration::ZERO) {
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
                Request::End { episode } => sessions.end(&episode),
                Request::Generate {
                    episode,
                    task,
                    obs,
                    step,
                    reply,
                    queued,
                } => {
                    metrics::histogram!(telemetry::BATCH_WAIT)
                        .record(started.duration_since(queued).as_secs_f64());
                    let _ = reply.send(sessions.act(&episode, &task, &obs, step));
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
        if args.policy.remote().is_some() {
            return Ok(InferenceState {
                backend: Backend::Remote {
                    policy: args.policy,
                },
            });
        }
        if args.policy.engine().is_some() {
            return Ok(InferenceState {
                backend: Backend::Engine {
                    policy: args.policy,
                },
            });
        }
        if args.policy.model().is_some() {
            let policy = args.policy.clone();
            let served = tokio::task::spawn_blocking(move || {
                let m = policy.model().expect("checked above");
                model_policy::serve(&m.spec, &m.published())
            })
            .await??;
            if let Some(m) = args.policy.model() {
                m.set_server(Some(served.server.clone()));
            }
            return Ok(InferenceState {
                backend: Backend::Model {
                    policy: args.policy,
                    served: Some(served),
                },
            });
        }
        let shell = ThreadShell::spawn("inference", move |rx| {
            serve(rx, args.policy, args.batch, args.version)
        })?;
        Ok(InferenceState {
            backend: Backend::Scripted { shell },
        })
    }

    async fn post_stop(
        &self,
        _myself: ActorRef<Self::Msg>,
        state: &mut InferenceState,
    ) -> Result<(), ActorProcessingErr> {
        match &mut state.backend {
            // The thread ends once it has answered what it holds.
            Backend::Scripted { shell } => shell.stop().await,
            Backend::Engine { .. } | Backend::Remote { .. } => {}
            Backend::Model { served, policy } => {
                // The model thread ends when the last handle goes: answers in flight still
                // arrive (their tasks hold a handle), then it exits. Not joined: a stopping
                // actor must not wait out a long generation.
                if let (Some(m), Some(s)) = (policy.model(), served.take()) {
                    if m.server().is_some_and(|c| c.same_server(&s.server)) {
                        m.set_server(None);
                    }
                }
            }
        }
        Ok(())
    }

    async fn handle(
        &self,
        _myself: ActorRef<Self::Msg>,
        message: InferenceMessage,
        state: &mut InferenceState,
    ) -> Result<(), ActorProcessingErr> {
        match &mut state.backend {
            Backend::Scripted { shell } => {
                let req = match message {
                    InferenceMessage::Generate { request, reply } => Request::Generate {
                        episode: request.episode,
                        task: request.task,
                        obs: request.obs,
                        step: request.step,
                        reply,
                        queued: Instant::now(),
                    },
                    InferenceMessage::End { episode } => Request::End { episode },
                    InferenceMessage::UpdateWeights { reply, .. } => {
                        let _ = reply.send(Err(InferenceError::NoWeights("scripted")));
                        return Ok(());
                    }
                    InferenceMessage::Server { reply } => {
                        let _ = reply.send(None);
                        return Ok(());
                    }
                    InferenceMessage::Reflect { reply, .. } => {
                        let _ = reply.send(Ok(None));
                        return Ok(());
                    }
                };
                if shell.send(req).is_err() {
                    return Err("the inference thread is gone".into());
                }
            }
            Backend::Engine { policy } => {
                if let Some(engine) = policy.engine() {
                    handle_engine(engine.clone(), message);
                }
            }
            Backend::Remote { policy } => handle_remote(policy.clone(), message),
            Backend::Model { policy, served } => {
                let Some(served) = served.as_ref() else {
                    return Err("the model thread is gone".into());
                };
                handle_model(policy, served, message);
            }
        }
        Ok(())
    }
}

/// Runs a request on the model thread and waits for it (on the blocking pool), counting the
/// tokens it generated.
fn complete(
    server: &ModelServer,
    request: Result<GenerationRequest, ModelError>,
) -> Result<Completion, InferenceError> {
    let request = request.map_err(|e| InferenceError::Model(e.to_string()))?;
    let completion = server
        .generate(request)
        .recv()
        .map_err(|_| InferenceError::Closed)?
        .map_err(|e| InferenceError::Model(e.to_string()))?;
    metrics::counter!(telemetry::GENERATED_TOKENS)
        .increment(completion.generation.tokens.len() as u64);
    Ok(completion)
}

/// Replies to a step, timing it from `started`.
fn answered(
    started: Instant,
    reply: RpcReplyPort<Result<Decision, InferenceError>>,
    answer: Result<Decision, InferenceError>,
) {
    metrics::histogram!(telemetry::GENERATION_LATENCY).record(started.elapsed().as_secs_f64());
    let _ = reply.send(answer);
}

/// Sends a message's work to the engine, each request a task of its own.
fn handle_engine(engine: EnginePolicy, message: InferenceMessage) {
    match message {
        InferenceMessage::Generate { request, reply } => {
            tokio::spawn(async move {
                let started = Instant::now();
                let answer = engine.act(request).await.map_err(InferenceError::Engine);
                answered(started, reply, answer);
            });
        }
        InferenceMessage::End { .. } => {}
        InferenceMessage::UpdateWeights {
            version,
            adapter,
            reply,
        } => {
            tokio::spawn(async move {
                let started = Instant::now();
                let answer = engine.publish(version, adapter).await;
                if answer.is_ok() {
                    metrics::histogram!(telemetry::WEIGHT_SWAP)
                        .record(started.elapsed().as_secs_f64());
                    metrics::gauge!(telemetry::POLICY_VERSION).set(version as f64);
                }
                let _ = reply.send(answer.map_err(InferenceError::Engine));
            });
        }
        // The learner samples its groups through the same engine, from its own thread.
        InferenceMessage::Server { reply } => {
            let _ = reply.send(Some(SamplingServer::Engine {
                policy: engine,
                runtime: tokio::runtime::Handle::current(),
            }));
        }
        InferenceMessage::Reflect {
            system,
            user,
            max_new_tokens,
            reply,
        } => {
            tokio::spawn(async move {
                let answer = engine
                    .reflect(&system, &user, max_new_tokens)
                    .await
                    .map(Some)
                    .map_err(InferenceError::Engine);
                let _ = reply.send(answer);
            });
        }
    }
}

/// The remote backend of `policy`, which the actor checked at its start.
fn remote_of(policy: &Arc<dyn PolicyFactory>) -> &RemoteInference {
    policy
        .remote()
        .expect("a Remote backend is built from a remote policy")
}

/// Sends a step to a node serving inference, each request a task of its own. The node's
/// policy holds the weights: they are not updated, sampled or reflected with from here.
fn handle_remote(policy: Arc<dyn PolicyFactory>, message: InferenceMessage) {
    match message {
        InferenceMessage::Generate { request, reply } => {
            tokio::spawn(async move {
                let started = Instant::now();
                let answer = remote_of(&policy).act(request).await;
                answered(started, reply, answer);
            });
        }
        InferenceMessage::End { episode } => remote_of(&policy).end(&episode),
        InferenceMessage::UpdateWeights { reply, .. } => {
            let _ = reply.send(Err(InferenceError::NoWeights("remote")));
        }
        InferenceMessage::Server { reply } => {
            let _ = reply.send(None);
        }
        InferenceMessage::Reflect { reply, .. } => {
            let _ = reply.send(Ok(None));
        }
    }
}

/// Routes a message to the model thread; the waiting happens on the blocking pool.
fn handle_model(policy: &Arc<dyn PolicyFactory>, served: &Served, message: InferenceMessage) {
    match message {
        InferenceMessage::Generate { request, reply } => {
            let (server, prompter) = (served.server.clone(), served.prompter.clone());
            let seed = policy.model().map_or(0, |m| m.spec.seed);
            tokio::task::spawn_blocking(move || {
                let started = Instant::now();
                let mut r = request;
                let input = StepInput {
                    instruction: &r.task.instruction,
                    obs: &r.obs,
                    context: r.context.as_deref(),
                    history: r.history.take(),
                    seed: model_policy::step_seed(seed, &r.episode, r.step),
                };
                let answer = complete(&server, prompter.request(&input))
                    .map(|completion| prompter.decide(&completion, &r.obs));
                answered(started, reply, answer);
            });
        }
        // The model keeps no per-episode state: the worker carries the history summary.
        InferenceMessage::End { .. } => {}
        InferenceMessage::UpdateWeights {
            version,
            adapter,
            reply,
        } => {
            let server = served.server.clone();
            let policy = policy.clone();
            tokio::task::spawn_blocking(move || {
                let started = Instant::now();
                let answer = server
                    .update_weights(version, adapter.clone())
                    .recv()
                    .map_err(|_| InferenceError::Closed)
                    .and_then(|r| r.map_err(|e| InferenceError::Model(e.to_string())));
                if answer.is_ok() {
                    metrics::histogram!(telemetry::WEIGHT_SWAP)
                        .record(started.elapsed().as_secs_f64());
                    if let Some(m) = policy.model() {
                        m.publish(Published { version, adapter });
                    }
                }
                let _ = reply.send(answer);
            });
        }
        InferenceMessage::Server { reply } => {
            let _ = reply.send(Some(SamplingServer::Model(served.server.clone())));
        }
        InferenceMessage::Reflect {
            system,
            user,
            max_new_tokens,
            reply,
        } => {
            let (server, prompter) = (served.server.clone(), served.prompter.clone());
            tokio::task::spawn_blocking(move || {
                let request = prompter.chat_request(&system, &user, max_new_tokens);
                let answer = complete(&server, request)
                    .map(|completion| Some(prompter.text(&completion.generation)));
                let _ = reply.send(answer);
            });
        }
    }
}
