//! `segactl bench cluster`: one head and N nodes (separate processes on loopback) against one
//! process with the same total workers, both with the same simulated device latency: the
//! throughput ratio (steps/s, cluster over one process) and the bytes per step on the wire.
//! Each round runs the one-process side, then the cluster, so the machine's drift falls on
//! both alike.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::Duration;

use anyhow::Context;
use clap::Args;

#[derive(Debug, Args)]
pub struct BenchClusterArgs {
    /// Workers in all: the one process runs them all, the nodes share them evenly.
    #[arg(long, default_value_t = 4)]
    pub workers: usize,
    #[arg(long, default_value_t = 2)]
    pub nodes: usize,
    /// Simulated device latency per step, ms.
    #[arg(long, default_value_t = 200)]
    pub step_delay_ms: u64,
    /// Task templates played (prefixes, comma-separated).
    #[arg(long, default_value = "contacts.,settings.")]
    pub tasks: String,
    /// Instances per template.
    #[arg(long, default_value_t = 2)]
    pub per_template: u32,
    #[arg(long, default_value_t = 1)]
    pub rounds: u32,
    /// Where the runs are written (removed first).
    #[arg(long, default_value = "runs/bench-cluster")]
    pub out: PathBuf,
}

/// One side's run: seconds of its session, steps, and the wire's bytes (cluster only).
#[derive(Debug, Default)]
struct Side {
    secs: f64,
    steps: u64,
    wire_bytes: u64,
    calls: u64,
    /// CPU seconds the process used (user + system): the head's cost, for the cluster side.
    cpu_secs: f64,
}

