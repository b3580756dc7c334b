//! `coilcal self-calibrate`: the coils' fields and every channel's geometry and gain from the
//! responses of all channels to all coils, with a few reference channels of known geometry
//! ([`coilcal::calibrate::selfcal`]).

use std::path::{Path, PathBuf};

use anyhow::Result;
use coilcal::calibrate::selfcal;
use coilcal::calibrate::{self, Status};
use coilcal::io;
use coilcal::jobs::self_calibrate as job;
use coilcal::num::fmt_num;
use coilcal::types::CalibrationRow;
use coilcal::Refused;

use super::scales;
use crate::common::{
    calibration_row, check_folder, check_outputs, commit, load_model, median_of, unit_check,
    UsageError,
};

/// The options of `self-calibrate`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Channel responses to every coil (responses.tsv; responses_sd.tsv beside it is used when present).
    #[arg(long)]
    pub responses: PathBuf,
    /// The reference channels: a table with `channel x y z nx ny nz gain` (a calibration.tsv or
    /// truth.tsv; rows whose status is not `ok` are ignored). Their geometry and gain are held.
    #[arg(long)]
    pub references: PathBuf,
    /// Channel metadata: sensors, nominal geometry (the start without --model), exclusions.
    #[arg(long)]
    pub channels: Option<PathBuf>,
    /// Named current patterns the responses refer to (excitations.tsv).
    #[arg(long)]
    pub excitations: Option<PathBuf>,
    /// A prior coil model (model.json, e.g. from a mapping) to start from; at an --lmax of at least
    /// its degree, a model that carries its error estimate is also information (its coefficients,
    /// with their covariance, a prior of the fit). Without it every channel starts from its nominal
    /// geometry in --channels.
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// With --model: its coefficients are the start only, not information on the fit's (for a
    /// mapping the coils may have changed since, e.g. a coil moved or rewound).
    #[arg(long, requires = "model")]
    pub model_start_only: bool,
    /// Highest VSH degree of the estimated coil fields. Default: the --model's degree where it
    /// informs the coefficients (it carries its error estimate, as fit-model writes it, and
    /// --model-start-only is not given), else 3.
    #[arg(long)]
    pub lmax: Option<usize>,
    /// Fit channels of one sensor with their own positions instead of a shared one.
    #[arg(long)]
    pub separate: bool,
    /// The single-coil and the designed-excitation responses are separate recordings whose coil
    /// currents may have drifted apart: fit a scale per coil for the second.
    #[arg(long)]
    pub separate_runs: bool,
    /// Take the sessions from --channels' `session` column (channels recorded together): each
    /// session beyond the first gets its own scale per coil (or one, with --common-drift), so coil-current
    /// drift between sessions does not show as misfit. 51 more unknowns for 3 sessions of 17 coils:
    /// with few references (4-8 on the paper's lab) per-coil drift costs accuracy; --common-drift costs
    /// less.
    #[arg(long, requires = "channels")]
    pub sessions: bool,
    /// With --separate-runs or --sessions: one drift scale per recording common to all coils instead
    /// of one per coil (fewer unknowns; for few references).
    #[arg(long)]
    pub common_drift: bool,
    /// Degrees above --lmax whose fields the sd count as model error (0: the residual-scaled noise
    /// alone). Needs standard errors (responses_sd.tsv).
    #[arg(long, default_value_t = 3)]
    pub tail_degrees: usize,
    /// The sd of every nonzero coil current of every designed excitation of --excitations, in its
    /// units, with a unit (A, mA, uA): the drive's resolution, e.g. a DAC's quantization (a sine of
    /// many steps q at N samples per period: about q·√(2/(3N)); larger for currents of a few steps):
    /// each such current becomes an unknown of the fit, its offset from the table's value with a
    /// prior of this sd, common to all channels of the excitation. Needs responses_sd.tsv.
    #[arg(long, value_parser = scales::parse_current_sd, requires = "excitations")]
    pub current_sd: Option<f64>,
    /// The reference check: each reference sensor is freed in turn and refitted; one that lands farther
    /// from its given geometry than this many sd (the normal deviate of the χ² of its position and gains
    /// against the refit's covariance) says that the references disagree with the data (or that the sd
    /// are too small), and no free channel is then `ok`. Needs three reference sensors or more; with
    /// fewer, or `off` (not checked: saves one refit per reference sensor), the free channels whose fit
    /// passed are `unverified`, not `ok`.
    #[arg(long, default_value = "7", value_parser = parse_reference_check, value_name = "SD|off")]
    pub reference_check: ReferenceCheckArg,
    /// Output (calibration.tsv).
    #[arg(short, long)]
    pub output: PathBuf,
    /// Also write the estimated coil models (model.json).
    #[arg(long)]
    pub model_output: Option<PathBuf>,
}

