//! The export job: a calibration into the files MNE-Python reads, in two entry points over the
//! writers of [`crate::io::export`] (docs/FORMATS.md says what each file carries).
//!
//! [`fil`]: the FIL-OPMEG files beside a recording `ROOT_meg.bin` that `mne.io.read_raw_fil` reads.
//! 1. `ROOT_positions.tsv` gets the position and axis of every `ok` channel, in the length unit of
//!    [`FilOptions::unit`] (one MNE would read in another unit is refused);
//! 2. when `ROOT_channels.tsv` exists, its `status` is rewritten for every calibrated or MEG
//!    channel (`good` for an `ok` calibration, `bad` for the others), our names matched to its names
//!    exactly or through the OPM suffix conventions ([`Warning::Renamed`]); our channels it lacks are
//!    left out ([`Warning::NotInRecording`]), and without it nothing can be marked bad
//!    ([`Warning::NoChannelsTable`]);
//! 3. with [`FilInput::nominal`], the failed channels marked bad are written to positions.tsv with
//!    their nominal (CAD) geometry; without it they have no position there
//!    ([`Warning::BadWithoutPosition`]);
//! 4. with fiducials, `ROOT_coordsystem.json` (fiducials that define no head frame are refused).
//!
//! [`fine_calibration`]: the lines of a fine-calibration `.dat`
//! (`mne.preprocessing.read_fine_calibration`): per channel its calibrated position and frame and the
//! factor nominal gain / calibrated gain ([`export::fine_calibration`]), one line per recording
//! channel when the recording is given (its own geometry and factor 1 where not calibrated), else
//! one per `ok` channel ([`Warning::CalibratedOnly`]). Factors outside [`PLAUSIBLE_FACTORS`] are
//! refused ([`FineCalError::LargeFactors`]) unless [`FineCalOptions::allow_large_factors`]
//! ([`Warning::LargeFactorsWritten`]); a recording channel with neither a calibration nor a geometry
//! of its own is refused ([`FineCalError::NoGeometry`]).
//!
//! Both stage their files in a caller's [`Outputs`] transaction: the front-end commits them
//! together, all or none.

use std::fmt;
use std::path::{Path, PathBuf};

pub use crate::io::export::{
    Fiducials, FilReport, FineCalError, FineCalOptions, FineCalReport, LargeFactor, LengthUnit,
    RecordingChannel, PLAUSIBLE_FACTORS,
};
use crate::io::{export, Outputs};
use crate::types::{CalibrationRow, ChannelInfo};
use crate::Result;

/// What [`fil`] writes beside a FIL recording.
pub struct FilInput<'a> {
    /// The recording's name without `_meg.bin` (`data/sub-01_task-rest`).
    pub root: &'a Path,
    /// The calibration.
    pub calibration: &'a [CalibrationRow],
    /// Nasion, lpa and rpa, for `ROOT_coordsystem.json`; `None`: none written.
    pub fiducials: Option<&'a Fiducials>,
    /// The nominal (CAD) geometry of the channels (a channels table, matched by our names), written
    /// for the failed ones; `None`: not given, the failed channels have no position.
    pub nominal: Option<&'a [ChannelInfo]>,
}

/// How [`fil`] writes. The default: positions in metres.
#[derive(Clone, Copy, Debug)]
pub struct FilOptions {
    /// The length unit of the files (FIL's own use millimetres).
    pub unit: LengthUnit,
}

impl Default for FilOptions {
    fn default() -> Self {
        FilOptions {
            unit: LengthUnit::Metre,
        }
    }
}

/// What [`fil`] staged and matched.
#[derive(Clone, Debug)]
pub struct FilOutcome {
    /// The files staged, the statuses set and the names matched.
    pub report: FilReport,
    /// The length unit written.
    pub unit: LengthUnit,
    /// What is worth telling, in the order the module doc's steps meet it.
    pub warnings: Vec<Warning>,
}

