//! The RolloutSupervisor: the root of the actor tree. It spawns the Recorder, Verifier,
//! Inference, Dispatcher and N EnvWorkers linked to itself, and restarts whichever fails —
//! with exponential backoff, counting restarts by actor and cause. A worker that keeps failing
//! (no episode recorded between failures) is retired with a clear log line and the run goes on
//! with the rest. ractor ships no restart policy: this is ours, in one place.

use std::collections::{BTreeSet, HashMap};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use ractor::{
    Actor, ActorCell, ActorId, ActorProcessingErr, ActorRef, RpcReplyPort, SupervisionEvent,
};

use crate::config::RolloutConfig;
use crate::dispatcher::actor::{DispatcherActor, DispatcherArgs};
use crate::dispatcher::ledger::Ledger;
use crate::emulator::worker::{EnvWorkerActor, EnvWorkerArgs};
use crate::inference::actor::{InferenceActor, InferenceArgs};
use crate::learner::actor::{LearnerActor, LearnerArgs};
use crate::memory::actor::{MemoryActor, MemoryArgs};
use crate::protocol::{
    server_from_inference, DispatcherMessage, EnvWorkerMessage, NodeEnv, PeerRefs, Peers,
    RecorderMessage, RolloutOutcome, WorkerFailure,
};
use crate::recorder::{RecorderActor, RecorderArgs};
use crate::telemetry;
use crate::trajectory::RunDir;
use crate::verifier::{VerifierActor, VerifierArgs};

pub use crate::protocol::supervisor::{Child, SupervisorMessage};

/// How long a stopping rollout waits for each child to finish its own stop (a Memory thread
/// dumping its indexes, a Learner writing its last checkpoint).
const CHILD_STOP_WAIT: Duration = Duration::from_secs(120);

pub struct SupervisorArgs {
    pub cfg: Arc<RolloutConfig>,
    pub peers: Peers,
    pub already_done: BTreeSet<String>,
    /// The episode log's length, told by the Recorder (see [`RecorderArgs::lines`]).
    pub lines: Arc<tokio::sync::watch::Sender<usize>>,
}

pub struct RolloutSupervisor;

pub struct SupervisorState {
    cfg: Arc<RolloutConfig>,
    lines: Arc<tokio::sync::watch::Sender<usize>>,
    peers: Peers,
    ledger: Arc<Mutex<Ledger>>,
    children: HashMap<ActorId, Child>,
    incarnations: HashMap<Child, u32>,
    /// Consecutive failures per child since its last success.
    streak: HashMap<Child, u32>,
    retired: BTreeSet<usize>,
    restarts: HashMap<(String, String), u64>,
    waiters: Vec<RpcReplyPort<Result<RolloutOutcome, String>>>,
    ended: Option<Result<RolloutOutcome, String>>,
    recorded: usize,
    /// Worker slots on node env hosts (slots from `cfg.workers` up).
    remote: HashMap<usize, NodeEnv>,
    /// Slots whose node left: not respawned, not counted.
    departed: BTreeSet<usize>,
    next_slot: usize,
}

/// The restart backoff after `failures` consecutive failures.
pub fn backoff(base: Duration, max: Duration, failures: u32) -> Duration {
    let factor = 1u32 << failures.saturating_sub(1).min(16);
    (base * factor).min(max)
}

/// Why a child failed, as a metric label.
pub fn cause_of(err: &ActorProcessingErr) -> &'static str {
    match err.downcast_ref::<WorkerFailure>() {
        Some(f) => f.cause(),
        None => "panic",
    }
}

/// Spawns `actor` linked to the supervisor and registers its reference with `register` (the
/// peer registry is how the others find it, so a restarted child replaces its predecessor).
async fn spawn_child<A: Actor>(
    sup: ActorCell,
    peers: &Peers,
    actor: A,
    args: A::Arguments,
    register: impl FnOnce(&mut PeerRefs, ActorRef<A::Msg>),
) -> Result<ActorRef<A::Msg>, ActorProcessingErr> {
    let (r, _) = Actor::spawn_linked(None, actor, args, sup).await?;
    peers.update(|p| register(p, r.clone()));
    Ok(r)
}

