//! Expenses (modelled on Pro Expense, `com.arduia.expense`): a list of expenses, newest first,
//! under a header with the total; a category filter (the header then totals that category);
//! a search screen that filters as you type; a FAB that opens the new-expense form (name,
//! amount, category from a single-choice dialog, note); a detail page with Edit and Delete
//! (confirmed); and a long-press menu on every row (Edit, Delete).

use crate::emulator::sim::apps::ui::{Item, ScreenBuilder};
use crate::emulator::sim::apps::{Dialog, Ev as AppEv, Route, World};
use crate::emulator::sim::content::EXPENSE_CATEGORIES;
use crate::emulator::sim::render::Icon;
use crate::emulator::sim::state::{format_cents, parse_cents, Expense};

#[derive(Clone, Debug, PartialEq)]
pub enum Page {
    /// Every expense, newest first.
    Main,
    /// The expenses of one category.
    Category(String),
    /// Filter-as-you-type over names, categories and notes.
    Search,
    Detail(u32),
    New,
    Edit(u32),
}

impl Page {
    pub fn root() -> Page {
        Page::Main
    }
}

#[derive(Clone, Debug, PartialEq)]
pub enum Ev {
    /// The filter action: a dialog of categories.
    ChooseFilter,
    /// Show one category (`None`: all expenses).
    Filter(Option<String>),
    OpenSearch,
    /// The FAB: an empty form.
    New,
    /// Open the edit form of an expense.
    Edit(u32),
    /// The form's category row: a dialog of categories.
    ChooseCategory,
    SetCategory(String),
    /// The form's Save action (new or edit, by the screen).
    Save,
    /// A row's long-press menu.
    Menu(u32),
    /// Ask before deleting.
    ConfirmDelete(u32),
    Delete(u32),
}

/// `$12.50`.
pub fn money(cents: u64) -> String {
    format!("${}", format_cents(cents))
}

fn route(p: Page) -> Route {
    Route::Expenses(p)
}

fn ev(e: Ev) -> AppEv {
    AppEv::Expenses(e)
}

fn find(w: &World, id: u32) -> Option<&Expense> {
    w.data.expenses.iter().find(|e| e.id == id)
}

fn row(b: &mut ScreenBuilder<'_>, e: &Expense) {
    let amount = money(e.amount_cents);
    b.item(Item {
        id: "expense_row",
        title: &e.name,
        subtitle: Some(&e.category),
        icon: Some(Icon::Wallet),
        trailing: Some(&amount),
        on_click: Some(AppEv::Push(route(Page::Detail(e.id)))),
        on_long_press: Some(ev(Ev::Menu(e.id))),
        selected: false,
    });
}

fn count_label(n: usize) -> String {
    if n == 1 {
        "1 expense".into()
    } else {
        format!("{n} expenses")
    }
}

fn list(w: &World, b: &mut ScreenBuilder<'_>, category: Option<&str>) {
    let rows: Vec<&Expense> = w
        .data
        .expenses_listed()
        .into_iter()
        .filter(|e| category.is_none_or(|c| e.category == c))
        .collect();
    let total: u64 = rows.iter().map(|e| e.amount_cents).sum();
    let label = match category {
        Some(c) => format!("{c} total ({})", count_label(rows.len())),
        None => format!("Total spent ({})", count_label(rows.len())),
    };
    b.detail("total", &label, &money(total));
    if rows.is_empty() {
        b.empty(match category {
            Some(_) => "No expenses in this category",
            None => "No expenses yet",
        });
    } else {
        b.section("Recent");
        for e in rows {
            row(b, e);
        }
    }
    b.fab(Icon::Plus, "Add expense", "add", ev(Ev::New));
}

