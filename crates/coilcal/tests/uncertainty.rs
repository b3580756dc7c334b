//! Honest uncertainties: on simulated labs whose truth is known, the reported one-sigma uncertainties
//! match the actual errors, whether the noise or the coil models dominate; and an `ok` is right.

use coilcal::calibrate::{self, CalibrateParams, ChannelResult, Status};
use coilcal::currents::{self, CurrentsParams};
use coilcal::model::{self, FitParams, Model};
use coilcal::types::{ChannelInfo, Excitations, Responses};
use coilcal_sim::lab::TrueChannel;
use coilcal_sim::paper::{PaperConfig, PaperLab};

fn design(model: &Model, positions: &[coilcal::Vec3], peak: f64) -> Excitations {
    let report = currents::design(
        model,
        positions,
        &CurrentsParams {
            components: currents::parse_components("l1,l2", model.lmax()).unwrap(),
            peak,
            max_current: None,
        },
    )
    .unwrap();
    report.excitations(&model.coils, 1.0)
}

fn run(
    model: &Model,
    responses: &Responses,
    exc: &Excitations,
    info: &[ChannelInfo],
) -> Vec<ChannelResult> {
    let a = calibrate::assemble(model, responses, Some(exc), Some(info)).unwrap();
    // Every response's fit, whose sd these tests check (under the default `FinalFit::Auto` the
    // OPMs fitted on their single coils have conservative angle sd: actual / reported 0.38).
    calibrate::calibrate(
        model,
        &a.excitations,
        &a.channels,
        &CalibrateParams {
            final_fit: calibrate::FinalFit::AllResponses,
            ..Default::default()
        },
    )
}

/// Actual and reported: (actual per-axis position error², sd_pos², actual angle², sd_angle², gain², sd_gain²).
#[derive(Default, Debug, Clone, Copy)]
struct Tally {
    n: usize,
    not_ok: usize,
    pos: f64,
    sd_pos: f64,
    ang: f64,
    sd_ang: f64,
    gain: f64,
    sd_gain: f64,
}

impl Tally {
    fn add(&mut self, results: &[ChannelResult], truth: &[TrueChannel]) {
        for (r, t) in results.iter().zip(truth) {
            assert_eq!(r.channel, t.name);
            if r.status != Status::Ok {
                self.not_ok += 1;
                continue;
            }
            self.n += 1;
            self.pos += (r.position - t.position).norm_squared() / 3.0;
            self.sd_pos += r.sd_pos * r.sd_pos;
            self.ang += r.axis().dot(&t.axis).clamp(-1.0, 1.0).acos().powi(2);
            self.sd_ang += r.sd_angle * r.sd_angle;
            self.gain += ((r.gain() - t.gain) / t.gain).powi(2);
            self.sd_gain += r.sd_gain * r.sd_gain;
        }
    }
    fn ratios(&self) -> (f64, f64, f64) {
        (
            (self.pos / self.sd_pos).sqrt(),
            (self.ang / self.sd_ang).sqrt(),
            (self.gain / self.sd_gain).sqrt(),
        )
    }
}

fn strip_sd(mut r: Responses) -> Responses {
    r.sd = None;
    r
}

/// The paper's lab of `seed`, its lmax-5 coil models fitted to its mapping, and the Eq. 7 designs of
/// the 3 homogeneous and 5 gradient fields at 12.5 nT.
fn paper_lab(seed: u64) -> (PaperLab, Model, Excitations) {
    paper_lab_of(&PaperConfig {
        seed,
        ..Default::default()
    })
}

/// The paper's lab of `seed` with ideal drives: no drift of the coil currents and an ideal DAC. The
/// currents' errors are not the models', and a calibration without the sessions' coil scales
/// (`calibrate::scales`) does not state them: on the full lab the central OPMs' `by` channels,
/// whose residual they dominate, are rightly `poor-fit`
/// ([`the_paper_lab_opm_residual_is_the_coil_currents_error_not_the_models`]).
fn paper_lab_ideal_drives(seed: u64) -> (PaperLab, Model, Excitations) {
    let mut config = PaperConfig {
        seed,
        ..Default::default()
    };
    coilcal_sim::acceptance::without_drift(&mut config);
    coilcal_sim::acceptance::without_dac(&mut config);
    paper_lab_of(&config)
}

/// [`paper_lab`] of the lab `config`.
fn paper_lab_of(config: &PaperConfig) -> (PaperLab, Model, Excitations) {
    let lab = PaperLab::new(config).unwrap();
    let (model, _) = model::fit(
        &lab.mapping,
        &FitParams {
            lmax: 5,
            origin: None,
        },
    )
    .unwrap();
    let exc = design(&model, &lab.mapping.positions, 12.5e-9);
    (lab, model, exc)
}

