//! `segactl sim`, `segactl rollout` and `segactl train`'s flags as a user runs them.

use std::process::Command;

use crate::common::{scratch, segactl, stderr, stdout, text, TINY_LEARNER};

/// With no policy named, `segactl rollout` plays the trained checkpoint the project ships
/// (`models/sega-tiny-settings`) with the settings its `rollout.toml` gives, and completes tasks
/// with it; a missing one is refused naming the policies that can be asked for instead.
#[test]
fn rollout_plays_the_shipped_checkpoint_by_default() {
    let dir = scratch("it", "default-policy");
    let o = segactl(&[
        "rollout",
        "--tasks",
        DEFAULT_POLICY_TASKS,
        "--workers",
        "2",
        "--out",
        dir.to_str().unwrap(),
        "--run-id",
        "d",
        "--metrics-addr",
        "off",
        "--quiet",
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let run = dir.join("d");
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest["policy"], "model", "{manifest}");
    let shipped =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("models/sega-tiny-settings");
    let s = &manifest["settings"];
    assert_eq!(
        s["model"]["dir"],
        shipped.display().to_string(),
        "{manifest}"
    );
    assert_eq!(s["model"]["decoding"]["image"], false, "{manifest}");
    assert_eq!(s["model"]["decoding"]["temperature"], 0.0, "{manifest}");
    assert_eq!(s["memory"]["dir"], "off", "{manifest}");
    let tasks: Vec<&str> = DEFAULT_POLICY_TASKS.split(',').collect();
    assert_eq!(s["tasks"], serde_json::json!(tasks), "flags still win");
    let episodes: Vec<serde_json::Value> = std::fs::read_to_string(run.join("episodes.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(episodes.len(), 4);
    let won = episodes
        .iter()
        .filter(|e| e["outcome"] == "success")
        .count();
    assert!(won >= 2, "the shipped model won {won} of 4: {}", text(&o));
    let o = Command::new(env!("CARGO_BIN_EXE_segactl"))
        .args(["rollout", "--metrics-addr", "off", "--quiet"])
        .env("SEGA_DEFAULT_POLICY", dir.join("nowhere"))
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(text(&o).contains("--policy oracle"), "{}", text(&o));
}

/// Two templates the shipped model completes on held-out instances (README: The trained
/// default), two instances each at the rollout's default seed.
const DEFAULT_POLICY_TASKS: &str = "settings.verify_wifi,settings.airplane";

#[test]
fn sim_tasks_lists_the_suite() {
    let o = segactl(&["sim", "tasks", "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let lines: Vec<serde_json::Value> = stdout(&o)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert!(lines.len() >= 40, "{} templates", lines.len());
    assert!(lines
        .iter()
        .all(|t| t["example"].as_str().is_some_and(|s| !s.is_empty())));
    // Sub-goals, with their own instructions, for every template of complexity >= 2.
    for t in &lines {
        let goals = t["subgoals"].as_array().expect("a subgoals array");
        if t["complexity"].as_u64().unwrap() >= 2 {
            assert!(!goals.is_empty(), "{}", t["template"]);
        }
        for g in goals {
            assert!(g["name"].as_str().is_some_and(|s| !s.is_empty()));
            assert!(g["instruction"].as_str().is_some_and(|s| s.ends_with('.')));
        }
    }
    let o = segactl(&["sim", "tasks"]);
    assert!(stdout(&o).contains("sub-goal clock_open: Open the Clock app."));
}

#[test]
fn sim_show_writes_a_screenshot() {
    let dir = scratch("it", "show");
    let out = dir.join("shot.png");
    let o = segactl(&[
        "sim",
        "show",
        "--task",
        "settings.wifi",
        "--seed",
        "3",
        "--steps",
        "2",
        "--out",
        out.to_str().unwrap(),
        "--tree",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let img = image::open(&out).unwrap();
    assert_eq!((img.width(), img.height()), (1080, 2400));
    assert!(stdout(&o).contains("instruction:"));
    let o = segactl(&["sim", "show", "--task", "nope.nothing"]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("unknown task template"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn rollout_records_every_episode() {
    let dir = scratch("it", "rollout");
    let o = segactl(&[
        "rollout",
        "--policy",
        "oracle",
        "--workers",
        "3",
        "--per-template",
        "2",
        "--tasks",
        "settings.wifi,settings.dnd",
        "--out",
        dir.to_str().unwrap(),
        "--run-id",
        "t1",
        "--quiet",
    ]);
    assert!(o.status.success(), "{}\n{}", stdout(&o), stderr(&o));
    let run = dir.join("t1");
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest["episodes_planned"], 4);
    let text = std::fs::read_to_string(run.join("episodes.jsonl")).unwrap();
    let recs: Vec<serde_json::Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(recs.len(), 4);
    let mut ids: Vec<&str> = recs
        .iter()
        .map(|r| r["episode_id"].as_str().unwrap())
        .collect();
    ids.sort();
    ids.dedup();
    assert_eq!(ids.len(), 4, "no duplicates");
    for r in &recs {
        assert_eq!(r["outcome"], "success", "{r}");
        for s in r["steps"].as_array().unwrap() {
            let shot = run.join(s["screenshot"].as_str().unwrap());
            assert!(shot.exists(), "{}", shot.display());
        }
    }
    assert!(stdout(&o).contains("100.0%"), "{}", stdout(&o));
    // The same run id again refuses to overwrite.
    let o = segactl(&[
        "rollout",
        "--policy",
        "oracle",
        "--per-template",
        "1",
        "--tasks",
        "settings.wifi",
        "--out",
        dir.to_str().unwrap(),
        "--run-id",
        "t1",
        "--quiet",
    ]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("already holds episodes"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn rollout_bad_input_is_a_clear_error() {
    let o = segactl(&["rollout", "--policy", "oracle", "--workers", "zero"]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("invalid value"), "{}", stderr(&o));
    let o = segactl(&[
        "rollout",
        "--policy",
        "oracle",
        "--tasks",
        "nope.",
        "--quiet",
        "--metrics-addr",
        "off",
    ]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("no task template matches"),
        "{}",
        stderr(&o)
    );
    // An output directory that cannot be created (a file is in the way).
    let dir = scratch("it", "unwritable");
    let file = dir.join("plain-file");
    std::fs::write(&file, b"x").unwrap();
    let o = segactl(&[
        "rollout",
        "--policy",
        "oracle",
        "--tasks",
        "settings.wifi",
        "--per-template",
        "1",
        "--out",
        file.to_str().unwrap(),
        "--quiet",
    ]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("cannot use output directory"),
        "{}",
        stderr(&o)
    );
}

/// `segactl train --metrics-addr` is checked, and its port bound, before anything is loaded or
/// written.
#[test]
fn train_bad_metrics_addr_is_a_clear_error() {
    let dir = scratch("it", "train-metrics");
    let out = dir.join("out");
    let args = |addr: &str| {
        let (model, out) = (dir.join("no-model"), out.to_str().unwrap().to_owned());
        let model = model.to_str().unwrap().to_owned();
        segactl(&[
            "train",
            "grpo",
            "--model",
            &model,
            "--out",
            &out,
            "--metrics-addr",
            addr,
        ])
    };
    let o = args("nonsense");
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("--metrics-addr \"nonsense\" is not host:port (or `off`)"),
        "{}",
        stderr(&o)
    );
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = taken.local_addr().unwrap().to_string();
    let o = args(&addr);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains(&format!("cannot serve metrics on {addr}")),
        "{}",
        stderr(&o)
    );
    assert!(!out.exists(), "a failed start wrote {}", out.display());
}

#[test]
fn rollout_config_file_is_validated() {
    let dir = scratch("it", "config");
    let good = dir.join("good.toml");
    std::fs::write(
        &good,
        format!(
            "workers = 2\nper_template = 1\ntasks = [\"settings.dnd\"]\nmetrics_addr = \"off\"\nscreenshots = false\nout = {:?}\nrun_id = \"c1\"\n",
            dir.to_str().unwrap()
        ),
    )
    .unwrap();
    let o = segactl(&["rollout", "--config", good.to_str().unwrap(), "--quiet"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stdout(&o).contains("1 episodes recorded"), "{}", stdout(&o));
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("c1/manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest["settings"]["workers"], 2);
    let bad = dir.join("bad.toml");
    std::fs::write(&bad, "workrs = 3\n").unwrap();
    let o = segactl(&["rollout", "--config", bad.to_str().unwrap()]);
    assert!(!o.status.success());
    let err = stderr(&o);
    assert!(
        err.contains("is invalid") && err.contains("unknown field"),
        "{err}"
    );
    let o = segactl(&[
        "rollout",
        "--config",
        dir.join("missing.toml").to_str().unwrap(),
    ]);
    assert!(
        stderr(&o).contains("cannot read config file"),
        "{}",
        stderr(&o)
    );
    let o = segactl(&[
        "rollout",
        "--policy",
        "oracle",
        "--chaos",
        "boom=1",
        "--metrics-addr",
        "off",
    ]);
    assert!(stderr(&o).contains("unknown chaos kind"), "{}", stderr(&o));
}

/// `segactl rollout --model DIR`: sega-tiny plays (badly: its weights are random), every step
/// records the model's raw output, and the ones that do not parse are format failures with their
/// reason, counted in the summary; nothing crashes. TTME's ψ is the model's vision tower.
#[test]
fn rollout_with_the_model_policy_records_outputs_and_format_failures() {
    let dir = scratch("it", "rollout-model");
    let (model, template) = crate::common::tiny_model_and_template(&dir);
    let o = segactl(&["rollout", "--policy", "model", "--metrics-addr", "off"]);
    assert!(!o.status.success());
    assert!(text(&o).contains("needs --model DIR"), "{}", text(&o));
    let o = segactl(&[
        "rollout",
        "--model",
        model.to_str().unwrap(),
        "--kv-budget-mib",
        "0",
        "--metrics-addr",
        "off",
    ]);
    assert!(!o.status.success());
    assert!(text(&o).contains("--kv-budget-mib"), "{}", text(&o));
    let o = segactl(&[
        "rollout",
        "--model",
        model.to_str().unwrap(),
        "--kv-budget-mib",
        "64",
        "--prompt-template",
        template.to_str().unwrap(),
        "--max-new-tokens",
        "6",
        "--max-steps",
        "4",
        "--workers",
        "2",
        "--per-template",
        "1",
        "--tasks",
        "settings.wifi,clock.alarm",
        "--width",
        "360",
        "--height",
        "800",
        "--memory",
        dir.join("memory").to_str().unwrap(),
        "--image-encoder",
        "policy",
        "--metrics-addr",
        "off",
        "--out",
        dir.to_str().unwrap(),
        "--run-id",
        "m1",
        "--quiet",
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let run = dir.join("m1");
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest["policy"], "model");
    assert_eq!(
        manifest["settings"]["model"]["decoding"]["max_new_tokens"],
        6
    );
    assert_eq!(manifest["settings"]["model"]["kv_budget_mib"], 64);
    // The prefix cache is on unless --no-prefix-cache says otherwise, and the run records it.
    assert_eq!(manifest["settings"]["model"]["no_prefix_cache"], false);
    let text_log = std::fs::read_to_string(run.join("episodes.jsonl")).unwrap();
    let recs: Vec<serde_json::Value> = text_log
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert!(recs.len() >= 2, "{text_log}");
    let mut failures = 0;
    for r in &recs {
        assert_eq!(r["policy"], "model");
        let steps = r["steps"].as_array().unwrap();
        assert!(!steps.is_empty() && steps.len() <= 4, "{r}");
        for s in steps {
            assert!(s["output"].is_string(), "the raw output is recorded: {s}");
            if s["format_ok"] == false {
                failures += 1;
                assert!(s["format_error"].is_string(), "{s}");
                assert_eq!(s["action"]["type"], "wait", "{s}");
            }
        }
    }
    assert!(
        failures > 0,
        "random weights do not write the tagged format"
    );
    assert!(text(&o).contains("format failures:"), "{}", text(&o));

    // The run directory is training data: `train sft --episodes` reads each step's recorded
    // screenshot back into its prompt, and a screenshot gone missing is an error naming it.
    let train = |out: &str| {
        segactl(&[
            "train",
            "sft",
            "--model",
            model.to_str().unwrap(),
            "--out",
            dir.join(out).to_str().unwrap(),
            "--episodes",
            run.join("episodes.jsonl").to_str().unwrap(),
            "--template",
            template.to_str().unwrap(),
            "--steps",
            "1",
            "--global-batch",
            "2",
            "--micro-batch",
            "1",
            "--lr",
            "1e-3",
            "--metrics-addr",
            "off",
        ])
    };
    let o = train("sft");
    assert!(o.status.success(), "{}", text(&o));
    assert!(dir.join("sft").join("metrics.jsonl").is_file());
    let shot = recs[0]["steps"][0]["screenshot"]
        .as_str()
        .unwrap()
        .to_string();
    std::fs::remove_file(run.join(&shot)).unwrap();
    let o = train("sft-missing");
    assert!(!o.status.success());
    assert!(text(&o).contains(&shot), "{}", text(&o));
}

#[test]
fn rollout_learns_online_with_the_learn_flags_and_refuses_bad_ones() {
    let dir = scratch("it", "rollout-learn");
    let model = dir.join("sega-tiny");
    let learn = dir.join("learn");
    // Refused before anything is loaded, each naming what set the bad value.
    let refused = |args: &[&str], says: &str| {
        let o = segactl(&[&["rollout", "--metrics-addr", "off", "--quiet"], args].concat());
        assert!(!o.status.success(), "{args:?} was accepted");
        assert!(text(&o).contains(says), "{args:?}: {}", text(&o));
    };
    refused(
        &["--learn-group-size", "2"],
        "--learn-group-size needs --learn DIR",
    );
    let learn_arg = learn.to_str().unwrap();
    refused(
        &["--learn", learn_arg, "--learn-group-size", "1"],
        "--learn-group-size (learner.group_size) must be at least 2",
    );
    refused(
        &["--learn", learn_arg, "--learn-lr", "0"],
        "--learn-lr (learner.lr) must be a positive number",
    );
    refused(
        &["--learn", learn_arg, "--learn-contexts-per-step", "0"],
        "--learn-contexts-per-step (learner.contexts_per_step) must be at least 1",
    );
    let bad_config = dir.join("bad.toml");
    std::fs::write(&bad_config, "[learner]\ntemperature = 0.0\n").unwrap();
    refused(
        &[
            "--learn",
            learn_arg,
            "--config",
            bad_config.to_str().unwrap(),
        ],
        "[learner] temperature must be above 0",
    );
    std::fs::write(&bad_config, "[learner]\ngroups = 4\n").unwrap();
    refused(
        &["--config", bad_config.to_str().unwrap()],
        "unknown field `groups`",
    );
    assert!(!learn.exists(), "a refused run wrote nothing");

    let o = segactl(&[
        "model",
        "init",
        "--out",
        model.to_str().unwrap(),
        "--vocab-size",
        "1024",
        "--per-template",
        "1",
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let model_arg = model.to_str().unwrap();
    refused(&["--device", "tpu"], "unknown device \"tpu\"");
    if !cfg!(feature = "cuda") {
        // A GPU this build cannot open stops the run before any actor starts.
        refused(
            &["--model", model_arg, "--device", "cuda:0"],
            "--device: cuda:0 needs a build with the `cuda` feature: cargo build --release --features cuda",
        );
        let o = segactl(&[
            "train", "sft", "--model", model_arg, "--out", learn_arg, "--device", "cuda:1",
        ]);
        assert!(!o.status.success());
        assert!(
            text(&o).contains("cuda:1 needs a build with the `cuda` feature"),
            "{}",
            text(&o)
        );
    }
    assert!(!learn.exists(), "a refused run wrote nothing");
    let template = dir.join("template.json");
    std::fs::write(
        &template,
        serde_json::to_string(&sega_actors::prompt::PromptTemplate::compact()).unwrap(),
    )
    .unwrap();
    // The config file's [learner] section under the flags: both reach the manifest.
    let config = dir.join("rollout.toml");
    std::fs::write(
        &config,
        "[learner]\nreward = \"released\"\nmax_pending = 64\n",
    )
    .unwrap();
    let mut args = vec![
        "rollout",
        "--config",
        config.to_str().unwrap(),
        "--model",
        model.to_str().unwrap(),
        "--prompt-template",
        template.to_str().unwrap(),
        "--learn",
        learn_arg,
        "--max-new-tokens",
        "6",
        "--max-steps",
        "3",
        "--workers",
        "1",
        "--per-template",
        "1",
        "--tasks",
        "clock.,settings.wifi",
        "--width",
        "360",
        "--height",
        "800",
        "--memory",
        "off",
        "--metrics-addr",
        "off",
        "--out",
        dir.to_str().unwrap(),
        "--run-id",
        "l1",
        "--quiet",
    ];
    args.extend(TINY_LEARNER);
    let o = segactl(&args);
    assert!(o.status.success(), "{}", text(&o));
    assert!(
        stderr(&o).contains(
            "(G 2, 1 context/step, ≤6 new tokens, lr 0.001, β 0.001, temperature 1, LoRA r4"
        ),
        "the startup line shows the settings in force: {}",
        stderr(&o)
    );

    let steps: Vec<serde_json::Value> = std::fs::read_to_string(learn.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert!(!steps.is_empty(), "the learner took no step");
    for s in &steps {
        // One context of G 2 per step, each completion at most 6 tokens.
        assert_eq!(s["groups"], 1, "{s}");
        assert!(s["completion_tokens"].as_u64().unwrap() <= 12, "{s}");
    }
    let published: Vec<std::path::PathBuf> = std::fs::read_dir(learn.join("published"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    assert!(!published.is_empty());
    for v in &published {
        let adapter: serde_json::Value =
            serde_json::from_slice(&std::fs::read(v.join("adapter_config.json")).unwrap()).unwrap();
        assert_eq!(
            (adapter["r"].as_u64(), adapter["lora_alpha"].as_f64()),
            (Some(4), Some(8.0))
        );
        assert!(v.join("adapter_model.safetensors").is_file());
    }

    let run = dir.join("l1");
    let versions: Vec<u64> = std::fs::read_to_string(run.join("episodes.jsonl"))
        .unwrap()
        .lines()
        .flat_map(|l| {
            let r: serde_json::Value = serde_json::from_str(l).unwrap();
            r["steps"]
                .as_array()
                .unwrap()
                .iter()
                .map(|s| s["policy_version"].as_u64().unwrap())
                .collect::<Vec<_>>()
        })
        .collect();
    assert!(
        versions.iter().any(|&v| v > 0),
        "no step ran under a published adapter: {versions:?}"
    );
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest["settings"]["model"]["device"], "cpu");
    let recorded = &manifest["settings"]["learner"];
    assert_eq!(
        recorded,
        &serde_json::json!({
            "beta": 0.001,
            "group_size": 2,
            "contexts_per_step": 1,
            "max_new_tokens": 6,
            "lr": 1e-3,
            "temperature": 1.0,
            "lora_rank": 4,
            "publish_every": 1,
            "max_staleness": 1,
            "max_pending": 64,
            "seed": 0,
            "reward": "released",
        })
    );
}

/// `segactl sim tasks | head -1`: the reader is gone before segactl writes, so every write
/// fails with EPIPE; segactl exits 0 and says nothing (no panic, no ERROR log), as ripgrep does.
#[test]
fn a_command_whose_reader_went_away_exits_quietly() {
    for args in [&["sim", "tasks"][..], &["sim", "tasks", "--json"]] {
        let (reader, writer) = std::io::pipe().unwrap();
        drop(reader);
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_segactl"))
            .args(args)
            .stdout(writer)
            .output()
            .unwrap();
        assert!(
            o.status.success(),
            "{args:?}: {:?} {}",
            o.status,
            stderr(&o)
        );
        assert_eq!(stderr(&o), "", "{args:?}");
    }
}

/// Every file `segactl model init` writes, the safetensors weights included, gets the mode the
/// umask gives (0640 under umask 027), so a model directory can be shared.
#[test]
fn model_init_files_follow_the_umask() {
    use std::os::unix::fs::PermissionsExt;
    let dir = scratch("it", "model-umask").join("sega-tiny");
    let o = std::process::Command::new("sh")
        .args([
            "-c",
            r#"umask 027 && exec "$0" model init --out "$1" --vocab-size 512"#,
            env!("CARGO_BIN_EXE_segactl"),
            dir.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    for f in ["model.safetensors", "config.json", "tokenizer.json"] {
        let mode = std::fs::metadata(dir.join(f)).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o640, "{f}: {mode:o}");
    }
}
