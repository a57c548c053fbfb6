//! The InferenceHost actor (on a node started with `--serve-inference`): answers the head's
//! step requests with its node's own Inference actor. Each request runs as a task of its own,
//! so the Inference actor sees every worker's step at once and batches them as it would
//! locally; the host only decodes, forwards and encodes.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use ractor::rpc::CallResult;
use ractor::{Actor, ActorProcessingErr, ActorRef};

use crate::protocol::cluster::inference::{
    decode_inference_request, encode_inference_reply, InferenceHostMessage, InferenceReply,
    InferenceRequest, StepRequest, INFERENCE_WIRE_VERSION,
};
use crate::protocol::InferenceMessage;

pub struct InferenceHostArgs {
    /// This node's name (the head counts decisions by it).
    pub node: Arc<str>,
    pub inference: ActorRef<InferenceMessage>,
    /// How long one request may take on this node's Inference actor.
    pub timeout: Duration,
    /// Decisions answered so far.
    pub served: Arc<AtomicU64>,
}

pub struct InferenceHostActor;

/// The host's state is its arguments: it keeps nothing per episode (its Inference actor does).
pub struct InferenceHostState {
    args: Arc<InferenceHostArgs>,
}

fn failed(op: &str, detail: impl Into<String>) -> InferenceReply {
    InferenceReply::Failed {
        op: op.to_string(),
        detail: detail.into(),
    }
}

/// Asks the node's Inference actor for a step's decision.
async fn generate(args: &InferenceHostArgs, s: StepRequest) -> InferenceReply {
    let asked = args
        .inference
        .call(|reply| s.into_generate(reply), Some(args.timeout))
        .await;
    match asked {
        Ok(CallResult::Success(Ok(d))) => {
            args.served.fetch_add(1, Ordering::Relaxed);
            InferenceReply::Decided(d)
        }
        Ok(CallResult::Success(Err(e))) => failed("generate", error_chain(&e)),
        Ok(CallResult::Timeout) => failed(
            "generate",
            format!("the node's inference took over {:?}", args.timeout),
        ),
        Ok(CallResult::SenderError) | Err(_) => failed("generate", "the node's inference is gone"),
    }
}

/// An error with its sources, as one line (it crosses the wire as text); a source whose text
/// its error already ends with is not repeated.
fn error_chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut source = e.source();
    while let Some(cause) = source {
        let text = cause.to_string();
        if !s.ends_with(&text) {
            s.push_str(": ");
            s.push_str(&text);
        }
        source = cause.source();
    }
    s
}

/// Answers one encoded request; decoding (its screenshot inflated) runs off the executor.
async fn answer(args: Arc<InferenceHostArgs>, bytes: Vec<u8>) -> Option<Vec<u8>> {
    let decoded = tokio::task::spawn_blocking(move || decode_inference_request(&bytes)).await;
    let request = match decoded {
        Ok(Ok(r)) => r,
        Ok(Err(e)) => {
            tracing::warn!("refused a malformed inference request from the head: {e}");
            return Some(encode_inference_reply(&failed("decode", e.to_string())));
        }
        Err(e) => return Some(encode_inference_reply(&failed("decode", e.to_string()))),
    };
    let reply = match request {
        InferenceRequest::Hello => InferenceReply::Hello {
            node: args.node.to_string(),
            version: INFERENCE_WIRE_VERSION,
        },
        InferenceRequest::Generate(s) => generate(&args, *s).await,
        InferenceRequest::End { episode } => {
            let _ = args.inference.cast(InferenceMessage::End { episode });
            return None;
        }
    };
    Some(encode_inference_reply(&reply))
}

impl Actor for InferenceHostActor {
    type Msg = InferenceHostMessage;
    type State = InferenceHostState;
    type Arguments = InferenceHostArgs;

    async fn pre_start(
        &self,
        _myself: ActorRef<Self::Msg>,
        args: InferenceHostArgs,
    ) -> Result<InferenceHostState, ActorProcessingErr> {
        Ok(InferenceHostState {
            args: Arc::new(args),
        })
    }

    async fn handle(
        &self,
        _myself: ActorRef<Self::Msg>,
        message: InferenceHostMessage,
        state: &mut InferenceHostState,
    ) -> Result<(), ActorProcessingErr> {
        let args = state.args.clone();
        match message {
            InferenceHostMessage::Call(bytes, reply) => {
                tokio::spawn(async move {
                    let answer = answer(args, bytes).await.unwrap_or_else(|| {
                        encode_inference_reply(&failed("end", "an end needs no answer"))
                    });
                    let _ = reply.send(answer);
                });
            }
            InferenceHostMessage::Tell(bytes) => {
                tokio::spawn(async move {
                    let _ = answer(args, bytes).await;
                });
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, thiserror::Error)]
    #[error("generating")]
    struct Outer(#[source] std::io::Error);

    #[test]
    fn an_error_chain_is_one_line_without_repeats() {
        let e = Outer(std::io::Error::other("the model thread is gone"));
        assert_eq!(error_chain(&e), "generating: the model thread is gone");
        let io = std::io::Error::other("disk gone");
        let e = crate::protocol::cluster::WireError::Image(io);
        assert_eq!(error_chain(&e), "screenshot: disk gone");
    }
}
