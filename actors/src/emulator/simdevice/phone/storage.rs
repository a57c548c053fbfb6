//! The simulated phone's file system, as adb's sync service and the shell see it.
//!
//! Shared storage (`/sdcard`, also reached as `/storage/emulated/0` and
//! `/storage/self/primary`) is SimWorld's: its folders are the Files app's folders, and a file
//! in one of them exists exactly when the Files app lists it. A file pushed there (or written
//! by `uiautomator dump`, `screencap`, `> FILE`) is added to SimWorld's data, so the Files app
//! and a task's success check see it; a file the Files app deletes is gone for adb too. Files
//! SimWorld made up carry no bytes: they read back as zeros of their listed size. Other files
//! (directly under `/sdcard`, deeper than a folder, or under `/data/local/tmp`) live in
//! [`Storage`] alone.
//!
//! Limits as a phone has them for the `shell` user: only `/sdcard` and `/data/local/tmp` are
//! writable; the rest of the tree is read-only (`/`, `/system`, `/vendor`: EROFS) or not the
//! shell user's (`/data`, `/dev`, …: EACCES), and `/data` cannot be listed. Paths are resolved
//! lexically (`.`, `..`, repeated `/`) before any check, so no client path reaches outside the
//! simulated tree, and nothing here touches the host's file system.

use std::collections::{BTreeMap, BTreeSet};

use crate::emulator::adb::probe::{self, STORAGE};
use crate::emulator::sim::state::{File, PhoneData, NOW_HOUR, NOW_MINUTE, TODAY};

/// The largest file the simulated storage accepts (a phone's free space, and a bound on what a
/// client can make this process hold).
pub const MAX_FILE_BYTES: usize = 256 * 1024 * 1024;

pub const S_IFDIR: u32 = 0o040_000;
pub const S_IFREG: u32 = 0o100_000;

/// The errors the phone's file system gives, as Linux numbers them.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Errno {
    NoEnt,
    Acces,
    NotDir,
    IsDir,
    NoSpc,
    Rofs,
}

impl Errno {
    pub fn code(self) -> u32 {
        match self {
            Errno::NoEnt => 2,
            Errno::Acces => 13,
            Errno::NotDir => 20,
            Errno::IsDir => 21,
            Errno::NoSpc => 28,
            Errno::Rofs => 30,
        }
    }

    /// `strerror`'s text (bionic's, which is glibc's for these).
    pub fn message(self) -> &'static str {
        match self {
            Errno::NoEnt => "No such file or directory",
            Errno::Acces => "Permission denied",
            Errno::NotDir => "Not a directory",
            Errno::IsDir => "Is a directory",
            Errno::NoSpc => "No space left on device",
            Errno::Rofs => "Read-only file system",
        }
    }
}

impl std::fmt::Display for Errno {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.message())
    }
}

/// What `stat` says of a path.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Stat {
    /// `st_mode`: type and permission bits.
    pub mode: u32,
    pub size: u64,
    /// Seconds since 1970.
    pub mtime: i64,
    pub uid: u32,
    pub gid: u32,
}

impl Stat {
    pub fn is_dir(&self) -> bool {
        self.mode & S_IFDIR != 0
    }
}

/// File contents written to the device.
#[derive(Clone, Debug, Default)]
pub struct Storage {
    files: BTreeMap<String, Stored>,
}

#[derive(Clone, Debug)]
struct Stored {
    data: Vec<u8>,
    /// Permission bits.
    mode: u32,
    mtime: i64,
}

/// Directories every phone has, with their modes and whether the shell user may list them.
const FIXED_DIRS: &[(&str, u32, bool)] = &[
    ("/", 0o755, true),
    ("/data", 0o771, false),
    ("/data/local", 0o751, false),
    ("/data/local/tmp", 0o771, true),
    ("/dev", 0o755, true),
    ("/proc", 0o555, true),
    ("/sdcard", 0o770, true),
    ("/storage", 0o755, true),
    ("/storage/emulated", 0o711, false),
    ("/system", 0o755, true),
    ("/system/bin", 0o755, true),
    ("/vendor", 0o755, true),
];

const TMP: &str = "/data/local/tmp";
/// Owners as Android gives them: shell (2000) in /data/local/tmp, root:everybody (9997) on
/// shared storage, root elsewhere.
const SHELL_UID: u32 = 2000;
const EVERYBODY_GID: u32 = 9997;

