//! Coil field models: least-squares VSH fits to a reference-magnetometer mapping (Eq. 4).
//!
//! ## The fit
//!
//! A reading k of the mapping is the field component along the unit axis n_k at r_k, per ampere in each
//! coil. With the basis w_j of [`crate::vsh`] about the origin o, coil c's model is
//!
//! m_kc ≈ Σ_j S_kj β_jc,   S_kj = n_k · w_j(r_k − o),   β_c = S⁺ m_c   (Eq. 4).
//!
//! S is never formed in metres: w_j is homogeneous of degree l_j − 1, so with the reference radius
//! R = max_k |r_k − o| the columns S_kj / R^{l_j−1} = n_k · w_j((r_k − o)/R) are all O(1); each is then
//! divided by its norm (equilibration) and the system solved by SVD, never by normal equations. The
//! reported condition number is that of the scaled, equilibrated S: the one that limits the fit.
//!
//! ## Reported quality
//!
//! - nRMSE_c = ‖m_c − Sβ_c‖ / ‖m_c‖ (RMS error over RMS data).
//! - Energy per degree: the field energy of each degree inside the ball of radius R, as a share of the
//!   coil's total. The regular VSH are orthogonal over any ball about the origin with
//!   ∫|w_lm|² dV = μ0 R^{2l+1} ([`crate::vsh`]), so degree l holds R^{2l+1} Σ_m β_lm², and no
//!   cross terms.
//!
//! ## Choosing lmax
//!
//! [`cross_validate`] holds out whole placements (a rigid reference sensor's readings together, so a
//! placement error cannot be fitted away), k-fold, and reports the pooled held-out nRMSE per lmax.

pub mod refine;

use nalgebra::{DMatrix, DVector};
use rand::seq::SliceRandom;
use rand::SeedableRng;

use crate::types::Mapping;
use crate::types::{ModelErrorInfo, ModelFile, ModelFitInfo, MODEL_BASIS, MODEL_FORMAT};
use crate::vsh::{self, Basis};
use crate::{Error, Mat3, Vec3};

/// VSH models of a set of coils: coil c makes B(r) = Σ_k coefficients[(k, c)] w_k(r − origin) per ampere.
#[derive(Clone, Debug)]
pub struct Model {
    /// Expansion origin in the mapping frame (m).
    pub origin: Vec3,
    /// Coil names, in the order of the coefficient columns.
    pub coils: Vec<String>,
    /// Coefficients per ampere, `n_coeffs(lmax) × coils` (bfieldtools energy basis, R = 1 m).
    pub coefficients: DMatrix<f64>,
    /// Reference radius R of the mapping (m): the largest distance of a reading from the origin.
    pub reference_radius: f64,
    /// What the mapping says about the models' own errors, when known.
    pub error: Option<ModelError>,
    basis: Basis,
}

/// The point share τ of [`ModelError`] for a model with no held-out error to split: the geometric
/// models refined by `fit-geometry` ([`crate::geometry::refine`]; one coil's pose fit has no
/// placements held out), the model's own error at a point taken as this share of the residual's mean
/// square. A constant tuned on coilcal's own simulated labs; VSH models fitted by [`fit`] do not use
/// it (their τ is read off the mapping, [`ModelError`]).
pub const POINT_ERROR_SHARE: f64 = 0.1;

