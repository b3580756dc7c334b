//! Raw recordings of the simulated lab (`coilcal_sim::recording`): lock-in of the synthesized
//! recordings recovers the noiseless responses within the reported standard errors (sequential and
//! multiplexed, with 1/f noise, mains, offsets and drift), the noise has the density it claims, and a
//! moving array's recording follows its trajectory.

use coilcal::lockin::{fit_window, lockin, AmplitudeSlope, LockinOptions};
use coilcal::types::Drive;
use coilcal_sim::paper::{PaperConfig, PaperLab};
use coilcal_sim::recording::{responses_at, synthesize, RigidPose, Source, Synthesized};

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
    // 17 drives, 3 mains harmonics, offset and drift (42 terms) and the drives' amplitude slopes.
    assert_eq!(out.windows[0].terms, 42 + 2 * 17);
    assert!(out.windows[0].amplitude_slope);
    let (mut tally, mut worst) = ([0; 3], 0.0f64);
    for (_, s) in &seq {
        z_scores(s, &mut tally, &mut worst);
    }
    z_scores(&mux, &mut tally, &mut worst);
    assert!(worst < 5.0, "worst {worst} sd");
    eprintln!("one seed: {tally:?}, worst {worst:.2} sd");
}

/// The fluxgate validation's recordings hold the lab's noiseless fluxgate responses (the same
/// sessions' drift, the fluxgate's drive peak), and their lock-in recovers them within its sd.
#[test]
fn fluxgate_recordings_lock_in_to_the_fluxgate_responses() {
    let lab = lab(2022);
    let rec = lab.fluxgate_recordings(None).unwrap();
    let names: Vec<&str> = rec.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(names, ["fluxgate_coils"]);
    let (_, s) = &rec[0];
    assert_eq!(s.recording.channels.len(), lab.fluxgate.len());
    assert_eq!(s.recording.excitations.len(), 17);
    let lab_resp = lab.fluxgate_responses(None).unwrap();
    for (c, name) in s.recording.channels.iter().enumerate() {
        let r = lab_resp.channels.iter().position(|n| n == name).unwrap();
        for e in 0..17 {
            let sd = lab_resp.sd.as_ref().unwrap()[r][e].unwrap();
            let diff = (lab_resp.values[r][e].unwrap() - s.responses[c][e]) / sd;
            assert!(diff.abs() < 6.0, "{name} {e}: {diff} sd");
        }
    }
    let (mut tally, mut worst) = ([0; 3], 0.0f64);
    z_scores(s, &mut tally, &mut worst);
    assert!(worst < 5.0, "worst {worst} sd");
    // About 68 % within 1 sd and 95 % within 2 (306 responses).
    let n = tally[2] as f64;
    assert!((tally[0] as f64 / n - 0.683).abs() < 0.1, "{tally:?}");
    assert!((tally[1] as f64 / n - 0.954).abs() < 0.05, "{tally:?}");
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

/// The moving array's recording without noise, and one with noise, over `duration` s of the lab's
/// multiplexed drives, with the samples of the noise alone (the lab's noise, per channel times its
/// gain, from `seed`), so that many noise draws share one synthesis.
struct Moving {
    lab: PaperLab,
    drives: Vec<coilcal_sim::recording::DriveSpec>,
    trajectory: coilcal_sim::recording::Trajectory,
    clean: ndarray::Array2<f64>,
}

fn moving(seed: u64, duration: f64) -> Moving {
    let lab = lab(seed);
    let rc = &lab.config.recording;
    let fs = rc.sampling_frequency;
    let drives = lab.multiplexed_drives(duration, 8).unwrap();
    let trajectory = coilcal_sim::recording::Trajectory::from_config(&lab);
    let quiet = coilcal_sim::recording::Noise {
        density: 0.0,
        flicker_corner: 0.0,
        line_frequency: rc.line_frequency,
        mains: Vec::new(),
        dc_offset: 0.0,
        drift_rate: 0.0,
    };
    let pose = |t: f64| trajectory.pose(t);
    let n = (duration * fs).round() as usize;
    let clean = synthesize(&lab, &lab.opm, &drives, n, fs, &quiet, Some(&pose), 1, 1)
        .unwrap()
        .recording
        .data;
    Moving {
        lab,
        drives,
        trajectory,
        clean,
    }
}

impl Moving {
    fn noisy(&self, seed: u64) -> ndarray::Array2<f64> {
        use rand::SeedableRng;
        let fs = self.lab.config.recording.sampling_frequency;
        let noise = self.lab.config.recording.noise(self.lab.config.opm.noise);
        let mut data = self.clean.clone();
        for (c, mut row) in data.rows_mut().into_iter().enumerate() {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed * 1000 + c as u64);
            let gain = self.lab.opm[c].gain;
            for (v, w) in row
                .iter_mut()
                .zip(noise.samples(self.clean.ncols(), fs, &mut rng))
            {
                *v += gain * w;
            }
        }
        data
    }

    /// The lock-in of samples `first..first + len` of `data`, and the truth at the window's centre.
    fn window(
        &self,
        data: &ndarray::Array2<f64>,
        first: usize,
        len: usize,
        mode: AmplitudeSlope,
    ) -> (coilcal::lockin::WindowFit, Vec<Vec<f64>>) {
        let fs = self.lab.config.recording.sampling_frequency;
        let drives: Vec<Drive> = self.drives.iter().map(|d| d.drive.clone()).collect();
        let fit = fit_window(
            data.slice(ndarray::s![.., first..first + len]),
            first,
            fs,
            &drives,
            &LockinOptions {
                amplitude_slope: mode,
                ..Default::default()
            },
        )
        .unwrap();
        let t_mid = (first as f64 + (len as f64 - 1.0) / 2.0) / fs;
        let truth = responses_at(
            &self.lab,
            &self.lab.opm,
            &self.drives,
            &self.trajectory.pose(t_mid),
        );
        (fit, truth)
    }
}

