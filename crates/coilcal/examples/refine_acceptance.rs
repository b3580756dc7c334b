//! Placement refinement on the paper's simulated lab: fluxgate-validation and OPM RMS position errors
//! (after rigid alignment to the truth) without refinement, with `fit-model --refine-placements`, and
//! with `--refine-sensor` as well, at several sizes of the mapping's placement errors.
//! `MODE=… cargo run --release -p coilcal --example refine_acceptance [SEEDS]`, MODE a list of
//! `realistic` (start from `PaperConfig::paper_realistic`), `nodrift`, `nodac`, `noprobe` (an exact
//! fluxgate): with all three of the latter the placements are the mapping's only error.

use coilcal::model::refine::{self, RefineParams, SensorPrior};
use coilcal::model::{self, FitParams};
use coilcal_sim::acceptance::{self, lab_errors, reading_errors};
use coilcal_sim::paper::{PaperConfig, PaperLab};

fn main() {
    let seeds: u64 = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(3);
    let mode = std::env::var("MODE").unwrap_or_default();
    println!(
        "RMS position errors (mm, rigidly aligned) over {seeds} seeds: plain -> poses refined (ratio) -> \
         poses and sensor refined (ratio); mode `{mode}`"
    );
    println!("placement error | fluxgate | OPM | mapping readings (mm)");
    for size in [0.0, 0.5, 1.0, 2.0] {
        // [variant][fluxgate, OPM, readings] sums of squares.
        let mut sums = [[0.0; 3]; 3];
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
                acceptance::without_drift(&mut config);
                config.drive.change_since_mapping = 0.0;
            }
            if mode.contains("nodac") {
                acceptance::without_dac(&mut config);
            }
            if mode.contains("noprobe") {
                acceptance::with_exact_probe(&mut config);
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
            let poses = RefineParams {
                folds: 0,
                ..Default::default()
            };
            let sensor = RefineParams {
                sensor: Some(SensorPrior::default()),
                ..poses.clone()
            };
            eprintln!(
                "  {size} mm/deg, seed {}: the true placements dilated {:+.3} % against the nominal jig",
                config.seed,
                acceptance::placement_dilation(&lab.mapping, &lab.mapping_truth).unwrap() * 100.0
            );
            let mut models = vec![(plain, lab.mapping.clone())];
            for p in [&poses, &sensor] {
                let (m, _, corrected, report) = refine::refine(&lab.mapping, p).unwrap();
                eprintln!(
                    "  {size} mm/deg, seed {}, sensor {}: the frame's scale sd {:.3} % (RefineReport::scale_sd, \
                     for the priors' sizes)",
                    config.seed,
                    p.sensor.is_some(),
                    report.scale_sd * 100.0,
                );
                eprintln!(
                    "  {size} mm/deg, seed {}, sensor {}: corrections {:.2} mm / {:.2} deg RMS, {} iterations, \
                     prior-dominated {} poses / {} sensor{}",
                    config.seed,
                    p.sensor.is_some(),
                    report.rms_translation * 1e3,
                    report.rms_rotation.to_degrees(),
                    report.iterations,
                    report.prior_dominated,
                    report.sensor.as_ref().map_or(0, |s| s.prior_dominated),
                    report.sensor.as_ref().map_or(String::new(), |s| {
                        let e: Vec<String> = s
                            .elements
                            .iter()
                            .map(|e| {
                                format!(
                                    "{:.2} mm {:.2} deg {:+.2} %",
                                    e.offset.norm() * 1e3,
                                    e.axis.dot(&e.nominal_axis).min(1.0).acos().to_degrees(),
                                    e.gain * 100.0
                                )
                            })
                            .collect();
                        format!("; elements {}", e.join(", "))
                    })
                );
                models.push((m, corrected));
            }
            for (k, (m, corrected)) in models.iter().enumerate() {
                let e = lab_errors(&lab, m).unwrap();
                let (readings, angle) = reading_errors(corrected, &lab.mapping_truth).unwrap();
                let tru: Vec<_> = lab.mapping_truth.iter().map(|t| t.position).collect();
                let rigid = coilcal::align::umeyama(&corrected.positions, &tru, false).unwrap();
                let similar = coilcal::align::umeyama(&corrected.positions, &tru, true).unwrap();
                eprintln!(
                    "  {size} mm/deg, seed {}, model {k}: readings {:.3} mm / {:.3} deg RMS from the truth \
                     after a similarity (scale {:+.4} %), {:.3} mm after a rigid alignment",
                    config.seed,
                    readings * 1e3,
                    angle.to_degrees(),
                    (similar.scale - 1.0) * 100.0,
                    rigid.rms * 1e3
                );
                for (s, x) in sums[k]
                    .iter_mut()
                    .zip([e.fluxgate.aligned, e.opm.aligned, readings])
                {
                    *s += x * x;
                }
            }
        }
        let r = |k: usize, i: usize| (sums[k][i] / seeds as f64).sqrt() * 1e3;
        let cells: Vec<String> = (0..3)
            .map(|i| {
                format!(
                    "{:.3} -> {:.3} ({:.2}) -> {:.3} ({:.2})",
                    r(0, i),
                    r(1, i),
                    r(1, i) / r(0, i),
                    r(2, i),
                    r(2, i) / r(0, i)
                )
            })
            .collect();
        println!("{size} mm/deg | {}", cells.join(" | "));
    }
}
