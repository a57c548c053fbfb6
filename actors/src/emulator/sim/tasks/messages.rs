//! Task templates: messages (send to a number, reply to the most recent conversation, resend
//! the last message sent, read or copy what someone last wrote, delete one message).

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::emulator::sim::apps::App;
use crate::emulator::sim::content::{phone_number, pick, MESSAGE_TEXTS};
use crate::emulator::sim::oracle::{answer, complete, tap, tap_row, type_into, PlanStep, Sel};
use crate::emulator::sim::state::{normalize_phone, Message, PhoneData, Thread};
use crate::emulator::sim::tasks::{
    answer_check, field, in_app, j, on_screen, params, part, SimTask, SubGoal, Template,
};
use crate::task::{fuzzy_eq, StateProbe, TaskKind, Verdict};

pub const TEMPLATES: &[Template] = &[
    Template {
        name: "messages.send",
        family: "messages",
        kinds: &[TaskKind::DataEntry],
        build: send,
    },
    Template {
        name: "messages.reply_recent",
        family: "messages",
        kinds: &[TaskKind::DataEntry, TaskKind::Navigation],
        build: reply_recent,
    },
    Template {
        name: "messages.resend_last",
        family: "messages",
        kinds: &[TaskKind::DataEntry, TaskKind::Retrieval],
        build: resend_last,
    },
    Template {
        name: "messages.read_last",
        family: "messages",
        kinds: &[TaskKind::Retrieval],
        build: read_last,
    },
    Template {
        name: "messages.copy_last",
        family: "messages",
        kinds: &[TaskKind::Retrieval, TaskKind::Navigation],
        build: copy_last,
    },
    Template {
        name: "messages.delete_message",
        family: "messages",
        kinds: &[TaskKind::Deletion],
        build: delete_message,
    },
];

/// What the user sends in tasks (none of the base content's texts).
pub const OUTGOING_TEXTS: &[&str] = &[
    "On my way now",
    "Can we push it to 7pm?",
    "Thanks so much for the help",
    "Don't forget the tickets",
    "Call me when you land",
    "I will bring dessert tonight",
    "Sounds good to me",
    "Start without me please",
    "Happy to help anytime",
    "Let's meet at the cafe",
    "Just got home safe",
    "Can you send me the photos?",
    "See you on Saturday",
    "I found your umbrella",
];

/// What people write to the user in tasks: details worth reading back.
pub const INCOMING_TEXTS: &[&str] = &[
    "The gate code is 4417",
    "My flight lands at 6:45 pm",
    "Dinner is at Luigi's on Pine Street",
    "The meeting room is B204",
    "I parked on level 3 near the exit",
    "The wifi password is bluefox22",
    "Her birthday is on March 3",
    "Table booked for 8 people at Nori",
    "The plumber comes Tuesday at noon",
    "Bring your passport tomorrow",
    "My new address is 12 Elm Road",
    "Pickup is at gate 5",
];

/// The thread with a number (numbers compare normalised).
pub fn thread_of<'a>(d: &'a PhoneData, number: &str) -> Option<&'a Thread> {
    let n = normalize_phone(number);
    d.threads.iter().find(|t| normalize_phone(&t.number) == n)
}

/// The conversation with `number` gained exactly one message, outgoing, saying `text`
/// (its earlier messages intact).
pub fn sent(before: &PhoneData, after: &PhoneData, number: &str, text: &str) -> bool {
    let prior: &[Message] = thread_of(before, number).map_or(&[], |t| &t.messages);
    let Some(t) = thread_of(after, number) else {
        return false;
    };
    t.messages.len() == prior.len() + 1
        && t.messages[..prior.len()] == *prior
        && t.messages
            .last()
            .is_some_and(|m| m.outgoing && fuzzy_eq(&m.text, text))
}

/// Every conversation but the one with `number` is unchanged, and none was added or removed.
pub fn others_intact(before: &PhoneData, after: &PhoneData, number: &str) -> bool {
    let n = normalize_phone(number);
    let rest = |d: &PhoneData| {
        let mut t: Vec<Thread> = d
            .threads
            .iter()
            .filter(|t| normalize_phone(&t.number) != n)
            .cloned()
            .collect();
        t.sort_by_key(|t| t.id);
        t
    };
    rest(before) == rest(after)
}

