//! Regression test for the OPM gain "bias" of `--preset paper` (issue 11): the calibrated gains came
//! out +0.97 % (sd 0.36 %) above `truth.tsv` on every one of the 48 channels. The cause is the
//! simulator's session drift of the coil currents (`DriveConfig::drift_common`), not a bug: a common
//! change of every coil current by a factor d is indistinguishable from a gain change by d
//! (y = g n·B scales the same way), and `truth.tsv` holds the sensors' own gains, not gain × drift.
//! The B_x channels are measured in sessions 3–4 and the B_y channels in 5–6, so the two groups
//! carry the drift of their own sessions; with the drift switched off the bias is gone.

use coilcal::calibrate::{self, CalibrateParams, Status};
use coilcal::model::{self, FitParams};
use coilcal_sim::acceptance::design_excitations;
use coilcal_sim::paper::{PaperConfig, PaperLab};

/// Per OPM channel (name, calibrated gain / true gain − 1).
fn gain_errors(config: &PaperConfig) -> (PaperLab, Vec<(String, f64)>) {
    let lab = PaperLab::new(config).unwrap();
    let (model, _) = model::fit(
        &lab.mapping,
        &FitParams {
            lmax: 5,
            origin: None,
        },
    )
    .unwrap();
    let exc = design_excitations(&model, &lab).unwrap();
    let resp = lab.opm_responses(Some(&exc)).unwrap();
    let a = calibrate::assemble(&model, &resp, Some(&exc), Some(&lab.opm_cad)).unwrap();
    let res = calibrate::calibrate(
        &model,
        &a.excitations,
        &a.channels,
        &CalibrateParams::default(),
    );
    let errors = res
        .iter()
        .zip(&lab.opm)
        .map(|(r, t)| {
            assert_eq!(r.channel, t.name);
            assert_eq!(r.status, Status::Ok, "{}: {:?}", r.channel, r.message);
            (r.channel.clone(), r.gain() / t.gain - 1.0)
        })
        .collect();
    (lab, errors)
}

fn mean_of(errors: &[(String, f64)], suffix: &str) -> f64 {
    let v: Vec<f64> = errors
        .iter()
        .filter(|(n, _)| n.ends_with(suffix))
        .map(|e| e.1)
        .collect();
    v.iter().sum::<f64>() / v.len() as f64
}

fn mean_drift(lab: &PaperLab, session: u64) -> f64 {
    let d = lab.session_drift(session);
    d.iter().sum::<f64>() / d.len() as f64 - 1.0
}

#[test]
fn opm_gain_bias_is_the_coil_current_drift_of_their_sessions() {
    let (lab, errors) = gain_errors(&PaperConfig::default());
    for (suffix, sessions) in [("-bx", [3, 4]), ("-by", [5, 6])] {
        let bias = mean_of(&errors, suffix);
        let (lo, hi) = (mean_drift(&lab, sessions[0]), mean_drift(&lab, sessions[1]));
        let (lo, hi) = (lo.min(hi), lo.max(hi));
        // The calibrated gain is the gain times the drift of the channel's sessions (single coils
        // and excitations weigh in together), to within the calibration's own gain error.
        assert!(
            bias > lo - 1.5e-3 && bias < hi + 1.5e-3,
            "{suffix}: mean gain error {:.3} % outside the drift of sessions {sessions:?} \
             ({:.3} %, {:.3} %)",
            bias * 100.0,
            lo * 100.0,
            hi * 100.0
        );
    }
    // Seed 2022: the drift walks to +0.5 … +1.6 %, so every channel reads high.
    assert!(errors.iter().all(|e| e.1 > 0.0));

    // Without drift the bias is gone: what is left is the calibration's own gain error.
    let mut still = PaperConfig::default();
    still.drive.drift_common = 0.0;
    still.drive.drift_per_coil = 0.0;
    let (_, errors) = gain_errors(&still);
    let mean = errors.iter().map(|e| e.1).sum::<f64>() / errors.len() as f64;
    assert!(mean.abs() < 2e-3, "mean gain error {:.3} %", mean * 100.0);
}
