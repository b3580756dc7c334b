//! `coilcal self-calibrate --current-sd`: the designed excitations' coil currents (off by the drive
//! DAC's quantization) fitted as unknowns with a prior of that sd, on the simulated paper lab with
//! designed excitations; the options' misuse refused with nothing written.

use std::path::Path;

use coilcal::io;
use coilcal_sim::acceptance::dac_error_rms;
use coilcal_sim::paper::{PaperConfig, PaperLab};

use crate::common;

/// `simulate` with the l = 1, 2 designs of a mapping model (lmax 5) at the fluxgate's drive level
/// into `ds2`, and a references table of four cells' truth rows.
fn setup(d: &Path) {
    common::designed_dataset(d, None, "ds2");
    let truth = std::fs::read_to_string(d.join("ds2/truth.tsv")).unwrap();
    let mut lines = truth.lines();
    let mut out = vec![lines.next().unwrap().to_string()];
    out.extend(
        lines
            .filter(|l| {
                ["S1A-", "S4D-", "S6B-", "S3C-"]
                    .iter()
                    .any(|s| l.starts_with(s))
            })
            .map(str::to_string),
    );
    std::fs::write(d.join("refs.tsv"), out.join("\n") + "\n").unwrap();
}

fn self_calibrate(d: &Path, responses: &str, output: &str, extra: &[&str]) -> common::Run {
    let mut args = vec![
        "self-calibrate",
        "--responses",
        responses,
        "--references",
        "refs.tsv",
        "--channels",
        "ds2/channels.tsv",
        "--excitations",
        "ds2/excitations.tsv",
        "--model",
        "model.json",
        "--lmax",
        "4",
        "--sessions",
        "--separate-runs",
        // The sd are compared here, not the references (the check's own tests are in
        // selfcal_cli.rs); it would double the test's time.
        "--reference-check",
        "off",
        "-o",
        output,
    ];
    args.extend_from_slice(extra);
    common::coilcal(d, args)
}

#[test]
#[ignore = "acceptance run (minutes in a debug build): scripts/test-slow.sh, which CI runs"]
fn current_sd_fits_the_designed_currents_and_the_estimates_move_nearer_the_truth() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    setup(d);
    // The size of the simulated lab's DAC error at the OPM drive, in excitations.tsv's units, as a
    // lab would know it of its drive.
    let config = PaperConfig::from_toml_file(&d.join("ds2/config.toml")).unwrap();
    let lab = PaperLab::new(&config).unwrap();
    let exc = io::read_excitations(&d.join("ds2/excitations.tsv")).unwrap();
    let sd = dac_error_rms(&lab, &exc, config.opm.drive_peak).unwrap();
    assert!((1e-5..1e-4).contains(&sd), "{sd:e} A");
    let sd_arg = format!("{:.4}uA", sd * 1e6);

    self_calibrate(d, "ds2/responses.tsv", "plain.tsv", &[]).assert_ok();
    let run = self_calibrate(
        d,
        "ds2/responses.tsv",
        "dac.tsv",
        &["--current-sd", &sd_arg],
    );
    run.assert_ok();
    assert!(
        run.stdout.contains("coil currents fitted as unknowns"),
        "{}",
        run.text()
    );
    let plain = io::read_calibration(&d.join("plain.tsv")).unwrap();
    let dac = io::read_calibration(&d.join("dac.tsv")).unwrap();
    let truth = io::read_calibration(&d.join("ds2/truth.tsv")).unwrap();
    // RMS position error of the fitted channels and RMS z per axis.
    let score = |rows: &[coilcal::types::CalibrationRow]| {
        let (mut e2, mut z2, mut n) = (0.0, 0.0, 0);
        for c in rows.iter().filter(|c| c.sd_pos > 0.0) {
            let t = truth.iter().find(|t| t.channel == c.channel).unwrap();
            let d2 = (c.position - t.position).norm_squared();
            e2 += d2;
            z2 += d2 / (3.0 * c.sd_pos * c.sd_pos);
            n += 1;
        }
        ((e2 / n as f64).sqrt(), (z2 / n as f64).sqrt())
    };
    let ((e_plain, z_plain), (e_dac, z_dac)) = (score(&plain), score(&dac));
    eprintln!(
        "RMS position error {:.3} mm (z {z_plain:.2}) without, {:.3} mm (z {z_dac:.2}) with the currents fitted",
        e_plain * 1e3,
        e_dac * 1e3
    );
    // Seed 2022: 2.41 mm (z 0.39) without, 0.53 mm (z 2.03) with. At lmax 4 with the mapping
    // model as the start only, the fields above lmax dominate what is left, and their term's
    // extrapolated spectrum holds about half of it (the lmax-4 rows of VALIDATION's selfcal
    // section: z 1.6-2.8); without the unknowns the currents' misfit had inflated the sd instead.
    assert!(e_dac < 0.5 * e_plain, "{e_dac} vs {e_plain}");
    assert!((1.0..3.0).contains(&z_dac), "RMS z {z_dac:.2}");

    // Without standard errors: refused, naming the missing file; nothing written.
    std::fs::copy(d.join("ds2/responses.tsv"), d.join("bare.tsv")).unwrap();
    let run = self_calibrate(d, "bare.tsv", "bare_cal.tsv", &["--current-sd", &sd_arg]);
    assert_ne!(run.code, Some(0), "{}", run.text());
    assert!(run.stderr.contains("bare_sd.tsv"), "{}", run.text());
    assert!(!d.join("bare_cal.tsv").exists());
    // A current without its unit.
    let run = self_calibrate(d, "ds2/responses.tsv", "x.tsv", &["--current-sd", "30"]);
    assert_ne!(run.code, Some(0), "{}", run.text());
    assert!(run.stderr.contains("30uA"), "{}", run.text());
    assert!(!d.join("x.tsv").exists());
}

