//! Task templates: cross-app (composite) tasks. Each touches two or three apps, and most of
//! them read a value in one app and enter it in another, so that the agent has to carry what
//! it saw across an app switch (episodic memory): a note shared by SMS, a contact's number
//! written into a note, a settings change then an app opened, an amount from a text entered as
//! an expense, a day's events listed in a note, an alarm before an event, a stranger's text
//! turned into a contact, the largest download named in a note, a copied message kept as a
//! note, a proposed meeting put in the calendar, a category total texted, Do Not Disturb plus
//! an alarm, a contact's number forwarded, an event's start time texted.
//!
//! As in AndroidWorld's composite tasks, a check's named parts give partial credit (the score
//! is their mean) and success needs all of them; every check also holds the rest of the device
//! to "nothing else changed" (runtime permissions, the id counter and the clipboard aside).

use rand::seq::{IndexedRandom, SliceRandom};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::emulator::sim::apps::calendar::{DEFAULT_DURATION, DEFAULT_START};
use crate::emulator::sim::apps::clock::alarm_form_key;
use crate::emulator::sim::apps::notes::{BODY_FIELD, TITLE_FIELD};
use crate::emulator::sim::apps::App;
use crate::emulator::sim::content::{
    fresh_name, pick, EVENT_TITLES, EXPENSE_CATEGORIES, FILE_EXTS, FILE_STEMS, LAST_NAMES,
    MESSAGE_TEXTS,
};
use crate::emulator::sim::oracle::{complete, tap, tap_row, type_into, PlanStep, Sel};
use crate::emulator::sim::state::{
    format_cents, normalize_phone, parse_cents, Alarm, Contact, Date, Event, Expense, File,
    Message, Note, PhoneData, Settings, Thread, Time, TODAY,
};
use crate::emulator::sim::tasks::calendar::{
    add_event, by_id as events_by_id, day_shown, go_to, on_day, random_duration, random_start,
};
use crate::emulator::sim::tasks::contacts::{fresh_phone, spoken_phone};
use crate::emulator::sim::tasks::expenses::{keys as expense_keys, minus};
use crate::emulator::sim::tasks::messages::{
    others_intact as threads_intact, sent, thread_of, INCOMING_TEXTS,
};
use crate::emulator::sim::tasks::{
    field, in_app, j, on_screen, params, part, SimTask, SubGoal, Template,
};
use crate::task::{fuzzy_eq, StateProbe, TaskKind, Verdict};

pub const TEMPLATES: &[Template] = &[
    Template {
        name: "cross_app.note_share_sms",
        family: "cross_app",
        kinds: &[TaskKind::DataEntry],
        build: note_share_sms,
    },
    Template {
        name: "cross_app.contact_phone_to_note",
        family: "cross_app",
        kinds: &[TaskKind::Retrieval, TaskKind::DataEntry],
        build: contact_phone_to_note,
    },
    Template {
        name: "cross_app.toggle_then_open",
        family: "cross_app",
        kinds: &[TaskKind::Toggle, TaskKind::Navigation],
        build: toggle_then_open,
    },
    Template {
        name: "cross_app.sms_expense",
        family: "cross_app",
        kinds: &[TaskKind::Retrieval, TaskKind::DataEntry],
        build: sms_expense,
    },
    Template {
        name: "cross_app.events_to_note",
        family: "cross_app",
        kinds: &[TaskKind::Retrieval, TaskKind::DataEntry],
        build: events_to_note,
    },
    Template {
        name: "cross_app.event_alarm",
        family: "cross_app",
        kinds: &[TaskKind::Retrieval, TaskKind::DataEntry],
        build: event_alarm,
    },
    Template {
        name: "cross_app.sms_contact",
        family: "cross_app",
        kinds: &[TaskKind::Retrieval, TaskKind::DataEntry],
        build: sms_contact,
    },
    Template {
        name: "cross_app.largest_file_to_note",
        family: "cross_app",
        kinds: &[TaskKind::Retrieval, TaskKind::DataEntry],
        build: largest_file_to_note,
    },
    Template {
        name: "cross_app.copy_sms_to_note",
        family: "cross_app",
        kinds: &[TaskKind::Retrieval, TaskKind::DataEntry],
        build: copy_sms_to_note,
    },
    Template {
        name: "cross_app.sms_event",
        family: "cross_app",
        kinds: &[TaskKind::Retrieval, TaskKind::DataEntry],
        build: sms_event,
    },
    Template {
        name: "cross_app.expense_total_sms",
        family: "cross_app",
        kinds: &[TaskKind::Retrieval, TaskKind::DataEntry],
        build: expense_total_sms,
    },
    Template {
        name: "cross_app.dnd_alarm",
        family: "cross_app",
        kinds: &[TaskKind::Toggle, TaskKind::DataEntry],
        build: dnd_alarm,
    },
    Template {
        name: "cross_app.share_contact_phone",
        family: "cross_app",
        kinds: &[TaskKind::Retrieval, TaskKind::DataEntry],
        build: share_contact_phone,
    },
    Template {
        name: "cross_app.event_time_sms",
        family: "cross_app",
        kinds: &[TaskKind::Retrieval, TaskKind::DataEntry],
        build: event_time_sms,
    },
];

// ---- shared helpers ----

/// The device is as it was, apart from what `keep` copies back from `before` (the data the
/// task may change), the runtime permissions (prompts are granted on the way), the id counter
/// and the clipboard.
pub fn unchanged_except(
    before: &PhoneData,
    after: &PhoneData,
    keep: fn(&mut PhoneData, &PhoneData),
) -> bool {
    let mut a = after.clone();
    a.permissions = before.permissions.clone();
    a.next_id = before.next_id;
    a.clipboard = before.clipboard.clone();
    keep(&mut a, before);
    a == *before
}

fn nothing_else(
    b: &StateProbe,
    a: &StateProbe,
    keep: fn(&mut PhoneData, &PhoneData),
) -> (String, bool) {
    part(
        "nothing else changed",
        unchanged_except(&b.device, &a.device, keep),
    )
}

fn app_open(app: App) -> SubGoal {
    let name = app.name();
    SubGoal::new(
        &format!("{}_open", name.to_lowercase()),
        format!("Open the {name} app."),
        move |_, a| in_app(a, app),
    )
}

/// Lower-cased, whitespace-collapsed.
fn norm(s: &str) -> String {
    s.split_whitespace()
        .collect::<Vec<_>>()
        .join(" ")
        .to_lowercase()
}

// Notes.

/// Notes of `after` that `before` did not have.
pub fn notes_added<'a>(before: &PhoneData, after: &'a PhoneData) -> Vec<&'a Note> {
    after
        .notes
        .iter()
        .filter(|n| !before.notes.iter().any(|o| o.id == n.id))
        .collect()
}

/// Every note of `before` is still there, unchanged.
pub fn notes_intact(before: &PhoneData, after: &PhoneData) -> bool {
    before.notes.iter().all(|n| after.notes.contains(n))
}

/// The parts of "one note added with this title, whose text passes `text_ok`".
fn note_parts(
    b: &StateProbe,
    a: &StateProbe,
    title: &str,
    text_ok: impl Fn(&str) -> bool,
) -> Vec<(String, bool)> {
    let new = notes_added(&b.device, &a.device);
    let one = (new.len() == 1).then(|| new[0]);
    vec![
        part("one note added", one.is_some()),
        part("note title", one.is_some_and(|n| fuzzy_eq(&n.title, title))),
        part("note text", one.is_some_and(|n| text_ok(&n.body))),
        part("other notes intact", notes_intact(&b.device, &a.device)),
    ]
}

/// Some note added since `before` has this title and a text that passes `text_ok`.
fn note_saved(b: &StateProbe, a: &StateProbe, title: &str, text_ok: impl Fn(&str) -> bool) -> bool {
    notes_added(&b.device, &a.device)
        .iter()
        .any(|n| fuzzy_eq(&n.title, title) && text_ok(&n.body))
}

fn note_title_taken(d: &PhoneData, title: &str) -> bool {
    d.notes.iter().any(|n| n.title.eq_ignore_ascii_case(title))
}

/// The oracle's steps from anywhere to a saved new note.
fn note_steps(title: &str, body: &str) -> Vec<PlanStep> {
    vec![
        PlanStep::Open(App::Notes),
        tap("add"),
        type_into(TITLE_FIELD, title),
        type_into(BODY_FIELD, body),
        tap("save"),
    ]
}

fn editor_open() -> SubGoal {
    SubGoal::new(
        "note_editor_open",
        "Start a new note in the Notes app.",
        |_, a| on_screen(a, "notes/New"),
    )
}

// Contacts and messages.

/// A contact whose full name and number no other contact shares, not among `not`.
fn pick_contact(rng: &mut ChaCha8Rng, data: &PhoneData, not: &[u32]) -> Contact {
    let unique: Vec<&Contact> = data
        .contacts
        .iter()
        .filter(|c| !not.contains(&c.id) && !c.phone.is_empty())
        .filter(|c| {
            data.contacts.iter().filter(|o| o.id != c.id).all(|o| {
                normalize_phone(&o.phone) != normalize_phone(&c.phone)
                    && o.full_name() != c.full_name()
            })
        })
        .collect();
    match unique.choose(rng) {
        Some(c) => (*c).clone(),
        None => data.contacts[rng.random_range(0..data.contacts.len())].clone(),
    }
}

