//! `segactl bench rollout`: the actor runtime measured against baselines in the same run.
//!
//! (a) orchestration efficiency: steps/s of the actor runtime with N workers over N plain
//!     threads driving the same environments and policy, in alternating rounds (`--rounds`);
//! (b) latency hiding: with a simulated per-step device latency (an emulator is slow), N
//!     workers against 1 worker;
//! (c) the inference batch-size distribution with N workers;
//! (d) TTME's cost: the actor runtime with a memory (retrieval at every step, experiences and
//!     rules remembered after every episode) against the same run without one, and the
//!     retrieval latency on the memory thread;
//! (e) with `--model DIR`: the model policy's rollout steps/s with and without the prefix
//!     cache, with N workers (every worker's step joins the model thread's running batch)
//!     against 1 worker, and against N workers under dynamic batching, same episodes and
//!     sampling seeds.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use metrics_util::debugging::{DebugValue, DebuggingRecorder, Snapshotter};
use sega_actors::baseline::{self, Assignment, Factories, Judged, Report, WorkerFactory};
use sega_actors::emulator::chaos::ChaosConfig;
use sega_actors::emulator::env::EmulatorError;
use sega_actors::emulator::env_thread;
use sega_actors::emulator::episode::StepHook;
use sega_actors::emulator::sim::{tasks, SimConfig};
use sega_actors::inference::policy::Policy;
use sega_actors::memory::bank::MemoryConfig;
use sega_actors::observation::Observation;
use sega_actors::prompt::render::accessibility_text;
use sega_actors::rollout::{
    self, EnvFactory, MemorySetup, PolicyFactory, RestartPolicy, RolloutConfig, ScriptedPolicy,
    SimFactory, Timeouts,
};
use sega_actors::task::StateProbe;
use sega_actors::task::TaskInstance;
use sega_actors::telemetry;
use sega_actors::trajectory::{append_jsonl, read_episodes, EpisodeRecord, Step};
use sega_actors::verifier::hindsight::{self, Hindsight, Live};

use crate::cli::BenchArgs;

pub mod adb;
pub mod cluster;
pub mod evolve;
pub mod soak;

#[derive(Default)]
struct Measured {
    steps: u64,
    secs: f64,
    /// The process's CPU time (user + system) over the run, s.
    cpu: f64,
    /// Of `cpu`, the kernel's share, s.
    sys: f64,
    /// Minor page faults and context switches (voluntary + involuntary) over the run.
    faults: u64,
    switches: u64,
    /// Of `cpu`, what the env threads took (rendering, stepping, probing), s.
    env_cpu: f64,
}

impl Measured {
    /// Adds another run's steps, time and CPU (rounds of one comparison).
    fn add(&mut self, other: &Measured) {
        self.steps += other.steps;
        self.secs += other.secs;
        self.cpu += other.cpu;
        self.sys += other.sys;
        self.faults += other.faults;
        self.switches += other.switches;
        self.env_cpu += other.env_cpu;
    }

    fn rate(&self) -> f64 {
        self.steps as f64 / self.secs.max(1e-9)
    }

    /// CPU time per step, ms: with `rate`, whether a slower side does more work or waits more.
    fn cpu_ms_per_step(&self) -> f64 {
        1e3 * self.cpu / self.steps.max(1) as f64
    }

    /// The kernel's CPU, page faults and context switches a step, for the round's line.
    fn per_step(&self) -> String {
        let n = self.steps.max(1) as f64;
        format!(
            "env threads {:.2} ms, the rest {:.2} ms, sys {:.2} ms, {:.0} faults, {:.1} switches a step",
            1e3 * self.env_cpu / n,
            1e3 * (self.cpu - self.env_cpu) / n,
            1e3 * self.sys / n,
            self.faults as f64 / n,
            self.switches as f64 / n
        )
    }

    /// What the process used between `since` and now, over `steps` steps in `secs`.
    fn since(since: &Usage, now: Usage, steps: u64, secs: f64) -> Measured {
        Measured {
            steps,
            secs,
            cpu: now.cpu - since.cpu,
            sys: now.sys - since.sys,
            faults: now.faults - since.faults,
            switches: now.switches - since.switches,
            env_cpu: now.env_cpu - since.env_cpu,
        }
    }
}

