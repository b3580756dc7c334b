//! `coilcal self-calibrate` end to end on the simulated paper lab: the files it writes, their
//! accuracy against the truth, a reference set that cannot fix the gauge refused with nothing
//! written, and a reference given off its true place found out.

use std::path::Path;

use coilcal::io;

use crate::common;

/// The simulated dataset and a mapping-based model in `dir`; a references table of the truth rows of
/// `sensors`.
fn setup(dir: &Path, sensors: &[&str]) {
    common::coilcal(dir, ["simulate", "-o", "ds"]).assert_ok();
    common::fit_model(dir, "ds/mapping.tsv", "model.json");
    let truth = std::fs::read_to_string(dir.join("ds/truth.tsv")).unwrap();
    let mut lines = truth.lines();
    let mut out = vec![lines.next().unwrap().to_string()];
    out.extend(
        lines
            .filter(|l| sensors.iter().any(|s| l.starts_with(&format!("{s}-"))))
            .map(str::to_string),
    );
    std::fs::write(dir.join("refs.tsv"), out.join("\n") + "\n").unwrap();
}

#[test]
fn self_calibrates_the_paper_array_from_the_mapping_model() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    setup(d, &["S1A", "S4D", "S6B", "S3C"]);
    let run = self_calibrate(d, &["--model-output", "sc_model.json"]);
    run.assert_ok();
    assert!(
        run.stdout.contains("the references fix these 8"),
        "{}",
        run.text()
    );
    // The four reference sensors agree with each other and the data.
    assert!(
        run.stdout.contains(
            "reference check: each of 4 reference sensors, freed and refitted, lands within 7 sd"
        ),
        "{}",
        run.text()
    );
    // The lab's drift between sessions and its other error sources leave ~0.6 mm (the start, from
    // the mapping model, 0.5 mm); a failed fit would be centimetres off.
    let rms = rms_position_error(d);
    assert!(rms < 1.5e-3, "RMS position error {rms} m");
    // The references are written as given.
    let cal = io::read_calibration(&d.join("cal.tsv")).unwrap();
    let truth = io::read_calibration(&d.join("ds/truth.tsv")).unwrap();
    let s1a = cal.iter().find(|c| c.channel == "S1A-bx").unwrap();
    let t1a = truth.iter().find(|c| c.channel == "S1A-bx").unwrap();
    assert_eq!(s1a.position, t1a.position);
    assert_eq!(s1a.sd_pos, 0.0);
    // The model reads back as a model.json of 17 coils at lmax 4.
    let m = io::read_model(&d.join("sc_model.json")).unwrap();
    assert_eq!((m.lmax, m.coils.len()), (4, 17));
}

/// `self-calibrate` of the dataset of [`setup`] from the mapping model at lmax 4 into `cal.tsv`,
/// with `extra` options.
fn self_calibrate(d: &Path, extra: &[&str]) -> common::Run {
    let mut args = vec![
        "self-calibrate",
        "--responses",
        "ds/responses.tsv",
        "--references",
        "refs.tsv",
        "--channels",
        "ds/channels.tsv",
        "--model",
        "model.json",
        "--lmax",
        "4",
        "-o",
        "cal.tsv",
    ];
    args.extend_from_slice(extra);
    common::coilcal(d, args)
}

/// RMS position error of `cal.tsv` against the truth (m), every channel `ok`.
fn rms_position_error(d: &Path) -> f64 {
    let cal = io::read_calibration(&d.join("cal.tsv")).unwrap();
    let truth = io::read_calibration(&d.join("ds/truth.tsv")).unwrap();
    assert_eq!(cal.len(), 48);
    let mut sum = 0.0;
    for (c, t) in cal.iter().zip(&truth) {
        assert_eq!(c.channel, t.channel);
        assert_eq!(c.status, "ok", "{}", c.channel);
        sum += (c.position - t.position).norm_squared();
    }
    (sum / 48.0).sqrt()
}

