//! The designed excitations' tilt (`CalibrateParams::designed_tilt`, `calibrate --designed-tilt`):
//! each channel's designed-excitation responses read along **g** + **t**, **t** ⊥ **g** fitted with 2
//! parameters, the single-coil responses along **g** (calibrate/fit.rs, "The designed excitations'
//! tilt"; its Jacobian is checked against finite differences in that module's unit tests). Checked
//! here: simulated channels whose
//! designed responses read along an axis tilted by 5° are recovered to the noise with the tilt and
//! biased without it; the sd are honest; without a tilt in the data the tilt costs little; `auto`
//! takes the tilt where it is and leaves it where it is not; the fall-backs; and the tilt under
//! `calibrate_robust` and `--coil-scales`.

use coilcal::calibrate::scales::{calibrate_with_scales, DesignedScales, ScaleParams};
use coilcal::calibrate::{
    self, calibrate_robust, fit, CalibrateParams, Channel, ChannelResult, DesignedTilt, Excitation,
    FinalFit, RobustParams, Status, TiltOutcome,
};
use coilcal::field::CoilField;
use coilcal::model::Model;
use coilcal_sim::lab::{self, TrueChannel};
use rand::Rng;

/// Field noise (T) of the designed responses, whose fields peak at 12.5 nT, and of the single-coil
/// ones (T per A; ~µT per ampere): both about 1e-4 of their size, so that both kinds weigh in.
const NOISE: f64 = 2e-12;
const NOISE_SINGLE: f64 = 1e-10;

fn setup(seed: u64, sensors: usize) -> (Model, Vec<Excitation>, Vec<TrueChannel>) {
    let model = lab::synthetic_model(17, 5, seed).expect("valid synthetic model");
    let exc = lab::protocol_excitations(&model, 12.5e-9).expect("designable excitations");
    let truth = lab::random_channels(2 * sensors, 2, &model.origin, 0.07, 2.0, seed + 1);
    (model, exc, truth)
}

/// Responses of `truth` from the model's exact fields with known white field noise `NOISE`: the
/// single coils read along the channel's axis, the designed excitations along the axis tilted by
/// `tilt_deg` toward a random direction ⊥ it (a + ε b, |a + ε b| = √(1 + ε²): the cross-axis
/// reading), per channel.
fn channels(
    model: &Model,
    exc: &[Excitation],
    truth: &[TrueChannel],
    tilt_deg: f64,
    seed: u64,
) -> Vec<Channel> {
    channels_with_gain(model, exc, truth, tilt_deg, 0.0, seed)
}

/// As [`channels`], with the designed responses' gain also changed by the relative `gain_change`.
fn channels_with_gain(
    model: &Model,
    exc: &[Excitation],
    truth: &[TrueChannel],
    tilt_deg: f64,
    gain_change: f64,
    seed: u64,
) -> Vec<Channel> {
    let mut rng = lab::rng(seed);
    let eps = tilt_deg.to_radians().tan();
    truth
        .iter()
        .map(|t| {
            let [b1, b2] = fit::tangents(&t.axis);
            let phi: f64 = rng.random_range(0.0..std::f64::consts::TAU);
            let designed_axis =
                (t.axis + (b1 * phi.cos() + b2 * phi.sin()) * eps) * (1.0 + gain_change);
            Channel {
                name: t.name.clone(),
                sensor: t.sensor.clone(),
                responses: exc
                    .iter()
                    .enumerate()
                    .map(|(e, x)| {
                        let (axis, noise) = if x.is_single_coil() {
                            (t.axis, NOISE_SINGLE)
                        } else {
                            (designed_axis, NOISE)
                        };
                        let y = t.gain * model.excitation_field(&x.beta, &t.position).dot(&axis);
                        let n: f64 = rng.sample(rand_distr::StandardNormal);
                        calibrate::Response {
                            excitation: e,
                            value: y + n * noise * t.gain,
                            sd: Some(noise * t.gain),
                        }
                    })
                    .collect(),
                nominal: None,
                excluded: false,
            }
        })
        .collect()
}

