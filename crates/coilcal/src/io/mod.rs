//! The file formats of `FORMATS.md`: tab-separated tables and `model.json`, read into and written
//! from the records of [`crate::types`] and the coil models.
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
//! - Numbers are written with [`fmt_num`](crate::num::fmt_num), which reads back bit for bit; every
//!   file is written with an [`Outputs`] transaction ([`write_atomic`] for one file), so a failed
//!   write never leaves a partial file behind, and a command with several outputs writes all of them
//!   or none.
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

use std::path::Path;

use crate::error::FileError;

pub use atomic::{file_id, remove_temporaries, same_file, write_atomic, FileId, Outputs, Staging};
pub use dipoles::{parse_dipoles, read_dipoles, write_dipoles};
pub use geometry_json::{
    geometry_text, parse_geometry, read_geometry, sniff_model_kind, write_geometry, CoilFitInfo,
    GeometryFile, GEOMETRY_FORMAT,
};
pub use model_json::{model_text, parse_model, read_model, write_model};
pub use raw::{
    parse_recording, read_recording, write_recording, write_recording_as, NpyDtype, NpyOrder,
};
pub use tables::{
    parse_calibration, parse_channels, parse_excitations, parse_mapping, parse_points,
    parse_responses, read_calibration, read_channels, read_excitations, read_frequency_response,
    read_mapping, read_points, read_responses, renormalised, sidecar_path, write_calibration,
    write_channels, write_excitations, write_mapping, write_responses,
};
pub use tsv::{decode_text, read_text, write_table, Row, Table, TableWriter};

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
