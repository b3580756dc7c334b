//! Generates the quick-start dataset of the README (`examples/quickstart/`): a simulated lab with the
//! 12-coil demo set of `coilcal_sim::lab`, mapped by a triaxial fluxgate at 60 placements, and 8
//! two-channel OPM-like sensors whose true geometry is written to `truth.tsv`.
//!
//! The responses to the designed excitations use the currents that `coilcal currents model.json
//! --peak 0.5e-9` computes from this mapping, so the README's pipeline reproduces them exactly.
//!
//! Run: `cargo run --release -p coilcal --example quickstart_data -- examples/quickstart`

use std::path::PathBuf;

use coilcal::currents::{self, CurrentsParams};
use coilcal::io;
use coilcal::model::{self, FitParams};
use coilcal::types::CalibrationRow;
use coilcal::Vec3;
use coilcal_sim::lab::{self, CoilSet};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let dir = PathBuf::from(
        std::env::args()
            .nth(1)
            .unwrap_or_else(|| "examples/quickstart".into()),
    );
    std::fs::create_dir_all(&dir)?;
    let coils = CoilSet::demo();
    // Fluxgate mapping: 60 placements × 3 channels within 0.1 m, 0.1 nT/A reading noise.
    let mapping = lab::triaxial_mapping(&coils, 60, &Vec3::zeros(), 0.1, 1e-10, 1);
    io::write_mapping(&dir.join("mapping.tsv"), &mapping)?;
    // The lab's own model and excitation design, exactly as the README's commands make them.
    let (model, _) = model::fit(
        &mapping,
        &FitParams {
            lmax: 5,
            origin: None,
        },
    )?;
    let points = currents::sphere_points(&model.origin, model.reference_radius, 2000);
    let components = currents::parse_components("l1,l2", model.lmax())?;
    let design = currents::design(
        &model,
        &points,
        &CurrentsParams {
            components,
            peak: 0.5e-9,
            max_current: None,
        },
    )?;
    let exc = design.excitations(&model.coils, 1.0);
    // 8 sensors of 2 channels (Bx, By of one cell), gain 2.7 V/nT ± 5 %, within 6 cm of the centre.
    let truth = lab::random_channels(16, 2, &Vec3::zeros(), 0.06, 2.7e9, 2);
    // Noise: 1 mV on a 0.5 nT excitation (about 1.35 V); single coils driven at 0.5 mA, so 2 V/A.
    let responses = lab::responses(&coils, Some(&exc), &truth, 2.0, 1e-3, 3);
    io::write_responses(&dir.join("responses.tsv"), &responses)?;
    // CAD geometry: the truth displaced by about 1 mm and 2 degrees.
    io::write_channels(
        &dir.join("channels.tsv"),
        &lab::channel_infos(&truth, 1e-3, 2f64.to_radians(), 4),
    )?;
    let rows: Vec<CalibrationRow> = truth
        .iter()
        .map(|t| CalibrationRow {
            channel: t.name.clone(),
            sensor: t.sensor.clone(),
            position: t.position,
            axis: t.axis,
            gain: t.gain,
            sd_pos: 0.0,
            sd_angle: 0.0,
            sd_gain: 0.0,
            rel_residual: 0.0,
            status: "ok".into(),
        })
        .collect();
    io::write_calibration(&dir.join("truth.tsv"), &rows)?;
    println!(
        "wrote mapping.tsv, responses.tsv (+ responses_sd.tsv), channels.tsv and truth.tsv to {}",
        dir.display()
    );
    Ok(())
}
