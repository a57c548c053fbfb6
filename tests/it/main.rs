//! End-to-end tests that drive the real `segactl` binary.

mod cli;
mod eval;
mod prometheus;
mod resume;
