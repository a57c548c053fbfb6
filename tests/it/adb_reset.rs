//! `--adb-reset` end to end: a rollout plays the same task instance twice on one simulated
//! device (group of 2, one worker), so the second episode starts from whatever the reset made
//! of the state the first one left. `snapshot:NAME` goes through the emulator console (saved
//! with the real `adb emu` where adb is installed, else by speaking the console protocol);
//! `clear` through `am force-stop`, `pm clear` and the settings writes.

use std::io::{BufRead, BufReader, Write};
use std::net::TcpStream;
use std::path::Path;
use std::process::{Command, Output};

use crate::adb::{on_device, recorded, AdbServer, SimDevice};
use crate::common::{scratch, text};

const SEED: &str = "5";

/// `segactl rollout` of `tasks`, two replicas each, with `HOME` at `home` (where adb_client
/// reads the console token and its adb key).
pub(crate) fn rollout(home: &Path, out: &Path, id: &str, tasks: &str, extra: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_segactl"))
        .args(["rollout", "--policy", "oracle", "--tasks", tasks])
        .args(["--per-template", "1", "--group-size", "2", "--seed", SEED])
        .args(["--out", out.to_str().unwrap(), "--run-id", id])
        .args(["--metrics-addr", "off", "--quiet"])
        .args(extra)
        .env("HOME", home)
        .env_remove("SEGA_TEXT_ENCODER")
        .output()
        .expect("running segactl")
}

/// Episode id -> the actions it took, as JSON text.
fn actions(run: &Path) -> Vec<(String, Vec<String>)> {
    let text = std::fs::read_to_string(run.join("episodes.jsonl")).unwrap();
    let mut out: Vec<(String, Vec<String>)> = text
        .lines()
        .map(|l| {
            let r: serde_json::Value = serde_json::from_str(l).unwrap();
            let acts = r["steps"]
                .as_array()
                .unwrap()
                .iter()
                .map(|s| s["action"].to_string())
                .collect();
            (r["episode_id"].as_str().unwrap().to_string(), acts)
        })
        .collect();
    out.sort();
    out
}

/// Speaks the emulator console protocol: banner, `auth`, then each command (each must end in
/// `OK`).
fn console(addr: &str, token_file: &Path, cmds: &[&str]) {
    let token = std::fs::read_to_string(token_file).unwrap();
    let mut w = TcpStream::connect(addr).unwrap();
    let mut r = BufReader::new(w.try_clone().unwrap());
    let mut line = String::new();
    for _ in 0..5 {
        r.read_line(&mut line).unwrap();
    }
    for cmd in
        std::iter::once(format!("auth {}", token.trim())).chain(cmds.iter().map(|c| c.to_string()))
    {
        writeln!(w, "{cmd}").unwrap();
        let mut answer = String::new();
        loop {
            let mut l = String::new();
            assert!(r.read_line(&mut l).unwrap() > 0, "console closed on {cmd}");
            answer.push_str(&l);
            if l.trim() == "OK" || l.starts_with("KO:") {
                break;
            }
        }
        assert!(answer.ends_with("OK\r\n"), "{cmd}: {answer}");
    }
}

/// A simulated device serving the emulator console, its token in `home`.
fn console_device(home: &Path) -> (SimDevice, std::path::PathBuf) {
    let token = home.join(".emulator_console_auth_token");
    let dev = SimDevice::start(&[
        "--seed",
        SEED,
        "--console",
        "--console-token-file",
        token.to_str().unwrap(),
    ]);
    (dev, token)
}

/// The device boots the first task of the suite for its seed: settings.wifi, so a snapshot
/// taken at boot holds the initial state of `--tasks settings.wifi --seed SEED`'s instance.
fn boots_settings_wifi() {
    let first = sega_actors::emulator::sim::tasks::suite(SEED.parse().unwrap(), 1, &[]);
    assert_eq!(first[0].template, "settings.wifi");
}

/// Both replicas succeed, with the SimWorld run's screenshots: the second started from the
/// restored state, not from the one the first left.
fn same_as_simworld(dir: &Path, home: &Path, adb: &[&str]) {
    let o = rollout(home, dir, "sim", "settings.wifi", &["--workers", "1"]);
    assert!(o.status.success(), "{}", text(&o));
    let o = rollout(home, dir, "adb", "settings.wifi", adb);
    assert!(o.status.success(), "{}", text(&o));
    let (sim, adb) = (recorded(&dir.join("sim")), recorded(&dir.join("adb")));
    assert_eq!(adb.len(), 2, "{}", text(&o));
    assert_eq!(
        sim.keys().collect::<Vec<_>>(),
        adb.keys().collect::<Vec<_>>()
    );
    for (id, (outcome, shots)) in &sim {
        let (a_outcome, a_shots) = &adb[id];
        assert_eq!(
            (outcome.as_str(), a_outcome.as_str()),
            ("success", "success"),
            "{id}"
        );
        assert_eq!(a_shots.len(), shots.len(), "{id}: steps");
        assert!(a_shots == shots, "{id}: screenshots differ from SimWorld's");
    }
}

