//! `coilcal simulate`: a simulated lab (the paper's, or the head-mounted array's with `--preset halo`)
//! written as a dataset folder in the FORMATS.md layout.

use std::path::{Path, PathBuf};

use anyhow::Result;
use coilcal::io;
use coilcal_sim::halo::{HaloConfig, HaloLab};
use coilcal_sim::paper::{PaperConfig, Preset};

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
    let done = simulate(
        args.preset,
        args.config.as_deref(),
        args.seed,
        args.excitations.as_deref(),
        args.motion,
        &args.output,
    )?;
    done.print_report();
    Ok(())
}

/// What [`simulate`] wrote, and its report.
#[derive(Debug, Clone)]
pub struct Simulated {
    /// The dataset folder.
    pub folder: PathBuf,
    /// Every file written, as staged (the folder joined with each file's name), in the order staged.
    pub paths: Vec<PathBuf>,
    /// The lab's random seed.
    pub seed: u64,
    /// The lines `coilcal simulate` prints.
    pub report: Vec<String>,
}

impl Simulated {
    /// Prints the report as `coilcal simulate` does.
    pub fn print_report(&self) {
        for line in &self.report {
            crate::out!("{line}");
        }
    }
}

/// The `simulate` subcommand without its report: simulates the lab of `preset` (with the TOML
/// `config`, the `seed`, the responses to `excitations` and the `motion` recording, as their options
/// say) and writes the dataset folder `output`, the whole of it or nothing.
pub fn simulate(
    preset: PresetArg,
    config: Option<&Path>,
    seed: Option<u64>,
    excitations: Option<&Path>,
    motion: bool,
    output: &Path,
) -> Result<Simulated> {
    match (preset.paper(), config, excitations, motion) {
        (Some(preset), config, excitations, motion) => {
            simulate_paper(preset, config, seed, excitations, motion, output)
        }
        (None, None, None, false) => stage_halo(seed, output),
        (None, _, _, _) => Err(UsageError(
            "--preset halo takes no --config, --excitations or --motion (its coils are driven one at a time)"
                .into(),
        )
        .into()),
    }
}

/// The paths staged in `tx` (the files a commit writes and any stale ones it removes: the callers keep
/// those that exist after the commit).
fn written(tx: &io::Outputs) -> Vec<PathBuf> {
    tx.paths().map(Path::to_path_buf).collect()
}

fn simulate_paper(
    preset: coilcal_sim::paper::Preset,
    config: Option<&Path>,
    seed: Option<u64>,
    excitations: Option<&Path>,
    motion: bool,
    output: &Path,
) -> Result<Simulated> {
    let inputs: Vec<&Path> = config.into_iter().chain(excitations).collect();
    check_dataset_folder(output, &inputs)?;
    let config = load_preset_config(preset, config, seed)?;
    let exc = excitations.map(io::read_excitations).transpose()?;
    let lab = coilcal_sim::paper::PaperLab::new(&config)?;
    // The whole dataset or nothing: a failure part-way leaves an old dataset as it was.
    let mut tx = io::Outputs::new();
    tx.create_folder(output)?;
    lab.stage_dataset(&mut tx, output, exc.as_ref())?;
    let recordings = output.join("recordings");
    tx.create_folder(&recordings)?;
    let written_recordings =
        coilcal_sim::recording::stage_recordings(&mut tx, &recordings, &lab, exc.as_ref(), motion)?;
    let mut paths = written(&tx);
    commit(tx, &inputs)?;
    paths.retain(|p| p.exists());
    let report = vec![
        format!(
            "simulated the paper's lab (seed {}): {} coils, {} mapping readings, {} OPM and {} fluxgate channels, {} phantom dipoles",
            config.seed,
            lab.coils.names.len(),
            lab.mapping.positions.len(),
            lab.opm.len(),
            lab.fluxgate.len(),
            lab.phantom.len()
        ),
        format!(
            "raw recordings (NAME.npy + NAME.json, {} Hz) in {}: {}{}",
            config.recording.sampling_frequency,
            recordings.display(),
            written_recordings.join(", "),
            if motion { " (+ trajectory.tsv)" } else { "" }
        ),
        format!("wrote the dataset to {}", output.display()),
    ];
    Ok(Simulated {
        folder: output.to_path_buf(),
        paths,
        seed: config.seed,
        report,
    })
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
    stage_halo(seed, output)?.print_report();
    Ok(())
}

fn stage_halo(seed: Option<u64>, output: &Path) -> Result<Simulated> {
    check_dataset_folder(output, &[])?;
    let lab = HaloLab::new(halo_config(seed))?;
    let mut tx = io::Outputs::new();
    tx.create_folder(output)?;
    lab.stage_dataset(&mut tx, output)?;
    let mut paths = written(&tx);
    commit(tx, &[])?;
    paths.retain(|p| p.exists());
    let report = vec![
        format!(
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
        ),
        format!("wrote the dataset to {}", output.display()),
    ];
    Ok(Simulated {
        folder: output.to_path_buf(),
        paths,
        seed: lab.config.seed,
        report,
    })
}
