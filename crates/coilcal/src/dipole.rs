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
//! # Position: grid search, then Levenberg–Marquardt from every basin
//!
//! 1. **Grid.** The search region ([`SearchRegion`]; by default the bounding box of the used
//!    sensors grown by 5 cm on every side) carries a lattice of step [`DipoleParams::spacing`]
//!    (default 5 mm). Points closer than [`DipoleParams::min_sensor_distance`] to a sensor are
//!    skipped (the model is singular there). gof is first evaluated on the lattice of step
//!    [`DipoleParams::coarse_spacing`] (default 2 cm). The landscape has more than one basin (a
//!    planar array of tangential channels fits a mirror dipole on the other side of the array
//!    nearly as well, and a coarse lattice samples a deep, narrow basin worse than a wide, shallow
//!    one), so the starts are the coarse lattice's *local maxima* (no better point among the 26
//!    neighbours), best first, at most [`MAX_STARTS`] of them, not simply its best points (which
//!    are neighbours in one basin). Each is refined to the best fine-lattice point within ± half a
//!    coarse step per axis and then climbed to a local maximum of the fine lattice. With
//!    `coarse_spacing ≤ spacing` the whole fine lattice is searched and its local maxima are the
//!    starts.
//! 2. **Joint fit.** From each start and its moment, LM minimises Σ_i (y_i − ŷ_i)² over the six
//!    parameters (r₀, m) with the analytic Jacobian
//!
//!    ```text
//!    ∂ŷ_i/∂m  = K(r_i − r₀) **g**_i = a_i,
//!    ∂ŷ_i/∂r₀ = −J(r_i)ᵀ **g**_i,      J_jk = ∂B_j/∂x_k at the field point (symmetric off the dipole),
//!    ```
//!
//!    i.e. moving the dipole is moving every field point the other way. Each LM step needs only
//!    the normal equations JᵀJ (6 × 6), Jᵀρ and ρᵀρ, summed over the channels in one pass, in
//!    parallel in fixed chunks so that the result does not depend on the number of threads (a
//!    tall n × 6 Jacobian and its QR would dominate the cost at 10⁵ channels). The solver works in scaled
//!    parameters r₀ = r_start + L p_r (L = 1 cm) and m = |m_start| p_m, with residuals divided by
//!    ‖y‖, so that all are O(1). One more start is the mirror image of the best fit through the
//!    plane of the sensors (principal axes of their positions), position and moment reflected, so
//!    that the mirror basin is always examined. Every start is first *screened*: fitted to the
//!    loose tolerance [`SCREEN_TOLERANCE`] (a free fit that runs away farther than
//!    [`ESCAPE_MARGIN`] of the region's size outside it is stopped there and redone bounded,
//!    step 3). Screened fits closer than [`CANDIDATE_SEPARATION`] are one basin; only the basins
//!    whose screened residual sum of squares is within [`POLISH_RATIO`] × the ambiguity ratio of
//!    the best one's — the only ones that can win or tie — are *polished* from their screened
//!    state to [`DipoleParams::tolerance`]. A screened fit stops when a step gains less than
//!    10⁻⁶ of its residual, so its residual is within a small fraction of its basin's minimum,
//!    far from the factor 4 that separates the basins left out.
//! 3. **The region bounds the result.** A fit that leaves the region is redone with the position
//!    constrained to the box by the transform r₀,k = c_k + h_k sin p_k (c the box centre, h its
//!    half-widths; the bound transform of MINUIT), so every result lies in the region. A result
//!    within [`BOUNDARY_TOLERANCE`] of a face is flagged ([`DipoleFit::at_region_boundary`]): the
//!    data would fit better outside, and the region, not the data, placed the source.
//! 4. **Distinct candidates.** Fits closer than [`CANDIDATE_SEPARATION`] are one candidate (the
//!    best kept). The best candidate by gof is the answer unless others tie with it (next section).
//!
//! # Mirror ambiguity and the side rule
//!
//! For channels in one plane measuring tangential components the ambiguity is exact: with P the
//! reflection through the plane, a dipole (P r₀, P m) gives the field P B at every point of the
//! plane, whose tangential components are those of B. A curved array breaks the tie only weakly,
//! and noise or a calibration error can undo that. Another candidate *ties* with the best when its
//! residual sum of squares is at most [`DipoleParams::ambiguity_ratio`] (default 2) times the best
//! one's: 2 is about the 99 % point of the F(40, 40) distribution of the ratio of two residual sums
//! of squares of equally good fits, so the data cannot tell them apart. Among tied candidates,
//! [`DipoleParams::side`] chooses — never the noise:
//!
//! - [`Side::Head`] (default): the candidate nearest the centre of the sphere fitted to the used
//!   sensor positions ([`array_centre_of_curvature`], the head an array is wrapped around, i.e. on
//!   its concave side). If the array is too flat to say, a tie is an [`Error::Unidentifiable`] that
//!   names both candidates and asks for a direction;
//! - [`Side::Away`]: the candidate farthest from that centre;
//! - [`Side::Toward`]`(d)`: the candidate farthest along d;
//! - [`Side::BestFit`]: the larger gof, however small the difference.
//!
//! The other tied candidates are reported in [`DipoleFit::rivals`].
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
//! datum is finite (NaN marks a missing or rejected reading). At least six channels must remain;
//! with exactly six the fit has no degrees of freedom ([`DipoleFit::dof`] = 0): it reproduces any
//! data, so its gof of 1 says nothing.

