//! The online suite: SimWorld task instances on held-out seeds, played through the rollout
//! runtime, with success reported by task family and by horizon (the oracle's step count:
//! short 1–7, medium 8–15, long 16+, as the paper's dataset table splits trajectories).
//!
//! Held-out, provably. A training instance's seed is `instance_seed(s, t, i) = g(g(s ^ h(t)) ^
//! i)` for a suite seed `s`, template hash `h(t)` and index `i < 2^32`, where `g` (SplitMix64's
//! finaliser) is a bijection. So for any seed `x` and suite seed `s`, `i = g⁻¹(x) ^ g(s ^ h(t))`
//! is the only index that could produce it, and `x` is a training instance of `s` exactly when
//! that `i` fits in 32 bits ([`training_index`]). The held-out suite draws candidates from its
//! own suite-seed namespace ([`HELDOUT_NAMESPACE`], top bit set; rollouts default to small
//! seeds) and drops every candidate that is a training instance of any excluded suite seed
//! (by default all of `0..=65535`, plus the seeds of the run directories given), whatever
//! `per_template` those rollouts used. It also drops any seed recorded in those runs' episodes.

use std::collections::{BTreeMap, HashSet};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde::{Deserialize, Serialize};

use crate::emulator::env::Env;
use crate::emulator::sim::{tasks, SimConfig, SimWorld};
use crate::inference::policy::{OraclePolicy, Policy};
use crate::observation::Observation;
use crate::rollout::{self, PolicyFactory, RolloutConfig, SimFactory};
use crate::task::{splitmix64, TaskInstance};
use crate::trajectory::{read_episodes, Outcome, RunDir};
use crate::verifier::hindsight::subgoals;

use super::EvalError;

/// The held-out suite seeds are `HELDOUT_NAMESPACE ^ seed`.
pub const HELDOUT_NAMESPACE: u64 = 0xE7A1_5EED_0000_0000 | (1 << 63);
/// Suite seeds whose instances are always excluded (every seed a rollout uses by hand).
pub const DEFAULT_EXCLUDED_SUITE_SEEDS: std::ops::RangeInclusive<u64> = 0..=65_535;

/// The inverse of [`splitmix64`].
pub fn unsplitmix64(mut x: u64) -> u64 {
    const INV_M2: u64 = mod_inverse(0x94d0_49bb_1331_11eb);
    const INV_M1: u64 = mod_inverse(0xbf58_476d_1ce4_e5b9);
    x = unxorshift(x, 31);
    x = x.wrapping_mul(INV_M2);
    x = unxorshift(x, 27);
    x = x.wrapping_mul(INV_M1);
    x = unxorshift(x, 30);
    x.wrapping_sub(0x9e37_79b9_7f4a_7c15)
}

/// The multiplicative inverse of an odd `a` modulo 2^64 (Newton's iteration doubles the
/// correct bits each round: 5 rounds from 3 bits reach 96).
const fn mod_inverse(a: u64) -> u64 {
    let mut x = a;
    let mut i = 0;
    while i < 5 {
        x = x.wrapping_mul(2u64.wrapping_sub(a.wrapping_mul(x)));
        i += 1;
    }
    x
}

fn unxorshift(y: u64, s: u32) -> u64 {
    let mut x = y;
    let mut k = s;
    while k < 64 {
        x = y ^ (x >> s);
        k += s;
    }
    x
}

