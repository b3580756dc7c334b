//! Array self-calibration on the paper's simulated lab, next to the mapping-based calibration of
//! the same lab: RMS position, orientation and gain errors against the truth, versus the number of
//! array channels and of reference channels.
//!
//! `cargo run --release -p coilcal --example selfcal_acceptance [SEED]`. Arrays: the lab's own 48
//! OPM channels (24 cells), and helmets of 50-150 two-channel cells on the head sphere ([`helmet`]),
//! whose responses the lab's coils make with the OPM's relative noise. References: whole cells, from
//! the truth. The mapping-based calibration uses the lab's fluxgate mapping (lmax 5) and the same
//! responses; the self-calibration starts from that model.
//!
//! Besides the errors it measures how honest the reported sd are: the RMS z-score (error / sd:
//! position per axis component, angle, gain; 1 when honest) and the share of the errors within 1
//! and 2 sd. Environment: `SC_ARRAYS=paper,200` only the arrays whose names contain a word;
//! `SC_LMAX`; `SC_DRIFT=0` no session drift model (the paper lab's B_x and B_y sessions, each in a
//! single-coil and a designed-excitation run, are modelled by default); `SC_COMMON=1` one drift per
//! run common to all coils instead of one per coil; `SC_TAIL=n` degrees beyond lmax counted in the
//! sd (3; 0: none); `SC_DAC_BITS=0`, `SC_SIM_DRIFT=0` the lab without its DAC quantization or
//! current drift; `SC_ITER` the most LM iterations (1000); `SC_CURRENT_SD` the sd of the designed
//! excitations' currents that the paper lab's sd count (A; `x0.5` the lab's DAC error times 0.5;
//! default the DAC's error, 0: none); `SC_SINGLE=1` the paper lab's single-coil responses only
//! (no designed excitations); `SC_PRESET=paper-realistic` that preset's lab; `SC_REF_EFFECTIVE=1` the paper lab's references at their
//! single-coil session's effective axis and gain (with the OPMs' cross-axis error); `SC_CHECKS=1` every
//! reference sensor's line of the reference check (`selfcal::references`; its outcome is printed
//! always); `SC_NOISE=F` the OPM
//! noise times F; `SC_INJECT` designed-current errors added through the true fields (see `inject`);
//! `SC_FIT_CURRENTS=0` the designed currents' errors as a known error of the sd, not unknowns. `SC_DRIFT=0 SC_TAIL=0` is the self-calibration without either uncertainty model.

use coilcal::calibrate::selfcal::{self, Reference, SelfCalParams, SelfStart};
use coilcal::calibrate::{self, CalibrateParams, ChannelResult, Status};
use coilcal::currents::{self, CurrentsParams};
use coilcal::model::{self, FitParams, Model};
use coilcal::types::{Excitations, Responses};
use coilcal::Vec3;
use coilcal_sim::acceptance;
use coilcal_sim::lab::{self, sensor_infos, TrueChannel};
use coilcal_sim::paper::{PaperConfig, PaperLab};
use rand::Rng;

fn design(model: &Model, lab: &PaperLab) -> Excitations {
    currents::design(
        model,
        &lab.mapping.positions,
        &CurrentsParams {
            components: currents::parse_components("l1,l2", model.lmax()).unwrap(),
            peak: 12.5e-9,
            max_current: None,
        },
    )
    .unwrap()
    .excitations(&model.coils, 1.0)
}

/// `cells` two-channel OPM cells on the head sphere (radius 0.1 m about the centre of the paper's
/// holder sphere), a Fibonacci cap up to 70° from the top, channels along the two tangential axes
/// off by ~2°, gains 2.7 V/nT ± 10 %.
pub fn helmet(lab: &PaperLab, cells: usize, seed: u64) -> Vec<TrueChannel> {
    let a = &lab.config.array;
    let head = Vec3::from(a.centre) - Vec3::y() * a.radius;
    let mut rng = lab::rng(seed);
    let mut out = Vec::new();
    let cap = 1.0 - 70f64.to_radians().cos();
    for i in 0..cells {
        let h = 1.0 - cap * (i as f64 + 0.5) / cells as f64;
        let phi = i as f64 * std::f64::consts::PI * (3.0 - 5f64.sqrt());
        let s = (1.0 - h * h).sqrt();
        // Sphere's pole along +y.
        let n = Vec3::new(s * phi.cos(), h, s * phi.sin());
        let e1 = (Vec3::x() - n * n.x).normalize();
        let e2 = n.cross(&e1);
        let position = head + n * a.radius;
        for (k, e) in [e1, e2].iter().enumerate() {
            let tilt = Vec3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
            ) * 2f64.to_radians();
            out.push(TrueChannel {
                name: format!("H{:03}-{}", i + 1, ["bx", "by"][k]),
                sensor: format!("H{:03}", i + 1),
                position,
                axis: (e + tilt.cross(e)).normalize(),
                gain: 2.7e9 * (1.0 + 0.1 * rng.random_range(-1.0..1.0)),
            });
        }
    }
    out
}