/// What [`fine_calibration`] makes a fine-calibration file of.
pub struct FineCalInput<'a> {
    /// The calibration.
    pub calibration: &'a [CalibrationRow],
    /// The gain (V/T) with which the recording's data were scaled to tesla.
    pub nominal_gain: f64,
    /// The recording's MEG channels, in its order; `None`: only the `ok` channels are written.
    pub recording: Option<&'a [RecordingChannel]>,
}

/// What [`fine_calibration`] gives.
#[derive(Clone, Debug)]
pub struct FineCalOutcome {
    /// The lines and how each channel was written.
    pub report: FineCalReport,
    /// What is worth telling.
    pub warnings: Vec<Warning>,
}

impl FineCalOutcome {
    /// The file's text ([`export::fine_calibration_text`]).
    pub fn text(&self) -> String {
        export::fine_calibration_text(&self.report.entries)
    }

    /// Stages the file at `path`.
    pub fn stage(&self, tx: &mut Outputs, path: &Path) -> Result<()> {
        Ok(tx.stage_fine_calibration(path, &self.report.entries)?)
    }
}

/// Something worth telling that did not stop the export.
#[non_exhaustive]
#[derive(Clone, Debug, PartialEq)]
pub enum Warning {
    /// Names matched through an OPM suffix convention: (ours, the recording's).
    Renamed(Vec<(String, String)>),
    /// Calibrated channels the recording does not have, left out.
    NotInRecording {
        /// Our names.
        channels: Vec<String>,
        /// The FIL channels table that lacks them; `None`: the recording of a fine-calibration file.
        table: Option<PathBuf>,
    },
    /// No `ROOT_channels.tsv` beside the recording: the failed channels cannot be marked bad.
    NoChannelsTable {
        /// The table looked for.
        table: PathBuf,
    },
    /// Channels marked bad that have no position in positions.tsv, since no nominal geometry was
    /// given: MNE gives them NaN locations.
    BadWithoutPosition {
        /// How many.
        count: usize,
        /// positions.tsv.
        positions: PathBuf,
    },
    /// Factors outside [`PLAUSIBLE_FACTORS`] written, as the options allow.
    LargeFactorsWritten(Vec<LargeFactor>),
    /// No recording given: only the calibrated channels are in the file, and `maxwell_filter` needs
    /// every MEG channel of the recording.
    CalibratedOnly {
        /// How many were written.
        written: usize,
    },
}

impl Warning {
    /// The warning's kind as one word, for counting and for a front-end that returns warnings as
    /// data: `renamed`, `not-in-recording`, `no-channels-table`, `bad-without-position`,
    /// `large-factors-written`, `calibrated-only`.
    pub fn kind(&self) -> &'static str {
        match self {
            Warning::Renamed(_) => "renamed",
            Warning::NotInRecording { .. } => "not-in-recording",
            Warning::NoChannelsTable { .. } => "no-channels-table",
            Warning::BadWithoutPosition { .. } => "bad-without-position",
            Warning::LargeFactorsWritten(_) => "large-factors-written",
            Warning::CalibratedOnly { .. } => "calibrated-only",
        }
    }

    /// The list of [`Warning::LargeFactorsWritten`]: "name (factor), ...".
    pub fn factors_text(factors: &[LargeFactor]) -> String {
        factors
            .iter()
            .map(|c| format!("{} ({:.6})", c.channel, c.factor))
            .collect::<Vec<_>>()
            .join(", ")
    }
}

