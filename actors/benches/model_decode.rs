//! sega-tiny generation throughput: batch 1 (the baseline) against dynamic and continuous
//! batching at batch 8 and 16, all measured in this run on the same requests.
//!
//! Requests: [`REQUESTS`] (or `SEGA_BENCH_REQUESTS`) SimWorld instructions as text chats, each
//! with a seeded budget of [`MIN_NEW`]..=[`MAX_NEW`] new tokens and seeded sampling (no stop
//! tokens, so every schedule generates exactly the same tokens). Dynamic batching runs each
//! batch until its longest member ends; continuous batching refills free slots between steps.
//! Printed: generated tokens/s and the ratio to batch 1, the load average before and after (the
//! machine is shared); then the decode steps alone at batch 1, 8 and 16 (each batch's prefill
//! untimed), which is what the roofline bounds; criterion times one small batch.

use std::hint::black_box;
use std::time::{Duration, Instant};

use candle_core::{DType, Device};
use criterion::{criterion_group, criterion_main, Criterion};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sega_actors::emulator::sim::tasks;
use sega_actors::inference::model::chat::{self, Message};
use sega_actors::inference::model::generate::{Batch, GenerationRequest};
use sega_actors::inference::model::sampling::SamplingParams;
use sega_actors::inference::model::server::{run_offline, Scheduling, ServeConfig};
use sega_actors::inference::model::tiny::{create, TinySpec};
use sega_actors::inference::model::vlm::Prompt;
use sega_actors::inference::model::weights::Checkpoint;

const REQUESTS: usize = 48;
const MIN_NEW: usize = 8;
const MAX_NEW: usize = 64;
const SEED: u64 = 2026;

fn requests(ck: &Checkpoint, n: usize) -> Vec<GenerationRequest> {
    let mut rng = ChaCha8Rng::seed_from_u64(SEED);
    tasks::suite(SEED, 1, &[])
        .into_iter()
        .cycle()
        .take(n)
        .enumerate()
        .map(|(i, task)| {
            let text = chat::render(&[Message::text("user", &task.instruction)], true);
            let ids = chat::encode(&ck.tokenizer, &text, &[], 2).expect("instructions tokenize");
            GenerationRequest {
                prompt: Prompt {
                    ids,
                    images: vec![],
                },
                sampling: SamplingParams {
                    temperature: 1.0,
                    top_p: 0.95,
                    top_k: 50,
                    seed: SEED + i as u64,
                },
                max_new_tokens: rng.random_range(MIN_NEW..=MAX_NEW),
                stop_tokens: vec![],
                stop_strings: vec![],
            }
        })
        .collect()
}

fn schedule(max_batch: usize, scheduling: Scheduling) -> ServeConfig {
    ServeConfig {
        max_batch,
        max_wait: Duration::ZERO,
        scheduling,
        kv_budget_bytes: ServeConfig::DEFAULT_KV_BUDGET_BYTES,
        prefix_cache: false,
    }
}

/// The decode steps alone: the requests in batches of `b` (a batch ends when its longest
/// member does), each batch's first step (every prompt's prefill and first token) untimed.
/// Returns the tokens the timed steps generated, their seconds, and their count; panics if a
/// sequence generates other tokens than `reference`.
fn decode_alone(
    ck: &Checkpoint,
    n: usize,
    b: usize,
    reference: &[Vec<u32>],
) -> (usize, f64, usize) {
    let (mut tokens, mut secs, mut steps) = (0, 0.0, 0);
    let mut reqs = requests(ck, n).into_iter().enumerate().peekable();
    while reqs.peek().is_some() {
        let mut batch = Batch::new();
        for (i, r) in reqs.by_ref().take(b) {
            batch.add(&ck.model, i, r);
        }
        let mut done = batch.step(&ck.model, None).expect("prefill");
        while !batch.is_empty() {
            let t = Instant::now();
            done.extend(batch.step(&ck.model, None).expect("decode"));
            secs += t.elapsed().as_secs_f64();
            steps += 1;
        }
        for (i, g) in done {
            assert_eq!(
                g.tokens, reference[i],
                "decode alone at batch {b}: request {i}"
            );
            tokens += g.tokens.len() - 1;
        }
    }
    (tokens, secs, steps)
}

