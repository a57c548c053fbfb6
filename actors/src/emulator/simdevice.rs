//! `segactl simdevice`: a SimWorld phone served over the ADB transport protocol, so the adb
//! backend is tested end to end where no emulator can run — a real `adb` server (`adb connect
//! 127.0.0.1:7555`) or adb_client's direct TCP transport talks to it as to a phone.
//!
//! Speaks CNXN (no authentication: like an emulator's adbd), OPEN/OKAY/WRTE/CLSE with
//! per-stream flow control, the `shell:` (v1: one output stream, no exit-status channel) and
//! `exec:` services, and `framebuffer:` (version 1, RGBA_8888). It does not advertise
//! `shell_v2`, so clients fall back to v1 as they do on old devices. Commands are answered by
//! [`phone::Phone`] through the [`shell`] interpreter.
//!
//! It listens on loopback by default and refuses ports 5555–5585, which the adb server scans
//! for emulators (a device there would be listed twice). A planned drop ([`DropPlan`]) cuts
//! every connection after N screen actions and refuses new ones for a while, as a phone that
//! reboots or loses its link does.

use std::collections::{BTreeMap, HashMap};
use std::io::{self, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};
use std::sync::mpsc::{self, Sender};
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};
use std::time::{Duration, Instant};

use thiserror::Error;

use crate::emulator::sim::SimConfig;

pub mod auth;
pub mod console;
pub mod phone;
pub mod shell;
mod stream;
pub mod sync;
pub mod wire;

use phone::{Phone, PhoneSnapshot};
use stream::{Stream, StreamEvent};
use wire::{
    Message, A_AUTH, A_CLSE, A_CNXN, A_OKAY, A_OPEN, A_STLS, A_VERSION, A_WRTE, MAX_PAYLOAD,
};

/// Ports the adb server probes for emulators.
pub const EMULATOR_PORTS: std::ops::RangeInclusive<u16> = 5555..=5585;
/// The default listen address.
pub const DEFAULT_LISTEN: &str = "127.0.0.1:7555";

#[derive(Debug, Error)]
pub enum SimDeviceError {
    #[error("port {0} is in 5555–5585, which the adb server scans for emulators (the device would be listed twice): pick another, e.g. 7555")]
    EmulatorPort(u16),
    #[error("cannot listen on {addr}: {source}")]
    Bind { addr: SocketAddr, source: io::Error },
    #[error("the emulator console sits on the port below adb's; port {0} has none")]
    NoConsolePort(u16),
    #[error("adb keys file {}: {detail}", path.display())]
    AdbKeys { path: PathBuf, detail: String },
    #[error("emulator console token file {}: {detail}", path.display())]
    ConsoleToken { path: PathBuf, detail: String },
}

/// Cut every connection after `after_actions` screen actions, then refuse connections for
/// `outage`. Fires once.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DropPlan {
    pub after_actions: u64,
    pub outage: Duration,
}

#[derive(Clone, Debug)]
pub struct SimDeviceConfig {
    pub listen: SocketAddr,
    pub sim: SimConfig,
    /// The suite seed of the task the phone shows before a client loads one.
    pub seed: u64,
    pub drop: Option<DropPlan>,
    /// Serve the emulator console on the port below `listen`'s, authenticating with the token
    /// in this file (created if missing).
    pub console: Option<PathBuf>,
    /// Ask hosts for AUTH and let in only those holding a key in this adb_keys file.
    pub adb_keys: Option<PathBuf>,
}

impl Default for SimDeviceConfig {
    fn default() -> SimDeviceConfig {
        SimDeviceConfig {
            listen: DEFAULT_LISTEN.parse().expect("a valid default address"),
            sim: SimConfig::default(),
            seed: 0,
            drop: None,
            console: None,
            adb_keys: None,
        }
    }
}

struct Shared {
    phone: Mutex<Phone>,
    conns: Mutex<Vec<TcpStream>>,
    down_until: Mutex<Option<Instant>>,
    drop: Mutex<Option<DropPlan>>,
    drops: AtomicU32,
    stop: AtomicBool,
    /// `avd snapshot save` on the console.
    snapshots: Mutex<BTreeMap<String, PhoneSnapshot>>,
    /// The keys a host must sign with (`None`: no AUTH, like an emulator).
    keys: Option<Vec<rsa::RsaPublicKey>>,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(PoisonError::into_inner)
}

