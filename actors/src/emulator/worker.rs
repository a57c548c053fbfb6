//! The EnvWorker actor: owns one environment and plays the episodes the dispatcher hands it.
//!
//! Env calls block (rendering, adb round trips), so the env lives on a thread of its own
//! ([`EnvThread`]) and each call is awaited with the step timeout; a call past it marks the
//! worker hung — the env stays with the stuck thread, the worker fails, and the supervisor
//! starts a fresh one. A panic inside the env resurfaces as the worker's own panic. Either way
//! the dispatcher retries the episode on a fresh env, and the recorder's ledger keeps it from
//! being recorded twice.

use std::sync::Arc;
use std::time::{Duration, Instant};

use ractor::rpc::CallResult;
use ractor::{Actor, ActorProcessingErr, ActorRef};

use crate::config::Timeouts;
use crate::dispatcher::ledger::Assignment;
use crate::emulator::env::{EmulatorError, Env, StepOutcome};
use crate::emulator::env_thread::{EnvThread, Ran};
use crate::emulator::episode::probed_after;
use crate::emulator::factory::EnvFactory;
use crate::emulator::playthrough::{Lesson, Playthrough, REFLECTION_TOKENS};
use crate::memory::encoders::MemoryError;
use crate::observation::Observation;
use crate::protocol::step::StepRequest;
use crate::protocol::{
    call_again, live, Appended, DispatcherMessage, InferenceMessage, LearnerMessage, MemoryMessage,
    Peers, RecorderMessage, SupervisorMessage, VerifierMessage, Work,
};
use crate::task::StateProbe;
use crate::telemetry;
use crate::trajectory::{EpisodeRecord, Outcome, RunDir};
use crate::verifier::hindsight::Hindsight;

pub use crate::protocol::worker::{EnvWorkerMessage, WorkerFailure};

pub struct EnvWorkerArgs {
    pub slot: usize,
    pub incarnation: u32,
    pub env: Arc<dyn EnvFactory>,
    /// The cluster node whose device this worker plays on; None for the head's own.
    pub node: Option<Arc<str>>,
    pub peers: Peers,
    pub timeouts: Timeouts,
    pub screenshots: bool,
    pub policy: &'static str,
    /// H of the episodic window (kept with or without a memory).
    pub horizon: usize,
    /// Whether the rollout has TTME's Memory actor (each step retrieves from it).
    pub memory: bool,
    /// Qualifies episode ids in the memory, which outlives runs (`<run>/<episode>`).
    pub run_id: Arc<str>,
}

pub struct EnvWorkerActor;

pub struct EnvWorkerState {
    slot: usize,
    /// None once a call on it hung: the env stays with its stuck thread.
    env: Option<EnvThread>,
    node: Option<Arc<str>>,
    peers: Peers,
    timeouts: Timeouts,
    screenshots: bool,
    policy: &'static str,
    horizon: usize,
    memory: bool,
    run_id: Arc<str>,
    /// Whether the Verifier judges sub-goals on every step's probe (adb devices), so the
    /// worker keeps them all; SimWorld's replay needs the first and the last alone.
    every_probe: bool,
}

/// Attempts of a memory request before the step fails (the Memory actor may be restarting).
const MEMORY_ATTEMPTS: u32 = 4;

/// The policy's reflection g(τ) on a judged episode, asked of the Inference actor (a model
/// writes it through the workers' continuous batch; a scripted policy has none). A failed
/// request is not the episode's failure: the rule-based reflection stands in, counted.
async fn reflect(
    peers: &Peers,
    timeout: Duration,
    record: &EpisodeRecord,
) -> Result<Option<String>, String> {
    let (system, user) = Playthrough::reflection_prompt(record);
    let asked = call_again(
        peers,
        "inference",
        timeout,
        |p| p.inference,
        |reply| InferenceMessage::Reflect {
            system: system.clone(),
            user: user.clone(),
            max_new_tokens: REFLECTION_TOKENS,
            reply,
        },
    )
    .await;
    match asked {
        Ok(Ok(text)) => Ok(text),
        Ok(Err(e)) => Err(e.to_string()),
        Err(e) => Err(e.to_string()),
    }
}

