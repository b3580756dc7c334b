//! Detection of broken excitations (a coil with a bad connector, a drive that failed) and of designed
//! excitations that disagree with the single-coil responses (a wrong drive amplitude, wrong currents
//! in excitations.tsv), and recalibration without them.
//!
//! # Designed against single-coil responses
//!
//! A channel is linear in the field, so a designed excitation E with coil currents i (A) must read
//! what its single coils predict, y_E = Σ_c i_c y_c (V; y_c in V/A), in every channel that has both,
//! whatever the coil models. Per designed excitation the ratio k_ch = y_E / Σ_c i_c y_c is taken over
//! the channels whose prediction is at least [`RobustParams::min_prediction`] of the median one (a
//! small prediction has a meaningless ratio), and its median k over channels, robust to a few bad
//! channels. E is inconsistent if
//!
//! |k − 1| > [`RobustParams::max_inconsistency`] + 3 σ_k,
//!
//! the first term the drift of the drives between sessions and the DAC quantization (the paper
//! simulator, 0.4 % common drift per session and 16-bit DACs, gives |k − 1| up to 1 % at the
//! fluxgate's currents and up to 4 % at the OPMs' 25 times smaller ones; 8 % allowed),
//! σ_k = 1.2533 s/√N the standard error of the median of N ratios of spread s: from the standard errors
//! of the responses when they are known (s the median of the ratios' standard errors), else 1.4826 × the
//! ratios' median absolute deviation. Inconsistent excitations are left out before the broken-coil
//! search. A broken single coil spoils the check of every designed excitation that uses it; so when
//! the search below excludes a single coil, the designed excitations that were left out and need it
//! (a non-zero current in it) are taken back: they cannot be judged.
//!
//! # Broken excitations
//!
//! A broken coil's responses are garbage in *every* channel. Its residuals in a fit that includes it
//! are not a reliable sign: a strong coil drags the fit toward its garbage and spreads the misfit over
//! the other excitations. So each excitation is judged by how well the others *predict* it: for a
//! sample of sensors (up to [`RobustParams::sample`], evenly spread), calibrate without excitation e
//! and take
//!
//! R_e = median_c |y_ce − ŷ_ce| / median_c |y_ce|,
//!
//! where ŷ_ce = **g**_c · B_e(r_c) with the parameters fitted without e. A healthy excitation is
//! predicted to the accuracy of the coil models (R_e ~ their nRMSE, under 5 % for any model that
//! `coilcal calibrate` accepts); a broken one not at all (R_e ~ 1). But while a broken excitation is
//! still in, it spoils the predictions of the others too; so the candidate is the excitation whose
//! removal lets the rest fit best, F_e = median_c of the relative residual of the fit without e, and it
//! is excluded if its R_e is above [`RobustParams::min_relative`]. Then the next round, up to
//! [`RobustParams::max_excluded`] times, and the whole array is calibrated without them. A single bad
//! channel cannot trigger it (the median over channels), nor can a single bad response of one
//! channel; those show in that channel's residual. If the limit is reached and the best remaining
//! candidate still scores above the threshold, it is reported ([`Calibration::limit_reached`]).
//!
//! **Cost: linear in the excitations.** Re-fitting the sample once per excitation per round costs
//! O(E²) (35 s for 2000 excitations). Instead each round fits the sample once and obtains every
//! (F_e, R_e) from that fit by the linearized block deletion. With the weighted residuals ρ and their
//! Jacobian J = ∂ρ/∂θ of a group at its minimum (Jᵀρ = 0), M = JᵀJ, and S the group's observations of
//! excitation e (one per channel), H_SS = J_S M⁻¹ J_Sᵀ, the Gauss–Newton step that deletes S is
//!
//! δθ = M⁻¹ J_Sᵀ (I − H_SS)⁻¹ ρ_S,
//!
//! (Sherman–Morrison–Woodbury on (M − J_SᵀJ_S)⁻¹J_Sᵀ), the residuals become ρ + Jδθ, and at S they are
//! the leave-out prediction residuals ρ_S(−S) = (I − H_SS)⁻¹ ρ_S (divided by the weights: y − ŷ). The
//! remaining residual of channel c, Σ_{i ∈ c} ((ρ_i + J_i δθ)/w_i)² less its S terms, is a quadratic
//! form in δθ whose coefficients (Σ ρ²/w², Σ J_iᵀρ_i/w², Σ J_iᵀJ_i/w²) are summed once per channel; so
//! a round costs O(E) for a fixed sample. A broken coil drags the fit nonlinearly, so the linear scores
//! only rank the candidates: the [`RobustParams::confirm`] best by the linear F_e are re-fitted for
//! real as above, and the choice is made on the real scores.
//!
//! **Searched only where a residual calls for it.** The array is calibrated first with every
//! excitation that passed the consistency check. A broken excitation's garbage is in every
//! channel's responses, so it fails the residual test of the sensors that read it (χ² against the
//! noise and the coil models' errors, as [`calibrate`] judges every fit). Where every channel is
//! `ok` by that test (or says nothing: excluded, no usable data, no start), the search is skipped
//! and that calibration is the result; it runs, as above, where some channel is not `ok` for a
//! reason a broken excitation can cause or where no test was made (unknown noise, a model without
//! an error estimate, the first-order stage). A search that excludes nothing returns that same
//! first calibration, to the bit; so does a skipped one, unless the search would have excluded an
//! excitation that no channel's test notices.
//!
//! This leave-one-out was chosen over a robust loss (Huber) in the LM: the fit stays a plain
//! least-squares problem with an honest covariance, the broken coil is named, and a broken coil is an
//! all-or-nothing fault of the setup rather than scattered outliers.

