//! Parity beyond the first fixture's configuration (issue 17).
//!
//! `qwen25vl-tiny2` differs from `qwen25vl-tiny` where real checkpoints do: M-RoPE sections
//! [4, 6, 2] (height and width rotate different frequency counts; the first fixture's [2, 3, 3]
//! cannot tell them apart), text rope theta 1e6, vision full attention at blocks [1, 3] of 4, and
//! a 252x420 image whose merged grid (15x9) fills neither axis with whole windows. Its weights
//! are bf16 values, as real checkpoints are, loaded into f32.
//!
//! `qwen25vl-factors` isolates those differences: one small checkpoint, and per factor a config
//! (or image) that changes exactly one thing from the base, each with the reference's logits,
//! so the test that fails names the cause.

use std::path::Path;

use candle_core::{DType, Device, Tensor};
use sega_actors::inference::model::config::Config;
use sega_actors::inference::model::processor::ImageProcessor;
use sega_actors::inference::model::vlm::{Prompt, Qwen25Vl};
use sega_actors::inference::model::weights::{load_tokenizer, var_builder, Checkpoint};
use sega_actors::inference::model::Kernels;

use super::{
    chat_prompt, check_batched_matches_one_by_one, check_fixture_logits, check_greedy,
    check_logits, check_template_and_ids, fixture_path, ids, load_fixture, max_abs_diff, messages,
    per_position_diff, prompt_of, recorded_grid, reference_of, screen_of,
};

const TINY2: &str = "qwen25vl-tiny2";
const FACTORS: &str = "qwen25vl-factors";

/// The model of checkpoint `dir` built with the config at `config` (another layout, or a
/// one-factor change).
fn model_with_config(dir: &Path, config: &Path) -> Qwen25Vl {
    let config = Config::from_file(config).unwrap();
    let vb = var_builder(dir, DType::F32, &Device::Cpu).unwrap();
    Qwen25Vl::new(&config, vb).unwrap()
}

#[test]
fn tiny2_has_the_configuration_the_issue_names() {
    let ck = load_fixture(TINY2);
    let (t, v) = (&ck.model.config.text, &ck.model.config.vision);
    assert_eq!(t.mrope_section, [4, 6, 2]);
    assert_eq!(t.rope_theta, 1e6);
    assert_eq!(
        (t.num_hidden_layers, t.hidden_size, t.head_dim()),
        (3, 96, 24)
    );
    assert_eq!((v.depth, v.hidden_size, v.num_heads), (4, 64, 4));
    assert_eq!(
        (v.window_size, v.fullatt_block_indexes.clone()),
        (56, vec![1, 3])
    );
    let img = check_template_and_ids(TINY2, &ck);
    assert_eq!(img.grid, [1, 30, 18]);
    // Merged 15x9 in windows of 2x2 merged blocks: both axes end in a partial window.
    let m = v.spatial_merge_size;
    let win = v.window_size / m / v.patch_size;
    let (lh, lw) = (img.grid[1] / m, img.grid[2] / m);
    assert!(
        lh % win != 0 && lw % win != 0,
        "merged {lh}x{lw}, window {win}"
    );
    // Its pixel values are MBs: the fixture keeps each patch's sum.
    let sums = img.pixels.sum(1).unwrap();
    let d = max_abs_diff(&sums, &reference_of(TINY2).tensors["image.pixel_sums"]);
    assert!(d < 1e-3, "per-patch pixel sums differ by {d}");
    let resized = ck
        .processor
        .preprocess(&screen_of(TINY2, "screen-resized.png"), &Device::Cpu)
        .unwrap();
    assert_eq!(
        resized.grid.to_vec(),
        recorded_grid(&reference_of(TINY2), "resized")
    );
}

#[test]
fn tiny2_logits_match_the_reference_at_every_position() {
    check_fixture_logits(TINY2, &load_fixture(TINY2));
}

#[test]
fn tiny2_logits_match_with_the_published_flat_config_layout() {
    let dir = fixture_path(TINY2);
    let flat = model_with_config(&dir.join("model"), &dir.join("config-flat.json"));
    let nested = load_fixture(TINY2);
    assert_eq!(flat.config, nested.model.config);
    let r = reference_of(TINY2);
    let prompt = prompt_of(TINY2, &nested, "image");
    check_logits(
        &flat,
        &prompt,
        &r.tensors["image.logits"],
        "tiny2 flat image",
    );
}

