//! `coilcal demo --preset halo`: the head-mounted coil array's chain on its simulated lab (simulate,
//! fit-geometry, calibrate with the drawn, refined and true geometry, localize the phantom), each
//! step the command's own job.

use std::path::Path;

use anyhow::Result;
use coilcal::calibrate::ChannelResult;
use coilcal::dipole::SensorChannel;
use coilcal::io::{self, GeometryFile};
use coilcal::jobs::{calibrate, localize, CoilModel};
use coilcal::types::{CalibrationRow, Responses};
use coilcal_sim::halo::HaloLab;
use coilcal_sim::simulate::{self, halo_config, Options, Preset};

use crate::cmd::fit_geometry::fit_geometry;
use crate::cmd::simulate::{error, print_report};
use crate::common::commit;
use crate::figures::{self, Dipole3d, Fig6, StageErrors};
use crate::report::table;

/// `coilcal demo --preset halo`: simulate, fit-geometry, calibrate with the drawn, refined and true
/// geometry, localize the phantom with each calibration; a table (halo_summary.tsv) of the errors.
pub fn demo_halo(seed: Option<u64>, output: &Path) -> Result<()> {
    let options = Options {
        preset: Preset::Halo,
        seed,
        ..Options::default()
    };
    print_report(&simulate::run(output, &options).map_err(error)?);
    let data = output.join("geometry.json");
    let refined = output.join("geometry_refined.json");
    fit_geometry(&data, &output.join("mapping.tsv"), 1e6, false, &refined)?;
    let lab = HaloLab::new(halo_config(seed))?;
    let truth = GeometryFile {
        model: lab.truth.clone(),
        fit: Vec::new(),
    };
    let models = [
        ("drawn", CoilModel::read(&data)?),
        ("refined", CoilModel::read(&refined)?),
        ("true", CoilModel::Geometry(Box::new(truth))),
    ];
    let phantom = phantom_responses(&lab);
    let mut tx = io::Outputs::new();
    let (mut rows, mut stages, mut located) = (Vec::new(), Vec::new(), Vec::new());
    for (label, model) in &models {
        let geometry = with_geometry(label, model, &lab, &phantom)?;
        tx.stage_calibration(
            &output.join(format!("calibration_{label}.tsv")),
            &geometry.rows,
        )?;
        rows.push(geometry.summary);
        stages.push(geometry.errors);
        located.push(geometry.dipoles);
    }
    draw(&mut tx, output, &lab, stages, located)?;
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
    crate::out!(
        "halo chain: calibration and phantom errors against the truth, per geometry used (over every \
         estimate; `ok` counts those that pass the residual test):"
    );
    table(&header, &rows);
    tx.stage_table(&output.join("halo_summary.tsv"), &header, &rows)?;
    commit(tx, &[])?;
    crate::out!(
        "wrote calibration_{{drawn,refined,true}}.tsv, halo_summary.tsv and the figures halo_calibration_errors and \
         halo_phantom (.png, .svg; in the phantom figure \"calibrated\" is the refined geometry, \"CAD\" the drawn one) to {}",
        output.display()
    );
    Ok(())
}

/// The phantom's data as the localize job takes them: one row per channel, one column per source.
fn phantom_responses(lab: &HaloLab) -> Responses {
    let (channels, sources, values) = lab.phantom_values();
    Responses::complete(channels, sources, values)
}

/// What one coil geometry gives: the calibration's rows, its errors, the phantom's dipoles, and the
/// summary's row.
struct WithGeometry {
    rows: Vec<CalibrationRow>,
    errors: StageErrors,
    dipoles: Vec<Dipole3d>,
    summary: Vec<String>,
}

