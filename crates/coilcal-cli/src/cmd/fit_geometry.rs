//! Geometric coil models in the CLI: `fit-geometry`, the halo preset of `simulate` and its `demo`
//! chain.

use std::path::Path;

use anyhow::{Context, Result};

use coilcal::calibrate::{self, CalibrateParams, Status};
use coilcal::field::CoilField;
use coilcal::geometry::refine::{self, RefineParams, RefineStatus};
use coilcal::io::{self, CoilFitInfo, GeometryFile};
use coilcal::sim::halo::{HaloConfig, HaloLab};

use crate::common::{check_dataset_folder, check_output, commit};
use crate::report::table;

/// `coilcal fit-geometry`.
pub fn fit_geometry(
    geometry: &Path,
    mapping: &Path,
    max_condition: f64,
    fixed_moment: bool,
    output: &Path,
) -> Result<()> {
    let inputs = [geometry, mapping];
    check_output(output, &inputs)?;
    let file = io::read_geometry(geometry)?;
    crate::out!("read {} from {}", file.model.describe(), geometry.display());
    let map = io::read_mapping(mapping)?;
    if crate::common::unit_check() {
        io::units::check_mapping(mapping, &map)?;
    }
    let params = RefineParams {
        max_condition,
        fit_moment: !fixed_moment,
        ..Default::default()
    };
    let (refined, reports) = refine::refine(&file.model, &map, &params)
        .with_context(|| format!("{} with {}", geometry.display(), mapping.display()))?;
    let header: Vec<String> = [
        "coil",
        "status",
        "readings",
        "shift_mm",
        "tilt_deg",
        "moment_%",
        "sd_shift_mm",
        "sd_tilt_deg",
        "nrmse_before",
        "nrmse_after",
        "model_error_%",
    ]
    .map(String::from)
    .to_vec();
    let rows: Vec<Vec<String>> = reports
        .iter()
        .map(|r| {
            let refined = matches!(r.status, RefineStatus::Refined | RefineStatus::PoorFit);
            let num = |x: f64, d: usize| {
                if refined {
                    format!("{x:.d$}")
                } else {
                    "-".into()
                }
            };
            vec![
                r.coil.clone(),
                r.status.as_str().into(),
                r.readings.to_string(),
                num(r.shift * 1e3, 3),
                num(r.tilt.to_degrees(), 3),
                num(r.moment_change * 100.0, 2),
                num(r.sd[0] * 1e3, 4),
                num(r.sd[1].to_degrees(), 4),
                format!("{:.2e}", r.nrmse_before),
                format!("{:.2e}", r.nrmse_after),
                format!("{:.3}", r.model_error * 100.0),
            ]
        })
        .collect();
    table(&header, &rows);
    for r in reports.iter().filter(|r| r.status != RefineStatus::Refined) {
        eprintln!(
            "{}: {}: {} ({})",
            r.status.as_str(),
            r.coil,
            r.message.as_deref().unwrap_or_default(),
            if r.status == RefineStatus::PoorFit {
                format!(
                    "its refined pose is written with a model error of {:.2} %, which calibrate carries",
                    100.0 * r.model_error
                )
            } else {
                "kept as given".into()
            }
        );
    }
    let count = |s: RefineStatus| reports.iter().filter(|r| r.status == s).count();
    let (done, poor) = (count(RefineStatus::Refined), count(RefineStatus::PoorFit));
    if done + poor == 0 {
        return Err(anyhow::anyhow!(
            "no coil could be refined (see the reasons above); nothing was written"
        ));
    }
    crate::out!(
        "refined {done} of {} coils (centre, normal{}) from {} readings{}",
        reports.len(),
        if fixed_moment { "" } else { ", turns x area" },
        map.positions.len(),
        if poor > 0 {
            format!("; {poor} poor-fit (named above)")
        } else {
            String::new()
        }
    );
    let out = GeometryFile {
        model: refined,
        fit: reports
            .iter()
            .map(|r| CoilFitInfo {
                coil: r.coil.clone(),
                status: r.status.as_str().into(),
                nrmse_before: r.nrmse_before,
                nrmse_after: r.nrmse_after,
            })
            .collect(),
    };
    let mut tx = io::Outputs::new();
    tx.stage_geometry(output, &out)?;
    commit(tx, &inputs)?;
    crate::out!("wrote {}", output.display());
    Ok(())
}

