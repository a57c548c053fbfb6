//! The action space every part of segactl speaks: the union of the AndroidControl and
//! GUIOdyssey action spaces, in normalised `[0, 1]` screen coordinates.
//!
//! Three encodings meet here:
//! - [`Action`] itself, the internal form (serde: `{"type": "click", "x": 0.3, "y": 0.66}`);
//! - the SE-GA answer format the model writes (`{"action": "click", "value": "Apply",
//!   "position": [0.3, 0.66]}`), through [`Action::to_answer`] / [`Action::from_answer`];
//! - pixel and 0–1000 coordinates used by devices and datasets, through [`Point`]'s adapters.
//!
//! Scroll direction has two conventions in the field. Internally a [`ScrollDirection`] names the
//! direction the *content* moves into view, as a mouse wheel does ("scroll down" reveals what is
//! below; AndroidWorld and AndroidControl use this). The finger moves the opposite way: a
//! swipe's start and end points (GUIOdyssey, `adb shell input swipe`) come from
//! [`ScrollDirection::finger_swipe`] and go back through [`ScrollDirection::from_finger`].
//!
//! ```
//! use sega_actors::action::{Action, Point, ScrollDirection};
//!
//! let a = Action::from_answer_json(r#"{"action": "click", "value": "Apply", "position": [0.3, 0.66]}"#)?;
//! assert_eq!(a, Action::click(0.3, 0.66));
//! assert_eq!(Point::new(0.3, 0.66).to_pixels(1080, 2400), (324, 1584));
//!
//! // Scrolling down reveals what is below: the finger moves up.
//! let (from, to) = ScrollDirection::Down.finger_swipe(Point::new(0.5, 0.5), 0.4);
//! assert!(from.y > to.y);
//!
//! let err = Action::from_answer_json(r#"{"action": "click", "position": [1.5, 0.2]}"#).unwrap_err();
//! assert!(err.to_string().contains("outside [0, 1]"));
//! # Ok::<(), sega_actors::action::ActionError>(())
//! ```

use serde::{Deserialize, Serialize};
use thiserror::Error;

/// A point in normalised screen coordinates: (0, 0) is the top-left corner, (1, 1) the
/// bottom-right one.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Point {
    pub x: f32,
    pub y: f32,
}

impl Point {
    pub fn new(x: f32, y: f32) -> Point {
        Point { x, y }
    }

    /// From pixel coordinates on a `width` x `height` screen (pixel centres are not assumed:
    /// pixel `x` maps to `x / width`).
    pub fn from_pixels(x: f32, y: f32, width: u32, height: u32) -> Point {
        Point::new(x / width.max(1) as f32, y / height.max(1) as f32)
    }

    /// To pixel coordinates, rounded and clamped onto the screen.
    pub fn to_pixels(self, width: u32, height: u32) -> (u32, u32) {
        let px = (self.x * width as f32)
            .round()
            .clamp(0.0, width.saturating_sub(1) as f32);
        let py = (self.y * height as f32)
            .round()
            .clamp(0.0, height.saturating_sub(1) as f32);
        (px as u32, py as u32)
    }

    /// From the 0–1000 integer grid used by GUIOdyssey and Qwen-style grounding models.
    pub fn from_thousandths(x: f32, y: f32) -> Point {
        Point::new(x / 1000.0, y / 1000.0)
    }

    /// To the 0–1000 grid, rounded.
    pub fn to_thousandths(self) -> (u32, u32) {
        (
            (self.x * 1000.0).round().clamp(0.0, 1000.0) as u32,
            (self.y * 1000.0).round().clamp(0.0, 1000.0) as u32,
        )
    }

    /// Whether both coordinates lie in `[0, 1]` (and are finite).
    pub fn is_on_screen(self) -> bool {
        (0.0..=1.0).contains(&self.x) && (0.0..=1.0).contains(&self.y)
    }

    /// Euclidean distance in normalised units.
    pub fn distance(self, other: Point) -> f32 {
        ((self.x - other.x).powi(2) + (self.y - other.y).powi(2)).sqrt()
    }
}

/// The direction content scrolls into view (the internal convention; see the module doc).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ScrollDirection {
    Up,
    Down,
    Left,
    Right,
}

