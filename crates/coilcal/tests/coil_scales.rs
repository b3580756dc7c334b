//! The coil currents' session scales estimated jointly over the array (`calibrate::scales`): known
//! scales recovered from a simulated lab, positions better than without them, scales 1 on exact
//! data, the gauge of a session without designed excitations, and the unidentifiable cases refused.

use coilcal::calibrate::scales::{calibrate_with_scales, DesignedScales, ScaleParams};
use coilcal::calibrate::{calibrate, CalibrateParams, Channel, ChannelResult, Excitation, Status};
use coilcal::model::Model;
use coilcal::Error;
use coilcal_sim::lab::{
    model_channels, protocol_excitations, random_channels, rng, synthetic_model, TrueChannel,
};
use rand::Rng;

/// A lab whose coil fields are exactly the model's: `sensors` two-channel sensors in a ball of 8 cm,
/// their responses to every coil (and, with `designed`, the 8 designed l ≤ 2 fields) with field
/// noise `noise` (T). The first half of the sensors record in session `a`, the rest in `b`; each
/// coil's single-coil responses in session s are multiplied by `scales[s][coil]`.
fn lab(
    sensors: usize,
    noise: f64,
    designed: bool,
    scales: &[Vec<f64>; 2],
) -> (
    Model,
    Vec<Excitation>,
    Vec<TrueChannel>,
    Vec<Channel>,
    Vec<String>,
) {
    let model = synthetic_model(12, 3, 31).unwrap();
    let exc = if designed {
        protocol_excitations(&model, 1e-6).unwrap()
    } else {
        Excitation::single_coils(&model)
    };
    let truth = random_channels(2 * sensors, 2, &model.origin, 0.08, 2.7e9, 32);
    let mut chans = model_channels(&model, &exc, &truth, noise, 33);
    let sessions: Vec<String> = (0..chans.len())
        .map(|i| if i < sensors { "a" } else { "b" }.to_string())
        .collect();
    for (c, s) in chans.iter_mut().zip(&sessions) {
        let s = usize::from(s == "b");
        for r in c.responses.iter_mut() {
            if let Some(coil) = exc[r.excitation].single_coil() {
                r.value *= scales[s][coil];
            }
        }
    }
    (model, exc, truth, chans, sessions)
}

/// Per coil 1 + N(0, sd), seeded.
fn random_scales(sd: f64, seed: u64) -> Vec<f64> {
    let mut r = rng(seed);
    (0..12)
        .map(|_| 1.0 + sd * r.sample::<f64, _>(rand_distr::StandardNormal))
        .collect()
}

/// RMS position error (m) of the `ok` channels, and how many are `ok`.
fn position_rms(res: &[ChannelResult], truth: &[TrueChannel]) -> (f64, usize) {
    let d: Vec<f64> = res
        .iter()
        .zip(truth)
        .filter(|(r, _)| r.status == Status::Ok)
        .map(|(r, t)| (r.position - t.position).norm_squared())
        .collect();
    ((d.iter().sum::<f64>() / d.len() as f64).sqrt(), d.len())
}

/// The true scales of `scales` by (session, coil name).
fn truth_of(scales: &[Vec<f64>; 2], session: &str, coil: &str) -> f64 {
    let s = usize::from(session == "b");
    let c: usize = coil.trim_start_matches("coil").parse::<usize>().unwrap() - 1;
    scales[s][c]
}

/// The geometric mean of session `session`'s true scales.
fn geometric_mean(scales: &[Vec<f64>; 2], session: &str) -> f64 {
    let s = &scales[usize::from(session == "b")];
    (s.iter().map(|x| x.ln()).sum::<f64>() / s.len() as f64).exp()
}

