//! Reading the policy's tagged output back.
//!
//! Models do not write the template's format cleanly, and the paper's own template is
//! malformed (its PDF shows `<Answer` … `<Answer>` and `<Decision_Rationale>` closing itself), so
//! [`parse`] reads what models really write and records each liberty it took in
//! [`ParsedOutput::repairs`]; a caller that wants a strict format reward can insist on none.
//!
//! The rules:
//! - **Tags** match case-insensitively, with `_`, `-` or a space between words
//!   (`<progress evaluation>`), and `<Progress_Assessment>` (the name of the paper's first
//!   reasoning step) for `<Progress_Evaluation>`. An opener may lack its `>` or carry the PDF's
//!   stray `{}` (`<Answer{}`). A section runs from the first opener of its tag to the next tag of
//!   any kind: its own closer (`</Tag>`, or `<\Tag>`), a repeated opener used as a closer, or
//!   the next section's opener when it was left open; text outside sections is ignored.
//! - **The answer** is the first object (`{…}`) after the `<Answer>` opener, read by a forgiving
//!   literal reader (the crate-private `prompt::literal`): JSON or a Python dict, single quotes,
//!   unescaped apostrophes inside them (`'Don't'`), `True`/`False`/`None`, tuples, trailing
//!   commas, the template's doubled braces `{{…}}`, code fences around it. The object ends where
//!   its braces balance, so a typed text that contains `</Answer>` cannot cut it short. Without any `<Answer>` tag, the last object with an `action` key in the
//!   output's final 16 KiB is taken (repair [`Repair::UntaggedAnswer`]).
//! - **Keys** are case-insensitive: `action` (or `action_type`, `type`), `value` (or
//!   AndroidWorld's `text`, `direction`, `app_name`), `position` (or `point`, `coordinate`,
//!   `coordinates`); a number or boolean `value` is read as its text, `None` as empty. Action
//!   names take [`ActionKind::parse`](crate::action::ActionKind::parse)'s aliases.
//! - **Positions** are a list or tuple of numbers or numeric strings, possibly nested one level
//!   (`[[x1, y1], [x2, y2]]`), one string holding them (`"[0.3, 0.66]"`, `"(300, 660)"`), an
//!   object `{'x': …, 'y': …}`, or `x` and `y` keys beside `action` (AndroidWorld's style).
//!   Coordinates are screen fractions in `[0, 1]`, unless **any coordinate exceeds 1: then the
//!   whole position is on the 0–1000 grid** (Qwen-style grounding, GUIOdyssey) and is divided by
//!   1000. So `[1, 1]` is the bottom-right corner, never a point near the top-left; a negative or
//!   non-finite coordinate, or one above 1000 (pixels, which need a screen size we do not have
//!   here), is a [`FormatError::BadPosition`]. Positions of actions that take none are ignored.
//!
//! A [`FormatError`] is a zero format reward and a recorded format failure, never a panic:
//! property tests feed arbitrary and adversarial text.

use super::answer::answer_to_action;
pub use super::format::{FormatError, Repair, Section, MAX_OUTPUT_BYTES};
use super::literal::{self, Literal};
use crate::action::Action;

/// The untagged search looks this far back from the end of the output (an answer comes last)
/// and tries at most this many `{`, so hostile text costs it at most a few hundred KiB of reading.
const UNTAGGED_WINDOW_BYTES: usize = 16 << 10;
const MAX_UNTAGGED_ATTEMPTS: usize = 32;

/// A policy output, read.
#[derive(Clone, Debug, PartialEq)]
pub struct ParsedOutput {
    pub progress: Option<String>,
    pub rationale: Option<String>,
    /// The model's updated summary: the next step's "Previous History Summary".
    pub history_summary: Option<String>,
    pub action: Action,
    /// The element the model says it taps (`value` of a click or long press), when it names one.
    pub answer_label: Option<String>,
    pub repairs: Vec<Repair>,
}

/// Reads a policy output; see the module doc for what it forgives.
pub fn parse(output: &str) -> Result<ParsedOutput, FormatError> {
    parse_on(output, None)
}

