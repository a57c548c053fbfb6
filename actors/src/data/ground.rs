//! D_ground: grounding supervision from SimWorld — the paper's "Grounding Training", which
//! keeps base skills while the policy evolves.
//!
//! The oracle replays the runs' task instances (a SimWorld instance is rebuilt from its
//! template and seed) and each of its steps is an [`Source::Oracle`] row. The screens it passes
//! through give [`Source::Grounding`] rows: "Tap 'X'." -> a click at the centre of X's box, for
//! clickable elements whose label is unique on the screen and whose centre the UI tree
//! resolves to X itself (so the answer is unambiguous). Only oracle runs that finish without
//! the oracle giving up are kept.

use std::collections::BTreeSet;
use std::path::Path;

use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::{io_err, safe, DataError, Row, Source};
use crate::action::Action;
use crate::emulator::env::Env;
use crate::emulator::sim::{SimConfig, SimWorld};
use crate::inference::policy::{OraclePolicy, Policy};
use crate::memory::episodic::{describe_screen, target_label};
use crate::observation::{NormBox, Observation};
use crate::task::TaskInstance;

/// How D_ground is drawn.
#[derive(Clone, Debug, PartialEq)]
pub struct GroundConfig {
    /// Rows in all.
    pub size: usize,
    /// The share of rows that are element-grounding samples (the rest: oracle steps).
    pub grounding_share: f64,
    /// Grounding samples per screen at most.
    pub per_screen: usize,
    pub screen: SimConfig,
    pub seed: u64,
}

/// The grounding samples a screen offers: (label, click, box).
pub fn grounding_targets(obs: &Observation) -> Vec<(String, Action, NormBox)> {
    let (w, h) = (obs.width(), obs.height());
    let labels: Vec<String> = obs
        .elements()
        .iter()
        .map(|e| e.label().trim().to_string())
        .collect();
    let mut out = Vec::new();
    for (e, label) in obs.elements().iter().zip(&labels) {
        if !e.clickable
            || !e.enabled
            || label.is_empty()
            || labels.iter().filter(|l| *l == label).count() != 1
        {
            continue;
        }
        let b = NormBox::from_bounds(&e.bounds, w, h);
        let click = Action::click((b.left + b.right) / 2.0, (b.top + b.bottom) / 2.0);
        if target_label(obs, &click).as_deref() == Some(label.as_str()) {
            out.push((label.clone(), click, b));
        }
    }
    out
}

/// One oracle demonstration: its screens and actions, or `None` if the oracle gave up.
fn demonstrate(
    env: &mut SimWorld,
    task: &TaskInstance,
) -> Result<Option<Vec<(Observation, Action)>>, DataError> {
    let sim = |e: crate::emulator::env::EmulatorError| DataError::Input {
        what: format!("oracle demonstration of {}#{}", task.template, task.index),
        detail: e.to_string(),
    };
    let mut oracle = OraclePolicy::new();
    oracle.begin(task).map_err(|e| DataError::Input {
        what: format!("oracle for {}", task.template),
        detail: e.to_string(),
    })?;
    // The template's own budget: a rollout capped at `--max-steps` records its instances with
    // the cap, which the oracle's demonstration of the whole task need not fit.
    let task = &TaskInstance {
        step_budget: task.step_budget.max(10 * task.complexity),
        ..task.clone()
    };
    let mut obs = env.reset(task).map_err(sim)?;
    let mut out = Vec::new();
    for _ in 0..task.step_budget {
        let Ok(action) = oracle.act(&obs) else {
            return Ok(None);
        };
        if oracle.failure().is_some() {
            return Ok(None);
        }
        let done = env.step(&action).map_err(sim)?.done;
        let terminal = action.is_terminal();
        out.push((obs, action));
        if terminal {
            return Ok(Some(out));
        }
        if done {
            return Ok(None);
        }
        obs = env.observe().map_err(sim)?;
    }
    Ok(None)
}

fn write_shot(out: &Path, rel: &str, obs: &Observation) -> Result<(), DataError> {
    let path = out.join(rel);
    crate::recorder::write_png(&path, &obs.screenshot).map_err(io_err("write screenshot", &path))
}

