//! An episode as an EnvWorker plays it, as plain logic: the steps assembled from each decision
//! and env outcome, TTME's contexts and the ψ(o_t) pooled into the experience's k^task, the
//! training contexts a learner gets, and the lesson (experience and rule) the episode leaves.
//! The worker actor only does the I/O around it (env calls, peer messages); everything here is
//! unit-tested without an actor system.

use std::sync::Arc;

use crate::action::Action;
use crate::dispatcher::ledger::Assignment;
use crate::emulator::env::StepOutcome;
use crate::learner::dataset::Example;
use crate::learner::reward::Reference;
use crate::memory::encoders::l2_normalize;
use crate::memory::episodic::{describe_screen, target_label, EpisodicWindow};
use crate::memory::experiential::ExperienceDraft;
use crate::memory::semantic::{RuleDraft, RuleSource};
use crate::memory::StepContext;
use crate::observation::Observation;
use crate::prompt::PromptContext;
use crate::protocol::{Decision, Evidence, Retrieval, TrainingContext};
use crate::task::{StateProbe, TaskInstance};
use crate::trajectory::{EpisodeRecord, Step, StepMemory};
use crate::verifier::summary;

/// What an episode has gathered so far.
pub struct Playthrough {
    pub episode_id: String,
    pub task: Arc<TaskInstance>,
    pub replica: u32,
    pub steps: Vec<Step>,
    /// The probe at the start, and the one after the last step (SimWorld's replay is checked
    /// against the two).
    pub before: StateProbe,
    after: Option<StateProbe>,
    /// The probe after every step, kept only where the Verifier judges sub-goals on them (adb
    /// devices): a probe is the phone's whole state, and SimWorld replays instead.
    states: Option<Vec<StateProbe>>,
    /// The episodic window C^epi of this episode: kept by the worker whether or not the
    /// rollout has TTME's Memory actor, since every training example carries one (the
    /// dataset builders rebuild it from the recorded steps) and a prompt without it would be
    /// one the model never saw in training.
    window: EpisodicWindow,
    /// Whether each step retrieves C^sem and C^exp from the Memory actor first.
    memory: bool,
    /// Σ ψ(o_t) over the episode: k^task of the experience it leaves.
    screen_sum: Vec<f32>,
    /// The model's own summary of its progress, fed back at the next step.
    pub history: Option<String>,
    /// With a learner: each step's context exactly as the policy saw it.
    learn: Option<Vec<TrainingContext>>,
    /// The oldest policy version among the steps so far.
    oldest: u64,
}

/// One step's memory: the contexts the policy gets, and the ids the step records.
pub struct StepMemoryContext {
    pub context: Arc<StepContext>,
    pub ids: StepMemory,
}

impl Playthrough {
    /// An episode of `a` starting from `before`; `horizon` is H of the episodic window,
    /// `memory` whether the rollout has TTME's Memory actor to retrieve from, `learning`
    /// whether a learner takes its contexts.
    pub fn new(
        a: &Assignment,
        before: StateProbe,
        horizon: usize,
        memory: bool,
        learning: bool,
    ) -> Playthrough {
        Playthrough {
            episode_id: a.episode_id.clone(),
            task: a.task.clone(),
            replica: a.replica,
            steps: Vec::new(),
            before,
            after: None,
            states: None,
            window: EpisodicWindow::new(horizon),
            memory,
            screen_sum: Vec::new(),
            history: None,
            learn: learning.then(Vec::new),
            oldest: u64::MAX,
        }
    }

    /// Keeps the probe after every step for the Verifier (where it judges sub-goals on them),
    /// not only the last.
    pub fn keeping_every_probe(mut self, keep: bool) -> Playthrough {
        self.states = keep.then(Vec::new);
        self
    }

    /// Whether the probe after every step is kept ([`probed_after`]'s `every`).
    pub fn keeps_every_probe(&self) -> bool {
        self.states.is_some()
    }

    /// Whether the episode reads TTME's memory (each step then retrieves first).
    pub fn has_memory(&self) -> bool {
        self.memory
    }

    /// The contexts of a step without a memory: the episodic window alone.
    pub fn window_context(&self) -> Arc<StepContext> {
        Arc::new(StepContext {
            episodic: self.window.context(),
            memory: Default::default(),
        })
    }

