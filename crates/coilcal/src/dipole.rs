//! Localization of one magnetic point dipole from the outputs of an array of field sensors, for the
//! phantom validation of a calibration (the paper's Sec. 3.5: small coils localized by a grid search
//! followed by nonlinear optimization).
//!
//! # Model
//!
//! Channel i sits at r_i with unit sensitive axis n_i and gain g_i (V/T); its vector gain is
//! **g**_i = g_i n_i. A dipole of moment m (A m²) at r₀ makes the output
//!
//! ```text
//! ŷ_i = **g**_i · B(r_i − r₀; m),     B(d; m) = μ0/(4π) ( 3 d (m·d)/|d|⁵ − m/|d|³ ) = K(d) m,
//! K(d) = μ0/(4π) ( 3 d dᵀ/|d|⁵ − I/|d|³ )   (symmetric).
//! ```
//!
//! # Moment: linear least squares
//!
//! For fixed r₀ the model is linear in m: ŷ = A(r₀) m with rows a_iᵀ = (K(r_i − r₀) **g**_i)ᵀ. The
//! best moment solves the 3×3 normal equations AᵀA m = Aᵀy (Cholesky), and the explained fraction
//! of the data is gof(r₀) = (Aᵀy)·m / ‖y‖² = 1 − ‖y − A m‖²/‖y‖².
//!
//! # Position: grid search, then Levenberg–Marquardt
//!
//! 1. **Grid.** The search region ([`SearchRegion`]; by default the bounding box of the used
//!    sensors grown by 5 cm on every side) carries a lattice of step [`DipoleParams::spacing`]
//!    (default 5 mm). Points closer than [`DipoleParams::min_sensor_distance`] to a sensor are
//!    skipped (the model is singular there). The lattice point of largest gof(r₀) wins. To keep this
//!    fast the search is coarse-to-fine: gof is first evaluated on the lattice of step
//!    [`DipoleParams::coarse_spacing`] (default 2 cm), and then on every fine lattice point within
//!    ± half a coarse step, per axis, of each of the [`COARSE_CANDIDATES`] best coarse points; each
//!    of these refined candidates starts an LM fit (step 2) and the best final fit wins. Several
//!    starts, because the landscape has more than one basin: a planar array of tangential channels
//!    fits a mirror dipole on the other side of the array nearly as well, and the best coarse point
//!    is not always in the right basin. With `coarse_spacing ≤ spacing` the whole fine lattice is
//!    searched and its best point is the one start.
//! 2. **Joint fit.** From the grid point and its moment, LM minimises Σ_i (y_i − ŷ_i)² over the six
//!    parameters (r₀, m) with the analytic Jacobian
//!
//!    ```text
//!    ∂ŷ_i/∂m  = K(r_i − r₀) **g**_i = a_i,
//!    ∂ŷ_i/∂r₀ = −J(r_i)ᵀ **g**_i,      J_jk = ∂B_j/∂x_k at the field point (symmetric off the dipole),
//!    ```
//!
//!    i.e. moving the dipole is moving every field point the other way. The solver works in scaled
//!    parameters r₀ = r_start + L p_r (L = 1 cm) and m = |m_start| p_m, with residuals divided by
//!    ‖y‖, so that all are O(1).
//!
//! # Uncertainty
//!
//! With J the Jacobian of ŷ with respect to (r₀, m) at the solution, Cov = s² (JᵀJ)⁻¹, where
//! s = [`DipoleParams::noise_sd`] when the noise is known and s² = ‖y − ŷ‖²/(n − 6) otherwise
//! (residual-scaled). [`DipoleFit::sd_position`] is the RMS over the axes of the position's standard
//! deviations, √(tr Cov_rr / 3), the `sd_pos` convention of `calibration.tsv`.
//!
//! # Channels used
//!
//! A channel enters the fit when [`DipoleParams::mask`] keeps it (all do without a mask) and its
//! datum is finite (NaN marks a missing or rejected reading). At least six channels must remain.

use std::f64::consts::PI;

use levenberg_marquardt::LeastSquaresProblem;
use nalgebra::storage::Owned;
use nalgebra::{Dyn, Matrix6, OMatrix, Vector6, U6};

use crate::calibrate::fit::{converged, solver};
use crate::sim::biot_savart::{Dipole, FieldSource};
use crate::{Error, Mat3, Vec3, MU0};

