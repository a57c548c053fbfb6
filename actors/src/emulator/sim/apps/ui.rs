//! SimWorld's widget layer: apps describe a screen with a [`ScreenBuilder`] (app bar, tabs,
//! rows of a scrollable list, fields, buttons, a floating action button), and the builder lays
//! it out, producing at once the display list the painter draws and the UI tree the agent
//! reads. Because both come from the same widgets, the tree says exactly what is drawn.
//!
//! Layout is Android-like at 1080 px width and scales with the screen. Per-instance
//! [`Jitter`] shifts paddings and row heights, so coordinates cannot be memorised across
//! instances. Lists scroll by whole rows: a row is drawn and listed only when it fits the
//! viewport entirely.

mod widgets;

use crate::observation::{Bounds, UiElement};

use super::Ev;
use crate::emulator::sim::render::{Color, DrawCmd, Icon, Painter, RectF};

/// Colours of the SimWorld theme (Material-like, light and dark).
#[derive(Clone, Copy, Debug)]
pub struct Theme {
    pub background: Color,
    pub surface: Color,
    pub primary: Color,
    pub on_primary: Color,
    pub text: Color,
    pub text_secondary: Color,
    pub divider: Color,
    pub field: Color,
    pub accent: Color,
    pub danger: Color,
}

impl Theme {
    pub fn light() -> Theme {
        Theme {
            background: Color(250, 250, 252),
            surface: Color(255, 255, 255),
            primary: Color(26, 115, 232),
            on_primary: Color(255, 255, 255),
            text: Color(32, 33, 36),
            text_secondary: Color(95, 99, 104),
            divider: Color(218, 220, 224),
            field: Color(241, 243, 244),
            accent: Color(52, 168, 83),
            danger: Color(217, 48, 37),
        }
    }

    pub fn dark() -> Theme {
        Theme {
            background: Color(32, 33, 36),
            surface: Color(48, 49, 52),
            primary: Color(138, 180, 248),
            on_primary: Color(32, 33, 36),
            text: Color(232, 234, 237),
            text_secondary: Color(189, 193, 198),
            divider: Color(95, 99, 104),
            field: Color(60, 64, 67),
            accent: Color(129, 201, 149),
            danger: Color(242, 139, 130),
        }
    }
}

/// Seeded per-instance layout perturbations, in pixels at 1080 px width.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Jitter {
    /// Extra height of the app bar.
    pub bar: i32,
    /// Extra height of every list row.
    pub row: i32,
    /// Extra horizontal padding.
    pub side: i32,
    /// Extra space above the first row.
    pub top: i32,
}

/// What a widget does when acted on.
#[derive(Clone, Debug, PartialEq)]
pub enum Handler {
    /// Fire an event.
    Ev(Ev),
    /// A slider: the tap's horizontal position sets a value in 0..=100.
    Slider(SliderTarget),
}

/// The values sliders set.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SliderTarget {
    Brightness,
    RingVolume,
}

/// One laid-out widget: its UI-tree element and its handlers.
#[derive(Clone, Debug)]
pub struct Widget {
    pub element: UiElement,
    pub on_click: Option<Handler>,
    pub on_long_press: Option<Ev>,
}

/// A finished screen: the display list and the widgets (drawing order).
#[derive(Clone, Debug)]
pub struct Screen {
    pub background: Color,
    pub cmds: Vec<DrawCmd>,
    pub widgets: Vec<Widget>,
    /// The scroll container, when the content overflows its viewport.
    pub scroll: Option<ScrollInfo>,
}

/// Where a screen's list can scroll.
#[derive(Clone, Debug, PartialEq)]
pub struct ScrollInfo {
    /// The key under which [`crate::emulator::sim::state::UiState`] keeps this list's offset.
    pub key: String,
    pub viewport: Bounds,
    /// First visible row.
    pub first: usize,
    pub rows: usize,
    /// The smallest first-row index that shows the last row.
    pub max_first: usize,
    /// How many rows fit from the current first.
    pub visible: usize,
}

/// A row of the scrollable content, in row-local coordinates.
struct Row {
    height: i32,
    cmds: Vec<DrawCmd>,
    widgets: Vec<Widget>,
}

/// Sizes at the screen's scale.
#[derive(Clone, Copy, Debug)]
pub struct Metrics {
    pub scale: f32,
    pub width: i32,
    pub height: i32,
    pub status_bar: i32,
    pub nav_bar: i32,
    pub keyboard: i32,
}

impl Metrics {
    pub fn new(width: u32, height: u32) -> Metrics {
        let scale = width as f32 / 1080.0;
        let px = |v: f32| (v * scale).round() as i32;
        Metrics {
            scale,
            width: width as i32,
            height: height as i32,
            status_bar: px(84.0),
            nav_bar: px(54.0),
            keyboard: (height as f32 * 0.36).round() as i32,
        }
    }

