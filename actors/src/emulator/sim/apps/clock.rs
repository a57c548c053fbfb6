//! Clock (com.google.android.deskclock): a bottom navigation bar with Alarm / Clock / Timer /
//! Stopwatch. The alarm list has a switch per alarm, a tap opens the alarm's editor (time,
//! label, Delete), a long press opens a menu, and the app bar's "Add alarm" opens a new-alarm form
//! that starts at the current time. Timers are listed with their state; a new timer (hours,
//! minutes, seconds) can be saved without starting it or started at once. The stopwatch runs on
//! device time (`ui.now_ms`).

use crate::emulator::sim::apps::ui::{Item, ScreenBuilder};
use crate::emulator::sim::apps::{Dialog, Ev as AppEv, Route, World};
use crate::emulator::sim::render::Icon;
use crate::emulator::sim::state::{Alarm, Stopwatch, Time, Timer, NOW_HOUR, NOW_MINUTE, TODAY};

#[derive(Clone, Debug, PartialEq)]
pub enum Page {
    Alarms,
    WorldClock,
    Timers,
    Stopwatch,
    NewAlarm,
    EditAlarm(u32),
    NewTimer,
    Timer(u32),
}

impl Page {
    pub fn root() -> Page {
        Page::Alarms
    }
}

#[derive(Clone, Debug, PartialEq)]
pub enum Ev {
    /// A bottom-bar tab.
    Tab(Page),
    NewAlarm,
    EditAlarm(u32),
    /// The long-press menu of an alarm.
    AlarmMenu(u32),
    ToggleAlarm(u32),
    /// Save the alarm form (`None`: a new alarm).
    SaveAlarm(Option<u32>),
    AskDeleteAlarm(u32),
    DeleteAlarm(u32),
    NewTimer,
    /// Save the new-timer form, starting the timer or not.
    SaveTimer {
        start: bool,
    },
    TimerMenu(u32),
    StartTimer(u32),
    PauseTimer(u32),
    AskDeleteTimer(u32),
    DeleteTimer(u32),
    StopwatchStart,
    StopwatchPause,
    StopwatchReset,
}

fn ev(e: Ev) -> AppEv {
    AppEv::Clock(e)
}

fn route(p: Page) -> Route {
    Route::Clock(p)
}

/// The screen key of the alarm form (`None`: a new alarm), for probes.
pub fn alarm_form_key(id: Option<u32>) -> String {
    route(match id {
        Some(id) => Page::EditAlarm(id),
        None => Page::NewAlarm,
    })
    .key()
}

/// `16:35` under an hour, `1:20:00` from an hour on.
pub fn duration_label(seconds: u32) -> String {
    let (h, m, s) = (seconds / 3600, seconds / 60 % 60, seconds % 60);
    if h > 0 {
        format!("{h}:{m:02}:{s:02}")
    } else {
        format!("{m}:{s:02}")
    }
}

/// What the stopwatch shows: `03:07.25`, or `1:03:07.25` from an hour on.
pub fn stopwatch_label(ms: u64) -> String {
    let cs = ms / 10 % 100;
    let s = ms / 1000;
    let (h, m, s) = (s / 3600, s / 60 % 60, s % 60);
    if h > 0 {
        format!("{h}:{m:02}:{s:02}.{cs:02}")
    } else {
        format!("{m:02}:{s:02}.{cs:02}")
    }
}

/// The stopwatch's elapsed time at device time `now_ms`.
pub fn stopwatch_elapsed(sw: &Stopwatch, now_ms: u64) -> u64 {
    match (sw.running, sw.started_at_ms) {
        (true, Some(t)) => sw.elapsed_ms + now_ms.saturating_sub(t),
        _ => sw.elapsed_ms,
    }
}

fn now() -> Time {
    Time::new(NOW_HOUR, NOW_MINUTE)
}

/// Minutes from now until the alarm next rings (1..=1440).
fn minutes_until(t: Time) -> u32 {
    let d = (t.minutes() + 24 * 60 - now().minutes()) % (24 * 60);
    if d == 0 {
        24 * 60
    } else {
        d
    }
}

