//! The scripted policies' sessions, as plain logic: one policy per episode (an oracle keeps its
//! plan, a random policy its stream), created at the episode's first step and dropped at its
//! end or at its first error. The Inference actor calls these as each step's request comes.

use std::collections::hash_map::Entry;
use std::collections::HashMap;
use std::panic::AssertUnwindSafe;
use std::sync::Arc;

use crate::inference::factory::PolicyFactory;
use crate::inference::policy::{Decision, InferenceError, Policy};
use crate::observation::Observation;
use crate::task::TaskInstance;

/// The live sessions of one scripted policy.
pub struct ScriptedSessions {
    factory: Arc<dyn PolicyFactory>,
    sessions: HashMap<String, Box<dyn Policy>>,
    /// Streams handed out so far (each session's random stream).
    streams: u64,
    version: u64,
}

impl ScriptedSessions {
    pub fn new(factory: Arc<dyn PolicyFactory>, version: u64) -> ScriptedSessions {
        ScriptedSessions {
            factory,
            sessions: HashMap::new(),
            streams: 0,
            version,
        }
    }

    /// Sessions open now.
    pub fn len(&self) -> usize {
        self.sessions.len()
    }

    pub fn is_empty(&self) -> bool {
        self.sessions.is_empty()
    }

    /// The episode is over.
    pub fn end(&mut self, episode: &str) {
        self.sessions.remove(episode);
    }

    /// The action for step `step` of `episode` on `obs`. A session is begun at step 0; a later
    /// step without one (its session was lost with a restarted actor) is refused, since a
    /// scripted session begun mid-episode would replay its plan from the start. A policy that
    /// fails or panics ends its session.
    pub fn act(
        &mut self,
        episode: &str,
        task: &TaskInstance,
        obs: &Observation,
        step: u32,
    ) -> Result<Decision, InferenceError> {
        let name = self.factory.name();
        let fail = |detail: String| InferenceError::Policy {
            policy: name,
            episode: episode.to_string(),
            detail,
        };
        let policy = match self.sessions.entry(episode.to_string()) {
            Entry::Occupied(o) => o.into_mut(),
            Entry::Vacant(_) if step > 0 => {
                return Err(fail(format!(
                    "no session at step {step}: it was lost when the inference actor \
                     restarted; the episode must be retried"
                )));
            }
            Entry::Vacant(v) => {
                self.streams += 1;
                let mut p = self.factory.create(self.streams);
                p.begin(task).map_err(|e| fail(e.to_string()))?;
                v.insert(p)
            }
        };
        let answer = match std::panic::catch_unwind(AssertUnwindSafe(|| policy.act(obs))) {
            Ok(Ok(action)) => Ok(Decision::scripted(action, self.version)),
            Ok(Err(e)) => Err(fail(e.to_string())),
            Err(_) => Err(fail("the policy panicked".into())),
        };
        if answer.is_err() {
            self.sessions.remove(episode);
        }
        answer
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::emulator::env::Env;
    use crate::emulator::sim::{tasks, SimConfig, SimWorld};
    use crate::inference::factory::ScriptedPolicy;
    use crate::inference::policy::PolicyError;

    fn setup() -> (ScriptedSessions, TaskInstance, Observation) {
        let task = tasks::suite(3, 1, &["settings.wifi".to_string()]).remove(0);
        let obs = SimWorld::new(SimConfig::default()).reset(&task).unwrap();
        (
            ScriptedSessions::new(Arc::new(ScriptedPolicy::Oracle), 7),
            task,
            obs,
        )
    }

    #[test]
    fn a_session_begins_at_step_zero_answers_with_the_version_and_ends() {
        let (mut s, task, obs) = setup();
        let d = s.act("e1", &task, &obs, 0).unwrap();
        assert_eq!((d.version, d.output, d.format_error), (7, None, None));
        assert_eq!(s.len(), 1);
        s.act("e1", &task, &obs, 1).unwrap();
        assert_eq!(s.len(), 1, "the same session goes on");
        s.end("e1");
        assert!(s.is_empty());
    }

    #[test]
    fn a_step_past_zero_without_a_session_is_refused_for_a_retry() {
        let (mut s, task, obs) = setup();
        let e = s.act("lost", &task, &obs, 3).unwrap_err();
        assert!(e.to_string().contains("no session at step 3"), "{e}");
        assert!(e.to_string().contains("must be retried"), "{e}");
        assert!(s.is_empty(), "nothing was begun");
    }

    /// A policy whose `act` panics: the panic becomes the step's error and its session ends.
    struct Panicking;

    impl Policy for Panicking {
        fn name(&self) -> &'static str {
            "panicking"
        }
        fn begin(&mut self, _: &TaskInstance) -> Result<(), PolicyError> {
            Ok(())
        }
        fn act(&mut self, _: &Observation) -> Result<crate::action::Action, PolicyError> {
            panic!("boom")
        }
    }

    struct PanickingFactory;

    impl PolicyFactory for PanickingFactory {
        fn name(&self) -> &'static str {
            "panicking"
        }
        fn create(&self, _: u64) -> Box<dyn Policy> {
            Box::new(Panicking)
        }
    }

    #[test]
    fn a_panicking_policy_fails_the_step_and_ends_its_session() {
        let (_, task, obs) = setup();
        let mut s = ScriptedSessions::new(Arc::new(PanickingFactory), 0);
        let e = s.act("e", &task, &obs, 0).unwrap_err();
        assert!(e.to_string().contains("the policy panicked"), "{e}");
        assert!(s.is_empty());
    }
}
