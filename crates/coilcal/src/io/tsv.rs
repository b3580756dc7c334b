//! Generic tab-separated tables: reading with precise errors, number cells, atomic writing, and
//! round-trip number formatting.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use std::io::Write;

use super::{FileError, Outputs, Staging};

/// One data row of a [`Table`].
#[derive(Debug, Clone, PartialEq)]
pub struct Row {
    /// 1-based line of the row in the file (comments and blank lines counted).
    pub line: usize,
    /// The byte ranges of the cells in the table's text, trimmed of surrounding spaces; exactly one per
    /// column. Read them with [`Table::text`]. (Ranges, not `String`s: a table of 10^5 rows × 25
    /// columns would otherwise be 2.5 million allocations, several times the file's size.)
    pub cells: Vec<std::ops::Range<usize>>,
}

/// A tab-separated table as read from a file: header names and data rows, checked for shape
/// (no duplicate or empty column names, every row as long as the header).
#[derive(Debug, Clone, PartialEq)]
pub struct Table {
    /// The file it was read from; used in errors.
    pub path: PathBuf,
    /// 1-based line of the header row.
    pub header_line: usize,
    /// Column names, in file order.
    pub columns: Vec<String>,
    /// Data rows, in file order.
    pub rows: Vec<Row>,
    /// The text the table was parsed from; the cells are ranges of it.
    source: String,
}

/// Reads a file as UTF-8 text (BOM removed), with errors that name the file.
pub fn read_text(path: &Path) -> Result<String, FileError> {
    let bytes = match read_input(path) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Err(FileError::from_io(path, "read", &e).with_message("file not found"))
        }
        Err(e) => return Err(FileError::from_io(path, "read", &e)),
    };
    decode_text(path, bytes)
}

/// The bytes of an input file; a character or block device (e.g. `/dev/zero`, also behind a
/// symbolic link), which would be read without end, is refused as not a file (a pipe or FIFO,
/// which ends, is read).
pub(crate) fn read_input(path: &Path) -> std::io::Result<Vec<u8>> {
    check_not_device(path)?;
    std::fs::read(path)
}

/// An error for a character or block device (reading one would not end, or read a disk).
pub(crate) fn check_not_device(path: &Path) -> std::io::Result<()> {
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        let kind = std::fs::metadata(path)?.file_type();
        if kind.is_char_device() || kind.is_block_device() {
            return Err(std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                "a device, not a file: give the file itself",
            ));
        }
    }
    Ok(())
}

/// Decodes a file's bytes as UTF-8 text (BOM removed), exactly as the readers do; `path` is only used in
/// errors. UTF-16 and invalid UTF-8 are errors naming the line of the first bad byte.
pub fn decode_text(path: &Path, bytes: Vec<u8>) -> Result<String, FileError> {
    if bytes.starts_with(&[0xFF, 0xFE]) || bytes.starts_with(&[0xFE, 0xFF]) {
        return Err(
            FileError::new(path, "the file is UTF-16 encoded; expected UTF-8")
                .with_hint("save it again as UTF-8 (in most editors: Save As, encoding UTF-8)"),
        );
    }
    match String::from_utf8(bytes) {
        Ok(mut s) => {
            if s.starts_with('\u{feff}') {
                s.drain(..'\u{feff}'.len_utf8());
            }
            Ok(s)
        }
        Err(e) => {
            let at = e.utf8_error().valid_up_to();
            let bytes = e.as_bytes();
            let line = 1 + bytes[..at].iter().filter(|&&b| b == b'\n').count();
            let bad = bytes.get(at).copied().unwrap_or(0);
            Err(FileError::new(
                path,
                format!(
                    "not valid UTF-8 text: byte 0x{bad:02X} at byte offset {at} cannot start a UTF-8 character"
                ),
            )
            .at_line(line)
            .with_hint(
                "save the file as UTF-8 (it may be Latin-1/Windows-1252, e.g. from a spreadsheet export); \
                 names with accents or µ are the usual culprits",
            ))
        }
    }
}

impl FileError {
    pub(crate) fn with_message(mut self, message: impl Into<String>) -> Self {
        self.message = message.into();
        self
    }
}

fn is_skipped(line: &str) -> bool {
    let t = line.trim();
    t.is_empty() || t.starts_with('#')
}

/// Is this cell the missing-value marker `n/a` (case-insensitive)?
pub(crate) fn is_na(cell: &str) -> bool {
    cell.eq_ignore_ascii_case("n/a")
}

