//! How a task's initial state is put on a device before each episode (`--adb-reset`).
//!
//! - `simworld`: `simworld load TEMPLATE SEED`, which only `segactl simdevice` understands: it
//!   builds the instance's whole phone, so every supported task is playable.
//! - `snapshot:NAME`: `avd snapshot load NAME` on the emulator console (the port below adbd's:
//!   `emulator-5554` → 5554, `host:5555` → 5554), authenticated with
//!   `~/.emulator_console_auth_token` — what `adb emu avd snapshot load NAME` does. The
//!   snapshot is the initial state of every episode, so it must hold the task's.
//! - `clear`: home, `am force-stop` and `pm clear` of the task's apps, then the instance's
//!   initial system settings written the way adb can (`svc`, `cmd`, `settings put`), and read
//!   back: a device whose settings still differ (one it did not take) fails the reset
//!   rather than playing a task whose start is not the task's. Only templates whose initial
//!   state is system settings are playable so ([`clear_supports`]); the files tasks need
//!   files adb would have to fabricate, and are reported unsupported under `clear`.
//! - `auto` (the default): `simworld` on a segactl simdevice, `clear` on anything else.

use std::fmt;
use std::net::{Ipv4Addr, SocketAddr, SocketAddrV4};
use std::str::FromStr;

use crate::emulator::adb::escape;
use crate::emulator::adb::probe::{self, KEYS};
use crate::emulator::adb::Transport;
use crate::emulator::sim::apps::App;
use crate::emulator::sim::state::Settings;
use crate::task::TaskInstance;

/// How a task's initial state is put on the device.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub enum ResetMode {
    /// Resolved when the device is first reached: `SimWorld` on a simulated device, `Clear`
    /// elsewhere.
    #[default]
    Auto,
    /// `simworld load TEMPLATE SEED`: the simulated device builds the instance's phone.
    SimWorld,
    /// `avd snapshot load NAME` on the emulator console.
    Snapshot(String),
    /// Home, `am force-stop` + `pm clear` of each app the task touches, then its settings.
    Clear,
}

impl FromStr for ResetMode {
    type Err = String;

    fn from_str(s: &str) -> Result<ResetMode, String> {
        match s.trim() {
            "auto" => Ok(ResetMode::Auto),
            "simworld" => Ok(ResetMode::SimWorld),
            "clear" => Ok(ResetMode::Clear),
            other => match other.strip_prefix("snapshot:") {
                Some(name)
                    if !name.is_empty()
                        && name
                            .chars()
                            .all(|c| c.is_ascii_alphanumeric() || "._-".contains(c)) =>
                {
                    Ok(ResetMode::Snapshot(name.to_string()))
                }
                Some(name) => Err(format!(
                    "snapshot name {name:?} must be non-empty letters, digits, `.`, `_` or `-` (it is sent as a console command)"
                )),
                None => Err(format!(
                    "{other:?} is not a reset mode: auto, simworld, snapshot:NAME or clear"
                )),
            },
        }
    }
}

impl fmt::Display for ResetMode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ResetMode::Auto => f.write_str("auto"),
            ResetMode::SimWorld => f.write_str("simworld"),
            ResetMode::Snapshot(name) => write!(f, "snapshot:{name}"),
            ResetMode::Clear => f.write_str("clear"),
        }
    }
}

/// Settings templates `clear` cannot start: `settings.phone_model` asks about build
/// properties adb cannot set. The other adb-supported settings templates start from system
/// settings adb can write; the files templates need files it would have to fabricate.
const CLEAR_EXCLUDED: &[&str] = &["settings.phone_model"];

/// Whether `clear` can put the template's initial state on a device.
pub fn clear_supports(template: &str) -> bool {
    probe::is_supported(template)
        && template.starts_with("settings.")
        && !CLEAR_EXCLUDED.contains(&template)
}

impl ResetMode {
    /// Whether a template can be played on adb under this reset; the error says why not.
    pub fn supports(&self, template: &str) -> Result<(), &'static str> {
        if !probe::is_supported(template) {
            return Err("its check reads app data adb cannot probe");
        }
        if *self == ResetMode::Clear && !clear_supports(template) {
            return Err("its initial state holds files or data that the `clear` reset cannot put on a device (use snapshot:NAME)");
        }
        Ok(())
    }
}

/// The emulator console of a device: the port below its adb port (`emulator-N` names the
/// console port itself), on the adb server's host for a server serial.
pub fn console_addr(t: &Transport) -> Result<SocketAddrV4, String> {
    let below = |ip: Ipv4Addr, port: u16| {
        port.checked_sub(1)
            .map(|p| SocketAddrV4::new(ip, p))
            .ok_or_else(|| format!("adb port {port} has no console port below it"))
    };
    match t {
        Transport::Server { server, serial } => {
            if let Some(port) = serial.strip_prefix("emulator-") {
                let port = port
                    .parse()
                    .map_err(|_| format!("serial {serial:?}: `emulator-` takes a port number"))?;
                return Ok(SocketAddrV4::new(*server.ip(), port));
            }
            let addr: SocketAddrV4 = serial.parse().map_err(|_| {
                format!("a snapshot reset needs an emulator: serial {serial:?} is neither emulator-PORT nor an IPv4 host:port")
            })?;
            below(*addr.ip(), addr.port())
        }
        Transport::Direct {
            addr: SocketAddr::V4(a),
        } => below(*a.ip(), a.port()),
        Transport::Direct { addr } => Err(format!(
            "{addr}: the emulator console is reached over IPv4 only"
        )),
    }
}

