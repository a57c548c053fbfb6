//! One module per subcommand; `dispatch` routes the parsed command line.

/// `println!` that returns the write's error instead of panicking on it: a command whose
/// reader went away (`segactl sim tasks | head`) ends with a broken pipe that `main` treats
/// as a quiet exit, as ripgrep does.
macro_rules! outln {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        writeln!(std::io::stdout().lock(), $($arg)*)
    }};
}

/// `print!`, returning the write's error (see [`outln!`]).
macro_rules! out {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        write!(std::io::stdout().lock(), $($arg)*)
    }};
}

pub mod bench;
pub(crate) mod campaign;
pub(crate) mod data;
pub(crate) mod eval;
pub(crate) mod learner;
mod memory;
pub(crate) mod model;
pub(crate) mod node;
mod rollout;
pub(crate) mod serve;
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
        Command::Node(args) => node::run(*args),
        Command::Serve(args) => serve::run(*args),
        Command::Eval(args) => eval::run(*args),
        Command::Train { command } => train::run(command),
        Command::Data { command } => data::run(command),
        Command::Campaign { command } => campaign::run(command),
        Command::Bench {
            command: BenchCommand::Rollout(args),
        } => bench::rollout(args),
        Command::Bench {
            command: BenchCommand::Adb(args),
        } => bench::adb::run(args),
        Command::Bench {
            command: BenchCommand::Soak(args),
        } => bench::soak::run(args),
        Command::Bench {
            command: BenchCommand::Evolve(args),
        } => bench::evolve::run(*args),
        Command::Bench {
            command: BenchCommand::Cluster(args),
        } => bench::cluster::run(args),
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
    reset: &str,
) -> anyhow::Result<Vec<sega_actors::emulator::adb::AdbConfig>> {
    use anyhow::Context as _;
    use sega_actors::emulator::adb::{AdbConfig, AdbEnv, ResetMode, Transport};
    anyhow::ensure!(
        !serials.is_empty(),
        "--env adb needs --serial (one or more devices, comma-separated)"
    );
    let reset: ResetMode = reset
        .parse()
        .map_err(|e: String| anyhow::anyhow!("--adb-reset: {e}"))?;
    let devices: Vec<AdbConfig> = serials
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
            Ok(AdbConfig {
                reset: reset.clone(),
                ..AdbConfig::new(transport)
            })
        })
        .collect::<anyhow::Result<_>>()?;
    // `auto` is settled now, by asking each device what it is, so the tasks its reset cannot
    // set up are known before any is played.
    devices
        .into_iter()
        .map(|cfg| {
            if cfg.reset != ResetMode::Auto {
                return Ok(cfg);
            }
            let env = AdbEnv::connect(cfg.clone()).with_context(|| {
                format!(
                    "reaching {} to pick its reset (--adb-reset auto)",
                    cfg.transport
                )
            })?;
            Ok(AdbConfig {
                reset: env.reset_mode().clone(),
                ..cfg
            })
        })
        .collect()
}

/// The tasks adb can judge; the others are listed as unsupported and not played.
pub fn adb_supported(
    suite: Vec<sega_actors::task::TaskInstance>,
    devices: &[sega_actors::emulator::adb::AdbConfig],
) -> anyhow::Result<Vec<sega_actors::task::TaskInstance>> {
    // Any worker may draw any task, so a task must be playable under every device's reset.
    let why_not = |template: &str| {
        devices
            .iter()
            .find_map(|d| d.reset.supports(template).err().map(|e| (d, e)))
    };
    let mut ok = Vec::new();
    let mut unsupported: Vec<String> = Vec::new();
    for t in suite {
        match why_not(&t.template) {
            None => ok.push(t),
            Some((d, why)) => {
                let line = format!("{} ({why}; reset {})", t.template, d.reset);
                if !unsupported.contains(&line) {
                    unsupported.push(line);
                }
            }
        }
    }
    if !unsupported.is_empty() {
        eprintln!("unsupported on adb, not played: {}", unsupported.join(", "));
    }
    anyhow::ensure!(
        !ok.is_empty(),
        "none of the selected tasks is supported on adb; see `## Real devices (adb)` in the README"
    );
    Ok(ok)
}
