//! No import circles: inside every crate of the workspace, no module (file) uses items of a
//! module that uses items of it, directly or through others. A circle means two files that
//! cannot be read, changed or tested apart; the fix is to move what both need into a third.
//!
//! The check reads the sources: each `src/**/*.rs` file is a module; a `crate::…` or `super::…`
//! path in it (test modules and comments aside) is an edge to the deepest module the path
//! names. Cross-crate dependencies are acyclic by cargo's own rule.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

type Module = Vec<String>;

fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("the tests crate lies in the workspace")
        .to_path_buf()
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    let Ok(entries) = std::fs::read_dir(dir) else { return };
    for entry in entries.flatten() {
        let path = entry.path();
        if path.is_dir() {
            rust_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

/// Each file of `src` and the module path it defines (`lib.rs`, `main.rs`, `mod.rs`: the parent).
fn modules(src: &Path) -> BTreeMap<Module, PathBuf> {
    let mut files = Vec::new();
    rust_files(src, &mut files);
    let mut out = BTreeMap::new();
    for file in files {
        let rel = file.strip_prefix(src).expect("under src").with_extension("");
        let mut parts: Module = rel.iter().map(|p| p.to_string_lossy().into_owned()).collect();
        if parts.first().is_some_and(|p| p == "bin") {
            continue;
        }
        if parts.last().is_some_and(|p| p == "lib" || p == "main" || p == "mod") {
            parts.pop();
        }
        out.insert(parts, file);
    }
    out
}

/// The source without line comments and without `#[cfg(test)] mod … { … }` blocks at the top
/// level (tests may use anything).
fn production_code(text: &str) -> String {
    let lines: Vec<&str> = text.lines().collect();
    let mut out = String::new();
    let mut i = 0;
    while i < lines.len() {
        let next_is_mod = lines.get(i + 1).is_some_and(|l| {
            let l = l.trim_start_matches("pub(crate) ").trim_start_matches("pub ");
            l.starts_with("mod ") && l.ends_with('{')
        });
        if lines[i].starts_with("#[cfg(test)]") && next_is_mod {
            i += 2;
            while i < lines.len() && lines[i] != "}" {
                i += 1;
            }
            i += 1;
            continue;
        }
        let line = lines[i].split("//").next().unwrap_or("");
        out.push_str(line);
        out.push('\n');
        i += 1;
    }
    out
}

fn is_ident(c: char) -> bool {
    c.is_alphanumeric() || c == '_'
}

/// Every path that starts with `crate::` or `super::`, as segments from the crate root; a
/// `{a, b::c}` group gives the prefix and each member.
fn paths(code: &str, me: &Module) -> Vec<Module> {
    let mut out = Vec::new();
    let chars: Vec<char> = code.chars().collect();
    let mut i = 0;
    while i < chars.len() {
        let starts_word = i == 0 || !is_ident(chars[i - 1]);
        let rest: String = chars[i..chars.len().min(i + 7)].iter().collect();
        let root = if starts_word && rest.starts_with("crate::") {
            Some((Vec::new(), 7))
        } else if starts_word && rest.starts_with("super::") {
            Some((me[..me.len().saturating_sub(1)].to_vec(), 7))
        } else {
            None
        };
        let Some((mut path, skip)) = root else {
            i += 1;
            continue;
        };
        i += skip;
        loop {
            let start = i;
            while i < chars.len() && is_ident(chars[i]) {
                i += 1;
            }
            if i > start {
                path.push(chars[start..i].iter().collect());
            }
            if chars.get(i) == Some(&':') && chars.get(i + 1) == Some(&':') {
                i += 2;
                if chars.get(i) == Some(&'{') {
                    let end = chars[i..].iter().position(|&c| c == '}').map_or(chars.len(), |p| i + p);
                    let group: String = chars[i + 1..end].iter().collect();
                    for member in group.split(',') {
                        let member = member.split(" as ").next().unwrap_or("").trim();
                        let mut p = path.clone();
                        p.extend(
                            member.split("::").map(str::trim).filter(|s| !s.is_empty()).map(String::from),
                        );
                        out.push(p);
                    }
                    i = end;
                    break;
                }
                continue;
            }
            break;
        }
        out.push(path);
    }
    out
}

/// Strongly connected components with more than one module (Tarjan).
fn circles(graph: &BTreeMap<Module, BTreeSet<Module>>) -> Vec<Vec<Module>> {
    struct State<'a> {
        graph: &'a BTreeMap<Module, BTreeSet<Module>>,
        index: BTreeMap<Module, usize>,
        low: BTreeMap<Module, usize>,
        stack: Vec<Module>,
        out: Vec<Vec<Module>>,
    }
    fn visit(s: &mut State<'_>, v: &Module) {
        let n = s.index.len();
        s.index.insert(v.clone(), n);
        s.low.insert(v.clone(), n);
        s.stack.push(v.clone());
        for w in s.graph.get(v).into_iter().flatten() {
            if !s.index.contains_key(w) {
                visit(s, w);
                let low = s.low[v].min(s.low[w]);
                s.low.insert(v.clone(), low);
            } else if s.stack.contains(w) {
                let low = s.low[v].min(s.index[w]);
                s.low.insert(v.clone(), low);
            }
        }
        if s.low[v] == s.index[v] {
            let mut component = Vec::new();
            while let Some(w) = s.stack.pop() {
                let done = &w == v;
                component.push(w);
                if done {
                    break;
                }
            }
            if component.len() > 1 {
                s.out.push(component);
            }
        }
    }
    let mut s =
        State { graph, index: BTreeMap::new(), low: BTreeMap::new(), stack: Vec::new(), out: Vec::new() };
    for v in graph.keys() {
        if !s.index.contains_key(v) {
            visit(&mut s, v);
        }
    }
    s.out
}

fn crate_graph(src: &Path) -> BTreeMap<Module, BTreeSet<Module>> {
    let mods = modules(src);
    let mut graph = BTreeMap::new();
    for (me, file) in &mods {
        let text = std::fs::read_to_string(file).expect("readable source");
        let mut edges = BTreeSet::new();
        for mut path in paths(&production_code(&text), me) {
            while !path.is_empty() && !mods.contains_key(&path) {
                path.pop();
            }
            if &path != me {
                edges.insert(path);
            }
        }
        graph.insert(me.clone(), edges);
    }
    graph
}

fn crate_dirs() -> Vec<PathBuf> {
    let root = workspace_root();
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(&root)
        .expect("workspace root")
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.join("Cargo.toml").is_file() && p.join("src").is_dir())
        .collect();
    dirs.sort();
    dirs
}

