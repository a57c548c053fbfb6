//! Files: a file manager in the manner of Android's DocumentsUI. The root lists the storage's
//! folders with their item counts; a folder lists its files by name with their sizes. A long
//! press starts selection mode (selected rows are highlighted, the app bar shows "N selected"
//! with Move-to and Delete; tapping rows toggles them, Back leaves the mode). Tapping a file
//! outside selection mode opens its details, with Move-to and Delete too. Deleting asks for
//! confirmation; moving offers a choice of folders.

use crate::emulator::sim::apps::ui::{Item, ScreenBuilder};
use crate::emulator::sim::apps::{Dialog, Ev as AppEv, Route, World};
use crate::emulator::sim::render::Icon;

#[derive(Clone, Debug, PartialEq)]
pub enum Page {
    /// The storage root: its folders.
    Root,
    /// A folder's files.
    Folder(String),
    /// One file's details (folder, name).
    Info(String, String),
}

impl Page {
    pub fn root() -> Page {
        Page::Root
    }
}

#[derive(Clone, Debug, PartialEq)]
pub enum Ev {
    /// Tap a file row: toggles it in selection mode, else opens its details.
    Tap(String),
    /// Long-press a file row: starts selection mode (or toggles the row).
    Select(String),
    SelectAll,
    /// Ask to delete these files of the current folder.
    AskDelete(Vec<String>),
    Delete(Vec<String>),
    /// Offer the folders these files can move to.
    AskMove(Vec<String>),
    MoveTo(Vec<String>, String),
}

fn ev(e: Ev) -> AppEv {
    AppEv::Files(e)
}

/// `940 kB`, `2.4 MB`.
pub fn size_label(kb: u32) -> String {
    if kb < 1024 {
        format!("{kb} kB")
    } else {
        format!("{:.1} MB", f64::from(kb) / 1024.0)
    }
}

/// `1 item`, `7 items`.
pub fn count_label(n: usize) -> String {
    if n == 1 {
        "1 item".into()
    } else {
        format!("{n} items")
    }
}

fn icon_for(name: &str) -> Icon {
    match name
        .rsplit_once('.')
        .map(|(_, e)| e.to_lowercase())
        .as_deref()
    {
        Some("jpg" | "jpeg" | "png") => Icon::Star,
        Some("mp3") => Icon::Bell,
        _ => Icon::File,
    }
}

fn kind_label(name: &str) -> String {
    match name.rsplit_once('.') {
        Some((_, e)) => format!("{} file", e.to_uppercase()),
        None => "File".into(),
    }
}

/// The folder the current screen shows.
fn current_folder(w: &World) -> Option<String> {
    match w.ui.top() {
        Route::Files(Page::Folder(f)) | Route::Files(Page::Info(f, _)) => Some(f.clone()),
        _ => None,
    }
}

