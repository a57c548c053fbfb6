//! Calendar (com.simplemobiletools.calendar.pro, asks for "your calendar"): a day view of the
//! selected date (it opens on today) with previous/next-day tabs and the day's events, a
//! "Go to today" action and a search over all events; a "New event" button opens a form
//! (title, date `YYYY-MM-DD`, start `HH:MM`, duration in minutes, description) saved from the
//! app bar; an event's page shows its details with Edit and Delete (confirmed). A long press on
//! an event in the day view also offers to delete it.

use crate::emulator::sim::apps::ui::{Item, ScreenBuilder};
use crate::emulator::sim::apps::{Dialog, Ev as AppEv, Route, World};
use crate::emulator::sim::render::Icon;
use crate::emulator::sim::state::{Date, Event, Time, TODAY};

#[derive(Clone, Debug, PartialEq)]
pub enum Page {
    Day(Date),
    Event(u32),
    NewEvent,
    EditEvent(u32),
    Search,
}

impl Page {
    pub fn root() -> Page {
        Page::Day(TODAY)
    }
}

#[derive(Clone, Debug, PartialEq)]
pub enum Ev {
    /// Show another day.
    Go(Date),
    /// Open the new-event form on this date.
    NewEvent(Date),
    Edit(u32),
    /// Save the form (`None`: a new event).
    Save(Option<u32>),
    AskDelete(u32),
    Delete(u32),
    Search,
}

fn ev(e: Ev) -> AppEv {
    AppEv::Calendar(e)
}

fn route(p: Page) -> Route {
    Route::Calendar(p)
}

/// `Thu, Oct 15` (the year left off).
pub fn short_date(d: Date) -> String {
    let long = d.long();
    long.rsplit_once(' ')
        .map_or(long.clone(), |(head, _)| head.to_string())
}

/// `Oct 15`.
fn month_day(d: Date) -> String {
    let s = short_date(d);
    s.split_once(", ")
        .map_or(s.clone(), |(_, md)| md.to_string())
}

/// `14:30 – 15:15`.
pub fn time_span(e: &Event) -> String {
    let end = Time::from_minutes(e.start.minutes() + e.duration_min);
    format!("{} – {}", e.start.hhmm(), end.hhmm())
}

fn duration_label(min: u32) -> String {
    match (min / 60, min % 60) {
        (0, m) => format!("{m} minutes"),
        (1, 0) => "1 hour".into(),
        (h, 0) => format!("{h} hours"),
        (h, m) => format!("{h} h {m} min"),
    }
}

/// The time a new event starts at by default: the next full hour after now.
pub const DEFAULT_START: &str = "10:00";
/// The default duration of a new event, minutes.
pub const DEFAULT_DURATION: &str = "60";

fn form(b: &mut ScreenBuilder<'_>, w: &World) {
    let focus = w.ui.focus.as_deref();
    for (id, label) in [
        ("title", "Title"),
        ("date", "Date (YYYY-MM-DD)"),
        ("start", "Start time (HH:MM)"),
        ("duration", "Duration (minutes)"),
        ("description", "Description"),
    ] {
        b.field(id, label, w.ui.field(id), focus == Some(id));
    }
}

pub fn build(page: &Page, w: &World, b: &mut ScreenBuilder<'_>) {
    match page {
        Page::Day(date) => {
            let date = *date;
            b.app_bar(
                "Calendar",
                false,
                &[
                    (Icon::Calendar, "Go to today", "go_today", ev(Ev::Go(TODAY))),
                    (Icon::Search, "Search", "search", ev(Ev::Search)),
                ],
            );
            let prev = date.add_days(-1);
            let next = date.add_days(1);
            b.tabs(&[
                (
                    &format!("‹ {}", month_day(prev)),
                    "prev_day",
                    false,
                    ev(Ev::Go(prev)),
                ),
                (&short_date(date), "current_day", true, ev(Ev::Go(date))),
                (
                    &format!("{} ›", month_day(next)),
                    "next_day",
                    false,
                    ev(Ev::Go(next)),
                ),
            ]);
            let events = w.data.events_on(date);
            if events.is_empty() {
                b.empty("No events on this day");
            }
            for e in events {
                let span = time_span(e);
                b.item(Item {
                    id: "event_row",
                    title: &e.title,
                    subtitle: Some(&span),
                    icon: Some(Icon::Calendar),
                    on_click: Some(AppEv::Push(route(Page::Event(e.id)))),
                    on_long_press: Some(ev(Ev::AskDelete(e.id))),
                    ..Item::default()
                });
            }
            b.fab(Icon::Plus, "New event", "add_event", ev(Ev::NewEvent(date)));
        }
        Page::Event(id) => {
            let Some(e) = w.data.events.iter().find(|e| e.id == *id) else {
                b.app_bar("Event", true, &[]);
                b.empty("This event no longer exists");
                return;
            };
            b.app_bar(
                "Event details",
                true,
                &[
                    (Icon::Edit, "Edit", "edit", ev(Ev::Edit(e.id))),
                    (Icon::Trash, "Delete", "delete", ev(Ev::AskDelete(e.id))),
                ],
            );
            b.detail("event_title", "Title", &e.title);
            b.detail("event_date", "Date", &e.date.long());
            b.detail("event_time", "Time", &time_span(e));
            b.detail(
                "event_duration",
                "Duration",
                &duration_label(e.duration_min),
            );
            if !e.description.is_empty() {
                b.section("Description");
                b.paragraph("event_description", &e.description, 44.0, false);
            }
        }
        Page::NewEvent => {
            b.app_bar(
                "New event",
                true,
                &[(Icon::Check, "Save", "save", ev(Ev::Save(None)))],
            );
            form(b, w);
        }
        Page::EditEvent(id) => {
            b.app_bar(
                "Edit event",
                true,
                &[(Icon::Check, "Save", "save", ev(Ev::Save(Some(*id))))],
            );
            form(b, w);
        }
        Page::Search => {
            b.app_bar("Search", true, &[]);
            let q = w.ui.field("search");
            b.field(
                "search",
                "Search events",
                q,
                w.ui.focus.as_deref() == Some("search"),
            );
            let q = q.trim().to_lowercase();
            if q.is_empty() {
                return;
            }
            let mut hits: Vec<&Event> = w
                .data
                .events
                .iter()
                .filter(|e| e.title.to_lowercase().contains(&q))
                .collect();
            hits.sort_by_key(|e| (e.date, e.start, e.id));
            if hits.is_empty() {
                b.empty("No events found");
            }
            for e in hits {
                let sub = format!("{} · {}", e.date.long(), time_span(e));
                b.item(Item {
                    id: "search_result",
                    title: &e.title,
                    subtitle: Some(&sub),
                    icon: Some(Icon::Calendar),
                    on_click: Some(AppEv::Push(route(Page::Event(e.id)))),
                    ..Item::default()
                });
            }
        }
    }
}