impl ScrollDirection {
    pub const ALL: [ScrollDirection; 4] = [
        ScrollDirection::Up,
        ScrollDirection::Down,
        ScrollDirection::Left,
        ScrollDirection::Right,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            ScrollDirection::Up => "up",
            ScrollDirection::Down => "down",
            ScrollDirection::Left => "left",
            ScrollDirection::Right => "right",
        }
    }

    pub fn parse(s: &str) -> Option<ScrollDirection> {
        match s.trim().to_ascii_lowercase().as_str() {
            "up" => Some(ScrollDirection::Up),
            "down" => Some(ScrollDirection::Down),
            "left" => Some(ScrollDirection::Left),
            "right" => Some(ScrollDirection::Right),
            _ => None,
        }
    }

    pub fn opposite(self) -> ScrollDirection {
        match self {
            ScrollDirection::Up => ScrollDirection::Down,
            ScrollDirection::Down => ScrollDirection::Up,
            ScrollDirection::Left => ScrollDirection::Right,
            ScrollDirection::Right => ScrollDirection::Left,
        }
    }

    /// The finger swipe that scrolls content this way, centred on `around` and `span` long (in
    /// normalised units, clamped onto the screen). Scrolling down swipes the finger up.
    pub fn finger_swipe(self, around: Point, span: f32) -> (Point, Point) {
        let half = span / 2.0;
        let clamp = |v: f32| v.clamp(0.0, 1.0);
        let (dx, dy) = match self {
            ScrollDirection::Down => (0.0, -half),
            ScrollDirection::Up => (0.0, half),
            ScrollDirection::Right => (-half, 0.0),
            ScrollDirection::Left => (half, 0.0),
        };
        (
            Point::new(clamp(around.x - dx), clamp(around.y - dy)),
            Point::new(clamp(around.x + dx), clamp(around.y + dy)),
        )
    }

    /// The content direction of a finger swipe from `start` to `end`: the dominant axis of the
    /// motion, flipped. `None` for a swipe that does not move.
    pub fn from_finger(start: Point, end: Point) -> Option<ScrollDirection> {
        let (dx, dy) = (end.x - start.x, end.y - start.y);
        if dx.abs() < 1e-6 && dy.abs() < 1e-6 {
            return None;
        }
        Some(if dy.abs() >= dx.abs() {
            if dy < 0.0 {
                ScrollDirection::Down
            } else {
                ScrollDirection::Up
            }
        } else if dx < 0.0 {
            ScrollDirection::Right
        } else {
            ScrollDirection::Left
        })
    }
}

/// One agent action. Coordinates are normalised; see the module doc for the scroll convention.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum Action {
    /// Tap at a point.
    Click {
        x: f32,
        y: f32,
    },
    /// Touch and hold at a point.
    LongPress {
        x: f32,
        y: f32,
    },
    /// Scroll content in `direction`; `from`/`to` optionally pin the finger's path (a
    /// GUIOdyssey-style swipe), otherwise the environment scrolls the container under `at`
    /// (or the main one when `at` is absent).
    Scroll {
        direction: ScrollDirection,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        at: Option<Point>,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        from: Option<Point>,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        to: Option<Point>,
    },
    /// Launch an app by its display name.
    OpenApp {
        app: String,
    },
    /// Type text into the focused field.
    InputText {
        text: String,
    },
    NavigateHome,
    NavigateBack,
    /// Let the screen settle.
    Wait,
    /// Declare the task done, optionally with an answer (information-retrieval tasks).
    Complete {
        #[serde(default, skip_serializing_if = "Option::is_none")]
        answer: Option<String>,
    },
    /// Declare the task infeasible.
    Impossible,
}

/// The kind of an [`Action`], without its parameters (type accuracy, metric labels).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ActionKind {
    Click,
    LongPress,
    Scroll,
    OpenApp,
    InputText,
    NavigateHome,
    NavigateBack,
    Wait,
    Complete,
    Impossible,
}

impl ActionKind {
    pub const ALL: [ActionKind; 10] = [
        ActionKind::Click,
        ActionKind::LongPress,
        ActionKind::Scroll,
        ActionKind::OpenApp,
        ActionKind::InputText,
        ActionKind::NavigateHome,
        ActionKind::NavigateBack,
        ActionKind::Wait,
        ActionKind::Complete,
        ActionKind::Impossible,
    ];