/// The models' own errors, as their mapping shows them: the model-error term of a calibration's
/// covariance ([`crate::calibrate::fit`]).
///
/// The model error of coil c at r, δB_c(r) = B_c(r) − B̂_c(r), is taken as a zero-mean random field
/// with, at any one point,
///
/// E[δB_c(r) δB_c'(r)ᵀ] = C_cc' (τ I₃ + W(r) G W(r)ᵀ),
///
/// W(r) the 3 × K matrix of basis fields at r. The second term is the error of the fitted
/// coefficients, Cov(β_c, β_c') = C_cc' G with G = (SᵀS)⁻¹: largest where the mapping is sparse (its
/// edge), and smooth in r, so that much of it moves the fitted position and gain rather than showing
/// in the residual. The first is the model's error at a point beyond that (its truncation at lmax,
/// and what the coefficients alias of it).
///
/// C is the covariance of the per-reading residuals between coils, RᵀR / (M − K) for the residual
/// matrix R (readings × coils) of the fit to all M readings, rescaled per coil (its correlations
/// kept: coils share the reference sensor's placement errors, so their residuals correlate, and so
/// do the errors of excitations that combine them). Its diagonal and τ come from the split of the
/// held-out error into the readings' own error and the model's ([`fit`]): with readings whose own
/// errors (noise, placement error) are independent, of variance σ²_c, the in-sample residual gives
/// σ̂²_c = RSS_c / (M − K), and a reading k held out by placement (10-fold cross-validation) has a
/// prediction error of variance σ²_c (1 + h_k), h_k = s_k G_f s_kᵀ its leverage under its fold's
/// fit (G_f that fit's (SᵀS)⁻¹). What the held-out readings show beyond that is the model's own
/// error at a point, ε²_c = max(0, e_c − σ̂²_c (1 + h̄)), e_c the held-out mean square and h̄ the
/// mean of h_k. The diagonal is σ̂²_c + ε²_c, and τ = Σ_c ε²_c / Σ_c C_cc (one share for all
/// coils): about 0 where the readings' errors explain the held-out error, larger where a truncation
/// that the fit absorbs in-sample shows held out. A mapping too small to cross-validate gives τ = 0
/// and C the in-sample covariance. No constant is tuned: on simulated labs that nothing was tuned
/// on (`examples/independent_labs`: random coil sets, probes and arrays, placement errors 0.3–1 mm)
/// the stated error is 0.96–1.03 times the models' actual error at the sensors, and the
/// calibrations' position and angle errors are 0.89–1.06 times their sd (0.78–1.15 with the
/// models placement-refined; noise known or not).
///
/// The error of the coil currents (a DAC's quantization, drift between sessions) is not the models'
/// and is not in C: a calibration whose residual it dominates is `poor-fit` unless the calibration
/// states it ([`crate::calibrate::scales`]). Geometric models refined by `fit-geometry` take τ =
/// [`POINT_ERROR_SHARE`] instead.
#[derive(Clone, Debug, PartialEq)]
pub struct ModelError {
    /// C, coils × coils ((T/A)² per field component).
    pub covariance: DMatrix<f64>,
    /// G = (SᵀS)⁻¹ in coefficient units, K × K (K = lmax (lmax + 2)).
    pub gram_inverse: DMatrix<f64>,
    /// Per coil, the nRMSE of readings held out by placement (cross-validated), when it could be
    /// computed.
    pub cv_nrmse: Vec<f64>,
    /// τ, the model's share of C at a point (read off the mapping's held-out split by [`fit`];
    /// [`POINT_ERROR_SHARE`] for a geometric model refined by `fit-geometry`).
    pub point_share: f64,
}

impl ModelError {
    /// The 3 × 3 spatial factor τ I₃ + W G Wᵀ at a point whose basis fields are `w` (T per coefficient).
    pub fn spatial_factor(&self, w: &[Vec3]) -> Mat3 {
        let k = w.len();
        let wm = nalgebra::Matrix3xX::from_fn(k, |i, j| w[j][i]);
        let mut f = &wm * &self.gram_inverse * wm.transpose();
        f += Mat3::identity() * self.point_share;
        f
    }
}

/// Options of [`fit`].
#[derive(Clone, Debug, Default)]
pub struct FitParams {
    /// Highest VSH degree (paper: 5).
    pub lmax: usize,
    /// Expansion origin; the mean of the reading positions when `None`.
    pub origin: Option<Vec3>,
}

/// How well a model fits its mapping.
#[derive(Clone, Debug)]
pub struct FitReport {
    /// Per coil: ‖m − Sβ‖ / ‖m‖.
    pub nrmse: Vec<f64>,
    /// Per coil, per degree l = 1..lmax: share of the field energy in the reference ball.
    pub energy_share: Vec<Vec<f64>>,
    /// Condition number of the scaled, equilibrated mapping matrix S.
    pub condition: f64,
    /// Number of readings.
    pub points: usize,
    /// Per coil, the cross-validated nRMSE (readings held out by placement), when it could be
    /// computed: the error to expect away from the mapped points. Far above `nrmse`, the model
    /// follows its readings rather than the field.
    pub cv_nrmse: Option<Vec<f64>>,
}