/// μ0/(4π).
const MU0_4PI: f64 = MU0 / (4.0 * PI);

/// Length unit of the scaled position parameters (m).
const LENGTH_SCALE: f64 = 0.01;

/// Most lattice points one search stage may visit.
const MAX_GRID_POINTS: usize = 50_000_000;

/// One sensor channel: position (m), sensitive axis, gain (V/T).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SensorChannel {
    /// Position r (m).
    pub position: Vec3,
    /// Sensitive axis n; normalised before use, so only its direction matters.
    pub axis: Vec3,
    /// Gain g (V/T), signed.
    pub gain: f64,
}

impl SensorChannel {
    /// A channel at `position` (m) with sensitive `axis` and `gain` (V/T).
    pub fn new(position: Vec3, axis: Vec3, gain: f64) -> Self {
        Self {
            position,
            axis,
            gain,
        }
    }

    /// The vector gain **g** = g n/|n| (V/T); not finite if the axis is zero.
    pub fn vector_gain(&self) -> Vec3 {
        self.axis * (self.gain / self.axis.norm())
    }
}

/// Where the grid search looks for the dipole.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SearchRegion {
    /// The bounding box of the used sensors, grown by `margin` (m) on every side (shrunk if negative).
    SensorBox {
        /// Growth of the box on every side (m).
        margin: f64,
    },
    /// An explicit box (m), `min` ≤ `max` componentwise.
    Box {
        /// Lower corner (m).
        min: Vec3,
        /// Upper corner (m).
        max: Vec3,
    },
}

/// Options of [`localize`] and [`grid_search`].
#[derive(Debug, Clone, PartialEq)]
pub struct DipoleParams {
    /// Search region of the grid (default: the sensors' bounding box grown by 5 cm).
    pub region: SearchRegion,
    /// Step of the final search lattice (m, default 5 mm).
    pub spacing: f64,
    /// Step of the coarse first stage (m, default 2 cm); `≤ spacing` searches the full fine lattice.
    pub coarse_spacing: f64,
    /// Lattice points closer than this to a used sensor are skipped (m, default 5 mm).
    pub min_sensor_distance: f64,
    /// A final goodness of fit below this is an error (default 0: accept every fit).
    pub min_gof: f64,
    /// Channels to use (`true`) or reject (`false`), one per channel; `None` uses all.
    pub mask: Option<Vec<bool>>,
    /// Known noise standard deviation of every channel's datum (V); `None` scales by the residual.
    pub noise_sd: Option<f64>,
    /// LM relative tolerance on the objective, the parameters and the gradient (default 1e-12).
    pub tolerance: f64,
    /// LM's most residual evaluations per parameter (default 100).
    pub patience: usize,
}

impl Default for DipoleParams {
    fn default() -> Self {
        DipoleParams {
            region: SearchRegion::SensorBox { margin: 0.05 },
            spacing: 0.005,
            coarse_spacing: 0.02,
            min_sensor_distance: 0.005,
            min_gof: 0.0,
            mask: None,
            noise_sd: None,
            tolerance: 1e-12,
            patience: 100,
        }
    }
}

/// The best lattice point of the grid search and its linear moment.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GridFit {
    /// The lattice point (m).
    pub position: Vec3,
    /// The least-squares moment there (A m²).
    pub moment: Vec3,
    /// Its goodness of fit 1 − ‖y − ŷ‖²/‖y‖².
    pub gof: f64,
    /// How many lattice points were evaluated.
    pub points: usize,
}

/// The result of [`localize`].
#[derive(Debug, Clone, PartialEq)]
pub struct DipoleFit {
    /// Dipole position r₀ (m).
    pub position: Vec3,
    /// Dipole moment m (A m²).
    pub moment: Vec3,
    /// Goodness of fit 1 − ‖y − ŷ‖²/‖y‖² over the used channels.
    pub gof: f64,
    /// ‖y − ŷ‖ over the used channels (V).
    pub residual: f64,
    /// Residual evaluations made by LM (the `levenberg-marquardt` crate counts these, not steps).
    pub evaluations: usize,
    /// Whether LM reported convergence.
    pub converged: bool,
    /// Covariance of (r₀, m) (m², m·A m², (A m²)²), known-noise or residual-scaled; `None` if JᵀJ is
    /// singular or, without a noise level, there are no more channels than parameters.
    pub covariance: Option<Matrix6<f64>>,
    /// √(tr Cov_rr / 3), the RMS over axes of the position's standard deviation (m).
    pub sd_position: Option<f64>,
    /// The grid-search start.
    pub grid: GridFit,
    /// Which channels were used (mask kept them and their data are finite).
    pub used: Vec<bool>,
}

