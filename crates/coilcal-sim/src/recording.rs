//! Raw recordings of the simulated lab (FORMATS.md "Raw recordings": `NAME.npy` + `NAME.json`): the
//! channels' time series while coils (or phantom dipoles) are driven, with the interference and noise
//! of a real OPM recording, for `coilcal lockin`, the demo and the tracker.
//!
//! # The signal
//!
//! Drive e is the current pattern i_e (A per coil, the realised DAC fundamentals of
//! [`PaperLab`]'s drives, times the session's current drift) scaled by A_e and switched on over its
//! window: I_e(t) = A_e i_e sin(2πf_e t + φ_e) for start_e ≤ t < stop_e (t = sample/f_s). A channel
//! with gain g, unit axis n and position r reads, in volts,
//!
//! ```text
//! y(t) = Σ_e A_e κ_e(t) sin(2πf_e t + φ_e)  +  g·[b_w(t) + b_f(t) + Σ_h m_h sin(2πh f_line t + ϕ_h) + o + d·t]
//! κ_e(t) = g n(t)·Σ_coil i_e,coil B_coil(r(t))                 (V/A; for a phantom dipole g n·B_dip(r))
//! ```
//!
//! so the lock-in response of drive e is κ_e (what [`PaperLab::opm_responses`] reports, without its
//! noise). Noise and interference are in tesla, per channel, from the channel's own random stream:
//! white noise b_w of density [`super::paper::OpmConfig::noise`] (15 fT/√Hz, QuSpin QZFM Gen-2), 1/f
//! noise b_f, mains pickup at the line frequency and its harmonics (amplitudes m_h drawn per channel in
//! [0.5, 1.5]·[`RecordingConfig::mains`], random phases), a DC offset o and a linear drift d
//! ([`Noise`]).
//!
//! **1/f noise** is a bank of first-order (AR(1)) processes, one per octave from 0.01 Hz to f_s/4,
//! x_k = a x_{k−1} + √q ε_k with a = e^{−2πf_j/f_s} and q ∝ f_j; each has the one-sided density
//! 2q / (f_s |1 − a e^{−iω}|²), ω = 2πf/f_s, and their sum is 1/f to within a few per cent between the
//! lowest and highest corners. It is scaled so that its density at 10 Hz is exactly S²·f_c/(10 Hz),
//! S the white level and f_c [`RecordingConfig::flicker_corner`]; [`Noise::psd`] gives the exact
//! density of the sum. Each process starts in its stationary distribution.
//!
//! Quantisation harmonics of the DAC are not synthesized (only the fundamental each drive realises).
//!
//! # Sensor dynamics
//!
//! Each channel reads the drives through its frequency response H(f) ([`SensorResponse`]: first
//! order, H = e^{−2πifτ}/(1 + i f/f_c), f_c the channel's cut-off and τ the acquisition chain's
//! latency): drive e enters as A_e κ_e |H(f_e)| sin(2πf_e t + φ_e + arg H(f_e)). The lab's OPMs get
//! their cut-offs from [`super::paper::OpmConfig::bandwidth`] (0, instant, by default; the
//! fluxgate is always instant). Noise and interference are added after the sensor (they are the
//! output's). A moving array's κ_e(t) changes slowly against 1/f_c, so H acts on the carrier only.
//!
//! # Motion
//!
//! [`synthesize`] takes a rigid pose of the array as a function of time, r ↦ R(t) r + t(t) in the
//! mapping frame, applied to every channel's position and axis. κ_e is evaluated at knots every
//! [`KNOT_INTERVAL`] and interpolated per sample by Catmull–Rom cubics: for motions with periods of
//! seconds or more the interpolation error is below 10⁻⁶ of κ. [`Trajectory`] is a smooth rigid
//! head movement (a few mm and degrees over tens of seconds, a sum of one slow sinusoid per axis,
//! rotating about the centre of the holder's sphere), identity at t = 0 so that the static truth
//! holds at the start.
//!
//! # The recordings of the lab ([`PaperLab::opm_recordings`] and friends)
//!
//! - As in the paper: the OPMs measure B_x or B_y in turn, coils driven one at a time at 20 Hz for 2 s
//!   each, then the designed excitations: `opm_bx_coils`, `opm_bx_excitations`, `opm_by_coils`,
//!   `opm_by_excitations` (24 channels each; the sessions of [`PaperLab::session_drift`]); and the
//!   phantom dipoles one at a time, `phantom_bx`, `phantom_by` (drive amplitude 1: the response is the
//!   output in V at the configured moment).
//! - `multiplexed`: every working coil at once, each at its own frequency
//!   ([`RecordingConfig::multiplexed_frequencies`]), all 48 channels read together, 10 s.
//! - `motion`: the same multiplexed drives while the array moves along [`Trajectory`], 30 s.

use std::f64::consts::TAU;
use std::path::Path;

use nalgebra::Rotation3;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::lab::TrueChannel;
use super::paper::{stream, DriveConfig, PaperLab};
use coilcal::error::FileError;
use coilcal::field::biot_savart::{Dipole, FieldSource};
use coilcal::io::raw::{NpyDtype, NpyOrder};
use coilcal::io::Outputs;
use coilcal::num::fmt_num;
use coilcal::types::Excitations;
use coilcal::types::{window_of, Drive, Recording};
use coilcal::{Error, Vec3};

/// Interval of the knots at which a moving array's couplings are evaluated (s).
pub const KNOT_INTERVAL: f64 = 0.05;

/// Most mains harmonics a configuration may list.
pub const MAX_MAINS_HARMONICS: usize = 100;

/// Longest recording a configuration may ask for (s).
pub const MAX_DURATION: f64 = 3600.0;

/// The most samples (channels × samples) one simulated recording may hold: 2·10⁸, 1.6 GB of f64,
/// twice that while it is made. An hour of 48 channels at 1 kHz is 1.7·10⁸.
pub const MAX_RECORDING_VALUES: f64 = 2e8;

/// Random streams of the recordings: `STREAM_RECORDING + (recording << 16) + channel`.
const STREAM_RECORDING: u64 = 0x5245_4300_0000;
const STREAM_MOTION: u64 = 0x5245_4400_0000;

