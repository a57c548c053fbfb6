//! The learner on sega-tiny: SFT on oracle demonstrations learns (loss down, held-out action
//! type accuracy up), a resumed run is bit-identical to an uninterrupted one, and GRPO steps
//! run end to end with their statistics.

use std::path::PathBuf;
use std::sync::OnceLock;

use sega_actors::emulator::sim::tasks;
use sega_actors::inference::model::lora::LoraConfig;
use sega_actors::inference::model::tiny::{create, TinySpec};
use sega_actors::inference::model::train::Scored;
use sega_actors::inference::model::vlm::Prompt;
use sega_actors::learner::checkpoint::{self, TrainerState};
use sega_actors::learner::dataset::{from_simworld, DemoConfig, Example};
use sega_actors::learner::evolve::{GrpoConfig, GrpoTrainer};
use sega_actors::learner::policy::{TrainPolicy, Trainable};
use sega_actors::learner::schedule::CosineSchedule;
use sega_actors::learner::session;
use sega_actors::learner::sft::{SftConfig, SftEval, SftTrainer};
use sega_actors::prompt::PromptTemplate;

pub(crate) fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("sega-learner-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// One sega-tiny for all tests of this file (2k vocabulary: small logits for two cores).
/// A completion to score under a prompt.
fn scored(prompt: &Prompt, completion: &[u32]) -> Scored {
    Scored {
        prompt: prompt.clone(),
        completion: completion.to_vec(),
    }
}

pub(crate) fn tiny() -> PathBuf {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = scratch("tiny");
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

/// The SE-GA user part under a one-line system turn: the learning tests run on two cores.
pub(crate) fn compact_template() -> PromptTemplate {
    PromptTemplate::compact()
}

fn demos(suite_seed: u64, per_template: u32) -> Vec<Example> {
    let filters = ["clock".to_string(), "settings".to_string()];
    let cfg = DemoConfig {
        horizon: 2,
        max_steps: 12,
        ..DemoConfig::default()
    };
    from_simworld(&tasks::suite(suite_seed, per_template, &filters), &cfg).unwrap()
}

/// Short demonstrations (the first `max_steps` steps of each episode, a one-transition
/// episodic window) keep prompts and targets near 100 tokens each, so SFT learns in CI time.
pub(crate) fn short_demos(suite_seed: u64, per_template: u32, max_steps: u32) -> Vec<Example> {
    let filters = ["clock".to_string(), "settings".to_string()];
    let cfg = DemoConfig {
        horizon: 1,
        max_steps,
        ..DemoConfig::default()
    };
    from_simworld(&tasks::suite(suite_seed, per_template, &filters), &cfg).unwrap()
}

/// A Stage I run on sega-tiny from random weights, shared by the SFT test (which judges it)
/// and the GRPO test (which starts from its weights, so that some answers earn reward).
pub(crate) struct SftRun {
    /// The trained model, a full HF checkpoint directory.
    pub model: PathBuf,
    pub held: Vec<Example>,
    pub before: SftEval,
    pub after: SftEval,
    pub train_loss: (f64, f64),
    pub secs: f64,
    pub summary: String,
}

/// Generation budget of the SFT evaluation: room for the longest reference answer (a shorter
/// budget cuts `<Answer>` off and no output parses, whatever the model learnt).
pub(crate) fn answer_budget(policy: &TrainPolicy, examples: &[Example]) -> usize {
    examples
        .iter()
        .map(|e| policy.encode_target(&e.target).unwrap().len())
        .max()
        .unwrap()
        + 8
}

const SFT_STEPS: usize = 120;

pub(crate) fn sft_run() -> &'static SftRun {
    static RUN: OnceLock<SftRun> = OnceLock::new();
    RUN.get_or_init(|| {
        let started = std::time::Instant::now();
        let train = short_demos(11, 2, 3);
        let held: Vec<Example> = short_demos(99, 1, 3).into_iter().take(16).collect();
        let policy = TrainPolicy::load(&tiny(), Trainable::Full, compact_template(), 0).unwrap();
        let budget = answer_budget(&policy, &held);
        let cfg = SftConfig {
            // A random-init 4M model needs a far larger rate than the paper's 2e-6 for a 7B one.
            lr: 2e-3,
            global_batch: 4,
            micro_batch: 8,
            seed: 5,
            ..SftConfig::default()
        };
        let mut t = SftTrainer::new(policy, &train, cfg).unwrap();
        let before = t.evaluate(&held, budget).unwrap();
        let steps = SFT_STEPS;
        let mut losses = Vec::new();
        for _ in 0..steps {
            let s = t.train_step().unwrap();
            assert!(s.loss.is_finite());
            losses.push(s.loss);
        }
        let after = t.evaluate(&held, budget).unwrap();
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
        let train_loss = (mean(&losses[..3]), mean(&losses[steps - 3..]));
        let state = TrainerState {
            stage: "sft".into(),
            step: t.step,
            optimizer_step: t.opt.step_count(),
            seed: t.cfg.seed,
            schedule_k: 0,
            schedule_total: 0,
            policy_version: 0,
            dataset_len: train.len(),
        };
        let model = checkpoint::save(&scratch("sft"), &t.policy, &t.opt, &state).unwrap();
        let secs = started.elapsed().as_secs_f64();
        let summary = format!(
            "SFT ({} train / {} held-out examples, {steps} steps of {}, {secs:.0} s): \
             train loss {:.3} -> {:.3}; held-out {before:?} -> {after:?}",
            train.len(),
            held.len(),
            t.cfg.global_batch,
            train_loss.0,
            train_loss.1,
        );
        SftRun {
            model,
            held,
            before,
            after,
            train_loss,
            secs,
            summary,
        }
    })
}

/// Stage I learns on sega-tiny from random weights: the held-out loss falls and greedy answers
/// come to parse and to pick the reference's action type on steps of unseen task instances.
#[test]
#[ignore = "long learning run: cargo test --workspace -- --ignored"]
fn sft_on_oracle_demonstrations_lowers_loss_and_raises_type_accuracy() {
    let run = sft_run();
    println!("{}", run.summary);
    let (before, after) = (&run.before, &run.after);
    assert!(run.train_loss.1 < 0.5 * run.train_loss.0, "{}", run.summary);
    assert!(after.loss < 0.5 * before.loss, "{}", run.summary);
    // Greedy answers parse and name the reference's action type on a good share of unseen
    // steps (0 before: a random model never writes the format).
    assert!(after.format_rate >= 0.25, "{}", run.summary);
    assert!(
        after.type_accuracy >= before.type_accuracy + 0.25,
        "{}",
        run.summary
    );
    assert!(run.secs > 0.0 && run.held.len() == 16);
}

fn lora_sft(seed: u64) -> SftTrainer {
    let lora = LoraConfig {
        r: 4,
        lora_alpha: 8.0,
        ..LoraConfig::paper()
    };
    let policy =
        TrainPolicy::load(&tiny(), Trainable::Lora(lora), compact_template(), seed).unwrap();
    let train: Vec<Example> = demos(11, 1).into_iter().take(24).collect();
    let cfg = SftConfig {
        lr: 1e-3,
        global_batch: 4,
        micro_batch: 2,
        seed,
        ..SftConfig::default()
    };
    SftTrainer::new(policy, &train, cfg).unwrap()
}

fn state_of(t: &SftTrainer) -> TrainerState {
    TrainerState {
        stage: "sft".into(),
        step: t.step,
        optimizer_step: t.opt.step_count(),
        seed: t.cfg.seed,
        schedule_k: 0,
        schedule_total: 0,
        policy_version: t.step,
        dataset_len: 24,
    }
}

#[test]
#[ignore = "long learning run: cargo test --workspace -- --ignored"]
fn resumed_sft_is_bit_identical_to_an_uninterrupted_run() {
    let root = scratch("resume");
    // Uninterrupted: 4 steps (LoRA dropout on: its draws must repeat too).
    let mut a = lora_sft(3);
    for _ in 0..4 {
        a.train_step().unwrap();
    }
    // Interrupted after 2: checkpoint, a fresh process state (new trainer), restore, 2 more.
    let mut b = lora_sft(3);
    for _ in 0..2 {
        b.train_step().unwrap();
    }
    let dir = checkpoint::save(&root, &b.policy, &b.opt, &state_of(&b)).unwrap();
    assert!(
        dir.join("adapter_config.json").is_file()
            && dir.join("adapter_model.safetensors").is_file()
    );
    drop(b);
    let mut c = lora_sft(3);
    let latest = checkpoint::latest(&root).unwrap().unwrap();
    assert_eq!(latest, dir);
    let state = checkpoint::restore(&latest, &c.policy, &mut c.opt).unwrap();
    c.step = state.step;
    for _ in 0..2 {
        c.train_step().unwrap();
    }
    let (wa, wc) = (a.policy.weights(), c.policy.weights());
    assert!(!wa.is_empty());
    for (k, t) in &wa {
        let x: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
        let y: Vec<f32> = wc[k].flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(x, y, "{k} differs after resume");
    }
    let (sa, sc) = (a.opt.state(), c.opt.state());
    for (k, t) in &sa {
        let x: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
        let y: Vec<f32> = sc[k].flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(x, y, "optimizer {k} differs after resume");
    }
    // A half-written checkpoint is not the latest; a corrupt state file is a clear error.
    std::fs::create_dir_all(root.join("step-00000009.tmp")).unwrap();
    assert_eq!(checkpoint::latest(&root).unwrap().unwrap(), dir);
    std::fs::write(dir.join("trainer_state.json"), "{\"stage\": 1}").unwrap();
    let err = checkpoint::restore(&dir, &c.policy, &mut c.opt)
        .unwrap_err()
        .to_string();
    assert!(err.contains("trainer_state.json"), "{err}");
}

/// `prune` keeps the newest `keep` complete checkpoints, clears what a killed deletion left
/// (`step-N.old`), and touches nothing else: not a checkpoint being written (`.tmp`), not a
/// `step-N` directory without a state file, not other files.
/// The `step` of each line of a run's `metrics.jsonl`.
fn logged_steps(root: &std::path::Path) -> Vec<u64> {
    std::fs::read_to_string(root.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            serde_json::from_str::<serde_json::Value>(l).unwrap()["step"]
                .as_u64()
                .unwrap()
        })
        .collect()
}

