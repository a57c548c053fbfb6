//! Inference: the policies that choose actions ([`policy`]: the named scripted policies, the
//! oracle and the uniform random floor) and the batching Inference actor that hosts them
//! ([`actor`], [`batcher`]). [`model`] is the candle Qwen2.5-VL.

pub mod actor;
pub mod batcher;
pub mod engine;
pub mod factory;
pub mod model;
pub mod model_policy;
pub mod openai;
pub mod policy;
pub mod remote;
pub mod sessions;
