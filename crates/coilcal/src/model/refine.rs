//! Placement refinement: the pose error of every mapping placement, estimated jointly with the VSH
//! coefficients (`coilcal fit-model --refine-placements`).
//!
//! ## The problem
//!
//! The readings of a mapping that share a `placement` came from one rigid reference magnetometer at one
//! pose. The mapping records the *nominal* pose (the jig's); the true one is off by a small rigid motion,
//! about a millimetre and a degree in a hand-placed lab, and a fit at the nominal poses absorbs that
//! error into the coil models. Placement p, with nominal reading positions x⁰_k and axes n⁰_k (k ∈ p)
//! and centre c_p = mean_k x⁰_k, is given a correction (t_p, ω_p), a translation and a rotation vector
//! (R_p = exp(\[ω_p\]×), rotating about c_p):
//!
//! x_k = c_p + t_p + R_p (x⁰_k − c_p),   n_k = R_p n⁰_k.
//!
//! With θ all the corrections and S(θ) the mapping matrix at the corrected poses (S_kj = n_k·w_j(x_k − o)),
//! the coefficients of every coil are linear given θ, and θ minimises
//!
//! Φ(θ) = ‖W (M − S(θ) B̂(θ))‖²_F / s² + Σ_p (|t_p|²/σ_t² + |ω_p|²/σ_ω²),   B̂(θ) = S(θ)⁺ M,
//!
//! M the readings × coils mapping, W = diag(1/rms_c) per coil (every coil is driven to the same peak
//! field, so the reading noise relative to a coil's field is alike), σ_t, σ_ω the prior sd of a
//! correction (`--pose-prior`), and s² the residual variance, re-estimated after every accepted step as
//! RSS / (N − K·C − 6(P − 1)) (N = M·C data, K coefficients per coil, C coils, P placements; less
//! 6E − 7 more with `--refine-sensor`, below).
//!
//! ## Variable projection
//!
//! The residual is R(θ) = (I − P(θ)) W M with P = U Uᵀ the projector on the range of S (U from its
//! SVD). Kaufman's approximation of its Jacobian is ∂R/∂θ_i ≈ −(I − P) D_i, D_i = (∂S/∂θ_i) B̂ W, where
//! ∂S/∂θ_i is nonzero only in the rows of θ_i's placement: with the corrections applied as left
//! increments (t ← t + δt, R ← exp(\[δω\]×) R), d_k = R_p (x⁰_k − c_p) and J_j = ∇w_j (symmetric),
//!
//! ∂(n_k·w_j)/∂δt = J_j n_k,   ∂(n_k·w_j)/∂δω = n_k × w_j + d_k × (J_j n_k).
//!
//! The Gauss–Newton matrix is then (JᵀJ)_ij = ⟨D_i, D_j⟩ − ⟨UᵀD_i, UᵀD_j⟩ (the first term only within
//! a placement, 6 × 6 blocks) and the gradient Jᵀr = −⟨D_i, R⟩, each UᵀD_i from three rows: nothing of
//! size N × 6P is ever formed. The step solves (JᵀJ/s² + Λ + μ diag) δ = −(Jᵀr/s² + Λθ)
//! (Levenberg–Marquardt, Λ the prior's precision, parameters scaled by their prior sd), accepted only
//! if Φ falls (exactly evaluated, with B̂ refitted).
//!
//! ## The gauge
//!
//! The regular solid harmonics to degree lmax are polynomials, closed under translation, rotation and
//! dilation about the origin, so one rigid motion of every placement is absorbed exactly by the
//! coefficients: six directions of θ that the data cannot see. A dilation x ↦ o + (1 + s)(x − o) is
//! nearly one more: as poses, t_p = s (c_p − o), and only the probe's own size (its readings' spread
//! within a placement, a few cm) tells it from a rigid placement, so any systematic error of the
//! probe (its elements' offsets) would move it freely. The rigid gauge is fixed either by holding a
//! reference placement at its nominal pose (`--reference-placement`), or by mean_p t_p = 0 and
//! mean_p ω_p = 0 (the default: the frame stays that of the nominal poses on average); and in both,
//! the scale by Σ_p (c_p − c̄)·t_p = 0 (no net dilation about the centroid c̄ of the placements: the
//! jig's nominal scale is kept; with Σ_p (c_p − c̄) = 0 a common translation leaves it unchanged, so it
//! does not fight the rigid gauge). The
//! constraints are imposed on each step by Lagrange multipliers (first order in ω).
//!
//! ## The frame's pose
//!
//! The rigid gauge leaves the frame's own pose unknown: under the mean gauge the true placements'
//! mean correction (T, Ω), their mean translation and rotation about c̄, is set to zero, so every
//! position found with the model is off by T + Ω × (r − c̄) and every axis turned by Ω, the same
//! for every sensor; with a reference placement held, by that placement's own pose error about its
//! centre. The placements' pose errors per axis are estimated from the refinement itself, σ̂_t² =
//! mean_p (|t̂_p|²/3 + sd(t_p)²) (the spread of the corrections plus their posterior variance:
//! Var t = Var E[t | data] + E Var[t | data]) and σ̂_ω² likewise, so that T and Ω have sd σ̂/√P
//! per axis under the mean gauge (σ̂ with a reference placement; [`RefineReport::frame_sd`]).
//! With the probe's elements refined, their common offset δ̄ is a translation F_p δ̄ of every
//! placement (below), which the poses absorb: the frame is off by M δ̄ besides, M = mean_p F_p
//! (the held placement's F_p with a reference), and δ̄ has sd σ̂_e/√E per axis, σ̂_e² =
//! Σ_e (|δ̂_e|²/3 + sd(δ_e)²)/(E − 1) the elements' estimated spread (their mean is the gauge's
//! zero); T's sd per axis takes (σ̂_e²/E) ‖M‖²_F/3 more. (On the simulated paper lab the probe's
//! rotations about one axis cancel M δ̄ in the other two: the OPM array sits 0.1–0.3 mm off along
//! that axis after refinement, the bulk of its error.) A calibration with the model adds σ_T² +
//! (2/3) σ_Ω² |r − c̄|² to `sd_pos`² and 2 σ_Ω² to `sd_angle`²
//! ([`crate::calibrate::add_frame_pose`]).
//!
//! The jig's scale is then the frame's, and the true placements' own net dilation against it,
//! which no reading can tell, is an error of every position found with the model: a dilation of
//! the calibrated array, which a rigid alignment leaves. [`RefineReport::scale_sd`] gives its sd for
//! the spreads σ̂_t and σ̂_e (0.1–0.23 % on the simulated paper lab: 0.05–0.12 mm at 5 cm from the
//! centre).
//!
//! ## The reference magnetometer's elements (`--refine-sensor`)
//!
//! A triaxial fluxgate's three elements sit a few cm apart, each with its own small offset from its
//! nominal place, an axis a little off orthogonal, and a gain a little off nominal; the same in every
//! placement. With `--refine-sensor` these are estimated with the poses. Element e is the e-th
//! reading of every placement (the mapping must list them in the same order); the probe frame is the
//! first placement's orientation (its reading axes, for a triaxial probe), F_p the rotation from it to
//! placement p's nominal orientation (found by a rigid fit of the probe's nominal geometry, which
//! must agree in every placement), a_e and o_e the nominal axis and offset in that frame, b_e1, b_e2
//! two unit tangents ⊥ a_e. Per element: an offset δ_e (probe frame), tilts u_e = (u₁, u₂) and a
//! relative gain γ_e, so that
//!
//! x_k = c_p + t_p + R_p (x⁰_k − c_p + F_p δ_e),   n_k = R_p normalise(n⁰_k + F_p (ñ_e − a_e)),
//! ñ_e = normalise(a_e + u₁ b_e1 + u₂ b_e2),   m̃_kc = m_kc / (1 + γ_e):
//!
//! the readings are divided by the element's gain (the corrected mapping holds those values). The
//! derivatives (D of prediction − corrected reading, as above; B = Σ_j w_j β_j, G = Σ_j J_j β_j):
//!
//! ∂/∂δ_e = (R_p F_p)ᵀ G n_k,   ∂/∂u_i = (R_p ∂n/∂u_i)·B,   ∂/∂γ_e = m_kc / (1 + γ_e)²,
//!
//! the last exact (the data depend on γ, the projector does not). Three combinations are exactly
//! those of other unknowns and are fixed by gauge constraints on the sensor parameters:
//! - a common offset of all elements is a translation R_p F_p δ of every placement: Σ_e δ_e = 0
//!   (the probe's origin is its elements' centroid);
//! - a common rotation of the probe's elements is a rotation of every placement: the axes' tilts have
//!   no common rotation, Σ_e Σ_i (b_ei·(ê_m × a_e)) u_ei = 0 for m = x, y, z (what is left is the
//!   axes' non-orthogonality; the offsets' rotational part follows from the poses);
//! - a common gain is the scale of every coil's coefficients: Σ_e γ_e = 0. The mapping cannot give
//!   the probe's absolute gain; its mean gain error stays in the coil models, as without refinement.
//!
//! That leaves 6E − 7 element parameters (11 for a triaxial probe), each with a Gaussian prior
//! (`--sensor-prior`: offset, tilt, gain sd). Their identifiability is judged marginally: the
//! information matrix with the poses profiled out (Schur complement of the pose block, pose prior
//! included), restricted to the gauge-free directions; a direction whose data information is below
//! its prior's is reported ([`SensorReport::prior_dominated`]), and the marginal posterior sds come
//! from its inverse. The element spacing (a dilation of the probe alone) is seen only through the
//! field's variation over the probe, the weakest of them.
//!
//! ## Identifiability
//!
//! Refused when the data cannot hold the unknowns: N ≤ K·C + 6(P − 1). Otherwise, per placement, the
//! 6 × 6 block of JᵀJ/s² (the information its own readings give on its pose, the coefficients profiled)
//! is compared with the prior's (1 in scaled units): a direction whose data information is below the
//! prior's rests on the prior, and is counted and reported ([`RefineReport::prior_dominated`]). The
//! posterior sd of a correction is the square root of the diagonal of that block's inverse (prior
//! included), conditional on the other placements.
//!
//! ## Over-fitting
//!
//! [`RefineReport::cv_nrmse_before`] and [`RefineReport::cv_nrmse_after`] hold out whole placements
//! (the folds of [`super::cross_validate`]), fit the rest without and with refinement (and sensor
//! refinement, whose element corrections are then applied to the held-out readings), and score each
//! held-out placement after refitting *its own pose* to the fold's model, the coefficients held
//! (Levenberg–Marquardt on its six parameters with the same prior, the residual variance of the
//! fold's fit): the error of a model at a new placement whose pose is found as the refinement finds
//! it, without the held-out placement's own pose error, which would otherwise dominate. Refinement
//! that over-fits shows as an `after` above the `before`; a model that over-fits the mapping (lmax
//! too high for the readings) as a held-out error far above the in-sample one: more than
//! [`OVERFIT_RATIO`] times [`RefineReport::expected_held_out`], what an honest fit of this size
//! would give (in-sample nRMSE × √((N + U_m − 6P)/(N − U)), U all unknowns, U_m the model's own).

use nalgebra::{DMatrix, DVector, Rotation3};

use super::{fit, fit_core, folds_of, mean, scaled_system, FitParams, FitReport, Model};
use crate::num::fmt_num;
use crate::types::Mapping;
use crate::types::ModelRefinementInfo;
use crate::vsh::Basis;
use crate::{Error, Mat3, Vec3};

/// Options of [`refine`].
#[derive(Clone, Debug)]
pub struct RefineParams {
    /// Highest VSH degree.
    pub lmax: usize,
    /// Expansion origin; the mean of the nominal reading positions when `None`.
    pub origin: Option<Vec3>,
    /// Prior sd of each placement's translation (m, RMS length of the 3-vector / √3 per axis).
    pub prior_position: f64,
    /// Prior sd of each placement's rotation (rad, per axis of the rotation vector).
    pub prior_angle: f64,
    /// Hold this placement at its nominal pose (gauge); `None`: mean correction zero.
    pub reference: Option<String>,
    /// Most Levenberg–Marquardt iterations.
    pub max_iterations: usize,
    /// Cross-validation folds over placements (0: none).
    pub folds: usize,
    /// Also estimate the reference magnetometer's own element offsets, axes and gains, with this
    /// prior (`--refine-sensor`); `None`: the probe is taken as nominal.
    pub sensor: Option<SensorPrior>,
}

/// Prior sds of the reference magnetometer's element corrections (`--sensor-prior`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SensorPrior {
    /// Of each element's position offset (m, per axis).
    pub position: f64,
    /// Of each element's axis tilt (rad, per tangent direction).
    pub angle: f64,
    /// Of each element's relative gain.
    pub gain: f64,
}