use std::f64::consts::PI;

use levenberg_marquardt::LeastSquaresProblem;
use nalgebra::storage::Owned;
use nalgebra::{Dyn, Matrix6, OMatrix, Vector6, U6};

use crate::field::biot_savart::{Dipole, FieldSource};
use crate::{Error, Mat3, Vec3, MU0};
use rayon::prelude::*;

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

/// Which of several tied candidates (module docs, "Mirror ambiguity and the side rule") is reported.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Side {
    /// The candidate nearest the centre of the sphere fitted to the used sensor positions (the
    /// array's concave side, where the head is); an error on a tie if the array is too flat to say.
    Head,
    /// The candidate farthest from that centre (the convex side).
    Away,
    /// The candidate farthest along this direction (any length but zero).
    Toward(Vec3),
    /// The candidate of larger gof, however small the difference.
    BestFit,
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
    /// Candidates whose residual sum of squares is at most this times the best one's tie with it
    /// (default 2, ≥ 1; module docs).
    pub ambiguity_ratio: f64,
    /// Which tied candidate is reported (default [`Side::Head`]).
    pub side: Side,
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
            ambiguity_ratio: 2.0,
            side: Side::Head,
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

/// A local best fit of the search (module docs, step 4).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Candidate {
    /// Dipole position (m).
    pub position: Vec3,
    /// Dipole moment (A m²).
    pub moment: Vec3,
    /// Goodness of fit 1 − ‖y − ŷ‖²/‖y‖².
    pub gof: f64,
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
    /// Passes over the channels made by LM (each evaluates the residuals and the Jacobian once,
    /// summed into the normal equations), over all the fits of its candidate.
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
    /// Degrees of freedom, used channels − 6; at 0 the fit reproduces any data and gof means nothing.
    pub dof: usize,
    /// Whether the result is within [`BOUNDARY_TOLERANCE`] of the search region's boundary (the
    /// free fit would leave the region; module docs, step 3).
    pub at_region_boundary: bool,
    /// The other candidates that tie with the result (the mirror image, typically), best first;
    /// empty when the data single out one. [`DipoleParams::side`] chose among them.
    pub rivals: Vec<Candidate>,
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

/// The outlier-rejection factor K of [`localize_rejecting`] must be a finite number above 1 (at or
/// below 1 every channel at the RMS residual would go).
///
/// # Errors
/// [`Error::InvalidOption`] otherwise, saying why and what is usual.
pub fn check_rejection_factor(k: f64) -> Result<(), Error> {
    if k.is_finite() && k > 1.0 {
        return Ok(());
    }
    Err(Error::InvalidOption(format!(
        "the outlier-rejection factor K must be a finite number above 1 (a channel is rejected \
         when its residual exceeds K times the RMS residual; 3 to 5 is usual), got {k}"
    )))
}

/// [`localize`] with outlier rejection: after each fit, the used channel with the largest
/// residual |y_i − ŷ_i| is dropped if it exceeds `k` times the RMS residual of the used channels,
/// and the source is fitted again, until no channel exceeds that or 12 channels are left (so that
/// a dipole's 6 parameters stay well over-determined). Returns the last fit and the indices of the
/// rejected channels in the order they were dropped.
///
/// # Errors
/// As [`localize`]; [`Error::InvalidOption`] if `k` is not a finite number above 1 (at or below 1
/// every channel at the RMS residual would go).
pub fn localize_rejecting(
    channels: &[SensorChannel],
    data: &[f64],
    params: &DipoleParams,
    k: f64,
) -> Result<(DipoleFit, Vec<usize>), Error> {
    check_rejection_factor(k)?;
    let mut params = params.clone();
    let mut mask = params
        .mask
        .clone()
        .unwrap_or_else(|| vec![true; channels.len()]);
    let mut rejected = Vec::new();
    loop {
        params.mask = Some(mask.clone());
        let fit = localize(channels, data, &params)?;
        let pred = forward(channels, &fit.position, &fit.moment);
        let used: Vec<usize> = (0..channels.len()).filter(|&i| fit.used[i]).collect();
        let residual = |i: usize| (data[i] - pred[i]).abs();
        let rms =
            (used.iter().map(|&i| residual(i).powi(2)).sum::<f64>() / used.len() as f64).sqrt();
        let worst = used
            .iter()
            .copied()
            .max_by(|&a, &b| residual(a).total_cmp(&residual(b)));
        match worst {
            Some(w) if residual(w) > k * rms && used.len() > 12 => {
                rejected.push(w);
                mask[w] = false;
            }
            _ => return Ok((fit, rejected)),
        }
    }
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
    let (min, max) = prep.region(&params.region)?;
    prep.candidates(&Packed::new(&prep), params, min, max)?
        .into_iter()
        .next()
        .ok_or_else(|| Error::Numerical("dipole grid search: no candidate".into()))
}

