//! Scoring a [`Dataset`]: by replaying its ground truth (the ceiling, which must score 100%),
//! by asking any [`Policy`] step by step (teacher forcing: every step starts from the dataset's
//! screenshot, whatever the policy did before), or by reading another system's predictions.
//!
//! A predictions file is JSONL, one line per step: `{"id": "<step id>", "action": <our Action
//! JSON>}`. A line that does not parse is a miss for its step (when its id can be read) and is
//! reported; it never stops the evaluation.

use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;

use serde::Deserialize;

use crate::action::Action;
use crate::inference::policy::Policy;
use crate::observation::Observation;
use crate::task::{splitmix64, TaskInstance};

use super::metrics::{judge, Rules, StepVerdict};
use super::report::{Report, StepResult};
use super::{Bench, Dataset, EvalError, EvalStep};

/// Who answers each step.
pub enum Agent<'a> {
    /// The ground truth itself: the oracle of an offline benchmark.
    Replay,
    /// Any policy; `begin` is called per episode (per step for AndroidControl-Low, whose
    /// instruction changes each step).
    Policy(&'a mut dyn Policy),
    Predictions(&'a Predictions),
}

pub use super::report::LineError;

/// A parsed predictions file.
#[derive(Clone, Debug, Default)]
pub struct Predictions {
    pub by_id: HashMap<String, Action>,
    /// Ids whose line was present but unusable, with the line number.
    pub bad_ids: HashMap<String, usize>,
    pub errors: Vec<LineError>,
}

/// Extra fields (a raw model output, timings) are allowed and ignored.
#[derive(Deserialize)]
struct Line {
    id: String,
    action: serde_json::Value,
}

impl Predictions {
    /// Parses JSONL text; only the file itself being unreadable is an error.
    pub fn parse(text: &str) -> Predictions {
        let mut p = Predictions::default();
        for (n, raw) in text.lines().enumerate() {
            let line = n + 1;
            if raw.trim().is_empty() {
                continue;
            }
            let fail = |p: &mut Predictions, id: Option<String>, error: String| {
                if let Some(id) = &id {
                    p.bad_ids.entry(id.clone()).or_insert(line);
                }
                p.errors.push(LineError { line, id, error });
            };
            let parsed: Line = match serde_json::from_str(raw) {
                Ok(l) => l,
                Err(e) => {
                    // Recover the id if the line is JSON with one, so its step is named.
                    let id = serde_json::from_str::<serde_json::Value>(raw)
                        .ok()
                        .and_then(|v| v["id"].as_str().map(str::to_string));
                    fail(
                        &mut p,
                        id,
                        format!("not a {{\"id\", \"action\"}} object: {e}"),
                    );
                    continue;
                }
            };
            if p.by_id.contains_key(&parsed.id) || p.bad_ids.contains_key(&parsed.id) {
                fail(
                    &mut p,
                    None,
                    format!("duplicate id {:?} (the first line counts)", parsed.id),
                );
                continue;
            }
            match Action::from_json(&parsed.action.to_string()) {
                Ok(a) => {
                    p.by_id.insert(parsed.id, a);
                }
                Err(e) => fail(&mut p, Some(parsed.id), format!("action: {e}")),
            }
        }
        p
    }

    pub fn read(path: &Path) -> Result<Predictions, EvalError> {
        let text = std::fs::read_to_string(path).map_err(EvalError::io("read", path))?;
        Ok(Predictions::parse(&text))
    }
}

/// Writes the ground truth as a predictions file (a starting point for other systems' output,
/// and what the replay scores).
pub fn ground_truth_jsonl(ds: &Dataset) -> String {
    let mut out = String::new();
    for s in &ds.steps {
        let line = serde_json::json!({"id": s.id, "action": s.target});
        out.push_str(&line.to_string());
        out.push('\n');
    }
    out
}

/// Scores every step of `ds` under `rules`.
pub fn evaluate(ds: &Dataset, agent: Agent<'_>, rules: &Rules) -> Result<Report, EvalError> {
    let mut results = Vec::with_capacity(ds.steps.len());
    let mut unparsable = Vec::new();
    let mut unknown_ids = 0;
    match agent {
        Agent::Replay => {
            for s in &ds.steps {
                results.push(scored(rules, s, Some(s.target.clone()), ""));
            }
        }
        Agent::Predictions(p) => {
            for s in &ds.steps {
                let pred = p.by_id.get(&s.id).cloned();
                let why = match (&pred, p.bad_ids.get(&s.id)) {
                    (Some(_), _) => String::new(),
                    (None, Some(line)) => format!("unparsable prediction (line {line})"),
                    (None, None) => "no prediction".into(),
                };
                results.push(scored(rules, s, pred, &why));
            }
            unparsable = p.errors.clone();
            let known: std::collections::HashSet<&str> =
                ds.steps.iter().map(|s| s.id.as_str()).collect();
            unknown_ids = p
                .by_id
                .keys()
                .filter(|k| !known.contains(k.as_str()))
                .count();
        }
        Agent::Policy(policy) => {
            let mut current: Option<&str> = None;
            for s in &ds.steps {
                let fresh =
                    ds.bench == Bench::AndroidControlLow || current != Some(s.episode.as_str());
                if fresh {
                    policy.begin(&instance(ds.bench, s))?;
                    current = Some(s.episode.as_str());
                }
                let obs = Observation {
                    screenshot: Arc::new(s.shot.decode()?),
                    ui: s.ui.clone(),
                    foreground: None,
                    time_ms: 0,
                };
                match policy.act(&obs) {
                    Ok(a) => results.push(scored(rules, s, Some(a), "")),
                    Err(e) => results.push(scored(rules, s, None, &format!("policy failed: {e}"))),
                }
            }
        }
    }
    Ok(Report::build(ds, rules, results, unparsable, unknown_ids))
}

/// The grounding accuracy the uniform [`crate::inference::policy::RandomPolicy`] is expected to
/// reach under an in-box rule: it picks each action kind with probability 1/|kinds| and a
/// uniform point, so a step is hit with probability (target box area)/|kinds|. `None` when the
/// rule or the data has no boxes to reason with.
pub fn random_grounding_floor(ds: &Dataset, rules: &Rules) -> Option<f64> {
    if rules.click != super::metrics::ClickRule::InBox {
        return None;
    }
    let kinds = crate::action::ActionKind::ALL.len() as f64;
    let areas: Vec<f64> = ds
        .steps
        .iter()
        .filter(|s| matches!(s.target, Action::Click { .. } | Action::LongPress { .. }))
        .map(|s| s.target_box.map_or(0.0, |b| f64::from(b.area())))
        .collect();
    (!areas.is_empty()).then(|| 100.0 * areas.iter().sum::<f64>() / areas.len() as f64 / kinds)
}

fn scored(rules: &Rules, s: &EvalStep, pred: Option<Action>, why: &str) -> StepResult {
    let verdict = match &pred {
        Some(p) => judge(rules, &s.target, s.target_box.as_ref(), p),
        None => StepVerdict::miss(&s.target, why),
    };
    StepResult {
        id: s.id.clone(),
        episode: s.episode.clone(),
        group: s.group.clone(),
        target: s.target.clone(),
        predicted: pred,
        verdict,
    }
}

/// The task instance a policy sees for an offline step: the instruction, and the goal and step
/// instruction in `params` for policies that want both.
fn instance(bench: Bench, s: &EvalStep) -> TaskInstance {
    let mut seed = 0u64;
    for b in s.episode.bytes() {
        seed = splitmix64(seed ^ u64::from(b));
    }
    TaskInstance {
        template: format!("offline.{}", bench.as_str()),
        index: s.index,
        seed,
        instruction: s.instruction.clone(),
        complexity: 1,
        step_budget: s.episode_len.max(1),
        family: bench.as_str().to_string(),
        kinds: Vec::new(),
        apps: Vec::new(),
        params: serde_json::json!({"goal": s.goal, "step_instruction": s.instruction, "episode": s.episode}),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn predictions_keep_going_past_bad_lines() {
        let text = concat!(
            "{\"id\": \"a\", \"action\": {\"type\": \"click\", \"x\": 0.5, \"y\": 0.5}}\n",
            "not json at all\n",
            "{\"id\": \"b\", \"action\": {\"type\": \"click\", \"x\": 1.5, \"y\": 0.5}}\n",
            "\n",
            "{\"id\": \"c\", \"action\": {\"type\": \"fly\"}}\n",
            "{\"id\": \"a\", \"action\": {\"type\": \"wait\"}}\n",
            "{\"id\": \"d\", \"action\": {\"type\": \"navigate_back\"}}\n",
        );
        let p = Predictions::parse(text);
        assert_eq!(p.by_id.len(), 2, "a and d parse");
        assert_eq!(
            p.by_id["a"],
            Action::click(0.5, 0.5),
            "the first line of a duplicate counts"
        );
        let lines: Vec<usize> = p.errors.iter().map(|e| e.line).collect();
        assert_eq!(lines, vec![2, 3, 5, 6]);
        assert_eq!(p.bad_ids.get("b"), Some(&3));
        assert!(
            p.errors[1].error.contains("outside [0, 1]"),
            "{:?}",
            p.errors[1]
        );
        assert_eq!(p.errors[2].id.as_deref(), Some("c"));
    }
}
