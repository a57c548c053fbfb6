//! `sega-actors`: the SE-GA system as a library.
//!
//! SE-GA (self-evolving GUI agents) collects trajectories on Android apps, keeps a three-tier
//! memory at test time (TTME) and improves its policy from what it collected (MASE: SFT, then
//! GRPO with hindsight goal-shifting). This crate holds the shared vocabulary every part speaks
//! ([`action`], [`observation`], [`trajectory`], [`task`]), the environments ([`emulator`]:
//! the `Env` trait and SimWorld, the embedded simulated phone) and, as the project grows, one
//! room per actor of the supervision tree:
//!
//! ```text
//! RolloutSupervisor ── restarts children with backoff, counts restarts by cause
//!  ├─ Dispatcher     episode queue: task instances x G replicas; in-flight ledger
//!  ├─ EnvWorker xN   owns one Env (emulator, device or SimWorld); runs the episode loop
//!  ├─ Inference      owns the policy; batches requests from all callers
//!  ├─ Memory         semantic and experiential tiers and their indexes
//!  ├─ Verifier       success checks, hindsight goal-shifting, reflective summaries
//!  ├─ Recorder       appends episodes to the run directory, fsyncs, acknowledges
//!  └─ Learner        SFT and GRPO (groups of 16); checkpoints; publishes new weights
//! ```

pub mod action;
pub mod baseline;
pub mod cluster;
pub mod config;
pub mod data;
pub mod dirlock;
pub mod dispatcher;
pub mod emulator;
pub mod error;
pub mod eval;
pub mod heap;
pub mod inference;
pub mod learner;
pub mod memory;
pub mod observation;
pub mod prompt;
pub mod protocol;
pub mod recorder;
pub mod rollout;
pub mod supervisor;
pub mod task;
pub mod telemetry;
pub mod thread_shell;
pub mod trajectory;
pub mod verifier;
