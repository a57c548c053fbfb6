//! One step's request for a decision: what an EnvWorker asks the Inference actor for, what the
//! engine backend renders into a chat, and what crosses the wire to a node serving inference.
//! One type for all three, so a field added to a step reaches every backend.

use std::sync::Arc;

use crate::memory::StepContext;
use crate::observation::Observation;
use crate::task::TaskInstance;

#[derive(Clone, Debug)]
pub struct StepRequest {
    /// The episode's session (a scripted policy keeps per-episode state under it).
    pub episode: String,
    pub task: Arc<TaskInstance>,
    pub obs: Observation,
    /// TTME's contexts for this step (scripted policies do not read them).
    pub context: Option<Arc<StepContext>>,
    /// The step's index in the episode (a model's sampling seed mixes it in).
    pub step: u32,
    /// The model's history summary from the previous step.
    pub history: Option<String>,
}
