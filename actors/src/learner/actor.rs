//! The Learner actor: Stage II GRPO running beside rollouts.
//!
//! It owns a LoRA [`TrainPolicy`] (inside a [`GrpoTrainer`]) on a thread of its own, so forward
//! and backward passes never run on the async executor. Verified steps arrive as
//! [`LearnerMessage::Contexts`], each with the prompt context and screenshot the worker's
//! policy was given and the policy version that produced it. Every `contexts_per_step` of them make one GRPO step: G
//! completions of each context are sampled where the rollout's policy is served ([`groups`](super::groups): the
//! model thread rollouts use, so the group is batched with their requests, or the engine they
//! go through; every answer carries the version that wrote it), scored with the hierarchical reward, and one AdamW update is taken against those
//! answers' log-probabilities as π_old.
//!
//! Versions and staleness. The learner's version is the number of adapters it has published.
//! Every `publish_every` steps it writes a checkpoint (PEFT adapter, AdamW moments, step,
//! version) and then publishes the same adapter to the server as version + 1, so a version
//! names one set of weights even across a kill: a resumed learner republishes its checkpoint's
//! version. Staleness is learner version − data version, for the rollout that visited a context
//! and for the sampled answers. Data past the bound (default 1) is **dropped** and counted,
//! never waited on: a context cannot become fresher by waiting, and a learner that paused for
//! slow rollouts would stall training on the slowest worker. Answers from a version newer than
//! the learner's (a server that outlived a learner's crash) are dropped too.
//!
//! The server comes from a [`ServerSource`], asked again whenever the one held stops
//! answering, so the learner survives an Inference restart: it republishes its weights to the
//! new server before sampling from it.

use std::collections::VecDeque;
use std::io::Write;
use std::path::Path;
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use ractor::{Actor, ActorProcessingErr, ActorRef};

use super::checkpoint::{self, TrainerState};
use super::evolve::{GrpoStep, GrpoTrainer, Sampled};
use super::groups::{sample_groups, GroupRequest, GroupSettings};
use super::policy::{TrainPolicy, Trainable};
use super::reward::reward_on;
use super::sync::{publish, StalenessGate};
use super::LearnerError;
use crate::inference::model::sampling::SamplingParams;
use crate::inference::model::vlm::Prompt;
use crate::telemetry;
use crate::thread_shell::ThreadShell;

pub use crate::config::LearnerConfig;
pub use crate::protocol::learner::{
    LearnerMessage, LearnerStatus, SamplingServer, ServerSource, TrainingContext,
};

/// The `stage` a learner actor's checkpoints record.
pub const STAGE: &str = "grpo-online";

pub struct LearnerArgs {
    pub cfg: LearnerConfig,
    pub server: ServerSource,
}

pub struct LearnerActor;

pub struct LearnerState {
    shell: ThreadShell<Vec<TrainingContext>>,
    status: Arc<Mutex<LearnerStatus>>,
}

/// The learner's thread and what it owns.
struct Worker {
    cfg: LearnerConfig,
    trainer: GrpoTrainer,
    source: ServerSource,
    /// The server last used.
    server: Option<SamplingServer>,
    /// Whether `server` already serves `version`.
    synced: bool,
    version: u64,
    gate: StalenessGate,
    pending: VecDeque<TrainingContext>,
    status: Arc<Mutex<LearnerStatus>>,
    metrics: std::fs::File,
    _lock: std::fs::File,
}

/// One learner per directory: a replacement waits for the learner it replaces to finish its
/// step and let go, so two never write checkpoints side by side.
fn lock_dir(dir: &Path, wait: Duration) -> Result<std::fs::File, LearnerError> {
    crate::dirlock::lock_dir(dir, wait).map_err(|e| {
        LearnerError::checkpoint_from("lock the learner directory", dir.join("LOCK"), e)
    })
}

