//! Messages: conversations by recency (names from Contacts), a conversation view with chat
//! bubbles grouped by day (it opens at the newest message) and a message field with Send;
//! long-press a message for Copy text / Delete, long-press a conversation to delete it, and
//! "Start chat" opens a new conversation with a To field (a number or a contact's name, with
//! contact suggestions that filter as you type).

use crate::emulator::sim::apps::ui::{Item, ScreenBuilder};
use crate::emulator::sim::apps::{App, Dialog, Ev as AppEv, Route, World};
use crate::emulator::sim::render::Icon;
use crate::emulator::sim::state::{
    contact_matches, normalize_phone, Contact, Message, Thread, TODAY,
};
use crate::emulator::sim::state::{NOW_HOUR, NOW_MINUTE};

#[derive(Clone, Debug, PartialEq)]
pub enum Page {
    /// The conversation list.
    List,
    /// One conversation, by thread id.
    Thread(u32),
    /// A new conversation: To and the first message.
    Compose,
}

impl Page {
    pub fn root() -> Page {
        Page::List
    }
}

#[derive(Clone, Debug, PartialEq)]
pub enum Ev {
    OpenThread(u32),
    StartChat,
    /// A contact suggestion on the compose screen (by contact id).
    PickRecipient(u32),
    /// Send from the compose screen.
    SendNew,
    /// Send in a conversation.
    Send(u32),
    /// Long-press on a message: (thread, index).
    MessageMenu(u32, usize),
    Copy(u32, usize),
    AskDeleteMessage(u32, usize),
    DeleteMessage(u32, usize),
    /// Long-press on a conversation.
    ThreadMenu(u32),
    AskDeleteThread(u32),
    DeleteThread(u32),
}

fn ev(e: Ev) -> AppEv {
    AppEv::Messages(e)
}

fn thread(w: &World, id: u32) -> Option<&Thread> {
    w.data.threads.iter().find(|t| t.id == id)
}

fn focused(w: &World, id: &str) -> bool {
    w.ui.focus.as_deref() == Some(id)
}

const NOW: u32 = NOW_HOUR as u32 * 60 + NOW_MINUTE as u32;

/// `8:05 AM`.
fn clock(minute_of_day: u32) -> String {
    let (h, m) = (minute_of_day / 60 % 24, minute_of_day % 60);
    let h12 = if h % 12 == 0 { 12 } else { h % 12 };
    format!("{h12}:{m:02} {}", if h < 12 { "AM" } else { "PM" })
}

/// Days before today (0 = today) of a message sent `minutes_ago` before now.
fn days_back(minutes_ago: u32) -> i64 {
    -(i64::from(NOW) - i64::from(minutes_ago)).div_euclid(24 * 60)
}

/// `Mon, Oct 12` (the long date without the year).
fn day_name(days: i64) -> String {
    let long = TODAY.add_days(-days).long();
    long.rsplit_once(' ')
        .map_or(long.clone(), |(d, _)| d.to_string())
}

/// How the conversation list shows a message's time.
pub fn time_label(minutes_ago: u32) -> String {
    if minutes_ago == 0 {
        return "Now".into();
    }
    if minutes_ago < 60 {
        return format!("{minutes_ago} min");
    }
    match days_back(minutes_ago) {
        0 => clock(NOW - minutes_ago),
        1 => "Yesterday".into(),
        d if d < 7 => day_name(d)[..3].to_string(),
        d => day_name(d)[5..].to_string(),
    }
}

/// The day header above a conversation's messages.
fn day_header(minutes_ago: u32) -> String {
    match days_back(minutes_ago) {
        0 => "Today".into(),
        1 => "Yesterday".into(),
        d => day_name(d),
    }
}

/// The route of a conversation; it opens scrolled to the newest message.
fn show_thread(w: &mut World, id: u32) {
    let r = Route::Messages(Page::Thread(id));
    w.ui.scroll.insert(r.key(), usize::MAX);
}