/// The process's resource use so far (every thread), from `getrusage`.
struct Usage {
    cpu: f64,
    sys: f64,
    faults: u64,
    switches: u64,
    /// The CPU of the env threads that have ended, s.
    env_cpu: f64,
}

impl Usage {
    fn now() -> Usage {
        // SAFETY: getrusage writes one plain struct it is handed.
        let mut u: libc::rusage = unsafe { std::mem::zeroed() };
        unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut u) };
        let t = |v: libc::timeval| v.tv_sec as f64 + v.tv_usec as f64 * 1e-6;
        Usage {
            cpu: t(u.ru_utime) + t(u.ru_stime),
            sys: t(u.ru_stime),
            faults: u.ru_minflt as u64,
            switches: (u.ru_nvcsw + u.ru_nivcsw) as u64,
            env_cpu: env_thread::env_cpu().0.as_secs_f64(),
        }
    }

    /// Once every env thread running now has ended (a rollout's end stops its workers, whose
    /// env threads close their envs and exit just after): what the process used then.
    fn after_env_threads(running_before: u64) -> Usage {
        let deadline = Instant::now() + Duration::from_secs(10);
        while env_thread::env_cpu().1 > running_before && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(1));
        }
        Usage::now()
    }
}

/// The process's CPU time so far (user + system, every thread), s.
fn cpu_secs() -> f64 {
    Usage::now().cpu
}

fn env(sim: &SimConfig, delay_ms: u64) -> Arc<dyn EnvFactory> {
    Arc::new(SimFactory {
        sim: sim.clone(),
        chaos: ChaosConfig::default(),
        step_delay: Duration::from_millis(delay_ms),
    })
}

/// What the plain threads do beside playing: nothing, or the work the actor runtime does with
/// every step and episode besides orchestrating it: each step's accessibility text (the
/// worker records it), the Verifier's goal-shifting (a replay checked against the episode's
/// start and end, §4.2) on the thread that played the episode, and the Recorder's appending
/// and fsyncing of its line and its D_GS relabels' lines on the thread that collects the
/// reports.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Baseline {
    PlayOnly,
    SameWork,
}

/// The plain threads' factories, with the Verifier's work done by each thread's step hook.
struct SameWork {
    plain: Factories,
    how: Hindsight,
}

impl WorkerFactory for SameWork {
    type Env = Judged;

    fn env(&self, worker: usize) -> Judged {
        self.plain.env(worker)
    }

    fn policy(&self, worker: usize) -> Box<dyn Policy> {
        self.plain.policy(worker)
    }

    fn hook(&self, _worker: usize) -> Box<dyn StepHook + Send> {
        Box::new(Verified(self.how.clone()))
    }
}

/// What an EnvWorker and the Verifier add to a step and an episode.
struct Verified(Hindsight);

impl StepHook for Verified {
    /// The Verifier's replay is checked against the episode's start and end alone.
    fn probes_every_step(&self) -> bool {
        false
    }

    fn on_step(&mut self, step: &mut Step, obs: &Observation, _after: Option<&StateProbe>) {
        step.screen_text = accessibility_text(obs);
    }

    fn end(
        &mut self,
        record: &mut EpisodeRecord,
        before: &StateProbe,
        after: &StateProbe,
    ) -> Result<(), EmulatorError> {
        let actions = record.actions();
        let live = Live {
            start: before,
            end: after,
            steps: &[],
        };
        record.subgoals = hindsight::shift(&self.0, &record.task, &actions, live)?.reached;
        Ok(())
    }
}

