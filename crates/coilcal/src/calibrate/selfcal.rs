//! Array self-calibration: the coils' VSH coefficients and every channel's position, axis and gain
//! estimated together from the responses of all channels to all coils, given a few reference channels
//! whose geometry and gain are known.
//!
//! ## The model
//!
//! Channel c at r_c with vector gain **g**_c = g_c n_c reads, for excitation e with coil currents i_e,
//!
//! y_ce = **g**_c · Σ_j i_ej Σ_k β_kj w_k(r_c − o)   (Eq. 1 with Eq. 4's model),
//!
//! β (K × N, K = lmax(lmax + 2) coefficients of N coils) unknown as well as every non-reference
//! (r_c, **g**_c). With a_ck = **g**_c · w_k(r_c − o) the response is a_cᵀ β i_e: linear in β for given
//! channels, and for given β the per-channel problem of [`super::fit`].
//!
//! ## What the data determine, what the references fix
//!
//! The responses are unchanged by any transformation of the whole problem that maps harmonic fields of
//! degree ≤ lmax about o onto themselves (a *gauge*):
//! - a translation of every channel by t with the fields moved along (a translated regular solid
//!   harmonic of degree l is a sum of degrees ≤ l: β changes, the responses do not): 3 parameters;
//! - a rotation of every position about o and of every axis by Q, with the fields rotated alike: 3;
//! - a dilation r − o ↦ s(r − o), the degree-l coefficients divided by s^(l−1): 1;
//! - a common gain scale, every **g** times s and every β divided by s: 1.
//!
//! The data determine the array's shape and the coil fields only up to these 8 parameters (and a
//! mirror image, which no start near the truth meets). The reference channels, held at their known
//! (r, n, g), fix them if and only if no combination of the 8 infinitesimal motions leaves every
//! reference unmoved: with the generators δr = t + ω × (r − o) + ε (r − o), δ**g** = ω × **g** + η **g**,
//! the 6R × 8 matrix of the references' motions (positions in units of the reference radius, gains
//! relative) must have full rank ([`gauge_modes`]). One triaxial sensor fixes translation, rotation
//! and gain but not the dilation about it; two reference positions fix the dilation too; references
//! whose positions all lie on one line and whose axes are all along it leave the rotation about that
//! line free. A free mode is an error naming it, never an arbitrary answer.
//!
//! Beyond the gauge, the data must carry the degree. Per channel at most min(responses, N)
//! responses are independent (designed excitations are combinations of the coils); the K N
//! coefficients take K N of them (less those a mapping model informs, "The mapping as information", each of which
//! counts as a response), and what is left must hold at least [`MIN_REDUNDANCY`] = 2 per
//! geometric unknown of the free channels (3 per free sensor position, 3 per free channel gain),
//! so that the residual's degrees of freedom at least equal the geometry's. Too few is refused
//! before fitting ([`crate::Refused::SelfCalDegree`]), with the numbers and the highest lmax the
//! channels carry, rather than fitted at a lower degree than asked: the degree is the coil model's
//! that the fit returns, and a lab that asks for lmax 5 should learn that its array carries 4, not
//! receive a model of degree 4 under the name of 5. (On the simulated paper lab, 48 channels and 17
//! coils: at lmax 5, 595 coefficients from 816 responses leave 221 for 162–198 geometric unknowns,
//! and the fit ran 1000 iterations without converging; lmax 4 leaves 408, and converges.)
//!
//! ## The mapping as information
//!
//! A prior model fitted to a mapping ([`SelfStart::Prior`]) that carries its error estimate
//! ([`crate::model::ModelError`]: the coils' residual covariance C and the mapping's G =
//! (SᵀS)⁻¹, so Cov(β_c, β_c′) = C_cc′ G) enters the objective as a Gaussian prior on the
//! coefficients of degree ≤ its own ([`SelfCalParams::mapping_information`]):
//!
//! ρᵀρ + (x − x₀)ᵀ P (x − x₀),  P = (C ⊗ G)⁻¹ (at unit radius, x = β R^(l−1)),
//!
//! x₀ the model's coefficients: P adds to the coefficient block V of the normal equations, P (x −
//! x₀) to its gradient, so that the Schur complement, the steps and the covariance (its H⁻¹ now
//! holding the mapping's information) are as without it. The array sees the coils where the
//! sensors are, the mapping fixes the fields' scale and their far part, and the estimate is at
//! least as certain as either alone. The prior's coefficients count as data in the residual's
//! degrees of freedom.
//!
//! C ⊗ G counts the mapping's readings as independent, but a probe's placement error is common to
//! a placement's readings and moves the fitted coefficients coherently; the held-out rescaling of
//! C counts it only in part. On the paper lab the prior's χ² at the solution is 2–4.5 times the
//! 595 it would be (seeds 2022–2025). So the prior's scale is a variance component, like σ₀²:
//! φ² = (x̂ − x₀)ᵀ P (x̂ − x₀) / (m − tr(P S⁻¹)) (m informed coefficients; m − tr(P S⁻¹) the
//! expectation of the χ² at the estimate, S⁻¹ their block of H⁻¹), P divided by φ² and the fit
//! repeated while φ² > 1.05 (never below 1: the data do not sharpen the mapping's covariance), at
//! most four times; the reference check's refits hold the solution's φ². Only from single-coil
//! responses: with designed excitations φ = 1. Their current errors, left in the estimates, move
//! the coefficients and read as the prior's misfit; fitted as unknowns they do not, but the
//! designed responses then fix the coefficients so firmly that the prior's misfit in a few
//! directions drives φ to 5.0–9.1 (paper lab, 6 reference cells, seeds 2022–2024), which gives
//! away the mapping's information in every other direction: the free channels 0.10–0.20 mm /
//! 0.13–0.24° against 0.08–0.10 mm / 0.12–0.16° at φ = 1. (Measured on the paper
//! lab's single-coil responses with 6 reference cells, seeds 2022–2025: φ 2.7–5.0, the free
//! channels' RMS error / sd 0.50–0.94 in position and 0.53–1.15 in angle, the reference check's
//! largest deviate 0.4–2.2; with φ = 1, seed 2022, 0.75 and 1.47. One scale for every direction
//! is too much where the prior's misfit is in a few: a placement error's pattern in the
//! coefficients, which a low-rank term would hold better.) It needs lmax at least the model's: the coefficients of degree ≤ lmax of a
//! fit of higher degree are not those of the self-calibration's truncated expansion (the omitted
//! degrees are absorbed differently over the mapped volume and over the array), so below it the
//! model is a start only, and the report says why ([`SelfCalReport::prior_unused`]).
//!
//! ## The fit
//!
//! Weighted residuals ρ_ce = w_ce (y_ce − **g**_c · B_e(r_c)) (weights as in [`super::fit`]), minimised
//! jointly over β and the free channels by Levenberg–Marquardt with the analytic Jacobian:
//! ∂ρ/∂β_kj = −w i_ej a_ck, and the per-group derivatives of `GroupProblem` (∂/∂**g**_c = −w B_e,
//! ∂/∂r = −w J_eᵀ **g**_c). The normal matrix has the structure of a bundle adjustment: per sensor group
//! a small block U_g, a dense coefficient block V = Σ_e (i_e i_eᵀ) ⊗ (Σ_c w² a_c a_cᵀ) and couplings
//! W_g; each step eliminates the groups (Schur complement S = V − Σ_g W_g U_g⁻¹ W_gᵀ), solves for the
//! coefficients, then back-substitutes every group. The start is a prior model (each channel calibrated
//! with it by [`super::calibrate`]) or the nominal geometry of the channels (coefficients linear, then
//! each channel alone, twice; above lmax [`CONTINUATION_FROM`] a continuation in the degree,
//! from that degree up, each from the solution below it), the references always at their known values.
//!
//! ## Session drift
//!
//! Coil currents drift between recordings (a coil's resistance follows its temperature): the
//! responses of a *run* (one recording: a session given per channel in
//! [`SelfCalParams::sessions`], split into its single-coil and designed-excitation runs with
//! [`SelfCalParams::separate_runs`]) were made by currents i_ej (1 + d_rj). The first run (in the
//! order of (session, kind)) holds the coils' fields as estimated, d_0j = 0; every other run adds N
//! unknowns d_rj (or one d_r common to all coils, [`SelfCalParams::common_drift`]), global
//! parameters next to the coefficients: ∂ρ/∂d_rj = −w i_ej a·x_j (x_j coil j's coefficients at unit
//! radius), and the coefficients' derivatives take the drifted currents. A run's common scale is
//! told from its channels' gains only through a reference channel in it or a sensor recorded in
//! another run too; a run without either is refused, naming it. Without drift parameters, such a
//! drift is a misfit that the residual-scaled σ² spreads over every parameter.
//!
//! ## Uncertainty
//!
//! The covariance of the estimate is σ² (JᵀJ)⁻¹ at the minimum, its group blocks from the Schur
//! complement: Σ_gg = U_g⁻¹ + U_g⁻¹ W_gᵀ S⁻¹ W_g U_g⁻¹ (the coefficients' own uncertainty is thereby
//! in every channel's). That counts white noise only. The fields' degrees above lmax are not white:
//! they are smooth over the array, much of them is absorbed by the estimates (moving them) and only
//! the rest shows as residual, so a residual-scaled σ² alone is far too small where truncation
//! dominates. They are counted as a model error (as [`crate::model::ModelError`] counts a mapped
//! model's): the omitted coefficients x_t of degrees lmax + 1 ..= lmax + L
//! ([`SelfCalParams::tail_degrees`]) are taken as independent, zero-mean, with variance τ² s_t²,
//! s_t² = v_lmax,j q_j^(l − lmax) the per-coil spectrum v_l,j = mean_m x_lm,j² of the fit extrapolated
//! geometrically (q_j from a least-squares line through ln v_l,j, l = 2..lmax, at most 1). With F = J_t
//! diag(s) (J_t the Jacobian columns of the omitted coefficients, at the same channels), the
//! weighted residuals are ρ = ε + τ F ξ (ε the noise, ξ standard normal), and the estimate's
//! covariance is the sandwich
//!
//! Σ = H⁻¹ Jᵀ Ω J H⁻¹ = σ₀² H⁻¹ + τ² Z Zᵀ,  Ω = σ₀² I + τ² F Fᵀ,  H = JᵀJ,  Z = H⁻¹ G,  G = Jᵀ F,
//!
//! Z by the same Schur complement (Z_B = S⁻¹ (G_B − Σ_g W_g U_g⁻¹ G_g), Z_g = U_g⁻¹ (G_g − W_gᵀ Z_B)),
//! G from the normal equations at lmax + L with the omitted coefficients at zero. The expected
//! residual is E\[ρᵀρ\] = σ₀² (n − p) + τ² R, R = tr((I − P) F Fᵀ) = ‖F‖² − tr(Gᵀ Z) (P the projection
//! onto J's columns): τ² = min(1, (ρᵀρ − (n − p)) / R) (the tail at most the extrapolated spectrum,
//! at most the residual beyond the noise), and σ₀² = max(1, (ρᵀρ − τ² R)/(n − p)) carries what else
//! the residual holds. This needs known standard errors (σ₀ = 1 is their scale); without them σ² =
//! ρᵀρ/(n − p) alone, and with known standard errors and L = 0, max(1, ρᵀρ/(n − p)).
//!
//! **The excitations' currents.** A designed excitation's coil currents are set by the drive to a
//! resolution (a DAC's quantization: on the simulated paper lab 0.5–2 µA RMS per excitation in
//! currents of up to 7 mA, where the noise is 2·10⁻⁵ of the response), so the currents
//! that flowed were i_Ej + δi_Ej, δi_Ej independent, zero-mean, of a known sd σ_Ej
//! ([`SelfCalParams::current_sd`]), the same in every run of excitation E (a drive sets the same
//! pattern at the same level to the same currents). A current error is common to all channels of
//! the excitation, a global unknown that the array's channels see together, and so it is one
//! ([`SelfCalParams::fit_designed_currents`], the default): every nonzero current with an sd of
//! an excitation that drives more than one coil gets its offset δi_Ej as an unknown with the
//! prior N(0, σ_Ej²). The responses are a_cᵀ β ĩ_e with ĩ_ej = (i_ej + δi_Ej)(1 + d_rj), so
//! ∂ρ/∂δi_Ej = −w (1 + d_rj) a·x_j (and ∂ρ/∂d_rj = −w (i_ej + δi_Ej) a·x_j), and the prior adds
//! a residual δi_Ej/σ_Ej (1/σ² to the normal matrix's diagonal). The offsets are global
//! parameters after the drifts: the Schur complement, the steps and the covariance are as
//! without them, their posterior uncertainty is in every channel's sd through S⁻¹, and no other
//! term counts them. Each counts as an unknown and its prior as a datum. Only the nonzero currents
//! are unknowns: the paper lab's l = 1, 2 designs drive 136 currents, beside 595 coefficients and
//! 51 drifts at lmax 5, a dense global block of 782 (the fit 2–3 times slower than without them;
//! a design's zero currents are not driven, and no DAC error moves them). A single-coil
//! excitation's current error is a per-coil scale: the coefficients (first run) or the drifts
//! (later runs) take it, and it needs neither an unknown nor a term. (Paper lab, lmax 5, the mapping model as information, 6
//! reference channels, seeds 2022–2024: the free channels 0.08–0.10 mm / 0.12–0.16° / 0.23–0.52 %
//! off, the RMS z of position and angle 0.93–1.41 and 0.79–1.40, against 0.10–0.28 mm / 0.18–0.33°
//! / 0.24–0.54 % with the errors as the known term below; the mapping-based calibration 0.25–0.45
//! mm / 0.11° / 0.43–1.58 %.)
//!
//! Without the unknowns, the current errors are a known error of the sd:
//! Cov(δy_cE, δy_c′E) = Σ_j σ_Ej² (**g**_c · B_j(r_c)) (**g**_c′ · B_j(r_c′)). In the
//! weighted residuals it is F_i ξ, F_i = J_i diag(σ) (J_i the Jacobian columns of the currents as
//! if they were parameters: ∂ρ_cE/∂i_Ej = −w (1 + d_rj) a_c · x_j), and it enters the sandwich as the
//! truncation does, with its size known rather than fitted: Z_i = H⁻¹ Jᵀ F_i, Jᵀ F_i from the per-excitation sums of the normal equations (M_e x_j for the coefficients, Q_eᵀ
//! x_j for a group), and R_i = tr((I − P) F_i F_iᵀ) its expected residual. With both terms,
//!
//! Σ = σ₀² H⁻¹ + τ² Z Zᵀ + κ² Z_i Z_iᵀ,
//!
//! and the three components are fitted together (`selfcal/components.rs`): the residual is split by the
//! projection onto the span of (I − P) F_i (one direction per designed excitation and coil), so
//! that its part outside that span, which no current error reaches, gives τ² (the noise at its
//! known scale, at most the extrapolated spectrum), the part inside gives κ² (at least 1, the
//! declared size) given τ², and σ₀² ≥ 1 keeps the rest. Neither term takes the other's share: the
//! residual alone cannot tell them apart, and an omitted field is mostly absorbed by the
//! estimates (its residual is small for its effect), so a current error's residual taken as
//! truncation inflates every sd many times over (with Gaussian current errors of known sd and no
//! truncation, `tests/selfcal_dac.rs`, an excess of 39 % over R_i, a chance fluctuation of one
//! realisation, taken as τ² made the sd ~100 times too large), while leaving the truncation out
//! beside the currents (the earlier rule: κ² = max(1, excess/R_i), τ² = 0; still the rule with
//! [`SelfCalParams::tail_degrees`] 0) makes the sd too small where it matters. On the paper lab
//! (48 OPM channels, its 16-bit DAC, seeds 2022–2029, position / angle / gain) the RMS z are 1.21 /
//! 1.40 / 1.25 with 8 references and 1.14 / 1.09 / 1.20 with 16, against 1.35 / 1.57 / 1.47 and
//! 1.62 / 1.65 / 1.83 by the earlier rule, and near 1 (0.98–1.12, 0.93–1.06) with Gaussian current
//! errors of the same size (the DAC's errors are deterministic: a remaining 10–40 %). With 4
//! references (errors of 5 mm, beyond the linearisation) they are 1.62 / 1.86 / 1.62. The
//! truncation term alone (no DAC) is itself too small there (RMS z 1.3–2.0): the true fields'
//! spectrum is extrapolated well (degree 5 at 0.8–1.4 % of degree 4, the extrapolation 1.0–1.4 %),
//! but a real tail is absorbed by the estimates more than independent coefficients of that
//! spectrum would be (with the true coefficients' magnitudes as the prior, the fitted τ² is 0.4–0.6
//! and the RMS z still 1.1–1.7), which no scale fitted to the residual can see. A single-coil
//! excitation's current error is a per-coil scale: the coefficients (first run) or the drifts
//! (later runs) take it, and it needs no term. The terms change the sd only, not the estimate,
//! which keeps the current errors.

use std::collections::{BTreeMap, HashMap};

mod components;
pub mod references;

use levenberg_marquardt::LeastSquaresProblem;
use nalgebra::{DMatrix, DVector};

use super::fit::{self, GroupProblem};
use super::{calibrate, CalibrateParams, Channel, ChannelResult, Excitation, GroupData};
use super::{Nominal, Start, Status};
use crate::damped;
use crate::model::Model;
use crate::vsh;
use crate::{Error, Refused, Vec3};

/// The known geometry and gain of a reference channel.
#[derive(Clone, Copy, Debug)]
pub struct Reference {
    /// Position (m).
    pub position: Vec3,
    /// Unit sensitive axis.
    pub axis: Vec3,
    /// Gain (V/T).
    pub gain: f64,
}

