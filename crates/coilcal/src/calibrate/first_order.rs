//! The closed-form first-order estimate (Eqs. 5–6) and the identifiability check.
//!
//! Truncated at l = 2, the field of an excitation about the origin o is B_e(r) ≈ H_e + G_e (r − o),
//! with H_e the homogeneous part (l = 1) and G_e the symmetric, traceless gradient (l = 2). A channel
//! with vector gain **g** reads y_e = **g**·H_e + (G_e **g**)·(r − o), so
//!
//! - from homogeneous excitations (G_e ≈ 0): **g** = H⁺ b_H, rows of H the H_eᵀ (Eq. 5);
//! - from gradient excitations: r − o = G⁺ (b_G − H_G **g**), rows of G the (G_e **g**)ᵀ (Eq. 6).
//!   Channels that share a position stack their rows into one G.
//!
//! An excitation is *homogeneous* when at least [`FirstOrderParams::homogeneous_share`] of its field
//! energy in the reference ball is in l = 1, and usable as a *gradient* excitation when at most
//! [`FirstOrderParams::higher_share`] is above l = 2 (its homogeneous part is accounted for by H_G) and
//! at least [`FirstOrderParams::gradient_share`] is in l = 2. Classification is by VSH content, never by name.
//!
//! When the excitations present are not pure enough (only single coils were recorded, say), the same
//! equations run on *virtual* excitations: responses are linear in the currents, so Σ_e a_e y_e is the
//! response to the field Σ_e a_e β_e, and a = A⁺β̃ (Eq. 7 over the recorded excitations) makes the
//! wanted homogeneous and gradient fields as well as the recordings allow.
//!
//! Position is identifiable only if the gradient parts span enough: {G_e **g**} must have rank 3. A
//! three-axis Helmholtz set makes only the two independent diagonal gradients, so it cannot locate a
//! sensor; [`identifiability`] says which l = 2 components are missing.

use nalgebra::{DMatrix, DVector, SVD};

use crate::vsh::{self, Basis};
use crate::{Mat3, Vec3};

/// The number of coefficients of degrees l ≤ 2 (3 homogeneous, 5 gradient).
const LOW_TERMS: usize = 8;

/// Thresholds of the classification (shares of the field energy in the reference ball).
#[derive(Clone, Debug)]
pub struct FirstOrderParams {
    /// Least l = 1 share of a homogeneous excitation.
    pub homogeneous_share: f64,
    /// Least l = 2 share of a gradient excitation.
    pub gradient_share: f64,
    /// Largest share above l = 2 of either kind.
    pub higher_share: f64,
}

impl Default for FirstOrderParams {
    fn default() -> Self {
        FirstOrderParams {
            homogeneous_share: 0.95,
            gradient_share: 0.3,
            higher_share: 0.15,
        }
    }
}

/// The l ≤ 2 part of the basis: w_k(0) for l = 1 and the constant Jacobians of l = 2.
#[derive(Clone, Debug)]
pub struct LowOrder {
    homogeneous: [Vec3; 3],
    gradients: [Mat3; 5],
    radius: f64,
    /// Inverse of the 3×3 map from the l = 1 coefficients to the homogeneous field.
    homogeneous_inverse: Mat3,
    /// Pseudo-inverse (5 × 9) of the map from the l = 2 coefficients to the gradient's 9 entries.
    gradient_pinv: nalgebra::SMatrix<f64, 5, 9>,
}

impl LowOrder {
    /// The low-order part for a model with reference radius `radius` (m).
    pub fn new(radius: f64) -> Self {
        let basis = Basis::new(2).expect("lmax 2 is valid");
        let mut w = vec![Vec3::zeros(); 8];
        let mut j = vec![Mat3::zeros(); 8];
        basis.fields_and_jacobians(&Vec3::zeros(), &mut w, &mut j);
        let h = Mat3::from_columns(&[w[0], w[1], w[2]]);
        let g = DMatrix::from_fn(9, 5, |i, k| j[3 + k][(i % 3, i / 3)]);
        LowOrder {
            homogeneous: [w[0], w[1], w[2]],
            gradients: [j[3], j[4], j[5], j[6], j[7]],
            radius,
            homogeneous_inverse: h
                .try_inverse()
                .expect("the l = 1 fields span three directions"),
            gradient_pinv: nalgebra::SMatrix::from_iterator(
                g.pseudo_inverse(1e-12)
                    .expect("the l = 2 Jacobians are independent")
                    .iter()
                    .copied(),
            ),
        }
    }

