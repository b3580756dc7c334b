//! Helpers shared by the end-to-end tests of the `coilcal` binary: running the real executable in a
//! folder (no shell involved) and checking its exit code with its output as the failure message.

use std::ffi::OsStr;
use std::path::Path;
use std::process::Command;

/// The result of one run of the binary.
pub struct Run {
    pub code: Option<i32>,
    pub stdout: String,
    pub stderr: String,
}

impl Run {
    /// The exit code, stdout and stderr, for failure messages.
    pub fn context(&self) -> String {
        format!(
            "exit code {:?}\n--- stdout\n{}\n--- stderr\n{}",
            self.code, self.stdout, self.stderr
        )
    }

    /// Checks the exit code.
    pub fn assert_code(&self, code: i32) -> &Self {
        assert_eq!(self.code, Some(code), "{}", self.context());
        self
    }

    /// Checks that the run succeeded (exit code 0).
    pub fn assert_ok(&self) -> &Self {
        self.assert_code(0)
    }

    /// Checks that the run did not panic, then the exit code.
    pub fn check(&self, code: i32) -> &Self {
        assert!(!self.stderr.contains("panicked"), "{}", self.stderr);
        self.assert_code(code)
    }

    /// stdout and stderr joined by a newline.
    pub fn text(&self) -> String {
        format!("{}\n{}", self.stdout, self.stderr)
    }
}

/// Runs `coilcal ARGS` in `dir`, no shell involved.
pub fn coilcal<I, S>(dir: &Path, args: I) -> Run
where
    I: IntoIterator<Item = S>,
    S: AsRef<OsStr>,
{
    let out = Command::new(env!("CARGO_BIN_EXE_coilcal"))
        .current_dir(dir)
        .args(args)
        .output()
        .expect("the coilcal binary runs");
    Run {
        code: out.status.code(),
        stdout: String::from_utf8_lossy(&out.stdout).into_owned(),
        stderr: String::from_utf8_lossy(&out.stderr).into_owned(),
    }
}

/// [`coilcal`], as its exit code and its stdout and stderr in one text.
pub fn coilcal_text<I, S>(dir: &Path, args: I) -> (Option<i32>, String)
where
    I: IntoIterator<Item = S>,
    S: AsRef<OsStr>,
{
    let run = coilcal(dir, args);
    (run.code, run.text())
}

/// Writes `name` in `dir`: the `paper-realistic` lab with the ±1 A coil DAC of its earlier sizes
/// (16 bits, LSB 31 µA) instead of its ±3 A one, for the tests of what the OPMs' cross-axis error
/// does to coilcal's fits: with the preset's coarser DAC the designed currents' own errors
/// dominate the designed sessions and hide it. `demo --config NAME` runs the demo on it.
pub fn cross_axis_lab(dir: &Path, name: &str) {
    let mut c = coilcal_sim::paper::PaperConfig::paper_realistic();
    c.drive.dac_range = 1.0;
    std::fs::write(dir.join(name), c.to_toml_string()).expect("the lab's config is written");
}

/// `simulate` (the `preset`, or the default lab) into `dir/ds`, its mapping's model (lmax 5) in
/// `model.json`, that model's l = 1, 2 designs at the fluxgate's drive level in `exc.tsv`, and the
/// same lab simulated with them into `dir/out`.
pub fn designed_dataset(dir: &Path, preset: Option<&str>, out: &str) {
    let with_preset = |rest: &[&str]| -> Vec<String> {
        let mut args = vec!["simulate".to_string()];
        if let Some(p) = preset {
            args.extend(["--preset".to_string(), p.to_string()]);
        }
        args.extend(rest.iter().map(|s| s.to_string()));
        args
    };
    coilcal(dir, with_preset(&["-o", "ds"])).assert_ok();
    fit_model(dir, "ds/mapping.tsv", "model.json");
    coilcal(
        dir,
        [
            "currents",
            "model.json",
            "--peak",
            "12.5e-9",
            "--mapping",
            "ds/mapping.tsv",
            "-o",
            "exc.tsv",
        ],
    )
    .assert_ok();
    coilcal(dir, with_preset(&["--excitations", "exc.tsv", "-o", out])).assert_ok();
}

/// `fit-model MAPPING --lmax 5 -o OUT` in `dir`, which must succeed.
pub fn fit_model(dir: &Path, mapping: &str, out: &str) {
    coilcal(dir, ["fit-model", mapping, "--lmax", "5", "-o", out]).assert_ok();
}
