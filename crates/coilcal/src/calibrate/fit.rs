//! The full nonlinear fit of Eq. 2 by Levenberg–Marquardt, with the analytic Jacobian, and the
//! covariance of its estimates.
//!
//! A group of channels c = 1..C shares the position r; channel c has the vector gain **g**_c. The
//! weighted residuals are
//!
//! ρ_ce = w_ce (y_ce − **g**_c · B_e(r)),   B_e(r) = Σ_k t_ek f_k(r),
//!
//! with t_e the excitation's terms in the model's linear representation ([`crate::field`]): for a VSH
//! model its coefficients β_e and f_k = w_k(· − o) the basis, for a geometric model its currents and
//! f_k the coils' Biot–Savart fields.
//!
//! with w_ce = 1/σ_ce when standard errors are known and otherwise 1/RMS of the channel's responses of
//! the same kind (single coils in V/A, designed excitations in V), so that a relative noise common to
//! all responses gives weighted residuals of one variance. The derivatives are ∂ρ_ce/∂**g**_c =
//! −w_ce B_e(r) and ∂ρ_ce/∂r = −w_ce J_e(r)ᵀ **g**_c, where J_e = ∇B_e is symmetric (it is the Hessian of
//! the scalar potential). The solver works in scaled parameters, r = o + R·p_r and **g**_c = s_c·p_c (o, R
//! the model's centre and scale, [`CoilField::centre`] and [`CoilField::scale`]: a VSH model's origin
//! and reference radius; s_c the size of the start gain), so that every parameter is O(1).
//!
//! ## The designed excitations' tilt (`GroupProblem::with_tilt`)
//!
//! A sensor's designed-excitation responses may come from another session than its single-coil
//! ones, in which its effective axis differs: an OPM's cross-axis projection error in the shield's
//! residual field reads a + ε b (ε = B₀/Γ · cos φ, redrawn per session), a vector of magnitude
//! √(1 + ε²) — a linear tilt, not a rotation. With the tilt, the rows of the designed excitations
//! (`TiltSpec::rows`) read along **g**_c + **t**_c,
//!
//! ρ_ce = w_ce (y_ce − (**g**_c + **t**_c) · B_e(r)),   **t**_c = s_c (u_c1 **b**_c1 + u_c2 **b**_c2),
//!
//! **b**_c1, **b**_c2 fixed unit tangents ⊥ the start axis (`TiltSpec::new`), and the single-coil
//! rows along **g**_c; the position is common. The parameters are [p_r, p_1 … p_C, u_1 … u_C] (the
//! 2C tilt parameters last, so that a covariance's position and gain blocks stay where they are), with
//! ∂ρ_ce/∂u_ck = −w_ce s_c **b**_ck · B_e(r) on the tilted rows, and ∂ρ_ce/∂r = −w_ce J_eᵀ(**g**_c + **t**_c)
//! there. The reported gain **g**_c is the single-coil session's. With `TiltSpec::gain` the tilt has
//! a third part s_c u_c3 **n**_c along the start axis **n**_c = **b**_c1 × **b**_c2: the designed rows'
//! reading vector is then free (3 parameters), for a sensor whose gain also differs between the
//! sessions — and, for the cross-axis reading, because the single-coil session's axis a + ε₃b is not
//! ⊥ the tilt (ε₄ − ε₃)b: its part along ĝ, (ε₄ − ε₃)ε₃/√(1 + ε₃²), is a gain change of about 2 %
//! at 6.6° RMS. Without a tilt the problem is the one above, unchanged.
//!
//! ## Uncertainty (`GroupProblem::uncertainty`)
//!
//! With J the Jacobian of ρ at the estimate, A = (JᵀJ)⁻¹Jᵀ and H = JA, the covariance of the
//! parameters is the sandwich Σ = k · A Ω Aᵀ, Ω the covariance of ρ:
//!
//! - noise: I for known σ; otherwise diag(σ̂²_b), residual-scaled per block b of responses that
//!   share a noise level: a channel's responses of one kind (single coils, designed excitations),
//!   weighted alike (1/RMS of the kind), whose noise in those units need not be the other kinds' or
//!   the other channels' (a sensor's noise is not proportional to its responses' size). With the
//!   leverages h_ii = (JA)_ii, σ̂²_b = Σ_b ρ² / Σ_b (1 − h_ii), unbiased for white noise of one level
//!   per block, so that Σ_b σ̂²_b (1 − h_ii) = ρᵀρ. A block of fewer than [`MIN_BLOCK_DOF`] degrees
//!   of freedom takes the group's σ̂² = ρᵀρ/(n − p);
//! - model error (when the model has [`ModelError`]: a VSH model fitted by this version; a geometric
//!   model has none, and its uncertainty is the noise term with the inflation k below): Ω_m = L Lᵀ with
//!   L[(c, e), (k, j)] = w_ce u_ek (Vᵀ **g**_ce)_j (**g**_ce the vector gain row e reads with: **g**_c, or
//!   **g**_c + **t**_c on a tilted row), u_e = Uᵀ i_e (C = U Uᵀ, i_e the excitation's coil
//!   currents) and Γ = V Vᵀ the spatial factor τ I₃ + W G Wᵀ at r, so that
//!   Cov(δy_ae, δy_be') = (i_eᵀ C i_e') **g**_aᵀ Γ **g**_b;
//! - k = max(1, ρᵀρ / E(ρᵀρ)), E(ρᵀρ) = tr((I − H) Ω (I − H)): the chi-square test of the fit against
//!   its prediction, inflating when it fails (no test when n = p).
//!
//! Per channel, Σρ² over its prediction is its misfit ([`Uncertainty::misfit`]), and
//! [`standard_deviations`] turns Σ into the `sd_pos`, `sd_angle`, `sd_gain` of calibration.tsv.

use std::borrow::Cow;

use levenberg_marquardt::LeastSquaresProblem;
use nalgebra::storage::Owned;
use nalgebra::{DMatrix, DVector, Dyn};

use crate::damped::{converged, solver, LmParams};
use crate::field::CoilField;
use crate::model::ModelError;
use crate::vsh::HESSIAN_PAIRS;
use crate::{Mat3, Vec3};

/// Relative singular value below which a direction of the fit's Jacobian counts as lost.
pub const RANK_TOL: f64 = 1e-9;

/// The fewest degrees of freedom, Σ (1 − h_ii), from which a block of responses gets its own noise
/// level without known noise (`GroupProblem::noise_levels`); fewer take the group's.
pub const MIN_BLOCK_DOF: f64 = 2.0;

/// One observation: channel (within the group), excitation (within the group's table), response, weight.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Observation {
    /// Channel index within the group.
    pub channel: usize,
    /// Row of the group's excitation table.
    pub excitation: usize,
    /// The response (V or V/A).
    pub y: f64,
    /// Weight w = 1/σ.
    pub weight: f64,
}

/// Which rows of a group's table read along a tilted gain, and each channel's tilt directions
/// (`GroupProblem::with_tilt`, module doc).
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct TiltSpec {
    /// Per row of the group's excitation table: whether it reads along **g**_c + **t**_c.
    pub rows: Vec<bool>,
    /// Per channel: the unit tangents **b**_c1, **b**_c2 that span its tilt.
    pub basis: Vec<[Vec3; 2]>,
    /// Whether the tilt also has a part along **n**_c = **b**_c1 × **b**_c2 (the start axis): a
    /// change of the designed rows' gain, a third parameter per channel.
    pub gain: bool,
}