/// `--reference-check`: a limit in sd, or off.
#[derive(Clone, Copy, Debug)]
pub struct ReferenceCheckArg(pub Option<f64>);

/// `--reference-check`: a number of sd > 0, or `off`.
fn parse_reference_check(s: &str) -> Result<ReferenceCheckArg, String> {
    let t = s.trim();
    if t.eq_ignore_ascii_case("off") {
        return Ok(ReferenceCheckArg(None));
    }
    t.parse::<f64>()
        .ok()
        .filter(|x| x.is_finite() && *x > 0.0)
        .map(|x| ReferenceCheckArg(Some(x)))
        .ok_or_else(|| format!("`{s}` is not a number of sd > 0 (e.g. 5), nor `off`"))
}

/// What the reference check found (`--reference-check`).
fn report_reference_check(rep: &selfcal::SelfCalReport, limit: Option<f64>) {
    let (Some(limit), Some(first)) = (limit, rep.reference_checks.first()) else {
        return;
    };
    match rep.references_consistent {
        None if rep.reference_checks.len() < 3 => eprintln!(
            "warning: the references could not be checked against each other ({} reference sensors; {}): \
             nothing here tells a reference whose given geometry the responses contradict, so no free channel is \
             `ok` (they are `unverified`); give three reference sensors or more",
            rep.reference_checks.len(),
            first.describe()
        ),
        None => {
            eprintln!(
                "warning: the references could not be checked against each other: no refit of a freed reference \
                 sensor could be judged, so nothing here tells a reference whose given geometry the responses \
                 contradict, and no free channel is `ok` (they are `unverified`):"
            );
            for c in &rep.reference_checks {
                eprintln!("  {}", c.describe());
            }
        }
        Some(true) => {
            let (worst, freed) = rep
                .largest_reference_deviate()
                .expect("judged, so one was freed");
            crate::out!(
                "  reference check: each of {freed} reference sensors, freed and refitted, lands within {} sd of its \
                 given geometry (largest: {}; a negative deviate: χ² below its degrees of freedom, sd larger \
                 than the errors)",
                fmt_num(limit),
                worst.describe()
            );
        }
        Some(false) => {
            eprintln!(
                "warning: reference check failed: a reference sensor, freed and refitted, lands more than {} sd from \
                 its given geometry, so no free channel is `ok`:",
                fmt_num(limit)
            );
            for c in &rep.reference_checks {
                eprintln!("  {}", c.describe());
            }
        }
    }
}

