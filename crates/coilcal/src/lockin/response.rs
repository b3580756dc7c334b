//! Each channel's frequency response from its phases, and its responses read at one reference
//! frequency; the channels whose coils disagree on their phase.
//!
//! ## The model
//!
//! A first-order sensor of cut-off f_c behind an acquisition chain of latency L reads a drive at f
//! through H(f) = e^{−2πifL} / (1 + i f/f_c): at the phase ψ(f) = −atan(f/f_c) − 2πfL and the gain
//! |H(f)| = 1/√(1 + (f/f_c)²). The lock-in measures ψ per channel and drive frequency
//! ([`super::ChannelPhase`]) and reads every response at f on it, which gives |H(f)|·κ, κ the DC
//! response g·(n·B) the calibration fits.
//!
//! ## The fit of the cut-off
//!
//! With L given (the acquisition chain's own delay, 0 by default), each frequency's phase is the
//! low pass's lag φ_f = −ψ_f − 2πf L = atan(f u), u = 1/f_c. u is the weighted least-squares fit
//! over the channel's frequencies, min_u Σ_f (φ_f − atan(f u))² / σ_f² (σ_f the phase's sd; weights
//! 1 for noise-free data), with sd σ_u = (Σ_f J_f² / σ_f²)^{−1/2}, J_f = f / (1 + (f u)²), inflated
//! by √(χ²/(n − 1)) when that is above 1. χ² = Σ_f (φ_f − atan(f u))² / σ_f², with n − 1 degrees of
//! freedom over n frequencies, tests the first-order model.
//!
//! Why L is given and not fitted: for f ≪ f_c, atan(f/f_c) ≈ f/f_c, the same as the latency's
//! 2πfL; the two are told apart only by atan's curvature, (f/f_c)³/3, which at the usual drive
//! frequencies (20–100 Hz against cut-offs of ~100 Hz or more) is too weak for the noise. One drive
//! frequency cannot tell them apart at all: a calibration driven at a single frequency knows |H| only
//! through the latency it is given, and with the phase lost (the in-phase part alone) not at all.
//!
//! ## The responses at a reference frequency
//!
//! Each response at f is multiplied by k_f = |H(f_ref)| / |H(f)| (f_ref = 0: the DC response κ), and
//! its sd likewise, with the fit's uncertainty added in quadrature:
//! σ_ln k = |f² u / (1 + f² u²) − f_ref² u / (1 + f_ref² u²)| σ_u. A channel none of whose phases is
//! significant ([`super::ChannelPhase::projected`] false everywhere: an instant sensor) keeps its
//! responses exactly; so does a fit with u ≤ 0 (no lag left once the latency is counted).
//!
//! ## A phase that depends on the coil
//!
//! Every coil driven at f reads the channel through the same H(f), so the excitations' (I, Q) pairs
//! lie on one line. A channel whose pairs leave it — significantly (χ² across the line with
//! p < [`PHASE_CONSISTENCY_P`]) and materially (their RMS angle from it, weighted by signal, above a
//! limit: [`phase_spread`]) — reads some coils through another response (the paper's cross-axis
//! projection error): no single phase reads all its responses right.

use statrs::distribution::{ChiSquared, ContinuousCDF};

use super::{ChannelPhase, LockinResult};
use crate::damped::{self, LmParams};

/// A channel's phases at one frequency inconsistent across its coils are flagged at this p-value of
/// their χ² (module doc, "A phase that depends on the coil"), when also material.
pub const PHASE_CONSISTENCY_P: f64 = 1e-3;

/// A channel's first-order frequency response (module doc).
#[derive(Clone, Debug, PartialEq)]
pub struct FrequencyResponse {
    /// Channel index in the recording.
    pub channel: usize,
    /// The cut-off f_c (Hz); infinite for an instant sensor (no significant phase, or none left once
    /// the latency is counted).
    pub cutoff: f64,
    /// One-sigma standard error of the cut-off (Hz; infinite where u's interval reaches 0, NaN for an
    /// instant sensor).
    pub cutoff_sd: f64,
    /// The latency the phases were read with (s).
    pub latency: f64,
    /// The drive frequencies the fit used (Hz).
    pub frequencies: Vec<f64>,
    /// χ² of the phases about the fitted response (frequencies − 1 degrees of freedom; NaN with one
    /// frequency or for an instant sensor).
    pub chi2: f64,
    /// Whether the channel's responses were corrected by |H(f_ref)| / |H(f)|.
    pub corrected: bool,
    /// u = 1/f_c and its sd (1/Hz), as fitted.
    u: (f64, f64),
}