/// FNV-1a of the template name, as [`crate::task::instance_seed`] hashes it.
fn template_hash(template: &str) -> u64 {
    template.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

/// The index `i` with `instance_seed(suite_seed, template, i) == seed`, if there is one.
pub fn training_index(seed: u64, template: &str, suite_seed: u64) -> Option<u32> {
    let i = unsplitmix64(seed) ^ splitmix64(suite_seed ^ template_hash(template));
    u32::try_from(i).ok()
}

/// What the held-out suite must stay clear of.
#[derive(Clone, Debug, Default)]
pub struct Exclusions {
    pub suite_seeds: Vec<std::ops::RangeInclusive<u64>>,
    /// Instance seeds seen in training runs.
    pub seeds: HashSet<u64>,
}

impl Exclusions {
    pub fn standard() -> Exclusions {
        Exclusions {
            suite_seeds: vec![DEFAULT_EXCLUDED_SUITE_SEEDS],
            seeds: HashSet::new(),
        }
    }

    /// Adds a run directory's suite seed (its manifest) and every instance seed it recorded.
    pub fn add_run(&mut self, dir: &Path) -> Result<(), EvalError> {
        let run = RunDir::new(dir);
        let path = run.manifest();
        let doc = super::read_json(&path)?;
        let seed = doc["settings"]["seed"]
            .as_u64()
            .ok_or_else(|| EvalError::field(&path, "settings: seed", "missing or not a u64"))?;
        self.suite_seeds.push(seed..=seed);
        let log = read_episodes(&run.episodes())
            .map_err(|e| EvalError::Online(format!("{}: {e}", run.episodes().display())))?;
        self.seeds.extend(log.records.iter().map(|r| r.task.seed));
        Ok(())
    }

    /// Whether an instance may have been played for training.
    pub fn excludes(&self, t: &TaskInstance) -> bool {
        self.seeds.contains(&t.seed)
            || self
                .suite_seeds
                .iter()
                .flat_map(|r| r.clone())
                .any(|s| training_index(t.seed, &t.template, s).is_some())
    }
}

/// `per_template` held-out instances of each matching template, and how many candidates were
/// dropped as possible training instances.
pub fn heldout_suite(
    seed: u64,
    per_template: u32,
    filters: &[String],
    exclude: &Exclusions,
) -> (Vec<TaskInstance>, u64) {
    let suite_seed = HELDOUT_NAMESPACE ^ seed;
    let mut out = Vec::new();
    let mut dropped = 0;
    for t in tasks::all() {
        if !filters.is_empty() && !filters.iter().any(|f| t.name.starts_with(f.as_str())) {
            continue;
        }
        let mut kept = 0;
        let mut i = 0u32;
        // A bounded search: an exclusion that covers this suite's own seed cannot loop forever.
        let tries = per_template.saturating_mul(64).max(64);
        while kept < per_template && i < tries {
            let inst = tasks::instance(t, suite_seed, i);
            i += 1;
            if exclude.excludes(&inst) {
                dropped += 1;
                continue;
            }
            out.push(inst);
            kept += 1;
        }
    }
    (out, dropped)
}

/// The paper's horizon buckets.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Horizon {
    Short,
    Medium,
    Long,
    /// The oracle could not finish the instance, so its length is unknown.
    Unknown,
}

impl Horizon {
    pub fn of(steps: Option<u32>) -> Horizon {
        match steps {
            Some(0..=7) => Horizon::Short,
            Some(8..=15) => Horizon::Medium,
            Some(_) => Horizon::Long,
            None => Horizon::Unknown,
        }
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Horizon::Short => "short (1-7)",
            Horizon::Medium => "medium (8-15)",
            Horizon::Long => "long (16+)",
            Horizon::Unknown => "unknown",
        }
    }
}

/// The oracle's step count on an instance (actions up to and including `complete`), played on
/// the UI tree alone; `None` if it gives up or runs out of budget.
pub fn oracle_steps(sim: &SimConfig, task: &TaskInstance) -> Result<Option<u32>, EvalError> {
    let mut world = SimWorld::new(sim.clone());
    world.reset_without_render(task)?;
    let blank = Arc::new(image::RgbaImage::new(sim.width, sim.height));
    let mut oracle = OraclePolicy::new();
    oracle.begin(task)?;
    for n in 1..=task.step_budget {
        let obs = Observation {
            screenshot: blank.clone(),
            ui: Some(Arc::new(world.ui_tree()?)),
            foreground: None,
            time_ms: 0,
        };
        let action = oracle.act(&obs)?;
        if matches!(action, crate::action::Action::Impossible) {
            return Ok(None);
        }
        let done = world.step(&action)?.done;
        if matches!(action, crate::action::Action::Complete { .. }) {
            return Ok(Some(n));
        }
        if done {
            return Ok(None);
        }
    }
    Ok(None)
}

/// Successes out of episodes.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Rate {
    pub episodes: u64,
    pub success: u64,
}