#[test]
fn a_resumed_run_logs_each_step_once_even_when_killed_before_its_first_checkpoint() {
    let root = scratch("resume-metrics");
    let metrics = root.join("metrics.jsonl");
    // Killed after logging two steps and part of a third, before any checkpoint: all three
    // are trained again, so none of their lines may stay.
    std::fs::write(&metrics, "{\"step\":1}\n{\"step\":2}\n{\"step\":3,\"lo").unwrap();
    let mut t = lora_sft(3);
    assert_eq!(session::resume(&mut t, &root).unwrap(), 0);
    assert_eq!(std::fs::read_to_string(&metrics).unwrap(), "");
    session::run(&mut t, &root, 1, 1, 0, |_| {}).unwrap();
    assert_eq!(logged_steps(&root), [1]);
    // Killed after the checkpoint of step 1 and the log line of step 2.
    let mut text = std::fs::read_to_string(&metrics).unwrap();
    text += "{\"step\":2}\n{\"st";
    std::fs::write(&metrics, text).unwrap();
    let mut t = lora_sft(3);
    assert_eq!(session::resume(&mut t, &root).unwrap(), 1);
    assert_eq!(logged_steps(&root), [1]);
    session::run(&mut t, &root, 2, 1, 0, |_| {}).unwrap();
    assert_eq!(logged_steps(&root), [1, 2]);
}

