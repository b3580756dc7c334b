//! `dipoles.tsv`: localized sources, `source x y z mx my mz gof` (m, A m², 0..1), plus an optional
//! `sd_pos` column (one-sigma position uncertainty, m, RMS over axes) and an optional `status` column
//! (`ok` when absent; docs/FORMATS.md lists the words).

use std::path::Path;

use super::tsv::{read_text, Table};
use super::FileError;
use super::Outputs;
use crate::num::fmt_num;
use crate::types::DipoleRow;
use crate::Vec3;

/// Writes dipoles.tsv (NaN as n/a).
pub fn write_dipoles(path: &Path, rows: &[DipoleRow]) -> Result<(), FileError> {
    Outputs::atomically(|tx| tx.stage_dipoles(path, rows))
}

impl Outputs {
    /// Stages dipoles.tsv (see [`write_dipoles`]) in this transaction.
    pub fn stage_dipoles(&mut self, path: &Path, rows: &[DipoleRow]) -> Result<(), FileError> {
        let header = crate::schema::header(&crate::schema::DIPOLES_COLUMNS);
        let lines: Vec<Vec<String>> = rows
            .iter()
            .map(|r| {
                let mut line = vec![r.source.clone()];
                line.extend(
                    r.position
                        .iter()
                        .chain(r.moment.iter())
                        .map(|v| fmt_num(*v)),
                );
                line.push(fmt_num(r.gof));
                line.push(fmt_num(r.sd_pos));
                line.push(r.status.clone());
                line
            })
            .collect();
        self.stage_table(path, &header, &lines)
    }
}

/// Reads dipoles.tsv; `gof`, `sd_pos` and `status` are optional (NaN or `ok` when absent); n/a
/// positions, moments and gofs read as NaN (a source that was not localized).
pub fn read_dipoles(path: &Path) -> Result<Vec<DipoleRow>, FileError> {
    parse_dipoles(path, &read_text(path)?)
}

/// Parses the text of dipoles.tsv (see [`read_dipoles`]); `path` is only used in errors.
pub fn parse_dipoles(path: &Path, text: &str) -> Result<Vec<DipoleRow>, FileError> {
    let t = Table::parse_nonempty(path, text)?;
    let c = t.require_all(&["source", "x", "y", "z", "mx", "my", "mz"])?;
    let names = t.unique_names(c[0], "source")?;
    let gof = t.column("gof");
    let sd = t.column("sd_pos");
    let status = t.column("status");
    let opt = |row: usize, col: Option<usize>| -> Result<f64, FileError> {
        Ok(match col {
            Some(col) => t.optional_number(row, col)?.unwrap_or(f64::NAN),
            None => f64::NAN,
        })
    };
    names
        .into_iter()
        .enumerate()
        .map(|(row, source)| {
            // n/a positions and moments are sources that were not localized.
            let n = |i: usize| opt(row, Some(c[i]));
            Ok(DipoleRow {
                source,
                position: Vec3::new(n(1)?, n(2)?, n(3)?),
                moment: Vec3::new(n(4)?, n(5)?, n(6)?),
                gof: opt(row, gof)?,
                sd_pos: opt(row, sd)?,
                status: status.map_or("ok".into(), |c| t.text(row, c).to_string()),
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_missing_columns() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("dipoles.tsv");
        let rows = vec![DipoleRow {
            source: "d1".into(),
            position: Vec3::new(0.01, -0.02, 1.5e-5),
            moment: Vec3::new(1e-7, 0.0, -3e-7),
            gof: 0.999,
            sd_pos: f64::NAN,
            status: "side-rule".into(),
        }];
        write_dipoles(&p, &rows).unwrap();
        let back = read_dipoles(&p).unwrap();
        assert_eq!(back[0].position, rows[0].position);
        assert_eq!(back[0].moment, rows[0].moment);
        assert!(back[0].sd_pos.is_nan());
        assert_eq!(back[0].status, "side-rule");
        std::fs::write(&p, "source\tx\ty\tz\nd1\t0\t0\t0\n").unwrap();
        let err = read_dipoles(&p).unwrap_err().to_string();
        assert!(err.contains("mx"), "{err}");
    }
}