pub fn build(page: &Page, w: &World, b: &mut ScreenBuilder<'_>) {
    let d = &w.data;
    match page {
        Page::Root => {
            b.app_bar("Internal storage", false, &[]);
            b.section("Folders");
            for f in &d.file_folders {
                let n = d.files_in(f).len();
                b.item(Item {
                    id: "folder_row",
                    title: f,
                    subtitle: Some(&count_label(n)),
                    icon: Some(Icon::Folder),
                    on_click: Some(AppEv::Push(Route::Files(Page::Folder(f.clone())))),
                    ..Item::default()
                });
            }
        }
        Page::Folder(folder) => {
            let files = d.files_in(folder);
            let sel = &w.ui.selection;
            if sel.is_empty() {
                b.app_bar(folder, true, &[]);
            } else {
                b.app_bar(
                    &format!("{} selected", sel.len()),
                    true,
                    &[
                        (Icon::Grid, "Select all", "select_all", ev(Ev::SelectAll)),
                        (
                            Icon::Folder,
                            "Move to",
                            "move",
                            ev(Ev::AskMove(sel.clone())),
                        ),
                        (
                            Icon::Trash,
                            "Delete",
                            "delete",
                            ev(Ev::AskDelete(sel.clone())),
                        ),
                    ],
                );
            }
            if files.is_empty() {
                b.empty("No items");
            }
            for f in files {
                let size = size_label(f.size_kb);
                b.item(Item {
                    id: "file_row",
                    title: &f.name,
                    subtitle: Some(&size),
                    icon: Some(icon_for(&f.name)),
                    on_click: Some(ev(Ev::Tap(f.name.clone()))),
                    on_long_press: Some(ev(Ev::Select(f.name.clone()))),
                    selected: sel.contains(&f.name),
                    ..Item::default()
                });
            }
        }
        Page::Info(folder, name) => {
            let names = vec![name.clone()];
            b.app_bar(
                name,
                true,
                &[
                    (
                        Icon::Folder,
                        "Move to",
                        "move",
                        ev(Ev::AskMove(names.clone())),
                    ),
                    (Icon::Trash, "Delete", "delete", ev(Ev::AskDelete(names))),
                ],
            );
            match d
                .files
                .iter()
                .find(|f| f.folder == *folder && f.name == *name)
            {
                Some(f) => {
                    b.detail("file_name", "Name", &f.name);
                    b.detail("file_type", "Type", &kind_label(&f.name));
                    b.detail("file_size", "Size", &size_label(f.size_kb));
                    b.detail(
                        "file_location",
                        "Location",
                        &format!("Internal storage > {}", f.folder),
                    );
                }
                None => b.empty("This file no longer exists"),
            }
        }
    }
}

fn toggle(w: &mut World, name: String) {
    match w.ui.selection.iter().position(|s| *s == name) {
        Some(i) => {
            w.ui.selection.remove(i);
        }
        None => w.ui.selection.push(name),
    }
}

