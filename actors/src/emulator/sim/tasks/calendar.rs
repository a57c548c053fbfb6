//! Task templates: calendar (add an event with all its fields, delete every event of a day,
//! move an event to another time, and two retrieval tasks: what is on the schedule at a given
//! time, how many events a day holds).

use rand::seq::IndexedRandom;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::emulator::sim::apps::calendar::{Page, DEFAULT_DURATION, DEFAULT_START};
use crate::emulator::sim::apps::{App, Route};
use crate::emulator::sim::content::EVENT_TITLES;
use crate::emulator::sim::oracle::{answer, complete, tap, tap_row, type_into, PlanStep, Sel};
use crate::emulator::sim::state::{Date, Event, PhoneData, Time, TODAY};
use crate::emulator::sim::tasks::{
    answer_check, field, in_app, j, on_screen, params, part, SimTask, SubGoal, Template,
};
use crate::task::{fuzzy_eq, StateProbe, TaskKind, Verdict};

pub const TEMPLATES: &[Template] = &[
    Template {
        name: "calendar.event_add",
        family: "calendar",
        kinds: &[TaskKind::DataEntry],
        build: event_add,
    },
    Template {
        name: "calendar.delete_day_events",
        family: "calendar",
        kinds: &[TaskKind::Deletion],
        build: delete_day_events,
    },
    Template {
        name: "calendar.event_reschedule",
        family: "calendar",
        kinds: &[TaskKind::Editing],
        build: event_reschedule,
    },
    Template {
        name: "calendar.schedule_query",
        family: "calendar",
        kinds: &[TaskKind::Retrieval],
        build: schedule_query,
    },
    Template {
        name: "calendar.count_events",
        family: "calendar",
        kinds: &[TaskKind::Retrieval],
        build: count_events,
    },
];

/// Titles of events that tasks add (the base content uses [`EVENT_TITLES`]).
const NEW_TITLES: &[&str] = &[
    "Dentist checkup",
    "Call with the bank",
    "Quarterly planning",
    "Swimming lesson",
    "Vet appointment",
    "Dinner with Priya",
    "Guitar practice",
    "Visa interview",
    "Apartment viewing",
    "Tax advisor",
    "Pottery workshop",
    "School recital",
    "Team retrospective",
    "Bike repair",
];

const DESCRIPTIONS: &[&str] = &[
    "Bring the insurance card",
    "Room 204, second floor",
    "Prepare the slides beforehand",
    "Meet at the main entrance",
    "Remember the signed forms",
    "Call if running late",
];

fn calendar_open() -> SubGoal {
    SubGoal::new("calendar_open", "Open the Calendar app.", |_, a| {
        in_app(a, App::Calendar)
    })
}

/// How an instruction names a day: "today", "tomorrow", or "on October 17".
pub(crate) fn on_day(d: Date) -> String {
    match d.to_days() - TODAY.to_days() {
        0 => "today".into(),
        1 => "tomorrow".into(),
        _ => format!("on {}", d.spoken()),
    }
}

pub(crate) fn day_key(d: Date) -> String {
    Route::Calendar(Page::Day(d)).key()
}

pub(crate) fn day_shown(d: Date) -> SubGoal {
    SubGoal::new(
        "day_shown",
        format!("Show {} in the calendar's day view.", d.spoken()),
        move |_, a| a.screen == day_key(d),
    )
}

/// Plan steps that move the day view from today to `d`.
pub(crate) fn go_to(d: Date) -> Vec<PlanStep> {
    let diff = d.to_days() - TODAY.to_days();
    let id = if diff < 0 { "prev_day" } else { "next_day" };
    (0..diff.unsigned_abs()).map(|_| tap(id)).collect()
}

pub(crate) fn add_event(
    data: &mut PhoneData,
    title: &str,
    date: Date,
    start: Time,
    dur: u32,
) -> u32 {
    let id = data.fresh_id();
    data.events.push(Event {
        id,
        title: title.to_string(),
        date,
        start,
        duration_min: dur,
        description: String::new(),
    });
    id
}

pub(crate) fn random_start(rng: &mut ChaCha8Rng) -> Time {
    Time::new(rng.random_range(8..=19), 15 * rng.random_range(0..4u8))
}

pub(crate) fn random_duration(rng: &mut ChaCha8Rng) -> u32 {
    *[30u32, 45, 60, 90].choose(rng).unwrap_or(&60)
}

pub(crate) fn by_id(events: &[Event]) -> Vec<Event> {
    let mut v = events.to_vec();
    v.sort_by_key(|e| e.id);
    v
}