impl Rate {
    fn add(&mut self, ok: bool) {
        self.add_n(1, u64::from(ok));
    }

    fn add_n(&mut self, n: u64, ok: u64) {
        self.episodes += n;
        self.success += ok;
    }

    pub fn percent(&self) -> Option<f64> {
        (self.episodes > 0).then(|| 100.0 * self.success as f64 / self.episodes as f64)
    }
}

/// The online suite's results.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct OnlineReport {
    pub policy: String,
    pub suite_seed: u64,
    pub instances: usize,
    /// Candidates dropped because a training run could have played them.
    pub dropped_as_training: u64,
    pub total: Rate,
    pub by_family: BTreeMap<String, Rate>,
    pub by_horizon: BTreeMap<Horizon, Rate>,
    /// Sub-goals reached (as the Verifier recorded them) out of the sub-goals of the
    /// instances played: `episodes` counts sub-goals here, not episodes.
    #[serde(default)]
    pub subgoals: Rate,
    pub run_dir: PathBuf,
}

impl OnlineReport {
    pub fn table(&self) -> String {
        let cell = |r: &Rate| {
            r.percent().map_or("-".to_string(), |p| {
                format!("{p:.1}% ({}/{})", r.success, r.episodes)
            })
        };
        let mut out = format!(
            "SimWorld online suite, policy {}: {} held-out instances (suite seed {:#x}; {} candidates dropped as possible training instances)\n",
            self.policy, self.instances, self.suite_seed, self.dropped_as_training
        );
        out.push_str(&format!("{:<16} {}\n", "family", "success"));
        for (f, r) in &self.by_family {
            out.push_str(&format!("{f:<16} {}\n", cell(r)));
        }
        out.push_str(&format!("{:<16} {}\n", "horizon", "success"));
        for (h, r) in &self.by_horizon {
            out.push_str(&format!("{:<16} {}\n", h.as_str(), cell(r)));
        }
        out.push_str(&format!("{:<16} {}\n", "all", cell(&self.total)));
        out.push_str(&format!("{:<16} {}\n", "sub-goals", cell(&self.subgoals)));
        out
    }

    /// Writes `online.json` and `online.csv` (one row per family and per horizon) under `dir`.
    pub fn write(&self, dir: &Path) -> Result<Vec<PathBuf>, EvalError> {
        std::fs::create_dir_all(dir).map_err(EvalError::io("create directory", dir))?;
        let out = |e: &dyn std::fmt::Display| EvalError::Output(e.to_string());
        let json = dir.join("online.json");
        let body = serde_json::to_vec_pretty(self).map_err(|e| out(&e))?;
        std::fs::write(&json, body).map_err(EvalError::io("write", &json))?;
        let csv_path = dir.join("online.csv");
        let mut w = csv::Writer::from_path(&csv_path).map_err(|e| out(&e))?;
        w.write_record(["split", "name", "episodes", "success", "rate"])
            .map_err(|e| out(&e))?;
        let rows = self
            .by_family
            .iter()
            .map(|(k, r)| ("family", k.clone(), r))
            .chain(
                self.by_horizon
                    .iter()
                    .map(|(h, r)| ("horizon", h.as_str().to_string(), r)),
            )
            .chain(std::iter::once(("all", "all".to_string(), &self.total)))
            .chain(std::iter::once((
                "subgoals",
                "all".to_string(),
                &self.subgoals,
            )));
        for (split, name, r) in rows {
            let rate = r.percent().map_or(String::new(), |p| format!("{p:.2}"));
            w.write_record([
                split,
                &name,
                &r.episodes.to_string(),
                &r.success.to_string(),
                &rate,
            ])
            .map_err(|e| out(&e))?;
        }
        w.flush().map_err(|e| out(&e))?;
        Ok(vec![json, csv_path])
    }
}

/// How to run the suite.
pub struct OnlineConfig {
    pub sim: SimConfig,
    pub tasks: Vec<TaskInstance>,
    pub suite_seed: u64,
    pub dropped_as_training: u64,
    pub workers: usize,
    pub policy: Arc<dyn PolicyFactory>,
    /// The rollout's run directory (must not hold episodes yet).
    pub run_dir: PathBuf,
}

