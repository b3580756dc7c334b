//! The localization job: one magnetic dipole fitted to each phantom source, with a calibrated (or
//! nominal) array geometry.
//!
//! The steps:
//! 1. the options are checked ([`check_options`]): the goodness-of-fit limit in 0 to 1, a gain
//!    for every channel positive, the outlier-rejection factor above 1, a side rule's direction
//!    finite and not zero, the search region six finite bounds with each minimum below its maximum;
//! 2. the phantom's channels are matched to the sensors by name, the excluded ones masked
//!    ([`prepare`]): an excluded name that is no sensor and a phantom channel without a sensor are
//!    [`Warning`]s, not errors;
//! 3. the channels the phantom and the sensors share after the exclusions are counted
//!    ([`Prepared::check`]): a dipole has 6 parameters, so fewer than 6 is refused
//!    ([`Refused::TooFewChannels`]) whatever the data;
//! 4. each source is fitted on its own ([`dipole::localize`], or [`dipole::localize_rejecting`]
//!    with [`Options::reject_outliers`]), the sources in parallel ([`fit`]);
//! 5. each source gets its status ([`Status::of`]): `no-dof` (fitted with as many channels as
//!    parameters: any data fit exactly), else `region-boundary` (on the boundary of the search
//!    region: the region, not the data, placed it), else `side-rule` (a mirror candidate fits as
//!    well and the side rule chose), else `ok`; a source that could not be fitted is
//!    `not-localized`, with its reason. The first three are [`Warning`]s too.
//!
//! A source that cannot be localized does not stop the others: the job fails only when its options
//! or inputs are refused. [`read_sensors`] reads the sensors from calibration.tsv (its `ok` rows)
//! or channels.tsv (the nominal geometry, with one gain for all).

use std::fmt;
use std::path::Path;

use rayon::prelude::*;

use crate::dipole::{self, Candidate, DipoleFit, DipoleParams, SearchRegion, SensorChannel, Side};
use crate::io;
use crate::types::{DipoleRow, Responses};
use crate::{Error, Refused, Result, Vec3};

/// A sensor channel with its name.
#[derive(Clone, Debug, PartialEq)]
pub struct Sensor {
    /// The channel's name, as the phantom data name it.
    pub name: String,
    /// Its position, axis and gain.
    pub channel: SensorChannel,
}

/// What is localized.
pub struct Input<'a> {
    /// The array's channels.
    pub sensors: &'a [Sensor],
    /// The phantom data: one row per channel, one column per source (V); the rows are matched to
    /// the sensors by name, a missing value (`None`) leaves the channel out of that source's fit.
    pub phantom: &'a Responses,
}

/// How the sources are localized. The defaults: every fit accepted, no channel left out, no
/// outlier rejection, the sensors' bounding box grown by 5 cm, the head side of the array.
#[derive(Clone, Debug, PartialEq)]
pub struct Options {
    /// One gain (V/T) for every channel in place of the sensors' own; `None`: their own.
    pub gain: Option<f64>,
    /// A source whose goodness of fit is below this (0 to 1) is not localized.
    pub min_gof: f64,
    /// Channels left out, by name.
    pub exclude: Vec<String>,
    /// Refit without the worst channel while its residual exceeds this many times the RMS
    /// residual ([`dipole::localize_rejecting`]); `None`: no rejection.
    pub reject_outliers: Option<f64>,
    /// The search box, xmin,ymin,zmin,xmax,ymax,zmax (m): it bounds the result, not only the grid;
    /// `None`: the sensors' bounding box grown by 5 cm.
    pub region: Option<Vec<f64>>,
    /// Which of two candidates that fit equally well is reported.
    pub side: Side,
}

impl Default for Options {
    fn default() -> Self {
        Options {
            gain: None,
            min_gof: 0.0,
            exclude: Vec::new(),
            reject_outliers: None,
            region: None,
            side: Side::Head,
        }
    }
}

