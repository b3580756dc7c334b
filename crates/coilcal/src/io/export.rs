//! Outputs for MNE-Python: the files `mne.io.read_raw_fil` reads beside a FIL-OPMEG recording
//! (`ROOT_positions.tsv`, the `status` of `ROOT_channels.tsv`, `ROOT_coordsystem.json`) and the
//! fine-calibration `.dat` of `mne.preprocessing.read_fine_calibration` (MaxFilter's format).
//!
//! What each carries (docs/FORMATS.md says the same):
//!
//! - **FIL files**: position and sensitive axis of every `ok` channel, status `good` for them and `bad`
//!   for the others (both rewritten on every export); the reader builds the in-plane axes itself and
//!   takes `cal` from the `units` column, so gains are lost. Fiducials that define no head frame are
//!   refused ([`Fiducials::degenerate`]).
//! - **fine calibration**: per channel the position, a right-handed frame (ex, ey, ez) with ez the
//!   sensitive axis, and one factor, nominal gain / calibrated gain (what multiplies data scaled with
//!   the nominal gain to give tesla); `maxwell_filter` applies orientation and factor, never positions.
//!   Refused ([`fine_calibration`]): factors outside [`PLAUSIBLE_FACTORS`] unless allowed, gains that
//!   are not positive and finite, and two names that are one without whitespace.
//!
//! The in-plane axes of a channel ([`frames`]) come from the sensor's other channel where there is one,
//! as MNE's OPM readers lay them out: with ez = n the channel's axis and m the next calibrated
//! channel of the same sensor, ey = (m − (m·ez) ez)/‖·‖ and ex = ey × ez, so that (ex, ey, ez) is
//! orthonormal and right-handed (ex × ey = ez). A channel alone in its sensor gets the frame of MNE's
//! `_get_plane_vectors` (ex along the coordinate axis least aligned with ez, orthogonalised).
//!
//! Names of a calibration and of a recording are matched by [`match_channels`]: exactly, else through
//! the common OPM axis-suffix conventions (`-bx`, `-X`, `_x`, `[X]`, case-insensitive).

use std::collections::HashMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use super::{FileError, Outputs, Table};
use crate::num::fmt_num;
use crate::types::{CalibrationRow, ChannelInfo, DipoleRow};
use crate::Vec3;

/// The length unit of exported positions.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LengthUnit {
    /// Metres (SI, coilcal's own).
    Metre,
    /// Millimetres (what FIL's own files use).
    Millimetre,
}

impl LengthUnit {
    /// Numbers per metre.
    pub fn per_metre(self) -> f64 {
        match self {
            LengthUnit::Metre => 1.0,
            LengthUnit::Millimetre => 1e3,
        }
    }

    /// The unit's symbol.
    pub fn symbol(self) -> &'static str {
        match self {
            LengthUnit::Metre => "m",
            LengthUnit::Millimetre => "mm",
        }
    }
}

/// How a name was matched by [`match_channels`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MatchKind {
    /// The same name.
    Exact,
    /// The same sensor and axis under another OPM suffix convention (`S1A-bx` and `S1A-X`).
    Suffix,
}

/// The (sensor, axis) key of an OPM channel name under the common suffix conventions, lower-cased:
/// `S1A-bx`, `S1A-BX`, `S1A-X`, `S1A_x`, `S1A [X]`, `S1A-[X]`, `S1Ax` all give `("s1a", 'x')`.
pub fn channel_key(name: &str) -> Option<(String, char)> {
    let lower = name.trim().to_lowercase();
    let (stem, axis) = if let Some(s) = lower.strip_suffix(']') {
        let (stem, inner) = s.rsplit_once('[')?;
        let inner = inner.trim();
        let axis = inner.strip_prefix('b').unwrap_or(inner);
        if axis.len() != 1 {
            return None;
        }
        (stem, axis.chars().next()?)
    } else {
        let axis = lower.chars().last()?;
        let stem = &lower[..lower.len() - 1];
        // `-bx`: drop the `b` only after a separator, so that a sensor named `...b` keeps its name.
        let stem = match stem.strip_suffix('b') {
            Some(s) if s.ends_with(['-', '_', ' ']) => s,
            _ => stem,
        };
        (stem, axis)
    };
    if !matches!(axis, 'x' | 'y' | 'z') {
        return None;
    }
    let stem = stem.trim_end_matches(['-', '_', ' ']).trim();
    if stem.is_empty() {
        return None;
    }
    Some((stem.to_string(), axis))
}

/// For each of `wanted`, the index of the same name in `names` (the first, if it repeats), by
/// hashing: linear in the number of names, as matching phantom rows to sensors must be at 10⁵
/// channels.
pub fn match_names<S: AsRef<str>, T: AsRef<str>>(wanted: &[S], names: &[T]) -> Vec<Option<usize>> {
    let mut index: std::collections::HashMap<&str, usize> =
        std::collections::HashMap::with_capacity(names.len());
    for (i, n) in names.iter().enumerate() {
        index.entry(n.as_ref()).or_insert(i);
    }
    wanted
        .iter()
        .map(|w| index.get(w.as_ref()).copied())
        .collect()
}

/// For each of `ours`, the index in `theirs` of the same channel and how it was matched: the same
/// name, else the same [`channel_key`] when exactly one of each side has it. Linear in the names.
pub fn match_channels<S: AsRef<str>, T: AsRef<str>>(
    ours: &[S],
    theirs: &[T],
) -> Vec<Option<(usize, MatchKind)>> {
    let exact = match_names(ours, theirs);
    let mut taken = vec![false; theirs.len()];
    for j in exact.iter().flatten() {
        taken[*j] = true;
    }
    // Keys seen once on each side among the names not matched exactly; a repeated key matches nothing.
    let count = |names: &mut dyn Iterator<Item = (usize, &str)>| {
        let mut m: HashMap<(String, char), Option<usize>> = HashMap::new();
        for (i, n) in names {
            if let Some(k) = channel_key(n) {
                m.entry(k).and_modify(|v| *v = None).or_insert(Some(i));
            }
        }
        m
    };
    let theirs_keys = count(
        &mut theirs
            .iter()
            .enumerate()
            .filter(|(j, _)| !taken[*j])
            .map(|(j, n)| (j, n.as_ref())),
    );
    let ours_keys = count(
        &mut ours
            .iter()
            .enumerate()
            .filter(|(i, _)| exact[*i].is_none())
            .map(|(i, n)| (i, n.as_ref())),
    );
    exact
        .iter()
        .enumerate()
        .map(|(i, e)| match e {
            Some(j) => Some((*j, MatchKind::Exact)),
            None => {
                let k = channel_key(ours[i].as_ref())?;
                match (ours_keys.get(&k), theirs_keys.get(&k)) {
                    (Some(Some(_)), Some(Some(j))) => Some((*j, MatchKind::Suffix)),
                    _ => None,
                }
            }
        })
        .collect()
}

/// Two unit vectors orthogonal to the unit `ez`, as MNE's `mne.io.fil.sensors._get_plane_vectors`:
/// ex along the coordinate axis chosen there, orthogonalised, and ey = ez × ex.
pub fn plane_vectors(ez: &Vec3) -> (Vec3, Vec3) {
    let mut ex = Vec3::zeros();
    if (1.0 - ez.z.abs()).abs() < 1e-5 {
        ex.x = 1.0;
    } else if ez.y < ez.z {
        ex[if ez.x < ez.y { 0 } else { 1 }] = 1.0;
    } else {
        ex[if ez.x < ez.z { 0 } else { 2 }] = 1.0;
    }
    ex -= ez * ez.dot(&ex);
    ex /= ex.norm();
    (ex, ez.cross(&ex))
}

