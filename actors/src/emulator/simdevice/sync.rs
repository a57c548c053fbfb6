//! adb's file sync service (`sync:`, AOSP `file_sync_service.cpp` and `file_sync_protocol.h`)
//! over the simulated phone's file system ([`phone::storage`](super::phone::storage)).
//!
//! Requests are an id, a little-endian length and a path of at most 1024 bytes. Served:
//! `STAT` (v1: mode, size, mtime; all zero for a missing path), `STA2`/`LST2` (v2: the whole
//! `stat`, with the errno), `LIST` (`DENT` entries, `.` and `..` included, then `DONE`),
//! `LIS2` (`DNT2`), `RECV` (`DATA` chunks of at most 64 KiB, then `DONE`), `SEND` (`path,mode`,
//! then `DATA` chunks and `DONE` with the mtime; answered `OKAY`), and `QUIT`. Failures are
//! `FAIL` with adbd's texts (`open failed: …`, `couldn't create file: …`) and end the service,
//! as adbd ends it; a refused push still reads the data up to `DONE` first, as adbd does, so the
//! host reads the failure rather than a broken pipe.
//!
//! The device advertises `stat_v2` and `ls_v2` (adb 29 then asks for `STA2`/`LST2`, newer adb
//! for `LIS2` too), not `sendrecv_v2`: `SND2`/`RCV2` are refused like any unknown request.

use std::io::{self, Read, Write};
use std::sync::Mutex;

use super::lock;
use super::phone::storage::{Errno, Parents, Stat};
use super::phone::Phone;

/// The most a `DATA` chunk carries (adb's `SYNC_DATA_MAX`).
pub const SYNC_DATA_MAX: usize = 64 * 1024;
/// The longest path a request may name.
const MAX_PATH: usize = 1024;

/// Serves sync requests from `s` until `QUIT`, the end of the stream, or a failure.
pub fn serve(s: &mut (impl Read + Write), phone: &Mutex<Phone>) -> io::Result<()> {
    loop {
        let Some((id, len)) = header(s)? else {
            return Ok(());
        };
        if len as usize > MAX_PATH {
            fail(s, "path too long")?;
            return s.flush();
        }
        let path = String::from_utf8_lossy(&read_n(s, len as usize)?).into_owned();
        let go_on = match &id {
            b"STAT" => stat_v1(s, phone, &path),
            b"STA2" | b"LST2" => stat_v2(s, phone, &id, &path),
            b"LIST" => list(s, phone, &path, false),
            b"LIS2" => list(s, phone, &path, true),
            b"RECV" => recv(s, phone, &path),
            b"SEND" => receive_push(s, phone, &path),
            b"QUIT" => return s.flush(),
            _ => {
                let code = u32::from_le_bytes(id);
                fail(s, &format!("unknown command {code:08x}")).map(|()| false)
            }
        }?;
        s.flush()?;
        if !go_on {
            return Ok(());
        }
    }
}

/// The next request's id and length, or `None` at the end of the stream.
fn header(s: &mut impl Read) -> io::Result<Option<([u8; 4], u32)>> {
    let mut h = [0u8; 8];
    let mut got = 0;
    while got < h.len() {
        match s.read(&mut h[got..])? {
            0 if got == 0 => return Ok(None),
            0 => return Err(io::ErrorKind::UnexpectedEof.into()),
            n => got += n,
        }
    }
    let id = [h[0], h[1], h[2], h[3]];
    Ok(Some((id, u32::from_le_bytes([h[4], h[5], h[6], h[7]]))))
}

fn read_n(s: &mut impl Read, n: usize) -> io::Result<Vec<u8>> {
    let mut v = vec![0u8; n];
    s.read_exact(&mut v)?;
    Ok(v)
}

fn fail(s: &mut impl Write, message: &str) -> io::Result<()> {
    s.write_all(b"FAIL")?;
    s.write_all(&(message.len() as u32).to_le_bytes())?;
    s.write_all(message.as_bytes())
}

