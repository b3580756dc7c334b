//! `coilcal calibrate --designed-tilt on|auto` on the simulated `paper-realistic` lab (with the
//! ±1 A DAC of its earlier sizes, `common::cross_axis_lab`: the preset's ±3 A DAC errs in the small
//! designed currents by up to a few per cent, which no tilt takes out, and the tilt then does worse
//! than the plain fit), whose OPMs read their designed excitations in another session than their
//! single coils, with another cross-axis tilt of their effective axis (the residual field redrawn
//! per session): with the tilt fitted, the OPM positions land nearer the simulator's truth than
//! with every response read along one axis, and the log says how many channels took the tilt.

use std::path::Path;

use coilcal::io;

use crate::common;
use common::coilcal;

/// Mean distance (m) of the positions of `cal` from the truth.
fn mean_error(dir: &Path, cal: &str) -> f64 {
    let cal = io::read_calibration(&dir.join(cal)).unwrap();
    let truth = io::read_calibration(&dir.join("ds/dataset/truth.tsv")).unwrap();
    let mut sum = 0.0;
    for (c, t) in cal.iter().zip(&truth) {
        assert_eq!(c.channel, t.channel);
        assert!(c.position.iter().all(|v| v.is_finite()), "{}", c.channel);
        sum += (c.position - t.position).norm();
    }
    sum / truth.len() as f64
}

#[test]
fn the_designed_tilt_brings_the_opms_nearer_the_truth_and_says_so() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    common::cross_axis_lab(d, "lab.toml");
    coilcal(d, ["demo", "--config", "lab.toml", "-o", "ds"]).assert_ok();
    let mut logs = Vec::new();
    for (tilt, out) in [("off", "off.tsv"), ("on", "on.tsv"), ("auto", "auto.tsv")] {
        let run = coilcal(
            d,
            [
                "calibrate",
                "--model",
                "ds/model.json",
                "--responses",
                "ds/dataset/responses.tsv",
                "--excitations",
                "ds/dataset/excitations.tsv",
                "--channels",
                "ds/dataset/channels.tsv",
                "--designed-tilt",
                tilt,
                // The tilt reads the designed rows of every response's fit (the default `auto`
                // fits these OPMs, whose sessions disagree, on their single coils).
                "--final-fit",
                "all",
                "-o",
                out,
            ],
        );
        run.assert_ok();
        logs.push(run.stdout.clone());
    }
    let (off, on, auto) = (
        mean_error(d, "off.tsv"),
        mean_error(d, "on.tsv"),
        mean_error(d, "auto.tsv"),
    );
    eprintln!("mean OPM error: off {off:.2e} m, on {on:.2e} m, auto {auto:.2e} m");
    assert!(on < 0.5 * off, "on {on} m, off {off} m");
    assert!(auto < 0.5 * off, "auto {auto} m, off {off} m");
    assert!(!logs[0].contains("tilt"), "{}", logs[0]);
    assert!(
        logs[1].contains("48 channels read their designed excitations along a fitted tilt"),
        "{}",
        logs[1]
    );
    assert!(logs[2].contains("along a fitted tilt"), "{}", logs[2]);
}