#[test]
#[ignore = "acceptance run (minutes in a debug build): scripts/test-slow.sh, which CI runs"]
fn sessions_from_the_channels_table_get_their_own_coil_currents() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    setup(d, &["S1A", "S4D", "S6B", "S3C"]);
    // simulate writes the B_x (session3) and B_y (session5) sessions into channels.tsv.
    let run = self_calibrate(d, &["--sessions", "--common-drift"]);
    run.assert_ok();
    assert!(run.stdout.contains("2 recordings"), "{}", run.text());
    let rms = rms_position_error(d);
    assert!(rms < 1.5e-3, "RMS position error {rms} m");
    // --sessions needs the table that holds them.
    let run = common::coilcal(
        d,
        [
            "self-calibrate",
            "--responses",
            "ds/responses.tsv",
            "--references",
            "refs.tsv",
            "--sessions",
            "-o",
            "cal2.tsv",
        ],
    );
    assert_eq!(run.code, Some(2), "{}", run.text());
    assert!(run.stderr.contains("--channels"), "{}", run.text());
    assert!(!d.join("cal2.tsv").exists());
}

#[test]
fn one_reference_sensor_is_refused_naming_the_free_dilation() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    setup(d, &["S1A"]);
    let run = common::coilcal(
        d,
        [
            "self-calibrate",
            "--responses",
            "ds/responses.tsv",
            "--references",
            "refs.tsv",
            "--channels",
            "ds/channels.tsv",
            "--model",
            "model.json",
            "-o",
            "cal.tsv",
        ],
    );
    assert_ne!(run.code, Some(0), "{}", run.text());
    assert!(run.stderr.contains("dilation about"), "{}", run.text());
    assert!(!d.join("cal.tsv").exists());
    // A reference without a gain: refused naming the file, the channel and its row.
    let text = std::fs::read_to_string(d.join("refs.tsv")).unwrap();
    let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
    let gain = lines[0].split('\t').position(|c| c == "gain").unwrap();
    let mut cells: Vec<String> = lines[1].split('\t').map(str::to_string).collect();
    cells[gain] = "n/a".into();
    lines[1] = cells.join("\t");
    std::fs::write(d.join("refs.tsv"), lines.join("\n") + "\n").unwrap();
    let run = common::coilcal(
        d,
        [
            "self-calibrate",
            "--responses",
            "ds/responses.tsv",
            "--references",
            "refs.tsv",
            "-o",
            "cal.tsv",
        ],
    );
    assert_eq!(run.code, Some(2), "{}", run.text());
    assert!(
        run.stderr.contains("refs.tsv")
            && run.stderr.contains("S1A-bx")
            && run.stderr.contains("data row 1"),
        "{}",
        run.text()
    );
    // An output that is an input.
    let run = common::coilcal(
        d,
        [
            "self-calibrate",
            "--responses",
            "ds/responses.tsv",
            "--references",
            "refs.tsv",
            "-o",
            "refs.tsv",
        ],
    );
    assert_eq!(run.code, Some(2), "{}", run.text());
    assert!(run.stderr.contains("also an input"), "{}", run.text());
}

/// One reference sensor's rows in refs.tsv 3 mm off its true place: the reference check names it,
/// and no other channel is `ok` (each would be, unchecked); `--reference-check off` skips it.
#[test]
fn a_reference_given_off_its_place_fails_the_reference_check() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    setup(d, &["S1A", "S4D", "S6B", "S3C"]);
    let text = std::fs::read_to_string(d.join("refs.tsv")).unwrap();
    let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
    let x = lines[0].split('\t').position(|c| c == "x").unwrap();
    for l in lines.iter_mut().skip(1).filter(|l| l.starts_with("S6B-")) {
        let mut cells: Vec<String> = l.split('\t').map(str::to_string).collect();
        cells[x] = (cells[x].parse::<f64>().unwrap() + 3e-3).to_string();
        *l = cells.join("\t");
    }
    std::fs::write(d.join("refs.tsv"), lines.join("\n") + "\n").unwrap();
    let run = self_calibrate(d, &[]);
    run.assert_ok();
    assert!(
        run.stderr.contains("warning: reference check failed")
            && run.stderr.contains("freed, reference S6B fits"),
        "{}",
        run.text()
    );
    let cal = io::read_calibration(&d.join("cal.tsv")).unwrap();
    let is_ref = |c: &str| {
        ["S1A-", "S4D-", "S6B-", "S3C-"]
            .iter()
            .any(|s| c.starts_with(s))
    };
    for c in cal.iter().filter(|c| !is_ref(&c.channel)) {
        assert_eq!(c.status, "poor-fit", "{}", c.channel);
    }
    // The 40 are said once, with the reason.
    assert!(
        run.stderr.contains("poor-fit: 40 channels (")
            && run.stderr.contains("the references disagree with the data"),
        "{}",
        run.text()
    );
    // Unchecked, nothing names S6B, and no free channel is `ok` either: nothing verified them.
    let run = self_calibrate(d, &["--reference-check", "off"]);
    run.assert_ok();
    assert!(!run.text().contains("S6B"), "{}", run.text());
    assert!(
        run.stderr.contains("unverified: 40 channels (")
            && run.stderr.contains("the reference check was turned off"),
        "{}",
        run.text()
    );
    let cal = io::read_calibration(&d.join("cal.tsv")).unwrap();
    for c in &cal {
        let want = if is_ref(&c.channel) {
            "ok"
        } else {
            "unverified"
        };
        assert_eq!(c.status, want, "{}", c.channel);
    }
}