/// Adds a contact with the same first name as `c` (a near miss for the eye).
fn add_namesake(rng: &mut ChaCha8Rng, data: &mut PhoneData, c: &Contact) {
    for _ in 0..20 {
        let last = pick(rng, LAST_NAMES).to_string();
        let taken = data
            .contacts
            .iter()
            .any(|o| o.first == c.first && o.last == last);
        if last != c.last && !taken {
            let phone = fresh_phone(rng, data);
            let id = data.fresh_id();
            data.contacts.push(Contact {
                id,
                first: c.first.clone(),
                last,
                phone,
                email: String::new(),
            });
            return;
        }
    }
}

/// The contacts other than the new ones are unchanged, and the new ones.
fn contacts_diff<'a>(before: &PhoneData, after: &'a PhoneData) -> (bool, Vec<&'a Contact>) {
    let intact = before
        .contacts
        .iter()
        .all(|c| after.contacts.iter().any(|a| a == c));
    let added = after
        .contacts
        .iter()
        .filter(|a| !before.contacts.iter().any(|b| b.id == a.id))
        .collect();
    (intact, added)
}

/// The conversation with a contact (created with a little history when there is none):
/// (the name Messages shows, number, thread id).
fn contact_thread(
    rng: &mut ChaCha8Rng,
    data: &mut PhoneData,
    c: &Contact,
) -> (String, String, u32) {
    let name = data.display_name(&c.phone);
    if let Some(t) = thread_of(data, &c.phone) {
        return (name, c.phone.clone(), t.id);
    }
    let id = data.fresh_id();
    let n = rng.random_range(1..=3u32);
    let base = rng.random_range(300..2_000u32);
    let messages = (0..n)
        .map(|k| Message {
            outgoing: rng.random_bool(0.4),
            text: pick(rng, MESSAGE_TEXTS).to_string(),
            minutes_ago: base + (n - k) * 9,
        })
        .collect();
    data.threads.push(Thread {
        id,
        number: c.phone.clone(),
        messages,
    });
    (name, c.phone.clone(), id)
}

/// Appends messages (oldest first) to a thread, the newest `newest` minutes ago, 3 minutes
/// apart (kept below the thread's current last message).
fn append(data: &mut PhoneData, id: u32, msgs: &[(bool, &str)], newest: u32) {
    let Some(t) = data.threads.iter_mut().find(|t| t.id == id) else {
        return;
    };
    let n = msgs.len() as u32;
    let last = t.last().map_or(5_000, |m| m.minutes_ago);
    let newest = newest.min(last.saturating_sub(3 * n + 1)).max(1);
    for (k, (outgoing, text)) in msgs.iter().enumerate() {
        t.messages.push(Message {
            outgoing: *outgoing,
            text: text.to_string(),
            minutes_ago: newest + (n - 1 - k as u32) * 3,
        });
    }
}

fn thread_screen(id: u32) -> String {
    format!("messages/Thread({id})")
}

fn conversation_open(name: &str, id: u32) -> SubGoal {
    let screen = thread_screen(id);
    SubGoal::new(
        "conversation_open",
        format!("Open the conversation with {name} in Messages."),
        move |_, a| on_screen(a, &screen),
    )
}

fn contact_open(name: &str, id: u32) -> SubGoal {
    let screen = format!("contacts/Detail({id})");
    SubGoal::new(
        "contact_open",
        format!("Open {name}'s page in Contacts."),
        move |_, a| on_screen(a, &screen),
    )
}

/// The conversation with `number` gained exactly one message, outgoing, whose text passes
/// `ok` (its earlier messages intact).
fn sent_where(
    before: &PhoneData,
    after: &PhoneData,
    number: &str,
    ok: impl Fn(&str) -> bool,
) -> bool {
    let prior: &[Message] = thread_of(before, number).map_or(&[], |t| &t.messages);
    let Some(t) = thread_of(after, number) else {
        return false;
    };
    t.messages.len() == prior.len() + 1
        && t.messages[..prior.len()] == *prior
        && t.messages.last().is_some_and(|m| m.outgoing && ok(&m.text))
}

/// The parts of "a text sent to `number` whose message passes `ok`".
fn sms_parts(
    b: &StateProbe,
    a: &StateProbe,
    number: &str,
    what: &str,
    ok: impl Fn(&str) -> bool,
) -> Vec<(String, bool)> {
    vec![
        part(what, sent_where(&b.device, &a.device, number, ok)),
        part(
            "other conversations intact",
            threads_intact(&b.device, &a.device, number),
        ),
        part("Messages in the foreground", in_app(a, App::Messages)),
    ]
}

/// The oracle's steps from anywhere to a sent text (`to`: a contact's name or a number).
fn sms_steps(to: &str, text: &str) -> Vec<PlanStep> {
    vec![
        PlanStep::Open(App::Messages),
        tap("start_chat"),
        type_into("recipient", to),
        type_into("compose", text),
        tap("send"),
    ]
}

fn message_typed(text: &str, to: &str) -> SubGoal {
    let t = text.to_string();
    SubGoal::new(
        "message_typed",
        format!("In Messages, type the message \"{text}\" to {to}, without sending it."),
        move |_, a| in_app(a, App::Messages) && fuzzy_eq(field(a, "compose"), &t),
    )
}

/// The digits of a text contain the phone number's.
fn mentions_phone(text: &str, phone: &str) -> bool {
    let digits: String = text.chars().filter(char::is_ascii_digit).collect();
    let p = normalize_phone(phone);
    !p.is_empty() && digits.contains(&p)
}

/// Amounts written in a text (`42.50`, `$1,204.07`, `12`), in cents.
fn amounts_in(text: &str) -> Vec<u64> {
    let mut out = Vec::new();
    let mut cur = String::new();
    for ch in text.chars().chain(std::iter::once(' ')) {
        if ch.is_ascii_digit() || ch == '.' || ch == ',' {
            cur.push(ch);
        } else if !cur.is_empty() {
            let token = cur.trim_matches(|c| c == '.' || c == ',');
            if let Some(c) = parse_cents(token) {
                out.push(c);
            }
            cur.clear();
        }
    }
    out
}

/// Times of day written in a text: `14:30`, `2:30 pm`, `2pm`, `2:30 p.m.`.
fn times_in(text: &str) -> Vec<Time> {
    let t = text
        .to_lowercase()
        .replace("a.m.", "am")
        .replace("p.m.", "pm");
    let chars: Vec<char> = t.chars().collect();
    let mut out = Vec::new();
    let mut i = 0;
    while i < chars.len() {
        if !chars[i].is_ascii_digit() || (i > 0 && chars[i - 1].is_ascii_digit()) {
            i += 1;
            continue;
        }
        let mut k = i;
        while k < chars.len() && chars[k].is_ascii_digit() {
            k += 1;
        }
        let hour: u32 = chars[i..k].iter().collect::<String>().parse().unwrap_or(99);
        let mut minute = None;
        if chars.get(k) == Some(&':')
            && chars.get(k + 1).is_some_and(char::is_ascii_digit)
            && chars.get(k + 2).is_some_and(char::is_ascii_digit)
        {
            let m: String = chars[k + 1..k + 3].iter().collect();
            minute = m.parse::<u32>().ok();
            k += 3;
        }
        let mut rest = k;
        while rest < chars.len() && chars[rest] == ' ' {
            rest += 1;
        }
        let suffix: String = chars[rest..(rest + 2).min(chars.len())].iter().collect();
        let ampm = match suffix.as_str() {
            "am" => Some(false),
            "pm" => Some(true),
            _ => None,
        };
        let h = match ampm {
            Some(pm) if (1..=12).contains(&hour) => Some(hour % 12 + if pm { 12 } else { 0 }),
            Some(_) => None,
            None if minute.is_some() && hour < 24 => Some(hour),
            None => None,
        };
        if let Some(h) = h {
            let m = minute.unwrap_or(0);
            if m < 60 {
                out.push(Time::new(h as u8, m as u8));
            }
        }
        i = k.max(i + 1);
    }
    out
}

/// `7:30 pm`, `8 pm`, `12:15 pm`.
fn twelve_hour(t: Time) -> String {
    let h = if t.hour.is_multiple_of(12) {
        12
    } else {
        t.hour % 12
    };
    let ampm = if t.hour < 12 { "am" } else { "pm" };
    if t.minute == 0 {
        format!("{h} {ampm}")
    } else {
        format!("{h}:{:02} {ampm}", t.minute)
    }
}

// Calendar.

/// Events added since `before`.
fn events_added<'a>(b: &StateProbe, a: &'a StateProbe) -> Vec<&'a Event> {
    a.device
        .events
        .iter()
        .filter(|x| !b.device.events.iter().any(|y| y.id == x.id))
        .collect()
}

/// Titles of events tasks add (none is among the base content's titles).
const EVENT_NAMES: &[&str] = &[
    "Visa interview",
    "Apartment viewing",
    "Tax advisor",
    "Pottery workshop",
    "School recital",
    "Vet appointment",
    "Swimming lesson",
    "Call with the bank",
    "Quarterly planning",
    "Guitar practice",
    "Dentist checkup",
    "Team retrospective",
];

// Clock.

fn alarms_by_id(alarms: &[Alarm]) -> Vec<Alarm> {
    let mut v = alarms.to_vec();
    v.sort_by_key(|a| a.id);
    v
}

