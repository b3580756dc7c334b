//! Joint against separate OPM calibration on the paper's simulated lab, one error source at a time:
//! mean and RMS distance of the calibrated OPM channel positions from the simulator's truth, for the
//! joint fit (the two channels of a cell share a position) and the separate one.
//! `cargo run --release -p coilcal --example joint_separate [SEEDS] [VARIANT...]`; a variant is
//! `realistic` or `realistic-X` (paper_realistic without source X) or `only-X` (an ideal lab with
//! source X at its paper_realistic size), X one of drift, dac, cape, centre, seat, axis, placement;
//! or `paper`. A suffix `+splitN` moves every B_y channel N mm from its B_x channel (channels that do
//! not share a position); `DAC_RANGE=A` overrides the DAC's full scale. Per seed it prints (stderr) the
//! shared-position check and the mean errors over all estimated channels and over the `ok` ones only
//! (the latter is how the demo once compared the fits, and why joint looked worse).

use coilcal::calibrate::{self, shared, CalibrateParams, ChannelResult, Status};
use coilcal::currents::{self, CurrentsParams};
use coilcal::model::{self, FitParams};
use coilcal_sim::paper::{PaperConfig, PaperLab};

const SOURCES: [&str; 7] = [
    "drift",
    "dac",
    "cape",
    "centre",
    "seat",
    "axis",
    "placement",
];

/// Sets source `name` of `c` to its size in `from`.
fn set(c: &mut PaperConfig, from: &PaperConfig, name: &str) {
    match name {
        "drift" => {
            c.drive.drift_common = from.drive.drift_common;
            c.drive.drift_per_coil = from.drive.drift_per_coil;
            c.drive.drift_since_mapping = from.drive.drift_since_mapping;
            c.drive.change_since_mapping = from.drive.change_since_mapping;
        }
        "dac" => {
            c.drive.dac_bits = from.drive.dac_bits;
            c.drive.dac_range = from.drive.dac_range;
        }
        "cape" => {
            c.opm.residual_field = from.opm.residual_field;
            c.opm.linewidth = from.opm.linewidth;
            c.opm.cross_axis_phase_deg = from.opm.cross_axis_phase_deg;
        }
        "centre" => {
            c.opm.centre_shift = from.opm.centre_shift;
            c.opm.centre_scatter = from.opm.centre_scatter;
        }
        "seat" => {
            c.opm.seat_position_error = from.opm.seat_position_error;
            c.opm.seat_angle_error_deg = from.opm.seat_angle_error_deg;
        }
        "axis" => c.opm.axis_error_deg = from.opm.axis_error_deg,
        "placement" => {
            c.fluxgate.placement_position_error = from.fluxgate.placement_position_error;
            c.fluxgate.placement_angle_error_deg = from.fluxgate.placement_angle_error_deg;
            c.fluxgate.element_position_error = from.fluxgate.element_position_error;
            c.fluxgate.orthogonality_deg = from.fluxgate.orthogonality_deg;
            c.fluxgate.gain_error = from.fluxgate.gain_error;
            c.coils.winding_error = from.coils.winding_error;
        }
        other => panic!("unknown source {other}; one of {SOURCES:?}"),
    }
}

/// A lab with no error source at all (noise kept).
fn ideal() -> PaperConfig {
    let mut c = PaperConfig::default();
    let zero = {
        let mut z = PaperConfig::default();
        z.drive.drift_common = 0.0;
        z.drive.drift_per_coil = 0.0;
        z.drive.dac_bits = 0;
        z.opm.residual_field = 0.0;
        z.opm.centre_shift = 0.0;
        z.opm.centre_scatter = 0.0;
        z.opm.seat_position_error = 0.0;
        z.opm.seat_angle_error_deg = 0.0;
        z.opm.axis_error_deg = 0.0;
        z.fluxgate.placement_position_error = 0.0;
        z.fluxgate.placement_angle_error_deg = 0.0;
        z.fluxgate.element_position_error = 0.0;
        z.fluxgate.orthogonality_deg = 0.0;
        z.fluxgate.gain_error = 0.0;
        z.coils.winding_error = 0.0;
        z
    };
    for s in SOURCES {
        set(&mut c, &zero, s);
    }
    c
}

fn variant(name: &str) -> PaperConfig {
    let real = PaperConfig::paper_realistic();
    if name == "realistic" {
        return real;
    }
    if name == "paper" {
        return PaperConfig::default();
    }
    if let Some(x) = name.strip_prefix("realistic-") {
        let mut c = real;
        set(&mut c, &ideal(), x);
        return c;
    }
    if let Some(x) = name.strip_prefix("only-") {
        let mut c = ideal();
        set(&mut c, &real, x);
        return c;
    }
    panic!("unknown variant {name}")
}

/// (mean, RMS) distance (m) of the channels with a finite estimate from the truth, and how many are
/// `ok` of how many have one.
fn errors(res: &[ChannelResult], lab: &PaperLab, ok_only: bool) -> (f64, f64, usize, usize) {
    let d: Vec<f64> = res
        .iter()
        .zip(&lab.opm)
        .filter(|(r, _)| r.position.iter().all(|x| x.is_finite()))
        .filter(|(r, _)| !ok_only || r.status == Status::Ok)
        .map(|(r, t)| (r.position - t.position).norm())
        .collect();
    let ok = res.iter().filter(|r| r.status == Status::Ok).count();
    let n = d.len() as f64;
    (
        d.iter().sum::<f64>() / n,
        (d.iter().map(|x| x * x).sum::<f64>() / n).sqrt(),
        ok,
        d.len(),
    )
}

