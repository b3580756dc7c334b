//! Joint against separate OPM calibration (`calibrate::shared`), against the simulator's truth.
//!
//! Regression for "joint worse than separate on paper-realistic" (demo: 1.60 against 0.94 mm): the
//! demo averaged each fit over its own `ok` channels, and the separate fit flags its worst channels
//! `poor-fit`, so the two means were over different channels. On the same channels the joint fit is
//! the better one whenever the channels of a cell share their position, as in the paper; when they do
//! not, the shared-position check says so.

use coilcal::calibrate::{self, shared, CalibrateParams, ChannelResult};
use coilcal::currents::{self, CurrentsParams};
use coilcal::model::{self, FitParams};
use coilcal_sim::paper::{PaperConfig, PaperLab};

/// Joint and separate results of the lab's OPMs (synthetic responses to the single coils and the
/// l1, l2 excitations).
fn fits(lab: &PaperLab) -> (Vec<ChannelResult>, Vec<ChannelResult>) {
    let (model, _) = model::fit(
        &lab.mapping,
        &FitParams {
            lmax: 5,
            origin: None,
        },
    )
    .unwrap();
    let exc = currents::design(
        &model,
        &lab.mapping.positions,
        &CurrentsParams {
            components: currents::parse_components("l1,l2", model.lmax()).unwrap(),
            peak: lab.config.opm.drive_peak,
            max_current: None,
        },
    )
    .unwrap()
    .excitations(&model.coils, 1.0);
    let resp = lab.opm_responses(Some(&exc)).unwrap();
    let a = calibrate::assemble(&model, &resp, Some(&exc), Some(&lab.opm_cad)).unwrap();
    let run = |joint| {
        calibrate::calibrate(
            &model,
            &a.excitations,
            &a.channels,
            &CalibrateParams {
                joint,
                ..Default::default()
            },
        )
    };
    (run(true), run(false))
}

/// Mean distance from the truth of the joint and the separate positions over the channels both
/// estimate, and how many those are.
fn common_errors(
    lab: &PaperLab,
    joint: &[ChannelResult],
    sep: &[ChannelResult],
) -> (f64, f64, usize) {
    let common = shared::common_estimates(joint, sep);
    let truth = |name: &str| lab.opm.iter().find(|t| t.name == name).unwrap().position;
    let n = common.len() as f64;
    let (j, s) = common.iter().fold((0.0, 0.0), |(j, s), (name, pj, ps)| {
        (j + (pj - truth(name)).norm(), s + (ps - truth(name)).norm())
    });
    (j / n, s / n, common.len())
}

#[test]
fn joint_is_no_worse_than_separate_when_channels_share_a_position() {
    for (label, config) in [
        ("paper", PaperConfig::default()),
        ("paper-realistic", PaperConfig::paper_realistic()),
    ] {
        let lab = PaperLab::new(&config).unwrap();
        let (joint, sep) = fits(&lab);
        let (j, s, n) = common_errors(&lab, &joint, &sep);
        // Every OPM channel has an estimate in both fits (ok or poor-fit), so none is left out.
        assert_eq!(n, lab.opm.len(), "{label}");
        assert!(
            j <= s,
            "{label}: joint {:.3} mm, separate {:.3} mm",
            j * 1e3,
            s * 1e3
        );
        // The check finds nothing to report: the truths share their position.
        let check = shared::shared_position_check(&joint, &sep, &Default::default());
        assert_eq!(check.len(), 24, "{label}");
        let flagged: Vec<&str> = check
            .iter()
            .filter(|c| c.inconsistent)
            .map(|c| c.sensor.as_str())
            .collect();
        assert!(flagged.is_empty(), "{label}: {flagged:?}");
    }
}

#[test]
fn channels_that_do_not_share_a_position_are_detected() {
    let mut lab = PaperLab::new(&PaperConfig::default()).unwrap();
    // Every B_y channel 3 mm from its cell's B_x channel, along the B_x axis (the responses follow
    // the truth, which is what they are computed from).
    for k in (1..lab.opm.len()).step_by(2) {
        assert!(lab.opm[k].name.ends_with("-by"));
        let shift = lab.opm[k - 1].axis * 3e-3;
        lab.opm[k].position += shift;
    }
    let (joint, sep) = fits(&lab);
    let check = shared::shared_position_check(&joint, &sep, &Default::default());
    let flagged = check.iter().filter(|c| c.inconsistent).count();
    assert!(flagged >= 20, "{flagged} of {} cells flagged", check.len());
    for c in &check {
        assert!(
            (2e-3..4.5e-3).contains(&c.spread),
            "{}: {}",
            c.sensor,
            c.spread
        );
    }
    // There the joint position is a compromise that fits neither channel: the separate fit is the
    // accurate one, which is why the check matters.
    let (j, s, _) = common_errors(&lab, &joint, &sep);
    assert!(
        j > 2.0 * s,
        "joint {:.3} mm, separate {:.3} mm",
        j * 1e3,
        s * 1e3
    );
}
