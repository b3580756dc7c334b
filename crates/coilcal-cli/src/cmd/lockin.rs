//! `coilcal lockin`: response amplitudes from a raw recording by lock-in detection.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::ValueEnum;
use coilcal::io;
use coilcal::jobs::lockin::{self as job, Warning};
use coilcal::num::fmt_num;
use coilcal::{Error, Refused};

use super::options::{line_frequency, number_in};
use crate::common::{check_folder, check_outputs, commit, UsageError};
use crate::report::{sci, table};

/// The options of `lockin`.
#[derive(clap::Args, Debug)]
pub struct Args {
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
    /// Set a channel's responses at a drive frequency to n/a when its coils there see it at phases
    /// more than this far apart (RMS, degrees) and significantly so: a cross-axis projection error.
    #[arg(long, value_name = "DEG", default_value_t = 2.0, value_parser = spread)]
    max_phase_spread: f64,
    /// Keep the responses at each drive's own frequency: do not fit each channel's first-order
    /// response to its phases nor divide |H(f)| out.
    #[arg(long)]
    no_frequency_response: bool,
    /// The acquisition chain's latency (s), common to every channel, with which the phases are read
    /// (it cannot be told from the sensors' own lag).
    #[arg(long, value_name = "S", default_value_t = 0.0, value_parser = latency)]
    latency: f64,
    /// The frequency (Hz) at which the responses are given (0: DC).
    #[arg(long, value_name = "HZ", default_value_t = 0.0, value_parser = reference_frequency)]
    reference_frequency: f64,
    /// Output (responses.tsv; responses_sd.tsv, responses_quadrature.tsv, responses_phase.tsv and
    /// responses_frequency_response.tsv beside it).
    #[arg(short, long)]
    output: PathBuf,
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

fn correlation(s: &str) -> Result<f64, String> {
    number_in(
        s,
        |x| (-1.0..=1.0).contains(&x),
        "a correlation from -1 to 1",
    )
}

fn spread(s: &str) -> Result<f64, String> {
    number_in(
        s,
        |x| x > 0.0 && x <= 90.0,
        "an angle above 0 and at most 90 (degrees)",
    )
}

fn latency(s: &str) -> Result<f64, String> {
    number_in(s, |x| (0.0..=1.0).contains(&x), "a latency from 0 to 1 (s)")
}

fn reference_frequency(s: &str) -> Result<f64, String> {
    number_in(
        s,
        |x| (0.0..=1e6).contains(&x),
        "a frequency from 0 to 1e6 (Hz)",
    )
}

/// `coilcal lockin`.
pub fn run(args: Args) -> Result<()> {
    let sidecar = io::raw::sidecar_json(&args.recording);
    let inputs = [args.recording.as_path(), sidecar.as_path()];
    // Every file lockin writes: NAME, NAME_sd, NAME_quadrature, NAME_phase (and the NAME_quadrature_sd
    // it removes).
    let sd = io::sidecar_path(&args.output, "sd");
    let quadrature = io::sidecar_path(&args.output, "quadrature");
    let quadrature_sd = io::sidecar_path(&quadrature, "sd");
    let phase = io::sidecar_path(&args.output, "phase");
    let response = io::sidecar_path(&args.output, "frequency_response");
    check_outputs(
        &[
            &args.output,
            &sd,
            &quadrature,
            &quadrature_sd,
            &phase,
            &response,
        ],
        &inputs,
    )?;
    check_folder(&args.output)?;
    let line_frequency = line_frequency(&args.line_frequency)?;
    let options = job::Options {
        line_frequency,
        harmonics: args.harmonics,
        slope: !args.no_slope,
        amplitude_slope: args.amplitude_slope.into(),
        allow_line_collision: args.allow_line_collision,
        min_correlation: args.min_correlation,
        max_phase_spread: args.max_phase_spread.to_radians(),
        frequency_response: !args.no_frequency_response,
        latency: args.latency,
        reference_frequency: args.reference_frequency,
    };
    job::check_options(&options).map_err(refusal)?;
    let rec = io::read_recording(&args.recording)?;
    let outcome = job::run(&job::Input { recording: &rec }, &options)
        .map_err(refusal)
        .with_context(|| format!("lock-in detection of {}", args.recording.display()))?;
    let result = &outcome.result;
    let (low, other): (Vec<&Warning>, Vec<&Warning>) = outcome
        .warnings
        .iter()
        .partition(|w| matches!(w, Warning::LowCorrelation { .. }));
    other.into_iter().for_each(say);
    crate::out!(
        "{} channels, {} excitations, {:.1} s at {} Hz:",
        rec.channels.len(),
        rec.excitations.len(),
        rec.duration(),
        rec.sampling_frequency
    );
    let rows: Vec<Vec<String>> = result
        .windows
        .iter()
        .map(|w| {
            vec![
                w.excitation.clone(),
                format!("{}", w.samples.len()),
                w.terms.to_string(),
                if w.concurrent.is_empty() {
                    "-".into()
                } else {
                    w.concurrent.join(",")
                },
                sci(w.condition),
                format!("{:.2}", w.phase_lag.to_degrees()),
            ]
        })
        .collect();
    table(
        &[
            "excitation",
            "samples",
            "terms",
            "concurrent drives",
            "condition",
            "phase lag (deg)",
        ]
        .map(String::from),
        &rows,
    );
    low.into_iter().for_each(say);
    let mut tx = io::Outputs::new();
    tx.stage_responses(&args.output, &result.responses)?;
    tx.stage_responses(&quadrature, &result.quadrature)?;
    let header: Vec<String> = coilcal::schema::PHASE_COLUMNS.map(String::from).to_vec();
    tx.stage_table(&phase, &header, &result.phase_rows())?;
    if outcome.frequency_response.is_empty() {
        tx.stage_removal(&response)?;
    } else {
        let header: Vec<String> = coilcal::schema::FREQUENCY_RESPONSE_COLUMNS
            .map(String::from)
            .to_vec();
        let rows = coilcal::lockin::response::rows(&rec.channels, &outcome.frequency_response);
        tx.stage_table(&response, &header, &rows)?;
    }
    commit(tx, &inputs)?;
    let corrected = outcome
        .frequency_response
        .iter()
        .filter(|r| r.corrected)
        .count();
    crate::out!(
        "wrote {} (+ _sd, _quadrature and _phase: one-sigma errors, out-of-phase amplitudes and each \
         channel's phase per drive frequency)",
        args.output.display()
    );
    if corrected > 0 {
        crate::out!(
            "{corrected} channels lag their drives: their responses are read at {} through their \
             fitted first-order response (_frequency_response)",
            if args.reference_frequency == 0.0 {
                "DC".to_string()
            } else {
                format!("{} Hz", fmt_num(args.reference_frequency))
            }
        );
    }
    Ok(())
}

/// A warning of the job on stderr, in the command line's words.
fn say(w: &Warning) {
    match w {
        Warning::LineCollision { excitation, at } => {
            let at: Vec<String> = at.iter().map(|f| fmt_num(*f)).collect();
            eprintln!(
                "warning: excitation {excitation} is driven at the mains frequency {} Hz (accepted with --allow-line-collision): \
                 its responses include the mains pickup there",
                at.join(", ")
            );
        }
        Warning::LowCorrelation {
            channel,
            excitation,
            correlation,
            min,
        } => eprintln!(
            "warning: {channel} / {excitation}: correlation {correlation:.3} with the drive reference is below --min-correlation {min}; response set to n/a"
        ),
        Warning::PhaseInconsistent { .. } => {
            eprintln!("warning: {w} (--max-phase-spread)")
        }
        Warning::OneFrequency { .. } => eprintln!("warning: {w} (--latency)"),
        _ => eprintln!("warning: {w}"),
    }
}

/// The job's refusals in the command line's words (exit code 2); other errors as they are.
fn refusal(e: Error) -> anyhow::Error {
    match &e {
        Error::Refused(Refused::MinCorrelationRange { given }) => UsageError(format!(
            "--min-correlation must be between -1 and 1, got {}",
            fmt_num(*given)
        ))
        .into(),
        Error::Refused(r @ Refused::LineCollision { .. }) => {
            UsageError(format!("{r} (--allow-line-collision)")).into()
        }
        _ => e.into(),
    }
}