impl Model {
    /// A model from coefficients (`n_coeffs(lmax) × coils`, per ampere).
    pub fn new(
        origin: Vec3,
        coils: Vec<String>,
        coefficients: DMatrix<f64>,
        reference_radius: f64,
    ) -> Result<Self, Error> {
        let lmax = lmax_of(coefficients.nrows()).ok_or_else(|| {
            Error::Inconsistent(format!(
                "{} coefficient rows is not lmax·(lmax+2) for any lmax",
                coefficients.nrows()
            ))
        })?;
        if coefficients.ncols() != coils.len() {
            return Err(Error::Inconsistent(format!(
                "{} coefficient columns for {} coils",
                coefficients.ncols(),
                coils.len()
            )));
        }
        Ok(Model {
            origin,
            coils,
            coefficients,
            reference_radius,
            error: None,
            basis: Basis::new(lmax)?,
        })
    }

    /// Highest degree.
    pub fn lmax(&self) -> usize {
        self.basis.lmax()
    }

    /// The basis the coefficients refer to.
    pub fn basis(&self) -> &Basis {
        &self.basis
    }

    /// Coefficients of the field made by `currents` (A, one per coil): Σ_c i_c β_c.
    pub fn coefficients_for(&self, currents: &[f64]) -> DVector<f64> {
        &self.coefficients * DVector::from_column_slice(currents)
    }

    /// The field (T) of coefficient vector `beta` at `r` (mapping frame).
    pub fn field(&self, beta: &[f64], r: &Vec3) -> Vec3 {
        let mut w = vec![Vec3::zeros(); self.basis.len()];
        self.basis.fields(&(r - self.origin), &mut w);
        w.iter().zip(beta).map(|(w, b)| w * *b).sum()
    }

    /// The field and its Jacobian ∂B_i/∂x_j (T/m) of coefficient vector `beta` at `r`.
    pub fn field_and_jacobian(&self, beta: &[f64], r: &Vec3) -> (Vec3, Mat3) {
        let n = self.basis.len();
        let (mut w, mut j) = (vec![Vec3::zeros(); n], vec![Mat3::zeros(); n]);
        self.basis
            .fields_and_jacobians(&(r - self.origin), &mut w, &mut j);
        let b = w.iter().zip(beta).map(|(w, c)| w * *c).sum();
        let jac = j.iter().zip(beta).map(|(j, c)| j * *c).sum();
        (b, jac)
    }

    /// Share of the field energy per degree (l = 1..lmax) in the reference ball, for coefficients `beta`.
    pub fn energy_share(&self, beta: &[f64]) -> Vec<f64> {
        energy_per_degree(beta, self.lmax(), self.reference_radius, true)
    }

    /// The model as the `model.json` record.
    pub fn to_file(&self, report: &FitReport) -> ModelFile {
        ModelFile {
            format: MODEL_FORMAT.to_string(),
            basis: MODEL_BASIS.to_string(),
            origin: [self.origin.x, self.origin.y, self.origin.z],
            lmax: self.lmax(),
            coils: self.coils.clone(),
            coefficients: self
                .coefficients
                .row_iter()
                .map(|row| row.iter().copied().collect())
                .collect(),
            fit: ModelFitInfo {
                nrmse: report.nrmse.clone(),
                points: report.points,
                reference_radius: Some(self.reference_radius),
                condition: Some(report.condition),
                error: self.error.as_ref().map(|e| ModelErrorInfo {
                    covariance: rows_of(&e.covariance),
                    gram_inverse: rows_of(&e.gram_inverse),
                    cv_nrmse: e.cv_nrmse.clone(),
                    point_share: e.point_share,
                }),
                refinement: None,
            },
        }
    }

    /// The model of a `model.json` record (already validated by [`crate::io::read_model`]).
    pub fn from_file(file: &ModelFile) -> Result<Self, Error> {
        let rows = file.coefficients.len();
        let cols = file.coils.len();
        let coefficients = DMatrix::from_fn(rows, cols, |k, c| file.coefficients[k][c]);
        // Older files without a radius: use 0.1 m, a head-sized volume; only energy shares use it.
        let radius = file.fit.reference_radius.unwrap_or(0.1);
        let o = file.origin;
        let mut model = Model::new(
            Vec3::new(o[0], o[1], o[2]),
            file.coils.clone(),
            coefficients,
            radius,
        )?;
        model.error = file.fit.error.as_ref().map(|e| {
            let matrix = |m: &Vec<Vec<f64>>| DMatrix::from_fn(m.len(), m.len(), |i, j| m[i][j]);
            ModelError {
                covariance: matrix(&e.covariance),
                gram_inverse: matrix(&e.gram_inverse),
                cv_nrmse: e.cv_nrmse.clone(),
                point_share: e.point_share,
            }
        });
        Ok(model)
    }
}