impl TiltSpec {
    /// The tilt of `rows` with each channel's tangents ⊥ its start gain (`gains`, one per channel).
    pub fn new(rows: Vec<bool>, gains: &[Vec3]) -> Self {
        TiltSpec {
            rows,
            basis: gains.iter().map(tangents).collect(),
            gain: false,
        }
    }

    /// Parameters per channel: 2, or 3 with `TiltSpec::gain`.
    pub fn per_channel(&self) -> usize {
        2 + usize::from(self.gain)
    }

    /// The unit directions of channel `c`'s tilt: **b**_c1, **b**_c2 (and **n**_c with a gain part).
    pub fn directions(&self, c: usize) -> Vec<Vec3> {
        let [b1, b2] = self.basis[c];
        let mut d = vec![b1, b2];
        if self.gain {
            d.push(b1.cross(&b2));
        }
        d
    }
}

/// Two unit vectors orthogonal to each other and to `v` (any non-zero vector): the first is the
/// normalised cross product of v with the coordinate axis least aligned with it.
pub fn tangents(v: &Vec3) -> [Vec3; 2] {
    let n = v.normalize();
    let k = (0..3)
        .min_by(|&a, &b| n[a].abs().total_cmp(&n[b].abs()))
        .expect("three axes");
    let mut e = Vec3::zeros();
    e[k] = 1.0;
    let b1 = n.cross(&e).normalize();
    [b1, n.cross(&b1)]
}

/// A group's fitting problem.
pub(crate) struct GroupProblem<'a> {
    model: &'a dyn CoilField,
    origin: Vec3,
    radius: f64,
    /// Excitation table: per row the excitation's terms, `excitations × model.terms()`, and its
    /// single-term rows (owned, or borrowed where one table serves many problems: tracking's).
    table: Cow<'a, Table>,
    /// Per term: its field (3) and the upper triangle of its Jacobian (6) at r.
    block: DMatrix<f64>,
    /// `table · block`: per excitation, B_e and the upper triangle of J_e.
    product: DMatrix<f64>,
    observations: &'a [Observation],
    gain_scale: Vec<f64>,
    p: DVector<f64>,
    fields: Vec<Vec3>,
    jacobians: Vec<Mat3>,
    w: Vec<Vec3>,
    j: Vec<Mat3>,
    /// The designed excitations' tilt, if fitted (module doc).
    tilt: Option<&'a TiltSpec>,
}

/// A group's excitation table as [`GroupProblem`] multiplies it: per row the excitation's terms
/// (`excitations × model.terms()`), and per row its one non-zero term (k, t_ek) where every row has
/// one (single coils of a geometric model) and the product takes the matrix-multiply path
/// (`single_terms`).
#[derive(Clone, Debug)]
pub(crate) struct Table {
    matrix: DMatrix<f64>,
    single: Option<Vec<(usize, f64)>>,
}

impl Table {
    /// The table of `rows` (the terms of each row's excitation, row after row) for a model of
    /// `terms` terms.
    pub fn new(rows: &[f64], terms: usize) -> Self {
        let matrix = DMatrix::from_row_slice(rows.len() / terms, terms, rows);
        let single = single_terms(&matrix);
        Table { matrix, single }
    }
}

impl<'a> GroupProblem<'a> {
    /// A problem from its start position and start gains; `table` holds the terms of each row's
    /// excitation ([`CoilField::terms_for`]), row after row.
    pub fn new(
        model: &'a dyn CoilField,
        table: &'a [f64],
        observations: &'a [Observation],
        position: Vec3,
        gains: &[Vec3],
    ) -> Self {
        let table = Cow::Owned(Table::new(table, model.terms()));
        Self::build(model, table, observations, position, gains, None)
    }

    /// As `GroupProblem::new` with the table built once ([`Table::new`]), for one that serves many
    /// problems.
    pub fn with_table(
        model: &'a dyn CoilField,
        table: &'a Table,
        observations: &'a [Observation],
        position: Vec3,
        gains: &[Vec3],
    ) -> Self {
        Self::build(
            model,
            Cow::Borrowed(table),
            observations,
            position,
            gains,
            None,
        )
    }

    /// As `GroupProblem::new`, with the rows `tilt.rows` read along **g**_c + **t**_c (module doc),
    /// starting from the tilts `tilts` (V/T, one per channel; their parts outside the span of
    /// `tilt.basis` are dropped).
    pub fn with_tilt(
        model: &'a dyn CoilField,
        table: &'a [f64],
        observations: &'a [Observation],
        position: Vec3,
        gains: &[Vec3],
        tilt: &'a TiltSpec,
        tilts: &[Vec3],
    ) -> Self {
        let table = Cow::Owned(Table::new(table, model.terms()));
        let mut problem = Self::build(model, table, observations, position, gains, Some(tilt));
        let mut p = problem.p.clone();
        let off = 3 + 3 * gains.len();
        let k = tilt.per_channel();
        for (c, t) in tilts.iter().enumerate() {
            for (j, b) in tilt.directions(c).iter().enumerate() {
                p[off + k * c + j] = t.dot(b) / problem.gain_scale[c];
            }
        }
        problem.set_params(&p);
        problem
    }

    fn build(
        model: &'a dyn CoilField,
        table: Cow<'a, Table>,
        observations: &'a [Observation],
        position: Vec3,
        gains: &[Vec3],
        tilt: Option<&'a TiltSpec>,
    ) -> Self {
        let (origin, radius) = (model.centre(), model.scale());
        let k = model.terms();
        let n_exc = table.matrix.nrows();
        let gain_scale: Vec<f64> = gains
            .iter()
            .map(|g| g.norm().max(f64::MIN_POSITIVE))
            .collect();
        let tilted = tilt.map_or(0, |t| t.per_channel() * gains.len());
        let mut p = DVector::zeros(3 + 3 * gains.len() + tilted);
        let rel = (position - origin) / radius;
        p.fixed_rows_mut::<3>(0).copy_from(&rel);
        for (c, g) in gains.iter().enumerate() {
            p.fixed_rows_mut::<3>(3 + 3 * c)
                .copy_from(&(g / gain_scale[c]));
        }
        let mut problem = GroupProblem {
            model,
            origin,
            radius,
            table,
            block: DMatrix::zeros(k, 9),
            product: DMatrix::zeros(n_exc, 9),
            observations,
            gain_scale,
            p: p.clone(),
            fields: vec![Vec3::zeros(); n_exc],
            jacobians: vec![Mat3::zeros(); n_exc],
            w: vec![Vec3::zeros(); k],
            j: vec![Mat3::zeros(); k],
            tilt,
        };
        problem.set_params(&p);
        problem
    }

    /// Current position (m).
    pub fn position(&self) -> Vec3 {
        self.origin + self.p.fixed_rows::<3>(0) * self.radius
    }

    /// The number of channels of the group.
    pub fn channels(&self) -> usize {
        self.gain_scale.len()
    }

    /// Current vector gain of channel `c` (V/T).
    pub fn gain(&self, c: usize) -> Vec3 {
        self.p.fixed_rows::<3>(3 + 3 * c) * self.gain_scale[c]
    }

    /// The tilt **t**_c of channel `c`'s designed rows (V/T; zero without a tilt).
    pub fn tilt(&self, c: usize) -> Vec3 {
        match self.tilt {
            Some(spec) => {
                let off = 3 + 3 * self.gain_scale.len() + spec.per_channel() * c;
                let t: Vec3 = spec
                    .directions(c)
                    .iter()
                    .enumerate()
                    .map(|(j, b)| b * self.p[off + j])
                    .sum();
                t * self.gain_scale[c]
            }
            None => Vec3::zeros(),
        }
    }