/// The outputs ŷ_i = **g**_i · B_dip(r_i) (V) of `channels` for a dipole of `moment` (A m²) at
/// `position` (m); a channel at the dipole or with a zero axis gives a non-finite value.
pub fn forward(channels: &[SensorChannel], position: &Vec3, moment: &Vec3) -> Vec<f64> {
    let dip = Dipole::new(*position, *moment);
    channels
        .iter()
        .map(|c| c.vector_gain().dot(&dip.field(&c.position)))
        .collect()
}

/// The grid search alone (step 1 of the module docs) over the channels [`localize`] would use.
///
/// # Errors
/// As [`localize`], and [`Error::Numerical`] if no lattice point is admissible.
pub fn grid_search(
    channels: &[SensorChannel],
    data: &[f64],
    params: &DipoleParams,
) -> Result<GridFit, Error> {
    validate(params)?;
    let prep = Prepared::new(channels, data, params.mask.as_deref())?;
    prep.grid(params)
}

/// Localizes one dipole from one output per channel (V): grid search, then LM (module docs).
///
/// # Errors
/// - [`Error::Inconsistent`] if `data` or the mask do not have one entry per channel;
/// - [`Error::InvalidOption`] for option values out of range or a used channel with a non-finite
///   position or gain or a zero axis;
/// - [`Error::NotEnoughData`] if fewer than 6 channels are usable or all their data are zero;
/// - [`Error::Numerical`] if no lattice point is admissible, the fit becomes non-finite, or its gof
///   is below [`DipoleParams::min_gof`] (the message gives the fit).
pub fn localize(
    channels: &[SensorChannel],
    data: &[f64],
    params: &DipoleParams,
) -> Result<DipoleFit, Error> {
    validate(params)?;
    let prep = Prepared::new(channels, data, params.mask.as_deref())?;
    let candidates = prep.candidates(params)?;
    // LM from every candidate; the best final fit wins.
    let mut best: Option<(
        DipoleProblem,
        levenberg_marquardt::MinimizationReport<f64>,
        GridFit,
    )> = None;
    for grid in candidates {
        let problem = DipoleProblem::from_parts(
            prep.pos.clone(),
            prep.gn.clone(),
            prep.y.clone(),
            grid.position,
            grid.moment,
        );
        let (problem, report) = solver(params.tolerance, params.patience).minimize(problem);
        let r = problem.residual_norm();
        if r.is_finite() && best.as_ref().is_none_or(|b| r < b.0.residual_norm()) {
            best = Some((problem, report, grid));
        }
    }
    let Some((problem, report, grid)) = best else {
        return Err(Error::Numerical(
            "dipole fit: LM ended at a non-finite point from every start; check the channel geometry".into(),
        ));
    };
    let converged = converged(&report.termination);
    let position = problem.position();
    let moment = problem.moment();
    let residual = problem.residual_norm();
    let gof = 1.0 - (residual / problem.y_norm).powi(2);
    if !(gof.is_finite() && position.iter().chain(moment.iter()).all(|v| v.is_finite())) {
        return Err(Error::Numerical(format!(
            "dipole fit: LM ended at a non-finite point ({:?}); check the channel geometry",
            report.termination
        )));
    }
    if gof < params.min_gof {
        return Err(Error::Numerical(format!(
            "dipole fit: goodness of fit {gof:.4} is below min_gof {} (position ({:.4}, {:.4}, \
             {:.4}) m); the data may not come from one dipole, or bad channels need masking",
            params.min_gof, position.x, position.y, position.z
        )));
    }
    let covariance = problem.covariance(params.noise_sd);
    let sd_position = covariance
        .as_ref()
        .map(|c| ((c[(0, 0)] + c[(1, 1)] + c[(2, 2)]) / 3.0).sqrt());
    Ok(DipoleFit {
        position,
        moment,
        gof,
        residual,
        evaluations: report.number_of_evaluations,
        converged,
        covariance,
        sd_position,
        grid,
        used: prep.used,
    })
}

