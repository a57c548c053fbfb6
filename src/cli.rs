//! The command line: clap derive, doc comments as help.

use std::path::PathBuf;

use clap::{Args, Parser, Subcommand, ValueEnum};

/// segactl: collect GUI-agent trajectories on Android apps (or SimWorld, the embedded
/// simulated phone) and improve the policy from them (SE-GA).
#[derive(Debug, Parser)]
#[command(name = "segactl", version, about, long_about = None)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Collect episodes: play task instances with a policy and record them in a run directory.
    Rollout(RolloutArgs),
    /// SimWorld tools: list the task suite, render a screen.
    Sim {
        #[command(subcommand)]
        command: SimCommand,
    },
}

/// Which policy chooses actions.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum PolicyKind {
    /// The SimWorld oracle: a scripted expert that reads the UI tree (the ceiling, and the
    /// source of demonstrations).
    Oracle,
    /// Uniform random actions (the floor).
    Random,
}

/// How much realism SimWorld adds (settle delays, pop-ups, jitter, permission prompts).
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum RealismKind {
    /// Screens that settle late, random pop-ups, layout jitter, permission prompts.
    Default,
    /// A tame phone: none of the above.
    None,
}

/// Options shared by commands that build SimWorld devices.
#[derive(Debug, Args, Clone)]
pub struct SimArgs {
    /// Screen width in pixels.
    #[arg(long, default_value_t = 1080, env = "SEGACTL_WIDTH")]
    pub width: u32,
    /// Screen height in pixels.
    #[arg(long, default_value_t = 2400, env = "SEGACTL_HEIGHT")]
    pub height: u32,
    /// Realism knobs.
    #[arg(long, value_enum, default_value_t = RealismKind::Default)]
    pub realism: RealismKind,
}

#[derive(Debug, Args)]
pub struct RolloutArgs {
    /// Number of environment workers (one SimWorld device each).
    #[arg(long, short = 'w', default_value_t = 8, env = "SEGACTL_WORKERS")]
    pub workers: usize,
    /// The policy. Until a trained checkpoint ships with the project the default is the oracle.
    #[arg(long, value_enum, default_value_t = PolicyKind::Oracle)]
    pub policy: PolicyKind,
    /// Task instances per template.
    #[arg(long, default_value_t = 2)]
    pub per_template: u32,
    /// Replicas of each task instance (a GRPO group is 16).
    #[arg(long, default_value_t = 1)]
    pub group_size: u32,
    /// Only templates whose name starts with one of these (comma-separated, e.g. `contacts.,settings.wifi`).
    #[arg(long, value_delimiter = ',')]
    pub tasks: Vec<String>,
    /// Suite seed: task instances derive their seeds from it.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Where run directories are created.
    #[arg(long, default_value = "runs")]
    pub out: PathBuf,
    /// The run's name (default: a timestamp).
    #[arg(long)]
    pub run_id: Option<String>,
    /// Do not save a screenshot per step.
    #[arg(long)]
    pub no_screenshots: bool,
    /// No progress bar (logs only).
    #[arg(long)]
    pub quiet: bool,
    #[command(flatten)]
    pub sim: SimArgs,
}

#[derive(Debug, Subcommand)]
pub enum SimCommand {
    /// List the task suite (templates, families, kinds, an example instruction).
    Tasks {
        /// One JSON object per template instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Render a task instance's screen to a PNG (optionally after some oracle steps).
    Show {
        /// Template name (see `segactl sim tasks`).
        #[arg(long)]
        task: String,
        /// Suite seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Instance index within the template.
        #[arg(long, default_value_t = 0)]
        index: u32,
        /// Play this many oracle steps before rendering.
        #[arg(long, default_value_t = 0)]
        steps: u32,
        /// Output PNG.
        #[arg(long, default_value = "shot.png")]
        out: PathBuf,
        /// Also print the UI tree.
        #[arg(long)]
        tree: bool,
        #[command(flatten)]
        sim: SimArgs,
    },
}
