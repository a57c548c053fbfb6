//! The training forward and LoRA: gradients reach every weight and agree with finite
//! differences, both kernel paths score alike, and adapters behave (zero B is a no-op, a step
//! moves only the adapter, PEFT files round-trip, merging keeps the output).

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use sega_actors::inference::model::config::Config;
use sega_actors::inference::model::generate::generate;
use sega_actors::inference::model::lora::{LoraConfig, PEFT_PREFIX};
use sega_actors::inference::model::sampling::SamplingParams;
use sega_actors::inference::model::train::{completion_logprobs, Scored};
use sega_actors::inference::model::weights::trainable;
use sega_actors::inference::model::Kernels;

use super::{fixture_dir, fixture_prompt, load_tiny, max_abs_diff, request};

fn batch(ck: &sega_actors::inference::model::weights::Checkpoint) -> Vec<Scored> {
    vec![
        Scored {
            prompt: fixture_prompt(ck, "image"),
            completion: vec![208, 207, 28, 11, 363],
        },
        Scored {
            prompt: fixture_prompt(ck, "text"),
            completion: vec![148, 26, 363],
        },
    ]
}

fn total(logprobs: &[Tensor]) -> Tensor {
    let sums: Vec<Tensor> = logprobs.iter().map(|t| t.sum_all().unwrap()).collect();
    Tensor::stack(&sums, 0).unwrap().sum_all().unwrap()
}

fn scalar(t: &Tensor) -> f64 {
    t.to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap()
}

#[test]
fn scoring_a_generated_completion_reproduces_its_logprobs() {
    let ck = load_tiny();
    let prompt = fixture_prompt(&ck, "image");
    let sampling = SamplingParams {
        temperature: 1.0,
        top_p: 1.0,
        top_k: 0,
        seed: 11,
    };
    let g = generate(&ck.model, None, vec![request(prompt.clone(), sampling, 7)])
        .unwrap()
        .remove(0);
    let scored = vec![Scored {
        prompt,
        completion: g.tokens.clone(),
    }];
    for kernels in [Kernels::Fused, Kernels::Differentiable] {
        let lp = completion_logprobs(&ck.model, &scored, kernels).unwrap()[0]
            .to_vec1::<f32>()
            .unwrap();
        for (a, b) in lp.iter().zip(&g.logprobs) {
            assert!(
                (a - b).abs() < 1e-4,
                "{kernels:?}: scored {a} vs generated {b}"
            );
        }
    }
}

