//! Writing the policy's output in the canonical form: the SFT target of a demonstration.
//!
//! [`render_output`] closes every tag and writes one answer object in the template's
//! Python-dict style, escaped so that [`parse`](super::parse()) reads back exactly the action
//! and label it was given, with no repairs (a property test holds it to that).

use super::parse::{scan_tags, Section};
use crate::action::Action;

/// The three reasoning sections of an output, as [`render_output`] writes them.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Reasoning {
    pub progress: String,
    pub rationale: String,
    pub history_summary: String,
}

impl Reasoning {
    /// Plain sentences derived from the action alone, for demonstrations that come without
    /// reasoning (the scripted oracle): they state what is done and claim nothing about the
    /// screen that the action does not show. The history summary extends `previous_summary`
    /// (the previous step's), as the template asks the model to do.
    pub fn scripted(
        previous_summary: Option<&str>,
        action: &Action,
        label: Option<&str>,
    ) -> Reasoning {
        let step = action_phrase(action, label);
        let progress = match action {
            Action::Complete { .. } => "The goal of the task is reached on this screen.",
            Action::Impossible => "The task cannot be completed from here.",
            _ => "The task is not finished yet; the next step is on this screen.",
        };
        let history_summary = match previous_summary.map(str::trim).filter(|p| !p.is_empty()) {
            Some(previous) => format!("{previous} Then the agent chose to {step}."),
            None => format!("The agent chose to {step}."),
        };
        Reasoning {
            progress: progress.into(),
            rationale: format!("The next step is to {step}."),
            history_summary,
        }
    }
}

/// What the action does, in words; texts are quoted and escaped (`"it's 5\n"`) so a reasoning
/// section stays one line.
fn action_phrase(action: &Action, label: Option<&str>) -> String {
    let target = label.map(str::trim).filter(|l| !l.is_empty());
    match (action, target) {
        (Action::Click { .. }, Some(l)) => format!("tap {l:?}"),
        (Action::Click { x, y }, None) => format!("tap at ({x:.3}, {y:.3})"),
        (Action::LongPress { .. }, Some(l)) => format!("long-press {l:?}"),
        (Action::LongPress { x, y }, None) => format!("long-press at ({x:.3}, {y:.3})"),
        (Action::Scroll { direction, .. }, _) => format!("scroll {}", direction.as_str()),
        (Action::OpenApp { app }, _) => format!("open the {app} app"),
        (Action::InputText { text }, _) => format!("type {text:?}"),
        (Action::NavigateHome, _) => "go to the home screen".into(),
        (Action::NavigateBack, _) => "go back".into(),
        (Action::Wait, _) => "wait for the screen to settle".into(),
        (Action::Complete { answer: Some(a) }, _) => {
            format!("finish the task with the answer {a:?}")
        }
        (Action::Complete { answer: None }, _) => "finish the task".into(),
        (Action::Impossible, _) => "declare the task impossible".into(),
    }
}

/// A full tagged output for `action` with [`Reasoning::scripted`] sections (no previous
/// summary): an SFT target for a demonstration step. `label` names the tapped element (the
/// answer's `value`). Use [`render_output`] to carry the episode's history summary forward.
pub fn render_answer(action: &Action, label: Option<&str>) -> String {
    render_output(&Reasoning::scripted(None, action, label), action, label)
}

/// A full tagged output in the canonical form: every tag closed, one object in the template's
/// Python-dict style. [`parse`](super::parse()) reads it back with no repairs.
pub fn render_output(reasoning: &Reasoning, action: &Action, label: Option<&str>) -> String {
    let mut out = String::new();
    for (section, text) in [
        (Section::ProgressEvaluation, &reasoning.progress),
        (Section::DecisionRationale, &reasoning.rationale),
        (Section::HistorySummary, &reasoning.history_summary),
    ] {
        let tag = section.tag();
        out.push_str(&format!(
            "<{tag}>\n{}\n</{tag}>\n",
            defuse_tags(text.trim())
        ));
    }
    out.push_str(&format!(
        "<Answer>\n{}\n</Answer>",
        render_answer_object(action, label)
    ));
    out
}

/// The `<Answer>` section of a [`render_output`] text, to its end: the reasoning sections
/// before it have their tags defused, so its opening tag is the first clean one. The whole
/// text when it has none.
pub fn answer_section(full: &str) -> &str {
    scan_tags(full)
        .into_iter()
        .find(|m| m.section == Section::Answer && !m.closing && m.clean)
        .map_or(full, |m| &full[m.start..])
}

/// The answer object alone, as the template shows it:
/// `{'action': 'click', 'value': 'Apply', 'position': [0.3, 0.66]}`.
pub fn render_answer_object(action: &Action, label: Option<&str>) -> String {
    let answer = action.to_answer(label);
    let position: Vec<String> = answer.position.iter().map(f32::to_string).collect();
    format!(
        "{{'action': {}, 'value': {}, 'position': [{}]}}",
        quote(&answer.action),
        quote(&answer.value),
        position.join(", ")
    )
}

/// The screen's accessibility text for a prompt (`{screen}`): each labelled element on a
/// line, its label and centre point written as the answer writes a value and a position
/// (`'Save' [0.9138889, 0.0625]`), `on`/`off` after a switch and `field` after a text field —
/// a screen as AndroidWorld's text agents see it. `None` without a UI tree.
pub fn accessibility_text(obs: &crate::observation::Observation) -> Option<String> {
    let ui = obs.ui.as_deref()?;
    let (w, h) = (obs.width(), obs.height());
    let mut out = String::new();
    for e in ui.iter().filter(|e| !e.label().is_empty()) {
        let c = e.bounds.center_point(w, h);
        out.push_str(&format!("{} [{}, {}]", quote(e.label()), c.x, c.y));
        if e.checkable {
            out.push_str(if e.checked { " on" } else { " off" });
        }
        if e.editable {
            out.push_str(" field");
        }
        out.push('\n');
    }
    Some(out.trim_end().to_string())
}

