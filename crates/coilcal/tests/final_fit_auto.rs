//! The per-group choice of the final fit (`FinalFit::Auto`, `calibrate --final-fit auto`;
//! calibrate/choice.rs): every response where the designed responses are what the single coils
//! predict, the single coils alone where they are not. Checked against simulated channels with a
//! known truth: with a designed session whose axis is tilted (an OPM's cross-axis reading) or whose
//! designed currents are off by a per-excitation factor (drift, a DAC), `auto` fits the single coils
//! and recovers the positions within their sd, where every response is biased; with the sessions in
//! agreement it keeps every response in nearly every group, no worse than fitting them all; without
//! the responses' standard errors, or without the coil models' error estimate, it cannot compare the
//! sessions and keeps every response; asked for a tilt of the designed responses, it fits them all
//! and the tilt; and what it chose and why is said.

use coilcal::calibrate::{
    self, CalibrateParams, Channel, ChannelResult, Excitation, FinalFit, FinalFitChoice, Stage,
    Status,
};
use coilcal::field::CoilField;
use coilcal::model::{Model, ModelError};
use coilcal_sim::lab::{self, TrueChannel};
use nalgebra::DMatrix;
use rand::Rng;

/// Field noise (T) of the designed responses (fields up to 12.5 nT) and of the single-coil ones
/// (T per A): about 1e-4 of their size, so that both kinds weigh in.
const NOISE: f64 = 2e-12;
const NOISE_SINGLE: f64 = 1e-10;

/// A synthetic model (the lab's truth) with its error estimate: exact, so zero. Without an estimate
/// `auto` cannot compare the sessions (`a_model_without_an_error_estimate_...`).
fn setup(seed: u64, sensors: usize) -> (Model, Vec<Excitation>, Vec<TrueChannel>) {
    let mut model = lab::synthetic_model(17, 5, seed).expect("valid synthetic model");
    let (k, coils) = model.coefficients.shape();
    model.error = Some(ModelError {
        covariance: DMatrix::zeros(coils, coils),
        gram_inverse: DMatrix::zeros(k, k),
        cv_nrmse: vec![0.0; coils],
        point_share: 0.0,
    });
    let exc = lab::protocol_excitations(&model, 12.5e-9).expect("designable excitations");
    let truth = lab::random_channels(2 * sensors, 2, &model.origin, 0.07, 2.0, seed + 1);
    (model, exc, truth)
}

/// How the designed session differs from the single-coil one.
#[derive(Clone, Copy)]
struct Sessions {
    /// The designed responses read along the axis tilted by this much (deg) toward a random
    /// direction ⊥ it, per channel (a + ε b: the cross-axis reading).
    tilt_deg: f64,
    /// Each designed excitation's field is off by a random relative factor of this sd (its coil
    /// currents' drift or quantization, the same in every channel).
    current_error: f64,
    /// Whether the responses carry their standard errors (else the noise is estimated).
    known_noise: bool,
}

const AGREE: Sessions = Sessions {
    tilt_deg: 0.0,
    current_error: 0.0,
    known_noise: true,
};

/// A designed session read along axes tilted by 5° (the sessions disagree).
const TILTED: Sessions = Sessions {
    tilt_deg: 5.0,
    ..AGREE
};

/// Responses of `truth` from the model's exact fields with white field noise.
fn channels(
    model: &Model,
    exc: &[Excitation],
    truth: &[TrueChannel],
    s: Sessions,
    seed: u64,
) -> Vec<Channel> {
    let mut rng = lab::rng(seed);
    let eps = s.tilt_deg.to_radians().tan();
    let factor: Vec<f64> = exc
        .iter()
        .map(|x| {
            let n: f64 = rng.sample(rand_distr::StandardNormal);
            if x.is_single_coil() {
                1.0
            } else {
                1.0 + s.current_error * n
            }
        })
        .collect();
    truth
        .iter()
        .map(|t| {
            let [b1, b2] = calibrate::fit::tangents(&t.axis);
            let phi: f64 = rng.random_range(0.0..std::f64::consts::TAU);
            let designed_axis = t.axis + (b1 * phi.cos() + b2 * phi.sin()) * eps;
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
                        let y = t.gain
                            * factor[e]
                            * model.excitation_field(&x.beta, &t.position).dot(&axis);
                        let n: f64 = rng.sample(rand_distr::StandardNormal);
                        calibrate::Response {
                            excitation: e,
                            value: y + n * noise * t.gain,
                            sd: s.known_noise.then_some(noise * t.gain),
                        }
                    })
                    .collect(),
                nominal: None,
                excluded: false,
            }
        })
        .collect()
}

