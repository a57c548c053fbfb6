//! One GRPO step of the Learner actor on sega-tiny, split as the actor runs it: sampling G
//! completions of each context on the model server, the update (reference scoring, policy
//! forward and backward, AdamW), and the weight sync (PEFT save + `UpdateWeights` swap).
//!
//! Baseline, measured in the same run on the same requests: sampling the same completions one
//! at a time (server `max_batch` 1). Printed: seconds per phase and each phase's ratio to the
//! baseline sampling time. Then the update's scoring (forward + backward) of one group with its
//! G completions sharing the prompt's forward, against each completion scored alone. Rewards are assigned by rank within each group (0, 1/(G−1), …, 1):
//! a random sega-tiny earns 0 everywhere, which would leave every group without signal and
//! skip the update, and the update's cost does not depend on the reward values.
//!
//! Prompts use [`PromptTemplate::compact`]: with the paper's system text (~1,000 tokens a
//! prompt) one group of 16 in one training forward needs more than the two-core machine's
//! 24 GB. Sizes: [`CONTEXTS`] contexts x [`G`] completions of [`MAX_NEW`] tokens (no stop tokens, so
//! every completion has exactly that length; `SEGA_BENCH_G` overrides G, at least 2);
//! `SEGA_BENCH_STEPS` steps (default [`STEPS`]).

use std::hint::black_box;
use std::time::{Duration, Instant};

use candle_core::{DType, Device, Tensor};
use criterion::{criterion_group, criterion_main, Criterion};
use sega_actors::emulator::sim::tasks;
use sega_actors::inference::model::generate::GenerationRequest;
use sega_actors::inference::model::lora::LoraConfig;
use sega_actors::inference::model::sampling::SamplingParams;
use sega_actors::inference::model::server::{ModelServer, Scheduling, ServeConfig};
use sega_actors::inference::model::tiny::{create, TinySpec};
use sega_actors::inference::model::train::Scored;
use sega_actors::inference::model::vlm::Prompt;
use sega_actors::inference::model::weights::Checkpoint;
use sega_actors::learner::dataset::{from_simworld, DemoConfig};
use sega_actors::learner::evolve::{GrpoConfig, GrpoTrainer, Sampled};
use sega_actors::learner::policy::{TrainPolicy, Trainable};
use sega_actors::learner::reward::{ParamKind, RewardBreakdown};
use sega_actors::learner::sync::publish;
use sega_actors::prompt::PromptTemplate;

const CONTEXTS: usize = 2;
const G: usize = 8;
const MAX_NEW: usize = 48;
const STEPS: usize = 3;
const LORA_R: usize = 8;

fn server(ck: Checkpoint, max_batch: usize) -> ModelServer {
    let cfg = ServeConfig {
        max_batch,
        max_wait: Duration::from_millis(1),
        scheduling: Scheduling::Continuous,
        kv_budget_bytes: ServeConfig::DEFAULT_KV_BUDGET_BYTES,
        prefix_cache: true,
    };
    ModelServer::spawn(ck, cfg, 0)
        .expect("spawn the model server")
        .0
}

/// G completions of each prompt from `server`, rewarded by rank; the seconds it took.
fn sample(
    server: &ModelServer,
    prompts: &[Prompt],
    g: usize,
    step: usize,
) -> (Vec<Vec<Sampled>>, f64) {
    let t = Instant::now();
    let replies: Vec<Vec<_>> = prompts
        .iter()
        .enumerate()
        .map(|(c, prompt)| {
            (0..g)
                .map(|i| {
                    server.generate(GenerationRequest {
                        prompt: prompt.clone(),
                        sampling: SamplingParams {
                            temperature: 1.0,
                            top_p: 1.0,
                            top_k: 0,
                            seed: (step * 1000 + c * g + i) as u64,
                        },
                        max_new_tokens: MAX_NEW,
                        stop_tokens: vec![],
                        stop_strings: vec![],
                    })
                })
                .collect()
        })
        .collect();
    let groups = replies
        .into_iter()
        .map(|group| {
            group
                .into_iter()
                .enumerate()
                .map(|(i, rx)| {
                    let done = rx.recv().expect("server answers").expect("generation");
                    let total = i as f64 / (g - 1) as f64;
                    let r = RewardBreakdown {
                        format: total,
                        type_match: 0.0,
                        param: 0.0,
                        param_kind: ParamKind::Skipped,
                        acc: 0.0,
                        total,
                    };
                    (done.generation.tokens, done.generation.logprobs, r)
                })
                .collect()
        })
        .collect();
    (groups, t.elapsed().as_secs_f64())
}

