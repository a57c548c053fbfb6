//! `segactl simdevice --adb-keys`: the device asks for AUTH. A host whose key (made by the
//! real `adb keygen`) is listed plays through the adb server and over direct TCP; a server
//! with another key leaves the device `unauthorized`, and `segactl rollout` says so.

use std::path::Path;
use std::process::{Command, Output};

use crate::adb::{recorded, AdbServer, SimDevice};
use crate::common::{scratch, text};

fn rollout(home: &Path, out: &Path, id: &str, extra: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_segactl"))
        .args(["rollout", "--policy", "oracle", "--tasks", "settings.wifi"])
        .args(["--per-template", "1", "--seed", "3"])
        .args(["--out", out.to_str().unwrap(), "--run-id", id])
        .args(["--metrics-addr", "off", "--quiet", "--env", "adb"])
        .args(extra)
        .env("HOME", home)
        .env_remove("SEGA_TEXT_ENCODER")
        .output()
        .expect("running segactl")
}

/// A HOME holding a key pair made by `adb keygen` (None without adb).
fn home_with_key(name: &str) -> Option<std::path::PathBuf> {
    let home = scratch("adb-auth", name);
    std::fs::create_dir_all(home.join(".android")).unwrap();
    let key = home.join(".android/adbkey");
    let o = Command::new("adb")
        .arg("keygen")
        .arg(&key)
        .env("HOME", &home)
        .output()
        .ok()?;
    assert!(o.status.success(), "adb keygen: {}", text(&o));
    Some(home)
}

#[test]
fn a_known_key_connects_and_an_unknown_one_is_refused() {
    let Some(known) = home_with_key("known") else {
        eprintln!("SKIPPED: the `adb` binary is not installed (apt-get install adb); AUTH through the adb server is untested here (the library test covers direct TCP)");
        return;
    };
    let other = home_with_key("other").unwrap();
    let public = std::fs::read_to_string(known.join(".android/adbkey.pub")).unwrap();
    // Our adb key writer is byte-exact with adb's.
    let parsed = sega_actors::emulator::simdevice::auth::parse_key(&public).unwrap();
    let (b64, comment) = public.trim().split_once(' ').unwrap();
    assert_eq!(
        sega_actors::emulator::simdevice::auth::encode_key(&parsed, comment),
        format!("{b64} {comment}")
    );
    let keys = known.join("adb_keys");
    std::fs::write(&keys, &public).unwrap();
    let dev = SimDevice::start(&["--adb-keys", keys.to_str().unwrap()]);

    let server = AdbServer::start_in(Some(&known)).unwrap();
    let o = server.adb(&["connect", &dev.serial]);
    assert!(text(&o).contains("connected to"), "{}", text(&o));
    let o = rollout(
        &known,
        &known,
        "server",
        &["--serial", &dev.serial, "--adb-server", &server.addr()],
    );
    assert!(o.status.success(), "{}", text(&o));
    assert_eq!(recorded(&known.join("server")).len(), 1);
    let o = rollout(
        &known,
        &known,
        "direct",
        &["--serial", &dev.serial, "--adb-server", "direct"],
    );
    assert!(
        o.status.success(),
        "direct TCP with ~/.android/adbkey: {}",
        text(&o)
    );
    assert_eq!(recorded(&known.join("direct")).len(), 1);

    let stranger = AdbServer::start_in(Some(&other)).unwrap();
    let o = stranger.adb(&["connect", &dev.serial]);
    assert!(text(&o).contains("failed to authenticate"), "{}", text(&o));
    let o = stranger.adb(&["devices"]);
    assert!(
        text(&o).contains(&format!("{}\tunauthorized", dev.serial)),
        "{}",
        text(&o)
    );
    let o = rollout(
        &other,
        &other,
        "refused",
        &["--serial", &dev.serial, "--adb-server", &stranger.addr()],
    );
    assert!(!o.status.success());
    let out = text(&o);
    assert!(
        out.contains("unauthorized") && out.contains("--adb-keys"),
        "{out}"
    );
}
