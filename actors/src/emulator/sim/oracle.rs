//! The oracle: a scripted expert that solves SimWorld tasks from the UI tree. It is the source
//! of expert demonstrations (Stage I SFT data) and the ceiling of every success-rate table —
//! named as what it is, never presented as a model.
//!
//! It has privileged knowledge of the task (a [`PlanStep`] list built by the task template
//! from its parameters), but grounds every step on what the screen shows: it waits while a
//! screen settles, dismisses pop-ups, grants permission prompts, hides the keyboard when it
//! covers a target, and scrolls lists (down, then up) to find what it needs.

use crate::action::{Action, Point, ScrollDirection};
use crate::observation::{Observation, UiElement};

use super::apps::App;

/// How the oracle finds an element.
#[derive(Clone, Debug, PartialEq)]
pub enum Sel {
    /// By resource id (without the package prefix).
    Id(String),
    /// By exact text.
    Text(String),
    /// By exact content description.
    Desc(String),
    /// By resource id and exact text (rows of a list share their id).
    IdText(String, String),
    /// By resource id and exact content description (icons and switches of list rows).
    IdDesc(String, String),
}

impl Sel {
    pub fn id(id: &str) -> Sel {
        Sel::Id(id.to_string())
    }

    pub fn text(t: &str) -> Sel {
        Sel::Text(t.to_string())
    }

    pub fn desc(d: &str) -> Sel {
        Sel::Desc(d.to_string())
    }

    pub fn row(id: &str, text: &str) -> Sel {
        Sel::IdText(id.to_string(), text.to_string())
    }

    pub fn matches(&self, e: &UiElement) -> bool {
        match self {
            Sel::Id(id) => e.short_id() == id,
            Sel::Text(t) => e.text == *t,
            Sel::Desc(d) => e.content_desc == *d,
            Sel::IdText(id, t) => e.short_id() == id && e.text == *t,
            Sel::IdDesc(id, d) => e.short_id() == id && e.content_desc == *d,
        }
    }
}

/// One step of the oracle's plan.
#[derive(Clone, Debug, PartialEq)]
pub enum PlanStep {
    Open(App),
    Tap(Sel),
    LongPress(Sel),
    /// Make the field hold exactly this text (focus it, clear it if it holds something else,
    /// type what is missing).
    Type(Sel, String),
    /// Tap a slider at this value (0–100).
    Slide(Sel, u8),
    Back,
    Home,
    /// Finish, with an answer for information-retrieval tasks.
    Complete(Option<String>),
}

/// Shorthands for plans.
pub fn tap(id: &str) -> PlanStep {
    PlanStep::Tap(Sel::id(id))
}

pub fn tap_text(text: &str) -> PlanStep {
    PlanStep::Tap(Sel::text(text))
}

pub fn tap_row(id: &str, text: &str) -> PlanStep {
    PlanStep::Tap(Sel::row(id, text))
}

pub fn type_into(id: &str, text: &str) -> PlanStep {
    PlanStep::Type(Sel::id(id), text.to_string())
}

pub fn complete() -> PlanStep {
    PlanStep::Complete(None)
}

pub fn answer(a: &str) -> PlanStep {
    PlanStep::Complete(Some(a.to_string()))
}

/// A point inside `target` that no other clickable element drawn after it covers (a floating
/// button over a row's end, a switch inside a row), in normalised coordinates of a `w` x `h`
/// screen: the centre when it is free, else the first free point of a 5x3 grid. `None` when it
/// is covered everywhere.
fn visible_point(tree: &[UiElement], target: &UiElement, w: u32, h: u32) -> Option<Point> {
    let idx = tree.iter().position(|e| std::ptr::eq(e, target))?;
    let covers: Vec<_> = tree[idx + 1..]
        .iter()
        .filter(|e| {
            (e.clickable || e.long_clickable) && e.bounds.intersect(&target.bounds).is_some()
        })
        .map(|e| e.bounds)
        .collect();
    let b = target.bounds;
    let mut candidates = vec![b.center()];
    for fy in [0.5, 0.3, 0.7] {
        for fx in [0.5, 0.3, 0.15, 0.7, 0.85] {
            candidates.push((
                b.left + (b.width() as f32 * fx) as i32,
                b.top + (b.height() as f32 * fy) as i32,
            ));
        }
    }
    candidates
        .into_iter()
        .find(|(x, y)| !covers.iter().any(|c| c.contains(*x, *y)))
        .map(|(x, y)| Point::from_pixels(x as f32 + 0.5, y as f32 + 0.5, w, h))
}

#[derive(Clone, Debug, Default)]
struct Search {
    direction: Option<ScrollDirection>,
    flips: u32,
    last: Vec<String>,
}

/// The oracle's per-episode state.
#[derive(Clone, Debug, Default)]
pub struct Oracle {
    plan: Vec<PlanStep>,
    pc: usize,
    search: Search,
    /// Why the oracle gave up, when it did.
    pub failure: Option<String>,
}

const PERMISSION_ALLOW: &str = "permission_allow_button";

impl Oracle {
    pub fn new(plan: Vec<PlanStep>) -> Oracle {
        Oracle {
            plan,
            ..Oracle::default()
        }
    }

