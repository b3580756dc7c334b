//! Sensor calibration: gain, position and orientation of every channel from its coil responses.
//!
//! A channel at r with vector gain **g** = g·n reads y_e = **g**·B_e(r) for excitation e (Eq. 1), B_e the
//! current-weighted sum of the coil models. The estimate proceeds per *group* (the channels that share a
//! position, by their `sensor`; or each channel alone with `joint = false`):
//!
//! 1. the identifiability check ([`first_order::identifiability`]): do the excitations present span the
//!    homogeneous fields and enough gradients? If not, the group is `unidentifiable`, with the missing
//!    components named;
//! 2. the start: the closed-form first-order estimate (Eqs. 5–6, [`first_order`]), or else the nominal
//!    geometry (with the gain fitted linearly), or else, for a model without the homogeneous and
//!    gradient parts that Eqs. 5–6 need (a geometric model, [`crate::field`]), a coarse search over the
//!    model's region ([`search`]), or else the group cannot start (`no-start`). Without Eqs. 5–6 the
//!    identifiability is that of the fit's Jacobian at the start (its rank);
//! 3. unless only the first order is wanted, Levenberg–Marquardt on Eq. 2 with the full models over the
//!    excitations the channels have ([`fit`]; every one, or the single coils only, per
//!    [`CalibrateParams::final_fit`], below), and the covariance of the result.
//!
//! With [`CalibrateParams::designed_tilt`], step 3 reads each channel's designed-excitation responses
//! along a tilted gain **g**_c + **t**_c ([`fit`]'s module doc, [`DesignedTilt`]): the designed
//! excitations are recorded in another session than the single coils, in which an OPM's effective
//! axis differs (its cross-axis projection error in the shield's residual field). A group whose
//! designed responses cannot determine the tilt (the fit's Jacobian with it loses rank) keeps the
//! plain fit, said in [`ChannelResult::tilt`]. With [`DesignedTilt::Auto`] the tilt is kept only
//! where it reduces the residual significantly: the F-test
//!
//! F = ((RSS₀ − RSS₁) / kC) / (RSS₁ / (n − p₁)),
//!
//! RSS₀, RSS₁ the weighted residual sums of squares without and with the tilt (kC more parameters:
//! k = 2 per channel, 3 with [`CalibrateParams::tilt_gain`]; p₁ in all, n observations), against
//! Fisher's F(kC, n − p₁), the tilt taken when its upper tail is below
//! [`CalibrateParams::tilt_test_p`].
//!
//! With [`FinalFit::Auto`] (the default), step 3 first fits the group's single-coil responses alone
//! and tests whether its designed responses are what that fit predicts, given the noise and the coil
//! models' error ([`choice`]'s module doc: a chi-square test of the prediction residual). Where they
//! are, the group fits every response; where they are not (the sessions disagree: drift, DAC, an
//! OPM's session-dependent cross-axis tilt), it keeps the single-coil fit. The choice and its reason
//! are in [`ChannelResult::final_fit`].
//!
//! After the full fit, a group of several channels is also fitted channel by channel over the same
//! responses: where that lowers the residual far beyond what the noise and the models' error predict
//! (`group`'s `shared_position`), its channels do not share a position (two sensors given one name)
//! and are `poor-fit`. Over the array, an `ok` channel whose `sd_pos` is more than
//! [`CalibrateParams::max_sd_ratio`] times the `ok` channels' median is `poor-fit` too.
//!
//! A group that fails gets a status and the others go on. Groups are independent and run in parallel.
//! [`calibrate_robust`] adds the detection and exclusion of broken excitations ([`robust`]).

pub mod choice;
pub mod first_order;
pub mod fit;
#[cfg(test)]
mod fixtures;
mod group;
mod inputs;
pub mod robust;
pub mod scales;
pub mod search;
pub mod selfcal;
pub mod shared;

pub use first_order::FirstOrderParams;
pub use inputs::{assemble, session_indices, Assembled};
pub use robust::{calibrate_robust, Calibration, RobustParams};

use rayon::prelude::*;

use crate::damped::LmParams;
use crate::field::CoilField;
use crate::model::ModelError;
use crate::types::CalibrationRow;
use crate::Vec3;
use fit::{GroupProblem, Observation, TiltSpec};

/// One excitation: a name and the terms of its field (Σ_c i_c t_c, [`crate::field`]).
#[derive(Clone, Debug)]
pub struct Excitation {
    /// Name, as in the responses.
    pub name: String,
    /// The terms of its field in the model's linear representation ([`CoilField::terms_for`]): the
    /// VSH coefficients Σ_c i_c β_c for a VSH model, the currents for a geometric model (per unit
    /// response scale: per ampere for single coils).
    pub beta: Vec<f64>,
    /// The current in each coil of the model (A; 1 in its coil for a single coil): what carries the
    /// coils' model errors into this excitation's.
    pub currents: Vec<f64>,
}