use std::collections::{HashMap, HashSet};

use levenberg_marquardt::LeastSquaresProblem;
use nalgebra::{DMatrix, DVector};

use super::fit::GroupProblem;
use super::{calibrate, CalibrateParams, Channel, ChannelResult, Excitation, GroupData, Status};
use crate::field::CoilField;

/// Options of [`calibrate_robust`].
#[derive(Clone, Debug)]
pub struct RobustParams {
    /// R_e above which an excitation counts as broken.
    pub min_relative: f64,
    /// Most excitations excluded as broken (0: no search).
    pub max_excluded: usize,
    /// Sensors (groups of channels sharing a position) in the leave-one-out sample.
    pub sample: usize,
    /// Candidates (best by the linearized F_e) re-fitted for real per round.
    pub confirm: usize,
    /// Check designed excitations against the single-coil responses and leave out those that disagree.
    pub check_consistency: bool,
    /// |k − 1| allowed besides the noise: drive drift between sessions and DAC quantization.
    pub max_inconsistency: f64,
    /// Channels whose predicted designed response is smaller than this fraction of the median one
    /// do not enter the ratio.
    pub min_prediction: f64,
}

impl Default for RobustParams {
    fn default() -> Self {
        RobustParams {
            min_relative: 0.2,
            max_excluded: 3,
            sample: 8,
            confirm: 3,
            check_consistency: true,
            max_inconsistency: 0.08,
            min_prediction: 0.2,
        }
    }
}

/// An excitation found broken and left out.
#[derive(Clone, Debug, PartialEq)]
pub struct Excluded {
    /// Its name.
    pub name: String,
    /// R_e when it was excluded: its median prediction error relative to its median response.
    pub score: f64,
}

/// A designed excitation whose responses disagree with its single coils' ([`consistency`]).
#[derive(Clone, Debug, PartialEq)]
pub struct Inconsistent {
    /// Its name.
    pub name: String,
    /// k: the median over channels of y_E / Σ_c i_c y_c.
    pub ratio: f64,
    /// The |k − 1| it was allowed (drift and noise).
    pub tolerance: f64,
    /// Channels in the median.
    pub channels: usize,
}

/// The calibration and what was excluded on the way.
#[derive(Clone, Debug)]
pub struct Calibration {
    /// One result per channel, in input order.
    pub results: Vec<ChannelResult>,
    /// Excitations found broken, in the order they were excluded.
    pub excluded: Vec<Excluded>,
    /// Designed excitations left out because they disagree with the single-coil responses.
    pub inconsistent: Vec<Inconsistent>,
    /// When [`RobustParams::max_excluded`] excitations were excluded and the best remaining candidate
    /// still scores above [`RobustParams::min_relative`]: that candidate, kept in the calibration.
    pub limit_reached: Option<Excluded>,
    /// The channels (indices into `results`) made `poor-fit` because they depend on the
    /// excitation kept at the limit ([`Calibration::limit_reached`]).
    pub dependent: Vec<usize>,
}

fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// The group key of a channel: its sensor in a joint fit, else its name.
fn group_key(c: &Channel, joint: bool) -> &str {
    if joint {
        &c.sensor
    } else {
        &c.name
    }
}

/// The leave-one-out sample: the channels of up to `size` sensors, evenly spread over the input,
/// among channels with enough responses to lose one.
fn sample(channels: &[Channel], joint: bool, size: usize) -> Vec<Channel> {
    let mut seen: HashSet<&str> = HashSet::new();
    let mut keys: Vec<&str> = Vec::new();
    for c in channels
        .iter()
        .filter(|c| !c.excluded && c.responses.len() > 6)
    {
        let k = group_key(c, joint);
        if seen.insert(k) {
            keys.push(k);
        }
    }
    let step = keys.len().div_ceil(size.max(1)).max(1);
    let chosen: HashSet<&str> = keys.iter().step_by(step).copied().collect();
    channels
        .iter()
        .filter(|c| chosen.contains(group_key(c, joint)))
        .cloned()
        .collect()
}

/// Whether a result is a fit whose numbers mean something for scoring (it may be poor: a broken
/// excitation still in makes it so).
fn fitted(r: &ChannelResult) -> bool {
    matches!(
        r.status,
        Status::Ok | Status::PoorFit | Status::OutsideModel
    ) && r
        .position
        .iter()
        .chain(r.gain_vector.iter())
        .all(|v| v.is_finite())
}

/// (F_e, R_e) of excitation `e` by re-fitting `sampled` without it (NaN where no sampled channel has
/// it or none calibrates without it).
pub fn refit_score(
    model: &dyn CoilField,
    excitations: &[Excitation],
    sampled: &[Channel],
    params: &CalibrateParams,
    e: usize,
) -> (f64, f64) {
    if !sampled
        .iter()
        .any(|c| c.responses.iter().any(|r| r.excitation == e))
    {
        return (f64::NAN, f64::NAN);
    }
    let without: Vec<Channel> = sampled
        .iter()
        .map(|c| {
            let mut c = c.clone();
            c.responses.retain(|r| r.excitation != e);
            c
        })
        .collect();
    let results = calibrate(model, excitations, &without, params);
    let (mut err, mut size, mut fit) = (Vec::new(), Vec::new(), Vec::new());
    for (c, r) in sampled.iter().zip(&results) {
        if !fitted(r) {
            continue;
        }
        fit.push(r.rel_residual);
        for x in c
            .responses
            .iter()
            .filter(|x| x.excitation == e && x.value.is_finite())
        {
            let b = model.excitation_field(&excitations[e].beta, &r.position);
            // A designed excitation is read along the tilted gain where the refit has one.
            let reading = match &r.tilt {
                super::TiltOutcome::Fitted { tilt, .. } if !excitations[e].is_single_coil() => {
                    r.gain_vector + tilt
                }
                _ => r.gain_vector,
            };
            err.push((x.value - reading.dot(&b)).abs());
            size.push(x.value.abs());
        }
    }
    (median(&mut fit), median(&mut err) / median(&mut size))
}

/// Per channel of a group, the sums that make its residual after a parameter step δ a quadratic
/// form: Σ(ρ/w)² + 2δᵀΣJᵀρ/w² + δᵀ(ΣJᵀJ/w²)δ, and Σy².
struct ChannelSums {
    rr: f64,
    jr: DVector<f64>,
    jj: DMatrix<f64>,
    yy: f64,
}

