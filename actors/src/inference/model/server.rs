//! The model's own thread: requests arrive on a crossbeam channel from any caller (workers,
//! the learner), are batched, and each answer goes back on its own channel with the policy
//! version that produced it.
//!
//! Two schedules share one admission rule ([`admissions`]): *dynamic* batching forms a batch
//! (up to `max_batch`, waiting at most `max_wait` for it to fill) and runs it until every
//! sequence has finished; *continuous* batching admits queued sequences into the running batch
//! between decode steps whenever a slot is free. `UpdateWeights` is a barrier in the queue:
//! requests sent before it finish under the old weights, then the adapter is swapped and the
//! requests sent after it (never dropped) run under the new version.

use std::collections::{HashMap, VecDeque};
use std::path::PathBuf;
use std::time::{Duration, Instant};

use crossbeam_channel::{Receiver, RecvTimeoutError, Sender};
use tokenizers::Tokenizer;

use super::generate::{Batch, Generation, GenerationRequest};
use super::prefix::{PrefixCache, PrefixStats, PREFIX_BLOCK};
use super::vlm::Qwen25Vl;
use super::weights::Checkpoint;
use super::ModelError;

/// How the server forms batches.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Scheduling {
    Dynamic,
    Continuous,
}

#[derive(Clone, Debug)]
pub struct ServeConfig {
    pub max_batch: usize,
    /// How long the first queued request waits for company before an idle batch starts.
    pub max_wait: Duration,
    pub scheduling: Scheduling,
    /// Bytes of KV cache the running sequences may reserve together (each reserves its prompt
    /// and its whole token budget, [`GenerationRequest::kv_tokens`]); a request that does not
    /// fit waits in the queue, one that would not fit in an empty batch is refused.
    pub kv_budget_bytes: usize,
    /// Reuse the keys and values of prompt blocks shared across requests
    /// ([`super::prefix`]); what the running sequences leave of the budget holds them.
    pub prefix_cache: bool,
}

impl ServeConfig {
    /// 2 GiB: ~500k tokens of sega-tiny, ~29k of Qwen2.5-VL-3B in f32, on a 24 GiB machine.
    pub const DEFAULT_KV_BUDGET_BYTES: usize = 2 << 30;

    /// The budget in tokens of `model`'s cache.
    pub fn kv_budget_tokens(&self, model: &Qwen25Vl) -> usize {
        self.kv_budget_bytes / model.text().kv_bytes_per_token().max(1)
    }

    /// An empty batch for this configuration: with a prefix cache when it is on.
    pub fn new_batch<K>(&self, model: &Qwen25Vl) -> Batch<K> {
        match self.prefix_cache {
            true => Batch::with_prefix_cache(PrefixCache::new(
                PREFIX_BLOCK,
                self.kv_budget_tokens(model),
            )),
            false => Batch::new(),
        }
    }
}

/// How many of the queued requests, needing `needs` tokens of KV cache each in queue order, fit
/// in a budget of `budget` tokens of which `reserved` are taken: a prefix of the queue, so a
/// request that does not fit is never overtaken by smaller ones behind it.
pub fn within_budget(
    budget: usize,
    reserved: usize,
    needs: impl IntoIterator<Item = usize>,
) -> usize {
    let mut free = budget.saturating_sub(reserved);
    let mut fit = 0;
    for need in needs {
        if need > free {
            break;
        }
        free -= need;
        fit += 1;
    }
    fit
}

/// Sequences to admit now, given those running and queued; `draining` while a weight update
/// waits for the running ones to finish.
pub fn admissions(cfg: &ServeConfig, running: usize, queued: usize, draining: bool) -> usize {
    let max = cfg.max_batch.max(1);
    if draining {
        return 0;
    }
    match cfg.scheduling {
        Scheduling::Continuous => queued.min(max.saturating_sub(running)),
        Scheduling::Dynamic if running == 0 => queued.min(max),
        Scheduling::Dynamic => 0,
    }
}

/// A finished generation and the policy version that produced all of it.
#[derive(Clone, Debug, PartialEq)]
pub struct Completion {
    pub generation: Generation,
    pub version: u64,
}

type Reply<T> = Sender<Result<T, ModelError>>;