fn bench(c: &mut Criterion) {
    let root = std::env::temp_dir().join(format!("sega-learner-bench-{}", std::process::id()));
    let dir = root.join("tiny");
    let spec = TinySpec {
        vocab_size: 2048,
        ..TinySpec::default()
    };
    create(&dir, &spec).expect("create sega-tiny");
    let steps = std::env::var("SEGA_BENCH_STEPS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(STEPS);
    let g: usize = std::env::var("SEGA_BENCH_G")
        .ok()
        .and_then(|s| s.parse().ok())
        .filter(|&g| g >= 2)
        .unwrap_or(G);
    let filters = ["clock".to_string()];
    let demo = DemoConfig {
        horizon: 1,
        max_steps: 3,
        ..DemoConfig::default()
    };
    let examples = from_simworld(&tasks::suite(3, 1, &filters), &demo).expect("demonstrations");
    let lora = LoraConfig {
        r: LORA_R,
        lora_alpha: 2.0 * LORA_R as f64,
        ..LoraConfig::paper()
    };
    let policy = TrainPolicy::load(&dir, Trainable::Lora(lora), PromptTemplate::compact(), 0)
        .expect("load the policy");
    let cfg = GrpoConfig {
        lr: 1e-3,
        group_size: g,
        contexts_per_step: CONTEXTS,
        max_new_tokens: MAX_NEW,
        ..GrpoConfig::default()
    };
    let mut trainer = GrpoTrainer::online(policy, cfg).expect("trainer");
    let prompts: Vec<Prompt> = examples
        .iter()
        .take(CONTEXTS)
        .map(|e| trainer.policy.encode_example(e).expect("prompt"))
        .collect();
    let load = || Checkpoint::load(&dir, &Device::Cpu, DType::F32).expect("load sega-tiny");
    let one = server(load(), 1);
    let batched = server(load(), CONTEXTS * g);
    println!(
        "GRPO step on sega-tiny (compact template, LoRA r{LORA_R}): {CONTEXTS} contexts x G {g} x \
         {MAX_NEW} new tokens, prompts {:?} tokens, {steps} steps",
        prompts.iter().map(|p| p.ids.len()).collect::<Vec<_>>()
    );
    println!("{:<34} {:>9} {:>10}", "phase", "seconds", "vs base");
    let (mut base, mut sampled, mut update, mut sync) = (0.0, 0.0, 0.0, 0.0);
    for step in 0..steps {
        let (_, b) = sample(&one, &prompts, g, step);
        let (groups, s) = sample(&batched, &prompts, g, step);
        let t = Instant::now();
        let st = trainer.update_prompts(&prompts, &groups).expect("update");
        assert_eq!(st.zero_spread_groups, 0, "ranked rewards always spread");
        let u = t.elapsed().as_secs_f64();
        let (_, took) = publish(
            &trainer.policy,
            &sega_actors::protocol::SamplingServer::Model(batched.clone()),
            &root.join("published"),
            step as u64 + 1,
            Duration::from_secs(600),
        )
        .expect("publish");
        base += b;
        sampled += s;
        update += u;
        sync += took.as_secs_f64();
    }
    let n = steps as f64;
    let rows = [
        ("sample, server batch 1 (baseline)", base / n),
        ("sample, server continuous batch", sampled / n),
        ("update (ref + fwd + bwd + AdamW)", update / n),
        ("weight sync (save + swap)", sync / n),
        (
            "step = sample + update + sync",
            (sampled + update + sync) / n,
        ),
    ];
    for (name, secs) in rows {
        println!("{name:<34} {secs:>9.3} {:>9.3}x", secs / (base / n));
    }

    // The update's scoring of one group, forward and backward: its G completions sharing one
    // forward of their prompt (as the learner runs it) against each scored alone (the baseline:
    // G prompt forwards, what packing every sequence whole costs), on the same completions.
    let (groups, _) = sample(&batched, &prompts[..1], g, steps);
    let group: Vec<Scored> = groups[0]
        .iter()
        .map(|(t, _, _)| Scored {
            prompt: prompts[0].clone(),
            completion: t.clone(),
        })
        .collect();
    let score = |batches: Vec<&[Scored]>| {
        let t = Instant::now();
        let mut total: Option<Tensor> = None;
        for b in batches {
            for lp in trainer.policy.logprobs(b).expect("score") {
                let s = lp.sum_all().expect("sum");
                total = Some(match total {
                    Some(t) => (t + s).expect("add"),
                    None => s,
                });
            }
        }
        black_box(total.expect("a group").backward().expect("backward"));
        t.elapsed().as_secs_f64()
    };
    let (mut alone, mut shared) = (0.0, 0.0);
    for _ in 0..steps {
        alone += score(group.chunks(1).collect());
        shared += score(vec![&group[..]]);
    }
    println!(
        "{:<34} {:>9.3} {:>9.3}x",
        format!("score G {g}, each alone (baseline)"),
        alone / n,
        1.0
    );
    println!(
        "{:<34} {:>9.3} {:>9.3}x",
        format!("score G {g}, sharing the prompt"),
        shared / n,
        shared / alone
    );

    // Criterion times the update on one group of 2 short completions (a full step takes too
    // long for its sampling on two cores; the table above has those).
    let small: Vec<Vec<Sampled>> = sample(&batched, &prompts[..1], g, 0)
        .0
        .into_iter()
        .map(|group| {
            group
                .into_iter()
                .step_by(g - 1)
                .map(|(t, lp, r)| (t[..8].to_vec(), lp[..8].to_vec(), r))
                .collect()
        })
        .collect();
    let mut bg = c.benchmark_group("grpo");
    bg.sample_size(10);
    bg.bench_function("update_1x2x8", |bch| {
        bch.iter(|| {
            black_box(
                trainer
                    .update_prompts(&prompts[..1], &small)
                    .expect("update"),
            )
        })
    });
    bg.finish();
    let _ = std::fs::remove_dir_all(&root);
}

criterion_group!(benches, bench);
criterion_main!(benches);
