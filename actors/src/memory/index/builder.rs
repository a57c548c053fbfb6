//! The background builder: it gives sealed segments their graphs, off the query path.
//!
//! Merging is incremental. A sealed block is *absorbed* into the newest graph segment that
//! still has room (up to [`IndexConfig::max_segment_len`]) and the builder inserts its rows
//! into that graph, [`BUILD_CHUNK`] at a time, publishing after each chunk how many rows the
//! graph now answers for. Every entry is thus inserted into a graph once, instead of once per
//! merge tier when merges rebuild graphs from scratch; this is what lets the builder keep up
//! with a steady insert rate on a small machine. Rows not yet in a graph are scanned exactly.
//!
//! The builder inserts on one thread, never with hnsw_rs's parallel insert, so on a 2-core
//! machine queries keep a core; [`IndexConfig::builder_nice`] can lower its priority further.

use std::sync::atomic::{AtomicU64, Ordering as AtomicOrdering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard, PoisonError, RwLock};
use std::time::Instant;

use hnsw_rs::prelude::DistL2;
use tracing::{debug, warn};

use super::segment::{Graph, HotWriter, Rows, Segment, View};
use super::IndexConfig;

/// hnsw_rs's `file_dump` only works for graphs built with 16 layers.
const MAX_LAYER: usize = 16;
/// Rows inserted into a graph between two publications (and two checks of the shutdown flag).
const BUILD_CHUNK: usize = 256;

#[derive(Default)]
pub(super) struct Control {
    pub(super) wake: bool,
    pub(super) busy: bool,
    pub(super) shutdown: bool,
}

pub(super) struct Shared {
    pub(super) cfg: IndexConfig,
    /// What searches read. The lock is held only to copy or to swap the pointer, never
    /// while scanning or building, so a search does not wait for an insert or the builder.
    pub(super) view: RwLock<Arc<View>>,
    /// Serialises publications (inserts, seals, the builder's edits) and holds the hot
    /// segment being filled.
    pub(super) writer: Mutex<HotWriter>,
    pub(super) next_seq: AtomicU64,
    pub(super) control: Mutex<Control>,
    pub(super) changed: Condvar,
    /// Held by the builder while it changes a graph, and by `dump` so that every graph it
    /// writes holds exactly the rows its segment says.
    pub(super) graph_writes: Mutex<()>,
}

pub(super) fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // The critical sections only flip flags or push/swap whole values: never half-updated.
    m.lock().unwrap_or_else(PoisonError::into_inner)
}

impl Shared {
    /// The published view, taken without waiting on any scan or build.
    pub(super) fn view(&self) -> Arc<View> {
        Arc::clone(&self.view.read().unwrap_or_else(PoisonError::into_inner))
    }

    pub(super) fn snapshot(&self) -> Arc<Vec<Segment>> {
        Arc::clone(&self.view().sealed)
    }

    /// Publishes `next`; the caller holds `writer`, so no other publication is lost.
    fn publish(&self, _writer: &MutexGuard<'_, HotWriter>, next: View) {
        *self.view.write().unwrap_or_else(PoisonError::into_inner) = Arc::new(next);
    }

    /// Adds a row to the hot segment and publishes it; a hot segment that reaches
    /// `seal_at` is published as a frozen segment in the same view, so every search sees
    /// the row exactly once. Returns whether it sealed.
    pub(super) fn insert_hot(&self, id: u64, unit: &[f32]) -> bool {
        let mut writer = lock(&self.writer);
        let hot = writer.push(self.cfg.dim, id, unit);
        let mut next = (*self.view()).clone();
        let sealed = hot.len() >= self.cfg.seal_at;
        if sealed {
            writer.clear();
            let mut segments = (*next.sealed).clone();
            segments.push(Segment::frozen(self.next_seq(), hot));
            next = View {
                hot: Rows::default(),
                sealed: Arc::new(segments),
            };
        } else {
            next.hot = hot;
        }
        self.publish(&writer, next);
        sealed
    }

    fn shutting_down(&self) -> bool {
        lock(&self.control).shutdown
    }

    pub(super) fn wake(&self) {
        lock(&self.control).wake = true;
        self.changed.notify_all();
    }

    pub(super) fn next_seq(&self) -> u64 {
        self.next_seq.fetch_add(1, AtomicOrdering::Relaxed)
    }

    /// Applies `edit` to a copy of the segment list and publishes it in one swap.
    pub(super) fn update(&self, edit: impl FnOnce(&mut Vec<Segment>)) {
        let writer = lock(&self.writer);
        let mut next = (*self.view()).clone();
        let mut segments = (*next.sealed).clone();
        edit(&mut segments);
        next.sealed = Arc::new(segments);
        self.publish(&writer, next);
    }

