//! The crate's layout, checked on its sources: no import cycle between files of `actors/src`,
//! and no actor file importing another actor's file (actors name each other only through
//! `protocol`). README "Layout" gives the layers these rules keep apart.
//!
//! A file's dependencies are the items its `use` declarations and paths name, each resolved to
//! the file that defines it (following `pub use` re-exports). A module and its own submodules
//! are one room: edges between a file and its ancestors or descendants are not counted (a
//! parent declares and re-exports its children; a child reaches its parent's items with
//! `super::`). Code under `#[cfg(test)]` is left out.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use syn::visit::Visit;

type Module = Vec<String>;

/// What one file defines, re-exports and refers to.
#[derive(Default)]
struct FileFacts {
    /// Names of items defined at the file's top level.
    defines: BTreeSet<String>,
    /// Re-exported name -> the absolute path it names.
    reexports: BTreeMap<String, Module>,
    /// Absolute paths the file refers to.
    refs: Vec<Module>,
    /// The file implements `ractor::Actor` for a type.
    actor: bool,
}

fn is_test(attrs: &[syn::Attribute]) -> bool {
    attrs.iter().any(|a| {
        a.path().is_ident("cfg")
            && a.meta.require_list().is_ok_and(|l| {
                l.tokens
                    .to_string()
                    .split(|c: char| !c.is_alphanumeric() && c != '_')
                    .any(|t| t == "test")
            })
    })
}

/// Makes `segs` (as written in module `m`) absolute, or `None` for an outside crate's path.
fn absolutize(m: &Module, children: &BTreeSet<String>, segs: &[String]) -> Option<Module> {
    let first = segs.first()?;
    match first.as_str() {
        "crate" => Some(segs[1..].to_vec()),
        "self" => Some(m.iter().chain(&segs[1..]).cloned().collect()),
        "super" => {
            let ups = segs.iter().take_while(|s| *s == "super").count();
            let base = &m[..m.len().saturating_sub(ups)];
            Some(base.iter().chain(&segs[ups..]).cloned().collect())
        }
        name if children.contains(name) => Some(m.iter().chain(segs).cloned().collect()),
        _ => None,
    }
}

/// Flattens a use tree into paths (a glob keeps its prefix; `self` names the prefix).
fn use_paths(tree: &syn::UseTree, prefix: &mut Module, out: &mut Vec<(Module, Option<String>)>) {
    match tree {
        syn::UseTree::Path(p) => {
            prefix.push(p.ident.to_string());
            use_paths(&p.tree, prefix, out);
            prefix.pop();
        }
        syn::UseTree::Name(n) if n.ident == "self" => {
            out.push((prefix.clone(), prefix.last().cloned()))
        }
        syn::UseTree::Name(n) => {
            let mut p = prefix.clone();
            p.push(n.ident.to_string());
            out.push((p, Some(n.ident.to_string())));
        }
        syn::UseTree::Rename(r) => {
            let mut p = prefix.clone();
            p.push(r.ident.to_string());
            out.push((p, Some(r.rename.to_string())));
        }
        syn::UseTree::Glob(_) => out.push((prefix.clone(), None)),
        syn::UseTree::Group(g) => g.items.iter().for_each(|t| use_paths(t, prefix, out)),
    }
}

/// Collects paths in expressions, types and patterns, skipping `#[cfg(test)]` items.
struct Paths<'a> {
    raw: &'a mut Vec<Module>,
    actor: &'a mut bool,
}