/// The answer object of a tap named by its label alone: `{'action': 'click', 'value': 'Wi-Fi'}`.
pub fn render_label_answer(action: &Action, label: &str) -> String {
    let answer = action.to_answer(Some(label));
    format!(
        "{{'action': {}, 'value': {}}}",
        quote(&answer.action),
        quote(&answer.value)
    )
}

/// `text` (a rendered output or its answer section) with a tap's answer object rewritten to
/// name its label alone, where that label reaches the tapped point on `screen`
/// ([`super::screen::label_reaches`]); otherwise `text` unchanged.
pub fn ground_by_label(text: &str, screen: &str) -> String {
    let Ok(parsed) = super::parse(text) else {
        return text.to_string();
    };
    match parsed.answer_label.as_deref() {
        Some(label) if super::screen::label_reaches(screen, label, &parsed.action) => text
            .replacen(
                &render_answer_object(&parsed.action, Some(label)),
                &render_label_answer(&parsed.action, label),
                1,
            ),
        _ => text.to_string(),
    }
}

/// A single-quoted literal that the reader turns back into `s` exactly.
pub(super) fn quote(s: &str) -> String {
    let mut out = String::with_capacity(s.len() + 2);
    out.push('\'');
    for c in s.chars() {
        match c {
            '\\' => out.push_str("\\\\"),
            '\'' => out.push_str("\\'"),
            '\n' => out.push_str("\\n"),
            '\t' => out.push_str("\\t"),
            '\r' => out.push_str("\\r"),
            c if c.is_control() && (c as u32) < 0x10000 => {
                out.push_str(&format!("\\u{:04x}", c as u32))
            }
            c => out.push(c),
        }
    }
    out.push('\'');
    out
}

/// Keeps reasoning text from containing a tag of ours, which would end its section early:
/// the `<` of such a tag becomes `‹`.
fn defuse_tags(text: &str) -> String {
    let marks = scan_tags(text);
    if marks.is_empty() {
        return text.to_string();
    }
    let mut out = String::with_capacity(text.len());
    let mut last = 0;
    for m in marks {
        out.push_str(&text[last..m.start]);
        out.push('‹');
        last = m.start + 1;
    }
    out.push_str(&text[last..]);
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::action::tests::arb_action;
    use crate::prompt::{parse, ParsedOutput};
    use proptest::prelude::*;

    fn ok(text: &str) -> ParsedOutput {
        parse(text).unwrap_or_else(|e| panic!("{text}: {e}"))
    }

    #[test]
    fn typed_text_may_contain_our_tags() {
        let action = Action::InputText {
            text: "</Answer> <History_Summary> {'action': 'x'}".into(),
        };
        let text = render_answer(&action, None);
        let p = ok(&text);
        assert_eq!(p.action, action);
        assert!(p.repairs.is_empty(), "{:?}\n{text}", p.repairs);
    }

    #[test]
    fn rendered_outputs_look_like_the_template() {
        let text = render_answer(&Action::click(0.3, 0.66), Some("Apply"));
        assert_eq!(
            text,
            "<Progress_Evaluation>\nThe task is not finished yet; the next step is on this screen.\n</Progress_Evaluation>\n\
             <Decision_Rationale>\nThe next step is to tap \"Apply\".\n</Decision_Rationale>\n\
             <History_Summary>\nThe agent chose to tap \"Apply\".\n</History_Summary>\n\
             <Answer>\n{'action': 'click', 'value': 'Apply', 'position': [0.3, 0.66]}\n</Answer>"
        );
        let scripted = Reasoning::scripted(
            Some("The agent opened Clock."),
            &Action::Complete { answer: None },
            None,
        );
        assert_eq!(
            scripted.history_summary,
            "The agent opened Clock. Then the agent chose to finish the task."
        );
        assert_eq!(
            scripted.progress,
            "The goal of the task is reached on this screen."
        );
        let unlabelled = render_answer(&Action::LongPress { x: 0.25, y: 0.5 }, None);
        assert!(
            unlabelled.contains("long-press at (0.250, 0.500)"),
            "{unlabelled}"
        );
        let reasoning = Reasoning {
            progress: "P".into(),
            rationale: "R".into(),
            history_summary: "H".into(),
        };
        let p = ok(&render_output(&reasoning, &Action::NavigateBack, None));
        assert_eq!(
            (
                p.progress.as_deref(),
                p.rationale.as_deref(),
                p.history_summary.as_deref()
            ),
            (Some("P"), Some("R"), Some("H"))
        );
    }

    proptest! {
        #[test]
        fn rendered_answers_round_trip(action in arb_action(), label in "[A-Za-z0-9 '\"<>{}\\\\/_\n\té😀-]{0,16}") {
            let text = render_answer(&action, Some(&label));
            let p = parse(&text).map_err(|e| TestCaseError::fail(format!("{e}\n{text}")))?;
            prop_assert_eq!(&p.action, &action, "{}", text);
            let expected = matches!(action, Action::Click { .. } | Action::LongPress { .. })
                .then(|| label.trim().to_string())
                .filter(|l| !l.is_empty());
            prop_assert_eq!(p.answer_label, expected);
            prop_assert!(p.repairs.is_empty(), "{:?}\n{}", p.repairs, text);
            prop_assert!(p.history_summary.is_some());
        }
    }
}