/// Localizes one dipole from one output per channel (V): grid search, LM from every basin, the
/// side rule among tied candidates (module docs).
///
/// # Errors
/// - [`Error::Inconsistent`] if `data` or the mask do not have one entry per channel;
/// - [`Error::InvalidOption`] for option values out of range or a used channel with a non-finite
///   position or gain or a zero axis;
/// - [`Error::NotEnoughData`] if fewer than 6 channels are usable or all their data are zero;
/// - [`Error::Unidentifiable`] if candidates tie and [`Side::Head`] cannot tell the head side of a
///   flat array (the message names the candidates);
/// - [`Error::Numerical`] if no lattice point is admissible, the fit becomes non-finite, or its gof
///   is below [`DipoleParams::min_gof`] (the message gives the fit).
pub fn localize(
    channels: &[SensorChannel],
    data: &[f64],
    params: &DipoleParams,
) -> Result<DipoleFit, Error> {
    validate(params)?;
    let prep = Prepared::new(channels, data, params.mask.as_deref())?;
    let (min, max) = prep.region(&params.region)?;
    let packed = Packed::new(&prep);
    let starts = prep.candidates(&packed, params, min, max)?;
    // Screen: every start fitted to a loose tolerance (module docs, step 2).
    let screen = params.tolerance.max(SCREEN_TOLERANCE);
    let fit = |g: &GridFit| {
        prep.fit_from(
            g,
            (g.position, g.moment),
            false,
            min,
            max,
            screen,
            params.patience,
        )
    };
    let mut fits: Vec<LocalFit> = starts.iter().filter_map(fit).collect();
    // The mirror image of the best fit through the sensors' plane: one more start.
    if let (Some(best), Some((centroid, normal))) = (
        fits.iter().min_by(|a, b| a.residual.total_cmp(&b.residual)),
        plane(&prep.pos),
    ) {
        let reflect = |v: Vec3| v - normal * (2.0 * normal.dot(&v));
        let p = (centroid + reflect(best.position - centroid))
            .sup(&min)
            .inf(&max);
        let min_d2 = params.min_sensor_distance.powi(2);
        if let Some((e, m)) = packed.linear_fit(&p, min_d2) {
            let grid = GridFit {
                position: p,
                moment: m / MU0_4PI,
                gof: e / prep.y_norm2(),
                points: best.grid.points,
            };
            fits.extend(fit(&grid));
        }
    }
    // Polish: the distinct screened fits that could tie with the best, to full tolerance.
    let screened = distinct_candidates(fits);
    let limit = screened.first().map_or(0.0, |f| f.residual.powi(2))
        * params.ambiguity_ratio
        * POLISH_RATIO;
    let polished: Vec<LocalFit> = screened
        .into_iter()
        .take_while(|f| f.residual.powi(2) <= limit)
        .filter_map(|f| {
            let mut p = prep.fit_from(
                &f.grid,
                (f.position, f.moment),
                f.bounded,
                min,
                max,
                params.tolerance,
                params.patience,
            )?;
            p.evaluations += f.evaluations;
            Some(p)
        })
        .collect();
    let mut distinct = distinct_candidates(polished);
    if distinct.is_empty() {
        return Err(Error::Numerical(
            "dipole fit: LM ended at a non-finite point from every start; check the channel geometry".into(),
        ));
    }
    let y2 = prep.y_norm2();
    let gof = |f: &LocalFit| 1.0 - f.residual * f.residual / y2;
    let best_r2 = distinct[0].residual.powi(2);
    let tied = distinct
        .iter()
        .take_while(|f| f.residual.powi(2) <= params.ambiguity_ratio * best_r2)
        .count();
    let chosen = if tied > 1 {
        choose_side(params.side, &prep.pos, &distinct[..tied], &gof)?
    } else {
        0
    };
    let rivals: Vec<Candidate> = distinct[..tied]
        .iter()
        .enumerate()
        .filter(|(i, _)| *i != chosen)
        .map(|(_, f)| Candidate {
            position: f.position,
            moment: f.moment,
            gof: gof(f),
        })
        .collect();
    let fit = distinct.swap_remove(chosen);
    let (position, moment, residual) = (fit.position, fit.moment, fit.residual);
    let gof = gof(&fit);
    if !(gof.is_finite() && position.iter().chain(moment.iter()).all(|v| v.is_finite())) {
        return Err(Error::Numerical(
            "dipole fit: LM ended at a non-finite point; check the channel geometry".into(),
        ));
    }
    if gof < params.min_gof {
        return Err(Error::Numerical(format!(
            "dipole fit: goodness of fit {gof:.4} is below min_gof {} (position ({:.4}, {:.4}, \
             {:.4}) m); the data may not come from one dipole, or bad channels need masking",
            params.min_gof, position.x, position.y, position.z
        )));
    }
    let covariance = DipoleProblem::from_parts(
        prep.pos.clone(),
        prep.gn.clone(),
        prep.y.clone(),
        position,
        moment,
    )
    .covariance(params.noise_sd);
    let sd_position = covariance
        .as_ref()
        .map(|c| ((c[(0, 0)] + c[(1, 1)] + c[(2, 2)]) / 3.0).sqrt());
    let at_region_boundary = (0..3).any(|k| {
        position[k] - min[k] < BOUNDARY_TOLERANCE || max[k] - position[k] < BOUNDARY_TOLERANCE
    });
    Ok(DipoleFit {
        position,
        moment,
        gof,
        residual,
        evaluations: fit.evaluations,
        converged: fit.converged,
        covariance,
        sd_position,
        grid: fit.grid,
        dof: prep.y.len() - 6,
        used: prep.used,
        at_region_boundary,
        rivals,
    })
}

/// `fits` sorted best first, those closer than [`CANDIDATE_SEPARATION`] to a better one left out.
fn distinct_candidates(mut fits: Vec<LocalFit>) -> Vec<LocalFit> {
    fits.sort_by(|a, b| a.residual.total_cmp(&b.residual));
    let mut distinct: Vec<LocalFit> = Vec::new();
    for f in fits {
        if distinct
            .iter()
            .all(|d| (d.position - f.position).norm() > CANDIDATE_SEPARATION)
        {
            distinct.push(f);
        }
    }
    distinct
}

