//! Real-time tracking of a moving array: coils driven at once at distinct frequencies, lock-in
//! amplitudes per window, and an update of every sensor's position and vector gains per window from
//! the previous estimate (the paper's proposal, Discussion: "for real-time tracking, the sensor
//! parameters can then be updated with the first-order model ... some priors based on how fast the
//! sensor parameters are likely to change").
//!
//! ## The measurement of one window
//!
//! In window k every coil e is driven alone at its own frequency, so the lock-in gives, per channel c
//! and coil e, the response y_ce (V/A) with standard error σ_ce, and y_ce = **g**_c · B_e(r) + noise,
//! B_e the coil's model field per ampere ([`crate::calibrate`]'s sensor model, Eq. 1). A group (the
//! channels of one sensor, sharing r) has parameters θ = [r, **g**_1, …, **g**_C]. The update starts
//! from the predicted estimate θ⁻ (the previous one, or the motion prior's prediction) and gives a
//! new estimate θ̂ with covariance R:
//!
//! - **first order** ([`Update::FirstOrder`], Eqs. 5–6 about the previous position). Each coil's
//!   field is re-expanded about r⁻ to first order, B_e(r) ≈ B_e(r⁻) + J_e(r⁻)(r − r⁻), which is an
//!   l ≤ 2 field about r⁻ ([`LowOrder::coefficients_of`]). The virtual excitations of these
//!   (combinations a_k of the coils that make each of the 8 l ≤ 2 components exactly,
//!   [`first_order::Virtual`]) are shared by every channel, and Eqs. 5–6 ([`first_order::estimate_virtual`])
//!   give **g**_c from the three homogeneous ones and r − r⁻ from the five gradient ones. The error of
//!   the expansion is O(|r − r⁻|²): for a step of 0.1 mm at coil fields varying over 0.1 m, 10⁻⁶ of
//!   the step. Its covariance is propagated through the same linear maps: **g**_c = M y_c with
//!   M = H_v⁻¹ A_H (H_v the virtual homogeneous fields, A_H their weights), and
//!   r − r⁻ = N⁻¹ Σ_ck d_ck a_ck (A_k − H_kᵀ M) y_c with a_ck = G_k **g**_c the gradient rows,
//!   d_ck = 1/|a_ck|² the row scaling of Eq. 6's solve and N = Σ d_ck a_ck a_ckᵀ; so
//!   R = Σ_c J_c diag(σ_c²) J_cᵀ with J_c the rows above (the change of a_ck with **g**_c moves r by
//!   O(σ_g/g · |r − r⁻|) and is left out). The estimate is kept only where one Gauss–Newton step of
//!   Eq. 2 from it (`fit::GroupProblem::position_step`) moves the position by at most
//!   [`FIRST_ORDER_MAX_STEP`] times √tr R_r: further, it is not the window's minimum (a step beyond
//!   the expansion's reach, which ran sensors off by centimetres), and LM from θ⁻ replaces it.
//! - **Levenberg–Marquardt** ([`Update::Lm`]): a few iterations of the group's full problem Eq. 2
//!   (`fit::GroupProblem`) over this window's responses, weights 1/σ_ce, from θ⁻, and its covariance
//!   (JᵀJ)⁻¹ with known noise (`fit::GroupProblem::uncertainty`, without its chi-square inflation).
//!
//! The covariance counts the window's noise only, as the lock-in's standard errors σ_ce give it. The
//! coil models' own errors are the same in every window (the array moves slowly through a fixed,
//! slightly wrong field), so they bias the whole trace alike rather than scatter it; `calibrate`
//! reports them. (On a moving array the lock-in's σ_ce, taken from its window residual, also hold the
//! responses' unmodelled ramp across the window, so they can exceed the white noise's.)
//!
//! ## The motion prior
//!
//! With [`Prior::None`] the estimate is θ̂. Otherwise a Kalman filter runs per group on the state
//! x = [r, **g**_1, …] ([`Prior::Position`]: constant position, a random walk) or x = [r, v, **g**_1, …]
//! ([`Prior::Velocity`]: constant velocity, white acceleration), with the window's θ̂ as its
//! measurement z = H x + ν, Cov ν = R (this is exact to first order: θ̂ is the window's maximum
//! likelihood, and R its inverse information). Over a step Δt:
//!
//! ```text
//! position:  x⁻ = x,                     Q_r = q² Δt I₃
//! velocity:  r⁻ = r + Δt v,  v⁻ = v,     Q_[r,v] = q² [Δt³/3 I₃, Δt²/2 I₃; Δt²/2 I₃, Δt I₃]
//! gains:     g_c⁻ = g_c,                 Q_g = (α |g_c|)² Δt I₃
//! update:    S = H P⁻ Hᵀ + R,  K = P⁻ Hᵀ S⁻¹,  x = x⁻ + K (z − H x⁻),  P = (I − K H) P⁻
//! ```
//!
//! q is [`TrackParams::process_noise`] (m/√s for a random walk, m/s^{3/2} for white acceleration) and α
//! [`TrackParams::axis_noise`] (rad/√s: how fast an axis turns, or a gain drifts, relative to |**g**|).
//! The first window initialises the filter with x = θ̂, P = R (and, for the velocity, v = 0 with sd
//! [`INITIAL_VELOCITY_SD`]).
//!
//! ## Rigid head movement
//!
//! [`head_position`] fits one rigid motion of the whole array per window, from the sensors' initial
//! positions p_i⁰ (the calibration) to their tracked ones p_i, by Umeyama ([`crate::align`]):
//! p_i ≈ R p_i⁰ + t. It is reported the way MEG users read cHPI head-position files: the rotation R
//! (as a rotation vector and its angle) and the displacement of the array's initial centroid c⁰,
//! d = R c⁰ + t − c⁰ (so a pure rotation about the array's centre shows no translation).
//!
//! ## Status per channel
//!
//! [`Status::BadInput`] when its responses in the window are missing or not finite (then the group is
//! updated from its other channels and this channel's gain is predicted only), [`Status::Unidentifiable`]
//! when neither the first-order step nor its LM fallback can solve (the coils do not span the l ≤ 2
//! components at the sensor), [`Status::NotConverged`] when LM does not converge or gives no finite covariance,
//! [`Status::OutsideModel`] beyond [`TrackParams::max_radius`] reference radii, [`Status::PoorFit`] when
//! the group's window residual fails the chi-square test below (or, where it cannot be tested, when
//! the relative residual ‖y − ŷ‖/‖y‖ at the written estimate exceeds
//! [`TrackParams::max_rel_residual`]), a channel of it is unsteady, a coil is faulty, or the
//! channel's gain or axis left its calibration (the sections below; [`ChannelStep::flag`] says
//! which). A group that cannot be updated keeps its prediction for the next window and writes NaN
//! for this one.
//!
//! ## The residual test
//!
//! A sensor that slipped within the window, a broken or miswired coil, or coil models that do not
//! hold where the sensor is leave a residual that the window's noise cannot explain; a good sensor in
//! a noisy window leaves a large residual too, but one its standard errors σ_ce predict. So each
//! group's weighted residual ρ_ce = (y_ce − **g**_c · B_e(r))/σ_ce at the window's own estimate θ̂
//! (before the motion prior) is tested as `calibrate` tests a fit (`fit::GroupProblem::residual_test`):
//! χ² = ‖(I − H)ρ‖² (the minimum's residual to first order, so that it holds at the first-order
//! estimate as well as at LM's), against the noise's n − p degrees of freedom and the coil models'
//! error allowance, the covariance Ω_m = L Lᵀ of the residuals that the models' error estimate
//! ([`crate::model::ModelError`]) predicts, each coil driven at 1 A (u_e = Uᵀ **e**_e). With
//! M = (I − H)(I + Ω_m)(I − H), χ² has mean tr M and variance 2 tr M²; it is compared with the
//! scaled chi-square law of that mean and variance (Satterthwaite: exact when the models have no
//! error), and the group is `poor-fit` when its tail probability is below
//! [`TrackParams::false_alarm`] (so that a good sensor is flagged in that share of its windows).
//!
//! The allowance's scale is not known well: the models' error estimate holds to within a factor of
//! about 2 in RMS ([`crate::model::ModelError`]), and a lab's coil currents drift from the mapping's
//! by parts per thousand, which no model holds. In a lab whose responses are a thousand times the
//! window noise that is what χ² sees. So in each window the law is scaled by the array itself:
//! k = the median over the window's tested sensors of χ²/E(χ²), at least 1 and at most
//! [`TrackParams::max_misfit`] (calibrate's bound on the misfit), and each group is tested against
//! k·(mean, sd). A sensor that stands out from the array (one that slipped, or whose channel broke)
//! is flagged; one whose residual is what the others' is, is not; and when the whole array is
//! beyond the bound (a coil that is dead or miswired, a wrong model file) every sensor is flagged,
//! since its misfit exceeds what k can allow. With an exact model and white noise the median is
//! below 1 and k = 1: the test is the plain one.
//! Without a models' error estimate (a model file without one) the test would hold the models'
//! error against the noise alone, so the relative-residual rule is used instead.
//!
//! # Unsteady windows
//!
//! The residual test has a blind spot: the lock-in's standard errors come from each window's own
//! residual, so a response that *jumps* within the window (a sensor that slips, a channel that
//! glitches) raises σ_ce with it, and the residual is what the inflated σ_ce predict. A slip of 5 mm
//! in the middle of a window gave an `ok` estimate between the two places with a 30 µm sd. What
//! gives it away is the noise level itself: in windows of one length, a channel's standard errors
//! are its noise density times a factor of the design, so they stay put from window to window
//! (within a few per cent for ~10³ samples) unless the data stop being stationary. So each channel
//! keeps a baseline level b_i, the geometric running mean (weight 1/8) of its window level
//! l_i = median_e σ_ie over the windows it was steady in, and a window whose l_i > ρ b_i
//! ([`TrackParams::max_noise_ratio`], default 2) makes the channel's whole group `poor-fit`. After
//! [`UNSTEADY_RESET`] unsteady windows in a row the new level is taken as the baseline (the noise
//! has changed for good, not for the windows holding one event). This assumes windows of one
//! length, as [`Session`] makes them; set ρ to infinity for anything else.
//!
//! # Faults of the coils
//!
//! The allowance scaled by the array is blind to a fault that every sensor shares: a coil that
//! dies, whose current halves, or whose amplitude or frequency the recording states wrongly raises
//! every sensor's misfit alike, so k rises with it (sensors were left `ok` 60–90 mm off). A coil,
//! though, is one column of every sensor's responses. So each window leaves every coil e out of
//! each tested group in turn (`fit::GroupProblem::residual_test_and_deletions`): the drop d_ge of the
//! group's χ² over its expectation under the noise and the models' error, and the coil's scale
//! s_ge, its responses over what the other coils predict. Per coil, Q_e = median_g d_ge/E(d_ge)
//! and s_e = median_g s_ge; coil e is faulty in the window when Q_e exceeds
//! [`TrackParams::max_coil_misfit`] times max(1, median_e Q_e) (it stands out from the other coils
//! on most sensors, not on one) *and* |s_e − 1| exceeds [`TrackParams::coil_scale_tolerance`]
//! (1 %: the currents of a lab's coils drift from the mapping's by parts per thousand, which the
//! significance alone would flag where responses are far above the noise; a coil 2 % off moves
//! the sensors by about 0.7 mm, 5 % by 1.5–2 mm). A coil more than [`GROSS_COIL_SCALE`] (5 %)
//! off is faulty once it stands out by a third of that ([`DRIVE_SCALE_MISFIT`]) where no coil
//! passed the rule above (beside a named fault the other coils' scales carry its error): a gross fault
//! raises the other coils' misfit with its own (their predictions of it leave it out, and its
//! error is in theirs), so that its own Q_e over the coils' median can fall below the limit where
//! it is largest (a sidecar frequency 0.3 Hz off: a coil 10 % off in the windows where its phase
//! comes round, with Q_e 9 times the median, left every sensor `ok` 2.5 mm off); on clean and
//! channel-fault recordings no coil was 3 % off. Every sensor is then `poor-fit`
//! ([`Flag::Coil`]) and the step lists the coil ([`Step::coil_faults`]). A window that holds the
//! onset of a fault sees the step leak into the neighbouring drive frequencies, so a neighbour
//! may be named there too.
//!
//! # Drive scales
//!
//! A drive's realised amplitude can differ from the one its recording states by per cent, for
//! the whole recording: a DAC's quantization of a small current (a few LSB: 3–7 % on the
//! `paper-realistic` lab), a driver's gain. To the test above that coil is faulty in every window,
//! and nothing is tracked. So the first window measures it: every group updated from its start,
//! each coil left out in turn, s_e the coil's median scale; a coil that stands out by a third of
//! the faults' misfit ([`DRIVE_SCALE_MISFIT`]: one drive's error raises the others' misfit, and
//! hides a smaller one) and whose s_e departs from 1 by more than
//! [`TrackParams::coil_scale_tolerance`] and at most [`TrackParams::max_drive_scale`] (20 %: a
//! sidecar 2× off, a dead coil, stays a fault) has its responses divided by s_e in every window (the window is
//! tried again with the scales applied, since a scaled coil also misleads the others' prediction).
//! When a coil of the first window is beyond the bound, nothing is scaled: that coil misleads the
//! others' scales, and its neighbours in frequency leak. [`Warning::DriveScales`] names the scaled
//! drives. The scales are held from then on, so a coil that changes later is a fault as before.
//! A sensor that lags its drives cuts its in-phase responses by cos ψ/√(1 + (f/f_c)²) at each
//! drive's frequency, which would pass for the drives' scales (tracked `ok` 4 mm off): so nothing
//! is scaled when a drive's responses, read through the channels' frequency responses where
//! given, keep a common phase beyond [`DRIVE_SCALE_MAX_PHASE`] (1°) in the first window.
//!
//! # Faults of the channels
//!
//! A channel's gain and axis change slowly: the head turns the axis by degrees, drifts change the
//! gain by per cent. A channel whose written vector gain is more than
//! [`TrackParams::max_gain_change`] times (or less than its inverse) its calibrated size, or
//! whose axis turned by more than [`TrackParams::max_axis_turn`] from its calibrated one (a
//! polarity flip turns it by 180°), is `poor-fit` ([`Flag::Gain`], [`Flag::Axis`]); its group's
//! position stands, since a gain is free in each window. A [`Session`] also looks at the samples:
//! a channel whose window holds its extreme value in at least [`SATURATED_SHARE`] of its samples
//! (a clipped signal; a continuous one reaches its maximum once) has its responses left out
//! (`bad-input`, [`Flag::Saturated`]).
//!
//! # Warnings
//!
//! [`Session::warnings`] says what the statuses cannot: a drive that starts late or stops early,
//! so that only the time every drive is on is tracked ([`Warning::Shortened`]), and each faulty
//! coil and channel with the span of windows it was faulty in. Their text names no option of any
//! front end.

