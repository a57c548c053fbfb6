//! The Dispatcher's messages: work for idle workers, completions, progress.

use ractor::RpcReplyPort;

use crate::dispatcher::ledger::{Assignment, LedgerStats};

/// What an idle worker gets.
#[derive(Clone, Debug, PartialEq)]
pub enum Work {
    Episode(Box<Assignment>),
    /// Nothing queued now, but episodes are in flight and may come back: ask again soon.
    Wait,
    /// Everything is recorded.
    Finished,
}

pub enum DispatcherMessage {
    /// An idle worker asks for work.
    Next {
        worker: usize,
        reply: RpcReplyPort<Work>,
    },
    /// An episode is recorded.
    Completed {
        episode_id: String,
        success: bool,
    },
    /// A worker died; what it held is retried on a fresh env.
    WorkerLost {
        worker: usize,
        cause: &'static str,
    },
    Stats {
        reply: RpcReplyPort<Progress>,
    },
    /// Send a given-up episode's error record (again).
    Deliver {
        episode_id: String,
    },
    /// The recorder acknowledged a given-up episode's error record.
    Settled {
        episode_id: String,
    },
}

/// Progress of the run.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Progress {
    pub ledger: LedgerStats,
    /// Successful episodes recorded by this run (not counting a resumed run's earlier ones).
    pub successes: u64,
    /// Episodes recorded by this run.
    pub recorded: u64,
}

// ractor_cluster switches on ractor's `cluster` feature: local messages say so explicitly.
impl ractor::Message for DispatcherMessage {}