fn threads(
    env: Arc<dyn EnvFactory>,
    policy: Arc<dyn PolicyFactory>,
    tasks: &[TaskInstance],
    workers: usize,
    baseline: Baseline,
) -> anyhow::Result<Measured> {
    let assignments = tasks
        .iter()
        .map(|t| Assignment {
            task: t.clone(),
            replica: 0,
        })
        .collect();
    let dir = scratch_dir("baseline");
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let how = env.hindsight();
    let plain = Factories { env, policy };
    let (started, usage) = (Instant::now(), Usage::now());
    let rx = match baseline {
        Baseline::PlayOnly => baseline::run(Arc::new(plain), assignments, workers),
        Baseline::SameWork => {
            baseline::run(Arc::new(SameWork { plain, how }), assignments, workers)
        }
    };
    let mut steps = 0;
    for report in rx {
        let rec = match report {
            Report::Done(rec) => rec,
            Report::Failed { error, .. } => anyhow::bail!("baseline episode failed: {error}"),
        };
        steps += rec.steps.len() as u64;
        if baseline == Baseline::SameWork {
            append_jsonl(&dir.join("episodes.jsonl"), &*rec)?;
            for r in hindsight::relabels(&rec) {
                append_jsonl(&dir.join("relabels.jsonl"), &r)?;
            }
        }
    }
    let measured = Measured::since(&usage, Usage::now(), steps, started.elapsed().as_secs_f64());
    let _ = std::fs::remove_dir_all(&dir);
    Ok(measured)
}

/// A fresh directory name under the system's temporary directory.
fn scratch_dir(what: &str) -> std::path::PathBuf {
    std::env::temp_dir().join(format!(
        "segactl-bench-{what}-{}-{}",
        std::process::id(),
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos())
    ))
}

fn actors(
    rt: &tokio::runtime::Runtime,
    env: Arc<dyn EnvFactory>,
    policy: Arc<dyn PolicyFactory>,
    tasks: &[TaskInstance],
    workers: usize,
    memory: Option<MemorySetup>,
) -> anyhow::Result<Measured> {
    let dir = scratch_dir("actors");
    let cfg = RolloutConfig {
        memory,
        run_dir: dir.clone(),
        tasks: tasks.to_vec(),
        group_size: 1,
        workers,
        screenshots: false,
        env,
        policy,
        timeouts: Timeouts::default(),
        restart: RestartPolicy::default(),
        learner: None,
    };
    let running = env_thread::env_cpu().1;
    let (started, usage) = (Instant::now(), Usage::now());
    rt.block_on(async {
        let handle = rollout::start(cfg).await?;
        handle.wait().await
    })?;
    let secs = started.elapsed().as_secs_f64();
    let mut measured = Measured::since(&usage, Usage::after_env_threads(running), 0, secs);
    let log = read_episodes(&dir.join("episodes.jsonl"))?;
    measured.steps = log.records.iter().map(|r| r.steps.len() as u64).sum();
    let _ = std::fs::remove_dir_all(&dir);
    Ok(measured)
}

/// Every histogram's values since the last snapshot (a snapshot drains them, so take one and
/// read all of it), by metric name and label values.
struct Histograms(BTreeMap<(String, Vec<String>), Vec<f64>>);

impl Histograms {
    fn merge(&mut self, other: Histograms) {
        for (k, v) in other.0 {
            self.0.entry(k).or_default().extend(v);
        }
    }

    fn take(snap: &Snapshotter) -> Histograms {
        let mut out: BTreeMap<(String, Vec<String>), Vec<f64>> = BTreeMap::new();
        for (key, _, _, value) in snap.snapshot().into_vec() {
            if let DebugValue::Histogram(values) = value {
                let k = key.key();
                let labels = k.labels().map(|l| l.value().to_string()).collect();
                out.entry((k.name().to_string(), labels))
                    .or_default()
                    .extend(values.into_iter().map(|v| v.into_inner()));
            }
        }
        Histograms(out)
    }