fn main() {
    let mut args = std::env::args().skip(1);
    let seeds: u64 = args.next().and_then(|s| s.parse().ok()).unwrap_or(3);
    let mut variants: Vec<String> = args.collect();
    if variants.is_empty() {
        variants.push("realistic".into());
        variants.extend(SOURCES.iter().map(|s| format!("realistic-{s}")));
        variants.extend(SOURCES.iter().map(|s| format!("only-{s}")));
    }
    println!("OPM position error against the truth, mean / RMS (mm), {seeds} seeds; ok channels");
    println!("variant | joint | separate | joint/separate (mean)");
    for v in &variants {
        let (mut j, mut s) = ([0.0; 2], [0.0; 2]);
        let mut last_joint: Vec<ChannelResult> = Vec::new();
        let (mut jok, mut sok) = (0, 0);
        for seed in 0..seeds {
            let (name, split) = match v.split_once("+split") {
                Some((n, mm)) => (n, mm.parse::<f64>().unwrap() * 1e-3),
                None => (v.as_str(), 0.0),
            };
            let mut config = variant(name);
            config.seed = 2022 + seed;
            if let Some(r) = std::env::var("DAC_RANGE").ok().and_then(|r| r.parse().ok()) {
                config.drive.dac_range = r;
            }
            let mut lab = PaperLab::new(&config).unwrap();
            if split > 0.0 {
                // The B_y channel of every cell `split` metres from its B_x channel, along B_x's axis.
                for k in (1..lab.opm.len()).step_by(2) {
                    let shift = lab.opm[k - 1].axis * split;
                    lab.opm[k].position += shift;
                }
            }
            let (model, _) = model::fit(
                &lab.mapping,
                &FitParams {
                    lmax: 5,
                    origin: None,
                },
            )
            .unwrap();
            let exc = currents::design(
                &model,
                &lab.mapping.positions,
                &CurrentsParams {
                    components: currents::parse_components("l1,l2", model.lmax()).unwrap(),
                    peak: config.fluxgate.drive_peak,
                    max_current: None,
                },
            )
            .unwrap()
            .excitations(
                &model.coils,
                config.opm.drive_peak / config.fluxgate.drive_peak,
            );
            let resp = lab.opm_responses(Some(&exc)).unwrap();
            let a = calibrate::assemble(&model, &resp, Some(&exc), Some(&lab.opm_cad)).unwrap();
            for (joint, acc, ok) in [(true, &mut j, &mut jok), (false, &mut s, &mut sok)] {
                let res = calibrate::calibrate(
                    &model,
                    &a.excitations,
                    &a.channels,
                    &CalibrateParams {
                        joint,
                        ..Default::default()
                    },
                );
                if joint {
                    last_joint = res.clone();
                }
                if !joint {
                    let mut q: Vec<f64> = (0..res.len() / 2)
                        .map(|c| {
                            let ss = |r: &[ChannelResult]| {
                                r[2 * c].rel_residual.powi(2) + r[2 * c + 1].rel_residual.powi(2)
                            };
                            (ss(&last_joint) / ss(&res)).sqrt()
                        })
                        .collect();
                    q.sort_by(f64::total_cmp);
                    eprintln!(
                        "  {v} seed {seed}: residual joint/separate per cell: min {:.2} median {:.2} max {:.2}",
                        q[0],
                        q[q.len() / 2],
                        q[q.len() - 1]
                    );
                    let check =
                        shared::shared_position_check(&last_joint, &res, &Default::default());
                    let bad = check.iter().filter(|c| c.inconsistent).count();
                    let med = |mut x: Vec<f64>| {
                        x.sort_by(f64::total_cmp);
                        x[x.len() / 2]
                    };
                    eprintln!(
                        "  {v} seed {seed}: {bad} of {} cells inconsistent; median spread {:.3} mm, z {:.1}",
                        check.len(),
                        med(check.iter().map(|c| c.spread * 1e3).collect()),
                        med(check.iter().map(|c| c.z).collect())
                    );
                }
                let (mean, rms, n_ok, _) = errors(&res, &lab, false);
                let (mean_ok, _, _, _) = errors(&res, &lab, true);
                eprintln!(
                    "  {v} seed {seed} joint {joint}: all {:.3} mm, ok only {:.3} mm",
                    mean * 1e3,
                    mean_ok * 1e3
                );
                acc[0] += mean / seeds as f64;
                acc[1] += rms * rms / seeds as f64;
                *ok += n_ok;
            }
        }
        println!(
            "{v} | {:.3} / {:.3} ({jok}) | {:.3} / {:.3} ({sok}) | {:.2}",
            j[0] * 1e3,
            j[1].sqrt() * 1e3,
            s[0] * 1e3,
            s[1].sqrt() * 1e3,
            j[0] / s[0]
        );
    }
}
