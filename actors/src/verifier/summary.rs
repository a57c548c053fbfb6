//! What a finished episode leaves in long-term memory: the reflective summary g(τ) of its
//! experience, and — for a success — a navigation rule for the semantic tier.
//!
//! The paper has the agent write g(τ). With a model policy the worker asks it
//! ([`reflection_prompt`], through the Inference actor and the rollout's continuous batch) and
//! keeps its answer where [`accept_reflection`] reads it as one; otherwise, and with scripted
//! policies, g(τ) is the *rule-based reflection*, built from what the episode recorded: the
//! outcome, the path as element labels and screens (never raw coordinates, which jitter
//! between instances), the parts of the check that failed, and actions that changed nothing.
//! The rule-based one is deterministic, so the same episode always yields the same memory;
//! each experience records which wrote it ([`Writer`]).

use crate::action::Action;
use crate::memory::experiential::{ExperienceDraft, Writer};
use crate::memory::semantic::{RuleDraft, RuleSource};
use crate::trajectory::{EpisodeRecord, Outcome, Step};

/// Steps a summary spells out; longer paths keep their first and last steps.
const PATH_STEPS: usize = 10;

/// One step as a summary names it: `tap 'Battery'`, `type "Bob"`, `scroll down`.
pub fn step_phrase(step: &Step) -> String {
    let on = |verb: &str| match &step.target {
        Some(t) => format!("{verb} '{t}'"),
        None => format!("{verb} at {}", step.action.describe()),
    };
    match &step.action {
        Action::Click { .. } => on("tap"),
        Action::LongPress { .. } => on("long-press"),
        Action::Scroll { direction, .. } => format!("scroll {}", direction.as_str()),
        Action::OpenApp { app } => format!("open {app}"),
        Action::InputText { text } => format!("type {text:?}"),
        Action::NavigateHome => "go home".into(),
        Action::NavigateBack => "go back".into(),
        Action::Wait => "wait".into(),
        Action::Complete { answer: Some(a) } => format!("answer {a:?}"),
        Action::Complete { answer: None } => "finish".into(),
        Action::Impossible => "declare it impossible".into(),
    }
}

fn path(steps: &[Step]) -> String {
    let phrases: Vec<String> = steps.iter().map(step_phrase).collect();
    if phrases.len() <= PATH_STEPS {
        return phrases.join(" → ");
    }
    let head = &phrases[..PATH_STEPS / 2];
    let tail = &phrases[phrases.len() - PATH_STEPS / 2..];
    format!(
        "{} → … ({} steps) … → {}",
        head.join(" → "),
        phrases.len() - PATH_STEPS,
        tail.join(" → ")
    )
}

/// The parts of the task's check that failed.
fn missed_parts(record: &EpisodeRecord) -> Vec<&str> {
    record
        .parts
        .iter()
        .filter(|(_, ok)| !ok)
        .map(|(name, _)| name.as_str())
        .collect()
}

/// g(τ) for a judged episode.
pub fn reflect(record: &EpisodeRecord) -> String {
    let n = record.steps.len();
    let instruction = &record.task.instruction;
    let ineffective = record.steps.iter().filter(|s| !s.effective).count();
    match record.outcome {
        Outcome::Success => format!(
            "Succeeded at \"{instruction}\" in {n} step{}: {}.",
            if n == 1 { "" } else { "s" },
            path(&record.steps)
        ),
        outcome => {
            let mut s = format!(
                "Failed at \"{instruction}\" after {n} step{} ({}): {}.",
                if n == 1 { "" } else { "s" },
                match outcome {
                    Outcome::BudgetExhausted => "ran out of steps",
                    Outcome::Error => "an error ended it",
                    _ => "the goal was not met",
                },
                path(&record.steps)
            );
            let missed = missed_parts(record);
            if !missed.is_empty() {
                s.push_str(&format!(" Not achieved: {}.", missed.join(", ")));
            }
            if ineffective > 0 {
                s.push_str(&format!(
                    " {ineffective} action{} changed nothing — check for a covering dialog or keyboard, or scroll to the target instead of repeating.",
                    if ineffective == 1 { "" } else { "s" }
                ));
            }
            if !record.completed && outcome != Outcome::Error {
                s.push_str(" The episode was never declared finished.");
            }
            s
        }
    }
}