fn quote_list(names: &[String]) -> String {
    if names.is_empty() {
        return "none".to_string();
    }
    names
        .iter()
        .map(|n| format!("`{n}`"))
        .collect::<Vec<_>>()
        .join(", ")
}

impl Table {
    /// Reads and shape-checks a table; a table without data rows is an error.
    pub fn read(path: &Path) -> Result<Table, FileError> {
        Table::parse_nonempty(path, &read_text(path)?)
    }

    /// Like [`Table::read`], but a header without data rows is allowed.
    pub fn read_maybe_empty(path: &Path) -> Result<Table, FileError> {
        let text = read_text(path)?;
        Table::parse(path, &text)
    }

    /// Like [`Table::parse`], but a table without data rows is an error (what [`Table::read`] does).
    pub fn parse_nonempty(path: &Path, text: &str) -> Result<Table, FileError> {
        let t = Table::parse(path, text)?;
        if t.rows.is_empty() {
            return Err(FileError::new(path, "the table has a header row but no data rows")
                .at_line(t.header_line)
                .with_hint("add one row per record below the header (lines starting with `#` are comments)"));
        }
        Ok(t)
    }

    /// Parses table text; `path` is only used in errors.
    pub fn parse(path: &Path, text: &str) -> Result<Table, FileError> {
        let mut lines = text
            .split('\n')
            .enumerate()
            .map(|(i, l)| (i + 1, l.strip_suffix('\r').unwrap_or(l)))
            .filter(|(_, l)| !is_skipped(l));

        let Some((header_line, header)) = lines.next() else {
            return Err(FileError::new(
                path,
                "the file is empty: expected a tab-separated header row, then data rows",
            )
            .with_hint("see FORMATS.md for the columns this file needs"));
        };

        let mut columns: Vec<String> = header.split('\t').map(|c| c.trim().to_string()).collect();
        while columns.len() > 1 && columns.last().is_some_and(|c| c.is_empty()) {
            columns.pop();
        }
        if columns.len() == 1 {
            check_separator(path, header_line, &columns[0])?;
        }
        check_header_not_data(path, text, header_line, &columns)?;
        let mut seen: HashMap<&str, usize> = HashMap::new();
        for (i, c) in columns.iter().enumerate() {
            if c.is_empty() {
                return Err(FileError::new(path, "empty column name in the header")
                    .at_cell(header_line, i + 1, None)
                    .with_hint("give every column a name, or remove the extra tab"));
            }
            if let Some(&first) = seen.get(c.as_str()) {
                return Err(FileError::new(
                    path,
                    format!(
                        "duplicate column name `{c}` (columns {} and {}); column names must be unique",
                        first + 1,
                        i + 1
                    ),
                )
                .at_cell(header_line, i + 1, Some(c))
                .with_hint("rename or remove one of the two columns"));
            }
            seen.insert(c, i);
        }

        let mut rows = Vec::new();
        for (line, l) in lines {
            let mut cells: Vec<std::ops::Range<usize>> = l
                .split('\t')
                .map(|c| {
                    let c = c.trim();
                    // `c` is a slice of `text`, so its offset is a pointer difference.
                    let start = c.as_ptr() as usize - text.as_ptr() as usize;
                    start..start + c.len()
                })
                .collect();
            while cells.len() > columns.len() && cells.last().is_some_and(|c| c.is_empty()) {
                cells.pop();
            }
            if cells.len() != columns.len() {
                let msg = format!(
                    "this row has {} fields but the header (line {header_line}) has {} columns",
                    cells.len(),
                    columns.len()
                );
                let hint = if cells.len() == 1 && (l.contains(',') || l.contains(';')) {
                    "fields must be separated by tabs, not commas or semicolons"
                } else if cells.len() < columns.len() {
                    "fill in every column (write `n/a` where a value may be missing); check for spaces typed instead of tabs"
                } else {
                    "remove the extra fields, or add their column names to the header"
                };
                return Err(FileError::new(path, msg).at_line(line).with_hint(hint));
            }
            rows.push(Row { line, cells });
        }

        Ok(Table {
            path: path.to_path_buf(),
            header_line,
            columns,
            rows,
            source: text.to_string(),
        })
    }

    /// The index of the column named `name` (case-sensitive), if present.
    pub fn column(&self, name: &str) -> Option<usize> {
        self.columns.iter().position(|c| c == name)
    }

    /// The index of the required column `name`, or an error listing the columns found.
    pub fn require(&self, name: &str) -> Result<usize, FileError> {
        self.require_all(&[name]).map(|v| v[0])
    }

