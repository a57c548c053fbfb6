//! Task templates: contacts (add a contact, fill the new-contact form without saving, delete,
//! edit a number, look a number up, and text a contact from their page).

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::emulator::sim::apps::App;
use crate::emulator::sim::content::{fresh_name, phone_number, pick, LAST_NAMES};
use crate::emulator::sim::oracle::{answer, complete, tap, tap_row, type_into, PlanStep};
use crate::emulator::sim::state::{normalize_phone, Contact, PhoneData};
use crate::emulator::sim::tasks::messages::{sent, sent_parts, OUTGOING_TEXTS};
use crate::emulator::sim::tasks::{
    field, in_app, j, on_screen, params, part, Check, SimTask, SubGoal, Template,
};
use crate::task::{fuzzy_eq, StateProbe, TaskKind, Verdict};

pub const TEMPLATES: &[Template] = &[
    Template {
        name: "contacts.add",
        family: "contacts",
        kinds: &[TaskKind::DataEntry],
        build: add,
    },
    Template {
        name: "contacts.fill_form",
        family: "contacts",
        kinds: &[TaskKind::DataEntry],
        build: fill_form,
    },
    Template {
        name: "contacts.delete",
        family: "contacts",
        kinds: &[TaskKind::Deletion],
        build: delete,
    },
    Template {
        name: "contacts.edit_phone",
        family: "contacts",
        kinds: &[TaskKind::Editing],
        build: edit_phone,
    },
    Template {
        name: "contacts.lookup_phone",
        family: "contacts",
        kinds: &[TaskKind::Retrieval, TaskKind::Search],
        build: lookup_phone,
    },
    Template {
        name: "contacts.message",
        family: "contacts",
        kinds: &[TaskKind::Navigation, TaskKind::DataEntry],
        build: message,
    },
];

fn taken(data: &PhoneData) -> Vec<(String, String)> {
    data.contacts
        .iter()
        .map(|c| (c.first.clone(), c.last.clone()))
        .collect()
}

/// A number no contact or conversation has.
pub(crate) fn fresh_phone(rng: &mut ChaCha8Rng, data: &PhoneData) -> String {
    loop {
        let n = phone_number(rng);
        let norm = normalize_phone(&n);
        let used = data
            .contacts
            .iter()
            .map(|c| &c.phone)
            .chain(data.threads.iter().map(|t| &t.number))
            .any(|p| normalize_phone(p) == norm);
        if !used {
            return n;
        }
    }
}

/// The same number written the way people write it in a message: `(415) 555-0134`, …
pub(crate) fn spoken_phone(rng: &mut ChaCha8Rng, phone: &str) -> String {
    let d = normalize_phone(phone);
    if d.len() != 10 {
        return phone.to_string();
    }
    let (a, b, c) = (&d[..3], &d[3..6], &d[6..]);
    match rng.random_range(0..4) {
        0 => format!("{a}-{b}-{c}"),
        1 => format!("({a}) {b}-{c}"),
        2 => format!("+1 {a} {b} {c}"),
        _ => d.clone(),
    }
}

/// Adds a contact with the same first name as `first` (a near-miss for the eye).
fn add_namesake(rng: &mut ChaCha8Rng, data: &mut PhoneData, first: &str, not_last: &str) {
    let names = taken(data);
    for _ in 0..20 {
        let last = pick(rng, LAST_NAMES).to_string();
        if last != not_last && !names.iter().any(|(f, l)| f == first && *l == last) {
            let phone = fresh_phone(rng, data);
            let id = data.fresh_id();
            data.contacts.push(Contact {
                id,
                first: first.to_string(),
                last,
                phone,
                email: String::new(),
            });
            return;
        }
    }
}

/// A random existing contact (cloned), with a namesake distractor added sometimes.
fn target_contact(rng: &mut ChaCha8Rng, data: &mut PhoneData, namesake: f64) -> Contact {
    let c = data.contacts[rng.random_range(0..data.contacts.len())].clone();
    if rng.random_bool(namesake) {
        add_namesake(rng, data, &c.first, &c.last);
    }
    c
}

