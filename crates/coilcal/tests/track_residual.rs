//! The residual test of `coilcal::track` (`poor-fit`): each sensor's window residual against the
//! lock-in's standard errors and the coil models' error allowance, at a false-alarm probability.
//!
//! Against truth: on windows whose responses hold only the noise their standard errors say (and,
//! where the models' error is given, a model error drawn from the law the allowance states), a good
//! sensor is flagged in the nominal share of its windows, in quiet and in noisy windows alike, and
//! the positions of the `ok` sensors are within their reported sd; a dead coil flags every sensor,
//! a lost response its own; a sensor that slips by several mm mid-recording leaves every other
//! sensor's results unchanged and is tracked to its new place (but is not flagged: see that test).

use coilcal::calibrate::Status;
use coilcal::model::Model;
use coilcal::track::{self, Amplitudes, Session, Step, TrackParams, Tracker, Update, Windowing};
use coilcal::Vec3;
use coilcal_sim::lab::{self, TrueChannel};
use coilcal_sim::paper::{PaperConfig, PaperLab};
use coilcal_sim::recording::{synthesize, Source};
use coilcal_sim::tracking::{model_amplitudes, model_responses, pointwise_error, start_channels};
use rand::Rng;

struct Tally {
    /// Sensor-windows tested and flagged `poor-fit`.
    tested: usize,
    flagged: usize,
    /// |e|²/sd² of the `ok` sensors.
    z2: Vec<f64>,
    /// Sensor-windows whose relative residual exceeds the old 0.2 rule.
    above_rel: usize,
    /// Sensor-windows not tested: the estimate went outside the model or did not converge.
    lost: usize,
    /// Per window, the allowance scale the array set.
    scales: Vec<f64>,
}

/// `windows` windows of a static array from `model` itself with relative noise `rel`, plus (when
/// `error_sd` > 0) a model error of that sd (T/A per field component) drawn anew per window; the
/// tracker's model states `stated_sd` as its error.
#[allow(clippy::too_many_arguments)]
fn run(
    model: &Model,
    truth: &[TrueChannel],
    update: Update,
    rel: f64,
    error_sd: f64,
    stated_sd: f64,
    windows: usize,
    alpha: f64,
    seed: u64,
) -> Tally {
    let mut model = model.clone();
    model.error = Some(pointwise_error(&model, stated_sd));
    let start = start_channels(truth);
    let params = TrackParams {
        update,
        false_alarm: alpha,
        ..Default::default()
    };
    let mut tracker = Tracker::new(&model, &start, params).unwrap();
    let mut rng = lab::rng(seed);
    let mut out = Tally {
        tested: 0,
        flagged: 0,
        z2: Vec::new(),
        above_rel: 0,
        lost: 0,
        scales: Vec::new(),
    };
    let nc = model.coils.len();
    for k in 1..=windows {
        let mut amp = model_amplitudes(&model, truth, rel, &mut rng);
        if error_sd > 0.0 {
            // One δB_e per sensor and coil, seen by each of its channels along its axis.
            for i in (0..truth.len()).step_by(2) {
                for e in 0..nc {
                    let db = Vec3::from_fn(|_, _| rng.sample::<f64, _>(rand_distr::StandardNormal))
                        * error_sd;
                    for j in [i, i + 1] {
                        amp.values[(j, e)] += truth[j].gain * truth[j].axis.dot(&db);
                    }
                }
            }
        }
        let step = tracker.update(k as f64 * 0.1, &amp).unwrap();
        out.scales.push(step.allowance_scale);
        for (i, c) in step.channels.iter().enumerate().step_by(2) {
            if matches!(c.status, Status::OutsideModel | Status::NotConverged) {
                out.lost += 1;
                continue;
            }
            assert!(!c.misfit.is_nan(), "every sensor is tested");
            out.tested += 1;
            out.above_rel += usize::from(c.rel_residual > 0.2);
            match c.status {
                Status::PoorFit => out.flagged += 1,
                Status::Ok => {
                    let e = (c.position - truth[i].position).norm();
                    out.z2.push(e * e / (c.sd_pos * c.sd_pos));
                }
                s => panic!("sensor {i}: status {s:?}"),
            }
            // The two channels of a sensor are judged together.
            assert_eq!(step.channels[i + 1].status, c.status);
        }
    }
    out
}

