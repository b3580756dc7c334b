//! `coilcal._coilcal`: the thin PyO3 layer under the `coilcal` Python package.
//!
//! Every function here converts NumPy arrays and Python lists to the library's types, calls the same
//! library code as the `coilcal` command line (the jobs of `coilcal::jobs`: fit-model, calibrate,
//! currents, lock-in, localize, compare, track; the readers and writers of `coilcal::io` and
//! `io::export`) with the GIL released for the long parts, and converts back. Docstrings, defaults and the `Calibration` class
//! live in the Python package (`coilcal/__init__.py`); this module is not meant to be used directly.
//!
//! Errors: a [`FileError`] or inconsistent inputs raise `ValueError` with the library's message (file,
//! line, column, hint); a job's refusal raises `ValueError` in this package's words, naming its
//! keywords ([`job_err`]); a numerical failure raises `RuntimeError`.

use std::path::{Path, PathBuf};

use numpy::ndarray::{Array1, Array2, Array3, ArrayView2};
use numpy::{IntoPyArray, PyArray1, PyArray2, PyArray3, PyReadonlyArray1, PyReadonlyArray2};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

use coilcal::calibrate::{self, Stage};
use coilcal::error::FileError;
use coilcal::io;
use coilcal::io::export::{self as export, Fiducials, LengthUnit, MatchKind, RecordingChannel};
use coilcal::jobs::{self, CoilModel, Words};
use coilcal::model;
use coilcal::types::ModelFile;
use coilcal::types::{CalibrationRow, ChannelInfo, Excitations, Responses};
use coilcal::{Error, Refused, Vec3};

mod cli;
mod design;
mod more;
mod selfcal;
mod track;

pub(crate) fn file_err(e: FileError) -> PyErr {
    PyValueError::new_err(e.render(|check| match check {
        coilcal::error::Check::Units => "pass check_units=False".to_string(),
        _ => format!("turn {check} off"),
    }))
}

/// An option word, as the library spells it; the error names the keyword.
pub(crate) fn word<T: Words>(keyword: &str, given: &str) -> PyResult<T> {
    T::from_word(given).map_err(|e| {
        let words: Vec<String> = e.words.iter().map(|w| format!("{w:?}")).collect();
        PyValueError::new_err(format!(
            "{keyword} must be one of {}, got {given:?}",
            words.join(", ")
        ))
    })
}

/// A job's error, its refusals in this package's words (keywords, not flags).
pub(crate) fn job_err(e: Error) -> PyErr {
    match &e {
        Error::Refused(Refused::TiltGainWithoutTilt) => PyValueError::new_err(
            "tilt_gain is the gain part of the designed excitations' tilt and does nothing without it: give \
             designed_tilt=\"on\" or \"auto\" with it, or leave tilt_gain out",
        ),
        Error::Refused(Refused::PoorModels { coils, max }) => PyValueError::new_err(format!(
            "the models of {} fit their mapping (cross-validated where the model says) worse than max_model_nrmse {} %: {}; \
             a poor model gives a wrong calibration that looks right. Refit with another lmax, check the mapping of \
             those coils, or raise max_model_nrmse (None skips the check)",
            coils.len(),
            coilcal::num::fmt_num(max * 100.0),
            coils.join(", ")
        )),
        Error::Refused(Refused::PoorHeldOut { coils, of, max, lmax }) => PyValueError::new_err(format!(
            "the models of {} of {of} coils predict held-out placements worse than max_model_nrmse {} % \
             (the mapping cannot support lmax {lmax}): {}; map more placements, lower lmax, or raise \
             max_model_nrmse (None skips the check)",
            coils.len(),
            max * 100.0,
            coils.join(", ")
        )),
        Error::Refused(Refused::CannotHoldOut { lmax, .. }) => PyValueError::new_err(format!(
            "the models' cross-validated nRMSE is unknown: the mapping cannot support lmax {lmax} with a tenth \
             of its placements held out; map more placements or lower lmax (max_model_nrmse=None skips the check)"
        )),
        Error::Refused(Refused::NeedsVsh) => PyValueError::new_err(
            "a geometric model has no VSH coefficients: grid, suggest and candidates need a VSH model (read_model, \
             fit_model); give channels (the sensors' geometry) with a geometric model",
        ),
        Error::Refused(Refused::UnknownCoil { coil, coils }) => PyValueError::new_err(format!(
            "the excitations name coil `{coil}`, which the model does not have; the model's coils are {}",
            coils.join(", ")
        )),
        Error::Refused(Refused::NoiseNotPositive { given }) => PyValueError::new_err(format!(
            "noise must be a positive field noise in T, got {given}"
        )),
        Error::Refused(Refused::CurrentSdWithoutPrior) => PyValueError::new_err(
            "current_sd sizes the prior of the coil scales, and scale_prior=None turns the prior off: give a \
             scale_prior (e.g. 0.01) or leave current_sd out",
        ),
        Error::Refused(Refused::CurrentSdWithHeldScales) => PyValueError::new_err(
            "current_sd without drives sizes the prior of the designed currents' scales, and \
             designed_scales=\"held\" estimates none: use \"per-excitation\" or \"per-coil\", give the \
             recordings' drives (then the single coils' drives get it), or leave current_sd out",
        ),
        Error::Refused(r) => match refused_words(r) {
            Some(text) => PyValueError::new_err(text),
            None => lib_err(e),
        },
        _ => lib_err(e),
    }
}