/// The tilt's options, with the final fit of every response (the tilt reads the designed rows of
/// that fit; `FinalFit::Auto`, the default, would fit these tilted sessions on their single coils).
fn params(tilt: DesignedTilt) -> CalibrateParams {
    CalibrateParams {
        designed_tilt: tilt,
        final_fit: FinalFit::AllResponses,
        ..Default::default()
    }
}

/// [`params`] with the tilt's gain part.
fn with_gain(tilt: DesignedTilt) -> CalibrateParams {
    CalibrateParams {
        tilt_gain: true,
        ..params(tilt)
    }
}

/// Per channel: position error (m), axis error (rad), relative gain error.
fn errors(results: &[ChannelResult], truth: &[TrueChannel]) -> Vec<(f64, f64, f64)> {
    results
        .iter()
        .zip(truth)
        .map(|(r, t)| {
            (
                (r.position - t.position).norm(),
                r.axis().angle(&t.axis),
                r.gain() / t.gain - 1.0,
            )
        })
        .collect()
}

fn rms(v: impl Iterator<Item = f64>) -> f64 {
    let (s, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x * x, n + 1));
    (s / n.max(1) as f64).sqrt()
}

#[test]
fn a_five_degree_designed_tilt_is_recovered_to_the_noise_with_the_tilt_and_biases_without_it() {
    let (model, exc, truth) = setup(41, 12);
    let chans = channels(&model, &exc, &truth, 5.0, 42);
    let with = calibrate::calibrate(&model, &exc, &chans, &params(DesignedTilt::On));
    let without = calibrate::calibrate(&model, &exc, &chans, &params(DesignedTilt::Off));
    for r in &with {
        assert_eq!(r.status, Status::Ok, "{:?}", r.message);
        let TiltOutcome::Fitted { tilt, .. } = r.tilt else {
            panic!("no tilt: {:?}", r.tilt);
        };
        // The fitted tilt is 5°'s.
        let deg = (tilt.norm() / r.gain()).atan().to_degrees();
        assert!((deg - 5.0).abs() < 0.05, "{deg}°");
    }
    assert!(without.iter().all(|r| r.tilt == TiltOutcome::NotAsked));
    let (ew, eo) = (errors(&with, &truth), errors(&without, &truth));
    // With the tilt: within 4 sd, each of position, axis and gain.
    for ((p, a, g), r) in ew.iter().zip(&with) {
        assert!(*p < 4.0 * 3f64.sqrt() * r.sd_pos, "{p} vs sd {}", r.sd_pos);
        assert!(*a < 4.0 * r.sd_angle, "{a} vs sd {}", r.sd_angle);
        assert!(g.abs() < 4.0 * r.sd_gain, "{g} vs sd {}", r.sd_gain);
    }
    // Without it, biased by far more than the noise.
    let pos = (rms(ew.iter().map(|e| e.0)), rms(eo.iter().map(|e| e.0)));
    let ang = (rms(ew.iter().map(|e| e.1)), rms(eo.iter().map(|e| e.1)));
    let gain = (rms(ew.iter().map(|e| e.2)), rms(eo.iter().map(|e| e.2)));
    eprintln!("position {pos:?} m, axis {ang:?} rad, gain {gain:?} (with, without)");
    assert!(pos.1 > 10.0 * pos.0, "position {pos:?}");
    assert!(ang.1 > 10.0 * ang.0, "axis {ang:?}");
    assert!(gain.1 > 3.0 * gain.0, "gain {gain:?}");
}

#[test]
fn the_position_sd_with_the_tilt_are_honest() {
    let (mut z2, mut n) = (0.0, 0usize);
    for seed in 0..4u64 {
        let (model, exc, truth) = setup(50 + 10 * seed, 10);
        let chans = channels(&model, &exc, &truth, 5.0, 51 + 10 * seed);
        let res = calibrate::calibrate(&model, &exc, &chans, &params(DesignedTilt::On));
        // One position per sensor (the channels of a sensor share it).
        for (r, t) in res.iter().zip(&truth).step_by(2) {
            assert!(matches!(r.tilt, TiltOutcome::Fitted { .. }));
            z2 += (r.position - t.position).norm_squared() / (3.0 * r.sd_pos * r.sd_pos);
            n += 1;
        }
    }
    let z = (z2 / n as f64).sqrt();
    assert!(
        (0.5..=2.0).contains(&z),
        "RMS z of the positions {z} over {n}"
    );
}