enum ServeRequest {
    Generate {
        request: GenerationRequest,
        reply: Reply<Completion>,
    },
    UpdateWeights {
        version: u64,
        adapter: Option<PathBuf>,
        reply: Reply<u64>,
    },
}

/// A handle to the model thread; dropping every handle ends the thread once it has answered
/// what it holds.
#[derive(Clone)]
pub struct ModelServer {
    tx: Sender<ServeRequest>,
}

impl ModelServer {
    /// Starts the thread that owns `checkpoint`.
    pub fn spawn(
        checkpoint: Checkpoint,
        cfg: ServeConfig,
        version: u64,
    ) -> std::io::Result<(ModelServer, std::thread::JoinHandle<()>)> {
        let (tx, rx) = crossbeam_channel::unbounded();
        let thread = std::thread::Builder::new()
            .name("model".into())
            .spawn(move || serve(rx, checkpoint, cfg, version))?;
        Ok((ModelServer { tx }, thread))
    }

    /// Whether `other` is a handle to the same model thread (a restarted server is not).
    pub fn same_server(&self, other: &ModelServer) -> bool {
        self.tx.same_channel(&other.tx)
    }

    /// Queues a generation; the answer arrives on the returned channel.
    pub fn generate(&self, request: GenerationRequest) -> Receiver<Result<Completion, ModelError>> {
        let (reply, rx) = crossbeam_channel::bounded(1);
        // A closed server drops the reply sender: the caller's recv reports it.
        let _ = self.tx.send(ServeRequest::Generate { request, reply });
        rx
    }

    /// Swaps in the PEFT adapter in `adapter` (or the bare base model for `None`) as `version`.
    pub fn update_weights(
        &self,
        version: u64,
        adapter: Option<PathBuf>,
    ) -> Receiver<Result<u64, ModelError>> {
        let (reply, rx) = crossbeam_channel::bounded(1);
        let _ = self.tx.send(ServeRequest::UpdateWeights {
            version,
            adapter,
            reply,
        });
        rx
    }
}

/// What waits, in arrival order: an update is a barrier, served once every request queued
/// before it has finished.
enum Queued {
    Generate {
        at: Instant,
        request: GenerationRequest,
        reply: Reply<Completion>,
    },
    Update {
        version: u64,
        adapter: Option<PathBuf>,
        reply: Reply<u64>,
    },
}

fn enqueue(m: ServeRequest, queue: &mut VecDeque<Queued>) {
    queue.push_back(match m {
        ServeRequest::Generate { request, reply } => Queued::Generate {
            at: Instant::now(),
            request,
            reply,
        },
        ServeRequest::UpdateWeights {
            version,
            adapter,
            reply,
        } => Queued::Update {
            version,
            adapter,
            reply,
        },
    });
}

/// Generation requests ahead of the first update.
fn before_barrier(queue: &VecDeque<Queued>) -> usize {
    queue
        .iter()
        .take_while(|q| matches!(q, Queued::Generate { .. }))
        .count()
}

fn serve(rx: Receiver<ServeRequest>, mut ck: Checkpoint, cfg: ServeConfig, mut version: u64) {
    let mut queue: VecDeque<Queued> = VecDeque::new();
    let mut replies: HashMap<u64, Reply<Completion>> = HashMap::new();
    let mut batch: Batch<u64> = cfg.new_batch(&ck.model);
    let mut next_key = 0u64;
    let mut open = true;
    // Weight swaps so far: the prefix cache's version (a swap to the same policy version
    // number still invalidates it).
    let mut swaps = 0u64;
    let mut reported = PrefixStats::default();
    metrics::gauge!(crate::telemetry::POLICY_VERSION).set(version as f64);
    loop {
        if batch.is_empty() && queue.is_empty() {
            match rx.recv() {
                Ok(m) => enqueue(m, &mut queue),
                Err(_) => return,
            }
        }
        while let Ok(m) = rx.try_recv() {
            enqueue(m, &mut queue);
        }
        if batch.is_empty() {
            if open {
                open = wait_for_company(&rx, &mut queue, &cfg);
            }
            if apply_updates(&mut queue, &mut ck, &mut version) > 0 {
                swaps += 1;
                batch.set_weights_version(swaps);
            }
        }
        for (request, reply) in admit(&cfg, &ck.model, &batch, &mut queue) {
            replies.insert(next_key, reply);
            batch.add(&ck.model, next_key, request);
            next_key += 1;
        }
        if batch.is_empty() {
            continue;
        }
        batch.set_prefix_capacity(
            cfg.kv_budget_tokens(&ck.model)
                .saturating_sub(batch.reserved_tokens()),
        );
        let stepped = batch.step(&ck.model, Some(&ck.tokenizer));
        report_prefix_cache(&batch, &mut reported);
        answer(stepped, &mut batch, &mut replies, version);
    }
}

