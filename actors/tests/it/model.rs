//! The candle Qwen2.5-VL against the reference implementation: the committed fixtures
//! (`scripts/make_qwen25vl_fixture.py`, HF transformers) hold tiny random checkpoints, the
//! processor's ids and pixels, and the reference logits. `qwen25vl-tiny` is checked here;
//! `qwen25vl-tiny2` and the one-factor fixtures in [`parity`].

mod cache;
mod parity;
mod policy;
mod prefix;
mod serve;
mod tiny;
mod train;
mod vocab;

use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use sega_actors::inference::model::chat::{self, Content, Message};
use sega_actors::inference::model::generate::{generate, Batch, FinishReason, GenerationRequest};
use sega_actors::inference::model::processor::PreparedImage;
use sega_actors::inference::model::sampling::SamplingParams;
use sega_actors::inference::model::vlm::{Prompt, Qwen25Vl};
use sega_actors::inference::model::weights::Checkpoint;
use sega_actors::inference::model::Kernels;
use serde_json::Value;

/// The first fixture: equal height/width M-RoPE sections, full attention in the last block.
pub const TINY: &str = "qwen25vl-tiny";

pub fn fixture_path(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

pub fn fixture_dir() -> PathBuf {
    fixture_path(TINY)
}

/// The checkpoint of fixture `name`.
pub fn load_fixture(name: &str) -> Checkpoint {
    Checkpoint::load(&fixture_path(name).join("model"), &Device::Cpu, DType::F32)
        .expect("fixture checkpoint loads")
}

pub fn load_tiny() -> Checkpoint {
    load_fixture(TINY)
}

pub struct Reference {
    pub json: Value,
    pub tensors: std::collections::HashMap<String, Tensor>,
}

/// The reference outputs recorded in fixture `name`.
pub fn reference_of(name: &str) -> Reference {
    let dir = fixture_path(name);
    let json = serde_json::from_str(&std::fs::read_to_string(dir.join("reference.json")).unwrap())
        .unwrap();
    let tensors =
        candle_core::safetensors::load(dir.join("reference.safetensors"), &Device::Cpu).unwrap();
    Reference { json, tensors }
}

fn reference() -> Reference {
    reference_of(TINY)
}

/// The fixture's chats as our message type.
pub fn messages(json: &Value) -> Vec<Message> {
    json.as_array()
        .unwrap()
        .iter()
        .map(|m| {
            let content = match &m["content"] {
                Value::String(s) => vec![Content::Text(s.clone())],
                Value::Array(parts) => parts
                    .iter()
                    .map(|p| match p["type"].as_str().unwrap() {
                        "image" => Content::Image,
                        _ => Content::Text(p["text"].as_str().unwrap().to_string()),
                    })
                    .collect(),
                other => panic!("content {other}"),
            };
            Message {
                role: m["role"].as_str().unwrap().to_string(),
                content,
            }
        })
        .collect()
}

pub fn ids(v: &Value) -> Vec<u32> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_u64().unwrap() as u32)
        .collect()
}

pub fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims());
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

/// Image `file` of fixture `name`.
pub fn screen_of(name: &str, file: &str) -> image::RgbImage {
    image::open(fixture_path(name).join(file))
        .unwrap()
        .to_rgb8()
}

pub fn screen(file: &str) -> image::RgbImage {
    screen_of(TINY, file)
}

/// A chat with `images`, rendered and tokenized by our template, processor and tokenizer.
pub fn chat_prompt(ck: &Checkpoint, messages: &[Message], images: &[image::RgbImage]) -> Prompt {
    let text = chat::render(messages, true);
    let images: Vec<PreparedImage> = images
        .iter()
        .map(|img| ck.processor.preprocess(img, &Device::Cpu).unwrap())
        .collect();
    let merge = ck.model.config.vision.spatial_merge_size;
    let ids = chat::encode(&ck.tokenizer, &text, &images, merge).unwrap();
    Prompt { ids, images }
}