/// The refusals of localize, design_currents and lockin in this package's words; `None`: the
/// library's own text names no option.
fn refused_words(r: &Refused) -> Option<String> {
    Some(match r {
        Refused::MinGofRange { given } => format!("min_gof must be between 0 and 1, got {given}"),
        Refused::GainNotPositive { given } => {
            format!("gain must be a positive gain in V/T, got {given}")
        }
        Refused::RejectionFactor { given } => format!(
            "reject_outliers must be a finite number above 1 (a channel is rejected when its residual \
             exceeds reject_outliers times the RMS residual; 3 to 5 is usual), got {given}"
        ),
        Refused::SideDirection { direction: d } => format!(
            "side: the direction \"{},{},{}\" must be finite and not zero",
            d.x, d.y, d.z
        ),
        Refused::RegionBounds { count } => format!(
            "region takes six numbers xmin, ymin, zmin, xmax, ymax, zmax (m), got {count}"
        ),
        Refused::RegionNotFinite { bounds } => {
            format!("region {bounds:?}: every bound must be a finite number (m)")
        }
        Refused::RegionOrder { axis, min, max } => format!(
            "region: the {} minimum {min} m is not below its maximum {max} m (the order is xmin, ymin, \
             zmin, xmax, ymax, zmax)",
            ["x", "y", "z"][*axis]
        ),
        Refused::TooFewChannels { usable } => format!(
            "the data and the sensors share {usable} usable channels (after exclude); a dipole has 6 \
             parameters, so at least 6 channels are needed, and more than 6 for the goodness of fit to \
             mean anything"
        ),
        Refused::PeakNotPositive { given } => {
            format!("peak must be a positive field in T, got {given}")
        }
        Refused::MaxCurrentNotPositive { given } => {
            format!("max_current must be a positive current in A, got {given}")
        }
        Refused::OverCurrent {
            over,
            of,
            limit,
            peak_within_limit,
        } => format!(
            "{} of {of} designs need more than max_current={limit} A: {}; lower peak to at most {:.4e} \
             T, or raise max_current if the drivers allow it",
            over.len(),
            over.iter()
                .map(|(n, i)| format!("{n} ({i:.4} A)"))
                .collect::<Vec<_>>()
                .join(", "),
            peak_within_limit
        ),
        Refused::MinCorrelationRange { given } => format!(
            "min_correlation must be between -1 and 1, got {}",
            coilcal::num::fmt_num(*given)
        ),
        _ => return None,
    })
}

pub(crate) fn lib_err(e: Error) -> PyErr {
    match e {
        Error::Numerical(_) => PyRuntimeError::new_err(e.to_string()),
        Error::File(f) => file_err(f),
        _ => PyValueError::new_err(e.to_string()),
    }
}

pub(crate) fn vec3s(a: &ArrayView2<f64>, what: &str) -> PyResult<Vec<Vec3>> {
    if a.ncols() != 3 {
        return Err(PyValueError::new_err(format!(
            "{what} must have shape (n, 3), got {:?}",
            a.shape()
        )));
    }
    Ok(a.rows()
        .into_iter()
        .map(|r| Vec3::new(r[0], r[1], r[2]))
        .collect())
}

/// Unit axes as the readers make them ([`io::renormalised`]); a length off by more than 10 % is refused.
pub(crate) fn unit_axes(v: Vec<Vec3>, what: &str) -> PyResult<Vec<Vec3>> {
    v.into_iter()
        .enumerate()
        .map(|(i, a)| {
            let len = a.norm();
            if !(len.is_finite() && (len - 1.0).abs() <= 0.1) {
                return Err(PyValueError::new_err(format!(
                    "{what}[{i}] has length {len:.4}; expected a unit vector (lengths within 10 % of 1 are renormalised)"
                )));
            }
            Ok(io::renormalised(a))
        })
        .collect()
}

pub(crate) fn array_n3<'py>(py: Python<'py>, v: &[Vec3]) -> Bound<'py, PyArray2<f64>> {
    Array2::from_shape_fn((v.len(), 3), |(i, k)| v[i][k]).into_pyarray(py)
}

pub(crate) fn array1<'py>(py: Python<'py>, v: Vec<f64>) -> Bound<'py, PyArray1<f64>> {
    Array1::from(v).into_pyarray(py)
}

fn nan_to_none(x: f64) -> Option<f64> {
    (!x.is_nan()).then_some(x)
}

/// The rows of a 2-D array as nested vectors.
fn matrix(a: &ArrayView2<f64>) -> Vec<Vec<f64>> {
    a.rows().into_iter().map(|r| r.to_vec()).collect()
}

fn option_matrix(a: &ArrayView2<f64>) -> Vec<Vec<Option<f64>>> {
    a.rows()
        .into_iter()
        .map(|r| r.iter().map(|&x| nan_to_none(x)).collect())
        .collect()
}

fn none_to_nan<'py>(
    py: Python<'py>,
    v: &[Vec<Option<f64>>],
    cols: usize,
) -> Bound<'py, PyArray2<f64>> {
    Array2::from_shape_fn((v.len(), cols), |(i, j)| v[i][j].unwrap_or(f64::NAN)).into_pyarray(py)
}

/// Coil field models: the library's `Model` and the `model.json` record it came from or makes.
#[pyclass(module = "coilcal._coilcal", name = "Model", frozen)]
pub struct PyModel {
    pub(crate) model: model::Model,
    pub(crate) file: ModelFile,
}

impl PyModel {
    fn from_file(file: ModelFile, path: &Path) -> PyResult<Self> {
        let model = model::Model::from_file(&file)
            .map_err(|e| PyValueError::new_err(format!("in {}: {e}", path.display())))?;
        Ok(PyModel { model, file })
    }
}

#[pymethods]
impl PyModel {
    #[getter]
    fn coils(&self) -> Vec<String> {
        self.model.coils.clone()
    }
    #[getter]
    fn lmax(&self) -> usize {
        self.model.lmax()
    }
    #[getter]
    fn origin<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        array1(py, self.model.origin.iter().copied().collect())
    }
    #[getter]
    fn reference_radius(&self) -> f64 {
        self.model.reference_radius
    }
    #[getter]
    fn nrmse<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        array1(py, self.file.fit.nrmse.clone())
    }
    #[getter]
    fn cv_nrmse<'py>(&self, py: Python<'py>) -> Option<Bound<'py, PyArray1<f64>>> {
        self.file
            .fit
            .error
            .as_ref()
            .map(|e| array1(py, e.cv_nrmse.clone()))
    }
    #[getter]
    fn coefficients<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        let c = &self.model.coefficients;
        Array2::from_shape_fn((c.nrows(), c.ncols()), |(i, j)| c[(i, j)]).into_pyarray(py)
    }
    /// field[i, c, :] = field of coil c per ampere at points[i] (T/A).
    fn field<'py>(
        &self,
        py: Python<'py>,
        points: PyReadonlyArray2<'py, f64>,
    ) -> PyResult<Bound<'py, PyArray3<f64>>> {
        let pts = vec3s(&points.as_array(), "points")?;
        let m = &self.model;
        let nc = m.coils.len();
        let out = py.detach(|| {
            let mut out = Array3::zeros((pts.len(), nc, 3));
            for (i, p) in pts.iter().enumerate() {
                for c in 0..nc {
                    let beta: Vec<f64> = m.coefficients.column(c).iter().copied().collect();
                    let b = m.field(&beta, p);
                    for k in 0..3 {
                        out[(i, c, k)] = b[k];
                    }
                }
            }
            out
        });
        Ok(out.into_pyarray(py))
    }
    /// basis[i, k, :] = VSH basis field k at points[i] − origin (T per unit coefficient).
    fn basis<'py>(
        &self,
        py: Python<'py>,
        points: PyReadonlyArray2<'py, f64>,
    ) -> PyResult<Bound<'py, PyArray3<f64>>> {
        let pts = vec3s(&points.as_array(), "points")?;
        let b = self.model.basis();
        let n = b.len();
        let mut out = Array3::zeros((pts.len(), n, 3));
        let mut w = vec![Vec3::zeros(); n];
        for (i, p) in pts.iter().enumerate() {
            b.fields(&(p - self.model.origin), &mut w);
            for (k, v) in w.iter().enumerate() {
                for d in 0..3 {
                    out[(i, k, d)] = v[d];
                }
            }
        }
        Ok(out.into_pyarray(py))
    }
    /// Writes model.json atomically.
    fn save(&self, path: PathBuf) -> PyResult<()> {
        io::write_model(&path, &self.file).map_err(file_err)
    }
    /// The model.json text.
    fn to_json(&self) -> String {
        io::model_text(&self.file)
    }
}

