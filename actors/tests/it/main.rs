//! Integration tests of `sega-actors`.

mod eval;
mod learner;
mod memory;
mod model;
mod rollout;
mod sim;
