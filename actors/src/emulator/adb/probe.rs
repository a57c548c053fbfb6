//! The state probe as adb can gather it, and which tasks can be judged on it.
//!
//! A phone does not hand over its apps' databases, but some state is readable from a shell:
//! system settings (`settings get`, `getprop`), files in shared storage (`ls -lR /sdcard`), the
//! foreground window (`dumpsys window`), whether the keyboard shows (`dumpsys input_method`)
//! and the screen's text (the UI dump). [`SUPPORTED`] lists the SimWorld templates whose
//! success check reads only that; every other template is reported "unsupported on adb" and
//! not played, because judging it on a partial probe would be a guess.

use std::collections::BTreeMap;

use crate::emulator::sim::state::{File, PhoneData, Settings};
use crate::observation::UiElement;
use crate::task::StateProbe;

/// Templates (exact names) whose check reads only adb-gatherable state. The test
/// `adb::probe::tests::supported_checks_agree_on_the_adb_probe` replays each with the oracle and
/// checks the verdict on the adb probe equals the verdict on SimWorld's full probe.
pub const SUPPORTED: &[&str] = &[
    "settings.wifi",
    "settings.bluetooth",
    "settings.airplane",
    "settings.dark_theme",
    "settings.dnd",
    "settings.brightness",
    "settings.screen_timeout",
    "settings.verify_wifi",
    "settings.phone_model",
    "files.delete",
    "files.move",
    "files.delete_all_ext",
    "files.delete_many",
    "files.count",
];

pub fn is_supported(template: &str) -> bool {
    SUPPORTED.contains(&template)
}

/// Packages whose window means "the home screen" (SimWorld reports no foreground app there).
pub const LAUNCHERS: &[&str] = &[
    "com.google.android.apps.nexuslauncher",
    "com.android.launcher3",
];

/// Where shared storage lives.
pub const STORAGE: &str = "/sdcard";

/// One Android setting or system property and the SimWorld field it holds.
pub struct Key {
    /// `system`, `secure`, `global`, or `prop` for a `getprop` property.
    pub namespace: &'static str,
    pub name: &'static str,
    pub get: fn(&Settings) -> String,
    /// Parses the device's value into the field; `None` if it does not parse.
    pub set: fn(&mut Settings, &str) -> Option<()>,
}

fn bit(b: bool) -> String {
    if b { "1" } else { "0" }.to_string()
}

fn parse_bit(v: &str) -> Option<bool> {
    match v.trim() {
        "0" => Some(false),
        "1" => Some(true),
        _ => None,
    }
}

macro_rules! bool_key {
    ($ns:literal, $name:literal, $f:ident) => {
        Key {
            namespace: $ns,
            name: $name,
            get: |s| bit(s.$f),
            set: |s, v| {
                s.$f = parse_bit(v)?;
                Some(())
            },
        }
    };
}

/// Every setting the probe reads, with Android's names and encodings.
pub const KEYS: &[Key] = &[
    bool_key!("global", "wifi_on", wifi),
    bool_key!("global", "bluetooth_on", bluetooth),
    bool_key!("global", "airplane_mode_on", airplane),
    bool_key!("global", "mobile_data", mobile_data),
    // Android keeps brightness as 0–255; SimWorld's slider is 0–100 (the mapping round-trips).
    Key {
        namespace: "system",
        name: "screen_brightness",
        get: |s| ((f32::from(s.brightness) * 2.55).round() as u32).to_string(),
        set: |s, v| {
            let raw: f32 = v.trim().parse().ok()?;
            s.brightness = (raw / 2.55).round().clamp(0.0, 100.0) as u8;
            Some(())
        },
    },
    bool_key!("system", "screen_brightness_mode", adaptive_brightness),
    // UiModeManager: 1 = light, 2 = night.
    Key {
        namespace: "secure",
        name: "ui_night_mode",
        get: |s| if s.dark_theme { "2" } else { "1" }.to_string(),
        set: |s, v| {
            s.dark_theme = match v.trim() {
                "2" => true,
                "0" | "1" => false,
                _ => return None,
            };
            Some(())
        },
    },
    // zen_mode: 0 off, 1 important interruptions only (what the DND tile turns on).
    Key {
        namespace: "global",
        name: "zen_mode",
        get: |s| bit(s.do_not_disturb),
        set: |s, v| {
            s.do_not_disturb = v.trim().parse::<u8>().ok()? != 0;
            Some(())
        },
    },
    bool_key!("system", "vibrate_when_ringing", vibrate),
    Key {
        namespace: "system",
        name: "volume_ring",
        get: |s| s.ring_volume.to_string(),
        set: |s, v| {
            s.ring_volume = v.trim().parse().ok()?;
            Some(())
        },
    },
    Key {
        namespace: "system",
        name: "screen_off_timeout",
        get: |s| (u64::from(s.screen_timeout_s) * 1000).to_string(),
        set: |s, v| {
            s.screen_timeout_s = (v.trim().parse::<u64>().ok()? / 1000) as u32;
            Some(())
        },
    },
    bool_key!("global", "low_power", battery_saver),
    // location_mode: 0 off, 3 high accuracy.
    Key {
        namespace: "secure",
        name: "location_mode",
        get: |s| if s.location { "3" } else { "0" }.to_string(),
        set: |s, v| {
            s.location = v.trim().parse::<u8>().ok()? != 0;
            Some(())
        },
    },
    Key {
        namespace: "global",
        name: "device_name",
        get: |s| s.device_name.clone(),
        set: |s, v| {
            s.device_name = v.trim_end_matches(['\r', '\n']).to_string();
            Some(())
        },
    },
    Key {
        namespace: "prop",
        name: "ro.product.model",
        get: |s| s.model.clone(),
        set: |s, v| {
            s.model = v.trim().to_string();
            Some(())
        },
    },
    Key {
        namespace: "prop",
        name: "ro.build.version.release",
        get: |s| s.android_version.clone(),
        set: |s, v| {
            s.android_version = v.trim().to_string();
            Some(())
        },
    },
    Key {
        namespace: "prop",
        name: "ro.build.display.id",
        get: |s| s.build_number.clone(),
        set: |s, v| {
            s.build_number = v.trim().to_string();
            Some(())
        },
    },
];

