//! `segactl rollout`: collect episodes on SimWorld with the supervised actor runtime, record
//! them in a run directory, serve Prometheus metrics while it runs, and resume after a kill.

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use metrics_exporter_prometheus::{Matcher, PrometheusBuilder};
use sega_actors::cluster::head::{Head, HeadConfig};
use sega_actors::emulator::chaos::ChaosConfig;
use sega_actors::emulator::sim::apps::Realism;
use sega_actors::emulator::sim::{tasks, SimConfig};
use sega_actors::inference::engine::EngineFlavor;
use sega_actors::inference::remote::RemoteInference;
use sega_actors::rollout::{
    self, RestartPolicy, RolloutConfig, ScriptedPolicy, SimFactory, Timeouts,
};
use sega_actors::telemetry;
use sega_actors::trajectory::{read_episodes, Outcome, RunDir};
use serde::{Deserialize, Serialize};

use crate::cli::{EnvKind, PolicyKind, RealismKind, RolloutArgs};

/// Every rollout setting, resolved: defaults < config file (or a resumed run's manifest) <
/// flags. Also what the manifest records.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Settings {
    pub workers: usize,
    pub policy: PolicyKind,
    pub per_template: u32,
    pub group_size: u32,
    pub max_steps: u32,
    pub learn: Option<PathBuf>,
    pub tasks: Vec<String>,
    pub seed: u64,
    pub out: PathBuf,
    pub run_id: Option<String>,
    pub screenshots: bool,
    pub metrics_addr: String,
    pub chaos: String,
    pub step_timeout_ms: u64,
    pub chaos_hang_ms: u64,
    pub step_delay_ms: u64,
    pub max_batch: usize,
    pub max_wait_ms: u64,
    pub width: u32,
    pub height: u32,
    pub realism: RealismKind,
    pub memory: super::memory::MemorySettings,
    pub model: super::model::ModelSettings,
    pub learner: super::learner::LearnerSettings,
    pub engine: super::serve::EngineSettings,
    pub env: EnvKind,
    pub serial: Vec<String>,
    pub adb_server: String,
    pub adb_reset: String,
}

impl Default for Settings {
    fn default() -> Settings {
        Settings {
            workers: 8,
            policy: PolicyKind::Oracle,
            per_template: 2,
            group_size: 1,
            max_steps: 0,
            learn: None,
            tasks: Vec::new(),
            seed: 0,
            out: PathBuf::from("runs"),
            run_id: None,
            screenshots: true,
            metrics_addr: "127.0.0.1:9464".into(),
            chaos: String::new(),
            step_timeout_ms: 30_000,
            chaos_hang_ms: 60_000,
            step_delay_ms: 0,
            max_batch: 16,
            max_wait_ms: 2,
            width: 1080,
            height: 2400,
            realism: RealismKind::Default,
            memory: Default::default(),
            model: Default::default(),
            learner: Default::default(),
            engine: Default::default(),
            env: EnvKind::Sim,
            serial: Vec::new(),
            adb_server: sega_actors::emulator::adb::DEFAULT_SERVER.into(),
            adb_reset: "auto".into(),
        }
    }
}

impl Settings {
    fn apply(&mut self, a: &RolloutArgs) {
        macro_rules! set {
            ($($f:ident),*) => { $( if let Some(v) = &a.$f { self.$f = v.clone(); } )* };
        }
        set!(
            workers,
            policy,
            per_template,
            group_size,
            max_steps,
            tasks,
            seed,
            out,
            metrics_addr,
            chaos,
            step_timeout_ms,
            chaos_hang_ms,
            step_delay_ms,
            max_batch,
            max_wait_ms,
            width,
            height,
            realism,
            env,
            serial,
            adb_server,
            adb_reset
        );
        if a.run_id.is_some() {
            self.run_id = a.run_id.clone();
        }
        if a.learn.is_some() {
            self.learn = a.learn.clone();
        }
        if a.no_screenshots {
            self.screenshots = false;
        }
        self.memory.apply(&a.memory);
        self.model.apply(&a.model);
        self.learner.apply(&a.learner);
        self.engine.apply(&a.engine);
        if a.model.model.is_some() && a.policy.is_none() {
            // A checkpoint given is a checkpoint meant to play.
            self.policy = PolicyKind::Model;
        }
    }