/// Draws D_ground from the oracle's demonstrations of `instances` (in a seeded order), writing
/// screenshots under `out/images/ground/`.
pub fn build(
    instances: &[TaskInstance],
    cfg: &GroundConfig,
    out: &Path,
) -> Result<Vec<Row>, DataError> {
    let grounding_quota = (cfg.size as f64 * cfg.grounding_share.clamp(0.0, 1.0)).round() as usize;
    let oracle_quota = cfg.size - grounding_quota;
    let mut order: Vec<&TaskInstance> = {
        let mut seen = BTreeSet::new();
        instances
            .iter()
            .filter(|t| seen.insert((t.template.clone(), t.seed)))
            .collect()
    };
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x06_70_0d);
    order.shuffle(&mut rng);
    let mut env = SimWorld::new(cfg.screen.clone());
    let (mut oracle_rows, mut grounding_rows) = (Vec::new(), Vec::new());
    for task in order {
        if oracle_rows.len() >= oracle_quota && grounding_rows.len() >= grounding_quota {
            break;
        }
        let Some(demo) = demonstrate(&mut env, task)? else {
            tracing::warn!(
                "{}#{}: the oracle gave up; no demonstration",
                task.template,
                task.index
            );
            continue;
        };
        let group = format!("ground/{}#{}", task.template, task.index);
        let take_demo = oracle_rows.len() + demo.len() <= oracle_quota;
        for (k, (obs, action)) in demo.iter().enumerate() {
            let image = format!("images/{}/{k:03}.png", safe(&group));
            let mut targets = grounding_targets(obs);
            targets.shuffle(&mut rng);
            targets.truncate(
                cfg.per_screen
                    .min(grounding_quota.saturating_sub(grounding_rows.len())),
            );
            if !take_demo && targets.is_empty() {
                continue;
            }
            write_shot(out, &image, obs)?;
            let row = |source,
                       group: String,
                       step,
                       instruction: String,
                       action: &Action,
                       target,
                       bbox| Row {
                id: format!("{group}/{step}"),
                source,
                group,
                step,
                instruction,
                image: image.clone(),
                action: serde_json::to_string(action).expect("actions serialise"),
                target,
                screen: Some(describe_screen(obs)),
                screen_text: crate::prompt::render::accessibility_text(obs),
                rules: Vec::new(),
                experiences: Vec::new(),
                bbox,
                template: task.template.clone(),
                seed: task.seed,
            };
            if take_demo {
                let label = target_label(obs, action);
                oracle_rows.push(row(
                    Source::Oracle,
                    group.clone(),
                    k as u32,
                    task.instruction.clone(),
                    action,
                    label,
                    None,
                ));
            }
            for (j, (label, click, b)) in targets.into_iter().enumerate() {
                let g = format!("{group}/{k:03}/tap{j}");
                let bbox = Some([b.left, b.top, b.right, b.bottom]);
                grounding_rows.push(row(
                    Source::Grounding,
                    g,
                    0,
                    format!("Tap '{label}'."),
                    &click,
                    Some(label),
                    bbox,
                ));
            }
        }
    }
    oracle_rows.extend(grounding_rows);
    Ok(oracle_rows)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::emulator::sim::apps::Realism;
    use crate::emulator::sim::tasks;

    /// A rollout capped at `--max-steps 2` records its instances with that budget; D_ground
    /// still demonstrates the whole task.
    #[test]
    fn a_capped_rollouts_instance_is_demonstrated_whole() {
        let mut task = tasks::suite(7, 1, &["settings.wifi".into()]).remove(0);
        task.step_budget = 2;
        let mut env = SimWorld::new(SimConfig {
            width: 360,
            height: 800,
            realism: Realism::none(),
        });
        let demo = demonstrate(&mut env, &task)
            .unwrap()
            .expect("the oracle finishes");
        assert!(demo.len() > 2, "{} steps", demo.len());
        assert!(demo.last().unwrap().1.is_terminal());
    }
}