pub fn run(args: Args) -> Result<()> {
    let mut inputs: Vec<&Path> = vec![&args.responses, &args.references];
    inputs.extend(args.channels.as_deref());
    inputs.extend(args.excitations.as_deref());
    inputs.extend(args.model.as_deref());
    let sd_path = io::sidecar_path(&args.responses, "sd");
    inputs.push(&sd_path);
    let mut outputs: Vec<&Path> = vec![&args.output];
    outputs.extend(args.model_output.as_deref());
    check_outputs(&outputs, &inputs)?;
    for o in &outputs {
        check_folder(o)?;
    }
    let responses = io::read_responses(&args.responses)?;
    let excitations = args
        .excitations
        .as_deref()
        .map(io::read_excitations)
        .transpose()?;
    let channels = args
        .channels
        .as_deref()
        .map(io::read_channels)
        .transpose()?;
    let references = io::read_calibration(&args.references)?;
    let prior = args.model.as_deref().map(load_model).transpose()?;
    let input = job::Input {
        responses: &responses,
        references: &references,
        references_source: &args.references,
        channels: channels.as_deref(),
        excitations: excitations.as_ref(),
        prior: prior.as_ref(),
    };
    let options = job::Options {
        lmax: args.lmax,
        joint: !args.separate,
        separate_runs: args.separate_runs,
        sessions: args.sessions,
        common_drift: args.common_drift,
        tail_degrees: args.tail_degrees,
        current_sd: args.current_sd,
        reference_check: args.reference_check.0,
        check_units: unit_check(),
        mapping_information: !args.model_start_only,
    };
    let lmax = options.degree(prior.as_ref());
    let prepared = job::prepare(&input, &options).map_err(|e| refusal(e, &args, lmax, &sd_path))?;
    let started = std::time::Instant::now();
    // The fit refuses too (a degree the channels cannot carry, from the nominal geometry): its
    // refusals in this command's words, its other errors as they are.
    let out = job::fit(&input, &prepared, &options).map_err(|e| match e {
        coilcal::Error::Refused(_) => refusal(e, &args, lmax, &sd_path),
        other => other.into(),
    })?;
    warn(&args, &out.warnings);
    let rep = &out.report;
    report_fit(rep, lmax, started.elapsed());
    let results = &out.results;
    report_uncertainty(&args, lmax, rep, results);
    report_reference_check(rep, args.reference_check.0);
    say_statuses(results);
    // A run that calibrates none of its free channels has failed, whatever it writes of the references.
    out.check().map_err(|e| refusal(e, &args, lmax, &sd_path))?;
    write_outputs(&args, &out, &inputs)?;
    for o in &outputs {
        crate::out!("wrote {}", o.display());
    }
    Ok(())
}

/// The job's warnings in the words of this command.
fn warn(args: &Args, warnings: &[job::Warning]) {
    let references = args.references.display();
    for w in warnings {
        match w {
            // The library's words, named by the references file.
            job::Warning::ReferencesNotOk(_) | job::Warning::ReferencesWithoutResponses(_) => {
                eprintln!("warning: {references}: {w}")
            }
            job::Warning::OneSession => eprintln!(
                "warning: --sessions: every channel of {} is in one session (no `session` column, or one value): \
                 no drift between sessions is fitted",
                args.channels
                    .as_deref()
                    .map_or("--channels".into(), |p| p.display().to_string())
            ),
            _ => eprintln!("warning: {w}"),
        }
    }
}

/// The job's refusals in the words of this command; an assembly error named by its responses file.
fn refusal(e: coilcal::Error, args: &Args, lmax: usize, sd_path: &Path) -> anyhow::Error {
    let references = args.references.display();
    let refused = match e {
        coilcal::Error::Refused(r) => r,
        coilcal::Error::File(f) => return f.into(),
        other => return anyhow::Error::from(other).context(args.responses.display().to_string()),
    };
    let text = match refused {
        Refused::CurrentSdWithoutNoise => format!(
            "--current-sd: {} has no standard errors beside it ({}): the current errors are counted against \
             the noise the standard errors give; write responses_sd.tsv (coilcal lockin does) or leave out \
             --current-sd",
            args.responses.display(),
            sd_path.display()
        ),
        Refused::BadReference {
            channel,
            row,
            position,
            axis_length,
            gain,
        } => format!(
            "{references}: reference `{channel}` (data row {row}) needs a finite position, a unit axis and a positive gain; it has \
             ({}, {}, {}), axis length {axis_length:.3}, gain {}: a reference's geometry and gain must be known",
            fmt_num(position[0]),
            fmt_num(position[1]),
            fmt_num(position[2]),
            fmt_num(gain)
        ),
        Refused::NoSingleCoil => format!(
            "{}: no single-coil column: without --model the coils are the response columns that are not \
             excitations of --excitations",
            args.responses.display()
        ),
        Refused::NoReferenceMatches {
            references: names,
            examples,
        } => format!(
            "{references}: none of its {} reference channels ({}{}) is a channel of the responses (e.g. {}): the \
             reference rows' `channel` must name the responses' channels exactly (case-sensitive)",
            names.len(),
            names.iter().take(6).cloned().collect::<Vec<_>>().join(", "),
            if names.len() > 6 { ", ..." } else { "" },
            examples.join(", ")
        ),
        Refused::SwappedReferenceAxes(pairs) => format!(
            "{references}: the axes of reference channels look swapped ({}): each is more than 60° from its own nominal axis \
             (channels.tsv) and within 30° of another channel's of its sensor; give every reference row its own \
             channel's axis",
            pairs.join("; ")
        ),
        r @ Refused::SelfCalDegree { .. } => {
            let Refused::SelfCalDegree { carries, .. } = &r else {
                unreachable!("matched")
            };
            format!(
                "--lmax {lmax}: {r}{}",
                match carries {
                    Some(l) => format!(" (--lmax {l}, or --model with a mapping model to inform the coefficients)"),
                    None => String::new(),
                }
            )
        }
        Refused::NoFreeChannel => {
            return anyhow::anyhow!(
                "no free channel could be calibrated (see the reasons above): only the references have a geometry; \
                 nothing was written"
            )
        }
        other => return coilcal::Error::Refused(other).into(),
    };
    UsageError(text).into()
}