impl FrequencyResponse {
    /// An instant sensor.
    fn instant(channel: usize, latency: f64, frequencies: Vec<f64>) -> Self {
        FrequencyResponse {
            channel,
            cutoff: f64::INFINITY,
            cutoff_sd: f64::NAN,
            latency,
            frequencies,
            chi2: f64::NAN,
            corrected: false,
            u: (0.0, 0.0),
        }
    }

    /// The response as tracking and the frequency-response table take it: the cut-off and the
    /// latency.
    pub fn first_order(&self) -> crate::types::FirstOrderResponse {
        crate::types::FirstOrderResponse {
            cutoff: self.cutoff,
            latency: self.latency,
        }
    }

    /// The p-value of the phases' χ² about the fitted response (frequencies − 1 degrees of
    /// freedom): small when the channel is not first order or the latency is wrong; 1 for an
    /// uncorrected channel or one frequency.
    pub fn misfit_p(&self) -> f64 {
        if !self.corrected {
            return 1.0;
        }
        chi2_sf(self.chi2, self.frequencies.len().saturating_sub(1))
    }

    /// |H(f)| = 1/√(1 + (f/f_c)²).
    pub fn gain_at(&self, f: f64) -> f64 {
        1.0 / (1.0 + (f * self.u.0).powi(2)).sqrt()
    }

    /// The factor k_f = |H(f_ref)| / |H(f)| and the sd of its logarithm (module doc).
    pub fn factor(&self, f: f64, reference: f64) -> (f64, f64) {
        let (u, su) = self.u;
        let d = |x: f64| x * x * u / (1.0 + (x * u).powi(2));
        (
            self.gain_at(reference) / self.gain_at(f),
            (d(f) - d(reference)).abs() * su,
        )
    }
}

/// Per channel of `result`, in order, its first-order response fitted to its phases with latency
/// `latency` (s), leaving out the phases in `skip` (`(channel, frequency)` pairs flagged
/// inconsistent).
pub fn fit(result: &LockinResult, latency: f64, skip: &[(usize, f64)]) -> Vec<FrequencyResponse> {
    let skip: std::collections::HashSet<(usize, u64)> =
        skip.iter().map(|&(c, f)| (c, f.to_bits())).collect();
    // One pass over the phases, so that the cost is linear in the channels.
    let mut by_channel: Vec<Vec<&ChannelPhase>> = vec![Vec::new(); result.responses.channels.len()];
    for p in &result.phases {
        if p.sd.is_finite() && !skip.contains(&(p.channel, p.frequency.to_bits())) {
            by_channel[p.channel].push(p);
        }
    }
    by_channel
        .iter()
        .enumerate()
        .map(|(c, phases)| fit_channel(c, phases, latency))
        .collect()
}

/// One channel's fit (module doc, "The fit of the cut-off").
fn fit_channel(c: usize, phases: &[&ChannelPhase], latency: f64) -> FrequencyResponse {
    let frequencies: Vec<f64> = phases.iter().map(|p| p.frequency).collect();
    if !phases.iter().any(|p| p.projected) {
        return FrequencyResponse::instant(c, latency, frequencies);
    }
    let exact = phases.iter().any(|p| p.sd == 0.0);
    let data: Vec<(f64, f64, f64)> = phases
        .iter()
        .map(|p| {
            let lag = -p.phase - std::f64::consts::TAU * p.frequency * latency;
            (p.frequency, lag, if exact { 1.0 } else { p.sd })
        })
        .collect();
    let Some((u, su, chi2)) = fit_u(&data, exact) else {
        return FrequencyResponse::instant(c, latency, frequencies);
    };
    if u <= 0.0 {
        return FrequencyResponse::instant(c, latency, frequencies);
    }
    let cutoff_sd = if su < u { su / (u * u) } else { f64::INFINITY };
    FrequencyResponse {
        channel: c,
        cutoff: 1.0 / u,
        cutoff_sd,
        latency,
        frequencies,
        chi2: if data.len() > 1 { chi2 } else { f64::NAN },
        corrected: true,
        u: (u, su),
    }
}

