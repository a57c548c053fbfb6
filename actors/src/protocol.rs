//! The protocol: every actor's messages, with their payload and error types, and the peer
//! registry actors find each other through.
//!
//! This is the floor the actors stand on. It imports the shared vocabulary and plain logic,
//! never an actor, so an actor names another only by the messages it sends it: no actor file
//! imports another actor's file (`tests/it/layout.rs` checks both).

use std::sync::{Arc, RwLock};
use std::time::Duration;

use ractor::rpc::CallResult;
use ractor::{ActorRef, ActorStatus, RpcReplyPort};
use tokio::time::Instant;

pub mod cluster;
pub mod dispatcher;
pub mod inference;
pub mod learner;
pub mod memory;
pub mod recorder;
pub mod step;
pub mod supervisor;
pub mod verifier;
pub mod worker;

pub use dispatcher::{DispatcherMessage, Progress, Work};
pub use inference::{Decision, InferenceError, InferenceMessage};
pub use learner::{
    server_from_inference, LearnerMessage, LearnerStatus, SamplingServer, ServerSource,
    TrainingContext,
};
pub use memory::{MemoryMessage, Remembered, Retrieval};
pub use recorder::{Appended, RecorderError, RecorderMessage};
pub use supervisor::{Child, NodeEnv, RolloutOutcome, SupervisorMessage};
pub use verifier::{Evidence, Judgement, VerifierError, VerifierMessage};
pub use worker::{EnvWorkerMessage, WorkerFailure};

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
    pub memory: Option<ActorRef<MemoryMessage>>,
    pub learner: Option<ActorRef<LearnerMessage>>,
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

/// How often a worker looks for a singleton peer the supervisor is bringing back.
pub const PEER_POLL: Duration = Duration::from_millis(25);

/// The current incarnation of a singleton peer, waiting up to `patience` while it is down
/// (killed, and not yet respawned after its backoff): a peer's restart should delay an episode,
/// not burn one of its attempts.
pub async fn live<M: ractor::Message>(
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
pub async fn call_again<M: ractor::Message, T: Send + 'static>(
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

/// A call's result as a worker sees it: a timeout or a dropped request is a peer failure.
pub fn peer_err<T>(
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

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test(start_paused = true)]
    async fn a_peer_that_never_comes_back_fails_after_its_patience_on_tokio_time() {
        let peers = Peers::default();
        let t0 = Instant::now();
        let r = live(&peers, "verifier", Duration::from_secs(5), |p| p.verifier).await;
        let waited = t0.elapsed();
        match r {
            Err(WorkerFailure::Peer { peer, detail }) => {
                assert_eq!(peer, "verifier");
                assert!(detail.contains("5000 ms"), "{detail}");
            }
            other => panic!("expected a peer failure, got {:?}", other.map(|_| ())),
        }
        assert!(waited >= Duration::from_secs(5), "gave up after {waited:?}");
        assert!(
            waited < Duration::from_secs(5) + 2 * PEER_POLL,
            "waited {waited:?}"
        );
    }
}