/// Opens the conversation with a number (the Contacts app's Message button): the thread when
/// there is one, else a new conversation addressed to it. Messages asks for its permission
/// first if it does not have it.
pub fn open_conversation(w: &mut World, number: &str) {
    let n = normalize_phone(number);
    let existing = w
        .data
        .threads
        .iter()
        .find(|t| normalize_phone(&t.number) == n)
        .map(|t| t.id);
    match existing {
        Some(id) => {
            w.ui.open_form(
                Route::Messages(Page::Thread(id)),
                &[("compose", String::new())],
            );
            show_thread(w, id);
        }
        None => w.ui.open_form(
            Route::Messages(Page::Compose),
            &[
                ("recipient", number.to_string()),
                ("compose", String::new()),
            ],
        ),
    }
    let pkg = App::Messages.package();
    if !w.data.permissions.get(pkg).copied().unwrap_or(true) {
        w.ui.dialog = Some(Dialog::Permission(App::Messages));
    }
}

/// The number a To field means: a contact's full name (or unique first name), or a number.
pub fn resolve_recipient(contacts: &[Contact], to: &str) -> Option<String> {
    let t = to.trim().to_lowercase();
    if t.is_empty() {
        return None;
    }
    if let Some(c) = contacts.iter().find(|c| c.full_name().to_lowercase() == t) {
        return Some(c.phone.clone());
    }
    let by_first: Vec<&Contact> = contacts
        .iter()
        .filter(|c| c.first.to_lowercase() == t)
        .collect();
    if let [c] = by_first.as_slice() {
        return Some(c.phone.clone());
    }
    let phone_like = t
        .chars()
        .all(|ch| ch.is_ascii_digit() || " +-().".contains(ch));
    (phone_like && normalize_phone(&t).len() >= 3).then(|| to.trim().to_string())
}

/// Appends an outgoing message to the thread with `number` (creating it); returns its id.
fn append_outgoing(w: &mut World, number: &str, text: &str) -> u32 {
    let n = normalize_phone(number);
    let message = Message {
        outgoing: true,
        text: text.to_string(),
        minutes_ago: 0,
    };
    if let Some(t) = w
        .data
        .threads
        .iter_mut()
        .find(|t| normalize_phone(&t.number) == n)
    {
        t.messages.push(message);
        return t.id;
    }
    let id = w.data.fresh_id();
    w.data.threads.push(Thread {
        id,
        number: number.to_string(),
        messages: vec![message],
    });
    id
}