    /// The indices of all the required columns `names`, or one error naming every missing one and
    /// listing the columns found.
    pub fn require_all(&self, names: &[&str]) -> Result<Vec<usize>, FileError> {
        let missing: Vec<String> = names
            .iter()
            .filter(|n| self.column(n).is_none())
            .map(|n| n.to_string())
            .collect();
        if missing.is_empty() {
            return Ok(names.iter().filter_map(|n| self.column(n)).collect());
        }
        let what = if missing.len() == 1 {
            format!("missing required column {}", quote_list(&missing))
        } else {
            format!("missing required columns {}", quote_list(&missing))
        };
        let mut hint = String::from("add the missing columns to the header (tab-separated)");
        let near: Vec<String> = missing
            .iter()
            .filter_map(|m| {
                self.columns
                    .iter()
                    .find(|c| c.eq_ignore_ascii_case(m))
                    .map(|c| format!("`{c}` for `{m}`"))
            })
            .collect();
        if !near.is_empty() {
            hint = format!("column names are case-sensitive: found {}", near.join(", "));
        }
        Err(FileError::new(
            &self.path,
            format!("{what}; found columns {}", quote_list(&self.columns)),
        )
        .at_line(self.header_line)
        .with_hint(hint))
    }

    /// The trimmed text of a cell (`""` if out of range).
    pub fn text(&self, row: usize, col: usize) -> &str {
        self.rows
            .get(row)
            .and_then(|r| r.cells.get(col))
            .and_then(|span| self.source.get(span.clone()))
            .unwrap_or("")
    }

    /// An error placed at a cell (row index into `rows`, 0-based column index).
    pub fn cell_error(&self, row: usize, col: usize, message: impl Into<String>) -> FileError {
        let line = self.rows.get(row).map_or(self.header_line, |r| r.line);
        FileError::new(&self.path, message).at_cell(
            line,
            col + 1,
            self.columns.get(col).map(|s| s.as_str()),
        )
    }

    /// An error placed at a data row (row index into `rows`).
    pub fn row_error(&self, row: usize, message: impl Into<String>) -> FileError {
        let line = self.rows.get(row).map_or(self.header_line, |r| r.line);
        FileError::new(&self.path, message).at_line(line)
    }

    /// The finite number in a cell; `n/a`, NaN, infinities and non-numbers are errors naming the cell.
    pub fn number(&self, row: usize, col: usize) -> Result<f64, FileError> {
        // With `na_ok == false`, `parse_cell` never returns `Ok(None)`.
        self.parse_cell(row, col, false)?
            .ok_or_else(|| self.cell_error(row, col, "a value is required in this column"))
    }

    /// The finite number in a cell, or `None` for `n/a`; NaN, infinities and non-numbers are errors.
    pub fn optional_number(&self, row: usize, col: usize) -> Result<Option<f64>, FileError> {
        self.parse_cell(row, col, true)
    }

    fn parse_cell(&self, row: usize, col: usize, na_ok: bool) -> Result<Option<f64>, FileError> {
        if row >= self.rows.len() || col >= self.columns.len() {
            return Err(self.cell_error(row, col, "no such cell"));
        }
        let s = self.text(row, col);
        let expected = if na_ok {
            "expected a decimal or scientific number such as 1e-9, or `n/a` if missing"
        } else {
            "expected a decimal or scientific number such as 1e-9"
        };
        if is_na(s) {
            if na_ok {
                return Ok(None);
            }
            return Err(self
                .cell_error(
                    row,
                    col,
                    format!("`{s}`: a value is required in this column"),
                )
                .with_hint(format!(
                    "column `{}` may not have missing values; {expected}, or remove the row",
                    self.columns[col]
                )));
        }
        if s.is_empty() {
            let hint = if na_ok {
                "write `n/a` for a missing value"
            } else {
                "fill in the value, or remove the row"
            };
            return Err(self
                .cell_error(row, col, format!("empty cell; {expected}"))
                .with_hint(hint));
        }
        match s.parse::<f64>() {
            Ok(x) if x.is_finite() => Ok(Some(x)),
            Ok(_) => {
                let hint = if na_ok {
                    "write `n/a` for a missing value"
                } else {
                    "every value in this column must be a finite number"
                };
                Err(self
                    .cell_error(
                        row,
                        col,
                        format!("`{s}` is not a finite number (NaN and infinities are not allowed); {expected}"),
                    )
                    .with_hint(hint))
            }
            Err(_) => {
                let mut e = self.cell_error(row, col, format!("`{s}` is not a number; {expected}"));
                let hint = if s.contains(',') && s.replace(',', ".").parse::<f64>().is_ok() {
                    Some("use a point as the decimal separator (`1.5`, not `1,5`)".to_string())
                } else if s.split_whitespace().count() > 1 {
                    Some(
                        "a cell holds one number; separate columns with tabs, not spaces"
                            .to_string(),
                    )
                } else if s
                    .trim_end_matches(|c: char| c.is_alphabetic() || c == 'µ')
                    .parse::<f64>()
                    .is_ok()
                {
                    Some(
                        "write plain SI numbers without units (metres, tesla, ampere, volt): e.g. 0.012, not 12mm"
                            .to_string(),
                    )
                } else {
                    Some(format!(
                        "correct the value in column `{}`: plain SI numbers with a point as the decimal separator{}",
                        self.columns[col],
                        if na_ok { ", or `n/a` if missing" } else { "" }
                    ))
                };
                if let Some(h) = hint {
                    e = e.with_hint(h);
                }
                Err(e)
            }
        }
    }