/// Where the fit starts.
#[derive(Clone, Copy)]
pub enum SelfStart<'a> {
    /// A prior model (e.g. from a mapping): its coefficients (truncated or padded to lmax) and each
    /// channel calibrated with it.
    Prior(&'a Model),
    /// The channels' nominal geometry (channels.tsv), coefficients fitted to it.
    Nominal,
    /// A self-calibration of the same coils, excitations, channels and runs (e.g. with other
    /// references): its coefficients, drifts and every channel's estimate (a former reference's
    /// estimate is its given geometry). Its origin is kept unless [`SelfCalParams::origin`] says
    /// otherwise.
    Solution(&'a SelfCalibration),
}

/// Options of [`self_calibrate`].
#[derive(Clone, Debug)]
pub struct SelfCalParams {
    /// Highest VSH degree of the coils' fields.
    pub lmax: usize,
    /// Expansion origin; the prior's, else the mean of the start positions, when `None`.
    pub origin: Option<Vec3>,
    /// Most LM iterations (1000: with few references the gauge is weakly fixed and LM creeps, e.g.
    /// 756 iterations for the 100-channel helmet with 4 references).
    pub max_iterations: usize,
    /// Relative decrease of the cost below which the fit has converged.
    pub tolerance: f64,
    /// Relative singular value of the references' gauge matrix below which a gauge mode is free.
    pub gauge_tolerance: f64,
    /// Relative eigenvalue of the equilibrated reduced normal matrix below which the coefficients are
    /// not determined.
    pub rank_tolerance: f64,
    /// The per-channel calibration of the start, and the thresholds of the statuses.
    pub calibrate: CalibrateParams,
    /// Per input channel, the session it was recorded in (channels recorded together share one);
    /// empty: all in one session. Each session beyond the first gets its own scale per coil.
    pub sessions: Vec<usize>,
    /// Whether a session's single-coil responses and its designed-excitation responses are two
    /// separate recordings (runs), each with its own coil currents.
    pub separate_runs: bool,
    /// Whether a run's coil currents drift by one scale common to all coils (a common supply or
    /// temperature) rather than each coil by its own.
    pub common_drift: bool,
    /// Degrees beyond lmax whose omitted fields the uncertainty counts (module doc; 0: none, the
    /// residual-scaled σ² alone). Used with known standard errors only.
    pub tail_degrees: usize,
    /// Per input excitation, per coil, the sd of its current, in the units of the excitations'
    /// currents (A): the coil drive's resolution (a DAC's quantization), an error common to all
    /// channels of an excitation. A designed excitation's currents with an sd are unknowns of the
    /// fit with a prior of it ([`SelfCalParams::fit_designed_currents`]); otherwise (and for a
    /// single coil) the uncertainty counts it as a known error (module doc, "Uncertainty";
    /// [`designed_current_sd`] gives one sd to every designed current). Empty, or 0 where the
    /// current is exact. Used with known standard errors only.
    pub current_sd: Vec<Vec<f64>>,
    /// The reference check ([`references`]): each reference sensor is freed in turn and refitted
    /// from the solution; when one lands farther from its given geometry than this many sd (7, as
    /// the normal deviate of its χ²), the references disagree with the data (or the sd are too
    /// small) and no free channel is `ok`. A free channel is `ok` only when the check ran and
    /// passed: `None` (not checked), or fewer than three reference sensors (it cannot run), leaves
    /// every free channel that passed its fit `unverified`.
    pub reference_check: Option<f64>,
    /// Whether a prior model ([`SelfStart::Prior`]) that carries its error estimate
    /// ([`crate::model::ModelError`]) enters the fit as information, a Gaussian prior on the
    /// coefficients (module doc, "The mapping as information"), not only as its start.
    pub mapping_information: bool,
    /// Whether the designed excitations' currents with an sd in [`SelfCalParams::current_sd`]
    /// are unknowns of the fit, each offset with a Gaussian prior of that sd (module doc, "The
    /// excitations' currents"), rather than a known error the uncertainty counts. Used with
    /// known standard errors only.
    pub fit_designed_currents: bool,
}

/// [`SelfCalParams::current_sd`] with `sd` for every nonzero coil current of every designed (not
/// single-coil) excitation of `excitations`: a drive whose currents are set to a resolution.
pub fn designed_current_sd(excitations: &[Excitation], sd: f64) -> Vec<Vec<f64>> {
    excitations
        .iter()
        .map(|e| {
            let designed = !e.is_single_coil();
            e.currents
                .iter()
                .map(|&i| if designed && i != 0.0 { sd } else { 0.0 })
                .collect()
        })
        .collect()
}

impl Default for SelfCalParams {
    fn default() -> Self {
        SelfCalParams {
            lmax: 3,
            origin: None,
            max_iterations: 1000,
            tolerance: 1e-10,
            gauge_tolerance: 1e-6,
            rank_tolerance: 1e-13,
            calibrate: CalibrateParams::default(),
            sessions: Vec::new(),
            separate_runs: false,
            common_drift: false,
            tail_degrees: 3,
            current_sd: Vec::new(),
            reference_check: Some(7.0),
            mapping_information: true,
            fit_designed_currents: true,
        }
    }
}

/// What a self-calibration did, and how well the data determine it.
#[derive(Clone, Debug)]
pub struct SelfCalReport {
    /// Unknowns: coefficients, free positions and gains.
    pub unknowns: usize,
    /// Independent responses (per channel at most the number of coils).
    pub data: usize,
    /// Responses used (observations).
    pub observations: usize,
    /// Reference channels used.
    pub references: usize,
    /// Free channels fitted.
    pub fitted: usize,
    /// Singular values of the references' gauge matrix (translation, rotation, dilation, gain), largest
    /// first: how firmly the references fix the 8 gauge parameters.
    pub gauge_singular_values: Vec<f64>,
    /// LM iterations.
    pub iterations: usize,
    /// Whether the cost stopped decreasing within the tolerance.
    pub converged: bool,
    /// Weighted cost ρᵀρ at the start and at the end.
    pub cost_start: f64,
    /// See `cost_start`.
    pub cost_end: f64,
    /// σ̂ of the weighted residuals, √(ρᵀρ/(n − p)).
    pub residual_sd: f64,
    /// Condition number of the equilibrated coefficient block after eliminating the channels (S).
    pub condition: f64,
    /// Per coil, ‖y − ŷ‖/‖y‖ of the single-coil responses of the fitted and reference channels.
    pub coil_nrmse: Vec<f64>,
    /// Single-coil responses behind `coil_nrmse`.
    pub points: usize,
    /// The reference radius of the result (m): the largest distance of a channel from the origin.
    pub reference_radius: f64,
    /// The runs (recordings with their own coil currents), in order; the first is the model's.
    pub runs: Vec<String>,
    /// Per run, per coil, the relative change d_rj of the coil's current from the first run (0 for
    /// the first).
    pub drift: Vec<Vec<f64>>,
    /// Share of the residual ρᵀρ that the uncertainty attributes to the fields omitted beyond lmax
    /// (τ² R / ρᵀρ, module doc; 0 when not modelled).
    pub model_error_share: f64,
    /// Share of the residual that the designed excitations' current errors explain (R_i / ρᵀρ,
    /// module doc; 0 when not modelled).
    pub current_error_share: f64,
    /// κ: the factor on the declared current sd that the residual needs (at least 1; 0 when not
    /// modelled).
    pub current_error_scale: f64,
    /// σ₀: the factor on the responses' standard errors that the rest of the residual needs (1 when
    /// the noise explains it; NaN without standard errors).
    pub noise_scale: f64,
    /// Whether the responses came with standard errors.
    pub known_noise: bool,
    /// The reference check ([`references`]): one entry per reference sensor, empty when not
    /// asked for.
    pub reference_checks: Vec<references::ReferenceCheck>,
    /// Whether the references agree with the data: `None` when not checked, or no refit could be
    /// judged (none could be made, e.g. two reference sensors each fix the gauge and a third is
    /// needed; or none converged within the limit).
    pub references_consistent: Option<bool>,
    /// Coefficients the mapping model's covariance informed (module doc, "The mapping as
    /// information"; 0: none).
    pub informed: usize,
    /// (x − x₀)ᵀ P (x − x₀) of the informed coefficients at the solution: how far the array moved
    /// the mapping model's coefficients, against their covariance (of the order of `informed`
    /// where the two agree; NaN when none were informed).
    pub prior_chi2: f64,
    /// φ: the factor on the mapping model's sd that the data asked (module doc, "The mapping as
    /// information"; at least 1, NaN when none were informed).
    pub prior_scale: f64,
    /// Why a mapping model given to start from did not inform the fit (it was a start only).
    pub prior_unused: Option<String>,
    /// Designed currents fitted as unknowns ([`SelfCalParams::fit_designed_currents`]; 0: none).
    pub fitted_currents: usize,
    /// Per input excitation, per coil, the fitted offset δi of its current from the given one (A;
    /// 0 where the current is not an unknown).
    pub current_offsets: Vec<Vec<f64>>,
}

impl SelfCalReport {
    /// The reference check's reference sensor of the largest deviate, and how many refits it
    /// judged ([`references::Freed::judged`]); `None` when none was.
    pub fn largest_reference_deviate(&self) -> Option<(&references::ReferenceCheck, usize)> {
        let freed: Vec<(&references::ReferenceCheck, f64)> = self
            .reference_checks
            .iter()
            .filter_map(|c| {
                c.outcome
                    .as_ref()
                    .ok()
                    .filter(|f| f.judged)
                    .map(|f| (c, f.z))
            })
            .collect();
        let n = freed.len();
        freed
            .into_iter()
            .max_by(|a, b| a.1.total_cmp(&b.1))
            .map(|(c, _)| (c, n))
    }
}

/// The result of [`self_calibrate`].
#[derive(Clone, Debug)]
pub struct SelfCalibration {
    /// The coils' fields as estimated (VSH about the origin, per ampere).
    pub model: Model,
    /// One result per input channel, in input order; references are written at their given geometry
    /// with zero uncertainty.
    pub results: Vec<ChannelResult>,
    /// What was done.
    pub report: SelfCalReport,
    /// Per fitted sensor group, the covariance of its parameters.
    pub covariances: Vec<SensorCovariance>,
    /// Per input channel, whether it took part in the joint fit (fitted, or held as a reference);
    /// not: excluded, unusable, or its start failed.
    pub took_part: Vec<bool>,
}

/// The covariance of one fitted sensor group's parameters [r, **g**_1, …] (position in m, vector
/// gains in V/T; the same Σ as the group's sd in [`SelfCalibration::results`]).
#[derive(Clone, Debug)]
pub struct SensorCovariance {
    /// The group's channels, as indices of the input channels, in the order of their gains.
    pub channels: Vec<usize>,
    /// (3 + 3 · channels)².
    pub matrix: DMatrix<f64>,
}

/// A model of `coils` with no field (lmax 1, zero coefficients, origin 0): what
/// [`super::assemble`] needs to turn responses into channels and excitations when no prior model is
/// given (only the coil names and currents matter to [`self_calibrate`]).
pub fn coil_template(coils: Vec<String>) -> Result<Model, Error> {
    let n = coils.len();
    Model::new(
        Vec3::zeros(),
        coils,
        DMatrix::zeros(vsh::n_coeffs(1), n),
        0.1,
    )
}

/// The names of the 8 gauge parameters, in the order of [`gauge_matrix`]'s columns.
pub const GAUGE_NAMES: [&str; 8] = [
    "translation x",
    "translation y",
    "translation z",
    "rotation about x",
    "rotation about y",
    "rotation about z",
    "dilation",
    "gain scale",
];

/// The references' motions under the 8 gauge generators (module doc): rows δr/R (3) and δ**g**/|**g**|
/// (3) per reference, columns as [`GAUGE_NAMES`].
pub fn gauge_matrix(references: &[Reference], origin: &Vec3, radius: f64) -> DMatrix<f64> {
    let mut m = DMatrix::zeros(6 * references.len(), 8);
    for (i, r) in references.iter().enumerate() {
        let u = (r.position - origin) / radius;
        let n = r.axis.normalize();
        for a in 0..3 {
            let e = Vec3::ith(a, 1.0);
            let dr = e.cross(&u);
            let dg = e.cross(&n);
            for b in 0..3 {
                m[(6 * i + b, a)] = e[b];
                m[(6 * i + b, 3 + a)] = dr[b];
                m[(6 * i + 3 + b, 3 + a)] = dg[b];
            }
        }
        for b in 0..3 {
            m[(6 * i + b, 6)] = u[b];
            m[(6 * i + 3 + b, 7)] = n[b];
        }
    }
    m
}

/// The gauge modes the references leave free, each described in words, and the singular values of
/// the gauge matrix (largest first).
pub fn gauge_modes(
    references: &[Reference],
    origin: &Vec3,
    radius: f64,
    tolerance: f64,
) -> (Vec<String>, Vec<f64>) {
    if references.is_empty() {
        return (
            vec!["all 8: 3 translations, 3 rotations, a dilation and the gain scale".to_string()],
            vec![0.0; 8],
        );
    }
    let m = gauge_matrix(references, origin, radius);
    let svd = m.clone().svd(false, false);
    let mut order: Vec<usize> = (0..svd.singular_values.len()).collect();
    order.sort_by(|&a, &b| svd.singular_values[b].total_cmp(&svd.singular_values[a]));
    let mut sv: Vec<f64> = order.iter().map(|&i| svd.singular_values[i]).collect();
    sv.resize(8, 0.0);
    let top = sv[0].max(f64::MIN_POSITIVE);
    let mut free = Vec::new();
    // Directions of the 8-space outside the row space of m (rank-deficient m has fewer rows than 8).
    let rank = sv.iter().filter(|s| **s > tolerance * top).count();
    if rank < 8 {
        // Null space: complete the row space by the eigenvectors of mᵀm with small eigenvalues.
        let eig = (m.transpose() * &m).symmetric_eigen();
        let mut idx: Vec<usize> = (0..8).collect();
        idx.sort_by(|&a, &b| eig.eigenvalues[a].total_cmp(&eig.eigenvalues[b]));
        for &i in idx.iter().take(8 - rank) {
            let v = eig.eigenvectors.column(i).into_owned();
            free.push(describe_mode(&v, origin, radius));
        }
    }
    (free, sv)
}

/// A unit-vector component rounded to 3 decimals, without a negative zero.
fn clean(x: f64) -> f64 {
    let v = (x * 1e3).round() / 1e3;
    if v == 0.0 {
        0.0
    } else {
        v
    }
}

/// A point in mm, without negative zeros.
fn mm(p: &Vec3) -> String {
    let c = |x: f64| {
        let v = (x * 1e4).round() / 10.0;
        if v == 0.0 {
            0.0
        } else {
            v
        }
    };
    format!("({:.1}, {:.1}, {:.1}) mm", c(p.x), c(p.y), c(p.z))
}

/// A gauge direction in words: the gain scale, a dilation about a point, a rotation about an axis
/// through a point, or a translation.
fn describe_mode(v: &DVector<f64>, origin: &Vec3, radius: f64) -> String {
    let t = Vec3::new(v[0], v[1], v[2]);
    let w = Vec3::new(v[3], v[4], v[5]);
    let (eps, eta) = (v[6], v[7]);
    let big = v.amax();
    let mut parts = Vec::new();
    if eps.abs() > 1e-3 * big {
        // δr = t + ε u vanishes at u = −t/ε: a dilation about that point.
        let p = origin - t / eps * radius;
        parts.push(format!("a dilation about {}", mm(&p)));
    } else if w.norm() > 1e-3 * big {
        let a = w.normalize();
        // δr = t + ω × u vanishes on the axis through u⊥ = ω × t / |ω|².
        let p = origin + a.cross(&t) / w.norm() * radius;
        // The axis's sign is arbitrary: show its largest component positive.
        let a = if a[a.iamax()] < 0.0 { -a } else { a };
        parts.push(format!(
            "a rotation about the axis ({:.3}, {:.3}, {:.3}) through {}",
            clean(a.x),
            clean(a.y),
            clean(a.z),
            mm(&p)
        ));
    } else if t.norm() > 1e-3 * big {
        let d = t.normalize();
        let d = if d[d.iamax()] < 0.0 { -d } else { d };
        parts.push(format!(
            "a translation along ({:.3}, {:.3}, {:.3})",
            clean(d.x),
            clean(d.y),
            clean(d.z)
        ));
    }
    if eta.abs() > 1e-3 * big {
        parts.push("the common gain scale (gains against coil-field strength)".to_string());
    }
    parts.join(" with ")
}

/// A sensor group of free channels: shared position, one gain vector per channel.
#[derive(Clone)]
struct Group {
    /// Indices into the channel list.
    members: Vec<usize>,
    data: GroupData,
    position: Vec3,
    gains: Vec<Vec3>,
}

/// A reference channel in the fit: its data, fixed geometry.
#[derive(Clone)]
struct Fixed {
    index: usize,
    data: GroupData,
    position: Vec3,
    gain: Vec3,
}

/// The normal equations of the joint problem at one point.
struct Normal {
    cost: f64,
    v: DMatrix<f64>,
    b: DVector<f64>,
    /// Per group: U_g, b_g, W_g.
    groups: Vec<(DMatrix<f64>, DVector<f64>, DMatrix<f64>)>,
    /// Per fit excitation, M_e = Σ w² a aᵀ over every channel's responses to it.
    sums: Vec<DMatrix<f64>>,
    /// Per fit excitation, m_e = Σ w ρ a over every channel's responses to it.
    grads: Vec<DVector<f64>>,
    /// Per group, per fit excitation it responded to, Q_e = Σ (−w a) (its Jacobian row).
    q: Vec<Couplings>,
}

/// A group's Q_e = Σ (−w a) J_row per fit excitation ([`add_coefficient_terms`]), in excitation
/// order (the sums are then formed in one order, and a fit repeats to the bit).
type Couplings = BTreeMap<usize, DMatrix<f64>>;

/// The fixed parts of the problem: excitation currents, basis, origin, radius, and the run of each
/// excitation (the fit's excitations are the pairs of an input excitation and a run it was recorded
/// in; run 0 holds the coils' currents as given, every other run r scales coil j by 1 + d_rj).
struct Frame<'a> {
    coils: &'a [String],
    currents: Vec<Vec<f64>>,
    names: Vec<String>,
    origin: Vec3,
    radius: f64,
    lmax: usize,
    /// Per excitation, its run.
    run: Vec<usize>,
    /// Number of runs (1: no drift parameters).
    runs: usize,
    /// Whether a run's drift is one scale common to all coils rather than one per coil.
    common: bool,
    /// The mapping model's coefficients as information ([`Prior`]), when given.
    prior: Option<&'a Prior>,
    /// Per excitation, the input excitation it is a run of (the row of its currents' offsets in
    /// the drive, [`Frame::set_current`]).
    source: Vec<usize>,
    /// The designed currents that are unknowns (module doc, "The excitations' currents"): (input
    /// excitation E, coil j, prior sd σ_Ej in A), sorted; their offsets δi_Ej follow the drifts
    /// in the global parameters.
    unknown_currents: Vec<(usize, usize, f64)>,
}

/// The drive's state, (runs + input excitations) × N: row r < runs holds run r's drifts d_rj (row
/// 0 zero), row runs + E the offsets δi_Ej (A) of input excitation E's currents from their given
/// values (zero but where [`Frame::unknown_currents`] has them). With only `runs` rows there are
/// no offsets.
type Drive = DMatrix<f64>;

impl Frame<'_> {
    fn k(&self) -> usize {
        vsh::n_coeffs(self.lmax)
    }

    fn model(&self, beta: &DMatrix<f64>) -> Model {
        Model::new(self.origin, self.coils.to_vec(), beta.clone(), self.radius)
            .expect("coefficient shape set by the frame")
    }

    /// The currents of excitation `e` as they flowed in its run: (i_ej + δi_ej) (1 + d_rj).
    fn effective(&self, e: usize, drive: &Drive) -> Vec<f64> {
        (0..self.coils.len())
            .map(|j| self.set_current(e, j, drive) * self.run_gain(e, j, drive))
            .collect()
    }

    /// The current of coil j in excitation `e` as the drive set it, i_ej + δi_ej (δ the offset
    /// of its input excitation where that is an unknown; a zero current stays zero).
    fn set_current(&self, e: usize, j: usize, drive: &Drive) -> f64 {
        let i = self.currents[e][j];
        let row = self.runs + self.source.get(e).copied().unwrap_or(0);
        if i == 0.0 || drive.nrows() <= row {
            i
        } else {
            i + drive[(row, j)]
        }
    }

    /// 1 + d_rj: coil j's drift in excitation `e`'s run (1 in the first run).
    fn run_gain(&self, e: usize, j: usize, drive: &Drive) -> f64 {
        let r = self.run[e];
        if r == 0 {
            1.0
        } else {
            1.0 + drive[(r, j)]
        }
    }

    /// The unknown offset of coil j's current in excitation `e` (its index among
    /// [`Frame::unknown_currents`]), if it is one.
    fn offset_of(&self, e: usize, j: usize) -> Option<usize> {
        let src = *self.source.get(e)?;
        self.unknown_currents
            .binary_search_by(|&(s, c, _)| (s, c).cmp(&(src, j)))
            .ok()
    }

    /// The global parameters (per-coil layout) that scale coil j's current ĩ_ej = (i_ej +
    /// δi_ej) (1 + d_rj) in excitation `e`, each with ∂ĩ_ej/∂(it): its drift d_rj (run r > 0)
    /// with i_ej + δi_ej, its offset δi_ej (an unknown) with 1 + d_rj. Its derivative of the
    /// residuals is then ∂ρ/∂p = −w (∂ĩ_ej/∂p) a·x_j.
    fn scales(&self, e: usize, j: usize, drive: &Drive) -> Vec<(usize, f64)> {
        let r = self.run[e];
        let mut out = Vec::with_capacity(2);
        if r > 0 {
            out.push((self.drift_row(r, j), self.set_current(e, j, drive)));
        }
        if let Some(u) = self.offset_of(e, j) {
            out.push((self.offset_row(u), self.run_gain(e, j, drive)));
        }
        out
    }

    /// The global row (per-coil layout) of coil j's drift in run r > 0.
    fn drift_row(&self, r: usize, j: usize) -> usize {
        (self.k() + r - 1) * self.coils.len() + j
    }

    /// The global row (per-coil layout) of unknown current `u`.
    fn offset_row(&self, u: usize) -> usize {
        (self.k() + self.runs - 1) * self.coils.len() + u
    }

    fn excitations(&self, model: &Model, drift: &DMatrix<f64>) -> Vec<Excitation> {
        (0..self.names.len())
            .map(|e| Excitation::from_currents(model, &self.names[e], &self.effective(e, drift)))
            .collect()
    }

    /// Global parameters of the per-coil layout: the K N coefficients, then (runs − 1) N drifts,
    /// then the unknown currents' offsets.
    fn n_global_full(&self) -> usize {
        (self.k() + self.runs - 1) * self.coils.len() + self.unknown_currents.len()
    }

    /// Global parameters of the fit: the per-coil layout, or one drift per run if common.
    fn n_global(&self) -> usize {
        if self.common {
            self.k() * self.coils.len() + self.runs - 1 + self.unknown_currents.len()
        } else {
            self.n_global_full()
        }
    }

    /// T with (per-coil layout) = T (fit's layout): the identity, or each run's common drift
    /// copied to all its coils.
    fn reduction(&self) -> Option<DMatrix<f64>> {
        if !self.common || self.runs == 1 {
            return None;
        }
        let (kn, n) = (self.k() * self.coils.len(), self.coils.len());
        let mut t = DMatrix::zeros(self.n_global_full(), self.n_global());
        for i in 0..kn {
            t[(i, i)] = 1.0;
        }
        for r in 1..self.runs {
            for j in 0..n {
                t[(self.drift_row(r, j), kn + r - 1)] = 1.0;
            }
        }
        for u in 0..self.unknown_currents.len() {
            t[(self.offset_row(u), kn + self.runs - 1 + u)] = 1.0;
        }
        Some(t)
    }

    /// R^(l−1) per coefficient: β_k = x_k / R^(l−1) with x the coefficient of the field at unit radius.
    fn coefficient_scale(&self) -> Vec<f64> {
        (0..self.k())
            .map(|k| self.radius.powi(vsh::degree_order(k).0 as i32 - 1))
            .collect()
    }

    /// a_k = **g** · w_k((r − o)/R) for each coefficient.
    fn lead(&self, model: &Model, r: &Vec3, g: &Vec3) -> DVector<f64> {
        let mut w = vec![Vec3::zeros(); self.k()];
        model
            .basis()
            .fields(&((r - self.origin) / self.radius), &mut w);
        DVector::from_iterator(self.k(), w.iter().map(|w| g.dot(w)))
    }
}

