//! Task templates: expenses (add one or several rows, delete named rows, delete exact
//! duplicates while keeping one of each, edit an amount, and answer a total), with noise rows
//! around the targets that must survive.
//!
//! Rows are compared as (name, amount, category, note) multisets, so a check does not care
//! which copy of a duplicate survived or which id a re-created row got.

use rand::seq::{IndexedRandom, SliceRandom};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::emulator::sim::apps::App;
use crate::emulator::sim::content::{pick, EXPENSE_CATEGORIES, EXPENSE_NAMES};
use crate::emulator::sim::oracle::{answer, complete, tap, tap_row, type_into, PlanStep, Sel};
use crate::emulator::sim::state::{format_cents, parse_cents, Expense, PhoneData};
use crate::emulator::sim::tasks::{
    answer_check, field, in_app, j, on_screen, params, part, SimTask, SubGoal, Template,
};
use crate::task::{fuzzy_eq, StateProbe, TaskKind, Verdict};

pub const TEMPLATES: &[Template] = &[
    Template {
        name: "expenses.add",
        family: "expenses",
        kinds: &[TaskKind::DataEntry],
        build: add,
    },
    Template {
        name: "expenses.add_multiple",
        family: "expenses",
        kinds: &[TaskKind::DataEntry],
        build: add_multiple,
    },
    Template {
        name: "expenses.delete_named",
        family: "expenses",
        kinds: &[TaskKind::Deletion],
        build: delete_named,
    },
    Template {
        name: "expenses.delete_duplicates",
        family: "expenses",
        kinds: &[TaskKind::Deletion],
        build: delete_duplicates,
    },
    Template {
        name: "expenses.edit_amount",
        family: "expenses",
        kinds: &[TaskKind::Editing],
        build: edit_amount,
    },
    Template {
        name: "expenses.total",
        family: "expenses",
        kinds: &[TaskKind::Retrieval],
        build: total,
    },
];

/// Task rows: (name, a similar name for distractors, category). None of these names is in
/// the base content's pool, so a target drawn from here is the only row with its name.
const ITEMS: &[(&str, &str, &str)] = &[
    ("Dentist visit", "Dentist parking", "Health"),
    ("Train ticket", "Train pass", "Transport"),
    ("Birthday cake", "Birthday card", "Food"),
    ("Yoga class", "Yoga mat", "Health"),
    ("Car wash", "Car insurance", "Transport"),
    ("Laundry", "Laundry detergent", "Other"),
    ("Museum entry", "Museum shop", "Entertainment"),
    ("Pizza night", "Pizza delivery", "Food"),
    ("Flowers", "Flower pot", "Shopping"),
    ("Bike repair", "Bike lock", "Transport"),
    ("Vet appointment", "Vet medicine", "Health"),
    ("Printer ink", "Printer paper", "Shopping"),
    ("Streaming plan", "Streaming rental", "Bills"),
    ("Farmers market", "Fish market", "Food"),
    ("Plumber", "Plumbing parts", "Bills"),
    ("Hotel night", "Hotel breakfast", "Other"),
    ("Ferry ticket", "Ferry parking", "Transport"),
    ("Board game", "Board game cafe", "Entertainment"),
    ("Paint supplies", "Paint brushes", "Shopping"),
    ("Water bill", "Water filter", "Bills"),
    ("Bowling", "Bowling shoes", "Entertainment"),
    ("Sushi takeout", "Sushi class", "Food"),
];

/// The category each base-content name belongs in (the base content draws categories at
/// random; the task set-up puts its rows in a sensible one so the list reads like a real one).
fn usual_category(name: &str) -> Option<&'static str> {
    Some(match name {
        "Groceries" | "Coffee" | "Dinner out" | "Lunch" | "Snacks" => "Food",
        "Bus pass" | "Taxi" | "Gas" | "Parking" => "Transport",
        "Electricity bill" | "Phone bill" | "Internet" => "Bills",
        "Movie tickets" | "Concert" => "Entertainment",
        "Gym membership" | "Pharmacy" => "Health",
        "Books" | "Shoes" | "Gift" => "Shopping",
        "Haircut" => "Other",
        _ => return None,
    })
}