/// Raw-recording settings of the paper's lab (TOML table `[recording]`). Every default says where it
/// comes from; "assumed" marks an order of magnitude with no figure in the paper.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RecordingConfig {
    /// Sampling frequency (Hz). Paper Sec. 3.3: "the data sampling rate of the lock-in amplifier
    /// output that serves as the OPM magnetometer signal is set to 1 kHz".
    pub sampling_frequency: f64,
    /// Mains frequency (Hz): 50 (Europe, `coilcal lockin`'s default). The paper's lab (Sandia,
    /// USA) has 60 Hz mains; set 60 and run lockin with `--line-frequency 60`.
    pub line_frequency: f64,
    /// Peak mains pickup at the line frequency and its harmonics (T), h = 1, 2, …; each channel draws
    /// its own amplitude in [0.5, 1.5] times this and a random phase. Assumed: a few pT of residual
    /// mains inside a magnetically shielded room, odd harmonics stronger.
    pub mains: Vec<f64>,
    /// Corner of the OPM 1/f noise (Hz): the frequency where it equals the white level. Assumed 1 Hz:
    /// QuSpin specifies the Gen-2 QZFM's < 15 fT/√Hz over 3–100 Hz, the 1/f rise lies below that.
    pub flicker_corner: f64,
    /// RMS DC offset per channel (T). Assumed: the residual field after the OPM's on-sensor field
    /// zeroing, 0.1 nT.
    pub dc_offset: f64,
    /// RMS linear drift rate per channel (T/s). Assumed: 1 pT/s of slow OPM output drift.
    pub drift_rate: f64,
    /// Lowest frequency of the multiplexed drives (Hz); above the 1/f corner so that the coil
    /// responses sit on white noise. Assumed (the paper proposes multiplexing without numbers).
    pub multiplex_first: f64,
    /// Spacing of the multiplexed drive frequencies (Hz): drives are told apart by windows of at
    /// least 1/spacing (0.5 s for 2 Hz, a tracking rate of 2 Hz or more with overlapping windows).
    pub multiplex_spacing: f64,
    /// Duration of the multiplexed (static) recording (s).
    pub multiplex_duration: f64,
    /// Duration of the moving-array recording (s).
    pub motion_duration: f64,
    /// Peak translation of the head movement per axis (m): a few mm, as in MEG head-position traces.
    pub motion_translation: f64,
    /// Peak rotation of the head movement per axis (degrees).
    pub motion_rotation_deg: f64,
    /// Shortest and longest period of the movement's sinusoids (s): slow, tens of seconds.
    pub motion_period: [f64; 2],
}

impl Default for RecordingConfig {
    fn default() -> Self {
        RecordingConfig {
            sampling_frequency: 1000.0,
            line_frequency: 50.0,
            mains: vec![2e-12, 0.3e-12, 0.8e-12],
            flicker_corner: 1.0,
            dc_offset: 0.1e-9,
            drift_rate: 1e-12,
            multiplex_first: 11.0,
            multiplex_spacing: 2.0,
            multiplex_duration: 10.0,
            motion_duration: 30.0,
            motion_translation: 3e-3,
            motion_rotation_deg: 3.0,
            motion_period: [15.0, 40.0],
        }
    }
}

impl RecordingConfig {
    /// The checks of `PaperConfig::validate` for this table: (key, what is wrong).
    pub(crate) fn check(&self, drive: &DriveConfig) -> Result<(), (String, String)> {
        let bad = |key: &str, why: String| Err((format!("recording.{key}"), why));
        for (key, v) in [
            ("sampling_frequency", self.sampling_frequency),
            ("line_frequency", self.line_frequency),
            ("multiplex_first", self.multiplex_first),
            ("multiplex_spacing", self.multiplex_spacing),
            ("multiplex_duration", self.multiplex_duration),
            ("motion_duration", self.motion_duration),
            ("motion_period", self.motion_period[0]),
            ("motion_period", self.motion_period[1]),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return bad(
                    key,
                    format!("must be finite and positive, got {}", fmt_num(v)),
                );
            }
        }
        for (key, v) in [
            ("flicker_corner", self.flicker_corner),
            ("dc_offset", self.dc_offset),
            ("drift_rate", self.drift_rate),
            ("motion_translation", self.motion_translation),
            ("motion_rotation_deg", self.motion_rotation_deg),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return bad(key, format!("must be finite and ≥ 0, got {}", fmt_num(v)));
            }
        }
        if self.mains.len() > MAX_MAINS_HARMONICS
            || self.mains.iter().any(|m| !(m.is_finite() && *m >= 0.0))
        {
            return bad(
                "mains",
                format!("at most {MAX_MAINS_HARMONICS} finite amplitudes ≥ 0 (T)"),
            );
        }
        if self.motion_period[0] > self.motion_period[1] {
            return bad("motion_period", "give [shortest, longest]".into());
        }
        if self.motion_rotation_deg > 90.0 {
            return bad("motion_rotation_deg", "at most 90°".into());
        }
        for (key, d) in [
            ("multiplex_duration", self.multiplex_duration),
            ("motion_duration", self.motion_duration),
        ] {
            if d > MAX_DURATION {
                return bad(key, format!("at most {MAX_DURATION} s"));
            }
        }
        let nyquist = self.sampling_frequency / 2.0;
        if drive.frequency >= nyquist {
            return bad(
                "sampling_frequency",
                format!(
                    "the drive frequency {} Hz must be below the Nyquist frequency {} Hz",
                    fmt_num(drive.frequency),
                    fmt_num(nyquist)
                ),
            );
        }
        if drive.window * self.sampling_frequency > MAX_DURATION * 1e5 {
            return bad("sampling_frequency", "too many samples per window".into());
        }
        Ok(())
    }

    /// The noise of a channel with white density `density` (T/√Hz).
    pub fn noise(&self, density: f64) -> Noise {
        Noise {
            density,
            flicker_corner: self.flicker_corner,
            line_frequency: self.line_frequency,
            mains: self.mains.clone(),
            dc_offset: self.dc_offset,
            drift_rate: self.drift_rate,
        }
    }

    /// `count` drive frequencies from [`multiplex_first`](Self::multiplex_first) up in steps of
    /// [`multiplex_spacing`](Self::multiplex_spacing), skipping any closer than half a spacing to the
    /// line frequency or one of its harmonics; an error if they do not fit below the Nyquist
    /// frequency minus a spacing.
    pub fn multiplexed_frequencies(&self, count: usize) -> Result<Vec<f64>, Error> {
        let (first, step, fl) = (
            self.multiplex_first,
            self.multiplex_spacing,
            self.line_frequency,
        );
        let top = self.sampling_frequency / 2.0 - step;
        let mut out = Vec::with_capacity(count);
        let mut k = 0usize;
        while out.len() < count {
            let f = first + k as f64 * step;
            if f > top {
                return Err(Error::InvalidOption(format!(
                    "{count} multiplexed drives from {} Hz in steps of {} Hz do not fit below {} Hz \
                     (Nyquist minus a step); lower recording.multiplex_first or multiplex_spacing, or \
                     raise recording.sampling_frequency",
                    fmt_num(first),
                    fmt_num(step),
                    fmt_num(top)
                )));
            }
            let h = (f / fl).round();
            if h < 1.0 || (f - h * fl).abs() >= step / 2.0 {
                out.push(f);
            }
            k += 1;
        }
        Ok(out)
    }
}

