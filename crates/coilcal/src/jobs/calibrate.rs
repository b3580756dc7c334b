//! The calibration job: every channel's gain, position and orientation from its responses to the
//! coils and the designed excitations.
//!
//! The steps, each of them in [`crate::calibrate`]:
//! 1. the options are checked against each other, and a VSH model's coils against the limit on
//!    their error ([`Options::max_model_nrmse`], the cross-validated nRMSE where the model has one);
//! 2. the responses, excitations and channel table are assembled into the fits' inputs
//!    ([`calibrate::assemble`]);
//! 3. the channels are calibrated with the search for broken excitations
//!    ([`calibrate::calibrate_robust`]), or with each coil's current scale per session estimated
//!    jointly over the array ([`calibrate::scales`], [`Options::coil_scales`]);
//! 4. the sd take the frame's scale and pose that a placement-refined model records
//!    ([`calibrate::add_frame_scale`], [`calibrate::add_frame_pose`]).
//!
//! A channel that cannot be calibrated is reported in its [`ChannelResult::status`]; it does not
//! stop the others. The job fails only when its inputs or options are refused.

use std::collections::{HashMap, HashSet};
use std::path::Path;

use super::CoilModel;
use crate::calibrate::robust::{Excluded, Inconsistent};
use crate::calibrate::scales::{self, CoilScale, DesignedScales, ScaleParams, ScaleReport};
use crate::calibrate::{
    self, Assembled, CalibrateParams, ChannelResult, DesignedTilt, FinalFit, RobustParams, Stage,
    Status,
};
use crate::types::Drive;
use crate::types::{CalibrationRow, ChannelInfo, Excitations, Responses};
use crate::{model, Refused, Result};

/// What is calibrated.
pub struct Input<'a> {
    /// The coils' fields.
    pub model: &'a CoilModel,
    /// Each channel's response to each excitation (V/A for a single coil, V per unit of a designed
    /// excitation's currents).
    pub responses: &'a Responses,
    /// The designed excitations' currents, when the responses name any.
    pub excitations: Option<&'a Excitations>,
    /// Sensors, nominal geometry, sessions and exclusions of the channels.
    pub channels: Option<&'a [ChannelInfo]>,
}

/// How the channels are calibrated. The defaults are a lab's: the full fit, channels of a sensor
/// sharing their position, the final fit chosen per sensor, up to 3 broken excitations left out.
#[derive(Clone, Debug)]
pub struct Options {
    /// The first-order estimate only, or the full fit after it.
    pub stage: Stage,
    /// Channels of one sensor fitted with a shared position.
    pub joint: bool,
    /// Which responses the full fit uses.
    pub final_fit: FinalFit,
    /// Whether the designed excitations' responses read along a fitted tilt of the gain.
    pub designed_tilt: DesignedTilt,
    /// With a designed tilt: the designed responses' gain free too.
    pub tilt_gain: bool,
    /// Every excitation kept: no search for broken ones, no check of the designed excitations
    /// against the single coils.
    pub keep_all_excitations: bool,
    /// Most excitations left out as broken.
    pub max_excluded: usize,
    /// Coil models whose error (nRMSE, a fraction) is above this are refused; `None`: no check.
    pub max_model_nrmse: Option<f64>,
    /// Each coil's current scale per session estimated jointly with the array (instead of the
    /// search for broken excitations).
    pub coil_scales: Option<ScaleOptions>,
}

impl Default for Options {
    fn default() -> Self {
        Options {
            stage: Stage::Full,
            joint: true,
            final_fit: FinalFit::Auto,
            designed_tilt: DesignedTilt::Off,
            tilt_gain: false,
            keep_all_excitations: false,
            max_excluded: 3,
            max_model_nrmse: Some(0.05),
            coil_scales: None,
        }
    }
}

/// The coil scales' options ([`calibrate::scales`]).
#[derive(Clone, Debug)]
pub struct ScaleOptions {
    /// Relative sd of the Gaussian prior on log s; `None`: no prior.
    pub prior: Option<f64>,
    /// The scales of the designed excitations' currents.
    pub designed: DesignedScales,
    /// The sd of a realised coil current about its set value (A), e.g. a DAC's LSB/√12; `None`: not
    /// known.
    pub current_sd: Option<f64>,
    /// The recordings the responses came from: each excitation's drive amplitude refers
    /// `current_sd` to its currents. Without them the designed excitations are taken as driven at
    /// their currents and the single coils' realisation is not known.
    pub drives: Vec<RecordedDrives>,
}

