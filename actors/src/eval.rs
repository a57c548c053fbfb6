//! Evaluation: the paper's offline benchmarks (ScreenSpot, AndroidControl-Low/High,
//! GUIOdyssey) read in their released formats, scored with the community's matching rules, and
//! the online SimWorld suite played through the rollout runtime on held-out seeds.
//!
//! Every loader turns its dataset into the same [`Dataset`] of [`EvalStep`]s: one screenshot,
//! the instruction the agent gets, and the ground-truth [`Action`] in our normalised encoding
//! (the adapters in each loader own the dataset's coordinate and scroll conventions). Scoring
//! never looks at the dataset again, so a rule is one function of (ground truth, prediction) —
//! see [`metrics`] for the rules and where each comes from.
//!
//! ```text
//! loader (screenspot | android_control | odyssey) -> Dataset -> offline::evaluate(agent, rules)
//!                                                             -> report::Report (table, JSON, CSV)
//! online::suite (held-out seeds) -> rollout runtime -> online::OnlineReport (family x horizon)
//! ```

use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::action::Action;
use crate::observation::UiElement;

pub mod android_control;
pub mod export;
pub mod fixtures;
pub mod metrics;
pub mod odyssey;
pub mod offline;
pub mod online;
pub mod report;
pub mod screenspot;
mod tfrecord;

use metrics::NormBox;

/// The offline benchmarks of the paper's tables.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Bench {
    ScreenSpot,
    /// AndroidControl with the per-step low-level instruction.
    AndroidControlLow,
    /// AndroidControl with only the episode's high-level goal.
    AndroidControlHigh,
    GuiOdyssey,
}

impl Bench {
    pub const ALL: [Bench; 4] = [
        Bench::ScreenSpot,
        Bench::AndroidControlLow,
        Bench::AndroidControlHigh,
        Bench::GuiOdyssey,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            Bench::ScreenSpot => "screenspot",
            Bench::AndroidControlLow => "androidcontrol-low",
            Bench::AndroidControlHigh => "androidcontrol-high",
            Bench::GuiOdyssey => "guiodyssey",
        }
    }

    pub fn parse(name: &str) -> Option<Bench> {
        Bench::ALL.into_iter().find(|b| b.as_str() == name)
    }

    /// The matching rules each benchmark is published with (see [`metrics::Rules::preset`]).
    pub fn default_rules(self) -> &'static str {
        match self {
            Bench::ScreenSpot => "screenspot",
            Bench::AndroidControlLow | Bench::AndroidControlHigh => "os-atlas",
            Bench::GuiOdyssey => "guiodyssey",
        }
    }

    /// Whether the benchmark is a sequence of steps per episode (episode success is defined).
    pub fn has_episodes(self) -> bool {
        self != Bench::ScreenSpot
    }

    /// Loads the benchmark's released files from `dir`.
    pub fn load(self, dir: &Path) -> Result<Dataset, EvalError> {
        match self {
            Bench::ScreenSpot => screenspot::load(dir),
            Bench::AndroidControlLow => android_control::load(dir, android_control::Level::Low),
            Bench::AndroidControlHigh => android_control::load(dir, android_control::Level::High),
            Bench::GuiOdyssey => odyssey::load(dir),
        }
    }
}

