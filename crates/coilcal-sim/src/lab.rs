//! A small simulated lab: a coil set made of Biot–Savart sources, a reference-magnetometer mapping,
//! and the responses of channels whose true geometry is known. Used by the quick-start dataset, the
//! tests and the benchmarks.
//!
//! Noise is white Gaussian with the given standard deviations, from a seeded ChaCha generator, so a
//! run is reproducible bit for bit.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use coilcal::calibrate::Excitation;
use coilcal::currents::{self, CurrentsParams};
use coilcal::field::biot_savart::{CircularLoop, FieldSource, Polyline, Superposition};
use coilcal::model::Model;
use coilcal::types::{ChannelInfo, Excitations, Mapping, Responses};
use coilcal::vsh;
use coilcal::{Error, Mat3, Vec3};

/// Named coils, each a set of sources carrying 1 A.
pub struct CoilSet {
    /// Coil names, in order.
    pub names: Vec<String>,
    /// Per coil, its sources at 1 A.
    pub coils: Vec<Superposition>,
}

impl CoilSet {
    /// The field of coil `c` at 1 A (T).
    pub fn field(&self, c: usize, r: &Vec3) -> Vec3 {
        self.coils[c].field(r)
    }

    /// The field of the given currents (A, one per coil).
    pub fn field_of(&self, currents: &[f64], r: &Vec3) -> Vec3 {
        currents
            .iter()
            .enumerate()
            .map(|(c, i)| self.field(c, r) * *i)
            .sum()
    }

    /// A compact coil set around a volume of ~0.1 m radius at the origin: on each face of a cube of
    /// half-size 0.35 m, a centred square loop (0.4 m side) and a circular loop (0.12 m radius) offset
    /// by 0.15 m in the face, 12 coils in all. Together they make all three homogeneous fields and all
    /// five first-order gradients.
    pub fn demo() -> CoilSet {
        let mut names = Vec::new();
        let mut coils = Vec::new();
        let axes = [Vec3::x(), Vec3::y(), Vec3::z()];
        let half = 0.35;
        for a in 0..3 {
            for sign in [1.0, -1.0] {
                let n = axes[a] * sign;
                let (u, v) = (axes[(a + 1) % 3], axes[(a + 2) % 3]);
                let centre = n * half;
                let face = format!(
                    "{}{}",
                    if sign > 0.0 { "p" } else { "m" },
                    ["x", "y", "z"][a]
                );
                let square =
                    Polyline::rectangle(centre, u, v, 0.4, 0.4, 1.0).expect("valid rectangle");
                names.push(format!("sq_{face}"));
                coils.push(Superposition::new().with(square));
                let offset = if sign > 0.0 { u } else { v } * 0.15;
                let lp = CircularLoop::new(centre + offset, n, 0.12, 1.0).expect("valid loop");
                names.push(format!("lp_{face}"));
                coils.push(Superposition::new().with(lp));
            }
        }
        CoilSet { names, coils }
    }

    /// A three-axis Helmholtz set (6 circular coils of 0.5 m radius, 0.5 m apart): homogeneous fields
    /// and only the two diagonal gradients, so it cannot locate a sensor.
    pub fn helmholtz() -> CoilSet {
        let mut names = Vec::new();
        let mut coils = Vec::new();
        for (a, axis) in [Vec3::x(), Vec3::y(), Vec3::z()].iter().enumerate() {
            for sign in [1.0, -1.0] {
                let lp =
                    CircularLoop::new(axis * (0.25 * sign), *axis, 0.5, 1.0).expect("valid loop");
                names.push(format!(
                    "helm_{}{}",
                    ["x", "y", "z"][a],
                    if sign > 0.0 { "p" } else { "m" }
                ));
                coils.push(Superposition::new().with(lp));
            }
        }
        CoilSet { names, coils }
    }
}

/// A channel with known geometry.
#[derive(Clone, Debug)]
pub struct TrueChannel {
    /// Channel name.
    pub name: String,
    /// Sensor name (channels of one sensor share the position).
    pub sensor: String,
    /// Position (m).
    pub position: Vec3,
    /// Unit sensitive axis.
    pub axis: Vec3,
    /// Gain (V/T).
    pub gain: f64,
}

impl From<&TrueChannel> for coilcal::compare::Record {
    /// A simulated channel's truth (no status: it counts as ok).
    fn from(t: &TrueChannel) -> Self {
        coilcal::compare::Record {
            name: t.name.clone(),
            position: t.position,
            axis: Some(t.axis),
            gain: Some(t.gain),
            status: None,
        }
    }
}

