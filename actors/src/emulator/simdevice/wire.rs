//! The ADB transport protocol's framing (AOSP `protocol.txt`): a 24-byte little-endian header
//! (command, arg0, arg1, payload length, payload checksum, command ^ 0xffffffff) and a payload.
//!
//! adb_client keeps its message types private to the host side, so the device side frames its
//! own messages here.

use std::io::{self, Read, Write};

pub const A_CNXN: u32 = 0x4e58_4e43;
pub const A_AUTH: u32 = 0x4854_5541;
pub const A_OPEN: u32 = 0x4e45_504f;
pub const A_OKAY: u32 = 0x5941_4b4f;
pub const A_CLSE: u32 = 0x4553_4c43;
pub const A_WRTE: u32 = 0x4554_5257;
pub const A_STLS: u32 = 0x534c_5453;

/// The newest protocol version (checksums optional) and the payload size the device accepts.
pub const A_VERSION: u32 = 0x0100_0001;
pub const MAX_PAYLOAD: u32 = 256 * 1024;

/// AUTH message types.
pub const AUTH_TOKEN: u32 = 1;
pub const AUTH_SIGNATURE: u32 = 2;
pub const AUTH_RSAPUBLICKEY: u32 = 3;

/// One transport message.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Message {
    pub command: u32,
    pub arg0: u32,
    pub arg1: u32,
    pub payload: Vec<u8>,
}

impl Message {
    pub fn new(command: u32, arg0: u32, arg1: u32, payload: impl Into<Vec<u8>>) -> Message {
        Message {
            command,
            arg0,
            arg1,
            payload: payload.into(),
        }
    }

    /// The protocol's "crc32", which is a byte sum (hosts before version 0x01000001 check it).
    pub fn checksum(payload: &[u8]) -> u32 {
        payload
            .iter()
            .fold(0u32, |acc, &b| acc.wrapping_add(u32::from(b)))
    }

    pub fn encode(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(24 + self.payload.len());
        for word in [
            self.command,
            self.arg0,
            self.arg1,
            self.payload.len() as u32,
            Message::checksum(&self.payload),
            self.command ^ 0xffff_ffff,
        ] {
            out.extend_from_slice(&word.to_le_bytes());
        }
        out.extend_from_slice(&self.payload);
        out
    }

    pub fn write_to(&self, w: &mut impl Write) -> io::Result<()> {
        w.write_all(&self.encode())?;
        w.flush()
    }

    /// Reads one message; a bad magic or an oversized payload is an `InvalidData` error (the
    /// peer is not speaking ADB), end of stream is `UnexpectedEof`.
    pub fn read_from(r: &mut impl Read) -> io::Result<Message> {
        let mut h = [0u8; 24];
        r.read_exact(&mut h)?;
        let word =
            |i: usize| u32::from_le_bytes([h[i * 4], h[i * 4 + 1], h[i * 4 + 2], h[i * 4 + 3]]);
        let (command, arg0, arg1, len, magic) = (word(0), word(1), word(2), word(3), word(5));
        if magic != command ^ 0xffff_ffff {
            return Err(io::Error::new(
                io::ErrorKind::InvalidData,
                format!("bad ADB header: magic {magic:#x} does not match command {command:#x}"),
            ));
        }
        if len > 16 * 1024 * 1024 {
            return Err(io::Error::new(
                io::ErrorKind::InvalidData,
                format!("ADB payload of {len} bytes is larger than any peer sends"),
            ));
        }
        let mut payload = vec![0u8; len as usize];
        r.read_exact(&mut payload)?;
        Ok(Message {
            command,
            arg0,
            arg1,
            payload,
        })
    }
}

/// A command's four letters, for logs.
pub fn name(command: u32) -> String {
    String::from_utf8_lossy(&command.to_le_bytes()).into_owned()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips_and_rejects_garbage() {
        let m = Message::new(A_WRTE, 3, 9, b"hello".to_vec());
        let bytes = m.encode();
        assert_eq!(&bytes[..4], b"WRTE");
        assert_eq!(Message::read_from(&mut bytes.as_slice()).unwrap(), m);
        let mut bad = bytes.clone();
        bad[20] ^= 1;
        let err = Message::read_from(&mut bad.as_slice()).unwrap_err();
        assert_eq!(err.kind(), io::ErrorKind::InvalidData);
        assert_eq!(name(A_CNXN), "CNXN");
    }
}