fn alarms_added<'a>(b: &StateProbe, a: &'a StateProbe) -> Vec<&'a Alarm> {
    a.device
        .clock
        .alarms
        .iter()
        .filter(|x| !b.device.clock.alarms.iter().any(|y| y.id == x.id))
        .collect()
}

/// The parts of "one alarm added at `time` labelled `label`, turned on".
fn alarm_parts(b: &StateProbe, a: &StateProbe, time: Time, label: &str) -> Vec<(String, bool)> {
    let new = alarms_added(b, a);
    let one = (new.len() == 1).then(|| new[0]);
    let ids: Vec<u32> = new.iter().map(|x| x.id).collect();
    let rest: Vec<Alarm> = alarms_by_id(&a.device.clock.alarms)
        .into_iter()
        .filter(|x| !ids.contains(&x.id))
        .collect();
    vec![
        part("one alarm added", one.is_some()),
        part("alarm time", one.is_some_and(|x| x.time == time)),
        part(
            "alarm label",
            one.is_some_and(|x| fuzzy_eq(&x.label, label)),
        ),
        part("alarm on", one.is_some_and(|x| x.enabled)),
        part(
            "other alarms intact",
            rest == alarms_by_id(&b.device.clock.alarms),
        ),
    ]
}

/// The oracle's steps from anywhere to a saved alarm.
fn alarm_steps(time: Time, label: &str) -> Vec<PlanStep> {
    vec![
        PlanStep::Open(App::Clock),
        tap("add_alarm"),
        type_into("hour", &format!("{:02}", time.hour)),
        type_into("minute", &format!("{:02}", time.minute)),
        type_into("label", label),
        tap("save"),
    ]
}

fn alarm_goals(time: Time, label: &str) -> Vec<SubGoal> {
    let hhmm = time.hhmm();
    let l = label.to_string();
    vec![
        SubGoal::new(
            "alarm_form_open",
            "Open the form for a new alarm in the Clock app.",
            |_, a| on_screen(a, &alarm_form_key(None)),
        ),
        SubGoal::new(
            "alarm_saved",
            format!("Set an alarm at {hhmm} labelled \"{label}\"."),
            move |b, a| {
                alarms_added(b, a)
                    .iter()
                    .any(|x| x.time == time && fuzzy_eq(&x.label, &l))
            },
        ),
    ]
}

/// No alarm is set at this time yet.
fn alarm_time_free(data: &PhoneData, t: Time) -> bool {
    !data.clock.alarms.iter().any(|a| a.time == t)
}

// Expenses.

fn push_expense(data: &mut PhoneData, name: &str, cents: u64, category: &str) {
    let id = data.fresh_id();
    data.expenses.push(Expense {
        id,
        name: name.to_string(),
        amount_cents: cents,
        category: category.to_string(),
        note: String::new(),
    });
}

/// An amount in cents, sometimes a round one.
fn amount(rng: &mut ChaCha8Rng, lo: u64, hi: u64) -> u64 {
    let c = rng.random_range(lo..hi);
    if rng.random_bool(0.3) {
        (c / 100).max(1) * 100
    } else {
        c
    }
}

// ---- the templates ----

/// (title, text) of notes worth sharing.
const SHARE_NOTES: &[(&str, &str)] = &[
    ("Gate code", "The gate code is 5512, then press the bell"),
    ("Dinner plan", "Table for four at Nori at 8, I will book it"),
    ("Party supplies", "Balloons, candles, paper cups and ice"),
    (
        "Beach day",
        "Bring a towel, sunscreen and two bottles of water",
    ),
    (
        "Hiking route",
        "Start at the north lot, take the ridge trail",
    ),
    ("Book picks", "The Overstory, Piranesi and Circe"),
    (
        "Weekend plan",
        "Farmers market Saturday, brunch Sunday at 11",
    ),
    ("Wifi details", "Network HomeNet-5G, password bluefox22"),
    ("Train times", "The 7:42 from Central, back on the 18:10"),
    (
        "Gift list",
        "Scarf for Mia, puzzle for Leo, tea for Grandma",
    ),
    ("Moving day", "The van comes at 9, boxes go to the garage"),
    ("Soup recipe", "Two leeks, four potatoes, stock and cream"),
];

fn note_share_sms(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    let free: Vec<&(&str, &str)> = SHARE_NOTES
        .iter()
        .filter(|(t, _)| !note_title_taken(data, t))
        .collect();
    let (title, body) = **free.choose(rng).unwrap_or(&&SHARE_NOTES[0]);
    // A contact (by name), or a number: a new one or a stranger's conversation.
    let (to, number) = if rng.random_bool(0.6) {
        let c = pick_contact(rng, data, &[]);
        (c.full_name(), c.phone)
    } else {
        let strangers: Vec<String> = data
            .threads
            .iter()
            .filter(|t| data.contact_for_number(&t.number).is_none())
            .map(|t| t.number.clone())
            .collect();
        let n = match strangers.choose(rng) {
            Some(n) if rng.random_bool(0.4) => n.clone(),
            _ => fresh_phone(rng, data),
        };
        (n.clone(), n)
    };
    let (t1, b1, n1) = (title.to_string(), body.to_string(), number.clone());
    let check = move |b: &StateProbe, a: &StateProbe, _: Option<&str>| {
        let mut parts = note_parts(b, a, &t1, |x| fuzzy_eq(x, &b1));
        parts.extend(sms_parts(b, a, &n1, "note text sent", |x| fuzzy_eq(x, &b1)));
        parts.push(nothing_else(b, a, |x, b| {
            x.notes = b.notes.clone();
            x.threads = b.threads.clone();
        }));
        Verdict::from_parts(parts)
    };
    let mut plan = note_steps(title, body);
    plan.extend(sms_steps(&to, body));
    plan.push(complete());
    let (t2, b2) = (title.to_string(), body.to_string());
    let (n3, b3) = (number.clone(), body.to_string());
    SimTask {
        instruction: format!(
            "In the Notes app, create a note titled \"{title}\" with the text \"{body}\". Then \
             send the same text to {to} in Messages."
        ),
        complexity: 4,
        params: params(&[("title", j(title)), ("text", j(body)), ("to", j(&to))]),
        apps: vec![App::Notes, App::Messages],
        answer: None,
        check: Box::new(check),
        subgoals: vec![
            app_open(App::Notes),
            editor_open(),
            SubGoal::new(
                "note_saved",
                format!(
                    "In the Notes app, create a note titled \"{title}\" with the text \"{body}\"."
                ),
                move |b, a| note_saved(b, a, &t2, |x| fuzzy_eq(x, &b2)),
            ),
            app_open(App::Messages),
            message_typed(body, &to),
            SubGoal::new(
                "message_sent",
                format!("Send the text \"{body}\" to {to}."),
                move |b, a| sent(&b.device, &a.device, &n3, &b3),
            ),
        ],
        plan,
    }
}

fn contact_phone_to_note(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    let c = pick_contact(rng, data, &[]);
    if rng.random_bool(0.6) {
        add_namesake(rng, data, &c);
    }
    let name = c.full_name();
    let title = format!("{}'s number", c.first);
    let (t1, p1) = (title.clone(), c.phone.clone());
    let check = move |b: &StateProbe, a: &StateProbe, _: Option<&str>| {
        let mut parts = note_parts(b, a, &t1, |x| {
            normalize_phone(x) == normalize_phone(&p1) || mentions_phone(x, &p1)
        });
        parts.push(part(
            "contacts intact",
            a.device.contacts == b.device.contacts,
        ));
        parts.push(nothing_else(b, a, |x, b| x.notes = b.notes.clone()));
        Verdict::from_parts(parts)
    };
    let mut plan = vec![PlanStep::Open(App::Contacts), tap_row("contact_row", &name)];
    plan.extend(note_steps(&title, &c.phone));
    plan.push(complete());
    let (t2, p2) = (title.clone(), c.phone.clone());
    SimTask {
        instruction: format!(
            "Look up {name}'s phone number in Contacts, then create a note in the Notes app \
             titled \"{title}\" whose text is that phone number."
        ),
        complexity: 3,
        params: params(&[("name", j(&name)), ("title", j(&title))]),
        apps: vec![App::Contacts, App::Notes],
        answer: None,
        check: Box::new(check),
        subgoals: vec![
            app_open(App::Contacts),
            contact_open(&name, c.id),
            editor_open(),
            SubGoal::new(
                "note_saved",
                format!(
                    "Create a note titled \"{title}\" whose text is {}.",
                    c.phone
                ),
                move |b, a| note_saved(b, a, &t2, |x| mentions_phone(x, &p2)),
            ),
        ],
        plan,
    }
}

/// A settings switch of the toggle tasks: (label, settings row, page key, switch id, get, set).
type SwitchSpec = (
    &'static str,
    &'static str,
    &'static str,
    &'static str,
    fn(&Settings) -> bool,
    fn(&mut Settings, bool),
);

const SWITCHES: &[SwitchSpec] = &[
    (
        "Wi-Fi",
        "Network & internet",
        "settings/Network",
        "wifi",
        |s| s.wifi,
        |s, v| s.wifi = v,
    ),
    (
        "Bluetooth",
        "Connected devices",
        "settings/Connected",
        "bluetooth",
        |s| s.bluetooth,
        |s, v| s.bluetooth = v,
    ),
    (
        "the dark theme",
        "Display",
        "settings/Display",
        "dark_theme",
        |s| s.dark_theme,
        |s, v| s.dark_theme = v,
    ),
    (
        "Do Not Disturb",
        "Sound & vibration",
        "settings/Sound",
        "dnd",
        |s| s.do_not_disturb,
        |s, v| s.do_not_disturb = v,
    ),
];