/// The window mean of the couplings over samples `first..first + len` (trapezoid rule over 41
/// poses; the couplings are smooth in time).
fn window_mean(m: &Moving, first: usize, len: usize) -> Vec<Vec<f64>> {
    let fs = m.lab.config.recording.sampling_frequency;
    let pts = 41;
    let mut mean = vec![vec![0.0; m.drives.len()]; m.lab.opm.len()];
    for q in 0..pts {
        let t = (first as f64 + (len as f64 - 1.0) * q as f64 / (pts - 1) as f64) / fs;
        let w = if q == 0 || q == pts - 1 { 0.5 } else { 1.0 } / (pts - 1) as f64;
        let k = responses_at(&m.lab, &m.lab.opm, &m.drives, &m.trajectory.pose(t));
        for (row, krow) in mean.iter_mut().zip(&k) {
            for (v, x) in row.iter_mut().zip(krow) {
                *v += w * x;
            }
        }
    }
    mean
}

fn rms(v: &[f64]) -> f64 {
    (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt()
}

/// On a moving array the amplitude slope removes the lock-in's motion bias: the noiseless
/// recording's lock-in against the couplings at the window's centre and against their mean over
/// the window, in units of the noisy window's standard error, over 1 and 2 s windows along the lab's
/// trajectory. Without the slope a response's ramp leaks into the neighbouring frequencies (rms
/// 8-13 sd) and the ramp left in the residual inflates the standard errors (3-7×). With it the
/// lock-in is the window mean of the response within the noise (rms < 1 sd: what is left is the
/// curvature's leak, ~|κ̈|/(2πΔf)²), and at 1 s also the response at the centre (rms < 0.75 sd,
/// every one < 2.5 sd); at 2 s the window mean itself is off the centre value by the curvature,
/// κ̈T²/24, several sd (module doc: the slope takes out the first order of the motion, not the
/// second).
#[test]
fn the_amplitude_slope_removes_the_moving_arrays_lockin_bias() {
    let m = moving(7, 12.0);
    let noisy = m.noisy(5);
    let fs = m.lab.config.recording.sampling_frequency;
    // At 0.5 s the 2 Hz spacing is 1/T: too close for slopes (module doc), auto falls back.
    let (short, _) = m.window(&noisy, 500, 500, AmplitudeSlope::Auto);
    assert!(short.amplitude_slope.iter().all(|s| !s));
    for window in [1.0, 2.0] {
        let len = (window * fs) as usize;
        let (mut centre, mut mean, mut without, mut inflation) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for first in [500, 3300, 6100, 8900] {
            let (clean_on, truth) = m.window(&m.clean, first, len, AmplitudeSlope::Auto);
            let (clean_off, _) = m.window(&m.clean, first, len, AmplitudeSlope::Off);
            let (noisy_on, _) = m.window(&noisy, first, len, AmplitudeSlope::Auto);
            let (noisy_off, _) = m.window(&noisy, first, len, AmplitudeSlope::Off);
            assert!(clean_on.amplitude_slope.iter().all(|s| *s));
            assert_eq!(clean_on.terms, clean_off.terms + 2 * m.drives.len());
            let averaged = window_mean(&m, first, len);
            for (c, row) in truth.iter().enumerate() {
                for (e, k) in row.iter().enumerate() {
                    let sd = noisy_on.amplitudes[c][e].sd_in_phase;
                    let est = clean_on.amplitudes[c][e].in_phase;
                    centre.push((est - k) / sd);
                    mean.push((est - averaged[c][e]) / sd);
                    without.push((clean_off.amplitudes[c][e].in_phase - k) / sd);
                    inflation.push(noisy_off.amplitudes[c][e].sd_in_phase / sd);
                }
            }
        }
        let worst = centre.iter().fold(0.0f64, |w, x| w.max(x.abs()));
        inflation.sort_by(f64::total_cmp);
        let median_inflation = inflation[inflation.len() / 2];
        eprintln!(
            "{window} s: bias with the slope: against the centre rms {:.3} sd (worst {worst:.2}), \
             against the window mean rms {:.3} sd; without the slope {:.2} sd; median sd without / \
             with {median_inflation:.2}",
            rms(&centre),
            rms(&mean),
            rms(&without)
        );
        assert!(rms(&mean) < 1.0, "{window} s: {}", rms(&mean));
        if window == 1.0 {
            assert!(
                rms(&centre) < 0.75 && worst < 2.5,
                "{} {worst}",
                rms(&centre)
            );
        }
        assert!(rms(&without) > 5.0, "{window} s: the motion did not matter");
        assert!(median_inflation > 2.0, "{window} s: {median_inflation}");
    }
}

/// The standard errors stay honest on a moving array: over many noise draws of the lab's moving
/// recording, 1 s windows (amplitude slopes, the default for multiplexed drives). The lock-in's
/// error from noise, noisy − noiseless recording's lock-in, is within 1 sd in ~68 % and within 2 sd
/// in ~95 % of (channel, drive) pairs, as expected from the 1/f spectrum (as in
/// `standard_errors_cover_the_truth_over_many_noise_draws`); against the truth at each window's
/// centre the fractions match those expected with each pair's motion bias b (the noiseless
/// recording's error, ~0.5 sd rms): P(|b + rZ| < k).
#[test]
fn standard_errors_cover_the_truth_on_a_moving_array() {
    let m = moving(11, 8.0);
    let rc = &m.lab.config.recording;
    let fs = rc.sampling_frequency;
    let noise = rc.noise(m.lab.config.opm.noise);
    let len = 1000;
    let band_mean = {
        let (lo, hi) = (fs / len as f64, fs / 2.0);
        let k = 4000;
        let h = (hi - lo) / k as f64;
        (0..=k)
            .map(|i| {
                let w = if i == 0 || i == k { 0.5 } else { 1.0 };
                w * noise.psd(lo + i as f64 * h, fs)
            })
            .sum::<f64>()
            * h
            / (hi - lo)
    };
    let windows: Vec<(usize, coilcal::lockin::WindowFit, Vec<Vec<f64>>)> = (0..7)
        .map(|w| {
            let first = 500 + w * len;
            let (clean, truth) = m.window(&m.clean, first, len, AmplitudeSlope::Auto);
            (first, clean, truth)
        })
        .collect();
    // [noise, truth] × [1 sd, 2 sd].
    let (mut within, mut expected, mut total) = ([[0usize; 2]; 2], [[0.0f64; 2]; 2], 0usize);
    let mut bias = Vec::new();
    for seed in 0..6 {
        let data = m.noisy(100 + seed);
        for (first, clean, truth) in &windows {
            let (fit, _) = m.window(&data, *first, len, AmplitudeSlope::Auto);
            for (c, row) in truth.iter().enumerate() {
                for (e, k) in row.iter().enumerate() {
                    let a = fit.amplitudes[c][e];
                    let sd = a.sd_in_phase;
                    let reference = clean.amplitudes[c][e].in_phase;
                    let b = (reference - k) / sd;
                    bias.push(b);
                    let z = [(a.in_phase - reference) / sd, (a.in_phase - k) / sd];
                    let r = (noise.psd(m.drives[e].drive.frequency, fs) / band_mean).sqrt();
                    for j in 0..2 {
                        let kk = (j + 1) as f64;
                        let s = r * 2f64.sqrt();
                        for (q, shift) in [0.0, b].into_iter().enumerate() {
                            within[q][j] += usize::from(z[q].abs() < kk);
                            expected[q][j] += 0.5 * (erf((kk - shift) / s) + erf((kk + shift) / s));
                        }
                    }
                    total += 1;
                }
            }
        }
    }
    eprintln!("moving, 1 s windows: motion bias rms {:.3} sd", rms(&bias));
    for (q, label) in ["noise (vs the noiseless lock-in)", "total (vs the truth)"]
        .iter()
        .enumerate()
    {
        for j in 0..2 {
            let (obs, exp) = (
                within[q][j] as f64 / total as f64,
                expected[q][j] / total as f64,
            );
            let tol = 4.0 * (exp * (1.0 - exp) / total as f64).sqrt() + 0.005;
            eprintln!(
                "moving, 1 s windows, {label}: {} of {total} within {} sd = {:.2} % (expected \
                 {:.2} %)",
                within[q][j],
                j + 1,
                100.0 * obs,
                100.0 * exp
            );
            assert!(
                (obs - exp).abs() < tol,
                "{label}, {} sd: {obs} vs {exp} ± {tol}",
                j + 1
            );
        }
    }
}
