//! TTME's long-term memory: the paper's formulas against hand-computed values, durability
//! (reopen, torn writes, inserts never lost), the Memory actor surviving a crash, and a
//! rollout whose memory is killed mid-run.

use std::collections::{BTreeSet, HashMap};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use image::{Rgba, RgbaImage};
use proptest::prelude::*;
use ractor::Actor;
use sega_actors::action::Action;
use sega_actors::emulator::sim::tasks;
use sega_actors::memory::actor::{MemoryActor, MemoryArgs, MemoryMessage};
use sega_actors::memory::bank::{MemoryBank, MemoryConfig};
use sega_actors::memory::encoders::{
    HashedNgramEncoder, ImageEncoder, MemoryError, ScreenDescriptorEncoder, TextEncoder,
};
use sega_actors::memory::episodic::{window_start, EpisodicWindow};
use sega_actors::memory::experiential::{ExperienceDraft, Strategy};
use sega_actors::memory::MemoryContext;
use sega_actors::observation::Observation;
use sega_actors::rollout::{
    self, MemorySetup, RestartPolicy, RolloutConfig, ScriptedPolicy, Timeouts,
};
use sega_actors::trajectory::read_episodes;

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("sega-memory-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

/// φ for tests: a fixed table, so every score can be computed by hand.
struct Table {
    dim: usize,
    rows: HashMap<String, Vec<f32>>,
}

impl TextEncoder for Table {
    fn dim(&self) -> usize {
        self.dim
    }
    #[allow(clippy::result_large_err)] // the trait's error type
    fn encode_batch(&self, texts: &[&str]) -> Result<Vec<Vec<f32>>, MemoryError> {
        texts
            .iter()
            .map(|t| {
                self.rows
                    .get(*t)
                    .cloned()
                    .ok_or_else(|| MemoryError::Invalid(format!("no test vector for {t:?}")))
            })
            .collect()
    }
    fn name(&self) -> &str {
        "test-table"
    }
}

/// ψ for tests: the colour of the top-left pixel, normalised.
struct Colour;

impl ImageEncoder for Colour {
    fn dim(&self) -> usize {
        3
    }
    fn encode_batch(&self, images: &[&RgbaImage]) -> Result<Vec<Vec<f32>>, MemoryError> {
        Ok(images
            .iter()
            .map(|img| {
                let p = img.get_pixel(0, 0).0;
                let v = [p[0] as f32, p[1] as f32, p[2] as f32];
                let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt().max(1e-9);
                v.iter().map(|x| x / n).collect()
            })
            .collect())
    }
    fn name(&self) -> &str {
        "test-colour"
    }
}

fn shot(r: u8, g: u8, b: u8) -> Arc<RgbaImage> {
    Arc::new(RgbaImage::from_pixel(2, 2, Rgba([r, g, b, 255])))
}

const RULES: &str = r#"
[[rule]]
when = "A"
text = "rule about A"
[[rule]]
when = "B"
text = "rule about B"
[[rule]]
when = "C"
text = "rule about C"
"#;

fn table() -> Arc<Table> {
    let rows = [
        ("A", vec![1.0, 0.0]),
        ("B", vec![0.6, 0.8]),
        ("C", vec![0.0, 1.0]),
    ];
    Arc::new(Table {
        dim: 2,
        rows: rows.into_iter().map(|(k, v)| (k.to_string(), v)).collect(),
    })
}

fn config(dir: &std::path::Path, k: usize, strategy: Strategy) -> MemoryConfig {
    std::fs::create_dir_all(dir).unwrap();
    let rules = dir.with_extension("rules.toml");
    std::fs::write(&rules, RULES).unwrap();
    MemoryConfig {
        dir: dir.to_path_buf(),
        semantic_k: k,
        experiential_k: k,
        lambda: 0.7,
        strategy,
        rules: Some(rules),
        ..MemoryConfig::default()
    }
}

fn draft(episode: &str, instruction: &str, success: bool, colour: [f32; 3]) -> ExperienceDraft {
    let n = colour.iter().map(|x| x * x).sum::<f32>().sqrt();
    ExperienceDraft {
        episode_id: episode.into(),
        template: "t".into(),
        instruction: instruction.into(),
        success,
        score: if success { 1.0 } else { 0.0 },
        summary: format!("summary of {episode}"),
        trajectory: vec!["wait".into()],
        policy: "test".into(),
        task_key: colour.iter().map(|x| x / n).collect(),
        written_by: Default::default(),
    }
}

/// e0: φ "A" = (1, 0), ψ red, success; e1: φ "B" = (0.6, 0.8), ψ green, failure;
/// e2: φ "C" = (0, 1), ψ yellow = (1, 1, 0)/√2, success.
fn three_experiences() -> Vec<ExperienceDraft> {
    vec![
        draft("e0", "A", true, [1.0, 0.0, 0.0]),
        draft("e1", "B", false, [0.0, 1.0, 0.0]),
        draft("e2", "C", true, [1.0, 1.0, 0.0]),
    ]
}

fn ranked(ctx: &[sega_actors::memory::Retrieved]) -> Vec<(String, f32)> {
    ctx.iter().map(|r| (r.text.clone(), r.score)).collect()
}

fn assert_ranked(got: &[sega_actors::memory::Retrieved], want: &[(&str, f32)]) {
    let got = ranked(got);
    assert_eq!(got.len(), want.len(), "{got:?}");
    for ((gt, gs), (wt, ws)) in got.iter().zip(want) {
        assert_eq!(gt, wt, "{got:?}");
        assert!((gs - ws).abs() < 1e-5, "{gt}: {gs} vs {ws}");
    }
}

#[test]
fn semantic_scores_are_cosines_of_phi() {
    let dir = scratch("semantic");
    let mut bank =
        MemoryBank::open(config(&dir, 2, Strategy::TopK), table(), Arc::new(Colour)).unwrap();
    assert_eq!(bank.stats().semantic_seeded, 3);
    // Q = "B" = (0.6, 0.8): cos with A = 0.6, B = 1, C = 0.8.
    let (ctx, _) = bank.retrieve("B", &shot(255, 0, 0)).unwrap();
    assert_ranked(
        &ctx.semantic,
        &[("rule about B", 1.0), ("rule about C", 0.8)],
    );
    let (ctx, _) = bank.retrieve("A", &shot(255, 0, 0)).unwrap();
    assert_ranked(
        &ctx.semantic,
        &[("rule about A", 1.0), ("rule about B", 0.6)],
    );
}

#[test]
fn experiential_scores_follow_the_hybrid_formula_and_strategies() {
    let dir = scratch("experiential");
    let mut bank =
        MemoryBank::open(config(&dir, 3, Strategy::TopK), table(), Arc::new(Colour)).unwrap();
    bank.remember(three_experiences()).unwrap();
    // Q = "A" = (1, 0), o_t red = (1, 0, 0), λ = 0.7:
    //   S(e0) = 0.7·1   + 0.3·1     = 1.0
    //   S(e1) = 0.7·0.6 + 0.3·0     = 0.42
    //   S(e2) = 0.7·0   + 0.3·(1/√2) = 0.212132
    let (ctx, psi) = bank.retrieve("A", &shot(255, 0, 0)).unwrap();
    assert_eq!(psi, vec![1.0, 0.0, 0.0]);
    let s2 = 0.3 / 2f32.sqrt();
    assert_ranked(
        &ctx.experiential,
        &[
            ("summary of e0", 1.0),
            ("summary of e1", 0.42),
            ("summary of e2", s2),
        ],
    );
    assert_eq!(
        ctx.experiential
            .iter()
            .map(|r| r.success)
            .collect::<Vec<_>>(),
        vec![Some(true), Some(false), Some(true)]
    );
    drop(bank);

    // Success-only drops e1; mixed with a 1/3 share and K = 2 keeps one of each side.
    let mut bank = MemoryBank::open(
        config(&dir, 3, Strategy::SuccessOnly),
        table(),
        Arc::new(Colour),
    )
    .unwrap();
    let (ctx, _) = bank.retrieve("A", &shot(255, 0, 0)).unwrap();
    assert_ranked(
        &ctx.experiential,
        &[("summary of e0", 1.0), ("summary of e2", s2)],
    );
    drop(bank);
    let mut bank = MemoryBank::open(
        config(
            &dir,
            2,
            Strategy::Mixed {
                success_share: 0.34,
            },
        ),
        table(),
        Arc::new(Colour),
    )
    .unwrap();
    // Q = "C" = (0, 1), o_t green: S(e0) = 0, S(e1) = 0.7·0.8 + 0.3 = 0.86, S(e2) = 0.7 + 0.3/√2.
    let (ctx, _) = bank.retrieve("C", &shot(0, 255, 0)).unwrap();
    assert_ranked(
        &ctx.experiential,
        &[("summary of e2", 0.7 + s2), ("summary of e1", 0.86)],
    );
    drop(bank);
    // λ moves the balance: at λ = 0 only the screen counts.
    let mut cfg = config(&dir, 1, Strategy::TopK);
    cfg.lambda = 0.0;
    let mut bank = MemoryBank::open(cfg, table(), Arc::new(Colour)).unwrap();
    let (ctx, _) = bank.retrieve("A", &shot(0, 255, 0)).unwrap();
    assert_ranked(&ctx.experiential, &[("summary of e1", 1.0)]);
}

#[test]
fn the_mixed_strategy_fills_a_short_side() {
    let dir = scratch("mixed-fill");
    let mut bank = MemoryBank::open(
        config(&dir, 3, Strategy::Mixed { success_share: 0.0 }),
        table(),
        Arc::new(Colour),
    )
    .unwrap();
    bank.remember(three_experiences()).unwrap();
    // All three slots go to failures, but only one exists: successes fill the rest.
    let (ctx, _) = bank.retrieve("A", &shot(255, 0, 0)).unwrap();
    let texts: Vec<_> = ranked(&ctx.experiential).into_iter().map(|x| x.0).collect();
    assert_eq!(texts, ["summary of e0", "summary of e1", "summary of e2"]);
}

fn obs(package: &str) -> Observation {
    Observation {
        screenshot: shot(0, 0, 0),
        ui: None,
        foreground: Some(package.into()),
        time_ms: 0,
    }
}

#[test]
fn the_episodic_window_keeps_the_last_h_transitions() {
    let mut w = EpisodicWindow::new(10);
    let a = obs("com.android.settings");
    let b = obs("com.android.deskclock");
    for _ in 0..12 {
        w.push(&a, &Action::Wait, &b);
    }
    // At t = 13, C^epi = m_ε..m_12 with ε = max(1, 13 − 10) = 3.
    let ctx = w.context();
    assert_eq!(w.recorded(), 12);
    assert_eq!(window_start(13, 10), 3);
    assert_eq!(
        ctx.iter().map(|m| m.step).collect::<Vec<_>>(),
        (3..=12).collect::<Vec<_>>()
    );
    assert_eq!(ctx[0].before, "Settings");
    assert_eq!(ctx[0].after, "Deskclock");
    assert_eq!(ctx[0].action, "wait");
    let mut short = EpisodicWindow::new(10);
    short.push(&a, &Action::NavigateBack, &b);
    assert_eq!(short.context().len(), 1, "fewer than H: everything so far");
}

#[test]
fn a_reopened_memory_answers_the_same_and_a_torn_tail_loses_one_entry() {
    let dir = scratch("reopen");
    let mut bank =
        MemoryBank::open(config(&dir, 3, Strategy::TopK), table(), Arc::new(Colour)).unwrap();
    bank.remember(three_experiences()).unwrap();
    let (before, _) = bank.retrieve("B", &shot(0, 255, 0)).unwrap();
    drop(bank);
    let mut bank =
        MemoryBank::open(config(&dir, 3, Strategy::TopK), table(), Arc::new(Colour)).unwrap();
    let (after, _) = bank.retrieve("B", &shot(0, 255, 0)).unwrap();
    assert_eq!(before, after);
    drop(bank);

    // A write cut off in the middle of the last experience's line.
    let log = dir.join("experiential.jsonl");
    let text = std::fs::read_to_string(&log).unwrap();
    std::fs::write(&log, &text[..text.len() - 20]).unwrap();
    let bank =
        MemoryBank::open(config(&dir, 3, Strategy::TopK), table(), Arc::new(Colour)).unwrap();
    let s = bank.stats();
    assert_eq!(s.experiential, 2, "only the torn entry is lost");
    assert_eq!(
        s.discarded_on_open, 2,
        "its torn line and its uncommitted vector"
    );
    assert_eq!(s.semantic, 3);
}

#[test]
fn a_memory_written_by_other_encoders_is_refused() {
    let dir = scratch("encoders");
    drop(MemoryBank::open(config(&dir, 3, Strategy::TopK), table(), Arc::new(Colour)).unwrap());
    let err = MemoryBank::open(
        config(&dir, 3, Strategy::TopK),
        Arc::new(HashedNgramEncoder::new(2)),
        Arc::new(Colour),
    )
    .err()
    .unwrap();
    assert!(err.to_string().contains("cannot be compared"), "{err}");
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 12, ..ProptestConfig::default() })]

    /// Whatever the batches, every remembered experience is there after a reopen, in order,
    /// and retrievable.
    #[test]
    fn remembered_experiences_are_never_lost(
        batches in proptest::collection::vec(
            proptest::collection::vec((any::<bool>(), 0u8..=255, 1u8..=255), 1..6),
            1..6,
        ),
    ) {
        let dir = scratch("prop");
        let text = Arc::new(HashedNgramEncoder::new(64));
        let mut cfg = config(&dir, 3, Strategy::TopK);
        cfg.rules = None;
        let mut bank = MemoryBank::open(cfg.clone(), text.clone(), Arc::new(Colour)).unwrap();
        let mut want = Vec::new();
        for (b, batch) in batches.iter().enumerate() {
            let drafts: Vec<ExperienceDraft> = batch
                .iter()
                .enumerate()
                .map(|(i, (ok, r, g))| {
                    draft(&format!("ep{b}-{i}"), &format!("task {b} {i}"), *ok, [*r as f32, *g as f32, 7.0])
                })
                .collect();
            want.extend(drafts.iter().map(|d| d.episode_id.clone()));
            bank.remember(drafts).unwrap();
        }
        drop(bank);
        cfg.experiential_k = want.len();
        let mut bank = MemoryBank::open(cfg, text, Arc::new(Colour)).unwrap();
        let got: Vec<String> = bank
            .experiential()
            .entries()
            .iter()
            .map(|e| e.episode_id.clone())
            .collect();
        prop_assert_eq!(&got, &want);
        let (ctx, _) = bank.retrieve("task 0 0", &shot(200, 100, 7)).unwrap();
        prop_assert_eq!(ctx.experiential.len(), want.len());
        let _ = std::fs::remove_dir_all(&dir);
    }
}

