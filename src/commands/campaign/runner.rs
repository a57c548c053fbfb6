//! Runs a campaign's phases in order, each as a child `segactl`, skipping those already marked
//! done, so the same command continues a killed campaign at the phase it was in.

use std::ffi::OsString;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Instant;

use anyhow::{bail, ensure, Context};
use sega_actors::data::Card;
use sega_actors::eval::online::OnlineReport;
use sega_actors::prompt::PromptTemplate;
use sega_actors::trajectory::{read_episodes, Outcome};
use serde_json::json;

use super::phase::{read_marker, write_marker, Ctx, Layout, Marker, Phase};
use super::scenario::{Base, GrpoMode, PromptChoice, Scenario, Variant};
use super::telemetry;

pub struct Runner {
    pub variants: Vec<Variant>,
    pub scenario: Scenario,
    pub layout: Layout,
    /// The `segactl` binary the phases run (this one).
    pub exe: PathBuf,
    pub quiet: bool,
}

impl Runner {
    /// Starts a campaign directory, or checks that an existing one holds this scenario.
    pub fn prepare(&self) -> anyhow::Result<()> {
        let root = &self.layout.root;
        std::fs::create_dir_all(root).with_context(|| format!("creating {}", root.display()))?;
        let resolved = serde_json::to_string_pretty(&self.scenario)? + "\n";
        match std::fs::read_to_string(self.layout.scenario()) {
            Ok(held) if held == resolved => {}
            Ok(held)
                if serde_json::from_str::<Scenario>(&held).is_ok_and(|s| s == self.scenario) =>
            {
                // Written by an older segactl: the same settings, with the keys added since
                // at their defaults. Rewritten in today's form.
                atomic_write(&self.layout.scenario(), resolved.as_bytes())?
            }
            Ok(_) => bail!(
                "{} holds a campaign of a different scenario (its campaign.json); \
                 continue it with the scenario it was started with, or use a fresh --out",
                root.display()
            ),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                atomic_write(&self.layout.scenario(), resolved.as_bytes())?
            }
            Err(e) => return Err(e).context("reading campaign.json"),
        }
        let template = match &self.scenario.prompt {
            PromptChoice::Paper => PromptTemplate::default(),
            PromptChoice::Compact => PromptTemplate::compact(),
            PromptChoice::CompactScreen => PromptTemplate::compact_screen(),
            PromptChoice::CompactScreenAnswer => PromptTemplate::compact_screen_answer(),
            PromptChoice::CompactLabelsAnswer => PromptTemplate::compact_labels_answer(),
            PromptChoice::File(p) => PromptTemplate::load(p)?,
        };
        let text = serde_json::to_string_pretty(&template)? + "\n";
        atomic_write(&self.layout.prompt(), text.as_bytes())
    }

    /// Round 0, then every round of every variant, then the results.
    pub fn run(&self) -> anyhow::Result<()> {
        self.prepare()?;
        let base = self.init()?;
        let full = Variant::full();
        self.eval(&self.ctx(&full, 0, base))?;
        for v in &self.variants {
            for r in 1..=self.scenario.rounds.len() as u32 {
                self.round(v, r)?;
            }
        }
        Ok(())
    }

    fn ctx<'a>(&'a self, v: &'a Variant, round: u32, model: PathBuf) -> Ctx<'a> {
        let settings = v.round(&self.scenario, round.max(1));
        Ctx {
            scenario: &self.scenario,
            layout: &self.layout,
            variant: v,
            round,
            settings,
            model,
            quiet: self.quiet,
        }
    }

    /// The model a round starts from: the one the round before it evaluated.
    fn model_before(&self, v: &Variant, r: u32) -> anyhow::Result<PathBuf> {
        let name = if r == 1 { "" } else { v.name.as_str() };
        let m = read_marker(&self.layout.marker(name, r - 1, Phase::Eval))?
            .with_context(|| format!("round {} is not finished", r - 1))?;
        m.model.context("round's evaluation marker names no model")
    }

    fn round(&self, v: &Variant, r: u32) -> anyhow::Result<()> {
        let mut ctx = self.ctx(v, r, self.model_before(v, r)?);
        self.rollout(&ctx)?;
        self.data(&ctx)?;
        if ctx.settings.sft.enabled {
            ctx.model = self.train(&ctx, Phase::Sft)?;
        }
        if ctx.settings.grpo.enabled {
            ctx.model = self.train(&ctx, Phase::Grpo)?;
        }
        self.eval(&ctx)?;
        Ok(())
    }

    /// Runs `work` unless the phase's marker says it is done; writes the marker after it.
    fn phase(
        &self,
        ctx: &Ctx,
        phase: Phase,
        size: String,
        work: impl FnOnce() -> anyhow::Result<(Option<PathBuf>, serde_json::Value)>,
    ) -> anyhow::Result<Marker> {
        let path = self.layout.marker(&ctx.variant.name, ctx.round, phase);
        let variant = if ctx.round == 0 {
            "base"
        } else {
            &ctx.variant.name
        };
        let head = format!(
            "[{variant}] round {}/{} {}",
            ctx.round,
            self.scenario.rounds.len(),
            phase.as_str()
        );
        if let Some(m) = read_marker(&path)? {
            eprintln!("{head}: done ({:.1} s)", m.wall_s);
            return Ok(m);
        }
        eprintln!("{head}: {size}{}", self.eta(ctx, phase)?);
        telemetry::phase_started(variant, ctx.round, phase);
        let started = Instant::now();
        let (model, summary) = work().with_context(|| head.clone())?;
        let marker = Marker {
            phase,
            variant: variant.to_string(),
            round: ctx.round,
            wall_s: started.elapsed().as_secs_f64(),
            model,
            summary,
        };
        write_marker(&path, &marker)?;
        telemetry::phase_done(&marker);
        eprintln!("{head}: done in {:.1} s", marker.wall_s);
        Ok(marker)
    }

    /// `, ETA ~Ns` from the same phase of the round before, where there was one.
    fn eta(&self, ctx: &Ctx, phase: Phase) -> anyhow::Result<String> {
        if ctx.round <= 1 {
            return Ok(String::new());
        }
        let prev = read_marker(&self.layout.marker(&ctx.variant.name, ctx.round - 1, phase))?;
        Ok(prev.map_or(String::new(), |m| {
            format!(" (ETA ~{:.0} s, as round {})", m.wall_s, ctx.round - 1)
        }))
    }

    /// Runs `segactl ARGS`, its standard output appended to `log`, its progress bars on ours.
    fn child(&self, args: Vec<OsString>, log: &Path) -> anyhow::Result<()> {
        std::fs::create_dir_all(log.parent().expect("a log has a directory"))?;
        let out = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(log)?;
        let mut cmd = Command::new(&self.exe);
        cmd.args(&args)
            .stdin(Stdio::null())
            .stdout(out)
            .stderr(Stdio::inherit());
        die_with_parent(&mut cmd);
        let status = cmd
            .status()
            .with_context(|| format!("starting {}", self.exe.display()))?;
        if status.success() {
            return Ok(());
        }
        let text = std::fs::read_to_string(log).unwrap_or_default();
        let tail: Vec<&str> = text.lines().rev().take(5).collect();
        bail!(
            "`segactl {}` failed ({status}); its output is in {} (last lines: {})",
            args.iter()
                .map(|a| a.to_string_lossy())
                .collect::<Vec<_>>()
                .join(" "),
            log.display(),
            tail.into_iter().rev().collect::<Vec<_>>().join(" | ")
        )
    }

    /// The base model: `segactl model init` into a temporary directory, renamed into place.
    fn init(&self) -> anyhow::Result<PathBuf> {
        let full = Variant::full();
        let ctx = self.ctx(&full, 0, PathBuf::new());
        let settings = match &self.scenario.base {
            Base::Checkpoint(p) => return Ok(p.clone()),
            Base::Init(s) => s.clone(),
        };
        let dir = self.layout.base_model(&self.scenario);
        let m = self.phase(&ctx, Phase::Init, "sega-tiny".into(), || {
            let tmp = dir.with_extension("tmp");
            remove_dir(&tmp)?;
            if !dir.join("config.json").is_file() {
                let mut a: Vec<OsString> = ["model", "init", "--out"].map(OsString::from).into();
                a.push(tmp.clone().into());
                a.extend(["--seed".into(), settings.seed.to_string().into()]);
                if let Some(v) = settings.vocab_size {
                    a.extend(["--vocab-size".into(), v.to_string().into()]);
                }
                self.child(a, &self.layout.round("", 0).join("init.log"))?;
                std::fs::rename(&tmp, &dir)?;
            }
            Ok((Some(dir.clone()), json!({})))
        })?;
        m.model.context("the init marker names no model")
    }

    fn rollout(&self, ctx: &Ctx) -> anyhow::Result<Marker> {
        let r = &ctx.settings.rollout;
        let instances =
            sega_actors::emulator::sim::tasks::suite(self.scenario.seed, r.per_template, &r.tasks)
                .len()
                * r.group_size as usize;
        let size = format!("{instances} episodes, {} workers", r.workers);
        let run = self.layout.rollout(&ctx.variant.name, ctx.round);
        self.phase(ctx, Phase::Rollout, size, || {
            if run.exists() && !run.join("manifest.json").is_file() {
                // Killed before its manifest: nothing of it can be resumed.
                remove_dir(&run)?;
            }
            self.child(ctx.rollout(), &run.with_extension("log"))?;
            Ok((None, rollout_summary(&run)?))
        })
    }

    fn data(&self, ctx: &Ctx) -> anyhow::Result<Marker> {
        let d = &ctx.settings.data;
        let size = format!("D_ground {} + D_evolve ≤ {} rows", d.ground, d.evolve);
        let dir = self.layout.round(&ctx.variant.name, ctx.round).join("data");
        self.phase(ctx, Phase::Data, size, || {
            remove_stale_builds(&dir)?;
            if !dir.join("dataset.json").is_file() {
                self.child(ctx.data(), &dir.with_extension("log"))?;
            }
            let card: Card =
                serde_json::from_str(&std::fs::read_to_string(dir.join("dataset.json"))?)
                    .context("reading the dataset card")?;
            Ok((None, data_summary(&card)))
        })
    }

    /// Stage I or II; the model it leaves is its newest checkpoint, or (LoRA) that adapter
    /// merged into the stage's base.
    fn train(&self, ctx: &Ctx, phase: Phase) -> anyhow::Result<PathBuf> {
        let (steps, rank) = match phase {
            Phase::Sft => (ctx.settings.sft.steps, ctx.settings.sft.lora_rank),
            _ => (ctx.settings.grpo.steps, ctx.settings.grpo.lora_rank),
        };
        let g = &ctx.settings.grpo;
        let online = phase == Phase::Grpo && g.mode == GrpoMode::Online;
        let size = match phase {
            Phase::Sft => format!("{steps} steps x {} samples", ctx.settings.sft.global_batch),
            _ if online => format!(
                "online beside a rollout of the round's tasks, {} contexts x G {} a step",
                g.contexts_per_step, g.group_size
            ),
            _ => format!(
                "{steps} steps x {} contexts x G {}",
                g.contexts_per_step, g.group_size
            ),
        };
        let dir = self.layout.round(&ctx.variant.name, ctx.round);
        let out = dir.join(phase.as_str());
        let m = self.phase(ctx, phase, size, || {
            let mut rollout = None;
            if online {
                rollout = Some(self.learn_online(ctx, &out)?);
            } else {
                let args = if phase == Phase::Sft {
                    ctx.sft()
                } else {
                    ctx.grpo()
                };
                self.child(args, &out.with_extension("log"))?;
            }
            let ckpt = sega_actors::learner::checkpoint::latest(&out)?.with_context(|| {
                format!("{} holds no checkpoint", out.display())
                    + if online {
                        " (the online learner made no step: the rollout recorded fewer steps \
                         than grpo.contexts_per_step, or every one was stale)"
                    } else {
                        ""
                    }
            })?;
            let model = if rank == 0 {
                ckpt
            } else {
                self.merge(ctx, &ckpt, &dir.join(format!("{}-merged", phase.as_str())))?
            };
            let mut trained = train_summary(&out.join("metrics.jsonl"), phase)?;
            if let Some(rollout) = rollout {
                trained["rollout"] = rollout;
            }
            Ok((Some(model), trained))
        })?;
        m.model.context("a training marker names no model")
    }

    /// Stage II online: the round's tasks played by the SFT model with the learner beside the
    /// rollout (into `out`); the rollout's summary.
    fn learn_online(&self, ctx: &Ctx, out: &Path) -> anyhow::Result<serde_json::Value> {
        let run = self.layout.grpo_rollout(&ctx.variant.name, ctx.round);
        if run.exists() && !run.join("manifest.json").is_file() {
            remove_dir(&run)?;
        }
        let config = out.with_extension("toml");
        atomic_write(&config, ctx.online_learner().as_bytes())?;
        self.child(ctx.grpo_online(&config), &out.with_extension("log"))?;
        rollout_summary(&run)
    }

    /// `adapter` folded into the stage's base (`ctx.model`) at `merged`, unless already there.
    fn merge(&self, ctx: &Ctx, adapter: &Path, merged: &Path) -> anyhow::Result<PathBuf> {
        if !merged.join("config.json").is_file() {
            let a: Vec<OsString> = vec![
                "model".into(),
                "merge".into(),
                "--model".into(),
                ctx.model.clone().into(),
                "--adapter".into(),
                adapter.into(),
                "--out".into(),
                merged.into(),
            ];
            self.child(a, &merged.with_extension("log"))?;
        }
        Ok(merged.to_path_buf())
    }

    /// The held-out suite (and the offline benches) for the round's model, played afresh.
    fn eval(&self, ctx: &Ctx) -> anyhow::Result<Marker> {
        let e = &ctx.settings.eval;
        let size = format!("held-out suite, {} per template", e.per_template);
        let out = self.layout.round(&ctx.variant.name, ctx.round).join("eval");
        self.phase(ctx, Phase::Eval, size, || {
            remove_dir(&out)?;
            self.child(ctx.eval(&out), &out.with_extension("log"))?;
            let text = std::fs::read_to_string(out.join("online.json"))?;
            let report: OnlineReport =
                serde_json::from_str(&text).context("reading the evaluation's online.json")?;
            let mut summary = json!({ "online": report });
            for b in &e.benches {
                let dir = out.join("offline");
                self.child(
                    ctx.offline_eval(&b.bench, &b.data, &dir),
                    &out.with_extension("log"),
                )?;
                summary[format!("bench:{}", b.bench)] =
                    read_table(&dir.join(&b.bench).join("table.csv"))?;
            }
            Ok((Some(ctx.model.clone()), summary))
        })
    }
}