/// [`parse`] for a label-grounded template ([`Grounding::Label`](super::Grounding::Label)): a
/// click or long press that names an element (`value`) and gives no position taps the centre
/// of that element on `screen`, the step's accessibility text
/// ([`label_point`](super::screen::label_point); repair [`Repair::LabelGrounded`]); a label
/// the screen does not show is [`FormatError::UnknownElement`]. With `screen` `None` it is
/// [`parse`].
pub fn parse_on(output: &str, screen: Option<&str>) -> Result<ParsedOutput, FormatError> {
    if output.len() > MAX_OUTPUT_BYTES {
        return Err(FormatError::TooLong {
            bytes: output.len(),
        });
    }
    if output.trim().is_empty() {
        return Err(FormatError::Empty);
    }
    let marks = scan_tags(output);
    let mut repairs = Vec::new();
    let mut text_of = |section: Section| {
        let Some((content, well_formed)) = section_text(output, &marks, section) else {
            repairs.push(Repair::MissingSection(section));
            return None;
        };
        if !well_formed {
            repairs.push(Repair::MalformedTags(section));
        }
        Some(content.trim().to_string()).filter(|t| !t.is_empty())
    };
    let progress = text_of(Section::ProgressEvaluation);
    let rationale = text_of(Section::DecisionRationale);
    let history_summary = text_of(Section::HistorySummary);
    let object = find_answer(output, &marks, &mut repairs)?;
    let (action, answer_label) = answer_to_action(&object, screen, &mut repairs)?;
    Ok(ParsedOutput {
        progress,
        rationale,
        history_summary,
        action,
        answer_label,
        repairs,
    })
}

/// Whether the output earns the format reward (R_format = 1).
pub fn format_ok(output: &str) -> bool {
    parse(output).is_ok()
}

/// One tag found in the output.
#[derive(Clone, Copy, Debug)]
pub(super) struct TagMark {
    pub(super) section: Section,
    pub(super) closing: bool,
    /// Byte range of the tag itself.
    pub(super) start: usize,
    end: usize,
    /// `<Tag>` or `</Tag>` exactly, with no stray `{}` and its `>`.
    pub(super) clean: bool,
}

/// Every tag of a known section, in order. Linear in the output's length.
pub(super) fn scan_tags(text: &str) -> Vec<TagMark> {
    let bytes = text.as_bytes();
    let skip_spaces = |mut i: usize| {
        while bytes.get(i) == Some(&b' ') {
            i += 1;
        }
        i
    };
    let mut marks = Vec::new();
    for (start, _) in text.match_indices('<') {
        let mut i = skip_spaces(start + 1);
        let closing = matches!(bytes.get(i), Some(b'/' | b'\\'));
        if closing {
            i = skip_spaces(i + 1);
        }
        let name_start = i;
        // The longest tag name is 19 bytes; a bound keeps a run of letters from costing more.
        while i - name_start < 32
            && bytes
                .get(i)
                .is_some_and(|b| b.is_ascii_alphabetic() || matches!(b, b'_' | b'-' | b' '))
        {
            i += 1;
        }
        let squashed: String = text[name_start..i]
            .chars()
            .filter(|c| !matches!(c, '_' | '-' | ' '))
            .map(|c| c.to_ascii_lowercase())
            .collect();
        let Some(section) = Section::from_squashed(&squashed) else {
            continue;
        };
        let stray_braces = text[i..].starts_with("{}");
        if stray_braces {
            i += 2;
        }
        let after = skip_spaces(i);
        let closed = bytes.get(after) == Some(&b'>');
        if closed {
            i = after + 1;
        }
        marks.push(TagMark {
            section,
            closing,
            start,
            end: i,
            clean: closed && !stray_braces,
        });
    }
    marks
}

/// The first opener of `section` and the index in `marks` of the tag that ends its section.
fn opener(marks: &[TagMark], section: Section) -> Option<(usize, Option<usize>)> {
    let open = marks
        .iter()
        .position(|m| m.section == section && !m.closing)?;
    let end = marks
        .iter()
        .enumerate()
        .skip(open + 1)
        .find(|(_, m)| m.start >= marks[open].end)
        .map(|(i, _)| i);
    Some((open, end))
}

/// A reasoning section's text and whether it was written `<Tag>…</Tag>`.
fn section_text<'a>(text: &'a str, marks: &[TagMark], section: Section) -> Option<(&'a str, bool)> {
    let (open, end) = opener(marks, section)?;
    let from = marks[open].end;
    let (to, closer_ok) = match end.map(|e| marks[e]) {
        Some(m) => (m.start, m.section == section && m.closing && m.clean),
        None => (text.len(), false),
    };
    Some((&text[from..to], marks[open].clean && closer_ok))
}

