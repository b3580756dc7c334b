//! The demo's tracking step: the lab's moving-array recording (every coil multiplexed while the array
//! moves along its trajectory, `sim::recording`) tracked from the demo's own OPM calibration
//! (`coilcal::track`) through each channel's frequency response, and its figure; and the sensors'
//! frequency responses themselves, from the lock-in job of the lab's stationary multiplexed
//! recording (every coil at its own frequency), and their figure.

use std::path::Path;

use anyhow::Result;

use coilcal::calibrate::ChannelResult;
use coilcal::io;
use coilcal::jobs::lockin as lockin_job;
use coilcal::lockin::response::FrequencyResponse;
use coilcal::model::Model;
use coilcal::track::{self, Session, StartChannel, TrackParams, Update, Windowing};
use coilcal::types::{FirstOrderResponse, Recording};
use coilcal_sim::paper::PaperLab;
use coilcal_sim::recording::Trajectory;

use crate::figures::{self, Drawn, LagChannel, LagFig, TrackFig};

/// Window and step of the demo's tracking (s).
const WINDOW: f64 = 1.0;
const STEP: f64 = 0.25;

fn mm(v: &coilcal::Vec3) -> [f64; 3] {
    [v[0] * 1e3, v[1] * 1e3, v[2] * 1e3]
}

fn deg(v: &coilcal::Vec3) -> [f64; 3] {
    [v[0].to_degrees(), v[1].to_degrees(), v[2].to_degrees()]
}

/// The OPM channels' frequency responses: the lock-in job (mains at `line` Hz, the other options
/// its defaults) of the lab's stationary multiplexed recording, whose coils each run at their own
/// frequency, so that each channel's phases span the drive frequencies (the channels' names are
/// its responses').
pub fn sensor_responses(lab: &PaperLab, line: f64) -> Result<lockin_job::Outcome> {
    let s = lab.multiplexed_recording()?;
    let outcome = lockin_job::run(
        &lockin_job::Input {
            recording: &s.recording,
        },
        &lockin_job::Options {
            line_frequency: Some(line),
            ..Default::default()
        },
    )?;
    Ok(outcome)
}

/// The channels whose lag figure is drawn in colour.
const HIGHLIGHTED: usize = 4;

/// "fig9_sensor_lag" from [`sensor_responses`]: every channel's measured phase lag −ψ per drive
/// frequency (faint), four of them in colour with their sd and the fitted first-order curve.
/// Returns the figure and its caption.
pub fn lag_figure(
    tx: &mut io::Outputs,
    dir: &Path,
    outcome: &lockin_job::Outcome,
) -> Result<(Drawn, String)> {
    let channels = &outcome.result.responses.channels;
    let result = &outcome.result;
    let lag: Vec<LagChannel> = outcome
        .frequency_response
        .iter()
        .map(|r| {
            let mut phases: Vec<(f64, f64, f64)> = result
                .phases
                .iter()
                .filter(|p| p.channel == r.channel)
                .map(|p| (p.frequency, -p.phase.to_degrees(), p.sd.to_degrees()))
                .collect();
            phases.sort_by(|a, b| a.0.total_cmp(&b.0));
            LagChannel {
                name: channels[r.channel].clone(),
                phases,
                response: r.first_order(),
            }
        })
        .collect();
    // Spread over the array: every (n / 4)-th channel.
    let n = lag.len();
    let highlighted: Vec<usize> = (0..HIGHLIGHTED.min(n))
        .map(|k| k * n / HIGHLIGHTED.min(n).max(1))
        .collect();
    let frequencies = lag.first().map_or(0, |c| c.phases.len());
    let lagging: Vec<&FrequencyResponse> = outcome
        .frequency_response
        .iter()
        .filter(|r| r.corrected)
        .collect();
    let f = LagFig {
        channels: lag,
        highlighted,
        title: format!(
            "Sensor lag: {n} OPM channels at {frequencies} drive frequencies (multiplexed recording)"
        ),
    };
    let drawn = figures::lag_figure(tx, dir, &f)?;
    let summary = if lagging.is_empty() {
        "No channel lags: every phase is within four standard errors of 0 (an instant sensor; no curve is fitted, and the responses are the in-phase amplitudes)."
            .to_string()
    } else {
        let cut: Vec<f64> = lagging.iter().map(|r| r.cutoff).collect();
        let lo = cut.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = cut.iter().copied().fold(0.0, f64::max);
        format!(
            "{} of {n} channels lag, fitted cut-offs {lo:.0}–{hi:.0} Hz: each response at f is divided by |H(f)| = 1/√(1 + (f/f_c)²), so that the calibration and the tracking see the DC response.",
            lagging.len()
        )
    };
    let caption = format!(
        "Sensor dynamics (the lock-in job on the lab's stationary multiplexed recording, every coil at its own frequency): each channel's phase lag −ψ against the drive frequency, all channels in grey, four in colour with their one-sigma error bars and the first-order response fitted to their phases, atan(f/f_c) (the latency taken as 0). {summary} Drawn on every preset: on instant sensors (the paper preset) it shows the phases at 0 within their sd."
    );
    Ok((drawn[1].clone(), caption))
}

