//! The geometric-model commands through the real binary: `simulate --preset halo`, `fit-geometry`,
//! `calibrate --model geometry.json`, and their refusals.

use std::path::Path;

use crate::common;

/// Whether `coilcal ARGS` in `dir` succeeded, its stdout and stderr.
fn coilcal(dir: &Path, args: &[&str]) -> (bool, String, String) {
    let r = common::coilcal(dir, args);
    (r.code == Some(0), r.stdout, r.stderr)
}

/// Position error (m, RMS over channels) of a calibration.tsv against truth.tsv.
fn rms_error(cal: &Path, truth: &Path) -> f64 {
    let a = coilcal::io::read_calibration(cal).unwrap();
    let b = coilcal::io::read_calibration(truth).unwrap();
    let mut s = 0.0;
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(x.channel, y.channel);
        s += (x.position - y.position).norm_squared();
    }
    (s / a.len() as f64).sqrt()
}

#[test]
fn halo_dataset_fit_geometry_then_calibrate() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (ok, out, err) = coilcal(d, &["simulate", "--preset", "halo", "-o", "halo"]);
    assert!(ok, "{out}{err}");
    let (ok, out, err) = coilcal(
        d,
        &[
            "fit-geometry",
            "halo/geometry.json",
            "--mapping",
            "halo/mapping.tsv",
            "-o",
            "refined.json",
        ],
    );
    assert!(ok, "{out}{err}");
    assert!(out.contains("read geometric model of 24 coils"), "{out}");
    assert!(out.contains("refined 24 of 24 coils"), "{out}");
    let text = std::fs::read_to_string(d.join("refined.json")).unwrap();
    assert!(text.contains("\"status\": \"refined\"") && text.contains("\"model_error\": "));
    let mut errors = Vec::new();
    for (model, name) in [
        ("halo/geometry.json", "drawn.tsv"),
        ("refined.json", "refined.tsv"),
    ] {
        let (ok, out, err) = coilcal(
            d,
            &[
                "calibrate",
                "--model",
                model,
                "--responses",
                "halo/responses.tsv",
                "--channels",
                "halo/channels.tsv",
                "-o",
                name,
            ],
        );
        // The drawn geometry claims to be exact (no model_error): the responses show its build
        // errors, every sensor fails its residual test, and calibrate writes nothing.
        if name == "drawn.tsv" {
            assert!(!ok && out.contains("calibrated 0 of 48"), "{out}{err}");
            assert!(
                err.contains("poor-fit") && err.contains("chi-square"),
                "{err}"
            );
            continue;
        }
        assert!(ok, "{out}{err}");
        assert!(
            out.contains("geometric model") && out.contains("started from the nominal geometry"),
            "{out}"
        );
        assert!(out.contains("calibrated 48 of 48"), "{out}{err}");
        errors.push(rms_error(&d.join(name), &d.join("halo/truth.tsv")));
    }
    assert!(errors[0] < 50e-6, "refined {:e}", errors[0]);
    // design predicts with the geometric model (the Cramér–Rao bound); --grid needs a VSH model.
    let (ok, out, err) = coilcal(
        d,
        &[
            "design",
            "--model",
            "refined.json",
            "--channels",
            "halo/truth.tsv",
            "--noise",
            "1e-13",
            "--peak",
            "1e-9",
            "-o",
            "design.tsv",
        ],
    );
    assert!(ok, "{out}{err}");
    assert!(out.contains("48 of 48 channels identifiable"), "{out}");
    let (ok, _, err) = coilcal(
        d,
        &[
            "design",
            "--model",
            "refined.json",
            "--grid",
            "0.02",
            "--noise",
            "1e-13",
            "--peak",
            "1e-9",
            "-o",
            "g.tsv",
        ],
    );
    assert!(!ok && err.contains("--grid"), "{err}");
    // A VSH-only command names what it needs.
    let (ok, _, err) = coilcal(
        d,
        &[
            "currents",
            "refined.json",
            "--peak",
            "1e-9",
            "-o",
            "exc.tsv",
        ],
    );
    assert!(
        !ok && err.contains("geometric model") && err.contains("model.json"),
        "{err}"
    );
    assert!(!d.join("exc.tsv").exists());
}

