//! The Learner's messages: verified contexts to train on, and its status.

use std::sync::Arc;
use std::time::Duration;

use ractor::rpc::CallResult;
use ractor::RpcReplyPort;
use serde::Serialize;

pub use super::inference::SamplingServer;
use super::{InferenceMessage, Peers};

use crate::learner::dataset::Example;
use crate::learner::evolve::GrpoStep;

/// One context to train on: a verified step and the policy version that reached it.
#[derive(Clone, Debug)]
pub struct TrainingContext {
    pub example: Example,
    pub policy_version: u64,
}

/// What the learner has done, as [`LearnerMessage::Status`] reports it.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct LearnerStatus {
    /// GRPO steps taken (checkpointed ones survive a restart).
    pub step: u64,
    /// The version last published (the learner's version).
    pub version: u64,
    /// The checkpoint step this incarnation resumed from.
    pub resumed_from: Option<u64>,
    /// Contexts waiting for a step.
    pub pending: usize,
    /// Contexts and answer groups admitted / dropped for staleness.
    pub admitted: u64,
    pub dropped_stale: u64,
    /// Contexts dropped because too many were waiting.
    pub dropped_overflow: u64,
    /// Largest staleness admitted.
    pub max_staleness_seen: u64,
    /// Versions published by this incarnation, and the last publication's time.
    pub published: u64,
    pub last_sync_s: f64,
    pub last: Option<GrpoStep>,
}

/// The learner's only input.
pub enum LearnerMessage {
    /// Verified steps to train on.
    Contexts(Vec<TrainingContext>),
    Status {
        reply: RpcReplyPort<LearnerStatus>,
    },
    /// The learner thread failed: the actor stops with the error for its supervisor.
    Failed(String),
}

/// Gives the learner a server to sample from and publish to; `None` while there is none
/// (Inference restarting). Asked again whenever the server held stops answering.
pub type ServerSource = Arc<dyn Fn() -> Option<SamplingServer> + Send + Sync>;

/// A [`ServerSource`] that asks the current Inference actor ([`InferenceMessage::Server`]).
/// It blocks on `runtime`, so it is called from a thread of its own (the learner's), never
/// from the runtime's workers.
pub fn server_from_inference(
    peers: Peers,
    runtime: tokio::runtime::Handle,
    timeout: Duration,
) -> ServerSource {
    Arc::new(move || {
        let inference = peers.get().inference?;
        let answer = runtime
            .block_on(inference.call(|reply| InferenceMessage::Server { reply }, Some(timeout)));
        match answer {
            Ok(CallResult::Success(server)) => server,
            _ => None,
        }
    })
}

// ractor_cluster switches on ractor's `cluster` feature: local messages say so explicitly.
impl ractor::Message for LearnerMessage {}
