//! `segactl node`: host devices for a rollout head on another process or machine.

use std::net::{IpAddr, Ipv4Addr, SocketAddr, ToSocketAddrs};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use clap::Args;
use sega_actors::cluster::node::{join, NodeConfig, ServedInference};
use sega_actors::emulator::chaos::ChaosConfig;
use sega_actors::emulator::factory::{EnvFactory, SimFactory};

use sega_actors::config::BatchConfig;
use sega_actors::inference::factory::{PolicyFactory, ScriptedPolicy};

use crate::cli::{EnvKind, ModelFlags, PolicyKind, SimArgs, TlsFlags};

#[derive(Debug, Args)]
pub struct NodeArgs {
    /// The head's cluster address (`segactl rollout --listen-nodes HOST:PORT`).
    #[arg(long)]
    pub join: String,
    /// The cluster cookie: the first line of this file (the head's must match).
    #[arg(long)]
    pub cookie_file: PathBuf,
    /// Devices this node hosts, one worker slot on the head each.
    #[arg(long, short = 'w', default_value_t = 2)]
    pub workers: usize,
    /// Where episodes run: `sim` (SimWorld devices in this process) or `adb` (`--serial`).
    #[arg(long, value_enum, default_value_t = EnvKind::Sim)]
    pub env: EnvKind,
    /// adb devices, one each (`emulator-5554,127.0.0.1:7555`); sets --workers.
    #[arg(long, value_delimiter = ',')]
    pub serial: Option<Vec<String>>,
    /// The adb server, or `direct` for adb_client's own TCP transport.
    #[arg(long, default_value = "127.0.0.1:5037")]
    pub adb_server: String,
    /// How adb devices are reset before each episode (see `segactl rollout --adb-reset`).
    #[arg(long, default_value = "auto")]
    pub adb_reset: String,
    /// This node's name in the cluster (labels its episodes and metrics) [default: node-<pid>].
    #[arg(long)]
    pub name: Option<String>,
    /// The address this node's own node server listens on (loopback unless told otherwise).
    #[arg(long, default_value_t = IpAddr::V4(Ipv4Addr::LOCALHOST))]
    pub listen: IpAddr,
    /// Extra simulated device latency per step, like a slow emulator.
    #[arg(long, default_value_t = 0)]
    pub step_delay_ms: u64,
    /// A device call taking longer than this fails (the head's worker is then restarted).
    #[arg(long, default_value_t = 30_000)]
    pub step_timeout_ms: u64,
    /// How long the head has to admit this node.
    #[arg(long, default_value_t = 10_000)]
    pub admit_timeout_ms: u64,
    #[command(flatten)]
    pub sim: SimArgs,
    #[command(flatten)]
    pub tls: TlsFlags,
    /// Also host the Inference actor for the head's workers (the GPU box): the head runs
    /// `segactl rollout --policy remote`. With it, `--workers 0` hosts no device.
    #[arg(long)]
    pub serve_inference: bool,
    /// The policy it serves: oracle, random, or model (`--model DIR`) [default: model with
    /// --model, else oracle].
    #[arg(long, value_enum, requires = "serve_inference")]
    pub policy: Option<PolicyKind>,
    /// The seed of the random policy and of a model's sampling.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// A decision taking longer than this on this node fails the head's step.
    #[arg(long, default_value_t = 60_000)]
    pub inference_timeout_ms: u64,
    #[command(flatten)]
    pub model: ModelFlags,
}

/// The policy `--serve-inference` serves, checked before the node joins.
fn served_policy(args: &NodeArgs) -> anyhow::Result<Arc<dyn PolicyFactory>> {
    let kind = args.policy.unwrap_or(if args.model.model.is_some() {
        PolicyKind::Model
    } else {
        PolicyKind::Oracle
    });
    Ok(match kind {
        PolicyKind::Oracle => Arc::new(ScriptedPolicy::Oracle),
        PolicyKind::Random => Arc::new(ScriptedPolicy::Random { seed: args.seed }),
        PolicyKind::Model => {
            let mut settings = super::model::ModelSettings::default();
            settings.apply(&args.model);
            let batch = BatchConfig::default();
            Arc::new(settings.policy(args.seed, batch.max_batch, batch.max_wait)?)
        }
        PolicyKind::Remote => {
            anyhow::bail!("a node serves a policy of its own: oracle, random or model")
        }
    })
}

