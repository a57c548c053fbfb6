//! The adb backend of [`Env`]: a phone or emulator driven through adb_client, either via the
//! adb server (`127.0.0.1:5037`, a device by serial) or directly over adb's TCP transport.
//!
//! Every device call runs on its own thread with a deadline, so a stuck transport is a
//! [`EmulatorError::Timeout`], never a hung worker; a dropped transport is reconnected (a few
//! tries, with backoff) and a query retried once; an action is never retried (it may have
//! run), and a device that stays away is [`EmulatorError::Unavailable`], which fails the
//! worker: the supervisor restarts it on a fresh connection and the episode is retried.
//!
//! Observations: the framebuffer service (raw pixels, the fast path), falling back to
//! `screencap -p`; taken again until two consecutive frames agree (bounded); the UI tree from
//! `uiautomator dump`; the foreground from `dumpsys window`. Actions are single shell
//! commands ([`escape`] for text), so an action is one step on the device.

use std::net::{SocketAddr, SocketAddrV4};
use std::sync::Arc;
use std::time::{Duration, Instant};

use adb_client::server::ADBServer;
use adb_client::server_device::ADBServerDevice;
use adb_client::tcp::ADBTcpDevice;
use adb_client::{ADBDeviceExt, RustADBError};

use crate::action::{Action, Point, ScrollDirection};
use crate::emulator::chaos::{ChaosConfig, ChaosEnv};
use crate::emulator::env::{EmulatorError, Env, StepOutcome, TaskJudge};
use crate::emulator::sim::apps::{App, Realism};
use crate::emulator::sim::{tasks, SimConfig, SimWorld};
use crate::error::BoxError;
use crate::observation::{Bounds, Observation, UiElement};
use crate::rollout::EnvFactory;
use crate::task::{StateProbe, TaskInstance, Verdict};

#[cfg(test)]
mod e2e;
pub mod escape;
pub mod probe;
pub mod reset;
pub mod uitree;

pub use reset::ResetMode;

/// The adb server's default address.
pub const DEFAULT_SERVER: &str = "127.0.0.1:5037";

/// How a device is reached.
#[derive(Clone, Debug, PartialEq)]
pub enum Transport {
    /// Through an adb server, by serial (`emulator-5554`, `127.0.0.1:7555`). A `host:port`
    /// serial the server does not list yet is `adb connect`ed first.
    Server {
        server: SocketAddrV4,
        serial: String,
    },
    /// adb_client's own TCP transport to the device's adbd, no server involved.
    Direct { addr: SocketAddr },
}

impl std::fmt::Display for Transport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Transport::Server { server, serial } => write!(f, "{serial} via adb server {server}"),
            Transport::Direct { addr } => write!(f, "{addr} (direct TCP)"),
        }
    }
}

/// Which screenshot path to use.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Capture {
    /// The framebuffer service, falling back to `screencap -p` if the device refuses it.
    Framebuffer,
    /// Always `screencap -p` (PNG over `exec:`).
    Screencap,
}

#[derive(Clone, Debug, PartialEq)]
pub struct AdbConfig {
    pub transport: Transport,
    /// Deadline of one device call.
    pub call_timeout: Duration,
    /// Connection attempts after a drop, and the first backoff (doubling).
    pub reconnect_tries: u32,
    pub reconnect_backoff: Duration,
    /// Extra frames taken while the screen keeps changing, and the pause between them.
    pub settle_frames: u32,
    pub settle_interval: Duration,
    pub capture: Capture,
    pub reset: ResetMode,
    /// The SimWorld realism whose task generator says what a task's initial settings are
    /// (the `clear` reset writes them).
    pub realism: Realism,
    /// The private key a direct TCP connection signs AUTH with [default: ~/.android/adbkey, as
    /// adb; adb_client makes up a throwaway key when that is missing].
    pub adb_key: Option<std::path::PathBuf>,
}

impl AdbConfig {
    pub fn new(transport: Transport) -> AdbConfig {
        AdbConfig {
            transport,
            call_timeout: Duration::from_secs(10),
            reconnect_tries: 3,
            reconnect_backoff: Duration::from_millis(100),
            settle_frames: 3,
            settle_interval: Duration::from_millis(0),
            capture: Capture::Framebuffer,
            reset: ResetMode::Auto,
            realism: Realism::default(),
            adb_key: None,
        }
    }
}

