//! `coilcal calibrate --final-fit single-coils` (the paper's step 4) against `all` on the simulated
//! `paper-realistic` lab (with the ±1 A DAC of its earlier sizes, `common::cross_axis_lab`; with
//! the preset's own ±3 A DAC the single coils still win, 1.95 against 3.67 mm at seed 2022, but
//! their own currents' DAC errors keep them ~2 mm from the truth), whose designed-excitation
//! sessions carry their own errors (the OPMs' cross-axis tilt, redrawn per session, and the DAC
//! of their small designed currents): the single-coil final fit keeps them out and lands nearer
//! the simulator's truth, and `auto` (the default) sees that the sessions disagree and does the
//! same. `--tilt-gain` without a tilt is refused.

use std::path::Path;

use coilcal::io;

use crate::common;
use common::coilcal;

/// Mean distance (m) of the finite positions of `cal` from the truth, and how many are `ok`.
fn mean_error(dir: &Path, cal: &str) -> (f64, usize) {
    let cal = io::read_calibration(&dir.join(cal)).unwrap();
    let truth = io::read_calibration(&dir.join("ds/dataset/truth.tsv")).unwrap();
    let mut sum = 0.0;
    let mut n = 0;
    for (c, t) in cal.iter().zip(&truth) {
        assert_eq!(c.channel, t.channel);
        if c.position.iter().all(|v| v.is_finite()) {
            sum += (c.position - t.position).norm();
            n += 1;
        }
    }
    assert_eq!(n, truth.len(), "every channel has a position");
    (
        sum / n as f64,
        cal.iter().filter(|c| c.status == "ok").count(),
    )
}

#[test]
fn the_single_coil_final_fit_keeps_the_designed_sessions_errors_out() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // The demo's dataset: its responses.tsv holds the designed excitations (excitations.tsv,
    // designed from its model.json) beside the single coils.
    common::cross_axis_lab(d, "lab.toml");
    coilcal(d, ["demo", "--config", "lab.toml", "-o", "ds"]).assert_ok();
    let mut auto_log = String::new();
    for (fit, out) in [
        ("all", "all.tsv"),
        ("single-coils", "single.tsv"),
        ("auto", "auto.tsv"),
    ] {
        let report = format!("fit_{out}");
        let run = coilcal(
            d,
            [
                "calibrate",
                "--fit-output",
                report.as_str(),
                "--model",
                "ds/model.json",
                "--responses",
                "ds/dataset/responses.tsv",
                "--excitations",
                "ds/dataset/excitations.tsv",
                "--channels",
                "ds/dataset/channels.tsv",
                "--final-fit",
                fit,
                "-o",
                out,
            ],
        );
        run.assert_ok();
        if fit == "auto" {
            auto_log = run.stdout.clone();
        }
    }
    let (all, all_ok) = mean_error(d, "all.tsv");
    let (single, single_ok) = mean_error(d, "single.tsv");
    eprintln!("mean OPM error: all {all:.2e} m ({all_ok} ok), single coils {single:.2e} m ({single_ok} ok)");
    // Seed 2022: 2.65 mm with every response, 0.53 mm with the single coils.
    assert!(single < 0.5 * all, "single {single} m, all {all} m");
    assert!(single < 1e-3, "single {single} m");
    assert!(single_ok >= all_ok, "ok: single {single_ok}, all {all_ok}");
    // `auto` (the default) sees that the sessions disagree, and fits these OPMs on their single
    // coils: as near the truth, and it says so.
    let (auto, auto_ok) = mean_error(d, "auto.tsv");
    eprintln!("auto {auto:.2e} m ({auto_ok} ok)\n{auto_log}");
    assert!(auto < 1.1 * single, "auto {auto} m, single {single} m");
    assert!(auto_ok >= all_ok, "ok: auto {auto_ok}, all {all_ok}");
    assert!(
        auto_log.contains("channels fitted on the single coils alone: the sessions disagree"),
        "{auto_log}"
    );
    // fit.tsv says the same per channel, and each explicit option as asked.
    let choices = |name: &str| {
        let t = io::Table::read(&d.join(name)).unwrap();
        let (fit, p) = (
            t.column("final_fit").unwrap(),
            t.column("final_fit_p").unwrap(),
        );
        (0..t.rows.len())
            .map(|r| (t.text(r, fit).to_string(), t.text(r, p).to_string()))
            .collect::<Vec<_>>()
    };
    let auto_choices = choices("fit_auto.tsv");
    assert_eq!(auto_choices.len(), 48);
    let single_coils = auto_choices
        .iter()
        .filter(|(f, p)| f == "single-coils" && p.parse::<f64>().is_ok_and(|p| p < 1e-3))
        .count();
    assert!(single_coils >= 40, "{auto_choices:?}");
    assert!(choices("fit_all.tsv")
        .iter()
        .all(|(f, p)| f == "all" && p == "n/a"));
    assert!(choices("fit_single.tsv")
        .iter()
        .all(|(f, _)| f == "single-coils"));
}

#[test]
fn tilt_gain_without_a_tilt_is_refused() {
    // A usage error, before any file is read (these do not exist: no dataset is needed to see it).
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let run = coilcal(
        d,
        [
            "calibrate",
            "--model",
            "model.json",
            "--responses",
            "responses.tsv",
            "--tilt-gain",
            "-o",
            "cal.tsv",
        ],
    );
    run.check(2);
    assert!(
        run.stderr.contains("--tilt-gain") && run.stderr.contains("--designed-tilt on"),
        "{}",
        run.context()
    );
    assert!(!d.join("cal.tsv").exists());
}