/// Locates and reads the answer object.
fn find_answer(
    text: &str,
    marks: &[TagMark],
    repairs: &mut Vec<Repair>,
) -> Result<Literal, FormatError> {
    let Some((open, end)) = opener(marks, Section::Answer) else {
        let object = untagged_answer(text).ok_or(FormatError::NoAnswer)?;
        repairs.push(Repair::UntaggedAnswer);
        return Ok(object);
    };
    let from = marks[open].end;
    let section_end = end.map_or(text.len(), |e| marks[e].start);
    let Some(brace) = text[from..section_end].find('{').map(|b| from + b) else {
        return Err(FormatError::NoObject {
            snippet: snippet(&text[from..section_end]),
        });
    };
    if text[from..brace].contains("```") {
        repairs.push(Repair::CodeFence);
    }
    let (object, object_end) = read_object(text, brace, repairs)?;
    // The section is clean when the first tag after the object is a clean `</Answer>`.
    let closer = marks.iter().find(|m| m.start >= object_end);
    let clean = marks[open].clean
        && closer.is_some_and(|m| m.section == Section::Answer && m.closing && m.clean);
    if !clean {
        repairs.push(Repair::MalformedTags(Section::Answer));
    }
    Ok(object)
}

/// Reads the object whose `{` is at `brace`, unwrapping `{{…}}`; returns it and its end.
fn read_object(
    text: &str,
    brace: usize,
    repairs: &mut Vec<Repair>,
) -> Result<(Literal, usize), FormatError> {
    let inner = brace + 1 + (text[brace + 1..].len() - text[brace + 1..].trim_start().len());
    let doubled = text[inner..].starts_with('{');
    let start = if doubled { inner } else { brace };
    let (object, len) =
        literal::parse_prefix(&text[start..]).map_err(|e| FormatError::Unparsable {
            snippet: snippet(&text[start + e.offset.min(text.len() - start)..]),
            reason: e.reason,
        })?;
    let mut end = start + len;
    if doubled {
        repairs.push(Repair::DoubleBraces);
        let rest = &text[end..];
        if let Some(after) = rest.trim_start().strip_prefix('}') {
            end = text.len() - after.len();
        }
    }
    Ok((object, end))
}

/// The last object in a tag-less output that has an `action` key.
fn untagged_answer(text: &str) -> Option<Literal> {
    let mut found = None;
    let mut pos = text.len().saturating_sub(UNTAGGED_WINDOW_BYTES);
    while !text.is_char_boundary(pos) {
        pos += 1;
    }
    for _ in 0..MAX_UNTAGGED_ATTEMPTS {
        let Some(brace) = text[pos..].find('{').map(|b| pos + b) else {
            break;
        };
        match literal::parse_prefix(&text[brace..]) {
            Ok((object, len)) => {
                if object.get("action").is_some() || object.get("action_type").is_some() {
                    found = Some(object);
                }
                pos = brace + len;
            }
            Err(_) => pos = brace + 1,
        }
    }
    found
}

