//! `segactl memory stats|export|import|rebuild`, and the memory setup `segactl rollout` uses.

use sega_actors::inference::model::device::DeviceSpec;
use std::io::{BufRead, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::Context;
use sega_actors::memory::bank::{read_manifest, MemoryBank, MemoryConfig};
use sega_actors::memory::encoders::{
    HashedNgramEncoder, ImageEncoder, MiniLmEncoder, ScreenDescriptorEncoder, TextEncoder,
};
use sega_actors::memory::experiential::{ExperienceDraft, ExperienceEntry, Strategy};
use sega_actors::memory::semantic::{parse_rules, RuleDraft, RuleSource, SemanticEntry};
use sega_actors::memory::store::{self, TierLog};
use sega_actors::rollout::MemorySetup;
use serde::{Deserialize, Serialize};

use crate::cli::MemoryCommand;

/// Dimension of the hashed n-gram fallback (MiniLM's, so a later switch keeps index settings).
const HASHED_DIM: usize = 384;

/// φ: MiniLM from a directory, or the weight-free hashed n-gram fallback.
pub fn text_encoder(dir: Option<&Path>) -> anyhow::Result<Arc<dyn TextEncoder>> {
    Ok(match dir {
        Some(d) => Arc::new(
            MiniLmEncoder::load(d)
                .with_context(|| format!("loading the text encoder from {}", d.display()))?,
        ),
        None => Arc::new(HashedNgramEncoder::new(HASHED_DIM)),
    })
}

/// ψ: the weight-free screen descriptor (the documented default).
pub fn image_encoder() -> Arc<dyn ImageEncoder> {
    Arc::new(ScreenDescriptorEncoder::new())
}

/// ψ by name: `screen`, `policy` (the vision tower of `model`) or `clip:DIR`.
pub fn image_encoder_named(
    name: &str,
    model: Option<&Path>,
    device: DeviceSpec,
) -> anyhow::Result<Arc<dyn ImageEncoder>> {
    Ok(match name {
        "screen" => image_encoder(),
        "policy" => {
            let dir = model.context(
                "--image-encoder policy uses the policy's vision tower: give --model DIR",
            )?;
            let device = device.open().context("--device")?;
            Arc::new(
                sega_actors::memory::encoders::PolicyVisionEncoder::load_on(dir, &device)
                    .with_context(|| format!("loading the vision tower of {}", dir.display()))?,
            )
        }
        other => match other.strip_prefix("clip:") {
            Some(dir) => Arc::new(
                sega_actors::memory::encoders::ClipVisionEncoder::load(dir)
                    .with_context(|| format!("loading the CLIP/SigLIP tower in {dir}"))?,
            ),
            None => anyhow::bail!("--image-encoder {other:?}: expected screen, policy or clip:DIR"),
        },
    })
}

/// The rollout's memory settings, as the manifest records them.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MemorySettings {
    /// `auto` (`<out>/memory`), `off`, or a directory.
    pub dir: String,
    pub text_encoder: Option<PathBuf>,
    pub image_encoder: String,
    pub horizon: usize,
    pub k: usize,
    pub lambda: f32,
    pub strategy: String,
}

impl Default for MemorySettings {
    fn default() -> MemorySettings {
        let d = MemoryConfig::default();
        MemorySettings {
            dir: "auto".into(),
            text_encoder: None,
            image_encoder: "screen".into(),
            horizon: d.horizon,
            k: d.semantic_k,
            lambda: d.lambda,
            strategy: "top-k".into(),
        }
    }
}

impl MemorySettings {
    pub fn apply(&mut self, f: &crate::cli::MemoryFlags) {
        if let Some(v) = &f.memory {
            self.dir = v.clone();
        }
        if let Some(v) = &f.text_encoder {
            self.text_encoder = Some(v.clone());
        }
        if let Some(v) = &f.image_encoder {
            self.image_encoder = v.clone();
        }
        if let Some(v) = f.memory_horizon {
            self.horizon = v;
        }
        if let Some(v) = f.memory_k {
            self.k = v;
        }
        if let Some(v) = f.memory_lambda {
            self.lambda = v;
        }
        if let Some(v) = &f.memory_strategy {
            self.strategy = v.clone();
        }
    }

