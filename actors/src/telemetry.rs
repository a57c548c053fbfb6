//! Every metric segactl emits: name, unit and help text, in one place.
//!
//! Names follow `sega_<subsystem>_<quantity>_<unit>`. The library emits through the `metrics`
//! facade; the binary installs the Prometheus exporter and calls [`describe`] once. Labels are
//! low-cardinality (an outcome, a phase, an actor kind, a cause), never an episode id.

use metrics::{describe_counter, describe_gauge, describe_histogram, Unit};

/// Episodes finished, by `outcome` (success, failure, budget_exhausted, error) and `node` (the
/// cluster node that played it, `head` for the head's own devices).
pub const EPISODES: &str = "sega_rollout_episodes_total";
/// Environment steps taken, by `node` (as for [`EPISODES`]).
pub const STEPS: &str = "sega_rollout_steps_total";
/// Fraction of finished episodes that succeeded, over the run so far.
pub const SUCCESS_RATE: &str = "sega_rollout_success_ratio";
/// Latency of one step's phases, by `phase` (env, retrieval, inference, verify, record) and,
/// for the worker's phases (all but verify), `node` (as for [`EPISODES`]).
pub const STEP_LATENCY: &str = "sega_rollout_step_phase_seconds";
/// Episodes waiting in the dispatcher's queue.
pub const QUEUE_DEPTH: &str = "sega_dispatcher_queue_depth";
/// Episodes assigned to a worker and not yet recorded.
pub const IN_FLIGHT: &str = "sega_dispatcher_in_flight";
/// Assignments retried on a fresh environment after a failure, by `cause`.
pub const RETRIES: &str = "sega_dispatcher_retries_total";
/// Whole GRPO groups requeued because a member kept failing.
pub const GROUP_REQUEUES: &str = "sega_dispatcher_group_requeues_total";
/// Actor restarts, by `actor` (worker, inference, verifier, recorder, dispatcher) and `cause`
/// (panic, hang, env_error, inference, stopped).
pub const RESTARTS: &str = "sega_supervisor_restarts_total";
/// Workers retired after failing too often.
pub const RETIRED: &str = "sega_supervisor_retired_workers";
/// Workers alive now.
pub const WORKERS: &str = "sega_supervisor_workers";
/// Bytes of env calls on the cluster wire, by `node` and `direction` (out: head to node, in:
/// node to head; the frames' payloads, not ractor_cluster's framing).
pub const CLUSTER_BYTES: &str = "sega_cluster_wire_bytes_total";
/// Node env hosts serving the head now.
pub const CLUSTER_HOSTS: &str = "sega_cluster_env_hosts";
/// Node sessions on the head, by `event` (joined, left, refused).
pub const CLUSTER_SESSIONS: &str = "sega_cluster_sessions_total";
/// Requests per inference batch.
pub const BATCH_SIZE: &str = "sega_inference_batch_size";
/// Time a request waited in the batcher before its batch ran.
pub const BATCH_WAIT: &str = "sega_inference_queue_wait_seconds";
/// The policy version the inference actor serves.
pub const POLICY_VERSION: &str = "sega_inference_policy_version";
/// Policy versions between the data a step was produced with and the newest policy.
pub const STALENESS: &str = "sega_rollout_policy_staleness";
/// Model outputs that did not parse into an action, by reason.
pub const FORMAT_FAILURES: &str = "sega_inference_format_failures_total";
/// Generation tokens the policy model produced.
pub const GENERATED_TOKENS: &str = "sega_inference_generated_tokens_total";
/// Time to swap new weights into the serving model.
pub const WEIGHT_SWAP: &str = "sega_inference_weight_swap_seconds";
/// Wall time of one model answer, queue to last token.
pub const GENERATION_LATENCY: &str = "sega_inference_generation_seconds";
/// Prompts looked up in the model thread's prefix cache.
pub const PREFIX_LOOKUPS: &str = "sega_inference_prefix_cache_lookups_total";
/// Prompts that reused at least one cached block (hit rate = hits / lookups).
pub const PREFIX_HITS: &str = "sega_inference_prefix_cache_hits_total";
/// Prompt tokens whose keys and values came from the prefix cache instead of a prefill.
pub const PREFIX_REUSED_TOKENS: &str = "sega_inference_prefix_cache_reused_tokens_total";
/// Cached prompt blocks evicted (least recently used, under the KV budget).
pub const PREFIX_EVICTIONS: &str = "sega_inference_prefix_cache_evictions_total";
/// Prompt tokens the prefix cache holds now.
pub const PREFIX_CACHED_TOKENS: &str = "sega_inference_prefix_cache_tokens";
/// Requests to an OpenAI-compatible engine, by `op` (chat, load_adapter), retries included once.
pub const ENGINE_REQUESTS: &str = "sega_inference_engine_requests_total";
/// Attempts retried after a transient engine failure, by `kind`.
pub const ENGINE_RETRIES: &str = "sega_inference_engine_retries_total";
/// Engine requests that failed for good, by `op` and `kind` (a failed adapter load among them:
/// the previous adapter keeps serving).
pub const ENGINE_ERRORS: &str = "sega_inference_engine_errors_total";
/// Time of one engine request, retries and backoff included, by `op`.
pub const ENGINE_LATENCY: &str = "sega_inference_engine_request_seconds";
/// Engine answers whose prompt token ids (vLLM's `return_token_ids`) were compared with the
/// in-process encoder's, by `result` (match, mismatch).
pub const ENGINE_PROMPT_CHECKS: &str = "sega_inference_engine_prompt_checks_total";
/// Requests `segactl serve` refused or failed, by `kind` (OpenAI's error type).
pub const SERVE_ERRORS: &str = "sega_serve_errors_total";
/// Time `segactl serve` took to answer a chat completion.
pub const SERVE_LATENCY: &str = "sega_serve_request_seconds";
/// Episodes persisted by the recorder.
pub const RECORDED: &str = "sega_recorder_episodes_total";
/// Duplicate episode reports the recorder refused (exactly-once at work).
pub const DUPLICATES: &str = "sega_recorder_duplicates_total";
/// Hindsight relabels (D_GS) written to `relabels.jsonl`, by `family` and `subgoal` (the
/// sub-goal's name within its task: a few dozen names over the suite).
pub const RELABELS: &str = "sega_verifier_relabels_total";
/// Sub-goals the Verifier found reached, by `family` and `method` (replay, probes).
pub const SUBGOALS_REACHED: &str = "sega_verifier_subgoals_reached_total";
/// SimWorld replays whose states disagreed with the episode's own probes (no sub-goal kept).
pub const REPLAY_DIVERGED: &str = "sega_verifier_replay_diverged_total";
/// Verifier time per episode, by `phase` (verify: the whole verification; replay: the
/// goal-shifting replay within it).
pub const VERIFIER_SECONDS: &str = "sega_verifier_seconds";
/// Faults injected by `--chaos`, by `kind` (panic, hang, slow, error).
pub const CHAOS: &str = "sega_chaos_faults_total";

