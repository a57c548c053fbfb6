//! LoRA adapters in the PEFT layout, so Python tools load what the learner saves:
//! `adapter_config.json` (rank, alpha, dropout, target modules) and `adapter_model.safetensors`
//! with `base_model.model.<module>.lora_A.weight` (rank, in) and `lora_B.weight` (out, rank).
//!
//! Every linear layer of the model is a [`Proj`]: the frozen base weight, and optionally an
//! adapter adding `(alpha / r) * B A x`, with dropout on the adapter's input while training.
//! B starts at zero, so a fresh adapter leaves the model's output unchanged.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use std::sync::{Arc, Mutex};

use candle_core::{DType, Device, Module, Tensor, Var};
use candle_nn::{Init, Linear, VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::{rows, ModelError};

const SAVE: &str = "save LoRA adapter";
const LOAD: &str = "load LoRA adapter";
/// PEFT's key prefix for a model wrapped in `PeftModel`.
pub const PEFT_PREFIX: &str = "base_model.model.";

/// The parts of `adapter_config.json` that shape the adapter (PEFT writes more; unknown fields
/// are kept out of the way, not rejected, since every PEFT release adds some).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LoraConfig {
    pub r: usize,
    pub lora_alpha: f64,
    pub lora_dropout: f64,
    /// Module names (the last path component, e.g. `q_proj`) that get adapters.
    pub target_modules: Vec<String>,
}

impl LoraConfig {
    /// The paper's setting: rank 32, alpha 64, dropout 0.05, on the decoder's seven
    /// projections and the vision blocks' linear layers (`qkv`, `proj` and their MLPs).
    pub fn paper() -> LoraConfig {
        LoraConfig {
            r: 32,
            lora_alpha: 64.0,
            lora_dropout: 0.05,
            target_modules: [
                "q_proj",
                "k_proj",
                "v_proj",
                "o_proj",
                "gate_proj",
                "up_proj",
                "down_proj",
                "qkv",
                "proj",
            ]
            .iter()
            .map(|s| s.to_string())
            .collect(),
        }
    }

    pub fn scale(&self) -> f64 {
        self.lora_alpha / self.r as f64
    }

    fn targets(&self, path: &str) -> bool {
        let name = path.rsplit('.').next().unwrap_or(path);
        self.target_modules.iter().any(|t| t == name)
    }

    fn validate(&self) -> Result<(), String> {
        if self.r == 0 {
            return Err("`r` must be positive".into());
        }
        if !(0.0..1.0).contains(&self.lora_dropout) {
            return Err(format!(
                "`lora_dropout` {} is not in [0, 1)",
                self.lora_dropout
            ));
        }
        if self.target_modules.is_empty() {
            return Err("`target_modules` is empty".into());
        }
        Ok(())
    }
}

/// The adapter file as PEFT writes it; fields we do not model pass through untouched.
#[derive(Serialize, Deserialize)]
struct AdapterConfigFile {
    peft_type: String,
    r: usize,
    lora_alpha: f64,
    lora_dropout: f64,
    target_modules: Vec<String>,
    #[serde(flatten)]
    rest: BTreeMap<String, serde_json::Value>,
}

/// Dropout randomness shared by all adapters of a model: `Some` while training.
#[derive(Clone, Default)]
pub struct DropoutRng(Arc<Mutex<Option<ChaCha8Rng>>>);

impl DropoutRng {
    /// Turns dropout on (seeded) or off (`None`: inference, gradient checks).
    pub fn set(&self, seed: Option<u64>) {
        *self
            .0
            .lock()
            .expect("dropout rng lock is never poisoned: no panics while held") =
            seed.map(ChaCha8Rng::seed_from_u64);
    }

    fn mask(
        &self,
        shape: &[usize],
        p: f64,
        device: &Device,
        dtype: DType,
    ) -> candle_core::Result<Option<Tensor>> {
        let mut guard = self
            .0
            .lock()
            .expect("dropout rng lock is never poisoned: no panics while held");
        let Some(rng) = guard.as_mut() else {
            return Ok(None);
        };
        let n: usize = shape.iter().product();
        let keep = (1.0 / (1.0 - p)) as f32;
        let m: Vec<f32> = (0..n)
            .map(|_| if rng.random::<f64>() < p { 0.0 } else { keep })
            .collect();
        Ok(Some(Tensor::from_vec(m, shape, device)?.to_dtype(dtype)?))
    }
}

