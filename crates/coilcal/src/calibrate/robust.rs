//! Detection of broken excitations (a coil with a bad connector, a drive that failed) from the
//! residuals of the whole array, and recalibration without them.
//!
//! A broken coil's responses are garbage in *every* channel, so after a first calibration each channel's
//! residual on that excitation stands out from its residuals on the others. For channel c and
//! excitation e let
//!
//! z_ce = |y_ce − ŷ_ce| / median_e′ |y_ce′ − ŷ_ce′|,
//!
//! the residual in units of the channel's typical residual (robust to the outlier itself), and
//! Z_e = median_c z_ce over the calibrated channels. Standing out is not enough: with low noise the
//! residuals are the model's own errors, which differ from coil to coil by a factor of ten and more.
//! So the residual must also be a real part of the response, R_e = median_c |y_ce − ŷ_ce| /
//! median_c |y_ce| above [`RobustParams::min_relative`] (a broken coil gives R_e ~ 1; a model error
//! R_e ~ its nRMSE, under 5 % for any model `coilcal calibrate` accepts). An excitation with both above
//! their thresholds is excluded, the worst Z_e first, and everything is calibrated again; up to
//! [`RobustParams::max_excluded`] excitations. A single bad channel cannot trigger it (the median over
//! channels), nor can a single bad response of one channel; those show in that channel's residual.
//!
//! This re-fit without the worst excitation was chosen over a robust loss (Huber) in the LM: it keeps
//! the fit a plain least-squares problem with an honest covariance, it names the broken coil, and a
//! broken coil is an all-or-nothing fault of the setup rather than scattered outliers.

use super::{calibrate, CalibrateParams, Channel, ChannelResult, Excitation, Status};
use crate::model::Model;

/// Options of [`calibrate_robust`].
#[derive(Clone, Debug)]
pub struct RobustParams {
    /// Z_e above which an excitation counts as broken.
    pub threshold: f64,
    /// R_e above which an excitation counts as broken.
    pub min_relative: f64,
    /// Most excitations excluded.
    pub max_excluded: usize,
    /// Least number of calibrated channels for the statistic to be trusted.
    pub min_channels: usize,
}

impl Default for RobustParams {
    fn default() -> Self {
        RobustParams {
            threshold: 8.0,
            min_relative: 0.2,
            max_excluded: 3,
            min_channels: 4,
        }
    }
}

/// An excitation found broken and left out.
#[derive(Clone, Debug)]
pub struct Excluded {
    /// Its name.
    pub name: String,
    /// Z_e when it was excluded.
    pub score: f64,
}

/// The calibration and what was excluded on the way.
#[derive(Clone, Debug)]
pub struct Calibration {
    /// One result per channel, in input order.
    pub results: Vec<ChannelResult>,
    /// Excitations found broken, in the order they were excluded.
    pub excluded: Vec<Excluded>,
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

/// (Z_e, R_e) for every excitation (NaN where no calibrated channel has it).
pub fn excitation_scores(
    model: &Model,
    excitations: &[Excitation],
    channels: &[Channel],
    results: &[ChannelResult],
) -> Vec<(f64, f64)> {
    let mut per_exc: Vec<Vec<f64>> = vec![Vec::new(); excitations.len()];
    let mut abs_res: Vec<Vec<f64>> = vec![Vec::new(); excitations.len()];
    let mut abs_y: Vec<Vec<f64>> = vec![Vec::new(); excitations.len()];
    for (c, r) in channels.iter().zip(results) {
        if r.status != Status::Ok {
            continue;
        }
        let res: Vec<(usize, f64)> = c
            .responses
            .iter()
            .filter(|x| x.value.is_finite())
            .map(|x| {
                let b = model.field(&excitations[x.excitation].beta, &r.position);
                abs_y[x.excitation].push(x.value.abs());
                (x.excitation, (x.value - r.gain_vector.dot(&b)).abs())
            })
            .collect();
        for &(e, v) in &res {
            abs_res[e].push(v);
        }
        let mut abs: Vec<f64> = res.iter().map(|x| x.1).collect();
        let typical = median(&mut abs).max(f64::MIN_POSITIVE);
        for (e, v) in res {
            per_exc[e].push(v / typical);
        }
    }
    (0..excitations.len())
        .map(|e| {
            (
                median(&mut per_exc[e]),
                median(&mut abs_res[e]) / median(&mut abs_y[e]),
            )
        })
        .collect()
}

/// [`calibrate`], then the exclusion of broken excitations described in the module doc.
pub fn calibrate_robust(
    model: &Model,
    excitations: &[Excitation],
    channels: &[Channel],
    params: &CalibrateParams,
    robust: &RobustParams,
) -> Calibration {
    let mut excluded: Vec<Excluded> = Vec::new();
    let mut current: Vec<Channel> = channels.to_vec();
    let mut results = calibrate(model, excitations, &current, params);
    while excluded.len() < robust.max_excluded {
        let ok = results.iter().filter(|r| r.status == Status::Ok).count();
        if ok < robust.min_channels {
            break;
        }
        let scores = excitation_scores(model, excitations, &current, &results);
        let worst = scores
            .iter()
            .enumerate()
            .filter(|(_, (z, rel))| {
                z.is_finite() && *z > robust.threshold && *rel > robust.min_relative
            })
            .max_by(|a, b| a.1 .0.total_cmp(&b.1 .0));
        let Some((e, &(score, _))) = worst else { break };
        excluded.push(Excluded {
            name: excitations[e].name.clone(),
            score,
        });
        for c in &mut current {
            c.responses.retain(|r| r.excitation != e);
        }
        results = calibrate(model, excitations, &current, params);
    }
    Calibration { results, excluded }
}