/// The one command line that gathers the device part of a probe: a marker line before each
/// value, so one missing value cannot shift the others. Built only from the constants above.
pub fn script() -> String {
    let mut parts = Vec::new();
    for k in KEYS {
        parts.push(format!("echo @@{}", k.name));
        if k.namespace == "prop" {
            parts.push(format!("getprop {}", k.name));
        } else {
            parts.push(format!("settings get {} {}", k.namespace, k.name));
        }
    }
    parts.push("echo @@window".into());
    parts.push("dumpsys window | grep mCurrentFocus".into());
    parts.push("echo @@ime".into());
    parts.push("dumpsys input_method | grep mInputShown".into());
    parts.push("echo @@files".into());
    parts.push(format!("ls -lR {STORAGE}"));
    parts.join("; ")
}

/// Why the device's probe output could not be read.
#[derive(Debug, thiserror::Error)]
pub enum ProbeParseError {
    #[error("probe output has no value for {0} (the device did not answer it)")]
    Missing(String),
    #[error("probe value {value:?} for {key} does not parse")]
    BadValue { key: String, value: String },
}

/// Splits the script's output into sections by marker.
fn sections(out: &str) -> BTreeMap<String, String> {
    let mut map = BTreeMap::new();
    let mut current: Option<(String, String)> = None;
    for line in out.lines() {
        if let Some(name) = line.strip_prefix("@@") {
            if let Some((k, v)) = current.take() {
                map.insert(k, v);
            }
            current = Some((name.trim().to_string(), String::new()));
        } else if let Some((_, v)) = current.as_mut() {
            v.push_str(line);
            v.push('\n');
        }
    }
    if let Some((k, v)) = current {
        map.insert(k, v);
    }
    map
}

/// `mCurrentFocus=Window{… u0 com.pkg/com.pkg.Activity}` -> (package, activity).
pub fn parse_focus(line: &str) -> Option<(String, String)> {
    let inner = line.split("mCurrentFocus=").nth(1)?;
    let inner = inner
        .trim()
        .trim_start_matches("Window{")
        .trim_end_matches('}');
    let component = inner.split_whitespace().last()?;
    let (pkg, act) = component.split_once('/')?;
    Some((pkg.to_string(), act.to_string()))
}

/// The foreground app as SimWorld names it: none on the launcher.
pub fn foreground_of(package: &str) -> Option<String> {
    (!LAUNCHERS.contains(&package)).then(|| package.to_string())
}