use nalgebra::{DMatrix, DVector, UnitQuaternion};
use ndarray::ArrayView2;
use rayon::prelude::*;

use crate::align::{self, Similarity};
use crate::calibrate::first_order::{self, FirstOrderParams, LowOrder, Virtual};
use crate::calibrate::fit::{self, GroupProblem, Observation};
use crate::calibrate::Status;
use crate::damped::LmParams;
use crate::lockin::{self, LockinOptions};
use crate::model::Model;
use crate::types::{Drive, FirstOrderResponse};
use crate::{Error, Mat3, Result, Vec3};

/// Standard deviation (m/s) of the velocity when a [`Prior::Velocity`] filter starts: head movements
/// are at most a few cm/s.
pub const INITIAL_VELOCITY_SD: f64 = 0.05;

/// How each window updates the estimate.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Update {
    /// Eqs. 5–6 with the models re-expanded to first order about the previous position.
    FirstOrder,
    /// A few Levenberg–Marquardt iterations of Eq. 2 with the full models.
    Lm,
}

/// The motion prior.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Prior {
    /// Every window on its own.
    None,
    /// Constant position (random walk), Kalman-filtered.
    Position,
    /// Constant velocity (white acceleration), Kalman-filtered.
    Velocity,
}

/// Options of [`Tracker`].
#[derive(Clone, Debug)]
pub struct TrackParams {
    /// The update step.
    pub update: Update,
    /// The motion prior.
    pub prior: Prior,
    /// q: m/√s ([`Prior::Position`]) or m/s^{3/2} ([`Prior::Velocity`]).
    pub process_noise: f64,
    /// α: rad/√s, the random walk of every vector gain relative to its size.
    pub axis_noise: f64,
    /// LM options (patience: evaluations per parameter).
    pub lm: LmParams,
    /// First-order classification thresholds (the virtual excitations are pure, so these matter
    /// only for degenerate coil sets).
    pub first_order: FirstOrderParams,
    /// Positions further than this many reference radii from the model origin are `outside-model`.
    pub max_radius: f64,
    /// False-alarm probability of the residual test: a group whose window residual is less likely
    /// than this under the lock-in's noise and the models' error is `poor-fit` (module doc).
    pub false_alarm: f64,
    /// The largest scale of the models' error allowance that the array can set (module doc): a
    /// window whose sensors' median misfit exceeds it (a dead coil, a wrong model) flags them all.
    /// Calibrate's `max_misfit`.
    pub max_misfit: f64,
    /// Where the residual cannot be tested (a model without an error estimate, or no degree of
    /// freedom), channels whose relative residual exceeds this are `poor-fit`.
    pub max_rel_residual: f64,
    /// ρ: a channel whose window noise level exceeds ρ times its baseline makes its group
    /// `poor-fit` (module doc, "Unsteady windows"); infinity turns the check off.
    pub max_noise_ratio: f64,
    /// T: a coil whose median misfit over the sensors exceeds T times the coils' median is faulty
    /// in that window, and every sensor `poor-fit` (module doc, "Faults of the coils").
    pub max_coil_misfit: f64,
    /// A coil is faulty only where its responses are also more than this share off what the other
    /// coils predict (|s − 1|, module doc): coil currents drift from the mapping's by parts per
    /// thousand, which a significance test alone would flag in a lab whose responses are far above
    /// the noise.
    pub coil_scale_tolerance: f64,
    /// κ: a channel whose tracked gain is more than κ times, or less than 1/κ times, its
    /// calibrated one is `poor-fit` (module doc, "Faults of the channels").
    pub max_gain_change: f64,
    /// The largest angle (rad) a channel's tracked axis may turn from its calibrated one before it
    /// is `poor-fit`: far more than a head turns in a helmet, and less than a flipped polarity.
    pub max_axis_turn: f64,
    /// The largest |s − 1| of a drive's realised amplitude against the recording's stated one that
    /// the first window's estimate takes as the drive's own (module doc, "Drive scales"); a drive
    /// further off stays a faulty coil. 0: no estimate.
    pub max_drive_scale: f64,
}

/// The largest Gauss–Newton step from a first-order estimate, in units of its position's total sd
/// √tr R_r, that keeps it (module doc): Eqs. 5–6 weigh the responses otherwise than the window's
/// least squares, so their estimate lies about one sd from its minimum.
pub const FIRST_ORDER_MAX_STEP: f64 = 3.0;

/// The most times the first window is tried again with the drive scales found so far (module doc,
/// "Drive scales").
pub const DRIVE_SCALE_PASSES: usize = 3;

/// Over how many times less the coils' median misfit a coil is measured for its drive scale than
/// it is flagged faulty for (module doc, "Drive scales"): a drive's error hides another's.
pub const DRIVE_SCALE_MISFIT: f64 = 3.0;

/// A coil whose responses are more than this share off what the other coils predict (|s_e − 1|)
/// is faulty once its misfit exceeds a [`DRIVE_SCALE_MISFIT`]th of
/// [`TrackParams::max_coil_misfit`] (module doc, "Faults of the coils"): it moves the sensors by
/// 1.5–2 mm, beyond any calibration, and its own error raises the other coils' misfit.
pub const GROSS_COIL_SCALE: f64 = 0.05;

/// The largest common phase (rad) of a drive's responses over the channels, in the first window,
/// at which its drive scale is measured (module doc, "Drive scales"): a lagging sensor's in-phase
/// response is cut by cos ψ / √(1 + (f/f_c)²) at each drive's frequency, which would pass for the
/// drives' scales.
pub const DRIVE_SCALE_MAX_PHASE: f64 = 1.0 * std::f64::consts::PI / 180.0;

/// Unsteady windows in a row after which a channel's new noise level becomes its baseline.
pub const UNSTEADY_RESET: usize = 30;

impl Default for TrackParams {
    fn default() -> Self {
        TrackParams {
            update: Update::Lm,
            prior: Prior::None,
            process_noise: 1e-3,
            axis_noise: 1e-2,
            lm: LmParams {
                tolerance: 1e-8,
                patience: 5,
            },
            first_order: FirstOrderParams::default(),
            max_radius: 1.25,
            false_alarm: 1e-3,
            max_misfit: 100.0,
            max_rel_residual: 0.2,
            max_noise_ratio: 2.0,
            max_coil_misfit: 10.0,
            coil_scale_tolerance: 0.01,
            max_gain_change: 2.0,
            max_axis_turn: 45f64.to_radians(),
            max_drive_scale: 0.2,
        }
    }
}

/// Where a channel starts: its calibration.
#[derive(Clone, Debug)]
pub struct StartChannel {
    /// Channel name.
    pub name: String,
    /// Sensor name: channels of one sensor share a position.
    pub sensor: String,
    /// Position (m).
    pub position: Vec3,
    /// Vector gain g·n (V/T).
    pub gain_vector: Vec3,
}

/// One window's lock-in responses: `values[(channel, coil)]` (V/A, the in-phase amplitude over the
/// drive amplitude) and their standard errors `sd` (V/A), channels in the tracker's order and coils in
/// the model's. A missing response is NaN.
#[derive(Clone, Debug)]
pub struct Amplitudes {
    /// Responses (V/A).
    pub values: DMatrix<f64>,
    /// One-sigma standard errors (V/A), > 0.
    pub sd: DMatrix<f64>,
}

