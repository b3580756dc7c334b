//! `coilcal`: calibrate and localize magnetometers with electromagnetic coils.
//!
//! Glue only: parse arguments, call the library, print reports, map errors to exit codes
//! (0 success, 1 a computation that failed, 2 bad input or options).

mod cmd;
mod commands;
mod common;
mod demo;
mod figures;
mod html;
mod report;

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand, ValueEnum};

/// Calibrate and localize magnetic-field sensors with electromagnetic coils (Iivanainen et al., Sensors 2022).
#[derive(Parser, Debug)]
#[command(name = "coilcal", version, long_about = None)]
struct Cli {
    /// Skip the checks that positions are in metres and coil fields in T/A.
    #[arg(long, global = true)]
    no_unit_check: bool,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Write the VSH basis fields at given points (bfieldtools "energy" convention, R = 1 m).
    Basis {
        /// Points table with columns x y z (m, relative to the expansion origin).
        #[arg(long)]
        points: PathBuf,
        /// Highest degree l (1 to 60).
        #[arg(long, value_parser = degree_parser())]
        lmax: usize,
        /// Output table (x y z l m Bx By Bz).
        #[arg(short, long)]
        output: PathBuf,
    },
    /// Fit VSH models of every coil to a reference-magnetometer mapping (Eq. 4).
    FitModel {
        /// The mapping (mapping.tsv).
        mapping: PathBuf,
        /// Highest degree, or `auto` to choose it by cross-validation over placements.
        #[arg(long, default_value = "5")]
        lmax: String,
        /// Largest degree tried by `--lmax auto` (1 to 60).
        #[arg(long, default_value_t = 10, value_parser = degree_parser())]
        max_lmax: usize,
        /// Number of cross-validation folds for `--lmax auto` (at least 2; at most one per placement).
        #[arg(long, default_value_t = 10, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(2..))]
        folds: usize,
        /// Expansion origin x,y,z (m); default: the mean of the reading positions.
        #[arg(long, value_parser = parse_vec3)]
        origin: Option<[f64; 3]>,
        /// Refuse a model whose cross-validated nRMSE (readings held out by placement) exceeds this
        /// fraction for any coil: the error to expect away from the mapped points.
        #[arg(long, default_value_t = 0.05, value_parser = non_negative)]
        max_model_nrmse: f64,
        /// Estimate each placement's pose error (3 translations, 3 rotations) jointly with the
        /// coefficients; needs the mapping's `placement` column.
        #[arg(long)]
        refine_placements: bool,
        /// Prior sd of a placement's correction, per axis: `POSITION,ANGLE` with units, e.g. `1mm,1deg`.
        #[arg(long, default_value = "1mm,1deg", value_parser = cmd::refine::parse_pose_prior, requires = "refine_placements")]
        pose_prior: (f64, f64),
        /// Hold this placement at its nominal pose (the gauge); default: mean correction zero.
        #[arg(long, requires = "refine_placements")]
        reference_placement: Option<String>,
        /// Write the pose corrections, one row per placement (placements.tsv, FORMATS.md).
        #[arg(long, requires = "refine_placements")]
        placements_output: Option<PathBuf>,
        /// Also estimate the reference magnetometer's own element offsets, axis tilts and relative
        /// gains (the same probe, readings in the same order, in every placement).
        #[arg(long, requires = "refine_placements")]
        refine_sensor: bool,
        /// Prior sd of an element's correction: `POSITION,ANGLE,GAIN`, e.g. `1mm,1deg,1%`.
        #[arg(long, default_value = "1mm,1deg,1%", value_parser = cmd::refine::parse_sensor_prior, requires = "refine_sensor")]
        sensor_prior: coilcal::model::refine::SensorPrior,
        /// Write the element corrections, one row per element (sensor.tsv, FORMATS.md).
        #[arg(long, requires = "refine_sensor")]
        sensor_output: Option<PathBuf>,
        /// Output model (model.json).
        #[arg(short, long)]
        output: PathBuf,
    },
    /// Design coil currents for homogeneous and gradient fields (Eq. 7).
    Currents {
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
    },
    /// Estimate gain, position and orientation of every channel (Eqs. 5-6, then Eq. 2).
    Calibrate {
        /// The coil models (model.json).
        #[arg(long)]
        model: PathBuf,
        /// Channel responses (responses.tsv; responses_sd.tsv beside it is used when present).
        #[arg(long)]
        responses: PathBuf,
        /// Named current patterns the responses refer to (excitations.tsv).
        #[arg(long)]
        excitations: Option<PathBuf>,
        /// Channel metadata: sensors, nominal geometry, exclusions (channels.tsv).
        #[arg(long)]
        channels: Option<PathBuf>,
        /// Fit channels of one sensor independently instead of with a shared position.
        #[arg(long)]
        separate: bool,
        /// How far to go.
        #[arg(long, value_enum, default_value_t = StageArg::Full)]
        stage: StageArg,
        /// Which responses the full fit uses: per sensor, every response where the designed responses
        /// are what the single coils predict and the single coils alone where they are not (`auto`,
        /// the default; the test needs the responses' sd and the models' error estimate, else every
        /// response; every response too with --designed-tilt on|auto); every response
        /// (`all`); or the single coils only (`single-coils`, the paper's step 4; the designed
        /// excitations then give only the start). The single coils keep the designed sessions' own
        /// errors (DAC of small currents, drift, an OPM's cross-axis tilt that differs between
        /// sessions) out of the final estimate.
        #[arg(long, value_enum, default_value_t = FinalFitArg::Auto)]
        final_fit: FinalFitArg,
        /// Read each channel's designed-excitation responses along its gain plus a fitted tilt (2
        /// parameters per channel): the designed excitations' session may tilt a sensor's effective
        /// axis (an OPM's cross-axis projection in the residual field). `auto`: only where an F-test
        /// says the tilt reduces the residual significantly. The gains and axes reported are the
        /// single-coil session's. With the default --final-fit auto, every response is fitted (the
        /// tilt needs the designed ones).
        #[arg(long, value_enum, default_value_t = DesignedTiltArg::Off)]
        designed_tilt: DesignedTiltArg,
        /// With --designed-tilt on|auto: a change of the designed responses' gain too (3 parameters
        /// per channel: their reading vector is free).
        #[arg(long)]
        tilt_gain: bool,
        /// Refuse coil models whose error is above this nRMSE (fraction): the cross-validated error
        /// (placements held out) where model.json has one, else the in-sample fit error.
        #[arg(long, default_value_t = 0.05, value_parser = non_negative)]
        max_model_nrmse: f64,
        /// Keep every excitation: no search for broken ones, no check of the designed excitations
        /// against the single-coil responses.
        #[arg(long)]
        keep_all_excitations: bool,
        /// Most excitations left out as broken.
        #[arg(long, default_value_t = 3, value_name = "N")]
        max_excluded: usize,
        /// Also write the result as positions.tsv for MNE-Python (name Px Py Pz Ox Oy Oz).
        #[arg(long)]
        positions: Option<PathBuf>,
        /// Also write how each channel's final fit was made (fit.tsv, docs/FORMATS.md): the responses
        /// it used (--final-fit) and its designed excitations' tilt (--designed-tilt), with why.
        #[arg(long, value_name = "FIT_TSV")]
        fit_output: Option<PathBuf>,
        /// Estimate one scale of each coil's current per session (channels.tsv `session`; default one
        /// session) jointly with every sensor: coil-current drift and DAC errors that no coil model knows.
        #[arg(long)]
        coil_scales: bool,
        /// With --coil-scales: Gaussian prior on log s, as a fraction or in % (e.g. 1%), or `none`.
        #[arg(long, default_value = "1%", value_name = "SD", value_parser = cmd::scales::parse_scale_prior, requires = "coil_scales")]
        scale_prior: cmd::scales::ScalePrior,
        /// With --coil-scales: the scales of the designed excitations' currents: one per coil in each
        /// designed excitation, one per coil shared by a session's designed excitations, or none.
        #[arg(long, value_enum, default_value_t = cmd::scales::DesignedArg::PerExcitation, requires = "coil_scales")]
        designed_scales: cmd::scales::DesignedArg,
        /// With --coil-scales: the standard deviation of a realised coil current about its set value,
        /// with a unit (A, mA, uA: e.g. 9uA), e.g. the DAC's LSB/√12 (0A: an exact DAC); holds the
        /// large currents' own scales near their coil's and frees the small ones. Without --drives it
        /// sizes the designed excitations' currents only, taken as driven as excitations.tsv gives them.
        /// Default: not known.
        #[arg(long, value_name = "SD", value_parser = cmd::scales::parse_current_sd, requires = "coil_scales")]
        current_sd: Option<f64>,
        /// With --current-sd: the recordings the responses came from (their JSON sidecars, or the .npy
        /// files beside them; `coilcal lockin`'s inputs): each excitation's drive amplitude refers
        /// --current-sd to its currents, so that every excitation, each single coil too, gets its own
        /// realisation error (SD / amplitude).
        #[arg(long, value_name = "RECORDING", num_args = 1.., requires = "current_sd")]
        drives: Vec<PathBuf>,
        /// With --coil-scales: write the estimated scales (scales.tsv).
        #[arg(long, requires = "coil_scales")]
        scales_output: Option<PathBuf>,
        /// Output (calibration.tsv).
        #[arg(short, long)]
        output: PathBuf,
    },
    /// Estimate the coils' fields and every channel's gain, position and orientation together from the
    /// responses of all channels to all coils, with a few reference channels of known geometry.
    SelfCalibrate(cmd::self_calibrate::SelfCalibrateArgs),
    /// Predicted accuracy (Cramér–Rao) of every channel before measuring, for a coil model, a drive
    /// and a noise level; identifiability; `--suggest` ranks components or coils to add.
    Design {
        /// The coil models (model.json).
        #[arg(long)]
        model: PathBuf,
        /// The geometry: channels.tsv or calibration.tsv (channel, sensor, x y z nx ny nz, gain optional).
        #[arg(long)]
        channels: Option<PathBuf>,
        /// Instead of --channels: triaxial sensors on a cubic grid of this spacing (m) over the mapped ball.
        #[arg(long)]
        grid: Option<f64>,
        /// Designed excitations, used at their currents as given (excitations.tsv).
        #[arg(long)]
        excitations: Option<PathBuf>,
        /// Evaluate the single-coil peak over this mapping's points instead of the reference sphere.
        #[arg(long)]
        mapping: Option<PathBuf>,
        /// White field noise on every response (T, one-sigma).
        #[arg(long)]
        noise: f64,
        /// Every single coil is driven so that its largest field over the mapped volume is this (T).
        #[arg(long)]
        peak: f64,
        /// Rank the pure VSH components (l, m) that would most reduce the worst predicted sd_pos.
        #[arg(long)]
        suggest: bool,
        /// Rank the coils of this model (same origin) instead of the VSH components (implies --suggest).
        #[arg(long)]
        candidates: Option<PathBuf>,
        /// Output (design.tsv); the figure NAME_sd_pos.png/.svg is written beside it.
        #[arg(short, long)]
        output: PathBuf,
    },
    /// Choose N mapping placements that determine the coil models best (greedy D- or A-optimal).
    DesignMapping {
        /// Candidate placements: a points table (x y z; a triaxial reading at each) or a table of
        /// readings with nx ny nz (and placement) such as mapping.tsv.
        #[arg(long)]
        candidates: Option<PathBuf>,
        /// Instead of --candidates: triaxial placements on a cubic grid of this spacing (m).
        #[arg(long)]
        grid: Option<f64>,
        /// Radius of the grid's ball (m).
        #[arg(long)]
        radius: Option<f64>,
        /// Centre of the grid's ball x,y,z (m); default the origin.
        #[arg(long, value_parser = parse_vec3, allow_hyphen_values = true)]
        centre: Option<[f64; 3]>,
        /// Highest VSH degree of the models to be fitted.
        #[arg(long, default_value_t = 5)]
        lmax: usize,
        /// Number of placements to choose.
        #[arg(long)]
        count: usize,
        /// A-optimal: smallest summed coefficient variance, i.e. the model's field variance over the
        /// mapped ball; D-optimal: largest det of the information.
        #[arg(long, value_enum, default_value_t = CriterionArg::A)]
        criterion: CriterionArg,
        /// Expansion origin x,y,z (m); default the mean of the candidate readings.
        #[arg(long, value_parser = parse_vec3, allow_hyphen_values = true)]
        origin: Option<[f64; 3]>,
        /// Output (design_mapping.tsv).
        #[arg(short, long)]
        output: PathBuf,
    },
    /// Localize magnetic dipoles (phantom coils) with a calibrated or nominal array geometry.
    Localize {
        /// Sensor geometry: calibration.tsv, or channels.tsv with its nominal geometry (needs --gain).
        #[arg(long)]
        sensors: PathBuf,
        /// Phantom data: one row per channel, one column per source (V).
        #[arg(long)]
        phantom: PathBuf,
        /// Gain for every channel (V/T); required with channels.tsv, overrides calibrated gains.
        #[arg(long)]
        gain: Option<f64>,
        /// Report a source as not localized when its goodness of fit is below this (0..1).
        #[arg(long, default_value_t = 0.0)]
        min_gof: f64,
        /// Channels to leave out, comma-separated.
        #[arg(long, value_delimiter = ',')]
        exclude: Vec<String>,
        /// Search box xmin,ymin,zmin,xmax,ymax,zmax (m): it bounds the result, not only the grid (a
        /// fit on its boundary gets status region-boundary); default: the sensors' bounding box
        /// grown by 5 cm.
        #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
        region: Option<Vec<f64>>,
        /// Which of two candidates that fit equally well (a dipole and its mirror image through the
        /// array) to report: `head` (the concave side of the array, where the centre of the sphere
        /// fitted to the sensors is), `away` (the convex side), `best-fit` (the larger gof, however
        /// small the difference), or a direction X,Y,Z (the candidate farthest along it).
        #[arg(long, default_value = "head", value_parser = parse_side, allow_hyphen_values = true)]
        side: coilcal::dipole::Side,
        /// Refit without the worst channel while its residual exceeds K times the RMS residual.
        #[arg(long, value_name = "K")]
        reject_outliers: Option<f64>,
        /// Output (dipoles.tsv).
        #[arg(short, long)]
        output: PathBuf,
    },
    /// Position, orientation and gain errors of an estimate against a reference (calibration,
    /// channels or dipole tables), optionally after Umeyama alignment.
    Compare {
        /// The estimate.
        estimated: PathBuf,
        /// The reference.
        reference: PathBuf,
        /// Align the estimate to the reference first.
        #[arg(long, value_enum, default_value_t = AlignArg::None)]
        align: AlignArg,
        /// Also write the per-record errors (SI units).
        #[arg(short, long)]
        output: Option<PathBuf>,
    },
    /// Response amplitudes from a raw recording (NAME.npy + NAME.json) by lock-in detection.
    Lockin {
        /// The recording: NAME.npy (channels x samples), with NAME.json beside it.
        recording: PathBuf,
        /// Mains frequency to fit and remove (Hz), or `none`.
        #[arg(long, default_value = "50")]
        line_frequency: String,
        /// Mains harmonics to fit (1 = the fundamental only; 0 to 1000).
        #[arg(long, default_value_t = 3, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(0..=coilcal::lockin::MAX_HARMONICS as u64))]
        harmonics: usize,
        /// Accept drives at the line frequency or a fitted harmonic: their responses then include the
        /// mains pickup (by default such a recording is refused).
        #[arg(long)]
        allow_line_collision: bool,
        /// Do not fit a linear drift.
        #[arg(long)]
        no_slope: bool,
        /// Fit each drive's amplitude slope (t·sin, t·cos about the window's centre), so that a
        /// response that changes across the window (a moving array) does not leak into the other
        /// drives; the response is then the one at the window's centre. `auto`: in windows where
        /// several drives are on together (multiplexed) only.
        #[arg(long, value_enum, default_value_t = AmplitudeSlopeArg::Auto)]
        amplitude_slope: AmplitudeSlopeArg,
        /// Set to n/a the responses whose correlation with the drive reference is below this (the
        /// paper used 0.9).
        #[arg(long, value_parser = correlation)]
        min_correlation: Option<f64>,
        /// Output (responses.tsv; responses_sd.tsv and responses_quadrature.tsv beside it).
        #[arg(short, long)]
        output: PathBuf,
    },
    /// Track a moving array from a multiplexed recording (every coil driven at once at its own
    /// frequency): sliding-window lock-in, then an update of every sensor's position and gains per
    /// window from the previous estimate; optionally a rigid head-movement trace.
    Track {
        /// The recording: NAME.npy (channels x samples), with NAME.json beside it.
        recording: PathBuf,
        /// The coil models (model.json); the recording's drives are named after its coils.
        #[arg(long)]
        model: PathBuf,
        /// The array's calibration (calibration.tsv): the start of the tracking.
        #[arg(long)]
        calibration: PathBuf,
        /// Window length (s): at least one cycle of the slowest drive and 1/(frequency spacing).
        #[arg(long, default_value_t = 1.0, value_parser = duration)]
        window: f64,
        /// Step between windows (s).
        #[arg(long, default_value_t = 0.1, value_parser = duration)]
        step: f64,
        /// The update step.
        #[arg(long, value_enum, default_value_t = UpdateArg::Lm)]
        update: UpdateArg,
        /// Motion prior (Kalman filter per sensor).
        #[arg(long, value_enum, default_value_t = PriorArg::None)]
        prior: PriorArg,
        /// Process noise of the prior: m/sqrt(s) (position: random walk) or m/s^1.5 (velocity:
        /// white acceleration).
        #[arg(long, default_value_t = 1e-3, value_parser = non_negative)]
        process_noise: f64,
        /// Random walk of every sensor axis and gain (rad/sqrt(s), relative to the gain).
        #[arg(long, default_value_t = 1e-2, value_parser = non_negative)]
        axis_noise: f64,
        /// False-alarm probability of the per-window residual test: a sensor whose residual is less
        /// likely than this under the lock-in noise and the models' error is `poor-fit`.
        #[arg(long, default_value_t = 1e-3, value_parser = probability)]
        false_alarm: f64,
        /// Also write the rigid head-movement trace of the whole array (head.tsv).
        #[arg(long)]
        rigid: Option<PathBuf>,
        /// Mains frequency to fit and remove (Hz), or `none`.
        #[arg(long, default_value = "50")]
        line_frequency: String,
        /// Mains harmonics to fit (0 to 1000).
        #[arg(long, default_value_t = 3, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(0..=coilcal::lockin::MAX_HARMONICS as u64))]
        harmonics: usize,
        /// Read the recording while it is being written (FORMATS.md), printing each update.
        #[arg(long)]
        follow: bool,
        /// With --follow: stop after this many seconds without new samples.
        #[arg(long, default_value_t = 10.0, value_parser = positive)]
        idle: f64,
        /// Output (track.tsv).
        #[arg(short, long)]
        output: PathBuf,
    },
    /// Run the paper's whole experiment on the simulated lab: models, excitations, fluxgate validation,
    /// OPM calibration, phantom localization; figures and report.html.
    Demo {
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
    },
    /// Refine a geometric coil model (geometry.json) from a mapping: each coil's centre, normal and
    /// turns x area; reports the corrections and the residual before and after.
    FitGeometry {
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
    },
    /// Simulate the paper's lab and write a dataset folder in the FORMATS.md layout.
    Simulate {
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
    },
    /// Export a calibration for MNE-Python: the FIL-OPMEG files mne.io.read_raw_fil reads
    /// (ROOT_positions.tsv, bad channels in ROOT_channels.tsv, ROOT_coordsystem.json) and/or a
    /// fine-calibration file for mne.preprocessing.maxwell_filter.
    Export {
        /// The calibration (calibration.tsv).
        calibration: PathBuf,
        /// FIL recording ROOT (ROOT_meg.bin): writes ROOT_positions.tsv and rewrites the status of
        /// ROOT_channels.tsv when it exists.
        #[arg(long, value_name = "ROOT")]
        fil: Option<PathBuf>,
        /// Length unit of the FIL files (FIL's own use mm).
        #[arg(long, value_enum, default_value_t = UnitsArg::M)]
        units: UnitsArg,
        /// Localized fiducials or HPI coils (dipoles.tsv from `coilcal localize`), for --fiducials.
        #[arg(long)]
        dipoles: Option<PathBuf>,
        /// Which sources of --dipoles are the fiducials: nas=SRC,lpa=SRC,rpa=SRC; writes
        /// ROOT_coordsystem.json, from which read_raw_fil sets dev_head_t.
        #[arg(long, value_name = "nas=SRC,lpa=SRC,rpa=SRC")]
        fiducials: Option<String>,
        /// Write a fine-calibration file (mne.preprocessing.read_fine_calibration): axes and
        /// nominal / calibrated gain, never positions.
        #[arg(long, value_name = "OUT.dat")]
        fine_cal: Option<PathBuf>,
        /// The gain (V/T) with which the recording's data were scaled to tesla (for --fine-cal).
        #[arg(long, value_parser = positive)]
        nominal_gain: Option<f64>,
        /// The recording's channels, so that --fine-cal lists every MEG channel (nominal geometry,
        /// factor 1, where not calibrated): a coilcal channels.tsv or a FIL _channels.tsv (geometry
        /// from the _positions.tsv beside it). A FIF file: from Python only.
        #[arg(long, value_name = "CHANNELS.tsv")]
        info: Option<PathBuf>,
        /// Write --fine-cal factors outside 0.5 to 2 (nominal / calibrated gain), which are refused
        /// otherwise: such a factor is most often a nominal gain in the wrong unit.
        #[arg(long)]
        allow_large_factors: bool,
    },
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum UnitsArg {
    /// Metres.
    M,
    /// Millimetres.
    Mm,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum PresetArg {
    /// The experiment of Iivanainen et al. 2022.
    Paper,
    /// The same lab with the error sources the paper names at the sizes it gives or implies.
    PaperRealistic,
    /// A head-mounted array of 24 small loops around an OPM array 3-5 cm away (HALO-like).
    Halo,
}

impl PresetArg {
    /// The paper lab's preset, or `None` for the head-mounted array (a lab of its own).
    fn paper(self) -> Option<coilcal::sim::paper::Preset> {
        use coilcal::sim::paper::Preset;
        match self {
            PresetArg::Paper => Some(Preset::Paper),
            PresetArg::PaperRealistic => Some(Preset::PaperRealistic),
            PresetArg::Halo => None,
        }
    }
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum AlignArg {
    /// Compare as given.
    None,
    /// Rotation and translation (Umeyama).
    Rigid,
    /// Rotation, translation and scale.
    Similarity,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum CriterionArg {
    /// Minimise tr M⁻¹ (the model's field variance over the mapped ball).
    A,
    /// Maximise det M.
    D,
}

/// `--amplitude-slope` (lockin; `coilcal::lockin::AmplitudeSlope`).
#[derive(Clone, Copy, Debug, ValueEnum)]
pub(crate) enum AmplitudeSlopeArg {
    /// Only in windows where two or more drives are on together (multiplexed).
    Auto,
    /// In every window.
    On,
    /// Never: amplitudes constant over each window.
    Off,
}

impl From<AmplitudeSlopeArg> for coilcal::lockin::AmplitudeSlope {
    fn from(a: AmplitudeSlopeArg) -> Self {
        match a {
            AmplitudeSlopeArg::Auto => Self::Auto,
            AmplitudeSlopeArg::On => Self::On,
            AmplitudeSlopeArg::Off => Self::Off,
        }
    }
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum UpdateArg {
    /// Eqs. 5-6 with the models re-expanded about the previous position (LM where its estimate is
    /// not the window's minimum).
    FirstOrder,
    /// A few Levenberg-Marquardt iterations of Eq. 2 with the full models.
    Lm,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum PriorArg {
    /// Each window on its own.
    None,
    /// Constant position (random walk).
    Position,
    /// Constant velocity (white acceleration).
    Velocity,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum StageArg {
    /// The closed-form first-order estimate only (Eqs. 5-6).
    FirstOrder,
    /// The full nonlinear fit (Eq. 2).
    Full,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum DesignedTiltArg {
    /// No tilt.
    Off,
    /// A tilt for every sensor whose designed responses determine it.
    On,
    /// A tilt where the F-test of its residual reduction takes it (p < 1e-3).
    Auto,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum FinalFitArg {
    /// The single-coil responses only (the paper's step 4); every response where those are too few.
    SingleCoils,
    /// Every response: single coils and designed excitations.
    All,
    /// Per sensor: every response where the designed responses are what the single coils predict
    /// (noise and the coil models' error), the single coils alone where they are not.
    Auto,
}

fn parse_vec3(s: &str) -> Result<[f64; 3], String> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    let bad =
        || format!("`{s}` is not three comma-separated numbers in metres, e.g. 0.01,-0.02,0.03");
    if parts.len() != 3 {
        return Err(bad());
    }
    let mut v = [0.0; 3];
    for (slot, p) in v.iter_mut().zip(parts) {
        *slot = p
            .parse::<f64>()
            .ok()
            .filter(|x| x.is_finite())
            .ok_or_else(bad)?;
    }
    Ok(v)
}

/// `--lmax`-like options: a degree from 1 to [`coilcal::vsh::MAX_LMAX`].
fn degree_parser() -> clap::builder::RangedU64ValueParser<usize> {
    clap::builder::RangedU64ValueParser::<usize>::new().range(1..=coilcal::vsh::MAX_LMAX as u64)
}

/// A finite number in `range`, or a message that names the range (clap adds the option's name).
fn number_in(s: &str, ok: impl Fn(f64) -> bool, range: &str) -> Result<f64, String> {
    match s.trim().parse::<f64>() {
        Ok(x) if x.is_finite() && ok(x) => Ok(x),
        Ok(_) => Err(format!("expected {range}")),
        Err(_) => Err(format!("not a number; expected {range}")),
    }
}

fn positive(s: &str) -> Result<f64, String> {
    number_in(s, |x| x > 0.0, "a finite number > 0 (SI units, e.g. 1e-9)")
}

/// The longest window or step a recording can have (s): a day.
const MAX_SECONDS: f64 = 86_400.0;

/// A time in s, > 0 and at most [`MAX_SECONDS`] (a larger one is a unit slip, and would be counted
/// in samples beyond any recording).
fn duration(s: &str) -> Result<f64, String> {
    number_in(
        s,
        |x| x > 0.0 && x <= MAX_SECONDS,
        "a duration in seconds > 0 and at most 86400 (a day)",
    )
}

fn non_negative(s: &str) -> Result<f64, String> {
    number_in(
        s,
        |x| x >= 0.0,
        "a finite number ≥ 0 (a fraction: 0.05 is 5 %)",
    )
}

fn probability(s: &str) -> Result<f64, String> {
    number_in(
        s,
        |x| x > 0.0 && x < 1.0,
        "a probability between 0 and 1 (exclusive)",
    )
}

fn correlation(s: &str) -> Result<f64, String> {
    number_in(
        s,
        |x| (-1.0..=1.0).contains(&x),
        "a correlation from -1 to 1",
    )
}

/// Exit code 2 for bad input or options, 1 for a computation that failed.
/// `--side`: head, away, best-fit, or a direction X,Y,Z.
fn parse_side(text: &str) -> Result<coilcal::dipole::Side, String> {
    use coilcal::dipole::Side;
    match text {
        "head" => return Ok(Side::Head),
        "away" => return Ok(Side::Away),
        "best-fit" => return Ok(Side::BestFit),
        _ => {}
    }
    let v: Vec<f64> = text
        .split(',')
        .map(|t| t.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|_| format!("`{text}` is not head, away, best-fit or a direction X,Y,Z"))?;
    let d = match v[..] {
        [x, y, z] => coilcal::Vec3::new(x, y, z),
        _ => {
            return Err(format!(
                "a direction takes three numbers X,Y,Z, got `{text}`"
            ))
        }
    };
    if !(d.iter().all(|c| c.is_finite()) && d.norm() > 0.0) {
        return Err(format!(
            "the direction `{text}` must be finite and not zero"
        ));
    }
    Ok(Side::Toward(d))
}

fn exit_code(err: &anyhow::Error) -> u8 {
    use coilcal::Error as E;
    for cause in err.chain() {
        if let Some(e) = cause.downcast_ref::<E>() {
            return match e {
                E::File(_) | E::Inconsistent(_) | E::InvalidOption(_) | E::NotEnoughData(_) => 2,
                _ => 1,
            };
        }
        if cause.downcast_ref::<coilcal::io::FileError>().is_some()
            || cause.downcast_ref::<common::UsageError>().is_some()
        {
            return 2;
        }
    }
    1
}

/// On SIGINT or SIGTERM: remove the temporaries of the outputs being written (nothing is left half
/// written, no `.NAME.tmp-PID-N` file stays behind), then exit with 128 + the signal (130, 143).
fn handle_signals() {
    use signal_hook::consts::{SIGINT, SIGTERM};
    match signal_hook::iterator::Signals::new([SIGINT, SIGTERM]) {
        Ok(mut signals) => {
            std::thread::spawn(move || {
                if let Some(signal) = signals.forever().next() {
                    coilcal::io::remove_temporaries();
                    std::process::exit(128 + signal);
                }
            });
        }
        Err(e) => eprintln!(
            "warning: cannot handle SIGINT/SIGTERM ({e}); an interrupted run may leave temporary files"
        ),
    }
}

/// The demo's exit code: its inputs are the configuration and the output folder (exit 2 when they are
/// bad); everything else it computes from its own simulated data, so any other failure is a failed
/// computation (exit 1), whatever the library calls it.
fn demo_exit_code(err: &anyhow::Error) -> u8 {
    let bad_input = err.chain().any(|cause| {
        matches!(
            cause.downcast_ref::<coilcal::Error>(),
            Some(coilcal::Error::File(_))
        ) || cause.downcast_ref::<coilcal::io::FileError>().is_some()
            || cause.downcast_ref::<common::UsageError>().is_some()
    });
    if bad_input {
        2
    } else {
        1
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    handle_signals();
    let is_demo = matches!(cli.command, Command::Demo { .. });
    common::UNIT_CHECK.store(!cli.no_unit_check, std::sync::atomic::Ordering::Relaxed);
    let result = match cli.command {
        Command::Basis {
            points,
            lmax,
            output,
        } => commands::basis(&points, lmax, &output),
        Command::FitModel {
            mapping,
            lmax,
            max_lmax,
            folds,
            origin,
            max_model_nrmse,
            refine_placements,
            pose_prior,
            reference_placement,
            placements_output,
            refine_sensor,
            sensor_prior,
            sensor_output,
            output,
        } => {
            let refine = refine_placements.then_some(cmd::refine::RefineArgs {
                prior_position: pose_prior.0,
                prior_angle: pose_prior.1,
                reference: reference_placement,
                table: placements_output,
                sensor: refine_sensor.then_some(sensor_prior),
                sensor_table: sensor_output,
            });
            commands::fit_model(
                &mapping,
                &lmax,
                max_lmax,
                folds,
                origin,
                max_model_nrmse,
                &output,
                refine.as_ref(),
            )
        }
        Command::Currents {
            model,
            peak,
            components,
            max_current,
            mapping,
            output,
        } => commands::currents(
            &model,
            peak,
            &components,
            max_current,
            mapping.as_deref(),
            &output,
        ),
        Command::Calibrate {
            model,
            responses,
            excitations,
            channels,
            separate,
            stage,
            final_fit,
            designed_tilt,
            tilt_gain,
            keep_all_excitations,
            max_excluded,
            max_model_nrmse,
            positions,
            fit_output,
            coil_scales,
            scale_prior,
            designed_scales,
            current_sd,
            drives,
            scales_output,
            output,
        } => commands::calibrate(commands::CalibrateArgs {
            model: &model,
            responses: &responses,
            excitations: excitations.as_deref(),
            channels: channels.as_deref(),
            joint: !separate,
            first_order_only: matches!(stage, StageArg::FirstOrder),
            final_fit: match final_fit {
                FinalFitArg::SingleCoils => coilcal::calibrate::FinalFit::SingleCoils,
                FinalFitArg::All => coilcal::calibrate::FinalFit::AllResponses,
                FinalFitArg::Auto => coilcal::calibrate::FinalFit::Auto,
            },
            designed_tilt: match designed_tilt {
                DesignedTiltArg::Off => coilcal::calibrate::DesignedTilt::Off,
                DesignedTiltArg::On => coilcal::calibrate::DesignedTilt::On,
                DesignedTiltArg::Auto => coilcal::calibrate::DesignedTilt::Auto,
            },
            tilt_gain,
            keep_all_excitations,
            max_excluded,
            max_model_nrmse,
            positions: positions.as_deref(),
            fit_output: fit_output.as_deref(),
            coil_scales: coil_scales.then_some(cmd::scales::ScaleOptions {
                prior: scale_prior.0,
                designed: designed_scales.into(),
                current_sd,
                drives: &drives,
                output: scales_output.as_deref(),
            }),
            output: &output,
        }),
        Command::SelfCalibrate(args) => cmd::self_calibrate::run(&args),
        Command::Design {
            model,
            channels,
            grid,
            excitations,
            mapping,
            noise,
            peak,
            suggest,
            candidates,
            output,
        } => cmd::design::design(cmd::design::DesignArgs {
            model: &model,
            channels: channels.as_deref(),
            grid,
            excitations: excitations.as_deref(),
            mapping: mapping.as_deref(),
            noise,
            peak,
            suggest,
            candidates: candidates.as_deref(),
            output: &output,
        }),
        Command::DesignMapping {
            candidates,
            grid,
            radius,
            centre,
            lmax,
            count,
            criterion,
            origin,
            output,
        } => cmd::design::design_mapping(cmd::design::DesignMappingArgs {
            candidates: candidates.as_deref(),
            grid,
            radius,
            centre,
            lmax,
            count,
            a_optimal: matches!(criterion, CriterionArg::A),
            origin,
            output: &output,
        }),
        Command::Localize {
            sensors,
            phantom,
            gain,
            min_gof,
            exclude,
            region,
            reject_outliers,
            side,
            output,
        } => commands::localize(commands::LocalizeArgs {
            sensors: &sensors,
            phantom: &phantom,
            gain,
            min_gof,
            exclude: &exclude,
            reject_outliers,
            region: region.as_deref(),
            side,
            output: &output,
        }),
        Command::Compare {
            estimated,
            reference,
            align,
            output,
        } => {
            let alignment = match align {
                AlignArg::None => coilcal::compare::Alignment::None,
                AlignArg::Rigid => coilcal::compare::Alignment::Rigid,
                AlignArg::Similarity => coilcal::compare::Alignment::Similarity,
            };
            commands::compare(&estimated, &reference, alignment, output.as_deref())
        }
        Command::Lockin {
            recording,
            line_frequency,
            harmonics,
            allow_line_collision,
            no_slope,
            amplitude_slope,
            min_correlation,
            output,
        } => commands::lockin(commands::LockinArgs {
            recording: &recording,
            line_frequency: &line_frequency,
            harmonics,
            allow_line_collision,
            no_slope,
            amplitude_slope: amplitude_slope.into(),
            min_correlation,
            output: &output,
        }),
        Command::Track {
            recording,
            model,
            calibration,
            window,
            step,
            update,
            prior,
            process_noise,
            axis_noise,
            false_alarm,
            rigid,
            line_frequency,
            harmonics,
            follow,
            idle,
            output,
        } => cmd::track::track(cmd::track::TrackArgs {
            recording: &recording,
            model: &model,
            calibration: &calibration,
            window,
            step,
            update: match update {
                UpdateArg::FirstOrder => coilcal::track::Update::FirstOrder,
                UpdateArg::Lm => coilcal::track::Update::Lm,
            },
            prior: match prior {
                PriorArg::None => coilcal::track::Prior::None,
                PriorArg::Position => coilcal::track::Prior::Position,
                PriorArg::Velocity => coilcal::track::Prior::Velocity,
            },
            process_noise,
            axis_noise,
            false_alarm,
            rigid: rigid.as_deref(),
            line_frequency: &line_frequency,
            harmonics,
            follow,
            idle,
            output: &output,
        }),
        Command::Demo {
            output,
            config,
            seed,
            preset,
            refine_placements,
            compare_presets,
            seeds,
            refine_sensor,
            self_calibrate,
        } => match (preset.paper(), config, refine_placements || self_calibrate) {
            _ if compare_presets => demo::presets::compare_presets(&output, seed),
            (None, _, _) if seeds.is_some() => Err(common::UsageError(
                "--seeds runs the paper's demo; --preset halo takes no --seeds".into(),
            )
            .into()),
            (Some(preset), config, _) => {
                let args = demo::DemoArgs {
                    output: &output,
                    config: config.as_deref(),
                    seed,
                    preset,
                    refine_placements,
                    quiet: false,
                    refine_sensor,
                    self_calibrate,
                };
                match seeds {
                    Some(s) => demo::seeds::parse_seeds(&s)
                        .and_then(|list| demo::seeds::run_seeds(&args, &list)),
                    None => demo::demo(args),
                }
            }
            (None, None, false) => cmd::fit_geometry::demo_halo(seed, &output),
            (None, _, _) => Err(common::UsageError(
                "--preset halo takes no --config, --refine-placements or --self-calibrate (its coils are modelled by geometry, \
                 not by a mapping's VSH fit)"
                    .into(),
            )
            .into()),
        },
        Command::Simulate {
            preset,
            config,
            seed,
            excitations,
            motion,
            output,
        } => match (preset.paper(), config, excitations, motion) {
            (Some(preset), config, excitations, motion) => commands::simulate(
                preset,
                config.as_deref(),
                seed,
                excitations.as_deref(),
                motion,
                &output,
            ),
            (None, None, None, false) => cmd::fit_geometry::simulate_halo(seed, &output),
            (None, _, _, _) => Err(common::UsageError(
                "--preset halo takes no --config, --excitations or --motion (its coils are driven one at a time)"
                    .into(),
            )
            .into()),
        },
        Command::FitGeometry {
            geometry: g,
            mapping,
            max_condition,
            fixed_moment,
            output,
        } => cmd::fit_geometry::fit_geometry(&g, &mapping, max_condition, fixed_moment, &output),
        Command::Export {
            calibration,
            fil,
            units,
            dipoles,
            fiducials,
            fine_cal,
            nominal_gain,
            info,
            allow_large_factors,
        } => cmd::export::export(cmd::export::ExportArgs {
            calibration: &calibration,
            fil: fil.as_deref(),
            units: match units {
                UnitsArg::M => coilcal::io::export::LengthUnit::Metre,
                UnitsArg::Mm => coilcal::io::export::LengthUnit::Millimetre,
            },
            dipoles: dipoles.as_deref(),
            fiducials: fiducials.as_deref(),
            fine_cal: fine_cal.as_deref(),
            nominal_gain,
            info: info.as_deref(),
            allow_large_factors,
        }),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("error: {err}");
            for cause in err.chain().skip(1) {
                eprintln!("  caused by: {cause}");
            }
            ExitCode::from(if is_demo {
                demo_exit_code(&err)
            } else {
                exit_code(&err)
            })
        }
    }
}