/// A mapping model as information, and the scale φ² of its covariance where it is held (the
/// reference check's refits keep the solution's) rather than estimated.
pub(super) type Information<'a> = (&'a Model, Option<f64>);

/// A mapping model's coefficients as information (module doc, "The mapping as information"): a
/// Gaussian prior on the fit's coefficients of degree ≤ the model's, mean the model's coefficients
/// x₀ and covariance C ⊗ G ([`crate::model::ModelError`]: C the coils' residual covariance, G the
/// mapping's (SᵀS)⁻¹), both at unit radius (x = β R^(l−1)).
pub(super) struct Prior {
    /// x₀, K_p × N (K_p the model's coefficients per coil).
    x0: DMatrix<f64>,
    /// P = C⁻¹ ⊗ G⁻¹ at unit radius, (K_p N)², coil-major (row j K_p + a), divided by φ²
    /// ([`fit_with_prior_scale`]).
    info: std::cell::RefCell<DMatrix<f64>>,
    /// φ², the factor on the mapping's covariance C ⊗ G that the data ask (1 as given).
    scale: std::cell::Cell<f64>,
    /// Whether φ² is held as given, not estimated.
    held: std::cell::Cell<bool>,
}

/// The pseudo-inverse of a symmetric positive semi-definite matrix (eigenvalues below 1e-12 of
/// the largest dropped).
fn spd_pinv(a: &DMatrix<f64>) -> DMatrix<f64> {
    let eig = a.clone().symmetric_eigen();
    let top = eig.eigenvalues.amax();
    let inv = eig
        .eigenvalues
        .map(|x| if x > 1e-12 * top { 1.0 / x } else { 0.0 });
    &eig.eigenvectors * DMatrix::from_diagonal(&inv) * eig.eigenvectors.transpose()
}

impl Prior {
    /// The information of `model` for a fit about `origin` with reference radius `radius` at
    /// `lmax`, or why there is none: the model carries no error estimate, is about another
    /// origin, or has more degrees than the fit (its coefficients of degree ≤ lmax would be a
    /// marginal of a different expansion than the fit's truncated one).
    pub(super) fn new(
        model: &Model,
        origin: &Vec3,
        radius: f64,
        lmax: usize,
    ) -> Result<Prior, String> {
        let Some(err) = &model.error else {
            return Err(
                "the mapping model carries no error estimate (model.json's `error`)".into(),
            );
        };
        if (model.origin - origin).norm() != 0.0 {
            return Err(
                "the mapping model is about another origin than the self-calibration".into(),
            );
        }
        let kp = model.coefficients.nrows();
        if kp > vsh::n_coeffs(lmax) {
            return Err(format!(
                "the mapping model has lmax {}, above the self-calibration's {lmax}: its coefficients \
                 of degree <= {lmax} are not the truncated fit's; self-calibrate at lmax {} or more to use them",
                model.lmax(),
                model.lmax()
            ));
        }
        let n = model.coils.len();
        if err.covariance.shape() != (n, n) || err.gram_inverse.shape() != (kp, kp) {
            return Err(
                "the mapping model's error estimate does not match its coefficients".into(),
            );
        }
        let scale: Vec<f64> = (0..kp)
            .map(|a| radius.powi(vsh::degree_order(a).0 as i32 - 1))
            .collect();
        let (cinv, ginv) = (spd_pinv(&err.covariance), spd_pinv(&err.gram_inverse));
        let info = DMatrix::from_fn(kp * n, kp * n, |r, c| {
            let (j, a, jj, b) = (r / kp, r % kp, c / kp, c % kp);
            cinv[(j, jj)] * ginv[(a, b)] / (scale[a] * scale[b])
        });
        let x0 = DMatrix::from_fn(kp, n, |a, j| model.coefficients[(a, j)] * scale[a]);
        Ok(Prior {
            x0,
            info: std::cell::RefCell::new(info),
            scale: std::cell::Cell::new(1.0),
            held: std::cell::Cell::new(false),
        })
    }

    /// Divides P by `ratio` (φ² times it).
    fn rescale(&self, ratio: f64) {
        *self.info.borrow_mut() /= ratio;
        self.scale.set(self.scale.get() * ratio);
    }

    /// The prior's χ² at β against its expectation m − tr(P S⁻¹) (`s_inv` the fit's S⁻¹, whose
    /// leading rows are the coefficients at unit radius with `k` per coil; at least 1).
    fn variance_ratio(
        &self,
        beta: &DMatrix<f64>,
        scale: &[f64],
        s_inv: &DMatrix<f64>,
        k: usize,
    ) -> f64 {
        let info = self.info.borrow();
        let (kp, m) = (self.x0.nrows(), info.nrows());
        let at = |r: usize| (r / kp) * k + r % kp;
        let mut trace = 0.0;
        for r in 0..m {
            for c in 0..m {
                trace += info[(r, c)] * s_inv[(at(c), at(r))];
            }
        }
        self.chi2(beta, scale) / (m as f64 - trace).max(1.0)
    }

    /// x − x₀ of the informed coefficients, coil-major.
    fn deviation(&self, x: &DMatrix<f64>) -> DVector<f64> {
        let kp = self.x0.nrows();
        DVector::from_fn(self.x0.len(), |r, _| {
            x[(r % kp, r / kp)] - self.x0[(r % kp, r / kp)]
        })
    }

    /// (x − x₀)ᵀ P (x − x₀) at the coefficients β (of the frame's degree, `scale` their
    /// [`Frame::coefficient_scale`]).
    fn chi2(&self, beta: &DMatrix<f64>, scale: &[f64]) -> f64 {
        let x = DMatrix::from_fn(beta.nrows(), beta.ncols(), |a, j| beta[(a, j)] * scale[a]);
        let d = self.deviation(&x);
        d.dot(&(&*self.info.borrow() * &d))
    }

    /// Coefficients informed (K_p N).
    fn informed(&self) -> usize {
        self.x0.len()
    }

    /// Adds the prior's terms to the normal equations (v, b) of the coefficients at unit radius
    /// `x` (per-coil layout, `k` coefficients per coil): P to v, P (x − x₀) to b; returns its cost
    /// (x − x₀)ᵀ P (x − x₀).
    fn add_to(
        &self,
        x: &DMatrix<f64>,
        k: usize,
        v: &mut DMatrix<f64>,
        b: &mut DVector<f64>,
    ) -> f64 {
        let kp = self.x0.nrows();
        let m = self.x0.len();
        let at = |r: usize| (r / kp) * k + r % kp;
        let info = self.info.borrow();
        let d = self.deviation(x);
        let pd = &*info * &d;
        for r in 0..m {
            b[at(r)] += pd[r];
            for c in 0..m {
                v[(at(r), at(c))] += info[(r, c)];
            }
        }
        d.dot(&pd)
    }
}

/// A run's key: (session, 0 for single coils or 1 for designed excitations when runs are separate).
type RunKey = (usize, usize);

/// A run in words.
fn describe_run(key: &RunKey, separate: bool) -> String {
    if separate {
        format!(
            "session {}'s {} run",
            key.0,
            ["single-coil", "designed-excitation"][key.1]
        )
    } else {
        format!("session {}", key.0)
    }
}

/// The fit's excitations and the runs they were recorded in ([`runs`]).
struct Runs {
    /// The runs, in order.
    keys: Vec<RunKey>,
    /// Per fit excitation, its run.
    run: Vec<usize>,
    /// Per fit excitation, the input excitation it is a run of.
    source: Vec<usize>,
    /// The fit's excitations.
    excitations: Vec<Excitation>,
    /// The channels, their responses renumbered to the fit's excitations.
    channels: Vec<Channel>,
}

/// The runs of the responses, each excitation's run, and the fit's excitations (one per pair of
/// an input excitation and a run it was recorded in, in input order) with the channels' responses
/// renumbered to them.
fn runs(
    excitations: &[Excitation],
    channels: &[Channel],
    sessions: &[usize],
    separate: bool,
) -> Result<Runs, Error> {
    if !sessions.is_empty() && sessions.len() != channels.len() {
        return Err(Error::Inconsistent(format!(
            "{} session entries for {} channels",
            sessions.len(),
            channels.len()
        )));
    }
    let key = |c: usize, e: usize| -> RunKey {
        let s = sessions.get(c).copied().unwrap_or(0);
        let kind = usize::from(separate && excitations[e].single_coil().is_none());
        (s, kind)
    };
    let mut keys: Vec<RunKey> = Vec::new();
    let mut pairs: Vec<(usize, RunKey)> = Vec::new();
    for (c, ch) in channels.iter().enumerate() {
        for r in &ch.responses {
            if r.excitation >= excitations.len() {
                return Err(Error::Inconsistent(format!(
                    "channel {}: a response to excitation {} of {}",
                    ch.name,
                    r.excitation,
                    excitations.len()
                )));
            }
            let k = key(c, r.excitation);
            keys.push(k);
            pairs.push((r.excitation, k));
        }
    }
    keys.sort_unstable();
    keys.dedup();
    pairs.sort_unstable();
    pairs.dedup();
    let run_of = |k: &RunKey| keys.binary_search(k).expect("a listed run");
    let index = |e: usize, k: &RunKey| pairs.binary_search(&(e, *k)).expect("a listed pair");
    let fit_exc = pairs.iter().map(|(e, _)| excitations[*e].clone()).collect();
    let run = pairs.iter().map(|(_, k)| run_of(k)).collect();
    let chans = channels
        .iter()
        .enumerate()
        .map(|(c, ch)| {
            let mut ch = ch.clone();
            for r in ch.responses.iter_mut() {
                r.excitation = index(r.excitation, &key(c, r.excitation));
            }
            ch
        })
        .collect();
    if keys.is_empty() {
        keys.push((0, 0));
    }
    Ok(Runs {
        keys,
        run,
        source: pairs.iter().map(|(e, _)| *e).collect(),
        excitations: fit_exc,
        channels: chans,
    })
}

/// Rebuilds the term rows of a group's table for the excitations `exc`.
fn refresh_table(data: &mut GroupData, exc: &[Excitation]) {
    data.table.clear();
    for &e in &data.row_excitation {
        data.table.extend_from_slice(&exc[e].beta);
    }
}

/// Where the normal equations are formed: the frame, the coefficients at unit radius x_kj = β_kj
/// R^(l−1) and the drifts d_rj.
struct Point<'a> {
    frame: &'a Frame<'a>,
    x: &'a DMatrix<f64>,
    drift: &'a DMatrix<f64>,
}

/// Adds a group's observations to the per-excitation sums M_e = Σ w² a aᵀ and m_e = Σ w ρ a (over
/// every channel), and, for a free group with Jacobian `jg`, returns W_g = J_Bᵀ J_g and its
/// per-excitation parts Q_e, at `at`.
fn add_coefficient_terms(
    at: &Point,
    data: &GroupData,
    rho: &DVector<f64>,
    leads: &[DVector<f64>],
    sums: &mut [(DMatrix<f64>, DVector<f64>)],
    jg: Option<&DMatrix<f64>>,
) -> Option<(DMatrix<f64>, Couplings)> {
    let (frame, x, drift) = (at.frame, at.x, at.drift);
    let k = frame.k();
    // Q_e = Σ (−w a) J_row per excitation of the group.
    let mut q: Couplings = BTreeMap::new();
    for (i, o) in data.observations.iter().enumerate() {
        let e = data.row_excitation[o.excitation];
        let a = &leads[o.channel];
        let (m, mv) = &mut sums[e];
        m.ger(o.weight * o.weight, a, a, 1.0);
        mv.axpy(o.weight * rho[i], a, 1.0);
        if let Some(j) = jg {
            q.entry(e)
                .or_insert_with(|| DMatrix::zeros(k, j.ncols()))
                .ger(-o.weight, a, &j.row(i).transpose(), 1.0);
        }
    }
    let j = jg?;
    let mut w_g = DMatrix::zeros(frame.n_global_full(), j.ncols());
    for (&e, q) in &q {
        let eff = frame.effective(e, drift);
        for (jc, (&ij, &ie)) in frame.currents[e].iter().zip(&eff).enumerate() {
            if ij != 0.0 {
                let mut blk = w_g.view_mut((jc * k, 0), (k, q.ncols()));
                blk += q * ie;
                // A drift or offset p of the current: ∂ρ/∂p = −w f a·x_j, row f x_jᵀ Q_e.
                let scales = frame.scales(e, jc, drift);
                if !scales.is_empty() {
                    let row = x.column(jc).transpose() * q;
                    for (p, f) in scales {
                        let mut dst = w_g.row_mut(p);
                        dst += &row * f;
                    }
                }
            }
        }
    }
    Some((w_g, q))
}

/// The cost and normal equations at the current state.
fn normal(
    frame: &Frame,
    beta: &DMatrix<f64>,
    drift: &DMatrix<f64>,
    groups: &mut [Group],
    fixed: &mut [Fixed],
) -> Option<Normal> {
    let model = frame.model(beta);
    let exc = frame.excitations(&model, drift);
    let k = frame.k();
    let n = frame.coils.len();
    // The coefficients at unit radius, x_kj = β_kj R^(l−1): the leads' units.
    let scale = frame.coefficient_scale();
    let x = DMatrix::from_fn(k, n, |kk, j| beta[(kk, j)] * scale[kk]);
    let at = Point {
        frame,
        x: &x,
        drift,
    };
    let mut sums = vec![(DMatrix::zeros(k, k), DVector::zeros(k)); exc.len()];
    let mut cost = 0.0;
    for f in fixed.iter_mut() {
        refresh_table(&mut f.data, &exc);
        let p = f.data.problem(&model, f.position, &[f.gain]);
        let rho = p.residuals()?;
        cost += rho.norm_squared();
        let leads = [frame.lead(&model, &f.position, &f.gain)];
        add_coefficient_terms(&at, &f.data, &rho, &leads, &mut sums, None);
    }
    let mut out = Vec::with_capacity(groups.len());
    let mut couplings = Vec::with_capacity(groups.len());
    for g in groups.iter_mut() {
        refresh_table(&mut g.data, &exc);
        let p = g.data.problem(&model, g.position, &g.gains);
        let rho = p.residuals()?;
        let jac = p.jacobian()?;
        cost += rho.norm_squared();
        let leads: Vec<DVector<f64>> = g
            .gains
            .iter()
            .map(|gc| frame.lead(&model, &g.position, gc))
            .collect();
        let (w_g, q) = add_coefficient_terms(&at, &g.data, &rho, &leads, &mut sums, Some(&jac))
            .expect("a Jacobian was given");
        let u = jac.transpose() * &jac;
        let bg = jac.transpose() * &rho;
        out.push((u, bg, w_g));
        couplings.push(q);
    }
    let (mut v, mut b) = coefficient_block(&at, &sums);
    if let Some(p) = frame.prior {
        cost += p.add_to(&x, k, &mut v, &mut b);
    }
    cost += add_current_prior(frame, drift, &mut v, &mut b);
    if let Some(t) = frame.reduction() {
        let tt = t.transpose();
        v = &tt * v * &t;
        b = &tt * b;
        for (_, _, w) in out.iter_mut() {
            *w = &tt * &*w;
        }
    }
    Some(Normal {
        cost,
        v,
        b,
        groups: out,
        grads: sums.iter().map(|(_, mv)| mv.clone()).collect(),
        sums: sums.into_iter().map(|(m, _)| m).collect(),
        q: couplings,
    })
}

/// The global block of the normal equations (per-coil layout) from the per-excitation sums `sums`
/// (M_e, m_e): V = Σ_e (ĩ_e ĩ_eᵀ) ⊗ M_e and b = J_Bᵀ ρ = −Σ_e ĩ_e ⊗ m_e (∂ρ/∂x_kj = −w ĩ_ej a_k, ĩ
/// the currents as they flowed); for a drift or an offset p of coil j's current
/// ([`Frame::scales`]), ∂ρ/∂p = −w (∂ĩ_ej/∂p) a·x_j. Without the offsets' prior
/// ([`add_current_prior`]).
fn coefficient_block(
    at: &Point,
    sums: &[(DMatrix<f64>, DVector<f64>)],
) -> (DMatrix<f64>, DVector<f64>) {
    let (frame, x, drift) = (at.frame, at.x, at.drift);
    let (k, n) = (frame.k(), frame.coils.len());
    let ng = frame.n_global_full();
    let mut v = DMatrix::zeros(ng, ng);
    let mut b = DVector::zeros(ng);
    for (e, (m, mv)) in sums.iter().enumerate() {
        let i_e = &frame.currents[e];
        let eff = frame.effective(e, drift);
        // Per coil, the drifts and offsets of its current ([`Frame::scales`]).
        let scales: Vec<Vec<(usize, f64)>> = (0..n).map(|j| frame.scales(e, j, drift)).collect();
        // M x_j per coil, for their rows.
        let mx: Vec<DVector<f64>> = if scales.iter().any(|s| !s.is_empty()) {
            (0..n).map(|j| m * x.column(j)).collect()
        } else {
            vec![]
        };
        for (jc, &ij) in i_e.iter().enumerate() {
            if ij == 0.0 {
                continue;
            }
            b.rows_mut(jc * k, k).axpy(-eff[jc], mv, 1.0);
            for &(p, f) in &scales[jc] {
                b[p] -= f * x.column(jc).dot(mv);
            }
            for (jd, &id) in i_e.iter().enumerate() {
                if id == 0.0 {
                    continue;
                }
                let mut blk = v.view_mut((jc * k, jd * k), (k, k));
                blk += m * (eff[jc] * eff[jd]);
                for &(p, f) in &scales[jc] {
                    // p (of coil jc) against x_jd, both ways, and against those of coil jd.
                    let c = &mx[jc] * (f * eff[jd]);
                    for kk in 0..k {
                        v[(p, jd * k + kk)] += c[kk];
                        v[(jd * k + kk, p)] += c[kk];
                    }
                    for &(p2, f2) in &scales[jd] {
                        v[(p, p2)] += f * f2 * x.column(jc).dot(&mx[jd]);
                    }
                }
            }
        }
    }
    (v, b)
}

/// Adds the unknown currents' prior (module doc, "The excitations' currents") to the normal
/// equations (v, b) of the per-coil layout: each offset δi_Ej a residual δi_Ej / σ_Ej, so 1/σ² on
/// its diagonal and δi/σ² in its gradient; returns its cost Σ (δi/σ)².
fn add_current_prior(
    frame: &Frame,
    drive: &Drive,
    v: &mut DMatrix<f64>,
    b: &mut DVector<f64>,
) -> f64 {
    let mut cost = 0.0;
    for (u, &(src, j, sd)) in frame.unknown_currents.iter().enumerate() {
        let delta = drive[(frame.runs + src, j)];
        let row = frame.offset_row(u);
        v[(row, row)] += 1.0 / (sd * sd);
        b[row] += delta / (sd * sd);
        cost += (delta / sd).powi(2);
    }
    cost
}

