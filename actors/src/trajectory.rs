//! Steps, trajectories and episode records, and the run directory they live in.
//!
//! ```text
//! runs/<id>/manifest.json          the run's config, seeds and policy
//! runs/<id>/episodes.jsonl         one EpisodeRecord per line, appended and fsynced
//! runs/<id>/relabels.jsonl         one hindsight Relabel per line (D_GS), appended and fsynced
//! runs/<id>/shots/<episode>/<step>.png
//! ```
//!
//! Both logs are append-only. A process killed mid-write leaves at most one torn last line;
//! [`read_jsonl`] detects and reports it instead of failing, so a run can resume.

use std::fs::{self, OpenOptions};
use std::io::{self, BufRead, BufReader, Write};
use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::action::Action;
use crate::task::TaskInstance;

/// One step of an episode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Step {
    pub index: u32,
    pub action: Action,
    /// The policy's raw output, when it produced text (a model's answer).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub output: Option<String>,
    /// Whether the output parsed into a valid action (scripted policies always do).
    #[serde(default = "yes")]
    pub format_ok: bool,
    /// Why the output did not parse, when it did not (the step then played a `wait`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub format_error: Option<String>,
    /// Whether the action changed anything.
    pub effective: bool,
    /// Device time at the observation the action was chosen on.
    pub time_ms: u64,
    /// Device time the action took.
    pub elapsed_ms: u64,
    /// The version of the policy that chose it.
    #[serde(default)]
    pub policy_version: u64,
    /// The observation's screenshot, relative to the run directory, when recorded.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub screenshot: Option<String>,
    /// The label of the element the action touched, when the UI tree names one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub target: Option<String>,
    /// A short summary of the screen the action was chosen on (app › title).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub screen: Option<String>,
    /// The screen's accessibility text as a `{screen}` prompt slot shows it, when the policy
    /// was a model and the screen had a UI tree (datasets and training prompts rebuild the
    /// slot from it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub screen_text: Option<String>,
    /// The memories the step's prompt held (ids in the memory directory).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub memory: Option<StepMemory>,
    /// Each generated token's log-probability under the policy that chose the step (GRPO's
    /// π_old), when the policy is a model, in-process or behind an engine.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub logprobs: Option<Vec<f32>>,
}

/// Which long-term memories a step saw: ids of semantic and experiential entries, and their
/// texts as the prompt showed them (C^sem's rules, C^exp's summaries, best first), so that a
/// dataset built from the step trains on the prompt the policy was given.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct StepMemory {
    pub semantic: Vec<u64>,
    pub experiential: Vec<u64>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub rules: Vec<String>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub experiences: Vec<String>,
}

fn yes() -> bool {
    true
}

impl Step {
    /// A step with nothing but its action recorded (effective, well-formed, at time 0): what a
    /// dataset row or a test rebuilds.
    pub fn of_action(index: u32, action: Action) -> Step {
        Step {
            index,
            action,
            output: None,
            format_ok: true,
            format_error: None,
            effective: true,
            time_ms: 0,
            elapsed_ms: 0,
            policy_version: 0,
            screenshot: None,
            target: None,
            screen: None,
            screen_text: None,
            memory: None,
            logprobs: None,
        }
    }
}

/// How an episode ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    /// Declared complete and the success check passed.
    Success,
    /// Declared complete (or infeasible) and the check failed.
    Failure,
    /// The step budget ran out before the agent declared anything.
    BudgetExhausted,
    /// The environment or policy failed and the episode could not be retried.
    Error,
}

impl Outcome {
    pub fn as_str(self) -> &'static str {
        match self {
            Outcome::Success => "success",
            Outcome::Failure => "failure",
            Outcome::BudgetExhausted => "budget_exhausted",
            Outcome::Error => "error",
        }
    }
}

/// An instruction and the steps taken towards it: an episode's trajectory, or a prefix of it
/// relabelled with the sub-goal it reached (hindsight goal-shifting).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Trajectory {
    pub instruction: String,
    pub steps: Vec<Step>,
}

impl Trajectory {
    /// The actions of its steps, in order.
    pub fn actions(&self) -> Vec<Action> {
        self.steps.iter().map(|s| s.action.clone()).collect()
    }

    /// The first `n` steps under another instruction.
    pub fn relabelled_prefix(&self, n: usize, instruction: &str) -> Trajectory {
        Trajectory {
            instruction: instruction.to_string(),
            steps: self.steps.iter().take(n).cloned().collect(),
        }
    }
}

/// A finished episode, as recorded.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    /// Unique within a run: `<template>#<index>/<replica>`.
    pub episode_id: String,
    pub task: TaskInstance,
    /// The replica within its group (GRPO collects G replicas of a task).
    #[serde(default)]
    pub replica: u32,
    pub policy: String,
    pub steps: Vec<Step>,
    pub outcome: Outcome,
    /// The success check's score (partial credit for composite tasks).
    pub score: f32,
    pub reward: f32,
    /// The agent's final answer (`complete` with an answer).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub answer: Option<String>,
    /// Whether the agent itself declared the episode finished.
    pub completed: bool,
    /// Which parts of the check held.
    #[serde(default)]
    pub parts: Vec<(String, bool)>,
    /// Sub-goals of the task reached, each with the first step after which it held (verified
    /// by the Verifier: replayed on SimWorld, per-step probes on adb).
    #[serde(default)]
    pub subgoals: Vec<SubgoalReached>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    /// Wall-clock duration of the episode.
    #[serde(default)]
    pub wall_ms: u64,
    /// The cluster node whose device played it; absent for the head's own devices.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub node: Option<String>,
}

