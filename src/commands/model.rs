//! `segactl model init|inspect`: create sega-tiny, and check that a checkpoint directory loads;
//! and the `--policy model` settings the rollout and eval commands share.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use candle_core::{DType, Device};
use clap::Subcommand;
use sega_actors::inference::model::config::Config;
use sega_actors::inference::model::device::DeviceSpec;
use sega_actors::inference::model::server::{Scheduling, ServeConfig};
use sega_actors::inference::model::tiny::{self, TinySpec};
use sega_actors::inference::model::weights::Checkpoint;
use sega_actors::inference::model_policy::{Decoding, ModelPolicy, ModelSpec};
use sega_actors::prompt::PromptTemplate;
use serde::{Deserialize, Serialize};

use crate::cli::ModelFlags;

/// The policy model's settings, as a rollout's manifest records them.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ModelSettings {
    pub dir: Option<PathBuf>,
    pub adapter: Option<PathBuf>,
    pub prompt_template: Option<PathBuf>,
    pub decoding: Decoding,
    /// Where the model runs (`--device`).
    pub device: DeviceSpec,
    /// The KV cache's budget in MiB (`--kv-budget-mib`; 2 GiB when unset).
    pub kv_budget_mib: Option<u64>,
    /// Prompts prefilled whole, without the prefix cache (`--no-prefix-cache`).
    pub no_prefix_cache: bool,
}

impl ModelSettings {
    /// Flags over what is already set.
    pub fn apply(&mut self, f: &ModelFlags) {
        if let Some(d) = &f.model {
            self.dir = Some(d.clone());
        }
        if let Some(a) = &f.adapter {
            self.adapter = Some(a.clone());
        }
        if let Some(t) = &f.prompt_template {
            self.prompt_template = Some(t.clone());
        }
        if let Some(d) = f.device {
            self.device = d;
        }
        if let Some(m) = f.kv_budget_mib {
            self.kv_budget_mib = Some(m);
        }
        if f.no_prefix_cache {
            self.no_prefix_cache = true;
        }
        let d = &mut self.decoding;
        if let Some(t) = f.temperature {
            d.temperature = t;
        }
        if let Some(p) = f.top_p {
            d.top_p = p;
        }
        if let Some(k) = f.top_k {
            d.top_k = k;
        }
        if let Some(n) = f.max_new_tokens {
            d.max_new_tokens = n;
        }
        if f.no_image {
            d.image = false;
        }
    }

    /// The sampling settings are in range.
    pub fn check_decoding(&self) -> anyhow::Result<()> {
        let d = &self.decoding;
        anyhow::ensure!(
            d.temperature >= 0.0 && d.temperature.is_finite(),
            "--temperature must be 0 or more"
        );
        anyhow::ensure!(d.top_p > 0.0 && d.top_p <= 1.0, "--top-p must be in (0, 1]");
        anyhow::ensure!(d.max_new_tokens >= 1, "--max-new-tokens must be at least 1");
        Ok(())
    }

    /// The prompt template: `--prompt-template`'s, else the paper's.
    pub fn template(&self) -> anyhow::Result<PromptTemplate> {
        Ok(match &self.prompt_template {
            Some(p) => PromptTemplate::load(p)
                .with_context(|| format!("--prompt-template {}", p.display()))?,
            None => PromptTemplate::default(),
        })
    }

    /// The model policy, checked before any actor starts: the directory holds a checkpoint,
    /// the adapter and template exist, the sampling settings are in range.
    pub fn policy(
        &self,
        seed: u64,
        max_batch: usize,
        max_wait: Duration,
    ) -> anyhow::Result<ModelPolicy> {
        let dir = self.dir.as_ref().context(
            "--policy model needs --model DIR (a Qwen2.5-VL checkpoint; `segactl model init` \
             creates sega-tiny)",
        )?;
        Config::from_file(&dir.join("config.json"))
            .with_context(|| format!("--model {} is not a checkpoint", dir.display()))?;
        self.device.check().context("--device")?;
        anyhow::ensure!(
            dir.join("tokenizer.json").is_file(),
            "--model {}: tokenizer.json is missing",
            dir.display()
        );
        if let Some(a) = &self.adapter {
            anyhow::ensure!(
                a.join("adapter_config.json").is_file(),
                "--adapter {}: adapter_config.json is missing (a PEFT adapter directory)",
                a.display()
            );
        }
        self.check_decoding()?;
        anyhow::ensure!(
            self.kv_budget_mib != Some(0),
            "--kv-budget-mib must be at least 1"
        );
        let template = self.template()?;
        let d = &self.decoding;
        Ok(ModelPolicy::new(ModelSpec {
            dir: dir.clone(),
            adapter: self.adapter.clone(),
            decoding: d.clone(),
            template,
            serve: ServeConfig {
                max_batch,
                max_wait,
                scheduling: Scheduling::Continuous,
                kv_budget_bytes: self
                    .kv_budget_mib
                    .map_or(ServeConfig::DEFAULT_KV_BUDGET_BYTES, |m| {
                        usize::try_from(m << 20).unwrap_or(usize::MAX)
                    }),
                prefix_cache: !self.no_prefix_cache,
            },
            seed,
            device: self.device,
        }))
    }
}