impl std::fmt::Display for Bench {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Where a step's screenshot lives: a file beside the annotations (ScreenSpot, GUIOdyssey) or
/// PNG bytes inside the record (AndroidControl's TFRecords).
#[derive(Clone, Debug)]
pub enum Shot {
    File(PathBuf),
    Png(Arc<Vec<u8>>),
}

impl Shot {
    /// Decodes the screenshot (blocking work: callers run it off any async executor).
    pub fn decode(&self) -> Result<image::RgbaImage, EvalError> {
        match self {
            Shot::File(path) => {
                image::open(path)
                    .map(|i| i.to_rgba8())
                    .map_err(|e| EvalError::Image {
                        what: path.display().to_string(),
                        problem: e.to_string(),
                    })
            }
            Shot::Png(bytes) => image::load_from_memory(bytes)
                .map(|i| i.to_rgba8())
                .map_err(|e| EvalError::Image {
                    what: "an embedded screenshot".into(),
                    problem: e.to_string(),
                }),
        }
    }
}

/// One scored step: what the agent sees and what it should do.
#[derive(Clone, Debug)]
pub struct EvalStep {
    /// Unique within the dataset; the key of a predictions file.
    pub id: String,
    pub episode: String,
    /// Zero-based position within the episode.
    pub index: u32,
    /// Steps in the episode (episode success needs all of them).
    pub episode_len: u32,
    /// The episode's high-level goal.
    pub goal: String,
    /// The instruction the agent is given at this step (the goal, or a low-level one).
    pub instruction: String,
    pub shot: Shot,
    pub width: u32,
    pub height: u32,
    /// The UI tree, where the dataset ships one.
    pub ui: Option<Arc<Vec<UiElement>>>,
    /// The ground truth in our encoding.
    pub target: Action,
    /// The target element's box, where the dataset gives one (in-box rules need it).
    pub target_box: Option<NormBox>,
    /// The table column the step counts towards (`mobile/text`, a GUIOdyssey category, …).
    pub group: String,
}

/// A loaded benchmark.
#[derive(Clone, Debug)]
pub struct Dataset {
    pub bench: Bench,
    pub root: PathBuf,
    pub steps: Vec<EvalStep>,
}

/// Why a dataset, a predictions file or an evaluation could not be used.
#[derive(Debug, Error)]
pub enum EvalError {
    #[error("cannot {op} {path}: {source}")]
    Io {
        op: &'static str,
        path: PathBuf,
        source: std::io::Error,
    },
    /// A malformed file: which file, which field (`entry 12: bbox`), what is wrong.
    #[error("{path}: {field}: {problem}")]
    Field {
        path: PathBuf,
        field: String,
        problem: String,
    },
    #[error("screenshot {what}: {problem}")]
    Image { what: String, problem: String },
    #[error("{0}")]
    Policy(#[from] crate::inference::policy::PolicyError),
    #[error("{0}")]
    Emulator(#[from] crate::emulator::env::EmulatorError),
    #[error("writing results: {0}")]
    Output(String),
    #[error("the online suite: {0}")]
    Online(String),
}

impl EvalError {
    pub(crate) fn io(op: &'static str, path: &Path) -> impl FnOnce(std::io::Error) -> EvalError {
        let path = path.to_path_buf();
        move |source| EvalError::Io { op, path, source }
    }

    pub(crate) fn field(path: &Path, field: impl Into<String>, problem: impl Into<String>) -> Self {
        EvalError::Field {
            path: path.to_path_buf(),
            field: field.into(),
            problem: problem.into(),
        }
    }
}

/// Reads and parses a JSON file, naming the file on failure.
pub(crate) fn read_json(path: &Path) -> Result<serde_json::Value, EvalError> {
    let bytes = std::fs::read(path).map_err(EvalError::io("read", path))?;
    serde_json::from_slice(&bytes)
        .map_err(|e| EvalError::field(path, "(whole file)", format!("not valid JSON: {e}")))
}

/// Field accessors that name the file and the field path on every failure.
pub(crate) struct Fields<'a> {
    pub path: &'a Path,
    pub at: String,
    pub v: &'a serde_json::Value,
}

impl<'a> Fields<'a> {
    pub fn new(path: &'a Path, at: impl Into<String>, v: &'a serde_json::Value) -> Fields<'a> {
        Fields {
            path,
            at: at.into(),
            v,
        }
    }

    fn name(&self, key: &str) -> String {
        if self.at.is_empty() {
            key.to_string()
        } else {
            format!("{}: {key}", self.at)
        }
    }

    pub fn get(&self, key: &str) -> Result<&'a serde_json::Value, EvalError> {
        self.v
            .get(key)
            .ok_or_else(|| EvalError::field(self.path, self.name(key), "missing"))
    }

    pub fn str(&self, key: &str) -> Result<&'a str, EvalError> {
        self.get(key)?
            .as_str()
            .ok_or_else(|| EvalError::field(self.path, self.name(key), "expected a string"))
    }

    pub fn num(&self, key: &str) -> Result<f64, EvalError> {
        self.get(key)?
            .as_f64()
            .ok_or_else(|| EvalError::field(self.path, self.name(key), "expected a number"))
    }

    pub fn nums(&self, key: &str, n: usize) -> Result<Vec<f64>, EvalError> {
        let bad = || EvalError::field(self.path, self.name(key), format!("expected {n} numbers"));
        let arr = self.get(key)?.as_array().ok_or_else(bad)?;
        let out: Vec<f64> = arr.iter().filter_map(serde_json::Value::as_f64).collect();
        if out.len() != n || arr.len() != n {
            return Err(bad());
        }
        Ok(out)
    }

    pub fn problem(&self, key: &str, problem: impl Into<String>) -> EvalError {
        EvalError::field(self.path, self.name(key), problem)
    }
}
