//! The simulated phone behind the ADB transport: a SimWorld device and the shell commands an
//! adb client sends to a phone, answered from it.
//!
//! Every command that acts on the screen (`input …`, `am start`, `monkey -p`, the ADBKeyboard
//! text broadcast, `sleep`) is exactly one SimWorld step, so an agent action that the adb
//! environment sends as one command changes the simulated device exactly as the same action
//! does on the direct backend: same screens, byte for byte. Queries (`uiautomator dump`,
//! `screencap`, `dumpsys`, `settings get`, `getprop`, `ls`) never step.

use std::collections::BTreeMap;
use std::io::Cursor;

use base64::Engine;

use crate::action::{Action, Point, ScrollDirection};
use crate::emulator::adb::probe::{self, KEYS, STORAGE};
use crate::emulator::adb::uitree;
use crate::emulator::env::Env;
use crate::emulator::sim::apps::App;
use crate::emulator::sim::state::PhoneData;
use crate::emulator::sim::{tasks, SimConfig, SimWorld};
use crate::emulator::simdevice::shell::{self, Exec};
use crate::task::TaskInstance;

mod display;
mod packages;
pub mod storage;
pub use packages::PhoneSnapshot;
use storage::{Errno, Fs, Parents, Storage};

/// The intent action ADBKeyboard (the IME adb tools install for Unicode text) listens for.
pub const B64_INPUT_ACTION: &str = "ADB_INPUT_B64";
/// The launcher the simulated phone reports on the home screen.
pub const LAUNCHER: &str = "com.google.android.apps.nexuslauncher/.NexusLauncherActivity";

/// A SimWorld phone answering shell commands.
pub struct Phone {
    sim: SimWorld,
    /// Bytes of the files written to the device (adb push, `uiautomator dump FILE`, `> FILE`).
    storage: Storage,
    /// Every simple command executed, in order (tests read it to prove that typed text never
    /// ran as a command).
    log: Vec<Vec<String>>,
    /// Screen-changing commands executed (the drop-the-device test counts them).
    actions: u64,
    /// The loaded task instance (template, seed).
    loaded: Option<(String, u64)>,
    /// The data the device was provisioned with: what `pm clear` restores an app's data to.
    baseline: Option<PhoneData>,
}

impl Phone {
    /// A phone showing the first task of the suite for `seed` (`simworld load` replaces it).
    pub fn new(cfg: SimConfig, seed: u64) -> Phone {
        let mut p = Phone {
            sim: SimWorld::new(cfg),
            storage: Storage::default(),
            log: Vec::new(),
            actions: 0,
            loaded: None,
            baseline: None,
        };
        if let Some(t) = tasks::suite(seed, 1, &[]).first() {
            let _ = p.load(&t.template, t.seed);
        }
        p
    }

    /// Runs one `shell:`/`exec:` command line; returns its output and exit status.
    pub fn run(&mut self, line: &str) -> (Vec<u8>, i32) {
        shell::run(line, self)
    }

    pub fn log(&self) -> &[Vec<String>] {
        &self.log
    }

    pub fn actions(&self) -> u64 {
        self.actions
    }

    /// The current screen as RGBA pixels (the framebuffer service).
    pub fn framebuffer(&mut self) -> Result<image::RgbaImage, String> {
        self.sim.render().map_err(|e| e.to_string())
    }

    fn size(&self) -> (u32, u32) {
        (self.sim.config().width, self.sim.config().height)
    }

    /// The density the display reports (`wm density`, `ro.sf.lcd_density`).
    fn density(&self) -> u32 {
        if self.size().0 >= 1080 {
            420
        } else {
            320
        }
    }