    /// The probe after the last step (the start's before any).
    pub fn after(&self) -> &StateProbe {
        let kept = self.states.as_ref().and_then(|s| s.last());
        kept.or(self.after.as_ref()).unwrap_or(&self.before)
    }

    /// Takes a step's retrieval: pools its ψ(o_t) and builds the policy's contexts.
    pub fn retrieved(&mut self, r: Retrieval) -> StepMemoryContext {
        if self.screen_sum.is_empty() {
            self.screen_sum = vec![0.0; r.screen_key.len()];
        }
        for (s, v) in self.screen_sum.iter_mut().zip(r.screen_key.iter()) {
            *s += v;
        }
        let ids = StepMemory {
            semantic: crate::memory::bank::ids(&r.context.semantic),
            experiential: crate::memory::bank::ids(&r.context.experiential),
            rules: crate::memory::texts(&r.context.semantic),
            experiences: crate::memory::texts(&r.context.experiential),
        };
        let context = Arc::new(StepContext {
            episodic: self.window.context(),
            memory: r.context,
        });
        StepMemoryContext { context, ids }
    }

    /// Takes the policy's decision on `obs`: with a learner, the step's training context (the
    /// prompt as the policy saw it, versioned by the oldest policy so far); the model's summary
    /// becomes the next step's history.
    pub fn decided(
        &mut self,
        index: u32,
        obs: &Observation,
        context: Option<&StepContext>,
        decision: &Decision,
    ) {
        if let Some(learn) = &mut self.learn {
            self.oldest = self.oldest.min(decision.version);
            let ctx = PromptContext::of_step(&self.task.instruction, self.history.clone(), context)
                .on_screen(obs);
            learn.push(TrainingContext {
                example: Example {
                    episode: self.episode_id.clone(),
                    step: index,
                    context: ctx,
                    target: decision.output.clone().unwrap_or_default(),
                    reference: Reference::on_screen(decision.action.clone(), obs),
                    screenshot: Some(obs.screenshot.clone()),
                },
                policy_version: self.oldest,
            });
        }
        self.history = decision.summary.clone();
    }

    /// Records the step the env took, with the probe after it where it was probed
    /// ([`probed_after`]); returns the next observation when the episode goes on.
    #[allow(clippy::too_many_arguments)]
    pub fn stepped(
        &mut self,
        index: u32,
        obs: Observation,
        decision: Decision,
        outcome: &StepOutcome,
        probe: Option<StateProbe>,
        next: Option<Observation>,
        screenshot: Option<String>,
        memory: Option<StepMemory>,
    ) -> Option<Observation> {
        self.steps.push(Step {
            index,
            format_ok: decision.format_error.is_none(),
            effective: outcome.effective,
            time_ms: obs.time_ms,
            elapsed_ms: outcome.elapsed_ms,
            policy_version: decision.version,
            screenshot,
            target: target_label(&obs, &decision.action),
            screen: Some(describe_screen(&obs)),
            screen_text: crate::prompt::render::accessibility_text(&obs),
            memory,
            logprobs: decision.logprobs,
            output: decision.output,
            format_error: decision.format_error,
            action: decision.action,
        });
        match (&mut self.states, probe) {
            (Some(all), Some(p)) => all.push(p),
            (None, Some(p)) => self.after = Some(p),
            (_, None) => {}
        }
        let n = next.filter(|_| !outcome.done)?;
        let action: &Action = &self.steps[self.steps.len() - 1].action;
        self.window.push(&obs, action, &n);
        Some(n)
    }

    /// How far behind the newest policy of the episode each step's policy was.
    pub fn staleness(&self) -> Vec<u64> {
        let newest = self
            .steps
            .iter()
            .map(|s| s.policy_version)
            .max()
            .unwrap_or(0);
        self.steps
            .iter()
            .map(|s| newest - s.policy_version)
            .collect()
    }

    /// The record the Verifier judges (outcome not yet filled in); the steps move into it.
    pub fn take_draft(&mut self, policy: &str) -> EpisodeRecord {
        EpisodeRecord::draft(
            self.episode_id.clone(),
            (*self.task).clone(),
            self.replica,
            policy.to_string(),
            std::mem::take(&mut self.steps),
        )
    }

