//! The self-evolution datasets (paper §4.2, appendix "Performance Across Multiple Rounds"),
//! built from run directories by `segactl data build`:
//!
//! - **D_ground** ([`ground`]): grounding supervision that keeps base skills — oracle
//!   demonstrations of the runs' task instances replayed on SimWorld, and element-grounding
//!   samples from the screens they pass through (instruction "Tap 'X'." -> a click at the
//!   centre of X's box, with the box).
//! - **D_evolve** ([`evolve`]): the runs' successful episodes plus their D_GS relabels
//!   (`relabels.jsonl`), deduplicated by (instance, instruction, action path), with per-source
//!   counts.
//!
//! On disk (loadable as it is by HF `datasets`: `load_dataset("json", data_files=...)`, then
//! `cast_column("image", Image())`; read back by [`read_dataset`] for `segactl train --data`):
//!
//! ```text
//! DIR/dataset.json        the card (Card): counts per split and source, provenance, flags
//! DIR/ground.jsonl        D_ground, one Row (one step) per line
//! DIR/evolve.jsonl        D_evolve, one Row per line
//! DIR/images/<group>/<step>.png   each row's screenshot; `image` is relative to DIR
//! ```
//!
//! A row is one step of a trajectory (`group` names the trajectory, `step` its position), so
//! an SFT/GRPO trainer rebuilds each trajectory's episodic context from consecutive rows.
//! The directory is built under a temporary name beside DIR and renamed into place: a failed
//! or killed build leaves nothing half written.
//!
//! A row carries the C^sem rules and C^exp summaries its step's prompt showed. Rows that no
//! TTME prompt produced (D_ground's oracle demonstrations) get them from a [`Recall`] when the
//! build is given one (`data build --memory DIR`): what a rollout on that memory would retrieve
//! for the row's instruction and screen, so a model trained on D_ground meets TTME prompts in
//! training before it meets them in a rollout.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::action::Action;
use crate::trajectory::{Step, StepMemory, Trajectory};

pub mod evolve;
pub mod ground;

/// The card's `format` value.
pub const FORMAT: &str = "sega-dataset/1";

/// Where a row came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Source {
    /// A step of an oracle demonstration replayed on SimWorld (D_ground).
    Oracle,
    /// "Tap 'X'." on a SimWorld screen -> a click in X's box (D_ground).
    Grounding,
    /// A step of a successful collected episode (D_evolve).
    Episode,
    /// A step of a hindsight relabel τ_{0:k} under g' (D_GS, in D_evolve).
    Relabel,
}

impl Source {
    pub fn as_str(self) -> &'static str {
        match self {
            Source::Oracle => "oracle",
            Source::Grounding => "grounding",
            Source::Episode => "episode",
            Source::Relabel => "relabel",
        }
    }
}

/// One sample: a step, the instruction it serves, its screenshot and the action to take.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Row {
    /// Unique within the dataset: `<group>/<step>`.
    pub id: String,
    pub source: Source,
    /// The trajectory the step belongs to (rows of one group are consecutive, in step order).
    pub group: String,
    pub step: u32,
    pub instruction: String,
    /// The screenshot the action was chosen on, relative to the dataset directory.
    pub image: String,
    /// The action as SE-GA's internal JSON (`{"type": "click", "x": 0.3, "y": 0.66}`), kept
    /// as a string so every row has the same column types.
    pub action: String,
    /// The label of the element the action touched, when known.
    pub target: Option<String>,
    /// A short summary of the screen (app › title), when known.
    pub screen: Option<String>,
    /// The screen's accessibility text (a `{screen}` prompt slot), when known.
    #[serde(default)]
    pub screen_text: Option<String>,
    /// C^sem: the rules the step's prompt showed, best first (empty without TTME).
    #[serde(default)]
    pub rules: Vec<String>,
    /// C^exp: the experience summaries the step's prompt showed, best first.
    #[serde(default)]
    pub experiences: Vec<String>,
    /// Grounding rows: the target element's box, normalised (left, top, right, bottom).
    pub bbox: Option<[f32; 4]>,
    /// The task instance the trajectory comes from.
    pub template: String,
    pub seed: u64,
}