/// The frame (ex, ey, ez) of each channel: ez its unit axis, the in-plane axes from the next channel
/// of the same sensor (in the order given, cyclically) whose axis is finite and not parallel to it,
/// else [`plane_vectors`]. NaN where the axis is not finite.
pub fn frames(sensors: &[&str], axes: &[Vec3]) -> Vec<[Vec3; 3]> {
    let mut members: HashMap<&str, Vec<usize>> = HashMap::new();
    for (i, s) in sensors.iter().enumerate() {
        members.entry(s).or_default().push(i);
    }
    (0..axes.len())
        .map(|i| {
            let ez = axes[i] / axes[i].norm();
            if !ez.iter().all(|v| v.is_finite()) {
                return [Vec3::repeat(f64::NAN); 3];
            }
            let group = &members[sensors[i]];
            let at = group.iter().position(|&k| k == i).unwrap_or(0);
            let other = (1..group.len())
                .map(|s| axes[group[(at + s) % group.len()]])
                .find_map(|m| {
                    let m = m / m.norm();
                    let t = m - ez * ez.dot(&m);
                    (t.iter().all(|v| v.is_finite()) && t.norm() > 1e-6).then(|| t / t.norm())
                });
            let (ex, ey) = match other {
                Some(ey) => (ey.cross(&ez), ey),
                None => plane_vectors(&ez),
            };
            [ex, ey, ez]
        })
        .collect()
}

/// The unit MNE's FIL reader infers from positions (`mne.io.fil.sensors._size2units`): the norm of
/// the per-axis spread between the 10th and 90th percentile (NumPy's linear interpolation), read as
/// m from 0.05 to 0.5, dm to 5, cm to 50, mm to 500; outside those, as it stands.
fn mne_length_scale(size: f64) -> f64 {
    if (0.05..0.5).contains(&size) {
        1.0
    } else if (0.5..5.0).contains(&size) {
        10.0
    } else if (5.0..50.0).contains(&size) {
        100.0
    } else if (50.0..500.0).contains(&size) {
        1000.0
    } else {
        1.0
    }
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    let h = q * (sorted.len() - 1) as f64;
    let lo = h.floor() as usize;
    let hi = (lo + 1).min(sorted.len() - 1);
    sorted[lo] + (h - lo as f64) * (sorted[hi] - sorted[lo])
}

/// The spread statistic of `_get_pos_units` of the points (in file units).
fn spread(points: &[Vec3]) -> f64 {
    let mut s2 = 0.0;
    for k in 0..3 {
        let mut v: Vec<f64> = points.iter().map(|p| p[k]).collect();
        v.sort_by(f64::total_cmp);
        let r = percentile(&v, 0.9) - percentile(&v, 0.1);
        s2 += r * r;
    }
    s2.sqrt()
}

/// Refuses positions that MNE's unit guess would read in another unit than `unit`.
fn check_mne_unit(
    path: &Path,
    what: &str,
    size_in_unit: f64,
    unit: LengthUnit,
) -> Result<(), FileError> {
    let scale = mne_length_scale(size_in_unit);
    if scale == unit.per_metre() {
        return Ok(());
    }
    let other = match unit {
        LengthUnit::Metre => "in millimetres",
        LengthUnit::Millimetre => "in metres",
    };
    Err(FileError::new(
        path,
        format!(
            "cannot write: MNE-Python guesses the unit of {what} from their spread ({} {}; read as {} only from {} to {}), \
             and would read these as 1/{} m",
            fmt_num(size_in_unit),
            unit.symbol(),
            unit.symbol(),
            0.05 * unit.per_metre(),
            0.5 * unit.per_metre(),
            scale
        ),
    )
    .with_hint(format!("write them {other}")))
}

/// What [`Outputs::stage_fil`] wrote and matched.
#[derive(Clone, Debug, Default)]
pub struct FilReport {
    /// `ROOT_positions.tsv`.
    pub positions: PathBuf,
    /// `ROOT_channels.tsv`, when it existed and was rewritten.
    pub channels: Option<PathBuf>,
    /// `ROOT_coordsystem.json`, when fiducials were given.
    pub coordsystem: Option<PathBuf>,
    /// Channels written to positions.tsv.
    pub written: usize,
    /// (our name, the recording's name) matched through a suffix convention.
    pub renamed: Vec<(String, String)>,
    /// (recording's name, why) of the channels set `bad` in channels.tsv.
    pub marked_bad: Vec<(String, String)>,
    /// The recording's names of the channels set `good` in channels.tsv (calibrated `ok`).
    pub marked_good: Vec<String>,
    /// (recording's name, status before, status now) of the channels whose status this changed.
    pub changed: Vec<(String, String, String)>,
    /// Our channels that the recording does not have (left out).
    pub unmatched: Vec<String>,
    /// The recording's names of the failed channels written with their nominal (CAD) geometry
    /// ([`Outputs::stage_fil_with_nominal`]).
    pub nominal: Vec<String>,
}

/// Nasion, left and right pre-auricular points (m, in the calibration's frame).
#[derive(Clone, Copy, Debug)]
pub struct Fiducials {
    /// Nasion.
    pub nas: Vec3,
    /// Left pre-auricular point.
    pub lpa: Vec3,
    /// Right pre-auricular point.
    pub rpa: Vec3,
}

/// The least distance (m) between two fiducials, and of the nasion from the line through the ears,
/// for them to define a head frame. MNE's head frame has its x axis from lpa to rpa and its y axis
/// from that line to the nasion: points closer than this leave an axis to the localization error
/// (0.1 mm of error turns it by several degrees) or undefined.
pub const FIDUCIAL_MIN_DISTANCE: f64 = 1e-3;

impl Fiducials {
    /// Why these fiducials define no head frame, if they do not: a coordinate that is not finite,
    /// two points closer than [`FIDUCIAL_MIN_DISTANCE`], or the nasion that close to the line through
    /// lpa and rpa (the three on one line).
    pub fn degenerate(&self) -> Option<String> {
        let named = [("nas", self.nas), ("lpa", self.lpa), ("rpa", self.rpa)];
        if let Some((n, _)) = named.iter().find(|(_, p)| !p.iter().all(|v| v.is_finite())) {
            return Some(format!("{n} is not a finite point"));
        }
        let mm = |d: f64| format!("{} mm", sig4(d * 1e3));
        for (a, b) in [(0, 1), (0, 2), (1, 2)] {
            let d = (named[a].1 - named[b].1).norm();
            if d < FIDUCIAL_MIN_DISTANCE {
                return Some(format!(
                    "{} and {} are one point ({} apart)",
                    named[a].0,
                    named[b].0,
                    mm(d)
                ));
            }
        }
        let ears = self.rpa - self.lpa;
        let off_line = (self.nas - self.lpa).cross(&ears).norm() / ears.norm();
        if off_line < FIDUCIAL_MIN_DISTANCE {
            return Some(format!(
                "nas, lpa and rpa are on one line (the nasion is {} from the line through the ears)",
                mm(off_line)
            ));
        }
        None
    }

