//! The tiered vector index behind the semantic and experiential memories.
//!
//! Entries (an id and a fixed-dimension `f32` vector, L2-normalised on insert) live in
//! segments. Inserts append to a small mutable *hot* segment that queries scan exactly; when it
//! reaches [`IndexConfig::seal_at`] entries it is *sealed* into a read-only block, still
//! scanned exactly, that a background thread (module `builder`) appends to the newest HNSW
//! graph (hnsw_rs) with room, up to [`IndexConfig::max_segment_len`], so a query visits few
//! graphs and every entry is inserted into a graph once. A query asks every graph for
//! `k * overfetch` candidates, scans the rows no graph answers for yet, and re-ranks the union
//! exactly against the stored vectors.
//!
//! Searches never wait for an insert, a seal or a build: everything they read (the hot
//! segment as immutable chunks of at most 32 rows, and the sealed segment list) is one
//! published `View`, replaced whole by each insert and each builder step under a lock held
//! only to copy or swap the pointer. An insert copies the chunk it lands in; sealing moves
//! the hot chunks into a frozen segment in the same publication, so every search sees each
//! entry exactly once. Writers (inserts and the builder's publications) serialise on a mutex
//! of their own that searches never take.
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

mod builder;
mod hybrid;
mod persist;
mod segment;
#[cfg(test)]
mod tests;

use std::io;
use std::path::PathBuf;
use std::sync::atomic::AtomicU64;
use std::sync::{Arc, Condvar, Mutex, PoisonError, RwLock};
use std::thread::JoinHandle;

use serde::{Deserialize, Serialize};
use thiserror::Error;
use tracing::warn;

use self::builder::{build_graph, builder_loop, lock, Control, Shared};

/// The threads that search a query's graphs side by side: a pool of its own, so a query never
/// queues behind graph building (hnsw_rs inserts on rayon's global pool).
fn search_pool() -> &'static rayon::ThreadPool {
    static POOL: std::sync::OnceLock<rayon::ThreadPool> = std::sync::OnceLock::new();
    POOL.get_or_init(|| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(std::thread::available_parallelism().map_or(2, |n| n.get().min(8)))
            .thread_name(|i| format!("memory-search-{i}"))
            .build()
            .expect("a thread pool for memory searches")
    })
}
pub use self::hybrid::HybridLayout;
use self::segment::{HotWriter, Rows, Segment, SegmentData, TopK, View};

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
    /// Merging switch, kept under its old name: from 2 up, each sealed block is appended to
    /// the newest graph segment with room (inserted into its graph, never rebuilt); below 2,
    /// every sealed block keeps a graph of its own.
    pub merge_fanout: usize,
    /// No merge produces a segment longer than this; bulk loads cut segments at this length.
    pub max_segment_len: usize,
    /// Bulk loads build graphs with hnsw_rs's parallel insert (rayon, every core) instead of
    /// one thread. The background builder always uses its one thread.
    pub parallel_build: bool,
    /// The background builder thread's nice value (Linux; 0 leaves it as is). Positive values
    /// let queries win a contended core, but on a machine kept busy by other work a high
    /// value starves the builder, and the rows it has not indexed are scanned exactly.
    pub builder_nice: i32,
}

impl Default for IndexConfig {
    fn default() -> Self {
        IndexConfig {
            dim: 384,
            // Small enough that scanning the hot segment costs less than one graph search.
            seal_at: 1_024,
            max_connections: 16,
            ef_construction: 100,
            ef_search: 64,
            overfetch: 2,
            merge_fanout: 4,
            max_segment_len: 262_144,
            parallel_build: false,
            builder_nice: 0,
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
        if !(0..=19).contains(&self.builder_nice) {
            return fail("builder_nice must be in 0..=19");
        }
        if self.max_segment_len < self.seal_at {
            return fail("max_segment_len must be at least seal_at");
        }
        Ok(())
    }
}

/// Per-query search effort; [`IndexConfig`] gives the defaults.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SearchParams {
    /// HNSW `ef` (raised to the candidate count when smaller).
    pub ef: usize,
    /// Each graph returns `k * overfetch` candidates for exact re-ranking.
    pub overfetch: usize,
}