/// Brings `child` back after `delay`. A worker on a node's host is brought back only once the
/// host answers (asked off the supervisor, every `max_backoff`): a node behind a cut link must
/// neither hold the supervisor in a start that waits out the call timeout nor take work it
/// cannot play. The asking ends when the host leaves the cluster.
fn schedule_respawn(
    myself: &ActorRef<SupervisorMessage>,
    state: &SupervisorState,
    child: Child,
    delay: Duration,
) {
    let remote = match child {
        Child::Worker(slot) => state.remote.get(&slot).map(|r| r.factory.clone()),
        _ => None,
    };
    let Some(factory) = remote else {
        myself.send_after(delay, move || SupervisorMessage::Respawn(child));
        return;
    };
    let (me, every) = (myself.clone(), state.cfg.restart.max_backoff);
    tokio::spawn(async move {
        tokio::time::sleep(delay).await;
        while me.get_status() == ractor::ActorStatus::Running {
            let f = factory.clone();
            match tokio::task::spawn_blocking(move || f.reachable()).await {
                Ok(Ok(())) => {
                    let _ = me.cast(SupervisorMessage::Respawn(child));
                    return;
                }
                Ok(Err(crate::emulator::env::EmulatorError::Unavailable(why))) => {
                    tracing::warn!("{child:?} not restarted: {why}");
                    return;
                }
                _ => tokio::time::sleep(every).await,
            }
        }
    });
}

/// The run's id (its directory's name): it qualifies episode ids in the memory.
fn run_id(cfg: &RolloutConfig) -> Arc<str> {
    cfg.run_dir
        .file_name()
        .map_or_else(|| "run".into(), |n| n.to_string_lossy().into())
}

/// An EnvWorker's arguments.
fn worker_args(state: &SupervisorState, slot: usize, incarnation: u32) -> EnvWorkerArgs {
    let cfg = &state.cfg;
    EnvWorkerArgs {
        slot,
        incarnation,
        env: state
            .remote
            .get(&slot)
            .map_or_else(|| cfg.env.clone(), |r| r.factory.clone()),
        node: state.remote.get(&slot).map(|r| r.node.clone()),
        peers: state.peers.clone(),
        timeouts: cfg.timeouts.clone(),
        screenshots: cfg.screenshots,
        policy: cfg.policy.name(),
        horizon: cfg
            .memory
            .as_ref()
            .map_or(crate::memory::episodic::DEFAULT_HORIZON, |m| m.cfg.horizon),
        memory: cfg.memory.is_some(),
        run_id: run_id(cfg),
    }
}

/// Spawns one of the singleton services: Recorder, Verifier, Inference, Memory, Learner.
/// `None` for an optional one the configuration leaves out.
async fn spawn_service(
    sup: ActorCell,
    state: &SupervisorState,
    child: Child,
) -> Result<Option<ActorCell>, ActorProcessingErr> {
    let (cfg, peers) = (&state.cfg, &state.peers);
    let cell = match child {
        Child::Recorder => {
            let args = RecorderArgs {
                run: RunDir::new(&cfg.run_dir),
                screenshots: cfg.screenshots,
                lines: state.lines.clone(),
            };
            let r = spawn_child(sup, peers, RecorderActor, args, |p, r| p.recorder = Some(r));
            r.await?.get_cell()
        }
        Child::Verifier => {
            let args = VerifierArgs {
                judge: cfg.env.judge(),
                hindsight: cfg.env.hindsight(),
            };
            let r = spawn_child(sup, peers, VerifierActor, args, |p, r| p.verifier = Some(r));
            r.await?.get_cell()
        }
        Child::Inference => {
            let args = InferenceArgs {
                policy: cfg.policy.clone(),
                version: 0,
            };
            let r = spawn_child(sup, peers, InferenceActor, args, |p, r| {
                p.inference = Some(r)
            });
            r.await?.get_cell()
        }
        Child::Memory => {
            let Some(m) = &cfg.memory else {
                return Ok(None);
            };
            let args = MemoryArgs {
                cfg: m.cfg.clone(),
                text: m.text.clone(),
                image: m.image.clone(),
            };
            let r = spawn_child(sup, peers, MemoryActor, args, |p, r| p.memory = Some(r));
            r.await?.get_cell()
        }
        Child::Learner => {
            let Some(learner) = &cfg.learner else {
                return Ok(None);
            };
            if cfg.policy.model().is_none() && cfg.policy.engine().is_none() {
                return Err("the learner needs a model policy (in-process or an engine)".into());
            }
            let runtime = tokio::runtime::Handle::current();
            let args = LearnerArgs {
                cfg: learner.clone(),
                server: server_from_inference(peers.clone(), runtime, cfg.timeouts.control),
            };
            let r = spawn_child(sup, peers, LearnerActor, args, |p, r| p.learner = Some(r));
            r.await?.get_cell()
        }
        Child::Worker(_) | Child::Dispatcher => {
            return Err(format!("{} is not a service", child.label()).into())
        }
    };
    Ok(Some(cell))
}