impl Shared {
    /// Cuts every connection and refuses new ones for `outage`.
    fn cut(&self, outage: Duration) {
        *lock(&self.down_until) = Some(Instant::now() + outage);
        for c in lock(&self.conns).drain(..) {
            let _ = c.shutdown(std::net::Shutdown::Both);
        }
        self.drops.fetch_add(1, Ordering::SeqCst);
    }

    fn after_command(&self, actions: u64) {
        let fire = {
            let mut plan = lock(&self.drop);
            match *plan {
                Some(p) if actions >= p.after_actions => plan.take(),
                _ => None,
            }
        };
        if let Some(p) = fire {
            tracing::info!(actions, "simdevice: dropping every connection (planned)");
            self.cut(p.outage);
        }
    }

    fn is_down(&self) -> bool {
        lock(&self.down_until).is_some_and(|t| Instant::now() < t)
    }
}

/// A running simulated device; dropping it stops accepting connections.
pub struct SimDevice {
    addr: SocketAddr,
    console: Option<SocketAddr>,
    shared: Arc<Shared>,
}

fn bind(addr: SocketAddr) -> Result<TcpListener, SimDeviceError> {
    TcpListener::bind(addr).map_err(|source| SimDeviceError::Bind { addr, source })
}

fn local(l: &TcpListener, addr: SocketAddr) -> Result<SocketAddr, SimDeviceError> {
    l.local_addr()
        .map_err(|source| SimDeviceError::Bind { addr, source })
}

/// adbd's listener and, when asked, the console's on the port below it (the emulator's
/// pairing, which is how clients find a console from a serial). For port 0, pairs of free
/// ports are tried until one binds.
fn bind_pair(
    listen: SocketAddr,
    console: bool,
) -> Result<(TcpListener, Option<TcpListener>), SimDeviceError> {
    if !console {
        return Ok((bind(listen)?, None));
    }
    let at = |port: u16| SocketAddr::new(listen.ip(), port);
    if listen.port() != 0 {
        let below = listen
            .port()
            .checked_sub(1)
            .filter(|p| *p > 0)
            .ok_or(SimDeviceError::NoConsolePort(listen.port()))?;
        let c = bind(at(below))?;
        return Ok((bind(listen)?, Some(c)));
    }
    let mut last = None;
    for _ in 0..64 {
        let c = bind(at(0))?;
        let port = local(&c, listen)?.port();
        let Some(above) = port.checked_add(1) else {
            continue;
        };
        match bind(at(above)) {
            Ok(l) => return Ok((l, Some(c))),
            Err(e) => last = Some(e),
        }
    }
    Err(last.unwrap_or(SimDeviceError::NoConsolePort(0)))
}

impl SimDevice {
    /// Binds and starts serving on its own threads (blocking I/O, off any async executor).
    pub fn start(cfg: SimDeviceConfig) -> Result<SimDevice, SimDeviceError> {
        if EMULATOR_PORTS.contains(&cfg.listen.port()) {
            return Err(SimDeviceError::EmulatorPort(cfg.listen.port()));
        }
        let token = cfg
            .console
            .as_deref()
            .map(console::load_or_create_token)
            .transpose()?;
        let keys = cfg.adb_keys.as_deref().map(auth::read_keys).transpose()?;
        let (listener, console_listener) = bind_pair(cfg.listen, token.is_some())?;
        let addr = local(&listener, cfg.listen)?;
        let console = console_listener
            .as_ref()
            .map(|c| local(c, cfg.listen))
            .transpose()?;
        let shared = Arc::new(Shared {
            phone: Mutex::new(Phone::new(cfg.sim.clone(), cfg.seed)),
            conns: Mutex::new(Vec::new()),
            down_until: Mutex::new(None),
            drop: Mutex::new(cfg.drop),
            drops: AtomicU32::new(0),
            stop: AtomicBool::new(false),
            snapshots: Mutex::new(BTreeMap::new()),
            keys,
        });
        if let (Some(c), Some(token)) = (console_listener, token) {
            let s = shared.clone();
            let token: Arc<str> = token.into();
            std::thread::Builder::new()
                .name("simdevice-console-accept".into())
                .spawn(move || console::accept_loop(c, s, token))
                .map_err(|source| SimDeviceError::Bind { addr, source })?;
        }
        let s = shared.clone();
        std::thread::Builder::new()
            .name("simdevice-accept".into())
            .spawn(move || accept_loop(listener, s))
            .map_err(|source| SimDeviceError::Bind { addr, source })?;
        Ok(SimDevice {
            addr,
            console,
            shared,
        })
    }

    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// The emulator console's address (adb's port − 1), when served.
    pub fn console_addr(&self) -> Option<SocketAddr> {
        self.console
    }

