//! Bindings of lock-in detection, excitation design, dipole localization and comparison: each
//! converts its arguments, calls its job (`coilcal::jobs`) with the GIL released, and converts back.

use numpy::ndarray::Array2;
use numpy::{IntoPyArray, PyReadonlyArray2};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

use coilcal::compare::{self, Alignment, Record};
use coilcal::dipole::{SensorChannel, Side};
use coilcal::io;
use coilcal::jobs::{self, localize::SideText};
use coilcal::lockin::{self, AmplitudeSlope};
use coilcal::types::{Drive, Recording, Responses};

use crate::{array1, array_n3, file_err, job_err, vec3s, word, PyModel};

fn none_to_nan<'py>(
    py: Python<'py>,
    v: &[Vec<Option<f64>>],
    cols: usize,
) -> Bound<'py, numpy::PyArray2<f64>> {
    Array2::from_shape_fn((v.len(), cols), |(i, j)| v[i][j].unwrap_or(f64::NAN)).into_pyarray(py)
}

/// (name, start, stop, frequency, amplitude, phase) per drive.
pub(crate) type DriveTuple = (String, f64, f64, f64, f64, f64);

/// The recording of the arrays a front-end passes: `data` channels × samples (V), every sample
/// finite.
pub(crate) fn recording_of(
    data: PyReadonlyArray2<'_, f64>,
    sfreq: f64,
    channels: Vec<String>,
    schedule: Vec<DriveTuple>,
) -> PyResult<Recording> {
    let rec = Recording {
        sampling_frequency: sfreq,
        channels,
        excitations: schedule
            .into_iter()
            .map(|(name, start, stop, frequency, amplitude, phase)| Drive {
                name,
                start,
                stop,
                frequency,
                amplitude,
                phase,
            })
            .collect(),
        data: data.as_array().to_owned(),
    };
    if let Some((c, t)) = rec
        .data
        .indexed_iter()
        .find(|(_, v)| !v.is_finite())
        .map(|(i, _)| i)
    {
        return Err(PyValueError::new_err(format!(
            "data[{c}, {t}] (channel {}, sample {t}) is not finite",
            rec.channels.get(c).map_or("?", |s| s.as_str())
        )));
    }
    Ok(rec)
}

/// Per channel and drive frequency, the channel's phase (`NAME_phase.tsv`'s columns, the phase
/// and its sd in degrees).
fn phase_dict<'py>(py: Python<'py>, r: &lockin::LockinResult) -> PyResult<Bound<'py, PyDict>> {
    let p = &r.phases;
    let d = PyDict::new(py);
    let col =
        |f: &dyn Fn(&lockin::ChannelPhase) -> f64| numpy::PyArray1::from_iter(py, p.iter().map(f));
    d.set_item(
        "channel",
        p.iter()
            .map(|x| r.responses.channels[x.channel].clone())
            .collect::<Vec<_>>(),
    )?;
    d.set_item("frequency", col(&|x| x.frequency))?;
    d.set_item("phase_deg", col(&|x| x.phase.to_degrees()))?;
    d.set_item("phase_sd_deg", col(&|x| x.sd.to_degrees()))?;
    d.set_item("excitations", col(&|x| x.excitations.len() as f64))?;
    d.set_item(
        "projected",
        p.iter().map(|x| x.projected).collect::<Vec<_>>(),
    )?;
    d.set_item("chi2", col(&|x| x.chi2))?;
    Ok(d)
}

/// Per channel, its first-order response (`NAME_frequency_response.tsv`'s columns; NaN where the
/// table says `n/a`).
fn response_dict<'py>(
    py: Python<'py>,
    fitted: &[lockin::FrequencyResponse],
) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    let col = |f: &dyn Fn(&lockin::FrequencyResponse) -> f64| {
        numpy::PyArray1::from_iter(
            py,
            fitted.iter().map(|x| {
                let v = f(x);
                if v.is_finite() {
                    v
                } else {
                    f64::NAN
                }
            }),
        )
    };
    d.set_item("cutoff", col(&|x| x.cutoff))?;
    d.set_item("cutoff_sd", col(&|x| x.cutoff_sd))?;
    d.set_item("latency", col(&|x| x.latency))?;
    d.set_item("frequencies", col(&|x| x.frequencies.len() as f64))?;
    d.set_item("chi2", col(&|x| x.chi2))?;
    d.set_item(
        "corrected",
        fitted.iter().map(|x| x.corrected).collect::<Vec<_>>(),
    )?;
    Ok(d)
}

