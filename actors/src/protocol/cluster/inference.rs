//! The roles swapped: a node hosts the Inference actor (the GPU box) and the head's workers ask
//! it for their steps' decisions.
//!
//! A node started with `segactl node --serve-inference` runs its own Inference actor behind one
//! [`InferenceHostMessage`] actor in the process group [`INFERENCE_HOSTS`]. A head started with
//! `segactl rollout --remote-inference` gives its Inference actor a remote backend: each step's
//! request (the task, the observation, TTME's context and the history summary) crosses the wire
//! once, its screenshot compressed as the env path compresses it ([`super`]'s framing), and the
//! node answers with the [`Decision`]. Nothing else changes on the head: its ledger, recorder,
//! verifier and memory never hear from the node, and a decision is checked like any input
//! ([`check_decision`]) before a worker acts on it. A node that leaves fails the steps it held
//! (a per-step `InferenceError`): the worker's episode is retried under the exactly-once
//! ledger, on another inference host or on this one once it is back.

use std::sync::Arc;

use ractor::RpcReplyPort;
use ractor_cluster::RactorClusterMessage;
use serde::{Deserialize, Serialize};

use super::{frame, pack, unframe, wire_obs, WireError, WireObservation};
use crate::memory::StepContext;
use crate::protocol::inference::{Decision, InferenceError};
pub use crate::protocol::step::StepRequest;
use crate::task::TaskInstance;

/// The process group every node's inference host joins.
pub const INFERENCE_HOSTS: &str = "segactl.inference_hosts";

/// Bumped whenever [`InferenceRequest`] or [`InferenceReply`] change incompatibly.
pub const INFERENCE_WIRE_VERSION: u32 = 1;

/// The longest text a node may answer in one field (an output, a summary, a format error).
pub const MAX_TEXT: usize = 256 * 1024;

/// The most token log-probabilities one decision may carry.
pub const MAX_LOGPROBS: usize = 65_536;

/// A node's inference host: one encoded [`InferenceRequest`] in, one encoded
/// [`InferenceReply`] out; `Tell` carries a request that needs no answer (an episode's end).
#[derive(RactorClusterMessage)]
pub enum InferenceHostMessage {
    #[rpc]
    Call(Vec<u8>, RpcReplyPort<Vec<u8>>),
    Tell(Vec<u8>),
}

/// Where a step's decision goes.
pub type DecisionPort = RpcReplyPort<Result<Decision, InferenceError>>;

/// What the head asks of a node's inference host.
#[derive(Clone, Debug)]
pub enum InferenceRequest {
    /// Who are you (node name, wire version)?
    Hello,
    Generate(Box<StepRequest>),
    /// The episode is over: its session (a scripted policy's) can go.
    End {
        episode: String,
    },
}

impl InferenceRequest {
    pub fn op(&self) -> &'static str {
        match self {
            InferenceRequest::Hello => "hello",
            InferenceRequest::Generate(_) => "generate",
            InferenceRequest::End { .. } => "end",
        }
    }
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
enum RequestHeader {
    Hello,
    Generate {
        episode: String,
        task: Box<TaskInstance>,
        obs: WireObservation,
        context: Option<StepContext>,
        step: u32,
        history: Option<String>,
    },
    End {
        episode: String,
    },
}

/// A node's answer.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub enum InferenceReply {
    Hello {
        node: String,
        version: u32,
    },
    Decided(Decision),
    /// The node's Inference actor failed the request: its error, as text.
    Failed {
        op: String,
        detail: String,
    },
}

impl InferenceReply {
    /// The reply if it answers `request` and holds a decision a worker may act on; a node's
    /// failure, an answer to another question or a malformed decision is an error.
    pub fn expect(self, request: &InferenceRequest) -> Result<InferenceReply, WireError> {
        let answered = match &self {
            InferenceReply::Failed { op, detail } => {
                return Err(WireError::Remote {
                    op: op.clone(),
                    kind: "inference".into(),
                    detail: detail.clone(),
                })
            }
            InferenceReply::Hello { .. } => "hello",
            InferenceReply::Decided(d) => {
                check_decision(d)?;
                "generate"
            }
        };
        if answered == request.op() {
            Ok(self)
        } else {
            Err(WireError::Mismatch {
                asked: request.op(),
                answered,
            })
        }
    }
}

