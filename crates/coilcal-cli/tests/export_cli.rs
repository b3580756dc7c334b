//! `coilcal export`: the FIL files and the fine-calibration file, its refusals and its all-or-nothing
//! writes. (That MNE-Python reads these files right is tested in python/tests with the real MNE.)

use std::path::Path;

use coilcal::io::{self, CalibrationRow};
use coilcal::Vec3;

use crate::common;

/// The exit code (-1 if killed by a signal), stdout and stderr of `coilcal ARGS` in `dir`.
fn run(dir: &Path, args: &[&str]) -> (i32, String, String) {
    let r = common::coilcal(dir, args);
    (r.code.unwrap_or(-1), r.stdout, r.stderr)
}

/// Four sensors of two channels on a 10 cm patch; `S2-by` failed.
fn calibration(dir: &Path) {
    let mut rows = Vec::new();
    for s in 0..4 {
        let p = Vec3::new(0.1 * (s % 2) as f64, 0.1 * (s / 2) as f64, 0.05);
        for (k, axis) in [Vec3::x(), Vec3::new(0.0, 0.6, 0.8)].iter().enumerate() {
            let name = format!("S{}-b{}", s + 1, ["x", "y"][k]);
            let failed = name == "S2-by";
            rows.push(CalibrationRow {
                channel: name,
                sensor: format!("S{}", s + 1),
                position: if failed { Vec3::repeat(f64::NAN) } else { p },
                axis: if failed {
                    Vec3::repeat(f64::NAN)
                } else {
                    *axis
                },
                gain: if failed {
                    f64::NAN
                } else {
                    2.0e9 + 1e7 * s as f64
                },
                sd_pos: 1e-4,
                sd_angle: 1e-3,
                sd_gain: 1e-3,
                rel_residual: 1e-3,
                status: if failed { "bad-input" } else { "ok" }.into(),
            });
        }
    }
    io::write_calibration(&dir.join("calibration.tsv"), &rows).unwrap();
}

#[test]
fn fil_export_marks_failed_and_uncalibrated_channels_bad_and_keeps_other_cells() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    calibration(d);
    // FIL's names (S1-X for our S1-bx), a trigger, one OPM we did not calibrate; S4 is missing.
    let mut text = String::from("name\ttype\tunits\tstatus\tlow_cutoff\n");
    for s in 1..=3 {
        for a in ["X", "Y"] {
            text.push_str(&format!("S{s}-{a}\tMEGMAG\tfT\tgood\t0.1\n"));
        }
    }
    text.push_str("S9-X\tMEGMAG\tfT\tgood\t0.1\nTRIG1\tTRIG\tV\tgood\tn/a\n");
    std::fs::write(d.join("rec_channels.tsv"), &text).unwrap();
    let (code, _, err) = run(
        d,
        &["export", "calibration.tsv", "--fil", "rec", "--units", "mm"],
    );
    assert_eq!(code, 0, "{err}");
    assert!(err.contains("S1-bx -> S1-X"), "{err}");
    assert!(err.contains("S4-bx, S4-by"), "{err}");
    let channels = std::fs::read_to_string(d.join("rec_channels.tsv")).unwrap();
    let want = text
        .replace("S2-Y\tMEGMAG\tfT\tgood", "S2-Y\tMEGMAG\tfT\tbad")
        .replace("S9-X\tMEGMAG\tfT\tgood", "S9-X\tMEGMAG\tfT\tbad");
    assert_eq!(channels, want);
    let positions = std::fs::read_to_string(d.join("rec_positions.tsv")).unwrap();
    let lines: Vec<&str> = positions.lines().collect();
    assert_eq!(lines[0], "name\tPx\tPy\tPz\tOx\tOy\tOz");
    // S1-X, S1-Y, S2-X, S3-X, S3-Y (S2-Y failed, S4 is not in the recording), in mm.
    assert_eq!(lines.len(), 6, "{positions}");
    assert_eq!(lines[1], "S1-X\t0\t0\t50\t1\t0\t0");
    assert!(lines[5].starts_with("S3-Y\t0\t100\t50\t"), "{positions}");
}

#[test]
fn refusals_name_the_problem_and_write_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    calibration(d);
    let (code, _, err) = run(d, &["export", "calibration.tsv"]);
    assert_eq!(code, 2);
    assert!(err.contains("nothing to export"), "{err}");
    let (code, _, err) = run(d, &["export", "calibration.tsv", "--fine-cal", "x.dat"]);
    assert_eq!(code, 2);
    assert!(err.contains("--nominal-gain"), "{err}");
    // A 1 cm patch in mm would be read by MNE as cm (spread below 50): refused, and nothing written,
    // neither the positions nor the fine-calibration file of the same command.
    let mut rows = io::read_calibration(&d.join("calibration.tsv")).unwrap();
    for r in &mut rows {
        r.position *= 0.1;
    }
    io::write_calibration(&d.join("small.tsv"), &rows).unwrap();
    let (code, _, err) = run(
        d,
        &[
            "export",
            "small.tsv",
            "--fil",
            "rec",
            "--units",
            "mm",
            "--fine-cal",
            "f.dat",
            "--nominal-gain",
            "2e9",
        ],
    );
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("rec_positions.tsv") && err.contains("--units m"),
        "{err}"
    );
    assert!(!d.join("rec_positions.tsv").exists() && !d.join("f.dat").exists());
}

