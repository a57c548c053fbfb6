//! Integration tests of `sega-actors`.

mod eval;
mod rollout;
mod sim;
