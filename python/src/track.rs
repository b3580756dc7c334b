//! The binding of the tracking job (`coilcal::jobs::track`): a recording in memory, every window's
//! estimate returned as arrays.

use numpy::ndarray::{Array2, Array3};
use numpy::{IntoPyArray, PyReadonlyArray2};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use coilcal::jobs::track::{self, Options};
use coilcal::track::{Prior, Update};

use crate::more::{recording_of, DriveTuple};
use crate::{job_err, rows_of, word, PyModel};

/// Every window's estimate, channels in the tracked order.
#[derive(Default)]
struct Trace {
    time: Vec<f64>,
    position: Vec<f64>,
    axis: Vec<f64>,
    gain: Vec<f64>,
    sd_pos: Vec<f64>,
    rel_residual: Vec<f64>,
    misfit: Vec<f64>,
    noise_ratio: Vec<f64>,
    status: Vec<Vec<String>>,
    reason: Vec<Vec<String>>,
    head: Vec<[f64; 7]>,
}

impl Trace {
    fn add(
        &mut self,
        step: &coilcal::track::Step,
        head: Option<&coilcal::track::HeadPosition>,
        coils: &[String],
    ) {
        self.time.push(step.time);
        for c in &step.channels {
            let g = c.gain_vector.norm();
            self.position.extend(c.position.iter());
            self.axis.extend((c.gain_vector / g).iter());
            self.gain.push(g);
            self.sd_pos.push(c.sd_pos);
            self.rel_residual.push(c.rel_residual);
            self.misfit.push(c.misfit);
            self.noise_ratio.push(c.noise_ratio);
        }
        self.status.push(
            step.channels
                .iter()
                .map(|c| c.status.as_str().to_string())
                .collect(),
        );
        self.reason.push(
            step.channels
                .iter()
                .map(|c| {
                    c.flag
                        .map_or_else(|| "-".to_string(), |f| f.describe(coils))
                })
                .collect(),
        );
        self.head.push(match head {
            Some(h) => [
                h.translation.x,
                h.translation.y,
                h.translation.z,
                h.rotation.x,
                h.rotation.y,
                h.rotation.z,
                h.rms,
            ],
            None => [f64::NAN; 7],
        });
    }
}

/// A frequency-response table's columns: channel names, cut-offs (Hz; NaN or inf for an instant
/// sensor) and latencies (s).
type ResponseColumns = (Vec<String>, Vec<f64>, Vec<f64>);

/// The first-order responses of `columns`, each checked.
fn first_orders(
    (names, cutoffs, latencies): ResponseColumns,
) -> PyResult<Vec<(String, coilcal::types::FirstOrderResponse)>> {
    if cutoffs.len() != names.len() || latencies.len() != names.len() {
        return Err(pyo3::exceptions::PyValueError::new_err(format!(
            "frequency_response has {} channels, {} cut-offs and {} latencies; give one of each per channel",
            names.len(),
            cutoffs.len(),
            latencies.len()
        )));
    }
    names
        .into_iter()
        .zip(cutoffs.into_iter().zip(latencies))
        .map(|(name, (cutoff, latency))| {
            let cutoff = if cutoff.is_nan() { f64::INFINITY } else { cutoff };
            if cutoff <= 0.0 || !(latency.is_finite() && latency >= 0.0) {
                return Err(pyo3::exceptions::PyValueError::new_err(format!(
                    "frequency_response of {name}: the cut-off must be above 0 (Hz, NaN for an instant \
                     sensor) and the latency ≥ 0 (s), got {cutoff} and {latency}"
                )));
            }
            Ok((name, coilcal::types::FirstOrderResponse { cutoff, latency }))
        })
        .collect()
}