#[pyfunction]
#[pyo3(name = "lockin", signature = (data, sfreq, channels, schedule, line_frequency=Some(50.0), harmonics=3, slope=true, allow_line_collision=false, min_correlation=None, amplitude_slope="auto", max_phase_spread=2.0, frequency_response=true, latency=0.0, reference_frequency=0.0))]
#[allow(clippy::too_many_arguments)]
fn lockin_py<'py>(
    py: Python<'py>,
    data: PyReadonlyArray2<'py, f64>,
    sfreq: f64,
    channels: Vec<String>,
    schedule: Vec<DriveTuple>,
    line_frequency: Option<f64>,
    harmonics: usize,
    slope: bool,
    allow_line_collision: bool,
    min_correlation: Option<f64>,
    amplitude_slope: &str,
    max_phase_spread: f64,
    frequency_response: bool,
    latency: f64,
    reference_frequency: f64,
) -> PyResult<Bound<'py, PyDict>> {
    let amplitude_slope = word::<AmplitudeSlope>("amplitude_slope", amplitude_slope)?;
    let rec = recording_of(data, sfreq, channels, schedule)?;
    let options = jobs::lockin::Options {
        line_frequency,
        harmonics,
        slope,
        amplitude_slope,
        allow_line_collision,
        min_correlation,
        max_phase_spread: max_phase_spread.to_radians(),
        frequency_response,
        latency,
        reference_frequency,
    };
    let input = jobs::lockin::Input { recording: &rec };
    let out = py
        .detach(|| jobs::lockin::run(&input, &options))
        .map_err(|e| match e {
            // Only this function has the keyword that accepts the collision.
            coilcal::Error::Refused(r @ coilcal::Refused::LineCollision { .. }) => {
                PyValueError::new_err(format!("{r} (allow_line_collision=True)"))
            }
            coilcal::Error::Refused(coilcal::Refused::ResponseOptionRange {
                option,
                range,
                given,
            }) => {
                let keyword = if option.starts_with("latency") {
                    "latency"
                } else if option.starts_with("reference") {
                    "reference_frequency"
                } else {
                    "max_phase_spread"
                };
                let given = if keyword == "max_phase_spread" {
                    given.to_degrees()
                } else {
                    given
                };
                let range = if keyword == "max_phase_spread" {
                    "above 0 and at most 90 (degrees)"
                } else {
                    range
                };
                PyValueError::new_err(format!(
                    "{keyword} must be {range}, got {}",
                    coilcal::num::fmt_num(given)
                ))
            }
            e => job_err(e),
        })?;
    let r = &out.result;
    let low: Vec<(String, String)> = out
        .low_correlation
        .iter()
        .map(|&(c, e)| {
            (
                r.responses.channels[c].clone(),
                r.responses.excitations[e].clone(),
            )
        })
        .collect();
    let warnings: Vec<String> = out
        .warnings
        .iter()
        .filter(|w| !matches!(w, jobs::lockin::Warning::LowCorrelation { .. }))
        .map(|w| w.to_string())
        .collect();
    let n = r.responses.excitations.len();
    let d = PyDict::new(py);
    d.set_item("values", none_to_nan(py, &r.responses.values, n))?;
    d.set_item("sd", r.responses.sd.as_ref().map(|s| none_to_nan(py, s, n)))?;
    d.set_item("quadrature", none_to_nan(py, &r.quadrature.values, n))?;
    let corr = |f: &dyn Fn(&lockin::Diagnostic) -> f64| {
        let rows = &r.diagnostics;
        Array2::from_shape_fn((rows.len(), n), |(i, j)| f(&rows[i][j])).into_pyarray(py)
    };
    d.set_item("correlation", corr(&|x| x.correlation))?;
    d.set_item("phase_lag", corr(&|x| x.phase_lag))?;
    d.set_item("residual_rms", corr(&|x| x.residual_rms))?;
    d.set_item("low_correlation", low)?;
    d.set_item("in_phase", none_to_nan(py, &r.in_phase.values, n))?;
    d.set_item("phases", phase_dict(py, r)?)?;
    let fr = response_dict(py, &out.frequency_response)?;
    fr.set_item(
        "channel",
        out.frequency_response
            .iter()
            .map(|x| r.responses.channels[x.channel].clone())
            .collect::<Vec<_>>(),
    )?;
    d.set_item("frequency_response", fr)?;
    d.set_item(
        "inconsistent_phase",
        out.inconsistent_phase
            .iter()
            .map(|&(c, f)| (r.responses.channels[c].clone(), f))
            .collect::<Vec<_>>(),
    )?;
    d.set_item("warnings", warnings)?;
    d.set_item("channels", r.responses.channels.clone())?;
    d.set_item("excitations", r.responses.excitations.clone())?;
    Ok(d)
}

