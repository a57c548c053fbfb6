//! The Recorder: persists episodes. Screenshots arrive step by step and are encoded as PNG on
//! the blocking pool while the episode runs; the episode's line is appended to
//! `episodes.jsonl` and fsynced only after its screenshots are on disk, then acknowledged. The
//! recorder keeps the set of recorded episode ids (read back from the log on start), so a
//! second report of the same episode — a retry after a worker died past its recording — is
//! refused: each episode is recorded exactly once.
//!
//! A failed episode's hindsight relabels (D_GS, [`hindsight::relabels`]: a pure function of
//! the recorded episode and the sub-goals the Verifier found it reached) go to
//! `relabels.jsonl` right after its line, under the same exactly-once machinery keyed by
//! relabel id. A process killed between the two appends leaves an episode without its
//! relabels; the next recorder to start writes the missing ones from the episode log, so
//! every recorded episode's relabels are written once.

use std::collections::{BTreeSet, HashMap};
use std::io::BufWriter;
use std::path::PathBuf;
use std::sync::{Arc, Mutex, OnceLock};

use image::codecs::png::{CompressionType, FilterType, PngEncoder};
use image::ImageEncoder;
use ractor::{Actor, ActorProcessingErr, ActorRef};
use tokio::task::JoinHandle;

use crate::telemetry;
use crate::trajectory::{
    append_episode, append_jsonl, read_episodes, read_jsonl, EpisodeRecord, Outcome, RunDir,
    RunDirError,
};
use crate::verifier::hindsight::{self, Relabel};

pub use crate::protocol::recorder::{Appended, RecorderError, RecorderMessage};

pub struct RecorderArgs {
    pub run: RunDir,
    pub screenshots: bool,
    /// Told the number of episodes in the log after every append (a resumed run's included):
    /// what [`crate::rollout::RolloutHandle::logged`] waits on. Shared across restarts.
    pub lines: Arc<tokio::sync::watch::Sender<usize>>,
}

pub struct RecorderActor;

/// The episode ids a log holds, shared by every recorder of that log in the process.
#[derive(Default)]
struct LogIds {
    ids: BTreeSet<String>,
}

/// One [`LogIds`] per episode log in the process, and the lock every read and append of it
/// takes. A killed recorder's last append may still be waiting on the blocking pool when its
/// successor starts; both check and append under this lock, so of two reports of one episode
/// exactly one line is written, whichever runs first.
fn log_ids(path: &std::path::Path) -> Arc<Mutex<LogIds>> {
    static LOGS: OnceLock<Mutex<HashMap<PathBuf, Arc<Mutex<LogIds>>>>> = OnceLock::new();
    let mut map = LOGS
        .get_or_init(Default::default)
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    map.entry(path.to_path_buf()).or_default().clone()
}

/// Appends the relabels of a recorded episode that `log` lacks; returns those written.
fn append_relabels(
    log: &Mutex<LogIds>,
    path: &std::path::Path,
    record: &EpisodeRecord,
) -> Result<Vec<Relabel>, RunDirError> {
    let mut log = log
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let mut written = Vec::new();
    for r in hindsight::relabels(record) {
        if log.ids.contains(&r.id) {
            continue;
        }
        append_jsonl(path, &r)?;
        log.ids.insert(r.id.clone());
        written.push(r);
    }
    Ok(written)
}

fn count_relabels(written: &[Relabel]) {
    for r in written {
        metrics::counter!(
            telemetry::RELABELS,
            "family" => r.task.family.clone(),
            "subgoal" => r.subgoal.clone()
        )
        .increment(1);
    }
}

/// Reads back both logs (the files are the truth: another process, or a resume, may have
/// written them) and writes the relabels of recorded episodes that the relabel log lacks.
fn reopen(
    run: &RunDir,
    episodes: &Mutex<LogIds>,
    relabels: &Mutex<LogIds>,
) -> Result<BTreeSet<String>, RunDirError> {
    let mut shared = episodes
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let records = read_episodes(&run.episodes())?.records;
    let ids: BTreeSet<String> = records.iter().map(|r| r.episode_id.clone()).collect();
    shared.ids.clone_from(&ids);
    let held: BTreeSet<String> = read_jsonl::<Relabel>(&run.relabels())?
        .records
        .into_iter()
        .map(|r| r.id)
        .collect();
    relabels
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
        .ids = held;
    for r in &records {
        let written = append_relabels(relabels, &run.relabels(), r)?;
        if !written.is_empty() {
            tracing::info!(
                "{}: wrote {} relabels a previous recorder had not",
                r.episode_id,
                written.len()
            );
        }
        count_relabels(&written);
    }
    Ok(ids)
}

pub struct RecorderState {
    run: RunDir,
    screenshots: bool,
    lines: Arc<tokio::sync::watch::Sender<usize>>,
    log: Arc<Mutex<LogIds>>,
    relabels: Arc<Mutex<LogIds>>,
    /// This incarnation's view of the recorded ids (screenshots of those are not written).
    recorded: BTreeSet<String>,
    pending: HashMap<String, Vec<JoinHandle<()>>>,
    /// Episodes recorded by this incarnation, and how many succeeded (the success ratio).
    finished: u64,
    successes: u64,
}