fn rollout_args(a: &BenchClusterArgs, out: &Path, run: &str) -> Vec<String> {
    let mut v: Vec<String> = [
        "rollout",
        "--policy",
        "oracle",
        "--metrics-addr",
        "off",
        "--quiet",
        "--tasks",
        &a.tasks,
        "--run-id",
        run,
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    v.extend(["--per-template".into(), a.per_template.to_string()]);
    v.extend(["--out".into(), out.display().to_string()]);
    v
}

/// Spawns `segactl` with its stdout and stderr lines sent to one channel.
fn spawn(args: &[String]) -> anyhow::Result<(Child, mpsc::Receiver<String>)> {
    let exe = std::env::current_exe().context("finding the segactl binary")?;
    let mut child = Command::new(exe)
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .context("spawning segactl")?;
    let (tx, rx) = mpsc::channel();
    let out = child.stdout.take().context("piped stdout")?;
    let err = child.stderr.take().context("piped stderr")?;
    for pipe in [
        Box::new(out) as Box<dyn std::io::Read + Send>,
        Box::new(err),
    ] {
        let tx = tx.clone();
        std::thread::spawn(move || {
            for line in BufReader::new(pipe).lines().map_while(Result::ok) {
                let _ = tx.send(line);
            }
        });
    }
    Ok((child, rx))
}

/// Reads lines until the child ends, filling `side` from the summary and the wire line.
fn collect(mut child: Child, rx: &mpsc::Receiver<String>, side: &mut Side) -> anyhow::Result<()> {
    let mut text = String::new();
    for line in rx.iter() {
        let words: Vec<&str> = line.split_whitespace().collect();
        if line.contains("episodes recorded,") {
            side.steps = words.get(3).and_then(|w| w.parse().ok()).unwrap_or(0);
            side.secs = words.get(7).and_then(|w| w.parse().ok()).unwrap_or(0.0);
        }
        if line.starts_with("cluster: ") && line.contains("env calls") {
            side.calls = words.get(1).and_then(|w| w.parse().ok()).unwrap_or(0);
            let to: u64 = words.get(4).and_then(|w| w.parse().ok()).unwrap_or(0);
            let from: u64 = words.get(8).and_then(|w| w.parse().ok()).unwrap_or(0);
            side.wire_bytes = to + from;
        }
        text.push_str(&line);
        text.push('\n');
    }
    let (ok, cpu) = wait_with_cpu(&mut child)?;
    side.cpu_secs = cpu;
    anyhow::ensure!(ok && side.steps > 0, "a run failed:\n{text}");
    Ok(())
}

/// Waits for `child` and returns whether it succeeded and the CPU seconds it used.
fn wait_with_cpu(child: &mut Child) -> anyhow::Result<(bool, f64)> {
    let pid = child.id() as libc::pid_t;
    let mut status = 0;
    // SAFETY: rusage is plain data that wait4 fills; the pid is our own child's, not yet
    // waited for.
    let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
    let r = unsafe { libc::wait4(pid, &mut status, 0, &mut usage) };
    anyhow::ensure!(r == pid, "wait4: {}", std::io::Error::last_os_error());
    let secs = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
    let ok = libc::WIFEXITED(status) && libc::WEXITSTATUS(status) == 0;
    Ok((ok, secs(usage.ru_utime) + secs(usage.ru_stime)))
}

fn single(a: &BenchClusterArgs, round: u32) -> anyhow::Result<Side> {
    let mut args = rollout_args(a, &a.out, &format!("single-{round}"));
    args.extend(["--workers".into(), a.workers.to_string()]);
    args.extend(["--step-delay-ms".into(), a.step_delay_ms.to_string()]);
    let (child, rx) = spawn(&args)?;
    let mut side = Side::default();
    collect(child, &rx, &mut side)?;
    Ok(side)
}

fn cluster(a: &BenchClusterArgs, round: u32, cookie: &Path) -> anyhow::Result<Side> {
    let mut args = rollout_args(a, &a.out, &format!("cluster-{round}"));
    args.extend(["--workers".into(), "0".into()]);
    args.extend(["--listen-nodes".into(), "127.0.0.1:0".into()]);
    args.extend(["--cookie-file".into(), cookie.display().to_string()]);
    let (head, rx) = spawn(&args)?;
    let addr = loop {
        let line = rx
            .recv_timeout(Duration::from_secs(120))
            .context("the head never said where it listens")?;
        if let Some(addr) = line.strip_prefix("cluster: listening for nodes on ") {
            break addr.to_string();
        }
    };
    let per_node = a.workers.div_ceil(a.nodes.max(1));
    let mut nodes = Vec::new();
    for n in 0..a.nodes {
        let name = format!("bench-{n}");
        let args: Vec<String> = [
            "node",
            "--join",
            &addr,
            "--cookie-file",
            &cookie.display().to_string(),
            "--name",
            &name,
            "--workers",
            &per_node.to_string(),
            "--step-delay-ms",
            &a.step_delay_ms.to_string(),
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        nodes.push(spawn(&args)?);
    }
    let mut side = Side::default();
    collect(head, &rx, &mut side)?;
    for (mut child, _) in nodes {
        let _ = child.wait();
    }
    Ok(side)
}

pub fn run(a: BenchClusterArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        a.nodes >= 1 && a.workers >= a.nodes,
        "need workers >= nodes >= 1"
    );
    let _ = std::fs::remove_dir_all(&a.out);
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let cookie = a.out.join("cookie");
    std::fs::write(&cookie, format!("bench-{}\n", std::process::id()))
        .context("writing the bench cookie")?;
    outln!(
        "{} workers, {} nodes, {} ms per step; steps/s one process vs head + nodes",
        a.workers,
        a.nodes,
        a.step_delay_ms
    )?;
    outln!(
        "{:>5} {:>11} {:>11} {:>6} {:>11} {:>10} {:>14} {:>15}",
        "round",
        "one step/s",
        "cl. step/s",
        "ratio",
        "wire B/step",
        "B/env call",
        "one CPU ms/st",
        "head CPU ms/st"
    )?;
    for round in 0..a.rounds {
        let s = single(&a, round)?;
        let c = cluster(&a, round, &cookie)?;
        let (rs, rc) = (s.steps as f64 / s.secs, c.steps as f64 / c.secs);
        outln!(
            "{round:>5} {rs:>11.2} {rc:>11.2} {:>6.3} {:>11.0} {:>10.0} {:>14.2} {:>15.2}",
            rc / rs,
            c.wire_bytes as f64 / c.steps.max(1) as f64,
            c.wire_bytes as f64 / c.calls.max(1) as f64,
            1e3 * s.cpu_secs / s.steps as f64,
            1e3 * c.cpu_secs / c.steps as f64
        )?;
    }
    Ok(())
}