#[test]
fn recovers_two_per_cent_coil_scales_and_improves_positions() {
    let truth_scales = [random_scales(0.02, 41), random_scales(0.02, 42)];
    let (model, exc, truth, chans, sessions) = lab(30, 2e-12, true, &truth_scales);
    let plain = calibrate(&model, &exc, &chans, &CalibrateParams::default());
    let driven: usize = exc
        .iter()
        .filter(|e| !e.is_single_coil())
        .map(|e| e.currents.iter().filter(|i| **i != 0.0).count())
        .sum();
    for (mode, count) in [
        (DesignedScales::Held, 24),
        (DesignedScales::PerCoil, 48),
        (DesignedScales::PerExcitation, 24 + 2 * driven),
    ] {
        let hold = mode == DesignedScales::Held;
        let params = ScaleParams {
            prior: None,
            designed: mode,
            ..Default::default()
        };
        let est = calibrate_with_scales(&model, &exc, &chans, &sessions, &params).unwrap();
        assert!(est.report.converged);
        // Held designed excitations fix each session's common factor; otherwise each coil's current
        // in them gets a scale per session and the gauge is the geometric mean of the single-coil
        // scales.
        assert_eq!(est.scales.len(), count, "{mode:?}");
        assert!(est.report.sessions.iter().all(|s| s.gauge_fixed != hold));
        let (mut z2, mut zmax) = (0.0, 0.0f64);
        for s in &est.scales {
            let g = if hold {
                1.0
            } else {
                geometric_mean(&truth_scales, &s.session)
            };
            let t = if s.designed {
                1.0 / g
            } else {
                truth_of(&truth_scales, &s.session, &s.coil) / g
            };
            let z = (s.scale - t) / s.sd;
            assert!(
                z.abs() < 4.5,
                "{mode:?}: {} {}: {} vs {t} (sd {})",
                s.session,
                s.coil,
                s.scale,
                s.sd
            );
            // A small current in one designed excitation is determined only loosely.
            if !(s.designed && mode == DesignedScales::PerExcitation) {
                assert!(s.sd < 0.002, "sd {} of {}", s.sd, s.coil);
            }
            z2 += z * z;
            zmax = zmax.max(z.abs());
        }
        // The uncertainties are honest: RMS z about 1.
        let rms_z = (z2 / est.scales.len() as f64).sqrt();
        let (before, n0) = position_rms(&plain, &truth);
        let (after, n1) = position_rms(&est.results, &truth);
        eprintln!(
            "{mode:?}: RMS z of the scales {rms_z:.2} (largest {zmax:.2}); positions {before:e} m -> {after:e} m ({n0} -> {n1} ok)"
        );
        assert!((0.4..2.0).contains(&rms_z), "RMS z {rms_z}");
        assert!(n1 >= n0, "{n1} ok against {n0}");
        assert!(
            after < 0.2 * before,
            "RMS {after:e} m with scales, {before:e} m without"
        );
        // The joint covariance includes the scales' share: positions within their sd.
        let z2: f64 = est
            .results
            .iter()
            .zip(&truth)
            .map(|(r, t)| (r.position - t.position).norm_squared() / (3.0 * r.sd_pos * r.sd_pos))
            .sum::<f64>()
            / truth.len() as f64;
        assert!(z2.sqrt() < 2.5, "RMS position z {}", z2.sqrt());
    }
}

/// A single coil's drive realised 8 % off (a DAC's step against a small drive): with a prior sized
/// for drift (1 %) and nothing else its scale is held back (here by 0.05 %, tens of its sd: the
/// data are precise) and the positions bend (30x the error they have otherwise); told the drive's
/// realisation error (`current_sd` of the single-coil excitation, relative), the scale is free to
/// take it and is found within its sd.
#[test]
fn a_single_coil_drive_known_to_be_coarse_gets_a_free_scale() {
    let mut truth_scales = [random_scales(0.005, 43), random_scales(0.005, 44)];
    truth_scales[1][4] *= 1.08;
    let (model, exc, truth, chans, sessions) = lab(30, 2e-12, false, &truth_scales);
    let coarse = exc.iter().position(|e| e.single_coil() == Some(4)).unwrap();
    let told = |sd: f64| -> Vec<f64> {
        (0..exc.len())
            .map(|e| if e == coarse { sd } else { 0.001 })
            .collect()
    };
    let mut runs = Vec::new();
    for (what, current_sd) in [("not told", Vec::new()), ("told", told(0.08))] {
        let params = ScaleParams {
            current_sd,
            ..Default::default()
        };
        let est = calibrate_with_scales(&model, &exc, &chans, &sessions, &params).unwrap();
        let s = est
            .scales
            .iter()
            .find(|s| s.session == "b" && s.coil == model.coils[4])
            .unwrap();
        let t = truth_of(&truth_scales, "b", &s.coil) / geometric_mean(&truth_scales, "b");
        let (rms, ok) = position_rms(&est.results, &truth);
        eprintln!(
            "{what}: {} in session b {:.4} ± {:.4} (truth {t:.4}); positions {rms:e} m, {ok} ok",
            s.coil, s.scale, s.sd
        );
        runs.push(((s.scale - t) / s.sd, rms));
    }
    let (z_held, rms_held) = runs[0];
    let (z_free, rms_free) = runs[1];
    // Held back: many sd from the truth; free: within its sd, and the positions 3x better (30x).
    assert!(z_held.abs() > 5.0, "z {z_held}");
    assert!(z_free.abs() < 3.0, "z {z_free}");
    assert!(
        rms_free < rms_held / 3.0,
        "{rms_free:e} m against {rms_held:e} m"
    );
}

