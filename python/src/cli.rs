//! The command line inside the extension (the `coilcal_cli` library, the same code as the `coilcal`
//! binary): the package's `coilcal` command (`cli_main`); and `simulate`, the simulator's job that
//! `coilcal simulate` calls.

use std::ffi::OsString;
use std::path::PathBuf;

use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use coilcal_sim::simulate::{self as job, Preset, Refused};

/// Runs the command line on `argv` (the program name first, as `sys.argv`) and returns its exit code
/// (0 success, 1 a computation that failed, 2 bad input or options). On SIGINT or SIGTERM the
/// command line removes its temporaries and ends the process (exit code 130, 143), as the binary does.
#[pyfunction]
fn cli_main(py: Python<'_>, argv: Vec<OsString>) -> u8 {
    py.detach(|| coilcal_cli::run(argv))
}

/// An error of the command line's code as this package raises it: bad input `ValueError`, a failed
/// computation `RuntimeError`; the message and its causes as the command line prints them, with a
/// check named by its keyword.
fn cli_err(e: anyhow::Error) -> PyErr {
    let said = |cause: &(dyn std::error::Error + 'static)| {
        let file = cause
            .downcast_ref::<coilcal::error::FileError>()
            .or_else(|| match cause.downcast_ref() {
                Some(coilcal::Error::File(f)) => Some(f),
                _ => None,
            });
        match file {
            Some(f) => f.render(|check| match check {
                coilcal::error::Check::Units => "pass check_units=False".to_string(),
                _ => format!("turn {check} off"),
            }),
            None => cause.to_string(),
        }
    };
    let message: Vec<String> = e.chain().map(said).collect();
    let message = message.join("\n  caused by: ");
    if coilcal_cli::exit_code(&e) == 2 {
        PyValueError::new_err(message)
    } else {
        PyRuntimeError::new_err(message)
    }
}

/// A refusal of the simulate job in this package's words (keywords, not flags): `ValueError`; the
/// lab's errors as the command line's code says them.
fn simulate_err(e: job::Error) -> PyErr {
    match e {
        job::Error::Lab(e) => cli_err(e.into()),
        job::Error::Refused(r) => PyValueError::new_err(match r {
            Refused::HaloTakesNoPaperOptions => {
                "preset='halo' takes no config, excitations or motion (its coils are driven one at a time)"
                    .to_string()
            }
            Refused::ConfigWithPreset { config, preset } => format!(
                "config='{}' and preset='{preset}' together: the keys a configuration file leaves out take \
                 the 'paper' preset's values; start from the config.toml of a dataset simulated with that \
                 preset instead (it lists every key)",
                config.display()
            ),
            other => other.to_string(),
        }),
    }
}

/// `coilcal simulate` (the simulator's job, the code the command line calls): the dataset folder
/// `output` of the lab `preset` (`paper`, `paper-realistic`, `halo`); returns `folder`, `paths`
/// (every file written), `seed` and `report` (the lines the command line prints).
#[pyfunction]
#[pyo3(signature = (output, preset, seed=None, config=None, excitations=None, motion=false))]
fn simulate<'py>(
    py: Python<'py>,
    output: PathBuf,
    preset: &str,
    seed: Option<u64>,
    config: Option<PathBuf>,
    excitations: Option<PathBuf>,
    motion: bool,
) -> PyResult<Bound<'py, PyDict>> {
    let options = job::Options {
        preset: crate::word::<Preset>("preset", preset)?,
        config: config.as_deref(),
        seed,
        excitations: excitations.as_deref(),
        motion,
    };
    let done = py
        .detach(|| job::run(&output, &options))
        .map_err(simulate_err)?;
    let d = PyDict::new(py);
    d.set_item("folder", &done.folder)?;
    d.set_item("paths", &done.paths)?;
    d.set_item("seed", done.seed)?;
    d.set_item("report", done.report())?;
    Ok(d)
}

pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(cli_main, m)?)?;
    m.add_function(wrap_pyfunction!(simulate, m)?)?;
    Ok(())
}