fn form(w: &World, b: &mut ScreenBuilder<'_>, title: &str) {
    b.app_bar(title, true, &[(Icon::Check, "Save", "save", ev(Ev::Save))]);
    let focus = w.ui.focus.as_deref();
    for (id, label) in [("name", "Name"), ("amount", "Amount")] {
        b.field(id, label, w.ui.field(id), focus == Some(id));
    }
    let category = w.ui.field("category");
    b.item(Item {
        id: "category",
        title: "Category",
        subtitle: Some(if category.is_empty() {
            "Choose a category"
        } else {
            category
        }),
        icon: Some(Icon::Grid),
        on_click: Some(ev(Ev::ChooseCategory)),
        ..Item::default()
    });
    b.field("note", "Note", w.ui.field("note"), focus == Some("note"));
}

pub fn build(page: &Page, w: &World, b: &mut ScreenBuilder<'_>) {
    match page {
        Page::Main | Page::Category(_) => {
            let category = match page {
                Page::Category(c) => Some(c.as_str()),
                _ => None,
            };
            b.app_bar(
                category.unwrap_or("Expenses"),
                category.is_some(),
                &[
                    (Icon::Search, "Search", "search", ev(Ev::OpenSearch)),
                    (
                        Icon::Menu,
                        "Filter by category",
                        "filter",
                        ev(Ev::ChooseFilter),
                    ),
                ],
            );
            list(w, b, category);
        }
        Page::Search => {
            b.app_bar("Search", true, &[]);
            let q = w.ui.field("query");
            b.field(
                "query",
                "Search expenses",
                q,
                w.ui.focus.as_deref() == Some("query"),
            );
            let q = q.trim().to_lowercase();
            if q.is_empty() {
                b.empty("Type to search your expenses");
                return;
            }
            let hits: Vec<&Expense> = w
                .data
                .expenses_listed()
                .into_iter()
                .filter(|e| {
                    e.name.to_lowercase().contains(&q)
                        || e.category.to_lowercase().contains(&q)
                        || e.note.to_lowercase().contains(&q)
                })
                .collect();
            if hits.is_empty() {
                b.empty("No matching expenses");
            }
            for e in hits {
                row(b, e);
            }
        }
        Page::Detail(id) => {
            let Some(e) = find(w, *id) else {
                b.app_bar("Expense", true, &[]);
                b.empty("This expense no longer exists");
                return;
            };
            b.app_bar(
                "Expense",
                true,
                &[
                    (Icon::Edit, "Edit", "edit", ev(Ev::Edit(*id))),
                    (Icon::Trash, "Delete", "delete", ev(Ev::ConfirmDelete(*id))),
                ],
            );
            b.detail("name", "Name", &e.name);
            b.detail("amount", "Amount", &money(e.amount_cents));
            b.detail("category", "Category", &e.category);
            b.detail(
                "note",
                "Note",
                if e.note.is_empty() {
                    "No note"
                } else {
                    &e.note
                },
            );
        }
        Page::New => form(w, b, "New expense"),
        Page::Edit(_) => form(w, b, "Edit expense"),
    }
}

/// Validates the form's drafts: (name, cents, category, note), or the error to show.
fn drafts(w: &World) -> Result<(String, u64, String, String), &'static str> {
    let name = w.ui.field("name").trim().to_string();
    if name.is_empty() {
        return Err("Enter a name");
    }
    let cents = match parse_cents(w.ui.field("amount")) {
        Some(c) if c > 0 => c,
        _ => return Err("Enter a valid amount"),
    };
    let category = w.ui.field("category").trim().to_string();
    if category.is_empty() {
        return Err("Choose a category");
    }
    Ok((name, cents, category, w.ui.field("note").trim().to_string()))
}