    /// The name used in the answer format and in metric labels.
    pub fn as_str(self) -> &'static str {
        match self {
            ActionKind::Click => "click",
            ActionKind::LongPress => "long_press",
            ActionKind::Scroll => "scroll",
            ActionKind::OpenApp => "open_app",
            ActionKind::InputText => "input_text",
            ActionKind::NavigateHome => "navigate_home",
            ActionKind::NavigateBack => "navigate_back",
            ActionKind::Wait => "wait",
            ActionKind::Complete => "complete",
            ActionKind::Impossible => "impossible",
        }
    }

    /// Parses an action name, accepting the aliases other datasets and models use
    /// (`type` for input_text, `press_back`, `status` for complete, …).
    pub fn parse(name: &str) -> Option<ActionKind> {
        let n = name.trim().to_ascii_lowercase().replace([' ', '-'], "_");
        Some(match n.as_str() {
            "click" | "tap" => ActionKind::Click,
            "long_press" | "longpress" | "long_click" => ActionKind::LongPress,
            "scroll" | "swipe" => ActionKind::Scroll,
            "open_app" | "open" | "launch" => ActionKind::OpenApp,
            "input_text" | "type" | "input" | "text" => ActionKind::InputText,
            "navigate_home" | "home" | "press_home" => ActionKind::NavigateHome,
            "navigate_back" | "back" | "press_back" => ActionKind::NavigateBack,
            "wait" => ActionKind::Wait,
            "complete" | "finish" | "finished" | "status" | "answer" | "done" => {
                ActionKind::Complete
            }
            "impossible" | "infeasible" => ActionKind::Impossible,
            _ => return None,
        })
    }
}

impl std::fmt::Display for ActionKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Why a piece of action JSON was refused.
#[derive(Debug, Error, PartialEq)]
pub enum ActionError {
    #[error("action JSON does not parse: {0}")]
    Json(String),
    #[error("unknown action type {0:?} (expected one of click, long_press, scroll, open_app, input_text, navigate_home, navigate_back, wait, complete, impossible)")]
    UnknownType(String),
    #[error("action {action}: {problem}")]
    BadField {
        action: &'static str,
        problem: String,
    },
}

/// The SE-GA answer object as the model writes it:
/// `{"action": "click", "value": "Apply", "position": [0.3, 0.66]}`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Answer {
    pub action: String,
    #[serde(default)]
    pub value: String,
    #[serde(default)]
    pub position: Vec<f32>,
}

impl Action {
    pub fn kind(&self) -> ActionKind {
        match self {
            Action::Click { .. } => ActionKind::Click,
            Action::LongPress { .. } => ActionKind::LongPress,
            Action::Scroll { .. } => ActionKind::Scroll,
            Action::OpenApp { .. } => ActionKind::OpenApp,
            Action::InputText { .. } => ActionKind::InputText,
            Action::NavigateHome => ActionKind::NavigateHome,
            Action::NavigateBack => ActionKind::NavigateBack,
            Action::Wait => ActionKind::Wait,
            Action::Complete { .. } => ActionKind::Complete,
            Action::Impossible => ActionKind::Impossible,
        }
    }

    pub fn click(x: f32, y: f32) -> Action {
        Action::Click { x, y }
    }

    pub fn scroll(direction: ScrollDirection) -> Action {
        Action::Scroll {
            direction,
            at: None,
            from: None,
            to: None,
        }
    }

    /// The point this action touches, if any (click, long press, or a scroll's anchor).
    pub fn point(&self) -> Option<Point> {
        match self {
            Action::Click { x, y } | Action::LongPress { x, y } => Some(Point::new(*x, *y)),
            Action::Scroll { at, from, .. } => at.or(*from),
            _ => None,
        }
    }

    /// The answer a `complete` declares (an information-retrieval task's), if any.
    pub fn declared_answer(&self) -> Option<&str> {
        match self {
            Action::Complete { answer } => answer.as_deref(),
            _ => None,
        }
    }

    /// Whether the action ends the episode.
    pub fn is_terminal(&self) -> bool {
        matches!(self, Action::Complete { .. } | Action::Impossible)
    }