    /// The `host:port` serial adb gives this device after `adb connect`.
    pub fn serial(&self) -> String {
        self.addr.to_string()
    }

    /// Every simple command the phone has executed.
    pub fn command_log(&self) -> Vec<Vec<String>> {
        lock(&self.shared.phone).log().to_vec()
    }

    /// Screen actions executed so far.
    pub fn actions(&self) -> u64 {
        lock(&self.shared.phone).actions()
    }

    /// How many times the device dropped its connections.
    pub fn drops(&self) -> u32 {
        self.shared.drops.load(Ordering::SeqCst)
    }

    /// Plans a drop (replacing any pending one).
    pub fn plan_drop(&self, plan: DropPlan) {
        *lock(&self.shared.drop) = Some(plan);
    }

    /// Drops every connection now and refuses new ones for `outage`.
    pub fn cut(&self, outage: Duration) {
        self.shared.cut(outage);
    }

    /// Ends an outage early: connections are accepted again.
    pub fn revive(&self) {
        *lock(&self.shared.down_until) = None;
    }

    /// Runs a command line on the phone directly (tests and tools).
    pub fn run(&self, line: &str) -> (Vec<u8>, i32) {
        lock(&self.shared.phone).run(line)
    }

    /// Serves until the process ends (the `segactl simdevice` command).
    pub fn wait(self) {
        loop {
            std::thread::park();
        }
    }
}

impl Drop for SimDevice {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::SeqCst);
        self.shared.cut(Duration::ZERO);
        // Wake the accept loops so they see the stop flag.
        for a in std::iter::once(self.addr).chain(self.console) {
            let _ = TcpStream::connect_timeout(&a, Duration::from_millis(200));
        }
    }
}

fn accept_loop(listener: TcpListener, shared: Arc<Shared>) {
    for conn in listener.incoming() {
        if shared.stop.load(Ordering::SeqCst) {
            return;
        }
        let Ok(conn) = conn else { continue };
        if shared.is_down() {
            drop(conn);
            continue;
        }
        let _ = conn.set_nodelay(true);
        if let Ok(c) = conn.try_clone() {
            lock(&shared.conns).push(c);
        }
        let s = shared.clone();
        let _ = std::thread::Builder::new()
            .name("simdevice-conn".into())
            .spawn(move || {
                if let Err(e) = serve_connection(conn, s) {
                    tracing::debug!("simdevice: connection ended: {e}");
                }
            });
    }
}

type Writer = Arc<Mutex<TcpStream>>;

fn send(w: &Writer, m: &Message) -> io::Result<()> {
    let bytes = m.encode();
    let mut s = lock(w);
    s.write_all(&bytes)?;
    s.flush()
}

/// Sends a fresh `AUTH TOKEN` and returns the token the host must sign.
fn challenge(w: &Writer) -> io::Result<[u8; auth::TOKEN_LEN]> {
    let t = auth::token();
    send(w, &Message::new(A_AUTH, wire::AUTH_TOKEN, 0, t.to_vec()))?;
    Ok(t)
}