#[derive(Clone)]
struct Adapter {
    a: Tensor,
    b: Tensor,
    scale: f64,
    dropout: f64,
    rng: DropoutRng,
}

/// A linear layer with an optional LoRA adapter.
#[derive(Clone)]
pub struct Proj {
    base: Linear,
    /// Checkpoint path of the module (`model.layers.0.self_attn.q_proj`).
    path: String,
    adapter: Option<Adapter>,
    /// The base weight transposed, contiguous and detached, for inference: candle's CPU matmul
    /// against a transposed view is much slower for batches of rows (DEPENDENCIES.md).
    inference_wt: Option<Tensor>,
    /// Whether serving takes the few-rows kernel ([`rows`]) rather than candle's matmul, at any
    /// row count (see [`Proj::serve_with_kernel`]).
    kernel: bool,
}

impl Proj {
    pub fn new(
        in_dim: usize,
        out_dim: usize,
        bias: bool,
        vb: VarBuilder,
    ) -> candle_core::Result<Proj> {
        let path = vb.prefix();
        let base = candle_nn::linear_b(in_dim, out_dim, bias, vb)?;
        Ok(Proj {
            base,
            path,
            adapter: None,
            inference_wt: None,
            kernel: false,
        })
    }

    pub fn from_linear(base: Linear, path: String) -> Proj {
        Proj {
            base,
            path,
            adapter: None,
            inference_wt: None,
            kernel: false,
        }
    }

    /// Serves this projection with the few-rows kernel whatever the number of rows: the LM
    /// head, whose rows are the ones sampled from, one a sequence. Each projection takes one
    /// matmul for every row it is given because the kernel and candle's matmul sum in different
    /// orders, while each alone gives a row the same result whatever other rows are in the
    /// call: choosing by the call's row count made a decode row's logits depend on whether a
    /// prompt joined the batch at that step.
    pub fn serve_with_kernel(mut self) -> Proj {
        self.kernel = true;
        self
    }

    pub fn path(&self) -> &str {
        &self.path
    }

    fn dims(&self) -> (usize, usize) {
        let (out, inp) = self.base.weight().dims2().expect("linear weights are 2D");
        (inp, out)
    }

    /// Keeps a transposed copy of the base weight for fast batched inference. The copy does
    /// not follow later changes to a trainable base weight: only for serving.
    pub fn prepare_inference(&mut self) -> candle_core::Result<()> {
        self.inference_wt = Some(self.base.weight().detach().t()?.contiguous()?);
        Ok(())
    }

    /// Drops the adapter.
    pub fn detach(&mut self) {
        self.adapter = None;
    }

    /// Folds the adapter into the base weight: W + scale * B A.
    fn merge(&mut self) -> candle_core::Result<()> {
        if let Some(ad) = self.adapter.take() {
            let delta = (ad.b.matmul(&ad.a)? * ad.scale)?;
            let w = (self.base.weight() + delta.to_dtype(self.base.weight().dtype())?)?;
            self.base = Linear::new(w, self.base.bias().cloned());
            if self.inference_wt.is_some() {
                self.prepare_inference()?;
            }
        }
        Ok(())
    }
}

impl Module for Proj {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        // A lone row takes another path through gemm (a matrix-vector product) whose sums can
        // differ in the last bit from the same row's among several (seen on AVX2 for k = 768,
        // not on AVX-512), which would make a sequence's tokens depend on whether it decoded
        // alone. Serving pads it to two rows, the path every batch takes.
        if self.inference_wt.is_some() && !self.kernel && x.rank() == 2 && x.dim(0)? == 1 {
            return self.project(&Tensor::cat(&[x, x], 0)?)?.narrow(0, 0, 1);
        }
        self.project(x)
    }
}

