//! `segactl bench evolve`: the same self-evolution work run lock-step and asynchronously, in one
//! run.
//!
//! The work is `--rounds` × `--episodes-per-round` episodes on SimWorld devices with a simulated
//! per-step latency (an emulator is slow), feeding `--rounds` × `--steps-per-round` GRPO steps of
//! the online learner (`learner::actor`, the code `rollout --learn` runs).
//!
//! - **Lock-step** (the loop DistRL and AReaL measure against): collect a round's episodes with
//!   the newest adapter, stop, hand every step of them to the learner, wait for its steps (each
//!   publishes an adapter), and start the next round's rollout with the adapter just published.
//!   The learner and its model thread stay loaded across rounds; only the rollout restarts.
//! - **Asynchronous** (`rollout --learn`, staleness bound 1): one rollout whose workers never
//!   wait for the learner; it is stopped once it has recorded the episodes and the learner has
//!   taken the steps (the workers keep collecting meanwhile, and those episodes count toward
//!   trajectories/h).
//!
//! Printed for each: wall time to the same work, trajectories/h, GRPO steps/h and the mean
//! staleness (learner version − data version) of what the learner admitted. Lock-step's first
//! step of a round trains the version that collected the data and each later one a version
//! further, so its bound is raised to `steps_per_round - 1`; the asynchronous run keeps 1.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Args;
use metrics_util::debugging::{DebugValue, DebuggingRecorder, Snapshotter};
use ractor::Actor;
use sega_actors::emulator::sim::tasks;
use sega_actors::inference::model::lora::LoraConfig;
use sega_actors::inference::model::server::ModelServer;
use sega_actors::inference::model::weights::Checkpoint;
use sega_actors::inference::model_policy::{ModelPolicy, ModelSpec};
use sega_actors::learner::actor::{LearnerActor, LearnerArgs, LearnerConfig};
use sega_actors::learner::dataset::from_episodes;
use sega_actors::learner::evolve::GrpoConfig;
use sega_actors::learner::schedule::CosineSchedule;
use sega_actors::memory::episodic::DEFAULT_HORIZON;
use sega_actors::prompt::PromptTemplate;
use sega_actors::protocol::learner::{
    LearnerMessage, LearnerStatus, SamplingServer, TrainingContext,
};
use sega_actors::rollout::{self, RestartPolicy, RolloutConfig, Timeouts};
use sega_actors::task::TaskInstance;
use sega_actors::telemetry;
use sega_actors::trajectory::read_episodes;

use crate::cli::SimArgs;

#[derive(Debug, Args)]
pub struct BenchEvolveArgs {
    /// The checkpoint served and trained (`segactl model init` makes sega-tiny).
    #[arg(long)]
    pub model: PathBuf,
    /// Environment workers.
    #[arg(long, default_value_t = 4)]
    pub workers: usize,
    /// Lock-step rounds (collect, then train); the asynchronous run does the same total.
    #[arg(long, default_value_t = 3)]
    pub rounds: usize,
    #[arg(long, default_value_t = 8)]
    pub episodes_per_round: usize,
    #[arg(long, default_value_t = 2)]
    pub steps_per_round: u64,
    /// Steps an episode may take at most.
    #[arg(long, default_value_t = 3)]
    pub episode_steps: u32,
    /// Simulated device latency per step, ms.
    #[arg(long, default_value_t = 200)]
    pub latency_ms: u64,
    /// GRPO's G.
    #[arg(long, default_value_t = 4)]
    pub group_size: usize,
    /// Recorded steps per GRPO step.
    #[arg(long, default_value_t = 4)]
    pub contexts_per_step: usize,
    /// New tokens per rollout step and per sampled completion.
    #[arg(long, default_value_t = 24)]
    pub max_new_tokens: usize,
    #[arg(long, default_value_t = 8)]
    pub lora_rank: usize,
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
    /// Directory for the runs and learners (removed at the end unless --keep).
    #[arg(long, default_value = "runs/bench-evolve")]
    pub out: PathBuf,
    #[arg(long)]
    pub keep: bool,
    #[command(flatten)]
    pub sim: SimArgs,
}

/// One side's result.
struct Side {
    secs: f64,
    episodes: usize,
    steps: u64,
    mean_staleness: f64,
}

impl Side {
    fn per_hour(&self, n: f64) -> f64 {
        n * 3600.0 / self.secs.max(1e-9)
    }
}