fn serve_connection(conn: TcpStream, shared: Arc<Shared>) -> io::Result<()> {
    let mut reader = conn.try_clone()?;
    let writer: Writer = Arc::new(Mutex::new(conn));
    let mut streams: HashMap<u32, Sender<StreamEvent>> = HashMap::new();
    let mut next_id: u32 = 1;
    let mut max_payload = MAX_PAYLOAD as usize;
    let mut version = A_VERSION;
    // The challenge outstanding, while the host is not (yet) authorized.
    let mut token = None;
    let mut authorized = shared.keys.is_none();
    let connected = |version: u32, max_payload: usize| {
        let banner = "device::ro.product.name=simworld;ro.product.model=SimWorld;ro.product.device=simworld;features=fixed_push_mkdir,stat_v2,ls_v2";
        Message::new(
            A_CNXN,
            version,
            max_payload as u32,
            banner.as_bytes().to_vec(),
        )
    };
    loop {
        let m = Message::read_from(&mut reader)?;
        match m.command {
            A_CNXN => {
                max_payload = (m.arg1 as usize).clamp(4096, MAX_PAYLOAD as usize);
                version = m.arg0.min(A_VERSION);
                if authorized {
                    send(&writer, &connected(version, max_payload))?;
                } else {
                    token = Some(challenge(&writer)?);
                }
            }
            A_AUTH if !authorized => {
                let keys = shared.keys.as_deref().unwrap_or(&[]);
                match (m.arg0, token) {
                    (wire::AUTH_SIGNATURE, Some(t)) if auth::verify(keys, &t, &m.payload) => {
                        authorized = true;
                        token = None;
                        send(&writer, &connected(version, max_payload))?;
                    }
                    (wire::AUTH_SIGNATURE, _) => {
                        // Not one of ours: a fresh challenge for the host's next key.
                        token = Some(challenge(&writer)?);
                    }
                    (wire::AUTH_RSAPUBLICKEY, _) => {
                        // A phone would ask its user now; nobody is here to accept, so the
                        // host stays unauthorized until it goes away.
                        let key = String::from_utf8_lossy(&m.payload);
                        let comment = key
                            .trim_end_matches('\0')
                            .split_once(' ')
                            .map_or("", |(_, c)| c);
                        tracing::warn!(
                            "simdevice: refusing an unknown adb key ({comment}); add it to --adb-keys to let this host in"
                        );
                    }
                    (other, _) => {
                        return Err(io::Error::new(
                            io::ErrorKind::InvalidData,
                            format!("AUTH of unknown type {other}"),
                        ))
                    }
                }
            }
            // An unauthorized host's stream traffic is dropped, as adbd drops it.
            A_OPEN | A_OKAY | A_WRTE | A_CLSE if !authorized => {}
            A_OPEN => {
                let remote = m.arg0;
                let service = String::from_utf8_lossy(&m.payload)
                    .trim_end_matches('\0')
                    .to_string();
                let Some(service) = Service::parse(&service) else {
                    // As adbd refuses a service it does not have: CLSE, at once.
                    tracing::debug!(service = service.as_str(), "simdevice: refusing service");
                    send(&writer, &Message::new(A_CLSE, 0, remote, Vec::new()))?;
                    continue;
                };
                let local = next_id;
                next_id = next_id.wrapping_add(1).max(1);
                let (tx, rx) = mpsc::channel();
                streams.insert(local, tx);
                let (w, s) = (writer.clone(), shared.clone());
                std::thread::spawn(move || {
                    let stream = Stream::new(&w, local, remote, max_payload, &rx);
                    if let Err(e) = serve_stream(stream, &s, &service) {
                        tracing::debug!("simdevice: stream {local} ended: {e}");
                    }
                });
            }
            A_OKAY => {
                if let Some(tx) = streams.get(&m.arg1) {
                    let _ = tx.send(StreamEvent::Okay);
                }
            }
            A_WRTE => {
                // The stream acknowledges the data once it takes it; data for a stream that
                // has ended is acknowledged here and dropped.
                let taken = streams
                    .get(&m.arg1)
                    .is_some_and(|tx| tx.send(StreamEvent::Data(m.payload.clone())).is_ok());
                if !taken {
                    send(&writer, &Message::new(A_OKAY, m.arg1, m.arg0, Vec::new()))?;
                }
            }
            A_CLSE => {
                if let Some(tx) = streams.remove(&m.arg1) {
                    let _ = tx.send(StreamEvent::Close);
                }
            }
            A_AUTH | A_STLS => {
                // AUTH once authorized, or STLS, which this device never asks for.
                return Err(io::Error::new(
                    io::ErrorKind::InvalidData,
                    format!("unexpected {} from the host", wire::name(m.command)),
                ));
            }
            other => {
                return Err(io::Error::new(
                    io::ErrorKind::InvalidData,
                    format!("unknown ADB command {:#x}", other),
                ))
            }
        }
    }
}

/// The services this device serves.
enum Service {
    /// `shell:CMD` and `exec:CMD` (v1: one output stream).
    Shell(String),
    Framebuffer,
    Sync,
}

impl Service {
    fn parse(name: &str) -> Option<Service> {
        if let Some(cmd) = name.strip_prefix("shell:").or(name.strip_prefix("exec:")) {
            return Some(Service::Shell(cmd.to_string()));
        }
        match name {
            "framebuffer:" => Some(Service::Framebuffer),
            "sync:" => Some(Service::Sync),
            // Unknown services, and shell v2 (`shell,v2,…:`), which is not advertised.
            _ => None,
        }
    }
}

