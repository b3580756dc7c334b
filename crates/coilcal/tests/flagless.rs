//! No message of the library names a command-line flag: the library serves the CLI and Python alike,
//! and each front-end says its options in its own words (`--lmax` on the command line, `lmax=` in
//! Python). Read from the sources: every line of `src/` before a file's first `#[cfg(test)]`, comments
//! left out, must hold no `--word`.

use std::path::{Path, PathBuf};

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).expect("src/ is readable") {
        let path = entry.expect("src/ entry").path();
        if path.is_dir() {
            rust_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

/// The places (file:line) where a line of library code outside comments names `--word`.
fn flags_named(src: &Path) -> Vec<String> {
    let mut files = Vec::new();
    rust_files(src, &mut files);
    files.sort();
    let mut found = Vec::new();
    for file in files {
        let text = std::fs::read_to_string(&file).expect("a readable source");
        let code = text.split("#[cfg(test)]").next().unwrap_or("");
        for (i, line) in code.lines().enumerate() {
            let line = line.trim_start();
            if line.starts_with("//") {
                continue;
            }
            let names_flag = line
                .match_indices("--")
                .any(|(at, _)| line[at + 2..].starts_with(|c: char| c.is_ascii_lowercase()));
            if names_flag {
                found.push(format!("{}:{}: {line}", file.display(), i + 1));
            }
        }
    }
    found
}

#[test]
fn no_library_message_names_a_flag() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let found = flags_named(&src);
    assert!(
        found.is_empty(),
        "library code naming a flag:\n{}",
        found.join("\n")
    );
}

#[test]
fn the_scan_finds_a_flag_in_a_message_and_not_in_a_comment() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(
        dir.path().join("a.rs"),
        "/// see --lmax\nfn f() -> String { \"lower --lmax\".into() }\n#[cfg(test)]\nmod t { const X: &str = \"--x\"; }\n",
    )
    .unwrap();
    let found = flags_named(dir.path());
    assert_eq!(found.len(), 1, "{found:?}");
    assert!(found[0].ends_with("a.rs:2: fn f() -> String { \"lower --lmax\".into() }"));
}
