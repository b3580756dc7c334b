//! Reliability of the `coilcal` binary on bad input: each test feeds one kind of broken file (made from the
//! shipped `examples/quickstart/` files) to the real executable in a fresh temporary folder and checks the
//! rules of the reliability issue:
//!
//! - every input error names the file, the line and column (or JSON path), what was found, what was
//!   expected, and what to do;
//! - exit code 2 for bad input, 1 for a failed computation, 0 for success;
//! - never a panic;
//! - never a partial output file: no new file after a failure, an existing output left byte for byte;
//! - `-o` equal to an input is refused.

use std::collections::BTreeSet;
use std::ffi::{OsStr, OsString};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use coilcal::io;
use coilcal::types::CalibrationRow;
use coilcal::Vec3;
use coilcal_sim::lab::{self, CoilSet};

// ------------------------------------------------------------------------------------------- helpers

/// The result of one run of the binary.
struct Run {
    code: Option<i32>,
    stdout: String,
    stderr: String,
}

impl Run {
    fn context(&self) -> String {
        format!(
            "exit code {:?}\n--- stdout\n{}\n--- stderr\n{}",
            self.code, self.stdout, self.stderr
        )
    }

    /// Checks that the run did not panic.
    fn assert_no_panic(&self) -> &Self {
        assert!(
            !self.stderr.contains("panicked") && !self.stderr.contains("RUST_BACKTRACE"),
            "the binary panicked\n{}",
            self.context()
        );
        self
    }

    /// Checks the exit code, and that the run did not panic.
    fn assert_code(&self, code: i32) -> &Self {
        self.assert_no_panic();
        assert_eq!(self.code, Some(code), "{}", self.context());
        self
    }

    fn assert_ok(&self) -> &Self {
        self.assert_code(0)
    }

    /// Checks that stderr contains every one of `words`.
    fn assert_stderr_has(&self, words: &[&str]) -> &Self {
        for w in words {
            assert!(
                self.stderr.contains(w),
                "stderr lacks `{w}`\n{}",
                self.context()
            );
        }
        self
    }
}

/// Runs `coilcal ARGS` in `dir`, no shell involved.
fn coilcal<I, S>(dir: &Path, args: I) -> Run
where
    I: IntoIterator<Item = S>,
    S: AsRef<OsStr>,
{
    let out = Command::new(env!("CARGO_BIN_EXE_coilcal"))
        .current_dir(dir)
        .args(args)
        .env_remove("RUST_BACKTRACE")
        .output()
        .expect("the coilcal binary runs");
    Run {
        code: out.status.code(),
        stdout: String::from_utf8_lossy(&out.stdout).into_owned(),
        stderr: String::from_utf8_lossy(&out.stderr).into_owned(),
    }
}

fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn quickstart(name: &str) -> PathBuf {
    repo_root().join("examples/quickstart").join(name)
}

/// The names of the files in `dir`.
fn files_in(dir: &Path) -> BTreeSet<String> {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect()
}

/// model.json (fit-model --lmax 5 on the quick-start mapping) and excitations.tsv (currents, 0.5 nT),
/// made once for the whole file.
fn shared_model() -> &'static Path {
    static DIR: OnceLock<tempfile::TempDir> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = tempfile::Builder::new()
            .prefix("reliability-model-")
            .tempdir_in(env!("CARGO_TARGET_TMPDIR"))
            .expect("a temporary folder");
        let d = dir.path();
        coilcal(
            d,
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
            d,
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
        dir
    })
    .path()
}

/// A fresh folder holding the quick-start mapping.tsv, responses.tsv (without its `_sd` sidecar),
/// channels.tsv and truth.tsv, and the shared model.json and excitations.tsv.
fn workspace() -> tempfile::TempDir {
    let dir = tempfile::tempdir().expect("a temporary folder");
    for f in ["mapping.tsv", "responses.tsv", "channels.tsv", "truth.tsv"] {
        std::fs::copy(quickstart(f), dir.path().join(f)).unwrap();
    }
    for f in ["model.json", "excitations.tsv"] {
        std::fs::copy(shared_model().join(f), dir.path().join(f)).unwrap();
    }
    dir
}

/// A table as lines of cells; `lines[0]` is line 1 of the file (the quick-start files have no comments).
#[derive(Clone)]
struct Lines(Vec<Vec<String>>);

impl Lines {
    fn read(path: &Path) -> Lines {
        let text = std::fs::read_to_string(path).unwrap();
        Lines(
            text.lines()
                .map(|l| l.split('\t').map(str::to_string).collect())
                .collect(),
        )
    }

    /// The 0-based index of column `name`.
    fn col(&self, name: &str) -> usize {
        self.0[0]
            .iter()
            .position(|h| h == name)
            .unwrap_or_else(|| panic!("no column `{name}`"))
    }

    /// Sets the cell at 1-based `line` in column `name`; returns its 1-based column number.
    fn set(&mut self, line: usize, name: &str, value: &str) -> usize {
        let c = self.col(name);
        self.0[line - 1][c] = value.to_string();
        c + 1
    }

    /// The 1-based line of the row whose first cell is `key`.
    fn line_of(&self, key: &str) -> usize {
        1 + self
            .0
            .iter()
            .position(|r| r[0] == key)
            .unwrap_or_else(|| panic!("no row `{key}`"))
    }

    fn text(&self) -> String {
        let mut s: String = self
            .0
            .iter()
            .map(|r| r.join("\t"))
            .collect::<Vec<_>>()
            .join("\n");
        s.push('\n');
        s
    }

    fn write(&self, path: &Path) {
        std::fs::write(path, self.text()).unwrap();
    }
}

/// `coilcal calibrate` in `dir` with model.json and excitations.tsv, the given responses and channels
/// (relative to `dir`), `-o output`, and `extra` arguments.
fn calibrate(
    dir: &Path,
    responses: &str,
    channels: Option<&str>,
    output: &str,
    extra: &[&str],
) -> Run {
    let mut args: Vec<OsString> = vec![
        "calibrate".into(),
        "--model".into(),
        "model.json".into(),
        "--responses".into(),
        responses.into(),
        "--excitations".into(),
        "excitations.tsv".into(),
        "-o".into(),
        output.into(),
    ];
    if let Some(c) = channels {
        args.extend(["--channels".into(), c.into()]);
    }
    args.extend(extra.iter().map(OsString::from));
    coilcal(dir, args)
}

/// Runs `args` in `dir` and checks a bad-input failure: exit code 2, stderr contains `place` (e.g.
/// ``mapping.tsv:3:2 (column `y`)``) and every one of `words`, and no file was added to or changed in
/// `dir`. Returns the run.
fn refused(dir: &Path, args: &[&str], place: &str, words: &[&str]) -> Run {
    let before = snapshot(dir);
    let run = coilcal(dir, args);
    run.assert_code(2);
    run.assert_stderr_has(&[place]).assert_stderr_has(words);
    assert_unchanged(dir, &before, &run.context());
    run
}

/// The files of `dir` with their bytes.
type Snapshot = Vec<(String, Vec<u8>)>;

fn snapshot(dir: &Path) -> Snapshot {
    files_in(dir)
        .into_iter()
        .map(|f| {
            let bytes = std::fs::read(dir.join(&f)).unwrap_or_default();
            (f, bytes)
        })
        .collect()
}

/// Checks that `dir` still holds exactly the files of `before`, byte for byte; names the differences.
fn assert_unchanged(dir: &Path, before: &Snapshot, what: &str) {
    let after = snapshot(dir);
    if after == *before {
        return;
    }
    let names = |s: &Snapshot| s.iter().map(|(n, _)| n.clone()).collect::<BTreeSet<_>>();
    let (old, new) = (names(before), names(&after));
    let changed: Vec<&String> = before
        .iter()
        .filter(|(n, b)| after.iter().any(|(m, c)| m == n && c != b))
        .map(|(n, _)| n)
        .collect();
    panic!(
        "a failed run changed the folder: new files {:?}, removed {:?}, changed {:?}\n{what}",
        new.difference(&old).collect::<Vec<_>>(),
        old.difference(&new).collect::<Vec<_>>(),
        changed
    );
}

/// The location prefix of a cell error: ``FILE:LINE:COL (column `NAME`)``.
fn cell(file: &str, line: usize, col: usize, name: &str) -> String {
    format!("{file}:{line}:{col} (column `{name}`)")
}

/// A seeded generator (SplitMix64) of uniform and standard normal numbers.
struct Rng(u64);

impl Rng {
    fn uniform(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        ((z >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    }

    fn normal(&mut self) -> f64 {
        let (u, v) = (self.uniform(), self.uniform());
        (-2.0 * u.ln()).sqrt() * (2.0 * std::f64::consts::PI * v).cos()
    }
}

/// RMS over channels of the position error (m) of `est` against `truth`, matched by name; a channel
/// without a position (not calibrated) counts as infinitely wrong.
fn rms_position_error(est: &[CalibrationRow], truth: &[CalibrationRow]) -> f64 {
    assert_eq!(est.len(), truth.len());
    let sum: f64 = truth
        .iter()
        .map(|t| {
            let r = est
                .iter()
                .find(|r| r.channel == t.channel)
                .unwrap_or_else(|| panic!("channel {} missing", t.channel));
            let d = (r.position - t.position).norm();
            if d.is_finite() {
                d * d
            } else {
                f64::INFINITY
            }
        })
        .sum();
    (sum / truth.len() as f64).sqrt()
}

/// The quick-start coil names (the mapping's coil columns).
const COILS: [&str; 12] = [
    "sq_px", "lp_px", "sq_mx", "lp_mx", "sq_py", "lp_py", "sq_my", "lp_my", "sq_pz", "lp_pz",
    "sq_mz", "lp_mz",
];

/// responses.tsv with the column of `coil` replaced by seeded normal numbers of the RMS size of all
/// the coil columns.
fn break_coil(responses: &Lines, coil: &str, seed: u64) -> Lines {
    let mut out = responses.clone();
    let cols: Vec<usize> = COILS.iter().map(|c| responses.col(c)).collect();
    let values: Vec<f64> = responses.0[1..]
        .iter()
        .flat_map(|r| cols.iter().map(|&c| r[c].parse::<f64>().unwrap()))
        .collect();
    let rms = (values.iter().map(|v| v * v).sum::<f64>() / values.len() as f64).sqrt();
    let mut rng = Rng(seed);
    let c = responses.col(coil);
    for row in out.0.iter_mut().skip(1) {
        row[c] = format!("{:e}", rng.normal() * rms);
    }
    out
}

// ---------------------------------------------------------------------------------------------- help

#[test]
fn help_exits_0_for_the_tool_and_every_subcommand() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    for args in [&["--help"][..], &["help"], &["--version"]] {
        let run = coilcal(d, args);
        run.assert_ok();
        assert!(!run.stdout.is_empty(), "{args:?}\n{}", run.context());
    }
    for sub in [
        "basis",
        "fit-model",
        "currents",
        "calibrate",
        "localize",
        "compare",
        "demo",
        "simulate",
    ] {
        let run = coilcal(d, [sub, "--help"]);
        run.assert_ok();
        assert!(run.stdout.contains("Usage"), "{sub}\n{}", run.context());
        coilcal(d, ["help", sub]).assert_ok();
    }
    // Misuse of the command line is bad input.
    coilcal(d, Vec::<&str>::new()).assert_code(2);
    coilcal(d, ["calibrate", "--no-such-option"]).assert_code(2);
    coilcal(d, ["no-such-command"]).assert_code(2);
    assert!(files_in(d).is_empty(), "help writes nothing");
}

// --------------------------------------------------------------------------------- number cells

/// The bad cell values, and a word of the message each must give.
const BAD_NUMBERS: [(&str, &str); 5] = [
    ("NaN", "not a finite number"),
    ("inf", "not a finite number"),
    ("-inf", "not a finite number"),
    ("1e999", "not a finite number"),
    ("abc", "is not a number"),
];

#[test]
fn nan_infinities_and_non_numbers_in_mapping_cells_name_the_cell() {
    let dir = workspace();
    let d = dir.path();
    let clean = Lines::read(&d.join("mapping.tsv"));
    // A position, an axis component and a coil column, on different lines.
    for (i, (value, word)) in BAD_NUMBERS.iter().enumerate() {
        for (k, column) in ["y", "nz", "lp_px"].iter().enumerate() {
            let line = 2 + 7 * i + 3 * k;
            let mut bad = clean.clone();
            let col = bad.set(line, column, value);
            bad.write(&d.join("bad-mapping.tsv"));
            refused(
                d,
                &["fit-model", "bad-mapping.tsv", "-o", "out.json"],
                &cell("bad-mapping.tsv", line, col, column),
                &[&format!("`{value}`"), word, "expected", "number", "hint:"],
            );
        }
    }
}

#[test]
fn nan_infinities_and_non_numbers_in_responses_cells_name_the_cell() {
    let dir = workspace();
    let d = dir.path();
    let clean = Lines::read(&d.join("responses.tsv"));
    for (i, (value, word)) in BAD_NUMBERS.iter().enumerate() {
        for (k, column) in ["sq_px", "vsh_l2_m0"].iter().enumerate() {
            let line = 2 + 3 * i + k;
            let mut bad = clean.clone();
            let col = bad.set(line, column, value);
            bad.write(&d.join("bad-responses.tsv"));
            refused(
                d,
                &[
                    "calibrate",
                    "--model",
                    "model.json",
                    "--responses",
                    "bad-responses.tsv",
                    "--excitations",
                    "excitations.tsv",
                    "--channels",
                    "channels.tsv",
                    "-o",
                    "calibration.tsv",
                ],
                &cell("bad-responses.tsv", line, col, column),
                &[&format!("`{value}`"), word, "expected", "n/a", "hint:"],
            );
        }
    }
}

#[test]
fn nan_infinities_and_non_numbers_in_channels_cells_name_the_cell() {
    let dir = workspace();
    let d = dir.path();
    let clean = Lines::read(&d.join("channels.tsv"));
    for (i, (value, word)) in BAD_NUMBERS.iter().enumerate() {
        for (k, column) in ["x", "ny"].iter().enumerate() {
            let line = 2 + 3 * i + k;
            let mut bad = clean.clone();
            let col = bad.set(line, column, value);
            bad.write(&d.join("bad-channels.tsv"));
            refused(
                d,
                &[
                    "calibrate",
                    "--model",
                    "model.json",
                    "--responses",
                    "responses.tsv",
                    "--excitations",
                    "excitations.tsv",
                    "--channels",
                    "bad-channels.tsv",
                    "-o",
                    "calibration.tsv",
                ],
                &cell("bad-channels.tsv", line, col, column),
                &[&format!("`{value}`"), word, "expected", "hint:"],
            );
        }
    }
}

// ------------------------------------------------------------------------------------ table shape

/// The calibrate arguments with one input replaced: `which` is `responses`, `channels` or
/// `excitations`, `file` the replacement.
fn calibrate_args<'a>(which: &str, file: &'a str) -> Vec<&'a str> {
    let pick = |name: &str, default: &'a str| if name == which { file } else { default };
    vec![
        "calibrate",
        "--model",
        "model.json",
        "--responses",
        pick("responses", "responses.tsv"),
        "--excitations",
        pick("excitations", "excitations.tsv"),
        "--channels",
        pick("channels", "channels.tsv"),
        "-o",
        "calibration.tsv",
    ]
}