/// Checks the option values.
fn validate(p: &DipoleParams) -> Result<(), Error> {
    let bad = |what: String| Err(Error::InvalidOption(format!("dipole: {what}")));
    if !(p.spacing.is_finite() && p.spacing > 0.0) {
        return bad(format!("spacing {} must be finite and positive", p.spacing));
    }
    if !(p.coarse_spacing.is_finite() && p.coarse_spacing >= 0.0) {
        return bad(format!(
            "coarse_spacing {} must be finite and non-negative",
            p.coarse_spacing
        ));
    }
    if !(p.min_sensor_distance.is_finite() && p.min_sensor_distance >= 0.0) {
        return bad(format!(
            "min_sensor_distance {} must be finite and non-negative",
            p.min_sensor_distance
        ));
    }
    if p.min_gof.is_nan() || p.min_gof > 1.0 {
        return bad(format!("min_gof {} must be at most 1", p.min_gof));
    }
    if let Some(s) = p.noise_sd {
        if !(s.is_finite() && s > 0.0) {
            return bad(format!("noise_sd {s} must be finite and positive"));
        }
    }
    if !(p.tolerance.is_finite() && p.tolerance > 0.0) {
        return bad(format!(
            "tolerance {} must be finite and positive",
            p.tolerance
        ));
    }
    if p.patience == 0 {
        return bad("patience must be at least 1".into());
    }
    match p.region {
        SearchRegion::SensorBox { margin } if !margin.is_finite() => {
            bad(format!("region margin {margin} must be finite"))
        }
        SearchRegion::Box { min, max }
            if !(min.iter().chain(max.iter()).all(|v| v.is_finite())
                && (0..3).all(|k| min[k] <= max[k])) =>
        {
            bad(format!(
                "region box min {:?} max {:?} must be finite with min ≤ max",
                min.as_slice(),
                max.as_slice()
            ))
        }
        _ => Ok(()),
    }
}

/// The used channels, as contiguous arrays.
struct Prepared {
    pos: Vec<Vec3>,
    gn: Vec<Vec3>,
    y: Vec<f64>,
    used: Vec<bool>,
}

impl Prepared {
    fn new(channels: &[SensorChannel], data: &[f64], mask: Option<&[bool]>) -> Result<Self, Error> {
        if data.len() != channels.len() {
            return Err(Error::Inconsistent(format!(
                "dipole: {} data for {} channels; give one output per channel (NaN if missing)",
                data.len(),
                channels.len()
            )));
        }
        if let Some(m) = mask {
            if m.len() != channels.len() {
                return Err(Error::Inconsistent(format!(
                    "dipole: mask has {} entries for {} channels",
                    m.len(),
                    channels.len()
                )));
            }
        }
        let mut prep = Prepared {
            pos: Vec::new(),
            gn: Vec::new(),
            y: Vec::new(),
            used: vec![false; channels.len()],
        };
        for (i, (c, &y)) in channels.iter().zip(data).enumerate() {
            if !(y.is_finite() && mask.is_none_or(|m| m[i])) {
                continue;
            }
            let gn = c.vector_gain();
            if !(c.position.iter().chain(gn.iter()).all(|v| v.is_finite())) {
                return Err(Error::InvalidOption(format!(
                    "dipole: channel {i} has a non-finite position or gain, or a zero axis; \
                     fix it or mask it out"
                )));
            }
            prep.pos.push(c.position);
            prep.gn.push(gn);
            prep.y.push(y);
            prep.used[i] = true;
        }
        let n = prep.y.len();
        if n < 6 {
            return Err(Error::NotEnoughData(format!(
                "dipole: {n} usable channels (masked-in, finite data), at least 6 are needed"
            )));
        }
        if prep.y.iter().all(|&y| y == 0.0) {
            return Err(Error::NotEnoughData(
                "dipole: all used data are zero; there is no source to localize".into(),
            ));
        }
        Ok(prep)
    }

    /// ‖y‖².
    fn y_norm2(&self) -> f64 {
        self.y.iter().map(|y| y * y).sum()
    }

    /// The search box.
    fn region(&self, region: &SearchRegion) -> Result<(Vec3, Vec3), Error> {
        let (min, max) = match *region {
            SearchRegion::Box { min, max } => (min, max),
            SearchRegion::SensorBox { margin } => {
                let mut lo = Vec3::repeat(f64::INFINITY);
                let mut hi = Vec3::repeat(f64::NEG_INFINITY);
                for p in &self.pos {
                    lo = lo.inf(p);
                    hi = hi.sup(p);
                }
                (lo.add_scalar(-margin), hi.add_scalar(margin))
            }
        };
        if (0..3).any(|k| min[k] > max[k]) {
            return Err(Error::InvalidOption(
                "dipole: the search region is empty (a negative margin larger than the array?)"
                    .into(),
            ));
        }
        Ok((min, max))
    }