/// The array calibrated with the coil geometry `model` by the calibrate job (as `coilcal calibrate
/// --keep-all-excitations`), and the phantom localized by the localize job with that calibration.
fn with_geometry(
    label: &str,
    model: &CoilModel,
    lab: &HaloLab,
    phantom: &Responses,
) -> Result<WithGeometry> {
    let input = calibrate::Input {
        model,
        responses: &lab.responses,
        excitations: None,
        channels: Some(&lab.channel_infos),
    };
    let options = calibrate::Options {
        keep_all_excitations: true,
        ..Default::default()
    };
    let calibrated = calibrate::run(&input, &options)?;
    let res = &calibrated.results;
    let (errors, [p, a, g]) = channel_errors(label, res, lab);
    let sensors: Vec<localize::Sensor> = res
        .iter()
        .filter(|r| estimated(r))
        .map(|r| localize::Sensor {
            name: r.channel.clone(),
            channel: SensorChannel::new(r.position, r.axis(), r.gain()),
        })
        .collect();
    let input = localize::Input {
        sensors: &sensors,
        phantom,
    };
    let localized = localize::run(&input, &localize::Options::default())?;
    let mut dsum = 0.0;
    let mut dipoles = Vec::new();
    for (source, (_, pos, _)) in localized.sources.into_iter().zip(&lab.phantom) {
        let fit = source.result?.fit;
        dsum += (fit.position - pos).norm_squared();
        dipoles.push(Dipole3d {
            position: fit.position.into(),
            moment: fit.moment.into(),
        });
    }
    let summary = vec![
        label.to_string(),
        format!("{}/{}", calibrated.ok(), res.len()),
        format!("{p:.1}"),
        format!("{a:.4}"),
        format!("{g:.3}"),
        format!("{:.3}", (dsum / lab.phantom.len() as f64).sqrt() * 1e3),
    ];
    Ok(WithGeometry {
        rows: calibrated.rows(),
        errors,
        dipoles,
        summary,
    })
}

/// The figures: the calibration errors per geometry, and the phantom's dipoles with the refined
/// ("calibrated") and the drawn ("CAD") geometry.
fn draw(
    tx: &mut io::Outputs,
    output: &Path,
    lab: &HaloLab,
    stages: Vec<StageErrors>,
    located: Vec<Vec<Dipole3d>>,
) -> Result<()> {
    figures::error_histograms(
        tx,
        output,
        "halo_calibration_errors",
        "OPM calibration errors with the drawn, refined (fit-geometry) and true coil geometry",
        &stages,
    )?;
    let truth = lab
        .phantom
        .iter()
        .map(|(_, p, m)| Dipole3d {
            position: (*p).into(),
            moment: (*m).into(),
        })
        .collect();
    let mut located = located.into_iter();
    let drawn = located.next().unwrap_or_default();
    let refined = located.next().unwrap_or_default();
    figures::phantom_as(
        tx,
        output,
        "halo_phantom",
        &Fig6 {
            truth,
            calibrated: refined,
            cad: drawn,
        },
    )?;
    Ok(())
}

/// Every estimate counts, ok or not: the drawn geometry's are poor-fit (it claims to be exact, and
/// the responses show its build errors), and the table shows what they would give.
fn estimated(r: &ChannelResult) -> bool {
    r.position.iter().all(|x| x.is_finite())
}

/// The errors of every estimate of `results` against the lab's truth (the histograms' stage
/// `label`), and their RMS: position (µm), angle (deg), relative gain (%).
fn channel_errors(
    label: &str,
    results: &[ChannelResult],
    lab: &HaloLab,
) -> (StageErrors, [f64; 3]) {
    let (mut p, mut a, mut g, mut n) = (0.0, 0.0, 0.0, 0usize);
    let mut errors = StageErrors {
        stage: format!("{label} geometry"),
        gain_pct: Vec::new(),
        angle_deg: Vec::new(),
        position_mm: Vec::new(),
    };
    for (r, t) in results.iter().zip(&lab.channels) {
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
    let nn = n.max(1) as f64;
    let rms = [
        (p / nn).sqrt() * 1e6,
        (a / nn).sqrt().to_degrees(),
        (g / nn).sqrt() * 100.0,
    ];
    (errors, rms)
}