// ------------------------------------------------------------------------------------------- noise

/// Noise and interference of one kind of channel (module doc), in tesla.
#[derive(Clone, Debug, PartialEq)]
pub struct Noise {
    /// White noise density S (T/√Hz, one-sided).
    pub density: f64,
    /// 1/f corner f_c (Hz); 0 for none.
    pub flicker_corner: f64,
    /// Mains frequency (Hz).
    pub line_frequency: f64,
    /// Peak mains amplitude per harmonic (T), scaled per channel by U(0.5, 1.5).
    pub mains: Vec<f64>,
    /// RMS DC offset (T).
    pub dc_offset: f64,
    /// RMS drift rate (T/s).
    pub drift_rate: f64,
}

/// The 1/f filter bank at sampling frequency `fs`: (a_j, q_j) with q_j for a unit scale.
fn flicker_bank(fs: f64) -> Vec<(f64, f64)> {
    let mut out = Vec::new();
    let mut f = 0.01;
    while f <= fs / 4.0 {
        out.push(((-TAU * f / fs).exp(), f));
        f *= 2.0;
    }
    out
}

fn bank_psd(bank: &[(f64, f64)], f: f64, fs: f64) -> f64 {
    let w = TAU * f / fs;
    bank.iter()
        .map(|&(a, q)| 2.0 * q / (fs * (1.0 - 2.0 * a * w.cos() + a * a)))
        .sum()
}

impl Noise {
    /// The scale of the filter bank's innovations (module doc).
    fn flicker_scale(&self, fs: f64) -> f64 {
        let f_ref = 10.0f64.min(fs / 8.0);
        self.density.powi(2) * self.flicker_corner / f_ref / bank_psd(&flicker_bank(fs), f_ref, fs)
    }

    /// The exact one-sided density (T²/Hz) of the random noise (white plus 1/f) at `f`, sampled at `fs`.
    pub fn psd(&self, f: f64, fs: f64) -> f64 {
        let flicker = if self.flicker_corner > 0.0 {
            self.flicker_scale(fs) * bank_psd(&flicker_bank(fs), f, fs)
        } else {
            0.0
        };
        self.density.powi(2) + flicker
    }

    /// `n` samples of this noise and interference (T) at `fs`, from `rng`.
    pub fn samples(&self, n: usize, fs: f64, rng: &mut ChaCha8Rng) -> Vec<f64> {
        let sigma = self.density * (fs / 2.0).sqrt();
        let bank = if self.flicker_corner > 0.0 {
            let c = self.flicker_scale(fs);
            flicker_bank(fs)
                .into_iter()
                .map(|(a, q)| (a, (c * q).sqrt()))
                .collect()
        } else {
            Vec::new()
        };
        let gauss = |rng: &mut ChaCha8Rng| rng.sample::<f64, _>(StandardNormal);
        let mut state: Vec<f64> = bank
            .iter()
            .map(|&(a, s)| gauss(rng) * s / (1.0 - a * a).sqrt())
            .collect();
        let mains: Vec<(f64, f64, f64)> = self
            .mains
            .iter()
            .enumerate()
            .map(|(h, m)| {
                let amp = m * rng.random_range(0.5..1.5);
                (
                    amp,
                    TAU * self.line_frequency * (h + 1) as f64,
                    rng.random_range(0.0..TAU),
                )
            })
            .collect();
        let offset = gauss(rng) * self.dc_offset;
        let drift = gauss(rng) * self.drift_rate;
        (0..n)
            .map(|i| {
                let t = i as f64 / fs;
                let mut y = offset + drift * t + sigma * gauss(rng);
                for ((a, s), x) in bank.iter().zip(state.iter_mut()) {
                    *x = a * *x + s * gauss(rng);
                    y += *x;
                }
                for &(amp, w, ph) in &mains {
                    y += amp * (w * t + ph).sin();
                }
                y
            })
            .collect()
    }
}

// ------------------------------------------------------------------------------------------ motion

/// A rigid pose: r ↦ rotation · r + translation (mapping frame).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RigidPose {
    /// Rotation.
    pub rotation: Rotation3<f64>,
    /// Translation (m).
    pub translation: Vec3,
}

impl RigidPose {
    /// No motion.
    pub fn identity() -> Self {
        RigidPose {
            rotation: Rotation3::identity(),
            translation: Vec3::zeros(),
        }
    }

    /// The rotation as a rotation vector (axis × angle, rad).
    pub fn rotation_vector(&self) -> Vec3 {
        self.rotation.scaled_axis()
    }

    /// A point moved by the pose.
    pub fn apply(&self, r: &Vec3) -> Vec3 {
        self.rotation * r + self.translation
    }

    /// A channel moved by the pose: position moved, axis rotated, gain kept.
    pub fn apply_channel(&self, ch: &TrueChannel) -> TrueChannel {
        TrueChannel {
            position: self.apply(&ch.position),
            axis: self.rotation * ch.axis,
            ..ch.clone()
        }
    }
}

/// A smooth rigid head movement (module doc): per axis, translation
/// A_a w_a [sin(2πt/P_a + ϕ_a) − sin ϕ_a] and rotation-vector component likewise, about `centre`.
#[derive(Clone, Debug, PartialEq)]
pub struct Trajectory {
    /// Centre of rotation (m): the centre of the holder's sphere.
    pub centre: Vec3,
    /// Per axis x, y, z: (peak, period, phase) of the translation (m, s, rad).
    pub translation: [(f64, f64, f64); 3],
    /// Per axis: (peak, period, phase) of the rotation-vector component (rad, s, rad).
    pub rotation: [(f64, f64, f64); 3],
}

impl Trajectory {
    /// The movement of the paper's lab for `seed` ([`RecordingConfig`]'s motion settings).
    pub fn from_config(lab: &PaperLab) -> Self {
        let c = &lab.config.recording;
        let mut rng = stream(lab.config.seed, STREAM_MOTION);
        let [p0, p1] = c.motion_period;
        let mut axis = |peak: f64| -> (f64, f64, f64) {
            let w = rng.random_range(0.5..=1.0) * if rng.random_bool(0.5) { 1.0 } else { -1.0 };
            let period = if p1 > p0 {
                rng.random_range(p0..=p1)
            } else {
                p0
            };
            (peak * w, period, rng.random_range(0.0..TAU))
        };
        let translation = [0; 3].map(|_| axis(c.motion_translation));
        let rotation = [0; 3].map(|_| axis(c.motion_rotation_deg.to_radians()));
        Trajectory {
            centre: Vec3::from(lab.config.array.centre) - Vec3::y() * lab.config.array.radius,
            translation,
            rotation,
        }
    }