/// u, σ_u and χ² of min Σ (φ − atan(f u))²/σ² over `data` = (f, φ, σ); σ_u 0 for `exact` data.
fn fit_u(data: &[(f64, f64, f64)], exact: bool) -> Option<(f64, f64, f64)> {
    let fmax = data.iter().map(|d| d.0).fold(0.0, f64::max);
    if fmax <= 0.0 {
        return None;
    }
    // The start: the weighted mean of tan φ / f, in units of 1/fmax.
    let (mut num, mut den) = (0.0, 0.0);
    for &(f, lag, s) in data {
        let w = (f / s).powi(2);
        num += w * lag.clamp(0.0, 1.5).tan() / f;
        den += w;
    }
    let problem = LagProblem {
        data,
        fmax,
        x: nalgebra::Vector1::new(num / den * fmax),
    };
    let lm = LmParams::default();
    let (problem, report) = damped::solver(lm.tolerance, lm.patience).minimize(problem);
    let x = problem.x[0];
    if !x.is_finite() || !damped::converged(&report.termination) {
        return None;
    }
    let u = x / fmax;
    let (mut chi2, mut info) = (0.0, 0.0);
    for &(f, lag, s) in data {
        chi2 += ((lag - (f * u).atan()) / s).powi(2);
        info += (f / (1.0 + (f * u).powi(2)) / s).powi(2);
    }
    let dof = data.len().saturating_sub(1);
    let inflation = if dof > 0 {
        (chi2 / dof as f64).max(1.0).sqrt()
    } else {
        1.0
    };
    let su = if exact { 0.0 } else { inflation / info.sqrt() };
    Some((u, su, chi2))
}

/// The cut-off fit as a least-squares problem in x = u·f_max (O(1)).
struct LagProblem<'a> {
    data: &'a [(f64, f64, f64)],
    fmax: f64,
    x: nalgebra::Vector1<f64>,
}

impl levenberg_marquardt::LeastSquaresProblem<f64, nalgebra::Dyn, nalgebra::U1> for LagProblem<'_> {
    type ResidualStorage = nalgebra::storage::Owned<f64, nalgebra::Dyn>;
    type JacobianStorage = nalgebra::storage::Owned<f64, nalgebra::Dyn, nalgebra::U1>;
    type ParameterStorage = nalgebra::storage::Owned<f64, nalgebra::U1>;

    fn set_params(&mut self, x: &nalgebra::Vector1<f64>) {
        self.x = *x;
    }

    fn params(&self) -> nalgebra::Vector1<f64> {
        self.x
    }

    fn residuals(&self) -> Option<nalgebra::DVector<f64>> {
        let r = nalgebra::DVector::from_iterator(
            self.data.len(),
            self.data
                .iter()
                .map(|&(f, lag, s)| (lag - (f / self.fmax * self.x[0]).atan()) / s),
        );
        r.iter().all(|v| v.is_finite()).then_some(r)
    }

    fn jacobian(&self) -> Option<nalgebra::OMatrix<f64, nalgebra::Dyn, nalgebra::U1>> {
        Some(
            nalgebra::OMatrix::<f64, nalgebra::Dyn, nalgebra::U1>::from_iterator(
                self.data.len(),
                self.data.iter().map(|&(f, _, s)| {
                    let a = f / self.fmax;
                    -a / (1.0 + (a * self.x[0]).powi(2)) / s
                }),
            ),
        )
    }
}

/// Every response of `result` multiplied by its channel's k_f (module doc, "The responses at a
/// reference frequency"), its sd likewise with the fit's uncertainty added; the responses of the
/// channels not `corrected` unchanged. `responses` are [`fit`]'s: one per channel, in order.
pub fn correct(result: &mut LockinResult, responses: &[FrequencyResponse], reference: f64) {
    let LockinResult {
        phases,
        responses: table,
        ..
    } = result;
    for p in phases.iter() {
        let r = &responses[p.channel];
        debug_assert_eq!(r.channel, p.channel);
        if !r.corrected {
            continue;
        }
        let (k, sd_ln) = r.factor(p.frequency, reference);
        for &e in &p.excitations {
            let Some(v) = table.values[p.channel][e] else {
                continue;
            };
            table.values[p.channel][e] = Some(v * k);
            if let Some(s) = table.sd.as_mut().and_then(|sd| sd[p.channel][e].as_mut()) {
                *s = (*s * k).hypot(v * k * sd_ln);
            }
        }
    }
}