impl Default for SensorPrior {
    fn default() -> Self {
        SensorPrior {
            position: 1e-3,
            angle: 1f64.to_radians(),
            gain: 0.01,
        }
    }
}

/// The estimated geometry of one element of the reference magnetometer (`--refine-sensor`), in the
/// probe frame ([`SensorReport::frame`]).
#[derive(Clone, Debug, PartialEq)]
pub struct ElementCorrection {
    /// 1-based: the element is this reading of every placement.
    pub element: usize,
    /// Nominal position relative to the placement centre (m).
    pub nominal_offset: Vec3,
    /// Correction δ_e of the position (m); the elements' mean correction is 0 (gauge).
    pub offset: Vec3,
    /// Nominal axis (unit).
    pub nominal_axis: Vec3,
    /// Corrected axis (unit); the axes have no common rotation from the nominal ones (gauge).
    pub axis: Vec3,
    /// Relative gain correction γ_e: the element reads (1 + γ_e) times the nominal gain's
    /// reading; the elements' mean is 0 (gauge: a common gain is the coil models' scale).
    pub gain: f64,
    /// Marginal posterior sd of the offset, RMS per axis (m).
    pub sd_offset: f64,
    /// Marginal posterior sd of the tilt, RMS per tangent direction (rad).
    pub sd_tilt: f64,
    /// Marginal posterior sd of the gain correction.
    pub sd_gain: f64,
}

/// What [`refine`] found about the reference magnetometer (`--refine-sensor`).
#[derive(Clone, Debug, PartialEq)]
pub struct SensorReport {
    /// Per element.
    pub elements: Vec<ElementCorrection>,
    /// The probe frame: its axes in mapping coordinates at the first placement's nominal pose (the
    /// columns; that placement's reading axes for a triaxial probe, else the identity).
    pub frame: Mat3,
    /// Element parameters the gauge leaves (6 per element less 7).
    pub identifiable: usize,
    /// Of those, the directions whose data information (poses profiled out) is below the prior's.
    pub prior_dominated: usize,
}

impl Default for RefineParams {
    fn default() -> Self {
        RefineParams {
            lmax: 5,
            origin: None,
            prior_position: 1e-3,
            prior_angle: 1f64.to_radians(),
            reference: None,
            max_iterations: 50,
            folds: 10,
            sensor: None,
        }
    }
}

/// The estimated pose correction of one placement.
#[derive(Clone, Debug, PartialEq)]
pub struct PoseCorrection {
    /// The placement's name (`placement` column).
    pub placement: String,
    /// Its readings.
    pub readings: usize,
    /// The centre of rotation c_p: the mean of its nominal reading positions (m).
    pub centre: Vec3,
    /// Translation t_p (m).
    pub translation: Vec3,
    /// Rotation vector ω_p (rad): axis times angle, about `centre`.
    pub rotation: Vec3,
    /// Posterior sd of the translation, RMS per axis (m); 0 for a held reference placement.
    pub sd_translation: f64,
    /// Posterior sd of the rotation, RMS per axis (rad); 0 for a held reference placement.
    pub sd_rotation: f64,
    /// ‖residual‖/‖readings‖ of the placement's readings (weighted) at the nominal pose.
    pub residual_before: f64,
    /// The same at the corrected pose.
    pub residual_after: f64,
}

/// What [`refine`] found.
#[derive(Clone, Debug)]
pub struct RefineReport {
    /// One correction per placement, in order of first appearance in the mapping.
    pub corrections: Vec<PoseCorrection>,
    /// The reference magnetometer's element corrections, with `--refine-sensor`.
    pub sensor: Option<SensorReport>,
    /// Per coil, the nRMSE of the fit at the nominal poses.
    pub nrmse_before: Vec<f64>,
    /// Per coil, the nRMSE of the fit at the corrected poses.
    pub nrmse_after: Vec<f64>,
    /// Pooled held-out nRMSE (placements held out, predicted at their nominal poses) of the
    /// unrefined fit; `None` without cross-validation.
    pub cv_nrmse_before: Option<f64>,
    /// The same for the refined fit.
    pub cv_nrmse_after: Option<f64>,
    /// Iterations taken.
    pub iterations: usize,
    /// Whether the iteration converged (step below a thousandth of the prior sd).
    pub converged: bool,
    /// Pose directions (of 6 per placement) whose data information is below the prior's.
    pub prior_dominated: usize,
    /// RMS translation correction (m, 3-D length).
    pub rms_translation: f64,
    /// RMS rotation correction (rad, angle).
    pub rms_rotation: f64,
    /// Relative sd of the refined frame's scale (module doc, "The gauge"): no reading can tell a
    /// dilation of every placement, so the frame keeps the nominal jig's scale, and translation
    /// errors of size σ̂_t (per axis, as the refinement estimates them: module doc, "The frame's
    /// pose") leave the true placements dilated against it by ε, ε = Σ_p a_p·t_p / Σ_p |a_p|²
    /// (a_p = c_p − c̄), sd(ε)² = σ̂_t² / Σ_p |a_p|²; with the probe's elements refined a common
    /// offset δ̄ of its E elements (sd σ̂_e/√E per axis, σ̂_e their estimated spread) moves placement
    /// p by F_p δ̄ and adds (σ̂_e/√E)² |Σ_p F_pᵀ a_p|² / (Σ_p |a_p|²)². A position found with the
    /// model is uncertain by sd(ε) times its distance from c̄ along that line, the same dilation for
    /// every sensor (a rigid alignment does not take it out). Checked against 40 simulated paper
    /// labs' own dilation (`tests/refine.rs`).
    pub scale_sd: f64,
    /// The centre c̄ of that dilation: the mean of the placements' nominal centres (m).
    pub scale_centre: Vec3,
    /// The frame's rigid pose, which no reading can tell (module doc, "The frame's pose"): sd per
    /// axis of its translation (m) and of its rotation (rad) about [`RefineReport::frame_centre`].
    pub frame_sd: [f64; 2],
    /// The centre of the frame's rotation (m): c̄ for the mean gauge, the reference placement's centre
    /// when one is held.
    pub frame_centre: Vec3,
    /// The gauge: the reference placement held, or `None` for mean correction zero.
    pub reference: Option<String>,
    /// Warnings for the user (prior-dominated directions, no convergence, over-fitting).
    pub warnings: Vec<String>,
    /// Data and unknowns of the refined fit (N = readings × coils; coefficients, poses less the
    /// gauge, and element parameters less theirs).
    pub data: usize,
    /// See `data`.
    pub unknowns: usize,
    /// Whether the cross-validated error shows over-fitting ([`OVERFIT_RATIO`]); false without it.
    pub over_fitted: bool,
}

impl RefineReport {
    /// The held-out nRMSE an honest fit of this size would show (module docs: Over-fitting): with
    /// σ² = RSS/(N − U) from the in-sample fit, a held-out reading's prediction error has variance
    /// σ²(1 + leverage), the leverages of the model's own unknowns U_m (coefficients and element
    /// parameters, not the training poses) summing to U_m, and refitting each of the P held-out poses
    /// takes 6 degrees of freedom: RSS_held ≈ σ²(N + U_m − 6P).
    pub fn expected_held_out(&self) -> f64 {
        let n = self.data as f64;
        let p = self.corrections.len() as f64;
        let u = self.unknowns as f64;
        let um = u - 6.0 * (p - 1.0);
        pooled(&self.nrmse_after) * ((n + um - 6.0 * p).max(0.0) / (n - u).max(1.0)).sqrt()
    }

    /// The `fit.refinement` record of `model.json` for this refinement made with `params`.
    pub fn to_info(&self, params: &RefineParams) -> ModelRefinementInfo {
        ModelRefinementInfo {
            placements: self.corrections.len(),
            prior_position: params.prior_position,
            prior_angle: params.prior_angle,
            reference: self.reference.clone(),
            rms_translation: self.rms_translation,
            rms_rotation: self.rms_rotation,
            scale_sd: Some(self.scale_sd),
            scale_centre: Some([
                self.scale_centre.x,
                self.scale_centre.y,
                self.scale_centre.z,
            ]),
            frame_sd: Some(self.frame_sd),
            frame_centre: Some([
                self.frame_centre.x,
                self.frame_centre.y,
                self.frame_centre.z,
            ]),
            nrmse_before: self.nrmse_before.clone(),
            cv_nrmse_before: self.cv_nrmse_before,
            cv_nrmse_after: self.cv_nrmse_after,
            prior_dominated: self.prior_dominated,
        }
    }
}

/// The header and rows of the corrections table (`placements.tsv`, FORMATS.md; SI units).
pub fn correction_table(corrections: &[PoseCorrection]) -> (Vec<String>, Vec<Vec<String>>) {
    let header = crate::schema::header(&crate::schema::PLACEMENTS_COLUMNS);
    let rows = corrections
        .iter()
        .map(|c| {
            let mut row = vec![c.placement.clone(), c.readings.to_string()];
            row.extend(
                c.centre
                    .iter()
                    .chain(c.translation.iter())
                    .chain(c.rotation.iter())
                    .map(|x| fmt_num(*x)),
            );
            row.extend(
                [
                    c.translation.norm(),
                    c.rotation.norm(),
                    c.sd_translation,
                    c.sd_rotation,
                    c.residual_before,
                    c.residual_after,
                ]
                .map(fmt_num),
            );
            row
        })
        .collect();
    (header, rows)
}

/// The header and rows of the sensor table (`sensor.tsv`, FORMATS.md; SI units, probe frame).
pub fn sensor_table(sensor: &SensorReport) -> (Vec<String>, Vec<Vec<String>>) {
    let header = crate::schema::header(&crate::schema::SENSOR_COLUMNS);
    let rows = sensor
        .elements
        .iter()
        .map(|e| {
            let mut row = vec![e.element.to_string()];
            row.extend(
                e.nominal_offset
                    .iter()
                    .chain(e.offset.iter())
                    .chain(e.nominal_axis.iter())
                    .chain(e.axis.iter())
                    .map(|x| fmt_num(*x)),
            );
            let tilt = e.axis.dot(&e.nominal_axis).clamp(-1.0, 1.0).acos();
            row.extend([tilt, e.gain, e.sd_offset, e.sd_tilt, e.sd_gain].map(fmt_num));
            row
        })
        .collect();
    (header, rows)
}

/// A refined fit whose held-out error (poses refitted) exceeds its in-sample error, degrees of
/// freedom allowed for, by more than this factor over-fits the mapping (module docs: Over-fitting).
pub const OVERFIT_RATIO: f64 = 2.0;

/// RMS over coils.
fn pooled(v: &[f64]) -> f64 {
    (v.iter().map(|x| x * x).sum::<f64>() / v.len().max(1) as f64).sqrt()
}

/// Refines the placements of `mapping` and fits the coil models at the corrected poses.
///
/// Returns the model (fitted by [`super::fit`] to the corrected mapping, with its error estimate),
/// its fit report, the corrected mapping, and the refinement report.
///
/// # Errors
/// [`Error::InvalidOption`] for a mapping without placements, bad priors or an unknown reference;
/// [`Error::NotEnoughData`] when the readings cannot determine the coefficients and 6 pose parameters
/// per placement; the errors of [`super::fit`].
pub fn refine(
    mapping: &Mapping,
    params: &RefineParams,
) -> Result<(Model, FitReport, Mapping, RefineReport), Error> {
    let origin = params.origin.unwrap_or_else(|| mean(&mapping.positions));
    let mut report = refine_poses(mapping, params, origin)?;
    let corrected =
        corrected_mapping_with_sensor(mapping, &report.corrections, report.sensor.as_ref())?;
    let (model, fit_report) = fit(
        &corrected,
        &FitParams {
            lmax: params.lmax,
            origin: Some(origin),
        },
    )?;
    if params.folds >= 2 {
        let (before, after) = cross_validate_refinement(mapping, params, origin)?;
        report.cv_nrmse_before = Some(before);
        report.cv_nrmse_after = Some(after);
        if after > before {
            report.warnings.push(format!(
                "the refined models predict held-out placements (their poses refitted) worse than the \
                 unrefined ones ({:.3} % against {:.3} %): the refinement over-fits (tighten the pose prior or map \
                 more placements){}",
                after * 100.0,
                before * 100.0,
                if params.reference.is_some() {
                    ", or the held reference placement's own pose error moves the frame off the nominal \
                     one (the mean gauge, without a reference placement, does not)"
                } else {
                    ""
                }
            ));
        }
        let ratio = after / report.expected_held_out();
        report.over_fitted = ratio > OVERFIT_RATIO;
        if report.over_fitted {
            report.warnings.push(format!(
                "the refined models predict held-out placements (their poses refitted) {ratio:.1} times worse \
                 than an honest fit of this size would (held-out {:.3} % against in-sample {:.3} %): the model \
                 over-fits the mapping; lower lmax or map more placements",
                after * 100.0,
                pooled(&report.nrmse_after) * 100.0
            ));
        }
    }
    Ok((model, fit_report, corrected, report))
}

