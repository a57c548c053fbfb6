//! `segactl rollout`: plays task instances on SimWorld with a policy and records every episode
//! in a run directory (`manifest.json`, `episodes.jsonl` appended and fsynced per episode,
//! `shots/<episode>/<step>.png`).
//!
//! This runs on the plain-threads runner (`sega_actors::baseline`) until the supervised actor
//! runtime lands: each worker thread owns one SimWorld device and one policy.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Instant, SystemTime, UNIX_EPOCH};

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use sega_actors::baseline::{self, Assignment, Report, WorkerFactory};
use sega_actors::emulator::episode::StepHook;
use sega_actors::emulator::sim::{tasks, SimConfig, SimWorld};
use sega_actors::inference::policy::{OraclePolicy, Policy, RandomPolicy};
use sega_actors::observation::Observation;
use sega_actors::task::StateProbe;
use sega_actors::trajectory::{append_episode, Outcome, RunDir, Step};

use crate::cli::{PolicyKind, RolloutArgs};

struct Factory {
    cfg: SimConfig,
    policy: PolicyKind,
    seed: u64,
    shots: Option<PathBuf>,
}

/// Saves each step's screenshot under the run directory.
struct ShotHook {
    root: PathBuf,
    episode: String,
}

impl StepHook for ShotHook {
    fn begin(&mut self, episode_id: &str) {
        self.episode = episode_id.to_string();
    }

    fn on_step(&mut self, step: &mut Step, obs: &Observation, _after: &StateProbe) {
        let rel = RunDir::shot_relative(&self.episode, step.index);
        let path = self.root.join(&rel);
        if let Some(dir) = path.parent() {
            if let Err(e) = std::fs::create_dir_all(dir) {
                tracing::warn!("cannot create {}: {e}", dir.display());
                return;
            }
        }
        match obs.screenshot.save(&path) {
            Ok(()) => step.screenshot = Some(rel),
            Err(e) => tracing::warn!("cannot write {}: {e}", path.display()),
        }
    }
}

impl WorkerFactory for Factory {
    type Env = SimWorld;

    fn env(&self, _worker: usize) -> SimWorld {
        SimWorld::new(self.cfg.clone())
    }

    fn policy(&self, worker: usize) -> Box<dyn Policy> {
        match self.policy {
            PolicyKind::Oracle => Box::new(OraclePolicy::new()),
            PolicyKind::Random => Box::new(RandomPolicy::new(self.seed ^ worker as u64)),
        }
    }

    fn hook(&self, _worker: usize) -> Box<dyn StepHook + Send> {
        match &self.shots {
            Some(root) => Box::new(ShotHook {
                root: root.clone(),
                episode: String::new(),
            }),
            None => Box::new(()),
        }
    }
}