impl Proj {
    fn project(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let y = match (&self.inference_wt, x.rank()) {
            (Some(wt), 2) => {
                let y = if self.kernel && rows::suits(x, wt) {
                    rows::linear(x, self.base.weight())?
                } else {
                    x.matmul(wt)?
                };
                match self.base.bias() {
                    Some(b) => y.broadcast_add(b)?,
                    None => y,
                }
            }
            _ => self.base.forward(x)?,
        };
        let Some(ad) = &self.adapter else {
            return Ok(y);
        };
        let x = match ad.rng.mask(x.dims(), ad.dropout, x.device(), x.dtype())? {
            Some(mask) => (x * mask)?,
            None => x.clone(),
        };
        let low = x.broadcast_matmul(&ad.a.t()?.contiguous()?)?;
        y + (low.broadcast_matmul(&ad.b.t()?.contiguous()?)? * ad.scale)?
    }
}

/// A model's adapters: their settings and trainable tensors (two per targeted module).
pub struct LoraAdapters {
    pub config: LoraConfig,
    pub varmap: VarMap,
    /// Module paths with adapters, in a stable order.
    pub modules: Vec<String>,
    pub rng: DropoutRng,
}

impl LoraAdapters {
    /// Fresh adapters for the targeted modules among `projs`: A as PEFT initialises it
    /// (Kaiming-uniform), B zero.
    pub fn init(
        config: LoraConfig,
        projs: &[&Proj],
        seed: u64,
        device: &Device,
        dtype: DType,
    ) -> Result<LoraAdapters, ModelError> {
        config.validate().map_err(|detail| ModelError::Input {
            op: "create LoRA adapter",
            detail,
        })?;
        let varmap = VarMap::new();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut modules = Vec::new();
        let mut data = varmap
            .data()
            .lock()
            .expect("a fresh varmap's lock is not poisoned");
        for p in projs.iter().filter(|p| config.targets(&p.path)) {
            let (inp, out) = p.dims();
            let bound = (1.0 / inp as f64).sqrt();
            let a: Vec<f32> = (0..config.r * inp)
                .map(|_| rng.random_range(-bound..bound) as f32)
                .collect();
            let a = Tensor::from_vec(a, (config.r, inp), device)
                .and_then(|t| t.to_dtype(dtype))
                .map_err(ModelError::candle("create LoRA adapter"))?;
            let b = Init::Const(0.0)
                .var((out, config.r), dtype, device)
                .map_err(ModelError::candle("create LoRA adapter"))?;
            data.insert(
                a_key(&p.path),
                Var::from_tensor(&a).map_err(ModelError::candle("create LoRA adapter"))?,
            );
            data.insert(b_key(&p.path), b);
            modules.push(p.path.clone());
        }
        drop(data);
        if modules.is_empty() {
            return Err(ModelError::Input {
                op: "create LoRA adapter",
                detail: format!(
                    "no module matches target_modules {:?}",
                    config.target_modules
                ),
            });
        }
        Ok(LoraAdapters {
            config,
            varmap,
            modules,
            rng: DropoutRng::default(),
        })
    }

    /// The trainable tensors, A then B per module.
    pub fn vars(&self) -> Vec<(String, Var)> {
        let data = self
            .varmap
            .data()
            .lock()
            .expect("varmap lock is not poisoned");
        let mut out = Vec::new();
        for m in &self.modules {
            for k in [a_key(m), b_key(m)] {
                out.push((k.clone(), data[&k].clone()));
            }
        }
        out
    }

    /// Puts the adapters on the matching layers (replacing any there).
    pub fn attach(&self, projs: Vec<&mut Proj>) -> Result<(), ModelError> {
        let data = self
            .varmap
            .data()
            .lock()
            .expect("varmap lock is not poisoned");
        let mut attached = 0;
        for p in projs {
            let (Some(a), Some(b)) = (data.get(&a_key(&p.path)), data.get(&b_key(&p.path))) else {
                p.adapter = None;
                continue;
            };
            p.adapter = Some(Adapter {
                a: a.as_tensor().clone(),
                b: b.as_tensor().clone(),
                scale: self.config.scale(),
                dropout: self.config.lora_dropout,
                rng: self.rng.clone(),
            });
            attached += 1;
        }
        if attached != self.modules.len() {
            return Err(ModelError::Input {
                op: "attach LoRA adapter",
                detail: format!(
                    "{} adapters but {attached} matching layers in the model",
                    self.modules.len()
                ),
            });
        }
        Ok(())
    }