fn params(final_fit: FinalFit) -> CalibrateParams {
    CalibrateParams {
        final_fit,
        ..Default::default()
    }
}

/// Per sensor (the channels of a sensor share a position): the position error (m) and its z.
fn position_errors(results: &[ChannelResult], truth: &[TrueChannel]) -> Vec<(f64, f64)> {
    results
        .iter()
        .zip(truth)
        .step_by(2)
        .map(|(r, t)| {
            let e = (r.position - t.position).norm();
            (e, e / (3f64.sqrt() * r.sd_pos))
        })
        .collect()
}

fn rms(v: impl Iterator<Item = f64>) -> f64 {
    let (s, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x * x, n + 1));
    (s / n.max(1) as f64).sqrt()
}

/// With the designed session off (`s`), `auto` fits the single coils in every group, recovers the
/// positions within their sd (RMS z in [0.5, 2], none beyond 4), and is far closer to the truth
/// than every response is; returns (auto, all) RMS position errors.
fn picks_the_single_coils(s: Sessions, seed: u64) -> (f64, f64) {
    let (mut z, mut e_auto, mut e_all) = (Vec::new(), Vec::new(), Vec::new());
    for k in 0..2 {
        let (model, exc, truth) = setup(seed + 10 * k, 10);
        let chans = channels(&model, &exc, &truth, s, seed + 10 * k + 1);
        let auto = calibrate::calibrate(&model, &exc, &chans, &params(FinalFit::Auto));
        let all = calibrate::calibrate(&model, &exc, &chans, &params(FinalFit::AllResponses));
        let single = calibrate::calibrate(&model, &exc, &chans, &params(FinalFit::SingleCoils));
        for ((a, o), r) in auto.iter().zip(&single).zip(&all) {
            assert_eq!(a.status, Status::Ok, "{:?}", a.message);
            let FinalFitChoice::SingleCoils { reason, p_value } = &a.final_fit else {
                panic!("auto kept every response: {:?}", a.final_fit);
            };
            assert!(*p_value < 1e-3 && reason.contains("disagree"), "{reason}");
            // The single coils themselves are explained (the disagreement is the designed
            // session's): their own residual near its prediction.
            let own = single_coils_own_residual(reason);
            assert!((0.3..2.5).contains(&own), "{reason}");
            assert!(matches!(r.final_fit, FinalFitChoice::AllResponses { .. }));
            // The single coils' fit, from another start: the same minimum.
            assert!((a.position - o.position).norm() < 1e-3 * a.sd_pos.max(1e-9) + 1e-9);
        }
        for (e, zz) in position_errors(&auto, &truth) {
            e_auto.push(e);
            z.push(zz);
        }
        e_all.extend(position_errors(&all, &truth).into_iter().map(|e| e.0));
    }
    let z_rms = rms(z.iter().copied());
    let z_max = z.iter().copied().fold(0.0, f64::max);
    assert!(
        (0.5..=2.0).contains(&z_rms) && z_max < 4.0,
        "position z: RMS {z_rms}, largest {z_max}"
    );
    let (a, o) = (rms(e_auto.into_iter()), rms(e_all.into_iter()));
    eprintln!("RMS position error: auto {a:.3e} m, every response {o:.3e} m");
    assert!(o > 5.0 * a, "auto {a} vs every response {o}");
    (a, o)
}

#[test]
fn a_tilted_designed_session_is_fitted_on_the_single_coils_and_recovers_the_truth() {
    picks_the_single_coils(
        Sessions {
            tilt_deg: 5.0,
            ..AGREE
        },
        100,
    );
}

#[test]
fn designed_currents_off_by_a_per_cent_are_fitted_on_the_single_coils() {
    // The case a free reading vector of the designed rows cannot see: their fields, not their axis.
    picks_the_single_coils(
        Sessions {
            current_error: 0.01,
            ..AGREE
        },
        200,
    );
}

/// With a 5° tilted designed session that `auto` cannot judge (`why`, a word of its reason): every
/// response kept, as `FinalFit::AllResponses` fits them, and no p-value.
fn keeps_every_response_because(model: &Model, s: Sessions, seed: u64, why: &str) {
    let (_, exc, truth) = setup(seed, 5);
    let chans = channels(model, &exc, &truth, s, seed + 1);
    let auto = calibrate::calibrate(model, &exc, &chans, &params(FinalFit::Auto));
    let all = calibrate::calibrate(model, &exc, &chans, &params(FinalFit::AllResponses));
    for (a, o) in auto.iter().zip(&all) {
        let FinalFitChoice::AllResponses { reason, p_value } = &a.final_fit else {
            panic!("{:?}", a.final_fit);
        };
        assert!(p_value.is_nan() && reason.contains(why), "{reason}");
        assert_eq!(a.position, o.position);
    }
}

