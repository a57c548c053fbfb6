//! The wire protocol between a rollout head and its nodes (`segactl node`).
//!
//! # The cut: a node hosts environments, the head plays the episodes
//!
//! A node runs one [`EnvHostMessage`] actor per device; each joins the process group
//! [`ENV_HOSTS`], which ractor_cluster mirrors on the head. For every host that appears there the
//! head starts an ordinary EnvWorker whose [`Env`](crate::emulator::env::Env) forwards `reset`,
//! `step`, `probe` and `observe` to that host. The episode loop, the Dispatcher's ledger, the
//! Inference, Memory, Verifier and Recorder actors all stay on the head, unchanged.
//!
//! Why this cut and not workers on the node calling the head's services: the exactly-once
//! [`Ledger`](crate::dispatcher::ledger::Ledger) only ever hears from actors of its own process,
//! so it needs no change and no trust in a remote claim. A node cannot report an episode at all;
//! it can only answer the head's own calls, each answer is checked against the call it answers
//! ([`EnvReply::expect`]) and decoded with limits ([`decode_reply`]). A node that disappears
//! fails its env calls; the worker on the head fails like any worker whose device died, and the
//! supervisor's `WorkerLost` requeues what it held. The price is one round trip per env call
//! (one per step: a step answers with its probe and the next observation), which is small
//! against a device's step (hundreds of milliseconds on an emulator).
//!
//! # Framing
//!
//! A frame is `[u32 LE: header length][header: JSON][screenshot]`: the header names the request
//! or reply, and an observation's screenshot follows it once, compressed losslessly (never as
//! JSON numbers, never again per hop: on the head it is decoded once into the shared `Arc`
//! image). The codec is raw RGBA through deflate at level 1 (lossless): on a 1080x2400
//! SimWorld screen a reply was 111 KB, encoded in 7 ms and decoded in 9 ms, where PNG (fast,
//! Sub filter) was 174 KB and took 35-45 ms to encode, on the critical path of every step (the
//! `screenshot_round_trip_of_a_sim_screen` measurement below, on a loaded 2-core machine).

use std::io::{Read, Write};
use std::sync::Arc;

use image::RgbaImage;
use ractor::RpcReplyPort;
use ractor_cluster::RactorClusterMessage;
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::action::Action;
use crate::emulator::env::{EmulatorError, StepOutcome};
use crate::observation::{Observation, UiElement};
use crate::task::{StateProbe, TaskInstance};

pub mod inference;

/// The process group every node's env hosts join.
pub const ENV_HOSTS: &str = "segactl.env_hosts";

/// Bumped whenever [`EnvRequest`] or [`EnvReply`] change incompatibly; a host of another version
/// is refused at [`EnvRequest::Hello`].
pub const WIRE_VERSION: u32 = 1;

/// The largest screenshot a node may send (pixels per side): anything larger is refused before
/// it is decoded.
pub const MAX_SIDE: u32 = 8192;

/// A host's only message: one encoded [`EnvRequest`], answered with one encoded [`EnvReply`].
#[derive(RactorClusterMessage)]
pub enum EnvHostMessage {
    #[rpc]
    Call(Vec<u8>, RpcReplyPort<Vec<u8>>),
}

/// The head's membership actor: it watches [`ENV_HOSTS`] (ractor_cluster's process-group
/// events) and tells the supervisor which hosts joined or left.
pub enum MembershipMessage {
    /// How many node env hosts are serving the head now.
    Hosts { reply: RpcReplyPort<usize> },
}

impl ractor::Message for MembershipMessage {}

/// What the head asks of a node's env host.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub enum EnvRequest {
    /// Who are you (node name, wire version)?
    Hello,
    /// Open a fresh environment (a worker's restart on the head), closing the previous one.
    Open {
        incarnation: u32,
    },
    Reset {
        task: Box<TaskInstance>,
    },
    /// Apply an action, then probe, then observe unless the episode ended: one round trip.
    Step {
        action: Action,
    },
    Observe,
    Probe,
}