    /// Writes `adapter_config.json` and `adapter_model.safetensors` into `dir`.
    pub fn save(&self, dir: &Path, base_model: &str) -> Result<(), ModelError> {
        std::fs::create_dir_all(dir).map_err(|source| ModelError::Io {
            op: SAVE,
            path: dir.to_path_buf(),
            source,
        })?;
        let mut rest = BTreeMap::new();
        for (k, v) in [
            ("base_model_name_or_path", serde_json::json!(base_model)),
            ("bias", serde_json::json!("none")),
            ("fan_in_fan_out", serde_json::json!(false)),
            ("inference_mode", serde_json::json!(true)),
            ("init_lora_weights", serde_json::json!(true)),
            ("modules_to_save", serde_json::Value::Null),
            ("task_type", serde_json::json!("CAUSAL_LM")),
            ("use_rslora", serde_json::json!(false)),
            ("use_dora", serde_json::json!(false)),
        ] {
            rest.insert(k.to_string(), v);
        }
        let file = AdapterConfigFile {
            peft_type: "LORA".into(),
            r: self.config.r,
            lora_alpha: self.config.lora_alpha,
            lora_dropout: self.config.lora_dropout,
            target_modules: self.config.target_modules.clone(),
            rest,
        };
        let cfg_path = dir.join("adapter_config.json");
        let json = serde_json::to_string_pretty(&file).expect("an adapter config serialises");
        std::fs::write(&cfg_path, json + "\n").map_err(|source| ModelError::Io {
            op: SAVE,
            path: cfg_path,
            source,
        })?;
        let tensors: HashMap<String, Tensor> = self
            .vars()
            .into_iter()
            .map(|(k, v)| (format!("{PEFT_PREFIX}{k}"), v.as_tensor().clone()))
            .collect();
        super::tensors::save_safetensors(&tensors, &dir.join("adapter_model.safetensors"))
            .map_err(ModelError::candle(SAVE))
    }

    /// Reads an adapter saved by [`LoraAdapters::save`] or by PEFT; every tensor must belong to
    /// one of `projs` and fit its shape.
    pub fn load(
        dir: &Path,
        projs: &[&Proj],
        device: &Device,
        dtype: DType,
    ) -> Result<LoraAdapters, ModelError> {
        let cfg_path = dir.join("adapter_config.json");
        let text = super::read_text(LOAD, &cfg_path)?;
        let cfg_err = |detail: String| ModelError::Config {
            op: LOAD,
            path: cfg_path.clone(),
            detail,
        };
        let file: AdapterConfigFile =
            serde_json::from_str(&text).map_err(|e| cfg_err(e.to_string()))?;
        if file.peft_type != "LORA" {
            return Err(cfg_err(format!(
                "`peft_type` is {:?}, not \"LORA\"",
                file.peft_type
            )));
        }
        let config = LoraConfig {
            r: file.r,
            lora_alpha: file.lora_alpha,
            lora_dropout: file.lora_dropout,
            target_modules: file.target_modules,
        };
        config.validate().map_err(cfg_err)?;
        let st_path = dir.join("adapter_model.safetensors");
        if !st_path.is_file() {
            return Err(ModelError::MissingFile {
                op: LOAD,
                path: st_path,
            });
        }
        let tensors =
            candle_core::safetensors::load(&st_path, device).map_err(ModelError::candle(LOAD))?;
        let st_err = |detail: String| ModelError::Config {
            op: LOAD,
            path: st_path.clone(),
            detail,
        };
        let by_path: HashMap<&str, &Proj> = projs.iter().map(|p| (p.path.as_str(), *p)).collect();
        let varmap = VarMap::new();
        let mut modules = Vec::new();
        {
            let mut data = varmap
                .data()
                .lock()
                .expect("a fresh varmap's lock is not poisoned");
            let mut names: Vec<&String> = tensors.keys().collect();
            names.sort();
            for name in names {
                let key = name.strip_prefix(PEFT_PREFIX).unwrap_or(name);
                let (module, which) = key
                    .strip_suffix(".lora_A.weight")
                    .map(|m| (m, 'A'))
                    .or_else(|| key.strip_suffix(".lora_B.weight").map(|m| (m, 'B')))
                    .ok_or_else(|| {
                        st_err(format!("tensor {name} is not a lora_A/lora_B weight"))
                    })?;
                let proj = by_path.get(module).ok_or_else(|| {
                    st_err(format!("tensor {name} names no linear layer of this model"))
                })?;
                let (inp, out) = proj.dims();
                let want = if which == 'A' {
                    (config.r, inp)
                } else {
                    (out, config.r)
                };
                let t = &tensors[name];
                if t.dims() != [want.0, want.1] {
                    return Err(st_err(format!(
                        "tensor {name} has shape {:?}, expected {want:?}",
                        t.dims()
                    )));
                }
                let t = t.to_dtype(dtype).map_err(ModelError::candle(LOAD))?;
                let var = Var::from_tensor(&t).map_err(ModelError::candle(LOAD))?;
                let k = if which == 'A' {
                    a_key(module)
                } else {
                    b_key(module)
                };
                data.insert(k, var);
                if which == 'A' {
                    modules.push(module.to_string());
                }
            }
            for m in &modules {
                if !data.contains_key(&b_key(m)) {
                    return Err(st_err(format!("module {m} has lora_A but no lora_B")));
                }
            }
            if data.len() != 2 * modules.len() {
                return Err(st_err("some lora_B weights have no lora_A".into()));
            }
        }
        // Keep the model's module order.
        let order: HashMap<&str, usize> = projs
            .iter()
            .enumerate()
            .map(|(i, p)| (p.path.as_str(), i))
            .collect();
        modules.sort_by_key(|m| order[m.as_str()]);
        Ok(LoraAdapters {
            config,
            varmap,
            modules,
            rng: DropoutRng::default(),
        })
    }
}