#[test]
fn without_standard_errors_auto_cannot_compare_the_sessions_and_keeps_every_response() {
    // The designed responses' noise is then known only relative to their own size, not beside the
    // single coils': the test is not made, and auto says so (calibrate/choice.rs).
    let (model, ..) = setup(300, 5);
    let s = Sessions {
        tilt_deg: 5.0,
        known_noise: false,
        ..AGREE
    };
    keeps_every_response_because(&model, s, 300, "standard errors");
}

#[test]
fn a_model_without_an_error_estimate_keeps_every_response() {
    // χ² on the noise alone would take every model error for a disagreement (a selfcal model.json,
    // a geometric model): the test is not made, and auto says so.
    let (mut model, ..) = setup(310, 5);
    model.error = None;
    keeps_every_response_because(&model, TILTED, 310, "no error estimate");
}

/// A 5° tilted designed session (`sensors` sensors from `seed`) calibrated with
/// `--designed-tilt on` and `final_fit`, and with the default options: (truth, tilted, default).
fn with_the_tilt(
    seed: u64,
    sensors: usize,
    final_fit: FinalFit,
) -> (Vec<TrueChannel>, Vec<ChannelResult>, Vec<ChannelResult>) {
    let (model, exc, truth) = setup(seed, sensors);
    let chans = channels(&model, &exc, &truth, TILTED, seed + 1);
    let tilted = calibrate::calibrate(
        &model,
        &exc,
        &chans,
        &CalibrateParams {
            designed_tilt: calibrate::DesignedTilt::On,
            ..params(final_fit)
        },
    );
    let auto = calibrate::calibrate(&model, &exc, &chans, &params(FinalFit::Auto));
    (truth, tilted, auto)
}

#[test]
fn a_tilt_asked_for_is_fitted_with_every_response() {
    // `--designed-tilt on` with the default `--final-fit auto`: the tilt needs the designed rows, so
    // auto keeps them (it would otherwise find the tilted session wanting and drop what is to be
    // tilted), and the tilt recovers the truth.
    let (truth, tilted, _) = with_the_tilt(320, 5, FinalFit::Auto);
    for r in &tilted {
        assert_eq!(r.status, Status::Ok, "{:?}", r.message);
        let FinalFitChoice::AllResponses { reason, .. } = &r.final_fit else {
            panic!("{:?}", r.final_fit);
        };
        assert!(reason.contains("tilt"), "{reason}");
        assert!(
            matches!(r.tilt, calibrate::TiltOutcome::Fitted { .. }),
            "{:?}",
            r.tilt
        );
    }
    let z: Vec<f64> = position_errors(&tilted, &truth)
        .into_iter()
        .map(|e| e.1)
        .collect();
    assert!(z.iter().all(|&z| z < 4.0), "position z {z:?}");
}

#[test]
fn where_the_sessions_agree_auto_keeps_every_response_and_costs_nothing() {
    let (mut e_auto, mut e_all) = (Vec::new(), Vec::new());
    let (mut switched, mut groups) = (0, 0);
    let mut own = Vec::new();
    for seed in [400u64, 410, 420] {
        let (model, exc, truth) = setup(seed, 10);
        let chans = channels(&model, &exc, &truth, AGREE, seed + 1);
        let auto = calibrate::calibrate(&model, &exc, &chans, &params(FinalFit::Auto));
        let all = calibrate::calibrate(&model, &exc, &chans, &params(FinalFit::AllResponses));
        for (a, o) in auto.iter().zip(&all).step_by(2) {
            groups += 1;
            match &a.final_fit {
                FinalFitChoice::AllResponses { reason, p_value } => {
                    assert!(*p_value >= 1e-3 && reason.contains("agree"), "{reason}");
                    own.push(single_coils_own_residual(reason));
                    // What auto keeps is the fit of every response.
                    assert_eq!(a.position, o.position);
                }
                FinalFitChoice::SingleCoils { .. } => switched += 1,
                FinalFitChoice::NotAsked => panic!("auto did not choose"),
            }
        }
        e_auto.extend(position_errors(&auto, &truth).into_iter().map(|e| e.0));
        e_all.extend(position_errors(&all, &truth).into_iter().map(|e| e.0));
    }
    // At p < 1e-3, about one group in a thousand leaves sessions that agree.
    assert!(
        switched <= 1,
        "auto fitted the single coils alone in {switched} of {groups}"
    );
    let (a, o) = (rms(e_auto.into_iter()), rms(e_all.into_iter()));
    assert!(a <= 1.05 * o, "auto {a} vs every response {o}");
    // The single coils' own residual over its prediction, said in the reason: 1 on average where
    // the noise explains it (~25 degrees of freedom per group: the mean of 30 within ±0.2).
    let mean = own.iter().sum::<f64>() / own.len() as f64;
    eprintln!(
        "single coils own residual: mean {mean:.3} over {}",
        own.len()
    );
    assert!((0.8..1.2).contains(&mean), "{own:?}");
}

