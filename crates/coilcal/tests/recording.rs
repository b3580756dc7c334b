//! Raw recordings of the simulated lab (`coilcal::sim::recording`): lock-in of the synthesized
//! recordings recovers the noiseless responses within the reported standard errors (sequential and
//! multiplexed, with 1/f noise, mains, offsets and drift), the noise has the density it claims, and a
//! moving array's recording follows its trajectory.

use coilcal::io::raw::Drive;
use coilcal::lockin::{fit_window, lockin, LockinOptions};
use coilcal::sim::paper::{PaperConfig, PaperLab};
use coilcal::sim::recording::{responses_at, synthesize, RigidPose, Source, Synthesized};

fn lab(seed: u64) -> PaperLab {
    PaperLab::new(&PaperConfig {
        seed,
        ..Default::default()
    })
    .unwrap()
}

/// (|z| < 1 count, |z| < 2 count, total, worst |z|) of lock-in against the truth.
fn z_scores(s: &Synthesized, tally: &mut [usize; 3], worst: &mut f64) {
    let out = lockin(&s.recording, &LockinOptions::default()).unwrap();
    for (c, row) in s.responses.iter().enumerate() {
        for (e, truth) in row.iter().enumerate() {
            let est = out.responses.values[c][e].unwrap();
            let sd = out.responses.sd.as_ref().unwrap()[c][e].unwrap();
            let z = ((est - truth) / sd).abs();
            tally[0] += usize::from(z < 1.0);
            tally[1] += usize::from(z < 2.0);
            tally[2] += 1;
            *worst = worst.max(z);
        }
    }
}

#[test]
fn sequential_and_multiplexed_recordings_lock_in_to_the_truth() {
    let lab = lab(2022);
    let seq = lab.opm_recordings(None).unwrap();
    let names: Vec<&str> = seq.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(names, ["opm_bx_coils", "opm_by_coils"]);
    let (_, bx) = &seq[0];
    assert_eq!(bx.recording.channels.len(), 24);
    assert_eq!(bx.recording.excitations.len(), 17);
    assert_eq!(bx.recording.n_samples(), 34_000);
    // The noiseless responses are the lab's (which add their own noise draw of sd S/√T).
    let lab_resp = lab.opm_responses(None).unwrap();
    for (c, name) in bx.recording.channels.iter().enumerate() {
        let r = lab_resp.channels.iter().position(|n| n == name).unwrap();
        for e in 0..17 {
            let sd = lab_resp.sd.as_ref().unwrap()[r][e].unwrap();
            let diff = (lab_resp.values[r][e].unwrap() - bx.responses[c][e]) / sd;
            assert!(diff.abs() < 6.0, "{name} {e}: {diff} sd");
        }
    }
    let mux = lab.multiplexed_recording().unwrap();
    assert_eq!(mux.recording.channels.len(), 48);
    assert_eq!(mux.recording.n_samples(), 10_000);
    let f: Vec<f64> = mux
        .recording
        .excitations
        .iter()
        .map(|d| d.frequency)
        .collect();
    assert_eq!(f.len(), 17);
    assert!(f.windows(2).all(|w| w[1] - w[0] >= 2.0) && f[0] >= 11.0);
    let out = lockin(&mux.recording, &LockinOptions::default()).unwrap();
    assert_eq!(out.windows[0].terms, 42);
    let (mut tally, mut worst) = ([0; 3], 0.0f64);
    for (_, s) in &seq {
        z_scores(s, &mut tally, &mut worst);
    }
    z_scores(&mux, &mut tally, &mut worst);
    assert!(worst < 5.0, "worst {worst} sd");
    eprintln!("one seed: {tally:?}, worst {worst:.2} sd");
}