type Device = Arc<dyn ADBDeviceExt + Send + Sync>;

fn dev_err(op: &'static str, detail: impl Into<String>) -> EmulatorError {
    EmulatorError::device(op, detail)
}

/// What a call on an adb thread reports: what failed, and adb_client's error beneath it.
struct Failure {
    detail: String,
    source: Option<BoxError>,
}

impl Failure {
    /// `e` in `context`: the message quotes it and the error keeps it as its source.
    fn of(context: impl std::fmt::Display, e: RustADBError) -> Failure {
        Failure {
            detail: format!("{context}: {e}"),
            source: Some(Box::new(e)),
        }
    }
}

impl From<String> for Failure {
    fn from(detail: String) -> Failure {
        Failure {
            detail,
            source: None,
        }
    }
}

impl From<RustADBError> for Failure {
    fn from(e: RustADBError) -> Failure {
        Failure {
            detail: e.to_string(),
            source: Some(Box::new(e)),
        }
    }
}

/// Runs `f` on its own thread and waits at most `timeout` (adb_client's reads have no
/// deadline of their own).
fn with_deadline<T: Send + 'static>(
    op: &'static str,
    timeout: Duration,
    f: impl FnOnce() -> Result<T, Failure> + Send + 'static,
) -> Result<T, EmulatorError> {
    let (tx, rx) = std::sync::mpsc::sync_channel(1);
    std::thread::Builder::new()
        .name(format!("adb-{op}"))
        .spawn(move || {
            let _ = tx.send(f());
        })
        .map_err(|e| EmulatorError::Device {
            op,
            detail: format!("spawning its thread: {e}"),
            source: Some(Box::new(e)),
        })?;
    match rx.recv_timeout(timeout) {
        Ok(Ok(t)) => Ok(t),
        Ok(Err(Failure { detail, source })) => Err(EmulatorError::Device { op, detail, source }),
        Err(_) => Err(EmulatorError::Timeout {
            op,
            ms: timeout.as_millis() as u64,
        }),
    }
}

/// What to do about a device that has not accepted this host's key.
const UNAUTHORIZED_HINT: &str = "add the host's adbkey.pub to the device's adb_keys (`segactl simdevice --adb-keys FILE`), or accept the prompt on the phone";

fn unauthorized(serial: &str, server: SocketAddrV4) -> String {
    format!("device {serial} is unauthorized: it refused adb server {server}'s key (the server's ~/.android/adbkey.pub); {UNAUTHORIZED_HINT}")
}

/// Opens `serial` through the adb server at `server`, `adb connect`ing a `host:port` serial
/// the server does not list as a device yet.
fn open_server(server: SocketAddrV4, serial: String) -> Result<Device, Failure> {
    let mut s = ADBServer::new(server);
    let listed = s
        .devices()
        .map_err(|e| Failure::of(format_args!("adb server {server} does not answer"), e))?;
    let state = listed
        .iter()
        .find(|d| d.identifier == serial)
        .map(|d| d.state.to_string());
    if state.as_deref() != Some("device") {
        match serial.parse::<SocketAddrV4>() {
            Ok(addr) => {
                // A stale offline entry would keep the reconnect from happening.
                if state.is_some() {
                    let _ = s.disconnect_device(addr);
                }
                s.connect_device(addr).map_err(|e| {
                    if e.to_string().contains("failed to authenticate") {
                        Failure {
                            detail: unauthorized(&serial, server),
                            source: Some(Box::new(e)),
                        }
                    } else {
                        Failure::of(format_args!("adb connect {addr}"), e)
                    }
                })?;
                let now = s.devices().map_err(|e| {
                    Failure::of(format_args!("adb server {server} does not answer"), e)
                })?;
                if now
                    .iter()
                    .any(|d| d.identifier == serial && d.state.to_string() == "unauthorized")
                {
                    return Err(unauthorized(&serial, server).into());
                }
            }
            Err(_) if state.as_deref() == Some("unauthorized") => {
                return Err(unauthorized(&serial, server).into())
            }
            Err(_) => {
                return Err(format!(
                    "device {serial} is {} on adb server {server}",
                    state.as_deref().unwrap_or("not listed")
                )
                .into())
            }
        }
    }
    let d: Device = Arc::new(ADBServerDevice::new(serial, Some(server)));
    Ok(d)
}