/// The accuracy of `res` on the channels in `which` against the truth, and the honesty of its sd.
struct Score {
    /// Channels with an estimate.
    n: usize,
    /// RMS position error (m), angle error (rad), relative gain error.
    rms: [f64; 3],
    /// RMS z-score of position (per axis, error/sd_pos), angle (error/sd_angle), gain.
    z: [f64; 3],
    /// Fraction of |z| within 1 and within 2 (position per axis component, angle, gain).
    within: [[f64; 2]; 3],
}

fn score(res: &[ChannelResult], truth: &[TrueChannel], which: &[usize]) -> Score {
    let mut zs: [Vec<f64>; 3] = [vec![], vec![], vec![]];
    let mut s = [0.0; 3];
    let mut n = 0;
    for &i in which {
        let (r, t) = (&res[i], &truth[i]);
        if !r.status.is_estimated() || !r.position.iter().all(|x| x.is_finite()) {
            continue;
        }
        let d = r.position - t.position;
        let da = r.axis().angle(&t.axis);
        let dg = r.gain() / t.gain - 1.0;
        s[0] += d.norm_squared();
        s[1] += da * da;
        s[2] += dg * dg;
        zs[0].extend(d.iter().map(|x| x / r.sd_pos));
        zs[1].push(da / r.sd_angle);
        // sd_gain is relative.
        zs[2].push(dg / r.sd_gain);
        n += 1;
    }
    let rms = |v: &[f64]| (v.iter().map(|x| x * x).sum::<f64>() / v.len().max(1) as f64).sqrt();
    let frac = |v: &[f64], k: f64| {
        v.iter().filter(|x| x.abs() <= k).count() as f64 / v.len().max(1) as f64
    };
    Score {
        n,
        rms: s.map(|x| (x / n.max(1) as f64).sqrt()),
        z: [rms(&zs[0]), rms(&zs[1]), rms(&zs[2])],
        within: [0, 1, 2].map(|q| [frac(&zs[q], 1.0), frac(&zs[q], 2.0)]),
    }
}

fn row(label: &str, e: &Score) -> String {
    let pc = |x: f64| (x * 100.0).round() as i64;
    format!(
        "{label:<9} {:>4} | {:>6.3} mm {:>6.3} deg {:>6.3} % | z {:>5.2} {:>5.2} {:>5.2} | in 1/2 sd % {:>3}/{:>3} {:>3}/{:>3} {:>3}/{:>3}",
        e.n,
        e.rms[0] * 1e3,
        e.rms[1].to_degrees(),
        e.rms[2] * 100.0,
        e.z[0],
        e.z[1],
        e.z[2],
        pc(e.within[0][0]),
        pc(e.within[0][1]),
        pc(e.within[1][0]),
        pc(e.within[1][1]),
        pc(e.within[2][0]),
        pc(e.within[2][1]),
    )
}