/// Asks the Memory actor (whichever incarnation is current) with retries and backoff, so a
/// memory restart delays the step instead of failing the episode.
async fn ask_memory<T: Send + 'static>(
    peers: &Peers,
    timeout: Duration,
    msg: impl Fn(ractor::RpcReplyPort<Result<T, MemoryError>>) -> MemoryMessage,
) -> Result<T, WorkerFailure> {
    let mut last = String::from("not running");
    for attempt in 0..MEMORY_ATTEMPTS {
        if attempt > 0 {
            tokio::time::sleep(Duration::from_millis(50 << (2 * attempt))).await;
        }
        let Some(memory) = peers.get().memory else {
            continue;
        };
        match memory.call(&msg, Some(timeout)).await {
            Ok(CallResult::Success(Ok(t))) => return Ok(t),
            Ok(CallResult::Success(Err(e))) => {
                metrics::counter!(telemetry::MEMORY_ERRORS, "kind" => e.kind()).increment(1);
                return Err(WorkerFailure::Peer {
                    peer: "memory",
                    detail: e.to_string(),
                });
            }
            Ok(CallResult::Timeout) => last = "timed out".into(),
            Ok(CallResult::SenderError) => last = "dropped the request".into(),
            Err(e) => last = e.to_string(),
        }
    }
    Err(WorkerFailure::Peer {
        peer: "memory",
        detail: last,
    })
}

/// Runs `f` on the env's thread, with a timeout; a call that hangs gives the env up.
async fn blocking<T: Send + 'static>(
    env: &mut Option<EnvThread>,
    timeout: Duration,
    op: &'static str,
    f: impl FnOnce(&mut dyn Env) -> Result<T, EmulatorError> + Send + 'static,
) -> Result<T, WorkerFailure> {
    let thread = env.as_ref().ok_or(WorkerFailure::NoEnv { op })?;
    match thread.run(timeout, f).await {
        Ran::Done(r) => r.map_err(|source| WorkerFailure::Env { op, source }),
        Ran::Panicked(payload) => std::panic::resume_unwind(payload),
        Ran::TimedOut => {
            *env = None;
            Err(WorkerFailure::Hang {
                op,
                ms: timeout.as_millis() as u64,
            })
        }
        Ran::Gone => {
            *env = None;
            Err(WorkerFailure::Peer {
                peer: "env thread",
                detail: format!("gone before {op} answered"),
            })
        }
    }
}

/// The `node` metric label: the node's name, or `head` for the head's own devices.
fn node_label(node: &Option<Arc<str>>) -> String {
    node.as_deref().unwrap_or("head").to_string()
}

fn phase(name: &'static str, since: Instant, node: &Option<Arc<str>>) {
    metrics::histogram!(telemetry::STEP_LATENCY, "phase" => name, "node" => node_label(node))
        .record(since.elapsed().as_secs_f64());
}

type StepResult = (StepOutcome, Option<StateProbe>, Option<Observation>);

impl EnvWorkerActor {
    /// Plays an assignment: reset, then retrieve -> decide -> step until the episode ends, then
    /// verify, record, and leave its lesson in memory. The episode's state is a
    /// [`Playthrough`]; this does the I/O around it.
    async fn play(&self, state: &mut EnvWorkerState, a: Assignment) -> Result<(), WorkerFailure> {
        let started = Instant::now();
        let t = &state.timeouts;
        // Every peer is looked up when it is needed, so one restarted meanwhile is found.
        live(&state.peers, "inference", t.inference, |p| p.inference).await?;
        let session = format!("{}~{}", a.episode_id, a.attempt);
        let reset_task = a.task.clone();
        let t0 = Instant::now();
        let (mut obs, before) = blocking(&mut state.env, t.step, "reset", move |e| {
            let obs = e.reset(&reset_task)?;
            let probe = e.probe()?;
            Ok((obs, probe))
        })
        .await?;
        phase("env", t0, &state.node);
        let learning = state.peers.get().learner.is_some();
        let mut play = Playthrough::new(&a, before, state.horizon, state.memory, learning)
            .keeping_every_probe(state.every_probe);
        for index in 0..a.task.step_budget {
            match self.step(state, &mut play, &session, index, obs).await? {
                Some(next) => obs = next,
                None => break,
            }
        }
        if let Some(inference) = state.peers.get().inference {
            let _ = inference.cast(InferenceMessage::End { episode: session });
        }
        // How far behind the policy that ended the episode each step's policy was: weight
        // updates that landed mid-episode make its early steps off-policy.
        for s in play.staleness() {
            metrics::histogram!(telemetry::STALENESS).record(s as f64);
        }
        let mut record = self.verify(state, &mut play).await?;
        record.wall_ms = started.elapsed().as_millis() as u64;
        record.node = state.node.as_ref().map(|n| n.to_string());
        self.record(state, play, record).await
    }