    /// The Memory actor's setup, or `None` with `--memory off`; `model` is the policy's
    /// checkpoint and `device` its device, for `--image-encoder policy`.
    pub fn setup(
        &self,
        out: &Path,
        model: Option<&Path>,
        device: DeviceSpec,
    ) -> anyhow::Result<Option<MemorySetup>> {
        if self.dir == "off" {
            return Ok(None);
        }
        anyhow::ensure!(self.horizon >= 1, "--memory-horizon must be at least 1");
        anyhow::ensure!(
            (0.0..=1.0).contains(&self.lambda),
            "--memory-lambda must be in [0, 1], got {}",
            self.lambda
        );
        let strategy: Strategy = self
            .strategy
            .parse()
            .map_err(|e: String| anyhow::anyhow!("--memory-strategy: {e}"))?;
        let dir = if self.dir == "auto" {
            out.join("memory")
        } else {
            PathBuf::from(&self.dir)
        };
        let text = text_encoder(self.text_encoder.as_deref())?;
        let cfg = MemoryConfig {
            dir,
            horizon: self.horizon,
            semantic_k: self.k,
            experiential_k: self.k,
            lambda: self.lambda,
            strategy,
            ..MemoryConfig::default()
        };
        cfg.validate()?;
        Ok(Some(MemorySetup {
            cfg,
            text,
            image: image_encoder_named(&self.image_encoder, model, device)?,
        }))
    }
}

fn open(dir: &Path, text_dir: Option<&Path>) -> anyhow::Result<MemoryBank> {
    anyhow::ensure!(
        sega_actors::memory::bank::is_memory_dir(dir),
        "{} is not a memory directory (no memory.json)",
        dir.display()
    );
    let cfg = MemoryConfig {
        dir: dir.to_path_buf(),
        ..MemoryConfig::default()
    };
    MemoryBank::open(cfg, text_encoder(text_dir)?, image_encoder())
        .with_context(|| format!("opening memory {}", dir.display()))
}

/// One line of `memory export` / `memory import`.
#[derive(Debug, Serialize, Deserialize)]
#[serde(tag = "tier", rename_all = "snake_case", deny_unknown_fields)]
enum Row {
    Semantic {
        text: String,
        #[serde(default)]
        when: Option<String>,
        #[serde(default)]
        source: Option<RuleSource>,
        /// k^sem; re-embedded when absent.
        #[serde(default)]
        key: Option<Vec<f32>>,
    },
    Experiential {
        entry: ExperienceEntry,
        /// k^task = ψ(screens); required (screenshots cannot be re-embedded from text).
        task_key: Vec<f32>,
    },
}

pub fn run(cmd: MemoryCommand) -> anyhow::Result<()> {
    match cmd {
        MemoryCommand::Stats {
            dir,
            text_encoder,
            json,
        } => {
            let bank = open(&dir, text_encoder.as_deref())?;
            let s = bank.stats();
            if json {
                outln!("{}", serde_json::to_string_pretty(&s)?)?;
            } else {
                outln!("memory        {}", s.dir.display())?;
                outln!("text encoder  {}", s.text_encoder)?;
                outln!("image encoder {}", s.image_encoder)?;
                outln!(
                    "semantic      {} rules ({} seeded, {} learned)",
                    s.semantic,
                    s.semantic_seeded,
                    s.semantic_learned
                )?;
                outln!(
                    "experiential  {} experiences ({} successes, {} failures)",
                    s.experiential,
                    s.successes,
                    s.failures
                )?;
                if s.discarded_on_open > 0 {
                    outln!(
                        "repaired      {} torn record(s) discarded on open",
                        s.discarded_on_open
                    )?;
                }
            }
            Ok(())
        }
        MemoryCommand::Export {
            dir,
            text_encoder,
            tier,
            out,
        } => {
            anyhow::ensure!(
                matches!(tier.as_str(), "all" | "semantic" | "experiential"),
                "--tier must be all, semantic or experiential, got {tier:?}"
            );
            let bank = open(&dir, text_encoder.as_deref())?;
            let rows = export_rows(&bank, &tier)?;
            let mut sink: Box<dyn Write> = match &out {
                Some(p) => Box::new(
                    std::fs::File::create(p)
                        .with_context(|| format!("creating {}", p.display()))?,
                ),
                None => Box::new(std::io::stdout().lock()),
            };
            let n = store::export_jsonl(&mut sink, rows.into_iter())?;
            if out.is_some() {
                eprintln!("exported {n} entries");
            }
            Ok(())
        }
        MemoryCommand::Import {
            dir,
            file,
            text_encoder,
        } => {
            let mut bank = if sega_actors::memory::bank::is_memory_dir(&dir) {
                open(&dir, text_encoder.as_deref())?
            } else {
                let cfg = MemoryConfig {
                    dir: dir.clone(),
                    ..MemoryConfig::default()
                };
                MemoryBank::open(
                    cfg,
                    self::text_encoder(text_encoder.as_deref())?,
                    image_encoder(),
                )?
            };
            let (rules, experiences) = read_import(&file, &bank)?;
            let (nr, ne) = (rules.len(), experiences.len());
            let added_rules = bank.learn(rules)?.len();
            let fresh: Vec<ExperienceDraft> = experiences
                .into_iter()
                .filter(|d| !bank.experiential().holds_episode(&d.episode_id))
                .collect();
            let added_exp = bank.remember(fresh)?.len();
            outln!(
                "imported {added_rules} of {nr} rules and {added_exp} of {ne} experiences (the rest were already held)"
            )?;
            Ok(())
        }
        MemoryCommand::Rebuild { dir, text_encoder } => rebuild(&dir, text_encoder.as_deref()),
    }
}