    fn component((peak, period, phase): (f64, f64, f64), t: f64) -> f64 {
        peak * ((TAU * t / period + phase).sin() - phase.sin())
    }

    /// The pose at time `t` (s); the identity at t = 0.
    pub fn pose(&self, t: f64) -> RigidPose {
        let v = Vec3::from_fn(|i, _| Self::component(self.rotation[i], t));
        let d = Vec3::from_fn(|i, _| Self::component(self.translation[i], t));
        let rotation = Rotation3::new(v);
        RigidPose {
            rotation,
            translation: self.centre - rotation * self.centre + d,
        }
    }
}

// -------------------------------------------------------------------------------------- synthesis

/// What a drive drives.
#[derive(Clone, Debug, PartialEq)]
pub enum Source {
    /// Coil currents per unit of the drive amplitude (A/A, one per working coil of the lab).
    Currents(Vec<f64>),
    /// A dipole at a fixed position with its moment per unit of the drive amplitude (m, A m²).
    Dipole {
        /// Position (m).
        position: Vec3,
        /// Moment per unit amplitude (A m²).
        moment: Vec3,
    },
}

/// One drive of a synthesized recording: its sidecar entry and what it drives.
#[derive(Clone, Debug, PartialEq)]
pub struct DriveSpec {
    /// The sidecar entry (name, window, frequency, amplitude, phase).
    pub drive: Drive,
    /// The source.
    pub source: Source,
}

/// A synthesized recording and its noiseless truth.
#[derive(Clone, Debug)]
pub struct Synthesized {
    /// The recording (V).
    pub recording: Recording,
    /// `responses[channel][drive]`: κ_e at t = 0 (module doc), the DC-equivalent response: what a
    /// noiseless lock-in reports of an instant sensor. A channel with a frequency response H reads
    /// |H(f_e)|·κ_e at the phase arg H(f_e) ([`Synthesized::sensors`]).
    pub responses: Vec<Vec<f64>>,
    /// Each channel's frequency response (instant for the fluxgate and for OPMs without
    /// `opm.bandwidth`).
    pub sensors: Vec<SensorResponse>,
}

/// A channel's frequency response (module doc, "Sensor dynamics"): a first-order low pass of cut-off
/// `cutoff` and a fixed `latency`, H(f) = e^{−2πifτ} / (1 + i f/f_c).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SensorResponse {
    /// 3 dB cut-off (Hz); infinite for an instant sensor.
    pub cutoff: f64,
    /// Latency of the acquisition chain (s).
    pub latency: f64,
}

impl SensorResponse {
    /// A sensor that responds instantly: H = 1.
    pub const INSTANT: SensorResponse = SensorResponse {
        cutoff: f64::INFINITY,
        latency: 0.0,
    };

    /// Whether H = 1 at every frequency.
    pub fn is_instant(&self) -> bool {
        self.cutoff == f64::INFINITY && self.latency == 0.0
    }

    /// (|H(f)|, arg H(f)) at `f` (Hz): 1/√(1 + (f/f_c)²) and −atan(f/f_c) − 2πfτ (rad).
    pub fn at(&self, f: f64) -> (f64, f64) {
        let x = f / self.cutoff;
        (1.0 / x.hypot(1.0), -x.atan() - TAU * f * self.latency)
    }
}

/// The coupling κ (V per unit drive amplitude) of every drive for a channel at its (moved) place.
fn couplings(lab: &PaperLab, ch: &TrueChannel, drives: &[DriveSpec]) -> Vec<f64> {
    let coil_fields: Vec<Option<f64>> = (0..lab.coils.names.len())
        .map(|c| {
            drives
                .iter()
                .any(|d| matches!(&d.source, Source::Currents(i) if i.get(c).is_some_and(|x| *x != 0.0)))
                .then(|| ch.gain * ch.axis.dot(&lab.coils.field(c, &ch.position)))
        })
        .collect();
    drives
        .iter()
        .map(|d| match &d.source {
            Source::Currents(i) => i
                .iter()
                .zip(&coil_fields)
                .map(|(i, k)| if *i != 0.0 { i * k.unwrap_or(0.0) } else { 0.0 })
                .sum(),
            Source::Dipole { position, moment } => {
                ch.gain
                    * ch.axis
                        .dot(&Dipole::new(*position, *moment).field(&ch.position))
            }
        })
        .collect()
}

/// κ (V per unit drive amplitude, `[channel][drive]`) of `drives` for `channels` moved by `pose`: the
/// noiseless lock-in responses of a static recording at that pose.
pub fn responses_at(
    lab: &PaperLab,
    channels: &[TrueChannel],
    drives: &[DriveSpec],
    pose: &RigidPose,
) -> Vec<Vec<f64>> {
    channels
        .iter()
        .map(|ch| couplings(lab, &pose.apply_channel(ch), drives))
        .collect()
}

/// Catmull–Rom weights at fraction `u` ∈ [0, 1) between knots 1 and 2 of four.
fn catmull_rom(u: f64) -> [f64; 4] {
    let (u2, u3) = (u * u, u * u * u);
    [
        0.5 * (-u3 + 2.0 * u2 - u),
        0.5 * (3.0 * u3 - 5.0 * u2 + 2.0),
        0.5 * (-3.0 * u3 + 4.0 * u2 + u),
        0.5 * (u3 - u2),
    ]
}

