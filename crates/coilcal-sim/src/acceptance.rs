//! The errors of a coil model on the paper's simulated lab, measured against the lab's truth: what
//! the placement-refinement acceptance (issue 11; the library's `tests/refine.rs` and
//! `examples/refine_acceptance.rs`, coilcal-bench's `benches/refine.rs`) compares with and without
//! refinement.
//!
//! - [`lab_errors`]: with `model`, design the l = 1, 2 excitations at the fluxgate's drive level
//!   over the mapped points, simulate the 18 fluxgate-validation and 48 OPM channels' responses,
//!   calibrate them, and take the RMS distance of the estimated channel positions from the true
//!   ones, as estimated and after the best rigid (Umeyama) alignment — the relative geometry, the
//!   paper's fluxgate measure.
//! - [`lab_errors_with_scales`]: the same with the coil currents' session scales estimated jointly
//!   over each set of channels ([`coilcal::calibrate::scales`]).
//! - [`reading_errors`]: the RMS distance and angle of a mapping's readings from their true
//!   positions and axes after the best similarity transform (the gauge a refinement cannot see).

use crate::lab::{sensor_infos, TrueChannel};
use crate::paper::{PaperConfig, PaperLab};
use coilcal::align::umeyama;
use coilcal::calibrate::scales::{calibrate_with_scales, CoilScale, ScaleParams};
use coilcal::calibrate::{self, CalibrateParams, Status};
use coilcal::currents::{self, CurrentsParams};
use coilcal::model::Model;
use coilcal::types::{ChannelInfo, Excitations, Mapping, Responses};
use coilcal::{Error, Vec3};

/// RMS position errors of one set of calibrated channels against their truth.
#[derive(Clone, Debug, PartialEq)]
pub struct PositionErrors {
    /// As estimated (m).
    pub rms: f64,
    /// After the best rigid alignment to the truth (m).
    pub aligned: f64,
    /// The scale of the best similarity alignment to the truth, less 1: how much the estimate is
    /// dilated (a dilation of the coil models' frame, which the responses cannot see, shows here).
    pub dilation: f64,
    /// After the best similarity alignment (m).
    pub similar: f64,
    /// What the calibration claims of the same channels: the RMS of their reported 3-D position sd,
    /// √3 · [`calibrate::ChannelResult::sd_pos`] (m; to set beside `rms`).
    pub sd: f64,
    /// Channels with a position estimate (status `ok`, or `poor-fit` with a finite position).
    pub channels: usize,
    /// The channels whose status is not `ok` (counted above when they have a position).
    pub not_ok: Vec<String>,
    /// The channels whose designed excitations were read along a fitted tilt
    /// ([`CalibrateParams::designed_tilt`]).
    pub tilted: usize,
}

/// [`PositionErrors`] of the fluxgate-validation and the OPM channels.
#[derive(Clone, Debug, PartialEq)]
pub struct LabErrors {
    /// The 18 fluxgate-validation channels.
    pub fluxgate: PositionErrors,
    /// The 48 OPM channels.
    pub opm: PositionErrors,
}

/// Switches the coil currents' drift off: the session steps (common and per coil) and the random
/// drift since the mapping (not the fixed `change_since_mapping`).
pub fn without_drift(c: &mut PaperConfig) {
    c.drive.drift_common = 0.0;
    c.drive.drift_per_coil = 0.0;
    c.drive.drift_since_mapping = 0.0;
}

/// An ideal coil DAC: the designed currents exactly.
pub fn without_dac(c: &mut PaperConfig) {
    c.drive.dac_bits = 0;
}

/// The drive DAC's error on the currents of `excitations` driven at `peak` (T): per excitation,
/// per coil of `excitations`, the realised current less the designed one, in the units of
/// `excitations` (A per the tabulated current, as the responses are reported; module doc of
/// [`crate::paper`], "DAC quantization"). All 0 for an ideal DAC.
///
/// # Errors
/// Those of the lab's drive (a coil it does not drive, a current beyond the DAC's range).
pub fn dac_current_errors(
    lab: &PaperLab,
    excitations: &Excitations,
    peak: f64,
) -> Result<Vec<Vec<f64>>, Error> {
    let patterns = lab.excitation_patterns(excitations)?;
    let index: Vec<usize> = excitations
        .coils
        .iter()
        .map(|c| {
            lab.coils
                .names
                .iter()
                .position(|n| n == c)
                .expect("checked by excitation_patterns")
        })
        .collect();
    patterns
        .iter()
        .map(|p| {
            let (_, realised) = lab.drive(p, peak)?;
            Ok(index
                .iter()
                .map(|&c| {
                    if lab.config.drive.dac_bits == 0 {
                        0.0
                    } else {
                        realised[c] - p.currents[c]
                    }
                })
                .collect())
        })
        .collect()
}

