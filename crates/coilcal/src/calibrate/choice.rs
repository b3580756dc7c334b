//! The choice of a group's final fit ([`super::FinalFit::Auto`]): every response where the
//! single-coil and the designed-excitation sessions agree, the single coils alone where they do not.
//!
//! ## Why
//!
//! A sensor's designed-excitation responses are recorded in another session than its single-coil
//! ones, with errors of their own that no coil model knows: an OPM's cross-axis projection in the
//! shield's residual field, redrawn per session (its effective axis differs between the sessions),
//! the drift of the coil currents between the sessions, the DAC's quantization of a designed
//! pattern's small currents. Fitting every response then pulls the position toward a compromise
//! between the sessions; the single coils alone (the paper's step 4) do not inherit those errors,
//! but where the sessions agree they throw information away. The test below tells the two apart per
//! group, from the group's own data.
//!
//! ## The test: the designed responses against the single coils' prediction
//!
//! Let θ_S be the fit of the group's single-coil rows S alone, and ρ the weighted residuals of every
//! row (single-coil and designed, D) at θ_S ([`super::fit`]'s module doc). To first order about the
//! truth, with e the rows' weighted errors (noise and the coil models' error), the single-coil fit
//! moves by A_S e_S, A_S = (J_SᵀJ_S)⁻¹J_Sᵀ, so the designed rows' prediction residual is
//!
//! r_D = ρ_D(θ_S) = e_D − J_D A_S e_S = M e,   M = [−J_D A_S, I_D],
//!
//! with covariance C = M Ω Mᵀ, Ω = I + Ω_m the errors' covariance over all rows (weights 1/σ of the
//! known standard errors) and Ω_m the coil models' error ([`super::fit`]'s "Uncertainty"; a
//! designed excitation's model error is its coils', so it is correlated with the single-coil rows',
//! which this carries). If the sessions agree,
//!
//! χ² = r_Dᵀ C⁻¹ r_D
//!
//! follows χ²(n_D), and the p-value is its upper tail (Chow's predictive test with the noise known).
//! Where it is below [`super::CalibrateParams::tilt_test_p`] the designed responses are not what the
//! single coils predict, and the group is fitted on its single coils alone.
//!
//! The reason also gives the single coils' own residual over its expectation,
//! ρ_Sᵀρ_S / tr((I − P_S) Ω_SS) (P_S the projection onto J_S's columns): near 1 where the noise and the
//! model error explain them (0.97 over 30 simulated groups whose sessions agree). Well above 1, the
//! errors are under-estimated for the single coils too, and the designed rows' χ² is inflated with
//! them, so a disagreement then may be the models' rather than the sessions'. (Dividing χ²/n_D by it,
//! an F form, would guard against that; it has not been measured on the labs below.)
//!
//! The test needs the responses' standard errors (`responses_sd.tsv`): without them the noise of
//! each kind of response is only known relative to its own size (the weights of [`super::fit`]),
//! and the designed responses' noise cannot be told from the single coils' residual (on simulated
//! channels whose two kinds differ in relative noise by 1.6×, an F-test with σ̂² from the single
//! coils switched 8 of 10 groups whose sessions agree), and the coil models' error estimate (without
//! it, χ² on the noise alone takes every model error for a disagreement: a selfcal model.json, a
//! geometric model). It also needs single-coil rows that determine the group by themselves (3 per
//! channel, more than the parameters). Otherwise every response is fitted, and
//! [`super::FinalFitChoice`] says why. So is it where a tilt of the designed responses is asked for
//! ([`super::CalibrateParams::designed_tilt`]: the tilt needs them), and where the fit of every
//! response does not converge but the single coils' does, the group keeps the single coils' fit.
//!
//! ## Measured (`examples/final_fit_choice.rs`, 5 seeds)
//!
//! RMS position error after rigid alignment, fluxgate / OPM (mm), with the plain coil models:
//!
//! | lab, placement error | every response | single coils | this choice | channels on single coils |
//! |---|---|---|---|---|
//! | clean, 0 | 0.070 / 0.040 | 0.104 / 0.014 | 0.070 / 0.040 | 0 of 90 / 0 of 240 |
//! | paper, 0 | 0.359 / 0.247 | 0.247 / 0.127 | 0.253 / 0.127 | 73 / 240 |
//! | paper, 1 mm / ° | 0.397 / 0.254 | 0.326 / 0.210 | 0.333 / 0.210 | 65 / 240 |
//! | paper-realistic, 0 | 0.756 / 1.242 | 0.633 / 0.396 | 0.638 / 0.396 | 68 / 240 |
//! | paper-realistic, 1 mm / ° | 0.781 / 1.368 | 0.681 / 0.421 | 0.683 / 0.421 | 65 / 240 |
//!
//! With refined placements and the coil scales (`--coil-scales`, whose joint estimate then finds
//! the sessions in agreement for most sensors): clean 0.073 / 0.039 against 0.073 / 0.044; paper
//! 0.107 / 0.079 (0) and 0.137 / 0.113 (1 mm / °), as every response's; paper-realistic 0.236 /
//! 0.238 against 0.236 / 0.603, 120 of 240 OPM channels `ok` against 10 (the others `poor-fit`: the
//! single coils' residual of the B_y channels is ~12× its prediction there), their RMS z 0.36. The
//! RMS z of the `ok` positions is within 0.1 of every response's on the clean and paper labs,
//! except paper refined + scales (2.1 against 1.8 as estimated; 0.73 against 0.67 after the rigid
//! alignment). The F-test of a free reading vector of the designed rows (the tilt with its gain
//! part), tried first, switched too few sensors on the paper lab (its sessions differ by drift and
//! the DAC, not by an axis): OPMs 0.251 mm against 0.127.