/// The events other than those with ids in `skip`, by id.
fn events_except(events: &[Event], skip: &[u32]) -> Vec<Event> {
    by_id(events)
        .into_iter()
        .filter(|e| !skip.contains(&e.id))
        .collect()
}

/// Events added since `before`.
fn added<'a>(b: &StateProbe, a: &'a StateProbe) -> Vec<&'a Event> {
    a.device
        .events
        .iter()
        .filter(|x| !b.device.events.iter().any(|y| y.id == x.id))
        .collect()
}

/// Whether the event covers the minute `t` of its day.
fn covers(e: &Event, t: Time) -> bool {
    let m = t.minutes();
    e.start.minutes() <= m && m < e.start.minutes() + e.duration_min
}

fn event_add(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    let date = TODAY.add_days(rng.random_range(0..=6));
    let title = NEW_TITLES.choose(rng).copied().unwrap_or("Meeting");
    let start = loop {
        let t = random_start(rng);
        if t.hhmm() != DEFAULT_START {
            break t;
        }
    };
    let dur = *[15u32, 30, 45, 60, 90, 120].choose(rng).unwrap_or(&30);
    let desc = if rng.random_bool(0.6) {
        DESCRIPTIONS.choose(rng).copied().unwrap_or("")
    } else {
        ""
    };
    // A distractor: the same title on another day.
    if rng.random_bool(0.5) {
        let other = date.add_days(rng.random_range(1..=4));
        let s = random_start(rng);
        add_event(data, title, other, s, 60);
    }
    let (t2, d2) = (title.to_string(), desc.to_string());
    let check = move |b: &StateProbe, a: &StateProbe, _: Option<&str>| {
        let new = added(b, a);
        let one = (new.len() == 1).then(|| new[0]);
        let ids: Vec<u32> = new.iter().map(|e| e.id).collect();
        Verdict::from_parts(vec![
            part("one event added", one.is_some()),
            part("title", one.is_some_and(|e| fuzzy_eq(&e.title, &t2))),
            part("date", one.is_some_and(|e| e.date == date)),
            part("start", one.is_some_and(|e| e.start == start)),
            part("duration", one.is_some_and(|e| e.duration_min == dur)),
            part(
                "description",
                one.is_some_and(|e| {
                    if d2.is_empty() {
                        e.description.is_empty()
                    } else {
                        fuzzy_eq(&e.description, &d2)
                    }
                }),
            ),
            part(
                "other events intact",
                events_except(&a.device.events, &ids) == by_id(&b.device.events),
            ),
        ])
    };
    let hhmm = start.hhmm();
    let mut instruction = format!(
        "In the calendar, add an event \"{title}\" {} at {hhmm} lasting {dur} minutes",
        on_day(date)
    );
    if desc.is_empty() {
        instruction.push('.');
    } else {
        instruction.push_str(&format!(", with the description \"{desc}\"."));
    }
    let mut plan = vec![
        PlanStep::Open(App::Calendar),
        tap("add_event"),
        type_into("title", title),
    ];
    if date != TODAY {
        plan.push(type_into("date", &date.iso()));
    }
    plan.push(type_into("start", &hhmm));
    if dur.to_string() != DEFAULT_DURATION {
        plan.push(type_into("duration", &dur.to_string()));
    }
    if !desc.is_empty() {
        plan.push(type_into("description", desc));
    }
    plan.extend([tap("save"), complete()]);
    let t3 = title.to_string();
    let t4 = title.to_string();
    SimTask {
        instruction,
        complexity: 4,
        params: params(&[
            ("title", j(title)),
            ("date", j(date.iso())),
            ("start", j(&hhmm)),
            ("duration_min", j(dur)),
            ("description", j(desc)),
        ]),
        apps: vec![App::Calendar],
        answer: None,
        check: Box::new(check),
        subgoals: vec![
            calendar_open(),
            SubGoal::new("form_open", "Open the form for a new event.", |_, a| {
                on_screen(a, "calendar/NewEvent")
            }),
            SubGoal::new(
                "title_entered",
                format!("Enter \"{title}\" as the new event's title."),
                move |_, a| on_screen(a, "calendar/NewEvent") && fuzzy_eq(field(a, "title"), &t3),
            ),
            SubGoal::new(
                "when_entered",
                format!(
                    "Enter {} and {hhmm} as the new event's date and start time.",
                    date.iso()
                ),
                move |_, a| {
                    on_screen(a, "calendar/NewEvent")
                        && Date::parse_iso(field(a, "date")) == Some(date)
                        && Time::parse(field(a, "start")) == Some(start)
                },
            ),
            SubGoal::new(
                "event_saved",
                format!("Save the event \"{title}\" {}.", on_day(date)),
                move |b, a| {
                    added(b, a)
                        .iter()
                        .any(|e| e.date == date && fuzzy_eq(&e.title, &t4))
                },
            ),
        ],
        plan,
    }
}

