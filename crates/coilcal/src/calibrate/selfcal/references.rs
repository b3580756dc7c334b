//! The reference check: do the references agree with the data?
//!
//! The references fix the gauge of a self-calibration (module doc of [`super`]). When one's given
//! geometry is not what the responses say (a position off in the CAD, a gain from another day, an
//! axis given as the true one where the channel reads along another: an OPM's cross-axis
//! projection error tilts its effective axis by degrees), the fit bends the array and the coil
//! fields to meet it. Every estimate moves, and the residual does not show it: the coefficients
//! absorb the bend, and what is left reads as truncation. On the `paper-realistic` lab, single
//! coils only, references at their true axes, the free channels end 4–14 mm, 13–34° and 5–109 %
//! off with RMS position z 4–12 (seeds 2022–2025), and nothing else warns.
//!
//! **Leave one out.** Each reference sensor (its channels together; each channel alone without a
//! joint fit) is freed in turn, and the problem refitted from the solution
//! ([`super::SelfStart::Solution`]), the other references still fixing the gauge. The freed
//! sensor's parameters θ̂ = [r̂, **ĝ**_1, …] (one position, a vector gain per channel) are compared
//! with the given θ = [r, g_1 n_1, …] (r the mean of its channels' given positions) through the
//! refit's covariance Σ of them ([`super::SelfCalibration::covariances`], which counts the noise,
//! the truncation, the current errors and the uncertainty of the coefficients and of the other
//! channels):
//!
//! χ² = (θ̂ − θ)ᵀ Σ⁻¹ (θ̂ − θ),  k = 3 + 3 · channels degrees of freedom,
//!
//! (a sensor only some of whose channels are references: those join its free channels' group, and
//! θ is the group's position and their gains, k = 3 + 3 · freed channels),
//!
//! told as the one-sided normal deviate of its tail ([`normal_equivalent`]). The full quadratic
//! form matters: the refit places a freed sensor poorly in some directions and well in others, so
//! per-quantity ratios |r̂ − r|/sd_pos miss a shift along a well-determined one (a reference given
//! 3 mm off on the `paper` lab: 2.8 sd by the largest ratio, 14.2 by χ²).
//!
//! **The limit**, [`super::SelfCalParams::reference_check`] = 7 sd (χ² ≈ 84 of 9 for an OPM cell,
//! 9 times its mean): the self-calibration's sd are themselves 1.1–1.9 times too small in RMS z
//! (module doc of [`super`]), which inflates χ² by 1.3–3.6, so a limit of 5 flagged two of 24 healthy
//! cases. Measured, seeds 2022–2025, the largest deviate of a run:
//!
//! | case | largest deviate |
//! |---|---|
//! | `paper`, references at their truth, 8 and 16 channels | 2.4–4.8 |
//! | `paper-realistic`, single coils, references at their effective axes, 8 and 16 | 1.2–5.7 |
//! | the same at their true axes (the failure above) | 17.2–43.4 |
//! | `paper`, 8 references, seed 2022: 2.4 mm and 5.1° off with RMS z up to 2.4 | 9.4 |
//! | `paper`, 8 references (the CLI's test), one given 3 mm off | 14.2 (that one; 4.9 healthy) |
//!
//! Beyond the limit, every free channel's `ok` becomes `poor-fit`, naming the reference that
//! disagrees most: either a reference is wrong, or the estimates are less certain than their sd say
//! (the fourth row: too few references for the sd's linearisation); either way not `ok`. When no
//! reference could be judged, every free channel's `ok` becomes `unverified`: a fit that passed,
//! with nothing to test it against (with two reference cells on the simulated paper dataset, 37 of
//! the 44 free channels are more than 1 mm, 1° or 1 % off). Turned off, the check leaves them
//! `unverified` too.
//!
//! It is a test against the sd, so as strong as they are honest: where they are far too large (the
//! demo's `paper` lab without `--current-sd`, whose designed-current errors the truncation term takes
//! for omitted fields, χ² 0.0–0.1 of 9) it can pass what it would otherwise flag.
//!
//! It needs three reference sensors at least: with two, freeing either leaves one position and the
//! dilation about it free. A refit that cannot be made (a gauge mode left free, too few data) is
//! reported with its reason; when no reference could be freed, the references are not judged. The
//! cost is one refit per reference sensor, from the solution, each one to three times as long as
//! the fit (12–77 LM iterations on healthy paper labs, and its uncertainty): `coilcal
//! self-calibrate` on the `paper` dataset with 4 reference sensors takes 3.7 s instead of 0.64 s
//! (`--reference-check off`), the bench `selfcal_paper_lab_8_refs` 3.70 s instead of 0.352 s.
//! A refit that has not converged within [`REFIT_ITERATIONS`] counts only as disagreement.

