//! The coil currents' session scales (`calibrate --coil-scales`) on the paper's simulated lab, with
//! and without placement refinement: fluxgate-validation and OPM RMS position errors (after rigid
//! alignment to the truth) at several sizes of the mapping's placement errors, as ratios to the plain
//! calibration (no refinement, no scales).
//! `LAB=paper|realistic|clean cargo run --release -p coilcal --example scales_acceptance [SEEDS]`;
//! `clean` is the paper lab without drift, DAC or probe errors (the placements the mapping's only
//! error; refinement = poses), the others refine poses and the fluxgate's own geometry. `PRIOR`
//! sets the scale prior (relative, default 0.01; 0 for none); `OFF`, a list of `drift`, `percoil`
//! (the per-coil part of the drift), `dac`, `probe`, `cross` (the OPMs' cross-axis projection:
//! no residual field), `centre` (no magnetic-centre shift or scatter), `seat` (no seating error),
//! `change` (no fixed change since the mapping), turns those error sources of the lab off (to find
//! which one limits a result); `SIZES`, a comma-separated list of placement errors (mm and deg;
//! default 0,0.5,1,2), runs only those; `RESIDUAL` sets the OPMs' residual field (nT RMS, the size
//! of the cross-axis error);
//! `DESIGNED=per-excitation|per-coil|held` the designed currents' scales (`ScaleParams::designed`);
//! `DAC=0` does not tell the estimate the lab's DAC step (`PaperLab::dac_current_sd`, as
//! `ScaleParams::current_sd`; told by default), `COIL_PRIOR` the per-coil part of the designed
//! currents' prior (relative; default `ScaleParams::coil_prior`'s).
//! `TILT=on|auto` (with `TILT_GAIN=1` its gain part, `CalibrateParams::tilt_gain`) reads the
//! designed excitations along a fitted tilt (`CalibrateParams::designed_tilt`) and
//! `FINAL=all|single-coils` fits every response or the single coils only (`CalibrateParams::final_fit`;
//! default `auto`, the per-sensor choice of `calibrate::choice`), in every variant;
//! the ratios are then to the plain calibration with the same options, and the default plain
//! calibration's error is printed beside it (its first column).
//! `LMAX` sets the models' degree (default 5), `SENSOR_POSITION` the refinement's prior on the
//! fluxgate elements' offsets (mm; default `SensorPrior`'s).
//! Also printed (stderr): channels not `ok` per variant, the channels read with a tilt, the
//! single-coil and designed scales
//! against the lab's true drift of their sessions (the DAC's share is not in that truth), and per
//! seed what refined + scales claims (RMS sd), how much its arrays are dilated and their error after
//! a similarity alignment (`DILATION=1`: the dilation of every variant).

use coilcal::calibrate::scales::{CoilScale, DesignedScales, ScaleParams};
use coilcal::calibrate::{CalibrateParams, DesignedTilt, FinalFit};
use coilcal::model::refine::{self, RefineParams, SensorPrior};
use coilcal::model::{self, FitParams, Model};
use coilcal_sim::acceptance::{
    self, lab_errors, lab_errors_with, lab_errors_with_scales, LabErrors,
};
use coilcal_sim::paper::{PaperConfig, PaperLab};

/// The variants compared, in the order of the accumulators' first index.
const VARIANTS: [&str; 4] = ["plain", "scales", "refined", "refined+scales"];

/// The run's options, read from the arguments and the environment (see the module doc).
struct Config {
    /// Seeds per placement error (the first argument).
    seeds: u64,
    /// `LAB`: `paper`, `realistic` or `clean`.
    which: String,
    /// `PRIOR`: the scale prior (relative; 0 for none).
    prior: f64,
    /// `TILT`, `FINAL`, `TILT_GAIN`: the calibration's options in every variant.
    cp: CalibrateParams,
    /// Whether `cp` is not the default (the default plain calibration is then run beside it).
    options: bool,
    /// `DAC`: whether the estimate is told the lab's DAC step.
    dac: bool,
    /// The scale estimate's parameters (`PRIOR`, `COIL_PRIOR`, `DESIGNED` and `cp`).
    params: ScaleParams,
    /// `SIZES`: the mapping's placement errors (mm and deg).
    sizes: Vec<f64>,
    /// `OFF`: the lab's error sources turned off.
    off: String,
    /// `RESIDUAL`: the OPMs' residual field (nT RMS).
    residual: Option<f64>,
    /// `LMAX`: the models' degree.
    lmax: usize,
    /// `SENSOR_POSITION`: the refinement's prior on the fluxgate elements' offsets (mm).
    sensor_position: Option<f64>,
    /// `DILATION`: print every variant's dilation.
    dilation: bool,
    /// `DEBUG`: print every estimated scale.
    debug: bool,
}