impl<'ast> Visit<'ast> for Paths<'_> {
    fn visit_item(&mut self, item: &'ast syn::Item) {
        let attrs = match item {
            syn::Item::Mod(i) => &i.attrs,
            syn::Item::Fn(i) => &i.attrs,
            syn::Item::Impl(i) => &i.attrs,
            syn::Item::Use(i) => &i.attrs,
            syn::Item::Struct(i) => &i.attrs,
            syn::Item::Enum(i) => &i.attrs,
            syn::Item::Const(i) => &i.attrs,
            _ => &Vec::new(),
        };
        if is_test(attrs) {
            return;
        }
        if let syn::Item::Impl(i) = item {
            if let Some((_, tr, _)) = &i.trait_ {
                if tr.segments.last().is_some_and(|s| s.ident == "Actor") {
                    *self.actor = true;
                }
            }
        }
        syn::visit::visit_item(self, item);
    }

    fn visit_item_use(&mut self, _: &'ast syn::ItemUse) {}

    fn visit_path(&mut self, path: &'ast syn::Path) {
        let segs: Module = path.segments.iter().map(|s| s.ident.to_string()).collect();
        if segs.len() > 1 {
            self.raw.push(segs);
        }
        syn::visit::visit_path(self, path);
    }
}

fn facts(m: &Module, children: &BTreeSet<String>, src: &str) -> Result<FileFacts, String> {
    let file = syn::parse_file(src).map_err(|e| format!("{}: {e}", m.join("/")))?;
    let mut f = FileFacts::default();
    let mut raw = Vec::new();
    for item in &file.items {
        let (ident, attrs, vis) = match item {
            syn::Item::Struct(i) => (Some(&i.ident), &i.attrs, Some(&i.vis)),
            syn::Item::Enum(i) => (Some(&i.ident), &i.attrs, Some(&i.vis)),
            syn::Item::Fn(i) => (Some(&i.sig.ident), &i.attrs, Some(&i.vis)),
            syn::Item::Trait(i) => (Some(&i.ident), &i.attrs, Some(&i.vis)),
            syn::Item::Type(i) => (Some(&i.ident), &i.attrs, Some(&i.vis)),
            syn::Item::Const(i) => (Some(&i.ident), &i.attrs, Some(&i.vis)),
            syn::Item::Static(i) => (Some(&i.ident), &i.attrs, Some(&i.vis)),
            syn::Item::Mod(i) => (Some(&i.ident), &i.attrs, Some(&i.vis)),
            syn::Item::Use(i) => (None, &i.attrs, Some(&i.vis)),
            _ => (None, &Vec::new(), None),
        };
        if is_test(attrs) {
            continue;
        }
        if let Some(id) = ident {
            f.defines.insert(id.to_string());
        }
        if let syn::Item::Use(u) = item {
            let mut paths = Vec::new();
            use_paths(&u.tree, &mut Vec::new(), &mut paths);
            for (p, name) in paths {
                let Some(abs) = absolutize(m, children, &p) else {
                    continue;
                };
                if !matches!(vis, Some(syn::Visibility::Inherited)) {
                    if let Some(name) = name {
                        f.reexports.insert(name, abs.clone());
                    }
                }
                f.refs.push(abs);
            }
        }
    }
    Paths {
        raw: &mut raw,
        actor: &mut f.actor,
    }
    .visit_file(&file);
    f.refs
        .extend(raw.iter().filter_map(|p| absolutize(m, children, p)));
    Ok(f)
}

/// The layout check over a set of files (module path -> source).
struct Layout {
    files: BTreeMap<Module, FileFacts>,
}

impl Layout {
    fn new(sources: &BTreeMap<Module, String>) -> Result<Layout, String> {
        let mut files = BTreeMap::new();
        for (m, src) in sources {
            let children = sources
                .keys()
                .filter(|c| c.len() == m.len() + 1 && c.starts_with(m))
                .map(|c| c[m.len()].clone())
                .collect();
            files.insert(m.clone(), facts(m, &children, src)?);
        }
        Ok(Layout { files })
    }

    /// The file defining what `path` names.
    fn resolve(&self, path: &[String], depth: usize) -> Option<&Module> {
        let k = (0..=path.len())
            .rev()
            .find(|k| self.files.contains_key(&path[..*k]))?;
        let (module, f) = self.files.get_key_value(&path[..k])?;
        if let Some(next) = path.get(k) {
            if !f.defines.contains(next) && depth < 16 {
                if let Some(target) = f.reexports.get(next) {
                    let mut p = target.clone();
                    p.extend_from_slice(&path[k + 1..]);
                    return self.resolve(&p, depth + 1).or(Some(module));
                }
            }
        }
        Some(module)
    }