impl Excitation {
    /// The excitation made by `currents` (A, one per coil of `model`).
    pub fn from_currents(model: &dyn CoilField, name: &str, currents: &[f64]) -> Self {
        Excitation {
            name: name.to_string(),
            beta: model.terms_for(currents),
            currents: currents.to_vec(),
        }
    }

    /// The coil this excitation drives alone at 1 A (responses in V/A), if it is one rather than a
    /// designed pattern (V).
    pub fn single_coil(&self) -> Option<usize> {
        let mut driven = self.currents.iter().enumerate().filter(|(_, &i)| i != 0.0);
        match (driven.next(), driven.next()) {
            (Some((c, &1.0)), None) => Some(c),
            _ => None,
        }
    }

    /// Whether this is 1 A in one coil ([`Excitation::single_coil`]).
    pub fn is_single_coil(&self) -> bool {
        self.single_coil().is_some()
    }

    /// One excitation per coil of `model`, named by the coil: 1 A in it (responses in V/A).
    pub fn single_coils(model: &dyn CoilField) -> Vec<Self> {
        let n = model.coils().len();
        model
            .coils()
            .iter()
            .enumerate()
            .map(|(c, name)| {
                let currents: Vec<f64> = (0..n).map(|j| if j == c { 1.0 } else { 0.0 }).collect();
                Excitation::from_currents(model, name, &currents)
            })
            .collect()
    }
}

/// A response of a channel to one excitation.
#[derive(Clone, Copy, Debug)]
pub struct Response {
    /// Index into the excitation list.
    pub excitation: usize,
    /// The output (V, or V/A for a single coil).
    pub value: f64,
    /// One-sigma standard error, when known.
    pub sd: Option<f64>,
}

/// Nominal (CAD) geometry of a channel.
#[derive(Clone, Copy, Debug)]
pub struct Nominal {
    /// Position (m).
    pub position: Vec3,
    /// Unit sensitive axis.
    pub axis: Vec3,
}

/// A channel to calibrate.
#[derive(Clone, Debug)]
pub struct Channel {
    /// Unique name.
    pub name: String,
    /// Channels with the same sensor share one position in a joint fit.
    pub sensor: String,
    /// Its responses.
    pub responses: Vec<Response>,
    /// Nominal geometry, if known.
    pub nominal: Option<Nominal>,
    /// Excluded by the user (`status bad` in channels.tsv).
    pub excluded: bool,
}

/// How far to go.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stage {
    /// The closed-form first-order estimate only (Eqs. 5–6).
    FirstOrder,
    /// The full nonlinear fit (Eq. 2) from the first-order start.
    Full,
}

/// Which responses the full fit (step 3) uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FinalFit {
    /// Every response the channels have: single coils and designed excitations.
    AllResponses,
    /// The paper's step 4 (Sec. 2.3): the single-coil responses only, from the start that the
    /// designed excitations give (Eqs. 5–6); a group whose single-coil responses are fewer than its
    /// parameters (or than 3 for one of its channels) uses all. The designed excitations come from
    /// other sessions than the single coils, with their own errors (DAC quantization of small
    /// designed currents, a sensor's cross-axis tilt that differs between sessions), which the
    /// single-coil fit then does not inherit.
    SingleCoils,
    /// Per group, every response where the single-coil and the designed sessions agree, the
    /// single-coil responses only where they do not ([`choice`]'s module doc): the chi-square test
    /// of the designed responses against the single-coil fit's prediction, given the noise and the
    /// coil models' error, against [`CalibrateParams::tilt_test_p`]. Every response where the test
    /// cannot be made (no standard errors, no model error estimate, too few single coils) or a tilt
    /// is asked for ([`CalibrateParams::designed_tilt`]); the single coils where only their fit
    /// converges. Said per channel in [`ChannelResult::final_fit`].
    Auto,
}

/// Which responses a channel's full fit used ([`CalibrateParams::final_fit`]), and why.
#[derive(Clone, Debug, PartialEq)]
pub enum FinalFitChoice {
    /// No full fit (the first-order estimate only, or a channel that failed before it).
    NotAsked,
    /// Every response the channel has.
    AllResponses {
        /// Why ([`FinalFit::Auto`]: the sessions agree, or cannot be compared).
        reason: String,
        /// [`FinalFit::Auto`]'s chi-square test upper tail (NaN where it was not made).
        p_value: f64,
    },
    /// The single-coil responses only.
    SingleCoils {
        /// Why (asked for, or [`FinalFit::Auto`]'s test).
        reason: String,
        /// [`FinalFit::Auto`]'s chi-square test upper tail (NaN where it was not made).
        p_value: f64,
    },
}