#[test]
fn snapshot_reset_over_direct_tcp_loads_the_console_snapshot() {
    boots_settings_wifi();
    let home = scratch("adb-reset", "snap-direct");
    let (dev, token) = console_device(&home);
    let addr = dev.console.clone().expect("the console address is printed");
    console(&addr, &token, &["avd snapshot save clean"]);
    same_as_simworld(
        &home,
        &home,
        &[
            &on_device(&dev.serial, "direct")[..],
            &["--adb-reset", "snapshot:clean"],
        ]
        .concat(),
    );
    // A snapshot the emulator does not have fails the reset, saying which.
    let o = rollout(
        &home,
        &home,
        "missing",
        "settings.wifi",
        &[
            &on_device(&dev.serial, "direct")[..],
            &["--adb-reset", "snapshot:nope"],
        ]
        .concat(),
    );
    assert!(
        text(&o).contains("snapshot 'nope' does not exist"),
        "{}",
        text(&o)
    );
}

#[test]
fn snapshot_reset_through_the_adb_server_with_adb_emu() {
    let Some(server) = AdbServer::start() else {
        return;
    };
    boots_settings_wifi();
    let home = scratch("adb-reset", "snap-server");
    let (dev, _token) = console_device(&home);
    let port = dev.console.as_deref().unwrap().rsplit(':').next().unwrap();
    // The real adb client finds an emulator's console from its serial and authenticates with
    // ~/.emulator_console_auth_token, as it does for `adb emu` on an emulator.
    let o = Command::new("adb")
        .args([
            "-s",
            &format!("emulator-{port}"),
            "emu",
            "avd",
            "snapshot",
            "save",
            "clean",
        ])
        .env("HOME", &home)
        .output()
        .unwrap();
    assert!(o.status.success(), "adb emu: {}", text(&o));
    let o = server.adb(&["connect", &dev.serial]);
    assert!(text(&o).contains("connected to"), "{}", text(&o));
    same_as_simworld(
        &home,
        &home,
        &[
            &on_device(&dev.serial, &server.addr())[..],
            &["--adb-reset", "snapshot:clean"],
        ]
        .concat(),
    );
}

/// `clear` on both transports: both replicas succeed and take the same actions (the second
/// found the settings the first changed put back).
#[test]
fn clear_reset_restores_what_the_first_episode_changed() {
    let home = scratch("adb-reset", "clear");
    let dev = SimDevice::start(&["--realism", "none"]);
    let server = AdbServer::start();
    let mut transports = vec![("direct", "direct".to_string())];
    if let Some(s) = &server {
        let o = s.adb(&["connect", &dev.serial]);
        assert!(text(&o).contains("connected to"), "{}", text(&o));
        transports.push(("server", s.addr()));
    }
    let tasks = "settings.wifi,settings.brightness,files.delete";
    for (name, via) in transports {
        let o = rollout(
            &home,
            &home,
            name,
            tasks,
            &[
                &on_device(&dev.serial, &via)[..],
                &["--realism", "none", "--adb-reset", "clear"],
            ]
            .concat(),
        );
        let out = text(&o);
        assert!(o.status.success(), "{name}: {out}");
        assert!(
            out.contains("files.delete (its initial state holds files"),
            "{name}: files.delete is reported unsupported under clear: {out}"
        );
        let recs = recorded(&home.join(name));
        assert_eq!(recs.len(), 4, "{name}: {out}");
        assert!(recs.values().all(|(o, _)| o == "success"), "{name}: {out}");
        let acts = actions(&home.join(name));
        for pair in acts.chunks(2) {
            assert_eq!(
                pair[0].1, pair[1].1,
                "{name}: {} and {} acted differently",
                pair[0].0, pair[1].0
            );
        }
    }
}

#[test]
fn adb_reset_flag_is_checked() {
    let home = scratch("adb-reset", "flag");
    let o = rollout(
        &home,
        &home,
        "bad",
        "settings.wifi",
        &[
            "--env",
            "adb",
            "--serial",
            "127.0.0.1:7",
            "--adb-reset",
            "wipe",
        ],
    );
    assert!(!o.status.success());
    assert!(
        text(&o).contains("--adb-reset: \"wipe\" is not a reset mode"),
        "{}",
        text(&o)
    );
}