/// The parts of a "message sent" check: the message, the rest intact, Messages in front.
pub fn sent_parts(b: &StateProbe, a: &StateProbe, number: &str, text: &str) -> Vec<(String, bool)> {
    vec![
        part("message sent", sent(&b.device, &a.device, number, text)),
        part(
            "other conversations intact",
            others_intact(&b.device, &a.device, number),
        ),
        part("Messages in the foreground", in_app(a, App::Messages)),
    ]
}

/// A contact to talk with and the id of the conversation with them (created, with a little
/// history, when there is none): (name, number, thread id).
fn contact_thread(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> (String, String, u32) {
    let c = data.contacts[rng.random_range(0..data.contacts.len())].clone();
    // The name Messages shows for the number (the first contact with it).
    let name = data.display_name(&c.phone);
    if let Some(t) = thread_of(data, &c.phone) {
        return (name, c.phone, t.id);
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
    (name, c.phone, id)
}

/// Appends messages (oldest first) to a thread, the newest `newest` minutes ago, 3 minutes
/// apart; `newest` is clamped below the thread's current last message.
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

/// A random "minutes ago" for appended messages that keeps the thread's order plausible.
fn some_recent(rng: &mut ChaCha8Rng) -> u32 {
    rng.random_range(5..600)
}

fn thread_by_id(d: &PhoneData, id: u32) -> Option<&Thread> {
    d.threads.iter().find(|t| t.id == id)
}

/// Thread `id` lost exactly its message at `index`.
fn deleted_at(b: &PhoneData, a: &PhoneData, id: u32, index: usize) -> bool {
    let (Some(tb), Some(ta)) = (thread_by_id(b, id), thread_by_id(a, id)) else {
        return false;
    };
    let mut expected = tb.messages.clone();
    if index < expected.len() {
        expected.remove(index);
    }
    ta.messages.len() + 1 == tb.messages.len() && ta.messages == expected
}

fn thread_screen(id: u32) -> String {
    format!("messages/Thread({id})")
}

fn send(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    // Either a new number, or the number of an existing conversation (a stranger's or a
    // contact's): the message must land in that conversation.
    let existing: Vec<String> = data.threads.iter().map(|t| t.number.clone()).collect();
    let number = if !existing.is_empty() && rng.random_bool(0.4) {
        existing[rng.random_range(0..existing.len())].clone()
    } else {
        loop {
            let n = phone_number(rng);
            let taken = data
                .contacts
                .iter()
                .map(|c| &c.phone)
                .chain(existing.iter())
                .any(|p| normalize_phone(p) == normalize_phone(&n));
            if !taken {
                break n;
            }
        }
    };
    let text = pick(rng, OUTGOING_TEXTS).to_string();
    let (n1, t1) = (number.clone(), text.clone());
    let check = move |b: &StateProbe, a: &StateProbe, _: Option<&str>| {
        Verdict::from_parts(sent_parts(b, a, &n1, &t1))
    };
    let (n2, t2, n3, t3) = (number.clone(), text.clone(), number.clone(), text.clone());
    SimTask {
        instruction: format!("Send a text message to {number} saying \"{text}\"."),
        complexity: 2,
        params: params(&[("number", j(&number)), ("text", j(&text))]),
        apps: vec![App::Messages],
        answer: None,
        check: Box::new(check),
        subgoals: vec![
            SubGoal::new("messages_open", "Open the Messages app.", |_, a| {
                in_app(a, App::Messages)
            }),
            SubGoal::new(
                "recipient_entered",
                format!("Start a new conversation in Messages addressed to {number}."),
                move |_, a| {
                    on_screen(a, "messages/Compose")
                        && normalize_phone(field(a, "recipient")) == normalize_phone(&n2)
                },
            ),
            SubGoal::new(
                "message_typed",
                format!("Type the text message \"{text}\" in Messages, without sending it."),
                move |_, a| in_app(a, App::Messages) && fuzzy_eq(field(a, "compose"), &t2),
            ),
            SubGoal::new(
                "message_sent",
                format!("Send a text message to {number} saying \"{text}\"."),
                move |b, a| sent(&b.device, &a.device, &n3, &t3),
            ),
        ],
        plan: vec![
            PlanStep::Open(App::Messages),
            tap("start_chat"),
            type_into("recipient", &number),
            type_into("compose", &text),
            tap("send"),
            complete(),
        ],
    }
}

/// The shared shape of "type into a conversation and send" tasks.
fn conversation_send(
    instruction: String,
    name: String,
    number: String,
    tid: u32,
    text: String,
    params: serde_json::Value,
    sent_goal: String,
) -> SimTask {
    let (n1, t1) = (number.clone(), text.clone());
    let check = move |b: &StateProbe, a: &StateProbe, _: Option<&str>| {
        Verdict::from_parts(sent_parts(b, a, &n1, &t1))
    };
    let (t2, n3, t3) = (text.clone(), number.clone(), text.clone());
    let screen = thread_screen(tid);
    SimTask {
        instruction,
        complexity: 2,
        params,
        apps: vec![App::Messages],
        answer: None,
        check: Box::new(check),
        subgoals: vec![
            SubGoal::new("messages_open", "Open the Messages app.", |_, a| {
                in_app(a, App::Messages)
            }),
            SubGoal::new(
                "conversation_open",
                format!("Open the conversation with {name} in Messages."),
                move |_, a| on_screen(a, &screen),
            ),
            SubGoal::new(
                "message_typed",
                format!("Type \"{text}\" in the conversation with {name}, without sending it."),
                move |_, a| in_app(a, App::Messages) && fuzzy_eq(field(a, "compose"), &t2),
            ),
            SubGoal::new("message_sent", sent_goal, move |b, a| {
                sent(&b.device, &a.device, &n3, &t3)
            }),
        ],
        plan: vec![
            PlanStep::Open(App::Messages),
            tap_row("thread_row", &name),
            type_into("compose", &text),
            tap("send"),
            complete(),
        ],
    }
}

fn reply_recent(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    let (name, number, tid) = contact_thread(rng, data);
    // A fresh incoming message makes this conversation the most recent one.
    let incoming = pick(rng, INCOMING_TEXTS);
    let ago = rng.random_range(2..=25);
    append(data, tid, &[(false, incoming)], ago);
    let text = pick(rng, OUTGOING_TEXTS).to_string();
    conversation_send(
        format!("Reply to the most recent conversation in Messages with \"{text}\"."),
        name.clone(),
        number,
        tid,
        text.clone(),
        params(&[("contact", j(&name)), ("text", j(&text))]),
        format!("Reply \"{text}\" to the most recent conversation in Messages."),
    )
}

fn resend_last(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    let (name, number, tid) = contact_thread(rng, data);
    let text = pick(rng, OUTGOING_TEXTS).to_string();
    // The last message sent, then (usually) an answer from them, so it is not simply the
    // last bubble.
    let mut msgs = vec![(true, text.as_str())];
    let reply = pick(rng, MESSAGE_TEXTS);
    if rng.random_bool(0.7) {
        msgs.push((false, reply));
    }
    let newest = some_recent(rng);
    append(data, tid, &msgs, newest);
    conversation_send(
        format!("Resend the last message I sent to {name} in Messages."),
        name.clone(),
        number,
        tid,
        text.clone(),
        params(&[("contact", j(&name)), ("text", j(&text))]),
        format!("Send \"{text}\" to {name} again."),
    )
}

/// A conversation whose last incoming message is a distinctive one, usually followed by the
/// user's reply: (name, thread id, that message).
fn last_incoming(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> (String, u32, String) {
    let (name, _, tid) = contact_thread(rng, data);
    let text = pick(rng, INCOMING_TEXTS).to_string();
    let mut msgs = vec![(false, text.as_str())];
    let reply = pick(
        rng,
        &["Got it, thanks!", "Perfect", "OK, noted", "Great, see you"],
    );
    if rng.random_bool(0.6) {
        msgs.push((true, reply));
    }
    let newest = some_recent(rng);
    append(data, tid, &msgs, newest);
    (name, tid, text)
}

fn read_last(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    let (name, tid, text) = last_incoming(rng, data);
    let screen = thread_screen(tid);
    SimTask {
        instruction: format!(
            "What did {name} last text me? Answer with the exact text of their message."
        ),
        complexity: 2,
        params: params(&[("contact", j(&name))]),
        apps: vec![App::Messages],
        answer: Some(text.clone()),
        check: answer_check(text.clone()),
        subgoals: vec![
            SubGoal::new("messages_open", "Open the Messages app.", |_, a| {
                in_app(a, App::Messages)
            }),
            SubGoal::new(
                "conversation_open",
                format!("Open the conversation with {name} in Messages."),
                move |_, a| on_screen(a, &screen),
            ),
        ],
        plan: vec![
            PlanStep::Open(App::Messages),
            tap_row("thread_row", &name),
            answer(&text),
        ],
    }
}

fn copy_last(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    let (name, tid, text) = last_incoming(rng, data);
    let t1 = text.clone();
    let check = move |b: &StateProbe, a: &StateProbe, _: Option<&str>| {
        Verdict::from_parts(vec![
            part(
                "copied",
                a.device
                    .clipboard
                    .as_deref()
                    .is_some_and(|c| fuzzy_eq(c, &t1)),
            ),
            part("conversations intact", a.device.threads == b.device.threads),
        ])
    };
    let screen = thread_screen(tid);
    let t2 = text.clone();
    SimTask {
        instruction: format!("Copy the last message {name} sent me in Messages to the clipboard."),
        complexity: 2,
        params: params(&[("contact", j(&name))]),
        apps: vec![App::Messages],
        answer: None,
        check: Box::new(check),
        subgoals: vec![
            SubGoal::new("messages_open", "Open the Messages app.", |_, a| {
                in_app(a, App::Messages)
            }),
            SubGoal::new(
                "conversation_open",
                format!("Open the conversation with {name} in Messages."),
                move |_, a| on_screen(a, &screen),
            ),
            SubGoal::new(
                "text_copied",
                format!("Copy the message \"{text}\" to the clipboard."),
                move |_, a| {
                    a.device
                        .clipboard
                        .as_deref()
                        .is_some_and(|c| fuzzy_eq(c, &t2))
                },
            ),
        ],
        plan: vec![
            PlanStep::Open(App::Messages),
            tap_row("thread_row", &name),
            PlanStep::LongPress(Sel::row("message_text", &text)),
            tap_row("text1", "Copy text"),
            complete(),
        ],
    }
}

fn delete_message(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    let (name, _, tid) = contact_thread(rng, data);
    let text = pick(rng, INCOMING_TEXTS).to_string();
    let outgoing = rng.random_bool(0.3);
    // The target sits between other messages (the conversation stays non-empty).
    let after_it = pick(rng, MESSAGE_TEXTS);
    let newest = some_recent(rng);
    append(
        data,
        tid,
        &[(outgoing, text.as_str()), (rng.random_bool(0.5), after_it)],
        newest,
    );
    let index = thread_by_id(data, tid).map_or(0, |t| t.messages.len() - 2);
    let check = move |b: &StateProbe, a: &StateProbe, _: Option<&str>| {
        let number = thread_by_id(&b.device, tid).map_or(String::new(), |t| t.number.clone());
        Verdict::from_parts(vec![
            part(
                "message deleted",
                deleted_at(&b.device, &a.device, tid, index),
            ),
            part(
                "other conversations intact",
                others_intact(&b.device, &a.device, &number),
            ),
        ])
    };
    let screen = thread_screen(tid);
    let goal = move |b: &StateProbe, a: &StateProbe| deleted_at(&b.device, &a.device, tid, index);
    SimTask {
        instruction: format!(
            "In my conversation with {name} in Messages, delete the message \"{text}\"."
        ),
        complexity: 2,
        params: params(&[("contact", j(&name)), ("text", j(&text))]),
        apps: vec![App::Messages],
        answer: None,
        check: Box::new(check),
        subgoals: vec![
            SubGoal::new("messages_open", "Open the Messages app.", |_, a| {
                in_app(a, App::Messages)
            }),
            SubGoal::new(
                "conversation_open",
                format!("Open the conversation with {name} in Messages."),
                move |_, a| on_screen(a, &screen),
            ),
            SubGoal::new(
                "message_deleted",
                format!("Delete the message \"{text}\" from the conversation with {name}."),
                goal,
            ),
        ],
        plan: vec![
            PlanStep::Open(App::Messages),
            tap_row("thread_row", &name),
            PlanStep::LongPress(Sel::row("message_text", &text)),
            tap_row("text1", "Delete"),
            tap("button1"),
            complete(),
        ],
    }
}