/// The mapping with every placement's readings moved to its corrected pose.
///
/// # Errors
/// [`Error::Inconsistent`] if the mapping has no placements or a correction names an unknown one.
pub fn corrected_mapping(
    mapping: &Mapping,
    corrections: &[PoseCorrection],
) -> Result<Mapping, Error> {
    corrected_mapping_with_sensor(mapping, corrections, None)
}

/// The mapping with every placement's readings moved to its corrected pose and, with `sensor`,
/// every element's reading moved by its offset, its axis turned to the corrected one, and its value
/// divided by its relative gain 1 + γ_e.
///
/// # Errors
/// [`Error::Inconsistent`] if the mapping has no placements or a correction names an unknown one;
/// [`Error::InvalidOption`] if `sensor` is given and the placements are not one probe.
pub fn corrected_mapping_with_sensor(
    mapping: &Mapping,
    corrections: &[PoseCorrection],
    sensor: Option<&SensorReport>,
) -> Result<Mapping, Error> {
    let groups = placements(mapping)?;
    let poses = groups
        .iter()
        .map(|g| {
            let c = corrections
                .iter()
                .find(|c| c.placement == g.name)
                .ok_or_else(|| {
                    Error::Inconsistent(format!("no correction for placement `{}`", g.name))
                })?;
            Ok(Pose {
                t: c.translation,
                r: Rotation3::new(c.rotation),
            })
        })
        .collect::<Result<Vec<Pose>, Error>>()?;
    let probe = match sensor {
        None => None,
        Some(report) => {
            let probe = probe_geometry(mapping, &groups)?;
            if report.elements.len() != probe.elements() {
                return Err(Error::Inconsistent(format!(
                    "the sensor corrections are for {} elements but the mapping's placements have {}",
                    report.elements.len(),
                    probe.elements()
                )));
            }
            // The tilt parameters of a corrected axis ñ: u_i = b_i·ñ / a·ñ.
            let params = SensorParams {
                offset: report.elements.iter().map(|e| e.offset).collect(),
                tilt: report
                    .elements
                    .iter()
                    .enumerate()
                    .map(|(e, c)| {
                        let along = probe.axes[e].dot(&c.axis);
                        [0, 1].map(|i| probe.tangents[e][i].dot(&c.axis) / along)
                    })
                    .collect(),
                gain: report.elements.iter().map(|e| e.gain).collect(),
            };
            Some((probe, params))
        }
    };
    Ok(apply_corrections(
        mapping,
        &groups,
        &poses,
        probe.as_ref().map(|(g, s)| (g, s)),
    ))
}

/// One placement: its name, centre (mean nominal position) and readings.
#[derive(Clone, Debug)]
pub(crate) struct Group {
    pub(crate) name: String,
    pub(crate) centre: Vec3,
    pub(crate) readings: Vec<usize>,
}

/// The placements' centroid c̄ and each placement's arm a_p = c_p − c̄ from it (the gauge's no net
/// dilation, and the frame's scale, [`RefineReport::scale_sd`], are about c̄).
pub(crate) fn arms(groups: &[Group]) -> (Vec3, Vec<Vec3>) {
    let centroid = groups.iter().map(|g| g.centre).sum::<Vec3>() / groups.len() as f64;
    (
        centroid,
        groups.iter().map(|g| g.centre - centroid).collect(),
    )
}

/// The placements of a mapping, in order of first appearance.
pub(crate) fn placements(mapping: &Mapping) -> Result<Vec<Group>, Error> {
    let names = mapping.placements.as_ref().ok_or_else(|| {
        Error::InvalidOption(
            "placement refinement needs the mapping's `placement` column (which readings came from \
             one pose of the reference magnetometer); add it or fit without placement refinement"
                .into(),
        )
    })?;
    let mut groups: Vec<Group> = Vec::new();
    let mut index = std::collections::HashMap::new();
    for (k, name) in names.iter().enumerate() {
        let g = *index.entry(name.clone()).or_insert_with(|| {
            groups.push(Group {
                name: name.clone(),
                centre: Vec3::zeros(),
                readings: Vec::new(),
            });
            groups.len() - 1
        });
        groups[g].readings.push(k);
    }
    for g in &mut groups {
        g.centre = g
            .readings
            .iter()
            .map(|&k| mapping.positions[k])
            .sum::<Vec3>()
            / g.readings.len() as f64;
    }
    Ok(groups)
}

/// The net dilation ε of other positions of a mapping's readings (`positions`, in order: the true
/// ones of a simulated lab, say) against the mapping's nominal ones, the one a refinement cannot see
/// ([`RefineReport::scale_sd`] is its sd): ε = Σ_p a_p·t_p / Σ_p |a_p|², t_p the shift of placement
/// p's readings' centroid from the nominal one, a_p the nominal centroid's arm from the placements'
/// mean (the refinement's own placements and arms).
///
/// # Errors
/// [`Error::InvalidOption`] without placements; [`Error::Inconsistent`] when `positions` is not one
/// per reading.
pub fn placement_dilation(mapping: &Mapping, positions: &[Vec3]) -> Result<f64, Error> {
    if positions.len() != mapping.positions.len() {
        return Err(Error::Inconsistent(format!(
            "placement_dilation: {} readings, {} other positions",
            mapping.positions.len(),
            positions.len()
        )));
    }
    let groups = placements(mapping)?;
    let (_, arms) = arms(&groups);
    let (num, den) = groups.iter().zip(&arms).fold((0.0, 0.0), |(n, d), (g, a)| {
        let other =
            g.readings.iter().map(|&k| positions[k]).sum::<Vec3>() / g.readings.len() as f64;
        (n + a.dot(&(other - g.centre)), d + a.norm_squared())
    });
    Ok(num / den)
}

/// A rigid correction: translation and rotation about a placement's centre.
#[derive(Clone, Copy, Debug)]
struct Pose {
    t: Vec3,
    r: Rotation3<f64>,
}

impl Pose {
    fn identity() -> Self {
        Pose {
            t: Vec3::zeros(),
            r: Rotation3::identity(),
        }
    }

    /// The corrected position and axis of a nominal reading (x⁰, n⁰) of a placement centred at `c`.
    fn apply(&self, c: &Vec3, x0: &Vec3, n0: &Vec3) -> (Vec3, Vec3) {
        (c + self.t + self.r * (x0 - c), self.r * n0)
    }

    /// This pose after the left increment (δt, δω).
    fn incremented(&self, dt: &Vec3, dw: &Vec3) -> Pose {
        Pose {
            t: self.t + dt,
            r: Rotation3::new(*dw) * self.r,
        }
    }
}

/// The nominal geometry of the reference magnetometer, shared by every placement (`--refine-sensor`).
///
/// Element e is the e-th reading of every placement. The probe frame is the first placement's
/// orientation, with its axes along that placement's three reading axes when they are orthonormal
/// (a triaxial fluxgate: the x, y, z elements), else the mapping's axes.
#[derive(Clone, Debug)]
struct ProbeGeometry {
    /// Probe frame → mapping frame at each placement's nominal pose (F_p).
    frames: Vec<Mat3>,
    /// The element of each reading.
    element: Vec<usize>,
    /// Nominal element offsets from the placement centre (probe frame, m).
    offsets: Vec<Vec3>,
    /// Nominal element axes (probe frame, unit).
    axes: Vec<Vec3>,
    /// Two unit tangents ⊥ each axis (probe frame): the directions of its tilt parameters.
    tangents: Vec<[Vec3; 2]>,
    /// The probe frame in mapping coordinates at the first placement (F_1).
    frame0: Mat3,
}

/// The probe geometry of a mapping whose placements are one rigid probe read in the same order.
fn probe_geometry(mapping: &Mapping, groups: &[Group]) -> Result<ProbeGeometry, Error> {
    let first = &groups[0];
    let ne = first.readings.len();
    if ne < 2 {
        return Err(Error::InvalidOption(format!(
            "refining the probe's elements needs placements of two or more readings (the elements of one probe), but \
             placement `{}` has {ne}",
            first.name
        )));
    }
    if let Some(g) = groups.iter().find(|g| g.readings.len() != ne) {
        return Err(Error::InvalidOption(format!(
            "refining the probe's elements needs every placement to hold the same probe elements, but placement `{}` \
             has {} readings and `{}` has {ne}; refine the placements alone",
            g.name,
            g.readings.len(),
            first.name
        )));
    }
    let axes0: Vec<Vec3> = first.readings.iter().map(|&k| mapping.axes[k]).collect();
    let frame0 = {
        let f = if ne == 3 {
            Mat3::from_columns(&[axes0[0], axes0[1], axes0[2]])
        } else {
            Mat3::identity()
        };
        if (f.transpose() * f - Mat3::identity()).amax() < 1e-6 && f.determinant() > 0.0 {
            f
        } else {
            Mat3::identity()
        }
    };
    let offsets: Vec<Vec3> = first
        .readings
        .iter()
        .map(|&k| frame0.transpose() * (mapping.positions[k] - first.centre))
        .collect();
    let axes: Vec<Vec3> = axes0.iter().map(|n| frame0.transpose() * n).collect();
    let size = (offsets.iter().map(|o| o.norm_squared()).sum::<f64>() / ne as f64)
        .sqrt()
        .max(1e-3);
    let source: Vec<Vec3> = offsets
        .iter()
        .copied()
        .chain(axes.iter().map(|a| a * size))
        .collect();
    let mut frames = Vec::with_capacity(groups.len());
    let mut element = vec![0; mapping.positions.len()];
    for g in groups {
        let target: Vec<Vec3> = g
            .readings
            .iter()
            .map(|&k| mapping.positions[k] - g.centre)
            .chain(g.readings.iter().map(|&k| mapping.axes[k] * size))
            .collect();
        let f = crate::align::umeyama(&source, &target, false)?.rotation;
        for (e, &k) in g.readings.iter().enumerate() {
            element[k] = e;
            let dx = (f * offsets[e] - (mapping.positions[k] - g.centre)).norm();
            let dn = (f * axes[e] - mapping.axes[k]).norm();
            if dx > 1e-6 + 1e-4 * offsets[e].norm() || dn > 1e-4 {
                return Err(Error::InvalidOption(format!(
                    "refining the probe's elements needs one rigid probe read in the same order in every placement, but \
                     reading {} of placement `{}` (mapping reading {}) is {:.3} mm / {:.3} deg off where \
                     the probe of placement `{}` puts it; give the readings of every placement in the same \
                     element order, or refine the placements alone",
                    e + 1,
                    g.name,
                    k + 1,
                    dx * 1e3,
                    dn.to_degrees(),
                    first.name
                )));
            }
        }
        frames.push(f);
    }
    let tangents = axes
        .iter()
        .map(|a| {
            // The two probe-frame axes least along a, made orthonormal to it.
            let mut order = [0, 1, 2];
            order.sort_by(|&i, &j| a[i].abs().total_cmp(&a[j].abs()));
            let e1 = Vec3::ith(order[0], 1.0);
            let e2 = Vec3::ith(order[1], 1.0);
            let b1 = (e1 - a * a.dot(&e1)).normalize();
            let b2 = (e2 - a * a.dot(&e2) - b1 * b1.dot(&e2)).normalize();
            [b1, b2]
        })
        .collect();
    Ok(ProbeGeometry {
        frames,
        element,
        offsets,
        axes,
        tangents,
        frame0,
    })
}

impl ProbeGeometry {
    fn elements(&self) -> usize {
        self.offsets.len()
    }

    /// The corrected unit axis of element e (probe frame): normalise(a_e + u₁ b₁ + u₂ b₂).
    fn axis(&self, e: usize, u: &[f64; 2]) -> Vec3 {
        (self.axes[e] + self.tangents[e][0] * u[0] + self.tangents[e][1] * u[1]).normalize()
    }

