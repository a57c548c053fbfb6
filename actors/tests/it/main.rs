//! Integration tests of `sega-actors`.

mod model;
mod rollout;
mod sim;
