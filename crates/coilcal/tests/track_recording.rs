//! Tracking from raw recordings (`coilcal::track::Session` on `sim::recording`'s moving-array
//! recording): sliding-window lock-in of the paper lab's 17 multiplexed coils, 48 OPM channels with
//! white, 1/f and mains noise, offsets and drift, while the array moves along a smooth trajectory.
//!
//! The lab's coils are Biot–Savart windings in a shield and the tracker uses VSH models fitted to a
//! fluxgate mapping with placement errors, so the tracked position has two errors: the models' (the
//! same at a pose whatever the noise) and the noise's. To test the second against the reported
//! uncertainty, a reference tracker with the same options is fed the noiseless responses at each
//! window's pose ([`responses_at`], the lock-in's limit without noise): tracked − reference is the
//! noise's error alone, and |error|²/sd_pos² is χ²₃ for an honest sd. The model error (reference −
//! truth) is reported.

use coilcal::calibrate::Status;
use coilcal::model::{self, FitParams, Model};
use coilcal::sim::paper::{PaperConfig, PaperLab};
use coilcal::sim::recording::{responses_at, Synthesized, Trajectory};
use coilcal::track::{
    self, Amplitudes, Prior, Session, StartChannel, TrackParams, Tracker, Update, Windowing,
};
use nalgebra::DMatrix;

fn lab(seed: u64, spacing: f64, duration: f64) -> PaperLab {
    let mut config = PaperConfig {
        seed,
        ..Default::default()
    };
    config.recording.multiplex_spacing = spacing;
    config.recording.motion_duration = duration;
    PaperLab::new(&config).unwrap()
}

struct Errors {
    /// Tracked − reference (noise), per sensor and window: |e|²/sd².
    z2: Vec<f64>,
    /// |tracked − reference| (m).
    noise: Vec<f64>,
    /// |reference − truth| (m): the models' error.
    model: Vec<f64>,
    /// |tracked − truth| (m).
    total: Vec<f64>,
    ok: usize,
    all: usize,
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
    let start: Vec<StartChannel> = lab
        .opm
        .iter()
        .map(|c| StartChannel {
            name: c.name.clone(),
            sensor: c.sensor.clone(),
            position: c.position,
            gain_vector: c.axis * c.gain,
        })
        .collect();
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
    let mut reference = Tracker::new(&driven, &start, params).unwrap();
    let drives = lab
        .multiplexed_drives(r.duration(), 8)
        .expect("the recording's drives");
    let mut out = Errors {
        z2: Vec::new(),
        noise: Vec::new(),
        model: Vec::new(),
        total: Vec::new(),
        ok: 0,
        all: 0,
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
        // The reference: noiseless responses at the window's pose, with the window's standard errors.
        let pose = traj.pose(st.time);
        let kappa = responses_at(lab, &lab.opm, &drives, &pose);
        let nc = drives.len();
        let values = DMatrix::from_fn(lab.opm.len(), nc, |c, e| kappa[c][e]);
        // The lock-in's sd is the same for every drive of a channel (white noise), and only the
        // ratios of the weights within a sensor matter to the reference.
        let sd = DMatrix::from_element(lab.opm.len(), nc, 1.0);
        let refstep = reference
            .update(st.time, &Amplitudes { values, sd })
            .unwrap();
        let (a, b) = reference.sensor_positions();
        let refhead = track::head_position(&a, &b).unwrap();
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
            if i % 2 == 1 || c.status != Status::Ok {
                continue;
            }
            let truth = pose.apply(&lab.opm[i].position);
            let e = (c.position - rc.position).norm();
            out.noise.push(e);
            out.z2.push(e * e / (c.sd_pos * c.sd_pos));
            out.model.push((rc.position - truth).norm());
            if (rc.position - truth).norm() > 3e-3 && std::env::var("TRACK_DEBUG").is_ok() {
                eprintln!("sensor {i} {}", lab.opm[i].name);
                eprintln!(
                    "t {:.3}: tracked err {:.3} mm ref err {:.3} mm sd {:.3e} status {:?}/{:?}",
                    st.time,
                    (c.position - truth).norm() * 1e3,
                    (rc.position - truth).norm() * 1e3,
                    c.sd_pos,
                    c.status,
                    rc.status
                );
            }
            out.total.push((c.position - truth).norm());
        }
    }
    out
}

fn fitted_model(lab: &PaperLab) -> Model {
    model::fit(
        &lab.mapping,
        &FitParams {
            lmax: 5,
            origin: None,
        },
    )
    .unwrap()
    .0
}

/// Tracked positions follow the trajectory: the noise's error within the reported uncertainty
/// (mean |e|²/sd² within 0.5–2 × 3, no error beyond 6 sd), for both updates.
#[test]
fn tracking_a_moving_recording_matches_the_trajectory_within_the_noise() {
    let lab = lab(21, 2.0, 8.0);
    let model = fitted_model(&lab);
    let rec = lab.motion_recording().unwrap();
    for update in [Update::FirstOrder, Update::Lm] {
        let e = track(
            &lab,
            &model,
            &rec,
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
            "{update:?}: noise error rms {:.2} µm (mean z²/3 {m:.2}, worst {worst:.1} sd), model error rms \
             {:.1} µm, total rms {:.1} µm, ok {}/{}",
            rms(&e.noise) * 1e6,
            rms(&e.model) * 1e6,
            rms(&e.total) * 1e6,
            e.ok,
            e.all
        );
        assert!(
            e.ok * 10 >= e.all * 9,
            "{update:?}: ok {} of {}",
            e.ok,
            e.all
        );
        assert!((0.5..2.0).contains(&m), "{update:?}: mean z²/3 {m}");
        assert!(worst < 6.0, "{update:?}: worst {worst} sd");
    }
}

/// The tracking error against the window length (printed; run with `--ignored --nocapture` in
/// release): 0.25 s needs drives 4 Hz apart, the others use the lab's 2 Hz spacing.
#[test]
#[ignore]
fn tracking_error_versus_window_length() {
    eprintln!("| window (s) | update | prior | noise error rms (µm) | mean z²/3 | model error rms (µm) | total rms (µm) | rigid rot. err (deg) | ok |");
    eprintln!("|---|---|---|---|---|---|---|---|---|");
    for (window, spacing) in [(0.25, 4.0), (0.5, 2.0), (1.0, 2.0), (2.0, 2.0)] {
        let lab = lab(21, spacing, 30.0);
        let model = fitted_model(&lab);
        let rec = lab.motion_recording().unwrap();
        for (update, prior) in [
            (Update::FirstOrder, Prior::None),
            (Update::Lm, Prior::None),
            (Update::FirstOrder, Prior::Velocity),
        ] {
            let e = track(
                &lab,
                &model,
                &rec,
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
                "| {window} | {update:?} | {prior:?} | {:.2} | {m:.2} | {:.1} | {:.1} | {rot:.4} | {}/{} |",
                rms(&e.noise) * 1e6,
                rms(&e.model) * 1e6,
                rms(&e.total) * 1e6,
                e.ok,
                e.all
            );
        }
    }
}
