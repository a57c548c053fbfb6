//! The system UI around the apps: it composes a full screen from the current app's screen,
//! the status bar, a loading state while a screen settles, dialogs, the soft keyboard, toasts
//! and the gesture bar, and it gathers the state probe.

use crate::observation::{Bounds, UiElement};
use crate::task::StateProbe;

use super::apps::ui::{
    element, rectf, wrap, Handler, Metrics, Screen, ScreenBuilder, Theme, Widget,
};
use super::apps::{self, App, Dialog, Ev, Route, World};
use super::render::{Color, DrawCmd, Icon, Painter, RectF};
use super::state::{NOW_HOUR, NOW_MINUTE};

const SYSTEM_PACKAGE: &str = "com.android.systemui";

/// Builds the full screen the device shows now.
pub fn compose(world: &World, painter: &Painter, width: u32, height: u32) -> Screen {
    let m = Metrics::new(width, height);
    let theme = if world.data.settings.dark_theme {
        Theme::dark()
    } else {
        Theme::light()
    };
    let route = world.ui.top().clone();
    let package = route
        .app()
        .map_or("com.google.android.apps.nexuslauncher", App::package);
    let keyboard = world.ui.focus.is_some();
    let mut b = ScreenBuilder::new(painter, m, theme, world.jitter, package, keyboard);
    let mut screen = if !world.settled() && route.app().is_some() {
        loading(b, route.app().map_or("", App::name))
    } else {
        match &route {
            Route::Home => apps::launcher::build_home(world, &mut b),
            Route::Drawer => apps::launcher::build_drawer(world, &mut b),
            Route::PermissionNeeded(app) => permission_needed(*app, &mut b),
            Route::Settings(p) => apps::settings::build(p, world, &mut b),
            Route::Clock(p) => apps::clock::build(p, world, &mut b),
            Route::Contacts(p) => apps::contacts::build(p, world, &mut b),
            Route::Messages(p) => apps::messages::build(p, world, &mut b),
            Route::Calendar(p) => apps::calendar::build(p, world, &mut b),
            Route::Notes(p) => apps::notes::build(p, world, &mut b),
            Route::Files(p) => apps::files::build(p, world, &mut b),
            Route::Expenses(p) => apps::expenses::build(p, world, &mut b),
        }
        let key = route.key();
        b.finish(&key, world.ui.scroll_of(&key))
    };
    status_bar(world, painter, &m, &theme, &mut screen);
    if let Some((text, _)) = &world.ui.toast {
        toast(text, painter, &m, &mut screen);
    }
    if keyboard {
        keyboard_overlay(painter, &m, &theme, &mut screen);
    }
    if let Some(dialog) = &world.ui.dialog {
        dialog_overlay(dialog, world, painter, &m, &theme, &mut screen);
    }
    gesture_bar(&m, &theme, &mut screen);
    screen
}

fn loading(mut b: ScreenBuilder<'_>, title: &str) -> Screen {
    let m = b.m;
    b.app_bar(title, false, &[]);
    let mut screen = b.finish("loading", 0);
    let (cx, cy) = (m.width / 2, m.height * 9 / 20);
    let r = m.px(60.0);
    screen.cmds.push(DrawCmd::Circle {
        cx: cx as f32,
        cy: cy as f32,
        r: r as f32,
        color: Color(26, 115, 232),
    });
    screen.cmds.push(DrawCmd::Circle {
        cx: cx as f32,
        cy: cy as f32,
        r: (r * 3 / 4) as f32,
        color: screen.background,
    });
    let mut e = element(
        "android.widget.ProgressBar",
        SYSTEM_PACKAGE,
        "progress",
        Bounds::new(cx - r, cy - r, cx + r, cy + r),
    );
    e.content_desc = "Loading".into();
    screen.widgets.push(Widget {
        element: e,
        on_click: None,
        on_long_press: None,
    });
    screen
}

fn permission_needed(app: App, b: &mut ScreenBuilder<'_>) {
    b.app_bar(app.name(), false, &[]);
    b.empty(&format!(
        "{} needs access to {}",
        app.name(),
        app.permission().unwrap_or("data")
    ));
    b.button(
        "grant_permission",
        "Allow access",
        Ev::AskPermission(app),
        false,
    );
}