async fn ask(
    memory: &ractor::ActorRef<MemoryMessage>,
    q: &str,
    colour: (u8, u8, u8),
) -> MemoryContext {
    let s = shot(colour.0, colour.1, colour.2);
    memory
        .call(
            |reply| MemoryMessage::Retrieve {
                instruction: q.into(),
                screenshot: s,
                reply,
            },
            Some(Duration::from_secs(10)),
        )
        .await
        .unwrap()
        .unwrap()
        .unwrap()
        .context
}

/// The Memory actor killed with a write in flight: a new one on the same directory answers
/// the same queries, and the in-flight batch is there whole or not at all.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_crashed_memory_actor_reloads_and_answers_the_same() {
    let dir = scratch("actor-crash");
    let args = || MemoryArgs {
        cfg: config(&dir, 3, Strategy::TopK),
        text: table(),
        image: Arc::new(Colour),
    };
    let (memory, join) = Actor::spawn(None, MemoryActor, args()).await.unwrap();
    let added = memory
        .call(
            |reply| MemoryMessage::Remember {
                experiences: three_experiences(),
                rules: vec![],
                reply,
            },
            Some(Duration::from_secs(10)),
        )
        .await
        .unwrap()
        .unwrap()
        .unwrap();
    assert_eq!(added.experiences, vec![0, 1, 2]);
    let queries = [("A", (255, 0, 0)), ("B", (0, 255, 0)), ("C", (255, 255, 0))];
    let mut before = Vec::new();
    for (q, c) in queries {
        before.push(ask(&memory, q, c).await);
    }
    // A batch in flight when the actor dies.
    let late: Vec<ExperienceDraft> = (0..50)
        .map(|i| draft(&format!("late{i}"), "A", i % 2 == 0, [1.0, 0.5, i as f32]))
        .collect();
    let in_flight = {
        let m = memory.clone();
        tokio::spawn(async move {
            m.call(
                |reply| MemoryMessage::Remember {
                    experiences: late,
                    rules: vec![],
                    reply,
                },
                Some(Duration::from_secs(10)),
            )
            .await
        })
    };
    tokio::time::sleep(Duration::from_millis(1)).await;
    memory.kill();
    let _ = in_flight.await;
    let _ = join.await;

    let (memory, join) = Actor::spawn(None, MemoryActor, args()).await.unwrap();
    let stats = memory
        .call(
            |reply| MemoryMessage::Stats { reply },
            Some(Duration::from_secs(10)),
        )
        .await
        .unwrap()
        .unwrap();
    assert!(
        stats.experiential == 3 || stats.experiential == 53,
        "the in-flight batch is whole or absent, got {}",
        stats.experiential
    );
    if stats.experiential == 3 {
        for ((q, c), want) in queries.into_iter().zip(&before) {
            assert_eq!(&ask(&memory, q, c).await, want, "query {q}");
        }
    } else {
        // The batch landed: the three originals still score exactly as before.
        for ((q, c), want) in queries.into_iter().zip(&before) {
            let got = ask(&memory, q, c).await;
            assert_eq!(got.semantic, want.semantic, "query {q}");
        }
    }
    // Retrying a batch adds nothing twice.
    let again = memory
        .call(
            |reply| MemoryMessage::Remember {
                experiences: three_experiences(),
                rules: vec![],
                reply,
            },
            Some(Duration::from_secs(10)),
        )
        .await
        .unwrap()
        .unwrap()
        .unwrap();
    assert!(again.experiences.is_empty());
    memory.stop(None);
    let _ = join.await;
    let _ = std::fs::remove_dir_all(&dir);
}