#[test]
fn every_weight_gets_a_gradient_that_agrees_with_finite_differences() {
    let ck = load_tiny();
    let dir = fixture_dir().join("model");
    let cfg = Config::from_file(&dir.join("config.json")).unwrap();
    let (model, varmap) = trainable(&dir, &cfg, DType::F64, &Device::Cpu).unwrap();
    let batch = batch(&ck);
    let vars: Vec<(String, Var)> = {
        let data = varmap.data().lock().unwrap();
        let mut v: Vec<_> = data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    };
    assert!(vars.len() > 40, "{} vars", vars.len());

    // The fused kernels (f32 only) cut the graph: norms (at least) get no gradient.
    let (fused_model, fused_vars) = trainable(&dir, &cfg, DType::F32, &Device::Cpu).unwrap();
    let loss = total(&completion_logprobs(&fused_model, &batch, Kernels::Fused).unwrap());
    let grads = loss.backward().unwrap();
    let cut: Vec<String> = {
        let data = fused_vars.data().lock().unwrap();
        data.iter()
            .filter(|(_, v)| grads.get(v.as_tensor()).is_none())
            .map(|(k, _)| k.clone())
            .collect()
    };
    assert!(
        cut.iter().any(|k| k.contains("norm")),
        "fused path cut nothing: {cut:?}"
    );

    let loss = total(&completion_logprobs(&model, &batch, Kernels::Differentiable).unwrap());
    let grads = loss.backward().unwrap();
    for (name, var) in &vars {
        let g = grads
            .get(var.as_tensor())
            .unwrap_or_else(|| panic!("{name} gets no gradient"));
        let norm = scalar(&g.sqr().unwrap().sum_all().unwrap());
        assert!(
            norm > 0.0 && norm.is_finite(),
            "{name}: gradient norm {norm}"
        );
    }

    // Central differences on one entry of tensors from every kind of layer.
    let eps = 1e-5;
    for name in [
        "visual.patch_embed.proj.weight",
        "visual.blocks.0.norm1.weight",
        "visual.blocks.0.attn.qkv.weight",
        "visual.blocks.1.mlp.up_proj.bias",
        "visual.merger.ln_q.weight",
        "visual.merger.mlp.0.weight",
        "model.embed_tokens.weight",
        "model.layers.0.input_layernorm.weight",
        "model.layers.0.self_attn.q_proj.bias",
        "model.layers.1.self_attn.k_proj.weight",
        "model.layers.1.mlp.down_proj.weight",
        "model.norm.weight",
        "lm_head.weight",
    ] {
        let var = &vars.iter().find(|(k, _)| k == name).unwrap().1;
        let shape = var.as_tensor().shape().clone();
        let orig = var
            .as_tensor()
            .flatten_all()
            .unwrap()
            .to_vec1::<f64>()
            .unwrap();
        let grad = grads
            .get(var.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f64>()
            .unwrap();
        // The entry with the largest gradient: a well-conditioned check.
        let i = (0..grad.len())
            .max_by(|&a, &b| grad[a].abs().total_cmp(&grad[b].abs()))
            .unwrap();
        let at = |delta: f64| {
            let mut w = orig.clone();
            w[i] += delta;
            var.set(&Tensor::from_vec(w, shape.clone(), &Device::Cpu).unwrap())
                .unwrap();
            scalar(&total(
                &completion_logprobs(&model, &batch, Kernels::Differentiable).unwrap(),
            ))
        };
        let fd = (at(eps) - at(-eps)) / (2.0 * eps);
        var.set(&Tensor::from_vec(orig, shape.clone(), &Device::Cpu).unwrap())
            .unwrap();
        let rel = (fd - grad[i]).abs() / grad[i].abs().max(1e-8);
        assert!(
            rel < 1e-5,
            "{name}[{i}]: backward {} vs finite difference {fd} (rel {rel:e})",
            grad[i]
        );
    }
}

fn prompt_logits(
    model: &sega_actors::inference::model::vlm::Qwen25Vl,
    ck: &sega_actors::inference::model::weights::Checkpoint,
) -> Tensor {
    model
        .forward_logits(&fixture_prompt(ck, "image"), Kernels::Fused)
        .unwrap()
}

#[test]
fn lora_zero_b_is_a_no_op_a_step_moves_only_the_adapter_and_files_round_trip() {
    let ck = load_tiny();
    let dir = fixture_dir().join("model");
    let cfg = Config::from_file(&dir.join("config.json")).unwrap();
    let (mut model, base_vars) = trainable(&dir, &cfg, DType::F32, &Device::Cpu).unwrap();
    let before = prompt_logits(&model, &ck);
    let base_before: Vec<(String, Vec<f32>)> = {
        let data = base_vars.data().lock().unwrap();
        data.iter()
            .map(|(k, v)| {
                (
                    k.clone(),
                    v.as_tensor()
                        .flatten_all()
                        .unwrap()
                        .to_vec1::<f32>()
                        .unwrap(),
                )
            })
            .collect()
    };

    let mut lcfg = LoraConfig::paper();
    lcfg.r = 4;
    let adapters = model.init_lora(lcfg, 5).unwrap();
    // 2 vision blocks x 5 + 2 decoder layers x 7 modules.
    assert_eq!(adapters.modules.len(), 24);
    model.attach_lora(&adapters).unwrap();
    assert_eq!(
        max_abs_diff(&prompt_logits(&model, &ck), &before),
        0.0,
        "zero-initialised B changes logits"
    );

    // Dropout applies only while training.
    adapters.rng.set(Some(1));
    let batch = batch(&ck);
    let lora_vars: Vec<Var> = adapters.vars().into_iter().map(|(_, v)| v).collect();
    let mut opt = AdamW::new(
        lora_vars.clone(),
        ParamsAdamW {
            lr: 1e-2,
            ..Default::default()
        },
    )
    .unwrap();
    let loss = total(&completion_logprobs(&model, &batch, Kernels::Differentiable).unwrap())
        .neg()
        .unwrap();
    opt.backward_step(&loss).unwrap();
    adapters.rng.set(None);

    {
        let data = base_vars.data().lock().unwrap();
        for (k, v) in &base_before {
            let now = data[k]
                .as_tensor()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            assert_eq!(&now, v, "base weight {k} moved");
        }
    }
    for (name, var) in adapters.vars() {
        if name.ends_with("lora_B.weight") {
            let n = var
                .as_tensor()
                .abs()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(n > 0.0, "{name} did not move");
        }
    }
    let trained = prompt_logits(&model, &ck);
    assert!(
        max_abs_diff(&trained, &before) > 1e-4,
        "the step changed nothing"
    );

    // PEFT files round-trip into a fresh model.
    let out = std::env::temp_dir().join(format!("sega-lora-{}", std::process::id()));
    adapters.save(&out, "qwen25vl-tiny").unwrap();
    let st = candle_core::safetensors::load(out.join("adapter_model.safetensors"), &Device::Cpu)
        .unwrap();
    assert_eq!(st.len(), 48);
    assert!(st.contains_key(&format!(
        "{PEFT_PREFIX}model.layers.0.self_attn.q_proj.lora_A.weight"
    )));
    assert!(st.contains_key(&format!(
        "{PEFT_PREFIX}visual.blocks.1.attn.qkv.lora_B.weight"
    )));
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("adapter_config.json")).unwrap())
            .unwrap();
    assert_eq!(
        (json["peft_type"].as_str(), json["r"].as_u64()),
        (Some("LORA"), Some(4))
    );

    let mut fresh = load_tiny();
    let loaded = fresh.model.load_lora(&out).unwrap();
    assert_eq!(loaded.config, adapters.config);
    fresh.model.attach_lora(&loaded).unwrap();
    let reloaded = prompt_logits(&fresh.model, &ck);
    // The loaded model serves its LM head with the few-rows kernel, the trainable one with
    // candle's matmul: the same sums in another order.
    assert!(
        max_abs_diff(&reloaded, &trained) < 1e-5,
        "reloaded adapter differs by {}",
        max_abs_diff(&reloaded, &trained)
    );

    // Merged for inference: same output without the adapter path.
    fresh.model.merge_lora().unwrap();
    let merged = prompt_logits(&fresh.model, &ck);
    assert!(
        max_abs_diff(&merged, &trained) < 1e-4,
        "merged differs by {}",
        max_abs_diff(&merged, &trained)
    );

    // Merged on disk (`segactl model merge`): the sharded fixture plus the adapter as one
    // checkpoint, which loads and answers as the adapted model does.
    let merged_dir = out.with_extension("merged");
    let _ = std::fs::remove_dir_all(&merged_dir);
    let n = sega_actors::inference::model::lora::merge_checkpoint(&dir, &out, &merged_dir).unwrap();
    assert_eq!(n, 24, "every adapted module is merged");
    let on_disk = sega_actors::inference::model::weights::Checkpoint::load(
        &merged_dir,
        &Device::Cpu,
        DType::F32,
    )
    .unwrap();
    let merged_logits = prompt_logits(&on_disk.model, &on_disk);
    assert!(
        max_abs_diff(&merged_logits, &trained) < 1e-4,
        "merged on disk differs by {}",
        max_abs_diff(&merged_logits, &trained)
    );
    std::fs::remove_dir_all(&merged_dir).unwrap();

    // A damaged adapter is refused with the tensor named.
    let mut bad = st.clone();
    let key = format!("{PEFT_PREFIX}model.layers.0.self_attn.q_proj.lora_A.weight");
    bad.insert(
        key.clone(),
        Tensor::zeros((3, 64), DType::F32, &Device::Cpu).unwrap(),
    );
    candle_core::safetensors::save(&bad, out.join("adapter_model.safetensors")).unwrap();
    let e = load_tiny()
        .model
        .load_lora(&out)
        .err()
        .expect("a wrong shape is refused")
        .to_string();
    assert!(e.contains(&key) && e.contains("shape"), "{e}");
    let mut bad = st;
    bad.insert(
        format!("{PEFT_PREFIX}model.layers.9.mlp.up_proj.lora_A.weight"),
        Tensor::zeros((4, 64), DType::F32, &Device::Cpu).unwrap(),
    );
    candle_core::safetensors::save(&bad, out.join("adapter_model.safetensors")).unwrap();
    let e = load_tiny()
        .model
        .load_lora(&out)
        .err()
        .expect("an unknown module is refused")
        .to_string();
    assert!(e.contains("layers.9"), "{e}");
    std::fs::remove_dir_all(&out).unwrap();
}