    pub fn px(&self, v: f32) -> i32 {
        (v * self.scale).round() as i32
    }

    pub fn font(&self, v: f32) -> f32 {
        (v * self.scale).round().max(6.0)
    }
}

/// Builds one screen. Fixed chrome (app bar, tabs, FAB, bottom buttons) is placed directly;
/// rows go into the scrollable content.
pub struct ScreenBuilder<'a> {
    pub m: Metrics,
    pub theme: Theme,
    pub jitter: Jitter,
    painter: &'a Painter,
    package: String,
    cmds: Vec<DrawCmd>,
    widgets: Vec<Widget>,
    bottom_cmds: Vec<DrawCmd>,
    bottom_widgets: Vec<Widget>,
    rows: Vec<Row>,
    /// Top of the content area (below the app bar and tabs).
    content_top: i32,
    /// Space reserved at the bottom of the content area (bottom buttons, tab bars).
    bottom_reserved: i32,
    /// The soft keyboard is up: the content viewport ends above it, fixed bottom chrome is
    /// hidden under it.
    keyboard: bool,
}

/// A resource id under the app's package: `com.android.contacts:id/save`.
pub fn rid(package: &str, id: &str) -> String {
    if id.is_empty() || id.contains(":id/") {
        id.to_string()
    } else {
        format!("{package}:id/{id}")
    }
}

pub(crate) fn element(class: &str, package: &str, id: &str, bounds: Bounds) -> UiElement {
    UiElement {
        text: String::new(),
        content_desc: String::new(),
        resource_id: rid(package, id),
        class: class.to_string(),
        package: package.to_string(),
        bounds,
        clickable: false,
        long_clickable: false,
        scrollable: false,
        editable: false,
        checkable: false,
        checked: false,
        focused: false,
        enabled: true,
    }
}

pub(crate) fn rectf(b: Bounds) -> RectF {
    RectF {
        x: b.left as f32,
        y: b.top as f32,
        w: b.width() as f32,
        h: b.height() as f32,
    }
}

fn translate(cmd: &DrawCmd, dy: f32) -> DrawCmd {
    let mut c = cmd.clone();
    match &mut c {
        DrawCmd::Fill { rect, .. } | DrawCmd::Stroke { rect, .. } | DrawCmd::Icon { rect, .. } => {
            rect.y += dy
        }
        DrawCmd::Circle { cy, .. } => *cy += dy,
        DrawCmd::Text { y, .. } => *y += dy,
    }
    c
}

fn shift(b: Bounds, dy: i32) -> Bounds {
    Bounds::new(b.left, b.top + dy, b.right, b.bottom + dy)
}

/// Options of a list row.
#[derive(Clone, Debug, Default)]
pub struct Item<'t> {
    pub id: &'t str,
    pub title: &'t str,
    pub subtitle: Option<&'t str>,
    pub icon: Option<Icon>,
    /// Text at the row's right end (a time, an amount).
    pub trailing: Option<&'t str>,
    pub on_click: Option<Ev>,
    pub on_long_press: Option<Ev>,
    pub selected: bool,
}

