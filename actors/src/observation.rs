//! What an agent sees at one step: a screenshot and, where the backend has one, the UI tree
//! (the elements uiautomator would dump: text, content description, resource id, class,
//! bounds and state flags).
//!
//! Screenshots are shared through an `Arc`, so an observation can be handed from worker to
//! memory to inference to recorder without copying pixels.

use std::sync::Arc;

use image::RgbaImage;
use serde::{Deserialize, Serialize};

use crate::action::Point;

/// An element's bounds in screen pixels, as uiautomator reports them: `[left, top][right,
/// bottom]`, right and bottom exclusive.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Bounds {
    pub left: i32,
    pub top: i32,
    pub right: i32,
    pub bottom: i32,
}

impl Bounds {
    pub fn new(left: i32, top: i32, right: i32, bottom: i32) -> Bounds {
        Bounds {
            left,
            top,
            right,
            bottom,
        }
    }

    pub fn from_xywh(x: i32, y: i32, w: i32, h: i32) -> Bounds {
        Bounds::new(x, y, x + w, y + h)
    }

    pub fn width(&self) -> i32 {
        self.right - self.left
    }

    pub fn height(&self) -> i32 {
        self.bottom - self.top
    }

    pub fn is_empty(&self) -> bool {
        self.width() <= 0 || self.height() <= 0
    }

    pub fn center(&self) -> (i32, i32) {
        ((self.left + self.right) / 2, (self.top + self.bottom) / 2)
    }

    /// The centre in normalised coordinates of a `width` x `height` screen.
    pub fn center_point(&self, width: u32, height: u32) -> Point {
        let (cx, cy) = self.center();
        Point::from_pixels(cx as f32 + 0.5, cy as f32 + 0.5, width, height)
    }

    pub fn contains(&self, x: i32, y: i32) -> bool {
        x >= self.left && x < self.right && y >= self.top && y < self.bottom
    }

    /// Whether `other` lies entirely inside these bounds.
    pub fn contains_bounds(&self, other: &Bounds) -> bool {
        other.left >= self.left
            && other.top >= self.top
            && other.right <= self.right
            && other.bottom <= self.bottom
    }

    pub fn intersect(&self, other: &Bounds) -> Option<Bounds> {
        let b = Bounds::new(
            self.left.max(other.left),
            self.top.max(other.top),
            self.right.min(other.right),
            self.bottom.min(other.bottom),
        );
        (!b.is_empty()).then_some(b)
    }

    pub fn area(&self) -> i64 {
        if self.is_empty() {
            0
        } else {
            self.width() as i64 * self.height() as i64
        }
    }

    /// Intersection over union with another box (0 when either is empty).
    pub fn iou(&self, other: &Bounds) -> f32 {
        let inter = self.intersect(other).map_or(0, |b| b.area());
        let union = self.area() + other.area() - inter;
        if union <= 0 {
            0.0
        } else {
            inter as f32 / union as f32
        }
    }

    /// The uiautomator string form, `[l,t][r,b]`.
    pub fn to_uiautomator(&self) -> String {
        format!(
            "[{},{}][{},{}]",
            self.left, self.top, self.right, self.bottom
        )
    }

    /// Parses the uiautomator string form, `[l,t][r,b]`.
    pub fn parse_uiautomator(s: &str) -> Option<Bounds> {
        let nums: Vec<i32> = s
            .split(|c: char| !(c.is_ascii_digit() || c == '-'))
            .filter(|p| !p.is_empty())
            .map(str::parse)
            .collect::<Result<_, _>>()
            .ok()?;
        match nums.as_slice() {
            [l, t, r, b] => Some(Bounds::new(*l, *t, *r, *b)),
            _ => None,
        }
    }
}

/// An axis-aligned box in normalised (0..1) screen coordinates: what evaluation rules and the
/// reward test clicks against.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct NormBox {
    pub left: f32,
    pub top: f32,
    pub right: f32,
    pub bottom: f32,
}

impl NormBox {
    pub fn new(left: f32, top: f32, right: f32, bottom: f32) -> NormBox {
        NormBox {
            left,
            top,
            right,
            bottom,
        }
    }

    /// From pixel bounds on a `width` x `height` screen.
    pub fn from_bounds(b: &Bounds, width: u32, height: u32) -> NormBox {
        let (w, h) = (width.max(1) as f32, height.max(1) as f32);
        NormBox::new(
            b.left as f32 / w,
            b.top as f32 / h,
            b.right as f32 / w,
            b.bottom as f32 / h,
        )
    }

    /// The box a finger path sweeps (its two ends as opposite corners).
    pub fn spanned(a: Point, b: Point) -> NormBox {
        NormBox::new(a.x.min(b.x), a.y.min(b.y), a.x.max(b.x), a.y.max(b.y))
    }

    /// Both edges belong to the box (ScreenSpot's inclusive test, used by evaluation).
    pub fn contains(&self, p: Point) -> bool {
        (self.left..=self.right).contains(&p.x) && (self.top..=self.bottom).contains(&p.y)
    }

    /// Right and bottom edges excluded, as pixel bounds are (the reward's R_point).
    pub fn contains_half_open(&self, p: Point) -> bool {
        self.left <= p.x && p.x < self.right && self.top <= p.y && p.y < self.bottom
    }