const NOTES: &[&str] = &[
    "split with Alex",
    "work trip",
    "reimbursable",
    "paid in cash",
    "for the kitchen",
    "annual checkup",
    "gift for Mom",
    "weekend away",
    "monthly",
    "with the team",
];

/// A row as checks compare it.
pub(crate) type Key = (String, u64, String, String);

fn key(e: &Expense) -> Key {
    (
        e.name.clone(),
        e.amount_cents,
        e.category.clone(),
        e.note.clone(),
    )
}

pub(crate) fn keys(d: &PhoneData) -> Vec<Key> {
    let mut k: Vec<Key> = d.expenses.iter().map(key).collect();
    k.sort();
    k
}

/// Multiset difference `a - b`.
pub(crate) fn minus(a: &[Key], b: &[Key]) -> Vec<Key> {
    let mut rest = b.to_vec();
    let mut out = Vec::new();
    for k in a {
        match rest.iter().position(|r| r == k) {
            Some(i) => {
                rest.swap_remove(i);
            }
            None => out.push(k.clone()),
        }
    }
    out
}

fn count(d: &PhoneData, k: &Key) -> usize {
    d.expenses.iter().filter(|e| key(e) == *k).count()
}

/// The rows that are none of `targets`, sorted.
fn others(d: &PhoneData, targets: &[Key]) -> Vec<Key> {
    keys(d)
        .into_iter()
        .filter(|k| !targets.contains(k))
        .collect()
}

/// Every app's data but the expenses (and the id counter) is as it was.
fn rest_unchanged(before: &PhoneData, after: &PhoneData) -> bool {
    let mut a = after.clone();
    a.expenses = before.expenses.clone();
    a.next_id = before.next_id;
    a == *before
}

/// An expense the agent is asked to enter.
#[derive(Clone, Debug)]
struct Target {
    name: String,
    cents: u64,
    category: String,
    note: String,
}

impl Target {
    fn matches(&self, k: &Key) -> bool {
        fuzzy_eq(&k.0, &self.name)
            && k.1 == self.cents
            && k.2.eq_ignore_ascii_case(&self.category)
            && fuzzy_eq(&k.3, &self.note)
    }

    /// `"Yoga class", amount 12.50, category Health, note "monthly"`.
    fn describe(&self) -> String {
        let note = if self.note.is_empty() {
            "no note".to_string()
        } else {
            format!("note \"{}\"", self.note)
        };
        format!(
            "\"{}\", amount {}, category {}, {note}",
            self.name,
            format_cents(self.cents),
            self.category
        )
    }

    fn json(&self) -> serde_json::Value {
        serde_json::json!({
            "name": self.name,
            "amount": format_cents(self.cents),
            "category": self.category,
            "note": self.note,
        })
    }

    /// The oracle's steps from the list to the saved row.
    fn plan(&self) -> Vec<PlanStep> {
        let mut p = vec![
            tap("add"),
            type_into("name", &self.name),
            type_into("amount", &format_cents(self.cents)),
            tap("category"),
            tap_row("text1", &self.category),
        ];
        if !self.note.is_empty() {
            p.push(type_into("note", &self.note));
        }
        p.push(tap("save"));
        p
    }
}

fn amount(rng: &mut ChaCha8Rng) -> u64 {
    let c = rng.random_range(200..25_000u64);
    if rng.random_bool(0.4) {
        c / 100 * 100
    } else {
        c
    }
}

/// `n` distinct task items.
fn items(rng: &mut ChaCha8Rng, n: usize) -> Vec<(&'static str, &'static str, &'static str)> {
    ITEMS.choose_multiple(rng, n).copied().collect()
}

