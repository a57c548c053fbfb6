//! "sega-tiny": the Qwen2.5-VL architecture at a size whose rollouts and training run on two
//! CPU cores (~4M parameters), with a byte-level BPE vocabulary the tokenizers crate trains on
//! SimWorld text (task instructions, on-screen text, and the oracle's answers in the SE-GA
//! answer format). Weights are random (seeded, HF's initialisation); the learner trains them.
//! The directory is an ordinary HF checkpoint: config.json (the published flat layout),
//! model.safetensors, tokenizer.json, preprocessor_config.json, chat_template.jinja.

use std::collections::HashSet;
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::json;
use tokenizers::models::bpe::BpeTrainerBuilder;
use tokenizers::models::TrainerWrapper;
use tokenizers::pre_tokenizers::byte_level::ByteLevel;
use tokenizers::{AddedToken, Tokenizer};

use super::chat::{CHAT_TEMPLATE_JINJA, SPECIAL_TOKENS};
use super::config::Config;
use super::tiktoken::tokenizer_json;
use super::vlm::Qwen25Vl;
use super::ModelError;
use crate::emulator::env::Env;
use crate::emulator::sim::{tasks, SimConfig, SimWorld};
use crate::inference::policy::{OraclePolicy, Policy};
use crate::memory::episodic::{target_label, EpisodicWindow};
use crate::prompt::{render_output, PromptContext, PromptTemplate, Reasoning};

const CREATE: &str = "create sega-tiny";

/// The episodic window of the corpus's prompts (the worker's default H).
const CORPUS_HORIZON: usize = 10;

/// What to build.
#[derive(Clone, Debug)]
pub struct TinySpec {
    /// BPE vocabulary size, special tokens included.
    pub vocab_size: usize,
    /// Seeds the weights.
    pub seed: u64,
    /// Seeds the SimWorld suite the tokenizer learns from.
    pub suite_seed: u64,
    /// Task instances per template in that suite.
    pub per_template: u32,
    /// Oracle steps recorded per instance.
    pub steps: u32,
}

impl Default for TinySpec {
    fn default() -> Self {
        TinySpec {
            vocab_size: 4096,
            seed: 0,
            suite_seed: 7,
            per_template: 4,
            steps: 12,
        }
    }
}

/// Text a GUI agent reads and writes in SimWorld: instructions, each screen's texts and
/// labels, the oracle's answers as SE-GA answer JSON, and the prompt and tagged output of each
/// oracle step as the learner renders them (the paper's template with the episodic window and
/// history summary; the scripted reasoning sections and answer). Without the last two the BPE
/// never sees the section tags or the reasoning sentences, and a one-step output costs ~160
/// tokens instead of ~60: longer than a short generation budget, so greedy answers never reach
/// `<Answer>`.
pub fn simworld_corpus(spec: &TinySpec) -> Result<Vec<String>, ModelError> {
    let mut env = SimWorld::new(SimConfig {
        width: 360,
        height: 800,
        ..SimConfig::default()
    });
    let mut out = Vec::new();
    let sim_err = |e: crate::emulator::env::EmulatorError| ModelError::Input {
        op: CREATE,
        detail: format!("SimWorld: {e}"),
    };
    for task in tasks::suite(spec.suite_seed, spec.per_template, &[]) {
        out.push(task.instruction.clone());
        let mut oracle = OraclePolicy::new();
        oracle.begin(&task).map_err(|e| ModelError::Input {
            op: CREATE,
            detail: e.to_string(),
        })?;
        let mut obs = env.reset(&task).map_err(sim_err)?;
        let template = PromptTemplate::default();
        let mut window = EpisodicWindow::new(CORPUS_HORIZON);
        let mut summary: Option<String> = None;
        out.push(template.system().to_string());
        for _ in 0..spec.steps {
            for el in obs.ui.iter().flat_map(|ui| ui.iter()) {
                for t in [&el.text, &el.content_desc] {
                    if !t.is_empty() {
                        out.push(t.clone());
                    }
                }
            }
            let Ok(action) = oracle.act(&obs) else { break };
            out.push(serde_json::to_string(&action.to_answer(None)).expect("answers serialise"));
            let ctx = PromptContext {
                instruction: task.instruction.clone(),
                history_summary: summary.clone(),
                episodic: window.context(),
                ..PromptContext::default()
            };
            out.push(template.render(&ctx).user);
            let label = target_label(&obs, &action);
            let reasoning = Reasoning::scripted(summary.as_deref(), &action, label.as_deref());
            out.push(render_output(&reasoning, &action, label.as_deref()));
            summary = Some(reasoning.history_summary);
            let outcome = env.step(&action).map_err(sim_err)?;
            if outcome.done {
                break;
            }
            let next = env.observe().map_err(sim_err)?;
            window.push(&obs, &action, &next);
            obs = next;
        }
    }
    Ok(out)
}

