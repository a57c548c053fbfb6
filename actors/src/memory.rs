//! The memory room: the semantic and experiential tiers of TTME (paper §4.1), their encoders
//! and the indexes that retrieve from them. [`encoders`] holds φ (MiniLM through candle's BERT,
//! or a weight-free hashed n-gram fallback) and ψ (a weight-free screenshot descriptor, or a
//! CLIP/SigLIP vision tower for users with weights); [`index`] is the synchronous vector index
//! (a mutable hot segment searched exactly, sealed segments searched with HNSW, exact re-ranking
//! of the union). The Memory actor that owns them comes later and runs their work off the
//! executor.

pub mod encoders;
pub mod index;
