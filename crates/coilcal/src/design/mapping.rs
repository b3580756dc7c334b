//! Design of the mapping: which placements of the reference magnetometer determine the coil models best.
//!
//! A placement p is a rigid set of readings (a triaxial fluxgate: three axes at one pose); reading k
//! contributes the row s_k = [n_k · w_j((r_k − o)/R)]_j of the mapping matrix S of Eq. 4 (columns
//! scaled by R^{l−1}, as [`crate::model`] scales them, R the largest distance of a candidate reading
//! from the origin o). With white reading noise σ every coil's coefficients have covariance
//! σ² M⁻¹, M = Σ_p S_pᵀ S_p the information of the chosen placements. Two classical criteria:
//!
//! - **D-optimal**: maximise log det M (the volume of the confidence ellipsoid of the coefficients);
//! - **A-optimal**: minimise tr M⁻¹ (the summed coefficient variance, in the scaled units). Since the
//!   scaled basis functions are orthogonal over the reference ball with ∫|w_k(x/R)|² dV = μ0 R³ for every
//!   k ([`crate::vsh`]), σ² μ0 R³ tr M⁻¹ is the variance of the model field integrated over the ball: the
//!   A-optimal design minimises the model's mean squared field error over the mapped volume. It is the
//!   default of `coilcal design-mapping`: on the paper's lab, 30 A-optimal placements of the 108 calibrate
//!   the fluxgate with 1.07× the position and 1.41× the angle error of all 108 (D-optimal: 1.28× and
//!   1.53×; 30 at random: 1.68× and 2.28×; RMS over the labs of seeds 0–9).
//!
//! [`choose`] is greedy: starting from M₀ = δI (δ = 10⁻⁹ tr M_all / n, so that the first steps, which
//! cannot yet determine every coefficient, add the directions not yet covered), it adds the placement
//! with the largest gain, by the determinant lemma and Woodbury's identity with X = L⁻¹ S_pᵀ
//! (M = LLᵀ):
//!
//! - D: Δ log det M = log det(I + XᵀX);
//! - A: −Δ tr M⁻¹ = tr((I + XᵀX)⁻¹ YᵀY), Y = L⁻ᵀ X.
//!
//! The chosen set is compared with all candidates: `d_ratio` = (det M_chosen / det M_all)^{1/n} (the
//! D-efficiency, 0 when the chosen set cannot determine every coefficient) and `a_ratio` =
//! tr M_chosen⁻¹ / tr M_all⁻¹ (the summed variance relative to all candidates, ≥ 1).

use nalgebra::DMatrix;

use crate::types::Mapping;
use crate::vsh::Basis;
use crate::{Error, Vec3};

/// A candidate placement: a name and its readings (position m, unit axis).
#[derive(Clone, Debug)]
pub struct Placement {
    /// Name (`placement` of mapping.tsv, or `p001`…).
    pub name: String,
    /// Its readings: position and sensitive axis.
    pub readings: Vec<(Vec3, Vec3)>,
}

impl Placement {
    /// The mean position of its readings.
    pub fn centre(&self) -> Vec3 {
        crate::model::mean(&self.readings.iter().map(|r| r.0).collect::<Vec<_>>())
    }
}

/// The placements of a mapping: its rows grouped by `placement` (in order of first appearance), or
/// each row alone when it has no such column.
pub fn placements_of(mapping: &Mapping) -> Vec<Placement> {
    let mut out: Vec<Placement> = Vec::new();
    let mut index = std::collections::HashMap::new();
    for k in 0..mapping.positions.len() {
        let name = match &mapping.placements {
            Some(p) => p[k].clone(),
            None => format!("r{:04}", k + 1),
        };
        let i = *index.entry(name.clone()).or_insert_with(|| {
            out.push(Placement {
                name,
                readings: Vec::new(),
            });
            out.len() - 1
        });
        out[i]
            .readings
            .push((mapping.positions[k], mapping.axes[k]));
    }
    out
}

/// A triaxial reading (axes x, y, z) at each point: placements `p001`….
pub fn triaxial_placements(points: &[Vec3]) -> Vec<Placement> {
    points
        .iter()
        .enumerate()
        .map(|(i, p)| Placement {
            name: format!("p{:03}", i + 1),
            readings: vec![(*p, Vec3::x()), (*p, Vec3::y()), (*p, Vec3::z())],
        })
        .collect()
}