    /// The file system, as the shell user (adb's sync service and the shell) sees it.
    pub fn fs(&mut self) -> Fs<'_> {
        Fs {
            storage: &mut self.storage,
            data: self.sim.world_mut().map(|w| &mut w.data),
        }
    }

    /// A file the shell writes (`> FILE`, `uiautomator dump FILE`, `screencap FILE`).
    fn shell_write(&mut self, path: &str, data: Vec<u8>) -> Result<(), Errno> {
        let now = storage::device_now();
        self.fs().write(path, data, 0o666, now, Parents::MustExist)
    }

    /// Builds the task instance's initial device (what an emulator snapshot per task is on a
    /// real setup).
    pub fn load(&mut self, template: &str, seed: u64) -> Result<(), String> {
        let t =
            tasks::find(template).ok_or_else(|| format!("unknown task template {template:?}"))?;
        let instance = TaskInstance {
            template: t.name.to_string(),
            index: 0,
            seed,
            instruction: String::new(),
            complexity: 1,
            // The device never ends an episode itself; the adb environment counts steps.
            step_budget: u32::MAX,
            family: String::new(),
            kinds: Vec::new(),
            apps: Vec::new(),
            params: serde_json::Value::Null,
        };
        self.sim
            .reset_without_render(&instance)
            .map_err(|e| e.to_string())?;
        self.loaded = Some((template.to_string(), seed));
        self.baseline = self.sim.world().map(|w| w.data.clone());
        Ok(())
    }

    fn act(&mut self, action: Action) -> (Vec<u8>, i32) {
        self.actions += 1;
        match self.sim.step(&action) {
            Ok(_) => (Vec::new(), 0),
            Err(e) => (format!("Error: {e}\n").into_bytes(), 1),
        }
    }

    fn point(&self, x: &str, y: &str) -> Option<Point> {
        let (w, h) = self.size();
        let x: f32 = x.parse().ok()?;
        let y: f32 = y.parse().ok()?;
        (x >= 0.0 && y >= 0.0).then(|| Point::from_pixels(x.floor() + 0.5, y.floor() + 0.5, w, h))
    }

    fn input(&mut self, args: &[String]) -> (Vec<u8>, i32) {
        let usage = || {
            (b"Error: Unknown command or missing arguments. Usage: input [<source>] <command> [<arg>...]\n".to_vec(), 1)
        };
        // An optional source (`touchscreen`, `keyboard`, …) comes first.
        let args = match args.first().map(String::as_str) {
            Some("touchscreen" | "keyboard" | "mouse" | "touchpad" | "dpad") => &args[1..],
            _ => args,
        };
        let a: Vec<&str> = args.iter().map(String::as_str).collect();
        match a.as_slice() {
            ["tap", x, y] => match self.point(x, y) {
                Some(p) => self.act(Action::Click { x: p.x, y: p.y }),
                None => usage(),
            },
            ["swipe", x1, y1, x2, y2, rest @ ..] => {
                let (Some(p), Some(q)) = (self.point(x1, y1), self.point(x2, y2)) else {
                    return usage();
                };
                let ms: u64 = rest.first().and_then(|d| d.parse().ok()).unwrap_or(300);
                let (dx, dy) = (q.x - p.x, q.y - p.y);
                let (w, h) = self.size();
                let moved = (dx * w as f32).abs().max((dy * h as f32).abs());
                if moved < 1.0 {
                    if ms >= 500 {
                        return self.act(Action::LongPress { x: p.x, y: p.y });
                    }
                    return self.act(Action::Click { x: p.x, y: p.y });
                }
                // The finger moves against the content: swiping up scrolls down.
                let direction = if (dy * h as f32).abs() >= (dx * w as f32).abs() {
                    if dy < 0.0 {
                        ScrollDirection::Down
                    } else {
                        ScrollDirection::Up
                    }
                } else if dx < 0.0 {
                    ScrollDirection::Right
                } else {
                    ScrollDirection::Left
                };
                self.act(Action::Scroll {
                    direction,
                    at: Some(p),
                    from: None,
                    to: None,
                })
            }
            ["keyevent", keys @ ..] if !keys.is_empty() => {
                let mut out = (Vec::new(), 0);
                for k in keys {
                    out = match k.trim_start_matches("KEYCODE_") {
                        "3" | "HOME" => self.act(Action::NavigateHome),
                        "4" | "BACK" => self.act(Action::NavigateBack),
                        "66" | "ENTER" => self.act(Action::InputText { text: "\n".into() }),
                        "62" | "SPACE" => self.act(Action::InputText { text: " ".into() }),
                        _ => (Vec::new(), 0),
                    };
                }
                out
            }
            ["text", text] => {
                if !text.is_ascii() {
                    // The stock `input text` cannot map characters outside the key map.
                    return (b"Exception occurred while executing 'text':\njava.lang.IllegalArgumentException: Invalid characters in text\n".to_vec(), 255);
                }
                self.act(Action::InputText {
                    text: decode_input_text(text),
                })
            }
            _ => usage(),
        }
    }

    fn app_of_package(package: &str) -> Option<App> {
        App::ALL.into_iter().find(|a| a.package() == package)
    }

    fn am(&mut self, args: &[String]) -> (Vec<u8>, i32) {
        let a: Vec<&str> = args.iter().map(String::as_str).collect();
        let opt = |name: &str| {
            a.iter()
                .position(|x| *x == name)
                .and_then(|i| a.get(i + 1).copied())
        };
        match a.first() {
            Some(&"start") => {
                let package = opt("-n")
                    .and_then(|c| c.split_once('/').map(|(p, _)| p))
                    .or(opt("-p"))
                    .or_else(|| {
                        a.last()
                            .copied()
                            .filter(|p| p.contains('.') && !p.starts_with('-'))
                    });
                match package.and_then(Phone::app_of_package) {
                    Some(app) => {
                        let (o, st) = self.act(Action::OpenApp { app: app.name().into() });
                        let mut out = format!("Starting: Intent {{ cmp={} }}\n", package.unwrap_or("")).into_bytes();
                        out.extend(o);
                        (out, st)
                    }
                    None => (
                        b"Starting: Intent { }\nError: Activity not started, unable to resolve Intent\n".to_vec(),
                        1,
                    ),
                }
            }
            Some(&"broadcast") => {
                if opt("-a") == Some(B64_INPUT_ACTION) {
                    let decoded = opt("--es")
                        .filter(|k| *k == "msg")
                        .and_then(|_| {
                            a.iter()
                                .position(|x| *x == "msg")
                                .and_then(|i| a.get(i + 1))
                        })
                        .and_then(|b| base64::engine::general_purpose::STANDARD.decode(b).ok())
                        .and_then(|b| String::from_utf8(b).ok());
                    return match decoded {
                        Some(text) => {
                            let (mut o, st) = self.act(Action::InputText { text });
                            o.splice(0..0, b"Broadcasting: Intent { act=ADB_INPUT_B64 flg=0x400000 (has extras) }\nBroadcast completed: result=0\n".iter().copied());
                            (o, st)
                        }
                        None => (
                            b"Error: ADB_INPUT_B64 needs --es msg <base64 UTF-8>\n".to_vec(),
                            1,
                        ),
                    };
                }
                (
                    b"Broadcasting: Intent { }\nBroadcast completed: result=0\n".to_vec(),
                    0,
                )
            }
            Some(&"force-stop") => self.force_stop(a.get(1).copied()),
            _ => (b"Error: unknown am command\n".to_vec(), 1),
        }
    }

    fn monkey(&mut self, args: &[String]) -> (Vec<u8>, i32) {
        let pkg = args
            .iter()
            .position(|x| x == "-p")
            .and_then(|i| args.get(i + 1));
        match pkg.and_then(|p| Phone::app_of_package(p.as_str())) {
            Some(app) => {
                let (o, st) = self.act(Action::OpenApp {
                    app: app.name().into(),
                });
                let mut out = b"  bash arg: -p\n  bash arg: 1\nEvents injected: 1\n".to_vec();
                out.extend(o);
                (out, st)
            }
            None => (
                b"** No activities found to run, monkey aborted.\n".to_vec(),
                252,
            ),
        }
    }

    fn dump(&mut self, args: &[String]) -> (Vec<u8>, i32) {
        let path = args
            .iter()
            .skip(1)
            .find(|a| !a.starts_with('-'))
            .cloned()
            .unwrap_or_else(|| format!("{STORAGE}/window_dump.xml"));
        let tree = match self.sim.ui_tree() {
            Ok(t) => t,
            Err(e) => return (format!("ERROR: {e}\n").into_bytes(), 1),
        };
        let xml = uitree::write(&tree);
        let done = format!("UI hierchary dumped to: {path}\n");
        if path == "/dev/tty" || path == "/dev/stdout" {
            let mut out = xml.into_bytes();
            out.extend(done.into_bytes());
            return (out, 0);
        }
        match self.shell_write(&path, xml.into_bytes()) {
            Ok(()) => (done.into_bytes(), 0),
            Err(e) => (
                format!("ERROR: could not write {path}: {e}\n").into_bytes(),
                1,
            ),
        }
    }

    fn focus_line(&mut self) -> String {
        let (pkg_act, screen) = match self.sim.world() {
            Some(w) => {
                let route = probe::activity_of_route(&w.ui.top().key());
                match w.ui.foreground() {
                    Some(app) => (format!("{}/{}", app.package(), route), route),
                    None => (
                        LAUNCHER
                            .split_once('/')
                            .map_or(LAUNCHER.to_string(), |(p, _)| format!("{p}/{route}")),
                        route,
                    ),
                }
            }
            None => (LAUNCHER.to_string(), String::new()),
        };
        let _ = screen;
        format!("  mCurrentFocus=Window{{5ee1c0d u0 {pkg_act}}}\n  mFocusedApp=ActivityRecord{{9a3f1e u0 {pkg_act} t42}}\n")
    }

    fn dumpsys(&mut self, args: &[String]) -> (Vec<u8>, i32) {
        match args.first().map(String::as_str) {
            Some("window") => {
                let mut s = String::from("WINDOW MANAGER WINDOWS (dumpsys window windows)\n");
                s.push_str(&self.focus_line());
                (s.into_bytes(), 0)
            }
            Some("activity") => {
                let f = self.focus_line();
                (
                    format!("ACTIVITY MANAGER ACTIVITIES (dumpsys activity activities)\n{f}")
                        .into_bytes(),
                    0,
                )
            }
            Some("display") => (self.dumpsys_display().into_bytes(), 0),
            Some("input") => (self.dumpsys_input().into_bytes(), 0),
            Some("input_method") => {
                let shown = self.sim.world().is_some_and(|w| w.ui.focus.is_some());
                (format!("  mInputShown={shown}\n").into_bytes(), 0)
            }
            Some(other) => (format!("Can't find service: {other}\n").into_bytes(), 0),
            None => (
                b"Currently running services:\n  activity\n  display\n  input\n  input_method\n  window\n".to_vec(),
                0,
            ),
        }
    }

    fn settings(&mut self, args: &[String]) -> (Vec<u8>, i32) {
        let a: Vec<&str> = args.iter().map(String::as_str).collect();
        let find = |ns: &str, key: &str| KEYS.iter().find(|k| k.namespace == ns && k.name == key);
        match a.as_slice() {
            ["get", ns @ ("system" | "secure" | "global"), key] => {
                match (find(ns, key), self.sim.world()) {
                    (Some(k), Some(w)) => {
                        (format!("{}\n", (k.get)(&w.data.settings)).into_bytes(), 0)
                    }
                    _ => (b"null\n".to_vec(), 0),
                }
            }
            ["put", ns @ ("system" | "secure" | "global"), key, value] => {
                self.settings_put(ns, key, value)
            }
            _ => (
                b"usage:  settings [--user <USER_ID> | current] get namespace key\n".to_vec(),
                1,
            ),
        }
    }

    fn getprop(&mut self, args: &[String]) -> (Vec<u8>, i32) {
        let settings = self
            .sim
            .world()
            .map(|w| w.data.settings.clone())
            .unwrap_or_default();
        let mut props: BTreeMap<&str, String> = KEYS
            .iter()
            .filter(|k| k.namespace == "prop")
            .map(|k| (k.name, (k.get)(&settings)))
            .collect();
        props.insert("ro.product.manufacturer", "SimWorld".into());
        props.insert("ro.product.device", "simworld".into());
        props.insert("ro.build.version.sdk", "33".into());
        props.insert("sys.boot_completed", "1".into());
        props.insert("ro.sf.lcd_density", self.density().to_string());
        match args.first() {
            Some(k) => (
                format!("{}\n", props.get(k.as_str()).cloned().unwrap_or_default()).into_bytes(),
                0,
            ),
            None => {
                let s: String = props
                    .iter()
                    .map(|(k, v)| format!("[{k}]: [{v}]\n"))
                    .collect();
                (s.into_bytes(), 0)
            }
        }
    }

    fn ls(&mut self, args: &[String]) -> (Vec<u8>, i32) {
        let long = args.iter().any(|a| a.starts_with('-') && a.contains('l'));
        let recursive = args.iter().any(|a| a.starts_with('-') && a.contains('R'));
        let path = args
            .iter()
            .find(|a| !a.starts_with('-'))
            .map_or(STORAGE, String::as_str);
        let path = path.trim_end_matches('/');
        let Some(world) = self.sim.world() else {
            return (Vec::new(), 0);
        };
        let d = &world.data;
        let mut folders = d.file_folders.clone();
        folders.sort();
        let mut files: Vec<_> = d.files.iter().collect();
        files.sort_by(|a, b| (&a.folder, &a.name).cmp(&(&b.folder, &b.name)));
        let dir_line = |name: &str| {
            if long {
                format!("drwxrws--- 2 u0_a140 media_rw 3452 2024-01-01 00:00 {name}\n")
            } else {
                format!("{name}\n")
            }
        };
        let file_line = |f: &crate::emulator::sim::state::File| {
            if long {
                let (date, time) = probe::format_minutes(f.modified);
                format!(
                    "-rw-rw---- 1 u0_a140 media_rw {} {date} {time} {}\n",
                    u64::from(f.size_kb) * 1024,
                    f.name
                )
            } else {
                format!("{}\n", f.name)
            }
        };
        let list_folder = |folder: &str| -> String {
            files
                .iter()
                .filter(|f| f.folder == folder)
                .map(|f| file_line(f))
                .collect()
        };
        if path == STORAGE || path == "/storage/emulated/0" {
            let mut s = String::new();
            if recursive {
                s.push_str(&format!("{STORAGE}:\n"));
            }
            for f in &folders {
                s.push_str(&dir_line(f));
            }
            if recursive {
                for f in &folders {
                    s.push_str(&format!("\n{STORAGE}/{f}:\n"));
                    s.push_str(&list_folder(f));
                }
            }
            return (s.into_bytes(), 0);
        }
        match path.strip_prefix(&format!("{STORAGE}/")) {
            Some(folder) if folders.iter().any(|f| f == folder) => {
                (list_folder(folder).into_bytes(), 0)
            }
            _ => (
                format!("ls: {path}: No such file or directory\n").into_bytes(),
                1,
            ),
        }
    }

    fn screencap(&mut self, args: &[String]) -> (Vec<u8>, i32) {
        let png = args.iter().any(|a| a == "-p");
        let img = match self.framebuffer() {
            Ok(i) => i,
            Err(e) => return (format!("screencap: {e}\n").into_bytes(), 1),
        };
        let data = if png {
            let mut out = Cursor::new(Vec::new());
            if let Err(e) = img.write_to(&mut out, image::ImageFormat::Png) {
                return (format!("screencap: {e}\n").into_bytes(), 1);
            }
            out.into_inner()
        } else {
            // Raw: width, height, format (1 = RGBA_8888), then pixels.
            let mut v = Vec::with_capacity(12 + img.as_raw().len());
            v.extend(img.width().to_le_bytes());
            v.extend(img.height().to_le_bytes());
            v.extend(1u32.to_le_bytes());
            v.extend_from_slice(img.as_raw());
            v
        };
        match args.iter().find(|a| !a.starts_with('-')) {
            Some(path) => match self.shell_write(path, data) {
                Ok(()) => (Vec::new(), 0),
                Err(e) => (
                    format!("Error opening file: {path} ({e})\n").into_bytes(),
                    1,
                ),
            },
            None => (data, 0),
        }
    }
}