/// The log of the fit: its size, how well the references fix the gauge, the residual.
fn report_fit(rep: &selfcal::SelfCalReport, lmax: usize, elapsed: std::time::Duration) {
    crate::out!(
        "self-calibrated {} channels with {} references in {:.2} s ({} LM iterations{}): {} unknowns (coil \
         coefficients at lmax {}, positions, gains) from {} independent responses",
        rep.fitted,
        rep.references,
        elapsed.as_secs_f64(),
        rep.iterations,
        if rep.converged {
            ""
        } else {
            ", NOT converged"
        },
        rep.unknowns,
        lmax,
        rep.data
    );
    if rep.informed > 0 {
        crate::out!(
            "  the mapping model (--model) informs {} coefficients, its covariance (model.json's `error`) \
             scaled by {:.2} in sd to what the array's responses say of it (chi2 {:.0} at the solution)",
            rep.informed,
            rep.prior_scale,
            rep.prior_chi2
        );
    }
    crate::out!(
        "  the responses determine the array and the coil fields up to a similarity (3 translations, 3 rotations, \
         a dilation) and a common gain scale; the references fix these 8 (singular values of their gauge matrix \
         {:.2} .. {:.2}: small means weakly fixed)",
        rep.gauge_singular_values.first().copied().unwrap_or(f64::NAN),
        rep.gauge_singular_values.last().copied().unwrap_or(f64::NAN)
    );
    crate::out!(
        "  weighted residual sd {:.2e}, coil nRMSE {:.2e} .. {:.2e}, condition of the coefficients given the channels {:.1e}",
        rep.residual_sd,
        rep.coil_nrmse.iter().copied().fold(f64::INFINITY, f64::min),
        rep.coil_nrmse.iter().copied().fold(0.0, f64::max),
        rep.condition
    );
}