/// A mapping from its arrays (one row per reading; values one column per coil), its shapes checked
/// and its directions made unit.
pub(crate) fn mapping_from(
    positions: &ArrayView2<f64>,
    directions: &ArrayView2<f64>,
    values: &ArrayView2<f64>,
    coils: Vec<String>,
    placements: Option<Vec<String>>,
) -> PyResult<coilcal::types::Mapping> {
    let positions = vec3s(positions, "positions")?;
    let axes = unit_axes(vec3s(directions, "directions")?, "directions")?;
    let v = values;
    if v.nrows() != positions.len() || axes.len() != positions.len() || v.ncols() != coils.len() {
        return Err(PyValueError::new_err(format!(
            "positions ({}), directions ({}) and values ({} x {}) must have one row per reading, and values one column per coil ({} coils)",
            positions.len(),
            axes.len(),
            v.nrows(),
            v.ncols(),
            coils.len()
        )));
    }
    if let Some(p) = &placements {
        if p.len() != positions.len() {
            return Err(PyValueError::new_err(format!(
                "placements has {} entries, the readings {}",
                p.len(),
                positions.len()
            )));
        }
    }
    Ok(coilcal::types::Mapping {
        positions,
        axes,
        placements,
        coils,
        values: matrix(v),
    })
}

#[pyfunction]
#[pyo3(signature = (positions, directions, values, coils, lmax, origin=None, placements=None, max_model_nrmse=None, check_units=true, refine=None))]
#[allow(clippy::too_many_arguments)]
fn fit_model<'py>(
    py: Python<'py>,
    positions: PyReadonlyArray2<'_, f64>,
    directions: PyReadonlyArray2<'_, f64>,
    values: PyReadonlyArray2<'_, f64>,
    coils: Vec<String>,
    lmax: usize,
    origin: Option<[f64; 3]>,
    placements: Option<Vec<String>>,
    max_model_nrmse: Option<f64>,
    check_units: bool,
    refine: Option<RefineArgs>,
) -> PyResult<(PyModel, Option<Bound<'py, PyDict>>)> {
    let mapping = mapping_from(
        &positions.as_array(),
        &directions.as_array(),
        &values.as_array(),
        coils,
        placements,
    )?;
    let input = jobs::fit_model::Input {
        mapping: &mapping,
        source: Path::new("the mapping"),
    };
    let options = jobs::fit_model::Options {
        lmax: jobs::fit_model::Lmax::Fixed(lmax),
        origin: origin.map(|o| Vec3::new(o[0], o[1], o[2])),
        check_units,
        refine: refine.map(|(prior_position, prior_angle, reference, sensor)| {
            jobs::fit_model::RefineOptions {
                prior_position,
                prior_angle,
                reference,
                sensor: sensor.map(|(position, angle, gain)| model::refine::SensorPrior {
                    position,
                    angle,
                    gain,
                }),
            }
        }),
        ..Default::default()
    };
    let fitted = py
        .detach(|| jobs::fit_model::fit(&input, &options))
        .map_err(lib_err)?;
    if let Some(max) = max_model_nrmse {
        jobs::fit_model::judge(&fitted, max).map_err(job_err)?;
    }
    let refinement = fitted
        .refinement
        .as_ref()
        .map(|r| refinement_dict(py, r))
        .transpose()?;
    Ok((
        PyModel {
            model: fitted.model,
            file: fitted.file,
        },
        refinement,
    ))
}

/// The placement refinement's options: prior sd of a placement's translation (m) and rotation
/// (rad) per axis, the reference placement, and the reference magnetometer's element prior
/// (position m, angle rad, relative gain).
type RefineArgs = (f64, f64, Option<String>, Option<(f64, f64, f64)>);

/// A table (header, rows of text as its file holds them) as a dict of columns: the `text` columns
/// as lists of str, the `counts` as lists of int, the others as float arrays (`n/a`: NaN).
pub(crate) fn table_dict<'py>(
    py: Python<'py>,
    header: &[String],
    rows: &[Vec<String>],
    text: &[&str],
    counts: &[&str],
) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    for (k, name) in header.iter().enumerate() {
        let col: Vec<&str> = rows.iter().map(|r| r[k].as_str()).collect();
        if text.contains(&name.as_str()) {
            d.set_item(name, col)?;
        } else if counts.contains(&name.as_str()) {
            let n: Vec<usize> = col.iter().map(|v| v.parse().unwrap_or(0)).collect();
            d.set_item(name, n)?;
        } else {
            let v: Vec<f64> = col.iter().map(|v| v.parse().unwrap_or(f64::NAN)).collect();
            d.set_item(name, array1(py, v))?;
        }
    }
    Ok(d)
}

