//! `segactl serve` as a process on 127.0.0.1:0 and `segactl rollout --inference openai:URL`
//! against it: a seeded greedy rollout over HTTP records the episodes (actions, outputs and
//! log-probabilities) the in-process model records, with the bearer token read from a file by
//! both sides.

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};

use crate::common::{scratch, segactl, text};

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

fn episodes(run: &Path) -> Vec<serde_json::Value> {
    let log = std::fs::read_to_string(run.join("episodes.jsonl")).unwrap();
    let mut recs: Vec<serde_json::Value> = log
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    recs.sort_by_key(|r| r["episode_id"].as_str().unwrap().to_string());
    recs
}

#[test]
fn a_greedy_rollout_through_segactl_serve_records_the_in_process_episodes() {
    let dir = scratch("it", "serve");
    let (model, template) = crate::common::tiny_model_and_template(&dir);
    let key = dir.join("key");
    std::fs::write(&key, "s3cret\n").unwrap();
    let server = serve(&model, &key);
    let rollout = |run_id: &str, engine: &[&str]| {
        let mut args = vec![
            "rollout",
            "--model",
            model.to_str().unwrap(),
            "--prompt-template",
            template.to_str().unwrap(),
            "--temperature",
            "0",
            "--max-new-tokens",
            "6",
            "--max-steps",
            "3",
            "--workers",
            "1",
            "--per-template",
            "1",
            "--tasks",
            "settings.wifi,clock.alarm",
            "--width",
            "360",
            "--height",
            "800",
            "--metrics-addr",
            "off",
            "--out",
            dir.to_str().unwrap(),
            "--run-id",
            run_id,
            "--quiet",
        ];
        // Each run its own (empty) memory: TTME's contexts, and the reflections written into
        // it through the same backend, must come out the same too.
        let memory = dir.join(format!("{run_id}-memory"));
        let memory = memory.to_str().unwrap().to_string();
        args.extend_from_slice(&["--memory", &memory]);
        args.extend_from_slice(engine);
        segactl(&args)
    };
    let spec = format!("openai:{}", server.url);
    let o = rollout(
        "remote",
        &[
            "--inference",
            &spec,
            "--api-key-file",
            key.to_str().unwrap(),
        ],
    );
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("policy: engine"), "{}", text(&o));
    let o = rollout("local", &[]);
    assert!(o.status.success(), "{}", text(&o));
    let (local, remote) = (episodes(&dir.join("local")), episodes(&dir.join("remote")));
    assert!(!local.is_empty());
    assert_eq!(local.len(), remote.len());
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
    let o = rollout("nokey", &["--inference", &spec]);
    assert!(text(&o).contains("HTTP 401"), "{}", text(&o));
    let recs = episodes(&dir.join("nokey"));
    assert!(!recs.is_empty(), "{}", text(&o));
    for r in &recs {
        let error = r["error"].as_str().unwrap_or_default();
        assert!(error.contains("inference"), "{r}");
    }
}