#[test]
fn without_a_tilt_in_the_data_the_tilt_costs_little_and_auto_leaves_it_out() {
    let (mut with, mut without) = (Vec::new(), Vec::new());
    let (mut auto_taken, mut groups) = (0, 0);
    for seed in 0..3u64 {
        let (model, exc, truth) = setup(60 + 10 * seed, 10);
        let chans = channels(&model, &exc, &truth, 0.0, 61 + 10 * seed);
        let on = calibrate::calibrate(&model, &exc, &chans, &params(DesignedTilt::On));
        let off = calibrate::calibrate(&model, &exc, &chans, &params(DesignedTilt::Off));
        let auto = calibrate::calibrate(&model, &exc, &chans, &params(DesignedTilt::Auto));
        with.extend(errors(&on, &truth).into_iter().step_by(2).map(|e| e.0));
        without.extend(errors(&off, &truth).into_iter().step_by(2).map(|e| e.0));
        for r in auto.iter().step_by(2) {
            groups += 1;
            match &r.tilt {
                TiltOutcome::Fitted { .. } => auto_taken += 1,
                TiltOutcome::NotFitted { reason, p_value } => {
                    assert!(reason.contains("F-test"), "{reason}");
                    assert!(*p_value >= 1e-3);
                }
                TiltOutcome::NotAsked => panic!("auto did not test"),
            }
        }
        // What auto keeps is the plain fit.
        for (a, o) in auto.iter().zip(&off) {
            if !matches!(a.tilt, TiltOutcome::Fitted { .. }) {
                assert_eq!(a.position, o.position);
            }
        }
    }
    let (w, o) = (rms(with.into_iter()), rms(without.into_iter()));
    assert!(
        w <= 1.2 * o,
        "position RMS with the tilt {w} vs {o} without"
    );
    // At p < 1e-3, about one group in a thousand takes a tilt that is not there.
    assert!(
        auto_taken <= 1,
        "auto took the tilt in {auto_taken} of {groups}"
    );
}

#[test]
fn auto_takes_the_tilt_where_the_data_have_one() {
    let (model, exc, truth) = setup(70, 10);
    let chans = channels(&model, &exc, &truth, 2.0, 71);
    let auto = calibrate::calibrate(&model, &exc, &chans, &params(DesignedTilt::Auto));
    let on = calibrate::calibrate(&model, &exc, &chans, &params(DesignedTilt::On));
    for (a, o) in auto.iter().zip(&on) {
        let TiltOutcome::Fitted { p_value, .. } = a.tilt else {
            panic!("auto left a 2° tilt out: {:?}", a.tilt);
        };
        assert!(p_value < 1e-10, "{p_value}");
        assert_eq!(a.position, o.position);
    }
}