/// What `fit-model --refine-placements` reports and writes: placements.tsv's and sensor.tsv's
/// columns, the fit before and after, the frame's scale sd and the warnings.
fn refinement_dict<'py>(
    py: Python<'py>,
    r: &model::refine::RefineReport,
) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    let (header, rows) = model::refine::correction_table(&r.corrections);
    d.set_item(
        "placements",
        table_dict(py, &header, &rows, &["placement"], &["readings"])?,
    )?;
    let sensor = match &r.sensor {
        Some(s) => {
            let (header, rows) = model::refine::sensor_table(s);
            Some(table_dict(py, &header, &rows, &[], &["element"])?)
        }
        None => None,
    };
    d.set_item("sensor", sensor)?;
    d.set_item("nrmse_before", array1(py, r.nrmse_before.clone()))?;
    d.set_item("nrmse_after", array1(py, r.nrmse_after.clone()))?;
    d.set_item("cv_nrmse_before", r.cv_nrmse_before)?;
    d.set_item("cv_nrmse_after", r.cv_nrmse_after)?;
    d.set_item("iterations", r.iterations)?;
    d.set_item("converged", r.converged)?;
    d.set_item("prior_dominated", r.prior_dominated)?;
    d.set_item("rms_translation", r.rms_translation)?;
    d.set_item("rms_rotation", r.rms_rotation)?;
    d.set_item("scale_sd", r.scale_sd)?;
    d.set_item("frame_sd", (r.frame_sd[0], r.frame_sd[1]))?;
    d.set_item(
        "frame_centre",
        array1(py, r.frame_centre.iter().copied().collect()),
    )?;
    d.set_item("reference", r.reference.clone())?;
    d.set_item("warnings", r.warnings.clone())?;
    Ok(d)
}

#[pyfunction]
fn read_model(path: PathBuf) -> PyResult<PyModel> {
    let file = io::read_model(&path).map_err(file_err)?;
    PyModel::from_file(file, &path)
}

#[pyfunction]
fn model_from_json(text: &str) -> PyResult<PyModel> {
    let path = Path::new("<model JSON>");
    let file = io::parse_model(path, text).map_err(file_err)?;
    PyModel::from_file(file, path)
}

#[pyfunction]
fn read_mapping<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyDict>> {
    let m = io::read_mapping(&path).map_err(file_err)?;
    let d = PyDict::new(py);
    d.set_item("positions", array_n3(py, &m.positions))?;
    d.set_item("directions", array_n3(py, &m.axes))?;
    d.set_item("placements", m.placements)?;
    let nc = m.coils.len();
    d.set_item(
        "values",
        Array2::from_shape_fn((m.values.len(), nc), |(i, j)| m.values[i][j]).into_pyarray(py),
    )?;
    d.set_item("coils", m.coils)?;
    Ok(d)
}

#[pyfunction]
fn read_responses<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyDict>> {
    let r = io::read_responses(&path).map_err(file_err)?;
    let d = PyDict::new(py);
    let n = r.excitations.len();
    d.set_item("values", none_to_nan(py, &r.values, n))?;
    d.set_item("sd", r.sd.as_ref().map(|s| none_to_nan(py, s, n)))?;
    d.set_item("channels", r.channels)?;
    d.set_item("excitations", r.excitations)?;
    Ok(d)
}

#[pyfunction]
#[pyo3(signature = (path, channels, excitations, values, sd=None))]
fn write_responses(
    path: PathBuf,
    channels: Vec<String>,
    excitations: Vec<String>,
    values: PyReadonlyArray2<'_, f64>,
    sd: Option<PyReadonlyArray2<'_, f64>>,
) -> PyResult<()> {
    let r = Responses {
        channels,
        excitations,
        values: option_matrix(&values.as_array()),
        sd: sd.map(|s| option_matrix(&s.as_array())),
    };
    io::write_responses(&path, &r).map_err(file_err)
}

#[pyfunction]
fn read_excitations<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyDict>> {
    let e = io::read_excitations(&path).map_err(file_err)?;
    let d = PyDict::new(py);
    let nc = e.coils.len();
    d.set_item(
        "currents",
        Array2::from_shape_fn((e.names.len(), nc), |(i, j)| e.currents[i][j]).into_pyarray(py),
    )?;
    d.set_item("names", e.names)?;
    d.set_item("coils", e.coils)?;
    Ok(d)
}

#[pyfunction]
fn write_excitations(
    path: PathBuf,
    names: Vec<String>,
    coils: Vec<String>,
    currents: PyReadonlyArray2<'_, f64>,
) -> PyResult<()> {
    let e = Excitations {
        names,
        coils,
        currents: matrix(&currents.as_array()),
    };
    io::write_excitations(&path, &e).map_err(file_err)
}

fn nan3(v: Option<Vec3>) -> Vec3 {
    v.unwrap_or_else(|| Vec3::repeat(f64::NAN))
}

#[pyfunction]
fn read_channels<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyDict>> {
    let c = io::read_channels(&path).map_err(file_err)?;
    let d = PyDict::new(py);
    let pos: Vec<Vec3> = c.iter().map(|c| nan3(c.nominal_position)).collect();
    let axes: Vec<Vec3> = c.iter().map(|c| nan3(c.nominal_axis)).collect();
    d.set_item("positions", array_n3(py, &pos))?;
    d.set_item("orientations", array_n3(py, &axes))?;
    d.set_item("bad", c.iter().map(|c| c.bad).collect::<Vec<_>>())?;
    d.set_item(
        "sessions",
        c.iter().map(|c| c.session.clone()).collect::<Vec<_>>(),
    )?;
    d.set_item(
        "sensors",
        c.iter().map(|c| c.sensor.clone()).collect::<Vec<_>>(),
    )?;
    d.set_item(
        "channels",
        c.into_iter().map(|c| c.channel).collect::<Vec<_>>(),
    )?;
    Ok(d)
}

pub(crate) fn rows_dict<'py>(
    py: Python<'py>,
    rows: &[CalibrationRow],
) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    let col = |f: &dyn Fn(&CalibrationRow) -> f64| array1(py, rows.iter().map(f).collect());
    d.set_item(
        "channels",
        rows.iter().map(|r| r.channel.clone()).collect::<Vec<_>>(),
    )?;
    d.set_item(
        "sensors",
        rows.iter().map(|r| r.sensor.clone()).collect::<Vec<_>>(),
    )?;
    d.set_item(
        "positions",
        array_n3(py, &rows.iter().map(|r| r.position).collect::<Vec<_>>()),
    )?;
    d.set_item(
        "orientations",
        array_n3(py, &rows.iter().map(|r| r.axis).collect::<Vec<_>>()),
    )?;
    d.set_item("gains", col(&|r| r.gain))?;
    d.set_item("sd_pos", col(&|r| r.sd_pos))?;
    d.set_item("sd_angle", col(&|r| r.sd_angle))?;
    d.set_item("sd_gain", col(&|r| r.sd_gain))?;
    d.set_item("rel_residual", col(&|r| r.rel_residual))?;
    d.set_item(
        "status",
        rows.iter().map(|r| r.status.clone()).collect::<Vec<_>>(),
    )?;
    Ok(d)
}

