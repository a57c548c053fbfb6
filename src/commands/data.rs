//! `segactl data build`: D_ground and D_evolve (with D_GS) from run directories, in the layout
//! `sega_actors::data` documents (JSONL + PNGs + `dataset.json`), loadable by HF `datasets`
//! and by `segactl train sft|grpo --data DIR`.

use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, Subcommand};
use sega_actors::data::evolve::EvolveConfig;
use sega_actors::data::ground::GroundConfig;
use sega_actors::data::{build_with, BuildConfig, Recall};
use sega_actors::inference::model::device::DeviceSpec;
use sega_actors::memory::bank::MemoryBank;

use super::memory::MemorySettings;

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
    /// A memory directory (a rollout's `--memory`) to recall C^sem / C^exp from for D_ground's
    /// oracle rows, as a rollout on it would retrieve them (K, λ and strategy at the rollout's
    /// defaults); without it those rows' prompts hold none.
    #[arg(long, value_name = "DIR")]
    memory: Option<PathBuf>,
    /// φ for `--memory`: the MiniLM directory its rollouts used (default: the hashed n-gram
    /// fallback). The memory refuses an encoder other than the one it was written with.
    #[arg(long, value_name = "DIR", requires = "memory")]
    text_encoder: Option<PathBuf>,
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
            let mut recall = a
                .memory
                .as_deref()
                .map(|d| open_recall(d, a.text_encoder.clone()))
                .transpose()?;
            let card = build_with(&cfg, recall.as_mut().map(|r| r as &mut dyn Recall))
                .with_context(|| format!("building {}", a.out.display()))?;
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

/// The memory a rollout wrote, recalled from as the rollout retrieves.
struct BankRecall(MemoryBank);

impl Recall for BankRecall {
    fn recall(
        &mut self,
        instruction: &str,
        screenshot: &image::RgbaImage,
    ) -> Result<(Vec<String>, Vec<String>), Box<dyn std::error::Error + Send + Sync>> {
        let (context, _) = self.0.retrieve(instruction, screenshot)?;
        Ok((
            sega_actors::memory::texts(&context.semantic),
            sega_actors::memory::texts(&context.experiential),
        ))
    }
}

fn open_recall(dir: &std::path::Path, text_encoder: Option<PathBuf>) -> anyhow::Result<BankRecall> {
    anyhow::ensure!(
        sega_actors::memory::bank::is_memory_dir(dir),
        "--memory {}: not a memory directory (no memory.json)",
        dir.display()
    );
    let settings = MemorySettings {
        dir: dir.display().to_string(),
        text_encoder,
        ..MemorySettings::default()
    };
    let setup = settings
        .setup(dir, None, DeviceSpec::Cpu)?
        .context("--memory names a directory, not off")?;
    let bank = MemoryBank::open(setup.cfg, setup.text, setup.image)
        .with_context(|| format!("opening memory {}", dir.display()))?;
    Ok(BankRecall(bank))
}