    /// Absorbs a frozen segment into a graph segment with room, or gives it a graph of its
    /// own, then fills graphs chunk by chunk, until there is nothing left to do.
    fn run_pending(&self) {
        while !self.shutting_down() {
            let snapshot = self.snapshot();
            if let Some(frozen) = snapshot.iter().find(|s| s.graph.is_none()) {
                let target = absorb_target(&self.cfg, &snapshot, frozen).map(|s| s.seq);
                let graph = target
                    .is_none()
                    .then(|| Arc::new(new_graph(&self.cfg, frozen.len())));
                self.update(|segments| match target {
                    Some(target) => {
                        segments.retain(|s| s.seq != frozen.seq);
                        if let Some(t) = segments.iter_mut().find(|s| s.seq == target) {
                            t.rows.append(&frozen.rows);
                        }
                    }
                    None => {
                        if let Some(s) = segments.iter_mut().find(|s| s.seq == frozen.seq) {
                            s.graph = graph;
                        }
                    }
                });
                continue;
            }
            if let Some(seg) = snapshot.iter().find(|s| s.unindexed() > 0) {
                self.insert_chunk(seg);
                continue;
            }
            return;
        }
    }

    /// Inserts the next [`BUILD_CHUNK`] rows of `seg` into its graph and publishes them.
    fn insert_chunk(&self, seg: &Segment) {
        let Some(graph) = &seg.graph else { return };
        let _writing = lock(&self.graph_writes);
        let started = Instant::now();
        let end = (seg.in_graph + BUILD_CHUNK).min(seg.len());
        // One thread, at low priority: a parallel insert would take every core from queries.
        insert_rows(&self.cfg, graph, &seg.rows, seg.in_graph..end, false);
        self.update(|segments| {
            if let Some(s) = segments.iter_mut().find(|s| s.seq == seg.seq) {
                s.in_graph = s.in_graph.max(end);
            }
        });
        debug!(
            segment = seg.seq,
            in_graph = end,
            len = seg.len(),
            ms = started.elapsed().as_secs_f64() * 1e3,
            "index: rows inserted into a segment graph"
        );
    }
}

/// The graph segment `frozen` is appended to: the newest one with room for it, when merging
/// is on (`merge_fanout >= 2`).
fn absorb_target<'a>(
    cfg: &IndexConfig,
    segments: &'a [Segment],
    frozen: &Segment,
) -> Option<&'a Segment> {
    if cfg.merge_fanout < 2 {
        return None;
    }
    segments
        .iter()
        .filter(|s| s.graph.is_some() && s.len() + frozen.len() <= cfg.max_segment_len)
        .max_by_key(|s| s.seq)
}

pub(super) fn builder_loop(shared: Arc<Shared>) {
    if shared.cfg.builder_nice > 0 {
        lower_priority(shared.cfg.builder_nice);
    }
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

#[cfg(target_os = "linux")]
fn lower_priority(nice: i32) {
    // SAFETY: gettid and setpriority only read their arguments; on Linux a nice value set
    // for a thread id applies to that thread alone.
    let rc = unsafe {
        let tid = libc::gettid();
        libc::setpriority(libc::PRIO_PROCESS, tid as libc::id_t, nice)
    };
    if rc != 0 {
        warn!(
            error = %std::io::Error::last_os_error(),
            "index: could not lower the builder thread's priority"
        );
    }
}

#[cfg(not(target_os = "linux"))]
fn lower_priority(_nice: i32) {}

/// An empty graph sized for `hint` rows (an allocation hint only).
pub(super) fn new_graph(cfg: &IndexConfig, hint: usize) -> Graph {
    let hint = if cfg.merge_fanout < 2 {
        hint
    } else {
        cfg.max_segment_len
    };
    Graph::new(
        cfg.max_connections,
        hint.max(1),
        MAX_LAYER,
        cfg.ef_construction,
        DistL2,
    )
}

/// Inserts `rows` of `data` into `graph`, with the row numbers as graph ids; `parallel` uses
/// hnsw_rs's rayon insert on every core.
fn insert_rows(
    cfg: &IndexConfig,
    graph: &Graph,
    data: &Rows,
    rows: std::ops::Range<usize>,
    parallel: bool,
) {
    if parallel {
        let batch: Vec<(&[f32], usize)> = rows.map(|i| (data.row(cfg.dim, i), i)).collect();
        graph.parallel_insert_slice(&batch);
    } else {
        for i in rows {
            graph.insert_slice((data.row(cfg.dim, i), i));
        }
    }
}

/// A complete graph of `data`, built on the calling thread (for bulk loads).
pub(super) fn build_graph(cfg: &IndexConfig, data: &Rows) -> Graph {
    let mut graph = new_graph(cfg, data.len());
    insert_rows(cfg, &graph, data, 0..data.len(), cfg.parallel_build);
    graph.set_searching_mode(true);
    graph
}
