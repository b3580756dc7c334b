//! The tables of `FORMATS.md`: `mapping.tsv`, `excitations.tsv`, `responses.tsv` (with its `_sd`
//! sidecar), `channels.tsv`, `calibration.tsv` and `points.tsv`.

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};

use super::tsv::{is_na, read_text};
use super::{FileError, Outputs, Table};
use crate::num::fmt_num;
use crate::schema::{self, CALIBRATION_COLUMNS, GEOMETRY_COLUMNS};
use crate::types::{CalibrationRow, ChannelInfo, Excitations, Mapping, Responses};
use crate::Vec3;

fn inconsistent(path: &Path, what: impl std::fmt::Display) -> FileError {
    FileError::new(path, format!("cannot write: {what}"))
}

/// Reads three number cells as a vector.
fn vec3(t: &Table, row: usize, cols: &[usize]) -> Result<Vec3, FileError> {
    Ok(Vec3::new(
        t.number(row, cols[0])?,
        t.number(row, cols[1])?,
        t.number(row, cols[2])?,
    ))
}

/// Reads three optional number cells: all `n/a` → `None`, all numbers → `Some`, a mix is an error.
fn optional_vec3(t: &Table, row: usize, cols: &[usize]) -> Result<Option<Vec3>, FileError> {
    let v = [
        t.optional_number(row, cols[0])?,
        t.optional_number(row, cols[1])?,
        t.optional_number(row, cols[2])?,
    ];
    match v {
        [Some(a), Some(b), Some(c)] => Ok(Some(Vec3::new(a, b, c))),
        [None, None, None] => Ok(None),
        _ => {
            let names: Vec<&str> = cols.iter().map(|&c| t.columns[c].as_str()).collect();
            let missing = v.iter().position(Option::is_none).unwrap_or(0);
            Err(t
                .cell_error(
                    row,
                    cols[missing],
                    format!(
                        "`{}` is `n/a` but other components of ({}) are given; expected all three or none",
                        names[missing],
                        names.join(", ")
                    ),
                )
                .with_hint("fill in the missing component, or write `n/a` in all three"))
        }
    }
}

/// Renormalises an axis read from a table; a length off by more than 10 % is an error naming the row.
fn unit_axis(t: &Table, row: usize, n: Vec3) -> Result<Vec3, FileError> {
    let len = n.norm();
    if !(len.is_finite() && (len - 1.0).abs() <= 0.1) {
        return Err(t
            .row_error(
                row,
                format!(
                    "the axis (nx, ny, nz) = ({}, {}, {}) has length {len:.4}; expected a unit vector \
                     (lengths within 10 % of 1 are renormalised)",
                    fmt_num(n.x),
                    fmt_num(n.y),
                    fmt_num(n.z)
                ),
            )
            .with_hint(if len == 0.0 {
                "a zero axis has no direction; enter the sensitive axis of this reading"
            } else {
                "check for a typo or swapped columns; the axis is a direction, not a field value"
            }));
    }
    Ok(renormalised(n))
}

/// `n / |n|`, except within a few ulps of unit length, where `n` is kept as written so that written
/// unit axes read back bit for bit: how every reader renormalises an axis.
pub fn renormalised(n: Vec3) -> Vec3 {
    let len = n.norm();
    if (len - 1.0).abs() < 1e-15 {
        return n;
    }
    n / len
}

// ---------------------------------------------------------------------------------------------- mapping

/// Reads `mapping.tsv`. Columns `x y z nx ny nz` are required and `placement` optional; every other
/// column is a coil, in file order. No value may be `n/a`; axes are renormalised.
pub fn read_mapping(path: &Path) -> Result<Mapping, FileError> {
    parse_mapping(path, &read_text(path)?)
}

/// Parses the text of `mapping.tsv` (see [`read_mapping`]); `path` is only used in errors.
pub fn parse_mapping(path: &Path, text: &str) -> Result<Mapping, FileError> {
    let t = Table::parse_nonempty(path, text)?;
    let geo = t.require_all(&GEOMETRY_COLUMNS)?;
    let placement = t.column("placement");
    let coil_cols: Vec<usize> = (0..t.columns.len())
        .filter(|c| !geo.contains(c) && Some(*c) != placement)
        .collect();
    if coil_cols.is_empty() {
        return Err(FileError::new(
            path,
            format!(
                "no coil columns; found only {}",
                t.columns.iter().map(|c| format!("`{c}`")).collect::<Vec<_>>().join(", ")
            ),
        )
        .at_line(t.header_line)
        .with_hint("add one column per coil, named by the coil, holding the field along the axis per ampere (T/A)"));
    }
    let coils: Vec<String> = coil_cols.iter().map(|&c| t.columns[c].clone()).collect();
    let mut m = Mapping {
        positions: Vec::with_capacity(t.rows.len()),
        axes: Vec::with_capacity(t.rows.len()),
        placements: placement.map(|_| Vec::with_capacity(t.rows.len())),
        coils,
        values: Vec::with_capacity(t.rows.len()),
    };
    for row in 0..t.rows.len() {
        m.positions.push(vec3(&t, row, &geo[0..3])?);
        let n = vec3(&t, row, &geo[3..6])?;
        m.axes.push(unit_axis(&t, row, n)?);
        if let (Some(pc), Some(ps)) = (placement, m.placements.as_mut()) {
            let s = t.text(row, pc);
            if s.is_empty() {
                return Err(t
                    .cell_error(
                        row,
                        pc,
                        "empty placement; expected the name of the reference sensor's placement",
                    )
                    .with_hint(
                        "readings taken together at one placement share a name, e.g. `p1`",
                    ));
            }
            ps.push(s.to_string());
        }
        let vals = coil_cols
            .iter()
            .map(|&c| t.number(row, c))
            .collect::<Result<Vec<_>, _>>()?;
        m.values.push(vals);
    }
    // A coil column without a field (all 0) or with the same value at every reading cannot be a coil's
    // field read along changing axes: it would fit a model of nothing (an nRMSE of NaN %) or of a fill
    // value. Refused here, at its header cell.
    for (j, &c) in coil_cols.iter().enumerate() {
        let first = m.values[0][j];
        let constant = m.values.iter().all(|row| row[j] == first);
        if constant && (first == 0.0 || m.values.len() > 1) {
            let what = if first == 0.0 {
                "is 0 at every reading: the coil made no field".to_string()
            } else {
                format!(
                    "has the same value {} at all {} readings, which no coil field read along \
                     different axes and positions has",
                    fmt_num(first),
                    m.values.len()
                )
            };
            return Err(FileError::new(path, format!("coil column `{}` {what}", t.columns[c]))
                .at_cell(t.header_line, c + 1, Some(&t.columns[c]))
                .with_hint(
                    "check that the coil was connected and driven during the mapping and that the \
                     column holds its readings; remove the column to fit the other coils",
                ));
        }
    }
    Ok(m)
}

/// Writes `mapping.tsv`: `x y z nx ny nz [placement]` then the coils. Refuses non-finite values.
pub fn write_mapping(path: &Path, m: &Mapping) -> Result<(), FileError> {
    Outputs::atomically(|tx| tx.stage_mapping(path, m))
}

