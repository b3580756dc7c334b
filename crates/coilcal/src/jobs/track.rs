//! The tracking job: every calibrated channel's position and vector gain, window by window, from a
//! recording in which every coil is driven at once at its own frequency ([`crate::track`]).
//!
//! The steps:
//! 1. [`prepare`]: the model restricted to the recording's drives, in their order
//!    ([`track::driven_model`]), and the start of every channel of the recording from the
//!    calibration (a channel the calibration lacks is refused; one it did not calibrate is not
//!    tracked, with a warning; none left is refused);
//! 2. [`Prepared::session`]: the sliding windows over the time every drive is on; drives that leave
//!    part of the recording untracked are refused (the track would end there without a word); with
//!    [`Options::sensor_responses`], each lagging channel's responses are read at DC;
//! 3. each window's lock-in and update, streamed to the caller's `on_step` with the head movement
//!    when asked ([`Tally::add`]);
//! 4. [`Tally::finish`]: a recording with no complete window, or with no `ok` channel in any window,
//!    is refused.
//!
//! [`run`] does all four on a recording in memory; a front-end that reads a growing file calls the
//! steps itself.

use ndarray::ArrayView2;

use crate::calibrate::Status;
use crate::lockin::LockinOptions;
use crate::model::Model;
use crate::track::{
    self, HeadPosition, Prior, Session, StartChannel, Step, TrackParams, Tracker, Update, Windowing,
};
use crate::types::CalibrationRow;
use crate::types::{Drive, FirstOrderResponse, Recording};
use crate::{Refused, Result};

/// How the array is tracked. The defaults: 1 s windows every 0.1 s, LM updates, no motion prior,
/// mains at 50 Hz with 3 harmonics.
#[derive(Clone, Debug)]
pub struct Options {
    /// Window length (s).
    pub window: f64,
    /// Step between window starts (s).
    pub step: f64,
    /// The update of each window.
    pub update: Update,
    /// The motion prior.
    pub prior: Prior,
    /// The motion prior's process noise q (m/√s for a random walk, m/s^{3/2} for white
    /// acceleration).
    pub process_noise: f64,
    /// α (rad/√s): the random walk of every vector gain relative to its size.
    pub axis_noise: f64,
    /// False-alarm probability of the residual test.
    pub false_alarm: f64,
    /// The mains frequency fitted out of every window (Hz); `None`: none.
    pub line_frequency: Option<f64>,
    /// Its harmonics fitted too.
    pub harmonics: usize,
    /// The rigid head movement of the array after every window.
    pub rigid: bool,
    /// Each channel's frequency response (by channel name; those not listed are instant), through
    /// which every window's responses are read at DC ([`Session::with_sensor_responses`]).
    pub sensor_responses: Vec<(String, FirstOrderResponse)>,
}

impl Default for Options {
    fn default() -> Self {
        let params = TrackParams::default();
        Options {
            window: 1.0,
            step: 0.1,
            update: params.update,
            prior: params.prior,
            process_noise: params.process_noise,
            axis_noise: params.axis_noise,
            false_alarm: params.false_alarm,
            line_frequency: Some(50.0),
            harmonics: 3,
            rigid: false,
            sensor_responses: Vec::new(),
        }
    }
}

impl Options {
    fn params(&self) -> TrackParams {
        TrackParams {
            update: self.update,
            prior: self.prior,
            process_noise: self.process_noise,
            axis_noise: self.axis_noise,
            false_alarm: self.false_alarm,
            ..Default::default()
        }
    }

    fn windowing(&self) -> Windowing {
        Windowing {
            window: self.window,
            step: self.step,
            lockin: LockinOptions {
                line_frequency: self.line_frequency,
                harmonics: self.harmonics,
                ..Default::default()
            },
        }
    }
}

/// Something worth telling that did not stop the tracking.
#[non_exhaustive]
#[derive(Clone, Debug, PartialEq)]
pub enum Warning {
    /// A channel of the recording whose calibration is not `ok`: not tracked.
    NotTracked {
        /// The channel.
        channel: String,
        /// Its status in the calibration.
        status: String,
    },
    /// What the tracking found: a faulty coil or channel ([`track::Warning`]).
    Tracking(track::Warning),
}

impl std::fmt::Display for Warning {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Warning::NotTracked { channel, status } => write!(
                f,
                "channel {channel} is `{status}` in the calibration: not tracked"
            ),
            Warning::Tracking(w) => w.fmt(f),
        }
    }
}

/// Step 1's result: what a session tracks.
pub struct Prepared {
    /// The model of the recording's drives, in their order.
    pub model: Model,
    /// The channels tracked, in recording order.
    pub start: Vec<StartChannel>,
    /// The recording's channels.
    pub channels: Vec<String>,
    /// Its drives.
    pub drives: Vec<Drive>,
    /// Its sampling frequency (Hz).
    pub sampling_frequency: f64,
    /// Channels not tracked.
    pub warnings: Vec<Warning>,
}