#[test]
fn pruning_keeps_the_newest_checkpoints_and_nothing_half_deleted() {
    let root = scratch("prune");
    for step in [1u64, 2, 10, 11] {
        let dir = checkpoint::step_dir(&root, step);
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("trainer_state.json"), "{}").unwrap();
        std::fs::write(dir.join("adapter_model.safetensors"), "x").unwrap();
    }
    for other in ["step-00000003.old", "step-00000012.tmp", "step-00000004"] {
        std::fs::create_dir_all(root.join(other)).unwrap();
    }
    std::fs::write(root.join("metrics.jsonl"), "").unwrap();
    let names = || {
        let mut n: Vec<String> = std::fs::read_dir(&root)
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .collect();
        n.sort();
        n
    };
    checkpoint::prune(&root, 0).unwrap();
    assert_eq!(
        names().len(),
        7,
        "keep 0 keeps every checkpoint: {:?}",
        names()
    );
    checkpoint::prune(&root, 2).unwrap();
    assert_eq!(
        names(),
        [
            "metrics.jsonl",
            "step-00000004",
            "step-00000010",
            "step-00000011",
            "step-00000012.tmp"
        ]
    );
    // Steps sort as numbers, not names; the newest is kept even at keep 1.
    checkpoint::prune(&root, 1).unwrap();
    assert!(!root.join("step-00000010").exists() && root.join("step-00000011").is_dir());
    assert_eq!(
        checkpoint::latest(&root).unwrap().unwrap(),
        checkpoint::step_dir(&root, 11)
    );
}

