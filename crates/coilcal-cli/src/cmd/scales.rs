//! `coilcal calibrate --coil-scales`: its options, and the summary of the coil currents' session
//! scales estimated jointly over the array (`coilcal::calibrate::scales`).

use coilcal::calibrate::scales::{self, CoilScale, ScaleReport};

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
        super::options::library_word(a)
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

/// Prints what the joint estimate of the coil scales found: its cost, and per session the largest
/// departure from 1 and what the gains refer to.
pub fn report(scales: &[CoilScale], r: &ScaleReport, prior: Option<f64>) {
    crate::out!(
        "coil scales: {} over {} session(s), {} LM iterations{}, weighted cost {:.4e} -> {:.4e}, condition {:.1e}, prior {}",
        scales.len(),
        r.sessions.len(),
        r.iterations,
        if r.converged { "" } else { " (not converged)" },
        r.cost_start,
        r.cost_end,
        r.condition,
        prior.map_or("none".to_string(), |p| format!("{} %", coilcal::num::fmt_num(p * 100.0)))
    );
    for s in &r.sessions {
        let of: Vec<&CoilScale> = scales.iter().filter(|c| c.session == s.session).collect();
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