impl FinalFitChoice {
    /// Its word, as `--final-fit` spells it: `all`, `single-coils`, or `-` where no full fit was
    /// made.
    pub fn as_str(&self) -> &'static str {
        match self {
            FinalFitChoice::NotAsked => "-",
            FinalFitChoice::AllResponses { .. } => "all",
            FinalFitChoice::SingleCoils { .. } => "single-coils",
        }
    }
}

/// Whether the full fit reads the designed excitations' responses along a tilted gain
/// ([`fit`]'s module doc, "The designed excitations' tilt").
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DesignedTilt {
    /// No tilt: every response reads along **g**_c.
    Off,
    /// A tilt for every group whose designed responses determine it.
    On,
    /// A tilt where the F-test of its residual reduction says the sessions' axes differ (module
    /// doc; [`CalibrateParams::tilt_test_p`]).
    Auto,
}

/// What became of a channel's designed-excitation tilt ([`DesignedTilt`]).
#[derive(Clone, Debug, PartialEq)]
pub enum TiltOutcome {
    /// None asked for, or no full fit.
    NotAsked,
    /// Fitted: the designed excitations' responses read along **g** + `tilt` (V/T), `tilt` in the
    /// span of `basis`; `p_value` the F-test's (module doc).
    Fitted {
        /// **t** (V/T).
        tilt: Vec3,
        /// The unit tangents that span it.
        basis: [Vec3; 2],
        /// Whether it has a part along the axis b₁ × b₂ too (`fit::TiltSpec::gain`).
        gain: bool,
        /// The F-test's upper tail.
        p_value: f64,
    },
    /// Asked for but not fitted, and why (`p_value` NaN where the test was not made).
    NotFitted {
        /// Why.
        reason: String,
        /// The F-test's upper tail.
        p_value: f64,
    },
}

/// Options of [`calibrate`].
#[derive(Clone, Debug)]
pub struct CalibrateParams {
    /// How far to go.
    pub stage: Stage,
    /// Which responses the full fit uses.
    pub final_fit: FinalFit,
    /// Fit channels of one sensor with a shared position.
    pub joint: bool,
    /// First-order classification thresholds.
    pub first_order: FirstOrderParams,
    /// LM options.
    pub lm: LmParams,
    /// A fitted position further than this many reference radii from the origin is `outside-model`.
    pub max_radius: f64,
    /// Start from the nominal geometry (when every channel of the group has one) rather than from the
    /// first-order estimate: to continue from an earlier estimate, or from a trusted CAD model.
    pub prefer_nominal: bool,
    /// With known noise and a model with an error estimate, a channel whose residual exceeds this many
    /// times (in sum of squares) what its noise and the coil models' errors predict is `poor-fit`.
    pub max_misfit: f64,
    /// With known noise and a model that states its coils' errors (a geometric model,
    /// [`CoilField::coil_errors`]), a group whose residual's chi-square test against the noise and
    /// those errors ([`fit::ResidualTest`], the law scaled by [`CalibrateParams::misfit_allowance`])
    /// has an upper tail below this is `poor-fit`; and a fit from the nominal geometry that fails it
    /// also runs from the coarse search's starts ([`search`]'s "The global start").
    pub residual_test_p: f64,
    /// The factor (in variance) within which a stated model error is taken as known: the test's
    /// predicted law is scaled by it.
    pub misfit_allowance: f64,
    /// Otherwise (noise unknown, or a model without an error estimate), a channel whose relative
    /// residual ‖y − ŷ‖/‖y‖ after the full fit exceeds this is `poor-fit`: the fit explains less than
    /// 1 − x² of its data's power.
    pub max_rel_residual: f64,
    /// The same for the first-order estimate alone (Eqs. 5–6 neglect the fields' curvature, so its
    /// residual with the full models is larger: 0.02–0.3 on simulated labs).
    pub max_rel_residual_first_order: f64,
    /// The coarse search ([`search`]): grid spacing as a fraction of the model's scale, and how
    /// many of the best grid points the fit starts from.
    pub search: search::SearchParams,
    /// Whether the designed excitations' responses read along a tilted gain (module doc). Asked
    /// for (not [`DesignedTilt::Off`]), it makes [`FinalFit::Auto`] fit every response.
    pub designed_tilt: DesignedTilt,
    /// [`DesignedTilt::Auto`]: the F-test's upper tail below which the tilt is taken; and
    /// [`FinalFit::Auto`]: the chi-square test's, below which the sessions disagree and the single
    /// coils are fitted alone.
    pub tilt_test_p: f64,
    /// With a tilt: a change of the designed rows' gain too (a third parameter per channel,
    /// `fit::TiltSpec::gain`), so that the designed rows' reading vector is free.
    pub tilt_gain: bool,
    /// An `ok` channel whose `sd_pos` is more than this many times the median of the `ok`
    /// channels' of the array (at least [`MIN_ARRAY_FOR_SD_CHECK`] of them) is `poor-fit`
    /// ([`calibrate`]): an estimate far less certain than the rest of the array's (a sensor much
    /// noisier than the others), which `ok`'s consumers (positions.tsv, exports) would take
    /// without its sd.
    pub max_sd_ratio: f64,
}