/// The structured prior (`calibrate::scales` module doc, "The prior"): told that the designed
/// currents are realised exactly (`current_sd` 0), the per-excitation scales of a coil in a session
/// coincide (to the 1 ppm floor) and equal the per-coil estimate under the same prior; not told,
/// each has its own 1 % prior and they spread.
#[test]
fn exact_current_realisation_makes_per_excitation_scales_per_coil() {
    let truth_scales = [random_scales(0.02, 43), random_scales(0.02, 44)];
    // Noise well above the prior's 1 ppm floor for the scales (sd ~1e-4).
    let (model, exc, _, chans, sessions) = lab(30, 1e-10, true, &truth_scales);
    let run = |designed: DesignedScales, current_sd: Vec<f64>| {
        // A loose prior, so that its weight (σ̂² / σ_p², σ̂ residual-scaled here) hardly matters:
        // σ̂ counts the tied per-excitation scales among the parameters (11 % larger).
        let params = ScaleParams {
            prior: Some(0.1),
            designed,
            current_sd,
            ..Default::default()
        };
        calibrate_with_scales(&model, &exc, &chans, &sessions, &params).unwrap()
    };
    let exact = vec![0.0; exc.len()];
    let per_exc = run(DesignedScales::PerExcitation, exact.clone());
    let per_coil = run(DesignedScales::PerCoil, exact);
    let free = run(DesignedScales::PerExcitation, Vec::new());
    // The largest relative spread of a coil's designed scales within a session.
    let spread = |est: &coilcal::calibrate::scales::ScaleCalibration| {
        let mut worst = 0.0f64;
        for s in est.scales.iter().filter(|s| s.designed) {
            for t in est
                .scales
                .iter()
                .filter(|t| t.designed && t.session == s.session && t.coil == s.coil)
            {
                worst = worst.max((s.scale / t.scale).ln().abs());
            }
        }
        worst
    };
    let (tied, loose) = (spread(&per_exc), spread(&free));
    eprintln!("spread of a coil's designed scales: exact DAC {tied:e}, not known {loose:e}");
    assert!(tied < 2e-5, "{tied}");
    assert!(loose > 100.0 * tied, "{loose} vs {tied}");
    for s in per_exc.scales.iter() {
        let t = per_coil
            .scales
            .iter()
            .find(|t| {
                t.session == s.session
                    && t.coil == s.coil
                    && t.designed == s.designed
                    && (s.designed || t.excitation == s.excitation)
            })
            .unwrap();
        assert!(
            (s.scale - t.scale).abs() < 0.1 * t.sd,
            "{} {} {}: {} per excitation, {} ± {} per coil",
            s.session,
            s.coil,
            s.excitation,
            s.scale,
            t.scale,
            t.sd
        );
    }
}

#[test]
fn exact_data_give_scales_one_within_their_sd() {
    let ones = [vec![1.0; 12], vec![1.0; 12]];
    let (model, exc, truth, chans, sessions) = lab(20, 2e-12, true, &ones);
    let est =
        calibrate_with_scales(&model, &exc, &chans, &sessions, &ScaleParams::default()).unwrap();
    for s in &est.scales {
        assert!(
            (s.scale - 1.0).abs() < 4.0 * s.sd,
            "{} {}: {} (sd {})",
            s.session,
            s.coil,
            s.scale,
            s.sd
        );
    }
    // And no worse positions than the plain calibration.
    let plain = calibrate(&model, &exc, &chans, &CalibrateParams::default());
    let (before, _) = position_rms(&plain, &truth);
    let (after, n) = position_rms(&est.results, &truth);
    assert_eq!(n, truth.len());
    assert!(after < 1.5 * before, "{after:e} vs {before:e}");
}