    /// The l ≤ 2 coefficients (8) of the field whose value at the expansion point is `field` and whose
    /// Jacobian there is `jacobian` (symmetric and traceless for a source-free field; any other part
    /// is dropped by least squares): the first-order model of a field re-expanded about a new point,
    /// B(r) ≈ field + jacobian·(r − point), in the coefficients [`LowOrder::homogeneous`] and
    /// [`LowOrder::gradient`] read.
    pub fn coefficients_of(&self, field: &Vec3, jacobian: &Mat3) -> [f64; 8] {
        let h = self.homogeneous_inverse * field;
        // The Jacobian's entries column by column, as its column-major storage holds them.
        let jv = nalgebra::SVector::<f64, 9>::from_column_slice(jacobian.as_slice());
        let g = self.gradient_pinv * jv;
        [h[0], h[1], h[2], g[0], g[1], g[2], g[3], g[4]]
    }

    /// H_e: the homogeneous field of coefficients `beta`.
    pub fn homogeneous(&self, beta: &[f64]) -> Vec3 {
        (0..3).map(|k| self.homogeneous[k] * beta[k]).sum()
    }

    /// G_e: the first-order gradient of coefficients `beta` (zero if the model has lmax 1).
    pub fn gradient(&self, beta: &[f64]) -> Mat3 {
        (3..8.min(beta.len()))
            .map(|k| self.gradients[k - 3] * beta[k])
            .sum()
    }

    /// Shares of the ball field energy in l = 1, l = 2 and above.
    pub fn shares(&self, beta: &[f64]) -> [f64; 3] {
        let lmax = (1..=60)
            .find(|&l| vsh::n_coeffs(l) >= beta.len())
            .unwrap_or(1);
        let e = crate::model::energy_per_degree(beta, lmax, self.radius, true);
        let e1 = e[0];
        let e2 = e.get(1).copied().unwrap_or(0.0);
        [e1, e2, (1.0 - e1 - e2).max(0.0)]
    }
}

/// What the first-order step found for one channel group.
#[derive(Clone, Debug)]
pub struct FirstOrder {
    /// Shared position (m, mapping frame).
    pub position: Vec3,
    /// Vector gain per channel (V/T).
    pub gains: Vec<Vec3>,
    /// Whether virtual excitations (combinations of the recorded ones) were needed.
    pub virtual_excitations: bool,
}

/// Relative singular-value threshold under which a direction counts as missing: a component made at
/// under 2 % of the strength of the others would amplify noise into the estimate 50-fold, which is
/// no calibration. (It also keeps the aliasing of unmodelled degrees into l ≤ 2 from passing for a
/// real component.)
const RANK_TOL: f64 = 2e-2;

/// Least squares for 3 unknowns with every row scaled to unit norm first: excitations recorded at very
/// different scales (single coils per ampere, designed fields at nanotesla) then weigh alike, and the
/// rank test sees directions rather than amplitudes.
///
/// The rows are folded in one at a time by Givens rotations into the 3 × 3 triangular factor R of
/// A = QR and Qᵀb, on the stack: A's singular values are R's, and the least-squares solution is
/// R⁻¹ (Qᵀb)₀..₃, the one the SVD of A gives up to rounding.
#[derive(Clone, Copy, Debug)]
struct Ls3 {
    r: Mat3,
    qtb: Vec3,
    rows: usize,
}