/// The linearized (F_e, R_e) of every excitation from one fit of `sampled` (see the module doc;
/// NaN where no fitted sampled channel has e): each group's fit with each excitation deleted
/// (`Deletions::add_group`), F_e the median relative residual of the fitted channels (those of
/// groups without e at their own), R_e the median |prediction error| of e's responses over their
/// median size.
pub fn excitation_scores(
    model: &dyn CoilField,
    excitations: &[Excitation],
    sampled: &[Channel],
    params: &CalibrateParams,
) -> Vec<(f64, f64)> {
    let n_exc = excitations.len();
    let results = calibrate(model, excitations, sampled, params);
    let groups = fitted_groups(sampled, &results, params.joint);
    let mut deletions = Deletions {
        fit_changed: vec![Vec::new(); n_exc],
        err: vec![Vec::new(); n_exc],
        size: vec![Vec::new(); n_exc],
    };
    for members in &groups {
        let data = fitted_rows(excitations, sampled, &results, members);
        let gains: Vec<_> = members.iter().map(|&i| results[i].gain_vector).collect();
        let tilt = data.fitted_tilt(
            excitations,
            &members.iter().map(|&i| &results[i]).collect::<Vec<_>>(),
        );
        let position = results[members[0]].position;
        let problem = match &tilt {
            Some((spec, tilts)) => GroupProblem::with_tilt(
                model,
                &data.table,
                &data.observations,
                position,
                &gains,
                spec,
                tilts,
            ),
            None => data.problem(model, position, &gains),
        };
        deletions.add_group(&problem, &data, members);
    }
    let baseline: Vec<(usize, f64)> = groups
        .iter()
        .flatten()
        .map(|&i| (i, results[i].rel_residual))
        .collect();
    let Deletions {
        fit_changed,
        mut err,
        mut size,
    } = deletions;
    (0..n_exc)
        .map(|e| {
            if err[e].is_empty() {
                return (f64::NAN, f64::NAN);
            }
            let changed: HashMap<usize, f64> = fit_changed[e].iter().copied().collect();
            let mut fit: Vec<f64> = baseline
                .iter()
                .map(|&(i, r)| changed.get(&i).copied().unwrap_or(r))
                .collect();
            (median(&mut fit), median(&mut err[e]) / median(&mut size[e]))
        })
        .collect()
}

/// The groups of the fitted channels of `sampled` (indices into it), in order of first
/// appearance.
fn fitted_groups(sampled: &[Channel], results: &[ChannelResult], joint: bool) -> Vec<Vec<usize>> {
    let mut groups: Vec<Vec<usize>> = Vec::new();
    let mut index: HashMap<&str, usize> = HashMap::new();
    for (i, c) in sampled.iter().enumerate() {
        if !fitted(&results[i]) {
            continue;
        }
        let g = *index.entry(group_key(c, joint)).or_insert_with(|| {
            groups.push(Vec::new());
            groups.len() - 1
        });
        groups[g].push(i);
    }
    groups
}

/// The rows a group's fit used: its single coils only where its final fit was theirs (the
/// deletion needs the minimum of the fitted rows, Jᵀρ = 0), else every response.
fn fitted_rows(
    excitations: &[Excitation],
    sampled: &[Channel],
    results: &[ChannelResult],
    members: &[usize],
) -> GroupData {
    let chans: Vec<&Channel> = members.iter().map(|&i| &sampled[i]).collect();
    let single_only = members.iter().all(|&i| {
        matches!(
            results[i].final_fit,
            super::FinalFitChoice::SingleCoils { .. }
        )
    });
    let single = single_only
        .then(|| super::single_coil_channels(excitations, &chans))
        .flatten();
    match &single {
        Some(s) => GroupData::new(excitations, &s.iter().collect::<Vec<_>>()),
        None => GroupData::new(excitations, &chans),
    }
}

/// Per excitation, what deleting it from the groups' fits gives (`Deletions::add_group`).
struct Deletions {
    /// The relative residuals of the channels of the groups that have it, after its deletion
    /// (channel index into the sample, residual).
    fit_changed: Vec<Vec<(usize, f64)>>,
    /// Its responses' prediction errors |δy| and sizes |y|.
    err: Vec<Vec<f64>>,
    size: Vec<Vec<f64>>,
}

