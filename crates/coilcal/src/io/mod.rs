//! The file formats of `FORMATS.md`: tab-separated tables and `model.json`.
//!
//! Conventions, the same for every table:
//!
//! - Tab-separated UTF-8 text, one header row, then one row per record. Lines whose first non-blank
//!   character is `#`, and blank lines, are ignored. A UTF-8 byte-order mark and CRLF line ends are accepted.
//!   Spaces around a cell are trimmed; empty cells after the last column (a trailing tab) are ignored.
//! - Numbers are decimal or scientific (`1e-9`) and must be finite; `n/a` marks a missing value and is
//!   accepted only where a value may be missing. `NaN`, `inf` and friends are always rejected.
//! - Column names are case-sensitive, order does not matter (except coil columns, whose order is the coil
//!   order), and unknown extra columns are ignored.
//! - Numbers are written with [`fmt_num`], which reads back bit for bit; every file is written with
//!   an [`Outputs`] transaction ([`write_atomic`] for one file), so a failed write never leaves a partial
//!   file behind, and a command with several outputs writes all of them or none.
//!
//! Every failure is a [`FileError`] that names the file, the place in it (line and column, or a JSON path),
//! what was found, what was expected, and usually what to do about it.

mod atomic;
mod dipoles;
pub mod export;
mod geometry_json;
mod model_json;
pub mod raw;
mod tables;
mod tsv;
pub mod units;

use std::fmt;
use std::path::{Path, PathBuf};

pub use atomic::{
    file_id, live_temporaries, remove_temporaries, same_file, write_atomic, FileId, Outputs,
    Staging,
};
pub use dipoles::{parse_dipoles, read_dipoles, write_dipoles, DipoleRow};
pub use geometry_json::{
    geometry_text, parse_geometry, read_geometry, sniff_model_kind, write_geometry, CoilFitInfo,
    GeometryFile, GEOMETRY_FORMAT,
};
pub use model_json::{
    model_text, parse_model, read_model, write_model, ModelErrorInfo, ModelFile, ModelFitInfo,
    ModelRefinementInfo, MODEL_BASIS, MODEL_FORMAT,
};
pub use raw::{
    parse_recording, read_recording, write_recording, write_recording_as, Drive, NpyDtype,
    NpyOrder, Recording,
};
pub use tables::{
    parse_calibration, parse_channels, parse_excitations, parse_mapping, parse_points,
    parse_responses, read_calibration, read_channels, read_excitations, read_mapping, read_points,
    read_responses, renormalised, sidecar_path, write_calibration, write_channels,
    write_excitations, write_mapping, write_responses, CalibrationRow, ChannelInfo, Excitations,
    Mapping, Responses,
};
pub(crate) use tsv::read_text;
pub use tsv::{decode_text, fmt_num, write_table, Row, Table, TableWriter};

/// The error for JSON that does not parse, at serde's line and column: "truncated" when the text ends
/// early (with `truncated_hint`), else "not valid JSON" (with a hint about commas and brackets).
pub fn json_syntax_error(path: &Path, e: &serde_json::Error, truncated_hint: &str) -> FileError {
    let full = e.to_string();
    let what = full
        .rfind(" at line ")
        .map_or(full.as_str(), |i| &full[..i])
        .to_string();
    let (msg, hint) = if e.classify() == serde_json::error::Category::Eof {
        (
            format!("the file is truncated: the JSON ends before it is complete ({what})"),
            truncated_hint,
        )
    } else {
        (
            format!("not valid JSON: {what}"),
            "if you edited the file by hand, check commas, brackets and quotes near this place",
        )
    };
    FileError::new(path, msg)
        .at_cell(e.line(), e.column(), None)
        .with_hint(hint)
}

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
    /// The plausibility of units ([`units`]): positions in metres, coil fields in T/A.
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

    /// The file and where in it: `mapping.tsv:12:4 (column `nx`)`.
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