#[test]
fn ragged_rows_name_the_line_and_both_counts() {
    let dir = workspace();
    let d = dir.path();
    // A short mapping row.
    let mut m = Lines::read(&d.join("mapping.tsv"));
    let n = m.0[0].len();
    m.0[4].pop();
    m.write(&d.join("ragged.tsv"));
    refused(
        d,
        &["fit-model", "ragged.tsv", "-o", "out.json"],
        "ragged.tsv:5:",
        &[
            &format!("{} fields", n - 1),
            &format!("{n} columns"),
            "header (line 1)",
            "hint:",
        ],
    );
    // A long responses row, a short channels row, a short excitations row.
    for (which, source, line, grow) in [
        ("responses", "responses.tsv", 7, true),
        ("channels", "channels.tsv", 3, false),
        ("excitations", "excitations.tsv", 4, false),
    ] {
        let mut t = Lines::read(&d.join(source));
        let n = t.0[0].len();
        if grow {
            t.0[line - 1].push("1.5".into());
        } else {
            t.0[line - 1].pop();
        }
        let file = format!("ragged-{source}");
        t.write(&d.join(&file));
        let got = if grow { n + 1 } else { n - 1 };
        refused(
            d,
            &calibrate_args(which, &file),
            &format!("{file}:{line}:"),
            &[&format!("{got} fields"), &format!("{n} columns"), "hint:"],
        );
    }
}

#[test]
fn a_missing_required_column_is_named_with_the_columns_found() {
    let dir = workspace();
    let d = dir.path();
    let drop = |source: &str, column: &str, file: &str| {
        let t = Lines::read(&d.join(source));
        let c = t.col(column);
        let mut out = t.clone();
        for r in &mut out.0 {
            r.remove(c);
        }
        out.write(&d.join(file));
    };
    drop("mapping.tsv", "z", "no-z.tsv");
    refused(
        d,
        &["fit-model", "no-z.tsv", "-o", "out.json"],
        "no-z.tsv:1:",
        &["missing required column `z`", "found columns", "hint:"],
    );
    drop("mapping.tsv", "nx", "no-nx.tsv");
    refused(
        d,
        &["fit-model", "no-nx.tsv", "-o", "out.json"],
        "no-nx.tsv:1:",
        &["missing required column `nx`", "hint:"],
    );
    for (which, source, column) in [
        ("responses", "responses.tsv", "channel"),
        ("channels", "channels.tsv", "channel"),
        ("excitations", "excitations.tsv", "excitation"),
    ] {
        let file = format!("no-{column}-{source}");
        drop(source, column, &file);
        refused(
            d,
            &calibrate_args(which, &file),
            &format!("{file}:1:"),
            &[
                &format!("missing required column `{column}`"),
                "found columns",
                "hint:",
            ],
        );
    }
}

#[test]
fn duplicate_column_names_name_the_header_cell() {
    let dir = workspace();
    let d = dir.path();
    let mut m = Lines::read(&d.join("mapping.tsv"));
    let first = m.col("sq_px") + 1;
    let col = m.set(1, "lp_px", "sq_px");
    m.write(&d.join("dup.tsv"));
    refused(
        d,
        &["fit-model", "dup.tsv", "-o", "out.json"],
        &cell("dup.tsv", 1, col, "sq_px"),
        &[
            "duplicate column name `sq_px`",
            &format!("columns {first} and {col}"),
            "hint:",
        ],
    );
    let mut r = Lines::read(&d.join("responses.tsv"));
    let col = r.set(1, "vsh_l2_m2", "vsh_l1_m0");
    r.write(&d.join("dup-responses.tsv"));
    refused(
        d,
        &calibrate_args("responses", "dup-responses.tsv"),
        &cell("dup-responses.tsv", 1, col, "vsh_l1_m0"),
        &["duplicate column name `vsh_l1_m0`", "hint:"],
    );
}

#[test]
fn duplicate_channel_names_name_both_lines() {
    let dir = workspace();
    let d = dir.path();
    for (which, source) in [("responses", "responses.tsv"), ("channels", "channels.tsv")] {
        let mut t = Lines::read(&d.join(source));
        let line = t.line_of("ch0005");
        t.set(line, "channel", "ch0002");
        let file = format!("dup-{source}");
        t.write(&d.join(&file));
        refused(
            d,
            &calibrate_args(which, &file),
            &cell(&file, line, 1, "channel"),
            &["duplicate channel `ch0002`", "line 3", "unique", "hint:"],
        );
    }
}

#[test]
fn empty_tables_header_only_or_empty_file_are_refused() {
    let dir = workspace();
    let d = dir.path();
    let header = |source: &str| Lines(vec![Lines::read(&d.join(source)).0[0].clone()]);
    header("mapping.tsv").write(&d.join("header-only.tsv"));
    refused(
        d,
        &["fit-model", "header-only.tsv", "-o", "out.json"],
        "header-only.tsv:1:",
        &["no data rows", "hint:"],
    );
    for (content, name) in [
        (&b""[..], "empty.tsv"),
        (b"\xEF\xBB\xBF\r\n# nothing\n", "bom-comment.tsv"),
    ] {
        std::fs::write(d.join(name), content).unwrap();
        refused(
            d,
            &["fit-model", name, "-o", "out.json"],
            &format!("{name}: "),
            &["empty", "header row", "hint:"],
        );
    }
    for (which, source) in [
        ("responses", "responses.tsv"),
        ("channels", "channels.tsv"),
        ("excitations", "excitations.tsv"),
    ] {
        let file = format!("header-only-{source}");
        header(source).write(&d.join(&file));
        refused(
            d,
            &calibrate_args(which, &file),
            &format!("{file}:1:"),
            &["no data rows", "hint:"],
        );
        let file = format!("empty-{source}");
        std::fs::write(d.join(&file), b"").unwrap();
        refused(
            d,
            &calibrate_args(which, &file),
            &format!("{file}: "),
            &["empty", "hint:"],
        );
    }
}

// ------------------------------------------------------------------------------- encodings

/// `text` with a UTF-8 byte-order mark and CRLF line ends.
fn bom_crlf(text: &str) -> Vec<u8> {
    let mut out = vec![0xEF, 0xBB, 0xBF];
    out.extend(text.replace('\n', "\r\n").into_bytes());
    out
}

#[test]
fn a_bom_and_crlf_line_ends_are_accepted_silently_with_identical_results() {
    let dir = workspace();
    let d = dir.path();
    for f in [
        "mapping.tsv",
        "responses.tsv",
        "channels.tsv",
        "excitations.tsv",
        "model.json",
    ] {
        let text = std::fs::read_to_string(d.join(f)).unwrap();
        std::fs::write(d.join(format!("win-{f}")), bom_crlf(&text)).unwrap();
    }
    // fit-model: the same model.json, byte for byte.
    let clean = coilcal(d, ["fit-model", "mapping.tsv", "-o", "clean.json"]);
    clean.assert_ok();
    let win = coilcal(d, ["fit-model", "win-mapping.tsv", "-o", "win.json"]);
    win.assert_ok();
    assert_eq!(win.stderr, clean.stderr, "{}", win.context());
    assert_eq!(
        std::fs::read(d.join("win.json")).unwrap(),
        std::fs::read(d.join("clean.json")).unwrap()
    );
    // currents from a BOM+CRLF model.json: the same excitations.
    coilcal(
        d,
        [
            "currents",
            "model.json",
            "--peak",
            "0.5e-9",
            "-o",
            "clean-exc.tsv",
        ],
    )
    .assert_ok();
    coilcal(
        d,
        [
            "currents",
            "win-model.json",
            "--peak",
            "0.5e-9",
            "-o",
            "win-exc.tsv",
        ],
    )
    .assert_ok();
    assert_eq!(
        std::fs::read(d.join("win-exc.tsv")).unwrap(),
        std::fs::read(d.join("clean-exc.tsv")).unwrap()
    );
    // calibrate with every input BOM+CRLF: the same calibration.tsv, and no warning.
    let clean = calibrate(d, "responses.tsv", Some("channels.tsv"), "clean.tsv", &[]);
    clean.assert_ok();
    assert_eq!(
        clean.stderr,
        "",
        "the clean run is silent\n{}",
        clean.context()
    );
    let win = coilcal(
        d,
        [
            "calibrate",
            "--model",
            "win-model.json",
            "--responses",
            "win-responses.tsv",
            "--excitations",
            "win-excitations.tsv",
            "--channels",
            "win-channels.tsv",
            "-o",
            "win.tsv",
        ],
    );
    win.assert_ok();
    assert_eq!(win.stderr, "", "accepted silently\n{}", win.context());
    assert_eq!(
        std::fs::read(d.join("win.tsv")).unwrap(),
        std::fs::read(d.join("clean.tsv")).unwrap()
    );
}