fn a_key(module: &str) -> String {
    format!("{module}.lora_A.weight")
}

fn b_key(module: &str) -> String {
    format!("{module}.lora_B.weight")
}

/// Merges every attached adapter into its base weight.
pub fn merge_all(projs: Vec<&mut Proj>) -> Result<(), ModelError> {
    for p in projs {
        p.merge()
            .map_err(ModelError::candle("merge LoRA adapter"))?;
    }
    Ok(())
}

/// Folds a saved adapter (PEFT layout) into a checkpoint's tensors: `W += (alpha / r) B A` for
/// each module it adapts. Returns the modules merged. Every adapter tensor must name a weight
/// of `tensors` with the shape its rank implies; nothing is changed unless all do.
pub fn merge_into(
    tensors: &mut HashMap<String, Tensor>,
    adapter: &Path,
) -> Result<usize, ModelError> {
    const MERGE: &str = "merge LoRA adapter";
    let cfg_path = adapter.join("adapter_config.json");
    let text = super::read_text(MERGE, &cfg_path)?;
    let err = |path: &Path, detail: String| ModelError::Config {
        op: MERGE,
        path: path.to_path_buf(),
        detail,
    };
    let file: AdapterConfigFile =
        serde_json::from_str(&text).map_err(|e| err(&cfg_path, e.to_string()))?;
    let scale = file.lora_alpha / file.r.max(1) as f64;
    let st_path = adapter.join("adapter_model.safetensors");
    let ad = candle_core::safetensors::load(&st_path, &Device::Cpu)
        .map_err(ModelError::candle(MERGE))?;
    let mut merged = Vec::new();
    for (name, a) in &ad {
        let key = name.strip_prefix(PEFT_PREFIX).unwrap_or(name);
        let Some(module) = key.strip_suffix(".lora_A.weight") else {
            continue;
        };
        let b = ad
            .get(&format!("{PEFT_PREFIX}{}", b_key(module)))
            .or_else(|| ad.get(&b_key(module)))
            .ok_or_else(|| {
                err(
                    &st_path,
                    format!("module {module} has lora_A but no lora_B"),
                )
            })?;
        let wkey = format!("{module}.weight");
        let w = tensors.get(&wkey).ok_or_else(|| {
            err(
                &st_path,
                format!("{name} adapts {wkey}, which the checkpoint lacks"),
            )
        })?;
        let delta = (b
            .to_dtype(DType::F32)
            .and_then(|b| b.matmul(&a.to_dtype(DType::F32)?))
            .map_err(ModelError::candle(MERGE))?
            * scale)
            .map_err(ModelError::candle(MERGE))?;
        if delta.dims() != w.dims() {
            return Err(err(
                &st_path,
                format!(
                    "{name}: B A has shape {:?}, {wkey} {:?}",
                    delta.dims(),
                    w.dims()
                ),
            ));
        }
        let sum = (w.to_dtype(DType::F32).map_err(ModelError::candle(MERGE))? + delta)
            .and_then(|t| t.to_dtype(w.dtype()))
            .map_err(ModelError::candle(MERGE))?;
        merged.push((wkey, sum));
    }
    let n = merged.len();
    tensors.extend(merged);
    Ok(n)
}

