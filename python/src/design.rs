//! The bindings of the design jobs (`coilcal::jobs::design`, `design_mapping`, `fit_geometry`):
//! predicted accuracy before measuring, the placements to map, a drawn coil model refined from a
//! mapping; every result returned as arrays.

use std::path::PathBuf;

use numpy::ndarray::Array1;
use numpy::{IntoPyArray, PyReadonlyArray1, PyReadonlyArray2};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

use coilcal::design::mapping::{self, Criterion, MappingParams, Placement};
use coilcal::design::DesignChannel;
use coilcal::field::CoilField;
use coilcal::io;
use coilcal::jobs::{design, design_mapping, fit_geometry, CoilModel};
use coilcal::types::Mapping;
use coilcal::Vec3;

use crate::{array1, array_n3, excitations_of, job_err, vec3s, word, ExcitationArgs, PyModel};

/// A model handed over from Python: the package's `Model`, or a model.json / geometry.json path.
enum Given<'py> {
    Vsh(PyRef<'py, PyModel>),
    File(CoilModel),
}

impl Given<'_> {
    fn of<'py>(model: &Bound<'py, PyAny>) -> PyResult<Given<'py>> {
        if let Ok(m) = model.extract::<PyRef<'py, PyModel>>() {
            return Ok(Given::Vsh(m));
        }
        let path: PathBuf = model.extract().map_err(|_| {
            PyValueError::new_err(
                "model must be a Model (read_model, fit_model) or the path of a model.json or geometry.json",
            )
        })?;
        CoilModel::read(&path)
            .map(Given::File)
            .map_err(|e| match e {
                coilcal::Error::File(f) => crate::file_err(f),
                other => PyValueError::new_err(format!("in {}: {other}", path.display())),
            })
    }

    fn field(&self) -> &dyn CoilField {
        match self {
            Given::Vsh(m) => &m.model,
            Given::File(c) => c.field(),
        }
    }
}

/// The channels to predict for: (names, sensors, positions, axes, gains).
type ChannelArgs<'py> = (
    Vec<String>,
    Vec<String>,
    PyReadonlyArray2<'py, f64>,
    PyReadonlyArray2<'py, f64>,
    Vec<f64>,
);

fn design_channels(c: ChannelArgs<'_>) -> PyResult<Vec<DesignChannel>> {
    let (names, sensors, positions, axes, gains) = c;
    let positions = vec3s(&positions.as_array(), "positions")?;
    let axes = vec3s(&axes.as_array(), "orientations")?;
    let n = names.len();
    if [sensors.len(), positions.len(), axes.len(), gains.len()]
        .iter()
        .any(|&k| k != n)
    {
        return Err(PyValueError::new_err(format!(
            "{n} channels, but {} sensors, {} positions, {} orientations and {} gains",
            sensors.len(),
            positions.len(),
            axes.len(),
            gains.len()
        )));
    }
    names
        .into_iter()
        .zip(sensors)
        .zip(positions.into_iter().zip(axes).zip(gains))
        .map(|((name, sensor), ((position, axis), gain))| {
            if axis.norm() < 1e-6 {
                return Err(PyValueError::new_err(format!(
                    "channel {name}: the orientation is zero; give the channel's sensitive axis as a unit vector"
                )));
            }
            if !(gain.is_finite() && gain > 0.0) {
                return Err(PyValueError::new_err(format!(
                    "channel {name}: gain {gain} is not positive; give the gain in V/T"
                )));
            }
            Ok(DesignChannel {
                name,
                sensor,
                position,
                axis: axis.normalize(),
                gain,
            })
        })
        .collect()
}