    /// The next action for this observation.
    pub fn act(&mut self, obs: &Observation) -> Action {
        let tree = obs.elements();
        let (w, h) = (obs.width(), obs.height());
        let click = |e: &UiElement| {
            let p = visible_point(tree, e, w, h).unwrap_or_else(|| e.bounds.center_point(w, h));
            Action::click(p.x, p.y)
        };
        // The system interrupts first: a loading screen, a permission prompt, a pop-up.
        if tree
            .iter()
            .any(|e| e.class == "android.widget.ProgressBar" && e.content_desc == "Loading")
        {
            return Action::Wait;
        }
        let Some(step) = self.plan.get(self.pc).cloned() else {
            return Action::Complete { answer: None };
        };
        let target = match &step {
            PlanStep::Tap(s)
            | PlanStep::LongPress(s)
            | PlanStep::Type(s, _)
            | PlanStep::Slide(s, _) => Some(s.clone()),
            _ => None,
        };
        let find = |sel: &Sel, want: fn(&UiElement) -> bool| -> Option<&UiElement> {
            tree.iter().rev().find(|e| sel.matches(e) && want(e))
        };
        let targeted = target
            .as_ref()
            .and_then(|s| find(s, UiElement::is_interactive))
            .is_some();
        if !targeted {
            if let Some(allow) = tree.iter().find(|e| e.short_id() == PERMISSION_ALLOW) {
                return click(allow);
            }
            if let Some(no) = tree
                .iter()
                .find(|e| e.package == "android" && e.resource_id == "android:id/button2")
            {
                return click(no);
            }
        }
        match step {
            PlanStep::Open(app) => {
                self.advance();
                Action::OpenApp {
                    app: app.name().to_string(),
                }
            }
            PlanStep::Back => {
                self.advance();
                Action::NavigateBack
            }
            PlanStep::Home => {
                self.advance();
                Action::NavigateHome
            }
            PlanStep::Complete(answer) => Action::Complete { answer },
            PlanStep::Tap(sel) => match find(&sel, |e| e.clickable && e.enabled) {
                Some(e) => {
                    self.advance();
                    click(e)
                }
                None => self.search(tree, &sel),
            },
            PlanStep::LongPress(sel) => match find(&sel, |e| e.long_clickable) {
                Some(e) => {
                    self.advance();
                    let p =
                        visible_point(tree, e, w, h).unwrap_or_else(|| e.bounds.center_point(w, h));
                    Action::LongPress { x: p.x, y: p.y }
                }
                None => self.search(tree, &sel),
            },
            PlanStep::Slide(sel, value) => match find(&sel, |e| e.clickable) {
                Some(e) => {
                    self.advance();
                    let b = e.bounds;
                    let x = b.left as f32 + b.width() as f32 * f32::from(value.min(100)) / 100.0;
                    let x = x.clamp(b.left as f32, (b.right - 1) as f32);
                    let (_, cy) = b.center();
                    Action::click(x / w as f32, (cy as f32 + 0.5) / h as f32)
                }
                None => self.search(tree, &sel),
            },
            PlanStep::Type(sel, text) => match find(&sel, |e| e.editable) {
                Some(e) if !e.focused => click(e),
                Some(e) if e.text == text => {
                    self.advance();
                    self.act(obs)
                }
                Some(e) if text.starts_with(&e.text) => {
                    let rest = text[e.text.len()..].to_string();
                    self.advance();
                    Action::InputText { text: rest }
                }
                Some(e) => {
                    let clear = format!("{}_clear", e.short_id());
                    match tree.iter().find(|c| c.short_id() == clear) {
                        Some(c) => click(c),
                        None => {
                            self.fail(format!("field {sel:?} holds {:?}, no clear button", e.text))
                        }
                    }
                }
                None => self.search(tree, &sel),
            },
        }
    }

    fn advance(&mut self) {
        self.pc += 1;
        self.search = Search::default();
    }

    fn fail(&mut self, why: String) -> Action {
        self.failure = Some(why);
        Action::Impossible
    }

    /// The target is not on screen: hide the keyboard, then scroll down, then up.
    fn search(&mut self, tree: &[UiElement], sel: &Sel) -> Action {
        if tree.iter().any(|e| e.editable && e.focused) && self.search.direction.is_none() {
            // The keyboard may cover it; Back hides the keyboard (and keeps the draft).
            self.search.flips = 0;
            self.search.direction = Some(ScrollDirection::Down);
            self.search.last = Vec::new();
            return Action::NavigateBack;
        }
        if !tree.iter().any(|e| e.scrollable) {
            return self.fail(format!("{sel:?} is not on screen and nothing scrolls"));
        }
        let labels: Vec<String> = tree.iter().map(|e| e.label().to_string()).collect();
        let dir = match self.search.direction {
            None => ScrollDirection::Down,
            Some(d) if labels == self.search.last => {
                if self.search.flips >= 1 {
                    return self.fail(format!("{sel:?} not found in the list"));
                }
                self.search.flips += 1;
                d.opposite()
            }
            Some(d) => d,
        };
        self.search.direction = Some(dir);
        self.search.last = labels;
        Action::scroll(dir)
    }
}
