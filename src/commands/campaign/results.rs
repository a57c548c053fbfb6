//! `results.csv`, `results.md` and `success.png`, rendered from the phase markers alone, so
//! `segactl campaign report DIR` writes the same files again at any time.

use std::collections::BTreeSet;
use std::fmt::Write as _;

use serde_json::Value;

use super::phase::{read_marker, Layout, Phase};
use super::scenario::Scenario;
use super::telemetry::success;
use crate::plot::{self, Chart, Series};

/// One row of the results: a variant after a round (round 0: the base model).
#[derive(Clone, Debug, Default)]
pub struct Row {
    pub variant: String,
    pub round: u32,
    /// Marker summaries by phase, where the phase is done.
    pub phases: Vec<(Phase, Value, f64)>,
}

impl Row {
    fn get(&self, phase: Phase) -> Option<&Value> {
        self.phases
            .iter()
            .find(|(p, ..)| *p == phase)
            .map(|(_, v, _)| v)
    }

    fn wall(&self, phase: Phase) -> Option<f64> {
        self.phases
            .iter()
            .find(|(p, ..)| *p == phase)
            .map(|(.., w)| *w)
    }

    pub fn success(&self) -> Option<f64> {
        self.get(Phase::Eval).and_then(success)
    }

    /// The held-out success of one family or horizon (`group` = `by_family`/`by_horizon`).
    fn rate(&self, group: &str, key: &str) -> Option<f64> {
        rate_of(&self.get(Phase::Eval)?["online"][group][key])
    }

    /// The share of the held-out instances' sub-goals reached.
    fn subgoals(&self) -> Option<f64> {
        rate_of(&self.get(Phase::Eval)?["online"]["subgoals"])
    }
}

/// `success / episodes` of a `Rate` as `online.json` writes it; none for an empty one.
fn rate_of(r: &Value) -> Option<f64> {
    let n = r["episodes"].as_f64()?;
    (n > 0.0).then(|| r["success"].as_f64().unwrap_or(0.0) / n)
}

/// Every (variant, round) the markers describe, in scenario order.
pub fn collect(layout: &Layout, scenario: &Scenario) -> anyhow::Result<Vec<Row>> {
    let phases = [
        Phase::Rollout,
        Phase::Data,
        Phase::Sft,
        Phase::Grpo,
        Phase::Eval,
    ];
    let mut rows = Vec::new();
    let base = read_marker(&layout.marker("", 0, Phase::Eval))?;
    for v in &scenario.variants {
        let mut row0 = Row {
            variant: v.name.clone(),
            round: 0,
            ..Row::default()
        };
        if let Some(m) = &base {
            row0.phases.push((Phase::Eval, m.summary.clone(), m.wall_s));
        }
        rows.push(row0);
        for r in 1..=scenario.rounds.len() as u32 {
            let mut row = Row {
                variant: v.name.clone(),
                round: r,
                ..Row::default()
            };
            for p in phases {
                if let Some(m) = read_marker(&layout.marker(&v.name, r, p))? {
                    row.phases.push((p, m.summary, m.wall_s));
                }
            }
            rows.push(row);
        }
    }
    Ok(rows)
}

fn num(v: Option<f64>) -> String {
    v.map_or(String::new(), |x| format!("{x:.4}"))
}

fn int(v: Option<&Value>) -> String {
    v.and_then(Value::as_u64)
        .map_or(String::new(), |x| x.to_string())
}

fn keys(rows: &[Row], group: &str) -> Vec<String> {
    let mut out = BTreeSet::new();
    for r in rows {
        if let Some(Value::Object(m)) = r.get(Phase::Eval).map(|e| &e["online"][group]) {
            out.extend(m.keys().cloned());
        }
    }
    out.into_iter().collect()
}