fn lab_channels(seed: u64) -> (Model, Vec<TrueChannel>) {
    let model = lab::synthetic_model(17, 5, seed).unwrap();
    // 24 two-channel sensors within 6 cm of the origin.
    let truth = lab::random_channels(48, 2, &model.origin, 0.06, 1e9, seed + 1);
    (model, truth)
}

/// Binomial band: `count` of `n` at probability `p`, within 4 sd (or ±3 counts for rare events).
fn within_binomial(count: usize, n: usize, p: f64) -> bool {
    let mean = n as f64 * p;
    let sd = (n as f64 * p * (1.0 - p)).sqrt();
    (count as f64 - mean).abs() <= (4.0 * sd).max(3.0)
}

/// An exact model and white noise: at false-alarm probability 0.05 a good sensor is flagged in 5 %
/// of its windows (binomial band over 4 labs × 30 windows × 24 sensors; the array's allowance scale
/// is 1 here but for the median's sampling, which can only lower the rate a little), in quiet
/// windows (noise 1e-3 of the response) and in noisy ones (0.3: above calibrate's 20 %
/// relative-residual rule, which would flag most of them; there a few first-order estimates leave the
/// model's region and are not tested); at the default 0.001, almost never. The `ok` positions are
/// honest: mean |e|²/sd² is 3 (χ²₃) within 15 %.
#[test]
fn a_good_sensor_is_flagged_at_the_nominal_rate_in_quiet_and_noisy_windows() {
    for update in [Update::FirstOrder, Update::Lm] {
        for rel in [1e-3, 0.3] {
            let (mut tested, mut flagged, mut above, mut z2, mut lost) = (0, 0, 0, Vec::new(), 0);
            let (mut tested_default, mut flagged_default) = (0, 0);
            for seed in 0..4u64 {
                let (model, truth) = lab_channels(40 + seed);
                let t = run(&model, &truth, update, rel, 0.0, 0.0, 30, 0.05, seed);
                tested += t.tested;
                flagged += t.flagged;
                above += t.above_rel;
                lost += t.lost;
                z2.extend(t.z2);
                let d = run(&model, &truth, update, rel, 0.0, 0.0, 30, 1e-3, seed + 10);
                tested_default += d.tested;
                flagged_default += d.flagged;
            }
            let m = z2.iter().sum::<f64>() / z2.len() as f64 / 3.0;
            eprintln!(
                "{update:?}, noise {rel}: flagged {flagged}/{tested} at 0.05, {flagged_default}/{tested_default} \
                 at 0.001; relative residual above 0.2 in {above}; ok mean z²/3 {m:.3}; not tested {lost}"
            );
            assert!(
                lost * 50 <= tested,
                "{update:?}, noise {rel}: {lost} not tested"
            );
            assert!(
                within_binomial(flagged, tested, 0.05),
                "{update:?}, noise {rel}: {flagged} of {tested} flagged at 0.05"
            );
            assert!(
                within_binomial(flagged_default, tested_default, 1e-3),
                "{update:?}, noise {rel}: {flagged_default} of {tested_default} flagged at 0.001"
            );
            assert!(
                (0.85..1.15).contains(&m),
                "{update:?}, noise {rel}: mean z²/3 {m}"
            );
            if rel > 0.2 {
                // The old rule would have flagged most of these good sensors.
                assert!(above * 2 > tested, "{above} of {tested}");
            }
        }
    }
}

/// Responses with a model error 5 times the noise, drawn from the law the model's error estimate
/// states: with that allowance a good sensor is flagged at the nominal rate. A model that claims to
/// be exact leaves χ² about 1 + 5² = 26 times its prediction in every sensor: the array's allowance
/// scale finds that excess (so that the test does not flag the whole array), within a factor 1.5.
#[test]
fn the_model_error_allowance_keeps_the_false_alarm_rate_nominal() {
    let rel = 1e-3;
    let (mut tested, mut flagged, mut scales) = (0, 0, Vec::new());
    for seed in 0..4u64 {
        let (model, truth) = lab_channels(50 + seed);
        // The RMS field component per coil at the sensors, per ampere.
        let y = model_responses(&model, &truth);
        let rms_y = (y.iter().flatten().map(|v| v * v).sum::<f64>() / (y.len() * 17) as f64).sqrt();
        let s = 5.0 * rel * rms_y / 1e9;
        for update in [Update::FirstOrder, Update::Lm] {
            let t = run(&model, &truth, update, rel, s, s, 20, 0.05, seed);
            tested += t.tested;
            flagged += t.flagged;
            let x = run(&model, &truth, update, rel, s, 0.0, 5, 0.05, seed + 20);
            scales.extend(x.scales);
        }
    }
    let (lo, hi) = scales
        .iter()
        .fold((f64::INFINITY, 0.0f64), |(a, b), &k| (a.min(k), b.max(k)));
    eprintln!(
        "model error 5 × noise: flagged {flagged}/{tested} with the allowance; without it the array's scale is {lo:.1}..{hi:.1}"
    );
    assert!(
        within_binomial(flagged, tested, 0.05),
        "{flagged} of {tested} flagged at 0.05"
    );
    assert!(lo > 26.0 / 1.5 && hi < 26.0 * 1.5, "scales {lo}..{hi}");
}

