//! Tests of the tiered index: recall against exact search, concurrency, persistence, hybrid.

use std::fs;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering as AtomicOrdering};
use std::sync::Arc;

use super::persist::Checksum;
use super::*;
use proptest::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::HashSet;
use std::time::{Duration, Instant};

const DIM: usize = 384;

fn random_unit(rng: &mut ChaCha8Rng, dim: usize) -> Vec<f32> {
    let v: Vec<f32> = (0..dim).map(|_| rng.random_range(-1.0f32..1.0)).collect();
    normalized(&v).expect("a random vector is not zero")
}

/// Points near a 16-dimensional subspace in 64 clusters: closer to real embeddings.
fn clustered(rng: &mut ChaCha8Rng, n: usize) -> Vec<Vec<f32>> {
    let basis: Vec<Vec<f32>> = (0..16).map(|_| random_unit(rng, DIM)).collect();
    let centres: Vec<Vec<f32>> = (0..64)
        .map(|_| (0..16).map(|_| rng.random_range(-1.0f32..1.0)).collect())
        .collect();
    (0..n)
        .map(|_| {
            let c = &centres[rng.random_range(0..centres.len())];
            let mut v = vec![0f32; DIM];
            for (coef, b) in c.iter().zip(&basis) {
                let coef = coef + rng.random_range(-0.3f32..0.3);
                v.iter_mut().zip(b).for_each(|(x, y)| *x += coef * y);
            }
            v.iter_mut()
                .for_each(|x| *x += rng.random_range(-0.02f32..0.02));
            v
        })
        .collect()
}

fn small_cfg(seal_at: usize) -> IndexConfig {
    IndexConfig {
        dim: DIM,
        seal_at,
        merge_fanout: 0,
        ..IndexConfig::default()
    }
}

fn recall(index: &TieredIndex, queries: &[Vec<f32>], k: usize) -> f64 {
    let mut found = 0;
    for q in queries {
        let truth: HashSet<u64> = index
            .search_exact(q, k)
            .expect("exact")
            .iter()
            .map(|h| h.id)
            .collect();
        found += index
            .search(q, k)
            .expect("search")
            .iter()
            .filter(|h| truth.contains(&h.id))
            .count();
    }
    found as f64 / (queries.len() * k) as f64
}

fn fill(index: &TieredIndex, data: &[Vec<f32>]) {
    for (i, v) in data.iter().enumerate() {
        index.insert(i as u64, v).expect("insert");
    }
    index.wait_idle();
}

#[test]
#[ignore = "long recall measurement: cargo test --workspace -- --ignored"]
fn recall_on_random_data_across_segments() {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let data: Vec<Vec<f32>> = (0..20_000).map(|_| random_unit(&mut rng, DIM)).collect();
    // Uniform noise in 384 dimensions has no structure for the graph to follow: it needs a
    // much wider search than embeddings do (ef 64 gives ~0.78 here).
    let cfg = IndexConfig {
        ef_search: 256,
        overfetch: 4,
        ..small_cfg(4096)
    };
    let index = TieredIndex::new(cfg).expect("index");
    fill(&index, &data);
    let stats = index.stats();
    assert_eq!(stats.len, 20_000);
    assert_eq!(stats.indexed_segments, 4, "{stats:?}");
    assert_eq!(stats.hot, 20_000 - 4 * 4096);
    let queries: Vec<Vec<f32>> = (0..50).map(|_| random_unit(&mut rng, DIM)).collect();
    let r = recall(&index, &queries, 10);
    assert!(r >= 0.95, "recall@10 on random data {r}");
}

#[test]
#[ignore = "long recall measurement: cargo test --workspace -- --ignored"]
fn recall_on_clustered_data_with_merges() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let data = clustered(&mut rng, 20_000);
    let cfg = IndexConfig {
        merge_fanout: 2,
        max_segment_len: 8192,
        ..small_cfg(2048)
    };
    let index = TieredIndex::new(cfg).expect("index");
    fill(&index, &data);
    let stats = index.stats();
    assert_eq!(stats.len, 20_000);
    assert_eq!(stats.frozen_segments, 0);
    assert_eq!(
        stats.unindexed, 0,
        "every sealed entry is in a graph: {stats:?}"
    );
    assert_eq!(
        stats.segment_lens,
        vec![8192, 8192, 2048],
        "sealed blocks appended to the newest graph with room: {stats:?}"
    );
    let queries: Vec<Vec<f32>> = clustered(&mut rng, 50);
    let r = recall(&index, &queries, 10);
    assert!(r >= 0.95, "recall@10 on clustered data {r}");
}