/// A source's status, the `status` word of dipoles.tsv (docs/FORMATS.md).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Status {
    /// Localized, and nothing to say against it.
    Ok,
    /// Fitted with as many channels as parameters: any data fit exactly, so its gof means nothing.
    NoDof,
    /// On the boundary of the search region: it would fit better outside.
    RegionBoundary,
    /// A mirror candidate fits as well, and the side rule chose.
    SideRule,
    /// Not localized (the fit failed, or its gof is below the limit).
    NotLocalized,
}

impl Status {
    /// The status of a fit (module doc, step 5).
    pub fn of(fit: &DipoleFit) -> Status {
        if fit.dof == 0 {
            Status::NoDof
        } else if fit.at_region_boundary {
            Status::RegionBoundary
        } else if !fit.rivals.is_empty() {
            Status::SideRule
        } else {
            Status::Ok
        }
    }

    /// The word of dipoles.tsv.
    pub fn word(self) -> &'static str {
        match self {
            Status::Ok => "ok",
            Status::NoDof => "no-dof",
            Status::RegionBoundary => "region-boundary",
            Status::SideRule => "side-rule",
            Status::NotLocalized => "not-localized",
        }
    }
}

impl fmt::Display for Status {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.word())
    }
}

/// Something worth telling that did not stop the localization.
#[non_exhaustive]
#[derive(Clone, Debug, PartialEq)]
pub enum Warning {
    /// Rows of a calibration table whose status is not `ok`, left out ([`read_sensors`]).
    NotOk(Vec<String>),
    /// A channel of a channel table without nominal geometry, left out ([`read_sensors`]).
    NoNominalGeometry {
        /// The channel.
        channel: String,
        /// The table (a path, for messages).
        table: String,
    },
    /// An excluded name that is not among the sensors.
    ExcludedUnknown(String),
    /// Phantom channels without a sensor of their name, left out.
    NoSensor(Vec<String>),
    /// A source fitted with as many channels as parameters (status `no-dof`).
    NoDof {
        /// The source.
        source: String,
        /// Its goodness of fit (meaningless).
        gof: f64,
    },
    /// A source on the boundary of the search region (status `region-boundary`).
    RegionBoundary {
        /// The source.
        source: String,
        /// Its position (m).
        position: Vec3,
    },
    /// A source with mirror candidates that fit as well, chosen by the side rule (status
    /// `side-rule`).
    SideRule {
        /// The source.
        source: String,
        /// The chosen position (m).
        position: Vec3,
        /// Its goodness of fit.
        gof: f64,
        /// The other candidates.
        rivals: Vec<Candidate>,
        /// The side rule that chose.
        side: Side,
    },
}

/// A position in mm, as the warnings give it.
fn mm(p: &Vec3) -> String {
    format!("({:.2}, {:.2}, {:.2}) mm", p.x * 1e3, p.y * 1e3, p.z * 1e3)
}

impl fmt::Display for Warning {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Warning::NotOk(channels) => write!(
                f,
                "{} channels without status ok are left out: {}",
                channels.len(),
                channels.join(", ")
            ),
            Warning::NoNominalGeometry { channel, table } => write!(
                f,
                "channel {channel} has no nominal geometry in {table}; left out"
            ),
            Warning::ExcludedUnknown(name) => write!(
                f,
                "the channels left out name {name}, which is not among the sensors"
            ),
            Warning::NoSensor(channels) => write!(
                f,
                "phantom channels without sensor geometry are left out: {}",
                channels.join(", ")
            ),
            Warning::NoDof { source, gof } => write!(
                f,
                "{source}: fitted with 6 channels for 6 parameters; any data fit exactly, so its gof \
                 {gof:.4} means nothing (status no-dof)"
            ),
            Warning::RegionBoundary { source, position } => write!(
                f,
                "{source}: the fit at {} is on the boundary of the search region; it would fit better \
                 outside (status region-boundary): widen the region if the source can be there",
                mm(position)
            ),
            Warning::SideRule {
                source,
                position,
                gof,
                rivals,
                side,
            } => write!(
                f,
                "{source}: the data fit equally well at {} (gof {gof:.4}) and at {} — mirror images \
                 through the array; the side rule {side} chose {} (status side-rule)",
                mm(position),
                rivals_text(rivals),
                mm(position)
            ),
        }
    }
}