/// Tracks the lab's moving recording from `calibration` (the demo's joint OPM fit; only `ok`
/// channels) with LM updates, each window's responses read at DC through the channels' frequency
/// responses `sensors` (by name, from [`sensor_responses`]; a channel not there as instant), and
/// draws "fig7_tracking". Returns the figure and its caption, and the RMS error of the tracked
/// centroid displacement (m) and rotation (rad) against the truth.
pub fn tracking(
    tx: &mut io::Outputs,
    dir: &Path,
    lab: &PaperLab,
    model: &Model,
    calibration: &[ChannelResult],
    sensors: &[(String, FirstOrderResponse)],
) -> Result<(Drawn, String, f64, f64)> {
    let (s, trajectory) = lab.motion_recording()?;
    let rec = &s.recording;
    let start = start_channels(calibration);
    let driven = track::driven_model(model, &rec.excitations)?;
    let mut session = session(&driven, &start, rec, sensors)?;
    let shown = 0usize;
    let truth_of = lab
        .opm
        .iter()
        .find(|c| c.name == start[shown].name)
        .cloned()
        .ok_or_else(|| anyhow::anyhow!("no truth for {}", start[shown].name))?;
    let centre = {
        let (initial, _) = session.tracker().sensor_positions();
        initial.iter().sum::<coilcal::Vec3>() / initial.len().max(1) as f64
    };
    let mut f = TrackFig {
        sensor: truth_of.sensor.clone(),
        truth_time: Vec::new(),
        truth_sensor: Vec::new(),
        truth_translation: Vec::new(),
        truth_rotation: Vec::new(),
        time: Vec::new(),
        sensor_track: Vec::new(),
        head_time: Vec::new(),
        translation: Vec::new(),
        rotation: Vec::new(),
        title: format!(
            "Tracking a moving array: {} coils multiplexed, {WINDOW} s windows every {STEP} s, LM updates",
            driven.coils.len()
        ),
    };
    let (mut e_t, mut e_r, mut n) = (0.0, 0.0, 0usize);
    session.advance(rec.data.view(), 0, |step, tracker| {
        f.time.push(step.time);
        f.sensor_track
            .push(mm(&(step.channels[shown].position - start[shown].position)));
        let (initial, current) = tracker.sensor_positions();
        if let Ok(h) = track::head_position(&initial, &current) {
            let pose = trajectory.pose(step.time);
            // The true movement of the same centroid.
            let c0 = initial.iter().sum::<coilcal::Vec3>() / initial.len() as f64;
            e_t += (h.translation - (pose.apply(&c0) - c0)).norm_squared();
            let dr = h.transform.rotation * pose.rotation.matrix().transpose();
            e_r += (0.5 * (dr.trace() - 1.0)).clamp(-1.0, 1.0).acos().powi(2);
            n += 1;
            f.head_time.push(step.time);
            f.translation.push(mm(&h.translation));
            f.rotation.push(deg(&h.rotation));
        }
    })?;
    truth_traces(
        &mut f,
        rec.duration(),
        &trajectory,
        &truth_of.position,
        &centre,
    );
    let drawn = figures::track_figure(tx, dir, &f)?;
    let (rms_t, rms_r) = (
        (e_t / n.max(1) as f64).sqrt(),
        (e_r / n.max(1) as f64).sqrt(),
    );
    // With no window of three or more sensors updated there is no head trace to judge.
    let head = if n == 0 {
        "no window had three non-collinear sensors `ok` to give a head movement, so that trace is empty"
            .to_string()
    } else {
        format!(
            "RMS errors {:.3} mm and {:.3}°",
            rms_t * 1e3,
            rms_r.to_degrees()
        )
    };
    let caption = format!(
        "Tracking (the paper's proposal): the array moves along a smooth trajectory while all {} coils are \
         driven at once at their own frequencies; lock-in on {WINDOW} s windows every {STEP} s and a \
         Levenberg–Marquardt update per window from the calibration. Top: sensor {} (true lines, tracked dots), \
         displacement from its calibrated position; below: the rigid head-movement trace of the array \
         (centroid displacement and rotation vector) against the true movement; {head}.",
        driven.coils.len(),
        truth_of.sensor,
    );
    Ok((drawn[1].clone(), caption, rms_t, rms_r))
}

