//! The memory room: the semantic and experiential tiers of TTME (paper §4.1) and the indexes
//! that retrieve from them. [`index`] is the synchronous vector index (a mutable hot segment
//! searched exactly, sealed segments searched with HNSW, exact re-ranking of the union); the
//! Memory actor that owns it comes later and runs its builds off the executor.

pub mod index;