/// The rival candidates of a side-rule warning: "(x, y, z) mm (gof g) and ...".
pub fn rivals_text(rivals: &[Candidate]) -> String {
    rivals
        .iter()
        .map(|r| format!("{} (gof {:.4})", mm(&r.position), r.gof))
        .collect::<Vec<_>>()
        .join(" and ")
}

/// One source's fit.
#[derive(Debug)]
pub struct Localized {
    /// The fit.
    pub fit: DipoleFit,
    /// The channels rejected as outliers, in the order they were dropped.
    pub rejected: Vec<String>,
    /// Its status (never [`Status::NotLocalized`]).
    pub status: Status,
}

/// One source's result.
#[derive(Debug)]
pub struct SourceResult {
    /// The source's name (the phantom data's column).
    pub name: String,
    /// Its fit, or why it could not be localized.
    pub result: std::result::Result<Localized, Error>,
}

impl SourceResult {
    /// The source's status.
    pub fn status(&self) -> Status {
        self.result
            .as_ref()
            .map_or(Status::NotLocalized, |l| l.status)
    }

    /// The warning of the source's status, if it has one (`side`: the side rule that chose).
    pub fn warning(&self, side: Side) -> Option<Warning> {
        source_warning(self, side)
    }

    /// The row of dipoles.tsv (NaN where not localized).
    pub fn row(&self) -> DipoleRow {
        match &self.result {
            Ok(l) => DipoleRow {
                source: self.name.clone(),
                position: l.fit.position,
                moment: l.fit.moment,
                gof: l.fit.gof,
                sd_pos: l.fit.sd_position.unwrap_or(f64::NAN),
                status: l.status.word().into(),
            },
            Err(_) => DipoleRow {
                source: self.name.clone(),
                position: Vec3::repeat(f64::NAN),
                moment: Vec3::repeat(f64::NAN),
                gof: f64::NAN,
                sd_pos: f64::NAN,
                status: Status::NotLocalized.word().into(),
            },
        }
    }
}

/// What the localization gives.
#[derive(Debug)]
pub struct Outcome {
    /// One result per source, in the phantom data's order.
    pub sources: Vec<SourceResult>,
    /// How many sensors there are.
    pub sensors: usize,
    /// How many channels the phantom and the sensors share after the exclusions.
    pub usable: usize,
    /// What is worth telling, in the order it was met: the matching's, then each source's.
    pub warnings: Vec<Warning>,
}

impl Outcome {
    /// The rows of dipoles.tsv.
    pub fn rows(&self) -> Vec<DipoleRow> {
        self.sources.iter().map(SourceResult::row).collect()
    }

    /// How many sources were localized (any status but `not-localized`).
    pub fn localized(&self) -> usize {
        self.sources.iter().filter(|s| s.result.is_ok()).count()
    }
}

