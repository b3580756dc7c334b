//! End-to-end tests of `coilcal calibrate --coil-scales`: the real binary in a temporary folder on a
//! simulated paper lab (whose channels.tsv carries the `session` column); scales.tsv, and the
//! refusals (exit 2, nothing written).

use std::path::Path;

use crate::common;
use common::coilcal;

/// Simulates the paper lab into `dir/ds` and fits its coil models.
fn dataset(dir: &Path) {
    coilcal(dir, ["simulate", "--output", "ds"]).assert_ok();
    common::fit_model(dir, "ds/mapping.tsv", "ds/model.json");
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

/// RMS distance (m) of `cal`'s `ok` channels from `truth` after the best rigid alignment, and how
/// many are `ok`.
fn aligned_rms(cal: &Path, truth: &Path) -> (f64, usize) {
    let est = coilcal::io::read_calibration(cal).unwrap();
    let tru = coilcal::io::read_calibration(truth).unwrap();
    let (mut a, mut b) = (Vec::new(), Vec::new());
    for r in est.iter().filter(|r| r.status == "ok") {
        let t = tru.iter().find(|t| t.channel == r.channel).unwrap();
        a.push(r.position);
        b.push(t.position);
    }
    (coilcal::align::umeyama(&a, &b, false).unwrap().rms, a.len())
}

/// `--drives`: the recordings' drive amplitudes refer `--current-sd` to each excitation, the single
/// coils too. On the `paper-realistic` lab, whose ±3 A DAC (LSB 92 µA; LSB/√12 = 26.4 µA) realises
/// the OPMs' single-coil drives of 0.2–2 mA up to ~10 % off and its gradient fields' small currents
/// worse, the scales take what each drive's size allows: the OPMs' positions (after rigid alignment
/// to the truth) go from 0.73 mm with 35 of 48 channels `ok` to 0.33 mm with all 48 (seed 2022).
#[test]
#[ignore = "acceptance run (minutes in a debug build): scripts/test-slow.sh, which CI runs"]
fn drive_amplitudes_size_each_drives_realisation_error() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    common::designed_dataset(d, Some("paper-realistic"), "dx");
    let run = |extra: &[&str], out: &str| {
        let mut args = vec![
            "calibrate",
            "--model",
            "model.json",
            "--responses",
            "dx/responses.tsv",
            "--excitations",
            "exc.tsv",
            "--channels",
            "dx/channels.tsv",
            "--coil-scales",
        ];
        args.extend_from_slice(extra);
        args.extend_from_slice(&["-o", out]);
        coilcal(d, args)
    };
    run(&[], "without.tsv").assert_ok();
    let with = run(
        &[
            "--current-sd",
            "26.4uA",
            "--drives",
            "dx/recordings/opm_bx_coils.json",
            "dx/recordings/opm_by_coils.npy",
            "dx/recordings/opm_bx_excitations.json",
            "dx/recordings/opm_by_excitations.json",
            "dx/recordings/fluxgate_coils.json",
        ],
        "with.tsv",
    );
    with.assert_ok();
    assert!(
        !with.stderr.contains("no recording drives"),
        "{}",
        with.context()
    );
    // The fluxgate's recording drives the same coils 25 times harder, for channels not calibrated
    // here: not used (it would size the OPMs' drives by the fluxgate's).
    assert!(
        with.stderr.contains(
            "none of the channels calibrated here, not used: dx/recordings/fluxgate_coils.json"
        ),
        "{}",
        with.context()
    );
    let truth = d.join("dx/truth.tsv");
    let (before, n0) = aligned_rms(&d.join("without.tsv"), &truth);
    let (after, n1) = aligned_rms(&d.join("with.tsv"), &truth);
    eprintln!("OPM positions {before:e} m ({n0} ok) -> {after:e} m ({n1} ok)");
    assert_eq!(n1, 48);
    assert!(
        n1 >= n0 && after < 0.6 * before,
        "{after:e} m against {before:e} m"
    );

    // The designed excitations' recordings left out: their currents are sized by the scale prior
    // alone, which the log says.
    let part = run(
        &[
            "--current-sd",
            "26.4uA",
            "--drives",
            "dx/recordings/opm_bx_coils.json",
            "dx/recordings/opm_by_coils.json",
        ],
        "part.tsv",
    );
    part.assert_ok();
    assert!(
        part.stderr.contains("no recording drives vsh_l1_m-1"),
        "{}",
        part.context()
    );

    // Refusals, with nothing written: --drives without --current-sd; a recording that is not there;
    // a drive of amplitude 0 (named by its JSON path).
    let json = std::fs::read_to_string(d.join("dx/recordings/opm_bx_coils.json")).unwrap();
    let zero = with_first_amplitude_zero(&json);
    std::fs::write(d.join("zero.json"), zero).unwrap();
    for (extra, says) in [
        (
            vec!["--drives", "dx/recordings/opm_bx_coils.json"],
            "--current-sd",
        ),
        (
            vec!["--current-sd", "26.4uA", "--drives", "nowhere.json"],
            "nowhere.json",
        ),
        (
            vec!["--current-sd", "26.4uA", "--drives", "zero.json"],
            "excitations[0].amplitude",
        ),
    ] {
        let r = run(&extra, "refused.tsv");
        r.check(2);
        assert!(r.stderr.contains(says), "{}", r.context());
        assert!(!d.join("refused.tsv").exists());
    }
    // An output over a recording's sidecar: refused, the sidecar as it was.
    let sidecar = d.join("dx/recordings/opm_bx_coils.json");
    let before = std::fs::read(&sidecar).unwrap();
    let r = run(
        &[
            "--current-sd",
            "26.4uA",
            "--drives",
            "dx/recordings/opm_bx_coils.npy",
        ],
        "dx/recordings/opm_bx_coils.json",
    );
    r.check(2);
    assert_eq!(std::fs::read(&sidecar).unwrap(), before, "{}", r.context());
}

/// `json` with its first drive's amplitude set to 0.
fn with_first_amplitude_zero(json: &str) -> String {
    let mut v: serde_json::Value = serde_json::from_str(json).unwrap();
    v["excitations"][0]["amplitude"] = serde_json::json!(0.0);
    v.to_string()
}
