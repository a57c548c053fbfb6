//! The tiered vector index behind the semantic and experiential memories.
//!
//! Entries (an id and a fixed-dimension `f32` vector, L2-normalised on insert) live in
//! segments. Inserts append to a small mutable *hot* segment that queries scan exactly; when it
//! reaches [`IndexConfig::seal_at`] entries it is *sealed*: it becomes a read-only *frozen*
//! segment, still scanned exactly, and a background thread builds an HNSW graph (hnsw_rs) for
//! it and swaps the indexed segment in. The same thread merges small indexed segments into
//! bigger ones (tiers of [`IndexConfig::merge_fanout`], up to [`IndexConfig::max_segment_len`]),
//! so a query visits few graphs. A query asks every graph for `k * overfetch` candidates, scans
//! the hot and frozen segments, and re-ranks the union exactly against the stored vectors.
//!
//! Searches never wait for a build: the segment list is an `Arc<Vec<_>>` swapped under a lock
//! held only for the swap, and the hot segment's lock is held only to append or to scan it.
//!
//! The graphs use hnsw_rs's `DistL2`: on unit vectors `|a − b|² = 2 − 2·a·b`, so the L2 order
//! is the dot-product order, and unlike `DistDot` it never asserts on a self-dot just above 1.
//! Scores returned are exact dot products (cosine similarities), never graph distances.
//!
//! Hybrid retrieval (paper eq. for `S^exp`): see [`HybridLayout`].
//!
//! Persistence: [`TieredIndex::dump`] writes one checksummed vector file per segment, the
//! hnsw_rs graph dumps and a JSON manifest; [`TieredIndex::load`] refuses corrupt vector files
//! (the data would be lost) and rebuilds any graph that is missing or corrupt, in the
//! background, with a `tracing::warn!`.

use std::cmp::Ordering;
use std::collections::BinaryHeap;
use std::fs;
use std::io::{self, BufWriter, Write};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering as AtomicOrdering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard, PoisonError, RwLock};
use std::thread::JoinHandle;

use hnsw_rs::prelude::{AnnT, DistL2, Hnsw, HnswIo};
use serde::{Deserialize, Serialize};
use thiserror::Error;
use tracing::{debug, info, warn};

/// hnsw_rs's `file_dump` only works for graphs built with 16 layers.
const MAX_LAYER: usize = 16;
/// Inserts between two checks of the shutdown flag while a graph builds.
const BUILD_CHUNK: usize = 1024;
const VECTOR_MAGIC: &[u8; 8] = b"SEGAVEC1";
const VECTOR_VERSION: u32 = 1;
const VECTOR_HEADER_LEN: usize = 8 + 4 + 4 + 8;
const MANIFEST: &str = "index.json";
const MANIFEST_VERSION: u32 = 1;

type Graph = Hnsw<'static, f32, DistL2>;

/// A failed index operation.
#[derive(Debug, Error)]
pub enum IndexError {
    #[error("invalid index configuration: {0}")]
    Config(String),
    #[error("{op}: expected a {expected}-dimensional vector, got {got}")]
    Dimension {
        op: &'static str,
        expected: usize,
        got: usize,
    },
    #[error("{op}: the vector has a zero or non-finite norm")]
    Degenerate { op: &'static str },
    #[error("{op} {path}: {source}")]
    Io {
        op: &'static str,
        path: PathBuf,
        source: io::Error,
    },
    #[error("loading {path}: {detail}")]
    Corrupt { path: PathBuf, detail: String },
}

impl IndexError {
    /// A low-cardinality label for metrics.
    pub fn kind(&self) -> &'static str {
        match self {
            IndexError::Config(_) => "config",
            IndexError::Dimension { .. } => "dimension",
            IndexError::Degenerate { .. } => "degenerate",
            IndexError::Io { .. } => "io",
            IndexError::Corrupt { .. } => "corrupt",
        }
    }
}

/// How the index segments and searches.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IndexConfig {
    /// Vector dimension (384 for MiniLM).
    pub dim: usize,
    /// Entries in the hot segment before it is sealed and indexed.
    pub seal_at: usize,
    /// HNSW `M`: neighbours kept per node and layer (at most 255).
    pub max_connections: usize,
    /// HNSW `ef_construction`.
    pub ef_construction: usize,
    /// HNSW `ef` at query time (raised to the candidate count when smaller).
    pub ef_search: usize,
    /// Each graph returns `k * overfetch` candidates for exact re-ranking.
    pub overfetch: usize,
    /// Indexed segments of one size tier merged together; below 2, no merging.
    pub merge_fanout: usize,
    /// No merge produces a segment longer than this.
    pub max_segment_len: usize,
    /// Build graphs with hnsw_rs's parallel insert (rayon, every core) instead of one thread.
    pub parallel_build: bool,
}

impl Default for IndexConfig {
    fn default() -> Self {
        IndexConfig {
            dim: 384,
            seal_at: 16_384,
            max_connections: 16,
            ef_construction: 100,
            ef_search: 64,
            overfetch: 2,
            merge_fanout: 4,
            max_segment_len: 262_144,
            parallel_build: false,
        }
    }
}