/// [`rows_dict`] with a `Calibration`'s `messages` (one per row, None for `ok`) and the job's
/// `warnings`: what `calibrate` and `self_calibrate` give back.
pub(crate) fn calibration_dict<'py>(
    py: Python<'py>,
    rows: &[CalibrationRow],
    messages: Vec<Option<String>>,
    warnings: Vec<String>,
) -> PyResult<Bound<'py, PyDict>> {
    let d = rows_dict(py, rows)?;
    d.set_item("messages", messages)?;
    d.set_item("warnings", warnings)?;
    Ok(d)
}

/// The calibration rows of a Python `Calibration` (any object with its attributes).
pub(crate) fn rows_of(cal: &Bound<'_, PyAny>) -> PyResult<Vec<CalibrationRow>> {
    let strings = |name: &str| -> PyResult<Vec<String>> { cal.getattr(name)?.extract() };
    let floats = |name: &str| -> PyResult<Vec<f64>> {
        let a: PyReadonlyArray1<f64> = cal.getattr(name)?.extract()?;
        Ok(a.as_array().to_vec())
    };
    let points = |name: &str| -> PyResult<Vec<Vec3>> {
        let a: PyReadonlyArray2<f64> = cal.getattr(name)?.extract()?;
        vec3s(&a.as_array(), name)
    };
    let channels = strings("channels")?;
    let sensors = strings("sensors")?;
    let status = strings("status")?;
    let (pos, axes) = (points("positions")?, points("orientations")?);
    let (gain, sd_pos, sd_angle, sd_gain, rel) = (
        floats("gains")?,
        floats("sd_pos")?,
        floats("sd_angle")?,
        floats("sd_gain")?,
        floats("rel_residual")?,
    );
    let n = channels.len();
    for (name, len) in [
        ("sensors", sensors.len()),
        ("status", status.len()),
        ("positions", pos.len()),
        ("orientations", axes.len()),
        ("gains", gain.len()),
        ("sd_pos", sd_pos.len()),
        ("sd_angle", sd_angle.len()),
        ("sd_gain", sd_gain.len()),
        ("rel_residual", rel.len()),
    ] {
        if len != n {
            return Err(PyValueError::new_err(format!(
                "the calibration has {n} channels but {len} {name}"
            )));
        }
    }
    Ok((0..n)
        .map(|i| CalibrationRow {
            channel: channels[i].clone(),
            sensor: sensors[i].clone(),
            position: pos[i],
            axis: axes[i],
            gain: gain[i],
            sd_pos: sd_pos[i],
            sd_angle: sd_angle[i],
            sd_gain: sd_gain[i],
            rel_residual: rel[i],
            status: status[i].clone(),
        })
        .collect())
}

#[pyfunction]
fn read_calibration<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyDict>> {
    let rows = io::read_calibration(&path).map_err(file_err)?;
    rows_dict(py, &rows)
}

#[pyfunction]
fn write_calibration(path: PathBuf, calibration: &Bound<'_, PyAny>) -> PyResult<()> {
    let rows = rows_of(calibration)?;
    io::write_calibration(&path, &rows).map_err(file_err)
}

#[pyfunction]
#[pyo3(signature = (path, calibration, units="m"))]
fn write_positions(path: PathBuf, calibration: &Bound<'_, PyAny>, units: &str) -> PyResult<usize> {
    let rows = rows_of(calibration)?;
    let unit = length_unit(units)?;
    io::Outputs::atomically(|tx| tx.stage_positions(&path, &rows, None, unit)).map_err(file_err)
}

fn length_unit(units: &str) -> PyResult<LengthUnit> {
    match units {
        "m" => Ok(LengthUnit::Metre),
        "mm" => Ok(LengthUnit::Millimetre),
        u => Err(PyValueError::new_err(format!(
            "units must be \"m\" or \"mm\", got {u:?}"
        ))),
    }
}

#[pyfunction]
#[pyo3(signature = (path, positions, directions, values, coils, placements=None))]
fn write_mapping(
    path: PathBuf,
    positions: PyReadonlyArray2<'_, f64>,
    directions: PyReadonlyArray2<'_, f64>,
    values: PyReadonlyArray2<'_, f64>,
    coils: Vec<String>,
    placements: Option<Vec<String>>,
) -> PyResult<()> {
    let positions = vec3s(&positions.as_array(), "positions")?;
    let axes = vec3s(&directions.as_array(), "directions")?;
    let v = values.as_array();
    if axes.len() != positions.len() || v.nrows() != positions.len() || v.ncols() != coils.len() {
        return Err(PyValueError::new_err(
            "positions, directions and values need one row per reading, values one column per coil",
        ));
    }
    let m = coilcal::types::Mapping {
        positions,
        axes,
        placements,
        coils,
        values: matrix(&v),
    };
    io::write_mapping(&path, &m).map_err(file_err)
}

#[pyfunction]
#[pyo3(signature = (path, info, sessions=None))]
fn write_channels(
    path: PathBuf,
    info: ChannelInfoArgs<'_>,
    sessions: Option<Vec<Option<String>>>,
) -> PyResult<()> {
    let mut rows = channel_infos(info)?;
    if let Some(sessions) = sessions {
        if sessions.len() != rows.len() {
            return Err(PyValueError::new_err(format!(
                "channels: one session (or None) per channel ({}), got {}",
                rows.len(),
                sessions.len()
            )));
        }
        for (row, session) in rows.iter_mut().zip(sessions) {
            row.session = session;
        }
    }
    io::write_channels(&path, &rows).map_err(file_err)
}

#[pyfunction]
fn read_points<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let p = io::read_points(&path).map_err(file_err)?;
    Ok(array_n3(py, &p))
}

/// The channels.tsv rows of [`ChannelInfoArgs`] (NaN geometry: not given).
pub(crate) fn channel_infos(info: ChannelInfoArgs<'_>) -> PyResult<Vec<ChannelInfo>> {
    let (names, sensors, pos, axes, bad) = info;
    let pos = vec3s(&pos.as_array(), "nominal positions")?;
    let axes: Vec<Vec3> = vec3s(&axes.as_array(), "nominal orientations")?
        .into_iter()
        .map(|a| {
            if a.iter().all(|x| x.is_finite()) {
                io::renormalised(a)
            } else {
                a
            }
        })
        .collect();
    let n = names.len();
    if sensors.len() != n || pos.len() != n || axes.len() != n || bad.len() != n {
        return Err(PyValueError::new_err(format!(
            "channels: one sensor, nominal position, orientation and bad flag per channel ({n})"
        )));
    }
    let finite = |v: &Vec3| v.iter().all(|x| x.is_finite());
    Ok((0..n)
        .map(|i| ChannelInfo {
            channel: names[i].clone(),
            sensor: sensors[i].clone(),
            nominal_position: Some(pos[i]).filter(finite),
            nominal_axis: Some(axes[i]).filter(finite),
            bad: bad[i],
            session: None,
        })
        .collect())
}

