//! The module graph of a crate's sources has no cycle: a top-level module (a file or folder directly
//! under `src/`) may use the modules below it, never one that uses it back. In the CLI the shared
//! helpers (`common`, `report`, `html`, `figures`) are at the bottom, the subcommands (`cmd`) above
//! them and the demo (`demo`) above those. In the library the leaves (`num`, `vsh`, `align`, `types`,
//! `error`, `damped`, `schema`) are at the bottom, the models (`model`, `field`, `geometry`) above them, `io`
//! above the models, the estimators beside it, and `jobs` on top. The simulator is a crate above the
//! library (coilcal-sim), which the library does not depend on.
//!
//! The graph is read from the text: every `crate::X` path (and `crate::{X, ..}` group), and every
//! `super::` chain that climbs to the crate root, in the files of each top-level module, with
//! comments and string literals left out. Only names of top-level modules count (`crate::out!` is
//! a macro, `crate::Vec3` a type). No parser: a path spelled some other way (a `use` of a re-export,
//! a `#[path]`) is not seen.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// An edge of the graph and where it was first seen (file and line).
type Graph = BTreeMap<String, BTreeMap<String, (PathBuf, usize)>>;

/// The top-level modules of `src`, without the crate-root files (`roots`: `lib.rs`, and `main.rs` of
/// a binary beside it), which are not modules.
fn top_level_modules(src: &Path, roots: &[&str]) -> BTreeMap<String, Vec<PathBuf>> {
    let mut modules: BTreeMap<String, Vec<PathBuf>> = BTreeMap::new();
    for entry in std::fs::read_dir(src).expect("src/ is readable") {
        let path = entry.expect("src/ entry").path();
        let name = path
            .file_stem()
            .and_then(|s| s.to_str())
            .map(str::to_string);
        let Some(name) = name else { continue };
        if path.is_dir() {
            modules.entry(name).or_default().extend(rust_files(&path));
        } else if path.extension().is_some_and(|e| e == "rs")
            && path
                .file_name()
                .and_then(|f| f.to_str())
                .is_some_and(|f| !roots.contains(&f))
        {
            modules.entry(name).or_default().push(path);
        }
    }
    modules
}

