//! Where the paper lab's OPM residual comes from: per OPM sensor, its distance from the models'
//! origin against their reference radius, and, over the single coils, the models' actual error at
//! the true channels (the simulator's fields against the models') against the error the models
//! state (C_cc a·Γ(r) a), with the DAC's and the sessions' current errors beside it.
//! `CAL=default,no-dac,...`: instead, the OPMs' calibrations (every response's fit, noise known or
//! not, with and without the coil currents' session scales), on the default lab and with one error
//! source switched off.
//! `cargo run --release -p coilcal --example paper_residual [SEED] [SENSOR]`

use coilcal::model::{self, FitParams, Model};
use coilcal::Vec3;
use coilcal_sim::paper::{PaperConfig, PaperLab};

fn main() {
    let seed: u64 = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(4);
    let focus = std::env::args().nth(2).unwrap_or_else(|| "S4".into());
    let lab = PaperLab::new(&PaperConfig {
        seed,
        ..Default::default()
    })
    .unwrap();
    let params = FitParams {
        lmax: 5,
        origin: None,
    };
    if std::env::var("CAL").is_ok() {
        let only = std::env::var("CAL").unwrap_or_default();
        for (name, cfg) in variants(seed)
            .into_iter()
            .filter(|v| only.is_empty() || only.split(',').any(|o| o == v.0))
        {
            let lab = PaperLab::new(&cfg).unwrap();
            let (m, _) = model::fit(&lab.mapping, &params).unwrap();
            let m = &m;
            for (known, scaled) in [(true, false), (false, false), (true, true), (false, true)] {
                let res = if scaled {
                    calibrate_opms_scaled(&lab, m, known)
                } else {
                    calibrate_opms(&lab, m, known)
                };
                let rms = (res
                    .iter()
                    .filter(|r| r.2 == "ok")
                    .map(|r| r.3 * r.3)
                    .sum::<f64>()
                    / res.iter().filter(|r| r.2 == "ok").count().max(1) as f64)
                    .sqrt();
                let bad = res.iter().filter(|r| r.2 != "ok").count();
                let focus_rows: Vec<String> = res
                    .iter()
                    .filter(|r| r.0.starts_with(&focus))
                    .map(|r| format!("{}:{:.1}/{}/{:.2}", &r.0[2..], r.1, &r.2[..2], r.3))
                    .collect();
                println!(
                        "{name:10} known={known:5} scales={scaled:5} not-ok {bad:2} err/sd {rms:.2} | {}",
                        focus_rows.join(" ")
                    );
            }
        }
        return;
    }
    let (plain, _) = model::fit(&lab.mapping, &params).unwrap();
    println!(
        "seed {seed}: origin {:.4?} R {:.4} m; point share {:.3}",
        plain.origin.as_slice(),
        plain.reference_radius,
        plain.error.as_ref().unwrap().point_share
    );
    let dac = dac_errors(&lab);
    println!(
        "DAC relative current error per coil (OPM drive): {:.4?}",
        dac
    );
    for s in [3u64, 4, 5, 6] {
        let d: Vec<f64> = lab.session_drift(s).iter().map(|x| x - 1.0).collect();
        println!(
            "session {s} drift: mean {:.4}, spread {:.4}",
            d.iter().sum::<f64>() / d.len() as f64,
            spread(&d)
        );
    }
    println!("sensor |r-o|/R  | actual/stated | RMS actual rel");
    let mut sensors: Vec<String> = lab.opm.iter().map(|c| c.sensor.clone()).collect();
    sensors.dedup();
    for s in &sensors {
        let chans: Vec<usize> = (0..lab.opm.len())
            .filter(|&k| &lab.opm[k].sensor == s)
            .collect();
        let radius = chans
            .iter()
            .map(|&k| (lab.opm[k].position - plain.origin).norm())
            .fold(0.0, f64::max)
            / plain.reference_radius;
        let (a1, s1, rel) = errors(&lab, &plain, &chans);
        println!(
            "{s:6} {radius:.3} | {:.2} | {:.4}",
            (a1 / s1).sqrt(),
            rel.sqrt()
        );
    }
    for k in (0..lab.opm.len()).filter(|&k| lab.opm[k].sensor.starts_with(&focus)) {
        let ch = &lab.opm[k];
        println!("{} per coil: truth, model error, stated sd, DAC", ch.name);
        for (c, d) in dac.iter().enumerate() {
            let t = ch.axis.dot(&lab.coils.field(c, &ch.position));
            let e = t - ch.axis.dot(&model_field(&plain, c, &ch.position));
            let sd = |m: &Model| stated(m, c, &ch.position, &ch.axis).sqrt();
            println!(
                "  {} {:+.3e} {:+.3e} {:.3e} {:+.4}",
                lab.coils.names[c],
                t,
                e,
                sd(&plain),
                d
            );
        }
    }
}

fn spread(d: &[f64]) -> f64 {
    let m = d.iter().sum::<f64>() / d.len() as f64;
    (d.iter().map(|x| (x - m).powi(2)).sum::<f64>() / d.len() as f64).sqrt()
}

/// Per coil, the relative error of the realised OPM single-coil current.
fn dac_errors(lab: &PaperLab) -> Vec<f64> {
    (0..lab.coils.names.len())
        .map(|c| {
            let max = lab
                .mapping
                .positions
                .iter()
                .map(|p| lab.coils.field(c, p).norm())
                .fold(0.0, f64::max);
            let a = lab.config.opm.drive_peak / max;
            lab.dac(a).unwrap() / a - 1.0
        })
        .collect()
}