impl Outputs {
    /// Stages mapping.tsv (see [`write_mapping`]) in this transaction.
    pub fn stage_mapping(&mut self, path: &Path, m: &Mapping) -> Result<(), FileError> {
        let n = m.positions.len();
        if m.axes.len() != n || m.values.len() != n {
            return Err(inconsistent(
                path,
                format!(
                    "{n} positions, {} axes and {} value rows",
                    m.axes.len(),
                    m.values.len()
                ),
            ));
        }
        if let Some(p) = &m.placements {
            if p.len() != n {
                return Err(inconsistent(
                    path,
                    format!("{n} readings but {} placements", p.len()),
                ));
            }
        }
        let mut header = schema::header(&GEOMETRY_COLUMNS);
        if m.placements.is_some() {
            header.push("placement".into());
        }
        header.extend(m.coils.iter().cloned());
        let mut rows = Vec::with_capacity(n);
        for i in 0..n {
            if m.values[i].len() != m.coils.len() {
                return Err(inconsistent(
                    path,
                    format!(
                        "reading {} has {} values for {} coils",
                        i + 1,
                        m.values[i].len(),
                        m.coils.len()
                    ),
                ));
            }
            let nums = m.positions[i]
                .iter()
                .chain(m.axes[i].iter())
                .chain(m.values[i].iter());
            if nums.clone().any(|x| !x.is_finite()) {
                return Err(inconsistent(
                    path,
                    format!("reading {} has a non-finite number", i + 1),
                ));
            }
            let mut row: Vec<String> = m.positions[i]
                .iter()
                .chain(m.axes[i].iter())
                .map(|&x| fmt_num(x))
                .collect();
            if let Some(p) = &m.placements {
                row.push(p[i].clone());
            }
            row.extend(m.values[i].iter().map(|&x| fmt_num(x)));
            rows.push(row);
        }
        self.stage_table(path, &header, &rows)
    }
}

// ------------------------------------------------------------------------------------------ excitations

/// Reads `excitations.tsv`: column `excitation` (unique names), every other column a coil (A).
pub fn read_excitations(path: &Path) -> Result<Excitations, FileError> {
    parse_excitations(path, &read_text(path)?)
}

/// Parses the text of `excitations.tsv` (see [`read_excitations`]); `path` is only used in errors.
pub fn parse_excitations(path: &Path, text: &str) -> Result<Excitations, FileError> {
    let t = Table::parse_nonempty(path, text)?;
    let ec = t.require("excitation")?;
    let coil_cols: Vec<usize> = (0..t.columns.len()).filter(|&c| c != ec).collect();
    if coil_cols.is_empty() {
        return Err(
            FileError::new(path, "no coil columns; found only `excitation`")
                .at_line(t.header_line)
                .with_hint(
                    "add one column per coil, named as in mapping.tsv, with its current (A)",
                ),
        );
    }
    let names = t.unique_names(ec, "excitation")?;
    let mut currents = Vec::with_capacity(t.rows.len());
    for row in 0..t.rows.len() {
        let r = coil_cols
            .iter()
            .map(|&c| {
                t.number(row, c).map_err(|e| {
                    if is_na(t.text(row, c)) {
                        e.with_hint("write 0 for a coil that is not driven")
                    } else {
                        e
                    }
                })
            })
            .collect::<Result<Vec<_>, _>>()?;
        currents.push(r);
    }
    Ok(Excitations {
        names,
        coils: coil_cols.iter().map(|&c| t.columns[c].clone()).collect(),
        currents,
    })
}

/// Writes `excitations.tsv`. Refuses non-finite currents.
pub fn write_excitations(path: &Path, e: &Excitations) -> Result<(), FileError> {
    Outputs::atomically(|tx| tx.stage_excitations(path, e))
}

impl Outputs {
    /// Stages excitations.tsv (see [`write_excitations`]) in this transaction.
    pub fn stage_excitations(&mut self, path: &Path, e: &Excitations) -> Result<(), FileError> {
        if e.currents.len() != e.names.len() {
            return Err(inconsistent(
                path,
                format!(
                    "{} names but {} current rows",
                    e.names.len(),
                    e.currents.len()
                ),
            ));
        }
        let mut header = vec!["excitation".to_string()];
        header.extend(e.coils.iter().cloned());
        let mut rows = Vec::with_capacity(e.names.len());
        for (name, cur) in e.names.iter().zip(&e.currents) {
            if cur.len() != e.coils.len() {
                return Err(inconsistent(
                    path,
                    format!(
                        "excitation `{name}` has {} currents for {} coils",
                        cur.len(),
                        e.coils.len()
                    ),
                ));
            }
            if cur.iter().any(|x| !x.is_finite()) {
                return Err(inconsistent(
                    path,
                    format!("excitation `{name}` has a non-finite current"),
                ));
            }
            let mut row = vec![name.clone()];
            row.extend(cur.iter().map(|&x| fmt_num(x)));
            rows.push(row);
        }
        self.stage_table(path, &header, &rows)
    }
}

// -------------------------------------------------------------------------------------------- responses

/// `("dir/responses.tsv", "sd")` → `"dir/responses_sd.tsv"`: the sidecar `NAME_suffix.EXT` beside `NAME.EXT`.
pub fn sidecar_path(path: &Path, suffix: &str) -> PathBuf {
    let stem = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let name = match path.extension() {
        Some(ext) => format!("{stem}_{suffix}.{}", ext.to_string_lossy()),
        None => format!("{stem}_{suffix}"),
    };
    path.with_file_name(name)
}

struct ResponseTable {
    table: Table,
    channels: Vec<String>,
    excitations: Vec<String>,
    exc_cols: Vec<usize>,
}

fn parse_response_table(path: &Path, text: &str) -> Result<ResponseTable, FileError> {
    let t = Table::parse_nonempty(path, text)?;
    let cc = t.require("channel")?;
    let exc_cols: Vec<usize> = (0..t.columns.len()).filter(|&c| c != cc).collect();
    if exc_cols.is_empty() {
        return Err(FileError::new(path, "no excitation columns; found only `channel`")
            .at_line(t.header_line)
            .with_hint("add one column per excitation (an excitation or coil name) with each channel's output"));
    }
    let channels = t.unique_names(cc, "channel")?;
    let excitations = exc_cols.iter().map(|&c| t.columns[c].clone()).collect();
    Ok(ResponseTable {
        table: t,
        channels,
        excitations,
        exc_cols,
    })
}

/// Reads `NAME.tsv` (column `channel`, then one column per excitation; `n/a` allowed) and, if it exists
/// beside it, `NAME_sd.tsv`, which must have the same channels and excitation columns (in any order) and
/// values > 0 or `n/a`.
pub fn read_responses(path: &Path) -> Result<Responses, FileError> {
    let (main, values) = parse_response_values(path, &read_text(path)?)?;
    let sd_path = sidecar_path(path, "sd");
    let sd = if sd_path.is_file() {
        let sd_text = read_text(&sd_path)?;
        Some(parse_sd(&main, path, &sd_path, &sd_text)?)
    } else {
        None
    };
    Ok(Responses {
        channels: main.channels,
        excitations: main.excitations,
        values,
        sd,
    })
}

/// Parses the text of `NAME.tsv` and, if given, of its `NAME_sd.tsv` sidecar (`(sd_path, sd_text)`), with
/// the rules of [`read_responses`]; the paths are only used in errors (no file is read).
pub fn parse_responses(
    path: &Path,
    text: &str,
    sd: Option<(&Path, &str)>,
) -> Result<Responses, FileError> {
    let (main, values) = parse_response_values(path, text)?;
    let sd = match sd {
        Some((sd_path, sd_text)) => Some(parse_sd(&main, path, sd_path, sd_text)?),
        None => None,
    };
    Ok(Responses {
        channels: main.channels,
        excitations: main.excitations,
        values,
        sd,
    })
}

type Grid = Vec<Vec<Option<f64>>>;

