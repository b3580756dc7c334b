//! Array self-calibration (`calibrate::selfcal`): recovery of known channels and coil fields from
//! simulated responses, honest uncertainties, and the degenerate cases refused with the reason.

use coilcal::calibrate::selfcal::{self, Reference, SelfCalParams, SelfStart};
use coilcal::calibrate::{Channel, Excitation, Nominal, Status};
use coilcal::model::Model;
use coilcal::sim::lab::{
    channel_infos, model_channels, random_channels, synthetic_model, TrueChannel,
};
use coilcal::Error;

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
        assert_eq!(r.status, Status::Ok, "{}: {:?}", r.channel, r.message);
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
    let mut rng = coilcal::sim::lab::rng(5);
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

#[test]
fn refuses_what_the_references_cannot_fix() {
    let (model, exc, truth, chans) = lab(3, 12, 40, 1e-10);
    let run = |refs: &[Option<Reference>], lmax: usize| {
        selfcal::self_calibrate(
            &model.coils,
            &exc,
            &chans,
            refs,
            SelfStart::Nominal,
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
    // Too many coefficients for the channels: 12 coils x 48 at lmax 7 = 756, + 360, > 80 x 12.
    let m = msg(run(&refs_of(&truth, &[0, 1, 2, 3]), 7));
    assert!(
        m.contains("not enough data") && m.contains("lower --lmax to"),
        "{m}"
    );
}