fn save(w: &mut World, id: Option<u32>) {
    let title = w.ui.field("title").trim().to_string();
    if title.is_empty() {
        w.ui.toast("Title cannot be empty");
        return;
    }
    let Some(date) = Date::parse_iso(w.ui.field("date")) else {
        w.ui.toast("Enter the date as YYYY-MM-DD");
        return;
    };
    let Some(start) = Time::parse(w.ui.field("start")) else {
        w.ui.toast("Enter the start time as HH:MM");
        return;
    };
    let Some(duration_min) =
        w.ui.field("duration")
            .trim()
            .parse::<u32>()
            .ok()
            .filter(|d| (1..=24 * 60).contains(d))
    else {
        w.ui.toast("Enter the duration in minutes");
        return;
    };
    let description = w.ui.field("description").trim().to_string();
    match id {
        Some(id) => {
            if let Some(e) = w.data.events.iter_mut().find(|e| e.id == id) {
                e.title = title;
                e.date = date;
                e.start = start;
                e.duration_min = duration_min;
                e.description = description;
            }
            w.ui.pop();
            w.ui.toast("Event updated");
        }
        None => {
            let id = w.data.fresh_id();
            w.data.events.push(Event {
                id,
                title,
                date,
                start,
                duration_min,
                description,
            });
            w.ui.pop();
            w.ui.toast("Event saved");
        }
    }
}

pub fn handle(e: Ev, w: &mut World) {
    match e {
        Ev::Go(date) => {
            let to = route(Page::Day(date));
            if *w.ui.top() != to {
                w.ui.replace(to);
            }
        }
        Ev::NewEvent(date) => w.ui.open_form(
            route(Page::NewEvent),
            &[
                ("title", String::new()),
                ("date", date.iso()),
                ("start", DEFAULT_START.to_string()),
                ("duration", DEFAULT_DURATION.to_string()),
                ("description", String::new()),
            ],
        ),
        Ev::Edit(id) => {
            let Some(e) = w.data.events.iter().find(|e| e.id == id) else {
                return;
            };
            let fields = [
                ("title", e.title.clone()),
                ("date", e.date.iso()),
                ("start", e.start.hhmm()),
                ("duration", e.duration_min.to_string()),
                ("description", e.description.clone()),
            ];
            w.ui.open_form(route(Page::EditEvent(id)), &fields);
        }
        Ev::Save(id) => save(w, id),
        Ev::AskDelete(id) => {
            let Some(e) = w.data.events.iter().find(|e| e.id == id) else {
                return;
            };
            w.ui.dialog = Some(Dialog::Confirm {
                title: "Delete event?".into(),
                message: format!("\"{}\" on {} will be deleted.", e.title, short_date(e.date)),
                confirm: "Delete".into(),
                ev: ev(Ev::Delete(id)),
            });
        }
        Ev::Delete(id) => {
            w.ui.dialog = None;
            w.data.events.retain(|e| e.id != id);
            if *w.ui.top() == route(Page::Event(id)) {
                w.ui.pop();
            }
            w.ui.toast("Event deleted");
        }
        Ev::Search => {
            w.ui.open_form(route(Page::Search), &[("search", String::new())]);
            w.ui.focus = Some("search".into());
        }
    }
}
