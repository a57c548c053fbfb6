//! Inference: the policies that choose actions ([`policy`]: the named scripted policies, the
//! oracle and the uniform random floor) and the batching Inference actor that hosts them
//! ([`actor`], [`batcher`]). The candle model arrives with its own issue.

pub mod actor;
pub mod batcher;
pub mod policy;