#[test]
fn a_comma_separated_file_is_refused_as_comma_separated() {
    let dir = workspace();
    let d = dir.path();
    let csv = |source: &str, file: &str| {
        let text = std::fs::read_to_string(d.join(source)).unwrap();
        std::fs::write(d.join(file), text.replace('\t', ",")).unwrap();
    };
    csv("mapping.tsv", "mapping.csv");
    refused(
        d,
        &["fit-model", "mapping.csv", "-o", "out.json"],
        "mapping.csv:1:",
        &["comma-separated", "tab-separated", "hint:"],
    );
    for (which, source) in [
        ("responses", "responses.tsv"),
        ("channels", "channels.tsv"),
        ("excitations", "excitations.tsv"),
    ] {
        let file = source.replace(".tsv", ".csv");
        csv(source, &file);
        refused(
            d,
            &calibrate_args(which, &file),
            &format!("{file}:1:"),
            &["comma-separated", "tab-separated", "hint:"],
        );
    }
}

// ------------------------------------------------------------------------- files that disagree

#[test]
fn excitations_naming_coils_the_model_does_not_have_are_refused_by_name() {
    let dir = workspace();
    let d = dir.path();
    let mut e = Lines::read(&d.join("excitations.tsv"));
    e.set(1, "lp_mz", "zgrad");
    e.write(&d.join("other-coils.tsv"));
    refused(
        d,
        &calibrate_args("excitations", "other-coils.tsv"),
        "other-coils.tsv",
        &["zgrad", "does not have", "lp_mz"],
    );
}

#[test]
fn responses_naming_excitations_that_do_not_exist_are_refused_by_name() {
    let dir = workspace();
    let d = dir.path();
    let mut r = Lines::read(&d.join("responses.tsv"));
    r.set(1, "vsh_l2_m1", "vsh_l3_m0");
    r.write(&d.join("unknown-exc.tsv"));
    refused(
        d,
        &calibrate_args("responses", "unknown-exc.tsv"),
        "unknown-exc.tsv",
        &["vsh_l3_m0", "neither", "excitations"],
    );
    // Without --excitations, the designed excitations are unknown, and the message says to pass it.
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
    run.assert_code(2)
        .assert_stderr_has(&["responses.tsv", "vsh_l1_m0", "--excitations"]);
    assert!(!d.join("calibration.tsv").exists());
}

#[test]
fn channels_missing_from_either_file_warn_by_name_and_succeed() {
    let dir = workspace();
    let d = dir.path();
    let without = |source: &str, file: &str| {
        let mut t = Lines::read(&d.join(source));
        t.0.retain(|r| r[0] != "ch0011");
        t.write(&d.join(file));
    };
    // In channels.tsv, not in the responses.
    without("responses.tsv", "fewer-responses.tsv");
    let run = calibrate(d, "fewer-responses.tsv", Some("channels.tsv"), "a.tsv", &[]);
    run.assert_ok()
        .assert_stderr_has(&["warning", "ch0011", "without responses"]);
    let rows = io::read_calibration(&d.join("a.tsv")).unwrap();
    assert_eq!(rows.len(), 15);
    assert!(rows.iter().all(|r| r.status == "ok"), "{}", run.context());
    // In the responses, not in channels.tsv: fitted as its own sensor.
    std::fs::create_dir(d.join("b")).unwrap();
    without("channels.tsv", "b/channels.tsv");
    let run = calibrate(d, "responses.tsv", Some("b/channels.tsv"), "b.tsv", &[]);
    run.assert_ok()
        .assert_stderr_has(&["warning", "ch0011", "missing from channels.tsv"]);
    let rows = io::read_calibration(&d.join("b.tsv")).unwrap();
    assert_eq!(rows.len(), 16);
    assert!(rows.iter().all(|r| r.status == "ok"), "{}", run.context());
    let lone = rows.iter().find(|r| r.channel == "ch0011").unwrap();
    assert_eq!(lone.sensor, "ch0011", "its own sensor");
}

// ----------------------------------------------------------------------------------------- units

/// `source` with the columns `columns` multiplied by `factor`, written to `file`.
fn scaled(d: &Path, source: &str, columns: &[&str], factor: f64, file: &str) {
    let mut t = Lines::read(&d.join(source));
    let cols: Vec<usize> = columns.iter().map(|c| t.col(c)).collect();
    for row in t.0.iter_mut().skip(1) {
        for &c in &cols {
            let v: f64 = row[c].parse().unwrap();
            row[c] = format!("{:e}", v * factor);
        }
    }
    t.write(&d.join(file));
}

#[test]
fn a_mapping_in_millimetres_or_centimetres_is_refused_unless_no_unit_check() {
    let dir = workspace();
    let d = dir.path();
    for (factor, file, unit, divide) in [
        (
            1000.0,
            "mapping-mm.tsv",
            "millimetres",
            "divide the positions by 1000",
        ),
        (
            100.0,
            "mapping-cm.tsv",
            "centimetres",
            "divide the positions by 100",
        ),
    ] {
        scaled(d, "mapping.tsv", &["x", "y", "z"], factor, file);
        refused(
            d,
            &["fit-model", file, "-o", "out.json"],
            file,
            &[unit, "metres", divide, "--no-unit-check"],
        );
        coilcal(d, ["fit-model", file, "--no-unit-check", "-o", "out.json"]).assert_ok();
        assert!(io::read_model(&d.join("out.json")).is_ok());
        std::fs::remove_file(d.join("out.json")).unwrap();
        // currents --mapping checks the positions too.
        refused(
            d,
            &[
                "currents",
                "model.json",
                "--peak",
                "0.5e-9",
                "--mapping",
                file,
                "-o",
                "exc.tsv",
            ],
            file,
            &[unit, "--no-unit-check"],
        );
    }
}

#[test]
fn coil_fields_in_nanotesla_per_ampere_are_refused_unless_no_unit_check() {
    let dir = workspace();
    let d = dir.path();
    scaled(d, "mapping.tsv", &COILS, 1e9, "mapping-nT.tsv");
    refused(
        d,
        &["fit-model", "mapping-nT.tsv", "-o", "out.json"],
        "mapping-nT.tsv",
        &["nT/A", "tesla per ampere", "1e-9", "--no-unit-check"],
    );
    coilcal(
        d,
        [
            "fit-model",
            "--no-unit-check",
            "mapping-nT.tsv",
            "-o",
            "out.json",
        ],
    )
    .assert_ok();
    assert!(io::read_model(&d.join("out.json")).is_ok());
}

#[test]
fn a_channels_table_in_millimetres_is_refused_unless_no_unit_check() {
    let dir = workspace();
    let d = dir.path();
    scaled(
        d,
        "channels.tsv",
        &["x", "y", "z"],
        1000.0,
        "channels-mm.tsv",
    );
    refused(
        d,
        &calibrate_args("channels", "channels-mm.tsv"),
        "channels-mm.tsv",
        &["millimetres", "1000", "--no-unit-check"],
    );
    let run = calibrate(
        d,
        "responses.tsv",
        Some("channels-mm.tsv"),
        "calibration.tsv",
        &["--no-unit-check"],
    );
    run.assert_ok();
    assert!(d.join("calibration.tsv").exists());
}

#[test]
fn direction_vectors_far_from_unit_length_name_the_row() {
    let dir = workspace();
    let d = dir.path();
    let mut m = Lines::read(&d.join("mapping.tsv"));
    for c in ["nx", "ny", "nz"] {
        let v: f64 = m.0[6][m.col(c)].parse().unwrap();
        m.set(7, c, &format!("{:e}", 2.0 * v));
    }
    m.write(&d.join("long-axis.tsv"));
    refused(
        d,
        &["fit-model", "long-axis.tsv", "-o", "out.json"],
        "long-axis.tsv:7:",
        &["length 2.0000", "unit vector", "hint:"],
    );
    // Slightly off is renormalised: 5 % longer.
    let mut m = Lines::read(&d.join("mapping.tsv"));
    for c in ["nx", "ny", "nz"] {
        let v: f64 = m.0[6][m.col(c)].parse().unwrap();
        m.set(7, c, &format!("{:e}", 1.05 * v));
    }
    m.write(&d.join("slightly-long.tsv"));
    coilcal(d, ["fit-model", "slightly-long.tsv", "-o", "ok.json"]).assert_ok();

    for (scale, file, words) in [
        (
            1000.0,
            "axis-mm.tsv",
            &["length 1000", "unit vector", "hint:"][..],
        ),
        (
            0.5,
            "axis-half.tsv",
            &["length 0.5000", "unit vector", "hint:"],
        ),
        (
            0.0,
            "axis-zero.tsv",
            &["length 0.0000", "no direction", "hint:"],
        ),
    ] {
        let mut c = Lines::read(&d.join("channels.tsv"));
        let line = c.line_of("ch0006");
        for k in ["nx", "ny", "nz"] {
            let v: f64 = c.0[line - 1][c.col(k)].parse().unwrap();
            c.set(line, k, &format!("{:e}", scale * v));
        }
        c.write(&d.join(file));
        refused(
            d,
            &calibrate_args("channels", file),
            &format!("{file}:{line}:"),
            words,
        );
    }
}

// ----------------------------------------------------------------------------- failed computations

#[test]
fn a_helmholtz_set_cannot_determine_position_exit_1_naming_the_missing_gradients() {
    let coils = CoilSet::helmholtz();
    let centre = Vec3::zeros();
    let mapping = lab::triaxial_mapping(&coils, 60, &centre, 0.1, 1e-10, 40);
    let truth = lab::random_channels(4, 2, &centre, 0.05, 1e9, 41);
    let responses = lab::responses(&coils, None, &truth, 1e-3, 1e-3, 42);
    let dir = tempfile::tempdir().unwrap();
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
    run.assert_code(1).assert_stderr_has(&[
        "unidentifiable",
        "Helmholtz",
        "dBy/dx",
        "no channel could be calibrated",
    ]);
}

#[test]
fn a_model_that_fits_its_mapping_poorly_is_refused_naming_max_model_nrmse() {
    let dir = workspace();
    let d = dir.path();
    coilcal(
        d,
        [
            "fit-model",
            "mapping.tsv",
            "--lmax",
            "1",
            "--max-model-nrmse",
            "1",
            "-o",
            "poor.json",
        ],
    )
    .assert_ok();
    let run = refused(
        d,
        &[
            "calibrate",
            "--model",
            "poor.json",
            "--responses",
            "responses.tsv",
            "--excitations",
            "excitations.tsv",
            "-o",
            "calibration.tsv",
        ],
        "poor.json",
        &["--max-model-nrmse", "5 %", "sq_px", "lp_mz", "--lmax"],
    );
    assert!(!run.stderr.contains("caused by"), "{}", run.context());
    // Raising the limit lets it through (lmax 1 then cannot locate anything: exit 1, with the reason).
    let run = coilcal(
        d,
        [
            "calibrate",
            "--model",
            "poor.json",
            "--responses",
            "responses.tsv",
            "--excitations",
            "excitations.tsv",
            "--max-model-nrmse",
            "0.5",
            "-o",
            "calibration.tsv",
        ],
    );
    run.assert_code(1)
        .assert_stderr_has(&["lmax 1", "lmax >= 2"]);
}

// ------------------------------------------------------------------------------------- model.json

/// Runs calibrate and currents on the model `file` in `dir`; both must refuse it naming `place`.
fn model_refused(d: &Path, file: &str, place: &str, words: &[&str]) {
    refused(
        d,
        &[
            "calibrate",
            "--model",
            file,
            "--responses",
            "responses.tsv",
            "--excitations",
            "excitations.tsv",
            "-o",
            "calibration.tsv",
        ],
        place,
        words,
    );
    refused(
        d,
        &["currents", file, "--peak", "0.5e-9", "-o", "exc.tsv"],
        place,
        words,
    );
}