    /// The designed excitations' tilt this problem fits, if any.
    pub fn tilt_spec(&self) -> Option<&'a TiltSpec> {
        self.tilt
    }

    /// The vector gain with which channel `c` reads row `row` of the table: **g**_c, or
    /// **g**_c + **t**_c on a tilted row.
    pub fn reading_gain(&self, c: usize, row: usize) -> Vec3 {
        match self.tilt {
            Some(spec) if spec.rows[row] => self.gain(c) + self.tilt(c),
            _ => self.gain(c),
        }
    }

    /// The vector gains the rows read with ("readers"), channels × 2: channel c's untilted rows read
    /// with **g**_c (reader c), its tilted rows with **g**_c + **t**_c (reader C + c; **g**_c again
    /// without a tilt). `GroupProblem::reader` names each observation's.
    pub(crate) fn readers(&self) -> Vec<Vec3> {
        let channels = self.gain_scale.len();
        (0..channels)
            .map(|c| self.gain(c))
            .chain((0..channels).map(|c| self.gain(c) + self.tilt(c)))
            .collect()
    }

    /// The index into `GroupProblem::readers` of the gain observation `o` reads with.
    pub(crate) fn reader(&self, o: &Observation) -> usize {
        let tilted = self.tilt.is_some_and(|s| s.rows[o.excitation]);
        o.channel + self.gain_scale.len() * usize::from(tilted)
    }

    /// Model prediction for observation `o` at the current parameters.
    pub fn predict(&self, o: &Observation) -> f64 {
        self.reading_gain(o.channel, o.excitation)
            .dot(&self.fields[o.excitation])
    }

    /// The rank of the fit's Jacobian at the current parameters (singular values above
    /// [`RANK_TOL`] times the largest, in scaled parameters) and the number of parameters.
    pub fn rank(&self) -> (usize, usize) {
        let p = self.p.len();
        let Some(jac) = self.jacobian().filter(|j| j.iter().all(|v| v.is_finite())) else {
            return (0, p);
        };
        let sv = jac.singular_values();
        let top = sv.max();
        if top.is_nan() || top <= 0.0 {
            return (0, p);
        }
        (sv.iter().filter(|s| **s > RANK_TOL * top).count(), p)
    }

    /// Factors turning scaled parameters into physical ones.
    pub(crate) fn units(&self) -> Vec<f64> {
        let mut d = vec![self.radius; 3];
        for s in &self.gain_scale {
            d.extend([*s; 3]);
        }
        if let Some(spec) = self.tilt {
            // The tilt's components along b_c1, b_c2 (and n_c) (V/T).
            for s in &self.gain_scale {
                d.extend(std::iter::repeat_n(*s, spec.per_channel()));
            }
        }
        d
    }

    /// The uncertainty of the estimate at the current parameters (the minimum): noise and model error
    /// propagated into the parameters, and each channel's residual against what they predict (see the
    /// module doc). `known_noise`: the weights are 1/σ of known standard errors; otherwise the noise
    /// level is estimated from the residual. `model_error`: the coils' error covariance and, per row of
    /// the group's excitation table, u_e = Uᵀ i_e with C = U Uᵀ ([`ModelErrorFactor`]).
    pub fn uncertainty(
        &self,
        known_noise: bool,
        model_error: Option<(&ModelError, &[&[f64]])>,
        channels: usize,
    ) -> Option<Uncertainty> {
        self.uncertainty_of(&self.projection()?, known_noise, model_error, channels)
    }

    /// [`Self::uncertainty`] from the projection `pr` at the current parameters.
    pub(crate) fn uncertainty_of(
        &self,
        pr: &Projection,
        known_noise: bool,
        model_error: Option<(&ModelError, &[&[f64]])>,
        channels: usize,
    ) -> Option<Uncertainty> {
        let (jac, rho, inv, a) = (&pr.jac, &pr.rho, &pr.inv, &pr.a);
        let n = self.observations.len();
        let p = self.p.len();
        // A = (JᵀJ)⁻¹Jᵀ maps residual perturbations to parameter changes; 1 − h_ii = diag(I − JA).
        let leverage: Vec<f64> = (0..n).map(|i| (jac.row(i) * a.column(i))[(0, 0)]).collect();
        let l = model_error.map(|(err, u)| self.model_error_rows(err, u));
        // Residuals the model error leaves: (I − H) L = L − J (A L).
        let (al, ql) = match &l {
            Some(l) => {
                let al = a * l;
                let ql = l - jac * &al;
                (Some(al), Some(ql))
            }
            None => (None, None),
        };
        let model_part = |i: usize| ql.as_ref().map_or(0.0, |q| q.row(i).norm_squared());
        let rss = rho.norm_squared();
        let noise = if known_noise {
            vec![1.0; n]
        } else {
            if n <= p {
                return None;
            }
            self.noise_levels(rho, &leverage)
        };
        let (mut chi2, mut expected) = (vec![0.0; channels], vec![0.0; channels]);
        for (i, o) in self.observations.iter().enumerate() {
            chi2[o.channel] += rho[i] * rho[i];
            expected[o.channel] += noise[i] * (1.0 - leverage[i]).max(0.0) + model_part(i);
        }
        let total_expected: f64 = expected.iter().sum();
        // With no degree of freedom left (n = p) the residual is zero whatever the data: no test.
        let testable = n > p && total_expected > 1e-12 * rss;
        let inflation = if testable {
            (rss / total_expected).max(1.0)
        } else {
            1.0
        };
        // A Ω Aᵀ with Ω = diag(noise): (JᵀJ)⁻¹ itself when every level is one.
        let mut cov = if known_noise {
            inv.clone()
        } else {
            let scaled = DMatrix::from_fn(p, n, |r, i| a[(r, i)] * noise[i].sqrt());
            &scaled * scaled.transpose()
        };
        if let Some(al) = &al {
            cov += al * al.transpose();
        }
        cov *= inflation;
        let d = self.units();
        Some(Uncertainty {
            covariance: DMatrix::from_fn(p, p, |i, j| cov[(i, j)] * d[i] * d[j]),
            chi2,
            expected,
            inflation,
            testable,
        })
    }
}

