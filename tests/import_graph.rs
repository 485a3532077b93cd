//! No import circles between the modules of any crate of the workspace, and the crate layers of
//! `docs/architecture.md` as the manifests have them (issue 10).
//!
//! Each source file is parsed with `syn`; every path that names a module of its own crate
//! (`crate::…`, `super::…`, `self::…`, and a child module named in a `use`) is an edge from the
//! file's module to the deepest module the path reaches. Edges into a module's own ancestors are
//! left out: a parent (`lib.rs`, `mod.rs`) is the facade its children share (the crate's error
//! type, re-exports), not a sibling. `#[cfg(test)]` modules are left out too: a test may use the
//! module that uses it. What remains must have no cycle.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use syn::visit::Visit;

type Module = Vec<String>;

/// The crate's modules (path from the crate root) and their files.
fn modules(src: &Path) -> BTreeMap<Module, PathBuf> {
    let mut out = BTreeMap::new();
    let mut stack = vec![src.to_path_buf()];
    while let Some(dir) = stack.pop() {
        for entry in std::fs::read_dir(&dir).unwrap_or_else(|e| panic!("reading {}: {e}", dir.display())) {
            let path = entry.expect("a directory entry").path();
            if path.is_dir() {
                stack.push(path);
                continue;
            }
            if path.extension().is_none_or(|e| e != "rs") {
                continue;
            }
            let rel = path.strip_prefix(src).expect("under src").with_extension("");
            let mut m: Module = rel.components().map(|c| c.as_os_str().to_string_lossy().into_owned()).collect();
            if m.last().is_some_and(|l| l == "mod") || m == ["lib"] || m == ["main"] {
                m.pop();
            }
            out.insert(m, path);
        }
    }
    out
}

/// The paths one file names, each as segments from the crate root.
struct Paths<'a> {
    here: &'a Module,
    children: BTreeSet<String>,
    found: Vec<Module>,
}

impl Paths<'_> {
    fn absolute(&self, segments: &[String]) -> Option<Module> {
        let (first, rest) = segments.split_first()?;
        let mut m = match first.as_str() {
            "crate" => Vec::new(),
            "super" => self.here[..self.here.len().saturating_sub(1)].to_vec(),
            "self" => self.here.clone(),
            child if self.children.contains(child) => {
                let mut m = self.here.clone();
                m.push(child.to_string());
                m
            }
            _ => return None,
        };
        m.extend(rest.iter().filter(|s| s.as_str() != "self").cloned());
        Some(m)
    }

    fn use_tree(&mut self, prefix: &mut Vec<String>, tree: &syn::UseTree) {
        match tree {
            syn::UseTree::Path(p) => {
                prefix.push(p.ident.to_string());
                self.use_tree(prefix, &p.tree);
                prefix.pop();
            }
            syn::UseTree::Name(n) => self.record_with(prefix, &n.ident),
            syn::UseTree::Rename(r) => self.record_with(prefix, &r.ident),
            syn::UseTree::Glob(_) => self.record(prefix),
            syn::UseTree::Group(g) => g.items.iter().for_each(|t| self.use_tree(prefix, t)),
        }
    }

    fn record_with(&mut self, prefix: &[String], last: &syn::Ident) {
        let mut p = prefix.to_vec();
        p.push(last.to_string());
        self.record(&p);
    }

    fn record(&mut self, segments: &[String]) {
        if let Some(m) = self.absolute(segments) {
            self.found.push(m);
        }
    }
}

fn is_cfg_test(attrs: &[syn::Attribute]) -> bool {
    attrs.iter().any(|a| a.path().is_ident("cfg") && a.meta.require_list().is_ok_and(|l| l.tokens.to_string().split_whitespace().any(|t| t == "test")))
}