    /// The gauge rows of the sensor parameters (module docs), over the 6E sensor parameters
    /// (δ, u, γ per element): Σ_e δ_e = 0 (3), no common rotation of the axes (3), Σ_e γ_e = 0 (1).
    fn gauge_rows(&self) -> Vec<Vec<f64>> {
        let ne = self.elements();
        let mut rows = vec![vec![0.0; 6 * ne]; 7];
        for e in 0..ne {
            for a in 0..3 {
                rows[a][6 * e + a] = 1.0;
                let rot = Vec3::ith(a, 1.0).cross(&self.axes[e]);
                for i in 0..2 {
                    rows[3 + a][6 * e + 3 + i] = self.tangents[e][i].dot(&rot);
                }
            }
            rows[6][6 * e + 5] = 1.0;
        }
        rows
    }
}

/// The reference magnetometer's element corrections (`--refine-sensor`): per element e, the
/// offset δ_e (probe frame, m), the tilt parameters u_e (rad, along the element's tangents) and
/// the relative gain γ_e.
#[derive(Clone, Debug, PartialEq)]
struct SensorParams {
    offset: Vec<Vec3>,
    tilt: Vec<[f64; 2]>,
    gain: Vec<f64>,
}

impl SensorParams {
    fn zero(ne: usize) -> Self {
        SensorParams {
            offset: vec![Vec3::zeros(); ne],
            tilt: vec![[0.0; 2]; ne],
            gain: vec![0.0; ne],
        }
    }

    /// The six parameters of element e, in order δ, u, γ.
    fn values(&self, e: usize) -> [f64; 6] {
        let (d, u) = (self.offset[e], self.tilt[e]);
        [d.x, d.y, d.z, u[0], u[1], self.gain[e]]
    }

    fn incremented(&self, step: &[f64]) -> Self {
        let mut out = self.clone();
        for e in 0..self.gain.len() {
            let s = &step[6 * e..6 * e + 6];
            out.offset[e] += Vec3::new(s[0], s[1], s[2]);
            out.tilt[e][0] += s[3];
            out.tilt[e][1] += s[4];
            out.gain[e] += s[5];
        }
        out
    }
}

/// The mapping at the given poses (and sensor corrections): readings moved, axes turned, values
/// divided by the element's relative gain 1 + γ_e (module docs).
fn apply_corrections(
    mapping: &Mapping,
    groups: &[Group],
    poses: &[Pose],
    sensor: Option<(&ProbeGeometry, &SensorParams)>,
) -> Mapping {
    let mut out = mapping.clone();
    for ((g, group), pose) in groups.iter().enumerate().zip(poses) {
        for &k in &group.readings {
            let (mut x0, mut n0) = (mapping.positions[k], mapping.axes[k]);
            if let Some((probe, s)) = sensor {
                let e = probe.element[k];
                let f = probe.frames[g];
                x0 += f * s.offset[e];
                n0 = (n0 + f * (probe.axis(e, &s.tilt[e]) - probe.axes[e])).normalize();
                let scale = 1.0 / (1.0 + s.gain[e]);
                out.values[k].iter_mut().for_each(|v| *v *= scale);
            }
            let (x, n) = pose.apply(&group.centre, &x0, &n0);
            out.positions[k] = x;
            out.axes[k] = n;
        }
    }
    out
}

/// The fixed parts of the problem.
struct Problem<'a> {
    mapping: &'a Mapping,
    groups: Vec<Group>,
    basis: Basis,
    origin: Vec3,
    radius: f64,
    /// 1 / rms of each coil's readings.
    weight: Vec<f64>,
    /// Prior sd of the six pose parameters (t then ω).
    prior: [f64; 6],
    /// The held placement, if any.
    reference: Option<usize>,
    /// With `--refine-sensor`: the probe geometry and the prior sd of the six parameters of an
    /// element (δ, u, γ).
    sensor: Option<(ProbeGeometry, [f64; 6])>,
}

/// The fit at one set of poses.
struct State {
    poses: Vec<Pose>,
    /// The sensor corrections (`--refine-sensor`).
    sensor: Option<SensorParams>,
    /// The mapping at these poses.
    mapping: Mapping,
    /// Coefficients (K × C, physical units).
    beta: DMatrix<f64>,
    /// Orthonormal basis of the range of S (M × rank).
    u: DMatrix<f64>,
    /// Weighted residual (M × C).
    resid: DMatrix<f64>,
    /// ‖resid‖².
    rss: f64,
    /// |θ'|² (parameters scaled by the prior).
    prior_term: f64,
}

impl<'a> Problem<'a> {
    fn new(mapping: &'a Mapping, params: &RefineParams, origin: Vec3) -> Result<Self, Error> {
        let mut priors = vec![
            ("pose prior's position", params.prior_position),
            ("pose prior's angle", params.prior_angle),
        ];
        if let Some(s) = &params.sensor {
            priors.extend([
                ("sensor prior's position", s.position),
                ("sensor prior's angle", s.angle),
                ("sensor prior's gain", s.gain),
            ]);
        }
        for (name, v) in priors {
            if !(v.is_finite() && v > 0.0) {
                return Err(Error::InvalidOption(format!(
                    "the {name} sd must be finite and positive, got {v}"
                )));
            }
        }
        let groups = placements(mapping)?;
        let basis = Basis::new(params.lmax)?;
        let sensor = match &params.sensor {
            None => None,
            Some(s) => Some((
                probe_geometry(mapping, &groups)?,
                [s.position, s.position, s.position, s.angle, s.angle, s.gain],
            )),
        };
        let (m, nc, k, p) = (
            mapping.positions.len(),
            mapping.coils.len(),
            basis.len(),
            groups.len(),
        );
        let sensor_unknowns = sensor
            .as_ref()
            .map_or(0, |(g, _)| (6 * g.elements()).saturating_sub(7));
        let unknowns = nc * k + 6 * p.saturating_sub(1) + sensor_unknowns;
        if m * nc <= unknowns || p < 2 {
            return Err(Error::NotEnoughData(format!(
                "refining {p} placements at lmax {} needs more than {unknowns} data ({k} coefficients for \
                 each of {nc} coils and 6 pose parameters per placement, less the 6 of the gauge{}), but \
                 the mapping has {m} readings × {nc} coils = {}; lower lmax, map more placements, or fit \
                 without placement refinement",
                params.lmax,
                if sensor_unknowns > 0 {
                    format!(", and {sensor_unknowns} of the probe's elements")
                } else {
                    String::new()
                },
                m * nc
            )));
        }
        let reference = match &params.reference {
            None => None,
            Some(name) => Some(groups.iter().position(|g| &g.name == name).ok_or_else(|| {
                Error::InvalidOption(format!(
                    "the reference placement `{name}` is not a placement of the mapping (e.g. `{}`)",
                    groups[0].name
                ))
            })?),
        };
        let radius = mapping
            .positions
            .iter()
            .map(|x| (x - origin).norm())
            .fold(0.0, f64::max);
        if radius <= 0.0 {
            return Err(Error::NotEnoughData(
                "all mapping readings are at the origin".into(),
            ));
        }
        let weight = coil_weights(mapping);
        let (st, sw) = (params.prior_position, params.prior_angle);
        Ok(Problem {
            mapping,
            groups,
            basis,
            origin,
            radius,
            weight,
            prior: [st, st, st, sw, sw, sw],
            reference,
            sensor,
        })
    }

    /// Number of parameters: 6 per placement, then 6 per element with `--refine-sensor`.
    fn parameters(&self) -> usize {
        6 * self.groups.len() + self.sensor.as_ref().map_or(0, |(g, _)| 6 * g.elements())
    }

    /// The scaled parameters θ' (t/σ_t, ω/σ_ω per placement; δ/σ_δ, u/σ_u, γ/σ_γ per element).
    fn scaled(&self, poses: &[Pose], sensor: Option<&SensorParams>) -> DVector<f64> {
        let mut out = DVector::zeros(self.parameters());
        for (g, pose) in poses.iter().enumerate() {
            let w = pose.r.scaled_axis();
            let v = [pose.t.x, pose.t.y, pose.t.z, w.x, w.y, w.z];
            for i in 0..6 {
                out[6 * g + i] = v[i] / self.prior[i];
            }
        }
        if let (Some((probe, prior)), Some(s)) = (&self.sensor, sensor) {
            let base = 6 * self.groups.len();
            for e in 0..probe.elements() {
                let v = s.values(e);
                for i in 0..6 {
                    out[base + 6 * e + i] = v[i] / prior[i];
                }
            }
        }
        out
    }

    /// The gauge constraints C θ' = 0 (module docs), rows over the scaled parameters.
    fn gauge(&self) -> DMatrix<f64> {
        let np = self.groups.len();
        let n = self.parameters();
        let sensor_rows = self.sensor.as_ref().map(|(g, _)| g.gauge_rows());
        let q = 7 + sensor_rows.as_ref().map_or(0, Vec::len);
        let mut c = DMatrix::zeros(q, n);
        for a in 0..6 {
            match self.reference {
                Some(r) => c[(a, 6 * r + a)] = 1.0,
                None => (0..np).for_each(|p| c[(a, 6 * p + a)] = 1.0),
            }
        }
        // No net dilation, with arms from the placements' centroid so that it does not fight the
        // rigid gauge (Σ_p arm_p = 0: a common translation leaves it unchanged).
        let (_, arms) = arms(&self.groups);
        let scale = arms
            .iter()
            .map(|a| a.norm_squared())
            .sum::<f64>()
            .sqrt()
            .max(1e-30);
        for (p, arm) in arms.iter().enumerate() {
            for a in 0..3 {
                c[(6, 6 * p + a)] = arm[a] / scale;
            }
        }
        if let Some(rows) = sensor_rows {
            for (i, row) in rows.iter().enumerate() {
                let norm = row.iter().map(|x| x * x).sum::<f64>().sqrt().max(1e-30);
                for (j, v) in row.iter().enumerate() {
                    c[(7 + i, 6 * np + j)] = v / norm;
                }
            }
        }
        c
    }

    fn state(&self, poses: Vec<Pose>, sensor: Option<SensorParams>) -> Result<State, Error> {
        let probe = self.sensor.as_ref().map(|(g, _)| g);
        let mapping = apply_corrections(
            self.mapping,
            &self.groups,
            &poses,
            probe.zip(sensor.as_ref()),
        );
        let m = mapping.positions.len();
        let rows: Vec<usize> = (0..m).collect();
        let (model, _, _) = fit_core(
            &mapping,
            &FitParams {
                lmax: self.basis.lmax(),
                origin: Some(self.origin),
            },
        )?;
        let (s, _) = scaled_system(&mapping, &rows, &self.basis, &self.origin, self.radius);
        let svd = s.svd(true, false);
        let max = svd.singular_values.max();
        let keep: Vec<usize> = (0..svd.singular_values.len())
            .filter(|&i| svd.singular_values[i] > max * 1e-13)
            .collect();
        let full_u = svd
            .u
            .ok_or_else(|| Error::Numerical("SVD of the mapping matrix gave no U".into()))?;
        let u = DMatrix::from_fn(m, keep.len(), |r, c| full_u[(r, keep[c])]);
        let mut resid = super::residual_matrix(&model, &mapping, &rows);
        for (c, w) in self.weight.iter().enumerate() {
            resid.column_mut(c).scale_mut(*w);
        }
        let rss = resid.norm_squared();
        let prior_term = self.scaled(&poses, sensor.as_ref()).norm_squared();
        Ok(State {
            poses,
            sensor,
            mapping,
            beta: model.coefficients,
            u,
            resid,
            rss,
            prior_term,
        })
    }