/// Fixture `name`'s prompt for `case` ("image" or "text"), built by our template and processor.
pub fn prompt_of(name: &str, ck: &Checkpoint, case: &str) -> Prompt {
    let r = reference_of(name);
    let images: Vec<_> = if case == "image" {
        vec![screen_of(name, "screen.png")]
    } else {
        vec![]
    };
    chat_prompt(ck, &messages(&r.json["chats"][case]), &images)
}

pub fn fixture_prompt(ck: &Checkpoint, case: &str) -> Prompt {
    prompt_of(TINY, ck, case)
}

/// Grid of the image recorded under `case`.
pub fn recorded_grid(r: &Reference, case: &str) -> Vec<usize> {
    ids(&r.json[case]["image_grid_thw"])
        .iter()
        .map(|&x| x as usize)
        .collect()
}

/// Our template, ids and image grid against fixture `name`'s record; the image prompt's
/// prepared image is returned for the pixel checks.
pub fn check_template_and_ids(name: &str, ck: &Checkpoint) -> PreparedImage {
    let r = reference_of(name);
    for case in ["image", "text"] {
        let rec = &r.json[case];
        let text = chat::render(&messages(&r.json["chats"][case]), true);
        assert_eq!(
            text,
            rec["text"].as_str().unwrap(),
            "{name} {case}: rendered template"
        );
        let prompt = prompt_of(name, ck, case);
        assert_eq!(
            prompt.ids,
            ids(&rec["input_ids"]),
            "{name} {case}: token ids"
        );
    }
    let img = prompt_of(name, ck, "image").images.remove(0);
    assert_eq!(
        img.grid.to_vec(),
        recorded_grid(&r, "image"),
        "{name}: grid"
    );
    img
}

#[test]
fn chat_template_and_processor_match_the_reference() {
    let ck = load_tiny();
    let img = check_template_and_ids(TINY, &ck);
    let d = max_abs_diff(&img.pixels, &reference().tensors["image.pixel_values"]);
    assert!(d < 1e-5, "pixel values differ by {d}");
}

#[test]
fn resized_pixels_stay_within_a_grey_level_of_the_reference() {
    let ck = load_tiny();
    let r = reference();
    let img = ck
        .processor
        .preprocess(&screen("screen-resized.png"), &Device::Cpu)
        .unwrap();
    assert_eq!(img.grid.to_vec(), recorded_grid(&r, "resized"));
    let want = &r.tensors["resized.pixel_values"];
    let diff = (&img.pixels - want).unwrap().abs().unwrap();
    let mean = diff.mean_all().unwrap().to_scalar::<f32>().unwrap();
    let max = diff
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    // One grey level after normalisation is 1/255/std ~ 0.015.
    assert!(mean < 0.01, "mean difference {mean}");
    assert!(max < 0.2, "max difference {max}");
}

/// The largest |logit difference| at each position, (tokens,).
pub fn per_position_diff(got: &Tensor, want: &Tensor) -> Vec<f32> {
    assert_eq!(got.dims(), want.dims());
    (got - want)
        .unwrap()
        .abs()
        .unwrap()
        .max(1)
        .unwrap()
        .to_vec1()
        .unwrap()
}

/// `prompt`'s logits with both kernel sets against `want`, within 1e-4 at every position; the
/// message names the first position that drifts (`what` names the case).
pub fn check_logits(model: &Qwen25Vl, prompt: &Prompt, want: &Tensor, what: &str) -> f32 {
    let std = want
        .flatten_all()
        .unwrap()
        .var(0)
        .unwrap()
        .sqrt()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    let mut worst = 0f32;
    for kernels in [Kernels::Fused, Kernels::Differentiable] {
        let got = model.forward_logits(prompt, kernels).unwrap();
        let d = per_position_diff(&got, want);
        let max = d.iter().copied().fold(0f32, f32::max);
        eprintln!("{what} {kernels:?}: max logit difference {max:e} (logit std {std:.3})");
        if let Some(at) = d.iter().position(|&x| x >= 1e-4) {
            let first_image = prompt
                .ids
                .iter()
                .position(|&id| id == model.config.image_token_id);
            panic!(
                "{what} {kernels:?}: logits differ by {max} (first at position {at} of {}, \
                 first image token at {first_image:?})",
                d.len()
            );
        }
        worst = worst.max(max);
    }
    worst
}

