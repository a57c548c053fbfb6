//! `segactl campaign`: scenarios/smoke.toml end to end, killed with SIGKILL in every phase of a
//! round and continued, against an uninterrupted run; bad scenarios refused before anything runs.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use crate::common::{scratch, segactl, text};

fn smoke() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios/smoke.toml")
}

fn campaign(out: &Path) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_segactl"));
    c.args(["campaign", "run"])
        .arg(smoke())
        .arg("--out")
        .arg(out)
        .args(["--quiet", "--metrics-addr", "off"])
        .env_remove("SEGA_TEXT_ENCODER")
        .env_remove("SEGACTL_MODEL");
    c
}

/// results.csv without its wall-clock columns (the only ones two runs may differ in).
fn results(dir: &Path) -> Vec<String> {
    let text = std::fs::read_to_string(dir.join("results.csv")).expect("results.csv");
    let head: Vec<&str> = text.lines().next().unwrap().split(',').collect();
    let keep: Vec<usize> = (0..head.len())
        .filter(|&i| !head[i].starts_with("wall_"))
        .collect();
    text.lines()
        .map(|l| {
            let cells: Vec<&str> = l.split(',').collect();
            keep.iter().map(|&i| cells[i]).collect::<Vec<_>>().join(",")
        })
        .collect()
}

/// Processes whose command line names `dir` (a phase outliving a killed campaign would).
fn processes_in(dir: &Path) -> Vec<String> {
    let needle = dir.to_string_lossy().into_owned();
    let mut out = Vec::new();
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        if let Ok(cmd) = std::fs::read(e.path().join("cmdline")) {
            let cmd = String::from_utf8_lossy(&cmd).replace('\0', " ");
            if cmd.contains(&needle) {
                out.push(cmd);
            }
        }
    }
    out
}

