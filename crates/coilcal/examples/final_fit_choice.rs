//! Which final fit (`calibrate --final-fit`, `--designed-tilt`, `--tilt-gain`) to trust, measured on
//! the paper's simulated labs against their truth: per option, the RMS position error after rigid
//! alignment (fluxgate validation / OPM), the number of `ok` channels, and the RMS z of the `ok`
//! channels' positions, z² = |r̂ − r|² / (3 sd_pos²), both as estimated (`z`) and after the rigid
//! alignment (`z_al`, the relative geometry), for the plain calibration (the plain coil model, no
//! scales) and for the refined model with the coil scales (`--refine-placements`, `--coil-scales`,
//! the lab's DAC told). The refined model's sd include the frame's pose and scale that its record
//! holds, as `calibrate` adds them (`jobs::calibrate::add_frame`).
//!
//! `cargo run --release -p coilcal --example final_fit_choice [SEEDS]`; `LABS` a comma-separated list
//! of `clean`, `paper`, `realistic` (default all three), `SIZES` the mapping's placement errors (mm
//! and deg; default 0,1), `VARIANTS` a comma-separated subset of `all`, `auto`, `auto+gain`,
//! `single`, `pick` (default all), `SCALES=0` skips the refined + scales rows, `ELEMENT_ERROR` the
//! probe elements' RMS position error (m; the lab's own by default: 0 shows how much of the plain
//! model's fluxgate z is theirs).
//! `pick` is [`FinalFit::Auto`].

use coilcal::calibrate::scales::{calibrate_with_scales, ScaleParams};
use coilcal::calibrate::{
    self, CalibrateParams, ChannelResult, DesignedTilt, FinalFit, FinalFitChoice, Status,
};
use coilcal::model::refine::{self, RefineParams, SensorPrior};
use coilcal::model::{self, FitParams, Model};
use coilcal::types::{ChannelInfo, Excitations, ModelFile, Responses};
use coilcal_sim::acceptance::{self, design_excitations};
use coilcal_sim::lab::{sensor_infos, TrueChannel};
use coilcal_sim::paper::{PaperConfig, PaperLab};

/// Sums over seeds of one set of channels (fluxgate or OPM) under one option.
#[derive(Default, Clone, Copy)]
struct Sums {
    err2: f64,
    runs: usize,
    ok: usize,
    channels: usize,
    z2: f64,
    z2_al: f64,
    nz: usize,
    /// Channels whose final fit used the single coils only.
    switched: usize,
}

fn variant(name: &str) -> CalibrateParams {
    let base = CalibrateParams {
        final_fit: FinalFit::AllResponses,
        designed_tilt: DesignedTilt::Off,
        tilt_gain: false,
        ..Default::default()
    };
    match name {
        "all" => base,
        "auto" => CalibrateParams {
            designed_tilt: DesignedTilt::Auto,
            ..base
        },
        "auto+gain" => CalibrateParams {
            designed_tilt: DesignedTilt::Auto,
            tilt_gain: true,
            ..base
        },
        "single" => CalibrateParams {
            final_fit: FinalFit::SingleCoils,
            ..base
        },
        "pick" => CalibrateParams {
            final_fit: FinalFit::Auto,
            ..base
        },
        other => panic!("unknown variant `{other}`"),
    }
}

fn measure(results: &[ChannelResult], truth: &[TrueChannel], s: &mut Sums) {
    let (mut est, mut tru, mut sd) = (Vec::new(), Vec::new(), Vec::new());
    for r in results {
        s.channels += 1;
        if matches!(r.final_fit, FinalFitChoice::SingleCoils { .. }) {
            s.switched += 1;
        }
        if r.status != Status::Ok {
            continue;
        }
        s.ok += 1;
        let t = truth.iter().find(|t| t.name == r.channel).expect("truth");
        est.push(r.position);
        tru.push(t.position);
        sd.push(r.sd_pos);
    }
    let Ok(al) = coilcal::align::umeyama(&est, &tru, false) else {
        return;
    };
    s.err2 += al.rms * al.rms;
    s.runs += 1;
    for ((e, t), sd) in est.iter().zip(&tru).zip(&sd) {
        if sd.is_finite() && *sd > 0.0 {
            s.z2 += (e - t).norm_squared() / (3.0 * sd * sd);
            s.z2_al += (al.apply(e) - t).norm_squared() / (3.0 * sd * sd);
            s.nz += 1;
        }
    }
}

/// Each channel's session and each excitation's DAC sd (by name): the coil scales' inputs.
type Sessions<'a> = (&'a [String], &'a [(String, f64)]);

#[allow(clippy::too_many_arguments)]
fn run(
    model: &Model,
    file: Option<&ModelFile>,
    responses: &Responses,
    exc: &Excitations,
    info: &[ChannelInfo],
    truth: &[TrueChannel],
    sessions: Option<Sessions>,
    cp: &CalibrateParams,
    s: &mut Sums,
) {
    let a = calibrate::assemble(model, responses, Some(exc), Some(info)).expect("assemble");
    let results = match sessions {
        None => calibrate::calibrate(model, &a.excitations, &a.channels, cp),
        Some((sessions, dac)) => {
            let session_of: std::collections::HashMap<&str, &str> = truth
                .iter()
                .zip(sessions)
                .map(|(t, s)| (t.name.as_str(), s.as_str()))
                .collect();
            let ss: Vec<String> = a
                .channels
                .iter()
                .map(|c| session_of[c.name.as_str()].to_string())
                .collect();
            let params = ScaleParams {
                calibrate: cp.clone(),
                prior: Some(0.01),
                current_sd: a
                    .excitations
                    .iter()
                    .map(|x| {
                        dac.iter()
                            .find(|(n, _)| *n == x.name)
                            .map_or(f64::NAN, |(_, sd)| *sd)
                    })
                    .collect(),
                ..Default::default()
            };
            match calibrate_with_scales(model, &a.excitations, &a.channels, &ss, &params) {
                Ok(c) => c.results,
                Err(e) => {
                    eprintln!("    scales failed: {e}");
                    return;
                }
            }
        }
    };
    let mut results = results;
    if let Some(file) = file {
        coilcal::jobs::calibrate::add_frame(&mut results, file);
    }
    measure(&results, truth, s);
}

