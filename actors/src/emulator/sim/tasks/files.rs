//! Task templates: files (delete a named file among look-alikes, move a file between folders,
//! delete every file of a type, delete several named files, count a folder's files).

use rand::seq::{IndexedRandom, SliceRandom};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::emulator::sim::apps::App;
use crate::emulator::sim::content::{FILE_EXTS, FILE_STEMS};
use crate::emulator::sim::oracle::{answer, complete, tap, tap_row, PlanStep, Sel};
use crate::emulator::sim::state::{File, PhoneData};
use crate::emulator::sim::tasks::{
    answer_check, in_app, j, on_screen, params, part, SimTask, SubGoal, Template,
};
use crate::task::{StateProbe, TaskKind, Verdict};

pub const TEMPLATES: &[Template] = &[
    Template {
        name: "files.delete",
        family: "files",
        kinds: &[TaskKind::Deletion],
        build: delete,
    },
    Template {
        name: "files.move",
        family: "files",
        kinds: &[TaskKind::Navigation],
        build: move_file,
    },
    Template {
        name: "files.delete_all_ext",
        family: "files",
        kinds: &[TaskKind::Deletion],
        build: delete_all_ext,
    },
    Template {
        name: "files.delete_many",
        family: "files",
        kinds: &[TaskKind::Deletion],
        build: delete_many,
    },
    Template {
        name: "files.count",
        family: "files",
        kinds: &[TaskKind::Retrieval],
        build: count,
    },
];

/// A file's identity and content, as checks compare them.
type Row = (String, String, u32);

fn row(f: &File) -> Row {
    (f.folder.clone(), f.name.clone(), f.size_kb)
}

/// The files not in `skip` (folder, name), sorted.
fn rest(d: &PhoneData, skip: &[(String, String)]) -> Vec<Row> {
    let mut v: Vec<Row> = d
        .files
        .iter()
        .filter(|f| !skip.iter().any(|(fo, n)| f.folder == *fo && f.name == *n))
        .map(row)
        .collect();
    v.sort();
    v
}

fn exists(d: &PhoneData, folder: &str, name: &str) -> bool {
    d.files.iter().any(|f| f.folder == folder && f.name == name)
}

fn find<'a>(d: &'a PhoneData, folder: &str, name: &str) -> Option<&'a File> {
    d.files
        .iter()
        .find(|f| f.folder == folder && f.name == name)
}

/// Adds a file unless the folder already has one by that name; returns whether it did.
fn add_file(rng: &mut ChaCha8Rng, d: &mut PhoneData, folder: &str, name: &str) -> bool {
    if exists(d, folder, name) {
        return false;
    }
    let modified = d.files.iter().map(|f| f.modified).max().unwrap_or(0) + 1;
    d.files.push(File {
        folder: folder.to_string(),
        name: name.to_string(),
        size_kb: rng.random_range(12..12_000),
        modified,
    });
    true
}

fn random_name(rng: &mut ChaCha8Rng, ext: Option<&str>) -> String {
    format!(
        "{}_{}.{}",
        FILE_STEMS.choose(rng).unwrap_or(&"file"),
        rng.random_range(1..100),
        ext.unwrap_or_else(|| FILE_EXTS.choose(rng).unwrap_or(&"txt"))
    )
}

/// A name not yet in `folder`.
fn fresh_name(rng: &mut ChaCha8Rng, d: &PhoneData, folder: &str, ext: Option<&str>) -> String {
    loop {
        let n = random_name(rng, ext);
        if !exists(d, folder, &n) {
            return n;
        }
    }
}

/// Look-alikes of `name` (`report_12.pdf`): another extension, other numbers, a copy, another
/// stem with the same number.
fn look_alikes(rng: &mut ChaCha8Rng, name: &str) -> Vec<String> {
    let (stem_num, ext) = name.rsplit_once('.').unwrap_or((name, "txt"));
    let (stem, num) = stem_num.rsplit_once('_').unwrap_or((stem_num, "1"));
    let n: u32 = num.parse().unwrap_or(1);
    let other_ext = FILE_EXTS
        .iter()
        .filter(|e| **e != ext)
        .copied()
        .collect::<Vec<_>>()
        .choose(rng)
        .copied()
        .unwrap_or("zip");
    let other_stem = FILE_STEMS
        .iter()
        .filter(|s| **s != stem)
        .copied()
        .collect::<Vec<_>>()
        .choose(rng)
        .copied()
        .unwrap_or("scan");
    let mut v = vec![
        format!("{stem}_{n}.{other_ext}"),
        format!("{stem}_{}.{ext}", n + 1),
        format!("{stem}_{n} (1).{ext}"),
        format!("{stem}_{}.{ext}", n * 10 + rng.random_range(0..10)),
        format!("{other_stem}_{n}.{ext}"),
    ];
    v.shuffle(rng);
    v.truncate(rng.random_range(3..=5));
    v
}