    /// One step: retrieve (with a memory), decide, act. Returns the next observation when the
    /// episode goes on.
    async fn step(
        &self,
        state: &mut EnvWorkerState,
        play: &mut Playthrough,
        session: &str,
        index: u32,
        obs: Observation,
    ) -> Result<Option<Observation>, WorkerFailure> {
        let t = &state.timeouts;
        let mut memory = None;
        if play.has_memory() {
            let t0 = Instant::now();
            let (instruction, shot) = (play.task.instruction.clone(), obs.screenshot.clone());
            let r = ask_memory(&state.peers, t.memory, |reply| MemoryMessage::Retrieve {
                instruction: instruction.clone(),
                screenshot: shot.clone(),
                reply,
            })
            .await?;
            phase("retrieval", t0, &state.node);
            memory = Some(play.retrieved(r));
        }
        let context = Some(match &memory {
            Some(m) => m.context.clone(),
            None => play.window_context(),
        });
        let t0 = Instant::now();
        // Asked again of a restarted Inference: a model keeps no per-episode state, and a
        // scripted policy's successor refuses a session it never began (the episode is then
        // retried).
        let decision = call_again(
            &state.peers,
            "inference",
            t.inference,
            |p| p.inference,
            |reply| InferenceMessage::Generate {
                asked: Instant::now(),
                request: StepRequest {
                    episode: session.to_string(),
                    task: play.task.clone(),
                    obs: obs.clone(),
                    context: context.clone(),
                    step: index,
                    history: play.history.clone(),
                },
                reply,
            },
        )
        .await?
        .map_err(WorkerFailure::Inference)?;
        phase("inference", t0, &state.node);
        play.decided(index, &obs, context.as_deref(), &decision);
        let screenshot = self.send_shot(state, &play.episode_id, index, &obs);
        let t0 = Instant::now();
        let act = decision.action.clone();
        let (every, budget) = (play.keeps_every_probe(), play.task.step_budget);
        let (outcome, probe, next): StepResult =
            blocking(&mut state.env, t.step, "step", move |e| {
                let o = e.step(&act)?;
                let p = if probed_after(every, index, budget, o.done) {
                    Some(e.probe()?)
                } else {
                    None
                };
                let n = if o.done { None } else { Some(e.observe()?) };
                Ok((o, p, n))
            })
            .await?;
        phase("env", t0, &state.node);
        metrics::counter!(telemetry::STEPS, "node" => node_label(&state.node)).increment(1);
        let ids = memory.map(|m| m.ids);
        Ok(play.stepped(index, obs, decision, &outcome, probe, next, screenshot, ids))
    }

    /// Sends the step's screenshot to the Recorder; the path the step records.
    fn send_shot(
        &self,
        state: &EnvWorkerState,
        episode_id: &str,
        index: u32,
        obs: &Observation,
    ) -> Option<String> {
        if !state.screenshots {
            return None;
        }
        if let Some(r) = &state.peers.get().recorder {
            let _ = r.cast(RecorderMessage::Shot {
                episode_id: episode_id.to_string(),
                step: index,
                image: obs.screenshot.clone(),
            });
        }
        Some(RunDir::shot_relative(episode_id, index))
    }

    /// The episode's record, judged by the Verifier.
    async fn verify(
        &self,
        state: &mut EnvWorkerState,
        play: &mut Playthrough,
    ) -> Result<Box<EpisodeRecord>, WorkerFailure> {
        let evidence = Arc::new(play.take_evidence());
        let mut record = Box::new(play.take_draft(state.policy));
        let judgement = call_again(
            &state.peers,
            "verifier",
            state.timeouts.verify,
            |p| p.verifier,
            |reply| VerifierMessage::Verify {
                evidence: evidence.clone(),
                reply,
            },
        )
        .await?
        .map_err(|e| WorkerFailure::peer("verifier", e))?;
        judgement.apply_to(&mut record);
        Ok(record)
    }

    /// Records the judged episode exactly once, then feeds the learner and the memory, and
    /// tells the dispatcher and the supervisor.
    async fn record(
        &self,
        state: &mut EnvWorkerState,
        mut play: Playthrough,
        record: Box<EpisodeRecord>,
    ) -> Result<(), WorkerFailure> {
        let t = &state.timeouts;
        let t0 = Instant::now();
        let success = record.outcome == Outcome::Success;
        let lesson = if play.remembers() {
            let reflection = reflect(&state.peers, t.inference, &record).await;
            play.lesson(&record, &state.run_id, reflection)
        } else {
            None
        };
        let appended = call_again(
            &state.peers,
            "recorder",
            t.record,
            |p| p.recorder,
            |reply| RecorderMessage::Append {
                record: record.clone(),
                reply,
            },
        )
        .await?
        .map_err(|e| WorkerFailure::peer("recorder", e))?;
        phase("record", t0, &state.node);
        if appended == Appended::Recorded {
            // Recorded once, trained on once: a retry's duplicate never reaches the learner.
            if let (Some(l), Some(contexts)) = (state.peers.get().learner, play.take_training()) {
                let _ = l.cast(LearnerMessage::Contexts(contexts));
            }
        }
        if let Some(Lesson {
            experience,
            rule,
            fallback,
        }) = lesson
        {
            metrics::counter!(
                telemetry::REFLECTIONS,
                "writer" => experience.written_by.as_str(),
                "fallback" => fallback.unwrap_or("none")
            )
            .increment(1);
            // After the recorder's ack: memory never holds an episode the log lacks. A worker
            // lost between the two loses this experience only; a retried message adds nothing
            // twice (the Memory actor skips episodes it holds).
            let remembered = ask_memory(&state.peers, t.memory, |reply| MemoryMessage::Remember {
                experiences: vec![experience.clone()],
                rules: rule.clone().into_iter().collect(),
                reply,
            })
            .await;
            if let Err(e) = remembered {
                tracing::warn!("{}: recorded, but not remembered: {e}", play.episode_id);
            }
        }
        let peers = state.peers.get();
        if let Some(d) = &peers.dispatcher {
            let _ = d.cast(DispatcherMessage::Completed {
                episode_id: play.episode_id.clone(),
                success,
            });
        }
        if let Some(s) = &peers.supervisor {
            let _ = s.cast(SupervisorMessage::EpisodeRecorded { slot: state.slot });
        }
        Ok(())
    }
}