use nalgebra::{DMatrix, DVector};

use super::{
    fit_jointly, group_key, Information, Reference, SelfCalParams, SelfCalibration, SelfStart,
};
use crate::calibrate::{Channel, Excitation, Status};
use crate::Vec3;

/// A reference sensor freed and refitted.
#[derive(Clone, Debug)]
pub struct Freed {
    /// The distance of the fitted position from the freed channels' mean given position (m).
    pub distance: f64,
    /// The largest angle between a channel's fitted and given axes (rad).
    pub angle: f64,
    /// The largest relative difference of a channel's fitted gain from its given one (signed).
    pub gain: f64,
    /// χ² = dᵀ Σ⁻¹ d of the sensor's parameters [r, **g**_1, …] against their given values, Σ the
    /// refit's covariance of them.
    pub chi2: f64,
    /// Its degrees of freedom: 3 + 3 · channels, less any direction the covariance does not hold.
    pub dof: usize,
    /// χ² as a one-sided normal deviate ([`normal_equivalent`]): "sd" in the limit.
    pub z: f64,
    /// Whether the refit converged within [`REFIT_ITERATIONS`]. One that did not counts only as
    /// disagreement (z above the limit already), never as agreement.
    pub converged: bool,
    /// The refit's LM iterations.
    pub iterations: usize,
    /// Whether it counts: converged, or not converged but beyond the limit already.
    pub judged: bool,
}

/// Most LM iterations of a refit: 12–77 suffice on healthy paper labs. The refit of a reference
/// that disagrees creeps on for hundreds while it moves away (206 to over 1000 on the
/// `paper-realistic` lab above, 20 ms each); at 200 its deviate is far beyond the limit already
/// (17–43 there).
pub const REFIT_ITERATIONS: usize = 200;

/// The check of one reference sensor.
#[derive(Clone, Debug)]
pub struct ReferenceCheck {
    /// The sensor (or the channel, without a joint fit).
    pub sensor: String,
    /// Its reference channels.
    pub channels: Vec<String>,
    /// Freed and refitted, or why it could not be.
    pub outcome: Result<Freed, String>,
}

impl ReferenceCheck {
    /// One line: the sensor, what the refit found or why there was none.
    pub fn describe(&self) -> String {
        match &self.outcome {
            Ok(f) => format!(
                "freed, reference {} {} {:.2} mm, {:.2} deg and {:+.2} % from its given geometry (chi2 {:.1} of {}: {:.1} sd)",
                self.sensor,
                if f.converged {
                    "fits".to_string()
                } else {
                    format!("had not converged in {REFIT_ITERATIONS} iterations, at")
                },
                f.distance * 1e3,
                f.angle.to_degrees(),
                f.gain * 100.0,
                f.chi2,
                f.dof,
                f.z
            ),
            Err(why) => format!("reference {} could not be freed: {why}", self.sensor),
        }
    }
}

/// The inputs of a self-calibration, as its refits take them.
pub(super) struct Problem<'a> {
    pub coils: &'a [String],
    pub excitations: &'a [Excitation],
    pub channels: &'a [Channel],
    pub references: &'a [Option<Reference>],
    /// The mapping model as information, where it is.
    pub information: Option<Information<'a>>,
    pub params: &'a SelfCalParams,
}