/// Parses `ls -lR /sdcard` (toybox format) into folders and files.
fn parse_files(ls: &str) -> (Vec<String>, Vec<File>) {
    let mut folders = Vec::new();
    let mut files = Vec::new();
    let mut dir = String::new();
    for line in ls.lines() {
        if let Some(d) = line.strip_suffix(':') {
            dir = d
                .trim_start_matches(STORAGE)
                .trim_start_matches('/')
                .to_string();
            continue;
        }
        let fields: Vec<&str> = line.splitn(8, ' ').collect();
        if fields.len() < 8 {
            continue;
        }
        let name = fields[7].to_string();
        if dir.is_empty() && fields[0].starts_with('d') {
            folders.push(name);
        } else if !dir.is_empty() && fields[0].starts_with('-') {
            let size_kb = fields[4].parse::<u64>().unwrap_or(0) / 1024;
            let modified = parse_minutes(fields[5], fields[6]).unwrap_or(0);
            files.push(File {
                folder: dir.clone(),
                name,
                size_kb: size_kb as u32,
                modified,
            });
        }
    }
    folders.sort();
    files.sort_by(|a, b| (&a.folder, &a.name).cmp(&(&b.folder, &b.name)));
    (folders, files)
}

/// Modification order is kept as minutes after [`EPOCH_DAY`] (a device clock the simulated
/// device starts from; a real device's absolute times compare the same way).
pub const EPOCH_DAY: i64 = 19_723; // 2024-01-01

/// `YYYY-MM-DD HH:MM` for `minutes` after the epoch day.
pub fn format_minutes(minutes: u32) -> (String, String) {
    let days = EPOCH_DAY + i64::from(minutes / 1440);
    let (y, m, d) = civil_from_days(days);
    let rem = minutes % 1440;
    (
        format!("{y:04}-{m:02}-{d:02}"),
        format!("{:02}:{:02}", rem / 60, rem % 60),
    )
}

/// The minutes after [`EPOCH_DAY`] at a date and time (0 before it).
pub fn minutes_at(date: crate::emulator::sim::state::Date, hour: u8, minute: u8) -> u32 {
    let days = days_from_civil(
        i64::from(date.year),
        i64::from(date.month),
        i64::from(date.day),
    ) - EPOCH_DAY;
    u32::try_from(days * 1440 + i64::from(hour) * 60 + i64::from(minute)).unwrap_or(0)
}

fn parse_minutes(date: &str, time: &str) -> Option<u32> {
    let mut d = date.split('-').map(|p| p.parse::<i64>());
    let (y, m, dd) = (d.next()?.ok()?, d.next()?.ok()?, d.next()?.ok()?);
    let (h, min) = time.split_once(':')?;
    let days = days_from_civil(y, m, dd) - EPOCH_DAY;
    let total = days * 1440 + h.parse::<i64>().ok()? * 60 + min.parse::<i64>().ok()?;
    u32::try_from(total).ok()
}

/// Howard Hinnant's civil-from-days (proleptic Gregorian).
fn civil_from_days(z: i64) -> (i64, u32, u32) {
    let z = z + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = (doy - (153 * mp + 2) / 5 + 1) as u32;
    let m = if mp < 10 { mp + 3 } else { mp - 9 } as u32;
    let y = yoe + era * 400 + i64::from(m <= 2);
    (y, m, d)
}

fn days_from_civil(y: i64, m: i64, d: i64) -> i64 {
    let y = if m <= 2 { y - 1 } else { y };
    let era = y.div_euclid(400);
    let yoe = y - era * 400;
    let mp = (m + 9) % 12;
    let doy = (153 * mp + 2) / 5 + d - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    era * 146_097 + doe - 719_468
}

/// Builds the probe from the script's output and the current UI tree.
pub fn parse(out: &str, tree: &[UiElement], time_ms: u64) -> Result<StateProbe, ProbeParseError> {
    let s = sections(out);
    let mut settings = Settings::default();
    for k in KEYS {
        let v = s
            .get(k.name)
            .ok_or_else(|| ProbeParseError::Missing(k.name.to_string()))?;
        (k.set)(&mut settings, v.trim_end_matches('\n')).ok_or_else(|| {
            ProbeParseError::BadValue {
                key: k.name.to_string(),
                value: v.clone(),
            }
        })?;
    }
    let focus = s
        .get("window")
        .and_then(|w| parse_focus(w))
        .ok_or_else(|| ProbeParseError::Missing("mCurrentFocus".into()))?;
    let keyboard = s.get("ime").is_some_and(|l| l.contains("mInputShown=true"));
    let (file_folders, files) = parse_files(s.get("files").map_or("", String::as_str));
    Ok(StateProbe {
        time_ms,
        foreground: foreground_of(&focus.0),
        screen: focus.1,
        screen_text: screen_text(tree),
        fields: fields(tree),
        keyboard,
        device: PhoneData {
            settings,
            files,
            file_folders,
            ..PhoneData::default()
        },
    })
}

