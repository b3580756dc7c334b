//! `coilcal track`: sliding-window tracking of a moving array from a multiplexed recording
//! (`coilcal::track`), offline or while the recording is being written (`--follow`).

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use clap::ValueEnum;

use coilcal::io;
use coilcal::jobs::track as job;
use coilcal::num::fmt_num;
use coilcal::schema;
use coilcal::track::{self, Prior, Session, Step, Tracker, Update};
use coilcal::Refused;

use super::options::{line_frequency, non_negative, number_in, positive};
use crate::common::{check_folder, check_outputs, commit, load_model, UsageError};

/// The options of `track`.
#[derive(clap::Args, Debug)]
pub struct Args {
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
    /// Each channel's frequency response (NAME_frequency_response.tsv from `coilcal lockin`):
    /// sensors that lag their drives are read at DC, as the calibration's gains are.
    #[arg(long, value_name = "FILE")]
    frequency_response: Option<PathBuf>,
    /// Read the recording while it is being written (FORMATS.md), printing each update.
    #[arg(long)]
    follow: bool,
    /// With --follow: stop after this many seconds without new samples.
    #[arg(long, default_value_t = 10.0, value_parser = positive)]
    idle: f64,
    /// Output (track.tsv).
    #[arg(short, long)]
    output: PathBuf,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
pub(crate) enum UpdateArg {
    /// Eqs. 5-6 with the models re-expanded about the previous position (LM where its estimate is
    /// not the window's minimum).
    FirstOrder,
    /// A few Levenberg-Marquardt iterations of Eq. 2 with the full models.
    Lm,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
pub(crate) enum PriorArg {
    /// Each window on its own.
    None,
    /// Constant position (random walk).
    Position,
    /// Constant velocity (white acceleration).
    Velocity,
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

fn probability(s: &str) -> Result<f64, String> {
    number_in(
        s,
        |x| x > 0.0 && x < 1.0,
        "a probability between 0 and 1 (exclusive)",
    )
}

/// `coilcal track`.
pub fn run(args: Args) -> Result<()> {
    track(TrackArgs {
        recording: &args.recording,
        model: &args.model,
        calibration: &args.calibration,
        window: args.window,
        step: args.step,
        update: super::options::library_word(args.update),
        prior: super::options::library_word(args.prior),
        process_noise: args.process_noise,
        axis_noise: args.axis_noise,
        false_alarm: args.false_alarm,
        rigid: args.rigid.as_deref(),
        line_frequency: &args.line_frequency,
        harmonics: args.harmonics,
        frequency_response: args.frequency_response.as_deref(),
        follow: args.follow,
        idle: args.idle,
        output: &args.output,
    })
}

/// How long `--follow` waits between reads of the growing file.
const POLL: Duration = Duration::from_millis(100);

pub struct TrackArgs<'a> {
    pub recording: &'a Path,
    pub model: &'a Path,
    pub calibration: &'a Path,
    pub window: f64,
    pub step: f64,
    pub update: Update,
    pub prior: Prior,
    pub process_noise: f64,
    pub axis_noise: f64,
    pub false_alarm: f64,
    pub rigid: Option<&'a Path>,
    pub line_frequency: &'a str,
    pub harmonics: usize,
    pub frequency_response: Option<&'a Path>,
    pub follow: bool,
    pub idle: f64,
    pub output: &'a Path,
}

/// Rows of track.tsv for one step; `coils` the model's coil names (for the `reason` column).
pub fn track_rows(step: &Step, tracker: &Tracker, coils: &[String]) -> Vec<Vec<String>> {
    step.channels
        .iter()
        .zip(tracker.channels())
        .map(|(c, s)| {
            let g = c.gain_vector.norm();
            let n = c.gain_vector / g;
            let mut row = vec![fmt_num(step.time), s.name.clone(), s.sensor.clone()];
            row.extend(c.position.iter().map(|v| fmt_num(*v)));
            row.extend(n.iter().map(|v| fmt_num(*v)));
            row.extend([g, c.sd_pos, c.rel_residual, c.misfit, c.noise_ratio].map(fmt_num));
            row.push(c.status.as_str().to_string());
            row.push(
                c.flag
                    .map_or_else(|| "-".to_string(), |f| f.describe(coils)),
            );
            row
        })
        .collect()
}

/// The head-movement row of one step: its movement, or `n/a` when fewer than three non-collinear
/// sensors were updated.
pub fn head_row(time: f64, head: Option<&track::HeadPosition>) -> Vec<String> {
    let mut row = vec![fmt_num(time)];
    match head {
        Some(h) => {
            row.extend(h.translation.iter().map(|v| fmt_num(v * 1e3)));
            row.extend(h.rotation.iter().map(|v| fmt_num(v.to_degrees())));
            row.push(fmt_num(h.translation.norm() * 1e3));
            row.push(fmt_num(h.rotation.norm().to_degrees()));
            row.extend(h.quaternion.iter().map(|v| fmt_num(*v)));
            row.push(fmt_num(h.rms * 1e3));
            row.push(h.sensors.to_string());
        }
        None => {
            row.extend((0..12).map(|_| "n/a".to_string()));
            row.push("0".into());
        }
    }
    row
}

/// The job's options from the command's.
fn job_options(args: &TrackArgs) -> Result<job::Options> {
    let line_frequency = line_frequency(args.line_frequency)?;
    Ok(job::Options {
        window: args.window,
        step: args.step,
        update: args.update,
        prior: args.prior,
        process_noise: args.process_noise,
        axis_noise: args.axis_noise,
        false_alarm: args.false_alarm,
        line_frequency,
        harmonics: args.harmonics,
        rigid: args.rigid.is_some(),
        sensor_responses: match args.frequency_response {
            Some(path) => io::read_frequency_response(path)?,
            None => Vec::new(),
        },
    })
}

/// The tables being written (streamed into the transaction's staged temporaries, so that a long
/// recording's rows are not held in memory).
struct Trace {
    rows: io::TableWriter,
    head: Option<io::TableWriter>,
    coils: Vec<String>,
    /// The first write error; the rows after it are dropped.
    error: Option<coilcal::error::FileError>,
    /// Warnings printed so far.
    warned: usize,
}

impl Trace {
    fn new(tx: &mut io::Outputs, args: &TrackArgs, coils: &[String]) -> Result<Self> {
        let rows = tx.open_table(args.output, &schema::header(&schema::TRACK_COLUMNS))?;
        let head = args
            .rigid
            .map(|p| tx.open_table(p, &schema::header(&schema::HEAD_COLUMNS)))
            .transpose()?;
        Ok(Trace {
            rows,
            head,
            coils: coils.to_vec(),
            error: None,
            warned: 0,
        })
    }