/// A free fit farther outside the region than this fraction of its size, per axis, is stopped as
/// running away and redone bounded (module docs, step 3).
pub const ESCAPE_MARGIN: f64 = 0.1;

/// LM tolerance of the screening fits from every start (module docs, step 2).
pub const SCREEN_TOLERANCE: f64 = 1e-6;

/// Screened fits whose residual sum of squares is at most this times
/// [`DipoleParams::ambiguity_ratio`] times the best screened one's are polished to full tolerance
/// (module docs, step 2).
pub const POLISH_RATIO: f64 = 4.0;

/// Fits closer than this are one candidate (m).
pub const CANDIDATE_SEPARATION: f64 = 0.01;

/// A result closer than this to a face of the search region is flagged as on its boundary (m).
pub const BOUNDARY_TOLERANCE: f64 = 1e-4;

/// One LM fit from one start (module docs, steps 2–3).
struct LocalFit {
    position: Vec3,
    moment: Vec3,
    residual: f64,
    evaluations: usize,
    converged: bool,
    /// Whether the fit ended in the bounded parametrisation (step 3).
    bounded: bool,
    grid: GridFit,
}

/// The index in `tied` (best first) of the candidate `side` picks (module docs).
fn choose_side(
    side: Side,
    positions: &[Vec3],
    tied: &[LocalFit],
    gof: &dyn Fn(&LocalFit) -> f64,
) -> Result<usize, Error> {
    let argmax = |score: &dyn Fn(&Vec3) -> f64| {
        (0..tied.len())
            .max_by(|&a, &b| score(&tied[a].position).total_cmp(&score(&tied[b].position)))
            .unwrap_or(0)
    };
    match side {
        Side::BestFit => Ok(0),
        Side::Toward(d) => Ok(argmax(&|p| p.dot(&d))),
        Side::Head | Side::Away => {
            let Some(c) = array_centre_of_curvature(positions) else {
                let list: Vec<String> = tied
                    .iter()
                    .map(|f| {
                        format!(
                            "({:.4}, {:.4}, {:.4}) m gof {:.4}",
                            f.position.x,
                            f.position.y,
                            f.position.z,
                            gof(f)
                        )
                    })
                    .collect();
                return Err(Error::Unidentifiable(format!(
                    "dipole: the data fit equally well at {} (mirror images through the array, typically), \
                     and the array is too flat to tell its head side; give the side as a direction",
                    list.join(" and ")
                )));
            };
            let sign = if side == Side::Head { -1.0 } else { 1.0 };
            Ok(argmax(&|p| sign * (p - c).norm()))
        }
    }
}

/// The plane of `points` by principal axes: their centroid and the unit normal (the axis of least
/// spread); `None` for fewer than 3 points or non-finite values.
fn plane(points: &[Vec3]) -> Option<(Vec3, Vec3)> {
    if points.len() < 3 {
        return None;
    }
    let c = points.iter().sum::<Vec3>() / points.len() as f64;
    let cov = points
        .iter()
        .map(|p| (p - c) * (p - c).transpose())
        .sum::<Mat3>();
    let eig = cov.try_symmetric_eigen(1e-12, 100)?;
    let k = eig.eigenvalues.imin();
    let n: Vec3 = eig.eigenvectors.column(k).into();
    (n.iter().chain(c.iter()).all(|v| v.is_finite())).then_some((c, n.normalize()))
}

/// Least curvature sag an array must show for [`array_centre_of_curvature`] to trust it (m).
pub const MIN_ARRAY_SAG: f64 = 1e-4;

