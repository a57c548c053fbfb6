//! Integration tests of `sega-actors`.

mod memory;
mod rollout;
mod sim;