/// Reads the sensors from calibration.tsv (its rows of status `ok`, with their gains or `gain` for
/// all) or channels.tsv (recognised by having no `gain` column: its nominal geometry with `gain`,
/// which it then needs), with the warnings of the rows left out.
///
/// # Errors
/// A file error; [`Refused::NominalWithoutGain`] for channels.tsv without `gain`.
pub fn read_sensors(path: &Path, gain: Option<f64>) -> Result<(Vec<Sensor>, Vec<Warning>)> {
    let table = io::Table::read(path)?;
    let mut warnings = Vec::new();
    let sensor = |name: &str, position, axis, gain| Sensor {
        name: name.to_string(),
        channel: SensorChannel::new(position, axis, gain),
    };
    if table.column("gain").is_some() {
        let rows = io::read_calibration(path)?;
        let skipped: Vec<String> = rows
            .iter()
            .filter(|r| r.status != "ok")
            .map(|r| r.channel.clone())
            .collect();
        if !skipped.is_empty() {
            warnings.push(Warning::NotOk(skipped));
        }
        let sensors = rows
            .iter()
            .filter(|r| r.status == "ok")
            .map(|r| sensor(&r.channel, r.position, r.axis, gain.unwrap_or(r.gain)))
            .collect();
        return Ok((sensors, warnings));
    }
    let gain = gain.ok_or_else(|| Refused::NominalWithoutGain {
        table: path.display().to_string(),
    })?;
    let rows = io::read_channels(path)?;
    let mut sensors = Vec::new();
    for r in rows.iter().filter(|r| !r.bad) {
        match (r.nominal_position, r.nominal_axis) {
            (Some(p), Some(n)) => sensors.push(sensor(&r.channel, p, n, gain)),
            _ => warnings.push(Warning::NoNominalGeometry {
                channel: r.channel.clone(),
                table: path.display().to_string(),
            }),
        }
    }
    Ok((sensors, warnings))
}

/// Step 1: the options on their own, in the order the module doc lists them; the search region
/// they give.
pub fn check_options(options: &Options) -> Result<SearchRegion> {
    if !(0.0..=1.0).contains(&options.min_gof) {
        return Err(Refused::MinGofRange {
            given: options.min_gof,
        }
        .into());
    }
    if let Some(g) = options.gain {
        if !(g.is_finite() && g > 0.0) {
            return Err(Refused::GainNotPositive { given: g }.into());
        }
    }
    if let Some(k) = options.reject_outliers {
        if dipole::check_rejection_factor(k).is_err() {
            return Err(Refused::RejectionFactor { given: k }.into());
        }
    }
    if let Side::Toward(d) = options.side {
        if !(d.iter().all(|v| v.is_finite()) && d.norm() > 0.0) {
            return Err(Refused::SideDirection { direction: d }.into());
        }
    }
    region(options.region.as_deref())
}

/// The search region of [`Options::region`].
fn region(bounds: Option<&[f64]>) -> Result<SearchRegion> {
    let b = match bounds {
        None => return Ok(SearchRegion::SensorBox { margin: 0.05 }),
        Some(b) => b,
    };
    if b.len() != 6 {
        return Err(Refused::RegionBounds { count: b.len() }.into());
    }
    if b.iter().any(|v| !v.is_finite()) {
        return Err(Refused::RegionNotFinite { bounds: b.to_vec() }.into());
    }
    let (min, max) = (Vec3::new(b[0], b[1], b[2]), Vec3::new(b[3], b[4], b[5]));
    if let Some(axis) = (0..3).find(|&k| min[k] >= max[k]) {
        return Err(Refused::RegionOrder {
            axis,
            min: min[axis],
            max: max[axis],
        }
        .into());
    }
    Ok(SearchRegion::Box { min, max })
}

/// The phantom's channels matched to the sensors (step 2).
#[derive(Clone, Debug)]
pub struct Prepared {
    /// The sensors' channels, [`Options::gain`] applied.
    pub channels: Vec<SensorChannel>,
    /// For each sensor, its row in the phantom data.
    pub row_of: Vec<Option<usize>>,
    /// For each sensor, whether it is used (not excluded).
    pub mask: Vec<bool>,
    /// The channels the phantom and the sensors share after the exclusions.
    pub usable: usize,
    /// The search region.
    pub region: SearchRegion,
    /// The matching's warnings: excluded names that are no sensor, phantom channels without one.
    pub warnings: Vec<Warning>,
}

impl Prepared {
    /// Step 3: too few shared channels for a dipole's 6 parameters is refused (as many leaves the
    /// goodness of fit no check, but is fitted: status `no-dof`).
    pub fn check(&self) -> Result<()> {
        if self.usable < 6 {
            return Err(Refused::TooFewChannels {
                usable: self.usable,
            }
            .into());
        }
        Ok(())
    }
}