/// A seeded random generator for the simulations.
pub fn rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

fn gaussian(sd: f64) -> Normal<f64> {
    Normal::new(0.0, sd.max(0.0)).expect("finite non-negative sd")
}

/// A random rotation (uniform quaternion).
pub fn random_rotation(rng: &mut ChaCha8Rng) -> Mat3 {
    let n = gaussian(1.0);
    let q = nalgebra::Quaternion::new(n.sample(rng), n.sample(rng), n.sample(rng), n.sample(rng));
    *nalgebra::UnitQuaternion::from_quaternion(q)
        .to_rotation_matrix()
        .matrix()
}

/// A mapping by a triaxial reference magnetometer at `placements` random poses inside a ball of
/// radius `radius` about `centre`: three orthogonal channels 2 cm apart along the sensor's axis (as the
/// paper's fluxgate), field noise `noise` (T per A of coil current).
pub fn triaxial_mapping(
    coils: &CoilSet,
    placements: usize,
    centre: &Vec3,
    radius: f64,
    noise: f64,
    seed: u64,
) -> Mapping {
    let mut rng = rng(seed);
    let uniform = rand_distr::Uniform::new(-1.0f64, 1.0).expect("valid range");
    let noise = gaussian(noise);
    let mut m = Mapping {
        positions: vec![],
        axes: vec![],
        placements: Some(vec![]),
        coils: coils.names.clone(),
        values: vec![],
    };
    for p in 0..placements {
        let pos = loop {
            let v = Vec3::new(
                uniform.sample(&mut rng),
                uniform.sample(&mut rng),
                uniform.sample(&mut rng),
            );
            if v.norm() <= 1.0 {
                break centre + v * (radius - 0.02);
            }
        };
        let rot = random_rotation(&mut rng);
        for ch in 0..3 {
            let r = pos + rot.column(2) * (0.02 * (ch as f64 - 1.0));
            let n: Vec3 = rot.column(ch).into();
            m.positions.push(r);
            m.axes.push(n);
            m.placements
                .as_mut()
                .expect("set above")
                .push(format!("p{:03}", p + 1));
            m.values.push(
                (0..coils.names.len())
                    .map(|c| coils.field(c, &r).dot(&n) + noise.sample(&mut rng))
                    .collect(),
            );
        }
    }
    m
}

/// Responses of `channels` to every single coil (V/A) and to the `excitations` (V), with white noise
/// of standard deviation `noise_single` (V/A) and `noise_excitation` (V), and those standard errors.
pub fn responses(
    coils: &CoilSet,
    excitations: Option<&Excitations>,
    channels: &[TrueChannel],
    noise_single: f64,
    noise_excitation: f64,
    seed: u64,
) -> Responses {
    let mut rng = rng(seed);
    let n_single = coils.names.len();
    let mut names = coils.names.clone();
    let mut patterns: Vec<Vec<f64>> = (0..coils.names.len())
        .map(|c| {
            (0..coils.names.len())
                .map(|j| if j == c { 1.0 } else { 0.0 })
                .collect()
        })
        .collect();
    if let Some(exc) = excitations {
        for (e, name) in exc.names.iter().enumerate() {
            names.push(name.clone());
            let mut currents = vec![0.0; coils.names.len()];
            for (j, coil) in exc.coils.iter().enumerate() {
                if let Some(c) = coils.names.iter().position(|n| n == coil) {
                    currents[c] = exc.currents[e][j];
                }
            }
            patterns.push(currents);
        }
    }
    let sds: Vec<f64> = (0..patterns.len())
        .map(|e| {
            if e < n_single {
                noise_single
            } else {
                noise_excitation
            }
        })
        .collect();
    let values = channels
        .iter()
        .map(|ch| {
            patterns
                .iter()
                .zip(&sds)
                .map(|(i, sd)| {
                    Some(
                        ch.gain * coils.field_of(i, &ch.position).dot(&ch.axis)
                            + gaussian(*sd).sample(&mut rng),
                    )
                })
                .collect()
        })
        .collect();
    let sd = (noise_single > 0.0 && noise_excitation > 0.0)
        .then(|| vec![sds.iter().map(|s| Some(*s)).collect(); channels.len()]);
    Responses {
        channels: channels.iter().map(|c| c.name.clone()).collect(),
        excitations: names,
        values,
        sd,
    }
}