/// `input text` decoding as Android's `InputShellCommand` does it: `%s` is a space.
pub fn decode_input_text(arg: &str) -> String {
    arg.replace("%s", " ")
}

impl Exec for Phone {
    fn exec(&mut self, argv: &[String], stdin: &[u8]) -> (Vec<u8>, i32) {
        self.log.push(argv.to_vec());
        let args = &argv[1..];
        match argv[0].as_str() {
            "input" => self.input(args),
            "am" => self.am(args),
            "monkey" => self.monkey(args),
            "uiautomator" if args.first().is_some_and(|a| a == "dump") => self.dump(args),
            "screencap" => self.screencap(args),
            "dumpsys" => self.dumpsys(args),
            "settings" => self.settings(args),
            "getprop" => self.getprop(args),
            "wm" => self.wm(args),
            "ls" => self.ls(args),
            "cat" => self.cat(args, stdin),
            "rm" => self.rm(args),
            "grep" => {
                let pat = args
                    .iter()
                    .find(|a| !a.starts_with('-'))
                    .cloned()
                    .unwrap_or_default();
                let hits: String = String::from_utf8_lossy(stdin)
                    .lines()
                    .filter(|l| l.contains(&pat))
                    .map(|l| format!("{l}\n"))
                    .collect();
                let st = i32::from(hits.is_empty());
                (hits.into_bytes(), st)
            }
            "echo" => (format!("{}\n", args.join(" ")).into_bytes(), 0),
            // toybox base64: 76-column lines.
            "base64" => {
                let enc = base64::engine::general_purpose::STANDARD.encode(stdin);
                let mut out = String::with_capacity(enc.len() + enc.len() / 76 + 1);
                for line in enc.as_bytes().chunks(76) {
                    out.push_str(&String::from_utf8_lossy(line));
                    out.push('\n');
                }
                (out.into_bytes(), 0)
            }
            "sleep" => match args.first().and_then(|s| s.parse::<f64>().ok()) {
                Some(secs) if secs >= 0.0 => {
                    // Device time passes in SimWorld's wait units (one `wait` per second).
                    let waits = (secs * 1000.0 / crate::emulator::sim::WAIT_MS as f64)
                        .round()
                        .max(1.0) as u32;
                    let mut out = (Vec::new(), 0);
                    for _ in 0..waits {
                        out = self.act(Action::Wait);
                    }
                    out
                }
                _ => (b"sleep: invalid number\n".to_vec(), 1),
            },
            "simworld" => {
                let a: Vec<&str> = args.iter().map(String::as_str).collect();
                match a.as_slice() {
                    ["load", template, seed] => match seed.parse::<u64>() {
                        Ok(seed) => match self.load(template, seed) {
                            Ok(()) => (b"loaded\n".to_vec(), 0),
                            Err(e) => (format!("simworld: {e}\n").into_bytes(), 1),
                        },
                        Err(_) => (
                            format!("simworld: seed {seed:?} is not a number\n").into_bytes(),
                            1,
                        ),
                    },
                    ["status"] => {
                        let s = match &self.loaded {
                            Some((t, s)) => format!("{t} {s} actions={}\n", self.actions),
                            None => "none\n".into(),
                        };
                        (s.into_bytes(), 0)
                    }
                    _ => (
                        b"usage: simworld load TEMPLATE SEED | simworld status\n".to_vec(),
                        1,
                    ),
                }
            }
            "pm" => self.pm(args),
            "svc" => self.svc(args),
            "cmd" => self.cmd(args),
            "id" => (
                b"uid=2000(shell) gid=2000(shell) groups=2000(shell) context=u:r:shell:s0\n"
                    .to_vec(),
                0,
            ),
            "true" => (Vec::new(), 0),
            "false" => (Vec::new(), 1),
            "touch" | "reboot" | "sh" => {
                (format!("{}: Permission denied\n", argv[0]).into_bytes(), 1)
            }
            other => (
                format!("/system/bin/sh: {other}: inaccessible or not found\n").into_bytes(),
                127,
            ),
        }
    }

    fn write_file(&mut self, path: &str, data: &[u8]) -> Result<(), String> {
        self.shell_write(path, data.to_vec())
            .map_err(|e| format!("can't create {path}: {e}"))
    }
}