/// Synthesizes `samples` samples at `fs` of `channels` (in their place at t = 0) while `drives` run,
/// with `noise` (T, times each channel's gain), the array moved by `motion(t)` if given. Channel c's
/// noise comes from stream `stream_id + c` of `seed`, so the recording is the same on any number of
/// threads.
///
/// # Errors
/// [`Error::InvalidOption`] for a drive whose window is empty in the recording, or a current vector
/// whose length is not the lab's coil count.
#[allow(clippy::too_many_arguments)]
pub fn synthesize(
    lab: &PaperLab,
    channels: &[TrueChannel],
    drives: &[DriveSpec],
    samples: usize,
    fs: f64,
    noise: &Noise,
    motion: Option<&(dyn Fn(f64) -> RigidPose + Sync)>,
    seed: u64,
    stream_id: u64,
) -> Result<Synthesized, Error> {
    let values = channels.len() as f64 * samples as f64;
    if values > MAX_RECORDING_VALUES {
        return Err(Error::InvalidOption(format!(
            "a recording of {} channels × {samples} samples ({} s at {} Hz) would take {:.1} GB, more than the \
             {:.1} GB a simulated recording may: shorten it (phantom.window, drive.window, \
             recording.multiplex_duration, recording.motion_duration) or lower recording.sampling_frequency",
            channels.len(),
            fmt_num(samples as f64 / fs),
            fmt_num(fs),
            values * 8.0 / 1e9,
            MAX_RECORDING_VALUES * 8.0 / 1e9
        )));
    }
    let ncoils = lab.coils.names.len();
    for d in drives {
        if let Source::Currents(i) = &d.source {
            if i.len() != ncoils {
                return Err(Error::InvalidOption(format!(
                    "drive `{}` gives {} coil currents for {ncoils} coils",
                    d.drive.name,
                    i.len()
                )));
            }
        }
        if window_of(&d.drive, fs, samples).is_empty() {
            return Err(Error::InvalidOption(format!(
                "drive `{}` ({}..{} s) has no sample in the recording of {} s",
                d.drive.name,
                fmt_num(d.drive.start),
                fmt_num(d.drive.stop),
                fmt_num(samples as f64 / fs)
            )));
        }
    }
    // The reference sinusoid of each drive over its window, shared by every channel.
    let waves: Vec<(std::ops::Range<usize>, Vec<f64>)> = drives
        .iter()
        .map(|d| {
            let d = &d.drive;
            let win = window_of(d, fs, samples);
            let s = win
                .clone()
                .map(|i| {
                    d.amplitude * (TAU * (d.frequency * (i as f64 / fs)).fract() + d.phase).sin()
                })
                .collect();
            (win, s)
        })
        .collect();
    let responses: Vec<Vec<f64>> = channels
        .par_iter()
        .map(|ch| couplings(lab, ch, drives))
        .collect();
    let sensors: Vec<SensorResponse> = channels
        .iter()
        .map(|ch| lab.sensor_response(&ch.name))
        .collect();
    // Knots of a moving array's couplings: knots[k][channel][drive] at t = (k − 1)·KNOT_INTERVAL.
    let knots: Option<Vec<Vec<Vec<f64>>>> = motion.map(|pose| {
        let duration = samples as f64 / fs;
        let count = (duration / KNOT_INTERVAL).ceil() as usize + 3;
        (0..count)
            .into_par_iter()
            .map(|k| {
                let p = pose((k as f64 - 1.0) * KNOT_INTERVAL);
                channels
                    .iter()
                    .map(|ch| couplings(lab, &p.apply_channel(ch), drives))
                    .collect()
            })
            .collect()
    });
    let rows: Vec<Vec<f64>> = (0..channels.len())
        .into_par_iter()
        .map(|c| {
            let mut rng = stream(seed, stream_id + c as u64);
            let mut y = noise.samples(samples, fs, &mut rng);
            let gain = channels[c].gain;
            for v in &mut y {
                *v *= gain;
            }
            for (e, (win, shared)) in waves.iter().enumerate() {
                // A lagging sensor reads each drive through its H(f): |H| sin(2πft + φ + arg H).
                let lagged: Vec<f64>;
                let wave = if sensors[c].is_instant() {
                    shared
                } else {
                    let d = &drives[e].drive;
                    let (gain, lag) = sensors[c].at(d.frequency);
                    lagged = win
                        .clone()
                        .map(|i| {
                            d.amplitude
                                * gain
                                * (TAU * (d.frequency * (i as f64 / fs)).fract() + d.phase + lag)
                                    .sin()
                        })
                        .collect();
                    &lagged
                };
                match &knots {
                    None => {
                        let k = responses[c][e];
                        for (v, s) in y[win.clone()].iter_mut().zip(wave) {
                            *v += k * s;
                        }
                    }
                    Some(knots) => {
                        for (i, s) in win.clone().zip(wave) {
                            let u = i as f64 / fs / KNOT_INTERVAL;
                            let j = u.floor() as usize; // knot j + 1 is at t = j·KNOT_INTERVAL
                            let w = catmull_rom(u - j as f64);
                            let k: f64 = (0..4).map(|m| w[m] * knots[j + m][c][e]).sum();
                            y[i] += k * s;
                        }
                    }
                }
            }
            y
        })
        .collect();
    let mut data = ndarray::Array2::<f64>::zeros((channels.len(), samples));
    for (mut row, y) in data.rows_mut().into_iter().zip(rows) {
        row.assign(&ndarray::ArrayView1::from(&y));
    }
    Ok(Synthesized {
        recording: Recording {
            sampling_frequency: fs,
            channels: channels.iter().map(|c| c.name.clone()).collect(),
            excitations: drives.iter().map(|d| d.drive.clone()).collect(),
            data,
        },
        responses,
        sensors,
    })
}

// ---------------------------------------------------------------------------- the lab's recordings

/// Which recording of the lab, for its random stream.
fn recording_stream(k: u64) -> u64 {
    STREAM_RECORDING + (k << 16)
}

/// Back-to-back windows of `window` s at `frequency`, phase 0, one per (name, amplitude, source).
fn sequential(items: Vec<(String, f64, Source)>, window: f64, frequency: f64) -> Vec<DriveSpec> {
    items
        .into_iter()
        .enumerate()
        .map(|(k, (name, amplitude, source))| DriveSpec {
            drive: Drive {
                name,
                start: k as f64 * window,
                stop: (k + 1) as f64 * window,
                frequency,
                amplitude,
                phase: 0.0,
            },
            source,
        })
        .collect()
}

fn samples_for(drives: &[DriveSpec], fs: f64) -> usize {
    let stop = drives.iter().map(|d| d.drive.stop).fold(0.0, f64::max);
    (stop * fs - 1e-6).ceil() as usize
}

impl PaperLab {
    /// The drives of the coil patterns at the OPM peak field: (name, scale A, currents per unit with
    /// the session's drift).
    fn coil_sources(
        &self,
        excitations: Option<&Excitations>,
        session: u64,
        peak: f64,
    ) -> Result<Vec<(String, f64, Source)>, Error> {
        let patterns = match excitations {
            None => self.single_patterns(),
            Some(e) => self.excitation_patterns(e)?,
        };
        let drift = self.session_drift(session);
        patterns
            .iter()
            .map(|p| {
                let (scale, realised) = self.drive(p, peak)?;
                let currents = realised.iter().zip(&drift).map(|(i, d)| i * d).collect();
                Ok((p.name.clone(), scale, Source::Currents(currents)))
            })
            .collect()
    }