/// The prefix cache's work since the last report, as counters, and what it holds now.
fn report_prefix_cache<K>(batch: &Batch<K>, reported: &mut PrefixStats) {
    if let Some(now) = batch.prefix_stats() {
        record_prefix_cache(now, batch.prefix_cached_tokens(), reported);
    }
}

fn record_prefix_cache(now: PrefixStats, cached_tokens: usize, reported: &mut PrefixStats) {
    use crate::telemetry as t;
    let delta = |a: u64, b: u64| a.saturating_sub(b);
    metrics::counter!(t::PREFIX_LOOKUPS).increment(delta(now.lookups, reported.lookups));
    metrics::counter!(t::PREFIX_HITS).increment(delta(now.hits, reported.hits));
    let reused = delta(now.reused_tokens, reported.reused_tokens);
    metrics::counter!(t::PREFIX_REUSED_TOKENS).increment(reused);
    let evicted = delta(now.evicted_blocks, reported.evicted_blocks);
    metrics::counter!(t::PREFIX_EVICTIONS).increment(evicted);
    metrics::gauge!(t::PREFIX_CACHED_TOKENS).set(cached_tokens as f64);
    *reported = now;
}

/// An idle batch waits (up to max_wait after its oldest request) for company; false once
/// every sender is gone.
fn wait_for_company(
    rx: &Receiver<ServeRequest>,
    queue: &mut VecDeque<Queued>,
    cfg: &ServeConfig,
) -> bool {
    let Some(Queued::Generate { at, .. }) = queue.front() else {
        return true;
    };
    let deadline = *at + cfg.max_wait;
    while before_barrier(queue) == queue.len() && queue.len() < cfg.max_batch.max(1) {
        match rx.recv_deadline(deadline) {
            Ok(m) => enqueue(m, queue),
            Err(RecvTimeoutError::Timeout) => break,
            Err(RecvTimeoutError::Disconnected) => return false,
        }
    }
    true
}

/// Swaps in the adapters queued at the front, in order (only between batches: a running
/// sequence keeps the weights it started with); returns how many were tried (a failed swap
/// may have left some layers changed, so it counts too).
fn apply_updates(queue: &mut VecDeque<Queued>, ck: &mut Checkpoint, version: &mut u64) -> usize {
    let mut tried = 0;
    while let Some(Queued::Update { .. }) = queue.front() {
        let Some(Queued::Update {
            version: v,
            adapter,
            reply,
        }) = queue.pop_front()
        else {
            unreachable!("the front was just matched as an update")
        };
        let result = swap_adapter(&mut ck.model, adapter.as_deref()).map(|()| {
            *version = v;
            metrics::gauge!(crate::telemetry::POLICY_VERSION).set(*version as f64);
            *version
        });
        let _ = reply.send(result);
        tried += 1;
    }
    tried
}

/// Answers the sequences a step finished; a step that failed fails everyone in it, and the
/// server goes on with an empty batch.
fn answer(
    stepped: Result<Vec<(u64, Generation)>, ModelError>,
    batch: &mut Batch<u64>,
    replies: &mut HashMap<u64, Reply<Completion>>,
    version: u64,
) {
    match stepped {
        Ok(done) => {
            for (key, generation) in done {
                if let Some(reply) = replies.remove(&key) {
                    let _ = reply.send(Ok(Completion {
                        generation,
                        version,
                    }));
                }
            }
        }
        Err(e) => {
            let detail = e.to_string();
            batch.clear_running();
            for (_, reply) in replies.drain() {
                let _ = reply.send(Err(ModelError::Input {
                    op: "generation step",
                    detail: detail.clone(),
                }));
            }
        }
    }
}

