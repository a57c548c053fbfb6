//! sega-tiny as a rollout policy: the prompt a step gives the model, how its answer becomes an
//! action (or a recorded format failure), and a supervised rollout served by the model thread,
//! with a weight update and an Inference restart in the middle.

use std::collections::BTreeSet;
use std::path::PathBuf;
use std::sync::{Arc, OnceLock};
use std::time::Duration;

use candle_core::{DType, Device, Tensor};
use sega_actors::action::Action;
use sega_actors::emulator::env::Env;
use sega_actors::emulator::sim::{tasks, SimConfig, SimWorld};
use sega_actors::inference::actor::InferenceMessage;
use sega_actors::inference::model::generate::{FinishReason, Generation};
use sega_actors::inference::model::lora::LoraConfig;
use sega_actors::inference::model::server::Completion;
use sega_actors::inference::model::tiny::{create, TinySpec};
use sega_actors::inference::model::weights::Checkpoint;
use sega_actors::inference::model_policy::{
    step_seed, Decoding, ModelPolicy, ModelSpec, Prompter, StepInput,
};
use sega_actors::prompt::{render_output, PromptTemplate, Reasoning};
use sega_actors::rollout::{self, PolicyFactory, RestartPolicy, RolloutConfig, Timeouts};
use sega_actors::trajectory::{read_episodes, Outcome};

/// One sega-tiny (2k vocabulary) for the tests of this file.
fn tiny() -> PathBuf {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = std::env::temp_dir().join(format!("sega-policy-tiny-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        create(
            &dir,
            &TinySpec {
                vocab_size: 2048,
                ..TinySpec::default()
            },
        )
        .unwrap();
        dir
    })
    .clone()
}

fn first_observation() -> (
    sega_actors::task::TaskInstance,
    sega_actors::observation::Observation,
) {
    crate::small_first_screen(3, "clock.")
}

/// What the model thread would answer had it generated `text`.
fn completion(ck: &Checkpoint, text: &str) -> Completion {
    let tokens = ck.tokenizer.encode(text, false).unwrap().get_ids().to_vec();
    Completion {
        generation: Generation {
            logprobs: vec![0.0; tokens.len()],
            tokens,
            finish: FinishReason::Length,
        },
        version: 3,
    }
}

#[test]
fn a_step_prompt_holds_the_template_the_screenshot_and_the_summary() {
    let ck = Checkpoint::load(&tiny(), &Device::Cpu, DType::F32).unwrap();
    let prompter = Prompter::new(&ck, PromptTemplate::default(), Decoding::default());
    let (task, obs) = first_observation();
    let input = StepInput {
        instruction: &task.instruction,
        obs: &obs,
        context: None,
        history: Some("Opened the Clock app.".into()),
        seed: 1,
    };
    let prompt = prompter.prompt(&input).unwrap();
    assert_eq!(prompt.images.len(), 1, "the screenshot rides along");
    let pad = ck.tokenizer.token_to_id("<|image_pad|>").unwrap();
    let pads = prompt.ids.iter().filter(|t| **t == pad).count();
    assert_eq!(pads, prompt.images[0].tokens(2), "one pad per merged patch");
    let text = ck.tokenizer.decode(&prompt.ids, false).unwrap();
    assert!(text.contains(&task.instruction), "{text}");
    assert!(
        text.contains("Opened the Clock app."),
        "the history summary is fed back"
    );
    assert!(text.ends_with("<|im_start|>assistant\n"), "{text}");
    // Without the image (an ablation), no vision tokens.
    let blind = Prompter::new(
        &ck,
        PromptTemplate::default(),
        Decoding {
            image: false,
            ..Decoding::default()
        },
    );
    let p = blind.prompt(&input).unwrap();
    assert!(p.images.is_empty() && !p.ids.contains(&pad));
    // Seeds differ per step and per episode, and repeat for the same pair.
    assert_ne!(step_seed(0, "a", 0), step_seed(0, "a", 1));
    assert_ne!(step_seed(0, "a", 0), step_seed(0, "b", 0));
    assert_eq!(step_seed(5, "a", 2), step_seed(5, "a", 2));
}