/// Fills a folder with random files up to `total`, so that its list scrolls.
fn fill(rng: &mut ChaCha8Rng, d: &mut PhoneData, folder: &str, total: usize, avoid_ext: &str) {
    let mut guard = 0;
    while d.files_in(folder).len() < total && guard < 200 {
        guard += 1;
        let name = random_name(rng, None);
        if !name.ends_with(&format!(".{avoid_ext}")) {
            add_file(rng, d, folder, &name);
        }
    }
}

fn pick_folder(rng: &mut ChaCha8Rng, d: &PhoneData) -> String {
    d.file_folders
        .choose(rng)
        .cloned()
        .unwrap_or_else(|| "Download".into())
}

fn other_folder(rng: &mut ChaCha8Rng, d: &PhoneData, not: &str) -> String {
    let others: Vec<&String> = d.file_folders.iter().filter(|f| *f != not).collect();
    others
        .choose(rng)
        .map(|s| s.to_string())
        .unwrap_or_else(|| "Documents".into())
}

fn folder_key(folder: &str) -> String {
    format!("files/Folder({folder:?})")
}

fn files_open() -> SubGoal {
    SubGoal::new("files_open", "Open the Files app.", |_, a| {
        in_app(a, App::Files)
    })
}

fn folder_open(folder: &str) -> SubGoal {
    let key = folder_key(folder);
    SubGoal::new(
        "folder_open",
        format!("Open the {folder} folder in the Files app."),
        move |_, a| on_screen(a, &key),
    )
}

fn quote_list(names: &[String]) -> String {
    match names.len() {
        0 => String::new(),
        1 => names[0].clone(),
        n => format!("{} and {}", names[..n - 1].join(", "), names[n - 1]),
    }
}

fn delete(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    let folder = pick_folder(rng, data);
    let name = fresh_name(rng, data, &folder, None);
    add_file(rng, data, &folder, &name);
    for n in look_alikes(rng, &name) {
        add_file(rng, data, &folder, &n);
    }
    // The same name elsewhere: only the one in the named folder goes.
    if rng.random_bool(0.5) {
        let other = other_folder(rng, data, &folder);
        add_file(rng, data, &other, &name);
    }
    let total = rng.random_range(10..=18);
    fill(rng, data, &folder, total, "");
    let instruction = format!("In the Files app, delete the file {name} from the {folder} folder.");
    let (fo, na) = (folder.clone(), name.clone());
    let check = move |b: &StateProbe, a: &StateProbe, _: Option<&str>| {
        let skip = [(fo.clone(), na.clone())];
        Verdict::from_parts(vec![
            part("file deleted", !exists(&a.device, &fo, &na)),
            part(
                "other files intact",
                rest(&a.device, &skip) == rest(&b.device, &skip),
            ),
        ])
    };
    let (fo2, na2) = (folder.clone(), name.clone());
    SimTask {
        instruction: instruction.clone(),
        complexity: 2,
        params: params(&[("folder", j(&folder)), ("file", j(&name))]),
        apps: vec![App::Files],
        answer: None,
        check: Box::new(check),
        subgoals: vec![
            files_open(),
            folder_open(&folder),
            SubGoal::new("file_deleted", instruction, move |_, a| {
                !exists(&a.device, &fo2, &na2)
            }),
        ],
        plan: vec![
            PlanStep::Open(App::Files),
            tap_row("folder_row", &folder),
            PlanStep::LongPress(Sel::row("file_row", &name)),
            tap("delete"),
            tap("button1"),
            complete(),
        ],
    }
}

