//! The Verifier: runs the task's success check on the episode's initial and final state
//! probes and fills in its outcome, score and reward. (Hindsight goal-shifting and reflective
//! summaries join it with the learner.)

use std::sync::{Arc, Mutex};

use ractor::{Actor, ActorProcessingErr, ActorRef, RpcReplyPort};
use thiserror::Error;

use crate::emulator::env::{EmulatorError, TaskJudge};
use crate::emulator::episode::conclude;
use crate::task::StateProbe;
use crate::telemetry;
use crate::trajectory::EpisodeRecord;

pub mod summary;

#[derive(Debug, Error)]
pub enum VerifierError {
    #[error("verifying {episode}: {source}")]
    Judge {
        episode: String,
        source: EmulatorError,
    },
    #[error("verifying {episode}: the check panicked or was cancelled: {detail}")]
    Task { episode: String, detail: String },
}

pub enum VerifierMessage {
    /// Judge an episode: `record` holds its steps; its outcome fields are filled in.
    Verify {
        record: Box<EpisodeRecord>,
        before: Box<StateProbe>,
        after: Box<StateProbe>,
        reply: RpcReplyPort<Result<Box<EpisodeRecord>, VerifierError>>,
    },
}

pub struct VerifierArgs {
    pub judge: Box<dyn TaskJudge + Send>,
}

pub struct VerifierActor;

pub struct VerifierState {
    judge: Arc<Mutex<Box<dyn TaskJudge + Send>>>,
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
                reply,
            } => {
                let started = std::time::Instant::now();
                let judge = state.judge.clone();
                let episode = record.episode_id.clone();
                let task = record.task.clone();
                let last = record.steps.last().map(|s| s.action.clone());
                let result = tokio::task::spawn_blocking(move || {
                    let answer = match &last {
                        Some(crate::action::Action::Complete { answer }) => answer.clone(),
                        _ => None,
                    };
                    let j = judge
                        .lock()
                        .unwrap_or_else(std::sync::PoisonError::into_inner);
                    j.judge(&task, &before, &after, answer.as_deref())
                        .map(|v| conclude(last.as_ref(), v))
                })
                .await;
                let result = match result {
                    Ok(Ok(c)) => {
                        record.outcome = c.outcome;
                        record.score = c.score;
                        record.reward = c.reward;
                        record.completed = c.completed;
                        record.answer = c.answer;
                        record.parts = c.parts;
                        Ok(record)
                    }
                    Ok(Err(source)) => Err(VerifierError::Judge { episode, source }),
                    Err(e) => Err(VerifierError::Task {
                        episode,
                        detail: e.to_string(),
                    }),
                };
                metrics::histogram!(telemetry::STEP_LATENCY, "phase" => "verify")
                    .record(started.elapsed().as_secs_f64());
                let _ = reply.send(result);
            }
        }
        Ok(())
    }
}