/// `n` channels at random positions within `radius` of `centre`, random axes, gains `gain` ± 5 %;
/// with `per_sensor` > 1, consecutive channels share a sensor (and its position) with different axes.
pub fn random_channels(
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

/// channels.tsv records of `channels`: sensor names and, as the nominal geometry, the truth displaced
/// by `position_error` m and rotated by about `angle_error` rad (seeded).
pub fn channel_infos(
    channels: &[TrueChannel],
    position_error: f64,
    angle_error: f64,
    seed: u64,
) -> Vec<ChannelInfo> {
    let mut rng = rng(seed);
    let n = gaussian(1.0);
    channels
        .iter()
        .map(|c| {
            let dp = Vec3::new(n.sample(&mut rng), n.sample(&mut rng), n.sample(&mut rng))
                * (position_error / 3f64.sqrt());
            let da = Vec3::new(n.sample(&mut rng), n.sample(&mut rng), n.sample(&mut rng))
                * (angle_error / 2f64.sqrt());
            ChannelInfo {
                channel: c.name.clone(),
                sensor: Some(c.sensor.clone()),
                nominal_position: Some(c.position + dp),
                nominal_axis: Some((c.axis + da.cross(&c.axis)).normalize()),
                bad: false,
                session: None,
            }
        })
        .collect()
}

/// A random but realistic coil model about (0.01, −0.02, 0.03) m with reference radius 0.1 m: `coils`
/// coils named `coil01`…, degrees 1..=`lmax`, each degree's field at the rim ~ 1 µT/A × 0.3^(l−1)
/// (far coils: the spectrum falls with degree). For tests and benchmarks of the calibration.
pub fn synthetic_model(coils: usize, lmax: usize, seed: u64) -> Result<Model, Error> {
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
pub fn protocol_excitations(model: &Model, peak: f64) -> Result<Vec<Excitation>, Error> {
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
pub fn model_channels(
    model: &dyn coilcal::field::CoilField,
    excitations: &[Excitation],
    truth: &[TrueChannel],
    noise: f64,
    seed: u64,
) -> Vec<coilcal::calibrate::Channel> {
    use rand::Rng;
    let mut rng = rng(seed);
    truth
        .iter()
        .map(|t| coilcal::calibrate::Channel {
            name: t.name.clone(),
            sensor: t.sensor.clone(),
            responses: excitations
                .iter()
                .enumerate()
                .map(|(e, x)| {
                    let y = t.gain * model.excitation_field(&x.beta, &t.position).dot(&t.axis);
                    let n: f64 = rng.sample(rand_distr::StandardNormal);
                    coilcal::calibrate::Response {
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

/// channels.tsv records that give each channel its sensor and no nominal geometry.
pub fn sensor_infos(channels: &[TrueChannel]) -> Vec<ChannelInfo> {
    channels
        .iter()
        .map(|c| ChannelInfo {
            channel: c.name.clone(),
            sensor: Some(c.sensor.clone()),
            nominal_position: None,
            nominal_axis: None,
            bad: false,
            session: None,
        })
        .collect()
}

/// The channels of `cells` sensors spread over the array ([`spread_indices`] over the sensors in the
/// order they first appear) as self-calibration references at their truth, and the other channels'
/// indices (the free ones).
pub fn reference_cells(
    truth: &[TrueChannel],
    cells: usize,
) -> (
    Vec<Option<coilcal::calibrate::selfcal::Reference>>,
    Vec<usize>,
) {
    let mut sensors: Vec<&str> = Vec::new();
    for t in truth {
        if !sensors.contains(&t.sensor.as_str()) {
            sensors.push(&t.sensor);
        }
    }
    let chosen: Vec<&str> = spread_indices(sensors.len(), cells)
        .into_iter()
        .map(|i| sensors[i])
        .collect();
    let is_ref = |t: &TrueChannel| chosen.contains(&t.sensor.as_str());
    let refs = truth
        .iter()
        .map(|t| {
            is_ref(t).then_some(coilcal::calibrate::selfcal::Reference {
                position: t.position,
                axis: t.axis,
                gain: t.gain,
            })
        })
        .collect();
    let free = (0..truth.len()).filter(|&i| !is_ref(&truth[i])).collect();
    (refs, free)
}

/// `k` of the indices 0..`n`, spread evenly (0, n/k, 2n/k, …): e.g. which sensors of an array to take
/// as references so that they span it.
pub fn spread_indices(n: usize, k: usize) -> Vec<usize> {
    let k = k.min(n);
    (0..k).map(|i| i * n / k.max(1)).collect()
}
