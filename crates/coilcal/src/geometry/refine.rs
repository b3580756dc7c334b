//! Refining a geometric model from a mapping (`coilcal fit-geometry`): each coil's centre, normal and
//! effective moment (turns × area).
//!
//! A helmet is never built as drawn; a millimetre and a degree per coil are common, and that error, not
//! the noise, limits a calibration with the drawn geometry. A mapping (reference-magnetometer readings
//! m_kc = n_k · B_c(r_k) per ampere at known r_k, n_k; or a jig of sensors of known geometry, the dual
//! of `localize`) determines each coil's pose ([`super::Pose`]) relative to the drawing. Each mapping
//! column is one coil's field, so the coils are independent problems: for coil c, with the pose
//! parameters x = (t/L, ω, s − 1) (L = 1 mm; ω restricted to the two axes perpendicular to a
//! symmetric coil's axis, [`super::Coil::axis`]), minimise
//!
//! Σ_k ρ_k²,   ρ_k = (m_kc − n_k · B'_c(r_k; x)) / ‖m_c‖_RMS,
//!
//! by Levenberg–Marquardt with the analytic Jacobian ∂ρ_k/∂x = −n_kᵀ ∂B'/∂x / ‖m_c‖_RMS
//! ([`super::Coil::pose_jacobian`]), from the given geometry (x = 0).
//!
//! ## What the data cannot determine
//!
//! Before fitting, the Jacobian at the start with its columns equilibrated (each divided by its norm) is
//! decomposed by SVD; if its condition number exceeds [`RefineParams::max_condition`], or there are
//! fewer than three readings per parameter, the coil is left as given (`not-determined`) and the
//! parameter that dominates the least-determined direction is named. The standard deviations of the
//! corrections are those of the noise alone, σ̂² (JᵀJ)⁻¹ with σ̂² = Σρ²/(n − p).
//!
//! ## What the model cannot explain
//!
//! The coils are mapped by one reference sensor, so their residuals after the fit share its noise:
//! with s_c = nRMSE_after · ‖m_c‖_RMS coil c's RMS residual (T/A) and s̃ the median of s_c over the
//! refined coils, a coil with s_c > [`RefineParams::max_residual_ratio`] · s̃ has an error the pose
//! cannot absorb (an unmodelled winding or lead, a wrong element): it is `poor-fit`, its refined pose
//! kept, with the ratio in its message. (Needs at least three refined coils.)
//!
//! Each coil's model error ε_c ([`super::GeometricModel::model_errors`]) is read off its residual as
//! a VSH model's is off its mapping ([`crate::model::ModelError`]): of a refined coil's residual, the
//! share τ = [`crate::model::POINT_ERROR_SHARE`] (in mean square) is taken as the model's own error at
//! a point, the rest as the mapping's noise, ε_c = √τ · nRMSE_after; a `poor-fit` coil's residual is
//! all model error, ε_c = nRMSE_after. A coil not refined keeps the error it was given.

use levenberg_marquardt::LeastSquaresProblem;
use nalgebra::storage::Owned;
use nalgebra::{DMatrix, DVector, Dyn};

use super::{Coil, GeometricModel, Pose};
use crate::damped::{self, LmParams};
use crate::field::CoilField;
use crate::types::Mapping;
use crate::{Error, Vec3};

/// Length unit of the translation parameters (m).
const LENGTH: f64 = 1e-3;

/// Options of [`refine`].
#[derive(Clone, Debug)]
pub struct RefineParams {
    /// Refuse a coil whose equilibrated start Jacobian has a larger condition number.
    pub max_condition: f64,
    /// Fit the effective moment (turns × area) as well as the pose.
    pub fit_moment: bool,
    /// A refined coil whose RMS residual exceeds this many times the median over the refined coils is
    /// `poor-fit` (module doc).
    pub max_residual_ratio: f64,
    /// LM options.
    pub lm: LmParams,
}

impl Default for RefineParams {
    fn default() -> Self {
        RefineParams {
            max_condition: 1e6,
            fit_moment: true,
            max_residual_ratio: 3.0,
            lm: LmParams::default(),
        }
    }
}

/// Outcome of one coil.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RefineStatus {
    /// Refined.
    Refined,
    /// The mapping cannot determine the pose; the coil is kept as given.
    NotDetermined,
    /// LM did not converge; the coil is kept as given.
    NotConverged,
    /// The mapping has no (finite) readings of this coil; kept as given.
    NoData,
    /// Refined, but its residual stays far above the other coils' (module doc): the drawing misses
    /// something the pose cannot absorb.
    PoorFit,
}

