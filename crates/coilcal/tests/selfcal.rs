//! Array self-calibration (`calibrate::selfcal`): recovery of known channels and coil fields from
//! simulated responses, honest uncertainties, and the degenerate cases refused with the reason.

use coilcal::calibrate::selfcal::{self, Reference, SelfCalParams, SelfStart};
use coilcal::calibrate::{Channel, Excitation, Nominal, Status};
use coilcal::model::Model;
use coilcal::Error;
use coilcal_sim::lab::{
    channel_infos, model_channels, random_channels, synthetic_model, TrueChannel,
};

/// A lab whose coil fields are exactly degree ≤ `lmax` VSH: `sensors` two-channel sensors in a
/// ball of 8 cm, their responses to every coil with field noise `noise` (T).
fn lab(
    lmax: usize,
    coils: usize,
    sensors: usize,
    noise: f64,
) -> (Model, Vec<Excitation>, Vec<TrueChannel>, Vec<Channel>) {
    let model = synthetic_model(coils, lmax, 11).unwrap();
    let exc = Excitation::single_coils(&model);
    let truth = random_channels(2 * sensors, 2, &model.origin, 0.08, 2.7e9, 12);
    let mut chans = model_channels(&model, &exc, &truth, noise, 13);
    // Nominal geometry 2 mm / 2 degrees off.
    for (c, info) in chans
        .iter_mut()
        .zip(channel_infos(&truth, 2e-3, 2f64.to_radians(), 14))
    {
        c.nominal = Some(Nominal {
            position: info.nominal_position.unwrap(),
            axis: info.nominal_axis.unwrap(),
        });
    }
    (model, exc, truth, chans)
}

fn refs_of(truth: &[TrueChannel], which: &[usize]) -> Vec<Option<Reference>> {
    truth
        .iter()
        .enumerate()
        .map(|(i, t)| {
            which.contains(&i).then_some(Reference {
                position: t.position,
                axis: t.axis,
                gain: t.gain,
            })
        })
        .collect()
}

/// (RMS position error m, RMS angle rad, RMS relative gain error, RMS z of position per axis,
/// RMS z of angle, RMS z of gain) over the fitted (non-reference) `ok` channels.
fn errors(
    res: &[coilcal::calibrate::ChannelResult],
    truth: &[TrueChannel],
    refs: &[Option<Reference>],
) -> [f64; 6] {
    let mut s = [0.0; 6];
    let mut n = 0.0;
    for ((r, t), rf) in res.iter().zip(truth).zip(refs) {
        if rf.is_some() {
            continue;
        }
        // `unverified` where the references could not be checked against each other.
        assert!(
            matches!(r.status, Status::Ok | Status::Unverified),
            "{}: {:?}",
            r.channel,
            r.message
        );
        let dp = (r.position - t.position).norm();
        let da = r.axis().angle(&t.axis);
        let dg = r.gain() / t.gain - 1.0;
        s[0] += dp * dp;
        s[1] += da * da;
        s[2] += dg * dg;
        // sd_pos is per axis: |dp|² has expectation 3 sd².
        s[3] += dp * dp / (3.0 * r.sd_pos * r.sd_pos);
        // The angle error has two tangent components: E[da²] = sd_angle².
        s[4] += da * da / (r.sd_angle * r.sd_angle);
        s[5] += dg * dg / (r.sd_gain * r.sd_gain);
        n += 1.0;
    }
    s.map(|x| (x / n).sqrt())
}