/// Runs the check on `out`, the self-calibration of these inputs, and records it in its report;
/// when the references disagree, every free `ok` channel becomes `poor-fit`, and when none could be
/// judged, `unverified` (module doc).
pub(super) fn check(problem: &Problem, limit: f64, out: &mut SelfCalibration) {
    let Problem {
        coils,
        excitations,
        channels,
        references,
        information,
        params,
    } = *problem;
    // The references that took part (held at their given geometry), by sensor.
    let mut sensors: Vec<(String, Vec<usize>)> = Vec::new();
    for (i, c) in channels.iter().enumerate() {
        if references[i].is_none() || out.results[i].status != Status::Ok {
            continue;
        }
        let key = group_key(c, params.calibrate.joint);
        match sensors.iter_mut().find(|(s, _)| s == key) {
            Some((_, m)) => m.push(i),
            None => sensors.push((key.to_string(), vec![i])),
        }
    }
    let inner = SelfCalParams {
        origin: Some(out.model.origin),
        reference_check: None,
        max_iterations: params.max_iterations.min(REFIT_ITERATIONS),
        ..params.clone()
    };
    let checks: Vec<ReferenceCheck> = sensors
        .iter()
        .map(|(sensor, members)| {
            let mut freed = references.to_vec();
            for &i in members {
                freed[i] = None;
            }
            let outcome = fit_jointly(
                coils,
                excitations,
                channels,
                &freed,
                SelfStart::Solution(out),
                // The solution's scale of the mapping's covariance, held.
                information.map(|(m, _)| {
                    let phi2 = out.report.prior_scale.powi(2);
                    (m, phi2.is_finite().then_some(phi2))
                }),
                &inner,
            )
            .map_err(|e| e.to_string())
            .and_then(|refit| {
                compare(&refit, references, members).map(|f| Freed {
                    iterations: refit.report.iterations,
                    judged: f.converged || f.z > limit,
                    ..f
                })
            });
            ReferenceCheck {
                sensor: sensor.clone(),
                channels: members.iter().map(|&i| channels[i].name.clone()).collect(),
                outcome,
            }
        })
        .collect();
    out.report.reference_checks = checks;
    let worst = out.report.largest_reference_deviate().map(|(c, _)| {
        let z = c.outcome.as_ref().map_or(f64::NAN, |f| f.z);
        (c.describe(), z)
    });
    out.report.references_consistent = worst.as_ref().map(|(_, z)| *z <= limit);
    if let Some((worst, _)) = worst.filter(|(_, z)| *z > limit) {
        let why = format!(
            "reference check failed: {worst} (at most {limit} sd accepted): either the references disagree with \
             the data (a given position, axis or gain that the responses contradict, e.g. an OPM's axis given \
             as its true one where it reads along its session's effective axis) and the array and the coil \
             fields bend to meet them, or the estimates are less certain than their sd say (too few \
             references: add some); check the references, or leave the disagreeing ones out"
        );
        for (i, r) in out.results.iter_mut().enumerate() {
            if references[i].is_none() && r.status == Status::Ok {
                r.status = Status::PoorFit;
                r.message = Some(why.clone());
            }
        }
    }
    if out.report.references_consistent.is_none() {
        let why = if sensors.len() < 3 {
            Unchecked::TooFew(sensors.len())
        } else {
            Unchecked::NoneJudged
        };
        mark_unverified(out, references, why);
    }
    for (c, (_, members)) in out.report.reference_checks.iter().zip(&sensors) {
        for &i in members {
            let r = &mut out.results[i];
            r.message = Some(format!(
                "{}; {}",
                r.message.as_deref().unwrap_or("reference"),
                c.describe()
            ));
        }
    }
}

/// Why the references were not judged.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Unchecked {
    /// The check was turned off.
    Off,
    /// Only this many reference sensors: freeing one leaves the array's scale free.
    TooFew(usize),
    /// No refit of a freed reference could be judged.
    NoneJudged,
}

/// Every free `ok` channel of `out` becomes `unverified`: nothing tested its estimate against a
/// known geometry (module doc), for the reason `why`.
pub(super) fn mark_unverified(
    out: &mut SelfCalibration,
    references: &[Option<Reference>],
    why: Unchecked,
) {
    let cause = match why {
        Unchecked::Off => "the reference check was turned off".to_string(),
        Unchecked::TooFew(n) => format!(
            "the references could not be checked against each other ({n} reference sensor{}; the check \
             frees each in turn, and with fewer than three that leaves the array's scale free; give three \
             or more)",
            if n == 1 { "" } else { "s" }
        ),
        Unchecked::NoneJudged => {
            "no refit of a freed reference sensor could be judged (the report says why)".to_string()
        }
    };
    let message = format!(
        "unverified: {cause}: the fit passed, but nothing tested this estimate against a known geometry, \
         and its errors can be several times its sd"
    );
    for (r, reference) in out.results.iter_mut().zip(references) {
        if reference.is_none() && r.status == Status::Ok {
            r.status = Status::Unverified;
            r.message = Some(message.clone());
        }
    }
}

