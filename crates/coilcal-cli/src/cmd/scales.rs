//! `coilcal calibrate --coil-scales`: the calibration with the coil currents' session scales
//! estimated jointly over the array (`coilcal::calibrate::scales`), its summary and scales.tsv.

use anyhow::{bail, Result};

use coilcal::calibrate::scales::{self, CoilScale, ScaleParams};
use coilcal::calibrate::{Assembled, CalibrateParams};
use coilcal::field::CoilField;
use coilcal::io::ChannelInfo;

/// The options of `--coil-scales`.
pub struct ScaleOptions<'a> {
    /// `--scale-prior` (relative sd of log s), `None` for none.
    pub prior: Option<f64>,
    /// `--designed-scales`.
    pub designed: scales::DesignedScales,
    /// `--current-sd` (A), `None` for not known.
    pub current_sd: Option<f64>,
    /// `--drives`: the recordings whose drive amplitudes refer `current_sd` to each excitation.
    pub drives: &'a [std::path::PathBuf],
    /// `--scales-output`.
    pub output: Option<&'a std::path::Path>,
}

/// `--designed-scales`.
#[derive(Clone, Copy, Debug, clap::ValueEnum)]
pub enum DesignedArg {
    /// One scale per coil in each designed excitation and session (drift and DAC errors).
    PerExcitation,
    /// One scale per coil and session, shared by the session's designed excitations (drift).
    PerCoil,
    /// None: the designed currents as given.
    Held,
}

impl From<DesignedArg> for scales::DesignedScales {
    fn from(a: DesignedArg) -> Self {
        match a {
            DesignedArg::PerExcitation => scales::DesignedScales::PerExcitation,
            DesignedArg::PerCoil => scales::DesignedScales::PerCoil,
            DesignedArg::Held => scales::DesignedScales::Held,
        }
    }
}

/// `--scale-prior`: the relative sd of the prior on log s, or none.
#[derive(Clone, Copy, Debug)]
pub struct ScalePrior(pub Option<f64>);

/// `--scale-prior`: a relative size as a fraction or in % (`1%`, `0.01`), or `none`.
pub fn parse_scale_prior(s: &str) -> Result<ScalePrior, String> {
    let t = s.trim();
    if t.eq_ignore_ascii_case("none") {
        return Ok(ScalePrior(None));
    }
    match t.strip_suffix('%') {
        Some(p) => p.trim().parse::<f64>().ok().map(|x| x / 100.0),
        None => t.parse::<f64>().ok(),
    }
    .filter(|x| x.is_finite() && *x > 0.0)
    .map(|x| ScalePrior(Some(x)))
    .ok_or_else(|| {
        format!("`{s}` is not a relative size > 0 (e.g. 1% or 0.01), nor `none` for no prior")
    })
}

/// The largest `--current-sd` (A): the error of a coil current no lab's drive reaches (coil sets are
/// driven with micro- to a few amperes); a larger one is a unit slip, and its square would swamp
/// every other term of the sd.
pub const MAX_CURRENT_SD: f64 = 10.0;

/// `--current-sd` of `calibrate --coil-scales` and `self-calibrate`: a current with its unit (A, mA,
/// uA or µA), from 0 (an exact drive) to [`MAX_CURRENT_SD`], returned in A.
pub fn parse_current_sd(s: &str) -> Result<f64, String> {
    let t = s.trim();
    // Longest unit first, so that `mA` is not read as `A`.
    let amps = [("mA", 1e-3), ("uA", 1e-6), ("µA", 1e-6), ("A", 1.0)]
        .iter()
        .find_map(|(u, f)| {
            t.strip_suffix(u)
                .and_then(|n| n.trim().parse::<f64>().ok())
                .map(|x| x * f)
        })
        .filter(|x| x.is_finite() && *x >= 0.0)
        .ok_or_else(|| {
            format!("`{s}` is not a current with its unit, e.g. 30uA or 0.03mA (A, mA, uA or µA), at least 0")
        })?;
    if amps > MAX_CURRENT_SD {
        return Err(format!(
            "`{s}` is {amps:.3e} A, beyond any lab's coil currents: a current's sd is at most {MAX_CURRENT_SD} A \
             (a DAC's resolution is micro- to milliamperes; check the unit, e.g. 30uA)"
        ));
    }
    Ok(amps)
}

