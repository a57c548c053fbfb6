//! Task templates: notes (create, edit by prepending/appending/replacing, delete the newest,
//! move between folders, merge several notes, count a folder's notes).

use rand::seq::{IndexedRandom, SliceRandom};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::emulator::sim::apps::notes::{tab_id, BODY_FIELD, TITLE_FIELD};
use crate::emulator::sim::apps::App;
use crate::emulator::sim::oracle::{answer, complete, tap, tap_row, type_into, PlanStep};
use crate::emulator::sim::state::{Note, PhoneData};
use crate::emulator::sim::tasks::{
    answer_check, field, in_app, j, on_screen, params, part, SimTask, SubGoal, Template,
};
use crate::task::{fuzzy_eq, StateProbe, TaskKind, Verdict};

pub const TEMPLATES: &[Template] = &[
    Template {
        name: "notes.create",
        family: "notes",
        kinds: &[TaskKind::DataEntry],
        build: create,
    },
    Template {
        name: "notes.edit",
        family: "notes",
        kinds: &[TaskKind::Editing],
        build: edit,
    },
    Template {
        name: "notes.delete_newest",
        family: "notes",
        kinds: &[TaskKind::Deletion],
        build: delete_newest,
    },
    Template {
        name: "notes.move",
        family: "notes",
        kinds: &[TaskKind::Navigation, TaskKind::Editing],
        build: move_note,
    },
    Template {
        name: "notes.merge",
        family: "notes",
        kinds: &[TaskKind::Editing, TaskKind::DataEntry, TaskKind::Deletion],
        build: merge,
    },
    Template {
        name: "notes.count",
        family: "notes",
        kinds: &[TaskKind::Retrieval],
        build: count,
    },
];

/// Titles for the notes tasks create (none is among the base content's titles).
const NEW_TITLES: &[&str] = &[
    "Call the plumber",
    "Vacation ideas",
    "Reading list",
    "Birthday plans",
    "Dinner menu",
    "Car maintenance",
    "Job applications",
    "Study schedule",
    "Moving checklist",
    "Wedding gifts",
    "Running log",
    "Conference notes",
    "Bike repair",
    "Plant care",
    "Camping gear",
    "Language practice",
    "Project Falcon",
    "Team offsite",
    "Kitchen remodel",
    "Weekend chores",
];

const NEW_BODIES: &[&str] = &[
    "Bring the tent, two sleeping bags and the small stove.",
    "Check tire pressure and book an oil change for next week.",
    "Practice twenty new words every morning before work.",
    "Ask Priya about the venue and the catering budget.",
    "Water the ferns on Monday and Thursday, mist the orchid daily.",
    "Compare three quotes for the countertops before ordering.",
    "Send the updated resume to the two companies in Denver.",
    "Read the first three chapters and summarise the key ideas.",
    "Order new brake pads and a chain for the road bike.",
    "Label every box with the room it belongs to.",
    "Run five kilometres on Tuesday and ten on Saturday.",
    "Draft the agenda and share it with the team by Friday.",
];

/// Sentences the edit tasks add.
const ADDITIONS: &[&str] = &[
    "Also remember to check the mailbox.",
    "Update this list again on Sunday evening.",
    "Do not forget the spare house keys.",
    "Ask Omar for his opinion on this.",
    "Finish everything before the end of the month.",
    "Priority: high, review it tomorrow morning.",
    "Call mom and tell her about the plan.",
    "Move the remaining items to next week.",
];

const MERGED_TITLES: &[&str] = &[
    "Combined notes",
    "Merged list",
    "Everything in one place",
    "Master plan",
    "Summary",
    "All my notes",
];

fn title_taken(d: &PhoneData, title: &str) -> bool {
    d.notes.iter().any(|n| n.title.eq_ignore_ascii_case(title))
}

fn fresh_title(rng: &mut ChaCha8Rng, d: &PhoneData, pool: &[&str]) -> String {
    let free: Vec<&str> = pool
        .iter()
        .copied()
        .filter(|t| !title_taken(d, t))
        .collect();
    match free.choose(rng) {
        Some(t) => t.to_string(),
        None => {
            let mut i = 2;
            loop {
                let t = format!("{} {i}", pool[0]);
                if !title_taken(d, &t) {
                    return t;
                }
                i += 1;
            }
        }
    }
}

/// Inserts a note as the newest one.
fn add_note(d: &mut PhoneData, folder: &str, title: &str, body: &str) -> u32 {
    let id = d.fresh_id();
    let created = d.newest_note_created() + 1;
    d.notes.push(Note {
        id,
        folder: folder.to_string(),
        title: title.to_string(),
        body: body.to_string(),
        created,
    });
    id
}

