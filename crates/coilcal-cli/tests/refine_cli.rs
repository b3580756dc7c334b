//! End-to-end tests of `coilcal fit-model --refine-placements`: the real binary in a temporary folder
//! on the quick-start mapping; its outputs (model.json's `fit.refinement`, placements.tsv) and its
//! refusals (exit 2, nothing written).

use std::ffi::OsStr;
use std::path::{Path, PathBuf};

use crate::common;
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
    // The frame's scale, which the readings cannot tell: its sd for the placements' errors as the
    // refinement finds them, said and kept. The quick start's placements are exact, so it is the
    // corrections' posterior alone (0.018 %), far below the 0.1 % that errors of the prior's size
    // (0.5 mm per axis) would leave (`RefineReport::scale_sd`).
    assert!(
        out.contains("scale: the readings cannot tell a dilation"),
        "{out}"
    );
    let sd = r.scale_sd.expect("fit.refinement.scale_sd is written");
    assert!((5e-5..5e-4).contains(&sd), "scale sd {sd}");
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

/// RMS over `cal`'s `ok` channels of |r̂ − r| / (√3 sd_pos) against `truth`, after the best rigid
/// alignment (the frame's own rigid offset, which no calibration can know, left out).
fn aligned_position_z(cal: &Path, truth: &Path) -> f64 {
    let est = coilcal::io::read_calibration(cal).unwrap();
    let tru = coilcal::io::read_calibration(truth).unwrap();
    let ok: Vec<_> = est.iter().filter(|r| r.status == "ok").collect();
    let a: Vec<_> = ok.iter().map(|r| r.position).collect();
    let b: Vec<_> = ok
        .iter()
        .map(|r| {
            tru.iter()
                .find(|t| t.channel == r.channel)
                .unwrap()
                .position
        })
        .collect();
    let fit = coilcal::align::umeyama(&a, &b, false).unwrap();
    let z2: f64 = ok
        .iter()
        .zip(a.iter().zip(&b))
        .map(|(r, (p, q))| ((fit.apply(p) - q).norm() / (3f64.sqrt() * r.sd_pos)).powi(2))
        .sum();
    (z2 / ok.len() as f64).sqrt()
}

/// The frame's scale in the calibration's sd: with placement refinement (the default priors, wider
/// than the simulated lab's errors) and coil scales, the OPMs' positions are off mostly by the
/// dilation the jig leaves (0.23 % sd, from the placements' and the probe elements' spread as the
/// refinement finds them: the priors' sizes would give 0.59 %); `calibrate` adds it to their sd
/// (`fit.refinement.scale_sd`), and the positions are then within their sd. A model without the
/// record (`scale_sd` null) gives sd far too small.
#[test]
fn the_frames_scale_is_in_the_position_sd() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let ok = |args: &[&str]| {
        let (code, out) = coilcal(d, args);
        assert_eq!(code, Some(0), "{out}");
        out
    };
    ok(&["simulate", "-o", "ds"]);
    let out = ok(&[
        "fit-model",
        "ds/mapping.tsv",
        "--lmax",
        "5",
        "--refine-placements",
        "--refine-sensor",
        "-o",
        "refined.json",
    ]);
    assert!(out.contains("uncertain by 0.2"), "{out}");
    let text = std::fs::read_to_string(d.join("refined.json")).unwrap();
    let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();
    let sd = v["fit"]["refinement"]["scale_sd"].as_f64().unwrap();
    assert!((1.5e-3..3e-3).contains(&sd), "scale sd {sd}");
    v["fit"]["refinement"]["scale_sd"] = serde_json::Value::Null;
    // The frame's pose (a rigid motion, which the alignment takes out) held at zero in both, so that
    // the scale alone differs.
    v["fit"]["refinement"]["frame_sd"] = serde_json::json!([0.0, 0.0]);
    let mut refined = v.clone();
    refined["fit"]["refinement"]["scale_sd"] = serde_json::from_str::<serde_json::Value>(&text)
        .unwrap()["fit"]["refinement"]["scale_sd"]
        .clone();
    std::fs::write(d.join("refined.json"), refined.to_string()).unwrap();
    std::fs::write(d.join("unrecorded.json"), v.to_string()).unwrap();
    let mut z = Vec::new();
    for model in ["refined.json", "unrecorded.json"] {
        let out = ok(&[
            "calibrate",
            "--model",
            model,
            "--responses",
            "ds/responses.tsv",
            "--channels",
            "ds/channels.tsv",
            "--coil-scales",
            "-o",
            "cal.tsv",
        ]);
        assert_eq!(
            out.contains("which the position sd include"),
            model == "refined.json",
            "{out}"
        );
        z.push(aligned_position_z(
            &d.join("cal.tsv"),
            &d.join("ds/truth.tsv"),
        ));
    }
    eprintln!(
        "RMS position z after a rigid alignment: {:.2} with the frame's scale, {:.2} without",
        z[0], z[1]
    );
    assert!(z[0] < 1.5 && z[1] > 2.5, "{z:?}");
    // A centre that is no point is refused at its JSON path, nothing written.
    v["fit"]["refinement"]["scale_sd"] = serde_json::json!(0.002);
    v["fit"]["refinement"]["scale_centre"] = serde_json::json!([0.01, 0.02]);
    std::fs::write(d.join("bad.json"), v.to_string()).unwrap();
    let (code, out) = coilcal(
        d,
        [
            "calibrate",
            "--model",
            "bad.json",
            "--responses",
            "ds/responses.tsv",
            "-o",
            "bad.tsv",
        ],
    );
    assert_eq!(code, Some(2), "{out}");
    assert!(out.contains("fit.refinement.scale_centre"), "{out}");
    assert!(!d.join("bad.tsv").exists());
}
