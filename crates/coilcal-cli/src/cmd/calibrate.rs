//! `coilcal calibrate`: the gain, position and orientation of every channel (Eqs. 5-6, then Eq. 2).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::ValueEnum;
use coilcal::calibrate::{self, Stage, Start, Status};
use coilcal::field::CoilField;
use coilcal::io;
use coilcal::jobs::calibrate as job;
use coilcal::jobs::CoilModel;
use coilcal::num::fmt_num;
use coilcal::schema;
use coilcal::types::CalibrationRow;
use coilcal::{Refused, Vec3};

use super::options::{library_word, non_negative};
use super::scales;
use crate::common::{
    calibration_row, check_folder, check_outputs, commit, header_cell_error, load_any_model,
    median_of, unit_check, UsageError,
};

/// The options of `calibrate`.
#[derive(clap::Args, Debug)]
pub struct Args {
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
    #[arg(long, default_value = "1%", value_name = "SD", value_parser = scales::parse_scale_prior, requires = "coil_scales")]
    scale_prior: scales::ScalePrior,
    /// With --coil-scales: the scales of the designed excitations' currents: one per coil in each
    /// designed excitation, one per coil shared by a session's designed excitations, or none.
    #[arg(long, value_enum, default_value_t = scales::DesignedArg::PerExcitation, requires = "coil_scales")]
    designed_scales: scales::DesignedArg,
    /// With --coil-scales: the standard deviation of a realised coil current about its set value,
    /// with a unit (A, mA, uA: e.g. 9uA), e.g. the DAC's LSB/√12 (0A: an exact DAC); holds the
    /// large currents' own scales near their coil's and frees the small ones. Without --drives it
    /// sizes the designed excitations' currents only, taken as driven as excitations.tsv gives them.
    /// Default: not known.
    #[arg(long, value_name = "SD", value_parser = scales::parse_current_sd, requires = "coil_scales")]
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
}