#[test]
fn recovers_channels_and_fields_from_nominal_start_with_honest_sd() {
    let (model, exc, truth, chans) = lab(3, 12, 40, 1e-10);
    // Two sensors (four channels) as references.
    let refs = refs_of(&truth, &[0, 1, 2, 3]);
    let params = SelfCalParams {
        lmax: 3,
        ..Default::default()
    };
    let out = selfcal::self_calibrate(
        &model.coils,
        &exc,
        &chans,
        &refs,
        SelfStart::Nominal,
        &params,
    )
    .unwrap();
    let e = errors(&out.results, &truth, &refs);
    assert!(out.report.converged);
    // Two reference sensors cannot be checked against each other: the free channels are
    // `unverified`, with their estimates and sd.
    assert_eq!(out.report.references_consistent, None);
    for (r, rf) in out.results.iter().zip(&refs) {
        if rf.is_none() {
            assert_eq!(r.status, Status::Unverified, "{}", r.channel);
        }
    }
    // Field noise 1e-10 T against ~1e-6 T fields (1e-4 relative): tens of micrometres, far below
    // the 2 mm / 2 degree start (with four references, the gauge's uncertainty is in every channel's).
    assert!(e[0] < 1e-4, "position {} m", e[0]);
    assert!(e[1] < 1e-3, "angle {} rad", e[1]);
    assert!(e[2] < 1e-3, "gain {}", e[2]);
    for z in &e[3..] {
        assert!((0.5..2.0).contains(z), "z-scores {:?}", &e[3..]);
    }
    // The fields themselves: the estimated model predicts the true field inside the array.
    let mut worst: f64 = 0.0;
    for t in &truth {
        for (c, x) in exc.iter().enumerate() {
            let b = model.field(&x.beta, &t.position);
            let bh = out.model.field(
                &out.model
                    .coefficients
                    .column(c)
                    .iter()
                    .copied()
                    .collect::<Vec<_>>(),
                &t.position,
            );
            worst = worst.max((b - bh).norm() / b.norm());
        }
    }
    // Worst over channels and coils; the gain scale and gauge carry the references' uncertainty.
    assert!(worst < 3e-3, "field error {worst}");
}

#[test]
fn starts_from_a_poor_prior_model() {
    let (model, exc, truth, chans) = lab(3, 12, 40, 1e-10);
    // A prior 3 % off in every coefficient (a poor mapping).
    let mut prior = model.clone();
    let mut rng = coilcal_sim::lab::rng(5);
    use rand::Rng;
    prior
        .coefficients
        .iter_mut()
        .for_each(|b| *b *= 1.0 + 0.03 * rng.random_range(-1.0..1.0));
    let refs = refs_of(&truth, &[0, 1, 2, 3]);
    let out = selfcal::self_calibrate(
        &model.coils,
        &exc,
        &chans,
        &refs,
        SelfStart::Prior(&prior),
        &SelfCalParams::default(),
    )
    .unwrap();
    // The same minimum as from the nominal geometry.
    let nominal = selfcal::self_calibrate(
        &model.coils,
        &exc,
        &chans,
        &refs,
        SelfStart::Nominal,
        &SelfCalParams::default(),
    )
    .unwrap();
    for (a, b) in out.results.iter().zip(&nominal.results) {
        assert!((a.position - b.position).norm() < 1e-8, "{}", a.channel);
        assert!(
            (a.gain_vector - b.gain_vector).norm() < 1e-6 * a.gain(),
            "{}",
            a.channel
        );
    }
    let e = errors(&out.results, &truth, &refs);
    assert!(e[0] < 1e-4 && e[1] < 1e-3 && e[2] < 1e-3, "{e:?}");
}

/// The self-calibration of `lab`'s channels from their nominal geometry.
fn from_nominal(
    model: &Model,
    exc: &[Excitation],
    chans: &[Channel],
    refs: &[Option<Reference>],
    params: &SelfCalParams,
) -> Result<selfcal::SelfCalibration, Error> {
    selfcal::self_calibrate(&model.coils, exc, chans, refs, SelfStart::Nominal, params)
}