#[test]
fn groups_that_cannot_determine_the_tilt_fall_back_and_say_why() {
    let (model, exc, truth) = setup(80, 2);
    let mut chans = channels(&model, &exc, &truth, 5.0, 81);
    // Sensor 1 has no designed responses; sensor 2 has only the gradients (no homogeneous field
    // along its tangents: the Jacobian with the tilt loses rank or not, the fit goes on either way).
    for c in &mut chans[..2] {
        c.responses.retain(|r| exc[r.excitation].is_single_coil());
    }
    let res = calibrate::calibrate(&model, &exc, &chans, &params(DesignedTilt::On));
    let plain = calibrate::calibrate(&model, &exc, &chans, &params(DesignedTilt::Off));
    for (r, p) in res[..2].iter().zip(&plain) {
        let TiltOutcome::NotFitted { reason, .. } = &r.tilt else {
            panic!("{:?}", r.tilt);
        };
        assert!(
            reason.contains("no designed-excitation response"),
            "{reason}"
        );
        assert_eq!(r.position, p.position);
        assert_eq!(r.status, Status::Ok);
    }
    assert!(matches!(res[2].tilt, TiltOutcome::Fitted { .. }));
    // The final fit over the single coils has nothing to tilt.
    let single = CalibrateParams {
        final_fit: FinalFit::SingleCoils,
        ..params(DesignedTilt::On)
    };
    for r in calibrate::calibrate(&model, &exc, &chans, &single) {
        assert!(
            matches!(&r.tilt, TiltOutcome::NotFitted { reason, .. } if reason.contains("no designed")),
            "{:?}",
            r.tilt
        );
    }
    // A channel with one single coil and every designed response: the single coils cannot hold g
    // apart from the tilt, so the tilted Jacobian loses rank.
    let mut lone = chans[2..4].to_vec();
    for c in &mut lone {
        let mut singles = 0;
        c.responses.retain(|r| {
            let s = exc[r.excitation].is_single_coil();
            singles += usize::from(s);
            !s || singles <= 1
        });
    }
    for r in calibrate::calibrate(&model, &exc, &lone, &params(DesignedTilt::On)) {
        assert!(
            matches!(&r.tilt, TiltOutcome::NotFitted { reason, .. } if reason.contains("rank")),
            "{:?}",
            r.tilt
        );
    }
}

#[test]
fn the_robust_calibration_keeps_the_designed_excitations_with_the_tilt() {
    let (model, exc, truth) = setup(90, 8);
    let chans = channels(&model, &exc, &truth, 5.0, 91);
    let p = params(DesignedTilt::On);
    let robust = calibrate_robust(&model, &exc, &chans, &p, &RobustParams::default());
    assert!(robust.excluded.is_empty(), "{:?}", robust.excluded);
    assert!(robust.inconsistent.is_empty(), "{:?}", robust.inconsistent);
    let direct = calibrate::calibrate(&model, &exc, &chans, &p);
    for (a, b) in robust.results.iter().zip(&direct) {
        assert_eq!(a.position, b.position);
        assert!(matches!(a.tilt, TiltOutcome::Fitted { .. }));
    }
}

#[test]
fn the_broken_excitation_refit_predicts_a_designed_excitation_along_the_tilted_gain() {
    // robust::refit_score leaves excitation e out, refits, and predicts e's responses: a designed
    // one along g + t where the refit has a tilt. Read along g, a 5° tilt would leave ~tan 5° ≈ 9 %
    // of the response unexplained and could make a healthy designed excitation look broken.
    let (model, exc, truth) = setup(95, 8);
    let chans = channels(&model, &exc, &truth, 5.0, 96);
    let e = exc
        .iter()
        .position(|x| !x.is_single_coil())
        .expect("a designed excitation");
    let (_, tilted) =
        coilcal::calibrate::robust::refit_score(&model, &exc, &chans, &params(DesignedTilt::On), e);
    let (_, plain) = coilcal::calibrate::robust::refit_score(
        &model,
        &exc,
        &chans,
        &params(DesignedTilt::Off),
        e,
    );
    eprintln!(
        "relative prediction error of `{}`: tilted {tilted:.2e}, plain {plain:.2e}",
        exc[e].name
    );
    // The noise is 1e-4 of the responses; the tilt 9 %.
    assert!(tilted < 2e-3, "{tilted}");
    assert!(plain > 10.0 * tilted, "plain {plain} vs tilted {tilted}");
}

