//! `coilcal export`: the FIL files and the fine-calibration file, its refusals and its all-or-nothing
//! writes. (That MNE-Python reads these files right is tested in python/tests with the real MNE.)

use std::path::Path;

use coilcal::io;
use coilcal::types::CalibrationRow;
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
fn fil_export_writes_failed_channels_with_their_nominal_geometry_from_channels() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    calibration(d);
    let mut text = String::from("name\ttype\tunits\tstatus\n");
    for s in 1..=4 {
        for a in ["X", "Y"] {
            text.push_str(&format!("S{s}-{a}\tMEGMAG\tfT\tgood\n"));
        }
    }
    std::fs::write(d.join("rec_channels.tsv"), &text).unwrap();
    // Without --channels the failed S2-by has no line, and a note says what to give.
    let (code, _, err) = run(d, &["export", "calibration.tsv", "--fil", "rec"]);
    assert_eq!(code, 0, "{err}");
    assert!(err.contains("give --channels channels.tsv"), "{err}");
    let without = std::fs::read_to_string(d.join("rec_positions.tsv")).unwrap();
    assert!(!without.contains("S2-Y"), "{without}");
    let mut cad = String::from("channel\tsensor\tx\ty\tz\tnx\tny\tnz\n");
    for s in 1..=4 {
        for a in ["x", "y"] {
            cad.push_str(&format!("S{s}-b{a}\tS{s}\t0.1\t0.2\t0.05\t0\t0\t1\n"));
        }
    }
    std::fs::write(d.join("channels.tsv"), &cad).unwrap();
    let (code, _, err) = run(
        d,
        &[
            "export",
            "calibration.tsv",
            "--fil",
            "rec",
            "--channels",
            "channels.tsv",
        ],
    );
    assert_eq!(code, 0, "{err}");
    assert!(
        err.contains("1 failed channels written to") && err.contains("S2-Y"),
        "{err}"
    );
    let positions = std::fs::read_to_string(d.join("rec_positions.tsv")).unwrap();
    // The ok channels' lines as before, S2-Y in its place with the nominal geometry; still bad.
    let want: Vec<String> = without
        .lines()
        .map(String::from)
        .flat_map(|l| {
            let extra = l
                .starts_with("S2-X")
                .then(|| "S2-Y\t0.1\t0.2\t0.05\t0\t0\t1".to_string());
            std::iter::once(l).chain(extra)
        })
        .collect();
    assert_eq!(positions.lines().collect::<Vec<_>>(), want);
    let channels = std::fs::read_to_string(d.join("rec_channels.tsv")).unwrap();
    assert!(channels.contains("S2-Y\tMEGMAG\tfT\tbad"), "{channels}");
    // --channels is for --fil.
    let (code, _, err) = run(
        d,
        &[
            "export",
            "calibration.tsv",
            "--fine-cal",
            "x.dat",
            "--nominal-gain",
            "2e9",
            "--channels",
            "channels.tsv",
        ],
    );
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("--channels"), "{err}");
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
        err.contains("rec_positions.tsv") && err.contains("write them in metres"),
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

/// The fine-calibration file's factor of each line.
fn factors(dat: &str) -> Vec<f64> {
    dat.lines()
        .map(|l| l.rsplit(' ').next().unwrap().parse().unwrap())
        .collect()
}

/// `coilcal export CALIBRATION --fine-cal sss_cal.dat --nominal-gain GAIN EXTRA...` in `d`.
fn fine_cal(d: &Path, calibration: &str, gain: &str, extra: &[&str]) -> (i32, String, String) {
    let mut args = vec![
        "export",
        calibration,
        "--fine-cal",
        "sss_cal.dat",
        "--nominal-gain",
        gain,
    ];
    args.extend(extra);
    run(d, &args)
}

/// A temporary folder holding [`calibration`]'s calibration.tsv.
fn calibrated() -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    calibration(dir.path());
    dir
}

/// Asserts that `run` was refused as bad input (exit 2) with a message holding each of `needles`,
/// and that none of `outputs` (in `d`) was written.
fn assert_refused(d: &Path, run: (i32, String, String), needles: &[&str], outputs: &[&str]) {
    let (code, _, err) = run;
    assert_eq!(code, 2, "{err}");
    for n in needles {
        assert!(err.contains(n), "`{n}` not in: {err}");
    }
    for o in outputs {
        assert!(!d.join(o).exists(), "{o} written: {err}");
    }
}

