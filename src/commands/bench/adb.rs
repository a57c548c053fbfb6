//! `segactl bench adb`: what the ADB path costs, against its baselines in the same run, on a
//! `segactl simdevice` started in-process (direct TCP) and, when `--adb-server` is given and
//! the device is connected there, through the adb server too.
//!
//! (a) observation: one screenshot through the framebuffer service vs `screencap -p` (PNG
//!     encode on the device, decode here);
//! (b) step: one agent step (act, settle, dump the tree, probe) through adb vs the same step on
//!     the direct SimWorld backend, over the same oracle episodes;
//! (c) reset: `--adb-reset simworld` and `clear` (the first settings task of the suite) vs
//!     the direct backend's reset of the same instance.

use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Args;
use sega_actors::emulator::adb::reset::clear_supports;
use sega_actors::emulator::adb::{AdbConfig, AdbEnv, ResetMode, Transport};
use sega_actors::emulator::env::Env;
use sega_actors::emulator::sim::{tasks, SimWorld};
use sega_actors::emulator::simdevice::{SimDevice, SimDeviceConfig};
use sega_actors::inference::policy::{OraclePolicy, Policy};
use sega_actors::task::TaskInstance;

use crate::cli::SimArgs;

#[derive(Debug, Args)]
pub struct BenchAdbArgs {
    /// Screenshots per capture path.
    #[arg(long, default_value_t = 40)]
    pub frames: usize,
    /// Task instances per template for the step comparison.
    #[arg(long, default_value_t = 2)]
    pub per_template: u32,
    /// Templates for the step comparison (adb-supported ones).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "settings.wifi,settings.brightness,files.delete"
    )]
    pub tasks: Vec<String>,
    /// Also measure through this adb server (the in-process device is `adb connect`ed there).
    #[arg(long)]
    pub adb_server: Option<String>,
    #[command(flatten)]
    pub sim: SimArgs,
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(0.0)
}

/// Median milliseconds of `n` calls.
fn time_n(n: usize, mut f: impl FnMut() -> anyhow::Result<()>) -> anyhow::Result<f64> {
    let mut t = Vec::with_capacity(n);
    for _ in 0..n {
        let t0 = Instant::now();
        f()?;
        t.push(ms(t0.elapsed()));
    }
    Ok(median(t))
}

/// Median step time (step + probe + observe, as the worker calls them) over oracle episodes.
fn step_ms(env: &mut dyn Env, suite: &[TaskInstance]) -> anyhow::Result<(f64, usize)> {
    let mut times = Vec::new();
    for task in suite {
        let mut obs = env.reset(task)?;
        env.probe()?;
        let mut policy = OraclePolicy::new();
        policy.begin(task)?;
        for _ in 0..task.step_budget {
            let action = policy.act(&obs)?;
            let t0 = Instant::now();
            let o = env.step(&action)?;
            env.probe()?;
            if !o.done {
                obs = env.observe()?;
            }
            times.push(ms(t0.elapsed()));
            if o.done {
                break;
            }
        }
    }
    let n = times.len();
    Ok((median(times), n))
}

fn measure(
    label: &str,
    cfg: AdbConfig,
    args: &BenchAdbArgs,
    suite: &[TaskInstance],
    direct: &Direct,
) -> anyhow::Result<()> {
    let direct_step = direct.step;
    let clear_cfg = AdbConfig {
        reset: ResetMode::Clear,
        ..cfg.clone()
    };
    let cfg = AdbConfig {
        reset: ResetMode::SimWorld,
        ..cfg
    };
    let mut adb = AdbEnv::connect(cfg).with_context(|| format!("connecting ({label})"))?;
    adb.reset(&suite[0])?;
    let fb = time_n(args.frames, || Ok(adb.framebuffer().map(|_| ())?))?;
    let png = time_n(args.frames, || Ok(adb.screencap().map(|_| ())?))?;
    let (step, n) = step_ms(&mut adb, suite)?;
    outln!("{label}:")?;
    outln!(
        "  observation  framebuffer {fb:7.2} ms   screencap -p {png:7.2} ms   screencap/framebuffer {:.2}x  (median of {})",
        png / fb.max(1e-9),
        args.frames
    )?;
    outln!(
        "  step         adb {step:7.2} ms   direct SimWorld {direct_step:7.2} ms   adb/direct {:.2}x  (median of {n} steps)",
        step / direct_step.max(1e-9)
    )?;
    if let Some((task, direct_reset)) = &direct.reset {
        let n = args.frames.min(10);
        let simworld = time_n(n, || Ok(adb.reset(task).map(|_| ())?))?;
        let mut clear =
            AdbEnv::connect(clear_cfg).with_context(|| format!("connecting ({label})"))?;
        let cleared = time_n(n, || Ok(clear.reset(task).map(|_| ())?))?;
        outln!(
            "  reset        simworld {simworld:7.2} ms   clear {cleared:7.2} ms   direct SimWorld {direct_reset:7.2} ms   simworld/direct {:.2}x   clear/direct {:.2}x  (median of {n}, {})",
            simworld / direct_reset.max(1e-9),
            cleared / direct_reset.max(1e-9),
            task.template
        )?;
    }
    Ok(())
}

/// The direct backend's figures, the baselines of every adb path.
struct Direct {
    step: f64,
    /// The first task `clear` can reset and its median reset time.
    reset: Option<(TaskInstance, f64)>,
}

pub fn run(args: BenchAdbArgs) -> anyhow::Result<()> {
    let sim = super::super::sim_config(&args.sim)?;
    let suite = tasks::suite(0, args.per_template, &args.tasks);
    anyhow::ensure!(!suite.is_empty(), "no template matches {:?}", args.tasks);
    let dev = SimDevice::start(SimDeviceConfig {
        listen: "127.0.0.1:0".parse()?,
        sim: sim.clone(),
        ..SimDeviceConfig::default()
    })?;
    let mut sim = SimWorld::new(sim);
    let (step, _) = step_ms(&mut sim, &suite)?;
    let reset = match suite.iter().find(|t| clear_supports(&t.template)) {
        Some(t) => Some((
            t.clone(),
            time_n(args.frames.min(10), || Ok(sim.reset(t).map(|_| ())?))?,
        )),
        None => None,
    };
    let direct = Direct { step, reset };
    measure(
        "direct TCP (adb_client, no server)",
        AdbConfig::new(Transport::Direct { addr: dev.addr() }),
        &args,
        &suite,
        &direct,
    )?;
    if let Some(server) = &args.adb_server {
        let server = server
            .parse()
            .map_err(|_| anyhow::anyhow!("--adb-server {server:?} is not an IPv4 host:port"))?;
        let cfg = AdbConfig::new(Transport::Server {
            server,
            serial: dev.serial(),
        });
        measure("through the adb server", cfg, &args, &suite, &direct)?;
    }
    Ok(())
}