    /// Per reading of placement `g`: the global indices of its parameters (its placement's six,
    /// then its element's six with `--refine-sensor`) and, per parameter (scaled by its prior sd),
    /// the weighted derivative D of prediction − corrected reading for every coil, the coefficients
    /// held (module docs): `[reading] → (indices, [param][coil])`.
    fn derivatives(&self, state: &State, g: usize) -> Vec<(Vec<usize>, Vec<Vec<f64>>)> {
        let group = &self.groups[g];
        let pose = &state.poses[g];
        let nb = self.basis.len();
        let nc = self.weight.len();
        let base = 6 * self.groups.len();
        debug_assert_eq!(state.beta.nrows(), nb);
        let (mut w, mut j) = (vec![Vec3::zeros(); nb], vec![crate::Mat3::zeros(); nb]);
        let sensor = self.sensor.as_ref().zip(state.sensor.as_ref());
        group
            .readings
            .iter()
            .map(|&k| {
                let x = state.mapping.positions[k];
                let n = state.mapping.axes[k];
                // d_k = R_p (x⁰_k − c_p + F_p δ_e): the reading's arm about the rotated centre.
                let d = x - group.centre - pose.t;
                self.basis
                    .fields_and_jacobians(&(x - self.origin), &mut w, &mut j);
                let mut index: Vec<usize> = (6 * g..6 * g + 6).collect();
                let mut prior: Vec<f64> = self.prior.to_vec();
                if let Some(((probe, sp), _)) = sensor {
                    let e = probe.element[k];
                    index.extend(base + 6 * e..base + 6 * e + 6);
                    prior.extend_from_slice(sp);
                }
                let mut out = vec![vec![0.0; nc]; index.len()];
                for (c, &weight) in self.weight.iter().enumerate() {
                    let (b, gm) = field_and_gradient(&w, &j, &state.beta, c);
                    let gn = gm * n;
                    let mut v = pose_row(&n, &d, &b, &gm).to_vec();
                    if let Some(((probe, _), s)) = sensor {
                        let e = probe.element[k];
                        let rf = pose.r.matrix() * probe.frames[g];
                        // Offsets: ∂x/∂δ = R_p F_p.
                        let dd = rf.transpose() * gn;
                        v.extend([dd.x, dd.y, dd.z]);
                        // Tilts: n = R_p m, m = v/|v|, v = n⁰ + F_p(ñ_e − a_e), ñ_e = normalise(a + u·b).
                        let raw = probe.axes[e]
                            + probe.tangents[e][0] * s.tilt[e][0]
                            + probe.tangents[e][1] * s.tilt[e][1];
                        let nt = raw / raw.norm();
                        let vv = self.mapping.axes[k] + probe.frames[g] * (nt - probe.axes[e]);
                        let mm = vv / vv.norm();
                        for i in 0..2 {
                            let t = probe.tangents[e][i];
                            let dnt = (t - nt * nt.dot(&t)) / raw.norm();
                            let fv = probe.frames[g] * dnt;
                            let dm = (fv - mm * mm.dot(&fv)) / vv.norm();
                            v.push((pose.r * dm).dot(&b));
                        }
                        // Gain: the corrected reading m/(1 + γ) falls as γ grows.
                        let g1 = 1.0 + s.gain[e];
                        v.push(self.mapping.values[k][c] / (g1 * g1));
                    }
                    for (i, vi) in v.iter().enumerate() {
                        out[i][c] = vi * weight * prior[i];
                    }
                }
                (index, out)
            })
            .collect()
    }
}

/// Coil c's field B = Σ_j w_j β_jc and gradient G = Σ_j J_j β_jc from the basis fields and Jacobians.
fn field_and_gradient(w: &[Vec3], j: &[Mat3], beta: &DMatrix<f64>, c: usize) -> (Vec3, Mat3) {
    let (mut b, mut g) = (Vec3::zeros(), Mat3::zeros());
    for q in 0..w.len() {
        b += w[q] * beta[(q, c)];
        g += j[q] * beta[(q, c)];
    }
    (b, g)
}

/// The derivatives of a reading n·B(x) under the left increments (δt, δω) of its placement's pose
/// (module docs): G n and n × B + d × (G n), d the reading's arm from the rotated centre.
fn pose_row(n: &Vec3, d: &Vec3, b: &Vec3, g: &Mat3) -> [f64; 6] {
    let gn = g * n;
    let aw = n.cross(b) + d.cross(&gn);
    [gn.x, gn.y, gn.z, aw.x, aw.y, aw.z]
}

/// The held-out error of one placement (`readings`: its readings at the nominal pose, the sensor
/// corrections of the training fold applied): its pose refitted to `model` with the coefficients
/// held (Levenberg–Marquardt on the six parameters, the refinement's prior, residual variance `s2`
/// of the weighted readings), then the squared errors and the squared data, summed over readings and
/// coils (weighted by `weight`, 1/rms of each coil's readings).
fn refit_held_out(
    model: &Model,
    readings: &Mapping,
    prior: &[f64; 6],
    s2: f64,
    weight: &[f64],
) -> (f64, f64) {
    let nb = model.basis.len();
    let m = readings.positions.len();
    let centre = readings.positions.iter().sum::<Vec3>() / m as f64;
    let (mut w, mut j) = (vec![Vec3::zeros(); nb], vec![Mat3::zeros(); nb]);
    let beta = &model.coefficients;
    // Weighted residuals, and with `jac` their Jacobian rows (scaled parameters), at a pose.
    let mut eval = |pose: &Pose, jac: Option<&mut Vec<[f64; 6]>>| -> Vec<f64> {
        let mut r = Vec::with_capacity(m * weight.len());
        let mut rows = Vec::new();
        for k in 0..m {
            let (x, n) = pose.apply(&centre, &readings.positions[k], &readings.axes[k]);
            model
                .basis
                .fields_and_jacobians(&(x - model.origin), &mut w, &mut j);
            let d = x - centre - pose.t;
            for (c, wc) in weight.iter().enumerate() {
                let (b, g) = field_and_gradient(&w, &j, beta, c);
                r.push((readings.values[k][c] - n.dot(&b)) * wc);
                let row = pose_row(&n, &d, &b, &g);
                rows.push(std::array::from_fn(|i| row[i] * wc * prior[i]));
            }
        }
        if let Some(out) = jac {
            *out = rows;
        }
        r
    };
    let scaled = |p: &Pose| -> nalgebra::Vector6<f64> {
        let a = p.r.scaled_axis();
        nalgebra::Vector6::from_fn(|i, _| [p.t.x, p.t.y, p.t.z, a.x, a.y, a.z][i] / prior[i])
    };
    let phi =
        |r: &[f64], p: &Pose| r.iter().map(|x| x * x).sum::<f64>() / s2 + scaled(p).norm_squared();
    let mut pose = Pose::identity();
    let mut rows = Vec::new();
    let mut r = eval(&pose, Some(&mut rows));
    let mut mu = 1e-3;
    for _ in 0..30 {
        // r = data − prediction and rows = ∂prediction: the step solves (JᵀJ/s² + I) δ = Jᵀr/s² − θ'.
        let mut a = nalgebra::Matrix6::<f64>::identity();
        let mut g = -scaled(&pose);
        for (row, ri) in rows.iter().zip(&r) {
            for p in 0..6 {
                g[p] += row[p] * ri / s2;
                for q in 0..6 {
                    a[(p, q)] += row[p] * row[q] / s2;
                }
            }
        }
        let mut accepted = false;
        for _ in 0..10 {
            let mut lhs = a;
            for i in 0..6 {
                lhs[(i, i)] += mu * a[(i, i)];
            }
            let Some(step) = lhs.cholesky().map(|c| c.solve(&g)) else {
                mu *= 4.0;
                continue;
            };
            let s = |i: usize| step[i] * prior[i];
            let trial =
                pose.incremented(&Vec3::new(s(0), s(1), s(2)), &Vec3::new(s(3), s(4), s(5)));
            let mut trial_rows = Vec::new();
            let tr = eval(&trial, Some(&mut trial_rows));
            if phi(&tr, &trial) <= phi(&r, &pose) {
                let small = step.amax() < 1e-4;
                pose = trial;
                r = tr;
                rows = trial_rows;
                mu = (mu / 3.0).max(1e-9);
                accepted = !small;
                break;
            }
            mu *= 4.0;
        }
        if !accepted {
            break;
        }
    }
    let err: f64 = r
        .iter()
        .enumerate()
        .map(|(i, x)| (x / weight[i % weight.len()]).powi(2))
        .sum();
    let data: f64 = readings.values.iter().flatten().map(|v| v * v).sum();
    (err, data)
}

/// Estimates the corrections (no final model fit, no cross-validation): Φ minimised from the
/// nominal poses ([`Problem::minimize`]), then the report: per placement its correction with its
/// posterior sd ([`Problem::corrections`]), the probe's elements ([`sensor_report`]), the frame's
/// scale sd ([`Problem::scale_sd`]) and the warnings.
fn refine_poses(
    mapping: &Mapping,
    params: &RefineParams,
    origin: Vec3,
) -> Result<RefineReport, Error> {
    let problem = Problem::new(mapping, params, origin)?;
    let groups = &problem.groups;
    let (np, nc) = (groups.len(), mapping.coils.len());
    let m = mapping.positions.len();
    let nb = problem.basis.len();
    let ns = problem.parameters() - 6 * np;
    let sensor0 = problem
        .sensor
        .as_ref()
        .map(|(g, _)| SensorParams::zero(g.elements()));
    let initial = problem.state(vec![Pose::identity(); np], sensor0)?;
    let nrmse_before = per_coil_nrmse(&initial, mapping, &problem.weight);
    let residual_before: Vec<f64> = groups
        .iter()
        .map(|g| group_residual(&initial, mapping, g, &problem.weight))
        .collect();
    let gauge = problem.gauge();
    let fit = problem.minimize(initial, &gauge, params)?;
    // Report.
    let state = &fit.state;
    let nrmse_after = per_coil_nrmse(state, mapping, &problem.weight);
    let (corrections, prior_dominated) =
        problem.corrections(state, &fit.information, &residual_before);
    let sensor = match (&problem.sensor, &state.sensor) {
        (Some((probe, prior)), Some(s)) => Some(sensor_report(
            probe,
            prior,
            s,
            &fit.information,
            &gauge
                .view((7, 6 * np), (gauge.nrows() - 7, ns))
                .into_owned(),
        )?),
        _ => None,
    };
    let rms = |f: &dyn Fn(&PoseCorrection) -> f64| {
        (corrections.iter().map(|c| f(c).powi(2)).sum::<f64>() / np as f64).sqrt()
    };
    let rms_translation = rms(&|c| c.translation.norm());
    let rms_rotation = rms(&|c| c.rotation.norm());
    let spread = Spread::of(&corrections, problem.reference, sensor.as_ref());
    let (scale_sd, centroid) = problem.scale_sd(&spread);
    let (frame_sd, frame_centre) = spread.frame_pose(
        &corrections,
        problem.reference,
        centroid,
        problem.common_offset_gain(),
    );
    let warnings = problem.warnings(prior_dominated, sensor.as_ref(), &fit);
    Ok(RefineReport {
        corrections,
        sensor,
        nrmse_before,
        nrmse_after,
        cv_nrmse_before: None,
        cv_nrmse_after: None,
        iterations: fit.iterations,
        converged: fit.converged,
        prior_dominated,
        rms_translation,
        rms_rotation,
        scale_sd,
        scale_centre: centroid,
        frame_sd,
        frame_centre,
        reference: params.reference.clone(),
        warnings,
        data: m * nc,
        unknowns: nc * nb + 6 * (np - 1) + ns.saturating_sub(7),
        over_fitted: false,
    })
}

/// The spread of the true poses and probe offsets about the estimated ones, per axis, as the
/// refinement itself estimates it (module doc, "The frame's pose"): what the frame's pose and scale
/// sd are made of.
struct Spread {
    /// σ̂_t: a placement's translation error (m), over the placements not held.
    translation: f64,
    /// σ̂_ω: its rotation error (rad).
    rotation: f64,
    /// σ̂_e: a probe element's offset from its nominal place (m), with the probe's elements refined.
    element: Option<(f64, usize)>,
}

impl Spread {
    /// σ̂² = mean_p (|t̂_p|²/3 + sd_p²) over the placements not held (t̂_p the correction, sd_p its
    /// posterior sd; the same for rotations), and σ̂_e² = Σ_e (|δ̂_e|²/3 + sd_e²)/(E − 1) over the
    /// E elements (their mean correction is the gauge's zero, which takes one element's worth).
    fn of(
        corrections: &[PoseCorrection],
        held: Option<usize>,
        sensor: Option<&SensorReport>,
    ) -> Spread {
        let free: Vec<&PoseCorrection> = corrections
            .iter()
            .enumerate()
            .filter(|&(p, _)| Some(p) != held)
            .map(|(_, c)| c)
            .collect();
        let n = free.len().max(1) as f64;
        let var = |f: &dyn Fn(&PoseCorrection) -> f64| free.iter().map(|c| f(c)).sum::<f64>() / n;
        let element = sensor.filter(|s| s.elements.len() > 1).map(|s| {
            let e = s.elements.len();
            let sum: f64 = s
                .elements
                .iter()
                .map(|x| x.offset.norm_squared() / 3.0 + x.sd_offset.powi(2))
                .sum();
            ((sum / (e - 1) as f64).sqrt(), e)
        });
        Spread {
            translation: var(&|c| c.translation.norm_squared() / 3.0 + c.sd_translation.powi(2))
                .sqrt(),
            rotation: var(&|c| c.rotation.norm_squared() / 3.0 + c.sd_rotation.powi(2)).sqrt(),
            element,
        }
    }

