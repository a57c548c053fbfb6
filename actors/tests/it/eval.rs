//! Evaluation: fixtures built from SimWorld in every released format, read back by the loaders,
//! scored by the oracle (100%), the random policy (its expected floor) and predictions files;
//! malformed files named in errors; the held-out online suite disjoint from training seeds.

use std::path::PathBuf;
use std::sync::{Arc, OnceLock};

use sega_actors::action::Action;
use sega_actors::emulator::sim::apps::Realism;
use sega_actors::emulator::sim::{tasks, SimConfig};
use sega_actors::eval::fixtures::{self, FixtureConfig, RecordedEpisode};
use sega_actors::eval::metrics::Rules;
use sega_actors::eval::offline::{self, Agent, Predictions};
use sega_actors::eval::online::{self, Exclusions, Horizon};
use sega_actors::eval::{Bench, EvalError};
use sega_actors::inference::policy::RandomPolicy;
use sega_actors::rollout::ScriptedPolicy;

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("sega-eval-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn small_sim() -> SimConfig {
    SimConfig {
        width: 360,
        height: 800,
        realism: Realism::none(),
    }
}

/// Oracle episodes and the fixtures written from them, built once per test binary.
fn fixtures() -> &'static (Vec<RecordedEpisode>, PathBuf) {
    static F: OnceLock<(Vec<RecordedEpisode>, PathBuf)> = OnceLock::new();
    F.get_or_init(|| {
        let cfg = FixtureConfig {
            sim: small_sim(),
            templates: [
                "settings.wifi",
                "contacts.add",
                "notes.create",
                "files.delete",
            ]
            .map(String::from)
            .to_vec(),
            per_template: 1,
        };
        let eps = fixtures::record(&cfg).unwrap();
        assert!(
            eps.len() >= 3,
            "the oracle completes most fixture tasks: {}",
            eps.len()
        );
        let dir = scratch("fixtures");
        let s = sega_actors::eval::export::write_all(&dir, &eps).unwrap();
        assert!(s.screenspot_samples >= 5, "{s:?}");
        assert!(
            s.android_control_episodes >= 3 && s.odyssey_episodes >= 1,
            "{s:?}"
        );
        (eps, dir)
    })
}

fn load(bench: Bench) -> sega_actors::eval::Dataset {
    let (_, dir) = fixtures();
    let sub = match bench {
        Bench::ScreenSpot => "screenspot",
        Bench::AndroidControlLow | Bench::AndroidControlHigh => "android_control",
        Bench::GuiOdyssey => "guiodyssey",
    };
    bench.load(&dir.join(sub)).unwrap()
}

#[test]
fn oracle_replay_scores_full_marks_on_every_benchmark() {
    for bench in Bench::ALL {
        let ds = load(bench);
        assert!(!ds.steps.is_empty(), "{bench}");
        let rules = Rules::preset(bench.default_rules()).unwrap();
        let r = offline::evaluate(&ds, Agent::Replay, &rules).unwrap();
        for (col, v) in r.columns() {
            if let Some(v) = v {
                assert_eq!(v, 100.0, "{bench} {col}");
            }
        }
        assert_eq!(r.total.success, r.total.steps, "{bench}");
        if bench.has_episodes() {
            assert_eq!(r.episodes_succeeded, r.episodes, "{bench}");
        }
        // The strict rule too: every ground-truth tap lies in its own target box.
        if bench != Bench::GuiOdyssey {
            let strict = Rules::preset("strict").unwrap();
            let s = offline::evaluate(&ds, Agent::Replay, &strict).unwrap();
            assert_eq!(
                s.total.grounding_ok, s.total.grounding_steps,
                "{bench} strict"
            );
        }
    }
}

