//! Segment storage and the top-k accumulator shared by every search path.

use std::cmp::Ordering;
use std::collections::BinaryHeap;
use std::sync::Arc;

use super::builder::Graph;
use super::Hit;

/// Ids and their vectors, row-major.
#[derive(Default)]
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

    pub(super) fn scan(&self, dim: usize, score: &dyn Fn(&[f32]) -> f32, top: &mut TopK) {
        for (id, v) in self.ids.iter().zip(self.vecs.chunks_exact(dim)) {
            top.push(*id, score(v));
        }
    }
}

/// A sealed segment; `graph` is `None` while it is frozen (waiting for its build).
#[derive(Clone)]
pub(super) struct Segment {
    pub(super) seq: u64,
    pub(super) data: Arc<SegmentData>,
    pub(super) graph: Option<Arc<Graph>>,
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

    pub(super) fn into_hits(self) -> Vec<Hit> {
        // Ascending in `Scored`'s reversed order is best first.
        self.heap
            .into_sorted_vec()
            .into_iter()
            .map(|Scored(score, id)| Hit { id, score })
            .collect()
    }
}