impl Default for ScaleOptions {
    fn default() -> Self {
        ScaleOptions {
            prior: Some(0.01),
            designed: DesignedScales::PerExcitation,
            current_sd: None,
            drives: Vec::new(),
        }
    }
}

/// The drives of one recording, as its sidecar gives them.
#[derive(Clone, Debug)]
pub struct RecordedDrives {
    /// Where they were read (a path, for messages).
    pub source: String,
    /// The recording's channels.
    pub channels: Vec<String>,
    /// Its drives.
    pub drives: Vec<Drive>,
}

impl RecordedDrives {
    /// Reads a recording's drives from its JSON sidecar (the `.npy` or the `.json` may be given;
    /// the samples are not read).
    pub fn read(path: &Path) -> Result<RecordedDrives> {
        let (channels, drives) = crate::io::raw::read_drives(path)?;
        Ok(RecordedDrives {
            source: path.display().to_string(),
            channels,
            drives,
        })
    }
}

/// Something worth telling that did not stop the calibration.
#[non_exhaustive]
#[derive(Clone, Debug, PartialEq)]
pub enum Warning {
    /// The VSH model has no error estimate: the uncertainties count the noise alone, and the model
    /// is judged by its in-sample fit.
    NoModelError,
    /// A note from assembling the inputs (a coil without current, an excluded channel, ...).
    Inputs(String),
    /// A designed excitation disagrees with its single coils and was left out.
    Inconsistent(Inconsistent),
    /// An excitation looks broken and was left out.
    Broken(Excluded),
    /// One more excitation looks broken, but the limit of excluded ones was reached: it was kept,
    /// and the channels that depend on it are `poor-fit`.
    LimitReached {
        /// The excitation.
        excitation: Excluded,
        /// The limit.
        max_excluded: usize,
        /// How many channels were made `poor-fit` by it.
        dependent: usize,
    },
    /// Drive recordings that hold none of the channels calibrated, not used.
    DrivesUnused(Vec<String>),
    /// Excitations that no drive recording drives: their currents' realisation error is not known.
    DrivesMissing(Vec<String>),
    /// Excitations driven at several amplitudes, sized at the smallest ("name (A in source)").
    DrivesUnequal(Vec<String>),
}

impl std::fmt::Display for Warning {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Warning::NoModelError => write!(
                f,
                "the model has no error estimate (fit.error): the uncertainties count the noise alone and \
                 the coil models' errors not at all, and the model is judged by its in-sample fit; refit it \
                 for honest uncertainties"
            ),
            Warning::Inputs(text) => f.write_str(text),
            Warning::Inconsistent(x) => write!(
                f,
                "excitation {} reads {:.3} x what the single-coil responses predict (median over {} channels; \
                 within {:.1} % expected from noise and drift): a wrong drive amplitude or wrong currents; left out",
                x.name,
                x.ratio,
                x.channels,
                100.0 * x.tolerance
            ),
            Warning::Broken(x) => write!(
                f,
                "excitation {} looks broken and was left out: the other excitations predict its responses \
                 with a median error of {} of their size (a healthy one: a few %); check that coil's \
                 connector and drive",
                x.name,
                score_text(x.score)
            ),
            Warning::LimitReached {
                excitation,
                max_excluded,
                dependent,
            } => write!(
                f,
                "excitation {} also looks broken (the others predict its responses with a median error of \
                 {:.0} %) but was kept: the limit of {max_excluded} excluded excitations was reached; \
                 {dependent} channels that depend on it are poor-fit",
                excitation.name,
                100.0 * excitation.score
            ),
            Warning::DrivesUnused(sources) => write!(
                f,
                "{} drive recording(s) hold none of the channels calibrated here, not used: {}",
                sources.len(),
                sources.join(", ")
            ),
            Warning::DrivesMissing(names) => write!(
                f,
                "no recording drives {} ({} excitation(s)): their currents' realisation error is not known \
                 (the scale prior alone)",
                names.join(", "),
                names.len()
            ),
            Warning::DrivesUnequal(names) => write!(
                f,
                "driven at several amplitudes, sized at the smallest: {}",
                names.join(", ")
            ),
        }
    }
}

/// An excitation's relative prediction error R_e in %, with a precision that suits its size, never
/// rounded to "0".
pub fn score_text(score: f64) -> String {
    let pct = 100.0 * score;
    if pct >= 10.0 {
        format!("{pct:.0} %")
    } else if pct >= 0.1 {
        format!("{pct:.2} %")
    } else {
        format!("{pct:.1e} %")
    }
}