    /// What the Verifier judges the episode on. Its probes are moved out, not copied (the
    /// episode is over): `before` and [`Playthrough::after`] are empty probes from then on.
    pub fn take_evidence(&mut self) -> Evidence {
        let states = self.states.take().unwrap_or_default();
        let after = match (states.last(), self.after.take()) {
            (Some(last), _) => last.clone(),
            (None, Some(after)) => after,
            (None, None) => self.before.clone(),
        };
        Evidence {
            episode_id: self.episode_id.clone(),
            task: self.task.clone(),
            actions: self.steps.iter().map(|s| s.action.clone()).collect(),
            before: std::mem::take(&mut self.before),
            after,
            states,
        }
    }

    /// The training contexts for the learner (none without one).
    pub fn take_training(&mut self) -> Option<Vec<TrainingContext>> {
        self.learn.take()
    }

    /// Whether the episode leaves a lesson in memory (the rollout has one).
    pub fn remembers(&self) -> bool {
        self.memory
    }

    /// The chat (system, user) a model policy writes this episode's reflection g(τ) from.
    pub fn reflection_prompt(record: &EpisodeRecord) -> (String, String) {
        summary::reflection_prompt(record)
    }

    /// The lesson a judged episode leaves in memory: its experience, keyed by the pooled and
    /// normalised ψ, with g(τ) as the model wrote it (`reflection`: its text, `None` for a
    /// scripted policy, or why asking failed) where it reads as one, else the rule-based
    /// reflection; and a navigation rule when it succeeded. Ids are qualified by `run_id` (the
    /// memory outlives runs). `None` without a memory.
    pub fn lesson(
        &self,
        record: &EpisodeRecord,
        run_id: &str,
        reflection: Result<Option<String>, String>,
    ) -> Option<Lesson> {
        if !self.memory {
            return None;
        }
        let mut key = self.screen_sum.clone();
        l2_normalize(&mut key);
        let (mut experience, fallback) =
            summary::choose_reflection(summary::experience(record, key), reflection);
        experience.episode_id = format!("{run_id}/{}", record.episode_id);
        let mut rule = summary::navigation_rule(record);
        if let Some(RuleSource::Learned { episode }) = rule.as_mut().map(|r| &mut r.source) {
            *episode = experience.episode_id.clone();
        }
        Some(Lesson {
            experience,
            rule,
            fallback: fallback.err().map(summary::Fallback::as_str),
        })
    }
}

/// Tokens a model's reflection may take.
pub const REFLECTION_TOKENS: usize = summary::REFLECTION_TOKENS;

/// What an episode leaves in memory.
pub struct Lesson {
    pub experience: ExperienceDraft,
    pub rule: Option<RuleDraft>,
    /// Why g(τ) is the rule-based reflection (`no_model`, `failed`, `malformed`); `None` when
    /// the model wrote it.
    pub fallback: Option<&'static str>,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::emulator::env::Env;
    use crate::emulator::episode::probed_after;
    use crate::emulator::sim::{tasks, SimConfig, SimWorld};
    use crate::memory::episodic::DEFAULT_HORIZON;
    use crate::memory::{MemoryContext, Retrieved};
    use crate::trajectory::Outcome;

    fn start(horizon: Option<usize>, learning: bool) -> (SimWorld, Playthrough, Observation) {
        let (h, memory) = (horizon.unwrap_or(DEFAULT_HORIZON), horizon.is_some());
        let task = tasks::suite(7, 1, &["contacts.".to_string()]).remove(0);
        let mut sim = SimWorld::new(SimConfig::default());
        let obs = sim.reset(&task).unwrap();
        let before = sim.probe().unwrap();
        let a = Assignment {
            episode_id: format!("{}#0/0", task.template),
            task: Arc::new(task),
            group: 0,
            replica: 0,
            generation: 0,
            attempt: 1,
        };
        (sim, Playthrough::new(&a, before, h, memory, learning), obs)
    }

    fn decision(action: Action, format_error: Option<&str>, version: u64) -> Decision {
        Decision {
            action,
            output: Some("<Answer>…</Answer>".into()),
            version,
            format_error: format_error.map(String::from),
            summary: Some(format!("summary after v{version}")),
            logprobs: Some(vec![-0.5, -0.25]),
        }
    }

