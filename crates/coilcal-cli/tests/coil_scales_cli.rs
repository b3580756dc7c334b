//! End-to-end tests of `coilcal calibrate --coil-scales`: the real binary in a temporary folder on a
//! simulated paper lab (whose channels.tsv carries the `session` column); scales.tsv, and the
//! refusals (exit 2, nothing written).

use std::path::Path;

mod common;
use common::coilcal;

/// Simulates the paper lab into `dir/ds` and fits its coil models.
fn dataset(dir: &Path) {
    coilcal(dir, ["simulate", "--output", "ds"]).assert_ok();
    coilcal(
        dir,
        [
            "fit-model",
            "ds/mapping.tsv",
            "--lmax",
            "5",
            "-o",
            "ds/model.json",
        ],
    )
    .assert_ok();
}

#[test]
fn coil_scales_write_one_scale_per_coil_and_session() {
    let dir = tempfile::tempdir().unwrap();
    dataset(dir.path());
    let channels = std::fs::read_to_string(dir.path().join("ds/channels.tsv")).unwrap();
    assert!(channels.lines().next().unwrap().ends_with("\tsession"));
    let run = coilcal(
        dir.path(),
        [
            "calibrate",
            "--model",
            "ds/model.json",
            "--responses",
            "ds/responses.tsv",
            "--channels",
            "ds/channels.tsv",
            "--coil-scales",
            "--scale-prior",
            "2%",
            "--scales-output",
            "scales.tsv",
            "-o",
            "calibration.tsv",
        ],
    );
    run.assert_ok();
    assert!(run.stdout.contains("coil scales:"), "{}", run.context());
    assert!(run.stdout.contains("session session3"), "{}", run.context());
    let text = std::fs::read_to_string(dir.path().join("scales.tsv")).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines[0], "session\tcoil\texcitation\tscale\tsd\tchannels");
    // The OPM B_x and B_y sessions, each coil's single-coil drive (no designed excitations given).
    let model = coilcal::io::read_model(&dir.path().join("ds/model.json")).unwrap();
    assert_eq!(lines.len(), 1 + 2 * model.coils.len());
    let mut log_sum = [0.0; 2];
    for line in &lines[1..] {
        let c: Vec<&str> = line.split('\t').collect();
        assert_eq!(c.len(), 6, "{line}");
        // A single-coil drive: the excitation is the coil.
        assert_eq!(c[2], c[1]);
        let (s, sd): (f64, f64) = (c[3].parse().unwrap(), c[4].parse().unwrap());
        // The lab's drift and DAC errors are a few per cent at most.
        assert!((s - 1.0).abs() < 0.05 && sd > 0.0 && sd < 0.01, "{line}");
        log_sum[usize::from(c[0] == "session5")] += s.ln();
    }
    // The gauge: each session's geometric mean is 1.
    assert!(log_sum.iter().all(|x| x.abs() < 1e-9), "{log_sum:?}");
    assert!(dir.path().join("calibration.tsv").exists());
}

/// `coilcal calibrate` on the dataset's model and responses with `extra`, into calibration.tsv.
fn calibrate(dir: &Path, extra: &[&str]) -> common::Run {
    let mut args = vec![
        "calibrate",
        "--model",
        "ds/model.json",
        "--responses",
        "ds/responses.tsv",
    ];
    args.extend_from_slice(extra);
    args.extend_from_slice(&["-o", "calibration.tsv"]);
    coilcal(dir, args)
}

#[test]
fn coil_scales_refusals_write_nothing() {
    let dir = tempfile::tempdir().unwrap();
    dataset(dir.path());
    // One channel alone in its session.
    let text = std::fs::read_to_string(dir.path().join("ds/channels.tsv")).unwrap();
    let mut lines: Vec<String> = text.lines().map(String::from).collect();
    lines[1] = lines[1].replace("\tsession3", "\tlonely");
    std::fs::write(dir.path().join("lonely.tsv"), lines.join("\n") + "\n").unwrap();
    let run = calibrate(
        dir.path(),
        &[
            "--channels",
            "lonely.tsv",
            "--coil-scales",
            "--scales-output",
            "scales.tsv",
        ],
    );
    run.check(2);
    assert!(
        run.stderr.contains("session `lonely` has 1 sensor(s)"),
        "{}",
        run.context()
    );
    assert!(!dir.path().join("calibration.tsv").exists());
    assert!(!dir.path().join("scales.tsv").exists());
    // The scale options need --coil-scales.
    let run = calibrate(dir.path(), &["--scales-output", "scales.tsv"]);
    run.check(2);
    assert!(run.stderr.contains("--coil-scales"), "{}", run.context());
    // A prior that is no size; a designed current's realisation error that is no size.
    for (extra, says) in [
        ("--scale-prior=-1%", "relative size"),
        ("--current-sd=-1uA", "is not a current"),
    ] {
        let run = calibrate(dir.path(), &["--coil-scales", extra]);
        run.check(2);
        assert!(run.stderr.contains(says), "{}", run.context());
        assert!(!dir.path().join("calibration.tsv").exists());
    }
    // A realisation error for a prior that is off, or for designed scales that are not estimated:
    // refused rather than ignored.
    for (extra, says) in [
        ("--scale-prior=none", "--scale-prior none"),
        ("--designed-scales=held", "--designed-scales held"),
    ] {
        let run = calibrate(dir.path(), &["--coil-scales", "--current-sd=9uA", extra]);
        assert!(
            !run.stderr.contains("panicked") && run.code != Some(0),
            "{}",
            run.context()
        );
        assert!(run.stderr.contains(says), "{}", run.context());
        assert!(!dir.path().join("calibration.tsv").exists());
    }
}