fn model_field(m: &Model, c: usize, r: &Vec3) -> Vec3 {
    m.field(m.coefficients.column(c).as_slice(), r)
}

/// C_cc aᵀ Γ(r) a: the variance the model states for coil c's field along `a` at `r`.
fn stated(m: &Model, c: usize, r: &Vec3, a: &Vec3) -> f64 {
    let err = m.error.as_ref().unwrap();
    let mut w = vec![Vec3::zeros(); m.basis().len()];
    m.basis().fields(&(r - m.origin), &mut w);
    err.covariance[(c, c)] * a.dot(&(err.spatial_factor(&w) * a))
}

/// Over `chans` and every coil: Σ actual², Σ stated, and Σ actual² / Σ truth².
fn errors(lab: &PaperLab, m: &Model, chans: &[usize]) -> (f64, f64, f64) {
    let (mut a2, mut s2, mut t2) = (0.0, 0.0, 0.0);
    for &k in chans {
        let ch = &lab.opm[k];
        for c in 0..lab.coils.names.len() {
            let t = ch.axis.dot(&lab.coils.field(c, &ch.position));
            let e = t - ch.axis.dot(&model_field(m, c, &ch.position));
            a2 += e * e;
            t2 += t * t;
            s2 += stated(m, c, &ch.position, &ch.axis);
        }
    }
    (a2, s2, a2 / t2)
}

/// Eq. 7 designs of the homogeneous and gradient fields at 12.5 nT, as tests/uncertainty.rs.
pub fn design(m: &Model, lab: &PaperLab) -> coilcal::types::Excitations {
    use coilcal::currents::{self, CurrentsParams};
    let report = currents::design(
        m,
        &lab.mapping.positions,
        &CurrentsParams {
            components: currents::parse_components("l1,l2", m.lmax()).unwrap(),
            peak: 12.5e-9,
            max_current: None,
        },
    )
    .unwrap();
    report.excitations(&m.coils, 1.0)
}

/// Every response's fit of the OPMs against `m` (noise known or not): per channel (name, misfit,
/// status, position error / sd).
pub fn calibrate_opms(lab: &PaperLab, m: &Model, known: bool) -> Vec<(String, f64, String, f64)> {
    use coilcal::calibrate::{self, CalibrateParams};
    let exc = design(m, lab);
    let mut r = lab.opm_responses(Some(&exc)).unwrap();
    if !known {
        r.sd = None;
    }
    let a = calibrate::assemble(m, &r, Some(&exc), Some(&lab.opm_cad)).unwrap();
    let out = calibrate::calibrate(
        m,
        &a.excitations,
        &a.channels,
        &CalibrateParams {
            final_fit: calibrate::FinalFit::AllResponses,
            ..Default::default()
        },
    );
    out.iter()
        .zip(&lab.opm)
        .map(|(c, t)| {
            let e = (c.position - t.position).norm() / 3f64.sqrt();
            (
                c.channel.clone(),
                c.misfit,
                c.status.as_str().to_string(),
                e / c.sd_pos,
            )
        })
        .collect()
}

/// The default lab of `seed` and the same with one error source switched off at a time.
fn variants(seed: u64) -> Vec<(&'static str, PaperConfig)> {
    let base = PaperConfig {
        seed,
        ..Default::default()
    };
    let mut no_dac = base.clone();
    no_dac.drive.dac_bits = 0;
    let mut no_drift = base.clone();
    no_drift.drive.drift_common = 0.0;
    no_drift.drive.drift_per_coil = 0.0;
    let mut neither = no_dac.clone();
    neither.drive = no_drift.drive.clone();
    neither.drive.dac_bits = 0;
    let mut no_axis = base.clone();
    no_axis.opm.axis_error_deg = 0.0;
    vec![
        ("default", base),
        ("no-dac", no_dac),
        ("no-drift", no_drift),
        ("neither", neither),
        ("no-axis", no_axis),
    ]
}

/// As [`calibrate_opms`], with the coil currents' session scales estimated over the array
/// (`calibrate::scales`, the DAC's known step as the currents' sd).
pub fn calibrate_opms_scaled(
    lab: &PaperLab,
    m: &Model,
    known: bool,
) -> Vec<(String, f64, String, f64)> {
    use coilcal::calibrate::scales::{calibrate_with_scales, ScaleParams};
    use coilcal::calibrate::{self, CalibrateParams};
    let exc = design(m, lab);
    let mut r = lab.opm_responses(Some(&exc)).unwrap();
    if !known {
        r.sd = None;
    }
    let a = calibrate::assemble(m, &r, Some(&exc), Some(&lab.opm_cad)).unwrap();
    let dac = lab.dac_current_sd(&exc, lab.config.opm.drive_peak).unwrap();
    let current_sd = a
        .excitations
        .iter()
        .map(|e| {
            dac.iter()
                .find(|(n, _)| *n == e.name)
                .map_or(f64::NAN, |x| x.1)
        })
        .collect();
    let out = calibrate_with_scales(
        m,
        &a.excitations,
        &a.channels,
        &lab.opm_sessions(),
        &ScaleParams {
            current_sd,
            calibrate: CalibrateParams {
                final_fit: calibrate::FinalFit::AllResponses,
                ..Default::default()
            },
            ..Default::default()
        },
    )
    .unwrap();
    out.results
        .iter()
        .zip(&lab.opm)
        .map(|(c, t)| {
            let e = (c.position - t.position).norm() / 3f64.sqrt();
            (
                c.channel.clone(),
                c.misfit,
                c.status.as_str().to_string(),
                e / c.sd_pos,
            )
        })
        .collect()
}