/// One channel after one window.
#[derive(Clone, Debug)]
pub struct ChannelStep {
    /// Position (m; NaN when the group could not be updated).
    pub position: Vec3,
    /// Vector gain (V/T).
    pub gain_vector: Vec3,
    /// One-sigma position uncertainty (m, RMS over axes) of the written estimate.
    pub sd_pos: f64,
    /// ‖y − ŷ‖ / ‖y‖ of this window's responses at the written estimate.
    pub rel_residual: f64,
    /// The group's window residual χ² over what the lock-in's noise and the models' error predict
    /// ([`fit::ResidualTest::misfit`]; NaN where it cannot be tested).
    pub misfit: f64,
    /// Its tail probability under that prediction ([`fit::ResidualTest::p_value`]; NaN where it
    /// cannot be tested).
    pub p_value: f64,
    /// The channel's window noise level over its baseline (module doc, "Unsteady windows"; NaN
    /// where it has no finite standard errors).
    pub noise_ratio: f64,
    /// Outcome.
    pub status: Status,
    /// Why the status is not `ok`, where a check of this module decided it.
    pub flag: Option<Flag>,
}

/// Which check made a channel's window not `ok` (the `reason` column of track.tsv).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Flag {
    /// The group's residual test failed (module doc, "The residual test").
    Residual,
    /// A channel of the group was not steady in the window (module doc, "Unsteady windows").
    Unsteady,
    /// Coil `k` (the model's order) is faulty in the window (module doc, "Faults of the coils").
    Coil(usize),
    /// The channel's tracked gain is far from its calibrated one.
    Gain,
    /// The channel's tracked axis turned too far from its calibrated one.
    Axis,
    /// The channel's samples sit at their extremes: it saturated ([`Session`]).
    Saturated,
}

impl Flag {
    /// The word written in track.tsv's `reason` column; `coils` the model's coil names.
    pub fn describe(&self, coils: &[String]) -> String {
        match self {
            Flag::Residual => "residual".into(),
            Flag::Unsteady => "unsteady".into(),
            Flag::Coil(k) => format!("coil:{}", coils.get(*k).map_or("?", String::as_str)),
            Flag::Gain => "gain".into(),
            Flag::Axis => "axis".into(),
            Flag::Saturated => "saturated".into(),
        }
    }
}

/// A coil found faulty in one window (module doc, "Faults of the coils").
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CoilFault {
    /// The coil (the model's order).
    pub coil: usize,
    /// Its median misfit over the sensors, over the coils' median (above
    /// [`TrackParams::max_coil_misfit`]).
    pub misfit: f64,
    /// The median over the sensors of its responses over what the other coils predict (1 for a
    /// coil that runs as the recording states, 0 for a dead one).
    pub scale: f64,
}

/// The result of one window.
#[derive(Clone, Debug)]
pub struct Step {
    /// Time of the window (s, its centre).
    pub time: f64,
    /// The scale k of the models' error allowance in this window's residual tests (module doc; 1
    /// when there is no test).
    pub allowance_scale: f64,
    /// The coils found faulty in this window.
    pub coil_faults: Vec<CoilFault>,
    /// One per channel, in the tracker's order.
    pub channels: Vec<ChannelStep>,
}

/// The rigid movement of the whole array since the calibration ([`head_position`]).
#[derive(Clone, Debug)]
pub struct HeadPosition {
    /// The fitted p ↦ R p + t from the initial to the current sensor positions.
    pub transform: Similarity,
    /// Displacement of the initial centroid, R c⁰ + t − c⁰ (m).
    pub translation: Vec3,
    /// Rotation vector of R: axis × angle (rad).
    pub rotation: Vec3,
    /// The rotation as MNE's head-position quaternion (q1, q2, q3; q0 = √(1 − |q|²) ≥ 0).
    pub quaternion: Vec3,
    /// RMS distance of the sensors from the rigid fit (m).
    pub rms: f64,
    /// Number of sensors fitted.
    pub sensors: usize,
}

#[derive(Clone)]
struct Group {
    /// Channel indices.
    members: Vec<usize>,
    /// Sensor name.
    sensor: String,
    /// State [r, (v), g_1, …].
    x: DVector<f64>,
    /// Its covariance; `None` before the first measurement.
    p: Option<DMatrix<f64>>,
    /// Position at the start (the calibration).
    initial: Vec3,
    /// Whether the last window updated it with every channel `ok`.
    ok: bool,
}

/// Tracks every sensor group of an array from window to window (see the module doc).
pub struct Tracker<'m> {
    model: &'m Model,
    low: LowOrder,
    params: TrackParams,
    channels: Vec<StartChannel>,
    groups: Vec<Group>,
    /// Coil coefficients as the rows of an excitation table (coils × K), built once.
    table: fit::Table,
    /// Per pair of coils at 1 A, the product u_e · u_e' of their shares u_e = Uᵀ i_e of the
    /// models' error ([`fit::ModelErrorFactor`], `fit::share_products`), when the model has an
    /// error estimate.
    error_products: Option<DMatrix<f64>>,
    last_time: Option<f64>,
    /// Per channel, its noise baseline and how many unsteady windows in a row it has had.
    noise: Vec<(Option<f64>, usize)>,
    /// Per coil, its drive's realised amplitude over the stated one (module doc, "Drive scales"),
    /// from the first window; `None` before it.
    drive_scales: Option<Vec<f64>>,
}

/// Fields B_e(r) and, with `jacobians`, Jacobians J_e(r) of every coil at r (none without).
fn coil_fields(model: &Model, r: &Vec3, jacobians: bool) -> (Vec<Vec3>, Vec<Mat3>) {
    let basis = model.basis();
    let n = basis.len();
    let (mut w, mut j) = (vec![Vec3::zeros(); n], vec![Mat3::zeros(); n]);
    basis.fields_and_jacobians(&(r - model.origin), &mut w, &mut j);
    let coef = &model.coefficients;
    let (fields, mut jac): (Vec<Vec3>, Vec<Mat3>) = (0..coef.ncols())
        .map(|e| {
            let col = coef.column(e);
            let mut b = Vec3::zeros();
            let mut jac = Mat3::zeros();
            for k in 0..n {
                b += w[k] * col[k];
            }
            if jacobians {
                for k in 0..n {
                    jac += j[k] * col[k];
                }
            }
            (b, jac)
        })
        .unzip();
    if !jacobians {
        jac.clear();
    }
    (fields, jac)
}

/// The options and start that [`Tracker::new`] refuses: a process or axis noise not finite and
/// ≥ 0, an allowance scale below 1, a false-alarm probability outside (0, 1), a model of lmax 1,
/// no channels.
fn check_track_params(model: &Model, start: &[StartChannel], params: &TrackParams) -> Result<()> {
    for (what, v) in [
        ("process noise", params.process_noise),
        ("axis noise", params.axis_noise),
    ] {
        if !(v.is_finite() && v >= 0.0) {
            return Err(Error::InvalidOption(format!(
                "{what} {v}; expected a finite value >= 0"
            )));
        }
    }
    if params.max_misfit.is_nan() || params.max_misfit < 1.0 {
        return Err(Error::InvalidOption(format!(
            "largest allowance scale {}; expected a value >= 1, such as 100",
            params.max_misfit
        )));
    }
    if !(params.false_alarm > 0.0 && params.false_alarm < 1.0) {
        return Err(Error::InvalidOption(format!(
            "false-alarm probability {}; expected a value in (0, 1), such as 0.001",
            params.false_alarm
        )));
    }
    if !(params.max_drive_scale >= 0.0 && params.max_drive_scale < 1.0) {
        return Err(Error::InvalidOption(format!(
            "largest drive scale error {}; expected a share in [0, 1), such as 0.05 (0: no estimate)",
            params.max_drive_scale
        )));
    }
    if model.lmax() < 2 {
        return Err(Error::Inconsistent(
            "the coil models have lmax 1 (homogeneous fields only): tracking a position needs lmax >= 2"
                .into(),
        ));
    }
    if start.is_empty() {
        return Err(Error::NotEnoughData("no channels to track".into()));
    }
    Ok(())
}

/// The sensor groups of `start` in order of first appearance, each at the mean start position of
/// its channels with their start gains (and, with the velocity prior, zero velocity); an error
/// for a channel named twice or without a finite start.
fn start_groups(start: &[StartChannel], prior: Prior) -> Result<Vec<Group>> {
    let mut seen = std::collections::HashSet::new();
    let mut groups: Vec<Group> = Vec::new();
    let offset = if prior == Prior::Velocity { 6 } else { 3 };
    for (i, c) in start.iter().enumerate() {
        if !seen.insert(c.name.as_str()) {
            return Err(Error::Inconsistent(format!(
                "channel `{}` appears twice in the start geometry",
                c.name
            )));
        }
        if !c
            .position
            .iter()
            .chain(c.gain_vector.iter())
            .all(|v| v.is_finite())
            || c.gain_vector.norm() == 0.0
        {
            return Err(Error::Inconsistent(format!(
                "channel `{}` has no finite start position and gain; track only calibrated channels",
                c.name
            )));
        }
        match groups.iter_mut().find(|g| g.sensor == c.sensor) {
            Some(g) => g.members.push(i),
            None => groups.push(Group {
                members: vec![i],
                sensor: c.sensor.clone(),
                x: DVector::zeros(0),
                p: None,
                initial: c.position,
                ok: true,
            }),
        }
    }
    for g in &mut groups {
        let mut x = DVector::zeros(offset + 3 * g.members.len());
        let pos: Vec3 =
            g.members.iter().map(|&i| start[i].position).sum::<Vec3>() / g.members.len() as f64;
        g.initial = pos;
        x.fixed_rows_mut::<3>(0).copy_from(&pos);
        for (c, &i) in g.members.iter().enumerate() {
            x.fixed_rows_mut::<3>(offset + 3 * c)
                .copy_from(&start[i].gain_vector);
        }
        g.x = x;
    }
    Ok(groups)
}

/// The coil coefficients as the rows of an excitation table (coils × K), and with the
/// model's error estimate the products u_e · u_e' of the coils' shares u_e = Uᵀ i_e of it at 1 A
/// ([`fit::ModelErrorFactor`]).
fn coefficient_rows(model: &Model) -> (fit::Table, Option<DMatrix<f64>>) {
    let (k, e) = model.coefficients.shape();
    let rows: Vec<f64> = (0..e)
        .flat_map(|e| (0..k).map(move |k| (e, k)))
        .map(|(e, k)| model.coefficients[(k, e)])
        .collect();
    let table = fit::Table::new(&rows, k);
    let error_products = model.error.as_ref().map(|err| {
        let factor = fit::ModelErrorFactor::new(err);
        let rows: Vec<Vec<f64>> = (0..e)
            .map(|c| {
                let mut i = vec![0.0; e];
                i[c] = 1.0;
                factor.project(&i)
            })
            .collect();
        let rows: Vec<&[f64]> = rows.iter().map(Vec::as_slice).collect();
        fit::share_products(&rows)
    });
    (table, error_products)
}

impl<'m> Tracker<'m> {
    /// A tracker starting from `start` (grouped by sensor, in order of first appearance).
    ///
    /// # Errors
    /// [`Error::InvalidOption`] for a non-finite or negative process noise; [`Error::Inconsistent`] for
    /// a start that is not finite, duplicate channel names, or a model with lmax < 2 (position is not
    /// identifiable from homogeneous fields).
    pub fn new(model: &'m Model, start: &[StartChannel], params: TrackParams) -> Result<Self> {
        check_track_params(model, start, &params)?;
        let groups = start_groups(start, params.prior)?;
        let (table, error_products) = coefficient_rows(model);
        let tracker = Tracker {
            model,
            low: LowOrder::new(model.reference_radius),
            params,
            error_products,
            channels: start.to_vec(),
            groups,
            table,
            last_time: None,
            noise: vec![(None, 0); start.len()],
            drive_scales: None,
        };
        if !tracker.groups.iter().any(|g| tracker.identifiable(g)) {
            return Err(Error::Unidentifiable(format!(
                "the {} coil(s) of the model ({}) cannot determine any sensor's position and gains at \
                 its calibrated place: a sensor of C channels has 3 + 3C unknowns, which coils whose \
                 fields and gradients span them at the sensor determine (at least 8 coils for the \
                 first-order update); drive more coils at once, each at its own frequency",
                model.coils.len(),
                model.coils.join(", ")
            )));
        }
        Ok(tracker)
    }