/// A rollout with memory: the Memory actor is killed mid-run, the supervisor restarts it, the
/// run finishes with every episode recorded once, and the memory holds one experience per
/// recorded episode; steps name the memories they saw.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_rollout_survives_its_memory_being_killed() {
    let suite = tasks::suite(9, 1, &[]);
    let n = suite.len();
    let dir = scratch("rollout");
    let memdir = dir.join("memory");
    let setup = MemorySetup {
        cfg: MemoryConfig {
            dir: memdir.clone(),
            ..MemoryConfig::default()
        },
        text: Arc::new(HashedNgramEncoder::new(384)),
        image: Arc::new(ScreenDescriptorEncoder::new()),
    };
    let cfg = RolloutConfig {
        memory: Some(setup.clone()),
        run_dir: dir.join("run"),
        tasks: suite,
        group_size: 1,
        workers: 4,
        screenshots: false,
        env: crate::small_sim(),
        policy: Arc::new(ScriptedPolicy::Oracle),
        timeouts: Timeouts::default(),
        restart: RestartPolicy::default(),
        learner: None,
    };
    let handle = rollout::start(cfg).await.unwrap();
    let peers = handle.peers.clone();
    let episodes = dir.join("run").join("episodes.jsonl");
    tokio::time::timeout(Duration::from_secs(300), handle.logged(10))
        .await
        .expect("no progress");
    peers.get().memory.expect("a memory actor runs").kill();
    let outcome = tokio::time::timeout(Duration::from_secs(600), handle.wait())
        .await
        .expect("the rollout finishes")
        .unwrap();
    // A finished rollout has finished its memory too: the directory is free and the final
    // index dumps are in place (none left half-written beside them).
    drop(
        sega_actors::dirlock::lock_dir(&memdir, Duration::ZERO)
            .expect("the memory's lock is released when the rollout returns"),
    );
    for tier in ["experiential-success", "experiential-failure", "semantic"] {
        let at = memdir.join("index").join(tier);
        assert!(at.join("covers.json").is_file(), "{} dumped", at.display());
        assert!(
            !at.with_extension("tmp").exists(),
            "{tier}: a half-written dump"
        );
    }
    assert!(
        outcome.restarts_by.iter().any(|(a, _, _)| a == "memory"),
        "{:?}",
        outcome.restarts_by
    );
    let log = read_episodes(&episodes).unwrap();
    let ids: BTreeSet<_> = log.records.iter().map(|r| r.episode_id.clone()).collect();
    assert_eq!((log.records.len(), ids.len()), (n, n));
    // Every step retrieved; clicks name their element; later episodes saw experiences.
    let steps: Vec<_> = log.records.iter().flat_map(|r| &r.steps).collect();
    assert!(steps
        .iter()
        .all(|s| s.memory.is_some() && s.screen.is_some()));
    let clicks: Vec<_> = steps
        .iter()
        .filter(|s| matches!(s.action, Action::Click { .. }))
        .collect();
    let named = clicks.iter().filter(|s| s.target.is_some()).count();
    assert!(
        named * 10 >= clicks.len() * 9,
        "{named} of {} clicks named",
        clicks.len()
    );
    assert!(steps
        .iter()
        .any(|s| !s.memory.as_ref().unwrap().experiential.is_empty()));

    let bank =
        MemoryBank::open(setup.cfg.clone(), setup.text.clone(), setup.image.clone()).unwrap();
    let held: BTreeSet<_> = bank
        .experiential()
        .entries()
        .iter()
        .map(|e| e.episode_id.clone())
        .collect();
    let ids: BTreeSet<_> = ids.iter().map(|id| format!("run/{id}")).collect();
    assert_eq!(held, ids, "one experience per recorded episode");
    assert!(bank.stats().semantic_learned > 0);
    let _ = std::fs::remove_dir_all(&dir);
}

