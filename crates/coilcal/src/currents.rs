//! Excitation design: coil currents that make chosen low-order VSH fields (Eq. 7).
//!
//! With B the coefficient matrix of the coils (coefficients × coils, per ampere), the currents that best
//! make a wanted coefficient vector β̃ are i = B⁺β̃ (Eq. 7). The least squares are weighted by the field
//! energy inside the reference ball of radius R: row (l, m) of B and β̃ is multiplied by R^{l−1}, so
//! the residual minimised is the field error energy in the mapped volume rather than an error in
//! coefficients whose scale depends on the unit of length (the regular VSH are orthogonal over the
//! ball, see [`crate::vsh`]).
//!
//! Each design is then scaled so that its largest field magnitude over the mapped volume equals the
//! requested peak. |B|² is subharmonic, so over a ball it peaks on the boundary sphere, which is sampled
//! by a Fibonacci lattice; or the largest value is taken over given points (the mapping's).
//!
//! Reported per design: purity, the share of its field energy in the wanted component; the largest
//! current; and for the coil set, the condition number of the scaled B.

use nalgebra::{DMatrix, DVector};

use crate::model::{energy_per_degree, Model};
use crate::vsh;
use crate::{Error, Refused, Vec3};

/// One designed excitation.
#[derive(Clone, Debug)]
pub struct Design {
    /// `vsh_l{l}_m{m}`.
    pub name: String,
    /// The wanted component.
    pub l: usize,
    /// The wanted component's order.
    pub m: i32,
    /// Current per coil (A).
    pub currents: Vec<f64>,
    /// Share of the field energy in the wanted component (0..1).
    pub purity: f64,
    /// Largest |current| (A).
    pub max_current: f64,
    /// Largest |B| over the evaluation points after scaling (T): the requested peak.
    pub peak_field: f64,
}

/// The designs and the coil set's condition.
#[derive(Clone, Debug)]
pub struct CurrentsReport {
    /// Condition number of the energy-scaled coefficient matrix B.
    pub condition: f64,
    /// One design per requested component.
    pub designs: Vec<Design>,
}

impl CurrentsReport {
    /// The designs as the `excitations.tsv` record for the model's `coils`, every current multiplied
    /// by `scale` (the field is linear in the currents: 0.04 turns a 12.5 nT design into 0.5 nT).
    pub fn excitations(&self, coils: &[String], scale: f64) -> crate::types::Excitations {
        crate::types::Excitations {
            names: self.designs.iter().map(|d| d.name.clone()).collect(),
            coils: coils.to_vec(),
            currents: self
                .designs
                .iter()
                .map(|d| d.currents.iter().map(|i| i * scale).collect())
                .collect(),
        }
    }
}

/// Options of [`design`].
#[derive(Clone, Debug)]
pub struct CurrentsParams {
    /// Wanted components (l, m).
    pub components: Vec<(usize, i32)>,
    /// Largest field magnitude over the evaluation points (T); the paper used 12.5 nT for the fluxgate.
    pub peak: f64,
    /// Reject designs needing more than this current in any coil (A).
    pub max_current: Option<f64>,
}

/// The name of the excitation designed for (l, m).
pub fn excitation_name(l: usize, m: i32) -> String {
    format!("vsh_l{l}_m{m}")
}

/// Parses a component list: `l1`, `l2` (whole degrees) and `l:m` pairs, comma-separated,
/// e.g. `l1,l2` (the default: 3 homogeneous and 5 gradient fields) or `1:-1,2:0`.
pub fn parse_components(text: &str, lmax: usize) -> Result<Vec<(usize, i32)>, Error> {
    let bad = |item: &str, why: &str| {
        Error::InvalidOption(format!(
            "component `{item}` in `{text}`: {why}; write degrees as `l1,l2` or pairs as `1:-1,2:0`"
        ))
    };
    let mut out = Vec::new();
    for item in text.split(',').map(str::trim).filter(|s| !s.is_empty()) {
        if let Some(l) = item.strip_prefix('l') {
            let l: usize = l.parse().map_err(|_| bad(item, "not a degree"))?;
            if l == 0 || l > lmax {
                return Err(bad(
                    item,
                    &format!("degree must be 1..={lmax} (the model's lmax)"),
                ));
            }
            out.extend((-(l as i32)..=l as i32).map(|m| (l, m)));
        } else if let Some((l, m)) = item.split_once(':') {
            let l: usize = l
                .trim()
                .parse()
                .map_err(|_| bad(item, "degree is not a number"))?;
            let m: i32 = m
                .trim()
                .parse()
                .map_err(|_| bad(item, "order is not a number"))?;
            if l == 0 || l > lmax || m.unsigned_abs() as usize > l {
                return Err(bad(item, &format!("need 1 <= l <= {lmax} and |m| <= l")));
            }
            out.push((l, m));
        } else {
            return Err(bad(item, "not understood"));
        }
    }
    if out.is_empty() {
        return Err(Error::InvalidOption(format!("no components in `{text}`")));
    }
    let mut seen = std::collections::HashSet::new();
    if let Some(dup) = out.iter().find(|c| !seen.insert(**c)) {
        return Err(Error::InvalidOption(format!(
            "component l={} m={} is listed twice in `{text}`",
            dup.0, dup.1
        )));
    }
    Ok(out)
}