    /// Checks that the column `col` has no repeated values (e.g. channel names), and no empty or `n/a` ones.
    pub fn unique_names(&self, col: usize, what: &str) -> Result<Vec<String>, FileError> {
        let mut seen: HashMap<&str, usize> = HashMap::new();
        let mut out = Vec::with_capacity(self.rows.len());
        for i in 0..self.rows.len() {
            let s = self.text(i, col);
            if s.is_empty() || is_na(s) {
                return Err(self
                    .cell_error(
                        i,
                        col,
                        if s.is_empty() {
                            format!("missing {what} name (empty cell); every row needs one")
                        } else {
                            format!("missing {what} name (`{s}`); every row needs one")
                        },
                    )
                    .with_hint(format!("give this row a unique {what} name")));
            }
            if let Some(&first) = seen.get(s) {
                return Err(self
                    .cell_error(
                        i,
                        col,
                        format!(
                            "duplicate {what} `{s}`: already on line {}; {what} names must be unique",
                            self.rows[first].line
                        ),
                    )
                    .with_hint("rename or remove one of the two rows"));
            }
            seen.insert(s, i);
            out.push(s.to_string());
        }
        Ok(out)
    }
}

/// Refuses a "header" whose cells are all numbers: every table has named columns, so the header is
/// missing, most often because it was written as a comment (`numpy.savetxt(..., header="x\ty\tz")`
/// writes `# x\ty\tz`). The error names the commented-out line when there is one.
fn check_header_not_data(
    path: &Path,
    text: &str,
    header_line: usize,
    columns: &[String],
) -> Result<(), FileError> {
    let numeric = |c: &str| is_na(c) || c.parse::<f64>().is_ok();
    if !columns.iter().all(|c| numeric(c)) {
        return Ok(());
    }
    // The last comment line before the first data line, if its cells could be the column names.
    let commented = text
        .split('\n')
        .take(header_line - 1)
        .enumerate()
        .filter_map(|(i, l)| {
            let t = l.trim().strip_prefix('#')?.trim();
            let cells: Vec<&str> = t.split('\t').map(str::trim).collect();
            (cells.len() == columns.len() && !cells.iter().any(|c| numeric(c) || c.is_empty()))
                .then(|| (i + 1, t.to_string()))
        })
        .last();
    Err(match commented {
        Some((line, names)) => FileError::new(
            path,
            format!(
                "the header row is commented out: line {line} `# {names}` names the columns, but lines \
                 starting with `#` are comments, and the first uncommented line, line {header_line}, \
                 holds numbers"
            ),
        )
        .at_line(line)
        .with_hint(
            "remove the `#` (and the space after it) from the header line; with numpy, write the file \
             with `numpy.savetxt(path, data, delimiter=\"\\t\", header=\"...\", comments=\"\")`",
        ),
        None => FileError::new(
            path,
            format!(
                "the first row holds numbers, not column names: the header row is missing (line {header_line})"
            ),
        )
        .at_line(header_line)
        .with_hint("add a header row of tab-separated column names above the data (see FORMATS.md)"),
    })
}

fn check_separator(path: &Path, line: usize, header: &str) -> Result<(), FileError> {
    let kind = if header.contains(',') {
        "comma"
    } else if header.contains(';') {
        "semicolon"
    } else if header.split_whitespace().count() > 1 {
        "space"
    } else {
        return Ok(());
    };
    Err(FileError::new(
        path,
        format!("the header has no tabs and looks {kind}-separated; coilcal tables are tab-separated"),
    )
    .at_line(line)
    .with_hint(match kind {
        "space" => "separate columns with tab characters (e.g. `sed -E 's/ +/\\t/g'`), or export from a spreadsheet as \"Tab delimited text\"",
        _ => "convert it, e.g. `tr ',' '\\t' < in.csv > out.tsv` (if no field contains the separator), or export from the spreadsheet as \"Tab delimited text\"",
    }))
}