/// Writes `base` with `adapter` merged into it as a checkpoint directory `out` (one
/// `model.safetensors`, the other files copied: config, tokenizer, processor), built as
/// `out.tmp` and renamed into place. Returns the modules merged.
pub fn merge_checkpoint(base: &Path, adapter: &Path, out: &Path) -> Result<usize, ModelError> {
    const MERGE: &str = "merge LoRA adapter";
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| ModelError::Io {
            op: MERGE,
            path,
            source,
        }
    };
    let mut tensors = HashMap::new();
    for f in super::tensors::weight_files(base)? {
        tensors.extend(
            candle_core::safetensors::load(&f, &Device::Cpu).map_err(ModelError::candle(MERGE))?,
        );
    }
    let n = merge_into(&mut tensors, adapter)?;
    if n == 0 {
        return Err(ModelError::Input {
            op: MERGE,
            detail: format!("{} holds no lora_A/lora_B pair", adapter.display()),
        });
    }
    let tmp = out.with_extension("tmp");
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(io(&tmp))?;
    }
    std::fs::create_dir_all(&tmp).map_err(io(&tmp))?;
    for e in std::fs::read_dir(base).map_err(io(base))? {
        let e = e.map_err(io(base))?;
        let name = e.file_name().to_string_lossy().into_owned();
        let weights = name.ends_with(".safetensors") || name == "model.safetensors.index.json";
        if !weights && e.path().is_file() {
            std::fs::copy(e.path(), tmp.join(&name)).map_err(io(&e.path()))?;
        }
    }
    super::tensors::save_safetensors(&tensors, &tmp.join("model.safetensors"))
        .map_err(ModelError::candle(MERGE))?;
    std::fs::rename(&tmp, out).map_err(io(out))?;
    Ok(n)
}

#[cfg(test)]
mod tests {
    use candle_core::{Device, Module, Tensor};
    use candle_nn::Linear;

    use super::Proj;
    use crate::inference::model::rows::tests::data;

    /// What serving relies on for the decoder's layers: a served projection gives a row the
    /// same bits whatever rows are around it, from one row to many, on this machine's kernels.
    #[test]
    fn a_served_projection_gives_a_row_the_same_bits_whatever_rows_are_around_it() {
        let d = Device::Cpu;
        for (n, k) in [(768, 256), (256, 768), (256, 256)] {
            let w = Tensor::new(data(n * k, 9), &d)
                .and_then(|w| w.reshape((n, k)))
                .unwrap();
            let mut proj = Proj::from_linear(Linear::new(w, None), "p".into());
            proj.prepare_inference().unwrap();
            let x = Tensor::new(data(80 * k, 10), &d)
                .and_then(|x| x.reshape((80, k)))
                .unwrap();
            let all: Vec<Vec<f32>> = proj.forward(&x).unwrap().to_vec2().unwrap();
            for (start, m) in [
                (0, 1),
                (79, 1),
                (3, 2),
                (5, 16),
                (17, 17),
                (0, 64),
                (40, 40),
            ] {
                let part = x.narrow(0, start, m).unwrap().contiguous().unwrap();
                let got: Vec<Vec<f32>> = proj.forward(&part).unwrap().to_vec2().unwrap();
                assert_eq!(got, all[start..start + m], "({n}, {k}): rows {start}..+{m}");
            }
        }
    }
}
