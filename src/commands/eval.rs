//! `segactl eval`: score a policy, or another system's predictions, on the paper's offline
//! benchmarks (`--bench`), or play the held-out SimWorld suite through the rollout runtime
//! (`--suite sim`), the model in-process or through an OpenAI-compatible engine
//! (`--inference openai:URL`, as `segactl rollout`); `segactl eval make-fixtures` writes small
//! datasets in every released format from SimWorld screens.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use clap::{Args, Subcommand, ValueEnum};
use sega_actors::emulator::sim::apps::Realism;
use sega_actors::emulator::sim::SimConfig;
use sega_actors::eval::metrics::{ClickRule, Rules, TextRule};
use sega_actors::eval::offline::{self, Agent, Predictions};
use sega_actors::eval::{fixtures, online, Bench};
use sega_actors::inference::policy::RandomPolicy;
use sega_actors::rollout::{PolicyFactory, ScriptedPolicy};

use crate::cli::SimArgs;

/// `segactl eval` flags.
#[derive(Debug, Args)]
#[command(args_conflicts_with_subcommands = true)]
pub struct EvalArgs {
    #[command(subcommand)]
    pub command: Option<EvalCommand>,
    /// An offline benchmark, read from `--data`.
    #[arg(long, value_enum, conflicts_with = "suite")]
    pub bench: Option<BenchName>,
    /// The online suite (SimWorld task instances on held-out seeds).
    #[arg(long, value_enum)]
    pub suite: Option<SuiteName>,
    /// The benchmark's directory, laid out as released (see the README's Evaluation section).
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Who acts: `oracle` replays the ground truth offline (the SimWorld expert online),
    /// `random` is uniform over the action space, `model` the trained policy.
    #[arg(long, value_enum, default_value_t = EvalPolicy::Oracle)]
    pub policy: EvalPolicy,
    /// Score this JSONL of `{"id": step id, "action": Action JSON}` instead of running a policy.
    #[arg(long, conflicts_with = "suite")]
    pub predictions: Option<PathBuf>,
    /// Matching rules preset: screenspot, os-atlas, guiodyssey, strict [default: the
    /// benchmark's own].
    #[arg(long)]
    pub rules: Option<String>,
    /// Override the click rule: in_box, distance, box_or_distance.
    #[arg(long)]
    pub click_rule: Option<String>,
    /// Override the text rule: exact, token_f1, anls.
    #[arg(long)]
    pub text_rule: Option<String>,
    /// Only the first N episodes of the benchmark.
    #[arg(long)]
    pub limit: Option<usize>,
    /// Where report.json and the CSV files go.
    #[arg(long, default_value = "eval-out")]
    pub out: PathBuf,
    #[command(flatten)]
    pub model: crate::cli::ModelFlags,
    #[command(flatten)]
    pub engine: crate::cli::EngineFlags,
    /// Seed of the random policy, and of the held-out suite.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Online: held-out instances per template.
    #[arg(long, default_value_t = 2)]
    pub per_template: u32,
    /// Online: only templates whose name starts with one of these, comma-separated.
    #[arg(long, value_delimiter = ',')]
    pub tasks: Vec<String>,
    /// Online: environment workers.
    #[arg(long, default_value_t = 4)]
    pub workers: usize,
    /// Online: training run directories whose suite seed and episodes the suite must avoid
    /// (suite seeds 0-65535 are always avoided).
    #[arg(long)]
    pub train_runs: Vec<PathBuf>,
    #[command(flatten)]
    pub sim: SimArgs,
}