/// Bytes glibc's malloc arenas hold from the kernel (`mallinfo2`'s `arena`).
pub const HEAP_ARENA: &str = "sega_process_heap_bytes";
/// Of those, bytes in free chunks (`fordblks`): resident until a trim gives their pages back.
pub const HEAP_FREE: &str = "sega_process_heap_free_bytes";
/// Heap trims (`malloc_trim`) the heap trimmer ran (`crate::heap`).
pub const HEAP_TRIMS: &str = "sega_process_heap_trims_total";
/// Resident bytes the trims gave back to the kernel.
pub const HEAP_RELEASED: &str = "sega_process_heap_released_bytes_total";
/// Time of one heap trim.
pub const HEAP_TRIM_LATENCY: &str = "sega_process_heap_trim_seconds";

/// Memory entries held, by `tier` (semantic, experiential_success, experiential_failure).
pub const MEMORY_ENTRIES: &str = "sega_memory_entries";
/// Memory operation latency on the memory thread, by `op` (retrieve, remember).
pub const MEMORY_LATENCY: &str = "sega_memory_op_seconds";
/// Requests per memory batch.
pub const MEMORY_BATCH: &str = "sega_memory_batch_size";
/// Memory operations that failed, by `kind`.
pub const MEMORY_ERRORS: &str = "sega_memory_errors_total";