/// Every contact of `before` other than `except` is in `after`, unchanged; and the contacts
/// of `after` whose ids are new.
fn diff<'a>(
    before: &PhoneData,
    after: &'a PhoneData,
    except: Option<u32>,
) -> (bool, Vec<&'a Contact>) {
    let intact = before
        .contacts
        .iter()
        .filter(|c| Some(c.id) != except)
        .all(|c| after.contacts.iter().any(|a| a == c));
    let added = after
        .contacts
        .iter()
        .filter(|a| !before.contacts.iter().any(|b| b.id == a.id))
        .collect();
    (intact, added)
}

fn contact_saved(before: &PhoneData, after: &PhoneData, name: &str, phone: &str) -> bool {
    let (_, added) = diff(before, after, None);
    added.iter().any(|c| {
        fuzzy_eq(&c.full_name(), name) && normalize_phone(&c.phone) == normalize_phone(phone)
    })
}

fn contacts_open() -> SubGoal {
    SubGoal::new("contacts_open", "Open the Contacts app.", |_, a| {
        in_app(a, App::Contacts)
    })
}

fn detail_open(name: &str, id: u32) -> SubGoal {
    let screen = format!("contacts/Detail({id})");
    SubGoal::new(
        "contact_open",
        format!("Open {name}'s page in Contacts."),
        move |_, a| on_screen(a, &screen),
    )
}

fn form_open() -> SubGoal {
    SubGoal::new(
        "form_open",
        "Open the new-contact form in Contacts.",
        |_, a| on_screen(a, "contacts/New"),
    )
}

/// The new-contact form's name and phone goals (drafts on the form).
fn form_goals(first: &str, last: &str, phone: &str) -> Vec<SubGoal> {
    let (f, l, p) = (first.to_string(), last.to_string(), phone.to_string());
    vec![
        SubGoal::new(
            "name_entered",
            format!("In a new contact form, enter the name {first} {last}."),
            move |_, a| {
                on_screen(a, "contacts/New")
                    && fuzzy_eq(field(a, "first_name"), &f)
                    && fuzzy_eq(field(a, "last_name"), &l)
            },
        ),
        SubGoal::new(
            "phone_entered",
            format!("In a new contact form, enter the phone number {phone}."),
            move |_, a| {
                on_screen(a, "contacts/New")
                    && normalize_phone(field(a, "phone")) == normalize_phone(&p)
            },
        ),
    ]
}