impl From<&IndexConfig> for SearchParams {
    fn from(cfg: &IndexConfig) -> Self {
        SearchParams {
            ef: cfg.ef_search,
            overfetch: cfg.overfetch,
        }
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
    /// Sealed entries not yet searchable through a graph (scanned exactly), hot ones excluded.
    pub unindexed: usize,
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
        let pending = segments.iter().any(|s| s.unindexed() > 0);
        let mut hot_rows = Rows::default();
        hot_rows.push(Arc::new(hot));
        let view = View {
            hot: hot_rows.clone(),
            sealed: Arc::new(segments),
        };
        let shared = Arc::new(Shared {
            cfg,
            view: RwLock::new(Arc::new(view)),
            writer: Mutex::new(HotWriter::new(hot_rows)),
            next_seq: AtomicU64::new(next_seq),
            control: Mutex::new(Control::default()),
            changed: Condvar::new(),
            graph_writes: Mutex::new(()),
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
        if self.shared.insert_hot(id, &unit) {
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
            let rows = Rows::new(Arc::new(SegmentData {
                ids: cids.to_vec(),
                vecs: cvecs.to_vec(),
            }));
            let graph = build_graph(&self.shared.cfg, &rows);
            let seg = Segment {
                seq: self.shared.next_seq(),
                in_graph: rows.len(),
                rows,
                graph: Some(Arc::new(graph)),
            };
            self.shared.update(|segments| segments.push(seg));
        }
        Ok(())
    }

    /// The `k` entries with the highest dot product with `query` (normalised), best first.
    pub fn search(&self, query: &[f32], k: usize) -> Result<Vec<Hit>, IndexError> {
        const OP: &str = "searching the memory index";
        self.check_dim(OP, query)?;
        let q = normalized(query).ok_or(IndexError::Degenerate { op: OP })?;
        Ok(self.search_scored(&q, k, self.default_params(), &|v| dot(&q, v)))
    }

    /// [`search`](Self::search) with its effort chosen per query (`ef`, overfetch).
    pub fn search_with(
        &self,
        query: &[f32],
        k: usize,
        params: SearchParams,
    ) -> Result<Vec<Hit>, IndexError> {
        const OP: &str = "searching the memory index";
        self.check_dim(OP, query)?;
        let q = normalized(query).ok_or(IndexError::Degenerate { op: OP })?;
        Ok(self.search_scored(&q, k, params, &|v| dot(&q, v)))
    }

    fn default_params(&self) -> SearchParams {
        SearchParams::from(&self.shared.cfg)
    }

    /// The exact re-rank path: candidates are drawn by `query`'s direction (graphs) and by
    /// scanning the hot and frozen segments, then every candidate is scored with
    /// `score(stored_vector)`; the `k` best by that score are returned. Exact for the scanned
    /// segments; for graph segments it finds what `query` ranks within `k * overfetch`.
    pub fn search_rerank(
        &self,
        query: &[f32],
        k: usize,
        score: &(dyn Fn(&[f32]) -> f32 + Sync),
    ) -> Result<Vec<Hit>, IndexError> {
        const OP: &str = "searching the memory index";
        self.check_dim(OP, query)?;
        let q = normalized(query).ok_or(IndexError::Degenerate { op: OP })?;
        Ok(self.search_scored(&q, k, self.default_params(), score))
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

    fn search_scored(
        &self,
        q: &[f32],
        k: usize,
        params: SearchParams,
        score: &(dyn Fn(&[f32]) -> f32 + Sync),
    ) -> Vec<Hit> {
        let cfg = &self.shared.cfg;
        let mut top = TopK::new(k);
        if k == 0 {
            return Vec::new();
        }
        let view = self.shared.view();
        view.hot.scan_from(cfg.dim, 0, score, &mut top);
        let fetch = k.saturating_mul(params.overfetch.max(1));
        let ef = params.ef.max(fetch);
        let one = |seg: &Segment| {
            let mut part = TopK::new(k);
            if let (Some(graph), true) = (&seg.graph, seg.in_graph > 0) {
                for n in graph.search(q, fetch, ef) {
                    let row = n.get_origin_id();
                    // Rows past `in_graph` are being inserted and are scanned below instead.
                    if row < seg.in_graph {
                        part.push(seg.rows.id(row), score(seg.rows.row(cfg.dim, row)));
                    }
                }
            }
            seg.rows.scan_from(cfg.dim, seg.in_graph, score, &mut part);
            part
        };
        let graphs = view.sealed.iter().filter(|s| s.graph.is_some()).count();
        if graphs >= 2 {
            // Each graph is an independent search: at 1M entries (four graphs) they are the
            // query's whole cost, so they run side by side on the search pool.
            use rayon::prelude::*;
            let parts: Vec<TopK> =
                search_pool().install(|| view.sealed.par_iter().map(&one).collect());
            for p in parts {
                top.merge(p);
            }
        } else {
            for seg in view.sealed.iter() {
                top.merge(one(seg));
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
        let view = self.shared.view();
        view.hot.scan_from(dim, 0, &|v| dot(&q, v), &mut top);
        for seg in view.sealed.iter() {
            seg.rows.scan_from(dim, 0, &|v| dot(&q, v), &mut top);
        }
        Ok(top.into_hits())
    }

    /// Where the entries are now.
    pub fn stats(&self) -> IndexStats {
        let view = self.shared.view();
        let (hot, snapshot) = (view.hot.len(), &view.sealed);
        let segment_lens: Vec<usize> = snapshot.iter().map(Segment::len).collect();
        let indexed = snapshot.iter().filter(|s| s.graph.is_some()).count();
        IndexStats {
            len: hot + segment_lens.iter().sum::<usize>(),
            hot,
            frozen_segments: snapshot.len() - indexed,
            unindexed: snapshot.iter().map(Segment::unindexed).sum(),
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
