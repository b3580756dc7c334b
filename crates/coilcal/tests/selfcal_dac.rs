//! Self-calibration's sd on the paper's simulated lab with its drive DAC
//! (`calibrate::selfcal`, module doc "Uncertainty", the excitations' currents): the designed
//! excitations' coil currents are quantized, an error common to every channel of an excitation
//! that neither the noise nor the truncation term models. Counted as a known term
//! (`SelfCalParams::current_sd`, at the size of the lab's DAC error), fitted together with the
//! truncation term, the RMS z-scores against the truth are 1.1-1.4 with 8 and 16 references;
//! without it the residual it leaves inflates every sd. With Gaussian current errors of known sd,
//! the term's own model, they are near 1.

use coilcal::calibrate::selfcal::{self, Reference, SelfCalParams, SelfCalibration, SelfStart};
use coilcal::calibrate::{self, ChannelResult};
use coilcal_sim::acceptance::{dac_error_rms, designed_lab};
use coilcal_sim::lab::{self, sensor_infos, TrueChannel};
use coilcal_sim::paper::PaperConfig;

/// Sums of squared z-scores (position per axis component, angle, gain) and their counts over the
/// fitted channels with an estimate.
fn z_sums(
    res: &[ChannelResult],
    truth: &[TrueChannel],
    fitted: &[usize],
    acc: &mut [(f64, usize); 3],
) {
    for &i in fitted {
        let (r, t) = (&res[i], &truth[i]);
        assert!(
            r.status.is_estimated(),
            "{}: {:?} {:?}",
            r.channel,
            r.status,
            r.message
        );
        for x in (r.position - t.position).iter() {
            acc[0].0 += (x / r.sd_pos).powi(2);
            acc[0].1 += 1;
        }
        acc[1].0 += (r.axis().angle(&t.axis) / r.sd_angle).powi(2);
        acc[1].1 += 1;
        acc[2].0 += ((r.gain() / t.gain - 1.0) / r.sd_gain).powi(2);
        acc[2].1 += 1;
    }
}

fn rms(acc: &[(f64, usize); 3]) -> [f64; 3] {
    acc.map(|(s, n)| (s / n.max(1) as f64).sqrt())
}

/// The paper lab of `seed`: its 48 OPM channels' responses to the single coils and to the l = 1, 2
/// designs of its mapped model (lmax 5), self-calibrated at lmax 4 from that model with 2 × `cells`
/// reference channels (`cells` cells spread over the array), the B_x and B_y sessions each in a
/// single-coil and a designed run with per-coil drift, with each of `variants` (tail degrees,
/// whether the designed currents' sd is counted at the size of the lab's DAC error). Returns the
/// fits, the truth, the fitted channels and the sd.
fn paper_lab(
    seed: u64,
    cells: usize,
    variants: &[(usize, bool)],
) -> (Vec<SelfCalibration>, Vec<TrueChannel>, Vec<usize>, f64) {
    let config = PaperConfig {
        seed,
        ..Default::default()
    };
    let (lab, mapped, exc) = designed_lab(&config, 5).unwrap();
    let truth = lab.opm.clone();
    let resp = lab.opm_responses(Some(&exc)).unwrap();
    let a = calibrate::assemble(&mapped, &resp, Some(&exc), Some(&sensor_infos(&truth))).unwrap();
    let (refs, fitted) = lab::reference_cells(&truth, cells);
    let sessions = calibrate::session_indices(&lab.opm_sessions()).0;
    let sd = dac_error_rms(&lab, &exc, lab.config.opm.drive_peak).unwrap();
    let fits = variants
        .iter()
        .map(|&(tail_degrees, counted)| {
            selfcal::self_calibrate(
                &mapped.coils,
                &a.excitations,
                &a.channels,
                &refs,
                SelfStart::Prior(&mapped),
                &SelfCalParams {
                    lmax: 4,
                    sessions: sessions.clone(),
                    separate_runs: true,
                    tail_degrees,
                    current_sd: if counted {
                        selfcal::designed_current_sd(&a.excitations, sd)
                    } else {
                        Vec::new()
                    },
                    // The sd's honesty over seeds is measured here, not the references'.
                    reference_check: None,
                    // The current errors as a known error of the sd (their term), not unknowns.
                    fit_designed_currents: false,
                    ..Default::default()
                },
            )
            .unwrap()
        })
        .collect();
    (fits, truth, fitted, sd)
}