/// The rows of a matrix, as model.json writes them.
fn rows_of(m: &DMatrix<f64>) -> Vec<Vec<f64>> {
    m.row_iter().map(|r| r.iter().copied().collect()).collect()
}

/// lmax with lmax (lmax + 2) = n, if any.
fn lmax_of(n: usize) -> Option<usize> {
    (1..=60).find(|&l| vsh::n_coeffs(l) == n)
}

/// Energy per degree in the ball of radius `radius`: R^{2l+1} Σ_m β_lm² (shares of the total if `share`).
pub fn energy_per_degree(beta: &[f64], lmax: usize, radius: f64, share: bool) -> Vec<f64> {
    let mut e = vec![0.0; lmax];
    let mut weight = radius.powi(3);
    for l in 1..=lmax {
        let degree =
            beta.get(vsh::index(l, -(l as i32))..(vsh::index(l, l as i32) + 1).min(beta.len()));
        e[l - 1] = weight * degree.map_or(0.0, |d| d.iter().map(|b| b * b).sum());
        weight *= radius * radius;
    }
    if share {
        let total: f64 = e.iter().sum();
        if total > 0.0 {
            e.iter_mut().for_each(|x| *x /= total);
        }
    }
    e
}

/// The scaled, equilibrated mapping matrix for readings `rows` and the per-column factors that turn
/// its solution back into coefficients: β_j = x_j · factor_j.
fn scaled_system(
    mapping: &Mapping,
    rows: &[usize],
    basis: &Basis,
    origin: &Vec3,
    radius: f64,
) -> (DMatrix<f64>, Vec<f64>) {
    let n = basis.len();
    let mut s = DMatrix::zeros(rows.len(), n);
    let mut row = vec![0.0; n];
    for (i, &k) in rows.iter().enumerate() {
        basis.projections(
            &((mapping.positions[k] - origin) / radius),
            &mapping.axes[k],
            &mut row,
        );
        for j in 0..n {
            s[(i, j)] = row[j];
        }
    }
    let factor = (0..n)
        .map(|j| {
            let norm = s.column(j).norm();
            let norm = if norm > 0.0 { norm } else { 1.0 };
            s.column_mut(j).scale_mut(1.0 / norm);
            let (l, _) = vsh::degree_order(j);
            1.0 / norm / radius.powi(l as i32 - 1)
        })
        .collect();
    (s, factor)
}

/// Least-squares solution of the scaled system for every coil: the coefficients (n × coils), the
/// singular values, and G = (SᵀS)⁻¹ in coefficient units (β_j = x_j · factor_j, so G = D V Σ⁻² Vᵀ D).
fn solve(s: DMatrix<f64>, factor: &[f64], rhs: &DMatrix<f64>) -> Result<Solution, Error> {
    let svd = s.svd(true, true);
    let sv = svd.singular_values.clone();
    let max = sv.max();
    let x = svd
        .solve(rhs, max * 1e-13)
        .map_err(|e| Error::Numerical(format!("SVD solve of the mapping matrix failed: {e}")))?;
    let mut beta = x;
    for (j, f) in factor.iter().enumerate() {
        beta.row_mut(j).scale_mut(*f);
    }
    let v_t = svd
        .v_t
        .ok_or_else(|| Error::Numerical("SVD of the mapping matrix gave no V".into()))?;
    let n = factor.len();
    // Rows of Σ⁻¹ Vᵀ D, then G = (Σ⁻¹ Vᵀ D)ᵀ (Σ⁻¹ Vᵀ D); singular values below the solve's cut-off
    // contribute nothing, as in the solve.
    let scaled = DMatrix::from_fn(v_t.nrows(), n, |i, j| {
        if sv[i] > max * 1e-13 {
            v_t[(i, j)] * factor[j] / sv[i]
        } else {
            0.0
        }
    });
    let gram_inverse = scaled.transpose() * scaled;
    Ok(Solution {
        beta,
        singular_values: sv,
        gram_inverse,
    })
}

/// What [`solve`] gives.
struct Solution {
    /// Coefficients, n × coils.
    beta: DMatrix<f64>,
    /// Singular values of the scaled, equilibrated S.
    singular_values: DVector<f64>,
    /// G = (SᵀS)⁻¹ in coefficient units.
    gram_inverse: DMatrix<f64>,
}

fn rhs_for(mapping: &Mapping, rows: &[usize]) -> DMatrix<f64> {
    DMatrix::from_fn(rows.len(), mapping.coils.len(), |i, c| {
        mapping.values[rows[i]][c]
    })
}

