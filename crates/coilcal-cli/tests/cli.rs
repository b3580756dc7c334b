//! End-to-end tests of the `coilcal` binary: each runs the real executable in a fresh temporary folder
//! and checks its outputs against independent truth (bfieldtools' values, the simulated geometry of the
//! quick-start dataset, the physics of the designed fields), its exit codes and its error messages.

use std::collections::{BTreeSet, HashMap};
use std::path::{Path, PathBuf};
use std::process::Command;

use coilcal::io;
use coilcal::types::CalibrationRow;
use coilcal::Vec3;
use coilcal_sim::lab::{self, CoilSet};

use crate::common;
use common::{coilcal, Run};

// ------------------------------------------------------------------------------------------- helpers

fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn quickstart(name: &str) -> PathBuf {
    repo_root().join("examples/quickstart").join(name)
}

fn conformance_file() -> PathBuf {
    PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../coilcal/tests/data/vsh_bfieldtools_energy.tsv"
    ))
}

fn tempdir() -> tempfile::TempDir {
    tempfile::tempdir().expect("a temporary folder")
}

/// The names of the files in `dir`.
fn files_in(dir: &Path) -> BTreeSet<String> {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect()
}

/// A tab-separated table read independently of the library: header and rows of cells, `#` lines and
/// blank lines skipped.
struct Tsv {
    header: Vec<String>,
    rows: Vec<Vec<String>>,
}

impl Tsv {
    fn read(path: &Path) -> Tsv {
        let text = std::fs::read_to_string(path)
            .unwrap_or_else(|e| panic!("cannot read {}: {e}", path.display()));
        let mut lines = text
            .lines()
            .filter(|l| !l.trim().is_empty() && !l.trim_start().starts_with('#'));
        let split = |l: &str| l.split('\t').map(|c| c.trim().to_string()).collect();
        let header: Vec<String> = split(lines.next().expect("a header row"));
        let rows: Vec<Vec<String>> = lines.map(split).collect();
        for r in &rows {
            assert_eq!(r.len(), header.len(), "ragged row in {}", path.display());
        }
        Tsv { header, rows }
    }

    fn col(&self, name: &str) -> usize {
        self.header
            .iter()
            .position(|h| h == name)
            .unwrap_or_else(|| panic!("no column `{name}` in {:?}", self.header))
    }

    fn num(&self, row: usize, name: &str) -> f64 {
        let cell = &self.rows[row][self.col(name)];
        cell.parse()
            .unwrap_or_else(|_| panic!("`{cell}` in column `{name}` is not a number"))
    }
}

/// Per-channel errors of `est` against `truth`: position (m), axis (rad), relative gain.
struct Errors {
    position: Vec<f64>,
    angle: Vec<f64>,
    gain: Vec<f64>,
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len() as f64
}

fn max(v: &[f64]) -> f64 {
    v.iter().copied().fold(0.0, f64::max)
}

impl Errors {
    fn of(est: &[CalibrationRow], truth: &[CalibrationRow]) -> Errors {
        assert_eq!(est.len(), truth.len());
        let mut e = Errors {
            position: vec![],
            angle: vec![],
            gain: vec![],
        };
        for t in truth {
            let r = est
                .iter()
                .find(|r| r.channel == t.channel)
                .unwrap_or_else(|| panic!("channel {} missing from the calibration", t.channel));
            assert_eq!(r.sensor, t.sensor);
            e.position.push((r.position - t.position).norm());
            let cos = r.axis.dot(&t.axis) / (r.axis.norm() * t.axis.norm());
            e.angle.push(cos.clamp(-1.0, 1.0).acos());
            e.gain.push((r.gain / t.gain - 1.0).abs());
        }
        e
    }

    fn summary(&self, what: &str) -> String {
        format!(
            "{what}: position mean {:.4} max {:.4} mm; axis mean {:.4} max {:.4} deg; gain mean {:.4} max {:.4} %",
            mean(&self.position) * 1e3,
            max(&self.position) * 1e3,
            mean(&self.angle).to_degrees(),
            max(&self.angle).to_degrees(),
            mean(&self.gain) * 100.0,
            max(&self.gain) * 100.0
        )
    }
}

/// Runs fit-model (lmax 5) and currents (0.5 nT) on the quick-start mapping in `dir`.
fn quickstart_model_and_excitations(dir: &Path) {
    coilcal(
        dir,
        [
            "fit-model".as_ref(),
            quickstart("mapping.tsv").as_os_str(),
            "--lmax".as_ref(),
            "5".as_ref(),
            "-o".as_ref(),
            "model.json".as_ref(),
        ],
    )
    .assert_ok();
    coilcal(
        dir,
        [
            "currents",
            "model.json",
            "--peak",
            "0.5e-9",
            "-o",
            "excitations.tsv",
        ],
    )
    .assert_ok();
}

/// `coilcal calibrate` on the quick-start responses with the model and excitations in `dir`.
fn quickstart_calibrate(dir: &Path, output: &str, extra: &[&str]) -> Run {
    let mut args: Vec<std::ffi::OsString> = vec![
        "calibrate".into(),
        "--model".into(),
        "model.json".into(),
        "--responses".into(),
        quickstart("responses.tsv").into(),
        "--excitations".into(),
        "excitations.tsv".into(),
        "--channels".into(),
        quickstart("channels.tsv").into(),
        "-o".into(),
        output.into(),
    ];
    args.extend(extra.iter().map(|s| s.into()));
    coilcal(dir, args)
}

// ------------------------------------------------------------------------------------------- 1. basis