/// The columns of `results.csv`, the `wall_*` ones last (they alone differ between two runs of
/// the same seeded campaign).
pub fn csv(rows: &[Row]) -> String {
    let families = keys(rows, "by_family");
    let horizons = keys(rows, "by_horizon");
    let mut head = vec![
        "variant",
        "round",
        "heldout_episodes",
        "heldout_success",
        "heldout_subgoals",
    ]
    .into_iter()
    .map(String::from)
    .collect::<Vec<_>>();
    head.extend(families.iter().map(|f| format!("family:{f}")));
    head.extend(horizons.iter().map(|h| format!("horizon:{h}")));
    head.extend(
        [
            "rollout_episodes",
            "rollout_success",
            "relabels",
            "ground_rows",
            "evolve_rows",
            "gs_rows",
            "sft_steps",
            "sft_loss_first",
            "sft_loss_last",
            "grpo_steps",
            "grpo_reward_first",
            "grpo_reward_last",
        ]
        .map(String::from),
    );
    head.extend(
        Phase::ROUND
            .iter()
            .map(|p| format!("wall_{}_s", p.as_str())),
    );
    let mut out = head.join(",") + "\n";
    for r in rows {
        let e = r.get(Phase::Eval);
        let ro = r.get(Phase::Rollout);
        let d = r.get(Phase::Data);
        let s = r.get(Phase::Sft);
        let g = r.get(Phase::Grpo);
        let mut cells = vec![
            r.variant.clone(),
            r.round.to_string(),
            int(e.map(|e| &e["online"]["total"]["episodes"])),
            num(r.success()),
            num(r.subgoals()),
        ];
        cells.extend(families.iter().map(|f| num(r.rate("by_family", f))));
        cells.extend(horizons.iter().map(|h| num(r.rate("by_horizon", h))));
        cells.extend([
            int(ro.map(|v| &v["episodes"])),
            int(ro.map(|v| &v["success"])),
            int(ro.map(|v| &v["relabels"])),
            int(d.map(|v| &v["ground_rows"])),
            int(d.map(|v| &v["evolve_rows"])),
            int(d.map(|v| &v["gs_rows"])),
            int(s.map(|v| &v["steps"])),
            num(s.and_then(|v| v["loss_first"].as_f64())),
            num(s.and_then(|v| v["loss_last"].as_f64())),
            int(g.map(|v| &v["steps"])),
            num(g.and_then(|v| v["reward_first"].as_f64())),
            num(g.and_then(|v| v["reward_last"].as_f64())),
        ]);
        cells.extend(
            Phase::ROUND
                .iter()
                .map(|p| r.wall(*p).map_or(String::new(), |w| format!("{w:.1}"))),
        );
        out += &(cells.join(",") + "\n");
    }
    out
}

fn pct(v: Option<f64>) -> String {
    v.map_or("—".into(), |x| format!("{:.1}%", 100.0 * x))
}

