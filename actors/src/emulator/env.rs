//! The `Env` trait: what every backend (SimWorld, adb devices) offers the episode loop.
//!
//! It is synchronous and `Send`: a backend blocks on its device (rendering, adb round trips),
//! and the actor layer decides where that runs (a worker's blocking thread), never on the
//! async executor.

use thiserror::Error;

use crate::action::Action;
use crate::error::BoxError;
use crate::observation::Observation;
use crate::task::{StateProbe, TaskInstance, Verdict};

/// Why an environment call failed.
#[derive(Debug, Error)]
pub enum EmulatorError {
    #[error("unknown task template {0:?}")]
    UnknownTask(String),
    #[error("the environment has no task: call reset first")]
    NotReset,
    #[error("the episode is over: no more steps")]
    EpisodeOver,
    #[error("the device is unavailable: {0}")]
    Unavailable(String),
    #[error("{op} timed out after {ms} ms")]
    Timeout { op: &'static str, ms: u64 },
    /// `detail` says what failed, quoting `source` (the device library's or the parser's
    /// error) when there is one, which stays reachable through `Error::source`.
    #[error("{op} failed: {detail}")]
    Device {
        op: &'static str,
        detail: String,
        #[source]
        source: Option<BoxError>,
    },
}

impl EmulatorError {
    /// A device failure with nothing underneath it (a refused check, an exit status).
    pub fn device(op: &'static str, detail: impl Into<String>) -> EmulatorError {
        EmulatorError::Device {
            op,
            detail: detail.into(),
            source: None,
        }
    }

    /// A device failure caused by `e`, which the message quotes and `source()` returns.
    pub fn device_from(
        op: &'static str,
        context: impl std::fmt::Display,
        e: impl std::error::Error + Send + Sync + 'static,
    ) -> EmulatorError {
        EmulatorError::Device {
            op,
            detail: format!("{context}: {e}"),
            source: Some(Box::new(e)),
        }
    }

    /// A low-cardinality label for metrics.
    pub fn kind(&self) -> &'static str {
        match self {
            EmulatorError::UnknownTask(_) => "unknown_task",
            EmulatorError::NotReset => "not_reset",
            EmulatorError::EpisodeOver => "episode_over",
            EmulatorError::Unavailable(_) => "unavailable",
            EmulatorError::Timeout { .. } => "timeout",
            EmulatorError::Device { .. } => "device",
        }
    }
}

/// What happened when an action was applied.
#[derive(Clone, Debug, PartialEq)]
pub struct StepOutcome {
    /// Whether the action changed anything (a tap on nothing, or on a screen still loading, did
    /// not).
    pub effective: bool,
    /// The episode is over: the agent declared completion or infeasibility, or the step budget
    /// ran out.
    pub done: bool,
    /// Device time the action took, in milliseconds.
    pub elapsed_ms: u64,
}

/// An environment an agent can act in.
pub trait Env: Send {
    /// Puts the device in the task's initial state and returns the first observation.
    fn reset(&mut self, task: &TaskInstance) -> Result<Observation, EmulatorError>;

    /// The current screen.
    fn observe(&mut self) -> Result<Observation, EmulatorError>;

    /// Applies one action.
    fn step(&mut self, action: &Action) -> Result<StepOutcome, EmulatorError>;

    /// A cheap snapshot of the state the task's checks look at.
    fn probe(&mut self) -> Result<StateProbe, EmulatorError>;

    /// Releases the device.
    fn close(&mut self) -> Result<(), EmulatorError>;
}

/// A backend that can also judge its own tasks (SimWorld can; a device needs the task's
/// checks run on its probes by the verifier).
pub trait TaskJudge {
    /// The success check of `task` on `before` and `after`, given the agent's final answer.
    fn judge(
        &self,
        task: &TaskInstance,
        before: &StateProbe,
        after: &StateProbe,
        answer: Option<&str>,
    ) -> Result<Verdict, EmulatorError>;
}

impl<E: Env + ?Sized> Env for Box<E> {
    fn reset(&mut self, task: &TaskInstance) -> Result<Observation, EmulatorError> {
        (**self).reset(task)
    }

    fn observe(&mut self) -> Result<Observation, EmulatorError> {
        (**self).observe()
    }

    fn step(&mut self, action: &Action) -> Result<StepOutcome, EmulatorError> {
        (**self).step(action)
    }

    fn probe(&mut self) -> Result<StateProbe, EmulatorError> {
        (**self).probe()
    }

    fn close(&mut self) -> Result<(), EmulatorError> {
        (**self).close()
    }
}