#[test]
fn loaders_recover_what_the_oracle_did() {
    let (eps, _) = fixtures();
    // AndroidControl keeps every action but the final `complete`, in pixels then back.
    let ac = load(Bench::AndroidControlLow);
    let want: usize = eps.iter().map(|e| e.steps.len() - 1).sum();
    assert_eq!(ac.steps.len(), want);
    for s in &ac.steps {
        assert!(
            s.ui.as_ref().is_some_and(|u| !u.is_empty()),
            "{} has its tree",
            s.id
        );
        if matches!(s.target, Action::Click { .. }) {
            let b = s.target_box.expect("a click lands on an a11y node");
            assert!(b.contains(s.target.point().unwrap()), "{}", s.id);
        }
        assert_ne!(s.instruction, s.goal, "low level gets the step instruction");
    }
    let high = load(Bench::AndroidControlHigh);
    assert!(high.steps.iter().all(|s| s.instruction == s.goal));

    // GUIOdyssey: scrolls come back in our convention, every other action as recorded.
    let od = load(Bench::GuiOdyssey);
    for s in &od.steps {
        let (ep, k) = s.id.rsplit_once('-').unwrap();
        let rec = eps.iter().find(|e| e.id == ep).unwrap();
        let k: usize = k.parse().unwrap();
        match (&rec.steps[k].action, &s.target) {
            (Action::Scroll { direction: a, .. }, Action::Scroll { direction: b, .. }) => {
                assert_eq!(a, b)
            }
            (Action::Click { x, y }, Action::Click { x: lx, y: ly }) => {
                assert!((x - lx).abs() <= 5e-4 && (y - ly).abs() <= 5e-4)
            }
            (a, b) => assert_eq!(a.kind(), b.kind()),
        }
    }
    let ss = load(Bench::ScreenSpot);
    assert!(ss.steps.iter().all(|s| s.group.starts_with("mobile/")));
    assert!(ss.steps.iter().all(|s| s.width == 360 && s.height == 800));
}

#[test]
fn random_policy_lands_near_its_expected_floor() {
    let ds = load(Bench::ScreenSpot);
    let rules = Rules::preset("screenspot").unwrap();
    let floor = offline::random_grounding_floor(&ds, &rules).unwrap();
    let mut acc = Vec::new();
    for seed in 0..20 {
        let mut p = RandomPolicy::new(seed);
        let r = offline::evaluate(&ds, Agent::Policy(&mut p), &rules).unwrap();
        acc.push(r.total.grounding_accuracy().unwrap());
        assert!(r.total.type_accuracy().unwrap() < 60.0);
    }
    let mean = acc.iter().sum::<f64>() / acc.len() as f64;
    // 20 seeds x n samples, each a Bernoulli(p): a 5-sigma band around the expectation.
    let n = (ds.steps.len() * acc.len()) as f64;
    let p = floor / 100.0;
    let band = 100.0 * 5.0 * (p * (1.0 - p) / n).sqrt() + 100.0 / n;
    assert!(
        (mean - floor).abs() <= band,
        "mean {mean:.2}% vs floor {floor:.2}% ± {band:.2}"
    );
    assert!(floor < 5.0, "the floor is low: {floor:.2}%");
}

#[test]
fn predictions_score_like_replay_and_bad_lines_are_misses() {
    let ds = load(Bench::GuiOdyssey);
    let rules = Rules::preset("guiodyssey").unwrap();
    let gt = offline::ground_truth_jsonl(&ds);
    let mut lines: Vec<String> = gt.lines().map(String::from).collect();
    let n = lines.len();
    assert!(n >= 3);
    let dropped = lines.remove(1);
    let broken_id = ds.steps[2].id.clone();
    lines[1] = format!("{{\"id\": \"{broken_id}\", \"action\": {{\"type\": \"click\"}}}}");
    lines.push("{ not json".into());
    lines.push("{\"id\": \"no-such-step\", \"action\": {\"type\": \"wait\"}}".into());
    let p = Predictions::parse(&lines.join("\n"));
    let r = offline::evaluate(&ds, Agent::Predictions(&p), &rules).unwrap();
    assert_eq!(r.total.steps, n as u64);
    assert_eq!(r.total.success, n as u64 - 2, "one missing, one unparsable");
    assert_eq!(r.missing, 2);
    assert_eq!(r.unparsable.len(), 2);
    assert_eq!(r.unknown_ids, 1);
    let broken = r.results.iter().find(|s| s.id == broken_id).unwrap();
    assert!(
        broken
            .verdict
            .reason
            .contains("unparsable prediction (line 2)"),
        "{broken:?}"
    );
    assert!(dropped.contains(&ds.steps[1].id));
    let out = scratch("pred-report");
    let files = r.write(&out).unwrap();
    let steps_csv = std::fs::read_to_string(&files[2]).unwrap();
    assert_eq!(steps_csv.lines().count(), n + 1);
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&files[0]).unwrap()).unwrap();
    assert_eq!(json["unparsable"].as_array().unwrap().len(), 2);
}

fn expect_field_error(err: EvalError, file: &str, field: &str) {
    let msg = err.to_string();
    assert!(msg.contains(file) && msg.contains(field), "{msg}");
}