fn alarm_subtitle(a: &Alarm) -> String {
    let label = if a.label.is_empty() {
        "Alarm"
    } else {
        a.label.as_str()
    };
    let when = if !a.enabled {
        "Off"
    } else if a.time > now() {
        "Today"
    } else {
        "Tomorrow"
    };
    format!("{label} · {when}")
}

/// Alarms as the list shows them, earliest first.
pub fn alarms_sorted(w: &World) -> Vec<&Alarm> {
    let mut a: Vec<&Alarm> = w.data.clock.alarms.iter().collect();
    a.sort_by_key(|a| (a.time, a.id));
    a
}

/// A number field's value (an empty field is 0); `None` when it is not a number below `limit`.
fn number(s: &str, limit: u32) -> Option<u32> {
    let s = s.trim();
    if s.is_empty() {
        return Some(0);
    }
    s.parse::<u32>().ok().filter(|v| *v < limit)
}

fn tabs(b: &mut ScreenBuilder<'_>, current: &Page) {
    let tab = |icon, label, id, page: Page| (Some(icon), label, id, *current == page, page);
    let tabs = [
        tab(Icon::Alarm, "Alarm", "tab_alarm", Page::Alarms),
        tab(Icon::Clock, "Clock", "tab_clock", Page::WorldClock),
        tab(Icon::Timer, "Timer", "tab_timer", Page::Timers),
        tab(
            Icon::Stopwatch,
            "Stopwatch",
            "tab_stopwatch",
            Page::Stopwatch,
        ),
    ];
    let buttons: Vec<_> = tabs
        .into_iter()
        .map(|(icon, label, id, sel, page)| (icon, label, id, sel, ev(Ev::Tab(page))))
        .collect();
    b.bottom_bar(&buttons);
}

/// (city, offset from local time in minutes).
const CITIES: &[(&str, i32)] = &[
    ("New York", 180),
    ("London", 480),
    ("Berlin", 540),
    ("Tokyo", 960),
    ("Sydney", 1080),
];

fn settings_action() -> (Icon, &'static str, &'static str, AppEv) {
    (Icon::More, "More options", "more", AppEv::DismissDialog)
}