    fn write(&mut self, head: bool, row: &[String]) {
        let table = if head {
            self.head.as_mut()
        } else {
            Some(&mut self.rows)
        };
        if let (None, Some(t)) = (&self.error, table) {
            self.error = t.row(row).err();
        }
    }

    /// Writes a step's rows (and with `--rigid` its head row), and with `print` its line.
    fn add(
        &mut self,
        step: &Step,
        tracker: &Tracker,
        head: Option<&track::HeadPosition>,
        print: bool,
    ) {
        for row in track_rows(step, tracker, &self.coils) {
            self.write(false, &row);
        }
        let ok = step
            .channels
            .iter()
            .filter(|c| c.status == coilcal::calibrate::Status::Ok)
            .count();
        let mut line = format!("t = {:8.3} s  ok {ok}/{}", step.time, step.channels.len());
        if self.head.is_some() {
            match head {
                Some(h) => line.push_str(&format!(
                    "  head {:.3} mm {:.3} deg (rms {:.3} mm)",
                    h.translation.norm() * 1e3,
                    h.rotation.norm().to_degrees(),
                    h.rms * 1e3
                )),
                None => line.push_str("  head n/a (fewer than 3 sensors)"),
            }
            self.write(true, &head_row(step.time, head));
        }
        if print {
            crate::out!("{line}");
        }
    }

    /// Prints the session's warnings not printed yet.
    fn warn(&mut self, session: &Session) {
        for w in &session.warnings()[self.warned..] {
            eprintln!("warning: {w}");
        }
        self.warned = session.warnings().len();
    }