/// The fewest `ok` channels with a finite `sd_pos` for the array's comparison of
/// [`CalibrateParams::max_sd_ratio`].
pub const MIN_ARRAY_FOR_SD_CHECK: usize = 4;

impl Default for CalibrateParams {
    fn default() -> Self {
        CalibrateParams {
            stage: Stage::Full,
            final_fit: FinalFit::Auto,
            joint: true,
            first_order: FirstOrderParams::default(),
            lm: LmParams::default(),
            max_radius: 1.25,
            prefer_nominal: false,
            max_misfit: 100.0,
            residual_test_p: 1e-3,
            misfit_allowance: 4.0,
            max_rel_residual: 0.2,
            max_rel_residual_first_order: 0.5,
            search: search::SearchParams::default(),
            designed_tilt: DesignedTilt::Off,
            tilt_test_p: 1e-3,
            tilt_gain: false,
            max_sd_ratio: 10.0,
        }
    }
}

/// Outcome of a channel.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Status {
    /// Calibrated.
    Ok,
    /// LM did not converge.
    NotConverged,
    /// The excitations cannot determine the parameters.
    Unidentifiable,
    /// The channel's data are unusable (no or all-zero responses, too few for the parameters).
    BadInput,
    /// The fitted position is outside the volume where the model holds.
    OutsideModel,
    /// Neither a first-order estimate nor a nominal geometry to start from.
    NoStart,
    /// Excluded by the user.
    Excluded,
    /// The fit does not explain the channel's data: its residual is far above what the noise and the
    /// coil models' errors predict (a broken coil, wrong excitation currents, a wrong model, not a
    /// magnetometer at all). Its numbers are written but are not to be trusted.
    PoorFit,
    /// Estimated, but nothing tested the estimate against a known geometry: a self-calibration whose
    /// references could not be checked against each other (fewer than three reference sensors). Its
    /// numbers and sd are written; its fit passed, but its errors can be many times its sd.
    Unverified,
}

impl Status {
    /// The word written in calibration.tsv.
    pub fn as_str(&self) -> &'static str {
        match self {
            Status::Ok => "ok",
            Status::NotConverged => "not-converged",
            Status::Unidentifiable => "unidentifiable",
            Status::BadInput => "bad-input",
            Status::OutsideModel => "outside-model",
            Status::NoStart => "no-start",
            Status::Excluded => "excluded",
            Status::PoorFit => "poor-fit",
            Status::Unverified => "unverified",
        }
    }

    /// Whether the channel's numbers are its estimate, to be read with its status: `ok`,
    /// `poor-fit` or `unverified` (the other statuses have no estimate, or the start's).
    pub fn is_estimated(&self) -> bool {
        matches!(self, Status::Ok | Status::PoorFit | Status::Unverified)
    }
}

/// Where a fit started from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Start {
    /// Eqs. 5–6 on recorded homogeneous and gradient excitations.
    FirstOrder,
    /// Eqs. 5–6 on virtual excitations combined from the recorded ones.
    VirtualFirstOrder,
    /// The nominal geometry.
    Nominal,
    /// The best points of a coarse search over the model's region ([`search`]).
    Search,
    /// No start.
    None,
}

/// The estimate of one channel. Numbers are NaN where the status says they could not be computed.
#[derive(Clone, Debug)]
pub struct ChannelResult {
    /// Channel name.
    pub channel: String,
    /// Sensor name.
    pub sensor: String,
    /// Position (m).
    pub position: Vec3,
    /// Vector gain **g** = g·n (V/T).
    pub gain_vector: Vec3,
    /// One-sigma position uncertainty (m, RMS over axes).
    pub sd_pos: f64,
    /// One-sigma axis uncertainty (rad).
    pub sd_angle: f64,
    /// One-sigma relative gain uncertainty.
    pub sd_gain: f64,
    /// ‖y − ŷ‖ / ‖y‖ with the full models.
    pub rel_residual: f64,
    /// The channel's weighted residual sum of squares over the one its noise and the coil models'
    /// errors predict (about 1 for a fit that explains its data; NaN where no prediction was made).
    pub misfit: f64,
    /// Outcome.
    pub status: Status,
    /// Why, when not ok.
    pub message: Option<String>,
    /// What the fit started from.
    pub start: Start,
    /// What became of its designed excitations' tilt ([`CalibrateParams::designed_tilt`]).
    pub tilt: TiltOutcome,
    /// Which responses its full fit used, and why ([`CalibrateParams::final_fit`]).
    pub final_fit: FinalFitChoice,
}