/// G completions of one prompt share its forward (the prompt runs once, its cache is cloned
/// for each completion): their log-probs and the gradient of their sum equal those of scoring
/// each completion alone, a one-token completion included.
#[test]
fn completions_sharing_a_prompt_score_and_differentiate_as_if_alone() {
    let ck = load_tiny();
    let dir = fixture_dir().join("model");
    let cfg = Config::from_file(&dir.join("config.json")).unwrap();
    let (model, varmap) = trainable(&dir, &cfg, DType::F64, &Device::Cpu).unwrap();
    let prompt = fixture_prompt(&ck, "image");
    let prompt = sega_actors::inference::model::vlm::Prompt {
        ids: prompt.ids,
        images: prompt
            .images
            .into_iter()
            .map(|mut i| {
                i.pixels = i.pixels.to_dtype(DType::F64).unwrap();
                i
            })
            .collect(),
    };
    let completions = [vec![208, 207, 28], vec![11], vec![148, 26, 363, 5]];
    let group: Vec<Scored> = completions
        .iter()
        .map(|c| Scored {
            prompt: prompt.clone(),
            completion: c.clone(),
        })
        .collect();
    let shared = completion_logprobs(&model, &group, Kernels::Differentiable).unwrap();
    let alone: Vec<Tensor> = group
        .iter()
        .map(|s| {
            completion_logprobs(&model, std::slice::from_ref(s), Kernels::Differentiable)
                .unwrap()
                .remove(0)
        })
        .collect();
    for (a, b) in shared.iter().zip(&alone) {
        let (a, b) = (a.to_vec1::<f64>().unwrap(), b.to_vec1::<f64>().unwrap());
        assert_eq!(a.len(), b.len());
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() < 1e-9, "shared {x} vs alone {y}");
        }
    }
    let g_shared = total(&shared).backward().unwrap();
    let g_alone = total(&alone).backward().unwrap();
    let data = varmap.data().lock().unwrap();
    for (name, var) in data.iter() {
        let (Some(a), Some(b)) = (g_shared.get(var.as_tensor()), g_alone.get(var.as_tensor()))
        else {
            panic!("{name}: a gradient is missing");
        };
        let diff = scalar(&(a - b).unwrap().abs().unwrap().max_all().unwrap());
        let scale = scalar(&b.abs().unwrap().max_all().unwrap()).max(1e-12);
        assert!(
            diff <= 1e-8 * scale.max(1.0),
            "{name}: gradients differ by {diff}"
        );
    }
}