#[test]
fn malformed_datasets_name_the_file_and_field() {
    let (eps, _) = fixtures();
    let dir = scratch("malformed");
    // ScreenSpot: a box with three numbers.
    let ss = dir.join("ss");
    sega_actors::eval::screenspot::write(&ss, &eps[..1]).unwrap();
    let path = ss.join("screenspot_mobile.json");
    let mut doc: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
    doc[0]["bbox"] = serde_json::json!([1, 2, 3]);
    std::fs::write(&path, doc.to_string()).unwrap();
    expect_field_error(
        Bench::ScreenSpot.load(&ss).unwrap_err(),
        "screenspot_mobile.json",
        "entry 0: bbox",
    );
    // GUIOdyssey: a step without its action.
    let od = dir.join("od");
    sega_actors::eval::odyssey::write(&od, &eps[..1]).unwrap();
    let anno = od.join("annotations").join(format!("{}.json", eps[0].id));
    let mut doc: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&anno).unwrap()).unwrap();
    doc["steps"][0].as_object_mut().unwrap().remove("action");
    std::fs::write(&anno, doc.to_string()).unwrap();
    expect_field_error(
        Bench::GuiOdyssey.load(&od).unwrap_err(),
        &format!("{}.json", eps[0].id),
        "steps[0]: action",
    );
    // AndroidControl: a flipped bit inside the compressed shard.
    let ac = dir.join("ac");
    sega_actors::eval::android_control::write(&ac, &eps[..1]).unwrap();
    let shard = ac.join("android_control-00000-of-00001");
    let raw = std::fs::read(&shard).unwrap();
    let mut plain = Vec::new();
    std::io::Read::read_to_end(&mut flate2::read::GzDecoder::new(&raw[..]), &mut plain).unwrap();
    let mid = plain.len() / 2;
    plain[mid] ^= 0x40;
    let mut gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
    std::io::Write::write_all(&mut gz, &plain).unwrap();
    std::fs::write(&shard, gz.finish().unwrap()).unwrap();
    expect_field_error(
        Bench::AndroidControlLow.load(&ac).unwrap_err(),
        "android_control-00000-of-00001",
        "CRC",
    );
    // And a directory with nothing in it.
    let empty = scratch("empty");
    expect_field_error(
        Bench::ScreenSpot.load(&empty).unwrap_err(),
        "empty",
        "screenspot_",
    );
}

#[test]
fn heldout_suite_is_disjoint_from_training_suites() {
    let exclude = Exclusions::standard();
    let (held, _) = online::heldout_suite(0, 3, &[], &exclude);
    assert_eq!(held.len(), 3 * tasks::all().len());
    let train: std::collections::HashSet<u64> = (0..4u64)
        .flat_map(|s| tasks::suite(s, 50, &[]))
        .map(|t| t.seed)
        .collect();
    assert!(held.iter().all(|t| !train.contains(&t.seed)));
    assert!(held.iter().all(|t| !exclude.excludes(t)));
    // Every training instance is recognised as one, whatever its index.
    for t in tasks::suite(65_535, 3, &["contacts.".into()]) {
        assert!(exclude.excludes(&t), "{} {}", t.template, t.seed);
    }
    // Excluding the held-out suite's own seed leaves nothing: candidates really are checked.
    let own = Exclusions {
        suite_seeds: vec![online::HELDOUT_NAMESPACE..=online::HELDOUT_NAMESPACE],
        seeds: Default::default(),
    };
    let (none, dropped) = online::heldout_suite(0, 2, &["settings.wifi".into()], &own);
    assert!(none.is_empty() && dropped > 0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn online_suite_reports_family_and_horizon() {
    let sim = small_sim();
    let filters: Vec<String> = ["settings.wifi", "contacts.add"].map(String::from).to_vec();
    let (tasks, dropped) = online::heldout_suite(1, 1, &filters, &Exclusions::standard());
    let dir = scratch("online");
    let report = online::run(online::OnlineConfig {
        sim,
        tasks: tasks.clone(),
        suite_seed: online::HELDOUT_NAMESPACE ^ 1,
        dropped_as_training: dropped,
        workers: 2,
        policy: Arc::new(ScriptedPolicy::Oracle),
        run_dir: dir.join("run"),
    })
    .await
    .unwrap();
    assert_eq!(report.total.episodes, tasks.len() as u64);
    assert_eq!(
        report.total.success,
        report.total.episodes,
        "{}",
        report.table()
    );
    let by_h: u64 = report.by_horizon.values().map(|r| r.episodes).sum();
    assert_eq!(by_h, report.total.episodes);
    assert!(!report.by_horizon.contains_key(&Horizon::Unknown));
    assert_eq!(report.by_family.len(), 2);
    // The oracle reaches every sub-goal of the instances it solves (none holds at the start).
    assert!(report.subgoals.episodes > 0, "{}", report.table());
    assert_eq!(report.subgoals.success, report.subgoals.episodes);
    let files = report.write(&dir).unwrap();
    assert!(std::fs::read_to_string(&files[1])
        .unwrap()
        .contains("horizon"));
}