/// A byte-level BPE with Qwen2's pre-tokenizer and chat special tokens, trained on `corpus`.
pub fn train_tokenizer(corpus: &[String], vocab_size: usize) -> Result<Tokenizer, ModelError> {
    let err = |detail: String| ModelError::Input { op: CREATE, detail };
    let mut tok: Tokenizer = tokenizer_json(&[], &[])
        .to_string()
        .parse()
        .map_err(|e| err(format!("empty tokenizer: {e}")))?;
    let alphabet: HashSet<char> = ByteLevel::alphabet().into_iter().collect();
    let specials = SPECIAL_TOKENS
        .iter()
        .map(|t| AddedToken::from(*t, true))
        .collect();
    let mut trainer: TrainerWrapper = BpeTrainerBuilder::new()
        .vocab_size(vocab_size)
        .min_frequency(2)
        .show_progress(false)
        .initial_alphabet(alphabet)
        .special_tokens(specials)
        .build()
        .into();
    tok.train(&mut trainer, corpus.iter())
        .map_err(|e| err(format!("training the BPE: {e}")))?;
    Ok(tok)
}

/// sega-tiny's config.json (the published flat layout) for a vocabulary.
pub fn config_json(tok: &Tokenizer) -> Result<serde_json::Value, ModelError> {
    let id = |t: &str| {
        tok.token_to_id(t).ok_or_else(|| ModelError::Input {
            op: CREATE,
            detail: format!("the tokenizer lacks {t}"),
        })
    };
    Ok(json!({
        "architectures": ["Qwen2_5_VLForConditionalGeneration"],
        "model_type": "qwen2_5_vl",
        "vocab_size": tok.get_vocab_size(true),
        "hidden_size": 256,
        "intermediate_size": 704,
        "num_hidden_layers": 4,
        "num_attention_heads": 8,
        "num_key_value_heads": 4,
        "hidden_act": "silu",
        "max_position_embeddings": 4096,
        "rms_norm_eps": 1e-6,
        "rope_theta": 10000.0,
        "rope_scaling": {"type": "mrope", "mrope_section": [4, 6, 6]},
        "tie_word_embeddings": true,
        "bos_token_id": id("<|endoftext|>")?,
        "eos_token_id": id("<|im_end|>")?,
        "pad_token_id": id("<|endoftext|>")?,
        "image_token_id": id("<|image_pad|>")?,
        "video_token_id": id("<|video_pad|>")?,
        "vision_start_token_id": id("<|vision_start|>")?,
        "vision_end_token_id": id("<|vision_end|>")?,
        "torch_dtype": "float32",
        "vision_config": {
            "depth": 2,
            "hidden_size": 64,
            "intermediate_size": 128,
            "num_heads": 2,
            "in_chans": 3,
            "patch_size": 14,
            "spatial_merge_size": 2,
            "temporal_patch_size": 2,
            "window_size": 112,
            "fullatt_block_indexes": [1],
            "out_hidden_size": 256,
            "hidden_act": "silu",
            "tokens_per_second": 2
        }
    }))
}