    fn opm_component(&self, label: &str) -> Vec<TrueChannel> {
        self.opm
            .iter()
            .filter(|c| c.name.ends_with(label))
            .cloned()
            .collect()
    }

    /// [`Self::opm_component`] as read in `session`: each channel with its effective axis, the
    /// cross-axis projection error of that session included ([`PaperLab::opm_axis`]), as the
    /// synthetic responses have it.
    fn opm_component_in(&self, label: &str, session: u64) -> Vec<TrueChannel> {
        self.opm
            .iter()
            .enumerate()
            .filter(|(_, c)| c.name.ends_with(label))
            .map(|(k, c)| TrueChannel {
                axis: self.opm_axis(k, session),
                ..c.clone()
            })
            .collect()
    }

    /// The sequential drives of the coil patterns (single coils, or `excitations`) at the OPM peak
    /// field, back to back for `drive.window` s each at `drive.frequency`, with the coil currents of
    /// drift session `session` ([`PaperLab::session_drift`]).
    ///
    /// # Errors
    /// As [`PaperLab::opm_responses`].
    pub fn sequential_drives(
        &self,
        excitations: Option<&Excitations>,
        session: u64,
    ) -> Result<Vec<DriveSpec>, Error> {
        self.sequential_drives_at(excitations, session, self.config.opm.drive_peak)
    }

    /// [`Self::sequential_drives`] with every drive scaled to `peak` (T) over the mapped volume.
    fn sequential_drives_at(
        &self,
        excitations: Option<&Excitations>,
        session: u64,
        peak: f64,
    ) -> Result<Vec<DriveSpec>, Error> {
        let d = &self.config.drive;
        Ok(sequential(
            self.coil_sources(excitations, session, peak)?,
            d.window,
            d.frequency,
        ))
    }

    /// The fluxgate validation's sequential recordings `fluxgate_coils` and, with `excitations`,
    /// `fluxgate_excitations`: the 18 validation channels at the fluxgate's drive peak and noise
    /// density, in the sessions of [`PaperLab::fluxgate_responses`] (1 and 2).
    ///
    /// # Errors
    /// As [`PaperLab::fluxgate_responses`].
    pub fn fluxgate_recordings(
        &self,
        excitations: Option<&Excitations>,
    ) -> Result<Vec<(String, Synthesized)>, Error> {
        let fg = &self.config.fluxgate;
        self.coil_session_recordings(
            "fluxgate",
            excitations,
            1,
            (fg.drive_peak, fg.noise),
            8,
            &|_| self.fluxgate.clone(),
        )
    }

    /// `{prefix}_coils` (the working coils one at a time, session `session`) and, with
    /// `excitations`, `{prefix}_excitations` (session `session + 1`): sequential drives scaled to
    /// `peak` (T), white-noise density `density` (T/√Hz) with the `[recording]` noise, the
    /// channels as read in each session, recordings `stream` and `stream + 1` of the lab's random
    /// streams ([`recording_stream`]).
    fn coil_session_recordings(
        &self,
        prefix: &str,
        excitations: Option<&Excitations>,
        session: u64,
        (peak, density): (f64, f64),
        stream: u64,
        channels: &dyn Fn(u64) -> Vec<TrueChannel>,
    ) -> Result<Vec<(String, Synthesized)>, Error> {
        let rc = &self.config.recording;
        let fs = rc.sampling_frequency;
        let noise = rc.noise(density);
        let mut out = Vec::new();
        for (g, (exc, what)) in [(None, "coils"), (excitations, "excitations")]
            .into_iter()
            .enumerate()
        {
            if g == 1 && exc.is_none() {
                continue;
            }
            let session = session + g as u64;
            let drives = self.sequential_drives_at(exc, session, peak)?;
            let n = samples_for(&drives, fs);
            let s = synthesize(
                self,
                &channels(session),
                &drives,
                n,
                fs,
                &noise,
                None,
                self.config.seed,
                recording_stream(stream + g as u64),
            )?;
            out.push((format!("{prefix}_{what}"), s));
        }
        Ok(out)
    }

    /// The OPM channels reading one component: `label` is `bx` or `by`.
    pub fn opm_channels_reading(&self, label: &str) -> Vec<TrueChannel> {
        self.opm_component(&format!("-{label}"))
    }

    /// The paper's sequential OPM recordings (module doc): `opm_bx_coils`, `opm_by_coils` and, with
    /// `excitations`, `opm_bx_excitations`, `opm_by_excitations`; single coils and excitations in
    /// the sessions of [`PaperLab::opm_responses`].
    ///
    /// # Errors
    /// As [`PaperLab::opm_responses`].
    pub fn opm_recordings(
        &self,
        excitations: Option<&Excitations>,
    ) -> Result<Vec<(String, Synthesized)>, Error> {
        let o = &self.config.opm;
        let mut out = Vec::new();
        for (k, (label, base)) in [("bx", 3u64), ("by", 5u64)].into_iter().enumerate() {
            out.extend(self.coil_session_recordings(
                &format!("opm_{label}"),
                excitations,
                base,
                (o.drive_peak, o.noise),
                2 * k as u64,
                &|session| self.opm_component_in(&format!("-{label}"), session),
            )?);
        }
        Ok(out)
    }

    /// The phantom recordings `phantom_bx`, `phantom_by`: the dipoles driven one at a time at the drive
    /// frequency for `phantom.window` s each, amplitude 1 (the configured moment).
    pub fn phantom_recordings(&self) -> Result<Vec<(String, Synthesized)>, Error> {
        let rc = &self.config.recording;
        let fs = rc.sampling_frequency;
        let noise = rc.noise(self.config.opm.noise);
        let items: Vec<(String, f64, Source)> = self
            .phantom
            .iter()
            .map(|p| {
                (
                    p.name.clone(),
                    1.0,
                    Source::Dipole {
                        position: p.position,
                        moment: p.moment,
                    },
                )
            })
            .collect();
        let drives = sequential(
            items,
            self.config.phantom.window,
            self.config.drive.frequency,
        );
        let n = samples_for(&drives, fs);
        ["bx", "by"]
            .into_iter()
            .enumerate()
            .map(|(k, label)| {
                let channels =
                    self.opm_component_in(&format!("-{label}"), super::paper::PHANTOM_SESSION);
                let id = recording_stream(4 + k as u64);
                let s = synthesize(
                    self,
                    &channels,
                    &drives,
                    n,
                    fs,
                    &noise,
                    None,
                    self.config.seed,
                    id,
                )?;
                Ok((format!("phantom_{label}"), s))
            })
            .collect()
    }