/// Learner steps taken, by `stage` (sft, grpo).
pub const LEARNER_STEPS: &str = "sega_learner_steps_total";
/// The last step's loss, by `stage`: SFT's mean target NLL, GRPO's −J.
pub const LEARNER_LOSS: &str = "sega_learner_loss";
/// The last GRPO step's mean per-token KL(π_θ‖π_ref) (k3 estimator).
pub const LEARNER_KL: &str = "sega_learner_kl";
/// Fraction of the last GRPO step's tokens clipped, by `bound` (low: 1 − ε, high: 1 + ε_cur).
pub const LEARNER_CLIP_FRACTION: &str = "sega_learner_clip_fraction_ratio";
/// Mean reward of the last GRPO step's completions, by `component` (total, format, type, param).
pub const LEARNER_REWARD_MEAN: &str = "sega_learner_reward_mean";
/// Standard deviation of the same, by `component`.
pub const LEARNER_REWARD_STD: &str = "sega_learner_reward_std";
/// GRPO groups trained on or skipped.
pub const LEARNER_GROUPS: &str = "sega_learner_groups_total";
/// GRPO groups whose rewards were all equal (no signal, left out of the loss).
pub const LEARNER_ZERO_SPREAD: &str = "sega_learner_zero_spread_groups_total";
/// Tokens trained on per second in the last step, by `stage` (GRPO: sampling included).
pub const LEARNER_TOKENS_PER_S: &str = "sega_learner_tokens_per_second";
/// Time of a GRPO step's phases, by `phase` (sample, update).
pub const LEARNER_STEP_PHASE: &str = "sega_learner_step_phase_seconds";
/// Learner version − data version of admitted training data, by `source` (context: the rollout
/// that visited it; completion: the sampled answers).
pub const LEARNER_STALENESS: &str = "sega_learner_staleness_versions";
/// Training data dropped, by `reason` (stale: past the staleness bound; overflow: too many
/// contexts waiting).
pub const LEARNER_DROPPED: &str = "sega_learner_dropped_total";
/// Time to publish an adapter to inference (save + swap acknowledged).
pub const WEIGHT_SYNC: &str = "sega_learner_weight_sync_seconds";
/// The policy version the learner last published.
pub const LEARNER_VERSION: &str = "sega_learner_policy_version";
/// Learner failures that stopped its thread, by `kind`.
pub const LEARNER_ERRORS: &str = "sega_learner_errors_total";
/// Experiences remembered, by who wrote their reflection g(τ) (`writer` = model, rules) and
/// why the model's was not used (`fallback` = none, no_model, failed, malformed).
pub const REFLECTIONS: &str = "sega_reflections_total";
/// The round a campaign variant is in (`segactl campaign`), by `variant`.
pub const CAMPAIGN_ROUND: &str = "sega_campaign_round";
/// 1 for the campaign phase now running, 0 for the others, by `phase`.
pub const CAMPAIGN_PHASE: &str = "sega_campaign_phase";
/// Campaign phases finished, by `phase`.
pub const CAMPAIGN_PHASES: &str = "sega_campaign_phases_total";
/// Wall time of the last finished campaign phase of each kind, by `phase`.
pub const CAMPAIGN_PHASE_SECONDS: &str = "sega_campaign_phase_seconds";
/// Held-out SimWorld success of each round's model, by `variant` and `round`.
pub const CAMPAIGN_SUCCESS: &str = "sega_campaign_success_ratio";

fn describe_heap() {
    describe_gauge!(
        HEAP_ARENA,
        Unit::Bytes,
        "Bytes the malloc arenas hold from the kernel."
    );
    describe_gauge!(
        HEAP_FREE,
        Unit::Bytes,
        "Of the arenas' bytes, those in free chunks."
    );
    describe_counter!(HEAP_TRIMS, Unit::Count, "Heap trims (malloc_trim) run.");
    describe_counter!(
        HEAP_RELEASED,
        Unit::Bytes,
        "Resident bytes heap trims gave back to the kernel."
    );
    describe_histogram!(HEAP_TRIM_LATENCY, Unit::Seconds, "Time of one heap trim.");
}

/// The step phases of [`STEP_LATENCY`].
pub const PHASES: [&str; 5] = ["env", "retrieval", "inference", "verify", "record"];

