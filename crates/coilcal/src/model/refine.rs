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
//! (R_p = exp[ω_p]×, rotating about c_p):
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
//! RSS / (N − K·C − 6(P − 1)) (N = M·C data, K coefficients per coil, C coils, P placements).
//!
//! ## Variable projection
//!
//! The residual is R(θ) = (I − P(θ)) W M with P = U Uᵀ the projector on the range of S (U from its
//! SVD). Kaufman's approximation of its Jacobian is ∂R/∂θ_i ≈ −(I − P) D_i, D_i = (∂S/∂θ_i) B̂ W, where
//! ∂S/∂θ_i is nonzero only in the rows of θ_i's placement: with the corrections applied as left
//! increments (t ← t + δt, R ← exp[δω]× R), d_k = R_p (x⁰_k − c_p) and J_j = ∇w_j (symmetric),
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
//! (the folds of [`super::cross_validate`]), fit the rest with and without refinement, and predict the
//! held-out readings at their *nominal* poses: the error of a model at a new placement. Both contain
//! the held-out placements' own pose errors; refinement that over-fits shows as an `after` above the
//! `before`.

use nalgebra::{DMatrix, DVector, Rotation3};

use super::{fit, fit_core, folds_of, mean, scaled_system, FitParams, FitReport, Model};
use crate::io::{fmt_num, Mapping, ModelRefinementInfo};
use crate::vsh::Basis;
use crate::{Error, Vec3};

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
    /// The gauge: the reference placement held, or `None` for mean correction zero.
    pub reference: Option<String>,
    /// Warnings for the user (prior-dominated directions, no convergence).
    pub warnings: Vec<String>,
}

impl RefineReport {
    /// The `fit.refinement` record of `model.json` for this refinement made with `params`.
    pub fn to_info(&self, params: &RefineParams) -> ModelRefinementInfo {
        ModelRefinementInfo {
            placements: self.corrections.len(),
            prior_position: params.prior_position,
            prior_angle: params.prior_angle,
            reference: self.reference.clone(),
            rms_translation: self.rms_translation,
            rms_rotation: self.rms_rotation,
            nrmse_before: self.nrmse_before.clone(),
            cv_nrmse_before: self.cv_nrmse_before,
            cv_nrmse_after: self.cv_nrmse_after,
            prior_dominated: self.prior_dominated,
        }
    }
}

/// The header and rows of the corrections table (`placements.tsv`, FORMATS.md; SI units).
pub fn correction_table(corrections: &[PoseCorrection]) -> (Vec<String>, Vec<Vec<String>>) {
    let header = [
        "placement",
        "readings",
        "cx",
        "cy",
        "cz",
        "tx",
        "ty",
        "tz",
        "wx",
        "wy",
        "wz",
        "translation",
        "angle",
        "sd_translation",
        "sd_angle",
        "residual_before",
        "residual_after",
    ]
    .map(String::from)
    .to_vec();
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
    let corrected = corrected_mapping(mapping, &report.corrections)?;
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
                "the refined models predict held-out placements (at their nominal poses) worse than the \
                 unrefined ones ({:.3} % against {:.3} %): the refinement over-fits (tighten --pose-prior or map \
                 more placements){}",
                after * 100.0,
                before * 100.0,
                if params.reference.is_some() {
                    ", or the held reference placement's own pose error moves the frame off the nominal \
                     one (the mean gauge, without --reference-placement, does not)"
                } else {
                    ""
                }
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
    let groups = placements(mapping)?;
    let mut out = mapping.clone();
    for g in &groups {
        let c = corrections
            .iter()
            .find(|c| c.placement == g.name)
            .ok_or_else(|| {
                Error::Inconsistent(format!("no correction for placement `{}`", g.name))
            })?;
        let pose = Pose {
            t: c.translation,
            r: Rotation3::new(c.rotation),
        };
        for &k in &g.readings {
            let (x, n) = pose.apply(&g.centre, &mapping.positions[k], &mapping.axes[k]);
            out.positions[k] = x;
            out.axes[k] = n;
        }
    }
    Ok(out)
}

/// One placement: its name, centre (mean nominal position) and readings.
#[derive(Clone, Debug)]
struct Group {
    name: String,
    centre: Vec3,
    readings: Vec<usize>,
}

