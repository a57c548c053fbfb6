//! Inference: the policies that choose actions. For now the named scripted policies (the
//! oracle and the uniform random floor); the batching Inference actor and the candle model
//! arrive with their own issue.

pub mod policy;
