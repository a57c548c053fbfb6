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