/// Writes a table atomically: the header, then one line per row, tab-separated, `\n` line ends.
///
/// Errors, instead of writing a file that would not read back, when a row's length differs from the
/// header's, a cell holds a tab or line break, a header name is empty or repeated, or the first cell of a
/// line would make it a comment (`#...`) or blank.
pub fn write_table(path: &Path, header: &[String], rows: &[Vec<String>]) -> Result<(), FileError> {
    Outputs::atomically(|tx| tx.stage_table(path, header, rows))
}

/// Why `header` cannot head a table that reads back (empty or repeated names), in the words of
/// [`write_table`].
fn check_header(header: &[String]) -> Result<(), String> {
    if header.is_empty() {
        return Err("the table has no columns".into());
    }
    let mut seen = std::collections::HashSet::new();
    for h in header {
        if h.trim().is_empty() {
            return Err("a column name is empty".into());
        }
        if !seen.insert(h.as_str()) {
            return Err(format!("the column name `{h}` appears twice"));
        }
    }
    Ok(())
}

/// Why line `i` (0: the header) would not read back as `row` under `header` (see [`write_table`]).
fn check_row(header: &[String], i: usize, row: &[String]) -> Result<(), String> {
    let what = if i == 0 {
        "the header".to_string()
    } else {
        format!("row {i}")
    };
    if row.len() != header.len() {
        return Err(format!(
            "{what} has {} cells but the header has {}",
            row.len(),
            header.len()
        ));
    }
    for (j, c) in row.iter().enumerate() {
        check_cell(&what, &header[j], c)?;
    }
    if is_skipped(&row.join("\t")) {
        return Err(format!(
            "{what} would read back as a comment or blank line (first cell `{}`)",
            row[0]
        ));
    }
    Ok(())
}

/// Why cell `c` of `column` (in `what`: the header, row i) would not read back as itself.
fn check_cell(what: &str, column: &str, c: &str) -> Result<(), String> {
    if c.contains(['\t', '\n', '\r']) {
        return Err(format!(
            "{what}, column `{column}`: `{}` contains a tab or line break",
            c.escape_debug()
        ));
    }
    if c.trim() != c {
        return Err(format!(
            "{what}, column `{column}`: `{c}` has leading or trailing spaces, which would be lost"
        ));
    }
    Ok(())
}

/// The line of a grid row (see [`Outputs::stage_grid`]): `name`, then each value as
/// [`crate::num::fmt_num`] writes it (`n/a` for none), tab-separated, checked as [`check_row`]
/// checks a row (a number's cell holds no tab, space or line break, so only the name's is looked
/// at).
fn grid_line(
    header: &[String],
    i: usize,
    name: &str,
    values: &[Option<f64>],
) -> Result<String, String> {
    let what = || format!("row {i}");
    if values.len() + 1 != header.len() {
        return Err(format!(
            "{} has {} cells but the header has {}",
            what(),
            values.len() + 1,
            header.len()
        ));
    }
    check_cell(&what(), &header[0], name)?;
    let mut line = String::with_capacity(name.len() + 1 + 24 * values.len());
    line.push_str(name);
    for v in values {
        line.push('\t');
        match v {
            Some(x) => crate::num::push_num(&mut line, *x),
            None => line.push_str("n/a"),
        }
    }
    if is_skipped(&line) {
        return Err(format!(
            "{} would read back as a comment or blank line (first cell `{name}`)",
            what()
        ));
    }
    line.push('\n');
    Ok(line)
}

/// A table written row by row into a staged output ([`Outputs::open_table`]), so that a long one
/// is never held in memory.
#[derive(Debug)]
pub struct TableWriter {
    staging: Staging,
    header: Vec<String>,
    rows: usize,
}

impl TableWriter {
    /// Writes one row (checked as [`write_table`] checks them).
    pub fn row(&mut self, row: &[String]) -> Result<(), FileError> {
        let path = self.staging.path().to_path_buf();
        check_row(&self.header, self.rows + 1, row)
            .map_err(|m| FileError::new(&path, format!("cannot write: {m}")))?;
        writeln!(self.staging, "{}", row.join("\t"))
            .map_err(|e| FileError::from_io(&path, "write", &e))?;
        self.rows += 1;
        Ok(())
    }
}

