//! Results: tallies per table column, the paper's table printed, and the files a user keeps
//! (`report.json` with every count, `table.csv` with the printed row, `steps.csv` with one
//! verdict per step).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::action::Action;

use super::metrics::{Rules, StepVerdict};
use super::{Bench, Dataset, EvalError};

/// Counts behind the accuracies of one column.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Tally {
    pub steps: u64,
    pub type_ok: u64,
    /// Steps whose ground truth touches a point, and of those, the ones hit.
    pub grounding_steps: u64,
    pub grounding_ok: u64,
    pub success: u64,
}

fn pct(num: u64, den: u64) -> Option<f64> {
    (den > 0).then(|| 100.0 * num as f64 / den as f64)
}

impl Tally {
    pub fn add(&mut self, v: &StepVerdict) {
        self.steps += 1;
        self.type_ok += u64::from(v.type_ok);
        if let Some(g) = v.grounding {
            self.grounding_steps += 1;
            self.grounding_ok += u64::from(g);
        }
        self.success += u64::from(v.success);
    }

    pub fn type_accuracy(&self) -> Option<f64> {
        pct(self.type_ok, self.steps)
    }

    pub fn grounding_accuracy(&self) -> Option<f64> {
        pct(self.grounding_ok, self.grounding_steps)
    }

    pub fn step_success(&self) -> Option<f64> {
        pct(self.success, self.steps)
    }
}

/// One step's outcome.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StepResult {
    pub id: String,
    pub episode: String,
    pub group: String,
    pub target: Action,
    pub predicted: Option<Action>,
    pub verdict: StepVerdict,
}

/// A scored benchmark.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Report {
    pub bench: Bench,
    pub rules: Rules,
    /// Who answered (`oracle`, `random`, `predictions:<file>`, a policy's name).
    pub agent: String,
    pub total: Tally,
    pub groups: BTreeMap<String, Tally>,
    /// Episodes, and those with every step successful (GUIOdyssey's `check_SR`).
    pub episodes: u64,
    pub episodes_succeeded: u64,
    /// Prediction lines that could not be used (each a miss for its step).
    pub unparsable: Vec<LineError>,
    /// Predictions for ids the dataset does not have.
    pub unknown_ids: usize,
    /// Steps with no usable prediction.
    pub missing: u64,
    #[serde(skip)]
    pub results: Vec<StepResult>,
}

impl Report {
    pub fn build(
        ds: &Dataset,
        rules: &Rules,
        results: Vec<StepResult>,
        unparsable: Vec<LineError>,
        unknown_ids: usize,
    ) -> Report {
        let mut total = Tally::default();
        let mut groups: BTreeMap<String, Tally> = BTreeMap::new();
        let mut episodes: BTreeMap<&str, bool> = BTreeMap::new();
        let mut missing = 0;
        for r in &results {
            total.add(&r.verdict);
            groups.entry(r.group.clone()).or_default().add(&r.verdict);
            let ok = episodes.entry(r.episode.as_str()).or_insert(true);
            *ok &= r.verdict.success;
            missing += u64::from(r.predicted.is_none());
        }
        Report {
            bench: ds.bench,
            rules: rules.clone(),
            agent: String::new(),
            total,
            groups,
            episodes: episodes.len() as u64,
            episodes_succeeded: episodes.values().filter(|ok| **ok).count() as u64,
            unparsable,
            unknown_ids,
            missing,
            results,
        }
    }

    pub fn episode_success(&self) -> Option<f64> {
        pct(self.episodes_succeeded, self.episodes)
    }

    /// The paper's columns for this benchmark, in order (`None` prints as `-`).
    pub fn columns(&self) -> Vec<(String, Option<f64>)> {
        match self.bench {
            Bench::ScreenSpot => {
                let mut cols = Vec::new();
                for platform in super::screenspot::PLATFORMS {
                    for kind in ["text", "icon"] {
                        let acc = self
                            .groups
                            .get(&format!("{platform}/{kind}"))
                            .and_then(Tally::grounding_accuracy);
                        cols.push((format!("{} {}", title(platform), title(kind)), acc));
                    }
                }
                cols.push(("Avg".into(), self.total.grounding_accuracy()));
                cols
            }
            _ => vec![
                ("Type".into(), self.total.type_accuracy()),
                ("Grounding".into(), self.total.grounding_accuracy()),
                ("SR".into(), self.total.step_success()),
                ("Episode SR".into(), self.episode_success()),
            ],
        }
    }