/// A sub-goal an episode reached: the prefix `steps[0..=step]` left the device in a state
/// where the sub-goal holds (and it did not hold on the initial state).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SubgoalReached {
    /// The sub-goal's name within its task (`clock_open`).
    pub name: String,
    /// The instruction that asks for exactly this sub-goal ("Open the Clock app.").
    pub instruction: String,
    /// k: the index of the step after which it first held.
    pub step: u32,
}

impl EpisodeRecord {
    /// The actions of its steps, in order (what a replay plays again).
    pub fn actions(&self) -> Vec<Action> {
        self.steps.iter().map(|s| s.action.clone()).collect()
    }

    /// An episode's record before it is judged: its steps, an `Error` outcome and no score
    /// (the Verifier, or the synchronous loop, fills the outcome in).
    pub fn draft(
        episode_id: String,
        task: TaskInstance,
        replica: u32,
        policy: String,
        steps: Vec<Step>,
    ) -> EpisodeRecord {
        EpisodeRecord {
            episode_id,
            task,
            replica,
            policy,
            steps,
            outcome: Outcome::Error,
            score: 0.0,
            reward: 0.0,
            answer: None,
            completed: false,
            parts: Vec::new(),
            subgoals: Vec::new(),
            error: None,
            wall_ms: 0,
            node: None,
        }
    }

    /// The episode's trajectory under its own instruction.
    pub fn trajectory(&self) -> Trajectory {
        Trajectory {
            instruction: self.task.instruction.clone(),
            steps: self.steps.clone(),
        }
    }
}

/// Errors reading or writing a run directory.
#[derive(Debug, Error)]
pub enum RunDirError {
    #[error("{op} {path}: {source}")]
    Io {
        op: &'static str,
        path: PathBuf,
        source: io::Error,
    },
    #[error("{path} line {line}: not a valid record: {detail}")]
    Corrupt {
        path: PathBuf,
        line: usize,
        detail: String,
    },
}

/// The layout of a run directory.
#[derive(Clone, Debug)]
pub struct RunDir {
    pub root: PathBuf,
}

impl RunDir {
    pub fn new(root: impl Into<PathBuf>) -> RunDir {
        RunDir { root: root.into() }
    }

    pub fn manifest(&self) -> PathBuf {
        self.root.join("manifest.json")
    }

    pub fn episodes(&self) -> PathBuf {
        self.root.join("episodes.jsonl")
    }

    /// `outcome.json`: how the last session of the run ended (restarts by actor and cause).
    pub fn outcome(&self) -> PathBuf {
        self.root.join("outcome.json")
    }

    /// The hindsight relabels (D_GS) of the run's failed episodes.
    pub fn relabels(&self) -> PathBuf {
        self.root.join("relabels.jsonl")
    }

    /// `shots/<episode>/<step>.png`, relative to the root (episode ids are made path-safe).
    pub fn shot_relative(episode_id: &str, step: u32) -> String {
        let safe: String = episode_id
            .chars()
            .map(|c| {
                if c.is_ascii_alphanumeric() || c == '.' || c == '-' {
                    c
                } else {
                    '_'
                }
            })
            .collect();
        format!("shots/{safe}/{step:03}.png")
    }

    pub fn create(&self) -> Result<(), RunDirError> {
        fs::create_dir_all(self.root.join("shots")).map_err(|source| RunDirError::Io {
            op: "create run directory",
            path: self.root.clone(),
            source,
        })
    }
}

/// What reading an append-only JSONL log found.
#[derive(Debug)]
pub struct JsonlLog<T> {
    pub records: Vec<T>,
    /// Byte length of the valid prefix (truncate here before appending again).
    pub valid_len: u64,
    /// A torn last line was found and left out.
    pub torn_tail: bool,
}

impl<T> Default for JsonlLog<T> {
    fn default() -> Self {
        JsonlLog {
            records: Vec::new(),
            valid_len: 0,
            torn_tail: false,
        }
    }
}

/// What reading `episodes.jsonl` found.
pub type EpisodeLog = JsonlLog<EpisodeRecord>;

/// Reads an episode log (see [`read_jsonl`]).
pub fn read_episodes(path: &Path) -> Result<EpisodeLog, RunDirError> {
    read_jsonl(path)
}

