//! Integration tests of `sega-actors`.

mod learner;
mod memory;
mod model;
mod rollout;
mod sim;