#[test]
fn tiny2_greedy_generation_matches_the_reference() {
    check_greedy(TINY2);
}

#[test]
fn tiny2_batched_generation_gives_the_same_tokens_as_one_by_one() {
    check_batched_matches_one_by_one(TINY2);
}

/// One factor of `qwen25vl-factors`: the base weights under that factor's config, its prompt
/// (checked against the reference's ids and grid) and the reference logits.
struct Factor {
    model: Qwen25Vl,
    prompt: Prompt,
    want: Tensor,
}

fn factor(name: &str) -> Factor {
    let dir = fixture_path(FACTORS);
    let ckpt = dir.join("model");
    let model = model_with_config(&ckpt, &dir.join(name).join("config.json"));
    let r = reference_of(FACTORS);
    let rec = &r.json[name];
    let ck = Checkpoint {
        model,
        tokenizer: load_tokenizer(&ckpt.join("tokenizer.json")).unwrap(),
        processor: ImageProcessor::from_dir(&ckpt).unwrap(),
        dir: ckpt,
    };
    let img = screen_of(FACTORS, rec["image"].as_str().unwrap());
    let prompt = chat_prompt(&ck, &messages(&r.json["chat"]), &[img]);
    assert_eq!(prompt.ids, ids(&rec["input_ids"]), "{name}: token ids");
    assert_eq!(
        prompt.images[0].grid.to_vec(),
        recorded_grid(&r, name),
        "{name}: grid"
    );
    Factor {
        model: ck.model,
        prompt,
        want: r.tensors[&format!("{name}.logits")].clone(),
    }
}

/// Checks factor `name` against the reference, and that the factor matters: the base config
/// on the same prompt misses the factor's reference (a config factor that changed nothing, or
/// that our loader ignored, would fail here rather than pass vacuously).
fn check_factor(name: &str) -> Factor {
    let f = factor(name);
    check_logits(&f.model, &f.prompt, &f.want, name);
    let base = factor("base");
    if base.model.config != f.model.config {
        let got = base
            .model
            .forward_logits(&f.prompt, Kernels::Fused)
            .unwrap();
        let moved = per_position_diff(&got, &f.want);
        let max = moved.iter().copied().fold(0f32, f32::max);
        assert!(
            max > 1e-3,
            "{name}: the factor moves the logits by only {max}"
        );
    }
    f
}

#[test]
fn factor_base_matches_the_reference() {
    let f = check_factor("base");
    let (t, v) = (&f.model.config.text, &f.model.config.vision);
    assert_eq!((t.mrope_section, t.rope_theta), ([4, 4, 4], 1e4));
    assert_eq!(v.fullatt_block_indexes, vec![v.depth - 1]);
    assert_eq!(
        f.prompt.images[0].grid,
        [1, 8, 4],
        "merged 4x2: whole 2x2 windows"
    );
}

#[test]
fn factor_unequal_mrope_sections_match_the_reference() {
    let f = check_factor("mrope-sections");
    assert_eq!(f.model.config.text.mrope_section, [4, 6, 2]);
}

#[test]
fn factor_rope_theta_1e6_matches_the_reference() {
    let f = check_factor("rope-theta");
    assert_eq!(f.model.config.text.rope_theta, 1e6);
}

#[test]
fn factor_full_attention_before_a_windowed_block_matches_the_reference() {
    let f = check_factor("fullatt-blocks");
    assert_eq!(f.model.config.vision.fullatt_block_indexes, vec![1, 3]);
}

#[test]
fn factor_window_padding_on_the_height_axis_matches_the_reference() {
    let f = check_factor("window-pad-height");
    assert_eq!(f.prompt.images[0].grid, [1, 10, 4], "merged 5x2");
}

#[test]
fn factor_window_padding_on_the_width_axis_matches_the_reference() {
    let f = check_factor("window-pad-width");
    assert_eq!(f.prompt.images[0].grid, [1, 8, 6], "merged 4x3");
}
