//! Integration tests of `sega-actors`.

mod memory;
mod model;
mod rollout;
mod sim;
