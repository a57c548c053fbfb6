//! Segment storage and the top-k accumulator shared by every search path.

use std::cmp::Ordering;
use std::collections::BinaryHeap;
use std::sync::Arc;

use hnsw_rs::prelude::{DistL2, Hnsw};

use super::Hit;

/// A segment's graph (hnsw_rs, L2 over unit vectors).
pub(super) type Graph = Hnsw<'static, f32, DistL2>;

/// Ids and their vectors, row-major.
#[derive(Clone, Default)]
pub(super) struct SegmentData {
    pub(super) ids: Vec<u64>,
    pub(super) vecs: Vec<f32>,
}

impl SegmentData {
    pub(super) fn len(&self) -> usize {
        self.ids.len()
    }

    pub(super) fn row(&self, dim: usize, i: usize) -> &[f32] {
        &self.vecs[i * dim..(i + 1) * dim]
    }
}

/// The rows of a sealed segment: sealed blocks in insertion order. Cloning copies only the
/// block pointers, so appending a block publishes a new segment without copying vectors.
#[derive(Clone, Default)]
pub(super) struct Rows {
    blocks: Vec<Arc<SegmentData>>,
    /// `ends[b]`: the row after block `b`'s last.
    ends: Vec<usize>,
}

impl Rows {
    pub(super) fn new(block: Arc<SegmentData>) -> Self {
        let mut rows = Rows::default();
        rows.push(block);
        rows
    }

    /// Appends `block` (an empty one adds nothing).
    pub(super) fn push(&mut self, block: Arc<SegmentData>) {
        if block.len() == 0 {
            return;
        }
        self.ends.push(self.len() + block.len());
        self.blocks.push(block);
    }

    pub(super) fn append(&mut self, other: &Rows) {
        other.blocks.iter().for_each(|b| self.push(Arc::clone(b)));
    }

    pub(super) fn len(&self) -> usize {
        self.ends.last().copied().unwrap_or(0)
    }

    pub(super) fn blocks(&self) -> &[Arc<SegmentData>] {
        &self.blocks
    }

    fn locate(&self, row: usize) -> (&SegmentData, usize) {
        let b = self.ends.partition_point(|&end| end <= row);
        let start = if b == 0 { 0 } else { self.ends[b - 1] };
        (&self.blocks[b], row - start)
    }

    pub(super) fn id(&self, row: usize) -> u64 {
        let (block, i) = self.locate(row);
        block.ids[i]
    }

    pub(super) fn row(&self, dim: usize, row: usize) -> &[f32] {
        let (block, i) = self.locate(row);
        block.row(dim, i)
    }

    /// Every row from `from` on, in order.
    pub(super) fn iter_from(&self, dim: usize, from: usize) -> impl Iterator<Item = (u64, &[f32])> {
        let mut start = 0;
        self.blocks.iter().flat_map(move |block| {
            let skip = from.saturating_sub(start).min(block.len());
            start += block.len();
            block.ids[skip..]
                .iter()
                .copied()
                .zip(block.vecs[skip * dim..].chunks_exact(dim))
        })
    }

    /// Scores rows `from..` exactly.
    pub(super) fn scan_from(
        &self,
        dim: usize,
        from: usize,
        score: &(dyn Fn(&[f32]) -> f32 + Sync),
        top: &mut TopK,
    ) {
        for (id, v) in self.iter_from(dim, from) {
            top.push(id, score(v));
        }
    }
}

/// A sealed segment. Rows `..in_graph` are in `graph` and found through it; the rest (all of
/// them while `graph` is `None`: a *frozen* segment) wait for the builder and are scanned
/// exactly. The graph may already hold a few rows past `in_graph` while the builder inserts;
/// searches ignore those until `in_graph` is published.
#[derive(Clone)]
pub(super) struct Segment {
    pub(super) seq: u64,
    pub(super) rows: Rows,
    pub(super) graph: Option<Arc<Graph>>,
    pub(super) in_graph: usize,
}

impl Segment {
    pub(super) fn frozen(seq: u64, rows: Rows) -> Self {
        Segment {
            seq,
            rows,
            graph: None,
            in_graph: 0,
        }
    }

    pub(super) fn len(&self) -> usize {
        self.rows.len()
    }

    /// Rows sealed here but not yet searchable through the graph.
    pub(super) fn unindexed(&self) -> usize {
        self.len() - self.in_graph
    }
}

