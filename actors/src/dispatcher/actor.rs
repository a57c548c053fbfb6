//! The Dispatcher actor: a thin shell over the [`Ledger`]. The ledger lives behind a mutex the
//! supervisor owns, so a restarted dispatcher continues with the same queue and ledger.

use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

use ractor::rpc::CallResult;
use ractor::{Actor, ActorProcessingErr, ActorRef};

use crate::dispatcher::ledger::{Assignment, FailAction, Ledger, LedgerStats};
use crate::protocol::{Peers, RecorderMessage, SupervisorMessage};
use crate::telemetry;
use crate::trajectory::EpisodeRecord;

pub use crate::protocol::dispatcher::{DispatcherMessage, Progress, Work};

/// How long the dispatcher waits between tries of an owed error record.
const REDELIVER: Duration = Duration::from_millis(100);

pub struct DispatcherArgs {
    pub ledger: Arc<Mutex<Ledger>>,
    pub peers: Peers,
    pub policy: &'static str,
}

pub struct DispatcherActor;

pub struct DispatcherState {
    ledger: Arc<Mutex<Ledger>>,
    peers: Peers,
    policy: &'static str,
    finished_sent: bool,
    successes: u64,
    recorded: u64,
}

impl DispatcherState {
    fn ledger(&self) -> MutexGuard<'_, Ledger> {
        self.ledger
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    fn publish(&self, stats: LedgerStats) {
        metrics::gauge!(telemetry::QUEUE_DEPTH).set(stats.queued as f64);
        metrics::gauge!(telemetry::IN_FLIGHT).set(stats.in_flight as f64);
    }

    /// A worker died: what it held is retried on a fresh env, a group past its attempts is
    /// requeued whole, and an episode past its attempts is given up (owed an error record).
    fn worker_lost(
        &mut self,
        myself: &ActorRef<DispatcherMessage>,
        worker: usize,
        cause: &'static str,
    ) {
        let held = self.ledger().held_by(worker);
        for id in held {
            let action = self.ledger().fail(&id);
            match action {
                FailAction::Retry { .. } => {
                    metrics::counter!(telemetry::RETRIES, "cause" => cause).increment(1);
                }
                FailAction::GroupRequeued { generation } => {
                    tracing::warn!("{id}: group requeued whole as generation {generation}");
                    metrics::counter!(telemetry::GROUP_REQUEUES).increment(1);
                }
                FailAction::GiveUp { episodes } => {
                    for a in episodes {
                        tracing::error!("{}: given up ({cause})", a.episode_id);
                        self.ledger().owe(a.clone(), cause);
                        self.deliver(myself, &a, cause);
                    }
                }
                FailAction::Unknown => {}
            }
        }
        let stats = self.ledger().stats();
        self.publish(stats);
        self.check_finished();
    }

    fn check_finished(&mut self) {
        if !self.finished_sent && self.ledger().finished() {
            self.finished_sent = true;
            if let Some(s) = self.peers.get().supervisor {
                let _ = s.cast(SupervisorMessage::Finished);
            }
        }
    }
}

impl DispatcherState {
    /// Sends an owed error record on its own task: acknowledged, it is settled; otherwise
    /// (the recorder is down or restarting) it is tried again shortly.
    fn deliver(&self, myself: &ActorRef<DispatcherMessage>, a: &Assignment, cause: &'static str) {
        let record = error_record(a, self.policy, cause);
        let (peers, me) = (self.peers.clone(), myself.clone());
        tokio::spawn(async move {
            let episode_id = record.episode_id.clone();
            let acked = match peers.get().recorder {
                Some(r) => matches!(
                    r.call(
                        |reply| RecorderMessage::Append {
                            record: Box::new(record.clone()),
                            reply,
                        },
                        Some(Duration::from_secs(10)),
                    )
                    .await,
                    Ok(CallResult::Success(Ok(_)))
                ),
                None => false,
            };
            if acked {
                let _ = me.cast(DispatcherMessage::Settled { episode_id });
            } else {
                tokio::time::sleep(REDELIVER).await;
                let _ = me.cast(DispatcherMessage::Deliver { episode_id });
            }
        });
    }
}

/// The record of an episode given up after too many failed attempts.
fn error_record(a: &Assignment, policy: &str, cause: &str) -> EpisodeRecord {
    let mut record = EpisodeRecord::draft(
        a.episode_id.clone(),
        (*a.task).clone(),
        a.replica,
        policy.to_string(),
        Vec::new(),
    );
    record.error = Some(format!(
        "given up after {} failed attempts (last cause: {cause})",
        a.attempt.max(1)
    ));
    record
}

impl Actor for DispatcherActor {
    type Msg = DispatcherMessage;
    type State = DispatcherState;
    type Arguments = DispatcherArgs;

    async fn pre_start(
        &self,
        myself: ActorRef<Self::Msg>,
        args: DispatcherArgs,
    ) -> Result<DispatcherState, ActorProcessingErr> {
        let state = DispatcherState {
            ledger: args.ledger,
            peers: args.peers,
            policy: args.policy,
            finished_sent: false,
            successes: 0,
            recorded: 0,
        };
        // A predecessor may have died owing error records.
        let owed = state.ledger().owed();
        for (a, cause) in owed {
            state.deliver(&myself, &a, cause);
        }
        Ok(state)
    }

    async fn handle(
        &self,
        myself: ActorRef<Self::Msg>,
        message: DispatcherMessage,
        state: &mut DispatcherState,
    ) -> Result<(), ActorProcessingErr> {
        match message {
            DispatcherMessage::Next { worker, reply } => {
                let (work, stats) = {
                    let mut l = state.ledger();
                    let work = match l.next(worker) {
                        Some(a) => Work::Episode(Box::new(a)),
                        None if l.finished() => Work::Finished,
                        None => Work::Wait,
                    };
                    (work, l.stats())
                };
                if let (Err(_), Work::Episode(a)) = (reply.send(work.clone()), &work) {
                    // The worker gave up waiting: the assignment goes back to the queue.
                    let _ = state.ledger().fail(&a.episode_id);
                }
                state.publish(stats);
            }
            DispatcherMessage::Completed {
                episode_id,
                success,
            } => {
                let (fresh, stats) = {
                    let mut l = state.ledger();
                    (l.complete(&episode_id), l.stats())
                };
                if fresh {
                    state.recorded += 1;
                    state.successes += u64::from(success);
                }
                state.publish(stats);
                state.check_finished();
            }
            DispatcherMessage::WorkerLost { worker, cause } => {
                state.worker_lost(&myself, worker, cause);
            }
            DispatcherMessage::Deliver { episode_id } => {
                let owed = state.ledger().owed();
                if let Some((a, cause)) = owed.iter().find(|(a, _)| a.episode_id == episode_id) {
                    state.deliver(&myself, a, cause);
                }
            }
            DispatcherMessage::Settled { episode_id } => {
                state.ledger().settle(&episode_id);
                let stats = state.ledger().stats();
                state.publish(stats);
                state.check_finished();
            }
            DispatcherMessage::Stats { reply } => {
                let _ = reply.send(Progress {
                    ledger: state.ledger().stats(),
                    successes: state.successes,
                    recorded: state.recorded,
                });
            }
        }
        Ok(())
    }
}