/// Solves a symmetric positive-definite system after Jacobi equilibration; `None` if not definite.
fn spd_solve(a: &DMatrix<f64>, rhs: &DVector<f64>) -> Option<DVector<f64>> {
    let d: Vec<f64> = (0..a.nrows())
        .map(|i| {
            let x = a[(i, i)];
            if x > 0.0 {
                1.0 / x.sqrt()
            } else {
                1.0
            }
        })
        .collect();
    let scaled = DMatrix::from_fn(a.nrows(), a.ncols(), |i, j| a[(i, j)] * d[i] * d[j]);
    let chol = scaled.cholesky()?;
    let y = chol.solve(&DVector::from_fn(rhs.len(), |i, _| rhs[i] * d[i]));
    Some(DVector::from_fn(y.len(), |i, _| y[i] * d[i]))
}

/// The LM step (δx for the coefficients at unit radius, δp per group) at damping λ (relative to the
/// diagonal); with `coefficients_only` the groups stay fixed.
fn step(
    nm: &Normal,
    lambda: f64,
    coefficients_only: bool,
) -> Option<(DVector<f64>, Vec<DVector<f64>>)> {
    let damp = |m: &DMatrix<f64>| {
        let mut m = m.clone();
        for i in 0..m.nrows() {
            let d = m[(i, i)];
            m[(i, i)] = d + lambda * d.max(1e-300);
        }
        m
    };
    let mut s = damp(&nm.v);
    let mut rhs = -nm.b.clone();
    if coefficients_only {
        // A zero coefficient column (a coil no channel sees) stays zero.
        for i in 0..s.nrows() {
            if s[(i, i)] == 0.0 {
                s[(i, i)] = 1.0;
            }
        }
        return Some((spd_solve(&s, &rhs)?, vec![]));
    }
    let mut solved = Vec::with_capacity(nm.groups.len());
    for (u, bg, w) in &nm.groups {
        let u = damp(u);
        let chol = u.cholesky()?;
        let uinv_wt = chol.solve(&w.transpose());
        let uinv_b = chol.solve(bg);
        s -= w * &uinv_wt;
        rhs += w * &uinv_b;
        solved.push((uinv_wt, uinv_b));
    }
    for i in 0..s.nrows() {
        if s[(i, i)] <= 0.0 {
            s[(i, i)] = 1e-300;
        }
    }
    let dx = spd_solve(&s, &rhs)?;
    let dp = solved
        .iter()
        .map(|(uinv_wt, uinv_b)| -(uinv_b + uinv_wt * &dx))
        .collect();
    Some((dx, dp))
}

/// The truncation term of the uncertainty (module doc, "Uncertainty"): for the omitted degrees
/// lmax + 1 ..= lmax + `degrees`, with prior sd σ_t per omitted coefficient from the fitted spectrum,
/// G = Jᵀ J_t diag(σ) and Z = H⁻¹ G by the Schur complement. Returns tr((I − P) F Fᵀ) = ‖F‖² −
/// tr(Gᵀ Z) (the residual the omitted fields leave, at unit amplitude) and Z's group blocks (`None`
/// for a singular group), in the solver's scaled parameters; given the current errors' columns,
/// with the cross Gram F_tᵀ F_i. Leaves the tables of `state`'s groups and references at the
/// extended frame's excitations.
fn truncation_term(
    frame: &Frame,
    state: &mut State,
    schur: &Schur,
    degrees: usize,
    currents: Option<&CurrentCols>,
) -> Option<TailTerm> {
    let (beta, drift) = (&state.beta, &state.drift);
    let lmax_ext = (frame.lmax + degrees).min(vsh::MAX_LMAX);
    if lmax_ext == frame.lmax {
        return None;
    }
    let ext = Frame {
        coils: frame.coils,
        currents: frame.currents.clone(),
        names: frame.names.clone(),
        origin: frame.origin,
        radius: frame.radius,
        lmax: lmax_ext,
        run: frame.run.clone(),
        runs: frame.runs,
        common: frame.common,
        prior: None,
        source: frame.source.clone(),
        unknown_currents: frame.unknown_currents.clone(),
    };
    let (k, kx, n) = (frame.k(), ext.k(), frame.coils.len());
    let mut beta_ext = DMatrix::zeros(kx, n);
    beta_ext.view_mut((0, 0), (k, n)).copy_from(beta);
    let nx = normal(&ext, &beta_ext, drift, &mut state.groups, &mut state.fixed)?;
    // Fit index → extended index; the omitted coefficients with their prior sd.
    let ng = frame.n_global();
    let map: Vec<usize> = (0..ng)
        .map(|i| {
            if i < k * n {
                (i / k) * kx + i % k
            } else {
                kx * n + (i - k * n)
            }
        })
        .collect();
    let sigma = tail_sd(frame, beta, lmax_ext);
    // (extended index, prior sd, coil, coefficient) of every omitted coefficient with a prior.
    let tail: Vec<(usize, f64, usize, usize)> = (0..n)
        .flat_map(|j| (k..kx).map(move |kk| (j * kx + kk, kk, j)))
        .map(|(t, kk, j)| (t, sigma[(kk - k, j)], j, kk))
        .filter(|(_, s, _, _)| *s > 0.0)
        .collect();
    if tail.is_empty() {
        return None;
    }
    let m = tail.len();
    let norm_f2: f64 = tail.iter().map(|&(t, s, _, _)| nx.v[(t, t)] * s * s).sum();
    let g_b = DMatrix::from_fn(ng, m, |i, c| nx.v[(map[i], tail[c].0)] * tail[c].1);
    let g_g: Vec<DMatrix<f64>> = nx
        .groups
        .iter()
        .map(|(_, _, w)| DMatrix::from_fn(w.ncols(), m, |a, c| w[(tail[c].0, a)] * tail[c].1))
        .collect();
    // F_tᵀ F_i: on excitation e, column t = (coil j_t, coefficient κ) is −w ĩ_ej_t a_κ σ_t and
    // current column (E, j) is −w f a·x_j, so their product is σ_t ĩ_ej_t f (M̃_e x_j)_κ, M̃_e the
    // extended per-excitation sum.
    let cross = currents.map(|cur| {
        let mut out = DMatrix::zeros(m, cur.gram.nrows());
        for (e, entries) in cur.entries.iter().enumerate() {
            if entries.is_empty() {
                continue;
            }
            let eff = frame.effective(e, drift);
            let mt = &nx.sums[e];
            for &(c, j, f) in entries {
                let v = mt.columns(0, k) * cur.x.column(j);
                for (row, &(_, st, jt, kk)) in tail.iter().enumerate() {
                    if eff[jt] != 0.0 {
                        out[(row, c)] += st * eff[jt] * f * v[kk];
                    }
                }
            }
        }
        out
    });
    Some(TailTerm {
        term: sandwich(g_b, g_g, norm_f2, &schur.group_parts, &schur.s_inv),
        cross,
    })
}

/// The truncation's error term ([`truncation_term`]).
pub(super) struct TailTerm {
    /// Its [`Term`].
    pub term: Term,
    /// F_tᵀ F_i, when the current errors are counted too.
    pub cross: Option<DMatrix<f64>>,
}

/// The current errors' columns of F_i ([`current_term`]).
pub(super) struct CurrentCols {
    /// Per fit excitation, its columns: (column, coil j, f = σ (1 + d_rj)).
    entries: Vec<Vec<(usize, usize, f64)>>,
    /// The coefficients at unit radius (K × N).
    x: DMatrix<f64>,
    /// F_iᵀ F_i.
    pub gram: DMatrix<f64>,
    /// F_iᵀ ρ (less Z_iᵀ Jᵀ ρ once the term is through the fit: Ũ_iᵀ ρ).
    pub proj: DVector<f64>,
}

/// An error term F of the weighted residuals (module doc, "Uncertainty") seen through the fit:
/// G = Jᵀ F, Z = H⁻¹ G and the residual it leaves.
pub(super) struct Term {
    /// tr((I − P) F Fᵀ) = ‖F‖² − tr(Gᵀ Z).
    pub resid: f64,
    /// G's global rows (the fit's layout) and each group's.
    pub g_b: DMatrix<f64>,
    /// See `g_b`.
    pub g_g: Vec<DMatrix<f64>>,
    /// Z's global rows.
    pub z_b: DMatrix<f64>,
    /// Z's group blocks (`None` for a singular group).
    pub z_g: Vec<Option<DMatrix<f64>>>,
}

impl Term {
    /// G₁ᵀ H⁻¹ G₂ = G₁ᵀ Z₂ for this term as 1 and `other` as 2 (singular groups left out, as in
    /// the covariance).
    pub fn gram_through_fit(&self, other: &Term) -> DMatrix<f64> {
        let mut out = self.g_b.transpose() * &other.z_b;
        for (g, z) in self.g_g.iter().zip(&other.z_g) {
            if let Some(z) = z {
                out += g.transpose() * z;
            }
        }
        out
    }
}

/// Z = H⁻¹ G by the Schur complement (module doc, "Uncertainty") for an error term F of the
/// weighted residuals given by G = Jᵀ F (`g_b` its global rows, `g_g` each group's) and ‖F‖²:
/// the [`Term`], with tr((I − P) F Fᵀ) = ‖F‖² − tr(Gᵀ Z), the residual F leaves.
fn sandwich(
    g_b: DMatrix<f64>,
    g_g: Vec<DMatrix<f64>>,
    norm_f2: f64,
    group_parts: &[Option<(DMatrix<f64>, DMatrix<f64>)>],
    s_inv: &DMatrix<f64>,
) -> Term {
    let mut rhs = g_b.clone();
    for (part, gg) in group_parts.iter().zip(&g_g) {
        if let Some((_, uinv_wt)) = part {
            rhs -= uinv_wt.transpose() * gg;
        }
    }
    let z_b = s_inv * rhs;
    let mut explained = g_b.dot(&z_b);
    let z_g = group_parts
        .iter()
        .zip(&g_g)
        .map(|(part, gg)| {
            part.as_ref().map(|(uinv, uinv_wt)| {
                let z = uinv * gg - uinv_wt * &z_b;
                explained += gg.dot(&z);
                z
            })
        })
        .collect();
    Term {
        resid: (norm_f2 - explained).max(0.0),
        g_b,
        g_g,
        z_b,
        z_g,
    }
}

/// The excitations' current errors (module doc, "Uncertainty"): every nonzero coil current i_Ej
/// of input excitation E off by an independent δi_Ej of sd σ_Ej = `sd[E][j]`, the same in every run
/// of E. F's column (E, j) is σ ∂ρ/∂i_Ej = −σ w (1 + d_rj) a·x_j on E's responses, so G = Jᵀ
/// F takes the per-excitation sums of the normal equations at the solution: for the coefficients
/// of coil j′, ĩ_ej′ (1 + d_rj) σ M_e x_j; for the drift of coil j′ in run r, i_ej′ (1 + d_rj) σ
/// x_j′ᵀ M_e x_j; for a group, (1 + d_rj) σ Q_eᵀ x_j; ‖F‖² = Σ_e Σ_j σ² (1 + d_rj)² x_jᵀ M_e x_j.
/// Returns the columns (with F_iᵀ F_i = Σ_e f f′ x_jᵀ M_e x_j′ over pairs of columns on e, and
/// F_iᵀ ρ = −Σ_e f x_jᵀ m_e), G's global rows (per-coil layout reduced to the fit's), its group
/// rows and ‖F‖², `None` when no current has an error.
#[allow(clippy::type_complexity)]
fn current_term(
    frame: &Frame,
    beta: &DMatrix<f64>,
    drift: &DMatrix<f64>,
    nm: &Normal,
    source: &[usize],
    sd: &[Vec<f64>],
) -> Option<(CurrentCols, DMatrix<f64>, Vec<DMatrix<f64>>, f64)> {
    let (k, n) = (frame.k(), frame.coils.len());
    let scale = frame.coefficient_scale();
    let x = DMatrix::from_fn(k, n, |kk, j| beta[(kk, j)] * scale[kk]);
    // Columns: (input excitation, coil) of every nonzero current with an sd that some response
    // saw and that is not an unknown of the fit.
    let sd_of = |src: usize, j: usize| sd.get(src).and_then(|r| r.get(j)).copied().unwrap_or(0.0);
    let mut cols: Vec<(usize, usize)> = Vec::new();
    for (e, &src) in source.iter().enumerate() {
        for (j, &i) in frame.currents[e].iter().enumerate() {
            let known = frame.offset_of(e, j).is_none();
            if i != 0.0 && known && sd_of(src, j) > 0.0 && !cols.contains(&(src, j)) {
                cols.push((src, j));
            }
        }
    }
    if cols.is_empty() {
        return None;
    }
    cols.sort_unstable();
    let col = |src: usize, j: usize| cols.binary_search(&(src, j)).ok();
    let m = cols.len();
    let mut g_b = DMatrix::zeros(frame.n_global_full(), m);
    let mut g_g: Vec<DMatrix<f64>> = nm
        .groups
        .iter()
        .map(|(u, _, _)| DMatrix::zeros(u.nrows(), m))
        .collect();
    let mut norm_f2 = 0.0;
    let mut entries = vec![Vec::new(); source.len()];
    let mut gram = DMatrix::zeros(m, m);
    let mut proj = DVector::zeros(m);
    for (e, &src) in source.iter().enumerate() {
        let eff = frame.effective(e, drift);
        let m_e = &nm.sums[e];
        for (j, &ij) in frame.currents[e].iter().enumerate() {
            let Some(c) = col(src, j).filter(|_| ij != 0.0) else {
                continue;
            };
            // σ (1 + d_rj): the derivative of the drifted current by the current as given.
            let f = sd_of(src, j) * frame.run_gain(e, j, drift);
            entries[e].push((c, j, f));
            let mx = m_e * x.column(j);
            norm_f2 += f * f * x.column(j).dot(&mx);
            proj[c] -= f * x.column(j).dot(&nm.grads[e]);
            for (jc, (&ic, &ec)) in frame.currents[e].iter().zip(&eff).enumerate() {
                if ic == 0.0 {
                    continue;
                }
                g_b.column_mut(c).rows_mut(jc * k, k).axpy(ec * f, &mx, 1.0);
                for (p, fp) in frame.scales(e, jc, drift) {
                    g_b[(p, c)] += fp * f * x.column(jc).dot(&mx);
                }
            }
            for (gg, q) in g_g.iter_mut().zip(&nm.q) {
                if let Some(q_e) = q.get(&e) {
                    gg.column_mut(c)
                        .axpy(f, &(q_e.transpose() * x.column(j)), 1.0);
                }
            }
        }
    }
    for (e, row) in entries.iter().enumerate() {
        let m_e = &nm.sums[e];
        for &(c1, j1, f1) in row {
            let mx = m_e * x.column(j1);
            for &(c2, j2, f2) in row {
                gram[(c2, c1)] += f1 * f2 * x.column(j2).dot(&mx);
            }
        }
    }
    let g_b = match frame.reduction() {
        Some(t) => t.transpose() * g_b,
        None => g_b,
    };
    Some((
        CurrentCols {
            entries,
            x,
            gram,
            proj,
        },
        g_b,
        g_g,
        norm_f2,
    ))
}

/// Prior sd of the omitted coefficients (at unit radius; rows lmax + 1 ..= `lmax_ext` by
/// coefficient, columns coils): per coil, the fitted per-degree mean square v_l = mean_m x_lm²
/// extrapolated geometrically, v_l = v_lmax q^(l − lmax), q the least-squares slope of ln v_l over
/// the degrees 2..=lmax (1 and 2 for lmax 2), at most 1 (a spectrum that does not decay is
/// continued flat). Only the shape matters: the amplitude is fitted to the residual.
fn tail_sd(frame: &Frame, beta: &DMatrix<f64>, lmax_ext: usize) -> DMatrix<f64> {
    let (k, n) = (frame.k(), frame.coils.len());
    let scale = frame.coefficient_scale();
    let lmax = frame.lmax;
    let kx = vsh::n_coeffs(lmax_ext);
    let mut out = DMatrix::zeros(kx - k, n);
    for j in 0..n {
        let mut v = vec![0.0; lmax + 1];
        for kk in 0..k {
            let l = vsh::degree_order(kk).0;
            v[l] += (beta[(kk, j)] * scale[kk]).powi(2);
        }
        // Mean over the 2l + 1 coefficients of degree l.
        for (l, x) in v.iter_mut().enumerate().skip(1) {
            *x /= (2 * l + 1) as f64;
        }
        let from = if lmax >= 3 { 2 } else { 1 };
        let pts: Vec<(f64, f64)> = (from..=lmax)
            .filter(|&l| v[l] > 0.0)
            .map(|l| (l as f64, v[l].ln()))
            .collect();
        if pts.len() < 2 || v[lmax] <= 0.0 {
            continue;
        }
        let mx = pts.iter().map(|p| p.0).sum::<f64>() / pts.len() as f64;
        let my = pts.iter().map(|p| p.1).sum::<f64>() / pts.len() as f64;
        let sxy: f64 = pts.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
        let sxx: f64 = pts.iter().map(|p| (p.0 - mx).powi(2)).sum();
        let ln_q = (sxy / sxx).min(0.0);
        for kk in k..kx {
            let l = vsh::degree_order(kk).0;
            out[(kk - k, j)] = (v[lmax] * (ln_q * (l - lmax) as f64).exp()).sqrt();
        }
    }
    out
}

/// Applies a step to the coefficients (at unit radius) and the groups.
#[allow(clippy::type_complexity)]
fn apply(
    frame: &Frame,
    beta: &DMatrix<f64>,
    drift: &DMatrix<f64>,
    groups: &[Group],
    dx: &DVector<f64>,
    dp: &[DVector<f64>],
) -> (DMatrix<f64>, DMatrix<f64>, Vec<(Vec3, Vec<Vec3>)>) {
    let k = frame.k();
    let n = frame.coils.len();
    let scale = frame.coefficient_scale();
    let mut nb = beta.clone();
    for j in 0..n {
        for kk in 0..k {
            nb[(kk, j)] += dx[j * k + kk] / scale[kk];
        }
    }
    let mut nd = drift.clone();
    if dx.len() > k * n {
        let full = frame.reduction().map_or_else(|| dx.clone(), |t| t * dx);
        for r in 1..frame.runs {
            for j in 0..n {
                nd[(r, j)] += full[frame.drift_row(r, j)];
            }
        }
        for (u, &(src, j, _)) in frame.unknown_currents.iter().enumerate() {
            nd[(frame.runs + src, j)] += full[frame.offset_row(u)];
        }
    }
    let model = frame.model(beta);
    let states = groups
        .iter()
        .zip(dp)
        .map(|(g, d)| {
            let mut p = g.data.problem(&model, g.position, &g.gains);
            let q = p.params() + d;
            p.set_params(&q);
            (
                p.position(),
                (0..g.gains.len()).map(|c| p.gain(c)).collect(),
            )
        })
        .collect();
    (nb, nd, states)
}

/// The most memory one normal matrix of the coil coefficients may take (bytes): 512 MiB, so that a
/// degree or tail beyond what any array determines is refused before it is allocated, not by the
/// allocator.
pub const MAX_NORMAL_BYTES: f64 = 512.0 * 1024.0 * 1024.0;

/// Bytes of the dense normal matrix of `n_coils` coils' coefficients up to degree `lmax` (the fit's,
/// or the tail term's at `lmax + tail` capped at [`vsh::MAX_LMAX`]).
fn normal_bytes(lmax: usize, n_coils: usize) -> f64 {
    let unknowns = (vsh::n_coeffs(lmax) * n_coils) as f64;
    8.0 * unknowns * unknowns
}

