//! The domain types: the records that the file formats of `FORMATS.md` hold ([`crate::io`] reads
//! and writes them) and that the methods take and give: a mapping, excitations, responses,
//! channels, calibration and dipole rows, raw recordings and their drives, and the record of a
//! `model.json`.

use std::ops::Range;

use ndarray::Array2;
use serde::{Deserialize, Serialize};

use crate::Vec3;

/// `mapping.tsv`: readings of a reference magnetometer, one per row.
#[derive(Debug, Clone, PartialEq)]
pub struct Mapping {
    /// Position of each reading (m).
    pub positions: Vec<Vec3>,
    /// Sensitive axis of each reading, renormalised to unit length.
    pub axes: Vec<Vec3>,
    /// The `placement` column, if present.
    pub placements: Option<Vec<String>>,
    /// Coil names: all other columns, in file order.
    pub coils: Vec<String>,
    /// `values[reading][coil]`: field along the axis per ampere in the coil (T/A).
    pub values: Vec<Vec<f64>>,
}

impl Mapping {
    /// The readings `rows` (indices, in the order given) as a mapping of their own.
    pub fn readings(&self, rows: &[usize]) -> Mapping {
        Mapping {
            positions: rows.iter().map(|&k| self.positions[k]).collect(),
            axes: rows.iter().map(|&k| self.axes[k]).collect(),
            placements: self
                .placements
                .as_ref()
                .map(|p| rows.iter().map(|&k| p[k].clone()).collect()),
            coils: self.coils.clone(),
            values: rows.iter().map(|&k| self.values[k].clone()).collect(),
        }
    }
}

/// `excitations.tsv`: named current patterns.
#[derive(Debug, Clone, PartialEq)]
pub struct Excitations {
    /// Excitation names (unique).
    pub names: Vec<String>,
    /// Coil names: all columns other than `excitation`, in file order.
    pub coils: Vec<String>,
    /// `currents[excitation][coil]` (A).
    pub currents: Vec<Vec<f64>>,
}

/// `responses.tsv` and, optionally, its `_sd` sidecar.
#[derive(Debug, Clone, PartialEq)]
pub struct Responses {
    /// Channel names (unique).
    pub channels: Vec<String>,
    /// Excitation names: all columns other than `channel`, in file order.
    pub excitations: Vec<String>,
    /// `values[channel][excitation]` (V, or V/A for a coil name); `None` is `n/a`.
    pub values: Vec<Vec<Option<f64>>>,
    /// One-sigma standard errors in the same layout, from `NAME_sd.tsv`; each > 0 or `None`.
    pub sd: Option<Vec<Vec<Option<f64>>>>,
}

impl Responses {
    /// A table with every value given (`values[channel][excitation]`) and no standard errors.
    pub fn complete(
        channels: Vec<String>,
        excitations: Vec<String>,
        values: Vec<Vec<f64>>,
    ) -> Self {
        Responses {
            channels,
            excitations,
            values: values
                .into_iter()
                .map(|row| row.into_iter().map(Some).collect())
                .collect(),
            sd: None,
        }
    }
}

/// One row of `channels.tsv`.
#[derive(Debug, Clone, PartialEq)]
pub struct ChannelInfo {
    /// Channel name, as in `responses.tsv`.
    pub channel: String,
    /// Channels sharing a sensor share one position in a joint fit.
    pub sensor: Option<String>,
    /// Nominal (CAD) position (m).
    pub nominal_position: Option<Vec3>,
    /// Nominal sensitive axis, renormalised to unit length.
    pub nominal_axis: Option<Vec3>,
    /// `status` is `bad`: exclude the channel.
    pub bad: bool,
    /// The measurement session of the channel's single-coil responses (`session`; `None` when
    /// absent or `n/a`): channels of one session share each coil's current
    /// ([`crate::calibrate::scales`]).
    pub session: Option<String>,
}

/// One row of `calibration.tsv`. NaN fields are written as `n/a` and read back as NaN.
#[derive(Debug, Clone, PartialEq)]
pub struct CalibrationRow {
    /// Channel name.
    pub channel: String,
    /// Sensor name (the channel name if the file has none).
    pub sensor: String,
    /// Estimated position (m).
    pub position: Vec3,
    /// Estimated sensitive axis (unit vector).
    pub axis: Vec3,
    /// Estimated gain (V/T).
    pub gain: f64,
    /// One-sigma position uncertainty (m, RMS over axes).
    pub sd_pos: f64,
    /// One-sigma axis uncertainty (rad).
    pub sd_angle: f64,
    /// One-sigma relative gain uncertainty.
    pub sd_gain: f64,
    /// ‖y − ŷ‖ / ‖y‖ of the final fit.
    pub rel_residual: f64,
    /// `ok`, or a word saying what went wrong.
    pub status: String,
}