impl Row {
    pub fn parsed_action(&self) -> Result<Action, serde_json::Error> {
        serde_json::from_str(&self.action)
    }
}

/// One split's counts.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SplitCard {
    pub file: String,
    pub rows: usize,
    pub trajectories: usize,
    /// Rows by [`Source`].
    pub by_source: BTreeMap<String, usize>,
    /// Trajectories by source.
    pub trajectories_by_source: BTreeMap<String, usize>,
}

/// `dataset.json`: what the dataset holds and where it came from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Card {
    pub format: String,
    pub created_by: String,
    /// The run directories it was built from.
    pub runs: Vec<String>,
    pub suite_seed: u64,
    pub seed: u64,
    pub ground: SplitCard,
    pub evolve: SplitCard,
    /// What D_evolve's sources offered before sizing: trajectories by source, and the
    /// duplicates removed.
    pub available: BTreeMap<String, usize>,
    pub duplicates_removed: usize,
    /// Input skipped under `--skip-bad`, by reason.
    pub skipped: BTreeMap<String, usize>,
    /// The share of D_evolve's rows that are D_GS relabels.
    pub gs_share: f64,
    /// The build's flags, for provenance.
    pub config: serde_json::Value,
}

/// C^sem and C^exp for a step no TTME prompt recorded them for: what a rollout's retrieval on
/// a memory would give for this instruction and screen (`segactl data build --memory DIR`
/// recalls from a memory directory).
pub trait Recall {
    /// The rule texts and the experience summaries, each best first.
    fn recall(
        &mut self,
        instruction: &str,
        screenshot: &image::RgbaImage,
    ) -> Result<(Vec<String>, Vec<String>), Box<dyn std::error::Error + Send + Sync>>;
}

/// Fills the rules and experiences of D_ground's oracle rows from `recall` (element-grounding
/// rows keep none: no rollout is told "Tap 'X'."). Screenshots are read back from `root`.
fn recall_ground(
    rows: &mut [Row],
    root: &Path,
    recall: &mut dyn Recall,
) -> Result<usize, DataError> {
    let mut filled = 0;
    for r in rows.iter_mut().filter(|r| r.source == Source::Oracle) {
        let path = root.join(&r.image);
        let shot = image::open(&path)
            .map_err(|e| DataError::Recall {
                row: r.id.clone(),
                source: Box::new(e),
            })?
            .to_rgba8();
        let (rules, experiences) =
            recall
                .recall(&r.instruction, &shot)
                .map_err(|source| DataError::Recall {
                    row: r.id.clone(),
                    source,
                })?;
        filled += usize::from(!rules.is_empty() || !experiences.is_empty());
        (r.rules, r.experiences) = (rules, experiences);
    }
    Ok(filled)
}

/// Errors building or reading a dataset.
#[derive(Debug, Error)]
pub enum DataError {
    #[error("{op} {path}: {source}")]
    Io {
        op: &'static str,
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path} line {line}: {detail}")]
    Bad {
        path: PathBuf,
        line: usize,
        detail: String,
    },
    #[error("{what}: {detail}")]
    Input { what: String, detail: String },
    #[error("recalling C^sem / C^exp for row {row}")]
    Recall {
        row: String,
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
}

pub(crate) fn io_err(op: &'static str, path: &Path) -> impl FnOnce(std::io::Error) -> DataError {
    let path = path.to_path_buf();
    move |source| DataError::Io { op, path, source }
}

/// A dataset read back: its card and each split's rows.
#[derive(Debug)]
pub struct Dataset {
    pub root: PathBuf,
    pub card: Card,
    pub ground: Vec<Row>,
    pub evolve: Vec<Row>,
}

fn read_rows(path: &Path) -> Result<Vec<Row>, DataError> {
    let text = std::fs::read_to_string(path).map_err(io_err("read", path))?;
    let mut rows = Vec::new();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let row: Row = serde_json::from_str(line).map_err(|e| DataError::Bad {
            path: path.to_path_buf(),
            line: i + 1,
            detail: format!("not a dataset row: {e}"),
        })?;
        rows.push(row);
    }
    if !text.is_empty() && !text.ends_with('\n') {
        return Err(DataError::Bad {
            path: path.to_path_buf(),
            line: text.lines().count(),
            detail: "torn last line (no newline)".into(),
        });
    }
    Ok(rows)
}