/// The experience to remember, with k^task already pooled by the worker.
pub fn experience(record: &EpisodeRecord, task_key: Vec<f32>) -> ExperienceDraft {
    ExperienceDraft {
        episode_id: record.episode_id.clone(),
        template: record.task.template.clone(),
        instruction: record.task.instruction.clone(),
        success: record.outcome == Outcome::Success,
        score: record.score,
        summary: reflect(record),
        trajectory: record
            .steps
            .iter()
            .map(|s| match &s.target {
                Some(t) => format!("{} on '{t}'", s.action.describe()),
                None => s.action.describe(),
            })
            .collect(),
        policy: record.policy.clone(),
        task_key,
        written_by: Writer::Rules,
    }
}

/// Tokens a model's reflection may take.
pub const REFLECTION_TOKENS: usize = 64;

/// The prompt a model policy writes g(τ) from: the instruction, the path as element labels,
/// the outcome and the parts of the check that failed (the rule-based reflection's facts, as
/// a question).
pub fn reflection_prompt(record: &EpisodeRecord) -> (String, String) {
    let system = "You review a phone agent's finished attempt at a task. Reply with one or two                   sentences of advice for the next attempt at a similar task: what worked, or                   what to do differently. Plain text, no tags."
        .to_string();
    let outcome = match record.outcome {
        Outcome::Success => "succeeded",
        Outcome::BudgetExhausted => "ran out of steps",
        Outcome::Error => "ended in an error",
        Outcome::Failure => "failed",
    };
    let missed = missed_parts(record);
    let user = format!(
        "Task: {}\nSteps: {}\nOutcome: {outcome}\nFailed checks: {}\nAdvice:",
        record.task.instruction,
        if record.steps.is_empty() {
            "none".to_string()
        } else {
            path(&record.steps)
        },
        if missed.is_empty() {
            "none".to_string()
        } else {
            missed.join(", ")
        }
    );
    (system, user)
}

/// Why a model's reflection was not used.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Fallback {
    /// The policy is scripted: nobody to ask.
    NoModel,
    /// The request failed (the model errored, Inference was gone or too slow).
    Failed,
    /// The text was empty, cut off mid-sentence, carried markup, or was mostly not words.
    Malformed,
}

impl Fallback {
    pub fn as_str(self) -> &'static str {
        match self {
            Fallback::NoModel => "no_model",
            Fallback::Failed => "failed",
            Fallback::Malformed => "malformed",
        }
    }
}

/// A model's reflection, if it reads as one: a sentence or two of words, no tags, ending as a
/// sentence ends. Whitespace is collapsed; nothing else is changed.
pub fn accept_reflection(text: &str) -> Option<String> {
    let t = text.split_whitespace().collect::<Vec<_>>().join(" ");
    let letters = t.chars().filter(|c| c.is_alphabetic()).count();
    let words = t
        .split(' ')
        .filter(|w| w.chars().any(char::is_alphabetic))
        .count();
    let ok = (3..=80).contains(&words)
        && letters * 2 >= t.len()
        && !t.contains('<')
        && !t.contains('{')
        && t.ends_with(['.', '!', '?']);
    ok.then_some(t)
}

/// The experience's reflection: the model's where it wrote an acceptable one, else the
/// rule-based one, with why.
pub fn choose_reflection(
    mut experience: ExperienceDraft,
    model: Result<Option<String>, String>,
) -> (ExperienceDraft, Result<(), Fallback>) {
    let outcome = match model {
        Ok(Some(text)) => match accept_reflection(&text) {
            Some(t) => {
                experience.summary = t;
                experience.written_by = Writer::Model;
                Ok(())
            }
            None => Err(Fallback::Malformed),
        },
        Ok(None) => Err(Fallback::NoModel),
        Err(_) => Err(Fallback::Failed),
    };
    (experience, outcome)
}

/// The sub-goals an episode reached, in order, each with the step that reached it:
/// `Open the Settings app (tap 'Settings', step 1); then …`. `None` when it reached none.
fn subgoal_path(record: &EpisodeRecord) -> Option<String> {
    let mut reached: Vec<_> = record.subgoals.iter().collect();
    reached.sort_by_key(|g| g.step);
    let parts: Vec<String> = reached
        .iter()
        .filter_map(|g| {
            let step = record.steps.get(g.step as usize)?;
            Some(format!(
                "{} ({}, step {})",
                g.instruction.trim().trim_end_matches('.'),
                step_phrase(step),
                g.step + 1
            ))
        })
        .collect();
    (!parts.is_empty()).then(|| parts.join("; then "))
}

