//! D_evolve: the successful episodes of run directories plus their D_GS relabels.
//!
//! Input is checked, not trusted: a torn or unparsable line, a step whose screenshot is
//! missing, or an episode of another suite (its template unknown to SimWorld, or its seed not
//! the one the suite seed derives) is an error naming the file and line — or, with
//! `skip_bad`, a skip counted by reason in the card. Trajectories are deduplicated by
//! (instance, instruction, action path): G replicas of a GRPO group that took the same path
//! count once, while a relabel and its episode differ in instruction and both stay.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::{Path, PathBuf};

use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::de::DeserializeOwned;

use super::{io_err, safe, DataError, Row, Source};
use crate::action::Action;
use crate::emulator::sim::tasks;
use crate::task::{instance_seed, TaskInstance};
use crate::trajectory::{EpisodeRecord, Outcome, RunDir, Step};
use crate::verifier::hindsight::Relabel;

/// How D_evolve is drawn.
#[derive(Clone, Debug, PartialEq)]
pub struct EvolveConfig {
    /// Rows at most (whole trajectories only).
    pub size: usize,
    /// Include D_GS relabels.
    pub include_gs: bool,
    /// Skip bad input (counted) instead of failing.
    pub skip_bad: bool,
    pub seed: u64,
}

/// One run directory's usable content.
#[derive(Debug, Default)]
pub struct RunInput {
    pub name: String,
    pub root: PathBuf,
    pub episodes: Vec<EpisodeRecord>,
    pub relabels: Vec<Relabel>,
}

/// Counts bad input under `skip_bad`, or turns it into the error.
pub struct Bad<'a> {
    pub skip: bool,
    pub skipped: &'a mut BTreeMap<String, usize>,
}

impl Bad<'_> {
    fn report(
        &mut self,
        reason: &str,
        path: &Path,
        line: usize,
        detail: String,
    ) -> Result<(), DataError> {
        if self.skip {
            *self.skipped.entry(reason.to_string()).or_default() += 1;
            tracing::warn!("{} line {line}: skipped: {detail}", path.display());
            return Ok(());
        }
        Err(DataError::Bad {
            path: path.to_path_buf(),
            line,
            detail: format!("{detail} (pass --skip-bad to skip and count such input)"),
        })
    }
}

/// Reads a JSONL file strictly: every line must end with a newline and parse.
fn read_lines<T: DeserializeOwned>(
    path: &Path,
    what: &str,
    bad: &mut Bad,
) -> Result<Vec<(usize, T)>, DataError> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(io_err("read", path)(e)),
    };
    let mut out = Vec::new();
    let mut rest = text.as_str();
    let mut n = 0;
    while !rest.is_empty() {
        n += 1;
        let (line, complete) = match rest.find('\n') {
            Some(i) => (&rest[..i], true),
            None => (rest, false),
        };
        rest = if complete {
            &rest[line.len() + 1..]
        } else {
            ""
        };
        if line.trim().is_empty() {
            continue;
        }
        if !complete {
            bad.report(
                "torn_line",
                path,
                n,
                format!("torn last line (a kill mid-write?): not a whole {what}"),
            )?;
            continue;
        }
        match serde_json::from_str::<T>(line) {
            Ok(v) => out.push((n, v)),
            Err(e) => bad.report("bad_line", path, n, format!("not a valid {what}: {e}"))?,
        }
    }
    Ok(out)
}

/// Why an instance is not of the suite, if it is not.
fn other_suite(task: &TaskInstance, suite_seed: u64) -> Option<String> {
    if tasks::find(&task.template).is_none() {
        return Some(format!(
            "task template {:?} is not SimWorld's",
            task.template
        ));
    }
    let want = instance_seed(suite_seed, &task.template, task.index);
    (task.seed != want).then(|| {
        format!(
            "{}#{} has seed {}, suite seed {suite_seed} gives {want}: an episode of another suite",
            task.template, task.index, task.seed
        )
    })
}

