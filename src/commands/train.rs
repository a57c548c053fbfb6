//! `segactl train sft|grpo`: MASE's two stages on a checkpoint directory. D_ground / D_evolve
//! come from a dataset directory built by `segactl data build` (`--data`), a run directory's
//! `episodes.jsonl` (`--episodes`) or oracle demonstrations played in SimWorld
//! (`--suite-seed`, `--per-template`, `--filter`). Re-running the same
//! command after a kill resumes from the newest checkpoint in `--out`, bit-identically. The
//! learner metrics (telemetry.rs) are served on `--metrics-addr` for the dashboard's Learner row.

use sega_actors::inference::model::device::DeviceSpec;
use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, Subcommand};
use sega_actors::data;
use sega_actors::emulator::sim::tasks;
use sega_actors::inference::model::lora::LoraConfig;
use sega_actors::learner::dataset::{
    from_episodes, from_simworld, from_trajectories, DemoConfig, Example,
};
use sega_actors::learner::evolve::{GrpoConfig, GrpoTrainer};
use sega_actors::learner::policy::{TrainPolicy, Trainable};
use sega_actors::learner::reward::RewardConfig;
use sega_actors::learner::schedule::{CosineSchedule, LrDecay, LrSchedule};
use sega_actors::learner::session;
use sega_actors::learner::sft::{SftConfig, SftTrainer};
use sega_actors::prompt::PromptTemplate;
use sega_actors::trajectory::read_episodes;

#[derive(Debug, Subcommand)]
pub enum TrainCommand {
    /// Stage I: grounding SFT (masked mean NLL per sample, gradient accumulation).
    Sft {
        #[command(flatten)]
        common: TrainArgs,
        /// Samples per forward (the global batch is accumulated over micro-batches).
        #[arg(long, default_value_t = 4)]
        micro_batch: usize,
        /// Optimizer steps of linear learning-rate warm-up.
        #[arg(long, default_value_t = 0)]
        warmup_steps: u64,
        /// After the warm-up: `constant` (the peak, --lr) or `cosine` (down to
        /// --lr-min-ratio × --lr at --steps).
        #[arg(long, default_value = "constant")]
        lr_decay: LrDecay,
        #[arg(long, default_value_t = 0.1)]
        lr_min_ratio: f64,
    },
    /// Stage II: self-evolution GRPO (groups of G, token-level clipped objective, KL to the base).
    Grpo {
        #[command(flatten)]
        common: TrainArgs,
        /// G: completions per context.
        #[arg(long, default_value_t = 16)]
        group_size: usize,
        #[arg(long, default_value_t = 0.001)]
        beta: f64,
        /// ε of the lower clip bound 1 − ε.
        #[arg(long, default_value_t = 0.2)]
        eps_low: f64,
        /// ε_cur's cosine schedule end points (over --steps).
        #[arg(long, default_value_t = 0.3)]
        eps_init: f64,
        #[arg(long, default_value_t = 0.2)]
        eps_end: f64,
        #[arg(long, default_value_t = 1024)]
        max_new_tokens: usize,
        #[arg(long, default_value_t = 1.0)]
        temperature: f32,
        /// The reward scheme: `paper` or `released` (Levenshtein text matching).
        #[arg(long, default_value = "paper")]
        reward: String,
    },
}

