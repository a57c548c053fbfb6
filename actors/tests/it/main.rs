//! Integration tests of `sega-actors`.

mod model;
mod memory;
mod rollout;
mod sim;