/// The session of each assembled channel from channels.tsv (`session`; one session, `all`, for
/// channels without one).
pub fn sessions(assembled: &Assembled, info: Option<&[ChannelInfo]>) -> Vec<String> {
    let of: std::collections::HashMap<&str, &str> = info
        .unwrap_or_default()
        .iter()
        .filter_map(|c| c.session.as_deref().map(|s| (c.channel.as_str(), s)))
        .collect();
    assembled
        .channels
        .iter()
        .map(|c| of.get(c.name.as_str()).unwrap_or(&"all").to_string())
        .collect()
}

/// Runs the joint estimate and prints what it found; returns the channels' results and the scales.
pub fn run(
    model: &dyn CoilField,
    assembled: &Assembled,
    sessions: &[String],
    calibrate: CalibrateParams,
    options: &ScaleOptions,
) -> Result<(Vec<coilcal::calibrate::ChannelResult>, Vec<CoilScale>)> {
    // --current-sd shapes the prior of the scales: without a prior, or without --drives and
    // designed scales, it would be silently ignored.
    if options.current_sd.is_some() {
        if options.prior.is_none() {
            bail!(
                "--current-sd sizes the prior of the coil scales, and --scale-prior none turns the \
                 prior off: give a --scale-prior (e.g. 1%) or leave out --current-sd"
            );
        }
        if matches!(options.designed, scales::DesignedScales::Held) && options.drives.is_empty() {
            bail!(
                "--current-sd without --drives sizes the prior of the designed currents' scales, and \
                 --designed-scales held estimates none: use per-excitation or per-coil, give the \
                 recordings' --drives (then the single coils' drives get it), or leave out --current-sd"
            );
        }
    }
    let current_sd = match options.current_sd {
        None => Vec::new(),
        Some(sd) => realisation_sd(assembled, sd, options.drives)?,
    };
    let params = ScaleParams {
        prior: options.prior,
        designed: options.designed,
        current_sd,
        calibrate,
        ..Default::default()
    };
    let cal = scales::calibrate_with_scales(
        model,
        &assembled.excitations,
        &assembled.channels,
        sessions,
        &params,
    )
    .map_err(|e| anyhow::Error::new(e).context("--coil-scales"))?;
    let r = &cal.report;
    crate::out!(
        "coil scales: {} over {} session(s), {} LM iterations{}, weighted cost {:.4e} -> {:.4e}, condition {:.1e}, prior {}",
        cal.scales.len(),
        r.sessions.len(),
        r.iterations,
        if r.converged { "" } else { " (not converged)" },
        r.cost_start,
        r.cost_end,
        r.condition,
        options
            .prior
            .map_or("none".to_string(), |p| format!("{} %", coilcal::io::fmt_num(p * 100.0)))
    );
    for s in &r.sessions {
        let of: Vec<&CoilScale> = cal
            .scales
            .iter()
            .filter(|c| c.session == s.session)
            .collect();
        let dev: Vec<f64> = of.iter().map(|c| (c.scale - 1.0).abs()).collect();
        let (worst, k) = dev
            .iter()
            .enumerate()
            .fold((0.0, 0), |a, (i, &d)| if d > a.0 { (d, i) } else { a });
        crate::out!(
            "  session {}: {} channels of {} sensors, {} scales, largest |s - 1| {:.3} % ({}, sd {:.3} %); {}",
            s.session,
            s.channels,
            s.sensors,
            of.len(),
            worst * 100.0,
            of.get(k).map_or("", |c| c.coil.as_str()),
            of.get(k).map_or(f64::NAN, |c| c.sd * 100.0),
            if s.gauge_fixed {
                "gains refer to the session's mean coil current (geometric mean of its scales 1)"
            } else {
                "gains refer to the designed excitations' currents"
            }
        );
    }
    Ok((cal.results, cal.scales))
}