    /// The table as printed: a header, the row, and the counts behind it.
    pub fn table(&self) -> String {
        let cols = self.columns();
        let mut head = format!("{:<24}", "agent");
        let mut row = format!("{:<24}", truncate(&self.agent, 24));
        for (name, v) in &cols {
            let w = name.len().max(6);
            head.push_str(&format!(" {name:>w$}"));
            let cell = v.map_or("-".to_string(), |v| format!("{v:.1}"));
            row.push_str(&format!(" {cell:>w$}"));
        }
        let mut out = format!(
            "{} ({} steps, {} episodes; rules {}: click {}, text {})\n{head}\n{row}\n",
            self.bench,
            self.total.steps,
            self.episodes,
            self.rules.name,
            self.rules.click.as_str(),
            self.rules.text.as_str()
        );
        if self.missing > 0 || !self.unparsable.is_empty() || self.unknown_ids > 0 {
            out.push_str(&format!(
                "{} steps without a usable prediction; {} unparsable lines; {} predictions for unknown ids\n",
                self.missing,
                self.unparsable.len(),
                self.unknown_ids
            ));
            for e in self.unparsable.iter().take(10) {
                out.push_str(&format!("  line {}: {}\n", e.line, e.error));
            }
        }
        out
    }

    /// Writes `report.json`, `table.csv` and `steps.csv` under `dir`; returns their paths.
    pub fn write(&self, dir: &Path) -> Result<Vec<PathBuf>, EvalError> {
        std::fs::create_dir_all(dir).map_err(EvalError::io("create directory", dir))?;
        let out = |e: &dyn std::fmt::Display| EvalError::Output(e.to_string());
        let json = dir.join("report.json");
        let body = serde_json::to_vec_pretty(self).map_err(|e| out(&e))?;
        std::fs::write(&json, body).map_err(EvalError::io("write", &json))?;

        let table = dir.join("table.csv");
        let mut w = csv::Writer::from_path(&table).map_err(|e| out(&e))?;
        let cols = self.columns();
        let mut header = vec!["bench".to_string(), "agent".into(), "rules".into()];
        header.extend(cols.iter().map(|(n, _)| n.clone()));
        w.write_record(&header).map_err(|e| out(&e))?;
        let mut rec = vec![
            self.bench.to_string(),
            self.agent.clone(),
            self.rules.name.clone(),
        ];
        rec.extend(
            cols.iter()
                .map(|(_, v)| v.map_or(String::new(), |v| format!("{v:.2}"))),
        );
        w.write_record(&rec).map_err(|e| out(&e))?;
        w.flush().map_err(|e| out(&e))?;

        let steps = dir.join("steps.csv");
        let mut w = csv::Writer::from_path(&steps).map_err(|e| out(&e))?;
        w.write_record([
            "id",
            "episode",
            "group",
            "target",
            "predicted",
            "type_ok",
            "grounding",
            "success",
            "reason",
        ])
        .map_err(|e| out(&e))?;
        for r in &self.results {
            let pred = r.predicted.as_ref().map_or(String::new(), |a| {
                serde_json::to_string(a).unwrap_or_default()
            });
            let target = serde_json::to_string(&r.target).unwrap_or_default();
            let grounding = r.verdict.grounding.map_or(String::new(), |g| g.to_string());
            w.write_record([
                r.id.as_str(),
                r.episode.as_str(),
                r.group.as_str(),
                target.as_str(),
                pred.as_str(),
                if r.verdict.type_ok { "true" } else { "false" },
                grounding.as_str(),
                if r.verdict.success { "true" } else { "false" },
                r.verdict.reason.as_str(),
            ])
            .map_err(|e| out(&e))?;
        }
        w.flush().map_err(|e| out(&e))?;
        Ok(vec![json, table, steps])
    }
}

fn title(s: &str) -> String {
    let mut c = s.chars();
    c.next()
        .map(|f| f.to_uppercase().collect::<String>() + c.as_str())
        .unwrap_or_default()
}

fn truncate(s: &str, n: usize) -> String {
    if s.chars().count() <= n {
        s.to_string()
    } else {
        s.chars().take(n - 1).collect::<String>() + "…"
    }
}

/// A line of a predictions file that could not be used.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LineError {
    /// 1-based line number.
    pub line: usize,
    pub id: Option<String>,
    pub error: String,
}