#[test]
fn grpo_steps_run_with_groups_rewards_and_schedule() {
    let examples: Vec<Example> = demos(11, 1).into_iter().take(4).collect();
    let lora = LoraConfig {
        r: 4,
        lora_alpha: 8.0,
        ..LoraConfig::paper()
    };
    let policy = TrainPolicy::load(&tiny(), Trainable::Lora(lora), compact_template(), 1).unwrap();
    let cfg = GrpoConfig {
        lr: 1e-3,
        group_size: 4,
        contexts_per_step: 2,
        max_new_tokens: 24,
        schedule: CosineSchedule::released(2),
        seed: 2,
        ..GrpoConfig::default()
    };
    let mut t = GrpoTrainer::new(policy, &examples, cfg).unwrap();
    let s0 = t.train_step().unwrap();
    let s1 = t.train_step().unwrap();
    println!("GRPO: {s0:?}\n{s1:?}");
    assert_eq!((s0.groups, s1.groups), (2, 2));
    // ε_cur recomputed every step: ε_init at k = 0, the midpoint at k = 1 of K = 2.
    assert!((s0.eps_cur - 0.3).abs() < 1e-12 && (s1.eps_cur - 0.25).abs() < 1e-12);
    // A random model rarely writes the format: all-zero groups are counted, not trained on.
    assert!(s0.zero_spread_groups <= s0.groups);
    assert!(s0.completion_tokens > 0 && s0.sample_s > 0.0);
    assert!((0.0..=1.0).contains(&s0.reward.mean));
}