/// Diagnostic (`SC_INJECT`): adds designed-current errors to the paper responses, linearly
/// through the true coil fields: `gauss:SD` independent Gaussian errors of sd SD (A) per nonzero
/// designed current; `dac` the errors of the lab's 16-bit DAC (to run on a lab without it,
/// `SC_DAC_BITS=0`); `flip` those errors with random signs; `perm` those errors permuted at random
/// over the currents.
fn inject(lab: &PaperLab, exc: &Excitations, resp: &mut Responses, how: &str, seed: u64) {
    let mut rng = lab::rng(seed + 99);
    let dac_errors = || {
        let mut c = lab.config.clone();
        c.drive.dac_bits = 16;
        let on = PaperLab::new(&c).unwrap();
        acceptance::dac_current_errors(&on, exc, lab.config.opm.drive_peak).unwrap()
    };
    let errors: Vec<Vec<f64>> = if let Some(sd) = how.strip_prefix("gauss:") {
        let sd: f64 = sd.parse().unwrap();
        exc.currents
            .iter()
            .map(|row| {
                row.iter()
                    .map(|&i| {
                        if i == 0.0 {
                            0.0
                        } else {
                            sd * rng.sample::<f64, _>(rand_distr::StandardNormal)
                        }
                    })
                    .collect()
            })
            .collect()
    } else {
        let mut e = dac_errors();
        match how {
            "dac" => {}
            "flip" => {
                for x in e.iter_mut().flatten() {
                    if rng.random_bool(0.5) {
                        *x = -*x;
                    }
                }
            }
            "perm" => {
                let mut all: Vec<f64> = e.iter().flatten().copied().filter(|x| *x != 0.0).collect();
                for i in (1..all.len()).rev() {
                    let j = rng.random_range(0..=i);
                    all.swap(i, j);
                }
                let mut it = all.into_iter();
                for (row, cur) in e.iter_mut().zip(&exc.currents) {
                    for (x, i) in row.iter_mut().zip(cur) {
                        if *i != 0.0 {
                            *x = it.next().unwrap_or(0.0);
                        }
                    }
                }
            }
            _ => panic!("SC_INJECT: gauss:SD, dac, flip or perm"),
        }
        e
    };
    let delta = Excitations {
        names: exc.names.clone(),
        coils: exc.coils.clone(),
        currents: errors,
    };
    let d = lab::responses(&lab.coils, Some(&delta), &lab.opm, 0.0, 0.0, seed);
    for (ci, name) in d.excitations.iter().enumerate() {
        let Some(ri) = resp.excitations.iter().position(|n| n == name) else {
            continue;
        };
        if !exc.names.contains(name) {
            continue;
        }
        for (k, ch) in resp.channels.iter().enumerate() {
            let dk = d.channels.iter().position(|n| n == ch).unwrap();
            if let (Some(y), Some(dy)) = (resp.values[k][ri].as_mut(), d.values[dk][ci]) {
                *y += dy;
            }
        }
    }
}

/// The run's options, read from the argument and the environment (see the module doc).
struct Config {
    /// The lab's seed (the first argument).
    seed: u64,
    /// `SC_LMAX`: the self-calibration's degree (default per array size, see [`lmax_of`]).
    lmax: Option<usize>,
    /// `SC_PRESET=paper-realistic`: that preset's lab.
    realistic: bool,
    /// `SC_DAC_BITS`: the lab's DAC bits.
    dac_bits: Option<u32>,
    /// `SC_NOISE`: the factor on the OPM noise.
    noise: Option<f64>,
    /// `SC_SIM_DRIFT=0`: the lab without current drift.
    no_sim_drift: bool,
    /// `SC_CURRENT_SD`, as given (read once the DAC's error is known, see [`current_sd`]).
    current_sd: Result<String, std::env::VarError>,
    /// `SC_SINGLE=1`: the paper lab's single-coil responses only.
    single: bool,
    /// `SC_INJECT`: the designed-current errors added (see [`inject`]).
    inject: Option<String>,
    /// `SC_ARRAYS`: the words of the arrays' names run.
    only: Option<String>,
    /// Not `SC_DRIFT=0`: the paper lab's session drift modelled.
    drift: bool,
    /// `SC_COMMON=1`: one drift per run common to all coils.
    common: bool,
    /// `SC_ITER`: the most LM iterations.
    max_iterations: usize,
    /// `SC_TAIL`: the degrees beyond lmax counted in the sd.
    tail: usize,
    /// `SC_REF_EFFECTIVE=1`: the paper lab's references at their effective axis and gain.
    ref_effective: bool,
    /// `SC_CHECKS=1`: every reference sensor's line of the reference check.
    checks: bool,
    /// `SC_LAB=easy|hard`: the mapping's placement errors 0.3 mm / 0.5° (easy) or 1 mm / 1° with
    /// 3× the OPM and fluxgate noise (hard); the preset's otherwise.
    lab: Option<String>,
    /// `SC_REFS=2,3,4,6`: the paper array's numbers of reference cells.
    refs: Option<Vec<usize>>,
    /// Not `SC_INFO=0`: the mapping model as information, not only as the start.
    information: bool,
    /// `SC_START=cad`: start from the OPMs' CAD geometry, no mapping model.
    cad: bool,
    /// `SC_OFF=MM`: the first reference cell given MM millimetres off its true position.
    off: f64,
    /// Not `SC_FIT_CURRENTS=0`: the designed currents with an sd are unknowns of the fit.
    fit_currents: bool,
}