/// `results.md`: per variant the rounds, then the ablation table (each variant's last round
/// against the full campaign's), then the full campaign's last round by family.
pub fn markdown(scenario: &Scenario, rows: &[Row]) -> String {
    let mut md = format!("# Campaign `{}`\n\n", scenario.name);
    let last = scenario.rounds.len() as u32;
    for v in &scenario.variants {
        let _ = writeln!(md, "## {}\n", v.name);
        md += "| round | held-out success | sub-goals | episodes | rollout success | relabels | D_ground | D_evolve (D_GS) | SFT loss first → last | GRPO reward first → last | wall s |\n";
        md += "|---:|---:|---:|---:|---:|---:|---:|---:|---|---|---:|\n";
        for r in rows.iter().filter(|r| r.variant == v.name) {
            let g = |p: Phase, k: &str| r.get(p).map(|v| v[k].clone()).unwrap_or(Value::Null);
            let pair = |p: Phase, a: &str, b: &str| match (g(p, a).as_f64(), g(p, b).as_f64()) {
                (Some(x), Some(y)) => format!("{x:.3} → {y:.3}"),
                _ => "—".into(),
            };
            let wall = r.phases.iter().fold(0.0, |sum, (.., w)| sum + w);
            let cell = |p: Phase, k: &str| match int(Some(&g(p, k))) {
                s if s.is_empty() => "—".to_string(),
                s => s,
            };
            let held_out = int(r
                .get(Phase::Eval)
                .map(|e| &e["online"]["total"]["episodes"]));
            // "a/b" or "a (b)" of one phase's summary, "—" when the phase did not run.
            let two = |p: Phase, a: &str, b: &str, (mid, end): (&str, &str)| match r.get(p) {
                Some(_) => format!("{}{mid}{}{end}", cell(p, a), cell(p, b)),
                None => "—".into(),
            };
            let rollout = two(Phase::Rollout, "success", "episodes", ("/", ""));
            let evolve = two(Phase::Data, "evolve_rows", "gs_rows", (" (", ")"));
            let _ = writeln!(
                md,
                "| {} | {} | {} | {} | {rollout} | {} | {} | {evolve} | {} | {} | {:.0} |",
                r.round,
                pct(r.success()),
                pct(r.subgoals()),
                if held_out.is_empty() {
                    "—"
                } else {
                    &held_out
                },
                cell(Phase::Rollout, "relabels"),
                cell(Phase::Data, "ground_rows"),
                pair(Phase::Sft, "loss_first", "loss_last"),
                pair(Phase::Grpo, "reward_first", "reward_last"),
                wall
            );
        }
        md += "\n";
    }
    let at = |name: &str| rows.iter().find(|r| r.variant == name && r.round == last);
    if scenario.variants.len() > 1 {
        let _ = writeln!(md, "## Ablations (held-out success after round {last})\n");
        md += "| variant | success | vs full |\n|---|---:|---:|\n";
        let full = at("full").and_then(Row::success);
        for v in &scenario.variants {
            let s = at(&v.name).and_then(Row::success);
            let delta = match (s, full) {
                (Some(s), Some(f)) => format!("{:+.1} pt", 100.0 * (s - f)),
                _ => "—".into(),
            };
            let _ = writeln!(md, "| {} | {} | {delta} |", v.name, pct(s));
        }
        md += "\n";
    }
    // The full campaign's last evaluated round (a campaign still running has later ones).
    let evaluated = rows
        .iter()
        .rfind(|r| r.variant == "full" && r.success().is_some());
    if let Some(r) = evaluated {
        let _ = writeln!(md, "## By family and horizon (full, round {})\n", r.round);
        md += "| group | success |\n|---|---:|\n";
        for group in ["by_family", "by_horizon"] {
            for k in keys(std::slice::from_ref(r), group) {
                let _ = writeln!(md, "| {k} | {} |", pct(r.rate(group, &k)));
            }
        }
    }
    md
}

/// Writes results.csv, results.md and success.png into the campaign directory.
pub fn write(layout: &Layout, scenario: &Scenario) -> anyhow::Result<Vec<std::path::PathBuf>> {
    let rows = collect(layout, scenario)?;
    let csv_path = layout.results_csv();
    let md_path = layout.root.join("results.md");
    let png_path = layout.root.join("success.png");
    std::fs::write(&csv_path, csv(&rows))?;
    std::fs::write(&md_path, markdown(scenario, &rows))?;
    let colors = [BLUE_, RED_, GREEN_, ORANGE_, PURPLE_];
    let series = scenario
        .variants
        .iter()
        .enumerate()
        .map(|(i, v)| Series {
            label: v.name.clone(),
            points: rows
                .iter()
                .filter(|r| r.variant == v.name)
                .filter_map(|r| Some((f64::from(r.round), 100.0 * r.success()?)))
                .collect(),
            color: colors[i % colors.len()],
        })
        .collect();
    plot::line_chart(
        &png_path,
        &Chart {
            title: &format!("{}: held-out SimWorld success per round", scenario.name),
            x_label: "round",
            y_label: "success (%)",
            series,
            integer_x: true,
        },
    )?;
    Ok(vec![csv_path, md_path, png_path])
}

use plotters::style::RGBColor;
const BLUE_: RGBColor = RGBColor(31, 119, 180);
const RED_: RGBColor = RGBColor(214, 39, 40);
const GREEN_: RGBColor = RGBColor(44, 160, 44);
const ORANGE_: RGBColor = RGBColor(255, 127, 14);
const PURPLE_: RGBColor = RGBColor(148, 103, 189);

