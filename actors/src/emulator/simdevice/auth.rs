//! adb's public-key authentication, device side (AOSP `adbd_auth` and `protocol.txt`).
//!
//! The device answers the host's CNXN with `AUTH TOKEN` (20 random bytes). The host signs
//! the token with each of its keys (PKCS#1 v1.5 over the token as a SHA-1 digest — what
//! OpenSSL's `RSA_sign(NID_sha1, …)` produces) and sends `AUTH SIGNATURE`; a signature that
//! verifies against a key in the device's list (`/data/misc/adb/adb_keys`, here
//! `--adb-keys FILE`) gets the CNXN, anything else a fresh token. When the host runs out of
//! keys it sends `AUTH RSAPUBLICKEY`; a phone would then ask its user, this device has none to
//! ask and leaves the connection unauthorized (`adb devices` shows `unauthorized`).
//!
//! Keys are in adb's format: base64 of `RSAPublicKey` (modulus size in words, n0inv, modulus
//! and R² mod N little-endian, exponent), then a space and a comment (`user@host`).

use std::path::Path;

use base64::Engine;
use rsa::traits::PublicKeyParts;
use rsa::{BigUint, Pkcs1v15Sign, RsaPublicKey};

use super::SimDeviceError;

/// The token length adbd uses.
pub const TOKEN_LEN: usize = 20;
/// adb keys are 2048-bit.
const MODULUS_WORDS: usize = 64;
const MODULUS_BYTES: usize = MODULUS_WORDS * 4;
/// Length of the binary key: words, n0inv, modulus, rr, exponent.
const KEY_BYTES: usize = 4 + 4 + MODULUS_BYTES + MODULUS_BYTES + 4;

/// Parses one adb public key (`BASE64 [comment]`).
pub fn parse_key(line: &str) -> Result<RsaPublicKey, String> {
    let b64 = line
        .split_whitespace()
        .next()
        .ok_or("an empty key")?
        .trim_end_matches('\0');
    let raw = base64::engine::general_purpose::STANDARD
        .decode(b64)
        .map_err(|e| format!("not base64: {e}"))?;
    if raw.len() != KEY_BYTES {
        return Err(format!(
            "{} bytes, but an adb RSA key is {KEY_BYTES}",
            raw.len()
        ));
    }
    let word = |at: usize| u32::from_le_bytes([raw[at], raw[at + 1], raw[at + 2], raw[at + 3]]);
    if word(0) as usize != MODULUS_WORDS {
        return Err(format!(
            "modulus of {} words, but adb keys have {MODULUS_WORDS}",
            word(0)
        ));
    }
    let n = BigUint::from_bytes_le(&raw[8..8 + MODULUS_BYTES]);
    let e = BigUint::from(word(KEY_BYTES - 4));
    RsaPublicKey::new(n, e).map_err(|e| format!("not a usable RSA key: {e}"))
}

/// Writes a public key in adb's format (what `adb keygen` puts in `adbkey.pub`).
pub fn encode_key(key: &RsaPublicKey, comment: &str) -> String {
    let n = key.n();
    let n0 = {
        let b = n.to_bytes_le();
        u32::from_le_bytes([b[0], b[1], b[2], b[3]])
    };
    // n0inv = −1 / N mod 2³²: Newton's iteration doubles the correct low bits each round.
    let mut inv: u32 = 1;
    for _ in 0..5 {
        inv = inv.wrapping_mul(2u32.wrapping_sub(n0.wrapping_mul(inv)));
    }
    let rr = (BigUint::from(1u32) << (2 * MODULUS_BYTES * 8)) % n;
    let pad = |v: &BigUint| {
        let mut b = v.to_bytes_le();
        b.resize(MODULUS_BYTES, 0);
        b
    };
    let e = key.e().to_bytes_le();
    let mut e4 = [0u8; 4];
    e4[..e.len().min(4)].copy_from_slice(&e[..e.len().min(4)]);
    let mut raw = Vec::with_capacity(KEY_BYTES);
    raw.extend((MODULUS_WORDS as u32).to_le_bytes());
    raw.extend(inv.wrapping_neg().to_le_bytes());
    raw.extend(pad(n));
    raw.extend(pad(&rr));
    raw.extend(e4);
    format!(
        "{} {comment}",
        base64::engine::general_purpose::STANDARD.encode(raw)
    )
}

