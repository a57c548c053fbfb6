//! The actor runtime under injected faults: every episode recorded exactly once, restarts
//! counted by cause in the metrics.

use std::collections::BTreeSet;
use std::sync::{Arc, OnceLock};
use std::time::Duration;

use metrics_util::debugging::{DebugValue, DebuggingRecorder, Snapshotter};
use sega_actors::emulator::chaos::ChaosConfig;
use sega_actors::emulator::sim::{tasks, SimConfig};
use sega_actors::rollout::{
    self, RestartPolicy, RolloutConfig, ScriptedPolicy, SimFactory, Timeouts,
};
use sega_actors::telemetry;
use sega_actors::trajectory::{read_episodes, Outcome};

pub(crate) fn snapshotter() -> &'static Snapshotter {
    static SNAP: OnceLock<Snapshotter> = OnceLock::new();
    SNAP.get_or_init(|| {
        let recorder = DebuggingRecorder::new();
        let snap = recorder.snapshotter();
        recorder
            .install()
            .expect("the test binary installs one recorder");
        snap
    })
}

fn scratch(name: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("sega-rollout-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn faults_are_restarts_not_lost_episodes() {
    let snap = snapshotter();
    let mut suite = tasks::suite(31, 4, &[]);
    suite.truncate(200);
    assert_eq!(suite.len(), 200);
    let dir = scratch("chaos");
    let chaos = ChaosConfig {
        hang_for: Duration::from_secs(3),
        slow_for: Duration::from_millis(100),
        ..ChaosConfig::uniform(0.1, 7)
    };
    let cfg = RolloutConfig {
        memory: None,
        run_dir: dir.clone(),
        tasks: suite.clone(),
        group_size: 1,
        workers: 8,
        screenshots: true,
        env: Arc::new(SimFactory {
            sim: SimConfig {
                width: 360,
                height: 800,
                ..SimConfig::default()
            },
            chaos,
            step_delay: Duration::ZERO,
        }),
        policy: Arc::new(ScriptedPolicy::Oracle),
        timeouts: Timeouts {
            step: Duration::from_millis(800),
            ..Timeouts::default()
        },
        restart: RestartPolicy {
            max_attempts: 6,
            retire_after: 12,
            ..RestartPolicy::default()
        },
        learner: None,
    };
    let handle = rollout::start(cfg).await.unwrap();
    let outcome = tokio::time::timeout(Duration::from_secs(300), handle.wait())
        .await
        .expect("the rollout finishes")
        .unwrap();

    let log = read_episodes(&dir.join("episodes.jsonl")).unwrap();
    assert!(!log.torn_tail);
    assert_eq!(log.records.len(), 200, "exactly one record per episode");
    let ids: BTreeSet<_> = log.records.iter().map(|r| r.episode_id.clone()).collect();
    assert_eq!(ids.len(), 200, "no duplicates");
    let expected: BTreeSet<_> = suite
        .iter()
        .map(|t| format!("{}#{}/0", t.template, t.index))
        .collect();
    assert_eq!(ids, expected);
    for r in &log.records {
        match r.outcome {
            Outcome::Success => {
                for s in &r.steps {
                    let shot = dir.join(s.screenshot.as_deref().unwrap());
                    assert!(shot.exists(), "{}", shot.display());
                }
            }
            Outcome::Error => assert!(r.error.as_deref().unwrap_or("").contains("given up")),
            other => panic!("{}: the oracle ended with {other:?}", r.episode_id),
        }
    }
    let successes = log
        .records
        .iter()
        .filter(|r| r.outcome == Outcome::Success)
        .count();
    assert!(successes >= 195, "{successes} successes");

    // Restarts are visible in the metrics, by cause.
    assert!(outcome.restarts > 0);
    let mut causes = BTreeSet::new();
    let mut total = 0;
    for (key, _, _, value) in snap.snapshot().into_vec() {
        if key.key().name() == telemetry::RESTARTS {
            if let DebugValue::Counter(n) = value {
                total += n;
                for l in key.key().labels() {
                    if l.key() == "cause" {
                        causes.insert(l.value().to_string());
                    }
                }
            }
        }
    }
    // Other tests in this binary share the recorder, so the metric counts at least these.
    assert!(
        total >= outcome.restarts,
        "metrics count the supervisor's restarts"
    );
    for cause in ["panic", "hang", "env_error"] {
        assert!(causes.contains(cause), "no {cause} restarts in {causes:?}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// Killing the inference, verifier and recorder actors mid-run restarts them; the run finishes
/// with every episode recorded once.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn singleton_actors_are_restarted() {
    let _ = snapshotter();
    let suite = tasks::suite(5, 1, &[]);
    let n = suite.len();
    let dir = scratch("singletons");
    let cfg = RolloutConfig {
        memory: None,
        run_dir: dir.clone(),
        tasks: suite,
        group_size: 1,
        workers: 4,
        screenshots: false,
        env: crate::small_sim_with_delay(Duration::from_millis(5)),
        policy: Arc::new(ScriptedPolicy::Oracle),
        timeouts: Timeouts {
            inference: Duration::from_secs(2),
            verify: Duration::from_secs(2),
            record: Duration::from_secs(2),
            ..Timeouts::default()
        },
        restart: RestartPolicy::default(),
        learner: None,
    };
    let handle = rollout::start(cfg).await.unwrap();
    let peers = handle.peers.clone();
    let episodes = dir.join("episodes.jsonl");
    for (i, kill) in ["inference", "verifier", "recorder"]
        .into_iter()
        .enumerate()
    {
        tokio::time::timeout(Duration::from_secs(120), handle.logged(5 * (i + 1)))
            .await
            .expect("no progress");
        let p = peers.get();
        match kill {
            "inference" => p.inference.unwrap().kill(),
            "verifier" => p.verifier.unwrap().kill(),
            _ => p.recorder.unwrap().kill(),
        }
    }
    // Inference was killed two waits ago: the live count has its restart.
    let live = handle.restarts().await.expect("the supervisor answers");
    assert!(live.iter().any(|(a, _, _)| a == "inference"), "{live:?}");
    let outcome = tokio::time::timeout(Duration::from_secs(300), handle.wait())
        .await
        .expect("the rollout finishes")
        .unwrap();
    let log = read_episodes(&episodes).unwrap();
    let ids: BTreeSet<_> = log.records.iter().map(|r| r.episode_id.clone()).collect();
    assert_eq!(log.records.len(), n);
    assert_eq!(ids.len(), n);
    let restarted: BTreeSet<_> = outcome
        .restarts_by
        .iter()
        .map(|(actor, _, _)| actor.as_str())
        .collect();
    for actor in ["inference", "verifier", "recorder"] {
        assert!(
            restarted.contains(actor),
            "{actor} not restarted: {:?}",
            outcome.restarts_by
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// A killed recorder's append may still be on the blocking pool when its successor starts and
/// the episode's retry arrives: two recorders of one log, sent the same episode at once, write
/// it once.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_recorders_of_one_log_write_an_episode_once() {
    use sega_actors::recorder::{Appended, RecorderActor, RecorderArgs, RecorderMessage};
    use sega_actors::trajectory::{EpisodeRecord, RunDir};
    let dir = scratch("two-recorders");
    let task = tasks::suite(1, 1, &["clock.".to_string()]).remove(0);
    let record = |i: usize| EpisodeRecord {
        outcome: Outcome::Failure,
        ..EpisodeRecord::draft(
            format!("{}#{i}", task.template),
            task.clone(),
            0,
            "oracle".into(),
            Vec::new(),
        )
    };
    let lines = std::sync::Arc::new(tokio::sync::watch::channel(0).0);
    let args = || RecorderArgs {
        run: RunDir::new(&dir),
        screenshots: false,
        lines: lines.clone(),
    };
    let (a, _) = ractor::Actor::spawn(None, RecorderActor, args())
        .await
        .unwrap();
    let (b, _) = ractor::Actor::spawn(None, RecorderActor, args())
        .await
        .unwrap();
    for i in 0..20 {
        let (ra, rb) = tokio::join!(
            a.call(
                |reply| RecorderMessage::Append {
                    record: Box::new(record(i)),
                    reply
                },
                None
            ),
            b.call(
                |reply| RecorderMessage::Append {
                    record: Box::new(record(i)),
                    reply
                },
                None
            )
        );
        let mut got = [ra.unwrap().unwrap().unwrap(), rb.unwrap().unwrap().unwrap()];
        got.sort_by_key(|g| *g == Appended::Duplicate);
        assert_eq!(
            got,
            [Appended::Recorded, Appended::Duplicate],
            "episode {i}"
        );
    }
    let log = read_episodes(&dir.join("episodes.jsonl")).unwrap();
    assert_eq!(log.records.len(), 20);
    a.stop(None);
    b.stop(None);
    let _ = std::fs::remove_dir_all(&dir);
}

/// A rollout stopped part-way ends at once, restarts nothing, keeps every episode it recorded
/// (each once) and can be resumed to play the rest.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stopped_rollout_keeps_what_it_recorded_and_restarts_nothing() {
    let _ = snapshotter();
    let suite = tasks::suite(6, 1, &[]);
    let n = suite.len();
    let dir = scratch("stopped");
    let cfg = |tasks| RolloutConfig {
        memory: None,
        run_dir: dir.clone(),
        tasks,
        group_size: 1,
        workers: 2,
        screenshots: false,
        // ~20 ms a step: the whole suite takes seconds, so the stop lands part-way.
        env: crate::small_sim_with_delay(Duration::from_millis(20)),
        policy: Arc::new(ScriptedPolicy::Oracle),
        timeouts: Timeouts::default(),
        restart: RestartPolicy::default(),
        learner: None,
    };
    let handle = rollout::start(cfg(suite.clone())).await.unwrap();
    tokio::time::timeout(Duration::from_secs(120), handle.logged(5))
        .await
        .expect("no progress");
    let outcome = tokio::time::timeout(Duration::from_secs(60), handle.stop())
        .await
        .expect("a stop ends the run promptly")
        .unwrap();
    assert_eq!(outcome.restarts, 0, "a stop is not a failure: {outcome:?}");
    let log = read_episodes(&dir.join("episodes.jsonl")).unwrap();
    let ids: BTreeSet<_> = log.records.iter().map(|r| r.episode_id.clone()).collect();
    assert_eq!(outcome.recorded, log.records.len());
    assert_eq!(ids.len(), log.records.len(), "each recorded once");
    assert!(
        (5..n).contains(&log.records.len()),
        "stopped part-way: {} of {n}",
        log.records.len()
    );
    // Resumed, the run plays only what is left.
    let handle = rollout::start(cfg(suite)).await.unwrap();
    assert_eq!(handle.resumed, log.records.len());
    let outcome = tokio::time::timeout(Duration::from_secs(300), handle.wait())
        .await
        .expect("the resumed rollout finishes")
        .unwrap();
    let log = read_episodes(&dir.join("episodes.jsonl")).unwrap();
    let ids: BTreeSet<_> = log.records.iter().map(|r| r.episode_id.clone()).collect();
    assert_eq!((outcome.recorded, ids.len(), log.records.len()), (n, n, n));
    let _ = std::fs::remove_dir_all(&dir);
}
