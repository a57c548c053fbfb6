//! `segactl rollout --env adb` against `segactl simdevice`: through a real adb server (skipped,
//! saying so, when the `adb` binary is absent) and through adb_client's direct TCP transport;
//! the same instances succeed as on SimWorld and the recorded screenshots are identical; a
//! device dropped mid-episode costs a worker restart and nothing recorded twice.

use crate::common::{scratch, segactl, text};
use std::collections::BTreeMap;
use std::io::{BufRead, BufReader};
use std::net::TcpListener;
use std::path::Path;
use std::process::{Child, Command, Output, Stdio};

const TASKS: &str = "settings.wifi,settings.brightness,files.delete";

/// A `segactl simdevice` child process, killed on drop.
pub(crate) struct SimDevice {
    child: Child,
    pub(crate) serial: String,
    /// The emulator console's address, when started with `--console`.
    pub(crate) console: Option<String>,
}

impl SimDevice {
    pub(crate) fn start(extra: &[&str]) -> SimDevice {
        let mut child = Command::new(env!("CARGO_BIN_EXE_segactl"))
            .args(["simdevice", "--listen", "127.0.0.1:0"])
            .args(extra)
            .stdout(Stdio::piped())
            .spawn()
            .expect("starting segactl simdevice");
        let mut line = String::new();
        BufReader::new(child.stdout.take().unwrap())
            .read_line(&mut line)
            .unwrap();
        let serial = line
            .split_whitespace()
            .nth(3)
            .unwrap_or_else(|| panic!("unexpected first line {line:?}"))
            .to_string();
        let console = line
            .split_once("emulator console on ")
            .map(|(_, c)| c.trim().to_string());
        SimDevice {
            child,
            serial,
            console,
        }
    }
}

impl Drop for SimDevice {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// An adb server of our own on a free port, killed on drop; `None` when `adb` is missing.
pub(crate) struct AdbServer {
    port: u16,
    /// The server's HOME (where it keeps its key, ~/.android/adbkey), if not the test's.
    home: Option<std::path::PathBuf>,
}

impl AdbServer {
    pub(crate) fn start() -> Option<AdbServer> {
        AdbServer::start_in(None)
    }

    /// A server whose HOME (and so whose adb key) is `home`.
    pub(crate) fn start_in(home: Option<&Path>) -> Option<AdbServer> {
        if Command::new("adb").arg("version").output().is_err() {
            eprintln!("SKIPPED: the `adb` binary is not installed (apt-get install adb); the adb-server path is untested here");
            return None;
        }
        let port = TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let s = AdbServer {
            port,
            home: home.map(Path::to_path_buf),
        };
        let o = s.adb(&["start-server"]);
        assert!(o.status.success(), "adb start-server: {}", text(&o));
        Some(s)
    }

    pub(crate) fn adb(&self, args: &[&str]) -> Output {
        let mut c = Command::new("adb");
        c.args(["-P", &self.port.to_string()]).args(args);
        if let Some(h) = &self.home {
            c.env("HOME", h);
        }
        c.output().expect("running adb")
    }

    pub(crate) fn port(&self) -> u16 {
        self.port
    }

    pub(crate) fn addr(&self) -> String {
        format!("127.0.0.1:{}", self.port)
    }
}

impl Drop for AdbServer {
    fn drop(&mut self) {
        let _ = self.adb(&["kill-server"]);
    }
}

/// The flags that put a rollout on a device: `via` is an adb server's address or `direct`.
pub(crate) fn on_device<'a>(serial: &'a str, via: &'a str) -> [&'a str; 6] {
    ["--env", "adb", "--serial", serial, "--adb-server", via]
}

fn rollout(out: &Path, id: &str, extra: &[&str]) -> Output {
    let mut args = vec![
        "rollout",
        "--policy",
        "oracle",
        "--tasks",
        TASKS,
        "--per-template",
        "2",
        "--seed",
        "5",
        "--out",
        out.to_str().unwrap(),
        "--run-id",
        id,
        "--metrics-addr",
        "off",
        "--quiet",
    ];
    args.extend_from_slice(extra);
    segactl(&args)
}