fn export_rows(bank: &MemoryBank, tier: &str) -> anyhow::Result<Vec<Row>> {
    let dir = &bank.config().dir;
    let mut rows = Vec::new();
    if tier != "experiential" {
        let o = TierLog::<SemanticEntry>::open(dir, "semantic", bank.text_encoder().dim())?;
        let dim = bank.text_encoder().dim();
        for (e, v) in o.entries.into_iter().zip(o.vectors.chunks_exact(dim)) {
            rows.push(Row::Semantic {
                text: e.text,
                when: e.when,
                source: Some(e.source),
                key: Some(v.to_vec()),
            });
        }
    }
    if tier != "semantic" {
        let layout = bank.experiential().layout();
        let o = TierLog::<ExperienceEntry>::open(dir, "experiential", layout.dim())?;
        for (e, v) in o
            .entries
            .into_iter()
            .zip(o.vectors.chunks_exact(layout.dim()))
        {
            rows.push(Row::Experiential {
                entry: e,
                task_key: v[layout.text_dim..].to_vec(),
            });
        }
    }
    Ok(rows)
}

/// Parses the whole import file before anything is written: a bad line aborts the import.
fn read_import(
    file: &Path,
    bank: &MemoryBank,
) -> anyhow::Result<(Vec<RuleDraft>, Vec<ExperienceDraft>)> {
    let origin = file.display().to_string();
    if file.extension().is_some_and(|e| e == "toml") {
        let text = std::fs::read_to_string(file).with_context(|| format!("reading {origin}"))?;
        return Ok((parse_rules(&origin, &text)?, Vec::new()));
    }
    let f = std::fs::File::open(file).with_context(|| format!("reading {origin}"))?;
    let image_dim = bank.experiential().layout().image_dim;
    let (mut rules, mut exps) = (Vec::new(), Vec::new());
    for (i, line) in std::io::BufReader::new(f).lines().enumerate() {
        let line = line.with_context(|| format!("reading {origin}"))?;
        if line.trim().is_empty() {
            continue;
        }
        let row: Row = serde_json::from_str(&line)
            .with_context(|| format!("{origin}:{}: not a memory entry", i + 1))?;
        match row {
            Row::Semantic {
                text, when, source, ..
            } => {
                anyhow::ensure!(
                    !text.trim().is_empty(),
                    "{origin}:{}: a rule with an empty text",
                    i + 1
                );
                // Keys are always re-embedded: the importing memory's φ may differ.
                rules.push(RuleDraft {
                    text,
                    when,
                    source: source.unwrap_or(RuleSource::Imported),
                });
            }
            Row::Experiential { entry, task_key } => {
                anyhow::ensure!(
                    task_key.len() == image_dim,
                    "{origin}:{}: task_key has {} values, this memory's image encoder gives {image_dim}",
                    i + 1,
                    task_key.len()
                );
                exps.push(ExperienceDraft {
                    episode_id: entry.episode_id,
                    template: entry.template,
                    instruction: entry.instruction,
                    success: entry.success,
                    score: entry.score,
                    summary: entry.summary,
                    trajectory: entry.trajectory,
                    policy: entry.policy,
                    task_key,
                    written_by: entry.written_by,
                });
            }
        }
    }
    Ok((rules, exps))
}