fn parse_response_values(path: &Path, text: &str) -> Result<(ResponseTable, Grid), FileError> {
    let main = parse_response_table(path, text)?;
    let mut values = Vec::with_capacity(main.channels.len());
    for row in 0..main.channels.len() {
        let r = main
            .exc_cols
            .iter()
            .map(|&c| main.table.optional_number(row, c))
            .collect::<Result<Vec<_>, _>>()?;
        values.push(r);
    }
    // A table with no non-zero response cannot calibrate anything: say so here, as bad input, rather
    // than failing every channel later.
    if !values.iter().flatten().flatten().any(|&v| v != 0.0) {
        let any_number = values.iter().flatten().any(Option::is_some);
        let (what, hint) = if any_number {
            (
                "every response is 0",
                "a channel that reads 0 for every excitation was not connected or not recorded; \
                 check the acquisition, or the export that wrote this file",
            )
        } else {
            (
                "every response is `n/a`",
                "there is nothing to calibrate; if the lock-in wrote this file with a minimum correlation, \
                 every response fell below it: check the recording or lower the minimum",
            )
        };
        return Err(FileError::new(
            path,
            format!(
                "{what} ({} channels × {} excitations): no channel can be calibrated",
                main.channels.len(),
                main.excitations.len()
            ),
        )
        .at_line(main.table.header_line)
        .with_hint(hint));
    }
    Ok((main, values))
}

fn parse_sd(
    main: &ResponseTable,
    main_path: &Path,
    sd_path: &Path,
    sd_text: &str,
) -> Result<Grid, FileError> {
    let sd = parse_response_table(sd_path, sd_text)?;
    let main_name = main_path
        .file_name()
        .map_or_else(String::new, |n| n.to_string_lossy().into_owned());
    let hint = format!(
        "the sidecar must have the same `channel` rows and excitation columns as {main_name}"
    );
    // Sets, not `Vec::contains`: a sidecar of many channels must not take quadratic time.
    let main_exc: HashSet<&str> = main.excitations.iter().map(String::as_str).collect();
    let main_channels: HashSet<&str> = main.channels.iter().map(String::as_str).collect();
    // Excitation columns: same set, any order.
    let sd_exc: HashMap<&str, usize> = sd
        .excitations
        .iter()
        .zip(&sd.exc_cols)
        .map(|(n, &c)| (n.as_str(), c))
        .collect();
    let mut cols = Vec::with_capacity(main.excitations.len());
    for name in &main.excitations {
        match sd_exc.get(name.as_str()) {
            Some(&c) => cols.push(c),
            None => {
                return Err(FileError::new(
                    sd_path,
                    format!("no column `{name}`, which {main_name} has"),
                )
                .at_line(sd.table.header_line)
                .with_hint(hint))
            }
        }
    }
    if let Some((i, extra)) = sd
        .excitations
        .iter()
        .enumerate()
        .find(|(_, n)| !main_exc.contains(n.as_str()))
    {
        return Err(
            FileError::new(sd_path, format!("column `{extra}` is not in {main_name}"))
                .at_cell(sd.table.header_line, sd.exc_cols[i] + 1, Some(extra))
                .with_hint(hint),
        );
    }
    // Channels: same set, any order.
    let sd_rows: HashMap<&str, usize> = sd
        .channels
        .iter()
        .enumerate()
        .map(|(i, n)| (n.as_str(), i))
        .collect();
    if let Some((i, extra)) = sd
        .channels
        .iter()
        .enumerate()
        .find(|(_, n)| !main_channels.contains(n.as_str()))
    {
        return Err(sd
            .table
            .row_error(i, format!("channel `{extra}` is not in {main_name}"))
            .with_hint(hint));
    }
    let mut out = Vec::with_capacity(main.channels.len());
    for name in &main.channels {
        let Some(&row) = sd_rows.get(name.as_str()) else {
            return Err(FileError::new(
                sd_path,
                format!("channel `{name}` of {main_name} is missing"),
            )
            .with_hint(hint));
        };
        let mut r = Vec::with_capacity(cols.len());
        for &c in &cols {
            let v = sd.table.optional_number(row, c)?;
            if let Some(x) = v {
                if x <= 0.0 {
                    return Err(sd
                        .table
                        .cell_error(
                            row,
                            c,
                            format!("standard error `{}` is not positive; expected a number > 0, or `n/a`", sd.table.text(row, c)),
                        )
                        .with_hint("a zero or negative standard error is meaningless; write `n/a` if it is unknown"));
                }
            }
            r.push(v);
        }
        out.push(r);
    }
    Ok(out)
}

fn check_grid(
    path: &Path,
    what: &str,
    channels: &[String],
    excitations: &[String],
    v: &[Vec<Option<f64>>],
) -> Result<(), FileError> {
    if v.len() != channels.len() {
        return Err(inconsistent(
            path,
            format!("{} channels but {} {what} rows", channels.len(), v.len()),
        ));
    }
    for (ch, r) in channels.iter().zip(v) {
        if r.len() != excitations.len() {
            return Err(inconsistent(
                path,
                format!(
                    "channel `{ch}` has {} {what} for {} excitations",
                    r.len(),
                    excitations.len()
                ),
            ));
        }
        if r.iter().flatten().any(|x| x.is_infinite()) {
            return Err(inconsistent(
                path,
                format!("channel `{ch}` has an infinite {what}"),
            ));
        }
    }
    Ok(())
}

/// Writes `NAME.tsv`, and `NAME_sd.tsv` when `sd` is `Some`. When `sd` is `None`, a `NAME_sd.tsv` left
/// from an earlier run is removed, since it would be read back as belonging to the new responses.
/// `None` and NaN values are written as `n/a`.
pub fn write_responses(path: &Path, r: &Responses) -> Result<(), FileError> {
    Outputs::atomically(|tx| tx.stage_responses(path, r))
}

impl Outputs {
    /// Stages responses (and their `_sd` sidecar) (see [`write_responses`]) in this transaction.
    pub fn stage_responses(&mut self, path: &Path, r: &Responses) -> Result<(), FileError> {
        check_grid(path, "values", &r.channels, &r.excitations, &r.values)?;
        let sd_path = sidecar_path(path, "sd");
        if let Some(sd) = &r.sd {
            check_grid(&sd_path, "standard errors", &r.channels, &r.excitations, sd)?;
            if let Some((ch, _)) = r
                .channels
                .iter()
                .zip(sd)
                .find(|(_, row)| row.iter().flatten().any(|&x| x <= 0.0))
            {
                return Err(inconsistent(
                    &sd_path,
                    format!("channel `{ch}` has a standard error ≤ 0"),
                ));
            }
        }
        let mut header = vec!["channel".to_string()];
        header.extend(r.excitations.iter().cloned());
        self.stage_grid(path, &header, &r.channels, &r.values)?;
        match &r.sd {
            Some(sd) => self.stage_grid(&sd_path, &header, &r.channels, sd),
            None => self.stage_removal(&sd_path),
        }
    }
}

// --------------------------------------------------------------------------------------------- channels

/// Reads `channels.tsv`: `channel` required; `sensor` optional (absent or `n/a` → `None`); nominal geometry
/// `x y z nx ny nz` all six or none (`n/a` in all of a triple → `None` for that row); `status` optional,
/// one of `ok`, `good`, `bad`, `n/a` (case-insensitive); `session` optional (absent or `n/a` → `None`).
pub fn read_channels(path: &Path) -> Result<Vec<ChannelInfo>, FileError> {
    parse_channels(path, &read_text(path)?)
}

