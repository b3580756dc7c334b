//! Sensors with a frequency response (`coilcal_sim::recording::SensorResponse`, `opm.bandwidth`):
//! the simulated OPMs read each drive through a first-order low pass, so the lock-in's quadrature
//! over in-phase ratio is tan(arg H(f)) and the amplitude |H(f)| times the instant one; the
//! defaults keep instant sensors.

use coilcal::lockin::{lockin, LockinOptions};
use coilcal_sim::paper::{PaperConfig, PaperLab};
use coilcal_sim::recording::{SensorResponse, Synthesized};

/// A lab whose OPMs have cut-offs 80–200 Hz (140 Hz ± 43 %) and multiplexed drives from 21 Hz
/// in 5 Hz steps (up to ~105 Hz, the mains skipped).
pub fn lagging_lab(seed: u64) -> PaperLab {
    let mut c = PaperConfig {
        seed,
        ..Default::default()
    };
    c.opm.bandwidth = 140.0;
    c.opm.bandwidth_spread = 60.0 / 140.0;
    c.recording.multiplex_first = 21.0;
    c.recording.multiplex_spacing = 5.0;
    PaperLab::new(&c).unwrap()
}

#[test]
fn the_defaults_keep_instant_sensors_paper_realistic_lags_and_a_bandwidth_draws_cut_offs_around_it()
{
    let lab = PaperLab::new(&PaperConfig::default()).unwrap();
    assert!(lab.opm_response.iter().all(SensorResponse::is_instant));
    let lag = lagging_lab(2022);
    assert_eq!(lag.opm_response.len(), lag.opm.len());
    for r in &lag.opm_response {
        assert!((80.0..=200.0).contains(&r.cutoff), "{}", r.cutoff);
        assert_eq!(r.latency, 0.0);
    }
    // Only the sensors change: every other draw of the lab is the same.
    for (a, b) in lab.opm.iter().zip(&lag.opm) {
        assert_eq!((a.position, a.axis, a.gain), (b.position, b.axis, b.gain));
    }
    // `paper` keeps instant sensors (the default above); `paper-realistic` lags, 135 Hz ± 30 %.
    let real = PaperLab::new(&PaperConfig::paper_realistic()).unwrap();
    assert!(real.opm_response.iter().all(|r| !r.is_instant()));
    for r in &real.opm_response {
        assert!((94.5..=175.5).contains(&r.cutoff), "{}", r.cutoff);
        assert_eq!(r.latency, 0.0);
    }
    assert!(real.sensor_response(&real.fluxgate[0].name).is_instant());
    // The fluxgate stays instant, also in a lab with lagging OPMs.
    assert!(lag.sensor_response(&lag.fluxgate[0].name).is_instant());
    let h = SensorResponse {
        cutoff: 100.0,
        latency: 1e-3,
    };
    let (g, p) = h.at(100.0);
    assert!((g - 0.5f64.sqrt()).abs() < 1e-15);
    assert!((p - (-std::f64::consts::FRAC_PI_4 - std::f64::consts::TAU * 0.1)).abs() < 1e-15);
}

/// Per channel and drive of `s`: (true phase arg H, measured atan2(Q, I), its sd, |H|·κ, I, Q, sd of I).
fn phases(s: &Synthesized) -> Vec<(f64, f64, f64, f64, f64, f64, f64)> {
    let out = lockin(&s.recording, &LockinOptions::default()).unwrap();
    let mut v = Vec::new();
    for (c, row) in s.responses.iter().enumerate() {
        for (e, kappa) in row.iter().enumerate() {
            let f = s.recording.excitations[e].frequency;
            let (gain, arg) = s.sensors[c].at(f);
            let i = out.in_phase.values[c][e].unwrap();
            let q = out.quadrature.values[c][e].unwrap();
            let sd = out.in_phase.sd.as_ref().unwrap()[c][e].unwrap();
            v.push((arg, q.atan2(i), sd / i.hypot(q), gain * kappa, i, q, sd));
        }
    }
    v
}