/// Candidate points on a cubic grid of spacing `step` (m) inside the ball of `radius` about `centre`.
pub fn grid_points(centre: &Vec3, radius: f64, step: f64) -> Result<Vec<Vec3>, Error> {
    if !(radius.is_finite() && radius > 0.0) {
        return Err(Error::InvalidOption(format!(
            "the radius of the grid's ball must be a positive length (m), got {radius}"
        )));
    }
    if !(step > 0.0 && step.is_finite()) || radius / step > 50.0 {
        return Err(Error::InvalidOption(format!(
            "the grid spacing must be between {:.3e} m and the radius {radius:.3e} m, got {step}",
            radius / 50.0
        )));
    }
    let n = (radius / step).floor() as i64;
    let mut out = Vec::new();
    for i in -n..=n {
        for j in -n..=n {
            for k in -n..=n {
                let d = Vec3::new(i as f64, j as f64, k as f64) * step;
                if d.norm() <= radius * (1.0 + 1e-12) {
                    out.push(centre + d);
                }
            }
        }
    }
    Ok(out)
}

/// The optimality criterion.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Criterion {
    /// Maximise det M.
    D,
    /// Minimise tr M⁻¹.
    A,
}

/// Options of [`choose`].
#[derive(Clone, Debug)]
pub struct MappingParams {
    /// Highest VSH degree of the models to be fitted.
    pub lmax: usize,
    /// Expansion origin; the mean of the candidate readings when `None` (as `fit-model`).
    pub origin: Option<Vec3>,
    /// Number of placements to choose.
    pub count: usize,
    /// D- or A-optimal.
    pub criterion: Criterion,
}

/// The chosen placements and how they compare with all candidates.
#[derive(Clone, Debug)]
pub struct MappingDesign {
    /// Indices into the candidates, in the order chosen.
    pub chosen: Vec<usize>,
    /// After each step k (the first k+1 chosen): (det M_k / det M_all)^{1/n}, 0 while singular.
    pub d_ratio: Vec<f64>,
    /// After each step: tr M_k⁻¹ / tr M_all⁻¹, infinite while singular.
    pub a_ratio: Vec<f64>,
    /// Number of coefficients n per coil.
    pub coefficients: usize,
    /// Expansion origin used (m).
    pub origin: Vec3,
    /// Reference radius used (m).
    pub radius: f64,
}

/// The scaled rows S_p of each placement.
fn rows(placements: &[Placement], basis: &Basis, origin: &Vec3, radius: f64) -> Vec<DMatrix<f64>> {
    let n = basis.len();
    let mut row = vec![0.0; n];
    placements
        .iter()
        .map(|p| {
            let mut s = DMatrix::zeros(p.readings.len(), n);
            for (i, (r, axis)) in p.readings.iter().enumerate() {
                basis.projections(&((r - origin) / radius), &axis.normalize(), &mut row);
                for j in 0..n {
                    s[(i, j)] = row[j];
                }
            }
            s
        })
        .collect()
}

/// log det M and tr M⁻¹ of a positive definite M, or `None` if it is not (numerically) definite.
fn logdet_trace(m: &DMatrix<f64>) -> Option<(f64, f64)> {
    let chol = m.clone().cholesky()?;
    let l = chol.l();
    let logdet = 2.0 * l.diagonal().iter().map(|d| d.ln()).sum::<f64>();
    let inv = chol.inverse();
    // A nearly singular M passes Cholesky with a huge inverse; call it singular past 1e12.
    let cond_guard = inv.trace() * m.trace() / (m.nrows() as f64).powi(2);
    (logdet.is_finite() && cond_guard < 1e12).then(|| (logdet, inv.trace()))
}

/// The candidates' scaled rows, origin, radius, total information and its log det and tr M⁻¹.
struct Prepared {
    rows: Vec<DMatrix<f64>>,
    origin: Vec3,
    radius: f64,
    all: DMatrix<f64>,
    logdet_all: f64,
    trace_all: f64,
}

fn prepare(placements: &[Placement], lmax: usize, origin: Option<Vec3>) -> Result<Prepared, Error> {
    let basis = Basis::new(lmax)?;
    let n = basis.len();
    let readings: Vec<Vec3> = placements
        .iter()
        .flat_map(|p| p.readings.iter().map(|r| r.0))
        .collect();
    if readings.is_empty() {
        return Err(Error::NotEnoughData(
            "the candidate placements have no readings".into(),
        ));
    }
    let origin = origin.unwrap_or_else(|| crate::model::mean(&readings));
    let radius = readings
        .iter()
        .map(|r| (r - origin).norm())
        .fold(0.0, f64::max);
    if radius <= 0.0 {
        return Err(Error::NotEnoughData(
            "every candidate reading is at the origin".into(),
        ));
    }
    let rows = rows(placements, &basis, &origin, radius);
    let all: DMatrix<f64> = rows
        .iter()
        .map(|p| p.transpose() * p)
        .fold(DMatrix::zeros(n, n), |a, b| a + b);
    let (logdet_all, trace_all) = logdet_trace(&all).ok_or_else(|| {
        Error::NotEnoughData(format!(
            "even all {} candidate placements cannot determine the {n} coefficients of lmax {lmax}: \
             add candidates that cover the volume, or lower lmax",
            placements.len(),
        ))
    })?;
    Ok(Prepared {
        rows,
        origin,
        radius,
        all,
        logdet_all,
        trace_all,
    })
}