/// Two reference sensors fix the gauge but cannot be checked against each other: no free channel
/// is `ok`, however far off it is (before, many were `ok` more than 1 mm, 1° or 1 % off). They are
/// `unverified`, with their estimates and sd, and the run says why.
#[test]
fn with_two_reference_sensors_no_free_channel_is_ok() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    setup(d, &["S1A", "S6B"]);
    let run = self_calibrate(d, &[]);
    run.assert_ok();
    assert!(
        run.stderr
            .contains("could not be checked against each other (2 reference sensors")
            && run.stderr.contains("they are `unverified`"),
        "{}",
        run.text()
    );
    let cal = io::read_calibration(&d.join("cal.tsv")).unwrap();
    let truth = io::read_calibration(&d.join("ds/truth.tsv")).unwrap();
    let mut far = 0;
    for (c, t) in cal.iter().zip(&truth) {
        assert_eq!(c.channel, t.channel);
        if c.channel.starts_with("S1A-") || c.channel.starts_with("S6B-") {
            continue;
        }
        assert_eq!(c.status, "unverified", "{}", c.channel);
        assert!(c.position.iter().all(|x| x.is_finite()) && c.sd_pos > 0.0);
        let off = (c.position - t.position).norm() > 1e-3
            || c.axis.angle(&t.axis) > 1f64.to_radians()
            || (c.gain / t.gain - 1.0).abs() > 0.01;
        far += usize::from(off);
    }
    // What the status guards against: free channels far off after a fit that passed (37 of 44
    // here, each `ok` before).
    assert!(far > 0, "no free channel more than 1 mm, 1 deg or 1 % off");
}

#[test]
fn a_degree_the_channels_cannot_carry_from_the_nominal_geometry_is_refused_in_the_commands_words() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    setup(d, &["S1A", "S3B", "S6B"]);
    // Without a model (the CAD start) lmax 6 asks 816 coefficients of 816 responses.
    let run = common::coilcal(
        d,
        [
            "self-calibrate",
            "--responses",
            "ds/responses.tsv",
            "--references",
            "refs.tsv",
            "--channels",
            "ds/channels.tsv",
            "--lmax",
            "6",
            "-o",
            "cal.tsv",
        ],
    );
    run.assert_code(2);
    assert!(
        run.stderr
            .contains("--lmax 6: lmax 6 asks 816 coefficients")
            && run.stderr.contains("(--lmax 4, or --model"),
        "{}",
        run.text()
    );
    assert!(!d.join("cal.tsv").exists());
}

#[test]
fn a_mapping_model_of_the_fits_degree_informs_the_coefficients_unless_it_is_the_start_only() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    setup(d, &["S1A", "S4D", "S6B", "S3C"]);
    // A model of the fit's own degree (4), with its error estimate: information on every
    // coefficient.
    common::coilcal(
        d,
        [
            "fit-model",
            "ds/mapping.tsv",
            "--lmax",
            "4",
            "-o",
            "model.json",
        ],
    )
    .assert_ok();
    // (The reference check's refits are left out: they answer another question.)
    let informed = self_calibrate(d, &["--reference-check", "off"]);
    informed.assert_ok();
    assert!(
        informed
            .stdout
            .contains("the mapping model (--model) informs 408 coefficients"),
        "{}",
        informed.text()
    );
    let with_prior = std::fs::read_to_string(d.join("cal.tsv")).unwrap();
    let start_only = self_calibrate(d, &["--reference-check", "off", "--model-start-only"]);
    start_only.assert_ok();
    assert!(
        !start_only.stdout.contains("informs")
            && !start_only.stderr.contains("informs only the start"),
        "{}",
        start_only.text()
    );
    // The same start, another objective: another solution.
    assert_ne!(
        std::fs::read_to_string(d.join("cal.tsv")).unwrap(),
        with_prior
    );
}