impl IndexConfig {
    /// Checks the values that would make the index misbehave.
    pub fn validate(&self) -> Result<(), IndexError> {
        let fail = |m: &str| Err(IndexError::Config(m.to_string()));
        if self.dim == 0 {
            return fail("dim must be positive");
        }
        if self.seal_at == 0 {
            return fail("seal_at must be positive");
        }
        if !(2..=255).contains(&self.max_connections) {
            return fail("max_connections must be in 2..=255");
        }
        if self.ef_construction == 0 || self.ef_search == 0 || self.overfetch == 0 {
            return fail("ef_construction, ef_search and overfetch must be positive");
        }
        if self.max_segment_len < self.seal_at {
            return fail("max_segment_len must be at least seal_at");
        }
        Ok(())
    }
}

/// One search result: the entry's id and its exact score.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Hit {
    pub id: u64,
    pub score: f32,
}

/// Where the entries are, for tests, metrics and logs.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct IndexStats {
    /// All entries.
    pub len: usize,
    /// Entries in the hot segment.
    pub hot: usize,
    /// Sealed segments still waiting for their graph (scanned exactly).
    pub frozen_segments: usize,
    /// Sealed segments with a graph.
    pub indexed_segments: usize,
    /// Length of every sealed segment, in search order.
    pub segment_lens: Vec<usize>,
}

