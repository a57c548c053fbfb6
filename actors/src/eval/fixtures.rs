//! Fixtures in each benchmark's released format, built by playing the SimWorld oracle: every
//! screenshot is a real rendered screen and every target box is the bounds of the element the
//! oracle tapped, so a loader that reads them back and a rule that scores them can be checked
//! against known answers without downloading any dataset.
//!
//! [`record`] plays the episodes; [`super::export::write_all`] writes ScreenSpot, AndroidControl and
//! GUIOdyssey layouts side by side under one directory (`segactl eval make-fixtures`).

use std::path::Path;
use std::sync::Arc;

use crate::action::Action;
use crate::emulator::env::Env;
use crate::emulator::sim::{tasks, SimConfig, SimWorld};
use crate::inference::policy::{OraclePolicy, Policy};
use crate::observation::{Observation, UiElement};
use crate::task::TaskInstance;

use super::EvalError;

/// Suite seed of fixture episodes: its own namespace, apart from training and held-out seeds.
pub const FIXTURE_SUITE_SEED: u64 = 0xF1C5_7E55_0000_0001;

/// The templates fixtures play by default: one per family, with typing, scrolling, toggles and
/// a cross-app task among them.
pub const DEFAULT_TEMPLATES: &[&str] = &[
    "settings.wifi",
    "contacts.add",
    "notes.create",
    "clock.alarm_create",
    "messages.send",
    "expenses.add",
    "files.delete",
    "calendar.event_add",
    "settings.brightness",
    "cross_app.contact_phone_to_note",
];

/// What to record.
#[derive(Clone, Debug)]
pub struct FixtureConfig {
    pub sim: SimConfig,
    pub templates: Vec<String>,
    pub per_template: u32,
}

impl Default for FixtureConfig {
    fn default() -> FixtureConfig {
        FixtureConfig {
            sim: SimConfig {
                width: 540,
                height: 1200,
                realism: crate::emulator::sim::apps::Realism::none(),
            },
            templates: DEFAULT_TEMPLATES.iter().map(|s| s.to_string()).collect(),
            per_template: 1,
        }
    }
}

/// One recorded step: the screen before the action, and the action.
#[derive(Clone, Debug)]
pub struct RecordedStep {
    pub png: Arc<Vec<u8>>,
    pub tree: Vec<UiElement>,
    pub action: Action,
    /// The element a click or long press lands on.
    pub target: Option<UiElement>,
    /// A low-level instruction describing the step (AndroidControl's step instructions).
    pub instruction: String,
}

/// One oracle episode that ended in success.
#[derive(Clone, Debug)]
pub struct RecordedEpisode {
    pub id: String,
    pub task: TaskInstance,
    pub width: u32,
    pub height: u32,
    pub steps: Vec<RecordedStep>,
    /// The screen after the last action (AndroidControl stores one screenshot more than actions).
    pub final_png: Arc<Vec<u8>>,
    pub final_tree: Vec<UiElement>,
}

/// Plays the oracle on each configured template and keeps the episodes it completes.
pub fn record(cfg: &FixtureConfig) -> Result<Vec<RecordedEpisode>, EvalError> {
    let mut out = Vec::new();
    for name in &cfg.templates {
        let template = tasks::find(name).ok_or_else(|| {
            EvalError::Output(format!("fixture template {name:?} is not a SimWorld task"))
        })?;
        for i in 0..cfg.per_template {
            let task = tasks::instance(template, FIXTURE_SUITE_SEED, i);
            if let Some(ep) = play(&cfg.sim, task)? {
                out.push(ep);
            }
        }
    }
    Ok(out)
}