#[pyfunction]
fn read_recording<'py>(py: Python<'py>, path: std::path::PathBuf) -> PyResult<Bound<'py, PyDict>> {
    let rec = io::read_recording(&path).map_err(file_err)?;
    let d = PyDict::new(py);
    d.set_item("sfreq", rec.sampling_frequency)?;
    d.set_item("channels", rec.channels)?;
    let sched: Vec<DriveTuple> = rec
        .excitations
        .into_iter()
        .map(|e| (e.name, e.start, e.stop, e.frequency, e.amplitude, e.phase))
        .collect();
    d.set_item("schedule", sched)?;
    d.set_item("data", rec.data.into_pyarray(py))?;
    Ok(d)
}

/// basis[i, k, :] = VSH basis field k at points[i] (bfieldtools "energy" convention, R = 1 m, the
/// points relative to the expansion origin), as `coilcal basis` writes it; also each k's (l, m).
#[pyfunction]
#[allow(clippy::type_complexity)]
fn basis<'py>(
    py: Python<'py>,
    points: PyReadonlyArray2<'py, f64>,
    lmax: usize,
) -> PyResult<(Bound<'py, numpy::PyArray3<f64>>, Vec<(usize, i64)>)> {
    let pts = vec3s(&points.as_array(), "points")?;
    let b = coilcal::vsh::Basis::new(lmax).map_err(crate::lib_err)?;
    let n = b.len();
    let mut out = numpy::ndarray::Array3::zeros((pts.len(), n, 3));
    let mut w = vec![coilcal::Vec3::zeros(); n];
    for (i, p) in pts.iter().enumerate() {
        b.fields(p, &mut w);
        for (k, v) in w.iter().enumerate() {
            for d in 0..3 {
                out[(i, k, d)] = v[d];
            }
        }
    }
    let lm = (0..n)
        .map(|k| {
            let (l, m) = coilcal::vsh::degree_order(k);
            (l, i64::from(m))
        })
        .collect();
    Ok((out.into_pyarray(py), lm))
}

/// The channels and drives of a recording from its JSON sidecar alone (`NAME.json`, or the sidecar
/// of a `NAME.npy`), with the sidecar's checks (`io::raw::read_drives`, as `calibrate --drives`).
#[pyfunction]
fn read_drives(path: std::path::PathBuf) -> PyResult<(Vec<String>, Vec<DriveTuple>)> {
    let (channels, drives) = io::raw::read_drives(&path).map_err(file_err)?;
    Ok((
        channels,
        drives
            .into_iter()
            .map(|e| (e.name, e.start, e.stop, e.frequency, e.amplitude, e.phase))
            .collect(),
    ))
}

#[pyfunction]
#[pyo3(signature = (model, components="l1,l2", peak=0.5e-9, points=None, max_current=None))]
fn design_currents<'py>(
    py: Python<'py>,
    model: &PyModel,
    components: &str,
    peak: f64,
    points: Option<PyReadonlyArray2<'py, f64>>,
    max_current: Option<f64>,
) -> PyResult<Bound<'py, PyDict>> {
    let pts = points.map(|p| vec3s(&p.as_array(), "points")).transpose()?;
    let input = jobs::currents::Input {
        model: &model.model,
        points: match &pts {
            Some(p) => jobs::currents::PeakPoints::Points(p),
            None => jobs::currents::PeakPoints::Sphere,
        },
    };
    let options = jobs::currents::Options {
        components: components.to_string(),
        peak,
        max_current,
        ..Default::default()
    };
    let out = py
        .detach(|| jobs::currents::run(&input, &options))
        .map_err(job_err)?;
    let (exc, report) = (out.excitations, out.report);
    let d = PyDict::new(py);
    let nc = exc.coils.len();
    d.set_item(
        "currents",
        Array2::from_shape_fn((exc.names.len(), nc), |(i, j)| exc.currents[i][j]).into_pyarray(py),
    )?;
    d.set_item("names", exc.names)?;
    d.set_item("coils", exc.coils)?;
    d.set_item("condition", report.condition)?;
    d.set_item(
        "purity",
        array1(py, report.designs.iter().map(|x| x.purity).collect()),
    )?;
    d.set_item(
        "max_current",
        array1(py, report.designs.iter().map(|x| x.max_current).collect()),
    )?;
    Ok(d)
}