fn snippet(text: &str) -> String {
    const CHARS: usize = 60;
    let text = text.trim();
    match text.char_indices().nth(CHARS) {
        Some((cut, _)) => format!("{}…", &text[..cut]),
        None => text.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::action::ScrollDirection;
    use proptest::prelude::*;

    /// The paper's example output exactly as its PDF shows it: `<Answer` without `>`, second
    /// openers as closers, the `str.format` doubled braces.
    const PAPER_EXAMPLE: &str = "\
<Progress_Evaluation>
The user has successfully set the location to New York and the date range to Sept 1-30, but the displayed events are still from March, indicating the date filter needs to be applied.
</Progress_Evaluation>
<Decision_Rationale>
Clicking the \"Apply\" button will confirm the selected date range (Sept 1-30) and refresh the event list to show only activities occurring in New York City during September.
<Decision_Rationale>
<History_Summary>
The user changed the location to New York, set the date range to September 1st-30th, and applied the filter to update the event list.
<History_Summary>
<Answer
{{'action': 'click', 'value': 'Apply', 'position': [0.3, 0.66]}}
<Answer>
";

    fn ok(text: &str) -> ParsedOutput {
        parse(text).unwrap_or_else(|e| panic!("{:?}: {e}", snippet(text)))
    }

    fn answer(object: &str) -> String {
        format!("<Answer>\n{object}\n</Answer>")
    }

    #[test]
    fn paper_example_parses_to_click_apply() {
        let p = ok(PAPER_EXAMPLE);
        assert_eq!(p.action, Action::click(0.3, 0.66));
        assert_eq!(p.answer_label.as_deref(), Some("Apply"));
        assert!(p
            .progress
            .unwrap()
            .starts_with("The user has successfully set"));
        assert!(p.rationale.unwrap().ends_with("during September."));
        assert_eq!(
            p.history_summary.as_deref(),
            Some("The user changed the location to New York, set the date range to September 1st-30th, and applied the filter to update the event list.")
        );
        assert_eq!(
            p.repairs,
            vec![
                Repair::MalformedTags(Section::DecisionRationale),
                Repair::MalformedTags(Section::HistorySummary),
                Repair::DoubleBraces,
                Repair::MalformedTags(Section::Answer),
            ]
        );
        // The PDF's literal `<Answer{}` reads the same.
        let braces = PAPER_EXAMPLE.replace("<Answer\n", "<Answer{}\n");
        assert_eq!(ok(&braces).action, Action::click(0.3, 0.66));
    }

    #[test]
    fn tags_in_any_case_and_spelling() {
        let text = "<progress_evaluation>p</PROGRESS_EVALUATION>\n<Decision Rationale>r</decision-rationale>\n\
                    < history_summary >h< / History_Summary >\n<ANSWER>{'action': 'wait'}</answer>";
        let p = ok(text);
        assert_eq!(
            (
                p.progress.as_deref(),
                p.rationale.as_deref(),
                p.history_summary.as_deref()
            ),
            (Some("p"), Some("r"), Some("h"))
        );
        assert_eq!(p.action, Action::Wait);
        assert!(p.repairs.is_empty(), "{:?}", p.repairs);
        let assessed =
            ok("<Progress_Assessment>fine</Progress_Assessment><Answer>{'action':'wait'}</Answer>");
        assert_eq!(assessed.progress.as_deref(), Some("fine"));
    }

    #[test]
    fn missing_optional_sections_and_open_sections() {
        let p = ok(&answer("{'action': 'navigate_back'}"));
        assert_eq!(p.action, Action::NavigateBack);
        assert_eq!(
            (p.progress, p.rationale, p.history_summary),
            (None, None, None)
        );
        assert_eq!(
            p.repairs,
            vec![
                Repair::MissingSection(Section::ProgressEvaluation),
                Repair::MissingSection(Section::DecisionRationale),
                Repair::MissingSection(Section::HistorySummary),
            ]
        );
        // A section left open ends at the next one.
        let p = ok("<History_Summary>went back\n<Answer>{'action': 'back'}</Answer>");
        assert_eq!(p.history_summary.as_deref(), Some("went back"));
        assert!(p
            .repairs
            .contains(&Repair::MalformedTags(Section::HistorySummary)));
        // An empty section is None, not "".
        let p = ok("<History_Summary>  </History_Summary><Answer>{'action': 'wait'}</Answer>");
        assert_eq!(p.history_summary, None);
    }

    #[test]
    fn prose_fences_and_untagged_answers() {
        let fenced = "Sure! Here is my answer.\n<Answer>\n```json\n{\"action\": \"click\", \"value\": \"OK\", \"position\": [0.5, 0.5]}\n```\n</Answer>\nHope this helps.";
        let p = ok(fenced);
        assert_eq!(p.action, Action::click(0.5, 0.5));
        assert!(p.repairs.contains(&Repair::CodeFence), "{:?}", p.repairs);
        // No tag at all: the last object with an action key wins, other objects are skipped.
        let bare = "I considered {'note': 1} and {'action': 'scroll', 'value': 'up'}, then chose\n\
                    ```python\n{'action': 'scroll', 'value': 'down', 'position': []}\n```";
        let p = ok(bare);
        assert_eq!(p.action, Action::scroll(ScrollDirection::Down));
        assert!(p.repairs.contains(&Repair::UntaggedAnswer));
    }

    #[test]
    fn format_errors_name_what_was_wrong() {
        let cases: [(&str, &str); 16] = [
            ("", "empty"),
            ("   \n ", "empty"),
            ("I will tap the Apply button.", "no_answer"),
            ("{'value': 'Apply'}", "no_answer"),
            ("<Answer>click Apply</Answer>", "no_object"),
            (
                "<Answer>{'action': 'click', 'position': [0.3, </Answer>",
                "unparsable",
            ),
            ("<Answer>{'action' 'click'}</Answer>", "unparsable"),
            ("<Answer>['click', 0.3, 0.66]</Answer>", "no_object"),
            (
                "<Answer>{'value': 'Apply', 'position': [0.3, 0.66]}</Answer>",
                "missing_action",
            ),
            ("<Answer>{'action': ['click']}</Answer>", "bad_field"),
            (
                "<Answer>{'action': 'input_text', 'value': ['a']}</Answer>",
                "bad_field",
            ),
            (
                "<Answer>{'action': 'fly', 'position': [0.3, 0.66]}</Answer>",
                "unknown_action",
            ),
            (
                "<Answer>{'action': 'click', 'position': [0.3]}</Answer>",
                "bad_position",
            ),
            (
                "<Answer>{'action': 'click', 'position': [1200, 300]}</Answer>",
                "bad_position",
            ),
            (
                "<Answer>{'action': 'click', 'position': [-0.1, 0.3]}</Answer>",
                "bad_position",
            ),
            (
                "<Answer>{'action': 'scroll', 'value': 'sideways'}</Answer>",
                "invalid_action",
            ),
        ];
        for (text, kind) in cases {
            let err = parse(text).unwrap_err();
            assert_eq!(err.kind(), kind, "{text:?}: {err}");
            assert!(!format_ok(text));
        }
        let messages = [
            (
                "<Answer>{'action': 'click', 'position': ['x', 0.3]}</Answer>",
                "\"x\" is not a number",
            ),
            (
                "<Answer>{'action': 'click', 'position': 'inf, 0.3'}</Answer>",
                "not finite",
            ),
            (
                "<Answer>{'action': 'click', 'position': [0.3]}</Answer>",
                "expected [x, y], got 1 numbers",
            ),
            (
                "<Answer>{'action': 'scroll', 'value': 'up', 'position': [1, 2, 3]}</Answer>",
                "[x1, y1, x2, y2]",
            ),
            (
                "<Answer>{'action': 'click', 'position': [2000, 1]}</Answer>",
                "above 1000",
            ),
            (
                "<Answer>{'action': 'fly'}</Answer>",
                "unknown action type \"fly\"",
            ),
            (
                "<Answer>{'action': 'open_app', 'value': ' '}</Answer>",
                "app name is empty",
            ),
        ];
        for (text, needle) in messages {
            let err = parse(text).unwrap_err().to_string();
            assert!(err.contains(needle), "{text:?}: {err}");
        }
        let huge = "x".repeat(MAX_OUTPUT_BYTES + 1);
        assert_eq!(parse(&huge).unwrap_err().kind(), "too_long");
    }

    #[test]
    fn large_and_hostile_inputs_stay_cheap() {
        // Under the size limit, a long output with its answer last still parses.
        let long = format!(
            "{}{}",
            "reasoning ".repeat(MAX_OUTPUT_BYTES / 10 - 10),
            answer("{'action': 'wait'}")
        );
        assert_eq!(ok(&long).action, Action::Wait);
        let bare = format!("{}{}", "more prose ".repeat(20_000), "{'action': 'wait'}");
        let p = ok(&bare);
        assert_eq!(
            (p.action, p.repairs.last()),
            (Action::Wait, Some(&Repair::UntaggedAnswer))
        );
        // Thousands of unterminated objects: the untagged search gives up, it does not crawl.
        let hostile = "{'a".repeat(MAX_OUTPUT_BYTES / 3);
        let started = std::time::Instant::now();
        assert_eq!(parse(&hostile).unwrap_err().kind(), "no_answer");
        let tags = "<Answer".repeat(MAX_OUTPUT_BYTES / 7);
        assert_eq!(parse(&tags).unwrap_err().kind(), "no_object");
        assert!(started.elapsed().as_secs() < 5, "{:?}", started.elapsed());
    }

    fn fragment() -> impl Strategy<Value = String> {
        prop_oneof![
            Just("<Answer>".to_string()),
            Just("</Answer>".to_string()),
            Just("<Answer{}".to_string()),
            Just("<History_Summary>".to_string()),
            Just("</Decision_Rationale>".to_string()),
            Just("{".to_string()),
            Just("}".to_string()),
            Just("{{".to_string()),
            Just("'action': 'click'".to_string()),
            Just("'position': [".to_string()),
            Just("]".to_string()),
            Just(", ".to_string()),
            Just("'".to_string()),
            Just("\"".to_string()),
            Just("\\".to_string()),
            Just("\\u".to_string()),
            Just("300".to_string()),
            Just("0.5".to_string()),
            Just("None".to_string()),
            Just("```".to_string()),
            Just("é😀".to_string()),
            ".{0,6}",
        ]
    }

    proptest! {
        #[test]
        fn arbitrary_text_never_panics(text in ".{0,400}") {
            let _ = parse(&text);
        }

        #[test]
        fn adversarial_fragments_never_panic(parts in prop::collection::vec(fragment(), 0..60)) {
            let text = parts.concat();
            if let Ok(p) = parse(&text) {
                prop_assert!(p.action.validate().is_ok(), "{:?} from {text:?}", p.action);
            }
        }
    }
}
