//! The in-place KV cache (issue 18) against a full recompute: every generated token's
//! log-probability, and every greedy choice, equals what the whole sequence gives when run
//! again from scratch in one forward (no cache reuse), for batches of mixed lengths with images,
//! across the cache's growth boundaries, for sequences taking the slot of one that finished, and
//! under a KV budget that makes requests wait. Token by token, the cache also matches the
//! differentiable kernels' concatenating cache (the training path, the old code's mechanics).

use candle_core::Tensor;
use sega_actors::inference::model::generate::{generate, Generation, GenerationRequest};
use sega_actors::inference::model::sampling::SamplingParams;
use sega_actors::inference::model::server::{run_offline, Scheduling, ServeConfig};
use sega_actors::inference::model::text::{log_softmax, KvCache, Positions, KV_CHUNK};
use sega_actors::inference::model::vlm::Prompt;
use sega_actors::inference::model::weights::Checkpoint;
use sega_actors::inference::model::Kernels;

use super::{load_tiny, mixed_prompts_of, request, sampled, TINY};

/// f32 log-probs of the cached decode against the recompute.
const TOLERANCE: f32 = 1e-5;

/// Log-softmax rows of `prompt` followed by `tokens`, recomputed from scratch in one forward
/// with a fresh cache: row j is the distribution `tokens[j]` was drawn from. Generated tokens
/// are text at text positions, as the decode fed them (even an image-pad id a random model
/// may say).
fn recomputed(ck: &Checkpoint, prompt: &Prompt, tokens: &[u32]) -> Vec<Vec<f32>> {
    let text = ck.model.text();
    let (mut embeds, mut pos, next) = ck.model.embed_prompt(prompt, Kernels::Fused).unwrap();
    let fed = &tokens[..tokens.len().saturating_sub(1)];
    if !fed.is_empty() {
        embeds = Tensor::cat(&[&embeds, &text.embed(fed).unwrap()], 0).unwrap();
        let more = Positions::text(next, fed.len());
        for (p, m) in pos.0.iter_mut().zip(more.0) {
            p.extend(m);
        }
    }
    let seg = text.segment(&pos).unwrap();
    let mut cache = ck.model.new_cache();
    let hidden = text
        .forward(&embeds, &[seg], &mut [&mut cache], Kernels::Fused)
        .unwrap();
    let rows = hidden
        .narrow(0, prompt.ids.len() - 1, tokens.len())
        .unwrap();
    log_softmax(&text.logits(&rows).unwrap())
        .unwrap()
        .to_vec2::<f32>()
        .unwrap()
}

fn argmax(row: &[f32]) -> u32 {
    (0..row.len()).fold(0, |b, i| if row[i] > row[b] { i } else { b }) as u32
}

/// `got` is what a cached decode of `prompt` gave: its log-probs match the recompute, and greedy
/// tokens are the recompute's argmax. Returns the largest log-prob difference.
fn check_against_recompute(
    ck: &Checkpoint,
    prompt: &Prompt,
    sampling: &SamplingParams,
    got: &Generation,
    what: &str,
) -> f32 {
    let rows = recomputed(ck, prompt, &got.tokens);
    let mut worst = 0f32;
    for (j, ((&t, &lp), row)) in got.tokens.iter().zip(&got.logprobs).zip(&rows).enumerate() {
        let d = (lp - row[t as usize]).abs();
        worst = worst.max(d);
        assert!(
            d < TOLERANCE,
            "{what} token {j}: log-prob {lp} vs {}",
            row[t as usize]
        );
        if sampling.temperature == 0.0 {
            assert_eq!(t, argmax(row), "{what} token {j}: greedy choice");
        }
    }
    worst
}

/// The mixed prompts (with and without images, different lengths), alternately greedy and
/// sampled, with budgets that take the longest past two growths of its cache.
fn mixed_requests(ck: &Checkpoint, budgets: &[usize]) -> Vec<GenerationRequest> {
    let prompts = mixed_prompts_of(TINY, ck);
    budgets
        .iter()
        .enumerate()
        .map(|(i, &n)| {
            let s = match i % 2 {
                0 => SamplingParams::greedy(),
                _ => sampled(300 + i as u64),
            };
            request(prompts[i % prompts.len()].clone(), s, n)
        })
        .collect()
}

#[test]
fn cached_decode_of_a_mixed_batch_matches_a_full_recompute_across_growth_boundaries() {
    let ck = load_tiny();
    let budgets = [3 * KV_CHUNK, 70, 2 * KV_CHUNK + 1, 9];
    let reqs = mixed_requests(&ck, &budgets);
    let lens: Vec<usize> = reqs.iter().map(|r| r.prompt.ids.len()).collect();
    assert!(
        lens.windows(2).any(|w| w[0] != w[1]),
        "prompt lengths {lens:?}"
    );
    assert!(
        lens[0] + budgets[0] > 3 * KV_CHUNK,
        "the first does not cross two growths"
    );
    let out = generate(&ck.model, None, mixed_requests(&ck, &budgets)).unwrap();
    let mut worst = 0f32;
    for (i, (r, g)) in reqs.iter().zip(&out).enumerate() {
        assert_eq!(g.tokens.len(), budgets[i], "sequence {i}");
        worst = worst.max(check_against_recompute(
            &ck,
            &r.prompt,
            &r.sampling,
            g,
            &format!("sequence {i}"),
        ));
    }
    println!("largest log-prob difference against the recompute: {worst:e}");
}