    /// `nodes`: the rollout is a cluster head, whose nodes' devices may be its only ones.
    fn validate(&self, nodes: bool) -> anyhow::Result<()> {
        anyhow::ensure!(
            self.workers >= 1 || nodes,
            "workers must be at least 1 (0 only with --listen-nodes)"
        );
        anyhow::ensure!(self.group_size >= 1, "group_size must be at least 1");
        anyhow::ensure!(self.per_template >= 1, "per_template must be at least 1");
        anyhow::ensure!(self.max_batch >= 1, "max_batch must be at least 1");
        anyhow::ensure!(
            self.step_timeout_ms >= 10,
            "step_timeout_ms must be at least 10"
        );
        if self.learn.is_some() {
            self.learner.validate()?;
        }
        if self.policy == PolicyKind::Remote {
            anyhow::ensure!(
                nodes,
                "--policy remote needs --listen-nodes: nodes started with `segactl node \
                 --serve-inference` serve it"
            );
            anyhow::ensure!(
                self.learn.is_none(),
                "--learn trains the policy this process serves; with --policy remote a node serves it"
            );
        }
        Ok(())
    }
}

fn load_toml(path: &Path) -> anyhow::Result<Settings> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("cannot read config file {}", path.display()))?;
    toml::from_str(&text).with_context(|| format!("config file {} is invalid", path.display()))
}

fn load_manifest(dir: &Path) -> anyhow::Result<Settings> {
    let path = RunDir::new(dir).manifest();
    let bytes = std::fs::read(&path)
        .with_context(|| format!("cannot resume: no readable manifest at {}", path.display()))?;
    let v: serde_json::Value = serde_json::from_slice(&bytes)
        .with_context(|| format!("cannot resume: {} is not JSON", path.display()))?;
    serde_json::from_value(v["settings"].clone())
        .with_context(|| format!("cannot resume: {} has no valid settings", path.display()))
}

/// The checkpoint `segactl rollout` plays when no policy, model or config file is named: the
/// CPU campaign's final model, shipped in the repository (README: The trained default).
pub const DEFAULT_POLICY_DIR: &str =
    concat!(env!("CARGO_MANIFEST_DIR"), "/models/sega-tiny-settings");

/// The default policy's directory: `SEGA_DEFAULT_POLICY`, else [`DEFAULT_POLICY_DIR`].
pub fn default_policy_dir() -> PathBuf {
    std::env::var_os("SEGA_DEFAULT_POLICY")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(DEFAULT_POLICY_DIR))
}

/// The settings of the default policy: its directory's `rollout.toml` (the tasks, screen and
/// decoding it was trained and evaluated with), the checkpoint itself, and its `prompt.json`.
fn default_policy() -> anyhow::Result<Settings> {
    let dir = default_policy_dir();
    let mut s = load_toml(&dir.join("rollout.toml")).with_context(|| {
        format!(
            "the default policy {} cannot be used; name one: --policy oracle (the scripted \
             ceiling), --policy random (the floor) or --model DIR",
            dir.display()
        )
    })?;
    s.policy = PolicyKind::Model;
    let template = dir.join("prompt.json");
    if template.is_file() {
        s.model.prompt_template = Some(template);
    }
    s.model.dir = Some(dir);
    Ok(s)
}

