//! The Grafana dashboard (`dashboards/segactl.json`) against the real thing: every panel
//! expression must be valid PromQL (`promtool check rules`) and return data from a real
//! Prometheus scraping a real `segactl rollout --chaos`, a real `segactl train grpo` on
//! sega-tiny and a real `segactl rollout --model sega-tiny --learn` (the Learner actor beside a
//! model rollout), with its `or vector(0)` fallback taken off wherever the metrics it reads are
//! emitted there. Skipped, saying so, where Prometheus is not installed; CI installs it.

use std::collections::BTreeSet;
use std::fmt::Write as _;
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use sega_actors::prompt::PromptTemplate;
use sega_actors::telemetry;
use serde_json::Value;

use crate::common::TINY_LEARNER;

const DASHBOARD: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/dashboards/segactl.json");
const SCRAPE_CONFIG: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/dashboards/prometheus.yml");
/// What Grafana's `$__rate_interval` becomes here: several 1 s scrapes.
const RATE_INTERVAL: &str = "30s";
/// How long Prometheus may take to scrape the rollouts and the trainer once.
const UP_DEADLINE: Duration = Duration::from_secs(30);
/// How long every expression may take to return data once scraping works: the campaign's first
/// round is the last to report, ~110 s after scraping began on a 2-core machine with other
/// builds running (load average 13-20).
const DATA_DEADLINE: Duration = Duration::from_secs(180);
/// Metrics the test's processes may well never emit; the dashboard wraps them in
/// `or vector(0)`. Everything else, the Learner actor's staleness, dropped data, weight sync
/// and published version included, must return data by name.
const RARE: [&str; 12] = [
    telemetry::DUPLICATES,
    // The test's rollout plays the oracle, whose recorded episodes succeed: nothing to relabel
    // (a random-policy rollout writes them; tests/it/hindsight.rs in sega-actors checks those).
    telemetry::RELABELS,
    // Only when a replay disagrees with what the episode probed.
    telemetry::REPLAY_DIVERGED,
    telemetry::GROUP_REQUEUES,
    // Timed by the Inference actor's `UpdateWeights` message, which nothing in a rollout sends:
    // the Learner publishes straight to the model server (and times that as WEIGHT_SYNC).
    telemetry::WEIGHT_SWAP,
    // Counted only when the learner thread fails.
    telemetry::LEARNER_ERRORS,
    // The test's model prompts may be too short or too different to share a cached block,
    // and its cache too roomy to evict (lookups and the tokens held are always there).
    telemetry::PREFIX_HITS,
    telemetry::PREFIX_REUSED_TOKENS,
    telemetry::PREFIX_EVICTIONS,
    // A trim runs only once the heaps hold 32 MiB free and an eighth of their bytes, which
    // the test's short runs may never reach (the arena gauges are always there).
    telemetry::HEAP_TRIMS,
    telemetry::HEAP_RELEASED,
    telemetry::HEAP_TRIM_LATENCY,
];

/// Whether the test's processes may never emit `name` (a series name or a metric).
fn excused(name: &str) -> bool {
    RARE.contains(&base_metric(name))
}

/// An expression without its trailing `or vector(0)` fallback, which would answer for a
/// broken query too.
fn without_fallback(expr: &str) -> &str {
    [" or on() vector(0)", " or vector(0)"]
        .iter()
        .find_map(|f| expr.strip_suffix(f))
        .unwrap_or(expr)
}

/// One query of one panel.
struct Target {
    panel: String,
    rule: String,
    expr: String,
}

fn dashboard() -> Value {
    let text = std::fs::read_to_string(DASHBOARD).expect("reading dashboards/segactl.json");
    serde_json::from_str(&text).expect("dashboards/segactl.json is JSON")
}

/// Every panel, rows' nested panels included.
fn panels(dash: &Value) -> Vec<&Value> {
    fn walk<'a>(list: &'a Value, out: &mut Vec<&'a Value>) {
        for p in list.as_array().into_iter().flatten() {
            out.push(p);
            walk(&p["panels"], out);
        }
    }
    let mut out = Vec::new();
    walk(&dash["panels"], &mut out);
    out
}