/// A few extra notes, so that lists are long enough to scroll sometimes.
fn add_noise(rng: &mut ChaCha8Rng, d: &mut PhoneData, n: usize) {
    for _ in 0..n {
        let title = fresh_title(rng, d, NEW_TITLES);
        let body = *NEW_BODIES.choose(rng).unwrap_or(&"");
        let folder = d
            .note_folders
            .choose(rng)
            .cloned()
            .unwrap_or_else(|| "Personal".into());
        add_note(d, &folder, &title, body);
    }
}

fn note(d: &PhoneData, id: u32) -> Option<&Note> {
    d.notes.iter().find(|n| n.id == id)
}

/// Every note of `before` other than `except` is still there, unchanged.
fn others_intact(before: &PhoneData, after: &PhoneData, except: &[u32]) -> bool {
    before
        .notes
        .iter()
        .filter(|n| !except.contains(&n.id))
        .all(|n| after.notes.contains(n))
}

/// Notes of `after` that `before` did not have.
fn added<'a>(before: &PhoneData, after: &'a PhoneData) -> Vec<&'a Note> {
    after
        .notes
        .iter()
        .filter(|n| !before.notes.iter().any(|o| o.id == n.id))
        .collect()
}

fn quote_list(titles: &[String]) -> String {
    let q: Vec<String> = titles.iter().map(|t| format!("\"{t}\"")).collect();
    match q.len() {
        0 => String::new(),
        1 => q[0].clone(),
        n => format!("{} and {}", q[..n - 1].join(", "), q[n - 1]),
    }
}

fn notes_open() -> SubGoal {
    SubGoal::new("notes_open", "Open the Notes app.", |_, a| {
        in_app(a, App::Notes)
    })
}