/// Reads a dataset directory (card, both splits), checking every row's image exists.
pub fn read_dataset(root: &Path) -> Result<Dataset, DataError> {
    let card_path = root.join("dataset.json");
    let text = std::fs::read_to_string(&card_path).map_err(io_err("read", &card_path))?;
    let card: Card = serde_json::from_str(&text).map_err(|e| DataError::Bad {
        path: card_path.clone(),
        line: e.line(),
        detail: format!("not a dataset card: {e}"),
    })?;
    if card.format != FORMAT {
        return Err(DataError::Input {
            what: card_path.display().to_string(),
            detail: format!("format {:?}, expected {FORMAT:?}", card.format),
        });
    }
    let ground = read_rows(&root.join(&card.ground.file))?;
    let evolve = read_rows(&root.join(&card.evolve.file))?;
    for (file, rows) in [(&card.ground.file, &ground), (&card.evolve.file, &evolve)] {
        for (i, r) in rows.iter().enumerate() {
            if !root.join(&r.image).is_file() {
                return Err(DataError::Bad {
                    path: root.join(file),
                    line: i + 1,
                    detail: format!("missing screenshot {}", r.image),
                });
            }
        }
    }
    Ok(Dataset {
        root: root.to_path_buf(),
        card,
        ground,
        evolve,
    })
}

/// Rows as trajectories, for training: consecutive rows of one group make one trajectory
/// whose steps carry their screenshot paths (relative to the dataset directory).
pub fn trajectories(rows: &[Row]) -> Result<Vec<(String, Trajectory)>, DataError> {
    let mut out: Vec<(String, Trajectory)> = Vec::new();
    for r in rows {
        let action = r.parsed_action().map_err(|e| DataError::Input {
            what: format!("row {}", r.id),
            detail: format!("not an action: {e}"),
        })?;
        let step = Step {
            screenshot: Some(r.image.clone()),
            target: r.target.clone(),
            screen: r.screen.clone(),
            screen_text: r.screen_text.clone(),
            memory: (!r.rules.is_empty() || !r.experiences.is_empty()).then(|| StepMemory {
                rules: r.rules.clone(),
                experiences: r.experiences.clone(),
                ..StepMemory::default()
            }),
            ..Step::of_action(r.step, action)
        };
        match out.last_mut() {
            Some((g, t)) if *g == r.group => t.steps.push(step),
            _ => out.push((
                r.group.clone(),
                Trajectory {
                    instruction: r.instruction.clone(),
                    steps: vec![step],
                },
            )),
        }
    }
    Ok(out)
}

/// Path-safe form of a group name (for image folders).
pub(crate) fn safe(name: &str) -> String {
    name.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '.' || c == '-' {
                c
            } else {
                '_'
            }
        })
        .collect()
}

/// Writes a split's rows as JSONL.
pub(crate) fn write_rows(path: &Path, rows: &[Row]) -> Result<(), DataError> {
    let mut text = String::new();
    for r in rows {
        text.push_str(&serde_json::to_string(r).expect("rows serialise"));
        text.push('\n');
    }
    std::fs::write(path, text).map_err(io_err("write", path))
}

/// Counts of a split.
pub(crate) fn split_card(file: &str, rows: &[Row]) -> SplitCard {
    let mut card = SplitCard {
        file: file.to_string(),
        rows: rows.len(),
        ..SplitCard::default()
    };
    let mut last: Option<&str> = None;
    for r in rows {
        *card.by_source.entry(r.source.as_str().into()).or_default() += 1;
        if last != Some(r.group.as_str()) {
            card.trajectories += 1;
            *card
                .trajectories_by_source
                .entry(r.source.as_str().into())
                .or_default() += 1;
            last = Some(&r.group);
        }
    }
    card
}