/// Step 2: matches the phantom's channels to the sensors and masks the excluded ones (the region
/// from [`check_options`]).
pub fn prepare(input: &Input, options: &Options, region: SearchRegion) -> Prepared {
    let names: Vec<&str> = input.sensors.iter().map(|s| s.name.as_str()).collect();
    let mut warnings: Vec<Warning> = options
        .exclude
        .iter()
        .zip(crate::io::export::match_names(&options.exclude, &names))
        .filter(|(_, found)| found.is_none())
        .map(|(name, _)| Warning::ExcludedUnknown(name.clone()))
        .collect();
    let phantom = &input.phantom.channels;
    let unknown: Vec<String> = phantom
        .iter()
        .zip(crate::io::export::match_names(phantom, &names))
        .filter(|(_, f)| f.is_none())
        .map(|(c, _)| c.clone())
        .collect();
    if !unknown.is_empty() {
        warnings.push(Warning::NoSensor(unknown));
    }
    let channels: Vec<SensorChannel> = input
        .sensors
        .iter()
        .map(|s| match options.gain {
            Some(g) => SensorChannel {
                gain: g,
                ..s.channel
            },
            None => s.channel,
        })
        .collect();
    let row_of = crate::io::export::match_names(&names, phantom);
    let mask: Vec<bool> = crate::io::export::match_names(&names, &options.exclude)
        .iter()
        .map(Option::is_none)
        .collect();
    let usable = (0..channels.len())
        .filter(|&i| mask[i] && row_of[i].is_some())
        .count();
    Prepared {
        channels,
        row_of,
        mask,
        usable,
        region,
        warnings,
    }
}

/// Steps 4 and 5: every source fitted (in parallel) and given its status; the warnings are the
/// matching's, then each source's.
pub fn fit(input: &Input, prepared: &Prepared, options: &Options) -> Outcome {
    let phantom = input.phantom;
    let params = DipoleParams {
        mask: Some(prepared.mask.clone()),
        min_gof: options.min_gof,
        region: prepared.region,
        side: options.side,
        ..Default::default()
    };
    let sources: Vec<SourceResult> = phantom
        .excitations
        .par_iter()
        .enumerate()
        .map(|(s, name)| {
            let data: Vec<f64> = prepared
                .row_of
                .iter()
                .map(|r| r.and_then(|i| phantom.values[i][s]).unwrap_or(f64::NAN))
                .collect();
            SourceResult {
                name: name.clone(),
                result: fit_source(input.sensors, &prepared.channels, &data, &params, options),
            }
        })
        .collect();
    let mut warnings = prepared.warnings.clone();
    warnings.extend(
        sources
            .iter()
            .filter_map(|s| source_warning(s, options.side)),
    );
    Outcome {
        sources,
        sensors: prepared.channels.len(),
        usable: prepared.usable,
        warnings,
    }
}

/// One source's fit with its status (step 4).
fn fit_source(
    sensors: &[Sensor],
    channels: &[SensorChannel],
    data: &[f64],
    params: &DipoleParams,
    options: &Options,
) -> std::result::Result<Localized, Error> {
    let (fit, rejected) = match options.reject_outliers {
        None => (dipole::localize(channels, data, params)?, Vec::new()),
        Some(k) => {
            let (fit, rejected) = dipole::localize_rejecting(channels, data, params, k)?;
            let names = rejected.iter().map(|&i| sensors[i].name.clone()).collect();
            (fit, names)
        }
    };
    let status = Status::of(&fit);
    Ok(Localized {
        fit,
        rejected,
        status,
    })
}