#[test]
fn a_model_of_another_format_version_is_refused_at_format() {
    let dir = workspace();
    let d = dir.path();
    let text = std::fs::read_to_string(d.join("model.json")).unwrap();
    assert!(text.contains("\"coilcal-model/1\""));
    std::fs::write(
        d.join("v2.json"),
        text.replace("\"coilcal-model/1\"", "\"coilcal-model/2\""),
    )
    .unwrap();
    model_refused(
        d,
        "v2.json",
        "v2.json, at `format`",
        &[
            "coilcal-model/2",
            "different version",
            "coilcal-model/1",
            "hint:",
        ],
    );
}

#[test]
fn a_truncated_model_is_refused_with_the_line_and_column() {
    let dir = workspace();
    let d = dir.path();
    let text = std::fs::read_to_string(d.join("model.json")).unwrap();
    let half = &text[..text.len() / 2];
    std::fs::write(d.join("half.json"), half).unwrap();
    let line = 1 + half.matches('\n').count();
    model_refused(
        d,
        "half.json",
        &format!("half.json:{line}:"),
        &["truncated", "hint:"],
    );
}

#[test]
fn a_coefficient_row_of_the_wrong_length_is_refused_at_its_json_path() {
    let dir = workspace();
    let d = dir.path();
    let text = std::fs::read_to_string(d.join("model.json")).unwrap();
    // The fifth coefficient row (coefficients[4]) loses its last number.
    let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
    let rows: Vec<usize> = (0..lines.len())
        .filter(|&i| lines[i].trim_start().starts_with('['))
        .collect();
    let l = &mut lines[rows[4]];
    let cut = l.rfind(", ").unwrap();
    let end = l.rfind(']').unwrap();
    l.replace_range(cut..end, "");
    std::fs::write(d.join("short-row.json"), lines.join("\n") + "\n").unwrap();
    model_refused(
        d,
        "short-row.json",
        "short-row.json, at `coefficients[4]`",
        &["11 numbers", "one per coil (12)"],
    );
}

// ----------------------------------------------------------------------------------- bad channels

#[test]
fn dead_and_missing_value_channels_get_bad_input_and_the_others_stay_ok() {
    let dir = workspace();
    let d = dir.path();
    let mut r = Lines::read(&d.join("responses.tsv"));
    let excitations: Vec<String> = r.0[0][1..].to_vec();
    let dead = r.line_of("ch0003");
    let all_na = r.line_of("ch0009");
    let few_na = r.line_of("ch0005");
    for e in &excitations {
        r.set(dead, e, "0");
        r.set(all_na, e, "n/a");
    }
    for e in ["lp_px", "sq_py", "vsh_l2_m0"] {
        r.set(few_na, e, "n/a");
    }
    r.write(&d.join("bad-channels.tsv"));
    let run = calibrate(
        d,
        "bad-channels.tsv",
        Some("channels.tsv"),
        "calibration.tsv",
        &[],
    );
    run.assert_ok()
        .assert_stderr_has(&["bad-input", "ch0003", "zero", "ch0009"]);
    let rows = io::read_calibration(&d.join("calibration.tsv")).unwrap();
    assert_eq!(rows.len(), 16);
    for row in &rows {
        let want = match row.channel.as_str() {
            "ch0003" | "ch0009" => "bad-input",
            _ => "ok",
        };
        assert_eq!(row.status, want, "{}\n{}", row.channel, run.context());
    }
    // The channels sharing a sensor with the bad ones are still calibrated.
    let truth = io::read_calibration(&d.join("truth.tsv")).unwrap();
    for name in ["ch0004", "ch0010", "ch0005"] {
        let est = rows.iter().find(|r| r.channel == name).unwrap();
        let t = truth.iter().find(|r| r.channel == name).unwrap();
        let err = (est.position - t.position).norm();
        assert!(err < 1e-3, "{name}: position off by {:.3} mm", err * 1e3);
    }
}

// ------------------------------------------------------------------------------------ broken coil

#[test]
fn a_broken_coil_is_left_out_by_name_and_the_calibration_stays_accurate() {
    let dir = workspace();
    let d = dir.path();
    let truth = io::read_calibration(&d.join("truth.tsv")).unwrap();
    calibrate(d, "responses.tsv", Some("channels.tsv"), "clean.tsv", &[]).assert_ok();
    let clean = rms_position_error(&io::read_calibration(&d.join("clean.tsv")).unwrap(), &truth);

    let coil = "lp_py";
    break_coil(&Lines::read(&d.join("responses.tsv")), coil, 2024).write(&d.join("broken.tsv"));
    let run = calibrate(d, "broken.tsv", Some("channels.tsv"), "robust.tsv", &[]);
    run.assert_ok().assert_stderr_has(&[
        "warning",
        &format!("excitation {coil} looks broken"),
        "--keep-all-excitations",
    ]);
    // The warning gives the relative prediction error as a meaningful percentage (issue 7: "0 times"):
    // a broken coil's responses are not predicted at all, tens of % off or more.
    let miss: f64 = run
        .stderr
        .split("with a median error of ")
        .nth(1)
        .and_then(|s| s.split(" %").next())
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("no percentage in the warning\n{}", run.context()));
    assert!(miss > 20.0, "{miss} %\n{}", run.context());
    let robust = rms_position_error(
        &io::read_calibration(&d.join("robust.tsv")).unwrap(),
        &truth,
    );
    println!(
        "RMS position error: clean {:.3} mm, broken {coil} left out {:.3} mm",
        clean * 1e3,
        robust * 1e3
    );
    assert!(
        robust <= 2.0 * clean,
        "left out: {:.3} mm vs clean {:.3} mm\n{}",
        robust * 1e3,
        clean * 1e3,
        run.context()
    );

    let run = calibrate(
        d,
        "broken.tsv",
        Some("channels.tsv"),
        "kept.tsv",
        &["--keep-all-excitations"],
    );
    run.assert_no_panic();
    assert!(
        run.code == Some(0) || run.code == Some(1),
        "{}",
        run.context()
    );
    assert!(!run.stderr.contains("looks broken"), "{}", run.context());
    let kept = rms_position_error(&io::read_calibration(&d.join("kept.tsv")).unwrap(), &truth);
    println!("kept: {:.3} mm", kept * 1e3);
    assert!(
        kept > 10.0 * clean,
        "kept: {:.3} mm vs clean {:.3} mm",
        kept * 1e3,
        clean * 1e3
    );
}

#[test]
fn a_broken_coil_is_detected_whichever_coil_breaks() {
    let dir = workspace();
    let d = dir.path();
    let truth = io::read_calibration(&d.join("truth.tsv")).unwrap();
    calibrate(d, "responses.tsv", Some("channels.tsv"), "clean.tsv", &[]).assert_ok();
    let clean = rms_position_error(&io::read_calibration(&d.join("clean.tsv")).unwrap(), &truth);
    let responses = Lines::read(&d.join("responses.tsv"));
    let mut missed = Vec::new();
    for coil in COILS {
        for seed in [1, 2, 3] {
            break_coil(&responses, coil, seed).write(&d.join("broken.tsv"));
            let run = calibrate(d, "broken.tsv", Some("channels.tsv"), "robust.tsv", &[]);
            run.assert_ok();
            let err = rms_position_error(
                &io::read_calibration(&d.join("robust.tsv")).unwrap(),
                &truth,
            );
            if !run
                .stderr
                .contains(&format!("excitation {coil} looks broken"))
                || err > 2.0 * clean
            {
                missed.push(format!(
                    "{coil} (seed {seed}): RMS position error {:.2} mm",
                    err * 1e3
                ));
            }
        }
    }
    assert!(
        missed.is_empty(),
        "clean {:.3} mm; not detected: {}",
        clean * 1e3,
        missed.join(", ")
    );
}

// ------------------------------------------------------------------------------- outputs on failure

#[test]
fn a_failed_calibrate_leaves_an_existing_output_untouched() {
    let dir = workspace();
    let d = dir.path();
    let known = b"# an earlier calibration, to be kept\nchannel\tx\n".to_vec();
    std::fs::write(d.join("calibration.tsv"), &known).unwrap();
    std::fs::write(d.join("positions.tsv"), &known).unwrap();
    let mut bad = Lines::read(&d.join("responses.tsv"));
    bad.set(5, "sq_mx", "NaN");
    bad.write(&d.join("nan-responses.tsv"));
    coilcal(
        d,
        [
            "fit-model",
            "mapping.tsv",
            "--lmax",
            "1",
            "--max-model-nrmse",
            "1",
            "-o",
            "poor.json",
        ],
    )
    .assert_ok();
    let before = snapshot(d);
    let base = |model: &'static str, responses: &'static str| {
        vec![
            "calibrate",
            "--model",
            model,
            "--responses",
            responses,
            "--excitations",
            "excitations.tsv",
            "--channels",
            "channels.tsv",
            "-o",
            "calibration.tsv",
            "--positions",
            "positions.tsv",
        ]
    };
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (
            base("model.json", "nan-responses.tsv"),
            "nan-responses.tsv:5:",
        ),
        (base("poor.json", "responses.tsv"), "--max-model-nrmse"),
        (
            base("no-such-model.json", "responses.tsv"),
            "no-such-model.json",
        ),
        (
            {
                let mut a = base("model.json", "responses.tsv");
                a.extend(["--no-unit-check", "--stage", "nonsense"]);
                a
            },
            "nonsense",
        ),
    ];
    for (args, word) in cases {
        let run = coilcal(d, &args);
        run.assert_code(2).assert_stderr_has(&[word]);
        assert_unchanged(d, &before, &format!("{args:?}\n{}", run.context()));
    }
}

#[test]
fn a_failed_positions_write_leaves_no_new_calibration() {
    let dir = workspace();
    let d = dir.path();
    let before = snapshot(d);
    let run = calibrate(
        d,
        "responses.tsv",
        Some("channels.tsv"),
        "calibration.tsv",
        &["--positions", "no-such-folder/positions.tsv"],
    );
    run.assert_code(2)
        .assert_stderr_has(&["no-such-folder", "does not exist"]);
    assert_unchanged(d, &before, &run.context());
}

#[test]
fn a_failed_computation_leaves_an_existing_output_untouched() {
    let coils = CoilSet::helmholtz();
    let centre = Vec3::zeros();
    let mapping = lab::triaxial_mapping(&coils, 60, &centre, 0.1, 1e-10, 40);
    let truth = lab::random_channels(4, 2, &centre, 0.05, 1e9, 41);
    let responses = lab::responses(&coils, None, &truth, 1e-3, 1e-3, 42);
    let dir = tempfile::tempdir().unwrap();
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
    std::fs::write(d.join("calibration.tsv"), b"known bytes\n").unwrap();
    let before = snapshot(d);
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
    assert_unchanged(d, &before, &run.context());
}

// ---------------------------------------------------------------------------------- -o is an input

