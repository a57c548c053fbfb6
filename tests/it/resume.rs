//! `segactl rollout` killed with SIGKILL mid-run and resumed: nothing lost, nothing twice.

use std::collections::BTreeSet;
use std::io::Write;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn lines(path: &std::path::Path) -> usize {
    std::fs::read_to_string(path)
        .map(|t| t.lines().count())
        .unwrap_or(0)
}

#[test]
fn sigkill_then_resume_loses_and_duplicates_nothing() {
    let dir = std::env::temp_dir().join(format!("segactl-it-{}-kill", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let run = dir.join("k1");
    let episodes = run.join("episodes.jsonl");
    let bin = env!("CARGO_BIN_EXE_segactl");
    let common = [
        "--workers",
        "4",
        "--metrics-addr",
        "off",
        "--quiet",
        "--width",
        "360",
        "--height",
        "800",
    ];
    let mut child = Command::new(bin)
        .args([
            "rollout",
            "--policy",
            "oracle",
            "--per-template",
            "2",
            "--step-delay-ms",
            "15",
            "--out",
        ])
        .arg(&dir)
        .args(["--run-id", "k1"])
        .args(common)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(120);
    while lines(&episodes) < 15 {
        assert!(Instant::now() < deadline, "no progress before the kill");
        assert!(
            child.try_wait().unwrap().is_none(),
            "finished before it could be killed"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    let before = lines(&episodes);
    // A kill can land mid-write: leave half a line behind, as it would.
    std::fs::OpenOptions::new()
        .append(true)
        .open(&episodes)
        .unwrap()
        .write_all(b"{\"episode_id\": \"torn")
        .unwrap();

    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("manifest.json")).unwrap()).unwrap();
    let planned = manifest["episodes_planned"].as_u64().unwrap() as usize;
    assert!(before < planned, "killed after {before} of {planned}");

    let out = Command::new(bin)
        .args(["rollout", "--resume"])
        .arg(&run)
        .args(common)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("discarded a torn last line"), "{stderr}");
    assert!(stderr.contains("already recorded"), "{stderr}");

    let text = std::fs::read_to_string(&episodes).unwrap();
    let ids: Vec<String> = text
        .lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).expect("every line parses");
            v["episode_id"].as_str().unwrap().to_string()
        })
        .collect();
    let unique: BTreeSet<_> = ids.iter().cloned().collect();
    assert_eq!(ids.len(), planned, "exactly the planned episodes");
    assert_eq!(unique.len(), planned, "no duplicates");
    let _ = std::fs::remove_dir_all(&dir);
}

/// The tensors of a safetensors file, by name, as raw f32 values.
fn tensors(path: &std::path::Path) -> std::collections::BTreeMap<String, Vec<f32>> {
    candle_core::safetensors::load(path, &candle_core::Device::Cpu)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .into_iter()
        .map(|(k, t)| (k, t.flatten_all().unwrap().to_vec1::<f32>().unwrap()))
        .collect()
}

/// The metrics of each step, without its wall-clock fields.
fn step_metrics(out: &std::path::Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(out.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
            let m = v.as_object_mut().unwrap();
            m.retain(|k, _| !k.ends_with("_s") && !k.ends_with("per_s"));
            v
        })
        .collect()
}

