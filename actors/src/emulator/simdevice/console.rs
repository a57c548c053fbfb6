//! The emulator console, as the Android emulator serves it on the port below its adbd
//! (`emulator-5554`: console 5554, adb 5555): a line protocol that `adb emu …` and adb_client's
//! `ADBEmulatorDevice` speak. The client reads a five-line banner, authenticates with the token
//! in `~/.emulator_console_auth_token` (`auth TOKEN`), then sends commands; every answer ends
//! with `OK` or a `KO: …` line.
//!
//! Served here: `auth`, `help`, `ping`, `quit`/`exit`, `avd name|status`, and `avd snapshot
//! list|save|load|delete` over whole-device snapshots of the simulated phone, so a reset by
//! `emu avd snapshot load NAME` runs end to end as on an emulator.

use std::io::{self, BufRead, BufReader, Write};
use std::net::{TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::sync::Arc;

use base64::Engine;

use super::{lock, Shared, SimDeviceError};

/// Where the emulator's token lives (`$HOME/.emulator_console_auth_token`).
pub fn default_token_file() -> Option<PathBuf> {
    std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".emulator_console_auth_token"))
}

/// Reads the console token, creating the file with a fresh random token when it is missing
/// (what the emulator does on its first start).
pub fn load_or_create_token(path: &Path) -> Result<String, SimDeviceError> {
    let bad = |detail: String| SimDeviceError::ConsoleToken {
        path: path.to_path_buf(),
        detail,
    };
    match std::fs::read_to_string(path) {
        Ok(t) if t.trim().is_empty() => Err(bad(
            "the file is empty (an empty token would turn authentication off)".into(),
        )),
        Ok(t) => Ok(t.trim().to_string()),
        Err(e) if e.kind() == io::ErrorKind::NotFound => {
            let token =
                base64::engine::general_purpose::STANDARD.encode(rand::random::<[u8; 12]>());
            std::fs::write(path, &token).map_err(|e| bad(format!("cannot create it: {e}")))?;
            Ok(token)
        }
        Err(e) => Err(bad(format!("cannot read it: {e}"))),
    }
}

pub(super) fn accept_loop(listener: TcpListener, shared: Arc<Shared>, token: Arc<str>) {
    for conn in listener.incoming() {
        if shared.stop.load(Ordering::SeqCst) {
            return;
        }
        let Ok(conn) = conn else { continue };
        let (s, t) = (shared.clone(), token.clone());
        let _ = std::thread::Builder::new()
            .name("simdevice-console".into())
            .spawn(move || {
                if let Err(e) = serve(conn, &s, &t) {
                    tracing::debug!("simdevice console: connection ended: {e}");
                }
            });
    }
}

const UNKNOWN: &str = "KO: unknown command, try 'help'\r\n";

fn serve(conn: TcpStream, shared: &Shared, token: &str) -> io::Result<()> {
    let mut out = conn.try_clone()?;
    let token_path = default_token_file().map_or_else(
        || "~/.emulator_console_auth_token".to_string(),
        |p| p.display().to_string(),
    );
    write!(
        out,
        "Android Console: Authentication required\r\nAndroid Console: type 'auth <auth_token>' to authenticate\r\nAndroid Console: you can find your <auth_token> in \r\n'{token_path}'\r\nOK\r\n"
    )?;
    let mut authed = false;
    for line in BufReader::new(conn).lines() {
        let line = line?;
        let words: Vec<&str> = line.split_whitespace().collect();
        let reply = match words.as_slice() {
            // adb_client sends the token file as is, so a trailing newline there is an empty
            // command here: the emulator ignores those too.
            [] => continue,
            ["quit" | "exit"] => return Ok(()),
            ["auth", given] if *given == token => {
                authed = true;
                "Android Console: type 'help' for a list of commands\r\nOK\r\n".to_string()
            }
            ["auth", ..] => {
                "KO: authentication token does not match ~/.emulator_console_auth_token\r\n"
                    .to_string()
            }
            ["help", ..] => "Android console commands:\r\n\r\n    help|h|?         print a list of commands\r\n    ping             check if the emulator is alive\r\n    avd              control virtual device execution\r\n    quit|exit        quit control session\r\n\r\nOK\r\n".to_string(),
            _ if !authed => UNKNOWN.to_string(),
            ["ping"] => "I am alive!\r\nOK\r\n".to_string(),
            ["avd", rest @ ..] => avd(shared, rest),
            _ => UNKNOWN.to_string(),
        };
        out.write_all(reply.as_bytes())?;
        out.flush()?;
    }
    Ok(())
}