/// One shell line for `clear`: home, then for each app the task touches force-stop and clear
/// it, then write `initial`'s settings. Joined with `&&`, so the first failure stops it and
/// is reported with its command's output.
pub fn clear_script(task: &TaskInstance, initial: &Settings) -> String {
    let mut cmds = vec!["input keyevent 3".to_string()];
    for app in task.apps.iter().filter_map(|a| App::find(a)) {
        cmds.push(format!("am force-stop {}", app.package()));
        cmds.push(format!("pm clear {}", app.package()));
    }
    let on = |b: bool| if b { "enable" } else { "disable" };
    // Radios and the UI mode follow their services, not the settings rows, on a real phone.
    cmds.push(format!("svc wifi {}", on(initial.wifi)));
    cmds.push(format!("svc bluetooth {}", on(initial.bluetooth)));
    cmds.push(format!("svc data {}", on(initial.mobile_data)));
    cmds.push(format!(
        "cmd connectivity airplane-mode {}",
        on(initial.airplane)
    ));
    cmds.push(format!(
        "cmd uimode night {}",
        if initial.dark_theme { "yes" } else { "no" }
    ));
    const BY_SERVICE: [&str; 5] = [
        "wifi_on",
        "bluetooth_on",
        "mobile_data",
        "airplane_mode_on",
        "ui_night_mode",
    ];
    for k in KEYS
        .iter()
        .filter(|k| k.namespace != "prop" && !BY_SERVICE.contains(&k.name))
    {
        cmds.push(format!(
            "settings put {} {} {}",
            k.namespace,
            k.name,
            escape::quote(&(k.get)(initial))
        ));
    }
    cmds.join(" && ")
}

/// The settings the `clear` reset writes (with Android's names and encodings) where the
/// device differs from what the task starts with: `ns/key: device V, task W`. Build
/// properties (the model, the Android version) are what the phone is; no check of a
/// template [`clear_supports`] reads them.
pub fn settings_mismatch(device: &Settings, initial: &Settings) -> Vec<String> {
    KEYS.iter()
        .filter(|k| k.namespace != "prop")
        .filter_map(|k| {
            let (d, i) = ((k.get)(device), (k.get)(initial));
            (d != i).then(|| format!("{}/{}: device {d:?}, task {i:?}", k.namespace, k.name))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_and_prints_modes() {
        for s in ["auto", "simworld", "clear", "snapshot:clean-1.0_x"] {
            let m: ResetMode = s.parse().unwrap();
            assert_eq!(m.to_string(), s);
        }
        assert!("snapshot:".parse::<ResetMode>().is_err());
        assert!("snapshot:a b"
            .parse::<ResetMode>()
            .unwrap_err()
            .contains("console command"));
        assert!("snapshot:a;quit".parse::<ResetMode>().is_err());
        assert!("wipe"
            .parse::<ResetMode>()
            .unwrap_err()
            .contains("not a reset mode"));
    }

    #[test]
    fn clear_plays_only_settings_tasks() {
        assert!(ResetMode::Clear.supports("settings.wifi").is_ok());
        assert!(ResetMode::Clear.supports("files.delete").is_err());
        assert!(ResetMode::Clear.supports("settings.phone_model").is_err());
        assert!(ResetMode::SimWorld.supports("files.delete").is_ok());
        assert!(ResetMode::SimWorld.supports("contacts.add").is_err());
        let clear: Vec<&str> = probe::SUPPORTED
            .iter()
            .copied()
            .filter(|t| clear_supports(t))
            .collect();
        assert_eq!(clear.len(), 8, "{clear:?}");
    }

    #[test]
    fn finds_the_console_below_adb() {
        let server: SocketAddrV4 = "127.0.0.1:5037".parse().unwrap();
        let s = |serial: &str| Transport::Server {
            server,
            serial: serial.into(),
        };
        assert_eq!(
            console_addr(&s("emulator-5554")).unwrap(),
            "127.0.0.1:5554".parse().unwrap()
        );
        assert_eq!(
            console_addr(&s("10.0.2.2:7557")).unwrap(),
            "10.0.2.2:7556".parse().unwrap()
        );
        assert!(console_addr(&s("R58M123ABC"))
            .unwrap_err()
            .contains("emulator"));
        let d = Transport::Direct {
            addr: "127.0.0.1:7555".parse().unwrap(),
        };
        assert_eq!(console_addr(&d).unwrap(), "127.0.0.1:7554".parse().unwrap());
    }

    #[test]
    fn mismatches_name_the_setting() {
        let task = Settings::default();
        let device = Settings {
            wifi: !task.wifi,
            model: "Other".into(),
            ..task.clone()
        };
        assert_eq!(
            settings_mismatch(&device, &task),
            vec![format!(
                "global/wifi_on: device {:?}, task {:?}",
                if device.wifi { "1" } else { "0" },
                if task.wifi { "1" } else { "0" }
            )]
        );
    }

    #[test]
    fn the_clear_script_writes_every_settable_setting() {
        let task = crate::emulator::sim::tasks::suite(0, 1, &["settings.wifi".into()]).remove(0);
        let s = Settings {
            wifi: false,
            brightness: 100,
            ..Settings::default()
        };
        let script = clear_script(&task, &s);
        assert!(script.starts_with("input keyevent 3 && "), "{script}");
        assert!(
            script.contains("am force-stop com.android.settings && pm clear com.android.settings"),
            "{script}"
        );
        assert!(script.contains("svc wifi disable"), "{script}");
        assert!(
            script.contains("settings put system screen_brightness '255'"),
            "{script}"
        );
        assert!(!script.contains("settings put global wifi_on"), "{script}");
        assert!(!script.contains(" prop "), "{script}");
    }
}
