//! The engine backend against a real HTTP server: `segactl serve`'s router over sega-tiny on
//! 127.0.0.1:0, driven by the OpenAI-compatible client. A seeded greedy rollout through HTTP
//! records the episodes the in-process model records; an adapter loaded over HTTP serves the
//! next requests (a failed load keeps the previous one); bad input is a 400, the bearer token is
//! enforced; an engine that is down, garbled or slow gets retries, then a clear error, and a
//! flaky one loses no episode.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::{Arc, OnceLock};
use std::time::Duration;

use axum::body::Bytes;
use axum::extract::State;
use axum::routing::post;
use candle_core::{DType, Device, Tensor};
use sega_actors::emulator::sim::tasks;
use sega_actors::inference::engine::policy::{EnginePolicy, CHECK_EVERY};
use sega_actors::inference::engine::{
    EngineClient, EngineConfig, EngineError, EngineFlavor, RetryPolicy,
};
use sega_actors::inference::model::config::Config;
use sega_actors::inference::model::encoder::PromptEncoder;
use sega_actors::inference::model::lora::LoraConfig;
use sega_actors::inference::model::sampling::SamplingParams;
use sega_actors::inference::model::server::{Scheduling, ServeConfig};
use sega_actors::inference::model::tiny::{create, TinySpec};
use sega_actors::inference::model::weights::Checkpoint;
use sega_actors::inference::model_policy::{
    self, step_seed, Decoding, ModelPolicy, ModelSpec, Published, StepInput,
};
use sega_actors::inference::openai::request::Limits;
use sega_actors::inference::openai::serve::{self, ServeOptions};
use sega_actors::inference::policy::Decision;
use sega_actors::learner::actor::SamplingServer;
use sega_actors::learner::groups::{sample_groups, Answer, GroupRequest, GroupSettings};
use sega_actors::prompt::PromptTemplate;
use sega_actors::protocol::step::StepRequest;
use sega_actors::rollout::{self, PolicyFactory, RestartPolicy, RolloutConfig, Timeouts};
use sega_actors::trajectory::{read_episodes, EpisodeRecord};

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("sega-engine-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

fn tiny() -> PathBuf {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = scratch("tiny");
        let spec = TinySpec {
            vocab_size: 2048,
            ..TinySpec::default()
        };
        create(&dir, &spec).unwrap();
        dir
    })
    .clone()
}

/// A LoRA adapter with random B (so it changes the output), saved in the PEFT layout under a
/// directory of `name` (each test its own: tests run side by side, and B is not seeded).
fn random_adapter(model: &Path, name: &str) -> PathBuf {
    let ck = Checkpoint::load(model, &Device::Cpu, DType::F32).unwrap();
    let mut lcfg = LoraConfig::paper();
    lcfg.r = 2;
    let adapters = ck.model.init_lora(lcfg, 11).unwrap();
    for (name, var) in adapters.vars() {
        if name.ends_with("lora_B.weight") {
            var.set(&Tensor::randn(0f32, 0.5, var.shape(), &Device::Cpu).unwrap())
                .unwrap();
        }
    }
    let out = scratch(&format!("adapter-{name}"));
    adapters.save(&out, "sega-tiny").unwrap();
    out
}

fn template() -> PromptTemplate {
    PromptTemplate::new(
        "You are a GUI agent. Answer with <History_Summary> and <Answer> sections.".into(),
        "Task: {instruction}\nRules: {semantic}\nExperiences: {experiential}\nRecent: {episodic}\n\
         Summary: {history_summary}"
            .into(),
    )
    .unwrap()
}

fn decoding() -> Decoding {
    Decoding {
        temperature: 0.0,
        max_new_tokens: 6,
        ..Decoding::default()
    }
}

fn spec(adapter: Option<PathBuf>) -> ModelSpec {
    let mut spec = ModelSpec::new(&tiny());
    spec.decoding = decoding();
    spec.template = template();
    spec.seed = 3;
    spec.adapter = adapter;
    spec
}