/// Takes the requests to admit now off the front of `queue`: as many as the schedule allows
/// and the KV budget holds. Into an empty batch, a request that alone needs more than the whole
/// budget could never run: it is answered with an error instead.
fn admit(
    cfg: &ServeConfig,
    model: &Qwen25Vl,
    batch: &Batch<u64>,
    queue: &mut VecDeque<Queued>,
) -> Vec<(GenerationRequest, Reply<Completion>)> {
    let budget = cfg.kv_budget_tokens(model);
    let need = |q: &Queued| match q {
        Queued::Generate { request, .. } => request.kv_tokens(),
        Queued::Update { .. } => 0,
    };
    while batch.is_empty()
        && matches!(queue.front(), Some(q @ Queued::Generate { .. }) if need(q) > budget)
    {
        if let Some(Queued::Generate { request, reply, .. }) = queue.pop_front() {
            let _ = reply.send(Err(too_large(&request, budget)));
        }
    }
    let draining = matches!(queue.front(), Some(Queued::Update { .. }));
    let allowed = admissions(cfg, batch.len(), before_barrier(queue), draining);
    let fit = within_budget(
        budget,
        batch.reserved_tokens(),
        queue.iter().take(allowed).map(need),
    );
    (0..fit)
        .map(|_| match queue.pop_front() {
            Some(Queued::Generate { request, reply, .. }) => (request, reply),
            _ => unreachable!("admissions never exceed the requests before the barrier"),
        })
        .collect()
}

fn too_large(request: &GenerationRequest, budget: usize) -> ModelError {
    ModelError::Input {
        op: "admit a generation",
        detail: format!(
            "it needs {} tokens of KV cache (prompt and max_new_tokens) but the whole budget \
             (kv_budget_bytes; `segactl --kv-budget-mib`) holds {budget}",
            request.kv_tokens()
        ),
    }
}

fn swap_adapter(model: &mut Qwen25Vl, adapter: Option<&std::path::Path>) -> Result<(), ModelError> {
    match adapter {
        Some(dir) => {
            let adapters = model.load_lora(dir)?;
            model.attach_lora(&adapters)
        }
        None => model.detach_lora(),
    }
}