#[pyfunction]
#[pyo3(name = "design", signature = (model, channels, grid, excitations, peak_points, noise, peak, suggest, candidates))]
#[allow(clippy::too_many_arguments)]
pub(crate) fn design_py<'py>(
    py: Python<'py>,
    model: &Bound<'py, PyAny>,
    channels: Option<ChannelArgs<'py>>,
    grid: Option<f64>,
    excitations: Option<ExcitationArgs<'py>>,
    peak_points: Option<PyReadonlyArray2<'py, f64>>,
    noise: f64,
    peak: f64,
    suggest: bool,
    candidates: Option<PyRef<'py, PyModel>>,
) -> PyResult<Bound<'py, PyDict>> {
    let given = Given::of(model)?;
    let channels = match (channels, grid) {
        (Some(c), None) => design::Channels::Given(design_channels(c)?),
        (None, Some(step)) => design::Channels::Grid(step),
        _ => return Err(PyValueError::new_err(
            "give exactly one of channels (a Channels or Calibration) and grid (a spacing in m)",
        )),
    };
    let excitations = excitations.map(excitations_of);
    let points = peak_points
        .map(|p| vec3s(&p.as_array(), "the mapping's positions"))
        .transpose()?;
    let input = design::Input {
        model: given.field(),
        channels,
        excitations: excitations.as_ref(),
        peak_points: points.as_deref(),
        candidates: match (&candidates, suggest) {
            (Some(m), _) => design::Candidates::Coils(&m.model),
            (None, true) => design::Candidates::Components,
            (None, false) => design::Candidates::None,
        },
    };
    let options = design::Options { peak, noise };
    let out = py
        .detach(|| design::run(&input, &options))
        .map_err(job_err)?;
    let (c, p) = (&out.channels, &out.predictions);
    let d = PyDict::new(py);
    d.set_item(
        "channels",
        c.iter().map(|c| c.name.clone()).collect::<Vec<_>>(),
    )?;
    d.set_item(
        "sensors",
        c.iter().map(|c| c.sensor.clone()).collect::<Vec<_>>(),
    )?;
    let positions: Vec<Vec3> = c.iter().map(|c| c.position).collect();
    let axes: Vec<Vec3> = c.iter().map(|c| c.axis).collect();
    d.set_item("positions", array_n3(py, &positions))?;
    d.set_item("orientations", array_n3(py, &axes))?;
    d.set_item("gains", array1(py, c.iter().map(|c| c.gain).collect()))?;
    d.set_item("sd_pos", array1(py, p.iter().map(|p| p.sd_pos).collect()))?;
    d.set_item(
        "sd_angle",
        array1(py, p.iter().map(|p| p.sd_angle).collect()),
    )?;
    d.set_item("sd_gain", array1(py, p.iter().map(|p| p.sd_gain).collect()))?;
    let ints = |f: fn(&coilcal::design::Prediction) -> usize| {
        Array1::from(p.iter().map(|p| f(p) as i64).collect::<Vec<_>>()).into_pyarray(py)
    };
    d.set_item("rank", ints(|p| p.rank))?;
    d.set_item("params", ints(|p| p.params))?;
    d.set_item(
        "condition",
        array1(py, p.iter().map(|p| p.condition).collect()),
    )?;
    d.set_item(
        "status",
        p.iter()
            .map(|p| p.status.as_str().to_string())
            .collect::<Vec<_>>(),
    )?;
    d.set_item(
        "note",
        p.iter().map(|p| p.message.clone()).collect::<Vec<_>>(),
    )?;
    d.set_item("currents", array1(py, out.currents.clone()))?;
    d.set_item("designed", out.designed)?;
    d.set_item(
        "peak_points",
        match out.peak_points {
            design::PeakPoints::Given => "given",
            design::PeakPoints::Sphere => "sphere",
            design::PeakPoints::Channels => "channels",
        },
    )?;
    let worst = coilcal::design::worst(p);
    d.set_item("worst", (worst.0, worst.1, worst.2))?;
    if let Some(s) = &out.suggestions {
        let r = PyDict::new(py);
        r.set_item(
            "candidates",
            s.iter().map(|s| s.name.clone()).collect::<Vec<_>>(),
        )?;
        r.set_item(
            "worst_sd_pos",
            array1(py, s.iter().map(|s| s.worst.0).collect()),
        )?;
        r.set_item(
            "worst_sd_angle",
            array1(py, s.iter().map(|s| s.worst.1).collect()),
        )?;
        r.set_item(
            "worst_sd_gain",
            array1(py, s.iter().map(|s| s.worst.2).collect()),
        )?;
        r.set_item(
            "unidentifiable",
            Array1::from(
                s.iter()
                    .map(|s| s.unidentifiable as i64)
                    .collect::<Vec<_>>(),
            )
            .into_pyarray(py),
        )?;
        d.set_item("ranking", r)?;
    }
    Ok(d)
}