#[test]
fn basis_matches_bfieldtools_conformance_values() {
    let reference = Tsv::read(&conformance_file());
    let cols = ["x", "y", "z", "l", "m", "Bx", "By", "Bz"].map(|c| reference.col(c));
    // (point bits, l, m) -> B, and the unique points in file order.
    let key = |p: [f64; 3], l: i64, m: i64| (p.map(f64::to_bits), l, m);
    let mut expected = HashMap::new();
    let mut points: Vec<[f64; 3]> = Vec::new();
    let mut scale: HashMap<(i64, i64), f64> = HashMap::new();
    for row in &reference.rows {
        let f = |i: usize| row[cols[i]].parse::<f64>().unwrap();
        let p = [f(0), f(1), f(2)];
        let (l, m) = (row[cols[3]].parse().unwrap(), row[cols[4]].parse().unwrap());
        let b = Vec3::new(f(5), f(6), f(7));
        if !points.contains(&p) {
            points.push(p);
        }
        let s = scale.entry((l, m)).or_insert(0.0);
        *s = s.max(b.norm());
        assert!(expected.insert(key(p, l, m), b).is_none(), "duplicate row");
    }
    assert_eq!(scale.len(), 63, "the file covers l = 1..7, every m");
    assert_eq!(expected.len(), points.len() * 63);
    assert!(points.len() >= 10);

    let dir = tempdir();
    let mut text = String::from("x\ty\tz\n");
    for p in &points {
        // `{:e}` of an f64 reads back bit for bit.
        text.push_str(&format!("{:e}\t{:e}\t{:e}\n", p[0], p[1], p[2]));
    }
    std::fs::write(dir.path().join("points.tsv"), text).unwrap();
    coilcal(
        dir.path(),
        [
            "basis",
            "--points",
            "points.tsv",
            "--lmax",
            "7",
            "-o",
            "basis.tsv",
        ],
    )
    .assert_ok();

    let out = Tsv::read(&dir.path().join("basis.tsv"));
    assert_eq!(out.header, ["x", "y", "z", "l", "m", "Bx", "By", "Bz"]);
    assert_eq!(
        out.rows.len(),
        expected.len(),
        "one row per point and function"
    );
    let mut seen = BTreeSet::new();
    let mut worst = 0.0f64;
    for (i, row) in out.rows.iter().enumerate() {
        let p = [out.num(i, "x"), out.num(i, "y"), out.num(i, "z")];
        let (l, m) = (
            row[3].parse::<i64>().unwrap(),
            row[4].parse::<i64>().unwrap(),
        );
        let k = key(p, l, m);
        let want = expected
            .get(&k)
            .unwrap_or_else(|| panic!("row {i}: point {p:?} l={l} m={m} is not in the reference"));
        assert!(seen.insert(k), "row {i} repeats a point and function");
        let got = Vec3::new(out.num(i, "Bx"), out.num(i, "By"), out.num(i, "Bz"));
        let err = (got - want).norm() / scale[&(l, m)];
        assert!(
            err <= 1e-10,
            "point {p:?} l={l} m={m}: got {got:?}, bfieldtools {want:?}, relative error {err:e}"
        );
        worst = worst.max(err);
    }
    assert_eq!(seen.len(), expected.len());
    println!("worst relative error against bfieldtools: {worst:e}");
}

// ------------------------------------------------------------------------------- 2. quick-start pipeline

#[test]
fn quickstart_pipeline_recovers_the_simulated_truth() {
    let dir = tempdir();
    let d = dir.path();
    quickstart_model_and_excitations(d);
    quickstart_calibrate(d, "calibration.tsv", &["--positions", "positions.tsv"]).assert_ok();

    let truth = io::read_calibration(&quickstart("truth.tsv")).unwrap();
    assert_eq!(truth.len(), 16);
    let full = io::read_calibration(&d.join("calibration.tsv")).unwrap();
    assert_eq!(full.len(), 16);
    for r in &full {
        assert_eq!(r.status, "ok", "channel {}", r.channel);
        assert!(
            (r.axis.norm() - 1.0).abs() < 1e-9,
            "axis of {} not unit",
            r.channel
        );
    }
    let e = Errors::of(&full, &truth);
    println!("{}", e.summary("full joint fit"));
    // Measured: position max 0.150 mm (mean 0.094), axis max 0.105 deg (mean 0.050), gain max
    // 0.136 % (mean 0.056); the bounds are ~3x the worst channel.
    for (i, t) in truth.iter().enumerate() {
        assert!(
            e.position[i] < 0.45e-3,
            "{}: position off by {:.3} mm",
            t.channel,
            e.position[i] * 1e3
        );
        assert!(
            e.angle[i] < 0.3f64.to_radians(),
            "{}: axis off by {:.3} deg",
            t.channel,
            e.angle[i].to_degrees()
        );
        assert!(
            e.gain[i] < 0.4e-2,
            "{}: gain off by {:.3} %",
            t.channel,
            e.gain[i] * 100.0
        );
    }
    // Channels of one sensor share one position in the joint fit.
    for a in &full {
        for b in full.iter().filter(|b| b.sensor == a.sensor) {
            assert_eq!(a.position, b.position, "{} and {}", a.channel, b.channel);
        }
    }
    assert_eq!(
        full.iter()
            .map(|r| &r.sensor)
            .collect::<BTreeSet<_>>()
            .len(),
        8
    );

    // positions.tsv: the MNE layout, the same geometry.
    let pos = Tsv::read(&d.join("positions.tsv"));
    assert_eq!(pos.header, ["name", "Px", "Py", "Pz", "Ox", "Oy", "Oz"]);
    assert_eq!(pos.rows.len(), 16);
    for (i, row) in pos.rows.iter().enumerate() {
        let r = full.iter().find(|r| r.channel == row[0]).unwrap();
        let p = Vec3::new(pos.num(i, "Px"), pos.num(i, "Py"), pos.num(i, "Pz"));
        let o = Vec3::new(pos.num(i, "Ox"), pos.num(i, "Oy"), pos.num(i, "Oz"));
        assert_eq!(p, r.position, "{}", row[0]);
        assert_eq!(o, r.axis, "{}", row[0]);
    }

    // --stage first-order: runs, and is less accurate than the full fit.
    let run = quickstart_calibrate(d, "first.tsv", &["--stage", "first-order"]);
    run.assert_ok();
    let first = io::read_calibration(&d.join("first.tsv")).unwrap();
    assert!(first.iter().all(|r| r.status == "ok"), "{}", run.context());
    let f = Errors::of(&first, &truth);
    println!("{}", f.summary("first-order only"));
    assert!(
        mean(&f.position) > mean(&e.position),
        "first-order {} mm vs full {} mm",
        mean(&f.position) * 1e3,
        mean(&e.position) * 1e3
    );
    assert!(mean(&f.angle) > mean(&e.angle));
    assert!(mean(&f.gain) > mean(&e.gain));

    // --separate: runs, and the two channels of a sensor get their own positions.
    let run = quickstart_calibrate(d, "separate.tsv", &["--separate"]);
    run.assert_ok();
    let sep = io::read_calibration(&d.join("separate.tsv")).unwrap();
    assert!(sep.iter().all(|r| r.status == "ok"), "{}", run.context());
    for a in &sep {
        let others: Vec<&CalibrationRow> = sep
            .iter()
            .filter(|b| b.sensor == a.sensor && b.channel != a.channel)
            .collect();
        assert_eq!(others.len(), 1, "two channels per sensor");
        assert_ne!(a.position, others[0].position, "{}", a.sensor);
    }
    let s = Errors::of(&sep, &truth);
    println!("{}", s.summary("separate fits"));
    // Measured: position max 0.447 mm (a shared position is better determined), axis max 0.115 deg,
    // gain max 0.136 %.
    assert!(max(&s.position) < 1.5e-3, "{}", s.summary("separate"));
    assert!(
        max(&s.angle) < 0.35f64.to_radians(),
        "{}",
        s.summary("separate")
    );
    assert!(max(&s.gain) < 0.4e-2, "{}", s.summary("separate"));
}