/// Stage II raises the mean hierarchical reward over a few hundred steps: from the SFT run's
/// weights (so that some sampled answers earn reward and groups have spread), LoRA GRPO on a
/// fixed D_evolve of held-out contexts (their screenshots in the prompts), seeded. Judged on the
/// mean reward of the sampled groups (first steps vs last steps, whole cycles through D_evolve)
/// and on the greedy reward over all of D_evolve before and after.
#[test]
#[ignore = "long learning run: cargo test --workspace -- --ignored"]
fn grpo_raises_the_mean_reward_on_fixed_contexts() {
    let run = sft_run();
    let contexts: Vec<Example> = run.held.iter().take(GRPO_CONTEXTS).cloned().collect();
    assert!(contexts.iter().all(|c| c.screenshot.is_some()));
    let lora = LoraConfig {
        r: 8,
        lora_alpha: 16.0,
        lora_dropout: 0.0,
        ..LoraConfig::paper()
    };
    let policy = TrainPolicy::load(
        &run.model,
        Trainable::Lora(lora.clone()),
        compact_template(),
        7,
    )
    .unwrap();
    let budget = answer_budget(&policy, &contexts);
    let steps = GRPO_STEPS;
    let cfg = GrpoConfig {
        // The paper's 2e-5 is for a 7B model's LoRA; sega-tiny's r8 adapters need more.
        lr: 1e-3,
        group_size: 4,
        contexts_per_step: 1,
        max_new_tokens: budget,
        // 1: the G samples are drawn from π_old itself (generation reports untempered
        // log-probs). At 0.6 the SFT model's samples mostly earned one reward per group (147
        // of 200 groups zero-spread in one run) and the reward did not rise; at 1 more of them
        // break the format at first, and learning not to is signal.
        temperature: 1.0,
        schedule: CosineSchedule::released(steps as u64),
        seed: 3,
        ..GrpoConfig::default()
    };
    let started = std::time::Instant::now();
    let mut t = GrpoTrainer::new(policy, &contexts, cfg.clone()).unwrap();
    let all: Vec<usize> = (0..contexts.len()).collect();
    let greedy_before = t.greedy_reward(&all).unwrap();
    let mut rewards = Vec::new();
    let (mut zero_spread, mut sample_s, mut update_s) = (0, 0.0, 0.0);
    let mut curve = Vec::new();
    // Mid-run, a checkpoint; RESUME_SPAN steps later, the weights, AdamW moments and per-step
    // metrics a resumed trainer must reproduce (below).
    let root = scratch("grpo-resume");
    let (mut after_ckpt, mut at_end) = (Vec::new(), None);
    for k in 0..steps {
        if k == RESUME_AT {
            let state = TrainerState {
                stage: "grpo".into(),
                step: t.step,
                optimizer_step: t.opt.step_count(),
                seed: t.cfg.seed,
                schedule_k: t.step,
                schedule_total: steps as u64,
                policy_version: t.step,
                dataset_len: contexts.len(),
            };
            checkpoint::save(&root, &t.policy, &t.opt, &state).unwrap();
        }
        if k == RESUME_AT + RESUME_SPAN {
            // Copies: the tensors share their storage with the Vars the next steps update.
            let copied = |m: std::collections::HashMap<String, candle_core::Tensor>| {
                m.into_iter()
                    .map(|(k, v)| (k, v.copy().unwrap()))
                    .collect::<std::collections::HashMap<_, _>>()
            };
            at_end = Some((copied(t.policy.weights()), copied(t.opt.state())));
        }
        let s = t.train_step().unwrap();
        if (RESUME_AT..RESUME_AT + RESUME_SPAN).contains(&k) {
            after_ckpt.push(s.clone());
        }
        assert!(s.loss.is_finite() && s.kl_mean.is_finite());
        zero_spread += s.zero_spread_groups;
        sample_s += s.sample_s;
        update_s += s.update_s;
        rewards.push(s.reward.mean);
        if (k + 1) % (steps / 5) == 0 {
            let w = &rewards[k + 1 - steps / 5..];
            curve.push(format!("{:.3}", w.iter().sum::<f64>() / w.len() as f64));
        }
    }
    let greedy_after = t.greedy_reward(&all).unwrap();
    // A fifth of the run each (a tenth, 20 steps of a 0/1 reward at G = 4, moved by ±0.05
    // whenever the numerics did), in whole cycles through D_evolve, so both windows see every
    // context equally often.
    let window = steps / 5 / GRPO_CONTEXTS * GRPO_CONTEXTS;
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let (first, last) = (mean(&rewards[..window]), mean(&rewards[steps - window..]));
    println!(
        "GRPO ({} contexts, {steps} steps of 1 x G 4 at temperature 1, {:.0} s): sampled \
         reward {first:.3} -> {last:.3} (mean of the first / last {window} steps; per fifth of \
         the run: {}); greedy reward {greedy_before:.3} -> {greedy_after:.3}; {zero_spread} \
         zero-spread groups of {steps}; per step {:.2} s sampling + {:.2} s update",
        contexts.len(),
        started.elapsed().as_secs_f64(),
        curve.join(", "),
        sample_s / steps as f64,
        update_s / steps as f64,
    );
    assert!(last > first + 0.05, "sampled reward {first} -> {last}");
    // The greedy reward over 4 contexts moves in steps of 0.25 and is one machine's float
    // path: 0.500 -> 0.750 where the figures in the README were taken, 0.500 -> 0.500 on an
    // AVX-512 machine whose sampled reward rose more (0.105 -> 0.194). The rise is judged on the
    // 800 samples above; greedy decoding must not get worse.
    assert!(
        greedy_after >= greedy_before,
        "greedy {greedy_before} -> {greedy_after}"
    );

    // Resumption with updates taking place (a random model, as `segactl train grpo`'s kill test
    // uses, earns no reward spread and never updates): a fresh trainer restored from the
    // mid-run checkpoint takes the next steps exactly as the uninterrupted run took them.
    let updates = after_ckpt
        .iter()
        .filter(|s| s.zero_spread_groups < s.groups)
        .count();
    assert!(updates > 0, "no step after the checkpoint updated");
    let policy =
        TrainPolicy::load(&run.model, Trainable::Lora(lora), compact_template(), 7).unwrap();
    let mut r = GrpoTrainer::new(policy, &contexts, cfg).unwrap();
    let state = checkpoint::restore(
        &checkpoint::latest(&root).unwrap().unwrap(),
        &r.policy,
        &mut r.opt,
    )
    .unwrap();
    assert_eq!(state.step, RESUME_AT as u64);
    r.step = state.step;
    for want in &after_ckpt {
        let got = r.train_step().unwrap();
        let untimed = |s: &sega_actors::learner::evolve::GrpoStep| {
            let mut s = s.clone();
            (s.sample_s, s.update_s) = (0.0, 0.0);
            s
        };
        assert_eq!(
            untimed(&got),
            untimed(want),
            "step {} after resuming",
            got.step
        );
    }
    let (weights, moments) = at_end.unwrap();
    let same = |a: &std::collections::HashMap<String, candle_core::Tensor>,
                b: &std::collections::HashMap<String, candle_core::Tensor>,
                what: &str| {
        assert_eq!(a.len(), b.len(), "{what}");
        for (k, x) in a {
            let x: Vec<f32> = x.flatten_all().unwrap().to_vec1().unwrap();
            let y: Vec<f32> = b[k].flatten_all().unwrap().to_vec1().unwrap();
            assert!(x == y, "{what} {k} differs after resuming");
        }
    };
    same(&r.policy.weights(), &weights, "adapter");
    same(&r.opt.state(), &moments, "AdamW moment");
    println!(
        "GRPO resumed at step {RESUME_AT}: the next {RESUME_SPAN} steps ({updates} of them \
         updating) and the adapter and AdamW moments after them equal the uninterrupted run's"
    );
    let _ = std::fs::remove_dir_all(&root);
}