/// The absolute path `path` names, with `.`, `..` and repeated slashes resolved (`..` at the
/// root stays at the root, as the kernel resolves it) and shared storage's aliases mapped to
/// `/sdcard`. A relative path is relative to `/`, adbd's working directory.
pub fn normalize(path: &str) -> String {
    let mut parts: Vec<&str> = Vec::new();
    for p in path.split('/') {
        match p {
            "" | "." => {}
            ".." => {
                parts.pop();
            }
            p => parts.push(p),
        }
    }
    let joined = format!("/{}", parts.join("/"));
    for alias in [
        "/storage/emulated/0",
        "/storage/self/primary",
        "/mnt/sdcard",
    ] {
        if let Some(rest) = joined.strip_prefix(alias) {
            if rest.is_empty() || rest.starts_with('/') {
                return format!("{STORAGE}{rest}");
            }
        }
    }
    joined
}

fn parent(path: &str) -> &str {
    match path.rfind('/') {
        Some(0) | None => "/",
        Some(i) => &path[..i],
    }
}

fn is_inside(path: &str, dir: &str) -> bool {
    path.strip_prefix(dir).is_some_and(|r| r.starts_with('/'))
}

/// Whether the shell user may create or remove `path` (already normalised), and if not, why.
fn writable(path: &str) -> Result<(), Errno> {
    if is_inside(path, STORAGE) || is_inside(path, TMP) {
        return Ok(());
    }
    let read_only = parent(path) == "/"
        || ["/system", "/vendor"]
            .iter()
            .any(|d| path == *d || is_inside(path, d));
    Err(if read_only { Errno::Rofs } else { Errno::Acces })
}

/// `(folder, name)` when `path` is a file directly in one of shared storage's folders, where
/// SimWorld's data decides what exists.
fn managed(path: &str) -> Option<(&str, &str)> {
    let rest = path.strip_prefix(STORAGE)?.strip_prefix('/')?;
    let (folder, name) = rest.split_once('/')?;
    (!name.contains('/')).then_some((folder, name))
}

/// Seconds since 1970 for SimWorld's minutes after [`probe::EPOCH_DAY`].
pub fn unix_of_minutes(minutes: u32) -> i64 {
    probe::EPOCH_DAY * 86_400 + i64::from(minutes) * 60
}

/// SimWorld's minutes for a Unix time (times before its epoch day are its first minute).
pub fn minutes_of_unix(t: i64) -> u32 {
    u32::try_from((t - probe::EPOCH_DAY * 86_400).max(0) / 60).unwrap_or(u32::MAX)
}

/// The device's clock (SimWorld's frozen date and time), for files the shell writes.
pub fn device_now() -> i64 {
    unix_of_minutes(probe::minutes_at(TODAY, NOW_HOUR, NOW_MINUTE))
}

/// Every file and directory that exists, at one moment.
struct Tree {
    files: BTreeMap<String, Stat>,
    dirs: BTreeMap<String, Stat>,
}

fn dir_stat(path: &str, mode: u32) -> Stat {
    let (uid, gid) = if path == TMP || is_inside(path, TMP) {
        (SHELL_UID, SHELL_UID)
    } else if path == STORAGE || is_inside(path, STORAGE) {
        (0, EVERYBODY_GID)
    } else {
        (0, 0)
    };
    Stat {
        mode: S_IFDIR | mode,
        size: 3452,
        mtime: unix_of_minutes(0),
        uid,
        gid,
    }
}

impl Tree {
    fn build(storage: &Storage, data: Option<&PhoneData>) -> Tree {
        let mut files = BTreeMap::new();
        let mut dirs: BTreeMap<String, Stat> = FIXED_DIRS
            .iter()
            .map(|(p, mode, _)| (p.to_string(), dir_stat(p, *mode)))
            .collect();
        let sim_files: &[File] = data.map(|d| d.files.as_slice()).unwrap_or_default();
        for f in sim_files {
            let path = format!("{STORAGE}/{}/{}", f.folder, f.name);
            // Bytes written here, while SimWorld's record is the one written with them.
            let stored = storage
                .files
                .get(&path)
                .filter(|s| minutes_of_unix(s.mtime) == f.modified);
            let stat = Stat {
                mode: S_IFREG | 0o660,
                size: stored.map_or(u64::from(f.size_kb) * 1024, |s| s.data.len() as u64),
                mtime: stored.map_or(unix_of_minutes(f.modified), |s| s.mtime),
                uid: 0,
                gid: EVERYBODY_GID,
            };
            files.insert(path, stat);
        }
        for (path, s) in &storage.files {
            if managed(path).is_some() {
                continue; // present only while SimWorld lists it (above)
            }
            let owner = if is_inside(path, TMP) {
                (SHELL_UID, SHELL_UID)
            } else {
                (0, EVERYBODY_GID)
            };
            let stat = Stat {
                mode: S_IFREG | s.mode,
                size: s.data.len() as u64,
                mtime: s.mtime,
                uid: owner.0,
                gid: owner.1,
            };
            files.insert(path.clone(), stat);
        }
        let folders: &[String] = data.map(|d| d.file_folders.as_slice()).unwrap_or_default();
        let mut implied: BTreeSet<String> =
            folders.iter().map(|f| format!("{STORAGE}/{f}")).collect();
        for path in files.keys() {
            let mut p = parent(path);
            while p != "/" && implied.insert(p.to_string()) {
                p = parent(p);
            }
        }
        for d in implied {
            let mode = if is_inside(&d, TMP) { 0o775 } else { 0o770 };
            let stat = dir_stat(&d, mode);
            dirs.entry(d).or_insert(stat);
        }
        Tree { files, dirs }
    }

