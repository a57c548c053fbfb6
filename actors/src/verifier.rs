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

pub use crate::protocol::verifier::{VerifierError, VerifierMessage};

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
            VerifierMessage::Verify {
                mut record,
                before,
                after,
                states,
                reply,
            } => {
                let started = std::time::Instant::now();
                let judge = state.judge.clone();
                let how = state.hindsight.clone();
                let episode = record.episode_id.clone();
                let task = record.task.clone();
                let actions = record.actions();
                let result = tokio::task::spawn_blocking(move || {
                    let last = actions.last();
                    let answer = match last {
                        Some(crate::action::Action::Complete { answer }) => answer.clone(),
                        _ => None,
                    };
                    let live = Live {
                        start: &before,
                        end: &after,
                        steps: &states,
                    };
                    // A replay judges the episode on its own world; otherwise the judge does.
                    let (s, verdict) =
                        hindsight::shift_and_judge(&how, &task, &actions, live, answer.as_deref())
                            .map_err(Failure::Hindsight)?;
                    let verdict = match verdict {
                        Some(v) => v,
                        None => judge
                            .lock()
                            .unwrap_or_else(std::sync::PoisonError::into_inner)
                            .judge(&task, &before, &after, answer.as_deref())
                            .map_err(Failure::Judge)?,
                    };
                    record_shift(&task, &s);
                    Ok((conclude(last, verdict), s))
                })
                .await;
                let result = match result {
                    Ok(Ok((c, s))) => {
                        record.subgoals = s.reached;
                        record.outcome = c.outcome;
                        record.score = c.score;
                        record.reward = c.reward;
                        record.completed = c.completed;
                        record.answer = c.answer;
                        record.parts = c.parts;
                        Ok(record)
                    }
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