pub fn screen_text(tree: &[UiElement]) -> Vec<String> {
    tree.iter()
        .map(|e| e.label().to_string())
        .filter(|t| !t.is_empty())
        .collect()
}

/// Editable fields on screen, by resource id.
pub fn fields(tree: &[UiElement]) -> BTreeMap<String, String> {
    tree.iter()
        .filter(|e| e.editable && !e.resource_id.is_empty())
        .map(|e| (e.resource_id.clone(), e.text.clone()))
        .collect()
}

/// The activity name the simulated device reports for a SimWorld route (activity names have
/// no spaces).
pub fn activity_of_route(route: &str) -> String {
    route.chars().filter(|c| !c.is_whitespace()).collect()
}

/// What adb would see of a SimWorld probe: the same projection the device path applies.
pub fn project(full: &StateProbe, tree: &[UiElement]) -> StateProbe {
    let mut files = full.device.files.clone();
    files.sort_by(|a, b| (&a.folder, &a.name).cmp(&(&b.folder, &b.name)));
    let mut file_folders = full.device.file_folders.clone();
    file_folders.sort();
    StateProbe {
        time_ms: full.time_ms,
        foreground: full.foreground.clone(),
        screen: activity_of_route(&full.screen),
        screen_text: screen_text(tree),
        fields: fields(tree),
        keyboard: full.keyboard,
        device: PhoneData {
            settings: full.device.settings.clone(),
            files,
            file_folders,
            ..PhoneData::default()
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::emulator::env::{Env, TaskJudge};
    use crate::emulator::sim::{tasks, SimConfig, SimWorld};
    use crate::inference::policy::{OraclePolicy, Policy};

    #[test]
    fn settings_round_trip_through_their_android_encoding() {
        let mut s = Settings::default();
        for b in 0..=100 {
            s.brightness = b;
            let mut t = Settings::default();
            (KEYS[4].set)(&mut t, &(KEYS[4].get)(&s)).unwrap();
            assert_eq!(t.brightness, b);
        }
        s.dark_theme = true;
        s.screen_timeout_s = 600;
        let mut t = Settings {
            wifi: !s.wifi,
            ..Settings::default()
        };
        for k in KEYS {
            (k.set)(&mut t, &(k.get)(&s)).unwrap();
        }
        assert_eq!(t, s);
        assert!((KEYS[0].set)(&mut t, "maybe").is_none());
        for m in [0, 59, 1440, 100_000] {
            let (d, h) = format_minutes(m);
            assert_eq!(parse_minutes(&d, &h), Some(m));
        }
        assert_eq!(format_minutes(0).0, "2024-01-01");
    }

    /// The documented subset is honest: on each supported template the oracle's episode gets
    /// the same verdict from the adb-visible part of the probe as from SimWorld's full probe,
    /// and a do-nothing episode fails on both.
    #[test]
    fn supported_checks_agree_on_the_adb_probe() {
        for name in SUPPORTED {
            let template = tasks::find(name).unwrap_or_else(|| panic!("{name} is no template"));
            for task in tasks::suite(3, 2, &[template.name.to_string()]) {
                let mut env = SimWorld::new(SimConfig::default());
                let mut obs = env.reset(&task).unwrap();
                let tree0 = env.ui_tree().unwrap();
                let before = env.probe().unwrap();
                let mut policy = OraclePolicy::new();
                policy.begin(&task).unwrap();
                let mut answer = None;
                for _ in 0..task.step_budget {
                    let a = policy.act(&obs).unwrap();
                    if let crate::action::Action::Complete { answer: ans } = &a {
                        answer = ans.clone();
                    }
                    if env.step(&a).unwrap().done {
                        break;
                    }
                    obs = env.observe().unwrap();
                }
                let tree1 = env.ui_tree().unwrap();
                let after = env.probe().unwrap();
                let full = env
                    .judge(&task, &before, &after, answer.as_deref())
                    .unwrap();
                let (b, a) = (project(&before, &tree0), project(&after, &tree1));
                let seen = env.judge(&task, &b, &a, answer.as_deref()).unwrap();
                assert!(full.passed(), "{name}: the oracle fails on SimWorld");
                assert_eq!(
                    seen, full,
                    "{name}#{}: the adb probe changes the verdict",
                    task.index
                );
                let idle = env.judge(&task, &b, &b, None).unwrap();
                let idle_full = env.judge(&task, &before, &before, None).unwrap();
                assert_eq!(idle, idle_full, "{name}: do-nothing verdicts differ");
            }
        }
    }
}