impl<'ast> Visit<'ast> for Paths<'_> {
    fn visit_item_mod(&mut self, m: &'ast syn::ItemMod) {
        if !is_cfg_test(&m.attrs) {
            syn::visit::visit_item_mod(self, m);
        }
    }
    fn visit_item_use(&mut self, u: &'ast syn::ItemUse) {
        self.use_tree(&mut Vec::new(), &u.tree);
    }
    fn visit_path(&mut self, p: &'ast syn::Path) {
        let segments: Vec<String> = p.segments.iter().map(|s| s.ident.to_string()).collect();
        if p.leading_colon.is_none() && segments.len() > 1 {
            self.record(&segments);
        }
        syn::visit::visit_path(self, p);
    }
}

/// Module -> the modules it imports, ancestors and itself left out.
fn import_graph(mods: &BTreeMap<Module, PathBuf>) -> BTreeMap<Module, BTreeSet<Module>> {
    let mut graph = BTreeMap::new();
    for (m, file) in mods {
        let text = std::fs::read_to_string(file).unwrap_or_else(|e| panic!("reading {}: {e}", file.display()));
        let ast = syn::parse_file(&text).unwrap_or_else(|e| panic!("parsing {}: {e}", file.display()));
        let children = mods.keys().filter(|k| k.len() == m.len() + 1 && k.starts_with(m)).map(|k| k[m.len()].clone()).collect();
        let mut v = Paths { here: m, children, found: Vec::new() };
        v.visit_file(&ast);
        let mut targets = BTreeSet::new();
        for path in v.found {
            // The deepest module the path reaches (the rest names an item in it).
            let target = (0..=path.len()).rev().map(|k| path[..k].to_vec()).find(|p| mods.contains_key(p)).expect("the root exists");
            if target != *m && !m.starts_with(&target) {
                targets.insert(target);
            }
        }
        graph.insert(m.clone(), targets);
    }
    graph
}

/// The strongly connected components of more than one module (Tarjan).
fn circles(graph: &BTreeMap<Module, BTreeSet<Module>>) -> Vec<Vec<Module>> {
    struct T<'g> {
        g: &'g BTreeMap<Module, BTreeSet<Module>>,
        index: BTreeMap<&'g Module, usize>,
        low: BTreeMap<&'g Module, usize>,
        stack: Vec<&'g Module>,
        out: Vec<Vec<Module>>,
    }
    impl<'g> T<'g> {
        fn visit(&mut self, v: &'g Module) {
            let i = self.index.len();
            self.index.insert(v, i);
            self.low.insert(v, i);
            self.stack.push(v);
            for w in self.g.get(v).into_iter().flatten() {
                if !self.index.contains_key(w) {
                    self.visit(w);
                    let lw = self.low[w];
                    let lv = self.low.get_mut(v).expect("visited");
                    *lv = (*lv).min(lw);
                } else if self.stack.contains(&w) {
                    let iw = self.index[w];
                    let lv = self.low.get_mut(v).expect("visited");
                    *lv = (*lv).min(iw);
                }
            }
            if self.low[v] == self.index[v] {
                let mut comp = Vec::new();
                while let Some(w) = self.stack.pop() {
                    comp.push(w.clone());
                    if w == v {
                        break;
                    }
                }
                if comp.len() > 1 {
                    comp.sort();
                    self.out.push(comp);
                }
            }
        }
    }
    let mut t = T { g: graph, index: BTreeMap::new(), low: BTreeMap::new(), stack: Vec::new(), out: Vec::new() };
    for v in graph.keys() {
        if !t.index.contains_key(v) {
            t.visit(v);
        }
    }
    t.out
}

fn name(m: &Module) -> String {
    if m.is_empty() { "(crate root)".into() } else { m.join("/") }
}

fn describe(graph: &BTreeMap<Module, BTreeSet<Module>>, comp: &[Module]) -> String {
    let edges: Vec<String> = comp.iter().flat_map(|a| graph[a].iter().filter(|b| comp.contains(b)).map(move |b| format!("{} -> {}", name(a), name(b)))).collect();
    edges.join(", ")
}

fn workspace_crates(root: &Path) -> Vec<PathBuf> {
    let manifest: toml::Table = std::fs::read_to_string(root.join("Cargo.toml")).expect("the workspace manifest").parse().expect("valid TOML");
    let members = manifest["workspace"]["members"].as_array().expect("workspace.members");
    let mut dirs: Vec<PathBuf> = members.iter().map(|m| root.join(m.as_str().expect("a member path"))).collect();
    dirs.push(root.to_path_buf());
    dirs
}