/// The warning of a source's status, if it has one.
fn source_warning(source: &SourceResult, side: Side) -> Option<Warning> {
    let l = source.result.as_ref().ok()?;
    let name = source.name.clone();
    match l.status {
        Status::NoDof => Some(Warning::NoDof {
            source: name,
            gof: l.fit.gof,
        }),
        Status::RegionBoundary => Some(Warning::RegionBoundary {
            source: name,
            position: l.fit.position,
        }),
        Status::SideRule => Some(Warning::SideRule {
            source: name,
            position: l.fit.position,
            gof: l.fit.gof,
            rivals: l.fit.rivals.clone(),
            side,
        }),
        Status::Ok | Status::NotLocalized => None,
    }
}

/// Localizes every source of `input` (the module doc's steps).
///
/// # Examples
/// The paper lab's phantom dipoles, seen by its OPM array at the channels' true geometry:
/// ```
/// use coilcal::dipole::SensorChannel;
/// use coilcal::jobs::localize::{run, Input, Options, Sensor, Status};
/// use coilcal_sim::paper::{PaperConfig, PaperLab};
/// use coilcal::types::Responses;
///
/// let lab = PaperLab::new(&PaperConfig::default())?;
/// let sensors: Vec<Sensor> = lab
///     .opm
///     .iter()
///     .map(|c| Sensor { name: c.name.clone(), channel: SensorChannel::new(c.position, c.axis, c.gain) })
///     .collect();
/// let (channels, sources, values) = lab.phantom();
/// let phantom = Responses::complete(channels, sources, values);
/// let out = run(&Input { sensors: &sensors, phantom: &phantom }, &Options::default())?;
/// for (source, truth) in out.sources.iter().zip(&lab.phantom) {
///     let fit = source.result.as_ref().expect("localized");
///     assert_eq!(fit.status, Status::Ok);
///     assert!((fit.fit.position - truth.position).norm() < 1e-4); // m
/// }
/// # Ok::<(), coilcal::Error>(())
/// ```
///
/// # Errors
/// A refused option ([`check_options`]) or too few shared channels ([`Prepared::check`]).
pub fn run(input: &Input, options: &Options) -> Result<Outcome> {
    let region = check_options(options)?;
    let prepared = prepare(input, options, region);
    prepared.check()?;
    Ok(fit(input, &prepared, options))
}

/// Why a side rule's text is not one: the words of [`parse_side`].
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum SideText {
    /// Not a word, nor numbers separated by commas.
    #[error("`{0}` is not head, away, best-fit or a direction x,y,z")]
    NotUnderstood(String),
    /// Numbers, but not three.
    #[error("a direction takes three numbers x,y,z, got `{0}`")]
    NotThree(String),
    /// Three numbers that make no direction (zero or not finite).
    #[error("the direction `{0}` must be finite and not zero")]
    NoDirection(String),
}

/// The side rule of a text: `head`, `away`, `best-fit`, or a direction `x,y,z` (the candidate
/// farthest along it; finite and not zero).
pub fn parse_side(text: &str) -> std::result::Result<Side, SideText> {
    match text {
        "head" => return Ok(Side::Head),
        "away" => return Ok(Side::Away),
        "best-fit" => return Ok(Side::BestFit),
        _ => {}
    }
    let v: Vec<f64> = text
        .split(',')
        .map(|t| t.trim().parse::<f64>())
        .collect::<std::result::Result<_, _>>()
        .map_err(|_| SideText::NotUnderstood(text.to_string()))?;
    let d = match v[..] {
        [x, y, z] => Vec3::new(x, y, z),
        _ => return Err(SideText::NotThree(text.to_string())),
    };
    if !(d.iter().all(|c| c.is_finite()) && d.norm() > 0.0) {
        return Err(SideText::NoDirection(text.to_string()));
    }
    Ok(Side::Toward(d))
}

impl fmt::Display for Side {
    /// The side rule as [`parse_side`] reads it.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Side::Head => f.write_str("head"),
            Side::Away => f.write_str("away"),
            Side::BestFit => f.write_str("best-fit"),
            Side::Toward(d) => write!(f, "{},{},{}", d.x, d.y, d.z),
        }
    }
}
