//! `segactl serve` as a process on 127.0.0.1:0 and `segactl rollout --inference openai:URL`
//! against it: a seeded greedy rollout over HTTP records the episodes (actions, outputs and
//! log-probabilities) the in-process model records, with the bearer token read from a file by
//! both sides.

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};

use crate::common::{
    greedy_rollout_args, scratch, segactl, segactl_owned, sorted_episodes as episodes, text,
    TINY_LEARNER,
};

/// A `segactl serve` child, killed when dropped.
struct Server {
    child: Child,
    url: String,
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn serve(model: &Path, key_file: &Path) -> Server {
    let mut child = Command::new(env!("CARGO_BIN_EXE_segactl"))
        .args([
            "serve",
            "--model",
            model.to_str().unwrap(),
            "--listen",
            "127.0.0.1:0",
        ])
        .args(["--api-key-file", key_file.to_str().unwrap()])
        .env_remove("SEGA_API_KEY")
        .stdout(Stdio::piped())
        .spawn()
        .expect("starting segactl serve");
    let stdout = child.stdout.take().unwrap();
    // The first line names the bound address, once the model is loaded and the port open.
    let mut line = String::new();
    BufReader::new(stdout).read_line(&mut line).unwrap();
    let url = line
        .split_whitespace()
        .find(|w| w.starts_with("http://"))
        .unwrap_or_else(|| panic!("no address in {line:?}"))
        .to_string();
    Server { child, url }
}

/// One test's scratch directory, sega-tiny and a short template in it, and `segactl serve` over
/// them with a bearer token read from a file (`s3cret`).
struct Setup {
    dir: std::path::PathBuf,
    model: std::path::PathBuf,
    template: std::path::PathBuf,
    key: std::path::PathBuf,
    server: Server,
}

fn setup(name: &str) -> Setup {
    let dir = scratch("it", name);
    let (model, template) = crate::common::tiny_model_and_template(&dir);
    let key = dir.join("key");
    std::fs::write(&key, "s3cret\n").unwrap();
    let server = serve(&model, &key);
    Setup {
        dir,
        model,
        template,
        key,
        server,
    }
}

impl Setup {
    /// `--inference` at this server, with the token file.
    fn engine_flags(&self) -> Vec<String> {
        vec![
            "--inference".into(),
            format!("openai:{}", self.server.url),
            "--api-key-file".into(),
            self.key.to_str().unwrap().into(),
        ]
    }