/// Refuses a fit (`tail` 0) or a tail term whose normal matrix would exceed [`MAX_NORMAL_BYTES`],
/// naming its size and the most degrees that fit.
fn check_normal_size(lmax: usize, tail: usize, n_coils: usize) -> Result<(), Error> {
    let top = (lmax + tail).min(vsh::MAX_LMAX);
    let bytes = normal_bytes(top, n_coils);
    if bytes <= MAX_NORMAL_BYTES {
        return Ok(());
    }
    let fits = (1..=vsh::MAX_LMAX)
        .take_while(|&l| normal_bytes(l, n_coils) <= MAX_NORMAL_BYTES)
        .last()
        .unwrap_or(0);
    let gib = bytes / (1024.0 * 1024.0 * 1024.0);
    let limit = MAX_NORMAL_BYTES / (1024.0 * 1024.0 * 1024.0);
    Err(Error::InvalidOption(if tail == 0 {
        format!(
            "lmax {lmax} for {n_coils} coils gives {} coefficients, whose normal matrix would take {gib:.1} GiB \
             (at most {limit} GiB): use lmax {fits} or less",
            vsh::n_coeffs(lmax) * n_coils
        )
    } else {
        format!(
            "{tail} tail degrees above lmax {lmax} (to degree {top}) for {n_coils} coils: the model error's normal \
             matrix would take {gib:.1} GiB (at most {limit} GiB); count at most {} tail degrees",
            fits.saturating_sub(lmax)
        )
    }))
}

/// Estimates the coils' fields and the free channels' geometry and gains together (module doc).
///
/// `excitations`: every excitation the responses use, with its coil currents (its `beta` is not used);
/// `references[i]`: the known geometry of channel i, if it is a reference.
///
/// # Errors
/// - [`Error::Unidentifiable`] when the references leave a gauge mode free (named), or the channels
///   cannot determine the coefficients (the reduced normal matrix is singular);
/// - [`Refused::SelfCalDegree`] when the responses cannot carry lmax (module doc, "What the data
///   determine");
/// - [`Error::Inconsistent`] for mismatched inputs (also a [`SelfCalParams::current_sd`] not of one
///   row per excitation and one sd per coil), [`Error::InvalidOption`] for a negative sd or a
///   [`SelfCalParams::reference_check`] limit that is not above 0;
/// - [`Error::Numerical`] if the fit fails.
///
/// The reference check's refits that cannot be made are not errors: they are reported in
/// [`SelfCalReport::reference_checks`].
pub fn self_calibrate(
    coils: &[String],
    excitations: &[Excitation],
    channels: &[Channel],
    references: &[Option<Reference>],
    start: SelfStart,
    params: &SelfCalParams,
) -> Result<SelfCalibration, Error> {
    if let Some(l) = params
        .reference_check
        .filter(|l| !(l.is_finite() && *l > 0.0))
    {
        return Err(Error::InvalidOption(format!(
            "the reference check's limit is {l}: it must be a number of sd above 0"
        )));
    }
    // The mapping model, where given, as information as well as the start.
    let information: Option<Information> = match start {
        SelfStart::Prior(m) if params.mapping_information => Some((m, None)),
        _ => None,
    };
    let mut out = match start {
        SelfStart::Nominal if params.lmax > CONTINUATION_FROM => {
            continuation(coils, excitations, channels, references, params)?
        }
        _ => fit_jointly(
            coils,
            excitations,
            channels,
            references,
            start,
            information,
            params,
        )?,
    };
    match params.reference_check {
        Some(limit) => references::check(
            &references::Problem {
                coils,
                excitations,
                channels,
                references,
                information,
                params,
            },
            limit,
            &mut out,
        ),
        None => references::mark_unverified(&mut out, references, references::Unchecked::Off),
    }
    Ok(out)
}

/// The degree a fit from the nominal geometry starts at (a continuation in the degree): at lmax 3 the paper
/// lab's 48 channels converge from their CAD geometry (0.44 mm with 6 reference cells, as from the
/// mapping), at lmax 4 the coefficient solve at the CAD geometry is not even definite.
pub const CONTINUATION_FROM: usize = 3;

/// A fit from the nominal geometry above [`CONTINUATION_FROM`]: a continuation in the degree.
/// The channels' CAD geometry is millimetres and degrees off, and a field of high degree fitted
/// to it bends to meet the wrong positions (its coefficients of high degree are those the few
/// places of an array determine least, so they take up the geometry's error); so the fit starts
/// at lmax [`CONTINUATION_FROM`], whose coefficients the array's places determine well, and each
/// degree up starts from the solution below it ([`SelfStart::Solution`]), the new degree's
/// coefficients at zero. The intermediate fits count no tail, currents or reference check: only
/// their estimates are used.
fn continuation(
    coils: &[String],
    excitations: &[Excitation],
    channels: &[Channel],
    references: &[Option<Reference>],
    params: &SelfCalParams,
) -> Result<SelfCalibration, Error> {
    let stage = |lmax: usize| SelfCalParams {
        lmax,
        tail_degrees: 0,
        current_sd: Vec::new(),
        reference_check: None,
        ..params.clone()
    };
    check_degree(coils, channels, references, params)?;
    let mut out = fit_jointly(
        coils,
        excitations,
        channels,
        references,
        SelfStart::Nominal,
        None,
        &stage(CONTINUATION_FROM),
    )?;
    for lmax in CONTINUATION_FROM + 1..=params.lmax {
        let p = if lmax == params.lmax {
            params.clone()
        } else {
            stage(lmax)
        };
        let start = SelfStart::Solution(&out);
        out = fit_jointly(coils, excitations, channels, references, start, None, &p)?;
    }
    Ok(out)
}

/// The count of [`count_unknowns`] for a fit from the nominal geometry, before a
/// [`continuation`] fits any lower degree: a degree the responses cannot carry is refused as
/// asked, not at a stage below it. (Without sessions: the drifts are counted with the unknowns
/// only, and the rule does not depend on them.)
fn check_degree(
    coils: &[String],
    channels: &[Channel],
    references: &[Option<Reference>],
    params: &SelfCalParams,
) -> Result<(), Error> {
    if references.len() != channels.len() {
        return Ok(());
    }
    let mut roster = Roster::new(channels, references);
    let at = roster.start_from_nominal(channels);
    roster.free.retain(|&i| at[i].is_some());
    let members = sensor_groups(channels, &roster.free, params.calibrate.joint);
    count_unknowns(channels, &roster, &members, 1, coils.len(), 0, params).map(|_| ())
}

/// What groups channel `c` with others: its sensor in a joint fit, else its own name.
fn group_key(c: &Channel, joint: bool) -> &str {
    if joint {
        &c.sensor
    } else {
        &c.name
    }
}

/// [`self_calibrate`] without the reference check: the inputs' checks, the runs, who takes part
/// and where they start, what the references and the data determine, the start's refinement, the
/// joint fit, its uncertainty and the results (module doc), a step each.
fn fit_jointly(
    coils: &[String],
    excitations: &[Excitation],
    channels: &[Channel],
    references: &[Option<Reference>],
    start: SelfStart,
    information: Option<Information>,
    params: &SelfCalParams,
) -> Result<SelfCalibration, Error> {
    check_inputs(coils, excitations, channels, references, params)?;
    let inputs = excitations.len();
    // Runs and the fit's excitations (pairs of an input excitation and its run), the channels'
    // responses renumbered to them.
    let runs = runs(
        excitations,
        channels,
        &params.sessions,
        params.separate_runs,
    )?;
    let (excitations, channels) = (&runs.excitations[..], &runs.channels[..]);
    let mut roster = Roster::new(channels, references);
    let starts = roster.start(coils, excitations, channels, start, params)?;
    let (prior, previous) = match start {
        SelfStart::Prior(m) => (Some(m), None),
        SelfStart::Nominal => (None, None),
        SelfStart::Solution(s) => (None, Some(s)),
    };
    // The coefficients to start from, about their own origin.
    let start_model = prior.or(previous.map(|s| &s.model));
    let (origin, radius) = origin_and_radius(&roster, &starts, start_model, params)?;
    let gauge_sv = check_gauge(&roster.ref_list, &origin, radius, params.gauge_tolerance)?;
    let members = sensor_groups(channels, &roster.free, params.calibrate.joint);
    check_runs_tied(
        channels,
        &runs,
        &roster.refs,
        &members,
        params.separate_runs,
    )?;
    // The mapping model as information, where it can be (else why not).
    let prior = information.map(|(m, held)| {
        Prior::new(m, &origin, radius, params.lmax).inspect(|p| {
            if let Some(phi2) = held {
                p.rescale(phi2);
                p.held.set(true);
            }
        })
    });
    let informed = match &prior {
        Some(Ok(p)) => p.informed(),
        _ => 0,
    };
    let mut counts = count_unknowns(
        channels,
        &roster,
        &members,
        runs.keys.len(),
        coils.len(),
        informed,
        params,
    )?;
    let unknown_currents = unknown_currents(&runs, channels, &roster, params);
    // Each offset an unknown and its prior a datum.
    counts.unknowns += unknown_currents.len();
    counts.observations += unknown_currents.len();
    let frame = Frame {
        coils,
        currents: excitations.iter().map(|e| e.currents.clone()).collect(),
        names: excitations.iter().map(|e| e.name.clone()).collect(),
        origin,
        radius,
        lmax: params.lmax,
        run: runs.run.clone(),
        runs: runs.keys.len(),
        common: params.common_drift,
        prior: prior.as_ref().and_then(|p| p.as_ref().ok()),
        source: runs.source.clone(),
        unknown_currents,
    };
    let (beta, drift) = start_coefficients(&frame, inputs, previous, start_model)?;
    let exc0 = frame.excitations(&frame.model(&beta), &drift);
    let mut state = State {
        groups: start_groups(&exc0, channels, &members, &starts),
        fixed: held_references(&exc0, channels, &roster),
        beta,
        drift,
    };
    // Without a prior at the origin: coefficients linear, then each channel alone, twice.
    let prior_usable = start_model.is_some_and(|m| (m.origin - origin).norm() == 0.0);
    refine_start(&frame, &mut state, channels, params, prior_usable)?;
    let (mut fitted, schur) = fit_with_prior_scale(&frame, state, params)?;
    let known_noise = fitted.state.groups.iter().all(|g| g.data.known_noise)
        && fitted.state.fixed.iter().all(|f| f.data.known_noise);
    let dof = counts.observations.saturating_sub(counts.unknowns).max(1);
    let components = variance_components(
        &frame,
        &mut fitted,
        &schur,
        &runs.source,
        params,
        known_noise,
        dof,
    );
    let joint = Joint {
        frame: &frame,
        channels,
        params,
        run_keys: &runs.keys,
        gauge_sv,
        start_kind: starts.kind,
        condition: schur.condition,
        counts,
        known_noise,
        dof,
        prior_unused: prior.as_ref().and_then(|p| p.as_ref().err().cloned()),
    };
    Ok(joint.finish(fitted, &schur, &components, roster))
}

/// The designed currents that the fit takes as unknowns (module doc, "The excitations'
/// currents"), as [`Frame::unknown_currents`]: with [`SelfCalParams::fit_designed_currents`] and
/// known standard errors (the prior's weight is in their units), every nonzero current with an sd
/// of an input excitation that drives more than one coil and that some response saw. A
/// single-coil excitation's current error is its coil's scale (the coefficients' or a drift's).
fn unknown_currents(
    runs: &Runs,
    channels: &[Channel],
    roster: &Roster,
    params: &SelfCalParams,
) -> Vec<(usize, usize, f64)> {
    let known_noise = roster
        .free
        .iter()
        .chain(&roster.refs)
        .all(|&i| super::known_noise(&channels[i]));
    if !params.fit_designed_currents || !known_noise {
        return Vec::new();
    }
    let sd = &params.current_sd;
    let mut out: Vec<(usize, usize, f64)> = Vec::new();
    for (exc, &src) in runs.excitations.iter().zip(&runs.source) {
        if exc.is_single_coil() {
            continue;
        }
        for (j, &i) in exc.currents.iter().enumerate() {
            let s = sd.get(src).and_then(|r| r.get(j)).copied().unwrap_or(0.0);
            if i != 0.0 && s > 0.0 {
                out.push((src, j, s));
            }
        }
    }
    out.sort_by_key(|a| (a.0, a.1));
    out.dedup_by(|a, b| (a.0, a.1) == (b.0, b.1));
    out
}

/// The inputs' checks before anything is fitted: one reference entry per channel, lmax in range
/// and a normal matrix (also the tail term's) within [`MAX_NORMAL_BYTES`], every excitation's
/// currents one per coil, and [`SelfCalParams::current_sd`] of one row per excitation and one
/// finite sd ≥ 0 per coil.
fn check_inputs(
    coils: &[String],
    excitations: &[Excitation],
    channels: &[Channel],
    references: &[Option<Reference>],
    params: &SelfCalParams,
) -> Result<(), Error> {
    if references.len() != channels.len() {
        return Err(Error::Inconsistent(format!(
            "{} reference entries for {} channels",
            references.len(),
            channels.len()
        )));
    }
    if params.lmax == 0 || params.lmax > vsh::MAX_LMAX {
        return Err(Error::InvalidOption(format!(
            "lmax {} is outside 1..={}",
            params.lmax,
            vsh::MAX_LMAX
        )));
    }
    check_normal_size(params.lmax, 0, coils.len())?;
    if params.tail_degrees > 0 {
        check_normal_size(params.lmax, params.tail_degrees, coils.len())?;
    }
    if excitations.iter().any(|e| e.currents.len() != coils.len()) {
        return Err(Error::Inconsistent(
            "an excitation's currents do not match the coils".into(),
        ));
    }
    let sd = &params.current_sd;
    if !sd.is_empty()
        && (sd.len() != excitations.len() || sd.iter().any(|r| r.len() != coils.len()))
    {
        return Err(Error::Inconsistent(format!(
            "current_sd has {} rows for {} excitations (each one sd per coil of {})",
            sd.len(),
            excitations.len(),
            coils.len()
        )));
    }
    if let Some(bad) = sd.iter().flatten().find(|s| !(s.is_finite() && **s >= 0.0)) {
        return Err(Error::InvalidOption(format!(
            "a current's sd is {bad}: it must be finite and at least 0"
        )));
    }
    Ok(())
}

/// A channel's finite responses.
fn usable(c: &Channel) -> Vec<&super::Response> {
    c.responses.iter().filter(|r| r.value.is_finite()).collect()
}

/// Who takes part in the joint fit: the reference channels and the free ones, and the result of
/// every channel settled before the fit (excluded, unusable, or its start failed).
struct Roster {
    /// Per channel, its result where it is settled before the fit.
    results: Vec<Option<ChannelResult>>,
    /// The reference channels (indices), in input order.
    refs: Vec<usize>,
    /// Their known geometry and gain, in the order of `refs`.
    ref_list: Vec<Reference>,
    /// The free channels (indices), in input order.
    free: Vec<usize>,
}

/// Where the free channels start: per channel, its position and vector gain (`None` for a
/// reference or a channel that does not take part), and what they came from.
struct Starts {
    at: Vec<Option<(Vec3, Vec3)>>,
    kind: Start,
}

impl Roster {
    /// The channels that can take part: not excluded, with usable responses
    /// ([`super::channel_fault`]); references where `references` gives their geometry.
    fn new(channels: &[Channel], references: &[Option<Reference>]) -> Self {
        let mut results: Vec<Option<ChannelResult>> = vec![None; channels.len()];
        let mut refs = Vec::new();
        let mut free = Vec::new();
        for (i, c) in channels.iter().enumerate() {
            let resp = usable(c);
            if c.excluded {
                results[i] = Some(ChannelResult::failed(
                    c,
                    Status::Excluded,
                    "marked bad in channels.tsv".into(),
                ));
            } else if let Some(why) = super::channel_fault(&resp) {
                results[i] = Some(ChannelResult::failed(c, Status::BadInput, why));
            } else if references[i].is_some() {
                refs.push(i);
            } else {
                free.push(i);
            }
        }
        let ref_list: Vec<Reference> = refs.iter().map(|&i| references[i].expect("ref")).collect();
        Roster {
            results,
            refs,
            ref_list,
            free,
        }
    }

    /// The start of the free channels (module doc, "The fit"): each calibrated with a prior model,
    /// a previous solution's estimate, or the nominal geometry; a free channel without a start is
    /// settled (its failed start) and leaves the fit.
    fn start(
        &mut self,
        coils: &[String],
        excitations: &[Excitation],
        channels: &[Channel],
        start: SelfStart,
        params: &SelfCalParams,
    ) -> Result<Starts, Error> {
        let starts = match start {
            SelfStart::Prior(prior) => Starts {
                at: self.start_from_prior(prior, coils, excitations, channels, params)?,
                kind: Start::FirstOrder,
            },
            SelfStart::Solution(prev) => self.start_from_solution(prev, coils, channels)?,
            SelfStart::Nominal => Starts {
                at: self.start_from_nominal(channels),
                kind: Start::Nominal,
            },
        };
        self.free.retain(|&i| starts.at[i].is_some());
        Ok(starts)
    }

    /// Each free channel calibrated with the prior model ([`calibrate`]); one whose calibration is
    /// neither `ok` nor `poor-fit` keeps it as its result, with why.
    fn start_from_prior(
        &mut self,
        prior: &Model,
        coils: &[String],
        excitations: &[Excitation],
        channels: &[Channel],
        params: &SelfCalParams,
    ) -> Result<Vec<Option<(Vec3, Vec3)>>, Error> {
        if prior.coils != coils {
            return Err(Error::Inconsistent(format!(
                "the prior model's coils ({}) are not the excitations' ({})",
                prior.coils.join(", "),
                coils.join(", ")
            )));
        }
        let mut starts = vec![None; channels.len()];
        let exc: Vec<Excitation> = excitations
            .iter()
            .map(|e| Excitation::from_currents(prior, &e.name, &e.currents))
            .collect();
        let chans: Vec<Channel> = self.free.iter().map(|&i| channels[i].clone()).collect();
        let res = calibrate(prior, &exc, &chans, &params.calibrate);
        for (&i, r) in self.free.iter().zip(res) {
            if matches!(r.status, Status::Ok | Status::PoorFit) {
                starts[i] = Some((r.position, r.gain_vector));
            } else {
                let mut r = r;
                r.message = Some(format!(
                    "the start (calibration with the prior model) failed: {}",
                    r.message.clone().unwrap_or_default()
                ));
                self.results[i] = Some(r);
            }
        }
        Ok(starts)
    }

    /// Each free channel at its estimate in a previous self-calibration of the same inputs; one
    /// left out of that fit keeps its result there.
    fn start_from_solution(
        &mut self,
        prev: &SelfCalibration,
        coils: &[String],
        channels: &[Channel],
    ) -> Result<Starts, Error> {
        if prev.model.coils != coils || prev.results.len() != channels.len() {
            return Err(Error::Inconsistent(format!(
                "the previous self-calibration has {} coils and {} channels, these inputs {} and {}",
                prev.model.coils.len(),
                prev.results.len(),
                coils.len(),
                channels.len()
            )));
        }
        if prev.took_part.len() != channels.len() {
            return Err(Error::Inconsistent(
                "the previous self-calibration does not say which channels took part".into(),
            ));
        }
        let mut starts = Starts {
            at: vec![None; channels.len()],
            kind: Start::Nominal,
        };
        for &i in &self.free {
            let r = &prev.results[i];
            let finite = r
                .position
                .iter()
                .chain(r.gain_vector.iter())
                .all(|v| v.is_finite());
            if prev.took_part[i] && finite {
                starts.at[i] = Some((r.position, r.gain_vector));
                starts.kind = r.start;
            } else {
                // Left out of that fit (its start failed), so out of this one: as it was.
                self.results[i] = Some(r.clone());
            }
        }
        Ok(starts)
    }

    /// Each free channel at its nominal geometry, its gain the references' mean (1 without
    /// references); one without a nominal geometry is `no-start`.
    fn start_from_nominal(&mut self, channels: &[Channel]) -> Vec<Option<(Vec3, Vec3)>> {
        let mut starts = vec![None; channels.len()];
        let g0 = if self.ref_list.is_empty() {
            1.0
        } else {
            self.ref_list.iter().map(|r| r.gain).sum::<f64>() / self.ref_list.len() as f64
        };
        for &i in &self.free {
            match channels[i].nominal {
                Some(Nominal { position, axis }) => starts[i] = Some((position, axis * g0)),
                None => {
                    self.results[i] = Some(ChannelResult::failed(
                        &channels[i],
                        Status::NoStart,
                        "no nominal geometry in channels.tsv and no prior model to start from"
                            .into(),
                    ))
                }
            }
        }
        starts
    }
}