fn create(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    let noise = rng.random_range(0..=4);
    add_noise(rng, data, noise);
    let title = fresh_title(rng, data, NEW_TITLES);
    let body = NEW_BODIES.choose(rng).unwrap_or(&"").to_string();
    let folder = if rng.random_bool(0.5) {
        data.note_folders.choose(rng).cloned()
    } else {
        None
    };
    let instruction = match &folder {
        Some(f) => format!(
            "In the Notes app, create a note in the {f} folder titled \"{title}\" with this text: {body}"
        ),
        None => format!("In the Notes app, create a note titled \"{title}\" with this text: {body}"),
    };
    let (t, bd, fo) = (title.clone(), body.clone(), folder.clone());
    let check = move |b: &StateProbe, a: &StateProbe, _: Option<&str>| {
        let new = added(&b.device, &a.device);
        let one = new.len() == 1;
        let n = new.first();
        Verdict::from_parts(vec![
            part("one note added", one),
            part("title", n.is_some_and(|n| fuzzy_eq(&n.title, &t))),
            part("text", n.is_some_and(|n| fuzzy_eq(&n.body, &bd))),
            part(
                "folder",
                n.is_some_and(|n| fo.as_ref().is_none_or(|f| n.folder == *f)),
            ),
            part(
                "other notes intact",
                others_intact(&b.device, &a.device, &[])
                    && a.device.notes.len() == b.device.notes.len() + new.len(),
            ),
        ])
    };
    let mut plan = vec![PlanStep::Open(App::Notes)];
    if let Some(f) = &folder {
        plan.push(tap(&tab_id(f)));
    }
    plan.extend([
        tap("add"),
        type_into(TITLE_FIELD, &title),
        type_into(BODY_FIELD, &body),
        tap("save"),
        complete(),
    ]);
    let (t1, t2, b2) = (title.clone(), title.clone(), body.clone());
    SimTask {
        instruction,
        complexity: 3,
        params: params(&[
            ("title", j(&title)),
            ("text", j(&body)),
            ("folder", j(&folder)),
        ]),
        apps: vec![App::Notes],
        answer: None,
        check: Box::new(check),
        subgoals: vec![
            notes_open(),
            SubGoal::new(
                "editor_open",
                "Start a new note in the Notes app.",
                |_, a| on_screen(a, "notes/New"),
            ),
            SubGoal::new(
                "title_typed",
                format!("Start a new note in the Notes app and type the title \"{title}\"."),
                move |_, a| on_screen(a, "notes/New") && fuzzy_eq(field(a, TITLE_FIELD), &t1),
            ),
            SubGoal::new(
                "note_saved",
                format!("In the Notes app, create a note titled \"{title}\"."),
                move |b, a| {
                    added(&b.device, &a.device)
                        .iter()
                        .any(|n| fuzzy_eq(&n.title, &t2) && fuzzy_eq(&n.body, &b2))
                },
            ),
        ],
        plan,
    }
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum EditMode {
    Append,
    Prepend,
    Replace,
}

fn edit(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    let noise = rng.random_range(0..=3);
    add_noise(rng, data, noise);
    let target = data.notes.choose(rng).cloned().unwrap_or_else(|| {
        let id = add_note(data, "Personal", "Groceries", "Buy bread.");
        note(data, id).cloned().expect("just added")
    });
    // A distractor with a similar title.
    let similar = format!(
        "{} {}",
        target.title,
        ["(old)", "2", "draft", "copy"].choose(rng).unwrap_or(&"2")
    );
    if !title_taken(data, &similar) {
        let body = *NEW_BODIES.choose(rng).unwrap_or(&"");
        let folder = target.folder.clone();
        add_note(data, &folder, &similar, body);
    }
    let mode = *[EditMode::Append, EditMode::Prepend, EditMode::Replace]
        .choose(rng)
        .unwrap_or(&EditMode::Append);
    let text = ADDITIONS.choose(rng).unwrap_or(&"").to_string();
    let orig = target.body.clone();
    let expected = match mode {
        EditMode::Append => format!("{orig} {text}"),
        EditMode::Prepend => format!("{text} {orig}"),
        EditMode::Replace => text.clone(),
    };
    let title = target.title.clone();
    let instruction = match mode {
        EditMode::Append => format!(
            "In the Notes app, add the sentence \"{text}\" to the end of the note \"{title}\"."
        ),
        EditMode::Prepend => format!(
            "In the Notes app, add the sentence \"{text}\" at the beginning of the note \"{title}\"."
        ),
        EditMode::Replace => format!(
            "In the Notes app, replace the whole text of the note \"{title}\" with this sentence: {text}"
        ),
    };
    let id = target.id;
    let (tgt, exp) = (target.clone(), expected.clone());
    let check = move |b: &StateProbe, a: &StateProbe, _: Option<&str>| {
        let n = note(&a.device, id);
        Verdict::from_parts(vec![
            part("text", n.is_some_and(|n| fuzzy_eq(&n.body, &exp))),
            part(
                "title and folder unchanged",
                n.is_some_and(|n| n.title == tgt.title && n.folder == tgt.folder),
            ),
            part(
                "other notes intact",
                others_intact(&b.device, &a.device, &[id])
                    && a.device.notes.len() == b.device.notes.len(),
            ),
        ])
    };
    let screen = format!("notes/Edit({id})");
    let (s1, s2, e1, e2) = (screen.clone(), screen, expected.clone(), expected.clone());
    SimTask {
        instruction: instruction.clone(),
        complexity: 2,
        params: params(&[
            ("title", j(&title)),
            ("mode", j(format!("{mode:?}").to_lowercase())),
            ("text", j(&text)),
        ]),
        apps: vec![App::Notes],
        answer: None,
        check: Box::new(check),
        subgoals: vec![
            notes_open(),
            SubGoal::new(
                "note_open",
                format!("Open the note \"{title}\" in the Notes app."),
                move |_, a| on_screen(a, &s1),
            ),
            SubGoal::new(
                "text_edited",
                format!("{} Do not save yet.", instruction.trim_end_matches('.')),
                move |_, a| on_screen(a, &s2) && fuzzy_eq(field(a, BODY_FIELD), &e1),
            ),
            SubGoal::new("note_saved", instruction, move |_, a| {
                note(&a.device, id).is_some_and(|n| fuzzy_eq(&n.body, &e2))
            }),
        ],
        plan: vec![
            PlanStep::Open(App::Notes),
            tap_row("note_row", &title),
            type_into(BODY_FIELD, &expected),
            tap("save"),
            complete(),
        ],
    }
}

fn delete_newest(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    let noise = rng.random_range(0..=4);
    add_noise(rng, data, noise);
    // In a folder, or across all notes.
    let folders: Vec<String> = data
        .note_folders
        .iter()
        .filter(|f| data.notes.iter().filter(|n| n.folder == **f).count() >= 2)
        .cloned()
        .collect();
    let folder = if rng.random_bool(0.5) {
        folders.choose(rng).cloned()
    } else {
        None
    };
    let newest = data
        .notes_in(folder.as_deref())
        .first()
        .map(|n| (*n).clone());
    let target = match newest {
        Some(n) => n,
        None => {
            let id = add_note(data, "Personal", "Groceries", "Buy bread.");
            note(data, id).cloned().expect("just added")
        }
    };
    let (id, title) = (target.id, target.title.clone());
    let instruction = match &folder {
        Some(f) => format!("In the Notes app, delete the most recent note in the {f} folder."),
        None => "In the Notes app, delete the most recent note.".to_string(),
    };
    let check = move |b: &StateProbe, a: &StateProbe, _: Option<&str>| {
        Verdict::from_parts(vec![
            part("newest note deleted", note(&a.device, id).is_none()),
            part(
                "other notes intact",
                others_intact(&b.device, &a.device, &[id])
                    && a.device.notes.len() + 1 == b.device.notes.len(),
            ),
        ])
    };
    let mut subgoals = vec![notes_open()];
    let mut plan = vec![PlanStep::Open(App::Notes)];
    if let Some(f) = &folder {
        let key = format!("notes/List(Some({f:?}))");
        subgoals.push(SubGoal::new(
            "folder_open",
            format!("Open the {f} folder in the Notes app."),
            move |_, a| on_screen(a, &key),
        ));
        plan.push(tap(&tab_id(f)));
    }
    let screen = format!("notes/Edit({id})");
    subgoals.push(SubGoal::new(
        "note_open",
        format!("Open the note \"{title}\" in the Notes app."),
        move |_, a| on_screen(a, &screen),
    ));
    subgoals.push(SubGoal::new(
        "note_deleted",
        instruction.clone(),
        move |_, a| note(&a.device, id).is_none(),
    ));
    plan.extend([
        tap_row("note_row", &title),
        tap("delete"),
        tap("button1"),
        complete(),
    ]);
    SimTask {
        instruction,
        complexity: 2,
        params: params(&[("folder", j(&folder)), ("title", j(&title))]),
        apps: vec![App::Notes],
        answer: None,
        check: Box::new(check),
        subgoals,
        plan,
    }
}

fn move_note(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    let noise = rng.random_range(0..=3);
    add_noise(rng, data, noise);
    let target = data.notes.choose(rng).cloned().unwrap_or_else(|| {
        let id = add_note(data, "Personal", "Groceries", "Buy bread.");
        note(data, id).cloned().expect("just added")
    });
    let dest: Vec<String> = data
        .note_folders
        .iter()
        .filter(|f| **f != target.folder)
        .cloned()
        .collect();
    let to = dest
        .choose(rng)
        .cloned()
        .unwrap_or_else(|| "Archive".into());
    let (id, title) = (target.id, target.title.clone());
    let instruction = format!("In the Notes app, move the note \"{title}\" to the {to} folder.");
    let (tgt, to_c) = (target.clone(), to.clone());
    let check = move |b: &StateProbe, a: &StateProbe, _: Option<&str>| {
        let n = note(&a.device, id);
        Verdict::from_parts(vec![
            part("moved", n.is_some_and(|n| n.folder == to_c)),
            part(
                "title and text unchanged",
                n.is_some_and(|n| n.title == tgt.title && n.body == tgt.body),
            ),
            part(
                "other notes intact",
                others_intact(&b.device, &a.device, &[id])
                    && a.device.notes.len() == b.device.notes.len(),
            ),
        ])
    };
    let screen = format!("notes/Edit({id})");
    let to_s = to.clone();
    SimTask {
        instruction: instruction.clone(),
        complexity: 2,
        params: params(&[("title", j(&title)), ("folder", j(&to))]),
        apps: vec![App::Notes],
        answer: None,
        check: Box::new(check),
        subgoals: vec![
            notes_open(),
            SubGoal::new(
                "note_open",
                format!("Open the note \"{title}\" in the Notes app."),
                move |_, a| on_screen(a, &screen),
            ),
            SubGoal::new("note_moved", instruction, move |_, a| {
                note(&a.device, id).is_some_and(|n| n.folder == to_s)
            }),
        ],
        plan: vec![
            PlanStep::Open(App::Notes),
            tap_row("note_row", &title),
            tap("move"),
            tap_row("text1", &to),
            complete(),
        ],
    }
}

fn merge(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    let noise = rng.random_range(0..=2);
    add_noise(rng, data, noise);
    let k = if rng.random_bool(0.5) { 2 } else { 3 };
    let mut pool: Vec<Note> = data.notes.clone();
    pool.shuffle(rng);
    let sources: Vec<Note> = pool.into_iter().take(k).collect();
    let keep = rng.random_bool(0.4);
    let merged_title = fresh_title(rng, data, MERGED_TITLES);
    let titles: Vec<String> = sources.iter().map(|n| n.title.clone()).collect();
    let ids: Vec<u32> = sources.iter().map(|n| n.id).collect();
    let merged_body = sources
        .iter()
        .map(|n| n.body.trim())
        .collect::<Vec<_>>()
        .join("\n");
    let order = titles
        .iter()
        .map(|t| format!("\"{t}\""))
        .collect::<Vec<_>>()
        .join(", then ");
    let instruction = format!(
        "In the Notes app, merge the notes {} into one new note titled \"{merged_title}\" whose text is the text of {order}. {}",
        quote_list(&titles),
        if keep {
            "Keep the original notes."
        } else {
            "Then delete the original notes."
        }
    );
    let (mt, mb, ids_c, src) = (
        merged_title.clone(),
        merged_body.clone(),
        ids.clone(),
        sources.clone(),
    );
    let check = move |b: &StateProbe, a: &StateProbe, _: Option<&str>| {
        let new = added(&b.device, &a.device);
        let n = new.first();
        let originals = if keep {
            src.iter().all(|s| a.device.notes.contains(s))
        } else {
            ids_c.iter().all(|id| note(&a.device, *id).is_none())
        };
        let expected_len = b.device.notes.len() + 1 - if keep { 0 } else { ids_c.len() };
        Verdict::from_parts(vec![
            part("one note added", new.len() == 1),
            part("title", n.is_some_and(|n| fuzzy_eq(&n.title, &mt))),
            part("merged text", n.is_some_and(|n| fuzzy_eq(&n.body, &mb))),
            part(
                if keep {
                    "originals kept"
                } else {
                    "originals deleted"
                },
                originals,
            ),
            part(
                "other notes intact",
                others_intact(&b.device, &a.device, &ids_c) && a.device.notes.len() == expected_len,
            ),
        ])
    };
    let mut plan = vec![
        PlanStep::Open(App::Notes),
        tap("add"),
        type_into(TITLE_FIELD, &merged_title),
        type_into(BODY_FIELD, &merged_body),
        tap("save"),
    ];
    let (mt1, mb1) = (merged_title.clone(), merged_body.clone());
    let mut subgoals = vec![
        notes_open(),
        SubGoal::new("editor_open", "Start a new note in the Notes app.", |_, a| {
            on_screen(a, "notes/New")
        }),
        SubGoal::new(
            "merged_note_saved",
            format!(
                "In the Notes app, create a new note titled \"{merged_title}\" whose text is the text of {order}."
            ),
            move |b, a| {
                added(&b.device, &a.device)
                    .iter()
                    .any(|n| fuzzy_eq(&n.title, &mt1) && fuzzy_eq(&n.body, &mb1))
            },
        ),
    ];
    if !keep {
        for t in &titles {
            plan.extend([tap_row("note_row", t), tap("delete"), tap("button1")]);
        }
        let ids_s = ids.clone();
        subgoals.push(SubGoal::new(
            "originals_deleted",
            format!(
                "In the Notes app, delete the notes {}.",
                quote_list(&titles)
            ),
            move |_, a| ids_s.iter().all(|id| note(&a.device, *id).is_none()),
        ));
    }
    plan.push(complete());
    SimTask {
        instruction,
        complexity: if keep { 2 } else { k as u32 + 2 },
        params: params(&[
            ("titles", j(&titles)),
            ("merged_title", j(&merged_title)),
            ("keep", j(keep)),
        ]),
        apps: vec![App::Notes],
        answer: None,
        check: Box::new(check),
        subgoals,
        plan,
    }
}

fn count(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    let noise = rng.random_range(2..=6);
    add_noise(rng, data, noise);
    let folder = data
        .note_folders
        .choose(rng)
        .cloned()
        .unwrap_or_else(|| "Personal".into());
    if data.notes_in(Some(&folder)).is_empty() {
        let title = fresh_title(rng, data, NEW_TITLES);
        add_note(data, &folder, &title, NEW_BODIES[0]);
    }
    let n = data.notes_in(Some(&folder)).len();
    let value = n.to_string();
    let key = format!("notes/List(Some({folder:?}))");
    SimTask {
        instruction: format!(
            "How many notes are in the {folder} folder of the Notes app? Answer with a number."
        ),
        complexity: 2,
        params: params(&[("folder", j(&folder))]),
        apps: vec![App::Notes],
        answer: Some(value.clone()),
        check: answer_check(value.clone()),
        subgoals: vec![
            notes_open(),
            SubGoal::new(
                "folder_open",
                format!("Open the {folder} folder in the Notes app."),
                move |_, a| on_screen(a, &key),
            ),
        ],
        plan: vec![
            PlanStep::Open(App::Notes),
            tap(&tab_id(&folder)),
            answer(&value),
        ],
    }
}