    /// The fiducials named `nas`, `lpa`, `rpa` among localized dipoles (rows whose status is not `ok`
    /// are refused).
    pub fn from_dipoles(
        path: &Path,
        rows: &[DipoleRow],
        nas: &str,
        lpa: &str,
        rpa: &str,
    ) -> Result<Fiducials, FileError> {
        let get = |name: &str| -> Result<Vec3, FileError> {
            let r = rows.iter().find(|r| r.source == name).ok_or_else(|| {
                FileError::new(path, format!("no source `{name}`")).with_hint(format!(
                    "its sources are {}",
                    rows.iter()
                        .map(|r| r.source.as_str())
                        .collect::<Vec<_>>()
                        .join(", ")
                ))
            })?;
            if r.status != "ok" || !r.position.iter().all(|v| v.is_finite()) {
                return Err(FileError::new(
                    path,
                    format!(
                        "source `{name}` has status `{}` and cannot be a fiducial",
                        r.status
                    ),
                )
                .with_hint("localize it again or choose another source"));
            }
            Ok(r.position)
        };
        let f = Fiducials {
            nas: get(nas)?,
            lpa: get(lpa)?,
            rpa: get(rpa)?,
        };
        match f.degenerate() {
            None => Ok(f),
            Some(why) => Err(FileError::new(
                path,
                format!(
                    "the fiducials nas = `{nas}`, lpa = `{lpa}`, rpa = `{rpa}` define no head frame: {why} \
                     (at least {} mm needed)",
                    FIDUCIAL_MIN_DISTANCE * 1e3
                ),
            )
            .with_hint("choose the sources at the nasion and the two pre-auricular points")),
        }
    }
}

/// `ROOT_positions.tsv`, `_channels.tsv`, `_coordsystem.json` beside `ROOT_meg.bin`.
pub fn fil_paths(root: &Path) -> (PathBuf, PathBuf, PathBuf) {
    let with = |suffix: &str| {
        let mut s = root.as_os_str().to_os_string();
        s.push(suffix);
        PathBuf::from(s)
    };
    (
        with("_positions.tsv"),
        with("_channels.tsv"),
        with("_coordsystem.json"),
    )
}

/// One line of a fine-calibration file.
#[derive(Clone, Debug, PartialEq)]
pub struct FineCalEntry {
    /// Channel name (whitespace is removed when written, as MNE matches names).
    pub name: String,
    /// Position (m), then ex, ey, ez.
    pub loc: [f64; 12],
    /// Nominal gain / calibrated gain: multiplies data scaled with the nominal gain.
    pub factor: f64,
}

/// The `loc` of MNE: position, then ex, ey, ez.
pub fn loc(position: &Vec3, frame: &[Vec3; 3]) -> [f64; 12] {
    let mut l = [0.0; 12];
    for k in 0..3 {
        l[k] = position[k];
        l[3 + k] = frame[0][k];
        l[6 + k] = frame[1][k];
        l[9 + k] = frame[2][k];
    }
    l
}

/// One recording channel for a fine-calibration file: its name and the `loc` to write when it has no
/// calibration (its CAD geometry).
#[derive(Clone, Debug)]
pub struct RecordingChannel {
    /// Name in the recording.
    pub name: String,
    /// CAD position and frame, if known.
    pub loc: Option<[f64; 12]>,
}

/// What [`fine_calibration`] wrote.
#[derive(Clone, Debug, Default)]
pub struct FineCalReport {
    /// The lines, in the recording's order (or the calibration's without one).
    pub entries: Vec<FineCalEntry>,
    /// Recording channels written with their CAD values (factor 1): (name, why).
    pub cad: Vec<(String, String)>,
    /// (our name, the recording's name) matched through a suffix convention.
    pub renamed: Vec<(String, String)>,
    /// Our channels that the recording does not have (left out).
    pub unmatched: Vec<String>,
    /// Factors outside [`PLAUSIBLE_FACTORS`] written because the options allowed them.
    pub large: Vec<LargeFactor>,
}

/// The fine-calibration factors (nominal gain / calibrated gain) taken as plausible. A calibration
/// moves an OPM's gain by some per cent, rarely by tens of per cent; a factor outside this range is
/// far more likely a nominal gain in the wrong unit (V/nT for V/T) or a damaged calibration, and
/// `maxwell_filter` would scale that channel's data by it.
pub const PLAUSIBLE_FACTORS: (f64, f64) = (0.5, 2.0);

/// Options of [`fine_calibration`].
#[derive(Clone, Copy, Debug, Default)]
pub struct FineCalOptions {
    /// Write factors outside [`PLAUSIBLE_FACTORS`] instead of refusing them
    /// ([`FineCalError::LargeFactors`]). Factors that the file's six decimals cannot carry to 0.1 %,
    /// and gains that are not positive and finite, are refused all the same.
    pub allow_large_factors: bool,
}

/// A calibrated channel whose fine-calibration factor lies outside [`PLAUSIBLE_FACTORS`].
#[derive(Clone, Debug, PartialEq)]
pub struct LargeFactor {
    /// The name written (the recording's, when matched to one).
    pub channel: String,
    /// Its calibrated gain (V/T).
    pub gain: f64,
    /// nominal gain / gain.
    pub factor: f64,
}

/// Why [`fine_calibration`] refused.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum FineCalError {
    /// Factors outside [`PLAUSIBLE_FACTORS`]; [`FineCalOptions::allow_large_factors`] writes them.
    /// The message names the channels and what to check, not how to allow them (each front-end says
    /// that in its own terms).
    #[error("{}", large_factors_message(*nominal_gain, channels))]
    LargeFactors {
        /// The nominal gain given (V/T).
        nominal_gain: f64,
        /// The channels outside the range, in the file's order.
        channels: Vec<LargeFactor>,
    },
    /// Recording channels with no `ok` calibration and no geometry of their own to write in its
    /// place. The message says what the file needs, not where a front-end takes the geometry from.
    #[error(
        "{} channels of the recording have no calibration and no nominal geometry to write in their place: {}; \
         maxwell_filter needs every MEG channel in the file",
        channels.len(),
        channels.iter().map(|(n, why)| format!("{n} ({why})")).collect::<Vec<_>>().join(", ")
    )]
    NoGeometry {
        /// (the recording's name, why it has no calibration), in the recording's order.
        channels: Vec<(String, String)>,
    },
    /// Any other refusal (a gain that is not positive and finite, names that MNE would take for one,
    /// a bad nominal gain).
    #[error(transparent)]
    Other(#[from] crate::Error),
}

impl From<FineCalError> for crate::Error {
    fn from(e: FineCalError) -> Self {
        match e {
            FineCalError::Other(e) => e,
            e => crate::Error::Inconsistent(e.to_string()),
        }
    }
}

/// Four significant digits, in exponent form outside 1e-3..1e4.
fn sig4(x: f64) -> String {
    if x != 0.0 && !(1e-3..1e4).contains(&x.abs()) {
        format!("{x:.3e}")
    } else {
        format!("{}", (x * 1e4).round() / 1e4)
    }
}

/// Lists at most six items, then how many more.
fn some_of(items: &[String]) -> String {
    const SHOWN: usize = 6;
    let mut s = items[..items.len().min(SHOWN)].join(", ");
    if items.len() > SHOWN {
        let _ = write!(s, " and {} more", items.len() - SHOWN);
    }
    s
}

fn large_factors_message(nominal_gain: f64, channels: &[LargeFactor]) -> String {
    let listed: Vec<String> = channels
        .iter()
        .map(|c| {
            format!(
                "{} (gain {} V/T, factor {})",
                c.channel,
                sig4(c.gain),
                sig4(c.factor)
            )
        })
        .collect();
    format!(
        "{} fine-calibration factors (nominal gain {} V/T / calibrated gain) are outside the plausible {} to {}, \
         and maxwell_filter would scale these channels' data by them: {}; {}",
        channels.len(),
        sig4(nominal_gain),
        PLAUSIBLE_FACTORS.0,
        PLAUSIBLE_FACTORS.1,
        some_of(&listed),
        factor_advice(channels.iter().map(|c| c.factor)),
    )
}

