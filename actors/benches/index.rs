//! The memory index (`memory::index::TieredIndex`) against an exact scan, in one run.
//!
//! Data (`SEGA_BENCH_DATA`):
//! - `minilm` (the default when `SEGA_MINILM_DIR` names an all-MiniLM-L6-v2 directory): the
//!   instructions of [`ANCHOR_TASKS_PER_TEMPLATE`] SimWorld tasks per template, embedded with
//!   MiniLM through candle. Experiential memory holds many trajectories of the same tasks, so
//!   each entry is one of those real embeddings moved within the span of the others (a few
//!   other instructions mixed in with small weights, as a paraphrase or other slot values
//!   would) plus a little isotropic noise: clustered like real keys, never exact duplicates.
//! - `synthetic`: seeded vectors near a [`RANK`]-dimensional subspace in [`CLUSTERS`] clusters.
//!
//! `SEGA_BENCH_N` entries (default [`DEFAULT_N`]); all but [`HOT_TAIL`] are bulk-loaded, the
//! rest go through `insert` (hot segment, seal, append to a graph) as the Memory actor's would.
//! Printed: build time; for each `ef` in `SEGA_BENCH_EF` (comma-separated), query p50/p99 over
//! [`QUERIES`] queries, recall@10 against the exact scan, and the speedup over the exact scan
//! measured in the same run; then queries in [`WINDOWS`] pairs of windows, one without inserts
//! and one while another thread inserts [`INSERTS_PER_SEC`] entries per second: wall-clock and
//! on-CPU (the thread's CPU time: the query's own work, without waiting for a core) p50/p99 of
//! each side, their ratio, and PASS/FAIL against [`GOAL_P99`]. Other knobs: `SEGA_BENCH_M`, `SEGA_BENCH_EFC`,
//! `SEGA_BENCH_OVERFETCH`, `SEGA_BENCH_SEGMENT` (max segment length), `SEGA_BENCH_SEAL`,
//! `SEGA_BENCH_NICE` (the builder's nice value),
//! `SEGA_BENCH_CACHE` (a directory: the built index is dumped there and reloaded by later runs
//! with the same data, so a 1M index is built once).
//!
//! `SEGA_BENCH_N=1000000 cargo bench -p sega-actors --bench index` for the big run (~6 GB).

use std::hint::black_box;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use criterion::{criterion_group, criterion_main, Criterion};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sega_actors::emulator::sim::tasks;
use sega_actors::memory::encoders::{MiniLmEncoder, TextEncoder};
use sega_actors::memory::index::{IndexConfig, SearchParams, TieredIndex};

const DIM: usize = 384;
const DEFAULT_N: usize = 100_000;
const SEED: u64 = 2026;
const RANK: usize = 24;
const CLUSTERS: usize = 256;
const ANCHOR_TASKS_PER_TEMPLATE: u32 = 40;
/// Other instructions mixed into each entry, and the largest weight each gets.
const MIX: usize = 3;
const MIX_WEIGHT: f32 = 0.15;
const NOISE: f32 = 0.02;
const K: usize = 10;
const QUERIES: usize = 300;
/// Entries inserted one by one after the bulk load.
const HOT_TAIL: usize = 5_000;
const INSERTS_PER_SEC: u64 = 1_000;
/// Windows with and without inserts alternate, so both see the same machine load.
const WINDOWS: usize = 4;
const WINDOW: Duration = Duration::from_secs(2);
/// The latency goal for queries while inserts run.
const GOAL_P99: Duration = Duration::from_millis(5);

fn env_or(name: &str, default: usize) -> usize {
    std::env::var(name)
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(default)
}

