//! The Inference actor's messages: a step's decision, weight updates, the model server.

use std::sync::Arc;

use ractor::RpcReplyPort;

use crate::inference::engine::policy::EnginePolicy;
use crate::inference::model::server::ModelServer;

pub use crate::inference::policy::{Decision, InferenceError};
pub use crate::protocol::step::StepRequest;

pub enum InferenceMessage {
    /// The next action for an episode's current observation.
    Generate {
        request: StepRequest,
        /// When the caller asked: the request's wait in the actor's queue is timed from it.
        asked: std::time::Instant,
        reply: RpcReplyPort<Result<Decision, InferenceError>>,
    },
    /// The episode is over: drop its session.
    End { episode: String },
    /// Serve `adapter` (a PEFT directory; `None` for the bare checkpoint) as `version` from the
    /// next batch on; answered with the version once it is in.
    UpdateWeights {
        version: u64,
        adapter: Option<std::path::PathBuf>,
        reply: RpcReplyPort<Result<u64, InferenceError>>,
    },
    /// A text-only completion of a chat (`system`, `user`), greedy, at most `max_new_tokens`:
    /// the model writing an episode's reflection g(τ), through the same continuous batch as
    /// the workers' steps. `Ok(None)` for scripted policies.
    Reflect {
        system: String,
        user: String,
        max_new_tokens: usize,
        reply: RpcReplyPort<Result<Option<String>, InferenceError>>,
    },
    /// The server behind the policy, for callers that sample through it directly (the
    /// learner's groups of G completions): the model thread, or the engine; `None` for
    /// scripted policies.
    Server {
        reply: RpcReplyPort<Option<SamplingServer>>,
    },
}

// ractor_cluster switches on ractor's `cluster` feature: local messages say so explicitly.
impl ractor::Message for InferenceMessage {}

/// Where the learner samples its GRPO groups and publishes its adapters: what the Inference
/// actor serves (`InferenceMessage::Server`), so it lives here (`protocol::learner` re-exports it).
#[derive(Clone)]
pub enum SamplingServer {
    /// The in-process model thread: the groups join the rollout's continuous batch, and a
    /// publication swaps the adapter in there.
    Model(ModelServer),
    /// An OpenAI-compatible engine (the rollout's): the groups are chat completions whose
    /// token ids and log-probabilities come back with them, and a publication loads the
    /// adapter into the engine. Driven on `runtime` from the learner's own thread.
    Engine {
        policy: EnginePolicy,
        runtime: tokio::runtime::Handle,
    },
}

impl SamplingServer {
    /// Whether `self` and `other` are the same server (a new one starts from the bare base and
    /// needs the learner's weights republished).
    pub fn same(&self, other: &SamplingServer) -> bool {
        match (self, other) {
            (SamplingServer::Model(a), SamplingServer::Model(b)) => a.same_server(b),
            (
                SamplingServer::Engine { policy: a, .. },
                SamplingServer::Engine { policy: b, .. },
            ) => Arc::ptr_eq(&a.client, &b.client),
            _ => false,
        }
    }
}