/// Where a campaign stands: each variant's rounds and phases, done or not.
pub fn status(layout: &Layout, scenario: &Scenario) -> anyhow::Result<String> {
    let mut out = String::new();
    let mut next = None;
    let base = read_marker(&layout.marker("", 0, Phase::Eval))?;
    let _ = writeln!(
        out,
        "round 0 (base model): {}",
        match &base {
            Some(m) => format!("evaluated, held-out success {}", pct(success(&m.summary))),
            None => {
                next = Some("round 0 eval".to_string());
                "not evaluated".into()
            }
        }
    );
    for v in &scenario.variants {
        for r in 1..=scenario.rounds.len() as u32 {
            let settings = v.round(scenario, r);
            let mut cells = Vec::new();
            for p in Phase::ROUND {
                let skipped = (p == Phase::Sft && !settings.sft.enabled)
                    || (p == Phase::Grpo && !settings.grpo.enabled);
                let cell = match read_marker(&layout.marker(&v.name, r, p))? {
                    Some(m) if p == Phase::Eval => format!("eval {}", pct(success(&m.summary))),
                    Some(m) => format!("{} {:.0}s", p.as_str(), m.wall_s),
                    None if skipped => format!("{} off", p.as_str()),
                    None => {
                        next.get_or_insert_with(|| {
                            format!("[{}] round {r} {}", v.name, p.as_str())
                        });
                        format!("{} …", p.as_str())
                    }
                };
                cells.push(cell);
            }
            let _ = writeln!(out, "[{}] round {r}: {}", v.name, cells.join(", "));
        }
    }
    let _ = writeln!(
        out,
        "{}",
        match next {
            Some(n) =>
                format!("next: {n} (run the same `segactl campaign run` command to continue)"),
            None => "finished".into(),
        }
    );
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn eval(success: u64, of: u64) -> Value {
        json!({"online": {"total": {"episodes": of, "success": success},
            "by_family": {"clock": {"episodes": of, "success": success}},
            "by_horizon": {"short": {"episodes": of, "success": success}},
            "subgoals": {"episodes": 2 * of, "success": success}}})
    }

    #[test]
    fn the_csv_has_one_row_per_round_and_wall_times_last() {
        let rows = vec![
            Row {
                variant: "full".into(),
                round: 0,
                phases: vec![(Phase::Eval, eval(0, 4), 3.0)],
            },
            Row {
                variant: "full".into(),
                round: 1,
                phases: vec![
                    (
                        Phase::Rollout,
                        json!({"episodes": 8, "success": 1, "relabels": 3}),
                        10.0,
                    ),
                    (
                        Phase::Data,
                        json!({"ground_rows": 40, "evolve_rows": 12, "gs_rows": 5}),
                        2.0,
                    ),
                    (
                        Phase::Sft,
                        json!({"steps": 5, "loss_first": 7.0, "loss_last": 2.5}),
                        20.0,
                    ),
                    (Phase::Eval, eval(2, 4), 3.5),
                ],
            },
        ];
        let text = csv(&rows);
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines.len(), 3);
        let head: Vec<&str> = lines[0].split(',').collect();
        let row: Vec<&str> = lines[2].split(',').collect();
        let cell = |k: &str| row[head.iter().position(|h| *h == k).unwrap()];
        assert_eq!(cell("heldout_success"), "0.5000");
        assert_eq!(cell("family:clock"), "0.5000");
        assert_eq!(cell("heldout_subgoals"), "0.2500");
        assert_eq!(cell("gs_rows"), "5");
        assert_eq!(cell("sft_loss_last"), "2.5000");
        assert_eq!(cell("grpo_steps"), "", "a phase not run is empty");
        assert_eq!(cell("wall_sft_s"), "20.0");
        let first_wall = head.iter().position(|h| h.starts_with("wall_")).unwrap();
        assert!(head[first_wall..].iter().all(|h| h.starts_with("wall_")));
    }
}
