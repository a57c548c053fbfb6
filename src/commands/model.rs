//! `segactl model init|inspect`: create sega-tiny, and check that a checkpoint directory loads.

use std::path::PathBuf;

use anyhow::Context;
use candle_core::{DType, Device};
use clap::Subcommand;
use sega_actors::inference::model::tiny::{self, TinySpec};
use sega_actors::inference::model::weights::Checkpoint;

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
    /// Load a checkpoint directory (config, weights, tokenizer, processor) and describe it.
    Inspect {
        /// The checkpoint directory.
        dir: PathBuf,
    },
}

pub fn run(cmd: ModelCommand) -> anyhow::Result<()> {
    match cmd {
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
            println!(
                "sega-tiny in {}: {} parameters, vocabulary {} (BPE trained on {} lines of SimWorld text)",
                out.display(),
                s.parameters,
                s.vocab_size,
                s.corpus_lines
            );
            Ok(())
        }
        ModelCommand::Inspect { dir } => {
            let ck = Checkpoint::load(&dir, &Device::Cpu, DType::F32)
                .with_context(|| format!("loading {}", dir.display()))?;
            let c = &ck.model.config;
            println!(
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
            );
            Ok(())
        }
    }
}