/// Replaces the events of `date` by `n` new ones with distinct start times; returns them in
/// the order the day view lists them.
fn set_day(rng: &mut ChaCha8Rng, data: &mut PhoneData, date: Date, n: usize) -> Vec<Event> {
    data.events.retain(|e| e.date != date);
    let mut starts: Vec<Time> = Vec::new();
    while starts.len() < n {
        let t = random_start(rng);
        if !starts.contains(&t) {
            starts.push(t);
        }
    }
    for t in starts {
        let title = EVENT_TITLES.choose(rng).copied().unwrap_or("Meeting");
        let dur = random_duration(rng);
        add_event(data, title, date, t, dur);
    }
    data.events_on(date).into_iter().cloned().collect()
}

/// Distractors: events with the same titles on the neighbouring days.
fn neighbours(rng: &mut ChaCha8Rng, data: &mut PhoneData, date: Date, titles: &[String]) {
    for t in titles {
        if rng.random_bool(0.5) {
            let d = date.add_days(if rng.random_bool(0.5) { 1 } else { -1 });
            let s = random_start(rng);
            add_event(data, t, d, s, 60);
        }
    }
}

fn delete_day_events(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    let date = TODAY.add_days(rng.random_range(-2..=5));
    let n = rng.random_range(2..=4);
    let events = set_day(rng, data, date, n);
    let titles: Vec<String> = events.iter().map(|e| e.title.clone()).collect();
    neighbours(rng, data, date, &titles);
    let check = move |b: &StateProbe, a: &StateProbe, _: Option<&str>| {
        let other: Vec<Event> = by_id(&b.device.events)
            .into_iter()
            .filter(|e| e.date != date)
            .collect();
        Verdict::from_parts(vec![
            part(
                "day cleared",
                !a.device.events.iter().any(|e| e.date == date),
            ),
            part(
                "other days intact",
                by_id(&a.device.events)
                    .into_iter()
                    .filter(|e| e.date != date)
                    .collect::<Vec<_>>()
                    == other,
            ),
        ])
    };
    let mut plan = vec![PlanStep::Open(App::Calendar)];
    plan.extend(go_to(date));
    for t in &titles {
        plan.push(PlanStep::LongPress(Sel::row("event_row", t)));
        plan.push(tap("button1"));
    }
    plan.push(complete());
    let when = on_day(date);
    SimTask {
        instruction: format!("Delete all the events in my calendar {when}."),
        complexity: 4,
        params: params(&[("date", j(date.iso())), ("count", j(n))]),
        apps: vec![App::Calendar],
        answer: None,
        check: Box::new(check),
        subgoals: vec![
            calendar_open(),
            day_shown(date),
            SubGoal::new(
                "one_deleted",
                format!("Delete one of the events {when}."),
                move |b, a| {
                    a.device.events.iter().filter(|e| e.date == date).count()
                        < b.device.events.iter().filter(|e| e.date == date).count()
                },
            ),
            SubGoal::new(
                "day_cleared",
                format!("Delete all the events {when}."),
                move |_, a| !a.device.events.iter().any(|e| e.date == date),
            ),
        ],
        plan,
    }
}