pub fn run(args: BenchEvolveArgs) -> anyhow::Result<()> {
    let recorder = DebuggingRecorder::new();
    let snap = recorder.snapshotter();
    recorder
        .install()
        .context("installing the in-process metrics recorder")?;
    anyhow::ensure!(
        args.workers >= 1 && args.rounds >= 1 && args.episodes_per_round >= 1,
        "--workers, --rounds and --episodes-per-round must be at least 1"
    );
    anyhow::ensure!(
        args.steps_per_round >= 1 && args.group_size >= 2 && args.contexts_per_step >= 1,
        "--steps-per-round and --contexts-per-step must be at least 1, --group-size at least 2"
    );
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    let _ = std::fs::remove_dir_all(&args.out);
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let (episodes, steps) = (
        args.rounds * args.episodes_per_round,
        args.rounds as u64 * args.steps_per_round,
    );
    outln!(
        "bench evolve: {episodes} episodes (<= {} steps, {} ms device latency, {} workers) and \
         {steps} GRPO steps (G {}, {} contexts a step), {} model, load average {}",
        args.episode_steps,
        args.latency_ms,
        args.workers,
        args.group_size,
        args.contexts_per_step,
        args.model.display(),
        load_average()
    )?;
    let lock = rt.block_on(lockstep(&args, &snap))?;
    let asynchronous = rt.block_on(asynchronous(&args, &snap, episodes, steps))?;
    report(&lock, &asynchronous)?;
    outln!("load average after: {}", load_average())?;
    rt.shutdown_timeout(Duration::from_secs(1));
    if !args.keep {
        let _ = std::fs::remove_dir_all(&args.out);
    }
    Ok(())
}

fn report(lock: &Side, asy: &Side) -> anyhow::Result<()> {
    for (name, s) in [("lock-step (baseline)", lock), ("asynchronous", asy)] {
        outln!(
            "    {name:<22}: {:>7.1} s, {:>3} episodes, {:>2} GRPO steps: {:>7.0} trajectories/h, \
             {:>6.0} GRPO steps/h, mean staleness {:.2}",
            s.secs,
            s.episodes,
            s.steps,
            s.per_hour(s.episodes as f64),
            s.per_hour(s.steps as f64),
            s.mean_staleness
        )?;
    }
    outln!(
        "    asynchronous over lock-step: {:.2}x wall time to the same work, {:.2}x \
         trajectories/h, {:.2}x GRPO steps/h",
        lock.secs / asy.secs.max(1e-9),
        asy.per_hour(asy.episodes as f64) / lock.per_hour(lock.episodes as f64).max(1e-9),
        asy.per_hour(asy.steps as f64) / lock.per_hour(lock.steps as f64).max(1e-9)
    )?;
    Ok(())
}

/// The 1, 5 and 15 minute load averages.
fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_else(|_| "unknown".into())
}

/// `n` distinct tasks starting at `from` in a fixed order, each cut to the episode budget.
fn suite(args: &BenchEvolveArgs, from: usize, n: usize) -> Vec<TaskInstance> {
    let per = (from + n).div_ceil(8).max(1) as u32;
    let mut all = tasks::suite(args.seed, per, &[]);
    all.sort_by(|a, b| (a.index, &a.template).cmp(&(b.index, &b.template)));
    all.into_iter()
        .skip(from)
        .take(n)
        .map(|mut t| {
            t.step_budget = t.step_budget.min(args.episode_steps.max(1));
            t
        })
        .collect()
}

fn spec(args: &BenchEvolveArgs, adapter: Option<PathBuf>) -> ModelSpec {
    let mut spec = ModelSpec::new(&args.model);
    spec.adapter = adapter;
    spec.decoding.max_new_tokens = args.max_new_tokens;
    spec.template = PromptTemplate::compact();
    spec.seed = args.seed;
    spec.serve.max_batch = 16.max(args.workers * args.group_size);
    spec
}

fn learner_config(args: &BenchEvolveArgs, out: PathBuf) -> LearnerConfig {
    LearnerConfig {
        lora: LoraConfig {
            r: args.lora_rank,
            lora_alpha: 2.0 * args.lora_rank as f64,
            ..LoraConfig::paper()
        },
        template: PromptTemplate::compact(),
        grpo: GrpoConfig {
            lr: 1e-4,
            group_size: args.group_size,
            contexts_per_step: args.contexts_per_step,
            max_new_tokens: args.max_new_tokens,
            schedule: CosineSchedule::released(args.rounds as u64 * args.steps_per_round),
            seed: args.seed,
            ..GrpoConfig::default()
        },
        publish_every: 1,
        max_staleness: 1,
        server_timeout: Duration::from_secs(600),
        lock_wait: Duration::from_secs(60),
        ..LearnerConfig::new(args.model.clone(), out)
    }
}

