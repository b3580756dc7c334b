//! Predicted accuracy before measuring: the Cramér–Rao bound of the sensor calibration (Eq. 2) for a
//! given coil set, drive and noise, and the design of the mapping ([`mapping`]).
//!
//! ## The bound
//!
//! A group of channels c = 1..C sharing the position r (the channels of one `sensor`, as
//! [`crate::calibrate`] fits them jointly) with vector gains **g**_c reads, for every excitation e,
//!
//! y_ce = **g**_c · B_e(r) + ε_ce,   ε_ce ~ N(0, σ_ce²),   σ_ce = |**g**_c| · σ_B,
//!
//! with σ_B the white field noise (T) of the sensor. With θ = (r, **g**_1, …, **g**_C) and the weighted
//! Jacobian J (rows (c, e): ∂y_ce/∂θ / σ_ce, the Jacobian of `crate::calibrate::fit::GroupProblem` at the
//! true parameters), the Fisher information is F = JᵀJ and every unbiased estimator has covariance
//! Σ ⪰ F⁻¹ (Cramér–Rao). Least squares weighted by 1/σ (what `calibrate` does with known noise) reaches
//! it when the noise is small enough for the model to be linear over the error.
//!
//! Reported per channel, from Σ = F⁻¹ (the same definitions as `calibration.tsv`):
//!
//! - `sd_pos` = √(tr Σ_r / 3): the RMS per-axis position error expected (m);
//! - `sd_angle` = √(tr(P Σ_g P)) / |**g**|, P = I − n nᵀ, n = **g**/|**g**|: the RMS of the angle between the
//!   estimated and the true axis (rad), from the 2 × 2 tangent-plane covariance of the unit axis;
//! - `sd_gain` = √(nᵀ Σ_g n) / |**g**|: the relative gain error.
//!
//! None of them depends on the gain: scaling **g** scales the responses and their noise alike. A group
//! whose channels give different positions is predicted at their mean (as `calibrate`'s nominal start).
//!
//! The bound covers the noise only: the coil models are taken as exact. Their errors (mapping placement
//! errors, truncation at lmax) come on top and often dominate; `calibrate`'s reported uncertainties
//! include them, this prediction cannot, since it is made before the coils are measured.
//!
//! ## Drive
//!
//! Excitations are given as field coefficients at the drive actually used ([`peak_drives`]: each single
//! coil at the current that makes its largest field over the mapped volume equal to the requested peak;
//! designed excitations at their currents as given), and every response has the same field noise σ_B.
//! A response reported per ampere (V/A) with standard error σ/I is the same information, so the bound is
//! that of `calibrate` on such data.
//!
//! ## Identifiability
//!
//! The singular values of J, with columns in the solver's units (position in reference radii, each gain
//! in units of its size), give the rank (singular values above 10⁻⁹ of the largest) and the condition
//! number of the linearised system; a rank below the parameter count means an infinite bound. The
//! closed-form start of `calibrate` is checked by [`first_order::identifiability`], whose message names
//! the missing components; a group that fails it gets the status `unidentifiable`, as in `calibrate`,
//! with the bound of a fit that would have had to start elsewhere.
//!
//! ## Suggestions
//!
//! [`suggest`] adds one candidate excitation at a time (a pure VSH component (l, m) at the peak, or a
//! coil of a candidate set at the peak) and ranks the candidates by the worst predicted `sd_pos`.

pub mod mapping;

use levenberg_marquardt::LeastSquaresProblem;
use nalgebra::{DMatrix, SVD};
use rayon::prelude::*;

use crate::calibrate::first_order::{self, LowOrder};
use crate::calibrate::fit::{GroupProblem, Observation};
use crate::calibrate::Excitation;
use crate::field::CoilField;
use crate::model::Model;
use crate::vsh;
use crate::{Error, Vec3};

/// A channel of the geometry to predict for.
#[derive(Clone, Debug)]
pub struct DesignChannel {
    /// Channel name.
    pub name: String,
    /// Channels with the same sensor share one position (joint fit).
    pub sensor: String,
    /// Position (m).
    pub position: Vec3,
    /// Unit sensitive axis.
    pub axis: Vec3,
    /// Gain (V/T); the relative uncertainties do not depend on it.
    pub gain: f64,
}