/// `segactl serve`'s router over sega-tiny on 127.0.0.1:0; its `/v1` base URL.
async fn start_server(api_key: Option<&str>) -> String {
    let opts = ServeOptions {
        name: "sega".into(),
        adapter: None,
        api_key: api_key.map(String::from),
        limits: Limits::default(),
        body_limit: 4 << 20,
        serve: ServeConfig {
            max_batch: 8,
            max_wait: Duration::from_millis(2),
            scheduling: Scheduling::Continuous,
            kv_budget_bytes: ServeConfig::DEFAULT_KV_BUDGET_BYTES,
            prefix_cache: true,
        },
    };
    let (state, _thread) = serve::start(&tiny(), &Device::Cpu, &opts).unwrap();
    listen(serve::router(state, opts.body_limit)).await
}

async fn listen(router: axum::Router) -> String {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    tokio::spawn(async move { axum::serve(listener, router).await });
    format!("http://{addr}/v1")
}

fn client(base_url: &str, retries: u32, timeout: Duration) -> EngineClient {
    EngineClient::new(EngineConfig {
        base_url: base_url.into(),
        model: "sega".into(),
        flavor: Default::default(),
        api_key: None,
        timeout,
        retry: RetryPolicy {
            retries,
            base: Duration::from_millis(5),
            max: Duration::from_millis(20),
        },
        max_in_flight: 8,
    })
    .unwrap()
}

fn engine(base_url: &str, retries: u32) -> EnginePolicy {
    EnginePolicy::new(
        client(base_url, retries, Duration::from_secs(120)),
        template(),
        decoding(),
        3,
    )
}

fn rollout_cfg(dir: &Path, policy: Arc<dyn PolicyFactory>) -> RolloutConfig {
    let mut suite: Vec<_> = tasks::suite(5, 1, &["clock.".to_string(), "settings.".to_string()])
        .into_iter()
        .take(3)
        .collect();
    for t in &mut suite {
        t.step_budget = 3;
    }
    RolloutConfig {
        memory: None,
        run_dir: dir.to_path_buf(),
        tasks: suite,
        group_size: 1,
        workers: 1,
        screenshots: false,
        env: crate::small_sim(),
        policy,
        timeouts: Timeouts {
            inference: Duration::from_secs(120),
            ..Timeouts::default()
        },
        restart: RestartPolicy::default(),
        learner: None,
    }
}

async fn run(
    dir: &Path,
    policy: Arc<dyn PolicyFactory>,
) -> (Vec<EpisodeRecord>, rollout::RolloutOutcome) {
    let handle = rollout::start(rollout_cfg(dir, policy)).await.unwrap();
    let outcome = tokio::time::timeout(Duration::from_secs(600), handle.wait())
        .await
        .expect("the rollout finishes")
        .unwrap();
    let mut records = read_episodes(&dir.join("episodes.jsonl")).unwrap().records;
    records.sort_by(|a, b| a.episode_id.cmp(&b.episode_id));
    (records, outcome)
}