    /// Whether the coils determine a group's parameters at its start: the rank of Eq. 2's Jacobian.
    fn identifiable(&self, g: &Group) -> bool {
        let ne = self.model.coils.len();
        let obs: Vec<Observation> = (0..g.members.len())
            .flat_map(|channel| {
                (0..ne).map(move |excitation| Observation {
                    channel,
                    excitation,
                    y: 0.0,
                    weight: 1.0,
                })
            })
            .collect();
        let gains: Vec<Vec3> = g
            .members
            .iter()
            .map(|&i| self.channels[i].gain_vector)
            .collect();
        let problem = GroupProblem::with_table(self.model, &self.table, &obs, g.initial, &gains);
        let (rank, p) = problem.rank();
        rank == p
    }

    /// The channels, in the order of [`Amplitudes`] rows and [`Step::channels`].
    pub fn channels(&self) -> &[StartChannel] {
        &self.channels
    }

    /// The initial and current position of every sensor whose channels were all `ok` in the last
    /// window (the sensors [`head_position`] should fit).
    pub fn sensor_positions(&self) -> (Vec<Vec3>, Vec<Vec3>) {
        self.groups
            .iter()
            .filter(|g| g.ok)
            .map(|g| (g.initial, Vec3::new(g.x[0], g.x[1], g.x[2])))
            .unzip()
    }

    /// Each channel's window noise level l_i = median_e σ_ie over its baseline, and the baselines
    /// moved on (module doc, "Unsteady windows"); NaN where the window has no finite σ.
    fn noise_ratios(&mut self, amp: &Amplitudes) -> Vec<f64> {
        let rho = self.params.max_noise_ratio;
        (0..self.channels.len())
            .map(|i| {
                let mut sd: Vec<f64> = (0..amp.sd.ncols())
                    .map(|e| amp.sd[(i, e)])
                    .filter(|s| s.is_finite() && *s > 0.0)
                    .collect();
                if sd.is_empty() {
                    return f64::NAN;
                }
                sd.sort_by(f64::total_cmp);
                let level = sd[sd.len() / 2];
                let (base, over) = &mut self.noise[i];
                let ratio = base.map_or(1.0, |b| level / b);
                if ratio > rho {
                    *over += 1;
                    if *over >= UNSTEADY_RESET {
                        *base = Some(level);
                        *over = 0;
                    }
                } else {
                    *over = 0;
                    *base =
                        Some(base.map_or(level, |b| (0.875 * b.ln() + 0.125 * level.ln()).exp()));
                }
                ratio
            })
            .collect()
    }

    /// Updates every group with the responses of the window centred at `time` (s; increasing).
    ///
    /// # Errors
    /// [`Error::Inconsistent`] for amplitudes of the wrong shape or a time not after the last one.
    pub fn update(&mut self, time: f64, amp: &Amplitudes) -> Result<Step> {
        let shape = (self.channels.len(), self.model.coils.len());
        if amp.values.shape() != shape || amp.sd.shape() != shape {
            return Err(Error::Inconsistent(format!(
                "amplitudes of shape {:?} (sd {:?}); expected {shape:?} (channels × coils)",
                amp.values.shape(),
                amp.sd.shape()
            )));
        }
        let dt = match self.last_time {
            Some(t) if time.partial_cmp(&t) != Some(std::cmp::Ordering::Greater) => {
                return Err(Error::Inconsistent(format!(
                    "window time {time} s is not after the previous one ({t} s)"
                )))
            }
            Some(t) => time - t,
            None => 0.0,
        };
        self.last_time = Some(time);
        // Field by field, so that the groups can be updated in place.
        let ctx = Ctx {
            model: self.model,
            low: &self.low,
            params: &self.params,
            table: &self.table,
            error: self.model.error.as_ref().zip(self.error_products.as_ref()),
        };
        if self.drive_scales.is_none() {
            self.drive_scales = Some(ctx.drive_scales(&self.groups, amp));
        }
        let scaled = self
            .drive_scales
            .as_deref()
            .filter(|s| s.iter().any(|&v| v != 1.0))
            .map(|s| scaled_amplitudes(amp, s));
        let amp = scaled.as_ref().unwrap_or(amp);
        let results: Vec<GroupUpdate> = self
            .groups
            .par_iter_mut()
            .map(|g| ctx.update_group(g, dt, amp))
            .collect();
        // The allowance's scale from the array: the median misfit of the tested groups.
        let scale = median(results.iter().filter_map(|r| r.test.map(|t| t.misfit())))
            .unwrap_or(1.0)
            .clamp(1.0, self.params.max_misfit.max(1.0));
        let coil_faults = self.coil_faults(&results);
        let ratios = self.noise_ratios(amp);
        let mut channels = vec![None; self.channels.len()];
        for (g, r) in self.groups.iter_mut().zip(results) {
            let p = r.test.map_or(f64::NAN, |t| t.p_value_scaled(scale));
            let unsteady = r
                .steps
                .iter()
                .any(|(i, _)| ratios[*i] > self.params.max_noise_ratio);
            for (i, mut s) in r.steps {
                s.noise_ratio = ratios[i];
                if r.test.is_some() {
                    s.p_value = p;
                }
                // The cause where it is known: a faulty coil before the residual it leaves.
                let flag = if s.status != Status::Ok {
                    None
                } else if let Some(f) = coil_faults.first() {
                    Some(Flag::Coil(f.coil))
                } else if r.test.is_some() && (p.is_nan() || p < self.params.false_alarm) {
                    Some(Flag::Residual)
                } else if unsteady {
                    Some(Flag::Unsteady)
                } else {
                    channel_flag(&self.params, &self.channels[i], &s.gain_vector)
                };
                if flag.is_some() {
                    s.status = Status::PoorFit;
                    s.flag = flag;
                }
                g.ok &= s.status == Status::Ok;
                channels[i] = Some(s);
            }
        }
        Ok(Step {
            time,
            allowance_scale: scale,
            coil_faults,
            channels: channels
                .into_iter()
                .map(|c| c.expect("every channel belongs to a group"))
                .collect(),
        })
    }

    /// Per coil, its drive's realised amplitude over the recording's stated one, as the first
    /// window estimated it (module doc, "Drive scales"); `None` before the first window.
    pub fn drive_scales(&self) -> Option<&[f64]> {
        self.drive_scales.as_deref()
    }

    /// Takes every drive at its stated amplitude: no drive scale is estimated (before the first
    /// window; afterwards the scales stay as they are).
    pub fn hold_drive_scales(&mut self) {
        if self.drive_scales.is_none() {
            self.drive_scales = Some(vec![1.0; self.model.coils.len()]);
        }
    }

    /// The coils whose window residuals stand out from the other coils' on the array's sensors
    /// (module doc, "Faults of the coils"), most misfitting first.
    fn coil_faults(&self, results: &[GroupUpdate]) -> Vec<CoilFault> {
        coil_faults(
            &self.params,
            self.params.max_coil_misfit,
            self.model.coils.len(),
            results,
        )
    }
}

/// The coils of `results` that the rule of the module doc ("Faults of the coils") finds faulty,
/// most misfitting first.
fn coil_faults(
    params: &TrackParams,
    misfit_limit: f64,
    coils: usize,
    results: &[GroupUpdate],
) -> Vec<CoilFault> {
    let per_coil = per_coil(coils, results);
    let typical = median(per_coil.iter().map(|c| c.0)).unwrap_or(1.0).max(1.0);
    let all: Vec<CoilFault> = per_coil
        .iter()
        .enumerate()
        .map(|(coil, &(m, scale))| CoilFault {
            coil,
            misfit: m / typical,
            scale,
        })
        .collect();
    let off = |f: &CoilFault| (f.scale - 1.0).abs();
    let mut faults: Vec<CoilFault> = all
        .iter()
        .filter(|f| {
            f.misfit > misfit_limit && (f.scale.is_nan() || off(f) > params.coil_scale_tolerance)
        })
        .copied()
        .collect();
    // A gross fault whose error, spread into the other coils' misfit, hid it from the rule
    // above (only where that found none: beside a named fault the others' scales carry its error).
    if faults.is_empty() {
        faults = all
            .into_iter()
            .filter(|f| f.misfit > misfit_limit / DRIVE_SCALE_MISFIT && off(f) > GROSS_COIL_SCALE)
            .collect();
    }
    faults.sort_by(|a, b| b.misfit.total_cmp(&a.misfit));
    faults
}

/// Per coil, the median over the groups left without it of (its misfit, its scale) ([`fit::Deletion`]).
fn per_coil(coils: usize, results: &[GroupUpdate]) -> Vec<(f64, f64)> {
    let deletions: Vec<&Vec<fit::Deletion>> = results
        .iter()
        .filter_map(|r| r.deletions.as_ref())
        .collect();
    let mut buf = Vec::with_capacity(deletions.len());
    (0..coils)
        .map(|e| {
            let misfit = median_in(&mut buf, deletions.iter().map(|d| d[e].chi2 / d[e].mean));
            let scale = median_in(&mut buf, deletions.iter().map(|d| d[e].scale));
            (misfit.unwrap_or(f64::NAN), scale.unwrap_or(f64::NAN))
        })
        .collect()
}

/// `amp` with each coil's column divided by its drive scale (values and sd).
fn scaled_amplitudes(amp: &Amplitudes, scales: &[f64]) -> Amplitudes {
    let mut out = amp.clone();
    for (e, &s) in scales.iter().enumerate().filter(|(_, s)| **s != 1.0) {
        out.values.column_mut(e).unscale_mut(s);
        out.sd.column_mut(e).unscale_mut(s);
    }
    out
}

/// The median of the finite values, `None` when there are none.
fn median(values: impl Iterator<Item = f64>) -> Option<f64> {
    median_in(&mut Vec::new(), values)
}

/// [`median`] sorting in `buf` (emptied first): one buffer for many medians.
fn median_in(buf: &mut Vec<f64>, values: impl Iterator<Item = f64>) -> Option<f64> {
    buf.clear();
    buf.extend(values.filter(|x| x.is_finite()));
    let v = buf;
    v.sort_by(f64::total_cmp);
    let n = v.len();
    match n {
        0 => None,
        _ if n % 2 == 1 => Some(v[n / 2]),
        _ => Some(0.5 * (v[n / 2 - 1] + v[n / 2])),
    }
}

/// Whether a channel's tracked vector gain `gain` departs from its calibration `start` (module
/// doc, "Faults of the channels"): its size by more than [`TrackParams::max_gain_change`], its axis
/// by more than [`TrackParams::max_axis_turn`].
fn channel_flag(params: &TrackParams, start: &StartChannel, gain: &Vec3) -> Option<Flag> {
    let g0 = &start.gain_vector;
    let ratio = gain.norm() / g0.norm();
    let k = params.max_gain_change;
    if !(ratio >= 1.0 / k && ratio <= k) {
        Some(Flag::Gain)
    } else if gain.angle(g0) > params.max_axis_turn {
        Some(Flag::Axis)
    } else {
        None
    }
}

