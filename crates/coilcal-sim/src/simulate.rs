//! The `simulate` job: a simulated lab (the paper's, or the head-mounted array's) written as a dataset
//! folder in the FORMATS.md layout, the whole of it or nothing.
//!
//! [`run`] takes the [`Options`] (the lab's [`Preset`], a configuration file, the seed, excitations
//! whose responses to simulate, the moving-array recording) and the folder, and gives what it wrote
//! ([`Simulated`]). Its refusals are typed ([`Refused`]): a front-end that names its own flags or
//! keywords matches on the variant; no text here names one. The job has no warnings.
//!
//! # Examples
//!
//! ```
//! use coilcal_sim::simulate::{self, Options, Preset};
//!
//! let dir = std::env::temp_dir().join(format!("coilcal-simulate-doc-{}", std::process::id()));
//! let options = Options { preset: Preset::Halo, seed: Some(7), ..Options::default() };
//! let done = simulate::run(&dir, &options)?;
//! assert_eq!(done.seed, 7);
//! assert!(done.paths.contains(&dir.join("mapping.tsv")));
//! for line in done.report() {
//!     println!("{line}");
//! }
//! # std::fs::remove_dir_all(&dir).unwrap();
//! # Ok::<(), simulate::Error>(())
//! ```

use std::path::{Path, PathBuf};

use coilcal::error::FileError;
use coilcal::io::{self, Outputs};
use coilcal::jobs::{UnknownWord, Words};

use crate::halo::{HaloConfig, HaloLab};
use crate::paper::{self, PaperConfig, PaperLab};
use crate::recording;

/// The lab to simulate.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Preset {
    /// The experiment of Iivanainen et al. 2022 ([`paper::Preset::Paper`]).
    #[default]
    Paper,
    /// The paper's lab with the error sources the paper names at the sizes it gives or implies
    /// ([`paper::Preset::PaperRealistic`]).
    PaperRealistic,
    /// A head-mounted array of small loops around an OPM array ([`crate::halo`]).
    Halo,
}

impl Preset {
    /// The paper lab's preset, or `None` for the head-mounted array (a lab of its own).
    pub fn paper(self) -> Option<paper::Preset> {
        match self {
            Preset::Paper => Some(paper::Preset::Paper),
            Preset::PaperRealistic => Some(paper::Preset::PaperRealistic),
            Preset::Halo => None,
        }
    }
}

impl From<paper::Preset> for Preset {
    fn from(p: paper::Preset) -> Self {
        match p {
            paper::Preset::Paper => Preset::Paper,
            paper::Preset::PaperRealistic => Preset::PaperRealistic,
        }
    }
}

impl Words for Preset {
    const WHAT: &'static str = "preset";
    const WORDS: &'static [(&'static str, Self, &'static str)] = &[
        (
            "paper",
            Preset::Paper,
            "The experiment of Iivanainen et al. 2022.",
        ),
        (
            "paper-realistic",
            Preset::PaperRealistic,
            "The same lab with the error sources the paper names at the sizes it gives or implies.",
        ),
        (
            "halo",
            Preset::Halo,
            "A head-mounted array of 24 small loops around an OPM array 3-5 cm away (HALO-like).",
        ),
    ];
}

impl std::str::FromStr for Preset {
    type Err = UnknownWord;
    fn from_str(s: &str) -> Result<Self, UnknownWord> {
        Preset::from_word(s)
    }
}

impl std::fmt::Display for Preset {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.word())
    }
}

/// The options of [`run`].
#[derive(Clone, Copy, Debug, Default)]
pub struct Options<'a> {
    /// The lab.
    pub preset: Preset,
    /// The paper lab's configuration (TOML); every key it leaves out takes the [`Preset::Paper`]
    /// preset's value, so it goes with that preset only. The head-mounted array takes none.
    pub config: Option<&'a Path>,
    /// The random seed, over the configuration's (the preset's: 2022).
    pub seed: Option<u64>,
    /// Also simulate the paper lab's responses to these excitations (an excitations table).
    pub excitations: Option<&'a Path>,
    /// Also write the paper lab's moving-array recording, `recordings/motion.npy` (every coil driven
    /// at its own frequency), and its true pose, `recordings/trajectory.tsv`.
    pub motion: bool,
}

impl Options<'_> {
    /// The files the job reads: the configuration, then the excitations.
    pub fn inputs(&self) -> Vec<&Path> {
        self.config.into_iter().chain(self.excitations).collect()
    }
}

/// What [`run`] wrote.
#[derive(Clone, Debug)]
pub struct Simulated {
    /// The dataset folder.
    pub folder: PathBuf,
    /// Every file written (the folder joined with each file's name), in the order written.
    pub paths: Vec<PathBuf>,
    /// The lab's random seed.
    pub seed: u64,
    /// What the lab holds.
    pub lab: Summary,
}