pub fn build(page: &Page, w: &World, b: &mut ScreenBuilder<'_>) {
    match page {
        Page::List => {
            b.app_bar("Messages", false, &[]);
            let threads = w.data.threads_by_recency();
            if threads.is_empty() {
                b.empty("No conversations yet");
            }
            for t in threads {
                let name = w.data.display_name(&t.number);
                let (sub, time) = match t.last() {
                    Some(m) if m.outgoing => {
                        (format!("You: {}", m.text), time_label(m.minutes_ago))
                    }
                    Some(m) => (m.text.clone(), time_label(m.minutes_ago)),
                    None => (String::new(), String::new()),
                };
                b.item(Item {
                    id: "thread_row",
                    title: &name,
                    subtitle: Some(&sub),
                    icon: Some(Icon::Person),
                    trailing: Some(&time),
                    on_click: Some(ev(Ev::OpenThread(t.id))),
                    on_long_press: Some(ev(Ev::ThreadMenu(t.id))),
                    ..Item::default()
                });
            }
            b.fab(Icon::Message, "Start chat", "start_chat", ev(Ev::StartChat));
        }
        Page::Thread(id) => {
            let Some(t) = thread(w, *id) else {
                b.app_bar("Messages", true, &[]);
                b.empty("This conversation was deleted");
                return;
            };
            b.app_bar(&w.data.display_name(&t.number), true, &[]);
            let mut day = None;
            for (i, m) in t.messages.iter().enumerate() {
                let d = days_back(m.minutes_ago);
                if day != Some(d) {
                    b.section(&day_header(m.minutes_ago));
                    day = Some(d);
                }
                b.bubble(
                    "message_text",
                    &m.text,
                    m.outgoing,
                    Some(ev(Ev::MessageMenu(*id, i))),
                );
            }
            b.field(
                "compose",
                "Text message",
                w.ui.field("compose"),
                focused(w, "compose"),
            );
            b.button("send", "Send", ev(Ev::Send(*id)), false);
        }
        Page::Compose => {
            b.app_bar("New conversation", true, &[]);
            let to = w.ui.field("recipient");
            b.field("recipient", "To", to, focused(w, "recipient"));
            b.field(
                "compose",
                "Text message",
                w.ui.field("compose"),
                focused(w, "compose"),
            );
            b.button("send", "Send", ev(Ev::SendNew), false);
            // Once the To field names a contact, the suggestions give way.
            let digits = normalize_phone(to);
            let picked = w.data.contacts.iter().any(|c| {
                c.full_name().to_lowercase() == to.trim().to_lowercase()
                    || (!digits.is_empty() && normalize_phone(&c.phone) == digits)
            });
            let suggestions: Vec<&Contact> = w
                .data
                .contacts_sorted()
                .into_iter()
                .filter(|c| contact_matches(c, to))
                .collect();
            if !picked && !suggestions.is_empty() {
                b.section(if to.trim().is_empty() {
                    "All contacts"
                } else {
                    "Suggestions"
                });
                for c in suggestions {
                    b.item(Item {
                        id: "contact_suggestion",
                        title: &c.full_name(),
                        subtitle: Some(&c.phone),
                        icon: Some(Icon::Person),
                        on_click: Some(ev(Ev::PickRecipient(c.id))),
                        ..Item::default()
                    });
                }
            }
        }
    }
}

