//! The Inference actor: hosts the policy and answers every worker's steps. Every answer
//! carries the policy version that produced it.
//!
//! The backends:
//! - scripted policies (oracle, random) keep per-episode state ([`ScriptedSessions`]) and act
//!   request by request in microseconds, so the actor answers each step as it handles it: a
//!   batch of one, with nothing to batch. A thread of their own cost every step two more
//!   cross-thread wake-ups, and on a busy machine the step waited for that thread to be
//!   scheduled (28% of a worker's time in `bench rollout`);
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

use crate::inference::engine::policy::EnginePolicy;
use crate::inference::factory::PolicyFactory;
use crate::inference::model::generate::GenerationRequest;
use crate::inference::model::server::{Completion, ModelServer};
use crate::inference::model::ModelError;
use crate::inference::model_policy::{self, Published, Served, StepInput};
use crate::inference::remote::RemoteInference;
use crate::inference::sessions::ScriptedSessions;
use crate::telemetry;

pub use crate::protocol::inference::{Decision, InferenceError, InferenceMessage};
use crate::protocol::learner::SamplingServer;

pub struct InferenceArgs {
    pub policy: Arc<dyn PolicyFactory>,
    pub version: u64,
}

pub struct InferenceActor;

pub struct InferenceState {
    backend: Backend,
}

enum Backend {
    Scripted {
        sessions: ScriptedSessions,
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
        metrics::gauge!(telemetry::POLICY_VERSION).set(args.version as f64);
        Ok(InferenceState {
            backend: Backend::Scripted {
                sessions: ScriptedSessions::new(args.policy, args.version),
            },
        })
    }

    async fn post_stop(
        &self,
        _myself: ActorRef<Self::Msg>,
        state: &mut InferenceState,
    ) -> Result<(), ActorProcessingErr> {
        match &mut state.backend {
            Backend::Scripted { .. } | Backend::Engine { .. } | Backend::Remote { .. } => {}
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
            Backend::Scripted { sessions } => handle_scripted(sessions, message),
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

/// Answers a message for a scripted policy, there and then.
fn handle_scripted(sessions: &mut ScriptedSessions, message: InferenceMessage) {
    match without_weights("scripted", message) {
        Some(InferenceMessage::Generate {
            request,
            asked,
            reply,
        }) => {
            metrics::histogram!(telemetry::BATCH_WAIT).record(asked.elapsed().as_secs_f64());
            metrics::histogram!(telemetry::BATCH_SIZE).record(1.0);
            let r = &request;
            let _ = reply.send(sessions.act(&r.episode, &r.task, &r.obs, r.step));
        }
        Some(InferenceMessage::End { episode }) => sessions.end(&episode),
        _ => {}
    }
}

/// Answers what a backend without weights here (`what`: scripted, remote) is asked for besides
/// steps: no weight update, no sampling server for the learner, no reflection (the episode's
/// g(τ) is then the rule-based one). Gives back a `Generate` or `End` for the backend.
fn without_weights(what: &'static str, message: InferenceMessage) -> Option<InferenceMessage> {
    match message {
        InferenceMessage::UpdateWeights { reply, .. } => {
            let _ = reply.send(Err(InferenceError::NoWeights(what)));
            None
        }
        InferenceMessage::Server { reply } => {
            let _ = reply.send(None);
            None
        }
        InferenceMessage::Reflect { reply, .. } => {
            let _ = reply.send(Ok(None));
            None
        }
        m => Some(m),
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
        InferenceMessage::Generate { request, reply, .. } => {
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
    match without_weights("remote", message) {
        Some(InferenceMessage::Generate { request, reply, .. }) => {
            tokio::spawn(async move {
                let started = Instant::now();
                let answer = remote_of(&policy).act(request).await;
                answered(started, reply, answer);
            });
        }
        Some(InferenceMessage::End { episode }) => remote_of(&policy).end(&episode),
        _ => {}
    }
}

/// Routes a message to the model thread; the waiting happens on the blocking pool.
fn handle_model(policy: &Arc<dyn PolicyFactory>, served: &Served, message: InferenceMessage) {
    match message {
        InferenceMessage::Generate { request, reply, .. } => {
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::inference::factory::ScriptedPolicy;

    /// A scripted policy has no weights: an update is refused with a reason, the learner gets
    /// no sampling server, and a reflection is left to the rule-based one.
    #[tokio::test]
    async fn a_scripted_backend_refuses_what_needs_weights() {
        let args = InferenceArgs {
            policy: Arc::new(ScriptedPolicy::Oracle),
            version: 0,
        };
        let (actor, handle) = Actor::spawn(None, InferenceActor, args).await.unwrap();
        let update = actor
            .call(
                |reply| InferenceMessage::UpdateWeights {
                    version: 1,
                    adapter: None,
                    reply,
                },
                None,
            )
            .await
            .unwrap()
            .unwrap();
        assert!(matches!(update, Err(InferenceError::NoWeights("scripted"))));
        let server = actor
            .call(|reply| InferenceMessage::Server { reply }, None)
            .await
            .unwrap()
            .unwrap();
        assert!(server.is_none(), "no sampling server");
        let reflection = actor
            .call(
                |reply| InferenceMessage::Reflect {
                    system: "Advise.".into(),
                    user: "Task: Turn Wi-Fi off.".into(),
                    max_new_tokens: 8,
                    reply,
                },
                None,
            )
            .await
            .unwrap()
            .unwrap();
        assert!(matches!(reflection, Ok(None)), "no model to write g(τ)");
        actor.stop(None);
        handle.await.unwrap();
    }
}