fn move_file(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    let from = pick_folder(rng, data);
    let to = other_folder(rng, data, &from);
    let name = loop {
        let n = fresh_name(rng, data, &from, None);
        if !exists(data, &to, &n) {
            break n;
        }
    };
    add_file(rng, data, &from, &name);
    for n in look_alikes(rng, &name) {
        add_file(rng, data, &from, &n);
    }
    let total = rng.random_range(8..=16);
    fill(rng, data, &from, total, "");
    let size = find(data, &from, &name).map_or(0, |f| f.size_kb);
    let instruction = format!(
        "In the Files app, move the file {name} from the {from} folder to the {to} folder."
    );
    let (f1, t1, n1) = (from.clone(), to.clone(), name.clone());
    let check = move |b: &StateProbe, a: &StateProbe, _: Option<&str>| {
        let skip = [(f1.clone(), n1.clone()), (t1.clone(), n1.clone())];
        Verdict::from_parts(vec![
            part("gone from the source", !exists(&a.device, &f1, &n1)),
            part(
                "in the destination",
                find(&a.device, &t1, &n1).is_some_and(|f| f.size_kb == size),
            ),
            part(
                "other files intact",
                rest(&a.device, &skip) == rest(&b.device, &skip),
            ),
        ])
    };
    let (t2, n2) = (to.clone(), name.clone());
    SimTask {
        instruction: instruction.clone(),
        complexity: 2,
        params: params(&[("file", j(&name)), ("from", j(&from)), ("to", j(&to))]),
        apps: vec![App::Files],
        answer: None,
        check: Box::new(check),
        subgoals: vec![
            files_open(),
            folder_open(&from),
            SubGoal::new("file_moved", instruction, move |_, a| {
                exists(&a.device, &t2, &n2)
            }),
        ],
        plan: vec![
            PlanStep::Open(App::Files),
            tap_row("folder_row", &from),
            PlanStep::LongPress(Sel::row("file_row", &name)),
            tap("move"),
            tap_row("text1", &to),
            complete(),
        ],
    }
}

/// Plan steps that select `names` in a folder list (long-press the first, tap the rest) and
/// delete them.
fn select_and_delete(names: &[String]) -> Vec<PlanStep> {
    let mut plan = Vec::new();
    for (i, n) in names.iter().enumerate() {
        if i == 0 {
            plan.push(PlanStep::LongPress(Sel::row("file_row", n)));
        } else {
            plan.push(tap_row("file_row", n));
        }
    }
    plan.extend([tap("delete"), tap("button1"), complete()]);
    plan
}

/// The sub-goal of having exactly `n` files selected.
fn selected(n: usize, what: String) -> SubGoal {
    let label = format!("{n} selected");
    SubGoal::new("files_selected", what, move |_, a| {
        a.screen_text.contains(&label)
    })
}

fn delete_all_ext(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    let folder = pick_folder(rng, data);
    let ext = *FILE_EXTS.choose(rng).unwrap_or(&"mp3");
    let suffix = format!(".{ext}");
    let has = |d: &PhoneData| {
        d.files
            .iter()
            .filter(|f| f.folder == folder && f.name.ends_with(&suffix))
            .count()
    };
    let want = rng.random_range(2..=5);
    let mut guard = 0;
    while has(data) < want && guard < 100 {
        guard += 1;
        let n = random_name(rng, Some(ext));
        add_file(rng, data, &folder, &n);
    }
    // Look-alikes that are not of the type, and files of the type elsewhere (they stay).
    let stem = FILE_STEMS.choose(rng).unwrap_or(&"notes");
    let other_ext = if ext == "zip" { "txt" } else { "zip" };
    add_file(rng, data, &folder, &format!("{ext}_{stem}.{other_ext}"));
    add_file(rng, data, &folder, &format!("{stem}_{ext}.{other_ext}"));
    let other = other_folder(rng, data, &folder);
    let n = random_name(rng, Some(ext));
    add_file(rng, data, &other, &n);
    let total = rng.random_range(10..=16);
    fill(rng, data, &folder, total, ext);
    let targets: Vec<String> = data
        .files_in(&folder)
        .iter()
        .filter(|f| f.name.ends_with(&suffix))
        .map(|f| f.name.clone())
        .collect();
    let instruction =
        format!("In the Files app, delete all the .{ext} files in the {folder} folder.");
    let skip: Vec<(String, String)> = targets
        .iter()
        .map(|n| (folder.clone(), n.clone()))
        .collect();
    let (fo, sfx) = (folder.clone(), suffix.clone());
    let check = move |b: &StateProbe, a: &StateProbe, _: Option<&str>| {
        Verdict::from_parts(vec![
            part(
                "files deleted",
                !a.device
                    .files
                    .iter()
                    .any(|f| f.folder == fo && f.name.ends_with(&sfx)),
            ),
            part(
                "other files intact",
                rest(&a.device, &skip) == rest(&b.device, &skip),
            ),
        ])
    };
    let (fo2, sfx2) = (folder.clone(), suffix.clone());
    let mut plan = vec![PlanStep::Open(App::Files), tap_row("folder_row", &folder)];
    plan.extend(select_and_delete(&targets));
    SimTask {
        instruction: instruction.clone(),
        complexity: 3,
        params: params(&[("folder", j(&folder)), ("ext", j(ext))]),
        apps: vec![App::Files],
        answer: None,
        check: Box::new(check),
        subgoals: vec![
            files_open(),
            folder_open(&folder),
            selected(
                targets.len(),
                format!("In the Files app, select all the .{ext} files in the {folder} folder."),
            ),
            SubGoal::new("files_deleted", instruction, move |_, a| {
                !a.device
                    .files
                    .iter()
                    .any(|f| f.folder == fo2 && f.name.ends_with(&sfx2))
            }),
        ],
        plan,
    }
}