fn halo_config(seed: Option<u64>) -> HaloConfig {
    let mut c = HaloConfig::default();
    if let Some(s) = seed {
        c.seed = s;
    }
    c
}

/// `coilcal simulate --preset halo`.
pub fn simulate_halo(seed: Option<u64>, output: &Path) -> Result<()> {
    check_dataset_folder(output, &[])?;
    let lab = HaloLab::new(halo_config(seed))?;
    let mut tx = io::Outputs::new();
    tx.create_folder(output)?;
    lab.stage_dataset(&mut tx, output)?;
    commit(tx, &[])?;
    crate::out!(
        "simulated a head-mounted coil array (seed {}): {} loops of {} mm radius and {} turns on a {} mm helmet, \
         built with {} mm / {} deg / {} % errors; {} OPM channels {}-{} mm inside; {} fluxgate mapping readings",
        lab.config.seed,
        lab.config.coils,
        lab.config.loop_radius * 1e3,
        lab.config.turns,
        lab.config.helmet_radius * 1e3,
        lab.config.position_error * 1e3,
        lab.config.angle_error.to_degrees(),
        lab.config.moment_error * 100.0,
        lab.channels.len(),
        lab.config.sensor_depth.0 * 1e3,
        lab.config.sensor_depth.1 * 1e3,
        lab.mapping.positions.len()
    );
    crate::out!("wrote the dataset to {}", output.display());
    Ok(())
}