fn config() -> IndexConfig {
    let defaults = IndexConfig::default();
    IndexConfig {
        dim: DIM,
        seal_at: env_or("SEGA_BENCH_SEAL", defaults.seal_at),
        max_connections: env_or("SEGA_BENCH_M", 16),
        ef_construction: env_or("SEGA_BENCH_EFC", 100),
        ef_search: 64,
        overfetch: env_or("SEGA_BENCH_OVERFETCH", 2),
        max_segment_len: env_or("SEGA_BENCH_SEGMENT", defaults.max_segment_len),
        parallel_build: true,
        builder_nice: env_or("SEGA_BENCH_NICE", 0) as i32,
        ..defaults
    }
}

fn ef_sweep() -> Vec<usize> {
    std::env::var("SEGA_BENCH_EF")
        .unwrap_or_else(|_| "32,64,128".into())
        .split(',')
        .filter_map(|s| s.trim().parse().ok())
        .collect()
}

/// Where entries come from.
enum Source {
    /// Real MiniLM embeddings of SimWorld instructions.
    Anchors(Vec<Vec<f32>>),
    /// A random low-rank basis and cluster centres in it.
    LowRank {
        basis: Vec<Vec<f32>>,
        centres: Vec<Vec<f32>>,
    },
}

/// Seeded entries, see the module doc.
struct Generator {
    rng: ChaCha8Rng,
    source: Arc<Source>,
}

impl Generator {
    fn new(source: Arc<Source>, seed: u64) -> Self {
        Generator {
            rng: ChaCha8Rng::seed_from_u64(seed),
            source,
        }
    }

    fn next(&mut self) -> Vec<f32> {
        let rng = &mut self.rng;
        let mut v = vec![0f32; DIM];
        match &*self.source {
            Source::Anchors(anchors) => {
                v.copy_from_slice(&anchors[rng.random_range(0..anchors.len())]);
                for _ in 0..MIX {
                    let other = &anchors[rng.random_range(0..anchors.len())];
                    let w = rng.random_range(-MIX_WEIGHT..MIX_WEIGHT);
                    v.iter_mut().zip(other).for_each(|(x, y)| *x += w * y);
                }
                v.iter_mut()
                    .for_each(|x| *x += rng.random_range(-NOISE..NOISE));
            }
            Source::LowRank { basis, centres } => {
                let c = &centres[rng.random_range(0..CLUSTERS)];
                for (coef, b) in c.iter().zip(basis) {
                    let coef = coef + rng.random_range(-0.5f32..0.5);
                    v.iter_mut().zip(b).for_each(|(x, y)| *x += coef * y);
                }
                v.iter_mut()
                    .for_each(|x| *x += rng.random_range(-0.3f32..0.3));
            }
        }
        v
    }
}

fn source() -> (String, Source) {
    let minilm = std::env::var("SEGA_MINILM_DIR").ok();
    let wanted = std::env::var("SEGA_BENCH_DATA").unwrap_or_else(|_| {
        if minilm.is_some() {
            "minilm".into()
        } else {
            "synthetic".into()
        }
    });
    if wanted == "minilm" {
        let dir = minilm.expect("SEGA_BENCH_DATA=minilm needs SEGA_MINILM_DIR");
        let encoder = MiniLmEncoder::load(&dir).expect("loading MiniLM");
        let mut texts: Vec<String> = tasks::suite(SEED, ANCHOR_TASKS_PER_TEMPLATE, &[])
            .into_iter()
            .map(|t| t.instruction)
            .collect();
        texts.sort();
        texts.dedup();
        let started = Instant::now();
        let mut anchors = Vec::with_capacity(texts.len());
        for batch in texts.chunks(64) {
            let refs: Vec<&str> = batch.iter().map(String::as_str).collect();
            anchors.extend(encoder.encode_batch(&refs).expect("MiniLM encode"));
        }
        let label = format!(
            "minilm: {} distinct SimWorld instructions embedded in {:.1} s",
            anchors.len(),
            started.elapsed().as_secs_f64()
        );
        return (label, Source::Anchors(anchors));
    }
    let mut rng = ChaCha8Rng::seed_from_u64(SEED);
    let basis = (0..RANK)
        .map(|_| (0..DIM).map(|_| rng.random_range(-1.0f32..1.0)).collect())
        .collect();
    let centres = (0..CLUSTERS)
        .map(|_| (0..RANK).map(|_| rng.random_range(-1.0f32..1.0)).collect())
        .collect();
    (
        format!("synthetic: rank {RANK}, {CLUSTERS} clusters"),
        Source::LowRank { basis, centres },
    )
}

