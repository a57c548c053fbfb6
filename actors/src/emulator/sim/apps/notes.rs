//! Notes: a markdown editor in the manner of Markor. Folder tabs ("All" plus the note
//! folders) over a list of notes, newest first, each with its title and first line; a FAB opens
//! an empty editor (Title and Body fields, Save in the app bar); tapping a note opens the editor
//! pre-filled, with Move (a choice of folders) and Delete (confirmed) in its app bar. A search
//! page filters notes as you type.

use crate::emulator::sim::apps::ui::{Item, ScreenBuilder};
use crate::emulator::sim::apps::{Dialog, Ev as AppEv, Route, World};
use crate::emulator::sim::render::Icon;
use crate::emulator::sim::state::{Note, PhoneData};

#[derive(Clone, Debug, PartialEq)]
pub enum Page {
    /// The notes list of a folder (`None`: all notes).
    List(Option<String>),
    /// The editor of a new note, to be saved in this folder (`None`: the first folder).
    New(Option<String>),
    /// The editor of an existing note.
    Edit(u32),
    /// Search across all notes.
    Search,
}

impl Page {
    pub fn root() -> Page {
        Page::List(None)
    }
}

#[derive(Clone, Debug, PartialEq)]
pub enum Ev {
    /// Switch the folder tab.
    Folder(Option<String>),
    /// Open the editor on a new note in this folder.
    New(Option<String>),
    /// Open an existing note in the editor.
    Open(u32),
    /// Save the editor's drafts.
    Save,
    /// Ask to delete a note (a confirmation dialog).
    AskDelete(u32),
    Delete(u32),
    /// Offer the folders a note can move to.
    AskMove(u32),
    MoveTo(u32, String),
}

/// The editor's field ids (the body keeps newlines: its id ends in "body").
pub const TITLE_FIELD: &str = "note_title";
pub const BODY_FIELD: &str = "note_body";
pub const SEARCH_FIELD: &str = "search_query";

fn ev(e: Ev) -> AppEv {
    AppEv::Notes(e)
}

/// A note's first non-empty line (the list's subtitle).
pub fn first_line(body: &str) -> &str {
    body.lines()
        .map(str::trim)
        .find(|l| !l.is_empty())
        .unwrap_or("")
}

fn note_row(b: &mut ScreenBuilder<'_>, n: &Note, show_folder: bool) {
    let line = first_line(&n.body);
    b.item(Item {
        id: "note_row",
        title: if n.title.is_empty() {
            "Untitled"
        } else {
            &n.title
        },
        subtitle: Some(if line.is_empty() { "Empty note" } else { line }),
        icon: Some(Icon::Note),
        trailing: show_folder.then_some(n.folder.as_str()),
        on_click: Some(ev(Ev::Open(n.id))),
        ..Item::default()
    });
}

/// The bottom bar's id for a folder.
pub fn tab_id(folder: &str) -> String {
    format!("tab_{}", folder.to_lowercase())
}

fn folder_icon(folder: &str) -> Icon {
    match folder {
        "Personal" => Icon::Person,
        "Work" => Icon::Wallet,
        "Ideas" => Icon::Star,
        _ => Icon::Folder,
    }
}

fn folder_of(data: &PhoneData, folder: &Option<String>) -> String {
    folder
        .clone()
        .or_else(|| data.note_folders.first().cloned())
        .unwrap_or_else(|| "Notes".into())
}

