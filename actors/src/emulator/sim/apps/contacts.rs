//! Contacts: an alphabetical list with letter headers (it scrolls) under a search field that
//! filters as you type, a "Create contact" button, a contact page (phone, email) with Edit,
//! Delete (confirmed) and a Message button that opens the conversation in Messages, and the
//! new/edit form (first name, last name, phone, email) with Save in the app bar.

use crate::emulator::sim::apps::ui::{Item, ScreenBuilder};
use crate::emulator::sim::apps::{messages, Dialog, Ev as AppEv, Route, World};
use crate::emulator::sim::render::Icon;
use crate::emulator::sim::state::{contact_matches, Contact};

#[derive(Clone, Debug, PartialEq)]
pub enum Page {
    /// The contact list.
    List,
    /// One contact, by id.
    Detail(u32),
    /// The new-contact form.
    New,
    /// The edit form of a contact.
    Edit(u32),
}

impl Page {
    pub fn root() -> Page {
        Page::List
    }
}

#[derive(Clone, Debug, PartialEq)]
pub enum Ev {
    Open(u32),
    New,
    /// Saves the new-contact form.
    Create,
    Edit(u32),
    /// Saves the edit form.
    Update(u32),
    AskDelete(u32),
    Delete(u32),
    /// Opens the conversation with the contact in Messages.
    Message(u32),
}

/// The form's fields: (id, label).
pub const FIELDS: [(&str, &str); 4] = [
    ("first_name", "First name"),
    ("last_name", "Last name"),
    ("phone", "Phone"),
    ("email", "Email"),
];

fn ev(e: Ev) -> AppEv {
    AppEv::Contacts(e)
}

fn route(p: Page) -> Route {
    Route::Contacts(p)
}

fn contact(w: &World, id: u32) -> Option<&Contact> {
    w.data.contacts.iter().find(|c| c.id == id)
}

fn focused(w: &World, id: &str) -> bool {
    w.ui.focus.as_deref() == Some(id)
}

pub fn build(page: &Page, w: &World, b: &mut ScreenBuilder<'_>) {
    match page {
        Page::List => {
            b.app_bar("Contacts", false, &[]);
            let query = w.ui.field("search");
            b.field("search", "Search contacts", query, focused(w, "search"));
            let shown: Vec<&Contact> = w
                .data
                .contacts_sorted()
                .into_iter()
                .filter(|c| contact_matches(c, query))
                .collect();
            if shown.is_empty() {
                b.empty(if query.trim().is_empty() {
                    "No contacts yet"
                } else {
                    "No contacts found"
                });
            }
            let mut letter = None;
            for c in shown {
                let name = c.full_name();
                let initial = name
                    .chars()
                    .next()
                    .map_or('#', |ch| ch.to_ascii_uppercase());
                if letter != Some(initial) {
                    b.section(&initial.to_string());
                    letter = Some(initial);
                }
                b.item(Item {
                    id: "contact_row",
                    title: &name,
                    icon: Some(Icon::Person),
                    on_click: Some(ev(Ev::Open(c.id))),
                    ..Item::default()
                });
            }
            b.fab(Icon::Plus, "Create contact", "create_contact", ev(Ev::New));
        }
        Page::Detail(id) => {
            let Some(c) = contact(w, *id) else {
                b.app_bar("Contact", true, &[]);
                b.empty("This contact no longer exists");
                return;
            };
            b.app_bar(
                &c.full_name(),
                true,
                &[
                    (Icon::Edit, "Edit", "edit", ev(Ev::Edit(*id))),
                    (Icon::Trash, "Delete", "delete", ev(Ev::AskDelete(*id))),
                ],
            );
            b.section("Contact info");
            if c.phone.is_empty() {
                b.detail("phone", "Phone", "No phone number");
            } else {
                b.detail("phone", "Phone (Mobile)", &c.phone);
            }
            if !c.email.is_empty() {
                b.detail("email", "Email", &c.email);
            }
            if !c.phone.is_empty() {
                b.button("message", "Message", ev(Ev::Message(*id)), false);
            }
        }
        Page::New | Page::Edit(_) => {
            let (title, save) = match page {
                Page::Edit(id) => ("Edit contact", Ev::Update(*id)),
                _ => ("Create contact", Ev::Create),
            };
            b.app_bar(title, true, &[(Icon::Check, "Save", "save", ev(save))]);
            for (id, label) in FIELDS {
                b.field(id, label, w.ui.field(id), focused(w, id));
            }
        }
    }
}

/// The form's values, trimmed: (first, last, phone, email).
fn form(w: &World) -> [String; 4] {
    FIELDS.map(|(id, _)| w.ui.field(id).trim().to_string())
}