impl EnvRequest {
    pub fn op(&self) -> &'static str {
        match self {
            EnvRequest::Hello => "hello",
            EnvRequest::Open { .. } => "open",
            EnvRequest::Reset { .. } => "reset",
            EnvRequest::Step { .. } => "step",
            EnvRequest::Observe => "observe",
            EnvRequest::Probe => "probe",
        }
    }
}

/// An observation without its screenshot's pixels, which follow the header.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WireObservation {
    /// The screenshot's size; its pixels follow the header.
    pub width: u32,
    pub height: u32,
    pub ui: Option<Vec<UiElement>>,
    pub foreground: Option<String>,
    pub time_ms: u64,
}

/// The StepOutcome of a step, on the wire.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WireOutcome {
    pub effective: bool,
    pub done: bool,
    pub elapsed_ms: u64,
}

impl From<&StepOutcome> for WireOutcome {
    fn from(o: &StepOutcome) -> WireOutcome {
        WireOutcome {
            effective: o.effective,
            done: o.done,
            elapsed_ms: o.elapsed_ms,
        }
    }
}

impl From<WireOutcome> for StepOutcome {
    fn from(o: WireOutcome) -> StepOutcome {
        StepOutcome {
            effective: o.effective,
            done: o.done,
            elapsed_ms: o.elapsed_ms,
        }
    }
}

/// A reply's header; [`EnvReply`] is the decoded whole.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
enum ReplyHeader {
    Hello {
        node: String,
        version: u32,
    },
    Opened,
    Reset {
        obs: WireObservation,
        probe: StateProbe,
    },
    Stepped {
        outcome: WireOutcome,
        probe: StateProbe,
        next: Option<WireObservation>,
    },
    Observed(WireObservation),
    Probed(StateProbe),
    /// The env call failed on the node: its error's kind and message.
    Failed {
        op: String,
        kind: String,
        detail: String,
    },
}

/// A node's answer, decoded.
#[derive(Clone, Debug)]
pub enum EnvReply {
    Hello {
        node: String,
        version: u32,
    },
    Opened,
    Reset {
        obs: Observation,
        probe: StateProbe,
    },
    Stepped {
        outcome: StepOutcome,
        probe: StateProbe,
        next: Option<Observation>,
    },
    Observed(Observation),
    Probed(StateProbe),
    Failed {
        op: String,
        kind: String,
        detail: String,
    },
}

impl EnvReply {
    /// What a failed env call on the node becomes.
    pub fn failed(op: &str, e: &EmulatorError) -> EnvReply {
        EnvReply::Failed {
            op: op.to_string(),
            kind: e.kind().to_string(),
            detail: e.to_string(),
        }
    }

    fn name(&self) -> &'static str {
        match self {
            EnvReply::Hello { .. } => "hello",
            EnvReply::Opened => "open",
            EnvReply::Reset { .. } => "reset",
            EnvReply::Stepped { .. } => "step",
            EnvReply::Observed(_) => "observe",
            EnvReply::Probed(_) => "probe",
            EnvReply::Failed { .. } => "failed",
        }
    }

    /// The reply if it answers `request`; a node's failure or an answer to another question
    /// is an error (the node is not trusted to answer what it was not asked).
    pub fn expect(self, request: &EnvRequest) -> Result<EnvReply, WireError> {
        if let EnvReply::Failed { op, kind, detail } = self {
            return Err(WireError::Remote { op, kind, detail });
        }
        if self.name() == request.op() {
            Ok(self)
        } else {
            Err(WireError::Mismatch {
                asked: request.op(),
                answered: self.name(),
            })
        }
    }
}