/// A group's channel steps, its residual test and its coils left out in turn.
struct GroupUpdate {
    steps: Vec<(usize, ChannelStep)>,
    test: Option<fit::ResidualTest>,
    deletions: Option<Vec<fit::Deletion>>,
}

/// A window's responses of a group's channels with a full set of them ([`Ctx::window`]).
struct GroupWindow {
    /// Their indices in the group.
    active: Vec<usize>,
    /// Per such channel, its response to each coil (V/A) and its sd.
    y: Vec<Vec<f64>>,
    sd: Vec<Vec<f64>>,
}

/// Every channel of a group that could not be measured in the window, with `status`; the group is
/// not `ok`.
fn failed(g: &mut Group, status: Status) -> Vec<(usize, ChannelStep)> {
    g.ok = false;
    let nan = Vec3::repeat(f64::NAN);
    g.members
        .iter()
        .map(|&i| {
            (
                i,
                ChannelStep {
                    position: nan,
                    gain_vector: nan,
                    sd_pos: f64::NAN,
                    rel_residual: f64::NAN,
                    misfit: f64::NAN,
                    p_value: f64::NAN,
                    noise_ratio: f64::NAN,
                    status,
                    flag: None,
                },
            )
        })
        .collect()
}

struct Ctx<'a> {
    model: &'a Model,
    low: &'a LowOrder,
    params: &'a TrackParams,
    table: &'a fit::Table,
    /// The models' error and the products of the coils' shares of it.
    error: Option<(&'a crate::model::ModelError, &'a DMatrix<f64>)>,
}

/// A window's estimate of a group's [r, g_active…] and its covariance.
struct Measurement {
    z: DVector<f64>,
    r: DMatrix<f64>,
    converged: bool,
    /// The chi-square test of the window's residual at z.
    test: Option<fit::ResidualTest>,
    /// Each coil left out in turn, at z.
    deletions: Option<Vec<fit::Deletion>>,
}

/// The window's observations of a group: one per active channel and coil, weights 1/σ.
fn observations(y: &[Vec<f64>], sd: &[Vec<f64>]) -> Vec<Observation> {
    y.iter()
        .enumerate()
        .flat_map(|(c, yc)| {
            yc.iter().enumerate().map(move |(e, &v)| Observation {
                channel: c,
                excitation: e,
                y: v,
                weight: 1.0 / sd[c][e],
            })
        })
        .collect()
}

/// The covariance R of a first-order estimate with gains `gains` from the virtual excitations
/// `virt` and the responses' sd `sd` (module doc, "first order"): **g**_c = M y_c with
/// M = H_v⁻¹ A_H, r − r⁻ = Σ_c J_r,c y_c with J_r,c = N⁻¹ Σ_k d_ck a_ck (A_k − H_kᵀ M), and
/// R = Σ_c J_c diag(σ_c²) J_cᵀ, formed per coil e from the columns j_e of J_r,c and m_e of M:
/// R_rr = Σ_ce σ_ce² j_e j_eᵀ, R_rg_c = Σ_e σ_ce² j_e m_eᵀ, R_g_c g_c = Σ_e σ_ce² m_e m_eᵀ.
/// `None` where H_v or N is singular.
fn first_order_covariance(
    low: &LowOrder,
    virt: &Virtual,
    gains: &[Vec3],
    sd: &[Vec<f64>],
) -> Option<DMatrix<f64>> {
    let ne = virt.weights[0].len();
    // g_c = M y_c, M = H_v⁻¹ A_H (3 × E, column e is m_e).
    let hv = Mat3::from_rows(&[
        low.homogeneous(&virt.betas[0]).transpose(),
        low.homogeneous(&virt.betas[1]).transpose(),
        low.homogeneous(&virt.betas[2]).transpose(),
    ]);
    let hinv = hv.try_inverse()?;
    let m: Vec<Vec3> = (0..ne)
        .map(|e| hinv * Vec3::new(virt.weights[0][e], virt.weights[1][e], virt.weights[2][e]))
        .collect();
    // Gradient rows a_ck = G_k g_c, weights d_ck, N = Σ d a aᵀ.
    let mut nmat = Mat3::zeros();
    let rows: Vec<Vec<(Vec3, f64, usize)>> = gains
        .iter()
        .map(|gc| {
            (3..8)
                .filter_map(|k| {
                    let a = low.gradient(&virt.betas[k]) * gc;
                    let n2 = a.norm_squared();
                    (n2 > 0.0).then(|| {
                        nmat += a * a.transpose() / n2;
                        (a, 1.0 / n2, k)
                    })
                })
                .collect()
        })
        .collect();
    let ninv = nmat.try_inverse()?;
    let np = 3 + 3 * gains.len();
    let mut cov = DMatrix::<f64>::zeros(np, np);
    let mut jr = vec![Vec3::zeros(); ne];
    for (c, rows) in rows.iter().enumerate() {
        // j_e = N⁻¹ Σ_k d_ck a_ck (A_k − H_kᵀ M)_e.
        jr.fill(Vec3::zeros());
        for &(a, d, k) in rows {
            let hk = low.homogeneous(&virt.betas[k]);
            let u = ninv * a * d;
            for (e, j) in jr.iter_mut().enumerate() {
                *j += u * (virt.weights[k][e] - hk.dot(&m[e]));
            }
        }
        let (mut rr, mut rg, mut gg) = (Mat3::zeros(), Mat3::zeros(), Mat3::zeros());
        for (e, s) in sd[c].iter().enumerate() {
            let (j, me) = (jr[e] * (s * s), &m[e]);
            rr += j * jr[e].transpose();
            rg += j * me.transpose();
            gg += me * (me.transpose() * (s * s));
        }
        let s = 3 + 3 * c;
        let mut v = cov.fixed_view_mut::<3, 3>(0, 0);
        v += rr;
        cov.fixed_view_mut::<3, 3>(0, s).copy_from(&rg);
        cov.fixed_view_mut::<3, 3>(s, 0).copy_from(&rg.transpose());
        cov.fixed_view_mut::<3, 3>(s, s).copy_from(&gg);
    }
    Some(cov)
}