#[test]
fn bad_geometry_is_refused_at_its_json_path_and_nothing_is_written() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::write(
        d.join("g.json"),
        r#"{"format": "coilcal-geometry/1", "coils": [{"name": "a", "elements": [{"type": "loop", "centre": [0, 0, 0.1], "normal": [0, 0, 1], "radius": -0.01}]}]}"#,
    )
    .unwrap();
    std::fs::write(
        d.join("m.tsv"),
        "x\ty\tz\tnx\tny\tnz\ta\n0\t0\t0\t0\t0\t1\t1e-6\n",
    )
    .unwrap();
    let (ok, _, err) = coilcal(
        d,
        &[
            "fit-geometry",
            "g.json",
            "--mapping",
            "m.tsv",
            "-o",
            "out.json",
        ],
    );
    assert!(!ok);
    assert!(
        err.contains("g.json") && err.contains("coils[0].elements[0].radius"),
        "{err}"
    );
    assert!(!d.join("out.json").exists());
    std::fs::write(
        d.join("g.json"),
        "{\"format\": \"coilcal-geometry/1\",\n \"coils\": [\n  {\"name\": }]}",
    )
    .unwrap();
    let (ok, _, err) = coilcal(
        d,
        &[
            "calibrate",
            "--model",
            "g.json",
            "--responses",
            "m.tsv",
            "-o",
            "c.tsv",
        ],
    );
    assert!(!ok && err.contains("g.json:3:"), "{err}");
}

/// `demo --preset halo` runs its chain and writes its table and figures; the refined geometry's
/// calibration is near the true geometry's and far better than the drawn one's.
#[test]
fn halo_demo_writes_its_table_and_figures() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (ok, out, err) = coilcal(d, &["demo", "--preset", "halo", "-o", "demo"]);
    assert!(ok, "{out}{err}");
    for f in [
        "halo_summary.tsv",
        "halo_calibration_errors.png",
        "halo_phantom.svg",
        "geometry_refined.json",
    ] {
        assert!(d.join("demo").join(f).exists(), "{f}");
    }
    let table = std::fs::read_to_string(d.join("demo/halo_summary.tsv")).unwrap();
    let rms = |label: &str| -> f64 {
        let line = table.lines().find(|l| l.starts_with(label)).unwrap();
        line.split('\t').nth(2).unwrap().parse().unwrap()
    };
    let (drawn, refined, exact) = (rms("drawn"), rms("refined"), rms("true"));
    assert!(refined <= 2.0 * exact && drawn >= 5.0 * refined, "{table}");
}

/// Issue 21: fit-geometry checks the mapping's units as fit-model does: positions in millimetres or
/// fields in nT/A are refused with fit-model's hint, and nothing is written (before: `refined` with
/// nRMSE 1.00, shifts over 100 mm, NaN sd, exit 0).
#[test]
fn fit_geometry_refuses_a_mapping_in_the_wrong_unit() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (ok, out, err) = coilcal(d, &["simulate", "--preset", "halo", "-o", "halo"]);
    assert!(ok, "{out}{err}");
    let mapping = coilcal::io::read_mapping(&d.join("halo/mapping.tsv")).unwrap();
    for (name, scale_positions, scale_fields, want) in [
        ("mm.tsv", 1e3, 1.0, "millimetres"),
        ("nt.tsv", 1.0, 1e9, "nT/A"),
    ] {
        let mut m = mapping.clone();
        m.positions.iter_mut().for_each(|p| *p *= scale_positions);
        m.values
            .iter_mut()
            .flatten()
            .for_each(|v| *v *= scale_fields);
        coilcal::io::write_mapping(&d.join(name), &m).unwrap();
        let args = [
            "fit-geometry",
            "halo/geometry.json",
            "--mapping",
            name,
            "-o",
            "out.json",
        ];
        let (ok, _, err) = coilcal(d, &args);
        assert!(
            !ok && err.contains(want) && err.contains("--no-unit-check"),
            "{err}"
        );
        assert!(!d.join("out.json").exists());
        let (_, _, fit_model) = coilcal(d, &["fit-model", name, "-o", "model.json"]);
        let hint = |e: &str| e.lines().find(|l| l.contains("hint")).map(str::to_owned);
        assert_eq!(hint(&err), hint(&fit_model), "{err}\n{fit_model}");
    }
}