/// Opens the device (and for a server transport, `adb connect`s a `host:port` serial).
fn connect(
    t: &Transport,
    key: Option<&std::path::Path>,
    timeout: Duration,
) -> Result<Device, EmulatorError> {
    let key = key.map(std::path::Path::to_path_buf);
    let direct = match t {
        Transport::Direct { addr } => Some(*addr),
        Transport::Server { .. } => None,
    };
    let t = t.clone();
    let opened = with_deadline("connect", timeout, move || match t {
        Transport::Server { server, serial } => open_server(server, serial),
        Transport::Direct { addr } => {
            let d = match key {
                Some(k) => ADBTcpDevice::new_with_custom_private_key(addr, k),
                None => ADBTcpDevice::new(addr),
            }
            .map_err(|e| Failure::of(addr, e))?;
            let d: Device = Arc::new(d);
            Ok(d)
        }
    });
    match (opened, direct) {
        // adb_client waits for a CNXN that a device asking for AUTH never sends to an unknown
        // key, so from here an unauthorized device looks like a slow one.
        (Err(EmulatorError::Timeout { ms, .. }), Some(addr)) => Err(dev_err(
            "connect",
            format!(
                "{addr} did not complete the adb handshake in {ms} ms: a device that asks for AUTH and does not know this host's key (~/.android/adbkey) leaves it unauthorized; {UNAUTHORIZED_HINT}"
            ),
        )),
        (r, _) => r,
    }
}

/// What the last settled look at the screen found.
#[derive(Clone)]
struct Seen {
    obs: Observation,
    tree: Vec<UiElement>,
}

/// An adb-driven device.
pub struct AdbEnv {
    cfg: AdbConfig,
    device: Option<Device>,
    size: (u32, u32),
    /// Set when the framebuffer service failed once: use `screencap -p` from then on.
    framebuffer_broken: bool,
    task: Option<TaskInstance>,
    steps: u32,
    done: bool,
    started: Instant,
    seen: Option<Seen>,
    /// The current observation is stale (an action ran since).
    stale: bool,
}

impl AdbEnv {
    /// Connects and reads the screen size.
    pub fn connect(cfg: AdbConfig) -> Result<AdbEnv, EmulatorError> {
        let mut env = AdbEnv {
            device: None,
            size: (0, 0),
            framebuffer_broken: cfg.capture == Capture::Screencap,
            cfg,
            task: None,
            steps: 0,
            done: false,
            started: Instant::now(),
            seen: None,
            stale: true,
        };
        env.reconnect()?;
        let out = env.shell("wm size", "wm size", true)?;
        env.size = parse_wm_size(&out)
            .ok_or_else(|| dev_err("wm size", format!("unexpected answer {out:?}")))?;
        if env.cfg.reset == ResetMode::Auto {
            let maker = env.shell("getprop", "getprop ro.product.manufacturer", true)?;
            env.cfg.reset = if maker.trim() == "SimWorld" {
                ResetMode::SimWorld
            } else {
                ResetMode::Clear
            };
        }
        Ok(env)
    }

    pub fn screen_size(&self) -> (u32, u32) {
        self.size
    }

    /// The reset in use (`auto` resolved).
    pub fn reset_mode(&self) -> &ResetMode {
        &self.cfg.reset
    }

    /// `clear`: home, force-stop and clear the task's apps, write its initial settings, and
    /// check that the device now holds them.
    fn clear(&mut self, task: &TaskInstance) -> Result<(), EmulatorError> {
        let template = tasks::find(&task.template)
            .ok_or_else(|| EmulatorError::UnknownTask(task.template.clone()))?;
        let (initial, _) = tasks::generate(template, task.seed, &self.cfg.realism);
        self.shell(
            "reset",
            &reset::clear_script(task, &initial.settings),
            false,
        )?;
        self.stale = true;
        let seen = self.current()?;
        let out = self.shell("probe", &probe::script(), true)?;
        let device = probe::parse(&out, &seen.tree, seen.obs.time_ms)
            .map_err(|e| EmulatorError::device_from("probe", "the state probe's output", e))?
            .device;
        let off = reset::settings_mismatch(&device.settings, &initial.settings);
        if !off.is_empty() {
            return Err(dev_err(
                "reset",
                format!(
                    "after the `clear` reset the device does not hold the initial state of {} (seed {}): {}",
                    task.template,
                    task.seed,
                    off.join("; ")
                ),
            ));
        }
        Ok(())
    }