impl RefineStatus {
    /// The word written in geometry.json's `fit` and printed.
    pub fn as_str(&self) -> &'static str {
        match self {
            RefineStatus::Refined => "refined",
            RefineStatus::NotDetermined => "not-determined",
            RefineStatus::NotConverged => "not-converged",
            RefineStatus::NoData => "no-data",
            RefineStatus::PoorFit => "poor-fit",
        }
    }
}

/// What the refinement did to one coil.
#[derive(Clone, Debug)]
pub struct CoilRefinement {
    /// Coil name.
    pub coil: String,
    /// Outcome.
    pub status: RefineStatus,
    /// Why, when not refined.
    pub message: Option<String>,
    /// The correction: the refined coil is the given one posed by it.
    pub pose: Pose,
    /// Displacement of the coil's anchor (m).
    pub shift: f64,
    /// Rotation angle (rad).
    pub tilt: f64,
    /// Relative change of the effective moment (turns × area).
    pub moment_change: f64,
    /// nRMSE of the coil's mapping column with the given geometry.
    pub nrmse_before: f64,
    /// nRMSE after the refinement (= before when not refined).
    pub nrmse_after: f64,
    /// RMS of the coil's mapping column (T/A).
    pub rms: f64,
    /// The coil's relative model error ε_c as refined (module doc).
    pub model_error: f64,
    /// One-sigma uncertainty of the shift (m, RMS over axes), tilt (rad, RMS over the fitted axes)
    /// and relative moment; NaN when not refined.
    pub sd: [f64; 3],
    /// Condition number of the equilibrated start Jacobian.
    pub condition: f64,
    /// Readings used.
    pub readings: usize,
}

/// One coil's problem (module doc).
struct CoilProblem<'a> {
    coil: &'a Coil,
    /// Rotation-vector directions, 3 × n_rot.
    rot_basis: Vec<Vec3>,
    fit_moment: bool,
    readings: Vec<(Vec3, Vec3, f64)>,
    norm: f64,
    p: DVector<f64>,
    posed: Coil,
}

impl<'a> CoilProblem<'a> {
    fn new(coil: &'a Coil, readings: Vec<(Vec3, Vec3, f64)>, fit_moment: bool) -> Self {
        let rot_basis = match coil.axis() {
            Some(n) => {
                let a = if n.x.abs() < 0.9 {
                    Vec3::x()
                } else {
                    Vec3::y()
                };
                let u = a.cross(&n).normalize();
                vec![u, n.cross(&u)]
            }
            None => vec![Vec3::x(), Vec3::y(), Vec3::z()],
        };
        let np = 3 + rot_basis.len() + usize::from(fit_moment);
        let norm = (readings.iter().map(|r| r.2 * r.2).sum::<f64>() / readings.len() as f64)
            .sqrt()
            .max(f64::MIN_POSITIVE);
        CoilProblem {
            coil,
            rot_basis,
            fit_moment,
            readings,
            norm,
            p: DVector::zeros(np),
            posed: coil.clone(),
        }
    }

    fn pose(&self) -> Pose {
        let p = &self.p;
        let rotation = self
            .rot_basis
            .iter()
            .enumerate()
            .map(|(i, d)| d * p[3 + i])
            .sum();
        Pose {
            translation: Vec3::new(p[0], p[1], p[2]) * LENGTH,
            rotation,
            scale: if self.fit_moment {
                1.0 + p[p.len() - 1]
            } else {
                1.0
            },
        }
    }

    fn names(&self) -> Vec<String> {
        let mut v: Vec<String> = ["x", "y", "z"]
            .iter()
            .map(|a| format!("centre {a}"))
            .collect();
        v.extend((0..self.rot_basis.len()).map(|i| format!("tilt {}", i + 1)));
        if self.fit_moment {
            v.push("moment".into());
        }
        v
    }

    fn nrmse(&self) -> f64 {
        let (mut num, mut den) = (0.0, 0.0);
        for (r, n, m) in &self.readings {
            num += (m - n.dot(&self.posed.field_and_jacobian(r).0)).powi(2);
            den += m * m;
        }
        (num / den).sqrt()
    }
}