/// One localized (or true) source.
#[derive(Clone, Debug, PartialEq)]
pub struct DipoleRow {
    /// Source name, as in phantom.tsv.
    pub source: String,
    /// Position (m).
    pub position: Vec3,
    /// Moment (A m²).
    pub moment: Vec3,
    /// Goodness of fit, 1 − ‖y − ŷ‖²/‖y‖².
    pub gof: f64,
    /// One-sigma position uncertainty (m), NaN if unknown.
    pub sd_pos: f64,
    /// `ok`, or why the position is not to be trusted (docs/FORMATS.md).
    pub status: String,
}

/// One coil drive: the current `amplitude · sin(2π·frequency·t + phase)` (A) between `start` and `stop` (s).
#[derive(Debug, Clone, PartialEq)]
pub struct Drive {
    /// The excitation's name (a name from `excitations.tsv` or a coil name); a column of `responses.tsv`.
    pub name: String,
    /// Start of the drive (s, from the first sample), ≥ 0.
    pub start: f64,
    /// End of the drive (s, from the first sample), > `start`, at most the recording's duration.
    pub stop: f64,
    /// Drive frequency (Hz), > 0 and below the Nyquist frequency.
    pub frequency: f64,
    /// Peak current (A), non-zero; the response is the in-phase output amplitude divided by it.
    pub amplitude: f64,
    /// Phase of the drive current (rad) at t = 0.
    pub phase: f64,
}

/// A channel's first-order frequency response, a row of `NAME_frequency_response.tsv`:
/// H(f) = e^{−2πifL} / (1 + i f/f_c).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FirstOrderResponse {
    /// The cut-off f_c (Hz); infinite for an instant sensor.
    pub cutoff: f64,
    /// The latency L (s).
    pub latency: f64,
}

impl FirstOrderResponse {
    /// |H(f)| and arg H(f) (rad) at `f` (Hz).
    pub fn at(&self, f: f64) -> (f64, f64) {
        let x = f / self.cutoff;
        (
            1.0 / (1.0 + x * x).sqrt(),
            -x.atan() - std::f64::consts::TAU * f * self.latency,
        )
    }

    /// Whether the sensor lags at all (a finite cut-off or a latency).
    pub fn lags(&self) -> bool {
        self.cutoff.is_finite() || self.latency != 0.0
    }
}

/// A raw recording: `NAME.npy` with its `NAME.json` sidecar.
#[derive(Debug, Clone, PartialEq)]
pub struct Recording {
    /// Sampling frequency (Hz), > 0.
    pub sampling_frequency: f64,
    /// Channel names, one per row of `data`, unique.
    pub channels: Vec<String>,
    /// The coil drives, in file order; names unique.
    pub excitations: Vec<Drive>,
    /// The samples (V), channels × samples, standard (row-major) layout when read from a file.
    pub data: Array2<f64>,
}

impl Recording {
    /// Number of samples per channel.
    pub fn n_samples(&self) -> usize {
        self.data.ncols()
    }

    /// Duration (s): samples / sampling frequency.
    pub fn duration(&self) -> f64 {
        self.n_samples() as f64 / self.sampling_frequency
    }

    /// Time of sample `i` (s).
    pub fn time(&self, i: usize) -> f64 {
        i as f64 / self.sampling_frequency
    }

    /// The samples of a drive's window: indices `i` with `start ≤ i / fs < stop`, clipped to the recording
    /// (a tolerance of 10⁻⁶ sample absorbs rounding in `start · fs`).
    pub fn window(&self, d: &Drive) -> Range<usize> {
        window_of(d, self.sampling_frequency, self.n_samples())
    }
}

/// The samples of `d`'s window in a recording of `n` samples at `fs` Hz: indices `i` with
/// `start ≤ i / fs < stop`, clipped to `0..n` ([`Recording::window`] of a recording at hand; a
/// simulator uses this one before the recording exists).
pub fn window_of(d: &Drive, fs: f64, n: usize) -> Range<usize> {
    let idx = |t: f64| -> usize {
        let x = (t * fs - 1e-6).ceil();
        if x.is_nan() || x <= 0.0 {
            0
        } else if x >= n as f64 {
            n
        } else {
            x as usize
        }
    };
    let a = idx(d.start);
    let b = idx(d.stop).max(a);
    a..b
}