    /// `snapshot:NAME`: `avd snapshot load NAME` on the emulator console, as `adb emu` sends it.
    fn load_snapshot(&mut self, name: &str) -> Result<(), EmulatorError> {
        let console = reset::console_addr(&self.cfg.transport).map_err(|e| dev_err("reset", e))?;
        let cmd = format!("avd snapshot load {name}");
        with_deadline("snapshot load", self.cfg.call_timeout, move || {
            let mut emu = adb_client::emulator::ADBEmulatorDevice::new(
                format!("emulator-{}", console.port()),
                Some(*console.ip()),
            )?;
            emu.send_raw_command(&cmd).map_err(|e| {
                Failure::of(format_args!("emulator console {console} (token from ~/.emulator_console_auth_token): `{cmd}`"), e)
            })
        })?;
        Ok(())
    }

    fn reconnect(&mut self) -> Result<(), EmulatorError> {
        self.device = None;
        let mut backoff = self.cfg.reconnect_backoff;
        let mut last = None;
        for attempt in 0..self.cfg.reconnect_tries.max(1) {
            if attempt > 0 {
                std::thread::sleep(backoff);
                backoff *= 2;
            }
            match connect(
                &self.cfg.transport,
                self.cfg.adb_key.as_deref(),
                self.cfg.call_timeout,
            ) {
                Ok(d) => {
                    self.device = Some(d);
                    return Ok(());
                }
                Err(e) => last = Some(e),
            }
        }
        Err(EmulatorError::Unavailable(format!(
            "{}: {}",
            self.cfg.transport,
            last.map_or_else(String::new, |e| e.to_string())
        )))
    }