fn toggle_then_open(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    let (label, row, page, id, get, set) = *SWITCHES.choose(rng).unwrap_or(&SWITCHES[0]);
    data.settings.airplane = false;
    let target = rng.random_bool(0.5);
    set(&mut data.settings, !target);
    let apps: Vec<App> = App::ALL
        .into_iter()
        .filter(|a| *a != App::Settings)
        .collect();
    let app = *apps.choose(rng).unwrap_or(&App::Clock);
    let word = if target { "on" } else { "off" };
    let check = move |b: &StateProbe, a: &StateProbe, _: Option<&str>| {
        let mut rest = a.device.settings.clone();
        set(&mut rest, get(&b.device.settings));
        Verdict::from_parts(vec![
            part(id, get(&a.device.settings) == target),
            part("other settings unchanged", rest == b.device.settings),
            part(&format!("{} in the foreground", app.name()), in_app(a, app)),
            nothing_else(b, a, |x, b| x.settings = b.settings.clone()),
        ])
    };
    SimTask {
        instruction: format!("Turn {label} {word}, then open the {} app.", app.name()),
        complexity: 2,
        params: params(&[
            ("setting", j(id)),
            ("value", j(target)),
            ("app", j(app.name())),
        ]),
        apps: vec![App::Settings, app],
        answer: None,
        check: Box::new(check),
        subgoals: vec![
            app_open(App::Settings),
            SubGoal::new(
                "page_open",
                format!("Open the {row} settings."),
                move |_, a| on_screen(a, page),
            ),
            SubGoal::new(
                &format!("{id}_{word}"),
                format!("Turn {label} {word}."),
                move |_, a| get(&a.device.settings) == target,
            ),
            SubGoal::new(
                "app_open",
                format!("Turn {label} {word}, then open the {} app.", app.name()),
                move |_, a| get(&a.device.settings) == target && in_app(a, app),
            ),
        ],
        plan: vec![
            PlanStep::Open(App::Settings),
            tap_row("row", row),
            tap(id),
            PlanStep::Open(app),
            complete(),
        ],
    }
}

/// What people pay for and tell the user about: (what they write, expense name, category).
const PAID_FOR: &[(&str, &str, &str)] = &[
    ("the concert tickets", "Concert tickets", "Entertainment"),
    ("the taxi to the airport", "Airport taxi", "Transport"),
    ("the pizza last night", "Pizza night", "Food"),
    ("the museum tickets", "Museum tickets", "Entertainment"),
    ("our share of the water bill", "Water bill", "Bills"),
    ("the birthday cake", "Birthday cake", "Food"),
    ("the train tickets", "Train tickets", "Transport"),
    ("the flu medicine", "Flu medicine", "Health"),
    ("the new doormat", "Doormat", "Shopping"),
    ("the bowling night", "Bowling", "Entertainment"),
    ("the hotel room", "Hotel night", "Other"),
    ("the paint and brushes", "Paint supplies", "Shopping"),
];

fn sms_expense(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    let c = pick_contact(rng, data, &[]);
    let (who, _, tid) = contact_thread(rng, data, &c);
    let mut items: Vec<&(&str, &str, &str)> = PAID_FOR.iter().collect();
    items.shuffle(rng);
    let (what, name, category) = *items[0];
    let cents = amount(rng, 500, 15_000);
    let text = format!(
        "I paid ${} for {what}. Can you add it to our expenses?",
        format_cents(cents)
    );
    let mut msgs = vec![(false, text.as_str())];
    if rng.random_bool(0.5) {
        msgs.push((true, "Sure, will do"));
    }
    let newest = rng.random_range(5..400);
    append(data, tid, &msgs, newest);
    // A distractor: someone else paid for something else.
    if rng.random_bool(0.6) {
        let other = pick_contact(rng, data, &[c.id]);
        if normalize_phone(&other.phone) != normalize_phone(&c.phone) {
            let (_, _, oid) = contact_thread(rng, data, &other);
            let (w2, _, _) = *items[1];
            let t2 = format!(
                "I paid ${} for {w2}, no rush to pay me back",
                format_cents(amount(rng, 500, 15_000))
            );
            let ago = rng.random_range(5..400);
            append(data, oid, &[(false, t2.as_str())], ago);
        }
    }
    let (n1, c1) = (name.to_string(), category.to_string());
    let check = move |b: &StateProbe, a: &StateProbe, _: Option<&str>| {
        let (kb, ka) = (expense_keys(&b.device), expense_keys(&a.device));
        let added = minus(&ka, &kb);
        let one = (added.len() == 1).then(|| &added[0]);
        Verdict::from_parts(vec![
            part("one expense added", one.is_some()),
            part("expense name", one.is_some_and(|k| fuzzy_eq(&k.0, &n1))),
            part("expense amount", one.is_some_and(|k| k.1 == cents)),
            part(
                "expense category",
                one.is_some_and(|k| k.2.eq_ignore_ascii_case(&c1)),
            ),
            part("no expense removed", minus(&kb, &ka).is_empty()),
            part("conversations intact", a.device.threads == b.device.threads),
            nothing_else(b, a, |x, b| x.expenses = b.expenses.clone()),
        ])
    };
    let shown = format_cents(cents);
    let mut plan = vec![
        PlanStep::Open(App::Messages),
        tap_row("thread_row", &who),
        PlanStep::Open(App::Expenses),
        tap("add"),
        type_into("name", name),
        type_into("amount", &shown),
        tap("category"),
        tap_row("text1", category),
        tap("save"),
    ];
    plan.push(complete());
    let (n2, c2) = (name.to_string(), category.to_string());
    SimTask {
        instruction: format!(
            "{who} texted me how much they paid for {what}. Add that amount in the Expenses \
             app as an expense named \"{name}\" in the {category} category."
        ),
        complexity: 3,
        params: params(&[
            ("contact", j(&who)),
            ("name", j(name)),
            ("amount", j(&shown)),
            ("category", j(category)),
        ]),
        apps: vec![App::Messages, App::Expenses],
        answer: None,
        check: Box::new(check),
        subgoals: vec![
            app_open(App::Messages),
            conversation_open(&who, tid),
            app_open(App::Expenses),
            SubGoal::new(
                "form_open",
                "Open the new-expense form in the Expenses app.",
                |_, a| on_screen(a, "expenses/New"),
            ),
            SubGoal::new(
                "expense_saved",
                format!("Add an expense \"{name}\" of {shown} in the {category} category."),
                move |b, a| {
                    minus(&expense_keys(&a.device), &expense_keys(&b.device))
                        .iter()
                        .any(|k| fuzzy_eq(&k.0, &n2) && k.1 == cents && k.2 == c2)
                },
            ),
        ],
        plan,
    }
}

/// Pieces of a list written as text: split on commas, semicolons, new lines and " and ".
fn list_pieces(text: &str) -> Vec<String> {
    norm(&text.replace(['\n', ';'], ","))
        .replace(" and ", ",")
        .split(',')
        .map(|p| p.trim().trim_end_matches('.').trim().to_string())
        .filter(|p| !p.is_empty())
        .collect()
}

/// The text lists `title`: as one of its pieces (fuzzily) or verbatim somewhere.
fn lists(text: &str, title: &str) -> bool {
    norm(text).contains(&norm(title)) || list_pieces(text).iter().any(|p| fuzzy_eq(p, title))
}

fn events_to_note(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    let date = TODAY.add_days(rng.random_range(1..=4));
    let n = rng.random_range(2..=3);
    data.events.retain(|e| e.date != date);
    let mut titles: Vec<&str> = EVENT_TITLES.to_vec();
    titles.shuffle(rng);
    let mut starts: Vec<Time> = Vec::new();
    while starts.len() < n {
        let t = random_start(rng);
        if !starts.contains(&t) {
            starts.push(t);
        }
    }
    for (t, title) in starts.iter().zip(&titles) {
        let dur = random_duration(rng);
        add_event(data, title, date, *t, dur);
    }
    let day: Vec<String> = data
        .events_on(date)
        .iter()
        .map(|e| e.title.clone())
        .collect();
    // Distractors on the neighbouring days, with other titles.
    for title in titles.iter().skip(n).take(2) {
        let d = date.add_days(if rng.random_bool(0.5) { 1 } else { -1 });
        let s = random_start(rng);
        add_event(data, title, d, s, 60);
    }
    let others: Vec<String> = data
        .events
        .iter()
        .filter(|e| e.date != date)
        .map(|e| e.title.clone())
        .filter(|t| !day.iter().any(|d| norm(d).contains(&norm(t))))
        .collect();
    let spoken = date.spoken();
    let title = format!("Plan for {spoken}");
    let body = day.join(", ");
    let (t1, d1, o1) = (title.clone(), day.clone(), others.clone());
    let check = move |b: &StateProbe, a: &StateProbe, _: Option<&str>| {
        let new = notes_added(&b.device, &a.device);
        let one = (new.len() == 1).then(|| new[0]);
        Verdict::from_parts(vec![
            part("one note added", one.is_some()),
            part("note title", one.is_some_and(|n| fuzzy_eq(&n.title, &t1))),
            part(
                "every event of the day listed",
                one.is_some_and(|n| d1.iter().all(|t| lists(&n.body, t))),
            ),
            part(
                "no other event listed",
                one.is_some_and(|n| !o1.iter().any(|t| norm(&n.body).contains(&norm(t)))),
            ),
            part("other notes intact", notes_intact(&b.device, &a.device)),
            part(
                "events intact",
                events_by_id(&a.device.events) == events_by_id(&b.device.events),
            ),
            nothing_else(b, a, |x, b| x.notes = b.notes.clone()),
        ])
    };
    let mut plan = vec![PlanStep::Open(App::Calendar)];
    plan.extend(go_to(date));
    plan.extend(note_steps(&title, &body));
    plan.push(complete());
    let (t2, d2) = (title.clone(), day.clone());
    SimTask {
        instruction: format!(
            "Create a note in the Notes app titled \"{title}\" that lists the titles of all my \
             calendar events {}, separated by commas.",
            on_day(date)
        ),
        complexity: 4,
        params: params(&[("date", j(date.iso())), ("title", j(&title))]),
        apps: vec![App::Calendar, App::Notes],
        answer: None,
        check: Box::new(check),
        subgoals: vec![
            app_open(App::Calendar),
            day_shown(date),
            editor_open(),
            SubGoal::new(
                "note_saved",
                format!("Create a note titled \"{title}\" with the text \"{body}\"."),
                move |b, a| note_saved(b, a, &t2, |x| d2.iter().all(|t| lists(x, t))),
            ),
        ],
        plan,
    }
}

