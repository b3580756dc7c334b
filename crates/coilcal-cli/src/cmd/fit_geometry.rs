//! `coilcal fit-geometry`: a geometric coil model (geometry.json) refined from a mapping
//! (`coilcal::jobs::fit_geometry`).

use std::path::{Path, PathBuf};

use anyhow::Result;

use coilcal::field::CoilField;
use coilcal::geometry::refine::RefineStatus;
use coilcal::io;
use coilcal::jobs::fit_geometry as job;
use coilcal::Refused;

use super::options::positive;
use crate::common::{check_output, commit, unit_check};
use crate::report::table;

/// The options of `fit-geometry`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The coils as drawn (geometry.json).
    geometry: PathBuf,
    /// Reference-magnetometer readings of the coils inside the array (mapping.tsv).
    #[arg(long)]
    mapping: PathBuf,
    /// Leave a coil as given when the mapping determines its pose worse than this condition number.
    #[arg(long, default_value_t = 1e6, value_parser = positive)]
    max_condition: f64,
    /// Keep each coil's turns x area; fit only its centre and normal.
    #[arg(long)]
    fixed_moment: bool,
    /// Output (geometry.json).
    #[arg(short, long)]
    output: PathBuf,
}

/// `coilcal fit-geometry`.
pub fn run(args: Args) -> Result<()> {
    fit_geometry(
        &args.geometry,
        &args.mapping,
        args.max_condition,
        args.fixed_moment,
        &args.output,
    )
}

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
    let input = job::Input {
        geometry: &file.model,
        mapping: &map,
        source: mapping,
    };
    let options = job::Options {
        max_condition,
        fixed_moment,
        check_units: unit_check(),
    };
    // The unit check's errors name the mapping already; the refinement's get both files.
    let outcome = job::refine(&input, &options).map_err(|e| match e {
        coilcal::Error::File(f) => anyhow::Error::from(f),
        other => anyhow::Error::from(other).context(format!(
            "{} with {}",
            geometry.display(),
            mapping.display()
        )),
    })?;
    let reports = &outcome.reports;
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
    let (done, poor) = outcome.counts();
    if let Err(e) = outcome.check() {
        return Err(match e {
            coilcal::Error::Refused(Refused::NothingRefined) => anyhow::anyhow!(
                "no coil could be refined (see the reasons above); nothing was written"
            ),
            other => other.into(),
        });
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
    let out = outcome.file();
    let mut tx = io::Outputs::new();
    tx.stage_geometry(output, &out)?;
    commit(tx, &inputs)?;
    crate::out!("wrote {}", output.display());
    Ok(())
}