/// Reads the run's options from the arguments and the environment.
fn read_config() -> Config {
    let seeds: u64 = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(5);
    let which = std::env::var("LAB").unwrap_or_else(|_| "paper".into());
    let prior: f64 = std::env::var("PRIOR")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(0.01);
    let cp = CalibrateParams {
        designed_tilt: match std::env::var("TILT").as_deref() {
            Ok("on") => DesignedTilt::On,
            Ok("auto") => DesignedTilt::Auto,
            _ => DesignedTilt::Off,
        },
        final_fit: match std::env::var("FINAL").as_deref() {
            Ok("single-coils") => FinalFit::SingleCoils,
            Ok("all") => FinalFit::AllResponses,
            _ => FinalFit::Auto,
        },
        tilt_gain: std::env::var("TILT_GAIN").is_ok_and(|v| v == "1"),
        ..Default::default()
    };
    let options = cp.designed_tilt != DesignedTilt::Off
        || cp.final_fit != CalibrateParams::default().final_fit
        || cp.tilt_gain;
    // The estimate is told the lab's DAC (`ScaleParams::current_sd`) unless DAC=0; COIL_PRIOR sets
    // the per-coil part of the designed currents' prior (`ScaleParams::coil_prior`).
    let dac = std::env::var("DAC").map_or(true, |v| v != "0");
    let params = ScaleParams {
        calibrate: cp.clone(),
        prior: (prior > 0.0).then_some(prior),
        coil_prior: std::env::var("COIL_PRIOR")
            .ok()
            .and_then(|s| s.parse().ok()),
        designed: match std::env::var("DESIGNED").as_deref() {
            Ok("held") => DesignedScales::Held,
            Ok("per-coil") => DesignedScales::PerCoil,
            _ => DesignedScales::PerExcitation,
        },
        ..Default::default()
    };
    let sizes: Vec<f64> = std::env::var("SIZES")
        .ok()
        .map(|s| s.split(',').filter_map(|v| v.trim().parse().ok()).collect())
        .unwrap_or_else(|| vec![0.0, 0.5, 1.0, 2.0]);
    Config {
        seeds,
        which,
        prior,
        cp,
        options,
        dac,
        params,
        sizes,
        off: std::env::var("OFF").unwrap_or_default(),
        residual: std::env::var("RESIDUAL")
            .ok()
            .and_then(|s| s.parse::<f64>().ok()),
        lmax: std::env::var("LMAX")
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or(5),
        sensor_position: std::env::var("SENSOR_POSITION")
            .ok()
            .and_then(|s| s.parse::<f64>().ok()),
        dilation: std::env::var("DILATION").is_ok(),
        debug: std::env::var("DEBUG").is_ok(),
    }
}

/// The sums over one placement error's seeds that its row and diagnostics are made of.
#[derive(Default)]
struct Totals {
    /// [variant][fluxgate, OPM] sums of squares of the rigidly aligned errors.
    sums: [[f64; 2]; 4],
    /// The same after a similarity alignment (the frame's dilation taken out).
    similar: [[f64; 2]; 4],
    /// [fluxgate, OPM] sums of squares of the default plain calibration (when `options`).
    default_sums: [f64; 2],
    /// [variant][fluxgate, OPM] channels read with a tilt.
    tilted: [[usize; 2]; 4],
    /// [variant][fluxgate, OPM] channels not `ok`.
    not_ok: [[usize; 2]; 4],
    /// [variant] channels without a position.
    lost: [usize; 4],
    /// [single-coil, designed]: Σz², count, Σ error².
    scale_z: [(f64, usize, f64); 2],
}

