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
        Proc::spawn_in(None, name, args)
    }

    /// `segactl args`, in network namespace `netns` when given (`ip netns exec`).
    fn spawn_in(netns: Option<&str>, name: &'static str, args: &[&str]) -> Proc {
        let bin = env!("CARGO_BIN_EXE_segactl");
        let mut cmd = match netns {
            Some(ns) => {
                let mut c = Command::new("ip");
                c.args(["netns", "exec", ns, bin]);
                c
            }
            None => Command::new(bin),
        };
        let mut child = cmd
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
        self.wait_line_any(&[needle])
    }

    /// Waits until stderr holds a line containing one of `needles`; returns that line.
    fn wait_line_any(&mut self, needles: &[&str]) -> String {
        let t0 = Instant::now();
        let needle = needles.join("\" or \"");
        let found = |text: String| {
            text.lines()
                .find(|l| needles.iter().any(|n| l.contains(n)))
                .map(str::to_string)
        };
        loop {
            if let Some(l) = found(self.text()) {
                return l;
            }
            if let Ok(Some(st)) = self.child.try_wait() {
                // The reader may still be draining the pipe.
                std::thread::sleep(Duration::from_millis(100));
                if let Some(l) = found(self.text()) {
                    return l;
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

/// A head with no device of its own, playing `per_template` instances of each contacts task,
/// recording no screenshots (their PNGs are most of a step's CPU on this 2-core machine; the
/// first test records them).
fn head(name: &str, per_template: u32) -> Cluster {
    head_on(name, per_template, "127.0.0.1:0", &["--no-screenshots"])
}

/// [`head`] listening on `listen`, with `extra` rollout flags.
fn head_on(name: &str, per_template: u32, listen: &str, extra: &[&str]) -> Cluster {
    head_full(name, per_template, listen, "oracle", 0, extra)
}

/// A head playing `policy` with `workers` devices of its own, listening on `listen`, with
/// `extra` rollout flags.
fn head_full(
    name: &str,
    per_template: u32,
    listen: &str,
    policy: &str,
    workers: u32,
    extra: &[&str],
) -> Cluster {
    let dir = scratch("cluster", name);
    let cookie = dir.join("cookie");
    std::fs::write(&cookie, "the-right-cookie\n").unwrap();
    let (per, workers) = (per_template.to_string(), workers.to_string());
    let mut head = Proc::spawn(
        "head",
        &[
            "rollout",
            "--policy",
            policy,
            "--workers",
            &workers,
            "--listen-nodes",
            listen,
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
        ]
        .into_iter()
        .chain(extra.iter().copied())
        .collect::<Vec<_>>(),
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
        self.node_in(None, name, workers, delay_ms, cookie, &[])
    }

    /// A node, in network namespace `netns` when given, with `extra` node flags.
    fn node_in(
        &self,
        netns: Option<&str>,
        name: &'static str,
        workers: u32,
        delay_ms: u32,
        cookie: &Path,
        extra: &[&str],
    ) -> Proc {
        let (w, d) = (workers.to_string(), delay_ms.to_string());
        Proc::spawn_in(
            netns,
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
            ]
            .into_iter()
            .chain(extra.iter().copied())
            .collect::<Vec<_>>(),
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
            // The head's own devices record no node.
            let node = e["node"].as_str().unwrap_or("head").to_string();
            *by_node.entry(node).or_default() += 1;
        }
        // segactl's panic hook logs `panic in <thread>`; ractor's "Actor panicked during
        // startup" is a failed start (an unreachable node's device), not a panic.
        let summary = self.head.text();
        assert!(!summary.contains("panic in "), "{summary}");
        by_node
    }
}

#[test]
fn a_head_and_two_nodes_record_exactly_the_episodes_asked_each_once() {
    let mut c = head_on("two", 3, "127.0.0.1:0", &[]);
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
    // Every step's screenshot crossed the wire and was recorded on the head.
    for e in c.episodes() {
        for step in e["steps"].as_array().unwrap() {
            let shot = step["screenshot"].as_str().expect("a screenshot path");
            let png = image::open(c.dir.join("run").join(shot)).expect("a readable PNG");
            assert_eq!((png.width(), png.height()), (1080, 2400));
        }
    }
    // The nodes leave when their head closes the session.
    assert!(n1.wait().success(), "{}", n1.text());
    assert!(n2.wait().success(), "{}", n2.text());
}

/// What the head says of a worker whose node left: stopped by the membership news, or failed
/// first (its call dropped) and then not restarted; the two race.
const LEFT: [&str; 2] = ["its node left", "left the cluster"];

fn left(text: &str, node: &str) -> bool {
    text.contains(LEFT[0]) || text.contains(&format!("node {node} {}", LEFT[1]))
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
    assert!(left(&text, "n2"), "{text}");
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

/// A network namespace joined to this one by a veth pair: the host side `10.222.N.1/30`, the
/// namespace side `10.222.N.2/30` (addresses made here, for this test only). Removed on drop.
struct Netns {
    name: String,
    host_if: String,
    net: u32,
}

fn ip(args: &[&str]) -> bool {
    Command::new("ip")
        .args(args)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success())
}

impl Netns {
    /// None where namespaces cannot be made (not root, no `ip`).
    fn new() -> Option<Netns> {
        let pid = std::process::id();
        let n = Netns {
            name: format!("segactl-it-{pid}"),
            host_if: format!("sgh{}", pid % 100_000),
            net: pid % 250,
        };
        let peer = format!("sgn{}", pid % 100_000);
        let (host, inner) = (n.host_addr() + "/30", n.inner_addr() + "/30");
        let ok = ip(&["netns", "add", &n.name])
            && ip(&[
                "link", "add", &n.host_if, "type", "veth", "peer", "name", &peer,
            ])
            && ip(&["link", "set", &peer, "netns", &n.name])
            && ip(&["addr", "add", &host, "dev", &n.host_if])
            && ip(&["link", "set", &n.host_if, "up"])
            && ip(&[
                "netns", "exec", &n.name, "ip", "addr", "add", &inner, "dev", &peer,
            ])
            && ip(&["netns", "exec", &n.name, "ip", "link", "set", &peer, "up"])
            && ip(&["netns", "exec", &n.name, "ip", "link", "set", "lo", "up"]);
        ok.then_some(n)
    }

    fn host_addr(&self) -> String {
        format!("10.222.{}.1", self.net)
    }

    fn inner_addr(&self) -> String {
        format!("10.222.{}.2", self.net)
    }

    /// Cuts the link: no reset, no FIN, the packets just stop.
    fn cut(&self) {
        assert!(
            ip(&["link", "set", &self.host_if, "down"]),
            "ip link set down"
        );
    }
}

impl Drop for Netns {
    fn drop(&mut self) {
        ip(&["link", "del", &self.host_if]);
        ip(&["netns", "del", &self.name]);
    }
}

/// A node in its own network namespace loses its link mid-run (`ip link set down`): nothing is
/// lost, nothing duplicated. No session event says so at once (ractor_cluster's ping has no
/// timeout); the head's env calls to it time out (`--step-timeout-ms`), its workers fail, and
/// what they held is replayed on the other node.
#[test]
fn a_node_whose_link_is_cut_mid_run_loses_nothing_and_duplicates_nothing() {
    let Some(ns) = Netns::new() else {
        eprintln!("skipped: network namespaces cannot be made here (needs root and `ip`)");
        return;
    };
    let listen = format!("{}:0", ns.host_addr());
    let flags = ["--step-timeout-ms", "3000", "--no-screenshots"];
    let mut c = head_on("netns", 4, &listen, &flags);
    let mut near = c.node("near", 2, 40);
    near.wait_line("serving 2 devices");
    let inner = ns.inner_addr();
    let extra = ["--listen", inner.as_str(), "--step-timeout-ms", "3000"];
    let cookie = c.cookie.clone();
    let mut far = c.node_in(Some(&ns.name), "far", 2, 40, &cookie, &extra);
    far.wait_line("serving 2 devices");
    let t0 = Instant::now();
    while !c.episodes().iter().any(|e| e["node"] == "far") {
        assert!(t0.elapsed() < DEADLINE, "far never recorded an episode");
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(
        c.episodes().len() < 20,
        "the run was nearly over before the cut"
    );
    ns.cut();
    let by_node = c.finish(4);
    assert!(by_node["near"] > 0, "{by_node:?}");
    // The step timeout fired on the cut node's calls: as the worker's hang check or as the
    // remote env's own call timeout, whichever of the two 3 s limits came first.
    let text = c.head.text();
    assert!(
        text.contains("hung past 3000 ms") || text.contains("timed out after 3000 ms"),
        "{text}"
    );
}

/// The only node is killed mid-run and started again under the same name: it joins as new
/// slots, the run goes on where it was, and every episode is recorded once.
#[test]
fn a_node_started_again_after_a_kill_resumes_the_run() {
    let mut c = head("again", 3);
    let mut first = c.node("n1", 2, 40);
    first.wait_line("serving 2 devices");
    c.wait_episodes(2);
    first.child.kill().expect("SIGKILL n1");
    c.head.wait_line_any(&LEFT);
    let before = c.episodes().len();
    assert!(before < 18, "the run was over before the kill");
    let mut again = c.node("n1", 2, 40);
    again.wait_line("serving 2 devices");
    let by_node = c.finish(3);
    assert_eq!(by_node["n1"], 18, "{by_node:?}");
    assert!(again.wait().success(), "{}", again.text());
}

/// A CA's PEM files in `dir`: `NAME-ca.pem`, and for each of `members`
/// (`(file stem, subject alt names)`) `STEM.pem` and `STEM.key`, signed by that CA.
fn pki(dir: &Path, name: &str, members: &[(&str, &[&str])]) {
    use rcgen::{
        BasicConstraints, CertificateParams, CertifiedIssuer, DnType, ExtendedKeyUsagePurpose,
        IsCa, KeyPair,
    };
    let mut ca = CertificateParams::new(Vec::<String>::new()).unwrap();
    ca.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    ca.distinguished_name
        .push(DnType::CommonName, format!("segactl test CA {name}"));
    let ca = CertifiedIssuer::self_signed(ca, KeyPair::generate().unwrap()).unwrap();
    std::fs::write(dir.join(format!("{name}-ca.pem")), ca.pem()).unwrap();
    for (stem, sans) in members {
        let key = KeyPair::generate().unwrap();
        let sans: Vec<String> = sans.iter().map(|s| s.to_string()).collect();
        let mut params = CertificateParams::new(sans).unwrap();
        params.extended_key_usages = vec![
            ExtendedKeyUsagePurpose::ServerAuth,
            ExtendedKeyUsagePurpose::ClientAuth,
        ];
        let cert = params.signed_by(&key, &ca).unwrap();
        std::fs::write(dir.join(format!("{stem}.pem")), cert.pem()).unwrap();
        std::fs::write(dir.join(format!("{stem}.key")), key.serialize_pem()).unwrap();
    }
}

/// `--tls-*` flags for the member `stem` of the CA `ca`, whose files are in `dir`.
fn tls_flags(dir: &Path, stem: &str, ca: &str) -> Vec<String> {
    let path = |f: String| dir.join(f).to_str().unwrap().to_string();
    vec![
        "--tls-cert".into(),
        path(format!("{stem}.pem")),
        "--tls-key".into(),
        path(format!("{stem}.key")),
        "--tls-ca".into(),
        path(format!("{ca}-ca.pem")),
    ]
}

/// A head that requires TLS: a plaintext node and a node whose certificate another CA signed
/// are refused, each saying why, and a node with the cluster's certificate plays every episode.
#[test]
fn a_tls_head_refuses_a_plaintext_node_and_serves_a_tls_one() {
    let pki_dir = scratch("cluster", "tls-pki");
    pki(
        &pki_dir,
        "cluster",
        &[("head", &["127.0.0.1", "localhost"]), ("node", &["node"])],
    );
    pki(&pki_dir, "other", &[("stranger", &["stranger"])]);
    let head_tls = tls_flags(&pki_dir, "head", "cluster");
    let mut extra: Vec<&str> = vec!["--no-screenshots"];
    extra.extend(head_tls.iter().map(String::as_str));
    let mut c = head_on("tls", 1, "127.0.0.1:0", &extra);
    c.head.wait_line("cluster: TLS required");

    let mut plain = c.node("plain", 1, 0);
    assert!(!plain.wait().success(), "{}", plain.text());
    assert!(
        plain.text().contains("TLS on one side only"),
        "{}",
        plain.text()
    );
    c.head.wait_line("Error establishing secure socket");

    let cookie = c.cookie.clone();
    let stranger = tls_flags(&pki_dir, "stranger", "other");
    let stranger: Vec<&str> = stranger.iter().map(String::as_str).collect();
    let mut bad = c.node_in(None, "stranger", 1, 0, &cookie, &stranger);
    assert!(!bad.wait().success(), "{}", bad.text());
    assert!(
        bad.text()
            .contains("(TLS handshake): invalid peer certificate"),
        "{}",
        bad.text()
    );
    assert!(c.episodes().is_empty());

    let node_tls = tls_flags(&pki_dir, "node", "cluster");
    let node_tls: Vec<&str> = node_tls.iter().map(String::as_str).collect();
    let mut good = c.node_in(None, "good", 2, 0, &cookie, &node_tls);
    good.wait_line("serving 2 devices");
    let by_node = c.finish(1);
    assert_eq!(by_node.keys().collect::<Vec<_>>(), ["good"]);
    assert!(good.wait().success(), "{}", good.text());
}

/// Steps recorded in the run, over every episode.
fn steps_recorded(c: &Cluster) -> usize {
    c.episodes()
        .iter()
        .map(|e| e["steps"].as_array().map_or(0, Vec::len))
        .sum()
}

/// The number after `prefix` in the first line of `text` holding it.
fn count_after(text: &str, prefix: &str) -> Option<usize> {
    let at = text.find(prefix)? + prefix.len();
    let digits: String = text[at..]
        .chars()
        .take_while(char::is_ascii_digit)
        .collect();
    digits.parse().ok()
}

/// The roles swapped: the head runs the emulators (two local workers) and plays no policy of
/// its own; a node serves the Inference actor (the oracle), and every step's decision comes
/// from it. Every episode is recorded once and succeeds (the oracle's), and the head's count of
/// the node's decisions, the node's own count and the steps recorded agree.
#[test]
fn a_node_serving_inference_decides_for_a_head_with_emulators() {
    let mut c = head_full(
        "infer",
        2,
        "127.0.0.1:0",
        "remote",
        2,
        &["--no-screenshots"],
    );
    let cookie = c.cookie.clone();
    let serve = ["--serve-inference", "--policy", "oracle"];
    let mut gpu = c.node_in(None, "gpu", 0, 0, &cookie, &serve);
    gpu.wait_line("serving 0 devices and inference (oracle)");
    let by_node = c.finish(2);
    assert_eq!(by_node.keys().collect::<Vec<_>>(), ["head"], "{by_node:?}");
    for e in c.episodes() {
        assert_eq!(e["outcome"], "success", "{e}");
    }
    let steps = steps_recorded(&c);
    let head_says = count_after(&c.head.text(), "decisions by node: gpu ");
    assert_eq!(head_says, Some(steps), "{}", c.head.text());
    assert!(gpu.wait().success(), "{}", gpu.text());
    let gpu_says = count_after(&gpu.text(), "the head closed the session (");
    assert_eq!(gpu_says, Some(steps), "{}", gpu.text());
}

/// The node serving inference is SIGKILLed mid-run: the steps it held fail on the head as
/// per-step errors naming it (no hang), their episodes are retried once another node serves
/// inference, and every episode is still recorded once.
#[test]
fn a_node_serving_inference_killed_mid_run_loses_nothing() {
    let flags = ["--no-screenshots", "--step-delay-ms", "40"];
    let mut c = head_full("infer-kill", 3, "127.0.0.1:0", "remote", 2, &flags);
    let cookie = c.cookie.clone();
    let serve = ["--serve-inference", "--policy", "oracle"];
    let mut first = c.node_in(None, "gpu1", 0, 0, &cookie, &serve);
    first.wait_line("serving 0 devices and inference");
    c.wait_episodes(2);
    assert!(c.episodes().len() < 18, "the run was over before the kill");
    first.child.kill().expect("SIGKILL gpu1");
    // The session's end, at warn level; a step in flight then fails naming gpu1, the others
    // wait for another node serving inference.
    c.head.wait_line("cluster: node gpu1");
    let mut second = c.node_in(None, "gpu2", 0, 0, &cookie, &serve);
    second.wait_line("serving 0 devices and inference");
    let by_node = c.finish(3);
    assert_eq!(by_node["head"], 18, "{by_node:?}");
    let text = c.head.text();
    let line = text
        .lines()
        .find(|l| l.contains("decisions by node: "))
        .unwrap_or_else(|| panic!("no decisions line in\n{text}"));
    assert!(line.contains("decisions by node: gpu1 "), "{line}");
    assert!(count_after(line, "gpu2 ").is_some_and(|n| n > 0), "{line}");
    assert!(second.wait().success(), "{}", second.text());
}