// ---------------------------------------------------------------------------------- 3. --lmax auto

#[test]
fn fit_model_lmax_auto_reports_cross_validation_and_writes_the_chosen_degree() {
    let dir = tempdir();
    let run = coilcal(
        dir.path(),
        [
            "fit-model".as_ref(),
            quickstart("mapping.tsv").as_os_str(),
            "--lmax".as_ref(),
            "auto".as_ref(),
            "-o".as_ref(),
            "model.json".as_ref(),
        ],
    );
    run.assert_ok();
    // The table: lmax, fit nRMSE %, CV nRMSE %, and `<- chosen` on one row.
    let lines: Vec<&str> = run.stdout.lines().collect();
    let head = lines
        .iter()
        .position(|l| l.contains("CV nRMSE"))
        .unwrap_or_else(|| panic!("no cross-validation table\n{}", run.context()));
    let mut table = Vec::new();
    for line in &lines[head + 1..] {
        let cells: Vec<&str> = line.split_whitespace().collect();
        match cells.first().and_then(|c| c.parse::<usize>().ok()) {
            Some(l) => table.push((l, cells[2].parse::<f64>().unwrap(), line.contains("chosen"))),
            None => break,
        }
    }
    assert_eq!(
        table.iter().map(|r| r.0).collect::<Vec<_>>(),
        (1..=10).collect::<Vec<_>>(),
        "{}",
        run.context()
    );
    let chosen: Vec<_> = table.iter().filter(|r| r.2).collect();
    assert_eq!(chosen.len(), 1, "one `chosen` marker\n{}", run.context());
    let (lmax, cv, _) = *chosen[0];
    // The chosen degree has the smallest cross-validation error, and that is small.
    assert!(table.iter().all(|r| r.1 >= cv), "{}", run.context());
    assert!(cv < 0.5, "CV nRMSE {cv} %");
    // lmax 1 cannot describe these coils (their gradients are large).
    assert!(table[0].1 > 10.0 * cv);

    let model = io::read_model(&dir.path().join("model.json")).unwrap();
    assert_eq!(model.lmax, lmax);
    assert_eq!(model.coefficients.len(), lmax * (lmax + 2));
    let mapping = io::read_mapping(&quickstart("mapping.tsv")).unwrap();
    assert_eq!(model.coils, mapping.coils);
    assert_eq!(model.fit.points, mapping.positions.len());
    assert!(model.fit.nrmse.iter().all(|e| *e < 0.01), "{:?}", model.fit);
}

// -------------------------------------------------------------------------------------- 4. currents