impl<'a> ScreenBuilder<'a> {
    pub fn new(
        painter: &'a Painter,
        m: Metrics,
        theme: Theme,
        jitter: Jitter,
        package: &str,
        keyboard: bool,
    ) -> ScreenBuilder<'a> {
        ScreenBuilder {
            content_top: m.status_bar,
            m,
            theme,
            jitter,
            painter,
            package: package.to_string(),
            cmds: Vec::new(),
            widgets: Vec::new(),
            bottom_cmds: Vec::new(),
            bottom_widgets: Vec::new(),
            rows: Vec::new(),
            bottom_reserved: 0,
            keyboard,
        }
    }

    pub fn package(&self) -> &str {
        &self.package
    }

    pub fn painter(&self) -> &Painter {
        self.painter
    }

    fn side(&self) -> i32 {
        self.m.px(48.0) + self.m.px(self.jitter.side as f32)
    }

    /// Height in pixels of a text line at `size` (unscaled points).
    pub fn line(&self, size: f32) -> i32 {
        self.painter.line_height(self.m.font(size)).ceil() as i32
    }

    /// A text command whose line box starts at (x, y), clipped to `max_w`; returns the bounds
    /// of what is drawn.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn text_cmd(
        &self,
        x: i32,
        y: i32,
        size: f32,
        color: Color,
        bold: bool,
        text: &str,
        max_w: i32,
    ) -> (DrawCmd, Bounds) {
        let size = self.m.font(size);
        let fitted = self.painter.fit(text, size, bold, Some(max_w as f32));
        let w = self.painter.measure(&fitted, size, bold).ceil() as i32;
        let h = self.painter.line_height(size).ceil() as i32;
        (
            DrawCmd::Text {
                x: x as f32,
                y: y as f32,
                size,
                color,
                bold,
                text: text.to_string(),
                max_width: Some(max_w as f32),
            },
            Bounds::from_xywh(x, y, w, h),
        )
    }

    /// Sets where the content starts (screens without an app bar).
    pub fn content_from(&mut self, y: i32) {
        self.content_top = y;
    }

    /// Lays out the content rows from row `first` (clamped), and returns the screen.
    pub fn finish(mut self, scroll_key: &str, first: usize) -> Screen {
        let t = self.theme;
        let top = self.content_top + self.m.px(self.jitter.top as f32);
        let bottom = if self.keyboard {
            self.m.height - self.m.keyboard
        } else {
            self.m.height - self.m.nav_bar - self.bottom_reserved
        };
        let viewport = Bounds::new(0, top, self.m.width, bottom);
        let avail = viewport.height();
        let heights: Vec<i32> = self.rows.iter().map(|r| r.height).collect();
        let total: i32 = heights.iter().sum();
        // The smallest first row from which the rest fits.
        let mut max_first = heights.len();
        let mut acc = 0;
        while max_first > 0 && acc + heights[max_first - 1] <= avail {
            acc += heights[max_first - 1];
            max_first -= 1;
        }
        let overflow = total > avail;
        let first = if overflow { first.min(max_first) } else { 0 };
        let mut y = top;
        let mut visible = 0;
        let mut content_cmds = Vec::new();
        let mut content_widgets = Vec::new();
        for row in self.rows.iter().skip(first) {
            if y + row.height > bottom {
                break;
            }
            content_cmds.extend(row.cmds.iter().map(|c| translate(c, y as f32)));
            content_widgets.extend(row.widgets.iter().map(|w| {
                let mut w = w.clone();
                w.element.bounds = shift(w.element.bounds, y);
                w
            }));
            y += row.height;
            visible += 1;
        }
        let mut cmds = Vec::with_capacity(self.cmds.len() + content_cmds.len() + 8);
        let mut widgets = Vec::with_capacity(self.widgets.len() + content_widgets.len() + 4);
        let scroll = overflow.then(|| ScrollInfo {
            key: scroll_key.to_string(),
            viewport,
            first,
            rows: heights.len(),
            max_first,
            visible,
        });
        if let Some(s) = &scroll {
            let mut e = element(
                "androidx.recyclerview.widget.RecyclerView",
                &self.package,
                "list",
                s.viewport,
            );
            e.scrollable = true;
            widgets.push(Widget {
                element: e,
                on_click: None,
                on_long_press: None,
            });
            // A scrollbar thumb shows where in the list the viewport is.
            let thumb_h = (avail as f32 * visible as f32 / heights.len().max(1) as f32) as i32;
            let thumb_y = top + (avail as f32 * first as f32 / heights.len().max(1) as f32) as i32;
            content_cmds.push(DrawCmd::Fill {
                rect: rectf(Bounds::new(
                    self.m.width - 12,
                    thumb_y,
                    self.m.width - 4,
                    thumb_y + thumb_h.max(24),
                )),
                color: t.divider,
                radius: 4.0,
            });
        }
        cmds.append(&mut content_cmds);
        widgets.append(&mut content_widgets);
        // Chrome is drawn over the content.
        cmds.append(&mut self.cmds);
        widgets.append(&mut self.widgets);
        cmds.append(&mut self.bottom_cmds);
        widgets.append(&mut self.bottom_widgets);
        Screen {
            background: t.background,
            cmds,
            widgets,
            scroll,
        }
    }
}

/// Greedy word wrap to `max_w` pixels (a word longer than a line is truncated by the painter).
pub fn wrap(painter: &Painter, text: &str, size: f32, bold: bool, max_w: f32) -> Vec<String> {
    let mut lines = Vec::new();
    for para in text.split('\n') {
        let mut line = String::new();
        for word in para.split_whitespace() {
            let candidate = if line.is_empty() {
                word.to_string()
            } else {
                format!("{line} {word}")
            };
            if painter.measure(&candidate, size, bold) <= max_w || line.is_empty() {
                line = candidate;
            } else {
                lines.push(std::mem::take(&mut line));
                line = word.to_string();
            }
        }
        lines.push(line);
    }
    while lines.len() > 1 && lines.last().is_some_and(String::is_empty) {
        lines.pop();
    }
    lines
}