fn delete_many(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    let folder = pick_folder(rng, data);
    let k = rng.random_range(2..=3);
    let mut targets = Vec::new();
    for _ in 0..k {
        let name = fresh_name(rng, data, &folder, None);
        add_file(rng, data, &folder, &name);
        for n in look_alikes(rng, &name).into_iter().take(2) {
            add_file(rng, data, &folder, &n);
        }
        targets.push(name);
    }
    let total = rng.random_range(10..=16);
    fill(rng, data, &folder, total, "");
    // The list order, which the oracle follows.
    targets.sort_by_key(|n| n.to_lowercase());
    let mut spoken = targets.clone();
    spoken.shuffle(rng);
    let instruction = format!(
        "In the Files app, delete the files {} from the {folder} folder.",
        quote_list(&spoken)
    );
    let skip: Vec<(String, String)> = targets
        .iter()
        .map(|n| (folder.clone(), n.clone()))
        .collect();
    let skip2 = skip.clone();
    let check = move |b: &StateProbe, a: &StateProbe, _: Option<&str>| {
        Verdict::from_parts(vec![
            part(
                "files deleted",
                skip.iter().all(|(f, n)| !exists(&a.device, f, n)),
            ),
            part(
                "other files intact",
                rest(&a.device, &skip) == rest(&b.device, &skip),
            ),
        ])
    };
    let mut plan = vec![PlanStep::Open(App::Files), tap_row("folder_row", &folder)];
    plan.extend(select_and_delete(&targets));
    SimTask {
        instruction: instruction.clone(),
        complexity: k as u32,
        params: params(&[("folder", j(&folder)), ("files", j(&spoken))]),
        apps: vec![App::Files],
        answer: None,
        check: Box::new(check),
        subgoals: vec![
            files_open(),
            folder_open(&folder),
            selected(
                targets.len(),
                format!(
                    "In the Files app, select the files {} in the {folder} folder.",
                    quote_list(&spoken)
                ),
            ),
            SubGoal::new("files_deleted", instruction, move |_, a| {
                skip2.iter().all(|(f, n)| !exists(&a.device, f, n))
            }),
        ],
        plan,
    }
}

fn count(rng: &mut ChaCha8Rng, data: &mut PhoneData) -> SimTask {
    let folder = pick_folder(rng, data);
    let by_ext = rng.random_bool(0.5);
    let ext = *FILE_EXTS.choose(rng).unwrap_or(&"pdf");
    if by_ext {
        let suffix = format!(".{ext}");
        let want = rng.random_range(1..=5);
        let mut guard = 0;
        while data
            .files_in(&folder)
            .iter()
            .filter(|f| f.name.ends_with(&suffix))
            .count()
            < want
            && guard < 100
        {
            guard += 1;
            let n = random_name(rng, Some(ext));
            add_file(rng, data, &folder, &n);
        }
        let other = other_folder(rng, data, &folder);
        let n = random_name(rng, Some(ext));
        add_file(rng, data, &other, &n);
    }
    let total = rng.random_range(6..=18);
    fill(rng, data, &folder, total, if by_ext { ext } else { "" });
    let files = data.files_in(&folder);
    let n = if by_ext {
        files
            .iter()
            .filter(|f| f.name.ends_with(&format!(".{ext}")))
            .count()
    } else {
        files.len()
    };
    let value = n.to_string();
    let instruction = if by_ext {
        format!("How many .{ext} files are in the {folder} folder of the Files app? Answer with a number.")
    } else {
        format!("How many files are in the {folder} folder of the Files app? Answer with a number.")
    };
    SimTask {
        instruction,
        complexity: 2,
        params: params(&[("folder", j(&folder)), ("ext", j(by_ext.then_some(ext)))]),
        apps: vec![App::Files],
        answer: Some(value.clone()),
        check: answer_check(value.clone()),
        subgoals: vec![files_open(), folder_open(&folder)],
        plan: vec![
            PlanStep::Open(App::Files),
            tap_row("folder_row", &folder),
            answer(&value),
        ],
    }
}