/// Where the GRPO learning test checkpoints, and how many steps a resumed trainer replays.
const RESUME_AT: usize = 100;
const RESUME_SPAN: usize = 10;

const GRPO_CONTEXTS: usize = 4;
const GRPO_STEPS: usize = 200;

/// GRPO's update on hand-made groups: completions that earn more reward gain log-probability
/// against those that earn less, KL to π_ref grows from zero, and the statistics add up.
#[test]
fn grpo_update_moves_probability_towards_higher_reward() {
    use sega_actors::action::Action;
    use sega_actors::learner::reward::reward;
    use sega_actors::prompt::render_answer;

    let examples: Vec<Example> = demos(11, 1).into_iter().take(1).collect();
    let lora = LoraConfig {
        r: 4,
        lora_alpha: 8.0,
        lora_dropout: 0.0,
        ..LoraConfig::paper()
    };
    let policy = TrainPolicy::load(&tiny(), Trainable::Lora(lora), compact_template(), 1).unwrap();
    let cfg = GrpoConfig {
        lr: 5e-3,
        group_size: 3,
        contexts_per_step: 1,
        schedule: CosineSchedule::released(10),
        ..GrpoConfig::default()
    };
    let rcfg = cfg.reward;
    let mut t = GrpoTrainer::new(policy, &examples, cfg).unwrap();
    let ex = &examples[0];
    let texts = [
        ex.target.clone(),
        render_answer(&Action::Impossible, None),
        "no answer here".to_string(),
    ];
    let rewards: Vec<f64> = texts
        .iter()
        .map(|y| reward(&rcfg, y, &ex.reference).total)
        .collect();
    assert!(
        rewards[0] > rewards[1] && rewards[1] > rewards[2],
        "{rewards:?}"
    );
    let prompt = t.policy.encode_example(ex).unwrap();
    let tokens: Vec<Vec<u32>> = texts
        .iter()
        .map(|y| t.policy.encode_target(y).unwrap())
        .collect();
    let mean_logp = |t: &GrpoTrainer| -> Vec<f64> {
        let batch: Vec<Scored> = tokens.iter().map(|c| scored(&prompt, c)).collect();
        t.policy
            .logprobs(&batch)
            .unwrap()
            .iter()
            .map(|lp| lp.mean_all().unwrap().to_scalar::<f32>().unwrap() as f64)
            .collect()
    };
    let before = mean_logp(&t);
    let mut last = None;
    for _ in 0..4 {
        // On-policy: π_old is the current weights.
        let batch: Vec<Scored> = tokens.iter().map(|c| scored(&prompt, c)).collect();
        let old: Vec<Vec<f32>> = t
            .policy
            .logprobs(&batch)
            .unwrap()
            .iter()
            .map(|lp| lp.to_vec1().unwrap())
            .collect();
        let group: Vec<_> = (0..3)
            .map(|i| {
                (
                    tokens[i].clone(),
                    old[i].clone(),
                    reward(&rcfg, &texts[i], &ex.reference),
                )
            })
            .collect();
        let s = t.update(&[0], &[group]).unwrap();
        assert_eq!((s.groups, s.zero_spread_groups), (1, 0));
        assert_eq!(
            s.completion_tokens,
            tokens.iter().map(Vec::len).sum::<usize>()
        );
        last = Some(s);
    }
    let after = mean_logp(&t);
    println!("GRPO update: mean log-prob per completion {before:?} -> {after:?}; {last:?}");
    let gain: Vec<f64> = before.iter().zip(&after).map(|(b, a)| a - b).collect();
    // Ranked by reward, and clearly apart (all three share tokens, so all may drift up).
    assert!(gain[0] > gain[1] && gain[1] > gain[2], "{gain:?}");
    assert!(gain[0] - gain[2] > 0.2, "{gain:?}");
    assert_eq!(t.step, 4);
    assert!(last.unwrap().kl_mean > 0.0);
}