impl Ls3 {
    fn new() -> Self {
        Ls3 {
            r: Mat3::zeros(),
            qtb: Vec3::zeros(),
            rows: 0,
        }
    }

    /// Adds the row `a` with right-hand side `b` (both scaled by 1/‖a‖ where a ≠ 0).
    fn add(&mut self, a: &Vec3, b: f64) {
        self.rows += 1;
        let norm = a.norm();
        let (mut v, mut b) = if norm > 0.0 {
            (a / norm, b / norm)
        } else {
            (*a, b)
        };
        for i in 0..3 {
            if v[i] == 0.0 {
                continue;
            }
            // Rows of unit norm: no overflow to guard against.
            let h = (self.r[(i, i)] * self.r[(i, i)] + v[i] * v[i]).sqrt();
            let (c, s) = (self.r[(i, i)] / h, v[i] / h);
            self.r[(i, i)] = h;
            for j in i + 1..3 {
                let (rij, vj) = (self.r[(i, j)], v[j]);
                self.r[(i, j)] = c * rij + s * vj;
                v[j] = c * vj - s * rij;
            }
            let q = self.qtb[i];
            self.qtb[i] = c * q + s * b;
            b = c * b - s * q;
            v[i] = 0.0;
        }
    }

    /// The solution and the ratio of A's smallest to largest singular value; `None` if the rows do
    /// not span three directions (fewer than 3 of them, a ratio at or below [`RANK_TOL`], or
    /// entries not finite).
    fn solve(&self) -> Option<(Vec3, f64)> {
        if self.rows < 3 || !self.r.iter().all(|v| v.is_finite()) {
            return None;
        }
        let sv = self.r.singular_values();
        let ratio = sv.min() / sv.max();
        if ratio.is_nan() || ratio <= RANK_TOL {
            return None;
        }
        let x = self.r.solve_upper_triangular(&self.qtb)?;
        Some((x, ratio))
    }
}

/// Eq. 5 for one channel from its homogeneous readings.
fn gain_from(homogeneous: &[(Vec3, f64)]) -> Option<Vec3> {
    let mut ls = Ls3::new();
    for (h, y) in homogeneous {
        ls.add(h, *y);
    }
    ls.solve().map(|x| x.0)
}

/// Split readings into homogeneous (H_e, y) and gradient (H_e, G_e, y) sets.
#[allow(clippy::type_complexity)]
fn classify(
    low: &LowOrder,
    params: &FirstOrderParams,
    readings: &[(&[f64], f64)],
) -> (Vec<(Vec3, f64)>, Vec<(Vec3, Mat3, f64)>) {
    let (mut h, mut g) = (Vec::new(), Vec::new());
    for (beta, y) in readings {
        let [s1, s2, s3] = low.shares(beta);
        if s1 >= params.homogeneous_share {
            h.push((low.homogeneous(beta), *y));
        } else if s3 <= params.higher_share && s2 >= params.gradient_share {
            g.push((low.homogeneous(beta), low.gradient(beta), *y));
        }
    }
    (h, g)
}

/// Virtual excitations: the 8 components l ≤ 2, each as a combination of the recorded excitations
/// (Eq. 7 over the recordings, in ball-field units: weights R^(l−1)). Responses are linear in the
/// currents, so the response to virtual excitation k is Σ_e a_ke y_e.
#[derive(Clone, Debug)]
pub struct Virtual {
    /// Per component k (l ≤ 2, in coefficient order), the weights a_ke over the recorded excitations.
    pub weights: Vec<Vec<f64>>,
    /// Per component, the coefficients Σ_e a_ke β_e of the field it makes.
    pub betas: Vec<Vec<f64>>,
}