/// Rows of the hot segment per chunk. An insert copies the chunk it lands in (at most this
/// many rows) into a new immutable chunk, so what searches read is never written again.
pub(super) const HOT_CHUNK: usize = 32;

/// Everything a search reads, published whole: a search sees each entry exactly once, in
/// the hot segment or in a sealed one, and holds no lock while it scans.
#[derive(Clone, Default)]
pub(super) struct View {
    /// The hot segment: chunks of at most [`HOT_CHUNK`] rows, scanned exactly.
    pub(super) hot: Rows,
    pub(super) sealed: Arc<Vec<Segment>>,
}

/// The hot segment as inserts build it: the full chunks (shared with the published view)
/// and the rows of the chunk being filled.
#[derive(Default)]
pub(super) struct HotWriter {
    pub(super) full: Rows,
    pub(super) open: SegmentData,
}

impl HotWriter {
    pub(super) fn new(hot: Rows) -> Self {
        HotWriter {
            full: hot,
            open: SegmentData::default(),
        }
    }

    /// Adds a row; returns the hot segment to publish: the full chunks and a copy of the
    /// open one.
    pub(super) fn push(&mut self, dim: usize, id: u64, unit: &[f32]) -> Rows {
        debug_assert_eq!(unit.len(), dim);
        self.open.ids.push(id);
        self.open.vecs.extend_from_slice(unit);
        let mut hot = self.full.clone();
        hot.push(Arc::new(self.open.clone()));
        if self.open.len() >= HOT_CHUNK {
            self.full = hot.clone();
            self.open = SegmentData::default();
        }
        hot
    }

    /// Empties it: its rows were sealed.
    pub(super) fn clear(&mut self) {
        *self = HotWriter::default();
    }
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
pub(super) struct TopK {
    k: usize,
    heap: BinaryHeap<Scored>,
}

impl TopK {
    pub(super) fn new(k: usize) -> Self {
        TopK {
            k,
            heap: BinaryHeap::with_capacity(k + 1),
        }
    }

    pub(super) fn push(&mut self, id: u64, score: f32) {
        if self.heap.len() < self.k {
            self.heap.push(Scored(score, id));
        } else if let Some(worst) = self.heap.peek() {
            if Scored(score, id) < *worst {
                self.heap.pop();
                self.heap.push(Scored(score, id));
            }
        }
    }

    /// Keeps the best `k` of both (ties broken by id, so the order of merging is irrelevant).
    pub(super) fn merge(&mut self, other: TopK) {
        for Scored(score, id) in other.heap {
            self.push(id, score);
        }
    }

    pub(super) fn into_hits(self) -> Vec<Hit> {
        // Ascending in `Scored`'s reversed order is best first.
        self.heap
            .into_sorted_vec()
            .into_iter()
            .map(|Scored(score, id)| Hit { id, score })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn block(ids: std::ops::Range<u64>) -> Arc<SegmentData> {
        Arc::new(SegmentData {
            vecs: ids.clone().flat_map(|i| [i as f32, -(i as f32)]).collect(),
            ids: ids.collect(),
        })
    }

    #[test]
    fn hot_writer_publishes_every_row_once_in_bounded_chunks() {
        let mut w = HotWriter::default();
        for i in 0..(3 * HOT_CHUNK as u64 + 5) {
            let hot = w.push(2, i, &[i as f32, -(i as f32)]);
            let ids: Vec<u64> = hot.iter_from(2, 0).map(|(id, _)| id).collect();
            assert_eq!(ids, (0..=i).collect::<Vec<_>>());
            assert!(hot.blocks().iter().all(|b| b.len() <= HOT_CHUNK));
            assert_eq!(hot.row(2, i as usize), &[i as f32, -(i as f32)]);
        }
        w.clear();
        assert_eq!(w.push(2, 99, &[1.0, 1.0]).len(), 1);
    }

    #[test]
    fn rows_address_rows_across_blocks() {
        let mut rows = Rows::new(block(0..3));
        rows.push(block(3..4));
        rows.push(block(4..9));
        assert_eq!(rows.len(), 9);
        for r in 0..9 {
            assert_eq!(rows.id(r), r as u64);
            assert_eq!(rows.row(2, r), &[r as f32, -(r as f32)]);
        }
        for from in 0..=9 {
            let ids: Vec<u64> = rows.iter_from(2, from).map(|(id, _)| id).collect();
            assert_eq!(ids, (from as u64..9).collect::<Vec<_>>(), "from {from}");
        }
    }
}
