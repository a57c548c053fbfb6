//! sega-tiny: created reproducibly from SimWorld text, loads as a checkpoint, and generates
//! from a SimWorld screenshot.

use candle_core::{DType, Device};
use sega_actors::emulator::env::Env;
use sega_actors::emulator::sim::{tasks, SimConfig, SimWorld};
use sega_actors::inference::model::chat::{self, Content, Message};
use sega_actors::inference::model::generate::generate;
use sega_actors::inference::model::sampling::SamplingParams;
use sega_actors::inference::model::tiny::{create, TinySpec};
use sega_actors::inference::model::vlm::Prompt;
use sega_actors::inference::model::weights::Checkpoint;

use super::request;

#[test]
fn sega_tiny_is_reproducible_loads_and_generates_from_a_screenshot() {
    let spec = TinySpec {
        vocab_size: 1024,
        per_template: 1,
        steps: 3,
        ..TinySpec::default()
    };
    let base = std::env::temp_dir().join(format!("sega-tiny-{}", std::process::id()));
    let (a, b) = (base.join("a"), base.join("b"));
    let summary = create(&a, &spec).unwrap();
    create(&b, &spec).unwrap();
    for f in [
        "config.json",
        "model.safetensors",
        "tokenizer.json",
        "preprocessor_config.json",
    ] {
        assert_eq!(
            std::fs::read(a.join(f)).unwrap(),
            std::fs::read(b.join(f)).unwrap(),
            "{f} differs"
        );
    }
    assert!(
        summary.parameters > 3_000_000 && summary.parameters < 6_000_000,
        "{summary:?}"
    );

    let ck = Checkpoint::load(&a, &Device::Cpu, DType::F32).unwrap();
    let task = tasks::suite(3, 1, &["clock".into()]).remove(0);
    // The BPE learnt SimWorld's words: an instruction takes under half as many tokens as bytes
    // (digits stay single tokens, as in Qwen2).
    let n = ck
        .tokenizer
        .encode(task.instruction.as_str(), false)
        .unwrap()
        .len();
    assert!(
        n * 2 < task.instruction.len(),
        "{n} tokens for {:?}",
        task.instruction
    );

    let mut env = SimWorld::new(SimConfig::default());
    let obs = env.reset(&task).unwrap();
    let rgb = image::DynamicImage::ImageRgba8((*obs.screenshot).clone()).to_rgb8();
    let img = ck.processor.preprocess(&rgb, &Device::Cpu).unwrap();
    assert!(img.pixels.dim(0).unwrap() <= 28 * 28 * 64 / (14 * 14));
    let text = chat::render(
        &[Message {
            role: "user".into(),
            content: vec![Content::Image, Content::Text(task.instruction.clone())],
        }],
        true,
    );
    let ids = chat::encode(&ck.tokenizer, &text, std::slice::from_ref(&img), 2).unwrap();
    let out = generate(
        &ck.model,
        None,
        vec![request(
            Prompt {
                ids,
                images: vec![img],
            },
            SamplingParams::greedy(),
            4,
        )],
    )
    .unwrap();
    assert_eq!(out[0].tokens.len(), 4);
    std::fs::remove_dir_all(&base).unwrap();
}