/// Re-embeds every text key with `text_dir`'s encoder into `DIR.rebuild`, then swaps it in.
fn rebuild(dir: &Path, text_dir: Option<&Path>) -> anyhow::Result<()> {
    let old = read_manifest(dir)
        .with_context(|| format!("{} is not a memory directory", dir.display()))?;
    let image = image_encoder();
    anyhow::ensure!(
        old.image_encoder == image.name() && old.image_dim == image.dim(),
        "{} was built with image encoder {}; rebuild re-embeds text keys only and this segactl's image encoder is {}",
        dir.display(),
        old.image_encoder,
        image.name()
    );
    let text = text_encoder(text_dir)?;
    // Hold the old directory's lock while reading it.
    let cfg = MemoryConfig {
        dir: dir.to_path_buf(),
        ..MemoryConfig::default()
    };
    let old_text: Arc<dyn TextEncoder> = match old.text_encoder.as_str() {
        n if n == text.name() => text.clone(),
        _ => Arc::new(DimOnly {
            name: old.text_encoder.clone(),
            dim: old.text_dim,
        }),
    };
    let bank = MemoryBank::open(cfg, old_text, image.clone())?;
    let sem = TierLog::<SemanticEntry>::open(dir, "semantic", old.text_dim)?;
    let exp = TierLog::<ExperienceEntry>::open(dir, "experiential", old.text_dim + old.image_dim)?;

    let fresh = dir.with_extension("rebuild");
    if fresh.exists() {
        std::fs::remove_dir_all(&fresh).with_context(|| format!("clearing {}", fresh.display()))?;
    }
    let keys: Vec<&str> = sem.entries.iter().map(SemanticEntry::key_text).collect();
    let mut sem_vecs = Vec::new();
    for chunk in keys.chunks(256) {
        for v in text.encode_batch(chunk)? {
            sem_vecs.extend(v);
        }
    }
    store::write_all(&fresh, "semantic", text.dim(), &sem.entries, &sem_vecs)?;
    let instructions: Vec<&str> = exp.entries.iter().map(|e| e.instruction.as_str()).collect();
    let mut exp_vecs = Vec::new();
    let width = old.text_dim + old.image_dim;
    let mut intents = Vec::new();
    for chunk in instructions.chunks(256) {
        intents.extend(text.encode_batch(chunk)?);
    }
    for (intent, raw) in intents.into_iter().zip(exp.vectors.chunks_exact(width)) {
        exp_vecs.extend(intent);
        exp_vecs.extend_from_slice(&raw[old.text_dim..]);
    }
    store::write_all(
        &fresh,
        "experiential",
        text.dim() + old.image_dim,
        &exp.entries,
        &exp_vecs,
    )?;
    drop((sem, exp));
    // Writes the new manifest (and proves the new directory opens).
    let check = MemoryBank::open(
        MemoryConfig {
            dir: fresh.clone(),
            lambda: old.layout_lambda,
            ..MemoryConfig::default()
        },
        text.clone(),
        image,
    )?;
    let s = check.stats();
    drop(check);
    drop(bank);
    let kept = dir.with_extension("before-rebuild");
    if kept.exists() {
        std::fs::remove_dir_all(&kept).with_context(|| format!("clearing {}", kept.display()))?;
    }
    std::fs::rename(dir, &kept).with_context(|| format!("moving {} aside", dir.display()))?;
    std::fs::rename(&fresh, dir).with_context(|| format!("moving {} in", fresh.display()))?;
    outln!(
        "rebuilt {}: {} rules and {} experiences re-embedded with {} (the previous directory is {})",
        dir.display(),
        s.semantic,
        s.experiential,
        text.name(),
        kept.display()
    )?;
    Ok(())
}

/// Stands in for an encoder that is not loaded, so a directory it wrote can be opened to be
/// read (never asked to embed: rebuild only reads stored vectors through it).
struct DimOnly {
    name: String,
    dim: usize,
}

impl TextEncoder for DimOnly {
    fn dim(&self) -> usize {
        self.dim
    }
    fn encode_batch(
        &self,
        _texts: &[&str],
    ) -> Result<Vec<Vec<f32>>, sega_actors::memory::encoders::MemoryError> {
        Err(sega_actors::memory::encoders::MemoryError::Invalid(
            format!("text encoder {} is not loaded", self.name),
        ))
    }
    fn name(&self) -> &str {
        &self.name
    }
}