    /// The values of the histograms named `name`, by label values.
    fn named<'a>(&'a self, name: &'a str) -> impl Iterator<Item = (&'a [String], &'a [f64])> {
        self.0
            .iter()
            .filter(move |((n, _), _)| n == name)
            .map(|((_, labels), v)| (labels.as_slice(), v.as_slice()))
    }

    /// The Inference actor's queue waits (request to handling), s, sorted.
    fn queue_waits(&self) -> Vec<f64> {
        let mut v: Vec<f64> = self
            .named(telemetry::BATCH_WAIT)
            .flat_map(|(_, v)| v.iter().copied())
            .collect();
        v.sort_by(f64::total_cmp);
        v
    }

    /// Where the workers' time went in a run of `secs` with `workers` workers: each step
    /// phase's summed latency (over every node) as a share of the workers' total time.
    fn phase_shares(&self, workers: usize, secs: f64) -> Vec<(String, f64)> {
        let total = workers as f64 * secs.max(1e-9);
        let mut by_phase: BTreeMap<String, f64> = BTreeMap::new();
        for (labels, v) in self.named(telemetry::STEP_LATENCY) {
            // `phase` is the first label; `node` follows it on the worker's phases.
            let phase = labels.first().cloned().unwrap_or_default();
            *by_phase.entry(phase).or_default() += v.iter().sum::<f64>() / total;
        }
        by_phase.into_iter().collect()
    }

    fn memory_latencies(&self, op: &str) -> Vec<f64> {
        self.named(telemetry::MEMORY_LATENCY)
            .filter(|(labels, _)| labels.iter().any(|l| l == op))
            .flat_map(|(_, v)| v.iter().copied())
            .collect()
    }
}

pub fn rollout(args: BenchArgs) -> anyhow::Result<()> {
    let recorder = DebuggingRecorder::new();
    let snap = recorder.snapshotter();
    recorder
        .install()
        .context("installing the in-process metrics recorder")?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    let sim = super::sim_config(&args.sim)?;
    if !args.model_only {
        scripted(&args, &rt, &snap, &sim)?;
    }
    if args.model.model.is_some() {
        model(&args, &rt, &sim)?;
    } else if args.model_only {
        anyhow::bail!("--model-only needs --model DIR");
    }
    rt.shutdown_timeout(Duration::from_secs(1));
    Ok(())
}

/// (e): the model policy with and without the prefix cache, N workers against 1, continuous
/// against dynamic batching.
fn model(args: &BenchArgs, rt: &tokio::runtime::Runtime, sim: &SimConfig) -> anyhow::Result<()> {
    use sega_actors::inference::model::server::Scheduling;
    use sega_actors::inference::model_policy::ModelPolicy;
    let mut settings = super::model::ModelSettings::default();
    settings.decoding.max_new_tokens = 32;
    settings.apply(&args.model);
    let w = args.workers;
    let base = settings.policy(args.seed, 16.max(w), Duration::from_millis(2))?;
    let with = |scheduling, prefix_cache| -> Arc<dyn PolicyFactory> {
        let mut spec = base.spec.clone();
        spec.serve.scheduling = scheduling;
        spec.serve.prefix_cache = prefix_cache;
        Arc::new(ModelPolicy::new(spec))
    };
    let mut suite = tasks::suite(args.seed, 8, &[]);
    suite.sort_by(|a, b| (a.index, &a.template).cmp(&(b.index, &b.template)));
    suite.truncate(args.model_episodes.max(w));
    for t in &mut suite {
        t.step_budget = t.step_budget.min(args.model_steps.max(1));
    }
    let d = &base.spec.decoding;
    outln!(
        "\n(e) model policy {}: {} episodes x {} steps, <= {} new tokens per step, temperature {}",
        base.spec.dir.display(),
        suite.len(),
        args.model_steps,
        d.max_new_tokens,
        d.temperature
    )?;
    let run = |scheduling, prefix, tasks: &[TaskInstance], workers| {
        actors(
            rt,
            env(sim, 0),
            with(scheduling, prefix),
            tasks,
            workers,
            None,
        )
    };
    // Warm the page cache and the allocator.
    run(Scheduling::Continuous, false, &suite[..1], 1)?;
    let share = &suite[..suite.len().div_ceil(w).max(1)];
    let one_off = run(Scheduling::Continuous, false, share, 1)?;
    let one = run(Scheduling::Continuous, true, share, 1)?;
    let many_off = run(Scheduling::Continuous, false, &suite, w)?;
    let many = run(Scheduling::Continuous, true, &suite, w)?;
    let dynamic = run(Scheduling::Dynamic, true, &suite, w)?;
    let rows = [
        ("1 worker, no prefix cache (baseline)", &one_off),
        ("1 worker, prefix cache", &one),
        (
            &format!("{w} workers, continuous, no prefix cache") as &str,
            &many_off,
        ),
        (&format!("{w} workers, continuous, prefix cache"), &many),
        (&format!("{w} workers, dynamic, prefix cache"), &dynamic),
    ];
    for (name, m) in rows {
        outln!(
            "    {name:<40}: {:>5} steps in {:>7.2} s = {:>6.2} steps/s ({:.2}x)",
            m.steps,
            m.secs,
            m.rate(),
            m.rate() / one_off.rate()
        )?;
    }
    outln!(
        "    prefix cache on/off: {:.2}x with 1 worker, {:.2}x with {w}; {w} workers over 1: \
         {:.2}x with the cache ({:.2}x without); continuous/dynamic {:.2}",
        one.rate() / one_off.rate(),
        many.rate() / many_off.rate(),
        many.rate() / one.rate(),
        many_off.rate() / one_off.rate(),
        many.rate() / dynamic.rate()
    )?;
    if args.through_serve {
        through_serve(rt, sim, &base.spec, &suite, w, &many)?;
    }
    Ok(())
}

