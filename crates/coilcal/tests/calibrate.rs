//! Calibration against simulated truth: exact VSH models (parameters recovered to round-off), noise
//! (errors shrink with it), Biot–Savart coils (the full fit beats the first-order estimate), joint
//! sensors, identifiability. (The fit's Jacobian is checked against finite differences in the unit
//! tests of `calibrate::fit`.)

use coilcal::calibrate::{self, CalibrateParams, Channel, Excitation, Response, Stage};
use coilcal::model::{self, FitParams, Model};
use coilcal::Vec3;
use coilcal_sim::lab::{self, CoilSet, TrueChannel};
use rand::Rng;

/// The shared synthetic model: 17 coils, lmax 5.
fn synthetic_model(seed: u64) -> Model {
    lab::synthetic_model(17, 5, seed).expect("valid synthetic model")
}

/// Excitations: every coil, plus the 8 designed l ≤ 2 fields at 12.5 nT.
fn excitations(model: &Model) -> Vec<Excitation> {
    lab::protocol_excitations(model, 12.5e-9).expect("designable excitations")
}

fn channels_from(
    model: &Model,
    exc: &[Excitation],
    truth: &[TrueChannel],
    noise_rel: f64,
    seed: u64,
) -> Vec<Channel> {
    // Noise relative to the largest field of a designed excitation (12.5 nT) times the gain.
    lab::model_channels(model, exc, truth, noise_rel * 12.5e-9, seed)
}

/// (position error m, angle error rad, relative gain error) per channel.
fn errors(results: &[calibrate::ChannelResult], truth: &[TrueChannel]) -> Vec<(f64, f64, f64)> {
    results
        .iter()
        .zip(truth)
        .map(|(r, t)| {
            assert_eq!(
                r.status,
                calibrate::Status::Ok,
                "{}: {:?}",
                r.channel,
                r.message
            );
            let angle = r.axis().dot(&t.axis).clamp(-1.0, 1.0).acos();
            (
                (r.position - t.position).norm(),
                angle,
                (r.gain() - t.gain).abs() / t.gain,
            )
        })
        .collect()
}

#[test]
fn exact_models_without_noise_recover_parameters_to_round_off() {
    let model = synthetic_model(1);
    let exc = excitations(&model);
    let truth = lab::random_channels(40, 1, &model.origin, 0.07, 1e5, 2);
    let channels = channels_from(&model, &exc, &truth, 0.0, 3);
    let results = calibrate::calibrate(&model, &exc, &channels, &CalibrateParams::default());
    for (pos, angle, gain) in errors(&results, &truth) {
        assert!(pos < 1e-7, "position error {pos} m"); // 1e-4 mm
        assert!(
            angle.to_degrees() < 1e-4,
            "angle error {}°",
            angle.to_degrees()
        );
        assert!(gain < 1e-7, "gain error {gain}");
    }
}

/// `FinalFit::SingleCoils` keeps the designed excitations' own errors out of the final estimate:
/// with every designed response 2 % off (a designed session's current error) it still recovers the
/// exact parameters, where the fit over every response does not; a channel with too few single-coil
/// responses (here: none) falls back to every response.
#[test]
fn the_single_coil_final_fit_ignores_designed_errors_and_falls_back_without_single_coils() {
    let model = synthetic_model(1);
    let exc = excitations(&model);
    let truth = lab::random_channels(12, 1, &model.origin, 0.07, 1e5, 2);
    let mut channels = channels_from(&model, &exc, &truth, 0.0, 3);
    let last = channels.len() - 1;
    for c in &mut channels[..last] {
        for r in &mut c.responses {
            if !exc[r.excitation].is_single_coil() {
                r.value *= 1.02;
            }
        }
    }
    // The last channel has its (exact) designed-excitation responses only.
    channels[last]
        .responses
        .retain(|r| !exc[r.excitation].is_single_coil());
    let single = CalibrateParams {
        final_fit: calibrate::FinalFit::SingleCoils,
        ..Default::default()
    };
    let results = calibrate::calibrate(&model, &exc, &channels, &single);
    for (pos, angle, gain) in errors(&results, &truth) {
        assert!(pos < 1e-7, "position error {pos} m");
        assert!(
            angle.to_degrees() < 1e-4,
            "angle error {}°",
            angle.to_degrees()
        );
        assert!(gain < 1e-7, "gain error {gain}");
    }
    let all = CalibrateParams {
        final_fit: calibrate::FinalFit::AllResponses,
        ..Default::default()
    };
    let results = calibrate::calibrate(&model, &exc, &channels[..last], &all);
    let worst = results
        .iter()
        .zip(&truth)
        .map(|(r, t)| (r.position - t.position).norm())
        .fold(0.0, f64::max);
    assert!(
        worst > 1e-5,
        "every response: worst position error {worst} m"
    );
}