/// (channel, sensor, nominal positions, nominal axes, bad) per channel: a channels.tsv as arrays.
pub(crate) type ChannelInfoArgs<'py> = (
    Vec<String>,
    Vec<Option<String>>,
    PyReadonlyArray2<'py, f64>,
    PyReadonlyArray2<'py, f64>,
    Vec<bool>,
);

/// The responses table of the arrays a front-end passes: `values` channels × excitations (NaN
/// where missing), `sd` their standard errors (NaN where unknown).
pub(crate) fn responses_of(
    channels: Vec<String>,
    excitation_names: Vec<String>,
    values: PyReadonlyArray2<'_, f64>,
    sd: Option<PyReadonlyArray2<'_, f64>>,
) -> PyResult<Responses> {
    let v = values.as_array();
    if v.nrows() != channels.len() || v.ncols() != excitation_names.len() {
        return Err(PyValueError::new_err(format!(
            "responses must have one row per channel ({}) and one column per excitation ({}), got {:?}",
            channels.len(),
            excitation_names.len(),
            v.shape()
        )));
    }
    let sd = match sd {
        Some(s) => {
            let s = s.as_array();
            if s.shape() != v.shape() {
                return Err(PyValueError::new_err(format!(
                    "responses_sd must have the shape of responses {:?}, got {:?}",
                    v.shape(),
                    s.shape()
                )));
            }
            if s.iter().any(|x| !(x.is_nan() || *x > 0.0 && x.is_finite())) {
                return Err(PyValueError::new_err(
                    "responses_sd must be positive and finite, or NaN where unknown",
                ));
            }
            Some(option_matrix(&s))
        }
        None => None,
    };
    if v.iter().any(|x| x.is_infinite()) {
        return Err(PyValueError::new_err(
            "responses must be finite (NaN marks a missing response)",
        ));
    }
    Ok(Responses {
        channels,
        excitations: excitation_names,
        values: option_matrix(&v),
        sd,
    })
}

/// (names, coils, currents) as excitations.tsv holds them.
pub(crate) type ExcitationArgs<'py> = (Vec<String>, Vec<String>, PyReadonlyArray2<'py, f64>);

/// The excitations table of its arrays.
pub(crate) fn excitations_of((names, coils, currents): ExcitationArgs<'_>) -> Excitations {
    Excitations {
        names,
        coils,
        currents: matrix(&currents.as_array()),
    }
}

/// Calibrates; the same steps as `coilcal calibrate` after it has read its files.
#[pyfunction]
#[pyo3(name = "calibrate", signature = (model, channels, excitation_names, values, sd=None, excitations=None, info=None,
    joint=true, first_order_only=false, keep_all_excitations=false, max_excluded=3, max_model_nrmse=Some(0.05),
    final_fit="auto", designed_tilt="off", tilt_gain=false, coil_scales=None, sessions=None))]