// ------------------------------------------------------------------------------------ recordings

fn paper_lab() -> PaperLab {
    PaperLab::new(&PaperConfig {
        seed: 31,
        ..Default::default()
    })
    .unwrap()
}

fn fitted_model(lab: &PaperLab) -> Model {
    coilcal::model::fit(
        &lab.mapping,
        &coilcal::model::FitParams {
            lmax: 5,
            origin: None,
        },
    )
    .unwrap()
    .0
}

const DURATION: f64 = 8.0;
const WINDOW: f64 = 1.0;
const STEP: f64 = 0.25;

/// Tracks a static multiplexed recording of `channels` (the lab's OPMs, some perhaps moved) whose
/// drives are `drives` (`dead`: this coil's current is zero, as if broken, while the recording's
/// sidecar still says it is driven); the second half of the samples from `after` when given (the
/// same noise: a sensor that slips at half time).
fn track_recording(
    lab: &PaperLab,
    model: &Model,
    after: Option<&[TrueChannel]>,
    dead: Option<usize>,
    update: Update,
) -> Vec<Step> {
    let fs = lab.config.recording.sampling_frequency;
    let mut drives = lab.multiplexed_drives(DURATION, 7).unwrap();
    let n = (DURATION * fs).round() as usize;
    let noise = lab.config.recording.noise(lab.config.opm.noise);
    if let Some(e) = dead {
        if let Source::Currents(i) = &mut drives[e].source {
            i.iter_mut().for_each(|x| *x = 0.0);
        }
    }
    let synth = |channels: &[TrueChannel]| {
        synthesize(lab, channels, &drives, n, fs, &noise, None, 77, 1)
            .unwrap()
            .recording
    };
    let mut rec = synth(&lab.opm);
    if let Some(moved) = after {
        let later = synth(moved);
        let half = n / 2;
        rec.data
            .slice_mut(ndarray::s![.., half..])
            .assign(&later.data.slice(ndarray::s![.., half..]));
    }
    let driven = track::driven_model(model, &rec.excitations).unwrap();
    let mut session = Session::new(
        &driven,
        &start_channels(&lab.opm),
        &rec.channels,
        &rec.excitations,
        fs,
        Windowing {
            window: WINDOW,
            step: STEP,
            lockin: Default::default(),
        },
        TrackParams {
            update,
            ..Default::default()
        },
    )
    .unwrap();
    let mut steps = Vec::new();
    session
        .advance(rec.data.view(), 0, |s, _| steps.push(s.clone()))
        .unwrap();
    steps
}