/// The placements of a mapping, in order of first appearance.
fn placements(mapping: &Mapping) -> Result<Vec<Group>, Error> {
    let names = mapping.placements.as_ref().ok_or_else(|| {
        Error::InvalidOption(
            "placement refinement needs the mapping's `placement` column (which readings came from \
             one pose of the reference magnetometer); add it or fit without --refine-placements"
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

/// The fixed parts of the problem.
struct Problem<'a> {
    mapping: &'a Mapping,
    groups: Vec<Group>,
    basis: Basis,
    origin: Vec3,
    radius: f64,
    /// 1 / rms of each coil's readings.
    weight: Vec<f64>,
    /// Prior sd of the six parameters (t then ω).
    prior: [f64; 6],
    /// The held placement, if any.
    reference: Option<usize>,
}

/// The fit at one set of poses.
struct State {
    poses: Vec<Pose>,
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
    /// Σ_p |θ'_p|² (scaled by the prior).
    prior_term: f64,
}

impl<'a> Problem<'a> {
    fn new(mapping: &'a Mapping, params: &RefineParams, origin: Vec3) -> Result<Self, Error> {
        for (name, v) in [
            ("position", params.prior_position),
            ("angle", params.prior_angle),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(Error::InvalidOption(format!(
                    "the pose prior's {name} sd must be finite and positive (--pose-prior), got {v}"
                )));
            }
        }
        let groups = placements(mapping)?;
        let basis = Basis::new(params.lmax)?;
        let (m, nc, k, p) = (
            mapping.positions.len(),
            mapping.coils.len(),
            basis.len(),
            groups.len(),
        );
        let unknowns = nc * k + 6 * p.saturating_sub(1);
        if m * nc <= unknowns || p < 2 {
            return Err(Error::NotEnoughData(format!(
                "refining {p} placements at lmax {} needs more than {unknowns} data ({k} coefficients for \
                 each of {nc} coils and 6 pose parameters per placement, less the 6 of the gauge), but the \
                 mapping has {m} readings × {nc} coils = {}; lower --lmax, map more placements, or fit \
                 without --refine-placements",
                params.lmax,
                m * nc
            )));
        }
        let reference = match &params.reference {
            None => None,
            Some(name) => Some(groups.iter().position(|g| &g.name == name).ok_or_else(|| {
                Error::InvalidOption(format!(
                    "--reference-placement `{name}` is not a placement of the mapping (e.g. `{}`)",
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
        let weight = (0..nc)
            .map(|c| {
                let ms = mapping.values.iter().map(|v| v[c] * v[c]).sum::<f64>() / m as f64;
                if ms > 0.0 {
                    1.0 / ms.sqrt()
                } else {
                    1.0
                }
            })
            .collect();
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
        })
    }

    /// The scaled parameters θ' of a pose (t/σ_t, ω/σ_ω).
    fn scaled(&self, pose: &Pose) -> [f64; 6] {
        let w = pose.r.scaled_axis();
        let v = [pose.t.x, pose.t.y, pose.t.z, w.x, w.y, w.z];
        std::array::from_fn(|i| v[i] / self.prior[i])
    }

    fn state(&self, poses: Vec<Pose>) -> Result<State, Error> {
        let mut mapping = self.mapping.clone();
        for (g, pose) in self.groups.iter().zip(&poses) {
            for &k in &g.readings {
                let (x, n) =
                    pose.apply(&g.centre, &self.mapping.positions[k], &self.mapping.axes[k]);
                mapping.positions[k] = x;
                mapping.axes[k] = n;
            }
        }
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
        let prior_term = poses
            .iter()
            .map(|p| self.scaled(p).iter().map(|x| x * x).sum::<f64>())
            .sum();
        Ok(State {
            poses,
            mapping,
            beta: model.coefficients,
            u,
            resid,
            rss,
            prior_term,
        })
    }

    /// Per reading of a placement and per parameter (t then ω, scaled by the prior sd), the weighted
    /// derivative of the predicted reading of every coil: `[reading][param][coil]`.
    fn derivatives(&self, state: &State, g: usize) -> Vec<[Vec<f64>; 6]> {
        let group = &self.groups[g];
        let pose = &state.poses[g];
        let nb = self.basis.len();
        let (mut w, mut j) = (vec![Vec3::zeros(); nb], vec![crate::Mat3::zeros(); nb]);
        group
            .readings
            .iter()
            .map(|&k| {
                let x = state.mapping.positions[k];
                let n = state.mapping.axes[k];
                let d = pose.r * (self.mapping.positions[k] - group.centre);
                self.basis
                    .fields_and_jacobians(&(x - self.origin), &mut w, &mut j);
                // Rows a_i[j] = ∂(n·w_j)/∂θ_i for the six parameters.
                let mut a = vec![[0.0; 6]; nb];
                for b in 0..nb {
                    let at = j[b] * n;
                    let aw = n.cross(&w[b]) + d.cross(&at);
                    a[b] = [at.x, at.y, at.z, aw.x, aw.y, aw.z];
                }
                std::array::from_fn(|i| {
                    (0..self.weight.len())
                        .map(|c| {
                            let s: f64 = (0..nb).map(|b| a[b][i] * state.beta[(b, c)]).sum();
                            s * self.weight[c] * self.prior[i]
                        })
                        .collect()
                })
            })
            .collect()
    }
}

/// Estimates the corrections (no final model fit, no cross-validation).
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
    let dof = (m * nc).saturating_sub(nc * nb + 6 * (np - 1)).max(1) as f64;
    let initial = problem.state(vec![Pose::identity(); np])?;
    let nrmse_before = per_coil_nrmse(&initial, mapping, &problem.weight);
    let residual_before: Vec<f64> = groups
        .iter()
        .map(|g| group_residual(&initial, mapping, g, &problem.weight))
        .collect();
    let mut state = initial;
    let mut mu = 1e-3;
    let mut iterations = 0;
    let mut converged = false;
    let n = 6 * np;
    let mut blocks: Vec<nalgebra::Matrix6<f64>> = vec![nalgebra::Matrix6::zeros(); np];
    // Dilation arms from the placements' centroid, so that the scale constraint does not fight the
    // rigid gauge (Σ_p arm_p = 0: a common translation leaves it unchanged).
    let centroid = groups.iter().map(|g| g.centre).sum::<Vec3>() / np as f64;
    let arms: Vec<Vec3> = groups.iter().map(|g| g.centre - centroid).collect();
    while iterations < params.max_iterations {
        iterations += 1;
        let s2 = (state.rss / dof).max(f64::MIN_POSITIVE);
        // Gauss–Newton matrix and gradient (module docs).
        let rank = state.u.ncols();
        let mut f = DMatrix::<f64>::zeros(n, rank * nc);
        let mut grad = DVector::<f64>::zeros(n);
        let mut h = DMatrix::<f64>::zeros(n, n);
        for (g, group) in groups.iter().enumerate() {
            let d = problem.derivatives(&state, g);
            for i in 0..6 {
                let row = 6 * g + i;
                for (r, &k) in group.readings.iter().enumerate() {
                    for c in 0..nc {
                        let v = d[r][i][c];
                        grad[row] += v * state.resid[(k, c)];
                        for q in 0..rank {
                            f[(row, q * nc + c)] += state.u[(k, q)] * v;
                        }
                    }
                }
                for jj in 0..6 {
                    h[(row, 6 * g + jj)] = (0..group.readings.len())
                        .map(|r| (0..nc).map(|c| d[r][i][c] * d[r][jj][c]).sum::<f64>())
                        .sum();
                }
            }
        }
        h -= &f * f.transpose();
        for (g, block) in blocks.iter_mut().enumerate() {
            *block = h.fixed_view::<6, 6>(6 * g, 6 * g).into_owned() / s2;
        }
        // Normal equations with the prior (scaled parameters: precision I).
        let theta: Vec<[f64; 6]> = state.poses.iter().map(|p| problem.scaled(p)).collect();
        let mut a = &h / s2;
        let b = DVector::from_fn(n, |i, _| grad[i] / s2 - theta[i / 6][i % 6]);
        for i in 0..n {
            a[(i, i)] += 1.0;
        }
        let mut accepted = false;
        for _ in 0..12 {
            let mut lhs = a.clone();
            for i in 0..n {
                lhs[(i, i)] += mu * a[(i, i)];
            }
            let step = solve_step(&lhs, &b, &theta, &arms, problem.reference)?;
            let poses: Vec<Pose> = state
                .poses
                .iter()
                .enumerate()
                .map(|(g, p)| {
                    let s = |i: usize| step[6 * g + i] * problem.prior[i];
                    p.incremented(&Vec3::new(s(0), s(1), s(2)), &Vec3::new(s(3), s(4), s(5)))
                })
                .collect();
            let trial = problem.state(poses)?;
            let phi_old = state.rss / s2 + state.prior_term;
            let phi_new = trial.rss / s2 + trial.prior_term;
            if phi_new.is_finite() && phi_new <= phi_old {
                let small = step.amax() < 1e-3;
                let flat = phi_old - phi_new <= 1e-10 * phi_old;
                state = trial;
                mu = (mu / 3.0).max(1e-9);
                accepted = true;
                converged = small || flat;
                break;
            }
            mu *= 4.0;
        }
        if !accepted {
            // No step lowers Φ: at a minimum to working precision.
            converged = true;
        }
        if converged {
            break;
        }
    }
    // Report.
    let nrmse_after = per_coil_nrmse(&state, mapping, &problem.weight);
    let mut prior_dominated = 0;
    let mut corrections = Vec::with_capacity(np);
    for (g, group) in groups.iter().enumerate() {
        let held = problem.reference == Some(g);
        let (sd_t, sd_w) = if held {
            (0.0, 0.0)
        } else {
            let eig = blocks[g].symmetric_eigen();
            prior_dominated += eig.eigenvalues.iter().filter(|&&e| e < 1.0).count();
            let post = (blocks[g] + nalgebra::Matrix6::identity())
                .try_inverse()
                .unwrap_or_else(nalgebra::Matrix6::identity);
            let sd = |range: std::ops::Range<usize>, s: f64| {
                (range.map(|i| post[(i, i)]).sum::<f64>() / 3.0).sqrt() * s
            };
            (sd(0..3, problem.prior[0]), sd(3..6, problem.prior[3]))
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
            residual_after: group_residual(&state, mapping, group, &problem.weight),
        });
    }
    let rms = |f: &dyn Fn(&PoseCorrection) -> f64| {
        (corrections.iter().map(|c| f(c).powi(2)).sum::<f64>() / np as f64).sqrt()
    };
    let rms_translation = rms(&|c| c.translation.norm());
    let rms_rotation = rms(&|c| c.rotation.norm());
    let mut warnings = Vec::new();
    if prior_dominated > 0 {
        warnings.push(format!(
            "{prior_dominated} of {} pose directions are determined more by the prior (--pose-prior) than by \
             the readings: those corrections are not identifiable from this mapping (too few readings or \
             coils per placement, or readings that do not see the motion)",
            6 * (np - usize::from(problem.reference.is_some()))
        ));
    }
    if !converged {
        warnings.push(format!(
            "the placement refinement did not converge in {iterations} iterations; the corrections are \
             the last accepted step's"
        ));
    }
    Ok(RefineReport {
        corrections,
        nrmse_before,
        nrmse_after,
        cv_nrmse_before: None,
        cv_nrmse_after: None,
        iterations,
        converged,
        prior_dominated,
        rms_translation,
        rms_rotation,
        reference: params.reference.clone(),
        warnings,
    })
}

/// Solves the damped normal equations `lhs δ = b` under the gauge (module docs) by Lagrange
/// multipliers: the reference placement's six parameters held (δ = 0), or Σ_p δt'_p = −Σ_p t'_p and
/// Σ_p δω'_p = −Σ_p ω'_p; and in both, no net dilation, Σ_p (c_p − c̄)·(t'_p + δt'_p) = 0.
/// `arms[p]` is c_p − c̄, from the centroid of the placement centres.
fn solve_step(
    lhs: &DMatrix<f64>,
    b: &DVector<f64>,
    theta: &[[f64; 6]],
    arms: &[Vec3],
    reference: Option<usize>,
) -> Result<DVector<f64>, Error> {
    let n = lhs.nrows();
    let np = n / 6;
    let q = 7;
    let mut kkt = DMatrix::<f64>::zeros(n + q, n + q);
    kkt.view_mut((0, 0), (n, n)).copy_from(lhs);
    let mut rhs = DVector::<f64>::zeros(n + q);
    rhs.rows_mut(0, n).copy_from(b);
    let mut set = |row: usize, col: usize, v: f64| {
        kkt[(n + row, col)] = v;
        kkt[(col, n + row)] = v;
    };
    for a in 0..6 {
        match reference {
            Some(r) => {
                set(a, 6 * r + a, 1.0);
                rhs[n + a] = -theta[r][a];
            }
            None => {
                for p in 0..np {
                    set(a, 6 * p + a, 1.0);
                }
                rhs[n + a] = -theta.iter().map(|t| t[a]).sum::<f64>();
            }
        }
    }
    let scale = arms
        .iter()
        .map(|a| a.norm_squared())
        .sum::<f64>()
        .sqrt()
        .max(1e-30);
    let mut dilation = 0.0;
    for (p, arm) in arms.iter().enumerate() {
        for a in 0..3 {
            set(6, 6 * p + a, arm[a] / scale);
            dilation += arm[a] / scale * theta[p][a];
        }
    }
    rhs[n + 6] = -dilation;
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

/// Pooled held-out nRMSE without and with refinement (module docs), over the placement folds.
fn cross_validate_refinement(
    mapping: &Mapping,
    params: &RefineParams,
    origin: Vec3,
) -> Result<(f64, f64), Error> {
    let (folds, _) = folds_of(mapping, params.folds)?;
    let m = mapping.positions.len();
    let lmax = params.lmax;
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
        let (plain, _, _) = fit_core(&sub, &fit_params)?;
        let mut sub_params = params.clone();
        sub_params.folds = 0;
        if let Some(r) = &params.reference {
            // A held-out reference cannot be held: fall back to the mean gauge in that fold.
            if !sub.placements.as_ref().is_some_and(|p| p.contains(r)) {
                sub_params.reference = None;
            }
        }
        let report = refine_poses(&sub, &sub_params, origin)?;
        let corrected = corrected_mapping(&sub, &report.corrections)?;
        let (refined, _, _) = fit_core(&corrected, &fit_params)?;
        let (eb, d) = super::squared_errors(&plain, mapping, held);
        let (ea, _) = super::squared_errors(&refined, mapping, held);
        before += eb.iter().sum::<f64>();
        after += ea.iter().sum::<f64>();
        data += d.iter().sum::<f64>();
    }
    Ok(((before / data).sqrt(), (after / data).sqrt()))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A small mapping: `np` placements of a triaxial probe (three readings 2 cm apart along its axis)
    /// in a 3 cm ball, of six coils with fields of degrees 1–3.
    fn toy(np: usize) -> (Mapping, DMatrix<f64>) {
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
        for p in 0..np {
            let c = Vec3::from_fn(|_, _| rng.random_range(-0.03..0.03));
            let r = Rotation3::new(Vec3::from_fn(|_, _| rng.random_range(-3.0..3.0)));
            for e in 0..3 {
                let x = c + r * (Vec3::z() * (0.02 * (e as f64 - 1.0)));
                let n = r * Vec3::ith(e, 1.0);
                let mut row = vec![0.0; basis.len()];
                basis.projections(&x, &n, &mut row);
                mapping.positions.push(x);
                mapping.axes.push(n);
                mapping.placements.as_mut().unwrap().push(format!("p{p}"));
                mapping.values.push(
                    (0..6)
                        .map(|k| (0..row.len()).map(|j| row[j] * beta[(j, k)]).sum())
                        .collect(),
                );
            }
        }
        (mapping, beta)
    }

    /// The analytic derivatives of the predicted readings match central differences of the pose.
    #[test]
    fn pose_derivatives_match_finite_differences() {
        let (mapping, _) = toy(30);
        let params = RefineParams {
            lmax: 3,
            origin: Some(Vec3::zeros()),
            ..Default::default()
        };
        let problem = Problem::new(&mapping, &params, Vec3::zeros()).unwrap();
        // A non-trivial current pose for every placement.
        let poses: Vec<Pose> = (0..problem.groups.len())
            .map(|g| Pose {
                t: Vec3::new(1e-3, -2e-3, 0.5e-3) * (g as f64 * 0.1 + 1.0),
                r: Rotation3::new(Vec3::new(0.01, -0.02, 0.015)),
            })
            .collect();
        let state = problem.state(poses.clone()).unwrap();
        let g = 3;
        let analytic = problem.derivatives(&state, g);
        let beta = &state.beta;
        let predict = |pose: &Pose| -> Vec<Vec<f64>> {
            let group = &problem.groups[g];
            group
                .readings
                .iter()
                .map(|&k| {
                    let (x, n) = pose.apply(&group.centre, &mapping.positions[k], &mapping.axes[k]);
                    let mut row = vec![0.0; problem.basis.len()];
                    problem.basis.projections(&x, &n, &mut row);
                    (0..6)
                        .map(|c| {
                            (0..row.len()).map(|j| row[j] * beta[(j, c)]).sum::<f64>()
                                * problem.weight[c]
                        })
                        .collect()
                })
                .collect()
        };
        for i in 0..6 {
            let h = 1e-4;
            let mut dv = [0.0; 6];
            dv[i] = h * problem.prior[i];
            let step = |s: f64| {
                poses[g].incremented(
                    &(Vec3::new(dv[0], dv[1], dv[2]) * s),
                    &(Vec3::new(dv[3], dv[4], dv[5]) * s),
                )
            };
            let (plus, minus) = (predict(&step(1.0)), predict(&step(-1.0)));
            for r in 0..3 {
                for c in 0..6 {
                    let fd = (plus[r][c] - minus[r][c]) / (2.0 * h);
                    let an = analytic[r][i][c];
                    assert!(
                        (fd - an).abs() <= 1e-6 * an.abs().max(1e-3),
                        "param {i}, reading {r}, coil {c}: analytic {an}, finite difference {fd}"
                    );
                }
            }
        }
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