pub fn handle(e: Ev, w: &mut World) {
    match e {
        Ev::OpenThread(id) => {
            w.ui.open_form(
                Route::Messages(Page::Thread(id)),
                &[("compose", String::new())],
            );
            show_thread(w, id);
        }
        Ev::StartChat => w.ui.open_form(
            Route::Messages(Page::Compose),
            &[("recipient", String::new()), ("compose", String::new())],
        ),
        Ev::PickRecipient(cid) => {
            if let Some(c) = w.data.contacts.iter().find(|c| c.id == cid) {
                let name = c.full_name();
                w.ui.fields.insert("recipient".into(), name);
                w.ui.fields.entry("compose".into()).or_default();
                w.ui.focus = Some("compose".into());
            }
        }
        Ev::SendNew => {
            let text = w.ui.field("compose").trim().to_string();
            let Some(number) = resolve_recipient(&w.data.contacts, w.ui.field("recipient")) else {
                w.ui.toast("Enter a name or phone number");
                return;
            };
            if text.is_empty() {
                w.ui.toast("Type a message first");
                return;
            }
            let id = append_outgoing(w, &number, &text);
            w.ui.replace(Route::Messages(Page::Thread(id)));
            w.ui.fields.clear();
            w.ui.fields.insert("compose".into(), String::new());
            show_thread(w, id);
        }
        Ev::Send(id) => {
            let text = w.ui.field("compose").trim().to_string();
            if text.is_empty() {
                return;
            }
            let Some(number) = thread(w, id).map(|t| t.number.clone()) else {
                return;
            };
            append_outgoing(w, &number, &text);
            w.ui.fields.insert("compose".into(), String::new());
            show_thread(w, id);
        }
        Ev::MessageMenu(id, i) => {
            if thread(w, id).is_some_and(|t| i < t.messages.len()) {
                w.ui.dialog = Some(Dialog::Choice {
                    title: "Message options".into(),
                    options: vec![
                        ("Copy text".into(), ev(Ev::Copy(id, i))),
                        ("Delete".into(), ev(Ev::AskDeleteMessage(id, i))),
                    ],
                    selected: None,
                });
            }
        }
        Ev::Copy(id, i) => {
            w.ui.dialog = None;
            if let Some(m) = thread(w, id).and_then(|t| t.messages.get(i)) {
                w.data.clipboard = Some(m.text.clone());
                w.ui.toast("Copied to clipboard");
            }
        }
        Ev::AskDeleteMessage(id, i) => {
            w.ui.dialog = Some(Dialog::Confirm {
                title: "Delete this message?".into(),
                message: "It will be removed from this conversation.".into(),
                confirm: "Delete".into(),
                ev: ev(Ev::DeleteMessage(id, i)),
            });
        }
        Ev::DeleteMessage(id, i) => {
            w.ui.dialog = None;
            let Some(t) = w.data.threads.iter_mut().find(|t| t.id == id) else {
                return;
            };
            if i < t.messages.len() {
                t.messages.remove(i);
            }
            if t.messages.is_empty() {
                w.data.threads.retain(|t| t.id != id);
                w.ui.pop();
            }
            w.ui.toast("Message deleted");
        }
        Ev::ThreadMenu(id) => {
            if let Some(t) = thread(w, id) {
                w.ui.dialog = Some(Dialog::Choice {
                    title: w.data.display_name(&t.number),
                    options: vec![("Delete conversation".into(), ev(Ev::AskDeleteThread(id)))],
                    selected: None,
                });
            }
        }
        Ev::AskDeleteThread(id) => {
            w.ui.dialog = Some(Dialog::Confirm {
                title: "Delete this conversation?".into(),
                message: "All of its messages will be deleted.".into(),
                confirm: "Delete".into(),
                ev: ev(Ev::DeleteThread(id)),
            });
        }
        Ev::DeleteThread(id) => {
            w.ui.dialog = None;
            w.data.threads.retain(|t| t.id != id);
            w.ui.toast("Conversation deleted");
        }
    }
}

#[cfg(test)]
mod tests {
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    use super::*;
    use crate::emulator::sim::apps::ui::Jitter;
    use crate::emulator::sim::apps::{Realism, UiState};
    use crate::emulator::sim::state::PhoneData;

    fn world() -> World {
        let contact = |id: u32, first: &str, last: &str, phone: &str| Contact {
            id,
            first: first.into(),
            last: last.into(),
            phone: phone.into(),
            email: String::new(),
        };
        let msg = |outgoing, text: &str, minutes_ago| Message {
            outgoing,
            text: text.into(),
            minutes_ago,
        };
        World {
            data: PhoneData {
                next_id: 100,
                contacts: vec![
                    contact(1, "Olivia", "Smith", "415-555-0134"),
                    contact(2, "Olivia", "Chen", "206-555-0101"),
                    contact(3, "Liam", "Chen", "312-555-0111"),
                ],
                threads: vec![Thread {
                    id: 10,
                    number: "+1 (415) 555-0134".into(),
                    messages: vec![msg(false, "Hi there", 90), msg(true, "Hello!", 80)],
                }],
                ..PhoneData::default()
            },
            ui: UiState::default(),
            jitter: Jitter::default(),
            home_apps: vec![],
            realism: Realism::none(),
            rng: ChaCha8Rng::seed_from_u64(0),
        }
    }

    #[test]
    fn time_labels() {
        assert_eq!(time_label(0), "Now");
        assert_eq!(time_label(12), "12 min");
        assert_eq!(time_label(61), "8:40 AM");
        assert_eq!(time_label(NOW), "12:00 AM");
        assert_eq!(time_label(NOW + 1), "Yesterday");
        assert_eq!(time_label(NOW + 2 * 1440), "Tue");
        assert_eq!(time_label(NOW + 10 * 1440), "Oct 5");
        assert_eq!(day_header(NOW + 3 * 1440), "Mon, Oct 12");
    }