fn push(screen: &mut Screen, e: UiElement, on_click: Option<Ev>) {
    screen.widgets.push(Widget {
        element: e,
        on_click: on_click.map(Handler::Ev),
        on_long_press: None,
    });
}

/// A text command at (x, y) and the bounds of what it draws.
#[allow(clippy::too_many_arguments)]
fn text(
    painter: &Painter,
    x: f32,
    y: f32,
    size: f32,
    color: Color,
    bold: bool,
    s: &str,
    max_w: f32,
) -> (DrawCmd, Bounds) {
    let fitted = painter.fit(s, size, bold, Some(max_w));
    let w = painter.measure(&fitted, size, bold).ceil() as i32;
    let h = painter.line_height(size).ceil() as i32;
    (
        DrawCmd::Text {
            x,
            y,
            size,
            color,
            bold,
            text: s.to_string(),
            max_width: Some(max_w),
        },
        Bounds::from_xywh(x as i32, y as i32, w, h),
    )
}

fn status_bar(world: &World, painter: &Painter, m: &Metrics, theme: &Theme, screen: &mut Screen) {
    let h = m.status_bar;
    screen.cmds.push(DrawCmd::Fill {
        rect: RectF {
            x: 0.0,
            y: 0.0,
            w: m.width as f32,
            h: h as f32,
        },
        color: theme.surface,
        radius: 0.0,
    });
    let size = m.font(36.0);
    let y = (h as f32 - painter.line_height(size)) / 2.0;
    let clock = format!("{NOW_HOUR}:{NOW_MINUTE:02}");
    let (cmd, tb) = text(
        painter,
        m.px(48.0) as f32,
        y,
        size,
        theme.text,
        true,
        &clock,
        300.0,
    );
    screen.cmds.push(cmd);
    let mut e = element("android.widget.TextView", SYSTEM_PACKAGE, "clock", tb);
    e.text = clock;
    push(screen, e, None);
    let s = &world.data.settings;
    let icon = m.px(44.0);
    let mut x = m.width - m.px(48.0) - icon;
    let mut icons = vec![(Icon::Battery, "Battery 80 percent")];
    if s.wifi && !s.airplane {
        icons.push((Icon::Wifi, "Wi-Fi signal full"));
    }
    if s.mobile_data && !s.airplane {
        icons.push((Icon::Signal, "Phone signal full"));
    }
    if s.bluetooth {
        icons.push((Icon::Bluetooth, "Bluetooth on"));
    }
    if s.airplane {
        icons.push((Icon::Send, "Airplane mode"));
    }
    if s.do_not_disturb {
        icons.push((Icon::Moon, "Do not disturb"));
    }
    for (ic, desc) in icons {
        let b = Bounds::from_xywh(x, (h - icon) / 2, icon, icon);
        screen.cmds.push(DrawCmd::Icon {
            rect: rectf(b),
            icon: ic,
            color: theme.text,
        });
        let mut e = element("android.widget.ImageView", SYSTEM_PACKAGE, "", b);
        e.content_desc = desc.into();
        push(screen, e, None);
        x -= icon + m.px(20.0);
    }
}

fn toast(msg: &str, painter: &Painter, m: &Metrics, screen: &mut Screen) {
    let size = m.font(40.0);
    let tw = painter.measure(msg, size, false).ceil();
    let pad = m.px(40.0) as f32;
    let bw = tw + 2.0 * pad;
    let bh = painter.line_height(size) + pad;
    let x = (m.width as f32 - bw) / 2.0;
    let y = m.height as f32 - m.nav_bar as f32 - m.px(360.0) as f32;
    screen.cmds.push(DrawCmd::Fill {
        rect: RectF { x, y, w: bw, h: bh },
        color: Color(60, 64, 67),
        radius: bh / 2.0,
    });
    let (cmd, tb) = text(
        painter,
        x + pad,
        y + pad / 2.0,
        size,
        Color(255, 255, 255),
        false,
        msg,
        tw + 2.0,
    );
    screen.cmds.push(cmd);
    let mut e = element("android.widget.Toast", SYSTEM_PACKAGE, "", tb);
    e.text = msg.to_string();
    push(screen, e, None);
}

const KEY_ROWS: [&str; 3] = ["qwertyuiop", "asdfghjkl", "zxcvbnm"];