/// Both recorded chats of fixture `name` at every position.
pub fn check_fixture_logits(name: &str, ck: &Checkpoint) {
    let r = reference_of(name);
    for case in ["image", "text"] {
        let prompt = prompt_of(name, ck, case);
        let want = &r.tensors[&format!("{case}.logits")];
        check_logits(&ck.model, &prompt, want, &format!("{name} {case}"));
    }
}

#[test]
fn logits_match_the_reference_at_every_position() {
    check_fixture_logits(TINY, &load_tiny());
}

pub fn request(
    prompt: Prompt,
    sampling: SamplingParams,
    max_new_tokens: usize,
) -> GenerationRequest {
    GenerationRequest {
        prompt,
        sampling,
        max_new_tokens,
        stop_tokens: vec![],
        stop_strings: vec![],
    }
}

pub fn sampled(seed: u64) -> SamplingParams {
    SamplingParams {
        temperature: 0.9,
        top_p: 0.95,
        top_k: 50,
        seed,
    }
}

/// Greedy continuations of both recorded chats of fixture `name` against the reference's.
pub fn check_greedy(name: &str) {
    let ck = load_fixture(name);
    let r = reference_of(name);
    let n = r.json["greedy_new_tokens"].as_u64().unwrap() as usize;
    for case in ["image", "text"] {
        let out = generate(
            &ck.model,
            None,
            vec![request(
                prompt_of(name, &ck, case),
                SamplingParams::greedy(),
                n,
            )],
        )
        .unwrap();
        assert_eq!(out[0].tokens, ids(&r.json[case]["greedy"]), "{name} {case}");
        assert_eq!(out[0].finish, FinishReason::Length);
    }
}

#[test]
fn greedy_generation_matches_the_reference() {
    check_greedy(TINY);
}

/// Prompts of different lengths, with and without images, from fixture `name`.
pub fn mixed_prompts_of(name: &str, ck: &Checkpoint) -> Vec<Prompt> {
    let mut prompts = vec![prompt_of(name, ck, "image"), prompt_of(name, ck, "text")];
    for (i, words) in [
        "Open Settings.",
        "Type hello, then press send and wait for the reply.",
    ]
    .iter()
    .enumerate()
    {
        let mut content = vec![Content::Text((*words).into())];
        let mut images = vec![];
        if i == 1 {
            content.insert(0, Content::Image);
            images.push(screen_of(name, "screen-resized.png"));
        }
        let msg = Message {
            role: "user".into(),
            content,
        };
        prompts.push(chat_prompt(ck, &[msg], &images));
    }
    prompts
}

fn mixed_prompts(ck: &Checkpoint) -> Vec<Prompt> {
    mixed_prompts_of(TINY, ck)
}

/// Fixture `name`'s mixed prompts sampled in one batch give each sequence the tokens and
/// log-probs it gets alone.
pub fn check_batched_matches_one_by_one(name: &str) {
    let ck = load_fixture(name);
    let prompts = mixed_prompts_of(name, &ck);
    let lens: Vec<usize> = prompts.iter().map(|p| p.ids.len()).collect();
    assert!(
        lens.windows(2).any(|w| w[0] != w[1]),
        "prompt lengths {lens:?}"
    );
    let budgets = [12, 5, 9, 16];
    let requests = || {
        prompts
            .iter()
            .zip(budgets)
            .enumerate()
            .map(|(i, (p, n))| request(p.clone(), sampled(100 + i as u64), n))
            .collect::<Vec<_>>()
    };
    let batched = generate(&ck.model, None, requests()).unwrap();
    for (i, req) in requests().into_iter().enumerate() {
        let alone = generate(&ck.model, None, vec![req]).unwrap().remove(0);
        assert_eq!(batched[i].tokens, alone.tokens, "{name} sequence {i}");
        assert_eq!(batched[i].tokens.len(), budgets[i]);
        // Bit for bit: each row takes the same matmul whatever else is in the batch.
        assert_eq!(batched[i].logprobs, alone.logprobs, "{name} sequence {i}");
        assert!(alone.logprobs.iter().all(|&lp| lp <= 0.0 && lp.is_finite()));
    }
}