impl Totals {
    /// Adds one seed's errors of variant `v`.
    fn add(&mut self, v: usize, e: &LabErrors) {
        self.sums[v][0] += e.fluxgate.aligned.powi(2);
        self.sums[v][1] += e.opm.aligned.powi(2);
        self.similar[v][0] += e.fluxgate.similar.powi(2);
        self.similar[v][1] += e.opm.similar.powi(2);
        self.not_ok[v][0] += e.fluxgate.not_ok.len();
        self.not_ok[v][1] += e.opm.not_ok.len();
        self.tilted[v][0] += e.fluxgate.tilted;
        self.tilted[v][1] += e.opm.tilted;
        // Channels without a position (neither ok nor poor-fit with one).
        self.lost[v] += 18 - e.fluxgate.channels + 48 - e.opm.channels;
    }

    /// Adds the estimated scales against the lab's drift of their session (with the plain model).
    fn add_scales(&mut self, lab: &PaperLab, fs: &[CoilScale], os: &[CoilScale]) {
        for scales in [fs, os] {
            for sc in scales {
                let session: u64 = sc.session.trim_start_matches("session").parse().unwrap();
                let Some(c) = lab.coils.names.iter().position(|n| *n == sc.coil) else {
                    continue;
                };
                // The gauge: the session's single-coil scales have geometric mean 1;
                // designed excitations are recorded in the next session. (The DAC's
                // errors are not in this truth.)
                let single = lab.session_drift(session);
                let g = (single.iter().map(|d| d.ln()).sum::<f64>() / single.len() as f64).exp();
                let truth = if sc.designed {
                    lab.session_drift(session + 1)[c] / g
                } else {
                    single[c] / g
                };
                let z = &mut self.scale_z[usize::from(sc.designed)];
                z.0 += ((sc.scale - truth) / sc.sd).powi(2);
                z.2 += (sc.scale - truth).powi(2);
                z.1 += 1;
            }
        }
    }
}

/// Prints the table's title and header (stdout).
fn print_header(c: &Config) {
    println!(
        "lab `{}`, {} seeds, scale prior {}, tilt {:?} (gain part {}), final fit {:?}: RMS position errors (mm, \
         rigidly aligned) of the plain calibration (default options, then these), and ratios to the latter \
         (fluxgate / OPM), of: {}",
        c.which,
        c.seeds,
        c.prior,
        c.cp.designed_tilt,
        c.cp.tilt_gain,
        c.cp.final_fit,
        VARIANTS[1..].join(", ")
    );
    println!(
        "| placement error | default plain (mm) | plain (mm) | scales | refined | refined + scales |"
    );
    println!("|---|---|---|---|---|---|");
}

/// The lab of one seed at placement error `size`, with the error sources `OFF` names turned off.
fn lab_config(c: &Config, size: f64, seed: u64) -> PaperConfig {
    let mut config = if c.which == "realistic" {
        PaperConfig::paper_realistic()
    } else {
        PaperConfig::default()
    };
    config.seed = 2022 + seed;
    config.fluxgate.placement_position_error = size * 1e-3;
    config.fluxgate.placement_angle_error_deg = size;
    let knobs = &c.off;
    if knobs.contains("drift") {
        acceptance::without_drift(&mut config);
    }
    if knobs.contains("percoil") {
        config.drive.drift_per_coil = 0.0;
    }
    if knobs.contains("dac") {
        acceptance::without_dac(&mut config);
    }
    if knobs.contains("probe") {
        acceptance::with_exact_probe(&mut config);
    }
    if let Some(nt) = c.residual {
        config.opm.residual_field = nt * 1e-9;
    }
    if knobs.contains("cross") {
        config.opm.residual_field = 0.0;
    }
    if knobs.contains("centre") {
        config.opm.centre_shift = 0.0;
        config.opm.centre_scatter = 0.0;
    }
    if knobs.contains("seat") {
        config.opm.seat_position_error = 0.0;
        config.opm.seat_angle_error_deg = 0.0;
    }
    if knobs.contains("change") {
        config.drive.change_since_mapping = 0.0;
    }
    if c.which == "clean" {
        acceptance::clean(&mut config);
    }
    config
}