pub fn handle(e: Ev, w: &mut World) {
    match e {
        Ev::ChooseFilter => {
            let current = match w.ui.top() {
                Route::Expenses(Page::Category(c)) => Some(c.clone()),
                _ => None,
            };
            let mut options = vec![("All expenses".to_string(), ev(Ev::Filter(None)))];
            options.extend(
                EXPENSE_CATEGORIES
                    .iter()
                    .map(|c| (c.to_string(), ev(Ev::Filter(Some(c.to_string()))))),
            );
            let selected = match &current {
                None => Some(0),
                Some(c) => EXPENSE_CATEGORIES
                    .iter()
                    .position(|x| x == c)
                    .map(|i| i + 1),
            };
            w.ui.dialog = Some(Dialog::Choice {
                title: "Show category".into(),
                options,
                selected,
            });
        }
        Ev::Filter(category) => {
            w.ui.dialog = None;
            let on_category = matches!(w.ui.top(), Route::Expenses(Page::Category(_)));
            match category {
                None if on_category => w.ui.pop(),
                None => {}
                Some(c) if on_category => w.ui.replace(route(Page::Category(c))),
                Some(c) => w.ui.push(route(Page::Category(c))),
            }
        }
        Ev::OpenSearch => {
            w.ui.open_form(route(Page::Search), &[("query", String::new())]);
            w.ui.focus = Some("query".into());
        }
        Ev::New => {
            let category = match w.ui.top() {
                Route::Expenses(Page::Category(c)) => c.clone(),
                _ => "Other".to_string(),
            };
            w.ui.open_form(
                route(Page::New),
                &[
                    ("name", String::new()),
                    ("amount", String::new()),
                    ("category", category),
                    ("note", String::new()),
                ],
            );
        }
        Ev::Edit(id) => {
            w.ui.dialog = None;
            let Some(e) = find(w, id).cloned() else {
                return;
            };
            w.ui.open_form(
                route(Page::Edit(id)),
                &[
                    ("name", e.name),
                    ("amount", format_cents(e.amount_cents)),
                    ("category", e.category),
                    ("note", e.note),
                ],
            );
        }
        Ev::ChooseCategory => {
            let current = w.ui.field("category").to_string();
            w.ui.focus = None;
            w.ui.dialog = Some(Dialog::Choice {
                title: "Category".into(),
                options: EXPENSE_CATEGORIES
                    .iter()
                    .map(|c| (c.to_string(), ev(Ev::SetCategory(c.to_string()))))
                    .collect(),
                selected: EXPENSE_CATEGORIES.iter().position(|c| *c == current),
            });
        }
        Ev::SetCategory(c) => {
            w.ui.dialog = None;
            w.ui.fields.insert("category".into(), c);
        }
        Ev::Save => {
            let (name, amount_cents, category, note) = match drafts(w) {
                Ok(d) => d,
                Err(msg) => {
                    w.ui.toast(msg);
                    return;
                }
            };
            match w.ui.top().clone() {
                Route::Expenses(Page::New) => {
                    let id = w.data.fresh_id();
                    w.data.expenses.push(Expense {
                        id,
                        name,
                        amount_cents,
                        category,
                        note,
                    });
                }
                Route::Expenses(Page::Edit(id)) => {
                    if let Some(e) = w.data.expenses.iter_mut().find(|e| e.id == id) {
                        e.name = name;
                        e.amount_cents = amount_cents;
                        e.category = category;
                        e.note = note;
                    }
                }
                _ => return,
            }
            w.ui.pop();
            w.ui.toast("Expense saved");
        }
        Ev::Menu(id) => {
            let Some(e) = find(w, id) else { return };
            w.ui.dialog = Some(Dialog::Choice {
                title: e.name.clone(),
                options: vec![
                    ("Edit".into(), ev(Ev::Edit(id))),
                    ("Delete".into(), ev(Ev::ConfirmDelete(id))),
                ],
                selected: None,
            });
        }
        Ev::ConfirmDelete(id) => {
            let Some(e) = find(w, id) else {
                w.ui.dialog = None;
                return;
            };
            w.ui.dialog = Some(Dialog::Confirm {
                title: "Delete expense?".into(),
                message: format!(
                    "\"{}\" ({}) will be permanently deleted.",
                    e.name,
                    money(e.amount_cents)
                ),
                confirm: "Delete".into(),
                ev: ev(Ev::Delete(id)),
            });
        }
        Ev::Delete(id) => {
            w.ui.dialog = None;
            w.data.expenses.retain(|e| e.id != id);
            if matches!(
                w.ui.top(),
                Route::Expenses(Page::Detail(d) | Page::Edit(d)) if *d == id
            ) {
                w.ui.pop();
            }
            w.ui.toast("Expense deleted");
        }
    }
}