    /// Runs one device call; on a transport failure reconnects and, if `idempotent`, retries
    /// once.
    fn call<T: Send + 'static>(
        &mut self,
        op: &'static str,
        idempotent: bool,
        f: impl Fn(&Device) -> Result<T, Failure> + Send + Sync + Clone + 'static,
    ) -> Result<T, EmulatorError> {
        for attempt in 0..2 {
            if self.device.is_none() {
                self.reconnect()?;
            }
            let d = self.device.clone().ok_or(EmulatorError::NotReset)?;
            let g = f.clone();
            match with_deadline(op, self.cfg.call_timeout, move || g(&d)) {
                Ok(t) => return Ok(t),
                Err(e) => {
                    tracing::warn!(transport = %self.cfg.transport, "adb {op} failed: {e}");
                    self.device = None;
                    if !idempotent || attempt == 1 {
                        // Tell a dead device from a failed command: can we reach it at all?
                        self.reconnect()?;
                        return Err(e);
                    }
                }
            }
        }
        unreachable!("the loop returns")
    }

    /// Runs a shell command line built by this module (never raw model text) and returns its
    /// output; a non-zero exit status is an error carrying the output.
    fn shell(
        &mut self,
        op: &'static str,
        cmd: &str,
        idempotent: bool,
    ) -> Result<String, EmulatorError> {
        let line = format!("{cmd}; echo @@rc=$?");
        let out = self.call(op, idempotent, move |d| {
            let mut buf = Vec::new();
            d.shell_command(&line, Some(&mut buf), None)?;
            Ok(buf)
        })?;
        let text = String::from_utf8_lossy(&out).replace("\r\n", "\n");
        let (body, rc) = match text.rfind("@@rc=") {
            Some(i) => (
                text[..i].to_string(),
                text[i + 5..].trim().parse::<i32>().ok(),
            ),
            None => (text.clone(), None),
        };
        match rc {
            Some(0) => Ok(body),
            Some(rc) => Err(dev_err(op, format!("`{cmd}` exited {rc}: {}", body.trim()))),
            None => Err(dev_err(
                op,
                format!("`{cmd}`: the device closed the stream early: {text:?}"),
            )),
        }
    }

    fn frame(&mut self) -> Result<image::RgbaImage, EmulatorError> {
        if !self.framebuffer_broken {
            match self.call("framebuffer", true, |d| Ok(d.framebuffer_inner()?)) {
                Ok(img) => return Ok(img),
                Err(e @ EmulatorError::Unavailable(_)) => return Err(e),
                Err(e) => {
                    tracing::warn!(
                        "framebuffer service failed ({e}); falling back to screencap -p"
                    );
                    self.framebuffer_broken = true;
                }
            }
        }
        self.screencap()
    }

    /// `screencap -p`, base64-encoded on the device: a shell stream may run through a PTY
    /// (shell v1 on real devices turns `\n` into `\r\n`), and adb_client's `exec` closes
    /// the stream as soon as its (empty) stdin ends, which can cut the output short.
    pub fn screencap(&mut self) -> Result<image::RgbaImage, EmulatorError> {
        let text = self.shell("screencap", "screencap -p | base64", true)?;
        let b64: String = text.chars().filter(|c| !c.is_whitespace()).collect();
        let png =
            base64::Engine::decode(&base64::engine::general_purpose::STANDARD, b64.as_bytes())
                .map_err(|e| EmulatorError::device_from("screencap", "not base64", e))?;
        image::load_from_memory_with_format(&png, image::ImageFormat::Png)
            .map(|i| i.to_rgba8())
            .map_err(|e| {
                EmulatorError::device_from(
                    "screencap",
                    format_args!("not a PNG ({} bytes)", png.len()),
                    e,
                )
            })
    }

    /// The framebuffer service once (for the benchmark).
    pub fn framebuffer(&mut self) -> Result<image::RgbaImage, EmulatorError> {
        self.call("framebuffer", true, |d| Ok(d.framebuffer_inner()?))
    }

    /// A frame once the screen stops changing (at most `settle_frames` extra frames).
    fn settled_frame(&mut self) -> Result<image::RgbaImage, EmulatorError> {
        let mut frame = self.frame()?;
        for _ in 0..self.cfg.settle_frames {
            if !self.cfg.settle_interval.is_zero() {
                std::thread::sleep(self.cfg.settle_interval);
            }
            let next = self.frame()?;
            if next == frame {
                return Ok(frame);
            }
            frame = next;
        }
        tracing::debug!(
            "screen still changing after {} frames",
            self.cfg.settle_frames
        );
        Ok(frame)
    }

    fn look(&mut self) -> Result<Seen, EmulatorError> {
        let frame = self.settled_frame()?;
        let out = self.shell(
            "uiautomator dump",
            "uiautomator dump /sdcard/window_dump.xml && cat /sdcard/window_dump.xml; echo @@focus; dumpsys window | grep mCurrentFocus",
            true,
        )?;
        let (dump, focus) = out.split_once("@@focus").unwrap_or((&out, ""));
        let tree = uitree::parse(dump)
            .map_err(|e| EmulatorError::device_from("uiautomator dump", "the window dump", e))?;
        let foreground = probe::parse_focus(focus).and_then(|(p, _)| probe::foreground_of(&p));
        let obs = Observation {
            screenshot: Arc::new(frame),
            ui: Some(Arc::new(tree.clone())),
            foreground,
            time_ms: self.started.elapsed().as_millis() as u64,
        };
        Ok(Seen { obs, tree })
    }

    fn current(&mut self) -> Result<Seen, EmulatorError> {
        match &self.seen {
            Some(s) if !self.stale => Ok(s.clone()),
            _ => {
                let s = self.look()?;
                self.seen = Some(s.clone());
                self.stale = false;
                Ok(s)
            }
        }
    }

    fn px(&self, p: Point) -> (u32, u32) {
        p.to_pixels(self.size.0, self.size.1)
    }

    /// The swipe for a scroll: along the given path, else through the middle of the scrollable
    /// container under `at` (or the largest one on screen, or the screen).
    fn swipe_for(
        &self,
        direction: ScrollDirection,
        at: Option<Point>,
        from: Option<Point>,
        to: Option<Point>,
    ) -> String {
        if let (Some(f), Some(t)) = (from, to) {
            let ((x1, y1), (x2, y2)) = (self.px(f), self.px(t));
            return format!("input swipe {x1} {y1} {x2} {y2} 300");
        }
        let (w, h) = self.size;
        let screen = Bounds::new(0, 0, w as i32, h as i32);
        let tree = self.seen.as_ref().map_or(&[][..], |s| s.tree.as_slice());
        let scrollables = tree.iter().filter(|e| e.scrollable && !e.bounds.is_empty());
        let target = match at.or(from) {
            Some(p) => {
                let (x, y) = self.px(p);
                scrollables
                    .filter(|e| e.bounds.contains(x as i32, y as i32))
                    .min_by_key(|e| e.bounds.area())
                    .map(|e| e.bounds)
            }
            None => scrollables
                .max_by_key(|e| e.bounds.area())
                .map(|e| e.bounds),
        }
        .unwrap_or(screen);
        let (cx, cy) = target.center();
        let (l, t) = (target.left, target.top);
        let (bw, bh) = (target.width(), target.height());
        let (x1, y1, x2, y2) = match direction {
            ScrollDirection::Down => (cx, t + bh * 3 / 4, cx, t + bh / 4),
            ScrollDirection::Up => (cx, t + bh / 4, cx, t + bh * 3 / 4),
            ScrollDirection::Right => (l + bw * 3 / 4, cy, l + bw / 4, cy),
            ScrollDirection::Left => (l + bw / 4, cy, l + bw * 3 / 4, cy),
        };
        format!("input swipe {x1} {y1} {x2} {y2} 300")
    }

    /// The one device command for an action (`None`: nothing to send).
    fn command_for(&self, action: &Action) -> Option<String> {
        Some(match action {
            Action::Click { x, y } => {
                let (px, py) = self.px(Point::new(*x, *y));
                format!("input tap {px} {py}")
            }
            Action::LongPress { x, y } => {
                let (px, py) = self.px(Point::new(*x, *y));
                format!("input swipe {px} {py} {px} {py} 1000")
            }
            Action::Scroll {
                direction,
                at,
                from,
                to,
            } => self.swipe_for(*direction, *at, *from, *to),
            // Only packages from the app table reach the device: the model's app name is a
            // lookup key, never part of the command.
            Action::OpenApp { app } => {
                let pkg = App::find(app)?.package();
                format!("monkey -p {pkg} -c android.intent.category.LAUNCHER 1")
            }
            Action::InputText { text } => escape::type_command(text),
            Action::NavigateHome => "input keyevent 3".into(),
            Action::NavigateBack => "input keyevent 4".into(),
            Action::Wait => "sleep 1".into(),
            Action::Complete { .. } | Action::Impossible => return None,
        })
    }
}