/// (f): the N-worker rollout of (e) with its steps sent over loopback HTTP to `segactl serve`'s
/// API (started here, on 127.0.0.1:0, over a model thread of the same settings).
fn through_serve(
    rt: &tokio::runtime::Runtime,
    sim: &SimConfig,
    spec: &sega_actors::inference::model_policy::ModelSpec,
    suite: &[TaskInstance],
    w: usize,
    in_process: &Measured,
) -> anyhow::Result<()> {
    use sega_actors::inference::engine::policy::EnginePolicy;
    use sega_actors::inference::engine::{EngineClient, EngineConfig, RetryPolicy};
    use sega_actors::inference::openai::serve::{self, ServeOptions};
    let opts = ServeOptions {
        name: "sega".into(),
        adapter: spec.adapter.clone(),
        api_key: None,
        limits: Default::default(),
        body_limit: 32 << 20,
        serve: spec.serve.clone(),
    };
    // The in-process side loads its model inside its timed run (the Inference actor starts
    // the model thread), so this side's time counts the server's load too.
    let (load_started, load_cpu) = (Instant::now(), cpu_secs());
    let device = spec.device.open()?;
    let (state, _thread) = serve::start(&spec.dir, &device, &opts)?;
    let (load_secs, load_cpu) = (load_started.elapsed().as_secs_f64(), cpu_secs() - load_cpu);
    let url = rt.block_on(async {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
        let url = format!("http://{}/v1", listener.local_addr()?);
        let router = serve::router(state, opts.body_limit);
        tokio::spawn(async move { axum::serve(listener, router).await });
        anyhow::Ok(url)
    })?;
    let client = EngineClient::new(EngineConfig {
        base_url: url,
        model: "sega".into(),
        flavor: Default::default(),
        api_key: None,
        timeout: Duration::from_secs(600),
        retry: RetryPolicy::default(),
        max_in_flight: 64,
    })?;
    let policy = EnginePolicy::new(
        client,
        spec.template.clone(),
        spec.decoding.clone(),
        spec.seed,
    );
    let mut http = actors(rt, env(sim, 0), Arc::new(policy), suite, w, None)?;
    http.secs += load_secs;
    http.cpu += load_cpu;
    outln!(
        "(f) {w} workers through segactl serve (HTTP on loopback): {:>5} steps in {:>7.2} s = {:>6.2} steps/s \
         (the server's model load, {load_secs:.2} s, counted as in-process counts its own); in-process/HTTP {:.2}",
        http.steps,
        http.secs,
        http.rate(),
        in_process.rate() / http.rate()
    )?;
    Ok(())
}