/// Reads the run's options from the argument and the environment.
fn read_config() -> Config {
    let is = |var: &str, value: &str| std::env::var(var).is_ok_and(|v| v == value);
    Config {
        seed: std::env::args()
            .nth(1)
            .and_then(|s| s.parse().ok())
            .unwrap_or(2022),
        lmax: std::env::var("SC_LMAX").ok().and_then(|s| s.parse().ok()),
        realistic: is("SC_PRESET", "paper-realistic"),
        dac_bits: std::env::var("SC_DAC_BITS")
            .ok()
            .and_then(|s| s.parse().ok()),
        noise: std::env::var("SC_NOISE")
            .ok()
            .and_then(|s| s.parse::<f64>().ok()),
        no_sim_drift: is("SC_SIM_DRIFT", "0"),
        current_sd: std::env::var("SC_CURRENT_SD"),
        single: is("SC_SINGLE", "1"),
        inject: std::env::var("SC_INJECT").ok(),
        only: std::env::var("SC_ARRAYS").ok(),
        drift: std::env::var("SC_DRIFT").map_or(true, |v| v != "0"),
        common: is("SC_COMMON", "1"),
        max_iterations: std::env::var("SC_ITER")
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or(1000),
        tail: std::env::var("SC_TAIL")
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or(3),
        ref_effective: is("SC_REF_EFFECTIVE", "1"),
        checks: is("SC_CHECKS", "1"),
        lab: std::env::var("SC_LAB").ok(),
        refs: std::env::var("SC_REFS").ok().map(|v| {
            v.split(',')
                .map(|x| x.parse().expect("SC_REFS=2,4"))
                .collect()
        }),
        information: std::env::var("SC_INFO").map_or(true, |v| v != "0"),
        cad: is("SC_START", "cad"),
        off: std::env::var("SC_OFF")
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or(0.0),
        fit_currents: std::env::var("SC_FIT_CURRENTS").map_or(true, |v| v != "0"),
    }
}

/// The self-calibration's degree for an array of `channels` channels.
fn lmax_of(c: &Config, channels: usize) -> usize {
    // The paper's 48 channels carry lmax 4 (at lmax 5 the unknowns nearly equal the responses); a
    // helmet's wider cap needs lmax 6 to bring the truncation near the noise.
    c.lmax.unwrap_or(if channels <= 48 { 4 } else { 6 })
}

/// The paper lab's configuration, with the diagnostics' changes.
fn lab_config(c: &Config) -> PaperConfig {
    let mut config = PaperConfig {
        seed: c.seed,
        ..if c.realistic {
            PaperConfig::paper_realistic()
        } else {
            PaperConfig::default()
        }
    };
    // Diagnostics: the lab without its DAC quantization (SC_DAC_BITS=0) or its drift
    // (SC_SIM_DRIFT=0), to see which error source the residual comes from.
    if let Some(b) = c.dac_bits {
        config.drive.dac_bits = b;
    }
    if let Some(f) = c.noise {
        config.opm.noise *= f;
    }
    match c.lab.as_deref() {
        Some("easy") => {
            config.fluxgate.placement_position_error = 0.3e-3;
            config.fluxgate.placement_angle_error_deg = 0.5;
        }
        Some("hard") => {
            config.fluxgate.placement_position_error = 1e-3;
            config.fluxgate.placement_angle_error_deg = 1.0;
            config.fluxgate.noise *= 3.0;
            config.opm.noise *= 3.0;
        }
        _ => {}
    }
    if c.no_sim_drift {
        config.drive.drift_common = 0.0;
        config.drive.drift_per_coil = 0.0;
    }
    config
}