    /// Stages the tables into `tx`.
    fn close(self, tx: &mut io::Outputs) -> Result<()> {
        if let Some(e) = self.error {
            return Err(e.into());
        }
        tx.close_table(self.rows)?;
        if let Some(h) = self.head {
            tx.close_table(h)?;
        }
        Ok(())
    }
}

/// The job's steps 1 and 2 for a recording with `channels`, `drives` and `fs`: the calibrated
/// channels (a channel the calibration lacks, or none `ok`: refused in the words of this command)
/// and the refusal of drives that leave part of the recording untracked. Errors other than these
/// get `context` (offline: "tracking RECORDING").
fn prepare(
    args: &TrackArgs,
    model: &coilcal::model::Model,
    calibration: &[coilcal::types::CalibrationRow],
    (channels, drives, fs): (&[String], &[coilcal::types::Drive], f64),
    context: Option<String>,
) -> Result<job::Prepared> {
    let prepared = job::prepare(model, calibration, channels, drives, fs)
        .map_err(|e| refusal(e, args, context.clone()))?;
    for w in &prepared.warnings {
        if let job::Warning::NotTracked { channel, status } = w {
            eprintln!(
                "warning: channel {channel} is `{status}` in {}: not tracked",
                args.calibration.display()
            );
        }
    }
    Ok(prepared)
}

/// The job's refusals in the words of this command; other errors with `context`.
fn refusal(e: coilcal::Error, args: &TrackArgs, context: Option<String>) -> anyhow::Error {
    let calibration = args.calibration.display();
    match e {
        coilcal::Error::Refused(Refused::Uncalibrated { channel }) => UsageError(format!(
            "channel `{channel}` of the recording is not in {calibration}; calibrate every channel of the array \
             first (coilcal calibrate), or remove the channel from the recording"
        ))
        .into(),
        coilcal::Error::Refused(Refused::NothingToTrack) => UsageError(format!(
            "no channel of the recording is `ok` in {calibration}: nothing to track"
        ))
        .into(),
        coilcal::Error::Refused(Refused::Shortened {
            drive,
            from,
            to,
            span,
        }) => anyhow::anyhow!(
            "tracking {}: {}; give every drive the whole recording (fix the sidecar `{}` if the \
             drives ran throughout), or cut the recording to the time all drives are on",
            args.recording.display(),
            track::Warning::Shortened {
                drive,
                from,
                to,
                span
            },
            io::raw::sidecar_json(args.recording).display()
        ),
        coilcal::Error::Refused(Refused::NoCompleteWindow { .. }) => UsageError(format!(
            "{} holds no complete window of {} s: nothing tracked",
            args.recording.display(),
            fmt_num(args.window)
        ))
        .into(),
        coilcal::Error::Refused(Refused::NothingTracked { windows }) => anyhow::anyhow!(
            "tracking {}: no channel was ok in any of the {windows} windows (see the warnings above and the \
             statuses in a run with fewer windows); nothing written",
            args.recording.display(),
        ),
        other => match context {
            Some(c) => anyhow::Error::from(other).context(c),
            None => other.into(),
        },
    }
}

fn track(args: TrackArgs) -> Result<()> {
    let sidecar = io::raw::sidecar_json(args.recording);
    let inputs: Vec<&Path> = [
        args.recording,
        sidecar.as_path(),
        args.model,
        args.calibration,
    ]
    .into_iter()
    .chain(args.frequency_response)
    .collect();
    let outputs: Vec<&Path> = std::iter::once(args.output).chain(args.rigid).collect();
    check_outputs(&outputs, &inputs)?;
    for o in &outputs {
        check_folder(o)?;
    }
    let options = job_options(&args)?;
    let model = load_model(args.model)?;
    let calibration = io::read_calibration(args.calibration)?;
    let mut tx = io::Outputs::new();
    let context = || format!("tracking {}", args.recording.display());
    let (duration, trace, tally) = if !args.follow {
        let rec = io::read_recording(args.recording)?;
        let channels = (
            &rec.channels[..],
            &rec.excitations[..],
            rec.sampling_frequency,
        );
        let prepared = prepare(&args, &model, &calibration, channels, Some(context()))?;
        let mut session = prepared
            .session(&options)
            .map_err(|e| refusal(e, &args, Some(context())))?;
        let mut trace = Trace::new(&mut tx, &args, &prepared.model.coils)?;
        let mut tally = job::Tally::default();
        job::advance(
            &mut session,
            rec.data.view(),
            0,
            &mut tally,
            &options,
            &mut |s, t, h| trace.add(s, t, h, false),
        )
        .with_context(context)?;
        trace.warn(&session);
        (rec.duration(), trace, tally)
    } else {
        follow(&args, &model, &calibration, &options, &mut tx)?
    };
    let tally = tally
        .finish(args.window)
        .map_err(|e| refusal(e, &args, None))?;
    trace.close(&mut tx)?;
    commit(tx, &inputs)?;
    crate::out!(
        "{} windows of {} s every {} s over {:.1} s; {:.1} % of channel updates ok",
        tally.windows,
        fmt_num(args.window),
        fmt_num(args.step),
        duration,
        100.0 * tally.ok as f64 / tally.total.max(1) as f64
    );
    if let Some((t, r)) = tally.peak {
        crate::out!(
            "head movement: up to {:.2} mm and {:.2} deg from the calibration",
            t * 1e3,
            r.to_degrees()
        );
    }
    crate::out!(
        "wrote {}{}",
        args.output.display(),
        args.rigid
            .map(|p| format!(" and {}", p.display()))
            .unwrap_or_default()
    );
    Ok(())
}

/// `--follow`: reads the recording as it grows (FORMATS.md, "A recording being written"), tracking
/// and printing each window as its samples arrive, until the declared samples are in or nothing new
/// arrived for `--idle` s. Each poll reads only the samples appended since the last one
/// ([`io::raw::GrowingReader`]), and only the samples the next windows need are kept; warnings are
/// printed as they are found. Returns the duration read, the trace (its tables open in `tx`) and the
/// counts.
fn follow(
    args: &TrackArgs,
    model: &coilcal::model::Model,
    calibration: &[coilcal::types::CalibrationRow],
    options: &job::Options,
    tx: &mut io::Outputs,
) -> Result<(f64, Trace, job::Tally)> {
    let timed_out = |since: Instant| since.elapsed().as_secs_f64() > args.idle;
    // 1. Wait for a readable header and sidecar: a file not yet there or half written is retried,
    // and reported if it stays so for --idle s.
    let since = Instant::now();
    let mut reader = loop {
        match io::raw::GrowingReader::open(args.recording) {
            Ok(r) => break r,
            Err(e) if timed_out(since) => {
                return Err(anyhow::Error::from(e).context(format!(
                    "--follow: {} did not become readable within --idle {} s",
                    args.recording.display(),
                    fmt_num(args.idle)
                )))
            }
            Err(_) => std::thread::sleep(POLL),
        }
    };
    let rec = reader.header().clone();
    let fs = rec.sampling_frequency;
    let declared = reader.declared_samples();
    let channels = (&rec.channels[..], &rec.excitations[..], fs);
    let prepared = prepare(args, model, calibration, channels, None)?;
    let mut session = prepared
        .session(options)
        .map_err(|e| refusal(e, args, None))?;
    let mut trace = Trace::new(tx, args, &prepared.model.coils)?;
    let mut tally = job::Tally::default();
    // 2. Track every window as its samples arrive; `buffer` holds samples `offset..` of the
    // recording, from the first one the next window needs.
    let mut buffer = ndarray::Array2::<f64>::zeros((rec.channels.len(), 0));
    let mut offset = 0usize;
    let mut last_growth = Instant::now();
    loop {
        let new = reader.read_new()?;
        if new.ncols() > 0 {
            last_growth = Instant::now();
            buffer = ndarray::concatenate(ndarray::Axis(1), &[buffer.view(), new.view()])
                .context("appending the new samples")?;
            job::advance(
                &mut session,
                buffer.view(),
                offset,
                &mut tally,
                options,
                &mut |st, t, h| trace.add(st, t, h, true),
            )
            .with_context(|| format!("tracking {}", args.recording.display()))?;
            trace.warn(&session);
            let keep = session.next_sample().clamp(offset, offset + buffer.ncols());
            buffer = buffer.slice(ndarray::s![.., keep - offset..]).to_owned();
            offset = keep;
        }
        let n = reader.samples();
        if session.finished() || n >= declared {
            let (bytes, reads) = reader.bytes_read();
            eprintln!(
                "read {} samples ({bytes} bytes) of {} in {reads} reads",
                n,
                args.recording.display()
            );
            return Ok((n as f64 / fs, trace, tally));
        }
        if timed_out(last_growth) {
            eprintln!(
                "warning: no new samples in {} for {} s (--idle): stopping after {n} of {declared} samples",
                args.recording.display(),
                fmt_num(args.idle),
            );
            return Ok((n as f64 / fs, trace, tally));
        }
        std::thread::sleep(POLL);
    }
}
