//! Tracking a moving array (`coilcal::track`): the updates against a known rigid trajectory.
//!
//! The responses come from the coil model itself (exact VSH fields of a random 17-coil lmax-5 model)
//! at the array's true pose at each window's time, with Gaussian noise of a known standard error, so
//! that the only errors are the noise's and the tracker's. Tolerances follow from the reported
//! uncertainty: with sd_pos the per-axis RMS sd, |r̂ − r|²/sd_pos² is χ²₃ when the sd is honest.

use coilcal::calibrate::Status;
use coilcal::model::Model;
use coilcal::track::{self, Amplitudes, Prior, StartChannel, TrackParams, Tracker, Update};
use coilcal::{Mat3, Vec3};
use coilcal_sim::lab::{self, TrueChannel};
use coilcal_sim::tracking;
use nalgebra::{DMatrix, Rotation3, Unit};
use rand::Rng;

/// The array's true pose at time t: rotation about its centroid and displacement of the centroid.
/// A few mm and degrees over tens of seconds, smooth.
fn pose(t: f64) -> (Mat3, Vec3) {
    let tau = std::f64::consts::TAU;
    let axis = Unit::new_normalize(Vec3::new(0.3, 0.5, 0.8));
    let angle = 2f64.to_radians() * (tau * t / 25.0).sin();
    let rot = *Rotation3::from_axis_angle(&axis, angle).matrix();
    let d = Vec3::new(
        2e-3 * (tau * t / 20.0).sin(),
        1e-3 * (1.0 - (tau * t / 15.0).cos()),
        0.5e-3 * (tau * t / 10.0).sin(),
    );
    (rot, d)
}

struct Lab {
    model: Model,
    truth: Vec<TrueChannel>,
    centre: Vec3,
}

fn lab(seed: u64) -> Lab {
    let model = lab::synthetic_model(17, 5, seed).unwrap();
    // 24 two-channel sensors within 6 cm of the origin.
    let truth = lab::random_channels(48, 2, &model.origin, 0.06, 1e9, seed + 1);
    let centre = truth.iter().map(|c| c.position).sum::<Vec3>() / truth.len() as f64;
    Lab {
        model,
        truth,
        centre,
    }
}

impl Lab {
    fn at(&self, t: f64) -> Vec<TrueChannel> {
        let (rot, d) = pose(t);
        self.truth
            .iter()
            .map(|c| TrueChannel {
                position: self.centre + rot * (c.position - self.centre) + d,
                axis: rot * c.axis,
                ..c.clone()
            })
            .collect()
    }

    fn start(&self) -> Vec<StartChannel> {
        tracking::start_channels(&self.truth)
    }

    /// Responses at time t with relative noise `rel` (of each channel's RMS response).
    fn amplitudes(&self, t: f64, rel: f64, rng: &mut impl Rng) -> Amplitudes {
        tracking::model_amplitudes(&self.model, &self.at(t), rel, rng)
    }
}

struct Run {
    /// Per step and sensor: |error|² / sd_pos².
    z2: Vec<f64>,
    /// Per step and sensor: |error| (m).
    err: Vec<f64>,
    statuses_ok: usize,
    statuses: usize,
    /// Rigid: per step, (translation error, rotation error (rad), predicted translation sd,
    /// predicted rotation sd per axis (rad)).
    rigid: Vec<(f64, f64, f64, f64)>,
}