/// The `format` string of the model files this version reads and writes.
pub const MODEL_FORMAT: &str = "coilcal-model/1";
/// The `basis` string: regular VSH, bfieldtools "energy" normalisation, R = 1 m.
pub const MODEL_BASIS: &str = "vsh-regular-bfieldtools-energy";

/// `model.json`, exactly the `FORMATS.md` layout.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelFile {
    /// [`MODEL_FORMAT`].
    pub format: String,
    /// [`MODEL_BASIS`].
    pub basis: String,
    /// Expansion origin in the mapping frame (m).
    pub origin: [f64; 3],
    /// Highest degree l.
    pub lmax: usize,
    /// Coil names, in coil order.
    pub coils: Vec<String>,
    /// `coefficients[k][coil]`, k = l² − 1 + (m + l), per ampere; `lmax·(lmax+2)` rows.
    pub coefficients: Vec<Vec<f64>>,
    /// Fit statistics.
    pub fit: ModelFitInfo,
}

/// The `fit` object of `model.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelFitInfo {
    /// Normalised RMS error of each coil's fit (one per coil; NaN is written as `null`).
    pub nrmse: Vec<f64>,
    /// Number of mapping readings used.
    pub points: usize,
    /// Radius (m) of the region the mapping covered, if recorded.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reference_radius: Option<f64>,
    /// Condition number of the least-squares problem, if recorded.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub condition: Option<f64>,
    /// The models' error estimate (`crate::model::ModelError`), if recorded.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<ModelErrorInfo>,
    /// The placement refinement the model was fitted after (`crate::model::refine`), if any.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub refinement: Option<ModelRefinementInfo>,
}

/// The `fit.refinement` object of `model.json`: a record of the placement refinement (the model's
/// coefficients already are those at the corrected poses; nothing here is needed to use it).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelRefinementInfo {
    /// Number of placements refined.
    pub placements: usize,
    /// Prior sd of a correction's translation (m, per axis) and rotation (rad, per axis).
    pub prior_position: f64,
    /// See `prior_position`.
    pub prior_angle: f64,
    /// The placement held at its nominal pose, or `null` for the mean-zero gauge.
    pub reference: Option<String>,
    /// RMS translation (m, 3-D length) and rotation (rad) of the corrections.
    pub rms_translation: f64,
    /// See `rms_translation`.
    pub rms_rotation: f64,
    /// Relative sd of the frame's scale, which the readings cannot tell (the placements' net
    /// dilation against the nominal jig, for translation errors of the prior's size); `null` when
    /// not recorded (models written before it was).
    #[serde(default)]
    pub scale_sd: Option<f64>,
    /// The centre of that dilation (m): the placements' mean nominal centre; `null` when not
    /// recorded.
    #[serde(default)]
    pub scale_centre: Option<[f64; 3]>,
    /// The sd per axis of the frame's rigid pose, which the readings cannot tell: its translation
    /// (m) and rotation (rad) about `frame_centre`; `null` when not recorded (models written before
    /// it was).
    #[serde(default)]
    pub frame_sd: Option<[f64; 2]>,
    /// The centre of the frame's rotation (m); `null` when not recorded.
    #[serde(default)]
    pub frame_centre: Option<[f64; 3]>,
    /// Per coil, the nRMSE of the fit at the nominal poses (`fit.nrmse` is the one after).
    pub nrmse_before: Vec<f64>,
    /// Pooled held-out nRMSE (placements held out, predicted at their nominal poses) without and
    /// with refinement; `null` when not computed.
    pub cv_nrmse_before: Option<f64>,
    /// See `cv_nrmse_before`.
    pub cv_nrmse_after: Option<f64>,
    /// Pose directions whose data information is below the prior's.
    pub prior_dominated: usize,
}

/// The `fit.error` object of `model.json`: what the mapping says about the models' own errors.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelErrorInfo {
    /// C, coils × coils: covariance of the coils' model errors per field component ((T/A)²).
    pub covariance: Vec<Vec<f64>>,
    /// G = (SᵀS)⁻¹, K × K, in coefficient units.
    pub gram_inverse: Vec<Vec<f64>>,
    /// Per coil, the nRMSE of readings held out by placement (`null` where unknown).
    pub cv_nrmse: Vec<f64>,
    /// τ: the models' own error at a point as a share of `covariance`'s diagonal
    /// ([`crate::model::ModelError`]).
    pub point_share: f64,
}