    /// [`RefineReport::frame_sd`] and its centre: σ̂/√P about c̄ for the mean gauge, σ̂ about the
    /// held placement's centre; the translation with the probe elements' common offset δ̄ (sd
    /// σ̂_e/√E per axis), which moves every placement p by F_p δ̄ and the frame by M δ̄ (`common`:
    /// M = mean_p F_p, or the held placement's F_p), added as (σ̂_e²/E) ‖M‖²_F/3.
    fn frame_pose(
        &self,
        corrections: &[PoseCorrection],
        held: Option<usize>,
        centroid: Vec3,
        common: Option<Mat3>,
    ) -> ([f64; 2], Vec3) {
        let probe = match (self.element, common) {
            (Some((sd, e)), Some(m)) => sd * sd / e as f64 * m.norm_squared() / 3.0,
            _ => 0.0,
        };
        let (root, centre) = match held {
            Some(h) => (1.0, corrections[h].centre),
            None => ((corrections.len().max(1) as f64).sqrt(), centroid),
        };
        let t = ((self.translation / root).powi(2) + probe).sqrt();
        ([t, self.rotation / root], centre)
    }
}

/// The end of [`Problem::minimize`].
struct Refined {
    state: State,
    iterations: usize,
    converged: bool,
    /// JᵀJ/s² at the last iteration's start (scaled parameters).
    information: DMatrix<f64>,
}

/// The damped step's normal equations at a state (module docs, "Variable projection"), in the
/// parameters scaled by their prior sd: A = JᵀJ/s² + I (the prior's precision), b = Jᵀr/s² − θ',
/// θ' the scaled parameters, s² the residual variance they were formed with.
struct StepEquations {
    a: DMatrix<f64>,
    b: DVector<f64>,
    theta: DVector<f64>,
    s2: f64,
}

impl Problem<'_> {
    /// The residual's degrees of freedom: N − K·C − 6(P − 1), less 6E − 7 with the probe's
    /// elements (module docs), at least 1.
    fn dof(&self) -> f64 {
        let (np, nc) = (self.groups.len(), self.mapping.coils.len());
        let m = self.mapping.positions.len();
        let nb = self.basis.len();
        let ns = self.parameters() - 6 * np;
        (m * nc)
            .saturating_sub(nc * nb + 6 * (np - 1) + ns.saturating_sub(7))
            .max(1) as f64
    }

    /// The Gauss–Newton matrix JᵀJ = ⟨D_i, D_j⟩ − ⟨UᵀD_i, UᵀD_j⟩ and the vector Σ ⟨D_i, R⟩ of the
    /// gradient (module docs, "Variable projection") at `state`, from each placement's derivatives.
    fn gauss_newton(&self, state: &State) -> (DMatrix<f64>, DVector<f64>) {
        let n = self.parameters();
        let nc = self.mapping.coils.len();
        let rank = state.u.ncols();
        let mut f = DMatrix::<f64>::zeros(n, rank * nc);
        let mut grad = DVector::<f64>::zeros(n);
        let mut h = DMatrix::<f64>::zeros(n, n);
        for (g, group) in self.groups.iter().enumerate() {
            for (&k, (index, d)) in group.readings.iter().zip(self.derivatives(state, g)) {
                for (i, &gi) in index.iter().enumerate() {
                    for c in 0..nc {
                        let v = d[i][c];
                        grad[gi] += v * state.resid[(k, c)];
                        for q in 0..rank {
                            f[(gi, q * nc + c)] += state.u[(k, q)] * v;
                        }
                    }
                    for (jj, &gj) in index.iter().enumerate() {
                        h[(gi, gj)] += (0..nc).map(|c| d[i][c] * d[jj][c]).sum::<f64>();
                    }
                }
            }
        }
        h -= &f * f.transpose();
        (h, grad)
    }

    /// Levenberg–Marquardt on Φ from `initial` (module docs), each step under the gauge: at most
    /// [`RefineParams::max_iterations`], converged when a step is below a thousandth of the prior
    /// sd, Φ falls by at most 1e-10 of itself, or no damping lowers Φ.
    fn minimize(
        &self,
        initial: State,
        gauge: &DMatrix<f64>,
        params: &RefineParams,
    ) -> Result<Refined, Error> {
        let n = self.parameters();
        let dof = self.dof();
        let mut state = initial;
        let mut mu = 1e-3;
        let mut iterations = 0;
        let mut converged = false;
        let mut information = DMatrix::<f64>::zeros(n, n);
        while iterations < params.max_iterations {
            iterations += 1;
            let s2 = (state.rss / dof).max(f64::MIN_POSITIVE);
            // Gauss–Newton matrix and gradient (module docs).
            let (h, grad) = self.gauss_newton(&state);
            information = &h / s2;
            // Normal equations with the prior (scaled parameters: precision I).
            let theta = self.scaled(&state.poses, state.sensor.as_ref());
            let mut a = information.clone();
            let b = &grad / s2 - &theta;
            for i in 0..n {
                a[(i, i)] += 1.0;
            }
            let eq = StepEquations { a, b, theta, s2 };
            match self.damped_step(&state, &eq, gauge, &mut mu)? {
                Some((trial, done)) => {
                    state = trial;
                    converged = done;
                }
                // No step lowers Φ: at a minimum to working precision.
                None => converged = true,
            }
            if converged {
                break;
            }
        }
        Ok(Refined {
            state,
            iterations,
            converged,
            information,
        })
    }

    /// The first of at most 12 steps (A + μ diag(A)) δ = b under the gauge ([`solve_step`]), μ
    /// four times larger each try, whose state lowers Φ = RSS/s² + |θ'|²; with it whether the
    /// iteration has converged (a step below 1e-3 in scaled units, or Φ falling by at most 1e-10
    /// of itself), μ then divided by 3 (at least 1e-9). `None` when no try lowers Φ.
    fn damped_step(
        &self,
        state: &State,
        eq: &StepEquations,
        gauge: &DMatrix<f64>,
        mu: &mut f64,
    ) -> Result<Option<(State, bool)>, Error> {
        let n = self.parameters();
        let np = self.groups.len();
        let ns = n - 6 * np;
        let (a, b, theta, s2) = (&eq.a, &eq.b, &eq.theta, eq.s2);
        for _ in 0..12 {
            let mut lhs = a.clone();
            for i in 0..n {
                lhs[(i, i)] += *mu * a[(i, i)];
            }
            let step = solve_step(&lhs, b, theta, gauge)?;
            let poses: Vec<Pose> = state
                .poses
                .iter()
                .enumerate()
                .map(|(g, p)| {
                    let s = |i: usize| step[6 * g + i] * self.prior[i];
                    p.incremented(&Vec3::new(s(0), s(1), s(2)), &Vec3::new(s(3), s(4), s(5)))
                })
                .collect();
            let sensor = match (&self.sensor, &state.sensor) {
                (Some((_, prior)), Some(s)) => {
                    let scaled: Vec<f64> =
                        (0..ns).map(|i| step[6 * np + i] * prior[i % 6]).collect();
                    Some(s.incremented(&scaled))
                }
                _ => None,
            };
            let trial = self.state(poses, sensor)?;
            let phi_old = state.rss / s2 + state.prior_term;
            let phi_new = trial.rss / s2 + trial.prior_term;
            if phi_new.is_finite() && phi_new <= phi_old {
                let small = step.amax() < 1e-3;
                let flat = phi_old - phi_new <= 1e-10 * phi_old;
                *mu = (*mu / 3.0).max(1e-9);
                return Ok(Some((trial, small || flat)));
            }
            *mu *= 4.0;
        }
        Ok(None)
    }

    /// Each placement's correction at `state`, with its posterior sd (module docs,
    /// "Identifiability": the square roots of the diagonal of (B + I)⁻¹, B its 6 × 6 block of the
    /// `information`, in prior sd; 0 for a held reference placement) and its residual before
    /// (`residual_before`) and after; and the number of pose directions whose data information
    /// (an eigenvalue of B) is below the prior's.
    fn corrections(
        &self,
        state: &State,
        information: &DMatrix<f64>,
        residual_before: &[f64],
    ) -> (Vec<PoseCorrection>, usize) {
        let mut prior_dominated = 0;
        let mut corrections = Vec::with_capacity(self.groups.len());
        for (g, group) in self.groups.iter().enumerate() {
            let held = self.reference == Some(g);
            let (sd_t, sd_w) = if held {
                (0.0, 0.0)
            } else {
                let block = information.fixed_view::<6, 6>(6 * g, 6 * g).into_owned();
                let eig = block.symmetric_eigen();
                prior_dominated += eig.eigenvalues.iter().filter(|&&e| e < 1.0).count();
                let post = (block + nalgebra::Matrix6::identity())
                    .try_inverse()
                    .unwrap_or_else(nalgebra::Matrix6::identity);
                let sd = |range: std::ops::Range<usize>, s: f64| {
                    (range.map(|i| post[(i, i)]).sum::<f64>() / 3.0).sqrt() * s
                };
                (sd(0..3, self.prior[0]), sd(3..6, self.prior[3]))
            };
            let pose = &state.poses[g];
            corrections.push(PoseCorrection {
                placement: group.name.clone(),
                readings: group.readings.len(),
                centre: group.centre,
                translation: pose.t,
                rotation: pose.r.scaled_axis(),
                sd_translation: sd_t,
                sd_rotation: sd_w,
                residual_before: residual_before[g],
                residual_after: group_residual(state, self.mapping, group, &self.weight),
            });
        }
        (corrections, prior_dominated)
    }

    /// [`RefineReport::scale_sd`] and the centre c̄ of its dilation: sd(ε)² = σ̂_t²/Σ_p |a_p|² (a_p =
    /// c_p − c̄, σ̂_t the placements' estimated translation error, [`Spread`]), plus with the probe's
    /// elements refined (σ̂_e/√E)² |Σ_p F_pᵀ a_p|² / (Σ_p |a_p|²)²; NaN for placements all at one
    /// centre.
    fn scale_sd(&self, spread: &Spread) -> (f64, Vec3) {
        let (centroid, arm) = arms(&self.groups);
        let extent: f64 = arm.iter().map(|a| a.norm_squared()).sum();
        // With the probe's elements refined, a common offset δ̄ of them (sd σ̂_e/√E per axis) moves
        // placement p by F_p δ̄: its dilation δ̄·v / Σ|a_p|², v = Σ_p F_pᵀ a_p.
        let common = match (&self.sensor, spread.element) {
            (Some((g, _)), Some((sd, e))) => {
                let v: Vec3 = g
                    .frames
                    .iter()
                    .zip(&arm)
                    .map(|(f, a)| f.transpose() * a)
                    .sum();
                sd / (e as f64).sqrt() * v.norm() / extent
            }
            _ => 0.0,
        };
        // Placements all at one centre have no scale to keep (NaN: not recorded, not counted).
        let scale_sd = if extent > 0.0 {
            ((spread.translation.powi(2) / extent) + common.powi(2)).sqrt()
        } else {
            f64::NAN
        };
        (scale_sd, centroid)
    }

    /// M of [`Spread::frame_pose`], with the probe's elements refined: the mean of the placements'
    /// probe frames F_p (the mean gauge), or the held placement's.
    fn common_offset_gain(&self) -> Option<Mat3> {
        let (g, _) = self.sensor.as_ref()?;
        Some(match self.reference {
            Some(h) => g.frames[h],
            None => g.frames.iter().sum::<Mat3>() / g.frames.len().max(1) as f64,
        })
    }

    /// The warnings of the refinement: pose directions or probe element directions that rest on
    /// their prior, and no convergence.
    fn warnings(
        &self,
        prior_dominated: usize,
        sensor: Option<&SensorReport>,
        fit: &Refined,
    ) -> Vec<String> {
        let np = self.groups.len();
        let iterations = fit.iterations;
        let mut warnings = Vec::new();
        if prior_dominated > 0 {
            warnings.push(format!(
                "{prior_dominated} of {} pose directions are determined more by the pose prior than by \
                 the readings: those corrections are not identifiable from this mapping (too few readings or \
                 coils per placement, or readings that do not see the motion)",
                6 * (np - usize::from(self.reference.is_some()))
            ));
        }
        if let Some(s) = sensor {
            if s.prior_dominated > 0 {
                warnings.push(format!(
                    "{} of the probe's {} identifiable element directions are determined more by the sensor \
                     prior than by the readings (after the poses are profiled out)",
                    s.prior_dominated, s.identifiable
                ));
            }
        }
        if !fit.converged {
            warnings.push(format!(
                "the placement refinement did not converge in {iterations} iterations; the corrections are \
                 the last accepted step's"
            ));
        }
        warnings
    }
}