    fn stat(&self, path: &str) -> Result<Stat, Errno> {
        if let Some(s) = self.files.get(path).or_else(|| self.dirs.get(path)) {
            return Ok(*s);
        }
        // A missing path below a file is ENOTDIR, as the kernel walks it.
        let mut p = parent(path);
        loop {
            if self.files.contains_key(p) {
                return Err(Errno::NotDir);
            }
            if p == "/" {
                return Err(Errno::NoEnt);
            }
            p = parent(p);
        }
    }

    fn children(&self, dir: &str) -> Vec<(String, Stat)> {
        let prefix = if dir == "/" {
            "/".to_string()
        } else {
            format!("{dir}/")
        };
        self.dirs
            .iter()
            .chain(&self.files)
            .filter_map(|(p, s)| {
                let name = p.strip_prefix(&prefix)?;
                (!name.is_empty() && !name.contains('/')).then(|| (name.to_string(), *s))
            })
            .collect()
    }
}

/// The phone's file system: SimWorld's shared storage over [`Storage`].
pub struct Fs<'a> {
    pub storage: &'a mut Storage,
    pub data: Option<&'a mut PhoneData>,
}

/// How a write treats missing parent directories.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Parents {
    /// adbd's push: created (`fixed_push_mkdir`).
    Create,
    /// The shell's `> FILE`: ENOENT.
    MustExist,
}

impl Fs<'_> {
    fn tree(&self) -> Tree {
        Tree::build(self.storage, self.data.as_deref())
    }

    /// `stat` of a path (normalised here).
    pub fn stat(&self, path: &str) -> Result<Stat, Errno> {
        self.tree().stat(&normalize(path))
    }

    /// A directory's entries, with `.` and `..` as readdir gives them; a directory the shell
    /// user may not open is an `EACCES`.
    pub fn list(&self, path: &str) -> Result<Vec<(String, Stat)>, Errno> {
        let path = normalize(path);
        let tree = self.tree();
        let st = tree.stat(&path)?;
        if !st.is_dir() {
            return Err(Errno::NotDir);
        }
        if FIXED_DIRS.iter().any(|(p, _, list)| *p == path && !list) {
            return Err(Errno::Acces);
        }
        let up = tree.stat(parent(&path)).unwrap_or(st);
        let mut out = vec![(".".to_string(), st), ("..".to_string(), up)];
        out.extend(tree.children(&path));
        Ok(out)
    }

    /// A file's bytes.
    pub fn read(&self, path: &str) -> Result<Vec<u8>, Errno> {
        let path = normalize(path);
        if path == "/data" || (is_inside(&path, "/data") && !is_inside(&path, TMP)) {
            // Other users' files: not even their existence is the shell's to know.
            if self.tree().stat(&path).is_err() {
                return Err(Errno::Acces);
            }
        }
        let st = self.tree().stat(&path)?;
        if st.is_dir() {
            return Err(Errno::IsDir);
        }
        Ok(match self.storage.files.get(&path) {
            Some(s) if s.data.len() as u64 == st.size && s.mtime == st.mtime => s.data.clone(),
            _ => vec![0; st.size as usize],
        })
    }

    /// Whether `path` could be created (or replaced) by the shell user.
    pub fn check_writable(&self, path: &str, parents: Parents) -> Result<(), Errno> {
        let path = normalize(path);
        writable(&path)?;
        let tree = self.tree();
        match tree.stat(&path) {
            Ok(st) if st.is_dir() => Err(Errno::IsDir),
            Ok(_) => Ok(()),
            Err(Errno::NoEnt) => match tree.stat(parent(&path)) {
                Ok(p) if p.is_dir() => Ok(()),
                Ok(_) => Err(Errno::NotDir),
                Err(Errno::NoEnt) if parents == Parents::Create => Ok(()),
                Err(e) => Err(e),
            },
            Err(e) => Err(e),
        }
    }

    /// Creates or replaces a file. In a shared-storage folder it becomes a SimWorld file (the
    /// folder too, when new), which the Files app lists.
    pub fn write(
        &mut self,
        path: &str,
        bytes: Vec<u8>,
        mode: u32,
        mtime: i64,
        parents: Parents,
    ) -> Result<(), Errno> {
        self.check_writable(path, parents)?;
        if bytes.len() > MAX_FILE_BYTES {
            return Err(Errno::NoSpc);
        }
        let path = normalize(path);
        if let (Some((folder, name)), Some(data)) = (managed(&path), self.data.as_deref_mut()) {
            if !data.file_folders.iter().any(|f| f == folder) {
                data.file_folders.push(folder.to_string());
            }
            let size_kb = u32::try_from(bytes.len().div_ceil(1024)).unwrap_or(u32::MAX);
            let modified = minutes_of_unix(mtime);
            match data
                .files
                .iter_mut()
                .find(|f| f.folder == folder && f.name == name)
            {
                Some(f) => {
                    f.size_kb = size_kb;
                    f.modified = modified;
                }
                None => data.files.push(File {
                    folder: folder.to_string(),
                    name: name.to_string(),
                    size_kb,
                    modified,
                }),
            }
        }
        let mode = if is_inside(&path, STORAGE) {
            0o660 // shared storage ignores modes
        } else {
            mode & 0o777
        };
        let stored = Stored {
            data: bytes,
            mode,
            mtime,
        };
        self.storage.files.insert(path, stored);
        Ok(())
    }

    /// Removes a file (`rm`).
    pub fn remove(&mut self, path: &str) -> Result<(), Errno> {
        let path = normalize(path);
        let st = self.tree().stat(&path)?;
        writable(&path)?;
        if st.is_dir() {
            return Err(Errno::IsDir);
        }
        self.storage.files.remove(&path);
        if let (Some((folder, name)), Some(data)) = (managed(&path), self.data.as_deref_mut()) {
            data.files
                .retain(|f| !(f.folder == folder && f.name == name));
        }
        Ok(())
    }
}