#[test]
fn refuses_what_the_references_cannot_fix() {
    let (model, exc, truth, chans) = lab(3, 12, 40, 1e-10);
    let run = |refs: &[Option<Reference>], lmax: usize| {
        from_nominal(
            &model,
            &exc,
            &chans,
            refs,
            &SelfCalParams {
                lmax,
                ..Default::default()
            },
        )
    };
    let msg = |r: Result<selfcal::SelfCalibration, Error>| match r {
        Err(e) => e.to_string(),
        Ok(_) => panic!("accepted a degenerate problem"),
    };
    // No reference at all.
    let m = msg(run(&refs_of(&truth, &[]), 3));
    assert!(m.contains("not identifiable") && m.contains("all 8"), "{m}");
    // One sensor: its two channels fix translation, rotation and gain, not the scale about it.
    let m = msg(run(&refs_of(&truth, &[0, 1]), 3));
    let p = truth[0].position * 1e3;
    assert!(m.contains("dilation about"), "{m}");
    assert!(m.contains(&format!("{:.1}", p.x)), "{m}");
    // Too many coefficients for the channels: 12 coils x 63 at lmax 7 = 756 of 960 responses,
    // the rest 204 for 342 geometric unknowns (fewer than 2 each; lmax 4 leaves 672, lmax 3 780).
    // Refused as asked, before the continuation fits lmax 3.
    let r = run(&refs_of(&truth, &[0, 1, 2, 3]), 7);
    assert!(
        matches!(
            r,
            Err(Error::Refused(coilcal::Refused::SelfCalDegree {
                lmax: 7,
                carries: Some(3),
                ..
            }))
        ),
        "{:?}",
        r.as_ref().err()
    );
    let m = msg(r);
    assert!(
        m.contains("lmax 7 asks 756 coefficients")
            && m.contains("lmax 3 is the highest")
            && !m.contains("--"),
        "{m}"
    );
}

/// Every response's standard error set to the simulated field noise `noise` (T).
fn with_sd(chans: &mut [Channel], truth: &[TrueChannel], noise: f64) {
    for (c, t) in chans.iter_mut().zip(truth) {
        for r in c.responses.iter_mut() {
            r.sd = Some(noise * t.gain);
        }
    }
}