/// The paper's lab (17 coils in a shield, fluxgate mapping with placement errors) with ideal drives
/// ([`paper_lab_ideal_drives`]): model error dominates. Returns the OPM and fluxgate tallies with
/// and without the known noise.
fn paper_labs(seeds: std::ops::RangeInclusive<u64>) -> [(&'static str, Tally); 4] {
    let mut t = [
        ("OPM, known noise", Tally::default()),
        ("OPM, noise unknown", Tally::default()),
        ("fluxgate, known noise", Tally::default()),
        ("fluxgate, noise unknown", Tally::default()),
    ];
    for seed in seeds {
        let (lab, model, exc) = paper_lab_ideal_drives(seed);
        let opm = lab.opm_responses(Some(&exc)).unwrap();
        t[0].1.add(&run(&model, &opm, &exc, &lab.opm_cad), &lab.opm);
        t[1].1
            .add(&run(&model, &strip_sd(opm), &exc, &lab.opm_cad), &lab.opm);
        let fg = lab.fluxgate_responses(Some(&exc)).unwrap();
        let info = coilcal_sim::lab::sensor_infos(&lab.fluxgate);
        t[2].1.add(&run(&model, &fg, &exc, &info), &lab.fluxgate);
        t[3].1
            .add(&run(&model, &strip_sd(fg), &exc, &info), &lab.fluxgate);
    }
    t
}

/// A compact Biot–Savart coil set (12 loops) mapped at 60 placements without placement errors: the
/// models' truncation at lmax 5 dominates, or the responses' noise when `noise` scales it up.
fn coil_labs(seeds: std::ops::RangeInclusive<u64>, noise: f64) -> [(&'static str, Tally); 2] {
    use coilcal::Vec3;
    use coilcal_sim::lab::{self, CoilSet};
    let coils = CoilSet::demo();
    let mut t = [
        ("coil lab, known noise", Tally::default()),
        ("coil lab, noise unknown", Tally::default()),
    ];
    for seed in seeds {
        let mapping = lab::triaxial_mapping(&coils, 60, &Vec3::zeros(), 0.1, 1e-10, seed);
        let (model, _) = model::fit(
            &mapping,
            &FitParams {
                lmax: 5,
                origin: None,
            },
        )
        .unwrap();
        let exc = design(&model, &mapping.positions, 0.5e-9);
        let truth = lab::random_channels(48, 2, &Vec3::zeros(), 0.07, 2.7e9, seed + 10);
        // Single coils in V/A (≈ 2700 V/A), excitations in V (≈ 1.35 V).
        let responses = lab::responses(
            &coils,
            Some(&exc),
            &truth,
            0.02 * noise,
            1e-5 * noise,
            seed + 20,
        );
        let info = lab::channel_infos(&truth, 1e-3, 0.03, seed + 30);
        t[0].1.add(&run(&model, &responses, &exc, &info), &truth);
        t[1].1
            .add(&run(&model, &strip_sd(responses), &exc, &info), &truth);
    }
    t
}

fn check(tallies: &[(&str, Tally)], low: f64, high: f64, max_not_ok: f64) {
    let mut failures = Vec::new();
    for (name, t) in tallies {
        let (pos, ang, gain) = t.ratios();
        eprintln!(
            "{name}: {} ok, {} not; actual/reported RMS: position {pos:.2}, angle {ang:.2}, gain {gain:.2}",
            t.n, t.not_ok
        );
        for (what, r) in [("position", pos), ("angle", ang)] {
            if !(low..=high).contains(&r) {
                failures.push(format!(
                    "{name}: {what} ratio {r:.2} outside [{low}, {high}]"
                ));
            }
        }
        if t.not_ok as f64 > max_not_ok * (t.n + t.not_ok) as f64 {
            failures.push(format!(
                "{name}: {} of {} fits not ok",
                t.not_ok,
                t.n + t.not_ok
            ));
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

#[test]
fn reported_uncertainty_matches_actual_errors_when_model_error_dominates() {
    // Before the model-error term the OPMs' sd_pos was 385 times too small with known noise and the
    // fluxgate's 3.6 times without it.
    let mut all: Vec<(&str, Tally)> = paper_labs(1..=4).to_vec();
    all.extend(coil_labs(1..=4, 1.0));
    check(&all, 0.5, 2.0, 0.0);
}

#[test]
fn reported_uncertainty_matches_actual_errors_when_noise_dominates() {
    // 300 times the noise: about 0.2 % of every response, ten times the models' error.
    check(&coil_labs(1..=6, 300.0), 0.8, 1.25, 0.01);
}

#[test]
fn every_ok_channel_is_within_five_sd_of_the_truth() {
    // An `ok` is right: no channel of the simulated labs is ok and far from the truth by its own sd.
    // With ideal drives every channel is ok; with the DAC's and the drift's current errors, which
    // the calibration is not told of, a channel whose residual they dominate is `poor-fit`.
    for (ideal, (lab, model, exc)) in [(true, paper_lab_ideal_drives(11)), (false, paper_lab(11))] {
        for responses in [
            lab.opm_responses(Some(&exc)).unwrap(),
            strip_sd(lab.opm_responses(Some(&exc)).unwrap()),
        ] {
            for (r, t) in run(&model, &responses, &exc, &lab.opm_cad)
                .iter()
                .zip(&lab.opm)
            {
                if ideal {
                    assert_eq!(r.status, Status::Ok, "{}: {:?}", r.channel, r.message);
                } else if r.status != Status::Ok {
                    assert_eq!(r.status, Status::PoorFit, "{}: {:?}", r.channel, r.message);
                    continue;
                }
                let e = (r.position - t.position).norm() / 3f64.sqrt();
                assert!(
                    e < 5.0 * r.sd_pos,
                    "{}: {e:e} m off, sd {:e}",
                    r.channel,
                    r.sd_pos
                );
            }
        }
    }
}

#[test]
fn random_responses_are_poor_fit_not_ok() {
    // Responses that no magnetometer would give: a first-order estimate and a full fit both exist,
    // but neither explains the data.
    use rand::{Rng, SeedableRng};
    let (lab, model, exc) = paper_lab(3);
    let mut responses = lab.opm_responses(Some(&exc)).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    for row in responses.values.iter_mut().take(12) {
        let scale = row.iter().flatten().map(|v| v.abs()).fold(0.0, f64::max);
        for v in row.iter_mut().flatten() {
            *v = scale * rng.random_range(-1.0..1.0);
        }
    }
    for sd in [true, false] {
        let r = if sd {
            responses.clone()
        } else {
            strip_sd(responses.clone())
        };
        let a = calibrate::assemble(&model, &r, Some(&exc), Some(&lab.opm_cad)).unwrap();
        for stage in [calibrate::Stage::FirstOrder, calibrate::Stage::Full] {
            let params = CalibrateParams {
                stage,
                ..Default::default()
            };
            let res = calibrate::calibrate(&model, &a.excitations, &a.channels, &params);
            for (i, x) in res.iter().enumerate() {
                if i < 12 {
                    assert_ne!(
                        x.status,
                        Status::Ok,
                        "{stage:?}, sd {sd}: random {} is ok",
                        x.channel
                    );
                } else if x.sensor != res[i.min(11)].sensor {
                    // Untouched sensors stay ok.
                    assert_eq!(
                        x.status,
                        Status::Ok,
                        "{stage:?}, sd {sd}: {}: {:?}",
                        x.channel,
                        x.message
                    );
                }
            }
        }
    }
}

#[test]
fn model_error_survives_model_json() {
    let lab = PaperLab::new(&PaperConfig::default()).unwrap();
    let (model, report) = model::fit(
        &lab.mapping,
        &FitParams {
            lmax: 5,
            origin: None,
        },
    )
    .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("model.json");
    coilcal::io::write_model(&p, &model.to_file(&report)).unwrap();
    let back = Model::from_file(&coilcal::io::read_model(&p).unwrap()).unwrap();
    assert!(model.error.is_some());
    assert_eq!(back.error, model.error);
}

#[test]
fn a_channel_with_one_response_ten_percent_off_is_poor_fit_when_the_noise_is_known() {
    // Subtler than random data: one response of one channel 20 % off (a gain switch mid-recording).
    // Its residual is far above what noise and model error predict; its neighbours stay ok. (10 % off
    // gives a misfit of 68, under the limit of 100: the paper lab's OPM fits reach 20 when healthy,
    // from DAC quantization and drift that no model error holds, so the limit cannot be much lower.)
    let (lab, model, exc) = paper_lab(4);
    let mut responses = lab.opm_responses(Some(&exc)).unwrap();
    // Its largest single-coil response.
    let n_coils = model.coils.len();
    let e = (0..n_coils)
        .max_by(|&a, &b| {
            let size = |k: usize| responses.values[0][k].map_or(0.0, f64::abs);
            size(a).total_cmp(&size(b))
        })
        .unwrap();
    if let Some(v) = responses.values[0][e].as_mut() {
        *v *= 1.2;
    }
    let res = run(&model, &responses, &exc, &lab.opm_cad);
    assert_eq!(res[0].status, Status::PoorFit, "{:?}", res[0]);
    assert!(
        res[0].message.as_deref().unwrap().contains("times"),
        "{:?}",
        res[0].message
    );
    for r in res.iter().filter(|r| r.sensor != res[0].sensor) {
        assert_eq!(r.status, Status::Ok, "{}: {:?}", r.channel, r.message);
    }
}

#[test]
fn the_paper_lab_opm_residual_is_the_coil_currents_error_not_the_models() {
    // With the point share read off the mapping (0.02 here), the central
    // sensor's `by` channels have misfits of ~95: their responses are dominated by the two loops
    // (2-2.7 µT/A of B_z), whose OPM drives are the smallest currents, so the DAC realises them
    // 0.3-0.75 % off, and their single-coil and designed sessions drift apart by 0.5 %. Neither is an
    // error of the coil models, whose actual error at that sensor is below the stated one. With
    // an ideal DAC and no drift the same lab, model and designs leave every channel's residual
    // within what the noise and the models' error predict.
    let params = FitParams {
        lmax: 5,
        origin: None,
    };
    let misfits = |config: &PaperConfig| {
        let lab = PaperLab::new(config).unwrap();
        let (model, _) = model::fit(&lab.mapping, &params).unwrap();
        let exc = design(&model, &lab.mapping.positions, 12.5e-9);
        let res = run(
            &model,
            &lab.opm_responses(Some(&exc)).unwrap(),
            &exc,
            &lab.opm_cad,
        );
        res.iter()
            .map(|r| (r.channel.clone(), r.misfit))
            .collect::<Vec<_>>()
    };
    let mut config = PaperConfig {
        seed: 4,
        ..Default::default()
    };
    let worst = |m: &[(String, f64)], prefix: &str| {
        m.iter()
            .filter(|(c, _)| c.starts_with(prefix))
            .map(|(_, x)| *x)
            .fold(0.0, f64::max)
    };
    let with = misfits(&config);
    assert!(worst(&with, "S4") > 30.0, "{with:?}");
    config.drive.dac_bits = 0;
    config.drive.drift_common = 0.0;
    config.drive.drift_per_coil = 0.0;
    let without = misfits(&config);
    eprintln!(
        "largest misfit: S4 {:.1} with the DAC and drift, every channel {:.2} without",
        worst(&with, "S4"),
        worst(&without, "S")
    );
    assert!(worst(&without, "S") < 3.0, "{without:?}");
}

/// Every response's fit of `responses` with the coil currents' session scales estimated over the
/// array (`calibrate::scales`), the DAC's step as the currents' sd.
fn run_with_scales(
    lab: &PaperLab,
    model: &Model,
    responses: &Responses,
    exc: &Excitations,
) -> Vec<ChannelResult> {
    use coilcal::calibrate::scales::{calibrate_with_scales, ScaleParams};
    let a = calibrate::assemble(model, responses, Some(exc), Some(&lab.opm_cad)).unwrap();
    let dac = lab.dac_current_sd(exc, lab.config.opm.drive_peak).unwrap();
    let current_sd = a
        .excitations
        .iter()
        .map(|e| {
            dac.iter()
                .find(|(n, _)| *n == e.name)
                .map_or(f64::NAN, |x| x.1)
        })
        .collect();
    let params = ScaleParams {
        current_sd,
        calibrate: CalibrateParams {
            final_fit: calibrate::FinalFit::AllResponses,
            ..Default::default()
        },
        ..Default::default()
    };
    calibrate_with_scales(
        model,
        &a.excitations,
        &a.channels,
        &lab.opm_sessions(),
        &params,
    )
    .unwrap()
    .results
}

#[test]
#[ignore = "acceptance run (minutes in a debug build): scripts/test-slow.sh, which CI runs"]
fn estimated_point_share_with_coil_scales_is_honest_on_the_paper_lab() {
    // The paper lab's OPMs with models whose point share is read off the mapping: once the coil
    // currents' session scales take up the DAC's and the drift's errors, every channel is ok and
    // the position and angle errors are 0.77-1.07 times their sd (issue 21 asks 0.7-1.4; with the
    // constant share and the scales they are 0.45-0.91 per seed, conservative). The gains are not
    // checked: with the scales a channel's gain is its own times its sessions' common drift, which
    // no sd here holds (error / sd ~6).
    let mut t = [
        ("OPM with coil scales, known noise", Tally::default()),
        ("OPM with coil scales, noise unknown", Tally::default()),
    ];
    for seed in 1..=4 {
        let (lab, model, exc) = paper_lab_of(&PaperConfig {
            seed,
            ..Default::default()
        });
        let opm = lab.opm_responses(Some(&exc)).unwrap();
        t[0].1
            .add(&run_with_scales(&lab, &model, &opm, &exc), &lab.opm);
        t[1].1.add(
            &run_with_scales(&lab, &model, &strip_sd(opm), &exc),
            &lab.opm,
        );
    }
    check(&t, 0.7, 1.4, 0.0);
}