#[test]
fn currents_report_purity_and_reject_a_current_limit_below_the_design() {
    let dir = tempdir();
    let d = dir.path();
    quickstart_model_and_excitations(d);
    let run = coilcal(
        d,
        [
            "currents",
            "model.json",
            "--peak",
            "0.5e-9",
            "-o",
            "again.tsv",
        ],
    );
    run.assert_ok();
    let file = io::read_model(&d.join("model.json")).unwrap();
    let model = coilcal::model::Model::from_file(&file).unwrap();
    let radius = file.fit.reference_radius.unwrap();
    let exc = io::read_excitations(&d.join("excitations.tsv")).unwrap();
    assert_eq!(exc.coils, file.coils);
    assert_eq!(exc.names.len(), 8, "3 homogeneous fields and 5 gradients");

    // The printed purity: the share of the field energy in the ball in the wanted component,
    // recomputed here from model.json and excitations.tsv.
    let lines: Vec<&str> = run.stdout.lines().collect();
    let head = lines
        .iter()
        .position(|l| l.contains("purity %"))
        .unwrap_or_else(|| panic!("no purity column\n{}", run.context()));
    assert!(
        lines[head].trim_end().ends_with("purity %  max |I| A"),
        "columns: `{}`",
        lines[head]
    );
    let mut printed = HashMap::new();
    for line in &lines[head + 1..] {
        let cells: Vec<&str> = line.split_whitespace().collect();
        if !cells.first().is_some_and(|c| c.starts_with("vsh_")) {
            break;
        }
        // The component description has spaces: purity is the second cell from the right.
        let purity: f64 = cells[cells.len() - 2]
            .parse()
            .unwrap_or_else(|_| panic!("bad purity in `{line}`"));
        printed.insert(cells[0].to_string(), purity);
    }
    assert_eq!(printed.len(), 8, "{}", run.context());

    let mut rng = 12345u64;
    let mut uniform = || {
        rng = rng
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (rng >> 11) as f64 / (1u64 << 53) as f64
    };
    let sphere: Vec<Vec3> = (0..20000)
        .map(|_| {
            let z = 2.0 * uniform() - 1.0;
            let phi = 2.0 * std::f64::consts::PI * uniform();
            let rho = (1.0 - z * z).sqrt();
            model.origin + Vec3::new(rho * phi.cos(), rho * phi.sin(), z) * radius
        })
        .collect();
    for (e, name) in exc.names.iter().enumerate() {
        let beta = model.coefficients_for(&exc.currents[e]);
        let (l, m) = {
            let rest = name.strip_prefix("vsh_l").unwrap();
            let (l, m) = rest.split_once("_m").unwrap();
            (l.parse::<usize>().unwrap(), m.parse::<i32>().unwrap())
        };
        let energy = |k: usize| {
            let (lk, _) = coilcal::vsh::degree_order(k);
            beta[k] * beta[k] * radius.powi(2 * lk as i32 + 1)
        };
        let total: f64 = (0..beta.len()).map(energy).sum();
        let purity = 100.0 * energy(coilcal::vsh::index(l, m)) / total;
        assert!(
            (purity - printed[name]).abs() <= 0.006,
            "{name}: printed purity {} %, recomputed {purity} %",
            printed[name]
        );
        assert!(purity > 85.0, "{name}: purity {purity} %");
        if l == 1 {
            assert!(purity > 99.0, "{name}: purity {purity} %");
            // Homogeneous fields: along -x, -z, +y for m = -1, 0, 1.
            let want = [-Vec3::x(), -Vec3::z(), Vec3::y()][(m + 1) as usize];
            let b = model.field(beta.as_slice(), &model.origin);
            assert!(b.normalize().dot(&want) > 0.99, "{name}: field {b:?}");
        }
        // Scaled to a 0.5 nT peak over the reference sphere (|B| is largest on the boundary).
        let peak = sphere
            .iter()
            .map(|p| model.field(beta.as_slice(), p).norm())
            .fold(0.0, f64::max);
        println!("{name}: purity {purity:.3} %, peak on the sphere {peak:.4e} T");
        assert!(
            (peak / 0.5e-9 - 1.0).abs() < 0.005,
            "{name}: peak {peak:e} T on the sphere"
        );
    }

    let before = files_in(d);
    let run = coilcal(
        d,
        [
            "currents",
            "model.json",
            "--peak",
            "0.5e-9",
            "--max-current",
            "1e-6",
            "-o",
            "limited.tsv",
        ],
    );
    run.assert_code(2);
    assert!(
        run.stderr.contains("--max-current") && run.stderr.contains("--peak"),
        "{}",
        run.context()
    );
    assert_eq!(files_in(d), before, "nothing written on failure");
}

// ------------------------------------------------------------------------------------- 5. bad input