pub fn handle(e: Ev, w: &mut World) {
    match e {
        Ev::Tap(name) => {
            if w.ui.selection.is_empty() {
                if let Some(folder) = current_folder(w) {
                    w.ui.push(Route::Files(Page::Info(folder, name)));
                }
            } else {
                toggle(w, name);
            }
        }
        Ev::Select(name) => toggle(w, name),
        Ev::SelectAll => {
            if let Some(folder) = current_folder(w) {
                w.ui.selection = w
                    .data
                    .files_in(&folder)
                    .iter()
                    .map(|f| f.name.clone())
                    .collect();
            }
        }
        Ev::AskDelete(names) => {
            if names.is_empty() {
                return;
            }
            let (title, message) = if names.len() == 1 {
                (
                    "Delete file?".to_string(),
                    format!("\"{}\" will be deleted permanently.", names[0]),
                )
            } else {
                (
                    format!("Delete {} items?", names.len()),
                    "These files will be deleted permanently.".to_string(),
                )
            };
            w.ui.dialog = Some(Dialog::Confirm {
                title,
                message,
                confirm: "Delete".into(),
                ev: ev(Ev::Delete(names)),
            });
        }
        Ev::Delete(names) => {
            w.ui.dialog = None;
            let Some(folder) = current_folder(w) else {
                return;
            };
            let before = w.data.files.len();
            w.data
                .files
                .retain(|f| !(f.folder == folder && names.contains(&f.name)));
            let n = before - w.data.files.len();
            w.ui.selection.clear();
            if matches!(w.ui.top(), Route::Files(Page::Info(..))) {
                w.ui.pop();
            }
            w.ui.toast(&if n == 1 {
                "File deleted".to_string()
            } else {
                format!("{n} files deleted")
            });
        }
        Ev::AskMove(names) => {
            let Some(folder) = current_folder(w) else {
                return;
            };
            if names.is_empty() {
                return;
            }
            let options = w
                .data
                .file_folders
                .iter()
                .filter(|f| **f != folder)
                .map(|f| (f.clone(), ev(Ev::MoveTo(names.clone(), f.clone()))))
                .collect();
            w.ui.dialog = Some(Dialog::Choice {
                title: "Move to".into(),
                options,
                selected: None,
            });
        }
        Ev::MoveTo(names, target) => {
            w.ui.dialog = None;
            let Some(folder) = current_folder(w) else {
                return;
            };
            let taken: Vec<String> = w
                .data
                .files_in(&target)
                .iter()
                .map(|f| f.name.clone())
                .collect();
            let mut moved = 0;
            let mut skipped = 0;
            for f in w.data.files.iter_mut() {
                if f.folder == folder && names.contains(&f.name) {
                    if taken.contains(&f.name) {
                        skipped += 1;
                    } else {
                        f.folder = target.clone();
                        moved += 1;
                    }
                }
            }
            w.ui.selection.clear();
            if matches!(w.ui.top(), Route::Files(Page::Info(..))) {
                w.ui.pop();
            }
            let msg = match (moved, skipped) {
                (_, 0) if moved == 1 => format!("Moved to {target}"),
                (_, 0) => format!("Moved {moved} items to {target}"),
                _ => format!("{skipped} items already exist in {target}"),
            };
            w.ui.toast(&msg);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::emulator::sim::apps::{App, Ev as AppEv};
    use crate::emulator::sim::{tasks, SimConfig, SimWorld};

    fn world() -> World {
        let t = tasks::find("files.delete").expect("template");
        let (w, _) =
            SimWorld::build_world(&SimConfig::default(), &tasks::instance(t, 1, 0)).expect("world");
        w
    }

    #[test]
    fn selection_delete_and_move() {
        let mut w = world();
        w.data.permissions.insert(App::Files.package().into(), true);
        w.launch(App::Files);
        let folder = w.data.file_folders[0].clone();
        w.handle(AppEv::Push(Route::Files(Page::Folder(folder.clone()))));
        let names: Vec<String> = w
            .data
            .files_in(&folder)
            .iter()
            .map(|f| f.name.clone())
            .collect();
        assert!(names.len() >= 3);
        // A tap outside selection mode opens the details; Back returns.
        w.handle(AppEv::Files(Ev::Tap(names[0].clone())));
        assert!(matches!(w.ui.top(), Route::Files(Page::Info(..))));
        w.back();
        // Long-press starts selection; taps toggle.
        w.handle(AppEv::Files(Ev::Select(names[0].clone())));
        w.handle(AppEv::Files(Ev::Tap(names[1].clone())));
        w.handle(AppEv::Files(Ev::Tap(names[2].clone())));
        w.handle(AppEv::Files(Ev::Tap(names[2].clone())));
        assert_eq!(w.ui.selection, vec![names[0].clone(), names[1].clone()]);
        w.handle(AppEv::Files(Ev::AskDelete(w.ui.selection.clone())));
        let Some(Dialog::Confirm { ev, .. }) = w.ui.dialog.clone() else {
            panic!("a confirmation");
        };
        w.handle(ev);
        assert!(w.ui.selection.is_empty());
        assert_eq!(w.data.files_in(&folder).len(), names.len() - 2);
        // Move the next one to another folder.
        let to = w.data.file_folders[1].clone();
        w.handle(AppEv::Files(Ev::Select(names[2].clone())));
        w.handle(AppEv::Files(Ev::MoveTo(vec![names[2].clone()], to.clone())));
        assert!(w.data.files_in(&to).iter().any(|f| f.name == names[2]));
        assert_eq!(w.data.files_in(&folder).len(), names.len() - 3);
        // Back leaves selection mode before leaving the folder.
        w.handle(AppEv::Files(Ev::Select(
            names[3.min(names.len() - 1)].clone(),
        )));
        w.back();
        assert!(w.ui.selection.is_empty());
        assert!(matches!(w.ui.top(), Route::Files(Page::Folder(_))));
    }

    #[test]
    fn labels() {
        assert_eq!(size_label(940), "940 kB");
        assert_eq!(size_label(2458), "2.4 MB");
        assert_eq!(count_label(1), "1 item");
        assert_eq!(count_label(7), "7 items");
    }
}