/// The weighted RMS angle (rad) of a channel's (I, Q) pairs at one frequency from its common phase:
/// √(Σ w q⊥² / Σ w q∥²), q∥ and q⊥ each pair's components along and across the phase, w = 1/σ_I²
/// (1 each for noise-free data); NaN with no signal.
pub fn phase_spread(result: &LockinResult, phase: &ChannelPhase) -> f64 {
    let c = phase.channel;
    let (cs, sn) = (phase.phase.cos(), phase.phase.sin());
    let sd = result.in_phase.sd.as_ref();
    let (mut along, mut across) = (0.0, 0.0);
    for &e in &phase.excitations {
        let (Some(i), Some(q)) = (result.in_phase.values[c][e], result.quadrature.values[c][e])
        else {
            continue;
        };
        let w = sd.and_then(|s| s[c][e]).map_or(1.0, |s| s.powi(-2));
        along += w * (i * cs + q * sn).powi(2);
        across += w * (q * cs - i * sn).powi(2);
    }
    (across / along).sqrt()
}

/// The p-value of a phase's χ² across its line ([`ChannelPhase::chi2`], excitations − 1 degrees of
/// freedom); 1 with fewer than two excitations or for noise-free data.
pub fn consistency_p(phase: &ChannelPhase) -> f64 {
    if phase.sd == 0.0 {
        return 1.0;
    }
    chi2_sf(phase.chi2, phase.excitations.len().saturating_sub(1))
}

/// P(χ²_dof > `chi2`); 1 with no degree of freedom.
fn chi2_sf(chi2: f64, dof: usize) -> f64 {
    if dof == 0 {
        return 1.0;
    }
    ChiSquared::new(dof as f64).map_or(1.0, |law| law.sf(chi2))
}

/// The rows of `NAME_frequency_response.tsv` (FORMATS.md): per channel its cut-off and sd (Hz;
/// `n/a` for an instant sensor), the latency (s), the number of frequencies, χ² and whether its
/// responses were corrected (`yes`/`no`).
pub fn rows(channels: &[String], fitted: &[FrequencyResponse]) -> Vec<Vec<String>> {
    let num = crate::num::fmt_finite;
    fitted
        .iter()
        .map(|r| {
            vec![
                channels[r.channel].clone(),
                num(r.cutoff),
                num(r.cutoff_sd),
                crate::num::fmt_num(r.latency),
                r.frequencies.len().to_string(),
                num(r.chi2),
                if r.corrected { "yes" } else { "no" }.to_string(),
            ]
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use levenberg_marquardt::{differentiate_numerically, LeastSquaresProblem};

    /// The cut-off fit's Jacobian against finite differences, at and away from its minimum.
    #[test]
    fn the_lag_jacobian_matches_finite_differences() {
        let data: Vec<(f64, f64, f64)> =
            [(20.0, 0.15, 1e-3), (47.0, 0.31, 2e-3), (95.0, 0.62, 1e-3)].to_vec();
        for x in [0.0, 0.4, 0.7, 2.0] {
            let mut problem = LagProblem {
                data: &data,
                fmax: 95.0,
                x: nalgebra::Vector1::new(x),
            };
            let numeric = differentiate_numerically(&mut problem).unwrap();
            let analytic = problem.jacobian().unwrap();
            for (a, n) in analytic.iter().zip(numeric.iter()) {
                assert!(
                    (a - n).abs() < 1e-6 * n.abs().max(1.0),
                    "x {x}: {a} against {n}"
                );
            }
        }
    }

    /// The fit recovers the cut-off of exact first-order phases, and with one frequency reads it
    /// off that phase alone (u = tan φ / f).
    #[test]
    fn exact_first_order_phases_give_their_cut_off() {
        let fc: f64 = 120.0;
        let data: Vec<(f64, f64, f64)> = [20.0, 47.0, 95.0]
            .iter()
            .map(|&f: &f64| (f, (f / fc).atan(), 1.0))
            .collect();
        let (u, su, chi2) = fit_u(&data, true).unwrap();
        assert!((1.0 / u - fc).abs() < 1e-6 * fc, "{}", 1.0 / u);
        assert_eq!(su, 0.0);
        assert!(chi2 < 1e-20, "{chi2}");
        let (u, _, _) = fit_u(&data[..1], true).unwrap();
        assert!((u - (20.0f64 / fc).atan().tan() / 20.0).abs() < 1e-12 * u);
    }
}