impl From<&ChannelResult> for CalibrationRow {
    /// The calibration.tsv row of a channel's result.
    fn from(r: &ChannelResult) -> Self {
        CalibrationRow {
            channel: r.channel.clone(),
            sensor: r.sensor.clone(),
            position: r.position,
            axis: r.axis(),
            gain: r.gain(),
            sd_pos: r.sd_pos,
            sd_angle: r.sd_angle,
            sd_gain: r.sd_gain,
            rel_residual: r.rel_residual,
            status: r.status.as_str().to_string(),
        }
    }
}

/// Adds the coil models' frame-scale uncertainty to every result's position sd: the frame a mapping
/// gives has its jig's scale, uncertain by `scale_sd` (relative; a dilation that no reading can tell,
/// [`crate::model::refine::RefineReport::scale_sd`]), so a position r is off by ε (r − c̄) with
/// sd(ε) = `scale_sd` about `centre` c̄, the same ε for every channel (a rigid alignment does not
/// remove it). Its covariance sd² (r − c̄)(r − c̄)ᵀ adds sd² |r − c̄|² / 3 to `sd_pos`² (the RMS over
/// axes); axes and gains are unchanged (a dilation leaves the homogeneous field, which sets them).
pub fn add_frame_scale(results: &mut [ChannelResult], scale_sd: f64, centre: &Vec3) {
    for r in results {
        let d = (r.position - centre).norm();
        if d.is_finite() && r.sd_pos.is_finite() {
            r.sd_pos = (r.sd_pos.powi(2) + (scale_sd * d).powi(2) / 3.0).sqrt();
        }
    }
}

/// Adds the coil models' frame-pose uncertainty to every result's sd: a refined model's frame is off
/// the true one by a rigid motion that no reading can tell (the placements' mean pose error,
/// [`crate::model::refine::RefineReport::frame_sd`]), a translation T and a rotation Ω about
/// `centre` c̄ with sd `sd` = [σ_T, σ_Ω] per axis, the same for every channel. A position r is off by
/// T + Ω × (r − c̄), which adds σ_T² + (2/3) σ_Ω² |r − c̄|² to `sd_pos`² (the mean over axes), and an
/// axis turned by Ω, which adds 2 σ_Ω² to `sd_angle`² (the two components of Ω ⊥ the axis); gains are
/// unchanged.
pub fn add_frame_pose(results: &mut [ChannelResult], sd: [f64; 2], centre: &Vec3) {
    let [t, w] = sd;
    for r in results {
        let d = (r.position - centre).norm();
        if d.is_finite() && r.sd_pos.is_finite() {
            r.sd_pos = (r.sd_pos.powi(2) + t * t + 2.0 / 3.0 * (w * d).powi(2)).sqrt();
        }
        if r.sd_angle.is_finite() {
            r.sd_angle = (r.sd_angle.powi(2) + 2.0 * w * w).sqrt();
        }
    }
}

impl ChannelResult {
    fn failed(channel: &Channel, status: Status, message: String) -> Self {
        let nan = Vec3::repeat(f64::NAN);
        ChannelResult {
            channel: channel.name.clone(),
            sensor: channel.sensor.clone(),
            position: nan,
            gain_vector: nan,
            sd_pos: f64::NAN,
            sd_angle: f64::NAN,
            sd_gain: f64::NAN,
            rel_residual: f64::NAN,
            misfit: f64::NAN,
            status,
            message: Some(message),
            start: Start::None,
            tilt: TiltOutcome::NotAsked,
            final_fit: FinalFitChoice::NotAsked,
        }
    }

    /// Gain g = ‖**g**‖ (V/T).
    pub fn gain(&self) -> f64 {
        self.gain_vector.norm()
    }

    /// Unit sensitive axis n = **g**/‖**g**‖.
    pub fn axis(&self) -> Vec3 {
        self.gain_vector / self.gain()
    }
}

/// Calibrates every channel; the result has one entry per channel, in input order.
pub fn calibrate(
    model: &dyn CoilField,
    excitations: &[Excitation],
    channels: &[Channel],
    params: &CalibrateParams,
) -> Vec<ChannelResult> {
    // Groups in order of first appearance, so that output order and grouping are deterministic.
    let mut groups: Vec<Vec<usize>> = Vec::new();
    let mut index = std::collections::HashMap::new();
    for (i, c) in channels.iter().enumerate() {
        let key = if params.joint {
            c.sensor.clone()
        } else {
            c.name.clone()
        };
        let g = *index.entry(key).or_insert_with(|| {
            groups.push(Vec::new());
            groups.len() - 1
        });
        groups[g].push(i);
    }
    let setup = group::Setup::new(model, excitations, params);
    let results: Vec<Vec<(usize, ChannelResult)>> = groups
        .par_iter()
        .map(|members| {
            let chans: Vec<&Channel> = members.iter().map(|&i| &channels[i]).collect();
            let out = group::calibrate_group(&setup, &chans);
            members.iter().copied().zip(out).collect()
        })
        .collect();
    let mut flat: Vec<(usize, ChannelResult)> = results.into_iter().flatten().collect();
    flat.sort_by_key(|(i, _)| *i);
    let mut out: Vec<ChannelResult> = flat.into_iter().map(|(_, r)| r).collect();
    flag_uncertain(&mut out, channels, params);
    out
}

