//! Policy factories: what the Inference actor builds its policies from (a scripted policy per
//! episode, or a model served on its own thread).

use crate::action::Action;
use crate::inference::model_policy::ModelPolicy;
use crate::inference::policy::{OraclePolicy, Policy, PolicyError, RandomPolicy};
use crate::inference::remote::RemoteInference;
use crate::observation::Observation;
use crate::task::TaskInstance;

/// Builds policies for the inference actor (one per episode: scripted policies keep
/// per-episode state).
pub trait PolicyFactory: Send + Sync + 'static {
    fn name(&self) -> &'static str;
    fn create(&self, stream: u64) -> Box<dyn Policy>;
    /// A model policy: the Inference actor then serves it on its model thread, batching every
    /// worker's steps together, instead of running one session per episode.
    fn model(&self) -> Option<&ModelPolicy> {
        None
    }
    /// A policy served by an OpenAI-compatible engine: the Inference actor then sends each
    /// step to it (the engine batches) instead of running a session per episode.
    fn engine(&self) -> Option<&crate::inference::engine::policy::EnginePolicy> {
        None
    }
    /// A policy served by cluster nodes (`--policy remote`): the Inference actor then sends
    /// each step to a node's inference host.
    fn remote(&self) -> Option<&RemoteInference> {
        None
    }
}

/// The scripted policies, by name.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ScriptedPolicy {
    Oracle,
    Random { seed: u64 },
}

impl PolicyFactory for ScriptedPolicy {
    fn name(&self) -> &'static str {
        match self {
            ScriptedPolicy::Oracle => "oracle",
            ScriptedPolicy::Random { .. } => "random",
        }
    }

    fn create(&self, stream: u64) -> Box<dyn Policy> {
        match self {
            ScriptedPolicy::Oracle => Box::new(OraclePolicy::new()),
            ScriptedPolicy::Random { seed } => Box::new(RandomPolicy::new(seed ^ stream)),
        }
    }
}

impl PolicyFactory for ModelPolicy {
    fn name(&self) -> &'static str {
        "model"
    }

    fn create(&self, _stream: u64) -> Box<dyn Policy> {
        self.session()
    }

    fn model(&self) -> Option<&ModelPolicy> {
        Some(self)
    }
}

/// What a remote policy's `create` gives: the policy lives on a node, so a session here (which
/// nothing in a rollout asks for: the Inference actor routes every step to the node) refuses.
struct OnNode;

impl Policy for OnNode {
    fn name(&self) -> &'static str {
        "remote"
    }

    fn begin(&mut self, task: &TaskInstance) -> Result<(), PolicyError> {
        Err(PolicyError::Unsupported {
            policy: "remote",
            task: task.template.clone(),
            why: "the policy is served by a cluster node, not in this process".into(),
        })
    }

    fn act(&mut self, _obs: &Observation) -> Result<Action, PolicyError> {
        Err(PolicyError::NoEpisode("remote"))
    }
}

impl PolicyFactory for RemoteInference {
    fn name(&self) -> &'static str {
        "remote"
    }

    fn create(&self, _stream: u64) -> Box<dyn Policy> {
        Box::new(OnNode)
    }

    fn remote(&self) -> Option<&RemoteInference> {
        Some(self)
    }
}

impl PolicyFactory for crate::inference::engine::policy::EnginePolicy {
    fn name(&self) -> &'static str {
        "engine"
    }

    fn create(&self, _stream: u64) -> Box<dyn Policy> {
        Box::new(crate::inference::engine::policy::EngineSession::new(
            self.clone(),
        ))
    }

    fn engine(&self) -> Option<&crate::inference::engine::policy::EnginePolicy> {
        Some(self)
    }
}
