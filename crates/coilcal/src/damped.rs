//! The damped least-squares (Levenberg–Marquardt) solvers of the crate, in one place.
//!
//! ## The dense solver ([`solver`], [`LmParams`], [`converged`])
//!
//! The fits that hand a problem and its Jacobian to the MINPACK-style solver of the
//! `levenberg-marquardt` crate (a calibration group's fit, [`crate::calibrate::fit`]; the refinement
//! of a geometric model, [`crate::geometry::refine`]; the tracking's updates, [`crate::track`]) build
//! it here, with one relative tolerance and patience, and judge its termination the same way.
//!
//! ## The Schur-complement iteration (`minimize`)
//!
//! The damped Gauss–Newton iteration of the joint fits that are solved by a Schur complement of
//! their own ([`crate::calibrate::scales`], [`crate::calibrate::selfcal`]): there the normal
//! equations are formed and reduced block by block, so the dense solvers of the `levenberg-marquardt`
//! crate do not apply, but the damping strategy is the usual one and is written once, here.
//!
//! From the current state x with cost F(x) (half the weighted sum of squares, or any cost the step
//! decreases), each iteration tries the step of (JᵀJ + λ D) δ = −Jᵀρ (D the diagonal of JᵀJ; formed by
//! the caller) for λ = λ₀, 4λ₀, 16λ₀, … until one lowers the cost, accepts it and divides λ by 3
//! (at least 10⁻¹²). It stops converged when the accepted decrease F(x) − F(x') is at most
//! `tolerance` · F(x), or when no λ below 10¹² lowers the cost (the minimum within rounding), and
//! unconverged after `max_iterations`.

use levenberg_marquardt::{LevenbergMarquardt, TerminationReason};

/// Options of the LM solver.
#[derive(Clone, Debug)]
pub struct LmParams {
    /// Relative tolerance on the objective and on the parameters.
    pub tolerance: f64,
    /// Most residual evaluations per parameter (MINPACK's patience).
    pub patience: usize,
}

impl Default for LmParams {
    fn default() -> Self {
        LmParams {
            tolerance: 1e-10,
            patience: 100,
        }
    }
}

/// The LM solver with one relative `tolerance` on the objective, the parameters and the gradient, and
/// `patience` evaluations per parameter; shared by every fit of the crate.
pub fn solver(tolerance: f64, patience: usize) -> LevenbergMarquardt<f64> {
    LevenbergMarquardt::new()
        .with_ftol(tolerance)
        .with_xtol(tolerance)
        .with_gtol(tolerance)
        .with_patience(patience)
}

/// Whether a termination counts as converged: the solver's own criteria, or no further improvement
/// possible at machine precision (the tolerances are tighter than the data can support).
pub fn converged(termination: &TerminationReason) -> bool {
    termination.was_successful()
        || matches!(termination, TerminationReason::NoImprovementPossible(_))
}

/// How the iteration ended.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Outcome {
    /// Iterations made (accepted steps, and the last try).
    pub iterations: usize,
    /// Whether it stopped by the tolerance or at the minimum within rounding.
    pub converged: bool,
    /// The relative decrease (F(x) − F(x'))/F(x) of the last accepted step (NaN if none).
    pub last_decrease: f64,
}

/// The first damping, and the bounds of λ.
const LAMBDA_START: f64 = 1e-3;
const LAMBDA_MAX: f64 = 1e12;
const LAMBDA_MIN: f64 = 1e-12;

/// Runs the iteration on `state`. `cost` is F of a state; `trial(state, λ)` is the state after the
/// step damped by λ (`None` when that step cannot be formed or its cost is not finite); `accept`
/// makes a trial the current state.
pub(crate) fn minimize<S, T>(
    state: &mut S,
    max_iterations: usize,
    tolerance: f64,
    cost: impl Fn(&S) -> f64,
    trial_cost: impl Fn(&T) -> f64,
    mut trial: impl FnMut(&S, f64) -> Option<T>,
    mut accept: impl FnMut(&mut S, T),
) -> Outcome {
    let mut lambda = LAMBDA_START;
    let mut out = Outcome {
        iterations: 0,
        converged: false,
        last_decrease: f64::NAN,
    };
    while out.iterations < max_iterations {
        out.iterations += 1;
        let current = cost(state);
        let mut accepted = None;
        while lambda < LAMBDA_MAX {
            if let Some(t) = trial(state, lambda) {
                if trial_cost(&t) < current {
                    accepted = Some(t);
                    break;
                }
            }
            lambda *= 4.0;
        }
        let Some(t) = accepted else {
            // No step lowers the cost: at the minimum within rounding.
            out.converged = true;
            break;
        };
        let decrease = current - trial_cost(&t);
        out.last_decrease = decrease / current;
        accept(state, t);
        lambda = (lambda / 3.0).max(LAMBDA_MIN);
        if decrease <= tolerance * current {
            out.converged = true;
            break;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// On F(x) = ½ Σ (x_i − c_i)² with the exact Gauss–Newton step damped by λ, the iteration
    /// reaches c and reports convergence; with too few iterations it does not.
    #[test]
    fn minimizes_a_quadratic_and_reports_what_happened() {
        let c = [3.0, -2.0];
        let f = |x: &[f64; 2]| 0.5 * ((x[0] - c[0]).powi(2) + (x[1] - c[1]).powi(2));
        let step = |x: &[f64; 2], l: f64| {
            let t = [
                x[0] + (c[0] - x[0]) / (1.0 + l),
                x[1] + (c[1] - x[1]) / (1.0 + l),
            ];
            Some(t)
        };
        let mut x = [0.0, 0.0];
        let out = minimize(&mut x, 100, 1e-12, f, f, step, |s, t| *s = t);
        assert!(out.converged, "{out:?}");
        assert!(
            (x[0] - 3.0).abs() < 1e-5 && (x[1] + 2.0).abs() < 1e-5,
            "{x:?}"
        );
        let mut y = [0.0, 0.0];
        let out = minimize(&mut y, 1, 1e-12, f, f, step, |s, t| *s = t);
        assert!(!out.converged && out.iterations == 1, "{out:?}");
        assert!(f(&y) < f(&[0.0, 0.0]));
        // A step that never lowers the cost: converged at once (the minimum within rounding).
        let mut z = c;
        let out = minimize(
            &mut z,
            10,
            1e-12,
            f,
            f,
            |_, _| Some([10.0, 10.0]),
            |s, t| *s = t,
        );
        assert!(out.converged && out.last_decrease.is_nan(), "{out:?}");
    }
}