#[test]
fn a_lagging_sensor_reads_the_drive_through_its_first_order_response() {
    let lab = lagging_lab(2023);
    let mux = lab.multiplexed_recording().unwrap();
    let f: Vec<f64> = mux
        .recording
        .excitations
        .iter()
        .map(|d| d.frequency)
        .collect();
    assert!(f[0] == 21.0 && *f.last().unwrap() > 95.0, "{f:?}");
    let (mut strong, mut worst_phase, mut worst_amp) = (0, 0.0f64, 0.0f64);
    for (arg, measured, sd, truth, i, q, sd_i) in phases(&mux) {
        // Noise-level responses have no phase to speak of.
        if truth.abs() < 100.0 * sd_i {
            continue;
        }
        strong += 1;
        // The measured angle (folded onto the response's sign) against arg H, in sd.
        let folded = if truth < 0.0 {
            (-q).atan2(-i)
        } else {
            measured
        };
        worst_phase = worst_phase.max(((folded - arg) / sd).abs());
        // Q/I = tan(arg H).
        assert!(
            (q / i - arg.tan()).abs() < 6.0 * sd * (1.0 + arg.tan().powi(2)),
            "{q}/{i} against tan {arg}"
        );
        // The amplitude is |H|·κ.
        worst_amp = worst_amp.max(((i.hypot(q) - truth.abs()) / sd_i).abs());
    }
    assert!(strong > 200, "{strong} strong responses");
    assert!(worst_phase < 5.0, "worst phase {worst_phase} sd");
    assert!(worst_amp < 5.0, "worst amplitude {worst_amp} sd");
}

#[test]
fn every_recording_of_the_lab_reads_through_the_sensors() {
    let lab = lagging_lab(2024);
    let seq = lab.opm_recordings(None).unwrap();
    for (name, s) in &seq {
        assert!(s.sensors.iter().all(|r| !r.is_instant()), "{name}");
    }
    for (name, s) in lab.phantom_recordings().unwrap() {
        assert!(s.sensors.iter().all(|r| !r.is_instant()), "{name}");
    }
    for (name, s) in lab.fluxgate_recordings(None).unwrap() {
        assert!(s.sensors.iter().all(SensorResponse::is_instant), "{name}");
    }
    // At the drive frequency (20 Hz) every strong response lags by atan(20/f_c).
    let (_, bx) = &seq[0];
    let mut n = 0;
    for (arg, measured, sd, truth, _, _, sd_i) in phases(bx) {
        if truth > 100.0 * sd_i {
            n += 1;
            assert!(
                ((measured - arg) / sd).abs() < 5.0,
                "{measured} against {arg}"
            );
        }
    }
    assert!(n > 50, "{n}");
}

/// The drive frequencies of [`each_coil_at_its_frequency`] (Hz).
const FREQUENCIES: [f64; 5] = [20.0, 35.0, 47.0, 70.0, 95.0];

/// `lab`'s OPMs recording session 3's drives, each coil alone at one of [`FREQUENCIES`] in turn,
/// with noise drawn from `noise_seed`.
fn each_coil_at_its_frequency(lab: &PaperLab, noise_seed: u64) -> Synthesized {
    use coilcal_sim::recording::synthesize;
    let mut drives = lab.sequential_drives(None, 3).unwrap();
    for (k, d) in drives.iter_mut().enumerate() {
        d.drive.frequency = FREQUENCIES[k % FREQUENCIES.len()];
    }
    let rc = &lab.config.recording;
    let fs = rc.sampling_frequency;
    let n = (drives.last().unwrap().drive.stop * fs).round() as usize;
    let noise = rc.noise(lab.config.opm.noise);
    synthesize(lab, &lab.opm, &drives, n, fs, &noise, None, noise_seed, 77).unwrap()
}