/// The designed currents' error the sd count on the paper lab.
struct CurrentSd {
    /// The sd counted (A).
    sd: f64,
    /// The size of the lab's own DAC error (A).
    dac_sd: f64,
    /// `SC_CURRENT_SD=oracle`: each current's own error instead.
    oracle: bool,
    /// Per designed excitation, per coil: the DAC's error of the current (A).
    errors: Vec<Vec<f64>>,
}

/// The designed currents' error the sd count on the paper lab, from `SC_CURRENT_SD`.
fn current_sd(c: &Config, lab: &PaperLab, exc: &Excitations) -> CurrentSd {
    // SC_CURRENT_SD=0: none; a number: that sd, A; a factor `x0.5`: the DAC's error size times it;
    // `oracle`: each current's own error, a diagnostic. By default the size of the lab's own DAC
    // error at the OPM drive (sim::acceptance::dac_error_rms), the same for every designed current.
    let peak = lab.config.opm.drive_peak;
    let dac_sd = acceptance::dac_error_rms(lab, exc, peak).unwrap();
    let oracle = c.current_sd.as_deref().is_ok_and(|v| v == "oracle");
    let sd = match &c.current_sd {
        Ok(v) if v == "oracle" => dac_sd,
        Ok(v) => match v.strip_prefix('x') {
            Some(f) => dac_sd * f.parse::<f64>().expect("SC_CURRENT_SD=xFACTOR"),
            None => v
                .parse()
                .expect("SC_CURRENT_SD: a number, xFACTOR or oracle"),
        },
        Err(_) => dac_sd,
    };
    let errors = acceptance::dac_current_errors(lab, exc, peak).unwrap();
    CurrentSd {
        sd,
        dac_sd,
        oracle,
        errors,
    }
}

impl CurrentSd {
    /// Per excitation of `a` (assembled), per model coil: the sd the self-calibration counts.
    fn table(&self, exc: &Excitations, a: &[calibrate::Excitation]) -> Vec<Vec<f64>> {
        if !self.oracle {
            return selfcal::designed_current_sd(a, self.sd);
        }
        a.iter()
            .map(|e| match exc.names.iter().position(|n| *n == e.name) {
                Some(k) => self.errors[k].iter().map(|x| x.abs()).collect(),
                None => vec![0.0; e.currents.len()],
            })
            .collect()
    }
}

/// Prints the table's title and header (stdout).
fn print_header(c: &Config, sd: &CurrentSd) {
    println!(
        "designed currents' sd counted on the paper lab: {:.3e} A (the DAC's error: {:.3e} A)",
        sd.sd, sd.dac_sd
    );
    println!(
        "seed {}; RMS errors against the truth of the non-reference channels",
        c.seed
    );
    println!(
        "array, refs, lmax             | method       n |  position   angle     gain   | RMS z: pos angle gain | within 1/2 sd: pos angle gain"
    );
    println!(
        "  (honest: RMS z near 1; within 1/2 sd 68/95 % for position per axis and gain, 63/98 % for the angle)"
    );
}

/// What every array's run shares: the options, the lab, its mapped model and designed excitations.
struct Setup {
    c: Config,
    lab: PaperLab,
    mapped: Model,
    exc: Excitations,
    sd: CurrentSd,
}

/// One array: its name, true channels and responses.
struct Array {
    name: String,
    truth: Vec<TrueChannel>,
    resp: Responses,
}

/// The arrays: the paper lab's OPMs and the helmets, with their responses.
fn arrays(s: &Setup) -> Vec<Array> {
    let (c, lab, exc) = (&s.c, &s.lab, &s.exc);
    let mut paper = lab.opm_responses((!c.single).then_some(exc)).unwrap();
    if let Some(how) = &c.inject {
        inject(lab, exc, &mut paper, how, c.seed);
    }
    let mut v = vec![Array {
        name: "paper 48".to_string(),
        truth: lab.opm.clone(),
        resp: paper,
    }];
    for cells in [50, 100, 150] {
        let truth = helmet(lab, cells, c.seed + cells as u64);
        // The OPM's relative noise: 10.6 fT in a 0.5 nT drive (single coils, V/A at ~2 mA), and
        // in the designed excitations (V).
        let resp = lab::responses(
            &lab.coils,
            Some(exc),
            &truth,
            2.7e9 * 4e-13,
            2.7e9 * 2.1e-14 * 25.0,
            c.seed,
        );
        v.push(Array {
            name: format!("helmet {}", 2 * cells),
            truth,
            resp,
        });
    }
    v
}