/// Reads an adb_keys file: one key a line; blank lines and `#` comments are skipped. A bad
/// line is an error naming the file and the line.
pub fn read_keys(path: &Path) -> Result<Vec<RsaPublicKey>, SimDeviceError> {
    let bad = |detail: String| SimDeviceError::AdbKeys {
        path: path.to_path_buf(),
        detail,
    };
    let text = std::fs::read_to_string(path).map_err(|e| bad(format!("cannot read it: {e}")))?;
    let keys = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty() && !l.trim_start().starts_with('#'))
        .map(|(i, l)| parse_key(l).map_err(|e| bad(format!("line {}: {e}", i + 1))))
        .collect::<Result<Vec<_>, _>>()?;
    if keys.is_empty() {
        return Err(bad(
            "no keys in it: no host could ever connect (an absent --adb-keys turns AUTH off)"
                .into(),
        ));
    }
    Ok(keys)
}

/// Whether `signature` is one of `keys` signing `token`.
pub fn verify(keys: &[RsaPublicKey], token: &[u8], signature: &[u8]) -> bool {
    keys.iter().any(|k| {
        k.verify(Pkcs1v15Sign::new::<sha1::Sha1>(), token, signature)
            .is_ok()
    })
}

/// A fresh challenge.
pub fn token() -> [u8; TOKEN_LEN] {
    rand::random()
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use rsa::pkcs8::{EncodePrivateKey, LineEnding};
    use rsa::RsaPrivateKey;

    /// A fresh 2048-bit key pair: the private key as PKCS#8 PEM (what adb_client reads from
    /// `~/.android/adbkey`) and the public key in adb's format.
    pub(crate) fn key_pair() -> (String, String, RsaPrivateKey) {
        let key = RsaPrivateKey::new(&mut rsa::rand_core::OsRng, 2048).unwrap();
        let pem = key.to_pkcs8_pem(LineEnding::LF).unwrap().to_string();
        let public = encode_key(&key.to_public_key(), "test@segactl");
        (pem, public, key)
    }

    #[test]
    fn keys_round_trip_and_signatures_verify() {
        let (_, public, private) = key_pair();
        let parsed = parse_key(&public).unwrap();
        assert_eq!(parsed, private.to_public_key());
        let t = token();
        let sig = private.sign(Pkcs1v15Sign::new::<sha1::Sha1>(), &t).unwrap();
        assert!(verify(std::slice::from_ref(&parsed), &t, &sig));
        assert!(
            !verify(std::slice::from_ref(&parsed), &token(), &sig),
            "another token"
        );
        let (_, other, _) = key_pair();
        assert!(
            !verify(&[parse_key(&other).unwrap()], &t, &sig),
            "another key"
        );
        assert!(parse_key("bm90IGEga2V5 x@y").unwrap_err().contains("bytes"));
        assert!(parse_key("!!! x@y").unwrap_err().contains("base64"));
    }

    #[test]
    fn bad_key_files_name_the_line() {
        let dir = std::env::temp_dir().join(format!("segactl-adbkeys-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let (_, public, _) = key_pair();
        let f = dir.join("adb_keys");
        std::fs::write(&f, format!("# mine\n{public}\n\nnot-a-key me@host\n")).unwrap();
        let e = read_keys(&f).unwrap_err().to_string();
        assert!(e.contains("adb_keys") && e.contains("line 4"), "{e}");
        std::fs::write(&f, format!("{public}\n")).unwrap();
        assert_eq!(read_keys(&f).unwrap().len(), 1);
        std::fs::write(&f, "# nothing\n").unwrap();
        assert!(read_keys(&f).unwrap_err().to_string().contains("no keys"));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