pub fn build(page: &Page, w: &World, b: &mut ScreenBuilder<'_>) {
    let d = &w.data;
    let focus = w.ui.focus.as_deref();
    match page {
        Page::List(folder) => {
            b.app_bar(
                folder.as_deref().unwrap_or("Notes"),
                false,
                &[(
                    Icon::Search,
                    "Search notes",
                    "search",
                    AppEv::Push(Route::Notes(Page::Search)),
                )],
            );
            // Folder navigation at the bottom ("All" plus the folders), as Markor's bar.
            let mut tabs: Vec<(Option<Icon>, &str, String, bool, AppEv)> = vec![(
                Some(Icon::Note),
                "All",
                "tab_all".to_string(),
                folder.is_none(),
                ev(Ev::Folder(None)),
            )];
            for f in &d.note_folders {
                tabs.push((
                    Some(folder_icon(f)),
                    f.as_str(),
                    tab_id(f),
                    folder.as_deref() == Some(f.as_str()),
                    ev(Ev::Folder(Some(f.clone()))),
                ));
            }
            let tabs: Vec<(Option<Icon>, &str, &str, bool, AppEv)> = tabs
                .iter()
                .map(|(i, l, id, s, e)| (*i, *l, id.as_str(), *s, e.clone()))
                .collect();
            b.bottom_bar(&tabs);
            let notes = d.notes_in(folder.as_deref());
            if notes.is_empty() {
                b.empty(match folder {
                    Some(_) => "No notes in this folder",
                    None => "No notes yet",
                });
            }
            for n in notes {
                note_row(b, n, folder.is_none());
            }
            b.fab(Icon::Plus, "New note", "add", ev(Ev::New(folder.clone())));
        }
        Page::New(_) | Page::Edit(_) => {
            let existing = match page {
                Page::Edit(id) => d.notes.iter().find(|n| n.id == *id),
                _ => None,
            };
            let mut actions = Vec::new();
            if let Some(n) = existing {
                actions.push((Icon::Folder, "Move", "move", ev(Ev::AskMove(n.id))));
                actions.push((Icon::Trash, "Delete", "delete", ev(Ev::AskDelete(n.id))));
            }
            actions.push((Icon::Check, "Save", "save", ev(Ev::Save)));
            let title = if existing.is_some() {
                "Edit note"
            } else {
                "New note"
            };
            b.app_bar(title, true, &actions);
            let folder = match (page, existing) {
                (_, Some(n)) => n.folder.clone(),
                (Page::New(f), None) => folder_of(d, f),
                _ => String::new(),
            };
            b.detail("folder", "Folder", &folder);
            b.field(
                TITLE_FIELD,
                "Title",
                w.ui.field(TITLE_FIELD),
                focus == Some(TITLE_FIELD),
            );
            b.field(
                BODY_FIELD,
                "Body",
                w.ui.field(BODY_FIELD),
                focus == Some(BODY_FIELD),
            );
            let body = w.ui.field(BODY_FIELD);
            if !body.trim().is_empty() {
                b.section("Preview");
                b.paragraph("preview", body, 44.0, false);
            }
        }
        Page::Search => {
            b.app_bar("Search notes", true, &[]);
            let q = w.ui.field(SEARCH_FIELD).trim().to_lowercase();
            b.field(
                SEARCH_FIELD,
                "Search notes",
                w.ui.field(SEARCH_FIELD),
                focus == Some(SEARCH_FIELD),
            );
            if q.is_empty() {
                return;
            }
            let hits: Vec<&Note> = d
                .notes_in(None)
                .into_iter()
                .filter(|n| {
                    n.title.to_lowercase().contains(&q) || n.body.to_lowercase().contains(&q)
                })
                .collect();
            if hits.is_empty() {
                b.empty("No matching notes");
            }
            for n in hits {
                note_row(b, n, true);
            }
        }
    }
}

pub fn handle(e: Ev, w: &mut World) {
    match e {
        Ev::Folder(f) => w.ui.replace(Route::Notes(Page::List(f))),
        Ev::New(f) => w.ui.open_form(
            Route::Notes(Page::New(f)),
            &[(TITLE_FIELD, String::new()), (BODY_FIELD, String::new())],
        ),
        Ev::Open(id) => {
            let Some(n) = w.data.notes.iter().find(|n| n.id == id) else {
                return;
            };
            let fields = [(TITLE_FIELD, n.title.clone()), (BODY_FIELD, n.body.clone())];
            w.ui.open_form(Route::Notes(Page::Edit(id)), &fields);
        }
        Ev::Save => save(w),
        Ev::AskDelete(id) => {
            let Some(n) = w.data.notes.iter().find(|n| n.id == id) else {
                return;
            };
            w.ui.dialog = Some(Dialog::Confirm {
                title: "Delete note?".into(),
                message: format!("\"{}\" will be deleted permanently.", n.title),
                confirm: "Delete".into(),
                ev: ev(Ev::Delete(id)),
            });
        }
        Ev::Delete(id) => {
            w.ui.dialog = None;
            w.data.notes.retain(|n| n.id != id);
            if matches!(w.ui.top(), Route::Notes(Page::Edit(i)) if *i == id) {
                w.ui.pop();
            }
            w.ui.toast("Note deleted");
        }
        Ev::AskMove(id) => {
            let Some(n) = w.data.notes.iter().find(|n| n.id == id) else {
                return;
            };
            let selected = w.data.note_folders.iter().position(|f| *f == n.folder);
            w.ui.dialog = Some(Dialog::Choice {
                title: "Move to folder".into(),
                options: w
                    .data
                    .note_folders
                    .iter()
                    .map(|f| (f.clone(), ev(Ev::MoveTo(id, f.clone()))))
                    .collect(),
                selected,
            });
        }
        Ev::MoveTo(id, folder) => {
            w.ui.dialog = None;
            if let Some(n) = w.data.notes.iter_mut().find(|n| n.id == id) {
                if n.folder != folder {
                    n.folder = folder.clone();
                    w.ui.toast(&format!("Moved to {folder}"));
                }
            }
        }
    }
}