fn push(data: &mut PhoneData, name: &str, cents: u64, category: &str, note: &str) {
    let id = data.fresh_id();
    data.expenses.push(Expense {
        id,
        name: name.to_string(),
        amount_cents: cents,
        category: category.to_string(),
        note: note.to_string(),
    });
}

/// Tops the list up with noise rows (so that it scrolls), none named like `reserved`, then
/// makes every row unique (an exact duplicate in the noise would be ambiguous for the
/// duplicate task, and harmless elsewhere).
fn noise(rng: &mut ChaCha8Rng, data: &mut PhoneData, reserved: &[&str]) {
    for e in &mut data.expenses {
        if let Some(c) = usual_category(&e.name) {
            e.category = c.to_string();
        }
    }
    let want = rng.random_range(14..=20);
    let pool: Vec<(&str, &str)> = EXPENSE_NAMES
        .iter()
        .map(|n| (*n, usual_category(n).unwrap_or("Other")))
        .chain(ITEMS.iter().map(|(n, _, c)| (*n, *c)))
        .filter(|(n, _)| !reserved.contains(n))
        .collect();
    while data.expenses.len() < want {
        let (name, category) = *pool.choose(rng).unwrap_or(&("Snacks", "Food"));
        let note = if rng.random_bool(0.2) {
            pick(rng, NOTES)
        } else {
            ""
        };
        let cents = amount(rng);
        push(data, name, cents, category, note);
    }
    let mut seen: Vec<Key> = Vec::new();
    for e in &mut data.expenses {
        while seen.contains(&key(e)) {
            e.amount_cents += 1;
        }
        seen.push(key(e));
    }
}

/// Shuffles which row is newest (ids decide the list order), keeping the set of ids.
fn shuffle_order(rng: &mut ChaCha8Rng, data: &mut PhoneData) {
    let mut ids: Vec<u32> = data.expenses.iter().map(|e| e.id).collect();
    ids.sort_unstable();
    data.expenses.shuffle(rng);
    for (e, id) in data.expenses.iter_mut().zip(ids) {
        e.id = id;
    }
}

fn opened() -> SubGoal {
    SubGoal::new("expenses_open", "Open the Expenses app.", |_, a| {
        in_app(a, App::Expenses)
    })
}

/// A new-row check: every target added (fuzzy name and note), nothing removed, nothing else
/// added, every other app untouched.
fn added_check(targets: Vec<Target>) -> impl Fn(&StateProbe, &StateProbe, Option<&str>) -> Verdict {
    move |b, a, _| {
        let (kb, ka) = (keys(&b.device), keys(&a.device));
        let mut added = minus(&ka, &kb);
        let removed = minus(&kb, &ka);
        let mut parts = Vec::new();
        let extra = added.len() != targets.len();
        for t in &targets {
            let hit = added.iter().position(|k| t.matches(k));
            if let Some(i) = hit {
                added.swap_remove(i);
            }
            parts.push(part(&format!("added {}", t.name), hit.is_some()));
        }
        parts.push(part("no other expense added", !extra));
        parts.push(part("no expense removed", removed.is_empty()));
        parts.push(part(
            "nothing else changed",
            rest_unchanged(&b.device, &a.device),
        ));
        Verdict::from_parts(parts)
    }
}

fn was_added(b: &StateProbe, a: &StateProbe, t: &Target) -> bool {
    minus(&keys(&a.device), &keys(&b.device))
        .iter()
        .any(|k| t.matches(k))
}

fn target(rng: &mut ChaCha8Rng, item: (&str, &str, &str), note_rate: f64) -> Target {
    let (name, _, category) = item;
    // Now and then the category is not the obvious one (a gift bought at a shop, …).
    let category = if rng.random_bool(0.2) {
        pick(rng, EXPENSE_CATEGORIES)
    } else {
        category
    };
    Target {
        name: name.to_string(),
        cents: amount(rng),
        category: category.to_string(),
        note: if rng.random_bool(note_rate) {
            pick(rng, NOTES).to_string()
        } else {
            String::new()
        },
    }
}