/// The host part of `HOST:PORT` (brackets kept off an IPv6 address): the name the head's
/// certificate must hold.
fn host_of(join: &str) -> &str {
    let host = join.rsplit_once(':').map_or(join, |(h, _)| h);
    host.trim_start_matches('[').trim_end_matches(']')
}

fn factory(args: &NodeArgs) -> anyhow::Result<(Arc<dyn EnvFactory>, usize)> {
    let sim = super::sim_config(&args.sim)?;
    Ok(match args.env {
        EnvKind::Sim => {
            anyhow::ensure!(
                args.workers >= 1 || args.serve_inference,
                "--workers must be at least 1 (0 only with --serve-inference)"
            );
            let f = SimFactory {
                sim,
                chaos: ChaosConfig::default(),
                step_delay: Duration::from_millis(args.step_delay_ms),
            };
            (Arc::new(f), args.workers)
        }
        EnvKind::Adb => {
            let serials = args.serial.clone().unwrap_or_default();
            let devices = super::adb_devices(&serials, &args.adb_server, &args.adb_reset)?;
            let n = devices.len();
            let f = sega_actors::emulator::adb::AdbFactory {
                devices,
                sim,
                wait_for_device: Duration::from_secs(10),
                chaos: ChaosConfig::default(),
            };
            (Arc::new(f), n)
        }
    })
}

pub fn run(args: NodeArgs) -> anyhow::Result<()> {
    let head: SocketAddr = args
        .join
        .to_socket_addrs()
        .with_context(|| format!("--join {:?}", args.join))?
        .next()
        .with_context(|| format!("--join {:?} resolves to no address", args.join))?;
    let cookie = sega_actors::cluster::read_cookie(&args.cookie_file)
        .with_context(|| format!("reading the cookie file {}", args.cookie_file.display()))?;
    let tls = args.tls.load().context("--tls-cert/--tls-key/--tls-ca")?;
    let (factory, workers) = factory(&args)?;
    let policy = args
        .serve_inference
        .then(|| served_policy(&args))
        .transpose()?;
    let name = args
        .name
        .clone()
        .unwrap_or_else(|| format!("node-{}", std::process::id()));
    let cfg = NodeConfig {
        head,
        cookie,
        name: name.clone(),
        workers,
        listen: args.listen,
        timeout: Duration::from_millis(args.step_timeout_ms),
        admit_timeout: Duration::from_millis(args.admit_timeout_ms),
        tls,
        head_name: host_of(&args.join).to_string(),
        inference: None,
        inference_timeout: Duration::from_millis(args.inference_timeout_ms),
    };
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    let result = runtime.block_on(async move {
        let mut cfg = cfg;
        let serving = match policy {
            Some(policy) => {
                let what = format!(" and inference ({})", policy.name());
                cfg.inference = Some(ServedInference::new(policy));
                what
            }
            None => String::new(),
        };
        let node = join(cfg, factory).await.context("joining the head")?;
        eprintln!("node {name}: serving {workers} devices{serving} for the head at {head}");
        let served = node.serve().await;
        let restarts = match served.inference_restarts {
            0 => String::new(),
            n => format!(", its Inference actor restarted {n} times"),
        };
        anyhow::ensure!(
            !served.inference_failed,
            "node {name}: stopped serving: its Inference actor kept failing ({} decisions served{restarts})",
            served.decisions
        );
        eprintln!(
            "node {name}: the head closed the session ({} decisions served{restarts})",
            served.decisions
        );
        anyhow::Ok(())
    });
    // A device call still running on its thread must not hold the process.
    runtime.shutdown_timeout(Duration::from_millis(500));
    result
}

#[cfg(test)]
mod tests {
    use super::host_of;

    #[test]
    fn the_host_of_a_join_address_is_what_the_certificate_names() {
        assert_eq!(host_of("10.0.0.1:7700"), "10.0.0.1");
        assert_eq!(host_of("gpu-box.lan:7700"), "gpu-box.lan");
        assert_eq!(host_of("[::1]:7700"), "::1");
    }
}