#[allow(clippy::too_many_arguments)]
fn calibrate_py<'py>(
    py: Python<'py>,
    model: &PyModel,
    channels: Vec<String>,
    excitation_names: Vec<String>,
    values: PyReadonlyArray2<'py, f64>,
    sd: Option<PyReadonlyArray2<'py, f64>>,
    excitations: Option<ExcitationArgs<'py>>,
    info: Option<ChannelInfoArgs<'py>>,
    joint: bool,
    first_order_only: bool,
    keep_all_excitations: bool,
    max_excluded: usize,
    max_model_nrmse: Option<f64>,
    final_fit: &str,
    designed_tilt: &str,
    tilt_gain: bool,
    coil_scales: Option<ScaleArgs>,
    sessions: Option<Vec<Option<String>>>,
) -> PyResult<Bound<'py, PyDict>> {
    let final_fit = word::<calibrate::FinalFit>("final_fit", final_fit)?;
    let coil_scales = coil_scales
        .map(|(prior, designed, current_sd, drives)| -> PyResult<_> {
            Ok(jobs::calibrate::ScaleOptions {
                prior,
                designed: word("designed_scales", &designed)?,
                current_sd,
                drives: drives
                    .iter()
                    .map(|p| jobs::calibrate::RecordedDrives::read(p))
                    .collect::<coilcal::Result<_>>()
                    .map_err(lib_err)?,
            })
        })
        .transpose()?;
    let designed_tilt = word::<calibrate::DesignedTilt>("designed_tilt", designed_tilt)?;
    let responses = responses_of(channels, excitation_names, values, sd)?;
    let excitations = excitations.map(excitations_of);
    let mut info: Option<Vec<ChannelInfo>> = info.map(channel_infos).transpose()?;
    if let (Some(info), Some(sessions)) = (&mut info, sessions) {
        if sessions.len() != info.len() {
            return Err(PyValueError::new_err(format!(
                "channels: one session per channel ({}), got {}",
                info.len(),
                sessions.len()
            )));
        }
        for (c, s) in info.iter_mut().zip(sessions) {
            c.session = s;
        }
    }
    let coil_model = CoilModel::from_vsh(model.model.clone(), model.file.clone());
    let input = jobs::calibrate::Input {
        model: &coil_model,
        responses: &responses,
        excitations: excitations.as_ref(),
        channels: info.as_deref(),
    };
    let options = jobs::calibrate::Options {
        stage: if first_order_only {
            Stage::FirstOrder
        } else {
            Stage::Full
        },
        joint,
        final_fit,
        designed_tilt,
        tilt_gain,
        keep_all_excitations,
        max_excluded,
        max_model_nrmse,
        coil_scales,
    };
    let cal = py
        .detach(|| jobs::calibrate::run(&input, &options))
        .map_err(job_err)?;
    let rows: Vec<CalibrationRow> = cal.results.iter().map(CalibrationRow::from).collect();
    let warnings: Vec<String> = cal
        .warnings
        .iter()
        .filter_map(|w| match w {
            jobs::calibrate::Warning::Inputs(text) => Some(text.clone()),
            _ => None,
        })
        .collect();
    let messages = cal.results.iter().map(|r| r.message.clone()).collect();
    let d = calibration_dict(py, &rows, messages, warnings)?;
    // How each channel's final fit was made: fit.tsv's columns (`calibrate --fit-output`), its
    // numbers as floats (NaN for `n/a`).
    let fit_rows: Vec<Vec<String>> = cal.results.iter().map(|r| r.fit_row()).collect();
    let fit = PyDict::new(py);
    for (k, name) in coilcal::schema::FIT_COLUMNS.iter().enumerate() {
        let col: Vec<&str> = fit_rows.iter().map(|r| r[k].as_str()).collect();
        match *name {
            "channel" => {}
            "final_fit" | "tilt" | "reason" => fit.set_item(*name, col)?,
            _ => fit.set_item(
                *name,
                array1(
                    py,
                    col.iter().map(|v| v.parse().unwrap_or(f64::NAN)).collect(),
                ),
            )?,
        }
    }
    d.set_item("fit", fit)?;
    let excluded = PyList::empty(py);
    for x in &cal.excluded {
        excluded.append((x.name.clone(), x.score))?;
    }
    d.set_item("excluded", excluded)?;
    let inconsistent = PyList::empty(py);
    for x in &cal.inconsistent {
        inconsistent.append((x.name.clone(), x.ratio, x.tolerance))?;
    }
    d.set_item("inconsistent", inconsistent)?;
    let limit_reached = cal.warnings.iter().find_map(|w| match w {
        jobs::calibrate::Warning::LimitReached { excitation, .. } => {
            Some((excitation.name.clone(), excitation.score))
        }
        _ => None,
    });
    d.set_item("limit_reached", limit_reached)?;
    // `--coil-scales`: scales.tsv's columns and what the estimate did; the drives' notes.
    let scales = match &cal.coil_scales {
        Some((scales, report)) => {
            let header = coilcal::schema::SCALES_COLUMNS.map(String::from);
            let rows: Vec<Vec<String>> = scales.iter().map(|s| s.row()).collect();
            let t = table_dict(
                py,
                &header,
                &rows,
                &["session", "coil", "excitation"],
                &["channels"],
            )?;
            let r = PyDict::new(py);
            r.set_item("iterations", report.iterations)?;
            r.set_item("converged", report.converged)?;
            r.set_item("cost_start", report.cost_start)?;
            r.set_item("cost_end", report.cost_end)?;
            r.set_item("residual_sd", report.residual_sd)?;
            r.set_item("condition", report.condition)?;
            let sessions = PyList::empty(py);
            for s in &report.sessions {
                sessions.append((s.session.clone(), s.channels, s.sensors, s.gauge_fixed))?;
            }
            r.set_item("sessions", sessions)?;
            Some((t, r))
        }
        None => None,
    };
    d.set_item("coil_scales", scales)?;
    let drives: Vec<String> = cal
        .warnings
        .iter()
        .filter(|w| {
            matches!(
                w,
                jobs::calibrate::Warning::DrivesUnused(_)
                    | jobs::calibrate::Warning::DrivesMissing(_)
                    | jobs::calibrate::Warning::DrivesUnequal(_)
            )
        })
        .map(|w| w.to_string())
        .collect();
    d.set_item("drive_warnings", drives)?;
    Ok(d)
}

/// `coil_scales`: the prior's relative sd (None: no prior), the designed excitations' scales (a
/// word), the current sd (A; None: not known), the recordings whose drives size it.
type ScaleArgs = (Option<f64>, String, Option<f64>, Vec<PathBuf>);

/// For each of ours: (index into theirs, "exact" | "suffix") or None.
#[pyfunction]
fn match_channels(ours: Vec<String>, theirs: Vec<String>) -> Vec<Option<(usize, &'static str)>> {
    export::match_channels(&ours, &theirs)
        .into_iter()
        .map(|m| {
            m.map(|(j, k)| {
                (
                    j,
                    match k {
                        MatchKind::Exact => "exact",
                        MatchKind::Suffix => "suffix",
                    },
                )
            })
        })
        .collect()
}

/// frames[i] = [ex, ey, ez] (rows) of each channel.
#[pyfunction]
fn frames<'py>(
    py: Python<'py>,
    sensors: Vec<String>,
    axes: PyReadonlyArray2<'py, f64>,
) -> PyResult<Bound<'py, PyArray3<f64>>> {
    let axes = vec3s(&axes.as_array(), "orientations")?;
    if sensors.len() != axes.len() {
        return Err(PyValueError::new_err("one sensor name per orientation"));
    }
    let s: Vec<&str> = sensors.iter().map(String::as_str).collect();
    let f = export::frames(&s, &axes);
    Ok(Array3::from_shape_fn((f.len(), 3, 3), |(i, a, k)| f[i][a][k]).into_pyarray(py))
}

fn report_dict<'py>(
    py: Python<'py>,
    renamed: &[(String, String)],
    unmatched: &[String],
) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("renamed", renamed.to_vec())?;
    d.set_item("unmatched", unmatched.to_vec())?;
    Ok(d)
}

/// The export job's warnings as (kind, message) pairs, each message in this package's words.
fn export_warnings(warnings: &[jobs::export::Warning]) -> Vec<(&'static str, String)> {
    use jobs::export::Warning as W;
    warnings
        .iter()
        .map(|w| {
            let text = match w {
                W::BadWithoutPosition { .. } => format!(
                    "{w}: pass channels=coilcal.read_channels(...) to write their nominal geometry"
                ),
                W::LargeFactorsWritten(factors) => format!(
                    "{} factors outside {} to {} written as allow_large_factors=True asks: {}",
                    factors.len(),
                    jobs::export::PLAUSIBLE_FACTORS.0,
                    jobs::export::PLAUSIBLE_FACTORS.1,
                    W::factors_text(factors)
                ),
                W::CalibratedOnly { .. } => format!("{w}: pass info=raw.info"),
                _ => w.to_string(),
            };
            (w.kind(), text)
        })
        .collect()
}