impl Actor for EnvWorkerActor {
    type Msg = EnvWorkerMessage;
    type State = EnvWorkerState;
    type Arguments = EnvWorkerArgs;

    async fn pre_start(
        &self,
        _myself: ActorRef<Self::Msg>,
        args: EnvWorkerArgs,
    ) -> Result<EnvWorkerState, ActorProcessingErr> {
        // Opening a device blocks (an adb connection, waiting for a rebooting phone).
        let (factory, slot, incarnation) = (args.env.clone(), args.slot, args.incarnation);
        let name = format!("env-{slot}.{incarnation}");
        let env = EnvThread::open(&name, move || factory.env(slot, incarnation)).await?;
        let every_probe = matches!(args.env.hindsight(), Hindsight::Probes(_));
        Ok(EnvWorkerState {
            slot: args.slot,
            env: Some(env),
            node: args.node,
            peers: args.peers,
            timeouts: args.timeouts,
            screenshots: args.screenshots,
            policy: args.policy,
            horizon: args.horizon,
            memory: args.memory,
            run_id: args.run_id,
            every_probe,
        })
    }

    async fn post_stop(
        &self,
        _myself: ActorRef<Self::Msg>,
        state: &mut EnvWorkerState,
    ) -> Result<(), ActorProcessingErr> {
        // Its thread closes the env once it has served what it holds.
        drop(state.env.take());
        Ok(())
    }

    async fn handle(
        &self,
        myself: ActorRef<Self::Msg>,
        message: EnvWorkerMessage,
        state: &mut EnvWorkerState,
    ) -> Result<(), ActorProcessingErr> {
        match message {
            EnvWorkerMessage::Pull => {
                let Some(d) = state.peers.get().dispatcher else {
                    myself.send_after(Duration::from_millis(100), || EnvWorkerMessage::Pull);
                    return Ok(());
                };
                let slot = state.slot;
                let work = d
                    .call(
                        |reply| DispatcherMessage::Next {
                            worker: slot,
                            reply,
                        },
                        Some(state.timeouts.control),
                    )
                    .await;
                match work {
                    Ok(CallResult::Success(Work::Episode(a))) => {
                        self.play(state, *a).await?;
                        myself.cast(EnvWorkerMessage::Pull)?;
                    }
                    Ok(CallResult::Success(Work::Finished)) => {}
                    Ok(CallResult::Success(Work::Wait)) => {
                        myself.send_after(Duration::from_millis(20), || EnvWorkerMessage::Pull);
                    }
                    _ => {
                        myself.send_after(Duration::from_millis(100), || EnvWorkerMessage::Pull);
                    }
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A memory outage: with no Memory actor, a step's request is tried MEMORY_ATTEMPTS times
    /// with growing backoff (a restarting memory gets time to come back), then fails the step
    /// with a peer failure naming the memory.
    #[tokio::test(start_paused = true)]
    async fn a_memory_outage_is_waited_out_with_backoff_then_fails_the_step() {
        let peers = Peers::default();
        let t0 = tokio::time::Instant::now();
        let r = ask_memory(&peers, Duration::from_secs(1), |reply| {
            MemoryMessage::Remember {
                experiences: vec![],
                rules: vec![],
                reply,
            }
        })
        .await;
        let err = r.expect_err("no memory runs");
        assert_eq!(err.cause(), "peer");
        assert_eq!(err.to_string(), "memory: not running");
        let backoff: u64 = (1..MEMORY_ATTEMPTS).map(|a| 50u64 << (2 * a)).sum();
        assert_eq!(t0.elapsed(), Duration::from_millis(backoff));
    }
}