/// Parses the text of `channels.tsv` (see [`read_channels`]); `path` is only used in errors.
pub fn parse_channels(path: &Path, text: &str) -> Result<Vec<ChannelInfo>, FileError> {
    let t = Table::parse_nonempty(path, text)?;
    let cc = t.require("channel")?;
    let names = t.unique_names(cc, "channel")?;
    let sensor = t.column("sensor");
    let session = t.column("session");
    let status = t.column("status");
    let present: Vec<&str> = GEOMETRY_COLUMNS
        .iter()
        .copied()
        .filter(|g| t.column(g).is_some())
        .collect();
    let geo = if present.is_empty() {
        None
    } else if present.len() == GEOMETRY_COLUMNS.len() {
        Some(t.require_all(&GEOMETRY_COLUMNS)?)
    } else {
        let missing: Vec<String> = GEOMETRY_COLUMNS
            .iter()
            .filter(|g| t.column(g).is_none())
            .map(|g| format!("`{g}`"))
            .collect();
        return Err(FileError::new(
            path,
            format!(
                "nominal geometry is incomplete: found {} but not {}; expected all six of x y z nx ny nz, or none",
                present.iter().map(|g| format!("`{g}`")).collect::<Vec<_>>().join(", "),
                missing.join(", ")
            ),
        )
        .at_line(t.header_line)
        .with_hint("add the missing columns (with `n/a` where unknown), or remove the partial ones"));
    };

    let mut out = Vec::with_capacity(names.len());
    for (row, channel) in names.into_iter().enumerate() {
        let sensor = sensor
            .map(|c| t.text(row, c))
            .filter(|s| !s.is_empty() && !is_na(s))
            .map(str::to_string);
        let session = session
            .map(|c| t.text(row, c))
            .filter(|s| !s.is_empty() && !is_na(s))
            .map(str::to_string);
        let (nominal_position, nominal_axis) = match &geo {
            None => (None, None),
            Some(g) => {
                let p = optional_vec3(&t, row, &g[0..3])?;
                let n = match optional_vec3(&t, row, &g[3..6])? {
                    Some(n) => Some(unit_axis(&t, row, n)?),
                    None => None,
                };
                (p, n)
            }
        };
        let bad = match status {
            None => false,
            Some(c) => {
                let s = t.text(row, c);
                if s.eq_ignore_ascii_case("bad") {
                    true
                } else if s.is_empty()
                    || is_na(s)
                    || s.eq_ignore_ascii_case("ok")
                    || s.eq_ignore_ascii_case("good")
                {
                    false
                } else {
                    return Err(t
                        .cell_error(
                            row,
                            c,
                            format!(
                                "unknown status `{s}`; expected one of `ok`, `good`, `bad`, `n/a`"
                            ),
                        )
                        .with_hint(
                            "write `bad` to exclude the channel, `ok` (or `n/a`) to use it",
                        ));
                }
            }
        };
        out.push(ChannelInfo {
            channel,
            sensor,
            nominal_position,
            nominal_axis,
            bad,
            session,
        });
    }
    Ok(out)
}

/// Writes `channels.tsv`: `channel`, `sensor` if any channel has one, the nominal geometry if any channel
/// has some, `status` (`ok` or `bad`), and `session` if any channel has one.
pub fn write_channels(path: &Path, c: &[ChannelInfo]) -> Result<(), FileError> {
    Outputs::atomically(|tx| tx.stage_channels(path, c))
}

impl Outputs {
    /// Stages channels.tsv (see [`write_channels`]) in this transaction.
    pub fn stage_channels(&mut self, path: &Path, c: &[ChannelInfo]) -> Result<(), FileError> {
        let with_sensor = c.iter().any(|ch| ch.sensor.is_some());
        let with_geo = c
            .iter()
            .any(|ch| ch.nominal_position.is_some() || ch.nominal_axis.is_some());
        let mut header = vec!["channel".to_string()];
        if with_sensor {
            header.push("sensor".into());
        }
        if with_geo {
            header.extend(schema::header(&GEOMETRY_COLUMNS));
        }
        header.push("status".into());
        let with_session = c.iter().any(|ch| ch.session.is_some());
        if with_session {
            header.push("session".into());
        }
        let triple = |v: &Option<Vec3>, row: &mut Vec<String>| -> Result<(), FileError> {
            match v {
                Some(v) if v.iter().all(|x| x.is_finite()) => {
                    row.extend(v.iter().map(|&x| fmt_num(x)))
                }
                Some(_) => {
                    return Err(inconsistent(
                        path,
                        "a nominal position or axis is not finite",
                    ))
                }
                None => row.extend(std::iter::repeat_n("n/a".to_string(), 3)),
            }
            Ok(())
        };
        let mut rows = Vec::with_capacity(c.len());
        for ch in c {
            let mut row = vec![ch.channel.clone()];
            if with_sensor {
                row.push(ch.sensor.clone().unwrap_or_else(|| "n/a".into()));
            }
            if with_geo {
                triple(&ch.nominal_position, &mut row)?;
                triple(&ch.nominal_axis, &mut row)?;
            }
            row.push(if ch.bad { "bad" } else { "ok" }.into());
            if with_session {
                row.push(ch.session.clone().unwrap_or_else(|| "n/a".into()));
            }
            rows.push(row);
        }
        self.stage_table(path, &header, &rows)
    }
}

// ------------------------------------------------------------------------------------------ calibration

/// Writes `calibration.tsv`, one row per channel. Non-finite numbers (NaN, and infinite uncertainties of
/// unidentifiable parameters) are written as `n/a`.
pub fn write_calibration(path: &Path, rows: &[CalibrationRow]) -> Result<(), FileError> {
    Outputs::atomically(|tx| tx.stage_calibration(path, rows))
}

impl Outputs {
    /// Stages calibration.tsv (see [`write_calibration`]) in this transaction.
    pub fn stage_calibration(
        &mut self,
        path: &Path,
        rows: &[CalibrationRow],
    ) -> Result<(), FileError> {
        let header = schema::header(&CALIBRATION_COLUMNS);
        let num = crate::num::fmt_finite;
        let out = rows
            .iter()
            .map(|r| {
                let mut row = vec![r.channel.clone(), r.sensor.clone()];
                row.extend(r.position.iter().chain(r.axis.iter()).map(|&x| num(x)));
                row.extend([r.gain, r.sd_pos, r.sd_angle, r.sd_gain, r.rel_residual].map(num));
                row.push(if r.status.is_empty() {
                    "ok".into()
                } else {
                    r.status.clone()
                });
                row
            })
            .collect::<Vec<_>>();
        self.stage_table(path, &header, &out)
    }
}

/// Reads `calibration.tsv`. Required: `channel x y z nx ny nz gain`; `sensor` missing → the channel name;
/// `sd_pos sd_angle sd_gain rel_residual` missing → NaN; `status` missing or empty → `ok`. Any number may
/// be `n/a`, read as NaN. Axes are taken as written (not renormalised).
pub fn read_calibration(path: &Path) -> Result<Vec<CalibrationRow>, FileError> {
    parse_calibration(path, &read_text(path)?)
}

/// Parses the text of `calibration.tsv` (see [`read_calibration`]); `path` is only used in errors.
pub fn parse_calibration(path: &Path, text: &str) -> Result<Vec<CalibrationRow>, FileError> {
    let t = Table::parse_nonempty(path, text)?;
    let req = t.require_all(&["channel", "x", "y", "z", "nx", "ny", "nz", "gain"])?;
    let names = t.unique_names(req[0], "channel")?;
    let sensor = t.column("sensor");
    let status = t.column("status");
    let opt = ["sd_pos", "sd_angle", "sd_gain", "rel_residual"].map(|n| t.column(n));
    let num = |row: usize, c: Option<usize>| -> Result<f64, FileError> {
        match c {
            Some(c) => Ok(t.optional_number(row, c)?.unwrap_or(f64::NAN)),
            None => Ok(f64::NAN),
        }
    };
    let mut out = Vec::with_capacity(names.len());
    for (row, channel) in names.into_iter().enumerate() {
        let n = |i: usize| num(row, Some(req[i]));
        let sensor = match sensor.map(|c| t.text(row, c)) {
            Some(s) if !s.is_empty() && !is_na(s) => s.to_string(),
            _ => channel.clone(),
        };
        let status = match status.map(|c| t.text(row, c)) {
            Some(s) if !s.is_empty() => s.to_string(),
            _ => "ok".to_string(),
        };
        out.push(CalibrationRow {
            sensor,
            position: Vec3::new(n(1)?, n(2)?, n(3)?),
            axis: Vec3::new(n(4)?, n(5)?, n(6)?),
            gain: n(7)?,
            sd_pos: num(row, opt[0])?,
            sd_angle: num(row, opt[1])?,
            sd_gain: num(row, opt[2])?,
            rel_residual: num(row, opt[3])?,
            status,
            channel,
        });
    }
    Ok(out)
}