/// Issue 21: `--current-sd 0A` ("an exact driver", docs/GUIDE.md) failed as "not identifiable".
/// It is the run without the option: the same estimates and sd, near the truth (seed 2022: RMS
/// position error 2.4 mm) and covered by their sd.
#[test]
fn current_sd_0a_is_an_exact_dac_and_recovers_the_truth() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    setup(d);
    self_calibrate(d, "ds2/responses.tsv", "plain.tsv", &[]).assert_ok();
    self_calibrate(d, "ds2/responses.tsv", "exact.tsv", &["--current-sd", "0A"]).assert_ok();
    let plain = io::read_calibration(&d.join("plain.tsv")).unwrap();
    let exact = io::read_calibration(&d.join("exact.tsv")).unwrap();
    let truth = io::read_calibration(&d.join("ds2/truth.tsv")).unwrap();
    assert_eq!(plain.len(), exact.len());
    let (mut sq, mut z2, mut n) = (0.0, 0.0, 0);
    for (p, q) in plain.iter().zip(&exact) {
        assert_eq!(p.channel, q.channel);
        // The references `ok`; the free channels `unverified` (the reference check is off here).
        let want = if q.sd_pos > 0.0 { "unverified" } else { "ok" };
        assert_eq!(
            (p.status.as_str(), q.status.as_str()),
            (want, want),
            "{}",
            q.channel
        );
        assert_eq!((p.position, p.gain), (q.position, q.gain), "{}", p.channel);
        assert!(
            (p.sd_pos - q.sd_pos).abs() <= 1e-9 * p.sd_pos.max(1e-12),
            "{}: sd_pos {} vs {}",
            p.channel,
            p.sd_pos,
            q.sd_pos
        );
        if q.sd_pos > 0.0 {
            let t = truth.iter().find(|t| t.channel == q.channel).unwrap();
            let e2 = (q.position - t.position).norm_squared();
            sq += e2;
            z2 += e2 / (3.0 * q.sd_pos * q.sd_pos);
            n += 1;
        }
    }
    let rms = (sq / n as f64).sqrt();
    let z = (z2 / n as f64).sqrt();
    assert!(
        n > 0 && rms < 4e-3,
        "RMS position error {:.2} mm",
        rms * 1e3
    );
    assert!(z < 1.0, "RMS error over sd {z:.2}");
}
