//! The memory index (`memory::index::TieredIndex`) against an exact scan, in one run.
//!
//! Data: `SEGA_BENCH_N` (default [`DEFAULT_N`]) seeded 384-d vectors near a low-rank subspace
//! in clusters (closer to sentence embeddings than uniform noise). All but [`HOT_PREFILL`]
//! entries are bulk-loaded into sealed HNSW segments; the rest sit in the hot segment, a few
//! thousand short of sealing, so the concurrent phase seals one and builds its graph.
//!
//! Printed, besides criterion's timings of one query (`search_k10`, `exact_k10`):
//! - build time; query p50/p99 over [`QUERIES`] queries; recall@10 against the exact scan;
//!   the speedup of the p50 over the exact scan's p50, both measured here;
//! - query p50/p99 while another thread inserts [`INSERTS_PER_SEC`] entries per second.
//!
//! `SEGA_BENCH_N=1000000 cargo bench -p sega-actors --bench index` for the big run (~4 GB).

use std::hint::black_box;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use criterion::{criterion_group, criterion_main, Criterion};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sega_actors::memory::index::{IndexConfig, TieredIndex};

const DIM: usize = 384;
const DEFAULT_N: usize = 100_000;
const SEED: u64 = 2026;
const RANK: usize = 24;
const CLUSTERS: usize = 256;
const K: usize = 10;
const QUERIES: usize = 300;
const SEAL_AT: usize = 16_384;
/// Hot entries at the start: the concurrent phase seals the segment after a few seconds.
const HOT_PREFILL: usize = SEAL_AT - 3_000;
const INSERTS_PER_SEC: u64 = 1_000;
const CONCURRENT_SECS: u64 = 8;

fn bench_n() -> usize {
    std::env::var("SEGA_BENCH_N")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(DEFAULT_N)
}

fn config() -> IndexConfig {
    IndexConfig {
        dim: DIM,
        seal_at: SEAL_AT,
        max_connections: env_or("SEGA_BENCH_M", 16),
        ef_construction: env_or("SEGA_BENCH_EFC", 100),
        ef_search: env_or("SEGA_BENCH_EF", 64),
        overfetch: env_or("SEGA_BENCH_OVERFETCH", 2),
        max_segment_len: env_or("SEGA_BENCH_SEGMENT", 262_144),
        parallel_build: true,
        ..IndexConfig::default()
    }
}

fn env_or(name: &str, default: usize) -> usize {
    std::env::var(name)
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(default)
}

/// Seeded clustered low-rank vectors, `n` rows of [`DIM`].
struct Generator {
    rng: ChaCha8Rng,
    basis: Vec<Vec<f32>>,
    centres: Vec<Vec<f32>>,
}

impl Generator {
    fn new(seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let basis = (0..RANK)
            .map(|_| (0..DIM).map(|_| rng.random_range(-1.0f32..1.0)).collect())
            .collect();
        let centres = (0..CLUSTERS)
            .map(|_| (0..RANK).map(|_| rng.random_range(-1.0f32..1.0)).collect())
            .collect();
        Generator {
            rng,
            basis,
            centres,
        }
    }

    fn next(&mut self) -> Vec<f32> {
        let c = &self.centres[self.rng.random_range(0..CLUSTERS)];
        let mut v = vec![0f32; DIM];
        for (coef, b) in c.iter().zip(&self.basis) {
            let coef = coef + self.rng.random_range(-0.5f32..0.5);
            v.iter_mut().zip(b).for_each(|(x, y)| *x += coef * y);
        }
        v.iter_mut()
            .for_each(|x| *x += self.rng.random_range(-0.3f32..0.3));
        v
    }
}

