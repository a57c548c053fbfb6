//! `segactl simdevice`: serve a SimWorld phone over the ADB transport protocol, for `adb
//! connect` and for `segactl rollout --env adb` where no emulator can run.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use clap::Args;
use sega_actors::emulator::simdevice::{
    console, DropPlan, SimDevice, SimDeviceConfig, DEFAULT_LISTEN,
};

use crate::cli::SimArgs;

#[derive(Debug, Args)]
pub struct SimdeviceArgs {
    /// Where to listen. Loopback by default; ports 5555-5585 are refused (the adb server scans
    /// them for emulators and would list the device twice).
    #[arg(long, default_value = DEFAULT_LISTEN)]
    pub listen: SocketAddr,
    /// Suite seed of the task shown before a client loads one (`simworld load`).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Fault injection: drop every connection after this many screen actions (once).
    #[arg(long)]
    pub drop_after: Option<u64>,
    /// How long the device stays unreachable after the drop, ms.
    #[arg(long, default_value_t = 1500)]
    pub outage_ms: u64,
    /// Also serve the emulator console (`avd snapshot save|load`, for `emu avd snapshot load`
    /// resets) on the port below --listen's, as an emulator pairs console 5554 with adb 5555.
    #[arg(long)]
    pub console: bool,
    /// The console's auth token file (created with a random token if missing)
    /// [default: ~/.emulator_console_auth_token, where adb and adb_client read it].
    #[arg(long, requires = "console")]
    pub console_token_file: Option<PathBuf>,
    /// Ask every host for AUTH and let in only those whose key is in this file (adb's
    /// adb_keys format: one `adbkey.pub` line per host). Without it the device asks for no
    /// AUTH, as an emulator's adbd does.
    #[arg(long)]
    pub adb_keys: Option<PathBuf>,
    #[command(flatten)]
    pub sim: SimArgs,
}

pub fn run(args: SimdeviceArgs) -> anyhow::Result<()> {
    let sim = super::sim_config(&args.sim)?;
    let console = match (args.console, args.console_token_file) {
        (false, _) => None,
        (true, Some(f)) => Some(f),
        (true, None) => Some(console::default_token_file().context(
            "--console: HOME is not set, so there is no ~/.emulator_console_auth_token; pass --console-token-file",
        )?),
    };
    let device = SimDevice::start(SimDeviceConfig {
        listen: args.listen,
        sim,
        seed: args.seed,
        drop: args.drop_after.map(|n| DropPlan {
            after_actions: n,
            outage: Duration::from_millis(args.outage_ms),
        }),
        console,
        adb_keys: args.adb_keys,
    })
    .context("starting the simulated device")?;
    // One line on stdout, so scripts and tests can wait for it and read the serial.
    match device.console_addr() {
        Some(c) => outln!(
            "simdevice listening on {} (adb connect {}), emulator console on {c}",
            device.addr(),
            device.serial()
        )?,
        None => outln!(
            "simdevice listening on {} (adb connect {})",
            device.addr(),
            device.serial()
        )?,
    }
    use std::io::Write;
    std::io::stdout().flush()?;
    device.wait();
    Ok(())
}