fn rust_files(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir).expect("folder is readable") {
        let path = entry.expect("folder entry").path();
        if path.is_dir() {
            out.extend(rust_files(&path));
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
    out.sort();
    out
}

/// How deep the module of `file` sits below the crate root: `src/a.rs` and `src/a/mod.rs` are 1,
/// `src/a/b.rs` is 2.
fn depth(src: &Path, file: &Path) -> usize {
    let parts = file
        .strip_prefix(src)
        .expect("under src")
        .components()
        .count();
    if file.file_name().is_some_and(|f| f == "mod.rs") {
        parts - 1
    } else {
        parts
    }
}

/// The source with comments and the insides of string and character literals blanked out
/// (newlines kept, so that lines still count).
fn code_only(text: &str) -> String {
    let c: Vec<char> = text.chars().collect();
    let mut out = String::with_capacity(text.len());
    let mut i = 0;
    let blank = |ch: char| if ch == '\n' { '\n' } else { ' ' };
    while i < c.len() {
        match c[i] {
            '/' if c.get(i + 1) == Some(&'/') => {
                while i < c.len() && c[i] != '\n' {
                    i += 1;
                }
            }
            '/' if c.get(i + 1) == Some(&'*') => {
                // Block comments nest in Rust.
                let mut level = 0;
                while i < c.len() {
                    if c[i] == '/' && c.get(i + 1) == Some(&'*') {
                        level += 1;
                        i += 2;
                    } else if c[i] == '*' && c.get(i + 1) == Some(&'/') {
                        level -= 1;
                        i += 2;
                        if level == 0 {
                            break;
                        }
                    } else {
                        out.push(blank(c[i]));
                        i += 1;
                    }
                }
            }
            'r' if matches!(c.get(i + 1), Some('"') | Some('#'))
                && (i == 0 || !(c[i - 1].is_alphanumeric() || c[i - 1] == '_')) =>
            {
                // A raw string r"..." or r#"..."#.
                let mut j = i + 1;
                let mut hashes = 0;
                while c.get(j) == Some(&'#') {
                    hashes += 1;
                    j += 1;
                }
                if c.get(j) != Some(&'"') {
                    out.push(c[i]);
                    i += 1;
                    continue;
                }
                out.push('"');
                i = j + 1;
                while i < c.len() {
                    if c[i] == '"' && (0..hashes).all(|h| c.get(i + 1 + h) == Some(&'#')) {
                        i += 1 + hashes;
                        break;
                    }
                    out.push(blank(c[i]));
                    i += 1;
                }
                out.push('"');
            }
            '"' => {
                out.push('"');
                i += 1;
                while i < c.len() && c[i] != '"' {
                    if c[i] == '\\' {
                        out.push(' ');
                        i += 1;
                    }
                    if i < c.len() {
                        out.push(blank(c[i]));
                        i += 1;
                    }
                }
                out.push('"');
                i += 1;
            }
            // A character literal ('x', '\n', '\u{..}'), not a lifetime ('a).
            '\'' if c.get(i + 2) == Some(&'\'') || c.get(i + 1) == Some(&'\\') => {
                out.push(' ');
                i += 1;
                while i < c.len() && c[i] != '\'' {
                    if c[i] == '\\' {
                        i += 1;
                    }
                    i += 1;
                }
                i += 1;
            }
            ch => {
                out.push(ch);
                i += 1;
            }
        }
    }
    out
}

#[derive(Debug, PartialEq)]
enum Token {
    Ident(String),
    PathSep,
    Open,
    Close,
    Comma,
    Other,
}

/// Identifiers, `::`, braces and commas, each with its line.
fn tokens(code: &str) -> Vec<(Token, usize)> {
    let c: Vec<char> = code.chars().collect();
    let mut out = Vec::new();
    let (mut i, mut line) = (0, 1);
    while i < c.len() {
        let ch = c[i];
        if ch == '\n' {
            line += 1;
            i += 1;
        } else if ch.is_whitespace() {
            i += 1;
        } else if ch.is_alphabetic() || ch == '_' {
            let start = i;
            while i < c.len() && (c[i].is_alphanumeric() || c[i] == '_') {
                i += 1;
            }
            out.push((Token::Ident(c[start..i].iter().collect()), line));
        } else if ch == ':' && c.get(i + 1) == Some(&':') {
            out.push((Token::PathSep, line));
            i += 2;
        } else {
            out.push((
                match ch {
                    '{' => Token::Open,
                    '}' => Token::Close,
                    ',' => Token::Comma,
                    _ => Token::Other,
                },
                line,
            ));
            i += 1;
        }
    }
    out
}

/// The names that `tokens[at..]` makes children of the crate root: one identifier, or the first
/// identifier of each item of a `{..}` group.
fn first_segments(tokens: &[(Token, usize)], at: usize) -> Vec<String> {
    match tokens.get(at) {
        Some((Token::Ident(name), _)) => vec![name.clone()],
        Some((Token::Open, _)) => {
            let mut names = Vec::new();
            let mut level = 0;
            let mut item_start = true;
            for (token, _) in &tokens[at..] {
                match token {
                    Token::Open => {
                        level += 1;
                        if level == 1 {
                            item_start = true;
                        }
                    }
                    Token::Close => {
                        level -= 1;
                        if level == 0 {
                            break;
                        }
                    }
                    Token::Comma if level == 1 => item_start = true,
                    Token::Ident(name) if level == 1 && item_start => {
                        names.push(name.clone());
                        item_start = false;
                    }
                    _ if level == 1 => item_start = false,
                    _ => {}
                }
            }
            names
        }
        _ => Vec::new(),
    }
}

/// The top-level module names that the file (at `file_depth` below the root) reaches through
/// `crate::` or a `super::` chain that climbs to the root, with the line of each.
fn root_references(code: &str, file_depth: usize) -> Vec<(String, usize)> {
    let tokens = tokens(code);
    let mut out = Vec::new();
    // Braces opened by `mod NAME {` (inline modules, e.g. `mod tests`) deepen `super`.
    let mut braces: Vec<bool> = Vec::new();
    for (k, (token, line)) in tokens.iter().enumerate() {
        match token {
            Token::Open => {
                let inline_mod = k >= 2
                    && matches!(&tokens[k - 2].0, Token::Ident(m) if m == "mod")
                    && matches!(tokens[k - 1].0, Token::Ident(_));
                braces.push(inline_mod);
            }
            Token::Close => {
                braces.pop();
            }
            // `crate::X` and `crate::{X, ..}` (`$crate::X` in a macro too).
            Token::Ident(word)
                if word == "crate"
                    && tokens.get(k + 1).map(|t| &t.0) == Some(&Token::PathSep)
                    && (k == 0 || tokens[k - 1].0 != Token::PathSep) =>
            {
                let names = first_segments(&tokens, k + 2);
                out.extend(names.into_iter().map(|n| (n, *line)));
            }
            // A chain is counted from its first `super`.
            Token::Ident(word)
                if word == "super" && !(k > 0 && tokens[k - 1].0 == Token::PathSep) =>
            {
                let mut climbs = 0;
                let mut at = k;
                while matches!(&tokens.get(at).map(|t| &t.0), Some(Token::Ident(s)) if s == "super")
                    && tokens.get(at + 1).map(|t| &t.0) == Some(&Token::PathSep)
                {
                    climbs += 1;
                    at += 2;
                }
                let here = file_depth + braces.iter().filter(|m| **m).count();
                if climbs >= here {
                    out.extend(first_segments(&tokens, at).into_iter().map(|n| (n, *line)));
                }
            }
            _ => {}
        }
    }
    out
}

/// The graph of the top-level modules of `src` (crate roots `roots`), with where each edge is seen.
fn module_graph(src: &Path, roots: &[&str]) -> Graph {
    let modules = top_level_modules(src, roots);
    let mut graph: Graph = modules
        .keys()
        .map(|m| (m.clone(), BTreeMap::new()))
        .collect();
    for (module, files) in &modules {
        for file in files {
            let text = std::fs::read_to_string(file).expect("source is readable");
            for (name, line) in root_references(&code_only(&text), depth(src, file)) {
                if name != *module && modules.contains_key(&name) {
                    graph
                        .get_mut(module)
                        .expect("listed")
                        .entry(name)
                        .or_insert_with(|| (file.clone(), line));
                }
            }
        }
    }
    graph
}

/// A cycle of the graph, as the modules along it (the first repeated at the end), if there is one.
fn find_cycle(graph: &Graph) -> Option<Vec<String>> {
    #[derive(Clone, Copy, PartialEq)]
    enum Mark {
        New,
        OnPath,
        Done,
    }
    fn visit(
        node: &str,
        graph: &Graph,
        marks: &mut BTreeMap<String, Mark>,
        path: &mut Vec<String>,
    ) -> Option<Vec<String>> {
        marks.insert(node.to_string(), Mark::OnPath);
        path.push(node.to_string());
        for next in graph[node].keys() {
            match marks[next.as_str()] {
                Mark::OnPath => {
                    let from = path.iter().position(|m| m == next).expect("on the path");
                    let mut cycle = path[from..].to_vec();
                    cycle.push(next.clone());
                    return Some(cycle);
                }
                Mark::New => {
                    if let Some(c) = visit(next, graph, marks, path) {
                        return Some(c);
                    }
                }
                Mark::Done => {}
            }
        }
        path.pop();
        marks.insert(node.to_string(), Mark::Done);
        None
    }
    let mut marks: BTreeMap<String, Mark> = graph.keys().map(|m| (m.clone(), Mark::New)).collect();
    for node in graph.keys() {
        if marks[node.as_str()] == Mark::New {
            if let Some(c) = visit(node, graph, &mut marks, &mut Vec::new()) {
                return Some(c);
            }
        }
    }
    None
}

/// Fails naming the cycle, with the file and line of each of its imports, if `src` has one.
fn assert_acyclic(src: &Path, roots: &[&str]) -> Graph {
    let graph = module_graph(src, roots);
    if let Some(cycle) = find_cycle(&graph) {
        let edges: Vec<String> = cycle
            .windows(2)
            .map(|w| {
                let (file, line) = &graph[&w[0]][&w[1]];
                let file = file.strip_prefix(src).unwrap_or(file);
                format!("  {} -> {} (src/{}:{line})", w[0], w[1], file.display())
            })
            .collect();
        panic!(
            "the top-level modules of {} import each other in a cycle: {}\n{}\nmove what both need into a \
             module below them both",
            src.display(),
            cycle.join(" -> "),
            edges.join("\n")
        );
    }
    graph
}

/// The `src` folder of the workspace crate `name` (this one is `coilcal-cli`).
fn crate_src(name: &str) -> PathBuf {
    let this = Path::new(env!("CARGO_MANIFEST_DIR"));
    match this.parent() {
        Some(crates) if name != "coilcal-cli" => crates.join(name).join("src"),
        _ => this.join("src"),
    }
}

#[test]
fn cli_modules_import_each_other_in_no_cycle() {
    // The library (lib.rs) holds the command line; main.rs only calls it.
    let graph = assert_acyclic(&crate_src("coilcal-cli"), &["lib.rs", "main.rs"]);
    assert!(
        !graph.contains_key("main") && !graph.contains_key("lib"),
        "a crate root counted as a module: {graph:?}"
    );
    // The scan sees the imports (a graph without edges would pass whatever the sources said).
    assert!(
        graph["demo"].contains_key("cmd") && graph["cmd"].contains_key("common"),
        "the scan missed the demo's use of the commands or theirs of the shared helpers: {graph:?}"
    );
}

#[test]
fn library_modules_import_each_other_in_no_cycle() {
    let graph = assert_acyclic(&crate_src("coilcal"), &["lib.rs"]);
    // The scan sees the imports (a graph without edges would pass whatever the sources said).
    assert!(
        graph["io"].contains_key("types") && graph["calibrate"].contains_key("model"),
        "the scan missed io's use of the types or calibrate's of the models: {graph:?}"
    );
    // The simulator (the crate coilcal-sim) uses the estimators, so the library may not use it back:
    // it has no `sim` module, its manifest no dependency on coilcal-sim (a dev-dependency serves the
    // integration tests, doctests and examples), and no code under src/ names `coilcal_sim` (the unit
    // tests make their fixtures without it; doctests, in comments, may).
    assert!(
        !graph.contains_key("sim"),
        "the library has a `sim` module again; the simulator is the crate coilcal-sim ({graph:?})"
    );
    let manifest = crate_src("coilcal").with_file_name("Cargo.toml");
    let manifest: toml::Table = std::fs::read_to_string(&manifest)
        .expect("the library's Cargo.toml is readable")
        .parse()
        .expect("the library's Cargo.toml is TOML");
    let mut sections = vec![("dependencies".to_string(), manifest.get("dependencies"))];
    sections.push((
        "build-dependencies".into(),
        manifest.get("build-dependencies"),
    ));
    for (target, t) in manifest
        .get("target")
        .and_then(toml::Value::as_table)
        .into_iter()
        .flatten()
    {
        for kind in ["dependencies", "build-dependencies"] {
            sections.push((format!("target.{target}.{kind}"), t.get(kind)));
        }
    }
    let dependencies = manifest.get("dependencies").and_then(toml::Value::as_table);
    assert!(
        dependencies.is_some_and(|d| d.contains_key("nalgebra")),
        "the scan missed the library's [dependencies]: {manifest:?}"
    );
    for (section, table) in sections {
        let depends = table
            .and_then(toml::Value::as_table)
            .is_some_and(|t| t.contains_key("coilcal-sim"));
        assert!(
            !depends,
            "the library's [{section}] has coilcal-sim, which depends on the library (only a dev-dependency may)"
        );
    }
    let mut naming = Vec::new();
    for file in rust_files(&crate_src("coilcal")) {
        let text = std::fs::read_to_string(&file).expect("source is readable");
        if let Some((_, line)) = tokens(&code_only(&text))
            .into_iter()
            .find(|(t, _)| *t == Token::Ident("coilcal_sim".into()))
        {
            naming.push(format!("{}:{line}", file.display()));
        }
    }
    assert!(
        naming.is_empty(),
        "library code names coilcal_sim, which is above it: {naming:?}"
    );
}

#[test]
fn the_layer_check_finds_a_cycle_and_names_it() {
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path();
    std::fs::create_dir(src.join("b")).unwrap();
    std::fs::write(src.join("main.rs"), "mod a;\nmod b;\nmod c;\n").unwrap();
    std::fs::write(
        src.join("a.rs"),
        "// crate::c in a comment\nuse crate::{b::x, report};\nconst S: &str = \"crate::c\";\n",
    )
    .unwrap();
    std::fs::write(src.join("b/mod.rs"), "mod y;\npub fn x() {}\n").unwrap();
    std::fs::write(
        src.join("b/y.rs"),
        "fn f() { super::x(); super::super::c::z(); }\nmod tests { use super::super::x; }\n",
    )
    .unwrap();
    std::fs::write(src.join("c.rs"), "pub fn z() { crate::out!(); }\n").unwrap();
    let graph = module_graph(src, &["main.rs"]);
    let edges = |m: &str| graph[m].keys().cloned().collect::<Vec<_>>();
    assert_eq!(
        edges("a"),
        ["b"],
        "comments, strings and unknown names do not count"
    );
    assert_eq!(
        edges("b"),
        ["c"],
        "super chains count only when they reach the root"
    );
    assert!(edges("c").is_empty(), "a macro at the root is not a module");
    assert_eq!(find_cycle(&graph), None);
    std::fs::write(src.join("c.rs"), "use crate::a as _;\n").unwrap();
    let cycle = find_cycle(&module_graph(src, &["main.rs"])).expect("a -> b -> c -> a");
    assert_eq!(cycle, ["a", "b", "c", "a"]);
    let err = std::panic::catch_unwind(|| assert_acyclic(src, &["main.rs"])).unwrap_err();
    let message = err.downcast_ref::<String>().unwrap();
    assert!(message.contains("a -> b -> c -> a"), "{message}");
    assert!(message.contains("c.rs:1"), "{message}");
}