/// Random weights as HF initialises them: normal(0, 0.02) matrices, zero biases, unit norms.
fn init_weights(varmap: &VarMap, seed: u64) -> Result<usize, ModelError> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let data = varmap
        .data()
        .lock()
        .expect("a fresh varmap's lock is not poisoned");
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    let mut count = 0;
    for name in names {
        let var = &data[name];
        let shape = var.as_tensor().shape().clone();
        let n = shape.elem_count();
        count += n;
        let values: Vec<f32> = if name.contains("norm") || name.contains("ln_q") {
            vec![1.0; n]
        } else if name.ends_with(".bias") {
            vec![0.0; n]
        } else {
            (0..n)
                .map(|_| {
                    // Box-Muller: ChaCha keeps the weights reproducible from the seed.
                    let (u, v): (f32, f32) =
                        (rng.random::<f32>().max(f32::MIN_POSITIVE), rng.random());
                    0.02 * (-2.0 * u.ln()).sqrt() * (std::f32::consts::TAU * v).cos()
                })
                .collect()
        };
        let t =
            Tensor::from_vec(values, shape, &Device::Cpu).map_err(ModelError::candle(CREATE))?;
        var.set(&t).map_err(ModelError::candle(CREATE))?;
    }
    Ok(count)
}

/// What [`create`] made.
#[derive(Clone, Debug)]
pub struct TinySummary {
    pub parameters: usize,
    pub vocab_size: usize,
    pub corpus_lines: usize,
}

fn write(path: &Path, text: &str) -> Result<(), ModelError> {
    std::fs::write(path, text).map_err(|source| ModelError::Io {
        op: CREATE,
        path: path.to_path_buf(),
        source,
    })
}

/// Writes sega-tiny into `dir` (created; existing files are replaced).
pub fn create(dir: &Path, spec: &TinySpec) -> Result<TinySummary, ModelError> {
    std::fs::create_dir_all(dir).map_err(|source| ModelError::Io {
        op: CREATE,
        path: dir.to_path_buf(),
        source,
    })?;
    let corpus = simworld_corpus(spec)?;
    let tok = train_tokenizer(&corpus, spec.vocab_size)?;
    let tok_json = tok.to_string(false).map_err(|e| ModelError::Input {
        op: CREATE,
        detail: format!("serialising the tokenizer: {e}"),
    })?;
    let cfg_json = config_json(&tok)?;
    let cfg_text = serde_json::to_string_pretty(&cfg_json).expect("a JSON value serialises");
    let config = Config::from_json_str(&cfg_text, &dir.join("config.json"))?;
    let varmap = VarMap::new();
    Qwen25Vl::new(
        &config,
        VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu),
    )?;
    let parameters = init_weights(&varmap, spec.seed)?;
    let tensors: std::collections::HashMap<String, Tensor> = varmap
        .data()
        .lock()
        .map_err(|_| ModelError::Input {
            op: CREATE,
            detail: "the weights' lock is poisoned".into(),
        })?
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
        .collect();
    super::tensors::save_safetensors(&tensors, &dir.join("model.safetensors"))
        .map_err(ModelError::candle(CREATE))?;
    write(&dir.join("config.json"), &(cfg_text + "\n"))?;
    write(&dir.join("tokenizer.json"), &tok_json)?;
    let pre = json!({
        "image_processor_type": "Qwen2VLImageProcessor",
        "min_pixels": 56 * 56,
        "max_pixels": 28 * 28 * 64,
        "patch_size": 14,
        "merge_size": 2,
        "temporal_patch_size": 2,
        "image_mean": super::processor::CLIP_MEAN,
        "image_std": super::processor::CLIP_STD,
        "do_resize": true,
        "do_rescale": true,
        "do_normalize": true,
        "do_convert_rgb": true,
        "resample": 3,
        "rescale_factor": 1.0 / 255.0,
    });
    write(
        &dir.join("preprocessor_config.json"),
        &(serde_json::to_string_pretty(&pre).expect("a JSON value serialises") + "\n"),
    )?;
    write(&dir.join("chat_template.jinja"), CHAT_TEMPLATE_JINJA)?;
    Ok(TinySummary {
        parameters,
        vocab_size: tok.get_vocab_size(true),
        corpus_lines: corpus.len(),
    })
}