#[test]
fn without_designed_excitations_each_session_geometric_mean_is_one() {
    let truth_scales = [random_scales(0.02, 51), random_scales(0.02, 52)];
    let (model, exc, _, chans, sessions) = lab(30, 2e-12, false, &truth_scales);
    let params = ScaleParams {
        prior: None,
        ..Default::default()
    };
    let est = calibrate_with_scales(&model, &exc, &chans, &sessions, &params).unwrap();
    assert!(est.report.sessions.iter().all(|s| s.gauge_fixed));
    for session in ["a", "b"] {
        let of: Vec<_> = est
            .scales
            .iter()
            .filter(|s| s.session == session && !s.designed)
            .collect();
        let log_mean: f64 = of.iter().map(|s| s.scale.ln()).sum::<f64>() / of.len() as f64;
        assert!(log_mean.abs() < 1e-12, "{session}: {log_mean:e}");
        let t: Vec<f64> = of
            .iter()
            .map(|s| truth_of(&truth_scales, session, &s.coil))
            .collect();
        let t_mean: f64 = t.iter().map(|x| x.ln()).sum::<f64>() / t.len() as f64;
        for (s, t) in of.iter().zip(&t) {
            let want = t / t_mean.exp();
            assert!(
                (s.scale - want).abs() < 4.5 * s.sd,
                "{session} {}: {} vs {want} (sd {})",
                s.coil,
                s.scale,
                s.sd
            );
        }
    }
}

#[test]
fn a_session_with_one_sensor_is_refused() {
    let ones = [vec![1.0; 12], vec![1.0; 12]];
    let (model, exc, _, chans, mut sessions) = lab(10, 2e-12, true, &ones);
    for s in sessions.iter_mut().skip(2) {
        *s = "a".into();
    }
    // Sensor 1 (channels 0, 1) alone in session `b`.
    sessions[0] = "b".into();
    sessions[1] = "b".into();
    match calibrate_with_scales(&model, &exc, &chans, &sessions, &ScaleParams::default()) {
        Err(Error::NotEnoughData(m)) => {
            assert!(m.contains("session `b` has 1 sensor(s)"), "{m}")
        }
        other => panic!(
            "expected a refusal, got {:?}",
            other.map(|c| c.scales.len())
        ),
    }
    // A prior that is no size.
    let bad = ScaleParams {
        prior: Some(-0.01),
        ..Default::default()
    };
    assert!(matches!(
        calibrate_with_scales(&model, &exc, &chans, &sessions, &bad),
        Err(Error::InvalidOption(_))
    ));
}

/// Issue 11's acceptance on the fluxgate validation of the paper lab (seed 2022, 1 mm / 1° of
/// placement error): the coil scales take the session drift out, so that with placement (and
/// fluxgate) refinement the rigidly aligned RMS position error is at most half the plain one; the
/// scales alone already lower it, and the OPMs' errors fall too. Every fluxgate channel is `ok`.
#[test]
fn paper_lab_fluxgate_errors_halve_with_scales_and_refinement() {
    use coilcal::model::refine::{self, RefineParams, SensorPrior};
    use coilcal::model::{self as coil_model, FitParams};
    use coilcal_sim::acceptance::{lab_errors_with, lab_errors_with_scales};
    use coilcal_sim::paper::{PaperConfig, PaperLab};
    let mut c = PaperConfig::default();
    c.fluxgate.placement_position_error = 1e-3;
    c.fluxgate.placement_angle_error_deg = 1.0;
    let lab = PaperLab::new(&c).unwrap();
    let fit = FitParams {
        lmax: 5,
        origin: None,
    };
    let (plain, _) = coil_model::fit(&lab.mapping, &fit).unwrap();
    let rp = RefineParams {
        folds: 0,
        sensor: Some(SensorPrior::default()),
        ..Default::default()
    };
    let (refined, _, _, _) = refine::refine(&lab.mapping, &rp).unwrap();
    // Every response's fit, for the scales' effect on one fixed fit (under the default
    // `FinalFit::Auto` the plain fit is already 0.25 mm instead of 0.36 on this lab: the designed
    // sessions' drift that the scales take out is what it leaves out).
    let all = CalibrateParams {
        final_fit: coilcal::calibrate::FinalFit::AllResponses,
        ..Default::default()
    };
    let params = ScaleParams {
        calibrate: all.clone(),
        ..Default::default()
    };
    let plain_errors = lab_errors_with(&lab, &plain, &all).unwrap();
    let base = plain_errors.fluxgate.aligned;
    // The lab knows its DAC (`PaperLab::dac_current_sd`).
    let (scaled, fs, _) = lab_errors_with_scales(&lab, &plain, &params, true).unwrap();
    let (both, _, _) = lab_errors_with_scales(&lab, &refined, &params, true).unwrap();
    eprintln!(
        "fluxgate RMS {base:e} m; scales {:.2}x; refined + scales {:.2}x",
        scaled.fluxgate.aligned / base,
        both.fluxgate.aligned / base
    );
    eprintln!(
        "OPM RMS {:e} m; refined + scales {:.2}x",
        plain_errors.opm.aligned,
        both.opm.aligned / plain_errors.opm.aligned
    );
    assert!(scaled.fluxgate.aligned < 0.8 * base);
    // The OPMs gain too (0.45x over 5 seeds, 0.56x on this one).
    assert!(both.opm.aligned < 0.7 * plain_errors.opm.aligned);
    assert!(both.fluxgate.aligned < 0.5 * base);
    assert!(both.fluxgate.not_ok.is_empty() && both.fluxgate.channels == 18);
    // One session of single coils (17 working coils), and the coils' currents in the designed ones.
    assert_eq!(fs.iter().filter(|s| !s.designed).count(), 17);
    assert!(fs.iter().all(|s| s.session == "session1"));
}

