//! The Memory actor: owns a [`MemoryBank`] on a thread of its own (embedding and index work
//! never run on the async executor) and batches what arrives: every request waiting when the
//! thread wakes is served together — one φ batch for the new instructions, one ψ batch for the
//! screenshots, one fsync for the new experiences and rules.
//!
//! A restart reopens the directory: the old thread finishes the batch it holds and releases the
//! directory lock, the new one takes it and reads the logs back (see [`crate::memory::store`]).

use std::sync::mpsc::Receiver;
use std::sync::Arc;
use std::time::{Duration, Instant};

use ractor::{Actor, ActorProcessingErr, ActorRef, RpcReplyPort};

use crate::emulator::chaos::MemoryFaults;
use crate::inference::batcher::next_batch;
use crate::memory::bank::{MemoryBank, MemoryConfig, MemoryStats};
use crate::memory::encoders::{ImageEncoder, MemoryError, TextEncoder};
use crate::memory::experiential::ExperienceDraft;
use crate::memory::semantic::RuleDraft;
use crate::observation::Screenshot;
use crate::telemetry;
use crate::thread_shell::ThreadShell;

pub use crate::protocol::memory::{MemoryMessage, Remembered, Retrieval};

/// New entries between two index dumps.
const CHECKPOINT_EVERY: usize = 20_000;
/// Requests served in one batch at most.
const MAX_BATCH: usize = 64;
/// How long the thread waits for more requests after the first.
const MAX_WAIT: Duration = Duration::from_micros(500);

pub struct MemoryArgs {
    pub cfg: MemoryConfig,
    pub text: Arc<dyn TextEncoder>,
    pub image: Arc<dyn ImageEncoder>,
}

pub struct MemoryActor;

pub struct MemoryState {
    shell: ThreadShell<MemoryMessage>,
}

fn serve(rx: Receiver<MemoryMessage>, mut bank: MemoryBank) {
    // Counters start at zero for the kinds a running memory can hit, so a dashboard shows 0
    // rather than no data.
    for kind in ["io", "corrupt", "index", "invalid"] {
        metrics::counter!(telemetry::MEMORY_ERRORS, "kind" => kind).increment(0);
    }
    publish(&bank.stats());
    let mut faults = MemoryFaults::new(bank.config().chaos_rate, bank.config().chaos_seed);
    while let Some(batch) = next_batch(&rx, MAX_BATCH, MAX_WAIT) {
        let remembering = batch
            .iter()
            .filter(|m| matches!(m, MemoryMessage::Remember { .. }))
            .count();
        faults.strike(remembering);
        let mut retrieve = Vec::new();
        let mut changed = false;
        for msg in batch {
            match msg {
                MemoryMessage::Retrieve {
                    instruction,
                    screenshot,
                    reply,
                } => retrieve.push((instruction, screenshot, reply)),
                MemoryMessage::Remember {
                    experiences,
                    rules,
                    reply,
                } => {
                    let t0 = Instant::now();
                    let r = remember(&mut bank, experiences, rules);
                    metrics::histogram!(telemetry::MEMORY_LATENCY, "op" => "remember")
                        .record(t0.elapsed().as_secs_f64());
                    if let Err(e) = &r {
                        metrics::counter!(telemetry::MEMORY_ERRORS, "kind" => e.kind())
                            .increment(1);
                    }
                    changed = true;
                    let _ = reply.send(r);
                }
                MemoryMessage::Stats { reply } => {
                    let _ = reply.send(bank.stats());
                }
            }
        }
        if !retrieve.is_empty() {
            serve_retrievals(&mut bank, retrieve);
        }
        if changed {
            publish(&bank.stats());
            if bank.since_checkpoint() >= CHECKPOINT_EVERY {
                checkpoint(&mut bank);
            }
        }
    }
    // The channel closed (a stop, or the actor died and dropped its sender).
    if bank.since_checkpoint() > 0 {
        checkpoint(&mut bank);
    }
}

fn checkpoint(bank: &mut MemoryBank) {
    if let Err(e) = bank.checkpoint() {
        tracing::warn!(
            "memory {}: could not dump the indexes ({e}); they will be rebuilt on the next open",
            bank.config().dir.display()
        );
    }
}

