//! The widgets apps build screens from: app bar, tabs, list rows (with a switch, a toggle),
//! text fields, sections, paragraphs, label/value details, buttons, sliders, empty states, chat
//! bubbles, icon grids, a floating action button and a bottom bar.

use crate::observation::{Bounds, UiElement};

use super::super::Ev;
use super::{element, rectf, wrap, Handler, Item, Row, ScreenBuilder, SliderTarget, Widget};
use crate::emulator::sim::render::{Color, DrawCmd, Icon};

impl ScreenBuilder<'_> {
    /// The top app bar: optional back arrow, a title, action icons at the right.
    pub fn app_bar(&mut self, title: &str, back: bool, actions: &[(Icon, &str, &str, Ev)]) {
        let t = self.theme;
        let h = self.m.px(168.0) + self.m.px(self.jitter.bar as f32);
        let top = self.m.status_bar;
        let bar = Bounds::new(0, top, self.m.width, top + h);
        self.cmds.push(DrawCmd::Fill {
            rect: rectf(bar),
            color: t.surface,
            radius: 0.0,
        });
        self.cmds.push(DrawCmd::Fill {
            rect: rectf(Bounds::new(0, bar.bottom - 2, self.m.width, bar.bottom)),
            color: t.divider,
            radius: 0.0,
        });
        let icon = self.m.px(132.0);
        let mut x = self.m.px(24.0);
        if back {
            let b = Bounds::from_xywh(x, top + (h - icon) / 2, icon, icon);
            self.icon_button(
                b,
                Icon::Back,
                "Navigate up",
                "navigate_up",
                Ev::Back,
                t.text,
            );
            x += icon + self.m.px(12.0);
        } else {
            x = self.side();
        }
        let mut right = self.m.width - self.m.px(24.0);
        for (ic, desc, id, ev) in actions.iter().rev() {
            let b = Bounds::from_xywh(right - icon, top + (h - icon) / 2, icon, icon);
            self.icon_button(b, *ic, desc, id, ev.clone(), t.text);
            right -= icon + self.m.px(8.0);
        }
        let ty = top + (h - self.line(60.0)) / 2;
        let (cmd, tb) = self.text_cmd(x, ty, 60.0, t.text, true, title, right - x);
        self.cmds.push(cmd);
        let mut e = element("android.widget.TextView", &self.package, "title", tb);
        e.text = title.to_string();
        self.push_fixed(e, None, None);
        self.content_top = bar.bottom;
    }

    fn icon_button(&mut self, b: Bounds, icon: Icon, desc: &str, id: &str, ev: Ev, color: Color) {
        let pad = b.width() / 4;
        self.cmds.push(DrawCmd::Icon {
            rect: rectf(Bounds::new(
                b.left + pad,
                b.top + pad,
                b.right - pad,
                b.bottom - pad,
            )),
            icon,
            color,
        });
        let mut e = element("android.widget.ImageButton", &self.package, id, b);
        e.content_desc = desc.to_string();
        e.clickable = true;
        self.push_fixed(e, Some(Handler::Ev(ev)), None);
    }

    fn push_fixed(&mut self, element: UiElement, on_click: Option<Handler>, long: Option<Ev>) {
        self.widgets.push(Widget {
            element,
            on_click,
            on_long_press: long,
        });
    }

    /// A row of tabs under the app bar; `selected` marks the current one.
    pub fn tabs(&mut self, tabs: &[(&str, &str, bool, Ev)]) {
        let t = self.theme;
        let h = self.m.px(132.0);
        let top = self.content_top;
        let n = tabs.len().max(1) as i32;
        let w = self.m.width / n;
        self.cmds.push(DrawCmd::Fill {
            rect: rectf(Bounds::new(0, top, self.m.width, top + h)),
            color: t.surface,
            radius: 0.0,
        });
        for (i, (label, id, selected, ev)) in tabs.iter().enumerate() {
            let b = Bounds::new(i as i32 * w, top, (i as i32 + 1) * w, top + h);
            let color = if *selected {
                t.primary
            } else {
                t.text_secondary
            };
            let size = self.m.font(44.0);
            let tw = self.painter.measure(label, size, true).ceil() as i32;
            let x = b.left + ((w - tw) / 2).max(0);
            let y = top + (h - self.line(44.0)) / 2;
            let (cmd, _) = self.text_cmd(x, y, 44.0, color, true, label, w - self.m.px(8.0));
            self.cmds.push(cmd);
            if *selected {
                self.cmds.push(DrawCmd::Fill {
                    rect: rectf(Bounds::new(b.left, b.bottom - 8, b.right, b.bottom)),
                    color: t.primary,
                    radius: 4.0,
                });
            }
            let mut e = element("android.widget.TextView", &self.package, id, b);
            e.text = label.to_string();
            e.clickable = true;
            e.checkable = true;
            e.checked = *selected;
            self.push_fixed(e, Some(Handler::Ev(ev.clone())), None);
        }
        self.content_top = top + h;
    }

    /// A list row: optional leading icon, a title and subtitle, optional trailing text.
    pub fn item(&mut self, item: Item<'_>) {
        let t = self.theme;
        let two_lines = item.subtitle.is_some();
        let h =
            self.m.px(if two_lines { 190.0 } else { 156.0 }) + self.m.px(self.jitter.row as f32);
        let side = self.side();
        let mut cmds = Vec::new();
        if item.selected {
            cmds.push(DrawCmd::Fill {
                rect: rectf(Bounds::new(0, 0, self.m.width, h)),
                color: Color(210, 227, 252),
                radius: 0.0,
            });
        }
        let mut x = side;
        if let Some(icon) = item.icon {
            let s = self.m.px(84.0);
            let b = Bounds::from_xywh(x, (h - s) / 2, s, s);
            cmds.push(DrawCmd::Circle {
                cx: (b.left + s / 2) as f32,
                cy: (b.top + s / 2) as f32,
                r: s as f32 / 2.0,
                color: t.field,
            });
            let p = s / 5;
            cmds.push(DrawCmd::Icon {
                rect: rectf(Bounds::new(
                    b.left + p,
                    b.top + p,
                    b.right - p,
                    b.bottom - p,
                )),
                icon: if item.selected { Icon::Check } else { icon },
                color: t.primary,
            });
            x += s + self.m.px(36.0);
        }
        let mut right = self.m.width - side;
        if let Some(trailing) = item.trailing {
            let size = self.m.font(40.0);
            let tw = (self.painter.measure(trailing, size, false).ceil() as i32).min(right - x);
            let (cmd, _) = self.text_cmd(
                right - tw,
                (h - self.line(40.0)) / 2,
                40.0,
                t.text_secondary,
                false,
                trailing,
                tw + 2,
            );
            cmds.push(cmd);
            right -= tw + self.m.px(24.0);
        }
        let title_h = self.line(48.0);
        let sub_h = self.line(38.0);
        let block = if two_lines {
            title_h + self.m.px(8.0) + sub_h
        } else {
            title_h
        };
        let y0 = (h - block) / 2;
        let (cmd, _) = self.text_cmd(x, y0, 48.0, t.text, false, item.title, right - x);
        cmds.push(cmd);
        if let Some(sub) = item.subtitle {
            let (cmd, _) = self.text_cmd(
                x,
                y0 + title_h + self.m.px(8.0),
                38.0,
                t.text_secondary,
                false,
                sub,
                right - x,
            );
            cmds.push(cmd);
        }
        cmds.push(DrawCmd::Fill {
            rect: rectf(Bounds::new(side, h - 2, self.m.width - side, h)),
            color: t.divider,
            radius: 0.0,
        });
        let mut e = element(
            "android.widget.LinearLayout",
            &self.package,
            item.id,
            Bounds::new(0, 0, self.m.width, h),
        );
        e.text = item.title.to_string();
        e.content_desc = item.subtitle.unwrap_or_default().to_string();
        e.clickable = item.on_click.is_some();
        e.long_clickable = item.on_long_press.is_some();
        e.checked = item.selected;
        let widgets = vec![Widget {
            element: e,
            on_click: item.on_click.map(Handler::Ev),
            on_long_press: item.on_long_press,
        }];
        self.rows.push(Row {
            height: h,
            cmds,
            widgets,
        });
    }

    /// A list row ([`Item`]) with a switch at its right end that is a widget of its own
    /// (`switch_id`, checked when `on`, firing `ev`; its text is the row's title), as an alarm
    /// list has: tapping the row opens it, tapping the switch toggles it.
    pub fn item_switch(&mut self, item: Item<'_>, switch_id: &str, on: bool, ev: Ev) {
        let t = self.theme;
        let title = item.title.to_string();
        self.item(Item {
            trailing: None,
            ..item
        });
        let side = self.side();
        let (sw, sh) = (self.m.px(132.0), self.m.px(72.0));
        let sx = self.m.width - side - sw;
        let knob = sh - self.m.px(16.0);
        let gap = self.m.px(24.0);
        let pad = self.m.px(8.0);
        let package = self.package.clone();
        let Some(row) = self.rows.last_mut() else {
            return;
        };
        let h = row.height;
        let sy = (h - sh) / 2;
        // Keep the row's text clear of the switch.
        for c in &mut row.cmds {
            if let DrawCmd::Text {
                x,
                max_width: Some(w),
                ..
            } = c
            {
                *w = w.min((sx - gap) as f32 - *x);
            }
        }
        row.cmds.push(DrawCmd::Fill {
            rect: rectf(Bounds::from_xywh(sx, sy, sw, sh)),
            color: if on { t.primary } else { t.divider },
            radius: sh as f32 / 2.0,
        });
        let kx = if on { sx + sw - knob - pad } else { sx + pad };
        row.cmds.push(DrawCmd::Circle {
            cx: (kx + knob / 2) as f32,
            cy: (sy + sh / 2) as f32,
            r: knob as f32 / 2.0,
            color: Color(255, 255, 255),
        });
        let b = Bounds::new(
            sx - gap,
            sy - gap,
            (sx + sw + gap).min(self.m.width),
            sy + sh + gap,
        );
        let mut e = element("android.widget.Switch", &package, switch_id, b);
        // A bare switch draws no text: its label is the accessibility description.
        e.content_desc = title;
        e.clickable = true;
        e.checkable = true;
        e.checked = on;
        row.widgets.push(Widget {
            element: e,
            on_click: Some(Handler::Ev(ev)),
            on_long_press: None,
        });
    }

    /// A settings-style row with a switch at its right.
    pub fn toggle(&mut self, id: &str, title: &str, subtitle: Option<&str>, on: bool, ev: Ev) {
        let t = self.theme;
        let h = self.m.px(if subtitle.is_some() { 190.0 } else { 160.0 })
            + self.m.px(self.jitter.row as f32);
        let side = self.side();
        let sw = self.m.px(132.0);
        let sh = self.m.px(72.0);
        let sx = self.m.width - side - sw;
        let sy = (h - sh) / 2;
        let mut cmds = vec![DrawCmd::Fill {
            rect: rectf(Bounds::from_xywh(sx, sy, sw, sh)),
            color: if on { t.primary } else { t.divider },
            radius: sh as f32 / 2.0,
        }];
        let knob = sh - self.m.px(16.0);
        let kx = if on {
            sx + sw - knob - self.m.px(8.0)
        } else {
            sx + self.m.px(8.0)
        };
        cmds.push(DrawCmd::Circle {
            cx: (kx + knob / 2) as f32,
            cy: (sy + sh / 2) as f32,
            r: knob as f32 / 2.0,
            color: Color(255, 255, 255),
        });
        let title_h = self.line(48.0);
        let sub_h = self.line(38.0);
        let block = title_h + subtitle.map_or(0, |_| self.m.px(8.0) + sub_h);
        let y0 = (h - block) / 2;
        let max_w = sx - side - self.m.px(24.0);
        let (cmd, _) = self.text_cmd(side, y0, 48.0, t.text, false, title, max_w);
        cmds.push(cmd);
        if let Some(sub) = subtitle {
            let (cmd, _) = self.text_cmd(
                side,
                y0 + title_h + self.m.px(8.0),
                38.0,
                t.text_secondary,
                false,
                sub,
                max_w,
            );
            cmds.push(cmd);
        }
        let mut e = element(
            "android.widget.Switch",
            &self.package,
            id,
            Bounds::new(0, 0, self.m.width, h),
        );
        e.text = title.to_string();
        e.content_desc = subtitle.unwrap_or_default().to_string();
        e.clickable = true;
        e.checkable = true;
        e.checked = on;
        self.rows.push(Row {
            height: h,
            cmds,
            widgets: vec![Widget {
                element: e,
                on_click: Some(Handler::Ev(ev)),
                on_long_press: None,
            }],
        });
    }

    /// A labelled text field; tapping it focuses it (`Ev::Focus(id)`), and a focused non-empty
    /// field shows a clear button.
    pub fn field(&mut self, id: &str, label: &str, value: &str, focused: bool) {
        let t = self.theme;
        let side = self.side();
        let label_h = self.line(36.0);
        let box_h = self.m.px(140.0);
        let gap = self.m.px(12.0);
        let h = self.m.px(24.0) + label_h + gap + box_h + self.m.px(24.0);
        let top = self.m.px(24.0);
        let mut cmds = Vec::new();
        let (cmd, _) = self.text_cmd(
            side,
            top,
            36.0,
            if focused { t.primary } else { t.text_secondary },
            false,
            label,
            self.m.width - 2 * side,
        );
        cmds.push(cmd);
        let bx = Bounds::new(
            side,
            top + label_h + gap,
            self.m.width - side,
            top + label_h + gap + box_h,
        );
        cmds.push(DrawCmd::Fill {
            rect: rectf(bx),
            color: t.field,
            radius: 12.0,
        });
        cmds.push(DrawCmd::Stroke {
            rect: rectf(bx),
            color: if focused { t.primary } else { t.divider },
            radius: 12.0,
            width: if focused { 5.0 } else { 2.0 },
        });
        let clear = self.m.px(108.0);
        let inner_w = bx.width() - self.m.px(48.0) - if focused { clear } else { 0 };
        let ty = bx.top + (box_h - self.line(46.0)) / 2;
        let shown = if value.is_empty() && !focused {
            label
        } else {
            value
        };
        let color = if value.is_empty() {
            t.text_secondary
        } else {
            t.text
        };
        if !shown.is_empty() {
            let (cmd, tb) = self.text_cmd(
                bx.left + self.m.px(24.0),
                ty,
                46.0,
                color,
                false,
                shown,
                inner_w,
            );
            cmds.push(cmd);
            if focused {
                cmds.push(DrawCmd::Fill {
                    rect: rectf(Bounds::new(
                        tb.right + 2,
                        ty,
                        tb.right + 6,
                        ty + tb.height(),
                    )),
                    color: t.primary,
                    radius: 0.0,
                });
            }
        } else if focused {
            let x = bx.left + self.m.px(24.0);
            cmds.push(DrawCmd::Fill {
                rect: rectf(Bounds::new(x, ty, x + 4, ty + self.line(46.0))),
                color: t.primary,
                radius: 0.0,
            });
        }
        let mut widgets = Vec::new();
        let mut e = element("android.widget.EditText", &self.package, id, bx);
        e.text = value.to_string();
        e.content_desc = label.to_string();
        e.clickable = true;
        e.editable = true;
        e.focused = focused;
        widgets.push(Widget {
            element: e,
            on_click: Some(Handler::Ev(Ev::Focus(id.to_string()))),
            on_long_press: None,
        });
        if focused && !value.is_empty() {
            let cb = Bounds::new(
                bx.right - clear,
                bx.top + (box_h - clear) / 2,
                bx.right,
                bx.top + (box_h + clear) / 2,
            );
            let p = clear / 4;
            cmds.push(DrawCmd::Icon {
                rect: rectf(Bounds::new(
                    cb.left + p,
                    cb.top + p,
                    cb.right - p,
                    cb.bottom - p,
                )),
                icon: Icon::Close,
                color: t.text_secondary,
            });
            let mut e = element(
                "android.widget.ImageButton",
                &self.package,
                &format!("{id}_clear"),
                cb,
            );
            e.content_desc = format!("Clear {label}");
            e.clickable = true;
            widgets.push(Widget {
                element: e,
                on_click: Some(Handler::Ev(Ev::ClearField(id.to_string()))),
                on_long_press: None,
            });
        }
        self.rows.push(Row {
            height: h,
            cmds,
            widgets,
        });
    }

    /// A section header inside the content.
    pub fn section(&mut self, title: &str) {
        let t = self.theme;
        let h = self.m.px(112.0);
        let side = self.side();
        let (cmd, tb) = self.text_cmd(
            side,
            h - self.line(38.0) - self.m.px(16.0),
            38.0,
            t.primary,
            true,
            title,
            self.m.width - 2 * side,
        );
        let mut e = element("android.widget.TextView", &self.package, "", tb);
        e.text = title.to_string();
        self.rows.push(Row {
            height: h,
            cmds: vec![cmd],
            widgets: vec![Widget {
                element: e,
                on_click: None,
                on_long_press: None,
            }],
        });
    }

    /// Plain text lines inside the content (a detail view's value, a message).
    pub fn paragraph(&mut self, id: &str, text: &str, size: f32, bold: bool) {
        let t = self.theme;
        let side = self.side();
        let max_w = self.m.width - 2 * side;
        let lines = wrap(self.painter, text, self.m.font(size), bold, max_w as f32);
        let lh = self.line(size);
        let pad = self.m.px(16.0);
        let h = pad * 2 + lh * lines.len().max(1) as i32;
        let mut cmds = Vec::new();
        let mut widgets = Vec::new();
        for (i, line) in lines.iter().enumerate() {
            let (cmd, tb) =
                self.text_cmd(side, pad + lh * i as i32, size, t.text, bold, line, max_w);
            cmds.push(cmd);
            let mut e = element("android.widget.TextView", &self.package, id, tb);
            e.text = line.clone();
            widgets.push(Widget {
                element: e,
                on_click: None,
                on_long_press: None,
            });
        }
        self.rows.push(Row {
            height: h,
            cmds,
            widgets,
        });
    }

    /// A label/value pair in a detail view (`Phone` / `415-555-0134`).
    pub fn detail(&mut self, id: &str, label: &str, value: &str) {
        let t = self.theme;
        let side = self.side();
        let max_w = self.m.width - 2 * side;
        let lh = self.line(36.0);
        let vh = self.line(48.0);
        let h = self.m.px(32.0) + lh + self.m.px(8.0) + vh + self.m.px(24.0);
        let (c1, _) = self.text_cmd(
            side,
            self.m.px(32.0),
            36.0,
            t.text_secondary,
            false,
            label,
            max_w,
        );
        let (c2, vb) = self.text_cmd(
            side,
            self.m.px(40.0) + lh,
            48.0,
            t.text,
            false,
            value,
            max_w,
        );
        let mut e = element("android.widget.TextView", &self.package, id, vb);
        e.text = value.to_string();
        e.content_desc = label.to_string();
        self.rows.push(Row {
            height: h,
            cmds: vec![c1, c2],
            widgets: vec![Widget {
                element: e,
                on_click: None,
                on_long_press: None,
            }],
        });
    }

    /// A full-width button row inside the content.
    pub fn button(&mut self, id: &str, label: &str, ev: Ev, danger: bool) {
        let t = self.theme;
        let side = self.side();
        let bh = self.m.px(132.0);
        let h = bh + self.m.px(48.0);
        let b = Bounds::new(
            side,
            self.m.px(24.0),
            self.m.width - side,
            self.m.px(24.0) + bh,
        );
        let color = if danger { t.danger } else { t.primary };
        let mut cmds = vec![DrawCmd::Fill {
            rect: rectf(b),
            color,
            radius: bh as f32 / 2.0,
        }];
        let size = self.m.font(46.0);
        let tw = self.painter.measure(label, size, true).ceil() as i32;
        let x = b.left + ((b.width() - tw) / 2).max(self.m.px(24.0));
        let (cmd, _) = self.text_cmd(
            x,
            b.top + (bh - self.line(46.0)) / 2,
            46.0,
            t.on_primary,
            true,
            label,
            b.width() - self.m.px(48.0),
        );
        cmds.push(cmd);
        let mut e = element("android.widget.Button", &self.package, id, b);
        e.text = label.to_string();
        e.clickable = true;
        self.rows.push(Row {
            height: h,
            cmds,
            widgets: vec![Widget {
                element: e,
                on_click: Some(Handler::Ev(ev)),
                on_long_press: None,
            }],
        });
    }

    /// A slider row (0–100) with a label; a tap sets the value from its x position.
    pub fn slider(&mut self, id: &str, label: &str, value: u8, target: SliderTarget) {
        let t = self.theme;
        let side = self.side();
        let lh = self.line(48.0);
        let track_h = self.m.px(96.0);
        let h = self.m.px(32.0) + lh + track_h + self.m.px(24.0);
        let (cmd, _) = self.text_cmd(
            side,
            self.m.px(32.0),
            48.0,
            t.text,
            false,
            &format!("{label}: {value}%"),
            self.m.width - 2 * side,
        );
        let tb = Bounds::new(
            side,
            self.m.px(32.0) + lh,
            self.m.width - side,
            self.m.px(32.0) + lh + track_h,
        );
        let mid = tb.top + track_h / 2;
        // The track is inset by the thumb's radius so the thumb stays inside the bounds.
        let r = self.m.px(30.0);
        let (left, right) = (tb.left + r, tb.right - r);
        let filled =
            left + ((right - left) as f32 * f32::from(value.min(100)) / 100.0).round() as i32;
        let mut cmds = vec![
            cmd,
            DrawCmd::Fill {
                rect: rectf(Bounds::new(left, mid - 6, right, mid + 6)),
                color: t.divider,
                radius: 6.0,
            },
            DrawCmd::Fill {
                rect: rectf(Bounds::new(left, mid - 6, filled.max(left + 1), mid + 6)),
                color: t.primary,
                radius: 6.0,
            },
        ];
        cmds.push(DrawCmd::Circle {
            cx: filled as f32,
            cy: mid as f32,
            r: r as f32,
            color: t.primary,
        });
        let mut e = element("android.widget.SeekBar", &self.package, id, tb);
        // Android's SeekBar has no text; its value is in the accessibility label.
        e.content_desc = format!("{label} {value}%");
        e.clickable = true;
        self.rows.push(Row {
            height: h,
            cmds,
            widgets: vec![Widget {
                element: e,
                on_click: Some(Handler::Slider(target)),
                on_long_press: None,
            }],
        });
    }

    /// A centred message for an empty list.
    pub fn empty(&mut self, text: &str) {
        let t = self.theme;
        let h = self.m.px(300.0);
        let size = self.m.font(44.0);
        let tw = self.painter.measure(text, size, false).ceil() as i32;
        let x = ((self.m.width - tw) / 2).max(self.side());
        let (cmd, tb) = self.text_cmd(
            x,
            (h - self.line(44.0)) / 2,
            44.0,
            t.text_secondary,
            false,
            text,
            self.m.width - 2 * self.side(),
        );
        let mut e = element("android.widget.TextView", &self.package, "empty", tb);
        e.text = text.to_string();
        self.rows.push(Row {
            height: h,
            cmds: vec![cmd],
            widgets: vec![Widget {
                element: e,
                on_click: None,
                on_long_press: None,
            }],
        });
    }

    /// A chat bubble (messaging): outgoing ones sit right, incoming left.
    pub fn bubble(&mut self, id: &str, text: &str, outgoing: bool, long_press: Option<Ev>) {
        let t = self.theme;
        let side = self.side();
        let max_w = (self.m.width as f32 * 0.7) as i32;
        let size = self.m.font(44.0);
        let lines = wrap(
            self.painter,
            text,
            size,
            false,
            (max_w - self.m.px(64.0)) as f32,
        );
        let lh = self.line(44.0);
        let pad = self.m.px(28.0);
        let bw = lines
            .iter()
            .map(|l| self.painter.measure(l, size, false).ceil() as i32)
            .max()
            .unwrap_or(0)
            + 2 * pad;
        let bh = lh * lines.len().max(1) as i32 + 2 * pad;
        let h = bh + self.m.px(24.0);
        let x = if outgoing {
            self.m.width - side - bw
        } else {
            side
        };
        let b = Bounds::from_xywh(x, self.m.px(12.0), bw, bh);
        let mut cmds = vec![DrawCmd::Fill {
            rect: rectf(b),
            color: if outgoing { t.primary } else { t.field },
            radius: self.m.px(36.0) as f32,
        }];
        for (i, line) in lines.iter().enumerate() {
            let (cmd, _) = self.text_cmd(
                x + pad,
                b.top + pad + lh * i as i32,
                44.0,
                if outgoing { t.on_primary } else { t.text },
                false,
                line,
                bw - 2 * pad + 2,
            );
            cmds.push(cmd);
        }
        let mut e = element("android.widget.TextView", &self.package, id, b);
        e.text = text.to_string();
        e.long_clickable = long_press.is_some();
        self.rows.push(Row {
            height: h,
            cmds,
            widgets: vec![Widget {
                element: e,
                on_click: None,
                on_long_press: long_press,
            }],
        });
    }

    /// A grid of icon cells (the launcher), `columns` per row; each cell is (icon, label, id,
    /// event).
    pub fn grid(&mut self, cells: &[(Icon, &str, &str, Ev)], columns: usize) {
        let t = self.theme;
        let columns = columns.max(1);
        let cell_w = self.m.width / columns as i32;
        let icon = self.m.px(150.0);
        let label_h = self.line(38.0);
        let h = self.m.px(40.0) + icon + self.m.px(20.0) + label_h + self.m.px(40.0);
        for chunk in cells.chunks(columns) {
            let mut cmds = Vec::new();
            let mut widgets = Vec::new();
            for (i, (ic, label, id, ev)) in chunk.iter().enumerate() {
                let x0 = i as i32 * cell_w;
                let ib = Bounds::from_xywh(x0 + (cell_w - icon) / 2, self.m.px(40.0), icon, icon);
                cmds.push(DrawCmd::Fill {
                    rect: rectf(ib),
                    color: t.primary,
                    radius: icon as f32 / 2.0,
                });
                let p = icon / 4;
                cmds.push(DrawCmd::Icon {
                    rect: rectf(Bounds::new(
                        ib.left + p,
                        ib.top + p,
                        ib.right - p,
                        ib.bottom - p,
                    )),
                    icon: *ic,
                    color: t.on_primary,
                });
                let size = self.m.font(38.0);
                let tw = (self.painter.measure(label, size, false).ceil() as i32).min(cell_w - 8);
                let (cmd, _) = self.text_cmd(
                    x0 + (cell_w - tw) / 2,
                    ib.bottom + self.m.px(20.0),
                    38.0,
                    t.text,
                    false,
                    label,
                    cell_w - 8,
                );
                cmds.push(cmd);
                let mut e = element(
                    "android.widget.TextView",
                    &self.package,
                    id,
                    Bounds::new(x0, 0, x0 + cell_w, h),
                );
                e.text = label.to_string();
                e.content_desc = label.to_string();
                e.clickable = true;
                widgets.push(Widget {
                    element: e,
                    on_click: Some(Handler::Ev(ev.clone())),
                    on_long_press: None,
                });
            }
            self.rows.push(Row {
                height: h,
                cmds,
                widgets,
            });
        }
    }

    /// The floating action button at the bottom right (hidden under the keyboard).
    pub fn fab(&mut self, icon: Icon, desc: &str, id: &str, ev: Ev) {
        if self.keyboard {
            return;
        }
        let t = self.theme;
        let s = self.m.px(168.0);
        let margin = self.m.px(48.0);
        let b = Bounds::from_xywh(
            self.m.width - margin - s,
            self.m.height - self.m.nav_bar - margin - s - self.bottom_reserved,
            s,
            s,
        );
        self.bottom_cmds.push(DrawCmd::Fill {
            rect: rectf(b),
            color: t.primary,
            radius: self.m.px(48.0) as f32,
        });
        let p = s / 4;
        self.bottom_cmds.push(DrawCmd::Icon {
            rect: rectf(Bounds::new(
                b.left + p,
                b.top + p,
                b.right - p,
                b.bottom - p,
            )),
            icon,
            color: t.on_primary,
        });
        let mut e = element("android.widget.ImageButton", &self.package, id, b);
        e.content_desc = desc.to_string();
        e.clickable = true;
        self.bottom_widgets.push(Widget {
            element: e,
            on_click: Some(Handler::Ev(ev)),
            on_long_press: None,
        });
    }

    /// A bar of buttons pinned to the bottom (hidden under the keyboard); reserves its space.
    pub fn bottom_bar(&mut self, buttons: &[(Option<Icon>, &str, &str, bool, Ev)]) {
        if self.keyboard {
            return;
        }
        let t = self.theme;
        let h = self.m.px(176.0);
        let bottom = self.m.height - self.m.nav_bar - self.bottom_reserved;
        let bar = Bounds::new(0, bottom - h, self.m.width, bottom);
        self.bottom_cmds.push(DrawCmd::Fill {
            rect: rectf(bar),
            color: t.surface,
            radius: 0.0,
        });
        self.bottom_cmds.push(DrawCmd::Fill {
            rect: rectf(Bounds::new(0, bar.top, self.m.width, bar.top + 2)),
            color: t.divider,
            radius: 0.0,
        });
        let n = buttons.len().max(1) as i32;
        let w = self.m.width / n;
        for (i, (icon, label, id, selected, ev)) in buttons.iter().enumerate() {
            let b = Bounds::new(i as i32 * w, bar.top, (i as i32 + 1) * w, bar.bottom);
            let color = if *selected {
                t.primary
            } else {
                t.text_secondary
            };
            let lh = self.line(36.0);
            let is = self.m.px(64.0);
            let total = if icon.is_some() {
                is + self.m.px(8.0) + lh
            } else {
                lh
            };
            let y0 = b.top + (h - total) / 2;
            if let Some(icon) = icon {
                self.bottom_cmds.push(DrawCmd::Icon {
                    rect: rectf(Bounds::from_xywh(b.left + (w - is) / 2, y0, is, is)),
                    icon: *icon,
                    color,
                });
            }
            let size = self.m.font(36.0);
            let tw = self.painter.measure(label, size, *selected).ceil() as i32;
            let (cmd, _) = self.text_cmd(
                b.left + ((w - tw) / 2).max(4),
                y0 + total - lh,
                36.0,
                color,
                *selected,
                label,
                w - 8,
            );
            self.bottom_cmds.push(cmd);
            let mut e = element("android.widget.Button", &self.package, id, b);
            e.text = label.to_string();
            e.clickable = true;
            e.checked = *selected;
            self.bottom_widgets.push(Widget {
                element: e,
                on_click: Some(Handler::Ev(ev.clone())),
                on_long_press: None,
            });
        }
        self.bottom_reserved += h;
    }
}
