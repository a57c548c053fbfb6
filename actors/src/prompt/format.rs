//! The output format's vocabulary: its sections, the repairs a parse may take, and why an output
//! earns no format reward. Shared by the section scanner ([`super::parse`]) and the answer
//! reader ([`super::answer`]), which import it and not each other's internals.

use thiserror::Error;

use crate::action::ActionError;

/// Outputs past this size are degenerate (the paper caps completions at 1024 tokens, a few KiB);
/// refusing them keeps the worst case of the untagged search bounded.
pub const MAX_OUTPUT_BYTES: usize = 256 << 10;

/// The four sections of the SE-GA output format, in the order the model writes them.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Section {
    ProgressEvaluation,
    DecisionRationale,
    HistorySummary,
    Answer,
}

impl Section {
    pub const ALL: [Section; 4] = [
        Section::ProgressEvaluation,
        Section::DecisionRationale,
        Section::HistorySummary,
        Section::Answer,
    ];

    /// The tag name as the template writes it.
    pub fn tag(self) -> &'static str {
        match self {
            Section::ProgressEvaluation => "Progress_Evaluation",
            Section::DecisionRationale => "Decision_Rationale",
            Section::HistorySummary => "History_Summary",
            Section::Answer => "Answer",
        }
    }

    /// Matches a tag name already lowercased and stripped of `_`, `-` and spaces.
    pub(super) fn from_squashed(name: &str) -> Option<Section> {
        Some(match name {
            "progressevaluation" | "progressassessment" => Section::ProgressEvaluation,
            "decisionrationale" => Section::DecisionRationale,
            "historysummary" => Section::HistorySummary,
            "answer" => Section::Answer,
            _ => return None,
        })
    }
}

/// A liberty [`parse`] took with the output; none for a canonical
/// ([`render_output`](super::render_output)) one.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Repair {
    /// The section's tag is absent (the answer's absence is an error, not a repair).
    MissingSection(Section),
    /// The section was not written `<Tag>…</Tag>`: a `{}` or missing `>` on the opener, a
    /// repeated opener as closer, or no closer before the next section (the paper's template).
    MalformedTags(Section),
    /// No `<Answer>` tag: the answer object was found in the bare text.
    UntaggedAnswer,
    /// The answer object sat in a Markdown code fence.
    CodeFence,
    /// The answer object was wrapped in the template's doubled braces `{{…}}`.
    DoubleBraces,
    /// The position was on the 0–1000 grid and was divided by 1000.
    ThousandthsPosition,
    /// The position (or one of its coordinates) was written as a string.
    StringPosition,
    /// A tap named its element by label alone and was resolved against the screen
    /// ([`parse_on`](super::parse::parse_on)): the answer a label-grounded template asks for.
    LabelGrounded,
}

/// Why an output earns no format reward. Snippets are cut to a few dozen characters.
#[derive(Debug, Error, PartialEq)]
pub enum FormatError {
    #[error("the output is empty")]
    Empty,
    #[error("the output is {bytes} bytes, over the {MAX_OUTPUT_BYTES}-byte limit")]
    TooLong { bytes: usize },
    #[error("no <Answer> tag and no answer object with an 'action' key in the output")]
    NoAnswer,
    #[error("the <Answer> section holds no {{…}} object: {snippet:?}")]
    NoObject { snippet: String },
    #[error("the answer object does not parse: {reason} (near {snippet:?})")]
    Unparsable { reason: String, snippet: String },
    #[error("the answer object has no 'action' key")]
    MissingAction,
    #[error("answer field '{field}' must be {expected}, got {got}")]
    BadField {
        field: &'static str,
        expected: &'static str,
        got: &'static str,
    },
    #[error("unknown action type {0:?} (expected one of click, long_press, scroll, open_app, input_text, navigate_home, navigate_back, wait, complete, impossible)")]
    UnknownAction(String),
    #[error("bad position for {action}: {problem}")]
    BadPosition {
        action: &'static str,
        problem: String,
    },
    #[error("invalid answer: {0}")]
    InvalidAction(#[source] ActionError),
    #[error("the answer taps {label:?}, which no element on this screen is labelled")]
    UnknownElement { label: String },
}

impl FormatError {
    /// A low-cardinality label for metrics and failure counts.
    pub fn kind(&self) -> &'static str {
        match self {
            FormatError::Empty => "empty",
            FormatError::TooLong { .. } => "too_long",
            FormatError::NoAnswer => "no_answer",
            FormatError::NoObject { .. } => "no_object",
            FormatError::Unparsable { .. } => "unparsable",
            FormatError::MissingAction => "missing_action",
            FormatError::BadField { .. } => "bad_field",
            FormatError::UnknownAction(_) => "unknown_action",
            FormatError::BadPosition { .. } => "bad_position",
            FormatError::InvalidAction(_) => "invalid_action",
            FormatError::UnknownElement { .. } => "unknown_element",
        }
    }
}