/// `NAME_frequency_response.tsv`'s channels, cut-offs (NaN for an instant sensor) and latencies.
#[pyfunction]
pub(crate) fn read_frequency_response(path: std::path::PathBuf) -> PyResult<ResponseColumns> {
    let rows = coilcal::io::read_frequency_response(&path).map_err(crate::file_err)?;
    Ok((
        rows.iter().map(|r| r.0.clone()).collect(),
        rows.iter()
            .map(|r| {
                if r.1.cutoff.is_finite() {
                    r.1.cutoff
                } else {
                    f64::NAN
                }
            })
            .collect(),
        rows.iter().map(|r| r.1.latency).collect(),
    ))
}

#[pyfunction]
#[pyo3(name = "track", signature = (model, calibration, data, sfreq, channels, schedule, window, step, update, prior, process_noise, axis_noise, false_alarm, line_frequency, harmonics, rigid, frequency_response=None))]
#[allow(clippy::too_many_arguments)]
pub(crate) fn track_py<'py>(
    py: Python<'py>,
    model: &PyModel,
    calibration: &Bound<'py, PyAny>,
    data: PyReadonlyArray2<'py, f64>,
    sfreq: f64,
    channels: Vec<String>,
    schedule: Vec<DriveTuple>,
    window: f64,
    step: f64,
    update: &str,
    prior: &str,
    process_noise: f64,
    axis_noise: f64,
    false_alarm: f64,
    line_frequency: Option<f64>,
    harmonics: usize,
    rigid: bool,
    frequency_response: Option<ResponseColumns>,
) -> PyResult<Bound<'py, PyDict>> {
    let sensor_responses = match frequency_response {
        None => Vec::new(),
        Some(columns) => first_orders(columns)?,
    };
    let options = Options {
        window,
        step,
        update: word::<Update>("update", update)?,
        prior: word::<Prior>("prior", prior)?,
        process_noise,
        axis_noise,
        false_alarm,
        line_frequency,
        harmonics,
        rigid,
        sensor_responses,
    };
    let rows = rows_of(calibration)?;
    let recording = recording_of(data, sfreq, channels, schedule)?;
    let mut trace = Trace::default();
    let mut tracked: Vec<String> = Vec::new();
    let outcome = py
        .detach(|| {
            let coils: Vec<String> = recording
                .excitations
                .iter()
                .map(|d| d.name.clone())
                .collect();
            track::run(
                &model.model,
                &rows,
                &recording,
                &options,
                |s, tracker, head| {
                    if tracked.is_empty() {
                        tracked = tracker.channels().iter().map(|c| c.name.clone()).collect();
                    }
                    trace.add(s, head, &coils);
                },
            )
        })
        .map_err(job_err)?;
    let (n, c) = (trace.time.len(), tracked.len());
    let d = PyDict::new(py);
    let cube =
        |v: Vec<f64>| Array3::from_shape_vec((n, c, 3), v).expect("3 per channel and window");
    let plane = |v: Vec<f64>| Array2::from_shape_vec((n, c), v).expect("1 per channel and window");
    d.set_item("channels", tracked)?;
    d.set_item("time", trace.time.into_pyarray(py))?;
    d.set_item("positions", cube(trace.position).into_pyarray(py))?;
    d.set_item("orientations", cube(trace.axis).into_pyarray(py))?;
    d.set_item("gains", plane(trace.gain).into_pyarray(py))?;
    d.set_item("sd_pos", plane(trace.sd_pos).into_pyarray(py))?;
    d.set_item("rel_residual", plane(trace.rel_residual).into_pyarray(py))?;
    d.set_item("misfit", plane(trace.misfit).into_pyarray(py))?;
    d.set_item("noise_ratio", plane(trace.noise_ratio).into_pyarray(py))?;
    d.set_item("status", trace.status)?;
    d.set_item("reason", trace.reason)?;
    if rigid {
        let head = Array2::from_shape_fn((n, 7), |(i, j)| trace.head[i][j]);
        d.set_item("head", head.into_pyarray(py))?;
    }
    d.set_item(
        "warnings",
        outcome
            .warnings
            .iter()
            .map(|w| w.to_string())
            .collect::<Vec<_>>(),
    )?;
    d.set_item("ok", outcome.tally.ok)?;
    d.set_item("updates", outcome.tally.total)?;
    Ok(d)
}