/// What a step retrieves is what its prompt shows, in the template's places.
#[test]
fn a_steps_prompt_holds_its_retrieved_memories() {
    let dir = scratch("prompt");
    let mut bank =
        MemoryBank::open(config(&dir, 2, Strategy::TopK), table(), Arc::new(Colour)).unwrap();
    bank.remember(three_experiences()).unwrap();
    let (memory, _) = bank.retrieve("A", &shot(255, 0, 0)).unwrap();
    let mut window = EpisodicWindow::new(10);
    window.push(
        &obs("com.android.settings"),
        &Action::NavigateBack,
        &obs("com.android.launcher"),
    );
    let step = sega_actors::memory::StepContext {
        episodic: window.context(),
        memory,
    };
    let ctx = sega_actors::prompt::PromptContext::for_step("A", None, &step);
    let p = sega_actors::prompt::build(&ctx);
    let at = |needle: &str| {
        p.user
            .find(needle)
            .unwrap_or_else(|| panic!("{needle:?} missing from:\n{}", p.user))
    };
    let (rule, exp, epi) = (at("rule about A"), at("summary of e0"), at("navigate_back"));
    assert!(rule < exp && exp < epi, "C_sem, then C_exp, then C_epi");
    assert!(
        at("rule about B") > rule,
        "the second rule follows the best"
    );
}

