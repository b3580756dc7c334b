//! The library's error type. Every variant says what went wrong and, where it can, what to do next.

mod file;

pub use file::{Check, FileError, Location};

/// Why a coilcal operation failed.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// A file could not be read or written, or is malformed; the inner error names file, line and column.
    #[error(transparent)]
    File(#[from] FileError),

    /// Inputs that are each well formed but do not fit together (e.g. an excitation naming an unknown coil).
    #[error("{0}")]
    Inconsistent(String),

    /// Too few data for the requested model, e.g. more VSH coefficients than mapping readings.
    #[error("not enough data: {0}")]
    NotEnoughData(String),

    /// The excitations cannot determine the wanted parameters; the message names the missing components.
    #[error("not identifiable: {0}")]
    Unidentifiable(String),

    /// A numerical step failed (singular matrix, no convergence), with what was being computed.
    #[error("numerical failure: {0}")]
    Numerical(String),

    /// An option value outside its allowed range.
    #[error("invalid option: {0}")]
    InvalidOption(String),

    /// A job refused its inputs or options before computing anything ([`Refused`]).
    #[error(transparent)]
    Refused(#[from] Refused),
}

/// Why a job ([`crate::jobs`]) refused to run: typed, so that each front-end can say it in its own
/// words (its flags, its keywords); the `Display` names no front-end's spelling.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum Refused {
    /// The gain part of the designed excitations' tilt was asked for without the tilt.
    #[error(
        "the tilt's gain part is the gain part of the designed excitations' tilt and does nothing \
         without it: ask for the designed tilt (on or auto) with it, or leave the gain part out"
    )]
    TiltGainWithoutTilt,

    /// Coil models that fit their mapping worse than the limit: a poor model gives a wrong
    /// calibration that looks right.
    #[error(
        "the models of {} fit their mapping (cross-validated where the model says) worse than the limit \
         of {} % nRMSE: {}; a poor model gives a wrong calibration that looks right. Refit with another \
         lmax, check the mapping of those coils, or raise the limit if you accept it",
        coils.len(), crate::num::fmt_num(max * 100.0), coils.join(", ")
    )]
    PoorModels {
        /// The coils, each with its error in % ("c3 (7.12 %)").
        coils: Vec<String>,
        /// The limit (fraction).
        max: f64,
    },

    /// A mapping that cannot support the degree: with a tenth of its placements held out, the rest
    /// cannot determine the coefficients, so the model's error away from the mapped points is
    /// unknown.
    #[error(
        "the mapping cannot support lmax {lmax}: with a tenth of its placements held out, the rest cannot \
         determine the {coefficients} coefficients per coil, so the model's error away from the mapped points \
         is unknown (its in-sample nRMSE says nothing); map more placements or lower lmax (or choose it by \
         cross-validation)"
    )]
    CannotHoldOut {
        /// The degree.
        lmax: usize,
        /// Coefficients per coil at that degree.
        coefficients: usize,
    },

    /// Coil models that predict held-out placements worse than the limit.
    #[error(
        "the models of {} of {of} coils predict held-out placements worse than the limit of {} % nRMSE: {}; \
         the mapping cannot support lmax {lmax} (too few placements, or placements that miss part of the \
         volume). Map more placements, lower lmax (or choose it by cross-validation), or raise the limit if \
         you accept it",
        coils.len(), max * 100.0, coils.join(", ")
    )]
    PoorHeldOut {
        /// The coils, each with its error in %.
        coils: Vec<String>,
        /// How many coils the model has.
        of: usize,
        /// The limit (fraction).
        max: f64,
        /// The degree.
        lmax: usize,
    },

    /// A channel of a recording to track that the calibration does not have.
    #[error(
        "channel `{channel}` of the recording is not in the calibration; calibrate every channel of the \
         array first, or remove the channel from the recording"
    )]
    Uncalibrated {
        /// The channel.
        channel: String,
    },

    /// No channel of a recording to track is `ok` in the calibration.
    #[error("no channel of the recording is `ok` in the calibration: nothing to track")]
    NothingToTrack,

    /// A drive that leaves part of the recording untracked: the track would end without a word.
    #[error(
        "{}; give every drive the whole recording (fix the recording's sidecar if the drives ran \
         throughout), or cut the recording to the time all drives are on",
        shortened(drive, *from, *to, *span)
    )]
    Shortened {
        /// The drive that starts last or stops first.
        drive: String,
        /// The time all drives are on (s).
        from: f64,
        /// See `from`.
        to: f64,
        /// The time some drive is on (s).
        span: (f64, f64),
    },

    /// A recording shorter than one window.
    #[error("the recording holds no complete window of {} s: nothing tracked", crate::num::fmt_num(*window))]
    NoCompleteWindow {
        /// The window (s).
        window: f64,
    },

    /// A tracking in which no channel was `ok` in any window.
    #[error(
        "no channel was ok in any of the {windows} windows (see the warnings and the statuses in a run \
         with fewer windows)"
    )]
    NothingTracked {
        /// The windows tracked.
        windows: usize,
    },

    /// A current sd for a self-calibration whose responses have no standard errors to count it
    /// against.
    #[error(
        "the current errors are counted against the noise the responses' standard errors give, and the \
         responses have none: give their standard errors (the lock-in writes them) or leave out the current sd"
    )]
    CurrentSdWithoutNoise,

    /// A reference row without a usable geometry or gain.
    #[error(
        "reference `{channel}` (data row {row}) needs a finite position, a unit axis and a positive gain; it \
         has ({}, {}, {}), axis length {axis_length:.3}, gain {}: a reference's geometry and gain must be known",
        crate::num::fmt_num(position[0]), crate::num::fmt_num(position[1]), crate::num::fmt_num(position[2]),
        crate::num::fmt_num(*gain)
    )]
    BadReference {
        /// The channel.
        channel: String,
        /// Its data row (1-based).
        row: usize,
        /// Its position (m).
        position: [f64; 3],
        /// The length of its axis.
        axis_length: f64,
        /// Its gain (V/T).
        gain: f64,
    },

    /// References none of which is a channel of the responses.
    #[error(
        "none of the {} reference channels ({}) is a channel of the responses (e.g. {}): the reference rows' \
         `channel` must name the responses' channels exactly (case-sensitive)",
        references.len(),
        references.iter().take(6).cloned().collect::<Vec<_>>().join(", ") + if references.len() > 6 { ", ..." } else { "" },
        examples.join(", ")
    )]
    NoReferenceMatches {
        /// The references' channels, sorted.
        references: Vec<String>,
        /// The first channels of the responses.
        examples: Vec<String>,
    },

    /// Reference axes that look swapped between the channels of a sensor.
    #[error(
        "the axes of reference channels look swapped ({}): each is more than 60° from its own nominal axis \
         and within 30° of another channel's of its sensor; give every reference row its own channel's axis",
        .0.join("; ")
    )]
    SwappedReferenceAxes(Vec<String>),

    /// A self-calibration without a prior model and without a single-coil column.
    #[error(
        "no single-coil column: without a prior model the coils are the response columns that are not \
         designed excitations"
    )]
    NoSingleCoil,

    /// A self-calibration that calibrated none of its free channels.
    #[error(
        "no free channel could be calibrated (see the channels' reasons): only the references have a geometry"
    )]
    NoFreeChannel,

    /// A self-calibration whose degree the responses cannot carry: after the coils' coefficients
    /// (less those a mapping model informs) too few responses are left for the free channels'
    /// geometry ([`crate::calibrate::selfcal`], "What the data determine").
    #[error(
        "lmax {lmax} asks {coefficients} coefficients of {coils} coils from {responses} independent responses \
         ({channels} channels, each at most one per coil{}), which leaves {spare} for the {geometry} geometric \
         unknowns of the free channels (3 per position of {sensors} sensors, 3 per gain of {free} channels): \
         at least {} are needed, {} per geometric unknown, so that the residual can show a misfit in every \
         direction of the geometry; {}",
        if *informed > 0 { format!(", and {informed} coefficients informed by the mapping model") } else { String::new() },
        crate::num::fmt_num(*redundancy * *geometry as f64),
        crate::num::fmt_num(*redundancy),
        match carries {
            Some(l) => format!("lmax {l} is the highest these channels carry"),
            None => "no lmax is carried: add channels or references".to_string(),
        }
    )]
    SelfCalDegree {
        /// The degree asked for.
        lmax: usize,
        /// Its coefficients (all coils).
        coefficients: usize,
        /// Coils.
        coils: usize,
        /// Independent responses (per channel at most one per coil).
        responses: usize,
        /// Coefficients a mapping model's covariance informs (counted as responses).
        informed: usize,
        /// Channels taking part.
        channels: usize,
        /// Responses and informed coefficients beyond the coefficients.
        spare: usize,
        /// Geometric unknowns of the free channels.
        geometry: usize,
        /// Free sensors (positions).
        sensors: usize,
        /// Free channels (gains).
        free: usize,
        /// Responses needed beyond the coefficients per geometric unknown.
        redundancy: f64,
        /// The highest degree the same channels carry, if any.
        carries: Option<usize>,
    },

    /// A geometric model none of whose coils could be refined from the mapping.
    #[error("no coil could be refined (see the coils' reasons)")]
    NothingRefined,

    /// A geometric model given where VSH coefficients are needed (a grid over the mapped ball, the
    /// ranking of candidates, the design of currents).
    #[error(
        "a geometric model has no VSH coefficients, which this needs: fit a VSH model from a mapping of \
         the coils, or give the channels' geometry"
    )]
    NeedsVsh,

    /// A noise level that is not a positive number of tesla.
    #[error("the noise must be a positive field noise in T, got {given}")]
    NoiseNotPositive {
        /// The noise given.
        given: f64,
    },

    /// Candidate coil models expanded about another origin, or to a higher degree, than the model
    /// they would be added to.
    #[error(
        "the candidate coil models must be expanded about the model's origin ({:.4}, {:.4}, {:.4}) m with lmax \
         at most {lmax}; they have origin ({:.4}, {:.4}, {:.4}) m and lmax {candidate_lmax}: refit them about \
         that origin with at most that degree",
        origin[0], origin[1], origin[2], candidate_origin[0], candidate_origin[1], candidate_origin[2]
    )]
    CandidateFrame {
        /// The model's origin (m).
        origin: [f64; 3],
        /// The model's degree.
        lmax: usize,
        /// The candidates' origin (m).
        candidate_origin: [f64; 3],
        /// The candidates' degree.
        candidate_lmax: usize,
    },

    /// Excitations that name a coil the model does not have.
    #[error("`{coil}` names a coil that the model does not have; the model's coils are {}", coils.join(", "))]
    UnknownCoil {
        /// The coil named.
        coil: String,
        /// The model's coils.
        coils: Vec<String>,
    },

    /// A current sd for the coil scales with no prior on the scales, which it would size.
    #[error(
        "the current sd sizes the prior of the coil scales, and there is no prior: give a scale prior \
         (e.g. 1 %) or leave out the current sd"
    )]
    CurrentSdWithoutPrior,

    /// A current sd for the designed currents' scales when none are estimated and no drives are
    /// given.
    #[error(
        "a current sd without the recordings' drives sizes the prior of the designed currents' scales, \
         and held designed scales estimate none: estimate them per excitation or per coil, give the \
         recordings' drives (then the single coils' drives get it), or leave out the current sd"
    )]
    CurrentSdWithHeldScales,

    /// A goodness-of-fit limit for the dipole fits outside 0 to 1.
    #[error("the goodness-of-fit limit must be between 0 and 1, got {given}")]
    MinGofRange {
        /// The limit given.
        given: f64,
    },

    /// A gain for every channel that is not a positive number (V/T).
    #[error("the gain must be a positive gain in V/T, got {given}")]
    GainNotPositive {
        /// The gain given.
        given: f64,
    },

    /// An outlier-rejection factor K that is not a finite number above 1 (at or below 1 every
    /// channel at the RMS residual would go).
    #[error(
        "the outlier-rejection factor K must be a finite number above 1 (a channel is rejected when its \
         residual exceeds K times the RMS residual; 3 to 5 is usual), got {given}"
    )]
    RejectionFactor {
        /// The factor given.
        given: f64,
    },

    /// A side rule's direction that is zero or not finite.
    #[error(
        "the side rule's direction {},{},{} must be finite and not zero",
        direction.x, direction.y, direction.z
    )]
    SideDirection {
        /// The direction given.
        direction: crate::Vec3,
    },

    /// A search region given by other than six bounds.
    #[error("the search region takes six bounds xmin,ymin,zmin,xmax,ymax,zmax (m), got {count}")]
    RegionBounds {
        /// How many were given.
        count: usize,
    },

    /// A search region with a bound that is not a finite number.
    #[error(
        "the search region's bounds {} must be finite numbers (m)",
        bounds.iter().map(|v| v.to_string()).collect::<Vec<_>>().join(",")
    )]
    RegionNotFinite {
        /// The bounds given, xmin,ymin,zmin,xmax,ymax,zmax.
        bounds: Vec<f64>,
    },

    /// A search region whose minimum on an axis is not below its maximum.
    #[error(
        "the search region's {} minimum {min} m is not below its maximum {max} m (the order is \
         xmin,ymin,zmin,xmax,ymax,zmax)",
        ["x", "y", "z"][*axis]
    )]
    RegionOrder {
        /// The axis (0, 1, 2 for x, y, z).
        axis: usize,
        /// Its minimum (m).
        min: f64,
        /// Its maximum (m).
        max: f64,
    },

    /// A table of nominal geometry (no gain column) without a gain for its channels.
    #[error(
        "{table} has no gain column (a channel table with the nominal geometry): give the nominal gain \
         (V/T) of its channels"
    )]
    NominalWithoutGain {
        /// The table (a path, for messages).
        table: String,
    },

    /// Fewer channels shared by the phantom data and the sensors (after the exclusions) than a
    /// dipole's 6 parameters.
    #[error(
        "the phantom data and the sensors share {usable} channels (after the exclusions); a dipole has 6 \
         parameters, so at least 6 channels are needed, and more than 6 for the goodness of fit to mean \
         anything"
    )]
    TooFewChannels {
        /// The channels shared.
        usable: usize,
    },

    /// A peak field for the designed excitations or the single coils' drives that is not a positive
    /// number (T).
    #[error("the peak field must be a positive field in T, got {given}")]
    PeakNotPositive {
        /// The peak given.
        given: f64,
    },

    /// A current limit for the designed excitations that is not a positive number (A).
    #[error("the current limit must be a positive current in A, got {given}")]
    MaxCurrentNotPositive {
        /// The limit given.
        given: f64,
    },

    /// Designs that need more current than the limit in some coil.
    #[error(
        "{} of {of} designs need more than the current limit of {limit} A: {}; lower the peak field to at \
         most {:.4e} T, or raise the limit if the drivers allow it",
        over.len(),
        over.iter().map(|(n, i)| format!("{n} ({i:.4} A)")).collect::<Vec<_>>().join(", "),
        peak_within_limit
    )]
    OverCurrent {
        /// The designs over the limit, each with its largest current (A).
        over: Vec<(String, f64)>,
        /// How many designs there are.
        of: usize,
        /// The limit (A).
        limit: f64,
        /// The largest peak field at which every design keeps within the limit (T).
        peak_within_limit: f64,
    },

    /// A drive within the frequency resolution of its window of the mains frequency or a fitted
    /// harmonic, the collision not accepted: the mains pickup there cannot be told from the drive
    /// and would be added to its response.
    #[error(
        "excitation `{excitation}` is driven at {} Hz, within the frequency resolution 1/T = {} Hz of its \
         window of the mains {} ({} Hz): the mains pickup cannot be told from the drive there and would be \
         added to the response; drive the coils at a frequency away from the line frequency and its \
         harmonics (the paper used 20 Hz), or accept the bias explicitly",
        crate::num::fmt_num(*frequency),
        crate::num::fmt_num(*resolution),
        if *harmonic == 1 { "line frequency".to_string() } else { format!("harmonic {harmonic}") },
        crate::num::fmt_num(*mains)
    )]
    LineCollision {
        /// The excitation.
        excitation: String,
        /// Its drive frequency (Hz).
        frequency: f64,
        /// The frequency resolution 1/T of its window (Hz).
        resolution: f64,
        /// The mains harmonic it collides with (1: the line frequency).
        harmonic: usize,
        /// That harmonic's frequency (Hz).
        mains: f64,
    },

    /// A correlation limit for the lock-in responses outside -1 to 1.
    #[error("the correlation limit must be between -1 and 1, got {}", crate::num::fmt_num(*given))]
    MinCorrelationRange {
        /// The limit given.
        given: f64,
    },

    /// An option of the lock-in's frequency response out of its range.
    #[error("the {option} must be {range}, got {}", crate::num::fmt_num(*given))]
    ResponseOptionRange {
        /// The option, in words ("latency of the acquisition chain (s)").
        option: &'static str,
        /// What it may be ("from 0 to 1 s").
        range: &'static str,
        /// The value given.
        given: f64,
    },
}

/// What a drive that is not on for the whole time the drives are on leaves to track: the words of
/// [`Refused::Shortened`] and of the tracking's warning of the same name.
pub(crate) fn shortened(drive: &str, from: f64, to: f64, span: (f64, f64)) -> String {
    use crate::num::fmt_num as n;
    format!(
        "drive `{drive}` is on only from {} s to {} s of the drives' {} s to {} s: only that \
         time can be tracked",
        n(from),
        n(to),
        n(span.0),
        n(span.1)
    )
}

/// Shorthand for results of this crate.
pub type Result<T, E = Error> = std::result::Result<T, E>;