#[test]
fn sequences_taking_finished_ones_slots_match_a_full_recompute() {
    let ck = load_tiny();
    let budgets = [40, 6, 75, 3, 20, 11];
    let cfg = ServeConfig {
        max_batch: 2,
        max_wait: std::time::Duration::ZERO,
        scheduling: Scheduling::Continuous,
        kv_budget_bytes: ServeConfig::DEFAULT_KV_BUDGET_BYTES,
        prefix_cache: true,
    };
    let (out, steps) = run_offline(&ck.model, None, mixed_requests(&ck, &budgets), &cfg).unwrap();
    // Two slots: every sequence after the first two joined a running batch.
    assert!(steps < budgets.iter().sum::<usize>(), "{steps} steps");
    for (i, (r, g)) in mixed_requests(&ck, &budgets).iter().zip(&out).enumerate() {
        assert_eq!(g.tokens.len(), budgets[i], "sequence {i}");
        check_against_recompute(&ck, &r.prompt, &r.sampling, g, &format!("sequence {i}"));
    }
}

/// One token through `cache` at its next position: the step's log-softmax row.
fn feed(ck: &Checkpoint, cache: &mut KvCache, id: u32) -> Vec<f32> {
    let text = ck.model.text();
    let seg = text
        .segment(&Positions::text(cache.len() as u32, 1))
        .unwrap();
    let embeds = text.embed(&[id]).unwrap();
    let h = text
        .forward(&embeds, &[seg], &mut [cache], Kernels::Fused)
        .unwrap();
    let row = log_softmax(&text.logits(&h).unwrap()).unwrap();
    row.squeeze(0).unwrap().to_vec1::<f32>().unwrap()
}

/// Feeds `ids` one token at a time: each step's row and the cache's capacity after it.
fn decode_one_by_one(
    ck: &Checkpoint,
    ids: &[u32],
    cache: &mut KvCache,
) -> (Vec<Vec<f32>>, Vec<usize>) {
    ids.iter()
        .map(|&id| (feed(ck, cache, id), cache.capacity()))
        .unzip()
}

fn max_row_diff(a: &[Vec<f32>], b: &[Vec<f32>]) -> f32 {
    a.iter()
        .zip(b)
        .flat_map(|(x, y)| x.iter().zip(y).map(|(p, q)| (p - q).abs()))
        .fold(0.0, f32::max)
}

#[test]
fn the_cache_grows_by_doubling_stops_at_its_limit_and_copies_are_independent() {
    let ck = load_tiny();
    let n = 2 * KV_CHUNK + 10;
    let ids: Vec<u32> = (0..n as u32).map(|i| (i * 7 + 3) % 50).collect();
    let prompt = Prompt {
        ids: ids.clone(),
        images: vec![],
    };
    let logits = ck
        .model
        .forward_logits(&prompt, Kernels::Differentiable)
        .unwrap();
    let want = log_softmax(&logits).unwrap().to_vec2::<f32>().unwrap();
    let layers = ck.model.text().num_layers();
    let mut grown = KvCache::new(layers);
    let (rows, mut capacities) = decode_one_by_one(&ck, &ids, &mut grown);
    capacities.dedup();
    assert_eq!(capacities, vec![KV_CHUNK, 2 * KV_CHUNK, 4 * KV_CHUNK]);
    assert_eq!(grown.len(), n);
    let d = max_row_diff(&rows, &want);
    assert!(
        d < TOLERANCE,
        "one-by-one decode differs from the recompute by {d}"
    );
    // A limit caps the storage at the sequence's own size.
    let mut limited = KvCache::with_limit(layers, n);
    let (rows, capacities) = decode_one_by_one(&ck, &ids, &mut limited);
    assert_eq!(capacities.last(), Some(&n));
    assert!(max_row_diff(&rows, &want) < TOLERANCE);
    // A clone is a cache of its own: writing to one leaves the other as it was.
    let mut a = KvCache::new(layers);
    decode_one_by_one(&ck, &ids[..KV_CHUNK - 1], &mut a);
    let mut b = a.try_clone().unwrap();
    feed(&ck, &mut a, 1);
    let from_b = feed(&ck, &mut b, ids[KV_CHUNK - 1]);
    let d = max_row_diff(&[from_b], &want[KV_CHUNK - 1..KV_CHUNK]);
    assert!(d < TOLERANCE, "the clone saw its original's write: {d}");
}

#[test]
fn requests_beyond_the_kv_budget_wait_and_one_larger_than_it_is_refused() {
    let ck = load_tiny();
    let budgets = [30, 12, 25, 8];
    let reqs = || mixed_requests(&ck, &budgets);
    let need: Vec<usize> = reqs().iter().map(|r| r.kv_tokens()).collect();
    let per_token = ck.model.text().kv_bytes_per_token();
    let cfg = |tokens: usize| ServeConfig {
        max_batch: 4,
        max_wait: std::time::Duration::ZERO,
        scheduling: Scheduling::Continuous,
        kv_budget_bytes: tokens * per_token,
        prefix_cache: true,
    };
    let roomy = run_offline(&ck.model, None, reqs(), &cfg(need.iter().sum())).unwrap();
    // Room for the largest request alone: the others wait in the queue, none is failed.
    let largest = *need.iter().max().unwrap();
    let tight = run_offline(&ck.model, None, reqs(), &cfg(largest)).unwrap();
    assert_eq!(
        roomy.1,
        *budgets.iter().max().unwrap(),
        "all four ran together"
    );
    assert_eq!(tight.1, budgets.iter().sum::<usize>(), "one at a time");
    assert_eq!(roomy.0, tight.0);
    let alone: Vec<Generation> = reqs()
        .into_iter()
        .map(|r| generate(&ck.model, None, vec![r]).unwrap().remove(0))
        .collect();
    assert_eq!(tight.0, alone);
    let err = run_offline(&ck.model, None, reqs(), &cfg(largest - 1)).unwrap_err();
    assert!(err.to_string().contains("KV cache"), "{err}");
}