/// Flags both stages share.
#[derive(Debug, Args)]
pub struct TrainArgs {
    /// The checkpoint directory to train (and, for GRPO, π_ref).
    #[arg(long)]
    model: PathBuf,
    /// Where checkpoints and metrics.jsonl go; an existing run there is resumed.
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value_t = 100)]
    steps: u64,
    #[arg(long, default_value_t = 10)]
    checkpoint_every: u64,
    /// Checkpoints kept in `--out`, the newest ones (0: every one). A resume needs only the
    /// newest; the one before it stays in case the disk loses the newest.
    #[arg(long, default_value_t = 2)]
    keep_checkpoints: usize,
    /// Learning rate (default: the paper's, 2e-6 for SFT, 2e-5 for GRPO).
    #[arg(long)]
    lr: Option<f64>,
    /// SFT: samples per step (16). GRPO: contexts per step (16, x G completions = 256).
    #[arg(long, default_value_t = 16)]
    global_batch: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// LoRA rank (alpha = 2r, dropout 0.05, all linear layers); 0 trains every weight.
    /// Default: full for SFT, 32 for GRPO (the paper).
    #[arg(long)]
    lora_rank: Option<usize>,
    /// Training data from a run directory's episodes.jsonl instead of SimWorld oracle demos.
    #[arg(long, conflicts_with = "data")]
    episodes: Option<PathBuf>,
    /// Training data from a dataset directory (`segactl data build`): D_ground and D_evolve.
    #[arg(long)]
    data: Option<PathBuf>,
    #[arg(long, default_value_t = 7)]
    suite_seed: u64,
    #[arg(long, default_value_t = 2)]
    per_template: u32,
    /// Task templates whose names start with one of these (all when absent).
    #[arg(long)]
    filter: Vec<String>,
    /// H of the episodic window in the prompts.
    #[arg(long, default_value_t = 10)]
    horizon: usize,
    /// A prompt template JSON file (`{"system": …, "user": …}`); default: the paper's.
    #[arg(long)]
    template: Option<PathBuf>,
    /// Serve Prometheus metrics here while training (host:port, or `off`). Loopback by
    /// default, one port above `segactl rollout`'s so both can run side by side.
    #[arg(long, default_value = "127.0.0.1:9465")]
    metrics_addr: String,
    /// Leave the screenshot out of the prompts (as `segactl rollout --no-image`).
    #[arg(long)]
    no_image: bool,
    /// Where to train: cpu, cuda:N (a build with `--features cuda`) or metal.
    #[arg(long, env = "SEGACTL_DEVICE", default_value = "cpu")]
    device: DeviceSpec,
}

/// A dataset directory's rows, both splits, as examples.
fn dataset_examples(dir: &std::path::Path, horizon: usize) -> anyhow::Result<Vec<Example>> {
    let ds =
        data::read_dataset(dir).with_context(|| format!("reading dataset {}", dir.display()))?;
    let mut rows = ds.ground;
    rows.extend(ds.evolve);
    let trajectories = data::trajectories(&rows)?;
    from_trajectories(&trajectories, horizon, Some(dir))
        .context("building examples from the dataset")
}

fn examples(a: &TrainArgs) -> anyhow::Result<Vec<Example>> {
    if let Some(dir) = &a.data {
        let ex = dataset_examples(dir, a.horizon)?;
        anyhow::ensure!(
            !ex.is_empty(),
            "the dataset {} holds no rows",
            dir.display()
        );
        return Ok(ex);
    }
    let ex = match &a.episodes {
        Some(path) => {
            let log = read_episodes(path).with_context(|| format!("reading {}", path.display()))?;
            // The log's screenshots (`shots/`) sit beside it in the run directory.
            from_episodes(&log.records, a.horizon, path.parent())
                .context("building examples from the episode log")?
        }
        None => {
            let suite = tasks::suite(a.suite_seed, a.per_template, &a.filter);
            anyhow::ensure!(
                !suite.is_empty(),
                "no SimWorld template matches --filter {:?}",
                a.filter
            );
            let cfg = DemoConfig {
                horizon: a.horizon,
                ..DemoConfig::default()
            };
            from_simworld(&suite, &cfg).context("building oracle demonstrations")?
        }
    };
    anyhow::ensure!(!ex.is_empty(), "the training data holds no steps");
    Ok(ex)
}

fn policy(a: &TrainArgs, default_rank: usize) -> anyhow::Result<TrainPolicy> {
    let template = match &a.template {
        Some(p) => PromptTemplate::load(p)?,
        None => PromptTemplate::default(),
    };
    let what = match a.lora_rank.unwrap_or(default_rank) {
        0 => Trainable::Full,
        r => Trainable::Lora(LoraConfig {
            r,
            lora_alpha: 2.0 * r as f64,
            ..LoraConfig::paper()
        }),
    };
    let policy = TrainPolicy::load_on(&a.model, what, template, a.seed, a.device)
        .with_context(|| format!("loading {} for training", a.model.display()))?;
    Ok(policy.with_image(!a.no_image))
}