    fn retrieval(key: &[f32], id: u64) -> Retrieval {
        let hit = Retrieved {
            id,
            score: 0.5,
            text: "a rule".into(),
            success: None,
        };
        Retrieval {
            context: MemoryContext {
                semantic: vec![hit.clone()],
                experiential: vec![Retrieved {
                    success: Some(true),
                    ..hit
                }],
            },
            screen_key: key.into(),
        }
    }

    /// Plays `action` on `sim` and records it in `play`.
    fn act(
        sim: &mut SimWorld,
        play: &mut Playthrough,
        index: u32,
        obs: Observation,
        d: Decision,
        memory: Option<StepMemory>,
    ) -> Option<Observation> {
        let outcome = sim.step(&d.action).unwrap();
        let probe = sim.probe().unwrap();
        let next = (!outcome.done).then(|| sim.observe().unwrap());
        play.stepped(index, obs, d, &outcome, Some(probe), next, None, memory)
    }

    /// A SimWorld worker probes the step that may end the episode and no other: the replay is
    /// checked against the start and the end alone, and a probe is the phone's whole state.
    #[test]
    fn only_the_step_that_may_end_a_simworld_episode_is_probed() {
        let (mut sim, mut play, obs) = start(None, false);
        let budget = play.task.step_budget;
        assert!(budget >= 2, "a budget of {budget}");
        let probes =
            |p: &Playthrough, i, done| probed_after(p.keeps_every_probe(), i, budget, done);
        assert!(
            !probes(&play, 0, false),
            "a mid-episode step's probe is dropped unread"
        );
        assert!(
            probes(&play, 0, true),
            "a step that ends the episode is probed"
        );
        assert!(
            probes(&play, budget - 1, false),
            "the budget's last step ends it"
        );
        let d = decision(Action::Wait, None, 0);
        play.decided(0, &obs, None, &d);
        let outcome = sim.step(&d.action).unwrap();
        let next = sim.observe().ok();
        play.stepped(0, obs, d, &outcome, None, next, None, None);
        assert_eq!(
            play.after(),
            &play.before,
            "a step without a probe moves no end"
        );
        let (_, every, _) = start(None, false);
        let every = every.keeping_every_probe(true);
        assert!(
            probes(&every, 0, false),
            "adb's Verifier reads every step's"
        );
    }

    #[test]
    fn a_step_with_a_format_failure_is_recorded_as_one_and_the_episode_goes_on() {
        let (mut sim, mut play, obs) = start(None, false);
        let d = decision(Action::Wait, Some("no <Answer> tag"), 3);
        play.decided(0, &obs, None, &d);
        let next = act(&mut sim, &mut play, 0, obs, d, None);
        assert!(next.is_some(), "a wait does not end the episode");
        let s = &play.steps[0];
        assert!(!s.format_ok);
        assert_eq!(s.format_error.as_deref(), Some("no <Answer> tag"));
        assert_eq!((s.index, s.policy_version), (0, 3));
        assert_eq!(play.history.as_deref(), Some("summary after v3"));
        let end = sim.probe().unwrap();
        assert_eq!(play.after(), &end, "the last step's probe is kept");
        let e = play.take_evidence();
        assert!(e.states.is_empty(), "SimWorld keeps no per-step probe");
        assert_eq!(e.after, end, "but the last one");
        assert_eq!(e.actions, vec![Action::Wait]);
        assert_eq!(e.episode_id, play.episode_id);
        assert!(play.take_training().is_none(), "no learner, no contexts");
    }

    #[test]
    fn effective_and_ineffective_steps_are_told_apart_and_the_window_follows_the_screen() {
        let (mut sim, mut play, obs) = start(Some(4), false);
        // A tap on nothing changes nothing; opening the app does.
        let miss = decision(Action::Click { x: 0.999, y: 0.001 }, None, 0);
        let r = play.retrieved(retrieval(&[1.0, 0.0], 1));
        assert!(
            r.context.episodic.is_empty(),
            "no transition before the first step"
        );
        let obs = act(&mut sim, &mut play, 0, obs, miss, Some(r.ids)).unwrap();
        let open = decision(
            Action::OpenApp {
                app: "Contacts".into(),
            },
            None,
            0,
        );
        let r = play.retrieved(retrieval(&[0.0, 1.0], 2));
        assert_eq!(
            r.context.episodic.len(),
            1,
            "the first step is in the window"
        );
        act(&mut sim, &mut play, 1, obs, open, Some(r.ids)).unwrap();
        let effective: Vec<bool> = play.steps.iter().map(|s| s.effective).collect();
        assert_eq!(effective, vec![false, true]);
        let ids = play.steps[1].memory.as_ref().unwrap();
        assert_eq!(
            (ids.semantic.clone(), ids.experiential.clone()),
            (vec![2], vec![2])
        );
        // The texts the prompt showed, for datasets built from the step.
        assert_eq!(
            (ids.rules.as_slice(), ids.experiences.as_slice()),
            (&["a rule".to_string()][..], &["a rule".to_string()][..])
        );
        assert_eq!(play.after(), &sim.probe().unwrap());
    }