impl RolloutSupervisor {
    /// Spawns (or respawns) `child` and registers it; an optional child (Memory, Learner) the
    /// configuration leaves out is not spawned.
    async fn spawn(
        &self,
        myself: &ActorRef<SupervisorMessage>,
        state: &mut SupervisorState,
        child: Child,
    ) -> Result<(), ActorProcessingErr> {
        let incarnation = {
            let n = state.incarnations.entry(child).or_insert(0);
            *n += 1;
            *n
        };
        let sup = myself.get_cell();
        let cell = match child {
            Child::Worker(slot) => {
                let args = worker_args(state, slot, incarnation);
                let r = spawn_child(sup, &state.peers, EnvWorkerActor, args, |_, _| {}).await?;
                r.cast(EnvWorkerMessage::Pull)?;
                Some(r.get_cell())
            }
            Child::Dispatcher => {
                let args = DispatcherArgs {
                    ledger: state.ledger.clone(),
                    peers: state.peers.clone(),
                    policy: state.cfg.policy.name(),
                };
                let r = spawn_child(sup, &state.peers, DispatcherActor, args, |p, r| {
                    p.dispatcher = Some(r)
                });
                Some(r.await?.get_cell())
            }
            service => spawn_service(sup, state, service).await?,
        };
        if let Some(cell) = cell {
            state.children.insert(cell.get_id(), child);
            self.report_workers(state);
        }
        Ok(())
    }

    fn report_workers(&self, state: &SupervisorState) {
        let alive = state
            .children
            .values()
            .filter(|c| matches!(c, Child::Worker(_)))
            .count();
        metrics::gauge!(telemetry::WORKERS).set(alive as f64);
        metrics::gauge!(telemetry::RETIRED).set(state.retired.len() as f64);
    }

    fn end(
        &self,
        myself: &ActorRef<SupervisorMessage>,
        state: &mut SupervisorState,
        result: Result<RolloutOutcome, String>,
    ) {
        if state.ended.is_some() {
            return;
        }
        match &result {
            Ok(_) => tracing::info!("rollout finished"),
            Err(e) => tracing::error!("rollout aborted: {e}"),
        }
        state.ended = Some(result.clone());
        for w in state.waiters.drain(..) {
            let _ = w.send(result.clone());
        }
        myself.stop_children(None);
        myself.stop(None);
    }

    /// Node env hosts joined: each gets a fresh worker slot.
    async fn envs_joined(
        &self,
        myself: &ActorRef<SupervisorMessage>,
        state: &mut SupervisorState,
        envs: Vec<NodeEnv>,
    ) {
        if state.ended.is_some() {
            return;
        }
        for env in envs {
            let slot = state.next_slot;
            state.next_slot += 1;
            tracing::info!(
                "worker {slot} plays on node {} (host {})",
                env.node,
                env.host
            );
            state.remote.insert(slot, env);
            if let Err(e) = self.spawn(myself, state, Child::Worker(slot)).await {
                tracing::error!("starting worker {slot} failed: {e}");
                let delay = state.cfg.restart.max_backoff;
                schedule_respawn(myself, state, Child::Worker(slot), delay);
            }
        }
    }

    /// Node env hosts left: their workers are stopped at once (what they held goes back to
    /// the queue through the usual `WorkerLost`) and their slots are not respawned.
    fn envs_left(
        &self,
        myself: &ActorRef<SupervisorMessage>,
        state: &mut SupervisorState,
        hosts: &[ActorId],
    ) {
        let slots: Vec<usize> = state
            .remote
            .iter()
            .filter(|(_, r)| hosts.contains(&r.host))
            .map(|(s, _)| *s)
            .collect();
        for slot in slots {
            state.departed.insert(slot);
            for cell in myself.get_children() {
                if state.children.get(&cell.get_id()) == Some(&Child::Worker(slot)) {
                    cell.kill();
                }
            }
        }
        self.report_workers(state);
    }