impl Worker {
    /// Loads the policy and resumes from the newest checkpoint under `out`, if any.
    fn open(
        cfg: LearnerConfig,
        source: ServerSource,
        status: Arc<Mutex<LearnerStatus>>,
    ) -> Result<Worker, LearnerError> {
        std::fs::create_dir_all(&cfg.out)
            .map_err(LearnerError::io("create the learner dir", &cfg.out))?;
        let lock = lock_dir(&cfg.out, cfg.lock_wait)?;
        let policy = TrainPolicy::load_on(
            &cfg.model,
            Trainable::Lora(cfg.lora.clone()),
            cfg.template.clone(),
            cfg.grpo.seed,
            cfg.device,
        )?
        .with_image(cfg.image);
        let mut trainer = GrpoTrainer::online(policy, cfg.grpo.clone())?;
        let mut version = 0;
        let mut resumed_from = None;
        if let Some(dir) = checkpoint::latest(&cfg.out)? {
            let state = checkpoint::read_state(&dir)?;
            if state.stage != STAGE || state.seed != cfg.grpo.seed {
                return Err(LearnerError::checkpoint(
                    "resume the learner",
                    dir.join("trainer_state.json"),
                    format!(
                        "stage {} seed {} but this learner is stage {STAGE} seed {}",
                        state.stage, state.seed, cfg.grpo.seed
                    ),
                ));
            }
            let state = checkpoint::restore(&dir, &trainer.policy, &mut trainer.opt)?;
            trainer.step = state.step;
            version = state.policy_version;
            resumed_from = Some(state.step);
        }
        let path = cfg.out.join("metrics.jsonl");
        let metrics = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .map_err(LearnerError::io("open metrics", &path))?;
        {
            let mut s = status.lock().expect("status lock is not poisoned");
            s.step = trainer.step;
            s.version = version;
            s.resumed_from = resumed_from;
        }
        metrics::gauge!(telemetry::LEARNER_VERSION).set(version as f64);
        Ok(Worker {
            gate: StalenessGate::new(cfg.max_staleness),
            cfg,
            trainer,
            source,
            server: None,
            // Version 0 is the bare base, which every server starts with.
            synced: version == 0,
            version,
            pending: VecDeque::new(),
            status,
            metrics,
            _lock: lock,
        })
    }

    fn run(mut self, rx: Receiver<Vec<TrainingContext>>) -> Result<(), LearnerError> {
        loop {
            let need = self.trainer.cfg.contexts_per_step;
            if self.pending.len() < need {
                match rx.recv() {
                    Ok(batch) => self.admit(batch),
                    Err(_) => return Ok(()),
                }
            }
            while let Ok(batch) = rx.try_recv() {
                self.admit(batch);
            }
            if self.pending.len() >= need {
                let contexts: Vec<TrainingContext> = self.pending.drain(..need).collect();
                if !self.step(contexts)? {
                    // No server now: wait a little for one (or for the channel to close).
                    match rx.recv_timeout(Duration::from_millis(200)) {
                        Ok(batch) => self.admit(batch),
                        Err(RecvTimeoutError::Timeout) => {}
                        Err(RecvTimeoutError::Disconnected) => return Ok(()),
                    }
                }
            }
            self.report();
        }
    }

    fn admit(&mut self, batch: Vec<TrainingContext>) {
        self.pending.extend(batch);
        let over = self.pending.len().saturating_sub(self.cfg.max_pending);
        if over > 0 {
            self.pending.drain(..over);
            metrics::counter!(telemetry::LEARNER_DROPPED, "reason" => "overflow")
                .increment(over as u64);
            self.status
                .lock()
                .expect("status lock is not poisoned")
                .dropped_overflow += over as u64;
        }
        self.report();
    }

    /// Whether `data_version` may train now; counted either way.
    fn fresh(&mut self, data_version: u64, source: &'static str) -> bool {
        let ok = self.gate.admit(data_version, self.version);
        if ok {
            metrics::histogram!(telemetry::LEARNER_STALENESS, "source" => source)
                .record((self.version - data_version) as f64);
        } else {
            metrics::counter!(telemetry::LEARNER_DROPPED, "reason" => "stale").increment(1);
        }
        ok
    }

    /// The server the source names now, with this learner's weights on it: a server not seen
    /// before (a restarted Inference starts from the bare base) gets them republished first.
    fn server(&mut self) -> Result<Option<SamplingServer>, LearnerError> {
        let Some(current) = (self.source)() else {
            self.server = None;
            return Ok(None);
        };
        if !self.server.as_ref().is_some_and(|s| s.same(&current)) {
            self.server = Some(current.clone());
            self.synced = self.version == 0;
        }
        if !self.synced {
            self.publish(&current, self.version)?;
            self.synced = true;
        }
        Ok(Some(current))
    }