/// The shell's file commands.
impl super::Phone {
    /// `cat FILE...` (stdin without operands).
    pub(super) fn cat(&mut self, args: &[String], stdin: &[u8]) -> (Vec<u8>, i32) {
        if args.is_empty() {
            return (stdin.to_vec(), 0);
        }
        let (mut out, mut status) = (Vec::new(), 0);
        let fs = self.fs();
        for path in args {
            match fs.read(path) {
                Ok(data) => out.extend(data),
                Err(e) => {
                    out.extend(format!("cat: {path}: {e}\n").into_bytes());
                    status = 1;
                }
            }
        }
        (out, status)
    }

    /// `rm [-f] FILE...`: files only (`-r` is accepted, directories are refused).
    pub(super) fn rm(&mut self, args: &[String]) -> (Vec<u8>, i32) {
        let force = args.iter().any(|a| a.starts_with('-') && a.contains('f'));
        let (mut out, mut status) = (Vec::new(), 0);
        let mut fs = self.fs();
        for path in args.iter().filter(|a| !a.starts_with('-')) {
            match fs.remove(path) {
                Ok(()) => {}
                Err(Errno::NoEnt) if force => {}
                Err(e) => {
                    out.extend(format!("rm: {path}: {e}\n").into_bytes());
                    status = 1;
                }
            }
        }
        (out, status)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn data() -> PhoneData {
        PhoneData {
            file_folders: vec!["Download".into(), "Pictures".into()],
            files: vec![File {
                folder: "Download".into(),
                name: "report.pdf".into(),
                size_kb: 3,
                modified: 10,
            }],
            ..PhoneData::default()
        }
    }

    #[test]
    fn paths_resolve_inside_the_simulated_tree() {
        assert_eq!(normalize("/sdcard/../../../etc/passwd"), "/etc/passwd");
        assert_eq!(normalize("/data/local/tmp/../../../system/x"), "/system/x");
        assert_eq!(normalize("//sdcard/./Download/"), "/sdcard/Download");
        assert_eq!(
            normalize("/storage/emulated/0/Download"),
            "/sdcard/Download"
        );
        assert_eq!(normalize("/storage/emulated/00"), "/storage/emulated/00");
        assert_eq!(normalize("sdcard/a"), "/sdcard/a");
        assert_eq!(normalize(".."), "/");
    }

    #[test]
    fn writes_follow_a_phones_limits() {
        let (mut storage, mut d) = (Storage::default(), data());
        let mut fs = Fs {
            storage: &mut storage,
            data: Some(&mut d),
        };
        fn w(fs: &mut Fs<'_>, p: &str) -> Result<(), Errno> {
            fs.write(p, b"x".to_vec(), 0o644, 0, Parents::Create)
        }
        assert_eq!(w(&mut fs, "/system/bin/evil"), Err(Errno::Rofs));
        assert_eq!(w(&mut fs, "/evil"), Err(Errno::Rofs));
        assert_eq!(w(&mut fs, "/data/system/evil"), Err(Errno::Acces));
        assert_eq!(w(&mut fs, "/sdcard/../system/evil"), Err(Errno::Rofs));
        assert_eq!(w(&mut fs, "/data/local/tmp/../../evil"), Err(Errno::Acces));
        assert_eq!(w(&mut fs, "/sdcard/Download"), Err(Errno::IsDir));
        assert_eq!(
            w(&mut fs, "/sdcard/Download/report.pdf/x"),
            Err(Errno::NotDir)
        );
        assert_eq!(fs.stat("/system/evil"), Err(Errno::NoEnt));
        assert_eq!(w(&mut fs, "/data/local/tmp/a/b/c"), Ok(()));
        assert_eq!(
            fs.write("/sdcard/x/y", vec![], 0, 0, Parents::MustExist),
            Err(Errno::NoEnt)
        );
        assert_eq!(fs.list("/data"), Err(Errno::Acces));
        assert_eq!(fs.read("/data/system/packages.xml"), Err(Errno::Acces));
        assert!(fs.stat("/data/local/tmp/a/b").unwrap().is_dir());
    }

    #[test]
    fn shared_storage_is_simworlds() {
        let (mut storage, mut d) = (Storage::default(), data());
        let mut fs = Fs {
            storage: &mut storage,
            data: Some(&mut d),
        };
        assert_eq!(
            fs.read("/sdcard/Download/report.pdf").unwrap(),
            vec![0; 3072]
        );
        fn names(fs: &Fs<'_>, p: &str) -> Vec<String> {
            fs.list(p).unwrap().into_iter().map(|(n, _)| n).collect()
        }
        assert_eq!(names(&fs, "/sdcard"), [".", "..", "Download", "Pictures"]);
        let t = unix_of_minutes(500);
        fs.write(
            "/sdcard/Music/song.mp3",
            vec![7; 2049],
            0o755,
            t,
            Parents::Create,
        )
        .unwrap();
        fs.write(
            "/sdcard/window_dump.xml",
            b"<x/>".to_vec(),
            0o644,
            t,
            Parents::MustExist,
        )
        .unwrap();
        assert_eq!(
            names(&fs, "/sdcard"),
            [
                ".",
                "..",
                "Download",
                "Music",
                "Pictures",
                "window_dump.xml"
            ]
        );
        let st = fs.stat("/storage/emulated/0/Music/song.mp3").unwrap();
        assert_eq!((st.mode, st.size, st.mtime), (S_IFREG | 0o660, 2049, t));
        fs.remove("/sdcard/Download/report.pdf").unwrap();
        assert_eq!(fs.stat("/sdcard/Download/report.pdf"), Err(Errno::NoEnt));
        assert_eq!(fs.remove("/system/bin"), Err(Errno::Rofs));
        let song = d.files.iter().find(|f| f.name == "song.mp3").unwrap();
        assert_eq!(
            (song.folder.as_str(), song.size_kb, song.modified),
            ("Music", 3, 500)
        );
        assert!(d.file_folders.contains(&"Music".to_string()));
        assert!(!d.files.iter().any(|f| f.name == "report.pdf"));
    }

    /// The task sees a pushed file: the Files app lists it in its folder.
    #[test]
    fn the_files_app_lists_a_pushed_file() {
        use crate::emulator::sim::apps::{files::Page, Realism, Route};
        use crate::emulator::sim::SimConfig;
        let cfg = SimConfig {
            width: 270,
            height: 600,
            realism: Realism::none(),
        };
        let mut p = super::super::Phone::new(cfg, 0);
        p.load("files.delete", 2).unwrap();
        p.fs()
            .write(
                "/sdcard/Download/pushed.pdf",
                vec![1; 10],
                0o644,
                device_now(),
                Parents::Create,
            )
            .unwrap();
        let w = p.sim.world_mut().unwrap();
        w.ui.stack
            .push(Route::Files(Page::Folder("Download".into())));
        let tree = p.sim.ui_tree().unwrap();
        let xml = crate::emulator::adb::uitree::write(&tree);
        assert!(xml.contains("pushed.pdf"), "{xml}");
    }
}