#[derive(Debug, Subcommand)]
pub enum ModelCommand {
    /// Create "sega-tiny": the Qwen2.5-VL architecture at ~4M parameters with random (seeded)
    /// weights and a BPE vocabulary trained on SimWorld text; a HF checkpoint directory.
    Init {
        /// Output directory.
        #[arg(long, default_value = "models/sega-tiny")]
        out: PathBuf,
        /// BPE vocabulary size, special tokens included.
        #[arg(long, default_value_t = 4096)]
        vocab_size: usize,
        /// Seed of the weights.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// SimWorld task instances per template that the tokenizer reads.
        #[arg(long, default_value_t = 4)]
        per_template: u32,
    },
    /// Fold a LoRA adapter (PEFT layout, e.g. a `segactl train` checkpoint) into its base
    /// checkpoint, written as a new checkpoint directory (built aside, renamed into place).
    Merge {
        /// The base checkpoint the adapter was trained on.
        #[arg(long)]
        model: PathBuf,
        /// The adapter directory (adapter_config.json, adapter_model.safetensors).
        #[arg(long)]
        adapter: PathBuf,
        /// The merged checkpoint directory to create (must not exist).
        #[arg(long)]
        out: PathBuf,
    },
    /// Load a checkpoint directory (config, weights, tokenizer, processor) and describe it.
    Inspect {
        /// The checkpoint directory.
        dir: PathBuf,
    },
}

pub fn run(cmd: ModelCommand) -> anyhow::Result<()> {
    match cmd {
        ModelCommand::Merge {
            model,
            adapter,
            out,
        } => {
            anyhow::ensure!(!out.exists(), "--out {} already exists", out.display());
            let n = sega_actors::inference::model::lora::merge_checkpoint(&model, &adapter, &out)
                .with_context(|| {
                format!("merging {} into {}", adapter.display(), model.display())
            })?;
            outln!("merged {n} modules into {}", out.display())?;
            Ok(())
        }
        ModelCommand::Init {
            out,
            vocab_size,
            seed,
            per_template,
        } => {
            anyhow::ensure!(
                (300..=65_536).contains(&vocab_size),
                "--vocab-size {vocab_size} is out of range (300-65536)"
            );
            let spec = TinySpec {
                vocab_size,
                seed,
                per_template,
                ..TinySpec::default()
            };
            let s = tiny::create(&out, &spec)
                .with_context(|| format!("creating sega-tiny in {}", out.display()))?;
            outln!(
                "sega-tiny in {}: {} parameters, vocabulary {} (BPE trained on {} lines of SimWorld text)",
                out.display(),
                s.parameters,
                s.vocab_size,
                s.corpus_lines
            )?;
            Ok(())
        }
        ModelCommand::Inspect { dir } => {
            let ck = Checkpoint::load(&dir, &Device::Cpu, DType::F32)
                .with_context(|| format!("loading {}", dir.display()))?;
            let c = &ck.model.config;
            outln!(
                "{}: decoder {} layers x {} wide ({} heads, {} kv), vocabulary {}; vision {} blocks x {} wide; {} adaptable linear layers",
                dir.display(),
                c.text.num_hidden_layers,
                c.text.hidden_size,
                c.text.num_attention_heads,
                c.text.num_key_value_heads,
                c.text.vocab_size,
                c.vision.depth,
                c.vision.hidden_size,
                ck.model.projs().len()
            )?;
            Ok(())
        }
    }
}
