//! The prefix cache (issue 18) against the reference path (every prompt prefilled whole): a
//! hit, a partial hit, a different screenshot behind the same placeholder ids, eviction under
//! a tiny capacity, and a weight swap give the tokens and log-probs the prompt gets alone
//! without a cache.

use std::time::Duration;

use candle_core::{DType, Device, Tensor};
use sega_actors::inference::model::generate::{generate, Batch, Generation, GenerationRequest};
use sega_actors::inference::model::lora::LoraConfig;
use sega_actors::inference::model::prefix::{PrefixCache, PREFIX_BLOCK};
use sega_actors::inference::model::processor::PreparedImage;
use sega_actors::inference::model::sampling::SamplingParams;
use sega_actors::inference::model::server::{ModelServer, Scheduling, ServeConfig};
use sega_actors::inference::model::vlm::Prompt;
use sega_actors::inference::model::weights::Checkpoint;

use sega_actors::task::splitmix64;

use super::{fixture_dir, fixture_prompt, load_tiny, request, sampled};

/// f32 log-probs of a cache hit against the reference.
const TOLERANCE: f32 = 1e-5;

/// `len` valid text ids (the text prompt's, repeated), offset by `shift` so two such prefixes
/// differ from their first token.
fn text_ids(ck: &Checkpoint, len: usize, shift: usize) -> Vec<u32> {
    let base = fixture_prompt(ck, "text").ids;
    (0..len).map(|i| base[(i + shift) % base.len()]).collect()
}

/// `prefix` then `tail`'s ids, with `tail`'s images.
fn joined(prefix: &[u32], tail: &Prompt) -> Prompt {
    Prompt {
        ids: prefix.iter().chain(&tail.ids).copied().collect(),
        images: tail.images.clone(),
    }
}

fn batch(capacity_tokens: usize) -> Batch<usize> {
    Batch::with_prefix_cache(PrefixCache::new(PREFIX_BLOCK, capacity_tokens))
}

/// Runs `requests` one after the other through `batch` (each to its end, so later prompts
/// can hit what earlier ones cached).
fn one_after_another(
    ck: &Checkpoint,
    batch: &mut Batch<usize>,
    requests: Vec<GenerationRequest>,
) -> Vec<Generation> {
    requests
        .into_iter()
        .enumerate()
        .map(|(i, r)| {
            batch.add(&ck.model, i, r);
            let mut out = None;
            while !batch.is_empty() {
                for (_, g) in batch.step(&ck.model, None).unwrap() {
                    out = Some(g);
                }
            }
            out.unwrap()
        })
        .collect()
}

/// `got` against `want`: the same tokens, log-probs within [`TOLERANCE`].
fn assert_close(got: &Generation, want: &Generation, what: &str) {
    assert_eq!(got.tokens, want.tokens, "{what}: tokens");
    assert_eq!(got.finish, want.finish, "{what}: finish");
    for (j, (a, b)) in got.logprobs.iter().zip(&want.logprobs).enumerate() {
        assert!((a - b).abs() < TOLERANCE, "{what} token {j}: {a} vs {b}");
    }
}

/// Each of `got` against the same request generated alone without a cache.
fn assert_reference(ck: &Checkpoint, requests: Vec<GenerationRequest>, got: &[Generation]) {
    for (i, (r, g)) in requests.into_iter().zip(got).enumerate() {
        let want = generate(&ck.model, None, vec![r]).unwrap().remove(0);
        assert_close(g, &want, &format!("request {i}"));
    }
}

fn same_images(a: &Prompt, b: &Prompt) -> bool {
    let px = |p: &Prompt| -> Vec<Vec<f32>> {
        p.images
            .iter()
            .map(|i| i.pixels.flatten_all().unwrap().to_vec1().unwrap())
            .collect()
    };
    px(a) == px(b)
}

/// Tokens of `cur` a cache holding every earlier prompt's full blocks can give: the leading
/// blocks it shares with one of them (ids equal, and the same pixels where a block holds an
/// image token), keeping at least one token to compute.
fn expected_reuse(ck: &Checkpoint, earlier: &[Prompt], cur: &Prompt) -> usize {
    let image = ck.model.config.image_token_id;
    let most = (cur.ids.len() - 1) / PREFIX_BLOCK;
    let common = |a: &Prompt| {
        let full = a.ids.len() / PREFIX_BLOCK;
        (0..most.min(full))
            .take_while(|&k| {
                let r = k * PREFIX_BLOCK..(k + 1) * PREFIX_BLOCK;
                a.ids[r.clone()] == cur.ids[r.clone()]
                    && (!cur.ids[r].contains(&image) || same_images(a, cur))
            })
            .count()
    };
    earlier.iter().map(common).max().unwrap_or(0) * PREFIX_BLOCK
}