fn add(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    let item = items(rng, 1)[0];
    let t = target(rng, item, 0.7);
    noise(rng, data, &[item.0]);
    shuffle_order(rng, data);
    let mut plan = vec![PlanStep::Open(App::Expenses)];
    plan.extend(t.plan());
    plan.push(complete());
    let (t1, t2) = (t.clone(), t.clone());
    SimTask {
        instruction: format!("Add an expense in the Expenses app: {}.", t.describe()),
        complexity: 3,
        params: params(&[("expense", t.json())]),
        apps: vec![App::Expenses],
        answer: None,
        check: Box::new(added_check(vec![t.clone()])),
        subgoals: vec![
            opened(),
            SubGoal::new(
                "form_open",
                "Open the new-expense form in the Expenses app.",
                |_, a| on_screen(a, "expenses/New"),
            ),
            SubGoal::new(
                "name_and_amount_entered",
                format!(
                    "In the new-expense form, enter the name \"{}\" and the amount {}.",
                    t.name,
                    format_cents(t.cents)
                ),
                move |_, a| {
                    on_screen(a, "expenses/New")
                        && fuzzy_eq(field(a, "name"), &t1.name)
                        && parse_cents(field(a, "amount")) == Some(t1.cents)
                },
            ),
            SubGoal::new(
                "expense_saved",
                format!("Add an expense in the Expenses app: {}.", t.describe()),
                move |b, a| was_added(b, a, &t2),
            ),
        ],
        plan,
    }
}

fn add_multiple(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    let n = if rng.random_bool(0.5) { 2 } else { 3 };
    let picked = items(rng, n);
    let targets: Vec<Target> = picked.iter().map(|i| target(rng, *i, 0.5)).collect();
    let reserved: Vec<&str> = picked.iter().map(|i| i.0).collect();
    noise(rng, data, &reserved);
    shuffle_order(rng, data);
    let mut plan = vec![PlanStep::Open(App::Expenses)];
    for t in &targets {
        plan.extend(t.plan());
    }
    plan.push(complete());
    let mut subgoals = vec![opened()];
    for (i, t) in targets.iter().enumerate() {
        let t2 = t.clone();
        subgoals.push(SubGoal::new(
            &format!("expense_{}_saved", i + 1),
            format!("Add an expense in the Expenses app: {}.", t.describe()),
            move |b, a| was_added(b, a, &t2),
        ));
    }
    let list = targets
        .iter()
        .map(|t| format!("({})", t.describe()))
        .collect::<Vec<_>>()
        .join("; ");
    SimTask {
        instruction: format!("Add these {n} expenses in the Expenses app: {list}."),
        complexity: if n == 2 { 5 } else { 6 },
        params: params(&[(
            "expenses",
            serde_json::Value::Array(targets.iter().map(Target::json).collect()),
        )]),
        apps: vec![App::Expenses],
        answer: None,
        check: Box::new(added_check(targets)),
        subgoals,
        plan,
    }
}

/// The oracle's steps to delete the row named `name`: through its detail page, or through
/// the long-press menu.
fn delete_steps(name: &str, long_press: bool) -> Vec<PlanStep> {
    if long_press {
        vec![
            PlanStep::LongPress(Sel::row("expense_row", name)),
            tap_row("text1", "Delete"),
            tap("button1"),
        ]
    } else {
        vec![tap_row("expense_row", name), tap("delete"), tap("button1")]
    }
}

fn quoted(names: &[String]) -> String {
    let q: Vec<String> = names.iter().map(|n| format!("\"{n}\"")).collect();
    match q.len() {
        0 => String::new(),
        1 => q[0].clone(),
        _ => format!("{} and {}", q[..q.len() - 1].join(", "), q[q.len() - 1]),
    }
}