/// Episodes, successes and relabels of a finished rollout.
fn rollout_summary(run: &Path) -> anyhow::Result<serde_json::Value> {
    let log = read_episodes(&run.join("episodes.jsonl"))?;
    let success = log
        .records
        .iter()
        .filter(|e| e.outcome == Outcome::Success)
        .count();
    let relabels = match std::fs::read_to_string(run.join("relabels.jsonl")) {
        Ok(t) => t.lines().filter(|l| !l.trim().is_empty()).count(),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => 0,
        Err(e) => return Err(e).context("reading relabels.jsonl"),
    };
    let subgoals: usize = log.records.iter().map(|e| e.subgoals.len()).sum();
    Ok(json!({
        "episodes": log.records.len(),
        "success": success,
        "relabels": relabels,
        "subgoals_reached": subgoals,
    }))
}

fn data_summary(card: &Card) -> serde_json::Value {
    json!({
        "ground_rows": card.ground.rows,
        "evolve_rows": card.evolve.rows,
        "gs_rows": card.evolve.by_source.get("relabel").copied().unwrap_or(0),
        "gs_share": card.gs_share,
        "ground_by_source": card.ground.by_source,
        "evolve_by_source": card.evolve.by_source,
    })
}

/// The first and last few steps' mean loss (SFT) or sampled reward (GRPO).
fn train_summary(metrics: &Path, phase: Phase) -> anyhow::Result<serde_json::Value> {
    let text = std::fs::read_to_string(metrics)
        .with_context(|| format!("reading {}", metrics.display()))?;
    let values: Vec<f64> = text
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l)?;
            let x = match phase {
                Phase::Sft => &v["loss"],
                _ => &v["reward"]["mean"],
            };
            Ok(x.as_f64().unwrap_or(f64::NAN))
        })
        .collect::<Result<_, serde_json::Error>>()
        .with_context(|| format!("reading {}", metrics.display()))?;
    ensure!(!values.is_empty(), "{} holds no step", metrics.display());
    let n = values.len().div_ceil(5).max(1);
    let mean = |s: &[f64]| s.iter().sum::<f64>() / s.len() as f64;
    let what = if phase == Phase::Sft {
        "loss"
    } else {
        "reward"
    };
    Ok(json!({
        "steps": values.len(),
        format!("{what}_first"): mean(&values[..n]),
        format!("{what}_last"): mean(&values[values.len() - n..]),
    }))
}