    /// A seeded greedy one-worker rollout of two short tasks into `dir/run_id`.
    fn rollout_args(&self, run_id: &str) -> Vec<String> {
        greedy_rollout_args(&self.dir, &self.model, &self.template, run_id)
    }
}

/// The steps of two runs' episodes, paired, after checking that the runs recorded the same
/// episodes with the same actions and outputs, the second through the engine.
fn same_steps(local: &Path, remote: &Path) -> Vec<(serde_json::Value, serde_json::Value)> {
    let (local, remote) = (episodes(local), episodes(remote));
    assert!(!local.is_empty());
    assert_eq!(local.len(), remote.len());
    let mut pairs = Vec::new();
    for (a, b) in local.iter().zip(&remote) {
        assert_eq!(a["episode_id"], b["episode_id"]);
        assert_eq!(b["policy"], "engine");
        let (sa, sb) = (
            a["steps"].as_array().unwrap(),
            b["steps"].as_array().unwrap(),
        );
        assert_eq!(sa.len(), sb.len());
        for (x, y) in sa.iter().zip(sb) {
            assert_eq!((&x["action"], &x["output"]), (&y["action"], &y["output"]));
            pairs.push((x.clone(), y.clone()));
        }
    }
    pairs
}

#[test]
fn a_greedy_rollout_through_segactl_serve_records_the_in_process_episodes() {
    let setup = setup("serve");
    let (dir, server) = (&setup.dir, &setup.server);
    let rollout = |run_id: &str, engine: &[String]| {
        let mut args = setup.rollout_args(run_id);
        // Each run its own (empty) memory: TTME's contexts, and the reflections written into
        // it through the same backend, must come out the same too.
        let memory = dir.join(format!("{run_id}-memory"));
        args.extend(["--memory".into(), memory.to_str().unwrap().to_string()]);
        args.extend_from_slice(engine);
        segactl_owned(&args)
    };
    let spec = format!("openai:{}", server.url);
    let o = rollout("remote", &setup.engine_flags());
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("policy: engine"), "{}", text(&o));
    let o = rollout("local", &[]);
    assert!(o.status.success(), "{}", text(&o));
    for (x, y) in same_steps(&dir.join("local"), &dir.join("remote")) {
        let (lx, ly) = (
            x["logprobs"].as_array().unwrap(),
            y["logprobs"].as_array().unwrap(),
        );
        assert!(!lx.is_empty() && lx.len() == ly.len());
        for (p, q) in lx.iter().zip(ly) {
            let (p, q) = (p.as_f64().unwrap(), q.as_f64().unwrap());
            assert!((p - q).abs() < 1e-4, "log-prob {p} vs {q}");
        }
    }
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("remote/manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest["settings"]["engine"]["inference"], spec);
    assert!(
        !manifest.to_string().contains("s3cret"),
        "the key is never recorded"
    );
    // Without the token the engine refuses (401, not retried): the error names it, and an
    // episode that fails its attempts is recorded as given up, naming inference as the cause
    // (its worker retires after 8 failures in a row, leaving the rest to `--resume`).
    let o = rollout("nokey", &["--inference".into(), spec.clone()]);
    assert!(text(&o).contains("HTTP 401"), "{}", text(&o));
    let recs = episodes(&dir.join("nokey"));
    assert!(!recs.is_empty(), "{}", text(&o));
    for r in &recs {
        let error = r["error"].as_str().unwrap_or_default();
        assert!(error.contains("inference"), "{r}");
    }
}

/// `GET {url}/models` with the bearer token, over a plain socket: the served names.
fn served_models(url: &str, key: &str) -> Vec<String> {
    use std::io::{Read, Write};
    let rest = url.strip_prefix("http://").unwrap();
    let (host, base) = rest.split_once('/').unwrap();
    let mut s = std::net::TcpStream::connect(host).unwrap();
    write!(
        s,
        "GET /{base}/models HTTP/1.1\r\nHost: {host}\r\nAuthorization: Bearer {key}\r\n\
         Connection: close\r\n\r\n"
    )
    .unwrap();
    let mut answer = String::new();
    s.read_to_string(&mut answer).unwrap();
    let body = answer.split_once("\r\n\r\n").unwrap().1;
    let list: serde_json::Value = serde_json::from_str(body).unwrap();
    list["data"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m["id"].as_str().unwrap().to_string())
        .collect()
}

/// The learner's metrics lines.
fn learner_steps(dir: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(dir.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

/// `segactl rollout --learn` through `segactl serve`: the learner trains its own copy of the
/// checkpoint, samples its GRPO groups from the engine (token ids and log-probabilities as the
/// engine returned them) and loads each adapter it publishes into the engine, which serves the
/// later steps under it. Seeded and greedy with one worker, it records the in-process `--learn`
/// rollout's episodes. The learning rate is tiny so that a
/// published adapter cannot flip a greedy choice: which step first runs under a new version is
/// a race in both runs, and the comparison must not depend on it.
#[test]
fn a_greedy_learn_rollout_through_segactl_serve_matches_in_process_and_serves_its_adapters() {
    let setup = setup("serve-learn");
    let (dir, server) = (&setup.dir, &setup.server);
    // The smallest learner (TINY_LEARNER) at a tiny learning rate; nothing is dropped for
    // staleness, so both learners train on every context.
    let mut learner: Vec<String> = TINY_LEARNER.iter().map(|a| a.to_string()).collect();
    let lr = learner.iter().position(|a| a == "--learn-lr").unwrap() + 1;
    learner[lr] = "1e-7".into();
    learner.extend(["--learn-max-staleness".into(), "1000".into()]);
    let rollout = |run_id: &str, engine: &[String]| {
        let mut args = setup.rollout_args(run_id);
        let learn = dir.join(format!("{run_id}-learn"));
        args.extend(["--memory".into(), "off".into(), "--learn".into()]);
        args.push(learn.to_str().unwrap().into());
        args.extend_from_slice(&learner);
        args.extend_from_slice(engine);
        let o = segactl_owned(&args);
        assert!(o.status.success(), "{}", text(&o));
        assert!(text(&o).contains("; 0 restarts,"), "{}", text(&o));
        o
    };
    let o = rollout("remote", &setup.engine_flags());
    assert!(
        text(&o).contains(&format!("sampling through {}", server.url)),
        "{}",
        text(&o)
    );
    rollout("local", &[]);

    let versions: Vec<u64> = same_steps(&dir.join("local"), &dir.join("remote"))
        .iter()
        .map(|(_, y)| y["policy_version"].as_u64().unwrap())
        .collect();
    // The learner's adapters reached the engine and served the later steps: a step recorded
    // under version v was answered by the engine as `sega-v<v>` (the backend refuses an answer
    // from other weights), and the engine lists what the learner loaded.
    let newest = *versions.iter().max().unwrap();
    assert!(
        newest > 0,
        "no step ran under a published adapter: {versions:?}"
    );
    let models = served_models(&server.url, "s3cret");
    assert!(
        models.contains(&format!("sega-v{newest}")),
        "{models:?} lacks sega-v{newest}"
    );

    // Both learners trained and published. That their groups are the same, token for token,
    // is `engine::the_learners_groups_through_the_engine_are_the_in_process_ones_token_for_token`
    // (sega-actors): here sega-tiny's random weights score every sample 0, so the steps'
    // figures could not tell two learners apart.
    for run in ["local-learn", "remote-learn"] {
        let steps = learner_steps(&dir.join(run));
        assert!(!steps.is_empty(), "{run} took no step");
        assert!(steps.iter().all(|s| s["groups"] == 1), "{run}: {steps:?}");
    }
}

/// `segactl eval --inference openai:URL` plays the model through `segactl serve`: greedy, it
/// predicts every step of an offline benchmark as the in-process model does, and plays the
/// online suite to the same episodes.
#[test]
fn eval_through_segactl_serve_scores_as_in_process() {
    let setup = setup("serve-eval");
    let (dir, model, template) = (&setup.dir, &setup.model, &setup.template);
    let fx = dir.join("fixtures");
    crate::common::make_fixtures(&fx, "settings.wifi");
    let eval = |out: &str, what: &[&str], engine: &[String]| {
        let out = dir.join(out);
        let mut args = vec![
            "eval",
            "--policy",
            "model",
            "--model",
            model.to_str().unwrap(),
            "--prompt-template",
            template.to_str().unwrap(),
            "--max-new-tokens",
            "6",
            "--out",
            out.to_str().unwrap(),
        ];
        args.extend_from_slice(what);
        args.extend(engine.iter().map(String::as_str));
        let o = segactl(&args);
        assert!(o.status.success(), "{}", text(&o));
        (out, text(&o))
    };
    let remote_flags = setup.engine_flags();
    let data = fx.join("screenspot");
    let bench = ["--bench", "screenspot", "--data", data.to_str().unwrap()];
    let (local, _) = eval("local", &bench, &[]);
    let (remote, t) = eval("remote", &bench, &remote_flags);
    assert!(t.lines().any(|l| l.starts_with("engine:sega")), "{t}");
    let steps = |d: &Path| std::fs::read_to_string(d.join("screenspot/steps.csv")).unwrap();
    assert!(steps(&local).lines().count() > 1);
    assert_eq!(
        steps(&local),
        steps(&remote),
        "the same prediction at every step"
    );

    let suite = [
        "--suite",
        "sim",
        "--tasks",
        "settings.wifi",
        "--per-template",
        "1",
        "--workers",
        "1",
        "--width",
        "360",
        "--height",
        "800",
    ];
    let (local, _) = eval("local-sim", &suite, &[]);
    let (remote, _) = eval("remote-sim", &suite, &remote_flags);
    same_steps(&local.join("online-run"), &remote.join("online-run"));
}

/// `--learn` through an engine needs the checkpoint here: the learner trains its own copy.
#[test]
fn a_learn_rollout_through_an_engine_without_model_dir_is_refused() {
    let dir = scratch("it", "serve-learn-nomodel");
    let o = segactl(&[
        "rollout",
        "--policy",
        "model",
        "--inference",
        "openai:http://127.0.0.1:9/v1",
        "--learn",
        dir.join("learn").to_str().unwrap(),
        "--metrics-addr",
        "off",
        "--out",
        dir.to_str().unwrap(),
        "--quiet",
    ]);
    assert!(!o.status.success());
    assert!(
        text(&o).contains("--learn with --inference openai:… needs --model DIR"),
        "{}",
        text(&o)
    );
}