/// Fits every coil of `mapping` (Eq. 4), and estimates the models' own errors ([`ModelError`]) from
/// the residuals and a 10-fold cross-validation over placements: C and the point share τ from the
/// split of the held-out error into the readings' own error and the model's (what `fit-model`
/// writes).
pub fn fit(mapping: &Mapping, params: &FitParams) -> Result<(Model, FitReport), Error> {
    let (mut model, mut report, gram_inverse) = fit_core(mapping, params)?;
    let m = mapping.positions.len();
    let k = model.basis.len();
    let nc = mapping.coils.len();
    let all: Vec<usize> = (0..m).collect();
    let r = residual_matrix(&model, mapping, &all);
    // In-sample residual covariance between coils, with the degrees of freedom the fit used.
    let dof = m.saturating_sub(k).max(1) as f64;
    let mut c = r.transpose() * &r / dof;
    let held = held_out_errors(mapping, params.lmax, model.origin, 10);
    let cv_nrmse = held.as_ref().map(|h| {
        h.err
            .iter()
            .zip(&h.data)
            .map(|(e, d)| (e / d).sqrt())
            .collect::<Vec<f64>>()
    });
    // Without a held-out error (too few placements to cross-validate) the in-sample residual is
    // all the mapping tells: the readings' own error, no point share.
    let point_share = held.as_ref().map_or(0.0, |h| split_held_out(&mut c, h, m));
    report.cv_nrmse = cv_nrmse.clone();
    model.error = Some(ModelError {
        covariance: c,
        gram_inverse,
        cv_nrmse: cv_nrmse.unwrap_or_else(|| vec![f64::NAN; nc]),
        point_share,
    });
    Ok((model, report))
}

/// The split of the held-out error into the readings' own error and the model's error at a point
/// ([`ModelError`]): with `c` the in-sample covariance RᵀR/(M − K) (the readings' own error, σ²_c
/// on its diagonal), coil c's point error is the held-out mean square beyond what errors of that size,
/// independent between readings, would give, ε²_c = max(0, e_c − σ²_c (1 + h̄)), e_c the held-out
/// mean square and h̄ the held-out readings' mean leverage under the folds' fits. Rescales `c` (its
/// correlations kept) so that its diagonal is σ²_c + ε²_c and returns τ = Σ_c ε²_c / Σ_c (σ²_c + ε²_c).
fn split_held_out(c: &mut DMatrix<f64>, held: &HeldOut, m: usize) -> f64 {
    let nc = c.nrows();
    let lift = 1.0 + held.leverage / m as f64;
    let mut point = vec![0.0; nc];
    for (i, p) in point.iter_mut().enumerate() {
        let held_ms = held.err[i] / m as f64;
        if held_ms.is_finite() {
            *p = (held_ms - c[(i, i)] * lift).max(0.0);
        }
    }
    let target: Vec<f64> = (0..nc).map(|i| c[(i, i)] + point[i]).collect();
    rescale_to_diagonal(c, &target);
    let total: f64 = (0..nc).map(|i| c[(i, i)]).sum();
    if total > 0.0 {
        (point.iter().sum::<f64>() / total).clamp(0.0, 1.0)
    } else {
        0.0
    }
}

/// Rescales `c` so that its diagonal is `target`: row and column i by √(target_i / c_ii), so that
/// its correlations are kept. A coil fitted exactly in-sample (c_ii = 0, no residual to correlate)
/// gets `target_i` alone.
fn rescale_to_diagonal(c: &mut DMatrix<f64>, target: &[f64]) {
    let nc = c.nrows();
    let scale: Vec<f64> = (0..nc)
        .map(|i| {
            if c[(i, i)] > 0.0 {
                (target[i] / c[(i, i)]).sqrt()
            } else {
                1.0
            }
        })
        .collect();
    for i in 0..nc {
        for j in 0..nc {
            c[(i, j)] *= scale[i] * scale[j];
        }
    }
    for (i, t) in target.iter().enumerate() {
        if c[(i, i)] <= 0.0 {
            c[(i, i)] = *t;
        }
    }
}