fn delete_named(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    let n = if rng.random_bool(0.6) { 1 } else { 2 };
    let picked = items(rng, n);
    let mut targets: Vec<Key> = Vec::new();
    let mut reserved: Vec<&str> = Vec::new();
    for (name, similar, category) in &picked {
        let cents = amount(rng);
        let note = if rng.random_bool(0.3) {
            pick(rng, NOTES)
        } else {
            ""
        };
        push(data, name, cents, category, note);
        targets.push((
            name.to_string(),
            cents,
            category.to_string(),
            note.to_string(),
        ));
        // A distractor with a similar name, often with the same amount.
        let dc = if rng.random_bool(0.5) {
            cents
        } else {
            amount(rng)
        };
        push(data, similar, dc, category, "");
        reserved.push(name);
    }
    noise(rng, data, &reserved);
    shuffle_order(rng, data);
    let names: Vec<String> = targets.iter().map(|t| t.0.clone()).collect();
    let mut plan = vec![PlanStep::Open(App::Expenses)];
    for name in &names {
        plan.extend(delete_steps(name, rng.random_bool(0.4)));
    }
    plan.push(complete());
    let mut subgoals = vec![opened()];
    for (i, t) in targets.iter().enumerate() {
        let k = t.clone();
        subgoals.push(SubGoal::new(
            &format!("expense_{}_deleted", i + 1),
            format!("Delete the \"{}\" expense in the Expenses app.", t.0),
            move |_, a| count(&a.device, &k) == 0,
        ));
    }
    let what = if n == 1 {
        format!("the expense {}", quoted(&names))
    } else {
        format!("the expenses {}", quoted(&names))
    };
    let amounts: Vec<String> = targets
        .iter()
        .map(|t| format!("{} is {}", t.0, format_cents(t.1)))
        .collect();
    let ts = targets.clone();
    let check = move |b: &StateProbe, a: &StateProbe, _: Option<&str>| {
        let mut parts: Vec<(String, bool)> = ts
            .iter()
            .map(|k| part(&format!("deleted {}", k.0), count(&a.device, k) == 0))
            .collect();
        parts.push(part(
            "other expenses intact",
            others(&a.device, &ts) == others(&b.device, &ts),
        ));
        parts.push(part(
            "nothing else changed",
            rest_unchanged(&b.device, &a.device),
        ));
        Verdict::from_parts(parts)
    };
    SimTask {
        instruction: format!(
            "Delete {what} in the Expenses app ({}). Keep all other expenses.",
            amounts.join(", ")
        ),
        complexity: if n == 1 { 2 } else { 3 },
        params: params(&[("names", j(&names))]),
        apps: vec![App::Expenses],
        answer: None,
        check: Box::new(check),
        subgoals,
        plan,
    }
}