    /// File -> files it depends on, outside its own module tree.
    fn edges(&self) -> BTreeMap<&Module, BTreeSet<&Module>> {
        let mut out: BTreeMap<&Module, BTreeSet<&Module>> = BTreeMap::new();
        for (m, f) in &self.files {
            let set = out.entry(m).or_default();
            for r in &f.refs {
                if let Some(t) = self.resolve(r, 0) {
                    if !t.starts_with(m) && !m.starts_with(t) {
                        set.insert(t);
                    }
                }
            }
        }
        out
    }

    /// Strongly connected groups of more than one file (Tarjan).
    fn cycles(&self) -> Vec<Vec<String>> {
        let edges = self.edges();
        let nodes: Vec<&Module> = edges.keys().copied().collect();
        let id: BTreeMap<&Module, usize> = nodes.iter().enumerate().map(|(i, m)| (*m, i)).collect();
        let adj: Vec<Vec<usize>> = nodes
            .iter()
            .map(|m| edges[m].iter().map(|t| id[t]).collect())
            .collect();
        let mut t = Tarjan {
            adj: &adj,
            index: vec![None; nodes.len()],
            low: vec![0; nodes.len()],
            stack: vec![],
            on: vec![false; nodes.len()],
            next: 0,
            out: vec![],
        };
        for v in 0..nodes.len() {
            if t.index[v].is_none() {
                t.visit(v);
            }
        }
        t.out
            .into_iter()
            .map(|c| {
                let mut names: Vec<String> = c.iter().map(|&i| nodes[i].join("/")).collect();
                names.sort();
                names
            })
            .collect()
    }

    /// (actor file, actor file it imports).
    fn actor_imports(&self, exempt: &[&str]) -> Vec<(String, String)> {
        let is_actor = |m: &Module| self.files[m].actor && !exempt.contains(&m.join("/").as_str());
        let mut out = Vec::new();
        for (m, ts) in self.edges() {
            for t in ts.into_iter().filter(|t| is_actor(m) && is_actor(t)) {
                out.push((m.join("/"), t.join("/")));
            }
        }
        out
    }
}

struct Tarjan<'a> {
    adj: &'a [Vec<usize>],
    index: Vec<Option<usize>>,
    low: Vec<usize>,
    stack: Vec<usize>,
    on: Vec<bool>,
    next: usize,
    out: Vec<Vec<usize>>,
}

impl Tarjan<'_> {
    fn visit(&mut self, v: usize) {
        self.index[v] = Some(self.next);
        self.low[v] = self.next;
        self.next += 1;
        self.stack.push(v);
        self.on[v] = true;
        for &w in &self.adj[v] {
            match self.index[w] {
                None => {
                    self.visit(w);
                    self.low[v] = self.low[v].min(self.low[w]);
                }
                Some(iw) if self.on[w] => self.low[v] = self.low[v].min(iw),
                Some(_) => {}
            }
        }
        if Some(self.low[v]) == self.index[v] {
            let mut group = Vec::new();
            while let Some(w) = self.stack.pop() {
                self.on[w] = false;
                group.push(w);
                if w == v {
                    break;
                }
            }
            if group.len() > 1 {
                self.out.push(group);
            }
        }
    }
}

fn module_of(root: &Path, file: &Path) -> Module {
    let rel = file
        .strip_prefix(root)
        .expect("under the root")
        .with_extension("");
    let mut m: Module = rel
        .iter()
        .map(|s| s.to_string_lossy().into_owned())
        .collect();
    if m == ["lib"] || m.last().is_some_and(|l| l == "mod") {
        m.pop();
    }
    m
}

fn sources(root: &Path) -> BTreeMap<Module, String> {
    let mut out = BTreeMap::new();
    let mut dirs = vec![root.to_path_buf()];
    while let Some(d) = dirs.pop() {
        for e in std::fs::read_dir(&d).expect("read the source tree") {
            let p: PathBuf = e.expect("a directory entry").path();
            if p.is_dir() {
                dirs.push(p);
            } else if p.extension().is_some_and(|x| x == "rs") {
                let src = std::fs::read_to_string(&p).expect("read a source file");
                out.insert(module_of(root, &p), src);
            }
        }
    }
    out
}