/// The fit of Eq. 4 alone (no error estimate): the model, its report, and G = (SᵀS)⁻¹.
fn fit_core(
    mapping: &Mapping,
    params: &FitParams,
) -> Result<(Model, FitReport, DMatrix<f64>), Error> {
    let basis = Basis::new(params.lmax)?;
    let m = mapping.positions.len();
    if basis.len() > m {
        return Err(Error::NotEnoughData(format!(
            "lmax {} needs {} coefficients per coil but the mapping has only {m} readings; \
             use a lower lmax (at most {}) or map more points",
            params.lmax,
            basis.len(),
            (1..=params.lmax)
                .rev()
                .find(|&l| vsh::n_coeffs(l) <= m)
                .unwrap_or(0)
        )));
    }
    let origin = params.origin.unwrap_or_else(|| mean(&mapping.positions));
    let radius = mapping
        .positions
        .iter()
        .map(|p| (p - origin).norm())
        .fold(0.0, f64::max);
    if radius <= 0.0 {
        return Err(Error::NotEnoughData(
            "all mapping readings are at the origin".into(),
        ));
    }
    let rows: Vec<usize> = (0..m).collect();
    let (s, factor) = scaled_system(mapping, &rows, &basis, &origin, radius);
    let Solution {
        beta,
        singular_values: sv,
        gram_inverse,
    } = solve(s, &factor, &rhs_for(mapping, &rows))?;
    let condition = sv.max() / sv.min();
    if !condition.is_finite() || condition > 1e12 {
        return Err(Error::NotEnoughData(format!(
            "the mapping cannot determine {} VSH coefficients (condition number {condition:.3e}): \
             the readings do not cover enough directions and positions; lower lmax or map more points",
            basis.len()
        )));
    }
    let model = Model::new(origin, mapping.coils.clone(), beta, radius)?;
    let nrmse = residuals(&model, mapping, &rows);
    let energy_share = (0..mapping.coils.len())
        .map(|c| model.energy_share(model.coefficients.column(c).as_slice()))
        .collect();
    Ok((
        model,
        FitReport {
            nrmse,
            energy_share,
            condition,
            points: m,
            cv_nrmse: None,
        },
        gram_inverse,
    ))
}

/// Per coil ‖m − Sβ‖/‖m‖ over the readings `rows`.
fn residuals(model: &Model, mapping: &Mapping, rows: &[usize]) -> Vec<f64> {
    let (err, data) = squared_errors(model, mapping, rows);
    err.iter().zip(&data).map(|(e, d)| (e / d).sqrt()).collect()
}

/// The residuals m_kc − (Sβ)_kc of the readings `rows` (rows × coils).
fn residual_matrix(model: &Model, mapping: &Mapping, rows: &[usize]) -> DMatrix<f64> {
    let n = model.basis.len();
    let nc = mapping.coils.len();
    let mut out = DMatrix::zeros(rows.len(), nc);
    let mut row = vec![0.0; n];
    for (i, &k) in rows.iter().enumerate() {
        model.basis.projections(
            &(mapping.positions[k] - model.origin),
            &mapping.axes[k],
            &mut row,
        );
        for c in 0..nc {
            let pred: f64 = row
                .iter()
                .zip(model.coefficients.column(c).iter())
                .map(|(a, b)| a * b)
                .sum();
            out[(i, c)] = mapping.values[k][c] - pred;
        }
    }
    out
}

/// Per coil, the sums of squared prediction errors and of squared data over `rows`.
fn squared_errors(model: &Model, mapping: &Mapping, rows: &[usize]) -> (Vec<f64>, Vec<f64>) {
    let r = residual_matrix(model, mapping, rows);
    let nc = mapping.coils.len();
    let err = (0..nc).map(|c| r.column(c).norm_squared()).collect();
    let data = (0..nc)
        .map(|c| rows.iter().map(|&k| mapping.values[k][c].powi(2)).sum())
        .collect();
    (err, data)
}

/// The coils whose model error (nRMSE, NaN when unknown) is above `max`, as `name (x.xx %)`: what
/// `fit-model` and `calibrate` refuse.
pub fn poor_models(coils: &[String], errors: &[f64], max: f64) -> Vec<String> {
    coils
        .iter()
        .zip(errors)
        .filter(|(_, e)| e.is_nan() || **e > max)
        .map(|(c, e)| format!("{c} ({:.2} %)", e * 100.0))
        .collect()
}

/// The frame's scale uncertainty a refined model records (`fit.refinement.scale_sd` and its centre,
/// [`refine::RefineReport::scale_sd`]): `None` for a model without it (unrefined, or written before
/// it was recorded).
pub fn frame_scale(file: &ModelFile) -> Option<(f64, Vec3)> {
    let r = file.fit.refinement.as_ref()?;
    let sd = r.scale_sd.filter(|x| x.is_finite() && *x >= 0.0)?;
    let c = r.scale_centre.filter(|c| c.iter().all(|x| x.is_finite()))?;
    Some((sd, Vec3::new(c[0], c[1], c[2])))
}