/// An offline bench's printed row (`table.csv`: a header and one row) as an object.
fn read_table(path: &Path) -> anyhow::Result<serde_json::Value> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let mut lines = text.lines();
    let (Some(head), Some(row)) = (lines.next(), lines.next()) else {
        bail!("{} has no header and row", path.display());
    };
    let map: serde_json::Map<String, serde_json::Value> = head
        .split(',')
        .zip(row.split(','))
        .map(|(k, v)| (k.to_string(), json!(v)))
        .collect();
    Ok(serde_json::Value::Object(map))
}

fn remove_dir(dir: &Path) -> anyhow::Result<()> {
    match std::fs::remove_dir_all(dir) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
            Err(e).with_context(|| format!("removing {}", dir.display()))
        }
        _ => Ok(()),
    }
}

/// `segactl data build` builds in `.NAME.tmp-<pid>` beside its output; a killed build leaves
/// one behind.
fn remove_stale_builds(out: &Path) -> anyhow::Result<()> {
    let (Some(parent), Some(name)) = (out.parent(), out.file_name()) else {
        return Ok(());
    };
    let prefix = format!(".{}.tmp-", name.to_string_lossy());
    let Ok(entries) = std::fs::read_dir(parent) else {
        return Ok(());
    };
    for e in entries.flatten() {
        if e.file_name().to_string_lossy().starts_with(&prefix) {
            remove_dir(&e.path())?;
        }
    }
    Ok(())
}

