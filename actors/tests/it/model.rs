//! The candle Qwen2.5-VL against the reference implementation: the committed fixture
//! (`scripts/make_qwen25vl_fixture.py`, HF transformers) holds a tiny random checkpoint, the
//! processor's ids and pixels, and the reference logits.

use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use sega_actors::inference::model::chat::{self, Content, Message};
use sega_actors::inference::model::processor::PreparedImage;
use sega_actors::inference::model::vlm::Prompt;
use sega_actors::inference::model::weights::Checkpoint;
use sega_actors::inference::model::Kernels;
use serde_json::Value;

pub fn fixture_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/qwen25vl-tiny")
}

pub fn load_tiny() -> Checkpoint {
    Checkpoint::load(&fixture_dir().join("model"), &Device::Cpu, DType::F32)
        .expect("fixture checkpoint loads")
}

struct Reference {
    json: Value,
    tensors: std::collections::HashMap<String, Tensor>,
}

fn reference() -> Reference {
    let dir = fixture_dir();
    let json = serde_json::from_str(&std::fs::read_to_string(dir.join("reference.json")).unwrap())
        .unwrap();
    let tensors =
        candle_core::safetensors::load(dir.join("reference.safetensors"), &Device::Cpu).unwrap();
    Reference { json, tensors }
}

/// The fixture's chats as our message type.
fn messages(json: &Value) -> Vec<Message> {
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

fn ids(v: &Value) -> Vec<u32> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_u64().unwrap() as u32)
        .collect()
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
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

pub fn screen(name: &str) -> image::RgbImage {
    image::open(fixture_dir().join(name)).unwrap().to_rgb8()
}

/// The fixture's prompt for `case` ("image" or "text"), built by our template and processor.
pub fn fixture_prompt(ck: &Checkpoint, case: &str) -> Prompt {
    let r = reference();
    let text = chat::render(&messages(&r.json["chats"][case]), true);
    let images: Vec<PreparedImage> = if case == "image" {
        vec![ck
            .processor
            .preprocess(&screen("screen.png"), &Device::Cpu)
            .unwrap()]
    } else {
        vec![]
    };
    let ids = chat::encode(
        &ck.tokenizer,
        &text,
        &images,
        ck.model.config.vision.spatial_merge_size,
    )
    .unwrap();
    Prompt { ids, images }
}

#[test]
fn chat_template_and_processor_match_the_reference() {
    let ck = load_tiny();
    let r = reference();
    for case in ["image", "text"] {
        let rec = &r.json[case];
        let text = chat::render(&messages(&r.json["chats"][case]), true);
        assert_eq!(
            text,
            rec["text"].as_str().unwrap(),
            "{case}: rendered template"
        );
        let prompt = fixture_prompt(&ck, case);
        assert_eq!(prompt.ids, ids(&rec["input_ids"]), "{case}: token ids");
    }
    let prompt = fixture_prompt(&ck, "image");
    let img = &prompt.images[0];
    let grid: Vec<usize> = ids(&r.json["image"]["image_grid_thw"])
        .iter()
        .map(|&x| x as usize)
        .collect();
    assert_eq!(img.grid.to_vec(), grid);
    let d = max_abs_diff(&img.pixels, &r.tensors["image.pixel_values"]);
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
    let grid: Vec<usize> = ids(&r.json["resized"]["image_grid_thw"])
        .iter()
        .map(|&x| x as usize)
        .collect();
    assert_eq!(img.grid.to_vec(), grid);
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

#[test]
fn logits_match_the_reference_at_every_position() {
    let ck = load_tiny();
    let r = reference();
    for case in ["image", "text"] {
        let prompt = fixture_prompt(&ck, case);
        let want = &r.tensors[&format!("{case}.logits")];
        for kernels in [Kernels::Fused, Kernels::Differentiable] {
            let got = ck.model.forward_logits(&prompt, kernels).unwrap();
            let d = max_abs_diff(&got, want);
            eprintln!(
                "{case} {kernels:?}: max logit difference {d:e} (logit std {:.3})",
                want.flatten_all()
                    .unwrap()
                    .var(0)
                    .unwrap()
                    .sqrt()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap()
            );
            assert!(d < 1e-4, "{case} {kernels:?}: logits differ by {d}");
        }
    }
}