fn event_alarm(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    let date = TODAY.add_days(1);
    let title = *EVENT_NAMES.choose(rng).unwrap_or(&"Visa interview");
    data.events.retain(|e| e.title != title);
    let offset = *[15u32, 30, 45, 60].choose(rng).unwrap_or(&30);
    let (start, time) = loop {
        let s = random_start(rng);
        let t = Time::from_minutes(s.minutes() - offset);
        if alarm_time_free(data, t) {
            break (s, t);
        }
    };
    let dur = random_duration(rng);
    add_event(data, title, date, start, dur);
    // The same event on another day (last week's, the next one), at another time.
    if rng.random_bool(0.7) {
        let other = TODAY.add_days(*[0i64, 2, 3, 7].choose(rng).unwrap_or(&2));
        let s = loop {
            let s = random_start(rng);
            if s != start {
                break s;
            }
        };
        add_event(data, title, other, s, dur);
    }
    let hhmm = time.hhmm();
    let check = move |b: &StateProbe, a: &StateProbe, _: Option<&str>| {
        let mut parts = alarm_parts(b, a, time, title);
        parts.push(part(
            "events intact",
            events_by_id(&a.device.events) == events_by_id(&b.device.events),
        ));
        parts.push(nothing_else(b, a, |x, b| {
            x.clock.alarms = b.clock.alarms.clone()
        }));
        Verdict::from_parts(parts)
    };
    let mut plan = vec![PlanStep::Open(App::Calendar)];
    plan.extend(go_to(date));
    plan.extend(alarm_steps(time, title));
    plan.push(complete());
    let mut subgoals = vec![
        app_open(App::Calendar),
        day_shown(date),
        app_open(App::Clock),
    ];
    subgoals.extend(alarm_goals(time, title));
    SimTask {
        instruction: format!(
            "I have \"{title}\" in my calendar tomorrow. Set an alarm in the Clock app {offset} \
             minutes before it starts, labelled \"{title}\"."
        ),
        complexity: 4,
        params: params(&[
            ("event", j(title)),
            ("offset_min", j(offset)),
            ("alarm", j(&hhmm)),
        ]),
        apps: vec![App::Calendar, App::Clock],
        answer: None,
        check: Box::new(check),
        subgoals,
        plan,
    }
}

const INTRO_PLACES: &[&str] = &[
    "the book club",
    "yoga class",
    "the climbing gym",
    "your sister's party",
    "the school board",
    "the running group",
    "the office downstairs",
    "the dog park",
];

fn sms_contact(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    let taken: Vec<(String, String)> = data
        .contacts
        .iter()
        .map(|c| (c.first.clone(), c.last.clone()))
        .collect();
    let (first, last) = fresh_name(rng, &taken);
    let fresh = fresh_phone(rng, data);
    let number = spoken_phone(rng, &fresh);
    let place = pick(rng, INTRO_PLACES);
    let text = format!("Hi, it's {first} {last} from {place}! This is my number, please save it.");
    let id = data.fresh_id();
    let mut messages = vec![Message {
        outgoing: false,
        text: text.clone(),
        minutes_ago: rng.random_range(3..=25),
    }];
    if rng.random_bool(0.4) {
        messages.insert(
            0,
            Message {
                outgoing: false,
                text: "Hello! Is this the right number?".into(),
                minutes_ago: messages[0].minutes_ago + 2,
            },
        );
    }
    data.threads.push(Thread {
        id,
        number: number.clone(),
        messages,
    });
    let name = format!("{first} {last}");
    let (n1, p1) = (name.clone(), number.clone());
    let check = move |b: &StateProbe, a: &StateProbe, _: Option<&str>| {
        let (intact, added) = contacts_diff(&b.device, &a.device);
        let one = (added.len() == 1).then(|| added[0]);
        Verdict::from_parts(vec![
            part("one contact added", one.is_some()),
            part(
                "contact name",
                one.is_some_and(|c| fuzzy_eq(&c.full_name(), &n1)),
            ),
            part(
                "contact phone",
                one.is_some_and(|c| normalize_phone(&c.phone) == normalize_phone(&p1)),
            ),
            part("other contacts intact", intact),
            part("conversations intact", a.device.threads == b.device.threads),
            nothing_else(b, a, |x, b| x.contacts = b.contacts.clone()),
        ])
    };
    let (f2, l2) = (first.clone(), last.clone());
    let (n3, p3) = (name.clone(), number.clone());
    SimTask {
        instruction: "My most recent text message is from someone who is not in my contacts \
                      yet. Add them in Contacts, with the first and last name they give in \
                      their message and the number they texted from."
            .into(),
        complexity: 4,
        params: params(&[("name", j(&name)), ("number", j(&number))]),
        apps: vec![App::Messages, App::Contacts],
        answer: None,
        check: Box::new(check),
        subgoals: vec![
            app_open(App::Messages),
            conversation_open(&number, id),
            app_open(App::Contacts),
            SubGoal::new(
                "form_open",
                "Open the new-contact form in Contacts.",
                |_, a| on_screen(a, "contacts/New"),
            ),
            SubGoal::new(
                "name_entered",
                format!("In a new contact form, enter the name {first} {last}."),
                move |_, a| {
                    on_screen(a, "contacts/New")
                        && fuzzy_eq(field(a, "first_name"), &f2)
                        && fuzzy_eq(field(a, "last_name"), &l2)
                },
            ),
            SubGoal::new(
                "contact_saved",
                format!("Add a contact named {name} with the number {number}."),
                move |b, a| {
                    contacts_diff(&b.device, &a.device).1.iter().any(|c| {
                        fuzzy_eq(&c.full_name(), &n3)
                            && normalize_phone(&c.phone) == normalize_phone(&p3)
                    })
                },
            ),
        ],
        plan: vec![
            PlanStep::Open(App::Messages),
            tap_row("thread_row", &number),
            PlanStep::Open(App::Contacts),
            tap("create_contact"),
            type_into("first_name", &first),
            type_into("last_name", &last),
            type_into("phone", &number),
            tap("save"),
            complete(),
        ],
    }
}

const FILE_STEMS_BIG: &[&str] = &[
    "backup",
    "video",
    "archive",
    "podcast",
    "dataset",
    "recording",
    "installer",
    "photos",
];
const FILE_EXTS_BIG: &[&str] = &["zip", "mp4", "pdf", "mp3", "iso", "tar"];

fn file_name(rng: &mut ChaCha8Rng, stems: &[&str], exts: &[&str]) -> String {
    format!(
        "{}_{}.{}",
        pick(rng, stems),
        rng.random_range(1..100),
        pick(rng, exts)
    )
}