impl GroupProblem<'_> {
    /// Without known noise, each weighted residual's noise variance (module doc): the observations
    /// of one channel that share a weight (its responses of one kind, weighted alike by
    /// [`super::GroupData`]) share a noise level, σ̂²_b = Σ_b ρ² / Σ_b (1 − h_ii), h the leverages;
    /// a block with fewer than [`MIN_BLOCK_DOF`] degrees of freedom takes the level of all the
    /// group's residuals, ρᵀρ / (n − p).
    fn noise_levels(&self, rho: &DVector<f64>, leverage: &[f64]) -> Vec<f64> {
        let obs = self.observations;
        let pooled = rho.norm_squared() / (obs.len() - self.p.len()) as f64;
        let key = |o: &Observation| (o.channel, o.weight.to_bits());
        let mut blocks: Vec<((usize, u64), f64, f64)> = Vec::new();
        for (i, o) in obs.iter().enumerate() {
            let k = key(o);
            let at = match blocks.iter().position(|b| b.0 == k) {
                Some(at) => at,
                None => {
                    blocks.push((k, 0.0, 0.0));
                    blocks.len() - 1
                }
            };
            blocks[at].1 += rho[i] * rho[i];
            blocks[at].2 += (1.0 - leverage[i]).max(0.0);
        }
        obs.iter()
            .map(|o| {
                let (_, ss, d) = blocks.iter().find(|b| b.0 == key(o)).expect("every key");
                if *d >= MIN_BLOCK_DOF {
                    ss / d
                } else {
                    pooled
                }
            })
            .collect()
    }

    /// L with Ω_m = L Lᵀ the model error's covariance of the weighted residuals (module doc):
    /// L[i, (c, k)] = w_i u_{e_i, c} (Vᵀ g_{ch_i})_k, with Γ = V Vᵀ the spatial factor at r.
    fn model_error_rows(&self, err: &ModelError, u: &[&[f64]]) -> DMatrix<f64> {
        // Γ = V Vᵀ (rounding can leave Γ semi-definite).
        let gamma = err.spatial_factor(&self.w);
        let v = Mat3::from_iterator(
            psd_factor(DMatrix::from_iterator(3, 3, gamma.iter().copied()))
                .iter()
                .copied(),
        );
        let nc = u.first().map_or(0, |x| x.len());
        // Vᵀ of each reader's vector gain (the channels' untilted and tilted rows).
        let vg: Vec<Vec3> = self.readers().iter().map(|g| v.transpose() * g).collect();
        DMatrix::from_fn(self.observations.len(), 3 * nc, |i, j| {
            let o = &self.observations[i];
            o.weight * u[o.excitation][j / 3] * vg[self.reader(o)][j % 3]
        })
    }

    /// Ω_m = L Lᵀ (`GroupProblem::model_error_rows`) formed directly, n × n:
    /// Ω_m[i, j] = w_i w_j (u_{e_i} · u_{e_j}) (**g**_{c_i}ᵀ Γ **g**_{c_j}).
    pub(crate) fn model_error_covariance(&self, err: &ModelError, u: &[&[f64]]) -> DMatrix<f64> {
        self.model_error_covariance_of(err, &share_products(u))
    }

    /// [`Self::model_error_covariance`] from the rows' share products `uu` =
    /// [`share_products`]`(u)` (which do not change with the parameters).
    fn model_error_covariance_of(&self, err: &ModelError, uu: &DMatrix<f64>) -> DMatrix<f64> {
        let gamma = err.spatial_factor(&self.w);
        // The readers' vector gains (the channels' untilted and tilted rows).
        let g = self.readers();
        let gg = DMatrix::from_fn(g.len(), g.len(), |a, b| g[a].dot(&(gamma * g[b])));
        // Per observation its weight, excitation and reader, looked up once.
        let obs: Vec<(f64, usize, usize)> = self
            .observations
            .iter()
            .map(|o| (o.weight, o.excitation, self.reader(o)))
            .collect();
        let n = obs.len();
        let mut omega = DMatrix::zeros(n, n);
        if n == 0 {
            return omega;
        }
        // Column by column over the contiguous storage (column-major).
        let (ne, ng) = (uu.nrows(), gg.nrows());
        let (uu, gg) = (uu.as_slice(), gg.as_slice());
        for (column, &(wb, eb, rb)) in omega.as_mut_slice().chunks_exact_mut(n).zip(&obs) {
            let (uu, gg) = (&uu[eb * ne..][..ne], &gg[rb * ng..][..ng]);
            for (o, &(wa, ea, ra)) in column.iter_mut().zip(&obs) {
                *o = wa * wb * uu[ea] * gg[ra];
            }
        }
        omega
    }

    /// J, ρ, (JᵀJ)⁻¹, A = (JᵀJ)⁻¹Jᵀ and P ρ = ρ − J A ρ at the current parameters, without the
    /// models' error (`Projection::with_model_error` adds it); `None` when the Jacobian is
    /// singular or not finite.
    pub(crate) fn projection(&self) -> Option<Projection> {
        let jac = self.jacobian()?;
        let rho = self.residuals()?;
        // Hx = J (A x) with A = (JᵀJ)⁻¹Jᵀ (p × n).
        let inv = (jac.transpose() * &jac).try_inverse()?;
        let a = &inv * jac.transpose();
        let r = &rho - &jac * (&a * &rho);
        Some(Projection {
            jac,
            rho,
            inv,
            a,
            r,
            po: None,
        })
    }

    /// [`Self::projection`] with P Ω_m (Ω_m the models' error covariance of ρ, when given).
    fn projection_with(&self, model_error: Option<(&ModelError, &[&[f64]])>) -> Option<Projection> {
        let pr = self.projection()?;
        Some(match model_error {
            Some((err, u)) => pr.with_model_error(self.model_error_covariance(err, u)),
            None => pr,
        })
    }

    /// The chi-square test of the group's residual against known standard errors (weights 1/σ) and
    /// the coil models' error allowance ([`ResidualTest`]), at the current parameters.
    ///
    /// The statistic is the residual of one Gauss–Newton step from here, χ² = ‖P ρ‖², P = I − H and H
    /// the hat matrix of the Jacobian J: the minimum's Σρ² to first order, so the test also holds at
    /// an estimate near the minimum that is not the minimum itself (a first-order one). Under the
    /// noise and the model error, P ρ has the covariance M = P (I + Ω_m) P, so E(χ²) = tr M =
    /// (n − p) + tr(P Ω_m) and Var(χ²) = 2 tr M² = 2 ((n − p) + 2 tr(P Ω_m) + tr(P Ω_m P Ω_m)) (P is
    /// idempotent). `None` when the Jacobian is singular or not finite.
    pub fn residual_test(
        &self,
        model_error: Option<(&ModelError, &[&[f64]])>,
    ) -> Option<ResidualTest> {
        self.test_of(&self.projection_with(model_error)?)
    }

    /// [`Self::residual_test`] from the projection `pr`.
    fn test_of(&self, pr: &Projection) -> Option<ResidualTest> {
        let (n, p) = (self.observations.len(), self.p.len());
        let chi2 = pr.r.norm_squared();
        let dof = n.saturating_sub(p);
        let (tr, tr2) = match &pr.po {
            Some(po) => {
                let tr2: f64 = (0..n)
                    .map(|i| (0..n).map(|j| po[(i, j)] * po[(j, i)]).sum::<f64>())
                    .sum();
                (po.trace(), tr2)
            }
            None => (0.0, 0.0),
        };
        let mean = dof as f64 + tr;
        let square = dof as f64 + 2.0 * tr + tr2;
        chi2.is_finite().then_some(ResidualTest {
            chi2,
            dof,
            mean,
            variance: 2.0 * square,
        })
    }

    /// The position change (m) of one Gauss–Newton step from the current parameters, A ρ's position
    /// part: about zero at the minimum, so it tells how far a start (a first-order estimate) is
    /// from it; from the projection `pr` at the current parameters ([`Self::projection`]).
    pub(crate) fn position_step(&self, pr: &Projection) -> Vec3 {
        let step = &pr.a * &pr.rho;
        // ρ = w (y − ŷ) and J = ∂ρ/∂p, so the step towards the minimum is −A ρ; its size is what
        // matters here.
        Vec3::new(step[0], step[1], step[2]) * -self.radius
    }

    /// Each excitation left out in turn ([`Deletion`]), for the excitations `0..excitations` of the
    /// table, at the current parameters, with the models' error allowance as in
    /// `GroupProblem::residual_test`, and beside them that residual test itself (with the model error
    /// only: `None` without it), both from one projection (the pair tracking checks in every
    /// window; the projection holds the model error's covariance, the costly part).
    ///
    /// With B the rows of excitation e, the residual of B when the other rows alone determine the
    /// parameters is, to first order, r₍B₎ = P_BB⁻¹ (P ρ)_B (the block form of the deleted
    /// residual), and the drop of χ² that leaving B out gives is d = (P ρ)_Bᵀ P_BB⁻¹ (P ρ)_B, with
    /// E(d) = tr(P_BB⁻¹ M_BB) = |B| + tr(P_BB⁻¹ (P Ω_m P)_BB) under the noise and the models' error
    /// (M = P (I + Ω_m) P). The excitation's scale is s = (ŷ₍B₎ · w y_B) / |ŷ₍B₎|², ŷ₍B₎ = w y_B − r₍B₎
    /// the responses the other rows predict (weighted): 1 for a coil that runs as stated, 0 for a
    /// dead one. `None` as `GroupProblem::residual_test`; an excitation without rows, or whose
    /// rows the others cannot predict (P_BB singular), gets NaN.
    ///
    /// Only the diagonal blocks are formed: H_BB = J_B A_{·B} and (P Ω_m P)_BB = (P Ω_m)_BB −
    /// (P Ω_m J)_B A_{·B}, from the one n × p product P Ω_m J (the n × n products H and P Ω_m P are
    /// never formed). From the projection `pr` at the current parameters ([`Self::projection`],
    /// without the models' error: it is added here).
    ///
    /// `model_error`: the models' error estimate and the products of the table rows' shares of
    /// it ([`share_products`]).
    pub(crate) fn residual_test_and_deletions(
        &self,
        pr: Projection,
        excitations: usize,
        model_error: Option<(&ModelError, &DMatrix<f64>)>,
    ) -> (Option<ResidualTest>, Option<Vec<Deletion>>) {
        let pr = match model_error {
            Some((err, uu)) => pr.with_model_error(self.model_error_covariance_of(err, uu)),
            None => pr,
        };
        let test = model_error.and_then(|_| self.test_of(&pr));
        (test, Some(self.deletions_of(excitations, &pr)))
    }

    /// The deletions of [`Self::residual_test_and_deletions`] from the projection `pr`.
    fn deletions_of(&self, excitations: usize, pr: &Projection) -> Vec<Deletion> {
        let poj = pr.po.as_ref().map(|po| po * &pr.jac);
        let mut rows: Vec<Vec<usize>> = vec![Vec::new(); excitations];
        for (i, o) in self.observations.iter().enumerate() {
            if let Some(r) = rows.get_mut(o.excitation) {
                r.push(i);
            }
        }
        rows.iter()
            .map(|rows| {
                let pop = pr.po.as_ref().zip(poj.as_ref());
                deletion(rows, pr, pop, |i| {
                    let o = &self.observations[i];
                    o.weight * o.y
                })
            })
            .collect()
    }
}

