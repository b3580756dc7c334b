//! `coilcal demo`: the paper's experiment end to end on the simulated lab (`paper`), once, per
//! preset and refinement (`presets`) or per seed (`seeds`); or the head-mounted array's chain
//! (`halo`). Each step is the library's job that the command of its name calls
//! (`coilcal::jobs`), so that the demo reads as the jobs a user runs; nothing is computed here that
//! the commands would not compute.

use std::path::{Path, PathBuf};

use anyhow::Result;
use coilcal::calibrate::{ChannelResult, Status};
use coilcal_sim::paper::Preset;

mod halo;
mod joint;
mod paper;
mod pipeline;
mod presets;
mod seeds;
mod selfcal;
mod track;

use self::paper::paper;
use crate::cmd::options::PresetArg;
use crate::common::UsageError;

/// The options of `demo`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Output folder.
    #[arg(short, long, default_value = "coilcal-demo")]
    output: PathBuf,
    /// Lab configuration (TOML; see `coilcal simulate` and the dataset's config.toml).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Random seed (overrides the configuration's).
    #[arg(long)]
    seed: Option<u64>,
    /// The lab: the paper's chain (as published, or with the error sources the paper names at
    /// realistic sizes), or the head-mounted coil array's (geometry, fit-geometry, calibrate, phantom).
    #[arg(long, value_enum, default_value_t = PresetArg::Paper)]
    preset: PresetArg,
    /// Fit the coil models with placement refinement (as `fit-model --refine-placements`).
    #[arg(long)]
    refine_placements: bool,
    /// Run the demo on the `paper` and `paper-realistic` labs, refinement off and on, into four
    /// subfolders, and print and write (compare.html) their results side by side.
    #[arg(long, conflicts_with_all = ["config", "preset", "refine_placements", "self_calibrate"])]
    compare_presets: bool,
    /// Run the demo once per seed (`A-B` or a list) into `seed-S/` subfolders, and print and
    /// write (seeds.html, seeds.tsv) the paper's rows per seed with their means.
    #[arg(long, conflicts_with_all = ["seed", "compare_presets"])]
    seeds: Option<String>,
    /// With --refine-placements, also refine the fluxgate's own elements (`--refine-sensor`).
    #[arg(long, requires = "refine_placements")]
    refine_sensor: bool,
    /// Also self-calibrate the OPM array (as `self-calibrate`) with 4, 8 and 16 reference channels and
    /// draw fig8_selfcal.
    #[arg(long)]
    self_calibrate: bool,
}

/// `coilcal demo`: the paper's demo (once, per preset with --compare-presets, or per seed with
/// --seeds), or the head-mounted array's (`--preset halo`).
pub fn run(args: Args) -> Result<()> {
    let paper_lab = args.preset.paper();
    let refit = args.refine_placements || args.self_calibrate;
    match (paper_lab, &args.config, refit) {
        _ if args.compare_presets => presets::compare_presets(&args.output, args.seed),
        (None, _, _) if args.seeds.is_some() => Err(UsageError(
            "--seeds runs the paper's demo; --preset halo takes no --seeds".into(),
        )
        .into()),
        (Some(preset), config, _) => {
            let demo = DemoArgs {
                output: &args.output,
                config: config.as_deref(),
                seed: args.seed,
                preset,
                refine_placements: args.refine_placements,
                quiet: false,
                refine_sensor: args.refine_sensor,
                self_calibrate: args.self_calibrate,
            };
            match &args.seeds {
                Some(s) => seeds::parse_seeds(s).and_then(|list| seeds::run_seeds(&demo, &list)),
                None => paper(demo).map(|_| ()),
            }
        }
        (None, None, false) => halo::demo_halo(args.seed, &args.output),
        (None, _, _) => Err(UsageError(
            "--preset halo takes no --config, --refine-placements or --self-calibrate (its coils are modelled by geometry, \
             not by a mapping's VSH fit)"
                .into(),
        )
        .into()),
    }
}

/// Options of the demo.
#[derive(Clone, Copy)]
pub struct DemoArgs<'a> {
    pub output: &'a Path,
    pub config: Option<&'a Path>,
    pub seed: Option<u64>,
    /// The lab to start from.
    pub preset: Preset,
    /// Fit the coil models with placement refinement (`fit-model --refine-placements`).
    pub refine_placements: bool,
    /// Print nothing (`demo --compare-presets` prints its own table).
    pub quiet: bool,
    /// With it, refine the fluxgate's elements too (`--refine-sensor`; writes `sensor.tsv`).
    pub refine_sensor: bool,
    /// Also self-calibrate the OPM array and draw `fig8_selfcal` (`demo --self-calibrate`).
    pub self_calibrate: bool,
}

/// A channel whose estimate the demo uses: `ok`, or `poor-fit` with a finite estimate. On the
/// paper-realistic lab the OPM residuals are dominated by errors no coil model carries (the DAC's
/// coarse currents at 0.5 nT, the cross-axis projection), so a better model (a smaller model-error
/// estimate: placement and sensor refinement) turns more channels `poor-fit`; counting only `ok` ones
/// would compare the presets and the refinements over different channels.
pub(crate) fn usable(r: &ChannelResult) -> bool {
    r.status == Status::Ok
        || (r.status == Status::PoorFit
            && r.position.iter().all(|x| x.is_finite())
            && r.gain().is_finite())
}
