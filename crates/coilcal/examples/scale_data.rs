//! Writes a large calibration dataset for scale tests of `coilcal calibrate`: the 12-coil demo set of
//! `coilcal_sim::lab` mapped by a triaxial fluxgate, its lmax-5 model, the 8 designed l ≤ 2
//! excitations, and N two-channel sensors (responses.tsv + responses_sd.tsv, channels.tsv).
//!
//! Run: `cargo run --release -p coilcal --example scale_data -- OUT_DIR N_CHANNELS`

use std::path::PathBuf;

use coilcal::currents::{self, CurrentsParams};
use coilcal::io;
use coilcal::model::{self, FitParams};
use coilcal::Vec3;
use coilcal_sim::lab::{self, CoilSet};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let dir = PathBuf::from(args.next().unwrap_or_else(|| "scale".into()));
    let n: usize = args.next().map_or(Ok(100_000), |s| s.parse())?;
    std::fs::create_dir_all(&dir)?;
    let coils = CoilSet::demo();
    let mapping = lab::triaxial_mapping(&coils, 60, &Vec3::zeros(), 0.1, 1e-10, 1);
    io::write_mapping(&dir.join("mapping.tsv"), &mapping)?;
    let (model, fit) = model::fit(
        &mapping,
        &FitParams {
            lmax: 5,
            origin: None,
        },
    )?;
    io::write_model(&dir.join("model.json"), &model.to_file(&fit))?;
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
    io::write_excitations(&dir.join("excitations.tsv"), &exc)?;
    let truth = lab::random_channels(n, 2, &Vec3::zeros(), 0.06, 2.7e9, 2);
    let responses = lab::responses(&coils, Some(&exc), &truth, 2.0, 1e-3, 3);
    io::write_responses(&dir.join("responses.tsv"), &responses)?;
    io::write_channels(&dir.join("channels.tsv"), &lab::sensor_infos(&truth))?;
    println!("wrote {n} channels to {}", dir.display());
    Ok(())
}
