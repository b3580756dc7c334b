//! `demo --self-calibrate`: the demo's OPM array self-calibrated by the self-calibration job
//! ([`coilcal::jobs::self_calibrate`])
//! from the mapping model with 4, 8 and 16 of its channels (2, 4, 8 cells spread over the array, from
//! the truth) as references, next to the mapping-based calibration of the same channels: the figure
//! `fig8_selfcal` and a line per case.

use std::path::Path;

use anyhow::Result;
use coilcal::calibrate::ChannelResult;
use coilcal::io;
use coilcal::jobs::self_calibrate as job;
use coilcal::model::Model;
use coilcal::types::{CalibrationRow, ChannelInfo, Excitations, Responses};
use coilcal_sim::lab::TrueChannel;

use crate::figures::{self, Drawn, SelfCalFig};

/// RMS position (mm), angle (deg) and relative gain (%) errors of the channels with an estimate that
/// are not references.
fn rms(
    results: &[ChannelResult],
    truth: &[TrueChannel],
    is_ref: &dyn Fn(usize) -> bool,
) -> [f64; 3] {
    let (mut s, mut n) = ([0.0; 3], 0.0);
    for r in results {
        let Some(k) = truth.iter().position(|t| t.name == r.channel) else {
            continue;
        };
        let t = &truth[k];
        if !is_ref(k) && r.status.is_estimated() {
            s[0] += (r.position - t.position).norm_squared() * 1e6;
            s[1] += r.axis().angle(&t.axis).to_degrees().powi(2);
            s[2] += (1e2 * (r.gain() / t.gain - 1.0)).powi(2);
            n += 1.0;
        }
    }
    s.map(|x| (x / n).sqrt())
}

/// What the cases self-calibrate: the OPM array's responses, with its designed excitations and its
/// channel table (the CAD geometry).
pub struct Array<'a> {
    pub responses: &'a Responses,
    pub excitations: &'a Excitations,
    pub channels: &'a [ChannelInfo],
}

/// The references of a case: the true geometry of the channels `is_ref` picks (by their index in
/// `truth`), as calibration.tsv rows.
fn references(truth: &[TrueChannel], is_ref: &dyn Fn(usize) -> bool) -> Vec<CalibrationRow> {
    truth
        .iter()
        .enumerate()
        .filter(|(k, _)| is_ref(*k))
        .map(|(_, t)| CalibrationRow {
            channel: t.name.clone(),
            sensor: t.sensor.clone(),
            position: t.position,
            axis: t.axis,
            gain: t.gain,
            sd_pos: f64::NAN,
            sd_angle: f64::NAN,
            sd_gain: f64::NAN,
            rel_residual: f64::NAN,
            status: "ok".into(),
        })
        .collect()
}

/// Runs the cases and draws the figure; returns it with its caption.
pub fn figure(
    tx: &mut io::Outputs,
    dir: &Path,
    truth: &[TrueChannel],
    model: &Model,
    array: &Array,
    mapping_results: &[ChannelResult],
) -> Result<(Drawn, String)> {
    let mut fig = SelfCalFig {
        references: vec![],
        mapping: vec![],
        selfcal: vec![],
        title: "Array self-calibration (lmax 4) vs the mapping-based calibration, OPM channels"
            .into(),
    };
    for cells in [2usize, 4, 8] {
        let n_ref = 2 * cells;
        // Reference cells spread over the array (two channels per cell, in truth order).
        let spread = coilcal_sim::lab::spread_indices(truth.len() / 2, cells);
        let is_ref = |k: usize| spread.contains(&(k / 2));
        let references = references(truth, &is_ref);
        let input = job::Input {
            responses: array.responses,
            references: &references,
            references_source: Path::new("truth.tsv"),
            channels: Some(array.channels),
            excitations: Some(array.excitations),
            prior: Some(model),
        };
        let out = job::run(
            &input,
            &job::Options {
                lmax: Some(4),
                ..Default::default()
            },
        );
        let m = rms(mapping_results, truth, &is_ref);
        let s = match &out {
            Ok(o) => rms(&o.results, truth, &is_ref),
            Err(e) => {
                eprintln!("  self-calibration with {n_ref} references refused: {e}");
                [f64::NAN; 3]
            }
        };
        let check = match out.as_ref().map(|o| &o.report) {
            Ok(r) => match r.references_consistent {
                None if r.reference_checks.len() < 3 => {
                    "; references not checked (two reference cells fix the gauge; a third is needed)".to_string()
                }
                None => "; references not checked (no refit of a freed reference could be judged)".to_string(),
                Some(agree) => match r.largest_reference_deviate() {
                    Some((worst, freed)) => format!(
                        "; reference check of {freed}: {} (largest: {})",
                        if agree { "they agree" } else { "they DISAGREE, no channel ok" },
                        worst.describe()
                    ),
                    None => String::new(),
                },
            },
            Err(_) => String::new(),
        };
        crate::out!(
            "  self-calibration, {n_ref} reference channels: {:.2} mm / {:.2} deg / {:.2} % RMS (mapping-based {:.2} / {:.2} / {:.2}){check}",
            s[0], s[1], s[2], m[0], m[1], m[2]
        );
        fig.references.push(n_ref as f64);
        fig.mapping.push(m);
        fig.selfcal.push(s);
    }
    let drawn = figures::selfcal_figure(tx, dir, &fig)?;
    Ok((
        drawn[0].clone(),
        "Array self-calibration: RMS errors of the non-reference OPM channels against the truth versus the number of \
         reference channels, next to the mapping-based calibration of the same channels."
            .to_string(),
    ))
}