pub fn handle(e: Ev, w: &mut World) {
    match e {
        Ev::Open(id) => w.ui.push(route(Page::Detail(id))),
        Ev::New => {
            w.ui.open_form(route(Page::New), &FIELDS.map(|(id, _)| (id, String::new())))
        }
        Ev::Create => {
            let [first, last, phone, email] = form(w);
            if first.is_empty() && last.is_empty() {
                w.ui.toast("Add a name to save this contact");
                return;
            }
            let id = w.data.fresh_id();
            w.data.contacts.push(Contact {
                id,
                first,
                last,
                phone,
                email,
            });
            // Android shows the new contact's page after saving.
            w.ui.fields.clear();
            w.ui.replace(route(Page::Detail(id)));
            w.ui.toast("Contact saved");
        }
        Ev::Edit(id) => {
            let Some(c) = contact(w, id) else { return };
            let values = [
                c.first.clone(),
                c.last.clone(),
                c.phone.clone(),
                c.email.clone(),
            ];
            let fields: Vec<(&str, String)> = FIELDS
                .iter()
                .zip(values)
                .map(|((id, _), v)| (*id, v))
                .collect();
            w.ui.open_form(route(Page::Edit(id)), &fields);
        }
        Ev::Update(id) => {
            let [first, last, phone, email] = form(w);
            if first.is_empty() && last.is_empty() {
                w.ui.toast("Add a name to save this contact");
                return;
            }
            if let Some(c) = w.data.contacts.iter_mut().find(|c| c.id == id) {
                c.first = first;
                c.last = last;
                c.phone = phone;
                c.email = email;
            }
            w.ui.pop();
            w.ui.toast("Contact saved");
        }
        Ev::AskDelete(id) => {
            let Some(c) = contact(w, id) else { return };
            w.ui.dialog = Some(Dialog::Confirm {
                title: "Delete this contact?".into(),
                message: format!("{} will be removed from this device.", c.full_name()),
                confirm: "Delete".into(),
                ev: ev(Ev::Delete(id)),
            });
        }
        Ev::Delete(id) => {
            w.ui.dialog = None;
            w.data.contacts.retain(|c| c.id != id);
            if matches!(w.ui.top(), Route::Contacts(Page::Detail(d)) if *d == id) {
                w.ui.pop();
            }
            w.ui.toast("Contact deleted");
        }
        Ev::Message(id) => {
            let Some(phone) = contact(w, id).map(|c| c.phone.clone()) else {
                return;
            };
            messages::open_conversation(w, &phone);
        }
    }
}

#[cfg(test)]
mod tests {
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    use super::*;
    use crate::emulator::sim::apps::ui::Jitter;
    use crate::emulator::sim::apps::{App, Realism, UiState};
    use crate::emulator::sim::state::PhoneData;

    fn person(id: u32, first: &str, last: &str, phone: &str) -> Contact {
        Contact {
            id,
            first: first.into(),
            last: last.into(),
            phone: phone.into(),
            email: String::new(),
        }
    }

    fn world(contacts: Vec<Contact>) -> World {
        World {
            data: PhoneData {
                next_id: 100,
                contacts,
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
    fn search_matches_names_and_digits() {
        let c = person(1, "Olivia", "Smith", "415-555-0134");
        assert!(contact_matches(&c, ""));
        assert!(contact_matches(&c, "livia s"));
        assert!(contact_matches(&c, "OLIVIA"));
        assert!(contact_matches(&c, "555-01"));
        assert!(contact_matches(&c, "(415)"));
        assert!(!contact_matches(&c, "Liam"));
        assert!(!contact_matches(&c, "999"));
    }

    #[test]
    fn create_edit_delete_and_message() {
        let mut w = world(vec![person(1, "Olivia", "Smith", "415-555-0134")]);
        w.launch(App::Contacts);
        w.handle(ev(Ev::New));
        assert_eq!(w.ui.top(), &route(Page::New));
        w.handle(ev(Ev::Create));
        assert_eq!(w.data.contacts.len(), 1, "a nameless contact is not saved");
        for (id, v) in [
            ("first_name", " Liam "),
            ("last_name", "Chen"),
            ("phone", "206 555 0101"),
        ] {
            w.ui.fields.insert(id.into(), v.into());
        }
        w.handle(ev(Ev::Create));
        let new = w.data.contacts.last().cloned().unwrap();
        assert_eq!(
            (new.first.as_str(), new.phone.as_str()),
            ("Liam", "206 555 0101")
        );
        assert_eq!(w.ui.top(), &route(Page::Detail(new.id)));
        assert!(w.ui.fields.is_empty());

        w.handle(ev(Ev::Edit(new.id)));
        assert_eq!(w.ui.field("first_name"), "Liam");
        w.ui.fields.insert("phone".into(), "206-555-0199".into());
        w.handle(ev(Ev::Update(new.id)));
        assert_eq!(w.ui.top(), &route(Page::Detail(new.id)));
        assert_eq!(w.data.contacts[1].phone, "206-555-0199");

        // Message: a new conversation addressed to the number, in Messages; Back returns.
        w.handle(ev(Ev::Message(new.id)));
        assert_eq!(w.ui.foreground(), Some(App::Messages));
        assert_eq!(w.ui.field("recipient"), "206-555-0199");
        w.back();
        assert_eq!(w.ui.top(), &route(Page::Detail(new.id)));

        w.handle(ev(Ev::AskDelete(new.id)));
        let Some(Dialog::Confirm { ev: confirm, .. }) = w.ui.dialog.clone() else {
            panic!("a confirm dialog")
        };
        w.handle(confirm);
        assert!(w.ui.dialog.is_none());
        assert_eq!(w.data.contacts.len(), 1);
        assert_eq!(w.ui.top(), &route(Page::List));
    }

    #[test]
    fn message_asks_for_the_sms_permission() {
        let mut w = world(vec![person(1, "Olivia", "Smith", "415-555-0134")]);
        w.data
            .permissions
            .insert(App::Messages.package().into(), false);
        w.launch(App::Contacts);
        w.handle(ev(Ev::Open(1)));
        w.handle(ev(Ev::Message(1)));
        assert_eq!(w.ui.dialog, Some(Dialog::Permission(App::Messages)));
    }
}
