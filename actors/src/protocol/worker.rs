//! An EnvWorker's messages, and why a worker fails (its restart's cause).

use thiserror::Error;

use super::InferenceError;
use crate::emulator::env::EmulatorError;

/// Why a worker failed (its supervisor restarts it and labels the restart with [`cause`]).
///
/// [`cause`]: WorkerFailure::cause
#[derive(Debug, Error)]
pub enum WorkerFailure {
    #[error("env {op} hung past {ms} ms")]
    Hang { op: &'static str, ms: u64 },
    #[error("env {op}: the worker has no environment (an earlier call on it never returned)")]
    NoEnv { op: &'static str },
    #[error("env {op} failed: {source}")]
    Env {
        op: &'static str,
        source: EmulatorError,
    },
    #[error("inference: {0}")]
    Inference(#[source] InferenceError),
    #[error("{peer}: {detail}")]
    Peer { peer: &'static str, detail: String },
}

impl WorkerFailure {
    /// A peer's refusal or failure, with what it said.
    pub fn peer(peer: &'static str, e: impl std::fmt::Display) -> WorkerFailure {
        WorkerFailure::Peer {
            peer,
            detail: e.to_string(),
        }
    }

    pub fn cause(&self) -> &'static str {
        match self {
            WorkerFailure::Hang { .. } => "hang",
            WorkerFailure::NoEnv { .. } => "no_env",
            WorkerFailure::Env { .. } => "env_error",
            WorkerFailure::Inference(_) => "inference",
            WorkerFailure::Peer { .. } => "peer",
        }
    }
}

pub enum EnvWorkerMessage {
    /// Ask the dispatcher for work and play it.
    Pull,
}

// ractor_cluster switches on ractor's `cluster` feature: local messages say so explicitly.
impl ractor::Message for EnvWorkerMessage {}