/// Over 8 seeds (one realisation of the DAC's errors each, so one seed alone scatters: RMS z
/// 0.5-2.5 per seed), with 16 references: with the current term and the truncation's fitted
/// together the RMS z of position, angle and gain are 1.14, 1.09, 1.20 (asserted within 0.7-1.5);
/// the current term alone, the truncation dropped (no tail degrees: the rule before the joint
/// estimate), gives 1.62, 1.65, 1.83, which the same bound refuses; without the current term the
/// residual it leaves is taken as truncation and the sd are too large (0.34, 0.30, 0.36; asserted
/// below 0.8). The estimates are the same, and the current errors explain most of the residual.
/// With 8 references the joint sd give 1.21, 1.40, 1.25 (asserted within 0.7-1.5 too).
#[test]
#[ignore = "acceptance run (minutes in a debug build): scripts/test-slow.sh, which CI runs"]
fn the_designed_currents_dac_error_is_counted_in_the_sd() {
    let mut acc = [[(0.0, 0); 3]; 4];
    for seed in 2022..2030 {
        let (fits, truth, fitted, sd) = paper_lab(seed, 8, &[(3, true), (0, true), (3, false)]);
        // The DAC's error: 0.5-2 µA in currents of 0.1-7 mA driven at 1/25 of excitations.tsv's.
        assert!((1e-5..1e-4).contains(&sd), "seed {seed}: sd {sd:e} A");
        let (w, o) = (&fits[0], &fits[2]);
        for f in &fits {
            assert!(f.report.converged, "seed {seed}");
        }
        for f in &fits[1..] {
            for (a, b) in w.results.iter().zip(&f.results) {
                assert_eq!(
                    a.position, b.position,
                    "{}: the sd's terms moved the estimate",
                    a.channel
                );
                assert_eq!(a.gain_vector, b.gain_vector, "{}", a.channel);
            }
        }
        assert_eq!(o.report.current_error_share, 0.0);
        assert!(
            w.report.current_error_share > 0.2,
            "seed {seed}: {:?}",
            w.report
        );
        for (f, a) in fits.iter().zip(acc.iter_mut()) {
            z_sums(&f.results, &truth, &fitted, a);
        }
        let (eight, truth, fitted, _) = paper_lab(seed, 4, &[(3, true)]);
        z_sums(&eight[0].results, &truth, &fitted, &mut acc[3]);
    }
    let [joint, alone, without, eight] = acc.map(|a| rms(&a));
    eprintln!(
        "RMS z position, angle, gain, 16 references: joint {joint:.2?}, the current term alone \
         {alone:.2?}, without it {without:.2?}; 8 references, joint {eight:.2?}"
    );
    for z in joint.iter().chain(&eight) {
        assert!(
            (0.7..=1.5).contains(z),
            "joint: 16 references {joint:?}, 8 references {eight:?}"
        );
    }
    assert!(
        alone.iter().any(|z| !(0.7..=1.5).contains(z)),
        "the current term alone should miss the bound: {alone:?}"
    );
    for z in without {
        assert!(
            z < 0.8,
            "without the current term the sd should be too large: {without:?}"
        );
    }
}