/// A sensor that slips by 5 mm at half time: every other sensor's results are bitwise those of the
/// recording without the slip, the windows that hold the slip are `poor-fit`, and once the windows
/// are past the slip the sensor is tracked at its new place. The residual test alone does not flag
/// the windows holding the slip (with standard errors that large their residual is what they
/// predict); the channel's noise level against its baseline does (`poor-fit`). Both updates.
#[test]
fn a_sensor_that_slips_leaves_the_others_unchanged_and_is_tracked_to_its_new_place() {
    let lab = paper_lab();
    let model = fitted_model(&lab);
    for update in [Update::FirstOrder, Update::Lm] {
        let base = track_recording(&lab, &model, None, None, update);
        let ok_rate = base
            .iter()
            .flat_map(|s| &s.channels)
            .filter(|c| c.status == Status::Ok)
            .count() as f64
            / (base.len() * lab.opm.len()) as f64;
        // The sensor to slip: one that is ok in every window of the good recording.
        let sensor = (0..lab.opm.len())
            .step_by(2)
            .find(|&i| i > 10 && base.iter().all(|s| s.channels[i].status == Status::Ok))
            .expect("a sensor ok throughout");
        let name = &lab.opm[sensor].sensor;
        let shift = Vec3::new(5e-3, 0.0, 0.0);
        let moved: Vec<TrueChannel> = lab
            .opm
            .iter()
            .map(|c| TrueChannel {
                position: if c.sensor == *name {
                    c.position + shift
                } else {
                    c.position
                },
                ..c.clone()
            })
            .collect();
        let slipped = track_recording(&lab, &model, Some(&moved), None, update);
        assert_eq!(slipped.len(), base.len());
        let slip = DURATION / 2.0;
        let mut holding = (0, 0);
        for (b, s) in base.iter().zip(&slipped) {
            let (lo, hi) = (s.time - WINDOW / 2.0, s.time + WINDOW / 2.0);
            for (i, (cb, cs)) in b.channels.iter().zip(&s.channels).enumerate() {
                if lab.opm[i].sensor != *name {
                    assert_eq!(cb.status, cs.status, "channel {i} at {} s", s.time);
                    assert_eq!(cb.position, cs.position, "channel {i} at {} s", s.time);
                    continue;
                }
                if i != sensor {
                    continue;
                }
                // Windows with at least a tenth of their samples on either side of the slip.
                if lo + 0.1 * WINDOW < slip && slip < hi - 0.1 * WINDOW {
                    holding.0 += 1;
                    holding.1 += usize::from(cs.status == Status::PoorFit);
                    // The lock-in's standard errors take up the step, so the residual test passes;
                    // the noise level, several times the channel's baseline, flags it.
                    eprintln!(
                        "{update:?} at {} s: {:?}, noise ratio {:.2}, sd {:.2e} m against {:.2e} m",
                        s.time, cs.status, cs.noise_ratio, cs.sd_pos, cb.sd_pos
                    );
                    assert_eq!(cs.status, Status::PoorFit, "{update:?} at {} s", s.time);
                }
                // Two windows after the slip: tracked at the new place, within 0.5 mm.
                if lo > slip + 2.0 * STEP {
                    let target = b.channels[i].position + shift;
                    assert!(
                        (cs.position - target).norm() < 5e-4,
                        "{update:?} at {} s: {:.3} mm from the new place ({:?})",
                        s.time,
                        (cs.position - target).norm() * 1e3,
                        cs.status
                    );
                }
            }
        }
        eprintln!(
            "{update:?}: good recording ok {:.1} %; slipped sensor {name} flagged in {} of {} windows holding the slip",
            100.0 * ok_rate,
            holding.1,
            holding.0
        );
        assert!(holding.0 >= 2);
        assert!(ok_rate > 0.9, "{update:?}: good recording ok {ok_rate}");
    }
}

/// A coil that carries no current while the sidecar says it is driven: every sensor's window
/// residual fails the test, in every window (its response is missing from every channel).
#[test]
fn a_dead_coil_flags_every_sensor() {
    let lab = paper_lab();
    let model = fitted_model(&lab);
    let steps = track_recording(&lab, &model, None, Some(3), Update::Lm);
    let all = steps.len() * lab.opm.len();
    let poor = steps
        .iter()
        .flat_map(|s| &s.channels)
        .filter(|c| c.status == Status::PoorFit)
        .count();
    eprintln!("dead coil: poor-fit {poor} of {all} channel-windows");
    assert!(poor * 100 >= all * 95, "{poor} of {all}");
}

/// One response of one channel lost (zero) in an otherwise good window of an exact model: its
/// sensor fails the test beyond doubt, and no other sensor comes near failing (p > 1e-6).
#[test]
fn a_lost_response_fails_only_its_sensor() {
    let (mut model, truth) = lab_channels(60);
    model.error = Some(pointwise_error(&model, 0.0));
    let mut tracker =
        Tracker::new(&model, &start_channels(&truth), TrackParams::default()).unwrap();
    let mut rng = lab::rng(9);
    let mut amp: Amplitudes = model_amplitudes(&model, &truth, 1e-3, &mut rng);
    amp.values[(6, 4)] = 0.0;
    let step = tracker.update(0.1, &amp).unwrap();
    for (i, c) in step.channels.iter().enumerate() {
        if i / 2 == 3 {
            assert_eq!(c.status, Status::PoorFit, "channel {i}");
            assert!(c.p_value < 1e-12, "channel {i}: p {}", c.p_value);
        } else {
            assert!(c.p_value > 1e-6, "channel {i}: p {}", c.p_value);
        }
    }
}