fn run(lab: &Lab, params: TrackParams, steps: usize, dt: f64, rel: f64, seed: u64) -> Run {
    let start = lab.start();
    let mut tracker = Tracker::new(&lab.model, &start, params).unwrap();
    let mut rng = lab::rng(seed);
    let mut out = Run {
        z2: Vec::new(),
        err: Vec::new(),
        statuses_ok: 0,
        statuses: 0,
        rigid: Vec::new(),
    };
    for k in 1..=steps {
        let t = k as f64 * dt;
        let amp = lab.amplitudes(t, rel, &mut rng);
        let step = tracker.update(t, &amp).unwrap();
        let now = lab.at(t);
        let mut sd_sum = 0.0;
        for (i, c) in step.channels.iter().enumerate() {
            out.statuses += 1;
            if c.status == Status::Ok {
                out.statuses_ok += 1;
            }
            // One entry per sensor (its first channel).
            if i % 2 == 0 {
                let e = (c.position - now[i].position).norm();
                out.err.push(e);
                out.z2.push(e * e / (c.sd_pos * c.sd_pos));
                sd_sum += c.sd_pos;
            }
        }
        let (initial, current) = tracker.sensor_positions();
        let head = track::head_position(&initial, &current).unwrap();
        let (rot, d) = pose(t);
        // The true centroid displacement is d (rotation about the centroid).
        let rot_err = (head.transform.rotation * rot.transpose()).trace();
        let rot_err = (0.5 * (rot_err - 1.0)).clamp(-1.0, 1.0).acos();
        let n = current.len() as f64;
        let sd = sd_sum / n;
        // A rotation δω about an axis moves sensor i by δω × (p_i − c): its information is
        // Σ_i |p_i − c|⊥² / sd², about (2/3) Σ_i |p_i − c|² / sd² per axis.
        let c0 = initial.iter().sum::<Vec3>() / n;
        let spread: f64 = initial.iter().map(|p| (p - c0).norm_squared()).sum();
        let sd_rot = sd / (spread * 2.0 / 3.0).sqrt();
        out.rigid.push((
            (head.translation - d).norm(),
            rot_err,
            sd / n.sqrt(),
            sd_rot,
        ));
    }
    out
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len() as f64
}