impl Virtual {
    /// The virtual excitations of the recorded ones, `betas` (one coefficient vector per excitation);
    /// none when there are no excitations or the models have lmax 1.
    pub fn new(low: &LowOrder, betas: &[&[f64]]) -> Self {
        let n = betas.iter().map(|b| b.len()).max().unwrap_or(0);
        let mut out = Virtual {
            weights: Vec::new(),
            betas: Vec::new(),
        };
        if betas.is_empty() || n < 8 {
            return out;
        }
        let weight: Vec<f64> = (0..n)
            .map(|k| low.radius.powi(vsh::degree_order(k).0 as i32 - 1))
            .collect();
        if n == LOW_TERMS && betas.len() >= n {
            if let Some(v) = Self::low_order(betas, &weight) {
                return v;
            }
        }
        let a = DMatrix::from_fn(n, betas.len(), |k, e| {
            betas[e].get(k).copied().unwrap_or(0.0) * weight[k]
        });
        // With as many excitations as coefficients or more and a well-conditioned A (with 8
        // coefficients alone, tracking's, `low_order` has solved it already), the minimum-norm
        // solution Aᵀ(AAᵀ)⁻¹t from the eigen-decomposition of the small Gram matrix AAᵀ; otherwise
        // (or when cond A > 10⁶, nearer the cut) the SVD of A with singular values below 10⁻⁸ of
        // the largest dropped. Both give the same solution where both apply.
        let gram = (n <= betas.len())
            .then(|| (&a * a.transpose()).symmetric_eigen())
            .filter(|eig| {
                let (lo, hi) = (eig.eigenvalues.min(), eig.eigenvalues.max());
                hi > 0.0 && lo > 1e-12 * hi
            })
            .map(|eig| {
                let inv = DVector::from_iterator(n, eig.eigenvalues.iter().map(|l| 1.0 / l));
                &eig.eigenvectors * DMatrix::from_diagonal(&inv) * eig.eigenvectors.transpose()
            });
        let svd = gram.is_none().then(|| SVD::new(a.clone(), true, true));
        for k in 0..8 {
            let mut target = DVector::zeros(n);
            target[k] = weight[k];
            let w = match (&gram, &svd) {
                (Some(inv), _) => a.transpose() * (inv * &target),
                (None, Some(svd)) => match svd.solve(&target, svd.singular_values.max() * 1e-8) {
                    Ok(w) => w,
                    Err(_) => continue,
                },
                (None, None) => continue,
            };
            out.push(w.iter().copied().collect(), betas, n);
        }
        out
    }

    /// Adds the virtual excitation of weights `w` on the recorded excitations `betas`, its
    /// coefficients Σ_e w_e β_e (the first `n`).
    fn push(&mut self, w: Vec<f64>, betas: &[&[f64]], n: usize) {
        let mut beta = vec![0.0; n];
        for (e, b) in betas.iter().enumerate() {
            for (acc, v) in beta.iter_mut().zip(b.iter()) {
                *acc += w[e] * v;
            }
        }
        self.weights.push(w);
        self.betas.push(beta);
    }