fn largest_file_to_note(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    let folder = if rng.random_bool(0.7) {
        "Download"
    } else {
        "Documents"
    }
    .to_string();
    // Enough files to scroll sometimes.
    let want = rng.random_range(5..=11);
    let mut guard = 0;
    while data.files_in(&folder).len() < want && guard < 100 {
        guard += 1;
        let name = file_name(rng, FILE_STEMS, FILE_EXTS);
        if !data
            .files
            .iter()
            .any(|f| f.folder == folder && f.name == name)
        {
            let modified = data.files.iter().map(|f| f.modified).max().unwrap_or(0) + 1;
            data.files.push(File {
                folder: folder.clone(),
                name,
                size_kb: rng.random_range(12..9_000),
                modified,
            });
        }
    }
    // Names like the target's among the smaller files, so that the name gives nothing away.
    for _ in 0..rng.random_range(1..=2) {
        let name = file_name(rng, FILE_STEMS_BIG, FILE_EXTS_BIG);
        if !data
            .files
            .iter()
            .any(|f| f.folder == folder && f.name == name)
        {
            let modified = data.files.iter().map(|f| f.modified).max().unwrap_or(0) + 1;
            data.files.push(File {
                folder: folder.clone(),
                name,
                size_kb: rng.random_range(12..9_000),
                modified,
            });
        }
    }
    let target = loop {
        let n = if rng.random_bool(0.5) {
            file_name(rng, FILE_STEMS_BIG, FILE_EXTS_BIG)
        } else {
            file_name(rng, FILE_STEMS, FILE_EXTS)
        };
        if !data.files.iter().any(|f| f.folder == folder && f.name == n) {
            break n;
        }
    };
    // Clearly the largest (at least a quarter larger than the runner-up, as the list shows
    // sizes rounded to 0.1 MB).
    let max = data
        .files_in(&folder)
        .iter()
        .map(|f| f.size_kb)
        .max()
        .unwrap_or(100);
    let size = max + max / 4 + rng.random_range(300..4_000);
    let modified = data.files.iter().map(|f| f.modified).max().unwrap_or(0) + 1;
    data.files.push(File {
        folder: folder.clone(),
        name: target.clone(),
        size_kb: size,
        modified,
    });
    // A file larger still, in another folder.
    if rng.random_bool(0.5) {
        let other = if folder == "Download" {
            "Documents"
        } else {
            "Download"
        };
        let name = file_name(rng, FILE_STEMS_BIG, FILE_EXTS_BIG);
        if !data
            .files
            .iter()
            .any(|f| f.folder == other && f.name == name)
        {
            data.files.push(File {
                folder: other.to_string(),
                name,
                size_kb: size + rng.random_range(500..5_000),
                modified: modified + 1,
            });
        }
    }
    let title = pick(
        rng,
        &[
            "Largest file",
            "Biggest file",
            "Space hog",
            "File to clean up",
        ],
    )
    .to_string();
    let (t1, f1) = (title.clone(), target.clone());
    let check = move |b: &StateProbe, a: &StateProbe, _: Option<&str>| {
        let mut parts = note_parts(b, a, &t1, |x| {
            fuzzy_eq(x.trim(), &f1) || norm(x).contains(&norm(&f1))
        });
        parts.push(part("files intact", a.device.files == b.device.files));
        parts.push(nothing_else(b, a, |x, b| x.notes = b.notes.clone()));
        Verdict::from_parts(parts)
    };
    let mut plan = vec![
        PlanStep::Open(App::Files),
        tap_row("folder_row", &folder),
        tap_row("file_row", &target),
    ];
    plan.extend(note_steps(&title, &target));
    plan.push(complete());
    let folder_key = format!("files/Folder({folder:?})");
    let (t2, f2) = (title.clone(), target.clone());
    SimTask {
        instruction: format!(
            "Find the largest file in the {folder} folder of the Files app, then create a note \
             in the Notes app titled \"{title}\" whose text is that file's name."
        ),
        complexity: 4,
        params: params(&[("folder", j(&folder)), ("title", j(&title))]),
        apps: vec![App::Files, App::Notes],
        answer: None,
        check: Box::new(check),
        subgoals: vec![
            app_open(App::Files),
            SubGoal::new(
                "folder_open",
                format!("Open the {folder} folder in the Files app."),
                move |_, a| on_screen(a, &folder_key),
            ),
            editor_open(),
            SubGoal::new(
                "note_saved",
                format!("Create a note titled \"{title}\" with the text \"{target}\"."),
                move |b, a| note_saved(b, a, &t2, |x| norm(x).contains(&norm(&f2))),
            ),
        ],
        plan,
    }
}

fn copy_sms_to_note(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    let c = pick_contact(rng, data, &[]);
    let (who, _, tid) = contact_thread(rng, data, &c);
    let text = pick(rng, INCOMING_TEXTS).to_string();
    let mut msgs = vec![(false, text.as_str())];
    let reply = pick(
        rng,
        &["Got it, thanks!", "Perfect", "OK, noted", "Great, see you"],
    );
    if rng.random_bool(0.6) {
        msgs.push((true, reply));
    }
    let newest = rng.random_range(5..600);
    append(data, tid, &msgs, newest);
    let title = format!("From {}", c.first);
    let (t1, x1) = (title.clone(), text.clone());
    let check = move |b: &StateProbe, a: &StateProbe, _: Option<&str>| {
        let mut parts = vec![part(
            "message copied",
            a.device
                .clipboard
                .as_deref()
                .is_some_and(|c| fuzzy_eq(c, &x1)),
        )];
        parts.extend(note_parts(b, a, &t1, |x| fuzzy_eq(x, &x1)));
        parts.push(part(
            "conversations intact",
            a.device.threads == b.device.threads,
        ));
        parts.push(nothing_else(b, a, |x, b| x.notes = b.notes.clone()));
        Verdict::from_parts(parts)
    };
    let mut plan = vec![
        PlanStep::Open(App::Messages),
        tap_row("thread_row", &who),
        PlanStep::LongPress(Sel::row("message_text", &text)),
        tap_row("text1", "Copy text"),
    ];
    plan.extend(note_steps(&title, &text));
    plan.push(complete());
    let (x2, t3, x3) = (text.clone(), title.clone(), text.clone());
    SimTask {
        instruction: format!(
            "In Messages, copy the last message {who} sent me to the clipboard. Then create a \
             note in the Notes app titled \"{title}\" whose text is that message."
        ),
        complexity: 4,
        params: params(&[("contact", j(&who)), ("title", j(&title))]),
        apps: vec![App::Messages, App::Notes],
        answer: None,
        check: Box::new(check),
        subgoals: vec![
            app_open(App::Messages),
            conversation_open(&who, tid),
            SubGoal::new(
                "text_copied",
                format!("Copy the message \"{text}\" to the clipboard."),
                move |_, a| {
                    a.device
                        .clipboard
                        .as_deref()
                        .is_some_and(|c| fuzzy_eq(c, &x2))
                },
            ),
            editor_open(),
            SubGoal::new(
                "note_saved",
                format!("Create a note titled \"{title}\" with the text \"{text}\"."),
                move |b, a| note_saved(b, a, &t3, |x| fuzzy_eq(x, &x3)),
            ),
        ],
        plan,
    }
}

/// Proposals people text: (message with `{date}` and `{time}`, the event's title).
const PROPOSALS: &[(&str, &str)] = &[
    (
        "Dinner at Rossi's on {date} at {time}?",
        "Dinner at Rossi's",
    ),
    (
        "Can we do the coffee catch-up on {date} at {time}?",
        "Coffee catch-up",
    ),
    ("Tennis on {date} at {time}, court 3?", "Tennis match"),
    (
        "Movie night at my place on {date}, starting {time}",
        "Movie night",
    ),
    (
        "The study group meets on {date} at {time} in the library",
        "Study group",
    ),
    (
        "Let's go hiking on {date}, meet at the trailhead at {time}",
        "Hiking trip",
    ),
    (
        "Piano recital is on {date} at {time}, hope you can come!",
        "Piano recital",
    ),
    (
        "Car pool to the game on {date}, I'll pick you up at {time}",
        "Game day",
    ),
];

fn proposal(template: &str, date: Date, time: Time) -> String {
    template
        .replace("{date}", &date.spoken())
        .replace("{time}", &twelve_hour(time))
}

fn sms_event(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    let c = pick_contact(rng, data, &[]);
    let (who, _, tid) = contact_thread(rng, data, &c);
    let mut props: Vec<&(&str, &str)> = PROPOSALS.iter().collect();
    props.shuffle(rng);
    let (msg, title) = *props[0];
    let date = TODAY.add_days(rng.random_range(2..=20));
    let start = loop {
        let t = Time::new(rng.random_range(8..=20), 15 * rng.random_range(0..4u8));
        if t.hhmm() != DEFAULT_START {
            break t;
        }
    };
    let dur = *[30u32, 45, 60, 90, 120].choose(rng).unwrap_or(&60);
    let text = proposal(msg, date, start);
    let mut msgs = vec![(false, text.as_str())];
    if rng.random_bool(0.4) {
        msgs.push((false, "Let me know!"));
    }
    let newest = rng.random_range(5..300);
    append(data, tid, &msgs, newest);
    // A distractor: someone else proposing something else.
    if rng.random_bool(0.5) {
        let other = pick_contact(rng, data, &[c.id]);
        if normalize_phone(&other.phone) != normalize_phone(&c.phone) {
            let (_, _, oid) = contact_thread(rng, data, &other);
            let (m2, _) = *props[1];
            let t2 = proposal(
                m2,
                date.add_days(rng.random_range(1..=5)),
                random_start(rng),
            );
            let ago = rng.random_range(5..300);
            append(data, oid, &[(false, t2.as_str())], ago);
        }
    }
    let t1 = title.to_string();
    let check = move |b: &StateProbe, a: &StateProbe, _: Option<&str>| {
        let new = events_added(b, a);
        let one = (new.len() == 1).then(|| new[0]);
        let ids: Vec<u32> = new.iter().map(|e| e.id).collect();
        let rest: Vec<Event> = events_by_id(&a.device.events)
            .into_iter()
            .filter(|e| !ids.contains(&e.id))
            .collect();
        Verdict::from_parts(vec![
            part("one event added", one.is_some()),
            part("event title", one.is_some_and(|e| fuzzy_eq(&e.title, &t1))),
            part("event date", one.is_some_and(|e| e.date == date)),
            part("event start", one.is_some_and(|e| e.start == start)),
            part("event duration", one.is_some_and(|e| e.duration_min == dur)),
            part(
                "other events intact",
                rest == events_by_id(&b.device.events),
            ),
            part("conversations intact", a.device.threads == b.device.threads),
            nothing_else(b, a, |x, b| x.events = b.events.clone()),
        ])
    };
    let mut plan = vec![
        PlanStep::Open(App::Messages),
        tap_row("thread_row", &who),
        PlanStep::Open(App::Calendar),
        tap("add_event"),
        type_into("title", title),
        type_into("date", &date.iso()),
        type_into("start", &start.hhmm()),
    ];
    if dur.to_string() != DEFAULT_DURATION {
        plan.push(type_into("duration", &dur.to_string()));
    }
    plan.extend([tap("save"), complete()]);
    let t2 = title.to_string();
    SimTask {
        instruction: format!(
            "{who} proposed a date and time in their last text. Add it to my calendar as an \
             event titled \"{title}\" at that date and time, lasting {dur} minutes."
        ),
        complexity: 5,
        params: params(&[
            ("contact", j(&who)),
            ("title", j(title)),
            ("date", j(date.iso())),
            ("start", j(start.hhmm())),
            ("duration_min", j(dur)),
        ]),
        apps: vec![App::Messages, App::Calendar],
        answer: None,
        check: Box::new(check),
        subgoals: vec![
            app_open(App::Messages),
            conversation_open(&who, tid),
            app_open(App::Calendar),
            SubGoal::new(
                "form_open",
                "Open the form for a new event in the Calendar app.",
                |_, a| on_screen(a, "calendar/NewEvent"),
            ),
            SubGoal::new(
                "when_entered",
                format!(
                    "Enter {} and {} as the new event's date and start time.",
                    date.iso(),
                    start.hhmm()
                ),
                move |_, a| {
                    on_screen(a, "calendar/NewEvent")
                        && Date::parse_iso(field(a, "date")) == Some(date)
                        && Time::parse(field(a, "start")) == Some(start)
                },
            ),
            SubGoal::new(
                "event_saved",
                format!(
                    "Save the event \"{title}\" on {} at {}.",
                    date.spoken(),
                    start.hhmm()
                ),
                move |b, a| {
                    events_added(b, a)
                        .iter()
                        .any(|e| e.date == date && e.start == start && fuzzy_eq(&e.title, &t2))
                },
            ),
        ],
        plan,
    }
}