/// `n` points on the sphere of radius `radius` about `centre` (Fibonacci lattice).
pub fn sphere_points(centre: &Vec3, radius: f64, n: usize) -> Vec<Vec3> {
    let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
    (0..n)
        .map(|i| {
            let z = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
            let rho = (1.0 - z * z).sqrt();
            let phi = golden * i as f64;
            centre + Vec3::new(rho * phi.cos(), rho * phi.sin(), z) * radius
        })
        .collect()
}

/// Designs one excitation per component (Eq. 7); `points` are where the peak field is evaluated
/// (the mapping's positions, or [`sphere_points`] on the reference sphere).
///
/// # Errors
/// [`Refused::PeakNotPositive`], [`Refused::MaxCurrentNotPositive`]; [`Refused::OverCurrent`] for
/// designs that need more than [`CurrentsParams::max_current`] in some coil (with the largest peak
/// that keeps within it); [`Error::InvalidOption`] for no points or a component above the model's
/// degree; [`Error::Unidentifiable`] for a component the coils cannot make.
pub fn design(
    model: &Model,
    points: &[Vec3],
    params: &CurrentsParams,
) -> Result<CurrentsReport, Error> {
    if !(params.peak > 0.0 && params.peak.is_finite()) {
        return Err(Refused::PeakNotPositive { given: params.peak }.into());
    }
    if points.is_empty() {
        return Err(Error::InvalidOption(
            "no points to evaluate the peak field at".into(),
        ));
    }
    if let Some(limit) = params.max_current {
        if limit.is_nan() || limit <= 0.0 {
            return Err(Refused::MaxCurrentNotPositive { given: limit }.into());
        }
    }
    let lmax = model.lmax();
    let n = vsh::n_coeffs(lmax);
    let radius = model.reference_radius;
    let weight: Vec<f64> = (0..n)
        .map(|k| radius.powi(vsh::degree_order(k).0 as i32 - 1))
        .collect();
    let mut scaled = model.coefficients.clone();
    for (k, w) in weight.iter().enumerate() {
        scaled.row_mut(k).scale_mut(*w);
    }
    let svd = scaled.clone().svd(true, true);
    let sv = &svd.singular_values;
    let condition = sv.max() / sv.min();
    let mut designs = Vec::new();
    for &(l, m) in &params.components {
        if l > lmax {
            return Err(Error::InvalidOption(format!(
                "component l={l} is above the model's lmax {lmax}"
            )));
        }
        let k = vsh::index(l, m);
        let mut target = DVector::zeros(n);
        target[k] = weight[k];
        let currents = svd
            .solve(&target, sv.max() * 1e-12)
            .map_err(|e| Error::Numerical(format!("Eq. 7 solve failed: {e}")))?;
        let beta = &model.coefficients * &currents;
        let peak_unscaled = points
            .iter()
            .map(|p| model.field(beta.as_slice(), p).norm())
            .fold(0.0, f64::max);
        if peak_unscaled <= 0.0 || !peak_unscaled.is_finite() {
            return Err(Error::Unidentifiable(format!(
                "the coils cannot make {}",
                vsh::component_name(l, m)
            )));
        }
        let s = params.peak / peak_unscaled;
        let currents: Vec<f64> = currents.iter().map(|i| i * s).collect();
        let energy = energy_per_degree(beta.as_slice(), lmax, radius, false);
        let total: f64 = energy.iter().sum();
        let purity = beta[k] * beta[k] * radius.powi(2 * l as i32 + 1) / total;
        let max_current = currents.iter().fold(0.0f64, |a, i| a.max(i.abs()));
        designs.push(Design {
            name: excitation_name(l, m),
            l,
            m,
            currents,
            purity,
            max_current,
            peak_field: params.peak,
        });
    }
    if let Some(limit) = params.max_current {
        let over: Vec<(String, f64)> = designs
            .iter()
            .filter(|d| d.max_current > limit)
            .map(|d| (d.name.clone(), d.max_current))
            .collect();
        if !over.is_empty() {
            let worst = over.iter().map(|(_, i)| *i).fold(0.0, f64::max);
            return Err(Refused::OverCurrent {
                over,
                of: designs.len(),
                limit,
                peak_within_limit: params.peak * limit / worst,
            }
            .into());
        }
    }
    Ok(CurrentsReport { condition, designs })
}

/// The coefficient matrix of the designs (coefficients × designs), for tests and reports.
pub fn realized_coefficients(model: &Model, designs: &[Design]) -> DMatrix<f64> {
    let cols: Vec<DVector<f64>> = designs
        .iter()
        .map(|d| model.coefficients_for(&d.currents))
        .collect();
    DMatrix::from_columns(&cols)
}
