//! A rollout head and its nodes as separate processes on loopback: exactly the episodes asked
//! for, each once, whichever node plays them; a node SIGKILLed mid-run loses nothing; a wrong
//! cookie is refused; a node joining mid-run gets work.

use std::collections::{BTreeMap, BTreeSet};
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crate::common::scratch;

/// Long enough for a debug build on a loaded 2-core machine; the runs take seconds.
const DEADLINE: Duration = Duration::from_secs(120);

/// A running `segactl` whose stdout and stderr are collected, line by line, as they come.
struct Proc {
    child: Child,
    stderr: Arc<Mutex<String>>,
    name: &'static str,
}

impl Proc {
    fn spawn(name: &'static str, args: &[&str]) -> Proc {
        let mut child = Command::new(env!("CARGO_BIN_EXE_segactl"))
            .args(args)
            .env_remove("SEGA_TEXT_ENCODER")
            .env_remove("SEGACTL_MODEL")
            .env_remove("SEGA_DEFAULT_POLICY")
            .env("SEGACTL_LOG", "warn")
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("spawning segactl");
        let stderr = Arc::new(Mutex::new(String::new()));
        let out = child.stdout.take().expect("piped stdout");
        let err = child.stderr.take().expect("piped stderr");
        for pipe in [
            Box::new(out) as Box<dyn std::io::Read + Send>,
            Box::new(err),
        ] {
            let sink = stderr.clone();
            std::thread::spawn(move || {
                for line in BufReader::new(pipe).lines().map_while(Result::ok) {
                    let mut s = sink.lock().unwrap();
                    s.push_str(&line);
                    s.push('\n');
                }
            });
        }
        Proc {
            child,
            stderr,
            name,
        }
    }

    fn text(&self) -> String {
        self.stderr.lock().unwrap().clone()
    }