#[test]
fn fine_cal_refuses_factors_of_a_nominal_gain_in_v_per_nt() {
    let dir = calibrated();
    let d = dir.path();
    // 1 and 2.7 (V/nT given as V/T) made every factor 0.000000: maxwell_filter zeroed every channel.
    for gain in ["1", "2.7"] {
        let r = fine_cal(d, "calibration.tsv", gain, &[]);
        let needles = [
            "7 fine-calibration factors",
            "S1-bx (gain 2.000e9 V/T, factor ",
            "1e-9 times",
            "V/nT",
            "--allow-large-factors",
        ];
        assert_refused(d, r, &needles, &["sss_cal.dat"]);
        // Allowing large factors does not write factors that six decimals turn into zero.
        let r = fine_cal(d, "calibration.tsv", gain, &["--allow-large-factors"]);
        let needles = ["six decimals", "written 0.000000)", "V/nT"];
        assert_refused(d, r, &needles, &["sss_cal.dat"]);
    }
}

#[test]
fn fine_cal_refuses_factors_outside_half_to_two_unless_allowed() {
    let dir = calibrated();
    let d = dir.path();
    // 4.2e9 V/T against gains 2.00e9..2.03e9: factors 2.07..2.1, just outside.
    let r = fine_cal(d, "calibration.tsv", "4.2e9", &[]);
    let needles = [
        "S1-bx (gain 2.000e9 V/T, factor 2.1)",
        "nominal gain is the gain (V/T)",
    ];
    assert_refused(d, r, &needles, &["sss_cal.dat"]);
    // Allowed, every factor is nominal / gain.
    let (code, _, err) = fine_cal(d, "calibration.tsv", "4.2e9", &["--allow-large-factors"]);
    assert_eq!(code, 0, "{err}");
    assert!(err.contains("warning: 7 factors outside 0.5 to 2"), "{err}");
    let dat = std::fs::read_to_string(d.join("sss_cal.dat")).unwrap();
    let rows = io::read_calibration(&d.join("calibration.tsv")).unwrap();
    let want: Vec<f64> = rows
        .iter()
        .filter(|r| r.status == "ok")
        .map(|r| 4.2e9 / r.gain)
        .collect();
    let got = factors(&dat);
    assert_eq!(got.len(), want.len());
    for (g, w) in got.iter().zip(&want) {
        assert!((g - w).abs() <= 5e-7, "{g} {w}");
    }
    // Within the range nothing needs allowing.
    let (code, _, err) = fine_cal(d, "calibration.tsv", "1.5e9", &[]);
    assert_eq!(code, 0, "{err}");
    assert!(!err.contains("warning"), "{err}");
    // --allow-large-factors is for --fine-cal only.
    let args = [
        "export",
        "calibration.tsv",
        "--fil",
        "rec",
        "--allow-large-factors",
    ];
    assert_refused(
        d,
        run(d, &args),
        &["for --fine-cal"],
        &["rec_positions.tsv"],
    );
}

#[test]
fn fine_cal_refuses_gains_that_are_not_positive_and_finite() {
    let dir = calibrated();
    let d = dir.path();
    let rows = io::read_calibration(&d.join("calibration.tsv")).unwrap();
    // A gain of 0 wrote `inf`, a negative one a negative factor, `n/a` NaN, all with exit 0.
    for (gain, shown) in [
        (0.0, "gain 0 V/T"),
        (-2.2e9, "gain -2.200e9 V/T"),
        (f64::NAN, "gain NaN V/T"),
    ] {
        let mut rows = rows.clone();
        rows[2].gain = gain;
        io::write_calibration(&d.join("damaged.tsv"), &rows).unwrap();
        let named = format!("S2-bx ({shown}");
        for extra in [&[][..], &["--allow-large-factors"][..]] {
            let r = fine_cal(d, "damaged.tsv", "2e9", extra);
            assert_refused(d, r, &[&named, "not a positive finite"], &["sss_cal.dat"]);
        }
    }
}