/// The machine's 1/5/15-minute load averages: the other work these timings competed with.
fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_else(|_| "unknown".into())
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

/// The calling thread's CPU time: a query's own work, without the time it waited for a core.
fn thread_cpu() -> Duration {
    let mut t = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes the timespec it is given and nothing else.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut t) };
    assert_eq!(rc, 0, "clock_gettime(CLOCK_THREAD_CPUTIME_ID)");
    Duration::new(t.tv_sec as u64, t.tv_nsec as u32)
}

/// Wall-clock and on-CPU times of a set of queries.
#[derive(Default)]
struct Latencies {
    wall: Vec<Duration>,
    cpu: Vec<Duration>,
}

impl Latencies {
    fn record(&mut self, f: impl FnOnce()) {
        let (wall, cpu) = (Instant::now(), thread_cpu());
        f();
        self.cpu.push(thread_cpu().saturating_sub(cpu));
        self.wall.push(wall.elapsed());
    }

    /// (wall p50, wall p99, cpu p50, cpu p99)
    fn percentiles(&mut self) -> [Duration; 4] {
        self.wall.sort();
        self.cpu.sort();
        [
            percentile(&self.wall, 0.5),
            percentile(&self.wall, 0.99),
            percentile(&self.cpu, 0.5),
            percentile(&self.cpu, 0.99),
        ]
    }
}

