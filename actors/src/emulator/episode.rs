//! The synchronous episode loop: reset, then observe -> act -> step until the agent declares
//! the episode over or the step budget runs out, then judge the final state against the
//! initial one. The actor layer runs the same loop one step per message; this form drives
//! tests, tools and the plain-threads baseline of the rollout benchmark.

use std::time::Instant;

use thiserror::Error;

use crate::action::Action;
use crate::emulator::env::{EmulatorError, Env, TaskJudge};
use crate::inference::policy::{Policy, PolicyError};
use crate::observation::Observation;
use crate::task::{StateProbe, TaskInstance, Verdict};
use crate::trajectory::{EpisodeRecord, Outcome, Step};

#[derive(Debug, Error)]
pub enum EpisodeError {
    #[error("environment: {0}")]
    Env(#[from] EmulatorError),
    #[error("policy: {0}")]
    Policy(#[from] PolicyError),
}

/// Called as an episode runs (for recording screenshots, tracking sub-goals).
pub trait StepHook {
    /// A new episode starts.
    fn begin(&mut self, _episode_id: &str) {}

    /// Whether the hook reads the probe after every step. When it does not, only the last step
    /// is probed (the success check needs that one): a probe is the phone's whole state, whose
    /// composing and copying cost a good part of a SimWorld step.
    fn probes_every_step(&self) -> bool {
        true
    }

    /// After every step, with the step (the hook may fill `screenshot`), the observation it was
    /// chosen on, and the probe after it (`None` for a step not probed: see
    /// [`StepHook::probes_every_step`]).
    fn on_step(&mut self, step: &mut Step, obs: &Observation, after: Option<&StateProbe>);

    /// The episode is judged: its record (the hook may fill in what a verifier would, such as
    /// its sub-goals), and the probes at its start and after its last step.
    fn end(
        &mut self,
        _record: &mut EpisodeRecord,
        _before: &StateProbe,
        _after: &StateProbe,
    ) -> Result<(), EmulatorError> {
        Ok(())
    }
}

impl StepHook for () {
    fn probes_every_step(&self) -> bool {
        false
    }

    fn on_step(&mut self, _: &mut Step, _: &Observation, _: Option<&StateProbe>) {}
}

/// Plays one episode of `task` with `policy` on `env`.
pub fn run_episode<E: Env + TaskJudge + ?Sized>(
    env: &mut E,
    policy: &mut dyn Policy,
    task: &TaskInstance,
    replica: u32,
    hook: &mut dyn StepHook,
) -> Result<EpisodeRecord, EpisodeError> {
    let started = Instant::now();
    let episode_id = format!("{}#{}/{}", task.template, task.index, replica);
    hook.begin(&episode_id);
    let mut obs = env.reset(task)?;
    let before = env.probe()?;
    policy.begin(task)?;
    let mut steps = Vec::new();
    let mut last = None;
    let mut after = before.clone();
    let every = hook.probes_every_step();
    for index in 0..task.step_budget {
        let action = policy.act(&obs)?;
        let outcome = env.step(&action)?;
        let mut step = Step {
            index,
            action: action.clone(),
            output: None,
            format_ok: true,
            format_error: None,
            effective: outcome.effective,
            time_ms: obs.time_ms,
            elapsed_ms: outcome.elapsed_ms,
            policy_version: 0,
            screenshot: None,
            target: crate::memory::episodic::target_label(&obs, &action),
            screen: Some(crate::memory::episodic::describe_screen(&obs)),
            screen_text: None,
            memory: None,
            logprobs: None,
        };
        let probed = probed_after(every, index, task.step_budget, outcome.done);
        if probed {
            after = env.probe()?;
        }
        hook.on_step(&mut step, &obs, probed.then_some(&after));
        steps.push(step);
        last = Some(action);
        if outcome.done {
            break;
        }
        obs = env.observe()?;
    }
    let answer = last.as_ref().and_then(Action::declared_answer);
    let verdict = env.judge(task, &before, &after, answer)?;
    let c = conclude(last.as_ref(), verdict);
    let mut record = EpisodeRecord::draft(
        episode_id,
        task.clone(),
        replica,
        policy.name().to_string(),
        steps,
    );
    c.apply_to(&mut record);
    hook.end(&mut record, &before, &after)?;
    record.wall_ms = started.elapsed().as_millis() as u64;
    Ok(record)
}

/// How an episode ends, from its last action and the check's verdict.
#[derive(Clone, Debug, PartialEq)]
pub struct Conclusion {
    pub outcome: Outcome,
    pub score: f32,
    pub reward: f32,
    pub completed: bool,
    pub answer: Option<String>,
    pub parts: Vec<(String, bool)>,
}

/// Whether the state is probed after step `index` of a `budget`: after every step where the
/// sub-goals are judged on the probes (`every`: adb devices), else only after the step that
/// ends the episode (`done`, or the budget's last). A probe is the phone's whole state, and
/// SimWorld's replay is checked against the start and the end alone. The actor runtime's
/// workers and the plain-threads loop both decide by this.
pub fn probed_after(every: bool, index: u32, budget: u32, done: bool) -> bool {
    every || done || index + 1 >= budget
}

impl Conclusion {
    /// Fills in the record's outcome, score, reward, answer and the check's parts.
    pub fn apply_to(self, record: &mut EpisodeRecord) {
        record.outcome = self.outcome;
        record.score = self.score;
        record.reward = self.reward;
        record.completed = self.completed;
        record.answer = self.answer;
        record.parts = self.parts;
    }
}

/// Success counts only when the agent itself declared the episode finished (`complete`) and
/// the check passed; `impossible` or a wrong `complete` is a failure; no declaration before
/// the budget ran out is `budget_exhausted`.
pub fn conclude(last: Option<&Action>, verdict: Verdict) -> Conclusion {
    let (completed, answer) = match last {
        Some(Action::Complete { answer }) => (true, answer.clone()),
        _ => (false, None),
    };
    let outcome = match last {
        Some(Action::Complete { .. }) if verdict.passed() => Outcome::Success,
        Some(a) if a.is_terminal() => Outcome::Failure,
        _ => Outcome::BudgetExhausted,
    };
    Conclusion {
        outcome,
        score: if completed { verdict.score } else { 0.0 },
        reward: if outcome == Outcome::Success {
            1.0
        } else {
            0.0
        },
        completed,
        answer,
        parts: verdict.parts,
    }
}