/// The RMS of the DAC's realised errors [`dac_current_errors`] over every nonzero current of
/// `excitations` (0 for an ideal DAC): the size of the error as a lab that has measured its DAC knows
/// it, the sd the self-calibration tests give [`coilcal::calibrate::selfcal::designed_current_sd`].
/// (From the DAC's specification alone, LSB/√12 per excitation: [`PaperLab::dac_current_sd`], what
/// the coil-scale tests give `ScaleParams::current_sd`.)
///
/// # Errors
/// As [`dac_current_errors`].
pub fn dac_error_rms(lab: &PaperLab, excitations: &Excitations, peak: f64) -> Result<f64, Error> {
    let errors = dac_current_errors(lab, excitations, peak)?;
    let (mut sum, mut n) = (0.0, 0usize);
    for (row, err) in excitations.currents.iter().zip(&errors) {
        for (i, e) in row.iter().zip(err) {
            if *i != 0.0 {
                sum += e * e;
                n += 1;
            }
        }
    }
    Ok((sum / n.max(1) as f64).sqrt())
}

/// An exact reference fluxgate: its elements where and as oriented as nominal, at the nominal gain.
pub fn with_exact_probe(c: &mut PaperConfig) {
    c.fluxgate.element_position_error = 0.0;
    c.fluxgate.orthogonality_deg = 0.0;
    c.fluxgate.gain_error = 0.0;
}

/// The clean lab of the acceptance: no drift, an ideal DAC and an exact fluxgate, so that the
/// placements are the mapping's only error.
pub fn clean(c: &mut PaperConfig) {
    without_drift(c);
    without_dac(c);
    with_exact_probe(c);
}

/// The l = 1, 2 excitations of `model` at the fluxgate's peak field over the mapped points.
///
/// # Errors
/// Those of [`currents::design`].
pub fn design_excitations(model: &Model, lab: &PaperLab) -> Result<Excitations, Error> {
    Ok(currents::design(
        model,
        &lab.mapping.positions,
        &CurrentsParams {
            components: currents::parse_components("l1,l2", model.lmax())?,
            peak: lab.config.fluxgate.drive_peak,
            max_current: None,
        },
    )?
    .excitations(&model.coils, 1.0))
}

/// The paper lab of `config`, its mapping's model at `lmax` and that model's l = 1, 2 excitations
/// ([`design_excitations`]): the start of the experiments with designed excitations.
///
/// # Errors
/// Those of [`PaperLab::new`], [`coilcal::model::fit`] and [`design_excitations`].
pub fn designed_lab(
    config: &PaperConfig,
    lmax: usize,
) -> Result<(PaperLab, Model, Excitations), Error> {
    let lab = PaperLab::new(config)?;
    let (model, _) = coilcal::model::fit(
        &lab.mapping,
        &coilcal::model::FitParams { lmax, origin: None },
    )?;
    let exc = design_excitations(&model, &lab)?;
    Ok((lab, model, exc))
}

/// Calibrates `responses` with `model` and measures the positions against `truth` (module docs).
///
/// # Errors
/// Those of [`calibrate::assemble`]; [`Error::NotEnoughData`] when fewer than three channels have
/// a position estimate.
pub fn position_errors(
    model: &Model,
    responses: &Responses,
    excitations: &Excitations,
    info: &[ChannelInfo],
    truth: &[TrueChannel],
) -> Result<PositionErrors, Error> {
    position_errors_with(
        model,
        responses,
        excitations,
        info,
        truth,
        &CalibrateParams::default(),
    )
}

/// [`position_errors`] with the calibration's options `params`.
///
/// # Errors
/// As [`position_errors`].
pub fn position_errors_with(
    model: &Model,
    responses: &Responses,
    excitations: &Excitations,
    info: &[ChannelInfo],
    truth: &[TrueChannel],
    params: &CalibrateParams,
) -> Result<PositionErrors, Error> {
    let a = calibrate::assemble(model, responses, Some(excitations), Some(info))?;
    let results = calibrate::calibrate(model, &a.excitations, &a.channels, params);
    measure(&results, truth)
}