/// Reads an append-only JSONL log. A last line without its newline that does not parse is a
/// torn write and is reported, not fatal; a bad line anywhere else is corruption and is an
/// error naming the file and line. A missing file is an empty log.
pub fn read_jsonl<T: DeserializeOwned>(path: &Path) -> Result<JsonlLog<T>, RunDirError> {
    let io_err = |op, source| RunDirError::Io {
        op,
        path: path.to_path_buf(),
        source,
    };
    let file = match fs::File::open(path) {
        Ok(f) => f,
        Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(JsonlLog::default()),
        Err(e) => return Err(io_err("open", e)),
    };
    let mut reader = BufReader::new(file);
    let mut log = JsonlLog::default();
    let mut line = String::new();
    let mut n = 0;
    loop {
        line.clear();
        let read = reader.read_line(&mut line).map_err(|e| io_err("read", e))?;
        if read == 0 {
            break;
        }
        n += 1;
        let complete = line.ends_with('\n');
        match serde_json::from_str::<T>(line.trim_end()) {
            Ok(rec) if complete => {
                log.records.push(rec);
                log.valid_len += read as u64;
            }
            Ok(_) | Err(_) if !complete => {
                log.torn_tail = true;
                break;
            }
            Ok(_) => unreachable!("complete lines are handled above"),
            Err(e) => {
                if line.trim().is_empty() {
                    log.valid_len += read as u64;
                    continue;
                }
                return Err(RunDirError::Corrupt {
                    path: path.to_path_buf(),
                    line: n,
                    detail: e.to_string(),
                });
            }
        }
    }
    Ok(log)
}

/// Appends one episode as a line and fsyncs it before returning.
pub fn append_episode(path: &Path, record: &EpisodeRecord) -> Result<(), RunDirError> {
    append_jsonl(path, record)
}

/// Appends one record as a line and fsyncs it before returning.
pub fn append_jsonl<T: Serialize>(path: &Path, record: &T) -> Result<(), RunDirError> {
    let mut line = serde_json::to_string(record).map_err(|e| RunDirError::Corrupt {
        path: path.to_path_buf(),
        line: 0,
        detail: e.to_string(),
    })?;
    line.push('\n');
    let io_err = |op, source| RunDirError::Io {
        op,
        path: path.to_path_buf(),
        source,
    };
    let mut f = OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .map_err(|e| io_err("open for append", e))?;
    f.write_all(line.as_bytes())
        .map_err(|e| io_err("append", e))?;
    f.sync_data().map_err(|e| io_err("fsync", e))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn record(id: &str) -> EpisodeRecord {
        EpisodeRecord {
            episode_id: id.into(),
            task: TaskInstance {
                template: "settings.wifi".into(),
                index: 0,
                seed: 1,
                instruction: "Turn Wi-Fi on".into(),
                complexity: 1,
                step_budget: 10,
                family: "settings".into(),
                kinds: vec![],
                apps: vec!["Settings".into()],
                params: serde_json::json!({}),
            },
            replica: 0,
            policy: "oracle".into(),
            steps: vec![Step {
                index: 0,
                action: Action::Wait,
                output: None,
                format_ok: true,
                format_error: None,
                effective: true,
                time_ms: 0,
                elapsed_ms: 1000,
                policy_version: 0,
                screenshot: Some(RunDir::shot_relative(id, 0)),
                target: None,
                screen: None,
                screen_text: None,
                memory: None,
                logprobs: None,
            }],
            outcome: Outcome::Success,
            score: 1.0,
            reward: 1.0,
            answer: None,
            completed: true,
            parts: vec![("wifi".into(), true)],
            subgoals: vec![],
            error: None,
            wall_ms: 3,
            node: None,
        }
    }

    #[test]
    fn append_read_and_torn_tail() {
        let dir = std::env::temp_dir().join(format!("sega-traj-{}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        let run = RunDir::new(&dir);
        run.create().unwrap();
        let path = run.episodes();
        append_episode(&path, &record("a#0/0")).unwrap();
        append_episode(&path, &record("a#1/0")).unwrap();
        let good = fs::metadata(&path).unwrap().len();
        // A kill mid-write leaves half a line.
        let mut f = OpenOptions::new().append(true).open(&path).unwrap();
        f.write_all(b"{\"episode_id\": \"a#2/0\", \"ta").unwrap();
        drop(f);
        let log = read_episodes(&path).unwrap();
        assert_eq!(log.records.len(), 2);
        assert!(log.torn_tail);
        assert_eq!(log.valid_len, good);
        assert_eq!(log.records[1], record("a#1/0"));
        // Corruption in the middle is an error naming the line.
        fs::write(&path, "{\"bad\": 1}\n{}\n").unwrap();
        let err = read_episodes(&path).unwrap_err().to_string();
        assert!(err.contains("line 1"), "{err}");
        fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn relabelled_prefix() {
        let t = record("a#0/0").trajectory();
        let p = t.relabelled_prefix(0, "Open Settings.");
        assert_eq!(p.instruction, "Open Settings.");
        assert!(p.steps.is_empty());
        assert_eq!(t.relabelled_prefix(5, "x").steps.len(), 1);
    }

    #[test]
    fn shot_paths_are_safe() {
        assert_eq!(
            RunDir::shot_relative("contacts.add#3/1", 7),
            "shots/contacts.add_3_1/007.png"
        );
    }
}