    /// Where the Verifier judges sub-goals on the episode's own probes, every step's is kept,
    /// in order, and the last is the episode's end.
    #[test]
    fn keeping_every_probe_keeps_one_per_step() {
        let (mut sim, play, mut obs) = start(None, false);
        let mut play = play.keeping_every_probe(true);
        let mut seen = Vec::new();
        for i in 0..3 {
            let d = decision(Action::Wait, None, 0);
            play.decided(i, &obs, None, &d);
            obs = act(&mut sim, &mut play, i, obs, d, None).unwrap();
            seen.push(sim.probe().unwrap());
        }
        assert_eq!(play.after(), seen.last().unwrap());
        let e = play.take_evidence();
        assert_eq!(&e.after, seen.last().unwrap());
        assert_eq!(e.states, seen);
    }

    #[test]
    fn the_lesson_keys_the_experience_by_the_normalised_pooled_screens() {
        let (mut sim, mut play, obs) = start(Some(2), true);
        let mut obs = Some(obs);
        for (i, key) in [[3.0f32, 0.0], [0.0, 4.0]].iter().enumerate() {
            play.retrieved(retrieval(key, i as u64));
            let d = decision(Action::Wait, None, 5 - i as u64);
            let o = obs.take().unwrap();
            play.decided(i as u32, &o, None, &d);
            obs = act(&mut sim, &mut play, i as u32, o, d, None);
        }
        // Staleness is against the newest version of the episode.
        assert_eq!(play.staleness(), vec![0, 1]);
        let mut record = play.take_draft("model");
        assert_eq!((record.outcome, record.steps.len()), (Outcome::Error, 2));
        assert!(play.steps.is_empty(), "the steps moved into the draft");
        record.outcome = Outcome::Failure;
        let Lesson {
            experience, rule, ..
        } = play.lesson(&record, "run-1", Ok(None)).unwrap();
        let k = &experience.task_key;
        assert!(
            (k[0] - 0.6).abs() < 1e-6 && (k[1] - 0.8).abs() < 1e-6,
            "{k:?}"
        );
        assert_eq!(
            experience.episode_id,
            format!("run-1/{}", record.episode_id)
        );
        assert!(rule.is_none(), "a failure teaches no navigation rule");
        // Training contexts carry the oldest version so far.
        let versions: Vec<u64> = play
            .take_training()
            .unwrap()
            .iter()
            .map(|c| c.policy_version)
            .collect();
        assert_eq!(versions, vec![5, 4]);
    }

    #[test]
    fn without_a_memory_the_episodic_window_is_still_kept() {
        // Training examples always carry the window (the dataset builders rebuild it), so a
        // memory-less rollout or evaluation must prompt with it too.
        let (mut sim, mut play, obs) = start(None, false);
        assert!(play.window_context().episodic.is_empty());
        let open = decision(
            Action::OpenApp {
                app: "Contacts".into(),
            },
            None,
            0,
        );
        act(&mut sim, &mut play, 0, obs, open, None).unwrap();
        let context = play.window_context();
        assert_eq!(context.episodic.len(), 1);
        assert!(
            context.episodic[0].action.contains("Contacts"),
            "{context:?}"
        );
        assert_eq!(context.memory, MemoryContext::default());
    }

    #[test]
    fn without_a_memory_there_is_no_lesson() {
        let (_, mut play, _) = start(None, false);
        let record = play.take_draft("oracle");
        assert!(play.lesson(&record, "run", Ok(None)).is_none());
        assert!(!play.has_memory());
        assert_eq!(play.after(), &play.before);
    }
}
