//! `coilcal simulate`: a simulated lab (the paper's, or the head-mounted array's with `--preset halo`)
//! written as a dataset folder in the FORMATS.md layout ([`coilcal_sim::simulate`]).

use std::path::PathBuf;

use anyhow::Result;
use coilcal_sim::simulate::{self, Refused, Simulated};

use super::options::PresetArg;
use crate::common::UsageError;

/// The options of `simulate`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The lab to simulate.
    #[arg(long, value_enum, default_value_t = PresetArg::Paper)]
    preset: PresetArg,
    /// Lab configuration (TOML); every key defaults to the preset.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Random seed (overrides the configuration's).
    #[arg(long)]
    seed: Option<u64>,
    /// Also simulate the responses to these excitations (from `coilcal currents`).
    #[arg(long)]
    excitations: Option<PathBuf>,
    /// Also write `recordings/motion.npy` (the array moving along a smooth head movement, every
    /// coil driven at its own frequency) and its true pose, `recordings/trajectory.tsv`.
    #[arg(long)]
    motion: bool,
    /// Output folder.
    #[arg(short, long)]
    output: PathBuf,
}

/// `coilcal simulate`: the paper's lab, or the head-mounted array's (`--preset halo`).
pub fn run(args: Args) -> Result<()> {
    let options = simulate::Options {
        preset: args.preset.preset(),
        config: args.config.as_deref(),
        seed: args.seed,
        excitations: args.excitations.as_deref(),
        motion: args.motion,
    };
    let done = simulate::run(&args.output, &options).map_err(error)?;
    print_report(&done);
    Ok(())
}

/// Prints the report as `coilcal simulate` does.
pub fn print_report(done: &Simulated) {
    for line in done.report() {
        crate::out!("{line}");
    }
}

/// An error of the simulate job as the command line says it: its refusals in the command line's
/// words (exit code 2), the lab's errors as they are.
pub fn error(e: simulate::Error) -> anyhow::Error {
    match e {
        simulate::Error::Lab(e) => e.into(),
        simulate::Error::Refused(r) => UsageError(match r {
            Refused::HaloTakesNoPaperOptions => {
                "--preset halo takes no --config, --excitations or --motion (its coils are driven one at a time)"
                    .to_string()
            }
            Refused::ConfigWithPreset { config, preset } => format!(
                "--config {} and --preset {preset:?} together: the keys a configuration file leaves out \
                 take the `paper` preset's values; start from the config.toml of a dataset simulated with \
                 that preset instead (it lists every key)",
                config.display()
            ),
            other => other.to_string(),
        })
        .into(),
    }
}