fn parse_side(side: &str) -> PyResult<Side> {
    jobs::localize::parse_side(side).map_err(|e| {
        PyValueError::new_err(match e {
            SideText::NotUnderstood(_) => format!(
                "side must be \"head\", \"away\", \"best-fit\" or a direction \"x,y,z\", got {side:?}"
            ),
            SideText::NotThree(_) => "side direction must have 3 numbers".to_string(),
            SideText::NoDirection(_) => {
                format!("side direction {side:?} must be finite and not zero")
            }
        })
    })
}

/// Dipole fits of each column of `data` (channels × sources), by the localization job: the same
/// job, and so the same fits and status words, as `coilcal localize`, with its outlier rejection
/// when `reject_outliers` is given (the names of the rejected channels per source are returned as
/// `rejected`).
#[pyfunction]
#[pyo3(signature = (names, positions, orientations, gains, data, sources, region=None, side="head", min_gof=0.0, gain=None, reject_outliers=None))]
#[allow(clippy::too_many_arguments)]
fn localize<'py>(
    py: Python<'py>,
    names: Vec<String>,
    positions: PyReadonlyArray2<'py, f64>,
    orientations: PyReadonlyArray2<'py, f64>,
    gains: Vec<f64>,
    data: PyReadonlyArray2<'py, f64>,
    sources: Vec<String>,
    region: Option<Vec<f64>>,
    side: &str,
    min_gof: f64,
    gain: Option<f64>,
    reject_outliers: Option<f64>,
) -> PyResult<Bound<'py, PyDict>> {
    let pos = vec3s(&positions.as_array(), "positions")?;
    let axes = vec3s(&orientations.as_array(), "orientations")?;
    let data = data.as_array();
    let n = names.len();
    if pos.len() != n || axes.len() != n || gains.len() != n || data.nrows() != n {
        return Err(PyValueError::new_err(format!(
            "names ({n}), positions ({}), orientations ({}), gains ({}) and data rows ({}) must have one entry per channel",
            pos.len(),
            axes.len(),
            gains.len(),
            data.nrows()
        )));
    }
    if sources.len() != data.ncols() {
        return Err(PyValueError::new_err(format!(
            "sources has {} names for {} columns of data",
            sources.len(),
            data.ncols()
        )));
    }
    let sensors: Vec<jobs::localize::Sensor> = (0..n)
        .map(|i| jobs::localize::Sensor {
            name: names[i].clone(),
            channel: SensorChannel::new(pos[i], axes[i], gains[i]),
        })
        .collect();
    let phantom = Responses {
        channels: names,
        excitations: sources,
        values: data
            .rows()
            .into_iter()
            .map(|r| r.iter().map(|&x| (!x.is_nan()).then_some(x)).collect())
            .collect(),
        sd: None,
    };
    let options = jobs::localize::Options {
        gain,
        min_gof,
        region,
        side: parse_side(side)?,
        reject_outliers,
        ..Default::default()
    };
    let input = jobs::localize::Input {
        sensors: &sensors,
        phantom: &phantom,
    };
    let out = py
        .detach(|| jobs::localize::run(&input, &options))
        .map_err(job_err)?;
    let rows = out.rows();
    let d = dipole_dict(py, rows)?;
    let rejected: Vec<Vec<String>> = out
        .sources
        .iter()
        .map(|s| s.result.as_ref().map_or(Vec::new(), |l| l.rejected.clone()))
        .collect();
    let messages: Vec<Option<String>> = out
        .sources
        .iter()
        .map(|s| s.result.as_ref().err().map(|e| e.to_string()))
        .collect();
    d.set_item("rejected", rejected)?;
    d.set_item("messages", messages)?;
    Ok(d)
}

#[pyfunction]
fn read_dipoles<'py>(py: Python<'py>, path: std::path::PathBuf) -> PyResult<Bound<'py, PyDict>> {
    let rows = io::read_dipoles(&path).map_err(file_err)?;
    dipole_dict(py, rows)
}

/// A dipole table as the Python `Dipoles` takes it: `sources`, `positions`, `moments`, `gof`,
/// `sd_pos`, `status`.
fn dipole_dict(
    py: Python<'_>,
    rows: Vec<coilcal::types::DipoleRow>,
) -> PyResult<Bound<'_, PyDict>> {
    let d = PyDict::new(py);
    d.set_item(
        "positions",
        array_n3(py, &rows.iter().map(|r| r.position).collect::<Vec<_>>()),
    )?;
    d.set_item(
        "moments",
        array_n3(py, &rows.iter().map(|r| r.moment).collect::<Vec<_>>()),
    )?;
    d.set_item("gof", array1(py, rows.iter().map(|r| r.gof).collect()))?;
    d.set_item(
        "sd_pos",
        array1(py, rows.iter().map(|r| r.sd_pos).collect()),
    )?;
    d.set_item(
        "status",
        rows.iter().map(|r| r.status.clone()).collect::<Vec<_>>(),
    )?;
    d.set_item(
        "sources",
        rows.into_iter().map(|r| r.source).collect::<Vec<_>>(),
    )?;
    Ok(d)
}