fn delete_duplicates(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    let groups = if rng.random_bool(0.7) { 2 } else { 3 };
    let picked = items(rng, groups);
    // Copies per group: 2 or 3, with at most 4 extra copies in all.
    let mut copies: Vec<usize> = (0..groups).map(|_| rng.random_range(2..=3)).collect();
    while copies.iter().map(|c| c - 1).sum::<usize>() > 4 {
        if let Some(c) = copies.iter_mut().find(|c| **c == 3) {
            *c = 2;
        }
    }
    let reserved: Vec<&str> = picked.iter().map(|i| i.0).collect();
    // Near-duplicates (a similar name, same amount) are not exact duplicates: they stay.
    let mut dups: Vec<Key> = Vec::new();
    for (name, similar, category) in &picked {
        let cents = amount(rng);
        let note = if rng.random_bool(0.3) {
            pick(rng, NOTES)
        } else {
            ""
        };
        dups.push((
            name.to_string(),
            cents,
            category.to_string(),
            note.to_string(),
        ));
        if rng.random_bool(0.5) {
            push(data, similar, cents, category, note);
        }
    }
    noise(rng, data, &reserved);
    for (k, c) in dups.iter().zip(&copies) {
        for _ in 0..*c {
            push(data, &k.0, k.1, &k.2, &k.3);
        }
    }
    shuffle_order(rng, data);
    let mut plan = vec![PlanStep::Open(App::Expenses)];
    let mut subgoals = vec![opened()];
    for (k, c) in dups.iter().zip(&copies) {
        let long = rng.random_bool(0.4);
        for _ in 1..*c {
            plan.extend(delete_steps(&k.0, long));
        }
        let k2 = k.clone();
        subgoals.push(SubGoal::new(
            &format!("{}_deduplicated", k.0.to_lowercase().replace(' ', "_")),
            format!(
                "Delete the duplicate copies of the \"{}\" expense in the Expenses app, \
                 keeping one.",
                k.0
            ),
            move |_, a| count(&a.device, &k2) == 1,
        ));
    }
    plan.push(complete());
    let extra: usize = copies.iter().map(|c| c - 1).sum();
    let ds = dups.clone();
    let check = move |b: &StateProbe, a: &StateProbe, _: Option<&str>| {
        let mut parts: Vec<(String, bool)> = ds
            .iter()
            .map(|k| part(&format!("one {} left", k.0), count(&a.device, k) == 1))
            .collect();
        parts.push(part(
            "other expenses intact",
            others(&a.device, &ds) == others(&b.device, &ds),
        ));
        parts.push(part(
            "nothing else changed",
            rest_unchanged(&b.device, &a.device),
        ));
        Verdict::from_parts(parts)
    };
    SimTask {
        instruction: "Some expenses in the Expenses app were entered more than once. Delete \
                      the exact duplicates (same name, amount, category and note), keeping one \
                      of each, and leave every other expense as it is."
            .into(),
        complexity: if extra <= 2 { 3 } else { 4 },
        params: params(&[
            (
                "duplicates",
                j(dups.iter().map(|k| k.0.clone()).collect::<Vec<_>>()),
            ),
            ("copies", j(&copies)),
        ]),
        apps: vec![App::Expenses],
        answer: None,
        check: Box::new(check),
        subgoals,
        plan,
    }
}

fn edit_amount(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    let (name, similar, category) = items(rng, 1)[0];
    let old = amount(rng);
    let mut new = amount(rng);
    while new == old {
        new = amount(rng);
    }
    let note = if rng.random_bool(0.3) {
        pick(rng, NOTES)
    } else {
        ""
    };
    push(data, name, old, category, note);
    push(data, similar, new, category, "");
    noise(rng, data, &[name]);
    shuffle_order(rng, data);
    let id = data
        .expenses
        .iter()
        .find(|e| e.name == name)
        .map_or(0, |e| e.id);
    let before: Key = (
        name.to_string(),
        old,
        category.to_string(),
        note.to_string(),
    );
    let after: Key = (
        name.to_string(),
        new,
        category.to_string(),
        note.to_string(),
    );
    let (b1, a1) = (before.clone(), after.clone());
    let check = move |b: &StateProbe, a: &StateProbe, _: Option<&str>| {
        let pair = [b1.clone(), a1.clone()];
        Verdict::from_parts(vec![
            part(
                "amount updated",
                count(&a.device, &a1) == 1 && count(&a.device, &b1) == 0,
            ),
            part(
                "other expenses intact",
                others(&a.device, &pair) == others(&b.device, &pair),
            ),
            part("nothing else changed", rest_unchanged(&b.device, &a.device)),
        ])
    };
    let a2 = after.clone();
    let detail = format!("expenses/Detail({id})");
    let new_s = format_cents(new);
    SimTask {
        instruction: format!(
            "In the Expenses app, change the amount of the \"{name}\" expense from {} to {new_s}.",
            format_cents(old)
        ),
        complexity: 3,
        params: params(&[
            ("name", j(name)),
            ("old", j(format_cents(old))),
            ("new", j(&new_s)),
        ]),
        apps: vec![App::Expenses],
        answer: None,
        check: Box::new(check),
        subgoals: vec![
            opened(),
            SubGoal::new(
                "expense_open",
                format!("Open the \"{name}\" expense in the Expenses app."),
                move |_, a| on_screen(a, &detail),
            ),
            SubGoal::new(
                "amount_changed",
                format!("Change the amount of the \"{name}\" expense to {new_s}."),
                move |_, a| count(&a.device, &a2) == 1,
            ),
        ],
        plan: vec![
            PlanStep::Open(App::Expenses),
            tap_row("expense_row", name),
            tap("edit"),
            type_into("amount", &new_s),
            tap("save"),
            complete(),
        ],
    }
}

