//! The Learner: MASE (§4.2), the policy updates of SE-GA.
//!
//! - [`reward`]: the hierarchical reward (format, then type and parameters), paper and
//!   released-code variants.
//! - [`schedule`]: the cosine schedule of the adaptive upper clip bound ε_cur.
//! - [`grpo`]: group advantages and the token-level clipped objective with its KL term.
//! - [`optim`]: AdamW with a state that checkpoints can carry.
//! - [`actor`]: the Learner actor, GRPO beside rollouts: samples from the model server,
//!   publishes adapters to it, bounds staleness.
//!
//! The formulas are plain functions with hand-computed tests; training loops and the actor
//! build on them.

pub mod actor;
pub mod checkpoint;
pub mod dataset;
pub mod evolve;
pub mod groups;
pub mod grpo;
pub mod optim;
pub mod policy;
pub mod reward;
pub mod schedule;
pub mod session;
pub mod sft;
pub mod sync;

use std::path::{Path, PathBuf};

use crate::error::BoxError;
use crate::inference::model::ModelError;

/// Why a learner operation failed.
#[derive(Debug, thiserror::Error)]
pub enum LearnerError {
    /// `detail` says what is wrong, quoting `source` when there is one (a parser's, the
    /// environment's), which stays reachable through `Error::source`.
    #[error("{what}: {detail}")]
    Data {
        what: String,
        detail: String,
        #[source]
        source: Option<BoxError>,
    },
    #[error("{op}: {source}")]
    Model {
        op: &'static str,
        #[source]
        source: ModelError,
    },
    #[error("{op}: {source}")]
    Candle {
        op: &'static str,
        #[source]
        source: candle_core::Error,
    },
    /// As `Data`: the io, serde or safetensors error underneath is `source`.
    #[error("{op} {path}: {detail}")]
    Checkpoint {
        op: &'static str,
        path: PathBuf,
        detail: String,
        #[source]
        source: Option<BoxError>,
    },
}

impl LearnerError {
    /// A low-cardinality label for metrics.
    pub fn kind(&self) -> &'static str {
        match self {
            LearnerError::Data { .. } => "data",
            LearnerError::Model { .. } => "model",
            LearnerError::Candle { .. } => "candle",
            LearnerError::Checkpoint { .. } => "checkpoint",
        }
    }

    /// Bad data or settings, with nothing underneath.
    pub fn data(what: String, detail: String) -> LearnerError {
        LearnerError::Data {
            what,
            detail,
            source: None,
        }
    }

    /// Bad data that `e` found, which the message quotes and `source()` returns.
    pub fn data_from(
        what: String,
        e: impl std::error::Error + Send + Sync + 'static,
    ) -> LearnerError {
        LearnerError::Data {
            what,
            detail: e.to_string(),
            source: Some(Box::new(e)),
        }
    }

    /// A checkpoint or run-directory failure with nothing underneath (a mismatch, a missing file).
    pub fn checkpoint(op: &'static str, path: PathBuf, detail: String) -> LearnerError {
        LearnerError::Checkpoint {
            op,
            path,
            detail,
            source: None,
        }
    }

    /// For `map_err`: an io failure of `op` on `path`, as [`LearnerError::checkpoint_from`].
    pub fn io(op: &'static str, path: &Path) -> impl FnOnce(std::io::Error) -> LearnerError {
        let path = path.to_path_buf();
        move |e| LearnerError::checkpoint_from(op, path, e)
    }

    /// A checkpoint or run-directory failure caused by `e` (io, serde, safetensors).
    pub fn checkpoint_from(
        op: &'static str,
        path: PathBuf,
        e: impl std::error::Error + Send + Sync + 'static,
    ) -> LearnerError {
        LearnerError::Checkpoint {
            op,
            path,
            detail: e.to_string(),
            source: Some(Box::new(e)),
        }
    }

    pub(crate) fn candle(op: &'static str) -> impl FnOnce(candle_core::Error) -> LearnerError {
        move |source| LearnerError::Candle { op, source }
    }

    pub(crate) fn model(op: &'static str) -> impl FnOnce(ModelError) -> LearnerError {
        move |source| LearnerError::Model { op, source }
    }
}