/// (names, positions, axes or None, gains or None, status or None) of one side of a comparison.
type Side5<'py> = (
    Vec<String>,
    PyReadonlyArray2<'py, f64>,
    Option<PyReadonlyArray2<'py, f64>>,
    Option<Vec<f64>>,
    Option<Vec<String>>,
);

fn records(side: Side5<'_>, what: &str) -> PyResult<Vec<Record>> {
    let (names, pos, axes, gains, status) = side;
    let pos = vec3s(&pos.as_array(), what)?;
    let axes = axes.map(|a| vec3s(&a.as_array(), what)).transpose()?;
    let n = names.len();
    if pos.len() != n
        || axes.as_ref().is_some_and(|a| a.len() != n)
        || gains.as_ref().is_some_and(|g| g.len() != n)
        || status.as_ref().is_some_and(|s| s.len() != n)
    {
        return Err(PyValueError::new_err(format!(
            "{what}: one position, orientation, gain and status per name ({n})"
        )));
    }
    Ok((0..n)
        .map(|i| Record {
            name: names[i].clone(),
            position: pos[i],
            axis: axes
                .as_ref()
                .map(|a| a[i])
                .filter(|a| a.iter().all(|x| x.is_finite()) && a.norm() > 0.0)
                .map(|a| a.normalize()),
            gain: gains.as_ref().map(|g| g[i]).filter(|g| g.is_finite()),
            status: status.as_ref().map(|s| s[i].clone()),
        })
        .collect())
}

#[pyfunction]
#[pyo3(name = "compare", signature = (estimated, reference, align="none"))]
fn compare_py<'py>(
    py: Python<'py>,
    estimated: Side5<'py>,
    reference: Side5<'py>,
    align: &str,
) -> PyResult<Bound<'py, PyDict>> {
    let alignment = word::<Alignment>("align", align)?;
    let est = records(estimated, "estimated")?;
    let refr = records(reference, "reference")?;
    let input = jobs::compare::Input {
        estimated: &est,
        reference: &refr,
    };
    let options = jobs::compare::Options { alignment };
    let c = jobs::compare::run(&input, &options)
        .map_err(job_err)?
        .comparison;
    let d = PyDict::new(py);
    d.set_item(
        "names",
        c.errors.iter().map(|e| e.name.clone()).collect::<Vec<_>>(),
    )?;
    d.set_item(
        "position",
        array1(py, c.errors.iter().map(|e| e.position).collect()),
    )?;
    d.set_item(
        "angle",
        array1(
            py,
            c.errors
                .iter()
                .map(|e| e.angle.unwrap_or(f64::NAN))
                .collect(),
        ),
    )?;
    d.set_item(
        "gain",
        array1(
            py,
            c.errors
                .iter()
                .map(|e| e.gain.unwrap_or(f64::NAN))
                .collect(),
        ),
    )?;
    d.set_item(
        "status",
        c.errors
            .iter()
            .map(|e| e.status.clone())
            .collect::<Vec<_>>(),
    )?;
    let t = &c.transform;
    let r = t.rotation;
    d.set_item(
        "rotation",
        Array2::from_shape_fn((3, 3), |(i, j)| r[(i, j)]).into_pyarray(py),
    )?;
    d.set_item(
        "translation",
        array1(py, t.translation.iter().copied().collect()),
    )?;
    d.set_item("scale", t.scale)?;
    let stats = |s: compare::Stats| (s.mean, s.rms, s.max, s.count);
    d.set_item("position_stats", stats(c.position()))?;
    d.set_item("angle_stats", stats(c.angle()))?;
    d.set_item("gain_stats", stats(c.gain()))?;
    d.set_item("unmatched", c.unmatched)?;
    d.set_item("excluded", c.excluded)?;
    Ok(d)
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(lockin_py, m)?)?;
    m.add_function(wrap_pyfunction!(read_recording, m)?)?;
    m.add_function(wrap_pyfunction!(read_drives, m)?)?;
    m.add_function(wrap_pyfunction!(basis, m)?)?;
    m.add_function(wrap_pyfunction!(design_currents, m)?)?;
    m.add_function(wrap_pyfunction!(localize, m)?)?;
    m.add_function(wrap_pyfunction!(read_dipoles, m)?)?;
    m.add_function(wrap_pyfunction!(compare_py, m)?)?;
    Ok(())
}
