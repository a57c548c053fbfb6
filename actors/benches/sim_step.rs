//! SimWorld step and render cost at the default resolution (1080x2400).
//!
//! - `step_tree`: one oracle step with the UI tree only (compose + hit test + state change);
//! - `step_render`: the same step plus rendering the screenshot (what an observation costs);
//! - `render`: rendering alone, for one screen of each kind the oracle visits;
//! - `png_encode`: encoding that screenshot as PNG (what recording it costs);
//! - `hindsight/replay`: the Verifier's goal-shifting replay of every episode (a fresh
//!   SimWorld, the instance rebuilt, each action stepped and probed), and `hindsight/subgoals`,
//!   building the instance's sub-goals alone.
//!
//! Each bench replays a fixed set of oracle episodes (seeded) so the figures cover the whole
//! suite's screens rather than one.

use criterion::{criterion_group, criterion_main, BatchSize, Criterion, Throughput};
use sega_actors::action::Action;
use sega_actors::emulator::env::Env;
use sega_actors::emulator::sim::{tasks, SimConfig, SimWorld};
use sega_actors::inference::policy::{OraclePolicy, Policy};
use sega_actors::task::TaskInstance;
use sega_actors::verifier::hindsight;

const SUITE_SEED: u64 = 2026;

/// One instance of every template, and the oracle's actions on it.
fn episodes() -> Vec<(TaskInstance, Vec<Action>)> {
    let mut out = Vec::new();
    for task in tasks::suite(SUITE_SEED, 1, &[]) {
        let mut world = SimWorld::new(SimConfig::default());
        let mut oracle = OraclePolicy::new();
        let mut obs = world.reset(&task).expect("reset");
        oracle.begin(&task).expect("begin");
        let mut actions = Vec::new();
        loop {
            let a = oracle.act(&obs).expect("act");
            actions.push(a.clone());
            if world.step(&a).expect("step").done {
                break;
            }
            obs = world.observe().expect("observe");
        }
        out.push((task, actions));
    }
    out
}

fn bench(c: &mut Criterion) {
    let eps = episodes();
    let steps: usize = eps.iter().map(|(_, a)| a.len()).sum();
    let mut g = c.benchmark_group("simworld");
    g.sample_size(10);
    g.throughput(Throughput::Elements(steps as u64));
    g.bench_function("step_tree", |b| {
        let mut world = SimWorld::new(SimConfig::default());
        b.iter(|| {
            for (task, actions) in &eps {
                world.reset_without_render(task).expect("reset");
                for a in actions {
                    world.ui_tree().expect("tree");
                    world.step(a).expect("step");
                }
            }
        })
    });
    g.bench_function("step_render", |b| {
        let mut world = SimWorld::new(SimConfig::default());
        b.iter(|| {
            for (task, actions) in &eps {
                world.reset(task).expect("reset");
                for a in actions {
                    world.step(a).expect("step");
                    world.observe().expect("observe");
                }
            }
        })
    });
    g.finish();

    let mut g = c.benchmark_group("hindsight");
    g.sample_size(10);
    g.throughput(Throughput::Elements(steps as u64));
    let cfg = SimConfig::default();
    g.bench_function("replay", |b| {
        b.iter(|| {
            for (task, actions) in &eps {
                hindsight::replay(&cfg, task, actions).expect("replay");
            }
        })
    });
    g.bench_function("replay_one_world", |b| {
        let mut world = SimWorld::new(SimConfig::default());
        b.iter(|| {
            for (task, actions) in &eps {
                world.reset_without_render(task).expect("reset");
                world.probe().expect("probe");
                for a in actions {
                    world.step(a).expect("step");
                    world.probe().expect("probe");
                }
            }
        })
    });
    g.bench_function("step_and_tree", |b| {
        let mut world = SimWorld::new(SimConfig::default());
        b.iter(|| {
            for (task, actions) in &eps {
                world.reset_without_render(task).expect("reset");
                world.ui_tree().expect("tree");
                for a in actions {
                    world.step(a).expect("step");
                    world.ui_tree().expect("tree");
                }
            }
        })
    });
    g.bench_function("subgoals", |b| {
        b.iter(|| {
            for (task, _) in &eps {
                hindsight::subgoals(&cfg, task).expect("subgoals");
            }
        })
    });
    g.finish();

    let mut world = SimWorld::new(SimConfig::default());
    let (task, actions) = &eps[0];
    world.reset(task).expect("reset");
    world.step(&actions[0]).expect("step");
    let mut g = c.benchmark_group("screenshot");
    g.sample_size(20);
    g.bench_function("render", |b| b.iter(|| world.render().expect("render")));
    let img = world.render().expect("render");
    g.bench_function("png_encode", |b| {
        b.iter_batched(
            Vec::new,
            |mut buf| {
                img.write_to(&mut std::io::Cursor::new(&mut buf), image::ImageFormat::Png)
                    .expect("encode");
                buf
            },
            BatchSize::SmallInput,
        )
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