/// The frame's rigid pose uncertainty a refined model records (`fit.refinement.frame_sd`, per axis
/// translation (m) and rotation (rad), and `frame_centre`; [`refine::RefineReport::frame_sd`]).
/// For a refined model written before it was recorded, the priors' sizes stand in for the pose
/// errors: σ/√P about `scale_centre` under the mean gauge (σ the prior, P the placements), σ with a
/// reference placement (about `scale_centre` too: its centre was not recorded). `None` for an
/// unrefined model.
pub fn frame_pose(file: &ModelFile) -> Option<([f64; 2], Vec3)> {
    let r = file.fit.refinement.as_ref()?;
    let finite = |v: &[f64]| v.iter().all(|x| x.is_finite() && *x >= 0.0);
    if let (Some(sd), Some(c)) = (r.frame_sd, r.frame_centre) {
        if finite(&sd) && c.iter().all(|x| x.is_finite()) {
            return Some((sd, Vec3::new(c[0], c[1], c[2])));
        }
    }
    let c = r.scale_centre.filter(|c| c.iter().all(|x| x.is_finite()))?;
    let root = if r.reference.is_some() {
        1.0
    } else {
        (r.placements.max(1) as f64).sqrt()
    };
    let sd = [r.prior_position / root, r.prior_angle / root];
    finite(&sd).then(|| (sd, Vec3::new(c[0], c[1], c[2])))
}

/// The error by which `calibrate` judges each coil's model: the larger of the cross-validated and the
/// in-sample nRMSE where the file has an error estimate (NaN where cross-validation could not be done),
/// else the in-sample nRMSE.
pub fn judged_errors(file: &ModelFile) -> Vec<f64> {
    match &file.fit.error {
        Some(e) => e
            .cv_nrmse
            .iter()
            .zip(&file.fit.nrmse)
            .map(|(cv, fit)| if cv.is_nan() { f64::NAN } else { cv.max(*fit) })
            .collect(),
        None => file.fit.nrmse.clone(),
    }
}

/// Mean of a set of points.
pub fn mean(points: &[Vec3]) -> Vec3 {
    points.iter().sum::<Vec3>() / points.len().max(1) as f64
}

/// Cross-validation error of one candidate lmax.
#[derive(Clone, Debug)]
pub struct CvPoint {
    /// The degree tried.
    pub lmax: usize,
    /// Pooled held-out nRMSE over all coils: √(Σ err² / Σ m²).
    pub cv_nrmse: f64,
    /// In-sample nRMSE of the same pooled kind, for comparison.
    pub fit_nrmse: f64,
}

/// Result of [`cross_validate`].
#[derive(Clone, Debug)]
pub struct CvReport {
    /// One point per feasible lmax, ascending.
    pub points: Vec<CvPoint>,
    /// The lmax with the smallest held-out error.
    pub best: usize,
    /// Number of folds used and whether they were placements (true) or single readings.
    pub folds: usize,
    /// Whether the folds hold out whole placements.
    pub by_placement: bool,
}

/// The k-fold partition of the readings: whole placements held out together (single readings when the
/// mapping has no `placement` column), drawn with a fixed seed. Fewer than 2 groups gives an error.
fn folds_of(mapping: &Mapping, folds: usize) -> Result<(Vec<Vec<usize>>, bool), Error> {
    let m = mapping.positions.len();
    let by_placement = mapping.placements.is_some();
    let mut groups: Vec<Vec<usize>> = match &mapping.placements {
        Some(p) => {
            let mut index: std::collections::BTreeMap<&String, Vec<usize>> = Default::default();
            for (k, name) in p.iter().enumerate() {
                index.entry(name).or_default().push(k);
            }
            index.into_values().collect()
        }
        None => (0..m).map(|k| vec![k]).collect(),
    };
    if folds < 2 {
        return Err(Error::InvalidOption(format!(
            "cross-validation needs at least 2 folds, got {folds}"
        )));
    }
    let folds = folds.min(groups.len());
    if folds < 2 {
        return Err(Error::NotEnoughData(format!(
            "cross-validation needs at least 2 {} to hold out, found {}",
            if by_placement {
                "placements"
            } else {
                "readings"
            },
            groups.len()
        )));
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0x5eed);
    groups.shuffle(&mut rng);
    let fold_of = (0..folds)
        .map(|f| {
            groups
                .iter()
                .skip(f)
                .step_by(folds)
                .flatten()
                .copied()
                .collect()
        })
        .collect();
    Ok((fold_of, by_placement))
}