    /// [`Virtual::new`] for excitations of the l ≤ 2 coefficients alone (tracking's coil fields
    /// re-expanded about a point, [`LowOrder::coefficients_of`]), at least 8 of them, on the stack:
    /// the minimum-norm weights w_k = Aᵀ(AAᵀ)⁻¹ t_k (t_k = R^(l−1) **e**_k), W = diag(t) G⁻¹ A with
    /// G = AAᵀ = L Lᵀ by its Cholesky factor. This is the solution of the eigen-decomposition
    /// Q Λ⁻¹ Qᵀ = G⁻¹ that the general path forms (the same linear system, by another
    /// factorization: the two differ by rounding). Its guard is stricter than the general path's
    /// λ_min > 10⁻¹² λ_max: tr G · ‖G⁻¹‖_F < 10¹², which bounds it (λ_max ≤ tr G and
    /// 1/λ_min = ‖G⁻¹‖₂ ≤ ‖G⁻¹‖_F ≤ √8 ‖G⁻¹‖₂), so that where it fails (a G not positive definite,
    /// or cond G above 10¹²/(8√8)) the SVD path is taken as before. `None` there.
    fn low_order(betas: &[&[f64]], weight: &[f64]) -> Option<Self> {
        type M8 = nalgebra::SMatrix<f64, LOW_TERMS, LOW_TERMS>;
        let a = |k: usize, e: usize| betas[e].get(k).copied().unwrap_or(0.0) * weight[k];
        let mut gram = M8::zeros();
        for e in 0..betas.len() {
            for k in 0..LOW_TERMS {
                for l in 0..=k {
                    gram[(k, l)] += a(k, e) * a(l, e);
                }
            }
        }
        for k in 0..LOW_TERMS {
            for l in 0..k {
                gram[(l, k)] = gram[(k, l)];
            }
        }
        let inv = nalgebra::Cholesky::new(gram)?.inverse();
        let (trace, norm) = (gram.trace(), inv.norm());
        if !(trace > 0.0 && trace * norm < 1e12) {
            return None;
        }
        let mut out = Virtual {
            weights: Vec::with_capacity(LOW_TERMS),
            betas: Vec::with_capacity(LOW_TERMS),
        };
        for k in 0..LOW_TERMS {
            let w: Vec<f64> = (0..betas.len())
                .map(|e| {
                    let mut v = 0.0;
                    for l in 0..LOW_TERMS {
                        v += a(l, e) * inv[(l, k)];
                    }
                    v * weight[k]
                })
                .collect();
            out.push(w, betas, LOW_TERMS);
        }
        Some(out)
    }

    /// The (coefficients, response) pairs of the virtual excitations for the responses `y` to the
    /// recorded excitations (in the order given to [`Virtual::new`]).
    pub fn readings(&self, y: &[f64]) -> Vec<(&[f64], f64)> {
        self.weights
            .iter()
            .zip(&self.betas)
            .map(|(w, b)| (b.as_slice(), w.iter().zip(y).map(|(a, y)| a * y).sum()))
            .collect()
    }
}

/// Eqs. 5–6 for a group of channels sharing one position; `readings[i]` are channel i's
/// (coefficients, response) pairs. `None` when the excitations cannot give a first-order estimate.
pub fn estimate(
    low: &LowOrder,
    origin: &Vec3,
    params: &FirstOrderParams,
    readings: &[Vec<(&[f64], f64)>],
) -> Option<FirstOrder> {
    if let Some((position, gains)) = solve(low, origin, params, readings) {
        return Some(FirstOrder {
            position,
            gains,
            virtual_excitations: false,
        });
    }
    let virtuals: Vec<(Virtual, Vec<f64>)> = readings
        .iter()
        .map(|r| {
            let betas: Vec<&[f64]> = r.iter().map(|x| x.0).collect();
            let y: Vec<f64> = r.iter().map(|x| x.1).collect();
            (Virtual::new(low, &betas), y)
        })
        .collect();
    let virtual_sets: Vec<Vec<(&[f64], f64)>> =
        virtuals.iter().map(|(v, y)| v.readings(y)).collect();
    solve(low, origin, params, &virtual_sets).map(|(position, gains)| FirstOrder {
        position,
        gains,
        virtual_excitations: true,
    })
}

/// Eqs. 5–6 on the virtual excitations `virt` shared by every channel of a group, `y[i]` channel i's
/// responses to the recorded excitations virt was made from: one factorization for the whole group.
pub fn estimate_virtual(
    low: &LowOrder,
    origin: &Vec3,
    params: &FirstOrderParams,
    virt: &Virtual,
    y: &[&[f64]],
) -> Option<FirstOrder> {
    let sets: Vec<Vec<(&[f64], f64)>> = y.iter().map(|y| virt.readings(y)).collect();
    solve(low, origin, params, &sets).map(|(position, gains)| FirstOrder {
        position,
        gains,
        virtual_excitations: true,
    })
}