impl Deletions {
    /// The deletions of each excitation (row) of a group's fit `problem` of `data` (its members'
    /// indices `members`), linearized (module doc): with A = (JᵀJ)⁻¹ J_sᵀ over the row's
    /// observations s, z = (I − J_s A)⁻¹ ρ_s their leave-out residuals (prediction errors z/w) and
    /// δ = A z the parameter step, each channel's residual after it Σ(ρ/w)² + 2δᵀΣJᵀρ/w² +
    /// δᵀ(ΣJᵀJ/w²)δ less the row's own part. A row that alone fixes a parameter (leverage 1) is
    /// left out; so is a group whose Jacobian is singular.
    fn add_group(&mut self, problem: &GroupProblem, data: &GroupData, members: &[usize]) {
        let (Some(jac), Some(rho)) = (problem.jacobian(), problem.residuals()) else {
            return;
        };
        let Some(inv) = (jac.transpose() * &jac).try_inverse() else {
            return;
        };
        let p = jac.ncols();
        let obs = &data.observations;
        let mut sums: Vec<ChannelSums> = (0..members.len())
            .map(|_| ChannelSums {
                rr: 0.0,
                jr: DVector::zeros(p),
                jj: DMatrix::zeros(p, p),
                yy: 0.0,
            })
            .collect();
        let mut rows: Vec<Vec<usize>> = vec![Vec::new(); data.row_excitation.len()];
        for (i, o) in obs.iter().enumerate() {
            let s = &mut sums[o.channel];
            let w2 = o.weight * o.weight;
            let ji = jac.row(i).transpose();
            s.rr += rho[i] * rho[i] / w2;
            s.jr.axpy(rho[i] / w2, &ji, 1.0);
            s.jj.ger(1.0 / w2, &ji, &ji, 1.0);
            s.yy += o.y * o.y;
            rows[o.excitation].push(i);
        }
        for (row, set) in rows.iter().enumerate() {
            let e = data.row_excitation[row];
            let js = DMatrix::from_fn(set.len(), p, |a, b| jac[(set[a], b)]);
            let rs = DVector::from_fn(set.len(), |a, _| rho[set[a]]);
            let a = &inv * js.transpose();
            let i_h = DMatrix::identity(set.len(), set.len()) - &js * &a;
            // Leverage 1: the others cannot predict e at all (it alone fixes a parameter).
            let Some(z) = i_h.lu().solve(&rs) else {
                continue;
            };
            let delta = &a * &z;
            let mut removed = vec![(0.0, 0.0); members.len()];
            for (k, &i) in set.iter().enumerate() {
                let o = &obs[i];
                let dy = z[k] / o.weight;
                self.err[e].push(dy.abs());
                self.size[e].push(o.y.abs());
                removed[o.channel].0 += dy * dy;
                removed[o.channel].1 += o.y * o.y;
            }
            for (c, s) in sums.iter().enumerate() {
                let ss = s.rr + 2.0 * delta.dot(&s.jr) + (delta.transpose() * &s.jj * &delta)[0]
                    - removed[c].0;
                let rel = (ss.max(0.0) / (s.yy - removed[c].1)).sqrt();
                self.fit_changed[e].push((members[c], rel));
            }
        }
    }
}

/// The designed excitations whose responses disagree with their single coils' (module doc). Only
/// excitations whose every current-carrying coil has a single-coil excitation are checked.
pub fn consistency(
    excitations: &[Excitation],
    channels: &[Channel],
    robust: &RobustParams,
) -> Vec<(usize, Inconsistent)> {
    // The single-coil excitation of each coil: 1 A in it and nothing elsewhere.
    let mut single: HashMap<usize, usize> = HashMap::new();
    for (e, x) in excitations.iter().enumerate() {
        if let Some(c) = x.single_coil() {
            single.entry(c).or_insert(e);
        }
    }
    let singles: HashSet<usize> = single.values().copied().collect();
    let designed: Vec<(usize, Vec<(usize, f64)>)> = excitations
        .iter()
        .enumerate()
        .filter(|(e, _)| !singles.contains(e))
        .filter_map(|(e, x)| {
            let terms: Option<Vec<(usize, f64)>> = x
                .currents
                .iter()
                .enumerate()
                .filter(|(_, &i)| i != 0.0)
                .map(|(c, &i)| single.get(&c).map(|&s| (s, i)))
                .collect();
            terms.filter(|t| !t.is_empty()).map(|t| (e, t))
        })
        .collect();
    if designed.is_empty() {
        return Vec::new();
    }
    // Per designed excitation: (ratio, its standard error if known, |prediction|) per channel.
    let mut per: Vec<Vec<(f64, Option<f64>, f64)>> = vec![Vec::new(); designed.len()];
    let mut lookup: Vec<Option<(f64, Option<f64>)>> = vec![None; excitations.len()];
    for ch in channels.iter().filter(|c| !c.excluded) {
        for r in ch.responses.iter().filter(|r| r.value.is_finite()) {
            lookup[r.excitation] = Some((r.value, r.sd));
        }
        for (d, (e, terms)) in designed.iter().enumerate() {
            let Some((y, sd)) = lookup[*e] else {
                continue;
            };
            let (mut p, mut var, mut known) = (0.0, sd.map_or(0.0, |s| s * s), sd.is_some());
            let mut complete = true;
            for &(s, i) in terms {
                match lookup[s] {
                    Some((v, sv)) => {
                        p += i * v;
                        var += sv.map_or(0.0, |s| i * i * s * s);
                        known &= sv.is_some();
                    }
                    None => complete = false,
                }
            }
            if complete && p != 0.0 {
                per[d].push((y / p, known.then(|| var.sqrt() / p.abs()), p.abs()));
            }
        }
        for r in &ch.responses {
            lookup[r.excitation] = None;
        }
    }
    let mut out = Vec::new();
    for ((e, _), mut list) in designed.iter().zip(per) {
        let typical = median(&mut list.iter().map(|x| x.2).collect::<Vec<_>>());
        list.retain(|x| x.2 >= robust.min_prediction * typical);
        if list.len() < 3 {
            continue;
        }
        let n = list.len();
        let k = median(&mut list.iter().map(|x| x.0).collect::<Vec<_>>());
        let sds: Option<Vec<f64>> = list.iter().map(|x| x.1).collect();
        let spread = match sds {
            Some(mut s) => median(&mut s),
            None => 1.4826 * median(&mut list.iter().map(|x| (x.0 - k).abs()).collect::<Vec<_>>()),
        };
        let tolerance = robust.max_inconsistency + 3.0 * 1.2533 * spread / (n as f64).sqrt();
        if (k - 1.0).abs() > tolerance || !k.is_finite() {
            out.push((
                *e,
                Inconsistent {
                    name: excitations[*e].name.clone(),
                    ratio: k,
                    tolerance,
                    channels: n,
                },
            ));
        }
    }
    out
}

