//! Training examples: one step of a demonstration as the policy saw it (the SE-GA prompt with
//! its memory contexts), what it should write (the tagged reasoning and answer), and the
//! reference its reward is judged against.
//!
//! D_ground for SimWorld comes from the oracle: [`from_simworld`] plays each task with the
//! [`OraclePolicy`] and keeps every step, with the reasoning text [`Reasoning::scripted`] builds
//! from the action and the screen, the episodic window of the episode so far, and the previous
//! step's history summary (as the worker would pass it on). [`from_episodes`] reads the same
//! examples from a run directory's `episodes.jsonl` (the recorded screen summaries and targets
//! stand in for the observations; a click's reference box is then the tolerance box around its
//! point, since the run directory stores labels, not bounds).

use std::path::Path;
use std::sync::Arc;

use serde::{Deserialize, Serialize};

use super::reward::Reference;
use super::LearnerError;
use crate::action::{Action, ActionKind};
use crate::emulator::env::Env;
use crate::emulator::sim::{SimConfig, SimWorld};
use crate::inference::policy::{OraclePolicy, Policy};
use crate::memory::episodic::{target_label, EpisodicWindow, Transition};
use crate::observation::Screenshot;
use crate::prompt::{render_output, PromptContext, Reasoning};
use crate::task::TaskInstance;
use crate::trajectory::{EpisodeRecord, Trajectory};

/// One step of a demonstration.
#[derive(Clone, PartialEq, Serialize, Deserialize)]
pub struct Example {
    /// `<template>#<index>` of the task the step belongs to (splits keep episodes whole).
    pub episode: String,
    pub step: u32,
    pub context: PromptContext,
    /// The SFT target y: the four tagged sections.
    pub target: String,
    pub reference: Reference,
    /// The screenshot the step was chosen on, attached to the prompt as the rollout attached
    /// it. Not serialised: a run directory keeps it as a PNG (`Step::screenshot`).
    #[serde(skip)]
    pub screenshot: Option<Screenshot>,
}

impl std::fmt::Debug for Example {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Example")
            .field("episode", &self.episode)
            .field("step", &self.step)
            .field("context", &self.context)
            .field("target", &self.target)
            .field("reference", &self.reference)
            .field(
                "screenshot",
                &self.screenshot.as_ref().map(|s| s.dimensions()),
            )
            .finish()
    }
}

impl Example {
    pub fn kind(&self) -> ActionKind {
        self.reference.action.kind()
    }
}

/// How demonstrations become examples.
#[derive(Clone, Debug)]
pub struct DemoConfig {
    /// H of the episodic window.
    pub horizon: usize,
    /// Steps kept per episode at most.
    pub max_steps: u32,
    pub screen: SimConfig,
}

impl Default for DemoConfig {
    fn default() -> Self {
        DemoConfig {
            horizon: 10,
            max_steps: 40,
            screen: SimConfig {
                width: 360,
                height: 800,
                ..SimConfig::default()
            },
        }
    }
}

/// Builds the next step's context and target, carrying the history summary forward.
struct EpisodeBuilder {
    episode: String,
    instruction: String,
    summary: Option<String>,
    window: Vec<Transition>,
    step: u32,
}

impl EpisodeBuilder {
    fn example(
        &mut self,
        action: &Action,
        label: Option<&str>,
        reference: Reference,
        screenshot: Option<Screenshot>,
        screen: Option<String>,
    ) -> Example {
        let context = PromptContext {
            instruction: self.instruction.clone(),
            history_summary: self.summary.clone(),
            episodic: self.window.clone(),
            semantic: Vec::new(),
            experiential: Vec::new(),
            screen,
        };
        let reasoning = Reasoning::scripted(self.summary.as_deref(), action, label);
        let target = render_output(&reasoning, action, label);
        self.summary = Some(reasoning.history_summary);
        let ex = Example {
            episode: self.episode.clone(),
            step: self.step,
            context,
            target,
            reference,
            screenshot,
        };
        self.step += 1;
        ex
    }
}

fn episode_name(task: &TaskInstance) -> String {
    format!("{}#{}", task.template, task.index)
}