fn parse_wm_size(out: &str) -> Option<(u32, u32)> {
    // `Override size:` (if any) is what apps see and what input coordinates use.
    let line = out
        .lines()
        .find(|l| l.starts_with("Override size:"))
        .or_else(|| out.lines().find(|l| l.starts_with("Physical size:")))?;
    let (w, h) = line.split(':').nth(1)?.trim().split_once('x')?;
    Some((w.trim().parse().ok()?, h.trim().parse().ok()?))
}

impl Env for AdbEnv {
    fn reset(&mut self, task: &TaskInstance) -> Result<Observation, EmulatorError> {
        match self.cfg.reset.clone() {
            ResetMode::Auto => unreachable!("resolved in AdbEnv::connect"),
            ResetMode::SimWorld => {
                let cmd = format!(
                    "simworld load {} {}",
                    escape::quote(&task.template),
                    task.seed
                );
                self.shell("reset", &cmd, true)?;
            }
            ResetMode::Snapshot(name) => self.load_snapshot(&name)?,
            ResetMode::Clear => self.clear(task)?,
        }
        self.task = Some(task.clone());
        self.steps = 0;
        self.done = false;
        self.started = Instant::now();
        self.stale = true;
        self.seen = None;
        self.observe()
    }

    fn observe(&mut self) -> Result<Observation, EmulatorError> {
        Ok(self.current()?.obs)
    }

    fn step(&mut self, action: &Action) -> Result<StepOutcome, EmulatorError> {
        let task = self.task.clone().ok_or(EmulatorError::NotReset)?;
        if self.done {
            return Err(EmulatorError::EpisodeOver);
        }
        let t0 = Instant::now();
        let before = self.current()?.obs.screenshot;
        let effective = match self.command_for(action) {
            Some(cmd) => {
                self.shell("step", &cmd, false)?;
                self.stale = true;
                let after = self.current()?;
                *after.obs.screenshot != *before
            }
            None => !matches!(action, Action::OpenApp { .. }),
        };
        self.steps += 1;
        self.done = action.is_terminal() || self.steps >= task.step_budget;
        Ok(StepOutcome {
            effective,
            done: self.done,
            elapsed_ms: t0.elapsed().as_millis() as u64,
        })
    }

    fn probe(&mut self) -> Result<StateProbe, EmulatorError> {
        let seen = self.current()?;
        let out = self.shell("probe", &probe::script(), true)?;
        probe::parse(&out, &seen.tree, seen.obs.time_ms)
            .map_err(|e| EmulatorError::device_from("probe", "the state probe's output", e))
    }