/// A dashboard expression as Prometheus evaluates it: Grafana's variables filled in (each
/// picker's "All").
fn promql(expr: &str) -> String {
    expr.replace("$__rate_interval", RATE_INTERVAL)
        .replace("${instance}", ".+")
        .replace("$instance", ".+")
        .replace("${node}", ".*")
        .replace("$node", ".*")
}

/// How every selector filters on the node picker: the nodes picked, or no `node` label at all
/// (the head's own actors), so head-wide panels still show when a node is picked.
const NODE_FILTER: &str = r#"node=~"($node)?""#;

/// The label matchers of every `sega_*` selector in `expr` (`None` for a bare metric name).
fn selectors(expr: &str) -> Vec<(String, Option<String>)> {
    let mut out = Vec::new();
    let mut rest = expr;
    while let Some(i) = rest.find("sega_") {
        let tail = &rest[i..];
        let end = tail
            .find(|c: char| !(c.is_ascii_alphanumeric() || c == '_'))
            .unwrap_or(tail.len());
        let matchers = tail[end..]
            .strip_prefix('{')
            .and_then(|m| m.split_once('}'))
            .map(|(m, _)| m.to_owned());
        out.push((tail[..end].to_owned(), matchers));
        rest = &tail[end..];
    }
    out
}

/// The dashboard's template variable `name`.
fn variable<'a>(dash: &'a Value, name: &str) -> &'a Value {
    dash["templating"]["list"]
        .as_array()
        .and_then(|vars| vars.iter().find(|v| v["name"] == name))
        .unwrap_or_else(|| panic!("no {name} variable"))
}

/// The selector of a `label_values(SELECTOR, label)` variable query.
fn picker_selector<'a>(query: &'a str, label: &str) -> &'a str {
    query
        .strip_prefix("label_values(")
        .and_then(|q| q.strip_suffix(&format!(", {label})")))
        .unwrap_or_else(|| panic!("{query} is not label_values(SELECTOR, {label})"))
}

fn targets(dash: &Value) -> Vec<Target> {
    let mut out = Vec::new();
    for p in panels(dash) {
        for t in p["targets"].as_array().into_iter().flatten() {
            let expr = t["expr"].as_str().expect("every target has an expr");
            out.push(Target {
                panel: p["title"].as_str().unwrap_or("?").to_owned(),
                rule: format!(
                    "segactl_dashboard:panel_{}_{}",
                    p["id"],
                    t["refId"].as_str().unwrap_or("A")
                ),
                expr: promql(expr),
            });
        }
    }
    out
}

/// The `sega_*` metric names an expression reads.
fn metric_names(expr: &str) -> BTreeSet<String> {
    selectors(expr).into_iter().map(|(name, _)| name).collect()
}

/// The metric a Prometheus series name belongs to (a histogram's `_bucket` is its histogram).
fn base_metric(series: &str) -> &str {
    ["_bucket", "_sum", "_count"]
        .iter()
        .find_map(|s| series.strip_suffix(s))
        .unwrap_or(series)
}

