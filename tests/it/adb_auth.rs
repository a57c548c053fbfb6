//! `segactl simdevice --adb-keys`: the device asks for AUTH. A host whose key (made by the
//! real `adb keygen`) is listed plays through the adb server and over direct TCP; a server
//! with another key leaves the device `unauthorized`, and `segactl rollout` says so.

use std::path::Path;
use std::process::{Command, Output};

use crate::adb::{on_device, recorded, AdbServer, SimDevice};
use crate::common::{scratch, text};

/// Two episodes of settings.wifi on the device, with `HOME` at `home` (its ~/.android/adbkey
/// signs direct TCP connections).
fn rollout(home: &Path, id: &str, extra: &[&str]) -> Output {
    crate::adb_reset::rollout(home, home, id, "settings.wifi", extra)
}

/// A HOME holding a key pair made by `adb keygen` (None without adb).
pub(crate) fn home_with_key(name: &str) -> Option<std::path::PathBuf> {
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
    let o = rollout(&known, "server", &on_device(&dev.serial, &server.addr()));
    assert!(o.status.success(), "{}", text(&o));
    assert_eq!(recorded(&known.join("server")).len(), 2);
    let o = rollout(&known, "direct", &on_device(&dev.serial, "direct"));
    assert!(
        o.status.success(),
        "direct TCP with ~/.android/adbkey: {}",
        text(&o)
    );
    assert_eq!(recorded(&known.join("direct")).len(), 2);

    let stranger = AdbServer::start_in(Some(&other)).unwrap();
    let o = stranger.adb(&["connect", &dev.serial]);
    assert!(text(&o).contains("failed to authenticate"), "{}", text(&o));
    let o = stranger.adb(&["devices"]);
    assert!(
        text(&o).contains(&format!("{}\tunauthorized", dev.serial)),
        "{}",
        text(&o)
    );
    let o = rollout(&other, "refused", &on_device(&dev.serial, &stranger.addr()));
    assert!(!o.status.success());
    let out = text(&o);
    assert!(
        out.contains("unauthorized") && out.contains("--adb-keys"),
        "{out}"
    );
}