/// Outcome of a channel's prediction.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DesignStatus {
    /// Identifiable: a finite bound, and `calibrate` can start from the first-order estimate.
    Ok,
    /// The first-order check fails (missing components named), or the Fisher matrix is singular.
    Unidentifiable,
}

impl DesignStatus {
    /// The word written in design.tsv.
    pub fn as_str(&self) -> &'static str {
        match self {
            DesignStatus::Ok => "ok",
            DesignStatus::Unidentifiable => "unidentifiable",
        }
    }
}

/// The predicted (Cramér–Rao) accuracy of one channel.
#[derive(Clone, Debug)]
pub struct Prediction {
    /// Channel name.
    pub channel: String,
    /// Sensor name.
    pub sensor: String,
    /// RMS per-axis position sd (m); infinite when the Fisher matrix is singular.
    pub sd_pos: f64,
    /// Axis sd (rad).
    pub sd_angle: f64,
    /// Relative gain sd.
    pub sd_gain: f64,
    /// Rank of the group's linearised system.
    pub rank: usize,
    /// Number of parameters of the group (3 + 3 per channel).
    pub params: usize,
    /// Condition number of the group's linearised system (scaled parameters).
    pub condition: f64,
    /// Outcome.
    pub status: DesignStatus,
    /// Why, when not ok (names the missing components).
    pub message: Option<String>,
}

/// The covariance bound of one group and its linearised system's rank and condition.
#[derive(Clone, Debug)]
pub struct GroupBound {
    /// F⁻¹ of the physical parameters [r, **g**_1, …] (m², (V/T)²); `None` when F is singular.
    pub covariance: Option<DMatrix<f64>>,
    /// Rank of J.
    pub rank: usize,
    /// σ_max/σ_min of J (scaled parameters).
    pub condition: f64,
}

use crate::calibrate::fit::RANK_TOL;

/// The Cramér–Rao bound of a group of channels sharing one position, every response with field noise
/// `noise` (T). The group's position is the mean of its channels' (as `calibrate`'s nominal start).
pub fn group_bound(
    model: &dyn CoilField,
    excitations: &[Excitation],
    group: &[&DesignChannel],
    noise: f64,
) -> GroupBound {
    let position = group.iter().map(|c| c.position).sum::<Vec3>() / group.len() as f64;
    let gains: Vec<Vec3> = group.iter().map(|c| c.axis * c.gain).collect();
    let table: Vec<f64> = excitations
        .iter()
        .flat_map(|e| e.beta.iter().copied())
        .collect();
    let observations: Vec<Observation> = group
        .iter()
        .enumerate()
        .flat_map(|(c, ch)| {
            let w = 1.0 / (ch.gain.abs() * noise);
            (0..excitations.len()).map(move |e| Observation {
                channel: c,
                excitation: e,
                y: 0.0,
                weight: w,
            })
        })
        .collect();
    let problem = GroupProblem::new(model, &table, &observations, position, &gains);
    let p = 3 + 3 * group.len();
    let Some(jac) = problem.jacobian() else {
        return GroupBound {
            covariance: None,
            rank: 0,
            condition: f64::INFINITY,
        };
    };
    let svd = SVD::new(jac, true, true);
    let sv = &svd.singular_values;
    let top = sv.max();
    let rank = sv.iter().filter(|s| **s > RANK_TOL * top).count();
    let condition = top / sv.min();
    if rank < p || top.is_nan() || top <= 0.0 {
        return GroupBound {
            covariance: None,
            rank,
            condition,
        };
    }
    // F⁻¹ = V S⁻² Vᵀ in scaled parameters, then to physical units.
    let v = svd.v_t.as_ref().expect("v requested").transpose();
    let mut units = vec![model.scale(); 3];
    for g in &gains {
        units.extend([g.norm(); 3]);
    }
    let cov = DMatrix::from_fn(p, p, |i, j| {
        (0..p)
            .map(|k| v[(i, k)] * v[(j, k)] / (sv[k] * sv[k]))
            .sum::<f64>()
            * units[i]
            * units[j]
    });
    GroupBound {
        covariance: Some(cov),
        rank,
        condition,
    }
}