fn keyboard_overlay(painter: &Painter, m: &Metrics, theme: &Theme, screen: &mut Screen) {
    let top = m.height - m.keyboard;
    let dark = theme.background.0 < 100;
    let (bg, key, ink) = if dark {
        (Color(41, 42, 45), Color(70, 72, 76), Color(232, 234, 237))
    } else {
        (
            Color(232, 234, 237),
            Color(255, 255, 255),
            Color(32, 33, 36),
        )
    };
    // The keyboard window hides what is under it, so those widgets leave the tree.
    let kb = Bounds::new(0, top, m.width, m.height);
    screen
        .widgets
        .retain(|w| w.element.bounds.intersect(&kb).is_none() || w.element.scrollable);
    for w in screen.widgets.iter_mut().filter(|w| w.element.scrollable) {
        w.element.bounds.bottom = w.element.bounds.bottom.min(top);
    }
    screen.cmds.push(DrawCmd::Fill {
        rect: rectf(kb),
        color: bg,
        radius: 0.0,
    });
    let rows_top = top as f32 + m.px(40.0) as f32;
    let key_h = (m.keyboard - m.px(40.0) - m.nav_bar) as f32 / 4.0;
    let key_w = m.width as f32 / 10.0;
    let size = m.font(48.0);
    for (r, row) in KEY_ROWS.iter().enumerate() {
        let offset = (10 - row.len()) as f32 * key_w / 2.0;
        for (i, ch) in row.chars().enumerate() {
            let x = offset + i as f32 * key_w;
            let y = rows_top + r as f32 * key_h;
            screen.cmds.push(DrawCmd::Fill {
                rect: RectF {
                    x: x + 6.0,
                    y: y + 8.0,
                    w: key_w - 12.0,
                    h: key_h - 16.0,
                },
                color: key,
                radius: 10.0,
            });
            let s = ch.to_string();
            let tw = painter.measure(&s, size, false);
            let (cmd, _) = text(
                painter,
                (x + (key_w - tw) / 2.0).round(),
                (y + (key_h - painter.line_height(size)) / 2.0).round(),
                size,
                ink,
                false,
                &s,
                key_w,
            );
            screen.cmds.push(cmd);
        }
    }
    let y = rows_top + 3.0 * key_h;
    screen.cmds.push(DrawCmd::Fill {
        rect: RectF {
            x: key_w * 2.0 + 6.0,
            y: y + 8.0,
            w: key_w * 6.0 - 12.0,
            h: key_h - 16.0,
        },
        color: key,
        radius: 10.0,
    });
}

/// A dialog's title, message, buttons (label, resource id, event), options (label, event,
/// selected) and package.
type DialogParts<'a> = (
    String,
    Option<String>,
    Vec<(String, String, Ev)>,
    Vec<(String, Ev, bool)>,
    &'a str,
);

