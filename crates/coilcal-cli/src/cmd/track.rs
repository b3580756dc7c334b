//! `coilcal track`: sliding-window tracking of a moving array from a multiplexed recording
//! (`coilcal::track`), offline or while the recording is being written (`--follow`).

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use clap::ValueEnum;

use coilcal::io::{self, fmt_num};
use coilcal::track::{
    self, Prior, Session, StartChannel, Step, TrackParams, Tracker, Update, Windowing,
};

use super::options::{non_negative, number_in, positive};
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
        update: match args.update {
            UpdateArg::FirstOrder => Update::FirstOrder,
            UpdateArg::Lm => Update::Lm,
        },
        prior: match args.prior {
            PriorArg::None => Prior::None,
            PriorArg::Position => Prior::Position,
            PriorArg::Velocity => Prior::Velocity,
        },
        process_noise: args.process_noise,
        axis_noise: args.axis_noise,
        false_alarm: args.false_alarm,
        rigid: args.rigid.as_deref(),
        line_frequency: &args.line_frequency,
        harmonics: args.harmonics,
        follow: args.follow,
        idle: args.idle,
        output: &args.output,
    })
}

/// Columns of track.tsv (FORMATS.md).
pub const TRACK_HEADER: [&str; 16] = [
    "time",
    "channel",
    "sensor",
    "x",
    "y",
    "z",
    "nx",
    "ny",
    "nz",
    "gain",
    "sd_pos",
    "rel_residual",
    "misfit",
    "noise_ratio",
    "status",
    "reason",
];

/// Columns of the head-movement trace (`--rigid`, FORMATS.md).
pub const HEAD_HEADER: [&str; 14] = [
    "time",
    "dx_mm",
    "dy_mm",
    "dz_mm",
    "rx_deg",
    "ry_deg",
    "rz_deg",
    "translation_mm",
    "rotation_deg",
    "q1",
    "q2",
    "q3",
    "rms_mm",
    "sensors",
];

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

/// The head-movement row of one step, or `None` when fewer than three non-collinear sensors were
/// updated.
pub fn head_row(time: f64, tracker: &Tracker) -> Option<(Vec<String>, track::HeadPosition)> {
    let (initial, current) = tracker.sensor_positions();
    let h = track::head_position(&initial, &current).ok()?;
    let mut row = vec![fmt_num(time)];
    row.extend(h.translation.iter().map(|v| fmt_num(v * 1e3)));
    row.extend(h.rotation.iter().map(|v| fmt_num(v.to_degrees())));
    row.push(fmt_num(h.translation.norm() * 1e3));
    row.push(fmt_num(h.rotation.norm().to_degrees()));
    row.extend(h.quaternion.iter().map(|v| fmt_num(*v)));
    row.push(fmt_num(h.rms * 1e3));
    row.push(h.sensors.to_string());
    Some((row, h))
}

/// The calibrated channels of the recording, in recording order; a recording channel missing from
/// the calibration is an error, one whose calibration failed is left out with a warning.
fn start_channels(
    calibration_path: &Path,
    rows: &[io::CalibrationRow],
    channels: &[String],
) -> Result<Vec<StartChannel>> {
    let mut out = Vec::new();
    for name in channels {
        let row = rows.iter().find(|r| r.channel == *name).ok_or_else(|| {
            UsageError(format!(
                "channel `{name}` of the recording is not in {}; calibrate every channel of the array \
                 first (coilcal calibrate), or remove the channel from the recording",
                calibration_path.display()
            ))
        })?;
        if row.status != "ok" {
            eprintln!(
                "warning: channel {name} is `{}` in {}: not tracked",
                row.status,
                calibration_path.display()
            );
            continue;
        }
        out.push(StartChannel {
            name: name.clone(),
            sensor: row.sensor.clone(),
            position: row.position,
            gain_vector: row.axis * row.gain,
        });
    }
    if out.is_empty() {
        return Err(UsageError(format!(
            "no channel of the recording is `ok` in {}: nothing to track",
            calibration_path.display()
        ))
        .into());
    }
    Ok(out)
}