/// Installs the Prometheus exporter on `addr` (`off`: none) for this process; `segactl train`
/// serves through it too, so both stages' histograms get the same buckets.
pub(crate) fn install_metrics(addr: &str) -> anyhow::Result<Option<SocketAddr>> {
    if addr == "off" {
        return Ok(None);
    }
    let addr: SocketAddr = addr
        .parse()
        .with_context(|| format!("--metrics-addr {addr:?} is not host:port (or `off`)"))?;
    PrometheusBuilder::new()
        .with_http_listener(addr)
        .set_buckets_for_metric(
            Matcher::Full(telemetry::STEP_LATENCY.into()),
            telemetry::LATENCY_BUCKETS,
        )?
        .set_buckets_for_metric(
            Matcher::Full(telemetry::BATCH_WAIT.into()),
            telemetry::LATENCY_BUCKETS,
        )?
        .set_buckets_for_metric(
            Matcher::Full(telemetry::BATCH_SIZE.into()),
            telemetry::BATCH_BUCKETS,
        )?
        .set_buckets_for_metric(
            Matcher::Full(telemetry::MEMORY_LATENCY.into()),
            telemetry::LATENCY_BUCKETS,
        )?
        .set_buckets_for_metric(
            Matcher::Full(telemetry::GENERATION_LATENCY.into()),
            telemetry::LATENCY_BUCKETS,
        )?
        .set_buckets_for_metric(
            Matcher::Full(telemetry::VERIFIER_SECONDS.into()),
            telemetry::LATENCY_BUCKETS,
        )?
        .set_buckets_for_metric(
            Matcher::Full(telemetry::WEIGHT_SWAP.into()),
            telemetry::LATENCY_BUCKETS,
        )?
        .set_buckets_for_metric(
            Matcher::Full(telemetry::MEMORY_BATCH.into()),
            telemetry::BATCH_BUCKETS,
        )?
        .set_buckets_for_metric(
            Matcher::Full(telemetry::STALENESS.into()),
            telemetry::STALENESS_BUCKETS,
        )?
        .set_buckets_for_metric(
            Matcher::Full(telemetry::LEARNER_STALENESS.into()),
            telemetry::STALENESS_BUCKETS,
        )?
        .set_buckets_for_metric(
            Matcher::Full(telemetry::LEARNER_STEP_PHASE.into()),
            telemetry::LEARNER_PHASE_BUCKETS,
        )?
        .set_buckets_for_metric(
            Matcher::Full(telemetry::WEIGHT_SYNC.into()),
            telemetry::LATENCY_BUCKETS,
        )?
        .set_buckets_for_metric(
            Matcher::Full(telemetry::ENGINE_LATENCY.into()),
            telemetry::LATENCY_BUCKETS,
        )?
        .set_buckets_for_metric(
            Matcher::Full(telemetry::SERVE_LATENCY.into()),
            telemetry::LATENCY_BUCKETS,
        )?
        .install()
        .with_context(|| format!("cannot serve metrics on {addr}"))?;
    telemetry::describe();
    Ok(Some(addr))
}