pub fn build(page: &Page, w: &World, b: &mut ScreenBuilder<'_>) {
    let c = &w.data.clock;
    match page {
        Page::Alarms => {
            // The "add" button sits in the app bar (as Samsung's clock has it): a FAB would
            // cover the switches at the right end of the rows.
            b.app_bar(
                "Alarm",
                false,
                &[
                    (Icon::Plus, "Add alarm", "add_alarm", ev(Ev::NewAlarm)),
                    settings_action(),
                ],
            );
            tabs(b, page);
            let alarms = alarms_sorted(w);
            if alarms.is_empty() {
                b.empty("No alarms");
            }
            for a in alarms {
                let title = a.time.hhmm();
                let sub = alarm_subtitle(a);
                b.item_switch(
                    Item {
                        id: "alarm_row",
                        title: &title,
                        subtitle: Some(&sub),
                        icon: Some(Icon::Alarm),
                        on_click: Some(ev(Ev::EditAlarm(a.id))),
                        on_long_press: Some(ev(Ev::AlarmMenu(a.id))),
                        ..Item::default()
                    },
                    "alarm_switch",
                    a.enabled,
                    ev(Ev::ToggleAlarm(a.id)),
                );
            }
        }
        Page::WorldClock => {
            b.app_bar("Clock", false, &[settings_action()]);
            tabs(b, page);
            b.paragraph("digital_clock", &now().hhmm(), 120.0, true);
            b.paragraph("date", &TODAY.long(), 44.0, false);
            b.section("Cities");
            for (city, offset) in CITIES {
                let m = now().minutes() as i32 + offset;
                let t = Time::from_minutes(m.rem_euclid(24 * 60) as u32);
                let day = if m >= 24 * 60 { "Tomorrow" } else { "Today" };
                let sub = format!("{day}, +{}h", offset / 60);
                let time = t.hhmm();
                b.item(Item {
                    id: "city_row",
                    title: city,
                    subtitle: Some(&sub),
                    trailing: Some(&time),
                    ..Item::default()
                });
            }
        }
        Page::Timers => {
            b.app_bar("Timer", false, &[settings_action()]);
            tabs(b, page);
            if c.timers.is_empty() {
                b.empty("No timers");
            }
            for t in &c.timers {
                let title = duration_label(t.seconds);
                let sub = if t.running { "Running" } else { "Stopped" };
                b.item(Item {
                    id: "timer_row",
                    title: &title,
                    subtitle: Some(sub),
                    icon: Some(Icon::Timer),
                    on_click: Some(AppEv::Push(route(Page::Timer(t.id)))),
                    on_long_press: Some(ev(Ev::TimerMenu(t.id))),
                    ..Item::default()
                });
            }
            b.fab(Icon::Plus, "Add timer", "add_timer", ev(Ev::NewTimer));
        }
        Page::Stopwatch => {
            b.app_bar("Stopwatch", false, &[settings_action()]);
            tabs(b, page);
            let sw = &c.stopwatch;
            let elapsed = stopwatch_elapsed(sw, w.ui.now_ms);
            b.paragraph("stopwatch_time", &stopwatch_label(elapsed), 120.0, true);
            b.paragraph(
                "stopwatch_state",
                if sw.running {
                    "Running"
                } else if elapsed > 0 {
                    "Paused"
                } else {
                    "Ready"
                },
                40.0,
                false,
            );
            if sw.running {
                b.button("pause", "Pause", ev(Ev::StopwatchPause), false);
            } else {
                b.button("start", "Start", ev(Ev::StopwatchStart), false);
            }
            if !sw.running && elapsed > 0 {
                b.button("reset", "Reset", ev(Ev::StopwatchReset), false);
            }
        }
        Page::NewAlarm | Page::EditAlarm(_) => {
            let id = match page {
                Page::EditAlarm(id) => Some(*id),
                _ => None,
            };
            if let Some(id) = id {
                if !c.alarms.iter().any(|a| a.id == id) {
                    b.app_bar("Edit alarm", true, &[]);
                    b.empty("This alarm no longer exists");
                    return;
                }
            }
            let title = if id.is_some() {
                "Edit alarm"
            } else {
                "Add alarm"
            };
            b.app_bar(title, true, &[]);
            b.bottom_bar(&[
                (None, "Cancel", "cancel", false, AppEv::Back),
                (None, "Save", "save", true, ev(Ev::SaveAlarm(id))),
            ]);
            let focus = w.ui.focus.as_deref();
            b.section("Time (24-hour)");
            b.field("hour", "Hour", w.ui.field("hour"), focus == Some("hour"));
            b.field(
                "minute",
                "Minute",
                w.ui.field("minute"),
                focus == Some("minute"),
            );
            b.field(
                "label",
                "Label",
                w.ui.field("label"),
                focus == Some("label"),
            );
            if let Some(id) = id {
                b.button("delete", "Delete", ev(Ev::AskDeleteAlarm(id)), true);
            }
        }
        Page::NewTimer => {
            b.app_bar("Add timer", true, &[]);
            b.bottom_bar(&[
                (None, "Cancel", "cancel", false, AppEv::Back),
                (
                    None,
                    "Save",
                    "save",
                    false,
                    ev(Ev::SaveTimer { start: false }),
                ),
                (
                    None,
                    "Start",
                    "start",
                    true,
                    ev(Ev::SaveTimer { start: true }),
                ),
            ]);
            let focus = w.ui.focus.as_deref();
            for (fid, label) in [
                ("hours", "Hours"),
                ("minutes", "Minutes"),
                ("seconds", "Seconds"),
            ] {
                b.field(fid, label, w.ui.field(fid), focus == Some(fid));
            }
        }
        Page::Timer(id) => {
            let Some(t) = c.timers.iter().find(|t| t.id == *id) else {
                b.app_bar("Timer", true, &[]);
                b.empty("This timer no longer exists");
                return;
            };
            b.app_bar(
                "Timer",
                true,
                &[(
                    Icon::Trash,
                    "Delete timer",
                    "delete",
                    ev(Ev::AskDeleteTimer(t.id)),
                )],
            );
            b.paragraph("timer_time", &duration_label(t.seconds), 120.0, true);
            b.paragraph(
                "timer_state",
                if t.running { "Running" } else { "Stopped" },
                40.0,
                false,
            );
            if t.running {
                b.button("pause", "Pause", ev(Ev::PauseTimer(t.id)), false);
            } else {
                b.button("start", "Start", ev(Ev::StartTimer(t.id)), false);
            }
        }
    }
}