use nalgebra::DMatrix;

use super::fit::GroupProblem;
use super::{Excitation, GroupData};
use crate::field::CoilField;
use crate::model::ModelError;
use levenberg_marquardt::LeastSquaresProblem;

/// The upper tail of the test (module doc) of `all`'s designed rows against the single-coil fit
/// `single` (at its minimum, over `single_rows` of the same channels), χ²/n_D, and the single-coil
/// rows' own residual over its expectation, ρ_Sᵀρ_S / tr((I − P_S) Ω_SS) (P_S the projection onto
/// J_S's columns; 1 where the noise and the model error explain them, above where they do not, and
/// then the designed rows' χ² is inflated too); or why it cannot be made (no designed row, no
/// degree of freedom, a singular prediction covariance).
/// `error_terms`: the coils' model error and each excitation's share of it (as in
/// [`super::calibrate`]).
pub(crate) fn designed_against_single(
    model: &dyn CoilField,
    excitations: &[Excitation],
    all: &GroupData,
    single: &GroupProblem,
    single_rows: usize,
    error_terms: Option<(&ModelError, &[Vec<f64>])>,
) -> Result<(f64, f64, f64), String> {
    use statrs::distribution::{ChiSquared, ContinuousCDF};
    let singular = || "the designed responses' prediction covariance is singular".to_string();
    if !all.known_noise {
        return Err(
            "the responses have no standard errors (responses_sd.tsv), without which the designed responses' \
             noise is not known beside the single coils'"
                .into(),
        );
    }
    let Some((err, u)) = error_terms else {
        // Noise alone would take every coil model's error for a disagreement of the sessions.
        return Err(
            "the coil models have no error estimate (a model.json without the \"error\" of `coilcal fit-model`), \
             without which the designed responses' prediction error is not known"
                .into(),
        );
    };
    let gains: Vec<_> = (0..single.channels()).map(|c| single.gain(c)).collect();
    let problem = all.problem(model, single.position(), &gains);
    let (Some(jac), Some(rho)) = (problem.jacobian(), problem.residuals()) else {
        return Err("the residuals at the single coils' fit are not finite".into());
    };
    let n = rho.len();
    let p = jac.ncols();
    let designed: Vec<bool> = all
        .observations
        .iter()
        .map(|o| !excitations[all.row_excitation[o.excitation]].is_single_coil())
        .collect();
    let s_idx: Vec<usize> = (0..n).filter(|&i| !designed[i]).collect();
    let d_idx: Vec<usize> = (0..n).filter(|&i| designed[i]).collect();
    let (ns, nd) = (s_idx.len(), d_idx.len());
    if nd == 0 {
        return Err("no designed response to compare".into());
    }
    if ns <= p || ns != single_rows {
        return Err("no degree of freedom left in the single coils' fit".into());
    }
    let js = jac.select_rows(&s_idx);
    let jd = jac.select_rows(&d_idx);
    let Some(inv) = (js.transpose() * &js).try_inverse() else {
        return Err(singular());
    };
    // M = [−J_D A_S, I_D] in the rows' own order; A_S = (J_SᵀJ_S)⁻¹J_Sᵀ.
    let a_s = &inv * js.transpose();
    let jda = -(&jd * &a_s);
    let mut m = DMatrix::zeros(nd, n);
    for (k, &i) in s_idx.iter().enumerate() {
        m.column_mut(i).copy_from(&jda.column(k));
    }
    for (k, &i) in d_idx.iter().enumerate() {
        m[(k, i)] = 1.0;
    }
    let u_rows: Vec<&[f64]> = all
        .row_excitation
        .iter()
        .map(|&e| u[e].as_slice())
        .collect();
    let omega = DMatrix::identity(n, n) + problem.model_error_covariance(err, &u_rows);
    // The single coils' own misfit: E[ρ_Sᵀρ_S] = tr((I − P_S) Ω_SS).
    let omega_ss = omega.select_rows(&s_idx).select_columns(&s_idx);
    let p_s = &js * &a_s;
    let expected_s = (omega_ss.trace() - (&p_s * &omega_ss).trace()).max(f64::MIN_POSITIVE);
    let rho_s: f64 = s_idx.iter().map(|&i| rho[i] * rho[i]).sum();
    let single_misfit = rho_s / expected_s;
    let c = &m * omega * m.transpose();
    let r = DMatrix::from_fn(nd, 1, |k, _| rho[d_idx[k]]);
    let Some(chol) = c.cholesky() else {
        return Err(singular());
    };
    let chi2 = (r.transpose() * chol.solve(&r))[(0, 0)];
    if !chi2.is_finite() {
        return Err(singular());
    }
    let stat = chi2 / nd as f64;
    let p_value = ChiSquared::new(nd as f64).map_or(f64::NAN, |law| law.sf(chi2));
    if p_value.is_nan() {
        return Err(singular());
    }
    Ok((p_value, stat, single_misfit))
}