/// As [`position_errors`], with the coil currents' session scales estimated jointly over the
/// channels ([`calibrate_with_scales`]); `sessions[i]` is the session of `truth[i]`'s single-coil
/// responses. `current_sd`, by excitation name, replaces [`ScaleParams::current_sd`] (the sizes of
/// the designed currents' realisation errors, as [`PaperLab::dac_current_sd`] gives them). Also
/// returns the estimated scales.
///
/// # Errors
/// As [`position_errors`] and [`calibrate_with_scales`].
#[allow(clippy::too_many_arguments)]
pub fn position_errors_with_scales(
    model: &Model,
    responses: &Responses,
    excitations: &Excitations,
    info: &[ChannelInfo],
    truth: &[TrueChannel],
    sessions: &[String],
    params: &ScaleParams,
    current_sd: Option<&[(String, f64)]>,
) -> Result<(PositionErrors, Vec<CoilScale>), Error> {
    let a = calibrate::assemble(model, responses, Some(excitations), Some(info))?;
    let mut params = params.clone();
    if let Some(by_name) = current_sd {
        params.current_sd = a
            .excitations
            .iter()
            .map(|x| {
                by_name
                    .iter()
                    .find(|(n, _)| *n == x.name)
                    .map_or(f64::NAN, |(_, sd)| *sd)
            })
            .collect();
    }
    let session_of: std::collections::HashMap<&str, &str> = truth
        .iter()
        .zip(sessions)
        .map(|(t, s)| (t.name.as_str(), s.as_str()))
        .collect();
    let sessions: Vec<String> = a
        .channels
        .iter()
        .map(|c| {
            session_of
                .get(c.name.as_str())
                .map(|s| s.to_string())
                .ok_or_else(|| Error::Inconsistent(format!("no session for channel `{}`", c.name)))
        })
        .collect::<Result<_, _>>()?;
    let cal = calibrate_with_scales(model, &a.excitations, &a.channels, &sessions, &params)?;
    Ok((measure(&cal.results, truth)?, cal.scales))
}

/// [`PositionErrors`] of calibration `results` against `truth`.
fn measure(
    results: &[calibrate::ChannelResult],
    truth: &[TrueChannel],
) -> Result<PositionErrors, Error> {
    let (mut est, mut tru, mut not_ok) = (Vec::new(), Vec::new(), Vec::new());
    let mut var = 0.0;
    for r in results {
        if r.status != Status::Ok {
            not_ok.push(r.channel.clone());
        }
        let usable = r.status == Status::Ok
            || (r.status == Status::PoorFit && r.position.iter().all(|x| x.is_finite()));
        if !usable {
            continue;
        }
        let t = truth.iter().find(|t| t.name == r.channel).ok_or_else(|| {
            Error::Inconsistent(format!("no truth for calibrated channel `{}`", r.channel))
        })?;
        est.push(r.position);
        tru.push(t.position);
        var += 3.0 * r.sd_pos.powi(2);
    }
    let rms = (est
        .iter()
        .zip(&tru)
        .map(|(p, q)| (p - q).norm_squared())
        .sum::<f64>()
        / est.len().max(1) as f64)
        .sqrt();
    let aligned = umeyama(&est, &tru, false)?.rms;
    let similarity = umeyama(&est, &tru, true)?;
    Ok(PositionErrors {
        rms,
        aligned,
        dilation: similarity.scale - 1.0,
        similar: similarity.rms,
        sd: (var / est.len().max(1) as f64).sqrt(),
        channels: est.len(),
        not_ok,
        tilted: results
            .iter()
            .filter(|r| matches!(r.tilt, calibrate::TiltOutcome::Fitted { .. }))
            .count(),
    })
}

/// The fluxgate-validation and OPM position errors of `model` on `lab` (module docs).
///
/// # Errors
/// Those of [`design_excitations`], the lab's responses and [`position_errors`].
pub fn lab_errors(lab: &PaperLab, model: &Model) -> Result<LabErrors, Error> {
    lab_errors_with(lab, model, &CalibrateParams::default())
}

