//! Fixtures of the unit tests: a synthetic coil model, channels of known geometry and their exact
//! responses, made as `coilcal_sim::lab` makes them (the same generators, so the same numbers for
//! the same seeds) but without the simulator, a crate above the library.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use super::{Channel, Excitation, Response};
use crate::currents::{self, CurrentsParams};
use crate::field::CoilField;
use crate::model::Model;
use crate::vsh;
use crate::{Error, Mat3, Vec3};

/// A channel with known geometry.
#[derive(Clone, Debug)]
pub(crate) struct TrueChannel {
    /// Channel name.
    pub(crate) name: String,
    /// Sensor name (channels of one sensor share the position).
    pub(crate) sensor: String,
    /// Position (m).
    pub(crate) position: Vec3,
    /// Unit sensitive axis.
    pub(crate) axis: Vec3,
    /// Gain (V/T).
    pub(crate) gain: f64,
}

/// A seeded random generator for the simulations.
pub(crate) fn rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

fn gaussian(sd: f64) -> Normal<f64> {
    Normal::new(0.0, sd.max(0.0)).expect("finite non-negative sd")
}

/// A random rotation (uniform quaternion).
fn random_rotation(rng: &mut ChaCha8Rng) -> Mat3 {
    let n = gaussian(1.0);
    let q = nalgebra::Quaternion::new(n.sample(rng), n.sample(rng), n.sample(rng), n.sample(rng));
    *nalgebra::UnitQuaternion::from_quaternion(q)
        .to_rotation_matrix()
        .matrix()
}

/// `n` channels at random positions within `radius` of `centre`, random axes, gains `gain` ± 5 %;
/// with `per_sensor` > 1, consecutive channels share a sensor (and its position) with different axes.
pub(crate) fn random_channels(
    n: usize,
    per_sensor: usize,
    centre: &Vec3,
    radius: f64,
    gain: f64,
    seed: u64,
) -> Vec<TrueChannel> {
    let mut rng = rng(seed);
    let uniform = rand_distr::Uniform::new(-1.0f64, 1.0).expect("valid range");
    let per_sensor = per_sensor.max(1);
    let mut out = Vec::new();
    let mut pos = Vec3::zeros();
    let mut rot = Mat3::identity();
    for i in 0..n {
        if i % per_sensor == 0 {
            pos = loop {
                let v = Vec3::new(
                    uniform.sample(&mut rng),
                    uniform.sample(&mut rng),
                    uniform.sample(&mut rng),
                );
                if v.norm() <= 1.0 {
                    break centre + v * radius;
                }
            };
            rot = random_rotation(&mut rng);
        }
        let axis: Vec3 = rot.column(i % per_sensor % 3).into();
        out.push(TrueChannel {
            name: format!("ch{:04}", i + 1),
            sensor: format!("s{:04}", i / per_sensor + 1),
            position: pos,
            axis,
            gain: gain * (1.0 + 0.05 * uniform.sample(&mut rng)),
        });
    }
    out
}

/// A random but realistic coil model about (0.01, −0.02, 0.03) m with reference radius 0.1 m: `coils`
/// coils named `coil01`…, degrees 1..=`lmax`, each degree's field at the rim ~ 1 µT/A × 0.3^(l−1)
/// (far coils: the spectrum falls with degree). For tests and benchmarks of the calibration.
pub(crate) fn synthetic_model(coils: usize, lmax: usize, seed: u64) -> Result<Model, Error> {
    use rand::Rng;
    let mut rng = rng(seed);
    let radius = 0.1f64;
    let coefficients = nalgebra::DMatrix::from_fn(vsh::n_coeffs(lmax), coils, |k, _| {
        let (l, _) = vsh::degree_order(k);
        // The energy-normalised l = 1 field is ~5e-4 T per unit coefficient.
        let field = 1e-6 * 0.3f64.powi(l as i32 - 1);
        rng.random_range(-1.0..1.0) * field / radius.powi(l as i32 - 1) / 5e-4
    });
    let names = (1..=coils).map(|i| format!("coil{i:02}")).collect();
    Model::new(Vec3::new(0.01, -0.02, 0.03), names, coefficients, radius)
}

/// The excitations of the paper's protocol for `model`: every single coil (1 A), then the 8 designed
/// l ≤ 2 fields (Eq. 7) at `peak` T over the reference sphere.
pub(crate) fn protocol_excitations(model: &Model, peak: f64) -> Result<Vec<Excitation>, Error> {
    let mut out = Excitation::single_coils(model);
    let points = currents::sphere_points(&model.origin, model.reference_radius, 500);
    let components = currents::parse_components("l1,l2", model.lmax())?;
    let report = currents::design(
        model,
        &points,
        &CurrentsParams {
            components,
            peak,
            max_current: None,
        },
    )?;
    out.extend(
        report
            .designs
            .iter()
            .map(|d| Excitation::from_currents(model, &d.name, &d.currents)),
    );
    Ok(out)
}

/// Calibration inputs for `truth` whose responses come from the *model* itself (its exact fields),
/// with white field noise of `noise` T on every response (sd = gain · noise). For tests and
/// benchmarks where the model must be exact.
pub(crate) fn model_channels(
    model: &dyn CoilField,
    excitations: &[Excitation],
    truth: &[TrueChannel],
    noise: f64,
    seed: u64,
) -> Vec<Channel> {
    use rand::Rng;
    let mut rng = rng(seed);
    truth
        .iter()
        .map(|t| Channel {
            name: t.name.clone(),
            sensor: t.sensor.clone(),
            responses: excitations
                .iter()
                .enumerate()
                .map(|(e, x)| {
                    let y = t.gain * model.excitation_field(&x.beta, &t.position).dot(&t.axis);
                    let n: f64 = rng.sample(rand_distr::StandardNormal);
                    Response {
                        excitation: e,
                        value: y + n * noise * t.gain,
                        sd: None,
                    }
                })
                .collect(),
            nominal: None,
            excluded: false,
        })
        .collect()
}

/// The noiseless responses `[channel][coil]` (V/A) of `channels` to every coil of `model`.
pub(crate) fn model_responses(model: &Model, channels: &[TrueChannel]) -> Vec<Vec<f64>> {
    let betas: Vec<Vec<f64>> = (0..model.coils.len())
        .map(|e| model.coefficients.column(e).iter().copied().collect())
        .collect();
    channels
        .iter()
        .map(|c| {
            betas
                .iter()
                .map(|beta| c.gain * model.field(beta, &c.position).dot(&c.axis))
                .collect()
        })
        .collect()
}