fn alarm_form(w: &mut World, id: Option<u32>) {
    let (hour, minute, label) =
        match id.and_then(|id| w.data.clock.alarms.iter().find(|a| a.id == id)) {
            Some(a) => (a.time.hour, a.time.minute, a.label.clone()),
            None => (NOW_HOUR, NOW_MINUTE, String::new()),
        };
    let page = match id {
        Some(id) => Page::EditAlarm(id),
        None => Page::NewAlarm,
    };
    w.ui.dialog = None;
    w.ui.open_form(
        route(page),
        &[
            ("hour", format!("{hour:02}")),
            ("minute", format!("{minute:02}")),
            ("label", label),
        ],
    );
}

fn set_timer(w: &mut World, id: u32, running: bool) {
    if let Some(t) = w.data.clock.timers.iter_mut().find(|t| t.id == id) {
        t.running = running;
    }
    w.ui.dialog = None;
}

pub fn handle(e: Ev, w: &mut World) {
    match e {
        Ev::Tab(page) => {
            if *w.ui.top() != route(page.clone()) {
                w.ui.replace(route(page));
            }
        }
        Ev::NewAlarm => alarm_form(w, None),
        Ev::EditAlarm(id) => alarm_form(w, Some(id)),
        Ev::AlarmMenu(id) => {
            let Some(a) = w.data.clock.alarms.iter().find(|a| a.id == id) else {
                return;
            };
            let toggle = if a.enabled { "Turn off" } else { "Turn on" };
            w.ui.dialog = Some(Dialog::Choice {
                title: format!("Alarm {}", a.time.hhmm()),
                options: vec![
                    ("Edit alarm".into(), ev(Ev::EditAlarm(id))),
                    (toggle.into(), ev(Ev::ToggleAlarm(id))),
                    ("Delete alarm".into(), ev(Ev::DeleteAlarm(id))),
                ],
                selected: None,
            });
        }
        Ev::ToggleAlarm(id) => {
            w.ui.dialog = None;
            if let Some(a) = w.data.clock.alarms.iter_mut().find(|a| a.id == id) {
                a.enabled = !a.enabled;
                if a.enabled {
                    let m = minutes_until(a.time);
                    let msg = format!(
                        "Alarm set for {} hours and {} minutes from now",
                        m / 60,
                        m % 60
                    );
                    w.ui.toast(&msg);
                }
            }
        }
        Ev::SaveAlarm(id) => {
            let hour = number(w.ui.field("hour"), 24);
            let minute = number(w.ui.field("minute"), 60);
            let (Some(hour), Some(minute)) = (hour, minute) else {
                w.ui.toast("Enter an hour (0-23) and a minute (0-59)");
                return;
            };
            let time = Time::new(hour as u8, minute as u8);
            let label = w.ui.field("label").trim().to_string();
            match id {
                Some(id) => {
                    if let Some(a) = w.data.clock.alarms.iter_mut().find(|a| a.id == id) {
                        a.time = time;
                        a.label = label;
                    }
                    w.ui.pop();
                    w.ui.toast("Alarm saved");
                }
                None => {
                    let id = w.data.fresh_id();
                    w.data.clock.alarms.push(Alarm {
                        id,
                        time,
                        label,
                        enabled: true,
                    });
                    w.ui.pop();
                    let m = minutes_until(time);
                    let msg = format!(
                        "Alarm set for {} hours and {} minutes from now",
                        m / 60,
                        m % 60
                    );
                    w.ui.toast(&msg);
                }
            }
        }
        Ev::AskDeleteAlarm(id) => {
            let Some(a) = w.data.clock.alarms.iter().find(|a| a.id == id) else {
                return;
            };
            w.ui.focus = None;
            w.ui.dialog = Some(Dialog::Confirm {
                title: "Delete alarm?".into(),
                message: format!("The {} alarm will be deleted.", a.time.hhmm()),
                confirm: "Delete".into(),
                ev: ev(Ev::DeleteAlarm(id)),
            });
        }
        Ev::DeleteAlarm(id) => {
            w.ui.dialog = None;
            w.data.clock.alarms.retain(|a| a.id != id);
            if *w.ui.top() == route(Page::EditAlarm(id)) {
                w.ui.pop();
            }
            w.ui.toast("Alarm deleted");
        }
        Ev::NewTimer => w.ui.open_form(
            route(Page::NewTimer),
            &[
                ("hours", String::new()),
                ("minutes", String::new()),
                ("seconds", String::new()),
            ],
        ),
        Ev::SaveTimer { start } => {
            let h = number(w.ui.field("hours"), 100);
            let m = number(w.ui.field("minutes"), 60);
            let s = number(w.ui.field("seconds"), 60);
            let (Some(h), Some(m), Some(s)) = (h, m, s) else {
                w.ui.toast("Enter hours, minutes (0-59) and seconds (0-59)");
                return;
            };
            let seconds = h * 3600 + m * 60 + s;
            if seconds == 0 {
                w.ui.toast("Set a duration first");
                return;
            }
            let id = w.data.fresh_id();
            w.data.clock.timers.push(Timer {
                id,
                seconds,
                running: start,
            });
            w.ui.pop();
            w.ui.toast(if start {
                "Timer started"
            } else {
                "Timer saved"
            });
        }
        Ev::TimerMenu(id) => {
            let Some(t) = w.data.clock.timers.iter().find(|t| t.id == id) else {
                return;
            };
            let run = if t.running {
                ("Pause".to_string(), ev(Ev::PauseTimer(id)))
            } else {
                ("Start".to_string(), ev(Ev::StartTimer(id)))
            };
            w.ui.dialog = Some(Dialog::Choice {
                title: format!("Timer {}", duration_label(t.seconds)),
                options: vec![run, ("Delete timer".into(), ev(Ev::DeleteTimer(id)))],
                selected: None,
            });
        }
        Ev::StartTimer(id) => set_timer(w, id, true),
        Ev::PauseTimer(id) => set_timer(w, id, false),
        Ev::AskDeleteTimer(id) => {
            w.ui.dialog = Some(Dialog::Confirm {
                title: "Delete timer?".into(),
                message: "The timer will be removed.".into(),
                confirm: "Delete".into(),
                ev: ev(Ev::DeleteTimer(id)),
            });
        }
        Ev::DeleteTimer(id) => {
            w.ui.dialog = None;
            w.data.clock.timers.retain(|t| t.id != id);
            if *w.ui.top() == route(Page::Timer(id)) {
                w.ui.pop();
            }
            w.ui.toast("Timer deleted");
        }
        Ev::StopwatchStart => {
            let sw = &mut w.data.clock.stopwatch;
            if !sw.running {
                sw.running = true;
                sw.started_at_ms = Some(w.ui.now_ms);
            }
        }
        Ev::StopwatchPause => {
            let now = w.ui.now_ms;
            let sw = &mut w.data.clock.stopwatch;
            if sw.running {
                sw.elapsed_ms = stopwatch_elapsed(sw, now);
                sw.running = false;
                sw.started_at_ms = None;
            }
        }
        Ev::StopwatchReset => {
            w.data.clock.stopwatch = Stopwatch::default();
        }
    }
}