/// Issue 11's "no worse when the placements are exact", on the clean lab (no drift, an exact DAC and
/// fluxgate: the coil models' truncation and the noise are its only errors), seeds 2022-2024. Told
/// that its DAC is exact, the estimate holds each designed current's scale at its coil's (module
/// doc, "The prior"), and refined + scales keeps the fluxgate's RMS error over the seeds within 1.05x
/// of the plain one (1.00x); with free per-excitation scales (the DAC not known) they absorb the
/// designed fields' model error: 1.18x on these seeds, 1.13x over 5. The single-coil scales (truly 1)
/// lie within their sd, the models' error included (RMS z 0.77 over 5 seeds; 1.42 without it).
#[test]
#[ignore = "acceptance run (minutes in a debug build): scripts/test-slow.sh, which CI runs"]
fn clean_lab_exact_placements_no_worse_with_scales() {
    use coilcal::model::refine::{self, RefineParams};
    use coilcal::model::{self as coil_model, FitParams};
    use coilcal_sim::acceptance::{self, lab_errors, lab_errors_with_scales};
    use coilcal_sim::paper::{PaperConfig, PaperLab};
    let params = ScaleParams::default();
    let (mut plain_ss, mut both_ss, mut zz, mut nz) = (0.0, 0.0, 0.0, 0usize);
    for seed in 2022..2025 {
        let mut c = PaperConfig {
            seed,
            ..Default::default()
        };
        c.fluxgate.placement_position_error = 0.0;
        c.fluxgate.placement_angle_error_deg = 0.0;
        acceptance::clean(&mut c);
        let lab = PaperLab::new(&c).unwrap();
        let fit = FitParams {
            lmax: 5,
            origin: None,
        };
        let (plain, _) = coil_model::fit(&lab.mapping, &fit).unwrap();
        let rp = RefineParams {
            folds: 0,
            ..Default::default()
        };
        let (refined, _, _, _) = refine::refine(&lab.mapping, &rp).unwrap();
        let base = lab_errors(&lab, &plain).unwrap().fluxgate.aligned;
        let (both, fs, _) = lab_errors_with_scales(&lab, &refined, &params, true).unwrap();
        eprintln!(
            "seed {seed}: fluxgate RMS {base:e} m, refined + scales {:.3}x",
            both.fluxgate.aligned / base
        );
        plain_ss += base * base;
        both_ss += both.fluxgate.aligned.powi(2);
        for s in fs.iter().filter(|s| !s.designed) {
            zz += ((s.scale - 1.0) / s.sd).powi(2);
            nz += 1;
        }
    }
    let ratio = (both_ss / plain_ss).sqrt();
    let rms_z = (zz / nz as f64).sqrt();
    eprintln!("refined + scales over the seeds {ratio:.3}x; single-coil scales RMS z {rms_z:.2} over {nz}");
    assert!(ratio < 1.05, "{ratio}");
    assert!((0.4..1.3).contains(&rms_z), "RMS z {rms_z}");
}