#[test]
fn frozen_segments_are_searched_exactly_before_their_graph_exists() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let data: Vec<Vec<f32>> = (0..300).map(|_| random_unit(&mut rng, DIM)).collect();
    let index = TieredIndex::new(small_cfg(100)).expect("index");
    for (i, v) in data.iter().enumerate() {
        index.insert(i as u64, v).expect("insert");
        let hits = index.search(v, 1).expect("search");
        assert_eq!(hits[0].id, i as u64);
    }
}

#[test]
fn concurrent_inserts_and_searches() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let data: Arc<Vec<Vec<f32>>> =
        Arc::new((0..4000).map(|_| random_unit(&mut rng, DIM)).collect());
    let index = Arc::new(TieredIndex::new(small_cfg(500)).expect("index"));
    let writers: Vec<_> = (0..2)
        .map(|w| {
            let (index, data) = (Arc::clone(&index), Arc::clone(&data));
            std::thread::spawn(move || {
                for i in (w..data.len()).step_by(2) {
                    index.insert(i as u64, &data[i]).expect("insert");
                }
            })
        })
        .collect();
    let readers: Vec<_> = (0..2)
        .map(|r| {
            let (index, data) = (Arc::clone(&index), Arc::clone(&data));
            std::thread::spawn(move || {
                for i in 0..200 {
                    let q = &data[(i * 17 + r) % data.len()];
                    let hits = index.search(q, 5).expect("search");
                    assert!(hits.len() <= 5);
                    assert!(hits.windows(2).all(|w| w[0].score >= w[1].score));
                }
            })
        })
        .collect();
    for t in writers.into_iter().chain(readers) {
        t.join().expect("thread");
    }
    index.wait_idle();
    assert_eq!(index.stats().len, 4000);
    for (i, v) in data.iter().enumerate().step_by(97) {
        assert_eq!(index.search(v, 1).expect("search")[0].id, i as u64);
    }
}

