//! `segactl data build`: D_ground and D_evolve (with D_GS) from run directories, in the layout
//! `sega_actors::data` documents (JSONL + PNGs + `dataset.json`), loadable by HF `datasets`
//! and by `segactl train sft|grpo --data DIR`.

use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, Subcommand};
use sega_actors::data::evolve::EvolveConfig;
use sega_actors::data::ground::GroundConfig;
use sega_actors::data::{build, BuildConfig};

use crate::cli::SimArgs;

#[derive(Debug, Subcommand)]
pub enum DataCommand {
    /// Build a dataset directory from run directories (written under a temporary name and
    /// renamed into place: nothing is left half written).
    Build(BuildArgs),
}

#[derive(Debug, Args)]
pub struct BuildArgs {
    /// Run directories to draw from (`runs/<id>`, each with episodes.jsonl, relabels.jsonl,
    /// shots/ and manifest.json).
    #[arg(long = "run", required = true)]
    runs: Vec<PathBuf>,
    /// The dataset directory to create (must not exist).
    #[arg(long)]
    out: PathBuf,
    /// D_ground's size in rows (steps); the paper: 2K.
    #[arg(long, default_value_t = 2000)]
    ground: usize,
    /// D_evolve's size in rows at most (whole trajectories); the paper: 2K.
    #[arg(long, default_value_t = 2000)]
    evolve: usize,
    /// The share of D_ground that is element grounding ("Tap 'X'."); the rest oracle steps.
    #[arg(long, default_value_t = 0.5)]
    grounding_share: f64,
    /// Element-grounding samples per screen at most.
    #[arg(long, default_value_t = 3)]
    per_screen: usize,
    /// Leave the D_GS relabels out of D_evolve (the ablation).
    #[arg(long)]
    no_gs: bool,
    /// Skip bad input (torn lines, missing screenshots, episodes of another suite) and count
    /// it in the card, instead of stopping at the first with its file and line.
    #[arg(long)]
    skip_bad: bool,
    /// Seeds the draw (instance order, sampling, grounding targets).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// The suite the runs must be of (default: the seed their manifests record).
    #[arg(long)]
    suite_seed: Option<u64>,
    /// The screen D_ground's oracle demonstrations are rendered at.
    #[command(flatten)]
    sim: SimArgs,
}

pub fn run(cmd: DataCommand) -> anyhow::Result<()> {
    match cmd {
        DataCommand::Build(a) => {
            anyhow::ensure!(
                (0.0..=1.0).contains(&a.grounding_share),
                "--grounding-share {} is not within 0..1",
                a.grounding_share
            );
            let cfg = BuildConfig {
                runs: a.runs.clone(),
                out: a.out.clone(),
                suite_seed: a.suite_seed,
                ground: GroundConfig {
                    size: a.ground,
                    grounding_share: a.grounding_share,
                    per_screen: a.per_screen,
                    screen: super::sim_config(&a.sim)?,
                    seed: a.seed,
                },
                evolve: EvolveConfig {
                    size: a.evolve,
                    include_gs: !a.no_gs,
                    skip_bad: a.skip_bad,
                    seed: a.seed,
                },
            };
            let card = build(&cfg).with_context(|| format!("building {}", a.out.display()))?;
            outln!("wrote {}", a.out.display())?;
            outln!(
                "D_ground: {} rows {:?}; D_evolve: {} rows {:?} (D_GS share {:.3}); {} duplicates removed; skipped {:?}",
                card.ground.rows,
                card.ground.by_source,
                card.evolve.rows,
                card.evolve.by_source,
                card.gs_share,
                card.duplicates_removed,
                card.skipped
            )?;
            Ok(())
        }
    }
}
