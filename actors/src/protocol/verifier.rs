//! The Verifier's message: judge an episode and find the sub-goals it reached.

use std::sync::Arc;

use ractor::RpcReplyPort;
use thiserror::Error;

use crate::action::Action;
use crate::emulator::env::EmulatorError;
use crate::emulator::episode::Conclusion;
use crate::task::{StateProbe, TaskInstance};
use crate::trajectory::{EpisodeRecord, SubgoalReached};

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

/// What an episode is judged on. It is shared: a message asked again of a restarted Verifier
/// sends the same evidence, and the worker keeps the episode's record (its steps, screen texts
/// and outputs) to itself.
pub struct Evidence {
    pub episode_id: String,
    pub task: Arc<TaskInstance>,
    pub actions: Vec<Action>,
    /// The probe at the start, and the one after the last step.
    pub before: StateProbe,
    pub after: StateProbe,
    /// The probe after every step where the sub-goals are judged on them (adb devices; empty
    /// for SimWorld, whose replay is checked against `before` and `after`).
    pub states: Vec<StateProbe>,
}

/// The Verifier's answer: how the episode ended, and the sub-goals it reached.
#[derive(Clone, Debug, PartialEq)]
pub struct Judgement {
    pub conclusion: Conclusion,
    pub subgoals: Vec<SubgoalReached>,
}

impl Judgement {
    /// Fills in the record's outcome fields and its sub-goals.
    pub fn apply_to(self, record: &mut EpisodeRecord) {
        self.conclusion.apply_to(record);
        record.subgoals = self.subgoals;
    }
}

/// The Verifier's only input.
pub enum VerifierMessage {
    /// Judge an episode on its evidence.
    Verify {
        evidence: Arc<Evidence>,
        reply: RpcReplyPort<Result<Judgement, VerifierError>>,
    },
}

// ractor_cluster switches on ractor's `cluster` feature: local messages say so explicitly.
impl ractor::Message for VerifierMessage {}
