//! TFRecord files and the protobuf messages AndroidControl stores in them, decoded with prost
//! (messages declared with its derive, field numbers from TensorFlow's `example.proto` and
//! android_env's `a11y/*.proto`).
//!
//! A record is framed as `u64 length (LE) | u32 masked CRC-32C of the length | data | u32 masked
//! CRC-32C of the data`; the files are GZIP-compressed as a whole.

use std::collections::HashMap;
use std::io::{Read, Write};

/// `tf.train.Example`.
#[derive(Clone, PartialEq, prost::Message)]
pub struct Example {
    #[prost(message, optional, tag = "1")]
    pub features: Option<Features>,
}

#[derive(Clone, PartialEq, prost::Message)]
pub struct Features {
    #[prost(map = "string, message", tag = "1")]
    pub feature: HashMap<String, Feature>,
}

#[derive(Clone, PartialEq, prost::Message)]
pub struct Feature {
    #[prost(oneof = "Kind", tags = "1, 2, 3")]
    pub kind: Option<Kind>,
}

/// The variant names are tf.train.Feature's own (`bytes_list`, `float_list`, `int64_list`).
#[derive(Clone, PartialEq, prost::Oneof)]
#[allow(clippy::enum_variant_names)]
pub enum Kind {
    #[prost(message, tag = "1")]
    BytesList(BytesList),
    #[prost(message, tag = "2")]
    FloatList(FloatList),
    #[prost(message, tag = "3")]
    Int64List(Int64List),
}

#[derive(Clone, PartialEq, prost::Message)]
pub struct BytesList {
    #[prost(bytes = "vec", repeated, tag = "1")]
    pub value: Vec<Vec<u8>>,
}

#[derive(Clone, PartialEq, prost::Message)]
pub struct FloatList {
    #[prost(float, repeated, tag = "1")]
    pub value: Vec<f32>,
}

#[derive(Clone, PartialEq, prost::Message)]
pub struct Int64List {
    #[prost(int64, repeated, tag = "1")]
    pub value: Vec<i64>,
}

impl Feature {
    pub fn bytes(values: Vec<Vec<u8>>) -> Feature {
        Feature {
            kind: Some(Kind::BytesList(BytesList { value: values })),
        }
    }

    pub fn ints(values: Vec<i64>) -> Feature {
        Feature {
            kind: Some(Kind::Int64List(Int64List { value: values })),
        }
    }
}

/// `android_env.AndroidAccessibilityForest`: one tree per window.
#[derive(Clone, PartialEq, prost::Message)]
pub struct A11yForest {
    #[prost(message, repeated, tag = "1")]
    pub windows: Vec<A11yWindow>,
}

#[derive(Clone, PartialEq, prost::Message)]
pub struct A11yWindow {
    #[prost(message, optional, tag = "1")]
    pub bounds_in_screen: Option<A11yRect>,
    #[prost(int32, tag = "4")]
    pub layer: i32,
    #[prost(message, optional, tag = "11")]
    pub tree: Option<A11yTree>,
}

#[derive(Clone, PartialEq, prost::Message)]
pub struct A11yTree {
    #[prost(message, repeated, tag = "1")]
    pub nodes: Vec<A11yNode>,
}

#[derive(Clone, PartialEq, prost::Message)]
pub struct A11yRect {
    #[prost(int32, tag = "1")]
    pub left: i32,
    #[prost(int32, tag = "2")]
    pub top: i32,
    #[prost(int32, tag = "3")]
    pub right: i32,
    #[prost(int32, tag = "4")]
    pub bottom: i32,
}

/// `android_env.AndroidAccessibilityNodeInfo`, the fields an agent uses.
#[derive(Clone, PartialEq, prost::Message)]
pub struct A11yNode {
    #[prost(int32, tag = "1")]
    pub unique_id: i32,
    #[prost(message, optional, tag = "2")]
    pub bounds_in_screen: Option<A11yRect>,
    #[prost(string, tag = "3")]
    pub class_name: String,
    #[prost(string, tag = "4")]
    pub content_description: String,
    #[prost(string, tag = "6")]
    pub package_name: String,
    #[prost(string, tag = "7")]
    pub text: String,
    #[prost(string, tag = "10")]
    pub view_id_resource_name: String,
    #[prost(bool, tag = "12")]
    pub is_checkable: bool,
    #[prost(bool, tag = "13")]
    pub is_checked: bool,
    #[prost(bool, tag = "14")]
    pub is_clickable: bool,
    #[prost(bool, tag = "15")]
    pub is_editable: bool,
    #[prost(bool, tag = "16")]
    pub is_enabled: bool,
    #[prost(bool, tag = "18")]
    pub is_focused: bool,
    #[prost(bool, tag = "19")]
    pub is_long_clickable: bool,
    #[prost(bool, tag = "21")]
    pub is_scrollable: bool,
    #[prost(bool, tag = "23")]
    pub is_visible_to_user: bool,
}

