//! Tracking from raw recordings (`coilcal::track::Session` on `sim::recording`'s moving-array
//! recording): sliding-window lock-in of the paper lab's 17 multiplexed coils, 48 OPM channels with
//! white, 1/f and mains noise, offsets and drift, while the array moves along a smooth trajectory.
//!
//! The tracked position has three errors: the coil models' (Biot–Savart windings in a shield, VSH
//! models fitted to a fluxgate mapping with placement errors: the same at a pose whatever the noise),
//! the lock-in's on a moving array (a response that ramps across a window leaks into the neighbouring
//! drive frequencies, by up to |dκ/dt| / (2π Δf)), and the noise's. To test the last against the
//! reported uncertainty, a reference tracker with the same options runs on the *same recording
//! without noise* (same drives, same motion, every noise term zero): tracked − reference is the
//! noise's error alone, and |error|²/sd_pos² is χ²₃ for an honest sd. A second reference, fed the
//! noiseless responses at each window's pose ([`responses_at`]), separates the models' error from the
//! lock-in's.

use coilcal::calibrate::Status;
use coilcal::lockin::fit_window;
use coilcal::model::Model;
use coilcal::track::{self, Amplitudes, Prior, Session, TrackParams, Tracker, Update, Windowing};
use coilcal_sim::paper::PaperLab;
use coilcal_sim::recording::{responses_at, synthesize, Noise, Synthesized, Trajectory};
use coilcal_sim::tracking::{start_channels, MovingLab};
use nalgebra::DMatrix;

struct Errors {
    /// Tracked − reference (noise), per sensor and window: |e|²/sd².
    z2: Vec<f64>,
    /// |tracked − noiseless recording's| (m).
    noise: Vec<f64>,
    /// |noiseless recording's − noiseless responses'| (m): the lock-in's error on a moving array.
    lockin: Vec<f64>,
    /// |noiseless responses' − truth| (m): the models' error.
    model: Vec<f64>,
    /// |tracked − truth| (m).
    total: Vec<f64>,
    ok: usize,
    all: usize,
    /// Sensor-windows left out: the noiseless reference not ok or its models explaining less than
    /// 99 % of the responses.
    lost: usize,
    /// Per window: rigid translation error (m) and rotation error (rad) of the tracked trace against
    /// the reference's.
    rigid: Vec<(f64, f64)>,
}