impl Ctx<'_> {
    fn offset(&self) -> usize {
        if self.params.prior == Prior::Velocity {
            6
        } else {
            3
        }
    }

    /// The motion prior's prediction over `dt`.
    fn predict(&self, g: &mut Group, dt: f64) {
        let Some(p) = g.p.as_mut() else { return };
        let n = g.x.len();
        let off = self.offset();
        let q = self.params.process_noise;
        let mut f = DMatrix::<f64>::identity(n, n);
        let mut qm = DMatrix::<f64>::zeros(n, n);
        match self.params.prior {
            Prior::None => return,
            Prior::Position => {
                for a in 0..3 {
                    qm[(a, a)] = q * q * dt;
                }
            }
            Prior::Velocity => {
                for a in 0..3 {
                    f[(a, 3 + a)] = dt;
                    qm[(a, a)] = q * q * dt.powi(3) / 3.0;
                    qm[(a, 3 + a)] = q * q * dt * dt / 2.0;
                    qm[(3 + a, a)] = q * q * dt * dt / 2.0;
                    qm[(3 + a, 3 + a)] = q * q * dt;
                }
            }
        }
        for c in 0..g.members.len() {
            let s = off + 3 * c;
            let size = g.x.fixed_rows::<3>(s).norm();
            for a in 0..3 {
                qm[(s + a, s + a)] = (self.params.axis_noise * size).powi(2) * dt;
            }
        }
        g.x = &f * &g.x;
        *p = &f * &*p * f.transpose() + qm;
    }

    /// Updates a group; its statuses but the residual test's, and the test (which
    /// [`Tracker::update`] decides with the array's allowance scale): the motion prior's
    /// prediction, the window's measurement of its channels with a full set of responses
    /// ([`Ctx::measure`]), the filter's update ([`Ctx::filter`]) and each channel's step
    /// ([`Ctx::steps`]).
    /// Per coil, its drive's realised amplitude over the recording's stated one (module doc,
    /// "Drive scales"), from the first window `amp`: every group updated from its start; each coil
    /// found faulty there takes its scale (its responses over what the other coils predict), and
    /// the window is tried again with the scales applied, until no coil is found (at most
    /// [`DRIVE_SCALE_PASSES`] times); scales within [`TrackParams::coil_scale_tolerance`] of 1 are
    /// 1. All stay 1 when a fault's scale is more than [`TrackParams::max_drive_scale`] from 1.
    fn drive_scales(&self, groups: &[Group], amp: &Amplitudes) -> Vec<f64> {
        let p = self.params;
        let n = self.model.coils.len();
        let mut scales = vec![1.0; n];
        if p.max_drive_scale == 0.0 {
            return scales;
        }
        for _ in 0..DRIVE_SCALE_PASSES {
            let scaled = scaled_amplitudes(amp, &scales);
            let results: Vec<GroupUpdate> = groups
                .par_iter()
                .map(|g| self.update_group(&mut g.clone(), 0.0, &scaled))
                .collect();
            let faults = coil_faults(p, p.max_coil_misfit / DRIVE_SCALE_MISFIT, n, &results);
            let next: Vec<(usize, f64)> = faults
                .iter()
                .map(|f| (f.coil, scales[f.coil] * f.scale))
                .collect();
            if next.is_empty() {
                break;
            }
            if next
                .iter()
                .any(|(_, s)| (s - 1.0).abs().is_nan() || (s - 1.0).abs() > p.max_drive_scale)
            {
                // A fault beyond any drive's error: the window is not one to measure in (the
                // others' scales are off too, and a neighbour in frequency leaks).
                return vec![1.0; n];
            }
            for (coil, s) in next {
                scales[coil] = s;
            }
        }
        // A coil a first pass scaled for another's error and a later one brought back within the
        // tolerance runs as stated.
        for s in &mut scales {
            if (*s - 1.0).abs() <= p.coil_scale_tolerance {
                *s = 1.0;
            }
        }
        scales
    }

    fn update_group(&self, g: &mut Group, dt: f64, amp: &Amplitudes) -> GroupUpdate {
        self.predict(g, dt);
        let window = self.window(g, amp);
        let m = match self.measure(g, &window) {
            Ok(m) => m,
            Err(status) => {
                return GroupUpdate {
                    steps: failed(g, status),
                    test: None,
                    deletions: None,
                }
            }
        };
        self.filter(g, &window, &m);
        self.steps(g, &window, m)
    }

    /// The window's responses of a group's channels that have a full set of usable ones (finite,
    /// with a finite positive sd): their indices in the group, values and sd.
    fn window(&self, g: &Group, amp: &Amplitudes) -> GroupWindow {
        let nc = self.model.coils.len();
        let active: Vec<usize> = (0..g.members.len())
            .filter(|&c| {
                let i = g.members[c];
                (0..nc).all(|e| {
                    let (y, s) = (amp.values[(i, e)], amp.sd[(i, e)]);
                    y.is_finite() && s.is_finite() && s > 0.0
                })
            })
            .collect();
        let y: Vec<Vec<f64>> = active
            .iter()
            .map(|&c| (0..nc).map(|e| amp.values[(g.members[c], e)]).collect())
            .collect();
        let sd: Vec<Vec<f64>> = active
            .iter()
            .map(|&c| (0..nc).map(|e| amp.sd[(g.members[c], e)]).collect())
            .collect();
        GroupWindow { active, y, sd }
    }

    /// The vector gain **g**_c of channel `c` in the state `x`.
    fn gain(&self, x: &DVector<f64>, c: usize) -> Vec3 {
        x.fixed_rows::<3>(self.offset() + 3 * c).into()
    }

    /// The window's measurement θ̂ of the group from its predicted state ([`Update`]): the
    /// first-order step, or LM where it cannot solve or lands away from the minimum; or LM alone.
    /// The status of every channel where there is none (no channel with a full set of responses:
    /// `bad-input`) or it is not finite.
    fn measure(&self, g: &Group, window: &GroupWindow) -> Result<Measurement, Status> {
        let r0 = Vec3::new(g.x[0], g.x[1], g.x[2]);
        let (y, sd) = (&window.y, &window.sd);
        let start: Vec<Vec3> = window.active.iter().map(|&c| self.gain(&g.x, c)).collect();
        let measured = if window.active.is_empty() {
            Err(Status::BadInput)
        } else {
            match self.params.update {
                // The first-order step, or LM where it cannot solve or lands away from the minimum.
                Update::FirstOrder => self
                    .first_order(&r0, y, sd)
                    .or_else(|| self.lm(&r0, &start, y, sd))
                    .ok_or(Status::Unidentifiable),
                Update::Lm => self.lm(&r0, &start, y, sd).ok_or(Status::NotConverged),
            }
        };
        match measured {
            Ok(m) if m.z.iter().all(|v| v.is_finite()) => Ok(m),
            Ok(_) => Err(Status::NotConverged),
            Err(status) => Err(status),
        }
    }

    /// The group's state and covariance after the window's measurement `m` (module doc, "The
    /// motion prior"): the Kalman update x = x⁻ + K (z − H x⁻), P = (I − K H) P⁻ with the motion
    /// prior and a previous covariance; otherwise (no prior, the first window, or a singular
    /// innovation S) the window's estimate, channels left out keeping their predicted variance
    /// (or (0.1 |g_c|)² at the first window), the velocity's variance its previous one or
    /// [`INITIAL_VELOCITY_SD`]².
    fn filter(&self, g: &mut Group, window: &GroupWindow, m: &Measurement) {
        let off = self.offset();
        let active = &window.active;
        // Measurement matrix: z = [r, g_active…] picks from x = [r, (v), g_1…].
        let n = g.x.len();
        let mut h = DMatrix::<f64>::zeros(m.z.len(), n);
        for a in 0..3 {
            h[(a, a)] = 1.0;
        }
        for (k, &c) in active.iter().enumerate() {
            for a in 0..3 {
                h[(3 + 3 * k + a, off + 3 * c + a)] = 1.0;
            }
        }
        let filtered = match (&g.p, self.params.prior) {
            (Some(p), Prior::Position | Prior::Velocity) => {
                let s = &h * p * h.transpose() + &m.r;
                s.cholesky().map(|chol| {
                    let k = p * h.transpose() * chol.inverse();
                    let x = &g.x + &k * (&m.z - &h * &g.x);
                    let pn = (DMatrix::identity(n, n) - &k * &h) * p;
                    (x, (&pn + pn.transpose()) * 0.5)
                })
            }
            _ => None,
        };
        let (x, p) = filtered.unwrap_or_else(|| {
            // No prior (or a first window, or a singular innovation): the window's estimate.
            let mut x = g.x.clone();
            x += h.transpose() * (&m.z - &h * &g.x);
            let mut p = h.transpose() * &m.r * &h;
            if let Some(old) = &g.p {
                // Channels left out of this window keep their predicted variance.
                for c in (0..g.members.len()).filter(|c| !active.contains(c)) {
                    let s = off + 3 * c;
                    p.view_mut((s, s), (3, 3))
                        .copy_from(&old.view((s, s), (3, 3)));
                }
            } else {
                for c in (0..g.members.len()).filter(|c| !active.contains(c)) {
                    let s = off + 3 * c;
                    for a in 0..3 {
                        p[(s + a, s + a)] = (self.gain(&g.x, c).norm() * 0.1).powi(2);
                    }
                }
            }
            if off == 6 {
                let v = if g.p.is_some() {
                    g.p.as_ref().map_or(0.0, |o| o[(3, 3)])
                } else {
                    INITIAL_VELOCITY_SD * INITIAL_VELOCITY_SD
                };
                for a in 0..3 {
                    p[(3 + a, 3 + a)] = v;
                }
            }
            (x, p)
        });
        g.x = x;
        g.p = Some(p);
        g.ok = true;
    }

    /// The written estimate of each channel of the updated group: its position, gain and position
    /// sd, its relative residual ‖y − ŷ‖/‖y‖ over the window, the group's misfit, and its status
    /// (`bad-input` without a full set of responses, `not-converged`, `outside-model`, `poor-fit`
    /// for a NaN residual or, without the residual test, one above
    /// [`TrackParams::max_rel_residual`]; with the test, `ok` until [`Tracker::update`] decides).
    /// The group is `ok` for the rigid fit where every channel is.
    fn steps(&self, g: &mut Group, window: &GroupWindow, m: Measurement) -> GroupUpdate {
        let (active, y) = (&window.active, &window.y);
        let pos = Vec3::new(g.x[0], g.x[1], g.x[2]);
        let (fields, _) = coil_fields(self.model, &pos, false);
        let p = g.p.as_ref().expect("just set");
        let sd_pos = (p.view((0, 0), (3, 3)).trace() / 3.0).max(0.0).sqrt();
        let outside =
            (pos - self.model.origin).norm() > self.params.max_radius * self.model.reference_radius;
        // The residual test, where the models' error is known and a degree of freedom is left;
        // otherwise the relative residual judges the fit.
        let test = m
            .test
            .filter(|t| self.error.is_some() && !t.p_value().is_nan());
        let misfit = test.map_or(f64::NAN, |t| t.misfit());
        let out: Vec<(usize, ChannelStep)> = (0..g.members.len())
            .map(|c| {
                let i = g.members[c];
                let gv = self.gain(&g.x, c);
                let status_rel = active.iter().position(|&a| a == c).map(|k| {
                    let (mut num, mut den) = (0.0, 0.0);
                    for (e, b) in fields.iter().enumerate() {
                        num += (y[k][e] - gv.dot(b)).powi(2);
                        den += y[k][e] * y[k][e];
                    }
                    (num / den).sqrt()
                });
                let rel_residual = status_rel.unwrap_or(f64::NAN);
                let status = if status_rel.is_none() {
                    Status::BadInput
                } else if !m.converged {
                    Status::NotConverged
                } else if outside {
                    Status::OutsideModel
                } else if rel_residual.is_nan() {
                    Status::PoorFit
                } else if test.is_some() {
                    // Decided by `Tracker::update` with the array's allowance scale.
                    Status::Ok
                } else if rel_residual > self.params.max_rel_residual {
                    Status::PoorFit
                } else {
                    Status::Ok
                };
                (
                    i,
                    ChannelStep {
                        position: pos,
                        gain_vector: gv,
                        sd_pos,
                        rel_residual,
                        misfit,
                        p_value: f64::NAN,
                        noise_ratio: f64::NAN,
                        status,
                        flag: None,
                    },
                )
            })
            .collect();
        // Only sensors whose every channel is ok enter the rigid fit.
        g.ok = out.iter().all(|(_, s)| s.status == Status::Ok);
        GroupUpdate {
            steps: out,
            deletions: test.and(m.deletions),
            test,
        }
    }

    /// Eqs. 5–6 about r0 and the propagated covariance (module doc).
    fn first_order(&self, r0: &Vec3, y: &[Vec<f64>], sd: &[Vec<f64>]) -> Option<Measurement> {
        let low = self.low;
        let (fields, jacobians) = coil_fields(self.model, r0, true);
        let coefs: Vec<[f64; 8]> = fields
            .iter()
            .zip(&jacobians)
            .map(|(b, j)| low.coefficients_of(b, j))
            .collect();
        let betas: Vec<&[f64]> = coefs.iter().map(|c| c.as_slice()).collect();
        let virt = Virtual::new(low, &betas);
        if virt.weights.len() != 8 {
            return None;
        }
        let ys: Vec<&[f64]> = y.iter().map(|v| v.as_slice()).collect();
        let est = first_order::estimate_virtual(low, r0, &self.params.first_order, &virt, &ys)?;
        let cov = first_order_covariance(low, &virt, &est.gains, sd)?;
        let np = cov.nrows();
        let mut z = DVector::zeros(np);
        z.fixed_rows_mut::<3>(0).copy_from(&est.position);
        for (c, gc) in est.gains.iter().enumerate() {
            z.fixed_rows_mut::<3>(3 + 3 * c).copy_from(gc);
        }
        // The estimate is the window's only where one Gauss–Newton step from it stays within its
        // noise: away from the minimum (a step beyond the expansion's reach) the caller runs LM.
        let obs = observations(y, sd);
        let problem =
            GroupProblem::with_table(self.model, self.table, &obs, est.position, &est.gains);
        let pr = problem.projection()?;
        let step = problem.position_step(&pr);
        let limit = FIRST_ORDER_MAX_STEP * FIRST_ORDER_MAX_STEP;
        let settled = step.norm_squared() <= limit * cov.view((0, 0), (3, 3)).trace();
        if !settled {
            return None;
        }
        let (test, deletions) = self.checks(&problem, pr);
        Some(Measurement {
            z,
            r: cov,
            converged: true,
            test,
            deletions,
        })
    }

    /// A few LM iterations of Eq. 2 from (r0, g0) and the covariance with known noise.
    fn lm(&self, r0: &Vec3, g0: &[Vec3], y: &[Vec<f64>], sd: &[Vec<f64>]) -> Option<Measurement> {
        let observations = observations(y, sd);
        let problem = GroupProblem::with_table(self.model, self.table, &observations, *r0, g0);
        let (problem, converged, _) = fit::minimize(problem, &self.params.lm);
        let pr = problem.projection()?;
        let unc = problem.uncertainty_of(&pr, true, None, y.len())?;
        let np = 3 + 3 * y.len();
        let mut z = DVector::zeros(np);
        z.fixed_rows_mut::<3>(0).copy_from(&problem.position());
        for c in 0..y.len() {
            z.fixed_rows_mut::<3>(3 + 3 * c).copy_from(&problem.gain(c));
        }
        // The noise's covariance alone, (JᵀJ)⁻¹ with known noise: the chi-square inflation that
        // `calibrate` applies when the residual exceeds the noise would count the models' error,
        // which is the same in every window (a bias of the trace, not a scatter).
        let (test, deletions) = self.checks(&problem, pr);
        Some(Measurement {
            z,
            r: unc.covariance / unc.inflation,
            converged,
            test,
            deletions,
        })
    }

    /// The residual test at a window's estimate (only where it can judge: a model with an error
    /// estimate) and each coil left out in turn, from the estimate's projection `pr` (the one its
    /// position step or covariance came from).
    fn checks(
        &self,
        problem: &GroupProblem,
        pr: fit::Projection,
    ) -> (Option<fit::ResidualTest>, Option<Vec<fit::Deletion>>) {
        // One projection for both (it holds the model error's covariance, the costly part).
        problem.residual_test_and_deletions(pr, self.model.coils.len(), self.error)
    }
}