/// Candidate placements: (names, positions, axes, placement index of each reading).
type PlacementArgs<'py> = (
    Vec<String>,
    PyReadonlyArray2<'py, f64>,
    PyReadonlyArray2<'py, f64>,
    PyReadonlyArray1<'py, i64>,
);

fn placements_of(a: PlacementArgs<'_>) -> PyResult<Vec<Placement>> {
    let (names, positions, axes, of) = a;
    let positions = vec3s(&positions.as_array(), "positions")?;
    let axes = vec3s(&axes.as_array(), "directions")?;
    let of = of.as_array();
    let mut out: Vec<Placement> = names
        .into_iter()
        .map(|name| Placement {
            name,
            readings: Vec::new(),
        })
        .collect();
    for ((p, n), &k) in positions.into_iter().zip(axes).zip(of.iter()) {
        if n.norm() < 1e-6 {
            return Err(PyValueError::new_err(
                "a candidate reading's direction is zero; give each reading's sensitive axis",
            ));
        }
        let slot = usize::try_from(k)
            .ok()
            .and_then(|k| out.get_mut(k))
            .ok_or_else(|| PyValueError::new_err(format!("no placement {k}")))?;
        slot.readings.push((p, n.normalize()));
    }
    Ok(out)
}

#[pyfunction]
#[pyo3(name = "design_mapping", signature = (candidates, points, grid, radius, centre, lmax, count, criterion, origin))]
#[allow(clippy::too_many_arguments)]
pub(crate) fn design_mapping_py<'py>(
    py: Python<'py>,
    candidates: Option<PlacementArgs<'py>>,
    points: Option<PyReadonlyArray2<'py, f64>>,
    grid: Option<f64>,
    radius: Option<f64>,
    centre: Option<[f64; 3]>,
    lmax: usize,
    count: usize,
    criterion: &str,
    origin: Option<[f64; 3]>,
) -> PyResult<Bound<'py, PyDict>> {
    let candidates = match (candidates, points, grid) {
        (Some(c), None, None) => design_mapping::Candidates::Given(placements_of(c)?),
        (None, Some(p), None) => design_mapping::Candidates::Given(mapping::triaxial_placements(
            &vec3s(&p.as_array(), "candidates")?,
        )),
        (None, None, Some(step)) => design_mapping::Candidates::Grid {
            centre: centre.map_or(Vec3::zeros(), Vec3::from),
            radius: radius.ok_or_else(|| {
                PyValueError::new_err("grid needs radius (m), the radius of the volume to map")
            })?,
            step,
        },
        _ => {
            return Err(PyValueError::new_err(
                "give exactly one of candidates (points or a Mapping) and grid (a spacing in m, with radius)",
            ))
        }
    };
    let params = MappingParams {
        lmax,
        origin: origin.map(Vec3::from),
        count,
        criterion: word::<Criterion>("criterion", criterion)?,
    };
    let out = py
        .detach(|| design_mapping::run(candidates, &params))
        .map_err(job_err)?;
    let (pl, dm) = (&out.placements, &out.design);
    let d = PyDict::new(py);
    d.set_item("order", dm.chosen.clone())?;
    d.set_item(
        "placements",
        dm.chosen
            .iter()
            .map(|&i| pl[i].name.clone())
            .collect::<Vec<_>>(),
    )?;
    let centres: Vec<Vec3> = dm.chosen.iter().map(|&i| pl[i].centre()).collect();
    d.set_item("positions", array_n3(py, &centres))?;
    d.set_item(
        "readings",
        dm.chosen
            .iter()
            .map(|&i| pl[i].readings.len())
            .collect::<Vec<_>>(),
    )?;
    d.set_item("d_ratio", array1(py, dm.d_ratio.clone()))?;
    d.set_item("a_ratio", array1(py, dm.a_ratio.clone()))?;
    d.set_item("coefficients", dm.coefficients)?;
    d.set_item("origin", array1(py, dm.origin.iter().copied().collect()))?;
    d.set_item("radius", dm.radius)?;
    d.set_item("candidates", pl.len())?;
    Ok(d)
}

