//! End-to-end tests of `coilcal fit-model --refine-placements`: the real binary in a temporary folder
//! on the quick-start mapping; its outputs (model.json's `fit.refinement`, placements.tsv) and its
//! refusals (exit 2, nothing written).

use std::ffi::OsStr;
use std::path::{Path, PathBuf};

mod common;
use common::coilcal_text as coilcal;

fn mapping() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../examples/quickstart/mapping.tsv")
}

#[test]
fn refine_placements_writes_the_corrections_and_records_them_in_the_model() {
    let dir = tempfile::tempdir().unwrap();
    let m = mapping();
    let (code, out) = coilcal(
        dir.path(),
        [
            OsStr::new("fit-model"),
            m.as_os_str(),
            OsStr::new("--refine-placements"),
            OsStr::new("--pose-prior"),
            OsStr::new("0.5mm,0.5deg"),
            OsStr::new("--placements-output"),
            OsStr::new("placements.tsv"),
            OsStr::new("-o"),
            OsStr::new("model.json"),
        ],
    );
    assert_eq!(code, Some(0), "{out}");
    assert!(out.contains("placement refinement:"), "{out}");
    assert!(out.contains("CV nRMSE"), "{out}");
    let model = coilcal::io::read_model(&dir.path().join("model.json")).unwrap();
    let r = model.fit.refinement.expect("fit.refinement is written");
    assert!((r.prior_position - 5e-4).abs() < 1e-12);
    assert!((r.prior_angle - 0.5f64.to_radians()).abs() < 1e-12);
    assert!(r.cv_nrmse_before.is_some() && r.cv_nrmse_after.is_some());
    // The frame's scale, which the readings cannot tell: its sd for the 0.5 mm prior, said and kept
    // (the paper lab's 108 placements: 0.1 % for 0.5 mm per axis, `RefineReport::scale_sd`).
    assert!(
        out.contains("scale: the readings cannot tell a dilation"),
        "{out}"
    );
    let sd = r.scale_sd.expect("fit.refinement.scale_sd is written");
    assert!((5e-4..2e-3).contains(&sd), "scale sd {sd}");
    let text = std::fs::read_to_string(dir.path().join("placements.tsv")).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), r.placements + 1);
    assert!(lines[0].starts_with("placement\treadings\tcx\tcy\tcz\ttx\tty\ttz\twx\twy\twz"));
    // Every row: 17 cells, the numbers finite, and the stated translation the length of t.
    for line in &lines[1..] {
        let cells: Vec<&str> = line.split('\t').collect();
        assert_eq!(cells.len(), 17, "{line}");
        let x: Vec<f64> = cells[2..].iter().map(|c| c.parse().unwrap()).collect();
        assert!(x.iter().all(|v| v.is_finite()));
        let t = (x[3] * x[3] + x[4] * x[4] + x[5] * x[5]).sqrt();
        assert!((t - x[9]).abs() <= 1e-12 + 1e-9 * t, "{line}");
    }
}

#[test]
fn refine_placements_refusals_write_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let m = mapping();
    let run = |extra: &[&str]| {
        let mut args: Vec<&OsStr> = vec![OsStr::new("fit-model"), m.as_os_str()];
        args.extend(extra.iter().map(OsStr::new));
        args.extend([OsStr::new("-o"), OsStr::new("model.json")]);
        coilcal(dir.path(), args)
    };
    // An unknown reference placement: exit 2, named.
    let (code, out) = run(&["--refine-placements", "--reference-placement", "nope"]);
    assert_eq!(code, Some(2), "{out}");
    assert!(out.contains("`nope` is not a placement"), "{out}");
    // A prior without units, and refinement options without --refine-placements.
    let (code, out) = run(&["--refine-placements", "--pose-prior", "1,1"]);
    assert_eq!(code, Some(2), "{out}");
    assert!(out.contains("POSITION,ANGLE"), "{out}");
    let (code, out) = run(&["--placements-output", "p.tsv"]);
    assert_eq!(code, Some(2), "{out}");
    // The corrections table may not be the mapping itself.
    let (code, out) = run(&[
        "--refine-placements",
        "--placements-output",
        m.to_str().unwrap(),
    ]);
    assert_eq!(code, Some(2), "{out}");
    assert!(out.contains("also an input"), "{out}");
    assert!(!dir.path().join("model.json").exists());
    assert!(!dir.path().join("p.tsv").exists());
}

#[test]
fn refine_sensor_writes_the_element_corrections() {
    let dir = tempfile::tempdir().unwrap();
    let m = mapping();
    let (code, out) = coilcal(
        dir.path(),
        [
            OsStr::new("fit-model"),
            m.as_os_str(),
            OsStr::new("--refine-placements"),
            OsStr::new("--refine-sensor"),
            OsStr::new("--sensor-prior"),
            OsStr::new("0.5mm,0.5deg,0.5%"),
            OsStr::new("--sensor-output"),
            OsStr::new("sensor.tsv"),
            OsStr::new("-o"),
            OsStr::new("model.json"),
        ],
    );
    assert_eq!(code, Some(0), "{out}");
    assert!(out.contains("reference magnetometer (3 elements"), "{out}");
    let text = std::fs::read_to_string(dir.path().join("sensor.tsv")).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 4, "{text}");
    assert!(
        lines[0].starts_with("element\tox\toy\toz\tdx\tdy\tdz\tax\tay\taz\tnx\tny\tnz\ttilt\tgain")
    );
    // The gauge: the offsets and the gains have mean zero; the axes are unit vectors.
    let rows: Vec<Vec<f64>> = lines[1..]
        .iter()
        .map(|l| l.split('\t').map(|c| c.parse().unwrap()).collect())
        .collect();
    for r in &rows {
        assert_eq!(r.len(), 18);
        assert!(r.iter().all(|v| v.is_finite()));
        assert!(((r[10] * r[10] + r[11] * r[11] + r[12] * r[12]).sqrt() - 1.0).abs() < 1e-9);
    }
    for col in [4, 5, 6, 14] {
        let sum: f64 = rows.iter().map(|r| r[col]).sum();
        assert!(sum.abs() < 1e-9, "column {col}: {sum}");
    }
    // Refusals: a gain prior without a value, and sensor options without --refine-sensor.
    for extra in [
        &[
            "--refine-placements",
            "--refine-sensor",
            "--sensor-prior",
            "1mm,1deg",
        ][..],
        &["--refine-placements", "--sensor-output", "s.tsv"][..],
        &["--refine-sensor"][..],
    ] {
        let mut args: Vec<&OsStr> = vec![OsStr::new("fit-model"), m.as_os_str()];
        args.extend(extra.iter().map(OsStr::new));
        args.extend([OsStr::new("-o"), OsStr::new("other.json")]);
        let (code, out) = coilcal(dir.path(), args);
        assert_eq!(code, Some(2), "{extra:?}: {out}");
    }
    assert!(!dir.path().join("other.json").exists());
    assert!(!dir.path().join("s.tsv").exists());
}