impl LeastSquaresProblem<f64, Dyn, Dyn> for CoilProblem<'_> {
    type ResidualStorage = Owned<f64, Dyn>;
    type JacobianStorage = Owned<f64, Dyn, Dyn>;
    type ParameterStorage = Owned<f64, Dyn>;

    fn set_params(&mut self, p: &DVector<f64>) {
        self.p.copy_from(p);
        self.posed = self.coil.posed(&self.pose());
    }

    fn params(&self) -> DVector<f64> {
        self.p.clone()
    }

    fn residuals(&self) -> Option<DVector<f64>> {
        let r = DVector::from_iterator(
            self.readings.len(),
            self.readings
                .iter()
                .map(|(r, n, m)| (m - n.dot(&self.posed.field_and_jacobian(r).0)) / self.norm),
        );
        r.iter().all(|v| v.is_finite()).then_some(r)
    }

    fn jacobian(&self) -> Option<DMatrix<f64>> {
        let pose = self.pose();
        let np = self.p.len();
        let nrot = self.rot_basis.len();
        let mut jac = DMatrix::zeros(self.readings.len(), np);
        for (i, (r, n, _)) in self.readings.iter().enumerate() {
            let (_, cols) = self.coil.pose_jacobian(&self.posed, &pose, r);
            let w = -1.0 / self.norm;
            for k in 0..3 {
                jac[(i, k)] = w * n.dot(&cols[k]) * LENGTH;
            }
            for (a, d) in self.rot_basis.iter().enumerate() {
                let dw: Vec3 = (0..3).map(|k| cols[3 + k] * d[k]).sum();
                jac[(i, 3 + a)] = w * n.dot(&dw);
            }
            if self.fit_moment {
                jac[(i, 3 + nrot)] = w * n.dot(&cols[6]);
            }
        }
        jac.iter().all(|v| v.is_finite()).then_some(jac)
    }
}

/// Refines every coil of `model` that `mapping` has a column for (module doc); returns the refined
/// model (coils not refined are kept as given) and what was done to each coil, in model order.
///
/// # Errors
/// [`Error::Inconsistent`] when the mapping shares no coil name with the model.
pub fn refine(
    model: &GeometricModel,
    mapping: &Mapping,
    params: &RefineParams,
) -> Result<(GeometricModel, Vec<CoilRefinement>), Error> {
    use rayon::prelude::*;
    if !model.coils.iter().any(|c| mapping.coils.contains(&c.name)) {
        return Err(Error::Inconsistent(format!(
            "the mapping has no column for any coil of the geometry (its coils: {}; the geometry's: {})",
            mapping.coils.join(", "),
            model.coils().iter().map(|c| c.as_str()).collect::<Vec<_>>().join(", ")
        )));
    }
    let out: Vec<(Coil, CoilRefinement)> = model
        .coils
        .par_iter()
        .zip(model.model_errors())
        .map(|(coil, &given)| {
            let (c, mut report) = refine_coil(coil, mapping, params);
            report.model_error = given;
            (c, report)
        })
        .collect();
    let (coils, mut reports): (Vec<Coil>, Vec<CoilRefinement>) = out.into_iter().unzip();
    flag_poor_fits(&mut reports, params.max_residual_ratio);
    let errors = reports.iter().map(|r| r.model_error).collect();
    let refined = GeometricModel::new(coils, model.region)?.with_model_errors(errors)?;
    Ok((refined, reports))
}

/// Marks `poor-fit` the refined coils whose RMS residual exceeds `max_ratio` times the median over
/// the refined coils, and sets every refined coil's model error from its residual (module doc).
fn flag_poor_fits(reports: &mut [CoilRefinement], max_ratio: f64) {
    let refined = |r: &CoilRefinement| r.status == RefineStatus::Refined;
    let mut s: Vec<f64> = reports
        .iter()
        .filter(|r| refined(r))
        .map(|r| r.nrmse_after * r.rms)
        .collect();
    s.sort_by(f64::total_cmp);
    let median = (s.len() >= 3).then(|| s[s.len() / 2]);
    let tau = crate::model::POINT_ERROR_SHARE;
    for r in reports.iter_mut().filter(|r| refined(r)) {
        let ratio = median.map_or(f64::NAN, |m| r.nrmse_after * r.rms / m);
        if ratio > max_ratio {
            r.status = RefineStatus::PoorFit;
            r.message = Some(format!(
                "its residual after the fit (nRMSE {:.2e}) is {ratio:.1} x the median coil's: the drawing misses \
                 something its pose cannot absorb (an extra winding or lead, a wrong element); check the coil",
                r.nrmse_after
            ));
            r.model_error = r.nrmse_after.min(0.99);
        } else {
            r.model_error = (tau.sqrt() * r.nrmse_after).min(0.99);
        }
    }
}

