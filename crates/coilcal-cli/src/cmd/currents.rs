//! `coilcal currents`: excitation currents for homogeneous and gradient fields (Eq. 7).

use std::path::PathBuf;

use anyhow::Result;
use coilcal::io;
use coilcal::jobs::currents as job;
use coilcal::vsh;
use coilcal::{Error, Refused};

use super::options::positive;
use crate::common::{check_output, commit, load_model, peak_points_of, unit_check, UsageError};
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
    let mut inputs = vec![args.model.as_path()];
    inputs.extend(args.mapping.as_deref());
    check_output(&args.output, &inputs)?;
    let model = load_model(&args.model)?;
    let (points, where_) = peak_points_of(args.mapping.as_deref());
    let options = job::Options {
        components: args.components.clone(),
        peak: args.peak,
        max_current: args.max_current,
        check_units: unit_check(),
    };
    let input = job::Input {
        model: &model,
        points,
    };
    let outcome = job::run(&input, &options).map_err(refusal)?;
    let report = &outcome.report;
    crate::out!(
        "condition number of the (energy-scaled) coil coefficient matrix B: {:.3e}",
        report.condition
    );
    crate::out!(
        "each excitation scaled to a peak of {} T over {where_}:",
        sci(args.peak)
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
    let mut tx = io::Outputs::new();
    tx.stage_excitations(&args.output, &outcome.excitations)?;
    commit(tx, &inputs)?;
    crate::out!("wrote {}", args.output.display());
    Ok(())
}

/// The job's refusals in the command line's words (exit code 2); other errors as they are.
fn refusal(e: Error) -> anyhow::Error {
    let text = match &e {
        Error::Refused(Refused::OverCurrent {
            over,
            of,
            limit,
            peak_within_limit,
        }) => format!(
            "invalid option: {} of {of} designs need more than --max-current {limit} A: {}; \
             lower --peak to at most {:.4e} T, or raise the limit if the drivers allow it",
            over.len(),
            over.iter()
                .map(|(name, i)| format!("{name} ({i:.4} A)"))
                .collect::<Vec<_>>()
                .join(", "),
            peak_within_limit
        ),
        // clap's value parser refuses these first; said as the library once did.
        Error::Refused(Refused::PeakNotPositive { given }) => {
            format!("invalid option: --peak must be a positive field in T, got {given}")
        }
        Error::Refused(Refused::MaxCurrentNotPositive { given }) => {
            format!("invalid option: --max-current must be a positive current in A, got {given}")
        }
        _ => return e.into(),
    };
    UsageError(text).into()
}