/// The products u_e · u_e' of the table rows' shares of the models' error (`u`, one per row:
/// u_e = Uᵀ i_e, [`ModelErrorFactor`]): Cov(δy_ae, δy_be') = (u_e · u_e') **g**_aᵀ Γ **g**_b.
pub(crate) fn share_products(u: &[&[f64]]) -> DMatrix<f64> {
    let ne = u.len();
    DMatrix::from_fn(ne, ne, |a, b| {
        u[a].iter().zip(u[b]).map(|(x, y)| x * y).sum::<f64>()
    })
}

/// Σ_k x[(i, k)] y[(k, j)]: one entry of a product.
fn entry(x: &DMatrix<f64>, i: usize, y: &DMatrix<f64>, j: usize) -> f64 {
    x.row(i)
        .iter()
        .zip(y.column(j).iter())
        .map(|(a, b)| a * b)
        .sum()
}

/// `GroupProblem::residual_test_and_deletions` for the rows `rows` from the projection `pr`:
/// `pop` = (P Ω_m, P Ω_m J), `wy(i)` row i's weighted response.
fn deletion(
    rows: &[usize],
    pr: &Projection,
    pop: Option<(&DMatrix<f64>, &DMatrix<f64>)>,
    wy: impl Fn(usize) -> f64,
) -> Deletion {
    let nan = Deletion {
        chi2: f64::NAN,
        mean: f64::NAN,
        scale: f64::NAN,
    };
    let m = rows.len();
    // P_BB = I − J_B A_{·B}.
    let pbb = DMatrix::from_fn(m, m, |a, b| {
        f64::from(u8::from(a == b)) - entry(&pr.jac, rows[a], &pr.a, rows[b])
    });
    let (Some(inv), false) = (pbb.try_inverse(), m == 0) else {
        return nan;
    };
    // tr(P_BB⁻¹ (P Ω_m P)_BB), (P Ω_m P)_BB = (P Ω_m)_BB − (P Ω_m J)_B A_{·B}.
    let extra = pop.map_or(0.0, |(po, poj)| {
        let mut tr = 0.0;
        for a in 0..m {
            for b in 0..m {
                let block = po[(rows[b], rows[a])] - entry(poj, rows[b], &pr.a, rows[a]);
                tr += inv[(a, b)] * block;
            }
        }
        tr
    });
    // r_B, the deleted residual P_BB⁻¹ r_B and the prediction w y_B − P_BB⁻¹ r_B, row by row.
    let (mut chi2, mut num, mut den) = (0.0, 0.0, 0.0);
    for a in 0..m {
        let deleted: f64 = (0..m).map(|b| inv[(a, b)] * pr.r[rows[b]]).sum();
        let wya = wy(rows[a]);
        let predicted = wya - deleted;
        chi2 += pr.r[rows[a]] * deleted;
        num += predicted * wya;
        den += predicted * predicted;
    }
    Deletion {
        chi2,
        mean: m as f64 + extra,
        scale: num / den,
    }
}

/// J, ρ, (JᵀJ)⁻¹, A, P ρ and P Ω_m of a group at its parameters (`GroupProblem::projection`).
pub(crate) struct Projection {
    jac: DMatrix<f64>,
    rho: DVector<f64>,
    inv: DMatrix<f64>,
    a: DMatrix<f64>,
    r: DVector<f64>,
    po: Option<DMatrix<f64>>,
}

impl Projection {
    /// The projection with P Ω_m = Ω_m − J (A Ω_m) of the models' error covariance `omega`.
    fn with_model_error(mut self, mut omega: DMatrix<f64>) -> Self {
        let part = &self.jac * (&self.a * &omega);
        omega -= part;
        self.po = Some(omega);
        self
    }
}

/// One excitation of a group left out (`GroupProblem::residual_test_and_deletions`).
#[derive(Clone, Copy, Debug)]
pub struct Deletion {
    /// d: how much the group's χ² drops when the excitation is left out.
    pub chi2: f64,
    /// E(d) under the noise and the models' error.
    pub mean: f64,
    /// The excitation's responses over what the other excitations predict (1 when it runs as
    /// stated).
    pub scale: f64,
}

/// The chi-square test of a group's residual (`GroupProblem::residual_test`): χ² against a scaled
/// chi-square law c·χ²_ν with its mean and variance (Satterthwaite), c = Var / (2 E) and
/// ν = 2 E² / Var, exact (c = 1, ν = n − p) when the models have no error.
#[derive(Clone, Copy, Debug)]
pub struct ResidualTest {
    /// ‖(I − H) ρ‖² of the weighted residuals ρ.
    pub chi2: f64,
    /// Degrees of freedom of the noise alone, n − p.
    pub dof: usize,
    /// E(χ²) under the noise and the models' error.
    pub mean: f64,
    /// Var(χ²) under the noise and the models' error.
    pub variance: f64,
}

impl ResidualTest {
    /// χ² over its expectation (1 on average for a fit that the noise and the models explain).
    pub fn misfit(&self) -> f64 {
        self.chi2 / self.mean
    }

    /// The probability of a χ² at least this large if the noise and the models' error are all there
    /// is; NaN when there is no degree of freedom to test.
    pub fn p_value(&self) -> f64 {
        self.p_value_scaled(1.0)
    }