/// Plays the suite through the rollout runtime and tallies the recorded episodes. Oracle
/// horizons are computed on a blocking thread, never on the executor.
pub async fn run(cfg: OnlineConfig) -> Result<OnlineReport, EvalError> {
    if RunDir::new(&cfg.run_dir).episodes().exists() {
        return Err(EvalError::Online(format!(
            "{} already holds episodes; pick another --out",
            cfg.run_dir.display()
        )));
    }
    let (sim, tasks) = (cfg.sim.clone(), cfg.tasks.clone());
    let horizons = tokio::task::spawn_blocking(move || {
        tasks
            .iter()
            .map(|t| {
                let goals = subgoals(&sim, t)?;
                Ok((
                    (t.template.clone(), t.seed),
                    (oracle_steps(&sim, t)?, goals.len() as u64),
                ))
            })
            .collect::<Result<BTreeMap<_, _>, EvalError>>()
    })
    .await
    .map_err(|e| EvalError::Online(format!("measuring horizons: {e}")))??;
    let policy_name = cfg.policy.name().to_string();
    let handle = rollout::start(RolloutConfig {
        memory: None,
        run_dir: cfg.run_dir.clone(),
        tasks: cfg.tasks.clone(),
        group_size: 1,
        workers: cfg.workers,
        screenshots: false,
        env: Arc::new(SimFactory {
            sim: cfg.sim.clone(),
            chaos: Default::default(),
            step_delay: std::time::Duration::ZERO,
        }),
        policy: cfg.policy,
        timeouts: Default::default(),
        restart: Default::default(),
        learner: None,
    })
    .await
    .map_err(|e| EvalError::Online(e.to_string()))?;
    handle
        .wait()
        .await
        .map_err(|e| EvalError::Online(e.to_string()))?;
    let run = RunDir::new(&cfg.run_dir);
    let log = read_episodes(&run.episodes())
        .map_err(|e| EvalError::Online(format!("{}: {e}", run.episodes().display())))?;
    let mut report = OnlineReport {
        policy: policy_name,
        suite_seed: cfg.suite_seed,
        instances: cfg.tasks.len(),
        dropped_as_training: cfg.dropped_as_training,
        run_dir: cfg.run_dir,
        ..OnlineReport::default()
    };
    for r in &log.records {
        let ok = r.outcome == Outcome::Success;
        report.total.add(ok);
        report
            .by_family
            .entry(r.task.family.clone())
            .or_default()
            .add(ok);
        let (steps, goals) = horizons
            .get(&(r.task.template.clone(), r.task.seed))
            .copied()
            .unwrap_or((None, 0));
        report.subgoals.add_n(goals, r.subgoals.len() as u64);
        report
            .by_horizon
            .entry(Horizon::of(steps))
            .or_default()
            .add(ok);
    }
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::task::instance_seed;

    #[test]
    fn unsplitmix_inverts_splitmix() {
        for x in [0u64, 1, 42, u64::MAX, 0x1234_5678_9abc_def0] {
            assert_eq!(unsplitmix64(splitmix64(x)), x);
            assert_eq!(splitmix64(unsplitmix64(x)), x);
        }
    }

    #[test]
    fn training_index_recovers_every_training_instance() {
        for s in [0u64, 1, 7, 65_535, 1 << 40] {
            for t in ["contacts.add", "settings.wifi"] {
                for i in [0u32, 1, 5, 999, u32::MAX] {
                    assert_eq!(training_index(instance_seed(s, t, i), t, s), Some(i));
                }
                // Another template's seed is not this template's instance.
                let other = instance_seed(s, "notes.create", 3);
                assert_eq!(training_index(other, t, s), None);
            }
        }
    }

    #[test]
    fn horizons_follow_the_paper_split() {
        assert_eq!(Horizon::of(Some(1)), Horizon::Short);
        assert_eq!(Horizon::of(Some(7)), Horizon::Short);
        assert_eq!(Horizon::of(Some(8)), Horizon::Medium);
        assert_eq!(Horizon::of(Some(15)), Horizon::Medium);
        assert_eq!(Horizon::of(Some(16)), Horizon::Long);
        assert_eq!(Horizon::of(None), Horizon::Unknown);
    }
}