#[pyfunction]
#[pyo3(signature = (root, calibration, units="m", fiducials=None, nominal=None))]
fn export_fil<'py>(
    py: Python<'py>,
    root: PathBuf,
    calibration: &Bound<'py, PyAny>,
    units: &str,
    fiducials: Option<PyReadonlyArray2<'py, f64>>,
    nominal: Option<ChannelInfoArgs<'py>>,
) -> PyResult<Bound<'py, PyDict>> {
    let rows = rows_of(calibration)?;
    let nominal = nominal.map(channel_infos).transpose()?;
    let unit = length_unit(units)?;
    let fid = match fiducials {
        None => None,
        Some(a) => {
            let p = vec3s(&a.as_array(), "fiducials")?;
            if p.len() != 3 || !p.iter().all(|v| v.iter().all(|x| x.is_finite())) {
                return Err(PyValueError::new_err(
                    "fiducials must be 3 finite points: nasion, lpa, rpa (m)",
                ));
            }
            Some(Fiducials {
                nas: p[0],
                lpa: p[1],
                rpa: p[2],
            })
        }
    };
    let input = jobs::export::FilInput {
        root: &root,
        calibration: &rows,
        fiducials: fid.as_ref(),
        nominal: nominal.as_deref(),
    };
    let mut tx = io::Outputs::new();
    let outcome =
        jobs::export::fil(&mut tx, &input, &jobs::export::FilOptions { unit }).map_err(lib_err)?;
    tx.commit().map_err(file_err)?;
    let r = outcome.report;
    let d = report_dict(py, &r.renamed, &r.unmatched)?;
    d.set_item("positions", r.positions)?;
    d.set_item("channels", r.channels)?;
    d.set_item("coordsystem", r.coordsystem)?;
    d.set_item("written", r.written)?;
    d.set_item("marked_bad", r.marked_bad)?;
    d.set_item("marked_good", r.marked_good)?;
    d.set_item("changed", r.changed)?;
    d.set_item("nominal", r.nominal)?;
    d.set_item("warnings", export_warnings(&outcome.warnings))?;
    Ok(d)
}

#[pyfunction]
#[pyo3(signature = (path, calibration, nominal_gain, recording=None, allow_large_factors=false))]
fn write_fine_calibration<'py>(
    py: Python<'py>,
    path: PathBuf,
    calibration: &Bound<'py, PyAny>,
    nominal_gain: f64,
    recording: Option<(Vec<String>, PyReadonlyArray2<'py, f64>)>,
    allow_large_factors: bool,
) -> PyResult<Bound<'py, PyDict>> {
    let rows = rows_of(calibration)?;
    let rec: Option<Vec<RecordingChannel>> = match recording {
        None => None,
        Some((names, locs)) => {
            let l = locs.as_array();
            if l.nrows() != names.len() || l.ncols() != 12 {
                return Err(PyValueError::new_err(format!(
                    "the recording's locs must have shape ({}, 12), got {:?}",
                    names.len(),
                    l.shape()
                )));
            }
            Some(
                names
                    .into_iter()
                    .zip(l.rows())
                    .map(|(name, r)| {
                        let mut loc = [0.0; 12];
                        loc.iter_mut().zip(r.iter()).for_each(|(a, b)| *a = *b);
                        RecordingChannel {
                            name,
                            loc: loc.iter().all(|x| x.is_finite()).then_some(loc),
                        }
                    })
                    .collect(),
            )
        }
    };
    let input = jobs::export::FineCalInput {
        calibration: &rows,
        nominal_gain,
        recording: rec.as_deref(),
    };
    let options = jobs::export::FineCalOptions {
        allow_large_factors,
    };
    let outcome = jobs::export::fine_calibration(&input, &options).map_err(|e| match e {
        export::FineCalError::LargeFactors { .. } => PyValueError::new_err(format!(
            "{e}\n  hint: if these factors are right, pass allow_large_factors=True"
        )),
        export::FineCalError::NoGeometry { .. } => PyValueError::new_err(format!(
            "{e}: give them a position in the info first, e.g. with \
             coilcal.mne.apply_calibration_to_raw(raw, calibration, nominal_gain, \
             channels=coilcal.read_channels('channels.tsv'))"
        )),
        e => lib_err(e.into()),
    })?;
    let mut tx = io::Outputs::new();
    outcome.stage(&mut tx, &path).map_err(lib_err)?;
    tx.commit().map_err(file_err)?;
    let r = &outcome.report;
    let d = report_dict(py, &r.renamed, &r.unmatched)?;
    d.set_item("cad", r.cad.clone())?;
    d.set_item(
        "large",
        r.large
            .iter()
            .map(|c| (c.channel.clone(), c.factor))
            .collect::<Vec<_>>(),
    )?;
    d.set_item("written", r.entries.len())?;
    d.set_item("warnings", export_warnings(&outcome.warnings))?;
    Ok(d)
}

#[pymodule]
fn _coilcal(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyModel>()?;
    m.add_function(wrap_pyfunction!(fit_model, m)?)?;
    m.add_function(wrap_pyfunction!(read_model, m)?)?;
    m.add_function(wrap_pyfunction!(model_from_json, m)?)?;
    m.add_function(wrap_pyfunction!(read_mapping, m)?)?;
    m.add_function(wrap_pyfunction!(read_responses, m)?)?;
    m.add_function(wrap_pyfunction!(write_responses, m)?)?;
    m.add_function(wrap_pyfunction!(read_excitations, m)?)?;
    m.add_function(wrap_pyfunction!(write_excitations, m)?)?;
    m.add_function(wrap_pyfunction!(read_channels, m)?)?;
    m.add_function(wrap_pyfunction!(write_channels, m)?)?;
    m.add_function(wrap_pyfunction!(write_mapping, m)?)?;
    m.add_function(wrap_pyfunction!(read_points, m)?)?;
    m.add_function(wrap_pyfunction!(read_calibration, m)?)?;
    m.add_function(wrap_pyfunction!(write_calibration, m)?)?;
    m.add_function(wrap_pyfunction!(write_positions, m)?)?;
    m.add_function(wrap_pyfunction!(calibrate_py, m)?)?;
    m.add_function(wrap_pyfunction!(match_channels, m)?)?;
    m.add_function(wrap_pyfunction!(frames, m)?)?;
    m.add_function(wrap_pyfunction!(export_fil, m)?)?;
    m.add_function(wrap_pyfunction!(write_fine_calibration, m)?)?;
    more::register(m)?;
    cli::register(m)?;
    m.add_function(wrap_pyfunction!(track::track_py, m)?)?;
    m.add_function(wrap_pyfunction!(track::read_frequency_response, m)?)?;
    m.add_function(wrap_pyfunction!(selfcal::self_calibrate_py, m)?)?;
    m.add_function(wrap_pyfunction!(design::design_py, m)?)?;
    m.add_function(wrap_pyfunction!(design::design_mapping_py, m)?)?;
    m.add_function(wrap_pyfunction!(design::fit_geometry_py, m)?)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