/// The best candidate for exclusion among `current`'s excitations and its real (F_e, R_e): the
/// [`RobustParams::confirm`] best by the linear F_e, re-fitted.
fn best_candidate(
    model: &dyn CoilField,
    excitations: &[Excitation],
    current: &[Channel],
    params: &CalibrateParams,
    robust: &RobustParams,
) -> Option<(usize, f64, f64)> {
    let sampled = sample(current, params.joint, robust.sample);
    let scores = excitation_scores(model, excitations, &sampled, params);
    let mut ranked: Vec<(usize, f64)> = scores
        .iter()
        .enumerate()
        .filter(|(_, (f, r))| f.is_finite() && r.is_finite())
        .map(|(e, &(f, _))| (e, f))
        .collect();
    ranked.sort_by(|a, b| a.1.total_cmp(&b.1));
    ranked
        .iter()
        .take(robust.confirm.max(1))
        .map(|&(e, _)| {
            let (f, r) = refit_score(model, excitations, &sampled, params, e);
            (e, f, r)
        })
        .filter(|(_, f, r)| f.is_finite() && r.is_finite())
        .min_by(|a, b| a.1.total_cmp(&b.1))
}

/// Whether a calibration's residuals leave room for a broken excitation, so that the search for
/// one must run (module doc, "Searched only where a residual calls for it"): some channel is not
/// `ok` for a reason a broken excitation can cause (`poor-fit`, `not-converged`, `outside-model`,
/// `unidentifiable`), or is `ok` without having been tested against the noise and the coil models'
/// errors (no known noise, no model error estimate, the first-order stage: its misfit is NaN).
/// Channels the user excluded, or without usable data or a start, say nothing either way.
fn may_be_broken(results: &[ChannelResult]) -> bool {
    results.iter().any(|r| match r.status {
        // `unverified` is self-calibration's, never calibrate's: as `ok`.
        Status::Ok | Status::Unverified => r.misfit.is_nan(),
        Status::Excluded | Status::BadInput | Status::NoStart => false,
        Status::PoorFit | Status::NotConverged | Status::OutsideModel | Status::Unidentifiable => {
            true
        }
    })
}

