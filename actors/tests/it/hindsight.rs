//! Hindsight goal-shifting in the running actor tree: a random-policy rollout's failures
//! become D_GS relabels in `relabels.jsonl`, each verified by an independent replay, written
//! exactly once through Verifier kills, and completed on restart when a kill fell between an
//! episode's line and its relabels.

use std::collections::BTreeSet;
use std::sync::Arc;
use std::time::Duration;

use sega_actors::emulator::chaos::ChaosConfig;
use sega_actors::emulator::sim::{tasks, SimConfig};
use sega_actors::rollout::{
    self, RestartPolicy, RolloutConfig, ScriptedPolicy, SimFactory, Timeouts,
};
use sega_actors::trajectory::{read_episodes, read_jsonl, Outcome};
use sega_actors::verifier::hindsight::{self, Relabel};

fn sim() -> SimConfig {
    SimConfig {
        width: 360,
        height: 800,
        ..SimConfig::default()
    }
}

fn config(dir: &std::path::Path, suite: Vec<sega_actors::task::TaskInstance>) -> RolloutConfig {
    RolloutConfig {
        memory: None,
        run_dir: dir.to_path_buf(),
        tasks: suite,
        group_size: 1,
        workers: 4,
        screenshots: false,
        env: Arc::new(SimFactory {
            sim: sim(),
            chaos: ChaosConfig::default(),
            step_delay: Duration::from_millis(2),
        }),
        policy: Arc::new(ScriptedPolicy::Random { seed: 3 }),
        timeouts: Timeouts {
            inference: Duration::from_secs(2),
            verify: Duration::from_secs(5),
            record: Duration::from_secs(5),
            ..Timeouts::default()
        },
        restart: RestartPolicy::default(),
        learner: None,
    }
}

fn relabels(dir: &std::path::Path) -> Vec<Relabel> {
    read_jsonl::<Relabel>(&dir.join("relabels.jsonl"))
        .unwrap()
        .records
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn relabels_survive_verifier_kills_and_are_written_once() {
    let _ = crate::rollout::snapshotter();
    let suite = tasks::suite(
        17,
        2,
        &["clock".into(), "cross_app".into(), "settings".into()],
    );
    let n = suite.len();
    let dir = std::env::temp_dir().join(format!("sega-hindsight-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let handle = rollout::start(config(&dir, suite.clone())).await.unwrap();
    let peers = handle.peers.clone();
    let episodes = dir.join("episodes.jsonl");
    for i in 1..=3 {
        tokio::time::timeout(Duration::from_secs(240), handle.logged(8 * i))
            .await
            .expect("no progress");
        peers.get().verifier.expect("a verifier").kill();
    }
    let outcome = tokio::time::timeout(Duration::from_secs(300), handle.wait())
        .await
        .expect("the rollout finishes")
        .unwrap();
    assert!(outcome.restarts_by.iter().any(|(a, _, _)| a == "verifier"));
    let log = read_episodes(&episodes).unwrap();
    assert_eq!(log.records.len(), n);

    // relabels.jsonl holds exactly the relabels of the recorded episodes, each once.
    let written = relabels(&dir);
    let ids: Vec<_> = written.iter().map(|r| r.id.clone()).collect();
    let unique: BTreeSet<_> = ids.iter().cloned().collect();
    assert_eq!(ids.len(), unique.len(), "a relabel written twice");
    let expected: BTreeSet<_> = log
        .records
        .iter()
        .flat_map(hindsight::relabels)
        .map(|r| r.id)
        .collect();
    assert_eq!(unique, expected);
    assert!(!written.is_empty(), "a random policy reaches some sub-goal");
    for r in &written {
        assert_ne!(r.outcome, Outcome::Success);
        let prefix = r.trajectory.actions();
        assert!(
            hindsight::verify(&sim(), &r.task, &prefix, &r.subgoal).unwrap(),
            "{} does not replay to its sub-goal",
            r.id
        );
    }
    // Every judged episode records what it reached, successes included.
    assert!(log.records.iter().any(|r| !r.subgoals.is_empty()));

    // A kill between an episode's line and its relabels: the next recorder writes them.
    let text = std::fs::read_to_string(dir.join("relabels.jsonl")).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    let keep = lines.len() / 2;
    std::fs::write(
        dir.join("relabels.jsonl"),
        lines[..keep]
            .iter()
            .map(|l| format!("{l}\n"))
            .collect::<String>(),
    )
    .unwrap();
    let handle = rollout::start(config(&dir, suite)).await.unwrap();
    assert_eq!(handle.resumed, n);
    // Nothing is left to play: the tree may stop before a `wait` reaches it, so wait for the
    // supervisor's task itself (its Recorder started, and reconciled, before it could stop).
    tokio::time::timeout(Duration::from_secs(60), handle.join)
        .await
        .expect("the resumed rollout stops")
        .unwrap();
    let again: Vec<String> = relabels(&dir).into_iter().map(|r| r.id).collect();
    assert_eq!(again.len(), ids.len(), "restored, none twice");
    assert_eq!(again.iter().cloned().collect::<BTreeSet<_>>(), expected);
    let _ = std::fs::remove_dir_all(&dir);
}