/// Rows for a category total: (name, category).
const CATEGORY_ROWS: &[(&str, &str)] = &[
    ("Sushi takeout", "Food"),
    ("Birthday cake", "Food"),
    ("Farmers market", "Food"),
    ("Bakery", "Food"),
    ("Train ticket", "Transport"),
    ("Ferry ticket", "Transport"),
    ("Car wash", "Transport"),
    ("Bike repair", "Transport"),
    ("Water bill", "Bills"),
    ("Streaming plan", "Bills"),
    ("Home insurance", "Bills"),
    ("Museum entry", "Entertainment"),
    ("Bowling", "Entertainment"),
    ("Board game", "Entertainment"),
    ("Dentist visit", "Health"),
    ("Yoga class", "Health"),
    ("Vitamins", "Health"),
    ("Printer ink", "Shopping"),
    ("Flowers", "Shopping"),
    ("Rain jacket", "Shopping"),
    ("Laundry", "Other"),
    ("Hotel night", "Other"),
    ("Post office", "Other"),
];

fn expense_total_sms(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    let category = pick(rng, EXPENSE_CATEGORIES).to_string();
    let mine: Vec<&str> = CATEGORY_ROWS
        .iter()
        .filter(|(_, c)| *c == category)
        .map(|(n, _)| *n)
        .collect();
    let k = rng.random_range(2..=3);
    for name in mine.choose_multiple(rng, k).copied().collect::<Vec<_>>() {
        let cents = amount(rng, 200, 20_000);
        push_expense(data, name, cents, &category);
    }
    // Rows of other categories, so that the list is long and the total is not the grand one.
    for _ in 0..rng.random_range(3..=6) {
        let (name, cat) = *CATEGORY_ROWS.choose(rng).unwrap_or(&("Laundry", "Other"));
        if cat != category {
            let cents = amount(rng, 200, 20_000);
            push_expense(data, name, cents, cat);
        }
    }
    let sum: u64 = data
        .expenses
        .iter()
        .filter(|e| e.category == category)
        .map(|e| e.amount_cents)
        .sum();
    let total = format_cents(sum);
    let c = pick_contact(rng, data, &[]);
    let name = c.full_name();
    let number = c.phone.clone();
    let n1 = number.clone();
    let check = move |b: &StateProbe, a: &StateProbe, _: Option<&str>| {
        let mut parts = sms_parts(b, a, &n1, "total sent", |x| amounts_in(x).contains(&sum));
        parts.push(part(
            "expenses intact",
            expense_keys(&a.device) == expense_keys(&b.device),
        ));
        parts.push(nothing_else(b, a, |x, b| x.threads = b.threads.clone()));
        Verdict::from_parts(parts)
    };
    let mut plan = vec![
        PlanStep::Open(App::Expenses),
        tap("filter"),
        tap_row("text1", &category),
    ];
    plan.extend(sms_steps(&name, &total));
    plan.push(complete());
    let screen = format!("expenses/Category({category:?})");
    let n2 = number.clone();
    SimTask {
        instruction: format!(
            "Text {name} the total of my {category} expenses from the Expenses app, written as \
             a number like 42.50."
        ),
        complexity: 3,
        params: params(&[
            ("category", j(&category)),
            ("to", j(&name)),
            ("total", j(&total)),
        ]),
        apps: vec![App::Expenses, App::Messages],
        answer: None,
        check: Box::new(check),
        subgoals: vec![
            app_open(App::Expenses),
            SubGoal::new(
                "category_shown",
                format!("Show only the {category} expenses in the Expenses app."),
                move |_, a| on_screen(a, &screen),
            ),
            app_open(App::Messages),
            message_typed(&total, &name),
            SubGoal::new(
                "total_sent",
                format!("Text {name} \"{total}\"."),
                move |b, a| sent_where(&b.device, &a.device, &n2, |x| amounts_in(x).contains(&sum)),
            ),
        ],
        plan,
    }
}

const ALARM_LABELS: &[&str] = &[
    "Flight",
    "Early train",
    "Exam",
    "Marathon",
    "Airport pickup",
    "Job interview",
    "Ferry",
    "Sunrise hike",
];

fn dnd_alarm(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    data.settings.do_not_disturb = false;
    let label = pick(rng, ALARM_LABELS).to_string();
    data.clock.alarms.retain(|a| a.label != label);
    let time = loop {
        let t = Time::new(rng.random_range(4..=8), 5 * rng.random_range(0..12u8));
        if alarm_time_free(data, t) {
            break t;
        }
    };
    let hhmm = time.hhmm();
    let l1 = label.clone();
    let check = move |b: &StateProbe, a: &StateProbe, _: Option<&str>| {
        let mut rest = a.device.settings.clone();
        rest.do_not_disturb = b.device.settings.do_not_disturb;
        let mut parts = vec![
            part("Do Not Disturb on", a.device.settings.do_not_disturb),
            part("other settings unchanged", rest == b.device.settings),
        ];
        parts.extend(alarm_parts(b, a, time, &l1));
        parts.push(nothing_else(b, a, |x, b| {
            x.settings = b.settings.clone();
            x.clock.alarms = b.clock.alarms.clone();
        }));
        Verdict::from_parts(parts)
    };
    let mut plan = vec![
        PlanStep::Open(App::Settings),
        tap_row("row", "Sound & vibration"),
        tap("dnd"),
    ];
    plan.extend(alarm_steps(time, &label));
    plan.push(complete());
    let mut subgoals = vec![
        app_open(App::Settings),
        SubGoal::new(
            "sound_open",
            "Open the Sound & vibration settings.",
            |_, a| on_screen(a, "settings/Sound"),
        ),
        SubGoal::new("dnd_on", "Turn Do Not Disturb on.", |_, a| {
            a.device.settings.do_not_disturb
        }),
        app_open(App::Clock),
    ];
    subgoals.extend(alarm_goals(time, &label));
    SimTask {
        instruction: format!(
            "Turn on Do Not Disturb, and set an alarm in the Clock app for {hhmm} labelled \
             \"{label}\"."
        ),
        complexity: 4,
        params: params(&[("alarm", j(&hhmm)), ("label", j(&label))]),
        apps: vec![App::Settings, App::Clock],
        answer: None,
        check: Box::new(check),
        subgoals,
        plan,
    }
}

fn share_contact_phone(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    let x = pick_contact(rng, data, &[]);
    let y = pick_contact(rng, data, &[x.id]);
    if rng.random_bool(0.5) {
        add_namesake(rng, data, &x);
    }
    let (xname, yname) = (x.full_name(), y.full_name());
    let number = y.phone.clone();
    let (n1, p1) = (number.clone(), x.phone.clone());
    let check = move |b: &StateProbe, a: &StateProbe, _: Option<&str>| {
        let mut parts = sms_parts(b, a, &n1, "number sent", |t| mentions_phone(t, &p1));
        parts.push(part(
            "contacts intact",
            a.device.contacts == b.device.contacts,
        ));
        parts.push(nothing_else(b, a, |x, b| x.threads = b.threads.clone()));
        Verdict::from_parts(parts)
    };
    let mut plan = vec![
        PlanStep::Open(App::Contacts),
        tap_row("contact_row", &xname),
    ];
    plan.extend(sms_steps(&yname, &x.phone));
    plan.push(complete());
    let (n2, p2) = (number.clone(), x.phone.clone());
    SimTask {
        instruction: format!(
            "Look up {xname}'s phone number in Contacts and text it to {yname} in Messages."
        ),
        complexity: 3,
        params: params(&[("contact", j(&xname)), ("to", j(&yname))]),
        apps: vec![App::Contacts, App::Messages],
        answer: None,
        check: Box::new(check),
        subgoals: vec![
            app_open(App::Contacts),
            contact_open(&xname, x.id),
            app_open(App::Messages),
            message_typed(&x.phone, &yname),
            SubGoal::new(
                "number_sent",
                format!("Text {yname} the number {}.", x.phone),
                move |b, a| sent_where(&b.device, &a.device, &n2, |t| mentions_phone(t, &p2)),
            ),
        ],
        plan,
    }
}