pub fn run(args: RolloutArgs) -> anyhow::Result<()> {
    anyhow::ensure!(args.workers >= 1, "--workers must be at least 1");
    anyhow::ensure!(args.group_size >= 1, "--group-size must be at least 1");
    let cfg = super::sim_config(&args.sim)?;
    let suite = tasks::suite(args.seed, args.per_template, &args.tasks);
    anyhow::ensure!(
        !suite.is_empty(),
        "no task template matches {:?}; `segactl sim tasks` lists them",
        args.tasks
    );
    let run_id = args.run_id.clone().unwrap_or_else(|| {
        let secs = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map_or(0, |d| d.as_secs());
        format!("run-{secs}")
    });
    let run = RunDir::new(args.out.join(&run_id));
    anyhow::ensure!(
        !run.episodes().exists(),
        "run directory {} already holds episodes; pick another --run-id",
        run.root.display()
    );
    run.create()
        .with_context(|| format!("cannot use output directory {}", args.out.display()))?;
    let assignments: Vec<Assignment> = suite
        .iter()
        .flat_map(|t| {
            (0..args.group_size).map(move |replica| Assignment {
                task: t.clone(),
                replica,
            })
        })
        .collect();
    let manifest = serde_json::json!({
        "run_id": run_id,
        "segactl_version": env!("CARGO_PKG_VERSION"),
        "runner": "threads",
        "env": "simworld",
        "policy": match args.policy { PolicyKind::Oracle => "oracle", PolicyKind::Random => "random" },
        "policy_version": 0,
        "workers": args.workers,
        "suite_seed": args.seed,
        "per_template": args.per_template,
        "group_size": args.group_size,
        "tasks": args.tasks,
        "episodes_planned": assignments.len(),
        "sim": {
            "width": cfg.width,
            "height": cfg.height,
            "realism": format!("{:?}", args.sim.realism).to_lowercase(),
        },
    });
    std::fs::write(run.manifest(), serde_json::to_vec_pretty(&manifest)?)
        .with_context(|| format!("writing {}", run.manifest().display()))?;
    if args.policy == PolicyKind::Oracle {
        eprintln!("policy: oracle (the scripted SimWorld expert; no trained checkpoint ships yet)");
    }

    let total = assignments.len() as u64;
    let bar = if args.quiet {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(total)
    };
    bar.set_style(
        ProgressStyle::with_template(
            "{bar:30} {pos}/{len} episodes  {per_sec}  {msg}  [{elapsed_precise}]",
        )
        .expect("a valid progress template"),
    );
    let factory = Arc::new(Factory {
        cfg,
        policy: args.policy,
        seed: args.seed,
        shots: (!args.no_screenshots).then(|| run.root.clone()),
    });
    let started = Instant::now();
    let rx = baseline::run(factory, assignments, args.workers);
    let mut by_outcome: BTreeMap<&'static str, u64> = BTreeMap::new();
    let mut by_family: BTreeMap<String, (u64, u64)> = BTreeMap::new();
    let (mut done, mut successes, mut steps, mut errors) = (0u64, 0u64, 0u64, 0u64);
    for report in rx {
        match report {
            Report::Done(rec) => {
                append_episode(&run.episodes(), &rec)?;
                done += 1;
                steps += rec.steps.len() as u64;
                *by_outcome.entry(rec.outcome.as_str()).or_default() += 1;
                let fam = by_family.entry(rec.task.family.clone()).or_default();
                fam.1 += 1;
                if rec.outcome == Outcome::Success {
                    successes += 1;
                    fam.0 += 1;
                }
            }
            Report::Failed { assignment, error } => {
                errors += 1;
                tracing::error!(
                    "episode {}#{}/{} failed: {error}",
                    assignment.task.template,
                    assignment.task.index,
                    assignment.replica
                );
            }
        }
        bar.inc(1);
        bar.set_message(format!(
            "success {:.1}%",
            100.0 * successes as f64 / done.max(1) as f64
        ));
    }
    bar.finish_and_clear();
    let secs = started.elapsed().as_secs_f64();
    println!("run {} -> {}", run_id, run.root.display());
    println!(
        "{done} episodes, {steps} steps in {secs:.1} s ({:.1} episodes/s, {:.1} steps/s), {errors} errors",
        done as f64 / secs.max(1e-9),
        steps as f64 / secs.max(1e-9)
    );
    println!(
        "\n{:<12} {:>9} {:>9} {:>8}",
        "family", "episodes", "success", "rate"
    );
    for (fam, (ok, n)) in &by_family {
        println!(
            "{fam:<12} {n:>9} {ok:>9} {:>7.1}%",
            100.0 * *ok as f64 / (*n).max(1) as f64
        );
    }
    println!(
        "{:<12} {:>9} {:>9} {:>7.1}%",
        "all",
        done,
        successes,
        100.0 * successes as f64 / done.max(1) as f64
    );
    let outcomes: Vec<String> = by_outcome.iter().map(|(k, v)| format!("{k} {v}")).collect();
    println!("outcomes: {}", outcomes.join(", "));
    anyhow::ensure!(errors == 0, "{errors} episodes failed (see the log)");
    Ok(())
}