#[test]
fn fine_calibration_lists_every_recording_channel() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    calibration(d);
    let mut text = String::from("channel\tsensor\tx\ty\tz\tnx\tny\tnz\n");
    for s in 1..=4 {
        for (a, n) in [("x", "1\t0\t0"), ("y", "0\t1\t0")] {
            text.push_str(&format!("S{s}-b{a}\tS{s}\t0.01\t0.02\t0.03\t{n}\n"));
        }
    }
    std::fs::write(d.join("channels.tsv"), text).unwrap();
    let (code, _, err) = run(
        d,
        &[
            "export",
            "calibration.tsv",
            "--fine-cal",
            "sss_cal.dat",
            "--nominal-gain",
            "2e9",
            "--info",
            "channels.tsv",
        ],
    );
    assert_eq!(code, 0, "{err}");
    assert!(
        err.contains("S2-by (calibration status `bad-input`)"),
        "{err}"
    );
    let dat = std::fs::read_to_string(d.join("sss_cal.dat")).unwrap();
    let lines: Vec<&str> = dat.lines().collect();
    assert_eq!(lines.len(), 8);
    // S1-bx: position, ex = ey × ez with ey the in-plane part of S1-by's axis, factor 2e9 / 2e9.
    assert_eq!(
        lines[0],
        "S1-bx 0.000000 0.000000 0.050000 0.000000 0.800000 -0.600000 0.000000 0.600000 0.800000 1.000000 0.000000 0.000000 1.000000"
    );
    // S2-by failed: the CAD geometry (frame from S2-bx's nominal axis) and factor 1.
    assert_eq!(
        lines[3],
        "S2-by 0.010000 0.020000 0.030000 0.000000 0.000000 1.000000 1.000000 0.000000 0.000000 0.000000 1.000000 0.000000 1.000000"
    );
    // S3-bx: factor 2e9 / 2.02e9.
    assert!(
        lines[4].ends_with(&format!(" {:.6}", 2e9 / 2.02e9)),
        "{}",
        lines[4]
    );
}

#[test]
fn fine_calibration_from_a_fil_channels_table_takes_cad_from_its_positions_in_mm() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    calibration(d);
    let mut channels = String::from("name\ttype\tunits\tstatus\n");
    let mut positions = String::from("name\tPx\tPy\tPz\tOx\tOy\tOz\n");
    for s in 1..=4 {
        for (a, o) in [("X", "1\t0\t0"), ("Y", "0\t1\t0")] {
            channels.push_str(&format!("S{s}-{a}\tMEGMAG\tfT\tgood\n"));
            // A 10 cm patch in mm, as FIL writes it.
            positions.push_str(&format!(
                "S{s}-{a}\t{}\t{}\t50\t{o}\n",
                100 * (s % 2),
                100 * (s / 3)
            ));
        }
    }
    channels.push_str("TRIG1\tTRIG\tV\tgood\n");
    std::fs::write(d.join("rec_channels.tsv"), channels).unwrap();
    std::fs::write(d.join("rec_positions.tsv"), positions).unwrap();
    let (code, _, err) = run(
        d,
        &[
            "export",
            "calibration.tsv",
            "--fine-cal",
            "sss_cal.dat",
            "--nominal-gain",
            "2e9",
            "--info",
            "rec_channels.tsv",
        ],
    );
    assert_eq!(code, 0, "{err}");
    let dat = std::fs::read_to_string(d.join("sss_cal.dat")).unwrap();
    let lines: Vec<&str> = dat.lines().collect();
    // Every MEG channel (not the trigger), named as the recording names them.
    assert_eq!(lines.len(), 8, "{dat}");
    assert!(
        lines[0].starts_with("S1-X 0.000000 0.000000 0.050000 "),
        "{dat}"
    );
    // S2-Y failed: its CAD position from rec_positions.tsv, read in mm as MNE reads it.
    assert!(
        lines[3].starts_with("S2-Y 0.000000 0.000000 0.050000 "),
        "{dat}"
    );
    assert!(lines[3].ends_with(" 1.000000"), "{dat}");
    assert!(
        err.contains("S2-Y (calibration status `bad-input`)"),
        "{err}"
    );
}