    fn outcome(&self, state: &SupervisorState) -> RolloutOutcome {
        let mut by: Vec<(String, String, u64)> = state
            .restarts
            .iter()
            .map(|((a, c), n)| (a.clone(), c.clone(), *n))
            .collect();
        by.sort();
        RolloutOutcome {
            // The log's length once the Recorder has flushed: a stopped worker's last episode
            // may be in the log without its EpisodeRecorded having arrived.
            recorded: state.recorded.max(*state.lines.borrow()),
            restarts: state.restarts.values().sum(),
            restarts_by: by,
            retired_workers: state.retired.len(),
        }
    }
}

impl Actor for RolloutSupervisor {
    type Msg = SupervisorMessage;
    type State = SupervisorState;
    type Arguments = SupervisorArgs;

    async fn pre_start(
        &self,
        myself: ActorRef<Self::Msg>,
        args: SupervisorArgs,
    ) -> Result<SupervisorState, ActorProcessingErr> {
        telemetry::describe();
        args.peers.update(|p| p.supervisor = Some(myself.clone()));
        let ledger = Ledger::new(
            args.cfg.tasks.clone(),
            args.cfg.group_size,
            args.cfg.restart.max_attempts,
            &args.already_done,
        );
        let mut state = SupervisorState {
            recorded: args.already_done.len(),
            cfg: args.cfg,
            lines: args.lines,
            peers: args.peers,
            ledger: Arc::new(Mutex::new(ledger)),
            children: HashMap::new(),
            incarnations: HashMap::new(),
            streak: HashMap::new(),
            retired: BTreeSet::new(),
            restarts: HashMap::new(),
            waiters: Vec::new(),
            ended: None,
            remote: HashMap::new(),
            departed: BTreeSet::new(),
            next_slot: 0,
        };
        for child in [
            Child::Recorder,
            Child::Verifier,
            Child::Inference,
            Child::Memory,
            Child::Learner,
            Child::Dispatcher,
        ] {
            self.spawn(&myself, &mut state, child).await?;
        }
        // No local worker at all is a head that waits for its nodes' env hosts.
        for slot in 0..state.cfg.workers {
            self.spawn(&myself, &mut state, Child::Worker(slot)).await?;
        }
        state.next_slot = state.cfg.workers;
        Ok(state)
    }

    async fn post_start(
        &self,
        myself: ActorRef<Self::Msg>,
        state: &mut SupervisorState,
    ) -> Result<(), ActorProcessingErr> {
        // A resumed run may have nothing left to do.
        if state.ledger.lock().map(|l| l.finished()).unwrap_or(false) {
            myself.cast(SupervisorMessage::Finished)?;
        }
        Ok(())
    }

    async fn post_stop(
        &self,
        myself: ActorRef<Self::Msg>,
        _state: &mut SupervisorState,
    ) -> Result<(), ActorProcessingErr> {
        // The run is over only when every child has finished stopping: the Memory thread's
        // last index dump, the Learner's last checkpoint, the Recorder's last fsync. Whoever
        // awaits the rollout (a process about to exit, a bench about to delete the directory)
        // must not cut them off.
        for child in myself.get_children() {
            if child.wait(Some(CHILD_STOP_WAIT)).await.is_err() {
                tracing::warn!(
                    "{} did not stop within {CHILD_STOP_WAIT:?}; the rollout ends without it",
                    child
                        .get_name()
                        .unwrap_or_else(|| child.get_id().to_string())
                );
            }
        }
        Ok(())
    }

