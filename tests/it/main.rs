//! End-to-end tests that drive the real `segactl` binary.

mod adb;
mod cli;
mod memory;
mod eval;
mod prometheus;
mod resume;
