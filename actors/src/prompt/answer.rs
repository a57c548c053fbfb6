//! From the answer object to an [`Action`]: the key aliases, value types and the 0..1 / 0..1000
//! position rule that [`super::parse`]'s module doc states.

use super::format::{FormatError, Repair};
use super::literal::Literal;
use crate::action::{Action, ActionError, ActionKind, Answer};

fn field<'a>(object: &'a Literal, names: &[&str]) -> Option<&'a Literal> {
    names.iter().find_map(|n| object.get(n))
}

/// Turns the answer object into an action and the label of the element it taps.
pub(super) fn answer_to_action(
    object: &Literal,
    screen: Option<&str>,
    repairs: &mut Vec<Repair>,
) -> Result<(Action, Option<String>), FormatError> {
    if !matches!(object, Literal::Dict(_)) {
        return Err(FormatError::BadField {
            field: "answer",
            expected: "an object",
            got: object.type_name(),
        });
    }
    let name = match field(object, &["action", "action_type", "type"]) {
        None | Some(Literal::Null) => return Err(FormatError::MissingAction),
        Some(Literal::Str(s)) => s.clone(),
        Some(other) => {
            return Err(FormatError::BadField {
                field: "action",
                expected: "a string",
                got: other.type_name(),
            })
        }
    };
    let kind = ActionKind::parse(&name).ok_or_else(|| FormatError::UnknownAction(name.clone()))?;
    let value = match field(object, &["value", "text", "direction", "app_name"]) {
        None | Some(Literal::Null) => String::new(),
        Some(Literal::Str(s)) | Some(Literal::Num(s)) => s.clone(),
        Some(Literal::Bool(b)) => b.to_string(),
        Some(other) => {
            return Err(FormatError::BadField {
                field: "value",
                expected: "a string",
                got: other.type_name(),
            })
        }
    };
    let label = matches!(kind, ActionKind::Click | ActionKind::LongPress)
        .then(|| value.trim().to_string())
        .filter(|l| !l.is_empty());
    let position = match kind {
        ActionKind::Click | ActionKind::LongPress | ActionKind::Scroll => {
            // AndroidWorld-style answers put the point's `x` and `y` beside the action.
            let raw = field(object, &["position", "point", "coordinate", "coordinates"])
                .or_else(|| object.get("x").map(|_| object));
            match (screen, &label) {
                (Some(screen), Some(l)) if is_empty_position(raw) => {
                    ground_label(screen, l, repairs)?
                }
                _ => read_position(kind, raw, repairs)?,
            }
        }
        _ => Vec::new(),
    };
    let answer = Answer {
        action: name,
        value,
        position,
    };
    let action = Action::from_answer(&answer).map_err(|e| match e {
        ActionError::UnknownType(t) => FormatError::UnknownAction(t),
        other => FormatError::InvalidAction(other),
    })?;
    Ok((action, label))
}

fn is_empty_position(raw: Option<&Literal>) -> bool {
    match raw {
        None | Some(Literal::Null) => true,
        Some(Literal::List(items)) => items.is_empty(),
        Some(Literal::Str(s)) => s.trim().trim_matches(['[', ']']).trim().is_empty(),
        Some(_) => false,
    }
}

/// The position of a tap named by label alone: its element's centre on `screen`.
fn ground_label(
    screen: &str,
    label: &str,
    repairs: &mut Vec<Repair>,
) -> Result<Vec<f32>, FormatError> {
    let p =
        super::screen::label_point(screen, label).ok_or_else(|| FormatError::UnknownElement {
            label: label.to_string(),
        })?;
    repairs.push(Repair::LabelGrounded);
    Ok(vec![p.x, p.y])
}

/// Reads a position into normalised coordinates (module doc: the 0..1 / 0..1000 rule).
fn read_position(
    kind: ActionKind,
    raw: Option<&Literal>,
    repairs: &mut Vec<Repair>,
) -> Result<Vec<f32>, FormatError> {
    let action = kind.as_str();
    let bad = |problem: String| FormatError::BadPosition { action, problem };
    let mut texts = Vec::new();
    let mut as_string = false;
    match raw {
        None | Some(Literal::Null) => {}
        Some(Literal::Str(s)) => {
            as_string = true;
            texts.extend(
                s.split(|c: char| c == ',' || c.is_whitespace() || "[]()".contains(c))
                    .filter(|t| !t.is_empty())
                    .map(str::to_string),
            );
        }
        Some(Literal::List(items)) => {
            for item in items {
                let flat = match item {
                    Literal::List(inner) => inner.as_slice(),
                    single => std::slice::from_ref(single),
                };
                for coordinate in flat {
                    match coordinate {
                        Literal::Num(t) => texts.push(t.clone()),
                        Literal::Str(t) => {
                            as_string = true;
                            texts.push(t.trim().to_string());
                        }
                        other => {
                            return Err(bad(format!(
                                "a coordinate must be a number, got {}",
                                other.type_name()
                            )))
                        }
                    }
                }
            }
        }
        Some(point @ Literal::Dict(_)) => match (point.get("x"), point.get("y")) {
            (Some(Literal::Num(x)), Some(Literal::Num(y))) => texts.extend([x.clone(), y.clone()]),
            _ => return Err(bad("an object position needs numeric 'x' and 'y'".into())),
        },
        Some(other) => {
            return Err(bad(format!(
                "expected a list of coordinates, got {}",
                other.type_name()
            )))
        }
    }
    let mut coords = Vec::with_capacity(texts.len());
    for t in &texts {
        let v: f32 = t
            .parse()
            .map_err(|_| bad(format!("{t:?} is not a number")))?;
        if !v.is_finite() || v < 0.0 {
            return Err(bad(format!("coordinate {t} is negative or not finite")));
        }
        if v > 1000.0 {
            return Err(bad(format!(
                "coordinate {t} is above 1000 (pixels need a screen size; write 0..1 fractions)"
            )));
        }
        coords.push(v);
    }
    let expected: &[usize] = match kind {
        ActionKind::Scroll => &[0, 2, 4],
        _ => &[2],
    };
    if !expected.contains(&coords.len()) {
        let shapes = if kind == ActionKind::Scroll {
            "[], [x, y] or [x1, y1, x2, y2]"
        } else {
            "[x, y]"
        };
        return Err(bad(format!(
            "expected {shapes}, got {} numbers",
            coords.len()
        )));
    }
    if as_string {
        repairs.push(Repair::StringPosition);
    }
    if coords.iter().any(|&v| v > 1.0) {
        repairs.push(Repair::ThousandthsPosition);
        coords.iter_mut().for_each(|v| *v /= 1000.0);
    }
    Ok(coords)
}