/// Two writers insert while two readers search, with a seal every 64 inserts and blocks
/// appended to graphs under way: every acknowledged insert is visible to the next search,
/// exactly once, and nothing is lost once the builder is done.
#[test]
fn inserts_racing_searches_lose_nothing() {
    const N: usize = 3000;
    const D: usize = 32;
    let mut rng = ChaCha8Rng::seed_from_u64(21);
    let data: Arc<Vec<Vec<f32>>> = Arc::new((0..N).map(|_| random_unit(&mut rng, D)).collect());
    let cfg = IndexConfig {
        dim: D,
        merge_fanout: 2,
        max_segment_len: 1024,
        ..small_cfg(64)
    };
    let index = Arc::new(TieredIndex::new(cfg).expect("index"));
    // acked[w]: how many of writer w's inserts (ids w, w + 2, ...) have returned.
    let acked: Arc<[AtomicU64; 2]> = Arc::new([AtomicU64::new(0), AtomicU64::new(0)]);
    // Checks the readers made. Halfway through, each writer waits for one, so the readers run
    // while inserts are going on however the two cores are shared (on a loaded machine the
    // writers used to finish before a reader was scheduled at all).
    let checks = Arc::new(AtomicU64::new(0));
    let writers: Vec<_> = (0..2)
        .map(|w| {
            let (index, data, acked) = (Arc::clone(&index), Arc::clone(&data), Arc::clone(&acked));
            let checks = Arc::clone(&checks);
            std::thread::spawn(move || {
                for i in (w..N).step_by(2) {
                    if i / 2 == N / 4 {
                        let waited = std::time::Instant::now();
                        while checks.load(AtomicOrdering::Acquire) == 0
                            && waited.elapsed() < std::time::Duration::from_secs(60)
                        {
                            std::thread::yield_now();
                        }
                    }
                    index.insert(i as u64, &data[i]).expect("insert");
                    acked[w].fetch_add(1, AtomicOrdering::Release);
                }
            })
        })
        .collect();
    let readers: Vec<_> = (0..2u64)
        .map(|r| {
            let (index, data, acked) = (Arc::clone(&index), Arc::clone(&data), Arc::clone(&acked));
            let checks = Arc::clone(&checks);
            std::thread::spawn(move || {
                let mut rng = ChaCha8Rng::seed_from_u64(100 + r);
                let mut checked = 0;
                while acked
                    .iter()
                    .map(|a| a.load(AtomicOrdering::Acquire))
                    .sum::<u64>()
                    < N as u64
                {
                    let w = rng.random_range(0..2usize);
                    let done = acked[w].load(AtomicOrdering::Acquire);
                    if done == 0 {
                        continue;
                    }
                    let before: u64 = acked.iter().map(|a| a.load(AtomicOrdering::Acquire)).sum();
                    let id = w + 2 * rng.random_range(0..done as usize);
                    let hits = index.search_exact(&data[id], 2).expect("exact");
                    assert_eq!(hits[0].id, id as u64, "acknowledged insert {id} not found");
                    assert!(
                        hits.len() < 2 || hits[1].id != id as u64,
                        "{id} seen twice: {hits:?}"
                    );
                    let len = index.stats().len as u64;
                    assert!(
                        (before..=N as u64).contains(&len),
                        "len {len}, acknowledged {before}"
                    );
                    let ann = index.search(&data[id], 5).expect("search");
                    let ids: HashSet<u64> = ann.iter().map(|h| h.id).collect();
                    assert_eq!(ids.len(), ann.len(), "duplicate hits: {ann:?}");
                    assert!(ann.windows(2).all(|p| p[0].score >= p[1].score));
                    checked += 1;
                    checks.fetch_add(1, AtomicOrdering::Release);
                }
                checked
            })
        })
        .collect();
    for t in writers {
        t.join().expect("writer");
    }
    let checked: usize = readers.into_iter().map(|t| t.join().expect("reader")).sum();
    assert!(checked > 0, "the readers ran while inserts were going on");
    index.wait_idle();
    let stats = index.stats();
    assert_eq!(stats.len, N, "{stats:?}");
    assert_eq!(stats.unindexed, 0, "{stats:?}");
    let mut found = 0;
    for (i, v) in data.iter().enumerate() {
        assert_eq!(index.search_exact(v, 1).expect("exact")[0].id, i as u64);
        found += usize::from(index.search(v, 1).expect("search")[0].id == i as u64);
    }
    // Through the graphs each entry is its own nearest neighbour, up to HNSW's misses.
    assert!(
        found as f64 >= 0.99 * N as f64,
        "{found} of {N} found through the graphs"
    );
}

fn temp_dir(name: &str) -> PathBuf {
    static NEXT: AtomicU64 = AtomicU64::new(0);
    let dir = std::env::temp_dir().join(format!(
        "sega-index-{name}-{}-{}",
        std::process::id(),
        NEXT.fetch_add(1, AtomicOrdering::Relaxed)
    ));
    let _ = fs::remove_dir_all(&dir);
    dir
}

fn populated(n: usize, seal_at: usize) -> (TieredIndex, Vec<Vec<f32>>) {
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let data: Vec<Vec<f32>> = (0..n).map(|_| random_unit(&mut rng, DIM)).collect();
    let index = TieredIndex::new(small_cfg(seal_at)).expect("index");
    fill(&index, &data);
    (index, data)
}

