//! The memory room: TTME's three tiers (paper §4.1), their encoders, indexes and the Memory
//! actor.
//!
//! - [`episodic`] — the sliding window C^epi of the running episode (kept by its worker).
//! - [`semantic`] — rules ⟨φ(Q_hist), d⟩, top-K by cosine → C^sem.
//! - [`experiential`] — experiences ⟨τ, g(τ), φ(instruction), ψ(screens)⟩, top-K by the hybrid
//!   score λ·cos(φ(Q), k_intent) + (1−λ)·cos(ψ(o_t), k_task) under a retrieval strategy → C^exp.
//! - [`encoders`] — φ (MiniLM through candle's BERT, or a weight-free hashed n-gram fallback)
//!   and ψ (a weight-free screenshot descriptor, or a CLIP/SigLIP vision tower).
//! - [`index`] — the tiered vector index (hot exact segment, sealed HNSW segments, exact
//!   re-ranking); [`store`] — the durable logs; [`bank`]: all of it as one object over a
//!   directory; [`actor`] — the Memory actor that owns a bank and runs its work off the executor.

pub mod actor;
pub mod bank;
pub mod encoders;
pub mod episodic;
pub mod experiential;
pub mod index;
pub mod semantic;
pub mod store;

use serde::{Deserialize, Serialize};

/// One retrieved memory: what the prompt shows and why it was chosen.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Retrieved {
    pub id: u64,
    /// S^sem or S^exp.
    pub score: f32,
    /// The rule text d, or the reflective summary g(τ).
    pub text: String,
    /// For experiences: whether the episode succeeded.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub success: Option<bool>,
}

/// The texts of retrieved memories, in their order (what a prompt shows of them).
pub fn texts(retrieved: &[Retrieved]) -> Vec<String> {
    retrieved.iter().map(|r| r.text.clone()).collect()
}

/// C^sem and C^exp for one step.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct MemoryContext {
    pub semantic: Vec<Retrieved>,
    pub experiential: Vec<Retrieved>,
}

/// Everything TTME gives the policy at one step: C^epi from the worker's window, C^sem and
/// C^exp from the Memory actor. The prompt is assembled from it (see `crate::prompt`).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct StepContext {
    pub episodic: Vec<episodic::Transition>,
    pub memory: MemoryContext,
}