fn report(a: &TrainArgs, resumed: u64) -> std::io::Result<()> {
    if resumed > 0 {
        outln!("resuming {} at step {resumed}", a.out.display())?;
    }
    Ok(())
}

/// A progress bar on stderr (drawn only on a terminal): steps done of `--steps`, the last
/// step's loss (SFT) or mean reward (GRPO), and the ETA; the step metrics go to stdout.
fn progress(a: &TrainArgs, resumed: u64) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(a.steps);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{bar:30} {pos}/{len} steps  {msg}  [{elapsed_precise}, ETA {eta}]",
        )
        .expect("a valid progress template"),
    );
    bar.set_position(resumed.min(a.steps));
    bar
}

/// Advances the bar by a step's metrics line and prints the line.
fn on_step(bar: &indicatif::ProgressBar, m: &serde_json::Value) {
    bar.inc(1);
    if let Some(loss) = m["loss"].as_f64().filter(|_| m["reward"].is_null()) {
        bar.set_message(format!("loss {loss:.3}"));
    } else if let Some(r) = m["reward"]["mean"].as_f64() {
        bar.set_message(format!("reward {r:.3}"));
    }
    // Training goes on if nobody reads its progress any more (`| head`).
    let _ = bar.suspend(|| outln!("{m}"));
}

pub fn run(cmd: TrainCommand) -> anyhow::Result<()> {
    let (TrainCommand::Sft { common, .. } | TrainCommand::Grpo { common, .. }) = &cmd;
    common.device.check().context("--device")?;
    if let Some(addr) = super::rollout::install_metrics(&common.metrics_addr)? {
        eprintln!("metrics: http://{addr}/metrics");
    }
    match cmd {
        TrainCommand::Sft {
            common: a,
            micro_batch,
            warmup_steps,
            lr_decay,
            lr_min_ratio,
        } => {
            let data = examples(&a)?;
            let cfg = SftConfig {
                lr: a.lr.unwrap_or(SftConfig::default().lr),
                global_batch: a.global_batch,
                micro_batch,
                seed: a.seed,
                lr_schedule: LrSchedule {
                    warmup_steps,
                    decay: lr_decay,
                    min_ratio: lr_min_ratio,
                    total_steps: a.steps,
                },
                ..SftConfig::default()
            };
            let mut t = SftTrainer::new(policy(&a, 0)?, &data, cfg)?;
            let resumed = session::resume(&mut t, &a.out)?;
            report(&a, resumed)?;
            let bar = progress(&a, resumed);
            session::run(
                &mut t,
                &a.out,
                a.steps,
                a.checkpoint_every,
                a.keep_checkpoints,
                |m| on_step(&bar, m),
            )?;
            bar.finish_and_clear();
        }
        TrainCommand::Grpo {
            common: a,
            group_size,
            beta,
            eps_low,
            eps_init,
            eps_end,
            max_new_tokens,
            temperature,
            reward,
        } => {
            let reward = RewardConfig::named(&reward)
                .with_context(|| format!("--reward {reward:?} is not `paper` or `released`"))?;
            let data = examples(&a)?;
            let cfg = GrpoConfig {
                lr: a.lr.unwrap_or(GrpoConfig::default().lr),
                group_size,
                contexts_per_step: a.global_batch,
                beta,
                eps_low,
                schedule: CosineSchedule {
                    eps_init,
                    eps_end,
                    total_steps: a.steps,
                },
                max_new_tokens,
                temperature,
                reward,
                seed: a.seed,
                micro_batch: GrpoConfig::default().micro_batch,
            };
            let mut t = GrpoTrainer::new(policy(&a, 32)?, &data, cfg)?;
            let resumed = session::resume(&mut t, &a.out)?;
            report(&a, resumed)?;
            let bar = progress(&a, resumed);
            session::run(
                &mut t,
                &a.out,
                a.steps,
                a.checkpoint_every,
                a.keep_checkpoints,
                |m| on_step(&bar, m),
            )?;
            bar.finish_and_clear();
        }
    }
    Ok(())
}
