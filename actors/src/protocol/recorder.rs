//! The Recorder's messages: screenshots, episodes to persist exactly once, flushes.

use ractor::RpcReplyPort;
use thiserror::Error;

use crate::observation::Screenshot;
use crate::trajectory::{EpisodeRecord, RunDirError};

#[derive(Debug, Error)]
pub enum RecorderError {
    #[error("recording {episode}: {source}")]
    Write {
        episode: String,
        source: RunDirError,
    },
    #[error("recording {episode}: the writer task failed: {detail}")]
    Task { episode: String, detail: String },
}

/// How an append ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Appended {
    Recorded,
    /// Already in the log: refused.
    Duplicate,
}

pub enum RecorderMessage {
    /// One step's screenshot (written to `shots/<episode>/<step>.png`).
    Shot {
        episode_id: String,
        step: u32,
        image: Screenshot,
    },
    /// Persist an episode (after its screenshots), then acknowledge.
    Append {
        record: Box<EpisodeRecord>,
        reply: RpcReplyPort<Result<Appended, RecorderError>>,
    },
    /// Answered once everything sent before it is persisted.
    Flush { reply: RpcReplyPort<()> },
}

// ractor_cluster switches on ractor's `cluster` feature: local messages say so explicitly.
impl ractor::Message for RecorderMessage {}