    /// One GRPO step on `contexts`; `false` when no server could sample them (they are kept).
    fn step(&mut self, contexts: Vec<TrainingContext>) -> Result<bool, LearnerError> {
        let contexts: Vec<TrainingContext> = contexts
            .into_iter()
            .filter(|c| self.fresh(c.policy_version, "context"))
            .collect();
        if contexts.is_empty() {
            return Ok(true);
        }
        let Some(server) = self.server()? else {
            self.requeue(contexts);
            return Ok(false);
        };
        let started = Instant::now();
        let Some(sampled) = self.sample(&server, &contexts)? else {
            // The server went away mid-group: ask for another and retry the contexts whole.
            self.server = None;
            self.requeue(contexts);
            return Ok(false);
        };
        let sample_s = started.elapsed().as_secs_f64();
        let mut prompts = Vec::new();
        let mut groups = Vec::new();
        for (prompt, group, version) in sampled {
            if self.fresh(version, "completion") {
                prompts.push(prompt);
                groups.push(group);
            }
        }
        if groups.is_empty() {
            return Ok(true);
        }
        let mut s = self.trainer.update_prompts(&prompts, &groups)?;
        s.sample_s = sample_s;
        record_grpo(&s);
        if self
            .trainer
            .step
            .is_multiple_of(self.cfg.publish_every.max(1))
        {
            let next = self.version + 1;
            self.checkpoint(next)?;
            self.publish(&server, next)?;
        }
        let line = serde_json::to_string(&s).expect("step metrics serialise");
        let path = self.cfg.out.join("metrics.jsonl");
        writeln!(self.metrics, "{line}").map_err(LearnerError::io("write metrics", &path))?;
        self.status
            .lock()
            .expect("status lock is not poisoned")
            .last = Some(s);
        Ok(true)
    }

    fn requeue(&mut self, contexts: Vec<TrainingContext>) {
        for c in contexts.into_iter().rev() {
            self.pending.push_front(c);
        }
    }

    /// G completions of each context from the server, scored; per context its prompt, group
    /// and the oldest version among its answers. `None` if the server stopped answering; a
    /// context the server refuses is dropped and counted (`reason="generation"`).
    #[allow(clippy::type_complexity)]
    fn sample(
        &self,
        server: &SamplingServer,
        contexts: &[TrainingContext],
    ) -> Result<Option<Vec<(Prompt, Vec<Sampled>, u64)>>, LearnerError> {
        let cfg = &self.trainer.cfg;
        let policy = &self.trainer.policy;
        let g = cfg.group_size;
        let refused = |c: &TrainingContext, e: &dyn std::fmt::Display| {
            // The context cannot be sampled (its prompt does not encode, or the server
            // refuses it): dropped and counted, the step goes on with the others.
            tracing::warn!("{}: dropped from GRPO: {e}", c.example.episode);
            metrics::counter!(telemetry::LEARNER_DROPPED, "reason" => "generation").increment(1);
        };
        let mut encoded = Vec::with_capacity(contexts.len());
        for (ci, c) in contexts.iter().enumerate() {
            match policy.encode_example(&c.example) {
                Ok(prompt) => encoded.push((ci, prompt)),
                Err(e) => refused(c, &e),
            }
        }
        let requests: Vec<GroupRequest> = encoded
            .iter()
            .map(|(ci, prompt)| GroupRequest {
                prompt,
                context: &contexts[*ci].example.context,
                screenshot: contexts[*ci].example.screenshot.as_deref(),
                sampling: (0..g)
                    .map(|i| SamplingParams {
                        temperature: cfg.temperature,
                        top_p: 1.0,
                        top_k: 0,
                        seed: self.trainer.sampling_seed(self.trainer.step, ci * g + i),
                    })
                    .collect(),
            })
            .collect();
        let settings = GroupSettings {
            max_new_tokens: cfg.max_new_tokens,
            stop_tokens: policy.config.eos_token_ids.clone(),
            timeout: self.cfg.server_timeout,
        };
        let Some(answers) = sample_groups(server, &requests, &settings)? else {
            return Ok(None);
        };
        let mut out = Vec::with_capacity(encoded.len());
        for ((ci, prompt), answers) in encoded.into_iter().zip(answers) {
            let c = &contexts[ci];
            let answers = match answers {
                Ok(answers) => answers,
                Err(e) => {
                    refused(c, &e);
                    continue;
                }
            };
            let screen = policy.prompts.template.label_screen(&c.example.context);
            let oldest = answers.iter().map(|a| a.version).min().unwrap_or(u64::MAX);
            let group = answers
                .into_iter()
                .map(|a| {
                    let text = policy.decode(&a.tokens);
                    let r = reward_on(&cfg.reward, &text, &c.example.reference, screen);
                    (a.tokens, a.logprobs, r)
                })
                .collect();
            out.push((prompt, group, oldest));
        }
        Ok(Some(out))
    }