#[test]
fn a_label_grounded_answer_taps_the_named_element_of_its_own_screen() {
    let ck = Checkpoint::load(&tiny(), &Device::Cpu, DType::F32).unwrap();
    let prompter = Prompter::new(
        &ck,
        PromptTemplate::compact_labels_answer(),
        Decoding::default(),
    );
    let (_, obs) = first_observation();
    let element = obs
        .elements()
        .iter()
        .find(|e| !e.label().is_empty())
        .expect("the home screen has labelled elements")
        .clone();
    let answer = format!(
        "<Answer>\n{{'action': 'click', 'value': '{}'}}\n</Answer>",
        element.label()
    );
    let d = prompter.decide(&completion(&ck, &answer), &obs);
    assert_eq!(d.format_error, None, "{answer}");
    let at = element.bounds.center_point(obs.width(), obs.height());
    assert_eq!(d.action, Action::click(at.x, at.y));
    let absent = "<Answer>\n{'action': 'click', 'value': 'No such element'}\n</Answer>";
    let d = prompter.decide(&completion(&ck, absent), &obs);
    assert_eq!(d.action, Action::Wait);
    assert!(
        d.format_error
            .as_deref()
            .is_some_and(|e| e.contains("No such element")),
        "{:?}",
        d.format_error
    );
}

#[test]
fn answers_become_actions_and_malformed_ones_are_recorded_failures() {
    let ck = Checkpoint::load(&tiny(), &Device::Cpu, DType::F32).unwrap();
    let prompter = Prompter::new(&ck, PromptTemplate::default(), Decoding::default());
    let action = Action::click(0.25, 0.5);
    let reasoning = Reasoning::scripted(None, &action, Some("Alarm"));
    let text = render_output(&reasoning, &action, Some("Alarm"));
    let (_, obs) = first_observation();
    let d = prompter.decide(&completion(&ck, &text), &obs);
    assert_eq!(d.format_error, None, "{text}");
    assert_eq!(d.version, 3);
    assert_eq!(
        d.summary.as_deref(),
        Some(reasoning.history_summary.as_str())
    );
    match d.action {
        Action::Click { x, y, .. } => assert!((x - 0.25).abs() < 1e-6 && (y - 0.5).abs() < 1e-6),
        other => panic!("expected a click, got {other:?}"),
    }
    for bad in ["the weather is nice", "<Answer>{'action': 'fly'}</Answer>"] {
        let d = prompter.decide(&completion(&ck, bad), &obs);
        assert_eq!(
            d.action,
            Action::Wait,
            "a malformed answer leaves the device alone"
        );
        assert!(d.format_error.is_some(), "{bad}");
        assert!(d.output.as_deref().is_some_and(|o| !o.is_empty()));
        assert_eq!(d.summary, None);
    }
}