impl super::ChannelResult {
    /// Its row of fit.tsv, as [`crate::schema::FIT_COLUMNS`]: the final fit's responses
    /// (`all`, `single-coils`, `-`) and the test's p-value; the designed excitations' tilt (`fitted`,
    /// `not-fitted`, `-`), **t** (V/T), the angle between **g** and **g** + **t** (rad) and its
    /// relative change of gain along **g** (with `--tilt-gain`; else 0), the tilt's F-test p-value;
    /// and the reasons (final fit; tilt), `n/a` for numbers not made.
    pub fn fit_row(&self) -> Vec<String> {
        use super::{FinalFitChoice, TiltOutcome};
        let num = crate::num::fmt_num;
        let (fit_p, fit_reason) = match &self.final_fit {
            FinalFitChoice::NotAsked => (f64::NAN, String::new()),
            FinalFitChoice::AllResponses { reason, p_value }
            | FinalFitChoice::SingleCoils { reason, p_value } => (*p_value, reason.clone()),
        };
        let (kind, t, angle, gain, tilt_p, tilt_reason) = match &self.tilt {
            TiltOutcome::NotAsked => ("-", None, f64::NAN, f64::NAN, f64::NAN, String::new()),
            TiltOutcome::Fitted { tilt, p_value, .. } => {
                let g = self.gain();
                let n = self.gain_vector / g;
                let along = n.dot(tilt);
                let angle = (tilt - n * along).norm().atan2(g + along);
                (
                    "fitted",
                    Some(*tilt),
                    angle,
                    along / g,
                    *p_value,
                    String::new(),
                )
            }
            TiltOutcome::NotFitted { reason, p_value } => (
                "not-fitted",
                None,
                f64::NAN,
                f64::NAN,
                *p_value,
                reason.clone(),
            ),
        };
        let reason = [fit_reason, tilt_reason]
            .into_iter()
            .filter(|r| !r.is_empty())
            .collect::<Vec<_>>()
            .join("; ");
        let t = t.map_or([f64::NAN; 3], |t| [t.x, t.y, t.z]);
        vec![
            self.channel.clone(),
            self.final_fit.as_str().to_string(),
            num(fit_p),
            kind.to_string(),
            num(t[0]),
            num(t[1]),
            num(t[2]),
            num(angle),
            num(gain),
            num(tilt_p),
            if reason.is_empty() {
                "n/a".to_string()
            } else {
                reason
            },
        ]
    }
}