#[test]
fn batched_generation_gives_the_same_tokens_as_one_by_one() {
    check_batched_matches_one_by_one(TINY);
}

#[test]
fn sequences_finish_independently() {
    let ck = load_tiny();
    let prompts = mixed_prompts(&ck);
    // What the first sequence would say greedily, to choose a stop token and a stop string.
    let free = generate(
        &ck.model,
        None,
        vec![request(prompts[0].clone(), SamplingParams::greedy(), 8)],
    )
    .unwrap()
    .remove(0);
    let stop_token = free.tokens[3];
    let first_stop = free.tokens.iter().position(|&t| t == stop_token).unwrap();
    let mut by_token = request(prompts[0].clone(), SamplingParams::greedy(), 8);
    by_token.stop_tokens = vec![stop_token];
    let mut by_string = request(prompts[0].clone(), SamplingParams::greedy(), 8);
    let said = ck.tokenizer.decode(&free.tokens[..3], false).unwrap();
    let stop_string = said
        .chars()
        .rev()
        .take(2)
        .collect::<Vec<_>>()
        .into_iter()
        .rev()
        .collect::<String>();
    by_string.stop_strings = vec![stop_string.clone()];
    let by_length = request(prompts[1].clone(), SamplingParams::greedy(), 2);
    let zero = request(prompts[2].clone(), SamplingParams::greedy(), 0);
    let out = generate(
        &ck.model,
        Some(&ck.tokenizer),
        vec![by_token, by_string, by_length, zero],
    )
    .unwrap();
    assert_eq!(out[0].finish, FinishReason::StopToken(stop_token));
    assert_eq!(out[0].tokens, free.tokens[..=first_stop].to_vec());
    assert_eq!(out[1].finish, FinishReason::StopString(stop_string.clone()));
    let text = ck.tokenizer.decode(&out[1].tokens, false).unwrap();
    assert!(
        text.contains(&stop_string) && out[1].tokens.len() <= 3,
        "{text:?}"
    );
    assert_eq!(
        (out[2].tokens.len(), &out[2].finish),
        (2, &FinishReason::Length)
    );
    assert_eq!(
        (out[3].tokens.len(), &out[3].finish),
        (0, &FinishReason::Length)
    );
}

#[test]
fn sequences_joining_a_running_batch_generate_as_if_alone() {
    let ck = load_tiny();
    let prompts = mixed_prompts(&ck);
    let mut batch = Batch::new();
    let mut done = std::collections::HashMap::new();
    batch.add(
        &ck.model,
        0usize,
        request(prompts[0].clone(), sampled(1), 10),
    );
    for step in 0..40 {
        // Newcomers join between decode steps of the others.
        if step == 2 || step == 5 {
            let i = if step == 2 { 1 } else { 2 };
            batch.add(
                &ck.model,
                i,
                request(prompts[i].clone(), sampled(1 + i as u64), 6),
            );
        }
        for (k, g) in batch.step(&ck.model, None).unwrap() {
            done.insert(k, g);
        }
        if batch.is_empty() && step > 5 {
            break;
        }
    }
    for (i, n) in [(0usize, 10usize), (1, 6), (2, 6)] {
        let alone = generate(
            &ck.model,
            None,
            vec![request(prompts[i].clone(), sampled(1 + i as u64), n)],
        )
        .unwrap();
        assert_eq!(done[&i].tokens, alone[0].tokens, "sequence {i}");
        // Bit for bit: a joining prompt's rows must not change how the others' are computed.
        assert_eq!(done[&i].logprobs, alone[0].logprobs, "sequence {i}");
    }
}