    /// Every working coil driven at once at its own frequency
    /// ([`RecordingConfig::multiplexed_frequencies`]), phases spread by the golden angle, over
    /// `duration` s, with the coil currents of drift session `session` ([`PaperLab::session_drift`];
    /// `multiplexed` uses 7, `motion` 8).
    ///
    /// # Errors
    /// As [`PaperLab::multiplexed_recording`].
    pub fn multiplexed_drives(&self, duration: f64, session: u64) -> Result<Vec<DriveSpec>, Error> {
        let sources = self.coil_sources(None, session, self.config.opm.drive_peak)?;
        let freqs = self
            .config
            .recording
            .multiplexed_frequencies(sources.len())?;
        let golden = TAU * (1.0 - 1.0 / 1.618_033_988_749_895);
        Ok(sources
            .into_iter()
            .zip(freqs)
            .enumerate()
            .map(|(k, ((name, amplitude, source), frequency))| DriveSpec {
                drive: Drive {
                    name,
                    start: 0.0,
                    stop: duration,
                    frequency,
                    amplitude,
                    phase: (golden * k as f64) % TAU,
                },
                source,
            })
            .collect())
    }

    /// `multiplexed`: all 48 OPM channels while every coil is driven at its own frequency, for
    /// `recording.multiplex_duration` s (module doc).
    ///
    /// # Errors
    /// As [`PaperLab::opm_responses`], and [`Error::InvalidOption`] if the frequencies do not fit.
    pub fn multiplexed_recording(&self) -> Result<Synthesized, Error> {
        let drives = self.multiplexed_drives(self.config.recording.multiplex_duration, 7)?;
        self.opm_recording(&drives)
    }

    /// The OPM array's recording of `drives` (multiplexed at once), with the lab's OPM noise, at
    /// the recording's sampling frequency, long enough for every drive.
    fn opm_recording(&self, drives: &[DriveSpec]) -> Result<Synthesized, Error> {
        let rc = &self.config.recording;
        let fs = rc.sampling_frequency;
        let n = samples_for(drives, fs);
        let noise = rc.noise(self.config.opm.noise);
        synthesize(
            self,
            &self.opm,
            drives,
            n,
            fs,
            &noise,
            None,
            self.config.seed,
            recording_stream(6),
        )
    }

    /// A cHPI-style amplitude track: all 48 OPM channels for 60 s while 8 coils are driven at once
    /// at 23–89 Hz (the first 8 of the multiplexed drives, each frequency ≥ 6 Hz from the next, as
    /// 0.25 s windows need 4 Hz), the schedule cut into 0.25 s windows side by side: 8 × 240
    /// excitations named `COIL@k`, window k from k/4 s (the lock-in speed benchmark's recording).
    ///
    /// # Errors
    /// As [`PaperLab::multiplexed_recording`].
    pub fn windowed_recording(&self) -> Result<Recording, Error> {
        Ok(self.windowed()?.recording)
    }

    /// [`PaperLab::windowed_recording`] with its truth: `responses[channel][coil]` for the 8
    /// coils (each coil's every window, `COIL@k`, has its coil's response) and the channels'
    /// frequency responses.
    ///
    /// # Errors
    /// As [`PaperLab::multiplexed_recording`].
    pub fn windowed(&self) -> Result<Synthesized, Error> {
        const FREQUENCIES: [f64; 8] = [23.0, 29.0, 37.0, 43.0, 57.0, 67.0, 79.0, 89.0];
        const DURATION: f64 = 60.0;
        const WINDOW: f64 = 0.25;
        let mut drives = self.multiplexed_drives(DURATION, 7)?;
        drives.truncate(FREQUENCIES.len());
        for (d, f) in drives.iter_mut().zip(FREQUENCIES) {
            d.drive.frequency = f;
        }
        let mut syn = self.opm_recording(&drives)?;
        let windows = (DURATION / WINDOW).round() as usize;
        syn.recording.excitations = drives
            .iter()
            .flat_map(|d| {
                (0..windows).map(move |k| Drive {
                    name: format!("{}@{k}", d.drive.name),
                    start: k as f64 * WINDOW,
                    stop: (k + 1) as f64 * WINDOW,
                    ..d.drive.clone()
                })
            })
            .collect();
        Ok(syn)
    }

    /// `motion`: the multiplexed drives while the array moves along [`Trajectory::from_config`], for
    /// `recording.motion_duration` s; returns the recording and the trajectory.
    ///
    /// # Errors
    /// As [`PaperLab::multiplexed_recording`].
    pub fn motion_recording(&self) -> Result<(Synthesized, Trajectory), Error> {
        self.faulty_motion_recording(&[])
    }

    /// [`Self::motion_recording`] with `faults` ([`Fault`]; none gives the same recording), so that
    /// what a tracker makes of a fault can be compared with the truth: the trajectory, the channels
    /// and the drives that really ran.
    ///
    /// # Errors
    /// As [`PaperLab::multiplexed_recording`]; [`Error::InvalidOption`] for a fault naming a drive or
    /// channel the recording does not have.
    pub fn faulty_motion_recording(
        &self,
        faults: &[Fault],
    ) -> Result<(Synthesized, Trajectory), Error> {
        let rc = &self.config.recording;
        let fs = rc.sampling_frequency;
        let stated = self.multiplexed_drives(rc.motion_duration, 8)?;
        let n = samples_for(&stated, fs);
        let (drives, stated) = Fault::drives(faults, stated, self.opm.len())?;
        let noise = rc.noise(self.config.opm.noise);
        let trajectory = Trajectory::from_config(self);
        let pose = |t: f64| trajectory.pose(t);
        let s = synthesize(
            self,
            &self.opm,
            &drives,
            n,
            fs,
            &noise,
            Some(&pose),
            self.config.seed,
            recording_stream(7),
        )?;
        let mut s = s;
        // The split runs of a current fault are one drive each, as the sidecar states them.
        for r in &mut s.responses {
            r.truncate(stated.len());
        }
        s.recording.excitations = stated;
        for f in faults {
            f.distort(&mut s.recording);
        }
        Ok((s, trajectory))
    }
}

// ------------------------------------------------------------------------------------------ faults