/// Marks `poor-fit` every `ok` result whose `sd_pos` is more than
/// [`CalibrateParams::max_sd_ratio`] times the median of the `ok` results' (where at least
/// [`MIN_ARRAY_FOR_SD_CHECK`] have a finite one), naming the ratio and, with known noise, how much
/// noisier than the array's its responses are. Its residual passes its test (the noise it states
/// explains it) and its sd is honest, but an `ok` goes where the sd does not follow
/// (positions.tsv, the exports), and such an estimate is not one to use there.
fn flag_uncertain(results: &mut [ChannelResult], channels: &[Channel], params: &CalibrateParams) {
    let median = |mut v: Vec<f64>| -> f64 {
        v.sort_by(f64::total_cmp);
        let m = v.len() / 2;
        if v.len() % 2 == 1 {
            v[m]
        } else {
            0.5 * (v[m - 1] + v[m])
        }
    };
    let ok = |r: &ChannelResult| r.status == Status::Ok && r.sd_pos.is_finite();
    let sds: Vec<f64> = results.iter().filter(|r| ok(r)).map(|r| r.sd_pos).collect();
    if sds.len() < MIN_ARRAY_FOR_SD_CHECK {
        return;
    }
    let typical = median(sds);
    if typical.is_nan() || typical <= 0.0 {
        return;
    }
    // Each channel's stated noise relative to its responses, √(Σσ² / Σy²), where it states one.
    let relative_noise = |c: &Channel| -> Option<f64> {
        let (mut var, mut pow) = (0.0, 0.0);
        for r in c.responses.iter().filter(|r| r.value.is_finite()) {
            var += r.sd?.powi(2);
            pow += r.value * r.value;
        }
        (pow > 0.0).then(|| (var / pow).sqrt())
    };
    let noises: Vec<f64> = results
        .iter()
        .zip(channels)
        .filter(|(r, _)| ok(r))
        .filter_map(|(_, c)| relative_noise(c))
        .collect();
    let typical_noise = (!noises.is_empty()).then(|| median(noises));
    for (r, c) in results.iter_mut().zip(channels) {
        let ratio = r.sd_pos / typical;
        if !(ok(r) && ratio > params.max_sd_ratio) {
            continue;
        }
        let noise = match (relative_noise(c), typical_noise) {
            (Some(own), Some(t)) if t > 0.0 => format!(
                "its responses' stated noise is {:.1} % of their size, {:.0} times the array's median; ",
                100.0 * own,
                own / t
            ),
            _ => String::new(),
        };
        r.status = Status::PoorFit;
        r.message = Some(format!(
            "its position is far less certain than the rest of the array's: sd_pos {:.2} mm, {ratio:.0} times the \
             median of the ok channels ({:.3} mm; at most {} times accepted); {noise}the numbers are honest to \
             within their sd but too uncertain to use as calibrated: check the sensor and its noise, or record it again",
            r.sd_pos * 1e3,
            typical * 1e3,
            params.max_sd_ratio
        ));
    }
}

/// The group's channels with their single-coil responses only ([`FinalFit::SingleCoils`]), or
/// `None` when those cannot determine the group's parameters (3 for the position, 3 per channel).
pub(super) fn single_coil_channels(
    excitations: &[Excitation],
    channels: &[&Channel],
) -> Option<Vec<Channel>> {
    let out: Vec<Channel> = channels
        .iter()
        .map(|c| Channel {
            responses: c
                .responses
                .iter()
                .filter(|r| r.value.is_finite() && excitations[r.excitation].is_single_coil())
                .cloned()
                .collect(),
            ..(*c).clone()
        })
        .collect();
    let total: usize = out.iter().map(|c| c.responses.len()).sum();
    let enough = out.iter().all(|c| c.responses.len() >= 3) && total > 3 + 3 * out.len();
    enough.then_some(out)
}

/// The coil models' own error as the fits carry it ([`fit`]'s module doc, "Uncertainty"): its
/// covariance structure and each excitation's share u_e of it.
///
/// - A VSH model's [`ModelError`]: u_e = Uᵀ i_e (C = U Uᵀ), the same at every position.
/// - A model that states its coils' relative errors ε_c ([`CoilField::coil_errors`], a geometric
///   model): E[δB_c δB_cᵀ] = ε_c² |B_c(r)|² I₃/3, independent between coils, i.e. the structure
///   C (τ I₃ + W G Wᵀ) with C = I, G = 0, τ = 1/3 and the shares u_ec(r) = i_ec ε_c |B_c(r)|, which
///   depend on the position r the group is fitted at ([`ErrorTerms::at`]).
pub struct ErrorTerms<'a> {
    error: std::borrow::Cow<'a, ModelError>,
    /// VSH: u_e per excitation; relative: ε_c per coil in `relative`.
    shares: Vec<Vec<f64>>,
    relative: Option<&'a [f64]>,
}