/// Registers every metric's unit and help text with the installed recorder.
pub fn describe() {
    describe_heap();
    describe_counter!(EPISODES, Unit::Count, "Episodes finished, by outcome.");
    describe_counter!(STEPS, Unit::Count, "Environment steps taken.");
    describe_gauge!(
        SUCCESS_RATE,
        "Fraction of finished episodes that succeeded, over the run so far."
    );
    describe_histogram!(
        STEP_LATENCY,
        Unit::Seconds,
        "Latency of one step's phases: env, retrieval, inference, verify, record."
    );
    describe_gauge!(
        QUEUE_DEPTH,
        Unit::Count,
        "Episodes waiting in the dispatcher's queue."
    );
    describe_gauge!(
        IN_FLIGHT,
        Unit::Count,
        "Episodes assigned and not yet recorded."
    );
    describe_counter!(
        RETRIES,
        Unit::Count,
        "Assignments retried on a fresh environment, by cause."
    );
    describe_counter!(
        GROUP_REQUEUES,
        Unit::Count,
        "GRPO groups requeued whole because a member kept failing."
    );
    describe_counter!(RESTARTS, Unit::Count, "Actor restarts, by actor and cause.");
    describe_gauge!(
        RETIRED,
        Unit::Count,
        "Workers retired after failing too often."
    );
    describe_gauge!(WORKERS, Unit::Count, "Environment workers alive.");
    describe_counter!(
        CLUSTER_BYTES,
        Unit::Bytes,
        "Bytes of env calls on the cluster wire, by node and direction."
    );
    describe_gauge!(
        CLUSTER_HOSTS,
        Unit::Count,
        "Node env hosts serving the head."
    );
    describe_counter!(
        CLUSTER_SESSIONS,
        Unit::Count,
        "Node sessions on the head, by event (joined, left, refused)."
    );
    describe_histogram!(BATCH_SIZE, Unit::Count, "Requests per inference batch.");
    describe_histogram!(
        BATCH_WAIT,
        Unit::Seconds,
        "Time a request waited in the batcher before its batch ran."
    );
    describe_gauge!(
        POLICY_VERSION,
        "The policy version the inference actor serves."
    );
    describe_histogram!(
        STALENESS,
        "Policy versions between a step's data and the newest policy."
    );
    describe_counter!(
        FORMAT_FAILURES,
        Unit::Count,
        "Model outputs that did not parse into an action, by kind (recorded, played as wait)."
    );
    describe_counter!(
        GENERATED_TOKENS,
        Unit::Count,
        "Tokens generated by the policy model."
    );
    describe_histogram!(
        WEIGHT_SWAP,
        Unit::Seconds,
        "Time to swap published weights into the serving model, queue barrier included."
    );
    describe_histogram!(
        GENERATION_LATENCY,
        Unit::Seconds,
        "Time from a step's request to the model's full answer (prompt build, queue, decode)."
    );
    describe_counter!(
        PREFIX_LOOKUPS,
        Unit::Count,
        "Prompts looked up in the model thread's prefix cache."
    );
    describe_counter!(
        PREFIX_HITS,
        Unit::Count,
        "Prompts that reused at least one cached prefix block (hit rate: hits / lookups)."
    );
    describe_counter!(
        PREFIX_REUSED_TOKENS,
        Unit::Count,
        "Prompt tokens whose keys and values came from the prefix cache, not a prefill."
    );
    describe_counter!(
        PREFIX_EVICTIONS,
        Unit::Count,
        "Cached prefix blocks evicted (least recently used, under the KV budget)."
    );
    describe_gauge!(
        PREFIX_CACHED_TOKENS,
        Unit::Count,
        "Prompt tokens the prefix cache holds now."
    );
    describe_counter!(
        ENGINE_REQUESTS,
        Unit::Count,
        "Requests to the OpenAI-compatible engine, by op."
    );
    describe_counter!(
        ENGINE_RETRIES,
        Unit::Count,
        "Engine attempts retried after a transient failure, by kind."
    );
    describe_counter!(
        ENGINE_ERRORS,
        Unit::Count,
        "Engine requests that failed after their retries, by op and kind."
    );
    describe_histogram!(
        ENGINE_LATENCY,
        Unit::Seconds,
        "One engine request, retries and backoff included, by op."
    );
    describe_counter!(
        ENGINE_PROMPT_CHECKS,
        Unit::Count,
        "Engine prompt token ids compared with the in-process encoder's, by result."
    );
    describe_counter!(
        SERVE_ERRORS,
        Unit::Count,
        "Requests segactl serve refused or failed, by kind."
    );
    describe_histogram!(
        SERVE_LATENCY,
        Unit::Seconds,
        "Time segactl serve took to answer a chat completion."
    );
    describe_counter!(RECORDED, Unit::Count, "Episodes persisted by the recorder.");
    describe_counter!(
        DUPLICATES,
        Unit::Count,
        "Duplicate episode reports refused by the recorder."
    );
    describe_counter!(
        RELABELS,
        Unit::Count,
        "Hindsight relabels (D_GS) written, by family and sub-goal."
    );
    describe_counter!(
        SUBGOALS_REACHED,
        Unit::Count,
        "Sub-goals the verifier found reached, by family and method (replay, probes)."
    );
    describe_counter!(
        REPLAY_DIVERGED,
        Unit::Count,
        "SimWorld replays that disagreed with the episode's probes (nothing relabelled)."
    );
    describe_histogram!(
        VERIFIER_SECONDS,
        Unit::Seconds,
        "Verifier time per episode, by phase (verify: all of it; replay: the goal-shifting replay)."
    );
    describe_counter!(CHAOS, Unit::Count, "Faults injected by --chaos, by kind.");
    describe_gauge!(MEMORY_ENTRIES, Unit::Count, "Memory entries held, by tier.");
    describe_histogram!(
        MEMORY_LATENCY,
        Unit::Seconds,
        "Memory operation latency on the memory thread, by op (retrieve, remember)."
    );
    describe_histogram!(MEMORY_BATCH, Unit::Count, "Requests per memory batch.");
    describe_counter!(
        MEMORY_ERRORS,
        Unit::Count,
        "Memory operations that failed, by kind."
    );
    describe_counter!(
        LEARNER_STEPS,
        Unit::Count,
        "Learner steps taken, by stage (sft, grpo)."
    );
    describe_gauge!(
        LEARNER_LOSS,
        "The last learner step's loss, by stage: SFT mean target NLL, GRPO -J."
    );
    describe_gauge!(
        LEARNER_KL,
        "Mean per-token KL(pi_theta || pi_ref) of the last GRPO step (k3 estimator)."
    );
    describe_gauge!(
        LEARNER_CLIP_FRACTION,
        "Fraction of the last GRPO step's tokens clipped, by bound (low 1-eps, high 1+eps_cur)."
    );
    describe_gauge!(
        LEARNER_REWARD_MEAN,
        "Mean reward of the last GRPO step's completions, by component (total, format, type, param)."
    );
    describe_gauge!(
        LEARNER_REWARD_STD,
        "Standard deviation of the last GRPO step's rewards, by component."
    );
    describe_counter!(
        LEARNER_GROUPS,
        Unit::Count,
        "GRPO groups sampled and scored."
    );
    describe_counter!(
        LEARNER_ZERO_SPREAD,
        Unit::Count,
        "GRPO groups whose rewards were all equal (left out of the loss)."
    );
    describe_gauge!(
        LEARNER_TOKENS_PER_S,
        "Tokens trained on per second in the last step, by stage (GRPO includes sampling)."
    );
    describe_histogram!(
        LEARNER_STEP_PHASE,
        Unit::Seconds,
        "Time of a GRPO step's phases: sample (on the model server), update (learner)."
    );
    describe_histogram!(
        LEARNER_STALENESS,
        "Learner version minus data version of admitted training data, by source (context, completion)."
    );
    describe_counter!(
        LEARNER_DROPPED,
        Unit::Count,
        "Training data dropped, by reason (stale, overflow)."
    );
    describe_histogram!(
        WEIGHT_SYNC,
        Unit::Seconds,
        "Time to publish an adapter to inference: save, swap, acknowledgement."
    );
    describe_gauge!(
        LEARNER_VERSION,
        "The policy version the learner last published."
    );
    describe_counter!(
        LEARNER_ERRORS,
        Unit::Count,
        "Learner failures that stopped its thread, by kind."
    );
    describe_counter!(
        REFLECTIONS,
        Unit::Count,
        "Experiences remembered, by who wrote their reflection and why the model's was not used."
    );
    describe_gauge!(
        CAMPAIGN_ROUND,
        Unit::Count,
        "The round a campaign variant is in."
    );
    describe_gauge!(
        CAMPAIGN_PHASE,
        Unit::Count,
        "1 for the campaign phase now running, 0 for the others."
    );
    describe_counter!(
        CAMPAIGN_PHASES,
        Unit::Count,
        "Campaign phases finished, by phase."
    );
    describe_gauge!(
        CAMPAIGN_PHASE_SECONDS,
        Unit::Seconds,
        "Wall time of the last finished campaign phase of each kind."
    );
    describe_gauge!(
        CAMPAIGN_SUCCESS,
        "Held-out SimWorld success of each round's model, by variant and round."
    );
}

/// Histogram buckets for the Prometheus exporter: latency in seconds.
pub const LATENCY_BUCKETS: &[f64] = &[
    0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0,
];

/// Histogram buckets for batch sizes.
pub const BATCH_BUCKETS: &[f64] = &[1.0, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 16.0, 24.0, 32.0, 64.0];

/// Histogram buckets for policy staleness, in versions.
pub const STALENESS_BUCKETS: &[f64] = &[0.0, 1.0, 2.0, 4.0, 8.0];

/// Histogram buckets for a learner step's phases: from a tiny model's sampling (0.1 s) to a
/// GRPO update of a full batch on CPU (minutes).
pub const LEARNER_PHASE_BUCKETS: &[f64] = &[
    0.01, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 25.0, 50.0, 100.0, 250.0, 500.0, 1000.0,
];