/// What the prompts, run one after another, should reuse in all, and how many should hit.
fn expected_stats(ck: &Checkpoint, prompts: &[Prompt]) -> (Vec<usize>, u64) {
    let each: Vec<usize> = (0..prompts.len())
        .map(|i| expected_reuse(ck, &prompts[..i], &prompts[i]))
        .collect();
    let hits = each.iter().filter(|&&n| n > 0).count() as u64;
    (each, hits)
}

fn greedy_and_sampled(prompts: &[Prompt], n: usize) -> Vec<GenerationRequest> {
    prompts
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let s = match i % 2 {
                0 => SamplingParams::greedy(),
                _ => sampled(70 + i as u64),
            };
            request(p.clone(), s, n)
        })
        .collect()
}

#[test]
fn hits_and_partial_hits_give_the_reference_tokens_and_logprobs() {
    let ck = load_tiny();
    let shared = text_ids(&ck, 3 * PREFIX_BLOCK, 0);
    let image = fixture_prompt(&ck, "image");
    let text = fixture_prompt(&ck, "text");
    // A shares three blocks with B (then a different image or text), C only two (its third
    // block differs at one token), D none; A runs again at the end (all but its last block).
    let mut c_prefix = shared.clone();
    let k = 2 * PREFIX_BLOCK + 5;
    c_prefix[k] = *text.ids.iter().find(|&&t| t != shared[k]).unwrap();
    let prompts = [
        joined(&shared, &image),
        joined(&shared, &text),
        joined(&c_prefix, &image),
        joined(&text_ids(&ck, 3 * PREFIX_BLOCK, 1), &text),
        joined(&shared, &image),
    ];
    let (each, hits) = expected_stats(&ck, &prompts);
    let whole_a = (prompts[0].ids.len() - 1) / PREFIX_BLOCK * PREFIX_BLOCK;
    assert!(each[1] >= 3 * PREFIX_BLOCK, "{each:?}");
    assert_eq!(
        each[2..],
        [2 * PREFIX_BLOCK, 0, whole_a],
        "the test's own design"
    );
    let mut b = batch(1 << 20);
    let got = one_after_another(&ck, &mut b, greedy_and_sampled(&prompts, 12));
    let s = b.prefix_stats().unwrap();
    assert_eq!((s.lookups, s.hits), (5, hits));
    assert_eq!(s.reused_tokens as usize, each.iter().sum::<usize>());
    assert_reference(&ck, greedy_and_sampled(&prompts, 12), &got);
}

/// The image prompt's picture changed in every pixel, same grid.
fn other_screenshot(p: &Prompt) -> Prompt {
    let images = p
        .images
        .iter()
        .map(|i| PreparedImage {
            pixels: (&i.pixels + 0.25).unwrap(),
            grid: i.grid,
        })
        .collect();
    Prompt {
        ids: p.ids.clone(),
        images,
    }
}

#[test]
fn another_screenshot_behind_the_same_ids_reuses_only_the_blocks_before_it() {
    let ck = load_tiny();
    let image = fixture_prompt(&ck, "image");
    let image_at = |p: &Prompt| {
        p.ids
            .iter()
            .position(|&id| id == ck.model.config.image_token_id)
            .unwrap()
    };
    // The image starts inside block 1, and the prompt runs a block past the image tokens.
    let pad = (PREFIX_BLOCK + PREFIX_BLOCK / 2).saturating_sub(image_at(&image));
    let a = joined(&text_ids(&ck, pad, 0), &image);
    let first = image_at(&a);
    assert!(
        first > PREFIX_BLOCK && first < 2 * PREFIX_BLOCK,
        "image at {first}"
    );
    let tail = text_ids(&ck, 2 * PREFIX_BLOCK, 3);
    let a = Prompt {
        ids: a.ids.iter().chain(&tail).copied().collect(),
        images: a.images,
    };
    let b = other_screenshot(&a);
    let mut cache = batch(1 << 20);
    let prompts = [a.clone(), b.clone(), b];
    let got = one_after_another(&ck, &mut cache, greedy_and_sampled(&prompts, 10));
    let s = cache.prefix_stats().unwrap();
    let whole = (a.ids.len() - 1) / PREFIX_BLOCK * PREFIX_BLOCK;
    // B reuses block 0 only (its image differs); B again reuses all of its own.
    let (each, _) = expected_stats(&ck, &prompts);
    assert_eq!(each, [0, PREFIX_BLOCK, whole], "the test's own design");
    assert_eq!(s.reused_tokens as usize, PREFIX_BLOCK + whole);
    assert_reference(&ck, greedy_and_sampled(&prompts, 10), &got);
}