#[derive(Clone, Copy, Debug, ValueEnum)]
pub(crate) enum StageArg {
    /// The closed-form first-order estimate only (Eqs. 5-6).
    FirstOrder,
    /// The full nonlinear fit (Eq. 2).
    Full,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
pub(crate) enum DesignedTiltArg {
    /// No tilt.
    Off,
    /// A tilt for every sensor whose designed responses determine it.
    On,
    /// A tilt where the F-test of its residual reduction takes it (p < 1e-3).
    Auto,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
pub(crate) enum FinalFitArg {
    /// The single-coil responses only (the paper's step 4); every response where those are too few.
    SingleCoils,
    /// Every response: single coils and designed excitations.
    All,
    /// Per sensor: every response where the designed responses are what the single coils predict
    /// (noise and the coil models' error), the single coils alone where they are not.
    Auto,
}

/// `coilcal calibrate`.
pub fn run(args: Args) -> Result<()> {
    calibrate(CalibrateArgs {
        model: &args.model,
        responses: &args.responses,
        excitations: args.excitations.as_deref(),
        channels: args.channels.as_deref(),
        joint: !args.separate,
        first_order_only: library_word::<_, Stage>(args.stage) == Stage::FirstOrder,
        final_fit: library_word(args.final_fit),
        designed_tilt: library_word(args.designed_tilt),
        tilt_gain: args.tilt_gain,
        keep_all_excitations: args.keep_all_excitations,
        max_excluded: args.max_excluded,
        max_model_nrmse: args.max_model_nrmse,
        positions: args.positions.as_deref(),
        fit_output: args.fit_output.as_deref(),
        coil_scales: args.coil_scales.then_some(scales::ScaleOptions {
            prior: args.scale_prior.0,
            designed: args.designed_scales.into(),
            current_sd: args.current_sd,
            drives: &args.drives,
            output: args.scales_output.as_deref(),
        }),
        output: &args.output,
    })
}

pub struct CalibrateArgs<'a> {
    pub model: &'a Path,
    pub responses: &'a Path,
    pub excitations: Option<&'a Path>,
    pub channels: Option<&'a Path>,
    pub joint: bool,
    pub first_order_only: bool,
    pub final_fit: calibrate::FinalFit,
    pub designed_tilt: calibrate::DesignedTilt,
    pub tilt_gain: bool,
    pub keep_all_excitations: bool,
    pub max_excluded: usize,
    pub max_model_nrmse: f64,
    pub positions: Option<&'a Path>,
    /// `--fit-output`: fit.tsv, how each channel's final fit was made.
    pub fit_output: Option<&'a Path>,
    /// `--coil-scales` and its options.
    pub coil_scales: Option<scales::ScaleOptions<'a>>,
    pub output: &'a Path,
}

/// The checks of a VSH model before calibrating (`jobs::calibrate::check_model`): a warning without
/// an error estimate, the frame's scale, a refusal of coils whose models fit worse than
/// `--max-model-nrmse`.
fn check_vsh_model(model: &CoilModel, path: &Path, options: &job::Options) -> Result<()> {
    let checked = job::check_model(model, options);
    if checked.warnings.contains(&job::Warning::NoModelError) {
        eprintln!(
            "warning: {} has no error estimate (fit.error; it was written by an older coilcal or by hand): \
             the uncertainties count the noise alone and the coil models' errors not at all, and the model is \
             judged by its in-sample fit; refit it with `coilcal fit-model` for honest uncertainties",
            path.display()
        );
    }
    // The frame's scale, which the mapping cannot tell: the positions share its dilation (their sd
    // include it, `calibrate::add_frame_scale`).
    if let Some((sd, _)) = model.vsh_file().and_then(coilcal::model::frame_scale) {
        crate::out!(
            "the model's frame has the mapping jig's scale, uncertain by {:.3} % (fit.refinement.scale_sd): \
             every position below shares one dilation of that size about the mapped placements' centre \
             ({:.3} mm at 10 cm from it), which the position sd include",
            sd * 100.0,
            sd * 0.1 * 1e3
        );
    }
    if !checked.poor.is_empty() {
        let max = options.max_model_nrmse.unwrap_or(f64::NAN);
        return Err(UsageError(format!(
            "{}: the models of {} fit their mapping (cross-validated where the model says) worse than --max-model-nrmse {} %: {}; a poor model gives a \
             wrong calibration that looks right. Refit with another --lmax (try --lmax auto), check the mapping \
             of those coils, or raise --max-model-nrmse if you accept it",
            path.display(),
            checked.poor.len(),
            fmt_num(max * 100.0),
            checked.poor.join(", ")
        ))
        .into());
    }
    Ok(())
}

/// The job's refusals of contradictory options, in the words of this command's flags.
fn refusal(e: coilcal::Error) -> anyhow::Error {
    match e {
        coilcal::Error::Refused(Refused::TiltGainWithoutTilt) => UsageError(
            "--tilt-gain is the gain part of the designed excitations' tilt and does nothing without it: give \
             --designed-tilt on or --designed-tilt auto with it, or leave --tilt-gain out"
                .into(),
        )
        .into(),
        coilcal::Error::Refused(Refused::CurrentSdWithoutPrior) => anyhow::anyhow!(
            "--current-sd sizes the prior of the coil scales, and --scale-prior none turns the \
             prior off: give a --scale-prior (e.g. 1%) or leave out --current-sd"
        ),
        coilcal::Error::Refused(Refused::CurrentSdWithHeldScales) => anyhow::anyhow!(
            "--current-sd without --drives sizes the prior of the designed currents' scales, and \
             --designed-scales held estimates none: use per-excitation or per-coil, give the \
             recordings' --drives (then the single coils' drives get it), or leave out --current-sd"
        ),
        other => other.into(),
    }
}

/// The log lines of `--designed-tilt`: how many channels read their designed responses along a
/// fitted tilt, its median size, and why the others did not (one line per distinct reason; the
/// F-test's p-value left out of the reason so that `auto`'s rejections share one line).
fn tilt_summary(results: &[calibrate::ChannelResult]) {
    use calibrate::TiltOutcome;
    let mut angles: Vec<f64> = Vec::new();
    let mut reasons: Vec<(String, usize)> = Vec::new();
    for r in results {
        match &r.tilt {
            TiltOutcome::NotAsked => {}
            // The angle between g and g + t (t's part along g, with --tilt-gain, is a gain change).
            TiltOutcome::Fitted { tilt, .. } => {
                let n = r.gain_vector.normalize();
                let along = n.dot(tilt);
                angles.push((tilt - n * along).norm().atan2(r.gain() + along));
            }
            TiltOutcome::NotFitted { reason, .. } => {
                let key = reason
                    .split(" (F-test")
                    .next()
                    .unwrap_or(reason)
                    .to_string();
                match reasons.iter_mut().find(|(k, _)| *k == key) {
                    Some((_, n)) => *n += 1,
                    None => reasons.push((key, 1)),
                }
            }
        }
    }
    if angles.is_empty() && reasons.is_empty() {
        return;
    }
    angles.sort_by(f64::total_cmp);
    if !angles.is_empty() {
        crate::out!(
            "  {} channels read their designed excitations along a fitted tilt (median {:.2} deg from the single-coil axis)",
            angles.len(),
            angles[angles.len() / 2].to_degrees()
        );
    }
    for (why, n) in reasons {
        crate::out!("  {n} channels without a tilt: {why}");
    }
}

/// The log lines of `--final-fit auto`: how many channels were fitted on their single coils alone
/// and on every response, one line per distinct reason (its numbers left out, so that the groups
/// of one kind share a line).
fn final_fit_summary(results: &[calibrate::ChannelResult]) {
    use calibrate::FinalFitChoice;
    let mut reasons: Vec<(&str, String, usize)> = Vec::new();
    for r in results {
        let (kind, reason) = match &r.final_fit {
            FinalFitChoice::NotAsked => continue,
            FinalFitChoice::AllResponses { reason, .. } => ("every response", reason),
            FinalFitChoice::SingleCoils { reason, .. } => ("the single coils alone", reason),
        };
        if reason == "asked for" {
            continue;
        }
        let key = reason.split(" (").next().unwrap_or(reason).to_string();
        match reasons.iter_mut().find(|(k, w, _)| *k == kind && *w == key) {
            Some((_, _, n)) => *n += 1,
            None => reasons.push((kind, key, 1)),
        }
    }
    for (kind, why, n) in reasons {
        crate::out!("  {n} channels fitted on {kind}: {why}");
    }
}

fn calibrate(args: CalibrateArgs) -> Result<()> {
    let mut options = job_options(&args);
    job::check_options(&options).map_err(refusal)?;
    let mut inputs = vec![args.model, args.responses];
    inputs.extend(args.excitations);
    inputs.extend(args.channels);
    let sd_path = io::sidecar_path(args.responses, "sd");
    inputs.push(&sd_path);
    // The --drives recordings: what is given and the sidecar read.
    let drives = args.coil_scales.as_ref().map_or(&[][..], |s| s.drives);
    let sidecars: Vec<PathBuf> = drives.iter().map(|p| io::raw::sidecar_json(p)).collect();
    inputs.extend(drives.iter().map(PathBuf::as_path));
    inputs.extend(sidecars.iter().map(PathBuf::as_path));
    let mut outputs = vec![args.output];
    outputs.extend(args.positions);
    outputs.extend(args.fit_output);
    outputs.extend(args.coil_scales.as_ref().and_then(|s| s.output));
    check_outputs(&outputs, &inputs)?;
    for o in &outputs {
        check_folder(o)?;
    }
    if let (Some(scales), Some(cli)) = (&mut options.coil_scales, &args.coil_scales) {
        scales.drives = cli
            .drives
            .iter()
            .map(|p| job::RecordedDrives::read(p))
            .collect::<coilcal::Result<_>>()?;
        job::check_options(&options).map_err(refusal)?;
    }
    let loaded = load_checked_model(&args, &options)?;
    let prepared = read_inputs(&args, &loaded, &options)?;
    let started = std::time::Instant::now();
    let outcome = job::calibrate(&loaded, &prepared, &options).map_err(|e| {
        let e = anyhow::Error::new(e);
        if options.coil_scales.is_some() {
            e.context("--coil-scales")
        } else {
            e
        }
    })?;
    let elapsed = started.elapsed();
    drop(prepared);
    if let (Some((scales, report)), Some(o)) = (&outcome.coil_scales, &options.coil_scales) {
        warn_drives(&outcome.warnings);
        scales::report(scales, report, o.prior);
    }
    warn_left_out(&args, &outcome.warnings);
    let results = outcome.results;
    let ok = summary(&args, loaded.field(), &results, elapsed);
    if ok == 0 && !results.is_empty() {
        return Err(anyhow::anyhow!(
            "no channel could be calibrated (see the reasons above); nothing was written"
        ));
    }
    let coil_scales = outcome.coil_scales.map(|(s, _)| s);
    write_outputs(&args, &results, coil_scales.as_deref(), &inputs)?;
    for o in &outputs {
        crate::out!("wrote {}", o.display());
    }
    Ok(())
}

/// The job's options from the command's (the drive recordings are read later, after the output
/// checks).
fn job_options(args: &CalibrateArgs) -> job::Options {
    job::Options {
        stage: if args.first_order_only {
            Stage::FirstOrder
        } else {
            Stage::Full
        },
        joint: args.joint,
        final_fit: args.final_fit,
        designed_tilt: args.designed_tilt,
        tilt_gain: args.tilt_gain,
        keep_all_excitations: args.keep_all_excitations,
        max_excluded: args.max_excluded,
        max_model_nrmse: Some(args.max_model_nrmse),
        coil_scales: args.coil_scales.as_ref().map(|s| job::ScaleOptions {
            prior: s.prior,
            designed: s.designed,
            current_sd: s.current_sd,
            drives: Vec::new(),
        }),
    }
}

/// The `--model` (model.json or geometry.json), a VSH model checked (`check_vsh_model`), a geometric
/// one said how it starts.
fn load_checked_model(args: &CalibrateArgs, options: &job::Options) -> Result<CoilModel> {
    let loaded = load_any_model(args.model)?;
    if loaded.vsh_file().is_some() {
        check_vsh_model(&loaded, args.model, options)?;
    } else {
        crate::out!(
            "  a geometric model has no first-order closed form (Eqs. 5-6): each sensor starts from its nominal \
             geometry in channels.tsv, or from a coarse search over the model's region (also where the fit from the \
             nominal geometry fails its residual test); with responses_sd.tsv each sensor's residual is tested \
             against the noise and the coils' stated model errors (geometry.json model_error, 0 if not stated), \
             which its uncertainty carries"
        );
    }
    Ok(loaded)
}

/// The responses, excitations and channels read, their names checked against the model at their
/// header cells, and prepared for the calibration (`jobs::calibrate::prepare`). The tables
/// themselves are freed on return, before the calibration's own allocations.
fn read_inputs(
    args: &CalibrateArgs,
    loaded: &CoilModel,
    options: &job::Options,
) -> Result<job::Prepared> {
    let model = loaded.field();
    let responses = io::read_responses(args.responses)?;
    let excitations = args.excitations.map(io::read_excitations).transpose()?;
    // Names that must match across files, reported at their header cell.
    if let (Some(path), Some(exc)) = (args.excitations, &excitations) {
        if let Some(bad) = exc.coils.iter().find(|c| !model.coils().contains(c)) {
            return Err(header_cell_error(
                path,
                bad,
                format!("`{bad}` names a coil that the model {} does not have", args.model.display()),
                format!("the model's coils are {}; rename the column, or fit a model whose mapping has this coil", model.coils().join(", ")),
            )
            .into());
        }
    }
    let known = |name: &String| {
        model.coils().contains(name) || excitations.as_ref().is_some_and(|e| e.names.contains(name))
    };
    if let Some(bad) = responses.excitations.iter().find(|n| !known(n)) {
        return Err(header_cell_error(
            args.responses,
            bad,
            format!("`{bad}` is neither a coil of the model nor an excitation{}", match args.excitations {
                Some(p) => format!(" of {}", p.display()),
                None => String::new(),
            }),
            if args.excitations.is_some() {
                "rename the column to a coil or excitation name, or add the excitation to the excitations file".to_string()
            } else {
                "designed excitations (vsh_l1_m0, ...) need --excitations excitations.tsv, the file `coilcal currents` wrote".to_string()
            },
        )
        .into());
    }
    let channels = args.channels.map(io::read_channels).transpose()?;
    if let (Some(path), Some(chs), true) = (args.channels, &channels, unit_check()) {
        let nominal: Vec<Vec3> = chs.iter().filter_map(|c| c.nominal_position).collect();
        io::units::check_positions(path, "nominal channel positions", &nominal)?;
    }
    let input = job::Input {
        model: loaded,
        responses: &responses,
        excitations: excitations.as_ref(),
        channels: channels.as_deref(),
    };
    let prepared = job::prepare(&input, options).with_context(|| {
        format!(
            "{} (with {})",
            args.responses.display(),
            args.excitations
                .map_or("no --excitations".to_string(), |e| e.display().to_string())
        )
    })?;
    for w in &prepared.warnings {
        eprintln!("warning: {w}");
    }
    Ok(prepared)
}

/// The notes of `--drives` (recordings not used, excitations no recording drives, several
/// amplitudes).
fn warn_drives(warnings: &[job::Warning]) {
    for w in warnings {
        match w {
            job::Warning::DrivesUnused(sources) => eprintln!(
                "note: --drives: {} record(s) none of the channels calibrated here, not used: {}",
                sources.len(),
                sources.join(", ")
            ),
            job::Warning::DrivesMissing(names) => eprintln!(
                "warning: --drives: no recording drives {} ({} excitation(s)): their currents' realisation \
                 error is not known (the scale prior alone)",
                names.join(", "),
                names.len()
            ),
            job::Warning::DrivesUnequal(names) => eprintln!(
                "note: --drives: driven at several amplitudes, sized at the smallest: {}",
                names.join(", ")
            ),
            _ => {}
        }
    }
}

/// The warnings of the excitations left out (inconsistent with the single coils, or broken) and of
/// a broken one kept at the `--max-excluded` limit.
fn warn_left_out(args: &CalibrateArgs, warnings: &[job::Warning]) {
    let through = args
        .excitations
        .map_or("the excitations".to_string(), |p| p.display().to_string());
    for w in warnings {
        match w {
            job::Warning::Inconsistent(x) => eprintln!(
                "warning: excitation {} reads {:.3} x what the single-coil responses predict through {through} \
                 (median over {} channels; within {:.1} % expected from noise and drift): a wrong drive amplitude or \
                 wrong currents in {through}; left out (--keep-all-excitations keeps it)",
                x.name,
                x.ratio,
                x.channels,
                100.0 * x.tolerance
            ),
            job::Warning::Broken(x) => eprintln!(
                "warning: excitation {} looks broken and was left out: the other excitations predict its responses \
                 with a median error of {} of their size (a healthy one: a few %); check that coil's connector and \
                 drive (--keep-all-excitations keeps it)",
                x.name,
                job::score_text(x.score)
            ),
            job::Warning::LimitReached {
                excitation: x,
                max_excluded,
                dependent,
            } => eprintln!(
                "warning: excitation {} also looks broken (the others predict its responses with a median error of {:.0} %) \
                 but was kept: the limit of --max-excluded {max_excluded} excitations was reached; {dependent} channels that depend on it \
                 are poor-fit. Check the coils' connectors and drives, or raise --max-excluded",
                x.name,
                100.0 * x.score,
            ),
            _ => {}
        }
    }
}

/// The log of the calibration: how many channels, from which starts, the tilts and final-fit choices,
/// the median uncertainty, and the failures one line per distinct reason. Returns the number of `ok`
/// channels.
fn summary(
    args: &CalibrateArgs,
    model: &dyn CoilField,
    results: &[calibrate::ChannelResult],
    elapsed: std::time::Duration,
) -> usize {
    let ok = results.iter().filter(|r| r.status == Status::Ok).count();
    crate::out!(
        "calibrated {ok} of {} channels ({}, {}) in {:.1} ms",
        results.len(),
        match (args.first_order_only, model.vsh().is_some()) {
            (true, true) => "first-order estimate only",
            (false, true) => "first-order start, then full fit",
            (true, false) => "the start only",
            (false, false) => "full fit from the start below",
        },
        if args.joint {
            "channels of a sensor share a position"
        } else {
            "channels fitted separately"
        },
        elapsed.as_secs_f64() * 1e3
    );
    let starts = [
        (
            Start::FirstOrder,
            "first-order estimate from the recorded excitations",
        ),
        (
            Start::VirtualFirstOrder,
            "first-order estimate from virtual excitations (combinations of the recorded ones)",
        ),
        (Start::Nominal, "nominal geometry of channels.tsv"),
        (
            Start::Search,
            "best points of a coarse search over the model's region",
        ),
    ];
    for (kind, what) in starts {
        let n = results.iter().filter(|r| r.start == kind).count();
        if n > 0 {
            crate::out!("  {n} started from the {what}");
        }
    }
    tilt_summary(results);
    final_fit_summary(results);
    let good: Vec<&calibrate::ChannelResult> =
        results.iter().filter(|r| r.status == Status::Ok).collect();
    if !good.is_empty() && !args.first_order_only {
        let med = |f: &dyn Fn(&calibrate::ChannelResult) -> f64| median_of(&good, f);
        crate::out!(
            "  median one-sigma uncertainty: position {:.3} mm, axis {:.4} deg, gain {:.4} %; median relative residual {:.2e}",
            med(&|r| r.sd_pos) * 1e3,
            med(&|r| r.sd_angle).to_degrees(),
            med(&|r| r.sd_gain) * 100.0,
            med(&|r| r.rel_residual)
        );
    }
    failure_summary(results);
    ok
}

/// The failed channels, one line per distinct reason (on stderr).
fn failure_summary(results: &[calibrate::ChannelResult]) {
    // Indexed by (status, message), not searched: 10^5 failures with distinct messages stay linear.
    let mut reasons: Vec<(Status, &str, Vec<&str>)> = Vec::new();
    let mut reason_index = std::collections::HashMap::new();
    for r in results.iter().filter(|r| r.status != Status::Ok) {
        let msg = r.message.as_deref().unwrap_or_default();
        let i = *reason_index
            .entry((r.status.as_str(), msg))
            .or_insert_with(|| {
                reasons.push((r.status, msg, Vec::new()));
                reasons.len() - 1
            });
        reasons[i].2.push(&r.channel);
    }
    for (status, msg, chans) in &reasons {
        let list = if chans.len() > 6 {
            format!("{} and {} more", chans[..6].join(", "), chans.len() - 6)
        } else {
            chans.join(", ")
        };
        eprintln!("{}: {list}: {msg}", status.as_str());
    }
}

/// Stages and commits calibration.tsv with the optional positions.tsv, fit.tsv and scales.tsv:
/// all of them or none.
fn write_outputs(
    args: &CalibrateArgs,
    results: &[calibrate::ChannelResult],
    coil_scales: Option<&[calibrate::scales::CoilScale]>,
    inputs: &[&Path],
) -> Result<()> {
    let rows: Vec<CalibrationRow> = results.iter().map(calibration_row).collect();
    let mut tx = io::Outputs::new();
    tx.stage_calibration(args.output, &rows)?;
    if let Some(p) = args.positions {
        tx.stage_positions(p, &rows, None, io::export::LengthUnit::Metre)?;
    }
    if let Some(p) = args.fit_output {
        let header = schema::header(&schema::FIT_COLUMNS);
        let rows: Vec<Vec<String>> = results.iter().map(|r| r.fit_row()).collect();
        tx.stage_table(p, &header, &rows)?;
    }
    if let (Some(p), Some(scales)) = (
        args.coil_scales.as_ref().and_then(|s| s.output),
        coil_scales,
    ) {
        let header = schema::header(&schema::SCALES_COLUMNS);
        let rows: Vec<Vec<String>> = scales.iter().map(|s| s.row()).collect();
        tx.stage_table(p, &header, &rows)?;
    }
    commit(tx, inputs)
}