/// The median uncertainty of the fitted channels and what their sd count (noise, current errors,
/// fields above lmax), with the warnings of what they leave out.
fn report_uncertainty(
    args: &Args,
    lmax: usize,
    rep: &selfcal::SelfCalReport,
    results: &[calibrate::ChannelResult],
) {
    // Every fitted channel (a failed reference check leaves them `poor-fit`, one that could not run
    // `unverified`, with sd).
    let good: Vec<&calibrate::ChannelResult> = results
        .iter()
        .filter(|r| r.status.is_estimated() && r.sd_pos > 0.0)
        .collect();
    if !good.is_empty() {
        let med = |f: &dyn Fn(&calibrate::ChannelResult) -> f64| median_of(&good, f);
        crate::out!(
            "  median one-sigma uncertainty of the fitted channels: position {:.3} mm, axis {:.4} deg, gain {:.4} %",
            med(&|r| r.sd_pos) * 1e3,
            med(&|r| r.sd_angle).to_degrees(),
            med(&|r| r.sd_gain) * 100.0
        );
        if rep.current_error_share > 0.0 {
            crate::out!(
                "  the designed excitations' current errors (sd {} A each{}) explain {:.0} % of the residual, \
                 counted in the sd as common to all channels of an excitation (fitted together with the fields \
                 above lmax, from the residual's part in the current errors' directions)",
                fmt_num(args.current_sd.unwrap_or(f64::NAN)),
                if rep.current_error_scale > 1.0 {
                    format!(", times {:.2} as the residual needs", rep.current_error_scale)
                } else {
                    String::new()
                },
                rep.current_error_share * 100.0
            );
        }
        if rep.fitted_currents > 0 {
            let offsets: Vec<f64> = rep
                .current_offsets
                .iter()
                .flatten()
                .copied()
                .filter(|x| *x != 0.0)
                .collect();
            let rms =
                (offsets.iter().map(|x| x * x).sum::<f64>() / offsets.len().max(1) as f64).sqrt();
            crate::out!(
                "  the designed excitations' {} coil currents fitted as unknowns (prior sd {} A each): RMS offset \
                 {} A from the table's; their uncertainty is in the sd",
                rep.fitted_currents,
                fmt_num(args.current_sd.unwrap_or(f64::NAN)),
                fmt_num(rms)
            );
        }
        if rep.known_noise && rep.model_error_share > 0.0 {
            crate::out!(
                "  the sd count the noise (x {:.2}), the coefficients' uncertainty and the fields above lmax {} \
                 ({:.0} % of the residual, from the fitted spectrum's decay)",
                rep.noise_scale,
                lmax,
                rep.model_error_share * 100.0
            );
        } else if rep.current_error_share == 0.0 && rep.fitted_currents == 0 {
            eprintln!(
                "warning: these sd count the noise (scaled by the residual) and the coefficients' uncertainty, \
                 not the coil fields above lmax {}{}: where those matter the sd are too small (3 to 11 times on \
                 simulated helmets); check that the estimates hold at lmax {}",
                lmax,
                if rep.known_noise {
                    ""
                } else {
                    " (counting those needs the responses' standard errors, responses_sd.tsv)"
                },
                lmax + 1
            );
        }
        if rep.known_noise && rep.noise_scale > 3.0 {
            eprintln!(
                "warning: the residual is {:.1} times the noise beyond what the fields above lmax explain: an \
                 error the model does not have (current drift between recordings: --separate-runs; the \
                 resolution of the coil currents: --current-sd) is spread over every sd as if it were noise, \
                 and those sd are then likely too large",
                rep.noise_scale
            );
        }
        if rep.runs.len() > 1 {
            let worst = rep
                .drift
                .iter()
                .flatten()
                .fold(0.0f64, |a, d| a.max(d.abs()));
            crate::out!(
                "  {} recordings ({}); the coil currents of the others differ from the first's by up to {:.3} %",
                rep.runs.len(),
                rep.runs.join(", "),
                worst * 100.0
            );
        }
    }
}

/// The channels not `ok`, one line per status and reason (on stderr).
fn say_statuses(results: &[calibrate::ChannelResult]) {
    let mut said: Vec<(Status, &str, Vec<&str>)> = Vec::new();
    for r in results.iter().filter(|r| r.status != Status::Ok) {
        let why = r.message.as_deref().unwrap_or_default();
        match said
            .iter_mut()
            .find(|(s, m, _)| *s == r.status && *m == why)
        {
            Some((_, _, names)) => names.push(&r.channel),
            None => said.push((r.status, why, vec![&r.channel])),
        }
    }
    for (status, why, names) in &said {
        let who = if names.len() == 1 {
            names[0].to_string()
        } else {
            format!(
                "{} channels ({}{})",
                names.len(),
                names.iter().take(6).copied().collect::<Vec<_>>().join(", "),
                if names.len() > 6 { ", ..." } else { "" }
            )
        };
        eprintln!("{}: {who}: {why}", status.as_str());
    }
}

/// Stages and commits calibration.tsv and, with `--model-output`, the estimated coil models.
fn write_outputs(args: &Args, out: &job::Outcome, inputs: &[&Path]) -> Result<()> {
    let rows: Vec<CalibrationRow> = out.results.iter().map(calibration_row).collect();
    let mut tx = io::Outputs::new();
    tx.stage_calibration(&args.output, &rows)?;
    if let Some(path) = &args.model_output {
        tx.stage_model(path, &out.model_file())?;
    }
    commit(tx, inputs)
}