/// The term's own model exactly: coil fields of degree ≤ 3 fitted at lmax 3 (no truncation), 12
/// single coils and 6 designed patterns whose currents were off by independent Gaussian errors of
/// a known sd (the same for every channel of a pattern), far above the noise. Over 3 seeds the RMS
/// z-scores are near 1 with the term (1.03, 1.12, 1.10; per seed 0.9-1.3, the residual 0.74-1.39
/// times its expectation); without it the residual is taken as omitted fields and the sd are
/// hundreds of times too large. A table of the wrong shape, or a negative sd, is refused.
#[test]
fn gaussian_current_errors_of_known_sd_give_honest_sd() {
    use coilcal::calibrate::{Channel, Excitation};
    use coilcal::Error;
    use coilcal_sim::lab::{model_channels, random_channels, rng, synthetic_model};
    use rand::Rng;
    let (mut with, mut without) = ([(0.0, 0); 3], [(0.0, 0); 3]);
    let sd = 2e-3;
    let noise = 1e-12;
    for seed in 0..3u64 {
        let model = synthetic_model(12, 3, 400 + seed).unwrap();
        let mut exc = Excitation::single_coils(&model);
        let mut r = rng(500 + seed);
        let mut normal = || -> f64 { r.sample(rand_distr::StandardNormal) };
        let mut flowed = exc.clone();
        for p in 0..6 {
            let given: Vec<f64> = (0..12).map(|_| 0.5 * normal()).collect();
            let actual: Vec<f64> = given.iter().map(|i| i + sd * normal()).collect();
            let name = format!("pattern{p}");
            exc.push(Excitation::from_currents(&model, &name, &given));
            flowed.push(Excitation::from_currents(&model, &name, &actual));
        }
        let truth = random_channels(80, 2, &model.origin, 0.08, 2.7e9, 600 + seed);
        let mut chans: Vec<Channel> = model_channels(&model, &flowed, &truth, noise, 700 + seed);
        for (c, t) in chans.iter_mut().zip(&truth) {
            for x in c.responses.iter_mut() {
                x.sd = Some(noise * t.gain);
            }
        }
        let ref_idx = [0, 1, 2, 3, 4, 5, 6, 7];
        let refs: Vec<Option<Reference>> = truth
            .iter()
            .enumerate()
            .map(|(i, t)| {
                ref_idx.contains(&i).then_some(Reference {
                    position: t.position,
                    axis: t.axis,
                    gain: t.gain,
                })
            })
            .collect();
        let fitted: Vec<usize> = (8..truth.len()).collect();
        let run = |current_sd: Vec<Vec<f64>>| {
            selfcal::self_calibrate(
                &model.coils,
                &exc,
                &chans,
                &refs,
                SelfStart::Prior(&model),
                &SelfCalParams {
                    lmax: 3,
                    current_sd,
                    reference_check: None,
                    // The term's own model: the errors as a known error of the sd.
                    fit_designed_currents: false,
                    ..Default::default()
                },
            )
        };
        let w = run(selfcal::designed_current_sd(&exc, sd)).unwrap();
        let o = run(Vec::new()).unwrap();
        assert!(w.report.converged, "seed {seed}");
        // The current errors are nearly all of the residual (the noise is 1/1000 of them).
        assert!(
            w.report.current_error_share > 0.5,
            "seed {seed}: {:?}",
            w.report
        );
        z_sums(&w.results, &truth, &fitted, &mut with);
        z_sums(&o.results, &truth, &fitted, &mut without);
        if seed == 0 {
            let e = run(vec![vec![sd; 12]; 3]).unwrap_err();
            assert!(matches!(e, Error::Inconsistent(_)), "{e}");
            let mut neg = selfcal::designed_current_sd(&exc, sd);
            neg[14][0] = -1.0;
            let e = run(neg).unwrap_err();
            assert!(matches!(e, Error::InvalidOption(_)), "{e}");
        }
    }
    let (zw, zo) = (rms(&with), rms(&without));
    eprintln!("RMS z position, angle, gain: with the current term {zw:.2?}, without {zo:.2?}");
    for z in zw {
        assert!((0.7..1.4).contains(&z), "with the current term: {zw:?}");
    }
    assert!(
        zo.iter().all(|z| *z < 0.1),
        "without the term the sd should be far too large: {zo:?} against {zw:?}"
    );
}