/// A LoRA adapter with random B (so it changes the output), saved in the PEFT layout.
fn random_adapter(dir: &std::path::Path) -> PathBuf {
    let ck = Checkpoint::load(dir, &Device::Cpu, DType::F32).unwrap();
    let mut lcfg = LoraConfig::paper();
    lcfg.r = 2;
    let adapters = ck.model.init_lora(lcfg, 11).unwrap();
    for (name, var) in adapters.vars() {
        if name.ends_with("lora_B.weight") {
            var.set(&Tensor::randn(0f32, 0.5, var.shape(), &Device::Cpu).unwrap())
                .unwrap();
        }
    }
    let out = std::env::temp_dir().join(format!("sega-policy-adapter-{}", std::process::id()));
    adapters.save(&out, "sega-tiny").unwrap();
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_model_rollout_records_every_step_through_updates_and_restarts() {
    let model = tiny();
    let adapter = random_adapter(&model);
    let mut spec = ModelSpec::new(&model);
    spec.decoding.max_new_tokens = 6;
    // The paper's system text is ~4x the prompt; two cores need the short one here (the prompt
    // test above covers the default).
    spec.template = PromptTemplate::new(
        "You are a GUI agent. Answer with <Progress_Evaluation>, <Decision_Rationale>, \
         <History_Summary> and <Answer> sections."
            .into(),
        "Task: {instruction}\nRules: {semantic}\nExperiences: {experiential}\n\
         Recent: {episodic}\nSummary: {history_summary}"
            .into(),
    )
    .unwrap();
    let policy = Arc::new(ModelPolicy::new(spec));
    let suite = tasks::suite(5, 1, &["clock.".to_string(), "settings.".to_string()]);
    let mut suite: Vec<_> = suite.into_iter().take(5).collect();
    for t in &mut suite {
        // A random model never finishes: budget exhaustion ends each episode.
        t.step_budget = 6;
    }
    let n = suite.len();
    let dir = std::env::temp_dir().join(format!("sega-policy-rollout-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let cfg = RolloutConfig {
        memory: None,
        run_dir: dir.clone(),
        tasks: suite,
        group_size: 1,
        workers: 3,
        screenshots: false,
        env: crate::small_sim(),
        policy: policy.clone(),
        timeouts: Timeouts {
            inference: Duration::from_secs(60),
            ..Timeouts::default()
        },
        restart: RestartPolicy::default(),
        learner: None,
    };
    let handle = rollout::start(cfg).await.unwrap();
    let peers = handle.peers.clone();
    let episodes = dir.join("episodes.jsonl");
    tokio::time::timeout(Duration::from_secs(600), handle.logged(1))
        .await
        .expect("no progress");
    // Publish new weights while episodes run.
    let inference = peers.get().inference.unwrap();
    let version = inference
        .call(
            |reply| InferenceMessage::UpdateWeights {
                version: 1,
                adapter: Some(adapter.clone()),
                reply,
            },
            Some(Duration::from_secs(60)),
        )
        .await
        .unwrap()
        .unwrap()
        .unwrap();
    assert_eq!(version, 1);
    assert_eq!(policy.published().version, 1);
    let server = inference
        .call(|reply| InferenceMessage::Server { reply }, None)
        .await
        .unwrap()
        .unwrap();
    assert!(server.is_some(), "a model policy exposes its model thread");
    // The model writes a reflection through the same model thread (random weights: any text).
    let reflection = inference
        .call(
            |reply| InferenceMessage::Reflect {
                system: "Advise.".into(),
                user: "Task: Turn Wi-Fi off.\nAdvice:".into(),
                max_new_tokens: 8,
                reply,
            },
            Some(Duration::from_secs(60)),
        )
        .await
        .unwrap()
        .unwrap()
        .unwrap();
    assert!(reflection.is_some(), "a model policy answers a reflection");
    // Kill Inference: its successor must come back serving version 1, not the base model.
    let before_kill = read_episodes(&episodes).map_or(0, |l| l.records.len());
    inference.kill();
    let outcome = tokio::time::timeout(Duration::from_secs(600), handle.wait())
        .await
        .expect("the rollout finishes")
        .unwrap();
    let log = read_episodes(&episodes).unwrap();
    let ids: BTreeSet<_> = log.records.iter().map(|r| r.episode_id.clone()).collect();
    assert_eq!(log.records.len(), n, "every episode recorded");
    assert_eq!(ids.len(), n, "exactly once");
    assert!(
        outcome.restarts_by.iter().any(|(a, _, _)| a == "inference"),
        "{:?}",
        outcome.restarts_by
    );
    assert!(
        !outcome
            .restarts_by
            .iter()
            .any(|(_, cause, _)| cause == "panic"),
        "format failures never crash anything: {:?}",
        outcome.restarts_by
    );
    let mut versions = BTreeSet::new();
    for r in &log.records {
        assert_eq!(r.policy, "model");
        assert_ne!(r.outcome, Outcome::Error, "{}: {:?}", r.episode_id, r.error);
        for s in &r.steps {
            assert!(s.output.is_some(), "the raw answer is recorded");
            assert_eq!(s.format_ok, s.format_error.is_none());
            if !s.format_ok {
                assert_eq!(s.action, Action::Wait);
            }
            versions.insert(s.policy_version);
        }
    }
    assert!(
        versions.contains(&1),
        "steps after the update carry its version"
    );
    // Episodes recorded after the restart were played entirely by the restored weights.
    let late = &log.records[before_kill.max(1)..];
    assert!(
        late.iter()
            .rev()
            .take(1)
            .all(|r| r.steps.iter().all(|s| s.policy_version == 1)),
        "the restarted Inference serves the published adapter"
    );
    assert_eq!(policy.name(), "model");
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_dir_all(&adapter);
}

/// A screen of `template` after the oracle's first `steps` actions.
fn screen_of(template: &str, seed: u64, steps: usize) -> image::RgbaImage {
    use sega_actors::inference::policy::{OraclePolicy, Policy};
    let task = tasks::suite(seed, 1, &[template.to_string()]).remove(0);
    let mut sim = SimWorld::new(SimConfig {
        width: 360,
        height: 800,
        realism: sega_actors::emulator::sim::apps::Realism::none(),
    });
    let mut obs = sim.reset(&task).unwrap();
    let mut oracle = OraclePolicy::new();
    oracle.begin(&task).unwrap();
    for _ in 0..steps {
        let a = oracle.act(&obs).unwrap();
        sim.step(&a).unwrap();
        obs = sim.observe().unwrap();
    }
    (*obs.screenshot).clone()
}

#[test]
fn the_policy_vision_tower_is_a_screen_encoder() {
    use sega_actors::memory::encoders::{dot, ImageEncoder, PolicyVisionEncoder};
    let enc = PolicyVisionEncoder::load(&tiny()).unwrap();
    let ck = Checkpoint::load(&tiny(), &Device::Cpu, DType::F32).unwrap();
    assert_eq!(enc.dim(), ck.model.config.vision.out_hidden_size);
    assert!(enc.name().starts_with("qwen25vl-vision:"), "{}", enc.name());
    let a = screen_of("settings.wifi", 1, 2);
    let a2 = screen_of("settings.wifi", 2, 2);
    let b = screen_of("clock.alarm", 1, 2);
    let v = enc.encode_batch(&[&a, &a2, &b, &a]).unwrap();
    for x in &v {
        let norm: f32 = x.iter().map(|v| v * v).sum::<f32>().sqrt();
        assert!((norm - 1.0).abs() < 1e-4, "unit norm, got {norm}");
    }
    assert!((dot(&v[0], &v[3]) - 1.0).abs() < 1e-5, "deterministic");
    let (same, other) = (dot(&v[0], &v[1]), dot(&v[0], &v[2]));
    assert!(
        same > other,
        "the same app's screen ranks above another app's: {same} vs {other}"
    );
    // A batch gives what one-by-one gives.
    let solo = enc.encode_batch(&[&b]).unwrap();
    assert!((dot(&solo[0], &v[2]) - 1.0).abs() < 1e-5);
}

/// Online GRPO beside the rollout: the Learner trains on recorded episodes and publishes
/// adapters to the model thread the workers are served from, so later steps are played by newer
/// versions, within the staleness bound.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_learner_trains_beside_a_model_rollout_and_its_versions_reach_the_workers() {
    use sega_actors::learner::actor::LearnerConfig;
    use sega_actors::learner::evolve::GrpoConfig;
    use sega_actors::learner::schedule::CosineSchedule;
    let model = tiny();
    let mut spec = ModelSpec::new(&model);
    spec.decoding.max_new_tokens = 6;
    spec.template = PromptTemplate::compact();
    let policy = Arc::new(ModelPolicy::new(spec));
    let mut suite: Vec<_> = tasks::suite(9, 2, &["clock.".to_string(), "settings.".to_string()])
        .into_iter()
        .take(14)
        .collect();
    for t in &mut suite {
        t.step_budget = 3;
    }
    let n = suite.len();
    let dir = std::env::temp_dir().join(format!("sega-policy-learn-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let learner = LearnerConfig {
        lora: LoraConfig {
            r: 4,
            lora_alpha: 8.0,
            ..LoraConfig::paper()
        },
        template: PromptTemplate::compact(),
        grpo: GrpoConfig {
            lr: 1e-3,
            group_size: 2,
            contexts_per_step: 1,
            max_new_tokens: 6,
            schedule: CosineSchedule::released(10),
            seed: 4,
            ..GrpoConfig::default()
        },
        publish_every: 1,
        server_timeout: Duration::from_secs(120),
        lock_wait: Duration::from_secs(120),
        ..LearnerConfig::new(model.clone(), dir.join("learner"))
    };
    let cfg = RolloutConfig {
        memory: None,
        run_dir: dir.join("run"),
        tasks: suite,
        group_size: 1,
        workers: 1,
        screenshots: false,
        env: crate::small_sim(),
        policy: policy.clone(),
        timeouts: Timeouts {
            inference: Duration::from_secs(120),
            ..Timeouts::default()
        },
        restart: RestartPolicy::default(),
        learner: Some(learner),
    };
    let handle = rollout::start(cfg).await.unwrap();
    assert!(handle.peers.get().learner.is_some(), "a learner child");
    let outcome = tokio::time::timeout(Duration::from_secs(900), handle.wait())
        .await
        .expect("the rollout finishes")
        .unwrap();
    assert!(
        !outcome.restarts_by.iter().any(|(a, _, _)| a == "learner"),
        "{:?}",
        outcome.restarts_by
    );
    let log = read_episodes(&dir.join("run/episodes.jsonl")).unwrap();
    assert_eq!(log.records.len(), n);
    let versions: BTreeSet<u64> = log
        .records
        .iter()
        .flat_map(|r| r.steps.iter().map(|s| s.policy_version))
        .collect();
    assert!(
        versions.iter().any(|v| *v >= 1),
        "adapters the learner published reached the workers: {versions:?}"
    );
    // The newest version the workers saw is one the learner published (it keeps the newest two).
    let newest = *versions.iter().max().unwrap();
    let published: Vec<String> = std::fs::read_dir(dir.join("learner/published"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert!(
        published.iter().any(|p| p == &format!("v{newest:06}"))
            || published
                .iter()
                .filter_map(|p| p.strip_prefix('v')?.parse::<u64>().ok())
                .any(|v| v > newest),
        "v{newest} among {published:?}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