fn assert_same_episodes(a: &[EpisodeRecord], b: &[EpisodeRecord]) {
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(b) {
        assert_eq!(x.episode_id, y.episode_id);
        assert_eq!(x.steps.len(), y.steps.len(), "{}", x.episode_id);
        for (s, t) in x.steps.iter().zip(&y.steps) {
            assert_eq!(
                (&s.action, &s.output),
                (&t.action, &t.output),
                "{}",
                x.episode_id
            );
            let (lp, lq) = (s.logprobs.as_ref().unwrap(), t.logprobs.as_ref().unwrap());
            assert_eq!(lp.len(), lq.len());
            assert!(!lp.is_empty(), "log-probs are recorded");
            for (p, q) in lp.iter().zip(lq) {
                assert!(
                    (p - q).abs() < 1e-4,
                    "{}: log-prob {p} vs {q}",
                    x.episode_id
                );
            }
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_greedy_rollout_through_serve_records_the_in_process_episodes() {
    let url = start_server(None).await;
    let (local, _) = run(&scratch("local"), Arc::new(ModelPolicy::new(spec(None)))).await;
    let (remote, _) = run(&scratch("remote"), Arc::new(engine(&url, 2))).await;
    assert_eq!(local.len(), 3);
    assert_same_episodes(&local, &remote);
    assert!(remote.iter().all(|r| r.policy == "engine"));
}

/// One step on a SimWorld screen, in-process (`adapter` attached) and through the engine.
fn step_input() -> (
    Arc<sega_actors::task::TaskInstance>,
    sega_actors::observation::Observation,
) {
    let (task, obs) = crate::small_first_screen(1, "settings.wifi");
    (Arc::new(task), obs)
}

fn in_process(adapter: Option<PathBuf>) -> Decision {
    let (task, obs) = step_input();
    let spec = spec(adapter.clone());
    let served = model_policy::serve(
        &spec,
        &Published {
            version: 0,
            adapter,
        },
    )
    .unwrap();
    let input = StepInput {
        instruction: &task.instruction,
        obs: &obs,
        context: None,
        history: None,
        seed: step_seed(spec.seed, "e", 0),
    };
    let completion = served
        .server
        .generate(served.prompter.request(&input).unwrap())
        .recv()
        .unwrap()
        .unwrap();
    served.prompter.decide(&completion, &obs)
}

async fn through(engine: &EnginePolicy) -> Decision {
    let (task, obs) = step_input();
    let step = StepRequest {
        episode: "e".into(),
        task,
        obs,
        context: None,
        step: 0,
        history: None,
    };
    engine.act(step).await.unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_adapter_loaded_over_http_serves_the_next_requests() {
    let adapter = random_adapter(&tiny(), "loaded");
    let url = start_server(None).await;
    let e = engine(&url, 0);
    let (base, tuned) = (in_process(None), in_process(Some(adapter.clone())));
    assert_ne!(base.output, tuned.output, "the adapter changes the answer");
    let before = through(&e).await;
    assert_eq!(before.output, base.output);
    // A synchronous session (the thread-per-worker baseline's way) plays the same step.
    let factory: Arc<dyn PolicyFactory> = Arc::new(e.clone());
    let action = std::thread::spawn(move || {
        let (task, obs) = step_input();
        let mut session = factory.create(0);
        session.begin(&task).unwrap();
        session.act(&obs).unwrap()
    })
    .join()
    .unwrap();
    assert_eq!(action, base.action);
    assert_eq!(e.publish(1, Some(adapter.clone())).await.unwrap(), 1);
    let after = through(&e).await;
    assert_eq!((&after.output, after.version), (&tuned.output, 1));
    let (p, q) = (after.logprobs.unwrap(), tuned.logprobs.unwrap());
    assert!(
        p.iter().zip(&q).all(|(a, b)| (a - b).abs() < 1e-4),
        "{p:?} vs {q:?}"
    );
    // A failed load is an error and leaves version 1 serving.
    let bogus = scratch("not-an-adapter");
    std::fs::create_dir_all(&bogus).unwrap();
    let err = e.publish(2, Some(bogus)).await.unwrap_err();
    assert!(err.to_string().contains("HTTP 400"), "{err}");
    let still = through(&e).await;
    assert_eq!((&still.output, still.version), (&tuned.output, 1));
    // The base model is one request away: its name swaps the adapter out again.
    assert_eq!(e.publish(0, None).await.unwrap(), 0);
    assert_eq!(through(&e).await.output, base.output);
}

/// SGLang loads adapters at `/load_lora_adapter` on the server's root: weight sync of that
/// flavor posts there (segactl serve answers both paths) and the next requests are served by
/// the adapter.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_sglang_flavor_loads_adapters_at_the_servers_root() {
    let adapter = random_adapter(&tiny(), "sglang");
    let url = start_server(None).await;
    let mut c = client(&url, 0, Duration::from_secs(120));
    c.cfg.flavor = EngineFlavor::Sglang;
    let e = EnginePolicy::new(c, template(), decoding(), 3);
    let tuned = in_process(Some(adapter.clone()));
    assert_eq!(e.publish(1, Some(adapter)).await.unwrap(), 1);
    let after = through(&e).await;
    assert_eq!((&after.output, after.version), (&tuned.output, 1));
    // Against a server that has only the root path, SGLang's load lands and vLLM's does not.
    let root_only = axum::Router::new().route(
        "/load_lora_adapter",
        axum::routing::post(|| async { r#"{"success": true}"# }),
    );
    let mut c = client(&listen(root_only).await, 0, Duration::from_secs(5));
    c.cfg.flavor = EngineFlavor::Sglang;
    c.load_adapter("x", "/adapters/x").await.unwrap();
    c.cfg.flavor = EngineFlavor::Vllm;
    let err = c.load_adapter("x", "/adapters/x").await.unwrap_err();
    assert!(err.to_string().contains("404"), "{err}");
}

/// The llama-cpp flavor's requests (`top_logprobs`, and the neutral `top_k`, `min_p` and
/// `repeat_penalty` that turn llama.cpp's sampling filters off) are served by `segactl serve`
/// as the plain ones are; publishing an adapter through it is refused without a request and
/// leaves the base serving (llama.cpp's own server is tested in the segactl crate).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_llama_cpp_flavor_samples_as_in_process_and_loads_no_adapter() {
    let url = start_server(None).await;
    let mut c = client(&url, 0, Duration::from_secs(120));
    c.cfg.flavor = EngineFlavor::LlamaCpp;
    let e = EnginePolicy::new(c, template(), decoding(), 3);
    let base = in_process(None);
    let step = through(&e).await;
    assert_eq!(step.output, base.output);
    let (p, q) = (step.logprobs.unwrap(), base.logprobs.unwrap());
    assert!(
        p.len() == q.len() && p.iter().zip(&q).all(|(a, b)| (a - b).abs() < 1e-4),
        "{p:?} vs {q:?}"
    );
    let adapter = random_adapter(&tiny(), "llama-cpp");
    let err = e.publish(1, Some(adapter)).await.unwrap_err();
    assert_eq!(err.kind(), "unsupported", "{err}");
    assert_eq!(e.current().version, 0);
    assert_eq!(through(&e).await.output, base.output);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_input_is_a_400_and_the_bearer_token_is_enforced() {
    let url = start_server(Some("s3cret")).await;
    // A connection of its own for every request: the server answers the oversized body's 413
    // before reading it and closes that connection, which a pooled client would reuse for the
    // next request (hyper's IncompleteMessage; CI saw it).
    let http = reqwest::Client::builder()
        .pool_max_idle_per_host(0)
        .build()
        .unwrap();
    let chat = format!("{url}/chat/completions");
    let good = serde_json::json!({"model": "sega", "max_tokens": 2,
        "messages": [{"role": "user", "content": "hi"}]});
    let post = |body: Vec<u8>, key: Option<&str>| {
        let mut r = http.post(&chat).body(body);
        if let Some(k) = key {
            r = r.bearer_auth(k);
        }
        r.send()
    };
    let body = serde_json::to_vec(&good).unwrap();
    assert_eq!(post(body.clone(), None).await.unwrap().status(), 401);
    assert_eq!(
        post(body.clone(), Some("s3cre")).await.unwrap().status(),
        401
    );
    let health = http
        .get(url.replace("/v1", "/health"))
        .send()
        .await
        .unwrap();
    assert_eq!(health.status(), 200, "health needs no token");
    for bad in [
        &b"{nope"[..],
        br#"{"model":"sega","messages":[]}"#,
        br#"[1,2]"#,
    ] {
        let r = post(bad.to_vec(), Some("s3cret")).await.unwrap();
        assert_eq!(r.status(), 400);
        let v: serde_json::Value = r.json().await.unwrap();
        assert_eq!(v["error"]["type"], "invalid_request_error", "{v}");
        assert!(v["error"]["message"].as_str().unwrap().len() > 10, "{v}");
    }
    let unknown =
        serde_json::json!({"model": "nope", "messages": [{"role": "user", "content": "hi"}]});
    let r = post(serde_json::to_vec(&unknown).unwrap(), Some("s3cret"))
        .await
        .unwrap();
    assert_eq!(r.status(), 404);
    let huge = vec![b' '; 5 << 20];
    assert_eq!(post(huge, Some("s3cret")).await.unwrap().status(), 413);
    // Still serving after all that.
    let r = post(body, Some("s3cret")).await.unwrap();
    assert_eq!(r.status(), 200);
    let v: serde_json::Value = r.json().await.unwrap();
    assert_eq!(v["usage"]["completion_tokens"], 2, "{v}");
    let models: serde_json::Value = http
        .get(format!("{url}/models"))
        .bearer_auth("s3cret")
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(models["data"][0]["id"], "sega");
}

/// A front that answers every request with `answer(n)` (n counts requests from 0), or, for
/// `None`, forwards it to `upstream`.
async fn flaky(
    upstream: Option<String>,
    answer: fn(u32) -> Option<(u16, &'static str)>,
) -> (String, Arc<AtomicU32>) {
    #[derive(Clone)]
    struct Front {
        upstream: Option<String>,
        answer: fn(u32) -> Option<(u16, &'static str)>,
        count: Arc<AtomicU32>,
        http: reqwest::Client,
    }
    async fn handle(State(f): State<Front>, body: Bytes) -> (axum::http::StatusCode, Vec<u8>) {
        let n = f.count.fetch_add(1, Ordering::SeqCst);
        let status = |c| axum::http::StatusCode::from_u16(c).unwrap();
        match ((f.answer)(n), &f.upstream) {
            (Some((code, text)), _) if text == "hang" && code == 0 => {
                std::future::pending::<()>().await;
                unreachable!()
            }
            (Some((code, text)), _) => (status(code), text.as_bytes().to_vec()),
            (None, Some(up)) => {
                let r = f
                    .http
                    .post(format!("{up}/chat/completions"))
                    .body(body)
                    .send()
                    .await
                    .unwrap();
                (
                    status(r.status().as_u16()),
                    r.bytes().await.unwrap().to_vec(),
                )
            }
            (None, None) => (status(500), b"no upstream".to_vec()),
        }
    }
    let count = Arc::new(AtomicU32::new(0));
    let front = Front {
        upstream,
        answer,
        count: count.clone(),
        http: reqwest::Client::new(),
    };
    let router = axum::Router::new()
        .route("/v1/chat/completions", post(handle))
        .with_state(front);
    (listen(router).await, count)
}

fn hi() -> sega_actors::inference::openai::wire::ChatRequest {
    serde_json::from_value(serde_json::json!({"model": "sega",
        "messages": [{"role": "user", "content": "hi"}]}))
    .unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_engine_down_garbled_or_slow_gets_retries_then_a_clear_error() {
    // Down: nothing listens on the port.
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let down = client(
        &format!("http://127.0.0.1:{port}/v1"),
        2,
        Duration::from_secs(5),
    );
    let e = down.chat(&hi()).await.unwrap_err();
    assert!(
        matches!(&e, EngineError::Exhausted { attempts: 3, last, .. } if last.kind() == "unreachable"),
        "{e:?}"
    );
    assert!(format!("{e:#}").contains("gave up after 3 attempts"), "{e}");
    // Garbage with a 200.
    let (url, count) = flaky(None, |_| Some((200, "<html>oops</html>"))).await;
    let e = client(&url, 2, Duration::from_secs(5))
        .chat(&hi())
        .await
        .unwrap_err();
    assert!(
        matches!(&e, EngineError::Exhausted { last, .. } if last.kind() == "malformed"),
        "{e:?}"
    );
    assert_eq!(count.load(Ordering::SeqCst), 3, "first try and two retries");
    // Slow: the engine never answers; each attempt times out.
    let (url, count) = flaky(None, |_| Some((0, "hang"))).await;
    let e = client(&url, 1, Duration::from_millis(200))
        .chat(&hi())
        .await
        .unwrap_err();
    assert!(
        matches!(&e, EngineError::Exhausted { last, .. } if last.kind() == "timeout"),
        "{e:?}"
    );
    assert_eq!(count.load(Ordering::SeqCst), 2);
    // A refusal is not retried.
    let (url, count) = flaky(None, |_| Some((401, "no"))).await;
    let e = client(&url, 3, Duration::from_secs(5))
        .chat(&hi())
        .await
        .unwrap_err();
    assert_eq!((e.kind(), count.load(Ordering::SeqCst)), ("status_4xx", 1));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_flaky_engine_loses_no_episode() {
    let url = start_server(None).await;
    // The 2nd request answers garbage, the 6th a 503: with no retries each is a step's error,
    // the worker fails and its episode is played again on a fresh env.
    let (front, count) = flaky(Some(url), |n| match n {
        1 => Some((200, "garbage")),
        5 => Some((503, "overloaded")),
        _ => None,
    })
    .await;
    let (records, outcome) = run(&scratch("flaky"), Arc::new(engine(&front, 0))).await;
    let ids: BTreeSet<_> = records.iter().map(|r| r.episode_id.clone()).collect();
    assert_eq!((records.len(), ids.len()), (3, 3), "every episode, once");
    let steps: usize = records.iter().map(|r| r.steps.len()).sum();
    assert!(
        count.load(Ordering::SeqCst) as usize >= steps + 2,
        "failed steps were asked again"
    );
    assert!(
        outcome
            .restarts_by
            .iter()
            .any(|(_, cause, _)| cause == "inference"),
        "{:?}",
        outcome.restarts_by
    );
    for r in &records {
        assert_ne!(
            r.outcome,
            sega_actors::trajectory::Outcome::Error,
            "{:?}",
            r.error
        );
    }
}

/// The error counter of failed adapter loads, summed over its kinds.
fn failed_loads(snap: &metrics_util::debugging::Snapshotter) -> u64 {
    use metrics_util::debugging::DebugValue;
    snap.snapshot()
        .into_vec()
        .into_iter()
        .filter(|(k, ..)| k.key().name() == sega_actors::telemetry::ENGINE_ERRORS)
        .filter(|(k, ..)| {
            k.key()
                .labels()
                .any(|l| l.key() == "op" && l.value() == "load_adapter")
        })
        .map(|(.., v)| match v {
            DebugValue::Counter(n) => n,
            _ => 0,
        })
        .sum()
}

/// The learner's way of publishing (`UpdateWeights` to the Inference actor) loads the adapter
/// into the engine; a failed load is an error reply and an error metric, and the previous
/// version keeps serving.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn weights_published_to_inference_load_into_the_engine() {
    use sega_actors::inference::actor::InferenceMessage;
    let snap = crate::rollout::snapshotter();
    let adapter = random_adapter(&tiny(), "published");
    let url = start_server(None).await;
    let policy = Arc::new(engine(&url, 0));
    let dir = scratch("publish");
    let handle = rollout::start(rollout_cfg(&dir, policy.clone()))
        .await
        .unwrap();
    let inference = tokio::time::timeout(Duration::from_secs(60), async {
        loop {
            if let Some(i) = handle.peers.get().inference {
                break i;
            }
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    })
    .await
    .expect("the Inference actor starts");
    let publish = |adapter: PathBuf, version: u64| {
        inference.call(
            move |reply| InferenceMessage::UpdateWeights {
                version,
                adapter: Some(adapter),
                reply,
            },
            Some(Duration::from_secs(120)),
        )
    };
    let v = publish(adapter.clone(), 1).await.unwrap().unwrap().unwrap();
    assert_eq!((v, policy.current().version), (1, 1));
    assert_eq!(policy.current().name, "sega-v1");
    let before = failed_loads(snap);
    let bogus = scratch("bogus-adapter");
    let e = publish(bogus, 2).await.unwrap().unwrap().unwrap_err();
    assert!(e.to_string().contains("load adapter"), "{e}");
    assert_eq!(policy.current().version, 1, "version 1 keeps serving");
    assert_eq!(failed_loads(snap), before + 1);
    tokio::time::timeout(Duration::from_secs(600), handle.wait())
        .await
        .expect("the rollout finishes")
        .unwrap();
    let records = read_episodes(&dir.join("episodes.jsonl")).unwrap().records;
    assert_eq!(records.len(), 3);
}

/// G completions of a step's context, as the learner samples its GRPO groups (sampled at
/// temperature 1 from seeds), on `server`.
fn learner_group(server: SamplingServer) -> Vec<Answer> {
    let (task, obs) = step_input();
    let encoder = PromptEncoder::from_dir(&tiny(), template(), true).unwrap();
    let input = StepInput {
        instruction: &task.instruction,
        obs: &obs,
        context: None,
        history: None,
        seed: 0,
    };
    let context = input.context();
    let prompt = encoder.encode(&context, Some(&obs.screenshot)).unwrap();
    let request = GroupRequest {
        prompt: &prompt,
        context: &context,
        screenshot: Some(&obs.screenshot),
        sampling: (0..3)
            .map(|i| SamplingParams {
                temperature: 1.0,
                top_p: 1.0,
                top_k: 0,
                seed: 40 + i,
            })
            .collect(),
    };
    let settings = GroupSettings {
        max_new_tokens: 6,
        stop_tokens: Config::from_file(&tiny().join("config.json"))
            .unwrap()
            .eos_token_ids,
        timeout: Duration::from_secs(120),
    };
    let mut groups = sample_groups(&server, &[request], &settings)
        .unwrap()
        .expect("the server answers");
    groups.remove(0).expect("the group is sampled")
}

/// The online learner's GRPO groups through the engine are the in-process groups, token for
/// token, under the adapter it published to each (so a `--learn` rollout through an engine
/// trains as in-process); and every engine answer's prompt token ids (vLLM's
/// `return_token_ids`, which `segactl serve` answers) equal the in-process encoder's, while an
/// encoder that builds another prompt is caught and counted.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_learners_groups_through_the_engine_are_the_in_process_ones_token_for_token() {
    let adapter = random_adapter(&tiny(), "groups");
    let url = start_server(None).await;
    let encoder = PromptEncoder::from_dir(&tiny(), template(), true).unwrap();
    let e = engine(&url, 0).with_encoder(encoder);
    e.publish(1, Some(adapter.clone())).await.unwrap();
    let served = model_policy::serve(&spec(None), &Published::default()).unwrap();
    served
        .server
        .update_weights(1, Some(adapter))
        .recv()
        .unwrap()
        .unwrap();

    let (model, engine_side) = (
        SamplingServer::Model(served.server.clone()),
        SamplingServer::Engine {
            policy: e.clone(),
            runtime: tokio::runtime::Handle::current(),
        },
    );
    let (local, remote) =
        tokio::task::spawn_blocking(move || (learner_group(model), learner_group(engine_side)))
            .await
            .unwrap();
    assert_eq!(local.len(), 3);
    let distinct: BTreeSet<&Vec<u32>> = local.iter().map(|a| &a.tokens).collect();
    assert!(distinct.len() > 1, "the seeds sample different completions");
    for (a, b) in local.iter().zip(&remote) {
        assert_eq!(a.tokens, b.tokens, "token for token");
        assert_eq!(
            (a.version, b.version),
            (1, 1),
            "under the published adapter"
        );
        assert_eq!(a.logprobs.len(), b.logprobs.len());
        for (p, q) in a.logprobs.iter().zip(&b.logprobs) {
            assert!((p - q).abs() < 1e-4, "log-prob {p} vs {q}");
        }
    }
    assert_eq!(
        e.prompt_checks(),
        (3, 0),
        "each group member's prompt checked"
    );
    through(&e).await;
    assert_eq!(e.prompt_checks(), (4, 0), "and a rollout step's");
    // Rollout steps are checked one in CHECK_EVERY (a second encode each, on this side).
    for _ in 1..CHECK_EVERY {
        through(&e).await;
    }
    assert_eq!(e.prompt_checks(), (4, 0));
    through(&e).await;
    assert_eq!(e.prompt_checks(), (5, 0));

    // An encoder that leaves the screenshot out tokenizes another prompt than the one sent.
    let textual = PromptEncoder::from_dir(&tiny(), template(), false).unwrap();
    let wrong = engine(&url, 0).with_encoder(textual);
    through(&wrong).await;
    assert_eq!(wrong.prompt_checks(), (0, 1));
    // Without an encoder here, no token ids are asked for and nothing is checked.
    let plain = engine(&url, 0);
    through(&plain).await;
    assert_eq!(plain.prompt_checks(), (0, 0));
}

/// A front for `/v1/chat/completions` and `/v1/load_lora_adapter` forwarding to whichever
/// server `upstream` names now (a restart moves the engine to a fresh one).
async fn switchable(upstream: Arc<std::sync::Mutex<String>>) -> String {
    #[derive(Clone)]
    struct Front {
        upstream: Arc<std::sync::Mutex<String>>,
        http: reqwest::Client,
    }
    async fn forward(
        f: Front,
        path: &'static str,
        body: Bytes,
    ) -> (axum::http::StatusCode, Vec<u8>) {
        let up = f.upstream.lock().unwrap().clone();
        let r = f
            .http
            .post(format!("{up}{path}"))
            .header("content-type", "application/json")
            .body(body)
            .send()
            .await
            .unwrap();
        let code = axum::http::StatusCode::from_u16(r.status().as_u16()).unwrap();
        (code, r.bytes().await.unwrap().to_vec())
    }
    let front = Front {
        upstream,
        http: reqwest::Client::new(),
    };
    let router = axum::Router::new()
        .route(
            "/v1/chat/completions",
            post(|State(f): State<Front>, b: Bytes| forward(f, "/chat/completions", b)),
        )
        .route(
            "/v1/load_lora_adapter",
            post(|State(f): State<Front>, b: Bytes| forward(f, "/load_lora_adapter", b)),
        )
        .with_state(front);
    listen(router).await
}

/// An engine that restarted has forgotten the adapters loaded at run time: the next request
/// naming the current one is a 404, and the backend loads it again and is answered by it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_engine_that_restarted_gets_the_current_adapter_loaded_again() {
    let adapter = random_adapter(&tiny(), "restarted");
    let upstream = Arc::new(std::sync::Mutex::new(start_server(None).await));
    let e = engine(&switchable(upstream.clone()).await, 0);
    let tuned = in_process(Some(adapter.clone()));
    e.publish(1, Some(adapter)).await.unwrap();
    assert_eq!(through(&e).await.output, tuned.output);
    *upstream.lock().unwrap() = start_server(None).await;
    let after = through(&e).await;
    assert_eq!((&after.output, after.version), (&tuned.output, 1));
}
