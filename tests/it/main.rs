//! End-to-end tests that drive the real `segactl` binary.

mod cli;
mod memory;
mod prometheus;
mod resume;
