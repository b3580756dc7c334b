//! Set-ups for tracking experiments ([`coilcal::track`]), shared by the tests and the benchmarks: the
//! tracker's start from a known array, one window's amplitudes straight from a coil model, and the
//! paper lab's moving-array recording with its fitted models.
//!
//! The amplitudes of [`model_amplitudes`] are the model's own responses y_ce = g_c **n**_c · B_e(r_c)
//! (V/A, B_e the field of coil e at 1 A) plus Gaussian noise of standard error `rel` times the
//! channel's RMS response, reported as the standard error: what an ideal lock-in of a white-noise
//! recording gives, without the coil models' errors.

use nalgebra::DMatrix;
use rand::Rng;

use crate::lab::TrueChannel;
use crate::paper::{PaperConfig, PaperLab};
use crate::recording::{Fault, Synthesized, Trajectory};
use coilcal::model::{self, FitParams, Model, ModelError};
use coilcal::track::{Amplitudes, StartChannel};
use coilcal::Error;

/// The tracker's start at the channels' true geometry (position, axis × gain).
pub fn start_channels(channels: &[TrueChannel]) -> Vec<StartChannel> {
    channels
        .iter()
        .map(|c| StartChannel {
            name: c.name.clone(),
            sensor: c.sensor.clone(),
            position: c.position,
            gain_vector: c.axis * c.gain,
        })
        .collect()
}

/// A models' error estimate C = s² I between coils with only the pointwise term (τ = 1, no
/// coefficient error): δB_e(r) independent N(0, s² I₃) per coil (T/A). s = 0 states that the model
/// is exact (the responses of [`model_amplitudes`]), so that the tracker's residual test runs.
pub fn pointwise_error(model: &Model, s: f64) -> ModelError {
    let (k, e) = model.coefficients.shape();
    ModelError {
        covariance: DMatrix::identity(e, e) * (s * s),
        gram_inverse: DMatrix::zeros(k, k),
        cv_nrmse: Vec::new(),
        point_share: 1.0,
    }
}

/// The noiseless responses `[channel][coil]` (V/A) of `channels` to every coil of `model`.
pub fn model_responses(model: &Model, channels: &[TrueChannel]) -> Vec<Vec<f64>> {
    let betas: Vec<Vec<f64>> = (0..model.coils.len())
        .map(|e| model.coefficients.column(e).iter().copied().collect())
        .collect();
    channels
        .iter()
        .map(|c| {
            betas
                .iter()
                .map(|beta| c.gain * model.field(beta, &c.position).dot(&c.axis))
                .collect()
        })
        .collect()
}

/// One window's amplitudes of `channels` from `model` (module doc), relative noise `rel` drawn from
/// `rng`.
pub fn model_amplitudes(
    model: &Model,
    channels: &[TrueChannel],
    rel: f64,
    rng: &mut impl Rng,
) -> Amplitudes {
    let y = model_responses(model, channels);
    let nc = model.coils.len();
    let mut values = DMatrix::zeros(channels.len(), nc);
    let mut sd = DMatrix::zeros(channels.len(), nc);
    for (i, yi) in y.iter().enumerate() {
        let rms = (yi.iter().map(|v| v * v).sum::<f64>() / nc as f64).sqrt();
        for e in 0..nc {
            let n: f64 = rng.sample(rand_distr::StandardNormal);
            values[(i, e)] = yi[e] + n * rel * rms;
            sd[(i, e)] = rel * rms;
        }
    }
    Amplitudes { values, sd }
}

/// The paper lab with a moving array: its configuration's multiplexed drives `spacing` Hz apart and
/// a motion recording of `duration` s, and the coil models fitted (lmax 5) to its mapping.
pub struct MovingLab {
    /// The lab.
    pub lab: PaperLab,
    /// The coil models fitted to the lab's mapping (with their error estimate).
    pub model: Model,
    /// The recording of the moving array and its true trajectory.
    pub recording: (Synthesized, Trajectory),
}

impl MovingLab {
    /// The lab of `seed` (module doc).
    ///
    /// # Errors
    /// As [`PaperLab::new`], [`model::fit`] and [`PaperLab::motion_recording`].
    pub fn new(seed: u64, spacing: f64, duration: f64) -> Result<Self, Error> {
        Self::with_faults(seed, spacing, duration, &[])
    }

    /// [`MovingLab::new`] with `faults` in its recording ([`PaperLab::faulty_motion_recording`]).
    ///
    /// # Errors
    /// As [`MovingLab::new`], and as [`PaperLab::faulty_motion_recording`].
    pub fn with_faults(
        seed: u64,
        spacing: f64,
        duration: f64,
        faults: &[Fault],
    ) -> Result<Self, Error> {
        let mut config = PaperConfig {
            seed,
            ..Default::default()
        };
        config.recording.multiplex_spacing = spacing;
        config.recording.motion_duration = duration;
        Self::with_config(&config, faults)
    }

    /// [`MovingLab::with_faults`] of the lab `config` (its seed, drives and recording: e.g. without
    /// the sessions' current drift, [`crate::acceptance::without_drift`]).
    ///
    /// # Errors
    /// As [`MovingLab::with_faults`].
    pub fn with_config(config: &PaperConfig, faults: &[Fault]) -> Result<Self, Error> {
        let lab = PaperLab::new(config)?;
        let (model, _) = model::fit(
            &lab.mapping,
            &FitParams {
                lmax: 5,
                origin: None,
            },
        )?;
        let recording = lab.faulty_motion_recording(faults)?;
        Ok(MovingLab {
            lab,
            model,
            recording,
        })
    }

    /// The tracker's start: the OPMs' true geometry at t = 0.
    pub fn start(&self) -> Vec<StartChannel> {
        start_channels(&self.lab.opm)
    }
}
