//! `segactl rollout` with memory, then `segactl memory stats|export|import|rebuild` on what it
//! left, as a user runs them.

use crate::common::{scratch, segactl};
use std::path::Path;
use std::process::Output;

fn ok(o: &Output) -> String {
    assert!(
        o.status.success(),
        "stdout:\n{}\nstderr:\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn stats(dir: &Path, encoder: Option<&str>) -> serde_json::Value {
    let d = dir.to_str().unwrap();
    let mut args = vec!["memory", "stats", d, "--json"];
    if let Some(e) = encoder {
        args.extend(["--text-encoder", e]);
    }
    serde_json::from_str(&ok(&segactl(&args))).unwrap()
}

fn rollout(out: &Path, run: &str, extra: &[&str]) -> String {
    let mut args = vec!["--no-screenshots"];
    args.extend_from_slice(extra);
    rollout_recording(out, run, &args)
}

/// A two-worker oracle rollout of the Settings templates, screenshots recorded unless `extra`
/// says `--no-screenshots`.
fn rollout_recording(out: &Path, run: &str, extra: &[&str]) -> String {
    let mut args = vec![
        "rollout",
        "--policy",
        "oracle",
        "--workers",
        "2",
        "--tasks",
        "settings",
        "--per-template",
        "1",
        "--out",
        out.to_str().unwrap(),
        "--run-id",
        run,
        "--metrics-addr",
        "off",
        "--width",
        "360",
        "--height",
        "800",
        "--quiet",
    ];
    args.extend_from_slice(extra);
    let o = segactl(&args);
    ok(&o);
    String::from_utf8_lossy(&o.stderr).into_owned()
}

#[test]
fn rollouts_accumulate_memory_and_the_memory_commands_manage_it() {
    let dir = scratch("mem", "cycle");
    let log = rollout(&dir, "first", &[]);
    assert!(log.contains("memory: "), "{log}");
    assert!(log.contains("hashed-ngram"), "the fallback is named: {log}");
    let mem = dir.join("memory");
    let s = stats(&mem, None);
    let first = s["experiential"].as_u64().unwrap();
    assert!(first >= 5, "{s}");
    assert_eq!(s["successes"], s["experiential"], "the oracle succeeds");
    assert!(s["semantic_learned"].as_u64().unwrap() > 0, "{s}");

    // A second run of other seeds adds to the same memory and retrieves from it.
    rollout(
        &dir,
        "second",
        &["--seed", "1", "--memory-strategy", "success-only"],
    );
    assert_eq!(
        stats(&mem, None)["experiential"].as_u64().unwrap(),
        2 * first
    );
    let episodes = std::fs::read_to_string(dir.join("second/episodes.jsonl")).unwrap();
    let first_step: serde_json::Value =
        serde_json::from_str(episodes.lines().next().unwrap()).unwrap();
    let seen = &first_step["steps"][0]["memory"]["experiential"];
    assert!(
        seen.as_array().is_some_and(|a| !a.is_empty()),
        "the second run saw the first run's experiences: {first_step}"
    );

    // export → import into a fresh directory gives the same counts.
    let dump = dir.join("export.jsonl");
    ok(&segactl(&[
        "memory",
        "export",
        mem.to_str().unwrap(),
        "--out",
        dump.to_str().unwrap(),
    ]));
    let copy = dir.join("copy");
    let out = ok(&segactl(&[
        "memory",
        "import",
        copy.to_str().unwrap(),
        dump.to_str().unwrap(),
    ]));
    assert!(out.contains("imported"), "{out}");
    let (a, b) = (stats(&mem, None), stats(&copy, None));
    for k in ["semantic", "experiential", "successes", "semantic_learned"] {
        assert_eq!(a[k], b[k], "{k}: {a} vs {b}");
    }
    // Importing again adds nothing.
    let out = ok(&segactl(&[
        "memory",
        "import",
        copy.to_str().unwrap(),
        dump.to_str().unwrap(),
    ]));
    assert!(out.contains("imported 0 of"), "{out}");

    // A bad line aborts the import, names the line, and writes nothing.
    let bad = dir.join("bad.jsonl");
    let text = std::fs::read_to_string(&dump).unwrap();
    let mut lines: Vec<&str> = text.lines().take(3).collect();
    lines.push("{\"tier\": \"semantic\", \"text\": 7}");
    std::fs::write(&bad, lines.join("\n")).unwrap();
    let fresh = dir.join("fresh");
    let o = segactl(&[
        "memory",
        "import",
        fresh.to_str().unwrap(),
        bad.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("bad.jsonl:4"), "{err}");
    let seeded = stats(&fresh, None);
    assert_eq!(
        seeded["semantic_learned"], 0,
        "nothing of the bad file landed"
    );

    // stats on something that is not a memory is a clear error.
    let o = segactl(&["memory", "stats", dir.to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("not a memory directory"));
}

/// Switching φ to MiniLM: `memory rebuild` re-embeds the text keys, and the rebuilt memory
/// opens with the new encoder and holds the same entries.
#[test]
fn rebuild_switches_the_text_encoder() {
    let Some(minilm) = std::env::var_os("SEGA_MINILM_DIR") else {
        eprintln!("SKIPPED rebuild_switches_the_text_encoder: SEGA_MINILM_DIR is not set (.ci/run installs all-MiniLM-L6-v2 and sets it)");
        return;
    };
    let minilm = minilm.to_str().unwrap().to_string();
    let dir = scratch("mem", "rebuild");
    rollout(&dir, "r", &[]);
    let mem = dir.join("memory");
    let before = stats(&mem, None);
    let out = ok(&segactl(&[
        "memory",
        "rebuild",
        mem.to_str().unwrap(),
        "--text-encoder",
        &minilm,
    ]));
    assert!(out.contains("re-embedded"), "{out}");
    let after = stats(&mem, Some(&minilm));
    assert!(
        after["text_encoder"].as_str().unwrap().contains("MiniLM")
            || after["text_encoder"].as_str().unwrap().contains("minilm"),
        "{after}"
    );
    for k in ["semantic", "experiential", "successes"] {
        assert_eq!(before[k], after[k], "{k}");
    }
    // The old encoder no longer opens it, with a clear reason.
    let o = segactl(&["memory", "stats", mem.to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("cannot be compared"));
    // And a rollout with MiniLM as φ uses it.
    let log = rollout(&dir, "r2", &["--text-encoder", &minilm, "--seed", "4"]);
    assert!(!log.contains("hashed-ngram"), "{log}");
    assert!(dir.join("memory.before-rebuild").exists());
}

/// A dataset trains on the prompts TTME gave: rows of a rollout's steps carry the rules and
/// experiences those prompts showed, and `data build --memory` recalls them for D_ground's
/// oracle rows, which no prompt produced. A directory that is not a memory is refused before
/// anything is written.
#[test]
fn datasets_carry_what_ttme_showed_and_recall_it_for_oracle_rows() {
    let dir = scratch("mem", "recall");
    rollout_recording(&dir, "first", &[]);
    // The second run's prompts hold the first run's experiences.
    rollout_recording(&dir, "second", &["--seed", "1"]);
    let (mem, data) = (dir.join("memory"), dir.join("ds"));
    let build = |out: &Path, memory: &Path| {
        segactl(&[
            "data",
            "build",
            "--run",
            dir.join("second").to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--ground",
            "40",
            "--evolve",
            "1000",
            "--width",
            "360",
            "--height",
            "800",
            "--memory",
            memory.to_str().unwrap(),
        ])
    };
    ok(&build(&data, &mem));
    let rows = |split: &str| -> Vec<serde_json::Value> {
        std::fs::read_to_string(data.join(split))
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect()
    };
    let nonempty = |r: &serde_json::Value, k: &str| r[k].as_array().is_some_and(|a| !a.is_empty());
    let evolve = rows("evolve.jsonl");
    assert!(
        evolve.iter().any(|r| nonempty(r, "experiences")),
        "the rollout's rows keep what its prompts showed"
    );
    let ground = rows("ground.jsonl");
    let oracle: Vec<_> = ground.iter().filter(|r| r["source"] == "oracle").collect();
    assert!(!oracle.is_empty() && oracle.iter().all(|r| nonempty(r, "experiences")));
    assert!(ground
        .iter()
        .filter(|r| r["source"] == "grounding")
        .all(|r| !nonempty(r, "rules") && !nonempty(r, "experiences")));
    let card: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(data.join("dataset.json")).unwrap()).unwrap();
    assert_eq!(card["config"]["recalled_ground_rows"], oracle.len());

    let refused = dir.join("refused");
    let o = build(&refused, &dir.join("second"));
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("not a memory directory"));
    assert!(!refused.exists());
}
