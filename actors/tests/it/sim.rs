//! SimWorld end to end: the oracle solves every template, the random floor does not, checks
//! and sub-goals are honest, rendering is deterministic and matches the UI tree.

use std::collections::BTreeMap;

use sega_actors::action::Action;
use sega_actors::emulator::env::{Env, TaskJudge};
use sega_actors::emulator::episode::{run_episode, StepHook};
use sega_actors::emulator::sim::apps::Realism;
use sega_actors::emulator::sim::tasks;
use sega_actors::emulator::sim::{SimConfig, SimWorld};
use sega_actors::inference::policy::{OraclePolicy, Policy, RandomPolicy};
use sega_actors::observation::Observation;
use sega_actors::task::{StateProbe, TaskInstance};
use sega_actors::trajectory::{Outcome, Step};

/// Instances per template in the oracle test (>= 400 in all across the suite).
fn per_template() -> u32 {
    let n = tasks::all().len() as u32;
    400_u32.div_ceil(n.max(1)).max(1)
}

fn filters() -> Vec<String> {
    std::env::var("SIM_TASKS")
        .map(|s| s.split(',').map(str::to_string).collect())
        .unwrap_or_default()
}

/// Records the first step at which each sub-goal held.
struct SubgoalHook<'a> {
    before: Option<StateProbe>,
    goals: &'a [tasks::SubGoal],
    reached: BTreeMap<String, u32>,
}

impl StepHook for SubgoalHook<'_> {
    fn on_step(&mut self, step: &mut Step, _obs: &Observation, after: Option<&StateProbe>) {
        let after = after.expect("a hook that reads probes gets one after every step");
        let Some(before) = &self.before else { return };
        for g in self.goals {
            if !self.reached.contains_key(&g.name) && (g.check)(before, after) {
                self.reached.insert(g.name.clone(), step.index);
            }
        }
    }
}

fn oracle_run(
    world: &mut SimWorld,
    task: &TaskInstance,
) -> (
    sega_actors::trajectory::EpisodeRecord,
    Vec<String>,
    Option<String>,
) {
    let (_, sim) = SimWorld::build_world(world.config(), task).unwrap();
    // The initial probe, for sub-goal checks.
    world.reset(task).unwrap();
    let before = world.probe().unwrap();
    for g in &sim.subgoals {
        assert!(
            !(g.check)(&before, &before),
            "{} instance {}: sub-goal {} holds on the initial state",
            task.template,
            task.index,
            g.name
        );
    }
    let mut hook = SubgoalHook {
        before: Some(before),
        goals: &sim.subgoals,
        reached: BTreeMap::new(),
    };
    let mut oracle = OraclePolicy::new();
    let rec = run_episode(world, &mut oracle, task, 0, &mut hook).unwrap();
    let missing = sim
        .subgoals
        .iter()
        .filter(|g| !hook.reached.contains_key(&g.name))
        .map(|g| g.name.clone())
        .collect();
    (rec, missing, oracle.failure().map(str::to_string))
}

#[test]
fn oracle_solves_every_template() {
    let suite = tasks::suite(2026, per_template(), &filters());
    assert!(
        !filters().is_empty() || suite.len() >= 400,
        "{} instances",
        suite.len()
    );
    let mut world = SimWorld::new(SimConfig::default());
    let mut failures = Vec::new();
    for task in &suite {
        let (rec, missing, why) = oracle_run(&mut world, task);
        if rec.outcome != Outcome::Success || !missing.is_empty() {
            failures.push(format!(
                "{}#{} ({:?}, {} steps of {}, parts {:?}, sub-goals missed {:?}, oracle: {:?}): {}\n   actions: {}",
                task.template,
                task.index,
                rec.outcome,
                rec.steps.len(),
                task.step_budget,
                rec.parts,
                missing,
                why,
                task.instruction,
                rec.steps.iter().map(|s| s.action.describe()).collect::<Vec<_>>().join(" "),
            ));
        }
    }
    assert!(
        failures.is_empty(),
        "{} of {} failed:\n{}",
        failures.len(),
        suite.len(),
        failures.join("\n")
    );
}