fn masked_crc(data: &[u8]) -> u32 {
    let c = crc32c::crc32c(data);
    (c.rotate_right(15)).wrapping_add(0xa282_ead8)
}

/// Appends one framed record.
pub fn write_record(w: &mut impl Write, data: &[u8]) -> std::io::Result<()> {
    let len = (data.len() as u64).to_le_bytes();
    w.write_all(&len)?;
    w.write_all(&masked_crc(&len).to_le_bytes())?;
    w.write_all(data)?;
    w.write_all(&masked_crc(data).to_le_bytes())
}

/// Reads every record of an (already decompressed) stream, checking both CRCs. The error says
/// which record is broken and how.
pub fn read_records(mut r: impl Read) -> Result<Vec<Vec<u8>>, String> {
    let mut out = Vec::new();
    loop {
        let mut len = [0u8; 8];
        match read_full(&mut r, &mut len) {
            Ok(0) => return Ok(out),
            Ok(8) => {}
            Ok(_) => return Err(format!("record {}: truncated length", out.len())),
            Err(e) => return Err(format!("record {}: {e}", out.len())),
        }
        let mut crc = [0u8; 4];
        r.read_exact(&mut crc)
            .map_err(|e| format!("record {}: {e}", out.len()))?;
        if u32::from_le_bytes(crc) != masked_crc(&len) {
            return Err(format!("record {}: length CRC mismatch", out.len()));
        }
        let n = u64::from_le_bytes(len);
        if n > 1 << 34 {
            return Err(format!("record {}: implausible length {n}", out.len()));
        }
        let mut data = vec![0u8; n as usize];
        r.read_exact(&mut data)
            .map_err(|e| format!("record {}: truncated data: {e}", out.len()))?;
        r.read_exact(&mut crc)
            .map_err(|e| format!("record {}: truncated CRC: {e}", out.len()))?;
        if u32::from_le_bytes(crc) != masked_crc(&data) {
            return Err(format!("record {}: data CRC mismatch", out.len()));
        }
        out.push(data);
    }
}

fn read_full(r: &mut impl Read, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        match r.read(&mut buf[n..])? {
            0 => break,
            k => n += k,
        }
    }
    Ok(n)
}

#[cfg(test)]
mod tests {
    use super::*;
    use prost::Message;

    #[test]
    fn records_round_trip_and_corruption_is_caught() {
        let mut buf = Vec::new();
        write_record(&mut buf, b"hello").unwrap();
        write_record(&mut buf, b"").unwrap();
        assert_eq!(
            read_records(&buf[..]).unwrap(),
            vec![b"hello".to_vec(), vec![]]
        );
        let mut bad = buf.clone();
        bad[13] ^= 1;
        assert!(read_records(&bad[..]).unwrap_err().contains("data CRC"));
        assert!(read_records(&buf[..buf.len() - 2])
            .unwrap_err()
            .contains("record 1"));
    }

    #[test]
    fn crc32c_matches_the_published_check_value() {
        // CRC-32C("123456789") = 0xE3069283 (RFC 3720 / the Castagnoli check value).
        assert_eq!(crc32c::crc32c(b"123456789"), 0xE306_9283);
    }

    #[test]
    fn example_round_trips() {
        let mut f = HashMap::new();
        f.insert("goal".to_string(), Feature::bytes(vec![b"do it".to_vec()]));
        f.insert("episode_id".to_string(), Feature::ints(vec![7]));
        let ex = Example {
            features: Some(Features { feature: f }),
        };
        let back = Example::decode(ex.encode_to_vec().as_slice()).unwrap();
        assert_eq!(back, ex);
    }
}