/// The first step whose screenshot is missing, if any.
fn missing_shot(root: &Path, steps: &[Step]) -> Option<String> {
    steps.iter().find_map(|s| match &s.screenshot {
        None => Some(format!("step {} records no screenshot", s.index)),
        Some(rel) if !root.join(rel).is_file() => Some(format!(
            "step {}: missing screenshot {}",
            s.index,
            root.join(rel).display()
        )),
        Some(_) => None,
    })
}

/// The suite seed a run's manifest records (`settings.seed`).
pub fn manifest_suite_seed(root: &Path) -> Result<Option<u64>, DataError> {
    let path = RunDir::new(root).manifest();
    let Ok(text) = std::fs::read_to_string(&path) else {
        return Ok(None);
    };
    let v: serde_json::Value = serde_json::from_str(&text).map_err(|e| DataError::Bad {
        path: path.clone(),
        line: e.line(),
        detail: format!("not a run manifest: {e}"),
    })?;
    Ok(v.pointer("/settings/seed")
        .and_then(serde_json::Value::as_u64))
}

/// Reads and checks one run directory.
pub fn read_run(
    root: &Path,
    name: String,
    suite_seed: u64,
    bad: &mut Bad,
) -> Result<RunInput, DataError> {
    let run = RunDir::new(root);
    if !run.episodes().is_file() {
        return Err(DataError::Input {
            what: root.display().to_string(),
            detail: "not a run directory (no episodes.jsonl)".into(),
        });
    }
    let mut input = RunInput {
        name,
        root: root.to_path_buf(),
        ..RunInput::default()
    };
    let path = run.episodes();
    for (line, r) in read_lines::<EpisodeRecord>(&path, "episode record", bad)? {
        if let Some(why) = other_suite(&r.task, suite_seed) {
            bad.report("other_suite", &path, line, why)?;
        } else if let Some(why) =
            missing_shot(root, &r.steps).filter(|_| r.outcome == Outcome::Success)
        {
            bad.report(
                "missing_screenshot",
                &path,
                line,
                format!("{}: {why}", r.episode_id),
            )?;
        } else {
            input.episodes.push(r);
        }
    }
    let path = run.relabels();
    for (line, r) in read_lines::<Relabel>(&path, "relabel", bad)? {
        if let Some(why) = other_suite(&r.task, suite_seed) {
            bad.report("other_suite", &path, line, why)?;
        } else if let Some(why) = missing_shot(root, &r.trajectory.steps) {
            bad.report(
                "missing_screenshot",
                &path,
                line,
                format!("{}: {why}", r.id),
            )?;
        } else {
            input.relabels.push(r);
        }
    }
    // Workers append records as their episodes finish, so two rollouts of the same seed hold
    // the same lines in different orders: the build reads them in id order.
    input
        .episodes
        .sort_by(|a, b| a.episode_id.cmp(&b.episode_id));
    input.relabels.sort_by(|a, b| a.id.cmp(&b.id));
    Ok(input)
}

/// A trajectory offered to D_evolve.
struct Candidate {
    source: Source,
    group: String,
    instruction: String,
    task: TaskInstance,
    /// Steps with screenshot paths relative to `run`.
    steps: Vec<Step>,
    run: usize,
}

impl Candidate {
    /// Same instance, same instruction, same action path.
    fn key(&self) -> (String, u64, String, String) {
        let actions: Vec<&Action> = self.steps.iter().map(|s| &s.action).collect();
        (
            self.task.template.clone(),
            self.task.seed,
            self.instruction.clone(),
            serde_json::to_string(&actions).expect("actions serialise"),
        )
    }
}