/// `segactl train sft|grpo` killed with SIGKILL after a checkpoint and run again with the same
/// command resumes from its newest checkpoint and ends bit-identical to an uninterrupted run:
/// the same trainable tensors, the same AdamW moments, the same per-step metrics (LoRA dropout,
/// batch order, sampling seeds and ε_cur all follow from (seed, step)).
#[test]
#[ignore = "long training run: cargo test --workspace -- --ignored"]
fn train_killed_mid_run_resumes_bit_identical() {
    let dir = std::env::temp_dir().join(format!("segactl-it-{}-train-kill", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let bin = env!("CARGO_BIN_EXE_segactl");
    let model = dir.join("tiny");
    let o = Command::new(bin)
        .args(["model", "init", "--out", model.to_str().unwrap()])
        .args(["--vocab-size", "1024", "--per-template", "1"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let template = dir.join("template.json");
    std::fs::write(
        &template,
        r#"{"system": "You are a GUI agent.", "user": "Task: {instruction}\nRules: {semantic}\nExperiences: {experiential}\nRecent: {episodic}\nSummary: {history_summary}"}"#,
    )
    .unwrap();
    for (stage, steps, every, extra) in [
        ("sft", 10u64, 3u64, &["--micro-batch", "1"][..]),
        (
            "grpo",
            24,
            5,
            &["--group-size", "2", "--max-new-tokens", "8"][..],
        ),
    ] {
        let args = |out: &std::path::Path| -> Vec<String> {
            let mut a: Vec<String> = [
                "train",
                stage,
                "--model",
                model.to_str().unwrap(),
                "--out",
                out.to_str().unwrap(),
                "--template",
                template.to_str().unwrap(),
                "--filter",
                "clock",
                "--per-template",
                "1",
                "--horizon",
                "1",
                "--global-batch",
                "2",
                "--lora-rank",
                "4",
                "--lr",
                "1e-3",
                "--seed",
                "5",
                "--metrics-addr",
                "off",
            ]
            .iter()
            .map(|s| s.to_string())
            .collect();
            a.extend(["--steps".into(), steps.to_string()]);
            a.extend(["--checkpoint-every".into(), every.to_string()]);
            a.extend(extra.iter().map(|s| s.to_string()));
            a
        };
        let whole = dir.join(format!("{stage}-whole"));
        let o = Command::new(bin).args(args(&whole)).output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));

        // Killed once its second checkpoint is on disk and a step past it is done (so the
        // resume discards that step's metrics line and takes the step again).
        let cut = dir.join(format!("{stage}-cut"));
        let mut child = Command::new(bin)
            .args(args(&cut))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let second = cut.join(format!("step-{:08}", 2 * every));
        let deadline = Instant::now() + Duration::from_secs(300);
        let past = |cut: &std::path::Path| {
            second.join("trainer_state.json").is_file()
                && std::fs::read_to_string(cut.join("metrics.jsonl"))
                    .map(|t| t.lines().count() as u64 > 2 * every)
                    .unwrap_or(false)
        };
        while !past(&cut) {
            assert!(child.try_wait().unwrap().is_none(), "{stage} ended early");
            assert!(Instant::now() < deadline, "{stage}: no second checkpoint");
            std::thread::sleep(Duration::from_millis(10));
        }
        child.kill().unwrap();
        child.wait().unwrap();
        let done_at_kill = step_metrics(&cut).len() as u64;
        assert!(done_at_kill < steps, "{stage} finished before the kill");
        let o = Command::new(bin).args(args(&cut)).output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let said =
            String::from_utf8_lossy(&o.stderr).to_string() + &String::from_utf8_lossy(&o.stdout);
        assert!(
            said.contains("resum"),
            "{stage} did not say it resumed: {said}"
        );

        let (a, b) = (
            whole.join(format!("step-{steps:08}")),
            cut.join(format!("step-{steps:08}")),
        );
        for file in ["adapter_model.safetensors", "optimizer.safetensors"] {
            let (x, y) = (tensors(&a.join(file)), tensors(&b.join(file)));
            assert!(!x.is_empty(), "{stage}: {file} is empty");
            assert_eq!(x.keys().collect::<Vec<_>>(), y.keys().collect::<Vec<_>>());
            for (k, v) in &x {
                assert!(v == &y[k], "{stage}: {file} {k} differs after the resume");
            }
        }
        // The default --keep-checkpoints 2: the newest two are left, in both runs.
        let kept = [(steps - 1) / every * every, steps].map(|s| format!("step-{s:08}"));
        for run in [&whole, &cut] {
            let mut names: Vec<String> = std::fs::read_dir(run)
                .unwrap()
                .map(|e| e.unwrap().file_name().into_string().unwrap())
                .filter(|n| n.starts_with("step-"))
                .collect();
            names.sort();
            assert_eq!(
                names,
                kept,
                "{stage}: checkpoints left in {}",
                run.display()
            );
        }
        let (ma, mb) = (step_metrics(&whole), step_metrics(&cut));
        assert_eq!(ma.len() as u64, steps, "{stage}");
        assert_eq!(ma, mb, "{stage}: per-step metrics differ after the resume");
        println!("{stage}: killed after {done_at_kill} of {steps} steps, resumed, bit-identical");
    }
}