/// The plain and the refined model of the lab's mapping.
fn fit_models(c: &Config, lab: &PaperLab) -> (Model, Model) {
    let clean = c.which == "clean";
    let (plain, _) = model::fit(
        &lab.mapping,
        &FitParams {
            lmax: c.lmax,
            origin: None,
        },
    )
    .unwrap();
    let refine_params = RefineParams {
        lmax: c.lmax,
        folds: 0,
        sensor: (!clean).then(|| SensorPrior {
            position: c
                .sensor_position
                .map_or(SensorPrior::default().position, |mm| mm * 1e-3),
            ..SensorPrior::default()
        }),
        ..Default::default()
    };
    let (refined, _, _, _) = refine::refine(&lab.mapping, &refine_params).unwrap();
    (plain, refined)
}

/// Runs every variant on one seed's lab at placement error `size`, adding to `t` (and stderr).
fn run_seed(c: &Config, size: f64, seed: u64, t: &mut Totals) {
    let config = lab_config(c, size, seed);
    let lab = PaperLab::new(&config).unwrap();
    let (plain, refined) = fit_models(c, &lab);
    if c.options {
        let d = lab_errors(&lab, &plain).unwrap();
        t.default_sums[0] += d.fluxgate.aligned.powi(2);
        t.default_sums[1] += d.opm.aligned.powi(2);
    }
    let mut this_seed = Vec::new();
    for (m, base) in [(&plain, 0), (&refined, 2)] {
        let e = lab_errors_with(&lab, m, &c.cp).unwrap();
        let (s, fs, os) = lab_errors_with_scales(&lab, m, &c.params, c.dac).unwrap();
        if c.dilation {
            print_dilation(size, config.seed, base, &e, &s);
        }
        this_seed.push((e.fluxgate.aligned, e.opm.aligned));
        this_seed.push((s.fluxgate.aligned, s.opm.aligned));
        if base == 2 {
            print_seed_summary(size, config.seed, &s, &this_seed);
        }
        t.add(base, &e);
        t.add(base + 1, &s);
        if base == 0 {
            t.add_scales(&lab, &fs, &os);
            print_scales(c, size, config.seed, &fs, &os);
        }
    }
}

/// Prints (stderr, `DILATION`) the dilation of model `base`'s calibration without and with scales.
fn print_dilation(size: f64, seed: u64, base: usize, e: &LabErrors, s: &LabErrors) {
    eprintln!(
        "  {size} mm/deg seed {seed} model {base}: dilated {:+.3} / {:+.3} % (scales {:+.3} / {:+.3} %)",
        e.fluxgate.dilation * 100.0,
        e.opm.dilation * 100.0,
        s.fluxgate.dilation * 100.0,
        s.opm.dilation * 100.0
    );
}

/// Prints (stderr) what refined + scales claims on one seed, and the seed's errors and ratios.
fn print_seed_summary(size: f64, seed: u64, s: &LabErrors, this_seed: &[(f64, f64)]) {
    eprintln!(
        "  {size} mm/deg seed {seed}: refined + scales claims sd {:.4} / {:.4} mm (RMS, 3-D); \
         dilated {:+.3} / {:+.3} %, {:.4} / {:.4} mm after a similarity alignment",
        s.fluxgate.sd * 1e3,
        s.opm.sd * 1e3,
        s.fluxgate.dilation * 100.0,
        s.opm.dilation * 100.0,
        s.fluxgate.similar * 1e3,
        s.opm.similar * 1e3
    );
    let (f0, o0) = this_seed[0];
    eprintln!(
        "  {size} mm/deg seed {seed}: plain {:.4} / {:.4} mm, ratios {}",
        f0 * 1e3,
        o0 * 1e3,
        this_seed[1..]
            .iter()
            .map(|(f, o)| format!("{:.3} / {:.3}", f / f0, o / o0))
            .collect::<Vec<_>>()
            .join(", ")
    );
}