fn total(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    let all = rng.random_bool(0.3);
    let category = pick(rng, EXPENSE_CATEGORIES).to_string();
    // The category gets a few rows of its own (it may have none in the base content).
    let mine: Vec<&(&str, &str, &str)> = ITEMS.iter().filter(|(_, _, c)| *c == category).collect();
    for _ in 0..rng.random_range(2..=3) {
        let name = match mine.choose(rng) {
            Some((n, _, _)) => *n,
            None => pick(rng, EXPENSE_NAMES),
        };
        let cents = amount(rng);
        push(data, name, cents, &category, "");
    }
    noise(rng, data, &[]);
    shuffle_order(rng, data);
    let sum: u64 = data
        .expenses
        .iter()
        .filter(|e| all || e.category == category)
        .map(|e| e.amount_cents)
        .sum();
    let value = format_cents(sum);
    let question = if all {
        "What is the total of all my expenses in the Expenses app? Answer with the amount as a \
         number, like 42.50."
            .to_string()
    } else {
        format!(
            "What is the total of my {category} expenses in the Expenses app? Answer with the \
             amount as a number, like 42.50."
        )
    };
    let mut subgoals = vec![opened()];
    let mut plan = vec![PlanStep::Open(App::Expenses)];
    if !all {
        let screen = format!("expenses/Category({category:?})");
        subgoals.push(SubGoal::new(
            "category_shown",
            format!("Show only the {category} expenses in the Expenses app."),
            move |_, a| on_screen(a, &screen),
        ));
        plan.push(tap("filter"));
        plan.push(tap_row("text1", &category));
    }
    plan.push(answer(&value));
    SimTask {
        instruction: question,
        complexity: if all { 1 } else { 2 },
        params: params(&[("category", j(if all { "all" } else { category.as_str() }))]),
        apps: vec![App::Expenses],
        answer: Some(value.clone()),
        check: answer_check(value),
        subgoals,
        plan,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::emulator::sim::apps::Realism;
    use crate::emulator::sim::tasks::{find, generate};

    fn probe(d: &PhoneData) -> StateProbe {
        StateProbe {
            device: d.clone(),
            ..StateProbe::default()
        }
    }

    fn task(name: &str, seed: u64) -> (PhoneData, SimTask) {
        let t = find(name).expect("template");
        generate(t, seed, &Realism::default())
    }

    #[test]
    fn multiset_difference() {
        let k = |n: &str| (n.to_string(), 100, "Food".to_string(), String::new());
        let a = vec![k("a"), k("a"), k("b")];
        let b = vec![k("a"), k("c")];
        assert_eq!(minus(&a, &b), vec![k("a"), k("b")]);
        assert_eq!(minus(&b, &a), vec![k("c")]);
    }

    #[test]
    fn add_accepts_fuzzy_text_and_rejects_wrong_amounts() {
        for seed in 0..20 {
            let (d, t) = task("expenses.add", seed);
            let name = t.params["expense"]["name"].as_str().unwrap().to_string();
            let cents = parse_cents(t.params["expense"]["amount"].as_str().unwrap()).unwrap();
            let category = t.params["expense"]["category"]
                .as_str()
                .unwrap()
                .to_string();
            let note = t.params["expense"]["note"].as_str().unwrap().to_string();
            let before = probe(&d);
            let mut good = d.clone();
            push(&mut good, &name.to_lowercase(), cents, &category, &note);
            assert!(
                (t.check)(&before, &probe(&good), None).passed(),
                "seed {seed}"
            );
            let mut wrong = d.clone();
            push(&mut wrong, &name, cents + 100, &category, &note);
            assert!(!(t.check)(&before, &probe(&wrong), None).passed());
            let mut twice = good.clone();
            push(&mut twice, &name, cents, &category, &note);
            assert!(!(t.check)(&before, &probe(&twice), None).passed());
            let mut lost = good.clone();
            lost.expenses.remove(0);
            assert!(!(t.check)(&before, &probe(&lost), None).passed());
        }
    }

    #[test]
    fn duplicates_keep_one_of_each_and_the_rest() {
        for seed in 0..20 {
            let (d, t) = task("expenses.delete_duplicates", seed);
            let before = probe(&d);
            let names: Vec<String> =
                serde_json::from_value(t.params["duplicates"].clone()).unwrap();
            // Keep the first copy of each duplicated row.
            let mut good = d.clone();
            let mut seen: Vec<Key> = Vec::new();
            good.expenses.retain(|e| {
                let k = key(e);
                if names.contains(&e.name) && seen.contains(&k) {
                    return false;
                }
                seen.push(k);
                true
            });
            assert!(
                (t.check)(&before, &probe(&good), None).passed(),
                "seed {seed}"
            );
            // Deleting every copy fails.
            let mut all = d.clone();
            all.expenses.retain(|e| e.name != names[0]);
            assert!(!(t.check)(&before, &probe(&all), None).passed());
            // Deleting a noise row as well fails.
            let mut extra = good.clone();
            let i = extra
                .expenses
                .iter()
                .position(|e| !names.contains(&e.name))
                .unwrap();
            extra.expenses.remove(i);
            assert!(!(t.check)(&before, &probe(&extra), None).passed());
        }
    }

    #[test]
    fn delete_named_spares_the_similar_rows() {
        for seed in 0..20 {
            let (d, t) = task("expenses.delete_named", seed);
            let before = probe(&d);
            let names: Vec<String> = serde_json::from_value(t.params["names"].clone()).unwrap();
            let mut good = d.clone();
            good.expenses.retain(|e| !names.contains(&e.name));
            assert!(
                (t.check)(&before, &probe(&good), None).passed(),
                "seed {seed}"
            );
            assert_eq!(good.expenses.len() + names.len(), d.expenses.len());
            let mut greedy = good.clone();
            greedy
                .expenses
                .retain(|e| !names.iter().any(|n| e.name.starts_with(&n[..3])));
            if greedy.expenses.len() < good.expenses.len() {
                assert!(!(t.check)(&before, &probe(&greedy), None).passed());
            }
        }
    }

    #[test]
    fn totals_match_the_list() {
        for seed in 0..20 {
            let (d, t) = task("expenses.total", seed);
            let p = probe(&d);
            let expected = t.answer.clone().unwrap();
            assert!((t.check)(&p, &p, Some(&expected)).passed());
            assert!((t.check)(&p, &p, Some(&format!("${expected}"))).passed());
            let off = format_cents(parse_cents(&expected).unwrap() * 2);
            assert!(!(t.check)(&p, &p, Some(&off)).passed());
        }
    }

    #[test]
    fn lists_scroll_and_targets_are_unique() {
        for seed in 0..20 {
            let (d, t) = task("expenses.edit_amount", seed);
            assert!(d.expenses.len() >= 14, "enough rows to scroll");
            let name = t.params["name"].as_str().unwrap();
            assert_eq!(d.expenses.iter().filter(|e| e.name == name).count(), 1);
        }
    }
}
