//! `segactl simdevice`: serve a SimWorld phone over the ADB transport protocol, for `adb
//! connect` and for `segactl rollout --env adb` where no emulator can run.

use std::net::SocketAddr;
use std::time::Duration;

use anyhow::Context;
use clap::Args;
use sega_actors::emulator::simdevice::{DropPlan, SimDevice, SimDeviceConfig, DEFAULT_LISTEN};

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
    #[command(flatten)]
    pub sim: SimArgs,
}

pub fn run(args: SimdeviceArgs) -> anyhow::Result<()> {
    let sim = super::sim_config(&args.sim)?;
    let device = SimDevice::start(SimDeviceConfig {
        listen: args.listen,
        sim,
        seed: args.seed,
        drop: args.drop_after.map(|n| DropPlan {
            after_actions: n,
            outage: Duration::from_millis(args.outage_ms),
        }),
    })
    .context("starting the simulated device")?;
    // One line on stdout, so scripts and tests can wait for it and read the serial.
    println!(
        "simdevice listening on {} (adb connect {})",
        device.addr(),
        device.serial()
    );
    use std::io::Write;
    std::io::stdout().flush()?;
    device.wait();
    Ok(())
}