#[test]
fn fine_cal_refuses_names_that_are_one_without_whitespace() {
    let dir = calibrated();
    let d = dir.path();
    let mut rows = io::read_calibration(&d.join("calibration.tsv")).unwrap();
    rows[0].channel = "S1A bx".into();
    rows[2].channel = "S1Ab x".into();
    io::write_calibration(&d.join("spaced.tsv"), &rows).unwrap();
    let r = fine_cal(d, "spaced.tsv", "2e9", &[]);
    let needles = ["`S1A bx` and `S1Ab x` both become `S1Abx`"];
    assert_refused(d, r, &needles, &["sss_cal.dat"]);
    // One of them alone is written without its whitespace.
    rows.remove(2);
    io::write_calibration(&d.join("spaced.tsv"), &rows).unwrap();
    let (code, _, err) = fine_cal(d, "spaced.tsv", "2e9", &[]);
    assert_eq!(code, 0, "{err}");
    let dat = std::fs::read_to_string(d.join("sss_cal.dat")).unwrap();
    assert!(dat.starts_with("S1Abx "), "{dat}");
}
#[test]
fn fil_export_sets_good_again_the_channels_an_earlier_export_marked_bad() {
    let dir = calibrated();
    let d = dir.path();
    // An earlier export (of a failed calibration) left every channel bad; the trigger is bad too,
    // for a reason of the lab's.
    let mut text = String::from("name\ttype\tunits\tstatus\tstatus_description\n");
    for s in 1..=3 {
        for a in ["X", "Y"] {
            text.push_str(&format!(
                "S{s}-{a}\tMEGMAG\tfT\tbad\tcoilcal calibration: poor-fit\n"
            ));
        }
    }
    text.push_str("S9-X\tMEGMAG\tfT\tgood\tn/a\nTRIG1\tTRIG\tV\tbad\tno cable\n");
    std::fs::write(d.join("rec_channels.tsv"), &text).unwrap();
    let (code, _, err) = run(d, &["export", "calibration.tsv", "--fil", "rec"]);
    assert_eq!(code, 0, "{err}");
    let channels = std::fs::read_to_string(d.join("rec_channels.tsv")).unwrap();
    let status: Vec<(&str, &str, &str)> = channels
        .lines()
        .skip(1)
        .map(|l| {
            let c: Vec<&str> = l.split('\t').collect();
            (c[0], c[3], c[4])
        })
        .collect();
    let want = [
        ("S1-X", "good", "n/a"),
        ("S1-Y", "good", "n/a"),
        ("S2-X", "good", "n/a"),
        ("S2-Y", "bad", "coilcal calibration: bad-input"),
        ("S3-X", "good", "n/a"),
        ("S3-Y", "good", "n/a"),
        ("S9-X", "bad", "coilcal calibration: not calibrated"),
        ("TRIG1", "bad", "no cable"),
    ];
    assert_eq!(status, want);
    assert!(
        err.contains("5 channels set to status good and 2 to status bad"),
        "{err}"
    );
    assert!(
        err.contains("6 statuses changed: S1-X bad -> good,") && err.contains("S9-X good -> bad"),
        "{err}"
    );
    // Exporting again changes nothing.
    let (code, _, err) = run(d, &["export", "calibration.tsv", "--fil", "rec"]);
    assert_eq!(code, 0, "{err}");
    assert_eq!(
        std::fs::read_to_string(d.join("rec_channels.tsv")).unwrap(),
        channels
    );
    assert!(!err.contains("statuses changed"), "{err}");
}

#[test]
fn fiducials_that_define_no_head_frame_or_repeat_a_key_are_refused() {
    let dir = calibrated();
    let d = dir.path();
    let mut text = String::from("source\tx\ty\tz\tmx\tmy\tmz\tgof\n");
    for (n, p) in [
        ("nas", "0.01\t-0.09\t0.05"),
        ("lpa", "-0.06\t-0.02\t0.05"),
        ("rpa", "0.08\t-0.02\t0.05"),
        // On the line through lpa and rpa, 0.2 mm off it.
        ("mid", "0.01\t-0.0198\t0.05"),
    ] {
        text.push_str(&format!("{n}\t{p}\t0\t0\t1e-9\t1\n"));
    }
    std::fs::write(d.join("dipoles.tsv"), text).unwrap();
    let export = |fiducials: &str| {
        run(
            d,
            &[
                "export",
                "calibration.tsv",
                "--fil",
                "rec",
                "--dipoles",
                "dipoles.tsv",
                "--fiducials",
                fiducials,
            ],
        )
    };
    for (fiducials, why) in [
        (
            "nas=nas,lpa=lpa,rpa=lpa",
            "lpa and rpa are one point (0 mm apart)",
        ),
        (
            "nas=mid,lpa=lpa,rpa=rpa",
            "on one line (the nasion is 0.2 mm from",
        ),
        (
            "nas=nas,lpa=lpa,rpa=rpa,rpa=mid",
            "--fiducials gives rpa twice (`rpa` and `mid`)",
        ),
        ("nasion=nas,lpa=lpa,nas=rpa,rpa=rpa", "gives nas twice"),
    ] {
        let outputs = ["rec_positions.tsv", "rec_coordsystem.json"];
        assert_refused(d, export(fiducials), &[why], &outputs);
    }
    let (code, _, err) = export("nas=nas,lpa=lpa,rpa=rpa");
    assert_eq!(code, 0, "{err}");
    assert!(d.join("rec_coordsystem.json").exists());
}
