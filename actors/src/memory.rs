//! Memory: the test-time memory extension (TTME, paper §4.1). Instructions and queries are
//! embedded by φ and screenshots by ψ ([`encoders`]); the tiers, their indexes and the Memory
//! actor build on those vectors.

pub mod encoders;