impl fmt::Display for Warning {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Warning::Renamed(pairs) => write!(
                f,
                "names matched by the OPM suffix conventions: {}",
                pairs
                    .iter()
                    .map(|(a, b)| format!("{a} -> {b}"))
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
            Warning::NotInRecording {
                channels,
                table: Some(t),
            } => write!(
                f,
                "{} calibrated channels are not in {} and were left out (MNE's reader stops at a name it \
                 does not know): {}",
                channels.len(),
                t.display(),
                channels.join(", ")
            ),
            Warning::NotInRecording {
                channels,
                table: None,
            } => write!(
                f,
                "{} calibrated channels are not in the recording and were left out: {}",
                channels.len(),
                channels.join(", ")
            ),
            Warning::NoChannelsTable { table } => write!(
                f,
                "no {} beside the recording, so the channels that failed calibration cannot be marked bad \
                 there; mne.io.read_raw_fil will give them NaN positions without marking them bad",
                table.display()
            ),
            Warning::BadWithoutPosition { count, positions } => write!(
                f,
                "{count} bad channels have no position in {}, so mne.io.read_raw_fil gives them NaN \
                 locations (maxwell_filter, interpolate_bads and forward models need finite ones)",
                positions.display()
            ),
            Warning::LargeFactorsWritten(factors) => write!(
                f,
                "{} factors outside {} to {} written as allowed: {}",
                factors.len(),
                PLAUSIBLE_FACTORS.0,
                PLAUSIBLE_FACTORS.1,
                Warning::factors_text(factors)
            ),
            Warning::CalibratedOnly { written } => write!(
                f,
                "only the {written} calibrated channels were written; maxwell_filter(calibration=) needs \
                 every MEG channel of the recording"
            ),
        }
    }
}

/// Stages the FIL files of `input.root` in `tx` (the module doc's steps 1 to 4).
///
/// # Examples
/// A calibration of two channels, one failed, beside a recording whose channels table lists both:
/// the failed one is marked bad and, given the nominal geometry, written at its CAD position.
/// ```
/// use coilcal::io::Outputs;
/// use coilcal::jobs::export::{fil, FilInput, FilOptions, Warning};
/// use coilcal::types::{CalibrationRow, ChannelInfo};
/// use coilcal::Vec3;
///
/// let dir = tempfile::tempdir()?;
/// let root = dir.path().join("rec");
/// std::fs::write(dir.path().join("rec_channels.tsv"), "name\ttype\tstatus\nA-x\tMEGMAG\tgood\nA-y\tMEGMAG\tgood\n")?;
/// let row = |name: &str, ok: bool| CalibrationRow {
///     channel: name.into(),
///     sensor: "A".into(),
///     position: Vec3::new(0.1, 0.0, 0.05),
///     axis: if name.ends_with('x') { Vec3::x() } else { Vec3::y() },
///     gain: 2.0e9,
///     sd_pos: 1e-4,
///     sd_angle: 1e-3,
///     sd_gain: 1e-3,
///     rel_residual: 1e-3,
///     status: if ok { "ok" } else { "poor-fit" }.into(),
/// };
/// let calibration = [row("A-x", true), row("A-y", false)];
/// let input = FilInput { root: &root, calibration: &calibration, fiducials: None, nominal: None };
/// let mut tx = Outputs::new();
/// let out = fil(&mut tx, &input, &FilOptions::default())?;
/// assert_eq!(out.report.marked_bad.len(), 1);
/// assert!(matches!(out.warnings[..], [Warning::BadWithoutPosition { count: 1, .. }]));
///
/// let nominal = [ChannelInfo {
///     channel: "A-y".into(),
///     sensor: Some("A".into()),
///     nominal_position: Some(Vec3::new(0.1, 0.0, 0.06)),
///     nominal_axis: Some(Vec3::y()),
///     bad: false,
///     session: None,
/// }];
/// let input = FilInput { nominal: Some(&nominal), ..input };
/// let mut tx = Outputs::new();
/// let out = fil(&mut tx, &input, &FilOptions::default())?;
/// assert_eq!(out.report.nominal, ["A-y"]);
/// assert!(out.warnings.is_empty());
/// tx.commit()?;
/// assert_eq!(std::fs::read_to_string(dir.path().join("rec_positions.tsv"))?.lines().count(), 3);
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
pub fn fil(tx: &mut Outputs, input: &FilInput, options: &FilOptions) -> Result<FilOutcome> {
    let report = tx.stage_fil_with_nominal(
        input.root,
        input.calibration,
        options.unit,
        input.fiducials,
        input.nominal.unwrap_or_default(),
    )?;
    let mut warnings = Vec::new();
    if !report.renamed.is_empty() {
        warnings.push(Warning::Renamed(report.renamed.clone()));
    }
    if !report.unmatched.is_empty() {
        warnings.push(Warning::NotInRecording {
            channels: report.unmatched.clone(),
            table: report.channels.clone(),
        });
    }
    match &report.channels {
        Some(_) => {
            let left_out = report.marked_bad.len() - report.nominal.len();
            if left_out > 0 && input.nominal.is_none() {
                warnings.push(Warning::BadWithoutPosition {
                    count: left_out,
                    positions: report.positions.clone(),
                });
            }
        }
        None => warnings.push(Warning::NoChannelsTable {
            table: export::fil_paths(input.root).1,
        }),
    }
    Ok(FilOutcome {
        report,
        unit: options.unit,
        warnings,
    })
}