    #[test]
    fn recipients() {
        let w = world();
        let c = &w.data.contacts;
        assert_eq!(
            resolve_recipient(c, "olivia smith").as_deref(),
            Some("415-555-0134")
        );
        assert_eq!(resolve_recipient(c, "Olivia"), None, "two Olivias");
        assert_eq!(
            resolve_recipient(c, "Liam").as_deref(),
            Some("312-555-0111")
        );
        assert_eq!(
            resolve_recipient(c, " 646 555 0000 ").as_deref(),
            Some("646 555 0000")
        );
        assert_eq!(resolve_recipient(c, "Bob"), None);
        assert_eq!(resolve_recipient(c, ""), None);
    }

    #[test]
    fn compose_reply_copy_delete() {
        let mut w = world();
        w.launch(App::Messages);
        // A new chat to a known number lands in its thread (numbers compare normalised).
        w.handle(ev(Ev::StartChat));
        w.handle(ev(Ev::PickRecipient(1)));
        assert_eq!(w.ui.field("recipient"), "Olivia Smith");
        assert_eq!(w.ui.focus.as_deref(), Some("compose"));
        w.ui.fields.insert("compose".into(), "On my way ".into());
        w.handle(ev(Ev::SendNew));
        assert_eq!(w.ui.top(), &Route::Messages(Page::Thread(10)));
        assert_eq!(w.data.threads.len(), 1);
        let last = w.data.threads[0].last().cloned().unwrap();
        assert_eq!(
            (last.outgoing, last.text.as_str(), last.minutes_ago),
            (true, "On my way", 0)
        );

        // Reply in the thread; an empty field sends nothing.
        w.handle(ev(Ev::Send(10)));
        assert_eq!(w.data.threads[0].messages.len(), 3);
        w.ui.fields.insert("compose".into(), "See you".into());
        w.handle(ev(Ev::Send(10)));
        assert_eq!(w.data.threads[0].messages.len(), 4);
        assert_eq!(w.ui.field("compose"), "");

        // Long-press → Copy text.
        w.handle(ev(Ev::MessageMenu(10, 0)));
        let Some(Dialog::Choice { options, .. }) = w.ui.dialog.clone() else {
            panic!("a menu")
        };
        w.handle(options[0].1.clone());
        assert_eq!(w.data.clipboard.as_deref(), Some("Hi there"));
        assert!(w.ui.dialog.is_none());

        // Long-press → Delete → confirm.
        w.handle(ev(Ev::MessageMenu(10, 0)));
        let Some(Dialog::Choice { options, .. }) = w.ui.dialog.clone() else {
            panic!("a menu")
        };
        w.handle(options[1].1.clone());
        let Some(Dialog::Confirm { ev: confirm, .. }) = w.ui.dialog.clone() else {
            panic!("a confirm dialog")
        };
        w.handle(confirm);
        assert_eq!(w.data.threads[0].messages[0].text, "Hello!");

        // A new number starts a new thread.
        w.back();
        w.handle(ev(Ev::StartChat));
        w.ui.fields.insert("recipient".into(), "nobody".into());
        w.ui.fields.insert("compose".into(), "Hi".into());
        w.handle(ev(Ev::SendNew));
        assert_eq!(
            w.ui.top(),
            &Route::Messages(Page::Compose),
            "no such recipient"
        );
        w.ui.fields
            .insert("recipient".into(), "646-555-0000".into());
        w.handle(ev(Ev::SendNew));
        assert_eq!(w.data.threads.len(), 2);
        let t = w.data.threads.last().unwrap();
        assert_eq!((t.number.as_str(), t.messages.len()), ("646-555-0000", 1));
        assert_eq!(w.ui.top(), &Route::Messages(Page::Thread(t.id)));
    }
}