#[test]
fn no_module_imports_from_a_module_that_imports_from_it() {
    let dirs = crate_dirs();
    assert!(dirs.len() >= 12, "found only {} crates under {}", dirs.len(), workspace_root().display());
    let mut found = Vec::new();
    for dir in &dirs {
        for circle in circles(&crate_graph(&dir.join("src"))) {
            let names: Vec<String> =
                circle.iter().map(|m| if m.is_empty() { "lib".into() } else { m.join("/") }).collect();
            found.push(format!(
                "{}: {}",
                dir.file_name().map(|n| n.to_string_lossy()).unwrap_or_default(),
                names.join(" ↔ ")
            ));
        }
    }
    assert!(found.is_empty(), "import circles:\n{}", found.join("\n"));
}

/// The check finds a circle where there is one: two files naming each other's items.
#[test]
fn a_planted_circle_is_found() {
    let dir = tempfile_dir();
    std::fs::write(dir.join("lib.rs"), "pub mod a;\npub mod b;\n").expect("write");
    std::fs::write(dir.join("a.rs"), "use crate::b::Thing;\npub struct Other;\n").expect("write");
    std::fs::write(dir.join("b.rs"), "pub struct Thing;\nfn f() -> crate::a::Other { todo!() }\n")
        .expect("write");
    std::fs::create_dir_all(dir.join("c")).expect("mkdir");
    std::fs::write(dir.join("c/mod.rs"), "use super::{a::Other, b};\n").expect("write");
    let found = circles(&crate_graph(&dir));
    assert_eq!(found.len(), 1, "{found:?}");
    let mut members: Vec<String> = found[0].iter().map(|m| m.join("/")).collect();
    members.sort();
    assert_eq!(members, ["a", "b"]);
    // A test module's imports do not count.
    std::fs::write(
        dir.join("b.rs"),
        "pub struct Thing;\n#[cfg(test)]\nmod tests {\n    use crate::a::Other;\n}\n",
    )
    .expect("write");
    assert!(circles(&crate_graph(&dir)).is_empty());
    let _ = std::fs::remove_dir_all(&dir);
}

fn tempfile_dir() -> PathBuf {
    let dir = std::env::temp_dir().join(format!("legnav-import-circles-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("temp dir");
    dir
}