    /// Step 1 of the module docs.
    fn grid(&self, params: &DipoleParams) -> Result<GridFit, Error> {
        self.candidates(params)?
            .into_iter()
            .next()
            .ok_or_else(|| Error::Numerical("dipole grid search: no candidate".into()))
    }

    /// The grid search's candidates, best first: the best fine-lattice point around each of the
    /// [`COARSE_CANDIDATES`] best coarse points (or the single best point of a full fine search).
    fn candidates(&self, params: &DipoleParams) -> Result<Vec<GridFit>, Error> {
        let (min, max) = self.region(&params.region)?;
        let min_d2 = params.min_sensor_distance.powi(2);
        let fine = Lattice::new(min, max, params.spacing);
        let packed = Packed::new(self);
        let mut points = 0usize;
        let mut found: Vec<(f64, Vec3, Vec3)> = Vec::new();
        let mut consider = |r0: Vec3, best: &mut Option<(f64, Vec3, Vec3)>| {
            points += 1;
            if let Some((e, m)) = packed.linear_fit(&r0, min_d2) {
                if best.is_none_or(|b| e > b.0) {
                    *best = Some((e, r0, m));
                }
            }
        };
        if params.coarse_spacing <= params.spacing {
            fine.checked_total()?;
            let mut best = None;
            for idx in fine.indices(fine.full()) {
                consider(fine.point(idx), &mut best);
            }
            found.extend(best);
        } else {
            let coarse = Lattice::new(min, max, params.coarse_spacing);
            coarse.checked_total()?;
            // The best coarse points, best first.
            let mut top: Vec<(f64, Vec3)> = Vec::with_capacity(COARSE_CANDIDATES + 1);
            let mut coarse_points = 0usize;
            for idx in coarse.indices(coarse.full()) {
                let r0 = coarse.point(idx);
                coarse_points += 1;
                if let Some((e, _)) = packed.linear_fit(&r0, min_d2) {
                    let at = top.iter().position(|t| e > t.0).unwrap_or(top.len());
                    if at < COARSE_CANDIDATES {
                        top.insert(at, (e, r0));
                        top.truncate(COARSE_CANDIDATES);
                    }
                }
            }
            for (_, c) in &top {
                let mut best = None;
                for idx in fine.indices(fine.around(c, 0.5 * params.coarse_spacing)) {
                    consider(fine.point(idx), &mut best);
                }
                found.extend(best);
            }
            points += coarse_points;
        }
        if found.is_empty() {
            return Err(Error::Numerical(format!(
                "dipole grid search: none of {points} lattice points is admissible (all within \
                 min_sensor_distance of a sensor, or the moment is undetermined)"
            )));
        }
        found.sort_by(|a, b| b.0.total_cmp(&a.0));
        Ok(found
            .into_iter()
            .map(|(explained, position, m)| GridFit {
                position,
                moment: m / MU0_4PI,
                gof: explained / self.y_norm2(),
                points,
            })
            .collect())
    }
}

/// How many coarse-lattice points the grid search refines, each then started from by LM (module
/// docs, step 1).
pub const COARSE_CANDIDATES: usize = 4;

/// Lanes of the grid kernel (its loops over channels are written four channels at a time, which the
/// compiler turns into SIMD code).
const LANES: usize = 4;

/// The used channels in structure-of-arrays form for the grid kernel, padded to a multiple of
/// [`LANES`] with copies of channel 0 of zero gain and zero datum (they add exactly nothing).
struct Packed {
    px: Vec<f64>,
    py: Vec<f64>,
    pz: Vec<f64>,
    gx: Vec<f64>,
    gy: Vec<f64>,
    gz: Vec<f64>,
    y: Vec<f64>,
}