/// The rigid movement from the `initial` sensor positions to the `current` ones (module doc).
///
/// # Errors
/// As [`align::umeyama`]: fewer than 3 sensors, collinear sets, non-finite positions.
pub fn head_position(initial: &[Vec3], current: &[Vec3]) -> Result<HeadPosition> {
    let t = align::umeyama(initial, current, false)?;
    let c0 = initial.iter().sum::<Vec3>() / initial.len() as f64;
    let q = UnitQuaternion::from_matrix(&t.rotation);
    let q = if q.w < 0.0 {
        UnitQuaternion::new_unchecked(-q.into_inner())
    } else {
        q
    };
    Ok(HeadPosition {
        translation: t.rotation * c0 + t.translation - c0,
        rotation: q.scaled_axis(),
        quaternion: q.imag(),
        rms: t.rms,
        sensors: initial.len(),
        transform: t,
    })
}

// ------------------------------------------------------------------------------------ recordings

/// Windows whose lock-in [`Session::advance`] runs at once, in parallel.
const WINDOWS_PER_CHUNK: usize = 64;

/// Sliding windows over a multiplexed recording.
#[derive(Clone, Debug)]
pub struct Windowing {
    /// Window length (s).
    pub window: f64,
    /// Step between window starts (s).
    pub step: f64,
    /// The lock-in's nuisance terms (mains, slope).
    pub lockin: LockinOptions,
}

/// Tracking over a recording's samples as they come ([`Session::advance`]): the lock-in window
/// primitive ([`lockin::fit_window`]) on each window of `window` s every `step` s, inside the time when
/// every drive is on, then [`Tracker::update`] at the window's centre.
pub struct Session<'m> {
    tracker: Tracker<'m>,
    /// Recording row of each tracked channel.
    rows: Vec<usize>,
    /// The drives, in the tracker's coil order.
    drives: Vec<Drive>,
    fs: f64,
    len: usize,
    step: usize,
    next: usize,
    /// End of the time every drive is on (sample index, exclusive).
    end: usize,
    /// The lock-in of the windows, which all have one length and the same drives.
    windows: lockin::SlidingWindows,
    /// What the tracking found so far (module doc, "Warnings").
    warnings: Vec<Warning>,
    /// Per tracked channel and drive, (|H(f)|, cos ψ, sin ψ) of its frequency response, through
    /// which each window's response is read ([`Session::with_sensor_responses`]); empty for an
    /// instant channel, and for every channel without responses.
    sensors: Vec<Vec<(f64, f64, f64)>>,
    /// Whether the drive scales of the first window are in the warnings.
    scales_noted: bool,
}

/// Share of a window's samples at its extreme value that marks a channel as saturated (a
/// continuous signal reaches its maximum once).
pub const SATURATED_SHARE: f64 = 0.01;

/// Something a [`Session`] found that the user must know: the statuses say which rows it spoils,
/// this says why (module doc, "Warnings").
#[non_exhaustive]
#[derive(Clone, Debug, PartialEq)]
pub enum Warning {
    /// Not every drive is on for the whole time the drives are on: only `from`..`to` s, the time
    /// every drive is on, is tracked.
    Shortened {
        /// The drive that starts last or stops first.
        drive: String,
        /// The time tracked (s).
        from: f64,
        /// Its end (s).
        to: f64,
        /// The time some drive is on (s).
        span: (f64, f64),
    },
    /// A coil was found faulty ([`CoilFault`]) in `windows` windows between `first` and `last`.
    Coil {
        /// Coil (drive) name.
        coil: String,
        /// Its drive frequency (Hz).
        frequency: f64,
        /// Centre of the first and the last window it was faulty in (s).
        first: f64,
        /// See `first`.
        last: f64,
        /// Windows it was faulty in.
        windows: usize,
        /// Smallest and largest [`CoilFault::scale`].
        scale: (f64, f64),
    },
    /// The first window found drives whose realised amplitude is not the stated one (module doc,
    /// "Drive scales"): their responses were divided by these scales throughout.
    DriveScales {
        /// Per such drive: its name, its drive frequency (Hz) and its realised over its stated
        /// amplitude.
        drives: Vec<(String, f64, f64)>,
    },
    /// A channel was flagged for a fault of its own ([`Flag::Gain`], [`Flag::Axis`],
    /// [`Flag::Saturated`]).
    Channel {
        /// Channel name.
        channel: String,
        /// The check.
        flag: Flag,
        /// Centre of the first and the last window it was flagged in (s).
        first: f64,
        /// See `first`.
        last: f64,
        /// Windows it was flagged in.
        windows: usize,
    },
}

impl std::fmt::Display for Warning {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        use crate::num::fmt_num as n;
        match self {
            Warning::Shortened {
                drive,
                from,
                to,
                span,
            } => f.write_str(&crate::error::shortened(drive, *from, *to, *span)),
            Warning::Coil {
                coil,
                frequency,
                first,
                last,
                windows,
                scale,
            } => write!(
                f,
                "coil `{coil}` ({} Hz) is faulty from {} s to {} s ({windows} windows): its responses \
                 are {:.3} to {:.3} times what the other coils predict at the sensors (a dead or \
                 failing coil, or a wrong amplitude, frequency or phase in the recording's drives); \
                 every sensor is poor-fit there",
                n(*frequency),
                n(*first),
                n(*last),
                scale.0,
                scale.1
            ),
            Warning::DriveScales { drives } => {
                let list: Vec<String> = drives
                    .iter()
                    .map(|(name, f, s)| format!("`{name}` ({} Hz) {s:.4}", n(*f)))
                    .collect();
                write!(
                    f,
                    "the first window found {} drive(s) whose realised amplitude is not the recording's \
                     stated one ({}: realised over stated, from what the other coils predict at the \
                     sensors; a coil driver's quantization or gain): their responses are divided by it \
                     throughout, and a later change of it is a fault",
                    drives.len(),
                    list.join(", ")
                )
            }
            Warning::Channel {
                channel,
                flag,
                first,
                last,
                windows,
            } => {
                let what = match flag {
                    Flag::Gain => "its gain is far from its calibrated one (a collapsed or wrong gain)",
                    Flag::Axis => "its axis turned far from its calibrated one (a flipped polarity?)",
                    Flag::Saturated => "its samples sit at their extremes (it saturates)",
                    _ => "it fails a check",
                };
                write!(
                    f,
                    "channel `{channel}`: {what} from {} s to {} s ({windows} windows); it is not ok there",
                    n(*first),
                    n(*last)
                )
            }
        }
    }
}

/// Whether a window's samples of one channel sit at their extreme value for at least
/// [`SATURATED_SHARE`] of the window (and 3 samples).
fn saturated(row: ndarray::ArrayView1<f64>) -> bool {
    let (lo, hi) = row
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| {
            (a.min(v), b.max(v))
        });
    let need = ((row.len() as f64 * SATURATED_SHARE).ceil() as usize).max(3);
    let at = |x: f64| row.iter().filter(|&&v| v == x).count();
    at(hi) >= need || at(lo) >= need
}

/// The model restricted to the coils named by `drives`, in the drives' order, and the drives: every
/// drive must name a coil of the model, once.
///
/// # Errors
/// [`Error::Inconsistent`] naming the drive that is not a coil, or a coil driven twice.
pub fn driven_model(model: &Model, drives: &[Drive]) -> Result<Model> {
    let mut cols = Vec::with_capacity(drives.len());
    for d in drives {
        let c = model.coils.iter().position(|c| *c == d.name).ok_or_else(|| {
            Error::Inconsistent(format!(
                "the recording's drive `{}` is not a coil of the model (coils: {}); track needs one drive \
                 per coil, named after it, every coil at its own frequency",
                d.name,
                model.coils.join(", ")
            ))
        })?;
        if cols.contains(&c) {
            return Err(Error::Inconsistent(format!(
                "coil `{}` is driven twice in the recording; track needs one drive per coil",
                d.name
            )));
        }
        cols.push(c);
    }
    let coefficients = model.coefficients.select_columns(&cols);
    let mut driven = Model::new(
        model.origin,
        drives.iter().map(|d| d.name.clone()).collect(),
        coefficients,
        model.reference_radius,
    )?;
    // The models' error, of the driven coils.
    driven.error = model.error.as_ref().map(|err| crate::model::ModelError {
        covariance: err.covariance.select_rows(&cols).select_columns(&cols),
        gram_inverse: err.gram_inverse.clone(),
        cv_nrmse: if err.cv_nrmse.len() == model.coils.len() {
            cols.iter().map(|&c| err.cv_nrmse[c]).collect()
        } else {
            Vec::new()
        },
        point_share: err.point_share,
    });
    Ok(driven)
}

/// [`Warning::Shortened`] when the drive that starts last or stops first leaves more than one
/// drive cycle of the time some drive is on untracked.
fn shortened(drives: &[Drive]) -> Option<Warning> {
    let fold = |f: fn(f64, f64) -> f64, init: f64, key: fn(&Drive) -> f64| {
        drives.iter().map(key).fold(init, f)
    };
    let span = (
        fold(f64::min, f64::INFINITY, |d| d.start),
        fold(f64::max, f64::NEG_INFINITY, |d| d.stop),
    );
    let (from, to) = (
        fold(f64::max, f64::NEG_INFINITY, |d| d.start),
        fold(f64::min, f64::INFINITY, |d| d.stop),
    );
    let cycle = 1.0 / fold(f64::min, f64::INFINITY, |d| d.frequency);
    if span.1 - span.0 - (to - from) <= cycle {
        return None;
    }
    let drive = drives
        .iter()
        .find(|d| d.stop == to && to < span.1 || d.start == from && from > span.0)?;
    Some(Warning::Shortened {
        drive: drive.name.clone(),
        from,
        to,
        span,
    })
}