    fn close(&mut self) -> Result<(), EmulatorError> {
        self.device = None;
        self.task = None;
        Ok(())
    }
}

/// Judges tasks on adb probes: SimWorld's checks for the [`probe::SUPPORTED`] templates, an
/// error for the rest (never a verdict made up from a probe that lacks what the check reads).
pub struct AdbJudge {
    sim: SimWorld,
}

impl AdbJudge {
    pub fn new(sim: SimConfig) -> AdbJudge {
        AdbJudge {
            sim: SimWorld::new(sim),
        }
    }
}

impl TaskJudge for AdbJudge {
    fn judge(
        &self,
        task: &TaskInstance,
        before: &StateProbe,
        after: &StateProbe,
        answer: Option<&str>,
    ) -> Result<Verdict, EmulatorError> {
        if !probe::is_supported(&task.template) {
            return Err(dev_err(
                "judge",
                format!(
                    "task {} is unsupported on adb: its check reads app data adb cannot probe",
                    task.template
                ),
            ));
        }
        self.sim.judge(task, before, after, answer)
    }
}

/// One worker per device.
pub struct AdbFactory {
    /// One config per device; worker `slot` drives device `slot % len`.
    pub devices: Vec<AdbConfig>,
    /// The SimWorld configuration whose task checks judge the episodes.
    pub sim: SimConfig,
    /// How long a (re)started worker waits for its device to come back.
    pub wait_for_device: Duration,
    /// Seeded faults injected around the device (`--chaos`), as on SimWorld.
    pub chaos: ChaosConfig,
}

impl EnvFactory for AdbFactory {
    fn env(&self, slot: usize, incarnation: u32) -> Result<Box<dyn Env>, EmulatorError> {
        let cfg = self
            .devices
            .get(slot % self.devices.len().max(1))
            .cloned()
            .map(|c| AdbConfig {
                realism: self.sim.realism.clone(),
                ..c
            })
            .ok_or_else(|| EmulatorError::Unavailable("no adb devices configured".into()))?;
        let deadline = Instant::now() + self.wait_for_device;
        loop {
            match AdbEnv::connect(cfg.clone()) {
                Ok(env) if self.chaos.is_active() => {
                    let stream = ((slot as u64) << 32) | u64::from(incarnation);
                    return Ok(Box::new(ChaosEnv::new(env, self.chaos.clone(), stream)));
                }
                Ok(env) => return Ok(Box::new(env)),
                Err(e) if Instant::now() >= deadline => return Err(e),
                Err(e) => {
                    tracing::info!("waiting for {}: {e}", cfg.transport);
                    std::thread::sleep(Duration::from_millis(200));
                }
            }
        }
    }

    fn judge(&self) -> Box<dyn TaskJudge + Send> {
        Box::new(AdbJudge::new(self.sim.clone()))
    }

    /// A device cannot be replayed: sub-goals are judged on the episode's per-step probes.
    fn hindsight(&self) -> crate::verifier::hindsight::Hindsight {
        crate::verifier::hindsight::Hindsight::Probes(self.sim.clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_wm_size() {
        assert_eq!(
            parse_wm_size("Physical size: 1080x2400\n"),
            Some((1080, 2400))
        );
        assert_eq!(
            parse_wm_size("Physical size: 1440x3120\nOverride size: 1080x2340\n"),
            Some((1080, 2340))
        );
        assert_eq!(parse_wm_size("wm: not found"), None);
    }

    #[test]
    fn a_failed_connect_keeps_adb_clients_error_as_its_source() {
        // A port nothing listens on: the adb server "does not answer".
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let t = Transport::Server {
            server: SocketAddrV4::new(std::net::Ipv4Addr::LOCALHOST, port),
            serial: "emulator-5554".into(),
        };
        let err = connect(&t, None, Duration::from_secs(10))
            .err()
            .expect("nothing listens there");
        assert!(err.to_string().contains("does not answer"), "{err}");
        let source = std::error::Error::source(&err).expect("the cause is kept");
        assert!(
            source.downcast_ref::<RustADBError>().is_some(),
            "{source:?}"
        );
        // A failure with nothing underneath has no source.
        assert!(std::error::Error::source(&dev_err("judge", "unsupported")).is_none());
    }
}
