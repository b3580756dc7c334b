//! `coilcal simulate`: a simulated lab (the paper's, or the head-mounted array's with `--preset halo`)
//! written as a dataset folder in the FORMATS.md layout.

use std::path::{Path, PathBuf};

use anyhow::Result;
use coilcal::io;
use coilcal::sim::halo::{HaloConfig, HaloLab};
use coilcal::sim::paper::{PaperConfig, Preset};

use super::options::PresetArg;
use crate::common::{check_dataset_folder, commit, UsageError};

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
    match (args.preset.paper(), &args.config, &args.excitations, args.motion) {
        (Some(preset), config, excitations, motion) => simulate(
            preset,
            config.as_deref(),
            args.seed,
            excitations.as_deref(),
            motion,
            &args.output,
        ),
        (None, None, None, false) => simulate_halo(args.seed, &args.output),
        (None, _, _, _) => Err(UsageError(
            "--preset halo takes no --config, --excitations or --motion (its coils are driven one at a time)"
                .into(),
        )
        .into()),
    }
}

fn simulate(
    preset: coilcal::sim::paper::Preset,
    config: Option<&Path>,
    seed: Option<u64>,
    excitations: Option<&Path>,
    motion: bool,
    output: &Path,
) -> Result<()> {
    let inputs: Vec<&Path> = config.into_iter().chain(excitations).collect();
    check_dataset_folder(output, &inputs)?;
    let config = load_preset_config(preset, config, seed)?;
    let exc = excitations.map(io::read_excitations).transpose()?;
    let lab = coilcal::sim::paper::PaperLab::new(&config)?;
    // The whole dataset or nothing: a failure part-way leaves an old dataset as it was.
    let mut tx = io::Outputs::new();
    tx.create_folder(output)?;
    lab.stage_dataset(&mut tx, output, exc.as_ref())?;
    let recordings = output.join("recordings");
    tx.create_folder(&recordings)?;
    let written = coilcal::sim::recording::stage_recordings(
        &mut tx,
        &recordings,
        &lab,
        exc.as_ref(),
        motion,
    )?;
    commit(tx, &inputs)?;
    crate::out!(
        "simulated the paper's lab (seed {}): {} coils, {} mapping readings, {} OPM and {} fluxgate channels, {} phantom dipoles",
        config.seed,
        lab.coils.names.len(),
        lab.mapping.positions.len(),
        lab.opm.len(),
        lab.fluxgate.len(),
        lab.phantom.len()
    );
    crate::out!(
        "raw recordings (NAME.npy + NAME.json, {} Hz) in {}: {}{}",
        config.recording.sampling_frequency,
        recordings.display(),
        written.join(", "),
        if motion { " (+ trajectory.tsv)" } else { "" }
    );
    crate::out!("wrote the dataset to {}", output.display());
    Ok(())
}

/// The lab's configuration from `--config` (TOML; keys it leaves out take the paper preset's
/// values) or from `preset`, with `--seed` applied.
pub fn load_preset_config(
    preset: Preset,
    config: Option<&Path>,
    seed: Option<u64>,
) -> Result<PaperConfig> {
    let mut c = match config {
        Some(p) => {
            if preset != Preset::Paper {
                return Err(UsageError(format!(
                    "--config {} and --preset {preset:?} together: the keys a configuration file leaves out \
                     take the `paper` preset's values; start from the config.toml of a dataset simulated with \
                     that preset instead (it lists every key)",
                    p.display()
                ))
                .into());
            }
            PaperConfig::from_toml_file(p)?
        }
        None => PaperConfig::preset(preset),
    };
    if let Some(s) = seed {
        c.seed = s;
    }
    Ok(c)
}

pub fn halo_config(seed: Option<u64>) -> HaloConfig {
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