impl<'m> Session<'m> {
    /// A session for a recording with channel names `channels`, `drives` and sampling frequency `fs`
    /// (Hz); `model` must be [`driven_model`]'s (its coils the drives, in order) and `start` the
    /// calibrated channels to track, each a channel of the recording.
    ///
    /// # Errors
    /// [`Error::Inconsistent`] when a tracked channel is not in the recording, the model's coils are
    /// not the drives, or the drives are never all on together (a sequential recording);
    /// [`Error::InvalidOption`] for a window or step that is not > 0 or a window holding less than one
    /// cycle of the slowest drive or fewer samples than the lock-in fits; as [`Tracker::new`].
    pub fn new(
        model: &'m Model,
        start: &[StartChannel],
        channels: &[String],
        drives: &[Drive],
        fs: f64,
        windowing: Windowing,
        params: TrackParams,
    ) -> Result<Self> {
        if model.coils.len() != drives.len()
            || model.coils.iter().zip(drives).any(|(c, d)| *c != d.name)
        {
            return Err(Error::Inconsistent(
                "the model's coils are not the recording's drives (use track::driven_model)".into(),
            ));
        }
        let rows = start
            .iter()
            .map(|s| {
                channels.iter().position(|c| *c == s.name).ok_or_else(|| {
                    Error::Inconsistent(format!("channel `{}` is not in the recording", s.name))
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let (w, st) = (windowing.window, windowing.step);
        if !(w.is_finite() && w > 0.0 && st.is_finite() && st > 0.0) {
            return Err(Error::InvalidOption(format!(
                "window {w} s and step {st} s; both must be > 0"
            )));
        }
        if let Some(slow) = drives.iter().map(|d| d.frequency).reduce(f64::min) {
            if slow * w < 1.0 {
                return Err(Error::InvalidOption(format!(
                    "a window of {} s holds less than one cycle of the slowest drive ({} Hz), so its \
                     amplitude cannot be told from the offset and drift; use a window of at least {} s",
                    crate::num::fmt_num(w),
                    crate::num::fmt_num(slow),
                    crate::num::fmt_num(1.0 / slow)
                )));
            }
        }
        // Samples where every drive is on.
        let on = |d: &Drive| {
            let a = (d.start * fs - 1e-6).ceil().max(0.0) as usize;
            let b = (d.stop * fs - 1e-6).ceil().max(0.0) as usize;
            (a, b)
        };
        let begin = drives.iter().map(|d| on(d).0).max().unwrap_or(0);
        let end = drives.iter().map(|d| on(d).1).min().unwrap_or(0);
        let len = (w * fs).round() as usize;
        if end <= begin || end - begin < len {
            let sequential = drives.windows(2).all(|p| p[1].start >= p[0].stop - 1e-9);
            return Err(Error::Inconsistent(format!(
                "the recording's drives are {} on all together for a window of {} s, so the coils cannot \
                 be told apart in one window; track needs multiplexed drives: every coil driven at once at \
                 its own frequency{}",
                if end <= begin { "never" } else { "not" },
                crate::num::fmt_num(w),
                if sequential {
                    " (this recording drives them one after another: use `coilcal lockin` and `calibrate`)"
                } else {
                    ""
                }
            )));
        }
        let tracker = Tracker::new(model, start, params)?;
        let warnings = shortened(drives).into_iter().collect();
        Ok(Session {
            warnings,
            tracker,
            rows,
            drives: drives.to_vec(),
            windows: lockin::SlidingWindows::new(fs, drives, &windowing.lockin),
            fs,
            len,
            step: ((st * fs).round() as usize).max(1),
            next: begin,
            end,
            sensors: Vec::new(),
            scales_noted: false,
        })
    }

    /// The session with each tracked channel's frequency response (in the order of the tracker's
    /// channels; `None` for an instant one): every window's response to a drive at f is then read
    /// on the channel's phase there, arg H(f), and divided by |H(f)|, (a cos ψ + b sin ψ)/|H| with
    /// sd √(σ_a² cos²ψ + σ_b² sin²ψ)/|H|, so that it is the DC response the calibration gave.
    ///
    /// # Errors
    /// [`Error::Inconsistent`] when `sensors` is not one per tracked channel.
    pub fn with_sensor_responses(
        mut self,
        sensors: Vec<Option<FirstOrderResponse>>,
    ) -> Result<Self> {
        if sensors.len() != self.rows.len() {
            return Err(Error::Inconsistent(format!(
                "{} sensor responses for {} tracked channels",
                sensors.len(),
                self.rows.len()
            )));
        }
        let drives = &self.drives;
        self.sensors = sensors
            .iter()
            .map(|h| match h.filter(FirstOrderResponse::lags) {
                None => Vec::new(),
                Some(h) => drives
                    .iter()
                    .map(|d| {
                        let (gain, phase) = h.at(d.frequency);
                        (gain, phase.cos(), phase.sin())
                    })
                    .collect(),
            })
            .collect();
        Ok(self)
    }

    /// Channel `i`'s response to drive `e` in a window and its sd (see
    /// [`Session::with_sensor_responses`]).
    fn response(&self, i: usize, e: usize, d: &lockin::DriveAmplitude) -> (f64, f64) {
        match self.sensors.get(i).and_then(|h| h.get(e)) {
            None => (d.in_phase, d.sd_in_phase),
            Some(&(gain, cs, sn)) => (
                (d.in_phase * cs + d.quadrature * sn) / gain,
                (d.sd_in_phase * cs).hypot(d.sd_quadrature * sn) / gain,
            ),
        }
    }

    /// The largest over the drives of |ψ_e| (rad), the common phase of drive e's responses over the
    /// tracked channels in `fit`, tan ψ_e = Σ_c a_ce b_ce / Σ_c a_ce² (a, b the in-phase and
    /// quadrature responses, read through the channels' frequency responses where given).
    fn largest_drive_phase(&self, fit: &lockin::WindowFit) -> f64 {
        (0..self.drives.len())
            .map(|e| {
                let (mut ab, mut aa) = (0.0, 0.0);
                for (i, &row) in self.rows.iter().enumerate() {
                    let d = &fit.amplitudes[row][e];
                    let (a, b) = match self.sensors.get(i).and_then(|h| h.get(e)) {
                        None => (d.in_phase, d.quadrature),
                        Some(&(_, cs, sn)) => (
                            d.in_phase * cs + d.quadrature * sn,
                            d.quadrature * cs - d.in_phase * sn,
                        ),
                    };
                    if a.is_finite() && b.is_finite() {
                        ab += a * b;
                        aa += a * a;
                    }
                }
                (ab / aa).atan().abs()
            })
            .filter(|v| !v.is_nan())
            .fold(0.0, f64::max)
    }

    /// The tracker.
    pub fn tracker(&self) -> &Tracker<'m> {
        &self.tracker
    }

    /// What the tracking found so far (module doc, "Warnings"): a shortened track from the start,
    /// then each faulty coil and channel with the time it was found in.
    pub fn warnings(&self) -> &[Warning] {
        &self.warnings
    }

    /// Adds a step's faulty coils and channels to the warnings, and after the first window the
    /// drives it scaled.
    fn note(&mut self, step: &Step) {
        let t = step.time;
        if !self.scales_noted {
            self.scales_noted = true;
            let drives: Vec<(String, f64, f64)> = self
                .tracker
                .drive_scales()
                .unwrap_or_default()
                .iter()
                .zip(&self.drives)
                .filter(|(s, _)| **s != 1.0)
                .map(|(s, d)| (d.name.clone(), d.frequency, *s))
                .collect();
            if !drives.is_empty() {
                self.warnings.push(Warning::DriveScales { drives });
            }
        }
        for f in &step.coil_faults {
            let coil = &self.drives[f.coil];
            let found = self.warnings.iter_mut().find_map(|w| match w {
                Warning::Coil {
                    coil: c,
                    last,
                    windows,
                    scale,
                    ..
                } if *c == coil.name => Some((last, windows, scale)),
                _ => None,
            });
            match found {
                Some((last, windows, scale)) => {
                    *last = t;
                    *windows += 1;
                    *scale = (scale.0.min(f.scale), scale.1.max(f.scale));
                }
                None => self.warnings.push(Warning::Coil {
                    coil: coil.name.clone(),
                    frequency: coil.frequency,
                    first: t,
                    last: t,
                    windows: 1,
                    scale: (f.scale, f.scale),
                }),
            }
        }
        for (c, s) in self.tracker.channels.iter().zip(&step.channels) {
            let Some(flag) = s
                .flag
                .filter(|f| matches!(f, Flag::Gain | Flag::Axis | Flag::Saturated))
            else {
                continue;
            };
            let found = self.warnings.iter_mut().find_map(|w| match w {
                Warning::Channel {
                    channel,
                    flag: g,
                    last,
                    windows,
                    ..
                } if *channel == c.name && *g == flag => Some((last, windows)),
                _ => None,
            });
            match found {
                Some((last, windows)) => {
                    *last = t;
                    *windows += 1;
                }
                None => self.warnings.push(Warning::Channel {
                    channel: c.name.clone(),
                    flag,
                    first: t,
                    last: t,
                    windows: 1,
                }),
            }
        }
    }

    /// Samples in one window.
    pub fn window_samples(&self) -> usize {
        self.len
    }

    /// Whether every window has been processed (the drives' common time is over).
    pub fn finished(&self) -> bool {
        self.next + self.len > self.end
    }

    /// Index of the first sample the next window needs.
    pub fn next_sample(&self) -> usize {
        self.next
    }

    /// Processes every window that lies within `data` (channels × samples, all channels of the
    /// recording; its column 0 is sample `offset` of the recording) and returns the steps, in order;
    /// `on_step` sees each step as it is made (with the tracker after it).
    ///
    /// # Errors
    /// As [`lockin::fit_window`] (a non-finite sample names its row and sample) and [`Tracker::update`].
    pub fn advance(
        &mut self,
        data: ArrayView2<f64>,
        offset: usize,
        mut on_step: impl FnMut(&Step, &Tracker<'m>),
    ) -> Result<usize> {
        let avail = offset + data.ncols();
        // The windows that lie in `data`; their lock-in runs in parallel (each is independent), the
        // updates in order.
        let mut starts = Vec::new();
        let mut next = self.next;
        while next + self.len <= self.end && next >= offset && next + self.len <= avail {
            starts.push(next);
            next += self.step;
        }
        let (fs, len) = (self.fs, self.len);
        let mut done = 0;
        // In chunks, so that memory stays bounded on long recordings.
        for chunk in starts.chunks(WINDOWS_PER_CHUNK) {
            let fits: Vec<Result<lockin::WindowFit>> = chunk
                .par_iter()
                .map(|&first| {
                    let a = first - offset;
                    let view = data.slice(ndarray::s![.., a..a + len]);
                    let at = || crate::num::fmt_num(first as f64 / fs);
                    self.windows.fit(view, first).map_err(|e| match e {
                        Error::Inconsistent(m) => {
                            Error::Inconsistent(format!("window at {} s: {m}", at()))
                        }
                        // Tracking has no option that accepts a drive at the mains: said, as the
                        // other conflicts of a window's drives, with the window it is in.
                        Error::Refused(r @ crate::Refused::LineCollision { .. }) => {
                            Error::Inconsistent(format!("window at {} s: {r}", at()))
                        }
                        e => e,
                    })
                })
                .collect();
            for (&first, fit) in chunk.iter().zip(fits) {
                let fit = fit?;
                let nc = self.drives.len();
                let n = self.rows.len();
                let mut values = DMatrix::from_element(n, nc, f64::NAN);
                let mut sd = DMatrix::from_element(n, nc, f64::NAN);
                for (i, &row) in self.rows.iter().enumerate() {
                    for e in 0..nc {
                        (values[(i, e)], sd[(i, e)]) = self.response(i, e, &fit.amplitudes[row][e]);
                    }
                }
                // A saturated channel's responses are not its responses.
                let a = first - offset;
                let clipped: Vec<usize> = (0..n)
                    .filter(|&i| saturated(data.slice(ndarray::s![self.rows[i], a..a + len])))
                    .collect();
                for &i in &clipped {
                    values.row_mut(i).fill(f64::NAN);
                }
                if self.tracker.drive_scales().is_none()
                    && self.largest_drive_phase(&fit) > DRIVE_SCALE_MAX_PHASE
                {
                    self.tracker.hold_drive_scales();
                }
                let time = (first as f64 + (len as f64 - 1.0) / 2.0) / fs;
                let mut step = self.tracker.update(time, &Amplitudes { values, sd })?;
                for &i in &clipped {
                    step.channels[i].flag = Some(Flag::Saturated);
                }
                self.note(&step);
                on_step(&step, &self.tracker);
                done += 1;
                self.next = first + self.step;
            }
        }
        Ok(done)
    }
}