#[test]
fn an_output_equal_to_an_input_is_refused_and_the_input_kept() {
    let dir = workspace();
    let d = dir.path();
    std::fs::copy(quickstart("responses_sd.tsv"), d.join("responses_sd.tsv")).unwrap();
    calibrate(
        d,
        "responses.tsv",
        Some("channels.tsv"),
        "calibration.tsv",
        &[],
    )
    .assert_ok();
    let abs_mapping = d.join("mapping.tsv").display().to_string();
    let mut cases: Vec<Vec<String>> = Vec::new();
    let s = |v: &[&str]| v.iter().map(|x| x.to_string()).collect::<Vec<_>>();
    for out in ["mapping.tsv", "./mapping.tsv", abs_mapping.as_str()] {
        cases.push(s(&["fit-model", "mapping.tsv", "-o", out]));
    }
    cases.push(s(&[
        "currents",
        "model.json",
        "--peak",
        "1e-9",
        "-o",
        "./model.json",
    ]));
    cases.push(s(&[
        "currents",
        "model.json",
        "--peak",
        "1e-9",
        "--mapping",
        "mapping.tsv",
        "-o",
        "mapping.tsv",
    ]));
    let cal = |extra: &[&str]| {
        let mut a = s(&[
            "calibrate",
            "--model",
            "model.json",
            "--responses",
            "responses.tsv",
            "--excitations",
            "excitations.tsv",
            "--channels",
            "channels.tsv",
        ]);
        a.extend(s(extra));
        a
    };
    for out in [
        "model.json",
        "responses.tsv",
        "excitations.tsv",
        "channels.tsv",
        "responses_sd.tsv",
    ] {
        cases.push(cal(&["-o", out]));
    }
    cases.push(cal(&["-o", "new.tsv", "--positions", "channels.tsv"]));
    cases.push(cal(&["-o", "new.tsv", "--positions", "./new.tsv"]));
    cases.push(s(&[
        "basis",
        "--points",
        "mapping.tsv",
        "--lmax",
        "2",
        "-o",
        "mapping.tsv",
    ]));
    cases.push(s(&[
        "localize",
        "--sensors",
        "calibration.tsv",
        "--phantom",
        "responses.tsv",
        "-o",
        "responses.tsv",
    ]));
    cases.push(s(&[
        "compare",
        "calibration.tsv",
        "truth.tsv",
        "-o",
        "truth.tsv",
    ]));
    let before = snapshot(d);
    for args in &cases {
        let run = coilcal(d, args);
        run.assert_code(2);
        assert!(
            run.stderr.contains("input") || run.stderr.contains("same file"),
            "{args:?}\n{}",
            run.context()
        );
        assert_unchanged(d, &before, &format!("{args:?}\n{}", run.context()));
    }
}

// ------------------------------------------------------------------- the rule, where it is not kept

#[test]
fn errors_about_names_across_files_give_the_line_column_and_what_to_do() {
    let dir = workspace();
    let d = dir.path();
    let mut e = Lines::read(&d.join("excitations.tsv"));
    let col = e.set(1, "lp_mz", "zgrad");
    e.write(&d.join("other-coils.tsv"));
    let run = coilcal(d, calibrate_args("excitations", "other-coils.tsv"));
    run.assert_code(2)
        .assert_stderr_has(&[&cell("other-coils.tsv", 1, col, "zgrad"), "hint:"]);
    let mut r = Lines::read(&d.join("responses.tsv"));
    let col = r.set(1, "vsh_l2_m1", "vsh_l3_m0");
    r.write(&d.join("unknown-exc.tsv"));
    let run = coilcal(d, calibrate_args("responses", "unknown-exc.tsv"));
    run.assert_code(2)
        .assert_stderr_has(&[&cell("unknown-exc.tsv", 1, col, "vsh_l3_m0"), "hint:"]);
    let text = std::fs::read_to_string(d.join("model.json")).unwrap();
    let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
    let row = (0..lines.len())
        .filter(|&i| lines[i].trim_start().starts_with('['))
        .nth(4)
        .unwrap();
    let cut = lines[row].rfind(", ").unwrap();
    let end = lines[row].rfind(']').unwrap();
    lines[row].replace_range(cut..end, "");
    std::fs::write(d.join("short-row.json"), lines.join("\n") + "\n").unwrap();
    let run = coilcal(
        d,
        [
            "currents",
            "short-row.json",
            "--peak",
            "1e-9",
            "-o",
            "x.tsv",
        ],
    );
    run.assert_code(2).assert_stderr_has(&["hint:"]);
}

// ------------------------------------------------------------------------ files are never damaged

/// Every `.NAME.tmp-PID-N` temporary under `dir`, at any depth.
fn temporaries_under(dir: &Path) -> Vec<PathBuf> {
    let mut found = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        let Ok(entries) = std::fs::read_dir(&d) else {
            continue;
        };
        for e in entries.flatten() {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else if e.file_name().to_string_lossy().contains(".tmp-") {
                found.push(p);
            }
        }
    }
    found
}

#[cfg(unix)]
fn is_symlink(p: &Path) -> bool {
    std::fs::symlink_metadata(p).is_ok_and(|m| m.file_type().is_symlink())
}

/// `fit-model mapping.tsv --lmax 3 -o OUT` in `dir`.
fn fit_model_to(dir: &Path, out: &str) -> Run {
    coilcal(dir, ["fit-model", "mapping.tsv", "--lmax", "3", "-o", out])
}

#[cfg(unix)]
#[test]
fn an_input_reached_through_a_link_or_another_spelling_is_not_overwritten() {
    let dir = workspace();
    let d = dir.path();
    std::os::unix::fs::symlink("responses.tsv", d.join("link.tsv")).unwrap();
    std::os::unix::fs::symlink(d.join("mapping.tsv"), d.join("abs-link.tsv")).unwrap();
    std::fs::hard_link(d.join("responses.tsv"), d.join("hard.tsv")).unwrap();
    std::fs::create_dir(d.join("sub")).unwrap();
    let cal = |responses: &str, out: &str, extra: &[&str]| {
        let mut a: Vec<String> = [
            "calibrate",
            "--model",
            "model.json",
            "--responses",
            responses,
            "--excitations",
            "excitations.tsv",
            "--channels",
            "channels.tsv",
            "-o",
            out,
        ]
        .map(String::from)
        .to_vec();
        a.extend(extra.iter().map(|s| s.to_string()));
        a
    };
    let s = |v: &[&str]| v.iter().map(|x| x.to_string()).collect::<Vec<_>>();
    let cases: Vec<Vec<String>> = vec![
        // The case of the issue: the responses through a link, -o the file itself.
        cal("link.tsv", "responses.tsv", &[]),
        cal("responses.tsv", "link.tsv", &[]),
        cal("responses.tsv", "hard.tsv", &[]),
        cal("responses.tsv", "sub/../responses.tsv", &[]),
        cal("responses.tsv", "new.tsv", &["--positions", "hard.tsv"]),
        cal(
            "responses.tsv",
            "new.tsv",
            &["--positions", "sub/../new.tsv"],
        ),
        s(&["fit-model", "abs-link.tsv", "-o", "mapping.tsv"]),
        s(&["fit-model", "mapping.tsv", "-o", "abs-link.tsv"]),
        s(&[
            "basis",
            "--points",
            "abs-link.tsv",
            "--lmax",
            "1",
            "-o",
            "./mapping.tsv",
        ]),
        s(&[
            "currents",
            "model.json",
            "--peak",
            "1e-9",
            "--mapping",
            "abs-link.tsv",
            "-o",
            "sub/../mapping.tsv",
        ]),
        s(&["compare", "truth.tsv", "link.tsv", "-o", "hard.tsv"]),
        s(&[
            "localize",
            "--sensors",
            "truth.tsv",
            "--phantom",
            "link.tsv",
            "-o",
            "hard.tsv",
        ]),
    ];
    let before = snapshot(d);
    for args in &cases {
        let run = coilcal(d, args);
        run.assert_code(2);
        assert!(
            run.stderr.contains("input") || run.stderr.contains("same file"),
            "{args:?}\n{}",
            run.context()
        );
        assert_unchanged(d, &before, &format!("{args:?}\n{}", run.context()));
        assert!(is_symlink(&d.join("link.tsv")));
    }
}

#[cfg(unix)]
#[test]
fn an_output_through_a_symlink_keeps_the_link_and_replaces_its_target() {
    let dir = workspace();
    let d = dir.path();
    fit_model_to(d, "plain.json").assert_ok();
    std::fs::create_dir(d.join("store")).unwrap();
    std::fs::write(d.join("store/model.json"), b"old model").unwrap();
    std::os::unix::fs::symlink("store/model.json", d.join("link.json")).unwrap();
    fit_model_to(d, "link.json").assert_ok();
    assert!(is_symlink(&d.join("link.json")), "the link was replaced");
    assert_eq!(
        std::fs::read(d.join("store/model.json")).unwrap(),
        std::fs::read(d.join("plain.json")).unwrap(),
        "the link's target holds the new model"
    );
    assert_eq!(
        files_in(&d.join("store")),
        BTreeSet::from(["model.json".into()])
    );
    assert!(temporaries_under(d).is_empty());
}

/// An input that is a device (`/dev/zero`, directly or behind a link with a table's name) would be
/// read without end: refused at once, naming it, nothing written; an input that is a pipe is read.
#[cfg(unix)]
#[test]
fn an_input_that_is_a_device_is_refused_and_a_pipe_is_read() {
    let dir = workspace();
    let d = dir.path();
    // The link outside the folder whose files `refused` compares (it would read the device too).
    let elsewhere = tempfile::tempdir().unwrap();
    let zero = elsewhere.path().join("zero.tsv");
    std::os::unix::fs::symlink("/dev/zero", &zero).unwrap();
    let zero = zero.to_str().unwrap();
    refused(
        d,
        &[
            "calibrate",
            "--model",
            "model.json",
            "--responses",
            zero,
            "-o",
            "cal.tsv",
        ],
        zero,
        &["a device, not a file"],
    );
    refused(
        d,
        &[
            "calibrate",
            "--model",
            "/dev/zero",
            "--responses",
            "responses.tsv",
            "-o",
            "cal.tsv",
        ],
        "/dev/zero",
        &["a device, not a file"],
    );
    let fifo = d.join("pipe.tsv");
    let made = Command::new("mkfifo")
        .arg(&fifo)
        .status()
        .expect("mkfifo runs");
    assert!(made.success());
    let writer = {
        let (fifo, text) = (
            fifo.clone(),
            std::fs::read(d.join("responses.tsv")).unwrap(),
        );
        std::thread::spawn(move || std::fs::write(fifo, text).unwrap())
    };
    calibrate(d, "pipe.tsv", Some("channels.tsv"), "cal.tsv", &[]).assert_ok();
    writer.join().unwrap();
    assert!(d.join("cal.tsv").exists());
}

#[cfg(unix)]
#[test]
fn an_output_that_is_a_fifo_is_written_through_and_stays_a_fifo() {
    use std::os::unix::fs::FileTypeExt;
    let dir = workspace();
    let d = dir.path();
    fit_model_to(d, "plain.json").assert_ok();
    let fifo = d.join("pipe.json");
    let made = Command::new("mkfifo")
        .arg(&fifo)
        .status()
        .expect("mkfifo runs");
    assert!(made.success());
    let reader = {
        let fifo = fifo.clone();
        std::thread::spawn(move || std::fs::read(fifo).unwrap())
    };
    fit_model_to(d, "pipe.json").assert_ok();
    let got = reader.join().unwrap();
    assert_eq!(got, std::fs::read(d.join("plain.json")).unwrap());
    assert!(std::fs::symlink_metadata(&fifo)
        .unwrap()
        .file_type()
        .is_fifo());
    assert!(temporaries_under(d).is_empty());
}

#[cfg(unix)]
#[test]
fn writing_to_dev_full_reports_the_error_and_replaces_nothing() {
    use std::os::unix::fs::FileTypeExt;
    let full = Path::new("/dev/full");
    if !std::fs::metadata(full).is_ok_and(|m| m.file_type().is_char_device()) {
        eprintln!("no /dev/full here; skipped");
        return;
    }
    let dir = workspace();
    let d = dir.path();
    std::fs::write(d.join("calibration.tsv"), b"an earlier calibration\n").unwrap();
    let before = snapshot(d);
    // One output to the full device: a clear error naming it.
    let run = fit_model_to(d, "/dev/full");
    run.assert_code(2)
        .assert_stderr_has(&["/dev/full", "cannot write"]);
    assert!(
        run.stderr.contains("No space left") || run.stderr.contains("space"),
        "{}",
        run.context()
    );
    // Two outputs, the second to the full device: the first (calibration.tsv) is left as it was.
    let run = calibrate(
        d,
        "responses.tsv",
        Some("channels.tsv"),
        "calibration.tsv",
        &["--positions", "/dev/full"],
    );
    run.assert_code(2).assert_stderr_has(&["/dev/full"]);
    assert_unchanged(d, &before, &run.context());
    assert!(std::fs::metadata(full)
        .unwrap()
        .file_type()
        .is_char_device());
}