/// Runs `requests` to completion on this thread under `cfg`'s schedule, all queued at once:
/// the offline twin of the server loop (benchmarks, batch scoring). Returns the generations in
/// request order and the number of forward steps taken.
pub fn run_offline(
    model: &Qwen25Vl,
    tokenizer: Option<&Tokenizer>,
    requests: Vec<GenerationRequest>,
    cfg: &ServeConfig,
) -> Result<(Vec<Generation>, usize), ModelError> {
    let n = requests.len();
    let mut queue: VecDeque<(usize, GenerationRequest)> =
        requests.into_iter().enumerate().collect();
    let mut out: Vec<Option<Generation>> = vec![None; n];
    let mut batch = cfg.new_batch(model);
    let mut steps = 0;
    let budget = cfg.kv_budget_tokens(model);
    while !queue.is_empty() || !batch.is_empty() {
        if let Some((_, r)) = queue.front().filter(|(_, r)| r.kv_tokens() > budget) {
            return Err(too_large(r, budget));
        }
        let allowed = admissions(cfg, batch.len(), queue.len(), false);
        let needs = queue.iter().take(allowed).map(|(_, r)| r.kv_tokens());
        for _ in 0..within_budget(budget, batch.reserved_tokens(), needs) {
            let (i, r) = queue
                .pop_front()
                .expect("admissions never exceed the queue");
            batch.add(model, i, r);
        }
        batch.set_prefix_capacity(budget.saturating_sub(batch.reserved_tokens()));
        for (i, g) in batch.step(model, tokenizer)? {
            out[i] = Some(g);
        }
        steps += 1;
    }
    Ok((
        out.into_iter()
            .map(|g| g.expect("every sequence finishes"))
            .collect(),
        steps,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg(scheduling: Scheduling) -> ServeConfig {
        ServeConfig {
            max_batch: 4,
            max_wait: Duration::from_millis(5),
            scheduling,
            kv_budget_bytes: ServeConfig::DEFAULT_KV_BUDGET_BYTES,
            prefix_cache: true,
        }
    }

    #[test]
    fn continuous_fills_free_slots_dynamic_waits_for_an_empty_batch() {
        let c = cfg(Scheduling::Continuous);
        assert_eq!(admissions(&c, 0, 10, false), 4);
        assert_eq!(admissions(&c, 3, 10, false), 1);
        assert_eq!(admissions(&c, 4, 10, false), 0);
        assert_eq!(admissions(&c, 1, 2, false), 2);
        let d = cfg(Scheduling::Dynamic);
        assert_eq!(admissions(&d, 0, 10, false), 4);
        assert_eq!(admissions(&d, 1, 10, false), 0);
        assert_eq!(admissions(&d, 0, 3, false), 3);
        // A pending weight update admits nothing.
        assert_eq!(admissions(&c, 0, 10, true), 0);
        assert_eq!(admissions(&d, 0, 10, true), 0);
    }

    #[test]
    fn the_budget_admits_a_prefix_of_the_queue() {
        assert_eq!(within_budget(100, 0, [30, 30, 30, 30]), 3);
        assert_eq!(within_budget(100, 40, [30, 30, 30]), 2);
        // A large request at the front holds back the small ones behind it.
        assert_eq!(within_budget(100, 40, [70, 1, 1]), 0);
        assert_eq!(within_budget(100, 120, [1]), 0);
        assert_eq!(within_budget(100, 0, []), 0);
    }

    #[test]
    fn prefix_cache_metrics_count_the_work_since_the_last_report() {
        use crate::telemetry as t;
        use metrics_util::debugging::{DebugValue, DebuggingRecorder};
        let recorder = DebuggingRecorder::new();
        let snap = recorder.snapshotter();
        let mut reported = PrefixStats::default();
        let stats = |lookups, hits, reused_tokens, evicted_blocks| PrefixStats {
            lookups,
            hits,
            reused_tokens,
            evicted_blocks,
        };
        metrics::with_local_recorder(&recorder, || {
            t::describe();
            record_prefix_cache(stats(3, 2, 64, 1), 96, &mut reported);
            record_prefix_cache(stats(5, 2, 64, 4), 32, &mut reported);
        });
        let got = snap.snapshot().into_hashmap();
        let value = |name: &str| {
            let (_, (_, help, v)) = got
                .iter()
                .find(|(k, _)| k.key().name() == name)
                .unwrap_or_else(|| panic!("{name} not emitted"));
            assert!(help.is_some(), "{name} has no description");
            match v {
                DebugValue::Counter(c) => *c as f64,
                DebugValue::Gauge(g) => g.into_inner(),
                DebugValue::Histogram(_) => panic!("{name} is a histogram"),
            }
        };
        assert_eq!(value(t::PREFIX_LOOKUPS), 5.0);
        assert_eq!(value(t::PREFIX_HITS), 2.0);
        assert_eq!(value(t::PREFIX_REUSED_TOKENS), 64.0);
        assert_eq!(value(t::PREFIX_EVICTIONS), 4.0);
        assert_eq!(value(t::PREFIX_CACHED_TOKENS), 32.0);
        assert_eq!(reported, stats(5, 2, 64, 4));
    }

    proptest::proptest! {
        #[test]
        fn the_budget_is_never_exceeded(budget in 0usize..500, reserved in 0usize..500, needs in proptest::collection::vec(0usize..200, 0..12)) {
            let fit = within_budget(budget, reserved, needs.iter().copied());
            let taken: usize = needs[..fit].iter().sum();
            // What is admitted fits in what was free (an over-budget batch admits only
            // requests that need nothing)...
            let free = budget.saturating_sub(reserved);
            proptest::prop_assert!(taken <= free);
            // ...and the next request would not have.
            if let Some(next) = needs.get(fit) {
                proptest::prop_assert!(taken + next > free);
            }
        }

        #[test]
        fn admissions_never_overfill_or_overdraw(running in 0usize..20, queued in 0usize..40, max in 1usize..17, cont: bool) {
            let c = ServeConfig {
                max_batch: max,
                max_wait: Duration::ZERO,
                scheduling: if cont { Scheduling::Continuous } else { Scheduling::Dynamic },
                kv_budget_bytes: ServeConfig::DEFAULT_KV_BUDGET_BYTES,
                prefix_cache: true,
            };
            let a = admissions(&c, running.min(max), queued, false);
            proptest::prop_assert!(a <= queued);
            proptest::prop_assert!(running.min(max) + a <= max);
        }
    }
}