type Pending = (
    String,
    Screenshot,
    RpcReplyPort<Result<Retrieval, MemoryError>>,
);

fn serve_retrievals(bank: &mut MemoryBank, reqs: Vec<Pending>) {
    let t0 = Instant::now();
    metrics::histogram!(telemetry::MEMORY_BATCH).record(reqs.len() as f64);
    let texts: Vec<&str> = reqs.iter().map(|(q, _, _)| q.as_str()).collect();
    let images: Vec<&image::RgbaImage> = reqs.iter().map(|(_, s, _)| s.as_ref()).collect();
    let embedded = bank
        .embed_queries(&texts)
        .and_then(|q| bank.embed_screens(&images).map(|v| (q, v)));
    let per = t0.elapsed().as_secs_f64() / reqs.len() as f64;
    match embedded {
        Err(e) => {
            metrics::counter!(telemetry::MEMORY_ERRORS, "kind" => e.kind()).increment(1);
            let msg = e.to_string();
            for (_, _, reply) in reqs {
                let _ = reply.send(Err(MemoryError::Invalid(format!(
                    "embedding failed: {msg}"
                ))));
            }
        }
        Ok((qs, vs)) => {
            for ((_, _, reply), (q, v)) in reqs.into_iter().zip(qs.into_iter().zip(vs)) {
                let t1 = Instant::now();
                let r = bank.retrieve_embedded(&q, &v).map(|context| Retrieval {
                    context,
                    screen_key: v.into(),
                });
                metrics::histogram!(telemetry::MEMORY_LATENCY, "op" => "retrieve")
                    .record(per + t1.elapsed().as_secs_f64());
                let _ = reply.send(r);
            }
        }
    }
}

fn remember(
    bank: &mut MemoryBank,
    experiences: Vec<ExperienceDraft>,
    rules: Vec<RuleDraft>,
) -> Result<Remembered, MemoryError> {
    let experiences: Vec<ExperienceDraft> = experiences
        .into_iter()
        .filter(|d| !bank.experiential().holds_episode(&d.episode_id))
        .collect();
    Ok(Remembered {
        experiences: bank.remember(experiences)?,
        rules: bank.learn(rules)?,
    })
}

fn publish(s: &MemoryStats) {
    metrics::gauge!(telemetry::MEMORY_ENTRIES, "tier" => "semantic").set(s.semantic as f64);
    metrics::gauge!(telemetry::MEMORY_ENTRIES, "tier" => "experiential_success")
        .set(s.successes as f64);
    metrics::gauge!(telemetry::MEMORY_ENTRIES, "tier" => "experiential_failure")
        .set(s.failures as f64);
}

impl Actor for MemoryActor {
    type Msg = MemoryMessage;
    type State = MemoryState;
    type Arguments = MemoryArgs;

    async fn pre_start(
        &self,
        _myself: ActorRef<Self::Msg>,
        args: MemoryArgs,
    ) -> Result<MemoryState, ActorProcessingErr> {
        let dir = args.cfg.dir.clone();
        let t0 = Instant::now();
        let bank =
            tokio::task::spawn_blocking(move || MemoryBank::open(args.cfg, args.text, args.image))
                .await??;
        let s = bank.stats();
        tracing::info!(
            "memory {}: {} rules, {} experiences ({} successes) loaded in {:.0} ms",
            dir.display(),
            s.semantic,
            s.experiential,
            s.successes,
            t0.elapsed().as_secs_f64() * 1e3
        );
        let shell = ThreadShell::spawn("memory", move |rx| serve(rx, bank))?;
        Ok(MemoryState { shell })
    }

    async fn post_stop(
        &self,
        _myself: ActorRef<Self::Msg>,
        state: &mut MemoryState,
    ) -> Result<(), ActorProcessingErr> {
        // The thread ends once it has served what it holds.
        state.shell.stop().await;
        Ok(())
    }

    async fn handle(
        &self,
        _myself: ActorRef<Self::Msg>,
        message: MemoryMessage,
        state: &mut MemoryState,
    ) -> Result<(), ActorProcessingErr> {
        if state.shell.send(message).is_err() {
            return Err("the memory thread is gone".into());
        }
        Ok(())
    }
}