impl Packed {
    fn new(prep: &Prepared) -> Self {
        let n = prep.y.len();
        let len = n.div_ceil(LANES) * LANES;
        let pad = |v: &mut Vec<f64>, value: f64| v.resize(len, value);
        let first = prep.pos.first().copied().unwrap_or_else(Vec3::zeros);
        let mut out = Packed {
            px: prep.pos.iter().map(|p| p.x).collect(),
            py: prep.pos.iter().map(|p| p.y).collect(),
            pz: prep.pos.iter().map(|p| p.z).collect(),
            gx: prep.gn.iter().map(|g| g.x).collect(),
            gy: prep.gn.iter().map(|g| g.y).collect(),
            gz: prep.gn.iter().map(|g| g.z).collect(),
            y: prep.y.clone(),
        };
        pad(&mut out.px, first.x);
        pad(&mut out.py, first.y);
        pad(&mut out.pz, first.z);
        pad(&mut out.gx, 0.0);
        pad(&mut out.gy, 0.0);
        pad(&mut out.gz, 0.0);
        pad(&mut out.y, 0.0);
        out
    }

    /// The explained sum of squares (Aᵀy)·m' and the moment m' = μ0/(4π) m at `r0`, or `None` if
    /// `r0` is within √`min_d2` of a sensor or AᵀA is not positive definite.
    fn linear_fit(&self, r0: &Vec3, min_d2: f64) -> Option<(f64, Vec3)> {
        // The factor μ0/(4π) is left out of A (A' = A/(μ0/4π)) and put back into the moment.
        // Sums, per lane: AᵀA (00, 01, 02, 11, 12, 22) and Aᵀy (0, 1, 2); and the least r².
        let mut s = [[0.0f64; LANES]; 9];
        let mut r2min = [f64::INFINITY; LANES];
        let chunks = self
            .px
            .chunks_exact(LANES)
            .zip(self.py.chunks_exact(LANES))
            .zip(self.pz.chunks_exact(LANES))
            .zip(self.gx.chunks_exact(LANES))
            .zip(self.gy.chunks_exact(LANES))
            .zip(self.gz.chunks_exact(LANES))
            .zip(self.y.chunks_exact(LANES));
        for ((((((px, py), pz), gx), gy), gz), y) in chunks {
            for l in 0..LANES {
                let (dx, dy, dz) = (px[l] - r0.x, py[l] - r0.y, pz[l] - r0.z);
                let r2 = dx * dx + dy * dy + dz * dz;
                let inv2 = 1.0 / r2;
                let inv3 = inv2 * inv2.sqrt();
                let gd = 3.0 * (gx[l] * dx + gy[l] * dy + gz[l] * dz) * inv2;
                let ax = (dx * gd - gx[l]) * inv3;
                let ay = (dy * gd - gy[l]) * inv3;
                let az = (dz * gd - gz[l]) * inv3;
                s[0][l] += ax * ax;
                s[1][l] += ax * ay;
                s[2][l] += ax * az;
                s[3][l] += ay * ay;
                s[4][l] += ay * az;
                s[5][l] += az * az;
                s[6][l] += ax * y[l];
                s[7][l] += ay * y[l];
                s[8][l] += az * y[l];
                r2min[l] = if r2 < r2min[l] { r2 } else { r2min[l] };
            }
        }
        let r2 = r2min.iter().fold(f64::INFINITY, |a, &b| a.min(b));
        if !(r2 >= min_d2 && r2 > 0.0) {
            return None;
        }
        let t: [f64; 9] = std::array::from_fn(|k| s[k].iter().sum());
        let ata = Mat3::new(t[0], t[1], t[2], t[1], t[3], t[4], t[2], t[4], t[5]);
        let aty = Vec3::new(t[6], t[7], t[8]);
        let m = ata.cholesky()?.solve(&aty);
        let explained = aty.dot(&m);
        explained.is_finite().then_some((explained, m))
    }
}

/// A cubic lattice min + step·(i, j, k) filling a box.
struct Lattice {
    min: Vec3,
    step: f64,
    count: [usize; 3],
}

impl Lattice {
    fn new(min: Vec3, max: Vec3, step: f64) -> Self {
        let mut count = [1usize; 3];
        for (k, c) in count.iter_mut().enumerate() {
            // Saturating float-to-int conversion (NaN gives 0); `checked_total` catches huge values.
            *c = (((max[k] - min[k]) / step + 1e-9).floor() as usize).saturating_add(1);
        }
        Lattice { min, step, count }
    }