fn percentile(sorted: &[Duration], p: f64) -> Duration {
    let i = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[i]
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

fn timed(queries: &[Vec<f32>], f: impl Fn(&[f32])) -> Vec<Duration> {
    let mut t: Vec<Duration> = queries
        .iter()
        .map(|q| {
            let start = Instant::now();
            f(q);
            start.elapsed()
        })
        .collect();
    t.sort();
    t
}

fn bench(c: &mut Criterion) {
    let n = bench_n();
    let cfg = config();
    let mut generator = Generator::new(SEED);
    let bulk = n.saturating_sub(HOT_PREFILL);
    let mut vectors = Vec::with_capacity(bulk * DIM);
    for _ in 0..bulk {
        vectors.extend(generator.next());
    }
    let ids: Vec<u64> = (0..bulk as u64).collect();
    let index = Arc::new(TieredIndex::new(cfg.clone()).expect("index"));
    let started = Instant::now();
    index.bulk_insert(&ids, &vectors).expect("bulk insert");
    drop(vectors);
    let build = started.elapsed();
    for i in bulk..n {
        index.insert(i as u64, &generator.next()).expect("insert");
    }
    let queries: Vec<Vec<f32>> = (0..QUERIES).map(|_| generator.next()).collect();
    let stats = index.stats();
    println!(
        "index: n {n}, {:?} segments + {} hot; M {} ef_c {} ef {} overfetch {}; bulk build of {bulk} in {:.1} s",
        stats.segment_lens,
        stats.hot,
        cfg.max_connections,
        cfg.ef_construction,
        cfg.ef_search,
        cfg.overfetch,
        build.as_secs_f64()
    );

    let ann = timed(&queries, |q| {
        black_box(index.search(q, K).expect("search"));
    });
    let exact = timed(&queries, |q| {
        black_box(index.search_exact(q, K).expect("exact"));
    });
    let mut found = 0;
    for q in &queries {
        let truth: Vec<u64> = index
            .search_exact(q, K)
            .expect("exact")
            .iter()
            .map(|h| h.id)
            .collect();
        found += index
            .search(q, K)
            .expect("search")
            .iter()
            .filter(|h| truth.contains(&h.id))
            .count();
    }
    let recall = found as f64 / (QUERIES * K) as f64;
    println!(
        "index: query p50 {:.3} ms p99 {:.3} ms; exact p50 {:.3} ms p99 {:.3} ms; speedup (p50) {:.1}x; recall@{K} {recall:.4}",
        ms(percentile(&ann, 0.5)),
        ms(percentile(&ann, 0.99)),
        ms(percentile(&exact, 0.5)),
        ms(percentile(&exact, 0.99)),
        percentile(&exact, 0.5).as_secs_f64() / percentile(&ann, 0.5).as_secs_f64()
    );

    // Queries while another thread inserts at a steady rate (and a seal triggers a build).
    let stop = Arc::new(AtomicBool::new(false));
    let inserter = {
        let (index, stop) = (Arc::clone(&index), Arc::clone(&stop));
        let mut generator = Generator::new(SEED + 1);
        std::thread::spawn(move || {
            let start = Instant::now();
            let mut done = 0u64;
            while !stop.load(Ordering::Relaxed) {
                let due = start.elapsed().as_micros() as u64 * INSERTS_PER_SEC / 1_000_000;
                while done < due {
                    index
                        .insert((n as u64) + done, &generator.next())
                        .expect("insert");
                    done += 1;
                }
                std::thread::sleep(Duration::from_millis(1));
            }
            done
        })
    };
    let deadline = Instant::now() + Duration::from_secs(CONCURRENT_SECS);
    let mut under_load = Vec::new();
    'outer: loop {
        for q in &queries {
            if Instant::now() >= deadline {
                break 'outer;
            }
            let start = Instant::now();
            black_box(index.search(q, K).expect("search"));
            under_load.push(start.elapsed());
        }
    }
    stop.store(true, Ordering::Relaxed);
    let inserted = inserter.join().expect("inserter");
    under_load.sort();
    let stats = index.stats();
    println!(
        "index: with {INSERTS_PER_SEC} inserts/s ({inserted} in {CONCURRENT_SECS} s; now {} indexed + {} frozen segments, {} hot): {} queries, p50 {:.3} ms p99 {:.3} ms",
        stats.indexed_segments,
        stats.frozen_segments,
        stats.hot,
        under_load.len(),
        ms(percentile(&under_load, 0.5)),
        ms(percentile(&under_load, 0.99)),
    );
    index.wait_idle();

    let mut g = c.benchmark_group("memory_index");
    g.sample_size(20);
    g.measurement_time(Duration::from_secs(3));
    g.warm_up_time(Duration::from_secs(1));
    let mut i = 0;
    g.bench_function("search_k10", |b| {
        b.iter(|| {
            i = (i + 1) % queries.len();
            black_box(index.search(&queries[i], K).expect("search"))
        })
    });
    g.bench_function("exact_k10", |b| {
        b.iter(|| {
            i = (i + 1) % queries.len();
            black_box(index.search_exact(&queries[i], K).expect("exact"))
        })
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