impl Outputs {
    /// Stages a table (see [`write_table`]) in this transaction.
    pub fn stage_table(
        &mut self,
        path: &Path,
        header: &[String],
        rows: &[Vec<String>],
    ) -> Result<(), FileError> {
        let refuse = |m: String| FileError::new(path, format!("cannot write: {m}"));
        check_header(header).map_err(refuse)?;
        for (i, row) in std::iter::once(header)
            .chain(rows.iter().map(|r| r.as_slice()))
            .enumerate()
        {
            check_row(header, i, row).map_err(refuse)?;
        }
        self.stage(path, |w| {
            writeln!(w, "{}", header.join("\t"))?;
            for row in rows {
                writeln!(w, "{}", row.join("\t"))?;
            }
            Ok(())
        })
    }

    /// Stages a table whose rows are a name and numbers (`responses.tsv` and its sidecars): row i is
    /// `names[i]` and `values[i]` as [`crate::num::fmt_num`] writes them (`n/a` for `None`), the
    /// bytes [`stage_table`](Self::stage_table) would write for those cells, with its checks. The
    /// rows are formatted in parallel, each straight into its line.
    pub fn stage_grid(
        &mut self,
        path: &Path,
        header: &[String],
        names: &[String],
        values: &[Vec<Option<f64>>],
    ) -> Result<(), FileError> {
        use rayon::prelude::*;
        let refuse = |m: String| FileError::new(path, format!("cannot write: {m}"));
        check_header(header).map_err(refuse)?;
        check_row(header, 0, header).map_err(refuse)?;
        let lines: Vec<Result<String, String>> = names
            .par_iter()
            .zip(values)
            .enumerate()
            .map(|(i, (name, row))| grid_line(header, i + 1, name, row))
            .collect();
        // The first bad row in file order, as stage_table reports it.
        let lines: Vec<String> = lines
            .into_iter()
            .collect::<Result<_, _>>()
            .map_err(refuse)?;
        self.stage(path, |w| {
            writeln!(w, "{}", header.join("\t"))?;
            for line in &lines {
                w.write_all(line.as_bytes())?;
            }
            Ok(())
        })
    }

    /// Opens a table with `header` to be written row by row ([`TableWriter::row`]), then
    /// [`close_table`](Self::close_table)d into this transaction.
    pub fn open_table(&mut self, path: &Path, header: &[String]) -> Result<TableWriter, FileError> {
        let refuse = |m: String| FileError::new(path, format!("cannot write: {m}"));
        check_header(header).map_err(refuse)?;
        check_row(header, 0, header).map_err(refuse)?;
        let mut staging = self.open(path)?;
        writeln!(staging, "{}", header.join("\t"))
            .map_err(|e| FileError::from_io(path, "write", &e))?;
        Ok(TableWriter {
            staging,
            header: header.to_vec(),
            rows: 0,
        })
    }

