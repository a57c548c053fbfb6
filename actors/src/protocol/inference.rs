//! The Inference actor's messages: a step's decision, weight updates, the model server.

use std::sync::Arc;

use ractor::RpcReplyPort;
use thiserror::Error;

use crate::action::Action;
use crate::inference::model::server::ModelServer;
use crate::memory::StepContext;
use crate::observation::Observation;
use crate::task::TaskInstance;

#[derive(Debug, Error)]
pub enum InferenceError {
    #[error("policy {policy} failed on {episode}: {detail}")]
    Policy {
        policy: &'static str,
        episode: String,
        detail: String,
    },
    #[error("the inference thread is gone")]
    Closed,
    #[error("the model failed: {0}")]
    Model(String),
    #[error("policy {0} has no weights to update (only a model policy does)")]
    NoWeights(&'static str),
}

/// A policy's answer.
#[derive(Clone, Debug, PartialEq)]
pub struct Decision {
    pub action: Action,
    /// Raw model output, when the policy produces text.
    pub output: Option<String>,
    pub version: u64,
    /// Why the output did not parse (the action is then a `wait`); `None` when it did.
    pub format_error: Option<String>,
    /// The model's `<History_Summary>`: the next step's "Previous History Summary".
    pub summary: Option<String>,
}

impl Decision {
    /// A scripted policy's answer: no text, always well-formed.
    pub fn scripted(action: Action, version: u64) -> Decision {
        Decision {
            action,
            output: None,
            version,
            format_error: None,
            summary: None,
        }
    }
}

pub enum InferenceMessage {
    /// The next action for an episode's current observation.
    Generate {
        episode: String,
        task: Arc<TaskInstance>,
        obs: Observation,
        /// TTME's contexts for this step (scripted policies do not read them).
        context: Option<Arc<StepContext>>,
        /// The step's index in the episode (a model's sampling seed mixes it in).
        step: u32,
        /// The model's history summary from the previous step.
        history: Option<String>,
        reply: RpcReplyPort<Result<Decision, InferenceError>>,
    },
    /// The episode is over: drop its session.
    End { episode: String },
    /// Serve `adapter` (a PEFT directory; `None` for the bare checkpoint) as `version` from the
    /// next batch on; answered with the version once it is in.
    UpdateWeights {
        version: u64,
        adapter: Option<std::path::PathBuf>,
        reply: RpcReplyPort<Result<u64, InferenceError>>,
    },
    /// The model thread's handle, for callers that sample through it directly (the learner's
    /// groups of G completions); `None` for scripted policies.
    Server {
        reply: RpcReplyPort<Option<ModelServer>>,
    },
}
