//! Integration tests of `sega-actors`.

mod engine;
mod eval;
mod hindsight;
mod learner;
mod learner_actor;
mod memory;
mod model;
mod rollout;
mod sim;
