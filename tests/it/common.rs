//! Helpers every end-to-end test uses: run the real binary, a fresh scratch directory, output as
//! text.

use std::path::PathBuf;
use std::process::{Command, Output};

/// Runs `segactl` with `args` (without a text encoder or model from the caller's environment, so
/// every test sees the same defaults). A rollout serves its metrics on a free port unless the
/// test names one: the default 127.0.0.1:9464 may be any other rollout's on this machine.
pub fn segactl(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_segactl"))
        .args(args)
        .env("SEGACTL_METRICS_ADDR", "127.0.0.1:0")
        .env_remove("SEGA_TEXT_ENCODER")
        .env_remove("SEGACTL_MODEL")
        .env_remove("SEGA_DEFAULT_POLICY")
        .env_remove("SEGA_API_KEY")
        .output()
        .expect("running segactl")
}

/// `segactl rollout --learn`'s learner at the smallest size a test needs: one context of G 2 a
/// step, completions of at most 6 tokens, a LoRA r4 adapter at lr 1e-3.
pub const TINY_LEARNER: [&str; 10] = [
    "--learn-group-size",
    "2",
    "--learn-contexts-per-step",
    "1",
    "--learn-max-new-tokens",
    "6",
    "--learn-lora-rank",
    "4",
    "--learn-lr",
    "1e-3",
];

/// An empty directory for one test, `area` naming the test file.
pub fn scratch(area: &str, name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("segactl-{area}-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

pub fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// stdout, then stderr.
pub fn text(o: &Output) -> String {
    format!("{}\n{}", stdout(o), stderr(o))
}

/// `segactl model init` of sega-tiny (2k vocabulary) into `dir/sega-tiny`, and a short prompt
/// template beside it (the paper's system text is long for two cores): (model, template).
pub fn tiny_model_and_template(dir: &std::path::Path) -> (PathBuf, PathBuf) {
    let model = dir.join("sega-tiny");
    let o = segactl(&[
        "model",
        "init",
        "--out",
        model.to_str().unwrap(),
        "--vocab-size",
        "2048",
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let template = dir.join("template.json");
    std::fs::write(
        &template,
        serde_json::json!({
            "system": "You are a GUI agent. Answer with <History_Summary> and <Answer>.",
            "user": "Task: {instruction}\nRules: {semantic}\nExperiences: {experiential}\nRecent: {episodic}\nSummary: {history_summary}",
        })
        .to_string(),
    )
    .unwrap();
    (model, template)
}

/// `segactl eval make-fixtures` of `tasks` (comma-separated) on 360x800 screens into `out`.
pub fn make_fixtures(out: &std::path::Path, tasks: &str) {
    let o = segactl(&[
        "eval",
        "make-fixtures",
        "--out",
        out.to_str().unwrap(),
        "--tasks",
        tasks,
        "--width",
        "360",
        "--height",
        "800",
    ]);
    assert!(o.status.success(), "{}", text(&o));
}

/// The seeded greedy one-worker rollout the engine tests compare against the in-process model:
/// six short tasks (`clock.alarm` names five templates), at most 3 steps of at most 6 new
/// tokens each, a 360x800 screen, into `dir/run_id`. The caller adds the memory, the engine
/// and any other flags.
pub fn greedy_rollout_args(
    dir: &std::path::Path,
    model: &std::path::Path,
    template: &std::path::Path,
    run_id: &str,
) -> Vec<String> {
    [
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
    ]
    .iter()
    .map(|a| a.to_string())
    .collect()
}

/// `segactl` with owned arguments.
pub fn segactl_owned(args: &[String]) -> Output {
    segactl(&args.iter().map(String::as_str).collect::<Vec<_>>())
}

/// A run's episode records, sorted by episode id.
pub fn sorted_episodes(run: &std::path::Path) -> Vec<serde_json::Value> {
    let log = std::fs::read_to_string(run.join("episodes.jsonl")).unwrap();
    let mut recs: Vec<serde_json::Value> = log
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    recs.sort_by_key(|r| r["episode_id"].as_str().unwrap().to_string());
    recs
}