#[test]
fn coil_scales_with_the_tilt_recover_the_scales_and_the_positions() {
    let (model, exc, truth) = setup(100, 10);
    let mut chans = channels(&model, &exc, &truth, 5.0, 101);
    // 1 % scales of the single coils (geometric mean 1: the gauge).
    let mut rng = lab::rng(102);
    let mut s: Vec<f64> = (0..exc.len())
        .map(|_| (0.01 * rng.sample::<f64, _>(rand_distr::StandardNormal)).exp())
        .collect();
    let singles: Vec<usize> = (0..exc.len())
        .filter(|&e| exc[e].is_single_coil())
        .collect();
    let g = (singles.iter().map(|&e| s[e].ln()).sum::<f64>() / singles.len() as f64).exp();
    for v in &mut s {
        *v /= g;
    }
    for c in &mut chans {
        for r in c.responses.iter_mut() {
            if exc[r.excitation].is_single_coil() {
                r.value *= s[r.excitation];
            }
        }
    }
    let sessions = vec!["one".to_string(); chans.len()];
    let run_with = |calibrate: CalibrateParams| {
        calibrate_with_scales(
            &model,
            &exc,
            &chans,
            &sessions,
            &ScaleParams {
                prior: None,
                designed: DesignedScales::PerCoil,
                calibrate,
                ..Default::default()
            },
        )
        .expect("the scales are determined with the tilt too")
    };
    let run = |tilt| run_with(params(tilt));
    let run_gain = |tilt| run_with(with_gain(tilt));
    let with = run(DesignedTilt::On);
    let without = run(DesignedTilt::Off);
    let mut z2 = Vec::new();
    for sc in with.scales.iter().filter(|x| !x.designed) {
        let e = exc.iter().position(|x| x.name == sc.coil).unwrap();
        z2.push((sc.scale - s[e]) / sc.sd);
    }
    let z = rms(z2.into_iter());
    assert!(z < 3.0, "RMS z of the single-coil scales {z}");
    let pw = rms(errors(&with.results, &truth).into_iter().map(|e| e.0));
    let po = rms(errors(&without.results, &truth).into_iter().map(|e| e.0));
    eprintln!("scales: position RMS with the tilt {pw}, without {po}; scale RMS z {z}");
    assert!(po > 5.0 * pw, "{pw} vs {po}");
    for r in &with.results {
        assert!(matches!(r.tilt, TiltOutcome::Fitted { .. }), "{:?}", r.tilt);
    }
    // With the gain part: the joint estimate takes the tilt without it (a designed gain per
    // channel would share a factor with the designed currents' scales), the final fit with it.
    let gain = run_gain(DesignedTilt::On);
    let pg = rms(errors(&gain.results, &truth).into_iter().map(|e| e.0));
    assert!(pg < 2.0 * pw, "{pg} vs {pw}");
    for r in &gain.results {
        assert!(
            matches!(r.tilt, TiltOutcome::Fitted { gain: true, .. }),
            "{:?}",
            r.tilt
        );
    }
}

#[test]
fn a_designed_gain_change_needs_the_gain_part_of_the_tilt() {
    // 5° and a 2 % gain change in the designed session (the cross-axis reading a + ε₄b against
    // a + ε₃b has such a part along the single-coil axis).
    let (model, exc, truth) = setup(110, 10);
    let chans = channels_with_gain(&model, &exc, &truth, 5.0, 0.02, 111);
    let with = calibrate::calibrate(&model, &exc, &chans, &with_gain(DesignedTilt::On));
    let tilt_only = calibrate::calibrate(&model, &exc, &chans, &params(DesignedTilt::On));
    for (r, t) in with.iter().zip(&truth) {
        let TiltOutcome::Fitted { tilt, gain, .. } = r.tilt else {
            panic!("{:?}", r.tilt);
        };
        assert!(gain);
        // The designed reading vector g + t is the designed axis times the gain.
        let along = tilt.dot(&r.axis()) / r.gain();
        assert!((along - 0.02).abs() < 2e-3, "gain part {along}");
        assert!(
            (r.position - t.position).norm() < 4.0 * 3f64.sqrt() * r.sd_pos,
            "{} vs sd {}",
            (r.position - t.position).norm(),
            r.sd_pos
        );
    }
    let pw = rms(errors(&with, &truth).into_iter().map(|e| e.0));
    let po = rms(errors(&tilt_only, &truth).into_iter().map(|e| e.0));
    eprintln!("position RMS with the gain part {pw}, tilt only {po}");
    assert!(po > 5.0 * pw, "{pw} vs {po}");
    // With the gain part and no change in the data, the positions cost little.
    let plain_data = channels(&model, &exc, &truth, 5.0, 112);
    let a = calibrate::calibrate(&model, &exc, &plain_data, &with_gain(DesignedTilt::On));
    let b = calibrate::calibrate(&model, &exc, &plain_data, &params(DesignedTilt::On));
    let (pa, pb) = (
        rms(errors(&a, &truth).into_iter().map(|e| e.0)),
        rms(errors(&b, &truth).into_iter().map(|e| e.0)),
    );
    assert!(pa <= 1.3 * pb, "{pa} vs {pb}");
}

