//! The background builder: graphs for sealed segments and the tiered merges, off the query path.

use std::sync::atomic::{AtomicU64, Ordering as AtomicOrdering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard, PoisonError, RwLock};

use hnsw_rs::prelude::{DistL2, Hnsw};
use tracing::{debug, info};

use super::segment::{Segment, SegmentData};
use super::IndexConfig;

/// hnsw_rs's `file_dump` only works for graphs built with 16 layers.
const MAX_LAYER: usize = 16;
/// Inserts between two checks of the shutdown flag while a graph builds.
const BUILD_CHUNK: usize = 1024;

pub(super) type Graph = Hnsw<'static, f32, DistL2>;

#[derive(Default)]
pub(super) struct Control {
    pub(super) wake: bool,
    pub(super) busy: bool,
    pub(super) shutdown: bool,
}

pub(super) struct Shared {
    pub(super) cfg: IndexConfig,
    pub(super) hot: RwLock<SegmentData>,
    pub(super) sealed: RwLock<Arc<Vec<Segment>>>,
    pub(super) next_seq: AtomicU64,
    pub(super) control: Mutex<Control>,
    pub(super) changed: Condvar,
}

pub(super) fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // The critical sections only flip flags or push/swap whole values: never half-updated.
    m.lock().unwrap_or_else(PoisonError::into_inner)
}

impl Shared {
    pub(super) fn snapshot(&self) -> Arc<Vec<Segment>> {
        self.sealed
            .read()
            .unwrap_or_else(PoisonError::into_inner)
            .clone()
    }

    fn shutting_down(&self) -> bool {
        lock(&self.control).shutdown
    }

    pub(super) fn wake(&self) {
        lock(&self.control).wake = true;
        self.changed.notify_all();
    }

    /// Replaces the segments `remove` by `add` (at the first one's place) in one swap.
    pub(super) fn replace(&self, remove: &[u64], add: Segment) {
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

pub(super) fn builder_loop(shared: Arc<Shared>) {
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
pub(super) fn build_graph(
    cfg: &IndexConfig,
    data: &SegmentData,
    cancel: &dyn Fn() -> bool,
) -> Option<Graph> {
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