    /// As [`ResidualTest::p_value`] with the predicted law scaled by `k` (mean k·E, sd k·√Var): an
    /// allowance whose scale is known only to within a factor.
    pub fn p_value_scaled(&self, k: f64) -> f64 {
        use statrs::distribution::{ChiSquared, ContinuousCDF};
        if self.dof == 0 || !(self.mean > 0.0 && self.variance > 0.0) {
            return f64::NAN;
        }
        let c = self.variance / (2.0 * self.mean);
        let nu = 2.0 * self.mean * self.mean / self.variance;
        match ChiSquared::new(nu) {
            Ok(law) => law.sf(self.chi2 / (c * k)),
            Err(_) => f64::NAN,
        }
    }
}

/// The uncertainty of a group's estimate (`GroupProblem::uncertainty`).
#[derive(Clone, Debug)]
pub struct Uncertainty {
    /// Covariance of the physical parameters [r (m), **g**_1 (V/T), …].
    pub covariance: DMatrix<f64>,
    /// Per channel, Σ ρ² of its weighted residuals.
    pub chi2: Vec<f64>,
    /// Per channel, E[Σ ρ²] predicted by the noise and the model error.
    pub expected: Vec<f64>,
    /// The factor (≥ 1) by which the residual of the group exceeds its prediction; the covariance
    /// includes it.
    pub inflation: f64,
    /// Whether the residual can be tested at all (more observations than parameters).
    pub testable: bool,
}

impl Uncertainty {
    /// Channel `c`'s residual over its prediction (NaN where the residual cannot be tested).
    pub fn misfit(&self, c: usize) -> f64 {
        if self.testable && self.expected[c] > 0.0 {
            self.chi2[c] / self.expected[c]
        } else {
            f64::NAN
        }
    }
}

/// U with M = U Uᵀ for a symmetric positive semi-definite M, by its eigen-decomposition: U = Q Λ^½,
/// eigenvalues that rounding left negative taken as zero.
pub(crate) fn psd_factor(m: DMatrix<f64>) -> DMatrix<f64> {
    let eig = m.symmetric_eigen();
    let n = eig.eigenvalues.len();
    DMatrix::from_fn(n, n, |i, j| {
        eig.eigenvectors[(i, j)] * eig.eigenvalues[j].max(0.0).sqrt()
    })
}

/// `sd_pos`, `sd_angle`, `sd_gain` of channel `c` of a group, whose vector gain is `gain`, from the
/// covariance `cov` of [r, **g**_1, …] (definitions in docs/FORMATS.md, calibration.tsv): with
/// n = **g**/|**g**| and P = I − nnᵀ, √(tr Σ_r / 3), √(tr(P Σ_g P))/|**g**| and √(nᵀ Σ_g n)/|**g**|.
/// A variance that rounding left negative counts as zero; a NaN stays NaN.
pub fn standard_deviations(cov: &DMatrix<f64>, c: usize, gain: &Vec3) -> (f64, f64, f64) {
    let sqrt = |v: f64| if v < 0.0 { 0.0 } else { v.sqrt() };
    let sd_pos = sqrt(cov.view((0, 0), (3, 3)).trace() / 3.0);
    let s = 3 + 3 * c;
    let sg: Mat3 = cov.fixed_view::<3, 3>(s, s).into_owned();
    let n = gain.normalize();
    let p = Mat3::identity() - n * n.transpose();
    let sd_angle = sqrt((p * sg * p).trace()) / gain.norm();
    let sd_gain = sqrt((n.transpose() * sg * n)[(0, 0)]) / gain.norm();
    (sd_pos, sd_angle, sd_gain)
}

/// C = U Uᵀ for the coils' error covariance C (`psd_factor`), to give each excitation its
/// u_e = Uᵀ i_e once.
pub struct ModelErrorFactor {
    u: DMatrix<f64>,
}

impl ModelErrorFactor {
    /// The factor of `err`'s C.
    pub fn new(err: &ModelError) -> Self {
        ModelErrorFactor {
            u: psd_factor(err.covariance.clone()),
        }
    }

    /// u = Uᵀ i for the coil currents `currents` (A).
    pub fn project(&self, currents: &[f64]) -> Vec<f64> {
        (self.u.transpose() * DVector::from_column_slice(currents))
            .iter()
            .copied()
            .collect()
    }
}

impl LeastSquaresProblem<f64, Dyn, Dyn> for GroupProblem<'_> {
    type ResidualStorage = Owned<f64, Dyn>;
    type JacobianStorage = Owned<f64, Dyn, Dyn>;
    type ParameterStorage = Owned<f64, Dyn>;

    fn set_params(&mut self, p: &DVector<f64>) {
        self.p.copy_from(p);
        let r = self.position();
        self.model
            .term_fields_and_jacobians(&r, &mut self.w, &mut self.j);
        if let Some(single) = &self.table.single {
            let finite = self.w.iter().all(|w| w.iter().all(|v| v.is_finite()))
                && self.j.iter().all(|j| j.iter().all(|v| v.is_finite()));
            if finite {
                // The product's rows, each one term: t·f_k + 0 is what the matrix product gives
                // (`single_terms`).
                for (e, &(k, t)) in single.iter().enumerate() {
                    self.fields[e] = self.w[k].map(|v| v * t + 0.0);
                    let (jk, mut jac) = (&self.j[k], Mat3::zeros());
                    for &(a, b) in HESSIAN_PAIRS.iter() {
                        let v = jk[(a, b)] * t + 0.0;
                        jac[(a, b)] = v;
                        jac[(b, a)] = v;
                    }
                    self.jacobians[e] = jac;
                }
                return;
            }
        }
        for (k, (w, j)) in self.w.iter().zip(&self.j).enumerate() {
            for a in 0..3 {
                self.block[(k, a)] = w[a];
            }
            for (n, &(a, b)) in HESSIAN_PAIRS.iter().enumerate() {
                self.block[(k, 3 + n)] = j[(a, b)];
            }
        }
        // One matrix product for every excitation at once: B_e = Σ_k t_ek f_k, J_e = Σ_k t_ek J_k.
        self.product.gemm(1.0, &self.table.matrix, &self.block, 0.0);
        for e in 0..self.fields.len() {
            let row = self.product.row(e);
            self.fields[e] = Vec3::new(row[0], row[1], row[2]);
            let mut jac = Mat3::zeros();
            for (n, &(a, b)) in HESSIAN_PAIRS.iter().enumerate() {
                jac[(a, b)] = row[3 + n];
                jac[(b, a)] = row[3 + n];
            }
            self.jacobians[e] = jac;
        }
    }

    fn params(&self) -> DVector<f64> {
        self.p.clone()
    }

    fn residuals(&self) -> Option<DVector<f64>> {
        let r = DVector::from_iterator(
            self.observations.len(),
            self.observations
                .iter()
                .map(|o| o.weight * (o.y - self.predict(o))),
        );
        r.iter().all(|v| v.is_finite()).then_some(r)
    }

    fn jacobian(&self) -> Option<DMatrix<f64>> {
        let mut jac = DMatrix::zeros(self.observations.len(), self.p.len());
        let off = 3 + 3 * self.gain_scale.len();
        for (i, o) in self.observations.iter().enumerate() {
            let g = self.reading_gain(o.channel, o.excitation);
            let dr = self.jacobians[o.excitation].transpose() * g * (-o.weight * self.radius);
            let dg = self.fields[o.excitation] * (-o.weight * self.gain_scale[o.channel]);
            for a in 0..3 {
                jac[(i, a)] = dr[a];
                jac[(i, 3 + 3 * o.channel + a)] = dg[a];
            }
            if let Some(spec) = self.tilt.filter(|s| s.rows[o.excitation]) {
                let k = spec.per_channel();
                for (j, b) in spec.directions(o.channel).iter().enumerate() {
                    jac[(i, off + k * o.channel + j)] = b.dot(&dg);
                }
            }
        }
        Some(jac)
    }
}