/// What a k-fold cross-validation's held-out readings give ([`held_out_over`]).
struct HeldOut {
    /// Per coil, Σ of squared held-out errors.
    err: Vec<f64>,
    /// Per coil, Σ of squared data.
    data: Vec<f64>,
    /// Σ over held-out readings of their leverage s_k G_f s_kᵀ under their fold's fit (G_f the
    /// fold's (SᵀS)⁻¹): a held-out error of variance σ² (1 + s_k G_f s_kᵀ) for readings whose own
    /// errors are independent, of variance σ².
    leverage: f64,
}

/// The held-out readings of the k-fold partition [`folds_of`] at degree `lmax`; `None` when a fold
/// cannot be fitted (too few readings left).
fn held_out_errors(mapping: &Mapping, lmax: usize, origin: Vec3, folds: usize) -> Option<HeldOut> {
    let (fold_of, _) = folds_of(mapping, folds).ok()?;
    held_out_over(mapping, lmax, origin, &fold_of)
}

fn held_out_over(
    mapping: &Mapping,
    lmax: usize,
    origin: Vec3,
    fold_of: &[Vec<usize>],
) -> Option<HeldOut> {
    let m = mapping.positions.len();
    let nc = mapping.coils.len();
    let mut out = HeldOut {
        err: vec![0.0; nc],
        data: vec![0.0; nc],
        leverage: 0.0,
    };
    let mut held_mask = vec![false; m];
    for held in fold_of {
        held.iter().for_each(|&k| held_mask[k] = true);
        let train: Vec<usize> = (0..m).filter(|&k| !held_mask[k]).collect();
        held.iter().for_each(|&k| held_mask[k] = false);
        let sub = mapping.readings(&train);
        let (model, _, gram) = fit_core(
            &sub,
            &FitParams {
                lmax,
                origin: Some(origin),
            },
        )
        .ok()?;
        let (e, d) = squared_errors(&model, mapping, held);
        for c in 0..nc {
            out.err[c] += e[c];
            out.data[c] += d[c];
        }
        let mut row = vec![0.0; model.basis.len()];
        for &k in held {
            model
                .basis
                .projections(&(mapping.positions[k] - origin), &mapping.axes[k], &mut row);
            let s = DVector::from_column_slice(&row);
            out.leverage += s.dot(&(&gram * &s));
        }
    }
    Some(out)
}

/// k-fold cross-validation of lmax = 1..=`max_lmax` over placements (over readings when the mapping
/// has no `placement` column). The folds are drawn with a fixed seed, so the result is reproducible.
pub fn cross_validate(
    mapping: &Mapping,
    max_lmax: usize,
    folds: usize,
    origin: Option<Vec3>,
) -> Result<CvReport, Error> {
    let m = mapping.positions.len();
    let (fold_of, by_placement) = folds_of(mapping, folds)?;
    let folds = fold_of.len();
    let origin = origin.unwrap_or_else(|| mean(&mapping.positions));
    let mut points = Vec::new();
    for lmax in 1..=max_lmax {
        let basis = Basis::new(lmax)?;
        let smallest_train = fold_of.iter().map(|f| m - f.len()).min().unwrap_or(0);
        if basis.len() > smallest_train {
            break;
        }
        let Some(HeldOut { err, data, .. }) = held_out_over(mapping, lmax, origin, &fold_of) else {
            break;
        };
        let (model, _, _) = fit_core(
            mapping,
            &FitParams {
                lmax,
                origin: Some(origin),
            },
        )?;
        let all: Vec<usize> = (0..m).collect();
        let (e, d) = squared_errors(&model, mapping, &all);
        points.push(CvPoint {
            lmax,
            cv_nrmse: (err.iter().sum::<f64>() / data.iter().sum::<f64>()).sqrt(),
            fit_nrmse: (e.iter().sum::<f64>() / d.iter().sum::<f64>()).sqrt(),
        });
    }
    let best = points
        .iter()
        .min_by(|a, b| a.cv_nrmse.total_cmp(&b.cv_nrmse))
        .map(|p| p.lmax)
        .ok_or_else(|| {
            Error::NotEnoughData("too few readings to cross-validate even lmax 1".into())
        })?;
    Ok(CvReport {
        points,
        best,
        folds,
        by_placement,
    })
}
