//! The demo's rows that carry a paper value come from the paper's own pipeline (single coils last,
//! no tilt: `demo_pipeline`), not from coilcal's default fit: on the dataset the demo writes, the
//! OPM recordings locked in again and calibrated by `coilcal calibrate --final-fit single-coils
//! --designed-tilt off` give the demo's calibration.tsv and its OPM-CAD row, and the default fit
//! gives calibration_default.tsv and its row. On this lab the default (`--final-fit auto`) finds
//! that every OPM's sessions disagree and fits them on their single coils too, so the test's power
//! comes from `--final-fit all`, which lands far from the paper's row.

use std::path::Path;

use coilcal::compare::{self, Alignment, Record};
use coilcal::io;
use coilcal::types::CalibrationRow;
use coilcal_sim::paper::PaperConfig;

use crate::common;
use common::coilcal;

/// The demo's `usable` channels (`ok`, or `poor-fit` with finite numbers) as records.
fn usable(rows: &[CalibrationRow]) -> Vec<Record> {
    rows.iter()
        .filter(|r| {
            r.status == "ok"
                || (r.status == "poor-fit"
                    && r.position.iter().all(|x| x.is_finite())
                    && r.gain.is_finite())
        })
        .map(|r| Record {
            name: r.channel.clone(),
            position: r.position,
            axis: Some(r.axis),
            gain: Some(r.gain),
            status: None,
        })
        .collect()
}

/// Mean OPM-CAD distance (mm) after a rigid alignment, as the demo's row computes it.
fn opm_cad_mm(cal: &Path, channels: &Path) -> f64 {
    let cal = io::read_calibration(cal).unwrap();
    let cad: Vec<Record> = io::read_channels(channels)
        .unwrap()
        .iter()
        .filter_map(Record::nominal)
        .collect();
    let c = compare::compare(&usable(&cal), &cad, Alignment::Rigid).unwrap();
    c.position().mean * 1e3
}

/// Largest distance (m) between the positions of the same channel in two calibration files.
fn largest_difference(a: &Path, b: &Path) -> f64 {
    let (a, b) = (
        io::read_calibration(a).unwrap(),
        io::read_calibration(b).unwrap(),
    );
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(&b)
        .map(|(x, y)| {
            assert_eq!(x.channel, y.channel);
            (x.position - y.position).norm()
        })
        .fold(0.0, f64::max)
}

/// The demo's printed value of the first summary row whose label contains `label`.
fn printed(stdout: &str, label: &str) -> f64 {
    let line = stdout
        .lines()
        .find(|l| l.contains(label))
        .unwrap_or_else(|| panic!("no row {label:?} in\n{stdout}"));
    line.split_whitespace().last().unwrap().parse().unwrap()
}

#[test]
fn the_demos_paper_rows_are_the_single_coil_calibration_of_its_dataset() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let demo = coilcal(d, ["demo", "--preset", "paper-realistic", "-o", "ds"]);
    demo.assert_ok();
    // The OPM responses as the demo locked them in (the lock-in job: each channel's frequency
    // response divided out, the lab's OPMs lag): its four recordings, in its order.
    let config = PaperConfig::from_toml_file(&d.join("ds/dataset/config.toml")).unwrap();
    let opts = coilcal::jobs::lockin::Options {
        line_frequency: Some(config.recording.line_frequency),
        ..Default::default()
    };
    let parts: Vec<coilcal::types::Responses> = [
        "opm_bx_coils",
        "opm_bx_excitations",
        "opm_by_coils",
        "opm_by_excitations",
    ]
    .iter()
    .map(|name| {
        let rec = io::read_recording(&d.join(format!("ds/dataset/recordings/{name}.npy"))).unwrap();
        coilcal::jobs::lockin::run(&coilcal::jobs::lockin::Input { recording: &rec }, &opts)
            .unwrap()
            .result
            .responses
    })
    .collect();
    io::write_responses(
        &d.join("responses.tsv"),
        &coilcal::lockin::merge(&parts).unwrap(),
    )
    .unwrap();
    let calibrate = |extra: &[&str], out: &str| {
        let mut args = vec![
            "calibrate",
            "--model",
            "ds/model.json",
            "--responses",
            "responses.tsv",
            "--excitations",
            "ds/dataset/excitations.tsv",
            "--channels",
            "ds/dataset/channels.tsv",
            "-o",
            out,
        ];
        args.extend_from_slice(extra);
        coilcal(d, args).assert_ok();
    };
    calibrate(
        &["--final-fit", "single-coils", "--designed-tilt", "off"],
        "single.tsv",
    );
    calibrate(&[], "default.tsv");
    calibrate(&["--final-fit", "all"], "all.tsv");

    // The recordings are stored as float32, so the re-run differs from the demo's own lock-in by
    // rounding only: micrometres, against the two fits' millimetres.
    let same = largest_difference(&d.join("single.tsv"), &d.join("ds/calibration.tsv"));
    let default_same = largest_difference(
        &d.join("default.tsv"),
        &d.join("ds/calibration_default.tsv"),
    );
    let apart = largest_difference(&d.join("single.tsv"), &d.join("all.tsv"));
    eprintln!(
        "largest position difference: single coils vs the demo's calibration.tsv {same:.2e} m, \
         default vs calibration_default.tsv {default_same:.2e} m, single coils vs every response {apart:.2e} m"
    );
    assert!(same < 5e-6, "{same}");
    assert!(default_same < 5e-6, "{default_same}");
    assert!(apart > 1e-3, "{apart}");

    let channels = d.join("ds/dataset/channels.tsv");
    let single = opm_cad_mm(&d.join("single.tsv"), &channels);
    let default = opm_cad_mm(&d.join("default.tsv"), &channels);
    let all = opm_cad_mm(&d.join("all.tsv"), &channels);
    let row = printed(
        &demo.stdout,
        "OPM vs CAD mean distance (mm), the paper's pipeline",
    );
    let default_row = printed(
        &demo.stdout,
        "OPM vs CAD mean distance (mm), coilcal's default",
    );
    eprintln!("OPM-CAD: row {row} mm, single coils {single:.4} mm; default row {default_row} mm, default fit {default:.4} mm");
    // The row is printed to 1 µm.
    assert!((single - row).abs() < 2e-3, "{single} against {row}");
    assert!(
        (default - default_row).abs() < 2e-3,
        "{default} against {default_row}"
    );
    assert!(
        (all - row).abs() > 0.1,
        "every response {all} against {row}"
    );
}