/// The 1, 5 and 15 minute load averages: the machine is shared, so every run reports them.
fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_else(|_| "unknown".into())
}

fn bench(c: &mut Criterion) {
    let dir = std::env::temp_dir().join(format!("sega-tiny-bench-{}", std::process::id()));
    create(&dir, &TinySpec::default()).expect("create sega-tiny");
    let ck = Checkpoint::load(&dir, &Device::Cpu, DType::F32).expect("load sega-tiny");
    let n = std::env::var("SEGA_BENCH_REQUESTS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(REQUESTS);
    println!(
        "sega-tiny decode, {n} requests of {MIN_NEW}-{MAX_NEW} new tokens, threads: {} \
         (RAYON_NUM_THREADS), load average {}",
        candle_core::utils::get_num_threads(),
        load_average()
    );
    println!(
        "{:<22} {:>8} {:>7} {:>9} {:>11} {:>8}",
        "schedule", "tokens", "steps", "seconds", "tokens/s", "vs b1"
    );
    let mut baseline = None;
    let mut reference: Option<Vec<Vec<u32>>> = None;
    for (b, s) in [
        (1, Scheduling::Continuous),
        (8, Scheduling::Dynamic),
        (8, Scheduling::Continuous),
        (16, Scheduling::Dynamic),
        (16, Scheduling::Continuous),
    ] {
        let reqs = requests(&ck, n);
        let t = Instant::now();
        let (out, steps) = run_offline(&ck.model, None, reqs, &schedule(b, s)).expect("generate");
        let secs = t.elapsed().as_secs_f64();
        let tokens: usize = out.iter().map(|g| g.tokens.len()).sum();
        let rate = tokens as f64 / secs;
        let base = *baseline.get_or_insert(rate);
        let name = if b == 1 {
            "batch 1 (baseline)".to_string()
        } else {
            format!("batch {b} {s:?}").to_lowercase()
        };
        println!(
            "{name:<22} {tokens:>8} {steps:>7} {secs:>9.2} {rate:>11.1} {:>7.2}x",
            rate / base
        );
        let toks: Vec<Vec<u32>> = out.into_iter().map(|g| g.tokens).collect();
        match &reference {
            None => reference = Some(toks),
            Some(r) => {
                let differs = r.iter().zip(&toks).position(|(a, b)| a != b);
                if let Some(i) = differs {
                    let at = r[i]
                        .iter()
                        .zip(&toks[i])
                        .take_while(|(a, b)| a == b)
                        .count();
                    panic!("schedules must generate the same tokens: {name} differs from batch 1 on request {i} at token {at}");
                }
            }
        }
    }

    let reference = reference.expect("batch 1 ran");
    for b in [1, 8, 16] {
        let (tokens, secs, steps) = decode_alone(&ck, n, b, &reference);
        println!(
            "decode steps alone, batch {b:>2}: {tokens} tokens in {steps} steps, {secs:.2} s = {:.1} tokens/s",
            tokens as f64 / secs
        );
    }
    println!("load average after: {}", load_average());

    let mut g = c.benchmark_group("sega_tiny");
    g.sample_size(10);
    g.bench_function("generate_8x16_continuous_b8", |bch| {
        bch.iter(|| {
            let mut reqs = requests(&ck, 8);
            for r in &mut reqs {
                r.max_new_tokens = 16;
            }
            black_box(
                run_offline(&ck.model, None, reqs, &schedule(8, Scheduling::Continuous))
                    .expect("generate"),
            )
        })
    });
    g.finish();
    let _ = std::fs::remove_dir_all(&dir);
}

criterion_group!(benches, bench);
criterion_main!(benches);