impl<'a> ErrorTerms<'a> {
    /// The model's error terms for `excitations`, or `None` when the model states none (a VSH model
    /// without [`ModelError`], a geometric model whose coils are all exact).
    pub fn new(model: &'a dyn CoilField, excitations: &[Excitation]) -> Option<Self> {
        if let Some(err) = model.vsh().and_then(|m| m.error.as_ref()) {
            let factor = fit::ModelErrorFactor::new(err);
            let shares = excitations
                .iter()
                .map(|e| factor.project(&e.currents))
                .collect();
            return Some(ErrorTerms {
                error: std::borrow::Cow::Borrowed(err),
                shares,
                relative: None,
            });
        }
        let eps = model.coil_errors().filter(|e| e.iter().any(|&x| x > 0.0))?;
        let (n, k) = (eps.len(), model.terms());
        Some(ErrorTerms {
            error: std::borrow::Cow::Owned(ModelError {
                covariance: nalgebra::DMatrix::identity(n, n),
                gram_inverse: nalgebra::DMatrix::zeros(k, k),
                cv_nrmse: eps.to_vec(),
                point_share: 1.0 / 3.0,
            }),
            shares: excitations.iter().map(|e| e.currents.clone()).collect(),
            relative: Some(eps),
        })
    }

    /// The error and the excitations' shares u_e for a group at `r` (m).
    pub fn at(
        &self,
        model: &dyn CoilField,
        r: &Vec3,
    ) -> (&ModelError, std::borrow::Cow<'_, [Vec<f64>]>) {
        let Some(eps) = self.relative else {
            return (&self.error, std::borrow::Cow::Borrowed(&self.shares));
        };
        let size: Vec<f64> = (0..eps.len())
            .map(|c| eps[c] * model.coil_field_and_jacobian(c, r).0.norm())
            .collect();
        let shares = self
            .shares
            .iter()
            .map(|i| i.iter().zip(&size).map(|(i, s)| i * s).collect())
            .collect();
        (&self.error, std::borrow::Cow::Owned(shares))
    }
}

/// Why a channel's responses cannot be calibrated, if they cannot: too few, all zero (dead), all the
/// same value (stuck), or several at one largest magnitude (clipped by a saturated output stage).
fn channel_fault(usable: &[&Response]) -> Option<String> {
    if usable.len() < 6 {
        return Some(format!(
            "{} usable responses; at least 6 are needed for 3 position and 3 gain parameters",
            usable.len()
        ));
    }
    if usable.iter().all(|r| r.value == 0.0) {
        return Some("every response is zero (dead channel?)".into());
    }
    let first = usable[0].value;
    if usable.iter().all(|r| r.value == first) {
        return Some(format!("every response is {first} (stuck output?)"));
    }
    let peak = usable.iter().map(|r| r.value.abs()).fold(0.0, f64::max);
    let at_peak = usable
        .iter()
        .filter(|r| (r.value.abs() - peak).abs() <= 1e-9 * peak)
        .count();
    if at_peak >= 3 {
        return Some(format!(
            "{at_peak} responses have the same largest magnitude {peak:e} (clipped: saturated output?)"
        ));
    }
    None
}

/// The observations of a group of channels as the fit weighs them ([`fit`]'s module doc): the
/// group's excitation table, one `Observation` per finite response, and whether the weights are
/// 1/σ of known standard errors. Shared by [`group::calibrate_group`] and the linearized
/// leave-one-out of [`robust`], which needs the fit's Jacobian and residuals at its estimate.
#[derive(Clone)]
pub(crate) struct GroupData {
    /// Term rows of the group's excitations, `row_excitation.len() × model.terms()`.
    pub table: Vec<f64>,
    /// The weighted observations.
    pub observations: Vec<Observation>,
    /// Per row of the table, its index in the excitation list.
    pub row_excitation: Vec<usize>,
    /// Whether every response has a known standard error (the weights are then 1/σ).
    pub known_noise: bool,
}

/// Whether every finite response of `c` has a known standard error.
pub(crate) fn known_noise(c: &Channel) -> bool {
    c.responses
        .iter()
        .filter(|r| r.value.is_finite())
        .all(|r| r.sd.is_some_and(|s| s > 0.0))
}