#[derive(Debug, Subcommand)]
pub enum EvalCommand {
    /// Write ScreenSpot, AndroidControl and GUIOdyssey fixtures from SimWorld oracle episodes.
    MakeFixtures {
        #[arg(long)]
        out: PathBuf,
        /// Episodes per template.
        #[arg(long, default_value_t = 1)]
        per_template: u32,
        /// Templates to play, comma-separated [default: one per app family].
        #[arg(long, value_delimiter = ',')]
        tasks: Vec<String>,
        #[arg(long, default_value_t = 540)]
        width: u32,
        #[arg(long, default_value_t = 1200)]
        height: u32,
    },
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum BenchName {
    Screenspot,
    AndroidcontrolLow,
    AndroidcontrolHigh,
    Guiodyssey,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum SuiteName {
    Sim,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum EvalPolicy {
    Oracle,
    Random,
    Model,
}

/// The policy of `--policy model` and its name in the report: the checkpoint in-process, or
/// the engine `--inference openai:URL` names (built as `segactl rollout` builds it); evaluation
/// decodes greedily unless told otherwise.
fn model_policy(args: &EvalArgs) -> anyhow::Result<(Arc<dyn PolicyFactory>, String)> {
    let mut m = super::model::ModelSettings::default();
    m.decoding.temperature = 0.0;
    m.apply(&args.model);
    let mut e = super::serve::EngineSettings::default();
    e.apply(&args.engine);
    if let Some(engine) = e.policy(&m, args.seed)? {
        let name = format!("engine:{}", engine.client.cfg.model);
        return Ok((Arc::new(engine), name));
    }
    let model = m.policy(args.seed, 16, Duration::from_millis(2))?;
    let name = format!("model:{}", file_name(&model.spec.dir));
    Ok((Arc::new(model), name))
}

pub fn run(args: EvalArgs) -> anyhow::Result<()> {
    if let Some(EvalCommand::MakeFixtures {
        out,
        per_template,
        tasks,
        width,
        height,
    }) = &args.command
    {
        return make_fixtures(out, *per_template, tasks, *width, *height);
    }
    match (args.bench, args.suite) {
        (Some(b), _) => offline_bench(&args, b),
        (None, Some(SuiteName::Sim)) => online_suite(&args),
        (None, None) => {
            anyhow::bail!("say what to evaluate: --bench NAME --data DIR, or --suite sim")
        }
    }
}

fn bench(b: BenchName) -> Bench {
    match b {
        BenchName::Screenspot => Bench::ScreenSpot,
        BenchName::AndroidcontrolLow => Bench::AndroidControlLow,
        BenchName::AndroidcontrolHigh => Bench::AndroidControlHigh,
        BenchName::Guiodyssey => Bench::GuiOdyssey,
    }
}

fn rules(args: &EvalArgs, b: Bench) -> anyhow::Result<Rules> {
    let name = args.rules.as_deref().unwrap_or(b.default_rules());
    let mut rules = Rules::preset(name).with_context(|| {
        format!(
            "unknown --rules {name:?}; presets: {}",
            Rules::PRESETS.join(", ")
        )
    })?;
    if let Some(c) = &args.click_rule {
        rules.click = ClickRule::parse(c).with_context(|| {
            format!("unknown --click-rule {c:?}; one of in_box, distance, box_or_distance")
        })?;
        rules.name = format!("{}+click={c}", rules.name);
    }
    if let Some(t) = &args.text_rule {
        rules.text = TextRule::parse(t)
            .with_context(|| format!("unknown --text-rule {t:?}; one of exact, token_f1, anls"))?;
        rules.name = format!("{}+text={t}", rules.name);
    }
    Ok(rules)
}

fn offline_bench(args: &EvalArgs, b: BenchName) -> anyhow::Result<()> {
    let b = bench(b);
    let rules = rules(args, b)?;
    let data = args
        .data
        .as_ref()
        .context("--bench needs --data DIR (the benchmark as released)")?;
    let mut ds = b
        .load(data)
        .with_context(|| format!("loading {b} from {}", data.display()))?;
    if let Some(n) = args.limit {
        let mut kept = std::collections::BTreeSet::new();
        ds.steps.retain(|s| {
            if kept.len() < n || kept.contains(&s.episode) {
                kept.insert(s.episode.clone());
                true
            } else {
                false
            }
        });
    }
    anyhow::ensure!(
        !ds.steps.is_empty(),
        "{} holds no {b} steps",
        data.display()
    );
    let predictions;
    let mut random = RandomPolicy::new(args.seed);
    let mut model_session;
    let (agent, name) = match (&args.predictions, args.policy) {
        (Some(p), _) => {
            predictions = Predictions::read(p)?;
            (
                Agent::Predictions(&predictions),
                format!("predictions:{}", file_name(p)),
            )
        }
        (None, EvalPolicy::Oracle) => (Agent::Replay, "oracle (ground truth)".to_string()),
        (None, EvalPolicy::Random) => (Agent::Policy(&mut random), "random".to_string()),
        (None, EvalPolicy::Model) => {
            let (factory, name) = model_policy(args)?;
            if let Some(m) = factory.model() {
                m.warm()
                    .map_err(|e| anyhow::anyhow!("loading --model: {e}"))?;
            }
            model_session = factory.create(0);
            (Agent::Policy(model_session.as_mut()), name)
        }
    };
    let is_random = name == "random";
    let mut report = offline::evaluate(&ds, agent, &rules)?;
    report.agent = name;
    out!("{}", report.table())?;
    if is_random {
        if let Some(floor) = offline::random_grounding_floor(&ds, &rules) {
            outln!("expected grounding of the uniform random policy: {floor:.2}%")?;
        }
    }
    let dir = args.out.join(b.as_str());
    for p in report.write(&dir)? {
        outln!("wrote {}", p.display())?;
    }
    Ok(())
}

fn file_name(p: &Path) -> String {
    p.file_name().map_or_else(
        || p.display().to_string(),
        |n| n.to_string_lossy().into_owned(),
    )
}

fn online_suite(args: &EvalArgs) -> anyhow::Result<()> {
    let policy: Arc<dyn PolicyFactory> = match args.policy {
        EvalPolicy::Oracle => Arc::new(ScriptedPolicy::Oracle),
        EvalPolicy::Random => Arc::new(ScriptedPolicy::Random { seed: args.seed }),
        EvalPolicy::Model => model_policy(args)?.0,
    };
    anyhow::ensure!(args.workers >= 1, "--workers must be at least 1");
    anyhow::ensure!(args.per_template >= 1, "--per-template must be at least 1");
    let sim: SimConfig = super::sim_config(&args.sim)?;
    let mut exclude = online::Exclusions::standard();
    for run in &args.train_runs {
        exclude
            .add_run(run)
            .with_context(|| format!("reading training run {}", run.display()))?;
    }
    let (tasks, dropped) =
        online::heldout_suite(args.seed, args.per_template, &args.tasks, &exclude);
    anyhow::ensure!(
        !tasks.is_empty(),
        "no task template matches {:?}; `segactl sim tasks` lists them",
        args.tasks
    );
    let cfg = online::OnlineConfig {
        sim: SimConfig {
            realism: match args.sim.realism {
                crate::cli::RealismKind::Default => Realism::default(),
                crate::cli::RealismKind::None => Realism::none(),
            },
            ..sim
        },
        tasks,
        suite_seed: online::HELDOUT_NAMESPACE ^ args.seed,
        dropped_as_training: dropped,
        workers: args.workers,
        policy,
        run_dir: args.out.join("online-run"),
    };
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    let result = runtime.block_on(online::run(cfg));
    runtime.shutdown_timeout(Duration::from_millis(500));
    let report = result?;
    out!("{}", report.table())?;
    for p in report.write(&args.out)? {
        outln!("wrote {}", p.display())?;
    }
    Ok(())
}

fn make_fixtures(
    out: &Path,
    per_template: u32,
    tasks: &[String],
    width: u32,
    height: u32,
) -> anyhow::Result<()> {
    let mut cfg = fixtures::FixtureConfig::default();
    cfg.sim.width = width;
    cfg.sim.height = height;
    cfg.per_template = per_template;
    if !tasks.is_empty() {
        cfg.templates = tasks.to_vec();
    }
    let episodes = fixtures::record(&cfg)?;
    let s = sega_actors::eval::export::write_all(out, &episodes)?;
    outln!(
        "{} oracle episodes -> {}: screenspot/ {} samples, android_control/ {} episodes, guiodyssey/ {} episodes",
        s.episodes,
        out.display(),
        s.screenspot_samples,
        s.android_control_episodes,
        s.odyssey_episodes
    )?;
    Ok(())
}
