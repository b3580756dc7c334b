//! End-to-end tests of `coilcal design` and `coilcal design-mapping`: the real binary in a temporary
//! folder, on the quick-start dataset and the simulated paper lab; outputs checked against the physics
//! of the bound (it scales with the noise) and the greedy design's guarantees, errors by file and cell.

use std::ffi::OsStr;
use std::path::{Path, PathBuf};

use crate::common;
use common::coilcal_text as coilcal;

use coilcal::io::Table;

fn quickstart() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../examples/quickstart")
}

/// Fits the quick-start model and designs its excitations into `dir`.
fn model_and_excitations(dir: &Path) {
    let m = quickstart().join("mapping.tsv");
    let (code, out) = coilcal(
        dir,
        [
            OsStr::new("fit-model"),
            m.as_os_str(),
            "--lmax".as_ref(),
            "5".as_ref(),
            "-o".as_ref(),
            "model.json".as_ref(),
        ],
    );
    assert_eq!(code, Some(0), "{out}");
    let (code, out) = coilcal(
        dir,
        [
            "currents",
            "model.json",
            "--peak",
            "0.5e-9",
            "-o",
            "exc.tsv",
        ],
    );
    assert_eq!(code, Some(0), "{out}");
}

fn column(t: &Table, name: &str) -> Vec<String> {
    let c = t.column(name).unwrap();
    (0..t.rows.len())
        .map(|r| t.text(r, c).to_string())
        .collect()
}

/// The bound is linear in the noise: doubling --noise doubles every sd (Σ ∝ σ²), and every quick-start
/// channel (12 coils with all gradients) is identifiable; the figure is written beside design.tsv.
#[test]
fn design_scales_with_the_noise_and_writes_table_and_figure() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    model_and_excitations(d);
    let ch = quickstart().join("channels.tsv");
    let run = |noise: &str, out: &str| {
        let (code, text) = coilcal(
            d,
            [
                "design",
                "--model",
                "model.json",
                "--channels",
                ch.to_str().unwrap(),
                "--excitations",
                "exc.tsv",
                "--noise",
                noise,
                "--peak",
                "0.5e-9",
                "-o",
                out,
            ],
        );
        assert_eq!(code, Some(0), "{text}");
        Table::read(&d.join(out)).unwrap()
    };
    let a = run("1e-14", "a.tsv");
    let b = run("2e-14", "b.tsv");
    assert!(d.join("a_sd_pos.png").exists() && d.join("a_sd_pos.svg").exists());
    assert!(column(&a, "status").iter().all(|s| s == "ok"));
    for name in ["sd_pos", "sd_angle", "sd_gain"] {
        for (x, y) in column(&a, name).iter().zip(column(&b, name)) {
            let (x, y): (f64, f64) = (x.parse().unwrap(), y.parse().unwrap());
            assert!(
                x > 0.0 && (y / x - 2.0).abs() < 1e-9,
                "{name}: {x} then {y}"
            );
        }
    }
}

/// A zero axis is refused at its cell, with exit code 2 and no output; so are --channels with --grid.
#[test]
fn design_refuses_a_zero_axis_by_cell_and_conflicting_options() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    model_and_excitations(d);
    std::fs::write(
        d.join("ch.tsv"),
        "channel\tsensor\tx\ty\tz\tnx\tny\tnz\nA\tS\t0.01\t0\t0\t1\t0\t0\nB\tS\t0.01\t0\t0\t0\t0\t0\n",
    )
    .unwrap();
    let (code, text) = coilcal(
        d,
        [
            "design",
            "--model",
            "model.json",
            "--channels",
            "ch.tsv",
            "--noise",
            "1e-14",
            "--peak",
            "1e-9",
            "-o",
            "o.tsv",
        ],
    );
    assert_eq!(code, Some(2), "{text}");
    assert!(
        text.contains("ch.tsv:3:6") && text.contains("axis"),
        "{text}"
    );
    assert!(!d.join("o.tsv").exists());
    let (code, text) = coilcal(
        d,
        [
            "design",
            "--model",
            "model.json",
            "--channels",
            "ch.tsv",
            "--grid",
            "0.02",
            "--noise",
            "1e-14",
            "--peak",
            "1e-9",
            "-o",
            "o.tsv",
        ],
    );
    assert_eq!(code, Some(2), "{text}");
    assert!(text.contains("exactly one of --channels"), "{text}");
}

/// design-mapping on the simulated lab's mapping: 30 of 108 placements, the D-efficiency grows with every
/// placement once all coefficients are determined and ends below 1 (fewer data than all candidates).
#[test]
fn design_mapping_chooses_placements_of_a_mapping() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (code, text) = coilcal(d, ["simulate", "-o", "lab"]);
    assert_eq!(code, Some(0), "{text}");
    let (code, text) = coilcal(
        d,
        [
            "design-mapping",
            "--candidates",
            "lab/mapping.tsv",
            "--lmax",
            "5",
            "--count",
            "30",
            "-o",
            "dm.tsv",
        ],
    );
    assert_eq!(code, Some(0), "{text}");
    let t = Table::read(&d.join("dm.tsv")).unwrap();
    assert_eq!(t.rows.len(), 30);
    let dr: Vec<f64> = column(&t, "d_ratio")
        .iter()
        .map(|s| s.parse().unwrap())
        .collect();
    let first = dr.iter().position(|x| *x > 0.0).unwrap();
    assert_eq!(first, 11, "35 coefficients need 12 triaxial placements");
    assert!(dr[first..].windows(2).all(|w| w[1] > w[0]));
    assert!(*dr.last().unwrap() < 1.0);
    let mut names = column(&t, "placement");
    names.sort();
    names.dedup();
    assert_eq!(names.len(), 30);
}