/// Queries back to back at the default `ef`, in windows that alternate between no inserts (and
/// an idle builder) and another thread inserting [`INSERTS_PER_SEC`] entries per second (which seal, and go to the
/// builder), then prints both sides, their ratio and the verdict against [`GOAL_P99`].
fn under_inserts(
    index: &Arc<TieredIndex>,
    queries: &[Vec<f32>],
    source: &Arc<Source>,
    first_id: u64,
) {
    let inserting = Arc::new(AtomicBool::new(false));
    let stop = Arc::new(AtomicBool::new(false));
    let inserter = {
        let (index, inserting, stop) =
            (Arc::clone(index), Arc::clone(&inserting), Arc::clone(&stop));
        let mut generator = Generator::new(Arc::clone(source), SEED + 1);
        std::thread::spawn(move || {
            let mut done = 0u64;
            while !stop.load(Ordering::Relaxed) {
                if !inserting.load(Ordering::Relaxed) {
                    std::thread::sleep(Duration::from_millis(1));
                    continue;
                }
                // Each window starts its own schedule: no burst to catch up on the last one.
                let (start, base) = (Instant::now(), done);
                while inserting.load(Ordering::Relaxed) && !stop.load(Ordering::Relaxed) {
                    let due =
                        base + start.elapsed().as_micros() as u64 * INSERTS_PER_SEC / 1_000_000;
                    while done < due {
                        index
                            .insert(first_id + done, &generator.next())
                            .expect("insert");
                        done += 1;
                    }
                    std::thread::sleep(Duration::from_millis(1));
                }
            }
            done
        })
    };
    let (mut quiet, mut loaded) = (Latencies::default(), Latencies::default());
    let mut most_exact = 0;
    let mut insert_time = Duration::ZERO;
    let mut next = 0;
    for _ in 0..WINDOWS {
        for with_inserts in [false, true] {
            inserting.store(with_inserts, Ordering::Relaxed);
            if !with_inserts {
                // The baseline has no insert work at all: the builder has indexed the last
                // window's entries before it starts.
                index.wait_idle();
            }
            let started = Instant::now();
            let side = if with_inserts {
                &mut loaded
            } else {
                &mut quiet
            };
            while started.elapsed() < WINDOW {
                let q = &queries[next % queries.len()];
                next += 1;
                side.record(|| {
                    black_box(index.search(q, K).expect("search"));
                });
                if next % 50 == 0 {
                    let s = index.stats();
                    most_exact = most_exact.max(s.unindexed + s.hot);
                }
            }
            if with_inserts {
                insert_time += started.elapsed();
            }
        }
    }
    inserting.store(false, Ordering::Relaxed);
    stop.store(true, Ordering::Relaxed);
    let inserted = inserter.join().expect("inserter");
    let rate = inserted as f64 / insert_time.as_secs_f64();
    let (nq, nl) = (quiet.wall.len(), loaded.wall.len());
    let [qw50, qw99, qc50, qc99] = quiet.percentiles();
    let [lw50, lw99, lc50, lc99] = loaded.percentiles();
    println!(
        "index: {WINDOWS} x {:.0} s windows each, ef {}: no inserts: {nq} queries, wall p50 {:.3} ms p99 {:.3} ms, on-CPU p50 {:.3} ms p99 {:.3} ms",
        WINDOW.as_secs_f64(),
        index.config().ef_search,
        ms(qw50), ms(qw99), ms(qc50), ms(qc99),
    );
    println!(
        "index: with {INSERTS_PER_SEC} inserts/s ({inserted} inserted, {rate:.0}/s achieved; at most {most_exact} entries scanned exactly): {nl} queries, wall p50 {:.3} ms p99 {:.3} ms, on-CPU p50 {:.3} ms p99 {:.3} ms",
        ms(lw50), ms(lw99), ms(lc50), ms(lc99),
    );
    let verdict = |d: Duration| if d <= GOAL_P99 { "PASS" } else { "FAIL" };
    println!(
        "index: p99 with / without inserts: wall {:.2}x, on-CPU {:.2}x; goal p99 <= {} ms under inserts: wall {} ({:.3} ms; without inserts {}), on-CPU {} ({:.3} ms)",
        lw99.as_secs_f64() / qw99.as_secs_f64(),
        lc99.as_secs_f64() / qc99.as_secs_f64(),
        GOAL_P99.as_millis(),
        verdict(lw99), ms(lw99), verdict(qw99),
        verdict(lc99), ms(lc99),
    );
}

/// The index over the first `n` entries of `generator`, built or reloaded from the cache.
fn build(cfg: &IndexConfig, n: usize, generator: &mut Generator, label: &str) -> TieredIndex {
    let bulk = n.saturating_sub(HOT_TAIL);
    let cache = std::env::var("SEGA_BENCH_CACHE").ok().map(|dir| {
        PathBuf::from(dir).join(format!(
            "n{n}-m{}-efc{}-seg{}-{}",
            cfg.max_connections,
            cfg.ef_construction,
            cfg.max_segment_len,
            label.split(':').next().unwrap_or("data")
        ))
    });
    let mut vectors = Vec::with_capacity(bulk * DIM);
    for _ in 0..bulk {
        vectors.extend(generator.next());
    }
    let tail: Vec<Vec<f32>> = (bulk..n).map(|_| generator.next()).collect();
    let started = Instant::now();
    if let Some(dir) = &cache {
        if let Ok(index) = TieredIndex::load(dir, cfg.clone()) {
            index.wait_idle();
            if index.stats().len == n {
                println!(
                    "index: reloaded from {} in {:.1} s",
                    dir.display(),
                    started.elapsed().as_secs_f64()
                );
                return index;
            }
        }
    }
    let index = TieredIndex::new(cfg.clone()).expect("index");
    let ids: Vec<u64> = (0..bulk as u64).collect();
    // One segment per call, each timed: a build too slow to finish still gives its rate.
    let per = cfg.max_segment_len;
    for (cids, cvecs) in ids.chunks(per).zip(vectors.chunks(per * DIM)) {
        let t = Instant::now();
        index.bulk_insert(cids, cvecs).expect("bulk insert");
        let secs = t.elapsed().as_secs_f64();
        println!(
            "index: bulk segment of {} built in {secs:.1} s ({:.0} entries/s); load average {}",
            cids.len(),
            cids.len() as f64 / secs,
            load_average()
        );
    }
    let bulk_secs = started.elapsed().as_secs_f64();
    let started = Instant::now();
    for (i, v) in tail.iter().enumerate() {
        index.insert((bulk + i) as u64, v).expect("insert");
    }
    index.wait_idle();
    println!(
        "index: bulk build of {bulk} in {bulk_secs:.1} s ({} threads); {} single inserts + background indexing in {:.1} s",
        std::thread::available_parallelism().map_or(1, |p| p.get()),
        tail.len(),
        started.elapsed().as_secs_f64()
    );
    if let Some(dir) = &cache {
        let started = Instant::now();
        index.dump(dir).expect("dumping the bench index");
        println!(
            "index: dumped to {} in {:.1} s",
            dir.display(),
            started.elapsed().as_secs_f64()
        );
    }
    index
}

