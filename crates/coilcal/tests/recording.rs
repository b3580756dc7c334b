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

/// erf(x), Abramowitz & Stegun 7.1.26 (|error| < 1.5e-7).
fn erf(x: f64) -> f64 {
    let t = 1.0 / (1.0 + 0.327_591_1 * x.abs());
    let y = 1.0
        - (((((1.061_405_429 * t - 1.453_152_027) * t) + 1.421_413_741) * t - 0.284_496_736) * t
            + 0.254_829_592)
            * t
            * (-x * x).exp();
    y.copysign(x)
}

/// The standard errors are honest: over many noise draws of the same lab, |lock-in − truth| < 1 sd in
/// ~68 % and < 2 sd in ~95 % of (channel, drive) pairs, sequential and multiplexed, with white and
/// 1/f noise, mains, offsets and drift. The lock-in's s² averages the noise over the band while the
/// estimate sees the density at f_e, so with 1/f noise the coverage is expected slightly below
/// nominal: for each drive, r² = S(f_e) / mean S over [1/T, f_s/2] (the offset and drift absorb
/// the rest) and P(|z| < k) = erf(k / (r√2)); the observed fractions must match that within 4
/// binomial standard errors (+0.5 %), and the nominal 68.3 % / 95.4 % within 3 % / 1.5 %.
#[test]
fn standard_errors_cover_the_truth_over_many_noise_draws() {
    let lab = lab(2022);
    let rc = lab.config.recording.clone();
    let fs = rc.sampling_frequency;
    let noise = rc.noise(lab.config.opm.noise);
    assert!(noise.flicker_corner > 0.0 && !noise.mains.is_empty() && noise.dc_offset > 0.0);
    let bx = lab.opm_channels_reading("bx");
    let seq = lab.sequential_drives(None, 3).unwrap();
    let mux = lab.multiplexed_drives(rc.multiplex_duration, 7).unwrap();
    let band_mean = |t: f64| {
        let (lo, hi) = (1.0 / t, fs / 2.0);
        let m = 4000;
        let h = (hi - lo) / m as f64;
        (0..=m)
            .map(|k| {
                let w = if k == 0 || k == m { 0.5 } else { 1.0 };
                w * noise.psd(lo + k as f64 * h, fs)
            })
            .sum::<f64>()
            * h
            / (hi - lo)
    };
    for (label, channels, drives, seeds) in [
        ("sequential", &bx, &seq, 24u64),
        ("multiplexed", &lab.opm, &mux, 12),
    ] {
        let n = (drives.iter().map(|d| d.drive.stop).fold(0.0, f64::max) * fs).round() as usize;
        let (mut within, mut expected, mut total) = ([0usize; 2], [0.0f64; 2], 0usize);
        for seed in 0..seeds {
            let s = synthesize(&lab, channels, drives, n, fs, &noise, None, 500 + seed, 0).unwrap();
            let out = lockin(&s.recording, &LockinOptions::default()).unwrap();
            for (e, d) in drives.iter().enumerate() {
                let t = d.drive.stop - d.drive.start;
                let r = (noise.psd(d.drive.frequency, fs) / band_mean(t)).sqrt();
                for c in 0..channels.len() {
                    let est = out.responses.values[c][e].unwrap();
                    let sd = out.responses.sd.as_ref().unwrap()[c][e].unwrap();
                    let z = ((est - s.responses[c][e]) / sd).abs();
                    for (k, w) in within.iter_mut().enumerate() {
                        let kk = (k + 1) as f64;
                        *w += usize::from(z < kk);
                        expected[k] += erf(kk / (r * 2f64.sqrt()));
                    }
                    total += 1;
                }
            }
        }
        for k in 0..2 {
            let (obs, exp) = (within[k] as f64 / total as f64, expected[k] / total as f64);
            let tol = 4.0 * (exp * (1.0 - exp) / total as f64).sqrt() + 0.005;
            eprintln!(
                "{label}: {} of {total} within {} sd = {:.2} % (expected {:.2} %, nominal {:.2} %)",
                within[k],
                k + 1,
                100.0 * obs,
                100.0 * exp,
                100.0 * erf((k + 1) as f64 / 2f64.sqrt())
            );
            assert!(
                (obs - exp).abs() < tol,
                "{label}, {} sd: {obs} vs {exp} ± {tol}",
                k + 1
            );
            let nominal = erf((k + 1) as f64 / 2f64.sqrt());
            assert!(
                (obs - nominal).abs() < [0.03, 0.015][k],
                "{label}: {obs} vs nominal {nominal}"
            );
        }
    }
}

/// Regression: the raw recordings (what the demo locks in) left out the OPM cross-axis projection
/// error that the synthetic responses have, so on `paper-realistic` the demo never saw it.
#[test]
fn recordings_carry_the_cross_axis_projection_error_of_their_session() {
    let mut config = PaperConfig::paper_realistic();
    config.recording = Default::default();
    let lab = PaperLab::new(&config).unwrap();
    assert!(lab.config.opm.residual_field > 0.0);
    let lab_resp = lab.opm_responses(None).unwrap();
    let seq = lab.opm_recordings(None).unwrap();
    let (mut worst, mut moved) = (0.0f64, 0.0f64);
    for (_, rec) in &seq {
        for (c, name) in rec.recording.channels.iter().enumerate() {
            let r = lab_resp.channels.iter().position(|n| n == name).unwrap();
            let k = lab.opm.iter().position(|t| &t.name == name).unwrap();
            for e in 0..rec.responses[c].len() {
                let sd = lab_resp.sd.as_ref().unwrap()[r][e].unwrap();
                let diff = (lab_resp.values[r][e].unwrap() - rec.responses[c][e]) / sd;
                worst = worst.max(diff.abs());
                // What the cell's own axis would read instead: many sd away.
                let session = if name.ends_with("-bx") { 3 } else { 5 };
                let own = lab.opm[k].axis;
                let eff = lab.opm_axis(k, session);
                moved = moved.max((eff - own).norm());
            }
        }
    }
    assert!(
        worst < 6.0,
        "recordings differ from the responses by {worst} sd"
    );
    // ε = B0/linewidth · cos 30° with B0 ~ 0.5 nT RMS against 15 nT: some cell's axis moves by > 1 %.
    assert!(moved > 0.01, "{moved}");
}