/// Eq. 5 per channel from its homogeneous readings, then Eq. 6 from the stacked gradient rows.
fn solve(
    low: &LowOrder,
    origin: &Vec3,
    params: &FirstOrderParams,
    sets: &[Vec<(&[f64], f64)>],
) -> Option<(Vec3, Vec<Vec3>)> {
    let mut gains = Vec::with_capacity(sets.len());
    let mut rows = Ls3::new();
    for channel in sets {
        let (h, g) = classify(low, params, channel);
        let gain = gain_from(&h)?;
        for (he, ge, y) in g {
            rows.add(&(ge * gain), y - he.dot(&gain));
        }
        gains.push(gain);
    }
    let (rel, _) = rows.solve()?;
    Some((origin + rel, gains))
}

/// Checks that the excitations `betas` can determine gain and orientation (homogeneous parts span 3
/// directions) and position (the gradient parts make {G_e g} of rank 3 for the vector gain `g`, or a
/// generic direction when `g` is unknown). The error names the missing components.
pub fn identifiability(low: &LowOrder, betas: &[&[f64]], g: Option<Vec3>) -> Result<(), String> {
    if betas.is_empty() {
        return Err("no responses".into());
    }
    let r = low.radius;
    // Each excitation scaled to unit field energy in the ball, so that the span is judged by the
    // directions the excitations make, not by their amplitudes (single coils are per ampere,
    // designed fields a few nanotesla).
    let ball = r.powf(1.5);
    let unit: Vec<f64> = betas
        .iter()
        .map(|b| {
            let e: f64 = crate::model::energy_per_degree(b, lmax_for(b.len()), r, false)
                .iter()
                .sum();
            if e > 0.0 {
                ball / e.sqrt()
            } else {
                0.0
            }
        })
        .collect();
    if unit.iter().all(|u| *u == 0.0) {
        return Err("every excitation has a zero field in the model".into());
    }
    // Singular values of a k×3 or 3×k block from its 3×3 Gram matrix.
    let singular = |gram: Mat3| {
        let mut s: Vec<f64> = gram
            .symmetric_eigenvalues()
            .iter()
            .map(|l| l.max(0.0).sqrt())
            .collect();
        s.sort_by(|a, b| b.total_cmp(a));
        s
    };
    // l = 1 block in ball-energy units.
    let a1 = DMatrix::from_fn(3, betas.len(), |k, e| betas[e][k] * unit[e]);
    let s1 = singular((&a1 * a1.transpose()).fixed_view::<3, 3>(0, 0).into_owned());
    if s1[2] < RANK_TOL {
        let missing = missing_components(&a1, 1);
        return Err(format!(
            "the homogeneous fields do not span three directions, so gain and orientation are \
             undetermined; missing: {}. Add excitations with homogeneous fields along those axes",
            missing.join(", ")
        ));
    }
    if betas.iter().any(|b| b.len() < 8) {
        return Err(
            "the model has lmax 1 (homogeneous fields only): position needs lmax >= 2".into(),
        );
    }
    let a2 = DMatrix::from_fn(5, betas.len(), |k, e| betas[e][3 + k] * unit[e] * r);
    let g = g.unwrap_or_else(|| Vec3::new(0.36, 0.48, 0.8)).normalize();
    let mut gram = Mat3::zeros();
    for e in 0..betas.len() {
        let ge: Mat3 = (0..5).map(|k| low.gradients[k] * a2[(k, e)]).sum();
        let row = ge * g / low.gradients[2].norm();
        gram += row * row.transpose();
    }
    let s2 = singular(gram);
    if s2[2] < RANK_TOL * s2[0].max(f64::MIN_POSITIVE) || s2[0] < RANK_TOL {
        let missing = missing_components(&a2, 2);
        let transverse = [-1, 1, 2].iter().all(|m| {
            missing
                .iter()
                .any(|s| s.starts_with(&format!("l=2,m={m} ")))
        });
        let mut msg = format!(
            "the gradient fields cannot determine the position: {{G_e g}} has rank below 3; \
             missing gradient components: {}.",
            if missing.is_empty() {
                "none individually, but their span is too small".into()
            } else {
                missing.join(", ")
            }
        );
        if transverse {
            msg.push_str(
                " A three-axis Helmholtz set gives only two independent diagonal gradients; add a \
                 transverse gradient such as dBy/dx",
            );
        } else {
            msg.push_str(" Add excitations that make them");
        }
        return Err(msg);
    }
    Ok(())
}

