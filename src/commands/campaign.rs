//! `segactl campaign run|status|report`: the paper's multi-round self-evolution loop
//! (appendix "Performance Across Multiple Rounds") from a scenario file. Round r plays the
//! current model through TTME, builds D_ground and D_evolve (with D_GS) from what it played,
//! trains Stage I SFT then Stage II GRPO on them, and evaluates the result on the held-out
//! SimWorld suite; round r + 1 starts from those weights and the grown memory. Round 0
//! evaluates the base model.

mod phase;
mod results;
mod runner;
pub(crate) mod scenario;
mod telemetry;

use std::path::PathBuf;

use anyhow::Context;
use clap::Subcommand;

use phase::Layout;
use scenario::{Ablation, Scenario, Variant};

#[derive(Debug, Subcommand)]
pub enum CampaignCommand {
    /// Run a scenario's campaign into --out; the same command continues a killed one at the
    /// phase it was in.
    Run {
        /// The scenario file (`scenarios/smoke.toml`).
        scenario: PathBuf,
        /// The campaign directory.
        #[arg(long)]
        out: PathBuf,
        /// Also run the campaign with these parts of SE-GA left out, same seeds
        /// (`no_ttme`, `no_goal_shift`, `no_stage2`; comma-separated for one variant with
        /// several, repeated for several variants).
        #[arg(long)]
        ablate: Vec<String>,
        /// Campaign metrics (round, phase, per-round success) here, or `off`.
        #[arg(long, default_value = "127.0.0.1:9466")]
        metrics_addr: String,
        /// No progress bars from the rollouts.
        #[arg(long)]
        quiet: bool,
    },
    /// Where a campaign stands: each round's phases, done or not, and what runs next.
    Status { dir: PathBuf },
    /// Render results.csv, results.md and success.png again from the phase markers.
    Report { dir: PathBuf },
}

fn load(dir: &std::path::Path) -> anyhow::Result<(Layout, Scenario)> {
    let layout = Layout {
        root: dir.to_path_buf(),
    };
    let text = std::fs::read_to_string(layout.scenario()).with_context(|| {
        format!(
            "{} is not a campaign directory (no campaign.json)",
            dir.display()
        )
    })?;
    let scenario = serde_json::from_str(&text)
        .with_context(|| format!("{} is damaged", layout.scenario().display()))?;
    Ok((layout, scenario))
}

pub fn run(cmd: CampaignCommand) -> anyhow::Result<()> {
    match cmd {
        CampaignCommand::Run {
            scenario,
            out,
            ablate,
            metrics_addr,
            quiet,
        } => {
            let mut s = Scenario::load(&scenario)?;
            for a in &ablate {
                let set = a
                    .split(',')
                    .map(|x| Ablation::parse(x.trim()))
                    .collect::<anyhow::Result<Vec<_>>>()
                    .context("--ablate")?;
                let v = Variant::of(&set);
                if !s.variants.iter().any(|w| w.name == v.name) {
                    s.variants.push(v);
                }
            }
            s.check()?;
            if let Some(addr) = super::rollout::install_metrics(&metrics_addr)? {
                eprintln!("campaign metrics: http://{addr}/metrics");
            }
            let out = std::path::absolute(&out).context("resolving --out")?;
            let runner = runner::Runner {
                variants: s.variants.clone(),
                scenario: s,
                layout: Layout { root: out },
                exe: std::env::current_exe().context("finding the segactl binary")?,
                quiet,
            };
            runner.run()?;
            for p in results::write(&runner.layout, &runner.scenario)? {
                outln!("wrote {}", p.display())?;
            }
            Ok(())
        }
        CampaignCommand::Status { dir } => {
            let (layout, s) = load(&dir)?;
            out!("{}", results::status(&layout, &s)?)?;
            Ok(())
        }
        CampaignCommand::Report { dir } => {
            let (layout, s) = load(&dir)?;
            for p in results::write(&layout, &s)? {
                outln!("wrote {}", p.display())?;
            }
            Ok(())
        }
    }
}