    /// A checkpoint recording `version` as published (written before the publication, so a
    /// resumed learner republishes exactly what the version named).
    fn checkpoint(&mut self, version: u64) -> Result<(), LearnerError> {
        let state = TrainerState {
            stage: STAGE.into(),
            step: self.trainer.step,
            optimizer_step: self.trainer.opt.step_count(),
            seed: self.trainer.cfg.seed,
            schedule_k: self.trainer.step,
            schedule_total: self.trainer.cfg.schedule.total_steps,
            policy_version: version,
            dataset_len: 0,
        };
        checkpoint::save(
            &self.cfg.out,
            &self.trainer.policy,
            &self.trainer.opt,
            &state,
        )?;
        // A checkpoint per published version would fill the disk: keep the newest two (a
        // failure to delete is not a reason to stop learning).
        if let Err(e) = checkpoint::prune(&self.cfg.out, 2) {
            tracing::warn!(error = %e, "old checkpoints left in place");
        }
        Ok(())
    }

    fn publish(&mut self, server: &SamplingServer, version: u64) -> Result<(), LearnerError> {
        let root = self.cfg.out.join("published");
        let (_, took) = publish(
            &self.trainer.policy,
            server,
            &root,
            version,
            self.cfg.server_timeout,
        )?;
        self.version = version;
        metrics::gauge!(telemetry::LEARNER_VERSION).set(version as f64);
        // The server holds the adapter in memory once swapped: keep the last two on disk.
        if let Some(old) = version.checked_sub(2) {
            let _ = std::fs::remove_dir_all(root.join(format!("v{old:06}")));
        }
        let mut s = self.status.lock().expect("status lock is not poisoned");
        s.published += 1;
        s.last_sync_s = took.as_secs_f64();
        Ok(())
    }

    fn report(&self) {
        let mut s = self.status.lock().expect("status lock is not poisoned");
        s.step = self.trainer.step;
        s.version = self.version;
        s.pending = self.pending.len();
        s.admitted = self.gate.admitted;
        s.dropped_stale = self.gate.dropped;
        s.max_staleness_seen = self.gate.max_seen;
    }
}

/// Emits one GRPO step's figures (telemetry.rs names them).
pub fn record_grpo(s: &GrpoStep) {
    use metrics::{counter, gauge, histogram};
    counter!(telemetry::LEARNER_STEPS, "stage" => "grpo").increment(1);
    gauge!(telemetry::LEARNER_LOSS, "stage" => "grpo").set(s.loss);
    gauge!(telemetry::LEARNER_KL).set(s.kl_mean);
    gauge!(telemetry::LEARNER_CLIP_FRACTION, "bound" => "low").set(s.clip_low);
    gauge!(telemetry::LEARNER_CLIP_FRACTION, "bound" => "high").set(s.clip_high);
    for (component, m) in [
        ("total", s.reward),
        ("format", s.format),
        ("type", s.type_match),
        ("param", s.param),
    ] {
        gauge!(telemetry::LEARNER_REWARD_MEAN, "component" => component).set(m.mean);
        gauge!(telemetry::LEARNER_REWARD_STD, "component" => component).set(m.std);
    }
    counter!(telemetry::LEARNER_GROUPS).increment(s.groups as u64);
    counter!(telemetry::LEARNER_ZERO_SPREAD).increment(s.zero_spread_groups as u64);
    let secs = s.sample_s + s.update_s;
    gauge!(telemetry::LEARNER_TOKENS_PER_S, "stage" => "grpo")
        .set(s.completion_tokens as f64 / secs.max(1e-9));
    histogram!(telemetry::LEARNER_STEP_PHASE, "phase" => "sample").record(s.sample_s);
    histogram!(telemetry::LEARNER_STEP_PHASE, "phase" => "update").record(s.update_s);
}

