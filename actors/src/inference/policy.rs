//! The `Policy` trait and the scripted policies, each named for what it is: the SimWorld
//! [`OraclePolicy`] (an expert that reads the UI tree, the source of demonstrations and the
//! ceiling) and the [`RandomPolicy`] (uniform over the action space, the floor).

use rand::seq::IndexedRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use thiserror::Error;

use crate::action::{Action, ActionKind, ScrollDirection};
use crate::emulator::sim::apps::{App, Realism};
use crate::emulator::sim::oracle::Oracle;
use crate::emulator::sim::tasks;
use crate::observation::Observation;
use crate::task::{splitmix64, TaskInstance};

/// Why a policy could not act.
#[derive(Debug, Error)]
pub enum PolicyError {
    #[error("policy {policy} cannot play task {task}: {why}")]
    Unsupported {
        policy: &'static str,
        task: String,
        why: String,
    },
    #[error("policy {0} was asked to act before an episode began")]
    NoEpisode(&'static str),
    #[error("the policy model failed: {0}")]
    Model(String),
}

/// Chooses actions for one episode at a time.
pub trait Policy: Send {
    /// The policy's name, as reports and metrics label it.
    fn name(&self) -> &'static str;

    /// Starts an episode of `task`.
    fn begin(&mut self, task: &TaskInstance) -> Result<(), PolicyError>;

    /// The next action given the current observation.
    fn act(&mut self, obs: &Observation) -> Result<Action, PolicyError>;
}

/// The SimWorld oracle as a policy: rebuilds the task's plan from the instance (deterministic)
/// and grounds it on each observation's UI tree.
#[derive(Default)]
pub struct OraclePolicy {
    oracle: Option<Oracle>,
}

impl OraclePolicy {
    pub fn new() -> OraclePolicy {
        OraclePolicy::default()
    }

    /// Why the oracle gave up in this episode, if it did.
    pub fn failure(&self) -> Option<&str> {
        self.oracle.as_ref().and_then(|o| o.failure.as_deref())
    }
}

impl Policy for OraclePolicy {
    fn name(&self) -> &'static str {
        "oracle"
    }

    fn begin(&mut self, task: &TaskInstance) -> Result<(), PolicyError> {
        let template = tasks::find(&task.template).ok_or_else(|| PolicyError::Unsupported {
            policy: "oracle",
            task: task.template.clone(),
            why: "not a SimWorld task template".into(),
        })?;
        let (_, sim) = tasks::generate(template, task.seed, &Realism::default());
        self.oracle = Some(Oracle::new(sim.plan));
        Ok(())
    }

    fn act(&mut self, obs: &Observation) -> Result<Action, PolicyError> {
        let oracle = self
            .oracle
            .as_mut()
            .ok_or(PolicyError::NoEpisode("oracle"))?;
        Ok(oracle.act(obs))
    }
}

/// Uniform over action kinds, with uniform positions, directions, apps and short random words:
/// the floor every success-rate table should beat.
pub struct RandomPolicy {
    rng: ChaCha8Rng,
    seed: u64,
}

impl RandomPolicy {
    pub fn new(seed: u64) -> RandomPolicy {
        RandomPolicy {
            rng: ChaCha8Rng::seed_from_u64(seed),
            seed,
        }
    }
}

const RANDOM_WORDS: &[&str] = &[
    "hello", "test", "alarm", "note", "42", "yes", "Sam", "10:30",
];

impl Policy for RandomPolicy {
    fn name(&self) -> &'static str {
        "random"
    }

    fn begin(&mut self, task: &TaskInstance) -> Result<(), PolicyError> {
        // Reseed per episode so an episode's actions do not depend on what ran before it.
        self.rng = ChaCha8Rng::seed_from_u64(splitmix64(self.seed ^ task.seed));
        Ok(())
    }

    fn act(&mut self, _obs: &Observation) -> Result<Action, PolicyError> {
        let r = &mut self.rng;
        let kind = ActionKind::ALL[r.random_range(0..ActionKind::ALL.len())];
        Ok(match kind {
            ActionKind::Click => Action::click(r.random(), r.random()),
            ActionKind::LongPress => Action::LongPress {
                x: r.random(),
                y: r.random(),
            },
            ActionKind::Scroll => Action::scroll(ScrollDirection::ALL[r.random_range(0..4)]),
            ActionKind::OpenApp => Action::OpenApp {
                app: App::ALL[r.random_range(0..App::ALL.len())]
                    .name()
                    .to_string(),
            },
            ActionKind::InputText => Action::InputText {
                text: RANDOM_WORDS.choose(r).copied().unwrap_or("x").to_string(),
            },
            ActionKind::NavigateHome => Action::NavigateHome,
            ActionKind::NavigateBack => Action::NavigateBack,
            ActionKind::Wait => Action::Wait,
            ActionKind::Complete => Action::Complete { answer: None },
            ActionKind::Impossible => Action::Impossible,
        })
    }
}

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
    #[error("the inference engine: {0}")]
    Engine(#[source] crate::inference::engine::EngineError),
    /// A node serving inference (`segactl node --serve-inference`) failed the request, left,
    /// or answered something a worker must not act on.
    #[error("on node {node}: {detail}")]
    Remote { node: String, detail: String },
    /// No node serving inference joined (or came back) within the wait.
    #[error(
        "no node serves inference (`segactl node --serve-inference`) after waiting {waited_ms} ms"
    )]
    NoRemote { waited_ms: u64 },
}

/// A policy's answer (serializable: a node serving inference sends it to the head).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Decision {
    pub action: Action,
    /// Raw model output, when the policy produces text.
    pub output: Option<String>,
    pub version: u64,
    /// Why the output did not parse (the action is then a `wait`); `None` when it did.
    pub format_error: Option<String>,
    /// The model's `<History_Summary>`: the next step's "Previous History Summary".
    pub summary: Option<String>,
    /// Each generated token's log-probability under the policy that sampled it (GRPO's π_old),
    /// when the policy is a model.
    pub logprobs: Option<Vec<f32>>,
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
            logprobs: None,
        }
    }
}