#[test]
fn bad_input_exits_2_names_the_problem_and_writes_nothing() {
    let dir = tempdir();
    let d = dir.path();
    quickstart_model_and_excitations(d);
    std::fs::copy(quickstart("mapping.tsv"), d.join("mapping.tsv")).unwrap();
    let mapping_bytes = std::fs::read(d.join("mapping.tsv")).unwrap();
    let files = files_in(d);

    // A missing input file.
    let missing = d.join("no-such-mapping.tsv");
    let run = coilcal(
        d,
        [
            "fit-model".as_ref(),
            missing.as_os_str(),
            "-o".as_ref(),
            "m.json".as_ref(),
        ],
    );
    run.assert_code(2);
    assert!(
        run.stderr.contains(&missing.display().to_string()),
        "{}",
        run.context()
    );
    assert_eq!(files_in(d), files);

    // -o naming an input, spelled the same or differently: refused, the input untouched.
    for output in ["mapping.tsv", "./mapping.tsv"] {
        let run = coilcal(d, ["fit-model", "mapping.tsv", "-o", output]);
        run.assert_code(2);
        assert!(run.stderr.contains("input"), "{}", run.context());
        assert_eq!(std::fs::read(d.join("mapping.tsv")).unwrap(), mapping_bytes);
        assert_eq!(files_in(d), files);
    }
    let run = coilcal(
        d,
        [
            "basis",
            "--points",
            "mapping.tsv",
            "--lmax",
            "2",
            "-o",
            "mapping.tsv",
        ],
    );
    run.assert_code(2);
    assert_eq!(std::fs::read(d.join("mapping.tsv")).unwrap(), mapping_bytes);

    // responses.tsv naming an excitation that is neither a coil nor in excitations.tsv.
    let text = std::fs::read_to_string(quickstart("responses.tsv")).unwrap();
    let (header, body) = text.split_once('\n').unwrap();
    assert!(header.contains("\tvsh_l2_m2"));
    let bad = format!("{}\n{body}", header.replace("\tvsh_l2_m2", "\tvsh_bogus"));
    std::fs::write(d.join("responses.tsv"), bad).unwrap();
    let files = files_in(d);
    let run = coilcal(
        d,
        [
            "calibrate".as_ref(),
            "--model".as_ref(),
            "model.json".as_ref(),
            "--responses".as_ref(),
            "responses.tsv".as_ref(),
            "--excitations".as_ref(),
            "excitations.tsv".as_ref(),
            "--channels".as_ref(),
            quickstart("channels.tsv").as_os_str(),
            "-o".as_ref(),
            "calibration.tsv".as_ref(),
            "--positions".as_ref(),
            "positions.tsv".as_ref(),
        ],
    );
    run.assert_code(2);
    assert!(run.stderr.contains("vsh_bogus"), "{}", run.context());
    assert_eq!(files_in(d), files, "no calibration.tsv or positions.tsv");

    // A mapping with a cell that is not a number: file:line:col (column `name`).
    let text = std::fs::read_to_string(quickstart("mapping.tsv")).unwrap();
    let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
    let header: Vec<&str> = lines[0].split('\t').collect();
    let column = header.iter().position(|h| *h == "lp_px").unwrap(); // 0-based
    let line = 5; // 1-based line in the file: the fourth reading
    let mut cells: Vec<String> = lines[line - 1].split('\t').map(str::to_string).collect();
    cells[column] = "abc".into();
    lines[line - 1] = cells.join("\t");
    std::fs::write(d.join("bad-mapping.tsv"), lines.join("\n") + "\n").unwrap();
    let files = files_in(d);
    let run = coilcal(d, ["fit-model", "bad-mapping.tsv", "-o", "bad.json"]);
    run.assert_code(2);
    let location = format!("bad-mapping.tsv:{line}:{} (column `lp_px`)", column + 1);
    assert!(
        run.stderr.contains(&location),
        "want `{location}`\n{}",
        run.context()
    );
    assert!(run.stderr.contains("abc"), "{}", run.context());
    assert_eq!(files_in(d), files);

    // --lmax that is not a degree.
    let run = coilcal(
        d,
        ["fit-model", "mapping.tsv", "--lmax", "abc", "-o", "m.json"],
    );
    run.assert_code(2);
    assert!(run.stderr.contains("--lmax"), "{}", run.context());
    assert_eq!(files_in(d), files);
}

// ------------------------------------------------------------------------- 6. unidentifiable coils

#[test]
fn helmholtz_set_is_unidentifiable_and_says_what_is_missing() {
    let coils = CoilSet::helmholtz();
    let centre = Vec3::zeros();
    let mapping = lab::triaxial_mapping(&coils, 60, &centre, 0.1, 1e-10, 30);
    let truth = lab::random_channels(6, 2, &centre, 0.05, 1e9, 31);
    let responses = lab::responses(&coils, None, &truth, 1e-3, 1e-3, 32);
    let dir = tempdir();
    let d = dir.path();
    io::write_mapping(&d.join("mapping.tsv"), &mapping).unwrap();
    io::write_responses(&d.join("responses.tsv"), &responses).unwrap();
    coilcal(
        d,
        [
            "fit-model",
            "mapping.tsv",
            "--lmax",
            "3",
            "-o",
            "model.json",
        ],
    )
    .assert_ok();
    let run = coilcal(
        d,
        [
            "calibrate",
            "--model",
            "model.json",
            "--responses",
            "responses.tsv",
            "-o",
            "calibration.tsv",
        ],
    );
    run.assert_code(1);
    assert!(
        run.stderr.contains("Helmholtz") && run.stderr.contains("dBy/dx"),
        "{}",
        run.context()
    );
    // A computation that calibrated nothing writes nothing (an older output would stay as it was).
    assert!(!d.join("calibration.tsv").exists(), "{}", run.context());
    assert!(run.stderr.contains("unidentifiable"), "{}", run.context());
    let _ = &truth;
}

// ------------------------------------------------------------------------------ simulator and demo

/// Mean distance (m) between the dipoles of `estimated` and their true positions, matched by name.
fn mean_dipole_error(estimated: &Path, truth: &Path) -> f64 {
    let est = io::read_dipoles(estimated).unwrap();
    let truth = io::read_dipoles(truth).unwrap();
    let d: Vec<f64> = est
        .iter()
        .map(|e| {
            let t = truth
                .iter()
                .find(|t| t.source == e.source)
                .expect("same sources");
            (e.position - t.position).norm()
        })
        .collect();
    mean(&d)
}

#[test]
fn demo_runs_the_paper_and_the_calibrated_array_localizes_better_than_the_cad() {
    let dir = tempdir();
    let run = coilcal(dir.path(), ["demo", "-o", "out"]);
    run.assert_ok();
    for row in [
        "fluxgate RMS position error (mm)",
        "OPM vs CAD mean distance (mm)",
        "phantom mean error, calibrated geometry (mm)",
    ] {
        assert!(run.stdout.contains(row), "{}", run.context());
    }
    let out = dir.path().join("out");
    for fig in [
        "fig2_vsh_models",
        "fig3_excitations",
        "fig4_fluxgate_stages",
        "fig5_opm_geometry",
        "fig6_phantom",
    ] {
        for ext in ["png", "svg"] {
            let p = out.join(format!("{fig}.{ext}"));
            assert!(
                std::fs::metadata(&p)
                    .map(|m| m.len() > 1000)
                    .unwrap_or(false),
                "{}",
                p.display()
            );
        }
    }
    let report = std::fs::read_to_string(out.join("report.html")).unwrap();
    assert!(report.matches("<svg").count() >= 5 && report.contains("Figure 5"));
    // Against the simulator's truth: the fluxgate after the final stage, and the phantom.
    let fluxgate = io::read_calibration(&out.join("fluxgate_calibration.tsv")).unwrap();
    let truth = io::read_calibration(&out.join("dataset/fluxgate_truth.tsv")).unwrap();
    let errors: Vec<f64> = fluxgate
        .iter()
        .map(|r| {
            (r.position
                - truth
                    .iter()
                    .find(|t| t.channel == r.channel)
                    .unwrap()
                    .position)
                .norm()
        })
        .collect();
    assert!(
        mean(&errors) < 2e-3,
        "fluxgate mean position error {} m",
        mean(&errors)
    );
    let truth = out.join("dataset/phantom_truth.tsv");
    let calibrated = mean_dipole_error(&out.join("dipoles.tsv"), &truth);
    let cad = mean_dipole_error(&out.join("dipoles_cad.tsv"), &truth);
    assert!(
        calibrated < 0.7 * cad,
        "calibrated {calibrated} m vs CAD {cad} m"
    );
}