/// `coilcal demo --preset halo`: simulate, fit-geometry, calibrate with the drawn, refined and true
/// geometry, localize the phantom with each calibration; a table (halo_summary.tsv) of the errors.
pub fn demo_halo(seed: Option<u64>, output: &Path) -> Result<()> {
    simulate_halo(seed, output)?;
    let data = output.join("geometry.json");
    let refined = output.join("geometry_refined.json");
    fit_geometry(&data, &output.join("mapping.tsv"), 1e6, false, &refined)?;
    let lab = HaloLab::new(halo_config(seed))?;
    let models = [
        ("drawn", io::read_geometry(&data)?.model),
        ("refined", io::read_geometry(&refined)?.model),
        ("true", lab.truth.clone()),
    ];
    let (_, _, phantom) = lab.phantom_values();
    let header: Vec<String> = [
        "geometry",
        "ok",
        "rms_pos_um",
        "rms_angle_deg",
        "rms_gain_%",
        "phantom_rms_pos_mm",
    ]
    .map(String::from)
    .to_vec();
    let mut rows = Vec::new();
    let mut tx = io::Outputs::new();
    let mut stages = Vec::new();
    let mut located: Vec<Vec<crate::figures::Dipole3d>> = Vec::new();
    for (label, model) in &models {
        let assembled = calibrate::assemble(model, &lab.responses, None, Some(&lab.channel_infos))?;
        let res = calibrate::calibrate(
            model,
            &assembled.excitations,
            &assembled.channels,
            &CalibrateParams::default(),
        );
        let (mut p, mut a, mut g, mut n) = (0.0, 0.0, 0.0, 0usize);
        let mut errors = crate::figures::StageErrors {
            stage: format!("{label} geometry"),
            gain_pct: Vec::new(),
            angle_deg: Vec::new(),
            position_mm: Vec::new(),
        };
        // Every estimate counts, ok or not: the drawn geometry's are poor-fit (it claims to be exact,
        // and the responses show its build errors), and the table shows what they would give.
        let estimated = |r: &calibrate::ChannelResult| r.position.iter().all(|x| x.is_finite());
        let ok = res.iter().filter(|r| r.status == Status::Ok).count();
        for (r, t) in res.iter().zip(&lab.channels) {
            if estimated(r) {
                let (dp, da, dg) = (
                    (r.position - t.position).norm(),
                    r.axis().dot(&t.axis).clamp(-1.0, 1.0).acos(),
                    (r.gain() - t.gain) / t.gain,
                );
                p += dp * dp;
                a += da * da;
                g += dg * dg;
                n += 1;
                errors.position_mm.push(dp * 1e3);
                errors.angle_deg.push(da.to_degrees());
                errors.gain_pct.push(dg * 100.0);
            }
        }
        stages.push(errors);
        let nn = n.max(1) as f64;
        let calib: Vec<io::CalibrationRow> =
            res.iter().map(crate::common::calibration_row).collect();
        tx.stage_calibration(&output.join(format!("calibration_{label}.tsv")), &calib)?;
        // The phantom dipoles localized with this calibration's geometry.
        let sensors: Vec<coilcal::dipole::SensorChannel> = res
            .iter()
            .filter(|r| estimated(r))
            .map(|r| coilcal::dipole::SensorChannel {
                position: r.position,
                axis: r.axis(),
                gain: r.gain(),
            })
            .collect();
        let index: Vec<usize> = res
            .iter()
            .enumerate()
            .filter(|(_, r)| estimated(r))
            .map(|(i, _)| i)
            .collect();
        let mut dsum = 0.0;
        let mut found = Vec::new();
        for (s, (_, pos, _)) in lab.phantom.iter().enumerate() {
            let y: Vec<f64> = index.iter().map(|&i| phantom[i][s]).collect();
            let fit =
                coilcal::dipole::localize(&sensors, &y, &coilcal::dipole::DipoleParams::default())?;
            dsum += (fit.position - pos).norm_squared();
            found.push(crate::figures::Dipole3d {
                position: fit.position.into(),
                moment: fit.moment.into(),
            });
        }
        located.push(found);
        rows.push(vec![
            label.to_string(),
            format!("{ok}/{}", res.len()),
            format!("{:.1}", (p / nn).sqrt() * 1e6),
            format!("{:.4}", (a / nn).sqrt().to_degrees()),
            format!("{:.3}", (g / nn).sqrt() * 100.0),
            format!("{:.3}", (dsum / lab.phantom.len() as f64).sqrt() * 1e3),
        ]);
    }
    crate::figures::error_histograms(
        &mut tx,
        output,
        "halo_calibration_errors",
        "OPM calibration errors with the drawn, refined (fit-geometry) and true coil geometry",
        &stages,
    )?;
    let truth = lab
        .phantom
        .iter()
        .map(|(_, p, m)| crate::figures::Dipole3d {
            position: (*p).into(),
            moment: (*m).into(),
        })
        .collect();
    let mut located = located.into_iter();
    let drawn = located.next().unwrap_or_default();
    let refined = located.next().unwrap_or_default();
    crate::figures::phantom_as(
        &mut tx,
        output,
        "halo_phantom",
        &crate::figures::Fig6 {
            truth,
            calibrated: refined,
            cad: drawn,
        },
    )?;
    crate::out!(
        "halo chain: calibration and phantom errors against the truth, per geometry used (over every \
         estimate; `ok` counts those that pass the residual test):"
    );
    table(&header, &rows);
    let lines: Vec<Vec<String>> = rows.clone();
    tx.stage_table(&output.join("halo_summary.tsv"), &header, &lines)?;
    commit(tx, &[])?;
    crate::out!(
        "wrote calibration_{{drawn,refined,true}}.tsv, halo_summary.tsv and the figures halo_calibration_errors and \
         halo_phantom (.png, .svg; in the phantom figure \"calibrated\" is the refined geometry, \"CAD\" the drawn one) to {}",
        output.display()
    );
    Ok(())
}