pub fn run(args: RolloutArgs) -> anyhow::Result<()> {
    let mut settings = match (&args.resume, &args.config) {
        (Some(dir), _) => load_manifest(dir)?,
        (None, Some(file)) => load_toml(file)?,
        (None, None) if args.policy.is_none() && args.model.model.is_none() => default_policy()?,
        (None, None) => Settings::default(),
    };
    if args.resume.is_some() {
        // A resumed run keeps its tasks, seeds and environment; only how it runs may change.
        let keep = settings.clone();
        settings.apply(&args);
        settings.tasks = keep.tasks;
        settings.seed = keep.seed;
        settings.per_template = keep.per_template;
        settings.group_size = keep.group_size;
        settings.max_steps = keep.max_steps;
        settings.policy = keep.policy;
        settings.width = keep.width;
        settings.height = keep.height;
        settings.realism = keep.realism;
        settings.env = keep.env;
    } else {
        settings.apply(&args);
    }
    if let (None, Some(flag)) = (&settings.learn, args.learner.first_given()) {
        anyhow::bail!("{flag} needs --learn DIR (the online learner it configures)");
    }
    settings.validate(args.listen_nodes.is_some())?;
    let cluster = cluster_flags(&args)?;
    let chaos: ChaosConfig = if settings.chaos.is_empty() {
        ChaosConfig::default()
    } else {
        let mut c: ChaosConfig = settings
            .chaos
            .parse()
            .map_err(|e: String| anyhow::anyhow!("--chaos: {e}"))?;
        c.hang_for = Duration::from_millis(settings.chaos_hang_ms);
        c
    };
    let sim = super::sim_config(&crate::cli::SimArgs {
        width: settings.width,
        height: settings.height,
        realism: settings.realism,
    })?;
    let mut suite = tasks::suite(settings.seed, settings.per_template, &settings.tasks);
    anyhow::ensure!(
        !suite.is_empty(),
        "no task template matches {:?}; `segactl sim tasks` lists them",
        settings.tasks
    );
    if settings.max_steps > 0 {
        for t in &mut suite {
            t.step_budget = t.step_budget.min(settings.max_steps);
        }
    }
    let adb_devices = if settings.env == EnvKind::Adb {
        let devices =
            super::adb_devices(&settings.serial, &settings.adb_server, &settings.adb_reset)?;
        settings.workers = devices.len();
        suite = super::adb_supported(suite, &devices)?;
        Some(devices)
    } else {
        None
    };

    let run_dir = match &args.resume {
        Some(dir) => dir.clone(),
        None => {
            let id = settings.run_id.clone().unwrap_or_else(|| {
                let secs = SystemTime::now()
                    .duration_since(UNIX_EPOCH)
                    .map_or(0, |d| d.as_secs());
                format!("run-{secs}")
            });
            settings.run_id = Some(id.clone());
            settings.out.join(id)
        }
    };
    let run = RunDir::new(&run_dir);
    if args.resume.is_none() {
        anyhow::ensure!(
            !run.episodes().exists(),
            "run directory {} already holds episodes; pick another --run-id or --resume it",
            run.root.display()
        );
        run.create()
            .with_context(|| format!("cannot use output directory {}", settings.out.display()))?;
        let manifest = serde_json::json!({
            "run_id": settings.run_id,
            "segactl_version": env!("CARGO_PKG_VERSION"),
            "runner": "actors",
            "env": if settings.env == EnvKind::Adb { "adb" } else { "simworld" },
            "policy": settings.policy,
            "policy_version": 0,
            "episodes_planned": suite.len() * settings.group_size as usize,
            "settings": settings,
        });
        std::fs::write(run.manifest(), serde_json::to_vec_pretty(&manifest)?)
            .with_context(|| format!("writing {}", run.manifest().display()))?;
    }
    let policy: Arc<dyn sega_actors::rollout::PolicyFactory> = match settings.policy {
        PolicyKind::Oracle => {
            eprintln!(
                "policy: oracle (the scripted SimWorld expert, privileged: it reads the UI tree)"
            );
            Arc::new(ScriptedPolicy::Oracle)
        }
        PolicyKind::Random => Arc::new(ScriptedPolicy::Random {
            seed: settings.seed,
        }),
        PolicyKind::Remote => {
            eprintln!(
                "policy: remote (each step asks a node started with `segactl node --serve-inference`)"
            );
            Arc::new(RemoteInference::new(
                REMOTE_INFERENCE_TIMEOUT,
                REMOTE_INFERENCE_WAIT,
            ))
        }
        PolicyKind::Model if settings.engine.inference.is_some() => {
            let e = settings
                .engine
                .policy(&settings.model, settings.seed)?
                .context("an engine was named")?;
            eprintln!(
                "policy: engine {} model {:?} (temperature {}, top-p {}, ≤{} tokens; {} retries, \
                 {} in flight)",
                e.client.cfg.base_url,
                e.client.cfg.model,
                e.decoding.temperature,
                e.decoding.top_p,
                e.decoding.max_new_tokens,
                e.client.cfg.retry.retries,
                e.client.cfg.max_in_flight
            );
            Arc::new(e)
        }
        PolicyKind::Model => {
            let m = settings.model.policy(
                settings.seed,
                settings.max_batch,
                Duration::from_millis(settings.max_wait_ms),
            )?;
            let d = &m.spec.decoding;
            eprintln!(
                "policy: model {}{} (temperature {}, top-p {}, top-k {}, ≤{} tokens{})",
                m.spec.dir.display(),
                m.spec
                    .adapter
                    .as_ref()
                    .map_or(String::new(), |a| format!(" + adapter {}", a.display())),
                d.temperature,
                d.top_p,
                d.top_k,
                d.max_new_tokens,
                if d.image { "" } else { ", no screenshot" }
            );
            Arc::new(m)
        }
    };

    let mut memory = settings.memory.setup(
        &settings.out,
        settings.model.dir.as_deref(),
        settings.model.device,
    )?;
    if let Some(m) = &mut memory {
        m.cfg.chaos_rate = chaos.memory;
        m.cfg.chaos_seed = chaos.seed;
    }
    match &memory {
        None => eprintln!("memory: off"),
        Some(m) => eprintln!(
            "memory: {} (φ {}{}, ψ {}; H {}, K {}, λ {}, {})",
            m.cfg.dir.display(),
            m.text.name(),
            if settings.memory.text_encoder.is_none() {
                " — the weight-free fallback; --text-encoder DIR loads MiniLM"
            } else {
                ""
            },
            m.image.name(),
            m.cfg.horizon,
            m.cfg.semantic_k,
            m.cfg.lambda,
            settings.memory.strategy
        ),
    }

    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    let metrics_addr = runtime.block_on(async { install_metrics(&settings.metrics_addr) })?;
    if let Some(a) = metrics_addr {
        eprintln!("metrics: http://{a}/metrics");
    }
    let sim = SimConfig {
        realism: match settings.realism {
            RealismKind::Default => Realism::default(),
            RealismKind::None => Realism::none(),
        },
        ..sim
    };
    let env: Arc<dyn rollout::EnvFactory> = match adb_devices {
        Some(devices) => Arc::new(sega_actors::emulator::adb::AdbFactory {
            devices,
            sim,
            wait_for_device: Duration::from_secs(10),
            chaos,
        }),
        None => Arc::new(SimFactory {
            sim,
            chaos,
            step_delay: Duration::from_millis(settings.step_delay_ms),
        }),
    };
    let learner = match &settings.learn {
        None => None,
        Some(out) => Some(learner_config(&settings, policy.as_ref(), out)?),
    };
    let local_env = env.clone();
    let served_by = policy.clone();
    let step_timeout = Duration::from_millis(settings.step_timeout_ms);
    let cfg = RolloutConfig {
        run_dir: run_dir.clone(),
        tasks: suite,
        group_size: settings.group_size,
        workers: settings.workers,
        screenshots: settings.screenshots,
        env,
        policy,
        timeouts: Timeouts {
            step: Duration::from_millis(settings.step_timeout_ms),
            ..Timeouts::default()
        },
        restart: RestartPolicy::default(),
        memory,
        learner,
    };
    let quiet = args.quiet;
    let started = Instant::now();
    let result = runtime.block_on(async move {
        let handle = rollout::start(cfg).await?;
        let head = match cluster {
            Some(c) => {
                let cfg = HeadConfig {
                    listen: c.listen,
                    cookie: c.cookie,
                    timeout: step_timeout,
                    tls: c.tls,
                };
                Some(start_head(cfg, &handle, local_env).await?)
            }
            None => None,
        };
        if handle.torn_tail {
            eprintln!("resume: discarded a torn last line of episodes.jsonl");
        }
        if handle.resumed > 0 {
            eprintln!("resume: {} episodes already recorded", handle.resumed);
        }
        let bar = if quiet {
            ProgressBar::hidden()
        } else {
            ProgressBar::new(0)
        };
        bar.set_style(
            ProgressStyle::with_template(
                "{bar:30} {pos}/{len} episodes  {msg}  [{elapsed_precise}]",
            )
            .expect("a valid progress template"),
        );
        let waiter = {
            let sup = handle.supervisor.clone();
            tokio::spawn(async move {
                sup.call(
                    |reply| sega_actors::supervisor::SupervisorMessage::WaitFinished { reply },
                    None,
                )
                .await
            })
        };
        while !waiter.is_finished() {
            if let Some(p) = handle.progress().await {
                bar.set_length(p.ledger.total as u64);
                bar.set_position(p.ledger.done as u64);
                let secs = started.elapsed().as_secs_f64().max(1e-3);
                bar.set_message(format!(
                    "{:.1} episodes/s  success {:.1}%  in flight {}",
                    p.recorded as f64 / secs,
                    100.0 * p.successes as f64 / p.recorded.max(1) as f64,
                    p.ledger.in_flight
                ));
            }
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
        bar.finish_and_clear();
        let outcome = waiter
            .await
            .map_err(|e| anyhow::anyhow!("waiting for the rollout: {e}"))?
            .map_err(|e| anyhow::anyhow!("the rollout supervisor is gone: {e}"))?;
        let _ = handle.join.await;
        if let Some(head) = head {
            stop_head(&head, served_by.remote());
        }
        match outcome {
            ractor::rpc::CallResult::Success(r) => r.map_err(|e| anyhow::anyhow!(e)),
            other => Err(anyhow::anyhow!(
                "the rollout ended without an answer: {other:?}"
            )),
        }
    });
    // Hung env threads (a chaos hang, a stuck device) must not hold the process.
    runtime.shutdown_timeout(Duration::from_millis(500));
    let outcome = result?;
    write_outcome(&run, &outcome)?;
    summarize(&run, started.elapsed().as_secs_f64(), &outcome)
}

/// What `--listen-nodes` makes of the rollout: where it listens, the cookie (read from
/// `--cookie-file`, never a flag's value) and the TLS settings, if any.
struct ClusterFlags {
    listen: SocketAddr,
    cookie: String,
    tls: Option<sega_actors::cluster::tls::Tls>,
}

fn cluster_flags(args: &RolloutArgs) -> anyhow::Result<Option<ClusterFlags>> {
    match (&args.listen_nodes, &args.cookie_file) {
        (Some(addr), Some(file)) => {
            let cookie = sega_actors::cluster::read_cookie(file)
                .with_context(|| format!("reading the cookie file {}", file.display()))?;
            let tls = args.tls.load().context("--tls-cert/--tls-key/--tls-ca")?;
            Ok(Some(ClusterFlags {
                listen: *addr,
                cookie,
                tls,
            }))
        }
        (None, Some(_)) => anyhow::bail!("--cookie-file is for --listen-nodes"),
        _ if args.tls.given() => {
            anyhow::bail!("--tls-cert/--tls-key/--tls-ca are for --listen-nodes")
        }
        _ => Ok(None),
    }
}

/// Makes the rollout a cluster head: nodes' devices become its workers.
async fn start_head(
    cfg: HeadConfig,
    handle: &rollout::RolloutHandle,
    local_env: Arc<dyn rollout::EnvFactory>,
) -> anyhow::Result<Head> {
    let head = sega_actors::cluster::head::listen(cfg, handle.supervisor.clone(), local_env)
        .await
        .context("listening for nodes")?;
    eprintln!("cluster: listening for nodes on {}", head.addr);
    if head.tls {
        eprintln!("cluster: TLS required: nodes present a certificate of the cluster's CA");
    }
    Ok(head)
}

/// Prints what crossed the wire and closes the nodes' sessions.
fn stop_head(head: &Head, remote: Option<&RemoteInference>) {
    let (calls, out, inn) = head.wire.totals();
    eprintln!(
        "cluster: {calls} env calls, {out} bytes to nodes, {inn} bytes from nodes ({:.0} bytes a call)",
        (out + inn) as f64 / calls.max(1) as f64
    );
    if let Some(r) = remote {
        let by_node: Vec<String> = r
            .stats
            .decisions()
            .iter()
            .map(|(node, n)| format!("{node} {n}"))
            .collect();
        let (out, inn) = r.stats.bytes();
        eprintln!(
            "cluster: decisions by node: {}; {out} bytes of steps to nodes, {inn} bytes of decisions back",
            if by_node.is_empty() { "none".to_string() } else { by_node.join(", ") }
        );
    }
    head.stop();
}

/// How long one step's decision may take on a node (`--policy remote`); the worker's own
/// inference timeout (60 s) is longer than this and the wait below together, so a slow node
/// reads as the node's error, not as the worker's timeout.
const REMOTE_INFERENCE_TIMEOUT: Duration = Duration::from_secs(30);
/// How long a step waits for a node serving inference to join (or to come back).
const REMOTE_INFERENCE_WAIT: Duration = Duration::from_secs(20);

/// The online learner of `--learn OUT`: it trains its own copy of the policy's checkpoint,
/// sampling its groups where the policy is served (the model thread, or the engine).
fn learner_config(
    settings: &Settings,
    policy: &dyn sega_actors::rollout::PolicyFactory,
    out: &Path,
) -> anyhow::Result<sega_actors::learner::actor::LearnerConfig> {
    let (dir, template, image, device, through) = match (policy.model(), policy.engine()) {
        (Some(m), _) => (
            m.spec.dir.clone(),
            m.spec.template.clone(),
            m.spec.decoding.image,
            m.spec.device,
            String::new(),
        ),
        (None, Some(e)) => {
            anyhow::ensure!(
                e.client.cfg.flavor != EngineFlavor::LlamaCpp,
                "--learn cannot sample through llama.cpp's server (--engine-flavor llama-cpp): \
                 it returns no token ids, and the learner trains on the tokens it sampled, nor \
                 does it load adapters at run time"
            );
            let dir = settings.model.dir.clone().context(
                "--learn with --inference openai:… needs --model DIR: the learner trains its \
                 own copy of the checkpoint the engine serves",
            )?;
            let through = format!(", sampling through {}", e.client.cfg.base_url);
            (
                dir,
                e.template.clone(),
                e.decoding.image,
                settings.model.device,
                through,
            )
        }
        (None, None) => {
            anyhow::bail!("--learn trains a model: it needs --policy model --model DIR")
        }
    };
    eprintln!(
        "learner: online GRPO into {} ({}{through})",
        out.display(),
        settings.learner.describe()
    );
    Ok(sega_actors::learner::actor::LearnerConfig {
        template,
        image,
        device,
        ..settings.learner.config(dir, out.to_path_buf())
    })
}

/// `outcome.json`, replaced whole: this session's restarts by actor and cause, for tools that
/// read a run (`segactl bench soak`, campaigns) without parsing the summary.
fn write_outcome(
    run: &RunDir,
    outcome: &sega_actors::rollout::RolloutOutcome,
) -> anyhow::Result<()> {
    let path = run.outcome();
    let tmp = path.with_extension("json.tmp");
    std::fs::write(&tmp, serde_json::to_vec_pretty(outcome)?)
        .and_then(|_| std::fs::rename(&tmp, &path))
        .with_context(|| format!("writing {}", path.display()))
}

fn summarize(
    run: &RunDir,
    secs: f64,
    outcome: &sega_actors::rollout::RolloutOutcome,
) -> anyhow::Result<()> {
    let log = read_episodes(&run.episodes())?;
    let mut by_family: BTreeMap<&str, (u64, u64)> = BTreeMap::new();
    let mut by_outcome: BTreeMap<&str, u64> = BTreeMap::new();
    let mut by_node: BTreeMap<&str, u64> = BTreeMap::new();
    let mut steps = 0u64;
    let mut malformed = 0u64;
    for r in &log.records {
        malformed += r.steps.iter().filter(|s| !s.format_ok).count() as u64;
        let f = by_family.entry(r.task.family.as_str()).or_default();
        f.1 += 1;
        if r.outcome == Outcome::Success {
            f.0 += 1;
        }
        *by_outcome.entry(r.outcome.as_str()).or_default() += 1;
        *by_node
            .entry(r.node.as_deref().unwrap_or("head"))
            .or_default() += 1;
        steps += r.steps.len() as u64;
    }
    let n = log.records.len() as u64;
    let ok: u64 = by_family.values().map(|v| v.0).sum();
    outln!("run -> {}", run.root.display())?;
    outln!(
        "{n} episodes recorded, {steps} steps; this session {secs:.1} s; {} restarts, {} workers retired",
        outcome.restarts, outcome.retired_workers
    )?;
    outln!(
        "\n{:<12} {:>9} {:>9} {:>8}",
        "family",
        "episodes",
        "success",
        "rate"
    )?;
    for (fam, (s, t)) in &by_family {
        outln!(
            "{fam:<12} {t:>9} {s:>9} {:>7.1}%",
            100.0 * *s as f64 / (*t).max(1) as f64
        )?;
    }
    outln!(
        "{:<12} {n:>9} {ok:>9} {:>7.1}%",
        "all",
        100.0 * ok as f64 / n.max(1) as f64
    )?;
    let outcomes: Vec<String> = by_outcome.iter().map(|(k, v)| format!("{k} {v}")).collect();
    outln!("outcomes: {}", outcomes.join(", "))?;
    if by_node.keys().any(|n| *n != "head") {
        let nodes: Vec<String> = by_node.iter().map(|(k, v)| format!("{k} {v}")).collect();
        outln!("episodes by node: {}", nodes.join(", "))?;
    }
    if malformed > 0 {
        outln!(
            "format failures: {malformed} of {steps} steps ({:.1}%) did not parse; each played a wait \
             and is recorded with its output and reason (steps[].format_error)",
            100.0 * malformed as f64 / steps.max(1) as f64
        )?;
    }
    if !outcome.restarts_by.is_empty() {
        let r: Vec<String> = outcome
            .restarts_by
            .iter()
            .map(|(a, c, n)| format!("{a}/{c} {n}"))
            .collect();
        outln!("restarts: {}", r.join(", "))?;
    }
    Ok(())
}