/// The held-out case of issue 24: each coil alone at one of 20, 35, 47, 70, 95 Hz, cut-offs
/// 80–200 Hz. Per frequency: (mean relative bias of the in-phase part against κ, mean of
/// cos²ψ − 1, RMS of the projected responses' error over their sd, RMS relative error of the
/// projection against |H|·κ, RMS relative sd).
fn held_out(seed: u64) -> Vec<(f64, f64, f64, f64, f64, f64)> {
    let lab = lagging_lab(seed);
    let s = each_coil_at_its_frequency(&lab, seed);
    let out = lockin(&s.recording, &LockinOptions::default()).unwrap();
    let mut rows = Vec::new();
    for &f in &FREQUENCIES {
        let (mut bias, mut cos2, mut z2, mut rel2, mut sd2, mut count) =
            (0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
        for (c, row) in s.responses.iter().enumerate() {
            let (gain, arg) = s.sensors[c].at(f);
            for (e, kappa) in row.iter().enumerate() {
                let sd = out.responses.sd.as_ref().unwrap()[c][e].unwrap();
                let truth = gain * kappa;
                if s.recording.excitations[e].frequency != f || truth.abs() < 50.0 * sd {
                    continue;
                }
                let est = out.responses.values[c][e].unwrap();
                let i = out.in_phase.values[c][e].unwrap();
                bias += i / kappa - 1.0;
                cos2 += arg.cos().powi(2) - 1.0;
                z2 += ((est - truth) / sd).powi(2);
                rel2 += ((est - truth) / truth).powi(2);
                sd2 += (sd / truth).powi(2);
                count += 1.0;
            }
        }
        rows.push((
            f,
            bias / count,
            cos2 / count,
            (z2 / count).sqrt(),
            (rel2 / count).sqrt(),
            (sd2 / count).sqrt(),
        ));
    }
    rows
}

#[test]
fn responses_read_on_the_channel_phase_are_the_lagging_sensors_truth() {
    for seed in [2022, 2023] {
        for (f, bias, cos2, z, rel, sd) in held_out(seed) {
            eprintln!(
                "seed {seed}, {f} Hz: in-phase {:+.2} % (cos²ψ − 1 {:+.2} %), projected RMS error \
                 {z:.3} sd ({:.4} %, sd {:.4} %)",
                100.0 * bias,
                100.0 * cos2,
                100.0 * rel,
                100.0 * sd
            );
            // The in-phase part is the projection times cos ψ: |H|·κ·cos ψ = κ·cos²ψ, κ the DC
            // response.
            assert!(
                (bias - cos2).abs() < 0.1 * cos2.abs() + 1e-4,
                "{f}: {bias} against {cos2}"
            );
            assert!(z < 1.1, "{f} Hz: projected RMS error {z} sd");
        }
    }
}

#[test]
fn instant_sensors_keep_their_in_phase_responses_exactly() {
    let lab = PaperLab::new(&PaperConfig::default()).unwrap();
    for (name, s) in lab.opm_recordings(None).unwrap() {
        let out = lockin(&s.recording, &LockinOptions::default()).unwrap();
        assert_eq!(out.responses, out.in_phase, "{name}");
        assert!(out.phases.iter().all(|p| !p.projected), "{name}");
        // What reading them on their (insignificant) phase would have changed, in sd.
        let mut worst = 0.0f64;
        for p in &out.phases {
            for &e in &p.excitations {
                let i = out.in_phase.values[p.channel][e].unwrap();
                let q = out.quadrature.values[p.channel][e].unwrap();
                let sd = out.in_phase.sd.as_ref().unwrap()[p.channel][e].unwrap();
                worst = worst.max(((i * p.phase.cos() + q * p.phase.sin() - i) / sd).abs());
            }
        }
        eprintln!(
            "{name}: projecting on the phase anyway would move a response by ≤ {worst:.2e} sd"
        );
        assert!(worst < 0.1, "{worst}");
    }
}

/// The lock-in job on [`each_coil_at_its_frequency`]'s recording of `lab`: the job's outcome and
/// the recording with its truth.
fn many_frequencies(
    lab: &PaperLab,
    options: &coilcal::jobs::lockin::Options,
) -> (coilcal::jobs::lockin::Outcome, Synthesized) {
    let s = each_coil_at_its_frequency(lab, 11);
    let input = coilcal::jobs::lockin::Input {
        recording: &s.recording,
    };
    (coilcal::jobs::lockin::run(&input, options).unwrap(), s)
}

/// RMS over the strong responses of (response − κ)/sd, κ the DC truth.
fn dc_error_in_sd(out: &coilcal::jobs::lockin::Outcome, s: &Synthesized) -> (f64, usize) {
    let r = &out.result.responses;
    let (mut z2, mut n) = (0.0, 0);
    for (c, row) in s.responses.iter().enumerate() {
        for (e, kappa) in row.iter().enumerate() {
            let sd = r.sd.as_ref().unwrap()[c][e].unwrap();
            if kappa.abs() < 50.0 * sd {
                continue;
            }
            z2 += ((r.values[c][e].unwrap() - kappa) / sd).powi(2);
            n += 1;
        }
    }
    ((z2 / n as f64).sqrt(), n)
}

#[test]
fn the_lockin_job_reads_lagging_sensors_at_dc_within_the_noise() {
    let options = coilcal::jobs::lockin::Options::default();
    for seed in [2022, 2023] {
        let lab = lagging_lab(seed);
        let (out, s) = many_frequencies(&lab, &options);
        assert!(out.warnings.is_empty(), "{:?}", out.warnings);
        let (z, n) = dc_error_in_sd(&out, &s);
        eprintln!("seed {seed}: DC responses' RMS error {z:.3} sd over {n}");
        assert!(n > 300, "{n}");
        assert!(z < 1.1, "RMS error {z} sd");
        // Every channel lags, and its cut-off is fitted.
        for r in &out.frequency_response {
            let truth = s.sensors[r.channel].cutoff;
            assert!(r.corrected, "{}", r.channel);
            assert!(
                ((r.cutoff - truth) / r.cutoff_sd).abs() < 5.0,
                "channel {}: cut-off {} ± {} against {truth}",
                r.channel,
                r.cutoff,
                r.cutoff_sd
            );
        }
        // Without the correction the responses are those at each drive's frequency: many sd off.
        let raw = coilcal::jobs::lockin::Options {
            frequency_response: false,
            ..Default::default()
        };
        let (out, s) = many_frequencies(&lab, &raw);
        assert!(out.frequency_response.is_empty());
        assert!(dc_error_in_sd(&out, &s).0 > 20.0);
    }
}

#[test]
fn the_cut_off_of_every_channel_is_within_five_percent_on_multiplexed_drives() {
    let lab = lagging_lab(2025);
    let mux = lab.multiplexed_recording().unwrap();
    let f: Vec<f64> = mux
        .recording
        .excitations
        .iter()
        .map(|d| d.frequency)
        .collect();
    let span = f.iter().cloned().fold(0.0, f64::max) / f.iter().cloned().fold(f64::MAX, f64::min);
    assert!(span >= 3.0, "{span}");
    let input = coilcal::jobs::lockin::Input {
        recording: &mux.recording,
    };
    let out = coilcal::jobs::lockin::run(&input, &Default::default()).unwrap();
    let mut worst = 0.0f64;
    let mut z2 = 0.0;
    for r in &out.frequency_response {
        let truth = mux.sensors[r.channel].cutoff;
        worst = worst.max((r.cutoff / truth - 1.0).abs());
        z2 += ((r.cutoff - truth) / r.cutoff_sd).powi(2);
    }
    let z = (z2 / out.frequency_response.len() as f64).sqrt();
    eprintln!("worst cut-off error {:.2} %, RMS {z:.2} sd", 100.0 * worst);
    assert!(worst < 0.05, "worst cut-off error {worst}");
    assert!((0.6..1.5).contains(&z), "cut-off error / sd {z}");
}

#[test]
fn instant_sensors_keep_every_response_through_the_job() {
    let lab = PaperLab::new(&PaperConfig::default()).unwrap();
    for (name, s) in lab.opm_recordings(None).unwrap() {
        let input = coilcal::jobs::lockin::Input {
            recording: &s.recording,
        };
        let out = coilcal::jobs::lockin::run(&input, &Default::default()).unwrap();
        assert_eq!(out.result.responses, out.result.in_phase, "{name}");
        assert!(out.frequency_response.iter().all(|r| !r.corrected));
        assert!(out.warnings.is_empty(), "{name}: {:?}", out.warnings);
    }
}

#[test]
fn a_channel_that_reads_one_coil_at_another_phase_is_flagged_and_the_rest_are_not() {
    // Every coil at the paper's 20 Hz on lagging sensors: one phase per channel.
    let lab = lagging_lab(2026);
    let (_, mut s) = lab.opm_recordings(None).unwrap().remove(0);
    let input = coilcal::jobs::lockin::Input {
        recording: &s.recording,
    };
    let clean = coilcal::jobs::lockin::run(&input, &Default::default()).unwrap();
    assert!(clean.inconsistent_phase.is_empty());
    assert!(
        clean
            .warnings
            .iter()
            .all(|w| matches!(w, coilcal::jobs::lockin::Warning::OneFrequency { .. })),
        "{:?}",
        clean.warnings
    );
    // Channel 5 reads coil 2 with a term in quadrature, 30 % of its response (a cross-axis term
    // through another response).
    let (c, e) = (5, 2);
    let d = s.recording.excitations[e].clone();
    let fs = s.recording.sampling_frequency;
    let size = 0.3 * s.responses[c][e] * d.amplitude;
    for k in (d.start * fs).ceil() as usize..(d.stop * fs).floor() as usize {
        let t = k as f64 / fs;
        s.recording.data[(c, k)] +=
            size * (std::f64::consts::TAU * d.frequency * t + d.phase).cos();
    }
    let input = coilcal::jobs::lockin::Input {
        recording: &s.recording,
    };
    let out = coilcal::jobs::lockin::run(&input, &Default::default()).unwrap();
    assert_eq!(out.inconsistent_phase, vec![(c, d.frequency)]);
    assert!(out.result.responses.values[c].iter().all(Option::is_none));
    let said = out
        .warnings
        .iter()
        .map(|w| w.to_string())
        .collect::<Vec<_>>()
        .join("\n");
    assert!(said.contains(&s.recording.channels[c]), "{said}");
    assert!(said.contains("n/a"), "{said}");
    // The other channels keep their responses.
    for (k, row) in out.result.responses.values.iter().enumerate() {
        if k != c {
            assert!(row.iter().all(Option::is_some), "channel {k}");
        }
    }
}

/// Per channel: relative gain error, sd_gain (relative), position error (m), angle error (rad).
type CalErrors = (f64, f64, f64, f64);

/// Calibrates `lab`'s OPMs from the job's responses of [`many_frequencies`].
fn calibrate_many_frequencies(lab: &PaperLab) -> Vec<CalErrors> {
    use coilcal::jobs::{calibrate, fit_model, CoilModel};
    let input = fit_model::Input {
        mapping: &lab.mapping,
        source: std::path::Path::new("mapping.tsv"),
    };
    let fitted = fit_model::run(&input, &fit_model::Options::default()).unwrap();
    let model = CoilModel::from_vsh(fitted.model, fitted.file);
    let (out, s) = many_frequencies(lab, &Default::default());
    let input = calibrate::Input {
        model: &model,
        responses: &out.result.responses,
        excitations: None,
        channels: Some(&lab.opm_cad),
    };
    let cal = calibrate::run(&input, &calibrate::Options::default()).unwrap();
    assert_eq!(cal.ok(), lab.opm.len(), "{:?}", cal.warnings);
    cal.results
        .iter()
        .map(|r| {
            let t = lab.opm.iter().find(|t| t.name == r.channel).unwrap();
            let c = s
                .recording
                .channels
                .iter()
                .position(|n| n == &r.channel)
                .unwrap();
            assert!(s.sensors[c].is_instant() == lab.config.opm.bandwidth.eq(&0.0));
            let gain = r.gain_vector.norm();
            let axis = r.gain_vector / gain;
            (
                gain / t.gain - 1.0,
                r.sd_gain,
                (r.position - t.position).norm(),
                axis.dot(&t.axis).clamp(-1.0, 1.0).acos(),
            )
        })
        .collect()
}

#[test]
fn lagging_sensors_calibrate_as_well_as_instant_ones() {
    let rms = |v: &[CalErrors], f: &dyn Fn(&CalErrors) -> f64| {
        (v.iter().map(|x| f(x).powi(2)).sum::<f64>() / v.len() as f64).sqrt()
    };
    for seed in [2022, 2027] {
        let lagging = calibrate_many_frequencies(&lagging_lab(seed));
        let instant = calibrate_many_frequencies(
            &PaperLab::new(&PaperConfig {
                seed,
                ..Default::default()
            })
            .unwrap(),
        );
        let (gain, sd_gain) = (rms(&lagging, &|x| x.0), rms(&lagging, &|x| x.1));
        // The gains' difference from the instant sensors' (the model's own error is common to both).
        let diff: Vec<f64> = lagging
            .iter()
            .zip(&instant)
            .map(|(a, b)| (1.0 + a.0) / (1.0 + b.0) - 1.0)
            .collect();
        let diff = (diff.iter().map(|d| d * d).sum::<f64>() / diff.len() as f64).sqrt();
        let (pos, pos0) = (rms(&lagging, &|x| x.2), rms(&instant, &|x| x.2));
        let (ang, ang0) = (rms(&lagging, &|x| x.3), rms(&instant, &|x| x.3));
        eprintln!(
            "seed {seed}: gain RMS {:.3} % (sd {:.3} %; instant {:.3} %; lagging against instant \
             {:.3} %), position {:.3} mm (instant {:.3}), angle {:.3}° (instant {:.3})",
            100.0 * gain,
            100.0 * sd_gain,
            100.0 * rms(&instant, &|x| x.0),
            100.0 * diff,
            1e3 * pos,
            1e3 * pos0,
            ang.to_degrees(),
            ang0.to_degrees()
        );
        assert!(
            diff < 0.002f64.max(1.2 * sd_gain),
            "gain RMS {diff} from the instant"
        );
        assert!(gain < 1.1 * rms(&instant, &|x| x.0), "gain RMS {gain}");
        assert!(pos < 1.1 * pos0, "{pos} against {pos0}");
        assert!(ang < 1.1 * ang0, "{ang} against {ang0}");
    }
}

/// Tracks the moving array of a lab like `lagging_lab(seed)` (cut-offs from `bandwidth`, 0 for
/// instant sensors) for 6 s from its true start, each channel's response given by `responses`:
/// the RMS position error against the true trajectory over the ok rows, and the share of rows ok;
/// `None` when no row is ok.
fn track_error(
    seed: u64,
    bandwidth: f64,
    responses: &dyn Fn(&PaperLab) -> Vec<(String, coilcal::types::FirstOrderResponse)>,
) -> Option<(f64, f64)> {
    use coilcal::jobs::track;
    let mut c = PaperConfig {
        seed,
        ..Default::default()
    };
    c.opm.bandwidth = bandwidth;
    c.opm.bandwidth_spread = 60.0 / 140.0;
    c.recording.multiplex_spacing = 2.0;
    c.recording.motion_duration = 6.0;
    let lab = PaperLab::new(&c).unwrap();
    let (model, _) = coilcal::model::fit(
        &lab.mapping,
        &coilcal::model::FitParams {
            lmax: 5,
            origin: None,
        },
    )
    .unwrap();
    let (s, trajectory) = lab.motion_recording().unwrap();
    let calibration: Vec<coilcal::types::CalibrationRow> = lab
        .opm
        .iter()
        .map(|t| coilcal::types::CalibrationRow {
            channel: t.name.clone(),
            sensor: t.sensor.clone(),
            position: t.position,
            axis: t.axis,
            gain: t.gain,
            sd_pos: 1e-4,
            sd_angle: 1e-3,
            sd_gain: 1e-3,
            rel_residual: 1e-3,
            status: "ok".into(),
        })
        .collect();
    let options = track::Options {
        sensor_responses: responses(&lab),
        step: 0.25,
        ..Default::default()
    };
    let (mut e2, mut ok, mut all) = (0.0, 0usize, 0usize);
    let outcome = track::run(
        &model,
        &calibration,
        &s.recording,
        &options,
        |step, tracker, _| {
            let pose = trajectory.pose(step.time);
            for (c, start) in step.channels.iter().zip(tracker.channels()) {
                all += 1;
                if c.status != coilcal::calibrate::Status::Ok {
                    continue;
                }
                ok += 1;
                let truth = pose.rotation * start.position + pose.translation;
                e2 += (c.position - truth).norm_squared();
            }
        },
    );
    match outcome {
        Err(coilcal::Error::Refused(coilcal::Refused::NothingTracked { .. })) => None,
        other => {
            other.unwrap();
            Some(((e2 / ok as f64).sqrt(), ok as f64 / all as f64))
        }
    }
}

#[test]
fn tracking_lagging_sensors_through_their_responses_is_as_good_as_instant_ones() {
    let none = |_: &PaperLab| Vec::new();
    let truth = |lab: &PaperLab| {
        lab.opm
            .iter()
            .zip(&lab.opm_response)
            .map(|(t, r)| {
                let h = coilcal::types::FirstOrderResponse {
                    cutoff: r.cutoff,
                    latency: r.latency,
                };
                (t.name.clone(), h)
            })
            .collect()
    };
    // What a lab has: the cut-offs the lock-in fitted to a multiplexed calibration recording.
    let fitted = |lab: &PaperLab| {
        let mux = lab.multiplexed_recording().unwrap();
        let input = coilcal::jobs::lockin::Input {
            recording: &mux.recording,
        };
        coilcal::jobs::lockin::run(&input, &Default::default())
            .unwrap()
            .sensor_responses()
    };
    for seed in [2022, 21] {
        let (instant, ok0) = track_error(seed, 0.0, &none).unwrap();
        let raw = track_error(seed, 140.0, &none);
        let (known, ok1) = track_error(seed, 140.0, &truth).unwrap();
        let (lab, ok2) = track_error(seed, 140.0, &fitted).unwrap();
        eprintln!(
            "seed {seed}: RMS error instant {:.3} mm (ok {:.1} %), lagging read in phase {}, \
             through the true responses {:.3} mm ({:.1} %), through the fitted ones {:.3} mm \
             ({:.1} %)",
            1e3 * instant,
            100.0 * ok0,
            raw.map_or("refused: no row ok".to_string(), |(e, ok)| format!(
                "{:.3} mm ({:.1} % ok)",
                1e3 * e,
                100.0 * ok
            )),
            1e3 * known,
            100.0 * ok1,
            1e3 * lab,
            100.0 * ok2
        );
        // Read in phase, the lagging sensors' responses are |H| cos ψ off theirs: not ok.
        assert!(raw.is_none_or(|(_, ok)| ok < 0.5 * ok0), "{raw:?}");
        assert!(known < 1.2 * instant, "{known} against {instant}");
        assert!(lab < 1.2 * instant, "{lab} against {instant}");
        assert!(ok2 > 0.9 * ok0, "{ok2} against {ok0}");
    }
}