fn rms(v: &[f64]) -> f64 {
    (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt()
}

/// Both updates follow the trajectory with honest uncertainties: the mean of |e|²/sd² is 3 (χ²₃)
/// within the sampling error of 24 sensors × 100 steps (correlated over a sensor's steps, so a wide
/// band, 0.6–1.6 × 3), and no error is beyond 6 sd (P(χ²₃ > 36) ≈ 1e-7).
#[test]
fn tracked_positions_match_the_trajectory_within_the_reported_uncertainty() {
    let lab = lab(11);
    for update in [Update::FirstOrder, Update::Lm] {
        let r = run(
            &lab,
            TrackParams {
                update,
                ..Default::default()
            },
            100,
            0.1,
            1e-3,
            5,
        );
        let m = mean(&r.z2) / 3.0;
        let worst = r.z2.iter().cloned().fold(0.0, f64::max).sqrt();
        eprintln!(
            "{update:?}: rms error {:.2} µm, mean z²/3 {m:.2}, worst {worst:.1} sd, ok {}/{}",
            rms(&r.err) * 1e6,
            r.statuses_ok,
            r.statuses
        );
        assert!((0.6..1.6).contains(&m), "{update:?}: mean z²/3 = {m}");
        assert!(worst < 6.0, "{update:?}: worst error {worst} sd");
        assert_eq!(r.statuses_ok, r.statuses, "{update:?}: every channel ok");
        // The motion is 2 mm and 2° (2 mm at 6 cm from the centre); the errors are a tenth of it.
        assert!(rms(&r.err) < 2e-4, "{update:?}: rms error {}", rms(&r.err));
    }
}

/// With a smooth trajectory sampled at 10 Hz, a constant-velocity prior whose process noise matches
/// the motion averages the noise over several windows: its RMS error is below the unfiltered one.
#[test]
fn kalman_prior_reduces_the_error_on_a_smooth_trajectory() {
    let lab = lab(12);
    let base = run(&lab, TrackParams::default(), 150, 0.1, 3e-3, 6);
    // The trajectory's acceleration is ~2 mm·(2π/20 s)² ≈ 0.2 mm/s²; q = 1e-4 m/s^1.5 follows it.
    let vel = run(
        &lab,
        TrackParams {
            prior: Prior::Velocity,
            process_noise: 1e-4,
            axis_noise: 1e-3,
            ..Default::default()
        },
        150,
        0.1,
        3e-3,
        6,
    );
    let pos = run(
        &lab,
        TrackParams {
            prior: Prior::Position,
            process_noise: 1e-3,
            axis_noise: 1e-3,
            ..Default::default()
        },
        150,
        0.1,
        3e-3,
        6,
    );
    // Skip the first 20 steps (the filter's start).
    let tail = |r: &Run| rms(&r.err[24 * 20..]);
    eprintln!(
        "rms error: none {:.2} µm, position {:.2} µm, velocity {:.2} µm",
        tail(&base) * 1e6,
        tail(&pos) * 1e6,
        tail(&vel) * 1e6
    );
    assert!(tail(&vel) < 0.8 * tail(&base));
    assert!(tail(&pos) < tail(&base));
    // The filtered sd stays honest.
    let m = mean(&vel.z2[24 * 20..]) / 3.0;
    assert!((0.4..2.0).contains(&m), "velocity prior: mean z²/3 = {m}");
}

/// The rigid head-movement trace follows the true movement: the centroid's displacement within 6
/// times its predicted sd (sd_pos/√n for n sensors), the rotation within 6 times its predicted sd per
/// axis (sd_pos / √((2/3) Σ|p_i − c|²)); both 3-D errors, so P(> 6 sd) ≈ 1e-7.
#[test]
fn rigid_trace_matches_the_true_movement() {
    let lab = lab(13);
    let r = run(&lab, TrackParams::default(), 100, 0.1, 1e-3, 7);
    for (k, &(dt, dr, sd, sd_rot)) in r.rigid.iter().enumerate() {
        assert!(dt < 6.0 * sd, "step {k}: translation error {dt} m, sd {sd}");
        assert!(
            dr < 6.0 * sd_rot,
            "step {k}: rotation error {dr} rad, sd {sd_rot}"
        );
    }
    let worst = |f: fn(&(f64, f64, f64, f64)) -> f64| r.rigid.iter().map(f).fold(0.0, f64::max);
    eprintln!(
        "rigid: worst translation error {:.1} µm, rotation {:.4} deg",
        worst(|x| x.0) * 1e6,
        worst(|x| x.1).to_degrees()
    );
    // The movement itself is well above the errors.
    let (rot, d) = pose(6.25);
    assert!(d.norm() > 1e-3 && (0.5 * (rot.trace() - 1.0)).acos().to_degrees() > 1.9);
}

/// A channel whose responses are missing in a window is `bad-input`; its sensor is updated from its
/// other channel, and every other sensor is unaffected.
#[test]
fn a_channel_without_responses_is_bad_input_and_the_others_go_on() {
    let lab = lab(14);
    let start = lab.start();
    let mut tracker = Tracker::new(&lab.model, &start, TrackParams::default()).unwrap();
    let mut rng = lab::rng(3);
    let mut amp = lab.amplitudes(0.1, 1e-3, &mut rng);
    amp.values[(4, 2)] = f64::NAN;
    let step = tracker.update(0.1, &amp).unwrap();
    assert_eq!(step.channels[4].status, Status::BadInput);
    assert!(step.channels[4].rel_residual.is_nan());
    let now = lab.at(0.1);
    for (i, c) in step.channels.iter().enumerate().filter(|(i, _)| *i != 4) {
        assert_eq!(c.status, Status::Ok, "channel {i}");
        assert!((c.position - now[i].position).norm() < 6.0 * c.sd_pos);
    }
    // Shape and time errors are errors, not panics.
    let small = Amplitudes {
        values: DMatrix::zeros(3, 17),
        sd: DMatrix::zeros(3, 17),
    };
    assert!(tracker.update(0.2, &small).is_err());
    assert!(tracker.update(0.1, &amp).is_err());
}