/// Sequences joining with clones of one prompt (a GRPO group's G samples) run the prompt,
/// image and all, once, and each still generates what it would alone with its own seed; a
/// prompt with the same content built anew, and one decoding already, are not shared with.
#[test]
fn sequences_sharing_a_prompt_are_prefilled_once_and_generate_as_if_alone() {
    let ck = load_tiny();
    let prompts = mixed_prompts(&ck);
    let shared = &prompts[3];
    assert!(!shared.images.is_empty());
    let rebuilt = mixed_prompts(&ck).remove(3);
    let mut batch = Batch::new();
    let mut jobs = vec![
        (shared.clone(), sampled(1)),
        (prompts[1].clone(), sampled(2)),
        (shared.clone(), sampled(3)),
        (shared.clone(), sampled(4)),
        (rebuilt, sampled(5)),
    ];
    for (k, (p, s)) in jobs.iter().enumerate() {
        batch.add(&ck.model, k, request(p.clone(), s.clone(), 6));
    }
    let mut done = std::collections::HashMap::new();
    for (k, g) in batch.step(&ck.model, None).unwrap() {
        done.insert(k, g);
    }
    let once = shared.ids.len() + prompts[1].ids.len() + shared.ids.len();
    assert_eq!(
        batch.prefilled_tokens(),
        once,
        "the clones were prefilled again"
    );
    // One joins while the others decode: it is prefilled on its own, not from their caches.
    jobs.push((shared.clone(), sampled(6)));
    batch.add(&ck.model, 5, request(shared.clone(), sampled(6), 6));
    while !batch.is_empty() {
        for (k, g) in batch.step(&ck.model, None).unwrap() {
            done.insert(k, g);
        }
    }
    assert_eq!(batch.prefilled_tokens(), once + shared.ids.len());
    for (k, (p, s)) in jobs.into_iter().enumerate() {
        let alone = generate(&ck.model, None, vec![request(p, s, 6)]).unwrap();
        assert_eq!(done[&k].tokens, alone[0].tokens, "sequence {k}");
        for (a, b) in done[&k].logprobs.iter().zip(&alone[0].logprobs) {
            assert!((a - b).abs() < 1e-4, "sequence {k}: log-probs {a} vs {b}");
        }
    }
    let firsts: std::collections::HashSet<_> = [0, 2, 3].iter().map(|k| &done[k].tokens).collect();
    assert!(
        firsts.len() > 1,
        "the clones' own seeds gave one completion"
    );
}

#[test]
fn checkpoints_in_the_in_memory_key_layout_and_bad_directories() {
    // transformers >= 4.52 names parts model.language_model.* and model.visual.*.
    let src = fixture_dir().join("model");
    let dir = std::env::temp_dir().join(format!("sega-layout-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let mut all = std::collections::HashMap::new();
    for f in sega_actors::inference::model::weights::weight_files(&src).unwrap() {
        for (k, t) in candle_core::safetensors::load(&f, &Device::Cpu).unwrap() {
            let k = if let Some(rest) = k.strip_prefix("visual.") {
                format!("model.visual.{rest}")
            } else if let Some(rest) = k.strip_prefix("model.") {
                format!("model.language_model.{rest}")
            } else {
                k
            };
            all.insert(k, t);
        }
    }
    candle_core::safetensors::save(&all, dir.join("model.safetensors")).unwrap();
    for f in ["config.json", "tokenizer.json", "processor_config.json"] {
        std::fs::copy(src.join(f), dir.join(f)).unwrap();
    }
    let ck = Checkpoint::load(&dir, &Device::Cpu, DType::F32).unwrap();
    let want = &reference().tensors["image.logits"];
    let got = ck
        .model
        .forward_logits(&fixture_prompt(&ck, "image"), Kernels::Fused)
        .unwrap();
    assert!(max_abs_diff(&got, want) < 1e-4);

    // Bad input names the file.
    std::fs::remove_file(dir.join("tokenizer.json")).unwrap();
    let e = Checkpoint::load(&dir, &Device::Cpu, DType::F32)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("tokenizer.json"), "{e}");
    std::fs::write(
        dir.join("model.safetensors.index.json"),
        r#"{"weight_map": {"a": "gone.safetensors"}}"#,
    )
    .unwrap();
    let e = Checkpoint::load(&dir, &Device::Cpu, DType::F32)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("gone.safetensors"), "{e}");
    std::fs::write(
        dir.join("model.safetensors.index.json"),
        r#"{"weight_map": {"a": "../x"}}"#,
    )
    .unwrap();
    let e = Checkpoint::load(&dir, &Device::Cpu, DType::F32)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("outside the directory"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}
