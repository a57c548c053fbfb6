//! The Verifier: runs the task's success check on the episode's initial and final state
//! probes and fills in its outcome, score and reward, then establishes which of the task's
//! sub-goals the episode reached and at which step ([`hindsight`]: replayed on SimWorld,
//! judged on per-step probes on adb) and records them in the episode's `subgoals`. The
//! Recorder turns a failed episode's reached sub-goals into D_GS relabels, exactly once.

use std::sync::{Arc, Mutex};

use ractor::{Actor, ActorProcessingErr, ActorRef};

use crate::emulator::env::{EmulatorError, TaskJudge};
use crate::emulator::episode::conclude;
use crate::telemetry;

pub use crate::protocol::verifier::{Evidence, Judgement, VerifierError, VerifierMessage};

pub mod hindsight;
pub mod summary;

use hindsight::{Hindsight, Live, Shift};

pub struct VerifierArgs {
    pub judge: Box<dyn TaskJudge + Send>,
    /// How sub-goals are established (the backend's [`crate::rollout::EnvFactory::hindsight`]).
    pub hindsight: Hindsight,
}

pub struct VerifierActor;

/// Which half of a verification failed (on the blocking pool).
enum Failure {
    Judge(EmulatorError),
    Hindsight(EmulatorError),
}

pub struct VerifierState {
    judge: Arc<Mutex<Box<dyn TaskJudge + Send>>>,
    hindsight: Arc<Hindsight>,
}

/// Records a goal-shift's metrics.
fn record_shift(task: &crate::task::TaskInstance, s: &Shift) {
    if let Some(d) = s.replay {
        metrics::histogram!(telemetry::VERIFIER_SECONDS, "phase" => "replay")
            .record(d.as_secs_f64());
    }
    if s.diverged {
        metrics::counter!(telemetry::REPLAY_DIVERGED).increment(1);
    }
    metrics::counter!(
        telemetry::SUBGOALS_REACHED,
        "family" => task.family.clone(),
        "method" => s.method.as_str()
    )
    .increment(s.reached.len() as u64);
}

/// The episode's sub-goals and its outcome: on the replay's world where the backend replays
/// (SimWorld), else by the judge on the episode's own probes.
fn judge_episode(
    judge: &Mutex<Box<dyn TaskJudge + Send>>,
    how: &Hindsight,
    e: &Evidence,
) -> Result<Judgement, Failure> {
    let last = e.actions.last();
    let answer = last.and_then(crate::action::Action::declared_answer);
    let live = Live {
        start: &e.before,
        end: &e.after,
        steps: &e.states,
    };
    let (s, verdict) = hindsight::shift_and_judge(how, &e.task, &e.actions, live, answer)
        .map_err(Failure::Hindsight)?;
    let verdict = match verdict {
        Some(v) => v,
        None => judge
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .judge(&e.task, &e.before, &e.after, answer)
            .map_err(Failure::Judge)?,
    };
    record_shift(&e.task, &s);
    Ok(Judgement {
        conclusion: conclude(last, verdict),
        subgoals: s.reached,
    })
}

impl Actor for VerifierActor {
    type Msg = VerifierMessage;
    type State = VerifierState;
    type Arguments = VerifierArgs;

    async fn pre_start(
        &self,
        _myself: ActorRef<Self::Msg>,
        args: VerifierArgs,
    ) -> Result<VerifierState, ActorProcessingErr> {
        Ok(VerifierState {
            judge: Arc::new(Mutex::new(args.judge)),
            hindsight: Arc::new(args.hindsight),
        })
    }

    async fn handle(
        &self,
        _myself: ActorRef<Self::Msg>,
        message: VerifierMessage,
        state: &mut VerifierState,
    ) -> Result<(), ActorProcessingErr> {
        match message {
            VerifierMessage::Verify { evidence, reply } => {
                let started = std::time::Instant::now();
                let episode = evidence.episode_id.clone();
                let (judge, how) = (state.judge.clone(), state.hindsight.clone());
                let result =
                    tokio::task::spawn_blocking(move || judge_episode(&judge, &how, &evidence))
                        .await;
                let result = match result {
                    Ok(Ok(judgement)) => Ok(judgement),
                    Ok(Err(Failure::Judge(source))) => {
                        Err(VerifierError::Judge { episode, source })
                    }
                    Ok(Err(Failure::Hindsight(source))) => {
                        Err(VerifierError::Hindsight { episode, source })
                    }
                    Err(e) => Err(VerifierError::Task {
                        episode,
                        detail: e.to_string(),
                    }),
                };
                metrics::histogram!(telemetry::STEP_LATENCY, "phase" => "verify")
                    .record(started.elapsed().as_secs_f64());
                metrics::histogram!(telemetry::VERIFIER_SECONDS, "phase" => "verify")
                    .record(started.elapsed().as_secs_f64());
                let _ = reply.send(result);
            }
        }
        Ok(())
    }
}