fn avd(shared: &Shared, args: &[&str]) -> String {
    match args {
        ["name"] => "simworld\r\nOK\r\n".into(),
        ["status"] => "virtual device is running\r\nOK\r\n".into(),
        ["snapshot", "list"] => {
            let names: String = lock(&shared.snapshots)
                .keys()
                .map(|n| format!("{n}\r\n"))
                .collect();
            format!("{names}OK\r\n")
        }
        ["snapshot", "save", name] => {
            let snap = lock(&shared.phone).snapshot();
            lock(&shared.snapshots).insert((*name).to_string(), snap);
            "OK\r\n".into()
        }
        ["snapshot", "load", name] => {
            let Some(snap) = lock(&shared.snapshots).get(*name).cloned() else {
                return format!("KO: snapshot '{name}' does not exist\r\n");
            };
            match lock(&shared.phone).restore(&snap) {
                Ok(()) => "OK\r\n".into(),
                Err(e) => format!("KO: snapshot '{name}' could not be loaded: {e}\r\n"),
            }
        }
        ["snapshot", "delete", name] => match lock(&shared.snapshots).remove(*name) {
            Some(_) => "OK\r\n".into(),
            None => format!("KO: snapshot '{name}' does not exist\r\n"),
        },
        ["snapshot", ..] => {
            "KO: bad sub-command, try 'help avd snapshot' (list, save NAME, load NAME, delete NAME)\r\n"
                .into()
        }
        _ => "KO: bad sub-command, try 'help avd'\r\n".into(),
    }
}

#[cfg(test)]
mod tests {
    use std::io::{BufRead, BufReader, Write};
    use std::net::TcpStream;

    use crate::emulator::simdevice::{SimDevice, SimDeviceConfig};

    /// Sends one line and collects the answer up to its `OK` / `KO:` line.
    fn ask(r: &mut BufReader<TcpStream>, w: &mut TcpStream, line: &str) -> String {
        writeln!(w, "{line}").unwrap();
        let mut out = String::new();
        loop {
            let mut l = String::new();
            assert!(
                r.read_line(&mut l).unwrap() > 0,
                "console closed after {out:?}"
            );
            out.push_str(&l);
            if l.trim() == "OK" || l.starts_with("KO:") {
                return out;
            }
        }
    }

    #[test]
    fn console_authenticates_and_loads_snapshots() {
        let dir = std::env::temp_dir().join(format!("segactl-console-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let token_file = dir.join("token");
        let _ = std::fs::remove_file(&token_file);
        let dev = SimDevice::start(SimDeviceConfig {
            listen: "127.0.0.1:0".parse().unwrap(),
            console: Some(token_file.clone()),
            ..SimDeviceConfig::default()
        })
        .unwrap();
        let console = dev.console_addr().unwrap();
        assert_eq!(console.port() + 1, dev.addr().port(), "console below adb");
        let token = std::fs::read_to_string(&token_file).unwrap();
        assert!(token.len() >= 16, "a random token was created: {token:?}");

        let mut w = TcpStream::connect(console).unwrap();
        let mut r = BufReader::new(w.try_clone().unwrap());
        let mut banner = String::new();
        for _ in 0..5 {
            r.read_line(&mut banner).unwrap();
        }
        assert!(banner.contains("Authentication required") && banner.ends_with("OK\r\n"));
        assert!(ask(&mut r, &mut w, "avd snapshot list").starts_with("KO: unknown command"));
        assert!(ask(&mut r, &mut w, "auth wrong").contains("does not match"));
        assert!(ask(&mut r, &mut w, &format!("auth {token}")).ends_with("OK\r\n"));
        assert_eq!(ask(&mut r, &mut w, "ping"), "I am alive!\r\nOK\r\n");

        dev.run("simworld load settings.wifi 4");
        assert_eq!(ask(&mut r, &mut w, "avd snapshot save clean"), "OK\r\n");
        let start = dev.run("settings get global wifi_on").0;
        dev.run("monkey -p com.android.settings 1");
        dev.run(if start == b"1\n" {
            "svc wifi disable"
        } else {
            "svc wifi enable"
        });
        assert_ne!(dev.run("settings get global wifi_on").0, start);
        assert_eq!(ask(&mut r, &mut w, "avd snapshot load clean"), "OK\r\n");
        assert_eq!(dev.run("settings get global wifi_on").0, start, "restored");
        let focus = String::from_utf8(dev.run("dumpsys window").0).unwrap();
        assert!(focus.contains("nexuslauncher"), "home again: {focus}");
        assert!(ask(&mut r, &mut w, "avd snapshot load nope").starts_with("KO: snapshot 'nope'"));
        assert_eq!(ask(&mut r, &mut w, "avd snapshot list"), "clean\r\nOK\r\n");
        writeln!(w, "quit").unwrap();
        let mut rest = String::new();
        assert_eq!(
            r.read_line(&mut rest).unwrap(),
            0,
            "quit closes the session"
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}