fn rms(v: impl Iterator<Item = f64>) -> f64 {
    let v: Vec<f64> = v.collect();
    (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt()
}

#[test]
fn errors_shrink_with_the_noise() {
    let model = synthetic_model(4);
    let exc = excitations(&model);
    let truth = lab::random_channels(60, 1, &model.origin, 0.07, 1e5, 5);
    let mut previous = None;
    for noise in [1e-2, 1e-3, 1e-4] {
        let channels = channels_from(&model, &exc, &truth, noise, 6);
        let results = calibrate::calibrate(&model, &exc, &channels, &CalibrateParams::default());
        let e = errors(&results, &truth);
        let now = (
            rms(e.iter().map(|x| x.0)),
            rms(e.iter().map(|x| x.1)),
            rms(e.iter().map(|x| x.2)),
        );
        // The reported uncertainty is of the size of the actual errors.
        let sd_pos = rms(results.iter().map(|r| r.sd_pos));
        assert!(
            now.0 < 3.0 * sd_pos && now.0 > sd_pos / 3.0,
            "rms {} vs sd {}",
            now.0,
            sd_pos
        );
        if let Some(p) = previous {
            let (a, b, c): (f64, f64, f64) = p;
            assert!(
                now.0 < a / 5.0 && now.1 < b / 5.0 && now.2 < c / 5.0,
                "{now:?} vs {p:?}"
            );
        }
        previous = Some(now);
    }
}

#[test]
fn joint_fit_shares_position_and_beats_separate_fits() {
    let model = synthetic_model(7);
    let exc = excitations(&model);
    let truth = lab::random_channels(30, 2, &model.origin, 0.07, 1e5, 8);
    let channels = channels_from(&model, &exc, &truth, 3e-3, 9);
    let joint = calibrate::calibrate(&model, &exc, &channels, &CalibrateParams::default());
    let separate = calibrate::calibrate(
        &model,
        &exc,
        &channels,
        &CalibrateParams {
            joint: false,
            ..Default::default()
        },
    );
    for pair in joint.chunks(2) {
        assert_eq!(pair[0].position, pair[1].position);
    }
    let ej = rms(errors(&joint, &truth).iter().map(|x| x.0));
    let es = rms(errors(&separate, &truth).iter().map(|x| x.0));
    assert!(ej < es, "joint {ej} separate {es}");
}

#[test]
fn first_order_alone_is_close_and_the_full_fit_improves_it() {
    let model = synthetic_model(10);
    let exc = excitations(&model);
    let truth = lab::random_channels(20, 1, &model.origin, 0.07, 1e5, 11);
    let channels = channels_from(&model, &exc, &truth, 0.0, 12);
    let first = calibrate::calibrate(
        &model,
        &exc,
        &channels,
        &CalibrateParams {
            stage: Stage::FirstOrder,
            ..Default::default()
        },
    );
    let full = calibrate::calibrate(&model, &exc, &channels, &CalibrateParams::default());
    for ((f, g), t) in errors(&first, &truth)
        .iter()
        .zip(errors(&full, &truth))
        .zip(&truth)
    {
        assert!(
            f.0 < 0.04,
            "{}: first-order position error {} m",
            t.name,
            f.0
        );
        assert!(
            g.0 < f.0 && g.2 <= f.2,
            "{}: full {g:?} first {f:?}",
            t.name
        );
    }
    assert!(first.iter().all(|r| matches!(
        r.start,
        calibrate::Start::FirstOrder | calibrate::Start::VirtualFirstOrder
    )));
}

fn biot_savart_setup(
    coils: &CoilSet,
    seed: u64,
) -> (Model, Vec<Excitation>, Vec<TrueChannel>, Vec<Channel>) {
    let centre = Vec3::zeros();
    let mapping = lab::triaxial_mapping(coils, 108, &centre, 0.1, 0.0, seed);
    let (model, report) = model::fit(
        &mapping,
        &FitParams {
            lmax: 5,
            origin: None,
        },
    )
    .unwrap();
    assert!(report.nrmse.iter().all(|e| *e < 0.01), "{:?}", report.nrmse);
    let exc = excitations(&model);
    let truth = lab::random_channels(24, 1, &centre, 0.06, 1e5, seed + 1);
    // Responses from the true Biot–Savart fields, not from the model.
    let channels = truth
        .iter()
        .map(|t| {
            let responses = exc
                .iter()
                .enumerate()
                .map(|(e, x)| {
                    let currents = if e < coils.names.len() {
                        (0..coils.names.len())
                            .map(|j| if j == e { 1.0 } else { 0.0 })
                            .collect()
                    } else {
                        // Recover the designed currents: solve model.coefficients · i = beta.
                        let b = nalgebra::DVector::from_column_slice(&x.beta);
                        model
                            .coefficients
                            .clone()
                            .svd(true, true)
                            .solve(&b, 1e-30)
                            .unwrap()
                            .iter()
                            .copied()
                            .collect::<Vec<_>>()
                    };
                    Response {
                        excitation: e,
                        value: t.gain * coils.field_of(&currents, &t.position).dot(&t.axis),
                        sd: None,
                    }
                })
                .collect();
            Channel {
                name: t.name.clone(),
                sensor: t.sensor.clone(),
                responses,
                nominal: None,
                excluded: false,
            }
        })
        .collect();
    (model, exc, truth, channels)
}

#[test]
fn biot_savart_coils_full_fit_beats_first_order_for_every_channel() {
    let coils = CoilSet::demo();
    let (model, exc, truth, channels) = biot_savart_setup(&coils, 20);
    let first = calibrate::calibrate(
        &model,
        &exc,
        &channels,
        &CalibrateParams {
            stage: Stage::FirstOrder,
            ..Default::default()
        },
    );
    let full = calibrate::calibrate(&model, &exc, &channels, &CalibrateParams::default());
    let (ef, eg) = (errors(&first, &truth), errors(&full, &truth));
    for ((f, g), t) in ef.iter().zip(&eg).zip(&truth) {
        assert!(
            g.0 < f.0,
            "{}: position full {} m, first-order {} m",
            t.name,
            g.0,
            f.0
        );
        assert!(g.0 < 1e-4, "{}: position error {} m", t.name, g.0);
    }
}

#[test]
fn helmholtz_set_is_reported_unidentifiable_with_the_missing_gradients() {
    let coils = CoilSet::helmholtz();
    let mapping = lab::triaxial_mapping(&coils, 60, &Vec3::zeros(), 0.1, 0.0, 30);
    let (model, _) = model::fit(
        &mapping,
        &FitParams {
            lmax: 3,
            origin: None,
        },
    )
    .unwrap();
    let exc = Excitation::single_coils(&model);
    let truth = lab::random_channels(3, 1, &Vec3::zeros(), 0.05, 1e5, 31);
    let channels = channels_from(&model, &exc, &truth, 0.0, 32);
    let results = calibrate::calibrate(&model, &exc, &channels, &CalibrateParams::default());
    for r in &results {
        assert_eq!(r.status, calibrate::Status::Unidentifiable);
        let msg = r.message.as_deref().unwrap();
        assert!(
            msg.contains("Helmholtz") && msg.contains("dBy/dx") && msg.contains("l=2,m=2"),
            "{msg}"
        );
        assert!(r.position.x.is_nan());
    }
}

#[test]
fn a_broken_coil_is_found_excluded_and_the_errors_stay_within_twice_the_clean_ones() {
    use calibrate::{calibrate_robust, RobustParams};
    let coils = CoilSet::demo();
    let (model, exc, truth, clean) = biot_savart_setup(&coils, 50);
    // Noise on every response, so that the clean errors are not zero.
    let mut rng = lab::rng(51);
    let noisy: Vec<Channel> = clean
        .iter()
        .map(|c| {
            let mut c = c.clone();
            for r in &mut c.responses {
                r.value += r.value.abs().max(1e-3)
                    * 1e-4
                    * rng.sample::<f64, _>(rand_distr::StandardNormal);
            }
            c
        })
        .collect();
    let params = CalibrateParams::default();
    let clean_run = calibrate_robust(&model, &exc, &noisy, &params, &RobustParams::default());
    assert!(clean_run.excluded.is_empty(), "{:?}", clean_run.excluded);
    // Coil 3's connector is broken: its responses are noise of the size of a real response.
    let broken: Vec<Channel> = noisy
        .iter()
        .map(|c| {
            let mut c = c.clone();
            let typical =
                c.responses.iter().map(|r| r.value.abs()).sum::<f64>() / c.responses.len() as f64;
            for r in c.responses.iter_mut().filter(|r| r.excitation == 3) {
                r.value = typical * rng.sample::<f64, _>(rand_distr::StandardNormal);
            }
            c
        })
        .collect();
    let plain = calibrate::calibrate(&model, &exc, &broken, &params);
    let robust = calibrate_robust(&model, &exc, &broken, &params, &RobustParams::default());
    assert_eq!(robust.excluded.len(), 1, "{:?}", robust.excluded);
    assert_eq!(robust.excluded[0].name, exc[3].name);
    let e_clean = rms(errors(&clean_run.results, &truth).iter().map(|x| x.0));
    let e_robust = rms(errors(&robust.results, &truth).iter().map(|x| x.0));
    let e_plain = rms(plain
        .iter()
        .zip(&truth)
        .map(|(r, t)| (r.position - t.position).norm()));
    assert!(
        e_robust <= 2.0 * e_clean,
        "robust {e_robust} clean {e_clean}"
    );
    assert!(
        e_plain > 5.0 * e_robust,
        "without exclusion {e_plain} vs {e_robust}"
    );
}

/// `channels` with noise of 1e-4 of each response (at least of 1e-3) added, seeded.
fn with_noise(channels: &[Channel], seed: u64) -> Vec<Channel> {
    let mut rng = lab::rng(seed);
    channels
        .iter()
        .map(|c| {
            let mut c = c.clone();
            for r in &mut c.responses {
                r.value += r.value.abs().max(1e-3)
                    * 1e-4
                    * rng.sample::<f64, _>(rand_distr::StandardNormal);
            }
            c
        })
        .collect()
}

/// `channels` with the responses to excitation `e` replaced by noise of their channel's typical size.
fn break_excitation(channels: &[Channel], e: usize, seed: u64) -> Vec<Channel> {
    let mut rng = lab::rng(seed);
    channels
        .iter()
        .map(|c| {
            let mut c = c.clone();
            let typical =
                c.responses.iter().map(|r| r.value.abs()).sum::<f64>() / c.responses.len() as f64;
            for r in c.responses.iter_mut().filter(|r| r.excitation == e) {
                r.value = typical * rng.sample::<f64, _>(rand_distr::StandardNormal);
            }
            c
        })
        .collect()
}

#[test]
fn linearized_leave_one_out_scores_match_real_refits() {
    use calibrate::robust;
    // Exact models, noise 1e-3 of the designed field, joint sensors of 2 channels: the fit without
    // one excitation moves by O(noise), where the linearization is exact to second order.
    let model = synthetic_model(70);
    let exc = excitations(&model);
    let truth = lab::random_channels(8, 2, &model.origin, 0.07, 1e5, 71);
    // Known standard errors: weights that do not change when an excitation is left out (with
    // 1/‖y_c‖ weights, the joint channels' relative weights move by O(y_e²/‖y‖²)).
    let mut channels = channels_from(&model, &exc, &truth, 1e-3, 72);
    for (c, t) in channels.iter_mut().zip(&truth) {
        for r in &mut c.responses {
            r.sd = Some(1e-3 * 12.5e-9 * t.gain);
        }
    }
    for joint in [true, false] {
        let params = CalibrateParams {
            joint,
            ..Default::default()
        };
        let linear = robust::excitation_scores(&model, &exc, &channels, &params);
        for (e, &(f, r)) in linear.iter().enumerate() {
            let (f_real, r_real) = robust::refit_score(&model, &exc, &channels, &params, e);
            assert!(
                (f - f_real).abs() <= 0.02 * f_real && (r - r_real).abs() <= 0.02 * r_real,
                "joint {joint}, {}: linear F {f:.4e} R {r:.4e}, refit F {f_real:.4e} R {r_real:.4e}",
                exc[e].name
            );
        }
    }
}

#[test]
fn four_broken_coils_hit_the_exclusion_limit_which_is_reported_and_no_ok_channel_is_wrong() {
    use calibrate::{calibrate_robust, RobustParams};
    let coils = CoilSet::demo();
    let (model, exc, truth, clean) = biot_savart_setup(&coils, 80);
    let noisy = with_noise(&clean, 81);
    let params = CalibrateParams::default();
    let clean_run = calibrate_robust(&model, &exc, &noisy, &params, &RobustParams::default());
    assert!(clean_run.limit_reached.is_none());
    let e_clean = rms(errors(&clean_run.results, &truth).iter().map(|x| x.0));
    let mut broken = noisy.clone();
    let bad = [1, 4, 6, 9];
    for (k, &e) in bad.iter().enumerate() {
        broken = break_excitation(&broken, e, 82 + k as u64);
    }
    let bad_names: Vec<&str> = bad.iter().map(|&e| exc[e].name.as_str()).collect();
    let run = calibrate_robust(&model, &exc, &broken, &params, &RobustParams::default());
    assert_eq!(run.excluded.len(), 3, "{:?}", run.excluded);
    for x in &run.excluded {
        assert!(bad_names.contains(&x.name.as_str()), "{} excluded", x.name);
    }
    let left = run.limit_reached.as_ref().expect("the limit is reported");
    assert!(
        bad_names.contains(&left.name.as_str()) && left.score > 0.2,
        "{left:?}"
    );
    // Against the truth: an `ok` channel is accurate (within 3 x the clean RMS, and 1 mm).
    let limit = (3.0 * e_clean).max(1e-3);
    for (r, t) in run.results.iter().zip(&truth) {
        let err = (r.position - t.position).norm();
        assert!(
            r.status != calibrate::Status::Ok || err < limit,
            "{}: ok but {:.2} mm off (clean RMS {:.3} mm)",
            r.channel,
            err * 1e3,
            e_clean * 1e3
        );
    }
    // With the limit raised, all four go and the calibration is accurate again.
    let raised = RobustParams {
        max_excluded: 4,
        ..Default::default()
    };
    let run = calibrate_robust(&model, &exc, &broken, &params, &raised);
    assert_eq!(run.excluded.len(), 4, "{:?}", run.excluded);
    assert!(run.limit_reached.is_none());
    let e = rms(errors(&run.results, &truth).iter().map(|x| x.0));
    assert!(e <= 3.0 * e_clean, "four left out {e} vs clean {e_clean}");
}

#[test]
fn a_designed_excitation_with_a_wrong_amplitude_is_named_and_left_out() {
    use calibrate::{calibrate_robust, RobustParams};
    let coils = CoilSet::demo();
    let (model, exc, truth, clean) = biot_savart_setup(&coils, 90);
    let noisy = with_noise(&clean, 91);
    let params = CalibrateParams::default();
    let clean_run = calibrate_robust(&model, &exc, &noisy, &params, &RobustParams::default());
    assert!(
        clean_run.inconsistent.is_empty() && clean_run.excluded.is_empty(),
        "{:?} {:?}",
        clean_run.inconsistent,
        clean_run.excluded
    );
    let e_clean = rms(errors(&clean_run.results, &truth).iter().map(|x| x.0));
    // The drive of one gradient design was 25 % too strong.
    let wrong = exc
        .iter()
        .position(|x| x.name.starts_with("vsh_l2"))
        .expect("a gradient design");
    let mut bad = noisy.clone();
    for c in &mut bad {
        for r in c.responses.iter_mut().filter(|r| r.excitation == wrong) {
            r.value *= 1.25;
        }
    }
    let run = calibrate_robust(&model, &exc, &bad, &params, &RobustParams::default());
    assert_eq!(run.inconsistent.len(), 1, "{:?}", run.inconsistent);
    assert_eq!(run.inconsistent[0].name, exc[wrong].name);
    assert!(
        (run.inconsistent[0].ratio - 1.25).abs() < 0.01,
        "{:?}",
        run.inconsistent[0]
    );
    assert!(run.excluded.is_empty(), "{:?}", run.excluded);
    let e = rms(errors(&run.results, &truth).iter().map(|x| x.0));
    assert!(e <= 2.0 * e_clean, "left out {e} vs clean {e_clean}");
}

#[test]
fn dead_stuck_clipped_and_sparse_channels_are_isolated_not_fatal() {
    let model = synthetic_model(60);
    let exc = excitations(&model);
    let truth = lab::random_channels(8, 1, &model.origin, 0.07, 1e5, 61);
    let mut channels = channels_from(&model, &exc, &truth, 0.0, 62);
    channels[0].responses.iter_mut().for_each(|r| r.value = 0.0); // dead
    channels[1]
        .responses
        .iter_mut()
        .for_each(|r| r.value = 0.37); // stuck
    let peak = channels[2]
        .responses
        .iter()
        .map(|r| r.value.abs())
        .fold(0.0, f64::max)
        * 0.3;
    channels[2]
        .responses
        .iter_mut()
        .for_each(|r| r.value = r.value.clamp(-peak, peak)); // clipped
    channels[3].responses.truncate(5); // too few
    channels[4].responses.retain(|r| r.excitation % 4 != 0); // a few n/a: still fine
    let results = calibrate::calibrate(&model, &exc, &channels, &CalibrateParams::default());
    for (i, word) in [(0, "zero"), (1, "stuck"), (2, "clipped"), (3, "at least 6")] {
        assert_eq!(
            results[i].status,
            calibrate::Status::BadInput,
            "channel {i}"
        );
        assert!(
            results[i].message.as_deref().unwrap().contains(word),
            "{:?}",
            results[i].message
        );
        assert!(results[i].position.x.is_nan());
    }
    for (r, t) in results[4..].iter().zip(&truth[4..]) {
        assert_eq!(r.status, calibrate::Status::Ok, "{:?}", r.message);
        assert!((r.position - t.position).norm() < 1e-7);
    }
}

#[test]
fn a_channel_outside_the_mapped_volume_is_reported_not_silently_extrapolated() {
    let model = synthetic_model(70);
    let exc = excitations(&model);
    let mut truth = lab::random_channels(3, 1, &model.origin, 0.05, 1e5, 71);
    // Three reference radii from the origin: the VSH models are an extrapolation there.
    truth[1].position = model.origin + Vec3::new(0.3, 0.0, 0.0);
    let mut channels = channels_from(&model, &exc, &truth, 0.0, 72);
    // Start it from its nominal geometry, as a first-order estimate would not reach that far.
    channels[1].nominal = Some(calibrate::Nominal {
        position: truth[1].position,
        axis: truth[1].axis,
    });
    let results = calibrate::calibrate(
        &model,
        &exc,
        &channels,
        &CalibrateParams {
            prefer_nominal: true,
            ..Default::default()
        },
    );
    assert_eq!(
        results[1].status,
        calibrate::Status::OutsideModel,
        "{:?}",
        results[1].message
    );
    assert!(results[1]
        .message
        .as_deref()
        .unwrap()
        .contains("mapped radius"));
    for i in [0, 2] {
        assert_eq!(results[i].status, calibrate::Status::Ok);
    }
}
