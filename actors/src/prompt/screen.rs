//! Reading the screen's accessibility text (`{screen}`, [`render::accessibility_text`]) back,
//! for templates that ground clicks by label ([`Grounding::Label`]).
//!
//! Under label grounding the model sees the elements' labels without their positions and
//! answers a click with the label it taps (`{'action': 'click', 'value': 'Wi-Fi'}`, as
//! AndroidWorld's text agents name an element instead of a pixel); the runtime resolves the
//! label against the same text the prompt was built from: the first element of that label, in
//! the screen's order ([`label_point`]). One reader serves the prompt, the training target and
//! the resolution, so what the model is taught to write is exactly what the runtime resolves.
//!
//! [`render::accessibility_text`]: super::render::accessibility_text
//! [`Grounding::Label`]: super::Grounding::Label

use serde::{Deserialize, Serialize};

use super::literal::{self, Literal};
use crate::action::{Action, Point};

/// How a template's answers point at what they tap.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Grounding {
    /// A position `[x, y]` in screen fractions: the paper's answer.
    #[default]
    Position,
    /// The tapped element's label, resolved by the runtime against the screen's elements; the
    /// prompt's `{screen}` lists labels without positions. A tap that no label reaches (a
    /// slider's end, an unlabelled element) keeps its position.
    Label,
}

impl Grounding {
    pub(super) fn is_position(&self) -> bool {
        *self == Grounding::Position
    }
}

/// One line of the accessibility text: `'Wi-Fi' [0.5, 0.15] on`.
#[derive(Clone, Debug, PartialEq)]
pub struct ScreenLine {
    pub label: String,
    pub point: Point,
    /// What follows the position (` on`, ` off`, ` field`), with its leading space.
    pub rest: String,
}

/// The lines of an accessibility text; a line that does not read as one is skipped.
pub fn screen_lines(text: &str) -> Vec<ScreenLine> {
    text.lines().filter_map(screen_line).collect()
}

/// The flags [`render::accessibility_text`](super::render::accessibility_text) writes after a
/// position.
const FLAGS: [&str; 3] = [" on", " off", " field"];

/// Reads one line from its end, where the writer's format is fixed (`[x, y]` then the flags),
/// so a label holding brackets or quotes cannot confuse it.
fn screen_line(line: &str) -> Option<ScreenLine> {
    let mut body = line.trim_end();
    let mut rest = String::new();
    while let Some(flag) = FLAGS.iter().find(|f| body.ends_with(*f)) {
        rest.insert_str(0, flag);
        body = &body[..body.len() - flag.len()];
    }
    let open = body.strip_suffix(']')?.rfind(" [")?;
    let (x, y) = body[open + 2..body.len() - 1].split_once(", ")?;
    let quoted = &body[..open];
    let (Literal::Str(label), used) = literal::parse_prefix(quoted).ok()? else {
        return None;
    };
    (used == quoted.len()).then_some(ScreenLine {
        label,
        point: Point::new(x.trim().parse().ok()?, y.trim().parse().ok()?),
        rest,
    })
}

/// The accessibility text with the positions taken out (`'Wi-Fi' on`): the `{screen}` of a
/// label-grounded template.
pub fn labels_only(text: &str) -> String {
    text.lines()
        .map(|line| match screen_line(line) {
            Some(l) => format!("{}{}", super::render::quote(&l.label), l.rest),
            None => line.to_string(),
        })
        .collect::<Vec<_>>()
        .join("\n")
}

/// Where a label-grounded tap lands: the centre of the first element labelled exactly
/// `label`, else of the first whose label matches it ignoring case and surrounding space.
pub fn label_point(text: &str, label: &str) -> Option<Point> {
    let lines = screen_lines(text);
    let wanted = label.trim();
    lines
        .iter()
        .find(|l| l.label == wanted)
        .or_else(|| {
            lines
                .iter()
                .find(|l| l.label.trim().to_lowercase() == wanted.to_lowercase())
        })
        .map(|l| l.point)
}

/// How far (in screen fractions, each axis) a demonstrated tap may sit from the centre of the
/// element its label resolves to and still be taught as that label: the oracle taps whole
/// pixels, the text writes exact centres.
pub const LABEL_TOLERANCE: f32 = 0.01;

/// Whether a demonstrated tap on `label` is the tap the runtime would make for that label on
/// this screen, so the answer can name the label alone.
pub fn label_reaches(text: &str, label: &str, action: &Action) -> bool {
    let (Some(p), Some(at)) = (action.point(), label_point(text, label)) else {
        return false;
    };
    matches!(action, Action::Click { .. } | Action::LongPress { .. })
        && (p.x - at.x).abs() <= LABEL_TOLERANCE
        && (p.y - at.y).abs() <= LABEL_TOLERANCE
}

#[cfg(test)]
mod tests {
    use super::*;

    const SCREEN: &str = "'Network & internet' [0.5013889, 0.153125]\n\
                          'Don\\'t allow' [0.5, 0.6]\n\
                          'Wi-Fi' [0.5013889, 0.228125] on\n\
                          'Name' [0.5, 0.3] field\n\
                          'wi-fi' [0.5, 0.9]";

    #[test]
    fn the_accessibility_text_reads_back_line_by_line() {
        let lines = screen_lines(SCREEN);
        assert_eq!(lines.len(), 5);
        assert_eq!(lines[1].label, "Don't allow");
        assert_eq!(lines[2].point, Point::new(0.5013889, 0.228125));
        assert_eq!(lines[2].rest, " on");
        assert_eq!(
            labels_only(SCREEN),
            "'Network & internet'\n'Don\\'t allow'\n'Wi-Fi' on\n'Name' field\n'wi-fi'"
        );
    }

    #[test]
    fn a_label_resolves_to_its_first_exact_element_then_ignoring_case() {
        assert_eq!(
            label_point(SCREEN, "Wi-Fi"),
            Some(Point::new(0.5013889, 0.228125))
        );
        assert_eq!(label_point(SCREEN, " wi-fi "), Some(Point::new(0.5, 0.9)));
        assert_eq!(
            label_point(SCREEN, "WI-FI"),
            Some(Point::new(0.5013889, 0.228125))
        );
        assert_eq!(label_point(SCREEN, "Bluetooth"), None);
    }

    #[test]
    fn only_a_tap_at_the_labelled_centre_is_taught_as_its_label() {
        assert!(label_reaches(SCREEN, "Wi-Fi", &Action::click(0.5, 0.2275)));
        // A slider's end carries the slider's label but is not its centre.
        assert!(!label_reaches(SCREEN, "Wi-Fi", &Action::click(0.06, 0.228)));
        assert!(!label_reaches(
            SCREEN,
            "Bluetooth",
            &Action::click(0.5, 0.2)
        ));
    }
}