#[test]
fn a_tiny_capacity_evicts_and_still_gives_the_reference() {
    let ck = load_tiny();
    let text = fixture_prompt(&ck, "text");
    let (p, q) = (
        text_ids(&ck, 3 * PREFIX_BLOCK, 0),
        text_ids(&ck, 3 * PREFIX_BLOCK, 2),
    );
    let prompts = [joined(&p, &text), joined(&q, &text), joined(&p, &text)];
    // Room for one block: each prompt's blocks push the previous prompt's out.
    let mut b = batch(PREFIX_BLOCK);
    let got = one_after_another(&ck, &mut b, greedy_and_sampled(&prompts, 8));
    let s = b.prefix_stats().unwrap();
    assert!(b.prefix_cached_tokens() <= PREFIX_BLOCK);
    assert!(s.evicted_blocks >= 4, "{s:?}");
    assert_eq!(s.hits, 0, "p's first block was evicted by q's");
    assert_reference(&ck, greedy_and_sampled(&prompts, 8), &got);
    // With room, the third prompt hits.
    let mut roomy = batch(1 << 20);
    one_after_another(&ck, &mut roomy, greedy_and_sampled(&prompts, 8));
    assert_eq!(roomy.prefix_stats().unwrap().hits, 1);
}

const B_SCALE: f32 = 0.5;

#[test]
fn a_weight_swap_never_serves_a_prefix_cached_under_the_old_weights() {
    let mut ck = load_tiny();
    let mut lcfg = LoraConfig::paper();
    lcfg.r = 2;
    let adapters = ck.model.init_lora(lcfg, 9).unwrap();
    // B seeded uniform in ±B_SCALE (the paper's alpha / r = 32 multiplies it).
    for (name, var) in adapters.vars() {
        if name.ends_with("lora_B.weight") {
            let n = var.shape().elem_count();
            let i = name.bytes().fold(0u64, |h, c| splitmix64(h ^ c as u64));
            let b: Vec<f32> = (0..n as u64)
                .map(|j| splitmix64(j ^ i) as f32 / u64::MAX as f32)
                .map(|u| (2.0 * u - 1.0) * B_SCALE)
                .collect();
            var.set(&Tensor::from_vec(b, var.shape(), &Device::Cpu).unwrap())
                .unwrap();
        }
    }
    let dir = std::env::temp_dir().join(format!("sega-prefix-lora-{}", std::process::id()));
    adapters.save(&dir, "qwen25vl-tiny").unwrap();
    let prompt = joined(
        &text_ids(&ck, 3 * PREFIX_BLOCK, 0),
        &fixture_prompt(&ck, "text"),
    );
    let req = || request(prompt.clone(), sampled(5), 8);
    let base = generate(&ck.model, None, vec![req()]).unwrap().remove(0);
    ck.model
        .attach_lora(&ck.model.load_lora(&dir).unwrap())
        .unwrap();
    let tuned = generate(&ck.model, None, vec![req()]).unwrap().remove(0);
    assert_ne!(base.tokens, tuned.tokens, "the adapter changes nothing");

    let fresh = Checkpoint::load(&fixture_dir().join("model"), &Device::Cpu, DType::F32).unwrap();
    let cfg = ServeConfig {
        max_batch: 2,
        max_wait: Duration::ZERO,
        scheduling: Scheduling::Continuous,
        kv_budget_bytes: ServeConfig::DEFAULT_KV_BUDGET_BYTES,
        prefix_cache: true,
    };
    let (server, thread) = ModelServer::spawn(fresh, cfg, 0).unwrap();
    let ask = || {
        server
            .generate(req())
            .recv_timeout(Duration::from_secs(60))
            .unwrap()
            .unwrap()
    };
    // Twice under the base weights (the second from the cache), then under the adapter, and
    // the same version number again with the bare base: each equals its reference.
    let swap = |version, adapter| {
        let rx = server.update_weights(version, adapter);
        rx.recv_timeout(Duration::from_secs(60)).unwrap().unwrap()
    };
    for i in 0..2 {
        assert_close(&ask().generation, &base, &format!("base, ask {i}"));
    }
    swap(1, Some(dir.clone()));
    for i in 0..2 {
        let c = ask();
        assert_eq!(c.version, 1);
        assert_close(&c.generation, &tuned, &format!("adapter, ask {i}"));
    }
    swap(1, None);
    assert_close(&ask().generation, &base, "base again, same version number");
    drop(server);
    thread.join().unwrap();
    std::fs::remove_dir_all(&dir).unwrap();
}