#[test]
fn random_policy_is_the_floor() {
    let suite = tasks::suite(99, 10, &filters());
    let mut world = SimWorld::new(SimConfig::default());
    let mut random = RandomPolicy::new(5);
    let mut successes = 0;
    for task in &suite {
        let rec = run_episode(&mut world, &mut random, task, 0, &mut ()).unwrap();
        if rec.outcome == Outcome::Success {
            successes += 1;
        }
    }
    let rate = successes as f64 / suite.len() as f64;
    assert!(
        rate < 0.02,
        "random succeeded on {successes} of {}",
        suite.len()
    );
}

#[test]
fn no_check_passes_on_the_initial_state() {
    let suite = tasks::suite(4242, 5, &filters());
    let mut world = SimWorld::new(SimConfig::default());
    for task in &suite {
        world.reset(task).unwrap();
        let p = world.probe().unwrap();
        for answer in [None, Some(""), Some("0")] {
            let v = world.judge(task, &p, &p, answer).unwrap();
            assert!(
                !v.passed(),
                "{}#{} passes on its initial state with answer {answer:?}",
                task.template,
                task.index
            );
        }
    }
}

#[test]
fn same_seed_same_pixels() {
    let suite = tasks::suite(11, 1, &filters());
    for task in suite.iter().step_by(7).take(6) {
        let mut shots = Vec::new();
        for _ in 0..2 {
            let mut world = SimWorld::new(SimConfig::default());
            let mut oracle = OraclePolicy::new();
            let mut obs = world.reset(task).unwrap();
            oracle.begin(task).unwrap();
            let mut run = vec![obs.screenshot.as_raw().clone()];
            for _ in 0..6 {
                let a = oracle.act(&obs).unwrap();
                if world.step(&a).unwrap().done {
                    break;
                }
                obs = world.observe().unwrap();
                run.push(obs.screenshot.as_raw().clone());
            }
            shots.push(run);
        }
        assert_eq!(shots[0], shots[1], "{}", task.template);
    }
    // A different seed of the same template looks different (jitter, content).
    let a = tasks::instance(tasks::all()[0], 1, 0);
    let b = tasks::instance(tasks::all()[0], 1, 1);
    let mut w = SimWorld::new(SimConfig::default());
    let sa = w.reset(&a).unwrap().screenshot;
    let sb = w.reset(&b).unwrap().screenshot;
    assert_ne!(sa.as_raw(), sb.as_raw());
}

#[test]
fn tame_realism_is_available() {
    let task = tasks::suite(3, 1, &filters()).remove(0);
    let mut world = SimWorld::new(SimConfig {
        realism: Realism::none(),
        ..SimConfig::default()
    });
    let mut oracle = OraclePolicy::new();
    let rec = run_episode(&mut world, &mut oracle, &task, 0, &mut ()).unwrap();
    assert_eq!(rec.outcome, Outcome::Success);
    assert!(
        rec.steps.iter().all(|s| s.action != Action::Wait),
        "no waits on a tame phone"
    );
}