fn rollout_config(
    args: &BenchEvolveArgs,
    run_dir: PathBuf,
    tasks: Vec<TaskInstance>,
    policy: ModelSpec,
    learner: Option<LearnerConfig>,
) -> anyhow::Result<RolloutConfig> {
    let sim = crate::commands::sim_config(&args.sim)?;
    Ok(RolloutConfig {
        memory: None,
        run_dir,
        tasks,
        group_size: 1,
        workers: args.workers,
        // Lock-step's learner reads each step's screenshot back from the run directory.
        screenshots: learner.is_none(),
        env: super::env(&sim, args.latency_ms),
        policy: Arc::new(ModelPolicy::new(policy)),
        timeouts: Timeouts {
            inference: Duration::from_secs(600),
            ..Timeouts::default()
        },
        restart: RestartPolicy::default(),
        learner,
    })
}

async fn status(learner: &ractor::ActorRef<LearnerMessage>) -> anyhow::Result<LearnerStatus> {
    let answer = learner
        .call(
            |reply| LearnerMessage::Status { reply },
            Some(Duration::from_secs(30)),
        )
        .await
        .context("asking the learner for its status")?;
    match answer {
        ractor::rpc::CallResult::Success(s) => Ok(s),
        other => anyhow::bail!("the learner did not answer: {other:?}"),
    }
}

/// Waits until the learner has taken `steps` steps (it has no event for it, so ask every 20 ms:
/// a step takes seconds); gives up at `deadline`, or as soon as `stuck` explains why the steps
/// cannot come.
async fn until_steps(
    learner: &ractor::ActorRef<LearnerMessage>,
    steps: u64,
    deadline: Instant,
    stuck: impl AsyncFn(&LearnerStatus) -> Option<String>,
) -> anyhow::Result<LearnerStatus> {
    let mut tick = tokio::time::interval(Duration::from_millis(20));
    loop {
        tick.tick().await;
        let s = status(learner).await?;
        if s.step >= steps {
            return Ok(s);
        }
        if let Some(why) = stuck(&s).await {
            anyhow::bail!(why);
        }
        anyhow::ensure!(
            Instant::now() < deadline,
            "the learner took {} of {steps} steps before the deadline",
            s.step
        );
    }
}

/// The mean of every `sega_learner_staleness_versions` value recorded since the last snapshot.
fn mean_staleness(snap: &Snapshotter) -> f64 {
    let (mut sum, mut n) = (0.0, 0usize);
    for (key, _, _, value) in snap.snapshot().into_vec() {
        if key.key().name() != telemetry::LEARNER_STALENESS {
            continue;
        }
        if let DebugValue::Histogram(v) = value {
            sum += v.iter().map(|x| x.into_inner()).sum::<f64>();
            n += v.len();
        }
    }
    sum / n.max(1) as f64
}