/// [`lab_errors`] with the calibration's options `params` (e.g. a designed-excitation tilt).
///
/// # Errors
/// As [`lab_errors`].
pub fn lab_errors_with(
    lab: &PaperLab,
    model: &Model,
    params: &CalibrateParams,
) -> Result<LabErrors, Error> {
    let exc = design_excitations(model, lab)?;
    let fg = lab.fluxgate_responses(Some(&exc))?;
    let opm = lab.opm_responses(Some(&exc))?;
    Ok(LabErrors {
        fluxgate: position_errors_with(
            model,
            &fg,
            &exc,
            &sensor_infos(&lab.fluxgate),
            &lab.fluxgate,
            params,
        )?,
        opm: position_errors_with(model, &opm, &exc, &lab.opm_cad, &lab.opm, params)?,
    })
}

/// [`lab_errors`] with the coil currents' session scales estimated ([`position_errors_with_scales`];
/// the lab's sessions, [`PaperLab::fluxgate_sessions`], [`PaperLab::opm_sessions`]); also the scales
/// of the fluxgate validation and of the OPMs. With `dac`, the estimate is told what the lab knows
/// of its DAC ([`PaperLab::dac_current_sd`] at each set's drive level, as
/// [`ScaleParams::current_sd`]); otherwise `params` as given.
///
/// # Errors
/// As [`lab_errors`] and [`calibrate_with_scales`].
pub fn lab_errors_with_scales(
    lab: &PaperLab,
    model: &Model,
    params: &ScaleParams,
    dac: bool,
) -> Result<(LabErrors, Vec<CoilScale>, Vec<CoilScale>), Error> {
    let exc = design_excitations(model, lab)?;
    let fg = lab.fluxgate_responses(Some(&exc))?;
    let opm = lab.opm_responses(Some(&exc))?;
    let with_dac = |peak: f64| -> Result<Option<Vec<(String, f64)>>, Error> {
        dac.then(|| lab.dac_current_sd(&exc, peak)).transpose()
    };
    let (fluxgate, fs) = position_errors_with_scales(
        model,
        &fg,
        &exc,
        &sensor_infos(&lab.fluxgate),
        &lab.fluxgate,
        &lab.fluxgate_sessions(),
        params,
        with_dac(lab.config.fluxgate.drive_peak)?.as_deref(),
    )?;
    let (opm, os) = position_errors_with_scales(
        model,
        &opm,
        &exc,
        &lab.opm_cad,
        &lab.opm,
        &lab.opm_sessions(),
        params,
        with_dac(lab.config.opm.drive_peak)?.as_deref(),
    )?;
    Ok((LabErrors { fluxgate, opm }, fs, os))
}

/// The net dilation ε of the true placements against the nominal jig, the one a refinement cannot
/// see ([`coilcal::model::refine::RefineReport::scale_sd`] is its sd): ε = Σ_p a_p·t_p / Σ_p |a_p|²,
/// t_p the shift of placement p's readings' centroid from the nominal one (its translation error,
/// and the probe's common element offset as oriented there), a_p the nominal centroid's arm from
/// the placements' mean ([`coilcal::model::refine::placement_dilation`] with the true positions).
/// `mapping` holds the nominal readings, `truth` the true ones, in order.
///
/// # Errors
/// [`Error::InvalidOption`] without placements; [`Error::Inconsistent`] with readings that do not
/// match.
pub fn placement_dilation(mapping: &Mapping, truth: &[TrueChannel]) -> Result<f64, Error> {
    if truth.len() != mapping.positions.len() {
        return Err(Error::Inconsistent(format!(
            "placement_dilation: {} readings, {} true ones",
            mapping.positions.len(),
            truth.len()
        )));
    }
    let truth: Vec<Vec3> = truth.iter().map(|t| t.position).collect();
    coilcal::model::refine::placement_dilation(mapping, &truth)
}

/// RMS distance (m) and angle (rad) of a mapping's readings from their true positions and axes,
/// after the best similarity transform.
///
/// # Errors
/// Those of [`umeyama`] (too few or collinear readings, or a truth of another length).
pub fn reading_errors(mapping: &Mapping, truth: &[TrueChannel]) -> Result<(f64, f64), Error> {
    let tru: Vec<Vec3> = truth.iter().map(|t| t.position).collect();
    let fit = umeyama(&mapping.positions, &tru, true)?;
    let angle = (mapping
        .axes
        .iter()
        .zip(truth)
        .map(|(n, t)| fit.rotate(n).dot(&t.axis).clamp(-1.0, 1.0).acos().powi(2))
        .sum::<f64>()
        / truth.len().max(1) as f64)
        .sqrt();
    Ok((fit.rms, angle))
}