    /// The number of points, or an error if it exceeds [`MAX_GRID_POINTS`].
    fn checked_total(&self) -> Result<usize, Error> {
        let total = self
            .count
            .iter()
            .try_fold(1usize, |a, &c| a.checked_mul(c))
            .unwrap_or(usize::MAX);
        if total > MAX_GRID_POINTS {
            return Err(Error::InvalidOption(format!(
                "dipole: a grid of step {} m over the region has {total} points (limit \
                 {MAX_GRID_POINTS}); use a larger spacing or coarse_spacing, or a smaller region",
                self.step
            )));
        }
        Ok(total)
    }

    fn full(&self) -> [[usize; 2]; 3] {
        [
            [0, self.count[0] - 1],
            [0, self.count[1] - 1],
            [0, self.count[2] - 1],
        ]
    }

    /// Index ranges (inclusive) of the lattice points within ± `half` of `c` per axis.
    fn around(&self, c: &Vec3, half: f64) -> [[usize; 2]; 3] {
        let mut out = [[0usize; 2]; 3];
        for (k, o) in out.iter_mut().enumerate() {
            let lo = ((c[k] - half - self.min[k]) / self.step - 1e-9)
                .ceil()
                .max(0.0);
            let hi = ((c[k] + half - self.min[k]) / self.step + 1e-9).floor();
            let top = (self.count[k] - 1) as f64;
            *o = [lo.min(top) as usize, hi.clamp(0.0, top) as usize];
        }
        out
    }

    fn indices(&self, b: [[usize; 2]; 3]) -> impl Iterator<Item = [usize; 3]> {
        (b[0][0]..=b[0][1]).flat_map(move |i| {
            (b[1][0]..=b[1][1]).flat_map(move |j| (b[2][0]..=b[2][1]).map(move |k| [i, j, k]))
        })
    }

    fn point(&self, idx: [usize; 3]) -> Vec3 {
        self.min + Vec3::new(idx[0] as f64, idx[1] as f64, idx[2] as f64) * self.step
    }
}

/// The joint (r₀, m) least-squares problem of step 2, in the scaled parameters of the module docs:
/// p = ((r₀ − r_start)/L, m/|m_start|), residuals ρ_i = (y_i − ŷ_i)/‖y‖.
#[derive(Debug, Clone)]
pub struct DipoleProblem {
    pos: Vec<Vec3>,
    gn: Vec<Vec3>,
    y: Vec<f64>,
    y_norm: f64,
    origin: Vec3,
    moment_scale: f64,
    p: Vector6<f64>,
}

impl DipoleProblem {
    /// The problem over all `channels` (none is skipped), started at `position` (m), `moment` (A m²).
    ///
    /// # Errors
    /// [`Error::Inconsistent`] if `data` has not one entry per channel, [`Error::InvalidOption`] if
    /// anything is non-finite or all data are zero.
    pub fn new(
        channels: &[SensorChannel],
        data: &[f64],
        position: Vec3,
        moment: Vec3,
    ) -> Result<Self, Error> {
        if data.len() != channels.len() {
            return Err(Error::Inconsistent(format!(
                "dipole: {} data for {} channels",
                data.len(),
                channels.len()
            )));
        }
        let gn: Vec<Vec3> = channels.iter().map(SensorChannel::vector_gain).collect();
        let pos: Vec<Vec3> = channels.iter().map(|c| c.position).collect();
        let finite = pos
            .iter()
            .chain(&gn)
            .chain([&position, &moment])
            .all(|v| v.iter().all(|x| x.is_finite()))
            && data.iter().all(|y| y.is_finite());
        if !finite || data.iter().all(|&y| y == 0.0) {
            return Err(Error::InvalidOption(
                "dipole problem: inputs must be finite and the data not all zero".into(),
            ));
        }
        Ok(Self::from_parts(pos, gn, data.to_vec(), position, moment))
    }

    fn from_parts(
        pos: Vec<Vec3>,
        gn: Vec<Vec3>,
        y: Vec<f64>,
        position: Vec3,
        moment: Vec3,
    ) -> Self {
        let y_norm = y.iter().map(|v| v * v).sum::<f64>().sqrt();
        let ms = moment.norm();
        let moment_scale = if ms.is_finite() && ms > 0.0 { ms } else { 1.0 };
        let mut p = Vector6::zeros();
        p.fixed_rows_mut::<3>(3).copy_from(&(moment / moment_scale));
        DipoleProblem {
            pos,
            gn,
            y,
            y_norm,
            origin: position,
            moment_scale,
            p,
        }
    }