#[test]
fn no_crate_of_the_workspace_has_an_import_circle() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut problems = Vec::new();
    let mut checked = 0;
    for dir in workspace_crates(root) {
        let mods = modules(&dir.join("src"));
        checked += mods.len();
        let graph = import_graph(&mods);
        for comp in circles(&graph) {
            problems.push(format!("{}: {}", dir.strip_prefix(root).unwrap_or(&dir).display(), describe(&graph, &comp)));
        }
    }
    assert!(checked > 100, "only {checked} modules found: is the workspace where the test looks?");
    assert!(problems.is_empty(), "import circles:\n  {}", problems.join("\n  "));
}

/// The checker finds a circle where there is one, and none across a facade.
#[test]
fn the_checker_finds_a_planted_circle_and_ignores_facades() {
    let dir = tempfile::tempdir().expect("a temporary directory");
    let src = dir.path().join("src");
    std::fs::create_dir_all(src.join("cell")).expect("src/cell");
    let write = |p: &str, text: &str| std::fs::write(src.join(p), text).expect("a source file");
    write("lib.rs", "pub mod cell;\npub mod config;\npub mod env;\npub enum Error { A(config::Bad) }\n");
    write("cell/mod.rs", "pub mod layout;\npub use layout::Layout;\n");
    // layout uses the crate's error (an ancestor: no edge) and config (an edge)...
    write("cell/layout.rs", "use crate::Error;\npub struct Layout(crate::config::Bad);\n#[cfg(test)]\nmod tests { use crate::env::Env; }\n");
    // ...and config uses layout back: a circle through the facade cell/mod.rs.
    write("config.rs", "use crate::cell::{self, Layout};\npub struct Bad;\n");
    // env uses layout; layout's test module uses env, which is left out.
    write("env.rs", "use super::cell::layout::Layout;\npub struct Env;\n");
    let graph = import_graph(&modules(&src));
    let found = circles(&graph);
    assert_eq!(found.len(), 1, "{found:?}");
    let names: Vec<String> = found[0].iter().map(name).collect();
    assert_eq!(names, ["cell", "cell/layout", "config"], "{}", describe(&graph, &found[0]));
    assert!(!graph[&vec!["cell".to_string(), "layout".to_string()]].contains(&Vec::new()), "an edge into the crate root");

    // Without the way back there is no circle.
    write("config.rs", "pub struct Bad;\n");
    assert!(circles(&import_graph(&modules(&src))).is_empty());
}

/// The workspace crates a manifest's `[dependencies]` names (its dev-dependencies may name more:
/// a parity test may use a sibling as its reference).
fn workspace_dependencies(dir: &Path) -> BTreeSet<String> {
    let path = dir.join("Cargo.toml");
    let manifest: toml::Table = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display())).parse().expect("valid TOML");
    let deps = manifest.get("dependencies").and_then(|d| d.as_table()).cloned().unwrap_or_default();
    deps.keys().filter(|k| k.starts_with("pnp-")).cloned().collect()
}

/// The algorithm crates are siblings over the shared ones: PPO and AIRL take data and return
/// stats, and what uses both, or a host, is the service layer's (`cluster/`, decision 040).
#[test]
fn the_algorithm_crates_and_the_cell_depend_only_on_shared_crates() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let shared: BTreeSet<&str> = ["pnp-common", "pnp-proto", "pnp-transport", "pnp-telemetry"].into();
    let mut problems = Vec::new();
    for dir in ["learner", "discriminator", "workcell"] {
        for dep in workspace_dependencies(&root.join(dir)) {
            if !shared.contains(dep.as_str()) {
                problems.push(format!("{dir}/Cargo.toml depends on {dep}"));
            }
        }
    }
    assert!(workspace_dependencies(&root.join("cluster")).contains("pnp-discriminator"), "the check reads the manifests it means to");
    assert!(problems.is_empty(), "an algorithm crate depends on more than the shared crates:\n  {}", problems.join("\n  "));
}