/// Channels grouped by sensor, in order of first appearance.
fn groups(channels: &[DesignChannel]) -> Vec<Vec<usize>> {
    let mut out: Vec<Vec<usize>> = Vec::new();
    let mut index = std::collections::HashMap::new();
    for (i, c) in channels.iter().enumerate() {
        let g = *index.entry(c.sensor.as_str()).or_insert_with(|| {
            out.push(Vec::new());
            out.len() - 1
        });
        out[g].push(i);
    }
    out
}

/// Checks the inputs of [`predict`].
fn check(
    model: &dyn CoilField,
    excitations: &[Excitation],
    channels: &[DesignChannel],
    noise: f64,
) -> Result<(), Error> {
    if !(noise > 0.0 && noise.is_finite()) {
        return Err(Error::InvalidOption(format!(
            "the noise must be a positive field noise in T, got {noise}"
        )));
    }
    if excitations.is_empty() {
        return Err(Error::InvalidOption(
            "no excitations to predict with".into(),
        ));
    }
    if let Some(e) = excitations.iter().find(|e| e.beta.len() != model.terms()) {
        return Err(Error::Inconsistent(format!(
            "excitation `{}` has {} terms, the model {}",
            e.name,
            e.beta.len(),
            model.terms()
        )));
    }
    if let Some(bad) = channels.iter().find(|c| {
        c.gain == 0.0
            || !c.gain.is_finite()
            || !c.axis.iter().all(|a| a.is_finite())
            || c.axis.norm() == 0.0
    }) {
        return Err(Error::Inconsistent(format!(
            "channel {} has a zero or non-finite gain, axis or position",
            bad.name
        )));
    }
    Ok(())
}

/// The predicted accuracy of every channel (in input order), with white field noise `noise` (T) on
/// every response to `excitations` (coefficients at the drive used; see [`peak_drives`]).
pub fn predict(
    model: &dyn CoilField,
    excitations: &[Excitation],
    channels: &[DesignChannel],
    noise: f64,
) -> Result<Vec<Prediction>, Error> {
    check(model, excitations, channels, noise)?;
    // The first-order identifiability check needs a VSH model; otherwise the rank alone decides.
    let low = model.vsh().map(|m| LowOrder::new(m.reference_radius));
    let betas: Vec<&[f64]> = excitations.iter().map(|e| e.beta.as_slice()).collect();
    let per_group: Vec<Vec<(usize, Prediction)>> = groups(channels)
        .par_iter()
        .map(|members| {
            let group: Vec<&DesignChannel> = members.iter().map(|&i| &channels[i]).collect();
            let bound = group_bound(model, excitations, &group, noise);
            let message = low.as_ref().and_then(|low| {
                group
                    .iter()
                    .find_map(|c| first_order::identifiability(low, &betas, Some(c.axis)).err())
            });
            let singular = bound.covariance.is_none();
            let message = message.or_else(|| {
                singular.then(|| {
                    format!(
                        "the linearised system has rank {} of {}: the excitations cannot determine every parameter",
                        bound.rank,
                        3 + 3 * group.len()
                    )
                })
            });
            members
                .iter()
                .enumerate()
                .map(|(c, &i)| {
                    let ch = &channels[i];
                    let (sd_pos, sd_angle, sd_gain) = match &bound.covariance {
                        Some(cov) => crate::calibrate::fit::standard_deviations(
                            cov,
                            c,
                            &(ch.axis * ch.gain),
                        ),
                        None => (f64::INFINITY, f64::INFINITY, f64::INFINITY),
                    };
                    (
                        i,
                        Prediction {
                            channel: ch.name.clone(),
                            sensor: ch.sensor.clone(),
                            sd_pos,
                            sd_angle,
                            sd_gain,
                            rank: bound.rank,
                            params: 3 + 3 * group.len(),
                            condition: bound.condition,
                            status: if message.is_some() {
                                DesignStatus::Unidentifiable
                            } else {
                                DesignStatus::Ok
                            },
                            message: message.clone(),
                        },
                    )
                })
                .collect()
        })
        .collect();
    let mut flat: Vec<(usize, Prediction)> = per_group.into_iter().flatten().collect();
    flat.sort_by_key(|(i, _)| *i);
    Ok(flat.into_iter().map(|(_, p)| p).collect())
}