/// [`calibrate`], then the exclusion of inconsistent and broken excitations described in the module
/// doc.
pub fn calibrate_robust(
    model: &dyn CoilField,
    excitations: &[Excitation],
    channels: &[Channel],
    params: &CalibrateParams,
    robust: &RobustParams,
) -> Calibration {
    let leave_out = |chs: &mut [Channel], e: usize| {
        for c in chs {
            c.responses.retain(|r| r.excitation != e);
        }
    };
    let mut inconsistent = if robust.check_consistency {
        consistency(excitations, channels, robust)
    } else {
        Vec::new()
    };
    let mut current: Vec<Channel> = channels.to_vec();
    for (e, _) in &inconsistent {
        leave_out(&mut current, *e);
    }
    let mut excluded: Vec<(usize, Excluded)> = Vec::new();
    let mut limit_reached = None;
    // The calibration of `current` as it stands: the result where the search excludes nothing, and
    // what says whether to search at all.
    let mut plain = None;
    if robust.max_excluded > 0 {
        let first = calibrate(model, excitations, &current, params);
        let search = may_be_broken(&first);
        plain = Some(first);
        while let Some((e, _, score)) = search
            .then(|| best_candidate(model, excitations, &current, params, robust))
            .flatten()
        {
            if score <= robust.min_relative {
                break;
            }
            let x = Excluded {
                name: excitations[e].name.clone(),
                score,
            };
            if excluded.len() == robust.max_excluded {
                limit_reached = Some((e, x));
                break;
            }
            excluded.push((e, x));
            leave_out(&mut current, e);
        }
    }
    // A designed excitation that needs an excluded (broken) coil could not be judged: take it back.
    let broken_coils: Vec<usize> = excluded
        .iter()
        .filter_map(|(e, _)| {
            let x = &excitations[*e];
            let nonzero: Vec<usize> = (0..x.currents.len())
                .filter(|&c| x.currents[c] != 0.0)
                .collect();
            (nonzero.len() == 1).then(|| nonzero[0])
        })
        .collect();
    let (back, kept): (Vec<_>, Vec<_>) = inconsistent.into_iter().partition(|(e, _)| {
        broken_coils
            .iter()
            .any(|&c| excitations[*e].currents.get(c).is_some_and(|&i| i != 0.0))
    });
    inconsistent = kept;
    if !back.is_empty() {
        let gone: HashSet<usize> = excluded
            .iter()
            .map(|(e, _)| *e)
            .chain(inconsistent.iter().map(|(e, _)| *e))
            .collect();
        current = channels.to_vec();
        for c in &mut current {
            c.responses.retain(|r| !gone.contains(&r.excitation));
        }
    }
    let mut results = match plain {
        Some(plain) if excluded.is_empty() && back.is_empty() => plain,
        _ => calibrate(model, excitations, &current, params),
    };
    let mut dependent = Vec::new();
    if let Some(kept) = &limit_reached {
        dependent = mark_dependent(
            model,
            excitations,
            &current,
            params,
            robust,
            kept,
            &mut results,
        );
    }
    Calibration {
        results,
        excluded: excluded.into_iter().map(|(_, x)| x).collect(),
        inconsistent: inconsistent.into_iter().map(|(_, x)| x).collect(),
        limit_reached: limit_reached.map(|(_, x)| x),
        dependent,
    }
}

/// When the exclusion limit kept the broken-looking excitation `e` in (`kept`: e and its score):
/// every `ok` channel whose estimate moves without `e` by more than 3 standard deviations of the
/// estimate without it (position, angle or gain) depends on it and is `poor-fit`; the channels `e`
/// does not move stay `ok`. Returns the channels it marked.
fn mark_dependent(
    model: &dyn CoilField,
    excitations: &[Excitation],
    current: &[Channel],
    params: &CalibrateParams,
    robust: &RobustParams,
    kept: &(usize, Excluded),
    results: &mut [ChannelResult],
) -> Vec<usize> {
    let (e, x) = (kept.0, &kept.1);
    let mut marked = Vec::new();
    let mut without = current.to_vec();
    for c in &mut without {
        c.responses.retain(|r| r.excitation != e);
    }
    let other = calibrate(model, excitations, &without, params);
    for (i, (r, o)) in results.iter_mut().zip(&other).enumerate() {
        if r.status != Status::Ok {
            continue;
        }
        let moved = (r.position - o.position).norm();
        let turned = r.axis().dot(&o.axis()).clamp(-1.0, 1.0).acos();
        let gain = (r.gain() - o.gain()).abs() / o.gain();
        let within = |d: f64, sd: f64| d <= 3.0 * sd;
        if fitted(o)
            && within(moved, o.sd_pos)
            && within(turned, o.sd_angle)
            && within(gain, o.sd_gain)
        {
            continue;
        }
        r.status = Status::PoorFit;
        r.message = Some(format!(
            "depends on excitation {}, which looks broken (the others predict its responses with a {:.0} % error) \
             but was kept: the limit of {} excluded excitations was reached; without it the position moves by \
             {:.2} mm. Raise that limit, or check that coil's connector and drive",
            x.name,
            100.0 * x.score,
            robust.max_excluded,
            moved * 1e3
        ));
        marked.push(i);
    }
    marked
}