/// Writes a screenshot as PNG with fast compression (recording must keep up with the envs).
pub fn write_png(path: &std::path::Path, image: &image::RgbaImage) -> std::io::Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir)?;
    }
    let file = std::fs::File::create(path)?;
    let enc =
        PngEncoder::new_with_quality(BufWriter::new(file), CompressionType::Fast, FilterType::Sub);
    enc.write_image(
        image.as_raw(),
        image.width(),
        image.height(),
        image::ExtendedColorType::Rgba8,
    )
    .map_err(std::io::Error::other)
}

impl RecorderActor {
    async fn append(
        &self,
        state: &mut RecorderState,
        record: Box<EpisodeRecord>,
    ) -> Result<Appended, RecorderError> {
        let episode = record.episode_id.clone();
        for h in state.pending.remove(&episode).unwrap_or_default() {
            let _ = h.await;
        }
        if state.recorded.contains(&episode) {
            metrics::counter!(telemetry::DUPLICATES).increment(1);
            tracing::warn!("{episode}: already recorded, duplicate refused");
            return Ok(Appended::Duplicate);
        }
        let path = state.run.episodes();
        let relabel_path = state.run.relabels();
        let outcome = record.outcome;
        let node = record.node.clone().unwrap_or_else(|| "head".into());
        let rec = record;
        let id = episode.clone();
        let log = state.log.clone();
        let relabels = state.relabels.clone();
        let lines = state.lines.clone();
        let result = tokio::task::spawn_blocking(move || {
            let mut log = log
                .lock()
                .unwrap_or_else(std::sync::PoisonError::into_inner);
            if log.ids.contains(&rec.episode_id) {
                return Ok(Appended::Duplicate);
            }
            append_episode(&path, &rec)?;
            log.ids.insert(rec.episode_id.clone());
            lines.send_replace(log.ids.len());
            // Still under the episode log's lock: a successor's `reopen` waits for this.
            count_relabels(&append_relabels(&relabels, &relabel_path, &rec)?);
            Ok(Appended::Recorded)
        })
        .await
        .map_err(|e| RecorderError::Task {
            episode: id,
            detail: e.to_string(),
        })?;
        let appended = result.map_err(|source| RecorderError::Write {
            episode: episode.clone(),
            source,
        })?;
        state.recorded.insert(episode.clone());
        if appended == Appended::Duplicate {
            metrics::counter!(telemetry::DUPLICATES).increment(1);
            tracing::warn!("{episode}: already recorded, duplicate refused");
            return Ok(Appended::Duplicate);
        }
        state.finished += 1;
        if outcome == Outcome::Success {
            state.successes += 1;
        }
        metrics::counter!(telemetry::RECORDED).increment(1);
        metrics::counter!(telemetry::EPISODES, "outcome" => outcome.as_str(), "node" => node)
            .increment(1);
        metrics::gauge!(telemetry::SUCCESS_RATE)
            .set(state.successes as f64 / state.finished.max(1) as f64);
        Ok(Appended::Recorded)
    }
}

impl Actor for RecorderActor {
    type Msg = RecorderMessage;
    type State = RecorderState;
    type Arguments = RecorderArgs;

    async fn pre_start(
        &self,
        _myself: ActorRef<Self::Msg>,
        args: RecorderArgs,
    ) -> Result<RecorderState, ActorProcessingErr> {
        args.run.create()?;
        // Torn tails were truncated before the tree started; a restarted recorder re-reads.
        let log = log_ids(&args.run.episodes());
        let relabels = log_ids(&args.run.relabels());
        let (run, l, r) = (args.run.clone(), log.clone(), relabels.clone());
        let recorded = tokio::task::spawn_blocking(move || reopen(&run, &l, &r)).await??;
        Ok(RecorderState {
            log,
            relabels,
            recorded,
            run: args.run,
            screenshots: args.screenshots,
            lines: args.lines,
            pending: HashMap::new(),
            finished: 0,
            successes: 0,
        })
    }

    async fn handle(
        &self,
        _myself: ActorRef<Self::Msg>,
        message: RecorderMessage,
        state: &mut RecorderState,
    ) -> Result<(), ActorProcessingErr> {
        match message {
            RecorderMessage::Shot {
                episode_id,
                step,
                image,
            } => {
                if !state.screenshots || state.recorded.contains(&episode_id) {
                    return Ok(());
                }
                let path: PathBuf = state
                    .run
                    .root
                    .join(RunDir::shot_relative(&episode_id, step));
                let h = tokio::task::spawn_blocking(move || {
                    if let Err(e) = write_png(&path, &image) {
                        tracing::warn!("cannot write {}: {e}", path.display());
                    }
                });
                state.pending.entry(episode_id).or_default().push(h);
            }
            RecorderMessage::Append { record, reply } => {
                let r = self.append(state, record).await;
                let failed = r.is_err();
                if let Err(e) = &r {
                    tracing::error!("{e}");
                }
                let _ = reply.send(r);
                if failed {
                    // A recorder that cannot write is broken: let the supervisor restart it.
                    return Err("the recorder cannot write the episode log".into());
                }
            }
            RecorderMessage::Flush { reply } => {
                let pending: Vec<_> = state.pending.drain().flat_map(|(_, v)| v).collect();
                for h in pending {
                    let _ = h.await;
                }
                let _ = reply.send(());
            }
        }
        Ok(())
    }
}