/// What the tracking produced: the tables being written (streamed into the transaction's staged
/// temporaries, so that a long recording's rows are not held in memory) and the counts.
struct Trace {
    rows: io::TableWriter,
    head: Option<io::TableWriter>,
    coils: Vec<String>,
    /// The first write error; the rows after it are dropped.
    error: Option<coilcal::io::FileError>,
    windows: usize,
    ok: usize,
    total: usize,
    peak: Option<(f64, f64)>,
    /// Warnings printed so far.
    warned: usize,
}

impl Trace {
    fn new(tx: &mut io::Outputs, args: &TrackArgs, coils: &[String]) -> Result<Self> {
        let rows = tx.open_table(args.output, &TRACK_HEADER.map(String::from))?;
        let head = args
            .rigid
            .map(|p| tx.open_table(p, &HEAD_HEADER.map(String::from)))
            .transpose()?;
        Ok(Trace {
            rows,
            head,
            coils: coils.to_vec(),
            error: None,
            windows: 0,
            ok: 0,
            total: 0,
            peak: None,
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

    fn add(&mut self, step: &Step, tracker: &Tracker, print: bool) {
        for row in track_rows(step, tracker, &self.coils) {
            self.write(false, &row);
        }
        self.windows += 1;
        let ok = step
            .channels
            .iter()
            .filter(|c| c.status == coilcal::calibrate::Status::Ok)
            .count();
        self.ok += ok;
        self.total += step.channels.len();
        let rigid = self.head.is_some();
        let head = rigid.then(|| head_row(step.time, tracker)).flatten();
        let mut line = format!("t = {:8.3} s  ok {ok}/{}", step.time, step.channels.len());
        match head {
            Some((row, h)) => {
                let (t, r) = (h.translation.norm() * 1e3, h.rotation.norm().to_degrees());
                let p = self.peak.get_or_insert((0.0, 0.0));
                p.0 = p.0.max(t);
                p.1 = p.1.max(r);
                line.push_str(&format!(
                    "  head {t:.3} mm {r:.3} deg (rms {:.3} mm)",
                    h.rms * 1e3
                ));
                self.write(true, &row);
            }
            None if rigid => {
                line.push_str("  head n/a (fewer than 3 sensors)");
                let mut row = vec![fmt_num(step.time)];
                row.extend((0..12).map(|_| "n/a".to_string()));
                row.push("0".into());
                self.write(true, &row);
            }
            None => {}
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

/// Refuses a session whose drives leave part of the recording untracked (a drive that stops
/// early): the track would end there without a word.
fn refuse_shortened(session: &Session, recording: &Path) -> Result<()> {
    match session
        .warnings()
        .iter()
        .find(|w| matches!(w, track::Warning::Shortened { .. }))
    {
        Some(w) => Err(anyhow::anyhow!(
            "tracking {}: {w}; give every drive the whole recording (fix the sidecar `{}` if the \
             drives ran throughout), or cut the recording to the time all drives are on",
            recording.display(),
            io::raw::sidecar_json(recording).display()
        )),
        None => Ok(()),
    }
}

/// Refuses a tracking in which no channel was `ok` in any window.
fn refuse_empty(trace: &Trace, recording: &Path) -> Result<()> {
    if trace.ok == 0 {
        return Err(anyhow::anyhow!(
            "tracking {}: no channel was ok in any of the {} windows (see the warnings above and the \
             statuses in a run with fewer windows); nothing written",
            recording.display(),
            trace.windows
        ));
    }
    Ok(())
}

fn track(args: TrackArgs) -> Result<()> {
    let sidecar = io::raw::sidecar_json(args.recording);
    let inputs = [
        args.recording,
        sidecar.as_path(),
        args.model,
        args.calibration,
    ];
    let outputs: Vec<&Path> = std::iter::once(args.output).chain(args.rigid).collect();
    check_outputs(&outputs, &inputs)?;
    for o in &outputs {
        check_folder(o)?;
    }
    let line_frequency = match args.line_frequency {
        "none" => None,
        text => Some(text.parse::<f64>().ok().filter(|f| f.is_finite() && *f > 0.0).ok_or_else(|| {
            UsageError(format!("--line-frequency must be a frequency in Hz (50, 60) or `none`, got `{text}`"))
        })?),
    };
    let model = load_model(args.model)?;
    let calibration = io::read_calibration(args.calibration)?;
    let params = TrackParams {
        update: args.update,
        prior: args.prior,
        process_noise: args.process_noise,
        axis_noise: args.axis_noise,
        false_alarm: args.false_alarm,
        ..Default::default()
    };
    let windowing = Windowing {
        window: args.window,
        step: args.step,
        lockin: coilcal::lockin::LockinOptions {
            line_frequency,
            harmonics: args.harmonics,
            ..Default::default()
        },
    };
    let mut tx = io::Outputs::new();
    let context = || format!("tracking {}", args.recording.display());
    let (duration, trace) = if !args.follow {
        let rec = io::read_recording(args.recording)?;
        let driven = track::driven_model(&model, &rec.excitations).with_context(context)?;
        let start = start_channels(args.calibration, &calibration, &rec.channels)?;
        let mut session = Session::new(
            &driven,
            &start,
            &rec.channels,
            &rec.excitations,
            rec.sampling_frequency,
            windowing,
            params,
        )
        .with_context(context)?;
        refuse_shortened(&session, args.recording)?;
        let mut trace = Trace::new(&mut tx, &args, &driven.coils)?;
        session
            .advance(rec.data.view(), 0, |s, t| trace.add(s, t, false))
            .with_context(context)?;
        trace.warn(&session);
        (rec.duration(), trace)
    } else {
        follow(&args, &model, &calibration, windowing, params, &mut tx)?
    };
    if trace.windows == 0 {
        return Err(UsageError(format!(
            "{} holds no complete window of {} s: nothing tracked",
            args.recording.display(),
            fmt_num(args.window)
        ))
        .into());
    }
    refuse_empty(&trace, args.recording)?;
    let (windows, ok, total, peak) = (trace.windows, trace.ok, trace.total, trace.peak);
    trace.close(&mut tx)?;
    commit(tx, &inputs)?;
    crate::out!(
        "{} windows of {} s every {} s over {:.1} s; {:.1} % of channel updates ok",
        windows,
        fmt_num(args.window),
        fmt_num(args.step),
        duration,
        100.0 * ok as f64 / total.max(1) as f64
    );
    if let Some((t, r)) = peak {
        crate::out!("head movement: up to {t:.2} mm and {r:.2} deg from the calibration");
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
/// printed as they are found. Returns the duration read and the trace, its tables open in `tx`.
fn follow(
    args: &TrackArgs,
    model: &coilcal::model::Model,
    calibration: &[io::CalibrationRow],
    windowing: Windowing,
    params: TrackParams,
    tx: &mut io::Outputs,
) -> Result<(f64, Trace)> {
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
    let driven = track::driven_model(model, &rec.excitations)?;
    let start = start_channels(args.calibration, calibration, &rec.channels)?;
    let mut session = Session::new(
        &driven,
        &start,
        &rec.channels,
        &rec.excitations,
        fs,
        windowing,
        params,
    )?;
    refuse_shortened(&session, args.recording)?;
    let mut trace = Trace::new(tx, args, &driven.coils)?;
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
            session
                .advance(buffer.view(), offset, |st, t| trace.add(st, t, true))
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
            return Ok((n as f64 / fs, trace));
        }
        if timed_out(last_growth) {
            eprintln!(
                "warning: no new samples in {} for {} s (--idle): stopping after {n} of {declared} samples",
                args.recording.display(),
                fmt_num(args.idle),
            );
            return Ok((n as f64 / fs, trace));
        }
        std::thread::sleep(POLL);
    }
}