#[test]
fn a_reloaded_graph_takes_appended_blocks() {
    let dir = temp_dir("append-after-load");
    let mut rng = ChaCha8Rng::seed_from_u64(17);
    let data: Vec<Vec<f32>> = (0..1500).map(|_| random_unit(&mut rng, DIM)).collect();
    let cfg = IndexConfig {
        merge_fanout: 2,
        max_segment_len: 2000,
        ..small_cfg(300)
    };
    let index = TieredIndex::new(cfg.clone()).expect("index");
    fill(&index, &data[..700]);
    index.dump(&dir).expect("dump");
    drop(index);
    let loaded = TieredIndex::load(&dir, cfg).expect("load");
    for (i, v) in data.iter().enumerate().skip(700) {
        loaded.insert(i as u64, v).expect("insert");
    }
    loaded.wait_idle();
    let stats = loaded.stats();
    assert_eq!(stats.segment_lens, vec![1500], "{stats:?}");
    assert_eq!((stats.hot, stats.unindexed), (0, 0), "{stats:?}");
    for (i, v) in data.iter().enumerate() {
        assert_eq!(loaded.search(v, 1).expect("search")[0].id, i as u64);
    }
    let _ = fs::remove_dir_all(&dir);
}

#[test]
fn search_params_trade_effort_per_query() {
    let (index, data) = populated(3000, 1000);
    let defaults = SearchParams::from(index.config());
    let wide = SearchParams {
        ef: 1000,
        overfetch: 100,
    };
    let q = &data[123];
    assert_eq!(
        index.search_with(q, 5, defaults).expect("search"),
        index.search(q, 5).expect("search")
    );
    // Graphs searched with ef ≥ their size (1000) visit every reachable row: exact.
    assert_eq!(
        index.search_with(q, 10, wide).expect("search"),
        index.search_exact(q, 10).expect("exact")
    );
}

#[test]
fn dump_and_load_round_trip() {
    let dir = temp_dir("roundtrip");
    let (index, data) = populated(2500, 1000);
    index.dump(&dir).expect("dump");
    let loaded = TieredIndex::load(&dir, index.config().clone()).expect("load");
    assert_eq!(loaded.stats(), index.stats());
    for v in data.iter().step_by(50) {
        assert_eq!(
            loaded.search(v, 5).expect("search"),
            index.search(v, 5).expect("search")
        );
    }
    let _ = fs::remove_dir_all(&dir);
}

#[test]
fn corrupt_graph_is_rebuilt_and_corrupt_vectors_are_refused() {
    let dir = temp_dir("corrupt");
    let (index, data) = populated(2500, 1000);
    index.dump(&dir).expect("dump");
    let graph = dir.join("segment-0.hnsw.graph");
    let mut bytes = fs::read(&graph).expect("graph file");
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0xff;
    fs::write(&graph, bytes).expect("corrupt graph");
    fs::remove_file(dir.join("segment-1.hnsw.data")).expect("remove graph data");

    let loaded = TieredIndex::load(&dir, index.config().clone()).expect("load");
    loaded.wait_idle();
    let stats = loaded.stats();
    assert_eq!(stats.indexed_segments, 2, "graphs rebuilt: {stats:?}");
    for (i, v) in data.iter().enumerate().step_by(50) {
        assert_eq!(loaded.search(v, 1).expect("search")[0].id, i as u64);
    }
    drop(loaded);

    let vectors = dir.join("segment-0.vec");
    let mut bytes = fs::read(&vectors).expect("vector file");
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0x01;
    fs::write(&vectors, &bytes).expect("corrupt vectors");
    let err = TieredIndex::load(&dir, index.config().clone())
        .err()
        .expect("a corrupt vector file is refused");
    assert_eq!(err.kind(), "corrupt", "{err}");
    fs::write(&vectors, &bytes[..bytes.len() - 3]).expect("truncate vectors");
    let err = TieredIndex::load(&dir, index.config().clone())
        .err()
        .expect("a truncated vector file is refused");
    assert_eq!(err.kind(), "corrupt", "{err}");
    let _ = fs::remove_dir_all(&dir);
}