/// (a)-(d): the runtime with the scripted oracle.
fn scripted(
    args: &BenchArgs,
    rt: &tokio::runtime::Runtime,
    snap: &Snapshotter,
    sim: &SimConfig,
) -> anyhow::Result<()> {
    let (rt, snap, sim) = (rt, snap, sim.clone());
    let policy: Arc<dyn PolicyFactory> = Arc::new(ScriptedPolicy::Oracle);
    // Round-robin over templates, so any prefix mixes every app and episode length.
    let mut suite = tasks::suite(args.seed, 8, &[]);
    suite.sort_by(|a, b| (a.index, &a.template).cmp(&(b.index, &b.template)));
    let n = args.episodes.min(suite.len());
    suite.truncate(n);
    let w = args.workers;
    outln!(
        "segactl bench rollout: SimWorld {}x{}, oracle policy, {} workers, {} episodes",
        sim.width,
        sim.height,
        w,
        n
    )?;

    outln!("\n(a) orchestration efficiency: actor runtime vs plain threads, same envs and policy")?;
    // Warm up fonts, caches and the runtime's threads so neither side pays for them.
    let warm = &suite[..w.min(n)];
    threads(env(&sim, 0), policy.clone(), warm, w, Baseline::SameWork)?;
    actors(rt, env(&sim, 0), policy.clone(), warm, w, None)?;
    Histograms::take(snap);
    let (mut same, mut play, mut act) = Default::default();
    let mut shipped = Histograms(BTreeMap::new());
    for round in 1..=args.rounds {
        // Odd rounds run the same-work side first, even rounds the runtime first (the play-only
        // side between them): this machine's speed drifts over seconds, and over an even
        // number of rounds a steady drift then falls on both sides alike.
        let same_work = || threads(env(&sim, 0), policy.clone(), &suite, w, Baseline::SameWork);
        let runtime = || actors(rt, env(&sim, 0), policy.clone(), &suite, w, None);
        let play_only = || threads(env(&sim, 0), policy.clone(), &suite, w, Baseline::PlayOnly);
        let (b, a, p) = if round % 2 == 1 {
            let b = same_work()?;
            let p = play_only()?;
            (b, runtime()?, p)
        } else {
            let a = runtime()?;
            let p = play_only()?;
            (same_work()?, a, p)
        };
        shipped.merge(Histograms::take(snap));
        outln!(
            "    round {round}: {w} plain threads, same work {:>6.1} steps/s (CPU {:.2} ms/step), actor runtime {:>6.1} (CPU {:.2}): {:.3}; plain threads playing only {:>6.1} (CPU {:.2}): {:.3}",
            b.rate(),
            b.cpu_ms_per_step(),
            a.rate(),
            a.cpu_ms_per_step(),
            a.rate() / b.rate(),
            p.rate(),
            p.cpu_ms_per_step(),
            a.rate() / p.rate()
        )?;
        outln!(
            "             same work {}; actor runtime {}",
            b.per_step(),
            a.per_step()
        )?;
        Measured::add(&mut same, &b);
        Measured::add(&mut act, &a);
        Measured::add(&mut play, &p);
    }
    let (same, act, play): (Measured, Measured, Measured) = (same, act, play);
    let side = |name: &str, m: &Measured| {
        outln!(
            "    {name:<25}: {:>6} steps in {:>6.2} s = {:>7.1} steps/s, CPU {:.2} ms/step",
            m.steps,
            m.secs,
            m.rate(),
            m.cpu_ms_per_step()
        )
    };
    side(&format!("{w} plain threads, same work"), &same)?;
    side("actor runtime", &act)?;
    side(&format!("{w} plain threads, play only"), &play)?;
    outln!(
        "    per step                 : same work {}; actor runtime {}",
        same.per_step(),
        act.per_step()
    )?;
    outln!(
        "    ratio                    : {:.3} over {} rounds (target >= 0.95); against threads that only play {:.3}",
        act.rate() / same.rate(),
        args.rounds,
        act.rate() / play.rate()
    )?;
    let histograms = shipped;
    let waits = histograms.queue_waits();
    let shares = histograms.phase_shares(w, act.secs);
    let listed: Vec<String> = shares
        .iter()
        .map(|(p, x)| format!("{p} {:.1}%", 100.0 * x))
        .collect();
    let rest = 1.0 - shares.iter().map(|(_, x)| x).sum::<f64>();
    outln!(
        "    worker time      : {}, the rest (messages, scheduling, episode ends) {:.1}%",
        listed.join(", "),
        100.0 * rest
    )?;
    if args.efficiency_only {
        return Ok(());
    }

    outln!(
        "\n(b) latency hiding: {} ms simulated device latency per step",
        args.delay_ms
    )?;
    let small = args.latency_episodes.min(n);
    let one = actors(
        rt,
        env(&sim, args.delay_ms),
        policy.clone(),
        &suite[..small.div_ceil(w).max(2)],
        1,
        None,
    )?;
    let many = actors(
        rt,
        env(&sim, args.delay_ms),
        policy.clone(),
        &suite[..small],
        w,
        None,
    )?;
    let speedup = many.rate() / one.rate();
    outln!(
        "    1 worker         : {:>6} steps in {:>6.2} s = {:>7.2} steps/s",
        one.steps,
        one.secs,
        one.rate()
    )?;
    outln!(
        "    {w} workers        : {:>6} steps in {:>6.2} s = {:>7.2} steps/s",
        many.steps,
        many.secs,
        many.rate()
    )?;
    outln!("    speed-up         : {speedup:.2}x (target >= 7x with 8 workers)")?;

    // A scripted policy acts request by request, on the Inference actor, as each arrives: it
    // has nothing to batch (the model's batching is part (e) and `model_decode`).
    outln!(
        "\n(c) the Inference actor's queue with {w} workers (run (a), scripted: a batch of one)"
    )?;
    if !waits.is_empty() {
        let q = |p: f64| waits[((waits.len() - 1) as f64 * p).round() as usize] * 1e6;
        outln!(
            "    wait from the worker's request to its handling: p50 {:.0} µs, p99 {:.0} µs over {} requests",
            q(0.5),
            q(0.99),
            waits.len()
        )?;
    }

    let memdir = std::env::temp_dir().join(format!("segactl-bench-memory-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&memdir);
    let setup = MemorySetup {
        cfg: MemoryConfig {
            dir: memdir.clone(),
            ..MemoryConfig::default()
        },
        text: super::memory::text_encoder(args.text_encoder.as_deref())?,
        image: super::memory::image_encoder(),
    };
    outln!(
        "\n(d) TTME cost: {w} workers with a memory (φ {}, ψ {}) vs without, same episodes",
        setup.text.name(),
        setup.image.name()
    )?;
    let without = actors(rt, env(&sim, 0), policy.clone(), &suite, w, None)?;
    let with = actors(rt, env(&sim, 0), policy.clone(), &suite, w, Some(setup))?;
    let _ = std::fs::remove_dir_all(&memdir);
    outln!(
        "    without memory   : {:>6} steps in {:>6.2} s = {:>7.1} steps/s",
        without.steps,
        without.secs,
        without.rate()
    )?;
    outln!(
        "    with memory      : {:>6} steps in {:>6.2} s = {:>7.1} steps/s",
        with.steps,
        with.secs,
        with.rate()
    )?;
    outln!(
        "    ratio            : {:.3} of the memory-less throughput",
        with.rate() / without.rate()
    )?;
    let mut retrieve = Histograms::take(snap).memory_latencies("retrieve");
    retrieve.sort_by(f64::total_cmp);
    if !retrieve.is_empty() {
        let q = |p: f64| retrieve[((retrieve.len() - 1) as f64 * p).round() as usize] * 1e3;
        outln!(
            "    retrieval on the memory thread: p50 {:.2} ms, p99 {:.2} ms over {} steps",
            q(0.5),
            q(0.99),
            retrieve.len()
        )?;
    }
    Ok(())
}