fn save(w: &mut World) {
    let title = w.ui.field(TITLE_FIELD).trim().to_string();
    let body = w.ui.field(BODY_FIELD).to_string();
    let page = match w.ui.top() {
        Route::Notes(p) => p.clone(),
        _ => return,
    };
    if title.is_empty() {
        if body.trim().is_empty() && matches!(page, Page::New(_)) {
            // Nothing typed: leave without creating a note.
            w.ui.pop();
        } else {
            w.ui.toast("Enter a title");
        }
        return;
    }
    match page {
        Page::New(f) => {
            let folder = folder_of(&w.data, &f);
            let id = w.data.fresh_id();
            let created = w.data.newest_note_created() + 1;
            w.data.notes.push(Note {
                id,
                folder,
                title,
                body,
                created,
            });
        }
        Page::Edit(id) => {
            let Some(n) = w.data.notes.iter_mut().find(|n| n.id == id) else {
                return;
            };
            n.title = title;
            n.body = body;
        }
        _ => return,
    }
    w.ui.pop();
    w.ui.toast("Saved");
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::emulator::sim::apps::{App, Ev as AppEv};
    use crate::emulator::sim::{tasks, SimConfig, SimWorld};

    fn world() -> World {
        let t = tasks::find("notes.edit").expect("template");
        let (mut w, _) =
            SimWorld::build_world(&SimConfig::default(), &tasks::instance(t, 1, 0)).expect("world");
        w.launch(App::Notes);
        w
    }

    #[test]
    fn create_edit_move_delete() {
        let mut w = world();
        let n0 = w.data.notes.len();
        w.handle(AppEv::Notes(Ev::Folder(Some("Work".into()))));
        w.handle(AppEv::Notes(Ev::New(Some("Work".into()))));
        // An untitled note is not saved.
        w.handle(AppEv::Focus(BODY_FIELD.into()));
        w.type_text("line one\nline two");
        w.handle(AppEv::Notes(Ev::Save));
        assert_eq!(w.data.notes.len(), n0);
        w.handle(AppEv::Focus(TITLE_FIELD.into()));
        w.type_text("Shopping\n");
        w.handle(AppEv::Notes(Ev::Save));
        assert_eq!(w.data.notes.len(), n0 + 1);
        let newest = w.data.notes_in(None)[0].clone();
        assert_eq!(
            (
                newest.title.as_str(),
                newest.body.as_str(),
                newest.folder.as_str()
            ),
            ("Shopping", "line one\nline two", "Work")
        );
        assert_eq!(w.ui.top(), &Route::Notes(Page::List(Some("Work".into()))));
        // Edit it.
        w.handle(AppEv::Notes(Ev::Open(newest.id)));
        assert_eq!(w.ui.field(BODY_FIELD), "line one\nline two");
        w.handle(AppEv::Focus(BODY_FIELD.into()));
        w.type_text(" and more");
        w.handle(AppEv::Notes(Ev::Save));
        let n = w.data.notes.iter().find(|n| n.id == newest.id).cloned();
        assert_eq!(
            n.map(|n| n.body),
            Some("line one\nline two and more".into())
        );
        // Move, then delete.
        w.handle(AppEv::Notes(Ev::Open(newest.id)));
        w.handle(AppEv::Notes(Ev::AskMove(newest.id)));
        assert!(matches!(w.ui.dialog, Some(Dialog::Choice { .. })));
        w.handle(AppEv::Notes(Ev::MoveTo(newest.id, "Ideas".into())));
        assert_eq!(
            w.data
                .notes
                .iter()
                .find(|n| n.id == newest.id)
                .map(|n| n.folder.as_str()),
            Some("Ideas")
        );
        w.handle(AppEv::Notes(Ev::AskDelete(newest.id)));
        let Some(Dialog::Confirm { ev, .. }) = w.ui.dialog.clone() else {
            panic!("a confirmation");
        };
        w.handle(ev);
        assert_eq!(w.data.notes.len(), n0);
        assert!(matches!(w.ui.top(), Route::Notes(Page::List(_))));
    }
}