impl GroupData {
    /// The data of `channels` (all active: not excluded, usable).
    pub fn new(excitations: &[Excitation], channels: &[&Channel]) -> Self {
        let known_noise = channels.iter().all(|c| known_noise(c));
        // Per excitation: its row in the table once it has one, and whether it is a single coil
        // (found once, not once per response).
        let mut row_of: Vec<Option<usize>> = vec![None; excitations.len()];
        let single: Vec<bool> = excitations.iter().map(Excitation::is_single_coil).collect();
        let (mut table, mut observations, mut row_excitation) =
            (Vec::new(), Vec::new(), Vec::new());
        for (c, ch) in channels.iter().enumerate() {
            let usable: Vec<&Response> = ch
                .responses
                .iter()
                .filter(|r| r.value.is_finite())
                .collect();
            // Without known noise, each response is weighted by the RMS size of its kind (single
            // coils in V/A, designed excitations in V: different quantities), so that a relative noise
            // common to all responses gives weighted residuals of one variance.
            let norm_of = |kind: bool| {
                let (sum, n) = usable
                    .iter()
                    .filter(|r| single[r.excitation] == kind)
                    .fold((0.0, 0usize), |(s, n), r| (s + r.value * r.value, n + 1));
                (sum / n.max(1) as f64).sqrt()
            };
            let norms = [norm_of(false), norm_of(true)];
            for r in usable {
                let row = *row_of[r.excitation].get_or_insert_with(|| {
                    table.extend_from_slice(&excitations[r.excitation].beta);
                    row_excitation.push(r.excitation);
                    row_excitation.len() - 1
                });
                let norm = norms[single[r.excitation] as usize];
                observations.push(Observation {
                    channel: c,
                    excitation: row,
                    y: r.value,
                    weight: if known_noise {
                        1.0 / r.sd.unwrap_or(1.0)
                    } else if norm > 0.0 {
                        1.0 / norm
                    } else {
                        1.0
                    },
                });
            }
        }
        GroupData {
            table,
            observations,
            row_excitation,
            known_noise,
        }
    }

    /// The designed excitations' tilt of the group at the start `position`, `gains` (`TiltSpec`:
    /// its designed rows, tangents ⊥ the start gains, and with `gain` the part along the axis too),
    /// or why it cannot be fitted: no designed or no single-coil response among the fit's, or a
    /// Jacobian with the tilt (as it will be fitted, gain part included) that loses rank at the start
    /// (designed fields that do not span the directions ⊥ an axis, or with `gain` all three).
    pub fn tilt_spec(
        &self,
        model: &dyn CoilField,
        excitations: &[Excitation],
        position: Vec3,
        gains: &[Vec3],
        gain: bool,
    ) -> Result<TiltSpec, String> {
        let rows: Vec<bool> = self
            .row_excitation
            .iter()
            .map(|&e| !excitations[e].is_single_coil())
            .collect();
        let designed = self
            .observations
            .iter()
            .filter(|o| rows[o.excitation])
            .count();
        if designed == 0 {
            return Err("the fit has no designed-excitation response to tilt".into());
        }
        if designed == self.observations.len() {
            return Err(
                "the fit has no single-coil response: a tilt of every response is the gain's own"
                    .into(),
            );
        }
        let mut spec = TiltSpec::new(rows, gains);
        spec.gain = gain;
        let zeros = vec![Vec3::zeros(); gains.len()];
        let (rank, p) = GroupProblem::with_tilt(
            model,
            &self.table,
            &self.observations,
            position,
            gains,
            &spec,
            &zeros,
        )
        .rank();
        if rank < p {
            return Err(format!(
                "the designed responses cannot determine the tilt: the fit's Jacobian with it has rank {rank} of {p}"
            ));
        }
        Ok(spec)
    }

    /// The designed excitations' tilt of calibrated `results` (one per channel of the group), if
    /// every one of them has one ([`TiltOutcome::Fitted`]): the spec and the tilts, to rebuild the
    /// group's problem at its estimate (`GroupProblem::with_tilt`).
    pub fn fitted_tilt(
        &self,
        excitations: &[Excitation],
        results: &[&ChannelResult],
    ) -> Option<(TiltSpec, Vec<Vec3>)> {
        let fitted: Vec<([Vec3; 2], Vec3, bool)> = results
            .iter()
            .map(|r| match r.tilt {
                TiltOutcome::Fitted {
                    tilt, basis, gain, ..
                } => Some((basis, tilt, gain)),
                _ => None,
            })
            .collect::<Option<Vec<_>>>()?;
        let gain = fitted.iter().any(|f| f.2);
        let (basis, tilts): (Vec<[Vec3; 2]>, Vec<Vec3>) =
            fitted.into_iter().map(|(b, t, _)| (b, t)).unzip();
        let rows = self
            .row_excitation
            .iter()
            .map(|&e| !excitations[e].is_single_coil())
            .collect();
        Some((TiltSpec { rows, basis, gain }, tilts))
    }

    /// The group's problem at the estimate `position` (m), `gains` (V/T, one per channel).
    pub fn problem<'a>(
        &'a self,
        model: &'a dyn CoilField,
        position: Vec3,
        gains: &[Vec3],
    ) -> GroupProblem<'a> {
        GroupProblem::new(model, &self.table, &self.observations, position, gains)
    }
}