/// What to check about implausible factors: a unit slip when their median is near a power of 1000.
fn factor_advice(factors: impl Iterator<Item = f64>) -> String {
    let mut logs: Vec<f64> = factors.map(f64::log10).collect();
    logs.sort_by(f64::total_cmp);
    let median = logs[logs.len() / 2];
    let decade = (median / 3.0).round() * 3.0;
    if decade != 0.0 && (median - decade).abs() < 0.5 {
        format!(
            "the nominal gain is about 1e{decade} times the calibrated gains: a unit slip? both are in V/T \
             (2.7 V/nT is 2.7e9 V/T)"
        )
    } else {
        "check that the nominal gain is the gain (V/T) with which the recording's data were scaled to tesla, \
         and the calibration of these channels"
            .to_string()
    }
}

/// A channel's name as MNE matches it in a fine-calibration file: without whitespace.
fn fine_cal_name(name: &str) -> String {
    name.split_whitespace().collect()
}

/// Refuses entries whose names MNE would take for one channel (the same once whitespace is removed)
/// or that have no name left.
fn check_fine_cal_names(entries: &[FineCalEntry]) -> Result<(), crate::Error> {
    let mut seen: HashMap<String, &str> = HashMap::new();
    let mut clashes = Vec::new();
    for e in entries {
        let n = fine_cal_name(&e.name);
        if n.is_empty() {
            return Err(crate::Error::Inconsistent(format!(
                "the channel name `{}` is only whitespace, and a fine-calibration file's names are written without it",
                e.name
            )));
        }
        if let Some(first) = seen.get(&n) {
            clashes.push(format!("`{first}` and `{}` both become `{n}`", e.name));
        } else {
            seen.insert(n, &e.name);
        }
    }
    if clashes.is_empty() {
        return Ok(());
    }
    Err(crate::Error::Inconsistent(format!(
        "{} channel names are one name in a fine-calibration file, which holds names without whitespace \
         (and MNE matches them so): {}; maxwell_filter would give both lines to one channel: rename them apart",
        clashes.len(),
        some_of(&clashes)
    )))
}

/// The factor as the file's six decimals write it is within 0.1 % of the factor.
fn carried_by_six_decimals(factor: f64) -> bool {
    let written: f64 = format!("{factor:.6}").parse().unwrap_or(f64::NAN);
    (written - factor).abs() <= 1e-3 * factor.abs()
}

/// Refuses calibrated gains that are not positive and finite, factors outside [`PLAUSIBLE_FACTORS`]
/// unless allowed, and factors that the file cannot carry; gives the large factors allowed. `calibrated`
/// holds (entry, row).
fn check_factors(
    rows: &[CalibrationRow],
    entries: &[FineCalEntry],
    calibrated: &[(usize, usize)],
    nominal_gain: f64,
    options: FineCalOptions,
) -> Result<Vec<LargeFactor>, FineCalError> {
    let describe = |&(e, i): &(usize, usize)| {
        format!(
            "{} (gain {} V/T, factor {}",
            entries[e].name,
            sig4(rows[i].gain),
            sig4(entries[e].factor)
        )
    };
    let bad_gain: Vec<String> = calibrated
        .iter()
        .filter(|(_, i)| !(rows[*i].gain.is_finite() && rows[*i].gain > 0.0))
        .map(|c| describe(c) + ")")
        .collect();
    if !bad_gain.is_empty() {
        return Err(crate::Error::Inconsistent(format!(
            "{} channels of status `ok` have a calibrated gain that is not a positive finite number of V/T: {}; \
             the calibration is damaged (a gain is the norm of the channel's gain vector)",
            bad_gain.len(),
            some_of(&bad_gain)
        ))
        .into());
    }
    let (lo, hi) = PLAUSIBLE_FACTORS;
    let large: Vec<LargeFactor> = calibrated
        .iter()
        .filter(|(e, _)| !(lo..=hi).contains(&entries[*e].factor))
        .map(|&(e, i)| LargeFactor {
            channel: entries[e].name.clone(),
            gain: rows[i].gain,
            factor: entries[e].factor,
        })
        .collect();
    if !large.is_empty() && !options.allow_large_factors {
        return Err(FineCalError::LargeFactors {
            nominal_gain,
            channels: large,
        });
    }
    let uncarried: Vec<String> = calibrated
        .iter()
        .filter(|(e, _)| !carried_by_six_decimals(entries[*e].factor))
        .map(|c| format!("{}, written {:.6})", describe(c), entries[c.0].factor))
        .collect();
    if !uncarried.is_empty() {
        return Err(crate::Error::Inconsistent(format!(
            "{} fine-calibration factors cannot be written to 0.1 % with the file's six decimals: {}; {}",
            uncarried.len(),
            some_of(&uncarried),
            factor_advice(large.iter().map(|c| c.factor))
        ))
        .into());
    }
    Ok(large)
}

/// The fine-calibration lines of `rows`: calibrated position and frame ([`frames`]), factor
/// `nominal_gain / gain`. With `recording`, one line per recording channel in its order, the CAD `loc`
/// and factor 1 for those without an `ok` calibration (an error if one has no CAD geometry); without
/// it, one line per `ok` channel.
///
/// Refused: an `ok` channel written whose gain is not positive and finite; two names that are one
/// without whitespace (as the file holds them and MNE matches them); a factor that six decimals cannot
/// carry to 0.1 %; a factor outside [`PLAUSIBLE_FACTORS`] unless `options` allow it.
pub fn fine_calibration(
    rows: &[CalibrationRow],
    nominal_gain: f64,
    recording: Option<&[RecordingChannel]>,
    options: FineCalOptions,
) -> Result<FineCalReport, FineCalError> {
    if !(nominal_gain.is_finite() && nominal_gain > 0.0) {
        return Err(crate::Error::InvalidOption(format!(
            "the nominal gain must be a positive number of V/T, got {nominal_gain}"
        ))
        .into());
    }
    let sensors: Vec<&str> = rows.iter().map(|r| r.sensor.as_str()).collect();
    let ok: Vec<bool> = rows.iter().map(|r| r.status == "ok").collect();
    // Frames from the ok channels only: a failed channel's axis is NaN.
    let axes: Vec<Vec3> = rows
        .iter()
        .zip(&ok)
        .map(|(r, &ok)| if ok { r.axis } else { Vec3::repeat(f64::NAN) })
        .collect();
    let frames = frames(&sensors, &axes);
    let entry = |i: usize, name: &str| FineCalEntry {
        name: name.to_string(),
        loc: loc(&rows[i].position, &frames[i]),
        factor: nominal_gain / rows[i].gain,
    };
    let mut report = FineCalReport::default();
    // (entry, row) of the lines written from a calibration.
    let mut calibrated = Vec::new();
    match recording {
        None => {
            for (i, r) in rows.iter().enumerate().filter(|(i, _)| ok[*i]) {
                calibrated.push((report.entries.len(), i));
                report.entries.push(entry(i, &r.channel));
            }
        }
        Some(rec) => {
            let ours: Vec<&str> = rows.iter().map(|r| r.channel.as_str()).collect();
            let theirs: Vec<&str> = rec.iter().map(|c| c.name.as_str()).collect();
            let matched = match_channels(&ours, &theirs);
            let mut of_theirs: Vec<Option<usize>> = vec![None; rec.len()];
            for (i, m) in matched.iter().enumerate() {
                match m {
                    Some((j, kind)) => {
                        of_theirs[*j] = Some(i);
                        if *kind == MatchKind::Suffix {
                            report
                                .renamed
                                .push((ours[i].to_string(), theirs[*j].to_string()));
                        }
                    }
                    None => report.unmatched.push(ours[i].to_string()),
                }
            }
            let mut missing = Vec::new();
            for (j, c) in rec.iter().enumerate() {
                match of_theirs[j] {
                    Some(i) if ok[i] => {
                        calibrated.push((report.entries.len(), i));
                        report.entries.push(entry(i, &c.name));
                    }
                    other => {
                        let why = match other {
                            Some(i) => format!("calibration status `{}`", rows[i].status),
                            None => "not in the calibration".to_string(),
                        };
                        match c.loc {
                            Some(loc) => {
                                report.entries.push(FineCalEntry {
                                    name: c.name.clone(),
                                    loc,
                                    factor: 1.0,
                                });
                                report.cad.push((c.name.clone(), why));
                            }
                            None => missing.push((c.name.clone(), why)),
                        }
                    }
                }
            }
            if !missing.is_empty() {
                return Err(FineCalError::NoGeometry { channels: missing });
            }
        }
    }
    check_fine_cal_names(&report.entries)?;
    report.large = check_factors(rows, &report.entries, &calibrated, nominal_gain, options)?;
    Ok(report)
}