/// The coefficients `beta` scaled so that the largest field magnitude over `points` is `peak` (T), and
/// the scale factor; `None` if the field vanishes there.
pub fn scale_to_peak(
    model: &dyn CoilField,
    beta: &[f64],
    points: &[Vec3],
    peak: f64,
) -> Option<(Vec<f64>, f64)> {
    let max = points
        .iter()
        .map(|p| model.excitation_field(beta, p).norm())
        .fold(0.0, f64::max);
    if !(max > 0.0 && max.is_finite()) {
        return None;
    }
    let s = peak / max;
    Some((beta.iter().map(|b| b * s).collect(), s))
}

/// One excitation per coil of `model`, named by the coil, at the current (A; returned) that makes its
/// largest field magnitude over `points` (the mapped points, or the reference sphere) equal `peak` (T):
/// the single-coil drive of the calibration protocol.
pub fn peak_drives(
    model: &dyn CoilField,
    points: &[Vec3],
    peak: f64,
) -> Result<(Vec<Excitation>, Vec<f64>), Error> {
    if !(peak > 0.0 && peak.is_finite()) {
        return Err(Error::InvalidOption(format!(
            "the peak must be a positive field in T, got {peak}"
        )));
    }
    let mut out = Vec::new();
    let mut currents = Vec::new();
    for e in Excitation::single_coils(model) {
        let (beta, s) = scale_to_peak(model, &e.beta, points, peak).ok_or_else(|| {
            Error::Inconsistent(format!(
                "coil {} makes no field over the mapped volume in the model",
                e.name
            ))
        })?;
        out.push(Excitation {
            name: e.name,
            beta,
            currents: e.currents.iter().map(|i| i * s).collect(),
        });
        currents.push(s);
    }
    Ok((out, currents))
}

/// The most sensors [`grid_channels`] makes (each with three channels).
pub const MAX_GRID_SENSORS: usize = 50_000;

/// At least what one grid sensor costs a design (bytes): 2 million of them had taken 5.2 GB when the
/// allocator gave up.
const GRID_SENSOR_BYTES: f64 = 2.5e3;

/// Triaxial sensors (three channels along x, y, z, gain 1 V/T) on a cubic grid of spacing `step` (m)
/// through the origin, inside the ball of the model's reference radius: sensors `g0001`…, channels
/// `g0001-x`…. At most [`MAX_GRID_SENSORS`], counted before any is made.
pub fn grid_channels(model: &Model, step: f64) -> Result<Vec<DesignChannel>, Error> {
    let r = model.reference_radius;
    if !(step > 0.0 && step.is_finite()) || r / step > 100.0 {
        return Err(Error::InvalidOption(format!(
            "the grid spacing must be in m between {:.3e} and the mapped radius {r:.3e}, got {step}",
            r / 100.0
        )));
    }
    let n = (r / step).floor() as i64;
    // Count before allocating: each sensor costs its three channels here and its predicted
    // covariance in the design.
    let inside = |i: i64, j: i64, k: i64| {
        Vec3::new(i as f64, j as f64, k as f64).norm() * step <= r * (1.0 + 1e-12)
    };
    let sensors: usize = (-n..=n)
        .flat_map(|i| (-n..=n).map(move |j| (i, j)))
        .map(|(i, j)| (-n..=n).filter(|&k| inside(i, j, k)).count())
        .sum();
    if sensors > MAX_GRID_SENSORS {
        // The ball holds about (4π/3)(r/step)³ points.
        let coarsest = r * (4.0 * std::f64::consts::PI / 3.0 / MAX_GRID_SENSORS as f64).cbrt();
        return Err(Error::InvalidOption(format!(
            "a grid of spacing {step:.3e} m over the mapped radius {r:.3e} m has {sensors} triaxial sensors, more \
             than the {MAX_GRID_SENSORS} a design evaluates in reasonable time and memory (about {:.1} GB here); \
             use a spacing of at least {coarsest:.3e} m",
            sensors as f64 * GRID_SENSOR_BYTES / 1e9
        )));
    }
    let mut out = Vec::with_capacity(3 * sensors);
    let mut s = 0;
    for i in -n..=n {
        for j in -n..=n {
            for k in -n..=n {
                let d = Vec3::new(i as f64, j as f64, k as f64) * step;
                if d.norm() > r * (1.0 + 1e-12) {
                    continue;
                }
                s += 1;
                for (a, axis) in [Vec3::x(), Vec3::y(), Vec3::z()].iter().enumerate() {
                    out.push(DesignChannel {
                        name: format!("g{s:04}-{}", ["x", "y", "z"][a]),
                        sensor: format!("g{s:04}"),
                        position: model.origin + d,
                        axis: *axis,
                        gain: 1.0,
                    });
                }
            }
        }
    }
    Ok(out)
}