#[cfg(test)]
mod tests {
    use crate::action::{Action, Point, ScrollDirection};
    use crate::prompt::{parse, ParsedOutput, Repair};

    fn ok(text: &str) -> ParsedOutput {
        parse(text).unwrap_or_else(|e| panic!("{text}: {e}"))
    }

    fn answer(object: &str) -> String {
        format!("<Answer>\n{object}\n</Answer>")
    }

    #[test]
    fn python_literals_trailing_commas_and_doubled_braces() {
        let cases = [
            (
                "{'action': 'click', 'value': 'Apply', 'position': [0.3, 0.66]}",
                Action::click(0.3, 0.66),
            ),
            (
                "{{'action': 'click', 'value': 'Apply', 'position': [0.3, 0.66],}}",
                Action::click(0.3, 0.66),
            ),
            (
                "{'action': 'complete', 'value': None, 'position': None,}",
                Action::Complete { answer: None },
            ),
            (
                "{'action': 'complete', 'value': 42}",
                Action::Complete {
                    answer: Some("42".into()),
                },
            ),
            (
                "{'action': 'complete', 'value': True}",
                Action::Complete {
                    answer: Some("true".into()),
                },
            ),
            (
                "{'Action': 'Type', 'Value': \"it's\", 'position': []}",
                Action::InputText {
                    text: "it's".into(),
                },
            ),
            (
                "{action: open_app, value: 'Clock'}",
                Action::OpenApp {
                    app: "Clock".into(),
                },
            ),
            (
                r#"{"action_type": "open_app", "app_name": "Clock"}"#,
                Action::OpenApp {
                    app: "Clock".into(),
                },
            ),
            (
                r#"{"action_type": "scroll", "direction": "down"}"#,
                Action::scroll(ScrollDirection::Down),
            ),
            (
                "{'action_type': 'long_press', 'point': (0.1, 0.2)}",
                Action::LongPress { x: 0.1, y: 0.2 },
            ),
        ];
        for (object, expected) in cases {
            assert_eq!(ok(&answer(object)).action, expected, "{object}");
        }
    }

    #[test]
    fn positions_as_strings_and_thousandths() {
        let click = |position: &str| {
            ok(&answer(&format!(
                "{{'action': 'click', 'position': {position}}}"
            )))
        };
        let p = click("['0.3', '0.66']");
        assert_eq!(p.action, Action::click(0.3, 0.66));
        assert_eq!(p.repairs.last(), Some(&Repair::StringPosition));
        assert_eq!(click("'[0.3, 0.66]'").action, Action::click(0.3, 0.66));
        let p = click("[300, 660]");
        assert_eq!(p.action, Action::click(0.3, 0.66));
        assert!(p.repairs.contains(&Repair::ThousandthsPosition));
        assert_eq!(click("'(300, 660)'").action, Action::click(0.3, 0.66));
        // Any coordinate above 1 puts the whole point on the 0-1000 grid; [1, 1] is a corner.
        assert_eq!(click("[0.5, 500]").action, Action::click(0.0005, 0.5));
        assert_eq!(click("[1, 1]").action, Action::click(1.0, 1.0));
        assert_eq!(click("[1000, 0]").action, Action::click(1.0, 0.0));
        // A swipe on the 0-1000 grid, nested pairs, no direction given: content scrolls down.
        let p = ok(&answer(
            "{'action': 'swipe', 'value': '', 'position': [[500, 800], [500, 200]]}",
        ));
        assert_eq!(
            p.action,
            Action::Scroll {
                direction: ScrollDirection::Down,
                at: None,
                from: Some(Point::new(0.5, 0.8)),
                to: Some(Point::new(0.5, 0.2)),
            }
        );
        // Points as objects, or as x and y beside the action.
        assert_eq!(
            click("{'x': 0.3, 'y': 0.66}").action,
            Action::click(0.3, 0.66)
        );
        let beside = ok(&answer("{'action_type': 'click', 'x': 300, 'y': 660}"));
        assert_eq!(beside.action, Action::click(0.3, 0.66));
        let err = parse(&answer("{'action': 'click', 'position': {'x': 0.3}}")).unwrap_err();
        assert!(err.to_string().contains("numeric 'x' and 'y'"), "{err}");
        // Positions of actions that take none are ignored.
        assert_eq!(
            ok(&answer("{'action': 'home', 'position': [5000, 'x']}")).action,
            Action::NavigateHome
        );
    }
}