/// A navigation rule from a successful episode: the screens it passed through and the labels
/// that led from one to the next, and the sub-goals it reached on the way (the Verifier's
/// goal-shifting found them). `None` for a failure, or when no step moved between named
/// screens (nothing general to learn). Its key is the episode's instruction (φ(Q_hist)).
pub fn navigation_rule(record: &EpisodeRecord) -> Option<RuleDraft> {
    if record.outcome != Outcome::Success {
        return None;
    }
    let mut hops = Vec::new();
    for pair in record.steps.windows(2) {
        let (a, b) = (&pair[0], &pair[1]);
        let (Some(from), Some(to), Some(label)) = (&a.screen, &b.screen, &a.target) else {
            continue;
        };
        if from != to && matches!(a.action, Action::Click { .. } | Action::LongPress { .. }) {
            hops.push(format!("on {from} tap '{label}' to reach {to}"));
        }
    }
    hops.dedup();
    let subgoals = subgoal_path(record);
    let text = match (hops.is_empty(), subgoals) {
        (true, None) => return None,
        (false, None) => format!("Navigation: {}.", hops.join("; then ")),
        (true, Some(g)) => format!("Sub-goals: {g}."),
        (false, Some(g)) => format!("Navigation: {}. Sub-goals: {g}.", hops.join("; then ")),
    };
    Some(RuleDraft {
        text,
        when: Some(record.task.instruction.clone()),
        source: RuleSource::Learned {
            episode: record.episode_id.clone(),
        },
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::task::TaskInstance;
    use crate::trajectory::SubgoalReached;

    fn step(
        index: u32,
        action: Action,
        target: Option<&str>,
        screen: &str,
        effective: bool,
    ) -> Step {
        Step {
            effective,
            target: target.map(str::to_string),
            screen: Some(screen.to_string()),
            ..Step::of_action(index, action)
        }
    }

    fn record(outcome: Outcome, steps: Vec<Step>) -> EpisodeRecord {
        EpisodeRecord {
            episode_id: "settings.battery_saver#0/0".into(),
            task: TaskInstance {
                template: "settings.battery_saver".into(),
                index: 0,
                seed: 1,
                instruction: "Turn on battery saver".into(),
                complexity: 1,
                step_budget: 10,
                family: "settings".into(),
                kinds: vec![],
                apps: vec!["Settings".into()],
                params: serde_json::json!({}),
            },
            replica: 0,
            policy: "oracle".into(),
            steps,
            outcome,
            score: if outcome == Outcome::Success {
                1.0
            } else {
                0.0
            },
            reward: 0.0,
            answer: None,
            completed: outcome == Outcome::Success,
            parts: vec![("battery_saver_on".into(), outcome == Outcome::Success)],
            subgoals: vec![],
            error: None,
            wall_ms: 0,
            node: None,
        }
    }

    fn battery_steps() -> Vec<Step> {
        vec![
            step(
                0,
                Action::OpenApp {
                    app: "Settings".into(),
                },
                None,
                "Launcher",
                true,
            ),
            step(
                1,
                Action::click(0.5, 0.4),
                Some("Battery"),
                "Settings",
                true,
            ),
            step(
                2,
                Action::click(0.5, 0.3),
                Some("Battery saver"),
                "Settings › Battery",
                true,
            ),
            step(
                3,
                Action::Complete { answer: None },
                None,
                "Settings › Battery",
                true,
            ),
        ]
    }

    #[test]
    fn a_success_is_summarised_by_labels() {
        let r = record(Outcome::Success, battery_steps());
        assert_eq!(
            reflect(&r),
            "Succeeded at \"Turn on battery saver\" in 4 steps: open Settings → tap 'Battery' → tap 'Battery saver' → finish."
        );
        let rule = navigation_rule(&r).unwrap();
        assert_eq!(
            rule.text,
            "Navigation: on Settings tap 'Battery' to reach Settings › Battery."
        );
        assert_eq!(rule.when.as_deref(), Some("Turn on battery saver"));
        // With the sub-goals the Verifier found, the rule spells out the path to each.
        let mut r = r;
        r.subgoals = vec![
            SubgoalReached {
                name: "battery_open".into(),
                instruction: "Open the Battery settings.".into(),
                step: 1,
            },
            SubgoalReached {
                name: "settings_open".into(),
                instruction: "Open the Settings app.".into(),
                step: 0,
            },
        ];
        assert_eq!(
            navigation_rule(&r).unwrap().text,
            "Navigation: on Settings tap 'Battery' to reach Settings › Battery. Sub-goals: \
             Open the Settings app (open Settings, step 1); then Open the Battery settings \
             (tap 'Battery', step 2)."
        );
    }

    #[test]
    fn a_failure_says_what_was_missed() {
        let mut steps = battery_steps();
        steps.truncate(2);
        steps[1].effective = false;
        let r = record(Outcome::BudgetExhausted, steps);
        let s = reflect(&r);
        assert!(
            s.starts_with("Failed at \"Turn on battery saver\" after 2 steps (ran out of steps)"),
            "{s}"
        );
        assert!(s.contains("Not achieved: battery_saver_on."), "{s}");
        assert!(s.contains("1 action changed nothing"), "{s}");
        assert!(s.contains("never declared finished"), "{s}");
        assert!(navigation_rule(&r).is_none());
    }

    #[test]
    fn long_paths_are_elided() {
        let steps: Vec<Step> = (0..25)
            .map(|i| step(i, Action::Wait, None, "Clock", true))
            .collect();
        let r = record(Outcome::Success, steps);
        let s = reflect(&r);
        assert!(s.contains("… (15 steps) …"), "{s}");
        assert_eq!(s.matches("wait").count(), 10);
    }
}

#[cfg(test)]
mod reflection_tests {
    use super::*;
    use crate::emulator::sim::tasks;

    fn failed() -> EpisodeRecord {
        let task = tasks::suite(7, 1, &["settings.wifi".into()]).remove(0);
        let mut r = EpisodeRecord::draft(
            "settings.wifi#0/0".into(),
            task,
            0,
            "model".into(),
            vec![Step {
                target: Some("Settings".into()),
                ..Step::of_action(0, Action::click(0.5, 0.5))
            }],
        );
        r.outcome = Outcome::BudgetExhausted;
        r.parts = vec![("wifi_off".into(), false)];
        r
    }

    #[test]
    fn the_reflection_prompt_names_the_task_path_outcome_and_failed_checks() {
        let r = failed();
        let (system, user) = reflection_prompt(&r);
        assert!(system.contains("advice"));
        for part in [
            r.task.instruction.as_str(),
            "tap 'Settings'",
            "ran out of steps",
            "wifi_off",
        ] {
            assert!(user.contains(part), "{part}: {user}");
        }
    }

    #[test]
    fn a_model_reflection_is_kept_only_when_it_reads_as_one() {
        let draft = || experience(&failed(), vec![1.0]);
        let rules = draft().summary;
        let (e, why) = choose_reflection(
            draft(),
            Ok(Some(
                "  Open Settings, then\nNetwork & internet, before the toggle. ".into(),
            )),
        );
        assert_eq!(why, Ok(()));
        assert_eq!(e.written_by, Writer::Model);
        assert_eq!(
            e.summary,
            "Open Settings, then Network & internet, before the toggle."
        );
        for (answer, expect) in [
            (Ok(None), Fallback::NoModel),
            (Err("timed out".to_string()), Fallback::Failed),
            (Ok(Some(String::new())), Fallback::Malformed),
            (
                Ok(Some("<Answer> tap </Answer>.".into())),
                Fallback::Malformed,
            ),
            (
                Ok(Some("0.5 0.5 0.5 0.5 0.5 0.5 ok go.".into())),
                Fallback::Malformed,
            ),
            (
                Ok(Some("Open Settings and then it".into())),
                Fallback::Malformed,
            ),
        ] {
            let (e, why) = choose_reflection(draft(), answer);
            assert_eq!(why, Err(expect));
            assert_eq!(
                (e.written_by, e.summary.as_str()),
                (Writer::Rules, rules.as_str())
            );
        }
    }
}