    /// The area, 0 for an inverted box, at most 1.
    pub fn area(&self) -> f32 {
        ((self.right - self.left).max(0.0) * (self.bottom - self.top).max(0.0)).min(1.0)
    }

    /// Intersection over union; 0 for disjoint or degenerate boxes.
    pub fn iou(&self, other: &NormBox) -> f64 {
        let inter = NormBox::new(
            self.left.max(other.left),
            self.top.max(other.top),
            self.right.min(other.right),
            self.bottom.min(other.bottom),
        )
        .area() as f64;
        let union = self.area() as f64 + other.area() as f64 - inter;
        if union <= 0.0 {
            0.0
        } else {
            inter / union
        }
    }
}

/// One node of the UI tree, flattened (as uiautomator lists it, in drawing order).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct UiElement {
    /// Visible text, empty when none.
    #[serde(default)]
    pub text: String,
    /// Accessibility label (icons carry theirs here).
    #[serde(default)]
    pub content_desc: String,
    /// `package:id/name`, or empty.
    #[serde(default)]
    pub resource_id: String,
    /// Android widget class (`android.widget.Button`, …).
    pub class: String,
    /// The app that draws this element (`com.android.settings`, …).
    #[serde(default)]
    pub package: String,
    pub bounds: Bounds,
    #[serde(default)]
    pub clickable: bool,
    #[serde(default)]
    pub long_clickable: bool,
    #[serde(default)]
    pub scrollable: bool,
    #[serde(default)]
    pub editable: bool,
    #[serde(default)]
    pub checkable: bool,
    #[serde(default)]
    pub checked: bool,
    #[serde(default)]
    pub focused: bool,
    #[serde(default = "default_true")]
    pub enabled: bool,
}

fn default_true() -> bool {
    true
}

impl UiElement {
    /// The element's label: its text, else its content description.
    pub fn label(&self) -> &str {
        if self.text.is_empty() {
            &self.content_desc
        } else {
            &self.text
        }
    }

    /// Whether an action can target it.
    pub fn is_interactive(&self) -> bool {
        self.enabled && (self.clickable || self.long_clickable || self.scrollable || self.editable)
    }

    /// The resource id without its package prefix (`contacts:id/save` -> `save`).
    pub fn short_id(&self) -> &str {
        self.resource_id
            .rsplit_once('/')
            .map_or(self.resource_id.as_str(), |(_, id)| id)
    }
}

/// A shared screenshot.
pub type Screenshot = Arc<RgbaImage>;

/// What the agent observes at one step.
#[derive(Clone, Debug)]
pub struct Observation {
    pub screenshot: Screenshot,
    /// The UI tree, when the backend provides one.
    pub ui: Option<Arc<Vec<UiElement>>>,
    /// The foreground app's package, when known.
    pub foreground: Option<String>,
    /// Milliseconds of device time since the episode started.
    pub time_ms: u64,
}

impl Observation {
    pub fn width(&self) -> u32 {
        self.screenshot.width()
    }

    pub fn height(&self) -> u32 {
        self.screenshot.height()
    }

    pub fn elements(&self) -> &[UiElement] {
        self.ui.as_deref().map_or(&[], Vec::as_slice)
    }

    /// All visible text on the screen, in tree order (for prompts, probes and screen checks).
    pub fn screen_text(&self) -> Vec<String> {
        self.elements()
            .iter()
            .map(|e| e.label().to_string())
            .filter(|t| !t.is_empty())
            .collect()
    }

    /// A compact text rendering of the interactive elements, one per line, for prompts and
    /// logs: `[3] Button "Save" (0.91, 0.06)`.
    pub fn describe_ui(&self) -> String {
        let (w, h) = (self.width(), self.height());
        let mut out = String::new();
        for (i, e) in self.elements().iter().enumerate() {
            if !e.is_interactive() && e.label().is_empty() {
                continue;
            }
            let c = e.bounds.center_point(w, h);
            let class = e.class.rsplit('.').next().unwrap_or(&e.class);
            out.push_str(&format!(
                "[{i}] {class} {:?} ({:.2}, {:.2})",
                e.label(),
                c.x,
                c.y
            ));
            if e.checkable {
                out.push_str(if e.checked { " on" } else { " off" });
            }
            out.push('\n');
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bounds_geometry() {
        let a = Bounds::new(0, 0, 10, 10);
        let b = Bounds::new(5, 5, 15, 15);
        assert_eq!(a.intersect(&b), Some(Bounds::new(5, 5, 10, 10)));
        assert!((a.iou(&b) - 25.0 / 175.0).abs() < 1e-6);
        assert!(a.contains(0, 0) && !a.contains(10, 5));
        assert_eq!(
            Bounds::new(0, 0, 10, 10).iou(&Bounds::new(20, 20, 30, 30)),
            0.0
        );
    }

    #[test]
    fn uiautomator_bounds_round_trip() {
        let b = Bounds::new(12, 340, 1068, 512);
        assert_eq!(b.to_uiautomator(), "[12,340][1068,512]");
        assert_eq!(Bounds::parse_uiautomator(&b.to_uiautomator()), Some(b));
        assert_eq!(Bounds::parse_uiautomator("[1,2][3]"), None);
    }
}