/// Every clickable element lies on screen, and its text (or icon) is drawn inside its bounds:
/// removing that draw command changes pixels there.
#[test]
fn ui_tree_matches_what_is_drawn() {
    use sega_actors::emulator::sim::render::{DrawCmd, Painter};
    let suite = tasks::suite(77, 1, &filters());
    let cfg = SimConfig::default();
    let mut painter = Painter::new();
    let mut checked = 0;
    for task in &suite {
        let mut world = SimWorld::new(cfg.clone());
        let mut oracle = OraclePolicy::new();
        let mut obs = world.reset(task).unwrap();
        oracle.begin(task).unwrap();
        for step in 0..task.step_budget {
            if step % 2 == 0 {
                let screen = world.screen().unwrap();
                let full = painter.render(cfg.width, cfg.height, screen.background, &screen.cmds);
                assert_eq!(
                    full.as_raw(),
                    obs.screenshot.as_raw(),
                    "observation is the rendered screen"
                );
                for w in screen.widgets.iter().filter(|w| w.element.clickable) {
                    let e = &w.element;
                    let b = e.bounds;
                    assert!(
                        b.left >= 0
                            && b.top >= 0
                            && b.right <= cfg.width as i32
                            && b.bottom <= cfg.height as i32
                            && !b.is_empty(),
                        "{}: {:?} {:?} off screen",
                        task.template,
                        e.label(),
                        b
                    );
                    let inside = |x: f32, y: f32| b.contains(x as i32, y as i32);
                    let label = if e.text.is_empty() {
                        &e.content_desc
                    } else {
                        &e.text
                    };
                    let idx = screen.cmds.iter().rposition(|c| match c {
                        DrawCmd::Text { x, y, text, .. } => text == label && inside(*x, *y),
                        DrawCmd::Icon { rect, .. } | DrawCmd::Fill { rect, .. } => {
                            e.text.is_empty() && inside(rect.x, rect.y)
                        }
                        DrawCmd::Circle { cx, cy, .. } => e.text.is_empty() && inside(*cx, *cy),
                        _ => false,
                    });
                    let Some(idx) = idx else {
                        panic!(
                            "{} step {step}: clickable {:?} ({}) has no text or icon drawn in {:?}",
                            task.template, label, e.resource_id, b
                        );
                    };
                    let mut without = screen.cmds.clone();
                    without.remove(idx);
                    let img = painter.render(cfg.width, cfg.height, screen.background, &without);
                    // Compare row by row (slice equality is a memcmp, fast in debug builds too).
                    let mut diff_in = 0;
                    let stride = cfg.width as usize * 4;
                    let rows = full
                        .as_raw()
                        .chunks(stride)
                        .zip(img.as_raw().chunks(stride));
                    for (y, (ra, rb)) in rows.enumerate() {
                        if ra == rb {
                            continue;
                        }
                        for (x, (pa, pb)) in ra.chunks(4).zip(rb.chunks(4)).enumerate() {
                            if pa != pb {
                                assert!(
                                    b.contains(x as i32, y as i32),
                                    "{}: {:?} draws outside its bounds",
                                    task.template,
                                    label
                                );
                                diff_in += 1;
                            }
                        }
                    }
                    assert!(diff_in > 0, "{}: {:?} is not visible", task.template, label);
                    checked += 1;
                }
            }
            let a = oracle.act(&obs).unwrap();
            if world.step(&a).unwrap().done {
                break;
            }
            obs = world.observe().unwrap();
        }
    }
    assert!(checked > 50, "checked {checked} elements");
}

#[test]
fn a_dropped_screenshot_is_drawn_over_and_a_held_one_never_is() {
    let task = tasks::suite(5, 1, &["settings".to_string()])[0].clone();
    let mut world = SimWorld::new(SimConfig {
        width: 270,
        height: 600,
        ..SimConfig::default()
    });
    let a = world.reset(&task).unwrap().screenshot;
    let b = world.observe().unwrap().screenshot;
    assert_ne!(
        a.as_ptr(),
        b.as_ptr(),
        "a held screenshot's pixels were reused"
    );
    let b_pixels = (*b).clone();
    // Dropped: its allocation is reused, and the frame is the same screen's pixels.
    let a_ptr = a.as_ptr();
    drop(a);
    // Without reuse, the allocator would hand the freed pixels to this block, not the frame.
    let block = vec![1u8; 270 * 600 * 4];
    let c = world.observe().unwrap();
    assert_ne!(block.as_ptr(), a_ptr);
    assert!(
        std::ptr::eq(c.screenshot.as_ptr(), a_ptr),
        "the free buffer was not reused"
    );
    assert_eq!(*c.screenshot, b_pixels, "same screen, same pixels");
    // After a step, with every earlier frame still held, nothing is drawn over.
    let mut oracle = OraclePolicy::new();
    oracle.begin(&task).unwrap();
    world.step(&oracle.act(&c).unwrap()).unwrap();
    let c_pixels = (*c.screenshot).clone();
    let d = world.observe().unwrap().screenshot;
    assert!(d.as_ptr() != c.screenshot.as_ptr() && d.as_ptr() != b.as_ptr());
    assert_eq!(*c.screenshot, c_pixels);
    assert_eq!(*b, b_pixels);
    assert_ne!(*d, c_pixels, "the step changed the screen");
}