#[cfg(test)]
mod tests {
    use rand::Rng;

    use super::*;
    use crate::calibrate::fixtures::{model_channels, random_channels, rng};
    use crate::calibrate::Nominal;
    use crate::geometry::{Coil, Element, GeometricModel};
    use crate::Vec3;

    /// 14 dipole coils on a sphere of radius 66 mm with tangential moments, and 12 single-axis
    /// sensors inside it, each with its nominal pose 1 mm off and its noise (sd 0.1 % of its largest
    /// response) known: a geometric model, so every fit is tested against the noise.
    fn dipole_jig() -> (GeometricModel, Vec<Excitation>, Vec<Channel>) {
        let coils: Vec<Coil> = (0..14)
            .map(|c| {
                let (t, p) = (0.3 + 1.1 * (c % 2) as f64, 0.45 * c as f64);
                let dir = Vec3::new(t.sin() * p.cos(), t.sin() * p.sin(), t.cos());
                let along = Vec3::new(-p.sin(), p.cos(), 0.0);
                let element = Element::Dipole {
                    position: dir * 0.066,
                    moment: along * 2e-4,
                };
                Coil::new(&format!("c{c:02}"), vec![element]).unwrap()
            })
            .collect();
        let model = GeometricModel::new(coils, None).unwrap();
        let exc = Excitation::single_coils(&model);
        let truth = random_channels(12, 1, &Vec3::zeros(), 0.04, 2.7e9, 3);
        let mut channels = model_channels(&model, &exc, &truth, 0.0, 4);
        let mut rng = rng(5);
        for (c, t) in channels.iter_mut().zip(&truth) {
            let sd = 1e-3 * c.responses.iter().fold(0.0f64, |a, r| a.max(r.value.abs()));
            for r in &mut c.responses {
                r.value += sd * rng.sample::<f64, _>(rand_distr::StandardNormal);
                r.sd = Some(sd);
            }
            c.nominal = Some(Nominal {
                position: t.position + Vec3::new(1e-3, -0.5e-3, 0.5e-3),
                axis: t.axis,
            });
        }
        (model, exc, channels)
    }

    /// Where every channel passes its residual test the search is skipped and the result is the
    /// plain calibration's to the bit; a broken coil fails the tests, so the search runs and finds it.
    #[test]
    fn the_search_runs_where_a_residual_test_fails_and_finds_the_broken_coil() {
        let (model, exc, channels) = dipole_jig();
        let params = CalibrateParams::default();
        let plain = calibrate(&model, &exc, &channels, &params);
        assert!(plain
            .iter()
            .all(|r| r.status == Status::Ok && r.misfit.is_finite()));
        assert!(!may_be_broken(&plain));
        let run = calibrate_robust(&model, &exc, &channels, &params, &RobustParams::default());
        assert!(run.excluded.is_empty());
        for (a, b) in run.results.iter().zip(&plain) {
            let bits = |r: &ChannelResult| {
                r.position
                    .iter()
                    .chain(r.gain_vector.iter())
                    .chain([r.sd_pos, r.sd_angle, r.sd_gain, r.rel_residual, r.misfit].iter())
                    .map(|v| v.to_bits())
                    .collect::<Vec<_>>()
            };
            assert_eq!(bits(a), bits(b));
        }
        // Coil 3's connector is broken: its responses are noise of the size of a real response.
        let mut rng = rng(6);
        let mut broken = channels.clone();
        for c in &mut broken {
            let typical =
                c.responses.iter().map(|r| r.value.abs()).sum::<f64>() / c.responses.len() as f64;
            for r in c.responses.iter_mut().filter(|r| r.excitation == 3) {
                r.value = typical * rng.sample::<f64, _>(rand_distr::StandardNormal);
            }
        }
        assert!(may_be_broken(&calibrate(&model, &exc, &broken, &params)));
        let run = calibrate_robust(&model, &exc, &broken, &params, &RobustParams::default());
        let names: Vec<&str> = run.excluded.iter().map(|x| x.name.as_str()).collect();
        assert_eq!(names, ["c03"]);
        assert!(run.results.iter().all(|r| r.status == Status::Ok));
    }
}