    /// Waits until stderr holds a line containing `needle`; returns that line.
    fn wait_line(&mut self, needle: &str) -> String {
        let t0 = Instant::now();
        loop {
            if let Some(l) = self.text().lines().find(|l| l.contains(needle)) {
                return l.to_string();
            }
            if let Ok(Some(st)) = self.child.try_wait() {
                // The reader may still be draining the pipe.
                std::thread::sleep(Duration::from_millis(100));
                if let Some(l) = self.text().lines().find(|l| l.contains(needle)) {
                    return l.to_string();
                }
                panic!(
                    "{} exited ({st}) before {needle:?}:\n{}",
                    self.name,
                    self.text()
                );
            }
            assert!(
                t0.elapsed() < DEADLINE,
                "{} never printed {needle:?}:\n{}",
                self.name,
                self.text()
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    fn wait(&mut self) -> ExitStatus {
        let t0 = Instant::now();
        loop {
            if let Some(st) = self.child.try_wait().expect("waiting") {
                std::thread::sleep(Duration::from_millis(100));
                return st;
            }
            if t0.elapsed() > DEADLINE {
                let _ = self.child.kill();
                panic!("{} did not finish:\n{}", self.name, self.text());
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

struct Cluster {
    dir: PathBuf,
    cookie: PathBuf,
    head: Proc,
    addr: String,
}

const TASKS: &str = "contacts.";
const TEMPLATES: usize = 6;

/// A head with no device of its own, playing `per_template` instances of each contacts task.
fn head(name: &str, per_template: u32) -> Cluster {
    let dir = scratch("cluster", name);
    let cookie = dir.join("cookie");
    std::fs::write(&cookie, "the-right-cookie\n").unwrap();
    let per = per_template.to_string();
    let mut head = Proc::spawn(
        "head",
        &[
            "rollout",
            "--policy",
            "oracle",
            "--workers",
            "0",
            "--listen-nodes",
            "127.0.0.1:0",
            "--cookie-file",
            cookie.to_str().unwrap(),
            "--tasks",
            TASKS,
            "--per-template",
            &per,
            "--out",
            dir.to_str().unwrap(),
            "--run-id",
            "run",
            "--metrics-addr",
            "off",
            "--quiet",
        ],
    );
    let line = head.wait_line("cluster: listening for nodes on ");
    let addr = line.rsplit(' ').next().unwrap().to_string();
    Cluster {
        dir,
        cookie,
        head,
        addr,
    }
}

impl Cluster {
    fn node(&self, name: &'static str, workers: u32, delay_ms: u32) -> Proc {
        self.node_with_cookie(name, workers, delay_ms, &self.cookie)
    }

    fn node_with_cookie(
        &self,
        name: &'static str,
        workers: u32,
        delay_ms: u32,
        cookie: &Path,
    ) -> Proc {
        let (w, d) = (workers.to_string(), delay_ms.to_string());
        Proc::spawn(
            name,
            &[
                "node",
                "--join",
                &self.addr,
                "--cookie-file",
                cookie.to_str().unwrap(),
                "--workers",
                &w,
                "--step-delay-ms",
                &d,
                "--name",
                name,
            ],
        )
    }

    fn episodes(&self) -> Vec<serde_json::Value> {
        let path = self.dir.join("run").join("episodes.jsonl");
        std::fs::read_to_string(path)
            .unwrap_or_default()
            .lines()
            .filter_map(|l| serde_json::from_str(l).ok())
            .collect()
    }

    /// Waits until at least `n` episodes are in the log.
    fn wait_episodes(&mut self, n: usize) {
        let t0 = Instant::now();
        while self.episodes().len() < n {
            assert!(
                self.head.child.try_wait().unwrap().is_none(),
                "the head ended early:\n{}",
                self.head.text()
            );
            assert!(t0.elapsed() < DEADLINE, "fewer than {n} episodes recorded");
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Waits for the head to finish, then checks that the log holds exactly the requested
    /// episodes, each once, played without error; returns the episodes per node.
    fn finish(&mut self, per_template: usize) -> BTreeMap<String, usize> {
        let st = self.head.wait();
        assert!(st.success(), "head failed ({st}):\n{}", self.head.text());
        let eps = self.episodes();
        let ids: Vec<&str> = eps
            .iter()
            .map(|e| e["episode_id"].as_str().unwrap())
            .collect();
        let unique: BTreeSet<&str> = ids.iter().copied().collect();
        assert_eq!(
            unique.len(),
            ids.len(),
            "an episode was recorded twice: {ids:?}"
        );
        assert_eq!(ids.len(), TEMPLATES * per_template, "{ids:?}");
        for i in 0..per_template {
            assert_eq!(
                unique
                    .iter()
                    .filter(|id| id.ends_with(&format!("#{i}/0")))
                    .count(),
                TEMPLATES,
                "instance {i} of every template: {unique:?}"
            );
        }
        let mut by_node = BTreeMap::new();
        for e in &eps {
            assert!(e["error"].is_null(), "an episode failed: {e}");
            let node = e["node"].as_str().expect("a node played it").to_string();
            *by_node.entry(node).or_default() += 1;
        }
        let summary = self.head.text();
        assert!(!summary.contains("panic"), "{summary}");
        by_node
    }
}

#[test]
fn a_head_and_two_nodes_record_exactly_the_episodes_asked_each_once() {
    let mut c = head("two", 3);
    let mut n1 = c.node("n1", 2, 40);
    n1.wait_line("serving 2 devices");
    let mut n2 = c.node("n2", 2, 40);
    n2.wait_line("serving 2 devices");
    let by_node = c.finish(3);
    let summary = c.head.text();
    let line = format!(
        "episodes by node: n1 {}, n2 {}",
        by_node["n1"], by_node["n2"]
    );
    assert!(summary.contains(&line), "{line:?} not in\n{summary}");
    assert!(by_node.get("n1").is_some_and(|n| *n > 0), "{by_node:?}");
    assert!(by_node.get("n2").is_some_and(|n| *n > 0), "{by_node:?}");
    // The nodes leave when their head closes the session.
    assert!(n1.wait().success(), "{}", n1.text());
    assert!(n2.wait().success(), "{}", n2.text());
}

#[test]
fn a_node_killed_mid_run_loses_nothing_and_duplicates_nothing() {
    let mut c = head("kill", 4);
    let mut n1 = c.node("n1", 2, 40);
    n1.wait_line("serving 2 devices");
    let mut n2 = c.node("n2", 2, 40);
    n2.wait_line("serving 2 devices");
    // Both nodes are playing (n2 has recorded at least one), well before the end (24).
    let t0 = Instant::now();
    while !c.episodes().iter().any(|e| e["node"] == "n2") {
        assert!(t0.elapsed() < DEADLINE, "n2 never recorded an episode");
        std::thread::sleep(Duration::from_millis(20));
    }
    let before = c.episodes().len();
    assert!(
        before < 20,
        "the run was nearly over before the kill: {before}"
    );
    n2.child.kill().expect("SIGKILL n2");
    let by_node = c.finish(4);
    let text = c.head.text();
    assert!(text.contains("cluster: node n2"), "{text}");
    assert!(text.contains("its node left"), "{text}");
    assert!(by_node["n1"] > 0, "{by_node:?}");
}

#[test]
fn a_node_with_a_wrong_cookie_is_refused_and_the_head_logs_it() {
    let mut c = head("cookie", 1);
    let wrong = c.dir.join("wrong");
    std::fs::write(&wrong, "not-the-cookie\n").unwrap();
    let mut bad = c.node_with_cookie("intruder", 1, 0, &wrong);
    let st = bad.wait();
    assert!(!st.success(), "{}", bad.text());
    assert!(bad.text().contains("refused this node"), "{}", bad.text());
    c.head.wait_line("cluster: refused node");
    assert!(c.episodes().is_empty());
    // The head still serves a node with the right cookie.
    let _good = c.node("good", 2, 0);
    let by_node = c.finish(1);
    assert_eq!(by_node.keys().collect::<Vec<_>>(), ["good"]);
}

#[test]
fn a_node_joining_mid_run_gets_work() {
    let mut c = head("join", 4);
    let mut n1 = c.node("n1", 1, 40);
    n1.wait_line("serving 1 devices");
    c.wait_episodes(2);
    let late = c.node("late", 2, 40);
    let by_node = c.finish(4);
    drop(late);
    assert!(by_node.get("late").is_some_and(|n| *n > 0), "{by_node:?}");
}