    /// Current position r₀ (m).
    pub fn position(&self) -> Vec3 {
        self.origin + self.p.fixed_rows::<3>(0) * LENGTH_SCALE
    }

    /// Current moment m (A m²).
    pub fn moment(&self) -> Vec3 {
        self.p.fixed_rows::<3>(3) * self.moment_scale
    }

    /// The model outputs ŷ (V) at the current parameters.
    pub fn predict(&self) -> Vec<f64> {
        let dip = Dipole::new(self.position(), self.moment());
        self.pos
            .iter()
            .zip(&self.gn)
            .map(|(p, g)| g.dot(&dip.field(p)))
            .collect()
    }

    /// ‖y − ŷ‖ (V).
    pub fn residual_norm(&self) -> f64 {
        self.predict()
            .iter()
            .zip(&self.y)
            .map(|(f, y)| (y - f).powi(2))
            .sum::<f64>()
            .sqrt()
    }

    /// Covariance of the physical (r₀, m): `noise_sd`² (JᵀJ)⁻¹, or residual-scaled when `None`.
    pub fn covariance(&self, noise_sd: Option<f64>) -> Option<Matrix6<f64>> {
        let n = self.y.len();
        let jac = self.jacobian()?;
        // In scaled form, ρ = (y − ŷ)/‖y‖, so Cov_p = s²/‖y‖² (J_ρᵀ J_ρ)⁻¹.
        let inv = (jac.transpose() * &jac).cholesky()?.inverse();
        let s2 = match noise_sd {
            Some(s) => s * s,
            None if n > 6 => self.residual_norm().powi(2) / (n - 6) as f64,
            None => return None,
        };
        let units = [
            LENGTH_SCALE,
            LENGTH_SCALE,
            LENGTH_SCALE,
            self.moment_scale,
            self.moment_scale,
            self.moment_scale,
        ];
        let f = s2 / (self.y_norm * self.y_norm);
        let cov = Matrix6::from_fn(|i, j| inv[(i, j)] * units[i] * units[j] * f);
        cov.iter().all(|v| v.is_finite()).then_some(cov)
    }
}

impl LeastSquaresProblem<f64, Dyn, U6> for DipoleProblem {
    type ResidualStorage = Owned<f64, Dyn>;
    type JacobianStorage = Owned<f64, Dyn, U6>;
    type ParameterStorage = Owned<f64, U6>;

    fn set_params(&mut self, p: &Vector6<f64>) {
        self.p.copy_from(p);
    }

    fn params(&self) -> Vector6<f64> {
        self.p
    }

    fn residuals(&self) -> Option<OMatrix<f64, Dyn, nalgebra::U1>> {
        let f = self.predict();
        let r = nalgebra::DVector::from_iterator(
            self.y.len(),
            self.y.iter().zip(&f).map(|(y, f)| (y - f) / self.y_norm),
        );
        r.iter().all(|v| v.is_finite()).then_some(r)
    }

    fn jacobian(&self) -> Option<OMatrix<f64, Dyn, U6>> {
        let dip = Dipole::new(self.position(), self.moment());
        let cr = LENGTH_SCALE / self.y_norm;
        let cm = -self.moment_scale / self.y_norm;
        let mut jac = OMatrix::<f64, Dyn, U6>::zeros(self.y.len());
        for (i, (p, g)) in self.pos.iter().zip(&self.gn).enumerate() {
            let (_, jf) = dip.field_and_jacobian(p);
            // ∂ρ/∂p_r = −(L/‖y‖) ∂ŷ/∂r₀ = (L/‖y‖) Jᵀ g.
            let dr = jf.transpose() * g * cr;
            // ∂ρ/∂p_m = −(|m₀|/‖y‖) K g.
            let dm = kernel(&(p - dip.position)) * g * cm;
            for a in 0..3 {
                jac[(i, a)] = dr[a];
                jac[(i, 3 + a)] = dm[a];
            }
        }
        jac.iter().all(|v| v.is_finite()).then_some(jac)
    }
}

/// K(d) = μ0/(4π) (3 d dᵀ/|d|⁵ − I/|d|³), so that B = K m.
fn kernel(d: &Vec3) -> Mat3 {
    let r2 = d.norm_squared();
    let inv3 = 1.0 / (r2 * r2.sqrt());
    (d * d.transpose() * (3.0 / r2) - Mat3::identity()) * (MU0_4PI * inv3)
}
