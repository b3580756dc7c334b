//! Placement refinement on the paper's simulated lab: fluxgate-validation and OPM RMS position errors
//! with and without `fit-model --refine-placements`, at several sizes of the mapping's placement
//! errors. `MODE=… cargo run --release -p coilcal --example refine_acceptance [SEEDS]`, MODE a list of
//! `realistic` (start from `PaperConfig::paper_realistic`), `nodrift`, `nodac`, `noprobe` (an exact
//! fluxgate): with all three of the latter the placements are the mapping's only error.

use coilcal::calibrate::{self, CalibrateParams, ChannelResult, Status};
use coilcal::currents::{self, CurrentsParams};
use coilcal::io::{ChannelInfo, Excitations, Responses};
use coilcal::model::refine::{self, RefineParams};
use coilcal::model::{self, FitParams, Model};
use coilcal::sim::lab::{sensor_infos, TrueChannel};
use coilcal::sim::paper::{PaperConfig, PaperLab};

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

/// RMS position error of the `ok` and `poor-fit` channels against the truth: as estimated, and after a rigid
/// (Umeyama) alignment to the truth (relative geometry, the paper's fluxgate measure).
fn rms_position(
    model: &Model,
    resp: &Responses,
    exc: &Excitations,
    info: &[ChannelInfo],
    truth: &[TrueChannel],
) -> (f64, f64) {
    let a = calibrate::assemble(model, resp, Some(exc), Some(info)).unwrap();
    let res: Vec<ChannelResult> = calibrate::calibrate(
        model,
        &a.excitations,
        &a.channels,
        &CalibrateParams::default(),
    );
    let (mut est, mut tru) = (Vec::new(), Vec::new());
    // Every channel with an estimate (a `poor-fit` too: on paper-realistic the DAC's coarse OPM
    // currents leave many of them so, and their error is what is measured here).
    for (r, t) in res.iter().zip(truth) {
        if r.status == Status::Ok
            || (r.status == Status::PoorFit && r.position.iter().all(|x| x.is_finite()))
        {
            est.push(r.position);
            tru.push(t.position);
        }
    }
    let rms = |e: &[coilcal::Vec3]| {
        (e.iter()
            .zip(&tru)
            .map(|(p, q)| (p - q).norm_squared())
            .sum::<f64>()
            / e.len() as f64)
            .sqrt()
    };
    let fit = coilcal::align::umeyama(&est, &tru, false).unwrap();
    let aligned: Vec<coilcal::Vec3> = est.iter().map(|p| fit.apply(p)).collect();
    (rms(&est), rms(&aligned))
}

/// (fluxgate, OPM) × (as estimated, rigidly aligned) RMS position errors (m).
fn errors(lab: &PaperLab, model: &Model) -> [f64; 4] {
    let exc = design(model, lab);
    let fg = lab.fluxgate_responses(Some(&exc)).unwrap();
    let opm = lab.opm_responses(Some(&exc)).unwrap();
    let f = rms_position(
        model,
        &fg,
        &exc,
        &sensor_infos(&lab.fluxgate),
        &lab.fluxgate,
    );
    let o = rms_position(model, &opm, &exc, &lab.opm_cad, &lab.opm);
    [f.0, o.0, f.1, o.1]
}

fn main() {
    let seeds: u64 = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(3);
    let mode = std::env::var("MODE").unwrap_or_default();
    println!(
        "RMS position errors (mm) over {seeds} seeds, plain -> refined (ratio); mode `{mode}`"
    );
    println!("placement error | fluxgate | OPM | fluxgate, rigidly aligned | OPM, rigidly aligned");
    for size in [0.0, 0.5, 1.0, 2.0] {
        let mut sums = [[0.0; 4]; 2];
        for seed in 0..seeds {
            let mut config = if mode.contains("realistic") {
                PaperConfig::paper_realistic()
            } else {
                PaperConfig::default()
            };
            config.seed = 2022 + seed;
            config.fluxgate.placement_position_error = size * 1e-3;
            config.fluxgate.placement_angle_error_deg = size;
            if mode.contains("nodrift") {
                config.drive.drift_common = 0.0;
                config.drive.drift_per_coil = 0.0;
            }
            if mode.contains("nodac") {
                config.drive.dac_bits = 0;
            }
            if mode.contains("noprobe") {
                config.fluxgate.element_position_error = 0.0;
                config.fluxgate.orthogonality_deg = 0.0;
                config.fluxgate.gain_error = 0.0;
            }
            let lab = PaperLab::new(&config).unwrap();
            let (plain, _) = model::fit(
                &lab.mapping,
                &FitParams {
                    lmax: 5,
                    origin: None,
                },
            )
            .unwrap();
            let (refined, _, _, report) =
                refine::refine(&lab.mapping, &RefineParams::default()).unwrap();
            for (k, m) in [&plain, &refined].into_iter().enumerate() {
                for (s, e) in sums[k].iter_mut().zip(errors(&lab, m)) {
                    *s += e * e;
                }
            }
            eprintln!(
                "  {size} mm/deg, seed {}: corrections {:.2} mm / {:.2} deg RMS, CV nRMSE {:.3} -> {:.3} %, {} iterations",
                config.seed,
                report.rms_translation * 1e3,
                report.rms_rotation.to_degrees(),
                report.cv_nrmse_before.unwrap_or(f64::NAN) * 100.0,
                report.cv_nrmse_after.unwrap_or(f64::NAN) * 100.0,
                report.iterations
            );
        }
        let r = |k: usize, i: usize| (sums[k][i] / seeds as f64).sqrt() * 1e3;
        let cells: Vec<String> = (0..4)
            .map(|i| {
                format!(
                    "{:.3} -> {:.3} ({:.2})",
                    r(0, i),
                    r(1, i),
                    r(1, i) / r(0, i)
                )
            })
            .collect();
        println!("{size} mm/deg | {}", cells.join(" | "));
    }
}