/// The text of a fine-calibration file: per line the name (whitespace removed), the 12 numbers of
/// `loc` and the factor, each with six decimals (as `mne.preprocessing.write_fine_calibration`).
pub fn fine_calibration_text(entries: &[FineCalEntry]) -> String {
    let mut s = String::new();
    for e in entries {
        s.push_str(&fine_cal_name(&e.name));
        for v in e.loc.iter().chain(std::iter::once(&e.factor)) {
            // `{:.6}` rounds the exact binary value, as Python's `f"{v:0.6f}"`.
            let _ = write!(s, " {v:.6}");
        }
        s.push('\n');
    }
    s
}

/// The channels of a FIL `_positions.tsv` (`name Px Py Pz Ox Oy Oz`): name, position in metres (the
/// unit read as MNE's FIL reader guesses it from the spread) and unit axis.
pub fn read_fil_positions(path: &Path) -> Result<Vec<(String, Vec3, Vec3)>, FileError> {
    let t = Table::read(path)?;
    let name = t.require("name")?;
    let cols = t.require_all(&["Px", "Py", "Pz", "Ox", "Oy", "Oz"])?;
    let names = t.unique_names(name, "channel name")?;
    let mut out = Vec::with_capacity(names.len());
    for (j, n) in names.into_iter().enumerate() {
        let v: Vec<f64> = cols
            .iter()
            .map(|&c| t.number(j, c))
            .collect::<Result<_, _>>()?;
        let axis = Vec3::new(v[3], v[4], v[5]);
        if axis.norm().is_nan() || axis.norm() == 0.0 {
            return Err(t.row_error(j, "the orientation Ox Oy Oz is zero"));
        }
        out.push((n, Vec3::new(v[0], v[1], v[2]), axis / axis.norm()));
    }
    let points: Vec<Vec3> = out.iter().map(|(_, p, _)| *p).collect();
    let scale = if points.len() >= 2 {
        mne_length_scale(spread(&points))
    } else {
        1.0
    };
    for (_, p, _) in &mut out {
        *p /= scale;
    }
    Ok(out)
}

/// The recording's channels for a fine-calibration file from a channels table `table` read from
/// `path`: a coilcal channels.tsv (recognised by its column `channel`: every row, the CAD geometry
/// from its x y z nx ny nz) or a FIL `_channels.tsv` (its `MEGMAG` and `MEGREFMAG` rows, the CAD
/// geometry from the `_positions.tsv` beside it when there is one). A table with neither `channel`
/// nor `name` is refused as missing `name`.
pub fn recording_channels(path: &Path, table: &Table) -> Result<Vec<RecordingChannel>, FileError> {
    if table.column("channel").is_some() {
        let rows = super::read_channels(path)?;
        let sensors: Vec<String> = rows
            .iter()
            .map(|c| c.sensor.clone().unwrap_or_else(|| c.channel.clone()))
            .collect();
        let s: Vec<&str> = sensors.iter().map(String::as_str).collect();
        let axes: Vec<Vec3> = rows
            .iter()
            .map(|c| c.nominal_axis.unwrap_or(Vec3::repeat(f64::NAN)))
            .collect();
        let frames = frames(&s, &axes);
        return Ok(rows
            .iter()
            .zip(frames)
            .map(|(c, f)| RecordingChannel {
                name: c.channel.clone(),
                loc: c
                    .nominal_position
                    .filter(|_| c.nominal_axis.is_some())
                    .map(|p| loc(&p, &f)),
            })
            .collect());
    }
    let name = table.require("name")?;
    let names = table.unique_names(name, "channel name")?;
    let kind = table.require("type")?;
    let meg: Vec<String> = names
        .into_iter()
        .enumerate()
        .filter(|(j, _)| matches!(table.text(*j, kind), "MEGMAG" | "MEGREFMAG"))
        .map(|(_, n)| n)
        .collect();
    let text = path.to_string_lossy();
    let positions = text
        .strip_suffix("_channels.tsv")
        .map(|root| PathBuf::from(format!("{root}_positions.tsv")));
    let cad = match positions.as_deref().filter(|p| p.is_file()) {
        Some(p) => read_fil_positions(p)?,
        None => Vec::new(),
    };
    let sensors: Vec<&str> = cad.iter().map(|(n, _, _)| n.as_str()).collect();
    let axes: Vec<Vec3> = cad.iter().map(|(_, _, a)| *a).collect();
    let frames = frames(&sensors, &axes);
    Ok(meg
        .into_iter()
        .map(|n| {
            let loc = cad
                .iter()
                .position(|(c, _, _)| *c == n)
                .map(|k| loc(&cad[k].1, &frames[k]));
            RecordingChannel { name: n, loc }
        })
        .collect())
}

impl Outputs {
    /// Stages `positions.tsv` (`name Px Py Pz Ox Oy Oz`) of the `ok` rows, positions in `unit`,
    /// named by `names` (one per row) when given.
    pub fn stage_positions(
        &mut self,
        path: &Path,
        rows: &[CalibrationRow],
        names: Option<&[String]>,
        unit: LengthUnit,
    ) -> Result<usize, FileError> {
        let lines: Vec<(String, Vec3, Vec3)> = rows
            .iter()
            .enumerate()
            .filter(|(_, r)| r.status == "ok")
            .map(|(i, r)| {
                let name = names.map_or(r.channel.clone(), |n| n[i].clone());
                (name, r.position, r.axis)
            })
            .collect();
        self.stage_position_lines(path, &lines, unit)
    }

    /// Stages `positions.tsv` of (name, position in m, axis) lines, positions in `unit`.
    fn stage_position_lines(
        &mut self,
        path: &Path,
        lines: &[(String, Vec3, Vec3)],
        unit: LengthUnit,
    ) -> Result<usize, FileError> {
        let header = crate::schema::header(&crate::schema::POSITIONS_COLUMNS);
        let s = unit.per_metre();
        let lines: Vec<Vec<String>> = lines
            .iter()
            .map(|(name, position, axis)| {
                let mut line = vec![name.clone()];
                line.extend(position.iter().map(|v| fmt_num(v * s)));
                line.extend(axis.iter().map(|v| fmt_num(*v)));
                line
            })
            .collect();
        self.stage_table(path, &header, &lines)?;
        Ok(lines.len())
    }

    /// Stages the FIL files of recording `ROOT` (`ROOT_meg.bin`): `ROOT_positions.tsv` with the `ok`
    /// channels; when `ROOT_channels.tsv` exists, it again with the `status` (and `status_description`
    /// when it has that column) of every channel calibrated and every MEG channel rewritten: `good` for
    /// an `ok` calibration, `bad` for one that failed or none, every other cell kept, and our channel names matched to its names ([`match_channels`]; ours that it lacks
    /// are left out, since MNE's reader stops at a name it does not know); with `fiducials`,
    /// `ROOT_coordsystem.json`.
    pub fn stage_fil(
        &mut self,
        root: &Path,
        rows: &[CalibrationRow],
        unit: LengthUnit,
        fiducials: Option<&Fiducials>,
    ) -> Result<FilReport, FileError> {
        self.stage_fil_with_nominal(root, rows, unit, fiducials, &[])
    }

