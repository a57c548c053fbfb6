//! A rollout: the supervised actor tree that collects episodes.
//!
//! [`start`] builds the tree under a [`supervisor::RolloutSupervisor`]: the Recorder (which
//! reads back what a resumed run already holds), the Verifier, the Inference actor, the
//! Dispatcher and N EnvWorkers. Actors find each other through [`Peers`], which the supervisor
//! updates when it restarts one, so a restart is invisible to the others.

use std::collections::BTreeSet;
use std::sync::Arc;
use std::time::Duration;

use ractor::{Actor, ActorRef};
use thiserror::Error;

use crate::protocol::{DispatcherMessage, Progress, SupervisorMessage};
use crate::supervisor::{RolloutSupervisor, SupervisorArgs};
use crate::trajectory::{read_episodes, RunDir, RunDirError};

// What a rollout is configured with, re-exported where callers have always found it.
pub use crate::config::{
    BatchConfig, LearnerConfig, MemorySetup, RestartPolicy, RolloutConfig, Timeouts,
};
pub use crate::emulator::factory::{EnvFactory, SimFactory};
pub use crate::inference::factory::{PolicyFactory, ScriptedPolicy};
pub use crate::protocol::{PeerRefs, Peers, RolloutOutcome};

/// Why a rollout could not run.
#[derive(Debug, Error)]
pub enum RolloutError {
    #[error("run directory: {0}")]
    RunDir(#[from] RunDirError),
    #[error("starting the actor tree: {0}")]
    Spawn(#[source] ractor::SpawnErr),
    #[error("the rollout stopped before finishing: {0}")]
    Aborted(String),
}

/// A running rollout.
pub struct RolloutHandle {
    pub supervisor: ActorRef<SupervisorMessage>,
    pub join: tokio::task::JoinHandle<()>,
    pub peers: Peers,
    /// The episode log's length, as the Recorder appends.
    logged: tokio::sync::watch::Receiver<usize>,
    /// Episodes already recorded when the run started (resume).
    pub resumed: usize,
    /// The log's torn last line was discarded on resume.
    pub torn_tail: bool,
}

impl RolloutHandle {
    /// Progress, if the dispatcher answers.
    pub async fn progress(&self) -> Option<Progress> {
        let d = self.peers.get().dispatcher?;
        d.call(
            |reply| DispatcherMessage::Stats { reply },
            Some(Duration::from_secs(2)),
        )
        .await
        .ok()?
        .success_or_none()
    }

    /// Restarts so far by (actor, cause), if the supervisor answers (the live form of
    /// [`RolloutOutcome::restarts_by`]).
    pub async fn restarts(&self) -> Option<Vec<(String, String, u64)>> {
        self.supervisor
            .call(
                |reply| SupervisorMessage::Restarts { reply },
                Some(Duration::from_secs(2)),
            )
            .await
            .ok()?
            .success_or_none()
    }

    /// Waits until the episode log holds at least `n` episodes (a resumed run's included) and
    /// returns how many it holds; returns early with the count so far if the run ends first.
    pub async fn logged(&self, n: usize) -> usize {
        let mut rx = self.logged.clone();
        let reached = rx.wait_for(|held| *held >= n).await.map(|held| *held);
        reached.unwrap_or_else(|_| *rx.borrow())
    }

    /// Ends the run before its episodes are all played and waits for it: what is recorded is
    /// flushed, then every child stops after the message it is handling (the Learner after its
    /// step) and the supervisor waits for them. Episodes in flight are not recorded; a resumed
    /// run plays them.
    pub async fn stop(self) -> Result<RolloutOutcome, RolloutError> {
        // The waiter is registered before the stop is asked for: a supervisor that has stopped
        // answers nothing more.
        let (tx, rx) = ractor::concurrency::oneshot();
        let send = |m| {
            self.supervisor
                .cast(m)
                .map_err(|e| RolloutError::Aborted(e.to_string()))
        };
        send(SupervisorMessage::WaitFinished { reply: tx.into() })?;
        send(SupervisorMessage::Stop)?;
        let outcome = rx
            .await
            .map_err(|e| RolloutError::Aborted(format!("the supervisor did not answer: {e}")))?;
        let _ = self.join.await;
        outcome.map_err(RolloutError::Aborted)
    }

    /// Waits for the supervisor to stop (all episodes recorded, or the run aborted).
    pub async fn wait(self) -> Result<RolloutOutcome, RolloutError> {
        let sup = self.supervisor.clone();
        let outcome = sup
            .call(|reply| SupervisorMessage::WaitFinished { reply }, None)
            .await
            .map_err(|e| RolloutError::Aborted(e.to_string()))?;
        let _ = self.join.await;
        match outcome {
            ractor::rpc::CallResult::Success(o) => o.map_err(RolloutError::Aborted),
            other => Err(RolloutError::Aborted(format!("{other:?}"))),
        }
    }
}

trait SuccessOrNone<T> {
    fn success_or_none(self) -> Option<T>;
}

impl<T> SuccessOrNone<T> for ractor::rpc::CallResult<T> {
    fn success_or_none(self) -> Option<T> {
        match self {
            ractor::rpc::CallResult::Success(t) => Some(t),
            _ => None,
        }
    }
}

/// Starts the actor tree. The run directory is created (or resumed: its episodes are read
/// back, a torn last line discarded, and those episodes are not played again).
pub async fn start(cfg: RolloutConfig) -> Result<RolloutHandle, RolloutError> {
    let run = RunDir::new(&cfg.run_dir);
    run.create()?;
    let log = read_episodes(&run.episodes())?;
    if log.torn_tail {
        tracing::warn!(
            "{}: discarded a torn last line (the previous run was killed mid-write)",
            run.episodes().display()
        );
        truncate(&run.episodes(), log.valid_len)?;
    }
    let relabels =
        crate::trajectory::read_jsonl::<crate::verifier::hindsight::Relabel>(&run.relabels())?;
    if relabels.torn_tail {
        tracing::warn!("{}: discarded a torn last line", run.relabels().display());
        truncate(&run.relabels(), relabels.valid_len)?;
    }
    let done: BTreeSet<String> = log.records.iter().map(|r| r.episode_id.clone()).collect();
    let peers = Peers::default();
    let (lines, logged) = tokio::sync::watch::channel(done.len());
    let args = SupervisorArgs {
        cfg: Arc::new(cfg),
        peers: peers.clone(),
        already_done: done.clone(),
        lines: Arc::new(lines),
    };
    let (supervisor, join) = Actor::spawn(None, RolloutSupervisor, args)
        .await
        .map_err(RolloutError::Spawn)?;
    Ok(RolloutHandle {
        supervisor,
        join,
        peers,
        logged,
        resumed: done.len(),
        torn_tail: log.torn_tail,
    })
}

fn truncate(path: &std::path::Path, len: u64) -> Result<(), RolloutError> {
    let f = std::fs::OpenOptions::new()
        .write(true)
        .open(path)
        .and_then(|f| f.set_len(len).and_then(|_| f.sync_all()));
    f.map_err(|source| {
        RolloutError::RunDir(RunDirError::Io {
            op: "truncate the torn tail of",
            path: path.to_path_buf(),
            source,
        })
    })
}