/// The expansion origin o and reference radius R: [`SelfCalParams::origin`], else the start
/// model's origin, else the mean of the start positions (free channels' and references'); R the
/// largest distance of one of them from o, at least 1 mm. An error where no channel takes part.
fn origin_and_radius(
    roster: &Roster,
    starts: &Starts,
    start_model: Option<&Model>,
    params: &SelfCalParams,
) -> Result<(Vec3, f64), Error> {
    let mut positions: Vec<Vec3> = roster
        .free
        .iter()
        .map(|&i| starts.at[i].expect("kept").0)
        .collect();
    positions.extend(roster.ref_list.iter().map(|r| r.position));
    if positions.is_empty() {
        return Err(Error::NotEnoughData(
            "no channel could take part in the self-calibration".into(),
        ));
    }
    let origin = params
        .origin
        .or(start_model.map(|m| m.origin))
        .unwrap_or_else(|| crate::model::mean(&positions));
    let radius = positions
        .iter()
        .map(|p| (p - origin).norm())
        .fold(0.0, f64::max)
        .max(1e-3);
    Ok((origin, radius))
}

/// What the references fix ([`gauge_modes`], module doc): the singular values of their gauge
/// matrix, or an error naming the gauge modes they leave free.
fn check_gauge(
    ref_list: &[Reference],
    origin: &Vec3,
    radius: f64,
    tolerance: f64,
) -> Result<Vec<f64>, Error> {
    let (modes, gauge_sv) = gauge_modes(ref_list, origin, radius, tolerance);
    if !modes.is_empty() {
        return Err(Error::Unidentifiable(format!(
            "the {} reference channels do not fix the gauge of the self-calibration: the responses cannot tell \
             the array and coil fields as estimated from their image under {}; give references at two or more \
             positions, with axes not all along one line (e.g. one triaxial sensor at each of two places, or three \
             single channels not on one line), each with known position, axis and gain",
            ref_list.len(),
            modes.join("; or ")
        )));
    }
    Ok(gauge_sv)
}

/// The free channels `free` grouped by sensor ([`group_key`]), groups in order of first
/// appearance.
fn sensor_groups(channels: &[Channel], free: &[usize], joint: bool) -> Vec<Vec<usize>> {
    let mut group_of: HashMap<&str, usize> = HashMap::new();
    let mut members: Vec<Vec<usize>> = Vec::new();
    for &i in free {
        let key = group_key(&channels[i], joint);
        let g = *group_of.entry(key).or_insert_with(|| {
            members.push(Vec::new());
            members.len() - 1
        });
        members[g].push(i);
    }
    members
}

/// Every run beyond the first needs what fixes its common scale (module doc, "Session drift"): a
/// reference channel with a response in it, or a sensor with responses in it and in another run.
fn check_runs_tied(
    channels: &[Channel],
    runs: &Runs,
    refs: &[usize],
    members: &[Vec<usize>],
    separate: bool,
) -> Result<(), Error> {
    let run = &runs.run;
    for (r, key) in runs.keys.iter().enumerate().skip(1) {
        let in_run = |i: usize| {
            channels[i]
                .responses
                .iter()
                .any(|x| x.value.is_finite() && run[x.excitation] == r)
        };
        let elsewhere = |i: usize| {
            channels[i]
                .responses
                .iter()
                .any(|x| x.value.is_finite() && run[x.excitation] != r)
        };
        let tied = refs.iter().any(|&i| in_run(i))
            || members
                .iter()
                .any(|m| m.iter().any(|&i| in_run(i)) && m.iter().any(|&i| elsewhere(i)));
        if !tied {
            return Err(Error::Unidentifiable(format!(
                "{} has no reference channel and no sensor also recorded in another run: the drift of its \
                 coil currents cannot be told from its channels' gains; give it a reference channel, or do \
                 not model drift (one session)",
                describe_run(key, separate)
            )));
        }
    }
    Ok(())
}

/// The fit's size (module doc, "What the data determine").
struct Counts {
    /// K N coefficients, the drifts, 3 per free sensor position and 3 per free channel gain.
    unknowns: usize,
    /// Independent responses: per channel taking part, at most one per coil.
    data: usize,
    /// Responses used, and the coefficients the mapping model informs (each a datum of the
    /// residual's degrees of freedom).
    observations: usize,
    /// Coefficients the mapping model's covariance informs ([`Prior`]).
    informed: usize,
}

/// Responses beyond the coils' coefficients that a self-calibration needs per geometric unknown of
/// its free channels (module doc, "What the data determine"): 2, so that the residual's degrees of freedom at least
/// equal the geometry's and a misfit can show in every direction of it. On the simulated paper lab
/// (48 channels at 24 cells, 17 coils) lmax 4 leaves 408 responses for the 162–198 geometric
/// unknowns of 18–22 free cells, and converges; lmax 5 leaves 221, and from a mapping model it
/// ran 1000 iterations without converging, 2.5–4.4 mm off.
pub const MIN_REDUNDANCY: f64 = 2.0;

/// The unknowns against the data ([`Counts`], module doc "What the data determine"): refused
/// ([`Refused::SelfCalDegree`]) where the responses beyond the coefficients (those a mapping
/// model informs counting as responses, `informed`) are fewer than [`MIN_REDUNDANCY`] per
/// geometric unknown (3 per free position, 3 per free gain), with the highest lmax the channels
/// carry; an error where the unknowns are not fewer than the data. The drifts of the coil
/// currents are told by their runs' responses and are counted with the unknowns only.
fn count_unknowns(
    channels: &[Channel],
    roster: &Roster,
    members: &[Vec<usize>],
    runs: usize,
    n_coils: usize,
    informed: usize,
    params: &SelfCalParams,
) -> Result<Counts, Error> {
    let k = vsh::n_coeffs(params.lmax);
    let (free, refs) = (&roster.free, &roster.refs);
    let drifts = (runs - 1) * if params.common_drift { 1 } else { n_coils };
    let geometry = 3 * members.len() + 3 * free.len();
    let unknowns = k * n_coils + drifts + geometry;
    let data: usize = free
        .iter()
        .chain(refs)
        .map(|&i| usable(&channels[i]).len().min(n_coils))
        .sum();
    let observations: usize = free
        .iter()
        .chain(refs)
        .map(|&i| usable(&channels[i]).len())
        .sum();
    // Responses (and informed coefficients) beyond the coefficients of degree l.
    let spare = |l: usize| {
        (data + informed.min(vsh::n_coeffs(l) * n_coils)) as f64
            - (vsh::n_coeffs(l) * n_coils) as f64
    };
    let carried = |l: usize| {
        spare(l) >= MIN_REDUNDANCY * geometry as f64 && spare(l) > (drifts + geometry) as f64
    };
    if !carried(params.lmax) {
        return Err(Refused::SelfCalDegree {
            lmax: params.lmax,
            coefficients: k * n_coils,
            coils: n_coils,
            responses: data,
            informed: informed.min(k * n_coils),
            channels: free.len() + refs.len(),
            spare: spare(params.lmax).max(0.0) as usize,
            geometry,
            sensors: members.len(),
            free: free.len(),
            redundancy: MIN_REDUNDANCY,
            carries: (1..params.lmax).rev().find(|&l| carried(l)),
        }
        .into());
    }
    let informed = informed.min(k * n_coils);
    Ok(Counts {
        unknowns,
        data,
        observations: observations + informed,
        informed,
    })
}

/// The coefficients β (K × N) and the drive ([`Drive`], `inputs` input excitations) to start
/// from: the previous solution's drifts and current offsets (zero otherwise), and the start model's coefficients (truncated or padded to lmax) where
/// it is about the frame's origin (zero otherwise: the first coefficient solve of
/// [`refine_start`] starts them).
fn start_coefficients(
    frame: &Frame,
    inputs: usize,
    previous: Option<&SelfCalibration>,
    start_model: Option<&Model>,
) -> Result<(DMatrix<f64>, Drive), Error> {
    let (runs_n, n_coils, k) = (frame.runs, frame.coils.len(), frame.k());
    let mut drift = DMatrix::zeros(runs_n + inputs, n_coils);
    if let Some(prev) = previous {
        let d = &prev.report.drift;
        if d.len() != runs_n || d.iter().any(|r| r.len() != n_coils) {
            return Err(Error::Inconsistent(format!(
                "the previous self-calibration has {} runs, these inputs {runs_n}",
                d.len()
            )));
        }
        for (r, row) in d.iter().enumerate() {
            drift
                .row_mut(r)
                .iter_mut()
                .zip(row)
                .for_each(|(a, b)| *a = *b);
        }
        // Its offsets of the currents that are unknowns here (zero elsewhere).
        let o = &prev.report.current_offsets;
        for &(src, j, _) in &frame.unknown_currents {
            if let Some(x) = o.get(src).and_then(|r| r.get(j)) {
                drift[(runs_n + src, j)] = *x;
            }
        }
    }
    let mut beta = DMatrix::zeros(k, n_coils);
    if let Some(prior) = start_model {
        let rows = prior.coefficients.nrows().min(k);
        // The prior about its own origin; about another origin it is only a start through the
        // first coefficient solve below.
        if (prior.origin - frame.origin).norm() == 0.0 {
            beta.view_mut((0, 0), (rows, n_coils))
                .copy_from(&prior.coefficients.rows(0, rows));
        }
    }
    Ok((beta, drift))
}

/// The free sensor groups at their start: the mean start position of their channels and each
/// channel's start gain, their data on the excitations `exc`.
fn start_groups(
    exc: &[Excitation],
    channels: &[Channel],
    members: &[Vec<usize>],
    starts: &Starts,
) -> Vec<Group> {
    members
        .iter()
        .map(|m| {
            let chans: Vec<&Channel> = m.iter().map(|&i| &channels[i]).collect();
            let position = m
                .iter()
                .map(|&i| starts.at[i].expect("kept").0)
                .sum::<Vec3>()
                / m.len() as f64;
            Group {
                members: m.clone(),
                data: GroupData::new(exc, &chans),
                position,
                gains: m.iter().map(|&i| starts.at[i].expect("kept").1).collect(),
            }
        })
        .collect()
}

/// The reference channels, held at their given position and vector gain **g** = g n, their data
/// on the excitations `exc`.
fn held_references(exc: &[Excitation], channels: &[Channel], roster: &Roster) -> Vec<Fixed> {
    roster
        .refs
        .iter()
        .zip(&roster.ref_list)
        .map(|(&i, r)| Fixed {
            index: i,
            data: GroupData::new(exc, &[&channels[i]]),
            position: r.position,
            gain: r.axis.normalize() * r.gain,
        })
        .collect()
}

/// The joint fit's unknowns as they stand (coefficients β, drifts d, the free groups) and the
/// references it holds.
#[derive(Clone)]
struct State {
    beta: DMatrix<f64>,
    drift: DMatrix<f64>,
    groups: Vec<Group>,
    fixed: Vec<Fixed>,
}

/// An error of the self-calibration's numerics.
fn numerical(what: &str) -> Error {
    Error::Numerical(format!("self-calibration: {what}"))
}

/// The start's refinement (module doc, "The fit"): the coefficients solved linearly at the start
/// geometry (δx from the normal equations with the groups fixed); without a usable prior (one about
/// the frame's origin), then each sensor group calibrated alone with those coefficients from where
/// it is ([`calibrate`] from the nominal geometry), twice, and the coefficients solved again.
fn refine_start(
    frame: &Frame,
    state: &mut State,
    channels: &[Channel],
    params: &SelfCalParams,
    prior_usable: bool,
) -> Result<(), Error> {
    let rounds = if prior_usable { 0 } else { 2 };
    for round in 0..=rounds {
        let nm = normal(
            frame,
            &state.beta,
            &state.drift,
            &mut state.groups,
            &mut state.fixed,
        )
        .ok_or_else(|| numerical("non-finite residuals at the start"))?;
        let (dx, _) =
            step(&nm, 0.0, true).ok_or_else(|| undetermined_at_start(frame, state, &nm))?;
        (state.beta, state.drift, _) = apply(frame, &state.beta, &state.drift, &[], &dx, &[]);
        if round == rounds {
            break;
        }
        recalibrate_groups(frame, state, channels, params);
    }
    Ok(())
}

/// Why the coefficients cannot be solved at the start geometry, in terms of it: how many places
/// the channels sit at, how many coefficients per coil lmax asks, and the condition of the
/// equilibrated normal matrix of the coefficients there (module doc, "The fit").
fn undetermined_at_start(frame: &Frame, state: &State, nm: &Normal) -> Error {
    let mut places: Vec<Vec3> = Vec::new();
    let positions = state
        .groups
        .iter()
        .map(|g| g.position)
        .chain(state.fixed.iter().map(|f| f.position));
    for p in positions {
        if !places.iter().any(|q| (q - p).norm() < 1e-4) {
            places.push(p);
        }
    }
    let channels: usize =
        state.groups.iter().map(|g| g.members.len()).sum::<usize>() + state.fixed.len();
    let d: Vec<f64> = (0..nm.v.nrows())
        .map(|i| 1.0 / nm.v[(i, i)].max(f64::MIN_POSITIVE).sqrt())
        .collect();
    let eq = DMatrix::from_fn(nm.v.nrows(), nm.v.ncols(), |i, j| {
        nm.v[(i, j)] * d[i] * d[j]
    });
    let ev = eq.symmetric_eigenvalues();
    let condition = ev.amax() / ev.min().max(f64::MIN_POSITIVE);
    Error::Unidentifiable(format!(
        "the coils' coefficients cannot be solved at the start geometry: {channels} channels at {} places \
         within {:.1} mm of the origin do not determine the {} coefficients per coil of lmax {} (the \
         equilibrated normal matrix of the coefficients has condition {condition:.1e}, beyond working \
         precision): the places do not sample the fields in enough independent positions and directions \
         for that degree; lower lmax, start from a mapping model, or add channels at other places",
        places.len(),
        frame.radius * 1e3,
        frame.k(),
        frame.lmax
    ))
}

/// Each free group calibrated alone ([`calibrate`], from its current geometry as the nominal one)
/// with the current coefficients and drifts; a group whose results are all finite moves to them.
fn recalibrate_groups(
    frame: &Frame,
    state: &mut State,
    channels: &[Channel],
    params: &SelfCalParams,
) {
    let model = frame.model(&state.beta);
    let exc = frame.excitations(&model, &state.drift);
    let mut cp = params.calibrate.clone();
    cp.prefer_nominal = true;
    let chans: Vec<Channel> = state
        .groups
        .iter()
        .flat_map(|g| {
            g.members.iter().zip(&g.gains).map(|(&i, gv)| {
                let mut c = channels[i].clone();
                c.nominal = Some(Nominal {
                    position: g.position,
                    axis: gv.normalize(),
                });
                c
            })
        })
        .collect();
    let res = calibrate(&model, &exc, &chans, &cp);
    let mut it = res.into_iter();
    for g in state.groups.iter_mut() {
        let rs: Vec<ChannelResult> = (0..g.members.len())
            .map(|_| it.next().expect("one per channel"))
            .collect();
        let good = rs.iter().all(|r| {
            r.position
                .iter()
                .chain(r.gain_vector.iter())
                .all(|v| v.is_finite())
        });
        if good {
            g.position = rs[0].position;
            g.gains = rs.iter().map(|r| r.gain_vector).collect();
        }
    }
}

/// The joint fit's end: the state, its normal equations, and how the fit went.
struct Fitted {
    state: State,
    nm: Normal,
    /// ρᵀρ at the start.
    cost_start: f64,
    /// How the iteration ended.
    out: damped::Outcome,
}

/// The joint fit (module doc, "The fit"): Levenberg–Marquardt over the coefficients, drifts and
/// free groups from `state`, each step by the Schur complement ([`step`]).
fn joint_fit(frame: &Frame, state: State, params: &SelfCalParams) -> Result<Fitted, Error> {
    let State {
        beta,
        drift,
        mut groups,
        mut fixed,
    } = state;
    let nm = normal(frame, &beta, &drift, &mut groups, &mut fixed)
        .ok_or_else(|| numerical("non-finite residuals at the start"))?;
    let cost_start = nm.cost;
    let mut state = (beta, drift, groups, nm);
    let out = damped::minimize(
        &mut state,
        params.max_iterations,
        params.tolerance,
        |s| s.3.cost,
        |t: &(DMatrix<f64>, DMatrix<f64>, Vec<Group>, Normal)| t.3.cost,
        |s, lambda| {
            let (beta, drift, groups, nm) = s;
            let (dx, dp) = step(nm, lambda, false)?;
            let (nb, ndrift, states) = apply(frame, beta, drift, groups, &dx, &dp);
            let mut trial: Vec<Group> = groups
                .iter()
                .zip(states)
                .map(|(g, (position, gains))| Group {
                    members: g.members.clone(),
                    data: GroupData {
                        table: g.data.table.clone(),
                        observations: g.data.observations.clone(),
                        row_excitation: g.data.row_excitation.clone(),
                        known_noise: g.data.known_noise,
                    },
                    position,
                    gains,
                })
                .collect();
            let tn = normal(frame, &nb, &ndrift, &mut trial, &mut fixed)?;
            Some((nb, ndrift, trial, tn))
        },
        |s, t| *s = t,
    );
    let (beta, drift, groups, nm) = state;
    Ok(Fitted {
        state: State {
            beta,
            drift,
            groups,
            fixed,
        },
        nm,
        cost_start,
        out,
    })
}

/// Most refits that rescale the mapping model's prior ([`fit_with_prior_scale`]).
const PRIOR_ROUNDS: usize = 4;

/// Most LM iterations of one such refit from the solution before it (10–15 on the paper lab); one
/// that has not converged by then is not taken.
const PRIOR_ITERATIONS: usize = 100;

/// The joint fit ([`joint_fit`]) and its [`Schur`], with the mapping model's prior (where the
/// frame has one) scaled to what the data say of it (module doc, "The mapping as information"):
/// while φ² = (x − x₀)ᵀ P (x − x₀) / (m − tr(P S⁻¹)) (the prior's χ² against its expectation, m
/// the informed coefficients, S⁻¹ their block of H⁻¹) exceeds 1.05, P is divided by it and the fit
/// repeated from where it stopped, at most [`PRIOR_ROUNDS`] times. Never sharpened: φ² < 1 keeps P.
/// Only from a converged fit, and a refit that does not converge within [`PRIOR_ITERATIONS`] (or
/// whose coefficients are not determined) is dropped with its scale: a misfit the data model lacks
/// can read as the prior's and weaken it until the degree is no longer carried. With designed
/// excitations φ² is not estimated (held at 1): their current errors (a DAC's) are common to all
/// channels of an excitation and move the coefficients, and the prior's χ² reads that as the
/// mapping's misfit (on the paper lab with its DAC, 6 reference cells: φ ran to 43 and the free
/// channels to 0.8 mm and 2.8°, against 0.09 mm and 0.27° at φ = 1); with the currents as
/// unknowns the designed responses fix the coefficients so that the prior's misfit in a few
/// directions still drives φ to 5–9 and the free channels lose (module doc).
fn fit_with_prior_scale(
    frame: &Frame,
    state: State,
    params: &SelfCalParams,
) -> Result<(Fitted, Schur), Error> {
    let mut fitted = joint_fit(frame, state, params)?;
    let mut schur = schur_inverse(&fitted.nm, params)?;
    // Designed excitations (more than one coil driven) carry current errors common to all
    // channels, which move the coefficients: not the prior's misfit.
    let designed = frame
        .currents
        .iter()
        .any(|c| c.iter().filter(|i| **i != 0.0).count() > 1);
    let Some(prior) = frame
        .prior
        .filter(|p| !p.held.get() && fitted.out.converged && !designed)
    else {
        return Ok((fitted, schur));
    };
    let scale = frame.coefficient_scale();
    let round = SelfCalParams {
        max_iterations: params.max_iterations.min(PRIOR_ITERATIONS),
        ..params.clone()
    };
    for _ in 0..PRIOR_ROUNDS {
        let ratio = prior.variance_ratio(&fitted.state.beta, &scale, &schur.s_inv, frame.k());
        if ratio.is_nan() || ratio <= 1.05 {
            break;
        }
        prior.rescale(ratio);
        let mut trial = joint_fit(frame, fitted.state.clone(), &round)?;
        let trial_schur = trial
            .out
            .converged
            .then(|| schur_inverse(&trial.nm, params).ok())
            .flatten();
        let Some(trial_schur) = trial_schur else {
            // A weaker prior the data cannot carry (the fit creeps, or the coefficients are not
            // determined): the last converged fit and its scale stand.
            prior.rescale(1.0 / ratio);
            break;
        };
        trial.out.iterations += fitted.out.iterations;
        trial.cost_start = fitted.cost_start;
        (fitted, schur) = (trial, trial_schur);
    }
    Ok((fitted, schur))
}