/// Plays every task with the oracle in SimWorld and returns each step as an example.
pub fn from_simworld(
    tasks: &[TaskInstance],
    cfg: &DemoConfig,
) -> Result<Vec<Example>, LearnerError> {
    let mut env = SimWorld::new(cfg.screen.clone());
    let mut out = Vec::new();
    let sim = |e: crate::emulator::env::EmulatorError| {
        LearnerError::data_from("oracle demonstrations".into(), e)
    };
    for task in tasks {
        let mut oracle = OraclePolicy::new();
        oracle
            .begin(task)
            .map_err(|e| LearnerError::data_from("oracle demonstrations".into(), e))?;
        let mut obs = env.reset(task).map_err(sim)?;
        let mut window = EpisodicWindow::new(cfg.horizon);
        let mut b = EpisodeBuilder {
            episode: episode_name(task),
            instruction: task.instruction.clone(),
            summary: None,
            window: Vec::new(),
            step: 0,
        };
        for _ in 0..cfg.max_steps.min(task.step_budget) {
            let Ok(action) = oracle.act(&obs) else { break };
            if oracle.failure().is_some() {
                break;
            }
            let label = target_label(&obs, &action);
            b.window = window.context();
            let reference = Reference::on_screen(action.clone(), &obs);
            let shot = Some(obs.screenshot.clone());
            let screen = crate::prompt::render::accessibility_text(&obs);
            out.push(b.example(&action, label.as_deref(), reference, shot, screen));
            let outcome = env.step(&action).map_err(sim)?;
            if action.is_terminal() || outcome.done {
                break;
            }
            let next = env.observe().map_err(sim)?;
            window.push(&obs, &action, &next);
            obs = next;
        }
    }
    Ok(out)
}

/// The examples of recorded episodes (a run directory's `episodes.jsonl`), in step order. With
/// `run_dir`, each step's recorded screenshot (`shots/…png`) is read back for its prompt; a
/// step that names a screenshot the directory lacks is an error, not a silently text-only
/// prompt.
pub fn from_episodes(
    records: &[EpisodeRecord],
    horizon: usize,
    run_dir: Option<&Path>,
) -> Result<Vec<Example>, LearnerError> {
    let trajectories: Vec<(String, Trajectory)> = records
        .iter()
        .map(|r| (episode_name(&r.task), r.trajectory()))
        .collect();
    from_trajectories(&trajectories, horizon, run_dir)
}

/// The examples of named trajectories (recorded episodes, or a dataset's groups of rows: see
/// `crate::data`), in step order; screenshots are read relative to `root` as in
/// [`from_episodes`].
pub fn from_trajectories(
    trajectories: &[(String, Trajectory)],
    horizon: usize,
    root: Option<&Path>,
) -> Result<Vec<Example>, LearnerError> {
    let mut out = Vec::new();
    for (name, t) in trajectories {
        let mut b = EpisodeBuilder {
            episode: name.clone(),
            instruction: t.instruction.clone(),
            summary: None,
            window: Vec::new(),
            step: 0,
        };
        let mut window: Vec<Transition> = Vec::new();
        for (k, s) in t.steps.iter().enumerate() {
            b.window = window.clone();
            let reference = Reference {
                action: s.action.clone(),
                target: None,
                region: None,
            };
            let shot = match (root, &s.screenshot) {
                (Some(dir), Some(rel)) => Some(read_screenshot(&dir.join(rel))?),
                _ => None,
            };
            let screen = s.screen_text.clone();
            let mut ex = b.example(&s.action, s.target.as_deref(), reference, shot, screen);
            // C^sem and C^exp as the step's prompt showed them (none for scripted play).
            if let Some(m) = &s.memory {
                ex.context.semantic = m.rules.clone();
                ex.context.experiential = m.experiences.clone();
            }
            out.push(ex);
            let after = t
                .steps
                .get(k + 1)
                .and_then(|n| n.screen.clone())
                .unwrap_or_default();
            window.push(Transition {
                step: k as u32 + 1,
                before: s.screen.clone().unwrap_or_default(),
                action: s.action.describe(),
                target: s.target.clone(),
                after,
            });
            if window.len() > horizon.max(1) {
                window.remove(0);
            }
        }
    }
    Ok(out)
}

fn read_screenshot(path: &Path) -> Result<Screenshot, LearnerError> {
    let img = image::open(path)
        .map_err(|e| LearnerError::data_from(format!("screenshot {}", path.display()), e))?;
    Ok(Arc::new(img.to_rgba8()))
}