#[test]
fn lockin_never_writes_its_sidecars_over_the_recordings_own_files() {
    use coilcal::types::{Drive, Recording};
    let fs = 1000.0;
    let n = 2000;
    let data = ndarray::Array2::from_shape_fn((1, n), |(_, k)| {
        let t = k as f64 / fs;
        0.2 * (2.0 * std::f64::consts::PI * 17.0 * t).sin()
    });
    let rec = Recording {
        sampling_frequency: fs,
        channels: vec!["a".into()],
        excitations: vec![Drive {
            name: "c1".into(),
            start: 0.0,
            stop: 2.0,
            frequency: 17.0,
            amplitude: 1.0,
            phase: 0.0,
        }],
        data,
    };
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // a_sd.npy's sidecar is a_sd.json, which `-o a.json` would write as its `_sd` file; likewise
    // a_quadrature.npy and `_quadrature`.
    for name in ["a_sd.npy", "a_quadrature.npy", "a_quadrature_sd.npy"] {
        io::write_recording(&d.join(name), &rec).unwrap();
    }
    let before = snapshot(d);
    for input in ["a_sd.npy", "a_quadrature.npy", "a_quadrature_sd.npy"] {
        for out in ["a.json", "./a.json"] {
            let run = coilcal(d, ["lockin", input, "-o", out]);
            run.assert_code(2).assert_stderr_has(&["input"]);
            assert_unchanged(d, &before, &format!("{input} -o {out}\n{}", run.context()));
        }
    }
    // The recording reads back, and a harmless output name works.
    coilcal(d, ["lockin", "a_sd.npy", "-o", "r.tsv"]).assert_ok();
    assert!(d.join("r_sd.tsv").exists() && d.join("r_quadrature.tsv").exists());
}

#[test]
fn simulate_failing_part_way_leaves_the_old_dataset_untouched() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    coilcal(d, ["simulate", "-o", "ds"]).assert_ok();
    // Excitations naming a coil the lab does not drive fail after the mapping is simulated.
    std::fs::write(d.join("bad.tsv"), "excitation\tno_such_coil\nx\t1\n").unwrap();
    let before = snapshot(&d.join("ds"));
    let run = coilcal(
        d,
        [
            "simulate",
            "--seed",
            "7",
            "--excitations",
            "bad.tsv",
            "-o",
            "ds",
        ],
    );
    run.assert_code(2).assert_stderr_has(&["no_such_coil"]);
    assert_unchanged(&d.join("ds"), &before, &run.context());
    // Into a new folder: no folder is left behind.
    let run = coilcal(d, ["simulate", "--excitations", "bad.tsv", "-o", "new/ds"]);
    run.assert_code(2);
    assert!(!d.join("new").exists(), "{}", run.context());
    assert!(temporaries_under(d).is_empty());
}

#[test]
fn simulate_refuses_a_dataset_folder_that_would_overwrite_its_config() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    coilcal(d, ["simulate", "-o", "ds"]).assert_ok();
    let before = snapshot(&d.join("ds"));
    let run = coilcal(
        d,
        [
            "simulate",
            "--config",
            "ds/config.toml",
            "--seed",
            "9",
            "-o",
            "./ds",
        ],
    );
    run.assert_code(2)
        .assert_stderr_has(&["config.toml", "input"]);
    assert_unchanged(&d.join("ds"), &before, &run.context());
    // A config elsewhere, or in the folder under another name, is fine.
    std::fs::copy(d.join("ds/config.toml"), d.join("ds/lab.toml")).unwrap();
    coilcal(d, ["simulate", "--config", "ds/lab.toml", "-o", "ds"]).assert_ok();
    // The output folder may not be the config file itself.
    let run = coilcal(
        d,
        ["simulate", "--config", "ds/lab.toml", "-o", "ds/lab.toml"],
    );
    run.assert_code(2);
}

/// A points table of `n` points spread over a 10 cm cube, written in `dir`.
fn many_points(dir: &Path, n: usize) {
    let mut text = String::from("x\ty\tz\n");
    let mut rng = Rng(11);
    for _ in 0..n {
        let p: Vec<String> = (0..3)
            .map(|_| format!("{}", 0.1 * rng.uniform() - 0.05))
            .collect();
        text.push_str(&p.join("\t"));
        text.push('\n');
    }
    std::fs::write(dir.join("points.tsv"), text).unwrap();
}

#[cfg(unix)]
#[test]
fn sigint_or_sigterm_while_writing_leaves_no_temporary_file() {
    use std::time::{Duration, Instant};
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // About 25 MB of output: long enough to be caught while it is being written.
    many_points(d, 2000);
    let args = [
        "basis",
        "--points",
        "points.tsv",
        "--lmax",
        "9",
        "-o",
        "basis.tsv",
    ];
    let spawn = || {
        Command::new(env!("CARGO_BIN_EXE_coilcal"))
            .current_dir(d)
            .args(args)
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .expect("the coilcal binary runs")
    };
    let kill = |pid: u32, signal: &str| {
        let ok = Command::new("kill")
            .args([signal, &pid.to_string()])
            .status()
            .expect("kill runs");
        // The process may have ended just before: then there is nothing to signal.
        let _ = ok;
    };
    let mut caught_mid_write = 0;
    let mut finished_anyway = 0;
    for (signal, code) in [("-INT", 130), ("-TERM", 143)] {
        // 1. Caught while the temporary exists: wait for it to appear, then signal.
        for _attempt in 0..5 {
            let mut child = spawn();
            let started = Instant::now();
            let mut seen = false;
            while started.elapsed() < Duration::from_secs(60) {
                if !temporaries_under(d).is_empty() {
                    seen = true;
                    kill(child.id(), signal);
                    break;
                }
                if child.try_wait().unwrap().is_some() {
                    break;
                }
                std::thread::sleep(Duration::from_millis(1));
            }
            let status = child.wait().unwrap();
            assert!(
                temporaries_under(d).is_empty(),
                "{signal}: a temporary file was left: {:?}",
                temporaries_under(d)
            );
            if seen {
                // Either the signal came while writing (exit 128 + signal, nothing written), or the
                // write had just been committed (exit 0, the whole file).
                match status.code() {
                    Some(c) if c == code => {
                        caught_mid_write += 1;
                        assert!(!d.join("basis.tsv").exists(), "{signal}: a partial output");
                    }
                    Some(0) => finished_anyway += 1,
                    other => panic!("{signal}: exit {other:?}"),
                }
                let _ = std::fs::remove_file(d.join("basis.tsv"));
                break;
            }
        }
        // 2. Signals at moments spread over a run: whatever the moment, no temporary remains.
        for k in 0..8u64 {
            let mut child = spawn();
            std::thread::sleep(Duration::from_millis(40 * k));
            kill(child.id(), signal);
            let status = child.wait().unwrap();
            // Exit 0 (done before the signal), 128 + signal (handled), or killed by the signal before
            // the handler was installed (nothing had been staged yet).
            use std::os::unix::process::ExitStatusExt;
            assert!(
                matches!(status.code(), Some(0))
                    || status.code() == Some(code)
                    || status.signal().is_some(),
                "{signal} after {} ms: {status:?}",
                40 * k
            );
            assert!(
                temporaries_under(d).is_empty(),
                "{signal} after {} ms: a temporary file was left",
                40 * k
            );
            let _ = std::fs::remove_file(d.join("basis.tsv"));
        }
    }
    assert!(
        caught_mid_write > 0,
        "no run was interrupted while writing ({finished_anyway} finished first); make the output bigger"
    );
}

#[test]
fn demo_writes_all_its_files_or_none_and_never_over_its_config() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    coilcal(d, ["demo", "-o", "out"]).assert_ok();
    let (top, dataset) = (snapshot(&d.join("out")), snapshot(&d.join("out/dataset")));
    assert!(top.iter().any(|(n, _)| n == "report.html"));
    assert!(top.iter().any(|(n, _)| n == "fig6_phantom.png"));
    // The config inside the folder the demo rewrites: refused after the run, nothing replaced.
    let run = coilcal(
        d,
        [
            "demo",
            "--config",
            "out/dataset/config.toml",
            "--seed",
            "5",
            "-o",
            "out",
        ],
    );
    run.assert_code(2)
        .assert_stderr_has(&["config.toml", "input"]);
    assert_unchanged(&d.join("out"), &top, &run.context());
    assert_unchanged(&d.join("out/dataset"), &dataset, &run.context());
    assert!(temporaries_under(d).is_empty());
    // An output that is a file is bad input, and the file is kept.
    std::fs::write(d.join("file"), b"keep").unwrap();
    coilcal(d, ["demo", "-o", "file"]).assert_code(2);
    assert_eq!(std::fs::read(d.join("file")).unwrap(), b"keep");
}

#[test]
fn fit_model_refuses_a_model_that_too_few_placements_cannot_support() {
    // 8 placements (24 readings) for 24 coefficients per coil at lmax 4: the in-sample fit is exact,
    // and says nothing; with a placement held out the rest cannot even determine the coefficients.
    let dir = workspace();
    let d = dir.path();
    let text = std::fs::read_to_string(d.join("mapping.tsv")).unwrap();
    let few: Vec<&str> = text.lines().take(25).collect();
    std::fs::write(d.join("few.tsv"), few.join("\n") + "\n").unwrap();
    let run = refused(
        d,
        &["fit-model", "few.tsv", "--lmax", "4", "-o", "few.json"],
        "few.tsv",
        &["cannot support lmax 4", "held out", "lower --lmax"],
    );
    assert!(!d.join("few.json").exists(), "{}", run.context());
    // A model whose held-out error is above the limit is refused by that error, naming the coils.
    let run = refused(
        d,
        &[
            "fit-model",
            "few.tsv",
            "--lmax",
            "3",
            "--max-model-nrmse",
            "0.001",
            "-o",
            "few.json",
        ],
        "few.tsv",
        &["held-out placements", "--max-model-nrmse", "sq_px"],
    );
    assert!(!d.join("few.json").exists(), "{}", run.context());
    // Accepting the error of a lower degree is the user's choice.
    coilcal(
        d,
        [
            "fit-model",
            "few.tsv",
            "--lmax",
            "2",
            "--max-model-nrmse",
            "0.2",
            "-o",
            "few.json",
        ],
    )
    .assert_ok();
}

#[test]
fn calibrate_reports_honest_uncertainties_on_the_quick_start() {
    // The reported sd against the quick start's truth: within a factor 2 either way, in RMS.
    let dir = workspace();
    let d = dir.path();
    coilcal(
        d,
        ["fit-model", "mapping.tsv", "--lmax", "5", "-o", "m5.json"],
    )
    .assert_ok();
    coilcal(
        d,
        [
            "calibrate",
            "--model",
            "m5.json",
            "--responses",
            "responses.tsv",
            "--excitations",
            "excitations.tsv",
            "--channels",
            "channels.tsv",
            "-o",
            "calibration.tsv",
        ],
    )
    .assert_ok();
    let cal = Lines::read(&d.join("calibration.tsv"));
    let truth = Lines::read(&d.join("truth.tsv"));
    let col = |l: &Lines, name: &str| l.0[0].iter().position(|c| c == name).unwrap();
    let (mut err2, mut sd2) = (0.0, 0.0);
    for (row, t) in cal.0[1..].iter().zip(&truth.0[1..]) {
        assert_eq!(row[col(&cal, "channel")], t[col(&truth, "channel")]);
        assert_eq!(row[col(&cal, "status")], "ok");
        for a in ["x", "y", "z"] {
            let e: f64 = row[col(&cal, a)].parse::<f64>().unwrap()
                - t[col(&truth, a)].parse::<f64>().unwrap();
            err2 += e * e / 3.0;
        }
        sd2 += row[col(&cal, "sd_pos")].parse::<f64>().unwrap().powi(2);
    }
    let ratio = (err2 / sd2).sqrt();
    assert!(
        (0.5..=2.0).contains(&ratio),
        "actual/reported position RMS {ratio}"
    );
}

// ------------------------------------------------------------------------------ issue 7: runaways