#[test]
fn hybrid_scores_are_exact_for_any_lambda() {
    let mut rng = ChaCha8Rng::seed_from_u64(13);
    let layout = HybridLayout::new(DIM, 64, 0.6).expect("layout");
    let entries: Vec<(Vec<f32>, Vec<f32>)> = (0..3000)
        .map(|_| (random_unit(&mut rng, DIM), random_unit(&mut rng, 64)))
        .collect();
    let cfg = IndexConfig {
        dim: layout.dim(),
        ..small_cfg(1000)
    };
    let index = TieredIndex::new(cfg).expect("index");
    for (i, (t, v)) in entries.iter().enumerate() {
        let e = layout.entry(t, v).expect("entry");
        assert!((dot(&e, &e) - 1.0).abs() < 1e-5, "entries are unit vectors");
        index.insert(i as u64, &e).expect("insert");
    }
    index.wait_idle();
    // A query near entry 42, at several weights.
    let (qt, qv) = (&entries[42].0, &entries[42].1);
    for lambda in [0.0f32, 0.3, 0.6, 1.0] {
        let hits = index
            .search_hybrid(&layout, qt, qv, lambda, 5)
            .expect("hybrid search");
        let want =
            |i: usize| lambda * dot(qt, &entries[i].0) + (1.0 - lambda) * dot(qv, &entries[i].1);
        for h in &hits {
            assert!(
                (h.score - want(h.id as usize)).abs() < 1e-4,
                "exact score at λ {lambda}"
            );
            let e = layout
                .entry(&entries[h.id as usize].0, &entries[h.id as usize].1)
                .expect("entry");
            assert!((layout.score(&e, qt, qv, lambda) - h.score).abs() < 1e-4);
        }
        let mut truth: Vec<(f32, usize)> = (0..entries.len()).map(|i| (want(i), i)).collect();
        truth.sort_by(|a, b| b.0.total_cmp(&a.0));
        assert_eq!(hits[0].id, truth[0].1 as u64, "best hit at λ {lambda}");
    }
    assert!(HybridLayout::new(DIM, 64, 1.0).is_err());
}

#[test]
fn bad_inputs_are_errors() {
    let index = TieredIndex::new(small_cfg(10)).expect("index");
    assert_eq!(index.insert(1, &[1.0; 3]).unwrap_err().kind(), "dimension");
    assert_eq!(
        index.insert(1, &[0.0; DIM]).unwrap_err().kind(),
        "degenerate"
    );
    assert_eq!(
        index.search(&[f32::NAN; DIM], 3).unwrap_err().kind(),
        "degenerate"
    );
    assert!(index
        .search(&[1.0; DIM], 3)
        .expect("empty index")
        .is_empty());
    let bad = IndexConfig {
        max_connections: 300,
        ..small_cfg(10)
    };
    assert_eq!(
        TieredIndex::new(bad).err().map(|e| e.kind()),
        Some("config")
    );
}

#[test]
fn checksum_does_not_depend_on_how_bytes_are_split() {
    let bytes: Vec<u8> = (0..1000u32).map(|i| (i * 7 % 251) as u8).collect();
    let mut whole = Checksum::new();
    whole.update(&bytes);
    let mut parts = Checksum::new();
    for c in bytes.chunks(13) {
        parts.update(c);
    }
    assert_eq!(whole.finish(), parts.finish());
}

#[test]
fn wait_idle_returns_on_an_idle_index() {
    let index = TieredIndex::new(small_cfg(10)).expect("index");
    let deadline = Instant::now() + Duration::from_secs(5);
    index.wait_idle();
    assert!(Instant::now() < deadline);
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(16))]

    /// No insert is ever lost: each entry is its own best match, whichever segment it is in.
    #[test]
    fn every_insert_is_found(seed in any::<u64>(), n in 1usize..400, seal_at in 1usize..120) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let index = TieredIndex::new(IndexConfig { dim: 32, ..small_cfg(seal_at.max(1)) })
            .expect("index");
        let data: Vec<Vec<f32>> = (0..n).map(|_| random_unit(&mut rng, 32)).collect();
        for (i, v) in data.iter().enumerate() {
            index.insert(i as u64, v).expect("insert");
        }
        prop_assert_eq!(index.stats().len, n);
        for (i, v) in data.iter().enumerate() {
            let exact = index.search_exact(v, 1).expect("exact");
            prop_assert_eq!(exact[0].id, i as u64);
        }
        index.wait_idle();
        for (i, v) in data.iter().enumerate() {
            let hits = index.search(v, 1).expect("search");
            prop_assert_eq!(hits[0].id, i as u64);
        }
    }
}