/// Prints (stderr) the plain model's estimated scales: every one with `DEBUG`, then their count.
fn print_scales(c: &Config, size: f64, seed: u64, fs: &[CoilScale], os: &[CoilScale]) {
    if c.debug {
        for sc in fs.iter().chain(os.iter()) {
            eprintln!(
                "    {} {} {:.5} ± {:.5}",
                sc.session, sc.coil, sc.scale, sc.sd
            );
        }
    }
    eprintln!(
        "  {size} mm/deg seed {seed}: fluxgate scales {}, OPM scales {} (first: {} {:.4} ± {:.4})",
        fs.len(),
        os.len(),
        os.first().map_or("", |s| s.coil.as_str()),
        os.first().map_or(f64::NAN, |s| s.scale),
        os.first().map_or(f64::NAN, |s| s.sd)
    );
}

/// Prints (stdout) the table's row of placement error `size`.
fn print_row(c: &Config, size: f64, t: &Totals) {
    let seeds = c.seeds;
    let r = |v: usize, i: usize| (t.sums[v][i] / seeds as f64).sqrt() * 1e3;
    let cells: Vec<String> = (1..4)
        .map(|v| format!("{:.2} / {:.2}", r(v, 0) / r(0, 0), r(v, 1) / r(0, 1)))
        .collect();
    let d = |i: usize| {
        if c.options {
            (t.default_sums[i] / seeds as f64).sqrt() * 1e3
        } else {
            r(0, i)
        }
    };
    println!(
        "| {size} mm/deg | {:.3} / {:.3} | {:.3} / {:.3} | {} |",
        d(0),
        d(1),
        r(0, 0),
        r(0, 1),
        cells.join(" | ")
    );
}

/// Prints (stderr) placement error `size`'s tilted, similarity-aligned, not-ok and scale summaries.
fn print_diagnostics(c: &Config, t: &Totals) {
    let seeds = c.seeds;
    eprintln!(
        "  channels read with a tilt (fluxgate of {} / OPM of {}): {}",
        18 * seeds,
        48 * seeds,
        (0..4)
            .map(|v| format!("{} {}/{}", VARIANTS[v], t.tilted[v][0], t.tilted[v][1]))
            .collect::<Vec<_>>()
            .join(", ")
    );
    let q = |v: usize, i: usize| (t.similar[v][i] / seeds as f64).sqrt() * 1e3;
    eprintln!(
        "  after a similarity alignment instead: plain {:.3} / {:.3} mm, ratios {}",
        q(0, 0),
        q(0, 1),
        (1..4)
            .map(|v| format!(
                "{} {:.2} / {:.2}",
                VARIANTS[v],
                q(v, 0) / q(0, 0),
                q(v, 1) / q(0, 1)
            ))
            .collect::<Vec<_>>()
            .join(", ")
    );
    let z = &t.scale_z;
    eprintln!(
        "  not-ok channels (fluxgate / OPM, summed over seeds): {}; scales against the true drift (plain model), \
         single-coil / designed: RMS z {:.2} / {:.2}, RMS error {:.3} / {:.3} % over {} / {}",
        (0..4)
            .map(|v| format!(
                "{} {}/{} (no position: {})",
                VARIANTS[v], t.not_ok[v][0], t.not_ok[v][1], t.lost[v]
            ))
            .collect::<Vec<_>>()
            .join(", "),
        (z[0].0 / z[0].1.max(1) as f64).sqrt(),
        (z[1].0 / z[1].1.max(1) as f64).sqrt(),
        100.0 * (z[0].2 / z[0].1.max(1) as f64).sqrt(),
        100.0 * (z[1].2 / z[1].1.max(1) as f64).sqrt(),
        z[0].1,
        z[1].1
    );
}

fn main() {
    let c = read_config();
    print_header(&c);
    for &size in &c.sizes {
        let mut t = Totals::default();
        for seed in 0..c.seeds {
            run_seed(&c, size, seed, &mut t);
        }
        print_row(&c, size, &t);
        print_diagnostics(&c, &t);
    }
}