/// The Schur complement at the minimum (λ = 0; module doc, "Uncertainty").
struct Schur {
    /// Per group, U_g⁻¹ and U_g⁻¹ W_gᵀ; `None` for a singular block.
    group_parts: Vec<Option<(DMatrix<f64>, DMatrix<f64>)>>,
    /// S⁻¹, S = V − Σ_g W_g U_g⁻¹ W_gᵀ.
    s_inv: DMatrix<f64>,
    /// The condition number of the equilibrated S.
    condition: f64,
}

/// [`Schur`] of the normal equations `nm`: S = V − Σ_g W_g U_g⁻¹ W_gᵀ over the groups whose U_g is
/// invertible, S⁻¹ = D Q Λ⁻¹ Qᵀ D from the eigen-decomposition Q Λ Qᵀ of the equilibrated D S D
/// (D = diag(S)^(−1/2)); an error where the channels cannot determine the coefficients (a
/// coefficient no channel sees, or an eigenvalue at most [`SelfCalParams::rank_tolerance`] of the
/// largest).
fn schur_inverse(nm: &Normal, params: &SelfCalParams) -> Result<Schur, Error> {
    let mut s = nm.v.clone();
    let mut group_parts = Vec::with_capacity(nm.groups.len());
    for (u, _, w) in nm.groups.iter() {
        match u.clone().try_inverse() {
            Some(uinv) => {
                let uinv_wt = &uinv * w.transpose();
                s -= w * &uinv_wt;
                group_parts.push(Some((uinv, uinv_wt)));
            }
            None => group_parts.push(None),
        }
    }
    let d: Vec<f64> = (0..s.nrows())
        .map(|i| {
            if s[(i, i)] > 0.0 {
                1.0 / s[(i, i)].sqrt()
            } else {
                0.0
            }
        })
        .collect();
    let eq = DMatrix::from_fn(s.nrows(), s.ncols(), |i, j| s[(i, j)] * d[i] * d[j]);
    let eig = eq.symmetric_eigen();
    let (emin, emax) = eig
        .eigenvalues
        .iter()
        .fold((f64::INFINITY, 0.0f64), |(a, b), &x| (a.min(x), b.max(x)));
    let condition = emax / emin.max(f64::MIN_POSITIVE);
    let unseen = d.iter().filter(|x| **x == 0.0).count();
    if unseen > 0 || emin <= params.rank_tolerance * emax {
        return Err(Error::Unidentifiable(format!(
            "the channels cannot determine the coils' coefficients at lmax {} (condition of the reduced normal \
             matrix {:.1e}{}): the channels do not sample the fields in enough independent places; lower lmax \
             or add channels spread over the volume",
            params.lmax,
            condition,
            if unseen > 0 {
                format!(", {unseen} coefficients seen by no channel")
            } else {
                String::new()
            }
        )));
    }
    // S⁻¹ from the eigen-decomposition of the equilibrated S.
    let inv_eq = {
        let q = &eig.eigenvectors;
        let lam = DMatrix::from_diagonal(&eig.eigenvalues.map(|x| 1.0 / x));
        q * lam * q.transpose()
    };
    let s_inv = DMatrix::from_fn(s.nrows(), s.ncols(), |i, j| inv_eq[(i, j)] * d[i] * d[j]);
    Ok(Schur {
        group_parts,
        s_inv,
        condition,
    })
}

/// The uncertainty's variance components (module doc, "Uncertainty"): Σ = σ₀² H⁻¹ + τ² Z Zᵀ +
/// κ² Z_i Z_iᵀ.
struct Components {
    sigma2: f64,
    tau2: f64,
    kappa2: f64,
    /// The truncation's term, where counted.
    tail: Option<TailTerm>,
    /// The designed excitations' current errors' columns and term, where counted.
    current: Option<(CurrentCols, Term)>,
    /// R = tr((I − P) F Fᵀ) of the truncation (0 where not counted).
    tail_resid: f64,
    /// R_i of the current errors (0 where not counted).
    current_resid: f64,
}

/// The designed excitations' current errors, of known size, and the fields omitted beyond lmax,
/// of a known shape: their variance components and σ₀² from the residual ρᵀρ with `dof` degrees of
/// freedom (components.rs: fitted together when both are counted). Without known noise σ² =
/// ρᵀρ/dof alone; with it and neither term, max(1, ρᵀρ/dof).
fn variance_components(
    frame: &Frame,
    fitted: &mut Fitted,
    schur: &Schur,
    source: &[usize],
    params: &SelfCalParams,
    known_noise: bool,
    dof: usize,
) -> Components {
    let rss = fitted.nm.cost;
    let sigma2 = if known_noise {
        (rss / dof as f64).max(1.0)
    } else {
        rss / dof as f64
    };
    let (current, tail) = if known_noise {
        let current = current_error_term(frame, fitted, schur, source, &params.current_sd);
        let tail = (params.tail_degrees > 0)
            .then(|| {
                truncation_term(
                    frame,
                    &mut fitted.state,
                    schur,
                    params.tail_degrees,
                    current.as_ref().map(|(cols, _)| cols),
                )
            })
            .flatten();
        (current, tail)
    } else {
        (None, None)
    };
    let (sigma2, tau2, kappa2) = if known_noise {
        let c = components::estimate(
            rss,
            dof,
            tail.as_ref(),
            current.as_ref().map(|(cols, term)| (cols, term)),
        );
        (c.sigma2, c.tau2, c.kappa2)
    } else {
        (sigma2, 0.0, 0.0)
    };
    Components {
        sigma2,
        tau2,
        kappa2,
        tail_resid: tail.as_ref().map_or(0.0, |t| t.term.resid),
        current_resid: current.as_ref().map_or(0.0, |(_, t)| t.resid),
        tail,
        current,
    }
}

/// The current errors' term ([`current_term`]) through the fit ([`sandwich`]), with Ũ_iᵀ ρ =
/// F_iᵀ ρ − Z_iᵀ Jᵀ ρ; `None` where no current has an error.
fn current_error_term(
    frame: &Frame,
    fitted: &Fitted,
    schur: &Schur,
    source: &[usize],
    sd: &[Vec<f64>],
) -> Option<(CurrentCols, Term)> {
    let (beta, drift, nm) = (&fitted.state.beta, &fitted.state.drift, &fitted.nm);
    current_term(frame, beta, drift, nm, source, sd).map(|(mut cols, g_b, g_g, f2)| {
        let term = sandwich(g_b, g_g, f2, &schur.group_parts, &schur.s_inv);
        // Ũ_iᵀ ρ = F_iᵀ ρ − Z_iᵀ Jᵀ ρ: exact where the fit stopped short of Jᵀρ = 0
        // (the components weigh it by C⁺, whose small eigenvalues would magnify the rest).
        cols.proj -= term.z_b.transpose() * &nm.b;
        for (z, (_, bg, _)) in term.z_g.iter().zip(&nm.groups) {
            if let Some(z) = z {
                cols.proj -= z.transpose() * bg;
            }
        }
        (cols, term)
    })
}

/// What the results of the fitted and the held channels read.
struct Joint<'a> {
    frame: &'a Frame<'a>,
    channels: &'a [Channel],
    params: &'a SelfCalParams,
    /// The runs, in order.
    run_keys: &'a [RunKey],
    /// The references' gauge matrix's singular values, largest first.
    gauge_sv: Vec<f64>,
    /// What the free channels started from.
    start_kind: Start,
    /// The condition number of the equilibrated S ([`Schur::condition`]).
    condition: f64,
    counts: Counts,
    /// Whether every response has a known standard error.
    known_noise: bool,
    /// The residual's degrees of freedom, max(1, n − p).
    dof: usize,
    /// Why a mapping model given as information was not used as such.
    prior_unused: Option<String>,
}

impl Joint<'_> {
    /// The self-calibration from the fit's end: every channel's result ([`Joint::free_results`],
    /// [`Joint::held_results`], and those of `roster` settled before the fit), which channels
    /// took part, and the report.
    fn finish(
        self,
        mut fitted: Fitted,
        schur: &Schur,
        components: &Components,
        mut roster: Roster,
    ) -> SelfCalibration {
        let (frame, channels, params) = (self.frame, self.channels, self.params);
        let covariances = self.free_results(&mut fitted, schur, components, &mut roster.results);
        let (coil_nrmse, points) = self.held_results(&mut fitted.state, &mut roster.results);
        let mut took_part = vec![false; channels.len()];
        for i in fitted
            .state
            .groups
            .iter()
            .flat_map(|g| g.members.iter().copied())
            .chain(fitted.state.fixed.iter().map(|f| f.index))
        {
            took_part[i] = true;
        }
        let (counts, dof, known_noise) = (&self.counts, self.dof, self.known_noise);
        let rss = fitted.nm.cost;
        let model = frame.model(&fitted.state.beta);
        SelfCalibration {
            model,
            results: roster
                .results
                .into_iter()
                .map(|r| r.expect("every channel has a result"))
                .collect(),
            report: SelfCalReport {
                unknowns: counts.unknowns,
                data: counts.data,
                observations: counts.observations,
                references: roster.refs.len(),
                fitted: roster.free.len(),
                gauge_singular_values: self.gauge_sv,
                iterations: fitted.out.iterations,
                converged: fitted.out.converged,
                cost_start: fitted.cost_start,
                cost_end: rss,
                residual_sd: (rss / dof as f64).sqrt(),
                condition: schur.condition,
                coil_nrmse,
                points,
                reference_radius: frame.radius,
                runs: self
                    .run_keys
                    .iter()
                    .map(|k| describe_run(k, params.separate_runs))
                    .collect(),
                drift: (0..self.run_keys.len())
                    .map(|r| fitted.state.drift.row(r).iter().copied().collect())
                    .collect(),
                model_error_share: components.tau2 * components.tail_resid / rss,
                current_error_share: components.kappa2 * components.current_resid / rss,
                current_error_scale: components.kappa2.sqrt(),
                noise_scale: if known_noise {
                    components.sigma2.sqrt()
                } else {
                    f64::NAN
                },
                known_noise,
                reference_checks: Vec::new(),
                references_consistent: None,
                informed: counts.informed,
                prior_chi2: frame.prior.map_or(f64::NAN, |p| {
                    p.chi2(&fitted.state.beta, &frame.coefficient_scale())
                }),
                prior_scale: frame.prior.map_or(f64::NAN, |p| p.scale.get().sqrt()),
                prior_unused: self.prior_unused,
                fitted_currents: frame.unknown_currents.len(),
                current_offsets: (frame.runs..fitted.state.drift.nrows())
                    .map(|r| fitted.state.drift.row(r).iter().copied().collect())
                    .collect(),
            },
            covariances,
            took_part,
        }
    }

    /// Each free group's covariance and its channels' results (into `results`): the covariance
    /// Σ_gg = σ₀² (U_g⁻¹ + U_g⁻¹ W_gᵀ S⁻¹ W_g U_g⁻¹) + τ² Z_g Z_gᵀ + κ² Z_i,g Z_i,gᵀ in physical
    /// units (position by R, gains by their size), the sd from it, the relative residual
    /// ‖y − ŷ‖/‖y‖ and the status ([`Joint::status`]). Returns the covariances of the groups that
    /// have one.
    fn free_results(
        &self,
        fitted: &mut Fitted,
        schur: &Schur,
        comps: &Components,
        results: &mut [Option<ChannelResult>],
    ) -> Vec<SensorCovariance> {
        let frame = self.frame;
        let model = frame.model(&fitted.state.beta);
        let exc = frame.excitations(&model, &fitted.state.drift);
        let mut covariances = Vec::new();
        for (gi, g) in fitted.state.groups.iter_mut().enumerate() {
            refresh_table(&mut g.data, &exc);
            let prob = g.data.problem(&model, g.position, &g.gains);
            let cov = group_covariance(frame, g, gi, schur, comps);
            if let Some(matrix) = &cov {
                covariances.push(SensorCovariance {
                    channels: g.members.clone(),
                    matrix: matrix.clone(),
                });
            }
            for (c, &i) in g.members.iter().enumerate() {
                let gv = prob.gain(c);
                let (mut num, mut den) = (0.0, 0.0);
                for o in g.data.observations.iter().filter(|o| o.channel == c) {
                    num += (o.y - prob.predict(o)).powi(2);
                    den += o.y * o.y;
                }
                let rel = (num / den).sqrt();
                let (sd_pos, sd_angle, sd_gain) =
                    cov.as_ref().map_or((f64::NAN, f64::NAN, f64::NAN), |cv| {
                        fit::standard_deviations(cv, c, &gv)
                    });
                let singular = schur.group_parts[gi].is_none();
                let (status, message) = self.status(&fitted.out, g.position, &gv, singular, rel);
                let channel = &self.channels[i];
                results[i] = Some(ChannelResult {
                    channel: channel.name.clone(),
                    sensor: channel.sensor.clone(),
                    position: g.position,
                    gain_vector: gv,
                    sd_pos,
                    sd_angle,
                    sd_gain,
                    rel_residual: rel,
                    misfit: f64::NAN,
                    status,
                    message,
                    start: self.start_kind,
                    tilt: super::TiltOutcome::NotAsked,
                    final_fit: super::FinalFitChoice::NotAsked,
                });
            }
        }
        covariances
    }

    /// A free channel's status, and why where it is not `ok`, in this order: `not-converged` (the
    /// joint fit, or non-finite numbers), `unidentifiable` (its group's block `singular`),
    /// `outside-model` (further than [`CalibrateParams::max_radius`] reference radii from the
    /// origin), `poor-fit` (a relative residual `rel` above [`CalibrateParams::max_rel_residual`]).
    fn status(
        &self,
        out: &damped::Outcome,
        position: Vec3,
        gain: &Vec3,
        singular: bool,
        rel: f64,
    ) -> (Status, Option<String>) {
        let (params, origin) = (self.params, self.frame.origin);
        let radius = self.frame.radius;
        let outside = (position - origin).norm() > params.calibrate.max_radius * radius;
        let finite = position.iter().chain(gain.iter()).all(|v| v.is_finite());
        if !finite || !out.converged {
            (
                Status::NotConverged,
                Some(if finite {
                    let (iterations, last_decrease) = (out.iterations, out.last_decrease);
                    let condition = self.condition;
                    format!(
                        "the joint fit did not converge in {iterations} iterations (the cost still falls by \
                         {last_decrease:.1e} of itself per iteration): the data fix the array weakly (smallest \
                         singular value of the references' gauge matrix {:.2}, condition of the coefficients \
                         {condition:.1e}); add references at more places, lower lmax, or allow more iterations",
                        self.gauge_sv.last().copied().unwrap_or(f64::NAN)
                    )
                } else {
                    "the joint fit did not converge (non-finite parameters)".to_string()
                }),
            )
        } else if singular {
            (
                Status::Unidentifiable,
                Some(
                    "the responses cannot determine this sensor's parameters (singular block)"
                        .to_string(),
                ),
            )
        } else if outside {
            (
                Status::OutsideModel,
                Some(format!(
                    "fitted position is {:.1} mm from the origin, beyond {:.2} x the array's radius",
                    (position - origin).norm() * 1e3,
                    params.calibrate.max_radius
                )),
            )
        } else if rel.is_nan() || rel > params.calibrate.max_rel_residual {
            (
                Status::PoorFit,
                Some(format!(
                    "the joint fit leaves a relative residual of {rel:.3} (at most {} accepted)",
                    params.calibrate.max_rel_residual
                )),
            )
        } else {
            (Status::Ok, None)
        }
    }

    /// The references' results into `results` (held at their given geometry, zero sd, their
    /// relative residual), and the per-coil nRMSE ‖y − ŷ‖/‖y‖ over the single-coil responses of
    /// the free and the reference channels, with the number of those responses.
    fn held_results(
        &self,
        state: &mut State,
        results: &mut [Option<ChannelResult>],
    ) -> (Vec<f64>, usize) {
        let frame = self.frame;
        let n_coils = frame.coils.len();
        let model = frame.model(&state.beta);
        let exc = frame.excitations(&model, &state.drift);
        let (mut num, mut den) = (vec![0.0; n_coils], vec![0.0; n_coils]);
        let mut points = 0;
        let mut tally = |data: &GroupData, prob: &GroupProblem| {
            for o in &data.observations {
                if let Some(c) = exc[data.row_excitation[o.excitation]].single_coil() {
                    num[c] += (o.y - prob.predict(o)).powi(2);
                    den[c] += o.y * o.y;
                    points += 1;
                }
            }
        };
        for g in &state.groups {
            tally(&g.data, &g.data.problem(&model, g.position, &g.gains));
        }
        for f in state.fixed.iter_mut() {
            refresh_table(&mut f.data, &exc);
            let prob = f.data.problem(&model, f.position, &[f.gain]);
            tally(&f.data, &prob);
            let (mut a, mut b) = (0.0, 0.0);
            for o in &f.data.observations {
                a += (o.y - prob.predict(o)).powi(2);
                b += o.y * o.y;
            }
            let c = &self.channels[f.index];
            results[f.index] = Some(ChannelResult {
                channel: c.name.clone(),
                sensor: c.sensor.clone(),
                position: f.position,
                gain_vector: f.gain,
                sd_pos: 0.0,
                sd_angle: 0.0,
                sd_gain: 0.0,
                rel_residual: (a / b).sqrt(),
                misfit: f64::NAN,
                status: Status::Ok,
                message: Some("reference: held at its given geometry and gain".into()),
                start: Start::Nominal,
                tilt: super::TiltOutcome::NotAsked,
                final_fit: super::FinalFitChoice::NotAsked,
            });
        }
        let coil_nrmse = num
            .iter()
            .zip(&den)
            .map(|(n, d)| if *d > 0.0 { (n / d).sqrt() } else { f64::NAN })
            .collect();
        (coil_nrmse, points)
    }
}