/// Options that size allocations or loops are refused before any work, naming the option and its
/// range (issue 7: `lockin --harmonics 18446744073709551615` grew memory until it aborted), and
/// out-of-range numbers never print as 300-digit decimals.
#[test]
fn unbounded_option_values_are_refused_naming_the_option_and_range() {
    let ws = workspace();
    let d = ws.path();
    let cases: &[(&[&str], &[&str])] = &[
        (
            &[
                "lockin",
                "x.npy",
                "--harmonics",
                "18446744073709551615",
                "-o",
                "r.tsv",
            ],
            &["--harmonics", "0..=1000"],
        ),
        (
            &[
                "basis", "--points", "p.tsv", "--lmax", "100000", "-o", "b.tsv",
            ],
            &["--lmax", "1..=60"],
        ),
        (
            &[
                "fit-model",
                "mapping.tsv",
                "--lmax",
                "auto",
                "--max-lmax",
                "1000000",
                "-o",
                "m.json",
            ],
            &["--max-lmax", "1..=60"],
        ),
        (
            &[
                "fit-model",
                "mapping.tsv",
                "--lmax",
                "auto",
                "--folds",
                "1",
                "-o",
                "m.json",
            ],
            &["--folds"],
        ),
        (
            &[
                "fit-model",
                "mapping.tsv",
                "--lmax",
                "18446744073709551615",
                "-o",
                "m.json",
            ],
            &["--lmax", "from 1 to 60"],
        ),
        (
            &["currents", "model.json", "--peak=-1e300", "-o", "e.tsv"],
            &["--peak", "> 0"],
        ),
        (
            &[
                "currents",
                "model.json",
                "--peak",
                "1e-9",
                "--max-current",
                "inf",
                "-o",
                "e.tsv",
            ],
            &["--max-current", "finite"],
        ),
        (
            &["lockin", "x.npy", "--min-correlation", "2", "-o", "r.tsv"],
            &["--min-correlation", "-1 to 1"],
        ),
    ];
    for (args, words) in cases {
        let run = refused(d, args, words[0], &words[1..]);
        assert!(run.stderr.len() < 600, "{}", run.context());
    }
    let run = calibrate(
        d,
        "responses.tsv",
        None,
        "cal.tsv",
        &["--max-model-nrmse=1e-300"],
    );
    run.assert_code(2).assert_stderr_has(&["1e-298 %"]);
    assert!(
        !run.stderr.contains("00000000000000000000"),
        "{}",
        run.context()
    );
}

/// A hand-edited model.json whose numbers would make `currents` and `calibrate` spin (issue 7:
/// `reference_radius` 1e100) or fail with an unrelated message is refused when read, naming the
/// field, with exit code 2.
#[test]
fn hand_edited_model_numbers_are_refused_by_currents_and_calibrate_naming_the_field() {
    let ws = workspace();
    let d = ws.path();
    let text = std::fs::read_to_string(d.join("model.json")).unwrap();
    let radius = text
        .split("\"reference_radius\": ")
        .nth(1)
        .and_then(|s| s.split([',', '}']).next())
        .unwrap()
        .to_string();
    for (value, words) in [
        (
            "1e100",
            &["fit.reference_radius", "1e100", "1e-4 to 1e3 m"][..],
        ),
        ("0", &["fit.reference_radius", "is 0 m"][..]),
        ("-0.1", &["fit.reference_radius", "-0.1"][..]),
    ] {
        let edited = text.replacen(
            &format!("\"reference_radius\": {radius}"),
            &format!("\"reference_radius\": {value}"),
            1,
        );
        std::fs::write(d.join("bad.json"), &edited).unwrap();
        refused(
            d,
            &["currents", "bad.json", "--peak", "1e-9", "-o", "e.tsv"],
            "bad.json",
            words,
        );
        let run = coilcal(
            d,
            [
                "calibrate",
                "--model",
                "bad.json",
                "--responses",
                "responses.tsv",
                "--excitations",
                "excitations.tsv",
                "-o",
                "cal.tsv",
            ],
        );
        run.assert_code(2).assert_stderr_has(words);
    }
    // An lmax beyond the basis is named as such.
    let edited = text.replacen("\"lmax\": 5", "\"lmax\": 61", 1);
    std::fs::write(d.join("bad.json"), edited).unwrap();
    refused(
        d,
        &["currents", "bad.json", "--peak", "1e-9", "-o", "e.tsv"],
        "`lmax`",
        &["from 1 to 60"],
    );
}

/// Responses without a single usable number are bad input (exit 2), said at the file, not a failed
/// computation (issue 7: exit 1 with every channel failing).
#[test]
fn all_zero_or_all_na_responses_are_bad_input() {
    let ws = workspace();
    let d = ws.path();
    let responses = Lines::read(&d.join("responses.tsv"));
    for (fill, words) in [
        ("0", &["every response is 0"][..]),
        ("n/a", &["every response is `n/a`"][..]),
    ] {
        let mut r = responses.clone();
        for row in r.0.iter_mut().skip(1) {
            for cell in row.iter_mut().skip(1) {
                *cell = fill.to_string();
            }
        }
        r.write(&d.join("flat.tsv"));
        let run = calibrate(d, "flat.tsv", None, "cal.tsv", &[]);
        run.assert_code(2)
            .assert_stderr_has(&["flat.tsv:1"])
            .assert_stderr_has(words);
        assert!(!d.join("cal.tsv").exists());
    }
}

/// A coil column of a mapping that is 0 (or one value) at every reading is refused by fit-model at its
/// header cell with what to do (issue 7: accepted, then "NaN %").
#[test]
fn a_constant_coil_column_in_a_mapping_is_refused_at_its_header_cell() {
    let ws = workspace();
    let d = ws.path();
    let mapping = Lines::read(&d.join("mapping.tsv"));
    let coil = mapping.0[0].last().unwrap().clone();
    for (fill, words) in [
        ("0", "is 0 at every reading"),
        ("2.5e-6", "same value 2.5e-6"),
    ] {
        let mut m = mapping.clone();
        let c = m.col(&coil);
        for row in m.0.iter_mut().skip(1) {
            row[c] = fill.to_string();
        }
        m.write(&d.join("flat.tsv"));
        let place = cell("flat.tsv", 1, c + 1, &coil);
        refused(
            d,
            &["fit-model", "flat.tsv", "-o", "m.json"],
            &place,
            &[words, "remove the column"],
        );
    }
}

/// A header written by `numpy.savetxt(..., header=...)` is a comment line; the error says that the
/// header is commented out and how to write it.
#[test]
fn a_commented_out_numpy_header_is_named_as_such() {
    let ws = workspace();
    let d = ws.path();
    std::fs::write(d.join("p.tsv"), "# x\ty\tz\n0.01\t0.02\t0.03\n0\t0\t0.05\n").unwrap();
    refused(
        d,
        &["basis", "--points", "p.tsv", "--lmax", "2", "-o", "b.tsv"],
        "p.tsv:1",
        &["header row is commented out", "comments=\"\""],
    );
    std::fs::write(d.join("p.tsv"), "0.01\t0.02\t0.03\n").unwrap();
    refused(
        d,
        &["basis", "--points", "p.tsv", "--lmax", "2", "-o", "b.tsv"],
        "p.tsv:1",
        &["header row is missing"],
    );
    // A point so far away that the basis fields would overflow is blamed on its cell, not written
    // as `inf`.
    std::fs::write(d.join("p.tsv"), "x\ty\tz\n1e100\t0.02\t0.03\n").unwrap();
    refused(
        d,
        &["basis", "--points", "p.tsv", "--lmax", "5", "-o", "b.tsv"],
        &cell("p.tsv", 2, 1, "x"),
        &["1e100", "metres"],
    );
}

/// `demo -o` naming an existing file is bad input (exit 2), said before any work.
#[test]
fn demo_output_that_is_a_file_is_bad_input() {
    let ws = workspace();
    let d = ws.path();
    std::fs::write(d.join("existing"), "keep").unwrap();
    let run = coilcal(d, ["demo", "-o", "existing"]);
    run.assert_code(2)
        .assert_stderr_has(&["existing", "not a folder"]);
    assert_eq!(std::fs::read_to_string(d.join("existing")).unwrap(), "keep");
}

/// The largest position error (m) of the `ok` rows of `est` against the truth.
fn worst_ok_error(est: &[CalibrationRow], truth: &[CalibrationRow]) -> f64 {
    est.iter()
        .filter(|r| r.status == "ok")
        .map(|r| {
            let t = truth.iter().find(|t| t.channel == r.channel).unwrap();
            (r.position - t.position).norm()
        })
        .fold(0.0, f64::max)
}

#[test]
fn four_broken_coils_past_the_exclusion_limit_are_reported_and_leave_no_wrong_ok_channel() {
    let dir = workspace();
    let d = dir.path();
    let truth = io::read_calibration(&d.join("truth.tsv")).unwrap();
    calibrate(d, "responses.tsv", Some("channels.tsv"), "clean.tsv", &[]).assert_ok();
    let clean = rms_position_error(&io::read_calibration(&d.join("clean.tsv")).unwrap(), &truth);
    let mut broken = Lines::read(&d.join("responses.tsv"));
    for (k, coil) in ["sq_px", "lp_my", "sq_pz", "lp_mz"].iter().enumerate() {
        broken = break_coil(&broken, coil, 40 + k as u64);
    }
    broken.write(&d.join("broken.tsv"));
    let run = calibrate(d, "broken.tsv", Some("channels.tsv"), "robust.tsv", &[]);
    run.assert_no_panic();
    run.assert_stderr_has(&["lp_my also looks broken", "--max-excluded 3", "poor-fit"]);
    // Either some channels are ok, and they are accurate, or none is and nothing is written (exit 1).
    match run.code {
        Some(0) => {
            let rows = io::read_calibration(&d.join("robust.tsv")).unwrap();
            let worst = worst_ok_error(&rows, &truth);
            assert!(
                worst <= (5.0 * clean).max(1e-3),
                "an ok channel is {:.2} mm off (clean RMS {:.3} mm)\n{}",
                worst * 1e3,
                clean * 1e3,
                run.context()
            );
        }
        Some(1) => {
            run.assert_stderr_has(&["no channel could be calibrated"]);
            assert!(!d.join("robust.tsv").exists(), "{}", run.context());
        }
        _ => panic!("{}", run.context()),
    }
    // Raising the limit removes all four and the calibration is accurate again.
    let run = calibrate(
        d,
        "broken.tsv",
        Some("channels.tsv"),
        "raised.tsv",
        &["--max-excluded", "4"],
    );
    run.assert_ok();
    assert!(!run.stderr.contains("limit"), "{}", run.context());
    let raised = rms_position_error(
        &io::read_calibration(&d.join("raised.tsv")).unwrap(),
        &truth,
    );
    assert!(
        raised <= 3.0 * clean,
        "four left out: {:.3} mm vs clean {:.3} mm\n{}",
        raised * 1e3,
        clean * 1e3,
        run.context()
    );
}

#[test]
fn a_designed_excitation_with_a_wrong_drive_amplitude_is_named_with_its_ratio_and_left_out() {
    let dir = workspace();
    let d = dir.path();
    let truth = io::read_calibration(&d.join("truth.tsv")).unwrap();
    let run = calibrate(d, "responses.tsv", Some("channels.tsv"), "clean.tsv", &[]);
    run.assert_ok();
    assert!(!run.stderr.contains("single-coil"), "{}", run.context());
    let clean = rms_position_error(&io::read_calibration(&d.join("clean.tsv")).unwrap(), &truth);
    // The drive of vsh_l2_m1 was 25 % too strong.
    let mut wrong = Lines::read(&d.join("responses.tsv"));
    let c = wrong.col("vsh_l2_m1");
    for row in wrong.0.iter_mut().skip(1) {
        row[c] = format!("{:e}", 1.25 * row[c].parse::<f64>().unwrap());
    }
    wrong.write(&d.join("wrong.tsv"));
    let run = calibrate(d, "wrong.tsv", Some("channels.tsv"), "robust.tsv", &[]);
    run.assert_ok().assert_stderr_has(&[
        "excitation vsh_l2_m1 reads 1.2",
        "excitations.tsv",
        "left out",
        "--keep-all-excitations",
    ]);
    let robust = rms_position_error(
        &io::read_calibration(&d.join("robust.tsv")).unwrap(),
        &truth,
    );
    assert!(
        robust <= 2.0 * clean,
        "left out: {:.3} mm vs clean {:.3} mm\n{}",
        robust * 1e3,
        clean * 1e3,
        run.context()
    );
}

