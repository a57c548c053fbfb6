//! One module per subcommand; `dispatch` routes the parsed command line.

pub mod bench;
pub(crate) mod eval;
mod memory;
pub(crate) mod model;
mod rollout;
mod sim;
pub mod simdevice;
pub(crate) mod train;

use sega_actors::emulator::sim::apps::Realism;
use sega_actors::emulator::sim::SimConfig;

use crate::cli::{BenchCommand, Cli, Command, RealismKind, SimArgs};

pub fn dispatch(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Rollout(args) => rollout::run(*args),
        Command::Sim { command } => sim::run(command),
        Command::Memory { command } => memory::run(command),
        Command::Model { command } => model::run(command),
        Command::Simdevice(args) => simdevice::run(args),
        Command::Eval(args) => eval::run(*args),
        Command::Train { command } => train::run(command),
        Command::Bench {
            command: BenchCommand::Rollout(args),
        } => bench::rollout(args),
        Command::Bench {
            command: BenchCommand::Adb(args),
        } => bench::adb::run(args),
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

/// The adb devices `--serial` and `--adb-server` name (`direct`: adb_client's TCP transport to
/// each `host:port`, no server).
pub fn adb_devices(
    serials: &[String],
    server: &str,
) -> anyhow::Result<Vec<sega_actors::emulator::adb::AdbConfig>> {
    use sega_actors::emulator::adb::{AdbConfig, Transport};
    anyhow::ensure!(
        !serials.is_empty(),
        "--env adb needs --serial (one or more devices, comma-separated)"
    );
    serials
        .iter()
        .map(|serial| {
            let transport = if server == "direct" {
                let addr = std::net::ToSocketAddrs::to_socket_addrs(serial.as_str())
                    .ok()
                    .and_then(|mut a| a.next())
                    .ok_or_else(|| anyhow::anyhow!("--serial {serial:?}: with --adb-server direct, a serial must be host:port"))?;
                Transport::Direct { addr }
            } else {
                let server = server
                    .parse()
                    .map_err(|_| anyhow::anyhow!("--adb-server {server:?} is not an IPv4 host:port (or `direct`)"))?;
                Transport::Server { server, serial: serial.clone() }
            };
            Ok(AdbConfig::new(transport))
        })
        .collect()
}

/// The tasks adb can judge; the others are listed as unsupported and not played.
pub fn adb_supported(
    suite: Vec<sega_actors::task::TaskInstance>,
) -> anyhow::Result<Vec<sega_actors::task::TaskInstance>> {
    use sega_actors::emulator::adb::probe::is_supported;
    let (ok, unsupported): (Vec<_>, Vec<_>) =
        suite.into_iter().partition(|t| is_supported(&t.template));
    if !unsupported.is_empty() {
        let mut names: Vec<&str> = unsupported.iter().map(|t| t.template.as_str()).collect();
        names.dedup();
        eprintln!(
            "unsupported on adb (their checks read app data adb cannot probe), not played: {}",
            names.join(", ")
        );
    }
    anyhow::ensure!(
        !ok.is_empty(),
        "none of the selected tasks is supported on adb; see `## Real devices (adb)` in the README"
    );
    Ok(ok)
}