    /// [`Outputs::stage_fil`], and the channels whose calibration is not `ok` written to
    /// `ROOT_positions.tsv` too, with their nominal (CAD) position and axis from `nominal` (a
    /// channels table, matched by our channel name), so that MNE gives them a finite location
    /// (`maxwell_filter`, `interpolate_bads` and forward models need one even for a bad channel).
    /// Only when `ROOT_channels.tsv` exists, which marks them `bad`; a failed channel without both a
    /// nominal position and axis in `nominal` is left out as before.
    pub fn stage_fil_with_nominal(
        &mut self,
        root: &Path,
        rows: &[CalibrationRow],
        unit: LengthUnit,
        fiducials: Option<&Fiducials>,
        nominal: &[ChannelInfo],
    ) -> Result<FilReport, FileError> {
        let (positions, channels, coordsystem) = fil_paths(root);
        let mut report = FilReport {
            positions: positions.clone(),
            ..Default::default()
        };
        let mut names: Vec<String> = rows.iter().map(|r| r.channel.clone()).collect();
        let mut keep: Vec<bool> = vec![true; rows.len()];
        if channels.is_file() {
            let table = Table::read(&channels)?;
            let name_col = table.require("name")?;
            let theirs: Vec<String> = table.unique_names(name_col, "channel name")?;
            let matched = match_channels(&names, &theirs);
            let mut of_theirs: Vec<Option<usize>> = vec![None; theirs.len()];
            for (i, m) in matched.iter().enumerate() {
                match m {
                    Some((j, kind)) => {
                        of_theirs[*j] = Some(i);
                        if *kind == MatchKind::Suffix {
                            report.renamed.push((names[i].clone(), theirs[*j].clone()));
                        }
                        names[i] = theirs[*j].clone();
                    }
                    None => {
                        report.unmatched.push(rows[i].channel.clone());
                        keep[i] = false;
                    }
                }
            }
            let type_col = table.column("type");
            let mut header = table.columns.clone();
            let status_col = match table.column("status") {
                Some(c) => c,
                None => {
                    header.push("status".into());
                    header.len() - 1
                }
            };
            let desc_col = table.column("status_description");
            let mut lines = Vec::with_capacity(table.rows.len());
            for (j, _) in table.rows.iter().enumerate() {
                let mut line: Vec<String> = (0..table.columns.len())
                    .map(|c| table.text(j, c).to_string())
                    .collect();
                if status_col == line.len() {
                    line.push("good".into());
                }
                let is_meg =
                    type_col.is_none_or(|c| matches!(table.text(j, c), "MEGMAG" | "MEGREFMAG"));
                // The status of every calibrated or MEG channel is this export's, both ways: a
                // channel marked bad by an earlier export is good again once its calibration is.
                let status = match of_theirs[j] {
                    Some(i) if rows[i].status == "ok" => Some(None),
                    Some(i) => Some(Some(format!("coilcal calibration: {}", rows[i].status))),
                    None if is_meg => Some(Some("coilcal calibration: not calibrated".to_string())),
                    None => None,
                };
                let Some(why) = status else {
                    lines.push(line);
                    continue;
                };
                let before = std::mem::replace(
                    &mut line[status_col],
                    if why.is_some() { "bad" } else { "good" }.into(),
                );
                if let Some(d) = desc_col {
                    line[d] = why.clone().unwrap_or_else(|| "n/a".into());
                }
                if status_col < table.columns.len() && before != line[status_col] {
                    report
                        .changed
                        .push((theirs[j].clone(), before, line[status_col].clone()));
                }
                match why {
                    Some(why) => report.marked_bad.push((theirs[j].clone(), why)),
                    None => report.marked_good.push(theirs[j].clone()),
                }
                lines.push(line);
            }
            self.stage_table(&channels, &header, &lines)?;
            report.channels = Some(channels);
        }
        // Failed channels get their nominal geometry only where channels.tsv marks them bad.
        let nominal_of = |r: &CalibrationRow| -> Option<(Vec3, Vec3)> {
            report.channels.as_ref()?;
            let c = nominal.iter().find(|c| c.channel == r.channel)?;
            Some((c.nominal_position?, c.nominal_axis?))
        };
        let mut lines: Vec<(String, Vec3, Vec3)> = Vec::new();
        let mut with_nominal = Vec::new();
        for (i, r) in rows.iter().enumerate().filter(|(i, _)| keep[*i]) {
            if r.status == "ok" {
                lines.push((names[i].clone(), r.position, r.axis));
            } else if let Some((p, a)) = nominal_of(r) {
                lines.push((names[i].clone(), p, a));
                with_nominal.push(names[i].clone());
            }
        }
        report.nominal = with_nominal;
        let points: Vec<Vec3> = lines.iter().map(|l| l.1 * unit.per_metre()).collect();
        if points.len() >= 2 {
            check_mne_unit(&positions, "sensor positions", spread(&points), unit)?;
        }
        report.written = self.stage_position_lines(&positions, &lines, unit)?;
        if let Some(f) = fiducials {
            self.stage_coordsystem(&coordsystem, f, unit)?;
            report.coordsystem = Some(coordsystem);
        }
        Ok(report)
    }

    /// Stages a FIL/BIDS `_coordsystem.json` with the fiducials as `HeadCoilCoordinates` (`nas`, `lpa`,
    /// `rpa`, in `unit`), from which `read_raw_fil` sets `dev_head_t`; fiducials that define no head
    /// frame ([`Fiducials::degenerate`]) are refused.
    pub fn stage_coordsystem(
        &mut self,
        path: &Path,
        f: &Fiducials,
        unit: LengthUnit,
    ) -> Result<(), FileError> {
        if let Some(why) = f.degenerate() {
            return Err(FileError::new(
                path,
                format!(
                    "cannot write: the fiducials define no head frame: {why} (at least {} mm needed)",
                    FIDUCIAL_MIN_DISTANCE * 1e3
                ),
            ));
        }
        let s = unit.per_metre();
        // MNE takes the fiducials' unit from |nas − rpa| the same way as the positions'.
        check_mne_unit(path, "fiducials", (f.nas - f.rpa).norm() * s, unit)?;
        let v = |p: &Vec3| {
            serde_json::Value::Array(
                p.iter()
                    .map(|x| {
                        serde_json::Number::from_f64(x * s)
                            .map_or(serde_json::Value::Null, serde_json::Value::Number)
                    })
                    .collect(),
            )
        };
        let doc = serde_json::json!({
            "MEGCoordinateSystem": "Other",
            "MEGCoordinateUnits": unit.symbol(),
            "MEGCoordinateSystemDescription": "the coilcal calibration's frame (the mapping frame), as the device frame",
            "HeadCoilCoordinates": {"nas": v(&f.nas), "lpa": v(&f.lpa), "rpa": v(&f.rpa)},
            "HeadCoilCoordinateSystem": "Other",
            "HeadCoilCoordinateUnits": unit.symbol(),
        });
        let text = serde_json::to_string_pretty(&doc).expect("a JSON value serialises") + "\n";
        self.stage(path, |w| std::io::Write::write_all(w, text.as_bytes()))
    }

