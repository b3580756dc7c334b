//! The comparison job: position, orientation and gain errors of an estimate against a reference
//! (a calibration against the truth or the CAD, dipoles against the phantom's).
//!
//! The steps, each of them in [`compare::compare`]:
//! 1. the records are matched by name; names on one side only are [`Warning`]s;
//! 2. matched records without a finite position on either side cannot be compared and are left
//!    out ([`Warning::NoPosition`]);
//! 3. with an [`Alignment`], the estimate is aligned to the reference on the records whose status
//!    is `ok` (all of them if fewer than three are);
//! 4. every matched record's errors are taken; those whose estimate is not `ok` are listed
//!    ([`Warning::NotOk`]) and left out of the summary ([`Outcome::summary`]).
//!
//! [`read_records`] reads either side from calibration.tsv, channels.tsv (the nominal geometry) or
//! dipoles.tsv.

use std::fmt;
use std::path::Path;

use crate::compare::{self, Alignment, Comparison, Record, Stats};
use crate::{io, Result};

/// What is compared.
pub struct Input<'a> {
    /// The estimate.
    pub estimated: &'a [Record],
    /// The reference.
    pub reference: &'a [Record],
}

/// How they are compared. The default: as given, no alignment.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Options {
    /// The alignment of the estimate to the reference before the errors are taken.
    pub alignment: Alignment,
}

/// One side of the comparison.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Side {
    /// The estimate.
    Estimate,
    /// The reference.
    Reference,
}

impl fmt::Display for Side {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Side::Estimate => "the estimate",
            Side::Reference => "the reference",
        })
    }
}

/// Something worth telling that did not stop the comparison.
#[non_exhaustive]
#[derive(Clone, Debug, PartialEq)]
pub enum Warning {
    /// Names on one side only: not in `missing_from`.
    Unmatched {
        /// The side they are missing from.
        missing_from: Side,
        /// The names.
        names: Vec<String>,
    },
    /// Matched rows of one side without a position (n/a), not compared.
    NoPosition {
        /// The side whose rows have no position.
        side: Side,
        /// The names.
        names: Vec<String>,
    },
    /// Rows of the estimate whose status is not `ok`, left out of the alignment and the summary:
    /// (name, status).
    NotOk(Vec<(String, String)>),
}

impl fmt::Display for Warning {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Warning::Unmatched {
                missing_from,
                names,
            } => write!(f, "not in {missing_from}: {}", names.join(", ")),
            Warning::NoPosition { side, names } => write!(
                f,
                "{} rows without a position (n/a) in {side} are not compared: {}",
                names.len(),
                names.join(", ")
            ),
            Warning::NotOk(rows) => write!(
                f,
                "{} rows of the estimate whose status is not ok are left out of the alignment and the \
                 summary: {}",
                rows.len(),
                rows.iter()
                    .map(|(n, s)| format!("{n} ({s})"))
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        }
    }
}

/// The summary of one kind of error over the records whose status is `ok`.
#[derive(Clone, Copy, Debug)]
pub struct Summary {
    /// Position errors (m).
    pub position: Stats,
    /// Orientation errors (rad).
    pub angle: Stats,
    /// Relative gain errors.
    pub gain: Stats,
}

/// What the comparison gives.
#[derive(Clone, Debug)]
pub struct Outcome {
    /// The per-record errors, the alignment, what was left out.
    pub comparison: Comparison,
    /// What is worth telling: unmatched names (estimate's, then reference's), rows without a
    /// position (estimate's, then reference's), rows not ok.
    pub warnings: Vec<Warning>,
}

impl Outcome {
    /// The statistics over the records whose status is `ok`.
    pub fn summary(&self) -> Summary {
        let c = &self.comparison;
        Summary {
            position: c.position(),
            angle: c.angle(),
            gain: c.gain(),
        }
    }

    /// How many compared records have status `ok` (enter the summary).
    pub fn ok(&self) -> usize {
        self.comparison.errors.len() - self.comparison.excluded.len()
    }

    /// How many matched records have no position on one side or the other (not compared).
    pub fn without_position(&self) -> usize {
        let (e, r) = &self.comparison.no_position;
        e.len() + r.len()
    }
}

/// Compares the estimate with the reference (the module doc's steps).
///
/// # Errors
/// As [`compare::compare`]: no record with a position matches, a name repeats, an alignment that
/// fails.
pub fn run(input: &Input, options: &Options) -> Result<Outcome> {
    let comparison = compare::compare(input.estimated, input.reference, options.alignment)?;
    let mut warnings = Vec::new();
    let (not_in_reference, not_in_estimate) = &comparison.unmatched;
    for (missing_from, names) in [
        (Side::Reference, not_in_reference),
        (Side::Estimate, not_in_estimate),
    ] {
        if !names.is_empty() {
            warnings.push(Warning::Unmatched {
                missing_from,
                names: names.clone(),
            });
        }
    }
    let (est, reference) = &comparison.no_position;
    for (side, names) in [(Side::Estimate, est), (Side::Reference, reference)] {
        if !names.is_empty() {
            warnings.push(Warning::NoPosition {
                side,
                names: names.clone(),
            });
        }
    }
    if !comparison.excluded.is_empty() {
        warnings.push(Warning::NotOk(comparison.excluded.clone()));
    }
    Ok(Outcome {
        comparison,
        warnings,
    })
}

/// The records of a calibration table (channel, position, axis, gain, status), a dipole table
/// (source, position, moment's direction and size, status) or a channel table (its nominal
/// geometry), recognised by their `source` or `gain` column.
pub fn read_records(path: &Path) -> Result<Vec<Record>> {
    let table = io::Table::read(path)?;
    if table.column("source").is_some() {
        Ok(io::read_dipoles(path)?
            .into_iter()
            .map(|d| Record {
                name: d.source,
                position: d.position,
                axis: (d.moment.norm() > 0.0).then(|| d.moment.normalize()),
                gain: Some(d.moment.norm()),
                status: Some(d.status),
            })
            .collect())
    } else if table.column("gain").is_some() {
        Ok(io::read_calibration(path)?
            .into_iter()
            .map(|r| Record {
                name: r.channel,
                position: r.position,
                axis: Some(r.axis),
                gain: Some(r.gain),
                status: Some(r.status),
            })
            .collect())
    } else {
        Ok(io::read_channels(path)?
            .iter()
            .filter_map(Record::nominal)
            .collect())
    }
}