#[test]
fn simulate_then_localize_with_the_true_geometry_is_within_0_05_mm() {
    let dir = tempdir();
    coilcal(dir.path(), ["simulate", "--seed", "7", "-o", "lab"]).assert_ok();
    let lab = dir.path().join("lab");
    for f in [
        "mapping.tsv",
        "responses.tsv",
        "channels.tsv",
        "phantom.tsv",
        "truth.tsv",
        "phantom_truth.tsv",
        "config.toml",
    ] {
        assert!(lab.join(f).exists(), "{f}");
    }
    // The phantom is under the array (-y); bound the search to that side.
    let truth = io::read_calibration(&lab.join("truth.tsv")).unwrap();
    let ymin = truth
        .iter()
        .map(|r| r.position.y)
        .fold(f64::INFINITY, f64::min);
    let region = format!("-0.15,{},-0.1,0.15,{},0.2", ymin - 0.08, ymin - 0.005);
    coilcal(
        dir.path(),
        [
            "localize",
            "--sensors",
            "lab/truth.tsv",
            "--phantom",
            "lab/phantom.tsv",
            "--region",
            &region,
            "-o",
            "dipoles.tsv",
        ],
    )
    .assert_ok();
    let est = io::read_dipoles(&dir.path().join("dipoles.tsv")).unwrap();
    let reference = io::read_dipoles(&lab.join("phantom_truth.tsv")).unwrap();
    assert_eq!(est.len(), reference.len());
    for e in &est {
        let t = reference.iter().find(|t| t.source == e.source).unwrap();
        assert!(
            (e.position - t.position).norm() < 5e-5,
            "{}: {} m",
            e.source,
            (e.position - t.position).norm()
        );
        assert!(e.gof > 0.999);
    }
    // compare agrees, and the same config gives the same files.
    let run = coilcal(
        dir.path(),
        [
            "compare",
            "dipoles.tsv",
            "lab/phantom_truth.tsv",
            "-o",
            "errors.tsv",
        ],
    );
    run.assert_ok();
    assert!(run.stdout.contains("position mm"));
    coilcal(
        dir.path(),
        ["simulate", "--config", "lab/config.toml", "-o", "again"],
    )
    .assert_ok();
    for f in ["mapping.tsv", "responses.tsv", "phantom.tsv"] {
        assert_eq!(
            std::fs::read(lab.join(f)).unwrap(),
            std::fs::read(dir.path().join("again").join(f)).unwrap(),
            "{f}"
        );
    }
}

#[test]
fn outputs_are_byte_identical_whatever_the_thread_count() {
    let dir = tempdir();
    quickstart_model_and_excitations(dir.path());
    let mut outputs = Vec::new();
    for threads in ["1", "2"] {
        let out = Command::new(env!("CARGO_BIN_EXE_coilcal"))
            .current_dir(dir.path())
            .env("RAYON_NUM_THREADS", threads)
            .args(["calibrate", "--model", "model.json", "--responses"])
            .arg(quickstart("responses.tsv"))
            .args(["--excitations", "excitations.tsv", "--channels"])
            .arg(quickstart("channels.tsv"))
            .args(["-o", &format!("cal{threads}.tsv")])
            .output()
            .unwrap();
        assert!(out.status.success());
        outputs.push(std::fs::read(dir.path().join(format!("cal{threads}.tsv"))).unwrap());
    }
    assert_eq!(outputs[0], outputs[1]);
}