    /// Stages a fine-calibration file ([`fine_calibration_text`]).
    pub fn stage_fine_calibration(
        &mut self,
        path: &Path,
        entries: &[FineCalEntry],
    ) -> Result<(), FileError> {
        let text = fine_calibration_text(entries);
        self.stage(path, |w| std::io::Write::write_all(w, text.as_bytes()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_of_the_suffix_conventions() {
        for n in [
            "S1A-bx", "S1A-BX", "S1A-X", "s1a_x", "S1A [X]", "S1A-[X]", "S1A-[bX]",
        ] {
            assert_eq!(channel_key(n), Some(("s1a".into(), 'x')), "{n}");
        }
        assert_eq!(channel_key("S1A-bq"), None);
        assert_eq!(channel_key("x"), None);
        assert_eq!(channel_key("[Z]"), None);
        // A `b` without a separator is part of the sensor's name.
        assert_eq!(channel_key("Sbx"), Some(("sb".into(), 'x')));
    }

    #[test]
    fn matching_prefers_exact_and_refuses_ambiguous_keys() {
        let ours = ["S1A-bx", "S1A-by", "S2-bx", "S3-bz", "S3-Z"];
        let theirs = ["S1A-X", "S1A-by", "S2-X", "S2-[X]", "S3-z"];
        let m = match_channels(&ours, &theirs);
        assert_eq!(m[0], Some((0, MatchKind::Suffix)));
        assert_eq!(m[1], Some((1, MatchKind::Exact)));
        // Two of theirs are S2 x: neither is chosen.
        assert_eq!(m[2], None);
        // Two of ours are S3 z: neither is chosen.
        assert_eq!(m[3], None);
        assert_eq!(m[4], None);
    }

    #[test]
    fn frames_are_right_handed_with_the_other_channel_in_plane() {
        let a = Vec3::new(0.3, 0.2, 0.9).normalize();
        let b = Vec3::new(0.1, -0.95, 0.2).normalize();
        let c = Vec3::new(0.0, 0.0, -1.0);
        let f = frames(&["s", "s", "t"], &[a, b, c]);
        for (i, fr) in f.iter().enumerate() {
            let [ex, ey, ez] = fr;
            for (u, v) in [(ex, ey), (ey, ez), (ex, ez)] {
                assert!(u.dot(v).abs() < 1e-14, "{i}");
            }
            assert!((ex.cross(ey) - ez).norm() < 1e-14, "{i}");
        }
        assert!((f[0][2] - a).norm() < 1e-15);
        // ey of channel 0 lies in the plane of a and b.
        assert!(f[0][1].dot(&a.cross(&b)).abs() < 1e-14);
        assert!(f[0][1].dot(&b) > 0.0);
        assert!((f[2][0] - Vec3::x()).norm() < 1e-15);
    }

    #[test]
    fn mne_unit_guess() {
        assert_eq!(mne_length_scale(0.12), 1.0);
        assert_eq!(mne_length_scale(120.0), 1000.0);
        assert_eq!(mne_length_scale(40.0), 100.0);
        let sorted = [1.0, 2.0, 3.0, 4.0, 10.0];
        // numpy.percentile([1, 2, 3, 4, 10], [10, 90]) = [1.4, 7.6]
        assert!((percentile(&sorted, 0.1) - 1.4).abs() < 1e-12);
        assert!((percentile(&sorted, 0.9) - 7.6).abs() < 1e-12);
    }

    #[test]
    fn fine_calibration_lines() {
        let e = FineCalEntry {
            name: "MEG 0113".into(),
            loc: [
                0.1, -0.0000004, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0,
            ],
            factor: 1.0123456789,
        };
        assert_eq!(
            fine_calibration_text(&[e]),
            "MEG0113 0.100000 -0.000000 0.000000 1.000000 0.000000 0.000000 0.000000 1.000000 0.000000 0.000000 0.000000 1.000000 1.012346\n"
        );
    }

    /// Two sensors of two channels, gains 2.0e9 to 2.3e9 V/T; `B-y` failed.
    fn rows() -> Vec<CalibrationRow> {
        let mut rows = Vec::new();
        for (k, name) in ["A-x", "A-y", "B-x", "B-y"].iter().enumerate() {
            let failed = *name == "B-y";
            rows.push(CalibrationRow {
                channel: name.to_string(),
                sensor: name[..1].to_string(),
                position: Vec3::new(0.01 * k as f64, 0.0, 0.05),
                axis: if k % 2 == 0 { Vec3::x() } else { Vec3::y() },
                gain: if failed {
                    f64::NAN
                } else {
                    2.0e9 + 1e8 * k as f64
                },
                sd_pos: 1e-4,
                sd_angle: 1e-3,
                sd_gain: 1e-3,
                rel_residual: 1e-3,
                status: if failed { "poor-fit" } else { "ok" }.into(),
            });
        }
        rows
    }

    fn allow(allow_large_factors: bool) -> FineCalOptions {
        FineCalOptions {
            allow_large_factors,
        }
    }

    #[test]
    fn fine_calibration_factors_are_nominal_over_calibrated_gain() {
        let rows = rows();
        let r = fine_calibration(&rows, 2.7e9, None, allow(false)).unwrap();
        assert_eq!(r.entries.len(), 3);
        for (e, row) in r
            .entries
            .iter()
            .zip(rows.iter().filter(|r| r.status == "ok"))
        {
            assert_eq!(e.factor, 2.7e9 / row.gain);
        }
        assert!(r.large.is_empty());
    }

    #[test]
    fn factors_of_a_nominal_gain_in_v_per_nt_are_refused_even_when_large_ones_are_allowed() {
        let rows = rows();
        let e = fine_calibration(&rows, 2.7, None, allow(false)).unwrap_err();
        let FineCalError::LargeFactors {
            nominal_gain,
            channels,
        } = &e
        else {
            panic!("{e}")
        };
        assert_eq!(*nominal_gain, 2.7);
        let names: Vec<&str> = channels.iter().map(|c| c.channel.as_str()).collect();
        assert_eq!(names, ["A-x", "A-y", "B-x"]);
        assert_eq!(channels[1].gain, 2.1e9);
        assert_eq!(channels[1].factor, 2.7 / 2.1e9);
        let m = e.to_string();
        assert!(m.contains("A-x (gain 2.000e9 V/T, factor 1.350e-9)"), "{m}");
        assert!(m.contains("1e-9 times") && m.contains("V/nT"), "{m}");
        // The library says what to check, not which option of which front-end allows it.
        assert!(!m.contains("--") && !m.contains("allow"), "{m}");
        // Six decimals would write 0.000000: refused all the same.
        let e = fine_calibration(&rows, 2.7, None, allow(true)).unwrap_err();
        assert!(matches!(
            e,
            FineCalError::Other(crate::Error::Inconsistent(_))
        ));
        assert!(e.to_string().contains("written 0.000000"), "{e}");
    }

    #[test]
    fn large_factors_are_written_when_allowed_and_reported() {
        let rows = rows();
        let e = fine_calibration(&rows, 4.5e9, None, allow(false)).unwrap_err();
        let FineCalError::LargeFactors { channels, .. } = &e else {
            panic!("{e}")
        };
        // 4.5e9 / 2.2e9 = 2.05 is outside, nothing inside is listed.
        assert_eq!(channels.len(), 3);
        let r = fine_calibration(&rows, 4.5e9, None, allow(true)).unwrap();
        assert_eq!(r.large.len(), 3);
        assert_eq!(r.entries[2].factor, 4.5e9 / 2.2e9);
        // The range's ends are inside: 1.1e9 / 2.2e9 = 0.5, 4e9 / 2e9 = 2.
        assert!(fine_calibration(&rows, 1.1e9, None, allow(false)).is_ok());
        assert!(fine_calibration(&rows, 4.0e9, None, allow(false)).is_ok());
        assert!(fine_calibration(&rows, 1.0e9, None, allow(false)).is_err());
        assert!(fine_calibration(&rows, 4.1e9, None, allow(false)).is_err());
    }

    #[test]
    fn gains_that_are_not_positive_and_finite_are_always_refused() {
        for gain in [0.0, -2.0e9, f64::INFINITY, f64::NAN] {
            let mut rows = rows();
            rows[2].gain = gain;
            for a in [false, true] {
                let e = fine_calibration(&rows, 2.0e9, None, allow(a)).unwrap_err();
                let m = e.to_string();
                assert!(
                    matches!(e, FineCalError::Other(crate::Error::Inconsistent(_)))
                        && m.contains("B-x (gain ")
                        && m.contains("not a positive finite"),
                    "{gain}: {m}"
                );
            }
        }
        // A failed channel's gain is not used (factor 1 from its CAD values) and not checked.
        let rec: Vec<RecordingChannel> = rows()
            .iter()
            .map(|r| RecordingChannel {
                name: r.channel.clone(),
                loc: Some(loc(&Vec3::zeros(), &[Vec3::x(), Vec3::y(), Vec3::z()])),
            })
            .collect();
        let mut rows = rows();
        rows[3].gain = -1.0;
        let r = fine_calibration(&rows, 2.0e9, Some(&rec), allow(false)).unwrap();
        assert_eq!(r.entries[3].factor, 1.0);
    }

    #[test]
    fn names_that_are_one_without_whitespace_are_refused_naming_both() {
        let mut rows = rows();
        rows[0].channel = "S1A bx".into();
        rows[2].channel = "S1Ab x".into();
        let e = fine_calibration(&rows, 2.0e9, None, allow(true)).unwrap_err();
        assert!(
            e.to_string()
                .contains("`S1A bx` and `S1Ab x` both become `S1Abx`"),
            "{e}"
        );
        // The recording's names are the ones written, and checked.
        let rec: Vec<RecordingChannel> = ["A-x", "A -y", "B-x", "A- y"]
            .iter()
            .map(|n| RecordingChannel {
                name: n.to_string(),
                loc: Some([0.0; 12]),
            })
            .collect();
        let e = fine_calibration(&self::rows(), 2.0e9, Some(&rec), allow(false)).unwrap_err();
        assert!(
            e.to_string()
                .contains("`A -y` and `A- y` both become `A-y`"),
            "{e}"
        );
    }

    #[test]
    fn degenerate_fiducials() {
        let f = |nas: [f64; 3], lpa: [f64; 3], rpa: [f64; 3]| Fiducials {
            nas: Vec3::from(nas),
            lpa: Vec3::from(lpa),
            rpa: Vec3::from(rpa),
        };
        let good = f([0.0, 0.1, 0.0], [-0.07, 0.0, 0.0], [0.07, 0.0, 0.0]);
        assert_eq!(good.degenerate(), None);
        let same = f([0.0, 0.1, 0.0], [-0.07, 0.0, 0.0], [-0.07, 0.0005, 0.0]);
        assert_eq!(
            same.degenerate().as_deref(),
            Some("lpa and rpa are one point (0.5 mm apart)")
        );
        let nas_at_ear = f([0.07, 0.0, 0.0], [-0.07, 0.0, 0.0], [0.07, 0.0, 0.0]);
        assert!(nas_at_ear
            .degenerate()
            .unwrap()
            .starts_with("nas and rpa are one point"));
        let line = f([0.2, 0.0009, 0.0], [-0.07, 0.0, 0.0], [0.07, 0.0, 0.0]);
        assert!(line
            .degenerate()
            .unwrap()
            .contains("on one line (the nasion is 0.9 mm"));
        let nan = f([f64::NAN, 0.1, 0.0], [-0.07, 0.0, 0.0], [0.07, 0.0, 0.0]);
        assert_eq!(
            nan.degenerate().as_deref(),
            Some("nas is not a finite point")
        );
        // Staging refuses them, whoever built them, and writes nothing.
        let dir = tempfile::tempdir().unwrap();
        let rows = rows();
        let root = dir.path().join("rec");
        let e =
            Outputs::atomically(|tx| tx.stage_fil(&root, &rows, LengthUnit::Metre, Some(&line)))
                .unwrap_err();
        assert!(e.to_string().contains("define no head frame"), "{e}");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
    }

    #[test]
    fn fil_statuses_are_rewritten_both_ways() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().join("rec");
        let channels = fil_paths(&root).1;
        let text = "name\ttype\tstatus\nA-x\tMEGMAG\tbad\nA-y\tMEGMAG\tgood\nB-y\tMEGMAG\tgood\n\
                    C-x\tMEGMAG\tgood\nT\tTRIG\tbad\n";
        std::fs::write(&channels, text).unwrap();
        let mut rows = rows();
        rows.remove(2);
        let r =
            Outputs::atomically(|tx| tx.stage_fil(&root, &rows, LengthUnit::Metre, None)).unwrap();
        assert_eq!(r.marked_good, ["A-x", "A-y"]);
        let bad: Vec<&str> = r.marked_bad.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(bad, ["B-y", "C-x"]);
        let changed: Vec<(&str, &str, &str)> = r
            .changed
            .iter()
            .map(|(n, a, b)| (n.as_str(), a.as_str(), b.as_str()))
            .collect();
        assert_eq!(
            changed,
            [
                ("A-x", "bad", "good"),
                ("B-y", "good", "bad"),
                ("C-x", "good", "bad")
            ]
        );
        assert_eq!(
            std::fs::read_to_string(&channels).unwrap(),
            "name\ttype\tstatus\nA-x\tMEGMAG\tgood\nA-y\tMEGMAG\tgood\nB-y\tMEGMAG\tbad\n\
             C-x\tMEGMAG\tbad\nT\tTRIG\tbad\n"
        );
    }
    #[test]
    fn fil_failed_channels_get_their_nominal_geometry_where_marked_bad() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().join("rec");
        let rows = rows();
        let nominal: Vec<ChannelInfo> = rows
            .iter()
            .enumerate()
            .map(|(k, r)| ChannelInfo {
                channel: r.channel.clone(),
                sensor: Some(r.sensor.clone()),
                nominal_position: Some(Vec3::new(0.03, 0.001 * k as f64, 0.05)),
                nominal_axis: Some(Vec3::z()),
                bad: false,
                session: None,
            })
            .collect();
        let positions = fil_paths(&root).0;
        let stage = |nominal: &[ChannelInfo]| {
            Outputs::atomically(|tx| {
                tx.stage_fil_with_nominal(&root, &rows, LengthUnit::Metre, None, nominal)
            })
            .unwrap()
        };
        // No channels.tsv to mark the failed channel bad: it is left out, as without a table.
        let r = stage(&nominal);
        assert!(r.nominal.is_empty());
        let without = std::fs::read_to_string(&positions).unwrap();
        stage(&[]);
        assert_eq!(std::fs::read_to_string(&positions).unwrap(), without);
        assert!(!without.contains("B-y"));
        // With it, the failed channel is written with its nominal geometry (not its own estimate).
        let text = "name\ttype\tstatus\nA-x\tMEGMAG\tgood\nA-y\tMEGMAG\tgood\nB-x\tMEGMAG\tgood\n\
                    B-y\tMEGMAG\tgood\n";
        std::fs::write(fil_paths(&root).1, text).unwrap();
        let r = stage(&nominal);
        assert_eq!(r.nominal, ["B-y"]);
        assert_eq!(r.written, 4);
        let written = std::fs::read_to_string(&positions).unwrap();
        assert!(written.starts_with(&without), "{written}");
        assert_eq!(
            written.lines().last(),
            Some("B-y\t0.03\t0.003\t0.05\t0\t0\t1")
        );
        let bad: Vec<&str> = r.marked_bad.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(bad, ["B-y"]);
        // Rows with no nominal geometry are left out.
        let r = stage(&nominal[..3]);
        assert!(r.nominal.is_empty());
        assert_eq!(std::fs::read_to_string(&positions).unwrap(), without);
    }
}