const DECLARED: [&str; 64] = [
    telemetry::EPISODES,
    telemetry::CLUSTER_BYTES,
    telemetry::CLUSTER_HOSTS,
    telemetry::CLUSTER_SESSIONS,
    telemetry::MEMORY_ENTRIES,
    telemetry::MEMORY_LATENCY,
    telemetry::MEMORY_BATCH,
    telemetry::MEMORY_ERRORS,
    telemetry::STEPS,
    telemetry::SUCCESS_RATE,
    telemetry::STEP_LATENCY,
    telemetry::QUEUE_DEPTH,
    telemetry::IN_FLIGHT,
    telemetry::RETRIES,
    telemetry::GROUP_REQUEUES,
    telemetry::RESTARTS,
    telemetry::RETIRED,
    telemetry::WORKERS,
    telemetry::BATCH_SIZE,
    telemetry::BATCH_WAIT,
    telemetry::POLICY_VERSION,
    telemetry::STALENESS,
    telemetry::RECORDED,
    telemetry::DUPLICATES,
    telemetry::CHAOS,
    telemetry::FORMAT_FAILURES,
    telemetry::GENERATED_TOKENS,
    telemetry::WEIGHT_SWAP,
    telemetry::GENERATION_LATENCY,
    telemetry::PREFIX_LOOKUPS,
    telemetry::PREFIX_HITS,
    telemetry::PREFIX_REUSED_TOKENS,
    telemetry::PREFIX_EVICTIONS,
    telemetry::PREFIX_CACHED_TOKENS,
    telemetry::LEARNER_STEPS,
    telemetry::LEARNER_LOSS,
    telemetry::LEARNER_KL,
    telemetry::LEARNER_CLIP_FRACTION,
    telemetry::LEARNER_REWARD_MEAN,
    telemetry::LEARNER_REWARD_STD,
    telemetry::LEARNER_GROUPS,
    telemetry::LEARNER_ZERO_SPREAD,
    telemetry::LEARNER_TOKENS_PER_S,
    telemetry::LEARNER_STEP_PHASE,
    telemetry::LEARNER_STALENESS,
    telemetry::LEARNER_DROPPED,
    telemetry::WEIGHT_SYNC,
    telemetry::LEARNER_VERSION,
    telemetry::LEARNER_ERRORS,
    telemetry::RELABELS,
    telemetry::SUBGOALS_REACHED,
    telemetry::REPLAY_DIVERGED,
    telemetry::VERIFIER_SECONDS,
    telemetry::REFLECTIONS,
    telemetry::CAMPAIGN_ROUND,
    telemetry::CAMPAIGN_PHASE,
    telemetry::CAMPAIGN_PHASES,
    telemetry::CAMPAIGN_PHASE_SECONDS,
    telemetry::CAMPAIGN_SUCCESS,
    telemetry::HEAP_ARENA,
    telemetry::HEAP_FREE,
    telemetry::HEAP_TRIMS,
    telemetry::HEAP_RELEASED,
    telemetry::HEAP_TRIM_LATENCY,
];

