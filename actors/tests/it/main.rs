//! Integration tests of `sega-actors`.

mod rollout;
mod sim;