#[test]
fn lockin_recovers_the_responses_of_a_raw_recording() {
    use coilcal::types::{Drive, Recording};
    use rand::Rng;
    let fs = 1000.0;
    let drives: Vec<Drive> = (0..3)
        .map(|e| Drive {
            name: format!("coil0{}", e + 1),
            start: 2.0 * e as f64,
            stop: 2.0 * e as f64 + 2.0,
            frequency: 20.0,
            amplitude: 0.01,
            phase: if e == 1 { std::f64::consts::PI } else { 0.0 },
        })
        .collect();
    let gains = [[120.0, -35.0, 8.0], [-4.0, 60.0, 210.0]]; // V/A, per channel and drive
    let n = (6.0 * fs) as usize;
    let mut rng = lab::rng(90);
    let data = ndarray::Array2::from_shape_fn((2, n), |(c, i)| {
        let t = i as f64 / fs;
        let mut y = 0.3 + 0.01 * t + 0.05 * (2.0 * std::f64::consts::PI * 50.0 * t).sin();
        for (e, d) in drives.iter().enumerate() {
            if t >= d.start && t < d.stop {
                y += gains[c][e]
                    * d.amplitude
                    * (2.0 * std::f64::consts::PI * d.frequency * t + d.phase).sin();
            }
        }
        y + 1e-3 * rng.sample::<f64, _>(rand_distr::StandardNormal)
    });
    let rec = Recording {
        sampling_frequency: fs,
        channels: vec!["a".into(), "b".into()],
        excitations: drives,
        data,
    };
    let dir = tempdir();
    io::write_recording(&dir.path().join("run.npy"), &rec).unwrap();
    coilcal(dir.path(), ["lockin", "run.npy", "-o", "responses.tsv"]).assert_ok();
    let r = io::read_responses(&dir.path().join("responses.tsv")).unwrap();
    let sd = r.sd.as_ref().expect("responses_sd.tsv written");
    assert!(dir.path().join("responses_quadrature.tsv").exists());
    for c in 0..2 {
        for e in 0..3 {
            let got = r.values[c][e].unwrap();
            let s = sd[c][e].unwrap();
            assert!(
                (got - gains[c][e]).abs() < 5.0 * s,
                "{c},{e}: {got} vs {} (sd {s})",
                gains[c][e]
            );
            assert!(s < 0.01, "sd {s}");
        }
    }
    // --amplitude-slope on fits each drive's slope even one at a time: the same truth within the
    // noise, other numbers (auto, the default, leaves sequential drives at constant amplitudes).
    coilcal(
        dir.path(),
        [
            "lockin",
            "run.npy",
            "--amplitude-slope",
            "on",
            "-o",
            "slope.tsv",
        ],
    )
    .assert_ok();
    let s = io::read_responses(&dir.path().join("slope.tsv")).unwrap();
    let ssd = s.sd.as_ref().unwrap();
    for c in 0..2 {
        for e in 0..3 {
            let got = s.values[c][e].unwrap();
            assert!((got - gains[c][e]).abs() < 5.0 * ssd[c][e].unwrap());
            assert_ne!(got, r.values[c][e].unwrap());
        }
    }
    let out = Command::new(env!("CARGO_BIN_EXE_coilcal"))
        .current_dir(dir.path())
        .args([
            "lockin",
            "run.npy",
            "--amplitude-slope",
            "yes",
            "-o",
            "x.tsv",
        ])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("auto"));
    assert!(!dir.path().join("x.tsv").exists());
}

#[test]
fn lockin_refuses_bad_recordings_naming_the_file_and_the_fault() {
    use coilcal::io::{NpyDtype, NpyOrder};
    use coilcal::types::{Drive, Recording};
    let dir = tempdir();
    let d = dir.path();
    let rec = Recording {
        sampling_frequency: 1000.0,
        channels: vec!["a".into(), "b".into()],
        excitations: vec![Drive {
            name: "coil01".into(),
            start: 0.0,
            stop: 1.0,
            frequency: 20.0,
            amplitude: 0.01,
            phase: 0.0,
        }],
        data: ndarray::Array2::from_shape_fn((2, 1000), |(c, i)| {
            (c as f64 + 1.0) * (i as f64 * 0.1257).sin()
        }),
    };
    // Fortran order and float32 are fine.
    io::write_recording_as(
        &d.join("good.npy"),
        &rec,
        NpyDtype::Float32,
        NpyOrder::Fortran,
    )
    .unwrap();
    coilcal(d, ["lockin", "good.npy", "-o", "good.tsv"]).assert_ok();
    let run = coilcal(
        d,
        [
            "lockin",
            "good.npy",
            "-o",
            "mains.tsv",
            "--line-frequency",
            "0",
        ],
    );
    run.assert_code(2);
    assert!(
        run.stderr.contains("--line-frequency") && run.stderr.contains("`0`"),
        "{}",
        run.stderr
    );
    let none = [
        "lockin",
        "good.npy",
        "-o",
        "no-mains.tsv",
        "--line-frequency",
        "none",
    ];
    coilcal(d, none).assert_ok();
    let good = std::fs::read(d.join("good.npy")).unwrap();
    let sidecar = std::fs::read_to_string(d.join("good.json")).unwrap();
    let cases: Vec<(&str, Vec<u8>, String, &str)> = vec![
        (
            "truncated",
            good[..good.len() - 100].to_vec(),
            sidecar.clone(),
            "truncated.npy",
        ),
        (
            "int16",
            String::from_utf8_lossy(&good)
                .replace("<f4", "<i2")
                .into_bytes(),
            sidecar.clone(),
            "int16",
        ),
        (
            "magic",
            b"not an npy file at all".to_vec(),
            sidecar.clone(),
            "magic.npy",
        ),
        (
            "channels",
            good.clone(),
            sidecar.replace("\"b\"", "\"b\", \"c\""),
            "channel",
        ),
    ];
    for (name, npy, json, needle) in cases {
        std::fs::write(d.join(format!("{name}.npy")), &npy).unwrap();
        std::fs::write(d.join(format!("{name}.json")), &json).unwrap();
        let run = coilcal(
            d,
            [
                "lockin",
                &format!("{name}.npy"),
                "-o",
                &format!("{name}.tsv"),
            ],
        );
        run.assert_code(2);
        assert!(
            run.stderr.contains(name) && run.stderr.contains(needle),
            "{name}: {}",
            run.context()
        );
        assert!(!run.stderr.contains("panicked"), "{}", run.context());
        assert!(!d.join(format!("{name}.tsv")).exists());
    }
}