/// Step 1 for a recording with `channels`, `drives` and sampling frequency `fs` (Hz).
pub fn prepare(
    model: &Model,
    calibration: &[CalibrationRow],
    channels: &[String],
    drives: &[Drive],
    fs: f64,
) -> Result<Prepared> {
    let driven = track::driven_model(model, drives)?;
    let mut start = Vec::new();
    let mut warnings = Vec::new();
    for name in channels {
        let row = calibration
            .iter()
            .find(|r| r.channel == *name)
            .ok_or_else(|| Refused::Uncalibrated {
                channel: name.clone(),
            })?;
        if row.status != "ok" {
            warnings.push(Warning::NotTracked {
                channel: name.clone(),
                status: row.status.clone(),
            });
            continue;
        }
        start.push(StartChannel {
            name: name.clone(),
            sensor: row.sensor.clone(),
            position: row.position,
            gain_vector: row.axis * row.gain,
        });
    }
    if start.is_empty() {
        return Err(Refused::NothingToTrack.into());
    }
    Ok(Prepared {
        model: driven,
        start,
        channels: channels.to_vec(),
        drives: drives.to_vec(),
        sampling_frequency: fs,
        warnings,
    })
}

impl Prepared {
    /// Step 2: the session of the windows.
    pub fn session(&self, options: &Options) -> Result<Session<'_>> {
        let session = Session::new(
            &self.model,
            &self.start,
            &self.channels,
            &self.drives,
            self.sampling_frequency,
            options.windowing(),
            options.params(),
        )?;
        let session = if options.sensor_responses.is_empty() {
            session
        } else {
            let sensors = self
                .start
                .iter()
                .map(|c| {
                    options
                        .sensor_responses
                        .iter()
                        .find(|(name, _)| *name == c.name)
                        .map(|(_, h)| *h)
                })
                .collect();
            session.with_sensor_responses(sensors)?
        };
        if let Some(track::Warning::Shortened {
            drive,
            from,
            to,
            span,
        }) = session
            .warnings()
            .iter()
            .find(|w| matches!(w, track::Warning::Shortened { .. }))
        {
            return Err(Refused::Shortened {
                drive: drive.clone(),
                from: *from,
                to: *to,
                span: *span,
            }
            .into());
        }
        Ok(session)
    }
}

/// Counts of a tracking (step 3), and its largest head movement.
#[derive(Clone, Debug, Default)]
pub struct Tally {
    /// Windows tracked.
    pub windows: usize,
    /// Channel updates `ok`.
    pub ok: usize,
    /// Channel updates.
    pub total: usize,
    /// The largest head translation (m) and rotation (rad) from the calibration, with
    /// [`Options::rigid`] and three or more sensors updated.
    pub peak: Option<(f64, f64)>,
}

impl Tally {
    /// Counts a step; with `rigid`, the head movement after it (`None` with fewer than three
    /// non-collinear sensors updated).
    pub fn add(&mut self, step: &Step, tracker: &Tracker, rigid: bool) -> Option<HeadPosition> {
        self.windows += 1;
        self.ok += step
            .channels
            .iter()
            .filter(|c| c.status == Status::Ok)
            .count();
        self.total += step.channels.len();
        if !rigid {
            return None;
        }
        let (initial, current) = tracker.sensor_positions();
        let h = track::head_position(&initial, &current).ok()?;
        let p = self.peak.get_or_insert((0.0, 0.0));
        p.0 = p.0.max(h.translation.norm());
        p.1 = p.1.max(h.rotation.norm());
        Some(h)
    }

    /// Step 4: the refusal of a tracking without a window of `window` s or without an `ok`
    /// channel.
    pub fn finish(self, window: f64) -> Result<Tally> {
        if self.windows == 0 {
            return Err(Refused::NoCompleteWindow { window }.into());
        }
        if self.ok == 0 {
            return Err(Refused::NothingTracked {
                windows: self.windows,
            }
            .into());
        }
        Ok(self)
    }
}

/// What [`run`] gives.
#[derive(Clone, Debug)]
pub struct Outcome {
    /// The counts.
    pub tally: Tally,
    /// The recording's duration (s).
    pub duration: f64,
    /// What is worth telling, in the order it was met.
    pub warnings: Vec<Warning>,
}

/// Tracks the calibrated channels over `recording` (the module doc's steps); `on_step` sees every
/// window's step with the tracker after it and, with [`Options::rigid`], the head movement.
pub fn run(
    model: &Model,
    calibration: &[CalibrationRow],
    recording: &Recording,
    options: &Options,
    mut on_step: impl FnMut(&Step, &Tracker, Option<&HeadPosition>),
) -> Result<Outcome> {
    let prepared = prepare(
        model,
        calibration,
        &recording.channels,
        &recording.excitations,
        recording.sampling_frequency,
    )?;
    let mut session = prepared.session(options)?;
    let mut tally = Tally::default();
    advance(
        &mut session,
        recording.data.view(),
        0,
        &mut tally,
        options,
        &mut on_step,
    )?;
    let mut warnings = prepared.warnings.clone();
    warnings.extend(session.warnings().iter().cloned().map(Warning::Tracking));
    Ok(Outcome {
        tally: tally.finish(options.window)?,
        duration: recording.duration(),
        warnings,
    })
}

/// Step 3 over `data` (all channels of the recording; its column 0 is sample `offset`).
pub fn advance(
    session: &mut Session,
    data: ArrayView2<f64>,
    offset: usize,
    tally: &mut Tally,
    options: &Options,
    on_step: &mut impl FnMut(&Step, &Tracker, Option<&HeadPosition>),
) -> Result<usize> {
    session.advance(data, offset, |step, tracker| {
        let head = tally.add(step, tracker, options.rigid);
        on_step(step, tracker, head.as_ref());
    })
}