fn play(sim: &SimConfig, task: TaskInstance) -> Result<Option<RecordedEpisode>, EvalError> {
    let mut world = SimWorld::new(sim.clone());
    let mut oracle = OraclePolicy::new();
    oracle.begin(&task)?;
    let mut obs = world.reset(&task)?;
    let mut steps = Vec::new();
    for _ in 0..task.step_budget {
        let mut action = oracle.act(&obs)?;
        if let Action::OpenApp { app } = &action {
            // Tap the launcher icon where one shows: GUIOdyssey has no open-app action.
            if let Some(icon) = obs
                .elements()
                .iter()
                .find(|e| e.clickable && e.label().eq_ignore_ascii_case(app))
            {
                let p = icon.bounds.center_point(obs.width(), obs.height());
                action = Action::click(p.x, p.y);
            }
        }
        if matches!(action, Action::Impossible) {
            return Ok(None);
        }
        let target = touched(&obs, &action);
        steps.push(RecordedStep {
            png: Arc::new(png(&obs)?),
            tree: obs.elements().to_vec(),
            instruction: describe(&action, target.as_ref()),
            action: action.clone(),
            target,
        });
        let outcome = world.step(&action)?;
        obs = world.observe()?;
        if matches!(action, Action::Complete { .. }) {
            return Ok(Some(RecordedEpisode {
                id: format!("sim-{}-{}", task.template.replace('.', "-"), task.index),
                width: obs.width(),
                height: obs.height(),
                final_png: Arc::new(png(&obs)?),
                final_tree: obs.elements().to_vec(),
                task,
                steps,
            }));
        }
        if outcome.done {
            break;
        }
    }
    Ok(None)
}

/// The element a touch lands on: the topmost enabled, clickable one under the point (as
/// SimWorld's hit test picks it), else the topmost one under the point.
pub fn touched(obs: &Observation, action: &Action) -> Option<UiElement> {
    let p = match action {
        Action::Click { .. } | Action::LongPress { .. } => action.point()?,
        _ => return None,
    };
    let (px, py) = p.to_pixels(obs.width(), obs.height());
    let under: Vec<&UiElement> = obs
        .elements()
        .iter()
        .filter(|e| e.bounds.contains(px as i32, py as i32))
        .collect();
    under
        .iter()
        .rev()
        .find(|e| e.enabled && (e.clickable || e.long_clickable))
        .or(under.last())
        .map(|e| (*e).clone())
}

fn png(obs: &Observation) -> Result<Vec<u8>, EvalError> {
    let mut buf = std::io::Cursor::new(Vec::new());
    obs.screenshot
        .write_to(&mut buf, image::ImageFormat::Png)
        .map_err(|e| EvalError::Output(format!("encoding a screenshot: {e}")))?;
    Ok(buf.into_inner())
}

/// A low-level instruction for a step, as a human rater would write it.
pub fn describe(action: &Action, target: Option<&UiElement>) -> String {
    let label = target
        .map(|e| e.label().to_string())
        .filter(|l| !l.is_empty());
    match action {
        Action::Click { .. } => match label {
            Some(l) => format!("Tap {l}"),
            None => "Tap the highlighted element".into(),
        },
        Action::LongPress { .. } => match label {
            Some(l) => format!("Long-press {l}"),
            None => "Long-press the highlighted element".into(),
        },
        Action::Scroll { direction, .. } => format!("Scroll {}", direction.as_str()),
        Action::OpenApp { app } => format!("Open the {app} app"),
        Action::InputText { text } => format!("Type \"{text}\""),
        Action::NavigateHome => "Go to the home screen".into(),
        Action::NavigateBack => "Go back".into(),
        Action::Wait => "Wait for the screen to load".into(),
        Action::Complete { .. } => "Finish the task".into(),
        Action::Impossible => "Give up".into(),
    }
}

pub(crate) fn create_dir(dir: &Path) -> Result<(), EvalError> {
    std::fs::create_dir_all(dir).map_err(EvalError::io("create directory", dir))
}

pub(crate) fn write_file(path: &Path, bytes: &[u8]) -> Result<(), EvalError> {
    std::fs::write(path, bytes).map_err(EvalError::io("write", path))
}
