//! The demo's joint-against-separate comparison (`coilcal::calibrate::shared`): both fits' OPM
//! positions against the truth on the channels both estimate, the shared-position check, and the
//! separate fits' geometry for the phantom on the channels the joint geometry uses.

use coilcal::calibrate::shared::{self, SensorSpread};
use coilcal::calibrate::{ChannelResult, Status};
use coilcal::dipole::SensorChannel;
use coilcal_sim::lab::TrueChannel;

pub struct JointSeparate {
    /// Mean distance from the truth (m) of the joint and the separate positions, common channels.
    joint_mean: f64,
    separate_mean: f64,
    /// How many channels both fits estimate, and of those how many are `ok` in each.
    common: usize,
    joint_ok: usize,
    separate_ok: usize,
    /// Largest distance between a channel's joint and separate positions (m).
    largest_difference: f64,
    check: Vec<SensorSpread>,
}

impl JointSeparate {
    pub fn new(joint: &[ChannelResult], separate: &[ChannelResult], truth: &[TrueChannel]) -> Self {
        let common = shared::common_estimates(joint, separate);
        let at = |name: &str| truth.iter().find(|t| t.name == name).map(|t| t.position);
        let largest_difference = common
            .iter()
            .map(|(_, pj, ps)| (pj - ps).norm())
            .fold(0.0, f64::max);
        let (mut j, mut s, mut n) = (0.0, 0.0, 0usize);
        for (name, pj, ps) in &common {
            if let Some(t) = at(name) {
                j += (pj - t).norm();
                s += (ps - t).norm();
                n += 1;
            }
        }
        let ok = |r: &[ChannelResult]| {
            r.iter()
                .filter(|r| {
                    r.status == Status::Ok && common.iter().any(|(name, _, _)| *name == r.channel)
                })
                .count()
        };
        JointSeparate {
            joint_mean: j / n as f64,
            separate_mean: s / n as f64,
            common: n,
            joint_ok: ok(joint),
            separate_ok: ok(separate),
            largest_difference,
            check: shared::shared_position_check(joint, separate, &Default::default()),
        }
    }

    pub fn row_joint(&self) -> Vec<String> {
        vec![
            "OPM vs truth mean distance, joint, on the channels both fits estimate (mm; channels, ok)"
                .into(),
            "n/a".into(),
            format!(
                "{:.3} ({}, {} ok)",
                self.joint_mean * 1e3,
                self.common,
                self.joint_ok
            ),
        ]
    }

    pub fn row_separate(&self) -> Vec<String> {
        vec![
            "OPM vs truth mean distance, separate, same channels (mm; ok)".into(),
            "n/a".into(),
            format!("{:.3} ({} ok)", self.separate_mean * 1e3, self.separate_ok),
        ]
    }

    pub fn row_check(&self) -> Vec<String> {
        let largest = self.check.iter().map(|c| c.spread).fold(0.0, f64::max);
        vec![
            "cells whose B_x, B_y fits disagree on the position (of cells; largest separate spread, mm)"
                .into(),
            "n/a".into(),
            format!(
                "{} of {} ({:.3})",
                self.check.iter().filter(|c| c.inconsistent).count(),
                self.check.len(),
                largest * 1e3
            ),
        ]
    }

    pub fn row_difference(&self) -> Vec<String> {
        vec![
            "largest distance between a channel's joint and separate positions (mm)".into(),
            "4.2".into(),
            format!("{:.3}", self.largest_difference * 1e3),
        ]
    }

    /// For the phantom: per channel of `names`, the separate fit's estimate where the joint
    /// geometry `joint` has one and the separate fit has a finite estimate, so that both localize
    /// from the same channels where they can.
    pub fn separate_geometry(
        &self,
        names: &[String],
        joint: &[Option<SensorChannel>],
        separate: &[ChannelResult],
    ) -> Vec<Option<SensorChannel>> {
        names
            .iter()
            .zip(joint)
            .map(|(n, j)| {
                j.as_ref()?;
                separate
                    .iter()
                    .find(|r| &r.channel == n && matches!(r.status, Status::Ok | Status::PoorFit))
                    .filter(|r| {
                        r.position
                            .iter()
                            .chain(r.gain_vector.iter())
                            .all(|x| x.is_finite())
                    })
                    .map(|r| SensorChannel::new(r.position, r.axis(), r.gain()))
            })
            .collect()
    }
}
