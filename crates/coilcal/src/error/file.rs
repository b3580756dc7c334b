//! [`FileError`]: an error about a file that names the file, the place in it, what was found, what
//! was expected, and what to do.

use std::fmt;
use std::path::{Path, PathBuf};

/// Where in a file a [`FileError`] is.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Location {
    /// A cell of a table: `line` is the 1-based line in the file (comments and blank lines counted),
    /// `column` the 1-based field index, `name` the column's header name if known. For JSON files it is a
    /// 1-based line and character column, with no name.
    Cell {
        /// 1-based line in the file.
        line: usize,
        /// 1-based field index (tables) or character column (JSON).
        column: usize,
        /// The column's name, if known.
        name: Option<String>,
    },
    /// A whole line (1-based).
    Line(usize),
    /// A place in a JSON document, e.g. `coefficients[3][1]`.
    Json(String),
    /// A byte offset from the start of the file (0-based).
    Byte(u64),
}

/// An error about a file: names the file, where in it (line and column, or JSON path), what was found,
/// what was expected, and (in `hint`) what to do.
///
/// Displayed on one line, plus a second `  hint: ...` line when there is a hint, e.g.
/// ``mapping.tsv:12:4 (column `nx`): `abc` is not a number; expected ...``.
#[derive(Debug, Clone, PartialEq)]
pub struct FileError {
    /// The file concerned, as it was given.
    pub path: PathBuf,
    /// Where in the file, if the problem is at a particular place.
    pub location: Option<Location>,
    /// What was found and what was expected.
    pub message: String,
    /// What to do about it.
    pub hint: Option<String>,
    /// The check that refused the file, when the user may turn it off: each front-end says how in
    /// its own words ([`FileError::render`]).
    pub check: Option<Check>,
}

/// A check of a file that the user may turn off, for a file that is right and only looks wrong.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum Check {
    /// The plausibility of units ([`crate::io::units`]): positions in metres, coil fields in T/A.
    Units,
}

impl fmt::Display for Check {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Check::Units => f.write_str("the unit check"),
        }
    }
}

impl FileError {
    /// An error about the file `path`, at no particular place.
    pub fn new(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        FileError {
            path: path.into(),
            location: None,
            message: message.into(),
            hint: None,
            check: None,
        }
    }

    /// Places the error at a table cell: 1-based `line` in the file, 1-based `column` (field index),
    /// and the column's name if known.
    pub fn at_cell(mut self, line: usize, column: usize, name: Option<&str>) -> Self {
        self.location = Some(Location::Cell {
            line,
            column,
            name: name.map(str::to_owned),
        });
        self
    }

    /// Places the error at a 1-based line.
    pub fn at_line(mut self, line: usize) -> Self {
        self.location = Some(Location::Line(line));
        self
    }

    /// Places the error at a JSON path such as `coefficients[3][1]`.
    pub fn at_json(mut self, json_path: impl Into<String>) -> Self {
        self.location = Some(Location::Json(json_path.into()));
        self
    }

    /// Places the error at a 0-based byte offset.
    pub fn at_byte(mut self, offset: u64) -> Self {
        self.location = Some(Location::Byte(offset));
        self
    }

    /// Adds advice on what to do.
    pub fn with_hint(mut self, hint: impl Into<String>) -> Self {
        self.hint = Some(hint.into());
        self
    }

    /// Marks the error as made by `check`, which the user may turn off.
    pub fn by_check(mut self, check: Check) -> Self {
        self.check = Some(check);
        self
    }

    /// The error as [`Display`](fmt::Display) writes it, with `off` saying how to turn the check
    /// that made it off (e.g. a front-end's flag): `off(Check::Units)` = "pass --no-unit-check".
    /// The hint gains "; or OFF if the file is right".
    pub fn render(&self, off: impl Fn(Check) -> String) -> String {
        let mut s = self.place();
        s.push_str(": ");
        s.push_str(&self.message);
        match (&self.hint, self.check) {
            (Some(hint), Some(check)) => s.push_str(&format!(
                "\n  hint: {hint}; or {} if the file is right",
                off(check)
            )),
            (Some(hint), None) => s.push_str(&format!("\n  hint: {hint}")),
            (None, Some(check)) => {
                s.push_str(&format!("\n  hint: {} if the file is right", off(check)))
            }
            (None, None) => {}
        }
        s
    }

    /// The file and where in it: ``mapping.tsv:12:4 (column `nx`)``.
    fn place(&self) -> String {
        let mut s = self.path.display().to_string();
        match &self.location {
            None => {}
            Some(Location::Cell { line, column, name }) => {
                s.push_str(&format!(":{line}:{column}"));
                if let Some(name) = name {
                    s.push_str(&format!(" (column `{name}`)"));
                }
            }
            Some(Location::Line(line)) => s.push_str(&format!(":{line}")),
            Some(Location::Json(p)) => s.push_str(&format!(", at `{p}`")),
            Some(Location::Byte(b)) => s.push_str(&format!(", at byte {b}")),
        }
        s
    }

    /// An operating-system error while reading or writing `path` (`doing` is e.g. "read" or "write").
    pub fn from_io(path: &Path, doing: &str, e: &std::io::Error) -> Self {
        use std::io::ErrorKind;
        match e.kind() {
            ErrorKind::NotFound => {
                FileError::new(path, format!("cannot {doing}: file or folder not found"))
                    .with_hint(not_found_hint(path))
            }
            ErrorKind::PermissionDenied => {
                FileError::new(path, format!("cannot {doing}: permission denied"))
                    .with_hint("check the file's and folder's permissions")
            }
            _ => FileError::new(path, format!("cannot {doing}: {e}")),
        }
    }
}

fn not_found_hint(path: &Path) -> String {
    let mut hint = String::from("check the spelling of the path");
    if path.is_relative() {
        if let Ok(cwd) = std::env::current_dir() {
            hint.push_str(&format!(
                "; relative paths are taken from the current folder, `{}`",
                cwd.display()
            ));
        }
    }
    hint
}

impl fmt::Display for FileError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.render(|check| format!("turn {check} off")))
    }
}

impl std::error::Error for FileError {}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn display_cell_with_hint() {
        let e = FileError::new("mapping.tsv", "`abc` is not a number")
            .at_cell(12, 4, Some("nx"))
            .with_hint("fix it");
        assert_eq!(
            e.to_string(),
            "mapping.tsv:12:4 (column `nx`): `abc` is not a number\n  hint: fix it"
        );
    }

    #[test]
    fn display_other_locations() {
        let e = FileError::new("a.tsv", "m").at_line(3);
        assert_eq!(e.to_string(), "a.tsv:3: m");
        let e = FileError::new("model.json", "m").at_json("coefficients[3][1]");
        assert_eq!(e.to_string(), "model.json, at `coefficients[3][1]`: m");
        let e = FileError::new("x.bin", "m").at_byte(7);
        assert_eq!(e.to_string(), "x.bin, at byte 7: m");
        let e = FileError::new("x", "m");
        assert_eq!(e.to_string(), "x: m");
        let e = FileError::new("m.json", "m").at_cell(2, 5, None);
        assert_eq!(e.to_string(), "m.json:2:5: m");
    }
}