fn atomic_write(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, bytes).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("writing {}", path.display()))
}

/// A phase's process dies with the campaign (SIGKILL included), so a killed campaign never
/// leaves a child writing into a directory that its restart reuses.
fn die_with_parent(cmd: &mut Command) {
    #[cfg(target_os = "linux")]
    {
        use std::os::unix::process::CommandExt as _;
        let parent = std::process::id() as libc::pid_t;
        // SAFETY: between fork and exec only async-signal-safe calls: prctl, getppid, _exit.
        unsafe {
            cmd.pre_exec(move || {
                if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                // The parent may have died before the prctl took effect.
                if libc::getppid() != parent {
                    libc::_exit(1);
                }
                Ok(())
            });
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A campaign started by an older segactl (its campaign.json lacks keys added since, at
    /// their defaults) continues; one of other settings is still refused.
    #[test]
    fn a_campaign_json_missing_only_new_default_keys_is_the_same_scenario() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios");
        let scenario = Scenario::load(&dir.join("smoke.toml")).unwrap();
        let root = std::env::temp_dir().join(format!("segactl-prepare-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        std::fs::create_dir_all(&root).unwrap();
        let runner = Runner {
            variants: scenario.variants.clone(),
            scenario: scenario.clone(),
            layout: Layout { root: root.clone() },
            exe: PathBuf::from("segactl"),
            quiet: true,
        };
        let mut old = serde_json::to_value(&scenario).unwrap();
        for round in old["rounds"].as_array_mut().unwrap() {
            round["grpo"].as_object_mut().unwrap().remove("mode");
        }
        let file = runner.layout.scenario();
        std::fs::write(&file, serde_json::to_string_pretty(&old).unwrap()).unwrap();
        runner.prepare().unwrap();
        let now: serde_json::Value =
            serde_json::from_slice(&std::fs::read(&file).unwrap()).unwrap();
        assert_eq!(now["rounds"][0]["grpo"]["mode"], "offline", "rewritten");
        old["rounds"][0]["sft"]["steps"] = 99.into();
        std::fs::write(&file, serde_json::to_string_pretty(&old).unwrap()).unwrap();
        let err = runner.prepare().unwrap_err();
        assert!(format!("{err:#}").contains("different scenario"), "{err:#}");
        std::fs::remove_dir_all(&root).unwrap();
    }
}
