//! Issue 21, item 4, against the paper lab's truth: a `sensor` typo that gives two distant OPM
//! cells one name, and a sensor whose responses are half noise, are not `ok`, and the message says
//! why. (Before: the merged cells' channels were `ok` 48–54 mm off with the noise unknown, and the
//! noisy sensor `ok` 10–30 mm off, its sd honest.)

use std::path::Path;

use coilcal::calibrate::Status;
use coilcal::jobs::calibrate::{self as job, Outcome};
use coilcal::jobs::fit_model;
use coilcal::jobs::CoilModel;
use coilcal::types::{ChannelInfo, Excitations, Responses};
use coilcal_sim::acceptance::design_excitations;
use coilcal_sim::paper::{PaperConfig, PaperLab};
use rand_distr::{Distribution, StandardNormal};

/// The paper lab of seed 3, its lmax-5 model, the designed l ≤ 2 excitations and the OPMs'
/// responses to every coil and to them (with their standard errors).
fn lab() -> (PaperLab, CoilModel, Excitations, Responses) {
    let lab = PaperLab::new(&PaperConfig {
        seed: 3,
        ..Default::default()
    })
    .expect("the default configuration is valid");
    let input = fit_model::Input {
        mapping: &lab.mapping,
        source: Path::new("mapping.tsv"),
    };
    let fitted = fit_model::run(&input, &fit_model::Options::default()).expect("an lmax 5 model");
    let exc = design_excitations(&fitted.model, &lab).expect("the l <= 2 designs");
    let responses = lab.opm_responses(Some(&exc)).expect("the OPMs' responses");
    let model = CoilModel::from_vsh(fitted.model, fitted.file);
    (lab, model, exc, responses)
}

fn run(model: &CoilModel, exc: &Excitations, resp: &Responses, chans: &[ChannelInfo]) -> Outcome {
    let input = job::Input {
        model,
        responses: resp,
        excitations: Some(exc),
        channels: Some(chans),
    };
    job::run(&input, &job::Options::default()).expect("a calibration")
}

/// Each channel's position error against the truth (m), with its result, in order.
fn errors<'a>(
    lab: &PaperLab,
    out: &'a Outcome,
) -> Vec<(&'a coilcal::calibrate::ChannelResult, f64)> {
    out.results
        .iter()
        .zip(&lab.opm)
        .map(|(r, t)| {
            assert_eq!(r.channel, t.name);
            (r, (r.position - t.position).norm())
        })
        .collect()
}

/// Gives the channels of `from` (a far cell of another OPM) the sensor name `into`.
fn merged(lab: &PaperLab, into: &str, from: &str) -> Vec<ChannelInfo> {
    let mut chans = lab.opm_cad.clone();
    for c in &mut chans {
        if c.sensor.as_deref() == Some(from) {
            c.sensor = Some(into.to_string());
        }
    }
    chans
}

/// The merged group's channels are `poor-fit`, each with the message that names the sensor and
/// says its channels do not share a position; every other channel stays `ok` near the truth.
fn assert_merge_caught(lab: &PaperLab, out: &Outcome, into: &str, from: &str) {
    let all = errors(lab, out);
    let in_group = |r: &coilcal::calibrate::ChannelResult| {
        let cell = r.channel.split('-').next().unwrap_or_default();
        cell == into || cell == from
    };
    let seen: Vec<String> = all
        .iter()
        .filter(|(r, _)| in_group(r))
        .map(|(r, err)| format!("{} {} {:.1} mm", r.channel, r.status.as_str(), err * 1e3))
        .collect();
    for (r, err) in &all {
        if in_group(r) {
            assert_eq!(r.status, Status::PoorFit, "{seen:?}");
            let msg = r.message.as_deref().unwrap_or_default();
            assert!(
                msg.contains(&format!("sensor {into} do not share a position"))
                    && msg.contains("sensor column"),
                "{}: {msg} ({seen:?})",
                r.channel
            );
        } else {
            assert_eq!(r.status, Status::Ok, "{}: {:?}", r.channel, r.message);
            assert!(*err < 5e-3, "{} {:.2} mm off", r.channel, err * 1e3);
        }
    }
}