fn lmax_for(n: usize) -> usize {
    (1..=60).find(|&l| vsh::n_coeffs(l) >= n).unwrap_or(1)
}

/// Components (l, m) of degree `l` whose unit vectors lie mostly outside the span of `block`'s columns.
fn missing_components(block: &DMatrix<f64>, l: usize) -> Vec<String> {
    let svd = block.clone().svd(true, false);
    let u = svd.u.as_ref().expect("u requested");
    let top = svd.singular_values.max();
    let span: Vec<usize> = (0..svd.singular_values.len())
        .filter(|&i| {
            svd.singular_values[i] > RANK_TOL * top.max(f64::MIN_POSITIVE) && top >= RANK_TOL
        })
        .collect();
    (0..block.nrows())
        .filter(|&k| {
            let proj: f64 = span.iter().map(|&i| u[(k, i)].powi(2)).sum();
            proj < 0.5
        })
        .map(|k| vsh::component_name(l, k as i32 - l as i32))
        .collect()
}

/// The matrix whose rows are (G_e g)ᵀ, for tests.
pub fn gradient_rows(low: &LowOrder, betas: &[&[f64]], g: &Vec3) -> Vec<Vec3> {
    betas.iter().map(|b| low.gradient(b) * g).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The Givens fold gives what the SVD of the row-scaled matrix gives (the solution and the
    /// singular-value ratio), rows of very different scales and a zero row among them; and it
    /// refuses rows that span fewer than three directions, too few rows and rows not finite.
    #[test]
    fn givens_least_squares_is_the_svd_one() {
        let mut state = 7u64;
        let mut next = move || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (state >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
        for n in [3usize, 4, 8, 13, 40] {
            let rows: Vec<(Vec3, f64)> = (0..n)
                .map(|i| {
                    let scale = 10f64.powi(i as i32 % 7 - 3);
                    let a = Vec3::new(next(), next(), next()) * if i == 1 { 0.0 } else { scale };
                    (a, next() * scale)
                })
                .collect();
            let mut ls = Ls3::new();
            for (a, b) in &rows {
                ls.add(a, *b);
            }
            let mut a = DMatrix::from_fn(n, 3, |i, j| rows[i].0[j]);
            let mut b = DVector::from_iterator(n, rows.iter().map(|r| r.1));
            for i in 0..n {
                let norm = a.row(i).norm();
                if norm > 0.0 {
                    a.row_mut(i).scale_mut(1.0 / norm);
                    b[i] /= norm;
                }
            }
            let svd = SVD::new(a, true, true);
            let x = svd.solve(&b, 0.0).unwrap();
            let sv = &svd.singular_values;
            let ratio = sv.min() / sv.max();
            match ls.solve() {
                Some((y, r)) => {
                    assert!((r - ratio).abs() < 1e-12, "n {n}: ratio {r} vs {ratio}");
                    for k in 0..3 {
                        assert!((y[k] - x[k]).abs() < 1e-10 * (1.0 + x.norm()), "n {n}");
                    }
                }
                None => assert!(ratio <= RANK_TOL, "n {n}: refused a ratio {ratio}"),
            }
        }
        let mut flat = Ls3::new();
        for i in 0..5 {
            flat.add(&Vec3::new(1.0, i as f64, 0.0), 1.0);
        }
        assert!(flat.solve().is_none());
        let mut two = Ls3::new();
        two.add(&Vec3::x(), 1.0);
        two.add(&Vec3::y(), 1.0);
        assert!(two.solve().is_none());
        let mut nan = Ls3::new();
        for a in [Vec3::x(), Vec3::y(), Vec3::new(0.0, f64::NAN, 1.0)] {
            nan.add(&a, 1.0);
        }
        assert!(nan.solve().is_none());
    }
}