fn stat_v1(s: &mut impl Write, phone: &Mutex<Phone>, path: &str) -> io::Result<bool> {
    let st = lock(phone).fs().stat(path);
    let (mode, size, mtime) = st.map_or((0, 0, 0), |st| (st.mode, st.size as u32, st.mtime as u32));
    s.write_all(b"STAT")?;
    for w in [mode, size, mtime] {
        s.write_all(&w.to_le_bytes())?;
    }
    Ok(true)
}

/// `sync_stat_v2`'s fields after the id (68 bytes), zero but for the error on failure.
fn stat_v2_body(path: &str, st: Result<Stat, Errno>) -> Vec<u8> {
    let mut v = Vec::with_capacity(68);
    let st = match st {
        Ok(st) => st,
        Err(e) => {
            v.extend(e.code().to_le_bytes());
            v.resize(68, 0);
            return v;
        }
    };
    // A stable inode number per path; one device for the whole simulated tree.
    let ino = path.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(0x100_0000_01b3)
    });
    let nlink: u32 = if st.is_dir() { 2 } else { 1 };
    v.extend(0u32.to_le_bytes());
    v.extend(0xfd00u64.to_le_bytes());
    v.extend(ino.to_le_bytes());
    for w in [st.mode, nlink, st.uid, st.gid] {
        v.extend(w.to_le_bytes());
    }
    v.extend(st.size.to_le_bytes());
    for t in [st.mtime, st.mtime, st.mtime] {
        v.extend(t.to_le_bytes());
    }
    v
}

fn stat_v2(s: &mut impl Write, phone: &Mutex<Phone>, id: &[u8; 4], path: &str) -> io::Result<bool> {
    let st = lock(phone).fs().stat(path);
    s.write_all(id)?;
    s.write_all(&stat_v2_body(path, st))?;
    Ok(true)
}

/// `LIST`/`LIS2`. A directory that cannot be opened lists as empty (v1) or, in v2, as nothing
/// but the `DONE`, as adbd answers when `opendir` fails.
fn list(s: &mut impl Write, phone: &Mutex<Phone>, path: &str, v2: bool) -> io::Result<bool> {
    let entries = lock(phone).fs().list(path).unwrap_or_default();
    let base = path.trim_end_matches('/');
    for (name, st) in entries {
        if v2 {
            s.write_all(b"DNT2")?;
            s.write_all(&stat_v2_body(&format!("{base}/{name}"), Ok(st)))?;
        } else {
            s.write_all(b"DENT")?;
            for w in [st.mode, st.size as u32, st.mtime as u32] {
                s.write_all(&w.to_le_bytes())?;
            }
        }
        s.write_all(&(name.len() as u32).to_le_bytes())?;
        s.write_all(name.as_bytes())?;
    }
    s.write_all(b"DONE")?;
    s.write_all(&vec![0u8; if v2 { 72 } else { 16 }])?;
    Ok(true)
}

fn recv(s: &mut impl Write, phone: &Mutex<Phone>, path: &str) -> io::Result<bool> {
    // Read under the lock, sent without it (the host's acknowledgements take their time).
    let read = lock(phone).fs().read(path);
    let data = match read {
        Ok(d) => d,
        Err(Errno::IsDir) => {
            // open(2) of a directory succeeds; the read fails.
            fail(s, &format!("read failed: {}", Errno::IsDir))?;
            return Ok(false);
        }
        Err(e) => {
            fail(s, &format!("open failed: {e}"))?;
            return Ok(false);
        }
    };
    for chunk in data.chunks(SYNC_DATA_MAX) {
        s.write_all(b"DATA")?;
        s.write_all(&(chunk.len() as u32).to_le_bytes())?;
        s.write_all(chunk)?;
    }
    s.write_all(b"DONE")?;
    s.write_all(&0u32.to_le_bytes())?;
    Ok(true)
}

/// `strtoul(…, 0)`: hex with `0x`, octal with a leading `0`, else decimal.
fn parse_mode(text: &str) -> Option<u32> {
    if let Some(hex) = text.strip_prefix("0x").or(text.strip_prefix("0X")) {
        u32::from_str_radix(hex, 16).ok()
    } else if text.len() > 1 && text.starts_with('0') {
        u32::from_str_radix(&text[1..], 8).ok()
    } else {
        text.parse().ok()
    }
}