/// Why a frame could not be made or read.
#[derive(Debug, Error)]
pub enum WireError {
    #[error("frame truncated: {0}")]
    Truncated(&'static str),
    #[error("frame header: {0}")]
    Header(#[source] serde_json::Error),
    #[error("screenshot: {0}")]
    Image(#[source] std::io::Error),
    #[error("screenshot of {width}x{height} is over the {MAX_SIDE}-pixel limit")]
    TooLarge { width: u32, height: u32 },
    #[error("screenshot: {got} bytes of pixels where {width}x{height} needs {want}")]
    Pixels {
        width: u32,
        height: u32,
        want: usize,
        got: usize,
    },
    #[error("a {answered} reply to a {asked} request")]
    Mismatch {
        asked: &'static str,
        answered: &'static str,
    },
    #[error("the node's action: {0}")]
    Action(#[source] crate::action::ActionError),
    #[error("the node's answer: {0}")]
    Invalid(String),
    #[error("the node's {op} failed ({kind}): {detail}")]
    Remote {
        op: String,
        kind: String,
        detail: String,
    },
}

impl WireError {
    /// As the env error a worker on the head sees.
    pub fn into_env(self, op: &'static str) -> EmulatorError {
        match self {
            WireError::Remote { detail, kind, .. } if kind == "unavailable" => {
                EmulatorError::Unavailable(detail)
            }
            e => EmulatorError::device_from(op, "on the node", e),
        }
    }
}

/// Encodes a request (the head's side).
pub fn encode_request(r: &EnvRequest) -> Vec<u8> {
    frame(
        &serde_json::to_vec(r).expect("a request always serializes"),
        &[],
    )
}

/// Decodes a request (the node's side).
pub fn decode_request(bytes: &[u8]) -> Result<EnvRequest, WireError> {
    let (header, _) = unframe(bytes)?;
    serde_json::from_slice(header).map_err(WireError::Header)
}

/// Encodes a reply (the node's side): at most one screenshot, compressed.
pub fn encode_reply(r: &EnvReply) -> Result<Vec<u8>, WireError> {
    let (header, shot) = match r {
        EnvReply::Hello { node, version } => (
            ReplyHeader::Hello {
                node: node.clone(),
                version: *version,
            },
            None,
        ),
        EnvReply::Opened => (ReplyHeader::Opened, None),
        EnvReply::Reset { obs, probe } => (
            ReplyHeader::Reset {
                obs: wire_obs(obs),
                probe: probe.clone(),
            },
            Some(&obs.screenshot),
        ),
        EnvReply::Stepped {
            outcome,
            probe,
            next,
        } => (
            ReplyHeader::Stepped {
                outcome: outcome.into(),
                probe: probe.clone(),
                next: next.as_ref().map(wire_obs),
            },
            next.as_ref().map(|o| &o.screenshot),
        ),
        EnvReply::Observed(obs) => (ReplyHeader::Observed(wire_obs(obs)), Some(&obs.screenshot)),
        EnvReply::Probed(p) => (ReplyHeader::Probed(p.clone()), None),
        EnvReply::Failed { op, kind, detail } => (
            ReplyHeader::Failed {
                op: op.clone(),
                kind: kind.clone(),
                detail: detail.clone(),
            },
            None,
        ),
    };
    let pixels = match shot {
        Some(img) => pack(img)?,
        None => Vec::new(),
    };
    let header = serde_json::to_vec(&header).map_err(WireError::Header)?;
    Ok(frame(&header, &pixels))
}

/// Decodes a reply (the head's side), refusing oversized or malformed screenshots.
pub fn decode_reply(bytes: &[u8]) -> Result<EnvReply, WireError> {
    let (header, pixels) = unframe(bytes)?;
    let header: ReplyHeader = serde_json::from_slice(header).map_err(WireError::Header)?;
    let obs = |w: WireObservation| observation(w, pixels);
    Ok(match header {
        ReplyHeader::Hello { node, version } => EnvReply::Hello { node, version },
        ReplyHeader::Opened => EnvReply::Opened,
        ReplyHeader::Reset { obs: o, probe } => EnvReply::Reset {
            obs: obs(o)?,
            probe,
        },
        ReplyHeader::Stepped {
            outcome,
            probe,
            next,
        } => EnvReply::Stepped {
            outcome: outcome.into(),
            probe,
            next: next.map(obs).transpose()?,
        },
        ReplyHeader::Observed(o) => EnvReply::Observed(obs(o)?),
        ReplyHeader::Probed(p) => EnvReply::Probed(p),
        ReplyHeader::Failed { op, kind, detail } => EnvReply::Failed { op, kind, detail },
    })
}

/// An observation from its header and its screenshot's compressed pixels.
fn observation(w: WireObservation, pixels: &[u8]) -> Result<Observation, WireError> {
    Ok(Observation {
        screenshot: Arc::new(unpack(w.width, w.height, pixels)?),
        ui: w.ui.map(Arc::new),
        foreground: w.foreground,
        time_ms: w.time_ms,
    })
}

fn wire_obs(o: &Observation) -> WireObservation {
    WireObservation {
        width: o.screenshot.width(),
        height: o.screenshot.height(),
        ui: o.ui.as_ref().map(|u| u.as_ref().clone()),
        foreground: o.foreground.clone(),
        time_ms: o.time_ms,
    }
}

fn frame(header: &[u8], tail: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(4 + header.len() + tail.len());
    out.extend_from_slice(&(header.len() as u32).to_le_bytes());
    out.extend_from_slice(header);
    out.extend_from_slice(tail);
    out
}

fn unframe(bytes: &[u8]) -> Result<(&[u8], &[u8]), WireError> {
    let len: [u8; 4] = bytes
        .get(..4)
        .and_then(|b| b.try_into().ok())
        .ok_or(WireError::Truncated("no header length"))?;
    let end = 4usize.saturating_add(u32::from_le_bytes(len) as usize);
    let header = bytes
        .get(4..end)
        .ok_or(WireError::Truncated("header shorter than its length"))?;
    Ok((header, &bytes[end..]))
}

fn pack(img: &RgbaImage) -> Result<Vec<u8>, WireError> {
    let mut e = flate2::write::DeflateEncoder::new(Vec::new(), flate2::Compression::new(1));
    e.write_all(img.as_raw()).map_err(WireError::Image)?;
    e.finish().map_err(WireError::Image)
}

/// The pixels of a `width` x `height` screenshot, refusing a size over the limit before
/// inflating anything, and inflating no more than the size needs (a deflate bomb stops there).
fn unpack(width: u32, height: u32, bytes: &[u8]) -> Result<RgbaImage, WireError> {
    if width == 0 || height == 0 || width > MAX_SIDE || height > MAX_SIDE {
        return Err(WireError::TooLarge { width, height });
    }
    let want = width as usize * height as usize * 4;
    let mut raw = Vec::with_capacity(want);
    flate2::read::DeflateDecoder::new(bytes)
        .take(want as u64 + 1)
        .read_to_end(&mut raw)
        .map_err(WireError::Image)?;
    let got = raw.len();
    RgbaImage::from_raw(width, height, raw)
        .filter(|_| got == want)
        .ok_or(WireError::Pixels {
            width,
            height,
            want,
            got,
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn obs(w: u32, h: u32) -> Observation {
        let mut img = RgbaImage::new(w, h);
        for (x, y, p) in img.enumerate_pixels_mut() {
            *p = image::Rgba([(x % 251) as u8, (y % 241) as u8, 7, 255]);
        }
        Observation {
            screenshot: Arc::new(img),
            ui: None,
            foreground: Some("com.android.settings".into()),
            time_ms: 42,
        }
    }

    #[test]
    fn a_step_reply_round_trips_with_its_screenshot_exact() {
        let next = obs(64, 40);
        let reply = EnvReply::Stepped {
            outcome: StepOutcome {
                effective: true,
                done: false,
                elapsed_ms: 200,
            },
            probe: StateProbe::default(),
            next: Some(next.clone()),
        };
        let bytes = encode_reply(&reply).expect("encodes");
        let back = decode_reply(&bytes).expect("decodes");
        let request = EnvRequest::Step {
            action: Action::Click { x: 0.5, y: 0.5 },
        };
        match back.expect(&request).expect("answers the step") {
            EnvReply::Stepped {
                outcome,
                next: Some(n),
                ..
            } => {
                assert!(outcome.effective && !outcome.done);
                assert_eq!(n.screenshot.as_raw(), next.screenshot.as_raw());
                assert_eq!(n.foreground, next.foreground);
                assert_eq!(n.time_ms, 42);
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn an_answer_to_another_question_is_refused() {
        let bytes = encode_reply(&EnvReply::Probed(StateProbe::default())).expect("encodes");
        let back = decode_reply(&bytes).expect("decodes");
        let err = back.expect(&EnvRequest::Observe).expect_err("mismatch");
        assert!(matches!(
            err,
            WireError::Mismatch {
                asked: "observe",
                answered: "probe"
            }
        ));
    }

    #[test]
    fn a_node_failure_becomes_the_workers_env_error() {
        let e = EmulatorError::Unavailable("adb gone".into());
        let bytes = encode_reply(&EnvReply::failed("step", &e)).expect("encodes");
        let err = decode_reply(&bytes)
            .expect("decodes")
            .expect(&EnvRequest::Probe)
            .expect_err("a failure");
        assert_eq!(err.into_env("probe").kind(), "unavailable");
    }

    #[test]
    fn truncated_and_garbage_frames_are_errors_not_panics() {
        assert!(matches!(decode_reply(&[]), Err(WireError::Truncated(_))));
        assert!(matches!(
            decode_reply(&[200, 0, 0, 0, b'{']),
            Err(WireError::Truncated(_))
        ));
        assert!(matches!(
            decode_reply(&[1, 0, 0, 0, b'x']),
            Err(WireError::Header(_))
        ));
        let mut bytes = encode_reply(&EnvReply::Observed(obs(8, 8))).expect("encodes");
        bytes.truncate(bytes.len() - 10);
        assert!(matches!(
            decode_reply(&bytes),
            Err(WireError::Image(_) | WireError::Pixels { .. })
        ));
        assert!(matches!(
            decode_request(&frame(br#"{"Launch":{}}"#, &[])),
            Err(WireError::Header(_))
        ));
    }

    #[test]
    fn a_screenshot_larger_than_its_header_says_or_the_limit_is_refused() {
        let img = obs(8, 8).screenshot;
        let pixels = pack(&img).expect("packs");
        assert!(matches!(
            unpack(4, 4, &pixels),
            Err(WireError::Pixels {
                want: 64,
                got: 65,
                ..
            })
        ));
        assert!(matches!(
            unpack(MAX_SIDE + 1, 1, &pixels),
            Err(WireError::TooLarge { .. })
        ));
        assert_eq!(unpack(8, 8, &pixels).expect("unpacks"), *img);
    }

    #[test]
    fn requests_round_trip() {
        for r in [
            EnvRequest::Hello,
            EnvRequest::Open { incarnation: 3 },
            EnvRequest::Observe,
            EnvRequest::Probe,
        ] {
            assert_eq!(decode_request(&encode_request(&r)).expect("decodes"), r);
        }
    }
}

#[cfg(test)]
mod timing {
    use super::*;
    use crate::emulator::env::Env;
    use crate::emulator::sim::{tasks, SimConfig, SimWorld};

    /// How long a SimWorld screen's round trip through the codec takes (run with `--ignored --nocapture`).
    #[test]
    #[ignore = "a measurement, not a check"]
    fn screenshot_round_trip_of_a_sim_screen() {
        let mut sim = SimWorld::new(SimConfig::default());
        let task = tasks::suite(0, 1, &["contacts.".to_string()])[0].clone();
        let obs = sim.reset(&task).expect("reset");
        let reply = EnvReply::Observed(obs);
        let t0 = std::time::Instant::now();
        let mut bytes = Vec::new();
        for _ in 0..10 {
            bytes = encode_reply(&reply).expect("encodes");
        }
        let enc = t0.elapsed() / 10;
        let t0 = std::time::Instant::now();
        for _ in 0..10 {
            decode_reply(&bytes).expect("decodes");
        }
        let dec = t0.elapsed() / 10;
        eprintln!("{} bytes; encode {enc:?}, decode {dec:?}", bytes.len());
    }
}