/// Episode id -> (outcome, screenshot bytes per step).
pub(crate) fn recorded(run: &Path) -> BTreeMap<String, (String, Vec<Vec<u8>>)> {
    let text = std::fs::read_to_string(run.join("episodes.jsonl")).unwrap();
    let mut out = BTreeMap::new();
    for line in text.lines() {
        let r: serde_json::Value = serde_json::from_str(line).unwrap();
        let id = r["episode_id"].as_str().unwrap().to_string();
        let shots = r["steps"]
            .as_array()
            .unwrap()
            .iter()
            .map(|s| std::fs::read(run.join(s["screenshot"].as_str().unwrap())).unwrap())
            .collect();
        let prev = out.insert(
            id.clone(),
            (r["outcome"].as_str().unwrap().to_string(), shots),
        );
        assert!(prev.is_none(), "episode {id} recorded twice");
    }
    out
}

/// Runs the same suite on SimWorld and over adb; asserts identical outcomes and screenshots.
fn same_as_simworld(dir: &Path, adb_args: &[&str]) -> String {
    let o = rollout(dir, "sim", &["--workers", "2"]);
    assert!(o.status.success(), "{}", text(&o));
    let o = rollout(dir, "adb", adb_args);
    assert!(o.status.success(), "{}", text(&o));
    let (sim, adb) = (recorded(&dir.join("sim")), recorded(&dir.join("adb")));
    // The prefixes match settings.wifi, settings.brightness, files.delete, files.delete_all_ext
    // and files.delete_many: 5 templates x 2 instances.
    assert_eq!(sim.len(), 10);
    assert_eq!(
        sim.keys().collect::<Vec<_>>(),
        adb.keys().collect::<Vec<_>>(),
        "the same episodes"
    );
    for (id, (outcome, shots)) in &sim {
        let (a_outcome, a_shots) = &adb[id];
        assert_eq!(outcome, "success", "{id} on SimWorld");
        assert_eq!(a_outcome, outcome, "{id}: outcome over adb");
        assert_eq!(a_shots.len(), shots.len(), "{id}: steps");
        for (i, (a, s)) in a_shots.iter().zip(shots).enumerate() {
            assert!(a == s, "{id}: screenshot {i} differs");
        }
    }
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("adb/manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest["env"], "adb");
    text(&o)
}

#[test]
fn rollout_through_the_adb_server_matches_simworld() {
    let Some(server) = AdbServer::start() else {
        return;
    };
    let dev = SimDevice::start(&[]);
    let o = server.adb(&["connect", &dev.serial]);
    assert!(
        text(&o).contains("connected to"),
        "adb connect: {}",
        text(&o)
    );
    let o = server.adb(&[
        "-s",
        &dev.serial,
        "shell",
        "getprop",
        "ro.product.manufacturer",
    ]);
    assert_eq!(
        String::from_utf8_lossy(&o.stdout).trim(),
        "SimWorld",
        "{}",
        text(&o)
    );
    let o = server.adb(&["-s", &dev.serial, "exec-out", "screencap", "-p"]);
    assert!(
        o.stdout.starts_with(b"\x89PNG"),
        "adb exec-out screencap -p: {}",
        text(&o)
    );
    let dir = scratch("adb", "server");
    same_as_simworld(
        &dir,
        &[
            "--env",
            "adb",
            "--serial",
            &dev.serial,
            "--adb-server",
            &server.addr(),
        ],
    );
}

#[test]
fn rollout_over_direct_tcp_matches_simworld() {
    let dev = SimDevice::start(&[]);
    let dir = scratch("adb", "direct");
    same_as_simworld(
        &dir,
        &[
            "--env",
            "adb",
            "--serial",
            &dev.serial,
            "--adb-server",
            "direct",
        ],
    );
}

#[test]
fn a_device_dropped_mid_episode_restarts_the_worker_and_records_nothing_twice() {
    let dev = SimDevice::start(&["--drop-after", "4", "--outage-ms", "1500"]);
    let dir = scratch("adb", "drop");
    let o = rollout(
        &dir,
        "drop",
        &[
            "--env",
            "adb",
            "--serial",
            &dev.serial,
            "--adb-server",
            "direct",
        ],
    );
    let out = text(&o);
    assert!(o.status.success(), "{out}");
    assert!(
        out.contains("restarts: ") && !out.contains(" 0 restarts"),
        "no restart: {out}"
    );
    let recs = recorded(&dir.join("drop"));
    assert_eq!(recs.len(), 10, "{out}");
    assert!(recs.values().all(|(o, _)| o == "success"), "{out}");
}

#[test]
fn unsupported_tasks_are_reported_not_faked() {
    let dev = SimDevice::start(&[]);
    let dir = scratch("adb", "unsupported");
    let o = segactl(&[
        "rollout",
        "--policy",
        "oracle",
        "--env",
        "adb",
        "--serial",
        &dev.serial,
        "--adb-server",
        "direct",
        "--tasks",
        "contacts.add",
        "--out",
        dir.to_str().unwrap(),
        "--metrics-addr",
        "off",
        "--quiet",
    ]);
    assert!(!o.status.success());
    assert!(
        text(&o).contains("none of the selected tasks is supported on adb"),
        "{}",
        text(&o)
    );
    let o = segactl(&[
        "rollout",
        "--policy",
        "oracle",
        "--env",
        "adb",
        "--serial",
        &dev.serial,
        "--adb-server",
        "direct",
        "--tasks",
        "settings.wifi,contacts.add",
        "--per-template",
        "1",
        "--out",
        dir.to_str().unwrap(),
        "--run-id",
        "mixed",
        "--metrics-addr",
        "off",
        "--quiet",
    ]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(
        text(&o).contains("unsupported on adb") && text(&o).contains("contacts.add"),
        "{}",
        text(&o)
    );
    assert_eq!(recorded(&dir.join("mixed")).len(), 1);
}

#[test]
fn simdevice_and_adb_flags_are_checked() {
    let o = segactl(&["simdevice", "--listen", "127.0.0.1:5555"]);
    assert!(!o.status.success());
    assert!(text(&o).contains("5555–5585"), "{}", text(&o));
    let o = segactl(&[
        "rollout",
        "--policy",
        "oracle",
        "--env",
        "adb",
        "--metrics-addr",
        "off",
        "--quiet",
    ]);
    assert!(!o.status.success());
    assert!(
        text(&o).contains("--env adb needs --serial"),
        "{}",
        text(&o)
    );
    let o = segactl(&[
        "rollout",
        "--policy",
        "oracle",
        "--env",
        "adb",
        "--serial",
        "emulator-5554",
        "--adb-server",
        "nowhere",
        "--metrics-addr",
        "off",
        "--quiet",
    ]);
    assert!(
        text(&o).contains("--adb-server \"nowhere\""),
        "{}",
        text(&o)
    );
}

/// `--chaos` over adb: the seeded faults (panics, hangs past the step timeout, env errors)
/// strike around the device as around SimWorld; the workers are restarted, the episodes
/// retried, and every episode is recorded exactly once.
#[test]
fn chaos_over_adb_restarts_workers_and_records_each_episode_once() {
    let dev = SimDevice::start(&[]);
    let dir = scratch("adb", "chaos");
    let o = rollout(
        &dir,
        "chaos",
        &[
            &on_device(&dev.serial, "direct")[..],
            &[
                "--chaos",
                "panic=0.2,hang=0.1,error=0.2,seed=11",
                "--step-timeout-ms",
                "4000",
                "--chaos-hang-ms",
                "6000",
            ],
        ]
        .concat(),
    );
    let out = text(&o);
    assert!(o.status.success(), "{out}");
    assert!(
        out.contains("restarts: ") && !out.contains(" 0 restarts"),
        "no fault struck: {out}"
    );
    // recorded() fails on an episode recorded twice.
    let recs = recorded(&dir.join("chaos"));
    assert_eq!(recs.len(), 10, "{out}");
    let ok = recs.values().filter(|(o, _)| o == "success").count();
    assert!(ok >= 8, "retried episodes succeed: {ok}/10\n{out}");
}