// ----------------------------------------------------------------------------------------------- points

/// Reads `points.tsv`: columns `x y z` (m), no missing values.
pub fn read_points(path: &Path) -> Result<Vec<Vec3>, FileError> {
    parse_points(path, &read_text(path)?)
}

/// Parses the text of `points.tsv` (see [`read_points`]); `path` is only used in errors.
pub fn parse_points(path: &Path, text: &str) -> Result<Vec<Vec3>, FileError> {
    let t = Table::parse_nonempty(path, text)?;
    let c = t.require_all(&["x", "y", "z"])?;
    let limit = super::model_json::MAX_ORIGIN;
    (0..t.rows.len())
        .map(|row| {
            let p = vec3(&t, row, &c)?;
            // Far points make the basis fields of high degree overflow (r^l): refuse them here, at
            // their cell, rather than writing `inf` or `n/a` fields.
            if let Some(k) = (0..3).find(|&k| p[k].abs() > limit) {
                return Err(t
                    .cell_error(
                        row,
                        c[k],
                        format!(
                            "{} m is outside the allowed range [-{limit:e}, {limit:e}] m (coilcal works in metres)",
                            fmt_num(p[k])
                        ),
                    )
                    .with_hint("give the points in metres, relative to the expansion origin"));
            }
            Ok(p)
        })
        .collect()
}