/// Per row of `table`, its one non-zero term (column, value), when every row has exactly one and
/// the product `table · block` of `GroupProblem::set_params` takes nalgebra's matrix-multiply path
/// (both dimensions of the table above 5; its column-by-column path for smaller ones starts its
/// sums from the first product, which may be −0). That path sums each entry's products from +0, so
/// with finite fields a row's entry is t·f + (±0 terms) = t·f + 0 to the bit (+0 + −0 is +0, and a
/// sum started from +0 is never −0): the single-term rows are copied, not multiplied. None
/// otherwise.
fn single_terms(table: &DMatrix<f64>) -> Option<Vec<(usize, f64)>> {
    const MATRIX_MULTIPLY_ABOVE: usize = 5;
    if table.nrows() <= MATRIX_MULTIPLY_ABOVE || table.ncols() <= MATRIX_MULTIPLY_ABOVE {
        return None;
    }
    table
        .row_iter()
        .map(|row| {
            let mut nonzero = row.iter().enumerate().filter(|(_, t)| **t != 0.0);
            match (nonzero.next(), nonzero.next()) {
                (Some((k, &t)), None) if t.is_finite() => Some((k, t)),
                _ => None,
            }
        })
        .collect()
}

/// Runs LM on `problem`; returns it at the minimum and whether the solver reports convergence.
pub(crate) fn minimize<'a>(
    problem: GroupProblem<'a>,
    params: &LmParams,
) -> (GroupProblem<'a>, bool, usize) {
    let (problem, report) = solver(params.tolerance, params.patience).minimize(problem);
    (
        problem,
        converged(&report.termination),
        report.number_of_evaluations,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calibrate::fixtures as lab;
    use crate::calibrate::Excitation;
    use crate::geometry::{Coil, Element, GeometricModel};
    use crate::model::Model;

    /// Single-term rows copied (`single_terms`) are the matrix product's to the bit, zeros' signs
    /// included: a permuted, scaled identity against fields of both signs and exact zeros.
    #[test]
    fn single_term_rows_are_the_matrix_product_to_the_bit() {
        let (n, k) = (9, 7);
        let mut table = DMatrix::zeros(n, k);
        for e in 0..n {
            table[(e, (3 * e + 1) % k)] = [1.0, -2.5, 0.75][e % 3];
        }
        let single = single_terms(&table).expect("one term per row");
        let block = DMatrix::from_fn(k, 9, |a, b| match (a + 2 * b) % 5 {
            0 => 0.0,
            1 => -0.0,
            2 => -(a as f64 + 1.0) / (b as f64 + 3.0),
            _ => (a as f64 * 1.7 + b as f64).sin() * 1e-9,
        });
        let mut product = DMatrix::zeros(n, 9);
        product.gemm(1.0, &table, &block, 0.0);
        for (e, &(c, t)) in single.iter().enumerate() {
            for col in 0..9 {
                let copied: f64 = block[(c, col)] * t + 0.0;
                assert_eq!(
                    copied.to_bits(),
                    product[(e, col)].to_bits(),
                    "row {e} col {col}"
                );
            }
        }
        let mut two = table.clone();
        two[(0, 0)] += 1.0;
        two[(0, 1)] += 1.0;
        assert!(single_terms(&two).is_none());
        assert!(single_terms(&DMatrix::identity(5, 5)).is_none());
    }

    /// The residual test's moments from Ω_m formed directly equal those from L (Ω_m = L Lᵀ) through
    /// the eigenvalues of M = P (I + L Lᵀ) P: tr M and tr M².
    #[test]
    fn residual_test_moments_match_the_factor_form() {
        let model = lab::synthetic_model(9, 3, 4).unwrap();
        let truth = lab::random_channels(2, 2, &model.origin, 0.05, 1e9, 5);
        let (k, e) = model.coefficients.shape();
        let table: Vec<f64> = (0..e)
            .flat_map(|c| (0..k).map(move |j| (c, j)))
            .map(|(c, j)| model.coefficients[(j, c)])
            .collect();
        let y = lab::model_responses(&model, &truth);
        let obs: Vec<Observation> = (0..2)
            .flat_map(|c| {
                let y = &y;
                (0..e).map(move |x| Observation {
                    channel: c,
                    excitation: x,
                    y: y[c][x] * (1.0 + 0.01 * ((c * e + x) as f64).sin()),
                    weight: 1e-9 / (1.0 + x as f64),
                })
            })
            .collect();
        let gains: Vec<Vec3> = truth.iter().map(|c| c.axis * c.gain).collect();
        let problem = GroupProblem::new(&model, &table, &obs, truth[0].position, &gains);
        let mut rng = lab::rng(6);
        let c = DMatrix::from_fn(e, e, |_, _| rand::Rng::random_range(&mut rng, -1.0..1.0));
        let err = ModelError {
            covariance: &c * c.transpose() * 100.0,
            gram_inverse: DMatrix::identity(k, k) * 1e-6,
            cv_nrmse: Vec::new(),
            point_share: 0.1,
        };
        let factor = ModelErrorFactor::new(&err);
        let u: Vec<Vec<f64>> = (0..e)
            .map(|x| {
                let mut i = vec![0.0; e];
                i[x] = 1.0;
                factor.project(&i)
            })
            .collect();
        let u: Vec<&[f64]> = u.iter().map(|r| r.as_slice()).collect();
        let t = problem.residual_test(Some((&err, &u))).unwrap();
        // The same test, bit for bit, beside the deletions from one projection.
        let pr = problem.projection().unwrap();
        let uu = share_products(&u);
        let (both, deletions) = problem.residual_test_and_deletions(pr, e, Some((&err, &uu)));
        let both = both.unwrap();
        assert_eq!(
            (both.chi2, both.dof, both.mean, both.variance),
            (t.chi2, t.dof, t.mean, t.variance)
        );
        assert_eq!(deletions.as_ref().map(|d| d.len()), Some(e));
        // The factor form.
        let jac = problem.jacobian().unwrap();
        let n = obs.len();
        let h = &jac * (jac.transpose() * &jac).try_inverse().unwrap() * jac.transpose();
        let pm = DMatrix::<f64>::identity(n, n) - h;
        let l = problem.model_error_rows(&err, &u);
        let m = &pm * (DMatrix::<f64>::identity(n, n) + &l * l.transpose()) * &pm;
        let (tr, tr2) = (m.trace(), (&m * &m).trace());
        assert_eq!(t.dof, n - 9);
        assert!((t.mean - tr).abs() < 1e-9 * tr, "{} vs {tr}", t.mean);
        assert!(
            (t.variance - 2.0 * tr2).abs() < 1e-9 * tr2,
            "{} vs {}",
            t.variance,
            2.0 * tr2
        );
        // The model error is a real share of it.
        assert!(t.mean > 1.5 * t.dof as f64, "mean {}", t.mean);
        // The deletions from the diagonal blocks equal the block forms of the full n × n P and
        // P Ω_m P: d = r_Bᵀ P_BB⁻¹ r_B, E(d) = |B| + tr(P_BB⁻¹ (P Ω_m P)_BB), and the scale.
        let omega = problem.model_error_covariance(&err, &u);
        let pop = &pm * &omega * &pm;
        let r = &pm * problem.residuals().unwrap();
        for (x, d) in deletions.as_ref().unwrap().iter().enumerate() {
            let rows: Vec<usize> = (0..n).filter(|&i| obs[i].excitation == x).collect();
            let block = |m: &DMatrix<f64>| DMatrix::from_fn(2, 2, |a, b| m[(rows[a], rows[b])]);
            let inv = block(&pm).try_inverse().unwrap();
            let rb = DVector::from_fn(2, |a, _| r[rows[a]]);
            let deleted = &inv * &rb;
            let wy = DVector::from_fn(2, |a, _| obs[rows[a]].weight * obs[rows[a]].y);
            let predicted = &wy - &deleted;
            let close = |a: f64, b: f64| (a - b).abs() <= 1e-9 * b.abs();
            assert!(close(d.chi2, rb.dot(&deleted)), "coil {x}: {d:?}");
            assert!(
                close(d.mean, 2.0 + (&inv * block(&pop)).trace()),
                "coil {x}: {d:?}"
            );
            let scale = predicted.dot(&wy) / predicted.norm_squared();
            assert!(close(d.scale, scale), "coil {x}: {d:?} vs {scale}");
        }
    }

    /// Central differences of a problem's residuals against its analytic Jacobian.
    fn assert_jacobian_matches(problem: &mut GroupProblem) -> DMatrix<f64> {
        use levenberg_marquardt::differentiate_numerically;
        let analytic = problem.jacobian().unwrap();
        let numeric = differentiate_numerically(problem).unwrap();
        let scale = analytic.abs().max();
        assert!(
            (&analytic - &numeric).abs().max() < 1e-6 * scale,
            "{}",
            (&analytic - &numeric).abs().max() / scale
        );
        analytic
    }

    /// Observations of two channels for every row of `exc`, responses `y(c, e)`, weights `w(c)`.
    fn two_channels(
        exc: &[Excitation],
        y: impl Fn(usize, usize) -> f64,
        w: impl Fn(usize) -> f64,
    ) -> Vec<Observation> {
        (0..exc.len())
            .flat_map(|e| (0..2).map(move |c| (c, e)))
            .map(|(c, e)| Observation {
                channel: c,
                excitation: e,
                y: y(c, e),
                weight: w(c),
            })
            .collect()
    }

    /// The synthetic model (17 coils, lmax 5) and its single coils with the 8 designed l ≤ 2
    /// fields at 12.5 nT, as one excitation table.
    fn protocol(seed: u64) -> (Model, Vec<Excitation>, Vec<f64>) {
        let model = lab::synthetic_model(17, 5, seed).unwrap();
        let exc = lab::protocol_excitations(&model, 12.5e-9).unwrap();
        let table: Vec<f64> = exc.iter().flat_map(|e| e.beta.iter().copied()).collect();
        (model, exc, table)
    }

    const GAINS: [Vec3; 2] = [Vec3::new(3e4, -5e4, 8e4), Vec3::new(-1e5, 2e4, 1e4)];

    /// The fit's Jacobian (Eq. 2 residuals with respect to position and gains) against central
    /// differences of its residuals.
    #[test]
    fn fit_jacobian_matches_finite_differences() {
        let (model, exc, table) = protocol(40);
        let obs = two_channels(&exc, |c, e| 1e-3 * (e as f64 + c as f64).sin(), |_| 2.0);
        let position = Vec3::new(0.03, -0.05, 0.06);
        assert_jacobian_matches(&mut GroupProblem::new(
            &model, &table, &obs, position, &GAINS,
        ));
    }

    /// The tilted problem's Jacobian, with and without the tilt's gain part, against central
    /// differences; its tilt columns are not zero, and with zero tilts it predicts what the plain
    /// problem does.
    #[test]
    fn tilted_jacobian_matches_finite_differences() {
        let (model, exc, table) = protocol(40);
        let obs = two_channels(
            &exc,
            |c, e| 1e-3 * (e as f64 + c as f64).sin(),
            |c| 2.0 + c as f64,
        );
        let rows: Vec<bool> = exc.iter().map(|e| !e.is_single_coil()).collect();
        let position = Vec3::new(0.03, -0.05, 0.06);
        for gain in [false, true] {
            let spec = TiltSpec {
                gain,
                ..TiltSpec::new(rows.clone(), &GAINS)
            };
            // Tilts of a few degrees, in the tangents' span (and a 3 % gain change).
            let tilts: Vec<Vec3> = GAINS
                .iter()
                .zip(&spec.basis)
                .map(|(g, b)| {
                    let along = if gain {
                        g.normalize() * 0.03
                    } else {
                        Vec3::zeros()
                    };
                    (b[0] * 0.05 - b[1] * 0.08 + along) * g.norm()
                })
                .collect();
            let k = spec.per_channel();
            let mut problem =
                GroupProblem::with_tilt(&model, &table, &obs, position, &GAINS, &spec, &tilts);
            assert_eq!(problem.params().len(), 3 + 3 * 2 + k * 2);
            for (c, t) in tilts.iter().enumerate() {
                assert!((problem.tilt(c) - t).norm() < 1e-9 * t.norm());
            }
            let analytic = assert_jacobian_matches(&mut problem);
            let scale = analytic.abs().max();
            assert!(analytic.columns(9, 2 * k).abs().max() > 1e-3 * scale);
            let zero = vec![Vec3::zeros(); 2];
            let tilted =
                GroupProblem::with_tilt(&model, &table, &obs, position, &GAINS, &spec, &zero);
            let plain = GroupProblem::new(&model, &table, &obs, position, &GAINS);
            assert_eq!(tilted.residuals(), plain.residuals());
        }
    }

    /// Two coils of every element kind: two coaxial loops; a closed polyline with a dipole.
    fn test_coils() -> Vec<Coil> {
        let normal = Vec3::new(-1.0, 0.1, 0.2);
        let centre = Vec3::new(0.1, 0.02, 0.05);
        let loops = vec![
            Element::Loop {
                centre,
                normal,
                radius: 0.01,
                turns: 10.0,
            },
            Element::Loop {
                centre: centre + normal.normalize() * 0.004,
                normal,
                radius: 0.012,
                turns: 5.0,
            },
        ];
        let figure = vec![
            Element::Polyline {
                points: vec![
                    Vec3::new(-0.02, 0.09, 0.0),
                    Vec3::new(0.02, 0.09, 0.0),
                    Vec3::new(0.02, 0.1, 0.03),
                    Vec3::new(-0.02, 0.1, 0.04),
                ],
                closed: true,
                turns: 3.0,
            },
            Element::Dipole {
                position: Vec3::new(0.0, 0.1, -0.02),
                moment: Vec3::new(1e-4, -2e-4, 5e-5),
            },
        ];
        vec![
            Coil::new("loops", loops).unwrap(),
            Coil::new("figure", figure).unwrap(),
        ]
    }

    /// The fit's Jacobian with a geometric model, against central differences of its residuals,
    /// near the coils.
    #[test]
    fn fit_jacobian_with_a_geometric_model_matches_finite_differences() {
        let g = GeometricModel::new(test_coils(), None).unwrap();
        let exc = Excitation::single_coils(&g);
        let table: Vec<f64> = exc.iter().flat_map(|e| e.beta.iter().copied()).collect();
        let obs = two_channels(
            &exc,
            |c, e| 1e-3 * (e as f64 + 2.0 * c as f64).cos(),
            |_| 3.0,
        );
        let position = Vec3::new(0.05, 0.04, 0.02);
        assert_jacobian_matches(&mut GroupProblem::new(&g, &table, &obs, position, &GAINS));
    }
}