/// Reads `DATA` chunks up to `DONE`; the bytes (unless `keep` is false) and DONE's mtime.
/// `Err(text)` for a protocol failure (oversized chunk, another id) or a full device.
fn read_upload(s: &mut impl Read, keep: bool) -> io::Result<Result<(Vec<u8>, i64), String>> {
    let mut data = Vec::new();
    loop {
        let Some((id, len)) = header(s)? else {
            return Err(io::ErrorKind::UnexpectedEof.into());
        };
        match &id {
            b"DONE" => return Ok(Ok((data, i64::from(len)))),
            b"DATA" if len as usize <= SYNC_DATA_MAX => {
                let chunk = read_n(s, len as usize)?;
                if keep && data.len() + chunk.len() > super::phone::storage::MAX_FILE_BYTES {
                    return Ok(Err(format!("write failed: {}", Errno::NoSpc)));
                }
                if keep {
                    data.extend(chunk);
                }
            }
            b"DATA" => return Ok(Err("oversize data message".into())),
            _ => return Ok(Err("invalid data message".into())),
        }
    }
}

/// `SEND path,mode`: the file is written on `DONE` and answered `OKAY`.
fn receive_push(s: &mut (impl Read + Write), phone: &Mutex<Phone>, spec: &str) -> io::Result<bool> {
    let Some((path, mode)) = spec.rsplit_once(',') else {
        fail(s, "missing , in ID_SEND")?;
        return Ok(false);
    };
    let mode = parse_mode(mode).unwrap_or(0o644);
    let refused = lock(phone).fs().check_writable(path, Parents::Create).err();
    let upload = read_upload(s, refused.is_none())?;
    let outcome = match (refused, upload) {
        (Some(e), _) => Err(format!("couldn't create file: {e}")),
        (None, Err(text)) => Err(text),
        (None, Ok((data, mtime))) => lock(phone)
            .fs()
            .write(path, data, mode, mtime, Parents::Create)
            .map_err(|e| format!("couldn't create file: {e}")),
    };
    match outcome {
        Ok(()) => {
            s.write_all(b"OKAY")?;
            s.write_all(&0u32.to_le_bytes())?;
            Ok(true)
        }
        Err(text) => {
            fail(s, &text)?;
            Ok(false)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::emulator::sim::apps::Realism;
    use crate::emulator::sim::SimConfig;
    use std::io::Cursor;

    /// Host requests in, device answers out.
    struct Duplex {
        input: Cursor<Vec<u8>>,
        output: Vec<u8>,
    }

    impl Read for Duplex {
        fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
            self.input.read(buf)
        }
    }

    impl Write for Duplex {
        fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
            self.output.write(buf)
        }
        fn flush(&mut self) -> io::Result<()> {
            Ok(())
        }
    }

    fn phone() -> Mutex<Phone> {
        let cfg = SimConfig {
            width: 270,
            height: 600,
            realism: Realism::none(),
        };
        let mut p = Phone::new(cfg, 0);
        p.load("files.delete", 4).unwrap();
        Mutex::new(p)
    }

    fn req(id: &[u8; 4], arg: &[u8]) -> Vec<u8> {
        let mut v = id.to_vec();
        v.extend((arg.len() as u32).to_le_bytes());
        v.extend(arg);
        v
    }

    fn session(phone: &Mutex<Phone>, requests: Vec<u8>) -> Vec<u8> {
        let mut d = Duplex {
            input: Cursor::new(requests),
            output: Vec::new(),
        };
        serve(&mut d, phone).unwrap();
        d.output
    }

    fn push(path: &str, data: &[u8]) -> Vec<u8> {
        let mut v = req(b"SEND", format!("{path},33188").as_bytes());
        v.extend(req(b"DATA", data));
        v.extend(b"DONE");
        v.extend(1_760_000_000u32.to_le_bytes());
        v
    }

    fn word(b: &[u8], at: usize) -> u32 {
        u32::from_le_bytes(b[at..at + 4].try_into().unwrap())
    }

    #[test]
    fn push_stat_list_and_pull_round_trip() {
        let p = phone();
        let mut r = push("/sdcard/Download/notes.txt", b"hello");
        r.extend(req(b"STAT", b"/sdcard/Download/notes.txt"));
        r.extend(req(b"RECV", b"/sdcard/Download/../Download/notes.txt"));
        r.extend(req(b"QUIT", b""));
        let out = session(&p, r);
        assert_eq!(&out[..8], b"OKAY\0\0\0\0");
        assert_eq!(&out[8..12], b"STAT");
        assert_eq!(word(&out, 12), 0o100_660);
        assert_eq!((word(&out, 16), word(&out, 20)), (5, 1_760_000_000));
        assert_eq!(&out[24..], b"DATA\x05\0\0\0helloDONE\0\0\0\0");
        // SimWorld's Files app lists the pushed file.
        let mut guard = lock(&p);
        let w = guard.fs();
        let data = w.data.unwrap();
        assert!(data
            .files_in("Download")
            .iter()
            .any(|f| f.name == "notes.txt"));
        drop(guard);

        let out = session(&p, req(b"LIST", b"/sdcard/Download"));
        let text = String::from_utf8_lossy(&out);
        assert!(
            text.contains("notes.txt") && text.starts_with("DENT"),
            "{text}"
        );
        assert_eq!(&out[out.len() - 20..out.len() - 16], b"DONE");
        let out = session(&p, req(b"LIS2", b"/sdcard/Download"));
        assert_eq!(&out[..4], b"DNT2");
        assert_eq!(word(&out, 72) as usize, 1, "`.` is the first entry");
        assert_eq!(&out[out.len() - 76..out.len() - 72], b"DONE");
    }

    #[test]
    fn refusals_use_adbds_messages_and_end_the_service() {
        let p = phone();
        let mut r = push("/system/bin/sh", b"x");
        r.extend(req(b"STAT", b"/"));
        let out = session(&p, r);
        let msg = b"couldn't create file: Read-only file system";
        assert_eq!(&out[..4], b"FAIL");
        assert_eq!(&out[8..], msg, "the service ends after a failure");

        let out = session(&p, push("/sdcard/../data/evil", b"x"));
        assert!(out.ends_with(b"couldn't create file: Permission denied"));
        let out = session(&p, req(b"RECV", b"/sdcard/none.txt"));
        assert!(out.ends_with(b"open failed: No such file or directory"));
        let out = session(&p, req(b"RECV", b"/sdcard"));
        assert!(out.ends_with(b"read failed: Is a directory"));
        let out = session(&p, req(b"RCV2", b"/sdcard/x"));
        assert!(out.ends_with(b"unknown command 32564352"), "{out:?}");

        let out = session(&p, req(b"STAT", b"/sdcard/../../nothing"));
        assert_eq!(out, b"STAT\0\0\0\0\0\0\0\0\0\0\0\0");
        let out = session(&p, req(b"STA2", b"/nothing"));
        assert_eq!((&out[..4], word(&out, 4), out.len()), (&b"STA2"[..], 2, 72));
        let out = session(&p, req(b"LST2", b"/sdcard"));
        assert_eq!(word(&out, 4), 0);
        assert_eq!(word(&out, 24) & 0o170_000, 0o040_000, "a directory");
        let mut big = req(b"SEND", b"/sdcard/big,420");
        big.extend(req(b"DATA", &vec![0; SYNC_DATA_MAX + 1]));
        assert!(session(&p, big).ends_with(b"oversize data message"));
        assert!(session(&p, req(b"STAT", &[b'a'; 1025])).ends_with(b"path too long"));
    }

    #[test]
    fn modes_parse_as_strtoul_does() {
        assert_eq!(parse_mode("33188"), Some(0o100_644));
        assert_eq!(parse_mode("0644"), Some(0o644));
        assert_eq!(parse_mode("0x1a4"), Some(0o644));
        assert_eq!(parse_mode("0"), Some(0));
    }
}
