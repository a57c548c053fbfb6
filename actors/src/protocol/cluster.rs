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
//! A frame is `[u32 LE: header length][header: JSON][PNG bytes]`: the header names the request or
//! reply, and an observation's screenshot follows it once, PNG-compressed (never as JSON
//! numbers, never again per hop: on the head it is decoded once into the shared `Arc` image).

use std::sync::Arc;

use image::codecs::png::{CompressionType, FilterType, PngEncoder};
use image::{ImageEncoder, RgbaImage};
use ractor::RpcReplyPort;
use ractor_cluster::RactorClusterMessage;
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::action::Action;
use crate::emulator::env::{EmulatorError, StepOutcome};
use crate::observation::{Observation, UiElement};
use crate::task::{StateProbe, TaskInstance};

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

/// An observation without its screenshot, which travels as PNG after the header.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WireObservation {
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
    Image(#[source] image::ImageError),
    #[error("screenshot of {width}x{height} is over the {MAX_SIDE}-pixel limit")]
    TooLarge { width: u32, height: u32 },
    #[error("a {answered} reply to a {asked} request")]
    Mismatch {
        asked: &'static str,
        answered: &'static str,
    },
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

/// Encodes a reply (the node's side): at most one screenshot, as PNG.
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
    let png = match shot {
        Some(img) => png(img)?,
        None => Vec::new(),
    };
    let header = serde_json::to_vec(&header).map_err(WireError::Header)?;
    Ok(frame(&header, &png))
}

/// Decodes a reply (the head's side), refusing oversized or malformed screenshots.
pub fn decode_reply(bytes: &[u8]) -> Result<EnvReply, WireError> {
    let (header, png) = unframe(bytes)?;
    let header: ReplyHeader = serde_json::from_slice(header).map_err(WireError::Header)?;
    let obs = |w: WireObservation| -> Result<Observation, WireError> {
        Ok(Observation {
            screenshot: Arc::new(unpng(png)?),
            ui: w.ui.map(Arc::new),
            foreground: w.foreground,
            time_ms: w.time_ms,
        })
    };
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

fn wire_obs(o: &Observation) -> WireObservation {
    WireObservation {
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

fn png(img: &RgbaImage) -> Result<Vec<u8>, WireError> {
    let mut out = Vec::new();
    PngEncoder::new_with_quality(&mut out, CompressionType::Fast, FilterType::Sub)
        .write_image(
            img.as_raw(),
            img.width(),
            img.height(),
            image::ExtendedColorType::Rgba8,
        )
        .map_err(WireError::Image)?;
    Ok(out)
}

fn unpng(bytes: &[u8]) -> Result<RgbaImage, WireError> {
    let mut reader =
        image::ImageReader::with_format(std::io::Cursor::new(bytes), image::ImageFormat::Png);
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(MAX_SIDE);
    limits.max_image_height = Some(MAX_SIDE);
    reader.limits(limits);
    let img = reader.decode().map_err(|e| match e {
        image::ImageError::Limits(_) => WireError::TooLarge {
            width: u32::MAX,
            height: u32::MAX,
        },
        e => WireError::Image(e),
    })?;
    Ok(img.into_rgba8())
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
        assert!(matches!(decode_reply(&bytes), Err(WireError::Image(_))));
        assert!(matches!(
            decode_request(&frame(br#"{"Launch":{}}"#, &[])),
            Err(WireError::Header(_))
        ));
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