/// Index dumps are a cache: a good one is loaded (nothing re-indexed), a corrupt or stale one
/// is rebuilt from the vectors, and the answers never change.
#[test]
fn index_dumps_load_and_bad_ones_are_rebuilt() {
    let dir = scratch("dumps");
    let open =
        || MemoryBank::open(config(&dir, 3, Strategy::TopK), table(), Arc::new(Colour)).unwrap();
    let mut bank = open();
    bank.remember(three_experiences()).unwrap();
    let (want, _) = bank.retrieve("B", &shot(0, 255, 0)).unwrap();
    bank.checkpoint().unwrap();
    drop(bank);

    let mut bank = open();
    assert_eq!(bank.experiential().reindexed(), 0, "the dump was loaded");
    assert_eq!(bank.semantic().reindexed(), 0);
    assert_eq!(bank.retrieve("B", &shot(0, 255, 0)).unwrap().0, want);
    // New entries after the dump are indexed from the log on top of it.
    bank.remember(vec![draft("e3", "A", true, [0.0, 0.0, 1.0])])
        .unwrap();
    drop(bank);
    let mut bank = open();
    assert_eq!(bank.experiential().reindexed(), 1);
    assert_eq!(bank.experiential().len(), 4);
    let (got, _) = bank.retrieve("B", &shot(0, 255, 0)).unwrap();
    assert_eq!(got.semantic, want.semantic);
    bank.checkpoint().unwrap();
    drop(bank);

    // A corrupt dump: rebuilt, same answers.
    std::fs::write(dir.join("index/experiential-success/covers.json"), b"{oops").unwrap();
    let mut bank = open();
    assert_eq!(bank.experiential().reindexed(), 4);
    let again = bank.retrieve("B", &shot(0, 255, 0)).unwrap().0;
    assert_eq!(again, got);
    assert_eq!(again.experiential.len(), 3);
}