/// A group split into micro-batches (one completion per forward) has the same objective and,
/// by linearity of the gradient, takes the same AdamW step as the group in one forward.
#[test]
fn a_group_split_into_micro_batches_takes_the_same_step() {
    use sega_actors::action::Action;
    use sega_actors::learner::reward::reward;
    use sega_actors::prompt::render_answer;

    let examples: Vec<Example> = demos(11, 1).into_iter().take(1).collect();
    let make = |micro_batch: usize| {
        let lora = LoraConfig {
            r: 4,
            lora_alpha: 8.0,
            lora_dropout: 0.0,
            ..LoraConfig::paper()
        };
        let policy =
            TrainPolicy::load(&tiny(), Trainable::Lora(lora), compact_template(), 1).unwrap();
        let cfg = GrpoConfig {
            lr: 5e-3,
            group_size: 3,
            contexts_per_step: 1,
            micro_batch,
            ..GrpoConfig::default()
        };
        GrpoTrainer::new(policy, &examples, cfg).unwrap()
    };
    let (mut whole, mut split) = (make(3), make(1));
    let ex = &examples[0];
    let texts = [
        ex.target.clone(),
        render_answer(&Action::Impossible, None),
        "no answer here".to_string(),
    ];
    let prompt = whole.policy.encode_example(ex).unwrap();
    let tokens: Vec<Vec<u32>> = texts
        .iter()
        .map(|y| whole.policy.encode_target(y).unwrap())
        .collect();
    let batch: Vec<Scored> = tokens.iter().map(|c| scored(&prompt, c)).collect();
    let old: Vec<Vec<f32>> = whole
        .policy
        .logprobs(&batch)
        .unwrap()
        .iter()
        .map(|lp| lp.to_vec1().unwrap())
        .collect();
    let group: Vec<_> = (0..3)
        .map(|i| {
            let r = reward(&whole.cfg.reward, &texts[i], &ex.reference);
            (tokens[i].clone(), old[i].clone(), r)
        })
        .collect();
    let a = whole.update(&[0], std::slice::from_ref(&group)).unwrap();
    let b = split.update(&[0], &[group]).unwrap();
    assert!((a.loss - b.loss).abs() < 1e-5, "{} vs {}", a.loss, b.loss);
    assert_eq!(a.completion_tokens, b.completion_tokens);
    assert!((a.kl_mean - b.kl_mean).abs() < 1e-7);
    let (wa, wb) = (whole.policy.weights(), split.policy.weights());
    let (mut differ, mut total) = (0, 0);
    for (k, t) in &wa {
        let x: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
        let y: Vec<f32> = wb[k].flatten_all().unwrap().to_vec1().unwrap();
        total += x.len();
        differ += x
            .iter()
            .zip(&y)
            .filter(|(p, q)| (*p - *q).abs() > 1e-6)
            .count();
    }
    // Adam's first step is ±lr wherever the gradient is not ~0: only float noise may differ.
    assert!(differ * 100 < total, "{differ} of {total} weights differ");
}