// ------------------------------------------------------------------- issue 21: the rest, item 4

/// `refs.tsv` in `dir`: the truth rows of the quick-start sensors `s0001` to `s0004`, each cell
/// changed by `edit(row, header)`.
fn write_references(dir: &Path, name: &str, edit: impl Fn(&mut Vec<String>, &[String])) {
    let lines = Lines::read(&dir.join("truth.tsv"));
    let header = lines.0[0].clone();
    let mut out = vec![header.join("\t")];
    for row in lines.0.iter().skip(1) {
        if ["s0001", "s0002", "s0003", "s0004"].contains(&row[1].as_str()) {
            let mut row = row.clone();
            edit(&mut row, &header);
            out.push(row.join("\t"));
        }
    }
    std::fs::write(dir.join(name), out.join("\n") + "\n").unwrap();
}

fn self_calibrate_args<'a>(references: &'a str, extra: &[&'a str]) -> Vec<&'a str> {
    let mut args = vec![
        "self-calibrate",
        "--responses",
        "responses.tsv",
        "--references",
        references,
        "--channels",
        "channels.tsv",
        "--excitations",
        "excitations.tsv",
        "--model",
        "model.json",
        "-o",
        "cal.tsv",
    ];
    args.extend_from_slice(extra);
    args
}

/// Issue 21: references in millimetres were written `ok` at −30.3 m with every other channel
/// not-converged and exit 0; references that match no channel gave exit 1 without naming them;
/// swapped reference axes said "channels do not sample the fields". Each is now refused up front.
#[test]
fn self_calibrate_references_are_unit_checked_named_and_their_axes_checked() {
    let ws = workspace();
    let d = ws.path();
    write_references(d, "mm.tsv", |row, h| {
        for c in ["x", "y", "z"] {
            let i = h.iter().position(|x| x == c).unwrap();
            row[i] = (row[i].parse::<f64>().unwrap() * 1e3).to_string();
        }
    });
    refused(
        d,
        &self_calibrate_args("mm.tsv", &[]),
        "mm.tsv",
        &[
            "reference positions",
            "millimetres",
            "divide the positions by 1000",
        ],
    );
    write_references(d, "renamed.tsv", |row, _| row[0] = row[0].to_uppercase());
    refused(
        d,
        &self_calibrate_args("renamed.tsv", &[]),
        "renamed.tsv",
        &["none of its", "CH0001", "ch0001"],
    );
    // The two channels of s0001 with each other's axis.
    let lines = Lines::read(&d.join("truth.tsv"));
    let (a, b) = (lines.0[1].clone(), lines.0[2].clone());
    write_references(d, "swapped.tsv", |row, h| {
        let other = match row[0].as_str() {
            "ch0001" => &b,
            "ch0002" => &a,
            _ => return,
        };
        for c in ["nx", "ny", "nz"] {
            let i = h.iter().position(|x| x == c).unwrap();
            row[i] = other[i].clone();
        }
    });
    refused(
        d,
        &self_calibrate_args("swapped.tsv", &[]),
        "swapped.tsv",
        &["look swapped", "ch0001 reads along ch0002's nominal axis"],
    );
}

/// Issue 21: `--current-sd 1e300A` was accepted; `--tail-degrees 100` aborted with a backtrace at
/// 3.8 GB; `design --grid 0.001` (inside its range) aborted on allocation after 79 s;
/// `design-mapping --radius -1` said "spacing must be between -2.000e-2 m and the radius -1.000e0 m".
/// Each is refused before any work, saying what to give instead.
#[test]
fn runaway_sizes_are_refused_before_allocation_with_the_number() {
    let ws = workspace();
    let d = ws.path();
    write_references(d, "refs.tsv", |_, _| {});
    refused(
        d,
        &self_calibrate_args("refs.tsv", &["--current-sd", "1e300A"]),
        "--current-sd",
        &["beyond any lab's", "at most 10 A"],
    );
    refused(
        d,
        &self_calibrate_args("refs.tsv", &["--tail-degrees", "100"]),
        "tail degrees",
        &["GiB", "count at most"],
    );
    let started = std::time::Instant::now();
    refused(
        d,
        &[
            "design",
            "--model",
            "model.json",
            "--grid",
            "0.001",
            "--noise",
            "1e-13",
            "--peak",
            "1e-8",
            "-o",
            "d.tsv",
        ],
        "grid",
        &[
            "triaxial sensors",
            "more than the 50000",
            "use a spacing of at least",
        ],
    );
    assert!(started.elapsed().as_secs() < 20, "{:?}", started.elapsed());
    refused(
        d,
        &[
            "design-mapping",
            "--grid",
            "0.01",
            "--radius=-1",
            "--count",
            "10",
            "-o",
            "dm.tsv",
        ],
        "radius",
        &["must be a positive length", "got -1"],
    );
    // basis at lmax 60 on 1000 points held 3.7 million rows of text (1.95 GB).
    let points: Vec<String> = (0..1000)
        .map(|i| format!("{}\t0.01\t0.02", i as f64 * 1e-4))
        .collect();
    std::fs::write(d.join("p.tsv"), format!("x\ty\tz\n{}\n", points.join("\n"))).unwrap();
    refused(
        d,
        &["basis", "--points", "p.tsv", "--lmax", "60", "-o", "b.tsv"],
        "--lmax 60",
        &["3720000 rows", "give --lmax 30 or less"],
    );
    // A simulated recording of 10^7 s, or at 10 MHz, aborted on allocation.
    for (name, config) in [
        ("window.toml", "[phantom]\nwindow = 1e7\n"),
        ("fs.toml", "[recording]\nsampling_frequency = 1e7\n"),
    ] {
        std::fs::write(d.join(name), config).unwrap();
        let run = coilcal(d, ["simulate", "--config", name, "--motion", "-o", "sim"]);
        run.assert_code(2)
            .assert_stderr_has(&["GB, more than the 1.6 GB", "recording.sampling_frequency"]);
    }
    // track --step 1e300 reported 18446744073709551615 samples.
    refused(
        d,
        &[
            "track",
            "x.npy",
            "--model",
            "model.json",
            "--calibration",
            "truth.tsv",
            "--step",
            "1e300",
            "-o",
            "t.tsv",
        ],
        "--step",
        &["at most 86400"],
    );
    // Each seed is a folder and a column: a repeat ran every demo before failing on the table.
    let started = std::time::Instant::now();
    refused(
        d,
        &["demo", "--seeds", "1,1", "-o", "demo"],
        "--seeds",
        &["seed 1 is given twice"],
    );
    assert!(started.elapsed().as_secs() < 10, "{:?}", started.elapsed());
}

/// Issue 21: a JSON nested 100,000 deep overflowed the stack in calibrate, currents, fit-geometry
/// and design (serde_json skips a value without a depth limit, and the exact-number reader
/// recursed); a geometry.json of a 10^6-vertex polyline ran past 2 minutes. Both are refused when
/// read, with the place.
#[test]
fn deep_json_and_huge_geometries_are_refused_when_read() {
    let ws = workspace();
    let d = ws.path();
    let depth = 100_000;
    let deep = format!(
        "{{\"format\": \"coilcal-model/1\", \"x\": {}{}}}",
        "[".repeat(depth),
        "]".repeat(depth)
    );
    std::fs::write(d.join("deep.json"), deep).unwrap();
    let cases: &[&[&str]] = &[
        &["currents", "deep.json", "--peak", "1e-9", "-o", "e.tsv"],
        &[
            "calibrate",
            "--model",
            "deep.json",
            "--responses",
            "responses.tsv",
            "-o",
            "cal.tsv",
        ],
        &[
            "fit-geometry",
            "deep.json",
            "--mapping",
            "mapping.tsv",
            "-o",
            "g.json",
        ],
        &[
            "design",
            "--model",
            "deep.json",
            "--grid",
            "0.01",
            "--noise",
            "1e-13",
            "--peak",
            "1e-8",
            "-o",
            "d.tsv",
        ],
    ];
    for args in cases {
        refused(
            d,
            args,
            "deep.json",
            &["more than 64 deep", "deep.json:1:99"],
        );
    }
    let points: Vec<String> = (0..200_001)
        .map(|i| {
            let t = i as f64 * 1e-3;
            format!("[{}, {}, 0.1]", 0.1 * t.cos(), 0.1 * t.sin())
        })
        .collect();
    let geometry = format!(
        "{{\"format\": \"coilcal-geometry/1\", \"coils\": [{{\"name\": \"c1\", \"elements\": [{{\"type\": \
         \"polyline\", \"closed\": true, \"points\": [{}]}}]}}]}}",
        points.join(", ")
    );
    std::fs::write(d.join("huge.json"), geometry).unwrap();
    let started = std::time::Instant::now();
    refused(
        d,
        &[
            "fit-geometry",
            "huge.json",
            "--mapping",
            "mapping.tsv",
            "-o",
            "g.json",
        ],
        "coils[0]",
        &["200001", "more than the 100000", "`loop` elements"],
    );
    assert!(started.elapsed().as_secs() < 30, "{:?}", started.elapsed());
}

/// `channels.tsv` in `dir` with every channel for which `bad(channel)` holds marked `status bad`.
fn mark_bad(dir: &Path, name: &str, bad: impl Fn(&str) -> bool) {
    let mut lines = Lines::read(&dir.join("channels.tsv"));
    let status = lines.col("status");
    for row in lines.0.iter_mut().skip(1) {
        if bad(&row[0]) {
            row[status] = "bad".into();
        }
    }
    let text: Vec<String> = lines.0.iter().map(|r| r.join("\t")).collect();
    std::fs::write(dir.join(name), text.join("\n") + "\n").unwrap();
}

/// Issue 21: a job that calibrates nothing must not exit 0. The cheapest real inputs that reach
/// it: self-calibrate whose every free channel is marked bad (at an lmax the references alone can
/// carry, so that the run is not refused as too few data first), and calibrate whose every channel
/// is. Both exit 1, say why, and write nothing.
#[test]
fn a_job_that_calibrates_nothing_exits_1_and_writes_nothing() {
    let ws = workspace();
    let d = ws.path();
    write_references(d, "refs.tsv", |_, _| {});
    let refs = Lines::read(&d.join("refs.tsv"));
    let reference: Vec<String> = refs.0.iter().skip(1).map(|r| r[0].clone()).collect();
    mark_bad(d, "free_bad.tsv", |c| !reference.iter().any(|r| r == c));
    let mut args = self_calibrate_args("refs.tsv", &["--lmax", "1"]);
    let at = args.iter().position(|a| *a == "channels.tsv").unwrap();
    args[at] = "free_bad.tsv";
    let before = snapshot(d);
    let run = coilcal(d, &args);
    run.assert_code(1)
        .assert_stderr_has(&["no free channel could be calibrated", "nothing was written"]);
    assert_unchanged(d, &before, &run.context());

    mark_bad(d, "all_bad.tsv", |_| true);
    let run = coilcal(
        d,
        [
            "calibrate",
            "--model",
            "model.json",
            "--responses",
            "responses.tsv",
            "--excitations",
            "excitations.tsv",
            "--channels",
            "all_bad.tsv",
            "-o",
            "cal.tsv",
            "--positions",
            "positions.tsv",
        ],
    );
    run.assert_code(1)
        .assert_stderr_has(&["no channel could be calibrated", "nothing was written"]);
    assert!(!d.join("cal.tsv").exists() && !d.join("positions.tsv").exists());
}
