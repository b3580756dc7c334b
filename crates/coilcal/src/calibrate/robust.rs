//! Detection of broken excitations (a coil with a bad connector, a drive that failed) and
//! recalibration without them.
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
//! [`RobustParams::max_excluded`] times, and the whole array is calibrated without them. A single bad channel cannot trigger it (the median over
//! channels), nor can a single bad response of one channel; those show in that channel's residual.
//!
//! This leave-one-out re-fit was chosen over a robust loss (Huber) in the LM: the fit stays a plain
//! least-squares problem with an honest covariance, the broken coil is named, and a broken coil is an
//! all-or-nothing fault of the setup rather than scattered outliers. Cost: one calibration of the
//! sample per excitation per round, some milliseconds.

use super::{calibrate, CalibrateParams, Channel, ChannelResult, Excitation, Status};
use crate::model::Model;

/// Options of [`calibrate_robust`].
#[derive(Clone, Debug)]
pub struct RobustParams {
    /// R_e above which an excitation counts as broken.
    pub min_relative: f64,
    /// Most excitations excluded.
    pub max_excluded: usize,
    /// Sensors (groups of channels sharing a position) in the leave-one-out sample.
    pub sample: usize,
}

impl Default for RobustParams {
    fn default() -> Self {
        RobustParams {
            min_relative: 0.2,
            max_excluded: 3,
            sample: 8,
        }
    }
}

/// An excitation found broken and left out.
#[derive(Clone, Debug)]
pub struct Excluded {
    /// Its name.
    pub name: String,
    /// R_e when it was excluded: its median prediction error relative to its median response.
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

/// The leave-one-out sample: the channels of up to `size` sensors, evenly spread over the input,
/// among channels with enough responses to lose one.
fn sample(channels: &[Channel], joint: bool, size: usize) -> Vec<Channel> {
    let key = |c: &Channel| {
        if joint {
            c.sensor.clone()
        } else {
            c.name.clone()
        }
    };
    let mut keys: Vec<String> = Vec::new();
    for c in channels
        .iter()
        .filter(|c| !c.excluded && c.responses.len() > 6)
    {
        let k = key(c);
        if !keys.contains(&k) {
            keys.push(k);
        }
    }
    let step = keys.len().div_ceil(size.max(1)).max(1);
    let chosen: Vec<&String> = keys.iter().step_by(step).collect();
    channels
        .iter()
        .filter(|c| chosen.contains(&&key(c)))
        .cloned()
        .collect()
}

/// (F_e, R_e) of every excitation (NaN where no sampled channel has it or none calibrates without it).
pub fn excitation_scores(
    model: &Model,
    excitations: &[Excitation],
    channels: &[Channel],
    params: &CalibrateParams,
    robust: &RobustParams,
) -> Vec<(f64, f64)> {
    let sampled = sample(channels, params.joint, robust.sample);
    (0..excitations.len())
        .map(|e| {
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
                if r.status != Status::Ok {
                    continue;
                }
                fit.push(r.rel_residual);
                for x in c
                    .responses
                    .iter()
                    .filter(|x| x.excitation == e && x.value.is_finite())
                {
                    let b = model.field(&excitations[e].beta, &r.position);
                    err.push((x.value - r.gain_vector.dot(&b)).abs());
                    size.push(x.value.abs());
                }
            }
            (median(&mut fit), median(&mut err) / median(&mut size))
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
    while excluded.len() < robust.max_excluded {
        let scores = excitation_scores(model, excitations, &current, params, robust);
        let best_without = scores
            .iter()
            .enumerate()
            .filter(|(_, (f, r))| f.is_finite() && r.is_finite())
            .min_by(|a, b| a.1 .0.total_cmp(&b.1 .0));
        let Some((e, &(_, score))) = best_without else {
            break;
        };
        if score <= robust.min_relative {
            break;
        }
        excluded.push(Excluded {
            name: excitations[e].name.clone(),
            score,
        });
        for c in &mut current {
            c.responses.retain(|r| r.excitation != e);
        }
    }
    let results = calibrate(model, excitations, &current, params);
    Calibration { results, excluded }
}
