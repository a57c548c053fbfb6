//! End-to-end tests that drive the real `segactl` binary.

mod adb;
mod adb_auth;
mod adb_python;
mod adb_reset;
mod adb_sync;
mod campaign;
mod cli;
mod cluster;
mod common;
mod eval;
mod llama;
mod memory;
mod prometheus;
mod resume;
mod serve;
mod soak;
