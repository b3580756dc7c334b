//! The binding of the self-calibration job (`coilcal::jobs::self_calibrate`).

use std::path::Path;

use numpy::PyReadonlyArray2;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

use coilcal::jobs::self_calibrate::{self, Input, Options};
use coilcal::types::ChannelInfo;
use coilcal::{Error, Refused};

use crate::{
    calibration_dict, channel_infos, excitations_of, lib_err, responses_of, rows_of,
    ChannelInfoArgs, ExcitationArgs, PyModel,
};

/// The job's refusals in this package's words.
fn selfcal_err(e: Error) -> PyErr {
    match &e {
        Error::Refused(Refused::CurrentSdWithoutNoise) => PyValueError::new_err(
            "current_sd: the responses have no standard errors (responses_sd): the current errors are \
             counted against the noise they give; give responses_sd or leave out current_sd",
        ),
        Error::Refused(Refused::NoSingleCoil) => PyValueError::new_err(
            "no single-coil column: without a model the coils are the response columns that are not \
             excitations",
        ),
        Error::Refused(r @ Refused::SelfCalDegree { carries, .. }) => {
            PyValueError::new_err(format!(
                "lmax: {r}{}",
                match carries {
                    Some(l) => format!(" (lmax={l}, or model= a mapping model to inform the coefficients)"),
                    None => String::new(),
                }
            ))
        }
        _ => lib_err(e),
    }
}

#[pyfunction]
#[pyo3(name = "self_calibrate", signature = (channels, excitation_names, values, sd, references, excitations, info, model, lmax, joint, separate_runs, sessions, common_drift, tail_degrees, current_sd, reference_check, check_units, mapping_information))]
#[allow(clippy::too_many_arguments)]
pub(crate) fn self_calibrate_py<'py>(
    py: Python<'py>,
    channels: Vec<String>,
    excitation_names: Vec<String>,
    values: PyReadonlyArray2<'py, f64>,
    sd: Option<PyReadonlyArray2<'py, f64>>,
    references: &Bound<'py, PyAny>,
    excitations: Option<ExcitationArgs<'py>>,
    info: Option<ChannelInfoArgs<'py>>,
    model: Option<PyRef<'py, PyModel>>,
    lmax: Option<usize>,
    joint: bool,
    separate_runs: bool,
    sessions: bool,
    common_drift: bool,
    tail_degrees: usize,
    current_sd: Option<f64>,
    reference_check: Option<f64>,
    check_units: bool,
    mapping_information: bool,
) -> PyResult<Bound<'py, PyDict>> {
    let responses = responses_of(channels, excitation_names, values, sd)?;
    let references = rows_of(references)?;
    let excitations = excitations.map(excitations_of);
    let info: Option<Vec<ChannelInfo>> = info.map(channel_infos).transpose()?;
    let prior = model.as_ref().map(|m| m.model.clone());
    let input = Input {
        responses: &responses,
        references: &references,
        references_source: Path::new("references"),
        channels: info.as_deref(),
        excitations: excitations.as_ref(),
        prior: prior.as_ref(),
    };
    let options = Options {
        lmax,
        joint,
        separate_runs,
        sessions,
        common_drift,
        tail_degrees,
        current_sd,
        reference_check,
        check_units,
        mapping_information,
    };
    let out = py
        .detach(|| self_calibrate::run(&input, &options))
        .map_err(selfcal_err)?;
    let d = calibration_dict(
        py,
        &out.rows(),
        out.results.iter().map(|r| r.message.clone()).collect(),
        out.warnings.iter().map(|w| w.to_string()).collect(),
    )?;
    let file = out.model_file();
    let model = coilcal::model::Model::from_file(&file).map_err(lib_err)?;
    d.set_item("model", PyModel { model, file })?;
    let rep = &out.report;
    let report = PyDict::new(py);
    report.set_item("iterations", rep.iterations)?;
    report.set_item("converged", rep.converged)?;
    report.set_item("references", rep.references)?;
    report.set_item("fitted", rep.fitted)?;
    report.set_item("unknowns", rep.unknowns)?;
    report.set_item("residual_sd", rep.residual_sd)?;
    report.set_item("references_consistent", rep.references_consistent)?;
    report.set_item("informed", rep.informed)?;
    report.set_item("prior_scale", rep.prior_scale)?;
    report.set_item("fitted_currents", rep.fitted_currents)?;
    d.set_item("report", report)?;
    Ok(d)
}