fn serve_stream(mut stream: Stream<'_>, shared: &Shared, service: &Service) -> io::Result<()> {
    stream.accept()?;
    let served = match service {
        Service::Shell(cmd) if cmd.trim().is_empty() => stream
            .write_all(b"segactl simdevice: interactive shells are not served; pass a command\n"),
        Service::Shell(cmd) => {
            let mut phone = lock(&shared.phone);
            let (out, _status) = phone.run(cmd);
            let actions = phone.actions();
            drop(phone);
            shared.after_command(actions);
            stream.write_all(&out)
        }
        Service::Framebuffer => {
            let img = lock(&shared.phone).framebuffer();
            match img {
                Ok(img) => stream.write_all(&framebuffer_v1(&img)),
                Err(_) => Ok(()),
            }
        }
        Service::Sync => sync::serve(&mut stream, &shared.phone),
    };
    // Closed either way, so the host is not left waiting on a stream that failed.
    let closed = stream.close();
    served.and(closed)
}

/// The framebuffer service's version-1 reply: a header of 12 little-endian words (version,
/// bpp, size, width, height, then offset/length of red, blue, green, alpha) and RGBA pixels.
fn framebuffer_v1(img: &image::RgbaImage) -> Vec<u8> {
    let raw = img.as_raw();
    let mut v = Vec::with_capacity(52 + raw.len());
    for word in [
        1u32,
        32,
        raw.len() as u32,
        img.width(),
        img.height(),
        0,
        8,
        16,
        8,
        8,
        8,
        24,
        8,
    ] {
        v.extend(word.to_le_bytes());
    }
    v.extend_from_slice(raw);
    v
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::emulator::sim::apps::Realism;

    fn device() -> SimDevice {
        SimDevice::start(SimDeviceConfig {
            listen: "127.0.0.1:0".parse().unwrap(),
            sim: SimConfig {
                width: 270,
                height: 600,
                realism: Realism::none(),
            },
            ..SimDeviceConfig::default()
        })
        .unwrap()
    }

    /// A host speaking the transport protocol by hand, with a read deadline.
    fn host(dev: &SimDevice) -> TcpStream {
        let mut c = TcpStream::connect(dev.addr()).unwrap();
        c.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        let banner = b"host::features=stat_v2\0".to_vec();
        Message::new(A_CNXN, A_VERSION, MAX_PAYLOAD, banner)
            .write_to(&mut c)
            .unwrap();
        let m = Message::read_from(&mut c).unwrap();
        assert_eq!(m.command, A_CNXN);
        let banner = String::from_utf8_lossy(&m.payload).into_owned();
        assert!(
            banner.contains("stat_v2") && banner.contains("ls_v2"),
            "{banner}"
        );
        c
    }

    #[test]
    fn unknown_services_are_refused_at_once_and_sync_streams_carry_requests() {
        let dev = device();
        let mut c = host(&dev);
        Message::new(A_OPEN, 7, 0, b"nosuch:thing\0".to_vec())
            .write_to(&mut c)
            .unwrap();
        let m = Message::read_from(&mut c).expect("an answer before the read deadline");
        assert_eq!((m.command, m.arg0, m.arg1), (A_CLSE, 0, 7));

        Message::new(A_OPEN, 8, 0, b"sync:\0".to_vec())
            .write_to(&mut c)
            .unwrap();
        let m = Message::read_from(&mut c).unwrap();
        assert_eq!((m.command, m.arg1), (A_OKAY, 8));
        let local = m.arg0;
        let mut req = b"STAT".to_vec();
        req.extend(7u32.to_le_bytes());
        req.extend(b"/sdcard");
        Message::new(A_WRTE, 8, local, req)
            .write_to(&mut c)
            .unwrap();
        // The device takes the request (OKAY), then answers it (WRTE).
        let m = Message::read_from(&mut c).unwrap();
        assert_eq!((m.command, m.arg0, m.arg1), (A_OKAY, local, 8));
        let m = Message::read_from(&mut c).unwrap();
        assert_eq!(m.command, A_WRTE);
        assert_eq!(&m.payload[..4], b"STAT");
        assert_eq!(
            u32::from_le_bytes(m.payload[4..8].try_into().unwrap()) & 0o170_000,
            0o040_000
        );
        Message::new(A_OKAY, 8, local, Vec::new())
            .write_to(&mut c)
            .unwrap();
        // The host closes; the device answers with its own CLSE, as adbd does.
        Message::new(A_CLSE, 8, local, Vec::new())
            .write_to(&mut c)
            .unwrap();
        let m = Message::read_from(&mut c).unwrap();
        assert_eq!((m.command, m.arg0, m.arg1), (A_CLSE, local, 8));
    }
}