/// What the calibration gives.
#[derive(Clone, Debug)]
pub struct Outcome {
    /// One result per channel of the responses, in their order.
    pub results: Vec<ChannelResult>,
    /// Excitations found broken and left out, in the order they were.
    pub excluded: Vec<Excluded>,
    /// Designed excitations left out because they disagree with the single coils.
    pub inconsistent: Vec<Inconsistent>,
    /// The coil scales and what their estimate did, with [`Options::coil_scales`].
    pub coil_scales: Option<(Vec<CoilScale>, ScaleReport)>,
    /// The frame's scale sd and centre a placement-refined model records, which the position sd
    /// include.
    pub frame_scale: Option<(f64, crate::Vec3)>,
    /// The frame's pose sd (translation m, rotation rad, per axis) and centre a placement-refined
    /// model records, which the position and angle sd include.
    pub frame_pose: Option<([f64; 2], crate::Vec3)>,
    /// What is worth telling, in the order it was met.
    pub warnings: Vec<Warning>,
    /// Each result's position and angle sd as fitted, before step 4 added the frame's.
    fitted_sd: Vec<(f64, f64)>,
}

impl Outcome {
    /// The results as fitted: each position and angle sd without the frame's scale and pose that
    /// step 4 adds. The frame's error is the same for every channel, so a comparison between
    /// channels (of one sensor's separately fitted positions, say) leaves it out.
    pub fn fitted(&self) -> Vec<ChannelResult> {
        let mut results = self.results.clone();
        for (r, &(sd_pos, sd_angle)) in results.iter_mut().zip(&self.fitted_sd) {
            (r.sd_pos, r.sd_angle) = (sd_pos, sd_angle);
        }
        results
    }

    /// The rows of calibration.tsv.
    pub fn rows(&self) -> Vec<CalibrationRow> {
        self.results.iter().map(CalibrationRow::from).collect()
    }

    /// How many channels are `ok`.
    pub fn ok(&self) -> usize {
        self.results
            .iter()
            .filter(|r| r.status == Status::Ok)
            .count()
    }
}

/// Calibrates every channel of `input` (the module doc's steps).
pub fn run(input: &Input, options: &Options) -> Result<Outcome> {
    check_options(options)?;
    let checked = check_model(input.model, options);
    if !checked.poor.is_empty() {
        return Err(Refused::PoorModels {
            coils: checked.poor,
            max: options.max_model_nrmse.unwrap_or(f64::NAN),
        }
        .into());
    }
    let prepared = prepare(input, options)?;
    let mut outcome = calibrate(input.model, &prepared, options)?;
    let mut warnings = checked.warnings;
    warnings.extend(prepared.warnings);
    warnings.append(&mut outcome.warnings);
    outcome.warnings = warnings;
    Ok(outcome)
}

/// What [`check_model`] found.
pub struct ModelCheck {
    /// The model's warnings ([`Warning::NoModelError`]).
    pub warnings: Vec<Warning>,
    /// The coils whose models fit worse than [`Options::max_model_nrmse`], each with its error in
    /// % (empty: none, or not a VSH model, or no limit).
    pub poor: Vec<String>,
}

/// Step 1's check of a VSH model: a warning without an error estimate, and the coils whose models
/// fit their mapping (cross-validated where the model says) worse than the limit.
pub fn check_model(model: &CoilModel, options: &Options) -> ModelCheck {
    let mut out = ModelCheck {
        warnings: Vec::new(),
        poor: Vec::new(),
    };
    if let Some(file) = model.vsh_file() {
        if file.fit.error.is_none() {
            out.warnings.push(Warning::NoModelError);
        }
        if let Some(max) = options.max_model_nrmse {
            out.poor = model::poor_models(&file.coils, &model::judged_errors(file), max);
        }
    }
    out
}

/// Step 2's result: the fits' inputs.
pub struct Prepared {
    /// The excitations and channels as the fits take them.
    pub assembled: Assembled,
    /// Each channel's session, with [`Options::coil_scales`].
    pub sessions: Vec<String>,
    /// The notes of the assembly ([`Warning::Inputs`]).
    pub warnings: Vec<Warning>,
}

