//! The supervisor's messages, the children it supervises, and how a rollout ended.

use std::sync::Arc;

use ractor::{ActorId, RpcReplyPort};

use crate::emulator::factory::EnvFactory;

/// A node's env host, as the head's supervisor gives it a worker slot.
#[derive(Clone)]
pub struct NodeEnv {
    /// The host actor (remote): its leaving retires the slot.
    pub host: ActorId,
    /// The node's name (the `node` label of metrics and of recorded episodes).
    pub node: Arc<str>,
    /// Builds the slot's env on that host.
    pub factory: Arc<dyn EnvFactory>,
}

/// The supervised children.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Child {
    Worker(usize),
    Inference,
    Verifier,
    Recorder,
    Dispatcher,
    Memory,
    Learner,
}

impl Child {
    pub fn label(self) -> &'static str {
        match self {
            Child::Worker(_) => "worker",
            Child::Inference => "inference",
            Child::Verifier => "verifier",
            Child::Recorder => "recorder",
            Child::Dispatcher => "dispatcher",
            Child::Memory => "memory",
            Child::Learner => "learner",
        }
    }
}

/// The supervisor's messages.
pub enum SupervisorMessage {
    /// Bring a child back after its backoff.
    Respawn(Child),
    /// A worker recorded an episode: its failure streak ends.
    EpisodeRecorded { slot: usize },
    /// The dispatcher has every episode recorded.
    Finished,
    /// End the run now, as if it had finished: what is recorded stays, episodes in flight are
    /// not recorded (a resumed run plays them).
    Stop,
    /// Answered when the run ends.
    WaitFinished {
        reply: RpcReplyPort<Result<RolloutOutcome, String>>,
    },
    /// Restart counts so far, by (actor, cause).
    Restarts {
        reply: RpcReplyPort<Vec<(String, String, u64)>>,
    },
    /// Node env hosts joined the cluster: each gets a worker slot of its own.
    EnvsJoined(Vec<NodeEnv>),
    /// Node env hosts left (their node disconnected or died): their workers stop, what they
    /// held is requeued, and their slots are not counted any more.
    EnvsLeft(Vec<ActorId>),
}

impl ractor::Message for SupervisorMessage {}

/// How a finished rollout ended (`segactl rollout` writes it to the run's `outcome.json`).
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RolloutOutcome {
    /// Episodes in the log (a resumed run's earlier ones included).
    pub recorded: usize,
    pub restarts: u64,
    /// Restarts by (actor, cause).
    pub restarts_by: Vec<(String, String, u64)>,
    pub retired_workers: usize,
}
