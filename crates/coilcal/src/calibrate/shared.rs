//! Do the channels of a sensor share a position? A check of the joint fit's assumption from the
//! separate fits, and the comparison of the two fits on a common set of channels.
//!
//! # The shared-position check
//!
//! The joint fit (`joint = true`) gives every channel of a sensor (the B_x and B_y channels of one OPM
//! cell) one position. Whether the data agree is seen in the separate fits (`joint = false`), where
//! each channel has its own r_i with the one-sigma uncertainty σ_i (`sd_pos`, RMS over the three axes,
//! so E|r_i − r_j|² = 3 (σ_i² + σ_j²) when both estimate one point without bias). For every pair of
//! channels of a sensor with a finite separate estimate,
//!
//! d_ij = |r_i − r_j|,  z_ij = d_ij / √(3 (σ_i² + σ_j²)),
//!
//! and the sensor's spread is the largest d_ij, with its z. The joint fit adds the other half of the
//! evidence: forcing one position on channels that sit apart leaves residuals the separate fits do
//! not, so per sensor the residual ratio
//!
//! q = √(Σ_i ρ_i,joint² / Σ_i ρ_i,separate²),  ρ = ‖y − ŷ‖/‖y‖ (each channel's `rel_residual`),
//!
//! is about 1 when they share a position (three parameters fewer for about 50 responses of two OPM
//! channels). The sensor is *inconsistent* when d > [`SharedParams::tolerance`] and either
//! z > [`SharedParams::max_sigma`] or q > [`SharedParams::max_residual_ratio`]. On the paper's simulated
//! lab (`--preset paper`, seeds 2022–2024, synthetic responses) q stays within 0.92–1.24 when the
//! channels share their position; when every B_y channel sits 3 mm from its B_x channel it is
//! 1.57–2.20 on seeds 2022–2023 (all 24 cells flagged) but 0.90–1.90 on 2024 (13 flagged), and
//! 1.10–1.39 at 1 mm (none flagged: a 1 mm split is not detected there). The default 1.4 lies between.
//!
//! Two causes make a sensor inconsistent, and the data cannot tell them apart: the channels truly sit
//! at different points (then the joint position is a compromise that fits neither, and the separate
//! fit is the one to use), or errors that the uncertainties leave out pull the separate fits apart
//! (drive drift between the channels' sessions, DAC quantization of the currents, the OPM cross-axis
//! projection error; then the joint fit is the more accurate, as the paper found, 3.3 mm against 4.0 mm
//! on its phantom). The check reports; it does not choose. Where such errors are large (the
//! `paper-realistic` preset) they hide a 3 mm split altogether.
//!
//! # Joint against separate on a common set
//!
//! Comparing the two fits by the mean error of their `ok` channels compares different channels: the
//! separate fit flags more of them `poor-fit` (a channel alone has fewer data to average its
//! systematic errors), and those are the worst ones, so its mean over `ok` channels looks better even
//! when every channel is worse. [`common_estimates`] keeps the channels that have a finite estimate in
//! both fits (status `ok` or `poor-fit`), so that the two are compared on the same channels.

use super::{ChannelResult, Status};
use crate::Vec3;

/// Options of [`shared_position_check`].
#[derive(Clone, Copy, Debug)]
pub struct SharedParams {
    /// Separate positions closer than this (m) are consistent whatever their uncertainties.
    pub tolerance: f64,
    /// Separate positions further apart than this many standard errors (and than `tolerance`) are
    /// inconsistent.
    pub max_sigma: f64,
    /// A joint residual more than this many times the separate one (and separate positions further
    /// apart than `tolerance`) is inconsistent.
    pub max_residual_ratio: f64,
}

impl Default for SharedParams {
    fn default() -> Self {
        SharedParams {
            tolerance: 1e-3,
            max_sigma: 3.0,
            max_residual_ratio: 1.4,
        }
    }
}

/// The separate positions of one sensor's channels ([`shared_position_check`]).
#[derive(Clone, Debug)]
pub struct SensorSpread {
    /// Sensor name.
    pub sensor: String,
    /// Its channels with a finite separate estimate, in input order.
    pub channels: Vec<String>,
    /// Largest distance between two of their separate positions (m).
    pub spread: f64,
    /// That distance in standard errors of the difference.
    pub z: f64,
    /// The joint fit's residual over the separate fits' (q, module docs); NaN without a joint result.
    pub residual_ratio: f64,
    /// Whether the separate positions are further apart than [`SharedParams`] allows.
    pub inconsistent: bool,
}

/// Whether a result has a finite position estimate (status `ok` or `poor-fit`).
fn estimated(r: &ChannelResult) -> bool {
    matches!(r.status, Status::Ok | Status::PoorFit) && r.position.iter().all(|x| x.is_finite())
}

/// Per sensor with at least two separately estimated channels, the spread of their separate
/// positions and the residual ratio (module docs), in order of the sensors' first channels.
/// `joint` and `separate` are the results of fits with `joint = true` and `false` (matched by
/// channel name).
pub fn shared_position_check(
    joint: &[ChannelResult],
    separate: &[ChannelResult],
    params: &SharedParams,
) -> Vec<SensorSpread> {
    let mut sensors: Vec<&str> = Vec::new();
    for r in separate {
        if !sensors.contains(&r.sensor.as_str()) {
            sensors.push(&r.sensor);
        }
    }
    let mut out = Vec::new();
    for s in sensors {
        let members: Vec<&ChannelResult> = separate
            .iter()
            .filter(|r| r.sensor == s && estimated(r))
            .collect();
        if members.len() < 2 {
            continue;
        }
        let (mut spread, mut z) = (0.0, 0.0);
        for (i, a) in members.iter().enumerate() {
            for b in &members[i + 1..] {
                let d = (a.position - b.position).norm();
                let var = 3.0 * (a.sd_pos.powi(2) + b.sd_pos.powi(2));
                let zij = if var > 0.0 && var.is_finite() {
                    d / var.sqrt()
                } else {
                    f64::INFINITY
                };
                if d > spread {
                    (spread, z) = (d, zij);
                }
            }
        }
        let (mut ss_joint, mut ss_separate) = (0.0, 0.0);
        for m in &members {
            let j = joint
                .iter()
                .find(|j| j.channel == m.channel && estimated(j))
                .map_or(f64::NAN, |j| j.rel_residual);
            ss_joint += j * j;
            ss_separate += m.rel_residual * m.rel_residual;
        }
        let residual_ratio = (ss_joint / ss_separate).sqrt();
        out.push(SensorSpread {
            sensor: s.to_string(),
            channels: members.iter().map(|r| r.channel.clone()).collect(),
            spread,
            z,
            residual_ratio,
            inconsistent: spread > params.tolerance
                && (z > params.max_sigma || residual_ratio > params.max_residual_ratio),
        });
    }
    out
}

/// The positions of the channels estimated in both fits, matched by name: `(channel, joint
/// position, separate position)`, in the order of `joint` (module docs).
pub fn common_estimates(
    joint: &[ChannelResult],
    separate: &[ChannelResult],
) -> Vec<(String, Vec3, Vec3)> {
    joint
        .iter()
        .filter(|j| estimated(j))
        .filter_map(|j| {
            separate
                .iter()
                .find(|s| s.channel == j.channel && estimated(s))
                .map(|s| (j.channel.clone(), j.position, s.position))
        })
        .collect()
}