/// [`ScaleParams::current_sd`] from `--current-sd` `sd` (A) and the `--drives` recordings: each
/// excitation's realisation error in its own currents' units, sd / A_e with A_e its drive amplitude
/// (the responses are per unit of it) in the recordings that hold a channel being calibrated (of
/// several, the smallest amplitude: the largest error). Without recordings the designed excitations are taken as driven at
/// excitations.tsv's currents (A_e = 1) and the single coils' realisation is not known (their
/// amplitude is in no file). An excitation no recording drives is not known either (said on stderr).
fn realisation_sd(
    assembled: &Assembled,
    sd: f64,
    drives: &[std::path::PathBuf],
) -> Result<Vec<f64>> {
    if drives.is_empty() {
        return Ok(assembled
            .excitations
            .iter()
            .map(|x| if x.is_single_coil() { f64::NAN } else { sd })
            .collect());
    }
    // Excitation name -> (smallest |amplitude| (A), its recording, the largest), over the
    // recordings that hold a channel being calibrated (a dataset's other recordings, e.g. the
    // fluxgate's, drive the same coils at other amplitudes).
    let calibrated: std::collections::HashSet<&str> =
        assembled.channels.iter().map(|c| c.name.as_str()).collect();
    let mut amplitude: std::collections::HashMap<String, (f64, &std::path::Path, f64)> =
        std::collections::HashMap::new();
    let mut unused = Vec::new();
    for path in drives {
        let (channels, driven) = coilcal::io::raw::read_drives(path)?;
        if !channels.iter().any(|c| calibrated.contains(c.as_str())) {
            unused.push(path.display().to_string());
            continue;
        }
        for d in driven {
            let a = d.amplitude.abs();
            let e = amplitude.entry(d.name).or_insert((a, path, a));
            if a < e.0 {
                (e.0, e.1) = (a, path);
            }
            e.2 = e.2.max(a);
        }
    }
    let mut missing = Vec::new();
    let mut unequal = Vec::new();
    let out = assembled
        .excitations
        .iter()
        .map(|x| match amplitude.get(&x.name) {
            Some(&(a, path, largest)) => {
                if largest > a * (1.0 + 1e-9) {
                    unequal.push(format!("{} ({:e} A in {})", x.name, a, path.display()));
                }
                sd / a
            }
            None => {
                missing.push(x.name.as_str());
                f64::NAN
            }
        })
        .collect();
    if !unused.is_empty() {
        eprintln!(
            "note: --drives: {} record(s) none of the channels calibrated here, not used: {}",
            unused.len(),
            unused.join(", ")
        );
    }
    if !missing.is_empty() {
        eprintln!(
            "warning: --drives: no recording drives {} ({} excitation(s)): their currents' realisation \
             error is not known (the scale prior alone)",
            missing.join(", "),
            missing.len()
        );
    }
    if !unequal.is_empty() {
        eprintln!(
            "note: --drives: driven at several amplitudes, sized at the smallest: {}",
            unequal.join(", ")
        );
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::parse_current_sd as parse_current;

    #[test]
    fn current_sd_takes_a_unit() {
        for (text, amps) in [
            ("0.5A", 0.5),
            ("30uA", 30e-6),
            ("30 µA", 30e-6),
            ("2.5e-2mA", 2.5e-5),
            ("0A", 0.0),
        ] {
            let v = parse_current(text).unwrap();
            assert!((v - amps).abs() <= 1e-12 * amps, "{text}: {v}");
        }
        for bad in ["30", "-1mA", "30 mV", "nanA", "infA", "", "1e300A", "11A"] {
            let e = parse_current(bad).unwrap_err();
            assert!(e.contains("30uA"), "{bad}: {e}");
        }
    }
}