/// The sensor part of the report: the corrections and their marginal posterior sds, from the
/// information matrix (data, scaled) with the poses profiled out (Schur complement, the poses' prior
/// included), restricted to the directions the sensor gauge leaves free (`gauge`: its rows over the
/// 6E sensor parameters).
fn sensor_report(
    probe: &ProbeGeometry,
    prior: &[f64; 6],
    s: &SensorParams,
    information: &DMatrix<f64>,
    gauge: &DMatrix<f64>,
) -> Result<SensorReport, Error> {
    let n = information.nrows();
    let ns = gauge.ncols();
    let np6 = n - ns;
    let mut a = information.clone();
    for i in 0..n {
        a[(i, i)] += 1.0;
    }
    let app = a.view((0, 0), (np6, np6)).into_owned();
    let aps = a.view((0, np6), (np6, ns)).into_owned();
    let ass = a.view((np6, np6), (ns, ns)).into_owned();
    let chol = app.cholesky().ok_or_else(|| {
        Error::Numerical("the placement-refinement information is not positive definite".into())
    })?;
    let schur = &ass - aps.transpose() * chol.solve(&aps);
    // The free directions: an orthonormal basis of the null space of the gauge rows (gaugeᵀ = U Σ Vᵀ,
    // U's leading columns span the constrained directions).
    let full = gauge.transpose().svd(true, false);
    let u = full
        .u
        .ok_or_else(|| Error::Numerical("SVD of the sensor gauge gave no U".into()))?;
    let rank = full
        .singular_values
        .iter()
        .filter(|&&x| x > 1e-9 * full.singular_values.max())
        .count();
    let proj =
        DMatrix::<f64>::identity(ns, ns) - u.columns(0, rank) * u.columns(0, rank).transpose();
    let eig = proj.symmetric_eigen();
    let free: Vec<usize> = (0..ns).filter(|&i| eig.eigenvalues[i] > 0.5).collect();
    let z = DMatrix::from_fn(ns, free.len(), |r, c| eig.eigenvectors[(r, free[c])]);
    let reduced = z.transpose() * &schur * &z;
    let data = &reduced - DMatrix::<f64>::identity(free.len(), free.len());
    let prior_dominated = data
        .symmetric_eigen()
        .eigenvalues
        .iter()
        .filter(|&&e| e < 1.0)
        .count();
    let cov = &z
        * reduced
            .try_inverse()
            .ok_or_else(|| Error::Numerical("the sensor information is singular".into()))?
        * z.transpose();
    let sd = |i: usize| cov[(i, i)].max(0.0).sqrt() * prior[i % 6];
    let elements = (0..probe.elements())
        .map(|e| ElementCorrection {
            element: e + 1,
            nominal_offset: probe.offsets[e],
            offset: s.offset[e],
            nominal_axis: probe.axes[e],
            axis: probe.axis(e, &s.tilt[e]),
            gain: s.gain[e],
            sd_offset: ((0..3).map(|i| sd(6 * e + i).powi(2)).sum::<f64>() / 3.0).sqrt(),
            sd_tilt: ((3..5).map(|i| sd(6 * e + i).powi(2)).sum::<f64>() / 2.0).sqrt(),
            sd_gain: sd(6 * e + 5),
        })
        .collect();
    Ok(SensorReport {
        elements,
        frame: probe.frame0,
        identifiable: free.len(),
        prior_dominated,
    })
}

/// Solves the damped normal equations `lhs δ = b` under the gauge C (θ' + δ) = 0 (module docs) by
/// Lagrange multipliers.
fn solve_step(
    lhs: &DMatrix<f64>,
    b: &DVector<f64>,
    theta: &DVector<f64>,
    gauge: &DMatrix<f64>,
) -> Result<DVector<f64>, Error> {
    let n = lhs.nrows();
    let q = gauge.nrows();
    let mut kkt = DMatrix::<f64>::zeros(n + q, n + q);
    kkt.view_mut((0, 0), (n, n)).copy_from(lhs);
    kkt.view_mut((n, 0), (q, n)).copy_from(gauge);
    kkt.view_mut((0, n), (n, q)).copy_from(&gauge.transpose());
    let mut rhs = DVector::<f64>::zeros(n + q);
    rhs.rows_mut(0, n).copy_from(b);
    rhs.rows_mut(n, q).copy_from(&(-(gauge * theta)));
    let x = kkt
        .lu()
        .solve(&rhs)
        .ok_or_else(|| Error::Numerical("the placement-refinement step is singular".into()))?;
    Ok(x.rows(0, n).into_owned())
}

/// Per coil ‖resid‖ / ‖weighted readings‖.
fn per_coil_nrmse(state: &State, mapping: &Mapping, weight: &[f64]) -> Vec<f64> {
    (0..mapping.coils.len())
        .map(|c| {
            let data: f64 = mapping
                .values
                .iter()
                .map(|v| (v[c] * weight[c]).powi(2))
                .sum();
            (state.resid.column(c).norm_squared() / data).sqrt()
        })
        .collect()
}

/// ‖resid‖ / ‖weighted readings‖ over one placement's readings.
fn group_residual(state: &State, mapping: &Mapping, g: &Group, weight: &[f64]) -> f64 {
    let (mut e, mut d) = (0.0, 0.0);
    for &k in &g.readings {
        for (c, w) in weight.iter().enumerate() {
            e += state.resid[(k, c)].powi(2);
            d += (mapping.values[k][c] * w).powi(2);
        }
    }
    (e / d).sqrt()
}

/// Pooled held-out nRMSE without and with refinement (module docs), over the placement folds: each
/// held-out placement is scored after its own pose is refitted to the fold's model.
fn cross_validate_refinement(
    mapping: &Mapping,
    params: &RefineParams,
    origin: Vec3,
) -> Result<(f64, f64), Error> {
    let (folds, _) = folds_of(mapping, params.folds)?;
    let groups = placements(mapping)?;
    let m = mapping.positions.len();
    let nc = mapping.coils.len();
    let lmax = params.lmax;
    let weight = coil_weights(mapping);
    let (st, sw) = (params.prior_position, params.prior_angle);
    let prior = [st, st, st, sw, sw, sw];
    // The weighted residual variance per datum of a fit, from its per-coil nRMSE (the weighted
    // readings have unit mean square per coil) and its degrees of freedom.
    let variance = |nrmse: &[f64], readings: usize, unknowns: usize| {
        let rss: f64 = nrmse.iter().map(|e| e * e).sum::<f64>() * readings as f64;
        (rss / (readings * nc).saturating_sub(unknowns).max(1) as f64).max(f64::MIN_POSITIVE)
    };
    let (mut before, mut after, mut data) = (0.0, 0.0, 0.0);
    let mut held_mask = vec![false; m];
    for held in &folds {
        held.iter().for_each(|&k| held_mask[k] = true);
        let train: Vec<usize> = (0..m).filter(|&k| !held_mask[k]).collect();
        held.iter().for_each(|&k| held_mask[k] = false);
        let sub = mapping.readings(&train);
        let fit_params = FitParams {
            lmax,
            origin: Some(origin),
        };
        let (plain, plain_report, _) = fit_core(&sub, &fit_params)?;
        let mut sub_params = params.clone();
        sub_params.folds = 0;
        if let Some(r) = &params.reference {
            // A held-out reference cannot be held: fall back to the mean gauge in that fold.
            if !sub.placements.as_ref().is_some_and(|p| p.contains(r)) {
                sub_params.reference = None;
            }
        }
        let report = refine_poses(&sub, &sub_params, origin)?;
        let corrected =
            corrected_mapping_with_sensor(&sub, &report.corrections, report.sensor.as_ref())?;
        let (refined, _, _) = fit_core(&corrected, &fit_params)?;
        let k = plain.basis.len() * nc;
        let np = report.corrections.len();
        let s2_plain = variance(&plain_report.nrmse, train.len(), k);
        let s2_refined = variance(&report.nrmse_after, train.len(), k + 6 * (np - 1));
        // The held-out placements, one at a time.
        let first_train = groups
            .iter()
            .find(|g| !held.contains(&g.readings[0]))
            .ok_or_else(|| Error::NotEnoughData("a fold holds out every placement".into()))?;
        for g in groups.iter().filter(|g| held.contains(&g.readings[0])) {
            let nominal = mapping.readings(&g.readings);
            let (eb, d) = refit_held_out(&plain, &nominal, &prior, s2_plain, &weight);
            // The fold's sensor corrections, in the fold's probe frame (its first placement's).
            let readings = match &report.sensor {
                None => nominal,
                Some(sensor) => held_with_sensor(mapping, first_train, g, sensor)?,
            };
            let (ea, _) = refit_held_out(&refined, &readings, &prior, s2_refined, &weight);
            before += eb;
            after += ea;
            data += d;
        }
    }
    Ok(((before / data).sqrt(), (after / data).sqrt()))
}

/// 1 / rms of each coil's readings (1 for a coil whose readings are all 0): every coil driven to the
/// same peak field, so that the reading noise relative to a coil's field is alike.
fn coil_weights(mapping: &Mapping) -> Vec<f64> {
    let m = mapping.positions.len();
    (0..mapping.coils.len())
        .map(|c| {
            let ms = mapping.values.iter().map(|v| v[c] * v[c]).sum::<f64>() / m as f64;
            if ms > 0.0 {
                1.0 / ms.sqrt()
            } else {
                1.0
            }
        })
        .collect()
}

