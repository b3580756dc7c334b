//! A coarse search for the start of the fit, for models without the homogeneous and gradient parts
//! that the closed form of Eqs. 5–6 needs (geometric models, [`crate::field`]).
//!
//! The model's region (the ball of radius R about its centre, [`CoilField::centre`] and
//! [`CoilField::scale`]) is covered by a cubic lattice of spacing h = `step`·R ([`Grid`]); at each
//! lattice point r the response model y_ce = **g**_c · B_e(r) is linear in the gains, so each channel's
//! best gain and residual follow from its 3 × 3 normal equations,
//!
//! A_c = Σ_e w_ce² B_e B_eᵀ,   b_c = Σ_e w_ce² y_ce B_e,   **g**_c = A_c⁻¹ b_c,
//! S(r) = Σ_c (Σ_e w_ce² y_ce² − b_cᵀ **g**_c),
//!
//! with the fit's weights (`GroupData`). The starts are the `starts` lattice points of lowest
//! S(r) at least 2h apart, best first; the fit runs from each and keeps the lowest minimum
//! ([`super::calibrate`]). The term fields at the lattice points are computed once for all groups,
//! when a group first needs them ([`LazyGrid`]).
//!
//! ## The global start
//!
//! The fit of a geometric model from a nominal geometry far from the truth can end in a distant
//! local minimum: near small coils the field changes direction within a few centimetres, so the
//! residual has several valleys. Where the fit from the nominal geometry fails the chi-square test
//! of its residual against the noise and the model's error (the test that also decides its status,
//! [`super::CalibrateParams::residual_test_p`]), or where the noise is not known and no test can be
//! made, the fit also runs from the search's starts over the whole region and keeps the lowest
//! minimum. A fit that passes costs nothing more.

use crate::field::CoilField;
use crate::{Mat3, Vec3};

use super::GroupData;

/// Options of the coarse search.
#[derive(Clone, Debug)]
pub struct SearchParams {
    /// Lattice spacing as a fraction of the model's scale R.
    pub step: f64,
    /// How many of the best lattice points (at least two spacings apart) the fit starts from.
    pub starts: usize,
}

impl Default for SearchParams {
    fn default() -> Self {
        SearchParams {
            step: 0.1,
            starts: 3,
        }
    }
}

/// The [`Grid`] of a model, built when a group first asks for it and shared by every group.
pub struct LazyGrid<'a> {
    model: &'a dyn CoilField,
    params: SearchParams,
    grid: std::sync::OnceLock<Grid>,
}

impl<'a> LazyGrid<'a> {
    /// The grid of `model` with `params`, not built yet.
    pub fn new(model: &'a dyn CoilField, params: &SearchParams) -> Self {
        LazyGrid {
            model,
            params: params.clone(),
            grid: std::sync::OnceLock::new(),
        }
    }

    /// The grid, built on the first call.
    pub fn get(&self) -> &Grid {
        self.grid
            .get_or_init(|| Grid::new(self.model, &self.params))
    }
}

/// The lattice and the model's term fields at its points.
pub struct Grid {
    points: Vec<Vec3>,
    /// Per point, the K term fields (T per unit term), point after point.
    fields: Vec<Vec3>,
    terms: usize,
    spacing: f64,
}

impl Grid {
    /// The lattice over `model`'s region and the term fields at its points (points where a field is not
    /// finite, on a wire, are left out).
    pub fn new(model: &dyn CoilField, params: &SearchParams) -> Self {
        use rayon::prelude::*;
        let (centre, radius) = (model.centre(), model.scale());
        let h = (params.step.clamp(1e-3, 1.0)) * radius;
        let n = (radius / h).floor() as i64;
        let mut lattice = Vec::new();
        for i in -n..=n {
            for j in -n..=n {
                for k in -n..=n {
                    let d = Vec3::new(i as f64, j as f64, k as f64) * h;
                    if d.norm() <= radius {
                        lattice.push(centre + d);
                    }
                }
            }
        }
        let terms = model.terms();
        let evaluated: Vec<(Vec3, Vec<Vec3>)> = lattice
            .par_iter()
            .filter_map(|p| {
                let (mut w, mut j) = (vec![Vec3::zeros(); terms], vec![Mat3::zeros(); terms]);
                model.term_fields_and_jacobians(p, &mut w, &mut j);
                w.iter()
                    .all(|v| v.iter().all(|x| x.is_finite()))
                    .then_some((*p, w))
            })
            .collect();
        let mut points = Vec::with_capacity(evaluated.len());
        let mut fields = Vec::with_capacity(evaluated.len() * terms);
        for (p, w) in evaluated {
            points.push(p);
            fields.extend(w);
        }
        Grid {
            points,
            fields,
            terms,
            spacing: h,
        }
    }

    /// Number of lattice points.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// Whether the lattice is empty.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }
}

/// The best starts (position, gains per channel) for the group `data` of `channels` channels: up to
/// `starts` lattice points of lowest S(r), at least two spacings apart, best first.
pub(crate) fn starts(
    grid: &Grid,
    data: &GroupData,
    channels: usize,
    starts: usize,
) -> Vec<(Vec3, Vec<Vec3>)> {
    let k = grid.terms;
    let rows = data.row_excitation.len();
    let mut b = vec![Vec3::zeros(); rows];
    let mut scored: Vec<(f64, usize, Vec<Vec3>)> = Vec::new();
    for (p, w) in grid.fields.chunks(k).enumerate() {
        for (row, out) in b.iter_mut().enumerate() {
            let t = &data.table[row * k..(row + 1) * k];
            *out = w.iter().zip(t).map(|(w, t)| w * *t).sum();
        }
        let mut a = vec![Mat3::zeros(); channels];
        let mut rhs = vec![Vec3::zeros(); channels];
        let mut yy = vec![0.0; channels];
        for o in &data.observations {
            let w2 = o.weight * o.weight;
            let f = &b[o.excitation];
            a[o.channel] += f * f.transpose() * w2;
            rhs[o.channel] += f * (w2 * o.y);
            yy[o.channel] += w2 * o.y * o.y;
        }
        let mut cost = 0.0;
        let mut gains = Vec::with_capacity(channels);
        for c in 0..channels {
            let Some(g) = a[c].try_inverse().map(|inv| inv * rhs[c]) else {
                cost = f64::INFINITY;
                break;
            };
            cost += (yy[c] - rhs[c].dot(&g)).max(0.0);
            gains.push(g);
        }
        if cost.is_finite() && gains.iter().all(|g| g.norm() > 0.0) {
            scored.push((cost, p, gains));
        }
    }
    scored.sort_by(|x, y| x.0.total_cmp(&y.0));
    let mut out: Vec<(Vec3, Vec<Vec3>)> = Vec::new();
    for (_, p, gains) in scored {
        let r = grid.points[p];
        if out
            .iter()
            .all(|(q, _)| (q - r).norm() >= 2.0 * grid.spacing - 1e-12)
        {
            out.push((r, gains));
            if out.len() >= starts.max(1) {
                break;
            }
        }
    }
    out
}