/// What a simulated lab holds, for the report.
#[derive(Clone, Debug)]
pub enum Summary {
    /// The paper's lab.
    Paper {
        /// Number of coils.
        coils: usize,
        /// Number of readings of the fluxgate mapping.
        mapping_readings: usize,
        /// Number of OPM channels.
        opm: usize,
        /// Number of fluxgate validation channels.
        fluxgate: usize,
        /// Number of phantom dipoles.
        phantom: usize,
        /// Sampling frequency of the raw recordings (Hz).
        sampling_frequency: f64,
        /// The folder of the raw recordings.
        recordings: PathBuf,
        /// The names of the raw recordings written, in order.
        written_recordings: Vec<String>,
        /// Whether the moving-array recording and its trajectory were written.
        motion: bool,
    },
    /// The head-mounted array.
    Halo {
        /// The helmet's configuration.
        config: HaloConfig,
        /// Number of OPM channels.
        channels: usize,
        /// Number of readings of the fluxgate mapping.
        mapping_readings: usize,
    },
}

impl Simulated {
    /// The report of the simulation, one line each: the lab, the recordings, the folder.
    pub fn report(&self) -> Vec<String> {
        let mut lines = match &self.lab {
            Summary::Paper {
                coils,
                mapping_readings,
                opm,
                fluxgate,
                phantom,
                sampling_frequency,
                recordings,
                written_recordings,
                motion,
            } => vec![
                format!(
                    "simulated the paper's lab (seed {}): {coils} coils, {mapping_readings} mapping readings, {opm} OPM and {fluxgate} fluxgate channels, {phantom} phantom dipoles",
                    self.seed,
                ),
                format!(
                    "raw recordings (NAME.npy + NAME.json, {sampling_frequency} Hz) in {}: {}{}",
                    recordings.display(),
                    written_recordings.join(", "),
                    if *motion { " (+ trajectory.tsv)" } else { "" }
                ),
            ],
            Summary::Halo {
                config,
                channels,
                mapping_readings,
            } => vec![format!(
                "simulated a head-mounted coil array (seed {}): {} loops of {} mm radius and {} turns on a {} mm helmet, \
                 built with {} mm / {} deg / {} % errors; {channels} OPM channels {}-{} mm inside; {mapping_readings} fluxgate mapping readings",
                self.seed,
                config.coils,
                config.loop_radius * 1e3,
                config.turns,
                config.helmet_radius * 1e3,
                config.position_error * 1e3,
                config.angle_error.to_degrees(),
                config.moment_error * 100.0,
                config.sensor_depth.0 * 1e3,
                config.sensor_depth.1 * 1e3,
            )],
        };
        lines.push(format!("wrote the dataset to {}", self.folder.display()));
        lines
    }
}

/// Why [`run`] refused its options or its folder, before writing anything.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum Refused {
    /// The head-mounted array with a configuration, excitations or the moving-array recording,
    /// which only the paper's lab takes.
    #[error(
        "the head-mounted array takes no configuration, excitations or moving-array recording (its coils \
         are driven one at a time)"
    )]
    HaloTakesNoPaperOptions,
    /// A configuration file with a preset other than [`Preset::Paper`]: the keys the file
    /// leaves out would take the paper preset's values, not this one's.
    #[error(
        "the configuration {} and the `{preset}` preset together: the keys a configuration file leaves out \
         take the `paper` preset's values; start from the config.toml of a dataset simulated with that \
         preset instead (it lists every key)",
        config.display()
    )]
    ConfigWithPreset {
        /// The configuration file.
        config: PathBuf,
        /// The preset.
        preset: Preset,
    },
    /// The output folder is one of the inputs.
    #[error(
        "the output folder {} is the input {}: choose another output folder",
        folder.display(),
        input.display()
    )]
    FolderIsInput {
        /// The folder.
        folder: PathBuf,
        /// The input it is.
        input: PathBuf,
    },
    /// The output folder is a file.
    #[error(
        "the output {} is a file, not a folder: choose a folder to write into",
        folder.display()
    )]
    FolderIsFile {
        /// The folder.
        folder: PathBuf,
    },
    /// A file of the dataset is one of the inputs (a configuration inside the folder, say).
    #[error(
        "the output {} is also an input{}; coilcal never overwrites its inputs: choose another output path",
        output.display(),
        if output == input { String::new() } else { format!(" (the same file as {})", input.display()) }
    )]
    OutputIsInput {
        /// The file of the dataset.
        output: PathBuf,
        /// The input it is.
        input: PathBuf,
    },
}