/// Builds into a fresh temporary directory beside `out` and renames it into place; `out` must
/// not exist. On any error the temporary directory is removed.
pub(crate) fn atomically(
    out: &Path,
    build: impl FnOnce(&Path) -> Result<(), DataError>,
) -> Result<(), DataError> {
    if out.exists() {
        return Err(DataError::Input {
            what: out.display().to_string(),
            detail: "already exists; pick another --out (nothing is overwritten)".into(),
        });
    }
    let name = out
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "dataset".into());
    let tmp = out.with_file_name(format!(".{name}.tmp-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(tmp.join("images")).map_err(io_err("create", &tmp))?;
    match build(&tmp) {
        Ok(()) => std::fs::rename(&tmp, out).map_err(io_err("rename into place", out)),
        Err(e) => {
            let _ = std::fs::remove_dir_all(&tmp);
            Err(e)
        }
    }
}

/// Everything `segactl data build` is told.
#[derive(Clone, Debug)]
pub struct BuildConfig {
    pub runs: Vec<PathBuf>,
    pub out: PathBuf,
    /// The suite the runs must be of (default: their manifests' seed, which must agree).
    pub suite_seed: Option<u64>,
    pub ground: ground::GroundConfig,
    pub evolve: evolve::EvolveConfig,
}

/// The suite seed of the runs: the flag's, or the one every manifest records.
fn suite_seed(cfg: &BuildConfig) -> Result<u64, DataError> {
    if let Some(s) = cfg.suite_seed {
        return Ok(s);
    }
    let mut found: Option<(u64, &PathBuf)> = None;
    for run in &cfg.runs {
        let Some(seed) = evolve::manifest_suite_seed(run)? else {
            return Err(DataError::Input {
                what: run.display().to_string(),
                detail: "its manifest names no suite seed; pass --suite-seed".into(),
            });
        };
        match found {
            Some((s, other)) if s != seed => {
                return Err(DataError::Input {
                    what: run.display().to_string(),
                    detail: format!(
                        "suite seed {seed}, but {} has {s}: runs of different suites",
                        other.display()
                    ),
                })
            }
            _ => found = Some((seed, run)),
        }
    }
    found.map(|(s, _)| s).ok_or_else(|| DataError::Input {
        what: "data build".into(),
        detail: "no run directories given".into(),
    })
}

/// Builds D_ground and D_evolve from run directories into `cfg.out` (see the module doc).
pub fn build(cfg: &BuildConfig) -> Result<Card, DataError> {
    build_with(cfg, None)
}

/// [`build`], with D_ground's oracle rows given C^sem / C^exp by `recall` when there is one.
pub fn build_with(cfg: &BuildConfig, recall: Option<&mut dyn Recall>) -> Result<Card, DataError> {
    let suite = suite_seed(cfg)?;
    let mut skipped = BTreeMap::new();
    let mut runs = Vec::new();
    for (i, root) in cfg.runs.iter().enumerate() {
        let name = root
            .file_name()
            .map_or_else(|| format!("run{i}"), |n| n.to_string_lossy().into_owned());
        let mut bad = evolve::Bad {
            skip: cfg.evolve.skip_bad,
            skipped: &mut skipped,
        };
        runs.push(evolve::read_run(
            root,
            format!("r{i}-{name}"),
            suite,
            &mut bad,
        )?);
    }
    let instances: Vec<_> = runs
        .iter()
        .flat_map(|r| r.episodes.iter().map(|e| e.task.clone()))
        .collect();
    let mut card = None;
    atomically(&cfg.out, |tmp| {
        let mut ground = ground::build(&instances, &cfg.ground, tmp)?;
        let recalled = match recall {
            Some(r) => Some(recall_ground(&mut ground, tmp, r)?),
            None => None,
        };
        let ev = evolve::build(&runs, &cfg.evolve, tmp)?;
        write_rows(&tmp.join("ground.jsonl"), &ground)?;
        write_rows(&tmp.join("evolve.jsonl"), &ev.rows)?;
        let evolve = split_card("evolve.jsonl", &ev.rows);
        let gs = evolve.by_source.get("relabel").copied().unwrap_or(0);
        let c = Card {
            format: FORMAT.into(),
            created_by: format!("segactl {}", env!("CARGO_PKG_VERSION")),
            runs: cfg.runs.iter().map(|p| p.display().to_string()).collect(),
            suite_seed: suite,
            seed: cfg.ground.seed,
            ground: split_card("ground.jsonl", &ground),
            gs_share: gs as f64 / evolve.rows.max(1) as f64,
            evolve,
            available: ev.available,
            duplicates_removed: ev.duplicates_removed,
            skipped: skipped.clone(),
            config: serde_json::json!({
                "ground_size": cfg.ground.size,
                "grounding_share": cfg.ground.grounding_share,
                "per_screen": cfg.ground.per_screen,
                "width": cfg.ground.screen.width,
                "height": cfg.ground.screen.height,
                "evolve_size": cfg.evolve.size,
                "include_gs": cfg.evolve.include_gs,
                "skip_bad": cfg.evolve.skip_bad,
                "recalled_ground_rows": recalled,
            }),
        };
        let path = tmp.join("dataset.json");
        let text = serde_json::to_string_pretty(&c).expect("the card serialises");
        std::fs::write(&path, text + "\n").map_err(io_err("write", &path))?;
        card = Some(c);
        Ok(())
    })?;
    Ok(card.expect("set by a successful build"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::emulator::episode::{run_episode, StepHook};
    use crate::emulator::sim::{tasks, SimConfig, SimWorld};
    use crate::inference::policy::OraclePolicy;
    use crate::observation::Observation;
    use crate::task::StateProbe;
    use crate::trajectory::{append_episode, append_jsonl, EpisodeRecord, Outcome, RunDir};
    use crate::verifier::hindsight::{self, Hindsight};

    const SUITE: u64 = 21;

    fn sim() -> SimConfig {
        SimConfig {
            width: 360,
            height: 800,
            ..SimConfig::default()
        }
    }

    /// Writes each step's screenshot into the run directory, as the Recorder does.
    struct Shots<'a> {
        run: &'a RunDir,
        episode: String,
    }

    impl StepHook for Shots<'_> {
        fn begin(&mut self, episode_id: &str) {
            self.episode = episode_id.to_string();
        }
        fn on_step(&mut self, step: &mut Step, obs: &Observation, _after: Option<&StateProbe>) {
            let rel = RunDir::shot_relative(&self.episode, step.index);
            crate::recorder::write_png(&self.run.root.join(&rel), &obs.screenshot).unwrap();
            step.screenshot = Some(rel);
            // What a TTME prompt showed at the step (the oracle's steps have none of their own).
            step.memory = Some(StepMemory {
                semantic: vec![7],
                experiential: vec![],
                rules: vec![format!("rule for step {}", step.index)],
                experiences: vec!["an experience".into()],
            });
        }
    }

    /// A run directory: two oracle successes (one also as a second replica with the same
    /// path) and a failure cut after its first app's part, with its relabels.
    fn make_run(dir: &Path) -> RunDir {
        let _ = std::fs::remove_dir_all(dir);
        let run = RunDir::new(dir);
        run.create().unwrap();
        std::fs::write(run.manifest(), r#"{"settings": {"seed": 21}}"#).unwrap();
        let mut env = SimWorld::new(sim());
        let mut hook = Shots {
            run: &run,
            episode: String::new(),
        };
        for name in ["clock.alarm_create", "settings.wifi"] {
            let task = tasks::instance(tasks::find(name).unwrap(), SUITE, 0);
            for replica in 0..if name == "settings.wifi" { 2 } else { 1 } {
                let mut rec = run_episode(
                    &mut env,
                    &mut OraclePolicy::new(),
                    &task,
                    replica,
                    &mut hook,
                )
                .unwrap();
                assert_eq!(rec.outcome, Outcome::Success, "{name}");
                rec.subgoals = reached(&task, &rec);
                append_episode(&run.episodes(), &rec).unwrap();
            }
        }
        let task = tasks::instance(tasks::find("cross_app.note_share_sms").unwrap(), SUITE, 0);
        let mut rec = run_episode(&mut env, &mut OraclePolicy::new(), &task, 0, &mut hook).unwrap();
        rec.steps.truncate(rec.steps.len() / 2);
        rec.outcome = Outcome::BudgetExhausted;
        rec.subgoals = reached(&task, &rec);
        assert!(!rec.subgoals.is_empty());
        append_episode(&run.episodes(), &rec).unwrap();
        for r in hindsight::relabels(&rec) {
            append_jsonl(&run.relabels(), &r).unwrap();
        }
        run
    }

    fn reached(
        task: &crate::task::TaskInstance,
        rec: &EpisodeRecord,
    ) -> Vec<crate::trajectory::SubgoalReached> {
        let actions = rec.actions();
        let (start, states) = hindsight::replay(&sim(), task, &actions).unwrap();
        hindsight::shift(
            &Hindsight::Replay(sim()),
            task,
            &actions,
            hindsight::Live::of_steps(&start, &states),
        )
        .unwrap()
        .reached
    }

    fn config(runs: Vec<PathBuf>, out: PathBuf, skip_bad: bool) -> BuildConfig {
        BuildConfig {
            runs,
            out,
            suite_seed: None,
            ground: ground::GroundConfig {
                size: 40,
                grounding_share: 0.5,
                per_screen: 2,
                screen: sim(),
                seed: 1,
            },
            evolve: evolve::EvolveConfig {
                size: 1000,
                include_gs: true,
                skip_bad,
                seed: 1,
            },
        }
    }

    fn scratch(name: &str) -> PathBuf {
        std::env::temp_dir().join(format!("sega-data-{}-{name}", std::process::id()))
    }

    #[test]
    fn builds_both_splits_with_counts_dedup_and_images() {
        let root = scratch("ok");
        let run = make_run(&root.join("run"));
        let out = root.join("ds");
        let card = build(&config(vec![run.root.clone()], out.clone(), false)).unwrap();
        let ds = read_dataset(&out).unwrap();
        assert_eq!(ds.card, card);
        assert_eq!(card.ground.rows, ds.ground.len());
        assert!(card.ground.rows <= 40 && card.ground.rows > 0);
        assert!(card.ground.by_source["grounding"] > 0 && card.ground.by_source["oracle"] > 0);
        // The second wifi replica took the same path: removed once.
        assert_eq!(card.duplicates_removed, 1);
        assert_eq!(card.available["episode"], 2);
        let relabels = std::fs::read_to_string(run.relabels())
            .unwrap()
            .lines()
            .count();
        assert_eq!(card.available["relabel"], relabels);
        assert_eq!(card.evolve.trajectories_by_source["relabel"], relabels);
        assert!(card.gs_share > 0.0 && card.gs_share < 1.0);
        for r in ds.ground.iter().chain(&ds.evolve) {
            assert!(out.join(&r.image).is_file(), "{}", r.image);
            r.parsed_action().unwrap();
        }
        // A grounding row taps inside its box.
        let g = ds
            .ground
            .iter()
            .find(|r| r.source == Source::Grounding)
            .unwrap();
        let (Action::Click { x, y }, Some(b)) = (g.parsed_action().unwrap(), g.bbox) else {
            panic!("a grounding row is a click with a box: {g:?}");
        };
        assert!(b[0] <= x && x <= b[2] && b[1] <= y && y <= b[3]);
        assert!(g.instruction.starts_with("Tap '"));
        // Relabel rows carry g''s instruction and end with `complete` where a next screen exists.
        let rl: Vec<&Row> = ds
            .evolve
            .iter()
            .filter(|r| r.source == Source::Relabel)
            .collect();
        assert!(rl
            .iter()
            .all(|r| !r.instruction.is_empty() && r.template == "cross_app.note_share_sms"));
        let t = trajectories(&ds.evolve).unwrap();
        assert_eq!(t.len(), card.evolve.trajectories);
        // Each recorded step's C^sem and C^exp reach its row, and the row's training example.
        for r in &ds.evolve {
            assert_eq!(r.rules.len(), 1, "{}", r.id);
            if r.source == Source::Episode {
                assert_eq!(r.rules, [format!("rule for step {}", r.step)], "{}", r.id);
            }
            assert_eq!(r.experiences, ["an experience"], "{}", r.id);
        }
        let examples = crate::learner::dataset::from_trajectories(&t, 10, Some(&out)).unwrap();
        assert_eq!(examples.len(), ds.evolve.len());
        for (e, r) in examples.iter().zip(&ds.evolve) {
            assert_eq!(e.context.semantic, r.rules, "{}", r.id);
            assert_eq!(e.context.experiential, r.experiences, "{}", r.id);
        }
        assert!(ds.ground.iter().all(|r| r.rules.is_empty()));
        // Same seed, same dataset.
        let again = root.join("ds2");
        build(&config(vec![run.root.clone()], again.clone(), false)).unwrap();
        for f in ["ground.jsonl", "evolve.jsonl"] {
            assert_eq!(
                std::fs::read(out.join(f)).unwrap(),
                std::fs::read(again.join(f)).unwrap(),
                "{f}"
            );
        }
        let _ = std::fs::remove_dir_all(&root);
    }

    fn copy_tree(from: &Path, to: &Path) {
        std::fs::create_dir_all(to).unwrap();
        for e in std::fs::read_dir(from).unwrap() {
            let e = e.unwrap();
            let dst = to.join(e.file_name());
            if e.file_type().unwrap().is_dir() {
                copy_tree(&e.path(), &dst);
            } else {
                std::fs::copy(e.path(), dst).unwrap();
            }
        }
    }

    fn reverse_lines(path: &Path) {
        let text = std::fs::read_to_string(path).unwrap();
        let mut lines: Vec<&str> = text.lines().collect();
        lines.reverse();
        std::fs::write(path, lines.join("\n") + "\n").unwrap();
    }

    /// Two rollouts of one seed record the same episodes in the order their workers finished.
    #[test]
    fn the_same_episodes_in_another_order_build_the_same_dataset() {
        let root = scratch("order");
        let run = make_run(&root.join("a").join("run"));
        let shuffled = RunDir::new(root.join("b").join("run"));
        copy_tree(&run.root, &shuffled.root);
        reverse_lines(&shuffled.episodes());
        reverse_lines(&shuffled.relabels());
        assert_ne!(
            std::fs::read(run.episodes()).unwrap(),
            std::fs::read(shuffled.episodes()).unwrap()
        );
        let (one, two) = (root.join("ds-a"), root.join("ds-b"));
        build(&config(vec![run.root.clone()], one.clone(), false)).unwrap();
        build(&config(vec![shuffled.root.clone()], two.clone(), false)).unwrap();
        for f in ["ground.jsonl", "evolve.jsonl"] {
            assert_eq!(
                std::fs::read_to_string(one.join(f)).unwrap(),
                std::fs::read_to_string(two.join(f)).unwrap(),
                "{f}"
            );
        }
        let _ = std::fs::remove_dir_all(&root);
    }

    /// Recalls a rule naming the instruction and the screen's width; fails when told to.
    struct ByInstruction {
        calls: usize,
        fail_at: Option<usize>,
    }

    impl Recall for ByInstruction {
        fn recall(
            &mut self,
            instruction: &str,
            shot: &image::RgbaImage,
        ) -> Result<(Vec<String>, Vec<String>), Box<dyn std::error::Error + Send + Sync>> {
            self.calls += 1;
            if self.fail_at == Some(self.calls) {
                return Err("the memory is locked".into());
            }
            Ok((vec![format!("{instruction} @{}", shot.width())], vec![]))
        }
    }

    #[test]
    fn a_recall_gives_the_oracle_rows_what_a_rollout_would_retrieve() {
        let root = scratch("recall");
        let run = make_run(&root.join("run"));
        let out = root.join("ds");
        let cfg = config(vec![run.root.clone()], out.clone(), false);
        let mut recall = ByInstruction {
            calls: 0,
            fail_at: None,
        };
        let card = build_with(&cfg, Some(&mut recall)).unwrap();
        let ds = read_dataset(&out).unwrap();
        let oracle: Vec<&Row> = ds
            .ground
            .iter()
            .filter(|r| r.source == Source::Oracle)
            .collect();
        assert!(!oracle.is_empty() && recall.calls == oracle.len());
        for r in &oracle {
            assert_eq!(r.rules, [format!("{} @360", r.instruction)], "{}", r.id);
        }
        assert!(ds
            .ground
            .iter()
            .filter(|r| r.source == Source::Grounding)
            .all(|r| r.rules.is_empty()));
        assert_eq!(card.config["recalled_ground_rows"], oracle.len());
        // A failing recall names the row and its cause, and leaves no dataset.
        let again = root.join("ds2");
        let mut failing = ByInstruction {
            calls: 0,
            fail_at: Some(2),
        };
        let err = build_with(
            &config(vec![run.root.clone()], again.clone(), false),
            Some(&mut failing),
        )
        .unwrap_err();
        let chain = format!("{err}: {}", std::error::Error::source(&err).unwrap());
        assert!(
            chain.contains("row ") && chain.contains("the memory is locked"),
            "{chain}"
        );
        assert!(!again.exists());
        let _ = std::fs::remove_dir_all(&root);
    }

    #[test]
    fn bad_input_is_named_or_counted_and_nothing_is_half_written() {
        let root = scratch("bad");
        let run = make_run(&root.join("run"));
        let out = root.join("ds");
        // A torn last line.
        let whole = std::fs::read(run.episodes()).unwrap();
        let lines = String::from_utf8_lossy(&whole).lines().count();
        let mut f = std::fs::OpenOptions::new()
            .append(true)
            .open(run.episodes())
            .unwrap();
        std::io::Write::write_all(&mut f, b"{\"episode_id\": \"x#0/0\", \"ta").unwrap();
        drop(f);
        let err = build(&config(vec![run.root.clone()], out.clone(), false))
            .unwrap_err()
            .to_string();
        assert!(err.contains("episodes.jsonl line"), "{err}");
        assert!(err.contains(&format!("line {}", lines + 1)), "{err}");
        assert!(!out.exists(), "nothing written");
        let card = build(&config(vec![run.root.clone()], out.clone(), true)).unwrap();
        assert_eq!(card.skipped["torn_line"], 1);
        assert_eq!(card.available["episode"], 2, "the whole lines still count");
        std::fs::remove_dir_all(&out).unwrap();
        std::fs::write(run.episodes(), &whole).unwrap();
        // A missing screenshot of a successful episode.
        let first = crate::trajectory::read_episodes(&run.episodes())
            .unwrap()
            .records[0]
            .clone();
        std::fs::remove_file(run.root.join(first.steps[1].screenshot.as_ref().unwrap())).unwrap();
        let err = build(&config(vec![run.root.clone()], out.clone(), false))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("episodes.jsonl line 1") && err.contains("missing screenshot"),
            "{err}"
        );
        assert!(!out.exists());
        // Episodes of another suite.
        let mut cfg = config(vec![run.root.clone()], out.clone(), false);
        cfg.suite_seed = Some(SUITE + 1);
        let err = build(&cfg).unwrap_err().to_string();
        assert!(
            err.contains("another suite") && err.contains("line 1"),
            "{err}"
        );
        assert!(!out.exists());
        // An existing output is never overwritten.
        std::fs::create_dir_all(&out).unwrap();
        let err = build(&config(vec![run.root.clone()], out.clone(), true))
            .unwrap_err()
            .to_string();
        assert!(err.contains("already exists"), "{err}");
        let _ = std::fs::remove_dir_all(&root);
    }
}