fn main() {
    let seeds: u64 = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(5);
    let list = |var: &str, default: &str| -> Vec<String> {
        std::env::var(var)
            .unwrap_or_else(|_| default.into())
            .split(',')
            .map(|s| s.trim().to_string())
            .filter(|s| !s.is_empty())
            .collect()
    };
    let labs = list("LABS", "clean,paper,realistic");
    let sizes: Vec<f64> = list("SIZES", "0,1")
        .iter()
        .filter_map(|s| s.parse().ok())
        .collect();
    let variants = list("VARIANTS", "all,auto,auto+gain,single,pick");
    let with_scales = std::env::var("SCALES").map_or(true, |v| v != "0");
    println!(
        "{seeds} seeds; RMS position error after rigid alignment (mm), ok channels (of all), RMS z of the ok \
         channels' positions as estimated / aligned; fluxgate then OPM"
    );
    println!("| lab | mm/deg | model | option | fluxgate mm | ok | z / z_al | OPM mm | ok | z / z_al | switched (fg/OPM) |");
    println!("|---|---|---|---|---|---|---|---|---|---|---|");
    for lab_name in &labs {
        for &size in &sizes {
            // [variant][plain, refined+scales][fluxgate, OPM]
            let mut sums = vec![[[Sums::default(); 2]; 2]; variants.len()];
            for seed in 0..seeds {
                let mut config = if lab_name == "realistic" {
                    PaperConfig::paper_realistic()
                } else {
                    PaperConfig::default()
                };
                config.seed = 2022 + seed;
                config.fluxgate.placement_position_error = size * 1e-3;
                config.fluxgate.placement_angle_error_deg = size;
                if let Some(e) = std::env::var("ELEMENT_ERROR")
                    .ok()
                    .and_then(|v| v.parse().ok())
                {
                    config.fluxgate.element_position_error = e;
                }
                let clean = lab_name == "clean";
                if clean {
                    acceptance::clean(&mut config);
                }
                let lab = PaperLab::new(&config).expect("lab");
                let (plain, _) = model::fit(
                    &lab.mapping,
                    &FitParams {
                        lmax: 5,
                        origin: None,
                    },
                )
                .expect("model");
                // The refined model with its record: the job adds the frame's pose and scale that
                // the record holds to the sd (`jobs::calibrate::add_frame`), and so does `run`.
                let refined = with_scales.then(|| {
                    let rp = RefineParams {
                        folds: 0,
                        sensor: (!clean).then(SensorPrior::default),
                        ..Default::default()
                    };
                    let (m, report, _, refinement) =
                        refine::refine(&lab.mapping, &rp).expect("refine");
                    let mut file = m.to_file(&report);
                    file.fit.refinement = Some(refinement.to_info(&rp));
                    (m, file)
                });
                let refined_pair = refined.as_ref().map(|(m, f)| (m, Some(f)));
                for (pair, k) in [(Some((&plain, None)), 0), (refined_pair, 1)] {
                    let Some((m, file)) = pair else { continue };
                    let exc = design_excitations(m, &lab).expect("excitations");
                    let fg = lab.fluxgate_responses(Some(&exc)).expect("fluxgate");
                    let opm = lab.opm_responses(Some(&exc)).expect("opm");
                    let fg_info = sensor_infos(&lab.fluxgate);
                    let fg_sessions = lab.fluxgate_sessions();
                    let opm_sessions = lab.opm_sessions();
                    let fg_dac = lab
                        .dac_current_sd(&exc, lab.config.fluxgate.drive_peak)
                        .expect("dac");
                    let opm_dac = lab
                        .dac_current_sd(&exc, lab.config.opm.drive_peak)
                        .expect("dac");
                    for (v, name) in variants.iter().enumerate() {
                        let cp = variant(name);
                        let [f, o] = &mut sums[v][k];
                        let (fs, os) = if k == 0 {
                            (None, None)
                        } else {
                            (
                                Some((fg_sessions.as_slice(), fg_dac.as_slice())),
                                Some((opm_sessions.as_slice(), opm_dac.as_slice())),
                            )
                        };
                        run(m, file, &fg, &exc, &fg_info, &lab.fluxgate, fs, &cp, f);
                        run(m, file, &opm, &exc, &lab.opm_cad, &lab.opm, os, &cp, o);
                    }
                }
                eprintln!("  {lab_name} {size} mm/deg seed {} done", config.seed);
            }
            for (v, name) in variants.iter().enumerate() {
                for (k, label) in ["plain", "refined+scales"].iter().enumerate() {
                    if k == 1 && !with_scales {
                        continue;
                    }
                    let cell = |s: &Sums| {
                        format!(
                            "{:.3} | {}/{} | {:.2} / {:.2}",
                            (s.err2 / s.runs.max(1) as f64).sqrt() * 1e3,
                            s.ok,
                            s.channels,
                            (s.z2 / s.nz.max(1) as f64).sqrt(),
                            (s.z2_al / s.nz.max(1) as f64).sqrt()
                        )
                    };
                    let [f, o] = &sums[v][k];
                    println!(
                        "| {lab_name} | {size} | {label} | {name} | {} | {} | {}/{} |",
                        cell(f),
                        cell(o),
                        f.switched,
                        o.switched
                    );
                }
            }
        }
    }
}