/// The dot product, written so the compiler vectorises it (8 independent accumulators).
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    let ca = a.chunks_exact(8);
    let cb = b.chunks_exact(8);
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    let mut acc = [0f32; 8];
    for (x, y) in ca.zip(cb) {
        for ((a, x), y) in acc.iter_mut().zip(x).zip(y) {
            *a += x * y;
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// `v / |v|`, or `None` for a zero or non-finite norm.
fn normalized(v: &[f32]) -> Option<Vec<f32>> {
    let norm = dot(v, v).sqrt();
    if !norm.is_finite() || norm == 0.0 {
        return None;
    }
    Some(v.iter().map(|x| x / norm).collect())
}

/// Ids and their vectors, row-major.
#[derive(Default)]
struct SegmentData {
    ids: Vec<u64>,
    vecs: Vec<f32>,
}

impl SegmentData {
    fn len(&self) -> usize {
        self.ids.len()
    }

    fn row(&self, dim: usize, i: usize) -> &[f32] {
        &self.vecs[i * dim..(i + 1) * dim]
    }

    fn scan(&self, dim: usize, score: &dyn Fn(&[f32]) -> f32, top: &mut TopK) {
        for (id, v) in self.ids.iter().zip(self.vecs.chunks_exact(dim)) {
            top.push(*id, score(v));
        }
    }
}

/// A sealed segment; `graph` is `None` while it is frozen (waiting for its build).
#[derive(Clone)]
struct Segment {
    seq: u64,
    data: Arc<SegmentData>,
    graph: Option<Arc<Graph>>,
}

#[derive(Clone, Copy, PartialEq)]
struct Scored(f32, u64);

impl Eq for Scored {}

impl PartialOrd for Scored {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}

impl Ord for Scored {
    // Reversed so the heap's top is the worst hit kept; ties keep the smaller id.
    fn cmp(&self, other: &Self) -> Ordering {
        other.0.total_cmp(&self.0).then(self.1.cmp(&other.1))
    }
}

/// The best `k` hits seen so far.
struct TopK {
    k: usize,
    heap: BinaryHeap<Scored>,
}

impl TopK {
    fn new(k: usize) -> Self {
        TopK {
            k,
            heap: BinaryHeap::with_capacity(k + 1),
        }
    }

    fn push(&mut self, id: u64, score: f32) {
        if self.heap.len() < self.k {
            self.heap.push(Scored(score, id));
        } else if let Some(worst) = self.heap.peek() {
            if Scored(score, id) < *worst {
                self.heap.pop();
                self.heap.push(Scored(score, id));
            }
        }
    }

    fn into_hits(self) -> Vec<Hit> {
        // Ascending in `Scored`'s reversed order is best first.
        self.heap
            .into_sorted_vec()
            .into_iter()
            .map(|Scored(score, id)| Hit { id, score })
            .collect()
    }
}

#[derive(Default)]
struct Control {
    wake: bool,
    busy: bool,
    shutdown: bool,
}

struct Shared {
    cfg: IndexConfig,
    hot: RwLock<SegmentData>,
    sealed: RwLock<Arc<Vec<Segment>>>,
    next_seq: AtomicU64,
    control: Mutex<Control>,
    changed: Condvar,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // The critical sections only flip flags or push/swap whole values: never half-updated.
    m.lock().unwrap_or_else(PoisonError::into_inner)
}

impl Shared {
    fn snapshot(&self) -> Arc<Vec<Segment>> {
        self.sealed
            .read()
            .unwrap_or_else(PoisonError::into_inner)
            .clone()
    }

    fn shutting_down(&self) -> bool {
        lock(&self.control).shutdown
    }

    fn wake(&self) {
        lock(&self.control).wake = true;
        self.changed.notify_all();
    }

    /// Replaces the segments `remove` by `add` (at the first one's place) in one swap.
    fn replace(&self, remove: &[u64], add: Segment) {
        let mut sealed = self.sealed.write().unwrap_or_else(PoisonError::into_inner);
        let mut next = Vec::with_capacity(sealed.len() + 1);
        let mut add = Some(add);
        for s in sealed.iter() {
            if remove.contains(&s.seq) {
                if let Some(a) = add.take() {
                    next.push(a);
                }
            } else {
                next.push(s.clone());
            }
        }
        if let Some(a) = add {
            next.push(a);
        }
        *sealed = Arc::new(next);
    }

    /// Builds graphs for frozen segments, then merges, until there is nothing left to do.
    fn run_pending(&self) {
        while !self.shutting_down() {
            let snapshot = self.snapshot();
            if let Some(seg) = snapshot.iter().find(|s| s.graph.is_none()) {
                let started = std::time::Instant::now();
                let Some(graph) = build_graph(&self.cfg, &seg.data, &|| self.shutting_down())
                else {
                    return;
                };
                debug!(
                    segment = seg.seq,
                    len = seg.data.len(),
                    secs = started.elapsed().as_secs_f64(),
                    "index: segment graph built"
                );
                let indexed = Segment {
                    graph: Some(Arc::new(graph)),
                    ..seg.clone()
                };
                self.replace(&[seg.seq], indexed);
                continue;
            }
            if let Some(group) = merge_group(&self.cfg, &snapshot) {
                let started = std::time::Instant::now();
                let data = Arc::new(concat(&group));
                let Some(graph) = build_graph(&self.cfg, &data, &|| self.shutting_down()) else {
                    return;
                };
                let seqs: Vec<u64> = group.iter().map(|s| s.seq).collect();
                info!(
                    segments = seqs.len(),
                    len = data.len(),
                    secs = started.elapsed().as_secs_f64(),
                    "index: segments merged"
                );
                let merged = Segment {
                    seq: self.next_seq.fetch_add(1, AtomicOrdering::Relaxed),
                    data,
                    graph: Some(Arc::new(graph)),
                };
                self.replace(&seqs, merged);
                continue;
            }
            return;
        }
    }
}

fn builder_loop(shared: Arc<Shared>) {
    loop {
        {
            let mut c = lock(&shared.control);
            while !c.wake && !c.shutdown {
                c = shared
                    .changed
                    .wait(c)
                    .unwrap_or_else(PoisonError::into_inner);
            }
            if c.shutdown {
                return;
            }
            c.wake = false;
            c.busy = true;
        }
        shared.run_pending();
        lock(&shared.control).busy = false;
        shared.changed.notify_all();
    }
}

/// Builds the HNSW graph of `data` (data ids are row numbers); `None` when cancelled.
fn build_graph(cfg: &IndexConfig, data: &SegmentData, cancel: &dyn Fn() -> bool) -> Option<Graph> {
    let n = data.len();
    let mut graph = Graph::new(
        cfg.max_connections,
        n.max(1),
        MAX_LAYER,
        cfg.ef_construction,
        DistL2,
    );
    let mut start = 0;
    while start < n {
        if cancel() {
            return None;
        }
        let end = (start + BUILD_CHUNK).min(n);
        if cfg.parallel_build {
            let batch: Vec<(&[f32], usize)> =
                (start..end).map(|i| (data.row(cfg.dim, i), i)).collect();
            graph.parallel_insert_slice(&batch);
        } else {
            for i in start..end {
                graph.insert_slice((data.row(cfg.dim, i), i));
            }
        }
        start = end;
    }
    graph.set_searching_mode(true);
    Some(graph)
}

/// Size tier of a segment: 0 up to `seal_at`, then one more per factor `fanout`.
fn tier(cfg: &IndexConfig, len: usize) -> u32 {
    let mut cap = cfg.seal_at;
    let mut t = 0;
    while len > cap {
        cap = cap.saturating_mul(cfg.merge_fanout);
        t += 1;
    }
    t
}

/// The `fanout` smallest indexed segments of the lowest tier that has that many, if their
/// merge stays within `max_segment_len`.
fn merge_group(cfg: &IndexConfig, segments: &[Segment]) -> Option<Vec<Segment>> {
    if cfg.merge_fanout < 2 {
        return None;
    }
    let mut by_tier: Vec<(u32, Segment)> = segments
        .iter()
        .filter(|s| s.graph.is_some())
        .map(|s| (tier(cfg, s.data.len()), s.clone()))
        .collect();
    by_tier.sort_by_key(|(t, s)| (*t, s.data.len()));
    by_tier
        .chunk_by(|a, b| a.0 == b.0)
        .filter(|g| g.len() >= cfg.merge_fanout)
        .map(|g| {
            g[..cfg.merge_fanout]
                .iter()
                .map(|(_, s)| s.clone())
                .collect::<Vec<_>>()
        })
        .find(|g| g.iter().map(|s| s.data.len()).sum::<usize>() <= cfg.max_segment_len)
}

fn concat(group: &[Segment]) -> SegmentData {
    let mut out = SegmentData::default();
    for s in group {
        out.ids.extend_from_slice(&s.data.ids);
        out.vecs.extend_from_slice(&s.data.vecs);
    }
    out
}

/// The tiered index: many threads may insert and search through `&self`.
pub struct TieredIndex {
    shared: Arc<Shared>,
    worker: Option<JoinHandle<()>>,
}

impl TieredIndex {
    /// An empty index with its background builder thread.
    pub fn new(cfg: IndexConfig) -> Result<Self, IndexError> {
        Self::with_segments(cfg, SegmentData::default(), Vec::new())
    }

    fn with_segments(
        cfg: IndexConfig,
        hot: SegmentData,
        segments: Vec<Segment>,
    ) -> Result<Self, IndexError> {
        cfg.validate()?;
        let next_seq = segments.iter().map(|s| s.seq + 1).max().unwrap_or(0);
        let pending = segments.iter().any(|s| s.graph.is_none());
        let shared = Arc::new(Shared {
            cfg,
            hot: RwLock::new(hot),
            sealed: RwLock::new(Arc::new(segments)),
            next_seq: AtomicU64::new(next_seq),
            control: Mutex::new(Control::default()),
            changed: Condvar::new(),
        });
        let for_worker = Arc::clone(&shared);
        let worker = std::thread::Builder::new()
            .name("memory-index-builder".into())
            .spawn(move || builder_loop(for_worker))
            .map_err(|source| IndexError::Io {
                op: "starting the index builder thread",
                path: PathBuf::new(),
                source,
            })?;
        if pending {
            shared.wake();
        }
        Ok(TieredIndex {
            shared,
            worker: Some(worker),
        })
    }

    /// The configuration it was built with.
    pub fn config(&self) -> &IndexConfig {
        &self.shared.cfg
    }

    fn check_dim(&self, op: &'static str, v: &[f32]) -> Result<(), IndexError> {
        let expected = self.shared.cfg.dim;
        if v.len() != expected {
            return Err(IndexError::Dimension {
                op,
                expected,
                got: v.len(),
            });
        }
        Ok(())
    }

    /// Adds an entry (its vector normalised). Ids are the caller's: a repeated id is a second
    /// entry. Returns at once; a full hot segment is handed to the builder thread.
    pub fn insert(&self, id: u64, vector: &[f32]) -> Result<(), IndexError> {
        const OP: &str = "inserting into the memory index";
        self.check_dim(OP, vector)?;
        let unit = normalized(vector).ok_or(IndexError::Degenerate { op: OP })?;
        let sealed = {
            let mut hot = self
                .shared
                .hot
                .write()
                .unwrap_or_else(PoisonError::into_inner);
            hot.ids.push(id);
            hot.vecs.extend_from_slice(&unit);
            if hot.len() >= self.shared.cfg.seal_at {
                // Still under the hot lock, so no search sees the entries in neither place.
                let data = Arc::new(std::mem::take(&mut *hot));
                let seq = self.shared.next_seq.fetch_add(1, AtomicOrdering::Relaxed);
                let mut sealed = self
                    .shared
                    .sealed
                    .write()
                    .unwrap_or_else(PoisonError::into_inner);
                let mut next = (**sealed).clone();
                next.push(Segment {
                    seq,
                    data,
                    graph: None,
                });
                *sealed = Arc::new(next);
                true
            } else {
                false
            }
        };
        if sealed {
            self.shared.wake();
        }
        Ok(())
    }

    /// Adds many entries at once as indexed segments of at most `max_segment_len`, building
    /// their graphs on the calling thread (blocking; searches go on meanwhile). For initial
    /// loads; `vectors` is row-major, `ids.len()` rows.
    pub fn bulk_insert(&self, ids: &[u64], vectors: &[f32]) -> Result<(), IndexError> {
        const OP: &str = "bulk-inserting into the memory index";
        let dim = self.shared.cfg.dim;
        if vectors.len() != ids.len() * dim {
            return Err(IndexError::Dimension {
                op: OP,
                expected: ids.len() * dim,
                got: vectors.len(),
            });
        }
        let mut units = Vec::with_capacity(vectors.len());
        for row in vectors.chunks_exact(dim) {
            units.extend(normalized(row).ok_or(IndexError::Degenerate { op: OP })?);
        }
        let per = self.shared.cfg.max_segment_len;
        for (cids, cvecs) in ids.chunks(per).zip(units.chunks(per * dim)) {
            let data = Arc::new(SegmentData {
                ids: cids.to_vec(),
                vecs: cvecs.to_vec(),
            });
            let graph = build_graph(&self.shared.cfg, &data, &|| false)
                .expect("an uncancellable build always finishes");
            let seq = self.shared.next_seq.fetch_add(1, AtomicOrdering::Relaxed);
            let seg = Segment {
                seq,
                data,
                graph: Some(Arc::new(graph)),
            };
            self.shared.replace(&[], seg);
        }
        Ok(())
    }

    /// The `k` entries with the highest dot product with `query` (normalised), best first.
    pub fn search(&self, query: &[f32], k: usize) -> Result<Vec<Hit>, IndexError> {
        const OP: &str = "searching the memory index";
        self.check_dim(OP, query)?;
        let q = normalized(query).ok_or(IndexError::Degenerate { op: OP })?;
        Ok(self.search_scored(&q, k, &|v| dot(&q, v)))
    }

    /// The exact re-rank path: candidates are drawn by `query`'s direction (graphs) and by
    /// scanning the hot and frozen segments, then every candidate is scored with
    /// `score(stored_vector)`; the `k` best by that score are returned. Exact for the scanned
    /// segments; for graph segments it finds what `query` ranks within `k * overfetch`.
    pub fn search_rerank(
        &self,
        query: &[f32],
        k: usize,
        score: &dyn Fn(&[f32]) -> f32,
    ) -> Result<Vec<Hit>, IndexError> {
        const OP: &str = "searching the memory index";
        self.check_dim(OP, query)?;
        let q = normalized(query).ok_or(IndexError::Degenerate { op: OP })?;
        Ok(self.search_scored(&q, k, score))
    }

    /// Hybrid top-`k` for a query text vector, image vector and weight `lambda` (which may
    /// differ from the layout's): exact hybrid scores, see [`HybridLayout`].
    pub fn search_hybrid(
        &self,
        layout: &HybridLayout,
        q_text: &[f32],
        q_image: &[f32],
        lambda: f32,
        k: usize,
    ) -> Result<Vec<Hit>, IndexError> {
        let q = layout.query(q_text, q_image, lambda)?;
        self.search_rerank(&q, k, &|stored| dot(&q, stored))
    }

    fn search_scored(&self, q: &[f32], k: usize, score: &dyn Fn(&[f32]) -> f32) -> Vec<Hit> {
        let cfg = &self.shared.cfg;
        let mut top = TopK::new(k);
        if k == 0 {
            return Vec::new();
        }
        let snapshot = {
            // The hot lock is taken first, as `insert` does, so a segment being sealed is
            // seen exactly once: in the hot segment or in the snapshot.
            let hot = self
                .shared
                .hot
                .read()
                .unwrap_or_else(PoisonError::into_inner);
            let snapshot = self.shared.snapshot();
            hot.scan(cfg.dim, score, &mut top);
            snapshot
        };
        let fetch = k.saturating_mul(cfg.overfetch);
        let ef = cfg.ef_search.max(fetch);
        for seg in snapshot.iter() {
            match &seg.graph {
                None => seg.data.scan(cfg.dim, score, &mut top),
                Some(graph) => {
                    for n in graph.search(q, fetch, ef) {
                        let row = n.get_origin_id();
                        if row < seg.data.len() {
                            top.push(seg.data.ids[row], score(seg.data.row(cfg.dim, row)));
                        }
                    }
                }
            }
        }
        top.into_hits()
    }

    /// The exact top-`k` by scanning everything (the baseline the graphs are measured with).
    pub fn search_exact(&self, query: &[f32], k: usize) -> Result<Vec<Hit>, IndexError> {
        const OP: &str = "searching the memory index exactly";
        self.check_dim(OP, query)?;
        let q = normalized(query).ok_or(IndexError::Degenerate { op: OP })?;
        let dim = self.shared.cfg.dim;
        let mut top = TopK::new(k);
        let snapshot = {
            let hot = self
                .shared
                .hot
                .read()
                .unwrap_or_else(PoisonError::into_inner);
            hot.scan(dim, &|v| dot(&q, v), &mut top);
            self.shared.snapshot()
        };
        for seg in snapshot.iter() {
            seg.data.scan(dim, &|v| dot(&q, v), &mut top);
        }
        Ok(top.into_hits())
    }

    /// Where the entries are now.
    pub fn stats(&self) -> IndexStats {
        let hot = self
            .shared
            .hot
            .read()
            .unwrap_or_else(PoisonError::into_inner)
            .len();
        let snapshot = self.shared.snapshot();
        let segment_lens: Vec<usize> = snapshot.iter().map(|s| s.data.len()).collect();
        let indexed = snapshot.iter().filter(|s| s.graph.is_some()).count();
        IndexStats {
            len: hot + segment_lens.iter().sum::<usize>(),
            hot,
            frozen_segments: snapshot.len() - indexed,
            indexed_segments: indexed,
            segment_lens,
        }
    }

    /// Blocks until the builder thread has built and merged everything pending.
    pub fn wait_idle(&self) {
        let mut c = lock(&self.shared.control);
        while (c.wake || c.busy) && !c.shutdown {
            c = self
                .shared
                .changed
                .wait(c)
                .unwrap_or_else(PoisonError::into_inner);
        }
    }

    /// Writes the index to `dir`: `index.json`, one `segment-<n>.vec` per sealed segment (and
    /// `hot.vec`), and `segment-<n>.hnsw.{graph,data}` for every graph built so far.
    pub fn dump(&self, dir: &Path) -> Result<(), IndexError> {
        let io = |op: &'static str, path: &Path| {
            let path = path.to_path_buf();
            move |source| IndexError::Io { op, path, source }
        };
        fs::create_dir_all(dir).map_err(io("creating the index directory", dir))?;
        let dim = self.shared.cfg.dim;
        let (hot, snapshot) = {
            let hot = self
                .shared
                .hot
                .read()
                .unwrap_or_else(PoisonError::into_inner);
            let copy = SegmentData {
                ids: hot.ids.clone(),
                vecs: hot.vecs.clone(),
            };
            (copy, self.shared.snapshot())
        };
        let mut manifest = Manifest {
            version: MANIFEST_VERSION,
            dim,
            hot: "hot.vec".into(),
            segments: Vec::new(),
        };
        write_vectors(&dir.join(&manifest.hot), dim, &hot)?;
        for seg in snapshot.iter() {
            let vectors = format!("segment-{}.vec", seg.seq);
            write_vectors(&dir.join(&vectors), dim, &seg.data)?;
            let graph = match &seg.graph {
                None => None,
                Some(g) => {
                    let basename =
                        g.file_dump(dir, &format!("segment-{}", seg.seq))
                            .map_err(|e| IndexError::Io {
                                op: "dumping a segment graph",
                                path: dir.join(format!("segment-{}.hnsw.graph", seg.seq)),
                                source: io::Error::other(format!("{e:#}")),
                            })?;
                    let checksum = graph_checksum(dir, &basename)?;
                    Some(GraphEntry { basename, checksum })
                }
            };
            manifest.segments.push(SegmentEntry {
                seq: seg.seq,
                vectors,
                graph,
            });
        }
        let path = dir.join(MANIFEST);
        let tmp = dir.join(format!("{MANIFEST}.tmp"));
        let json = serde_json::to_vec_pretty(&manifest).map_err(|e| IndexError::Io {
            op: "encoding the index manifest",
            path: path.clone(),
            source: io::Error::other(e),
        })?;
        fs::write(&tmp, json).map_err(io("writing the index manifest", &tmp))?;
        fs::rename(&tmp, &path).map_err(io("writing the index manifest", &path))?;
        Ok(())
    }

    /// Reads an index written by [`dump`](Self::dump). A missing or corrupt vector file is an
    /// error; a missing or corrupt graph is rebuilt in the background (with a warning) and its
    /// segment is scanned exactly until then.
    pub fn load(dir: &Path, cfg: IndexConfig) -> Result<Self, IndexError> {
        cfg.validate()?;
        let path = dir.join(MANIFEST);
        let bytes = fs::read(&path).map_err(|source| IndexError::Io {
            op: "reading the index manifest",
            path: path.clone(),
            source,
        })?;
        let manifest: Manifest =
            serde_json::from_slice(&bytes).map_err(|e| IndexError::Corrupt {
                path: path.clone(),
                detail: e.to_string(),
            })?;
        if manifest.version != MANIFEST_VERSION || manifest.dim != cfg.dim {
            return Err(IndexError::Corrupt {
                path,
                detail: format!(
                    "manifest version {} dim {}, expected version {MANIFEST_VERSION} dim {}",
                    manifest.version, manifest.dim, cfg.dim
                ),
            });
        }
        let hot = read_vectors(&dir.join(&manifest.hot), cfg.dim)?;
        let mut segments = Vec::with_capacity(manifest.segments.len());
        for entry in &manifest.segments {
            let data = Arc::new(read_vectors(&dir.join(&entry.vectors), cfg.dim)?);
            let graph = match &entry.graph {
                None => {
                    warn!(
                        segment = entry.seq,
                        "index load: no graph was dumped for this segment; rebuilding it in the background"
                    );
                    None
                }
                Some(g) => match load_graph(dir, g, data.len()) {
                    Ok(graph) => Some(Arc::new(graph)),
                    Err(reason) => {
                        warn!(
                            segment = entry.seq,
                            graph = %dir.join(format!("{}.hnsw.graph", g.basename)).display(),
                            %reason,
                            "index load: segment graph unusable; rebuilding it in the background"
                        );
                        None
                    }
                },
            };
            segments.push(Segment {
                seq: entry.seq,
                data,
                graph,
            });
        }
        Self::with_segments(cfg, hot, segments)
    }
}

impl Drop for TieredIndex {
    fn drop(&mut self) {
        lock(&self.shared.control).shutdown = true;
        self.shared.changed.notify_all();
        if let Some(w) = self.worker.take() {
            if w.join().is_err() {
                warn!("index: the builder thread panicked");
            }
        }
    }
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Manifest {
    version: u32,
    dim: usize,
    hot: String,
    segments: Vec<SegmentEntry>,
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct SegmentEntry {
    seq: u64,
    vectors: String,
    graph: Option<GraphEntry>,
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct GraphEntry {
    basename: String,
    checksum: u64,
}

/// A fast non-cryptographic checksum (FNV-style over 64-bit words) to detect corruption.
struct Checksum {
    h: u64,
    buf: [u8; 8],
    n: usize,
}

impl Checksum {
    const PRIME: u64 = 0x0000_0100_0000_01b3;

    fn new() -> Self {
        Checksum {
            h: 0xcbf2_9ce4_8422_2325,
            buf: [0; 8],
            n: 0,
        }
    }

    fn word(&mut self, w: u64) {
        self.h = (self.h ^ w).wrapping_mul(Self::PRIME);
        self.h ^= self.h >> 29;
    }

    fn update(&mut self, mut bytes: &[u8]) {
        while self.n > 0 && !bytes.is_empty() {
            self.buf[self.n] = bytes[0];
            self.n = (self.n + 1) % 8;
            bytes = &bytes[1..];
            if self.n == 0 {
                self.word(u64::from_le_bytes(self.buf));
            }
        }
        let words = bytes.chunks_exact(8);
        let rest = words.remainder();
        for w in words {
            self.word(u64::from_le_bytes(w.try_into().expect("chunks of 8")));
        }
        for b in rest {
            self.buf[self.n] = *b;
            self.n += 1;
        }
    }

    fn finish(mut self) -> u64 {
        let n = self.n as u64;
        if self.n > 0 {
            self.buf[self.n..].fill(0);
            self.word(u64::from_le_bytes(self.buf));
        }
        self.word(n);
        self.h
    }
}

/// `MAGIC | version u32 | dim u32 | count u64 | ids u64 x count | f32 x count*dim | checksum`,
/// little-endian, written to a temporary file then renamed.
fn write_vectors(path: &Path, dim: usize, data: &SegmentData) -> Result<(), IndexError> {
    let err = |source| IndexError::Io {
        op: "writing index vectors",
        path: path.to_path_buf(),
        source,
    };
    let tmp = path.with_extension("vec.tmp");
    let file = fs::File::create(&tmp).map_err(err)?;
    let mut out = BufWriter::new(file);
    let mut sum = Checksum::new();
    let mut put = |bytes: &[u8]| -> io::Result<()> {
        sum.update(bytes);
        out.write_all(bytes)
    };
    put(VECTOR_MAGIC).map_err(err)?;
    put(&VECTOR_VERSION.to_le_bytes()).map_err(err)?;
    put(&(dim as u32).to_le_bytes()).map_err(err)?;
    put(&(data.len() as u64).to_le_bytes()).map_err(err)?;
    let mut buf = Vec::with_capacity(1 << 16);
    for chunk in data.ids.chunks(8192) {
        buf.clear();
        chunk.iter().for_each(|id| buf.extend(id.to_le_bytes()));
        put(&buf).map_err(err)?;
    }
    for chunk in data.vecs.chunks(16384) {
        buf.clear();
        chunk.iter().for_each(|x| buf.extend(x.to_le_bytes()));
        put(&buf).map_err(err)?;
    }
    let sum = sum.finish();
    out.write_all(&sum.to_le_bytes()).map_err(err)?;
    let file = out.into_inner().map_err(|e| err(e.into_error()))?;
    file.sync_all().map_err(err)?;
    fs::rename(&tmp, path).map_err(err)?;
    Ok(())
}

fn read_vectors(path: &Path, dim: usize) -> Result<SegmentData, IndexError> {
    let bytes = fs::read(path).map_err(|source| IndexError::Io {
        op: "reading index vectors",
        path: path.to_path_buf(),
        source,
    })?;
    let corrupt = |detail: String| IndexError::Corrupt {
        path: path.to_path_buf(),
        detail,
    };
    if bytes.len() < VECTOR_HEADER_LEN + 8 || &bytes[..8] != VECTOR_MAGIC {
        return Err(corrupt("not an index vector file".into()));
    }
    let u32_at = |o: usize| u32::from_le_bytes(bytes[o..o + 4].try_into().expect("4 bytes"));
    let u64_at = |o: usize| u64::from_le_bytes(bytes[o..o + 8].try_into().expect("8 bytes"));
    let (version, file_dim, count) = (u32_at(8), u32_at(12) as usize, u64_at(16) as usize);
    if version != VECTOR_VERSION || file_dim != dim {
        return Err(corrupt(format!(
            "version {version} dim {file_dim}, expected version {VECTOR_VERSION} dim {dim}"
        )));
    }
    let body = count
        .checked_mul(8 + 4 * dim)
        .and_then(|b| b.checked_add(VECTOR_HEADER_LEN + 8));
    if body != Some(bytes.len()) {
        return Err(corrupt(format!(
            "{} bytes for {count} vectors of dim {dim}",
            bytes.len()
        )));
    }
    let end = bytes.len() - 8;
    let mut sum = Checksum::new();
    sum.update(&bytes[..end]);
    if sum.finish() != u64_at(end) {
        return Err(corrupt("checksum mismatch".into()));
    }
    let ids_end = VECTOR_HEADER_LEN + 8 * count;
    let ids = bytes[VECTOR_HEADER_LEN..ids_end]
        .chunks_exact(8)
        .map(|b| u64::from_le_bytes(b.try_into().expect("8 bytes")))
        .collect();
    let vecs = bytes[ids_end..end]
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes(b.try_into().expect("4 bytes")))
        .collect();
    Ok(SegmentData { ids, vecs })
}

fn graph_files(dir: &Path, basename: &str) -> [PathBuf; 2] {
    [
        dir.join(format!("{basename}.hnsw.graph")),
        dir.join(format!("{basename}.hnsw.data")),
    ]
}

fn graph_checksum(dir: &Path, basename: &str) -> Result<u64, IndexError> {
    let mut sum = Checksum::new();
    for path in graph_files(dir, basename) {
        let bytes = fs::read(&path).map_err(|source| IndexError::Io {
            op: "reading a segment graph",
            path: path.clone(),
            source,
        })?;
        sum.update(&(bytes.len() as u64).to_le_bytes());
        sum.update(&bytes);
    }
    Ok(sum.finish())
}

fn load_graph(dir: &Path, entry: &GraphEntry, len: usize) -> Result<Graph, String> {
    let sum = graph_checksum(dir, &entry.basename).map_err(|e| e.to_string())?;
    if sum != entry.checksum {
        return Err("checksum mismatch".into());
    }
    let dir = dir.to_path_buf();
    let basename = entry.basename.clone();
    // hnsw_rs may panic on inputs it does not expect; a panic here only costs a rebuild.
    let loaded = catch_unwind(AssertUnwindSafe(move || {
        // A reloaded graph borrows its loader; the loader is small and lives as long as the
        // graph, so it is leaked (once per loaded segment).
        let loader: &'static mut HnswIo = Box::leak(Box::new(HnswIo::new(&dir, &basename)));
        loader.load_hnsw::<f32, DistL2>()
    }))
    .map_err(|_| "hnsw_rs panicked while loading it".to_string())?
    .map_err(|e| format!("{e:#}"))?;
    if loaded.get_nb_point() != len {
        return Err(format!(
            "{} points in the graph, {len} in the segment",
            loaded.get_nb_point()
        ));
    }
    let mut graph = loaded;
    graph.set_searching_mode(true);
    Ok(graph)
}

/// One vector per entry for hybrid text+image retrieval (the paper's `S^exp`).
///
/// An entry with text vector `t` and image vector `v` is stored as
/// `e = [√λ₀·t̂ ; √(1−λ₀)·v̂]`, a unit vector (so the index's normalisation leaves it as is).
/// For a query `(q_t, q_v)` at the layout's own `λ₀`, the query vector built the same way
/// gives `q·e = λ₀·(q̂_t·t̂) + (1−λ₀)·(q̂_v·v̂)`: the hybrid score, exactly, from one index.
/// For another `λ`, [`HybridLayout::query`] scales the halves by `λ/√λ₀` and
/// `(1−λ)/√(1−λ₀)`, so `q·e = λ·(q̂_t·t̂) + (1−λ)·(q̂_v·v̂)` still holds exactly; the graphs
/// are searched in that direction and [`TieredIndex::search_hybrid`] re-ranks the candidates
/// with the exact score.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct HybridLayout {
    pub text_dim: usize,
    pub image_dim: usize,
    /// `λ₀`, in (0, 1): the weight entries are stored with.
    pub lambda: f32,
}

impl HybridLayout {
    pub fn new(text_dim: usize, image_dim: usize, lambda: f32) -> Result<Self, IndexError> {
        if !(lambda > 0.0 && lambda < 1.0) || text_dim == 0 || image_dim == 0 {
            return Err(IndexError::Config(format!(
                "a hybrid layout needs positive dims and λ in (0, 1), got {text_dim}+{image_dim}, λ {lambda}"
            )));
        }
        Ok(HybridLayout {
            text_dim,
            image_dim,
            lambda,
        })
    }

    /// The index dimension: `text_dim + image_dim`.
    pub fn dim(&self) -> usize {
        self.text_dim + self.image_dim
    }

    fn check(&self, op: &'static str, text: &[f32], image: &[f32]) -> Result<(), IndexError> {
        for (v, expected) in [(text, self.text_dim), (image, self.image_dim)] {
            if v.len() != expected {
                return Err(IndexError::Dimension {
                    op,
                    expected,
                    got: v.len(),
                });
            }
        }
        Ok(())
    }

    /// The stored vector of an entry; both halves must be non-zero.
    pub fn entry(&self, text: &[f32], image: &[f32]) -> Result<Vec<f32>, IndexError> {
        const OP: &str = "building a hybrid entry";
        self.check(OP, text, image)?;
        let t = normalized(text).ok_or(IndexError::Degenerate { op: OP })?;
        let v = normalized(image).ok_or(IndexError::Degenerate { op: OP })?;
        Ok(self.weighted(&t, &v, self.lambda.sqrt(), (1.0 - self.lambda).sqrt()))
    }

    /// The query vector whose dot product with an entry is the hybrid score at `lambda`. A
    /// zero half is allowed (its term is then zero).
    pub fn query(&self, text: &[f32], image: &[f32], lambda: f32) -> Result<Vec<f32>, IndexError> {
        const OP: &str = "building a hybrid query";
        self.check(OP, text, image)?;
        if !(0.0..=1.0).contains(&lambda) {
            return Err(IndexError::Config(format!(
                "{OP}: λ must be in [0, 1], got {lambda}"
            )));
        }
        let unit = |v: &[f32]| normalized(v).unwrap_or_else(|| vec![0.0; v.len()]);
        let a = lambda / self.lambda.sqrt();
        let b = (1.0 - lambda) / (1.0 - self.lambda).sqrt();
        let q = self.weighted(&unit(text), &unit(image), a, b);
        if dot(&q, &q) == 0.0 {
            return Err(IndexError::Degenerate { op: OP });
        }
        Ok(q)
    }

    /// The hybrid score `λ·(q̂_t·t̂) + (1−λ)·(q̂_v·v̂)` computed from a stored entry's halves.
    pub fn score(&self, entry: &[f32], text: &[f32], image: &[f32], lambda: f32) -> f32 {
        let (et, ev) = entry.split_at(self.text_dim);
        let unit = |v: &[f32]| normalized(v).unwrap_or_else(|| vec![0.0; v.len()]);
        lambda * dot(&unit(text), et) / self.lambda.sqrt()
            + (1.0 - lambda) * dot(&unit(image), ev) / (1.0 - self.lambda).sqrt()
    }

    fn weighted(&self, t: &[f32], v: &[f32], a: f32, b: f32) -> Vec<f32> {
        t.iter()
            .map(|x| a * x)
            .chain(v.iter().map(|x| b * x))
            .collect()
    }
}

#[cfg(test)]
mod tests {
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
        assert!(
            stats.segment_lens.iter().filter(|l| **l == 8192).count() == 2,
            "merged into two 8192-entry segments: {stats:?}"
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
            let want = |i: usize| {
                lambda * dot(qt, &entries[i].0) + (1.0 - lambda) * dot(qv, &entries[i].1)
            };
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
}