impl Prepared {
    /// (d_ratio, a_ratio) of the information `m` against all candidates.
    fn ratios(&self, m: &DMatrix<f64>) -> (f64, f64) {
        let n = m.nrows() as f64;
        match logdet_trace(m) {
            Some((ld, tr)) => (((ld - self.logdet_all) / n).exp(), tr / self.trace_all),
            None => (0.0, f64::INFINITY),
        }
    }
}

/// (d_ratio, a_ratio) of the placements `subset` (indices into `placements`) against all of them.
pub fn ratios(
    placements: &[Placement],
    subset: &[usize],
    lmax: usize,
    origin: Option<Vec3>,
) -> Result<(f64, f64), Error> {
    let prep = prepare(placements, lmax, origin)?;
    let n = prep.all.nrows();
    let m = subset
        .iter()
        .map(|&i| prep.rows[i].transpose() * &prep.rows[i])
        .fold(DMatrix::zeros(n, n), |a, b| a + b);
    Ok(prep.ratios(&m))
}

/// Chooses `params.count` of `placements` greedily (module docs).
pub fn choose(placements: &[Placement], params: &MappingParams) -> Result<MappingDesign, Error> {
    if params.count == 0 || params.count > placements.len() {
        return Err(Error::InvalidOption(format!(
            "cannot choose {} of {} candidate placements; ask for 1..={}",
            params.count,
            placements.len(),
            placements.len()
        )));
    }
    let prep = prepare(placements, params.lmax, params.origin)?;
    let (origin, radius) = (prep.origin, prep.radius);
    let s = &prep.rows;
    let m_all = &prep.all;
    let n = m_all.nrows();
    let gram = |p: &DMatrix<f64>| p.transpose() * p;
    let delta = 1e-9 * m_all.trace() / n as f64;
    let mut m = DMatrix::<f64>::identity(n, n) * delta;
    let mut real = DMatrix::<f64>::zeros(n, n);
    let mut taken = vec![false; placements.len()];
    let mut design = MappingDesign {
        chosen: Vec::new(),
        d_ratio: Vec::new(),
        a_ratio: Vec::new(),
        coefficients: n,
        origin,
        radius,
    };
    for _ in 0..params.count {
        let chol = m
            .clone()
            .cholesky()
            .ok_or_else(|| Error::Numerical("the information matrix lost definiteness".into()))?;
        let mut best: Option<(usize, f64)> = None;
        for (p, sp) in s.iter().enumerate() {
            if taken[p] {
                continue;
            }
            let x = chol
                .l()
                .solve_lower_triangular(&sp.transpose())
                .expect("L is triangular, nonzero diagonal");
            let k = DMatrix::<f64>::identity(sp.nrows(), sp.nrows()) + x.transpose() * &x;
            let gain = match params.criterion {
                Criterion::D => k.clone().cholesky().map_or(f64::NEG_INFINITY, |c| {
                    2.0 * c.l().diagonal().iter().map(|d| d.ln()).sum::<f64>()
                }),
                Criterion::A => {
                    let y = chol
                        .l()
                        .tr_solve_lower_triangular(&x)
                        .expect("L is triangular");
                    match k.try_inverse() {
                        Some(ki) => (ki * (y.transpose() * y)).trace(),
                        None => f64::NEG_INFINITY,
                    }
                }
            };
            if best.is_none_or(|(_, g)| gain > g) {
                best = Some((p, gain));
            }
        }
        let (p, _) = best.expect("count <= candidates");
        taken[p] = true;
        let g = gram(&s[p]);
        m += &g;
        real += &g;
        design.chosen.push(p);
        let (d, a) = prep.ratios(&real);
        design.d_ratio.push(d);
        design.a_ratio.push(a);
    }
    Ok(design)
}

/// The readings of `mapping` that belong to the chosen placements (by name), in file order.
pub fn subset(mapping: &Mapping, placements: &[Placement], chosen: &[usize]) -> Mapping {
    let names: std::collections::HashSet<&str> = chosen
        .iter()
        .map(|&i| placements[i].name.as_str())
        .collect();
    let of = placements_of(mapping);
    let keep: Vec<usize> = (0..mapping.positions.len())
        .filter(|&k| {
            let name = match &mapping.placements {
                Some(p) => p[k].as_str(),
                None => of[k].name.as_str(),
            };
            names.contains(name)
        })
        .collect();
    mapping.readings(&keep)
}
