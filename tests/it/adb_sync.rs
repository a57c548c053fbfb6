//! Debian's `adb` against `segactl simdevice`'s sync service: `adb push` and `adb pull` (files
//! and directories, STA2/LST2 as adb 29 asks for them, since the device advertises `stat_v2`),
//! the UI dump pulled after `uiautomator dump`, the phone's refusals with adbd's messages, and
//! a service the device does not have refused at once.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use crate::adb::{AdbServer, SimDevice};
use crate::common::{scratch, text};

/// A device connected through a fresh adb server (None without adb).
fn connected() -> Option<(AdbServer, SimDevice)> {
    let server = AdbServer::start()?;
    let dev = SimDevice::start(&[]);
    let o = server.adb(&["connect", &dev.serial]);
    assert!(text(&o).contains("connected to"), "{}", text(&o));
    let o = server.adb(&["-s", &dev.serial, "wait-for-device"]);
    assert!(o.status.success(), "{}", text(&o));
    Some((server, dev))
}

fn adb_s(server: &AdbServer, dev: &SimDevice, args: &[&str]) -> (bool, String) {
    let mut all = vec!["-s", dev.serial.as_str()];
    all.extend_from_slice(args);
    let o = server.adb(&all);
    (o.status.success(), text(&o))
}

fn path(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn adb_push_and_pull_round_trip_through_the_files_app() {
    let Some((server, dev)) = connected() else {
        return;
    };
    let dir = scratch("adb-sync", "push-pull");
    // 300 KB: more than one DATA chunk (64 KiB) and more than one WRTE (256 KiB).
    let data: Vec<u8> = (0..300_000u32).map(|i| (i * 7 % 251) as u8).collect();
    let local = dir.join("holiday.jpg");
    std::fs::write(&local, &data).unwrap();

    let (ok, out) = adb_s(&server, &dev, &["push", path(&local), "/sdcard/Pictures/"]);
    assert!(ok && out.contains("1 file pushed"), "{out}");
    // The phone's own view (what the Files app lists, and what the adb probe reads).
    let (_, ls) = adb_s(&server, &dev, &["shell", "ls", "-l", "/sdcard/Pictures"]);
    assert!(
        ls.lines()
            .any(|l| l.contains(" 300032 ") && l.ends_with(" holiday.jpg")),
        "{ls}"
    );
    let back = dir.join("back.jpg");
    let (ok, out) = adb_s(
        &server,
        &dev,
        &["pull", "/sdcard/Pictures/holiday.jpg", path(&back)],
    );
    assert!(ok, "{out}");
    assert_eq!(std::fs::read(&back).unwrap(), data);

    // A directory pull lists it (LIST) and fetches every file in it.
    let (ok, out) = adb_s(&server, &dev, &["pull", "/sdcard/Pictures", path(&dir)]);
    assert!(ok, "{out}");
    assert_eq!(
        std::fs::read(dir.join("Pictures/holiday.jpg")).unwrap(),
        data
    );

    // adb's temporary directory keeps modes and takes new subdirectories.
    let (ok, out) = adb_s(
        &server,
        &dev,
        &["push", path(&local), "/data/local/tmp/a/b/x"],
    );
    assert!(ok, "{out}");
    let (ok, out) = adb_s(
        &server,
        &dev,
        &["pull", "/data/local/tmp/a/b/x", path(&back)],
    );
    assert!(ok, "{out}");
    assert_eq!(std::fs::read(&back).unwrap(), data);
}

#[test]
fn the_ui_dump_pulls_and_the_phone_refuses_what_a_phone_refuses() {
    let Some((server, dev)) = connected() else {
        return;
    };
    let dir = scratch("adb-sync", "refusals");
    let (ok, out) = adb_s(&server, &dev, &["shell", "uiautomator", "dump"]);
    assert!(ok && out.contains("/sdcard/window_dump.xml"), "{out}");
    let xml = dir.join("window_dump.xml");
    let (ok, out) = adb_s(
        &server,
        &dev,
        &["pull", "/sdcard/window_dump.xml", path(&xml)],
    );
    assert!(ok, "{out}");
    let body = std::fs::read_to_string(&xml).unwrap();
    assert!(
        body.starts_with("<?xml") && body.contains("<node "),
        "{body}"
    );

    let local = dir.join("evil");
    std::fs::write(&local, b"#!/system/bin/sh\nreboot\n").unwrap();
    for (target, why) in [
        ("/system/bin/evil", "Read-only file system"),
        ("/sdcard/../system/evil", "Read-only file system"),
        (
            "/data/local/tmp/../../../vendor/evil",
            "Read-only file system",
        ),
        ("/data/system/evil", "Permission denied"),
    ] {
        let (ok, out) = adb_s(&server, &dev, &["push", path(&local), target]);
        assert!(!ok, "{target}: {out}");
        assert!(
            out.contains(&format!("couldn't create file: {why}")),
            "{target}: {out}"
        );
    }
    let (ok, out) = adb_s(&server, &dev, &["pull", "/system/bin/evil", path(&dir)]);
    assert!(
        !ok && (out.contains("No such file or directory") || out.contains("does not exist")),
        "{out}"
    );
    let (ok, out) = adb_s(
        &server,
        &dev,
        &["pull", "/data/system/packages.xml", path(&dir)],
    );
    assert!(!ok, "{out}");
    // The device is still fine after the refusals.
    let (ok, out) = adb_s(&server, &dev, &["shell", "echo", "still here"]);
    assert!(ok && out.contains("still here"), "{out}");
}

/// `adb root` opens `root:`, which this device does not serve: it must be told at once (a
/// device that leaves the OPEN unanswered keeps adb waiting for its full timeout).
#[test]
fn a_service_the_device_lacks_is_refused_at_once() {
    let Some((server, dev)) = connected() else {
        return;
    };
    let mut child = Command::new("adb")
        .args(["-P", &server.port().to_string(), "-s", &dev.serial, "root"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(10);
    let status = loop {
        if let Some(st) = child.try_wait().unwrap() {
            break st;
        }
        assert!(
            Instant::now() < deadline,
            "adb root still waiting after 10 s"
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    let o = child.wait_with_output().unwrap();
    assert!(!status.success(), "{}", text(&o));
    // The refusal leaves the connection usable.
    let (ok, out) = adb_s(&server, &dev, &["shell", "echo", "ok"]);
    assert!(ok && out.contains("ok"), "{out}");
}