/// The supervisor is the layer above the actors: it spawns each of them.
const NOT_AN_ACTOR_LAYER: &[&str] = &["supervisor"];

#[test]
fn no_file_of_the_crate_is_in_an_import_cycle_and_no_actor_imports_another() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let layout = Layout::new(&sources(&root)).unwrap();
    assert!(
        layout.files.len() > 100,
        "read {} files",
        layout.files.len()
    );
    let actors: Vec<String> = layout
        .files
        .iter()
        .filter(|(_, f)| f.actor)
        .map(|(m, _)| m.join("/"))
        .collect();
    for expected in [
        "emulator/worker",
        "inference/actor",
        "memory/actor",
        "learner/actor",
        "recorder",
        "verifier",
        "dispatcher/actor",
        "supervisor",
    ] {
        assert!(
            actors.iter().any(|a| a == expected),
            "{expected} not recognised as an actor file: {actors:?}"
        );
    }
    let cycles = layout.cycles();
    assert!(
        cycles.is_empty(),
        "import cycles between files: {cycles:#?}"
    );
    let imports = layout.actor_imports(NOT_AN_ACTOR_LAYER);
    assert!(
        imports.is_empty(),
        "actor files importing another actor's file: {imports:#?}"
    );
}

fn tree(files: &[(&str, &str)]) -> BTreeMap<Module, String> {
    files
        .iter()
        .map(|(m, s)| {
            (
                m.split('/')
                    .filter(|x| !x.is_empty())
                    .map(String::from)
                    .collect(),
                s.to_string(),
            )
        })
        .collect()
}

#[test]
fn the_check_finds_a_cycle_through_a_reexport_and_an_actor_importing_an_actor() {
    let layout = Layout::new(&tree(&[
        ("", "pub mod a; pub mod b; pub mod top;"),
        (
            "a",
            "mod inner; pub use inner::Thing; pub struct A; impl ractor::Actor for A {}",
        ),
        ("a/inner", "pub struct Thing(crate::b::B);"),
        (
            "b",
            "use crate::a::Thing; pub struct B; impl Actor for B {} fn f(_: Thing) {}",
        ),
        ("top", "use crate::a::A; fn g() { let _ = crate::b::B; }"),
    ]))
    .unwrap();
    assert_eq!(
        layout.cycles(),
        vec![vec!["a/inner".to_string(), "b".to_string()]]
    );
    assert!(
        layout.actor_imports(&[]).is_empty(),
        "a/inner is not an actor file"
    );
    let layout = Layout::new(&tree(&[
        ("", "pub mod a; pub mod b;"),
        (
            "a",
            "pub struct A; impl Actor for A {} fn f() { crate::b::go(); }",
        ),
        ("b", "pub struct B; impl Actor for B {} pub fn go() {}"),
    ]))
    .unwrap();
    assert!(layout.cycles().is_empty());
    assert_eq!(
        layout.actor_imports(&[]),
        vec![("a".to_string(), "b".to_string())]
    );
    assert!(layout.actor_imports(&["a"]).is_empty());
}

#[test]
fn a_parent_and_its_children_and_test_code_are_not_cycles() {
    let layout = Layout::new(&tree(&[
        ("", "pub mod p; pub mod q;"),
        ("p", "mod c; pub use c::C; pub struct P;"),
        ("p/c", "use super::P; pub struct C(P);"),
        (
            "q",
            "pub struct Q; #[cfg(test)] mod tests { use crate::p::C; }",
        ),
    ]))
    .unwrap();
    assert!(layout.cycles().is_empty());
    let layout = Layout::new(&tree(&[
        ("", "pub mod p; pub mod q;"),
        ("p", "pub struct P; #[cfg(test)] fn t() { crate::q::Q; }"),
        ("q", "pub struct Q(crate::p::P);"),
    ]))
    .unwrap();
    assert!(layout.cycles().is_empty(), "test code is left out");
}