/// Reads `NAME_frequency_response.tsv` (FORMATS.md): per channel its first-order response, the
/// cut-off infinite where the file says `n/a` (an instant sensor). Only `channel`, `cutoff` and
/// `latency` are read.
///
/// # Errors
/// A missing column, a duplicate channel, a cut-off that is not > 0 or a latency that is not ≥ 0,
/// each with its line and column.
pub fn read_frequency_response(
    path: &Path,
) -> Result<Vec<(String, crate::types::FirstOrderResponse)>, FileError> {
    let t = Table::parse_nonempty(path, &read_text(path)?)?;
    let req = t.require_all(&["channel", "cutoff", "latency"])?;
    let names = t.unique_names(req[0], "channel")?;
    let mut out = Vec::with_capacity(names.len());
    for (row, channel) in names.into_iter().enumerate() {
        let cutoff = t.optional_number(row, req[1])?.unwrap_or(f64::INFINITY);
        if cutoff.is_nan() || cutoff <= 0.0 {
            return Err(t.cell_error(
                row,
                req[1],
                "a cut-off must be a frequency above 0 (Hz), or n/a for an instant sensor",
            ));
        }
        let latency = t.number(row, req[2])?;
        if !(latency.is_finite() && latency >= 0.0) {
            return Err(t.cell_error(row, req[2], "a latency must be a time ≥ 0 (s)"));
        }
        out.push((
            channel,
            crate::types::FirstOrderResponse { cutoff, latency },
        ));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::error::Location;
    use std::fs;

    fn write(dir: &tempfile::TempDir, name: &str, content: &str) -> PathBuf {
        let p = dir.path().join(name);
        fs::write(&p, content).unwrap();
        p
    }

    fn cell(e: &FileError) -> (usize, usize, Option<String>) {
        match &e.location {
            Some(Location::Cell { line, column, name }) => (*line, *column, name.clone()),
            other => panic!("expected a cell location, got {other:?} in {e}"),
        }
    }

    fn line(e: &FileError) -> usize {
        match &e.location {
            Some(Location::Line(l)) => *l,
            other => panic!("expected a line location, got {other:?} in {e}"),
        }
    }

    fn has(e: &FileError, words: &[&str]) {
        let s = e.to_string();
        for w in words {
            assert!(s.contains(w), "`{w}` not in: {s}");
        }
    }

    fn bits(v: &[f64]) -> Vec<u64> {
        v.iter().map(|x| x.to_bits()).collect()
    }

    fn awkward() -> Vec<f64> {
        vec![
            0.1 + 0.2,
            -1e-9,
            1.234_567_890_123_456_7e-12,
            3.0e-300,
            f64::MIN_POSITIVE,
            5e-324,
            -0.0,
            0.0,
            123_456.789_012_345_67,
            9.99e5,
            1e6,
            -2.5e22,
            1.0 / 3.0,
            std::f64::consts::PI,
        ]
    }

    fn mapping(with_placement: bool) -> Mapping {
        let vals = awkward();
        let n = vals.len();
        let axes: Vec<Vec3> = (0..n)
            .map(|i| Vec3::new(1.0 + i as f64, -0.3 * i as f64, 0.7).normalize())
            .collect();
        Mapping {
            positions: (0..n)
                .map(|i| Vec3::new(vals[i], 0.01 * i as f64, -vals[(i + 3) % n]))
                .collect(),
            axes,
            placements: with_placement.then(|| (0..n).map(|i| format!("p{}", i / 3)).collect()),
            coils: vec!["coil01".into(), "zgrad".into(), "B".into()],
            values: (0..n)
                .map(|i| vec![vals[i], vals[(i + 1) % n], -vals[(i + 5) % n]])
                .collect(),
        }
    }

    fn same_mapping(a: &Mapping, b: &Mapping) {
        assert_eq!(a.coils, b.coils);
        assert_eq!(a.placements, b.placements);
        assert_eq!(a.positions.len(), b.positions.len());
        for i in 0..a.positions.len() {
            assert_eq!(
                bits(a.positions[i].as_slice()),
                bits(b.positions[i].as_slice())
            );
            assert_eq!(bits(a.axes[i].as_slice()), bits(b.axes[i].as_slice()));
            assert_eq!(bits(&a.values[i]), bits(&b.values[i]));
        }
    }

    #[test]
    fn mapping_round_trip_bitwise() {
        let dir = tempfile::tempdir().unwrap();
        for with_placement in [false, true] {
            let p = dir.path().join("mapping.tsv");
            let m = mapping(with_placement);
            write_mapping(&p, &m).unwrap();
            let r = read_mapping(&p).unwrap();
            same_mapping(&m, &r);
        }
    }

    #[test]
    fn mapping_column_order_and_extra_columns_are_coils() {
        let dir = tempfile::tempdir().unwrap();
        let p = write(
            &dir,
            "mapping.tsv",
            "\u{feff}# reference fluxgate\r\nc2\tx\ty\tz\tplacement\tnx\tny\tnz\tc1\r\n\
             1e-9\t0\t0.01\t-0.02\tp1\t0\t0\t1.05\t-3e-8\r\n",
        );
        let m = read_mapping(&p).unwrap();
        assert_eq!(m.coils, vec!["c2", "c1"]);
        assert_eq!(m.values, vec![vec![1e-9, -3e-8]]);
        assert_eq!(m.positions, vec![Vec3::new(0.0, 0.01, -0.02)]);
        assert_eq!(m.axes, vec![Vec3::new(0.0, 0.0, 1.0)]);
        assert_eq!(m.placements, Some(vec!["p1".to_string()]));
    }

    const HEAD: &str = "x\ty\tz\tnx\tny\tnz\tc1\tc2\n";

    #[test]
    fn mapping_not_a_number_names_cell() {
        let dir = tempfile::tempdir().unwrap();
        let p = write(
            &dir,
            "mapping.tsv",
            &format!("{HEAD}0\t0\t0\t0\t0\t1\t1e-9\t2e-9\n0\t0\t0\tabc\t0\t1\t1\t2\n"),
        );
        let e = read_mapping(&p).unwrap_err();
        assert_eq!(cell(&e), (3, 4, Some("nx".into())));
        has(
            &e,
            &[
                "mapping.tsv:3:4 (column `nx`)",
                "`abc` is not a number",
                "such as 1e-9",
            ],
        );
    }

    #[test]
    fn mapping_rejects_na_and_nan() {
        let dir = tempfile::tempdir().unwrap();
        let p = write(
            &dir,
            "mapping.tsv",
            &format!("{HEAD}0\t0\t0\t0\t0\t1\tn/a\t2e-9\n"),
        );
        let e = read_mapping(&p).unwrap_err();
        assert_eq!(cell(&e), (2, 7, Some("c1".into())));
        has(
            &e,
            &["`n/a`", "value is required", "may not have missing values"],
        );
        let p = write(
            &dir,
            "mapping.tsv",
            &format!("{HEAD}0\tn/a\t0\t0\t0\t1\t1\t2e-9\n"),
        );
        let e = read_mapping(&p).unwrap_err();
        assert_eq!(cell(&e), (2, 2, Some("y".into())));
        for bad in ["NaN", "nan", "inf", "Infinity", "-inf"] {
            let p = write(
                &dir,
                "mapping.tsv",
                &format!("{HEAD}0\t0\t0\t0\t0\t1\t1\t{bad}\n"),
            );
            let e = read_mapping(&p).unwrap_err();
            assert_eq!(cell(&e), (2, 8, Some("c2".into())), "{bad}");
            has(&e, &[&format!("`{bad}`"), "not a finite number"]);
        }
    }

    #[test]
    fn mapping_axis_length_checked() {
        let dir = tempfile::tempdir().unwrap();
        let p = write(
            &dir,
            "mapping.tsv",
            &format!("{HEAD}#c\n0\t0\t0\t0\t0\t1.09\t1\t2\n0\t0\t0\t0.5\t0\t0.5\t1\t2\n"),
        );
        let e = read_mapping(&p).unwrap_err();
        assert_eq!(line(&e), 4);
        has(
            &e,
            &["mapping.tsv:4:", "axis", "length 0.7071", "unit vector"],
        );
        let p = write(
            &dir,
            "mapping.tsv",
            &format!("{HEAD}0\t0\t0\t0\t0\t0\t1\t2\n"),
        );
        let e = read_mapping(&p).unwrap_err();
        assert_eq!(line(&e), 2);
        has(&e, &["length 0.0000", "zero axis"]);
    }

    #[test]
    fn mapping_structure_errors() {
        let dir = tempfile::tempdir().unwrap();
        // No coil columns.
        let p = write(
            &dir,
            "mapping.tsv",
            "x\ty\tz\tnx\tny\tnz\tplacement\n0\t0\t0\t0\t0\t1\tp\n",
        );
        let e = read_mapping(&p).unwrap_err();
        assert_eq!(line(&e), 1);
        has(&e, &["no coil columns", "`placement`"]);
        // Missing required columns, all listed, and the columns found.
        let p = write(
            &dir,
            "mapping.tsv",
            "x\ty\tNZ\tnx\tny\tc1\n0\t0\t0\t0\t0\t1\n",
        );
        let e = read_mapping(&p).unwrap_err();
        assert_eq!(line(&e), 1);
        has(
            &e,
            &[
                "missing required columns `z`, `nz`",
                "found columns `x`, `y`, `NZ`",
                "case-sensitive",
            ],
        );
        // Duplicate coil.
        let p = write(
            &dir,
            "mapping.tsv",
            "x\ty\tz\tnx\tny\tnz\tc1\tc1\n0\t0\t0\t0\t0\t1\t1\t2\n",
        );
        let e = read_mapping(&p).unwrap_err();
        assert_eq!(cell(&e), (1, 8, Some("c1".into())));
        has(&e, &["duplicate column name `c1`"]);
        // Ragged.
        let p = write(&dir, "mapping.tsv", &format!("{HEAD}0\t0\t0\t0\t0\t1\t1\n"));
        let e = read_mapping(&p).unwrap_err();
        assert_eq!(line(&e), 2);
        has(&e, &["7 fields", "8 columns"]);
        // Header only.
        let p = write(&dir, "mapping.tsv", HEAD);
        has(&read_mapping(&p).unwrap_err(), &["no data rows"]);
        // Empty file.
        let p = write(&dir, "mapping.tsv", "");
        has(&read_mapping(&p).unwrap_err(), &["mapping.tsv", "empty"]);
        // Comma-separated.
        let p = write(&dir, "mapping.csv", "x,y,z,nx,ny,nz,c1\n0,0,0,0,0,1,1\n");
        let e = read_mapping(&p).unwrap_err();
        has(
            &e,
            &[
                "mapping.csv:1:",
                "looks comma-separated; coilcal tables are tab-separated",
                "tr ','",
            ],
        );
        // Empty placement.
        let p = write(
            &dir,
            "mapping.tsv",
            "x\ty\tz\tnx\tny\tnz\tplacement\tc\n0\t0\t0\t0\t0\t1\t\t1\n",
        );
        let e = read_mapping(&p).unwrap_err();
        assert_eq!(cell(&e), (2, 7, Some("placement".into())));
        // Not found.
        let p = dir.path().join("nope").join("mapping.tsv");
        let e = read_mapping(&p).unwrap_err();
        assert_eq!(e.path, p);
        has(&e, &["nope", "not found"]);
        // Not UTF-8.
        let p = dir.path().join("latin1.tsv");
        fs::write(&p, b"x\ty\tz\tnx\tny\tnz\tc\xB5\n0\t0\t0\t0\t0\t1\t1\n").unwrap();
        let e = read_mapping(&p).unwrap_err();
        assert_eq!(line(&e), 1);
        has(&e, &["latin1.tsv:1:", "not valid UTF-8"]);
    }

    #[test]
    fn write_mapping_refuses_bad_data() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("mapping.tsv");
        let mut m = mapping(false);
        m.values[2][1] = f64::NAN;
        has(
            &write_mapping(&p, &m).unwrap_err(),
            &["cannot write", "reading 3", "non-finite"],
        );
        let mut m = mapping(false);
        m.values[1].pop();
        has(
            &write_mapping(&p, &m).unwrap_err(),
            &["reading 2 has 2 values for 3 coils"],
        );
        let mut m = mapping(false);
        m.coils[0] = "x".into();
        has(&write_mapping(&p, &m).unwrap_err(), &["`x` appears twice"]);
        assert!(!p.exists());
    }

    #[test]
    fn excitations_round_trip_and_errors() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("excitations.tsv");
        let v = awkward();
        let e = Excitations {
            names: vec!["Bx".into(), "dBz/dz".into(), "mix 1".into()],
            coils: vec!["c1".into(), "c2".into()],
            currents: vec![vec![v[0], v[1]], vec![v[2], v[3]], vec![v[6], v[12]]],
        };
        write_excitations(&p, &e).unwrap();
        let r = read_excitations(&p).unwrap();
        assert_eq!(r.names, e.names);
        assert_eq!(r.coils, e.coils);
        for (a, b) in r.currents.iter().zip(&e.currents) {
            assert_eq!(bits(a), bits(b));
        }

        let p = write(
            &dir,
            "excitations.tsv",
            "excitation\tc1\tc2\nBx\t1\t0\nBy\t0\t1\nBx\t1\t1\n",
        );
        let err = read_excitations(&p).unwrap_err();
        assert_eq!(cell(&err), (4, 1, Some("excitation".into())));
        has(&err, &["duplicate excitation `Bx`", "line 2", "unique"]);
        let p = write(&dir, "excitations.tsv", "excitation\tc1\tc2\nBx\t1\tn/a\n");
        let err = read_excitations(&p).unwrap_err();
        assert_eq!(cell(&err), (2, 3, Some("c2".into())));
        has(&err, &["write 0"]);
        let p = write(&dir, "excitations.tsv", "name\tc1\nBx\t1\n");
        has(
            &read_excitations(&p).unwrap_err(),
            &[
                "missing required column `excitation`",
                "found columns `name`, `c1`",
            ],
        );
        let p = write(&dir, "excitations.tsv", "excitation\nBx\n");
        has(&read_excitations(&p).unwrap_err(), &["no coil columns"]);
        let p = write(&dir, "excitations.tsv", "excitation\tc1\n\tc1\n");
        let err = read_excitations(&p).unwrap_err();
        assert_eq!(cell(&err), (2, 1, Some("excitation".into())));
        has(&err, &["missing excitation name"]);
    }

    fn responses(with_sd: bool) -> Responses {
        let v = awkward();
        Responses {
            channels: vec!["S1-bx".into(), "S1-by".into(), "S2-bz".into()],
            excitations: vec!["c1".into(), "Bx".into()],
            values: vec![
                vec![Some(v[0]), None],
                vec![Some(v[1]), Some(v[2])],
                vec![None, Some(v[6])],
            ],
            sd: with_sd.then(|| {
                vec![
                    vec![Some(v[3]), None],
                    vec![Some(1e-12), Some(0.5)],
                    vec![None, Some(v[10])],
                ]
            }),
        }
    }

    fn opt_bits(v: &[Vec<Option<f64>>]) -> Vec<Vec<Option<u64>>> {
        v.iter()
            .map(|r| r.iter().map(|x| x.map(f64::to_bits)).collect())
            .collect()
    }

    #[test]
    fn responses_round_trip_with_and_without_sd() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("responses.tsv");
        let r = responses(true);
        write_responses(&p, &r).unwrap();
        assert!(dir.path().join("responses_sd.tsv").is_file());
        let back = read_responses(&p).unwrap();
        assert_eq!(back.channels, r.channels);
        assert_eq!(back.excitations, r.excitations);
        assert_eq!(opt_bits(&back.values), opt_bits(&r.values));
        assert_eq!(
            opt_bits(back.sd.as_ref().unwrap()),
            opt_bits(r.sd.as_ref().unwrap())
        );

        // Without sd: the stale sidecar is removed, and nothing is read back.
        let r = responses(false);
        write_responses(&p, &r).unwrap();
        assert!(!dir.path().join("responses_sd.tsv").exists());
        let back = read_responses(&p).unwrap();
        assert_eq!(back.sd, None);
        assert_eq!(opt_bits(&back.values), opt_bits(&r.values));
    }

    #[test]
    fn responses_sd_may_be_in_another_order() {
        let dir = tempfile::tempdir().unwrap();
        let p = write(&dir, "r.tsv", "channel\ta\tb\nA\t1\tn/a\nB\t2\t3\n");
        write(
            &dir,
            "r_sd.tsv",
            "channel\tb\ta\nB\t0.3\t0.2\nA\tn/a\t0.1\n",
        );
        let r = read_responses(&p).unwrap();
        assert_eq!(
            r.values,
            vec![vec![Some(1.0), None], vec![Some(2.0), Some(3.0)]]
        );
        assert_eq!(
            r.sd,
            Some(vec![vec![Some(0.1), None], vec![Some(0.2), Some(0.3)]])
        );
    }

    #[test]
    fn responses_errors() {
        let dir = tempfile::tempdir().unwrap();
        let p = write(&dir, "r.tsv", "channel\ta\tb\nA\t1\tn/a\nA\t2\t3\n");
        let e = read_responses(&p).unwrap_err();
        assert_eq!(cell(&e), (3, 1, Some("channel".into())));
        has(&e, &["duplicate channel `A`"]);
        let p = write(&dir, "r.tsv", "channel\ta\tb\nA\t1\tNaN\n");
        let e = read_responses(&p).unwrap_err();
        assert_eq!(cell(&e), (2, 3, Some("b".into())));
        has(&e, &["not a finite number", "write `n/a`"]);
        let p = write(&dir, "r.tsv", "chan\ta\nA\t1\n");
        has(
            &read_responses(&p).unwrap_err(),
            &["missing required column `channel`"],
        );

        let p = write(&dir, "r.tsv", "channel\ta\tb\nA\t1\tn/a\nB\t2\t3\n");
        let sd = |content: &str| {
            write(&dir, "r_sd.tsv", content);
            read_responses(&p).unwrap_err()
        };
        let e = sd("channel\ta\tb\nA\t0.1\t0\nB\t0.1\t0.1\n");
        assert_eq!(cell(&e), (2, 3, Some("b".into())));
        assert!(e.path.ends_with("r_sd.tsv"));
        has(&e, &["r_sd.tsv:2:3", "not positive", "> 0"]);
        let e = sd("channel\ta\tb\nA\t0.1\t-1\nB\t0.1\t0.1\n");
        has(&e, &["`-1` is not positive"]);
        let e = sd("channel\ta\nA\t0.1\nB\t0.1\n");
        assert_eq!(line(&e), 1);
        has(&e, &["r_sd.tsv", "no column `b`", "r.tsv"]);
        let e = sd("channel\ta\tb\tc\nA\t0.1\t1\t1\nB\t0.1\t0.1\t1\n");
        assert_eq!(cell(&e), (1, 4, Some("c".into())));
        has(&e, &["column `c` is not in r.tsv"]);
        let e = sd("channel\ta\tb\nA\t0.1\t1\n");
        has(&e, &["r_sd.tsv", "channel `B` of r.tsv is missing"]);
        let e = sd("channel\ta\tb\nA\t0.1\t1\nB\t1\t1\nC\t1\t1\n");
        assert_eq!(line(&e), 4);
        has(&e, &["channel `C` is not in r.tsv"]);
        let e = sd("channel\ta\tb\nA\t0.1\tx\nB\t1\t1\n");
        assert_eq!(cell(&e), (2, 3, Some("b".into())));
    }

    #[test]
    fn write_responses_refuses_bad_sd() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("r.tsv");
        let mut r = responses(true);
        if let Some(sd) = r.sd.as_mut() {
            sd[1][0] = Some(0.0);
        }
        has(
            &write_responses(&p, &r).unwrap_err(),
            &["r_sd.tsv", "`S1-by`", "≤ 0"],
        );
        let mut r = responses(false);
        r.values[0].push(None);
        has(
            &write_responses(&p, &r).unwrap_err(),
            &["`S1-bx` has 3 values for 2 excitations"],
        );
        assert!(!p.exists());
    }

    #[test]
    fn sidecar_paths() {
        assert_eq!(
            sidecar_path(Path::new("dir/responses.tsv"), "sd"),
            PathBuf::from("dir/responses_sd.tsv")
        );
        assert_eq!(
            sidecar_path(Path::new("r.tsv"), "quadrature"),
            PathBuf::from("r_quadrature.tsv")
        );
        assert_eq!(
            sidecar_path(Path::new("a/b.c.tsv"), "sd"),
            PathBuf::from("a/b.c_sd.tsv")
        );
        assert_eq!(
            sidecar_path(Path::new("a/noext"), "sd"),
            PathBuf::from("a/noext_sd")
        );
    }

    #[test]
    fn channels_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("channels.tsv");
        let v = awkward();
        let c = vec![
            ChannelInfo {
                channel: "S1-bx".into(),
                sensor: Some("S1".into()),
                nominal_position: Some(Vec3::new(v[0], v[1], v[2])),
                nominal_axis: Some(Vec3::new(1.0, 2.0, 3.0).normalize()),
                bad: false,
                session: Some("fluxgate-1".into()),
            },
            ChannelInfo {
                channel: "S2-bx".into(),
                sensor: None,
                nominal_position: None,
                nominal_axis: Some(Vec3::new(0.0, 0.0, -1.0)),
                bad: true,
                session: None,
            },
        ];
        write_channels(&p, &c).unwrap();
        assert_eq!(read_channels(&p).unwrap(), c);
        let minimal = vec![ChannelInfo {
            channel: "A".into(),
            sensor: None,
            nominal_position: None,
            nominal_axis: None,
            bad: false,
            session: None,
        }];
        write_channels(&p, &minimal).unwrap();
        assert_eq!(fs::read_to_string(&p).unwrap(), "channel\tstatus\nA\tok\n");
        assert_eq!(read_channels(&p).unwrap(), minimal);
    }

    #[test]
    fn channels_reading_rules() {
        let dir = tempfile::tempdir().unwrap();
        let p = write(
            &dir,
            "channels.tsv",
            "channel\tsensor\tstatus\tnote\nA\tS1\tOK\tx\nB\tn/a\tBad\t\nC\t\tn/a\t\nD\tS1\tgood\t\nE\tS2\t\t\n",
        );
        let c = read_channels(&p).unwrap();
        let sensors: Vec<Option<&str>> = c.iter().map(|c| c.sensor.as_deref()).collect();
        assert_eq!(
            sensors,
            vec![Some("S1"), None, None, Some("S1"), Some("S2")]
        );
        let bad: Vec<bool> = c.iter().map(|c| c.bad).collect();
        assert_eq!(bad, vec![false, true, false, false, false]);
        assert!(c
            .iter()
            .all(|c| c.nominal_position.is_none() && c.nominal_axis.is_none()));
    }

    #[test]
    fn channels_errors() {
        let dir = tempfile::tempdir().unwrap();
        let p = write(&dir, "channels.tsv", "channel\tstatus\nA\tok\nB\tbroken\n");
        let e = read_channels(&p).unwrap_err();
        assert_eq!(cell(&e), (3, 2, Some("status".into())));
        has(
            &e,
            &["unknown status `broken`", "`ok`, `good`, `bad`, `n/a`"],
        );
        let p = write(&dir, "channels.tsv", "channel\tx\ty\tz\nA\t0\t0\t0\n");
        let e = read_channels(&p).unwrap_err();
        assert_eq!(line(&e), 1);
        has(&e, &["incomplete", "not `nx`, `ny`, `nz`", "all six"]);
        let p = write(
            &dir,
            "channels.tsv",
            "channel\tx\ty\tz\tnx\tny\tnz\nA\t0\tn/a\t0\t0\t0\t1\n",
        );
        let e = read_channels(&p).unwrap_err();
        assert_eq!(cell(&e), (2, 3, Some("y".into())));
        has(&e, &["all three or none"]);
        let p = write(
            &dir,
            "channels.tsv",
            "channel\tx\ty\tz\tnx\tny\tnz\nA\t0\t0\t0\t0\t0\t2\n",
        );
        let e = read_channels(&p).unwrap_err();
        assert_eq!(line(&e), 2);
        has(&e, &["length 2.0000"]);
        let p = write(&dir, "channels.tsv", "channel\nA\nA\n");
        has(&read_channels(&p).unwrap_err(), &["duplicate channel `A`"]);
        let p = write(
            &dir,
            "channels.tsv",
            "channel\tx\ty\tz\tnx\tny\tnz\nA\tn/a\tn/a\tn/a\t0\t0\t1\n",
        );
        let c = read_channels(&p).unwrap();
        assert_eq!(c[0].nominal_position, None);
        assert_eq!(c[0].nominal_axis, Some(Vec3::new(0.0, 0.0, 1.0)));
    }

    #[test]
    fn calibration_round_trip_with_nan() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("calibration.tsv");
        let v = awkward();
        let rows = vec![
            CalibrationRow {
                channel: "S1-bx".into(),
                sensor: "S1".into(),
                position: Vec3::new(v[0], v[1], v[2]),
                axis: Vec3::new(0.6, 0.0, 0.8),
                gain: 2.7e9,
                sd_pos: 1.5e-4,
                sd_angle: 0.0123,
                sd_gain: 0.001,
                rel_residual: v[12],
                status: "ok".into(),
            },
            CalibrationRow {
                channel: "S2-bx".into(),
                sensor: "S2".into(),
                position: Vec3::new(f64::NAN, 0.0, 1.0),
                axis: Vec3::new(0.0, 1.0, 0.0),
                gain: -1e10,
                sd_pos: f64::NAN,
                sd_angle: f64::INFINITY,
                sd_gain: f64::NAN,
                rel_residual: 0.5,
                status: "unidentifiable".into(),
            },
        ];
        write_calibration(&p, &rows).unwrap();
        let text = fs::read_to_string(&p).unwrap();
        assert!(text.starts_with(
            "channel\tsensor\tx\ty\tz\tnx\tny\tnz\tgain\tsd_pos\tsd_angle\tsd_gain\trel_residual\tstatus\n"
        ));
        let back = read_calibration(&p).unwrap();
        assert_eq!(back.len(), 2);
        let nums = |r: &CalibrationRow| {
            let mut v: Vec<f64> = r.position.iter().chain(r.axis.iter()).copied().collect();
            v.extend([r.gain, r.sd_pos, r.sd_angle, r.sd_gain, r.rel_residual]);
            v
        };
        assert_eq!(bits(&nums(&back[0])), bits(&nums(&rows[0])));
        assert_eq!(back[0].channel, "S1-bx");
        assert_eq!(back[0].sensor, "S1");
        let b = &back[1];
        assert!(b.position.x.is_nan() && b.sd_pos.is_nan() && b.sd_gain.is_nan());
        assert!(b.sd_angle.is_nan(), "infinite written as n/a");
        assert_eq!(b.gain, -1e10);
        assert_eq!(b.status, "unidentifiable");
    }

    #[test]
    fn calibration_optional_columns() {
        let dir = tempfile::tempdir().unwrap();
        let p = write(
            &dir,
            "calibration.tsv",
            "channel\tx\ty\tz\tnx\tny\tnz\tgain\nA\t0\t0\t0\t0\t0\t1\t5\n",
        );
        let r = read_calibration(&p).unwrap();
        assert_eq!(r[0].sensor, "A");
        assert_eq!(r[0].status, "ok");
        assert!(r[0].sd_pos.is_nan() && r[0].sd_angle.is_nan() && r[0].sd_gain.is_nan());
        assert!(r[0].rel_residual.is_nan());
        let p = write(
            &dir,
            "calibration.tsv",
            "channel\tx\ty\tz\tnx\tny\tgain\nA\t0\t0\t0\t0\t0\t5\n",
        );
        has(
            &read_calibration(&p).unwrap_err(),
            &["missing required column `nz`"],
        );
        let p = write(
            &dir,
            "calibration.tsv",
            "channel\tx\ty\tz\tnx\tny\tnz\tgain\nA\t0\t0\t0\t0\t0\t1\tfive\n",
        );
        let e = read_calibration(&p).unwrap_err();
        assert_eq!(cell(&e), (2, 8, Some("gain".into())));
    }

    #[test]
    fn points() {
        let dir = tempfile::tempdir().unwrap();
        let p = write(
            &dir,
            "points.tsv",
            "z\tx\ty\tlabel\n3\t1\t2\ta\n-1e-3\t0\t0\tb\n",
        );
        assert_eq!(
            read_points(&p).unwrap(),
            vec![Vec3::new(1.0, 2.0, 3.0), Vec3::new(0.0, 0.0, -1e-3)]
        );
        let p = write(&dir, "points.tsv", "x\ty\tz\n1\t2\tn/a\n");
        let e = read_points(&p).unwrap_err();
        assert_eq!(cell(&e), (2, 3, Some("z".into())));
        let p = write(&dir, "points.tsv", "x\ty\n1\t2\n");
        has(
            &read_points(&p).unwrap_err(),
            &["points.tsv:1:", "missing required column `z`"],
        );
    }
}