#[test]
fn an_unmoved_array_gives_the_static_recording_and_a_moving_one_follows_its_trajectory() {
    let lab = lab(7);
    let rc = &lab.config.recording;
    let fs = rc.sampling_frequency;
    let drives = lab.multiplexed_drives(4.0, 8).unwrap();
    let noise = rc.noise(lab.config.opm.noise);
    let n = 4000;
    let fixed = synthesize(&lab, &lab.opm, &drives, n, fs, &noise, None, 1, 99).unwrap();
    let still = |_t: f64| RigidPose::identity();
    let moved = synthesize(&lab, &lab.opm, &drives, n, fs, &noise, Some(&still), 1, 99).unwrap();
    let worst = (&fixed.recording.data - &moved.recording.data)
        .iter()
        .fold(0.0f64, |m, x| m.max(x.abs()));
    let scale = fixed
        .recording
        .data
        .iter()
        .fold(0.0f64, |m, x| m.max(x.abs()));
    assert!(worst <= 1e-12 * scale, "{worst} of {scale}");

    // The trajectory: identity at 0, a few mm and degrees, smooth.
    let (rec, traj) = lab.motion_recording().unwrap();
    let p0 = traj.pose(0.0);
    assert!(p0.translation.norm() < 1e-15 && p0.rotation_vector().norm() < 1e-15);
    let mut peak_t = 0.0f64;
    let mut peak_r = 0.0f64;
    for k in 0..=300 {
        let p = traj.pose(k as f64 * 0.1);
        let head = traj.centre;
        peak_t = peak_t.max((p.apply(&head) - head).norm());
        peak_r = peak_r.max(p.rotation_vector().norm().to_degrees());
    }
    assert!((1e-3..1e-2).contains(&peak_t), "{peak_t} m");
    assert!((1.0..10.0).contains(&peak_r), "{peak_r} deg");
    // A 1 s window's lock-in matches the couplings at the pose of its middle, not at t = 0.
    let r = &rec.recording;
    let drives = lab.multiplexed_drives(r.duration(), 8).unwrap();
    let windows: Vec<Drive> = drives.iter().map(|d| d.drive.clone()).collect();
    let (start, len) = (20_000, 1000);
    let fit = fit_window(
        r.data.slice(ndarray::s![.., start..start + len]),
        start,
        fs,
        &windows,
        &LockinOptions::default(),
    )
    .unwrap();
    // Over a short window the amplitudes of a moving array ramp, and a ramp dκ/dt at frequency f_o
    // leaks into the fit at f_e by up to |dκ_o/dt| / (2π|f_o − f_e|) (the projection of t·sin θ_o
    // on the other drive's columns over a window of whole beat cycles): the bound the errors keep.
    let t_mid = (start as f64 + (len as f64 - 1.0) / 2.0) / fs;
    let truth = responses_at(&lab, &lab.opm, &drives, &traj.pose(t_mid));
    let (before, after) = (
        responses_at(&lab, &lab.opm, &drives, &traj.pose(t_mid - 0.05)),
        responses_at(&lab, &lab.opm, &drives, &traj.pose(t_mid + 0.05)),
    );
    let (mut z_mid, mut z_start) = (0.0f64, 0.0f64);
    for c in 0..48 {
        for e in 0..17 {
            let a = fit.amplitudes[c][e];
            let leak: f64 = (0..17)
                .filter(|&o| o != e)
                .map(|o| {
                    let rate = (after[c][o] - before[c][o]) / 0.1;
                    rate.abs()
                        / (std::f64::consts::TAU
                            * (windows[o].frequency - windows[e].frequency).abs())
                })
                .sum();
            z_mid = z_mid.max(((a.in_phase - truth[c][e]).abs() - leak).max(0.0) / a.sd_in_phase);
            z_start = z_start.max(((a.in_phase - rec.responses[c][e]) / a.sd_in_phase).abs());
        }
    }
    assert!(z_mid < 4.5, "{z_mid} sd beyond the leakage bound");
    assert!(
        z_start > 20.0,
        "the array did not move enough to matter: {z_start}"
    );
    assert!(matches!(drives[0].source, Source::Currents(_)));
}
