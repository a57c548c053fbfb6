//! Integration tests of `sega-actors`.

mod memory;
mod model;
mod eval;
mod rollout;
mod sim;