/// Prints (stdout) array `arr`'s mapping and self-calibration rows per number of references.
fn run_array(s: &Setup, arr: &Array) {
    let info = if s.c.cad && arr.name.starts_with("paper") {
        s.lab.opm_cad.clone()
    } else {
        sensor_infos(&arr.truth)
    };
    let a = calibrate::assemble(&s.mapped, &arr.resp, Some(&s.exc), Some(&info)).unwrap();
    let res = calibrate::calibrate(
        &s.mapped,
        &a.excitations,
        &a.channels,
        &CalibrateParams::default(),
    );
    let ref_cells: &[usize] = match &s.c.refs {
        Some(r) if arr.truth.len() <= 48 => r,
        _ if arr.truth.len() <= 48 => &[2, 4, 8],
        _ => &[2, 8],
    };
    for &refs_cells in ref_cells {
        run_refs(s, arr, &a, &res, refs_cells);
    }
}

/// Array `arr`'s references: the channels `is_ref` picks, at their true (or effective) geometry.
fn references(s: &Setup, arr: &Array, is_ref: impl Fn(usize) -> bool) -> Vec<Option<Reference>> {
    // SC_REF_EFFECTIVE=1: the paper lab's references at the effective axis and gain of
    // their single-coil session (with the OPMs' cross-axis projection error,
    // PaperLab::opm_axis) rather than the true ones, a diagnostic of paper-realistic.
    let effective = s.c.ref_effective && arr.name.starts_with("paper");
    arr.truth
        .iter()
        .enumerate()
        .map(|(i, t)| {
            let (axis, gain) = if effective {
                let a = s.lab.opm_axis(i, s.lab.opm_session(i, 0));
                (a.normalize(), t.gain * a.norm())
            } else {
                (t.axis, t.gain)
            };
            is_ref(i).then_some(Reference {
                position: t.position,
                axis,
                gain,
            })
        })
        .collect()
}

/// Prints (stdout) array `arr`'s rows with `refs_cells` reference cells: mapping, then self-cal.
fn run_refs(
    s: &Setup,
    arr: &Array,
    a: &calibrate::Assembled,
    res: &[ChannelResult],
    refs_cells: usize,
) {
    let (name, truth) = (&arr.name, &arr.truth);
    // The simulator's sessions (sim::paper): the OPM B_x and B_y channels are recorded in
    // different sessions, each in a single-coil and a designed-excitation run whose coil
    // currents drift apart. The helmets' responses have no drift: one run.
    let drift = s.c.drift && name.starts_with("paper");
    let sessions: Vec<usize> = if drift {
        truth
            .iter()
            .map(|t| usize::from(t.name.ends_with("-by")))
            .collect()
    } else {
        vec![]
    };
    // Reference cells spread over the array (two channels per cell, in truth order).
    let cells = lab::spread_indices(truth.len() / 2, refs_cells);
    let is_ref = |i: usize| cells.contains(&(i / 2));
    let which: Vec<usize> = (0..truth.len()).filter(|&i| !is_ref(i)).collect();
    let mut refs = references(s, arr, is_ref);
    if s.c.off != 0.0 {
        // The first reference cell given off its true position (both its channels).
        for r in refs.iter_mut().flatten().take(2) {
            r.position += Vec3::new(1.0, 1.0, 0.0).normalize() * s.c.off * 1e-3;
        }
    }
    let started = std::time::Instant::now();
    let out = selfcal::self_calibrate(
        &s.mapped.coils,
        &a.excitations,
        &a.channels,
        &refs,
        if s.c.cad {
            SelfStart::Nominal
        } else {
            SelfStart::Prior(&s.mapped)
        },
        &SelfCalParams {
            mapping_information: s.c.information,
            fit_designed_currents: s.c.fit_currents,
            lmax: lmax_of(&s.c, truth.len()),
            sessions,
            separate_runs: drift,
            common_drift: s.c.common,
            max_iterations: s.c.max_iterations,
            tail_degrees: s.c.tail,
            current_sd: if name.starts_with("paper") {
                s.sd.table(&s.exc, &a.excitations)
            } else {
                Vec::new()
            },
            ..Default::default()
        },
    );
    let label = format!(
        "{name}, {:>2} refs, lmax {}",
        2 * refs_cells,
        lmax_of(&s.c, truth.len())
    );
    println!(
        "{label:<30}| {}",
        row("mapping", &score(res, truth, &which))
    );
    match out {
        Ok(out) => print_selfcal(s.c.checks, &out, truth, &which, started),
        Err(e) => println!("{:<30}| self-cal refused: {e}", ""),
    }
}