fn dialog_overlay(
    dialog: &Dialog,
    world: &World,
    painter: &Painter,
    m: &Metrics,
    theme: &Theme,
    screen: &mut Screen,
) {
    // A dialog is its own window: the tree lists only the dialog (and the status bar).
    screen
        .widgets
        .retain(|w| w.element.package == SYSTEM_PACKAGE && !w.element.clickable);
    let (title, message, buttons, options, package): DialogParts<'_> = match dialog {
        Dialog::Permission(app) => (
            format!(
                "Allow {} to access {}?",
                app.name(),
                app.permission().unwrap_or("your data")
            ),
            None,
            vec![
                (
                    "Allow".into(),
                    "com.android.permissioncontroller:id/permission_allow_button".into(),
                    Ev::Permission {
                        app: *app,
                        allow: true,
                    },
                ),
                (
                    "Don't allow".into(),
                    "com.android.permissioncontroller:id/permission_deny_button".into(),
                    Ev::Permission {
                        app: *app,
                        allow: false,
                    },
                ),
            ],
            vec![],
            "com.android.permissioncontroller",
        ),
        Dialog::Notice(n) => {
            let (t, msg, yes, no) = n.texts();
            (
                t.into(),
                Some(msg.into()),
                vec![
                    (no.into(), "android:id/button2".into(), Ev::DismissDialog),
                    (
                        yes.into(),
                        "android:id/button1".into(),
                        Ev::AcceptNotice(*n),
                    ),
                ],
                vec![],
                "android",
            )
        }
        Dialog::Confirm {
            title,
            message,
            confirm,
            ev,
        } => (
            title.clone(),
            Some(message.clone()),
            vec![
                (
                    "Cancel".into(),
                    "android:id/button2".into(),
                    Ev::DismissDialog,
                ),
                (confirm.clone(), "android:id/button1".into(), ev.clone()),
            ],
            vec![],
            world
                .ui
                .foreground()
                .map_or("android", |a: App| a.package()),
        ),
        Dialog::Choice {
            title,
            options,
            selected,
        } => (
            title.clone(),
            None,
            vec![(
                "Cancel".into(),
                "android:id/button2".into(),
                Ev::DismissDialog,
            )],
            options
                .iter()
                .enumerate()
                .map(|(i, (l, e))| (l.clone(), e.clone(), *selected == Some(i)))
                .collect(),
            world
                .ui
                .foreground()
                .map_or("android", |a: App| a.package()),
        ),
    };
    let side = m.px(72.0) as f32;
    let pad = m.px(64.0) as f32;
    let w = m.width as f32 - 2.0 * side;
    let inner = w - 2.0 * pad;
    let title_size = m.font(52.0);
    let msg_size = m.font(42.0);
    let title_lines = wrap(painter, &title, title_size, true, inner);
    let msg_lines = message
        .as_deref()
        .map(|s| wrap(painter, s, msg_size, false, inner))
        .unwrap_or_default();
    let tl = painter.line_height(title_size).ceil();
    let ml = painter.line_height(msg_size).ceil();
    let opt_h = m.px(150.0) as f32;
    let btn_h = m.px(132.0) as f32;
    let stacked = matches!(dialog, Dialog::Permission(_));
    let buttons_h = if stacked {
        btn_h * buttons.len() as f32 + m.px(16.0) as f32
    } else {
        btn_h
    };
    let h = pad
        + tl * title_lines.len() as f32
        + if msg_lines.is_empty() {
            0.0
        } else {
            m.px(24.0) as f32 + ml * msg_lines.len() as f32
        }
        + m.px(32.0) as f32
        + opt_h * options.len() as f32
        + buttons_h
        + pad / 2.0;
    let x0 = side;
    let y0 = ((m.height as f32 - h) / 2.0).round();
    // Dim the screen behind the dialog by drawing a solid scrim band around the card is
    // unnecessary: an outline and shadow set it apart.
    screen.cmds.push(DrawCmd::Fill {
        rect: RectF {
            x: x0 + 6.0,
            y: y0 + 10.0,
            w,
            h,
        },
        color: Color(120, 120, 124),
        radius: 40.0,
    });
    screen.cmds.push(DrawCmd::Fill {
        rect: RectF { x: x0, y: y0, w, h },
        color: theme.surface,
        radius: 40.0,
    });
    let mut frame = element(
        "android.widget.FrameLayout",
        package,
        "android:id/content",
        Bounds::new(x0 as i32, y0 as i32, (x0 + w) as i32, (y0 + h) as i32),
    );
    frame.resource_id = "android:id/content".into();
    push(screen, frame, None);
    let mut y = y0 + pad;
    for line in &title_lines {
        let (cmd, tb) = text(
            painter,
            x0 + pad,
            y,
            title_size,
            theme.text,
            true,
            line,
            inner,
        );
        screen.cmds.push(cmd);
        let mut e = element(
            "android.widget.TextView",
            package,
            "android:id/alertTitle",
            tb,
        );
        e.resource_id = "android:id/alertTitle".into();
        e.text = line.clone();
        push(screen, e, None);
        y += tl;
    }
    if !msg_lines.is_empty() {
        y += m.px(24.0) as f32;
        for line in &msg_lines {
            let (cmd, tb) = text(
                painter,
                x0 + pad,
                y,
                msg_size,
                theme.text_secondary,
                false,
                line,
                inner,
            );
            screen.cmds.push(cmd);
            let mut e = element("android.widget.TextView", package, "android:id/message", tb);
            e.resource_id = "android:id/message".into();
            e.text = line.clone();
            push(screen, e, None);
            y += ml;
        }
    }
    y += m.px(32.0) as f32;
    for (label, ev, selected) in &options {
        let r = m.px(26.0) as f32;
        let cy = y + opt_h / 2.0;
        screen.cmds.push(DrawCmd::Circle {
            cx: x0 + pad + r,
            cy,
            r,
            color: if *selected {
                theme.primary
            } else {
                theme.text_secondary
            },
        });
        screen.cmds.push(DrawCmd::Circle {
            cx: x0 + pad + r,
            cy,
            r: r - 6.0,
            color: theme.surface,
        });
        if *selected {
            screen.cmds.push(DrawCmd::Circle {
                cx: x0 + pad + r,
                cy,
                r: r - 14.0,
                color: theme.primary,
            });
        }
        let tx = x0 + pad + 2.0 * r + m.px(36.0) as f32;
        let (cmd, _) = text(
            painter,
            tx,
            (cy - painter.line_height(msg_size) / 2.0).round(),
            msg_size,
            theme.text,
            false,
            label,
            x0 + w - pad - tx,
        );
        screen.cmds.push(cmd);
        let mut e = element(
            "android.widget.CheckedTextView",
            package,
            "android:id/text1",
            Bounds::new(x0 as i32, y as i32, (x0 + w) as i32, (y + opt_h) as i32),
        );
        e.resource_id = "android:id/text1".into();
        e.text = label.clone();
        e.clickable = true;
        e.checkable = true;
        e.checked = *selected;
        push(screen, e, Some(ev.clone()));
        y += opt_h;
    }
    let bsize = m.font(44.0);
    if stacked {
        for (label, id, ev) in &buttons {
            let b = Bounds::new(
                (x0 + pad) as i32,
                y as i32,
                (x0 + w - pad) as i32,
                (y + btn_h - m.px(16.0) as f32) as i32,
            );
            screen.cmds.push(DrawCmd::Fill {
                rect: rectf(b),
                color: theme.field,
                radius: 24.0,
            });
            let tw = painter.measure(label, bsize, true);
            let (cmd, _) = text(
                painter,
                (b.left as f32 + (b.width() as f32 - tw) / 2.0).round(),
                (b.top as f32 + (b.height() as f32 - painter.line_height(bsize)) / 2.0).round(),
                bsize,
                theme.primary,
                true,
                label,
                b.width() as f32,
            );
            screen.cmds.push(cmd);
            let mut e = element("android.widget.Button", package, id, b);
            e.resource_id = id.clone();
            e.text = label.clone();
            e.clickable = true;
            push(screen, e, Some(ev.clone()));
            y += btn_h;
        }
    } else {
        let mut right = x0 + w - pad;
        for (label, id, ev) in buttons.iter().rev() {
            let tw = painter.measure(label, bsize, true).ceil();
            let bw = tw + m.px(64.0) as f32;
            let b = Bounds::new(
                (right - bw) as i32,
                y as i32,
                right as i32,
                (y + btn_h) as i32,
            );
            let (cmd, _) = text(
                painter,
                (right - bw + m.px(32.0) as f32).round(),
                (y + (btn_h - painter.line_height(bsize)) / 2.0).round(),
                bsize,
                theme.primary,
                true,
                label,
                tw + 2.0,
            );
            screen.cmds.push(cmd);
            let mut e = element("android.widget.Button", package, id, b);
            e.resource_id = id.clone();
            e.text = label.clone();
            e.clickable = true;
            push(screen, e, Some(ev.clone()));
            right -= bw + m.px(16.0) as f32;
        }
    }
}

fn gesture_bar(m: &Metrics, theme: &Theme, screen: &mut Screen) {
    let w = m.px(300.0) as f32;
    screen.cmds.push(DrawCmd::Fill {
        rect: RectF {
            x: (m.width as f32 - w) / 2.0,
            y: (m.height - m.nav_bar / 2 - 6) as f32,
            w,
            h: 12.0,
        },
        color: theme.text_secondary,
        radius: 6.0,
    });
}

/// The state probe: the apps' data plus what the screen shows.
pub fn probe(world: &World, tree: &[UiElement]) -> StateProbe {
    StateProbe {
        time_ms: world.ui.now_ms,
        foreground: world.ui.foreground().map(|a| a.package().to_string()),
        screen: world.ui.top().key(),
        screen_text: tree
            .iter()
            .map(|e| e.label().to_string())
            .filter(|t| !t.is_empty())
            .collect(),
        fields: world.ui.fields.clone(),
        keyboard: world.ui.focus.is_some(),
        device: world.data.clone(),
    }
}