/// The learner publishes its adapter to a running model server: the swap is acknowledged with
/// the new version, generations after it report that version, and the staleness gate admits
/// data one version old but not two.
#[test]
fn published_adapter_reaches_the_model_server_and_staleness_is_bounded() {
    use std::time::Duration;

    use candle_core::{DType, Device};
    use sega_actors::inference::model::generate::GenerationRequest;
    use sega_actors::inference::model::sampling::SamplingParams;
    use sega_actors::inference::model::server::{ModelServer, Scheduling, ServeConfig};
    use sega_actors::inference::model::weights::Checkpoint;
    use sega_actors::learner::sync::{publish, StalenessGate};

    let ck = Checkpoint::load(&tiny(), &Device::Cpu, DType::F32).unwrap();
    let serve = ServeConfig {
        max_batch: 4,
        max_wait: Duration::from_millis(5),
        scheduling: Scheduling::Continuous,
        kv_budget_bytes: ServeConfig::DEFAULT_KV_BUDGET_BYTES,
        prefix_cache: true,
    };
    let (server, thread) = ModelServer::spawn(ck, serve, 0).unwrap();
    let mut t = lora_sft(4);
    t.train_step().unwrap();
    let root = scratch("publish");
    // The learner's handle on the server goes with the publication (the thread ends with the
    // last handle, below).
    let held = sega_actors::learner::actor::SamplingServer::Model(server.clone());
    let (dir, took) = publish(&t.policy, &held, &root, 1, Duration::from_secs(60)).unwrap();
    drop(held);
    println!("weight sync (save adapter + swap on the server): {took:?}");
    assert!(dir.join("adapter_model.safetensors").is_file());
    let prompt = t.policy.encode_example(&demos(11, 1)[0]).unwrap();
    let done = server
        .generate(GenerationRequest {
            prompt,
            sampling: SamplingParams::greedy(),
            max_new_tokens: 4,
            stop_tokens: Vec::new(),
            stop_strings: Vec::new(),
        })
        .recv_timeout(Duration::from_secs(60))
        .unwrap()
        .unwrap();
    assert_eq!(done.version, 1);
    let mut gate = StalenessGate::new(1);
    assert!(gate.admit(done.version, 1) && gate.admit(done.version, 2));
    assert!(!gate.admit(done.version, 3));
    assert_eq!((gate.admitted, gate.dropped, gate.max_seen), (2, 1, 1));
    drop(server);
    thread.join().unwrap();
}

/// The learner samples and scores the prompt the worker's model acted on: the same tokens
/// (image placeholders included) and the same preprocessed screenshot as the rollout's
/// `Prompter`, and the image reaches the model (a text-only prompt scores a completion
/// differently).
#[test]
fn the_learner_encodes_a_step_exactly_as_the_rollout_prompter_does() {
    use candle_core::{DType, Device};
    use sega_actors::emulator::env::Env;
    use sega_actors::emulator::sim::SimWorld;
    use sega_actors::inference::model::weights::Checkpoint;
    use sega_actors::inference::model_policy::{Decoding, Prompter, StepInput};
    use sega_actors::prompt::PromptContext;

    let task = tasks::suite(11, 1, &["clock".to_string()]).remove(0);
    let mut env = SimWorld::new(DemoConfig::default().screen);
    let obs = env.reset(&task).unwrap();
    let history = Some("Opened the clock app.".to_string());
    let ck = Checkpoint::load(&tiny(), &Device::Cpu, DType::F32).unwrap();
    let prompter = Prompter::new(&ck, compact_template(), Decoding::default());
    let rollout = prompter
        .prompt(&StepInput {
            instruction: &task.instruction,
            obs: &obs,
            context: None,
            history: history.clone(),
            seed: 0,
        })
        .unwrap();

    let policy = TrainPolicy::load(&tiny(), Trainable::Full, compact_template(), 0).unwrap();
    let ctx = PromptContext::of_step(&task.instruction, history, None);
    let learner = policy.encode_prompt(&ctx, Some(&obs.screenshot)).unwrap();
    assert_eq!(learner.ids, rollout.ids);
    assert_eq!((learner.images.len(), rollout.images.len()), (1, 1));
    let (a, b) = (&learner.images[0], &rollout.images[0]);
    assert_eq!(format!("{:?}", a.grid), format!("{:?}", b.grid));
    let pixels =
        |t: &candle_core::Tensor| -> Vec<f32> { t.flatten_all().unwrap().to_vec1().unwrap() };
    assert_eq!(pixels(&a.pixels), pixels(&b.pixels));

    // `--no-image`: the same text, no image placeholders.
    let text_only = TrainPolicy::load(&tiny(), Trainable::Full, compact_template(), 0)
        .unwrap()
        .with_image(false);
    let plain = text_only
        .encode_prompt(&ctx, Some(&obs.screenshot))
        .unwrap();
    assert!(plain.images.is_empty() && plain.ids.len() < learner.ids.len());
    let completion = policy.encode_target("<Answer>wait</Answer>").unwrap();
    let score = |p: &Prompt| -> Vec<f32> {
        policy.logprobs(&[scored(p, &completion)]).unwrap()[0]
            .to_vec1()
            .unwrap()
    };
    let (with, without) = (score(&learner), score(&plain));
    assert_eq!(with.len(), without.len());
    assert!(
        with.iter().zip(&without).any(|(x, y)| (x - y).abs() > 1e-4),
        "the screenshot does not change the completion's log-probs"
    );
}
