//! The Memory actor's messages: retrieval for a step, new experiences and rules, stats.

use std::sync::Arc;

use ractor::RpcReplyPort;

use crate::memory::bank::MemoryStats;
use crate::memory::encoders::MemoryError;
use crate::memory::experiential::ExperienceDraft;
use crate::memory::semantic::RuleDraft;
use crate::memory::MemoryContext;
use crate::observation::Screenshot;

/// What a step gets back.
#[derive(Clone, Debug)]
pub struct Retrieval {
    pub context: MemoryContext,
    /// ψ(o_t): the worker pools these into the experience's k^task.
    pub screen_key: Arc<[f32]>,
}

/// What was added by a `Remember`.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Remembered {
    pub experiences: Vec<u64>,
    pub rules: Vec<u64>,
}

pub enum MemoryMessage {
    /// C^sem and C^exp for one step of an episode.
    Retrieve {
        instruction: String,
        screenshot: Screenshot,
        reply: RpcReplyPort<Result<Retrieval, MemoryError>>,
    },
    /// New experiences and rules (answered once they are durable). An experience whose episode
    /// is already held is skipped, so a retried message adds nothing twice.
    Remember {
        experiences: Vec<ExperienceDraft>,
        rules: Vec<RuleDraft>,
        reply: RpcReplyPort<Result<Remembered, MemoryError>>,
    },
    Stats {
        reply: RpcReplyPort<MemoryStats>,
    },
}

// ractor_cluster switches on ractor's `cluster` feature: local messages say so explicitly.
impl ractor::Message for MemoryMessage {}