#[test]
fn a_sensor_typo_that_merges_two_distant_cells_is_poor_fit_and_named_noise_unknown() {
    let (lab, model, exc, mut resp) = lab();
    resp.sd = None;
    for (into, from) in [("S1A", "S6D"), ("S1A", "S3A")] {
        let out = run(&model, &exc, &resp, &merged(&lab, into, from));
        assert_merge_caught(&lab, &out, into, from);
    }
}

#[test]
fn a_sensor_typo_that_merges_two_distant_cells_is_poor_fit_and_named_noise_known() {
    let (lab, model, exc, resp) = lab();
    let out = run(&model, &exc, &resp, &merged(&lab, "S1A", "S6D"));
    assert_merge_caught(&lab, &out, "S1A", "S6D");
}

#[test]
fn the_shared_position_test_leaves_the_true_cells_ok() {
    let (lab, model, exc, mut resp) = lab();
    for known in [true, false] {
        if !known {
            resp.sd = None;
        }
        let out = run(&model, &exc, &resp, &lab.opm_cad);
        for (r, err) in errors(&lab, &out) {
            assert_eq!(r.status, Status::Ok, "{}: {:?}", r.channel, r.message);
            assert!(err < 5e-3, "{} {:.2} mm off", r.channel, err * 1e3);
        }
    }
}

/// Adds to every response of `sensor`'s channels a Gaussian noise of `level` times the RMS of the
/// channel's responses of the same kind (single coils in V/A, designed excitations in V), and
/// states it in the standard errors: the noise is honest, only far larger than the others'.
fn noisy(resp: &mut Responses, exc: &Excitations, sensor: &str, level: f64, seed: u64) {
    let mut rng = coilcal_sim::lab::rng(seed);
    let designed: Vec<bool> = resp
        .excitations
        .iter()
        .map(|e| exc.names.contains(e))
        .collect();
    let sd = resp.sd.as_mut().expect("the lab states its noise");
    for (ch, name) in resp.channels.iter().enumerate() {
        if !name.starts_with(sensor) {
            continue;
        }
        for kind in [false, true] {
            let cols: Vec<usize> = (0..designed.len())
                .filter(|&e| designed[e] == kind && resp.values[ch][e].is_some())
                .collect();
            let rms = (cols
                .iter()
                .map(|&e| resp.values[ch][e].unwrap().powi(2))
                .sum::<f64>()
                / cols.len() as f64)
                .sqrt();
            for &e in &cols {
                let z: f64 = StandardNormal.sample(&mut rng);
                resp.values[ch][e] = resp.values[ch][e].map(|v| v + level * rms * z);
                sd[ch][e] = Some(level * rms);
            }
        }
    }
}

#[test]
fn a_sensor_with_half_its_signal_in_noise_is_not_ok_and_says_why() {
    let (lab, model, exc, resp) = lab();
    for seed in [1, 2, 3] {
        let mut resp = resp.clone();
        noisy(&mut resp, &exc, "S3B", 0.5, seed);
        let out = run(&model, &exc, &resp, &lab.opm_cad);
        for (r, err) in errors(&lab, &out) {
            if r.sensor == "S3B" {
                // The sd is honest (the noise is stated); the estimate is what is too uncertain.
                assert!(
                    err < 4.0 * 3f64.sqrt() * r.sd_pos,
                    "{} {:.1} mm off, sd_pos {:.1} mm",
                    r.channel,
                    err * 1e3,
                    r.sd_pos * 1e3
                );
                assert_eq!(
                    r.status,
                    Status::PoorFit,
                    "{} is {:?} {:.1} mm off (sd_pos {:.1} mm)",
                    r.channel,
                    r.status,
                    err * 1e3,
                    r.sd_pos * 1e3
                );
                let msg = r.message.as_deref().unwrap_or_default();
                assert!(
                    msg.contains("far less certain than the rest of the array")
                        && msg.contains("stated noise"),
                    "{}: {msg}",
                    r.channel
                );
            } else {
                assert_eq!(r.status, Status::Ok, "{}: {:?}", r.channel, r.message);
            }
        }
    }
}