#[test]
fn coil_scales_with_the_tilt_and_a_model_error_give_finite_sd() {
    // The scales' joint covariance propagates the coil models' error through every group's rows,
    // read with the gain each row reads with (g, or g + t on a tilted row): a tilted group has
    // more parameters than a plain one, which that sandwich once did not expect (it panicked).
    let (mut model, exc, truth) = setup(120, 8);
    let chans = channels(&model, &exc, &truth, 5.0, 121);
    let (nc, kk) = (model.coils.len(), model.terms());
    let mut rng = lab::rng(122);
    let mut psd = |n: usize, size: f64| {
        let a = nalgebra::DMatrix::from_fn(n, n, |_, _| rng.random_range(-1.0..1.0));
        (&a * a.transpose() + nalgebra::DMatrix::identity(n, n) * 0.1) * size
    };
    model.error = Some(coilcal::model::ModelError {
        covariance: psd(nc, 1e-22),
        gram_inverse: psd(kk, 1.0),
        cv_nrmse: Vec::new(),
        point_share: 0.1,
    });
    let sessions = vec!["one".to_string(); chans.len()];
    for calibrate in [params(DesignedTilt::On), with_gain(DesignedTilt::On)] {
        let run = calibrate_with_scales(
            &model,
            &exc,
            &chans,
            &sessions,
            &ScaleParams {
                designed: DesignedScales::PerCoil,
                calibrate,
                ..Default::default()
            },
        )
        .expect("the scales are determined");
        for sc in &run.scales {
            assert!(sc.sd.is_finite() && sc.sd > 0.0, "{sc:?}");
        }
        for r in &run.results {
            assert!(matches!(r.tilt, TiltOutcome::Fitted { .. }), "{:?}", r.tilt);
            assert!(
                r.sd_pos.is_finite() && r.sd_pos > 0.0,
                "{}: {}",
                r.channel,
                r.sd_pos
            );
        }
        let p = rms(errors(&run.results, &truth).into_iter().map(|e| e.0));
        assert!(p < 1e-3, "position RMS {p} m");
    }
}

#[test]
fn the_gain_part_falls_back_where_two_designed_fields_cannot_determine_it() {
    // Two designed responses per channel: two numbers cannot hold a tilt with its gain part (3
    // parameters per channel), so the rank check made with the gain part falls back to the plain
    // fit; it once checked the 2-parameter tilt only and then fitted 3.
    let (model, exc, truth) = setup(130, 4);
    let mut chans = channels(&model, &exc, &truth, 5.0, 131);
    for c in &mut chans {
        let mut designed = 0;
        c.responses.retain(|r| {
            let d = !exc[r.excitation].is_single_coil();
            designed += usize::from(d);
            !d || designed <= 2
        });
    }
    let plain = calibrate::calibrate(&model, &exc, &chans, &params(DesignedTilt::Off));
    for auto in [DesignedTilt::On, DesignedTilt::Auto] {
        let res = calibrate::calibrate(&model, &exc, &chans, &with_gain(auto));
        for (r, p) in res.iter().zip(&plain) {
            assert!(
                matches!(&r.tilt, TiltOutcome::NotFitted { reason, .. } if reason.contains("rank")),
                "{}: {:?}",
                r.channel,
                r.tilt
            );
            assert_eq!(r.position, p.position);
            assert!(r.sd_pos.is_finite());
        }
    }
}