/// The lines of a fine-calibration file (the module doc's second part); stage them with
/// [`FineCalOutcome::stage`].
///
/// # Errors
/// [`FineCalError::LargeFactors`] for factors outside [`PLAUSIBLE_FACTORS`] not allowed,
/// [`FineCalError::NoGeometry`] for recording channels with nothing to write, and the other
/// refusals of [`export::fine_calibration`].
///
/// # Examples
/// Two channels calibrated at 2.0e9 and 2.5e9 V/T, data scaled with 2.2e9 V/T:
/// ```
/// use coilcal::jobs::export::{fine_calibration, FineCalInput, FineCalOptions, Warning};
/// use coilcal::types::CalibrationRow;
/// use coilcal::Vec3;
///
/// let row = |name: &str, gain: f64| CalibrationRow {
///     channel: name.into(),
///     sensor: "A".into(),
///     position: Vec3::new(0.1, 0.0, 0.05),
///     axis: if name.ends_with('x') { Vec3::x() } else { Vec3::y() },
///     gain,
///     sd_pos: 1e-4,
///     sd_angle: 1e-3,
///     sd_gain: 1e-3,
///     rel_residual: 1e-3,
///     status: "ok".into(),
/// };
/// let calibration = [row("A-x", 2.0e9), row("A-y", 2.5e9)];
/// let input = FineCalInput { calibration: &calibration, nominal_gain: 2.2e9, recording: None };
/// let out = fine_calibration(&input, &FineCalOptions::default())?;
/// assert_eq!(out.report.entries[1].factor, 2.2e9 / 2.5e9);
/// assert!(out.text().starts_with("A-x 0.100000 0.000000 0.050000 "));
/// assert_eq!(out.warnings, [Warning::CalibratedOnly { written: 2 }]);
/// # Ok::<(), coilcal::io::export::FineCalError>(())
/// ```
pub fn fine_calibration(
    input: &FineCalInput,
    options: &FineCalOptions,
) -> std::result::Result<FineCalOutcome, FineCalError> {
    let report = export::fine_calibration(
        input.calibration,
        input.nominal_gain,
        input.recording,
        *options,
    )?;
    let mut warnings = Vec::new();
    if !report.large.is_empty() {
        warnings.push(Warning::LargeFactorsWritten(report.large.clone()));
    }
    if !report.renamed.is_empty() {
        warnings.push(Warning::Renamed(report.renamed.clone()));
    }
    if !report.unmatched.is_empty() {
        warnings.push(Warning::NotInRecording {
            channels: report.unmatched.clone(),
            table: None,
        });
    }
    if input.recording.is_none() {
        warnings.push(Warning::CalibratedOnly {
            written: report.entries.len(),
        });
    }
    Ok(FineCalOutcome { report, warnings })
}