fn bench(c: &mut Criterion) {
    let n = env_or("SEGA_BENCH_N", DEFAULT_N);
    let cfg = config();
    let (label, source) = source();
    let source = Arc::new(source);
    println!("index: data {label}; load average {}", load_average());
    let mut generator = Generator::new(Arc::clone(&source), SEED);
    let index = Arc::new(build(&cfg, n, &mut generator, &label));
    let queries: Vec<Vec<f32>> = (0..QUERIES).map(|_| generator.next()).collect();
    let stats = index.stats();
    println!(
        "index: n {n}, segments {:?} + {} hot; M {} ef_c {} overfetch {} seal_at {}",
        stats.segment_lens,
        stats.hot,
        cfg.max_connections,
        cfg.ef_construction,
        cfg.overfetch,
        cfg.seal_at,
    );

    // One exact pass gives both the baseline's timings and the ground truth (at 1M a scan is
    // tens of milliseconds: timing it twice would double the run).
    let mut truth: Vec<Vec<u64>> = Vec::with_capacity(QUERIES);
    let mut exact: Vec<Duration> = Vec::with_capacity(QUERIES);
    for q in &queries {
        let start = Instant::now();
        let hits = index.search_exact(q, K).expect("exact");
        exact.push(start.elapsed());
        truth.push(hits.iter().map(|h| h.id).collect());
    }
    exact.sort();
    println!(
        "index: exact p50 {:.3} ms p99 {:.3} ms",
        ms(percentile(&exact, 0.5)),
        ms(percentile(&exact, 0.99)),
    );
    for ef in ef_sweep() {
        let params = SearchParams {
            ef,
            overfetch: cfg.overfetch,
        };
        let ann = timed(&queries, |q| {
            black_box(index.search_with(q, K, params).expect("search"));
        });
        let found: usize = queries
            .iter()
            .zip(&truth)
            .map(|(q, t)| {
                let hits = index.search_with(q, K, params).expect("search");
                hits.iter().filter(|h| t.contains(&h.id)).count()
            })
            .sum();
        println!(
            "index: ef {ef}: query p50 {:.3} ms p99 {:.3} ms; recall@{K} {:.4}; speedup over exact p50 {:.1}x p99 {:.1}x",
            ms(percentile(&ann, 0.5)),
            ms(percentile(&ann, 0.99)),
            found as f64 / (QUERIES * K) as f64,
            percentile(&exact, 0.5).as_secs_f64() / percentile(&ann, 0.5).as_secs_f64(),
            percentile(&exact, 0.99).as_secs_f64() / percentile(&ann, 0.99).as_secs_f64(),
        );
    }

    under_inserts(&index, &queries, &source, n as u64);
    println!("index: load average {}", load_average());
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
