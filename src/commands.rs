//! One module per subcommand; `dispatch` routes the parsed command line.

mod bench;
mod memory;
pub(crate) mod model;
mod rollout;
mod sim;
pub(crate) mod train;

use sega_actors::emulator::sim::apps::Realism;
use sega_actors::emulator::sim::SimConfig;

use crate::cli::{BenchCommand, Cli, Command, RealismKind, SimArgs};

pub fn dispatch(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Rollout(args) => rollout::run(*args),
        Command::Sim { command } => sim::run(command),
        Command::Model { command } => model::run(command),
        Command::Memory { command } => memory::run(command),
        Command::Train { command } => train::run(command),
        Command::Bench {
            command: BenchCommand::Rollout(args),
        } => bench::rollout(args),
    }
}

/// The SimWorld configuration the flags describe.
pub fn sim_config(args: &SimArgs) -> anyhow::Result<SimConfig> {
    anyhow::ensure!(
        (240..=4096).contains(&args.width) && (320..=8192).contains(&args.height),
        "screen size {}x{} is out of range (width 240-4096, height 320-8192)",
        args.width,
        args.height
    );
    Ok(SimConfig {
        width: args.width,
        height: args.height,
        realism: match args.realism {
            RealismKind::Default => Realism::default(),
            RealismKind::None => Realism::none(),
        },
    })
}