fn candidates(runs: &[RunInput], include_gs: bool) -> Vec<Candidate> {
    let mut out = Vec::new();
    for (i, run) in runs.iter().enumerate() {
        let by_id: HashMap<&str, &EpisodeRecord> = run
            .episodes
            .iter()
            .map(|r| (r.episode_id.as_str(), r))
            .collect();
        for r in run
            .episodes
            .iter()
            .filter(|r| r.outcome == Outcome::Success)
        {
            out.push(Candidate {
                source: Source::Episode,
                group: format!("{}/{}", run.name, r.episode_id),
                instruction: r.task.instruction.clone(),
                task: r.task.clone(),
                steps: r.steps.clone(),
                run: i,
            });
        }
        if !include_gs {
            continue;
        }
        for rl in &run.relabels {
            let mut steps = rl.trajectory.steps.clone();
            // g' holds after step k: the state the next step was chosen on is where the agent
            // should declare the sub-goal done.
            let next = by_id
                .get(rl.episode_id.as_str())
                .and_then(|e| e.steps.get(rl.step as usize + 1))
                .filter(|n| {
                    n.screenshot
                        .as_ref()
                        .is_some_and(|p| run.root.join(p).is_file())
                });
            if let Some(n) = next {
                steps.push(Step {
                    action: Action::Complete { answer: None },
                    target: None,
                    output: None,
                    ..n.clone()
                });
            }
            out.push(Candidate {
                source: Source::Relabel,
                group: format!("{}/{}", run.name, rl.id),
                instruction: rl.trajectory.instruction.clone(),
                task: rl.task.clone(),
                steps,
                run: i,
            });
        }
    }
    out
}

/// What [`build`] chose, and the counts the card reports.
pub struct Evolve {
    pub rows: Vec<Row>,
    /// Trajectories offered, by source, after deduplication.
    pub available: BTreeMap<String, usize>,
    pub duplicates_removed: usize,
}

/// Draws D_evolve from checked runs and copies its screenshots under `out/images/`.
pub fn build(runs: &[RunInput], cfg: &EvolveConfig, out: &Path) -> Result<Evolve, DataError> {
    let mut seen = BTreeSet::new();
    let mut duplicates_removed = 0;
    let mut pool = Vec::new();
    for c in candidates(runs, cfg.include_gs) {
        if seen.insert(c.key()) {
            pool.push(c);
        } else {
            duplicates_removed += 1;
        }
    }
    let mut available = BTreeMap::new();
    for c in &pool {
        *available.entry(c.source.as_str().to_string()).or_default() += 1;
    }
    pool.shuffle(&mut ChaCha8Rng::seed_from_u64(cfg.seed ^ 0xe7_01_7e));
    let mut rows = Vec::new();
    let mut copied: HashMap<PathBuf, String> = HashMap::new();
    for c in &pool {
        if rows.len() + c.steps.len() > cfg.size {
            continue;
        }
        let run = &runs[c.run];
        for (j, s) in c.steps.iter().enumerate() {
            let rel = s.screenshot.as_deref().expect("checked on reading");
            let src = run.root.join(rel);
            let image = match copied.get(&src) {
                Some(i) => i.clone(),
                None => {
                    let image = format!(
                        "images/{}/{}",
                        safe(&run.name),
                        rel.trim_start_matches("shots/")
                    );
                    let dst = out.join(&image);
                    if let Some(d) = dst.parent() {
                        std::fs::create_dir_all(d).map_err(io_err("create", d))?;
                    }
                    std::fs::copy(&src, &dst).map_err(io_err("copy screenshot", &src))?;
                    copied.insert(src, image.clone());
                    image
                }
            };
            let (rules, experiences) = s
                .memory
                .as_ref()
                .map(|m| (m.rules.clone(), m.experiences.clone()))
                .unwrap_or_default();
            rows.push(Row {
                id: format!("{}/{j}", c.group),
                source: c.source,
                group: c.group.clone(),
                step: j as u32,
                instruction: c.instruction.clone(),
                image,
                action: serde_json::to_string(&s.action).expect("actions serialise"),
                target: s.target.clone(),
                screen: s.screen.clone(),
                screen_text: s.screen_text.clone(),
                rules,
                experiences,
                bbox: None,
                template: c.task.template.clone(),
                seed: c.task.seed,
            });
        }
    }
    Ok(Evolve {
        rows,
        available,
        duplicates_removed,
    })
}