/// The tracking's start: every channel of the calibration with an estimate ([`super::usable`]).
/// (The track job starts from calibration.tsv's `ok` rows, each vector gain re-formed from its
/// axis and gain: the demo tracks its `poor-fit` channels too, half of them on paper-realistic.)
fn start_channels(calibration: &[ChannelResult]) -> Vec<StartChannel> {
    calibration
        .iter()
        .filter(|c| super::usable(c))
        .map(|c| StartChannel {
            name: c.channel.clone(),
            sensor: c.sensor.clone(),
            position: c.position,
            gain_vector: c.gain_vector,
        })
        .collect()
}

/// The true movement of the shown sensor (at `sensor`) and of the centroid `centre` over the
/// recording's `duration` (s), every 50 ms, into the figure.
fn truth_traces(
    f: &mut TrackFig,
    duration: f64,
    trajectory: &Trajectory,
    sensor: &coilcal::Vec3,
    centre: &coilcal::Vec3,
) {
    let k = (duration * 20.0) as usize;
    for i in 0..=k {
        let t = i as f64 / 20.0;
        let pose = trajectory.pose(t);
        f.truth_time.push(t);
        f.truth_sensor.push(mm(&(pose.apply(sensor) - sensor)));
        f.truth_translation.push(mm(&(pose.apply(centre) - centre)));
        f.truth_rotation.push(deg(&pose.rotation_vector()));
    }
}

/// The tracking session of `start` over the recording `rec` (the demo's windows, LM updates), each
/// window's responses read at DC through the channels' frequency responses `sensors` (by name; a
/// channel not there as instant).
fn session<'m>(
    driven: &'m Model,
    start: &[StartChannel],
    rec: &Recording,
    sensors: &[(String, FirstOrderResponse)],
) -> Result<Session<'m>> {
    let responses = start
        .iter()
        .map(|c| {
            sensors
                .iter()
                .find(|(name, _)| *name == c.name)
                .map(|(_, h)| *h)
        })
        .collect();
    let session = Session::new(
        driven,
        start,
        &rec.channels,
        &rec.excitations,
        rec.sampling_frequency,
        Windowing {
            window: WINDOW,
            step: STEP,
            lockin: Default::default(),
        },
        TrackParams {
            update: Update::Lm,
            ..Default::default()
        },
    )?
    .with_sensor_responses(responses)?;
    Ok(session)
}
