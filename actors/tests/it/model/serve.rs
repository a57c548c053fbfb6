//! The model thread: every request is answered under both schedules with the tokens it would
//! get alone, and a weight update lands between batches without losing queued requests.

use std::time::Duration;

use candle_core::{DType, Device, Tensor};
use sega_actors::inference::model::generate::generate;
use sega_actors::inference::model::lora::LoraConfig;
use sega_actors::inference::model::server::{run_offline, ModelServer, Scheduling, ServeConfig};

use super::{fixture_prompt, load_tiny, request, sampled};

fn cfg(scheduling: Scheduling) -> ServeConfig {
    ServeConfig {
        max_batch: 3,
        max_wait: Duration::from_millis(20),
        scheduling,
        kv_budget_bytes: ServeConfig::DEFAULT_KV_BUDGET_BYTES,
        prefix_cache: true,
    }
}

#[test]
fn both_schedules_answer_every_request_with_its_solo_tokens() {
    let ck = load_tiny();
    let prompts = [fixture_prompt(&ck, "image"), fixture_prompt(&ck, "text")];
    let requests = || {
        (0..7)
            .map(|i| request(prompts[i % 2].clone(), sampled(40 + i as u64), 3 + 2 * i))
            .collect::<Vec<_>>()
    };
    let solo: Vec<_> = requests()
        .into_iter()
        .map(|r| generate(&ck.model, None, vec![r]).unwrap().remove(0).tokens)
        .collect();
    let (cont, cont_steps) =
        run_offline(&ck.model, None, requests(), &cfg(Scheduling::Continuous)).unwrap();
    let (dynm, dyn_steps) =
        run_offline(&ck.model, None, requests(), &cfg(Scheduling::Dynamic)).unwrap();
    for i in 0..7 {
        assert_eq!(cont[i].tokens, solo[i], "continuous, request {i}");
        assert_eq!(dynm[i].tokens, solo[i], "dynamic, request {i}");
    }
    // Refilling free slots needs fewer forward steps than waiting for the slowest.
    assert!(
        cont_steps < dyn_steps,
        "continuous {cont_steps} vs dynamic {dyn_steps} steps"
    );
}

#[test]
fn weight_updates_land_between_batches_and_keep_the_queue() {
    let mut ck = load_tiny();
    // An adapter that changes the output: random B.
    let mut lcfg = LoraConfig::paper();
    lcfg.r = 2;
    let adapters = ck.model.init_lora(lcfg, 9).unwrap();
    for (name, var) in adapters.vars() {
        if name.ends_with("lora_B.weight") {
            let t = Tensor::randn(0f32, 0.5, var.shape(), &Device::Cpu).unwrap();
            var.set(&t).unwrap();
        }
    }
    let dir = std::env::temp_dir().join(format!("sega-serve-lora-{}", std::process::id()));
    adapters.save(&dir, "qwen25vl-tiny").unwrap();
    let prompt = fixture_prompt(&ck, "text");
    let base_tokens = generate(
        &ck.model,
        None,
        vec![request(prompt.clone(), sampled(1), 6)],
    )
    .unwrap()[0]
        .tokens
        .clone();
    ck.model
        .attach_lora(&ck.model.load_lora(&dir).unwrap())
        .unwrap();
    let tuned_tokens = generate(
        &ck.model,
        None,
        vec![request(prompt.clone(), sampled(1), 6)],
    )
    .unwrap()[0]
        .tokens
        .clone();
    assert_ne!(base_tokens, tuned_tokens, "the adapter changes nothing");

    for scheduling in [Scheduling::Continuous, Scheduling::Dynamic] {
        let ck = sega_actors::inference::model::weights::Checkpoint::load(
            &super::fixture_dir().join("model"),
            &Device::Cpu,
            DType::F32,
        )
        .unwrap();
        let (server, thread) = ModelServer::spawn(ck, cfg(scheduling), 0).unwrap();
        let before: Vec<_> = (0..4)
            .map(|_| server.generate(request(prompt.clone(), sampled(1), 6)))
            .collect();
        let update = server.update_weights(1, Some(dir.clone()));
        let after: Vec<_> = (0..4)
            .map(|_| server.generate(request(prompt.clone(), sampled(1), 6)))
            .collect();
        assert_eq!(
            update
                .recv_timeout(Duration::from_secs(60))
                .unwrap()
                .unwrap(),
            1
        );
        for rx in before {
            let c = rx.recv_timeout(Duration::from_secs(60)).unwrap().unwrap();
            assert_eq!(
                (c.version, &c.generation.tokens),
                (0, &base_tokens),
                "{scheduling:?}"
            );
        }
        for rx in after {
            let c = rx.recv_timeout(Duration::from_secs(60)).unwrap().unwrap();
            assert_eq!(
                (c.version, &c.generation.tokens),
                (1, &tuned_tokens),
                "{scheduling:?}"
            );
        }
        // A bad adapter is an error answer; the server keeps serving the old version.
        let bad = server.update_weights(2, Some(dir.join("missing")));
        assert!(bad.recv_timeout(Duration::from_secs(60)).unwrap().is_err());
        let c = server
            .generate(request(prompt.clone(), sampled(1), 6))
            .recv_timeout(Duration::from_secs(60))
            .unwrap()
            .unwrap();
        assert_eq!(c.version, 1);
        drop(server);
        thread.join().unwrap();
    }
    std::fs::remove_dir_all(&dir).unwrap();
}