#[test]
#[ignore = "acceptance run (minutes in a debug build): scripts/test-slow.sh, which CI runs"]
fn demo_compare_presets_puts_both_labs_and_refinement_side_by_side() {
    let dir = tempdir();
    let run = coilcal(dir.path(), ["demo", "--compare-presets", "-o", "out"]);
    run.assert_ok();
    let header = run
        .stdout
        .lines()
        .find(|l| l.trim_start().starts_with("quantity"))
        .unwrap_or_else(|| panic!("{}", run.context()));
    for column in [
        "paper-refined",
        "paper-realistic",
        "paper-realistic-refined",
    ] {
        assert!(header.contains(column), "{}", run.context());
    }
    let out = dir.path().join("out");
    let page = std::fs::read_to_string(out.join("compare.html")).unwrap();
    assert!(page.contains("phantom mean error, separate fits"));
    for folder in [
        "paper",
        "paper-refined",
        "paper-realistic",
        "paper-realistic-refined",
    ] {
        assert!(out.join(folder).join("report.html").is_file(), "{folder}");
    }
    // The realistic lab is the harder one: its phantom error (unrefined) exceeds the paper preset's.
    let row = run
        .stdout
        .lines()
        .find(|l| l.contains("phantom mean error, calibrated geometry"))
        .unwrap();
    let v: Vec<f64> = row
        .split_whitespace()
        .filter_map(|w| w.parse().ok())
        .collect();
    // paper's value, then the four runs.
    assert_eq!(v.len(), 5, "{row}");
    assert!(v[3] > v[1], "{row}");
    let run = coilcal(
        dir.path(),
        [
            "demo",
            "--compare-presets",
            "--refine-placements",
            "-o",
            "x",
        ],
    );
    run.assert_code(2);
}

/// `demo --seeds` tabulates the demos' own numbers, and on them the acceptance of issue 11: on
/// `paper-realistic` the mean over seeds 2022-2026 of each of the paper's results (fluxgate position,
/// orientation and gain by the paper's definition, OPM-CAD, the largest joint-separate distance,
/// phantom joint and separate), each computed by the paper's own pipeline (single coils last), is
/// within ±30 % of the published value, and the joint geometry localizes the phantom better than
/// the separate one on every seed.
#[test]
#[ignore = "acceptance run (minutes in a debug build): scripts/test-slow.sh, which CI runs"]
fn demo_seeds_tabulates_the_paper_rows_and_paper_realistic_lands_within_30_percent() {
    let dir = tempdir();
    let run = coilcal(
        dir.path(),
        [
            "demo",
            "--preset",
            "paper-realistic",
            "--seeds",
            "2022-2026",
            "-o",
            "out",
        ],
    );
    run.assert_ok();
    let out = dir.path().join("out");
    for seed in 2022..=2026 {
        assert!(
            out.join(format!("seed-{seed}"))
                .join("report.html")
                .is_file(),
            "{seed}"
        );
    }
    assert!(out.join("seeds.html").is_file());
    let text = std::fs::read_to_string(out.join("seeds.tsv")).unwrap();
    let mut lines = text.lines();
    assert_eq!(
        lines.next().unwrap(),
        "quantity\tpaper\t2022\t2023\t2024\t2025\t2026\tmean\tmean/paper"
    );
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split('\t').collect()).collect();
    // The paper's rows: fluxgate (3), OPM-CAD, joint-separate distance, phantom joint and separate.
    assert_eq!(rows.len(), 7, "{text}");
    assert!(rows[0][0].contains("relative"), "{text}");
    let mut means = HashMap::new();
    for r in &rows {
        let v: Vec<f64> = r[1..].iter().map(|x| x.parse().unwrap()).collect();
        let mean = v[1..6].iter().sum::<f64>() / 5.0;
        assert!((v[6] - mean).abs() < 1.5e-3, "{r:?}");
        assert!((v[7] - v[6] / v[0]).abs() < 1e-2, "{r:?}");
        means.insert(r[0], (v[0], v[6]));
    }
    let lands = |label: &str| {
        let (_, (paper, mean)) = means
            .iter()
            .find(|(k, _)| k.contains(label))
            .unwrap_or_else(|| panic!("{label}: {text}"));
        assert!(
            (0.7 * paper..=1.3 * paper).contains(mean),
            "{label}: mean {mean} against the paper's {paper}\n{text}"
        );
        *mean
    };
    for label in [
        "fluxgate RMS position error, relative",
        "fluxgate RMS orientation error, relative",
        "fluxgate RMS gain error against the nominal",
        "OPM vs CAD mean distance",
        "largest distance between a channel's joint and separate",
    ] {
        lands(label);
    }
    // The OPM rows say which pipeline they come from (`demo_pipeline_cli` checks that they do).
    for r in &rows[3..] {
        if !r[0].contains("joint and separate positions") {
            assert!(r[0].contains("the paper's pipeline"), "{r:?}");
        }
    }
    let joint = lands("phantom mean error, calibrated geometry");
    let separate = lands("phantom mean error, separate");
    assert!(joint < separate, "joint {joint} separate {separate}");
    let per_seed = |label: &str| -> Vec<f64> {
        let r = rows.iter().find(|r| r[0].contains(label)).unwrap();
        r[2..7].iter().map(|x| x.parse().unwrap()).collect()
    };
    for (j, s) in per_seed("phantom mean error, calibrated geometry")
        .iter()
        .zip(per_seed("phantom mean error, separate"))
    {
        assert!(*j < s, "joint {j} separate {s}\n{text}");
    }
    // The same seed's demo alone prints the same numbers.
    let single = coilcal(
        dir.path(),
        [
            "demo",
            "--preset",
            "paper-realistic",
            "--seed",
            "2023",
            "-o",
            "one",
        ],
    );
    single.assert_ok();
    let line = single
        .stdout
        .lines()
        .find(|l| l.contains("OPM vs CAD mean distance"))
        .unwrap();
    let opm = rows.iter().find(|r| r[0].contains("OPM vs CAD")).unwrap();
    assert!(line.trim_end().ends_with(opm[3]), "{line} vs {opm:?}");
    let clash = coilcal(
        dir.path(),
        ["demo", "--seeds", "1-2", "--seed", "3", "-o", "x"],
    );
    clash.assert_code(2);
}