/// The centre of the sphere fitted to `points` (sensor positions, m): the head an array is wrapped
/// around is on this side. `None` when the array is too flat to say: its sag over its extent
/// (R − √(R² − ρ²), ρ the largest distance from the centroid, capped at R) is below
/// [`MIN_ARRAY_SAG`] or below 4 times the RMS distance of the points from the sphere.
///
/// The fit is linear: |p|² = 2 c·p + k in coordinates about the centroid, R² = k + |c|².
pub fn array_centre_of_curvature(points: &[Vec3]) -> Option<Vec3> {
    if points.len() < 4 {
        return None;
    }
    let centroid = points.iter().sum::<Vec3>() / points.len() as f64;
    let mut ata = nalgebra::Matrix4::<f64>::zeros();
    let mut atb = nalgebra::Vector4::<f64>::zeros();
    for p in points {
        let q = p - centroid;
        let row = nalgebra::Vector4::new(2.0 * q.x, 2.0 * q.y, 2.0 * q.z, 1.0);
        ata += row * row.transpose();
        atb += row * q.norm_squared();
    }
    let sol = ata.cholesky()?.solve(&atb);
    let c = Vec3::new(sol[0], sol[1], sol[2]);
    let r2 = sol[3] + c.norm_squared();
    if !(r2.is_finite() && r2 > 0.0) {
        return None;
    }
    let r = r2.sqrt();
    let rho = points
        .iter()
        .map(|p| (p - centroid).norm())
        .fold(0.0, f64::max)
        .min(r);
    let sag = r - (r2 - rho * rho).max(0.0).sqrt();
    let rms = (points
        .iter()
        .map(|p| ((p - centroid - c).norm() - r).powi(2))
        .sum::<f64>()
        / points.len() as f64)
        .sqrt();
    (sag >= MIN_ARRAY_SAG && sag > 4.0 * rms).then_some(centroid + c)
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
    if !(p.ambiguity_ratio.is_finite() && p.ambiguity_ratio >= 1.0) {
        return bad(format!(
            "ambiguity_ratio {} must be finite and at least 1",
            p.ambiguity_ratio
        ));
    }
    if let Side::Toward(d) = p.side {
        if !(d.iter().all(|v| v.is_finite()) && d.norm() > 0.0) {
            return bad(format!(
                "side direction {:?} must be finite and not zero",
                d.as_slice()
            ));
        }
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

    /// LM at `tolerance` from `start` (position, moment) of the grid point `g` (module docs, step
    /// 2), bounded to [`min`, `max`] from the outset if `bounded`, else redone bounded (from
    /// `start`) if it leaves the region (step 3; a free fit that gets farther outside the region
    /// than [`ESCAPE_MARGIN`] times its size is stopped there, as running away); `None` if LM
    /// ends at a non-finite point.
    #[allow(clippy::too_many_arguments)]
    fn fit_from(
        &self,
        g: &GridFit,
        start: (Vec3, Vec3),
        bounded: bool,
        min: Vec3,
        max: Vec3,
        tolerance: f64,
        patience: usize,
    ) -> Option<LocalFit> {
        let run = |bounds: Option<(Vec3, Vec3)>| {
            let mut problem = DipoleProblem::from_parts(
                self.pos.clone(),
                self.gn.clone(),
                self.y.clone(),
                start.0,
                start.1,
            );
            if let Some((lo, hi)) = bounds {
                problem.bound(lo, hi);
            }
            // A free fit well outside the region (by a tenth of its size) is running away; it
            // is redone bounded anyway, so it stops there.
            let grow = (max - min) * ESCAPE_MARGIN;
            let escape = bounds.is_none().then(|| (min - grow, max + grow));
            let report = levenberg_marquardt(&mut problem, tolerance, patience, escape)?;
            let position = problem.position();
            let residual = problem.residual_norm();
            let finite = residual.is_finite()
                && position
                    .iter()
                    .chain(problem.moment().iter())
                    .all(|v| v.is_finite());
            finite.then(|| LocalFit {
                position,
                moment: problem.moment(),
                residual,
                evaluations: report.evaluations,
                converged: report.converged,
                bounded: bounds.is_some(),
                grid: *g,
            })
        };
        let inside = |p: &Vec3| (0..3).all(|k| min[k] <= p[k] && p[k] <= max[k]);
        let free = if bounded { None } else { run(None) };
        match free {
            Some(f) if inside(&f.position) => Some(f),
            free => {
                let bounded = run(Some((min, max)));
                // Evaluations of both runs count.
                bounded.map(|mut b| {
                    b.evaluations += free.map_or(0, |f| f.evaluations);
                    b.position = b.position.sup(&min).inf(&max);
                    b
                })
            }
        }
    }

    /// The grid search's starts, best first (module docs, step 1): the coarse lattice's local
    /// maxima of gof, at most [`MAX_STARTS`], each refined on the fine lattice (or the fine
    /// lattice's own local maxima when `coarse_spacing ≤ spacing`).
    fn candidates(
        &self,
        packed: &Packed,
        params: &DipoleParams,
        min: Vec3,
        max: Vec3,
    ) -> Result<Vec<GridFit>, Error> {
        let min_d2 = params.min_sensor_distance.powi(2);
        let y2 = self.y_norm2();
        let full = params.coarse_spacing <= params.spacing;
        let fine = Lattice::new(min, max, params.spacing);
        let coarse = if full {
            Lattice::new(min, max, params.spacing)
        } else {
            Lattice::new(min, max, params.coarse_spacing)
        };
        let total = coarse.checked_total()?;
        // gof on the (coarse) lattice, in the order of `indices`; −∞ where inadmissible. f32 keeps
        // the largest allowed lattice at 200 MB; the values only rank the starts.
        let values: Vec<f32> = coarse
            .indices(coarse.full())
            .map(|idx| {
                packed
                    .linear_fit(&coarse.point(idx), min_d2)
                    .map_or(f32::NEG_INFINITY, |(e, _)| (e / y2) as f32)
            })
            .collect();
        let mut points = total;
        let [_, nj, nk] = coarse.count;
        let at = |i: usize, j: usize, k: usize| (i * nj + j) * nk + k;
        let mut maxima: Vec<(f32, [usize; 3])> = Vec::new();
        for idx in coarse.indices(coarse.full()) {
            let [i, j, k] = idx;
            let v = values[at(i, j, k)];
            if v == f32::NEG_INFINITY {
                continue;
            }
            let own = at(i, j, k);
            let is_max = coarse.indices(coarse.around_index(idx)).all(|[a, b, c]| {
                let o = at(a, b, c);
                let w = values[o];
                o == own || w < v || (w == v && o > own)
            });
            if is_max {
                maxima.push((v, idx));
            }
        }
        maxima.sort_by(|a, b| b.0.total_cmp(&a.0));
        maxima.truncate(MAX_STARTS);
        let mut found: Vec<(f64, Vec3, Vec3)> = Vec::new();
        for (_, idx) in &maxima {
            let c = coarse.point(*idx);
            let window = if full {
                [[idx[0], idx[0]], [idx[1], idx[1]], [idx[2], idx[2]]]
            } else {
                fine.around(&c, 0.5 * params.coarse_spacing)
            };
            let mut best: Option<(f64, [usize; 3], Vec3)> = None;
            let mut visit = |f: [usize; 3], best: &mut Option<(f64, [usize; 3], Vec3)>| {
                if !full {
                    points += 1;
                }
                if let Some((e, m)) = packed.linear_fit(&fine.point(f), min_d2) {
                    if best.is_none_or(|b| e > b.0) {
                        *best = Some((e, f, m));
                    }
                }
            };
            for f in fine.indices(window) {
                visit(f, &mut best);
            }
            // Climb to a local maximum of the fine lattice (the window's best can sit on its edge).
            if !full {
                while let Some((_, at, _)) = best {
                    for f in fine.indices(fine.around_index(at)) {
                        visit(f, &mut best);
                    }
                    if best.is_some_and(|b| b.1 == at) {
                        break;
                    }
                }
            }
            // Starts in one basin often climb to the same fine point: fit it once.
            if let Some((e, f, m)) = best {
                let p = fine.point(f);
                if found.iter().all(|(_, q, _)| *q != p) {
                    found.push((e, p, m));
                }
            }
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
                gof: explained / y2,
                points,
            })
            .collect())
    }
}

