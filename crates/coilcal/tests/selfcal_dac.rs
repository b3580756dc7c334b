//! Self-calibration's sd on the paper's simulated lab with its drive DAC
//! (`calibrate::selfcal`, module doc "Uncertainty", the excitations' currents): the designed
//! excitations' coil currents are quantized, an error common to every channel of an excitation
//! that neither the noise nor the truncation term models. Counted as a known term
//! (`SelfCalParams::current_sd`, at the size of the lab's DAC error) the RMS z-scores against the
//! truth are near 1; without it the residual it leaves inflates every sd.

use coilcal::calibrate::selfcal::{self, Reference, SelfCalParams, SelfCalibration, SelfStart};
use coilcal::calibrate::{self, ChannelResult, Status};
use coilcal::model::{self, FitParams};
use coilcal::sim::acceptance::{dac_current_sd, design_excitations};
use coilcal::sim::lab::{self, sensor_infos, TrueChannel};
use coilcal::sim::paper::{PaperConfig, PaperLab};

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
            matches!(r.status, Status::Ok | Status::PoorFit),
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
/// designs of its mapped model (lmax 5), self-calibrated at lmax 4 from that model with 16
/// reference channels (8 cells spread over the array), the B_x and B_y sessions each in a
/// single-coil and a designed run with per-coil drift; with the designed currents' sd at the size
/// of the lab's DAC error, and without. Returns both, the truth, the fitted channels and the sd.
fn paper_lab(
    seed: u64,
) -> (
    SelfCalibration,
    SelfCalibration,
    Vec<TrueChannel>,
    Vec<usize>,
    f64,
) {
    let lab = PaperLab::new(&PaperConfig {
        seed,
        ..Default::default()
    })
    .unwrap();
    let (mapped, _) = model::fit(
        &lab.mapping,
        &FitParams {
            lmax: 5,
            origin: None,
        },
    )
    .unwrap();
    let exc = design_excitations(&mapped, &lab).unwrap();
    let truth = lab.opm.clone();
    let resp = lab.opm_responses(Some(&exc)).unwrap();
    let a = calibrate::assemble(&mapped, &resp, Some(&exc), Some(&sensor_infos(&truth))).unwrap();
    let cells = lab::spread_indices(truth.len() / 2, 8);
    let is_ref = |i: usize| cells.contains(&(i / 2));
    let refs: Vec<Option<Reference>> = truth
        .iter()
        .enumerate()
        .map(|(i, t)| {
            is_ref(i).then_some(Reference {
                position: t.position,
                axis: t.axis,
                gain: t.gain,
            })
        })
        .collect();
    let fitted: Vec<usize> = (0..truth.len()).filter(|&i| !is_ref(i)).collect();
    let sessions: Vec<usize> = truth
        .iter()
        .map(|t| usize::from(t.name.ends_with("-by")))
        .collect();
    let sd = dac_current_sd(&lab, &exc, lab.config.opm.drive_peak).unwrap();
    let run = |current_sd: Vec<Vec<f64>>| {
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
                current_sd,
                ..Default::default()
            },
        )
        .unwrap()
    };
    let with = run(selfcal::designed_current_sd(&a.excitations, sd));
    let without = run(Vec::new());
    (with, without, truth, fitted, sd)
}

/// Over 8 seeds (one realisation of the DAC's errors each, so one seed alone scatters widely:
/// RMS z 0.2-3.1), the RMS z of position, angle and gain are within 0.6-1.7 with the current term
/// and below 0.8 without it; the estimates are the same, and the current errors explain most of
/// the residual.
#[test]
fn the_designed_currents_dac_error_is_counted_in_the_sd() {
    let (mut with, mut without) = ([(0.0, 0); 3], [(0.0, 0); 3]);
    for seed in 2022..2030 {
        let (w, o, truth, fitted, sd) = paper_lab(seed);
        // The DAC's error: 0.5-2 µA in currents of 0.1-7 mA driven at 1/25 of excitations.tsv's.
        assert!((1e-5..1e-4).contains(&sd), "seed {seed}: sd {sd:e} A");
        assert!(w.report.converged && o.report.converged, "seed {seed}");
        for (a, b) in w.results.iter().zip(&o.results) {
            assert_eq!(
                a.position, b.position,
                "{}: the term moved the estimate",
                a.channel
            );
            assert_eq!(a.gain_vector, b.gain_vector, "{}", a.channel);
        }
        assert_eq!(o.report.current_error_share, 0.0);
        assert!(
            w.report.current_error_share > 0.2,
            "seed {seed}: {:?}",
            w.report
        );
        z_sums(&w.results, &truth, &fitted, &mut with);
        z_sums(&o.results, &truth, &fitted, &mut without);
    }
    let (zw, zo) = (rms(&with), rms(&without));
    eprintln!("RMS z position, angle, gain: with the current term {zw:.2?}, without {zo:.2?}");
    for z in zw {
        assert!((0.6..=1.7).contains(&z), "with the current term: {zw:?}");
    }
    for z in zo {
        assert!(
            z < 0.8,
            "without the current term the sd should be too large: {zo:?}"
        );
    }
}