/// The single coils' own residual over its prediction, as `auto`'s reason says it.
fn single_coils_own_residual(reason: &str) -> f64 {
    let tail = reason
        .split("single coils' own residual ")
        .nth(1)
        .unwrap_or_else(|| panic!("no own residual in {reason:?}"));
    tail.split_whitespace().next().unwrap().parse().unwrap()
}

#[test]
fn the_choice_is_said_and_falls_back_where_the_sessions_cannot_be_compared() {
    let (model, exc, truth) = setup(500, 3);
    let mut chans = channels(&model, &exc, &truth, TILTED, 501);
    // Sensor 1 has no designed responses; sensor 2 too few single coils to be fitted on them alone.
    for c in &mut chans[0..2] {
        c.responses.retain(|r| exc[r.excitation].is_single_coil());
    }
    for c in &mut chans[2..4] {
        let mut singles = 0;
        c.responses.retain(|r| {
            let single = exc[r.excitation].is_single_coil();
            singles += usize::from(single);
            !single || singles <= 2
        });
    }
    let auto = calibrate::calibrate(&model, &exc, &chans, &params(FinalFit::Auto));
    for (i, r) in auto[0..4].iter().enumerate() {
        // Sensor 2 keeps its tilted designed session, which the exact model's zero error cannot
        // explain: its fit is biased, and its status says so.
        let expected = if i < 2 { Status::Ok } else { Status::PoorFit };
        assert_eq!(r.status, expected, "{:?}", r.message);
        let FinalFitChoice::AllResponses { reason, p_value } = &r.final_fit else {
            panic!("{:?}", r.final_fit);
        };
        assert!(
            p_value.is_nan() && reason.contains("cannot be compared"),
            "{reason}"
        );
    }
    assert!(matches!(
        auto[4].final_fit,
        FinalFitChoice::SingleCoils { .. }
    ));
    assert_eq!(auto[4].final_fit.as_str(), "single-coils");
    // No full fit, no choice; the explicit options say so.
    let first = calibrate::calibrate(
        &model,
        &exc,
        &chans,
        &CalibrateParams {
            stage: Stage::FirstOrder,
            ..params(FinalFit::Auto)
        },
    );
    assert!(first
        .iter()
        .all(|r| r.final_fit == FinalFitChoice::NotAsked));
    let single = calibrate::calibrate(&model, &exc, &chans, &params(FinalFit::SingleCoils));
    assert!(matches!(
        single[4].final_fit,
        FinalFitChoice::SingleCoils { .. }
    ));
    assert!(matches!(
        single[2].final_fit,
        FinalFitChoice::AllResponses { .. }
    ));
}

#[test]
fn fit_rows_say_the_choice_and_the_tilt() {
    // fit.tsv's rows (`calibrate --fit-output`): the final fit's responses and the test's p, and the
    // designed excitations' tilt, here 5° fitted as such.
    let (_, tilted, auto) = with_the_tilt(600, 3, FinalFit::AllResponses);
    let col = |name: &str| {
        coilcal::schema::FIT_COLUMNS
            .iter()
            .position(|h| *h == name)
            .expect("a column")
    };
    for r in &tilted {
        let row = r.fit_row();
        assert_eq!(row.len(), coilcal::schema::FIT_COLUMNS.len());
        assert_eq!(row[col("channel")], r.channel);
        assert_eq!(row[col("final_fit")], "all");
        assert_eq!(row[col("tilt")], "fitted");
        let angle: f64 = row[col("tilt_angle")].parse().unwrap();
        assert!((angle.to_degrees() - 5.0).abs() < 0.05, "{row:?}");
        // Without --tilt-gain, t ⊥ the plain fit's g: along the tilted fit's g, a trace.
        let gain: f64 = row[col("tilt_gain")].parse().unwrap();
        assert!(gain.abs() < 1e-2, "{row:?}");
        assert_eq!(row[col("reason")], "asked for");
    }
    for r in &auto {
        let row = r.fit_row();
        assert_eq!(row[col("final_fit")], "single-coils");
        assert!(row[col("final_fit_p")].parse::<f64>().unwrap() < 1e-3);
        assert_eq!(row[col("tilt")], "-");
        assert_eq!(row[col("tilt_x")], "n/a");
        assert!(row[col("reason")].contains("disagree"), "{row:?}");
    }
}
