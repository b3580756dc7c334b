//! The demo's tracking step: the lab's moving-array recording (every coil multiplexed while the array
//! moves along its trajectory, `sim::recording`) tracked from the demo's own OPM calibration
//! (`coilcal::track`), and its figure.

use std::path::Path;

use anyhow::Result;

use coilcal::calibrate::ChannelResult;
use coilcal::io;
use coilcal::model::Model;
use coilcal::track::{self, Session, StartChannel, TrackParams, Update, Windowing};
use coilcal_sim::paper::PaperLab;

use crate::figures::{self, Drawn, TrackFig};

/// Window and step of the demo's tracking (s).
const WINDOW: f64 = 1.0;
const STEP: f64 = 0.25;

fn mm(v: &coilcal::Vec3) -> [f64; 3] {
    [v[0] * 1e3, v[1] * 1e3, v[2] * 1e3]
}

fn deg(v: &coilcal::Vec3) -> [f64; 3] {
    [v[0].to_degrees(), v[1].to_degrees(), v[2].to_degrees()]
}

/// Tracks the lab's moving recording from `calibration` (the demo's joint OPM fit; only `ok`
/// channels) with LM updates, and draws "fig7_tracking". Returns the figure and its caption, and the
/// RMS error of the tracked centroid displacement (m) and rotation (rad) against the truth.
pub fn tracking(
    tx: &mut io::Outputs,
    dir: &Path,
    lab: &PaperLab,
    model: &Model,
    calibration: &[ChannelResult],
) -> Result<(Drawn, String, f64, f64)> {
    let (s, trajectory) = lab.motion_recording()?;
    let rec = &s.recording;
    let start: Vec<StartChannel> = calibration
        .iter()
        .filter(|c| super::usable(c))
        .map(|c| StartChannel {
            name: c.channel.clone(),
            sensor: c.sensor.clone(),
            position: c.position,
            gain_vector: c.gain_vector,
        })
        .collect();
    let driven = track::driven_model(model, &rec.excitations)?;
    let mut session = Session::new(
        &driven,
        &start,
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
    )?;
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
    let k = (rec.duration() * 20.0) as usize;
    for i in 0..=k {
        let t = i as f64 / 20.0;
        let pose = trajectory.pose(t);
        f.truth_time.push(t);
        f.truth_sensor
            .push(mm(&(pose.apply(&truth_of.position) - truth_of.position)));
        f.truth_translation
            .push(mm(&(pose.apply(&centre) - centre)));
        f.truth_rotation.push(deg(&pose.rotation_vector()));
    }
    let drawn = figures::track_figure(tx, dir, &f)?;
    let (rms_t, rms_r) = (
        (e_t / n.max(1) as f64).sqrt(),
        (e_r / n.max(1) as f64).sqrt(),
    );
    let caption = format!(
        "Tracking (the paper's proposal): the array moves along a smooth trajectory while all {} coils are \
         driven at once at their own frequencies; lock-in on {WINDOW} s windows every {STEP} s and a \
         Levenberg–Marquardt update per window from the calibration. Top: sensor {} (true lines, tracked dots), \
         displacement from its calibrated position; below: the rigid head-movement trace of the array \
         (centroid displacement and rotation vector) against the true movement; RMS errors {:.3} mm and {:.3}°.",
        driven.coils.len(),
        truth_of.sensor,
        rms_t * 1e3,
        rms_r.to_degrees()
    );
    Ok((drawn[1].clone(), caption, rms_t, rms_r))
}
