//! The Verifier's message: judge an episode and find the sub-goals it reached.

use std::sync::Arc;

use ractor::RpcReplyPort;
use thiserror::Error;

use crate::emulator::env::EmulatorError;
use crate::task::StateProbe;
use crate::trajectory::EpisodeRecord;

#[derive(Debug, Error)]
pub enum VerifierError {
    #[error("verifying {episode}: {source}")]
    Judge {
        episode: String,
        #[source]
        source: EmulatorError,
    },
    #[error("goal-shifting {episode}: {source}")]
    Hindsight {
        episode: String,
        #[source]
        source: EmulatorError,
    },
    #[error("verifying {episode}: the check panicked or was cancelled: {detail}")]
    Task { episode: String, detail: String },
}

/// The Verifier's only input.
pub enum VerifierMessage {
    /// Judge an episode: `record` holds its steps; its outcome fields and `subgoals` are
    /// filled in. `before` is the probe at the start, `after` the one after the last step,
    /// `states` the probe after every step where the sub-goals are judged on them (adb
    /// devices; empty for SimWorld, whose replay is checked against `before` and `after`).
    Verify {
        record: Box<EpisodeRecord>,
        before: Box<StateProbe>,
        after: Box<StateProbe>,
        states: Arc<Vec<StateProbe>>,
        reply: RpcReplyPort<Result<Box<EpisodeRecord>, VerifierError>>,
    },
}

// ractor_cluster switches on ractor's `cluster` feature: local messages say so explicitly.
impl ractor::Message for VerifierMessage {}