/// Free group `gi`'s covariance (`None` for a singular block): σ₀² (U_g⁻¹ + U_g⁻¹ W_gᵀ S⁻¹ W_g
/// U_g⁻¹ + (τ²/σ₀²) Z_g Z_gᵀ + (κ²/σ₀²) Z_i,g Z_i,gᵀ), from the solver's scaled parameters to
/// physical ones (position by R, the model's scale; each gain by its size).
fn group_covariance(
    frame: &Frame,
    g: &Group,
    gi: usize,
    schur: &Schur,
    comps: &Components,
) -> Option<DMatrix<f64>> {
    let (sigma2, tau2, kappa2) = (comps.sigma2, comps.tau2, comps.kappa2);
    let radius = frame.radius;
    schur.group_parts[gi].as_ref().map(|(uinv, uinv_wt)| {
        let mut c = uinv + uinv_wt * &schur.s_inv * uinv_wt.transpose();
        if let Some(Some(z)) = comps.tail.as_ref().map(|t| &t.term.z_g[gi]) {
            c += z * z.transpose() * (tau2 / sigma2);
        }
        if let Some(Some(z)) = comps.current.as_ref().map(|(_, t)| &t.z_g[gi]) {
            c += z * z.transpose() * (kappa2 / sigma2);
        }
        // Scaled → physical: position by R (the model's scale), gains by their size.
        let mut units = vec![radius; 3];
        for gv in &g.gains {
            units.extend([gv.norm(); 3]);
        }
        DMatrix::from_fn(c.nrows(), c.ncols(), |i, j| {
            c[(i, j)] * units[i] * units[j] * sigma2
        })
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calibrate::fixtures::{random_channels, synthetic_model};

    /// The weighted residuals of the whole problem: references first, then the groups.
    fn residual_vector(
        frame: &Frame,
        beta: &DMatrix<f64>,
        drift: &DMatrix<f64>,
        groups: &mut [Group],
        fixed: &mut [Fixed],
    ) -> DVector<f64> {
        let model = frame.model(beta);
        let exc = frame.excitations(&model, drift);
        let mut out = Vec::new();
        for f in fixed.iter_mut() {
            refresh_table(&mut f.data, &exc);
            out.extend(
                f.data
                    .problem(&model, f.position, &[f.gain])
                    .residuals()
                    .unwrap()
                    .iter(),
            );
        }
        for g in groups.iter_mut() {
            refresh_table(&mut g.data, &exc);
            out.extend(
                g.data
                    .problem(&model, g.position, &g.gains)
                    .residuals()
                    .unwrap()
                    .iter(),
            );
        }
        // The unknown currents' prior, each offset a residual δi/σ.
        for &(src, j, sd) in &frame.unknown_currents {
            out.push(drift[(frame.runs + src, j)] / sd);
        }
        DVector::from_vec(out)
    }

    /// The normal equations (V, W_g, U_g, b) against JᵀJ and Jᵀρ with J by central differences of
    /// the residuals in the solver's own parameters (coefficients at unit radius, group parameters
    /// scaled as in `GroupProblem`).
    #[test]
    fn normal_equations_match_finite_differences() {
        normal_equations_match_finite_differences_with(false);
        normal_equations_match_finite_differences_with(true);
        // The designed pattern's currents as unknowns (off their given values), beside the
        // drifts, per coil and common.
        for common in [false, true] {
            let mut fx = Fixture::new(common);
            let runs = fx.drift.nrows();
            let pattern = 6;
            let mut drive = DMatrix::zeros(runs + pattern + 1, fx.drift.ncols());
            drive.rows_mut(0, runs).copy_from(&fx.drift);
            for (j, &i) in fx.exc.last().unwrap().currents.iter().enumerate() {
                if i != 0.0 {
                    fx.unknown_currents.push((pattern, j, 0.02));
                    drive[(runs + pattern, j)] = 0.003 * (j as f64 + 1.0);
                }
            }
            fx.drift = drive;
            check_normal_equations(&fx);
        }
    }

    /// The normal equations, then the current-error term, then the cross Gram of the joint
    /// variance components, each against central differences (the later checks use the earlier
    /// ones' Jacobian and current columns).
    fn normal_equations_match_finite_differences_with(common: bool) {
        let fx = Fixture::new(common);
        let (nm, jac, rho) = check_normal_equations(&fx);
        let (cols, f) = check_current_term(&fx, &nm, &jac, &rho);
        check_cross_gram(&fx, &nm, &cols, &f);
    }

    /// The finite-difference tests' problem: two sessions, each group and the references in
    /// both, the runs of single coils and of designed excitations separate (4 runs, 3 of them
    /// with drift parameters), the coefficients and drifts off the truth.
    struct Fixture {
        truth_model: Model,
        truth: Vec<crate::calibrate::fixtures::TrueChannel>,
        exc: Vec<Excitation>,
        chans: Vec<Channel>,
        run: Vec<usize>,
        source: Vec<usize>,
        common: bool,
        beta: DMatrix<f64>,
        drift: DMatrix<f64>,
        /// The pattern's currents as unknowns ([`Frame::unknown_currents`]), when tested.
        unknown_currents: Vec<(usize, usize, f64)>,
    }

    impl Fixture {
        fn new(common: bool) -> Fixture {
            let truth_model = synthetic_model(6, 2, 7).unwrap();
            let exc = Excitation::single_coils(&truth_model);
            let truth = random_channels(6, 2, &truth_model.origin, 0.08, 2.0, 3);
            let chans =
                crate::calibrate::fixtures::model_channels(&truth_model, &exc, &truth, 1e-3, 5);
            let mut exc = exc;
            exc.push(Excitation::from_currents(
                &truth_model,
                "pattern",
                &[0.5, -1.0, 0.2, 0.0, 0.7, 0.3],
            ));
            let mut chans = chans;
            for c in chans.iter_mut() {
                let y = c.responses.iter().map(|r| r.value).sum::<f64>() * 0.4;
                c.responses.push(crate::calibrate::Response {
                    excitation: 6,
                    value: y,
                    sd: Some(1e-3),
                });
            }
            let Runs {
                keys,
                run,
                source,
                excitations: exc,
                channels: chans,
            } = runs(&exc, &chans, &[0, 1, 0, 1, 0, 1], true).unwrap();
            assert_eq!(keys.len(), 4);
            // Off the truth, so that the residuals are not small.
            let mut beta = truth_model.coefficients.clone();
            beta[(0, 0)] *= 1.1;
            let drift = DMatrix::from_fn(4, 6, |r, j| {
                if r == 0 {
                    0.0
                } else {
                    0.01 * (r as f64) - 0.003 * j as f64
                }
            });
            Fixture {
                truth_model,
                truth,
                exc,
                chans,
                run,
                source,
                common,
                beta,
                drift,
                unknown_currents: Vec::new(),
            }
        }

        /// The frame with these currents (the fixture's by default) and lmax.
        fn frame_with(&self, currents: Vec<Vec<f64>>, lmax: usize) -> Frame<'_> {
            Frame {
                coils: &self.truth_model.coils,
                currents,
                names: self.exc.iter().map(|e| e.name.clone()).collect(),
                origin: self.truth_model.origin,
                radius: 0.1,
                lmax,
                run: self.run.clone(),
                runs: 4,
                common: self.common,
                prior: None,
                source: self.source.clone(),
                unknown_currents: self.unknown_currents.clone(),
            }
        }

        fn frame(&self) -> Frame<'_> {
            self.frame_with(self.exc.iter().map(|e| e.currents.clone()).collect(), 2)
        }

        /// The two free groups (channels 2, 3 and 4, 5), off the truth.
        fn groups(&self) -> Vec<Group> {
            let (chans, truth) = (&self.chans, &self.truth);
            (0..2)
                .map(|s| {
                    let m: Vec<usize> = vec![2 * s + 2, 2 * s + 3];
                    let cs: Vec<&Channel> = m.iter().map(|&i| &chans[i]).collect();
                    Group {
                        data: GroupData::new(&self.exc, &cs),
                        position: truth[m[0]].position + Vec3::new(0.003, -0.002, 0.001),
                        gains: m
                            .iter()
                            .map(|&i| {
                                (truth[i].axis + Vec3::new(0.02, 0.01, -0.03)) * truth[i].gain
                            })
                            .collect(),
                        members: m,
                    }
                })
                .collect()
        }

        /// The two references (channels 0 and 1), at the truth.
        fn fixed(&self) -> Vec<Fixed> {
            (0..2)
                .map(|i| Fixed {
                    index: i,
                    data: GroupData::new(&self.exc, &[&self.chans[i]]),
                    position: self.truth[i].position,
                    gain: self.truth[i].axis * self.truth[i].gain,
                })
                .collect()
        }

        /// Parameters: the frame's global ones, and each group's.
        fn layout(&self, frame: &Frame) -> (usize, Vec<usize>) {
            let pg = self
                .groups()
                .iter()
                .map(|g| 3 + 3 * g.gains.len())
                .collect();
            (frame.n_global(), pg)
        }
    }

    /// The normal equations (V, W_g, U_g, b) against JᵀJ and Jᵀρ with J by central differences of
    /// the residuals; returns them with J and ρ.
    fn check_normal_equations(fx: &Fixture) -> (Normal, DMatrix<f64>, DVector<f64>) {
        let frame = fx.frame();
        let (beta, drift) = (&fx.beta, &fx.drift);
        let (mut groups, mut fixed) = (fx.groups(), fx.fixed());
        let nm = normal(&frame, beta, drift, &mut groups, &mut fixed).unwrap();
        let rho = residual_vector(&frame, beta, drift, &mut groups, &mut fixed);
        assert!((rho.norm_squared() - nm.cost).abs() <= 1e-12 * nm.cost);
        let (kn, pg) = fx.layout(&frame);
        let np = kn + pg.iter().sum::<usize>();
        let mut jac = DMatrix::zeros(rho.len(), np);
        let h = 1e-6;
        for col in 0..np {
            let mut d = DVector::zeros(np);
            d[col] = h;
            let eval = |d: &DVector<f64>| {
                let dx = d.rows(0, kn).into_owned();
                let mut off = kn;
                let dp: Vec<DVector<f64>> = pg
                    .iter()
                    .map(|&p| {
                        let v = d.rows(off, p).into_owned();
                        off += p;
                        v
                    })
                    .collect();
                let base = fx.groups();
                let (nb, nd, states) = apply(&frame, beta, drift, &base, &dx, &dp);
                let mut gs = fx.groups();
                for (g, (p, gains)) in gs.iter_mut().zip(states) {
                    g.position = p;
                    g.gains = gains;
                }
                residual_vector(&frame, &nb, &nd, &mut gs, &mut fx.fixed())
            };
            let plus = eval(&d);
            let minus = eval(&(-d));
            jac.set_column(col, &((plus - minus) / (2.0 * h)));
        }
        let jtj = jac.transpose() * &jac;
        let jtr = jac.transpose() * &rho;
        let close = |a: f64, b: f64, scale: f64| (a - b).abs() <= 1e-5 * scale;
        let vscale = jtj.amax();
        for i in 0..kn {
            assert!(
                close(nm.b[i], jtr[i], jtr.amax()),
                "b[{i}]: {} vs {}",
                nm.b[i],
                jtr[i]
            );
            for j in 0..kn {
                assert!(close(nm.v[(i, j)], jtj[(i, j)], vscale), "V[{i},{j}]");
            }
        }
        let mut off = kn;
        for (g, (u, bg, w)) in nm.groups.iter().enumerate() {
            for a in 0..pg[g] {
                assert!(close(bg[a], jtr[off + a], jtr.amax()), "b_g[{g}][{a}]");
                for b in 0..pg[g] {
                    assert!(close(u[(a, b)], jtj[(off + a, off + b)], vscale), "U");
                }
                for i in 0..kn {
                    assert!(
                        close(w[(i, a)], jtj[(i, off + a)], vscale),
                        "W[{g}][{i},{a}]"
                    );
                }
            }
            off += pg[g];
        }
        (nm, jac, rho)
    }

    /// The current-error term: G = Jᵀ F and ‖F‖² against F = σ ∂ρ/∂i by central differences of
    /// the residuals in each input excitation's coil current (moved in every run of it), and
    /// F_iᵀ F_i, F_iᵀ ρ; returns the term's columns and F.
    fn check_current_term(
        fx: &Fixture,
        nm: &Normal,
        jac: &DMatrix<f64>,
        rho: &DVector<f64>,
    ) -> (CurrentCols, DMatrix<f64>) {
        let frame = fx.frame();
        let (beta, drift, source) = (&fx.beta, &fx.drift, &fx.source);
        let (kn, pg) = fx.layout(&frame);
        let close = |a: f64, b: f64, scale: f64| (a - b).abs() <= 1e-5 * scale;
        let n_in = 7;
        let sd: Vec<Vec<f64>> = (0..n_in)
            .map(|e| {
                (0..6)
                    .map(|j| match e {
                        6 => 1e-2 * (1.0 + j as f64),
                        2 if j == 2 => 3e-2,
                        _ => 0.0,
                    })
                    .collect()
            })
            .collect();
        let (cols, g_b, g_g, f2) =
            current_term(&frame, beta, drift, nm, source, &sd).expect("currents with an sd");
        let mut f_cols = Vec::new();
        for (e_in, row) in sd.iter().enumerate() {
            for (j, &s) in row.iter().enumerate() {
                if s == 0.0
                    || !source
                        .iter()
                        .enumerate()
                        .any(|(e, &src)| src == e_in && frame.currents[e][j] != 0.0)
                {
                    continue;
                }
                let h = 1e-6;
                let eval = |d: f64| {
                    let mut currents = frame.currents.clone();
                    for (e, &src) in source.iter().enumerate() {
                        if src == e_in {
                            currents[e][j] += d;
                        }
                    }
                    let moved = fx.frame_with(currents, frame.lmax);
                    residual_vector(&moved, beta, drift, &mut fx.groups(), &mut fx.fixed())
                };
                f_cols.push((eval(h) - eval(-h)) * (s / (2.0 * h)));
            }
        }
        let f = DMatrix::from_columns(&f_cols);
        assert_eq!(f.ncols(), g_b.ncols());
        // F_iᵀ F_i and F_iᵀ ρ, the variance components' pieces.
        let (ff, fr) = (f.transpose() * &f, f.transpose() * rho);
        for a in 0..f.ncols() {
            assert!(
                (cols.proj[a] - fr[a]).abs() <= 1e-6 * fr.amax(),
                "Fᵀρ[{a}]: {} vs {}",
                cols.proj[a],
                fr[a]
            );
            for b in 0..f.ncols() {
                assert!(
                    (cols.gram[(a, b)] - ff[(a, b)]).abs() <= 1e-6 * ff.amax(),
                    "FᵀF[{a},{b}]: {} vs {}",
                    cols.gram[(a, b)],
                    ff[(a, b)]
                );
            }
        }
        let g = jac.transpose() * &f;
        let gscale = g.amax();
        assert!(
            (f2 - f.norm_squared()).abs() <= 1e-6 * f2,
            "‖F‖² {f2} vs {}",
            f.norm_squared()
        );
        for c in 0..f.ncols() {
            for i in 0..kn {
                assert!(
                    close(g_b[(i, c)], g[(i, c)], gscale),
                    "G_B[{i},{c}]: {} vs {}",
                    g_b[(i, c)],
                    g[(i, c)]
                );
            }
            let mut off = kn;
            for (gi, gg) in g_g.iter().enumerate() {
                for a in 0..pg[gi] {
                    assert!(
                        close(gg[(a, c)], g[(off + a, c)], gscale),
                        "G_g[{gi}][{a},{c}]"
                    );
                }
                off += pg[gi];
            }
        }
        (cols, f)
    }

    /// The cross Gram F_tᵀ F_i of the joint variance components, against F_t = σ_t ∂ρ/∂x_t by
    /// central differences in the omitted coefficients (at unit radius) of the extended frame.
    fn check_cross_gram(fx: &Fixture, nm: &Normal, cols: &CurrentCols, f: &DMatrix<f64>) {
        let frame = fx.frame();
        let (beta, drift) = (&fx.beta, &fx.drift);
        let degrees = 2;
        let ext = fx.frame_with(frame.currents.clone(), frame.lmax + degrees);
        let (k, kx) = (frame.k(), ext.k());
        let sigma = tail_sd(&frame, beta, ext.lmax);
        let mut beta_ext = DMatrix::zeros(kx, 6);
        beta_ext.view_mut((0, 0), (k, 6)).copy_from(beta);
        let scale_ext = ext.coefficient_scale();
        let mut ft_cols = Vec::new();
        for j in 0..6 {
            for kk in k..kx {
                let st = sigma[(kk - k, j)];
                if st <= 0.0 {
                    continue;
                }
                let h = 1e-3 / scale_ext[kk];
                let eval = |d: f64| {
                    let mut b = beta_ext.clone();
                    b[(kk, j)] += d;
                    residual_vector(&ext, &b, drift, &mut fx.groups(), &mut fx.fixed())
                };
                ft_cols.push((eval(h) - eval(-h)) * (st / (2.0 * h * scale_ext[kk])));
            }
        }
        let ft = DMatrix::from_columns(&ft_cols);
        let cross_fd = ft.transpose() * f;
        // The fit's pieces that the cross Gram does not use: any invertible stand-ins.
        let parts: Vec<Option<(DMatrix<f64>, DMatrix<f64>)>> = nm
            .groups
            .iter()
            .map(|(u, _, w)| {
                let uinv = u.clone().try_inverse().unwrap();
                let uinv_wt = &uinv * w.transpose();
                Some((uinv, uinv_wt))
            })
            .collect();
        let schur = Schur {
            group_parts: parts,
            s_inv: DMatrix::identity(nm.v.nrows(), nm.v.nrows()),
            condition: f64::NAN,
        };
        let mut state = State {
            beta: beta.clone(),
            drift: drift.clone(),
            groups: fx.groups(),
            fixed: fx.fixed(),
        };
        let tail =
            truncation_term(&frame, &mut state, &schur, degrees, Some(cols)).expect("a tail");
        let cross = tail.cross.expect("the cross Gram");
        assert_eq!(cross.shape(), cross_fd.shape());
        let cscale = cross_fd.amax();
        assert!(cscale > 0.0);
        for a in 0..cross.nrows() {
            for b in 0..cross.ncols() {
                assert!(
                    (cross[(a, b)] - cross_fd[(a, b)]).abs() <= 1e-5 * cscale,
                    "F_tᵀF_i[{a},{b}]: {} vs {}",
                    cross[(a, b)],
                    cross_fd[(a, b)]
                );
            }
        }
    }

    /// Without references the joint normal matrix has exactly 8 null directions (3 translations, 3
    /// rotations, the dilation, the gain scale: the module doc's gauge), and no more.
    #[test]
    fn without_references_exactly_the_8_gauge_directions_are_free() {
        let model = synthetic_model(6, 2, 21).unwrap();
        let exc = Excitation::single_coils(&model);
        let truth = random_channels(40, 2, &model.origin, 0.08, 2.0, 22);
        let chans = crate::calibrate::fixtures::model_channels(&model, &exc, &truth, 0.0, 23);
        let frame = Frame {
            coils: &model.coils,
            currents: exc.iter().map(|e| e.currents.clone()).collect(),
            names: exc.iter().map(|e| e.name.clone()).collect(),
            origin: model.origin,
            radius: 0.1,
            lmax: 2,
            run: vec![0; exc.len()],
            runs: 1,
            common: false,
            prior: None,
            source: vec![],
            unknown_currents: vec![],
        };
        let mut groups: Vec<Group> = (0..20)
            .map(|s| {
                let m = vec![2 * s, 2 * s + 1];
                let cs: Vec<&Channel> = m.iter().map(|&i| &chans[i]).collect();
                Group {
                    data: GroupData::new(&exc, &cs),
                    position: truth[2 * s].position,
                    gains: m.iter().map(|&i| truth[i].axis * truth[i].gain).collect(),
                    members: m,
                }
            })
            .collect();
        let drift = DMatrix::zeros(1, model.coils.len());
        let nm = normal(&frame, &model.coefficients, &drift, &mut groups, &mut []).unwrap();
        let kn = nm.v.nrows();
        let np = kn + 9 * groups.len();
        let mut h = DMatrix::zeros(np, np);
        h.view_mut((0, 0), (kn, kn)).copy_from(&nm.v);
        let mut off = kn;
        for (u, _, w) in &nm.groups {
            h.view_mut((off, off), (9, 9)).copy_from(u);
            h.view_mut((0, off), (kn, 9)).copy_from(w);
            h.view_mut((off, 0), (9, kn)).copy_from(&w.transpose());
            off += 9;
        }
        let d: Vec<f64> = (0..np).map(|i| 1.0 / h[(i, i)].sqrt()).collect();
        let eq = DMatrix::from_fn(np, np, |i, j| h[(i, j)] * d[i] * d[j]);
        let mut ev: Vec<f64> = eq.symmetric_eigen().eigenvalues.iter().copied().collect();
        ev.sort_by(f64::total_cmp);
        let top = ev[np - 1];
        assert!(ev[7] < 1e-10 * top, "8th smallest {:e} of {top:e}", ev[7]);
        assert!(
            ev[8] > 1e-7 * top,
            "9th smallest {:e} of {top:e}: more than the gauge is free",
            ev[8]
        );
    }

    #[test]
    fn gauge_matrix_rank_names_what_the_references_leave_free() {
        let o = Vec3::zeros();
        let tri = |p: Vec3| -> Vec<Reference> {
            (0..3)
                .map(|a| Reference {
                    position: p,
                    axis: Vec3::ith(a, 1.0),
                    gain: 1.0,
                })
                .collect()
        };
        // One triaxial sensor: only the dilation about it is free.
        let (free, _) = gauge_modes(&tri(Vec3::new(0.02, 0.0, 0.0)), &o, 0.1, 1e-6);
        assert_eq!(free.len(), 1, "{free:?}");
        assert!(
            free[0].contains("dilation about (20.0, 0.0, 0.0)"),
            "{free:?}"
        );
        // Two: all fixed.
        let mut two = tri(Vec3::new(0.02, 0.0, 0.0));
        two.extend(tri(Vec3::new(-0.03, 0.05, 0.0)));
        assert!(gauge_modes(&two, &o, 0.1, 1e-6).0.is_empty());
        // Collinear single-axis references with axes along their line: the rotation about it.
        let line: Vec<Reference> = [0.0, 0.03, 0.07]
            .iter()
            .map(|&z| Reference {
                position: Vec3::new(0.01, 0.0, z),
                axis: Vec3::z(),
                gain: 2.0,
            })
            .collect();
        let (free, _) = gauge_modes(&line, &o, 0.1, 1e-6);
        assert_eq!(free.len(), 1, "{free:?}");
        assert!(
            free[0].contains("rotation about the axis (0.000, 0.000, 1.000)"),
            "{free:?}"
        );
        assert!(free[0].contains("through (10.0, 0.0"), "{free:?}");
        // None: everything.
        assert!(gauge_modes(&[], &o, 0.1, 1e-6).0[0].contains("all 8"));
    }
}