/// A node's decision is input like any other: its action must be one a device can play and
/// its texts and log-probabilities within bounds.
pub fn check_decision(d: &Decision) -> Result<(), WireError> {
    d.action.validate().map_err(WireError::Action)?;
    for (what, text) in [
        ("output", &d.output),
        ("summary", &d.summary),
        ("format error", &d.format_error),
    ] {
        if let Some(t) = text.as_ref().filter(|t| t.len() > MAX_TEXT) {
            return Err(WireError::Invalid(format!(
                "its {what} is {} bytes, over the {MAX_TEXT}-byte limit",
                t.len()
            )));
        }
    }
    if let Some(lp) = &d.logprobs {
        if lp.len() > MAX_LOGPROBS {
            return Err(WireError::Invalid(format!(
                "{} log-probabilities, over the {MAX_LOGPROBS} limit",
                lp.len()
            )));
        }
        if let Some(bad) = lp.iter().find(|p| !(p.is_finite() && **p <= 0.0)) {
            return Err(WireError::Invalid(format!(
                "a log-probability of {bad} (must be finite and at most 0)"
            )));
        }
    }
    Ok(())
}

/// Encodes a request (the head's side; the screenshot is compressed here, so call it off the
/// executor).
pub fn encode_inference_request(r: &InferenceRequest) -> Result<Vec<u8>, WireError> {
    let (header, pixels) = match r {
        InferenceRequest::Hello => (RequestHeader::Hello, Vec::new()),
        InferenceRequest::End { episode } => (
            RequestHeader::End {
                episode: episode.clone(),
            },
            Vec::new(),
        ),
        InferenceRequest::Generate(s) => (
            RequestHeader::Generate {
                episode: s.episode.clone(),
                task: Box::new(s.task.as_ref().clone()),
                obs: wire_obs(&s.obs),
                context: s.context.as_deref().cloned(),
                step: s.step,
                history: s.history.clone(),
            },
            pack(&s.obs.screenshot)?,
        ),
    };
    let header = serde_json::to_vec(&header).map_err(WireError::Header)?;
    Ok(frame(&header, &pixels))
}

/// Decodes a request (the node's side), refusing oversized or malformed screenshots.
pub fn decode_inference_request(bytes: &[u8]) -> Result<InferenceRequest, WireError> {
    let (header, pixels) = unframe(bytes)?;
    let header: RequestHeader = serde_json::from_slice(header).map_err(WireError::Header)?;
    Ok(match header {
        RequestHeader::Hello => InferenceRequest::Hello,
        RequestHeader::End { episode } => InferenceRequest::End { episode },
        RequestHeader::Generate {
            episode,
            task,
            obs,
            context,
            step,
            history,
        } => InferenceRequest::Generate(Box::new(StepRequest {
            episode,
            task: Arc::from(task),
            obs: super::observation(obs, pixels)?,
            context: context.map(Arc::new),
            step,
            history,
        })),
    })
}

/// Encodes a reply (the node's side): a header only.
pub fn encode_inference_reply(r: &InferenceReply) -> Vec<u8> {
    let header = serde_json::to_vec(r).unwrap_or_else(|e| {
        let failed = InferenceReply::Failed {
            op: "encode".into(),
            detail: format!("encoding the reply: {e}"),
        };
        serde_json::to_vec(&failed).expect("a failure always serializes")
    });
    frame(&header, &[])
}