/// Collect a round, stop, train on it, publish, resume with the new adapter.
async fn lockstep(args: &BenchEvolveArgs, snap: &Snapshotter) -> anyhow::Result<Side> {
    let dir = args.out.join("lockstep");
    // A round's data trains all its steps: the last of them is `steps_per_round - 1` versions
    // past the data, which the staleness bound must admit.
    let cfg = LearnerConfig {
        max_staleness: args.steps_per_round.saturating_sub(1).max(1),
        ..learner_config(args, dir.join("learner"))
    };
    let checkpoint = Checkpoint::load(
        &args.model,
        &candle_core::Device::Cpu,
        candle_core::DType::F32,
    )
    .with_context(|| format!("loading {}", args.model.display()))?;
    let (server, thread) = ModelServer::spawn(checkpoint, spec(args, None).serve, 0)?;
    let source: sega_actors::protocol::learner::ServerSource = {
        let server = server.clone();
        Arc::new(move || Some(SamplingServer::Model(server.clone())))
    };
    let (learner, join) = Actor::spawn(
        None,
        LearnerActor,
        LearnerArgs {
            cfg,
            server: source,
        },
    )
    .await
    .context("starting the lock-step learner")?;
    let _ = snap.snapshot();
    let started = Instant::now();
    let deadline = started + Duration::from_secs(3600);
    let (mut episodes, mut version) = (0, 0u64);
    for round in 0..args.rounds {
        let run_dir = dir.join(format!("round-{round}"));
        let adapter = (version > 0).then(|| published(&dir.join("learner"), version));
        let tasks = suite(
            args,
            round * args.episodes_per_round,
            args.episodes_per_round,
        );
        let cfg = rollout_config(args, run_dir.clone(), tasks, spec(args, adapter), None)?;
        rollout::start(cfg).await?.wait().await?;
        let contexts = round_contexts(&run_dir, version, args)?;
        episodes += args.episodes_per_round;
        learner.cast(LearnerMessage::Contexts(contexts))?;
        let target = (round as u64 + 1) * args.steps_per_round;
        version = until_steps(&learner, target, deadline, async |_| None)
            .await?
            .version;
    }
    let secs = started.elapsed().as_secs_f64();
    let steps = status(&learner).await?.step;
    learner.stop(None);
    let _ = join.await;
    // The last handle: the model thread ends once it has answered.
    drop(server);
    let _ = tokio::task::spawn_blocking(move || thread.join()).await;
    Ok(Side {
        secs,
        episodes,
        steps,
        mean_staleness: mean_staleness(snap),
    })
}

/// Where the lock-step learner published `version`.
fn published(learner_dir: &Path, version: u64) -> PathBuf {
    learner_dir.join("published").join(format!("v{version:06}"))
}

/// Every recorded step of a round as a context of `version`, repeated in order until there are
/// enough for the round's steps (a round of short episodes may record fewer).
fn round_contexts(
    run_dir: &Path,
    version: u64,
    args: &BenchEvolveArgs,
) -> anyhow::Result<Vec<TrainingContext>> {
    let log = read_episodes(&run_dir.join("episodes.jsonl"))?;
    let examples = from_episodes(&log.records, DEFAULT_HORIZON, Some(run_dir))?;
    anyhow::ensure!(
        !examples.is_empty(),
        "round {} recorded no steps",
        run_dir.display()
    );
    let need = args.contexts_per_step * args.steps_per_round as usize;
    Ok(examples
        .iter()
        .cycle()
        .take(need.max(examples.len()))
        .map(|example| TrainingContext {
            example: example.clone(),
            policy_version: version,
        })
        .collect())
}

/// `rollout --learn`: stopped once it has recorded `episodes` and the learner taken `steps`.
async fn asynchronous(
    args: &BenchEvolveArgs,
    snap: &Snapshotter,
    episodes: usize,
    steps: u64,
) -> anyhow::Result<Side> {
    let dir = args.out.join("async");
    let learner = learner_config(args, dir.join("learner"));
    // Room to keep collecting while the learner catches up.
    let tasks = suite(args, 0, 4 * episodes);
    let total = tasks.len();
    let cfg = rollout_config(
        args,
        dir.join("run"),
        tasks,
        spec(args, None),
        Some(learner),
    )?;
    let _ = snap.snapshot();
    let started = Instant::now();
    let handle = rollout::start(cfg).await?;
    let learner = handle
        .peers
        .get()
        .learner
        .context("the rollout has no learner")?;
    let recorded = handle.logged(episodes).await;
    anyhow::ensure!(
        recorded >= episodes,
        "the asynchronous rollout ended after {recorded} of {episodes} episodes"
    );
    let deadline = started + Duration::from_secs(3600);
    let starved = async |s: &LearnerStatus| {
        let played = handle.logged(0).await;
        (played >= total && s.pending < args.contexts_per_step).then(|| {
            format!(
                "the asynchronous rollout played {played} episodes and its learner took {} of \
                 {steps} steps ({} contexts dropped as stale past the bound of 1): raise \
                 --episodes-per-round or lower --steps-per-round",
                s.step, s.dropped_stale
            )
        })
    };
    until_steps(&learner, steps, deadline, starved).await?;
    let secs = started.elapsed().as_secs_f64();
    let episodes = handle.logged(0).await;
    let steps = status(&learner).await?.step;
    handle.stop().await?;
    Ok(Side {
        secs,
        episodes,
        steps,
        mean_staleness: mean_staleness(snap),
    })
}