fn event_reschedule(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    let date = TODAY.add_days(rng.random_range(0..=3));
    let n = rng.random_range(1..=4);
    let events = set_day(rng, data, date, n);
    let title = NEW_TITLES.choose(rng).copied().unwrap_or("Meeting");
    let from = loop {
        let t = random_start(rng);
        if !events.iter().any(|e| e.start == t) {
            break t;
        }
    };
    let dur = random_duration(rng);
    let id = add_event(data, title, date, from, dur);
    let to = loop {
        let t = random_start(rng);
        if t != from && !events.iter().any(|e| e.start == t) {
            break t;
        }
    };
    // The same title on another day, at the same time.
    let other = date.add_days(rng.random_range(1..=5));
    add_event(data, title, other, from, dur);
    let check = move |b: &StateProbe, a: &StateProbe, _: Option<&str>| {
        let x = a.device.events.iter().find(|e| e.id == id);
        let old = b.device.events.iter().find(|e| e.id == id);
        Verdict::from_parts(vec![
            part("new start", x.is_some_and(|e| e.start == to)),
            part(
                "rest of the event kept",
                x.zip(old).is_some_and(|(e, o)| {
                    e.title == o.title
                        && e.date == o.date
                        && e.duration_min == o.duration_min
                        && e.description == o.description
                }),
            ),
            part(
                "other events intact",
                events_except(&a.device.events, &[id]) == events_except(&b.device.events, &[id])
                    && a.device.events.len() == b.device.events.len(),
            ),
        ])
    };
    let (f, t) = (from.hhmm(), to.hhmm());
    let when = on_day(date);
    let mut plan = vec![PlanStep::Open(App::Calendar)];
    plan.extend(go_to(date));
    plan.extend([
        tap_row("event_row", title),
        tap("edit"),
        type_into("start", &t),
        tap("save"),
        complete(),
    ]);
    let event_key = Route::Calendar(Page::Event(id)).key();
    let edit_key = Route::Calendar(Page::EditEvent(id)).key();
    SimTask {
        instruction: format!(
            "The \"{title}\" event {when} at {f} has moved: make it start at {t} instead, on \
             the same day and with the same duration."
        ),
        complexity: 3,
        params: params(&[
            ("title", j(title)),
            ("date", j(date.iso())),
            ("from", j(&f)),
            ("to", j(&t)),
        ]),
        apps: vec![App::Calendar],
        answer: None,
        check: Box::new(check),
        subgoals: vec![
            calendar_open(),
            SubGoal::new(
                "event_open",
                format!("Open the \"{title}\" event {when}."),
                move |_, a| a.screen == event_key,
            ),
            SubGoal::new(
                "editor_open",
                format!("Open the editor of the \"{title}\" event {when}."),
                move |_, a| a.screen == edit_key,
            ),
            SubGoal::new(
                "rescheduled",
                format!("Make the \"{title}\" event {when} start at {t}."),
                move |_, a| a.device.events.iter().any(|e| e.id == id && e.start == to),
            ),
        ],
        plan,
    }
}

fn schedule_query(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    let date = TODAY.add_days(rng.random_range(0..=6));
    let at = Time::new(rng.random_range(8..=18), 30 * rng.random_range(0..2u8));
    // Nothing else on that day covers that time.
    data.events.retain(|e| !(e.date == date && covers(e, at)));
    let title = NEW_TITLES.choose(rng).copied().unwrap_or("Meeting");
    let dur = random_duration(rng);
    add_event(data, title, date, at, dur);
    // Distractors: other events at the same time on other days, and others on the same day.
    for _ in 0..rng.random_range(1..=2) {
        let d = date.add_days(*[-1i64, 1, 7].choose(rng).unwrap_or(&1));
        let t = NEW_TITLES.choose(rng).copied().unwrap_or("Meeting");
        if t != title {
            add_event(data, t, d, at, 60);
        }
    }
    for _ in 0..rng.random_range(1..=3) {
        let s = random_start(rng);
        let d = random_duration(rng);
        let probe = Event {
            id: 0,
            title: String::new(),
            date,
            start: s,
            duration_min: d,
            description: String::new(),
        };
        let clash = covers(&probe, at) || (s > at && s.minutes() < at.minutes() + dur);
        if !clash {
            let t = EVENT_TITLES.choose(rng).copied().unwrap_or("Meeting");
            add_event(data, t, date, s, d);
        }
    }
    let hhmm = at.hhmm();
    let mut plan = vec![PlanStep::Open(App::Calendar)];
    plan.extend(go_to(date));
    plan.push(answer(title));
    SimTask {
        instruction: format!(
            "What is on my schedule {} at {hhmm}? Answer with the event's title.",
            on_day(date)
        ),
        complexity: 3,
        params: params(&[("date", j(date.iso())), ("time", j(&hhmm))]),
        apps: vec![App::Calendar],
        answer: Some(title.to_string()),
        check: answer_check(title.to_string()),
        subgoals: vec![calendar_open(), day_shown(date)],
        plan,
    }
}

fn count_events(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    let date = TODAY.add_days(rng.random_range(1..=6));
    let n = rng.random_range(1..=6);
    let events = set_day(rng, data, date, n);
    let titles: Vec<String> = events.iter().map(|e| e.title.clone()).collect();
    neighbours(rng, data, date, &titles);
    let mut plan = vec![PlanStep::Open(App::Calendar)];
    plan.extend(go_to(date));
    plan.push(answer(&n.to_string()));
    SimTask {
        instruction: format!(
            "How many events do I have {}? Answer with a number.",
            on_day(date)
        ),
        complexity: 3,
        params: params(&[("date", j(date.iso()))]),
        apps: vec![App::Calendar],
        answer: Some(n.to_string()),
        check: answer_check(n.to_string()),
        subgoals: vec![calendar_open(), day_shown(date)],
        plan,
    }
}