/// Most starts of LM from the grid (module docs, step 1); one more is the mirror image of the best.
pub const MAX_STARTS: usize = 8;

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
        // Sums AᵀA (00, 01, 02, 11, 12, 22), Aᵀy (0, 1, 2) and the least r², per chunk of
        // channels ([`chunked_sum`]; CHUNK is a multiple of LANES, so chunks keep the padding whole).
        let (t, r2) = chunked_sum(
            self.y.len(),
            ([0.0f64; 9], f64::INFINITY),
            |acc, part| {
                for (a, p) in acc.0.iter_mut().zip(&part.0) {
                    *a += p;
                }
                acc.1 = acc.1.min(part.1);
            },
            |range| self.linear_sums(range, r0),
        );
        if !(r2 >= min_d2 && r2 > 0.0) {
            return None;
        }
        let ata = Mat3::new(t[0], t[1], t[2], t[1], t[3], t[4], t[2], t[4], t[5]);
        let aty = Vec3::new(t[6], t[7], t[8]);
        let m = ata.cholesky()?.solve(&aty);
        let explained = aty.dot(&m);
        explained.is_finite().then_some((explained, m))
    }

    /// The sums of [`Packed::linear_fit`] over the channels in `range` (whole groups of LANES).
    fn linear_sums(&self, range: std::ops::Range<usize>, r0: &Vec3) -> ([f64; 9], f64) {
        // The factor μ0/(4π) is left out of A (A' = A/(μ0/4π)) and put back into the moment.
        let mut s = [[0.0f64; LANES]; 9];
        let mut r2min = [f64::INFINITY; LANES];
        let r = range;
        let chunks = self.px[r.clone()]
            .chunks_exact(LANES)
            .zip(self.py[r.clone()].chunks_exact(LANES))
            .zip(self.pz[r.clone()].chunks_exact(LANES))
            .zip(self.gx[r.clone()].chunks_exact(LANES))
            .zip(self.gy[r.clone()].chunks_exact(LANES))
            .zip(self.gz[r.clone()].chunks_exact(LANES))
            .zip(self.y[r].chunks_exact(LANES));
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
        (std::array::from_fn(|k| s[k].iter().sum()), r2)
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

    /// Index ranges (inclusive) of `idx` and its up to 26 neighbours.
    fn around_index(&self, idx: [usize; 3]) -> [[usize; 2]; 3] {
        std::array::from_fn(|k| {
            [
                idx[k].saturating_sub(1),
                (idx[k] + 1).min(self.count[k] - 1),
            ]
        })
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
    /// Box centre c and half-widths h when the position is bounded: r₀,k = c_k + h_k sin p_k.
    bounds: Option<(Vec3, Vec3)>,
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
            bounds: None,
        }
    }

    /// Bounds the position to the box [`lo`, `hi`] from now on (module docs, step 3), keeping the
    /// current position (moved just inside the box if it is not strictly inside).
    pub fn bound(&mut self, lo: Vec3, hi: Vec3) {
        let start = self.position();
        let c = (lo + hi) * 0.5;
        let h = (hi - lo) * 0.5;
        for k in 0..3 {
            let u = if h[k] > 0.0 {
                ((start[k] - c[k]) / h[k]).clamp(-1.0 + 1e-6, 1.0 - 1e-6)
            } else {
                0.0
            };
            self.p[k] = u.asin();
        }
        self.bounds = Some((c, h));
    }

    /// Current position r₀ (m).
    pub fn position(&self) -> Vec3 {
        match self.bounds {
            None => self.origin + self.p.fixed_rows::<3>(0) * LENGTH_SCALE,
            Some((c, h)) => Vec3::from_fn(|k, _| c[k] + h[k] * self.p[k].sin()),
        }
    }

    /// ∂r₀,k/∂p_k (m).
    fn position_derivative(&self) -> Vec3 {
        match self.bounds {
            None => Vec3::repeat(LENGTH_SCALE),
            Some((_, h)) => Vec3::from_fn(|k, _| h[k] * self.p[k].cos()),
        }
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

    /// Covariance of the physical (r₀, m): `noise_sd`² (JᵀJ)⁻¹, or residual-scaled when `None`
    /// (of the unbounded parametrisation, whatever the bounds).
    pub fn covariance(&self, noise_sd: Option<f64>) -> Option<Matrix6<f64>> {
        if self.bounds.is_some() {
            return Self::from_parts(
                self.pos.clone(),
                self.gn.clone(),
                self.y.clone(),
                self.position(),
                self.moment(),
            )
            .covariance(noise_sd);
        }
        let n = self.y.len();
        let ne = self.normal_equations()?;
        // In scaled form, ρ = (y − ŷ)/‖y‖, so Cov_p = s²/‖y‖² (J_ρᵀ J_ρ)⁻¹.
        let inv = ne.jtj.cholesky()?.inverse();
        let s2 = match noise_sd {
            Some(s) => s * s,
            None if n > 6 => ne.rr * self.y_norm * self.y_norm / (n - 6) as f64,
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

    /// The dipole and the factors of [`jacobian_row`] at the current parameters.
    fn row_factors(&self) -> (Dipole, Vec3, f64) {
        (
            Dipole::new(self.position(), self.moment()),
            self.position_derivative() / self.y_norm,
            -self.moment_scale / self.y_norm,
        )
    }

    /// JᵀJ, Jᵀρ and ρᵀρ at the current parameters in one pass over the channels, in parallel in
    /// fixed chunks ([`chunked_sum`]); `None` if any is not finite.
    fn normal_equations(&self) -> Option<NormalEquations> {
        let (dip, cr, cm) = self.row_factors();
        let ne = chunked_sum(
            self.y.len(),
            NormalEquations::zero(),
            NormalEquations::add,
            |range| {
                let mut s = NormalEquations::zero();
                for i in range {
                    let (f, row) = jacobian_row(&dip, cr, cm, &self.pos[i], &self.gn[i]);
                    let r = (self.y[i] - f) / self.y_norm;
                    s.jtj.syger(1.0, &row, &row, 1.0);
                    s.jtr += row * r;
                    s.rr += r * r;
                }
                s
            },
        );
        let finite = ne.rr.is_finite()
            && ne.jtr.iter().all(|v| v.is_finite())
            && ne.jtj.lower_triangle().iter().all(|v| v.is_finite());
        finite.then(|| NormalEquations {
            jtj: ne.jtj.lower_triangle() + ne.jtj.lower_triangle().transpose()
                - Matrix6::from_diagonal(&ne.jtj.diagonal()),
            ..ne
        })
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
        let (dip, cr, cm) = self.row_factors();
        let mut jac = OMatrix::<f64, Dyn, U6>::zeros(self.y.len());
        for (i, (p, g)) in self.pos.iter().zip(&self.gn).enumerate() {
            let (_, row) = jacobian_row(&dip, cr, cm, p, g);
            jac.row_mut(i).copy_from(&row.transpose());
        }
        jac.iter().all(|v| v.is_finite()).then_some(jac)
    }
}

/// ∂ρ_i/∂p (the row of channel i of the Jacobian, module docs, step 2) and the model output ŷ_i
/// (V), for the dipole `dip` and the factors of [`DipoleProblem::row_factors`]:
/// ∂ρ/∂p_r = (∂r₀/∂p_r/‖y‖) Jᵀ g (moving the dipole is moving the field point the other way) and
/// ∂ρ/∂p_m = −(|m₀|/‖y‖) K g. With d = r_i − r₀, r = |d| and the scalars m·d, d·g, m·g these are
///
/// ```text
/// ŷ   = μ0/(4π) ( 3 (m·d)(d·g)/r⁵ − (m·g)/r³ ),
/// K g = μ0/(4π) ( 3 d (d·g)/r⁵ − g/r³ ),
/// J g = μ0/(4π) ( 3 ((m·d) g + (m·g) d + (d·g) m)/r⁵ − 15 (m·d)(d·g) d/r⁷ )   (J symmetric),
/// ```
///
/// so no 3 × 3 matrix is formed.
fn jacobian_row(dip: &Dipole, cr: Vec3, cm: f64, p: &Vec3, g: &Vec3) -> (f64, Vector6<f64>) {
    let m = &dip.moment;
    let d = p - dip.position;
    let r2 = d.norm_squared();
    let inv3 = MU0_4PI / (r2 * r2.sqrt());
    let inv5 = inv3 / r2;
    let (md, dg, mg) = (m.dot(&d), d.dot(g), m.dot(g));
    let f = 3.0 * md * dg * inv5 - mg * inv3;
    let jg = (g * md + d * mg + m * dg) * (3.0 * inv5) - d * (15.0 * md * dg * inv5 / r2);
    let kg = d * (3.0 * dg * inv5) - g * inv3;
    (
        f,
        Vector6::new(
            jg.x * cr.x,
            jg.y * cr.y,
            jg.z * cr.z,
            kg.x * cm,
            kg.y * cm,
            kg.z * cm,
        ),
    )
}

/// Channels per chunk of the parallel sums over channels. Fixed, and the chunks' partial sums are
/// added in chunk order, so a result does not depend on the number of threads; up to one chunk
/// the sums run on the calling thread.
const CHUNK: usize = 4096;

/// The sums over channels `f(i)` for i in `0..n`, chunk by chunk in parallel (rayon), the chunks'
/// partial sums added in order: deterministic whatever the number of threads ([`CHUNK`]).
fn chunked_sum<T, F>(n: usize, zero: T, add: impl Fn(&mut T, &T) + Sync, f: F) -> T
where
    T: Send + Clone,
    F: Fn(std::ops::Range<usize>) -> T + Sync,
{
    if n <= CHUNK {
        return f(0..n);
    }
    let parts: Vec<T> = (0..n.div_ceil(CHUNK))
        .into_par_iter()
        .map(|c| f(c * CHUNK..((c + 1) * CHUNK).min(n)))
        .collect();
    parts.iter().fold(zero, |mut acc, p| {
        add(&mut acc, p);
        acc
    })
}

/// The Gauss–Newton normal equations of the scaled problem at one parameter vector: JᵀJ, Jᵀρ and
/// ρᵀρ (ρ the scaled residuals).
#[derive(Debug, Clone, Copy)]
struct NormalEquations {
    jtj: Matrix6<f64>,
    jtr: Vector6<f64>,
    rr: f64,
}

impl NormalEquations {
    fn zero() -> Self {
        NormalEquations {
            jtj: Matrix6::zeros(),
            jtr: Vector6::zeros(),
            rr: 0.0,
        }
    }

    fn add(&mut self, o: &Self) {
        self.jtj += o.jtj;
        self.jtr += o.jtr;
        self.rr += o.rr;
    }
}

/// How [`levenberg_marquardt`] ended.
#[derive(Debug, Clone, Copy)]
struct LmReport {
    /// Passes over the channels (each evaluates residuals and Jacobian at one point).
    evaluations: usize,
    /// Whether a convergence test was met (or no step could improve at machine precision).
    converged: bool,
}

/// Levenberg–Marquardt on the normal equations of `problem`, from its current parameters.
///
/// The `levenberg-marquardt` crate needs the residual vector and the n × 6 Jacobian and
/// QR-factors it at every step, which for 10⁵ channels is most of the cost of a fit. With six
/// parameters everything a step needs is JᵀJ (6 × 6), Jᵀρ and ρᵀρ, summed in one pass
/// ([`DipoleProblem::normal_equations`]); the step solves (JᵀJ + λ diag JᵀJ) δ = −Jᵀρ by Cholesky
/// (Marquardt's scaling; λ ÷ 10 after a successful step, × 10 after a failed one). The problem is
/// scaled so that all parameters are O(1) and JᵀJ is well conditioned enough for the normal
/// equations (a fit's accuracy is set by Jᵀρ = 0, which the pass computes to rounding).
///
/// The tests are MINPACK's, at `tolerance`: relative actual and predicted reductions of ρᵀρ both
/// below it, a step below it relative to |p|, or the largest cosine between ρ and a column of J
/// below it; a step that cannot reduce ρᵀρ even at λ = 10¹⁶ means no improvement is possible at
/// machine precision (counted as converged, as in the crate). At most `patience` × 7 passes.
/// With `escape` = (lo, hi), LM stops, not converged, after a step that takes the position
/// outside that box. `None` if the start is not finite.
fn levenberg_marquardt(
    problem: &mut DipoleProblem,
    tolerance: f64,
    patience: usize,
    escape: Option<(Vec3, Vec3)>,
) -> Option<LmReport> {
    let max_evaluations = patience.saturating_mul(7);
    let mut ne = problem.normal_equations()?;
    let mut evaluations = 1;
    let mut lambda = 1e-3;
    let done = |evaluations, converged| {
        Some(LmReport {
            evaluations,
            converged,
        })
    };
    loop {
        if ne.rr == 0.0 {
            return done(evaluations, true);
        }
        let diag = Vector6::from_fn(|k, _| ne.jtj[(k, k)]);
        let cosine = (0..6)
            .map(|k| ne.jtr[k].abs() / (diag[k] * ne.rr).sqrt())
            .fold(0.0, f64::max);
        if cosine <= tolerance {
            return done(evaluations, true);
        }
        if evaluations >= max_evaluations {
            return done(evaluations, false);
        }
        let floor = diag.max() * f64::EPSILON;
        let mut a = ne.jtj;
        for k in 0..6 {
            a[(k, k)] += lambda * diag[k].max(floor);
        }
        let Some(chol) = a.cholesky() else {
            lambda *= 10.0;
            if lambda > 1e16 {
                return done(evaluations, true);
            }
            continue;
        };
        let delta = -chol.solve(&ne.jtr);
        // Predicted reduction of ρᵀρ by the linear model: −2 δ·Jᵀρ − δᵀ JᵀJ δ.
        let predicted = (-2.0 * delta.dot(&ne.jtr) - (ne.jtj * delta).dot(&delta)) / ne.rr;
        let p = problem.p;
        problem.p = p + delta;
        let trial = problem.normal_equations();
        evaluations += 1;
        let actual = trial.map_or(f64::NEG_INFINITY, |t| (ne.rr - t.rr) / ne.rr);
        let small_step = delta.norm() <= tolerance * (p.norm() + tolerance);
        match trial {
            Some(t) if t.rr < ne.rr => {
                ne = t;
                lambda = (lambda / 10.0).max(1e-20);
                if let Some((lo, hi)) = escape {
                    let r = problem.position();
                    if (0..3).any(|k| !(lo[k] <= r[k] && r[k] <= hi[k])) {
                        return done(evaluations, false);
                    }
                }
                if (actual <= tolerance && predicted <= tolerance) || small_step {
                    return done(evaluations, true);
                }
            }
            _ => {
                problem.p = p;
                if (actual.abs() <= tolerance && predicted <= tolerance) || small_step {
                    return done(evaluations, true);
                }
                lambda *= 10.0;
                if lambda > 1e16 {
                    return done(evaluations, true);
                }
            }
        }
    }
}