/// Prints (stdout) the self-calibration's row, its report and its references' check.
fn print_selfcal(
    checks: bool,
    out: &selfcal::SelfCalibration,
    truth: &[TrueChannel],
    which: &[usize],
    started: std::time::Instant,
) {
    println!(
        "{:<30}| {}   ({} iterations, {:.2} s, cond {:.1e}, coil nRMSE {:.2e}; residual: \
         currents {:.0} %, truncation {:.0} %, noise x {:.2})",
        "",
        row("self-cal", &score(&out.results, truth, which)),
        out.report.iterations,
        started.elapsed().as_secs_f64(),
        out.report.condition,
        out.report.coil_nrmse.iter().sum::<f64>() / out.report.coil_nrmse.len() as f64,
        out.report.current_error_share * 100.0,
        out.report.model_error_share * 100.0,
        out.report.noise_scale
    );
    let r = &out.report;
    let ok = which
        .iter()
        .filter(|&&i| out.results[i].status == Status::Ok)
        .count();
    // `ok` and more than 1 mm, 1° or 1 % off.
    let far = which
        .iter()
        .filter(|&&i| {
            let (r, t) = (&out.results[i], &truth[i]);
            r.status == Status::Ok
                && ((r.position - t.position).norm() > 1e-3
                    || r.axis().angle(&t.axis) > 1f64.to_radians()
                    || (r.gain() / t.gain - 1.0).abs() > 0.01)
        })
        .count();
    let statuses: std::collections::BTreeMap<&str, usize> =
        which.iter().fold(Default::default(), |mut m, &i| {
            *m.entry(out.results[i].status.as_str()).or_default() += 1;
            m
        });
    println!(
        "{:<30}|   informed {} coefficients (chi2 {:.0}, sd x {:.2}){}; {} currents fitted; statuses {statuses:?}; {far} ok beyond 1 mm/1 deg/1 %",
        "",
        r.informed,
        r.prior_chi2,
        r.prior_scale,
        r.prior_unused
            .as_ref()
            .map_or(String::new(), |w| format!(" ({w})")),
        r.fitted_currents
    );
    println!(
        "{:<30}|   references {}; {ok} of {} free channels ok",
        "",
        match (r.references_consistent, r.largest_reference_deviate()) {
            (Some(c), Some((worst, freed))) => format!(
                "{} (largest z {:.1} over {freed} freed)",
                if c { "agree" } else { "DISAGREE" },
                worst.outcome.as_ref().map_or(f64::NAN, |f| f.z)
            ),
            _ => "not judged".to_string(),
        },
        which.len()
    );
    if checks {
        for check in &r.reference_checks {
            println!("{:<30}|     {}", "", check.describe());
        }
    }
}

fn main() {
    let c = read_config();
    let lab = PaperLab::new(&lab_config(&c)).unwrap();
    let (mapped, _) = model::fit(
        &lab.mapping,
        &FitParams {
            lmax: 5,
            origin: None,
        },
    )
    .unwrap();
    let exc = design(&mapped, &lab);
    let sd = current_sd(&c, &lab, &exc);
    print_header(&c, &sd);
    let s = Setup {
        c,
        lab,
        mapped,
        exc,
        sd,
    };
    for arr in &arrays(&s) {
        let skip =
            s.c.only
                .as_ref()
                .is_some_and(|o| !o.split(',').any(|w| arr.name.contains(w)));
        if !skip {
            run_array(&s, arr);
        }
    }
}
