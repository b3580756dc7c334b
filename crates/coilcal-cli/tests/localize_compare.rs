//! `coilcal localize` and `coilcal compare` against the simulator's truth (`coilcal simulate`): the
//! global best in the default region, the mirror tie and `--side`, the bounds of `--region`, bad
//! options (exit 2, nothing written), and compare's summary over `ok` rows only.

use std::path::Path;

use coilcal::io;

use crate::common;
use common::{coilcal, Run};

/// A simulated paper lab in `dir/lab`.
fn lab() -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    coilcal(dir.path(), ["simulate", "--seed", "7", "-o", "lab"]).check(0);
    dir
}

fn localize(dir: &Path, extra: &[&str]) -> Run {
    let mut args = vec![
        "localize",
        "--sensors",
        "lab/truth.tsv",
        "--phantom",
        "lab/phantom.tsv",
        "-o",
        "dipoles.tsv",
    ];
    args.extend_from_slice(extra);
    coilcal(dir, args)
}

/// Regression: with the default region 4 of 9 phantom dipoles landed ~10 cm away on the mirror side.
#[test]
fn localize_default_region_true_geometry_finds_every_phantom_dipole() {
    let dir = lab();
    let d = dir.path();
    localize(d, &[]).check(0);
    let est = io::read_dipoles(&d.join("dipoles.tsv")).unwrap();
    let truth = io::read_dipoles(&d.join("lab/phantom_truth.tsv")).unwrap();
    assert_eq!(est.len(), 9);
    for e in &est {
        let t = truth.iter().find(|t| t.source == e.source).unwrap();
        let err = (e.position - t.position).norm();
        assert!(err < 5e-5, "{}: {err} m", e.source);
        assert_eq!(e.status, "ok");
    }
    // Asked for the convex side, a source the data place decisively on the head side stays there.
    localize(d, &["--side", "away"]).check(0);
    let away = io::read_dipoles(&d.join("dipoles.tsv")).unwrap();
    for (a, e) in away.iter().zip(&est) {
        assert!((a.position - e.position).norm() < 1e-9, "{}", a.source);
    }
}

#[test]
fn localize_region_bounds_the_result_and_marks_the_boundary() {
    let dir = lab();
    let d = dir.path();
    let truth = io::read_dipoles(&d.join("lab/phantom_truth.tsv")).unwrap();
    // A box that ends 5 mm above the phantom plane (the sources are at one y).
    let y = truth[0].position.y;
    let top = y - 0.005;
    let region = format!("-0.3,-0.3,-0.3,0.3,{top},0.3");
    localize(d, &["--region", &region])
        .check(0)
        .stderr
        .contains("region-boundary");
    let est = io::read_dipoles(&d.join("dipoles.tsv")).unwrap();
    for e in &est {
        assert!(
            e.position.y <= top + 1e-12,
            "{}: {:?}",
            e.source,
            e.position
        );
        assert_eq!(e.status, "region-boundary", "{}", e.source);
    }
}

#[test]
fn localize_refuses_infinite_or_inverted_regions_and_reject_outliers_at_most_1() {
    let dir = lab();
    let d = dir.path();
    for bad in [
        &["--region", "-inf,-0.3,-0.3,0.3,0.3,0.3"][..],
        &["--region", "-0.3,-0.3,-0.3,0.3,inf,0.3"],
        &["--region", "0.3,-0.3,-0.3,-0.3,0.3,0.3"],
        &["--region", "-0.3,-0.3,-0.3,0.3,0.3"],
        &["--reject-outliers=-1"],
        &["--reject-outliers=0"],
        &["--reject-outliers=1"],
        &["--reject-outliers=inf"],
        &["--side", "0,0,0"],
        &["--side", "up"],
    ] {
        let run = localize(d, bad);
        run.check(2);
        assert!(!d.join("dipoles.tsv").exists(), "{bad:?} wrote a file");
    }
    // K > 1 is accepted and keeps the noise-level channels.
    localize(d, &["--reject-outliers", "5"]).check(0);
    let est = io::read_dipoles(&d.join("dipoles.tsv")).unwrap();
    assert!(est.iter().all(|e| e.status == "ok"));
}

#[test]
fn localize_with_too_few_channels_is_bad_input_and_six_channels_say_gof_means_nothing() {
    let dir = lab();
    let d = dir.path();
    let text = std::fs::read_to_string(d.join("lab/phantom.tsv")).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    for (keep, code) in [(1usize, 2), (6, 0)] {
        let cut = lines[..=keep].join("\n") + "\n";
        std::fs::write(d.join("small.tsv"), cut).unwrap();
        let run = coilcal(
            d,
            [
                "localize",
                "--sensors",
                "lab/truth.tsv",
                "--phantom",
                "small.tsv",
                "-o",
                "dipoles.tsv",
            ],
        );
        run.check(code);
        if keep == 1 {
            assert!(run.stderr.contains("at least 6 channels"), "{}", run.stderr);
            assert!(!d.join("dipoles.tsv").exists());
        } else {
            assert!(run.stderr.contains("means nothing"), "{}", run.stderr);
            let est = io::read_dipoles(&d.join("dipoles.tsv")).unwrap();
            // Every fitted source says so; with 6 channels some also tie (not localized, n/a).
            assert!(est.iter().any(|e| e.status == "no-dof"));
            for e in &est {
                match e.status.as_str() {
                    "no-dof" => assert!(e.sd_pos.is_nan()),
                    "not-localized" => assert!(e.position.x.is_nan()),
                    other => panic!("{}: {other}", e.source),
                }
            }
        }
    }
}

/// Regression: one `outside-model` row turned a sub-millimetre mean into 21 mm.
#[test]
fn compare_summary_leaves_out_rows_not_ok_and_names_rows_without_position() {
    let dir = lab();
    let d = dir.path();
    let truth = io::read_calibration(&d.join("lab/truth.tsv")).unwrap();
    let mut est = truth.clone();
    for r in est.iter_mut() {
        r.position.x += 2.4e-4;
    }
    est[3].position.y += 0.5;
    est[3].status = "outside-model".into();
    est[5].position = coilcal::Vec3::repeat(f64::NAN);
    est[5].status = "not-converged".into();
    io::write_calibration(&d.join("est.tsv"), &est).unwrap();
    let run = coilcal(
        d,
        ["compare", "est.tsv", "lab/truth.tsv", "-o", "errors.tsv"],
    );
    run.check(0);
    let (bad, nan) = (&est[3].channel, &est[5].channel);
    assert!(
        run.stderr.contains(&format!("{bad} (outside-model)")),
        "{}",
        run.stderr
    );
    assert!(run.stderr.contains("without a position") && run.stderr.contains(nan.as_str()));
    // The summary's position row: mean 0.240 mm over the 46 ok rows.
    let line = run
        .stdout
        .lines()
        .skip_while(|l| !l.starts_with("summary"))
        .find(|l| l.trim_start().starts_with("position mm"))
        .unwrap()
        .to_string();
    let cells: Vec<&str> = line.split_whitespace().collect();
    assert_eq!(cells[2], "0.240", "{line}");
    assert_eq!(
        *cells.last().unwrap(),
        (truth.len() - 2).to_string(),
        "{line}"
    );
}