/// Step 2: the inputs assembled, names checked ([`calibrate::assemble`]); the tables are not needed
/// after it.
pub fn prepare(input: &Input, options: &Options) -> Result<Prepared> {
    let assembled = calibrate::assemble(
        input.model.field(),
        input.responses,
        input.excitations,
        input.channels,
    )?;
    let warnings = assembled
        .warnings
        .iter()
        .cloned()
        .map(Warning::Inputs)
        .collect();
    let sessions = if options.coil_scales.is_some() {
        sessions(&assembled, input.channels)
    } else {
        Vec::new()
    };
    Ok(Prepared {
        assembled,
        sessions,
        warnings,
    })
}

/// Steps 3 and 4: the calibration of the prepared inputs, and the frame's scale in the position sd.
pub fn calibrate(model: &CoilModel, prepared: &Prepared, options: &Options) -> Result<Outcome> {
    let field = model.field();
    let params = calibrate_params(options);
    let mut warnings = Vec::new();
    let mut outcome = match &options.coil_scales {
        Some(scale_options) => with_scales(
            field,
            &prepared.assembled,
            &prepared.sessions,
            params,
            scale_options,
            &mut warnings,
        )?,
        None => robust(field, &prepared.assembled, &params, options, &mut warnings),
    };
    outcome.fitted_sd = outcome
        .results
        .iter()
        .map(|r| (r.sd_pos, r.sd_angle))
        .collect();
    if let Some(file) = model.vsh_file() {
        (outcome.frame_scale, outcome.frame_pose) = add_frame(&mut outcome.results, file);
    }
    outcome.warnings = warnings;
    Ok(outcome)
}

/// Step 4: the frame's scale and pose that a placement-refined model's record holds
/// ([`model::frame_scale`], [`model::frame_pose`]) added to the position and angle sd of
/// `results`; what was added (`None`: the record has none, nothing added).
pub fn add_frame(results: &mut [ChannelResult], file: &crate::types::ModelFile) -> FrameTerms {
    let scale = model::frame_scale(file);
    if let Some((sd, centre)) = &scale {
        calibrate::add_frame_scale(results, *sd, centre);
    }
    let pose = model::frame_pose(file);
    if let Some((sd, centre)) = &pose {
        calibrate::add_frame_pose(results, *sd, centre);
    }
    (scale, pose)
}

/// The frame's scale sd and centre, and its pose sd (translation m, rotation rad, per axis) and
/// centre, as [`Outcome::frame_scale`] and [`Outcome::frame_pose`].
pub type FrameTerms = (Option<(f64, crate::Vec3)>, Option<([f64; 2], crate::Vec3)>);

/// Options that contradict each other.
pub fn check_options(options: &Options) -> Result<()> {
    if options.tilt_gain && options.designed_tilt == DesignedTilt::Off {
        return Err(Refused::TiltGainWithoutTilt.into());
    }
    if let Some(s) = &options.coil_scales {
        if s.current_sd.is_some() {
            if s.prior.is_none() {
                return Err(Refused::CurrentSdWithoutPrior.into());
            }
            if s.designed == DesignedScales::Held && s.drives.is_empty() {
                return Err(Refused::CurrentSdWithHeldScales.into());
            }
        }
    }
    Ok(())
}

/// The fits' parameters from the job's options.
fn calibrate_params(options: &Options) -> CalibrateParams {
    CalibrateParams {
        stage: options.stage,
        joint: options.joint,
        final_fit: options.final_fit,
        designed_tilt: options.designed_tilt,
        tilt_gain: options.tilt_gain,
        ..Default::default()
    }
}

/// Step 3 with the search for broken excitations.
fn robust(
    field: &dyn crate::field::CoilField,
    assembled: &Assembled,
    params: &CalibrateParams,
    options: &Options,
    warnings: &mut Vec<Warning>,
) -> Outcome {
    let robust = RobustParams {
        max_excluded: if options.keep_all_excitations {
            0
        } else {
            options.max_excluded
        },
        check_consistency: !options.keep_all_excitations,
        ..Default::default()
    };
    let cal = calibrate::calibrate_robust(
        field,
        &assembled.excitations,
        &assembled.channels,
        params,
        &robust,
    );
    warnings.extend(cal.inconsistent.iter().cloned().map(Warning::Inconsistent));
    warnings.extend(cal.excluded.iter().cloned().map(Warning::Broken));
    if let Some(x) = &cal.limit_reached {
        warnings.push(Warning::LimitReached {
            excitation: x.clone(),
            max_excluded: robust.max_excluded,
            dependent: cal.dependent.len(),
        });
    }
    Outcome {
        results: cal.results,
        excluded: cal.excluded,
        inconsistent: cal.inconsistent,
        coil_scales: None,
        frame_scale: None,
        frame_pose: None,
        warnings: Vec::new(),
        fitted_sd: Vec::new(),
    }
}