/// A fault of the lab's hardware or of a sidecar, for [`PaperLab::faulty_motion_recording`]. Drives
/// and channels are indices into the recording's drives and channels.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Fault {
    /// From `from` s on, drive `drive`'s current is `factor` times what the sidecar states (0: the
    /// coil dies, 0.5: its current halves).
    Current {
        /// Drive index.
        drive: usize,
        /// Current over the stated one.
        factor: f64,
        /// Onset (s).
        from: f64,
    },
    /// The sidecar states drive `drive`'s amplitude `factor` times what ran.
    StatedAmplitude {
        /// Drive index.
        drive: usize,
        /// Stated over real amplitude.
        factor: f64,
    },
    /// The sidecar states drive `drive`'s frequency `offset` Hz off what ran.
    StatedFrequency {
        /// Drive index.
        drive: usize,
        /// Stated minus real frequency (Hz).
        offset: f64,
    },
    /// Drive `drive` stops at `at` s, and the sidecar says so.
    Stops {
        /// Drive index.
        drive: usize,
        /// Its stop (s).
        at: f64,
    },
    /// Channel `channel` saturates: its output is clipped at ±`level` times its peak |y|.
    Saturation {
        /// Channel index.
        channel: usize,
        /// Clipping level over the peak output.
        level: f64,
    },
    /// From `from` s on, channel `channel`'s output is `factor` times what it was (1e-9: its gain
    /// collapses; −1: its polarity flips).
    Gain {
        /// Channel index.
        channel: usize,
        /// Output over the true one.
        factor: f64,
        /// Onset (s).
        from: f64,
    },
}

impl Fault {
    /// The drives that run and the sidecar's drives, from the `stated` ones.
    fn drives(
        faults: &[Fault],
        stated: Vec<DriveSpec>,
        channels: usize,
    ) -> Result<(Vec<DriveSpec>, Vec<Drive>), Error> {
        let mut run = stated.clone();
        let mut sidecar: Vec<Drive> = stated.iter().map(|d| d.drive.clone()).collect();
        let missing = |what: &str, k: usize| {
            Error::InvalidOption(format!(
                "a fault names {what} {k}, which the recording lacks"
            ))
        };
        for f in faults {
            let (drive, channel) = match *f {
                Fault::Current { drive, .. }
                | Fault::StatedAmplitude { drive, .. }
                | Fault::StatedFrequency { drive, .. }
                | Fault::Stops { drive, .. } => (Some(drive), None),
                Fault::Saturation { channel, .. } | Fault::Gain { channel, .. } => {
                    (None, Some(channel))
                }
            };
            if let Some(d) = drive.filter(|&d| d >= stated.len()) {
                return Err(missing("drive", d));
            }
            if let Some(c) = channel.filter(|&c| c >= channels) {
                return Err(missing("channel", c));
            }
            match *f {
                Fault::Current {
                    drive,
                    factor,
                    from,
                } => {
                    // The drive's run splits at the onset: as stated before, scaled after.
                    let mut after = run[drive].clone();
                    run[drive].drive.stop = from;
                    after.drive.start = from;
                    after.drive.amplitude *= factor;
                    if factor != 0.0 {
                        run.push(after);
                    }
                }
                Fault::StatedAmplitude { drive, factor } => sidecar[drive].amplitude *= factor,
                Fault::StatedFrequency { drive, offset } => sidecar[drive].frequency += offset,
                Fault::Stops { drive, at } => {
                    run[drive].drive.stop = at;
                    sidecar[drive].stop = at;
                }
                Fault::Saturation { .. } | Fault::Gain { .. } => {}
            }
        }
        Ok((run, sidecar))
    }

    /// Applies a channel fault to the samples.
    fn distort(&self, rec: &mut Recording) {
        match *self {
            Fault::Saturation { channel, level } => {
                let mut row = rec.data.row_mut(channel);
                let peak = row.iter().fold(0.0f64, |m, v| m.max(v.abs()));
                row.mapv_inplace(|v| v.clamp(-level * peak, level * peak));
            }
            Fault::Gain {
                channel,
                factor,
                from,
            } => {
                let first =
                    ((from * rec.sampling_frequency).ceil().max(0.0) as usize).min(rec.n_samples());
                rec.data
                    .row_mut(channel)
                    .slice_mut(ndarray::s![first..])
                    .mapv_inplace(|v| v * factor);
            }
            _ => {}
        }
    }
}

/// Rows of `trajectory.tsv` every 1/`rate` s over `duration` s (FORMATS.md): time, translation,
/// rotation vector.
pub fn trajectory_rows(trajectory: &Trajectory, duration: f64, rate: f64) -> Vec<Vec<String>> {
    let n = (duration * rate).floor() as usize;
    (0..=n)
        .map(|k| {
            let t = k as f64 / rate;
            let p = trajectory.pose(t);
            let v = p.rotation_vector();
            std::iter::once(t)
                .chain(p.translation.iter().copied())
                .chain(v.iter().copied())
                .map(fmt_num)
                .collect()
        })
        .collect()
}

/// Rate of the rows of `trajectory.tsv` (Hz).
pub const TRAJECTORY_RATE: f64 = 100.0;

/// Stages synthesized recordings into `dir` as `NAME.npy` (float32, C order) + `NAME.json`.
///
/// # Errors
/// [`FileError`] if a file cannot be staged.
pub fn stage_synthesized(
    tx: &mut Outputs,
    dir: &Path,
    recordings: &[(String, Synthesized)],
) -> Result<(), FileError> {
    for (name, s) in recordings {
        tx.stage_recording(
            &dir.join(format!("{name}.npy")),
            &s.recording,
            NpyDtype::Float32,
            NpyOrder::C,
        )?;
    }
    Ok(())
}

/// Stages the lab's recordings into `dir` (float32 `.npy`, C order, with their `.json`): the
/// sequential OPM and phantom recordings, `multiplexed`, and with `motion` also `motion` and
/// `trajectory.tsv`. Returns the names written (without extension).
///
/// # Errors
/// As the recording functions, and [`Error::File`] if a file cannot be staged.
pub fn stage_recordings(
    tx: &mut Outputs,
    dir: &Path,
    lab: &PaperLab,
    excitations: Option<&Excitations>,
    motion: bool,
) -> Result<Vec<String>, Error> {
    let mut all = lab.fluxgate_recordings(excitations)?;
    all.extend(lab.opm_recordings(excitations)?);
    all.extend(lab.phantom_recordings()?);
    all.push(("multiplexed".into(), lab.multiplexed_recording()?));
    if motion {
        let (s, trajectory) = lab.motion_recording()?;
        let header: Vec<String> = coilcal::schema::TRAJECTORY_COLUMNS
            .map(String::from)
            .to_vec();
        let rows = trajectory_rows(&trajectory, s.recording.duration(), TRAJECTORY_RATE);
        tx.stage_table(&dir.join("trajectory.tsv"), &header, &rows)?;
        all.push(("motion".into(), s));
    }
    stage_synthesized(tx, dir, &all)?;
    let names = all.into_iter().map(|(n, _)| n).collect();
    Ok(names)
}