    /// Stages a table written with [`open_table`](Self::open_table).
    pub fn close_table(&mut self, table: TableWriter) -> Result<(), FileError> {
        self.close(table.staging)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::num::fmt_num;
    use proptest::prelude::*;

    fn write(dir: &tempfile::TempDir, name: &str, content: &[u8]) -> PathBuf {
        let p = dir.path().join(name);
        std::fs::write(&p, content).unwrap();
        p
    }

    fn cell(e: &FileError) -> (usize, usize, Option<String>) {
        match &e.location {
            Some(crate::error::Location::Cell { line, column, name }) => {
                (*line, *column, name.clone())
            }
            other => panic!("expected a cell location, got {other:?} in {e}"),
        }
    }

    fn line(e: &FileError) -> usize {
        match &e.location {
            Some(crate::error::Location::Line(l)) => *l,
            other => panic!("expected a line location, got {other:?} in {e}"),
        }
    }

    proptest! {
        #[test]
        fn fmt_num_round_trips_through_table(xs in proptest::collection::vec(any::<f64>(), 1..20)) {
            let dir = tempfile::tempdir().unwrap();
            let p = dir.path().join("t.tsv");
            let xs: Vec<f64> = xs.into_iter().filter(|x| x.is_finite()).collect();
            prop_assume!(!xs.is_empty());
            let rows: Vec<Vec<String>> = xs.iter().map(|&x| vec![fmt_num(x)]).collect();
            write_table(&p, &["v".to_string()], &rows).unwrap();
            let t = Table::read(&p).unwrap();
            for (i, &x) in xs.iter().enumerate() {
                prop_assert_eq!(t.number(i, 0).unwrap().to_bits(), x.to_bits());
            }
        }
    }

    #[test]
    fn reads_bom_crlf_comments_blank_lines_and_trailing_tabs() {
        let dir = tempfile::tempdir().unwrap();
        let p = write(
            &dir,
            "t.tsv",
            "\u{feff}# a comment\r\n\r\na\tb\t\r\n  # indented comment\r\n1\t 2 \r\n\r\n3\t4\t\t\r\n".as_bytes(),
        );
        let t = Table::read(&p).unwrap();
        assert_eq!(t.columns, vec!["a", "b"]);
        assert_eq!(t.header_line, 3);
        assert_eq!(t.rows.len(), 2);
        assert_eq!(t.rows[0].line, 5);
        assert_eq!(t.rows[1].line, 7);
        assert_eq!(t.text(0, 1), "2");
        assert_eq!(t.number(1, 0).unwrap(), 3.0);
        assert_eq!(t.column("b"), Some(1));
        assert_eq!(t.column("B"), None);
        assert_eq!(t.text(9, 9), "");
    }

    #[test]
    fn number_errors_name_the_cell() {
        let dir = tempfile::tempdir().unwrap();
        let p = write(
            &dir,
            "n.tsv",
            b"a\tnx\n1\tabc\n1\tNaN\n1\tinf\n1\tnan\n1\tInfinity\n1\tn/a\n1\t\n1\t1,5\n1\t12mm\n1\t-Infinity\n",
        );
        let t = Table::read(&p).unwrap();
        let e = t.number(0, 1).unwrap_err();
        assert_eq!(cell(&e), (2, 2, Some("nx".into())));
        assert!(e.message.contains("`abc` is not a number"), "{e}");
        assert!(
            e.to_string()
                .starts_with(&format!("{}:2:2 (column `nx`): ", p.display())),
            "{e}"
        );
        for row in 1..=4 {
            let e = t.number(row, 1).unwrap_err();
            assert_eq!(cell(&e).0, row + 2);
            assert!(e.message.contains("not a finite number"), "{e}");
            let e = t.optional_number(row, 1).unwrap_err();
            assert!(e.message.contains("not a finite number"), "{e}");
        }
        let e = t.optional_number(9, 1).unwrap_err();
        assert!(e.message.contains("not a finite number"), "{e}");
        let e = t.number(5, 1).unwrap_err();
        assert_eq!(cell(&e), (7, 2, Some("nx".into())));
        assert!(e.message.contains("value is required"), "{e}");
        assert_eq!(t.optional_number(5, 1).unwrap(), None);
        let e = t.optional_number(6, 1).unwrap_err();
        assert!(e.message.contains("empty cell"), "{e}");
        assert!(e.hint.unwrap().contains("n/a"));
        let e = t.number(7, 1).unwrap_err();
        assert!(e.hint.unwrap().contains("decimal separator"));
        let e = t.number(8, 1).unwrap_err();
        assert!(e.hint.unwrap().contains("without units"));
        assert!(t.number(99, 0).is_err());
    }

    #[test]
    fn ragged_rows_say_counts() {
        let dir = tempfile::tempdir().unwrap();
        let p = write(&dir, "r.tsv", b"a\tb\tc\n1\t2\t3\n# c\n1\t2\n");
        let e = Table::read(&p).unwrap_err();
        assert_eq!(line(&e), 4);
        assert!(
            e.message.contains("2 fields") && e.message.contains("3 columns"),
            "{e}"
        );
        let p = write(&dir, "r2.tsv", b"a\tb\n1\t2\t3\n");
        let e = Table::read(&p).unwrap_err();
        assert_eq!(line(&e), 2);
        assert!(
            e.message.contains("3 fields") && e.message.contains("2 columns"),
            "{e}"
        );
    }

    #[test]
    fn missing_columns_listed() {
        let dir = tempfile::tempdir().unwrap();
        let p = write(&dir, "m.tsv", b"X\ty\n1\t2\n");
        let t = Table::read(&p).unwrap();
        let e = t.require_all(&["x", "y", "z"]).unwrap_err();
        assert_eq!(line(&e), 1);
        assert!(
            e.message.contains("missing required columns `x`, `z`"),
            "{e}"
        );
        assert!(e.message.contains("found columns `X`, `y`"), "{e}");
        assert!(e.hint.unwrap().contains("case-sensitive"));
        assert_eq!(t.require("y").unwrap(), 1);
    }

    #[test]
    fn duplicate_and_empty_column_names() {
        let dir = tempfile::tempdir().unwrap();
        let p = write(&dir, "d.tsv", b"# c\na\tb\ta\n1\t2\t3\n");
        let e = Table::read(&p).unwrap_err();
        assert_eq!(cell(&e), (2, 3, Some("a".into())));
        assert!(e.message.contains("duplicate column name `a`"), "{e}");
        let p = write(&dir, "e.tsv", b"a\t\tb\n1\t2\t3\n");
        let e = Table::read(&p).unwrap_err();
        assert_eq!(cell(&e), (1, 2, None));
        assert!(e.message.contains("empty column name"), "{e}");
    }

    #[test]
    fn empty_tables() {
        let dir = tempfile::tempdir().unwrap();
        let p = write(&dir, "h.tsv", b"a\tb\n# nothing\n\n");
        let e = Table::read(&p).unwrap_err();
        assert_eq!(line(&e), 1);
        assert!(e.message.contains("no data rows"), "{e}");
        assert!(Table::read_maybe_empty(&p).unwrap().rows.is_empty());
        for content in [&b""[..], b"# only a comment\n\n", b"\xEF\xBB\xBF"] {
            let p = write(&dir, "z.tsv", content);
            let e = Table::read(&p).unwrap_err();
            assert!(e.message.contains("empty"), "{e}");
            assert!(e.to_string().contains("z.tsv"));
        }
    }

    #[test]
    fn comma_semicolon_space_separated() {
        let dir = tempfile::tempdir().unwrap();
        for (content, word) in [
            (&b"x,y,z\n1,2,3\n"[..], "comma-separated"),
            (b"x;y;z\n1;2;3\n", "semicolon-separated"),
            (b"x y z\n1 2 3\n", "space-separated"),
        ] {
            let p = write(&dir, "c.csv", content);
            let e = Table::read(&p).unwrap_err();
            assert_eq!(line(&e), 1);
            assert!(e.message.contains(word), "{e}");
            assert!(
                e.message.contains("coilcal tables are tab-separated"),
                "{e}"
            );
            assert!(e.hint.unwrap().contains("Tab delimited"));
        }
        // A genuine single-column table is fine.
        let p = write(&dir, "one.tsv", b"channel\nS1\n");
        assert_eq!(Table::read(&p).unwrap().rows.len(), 1);
    }

    #[test]
    fn not_utf8_and_not_found() {
        let dir = tempfile::tempdir().unwrap();
        let p = write(&dir, "l1.tsv", b"a\tb\n1\t2\nS\xB5\t3\n");
        let e = Table::read(&p).unwrap_err();
        assert_eq!(line(&e), 3);
        assert!(e.message.contains("not valid UTF-8"), "{e}");
        assert!(e.message.contains("0xB5"), "{e}");
        let p = write(&dir, "u16.tsv", b"\xFF\xFEa\x00");
        let e = Table::read(&p).unwrap_err();
        assert!(e.message.contains("UTF-16"), "{e}");
        let p = dir.path().join("missing.tsv");
        let e = Table::read(&p).unwrap_err();
        assert_eq!(e.path, p);
        assert!(e.message.contains("not found"), "{e}");
        assert!(e.to_string().contains("missing.tsv"));
    }

    #[test]
    fn unique_names_reports_both_lines() {
        let dir = tempfile::tempdir().unwrap();
        let p = write(&dir, "u.tsv", b"channel\nA\nB\n\nA\n");
        let t = Table::read(&p).unwrap();
        let e = t.unique_names(0, "channel").unwrap_err();
        assert_eq!(cell(&e), (5, 1, Some("channel".into())));
        assert!(e.message.contains("duplicate channel `A`"), "{e}");
        assert!(e.message.contains("line 2"), "{e}");
    }

    #[test]
    fn write_table_refuses_unreadable_output() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("w.tsv");
        let h = |v: &[&str]| v.iter().map(|s| s.to_string()).collect::<Vec<_>>();
        assert!(write_table(&p, &h(&["a", "a"]), &[]).is_err());
        assert!(write_table(&p, &h(&["a", "b"]), &[h(&["1"])]).is_err());
        assert!(write_table(&p, &h(&["a"]), &[h(&["x\ty"])]).is_err());
        assert!(write_table(&p, &h(&["a"]), &[h(&["#1"])]).is_err());
        assert!(write_table(&p, &h(&["a"]), &[h(&[""])]).is_err());
        assert!(write_table(&p, &h(&["a"]), &[h(&[" x"])]).is_err());
        assert!(!p.exists());
        write_table(&p, &h(&["a", "b"]), &[h(&["1", "x y"])]).unwrap();
        assert_eq!(std::fs::read_to_string(&p).unwrap(), "a\tb\n1\tx y\n");
    }
}