/// Decodes a reply (the head's side).
pub fn decode_inference_reply(bytes: &[u8]) -> Result<InferenceReply, WireError> {
    let (header, tail) = unframe(bytes)?;
    if !tail.is_empty() {
        return Err(WireError::Invalid(format!(
            "{} bytes after a reply that carries none",
            tail.len()
        )));
    }
    serde_json::from_slice(header).map_err(WireError::Header)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::action::Action;
    use crate::observation::Observation;
    use image::RgbaImage;

    fn step() -> StepRequest {
        let mut img = RgbaImage::new(12, 20);
        for (x, y, p) in img.enumerate_pixels_mut() {
            *p = image::Rgba([x as u8, y as u8, 3, 255]);
        }
        let task = crate::emulator::sim::tasks::suite(0, 1, &["contacts.".to_string()])[0].clone();
        StepRequest {
            episode: "contacts.add#0/0".into(),
            task: Arc::new(task),
            obs: Observation {
                screenshot: Arc::new(img),
                ui: None,
                foreground: Some("com.android.contacts".into()),
                time_ms: 7,
            },
            context: Some(Arc::new(StepContext::default())),
            step: 3,
            history: Some("opened contacts".into()),
        }
    }

    fn decision(action: Action) -> Decision {
        Decision {
            action,
            output: Some("{\"action\": \"wait\"}".into()),
            version: 4,
            format_error: None,
            summary: Some("waited".into()),
            logprobs: Some(vec![-0.5, -1.25]),
        }
    }

    #[test]
    fn a_step_crosses_with_its_screenshot_exact() {
        let s = step();
        let bytes = encode_inference_request(&InferenceRequest::Generate(Box::new(s.clone())))
            .expect("encodes");
        match decode_inference_request(&bytes).expect("decodes") {
            InferenceRequest::Generate(back) => {
                assert_eq!(back.obs.screenshot.as_raw(), s.obs.screenshot.as_raw());
                assert_eq!(back.task, s.task);
                assert_eq!(back.context, s.context);
                assert_eq!((back.step, &back.history), (3, &s.history));
                assert_eq!(back.episode, s.episode);
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn a_decision_round_trips_and_answers_generate() {
        let d = decision(Action::Click { x: 0.25, y: 0.75 });
        let bytes = encode_inference_reply(&InferenceReply::Decided(d.clone()));
        let request = InferenceRequest::Generate(Box::new(step()));
        let back = decode_inference_reply(&bytes)
            .expect("decodes")
            .expect(&request)
            .expect("answers");
        assert_eq!(back, InferenceReply::Decided(d));
    }

    #[test]
    fn a_decision_out_of_bounds_is_refused() {
        let request = InferenceRequest::Generate(Box::new(step()));
        let refused = |d: Decision| {
            let bytes = encode_inference_reply(&InferenceReply::Decided(d));
            decode_inference_reply(&bytes)
                .expect("decodes")
                .expect(&request)
                .expect_err("refused")
        };
        let off_screen = refused(decision(Action::Click { x: 1.5, y: 0.5 }));
        assert!(matches!(off_screen, WireError::Action(_)), "{off_screen}");
        let mut long = decision(Action::Wait);
        long.output = Some("x".repeat(MAX_TEXT + 1));
        assert!(matches!(refused(long), WireError::Invalid(_)));
        let mut positive = decision(Action::Wait);
        positive.logprobs = Some(vec![-0.1, 0.5]);
        assert!(matches!(refused(positive), WireError::Invalid(_)));
        // A NaN is refused by the check, and cannot even cross: JSON writes it as null.
        let mut nan = decision(Action::Wait);
        nan.logprobs = Some(vec![f32::NAN]);
        assert!(matches!(check_decision(&nan), Err(WireError::Invalid(_))));
        let bytes = encode_inference_reply(&InferenceReply::Decided(nan));
        assert!(matches!(
            decode_inference_reply(&bytes),
            Err(WireError::Header(_))
        ));
    }

    #[test]
    fn failures_mismatches_and_garbage_are_errors() {
        let hello = InferenceRequest::Hello;
        let failed = InferenceReply::Failed {
            op: "generate".into(),
            detail: "the model thread is gone".into(),
        };
        let bytes = encode_inference_reply(&failed);
        let e = decode_inference_reply(&bytes)
            .expect("decodes")
            .expect(&hello)
            .expect_err("a failure");
        assert!(e.to_string().contains("the model thread is gone"), "{e}");
        let bytes = encode_inference_reply(&InferenceReply::Decided(decision(Action::Wait)));
        let e = decode_inference_reply(&bytes)
            .expect("decodes")
            .expect(&hello)
            .expect_err("a mismatch");
        assert!(matches!(e, WireError::Mismatch { asked: "hello", .. }));
        let mut bytes = encode_inference_reply(&InferenceReply::Hello {
            node: "gpu".into(),
            version: INFERENCE_WIRE_VERSION,
        });
        bytes.push(0);
        assert!(matches!(
            decode_inference_reply(&bytes),
            Err(WireError::Invalid(_))
        ));
        assert!(matches!(
            decode_inference_request(&frame(br#"{"Launch":{}}"#, &[])),
            Err(WireError::Header(_))
        ));
        let mut bytes = encode_inference_request(&InferenceRequest::Generate(Box::new(step())))
            .expect("encodes");
        bytes.truncate(bytes.len() - 4);
        assert!(decode_inference_request(&bytes).is_err());
    }
}