/// A new person (name and number) nobody on the phone has, with a namesake sometimes.
fn new_person(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> (String, String, String) {
    let (first, last) = fresh_name(rng, &taken(data));
    let phone = fresh_phone(rng, data);
    if rng.random_bool(0.5) {
        add_namesake(rng, data, &first, &last);
    }
    let shown = spoken_phone(rng, &phone);
    (first, last, shown)
}

fn add(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    let (first, last, phone) = new_person(rng, data);
    let email = rng.random_bool(0.4).then(|| {
        format!(
            "{}.{}@{}",
            first.to_lowercase(),
            last.to_lowercase(),
            pick(rng, &["gmail.com", "outlook.com", "example.org"])
        )
    });
    let name = format!("{first} {last}");
    let (n1, p1, e1) = (name.clone(), phone.clone(), email.clone());
    let check = move |b: &StateProbe, a: &StateProbe, _: Option<&str>| {
        let (intact, added) = diff(&b.device, &a.device, None);
        let new = (added.len() == 1).then(|| added[0]);
        let mut parts = vec![
            part("one contact added", added.len() == 1),
            part("name", new.is_some_and(|c| fuzzy_eq(&c.full_name(), &n1))),
            part(
                "phone",
                new.is_some_and(|c| normalize_phone(&c.phone) == normalize_phone(&p1)),
            ),
        ];
        if let Some(e) = &e1 {
            parts.push(part(
                "email",
                new.is_some_and(|c| c.email.trim().eq_ignore_ascii_case(e)),
            ));
        }
        parts.push(part("other contacts intact", intact));
        Verdict::from_parts(parts)
    };
    let mut instruction = format!("Add a new contact named {name} with the phone number {phone}");
    let mut plan = vec![
        PlanStep::Open(App::Contacts),
        tap("create_contact"),
        type_into("first_name", &first),
        type_into("last_name", &last),
        type_into("phone", &phone),
    ];
    if let Some(e) = &email {
        instruction.push_str(&format!(" and the email address {e}"));
        plan.push(type_into("email", e));
    }
    instruction.push('.');
    plan.extend([tap("save"), complete()]);
    let (n2, p2) = (name.clone(), phone.clone());
    let mut subgoals = vec![contacts_open(), form_open()];
    subgoals.extend(form_goals(&first, &last, &phone));
    subgoals.push(SubGoal::new(
        "contact_saved",
        format!("Save a new contact named {name} with the phone number {phone}."),
        move |b, a| contact_saved(&b.device, &a.device, &n2, &p2),
    ));
    SimTask {
        instruction,
        complexity: 3,
        params: params(&[
            ("name", j(&name)),
            ("phone", j(&phone)),
            ("email", j(&email)),
        ]),
        apps: vec![App::Contacts],
        answer: None,
        check: Box::new(check),
        subgoals,
        plan,
    }
}

fn fill_form(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    let (first, last, phone) = new_person(rng, data);
    let (f1, l1, p1) = (first.clone(), last.clone(), phone.clone());
    let check = move |b: &StateProbe, a: &StateProbe, _: Option<&str>| {
        Verdict::from_parts(vec![
            part("new-contact form open", on_screen(a, "contacts/New")),
            part("first name", fuzzy_eq(field(a, "first_name"), &f1)),
            part("last name", fuzzy_eq(field(a, "last_name"), &l1)),
            part(
                "phone",
                normalize_phone(field(a, "phone")) == normalize_phone(&p1),
            ),
            part("not saved", a.device.contacts == b.device.contacts),
        ])
    };
    let mut subgoals = vec![contacts_open(), form_open()];
    subgoals.extend(form_goals(&first, &last, &phone));
    SimTask {
        instruction: format!(
            "Start a new contact in Contacts for {first} {last}, phone {phone}: fill in the \
             first name, last name and phone number, but do not save it yet."
        ),
        complexity: 2,
        params: params(&[
            ("first", j(&first)),
            ("last", j(&last)),
            ("phone", j(&phone)),
        ]),
        apps: vec![App::Contacts],
        answer: None,
        check: Box::new(check),
        subgoals,
        plan: vec![
            PlanStep::Open(App::Contacts),
            tap("create_contact"),
            type_into("first_name", &first),
            type_into("last_name", &last),
            type_into("phone", &phone),
            complete(),
        ],
    }
}

fn delete(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    let c = target_contact(rng, data, 0.6);
    let (id, name) = (c.id, c.full_name());
    let check = move |b: &StateProbe, a: &StateProbe, _: Option<&str>| {
        let (intact, added) = diff(&b.device, &a.device, Some(id));
        Verdict::from_parts(vec![
            part(
                "contact deleted",
                !a.device.contacts.iter().any(|c| c.id == id),
            ),
            part("other contacts intact", intact && added.is_empty()),
        ])
    };
    SimTask {
        instruction: format!("Delete the contact {name}."),
        complexity: 2,
        params: params(&[("name", j(&name))]),
        apps: vec![App::Contacts],
        answer: None,
        check: Box::new(check),
        subgoals: vec![
            contacts_open(),
            detail_open(&name, id),
            SubGoal::new(
                "contact_deleted",
                format!("Delete the contact {name}."),
                move |b, a| {
                    b.device.contacts.iter().any(|c| c.id == id)
                        && !a.device.contacts.iter().any(|c| c.id == id)
                },
            ),
        ],
        plan: vec![
            PlanStep::Open(App::Contacts),
            tap_row("contact_row", &name),
            tap("delete"),
            tap("button1"),
            complete(),
        ],
    }
}

fn edit_phone(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    let c = target_contact(rng, data, 0.5);
    let (id, name) = (c.id, c.full_name());
    let fresh = fresh_phone(rng, data);
    let phone = spoken_phone(rng, &fresh);
    let (c1, p1) = (c.clone(), phone.clone());
    let check = move |b: &StateProbe, a: &StateProbe, _: Option<&str>| {
        let (intact, added) = diff(&b.device, &a.device, Some(id));
        let now = a.device.contacts.iter().find(|c| c.id == id);
        Verdict::from_parts(vec![
            part(
                "phone updated",
                now.is_some_and(|c| normalize_phone(&c.phone) == normalize_phone(&p1)),
            ),
            part(
                "name and email kept",
                now.is_some_and(|c| {
                    c.first == c1.first && c.last == c1.last && c.email == c1.email
                }),
            ),
            part("other contacts intact", intact && added.is_empty()),
        ])
    };
    let p2 = phone.clone();
    SimTask {
        instruction: format!("Change {name}'s phone number in Contacts to {phone}."),
        complexity: 3,
        params: params(&[("name", j(&name)), ("phone", j(&phone))]),
        apps: vec![App::Contacts],
        answer: None,
        check: Box::new(check),
        subgoals: vec![
            contacts_open(),
            detail_open(&name, id),
            SubGoal::new(
                "edit_open",
                format!("Open the edit form of {name} in Contacts."),
                move |_, a| on_screen(a, &format!("contacts/Edit({id})")),
            ),
            SubGoal::new(
                "phone_saved",
                format!("Save {phone} as {name}'s phone number."),
                move |_, a| {
                    a.device
                        .contacts
                        .iter()
                        .any(|c| c.id == id && normalize_phone(&c.phone) == normalize_phone(&p2))
                },
            ),
        ],
        plan: vec![
            PlanStep::Open(App::Contacts),
            tap_row("contact_row", &name),
            tap("edit"),
            type_into("phone", &phone),
            tap("save"),
            complete(),
        ],
    }
}

/// A phone-number answer: the digits must match (any formatting).
fn phone_answer(expected: String) -> Check {
    Box::new(move |_, _, answer| {
        let ok = answer.is_some_and(|a| {
            let n = normalize_phone(a);
            !n.is_empty() && n == normalize_phone(&expected)
        });
        Verdict::from_parts(vec![part("answer", ok)])
    })
}

fn lookup_phone(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    let c = target_contact(rng, data, 0.7);
    let (id, name) = (c.id, c.full_name());
    SimTask {
        instruction: format!("What is {name}'s phone number? Look it up in Contacts."),
        complexity: 2,
        params: params(&[("name", j(&name))]),
        apps: vec![App::Contacts],
        answer: Some(c.phone.clone()),
        check: phone_answer(c.phone.clone()),
        subgoals: vec![contacts_open(), detail_open(&name, id)],
        plan: vec![
            PlanStep::Open(App::Contacts),
            tap_row("contact_row", &name),
            answer(&c.phone),
        ],
    }
}

fn message(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    let c = target_contact(rng, data, 0.5);
    let (id, name, number) = (c.id, c.full_name(), c.phone.clone());
    let text = pick(rng, OUTGOING_TEXTS).to_string();
    let (n1, t1) = (number.clone(), text.clone());
    let check = move |b: &StateProbe, a: &StateProbe, _: Option<&str>| {
        Verdict::from_parts(sent_parts(b, a, &n1, &t1))
    };
    let (t2, n3, t3) = (text.clone(), number.clone(), text.clone());
    SimTask {
        instruction: format!("Open {name}'s page in Contacts and use it to text them \"{text}\"."),
        complexity: 3,
        params: params(&[("name", j(&name)), ("text", j(&text))]),
        apps: vec![App::Contacts, App::Messages],
        answer: None,
        check: Box::new(check),
        subgoals: vec![
            contacts_open(),
            detail_open(&name, id),
            SubGoal::new(
                "conversation_open",
                format!("Open the conversation with {name} in Messages."),
                |_, a| in_app(a, App::Messages),
            ),
            SubGoal::new(
                "message_typed",
                format!("Type \"{text}\" in the conversation with {name}, without sending it."),
                move |_, a| in_app(a, App::Messages) && fuzzy_eq(field(a, "compose"), &t2),
            ),
            SubGoal::new(
                "message_sent",
                format!("Text {name} \"{text}\"."),
                move |b, a| sent(&b.device, &a.device, &n3, &t3),
            ),
        ],
        plan: vec![
            PlanStep::Open(App::Contacts),
            tap_row("contact_row", &name),
            tap("message"),
            type_into("compose", &text),
            tap("send"),
            complete(),
        ],
    }
}
