//! The command line inside the extension (the `coilcal_cli` library, the same code as the `coilcal`
//! binary): the package's `coilcal` command (`cli_main`) and `simulate`.

use std::ffi::OsString;
use std::path::PathBuf;

use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use coilcal_cli::PresetArg;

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

/// `coilcal simulate`: the dataset folder `output` of the lab `preset` (a `--preset` word); returns
/// `folder`, `paths` (every file written), `seed` and `report` (the lines the command line prints).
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
    let preset_arg = PresetArg::from_word(preset).ok_or_else(|| {
        let words: Vec<String> = PresetArg::words()
            .iter()
            .map(|w| format!("{w:?}"))
            .collect();
        PyValueError::new_err(format!(
            "preset must be one of {}, got {preset:?}",
            words.join(", ")
        ))
    })?;
    let done = py
        .detach(|| {
            coilcal_cli::simulate(
                preset_arg,
                config.as_deref(),
                seed,
                excitations.as_deref(),
                motion,
                &output,
            )
        })
        .map_err(cli_err)?;
    let d = PyDict::new(py);
    d.set_item("folder", &done.folder)?;
    d.set_item("paths", &done.paths)?;
    d.set_item("seed", done.seed)?;
    d.set_item("report", &done.report)?;
    Ok(d)
}

pub(crate) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(cli_main, m)?)?;
    m.add_function(wrap_pyfunction!(simulate, m)?)?;
    Ok(())
}