fn event_time_sms(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    let date = TODAY.add_days(rng.random_range(0..=3));
    let title = *EVENT_NAMES.choose(rng).unwrap_or(&"Visa interview");
    data.events.retain(|e| e.title != title);
    let start = random_start(rng);
    let dur = random_duration(rng);
    add_event(data, title, date, start, dur);
    // The same title on another day, at another time.
    if rng.random_bool(0.7) {
        let other = date.add_days(*[-2i64, -1, 1, 2, 7].choose(rng).unwrap_or(&1));
        let s = loop {
            let s = random_start(rng);
            if s != start {
                break s;
            }
        };
        add_event(data, title, other, s, dur);
    }
    let c = pick_contact(rng, data, &[]);
    let name = c.full_name();
    let number = c.phone.clone();
    let hhmm = start.hhmm();
    let n1 = number.clone();
    let check = move |b: &StateProbe, a: &StateProbe, _: Option<&str>| {
        let mut parts = sms_parts(b, a, &n1, "start time sent", |t| {
            times_in(t).contains(&start)
        });
        parts.push(part(
            "events intact",
            events_by_id(&a.device.events) == events_by_id(&b.device.events),
        ));
        parts.push(nothing_else(b, a, |x, b| x.threads = b.threads.clone()));
        Verdict::from_parts(parts)
    };
    let text = format!("{title} starts at {hhmm}");
    let mut plan = vec![PlanStep::Open(App::Calendar)];
    plan.extend(go_to(date));
    plan.extend(sms_steps(&name, &text));
    plan.push(complete());
    let n2 = number.clone();
    let mut subgoals = vec![app_open(App::Calendar), day_shown(date)];
    subgoals.extend([
        app_open(App::Messages),
        message_typed(&text, &name),
        SubGoal::new(
            "time_sent",
            format!("Text {name} that \"{title}\" starts at {hhmm}."),
            move |b, a| sent_where(&b.device, &a.device, &n2, |t| times_in(t).contains(&start)),
        ),
    ]);
    SimTask {
        instruction: format!(
            "Text {name} the time my \"{title}\" event {} starts, like 14:30.",
            on_day(date)
        ),
        complexity: 4,
        params: params(&[
            ("event", j(title)),
            ("date", j(date.iso())),
            ("to", j(&name)),
            ("start", j(&hhmm)),
        ]),
        apps: vec![App::Calendar, App::Messages],
        answer: None,
        check: Box::new(check),
        subgoals,
        plan,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::emulator::env::Env;
    use crate::emulator::episode::{run_episode, StepHook};
    use crate::emulator::sim::{tasks, SimConfig, SimWorld};
    use crate::inference::policy::OraclePolicy;
    use crate::observation::Observation;
    use crate::trajectory::{Outcome, Step};

    type Loss = Box<dyn Fn(&mut PhoneData)>;

    /// Keeps the probe after the last step.
    struct Last(Option<StateProbe>);

    impl StepHook for Last {
        fn on_step(&mut self, _: &mut Step, _: &Observation, after: Option<&StateProbe>) {
            if let Some(after) = after {
                self.0 = Some(after.clone());
            }
        }
    }

    /// The oracle's run of an instance: (task, before, after, answer).
    fn solved(t: &Template, i: u32) -> (SimTask, StateProbe, StateProbe) {
        let inst = tasks::instance(t, 31, i);
        let mut world = SimWorld::new(SimConfig::default());
        let (_, sim) = SimWorld::build_world(world.config(), &inst).expect("world");
        world.reset(&inst).expect("reset");
        let before = world.probe().expect("probe");
        let mut last = Last(None);
        let rec = run_episode(&mut world, &mut OraclePolicy::new(), &inst, 0, &mut last)
            .expect("episode");
        assert_eq!(rec.outcome, Outcome::Success, "{} #{i}", t.name);
        (sim, before, last.0.expect("steps"))
    }

    /// Undoes the gist of what the agent did: every added row and every new message is
    /// garbled, and the settings are put back.
    fn garble(b: &PhoneData, a: &mut PhoneData) {
        a.settings = b.settings.clone();
        for n in &mut a.notes {
            if !b.notes.iter().any(|o| o.id == n.id) {
                n.body = "x".into();
            }
        }
        for e in &mut a.events {
            if !b.events.iter().any(|o| o.id == e.id) {
                e.start = Time::new(3, 3);
            }
        }
        for x in &mut a.clock.alarms {
            if !b.clock.alarms.iter().any(|o| o.id == x.id) {
                x.time = Time::new(3, 3);
            }
        }
        for c in &mut a.contacts {
            if !b.contacts.iter().any(|o| o.id == c.id) {
                c.phone = "1".into();
            }
        }
        for e in &mut a.expenses {
            if !b.expenses.iter().any(|o| o.id == e.id) {
                e.amount_cents += 1;
            }
        }
        for t in &mut a.threads {
            let old = b
                .threads
                .iter()
                .find(|o| o.id == t.id)
                .map_or(0, |o| o.messages.len());
            for m in t.messages.iter_mut().skip(old) {
                m.text = "ok".into();
            }
        }
    }

    #[test]
    fn checks_are_honest() {
        for t in TEMPLATES {
            for i in 0..6 {
                let (sim, before, after) = solved(t, i);
                let v = (sim.check)(&before, &after, None);
                assert!(v.passed(), "{} #{i}: {:?}", t.name, v.parts);
                let start = (sim.check)(&before, &before, None);
                assert!(start.score < 1.0, "{} #{i} passes initially", t.name);
                // Garbling what was done fails, but keeps the "intact" parts.
                let mut g = after.clone();
                garble(&before.device, &mut g.device);
                let v = (sim.check)(&before, &g, None);
                assert!(
                    !v.passed() && v.score > 0.0,
                    "{} #{i}: {:?}",
                    t.name,
                    v.parts
                );
                // Losing any row of the initial state, or a setting, fails.
                let d = &before.device;
                let mut losses: Vec<Loss> = Vec::new();
                if let Some(c) = d.contacts.first().map(|c| c.id) {
                    losses.push(Box::new(move |x| x.contacts.retain(|o| o.id != c)));
                }
                if let Some(n) = d.notes.first().map(|n| n.id) {
                    losses.push(Box::new(move |x| x.notes.retain(|o| o.id != n)));
                }
                if let Some(e) = d.events.first().map(|e| e.id) {
                    losses.push(Box::new(move |x| x.events.retain(|o| o.id != e)));
                }
                if let Some(e) = d.expenses.first().map(|e| e.id) {
                    losses.push(Box::new(move |x| x.expenses.retain(|o| o.id != e)));
                }
                if let Some(al) = d.clock.alarms.first().map(|a| a.id) {
                    losses.push(Box::new(move |x| x.clock.alarms.retain(|o| o.id != al)));
                }
                if let Some(th) = d.threads.first().map(|t| t.id) {
                    losses.push(Box::new(move |x| x.threads.retain(|o| o.id != th)));
                }
                losses.push(Box::new(|x| {
                    x.files.pop();
                }));
                losses.push(Box::new(|x| x.settings.location = !x.settings.location));
                for (k, lose) in losses.iter().enumerate() {
                    let mut l = after.clone();
                    lose(&mut l.device);
                    let v = (sim.check)(&before, &l, None);
                    assert!(!v.passed(), "{} #{i}: loss {k} passes", t.name);
                }
            }
        }
    }

    #[test]
    fn reads_amounts_and_times() {
        assert_eq!(amounts_in("It's $1,204.07 in total."), vec![120_407]);
        assert_eq!(amounts_in("42.50"), vec![4_250]);
        assert_eq!(amounts_in("12 and 3.5"), vec![1_200, 350]);
        assert_eq!(times_in("It starts at 14:30."), vec![Time::new(14, 30)]);
        assert_eq!(times_in("2:30 pm"), vec![Time::new(14, 30)]);
        assert_eq!(
            times_in("at 8pm, or 9 a.m."),
            vec![Time::new(20, 0), Time::new(9, 0)]
        );
        assert_eq!(times_in("12:15 am"), vec![Time::new(0, 15)]);
        assert!(times_in("room 204").is_empty());
        assert_eq!(twelve_hour(Time::new(19, 30)), "7:30 pm");
        assert_eq!(twelve_hour(Time::new(12, 0)), "12 pm");
        assert!(mentions_phone(
            "Her number: +1 (415) 555-0134",
            "415-555-0134"
        ));
        assert!(!mentions_phone("415-555-013", "415-555-0134"));
    }

    #[test]
    fn lists_titles() {
        assert!(lists("Yoga class, Haircut and Book club", "Book club"));
        assert!(lists("yoga clas; haircut", "Yoga class"));
        assert!(!lists("Haircut", "Yoga class"));
    }
}