/// Starts the campaign, waits until `phase` of round 1 has started and run for `after`, then
/// SIGKILLs it. Returns false if the campaign finished the phase first.
fn kill_during(out: &Path, phase: &str, after: Duration) -> bool {
    let mut child = campaign(out).stderr(Stdio::piped()).spawn().unwrap();
    let start = format!("[full] round 1/2 {phase}: ");
    let lines = BufReader::new(child.stderr.take().unwrap()).lines();
    let mut seen = false;
    for line in lines {
        let line = line.unwrap();
        if line.starts_with(&start) && !line.contains("done") {
            seen = true;
            break;
        }
    }
    assert!(seen, "the campaign ended before {phase} began");
    std::thread::sleep(after);
    child.kill().unwrap();
    child.wait().unwrap();
    // Its phase's process goes with it (PR_SET_PDEATHSIG), so no writer is left behind.
    let deadline = Instant::now() + Duration::from_secs(10);
    while !processes_in(out).is_empty() {
        assert!(
            Instant::now() < deadline,
            "left running after the kill: {:?}",
            processes_in(out)
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    !out.join(format!("full/round-1/{phase}.done.json"))
        .is_file()
}

#[test]
fn campaign_smoke_killed_in_every_phase_ends_as_an_uninterrupted_run() {
    let dir = scratch("campaign", "smoke");
    let clean = dir.join("clean");
    let o = campaign(&clean).output().unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let rows = results(&clean);
    assert_eq!(rows.len(), 4, "round 0 and two rounds: {rows:?}");
    let head: Vec<&str> = rows[0].split(',').collect();
    let last: Vec<&str> = rows[3].split(',').collect();
    let cell = |k: &str| last[head.iter().position(|h| *h == k).unwrap()];
    assert_eq!(cell("round"), "2");
    assert_eq!(cell("heldout_episodes"), "2");
    assert_eq!(cell("rollout_episodes"), "4");
    assert!(cell("ground_rows").parse::<u32>().unwrap() > 0);
    assert_eq!(cell("sft_steps"), "4");
    assert_eq!(cell("grpo_steps"), "2");
    for f in [
        "results.md",
        "success.png",
        "full/round-2/grpo-merged/config.json",
    ] {
        assert!(clean.join(f).is_file(), "{f}");
    }
    let o = segactl(&["campaign", "status", clean.to_str().unwrap()]);
    assert!(text(&o).contains("finished"), "{}", text(&o));
    // The prompts carry the screen's elements: the dataset rows and the rollout's steps hold
    // them, and no phase attached a screenshot to its prompt.
    let ground = std::fs::read_to_string(clean.join("full/round-1/data/ground.jsonl")).unwrap();
    for line in ground.lines() {
        let row: serde_json::Value = serde_json::from_str(line).unwrap();
        assert!(
            row["screen_text"].as_str().is_some_and(|t| t.contains('[')),
            "{line}"
        );
        // With TTME on, the oracle rows recalled C^sem from the round's memory (`[data] recall`).
        if row["source"] == "oracle" {
            assert!(
                row["rules"].as_array().is_some_and(|r| !r.is_empty()),
                "{line}"
            );
        }
    }
    let episodes =
        std::fs::read_to_string(clean.join("full/round-1/rollout-r1/episodes.jsonl")).unwrap();
    let first: serde_json::Value = serde_json::from_str(episodes.lines().next().unwrap()).unwrap();
    assert!(first["steps"][0]["screen_text"].is_string(), "{first}");
    let manifest: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(clean.join("full/round-1/rollout-r1/manifest.json")).unwrap(),
    )
    .unwrap();
    assert!(
        manifest.to_string().contains("\"image\":false"),
        "{manifest}"
    );

    let killed = dir.join("killed");
    // Each kill lands halfway through its phase as long as the clean run took for it (a fixed
    // delay missed phases that later changes made faster).
    let halfway = |phase: &str| {
        let marker = clean.join(format!("full/round-1/{phase}.done.json"));
        let done: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(marker).unwrap()).unwrap();
        Duration::from_secs_f64(done["wall_s"].as_f64().expect("wall_s") / 2.0)
    };
    let mut interrupted = 0;
    for phase in ["rollout", "data", "sft", "grpo", "eval"] {
        if kill_during(&killed, phase, halfway(phase)) {
            interrupted += 1;
        }
        let o = segactl(&["campaign", "status", killed.to_str().unwrap()]);
        assert!(text(&o).contains("next:"), "{}", text(&o));
    }
    assert!(
        interrupted >= 4,
        "only {interrupted} of 5 kills landed inside their phase"
    );
    let o = campaign(&killed).output().unwrap();
    assert!(o.status.success(), "{}", text(&o));
    assert_eq!(
        results(&killed),
        rows,
        "the killed campaign's results differ"
    );
    // `report` renders the same file again from the markers.
    std::fs::remove_file(killed.join("results.csv")).unwrap();
    let o = segactl(&["campaign", "report", killed.to_str().unwrap()]);
    assert!(o.status.success(), "{}", text(&o));
    assert_eq!(results(&killed), rows);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_bad_scenario_is_refused_naming_its_key_before_anything_runs() {
    let dir = scratch("campaign", "bad");
    let good = std::fs::read_to_string(smoke()).unwrap();
    let cases = [
        (
            "group_size = 2\nmax_new_tokens = 24\nlora_rank = 4",
            "group_size = 1\nmax_new_tokens = 24\nlora_rank = 4",
            "grpo.group_size",
        ),
        ("rounds = 2", "rounds = 0", "rounds"),
        ("[sft]\n", "[sft]\nwarmup = 3\n", "warmup"),
        ("base = \"init\"", "base = \"no/such/checkpoint\"", "`base`"),
    ];
    for (i, (from, to, key)) in cases.iter().enumerate() {
        assert!(good.contains(from), "{from}");
        let file = dir.join(format!("bad{i}.toml"));
        std::fs::write(&file, good.replacen(from, to, 1)).unwrap();
        let out = dir.join(format!("out{i}"));
        let o = segactl(&[
            "campaign",
            "run",
            file.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--metrics-addr",
            "off",
        ]);
        assert!(!o.status.success());
        assert!(text(&o).contains(key), "{to}: {}", text(&o));
        assert!(!out.exists(), "{to}: something ran");
    }
    let o = segactl(&[
        "campaign",
        "run",
        smoke().to_str().unwrap(),
        "--out",
        dir.join("x").to_str().unwrap(),
        "--ablate",
        "no_memory",
    ]);
    assert!(text(&o).contains("no_memory"), "{}", text(&o));
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `grpo.mode = "online"`: Stage II is a rollout of the round's tasks by the SFT model with the
/// learner beside it; its adapters reach the rollout's later steps, and the newest is merged
/// into the round's model, which the evaluation plays.
#[test]
#[ignore = "long campaign run (online GRPO): cargo test --workspace -- --ignored"]
fn an_online_stage_two_learns_beside_a_rollout_and_its_adapter_is_the_rounds_model() {
    let dir = scratch("campaign", "online");
    let text_of = std::fs::read_to_string(smoke()).unwrap();
    let online = text_of.replacen("rounds = 2", "rounds = 1", 1).replacen(
        "[grpo]\n",
        "[grpo]\nmode = \"online\"\n",
        1,
    );
    let file = dir.join("online.toml");
    std::fs::write(&file, online).unwrap();
    let out = dir.join("out");
    let o = Command::new(env!("CARGO_BIN_EXE_segactl"))
        .args(["campaign", "run"])
        .arg(&file)
        .arg("--out")
        .arg(&out)
        .args(["--quiet", "--metrics-addr", "off"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let round = out.join("full/round-1");
    let marker: serde_json::Value =
        serde_json::from_slice(&std::fs::read(round.join("grpo.done.json")).unwrap()).unwrap();
    let steps = marker["summary"]["steps"].as_u64().unwrap();
    assert!(steps >= 1, "{marker}");
    assert_eq!(marker["summary"]["rollout"]["episodes"], 4, "{marker}");
    let merged = round.join("grpo-merged");
    assert_eq!(marker["model"], merged.display().to_string());
    assert!(merged.join("config.json").is_file());
    let episodes = std::fs::read_to_string(round.join("grpo-rollout-r1/episodes.jsonl")).unwrap();
    let newest = episodes
        .lines()
        .flat_map(|l| {
            let e: serde_json::Value = serde_json::from_str(l).unwrap();
            e["steps"].as_array().unwrap().clone()
        })
        .filter_map(|s| s["policy_version"].as_u64())
        .max();
    assert!(newest >= Some(1), "no step ran a published adapter");
    let eval: serde_json::Value =
        serde_json::from_slice(&std::fs::read(round.join("eval.done.json")).unwrap()).unwrap();
    assert_eq!(eval["model"], merged.display().to_string());
    std::fs::remove_dir_all(&dir).unwrap();
}
