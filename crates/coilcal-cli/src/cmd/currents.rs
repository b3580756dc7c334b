//! `coilcal currents`: excitation currents for homogeneous and gradient fields (Eq. 7).

use std::path::{Path, PathBuf};

use anyhow::Result;
use coilcal::currents::{self, CurrentsParams};
use coilcal::io;
use coilcal::vsh;

use super::options::positive;
use crate::common::{check_output, commit, load_model, peak_points};
use crate::report::{percent, sci, table};

/// The options of `currents`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The coil models (model.json).
    model: PathBuf,
    /// Largest field magnitude of each excitation over the mapped volume (T).
    #[arg(long, value_parser = positive)]
    peak: f64,
    /// Components: degrees `l1,l2` or pairs `1:-1,2:0`.
    #[arg(long, default_value = "l1,l2")]
    components: String,
    /// Reject designs that need more than this current in any coil (A).
    #[arg(long, value_parser = positive)]
    max_current: Option<f64>,
    /// Evaluate the peak over this mapping's reading positions instead of the reference sphere.
    #[arg(long)]
    mapping: Option<PathBuf>,
    /// Output excitations (excitations.tsv).
    #[arg(short, long)]
    output: PathBuf,
}

/// `coilcal currents`.
pub fn run(args: Args) -> Result<()> {
    currents(
        &args.model,
        args.peak,
        &args.components,
        args.max_current,
        args.mapping.as_deref(),
        &args.output,
    )
}

fn currents(
    model_path: &Path,
    peak: f64,
    components: &str,
    max_current: Option<f64>,
    mapping: Option<&Path>,
    output: &Path,
) -> Result<()> {
    let mut inputs = vec![model_path];
    inputs.extend(mapping);
    check_output(output, &inputs)?;
    let model = load_model(model_path)?;
    let components = currents::parse_components(components, model.lmax())?;
    let (points, where_) = peak_points(&model, mapping)?;
    let report = currents::design(
        &model,
        &points,
        &CurrentsParams {
            components,
            peak,
            max_current,
        },
    )?;
    crate::out!(
        "condition number of the (energy-scaled) coil coefficient matrix B: {:.3e}",
        report.condition
    );
    crate::out!(
        "each excitation scaled to a peak of {} T over {where_}:",
        sci(peak)
    );
    let rows: Vec<Vec<String>> = report
        .designs
        .iter()
        .map(|d| {
            vec![
                d.name.clone(),
                vsh::component_name(d.l, d.m),
                percent(d.purity),
                sci(d.max_current),
            ]
        })
        .collect();
    table(
        &[
            "excitation".into(),
            "component".into(),
            "purity %".into(),
            "max |I| A".into(),
        ],
        &rows,
    );
    let exc = report.excitations(&model.coils, 1.0);
    let mut tx = io::Outputs::new();
    tx.stage_excitations(output, &exc)?;
    commit(tx, &inputs)?;
    crate::out!("wrote {}", output.display());
    Ok(())
}