/// An error of [`run`]: a refusal, or the lab's (reading its inputs, building it, writing it).
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The options or the folder refused, before anything was read or written.
    #[error(transparent)]
    Refused(#[from] Refused),
    /// Reading an input, building the lab or writing the dataset failed.
    #[error(transparent)]
    Lab(#[from] coilcal::Error),
}

impl From<FileError> for Error {
    fn from(e: FileError) -> Self {
        Error::Lab(e.into())
    }
}

/// Refuses, before any work, an output folder that is an input or a file. That no file of the
/// dataset is an input (e.g. a configuration inside the folder it would overwrite) is checked on
/// every staged file before the commit.
///
/// # Errors
/// [`Refused::FolderIsInput`], [`Refused::FolderIsFile`].
pub fn check_folder(folder: &Path, inputs: &[&Path]) -> Result<(), Refused> {
    if let Some(input) = inputs.iter().find(|i| io::same_file(folder, i)) {
        return Err(Refused::FolderIsInput {
            folder: folder.to_path_buf(),
            input: input.to_path_buf(),
        });
    }
    if folder.exists() && !folder.is_dir() {
        return Err(Refused::FolderIsFile {
            folder: folder.to_path_buf(),
        });
    }
    Ok(())
}

/// The paper lab's configuration: the TOML file `config` (the keys it leaves out take the
/// [`paper::Preset::Paper`] preset's values) or `preset`'s, with `seed` over its own.
///
/// # Errors
/// [`Refused::ConfigWithPreset`] for a file with another preset; the file's errors.
pub fn paper_config(
    preset: paper::Preset,
    config: Option<&Path>,
    seed: Option<u64>,
) -> Result<PaperConfig, Error> {
    let mut c = match config {
        Some(p) => {
            if preset != paper::Preset::Paper {
                return Err(Refused::ConfigWithPreset {
                    config: p.to_path_buf(),
                    preset: preset.into(),
                }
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

/// The head-mounted array's configuration, with `seed` over its own.
pub fn halo_config(seed: Option<u64>) -> HaloConfig {
    let mut c = HaloConfig::default();
    if let Some(s) = seed {
        c.seed = s;
    }
    c
}

/// Simulates the lab of `options` and writes its dataset into the folder `output` (created when
/// missing), the whole of it or nothing: a failure part-way leaves an old dataset as it was.
///
/// # Errors
/// [`Refused`] before anything is read; then the errors of the inputs, of the lab and of writing.
pub fn run(output: &Path, options: &Options<'_>) -> Result<Simulated, Error> {
    match options.preset.paper() {
        Some(preset) => simulate_paper(preset, output, options),
        None if options.config.is_none() && options.excitations.is_none() && !options.motion => {
            simulate_halo(output, options.seed)
        }
        None => Err(Refused::HaloTakesNoPaperOptions.into()),
    }
}

fn simulate_paper(
    preset: paper::Preset,
    output: &Path,
    options: &Options<'_>,
) -> Result<Simulated, Error> {
    let inputs = options.inputs();
    check_folder(output, &inputs)?;
    let config = paper_config(preset, options.config, options.seed)?;
    let exc = options.excitations.map(io::read_excitations).transpose()?;
    let lab = PaperLab::new(&config)?;
    let mut tx = Outputs::new();
    tx.create_folder(output)?;
    lab.stage_dataset(&mut tx, output, exc.as_ref())?;
    let recordings = output.join("recordings");
    tx.create_folder(&recordings)?;
    let written_recordings =
        recording::stage_recordings(&mut tx, &recordings, &lab, exc.as_ref(), options.motion)?;
    let paths = commit(tx, &inputs)?;
    Ok(Simulated {
        folder: output.to_path_buf(),
        paths,
        seed: config.seed,
        lab: Summary::Paper {
            coils: lab.coils.names.len(),
            mapping_readings: lab.mapping.positions.len(),
            opm: lab.opm.len(),
            fluxgate: lab.fluxgate.len(),
            phantom: lab.phantom.len(),
            sampling_frequency: config.recording.sampling_frequency,
            recordings,
            written_recordings,
            motion: options.motion,
        },
    })
}

fn simulate_halo(output: &Path, seed: Option<u64>) -> Result<Simulated, Error> {
    check_folder(output, &[])?;
    let lab = HaloLab::new(halo_config(seed))?;
    let mut tx = Outputs::new();
    tx.create_folder(output)?;
    lab.stage_dataset(&mut tx, output)?;
    let paths = commit(tx, &[])?;
    Ok(Simulated {
        folder: output.to_path_buf(),
        paths,
        seed: lab.config.seed,
        lab: Summary::Halo {
            channels: lab.channels.len(),
            mapping_readings: lab.mapping.positions.len(),
            config: lab.config,
        },
    })
}

/// Commits the files staged in `tx`, after checking that none of them (nor a stale file it removes)
/// is one of the `inputs`; gives the files that exist after the commit, in the order staged.
fn commit(tx: Outputs, inputs: &[&Path]) -> Result<Vec<PathBuf>, Error> {
    let staged: Vec<PathBuf> = tx.paths().map(Path::to_path_buf).collect();
    for output in &staged {
        if let Some(input) = inputs.iter().find(|i| io::same_file(output, i)) {
            return Err(Refused::OutputIsInput {
                output: output.clone(),
                input: input.to_path_buf(),
            }
            .into());
        }
    }
    tx.commit()?;
    Ok(staged.into_iter().filter(|p| p.exists()).collect())
}