/// A candidate excitation for [`suggest`]: a name and its coefficients at the drive it would get.
#[derive(Clone, Debug)]
pub struct Candidate {
    /// `l=2,m=1 (…)` for a component, the coil's name for a coil.
    pub name: String,
    /// Coefficients at the peak drive.
    pub beta: Vec<f64>,
}

/// Every pure VSH component (l, m), l ≤ the model's lmax, as a candidate at `peak` over `points`.
pub fn component_candidates(model: &Model, points: &[Vec3], peak: f64) -> Vec<Candidate> {
    (0..model.basis().len())
        .filter_map(|k| {
            let mut beta = vec![0.0; model.basis().len()];
            beta[k] = 1.0;
            let (l, m) = vsh::degree_order(k);
            scale_to_peak(model, &beta, points, peak).map(|(beta, _)| Candidate {
                name: vsh::component_name(l, m),
                beta,
            })
        })
        .collect()
}

/// Every coil of `candidates` (a model with the same origin, lmax at most the model's) as a candidate at
/// `peak` over `points`.
pub fn coil_candidates(
    model: &Model,
    candidates: &Model,
    points: &[Vec3],
    peak: f64,
) -> Result<Vec<Candidate>, Error> {
    if (candidates.origin - model.origin).norm() > 1e-9 || candidates.lmax() > model.lmax() {
        return Err(crate::Refused::CandidateFrame {
            origin: model.origin.into(),
            lmax: model.lmax(),
            candidate_origin: candidates.origin.into(),
            candidate_lmax: candidates.lmax(),
        }
        .into());
    }
    Ok(candidates
        .coils
        .iter()
        .enumerate()
        .filter_map(|(c, name)| {
            let mut beta = vec![0.0; model.basis().len()];
            for (k, b) in candidates.coefficients.column(c).iter().enumerate() {
                beta[k] = *b;
            }
            scale_to_peak(model, &beta, points, peak).map(|(beta, _)| Candidate {
                name: name.clone(),
                beta,
            })
        })
        .collect())
}

/// The worst (largest) sd_pos, sd_angle and sd_gain over `predictions`.
pub fn worst(predictions: &[Prediction]) -> (f64, f64, f64) {
    predictions.iter().fold((0.0, 0.0, 0.0), |(a, b, c), p| {
        (a.max(p.sd_pos), b.max(p.sd_angle), c.max(p.sd_gain))
    })
}

/// What adding one candidate does.
#[derive(Clone, Debug)]
pub struct Suggestion {
    /// The candidate's name.
    pub name: String,
    /// Worst sd_pos, sd_angle, sd_gain over the channels with it added.
    pub worst: (f64, f64, f64),
    /// Channels unidentifiable with it added.
    pub unidentifiable: usize,
}

/// Each candidate added alone to `excitations`, ranked best first: fewest unidentifiable channels, then
/// the smallest worst sd_pos, then sd_angle.
pub fn suggest(
    model: &Model,
    excitations: &[Excitation],
    channels: &[DesignChannel],
    noise: f64,
    candidates: &[Candidate],
) -> Result<Vec<Suggestion>, Error> {
    let mut out = candidates
        .iter()
        .map(|cand| {
            let mut exc = excitations.to_vec();
            // A candidate is not a coil of the model: no current in the model's coils.
            exc.push(Excitation {
                name: cand.name.clone(),
                beta: cand.beta.clone(),
                currents: vec![0.0; model.coils.len()],
            });
            let p = predict(model, &exc, channels, noise)?;
            Ok(Suggestion {
                name: cand.name.clone(),
                worst: worst(&p),
                unidentifiable: p.iter().filter(|p| p.status != DesignStatus::Ok).count(),
            })
        })
        .collect::<Result<Vec<_>, Error>>()?;
    out.sort_by(|a, b| {
        a.unidentifiable
            .cmp(&b.unidentifiable)
            .then(a.worst.0.total_cmp(&b.worst.0))
            .then(a.worst.1.total_cmp(&b.worst.1))
    });
    Ok(out)
}
