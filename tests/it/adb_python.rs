//! `segactl simdevice` driven by adb clients from PyPI, which this project did not write:
//! adbutils through a real adb server and adb-shell straight to the device's TCP port, both
//! signing AUTH with a key `adb keygen` made (tests/clients/adb_clients.py). They take
//! screenshots, dump the hierarchy, run shell commands, push and pull, read the current app
//! and the window size. `SEGA_ADB_PYTHON` names a Python with `adbutils` and `adb-shell`
//! installed (.ci/run makes a venv); without it, or without `adb`, the test says SKIPPED.

use std::process::Command;

use crate::adb::{AdbServer, SimDevice};
use crate::adb_auth::home_with_key;
use crate::common::{scratch, text};

/// The Python that has the clients, or why there is none.
fn python() -> Result<String, String> {
    let py = std::env::var("SEGA_ADB_PYTHON")
        .map_err(|_| "SEGA_ADB_PYTHON is not set (a Python with `pip install adbutils adb-shell`; .ci/run makes one)".to_string())?;
    let o = Command::new(&py)
        .args(["-c", "import adbutils, adb_shell"])
        .output()
        .map_err(|e| format!("SEGA_ADB_PYTHON={py} does not run: {e}"))?;
    if !o.status.success() {
        return Err(format!(
            "SEGA_ADB_PYTHON={py} lacks adbutils or adb-shell: {}",
            text(&o).trim()
        ));
    }
    Ok(py)
}

#[test]
fn adbutils_and_adb_shell_drive_the_simulated_device() {
    let py = match python() {
        Ok(py) => py,
        Err(why) => {
            eprintln!("SKIPPED: {why}; the PyPI adb clients are untested here");
            return;
        }
    };
    let Some(home) = home_with_key("python") else {
        eprintln!("SKIPPED: the `adb` binary is not installed (apt-get install adb); adbutils needs an adb server");
        return;
    };
    let keys = home.join("adb_keys");
    std::fs::copy(home.join(".android/adbkey.pub"), &keys).unwrap();
    let dev = SimDevice::start(&[
        "--adb-keys",
        keys.to_str().unwrap(),
        "--width",
        "540",
        "--height",
        "1200",
    ]);
    let server = AdbServer::start_in(Some(&home)).unwrap();
    let work = scratch("adb-python", "work");
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/clients/adb_clients.py");
    let o = Command::new(&py)
        .arg(script)
        .args(["--server-port", &server.port().to_string()])
        .args(["--serial", &dev.serial])
        .args(["--adbkey", home.join(".android/adbkey").to_str().unwrap()])
        .args(["--work", work.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let r: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let (u, s) = (&r["adbutils"], &r["adb_shell"]);

    assert_eq!(u["shell"], "hello\nSimWorld", "adbutils strips the end");
    assert_eq!(u["screenshot_size"], serde_json::json!([540, 1200]));
    assert_eq!(u["window_size"], serde_json::json!([540, 1200]));
    assert_eq!(u["rotation"], 0);
    let package = u["app_current"][0].as_str().unwrap();
    assert!(package.contains('.'), "{u}");
    assert!(
        u["hierarchy_head"].as_str().unwrap().starts_with("<?xml"),
        "{u}"
    );
    assert!(u["hierarchy_nodes"].as_u64().unwrap() > 3, "{u}");
    assert_eq!(u["pushed"], 153_600);
    assert_eq!(u["read_back_sha256"], u["payload_sha256"]);
    assert_eq!(u["stat"], serde_json::json!([0o100_660, 153_600]));
    assert!(u["listed"]
        .as_array()
        .unwrap()
        .contains(&"from_adbutils.bin".into()));
    assert_eq!(u["pulled_equal"], true);
    assert!(
        u["system_push"].as_str().unwrap().starts_with("refused"),
        "{u}"
    );
    assert!(
        u["data_pull"]
            .as_str()
            .unwrap()
            .contains("open failed: Permission denied"),
        "{u}"
    );
    // The device's own view: the Files app's folder lists the push, /system holds nothing new.
    let o = server.adb(&["-s", &dev.serial, "shell", "ls", "/sdcard/Download"]);
    assert!(text(&o).contains("from_adbutils.bin"), "{}", text(&o));

    assert_eq!(s["shell"], "hi from adb-shell\nPhysical size: 540x1200\n");
    assert_eq!(s["screencap_magic"], "89504e470d0a1a0a");
    assert_eq!(s["stat"], serde_json::json!([0o100_770, 20_000]));
    assert_eq!(s["pulled_equal"], true);
    assert!(s["listed"]
        .as_array()
        .unwrap()
        .contains(&"from_adb_shell.txt".into()));
    assert_eq!(
        s["dump"],
        "UI hierchary dumped to: /sdcard/window_dump.xml\n"
    );
    assert!(
        s["window_dump_head"].as_str().unwrap().starts_with("<?xml"),
        "{s}"
    );
}