    async fn handle(
        &self,
        myself: ActorRef<Self::Msg>,
        message: SupervisorMessage,
        state: &mut SupervisorState,
    ) -> Result<(), ActorProcessingErr> {
        match message {
            SupervisorMessage::Respawn(child) => {
                let departed = matches!(child, Child::Worker(s) if state.departed.contains(&s));
                if state.ended.is_none() && !departed {
                    if let Err(e) = self.spawn(&myself, state, child).await {
                        tracing::error!("restarting {child:?} failed: {e}");
                        let delay = state.cfg.restart.max_backoff;
                        schedule_respawn(&myself, state, child, delay);
                    }
                }
            }
            SupervisorMessage::EpisodeRecorded { slot } => {
                state.recorded += 1;
                state.streak.remove(&Child::Worker(slot));
            }
            SupervisorMessage::Stop => {
                // A worker's handler plays a whole episode, whose calls to the services would
                // wait out their timeouts once those stop: end the workers first, then finish
                // as below. Forgotten first, they are neither counted nor restarted.
                for child in myself.get_children() {
                    let id = child.get_id();
                    if matches!(state.children.get(&id), Some(Child::Worker(_))) {
                        state.children.remove(&id);
                        child.kill();
                    }
                }
                self.report_workers(state);
                myself.cast(SupervisorMessage::Finished)?;
            }
            SupervisorMessage::Finished => {
                // Everything sent to the recorder before this point is persisted first.
                if let Some(r) = state.peers.get().recorder {
                    let _ = r
                        .call(
                            |reply| RecorderMessage::Flush { reply },
                            Some(state.cfg.timeouts.record),
                        )
                        .await;
                }
                let outcome = self.outcome(state);
                self.end(&myself, state, Ok(outcome));
            }
            SupervisorMessage::WaitFinished { reply } => match &state.ended {
                Some(r) => {
                    let _ = reply.send(r.clone());
                }
                None => state.waiters.push(reply),
            },
            SupervisorMessage::EnvsJoined(envs) => self.envs_joined(&myself, state, envs).await,
            SupervisorMessage::EnvsLeft(hosts) => self.envs_left(&myself, state, &hosts),
            SupervisorMessage::Restarts { reply } => {
                let mut v: Vec<(String, String, u64)> = state
                    .restarts
                    .iter()
                    .map(|((a, c), n)| (a.clone(), c.clone(), *n))
                    .collect();
                v.sort();
                let _ = reply.send(v);
            }
        }
        Ok(())
    }

    async fn handle_supervisor_evt(
        &self,
        myself: ActorRef<Self::Msg>,
        event: SupervisionEvent,
        state: &mut SupervisorState,
    ) -> Result<(), ActorProcessingErr> {
        let (cell, cause, detail) = match event {
            SupervisionEvent::ActorFailed(cell, err) => {
                let cause = cause_of(&err);
                (cell, cause, err.to_string())
            }
            SupervisionEvent::ActorTerminated(cell, _, reason) => {
                (cell, "stopped", reason.unwrap_or_default())
            }
            _ => return Ok(()),
        };
        let Some(child) = state.children.remove(&cell.get_id()) else {
            return Ok(());
        };
        self.report_workers(state);
        if state.ended.is_some() {
            return Ok(());
        }
        if let Child::Worker(slot) = child {
            if state.departed.contains(&slot) {
                // Not a restart: the slot is gone with its node. What it held is requeued.
                tracing::warn!("worker {slot} stopped: its node left ({detail})");
                if let Some(d) = state.peers.get().dispatcher {
                    let _ = d.cast(DispatcherMessage::WorkerLost {
                        worker: slot,
                        cause: "node_left",
                    });
                }
                return Ok(());
            }
        }
        *state
            .restarts
            .entry((child.label().to_string(), cause.to_string()))
            .or_default() += 1;
        metrics::counter!(telemetry::RESTARTS, "actor" => child.label(), "cause" => cause)
            .increment(1);
        let streak = {
            let s = state.streak.entry(child).or_insert(0);
            *s += 1;
            *s
        };
        if let Child::Worker(slot) = child {
            // Whatever the worker held goes back to the queue for a fresh env.
            if let Some(d) = state.peers.get().dispatcher {
                let _ = d.cast(DispatcherMessage::WorkerLost {
                    worker: slot,
                    cause,
                });
            }
            if streak >= state.cfg.restart.retire_after {
                tracing::error!(
                    "worker {slot} retired after {streak} consecutive failures (last: {cause}: {detail}); the run goes on with the other workers"
                );
                state.retired.insert(slot);
                self.report_workers(state);
                let slots = state.next_slot - state.departed.len();
                // A head of nodes only waits for more nodes rather than ending.
                if state.cfg.workers > 0 && state.retired.len() >= slots {
                    self.end(&myself, state, Err("every worker was retired".into()));
                }
                return Ok(());
            }
        }
        let delay = backoff(
            state.cfg.restart.backoff,
            state.cfg.restart.max_backoff,
            streak,
        );
        tracing::warn!("{child:?} failed ({cause}: {detail}); restarting in {delay:?}");
        schedule_respawn(&myself, state, child, delay);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn backoff_doubles_and_caps() {
        let b = Duration::from_millis(50);
        let m = Duration::from_secs(2);
        assert_eq!(backoff(b, m, 1), b);
        assert_eq!(backoff(b, m, 2), b * 2);
        assert_eq!(backoff(b, m, 4), b * 8);
        assert_eq!(backoff(b, m, 40), m);
    }
}