/// The freed `members`' estimates in `refit` against their given geometry (module doc).
fn compare(
    refit: &SelfCalibration,
    references: &[Option<Reference>],
    members: &[usize],
) -> Result<Freed, String> {
    let mut f = Freed {
        distance: 0.0,
        angle: 0.0,
        gain: 0.0,
        chi2: 0.0,
        dof: 0,
        z: 0.0,
        converged: true,
        iterations: 0,
        judged: false,
    };
    for &i in members {
        let r = &refit.results[i];
        f.converged &= r.status != Status::NotConverged;
        if !matches!(
            r.status,
            Status::Ok | Status::PoorFit | Status::NotConverged
        ) {
            return Err(format!(
                "its refit is {}: {}",
                r.status.as_str(),
                r.message.as_deref().unwrap_or("")
            ));
        }
        if !r
            .position
            .iter()
            .chain(r.gain_vector.iter())
            .all(|v| v.is_finite())
        {
            return Err("its refit diverged (non-finite parameters)".into());
        }
    }
    // The group holding the freed channels (with free channels of the same sensor, if only some of
    // its channels were references): its position and the freed channels' gains.
    let cov = refit
        .covariances
        .iter()
        .find(|c| members.iter().all(|i| c.channels.contains(i)))
        .ok_or("its refit gives it no covariance")?;
    let mut rows: Vec<usize> = vec![0, 1, 2];
    for &i in members {
        let k = cov
            .channels
            .iter()
            .position(|&c| c == i)
            .expect("contained");
        rows.extend(3 + 3 * k..6 + 3 * k);
    }
    // d = estimate − given: the group's position against the mean given position of the freed
    // channels, then each freed channel's vector gain.
    let given = |i: usize| references[i].expect("a reference");
    let centre = members.iter().map(|&i| given(i).position).sum::<Vec3>() / members.len() as f64;
    let mut d = DVector::zeros(rows.len());
    let position = refit.results[members[0]].position;
    d.rows_mut(0, 3).copy_from(&(position - centre));
    f.distance = (position - centre).norm();
    for (k, &i) in members.iter().enumerate() {
        let (r, g) = (&refit.results[i], given(i));
        d.rows_mut(3 + 3 * k, 3)
            .copy_from(&(r.gain_vector - g.axis.normalize() * g.gain));
        f.angle = f.angle.max(r.axis().angle(&g.axis));
        let gain = r.gain() / g.gain - 1.0;
        if gain.abs() > f.gain.abs() {
            f.gain = gain;
        }
    }
    // χ² = dᵀ Σ⁺ d, scaled so that the pseudo-inverse is well conditioned (metres against V/T).
    let scale: Vec<f64> = rows.iter().map(|&a| cov.matrix[(a, a)].sqrt()).collect();
    if scale.iter().any(|s| !(s.is_finite() && *s > 0.0)) {
        return Err("its refit gives it no sd".into());
    }
    let corr = DMatrix::from_fn(rows.len(), rows.len(), |a, b| {
        cov.matrix[(rows[a], rows[b])] / (scale[a] * scale[b])
    });
    let dn = DVector::from_fn(rows.len(), |a, _| d[a] / scale[a]);
    // Directions the covariance does not hold (a singular value below 1e-12 of the unit diagonal)
    // are dropped, and with them their degrees of freedom.
    let svd = corr.svd(true, true);
    let rank = svd.singular_values.iter().filter(|&&v| v > 1e-12).count();
    let pinv = svd
        .pseudo_inverse(1e-12)
        .map_err(|e| format!("its covariance cannot be inverted: {e}"))?;
    let chi2 = (dn.transpose() * pinv * &dn)[(0, 0)];
    if !chi2.is_finite() || rank == 0 {
        return Err("its chi2 is not finite".into());
    }
    f.chi2 = chi2.max(0.0);
    f.dof = rank;
    f.z = normal_equivalent(f.chi2, f.dof);
    Ok(f)
}

/// The one-sided standard normal deviate whose tail is that of χ² with `k` degrees of freedom at
/// `chi2` (Wilson–Hilferty: (χ²/k)^(1/3) is nearly normal with mean 1 − 2/(9k) and variance
/// 2/(9k)). Finite where the tail underflows; within 0.03 of the exact deviate up to 3 sd, and
/// below it further out (for k = 9 by 0.11 at 5 sd and 0.28 at 7): a limit in these units is
/// conservative.
pub fn normal_equivalent(chi2: f64, k: usize) -> f64 {
    let v = 2.0 / (9.0 * k as f64);
    ((chi2 / k as f64).cbrt() - (1.0 - v)) / v.sqrt()
}

#[cfg(test)]
mod tests {
    use super::normal_equivalent;
    use statrs::distribution::{ChiSquared, ContinuousCDF, Normal};

    /// Against the exact deviate Φ⁻¹(1 − sf) for the degrees of freedom of one, two and three
    /// channels: close to 3 sd, below it (conservative) but within 0.4 out to 7.
    #[test]
    fn normal_equivalent_matches_the_exact_chi2_tail() {
        let n = Normal::standard();
        for k in [6usize, 9, 12] {
            let law = ChiSquared::new(k as f64).unwrap();
            for z in [0.0, 1.0, 2.0, 3.0, 5.0, 7.0] {
                let chi2 = law.inverse_cdf(n.cdf(z));
                let w = normal_equivalent(chi2, k);
                if z <= 3.0 {
                    assert!((w - z).abs() < 0.03, "k {k}, z {z}: {w}");
                } else {
                    assert!(w <= z && w > z - 0.4, "k {k}, z {z}: {w}");
                }
            }
        }
    }
}