    /// Checks coordinates are finite and on screen and required text is present.
    pub fn validate(&self) -> Result<(), ActionError> {
        let on_screen = |p: Point, action: &'static str| {
            if p.x.is_finite() && p.y.is_finite() && p.is_on_screen() {
                Ok(())
            } else {
                Err(ActionError::BadField {
                    action,
                    problem: format!("position ({}, {}) is outside [0, 1]", p.x, p.y),
                })
            }
        };
        match self {
            Action::Click { x, y } => on_screen(Point::new(*x, *y), "click"),
            Action::LongPress { x, y } => on_screen(Point::new(*x, *y), "long_press"),
            Action::Scroll { at, from, to, .. } => {
                for p in [at, from, to].into_iter().flatten() {
                    on_screen(*p, "scroll")?;
                }
                Ok(())
            }
            Action::OpenApp { app } if app.trim().is_empty() => Err(ActionError::BadField {
                action: "open_app",
                problem: "the app name is empty".into(),
            }),
            _ => Ok(()),
        }
    }

    /// Parses internal action JSON (`{"type": "click", "x": 0.5, "y": 0.5}`), validated.
    pub fn from_json(text: &str) -> Result<Action, ActionError> {
        let action: Action =
            serde_json::from_str(text).map_err(|e| ActionError::Json(e.to_string()))?;
        action.validate()?;
        Ok(action)
    }

    /// The SE-GA answer object for this action. `label` fills `value` for clicks and long
    /// presses (the model names the element it taps); other actions put their parameter there.
    pub fn to_answer(&self, label: Option<&str>) -> Answer {
        let kind = self.kind().as_str().to_string();
        let label = label.unwrap_or_default().to_string();
        let (value, position) = match self {
            Action::Click { x, y } | Action::LongPress { x, y } => (label, vec![*x, *y]),
            Action::Scroll {
                direction,
                at,
                from,
                to,
            } => {
                let position = match (from, to, at) {
                    (Some(f), Some(t), _) => vec![f.x, f.y, t.x, t.y],
                    (_, _, Some(a)) => vec![a.x, a.y],
                    _ => vec![],
                };
                (direction.as_str().to_string(), position)
            }
            Action::OpenApp { app } => (app.clone(), vec![]),
            Action::InputText { text } => (text.clone(), vec![]),
            Action::Complete { answer } => (answer.clone().unwrap_or_default(), vec![]),
            Action::NavigateHome | Action::NavigateBack | Action::Wait | Action::Impossible => {
                (String::new(), vec![])
            }
        };
        Answer {
            action: kind,
            value,
            position,
        }
    }

    /// Turns an answer object into an action, with a clear error for anything malformed.
    pub fn from_answer(answer: &Answer) -> Result<Action, ActionError> {
        let kind = ActionKind::parse(&answer.action)
            .ok_or_else(|| ActionError::UnknownType(answer.action.clone()))?;
        let name = kind.as_str();
        let point = |pos: &[f32]| -> Result<Point, ActionError> {
            match pos {
                [x, y] => Ok(Point::new(*x, *y)),
                other => Err(ActionError::BadField {
                    action: name,
                    problem: format!(
                        "position must be [x, y] in 0..1, got {} numbers",
                        other.len()
                    ),
                }),
            }
        };
        let action = match kind {
            ActionKind::Click => {
                let p = point(&answer.position)?;
                Action::Click { x: p.x, y: p.y }
            }
            ActionKind::LongPress => {
                let p = point(&answer.position)?;
                Action::LongPress { x: p.x, y: p.y }
            }
            ActionKind::Scroll => {
                let parsed = ScrollDirection::parse(&answer.value);
                match answer.position.as_slice() {
                    [x1, y1, x2, y2] => {
                        let (from, to) = (Point::new(*x1, *y1), Point::new(*x2, *y2));
                        let direction = parsed
                            .or_else(|| ScrollDirection::from_finger(from, to))
                            .ok_or(ActionError::BadField {
                            action: name,
                            problem: "a swipe that does not move has no direction".into(),
                        })?;
                        Action::Scroll {
                            direction,
                            at: None,
                            from: Some(from),
                            to: Some(to),
                        }
                    }
                    pos => {
                        let direction = parsed.ok_or_else(|| ActionError::BadField {
                            action: name,
                            problem: format!(
                                "value must be up, down, left or right, got {:?}",
                                answer.value
                            ),
                        })?;
                        let at = if pos.is_empty() {
                            None
                        } else {
                            Some(point(pos)?)
                        };
                        Action::Scroll {
                            direction,
                            at,
                            from: None,
                            to: None,
                        }
                    }
                }
            }
            ActionKind::OpenApp => Action::OpenApp {
                app: answer.value.trim().to_string(),
            },
            ActionKind::InputText => Action::InputText {
                text: answer.value.clone(),
            },
            ActionKind::NavigateHome => Action::NavigateHome,
            ActionKind::NavigateBack => Action::NavigateBack,
            ActionKind::Wait => Action::Wait,
            ActionKind::Complete => Action::Complete {
                answer: Some(answer.value.trim().to_string()).filter(|s| !s.is_empty()),
            },
            ActionKind::Impossible => Action::Impossible,
        };
        action.validate()?;
        Ok(action)
    }

    /// Parses an answer object from strict JSON.
    pub fn from_answer_json(text: &str) -> Result<Action, ActionError> {
        let answer: Answer =
            serde_json::from_str(text).map_err(|e| ActionError::Json(e.to_string()))?;
        Action::from_answer(&answer)
    }

    /// Compact human-readable form for logs and prompts (`click(0.300, 0.660)`).
    pub fn describe(&self) -> String {
        match self {
            Action::Click { x, y } => format!("click({x:.3}, {y:.3})"),
            Action::LongPress { x, y } => format!("long_press({x:.3}, {y:.3})"),
            Action::Scroll { direction, .. } => format!("scroll({})", direction.as_str()),
            Action::OpenApp { app } => format!("open_app({app:?})"),
            Action::InputText { text } => format!("input_text({text:?})"),
            Action::NavigateHome => "navigate_home".into(),
            Action::NavigateBack => "navigate_back".into(),
            Action::Wait => "wait".into(),
            Action::Complete { answer: Some(a) } => format!("complete({a:?})"),
            Action::Complete { answer: None } => "complete".into(),
            Action::Impossible => "impossible".into(),
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn paper_answer_example_parses() {
        let a = Action::from_answer_json(
            r#"{"action": "click", "value": "Apply", "position": [0.3, 0.66]}"#,
        )
        .unwrap();
        assert_eq!(a, Action::click(0.3, 0.66));
        assert_eq!(a.to_answer(Some("Apply")).value, "Apply");
    }

    #[test]
    fn scroll_convention_is_content_direction() {
        // Scrolling down (revealing content below) is a finger swipe from low to high on screen.
        let (start, end) = ScrollDirection::Down.finger_swipe(Point::new(0.5, 0.5), 0.4);
        assert!(start.y > end.y, "finger must move up to scroll down");
        assert_eq!(start, Point::new(0.5, 0.7));
        assert_eq!(end, Point::new(0.5, 0.3));
        let (start, end) = ScrollDirection::Right.finger_swipe(Point::new(0.5, 0.5), 0.4);
        assert!(start.x > end.x, "finger must move left to scroll right");
        for d in ScrollDirection::ALL {
            let (s, e) = d.finger_swipe(Point::new(0.5, 0.5), 0.4);
            assert_eq!(ScrollDirection::from_finger(s, e), Some(d));
            assert_eq!(ScrollDirection::from_finger(e, s), Some(d.opposite()));
        }
        // A GUIOdyssey swipe from (500, 800) to (500, 200) on the 0-1000 grid scrolls down.
        let answer = Answer {
            action: "scroll".into(),
            value: String::new(),
            position: vec![0.5, 0.8, 0.5, 0.2],
        };
        match Action::from_answer(&answer).unwrap() {
            Action::Scroll { direction, .. } => assert_eq!(direction, ScrollDirection::Down),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn coordinate_adapters() {
        let p = Point::from_pixels(540.0, 1200.0, 1080, 2400);
        assert_eq!(p, Point::new(0.5, 0.5));
        assert_eq!(p.to_pixels(1080, 2400), (540, 1200));
        assert_eq!(Point::new(1.0, 1.0).to_pixels(1080, 2400), (1079, 2399));
        assert_eq!(
            Point::from_thousandths(300.0, 660.0).to_thousandths(),
            (300, 660)
        );
    }

    #[test]
    fn malformed_input_gets_clear_errors() {
        let cases = [
            (r#"{"action": "fly", "value": ""}"#, "unknown action type"),
            (
                r#"{"action": "click", "position": [0.5]}"#,
                "position must be [x, y]",
            ),
            (
                r#"{"action": "click", "position": [1.5, 0.2]}"#,
                "outside [0, 1]",
            ),
            (
                r#"{"action": "scroll", "value": "sideways"}"#,
                "up, down, left or right",
            ),
            (
                r#"{"action": "open_app", "value": "  "}"#,
                "app name is empty",
            ),
            (
                r#"{"action": "click", "position": [0.1, "#,
                "does not parse",
            ),
            ("not json at all", "does not parse"),
        ];
        for (text, needle) in cases {
            let err = Action::from_answer_json(text).unwrap_err().to_string();
            assert!(err.contains(needle), "{text}: {err}");
        }
        let err = Action::from_json(r#"{"type": "click", "x": 0.5}"#).unwrap_err();
        assert!(err.to_string().contains("missing field `y`"), "{err}");
        let err =
            Action::from_json(r#"{"type": "click", "x": 0.5, "y": 0.5, "z": 1}"#).unwrap_err();
        assert!(err.to_string().contains("unknown field"), "{err}");
    }

    #[test]
    fn aliases_from_other_datasets() {
        assert_eq!(ActionKind::parse("type"), Some(ActionKind::InputText));
        assert_eq!(
            ActionKind::parse("press_back"),
            Some(ActionKind::NavigateBack)
        );
        assert_eq!(ActionKind::parse("Long Press"), Some(ActionKind::LongPress));
        assert_eq!(ActionKind::parse("warp"), None);
    }

    fn unit() -> impl Strategy<Value = f32> {
        (0u32..=1000).prop_map(|v| v as f32 / 1000.0)
    }

    fn point() -> impl Strategy<Value = Point> {
        (unit(), unit()).prop_map(|(x, y)| Point::new(x, y))
    }

    pub(crate) fn arb_action() -> impl Strategy<Value = Action> {
        let dir = prop::sample::select(ScrollDirection::ALL.to_vec());
        prop_oneof![
            point().prop_map(|p| Action::click(p.x, p.y)),
            point().prop_map(|p| Action::LongPress { x: p.x, y: p.y }),
            (dir.clone(), prop::option::of(point())).prop_map(|(direction, at)| {
                Action::Scroll {
                    direction,
                    at,
                    from: None,
                    to: None,
                }
            }),
            (dir, point()).prop_map(|(direction, c)| {
                let (from, to) = direction.finger_swipe(c, 0.2);
                Action::Scroll {
                    direction,
                    at: None,
                    from: Some(from),
                    to: Some(to),
                }
            }),
            "[A-Za-z ]{1,12}"
                .prop_filter("non-blank", |s| !s.trim().is_empty())
                .prop_map(|app| Action::OpenApp {
                    app: app.trim().to_string()
                }),
            ".{0,24}".prop_map(|text| Action::InputText { text }),
            Just(Action::NavigateHome),
            Just(Action::NavigateBack),
            Just(Action::Wait),
            prop::option::of("[a-z0-9, ]{1,12}")
                .prop_map(|a| a.map(|s| s.trim().to_string()).filter(|s| !s.is_empty()))
                .prop_map(|answer| Action::Complete { answer }),
            Just(Action::Impossible),
        ]
    }

    proptest! {
        #[test]
        fn internal_json_round_trips(action in arb_action()) {
            let json = serde_json::to_string(&action).unwrap();
            prop_assert_eq!(Action::from_json(&json).unwrap(), action);
        }

        #[test]
        fn answer_json_round_trips(action in arb_action()) {
            let json = serde_json::to_string(&action.to_answer(Some("label"))).unwrap();
            prop_assert_eq!(Action::from_answer_json(&json).unwrap(), action);
        }
    }
}