/// Sums of squared z-scores (position per axis component, angle, gain) and their counts over the
/// fitted channels with an estimate.
fn z_sums(
    res: &[coilcal::calibrate::ChannelResult],
    truth: &[TrueChannel],
    refs: &[Option<Reference>],
    acc: &mut [(f64, usize); 3],
) {
    for ((r, t), rf) in res.iter().zip(truth).zip(refs) {
        if rf.is_some() || !r.status.is_estimated() {
            continue;
        }
        let d = r.position - t.position;
        for x in d.iter() {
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

/// Fields of degree ≤ 5 (falling by 0.3 per degree) fitted at lmax 3: the omitted degrees move the
/// estimates far beyond the noise, and the residual alone does not show by how much. With the
/// truncation term the z-scores against the truth are near 1 over seeds; without it they are not.
#[test]
fn the_fields_omitted_beyond_lmax_are_counted_in_the_sd() {
    let (mut with, mut without) = ([(0.0, 0); 3], [(0.0, 0); 3]);
    for seed in 0..3u64 {
        let model = synthetic_model(12, 5, 100 + seed).unwrap();
        let exc = Excitation::single_coils(&model);
        let truth = random_channels(80, 2, &model.origin, 0.08, 2.7e9, 200 + seed);
        let noise = 1e-11;
        let mut chans = model_channels(&model, &exc, &truth, noise, 300 + seed);
        with_sd(&mut chans, &truth, noise);
        let refs = refs_of(&truth, &[0, 1, 2, 3, 4, 5, 6, 7]);
        for (tail, acc) in [(3, &mut with), (0, &mut without)] {
            let out = selfcal::self_calibrate(
                &model.coils,
                &exc,
                &chans,
                &refs,
                SelfStart::Prior(&model),
                &SelfCalParams {
                    lmax: 3,
                    tail_degrees: tail,
                    ..Default::default()
                },
            )
            .unwrap();
            assert!(out.report.converged);
            if tail > 0 {
                assert!(out.report.model_error_share > 0.5, "{:?}", out.report);
            }
            z_sums(&out.results, &truth, &refs, acc);
        }
    }
    let (zw, zo) = (rms(&with), rms(&without));
    for z in zw {
        assert!((0.5..2.0).contains(&z), "with the truncation term: {zw:?}");
    }
    // Without it, the residual-scaled σ² alone: the sd are too small (seeds 0..3: RMS z 1.6-2.1
    // against 1.1-1.4 with it).
    assert!(
        zo.iter().zip(&zw).all(|(o, w)| *o > 1.15 * w),
        "without the truncation term the sd should be smaller: {zo:?} against {zw:?}"
    );
}

/// The second channel of every sensor is recorded in a second session whose coil currents are off
/// by a common 0.5 % and 0.1 % per coil: the per-coil drift of that session is recovered, and the
/// sd stay honest; without the sessions the drift stays in the residual and in the estimates.
#[test]
fn session_drift_is_estimated_per_coil_and_keeps_the_sd_honest() {
    let model = synthetic_model(12, 3, 31).unwrap();
    let exc = Excitation::single_coils(&model);
    let truth = random_channels(80, 2, &model.origin, 0.08, 2.7e9, 32);
    let mut rng = coilcal_sim::lab::rng(33);
    use rand::Rng;
    let d: Vec<f64> = (0..12)
        .map(|_| 0.005 + 0.001 * rng.random_range(-1.0..1.0))
        .collect();
    let drifted: Vec<Excitation> = exc
        .iter()
        .map(|e| {
            let i: Vec<f64> = e
                .currents
                .iter()
                .zip(&d)
                .map(|(i, d)| i * (1.0 + d))
                .collect();
            Excitation::from_currents(&model, &e.name, &i)
        })
        .collect();
    let noise = 1e-10;
    let first = model_channels(&model, &exc, &truth, noise, 34);
    let second = model_channels(&model, &drifted, &truth, noise, 35);
    let mut chans: Vec<Channel> = first
        .into_iter()
        .zip(second)
        .enumerate()
        .map(|(i, (a, b))| if i % 2 == 0 { a } else { b })
        .collect();
    with_sd(&mut chans, &truth, noise);
    let sessions: Vec<usize> = (0..chans.len()).map(|i| i % 2).collect();
    let refs = refs_of(&truth, &[0, 1, 2, 3]);
    let run = |sessions: Vec<usize>| {
        selfcal::self_calibrate(
            &model.coils,
            &exc,
            &chans,
            &refs,
            SelfStart::Prior(&model),
            &SelfCalParams {
                lmax: 3,
                sessions,
                ..Default::default()
            },
        )
        .unwrap()
    };
    let out = run(sessions);
    assert_eq!(out.report.runs.len(), 2, "{:?}", out.report.runs);
    for (j, (est, truth)) in out.report.drift[1].iter().zip(&d).enumerate() {
        // Within a tenth of the drift; the common part carries the references' gain-scale
        // uncertainty (~3e-4 at this noise).
        assert!((est - truth).abs() < 5e-4, "coil {j}: {est} vs {truth}");
    }
    let mut acc = [(0.0, 0); 3];
    z_sums(&out.results, &truth, &refs, &mut acc);
    let z = rms(&acc);
    assert!(z.iter().all(|z| (0.5..2.0).contains(z)), "{z:?}");
    let e = errors(&out.results, &truth, &refs);
    assert!(e[0] < 3e-4 && e[2] < 1e-3, "{e:?}");
    // One session: the drift stays in the residual.
    let one = run(vec![]);
    // (seed 33: residual sd 2.9 against 1.07, position errors 2.0 mm against 0.11 mm).
    assert!(one.report.residual_sd > 2.0 * out.report.residual_sd);
    let e1 = errors(&one.results, &truth, &refs);
    assert!(
        e1[0] > 5.0 * e[0] && e1[2] > 2.0 * e[2],
        "{e1:?} against {e:?}"
    );
}

/// A session whose channels are all its own (no reference, no sensor recorded elsewhere too): its
/// drift cannot be told from its gains, and the fit is refused naming it.
#[test]
fn refuses_a_session_nothing_ties_to_the_others() {
    let (model, exc, truth, chans) = lab(3, 12, 40, 1e-10);
    let refs = refs_of(&truth, &[0, 1, 2, 3]);
    // Sensors 20..39 (channels 40..79) in session 1, the references in session 0.
    let sessions: Vec<usize> = (0..chans.len()).map(|i| usize::from(i >= 40)).collect();
    let err = selfcal::self_calibrate(
        &model.coils,
        &exc,
        &chans,
        &refs,
        SelfStart::Prior(&model),
        &SelfCalParams {
            sessions,
            ..Default::default()
        },
    )
    .expect_err("refused");
    let m = err.to_string();
    assert!(
        m.contains("session 1") && m.contains("no reference channel"),
        "{m}"
    );
}

/// The reference check (`selfcal::references`): with three reference sensors given at their true
/// geometry the references agree and every free channel is `ok`; with one of them given 2 mm off,
/// freeing it puts it back near its true place, the references are found to disagree, that sensor
/// is named, and no free channel stays `ok`, where without the check every one would be `ok` with
/// errors many times its sd. With two reference sensors neither can be freed (the dilation about
/// the other), and the references are not judged.
#[test]
fn the_reference_check_names_the_reference_that_disagrees() {
    let (model, exc, truth, chans) = lab(3, 12, 40, 1e-10);
    let run = |refs: &[Option<Reference>], check: Option<f64>| {
        from_nominal(
            &model,
            &exc,
            &chans,
            refs,
            &SelfCalParams {
                lmax: 3,
                reference_check: check,
                ..Default::default()
            },
        )
        .unwrap()
    };
    let free_statuses = |out: &selfcal::SelfCalibration, refs: &[Option<Reference>]| {
        out.results
            .iter()
            .zip(refs)
            .filter(|(_, r)| r.is_none())
            .map(|(c, _)| c.status)
            .collect::<Vec<_>>()
    };
    let refs = refs_of(&truth, &[0, 1, 2, 3, 4, 5]);
    let good = run(&refs, Some(5.0));
    assert_eq!(good.report.references_consistent, Some(true));
    assert_eq!(good.report.reference_checks.len(), 3);
    for c in &good.report.reference_checks {
        let f = c.outcome.as_ref().unwrap();
        assert!(f.converged && f.z < 5.0, "{}", c.describe());
    }
    assert!(free_statuses(&good, &refs).iter().all(|s| *s == Status::Ok));

    let mut bad = refs.clone();
    for r in bad[4..6].iter_mut().flatten() {
        r.position += coilcal::Vec3::new(2e-3, 0.0, 0.0);
    }
    let out = run(&bad, Some(5.0));
    assert_eq!(out.report.references_consistent, Some(false));
    let worst = out
        .report
        .reference_checks
        .iter()
        .max_by(|a, b| {
            let z = |c: &selfcal::references::ReferenceCheck| c.outcome.as_ref().unwrap().z;
            z(a).total_cmp(&z(b))
        })
        .unwrap();
    assert_eq!(worst.sensor, chans[4].sensor, "{}", worst.describe());
    let f = worst.outcome.as_ref().unwrap();
    assert!(
        (1.8e-3..2.2e-3).contains(&f.distance) && f.z > 20.0,
        "{}",
        worst.describe()
    );
    for (r, given) in out.results.iter().zip(&bad) {
        if given.is_none() {
            assert_eq!(r.status, Status::PoorFit, "{}", r.channel);
            let m = r.message.as_deref().unwrap();
            assert!(
                m.contains("the references disagree with") && m.contains(&chans[4].sensor),
                "{m}"
            );
        }
    }
    // Unchecked, the bent solution would pass for a good one.
    let quiet = run(&bad, None);
    assert_eq!(quiet.report.references_consistent, None);
    assert!(quiet.report.reference_checks.is_empty());
    // ... were it `ok`: unchecked, it is `unverified`, and says so.
    assert!(free_statuses(&quiet, &bad)
        .iter()
        .all(|s| *s == Status::Unverified));
    let free = quiet.results.iter().zip(&bad).find(|(_, r)| r.is_none());
    let m = free.unwrap().0.message.as_deref().unwrap();
    assert!(m.contains("the reference check was turned off"), "{m}");
    let e = errors(&quiet.results, &truth, &bad);
    assert!(e[3] > 5.0, "position RMS z {} of the unchecked fit", e[3]);

    // A sensor only partly a reference (channel 6 of sensor 4; channel 7 free): its reference
    // channel is judged through its group's covariance.
    let partial = refs_of(&truth, &[0, 1, 2, 3, 4, 5, 6]);
    let out = run(&partial, Some(5.0));
    assert_eq!(out.report.references_consistent, Some(true));
    let c = &out.report.reference_checks[3];
    assert_eq!(c.channels, vec![chans[6].name.clone()]);
    let f = c.outcome.as_ref().unwrap();
    assert!(f.dof == 6 && f.z < 5.0, "{}", c.describe());
    // The limit must be a number of sd above 0.
    for bad in [0.0, -1.0, f64::NAN] {
        let r = from_nominal(
            &model,
            &exc,
            &chans,
            &refs,
            &SelfCalParams {
                lmax: 3,
                reference_check: Some(bad),
                ..Default::default()
            },
        );
        assert!(matches!(r, Err(Error::InvalidOption(_))), "{bad}");
    }

    let two = refs_of(&truth, &[0, 1, 2, 3]);
    let out = run(&two, Some(5.0));
    assert_eq!(out.report.references_consistent, None);
    assert_eq!(out.report.reference_checks.len(), 2);
    for c in &out.report.reference_checks {
        let why = c.outcome.as_ref().unwrap_err();
        assert!(why.contains("dilation about"), "{why}");
    }
    assert!(free_statuses(&out, &two)
        .iter()
        .all(|s| *s == Status::Unverified));
    let free = out.results.iter().zip(&two).find(|(_, r)| r.is_none());
    let m = free.unwrap().0.message.as_deref().unwrap();
    assert!(
        m.contains("2 reference sensors") && m.contains("give three"),
        "{m}"
    );
}

/// A restart from a solution (`SelfStart::Solution`, what the reference check refits from) is the
/// same problem: a sensor whose start failed (30 cm out, beyond the model's volume) stays out of it,
/// and the restart reproduces the solution.
#[test]
fn a_restart_from_a_solution_keeps_out_what_the_fit_left_out() {
    let model = synthetic_model(12, 3, 11).unwrap();
    let exc = Excitation::single_coils(&model);
    let mut truth = random_channels(80, 2, &model.origin, 0.08, 2.7e9, 12);
    for t in truth[78..].iter_mut() {
        t.position = model.origin + coilcal::Vec3::new(0.3, 0.0, 0.0);
    }
    let chans = model_channels(&model, &exc, &truth, 1e-10, 13);
    let refs = refs_of(&truth, &[0, 1, 2, 3, 4, 5]);
    let params = SelfCalParams {
        lmax: 3,
        ..Default::default()
    };
    let run = |start: SelfStart, check: Option<f64>| {
        selfcal::self_calibrate(
            &model.coils,
            &exc,
            &chans,
            &refs,
            start,
            &SelfCalParams {
                reference_check: check,
                ..params.clone()
            },
        )
        .unwrap()
    };
    let out = run(SelfStart::Prior(&model), Some(7.0));
    assert_eq!(out.results[78].status, Status::OutsideModel);
    assert!(!out.took_part[78] && !out.took_part[79] && out.took_part[10]);
    assert_eq!(out.report.references_consistent, Some(true));
    let again = run(SelfStart::Solution(&out), None);
    assert_eq!(again.report.fitted, out.report.fitted);
    assert_eq!(again.results[78].status, Status::OutsideModel);
    for (a, b) in again.results.iter().zip(&out.results) {
        if b.status == Status::Ok {
            assert!((a.position - b.position).norm() < 1e-9, "{}", a.channel);
        }
    }
}