#[pyfunction]
#[pyo3(name = "fit_geometry", signature = (geometry, mapping, max_condition, fixed_moment, check_units))]
pub(crate) fn fit_geometry_py<'py>(
    py: Python<'py>,
    geometry: PathBuf,
    mapping: &Bound<'py, PyAny>,
    max_condition: f64,
    fixed_moment: bool,
    check_units: bool,
) -> PyResult<Bound<'py, PyDict>> {
    let file = io::read_geometry(&geometry).map_err(crate::file_err)?;
    let (map, source) = match mapping.extract::<PathBuf>() {
        Ok(p) => (io::read_mapping(&p).map_err(crate::file_err)?, p),
        Err(_) => (
            mapping_of(mapping.cast::<PyDict>()?)?,
            PathBuf::from("the mapping"),
        ),
    };
    let input = fit_geometry::Input {
        geometry: &file.model,
        mapping: &map,
        source: &source,
    };
    let options = fit_geometry::Options {
        max_condition,
        fixed_moment,
        check_units,
    };
    let out = py
        .detach(|| fit_geometry::refine(&input, &options))
        .map_err(job_err)?;
    if out.check().is_err() {
        let reasons: Vec<String> = out
            .reports
            .iter()
            .map(|r| format!("{}: {}", r.coil, r.message.as_deref().unwrap_or("-")))
            .collect();
        return Err(PyValueError::new_err(format!(
            "no coil of {} could be refined from the mapping: {}",
            geometry.display(),
            reasons.join("; ")
        )));
    }
    let r = &out.reports;
    let d = PyDict::new(py);
    let col = |f: fn(&coilcal::geometry::refine::CoilRefinement) -> f64| {
        array1(py, r.iter().map(f).collect())
    };
    d.set_item(
        "coils",
        r.iter().map(|r| r.coil.clone()).collect::<Vec<_>>(),
    )?;
    d.set_item(
        "status",
        r.iter()
            .map(|r| r.status.as_str().to_string())
            .collect::<Vec<_>>(),
    )?;
    d.set_item(
        "messages",
        r.iter().map(|r| r.message.clone()).collect::<Vec<_>>(),
    )?;
    d.set_item("readings", r.iter().map(|r| r.readings).collect::<Vec<_>>())?;
    d.set_item("shift", col(|r| r.shift))?;
    d.set_item("tilt", col(|r| r.tilt))?;
    d.set_item("moment_change", col(|r| r.moment_change))?;
    d.set_item("sd_shift", col(|r| r.sd[0]))?;
    d.set_item("sd_tilt", col(|r| r.sd[1]))?;
    d.set_item("nrmse_before", col(|r| r.nrmse_before))?;
    d.set_item("nrmse_after", col(|r| r.nrmse_after))?;
    d.set_item("model_error", col(|r| r.model_error))?;
    d.set_item("condition", col(|r| r.condition))?;
    d.set_item("geometry", io::geometry_text(&out.file()))?;
    let (done, poor) = out.counts();
    d.set_item("refined", done)?;
    d.set_item("poor", poor)?;
    d.set_item("describe", out.model.describe())?;
    Ok(d)
}

/// A mapping from the dict of `Mapping`'s fields.
fn mapping_of(d: &Bound<'_, PyDict>) -> PyResult<Mapping> {
    let get = |k: &str| {
        d.get_item(k)?
            .ok_or_else(|| PyValueError::new_err(format!("the mapping has no {k}")))
    };
    let positions: PyReadonlyArray2<f64> = get("positions")?.extract()?;
    let directions: PyReadonlyArray2<f64> = get("directions")?.extract()?;
    let values: PyReadonlyArray2<f64> = get("values")?.extract()?;
    let coils: Vec<String> = get("coils")?.extract()?;
    let placements: Option<Vec<String>> = get("placements")?.extract()?;
    crate::mapping_from(
        &positions.as_array(),
        &directions.as_array(),
        &values.as_array(),
        coils,
        placements,
    )
}