/// The held-out placement `g`'s readings corrected by a fold's probe element corrections
/// `sensor`, in the fold's probe frame (that of its first placement `first_train`), its pose not
/// corrected (it is refitted).
fn held_with_sensor(
    mapping: &Mapping,
    first_train: &Group,
    g: &Group,
    sensor: &SensorReport,
) -> Result<Mapping, Error> {
    let rows: Vec<usize> = first_train
        .readings
        .iter()
        .chain(&g.readings)
        .copied()
        .collect();
    let pair = mapping.readings(&rows);
    let zero = |name: &String, readings: usize| PoseCorrection {
        placement: name.clone(),
        readings,
        centre: Vec3::zeros(),
        translation: Vec3::zeros(),
        rotation: Vec3::zeros(),
        sd_translation: 0.0,
        sd_rotation: 0.0,
        residual_before: 0.0,
        residual_after: 0.0,
    };
    let zeros = [
        zero(&first_train.name, first_train.readings.len()),
        zero(&g.name, g.readings.len()),
    ];
    let fixed = corrected_mapping_with_sensor(&pair, &zeros, Some(sensor))?;
    let n0 = first_train.readings.len();
    Ok(fixed.readings(&(n0..rows.len()).collect::<Vec<_>>()))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A small mapping: `np` placements of a triaxial probe (three readings 2 cm apart along its axis)
    /// in a 3 cm ball, of six coils with fields of degrees 1–3.
    fn toy(np: usize) -> (Mapping, DMatrix<f64>) {
        let (mapping, _, beta) = toy_probe(np, 0.0, &Probe::exact());
        (mapping, beta)
    }

    /// The true element geometry of a toy probe (its frame: elements along z, axes x, y, z).
    struct Probe {
        offsets: [Vec3; 3],
        axes: [Vec3; 3],
        gains: [f64; 3],
    }

    impl Probe {
        fn exact() -> Self {
            Probe {
                offsets: [-1.0, 0.0, 1.0].map(|k| Vec3::z() * 0.02 * k),
                axes: [Vec3::x(), Vec3::y(), Vec3::z()],
                gains: [1.0; 3],
            }
        }

        /// Offsets off by ~0.5 mm, axes non-orthogonal by ~0.5°, gains off by ~0.5 %.
        fn disturbed(seed: u64) -> Self {
            use rand::{Rng, SeedableRng};
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let mut p = Probe::exact();
            for e in 0..3 {
                p.offsets[e] += Vec3::from_fn(|_, _| rng.random_range(-0.5e-3..0.5e-3));
                p.axes[e] =
                    Rotation3::new(Vec3::from_fn(|_, _| rng.random_range(-0.01..0.01))) * p.axes[e];
                p.gains[e] = 1.0 + rng.random_range(-0.005..0.005);
            }
            p
        }
    }

    /// A toy mapping of a probe with true element geometry `probe`, each placement off its nominal
    /// pose by up to `pose_error` (m and rad, uniform per axis): the nominal mapping and the truth
    /// (positions, axes, gains per reading), and the coefficients.
    fn toy_probe(
        np: usize,
        pose_error: f64,
        probe: &Probe,
    ) -> (Mapping, Vec<TrueReading>, DMatrix<f64>) {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let basis = Basis::new(3).unwrap();
        let beta = DMatrix::from_fn(basis.len(), 6, |_, _| rng.random_range(-1.0..1.0) * 1e-7);
        let mut mapping = Mapping {
            positions: vec![],
            axes: vec![],
            placements: Some(vec![]),
            coils: (0..6).map(|c| format!("c{c}")).collect(),
            values: vec![],
        };
        let mut truth = Vec::new();
        let nominal = Probe::exact();
        let mut perturb = rand_chacha::ChaCha8Rng::seed_from_u64(13);
        for p in 0..np {
            let c = Vec3::from_fn(|_, _| rng.random_range(-0.03..0.03));
            let r = Rotation3::new(Vec3::from_fn(|_, _| rng.random_range(-3.0..3.0)));
            let mut err = || Vec3::from_fn(|_, _| perturb.random_range(-1.0..=1.0) * pose_error);
            let (dt, dw) = (err(), err());
            let rt = Rotation3::new(dw) * r;
            for e in 0..3 {
                let x = c + r * nominal.offsets[e];
                let n = r * nominal.axes[e];
                let xt = c + dt + rt * probe.offsets[e];
                let nt = rt * probe.axes[e];
                let mut row = vec![0.0; basis.len()];
                basis.projections(&xt, &nt, &mut row);
                mapping.positions.push(x);
                mapping.axes.push(n);
                mapping.placements.as_mut().unwrap().push(format!("p{p}"));
                mapping.values.push(
                    (0..6)
                        .map(|k| {
                            probe.gains[e]
                                * (0..row.len()).map(|j| row[j] * beta[(j, k)]).sum::<f64>()
                        })
                        .collect(),
                );
                truth.push(TrueReading {
                    position: xt,
                    axis: nt,
                    gain: probe.gains[e],
                });
            }
        }
        (mapping, truth, beta)
    }

    struct TrueReading {
        position: Vec3,
        axis: Vec3,
        gain: f64,
    }

    /// The analytic derivatives of prediction − corrected reading (coefficients held) match
    /// central differences in every pose and sensor parameter.
    #[test]
    fn derivatives_match_finite_differences() {
        let (mapping, _) = toy(30);
        let params = RefineParams {
            lmax: 3,
            origin: Some(Vec3::zeros()),
            sensor: Some(SensorPrior::default()),
            ..Default::default()
        };
        let problem = Problem::new(&mapping, &params, Vec3::zeros()).unwrap();
        // A non-trivial current pose for every placement, and non-trivial sensor corrections.
        let poses: Vec<Pose> = (0..problem.groups.len())
            .map(|g| Pose {
                t: Vec3::new(1e-3, -2e-3, 0.5e-3) * (g as f64 * 0.1 + 1.0),
                r: Rotation3::new(Vec3::new(0.01, -0.02, 0.015)),
            })
            .collect();
        let sensor = SensorParams {
            offset: vec![
                Vec3::new(0.3e-3, -0.2e-3, 0.1e-3),
                Vec3::new(-0.1e-3, 0.4e-3, -0.3e-3),
                Vec3::new(0.2e-3, 0.1e-3, 0.5e-3),
            ],
            tilt: vec![[0.01, -0.02], [0.015, 0.005], [-0.01, 0.02]],
            gain: vec![0.003, -0.002, 0.004],
        };
        let state = problem.state(poses.clone(), Some(sensor.clone())).unwrap();
        let (probe, sprior) = problem.sensor.as_ref().unwrap();
        let g = 3;
        let analytic = problem.derivatives(&state, g);
        let beta = &state.beta;
        let group = &problem.groups[g];
        let misfit = |poses: &[Pose], s: &SensorParams| -> Vec<Vec<f64>> {
            let m = apply_corrections(&mapping, &problem.groups, poses, Some((probe, s)));
            group
                .readings
                .iter()
                .map(|&k| {
                    let mut row = vec![0.0; problem.basis.len()];
                    problem
                        .basis
                        .projections(&m.positions[k], &m.axes[k], &mut row);
                    (0..6)
                        .map(|c| {
                            let pred: f64 = (0..row.len()).map(|j| row[j] * beta[(j, c)]).sum();
                            (pred - m.values[k][c]) * problem.weight[c]
                        })
                        .collect()
                })
                .collect()
        };
        let base = 6 * problem.groups.len();
        let params: Vec<usize> = (6 * g..6 * g + 6).chain(base..base + 18).collect();
        let h = 1e-4;
        for &gi in &params {
            let step = |sign: f64| -> (Vec<Pose>, SensorParams) {
                let mut poses = poses.clone();
                let mut s = sensor.clone();
                if gi < base {
                    let i = gi - 6 * g;
                    let mut dv = [0.0; 6];
                    dv[i] = sign * h * problem.prior[i];
                    poses[g] = poses[g].incremented(
                        &Vec3::new(dv[0], dv[1], dv[2]),
                        &Vec3::new(dv[3], dv[4], dv[5]),
                    );
                } else {
                    let mut dv = vec![0.0; 18];
                    dv[gi - base] = sign * h * sprior[(gi - base) % 6];
                    s = s.incremented(&dv);
                }
                (poses, s)
            };
            let (pp, sp) = step(1.0);
            let (pm, sm) = step(-1.0);
            let (plus, minus) = (misfit(&pp, &sp), misfit(&pm, &sm));
            for (r, (index, d)) in analytic.iter().enumerate() {
                for c in 0..6 {
                    let fd = (plus[r][c] - minus[r][c]) / (2.0 * h);
                    let an = index.iter().position(|&i| i == gi).map_or(0.0, |i| d[i][c]);
                    assert!(
                        (fd - an).abs() <= 1e-6 * an.abs().max(1e-3),
                        "param {gi}, reading {r}, coil {c}: analytic {an}, finite difference {fd}"
                    );
                }
            }
        }
    }

    /// A probe whose elements are off their nominal geometry, placed with pose errors, on an exactly
    /// representable field: `--refine-sensor` recovers the readings' true positions, axes and
    /// relative gains up to the gauge (one similarity of all readings, a common gain), and the fit
    /// becomes exact; the placements alone cannot.
    #[test]
    fn recovers_the_probe_geometry() {
        let (mapping, truth, _) = toy_probe(40, 1e-3, &Probe::disturbed(5));
        let params = RefineParams {
            lmax: 3,
            origin: Some(Vec3::zeros()),
            prior_position: 10e-3,
            prior_angle: 0.2,
            folds: 0,
            sensor: Some(SensorPrior {
                position: 5e-3,
                angle: 0.1,
                gain: 0.05,
            }),
            ..Default::default()
        };
        let errors = |m: &Mapping| -> (f64, f64, f64) {
            let tru: Vec<Vec3> = truth.iter().map(|t| t.position).collect();
            let fit = crate::align::umeyama(&m.positions, &tru, true).unwrap();
            let worst_x = m
                .positions
                .iter()
                .zip(&tru)
                .map(|(e, t)| (fit.apply(e) - t).norm())
                .fold(0.0, f64::max);
            let worst_n = m
                .axes
                .iter()
                .zip(&truth)
                .map(|(n, t)| fit.rotate(n).dot(&t.axis).clamp(-1.0, 1.0).acos())
                .fold(0.0, f64::max);
            // Gains: the corrected values against the true-gain readings, up to one common factor.
            let ratio: Vec<f64> = (0..3)
                .map(|e| mapping.values[e][0] / m.values[e][0] / truth[e].gain)
                .collect();
            let mean = ratio.iter().sum::<f64>() / 3.0;
            let worst_g = ratio
                .iter()
                .map(|r| (r / mean - 1.0).abs())
                .fold(0.0, f64::max);
            (worst_x, worst_n, worst_g)
        };
        let poses_only = RefineParams {
            sensor: None,
            ..params.clone()
        };
        let alone = refine_poses(&mapping, &poses_only, Vec3::zeros()).unwrap();
        let report = refine_poses(&mapping, &params, Vec3::zeros()).unwrap();
        assert!(report.converged, "{:?}", report.warnings);
        let sensor = report.sensor.as_ref().unwrap();
        assert_eq!(sensor.identifiable, 11);
        assert!(
            report.nrmse_after.iter().all(|e| *e < 1e-6),
            "{:?}",
            report.nrmse_after
        );
        assert!(
            alone.nrmse_after.iter().all(|e| *e > 1e-4),
            "{:?}",
            alone.nrmse_after
        );
        let corrected =
            corrected_mapping_with_sensor(&mapping, &report.corrections, Some(sensor)).unwrap();
        let (x, n, g) = errors(&corrected);
        assert!(x < 1e-6 && n < 1e-6 && g < 1e-7, "{x} m, {n} rad, {g}");
        let (x0, n0, g0) = errors(&mapping);
        assert!(x0 > 0.5e-3 && n0 > 0.005 && g0 > 1e-3, "{x0} {n0} {g0}");
        // The gauge: mean offset and mean gain zero.
        let mean_offset: Vec3 = sensor.elements.iter().map(|e| e.offset).sum();
        let mean_gain: f64 = sensor.elements.iter().map(|e| e.gain).sum();
        assert!(mean_offset.norm() < 1e-12 && mean_gain.abs() < 1e-12);
    }

    /// Known pose errors on an exactly representable field are recovered (mean gauge), and the
    /// corrected fit is exact.
    #[test]
    fn recovers_known_pose_errors() {
        let (truth, _) = toy(40);
        // The nominal poses: each placement's true pose disturbed by a known correction.
        let groups = placements(&truth).unwrap();
        let mut nominal = truth.clone();
        let mut applied = Vec::new();
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let mut ts: Vec<Vec3> = groups
            .iter()
            .map(|_| Vec3::from_fn(|_, _| rng.random_range(-1e-3..1e-3)))
            .collect();
        // No net dilation (the gauge keeps the nominal scale): Σ_p (c⁰_p − c̄⁰)·t_p = 0, c⁰_p = c_p − t_p
        // the nominal centre; a few projections reach it.
        for _ in 0..20 {
            let nominal: Vec<Vec3> = groups.iter().zip(&ts).map(|(g, t)| g.centre - t).collect();
            let bar = nominal.iter().sum::<Vec3>() / nominal.len() as f64;
            let num: f64 = nominal.iter().zip(&ts).map(|(c, t)| (c - bar).dot(t)).sum();
            let den: f64 = nominal.iter().map(|c| (c - bar).norm_squared()).sum();
            for (c, t) in nominal.iter().zip(ts.iter_mut()) {
                *t -= (c - bar) * (num / den);
            }
        }
        for (g, &t) in groups.iter().zip(&ts) {
            let w = Vec3::from_fn(|_, _| rng.random_range(-0.02..0.02));
            applied.push((t, w));
            // nominal = inverse correction of the truth about the true centre.
            let inv = Rotation3::new(w).inverse();
            for &k in &g.readings {
                nominal.positions[k] = g.centre - t + inv * (truth.positions[k] - g.centre);
                nominal.axes[k] = inv * truth.axes[k];
            }
        }
        let params = RefineParams {
            lmax: 3,
            origin: Some(Vec3::zeros()),
            prior_position: 10e-3,
            prior_angle: 0.2,
            folds: 0,
            ..Default::default()
        };
        let report = refine_poses(&nominal, &params, Vec3::zeros()).unwrap();
        assert!(report.converged, "{:?}", report.warnings);
        assert!(report.nrmse_before.iter().all(|e| *e > 1e-3));
        assert!(
            report.nrmse_after.iter().all(|e| *e < 1e-6),
            "{:?}",
            report.nrmse_after
        );
        // The recovered corrections equal the applied ones up to the gauge (one rigid motion of all,
        // and the dilation the constraints hold to first order only): within 1 µm of errors of 1 mm.
        let corrected = corrected_mapping(&nominal, &report.corrections).unwrap();
        let est: Vec<Vec3> = corrected.positions.clone();
        let fit = crate::align::umeyama(&est, &truth.positions, true).unwrap();
        let worst = est
            .iter()
            .zip(&truth.positions)
            .map(|(e, t)| (fit.apply(e) - t).norm())
            .fold(0.0, f64::max);
        assert!(worst < 1e-6, "worst position after the gauge: {worst}");
        let before = nominal
            .positions
            .iter()
            .zip(&truth.positions)
            .map(|(e, t)| (e - t).norm())
            .fold(0.0, f64::max);
        assert!(
            before > 1e-3,
            "the test's pose errors are too small: {before}"
        );
        // The gauge: mean correction zero.
        let mt: Vec3 = report.corrections.iter().map(|c| c.translation).sum();
        let mw: Vec3 = report.corrections.iter().map(|c| c.rotation).sum();
        assert!(
            mt.norm() / 40.0 < 1e-8 && mw.norm() / 40.0 < 1e-5,
            "{mt} {mw}"
        );
        let _ = applied;
    }
}