fn rms(v: &[f64]) -> f64 {
    (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt()
}

fn track(
    lab: &PaperLab,
    model: &Model,
    rec: &(Synthesized, Trajectory),
    window: f64,
    step: f64,
    params: TrackParams,
) -> Errors {
    let (s, traj) = rec;
    let r = &s.recording;
    let driven = track::driven_model(model, &r.excitations).unwrap();
    let start = start_channels(&lab.opm);
    let windowing = Windowing {
        window,
        step,
        lockin: Default::default(),
    };
    let mut session = Session::new(
        &driven,
        &start,
        &r.channels,
        &r.excitations,
        r.sampling_frequency,
        windowing,
        params.clone(),
    )
    .unwrap();
    let mut reference = Tracker::new(&driven, &start, params.clone()).unwrap();
    let mut still = Tracker::new(&driven, &start, params).unwrap();
    let drives = lab
        .multiplexed_drives(r.duration(), 8)
        .expect("the recording's drives");
    // The same recording without noise.
    let quiet = Noise {
        density: 0.0,
        flicker_corner: 0.0,
        line_frequency: lab.config.recording.line_frequency,
        mains: Vec::new(),
        dc_offset: 0.0,
        drift_rate: 0.0,
    };
    let pose = |t: f64| traj.pose(t);
    let fs = r.sampling_frequency;
    let clean = synthesize(
        lab,
        &lab.opm,
        &drives,
        r.n_samples(),
        fs,
        &quiet,
        Some(&pose),
        1,
        1,
    )
    .unwrap()
    .recording;
    let len = (window * fs).round() as usize;
    let nc = drives.len();
    let mut out = Errors {
        z2: Vec::new(),
        noise: Vec::new(),
        lockin: Vec::new(),
        model: Vec::new(),
        total: Vec::new(),
        ok: 0,
        all: 0,
        lost: 0,
        rigid: Vec::new(),
    };
    let mut steps = Vec::new();
    session
        .advance(r.data.view(), 0, |st, t| {
            let (a, b) = t.sensor_positions();
            steps.push((st.clone(), track::head_position(&a, &b).ok()));
        })
        .unwrap();
    for (st, head) in steps {
        let first = (st.time * fs - (len as f64 - 1.0) / 2.0).round() as usize;
        let fit = fit_window(
            clean.data.slice(ndarray::s![.., first..first + len]),
            first,
            fs,
            &r.excitations,
            &Default::default(),
        )
        .unwrap();
        let values = DMatrix::from_fn(lab.opm.len(), nc, |c, e| fit.amplitudes[c][e].in_phase);
        // The tracked window's standard errors, so that the reference weighs the responses alike.
        let noisy = fit_window(
            r.data.slice(ndarray::s![.., first..first + len]),
            first,
            fs,
            &r.excitations,
            &Default::default(),
        )
        .unwrap();
        let sd = DMatrix::from_fn(lab.opm.len(), nc, |c, e| noisy.amplitudes[c][e].sd_in_phase);
        let refstep = reference
            .update(
                st.time,
                &Amplitudes {
                    values,
                    sd: sd.clone(),
                },
            )
            .unwrap();
        let (a, b) = reference.sensor_positions();
        let refhead = track::head_position(&a, &b).unwrap();
        let pose = traj.pose(st.time);
        let kappa = responses_at(lab, &lab.opm, &drives, &pose);
        let values = DMatrix::from_fn(lab.opm.len(), nc, |c, e| kappa[c][e]);
        let stillstep = still.update(st.time, &Amplitudes { values, sd }).unwrap();
        if let Some(h) = head {
            let dr = (h.transform.rotation * refhead.transform.rotation.transpose()).trace();
            out.rigid.push((
                (h.translation - refhead.translation).norm(),
                (0.5 * (dr - 1.0)).clamp(-1.0, 1.0).acos(),
            ));
        }
        for (i, (c, rc)) in st.channels.iter().zip(&refstep.channels).enumerate() {
            out.all += 1;
            out.ok += usize::from(c.status == Status::Ok);
            // One entry per sensor, where the models hold (relative residual below 1 %, tracked and
            // reference): at the array's edge (sensors S3, S4 of the lab) the models leave 1-6 % of
            // the noiseless responses unexplained, their error there is several mm and the problem
            // so ill-posed that tracked and reference part ways; that says nothing about the noise.
            // Those sensor-windows are counted.
            if i % 2 == 1 {
                continue;
            }
            let holds = |s: &track::ChannelStep| s.status == Status::Ok && s.rel_residual < 1e-2;
            if !holds(c) || !holds(rc) {
                out.lost += 1;
                continue;
            }
            let truth = pose.apply(&lab.opm[i].position);
            let e = (c.position - rc.position).norm();
            out.noise.push(e);
            out.z2.push(e * e / (c.sd_pos * c.sd_pos));
            out.lockin
                .push((rc.position - stillstep.channels[i].position).norm());
            out.model
                .push((stillstep.channels[i].position - truth).norm());
            out.total.push((c.position - truth).norm());
        }
    }
    out
}

/// Tracked positions follow the trajectory within the noise: against the same recording without
/// noise, every sensor within 6 of its reported sd (3-D, P(χ²₃ > 36) ≈ 1e-7) and the mean |e|²/sd²
/// at most 1.5 × 3. With the lock-in's amplitude slopes (the default for multiplexed drives) the
/// window residual no longer holds the responses' ramp, and the sd is honest: mean |e|²/sd² ≈ 1.0 × 3
/// (it was ≈ 0.03 × 3 with constant amplitudes, the ramp inflating every standard error). Both
/// updates. (With responses that hold white noise only, `tests/track.rs`, the mean is 3 within 2 %.)
#[test]
fn tracking_a_moving_recording_matches_the_trajectory_within_the_noise() {
    let moving = MovingLab::new(21, 2.0, 8.0).unwrap();
    let (lab, model, rec) = (&moving.lab, &moving.model, &moving.recording);
    for update in [Update::FirstOrder, Update::Lm] {
        let e = track(
            lab,
            model,
            rec,
            1.0,
            0.25,
            TrackParams {
                update,
                ..Default::default()
            },
        );
        let m = e.z2.iter().sum::<f64>() / e.z2.len() as f64 / 3.0;
        let worst = e.z2.iter().cloned().fold(0.0, f64::max).sqrt();
        eprintln!(
            "{update:?}: noise error rms {:.2} µm (mean z²/3 {m:.3}, worst {worst:.1} sd), lock-in \
             motion error rms {:.1} µm, model error rms {:.1} µm, total rms {:.1} µm, ok {}/{}, \
             left out {} of {} sensor-windows",
            rms(&e.noise) * 1e6,
            rms(&e.lockin) * 1e6,
            rms(&e.model) * 1e6,
            rms(&e.total) * 1e6,
            e.ok,
            e.all,
            e.lost,
            e.all / 2
        );
        assert!(
            e.ok * 10 >= e.all * 9,
            "{update:?}: ok {} of {}",
            e.ok,
            e.all
        );
        assert!(e.lost * 2 <= e.all / 2, "{update:?}: left out {}", e.lost);
        assert!(m <= 1.5, "{update:?}: mean z²/3 {m}");
        assert!(worst < 6.0, "{update:?}: worst {worst} sd");
    }
}

/// The tracking error against the window length (printed; run with `--ignored --nocapture` in
/// release): 0.25 s needs drives at least 4 Hz apart (5 Hz: 4 Hz would put one within 4 Hz of the
/// mains), the others use the lab's 2 Hz spacing.
#[test]
#[ignore]
fn tracking_error_versus_window_length() {
    eprintln!("| window (s) | update | prior | noise error rms (µm) | mean z²/3 | lock-in motion error rms (µm) | model error rms (µm) | total rms (µm) | rigid rot. noise err rms (deg) | ok |");
    eprintln!("|---|---|---|---|---|---|---|---|---|---|");
    for (window, spacing) in [(0.25, 5.0), (0.5, 2.0), (1.0, 2.0), (2.0, 2.0)] {
        let moving = MovingLab::new(21, spacing, 30.0).unwrap();
        let (lab, model, rec) = (&moving.lab, &moving.model, &moving.recording);
        for (update, prior) in [
            (Update::FirstOrder, Prior::None),
            (Update::Lm, Prior::None),
            (Update::FirstOrder, Prior::Velocity),
        ] {
            let e = track(
                lab,
                model,
                rec,
                window,
                0.1,
                TrackParams {
                    update,
                    prior,
                    process_noise: 1e-4,
                    axis_noise: 1e-3,
                    ..Default::default()
                },
            );
            let m = e.z2.iter().sum::<f64>() / e.z2.len() as f64 / 3.0;
            let rot = rms(&e.rigid.iter().map(|r| r.1).collect::<Vec<_>>()).to_degrees();
            eprintln!(
                "| {window} | {update:?} | {prior:?} | {:.2} | {m:.3} | {:.1} | {:.1} | {:.1} | {rot:.4} | {}/{} |",
                rms(&e.noise) * 1e6,
                rms(&e.lockin) * 1e6,
                rms(&e.model) * 1e6,
                rms(&e.total) * 1e6,
                e.ok,
                e.all
            );
        }
    }
}