#[test]
fn dashboard_is_importable_and_reads_declared_metrics() {
    let dash = dashboard();
    assert_eq!(dash["title"], "segactl rollout");
    assert!(dash["uid"].as_str().is_some_and(|u| !u.is_empty()));
    assert!(dash["schemaVersion"].as_u64().is_some_and(|v| v >= 36));
    let vars = dash["templating"]["list"].as_array().expect("templating");
    assert!(
        vars.iter().any(|v| v["name"] == "DS_PROMETHEUS"
            && v["type"] == "datasource"
            && v["query"] == "prometheus"),
        "a DS_PROMETHEUS datasource variable lets any Prometheus be chosen"
    );
    let node = variable(&dash, "node");
    assert_eq!(node["type"], "query");
    assert_eq!(
        node["allValue"], ".*",
        "All must match series without a node label"
    );
    assert!(node["includeAll"] == true && node["multi"] == true);
    let query = node["query"]["query"].as_str().expect("a node query");
    assert_eq!(node["definition"], query);
    assert!(
        picker_selector(query, "node").contains(r#"instance=~"$instance""#),
        "the node picker follows the instance picker: {query}"
    );
    let mut ids = BTreeSet::new();
    for p in panels(&dash) {
        let title = p["title"].as_str().unwrap_or("?");
        assert!(ids.insert(p["id"].as_u64().expect("numeric id")), "{title}");
        let g = &p["gridPos"];
        let (x, w) = (g["x"].as_u64().unwrap(), g["w"].as_u64().unwrap());
        assert!(x + w <= 24 && g["h"].as_u64().unwrap() > 0, "{title}");
        if p["type"] == "row" {
            continue;
        }
        assert_eq!(p["datasource"]["uid"], "${DS_PROMETHEUS}", "{title}");
        let targets = p["targets"].as_array().expect("targets");
        assert!(!targets.is_empty(), "{title} has no query");
        for t in targets {
            assert_eq!(t["datasource"]["uid"], "${DS_PROMETHEUS}", "{title}");
            let expr = t["expr"].as_str().expect("an expr");
            let used = selectors(expr);
            assert!(!used.is_empty(), "{title}: {expr} reads no sega_ metric");
            for (metric, matchers) in used {
                assert!(
                    matchers.is_some_and(|m| m.contains(NODE_FILTER)),
                    "{title}: {metric} in {expr} does not filter on {NODE_FILTER}"
                );
            }
        }
    }
    let read: BTreeSet<String> = targets(&dash)
        .iter()
        .flat_map(|t| metric_names(&t.expr))
        .collect();
    for name in &read {
        assert!(
            DECLARED.contains(&base_metric(name)),
            "the dashboard reads {name}, which telemetry.rs does not declare"
        );
    }
    for name in DECLARED {
        assert!(
            read.iter().any(|r| base_metric(r) == name),
            "no panel shows {name}"
        );
    }
}

#[test]
fn dashboard_queries_return_data_from_live_rollouts_a_trainer_and_a_learner() {
    if !installed("prometheus") || !installed("promtool") {
        // Straight to stderr, past the test harness's capture, so a plain `cargo test` shows it.
        let _ = writeln!(
            std::io::stderr(),
            "SKIPPED: prometheus not installed (CI installs it)"
        );
        return;
    }
    let started = Instant::now();
    let dir = std::env::temp_dir().join(format!("segactl-it-{}-prometheus", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let dash = dashboard();
    let targets = targets(&dash);

    // Every expression is valid PromQL.
    let mut rules = String::from("groups:\n  - name: segactl_dashboard\n    rules:\n");
    for t in &targets {
        // A JSON string is a valid YAML double-quoted scalar.
        let expr = serde_json::to_string(&t.expr).unwrap();
        writeln!(rules, "      - record: {}\n        expr: {expr}", t.rule).unwrap();
    }
    let rules_path = dir.join("dashboard.rules.yml");
    std::fs::write(&rules_path, rules).unwrap();
    promtool(&["check", "rules", rules_path.to_str().unwrap()]);
    promtool(&["check", "config", SCRAPE_CONFIG]);

    // A rollout with chaos, sized to outlast the checks (killed once they pass), and a cluster
    // head: a node's device plays beside its own, for the Cluster row and the node picker.
    let metrics = free_addr();
    let cookie = dir.join("cookie");
    std::fs::write(&cookie, "prometheus-test\n").unwrap();
    let mut children = Children::new(&dir);
    children.spawn(
        "segactl",
        Command::new(env!("CARGO_BIN_EXE_segactl")).args([
            "rollout",
            "--policy",
            "oracle",
            "--quiet",
            "--workers",
            "4",
            "--per-template",
            "4",
            "--no-screenshots",
            "--chaos",
            "0.1",
            "--step-timeout-ms",
            "1000",
            "--chaos-hang-ms",
            "4000",
            "--step-delay-ms",
            "30",
            "--metrics-addr",
            &metrics.to_string(),
            "--listen-nodes",
            "127.0.0.1:0",
            "--cookie-file",
            cookie.to_str().unwrap(),
            "--out",
            dir.join("runs").to_str().unwrap(),
            "--run-id",
            "prom",
        ]),
    );
    let listening = children.wait_line("segactl", "cluster: listening for nodes on ");
    let head = listening.rsplit(' ').next().unwrap().to_owned();
    children.spawn(
        "node",
        Command::new(env!("CARGO_BIN_EXE_segactl")).args([
            "node",
            "--join",
            &head,
            "--cookie-file",
            cookie.to_str().unwrap(),
            "--name",
            "n1",
            "--workers",
            "1",
            // Slow, so the node's device leaves the cores to the others.
            "--step-delay-ms",
            "300",
        ]),
    );

    // A Prometheus scraping it, the trainer and the learning rollout every second.
    let train_metrics = free_addr();
    let learn_metrics = free_addr();
    let campaign_metrics = free_addr();
    let web = free_addr();
    let config = dir.join("prometheus.yml");
    std::fs::write(
        &config,
        format!(
            "global:\n  scrape_interval: 1s\n  evaluation_interval: 1s\nscrape_configs:\n  \
             - job_name: segactl\n    static_configs:\n      \
             - targets: [\"{metrics}\", \"{train_metrics}\", \"{learn_metrics}\", \"{campaign_metrics}\"]\n"
        ),
    )
    .unwrap();
    children.spawn(
        "prometheus",
        Command::new("prometheus").args([
            &format!("--config.file={}", config.display()),
            &format!("--storage.tsdb.path={}", dir.join("tsdb").display()),
            &format!("--web.listen-address={web}"),
        ]),
    );

    // GRPO on a random sega-tiny, as small as a step gets (one context, G 2, 8 new tokens,
    // the compact template, LoRA r4: ~0.1 s a step), for more steps than the checks need.
    let model = dir.join("sega-tiny");
    let o = Command::new(env!("CARGO_BIN_EXE_segactl"))
        .args([
            "model",
            "init",
            "--vocab-size",
            "1024",
            "--per-template",
            "1",
            "--out",
        ])
        .arg(&model)
        .output()
        .expect("running segactl model init");
    assert!(
        o.status.success(),
        "segactl model init: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let template = dir.join("template.json");
    std::fs::write(
        &template,
        serde_json::to_string(&PromptTemplate::compact()).unwrap(),
    )
    .unwrap();
    children.spawn(
        "trainer",
        Command::new(env!("CARGO_BIN_EXE_segactl")).args([
            "train",
            "grpo",
            "--model",
            model.to_str().unwrap(),
            "--template",
            template.to_str().unwrap(),
            "--filter",
            "clock",
            "--per-template",
            "1",
            "--horizon",
            "1",
            "--global-batch",
            "1",
            "--group-size",
            "2",
            "--max-new-tokens",
            "8",
            "--lora-rank",
            "4",
            "--steps",
            "1000000",
            "--checkpoint-every",
            "1000000",
            "--metrics-addr",
            &train_metrics.to_string(),
            "--out",
            dir.join("train").to_str().unwrap(),
        ]),
    );

    // A campaign from that sega-tiny (the smoke scenario's phases, one held-out template, more
    // rounds than the checks outlast), for the Campaign row.
    let scenario = std::fs::read_to_string(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios/smoke.toml"),
    )
    .unwrap()
    .replacen(
        "base = \"init\"",
        &format!("base = {:?}", model.to_str().unwrap()),
        1,
    )
    .replacen("rounds = 2", "rounds = 50", 1)
    .replacen(
        "[eval]\ntasks = [\"settings.wifi\", \"settings.bluetooth\"]",
        "[eval]\ntasks = [\"settings.wifi\"]",
        1,
    );
    let scenario_path = dir.join("campaign.toml");
    std::fs::write(&scenario_path, scenario).unwrap();
    children.spawn(
        "campaign",
        Command::new(env!("CARGO_BIN_EXE_segactl")).args([
            "campaign",
            "run",
            scenario_path.to_str().unwrap(),
            "--quiet",
            "--metrics-addr",
            &campaign_metrics.to_string(),
            "--out",
            dir.join("campaign").to_str().unwrap(),
        ]),
    );

    // The Learner actor beside a sega-tiny rollout, at the same tiny GRPO size, for more
    // episodes (one worker, 3 steps each, ~1.5 s an episode) than the checks need. The learner
    // admits at most one waiting context, so every episode's 3 contexts arriving at once drop
    // 2 (`reason="overflow"`): a dropped count that does not hang on the learner's timing
    // against the worker's, as stale drops do.
    let learn_config = dir.join("learn.toml");
    std::fs::write(&learn_config, "[learner]\nmax_pending = 1\n").unwrap();
    children.spawn(
        "learner",
        Command::new(env!("CARGO_BIN_EXE_segactl"))
            .args([
                "rollout",
                "--quiet",
                "--config",
                learn_config.to_str().unwrap(),
                "--model",
                model.to_str().unwrap(),
                "--prompt-template",
                template.to_str().unwrap(),
                "--max-new-tokens",
                "6",
                "--max-steps",
                "3",
                // A slow device leaves the cores to the trainer between the rollout's steps.
                "--step-delay-ms",
                "200",
                "--workers",
                "1",
                "--per-template",
                "4",
                "--width",
                "360",
                "--height",
                "800",
                "--memory",
                "off",
                "--no-screenshots",
                "--learn",
                dir.join("learn").to_str().unwrap(),
                "--metrics-addr",
                &learn_metrics.to_string(),
                "--out",
                dir.join("runs").to_str().unwrap(),
                "--run-id",
                "learn",
            ])
            .args(TINY_LEARNER),
    );

    let deadline = Instant::now() + UP_DEADLINE;
    loop {
        if let Some(exited) = children.exited() {
            panic!("{exited} before Prometheus scraped it{}", children.logs());
        }
        let up = query(web, "up{job=\"segactl\"} == 1").unwrap_or_default();
        if up.len() == 4 {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "Prometheus did not scrape the rollout ({metrics}), the trainer ({train_metrics}) \
             the learning rollout ({learn_metrics}) and the campaign ({campaign_metrics}) within {UP_DEADLINE:?}; up = {up:?}{}",
            children.logs()
        );
        std::thread::sleep(Duration::from_millis(200));
    }
    let scraping = started.elapsed();

    // Every expression returns data, without its fallback where the metrics it reads are
    // emitted here, and every such metric is there by name (a fallback `or vector(0)` must
    // not hide a misspelt one).
    let mut pending: Vec<(String, String)> = targets
        .iter()
        .map(|t| {
            let names = metric_names(&t.expr);
            let expr = if names.iter().any(|n| excused(n)) {
                t.expr.as_str()
            } else {
                without_fallback(&t.expr)
            };
            (t.panel.clone(), expr.to_owned())
        })
        .collect();
    let names: BTreeSet<String> = targets.iter().flat_map(|t| metric_names(&t.expr)).collect();
    for name in names {
        if !excused(&name) {
            pending.push((format!("series {name}"), name));
        }
    }
    let deadline = Instant::now() + DATA_DEADLINE;
    let mut last_error = String::new();
    let mut exited = None;
    while !pending.is_empty() && Instant::now() < deadline && exited.is_none() {
        exited = children.exited();
        pending.retain(|(_, expr)| match query(web, expr) {
            Ok(result) => result.is_empty(),
            Err(e) => {
                last_error = e;
                true
            }
        });
        if !pending.is_empty() {
            std::thread::sleep(Duration::from_millis(500));
        }
    }
    assert!(
        pending.is_empty(),
        "no data {} for:\n{}\nlast error: {last_error}{}",
        exited.map_or(format!("within {DATA_DEADLINE:?}"), |e| format!("when {e}")),
        pending
            .iter()
            .map(|(what, expr)| format!("  {what}: {expr}"))
            .collect::<Vec<_>>()
            .join("\n"),
        children.logs()
    );

    let all_data = started.elapsed();

    // The dashboard's instance picker lists the trainer beside the rollouts, each once it has
    // stepped: the learning rollout's learner answers the step panels above on its own, so
    // this is where a trainer that never stepped would show.
    let expected = [
        ("the rollout", metrics.to_string()),
        ("the trainer", train_metrics.to_string()),
        ("the learning rollout", learn_metrics.to_string()),
    ];
    wait_listed(&dash, &mut children, web, "instance", &expected);
    // The node picker lists the node beside the head's own devices, and a node-filtered query
    // (the picker set to that node) keeps its steps and drops the head's.
    let expected = [
        ("the head's own devices", "head".to_owned()),
        ("the node", "n1".to_owned()),
    ];
    wait_listed(&dash, &mut children, web, "node", &expected);
    let steps = |node: &str| {
        let expr = format!(r#"sum by (node) (sega_rollout_steps_total{{node=~"({node})?"}})"#);
        query(web, &expr)
            .unwrap()
            .iter()
            .filter_map(|s| s["metric"]["node"].as_str().map(str::to_owned))
            .collect::<BTreeSet<String>>()
    };
    assert_eq!(steps("n1"), BTreeSet::from(["n1".to_owned()]));
    drop(children);
    let _ = std::fs::remove_dir_all(&dir);
    println!(
        "{} dashboard expressions returned data: scraping after {:.1} s, all data after {:.1} s, \
         every instance and node listed after {:.1} s",
        targets.len(),
        scraping.as_secs_f64(),
        all_data.as_secs_f64(),
        started.elapsed().as_secs_f64()
    );
}

/// Waits until the dashboard's `label` picker lists every `expected` value.
fn wait_listed(
    dash: &Value,
    children: &mut Children,
    web: SocketAddr,
    label: &str,
    expected: &[(&str, String)],
) {
    let picker = variable(dash, label)["query"]["query"]
        .as_str()
        .expect("a variable with a query");
    let selector = promql(picker_selector(picker, label));
    let deadline = Instant::now() + DATA_DEADLINE;
    loop {
        let listed = label_values(web, label, &selector).unwrap();
        let missing: Vec<String> = expected
            .iter()
            .filter(|(_, value)| !listed.contains(value))
            .map(|(what, value)| format!("{what} ({value})"))
            .collect();
        if missing.is_empty() {
            break;
        }
        let exited = children.exited();
        assert!(
            Instant::now() < deadline && exited.is_none(),
            "{picker} lists {listed:?}, not {} {}{}",
            missing.join(", "),
            exited.map_or(format!("within {DATA_DEADLINE:?}"), |e| format!("when {e}")),
            children.logs()
        );
        std::thread::sleep(Duration::from_millis(500));
    }
}

fn installed(tool: &str) -> bool {
    Command::new(tool)
        .arg("--version")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success())
}

fn promtool(args: &[&str]) {
    let o = Command::new("promtool")
        .args(args)
        .output()
        .expect("running promtool");
    assert!(
        o.status.success(),
        "promtool {}:\n{}{}",
        args.join(" "),
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
}

/// A loopback address nothing listens on (the kernel's pick; released for the child to bind).
fn free_addr() -> SocketAddr {
    TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .expect("binding a free loopback port")
}

/// The children this test started, killed when it ends however it ends.
struct Children {
    dir: PathBuf,
    running: Vec<(&'static str, Child)>,
}

impl Children {
    fn new(dir: &Path) -> Children {
        Children {
            dir: dir.to_owned(),
            running: Vec::new(),
        }
    }

    fn log(&self, name: &str) -> PathBuf {
        self.dir.join(format!("{name}.log"))
    }

    fn spawn(&mut self, name: &'static str, cmd: &mut Command) {
        let log = std::fs::File::create(self.log(name)).unwrap();
        let child = cmd
            .stdin(Stdio::null())
            .stdout(log.try_clone().unwrap())
            .stderr(log)
            .spawn()
            .unwrap_or_else(|e| panic!("starting {name}: {e}"));
        self.running.push((name, child));
    }

    /// Waits until child `name`'s output holds a line containing `needle`; returns that line.
    fn wait_line(&mut self, name: &str, needle: &str) -> String {
        let deadline = Instant::now() + UP_DEADLINE;
        loop {
            let text = std::fs::read_to_string(self.log(name)).unwrap_or_default();
            if let Some(line) = text.lines().find(|l| l.contains(needle)) {
                return line.to_owned();
            }
            let exited = self.exited();
            assert!(
                Instant::now() < deadline && exited.is_none(),
                "{name} never printed {needle:?} ({exited:?}){}",
                self.logs()
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// Which child has exited, if one has: its series go stale, so checks must end.
    fn exited(&mut self) -> Option<String> {
        self.running.iter_mut().find_map(|(name, child)| {
            let status = child.try_wait().ok()??;
            Some(format!("{name} exited ({status})"))
        })
    }

    /// The tail of every child's output, for a failure message.
    fn logs(&self) -> String {
        let mut out = String::new();
        for (name, _) in &self.running {
            let text = std::fs::read_to_string(self.log(name)).unwrap_or_default();
            let lines: Vec<&str> = text.lines().collect();
            let tail = lines[lines.len().saturating_sub(20)..].join("\n");
            write!(out, "\n--- {name} (last lines) ---\n{tail}").unwrap();
        }
        out
    }
}

impl Drop for Children {
    fn drop(&mut self) {
        for (_, child) in &mut self.running {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

/// Evaluates `expr` now through Prometheus's HTTP API; the result's series.
fn query(web: SocketAddr, expr: &str) -> Result<Vec<Value>, String> {
    let (status, body) = http_get(web, &format!("/api/v1/query?query={}", url_encode(expr)))
        .map_err(|e| format!("GET /api/v1/query: {e}"))?;
    let v: Value = serde_json::from_str(&body)
        .map_err(|e| format!("HTTP {status}, not JSON ({e}): {body}"))?;
    if v["status"] != "success" {
        return Err(format!("{expr}: HTTP {status}: {body}"));
    }
    match &v["data"]["result"] {
        Value::Array(series) => Ok(series.clone()),
        // A scalar or string result is one value.
        other => Ok(vec![other.clone()]),
    }
}

/// The values of `label` on the series `selector` matches, through Prometheus's HTTP API (what
/// Grafana's `label_values(selector, label)` asks).
fn label_values(web: SocketAddr, label: &str, selector: &str) -> Result<Vec<String>, String> {
    let target = format!(
        "/api/v1/label/{label}/values?match[]={}",
        url_encode(selector)
    );
    let (status, body) = http_get(web, &target).map_err(|e| format!("GET {target}: {e}"))?;
    let v: Value = serde_json::from_str(&body)
        .map_err(|e| format!("HTTP {status}, not JSON ({e}): {body}"))?;
    match &v["data"] {
        Value::Array(values) if v["status"] == "success" => Ok(values
            .iter()
            .filter_map(|x| x.as_str().map(str::to_owned))
            .collect()),
        _ => Err(format!("{target}: HTTP {status}: {body}")),
    }
}

/// A minimal HTTP/1.0 GET: the server closes the connection after the body.
fn http_get(addr: SocketAddr, target: &str) -> std::io::Result<(u16, String)> {
    let mut stream = TcpStream::connect_timeout(&addr, Duration::from_secs(2))?;
    stream.set_read_timeout(Some(Duration::from_secs(10)))?;
    write!(stream, "GET {target} HTTP/1.0\r\nHost: {addr}\r\n\r\n")?;
    let mut response = String::new();
    stream.read_to_string(&mut response)?;
    let (head, body) = response.split_once("\r\n\r\n").unwrap_or((&response, ""));
    let status = head
        .split_whitespace()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(0);
    Ok((status, body.to_owned()))
}

fn url_encode(s: &str) -> String {
    s.bytes()
        .map(|b| match b {
            b'A'..=b'Z' | b'a'..=b'z' | b'0'..=b'9' | b'-' | b'_' | b'.' | b'~' => {
                (b as char).to_string()
            }
            _ => format!("%{b:02X}"),
        })
        .collect()
}