impl Actor for LearnerActor {
    type Msg = LearnerMessage;
    type State = LearnerState;
    type Arguments = LearnerArgs;

    async fn pre_start(
        &self,
        myself: ActorRef<Self::Msg>,
        args: LearnerArgs,
    ) -> Result<LearnerState, ActorProcessingErr> {
        let status = Arc::new(Mutex::new(LearnerStatus::default()));
        let (ready_tx, ready_rx) = tokio::sync::oneshot::channel();
        let shared = status.clone();
        let shell = ThreadShell::spawn("learner", move |rx| {
            let worker = match Worker::open(args.cfg, args.server, shared) {
                Ok(w) => {
                    let _ = ready_tx.send(Ok(()));
                    w
                }
                Err(e) => {
                    let _ = ready_tx.send(Err(e));
                    return;
                }
            };
            if let Err(e) = worker.run(rx) {
                metrics::counter!(telemetry::LEARNER_ERRORS, "kind" => e.kind()).increment(1);
                let _ = myself.cast(LearnerMessage::Failed(e.to_string()));
            }
        })?;
        ready_rx
            .await
            .map_err(|_| "the learner thread ended while loading")??;
        Ok(LearnerState { shell, status })
    }

    async fn post_stop(
        &self,
        _myself: ActorRef<Self::Msg>,
        state: &mut LearnerState,
    ) -> Result<(), ActorProcessingErr> {
        // The thread ends after the step it is in.
        state.shell.stop().await;
        Ok(())
    }

    async fn handle(
        &self,
        _myself: ActorRef<Self::Msg>,
        message: LearnerMessage,
        state: &mut LearnerState,
    ) -> Result<(), ActorProcessingErr> {
        let contexts = match message {
            LearnerMessage::Contexts(c) => c,
            LearnerMessage::Status { reply } => {
                let s = state
                    .status
                    .lock()
                    .expect("status lock is not poisoned")
                    .clone();
                let _ = reply.send(s);
                return Ok(());
            }
            LearnerMessage::Failed(e) => return Err(format!("learner: {e}").into()),
        };
        if state.shell.send(contexts).is_err() {
            return Err("the learner thread is gone".into());
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn learner_metrics_are_described() {
        use metrics_util::debugging::DebuggingRecorder;
        let recorder = DebuggingRecorder::new();
        let snap = recorder.snapshotter();
        metrics::with_local_recorder(&recorder, || {
            telemetry::describe();
            record_grpo(&GrpoStep {
                step: 1,
                eps_cur: 0.3,
                loss: 0.5,
                reward: Default::default(),
                format: Default::default(),
                type_match: Default::default(),
                param: Default::default(),
                groups: 2,
                zero_spread_groups: 1,
                kl_mean: 0.01,
                clip_low: 0.0,
                clip_high: 0.1,
                completion_tokens: 10,
                sample_s: 0.5,
                update_s: 0.5,
            });
        });
        let got = snap.snapshot().into_vec();
        for name in [
            telemetry::LEARNER_STEPS,
            telemetry::LEARNER_LOSS,
            telemetry::LEARNER_KL,
            telemetry::LEARNER_CLIP_FRACTION,
            telemetry::LEARNER_REWARD_MEAN,
            telemetry::LEARNER_REWARD_STD,
            telemetry::LEARNER_GROUPS,
            telemetry::LEARNER_ZERO_SPREAD,
            telemetry::LEARNER_TOKENS_PER_S,
            telemetry::LEARNER_STEP_PHASE,
        ] {
            let (_, _, help, _) = got
                .iter()
                .find(|(k, _, _, _)| k.key().name() == name)
                .unwrap_or_else(|| panic!("{name} not emitted"));
            assert!(help.is_some(), "{name} has no description");
        }
    }
}