/// Step 3 with the coil scales: every excitation as given (no search for broken ones).
fn with_scales(
    field: &dyn crate::field::CoilField,
    assembled: &Assembled,
    sessions: &[String],
    calibrate: CalibrateParams,
    options: &ScaleOptions,
    warnings: &mut Vec<Warning>,
) -> Result<Outcome> {
    let current_sd = match options.current_sd {
        None => Vec::new(),
        Some(sd) => realisation_sd(assembled, sd, &options.drives, warnings),
    };
    let params = ScaleParams {
        prior: options.prior,
        designed: options.designed,
        current_sd,
        calibrate,
        ..Default::default()
    };
    let cal = scales::calibrate_with_scales(
        field,
        &assembled.excitations,
        &assembled.channels,
        sessions,
        &params,
    )?;
    Ok(Outcome {
        results: cal.results,
        excluded: Vec::new(),
        inconsistent: Vec::new(),
        coil_scales: Some((cal.scales, cal.report)),
        frame_scale: None,
        frame_pose: None,
        warnings: Vec::new(),
        fitted_sd: Vec::new(),
    })
}

/// The session of each assembled channel from the channel table's `session` (one session, `all`,
/// for channels without one).
pub fn sessions(assembled: &Assembled, info: Option<&[ChannelInfo]>) -> Vec<String> {
    let of: HashMap<&str, &str> = info
        .unwrap_or_default()
        .iter()
        .filter_map(|c| c.session.as_deref().map(|s| (c.channel.as_str(), s)))
        .collect();
    assembled
        .channels
        .iter()
        .map(|c| of.get(c.name.as_str()).unwrap_or(&"all").to_string())
        .collect()
}

/// [`ScaleParams::current_sd`] from a current sd `sd` (A) and the drive recordings: each
/// excitation's realisation error in its own currents' units, sd / A_e with A_e its drive amplitude
/// (the responses are per unit of it) in the recordings that hold a channel being calibrated (of
/// several, the smallest amplitude: the largest error). Without recordings the designed excitations
/// are taken as driven at their currents (A_e = 1) and the single coils' realisation is not known
/// (their amplitude is in no file). An excitation no recording drives is not known either.
fn realisation_sd(
    assembled: &Assembled,
    sd: f64,
    drives: &[RecordedDrives],
    warnings: &mut Vec<Warning>,
) -> Vec<f64> {
    if drives.is_empty() {
        return assembled
            .excitations
            .iter()
            .map(|x| if x.is_single_coil() { f64::NAN } else { sd })
            .collect();
    }
    // Excitation name -> (smallest |amplitude| (A), its recording, the largest), over the
    // recordings that hold a channel being calibrated (a dataset's other recordings, e.g. the
    // fluxgate's, drive the same coils at other amplitudes).
    let calibrated: HashSet<&str> = assembled.channels.iter().map(|c| c.name.as_str()).collect();
    let mut amplitude: HashMap<&str, (f64, &str, f64)> = HashMap::new();
    let mut unused = Vec::new();
    for rec in drives {
        if !rec.channels.iter().any(|c| calibrated.contains(c.as_str())) {
            unused.push(rec.source.clone());
            continue;
        }
        for d in &rec.drives {
            let a = d.amplitude.abs();
            let e = amplitude
                .entry(d.name.as_str())
                .or_insert((a, rec.source.as_str(), a));
            if a < e.0 {
                (e.0, e.1) = (a, rec.source.as_str());
            }
            e.2 = e.2.max(a);
        }
    }
    let mut missing = Vec::new();
    let mut unequal = Vec::new();
    let out = assembled
        .excitations
        .iter()
        .map(|x| match amplitude.get(x.name.as_str()) {
            Some(&(a, source, largest)) => {
                if largest > a * (1.0 + 1e-9) {
                    unequal.push(format!("{} ({:e} A in {source})", x.name, a));
                }
                sd / a
            }
            None => {
                missing.push(x.name.clone());
                f64::NAN
            }
        })
        .collect();
    if !unused.is_empty() {
        warnings.push(Warning::DrivesUnused(unused));
    }
    if !missing.is_empty() {
        warnings.push(Warning::DrivesMissing(missing));
    }
    if !unequal.is_empty() {
        warnings.push(Warning::DrivesUnequal(unequal));
    }
    out
}