fn refine_coil(coil: &Coil, mapping: &Mapping, params: &RefineParams) -> (Coil, CoilRefinement) {
    let readings: Vec<(Vec3, Vec3, f64)> = match mapping.coils.iter().position(|c| *c == coil.name)
    {
        Some(j) => mapping
            .positions
            .iter()
            .zip(&mapping.axes)
            .zip(&mapping.values)
            .map(|((r, n), v)| (*r, *n, v[j]))
            .filter(|x| x.2.is_finite())
            .collect(),
        None => Vec::new(),
    };
    let mut report = CoilRefinement {
        coil: coil.name.clone(),
        status: RefineStatus::NoData,
        message: None,
        pose: Pose::default(),
        shift: 0.0,
        tilt: 0.0,
        moment_change: 0.0,
        nrmse_before: f64::NAN,
        nrmse_after: f64::NAN,
        rms: f64::NAN,
        model_error: 0.0,
        sd: [f64::NAN; 3],
        condition: f64::NAN,
        readings: readings.len(),
    };
    if readings.iter().all(|r| r.2 == 0.0) {
        report.message = Some(if readings.is_empty() {
            "the mapping has no column (or no finite reading) for this coil".into()
        } else {
            "every reading of this coil is zero".into()
        });
        return (coil.clone(), report);
    }
    let problem = CoilProblem::new(coil, readings, params.fit_moment);
    let n = problem.readings.len();
    let np = problem.p.len();
    report.nrmse_before = problem.nrmse();
    report.rms = problem.norm;
    report.nrmse_after = report.nrmse_before;
    let keep = |mut report: CoilRefinement, status, msg: String| {
        report.status = status;
        report.message = Some(msg);
        (coil.clone(), report)
    };
    if n < 3 * np {
        return keep(
            report,
            RefineStatus::NotDetermined,
            format!(
                "{n} readings for {np} parameters; at least {} are needed",
                3 * np
            ),
        );
    }
    let Some(j0) = problem.jacobian() else {
        return keep(
            report,
            RefineStatus::NotDetermined,
            "the field is not finite at some reading (a reading on the wire?)".into(),
        );
    };
    let mut eq = j0.clone();
    for mut c in eq.column_iter_mut() {
        let s = c.norm();
        if s > 0.0 {
            c /= s;
        }
    }
    let svd = eq.svd(false, true);
    let sv = &svd.singular_values;
    let condition = sv.max() / sv.min();
    report.condition = condition;
    if condition.is_nan() || condition > params.max_condition {
        let names = problem.names();
        let worst = svd
            .v_t
            .as_ref()
            .map(|vt| {
                let k = sv.imin();
                let row = vt.row(k);
                let i = row.transpose().iamax();
                names[i].clone()
            })
            .unwrap_or_default();
        return keep(
            report,
            RefineStatus::NotDetermined,
            format!(
                "the mapping cannot determine this coil's pose (condition {condition:.1e} above {:.0e}; least determined: {worst}): \
                 map closer to the coil or from more directions",
                params.max_condition
            ),
        );
    }
    let (solver, rep) = damped::solver(params.lm.tolerance, params.lm.patience).minimize(problem);
    if !damped::converged(&rep.termination) {
        return keep(
            report,
            RefineStatus::NotConverged,
            format!(
                "Levenberg-Marquardt did not converge ({:?})",
                rep.termination
            ),
        );
    }
    let pose = solver.pose();
    report.nrmse_after = solver.nrmse();
    if let (Some(j), Some(rho)) = (solver.jacobian(), solver.residuals()) {
        if let Some(inv) = (j.transpose() * &j).try_inverse() {
            let s2 = if n > np {
                rho.norm_squared() / (n - np) as f64
            } else {
                f64::NAN
            };
            let nrot = solver.rot_basis.len();
            let var = |i: usize| inv[(i, i)] * s2;
            let t = ((var(0) + var(1) + var(2)) / 3.0).sqrt() * LENGTH;
            let a = ((3..3 + nrot).map(var).sum::<f64>() / nrot as f64).sqrt();
            let m = if params.fit_moment {
                var(3 + nrot).sqrt()
            } else {
                f64::NAN
            };
            report.sd = [t, a, m];
        }
    }
    report.status = RefineStatus::Refined;
    report.pose = pose;
    report.shift = pose.translation.norm();
    report.tilt = pose.angle();
    report.moment_change = pose.scale - 1.0;
    (solver.posed.clone(), report)
}
