//! A head-mounted coil array (HALO-like): small loops on a helmet a few centimetres from an OPM array.
//!
//! - **Helmet**: `coils` circular loops (radius 8 mm, 10 turns) centred on a sphere of radius
//!   `helmet_radius` about the origin, at the points of a Fibonacci lattice on the cap z ≥ −0.3 R,
//!   normals pointing inward (to the head). That is the drawing (CAD, [`HaloLab::design`]).
//! - **Build errors**: each coil as built is the drawing moved by `position_error` (m, in a random
//!   direction), tilted by `angle_error` (rad, about a random axis perpendicular to its normal) and its
//!   turns × area off by a Gaussian factor of sd `moment_error` ([`HaloLab::truth`]).
//! - **OPMs**: `sensors` triaxial sensors (one radial and two tangential channels, gains 2.7·10⁹ V/T
//!   ± 5 %) on a Fibonacci lattice of the cap z ≥ 0, each 3–5 cm inside the helmet; their responses
//!   to every coil at 1 A (V/A) with white noise of `opm_noise` T/A times the gain. The nominal geometry
//!   (channels.tsv) is the truth off by `nominal_position_error` and `nominal_angle_error`.
//! - **Mapping**: a triaxial fluxgate at `mapping_placements` random poses inside the ball of radius
//!   `mapping_radius`, noise `mapping_noise` T/A ([`super::lab::triaxial_mapping`]).
//!
//! - **Phantom**: three current dipoles (20 nA·m, tangential) 4–6 cm from the centre of the head,
//!   read by the OPMs with white noise of `phantom_noise` T.
//!
//! All random draws come from seeded ChaCha generators: a run is reproducible bit for bit.

use rand_distr::{Distribution, Normal, Uniform};

use std::path::Path;

use super::lab::{self, CoilSet, TrueChannel};
use coilcal::field::biot_savart::{Dipole, FieldSource, Superposition};
use coilcal::geometry::{Coil, Element, GeometricModel, Pose, Region};
use coilcal::io::{GeometryFile, Outputs};
use coilcal::types::{ChannelInfo, Mapping, Responses};
use coilcal::{Error, Vec3};

/// The parameters of the simulated helmet (module doc).
#[derive(Clone, Debug)]
pub struct HaloConfig {
    /// Number of coils.
    pub coils: usize,
    /// Loop radius (m).
    pub loop_radius: f64,
    /// Turns per loop.
    pub turns: f64,
    /// Radius of the sphere of coil centres (m).
    pub helmet_radius: f64,
    /// Number of triaxial OPMs.
    pub sensors: usize,
    /// Distance of the OPMs inside the helmet (m), drawn uniformly in this range.
    pub sensor_depth: (f64, f64),
    /// Build error: displacement of each coil (m).
    pub position_error: f64,
    /// Build error: tilt of each coil (rad).
    pub angle_error: f64,
    /// Build error: relative sd of each coil's turns × area.
    pub moment_error: f64,
    /// OPM gain (V/T).
    pub gain: f64,
    /// OPM field noise per single-coil response (T per A of coil current).
    pub opm_noise: f64,
    /// Error of the nominal OPM positions in channels.tsv (m).
    pub nominal_position_error: f64,
    /// Error of the nominal OPM axes in channels.tsv (rad).
    pub nominal_angle_error: f64,
    /// Fluxgate placements of the mapping.
    pub mapping_placements: usize,
    /// Radius of the mapped ball about the origin (m).
    pub mapping_radius: f64,
    /// Fluxgate noise (T per A of coil current).
    pub mapping_noise: f64,
    /// OPM field noise of the phantom recordings (T).
    pub phantom_noise: f64,
    /// Seed of every random draw.
    pub seed: u64,
}

impl Default for HaloConfig {
    fn default() -> Self {
        HaloConfig {
            coils: 24,
            loop_radius: 0.008,
            turns: 10.0,
            helmet_radius: 0.12,
            sensors: 16,
            sensor_depth: (0.03, 0.05),
            position_error: 1e-3,
            angle_error: 1f64.to_radians(),
            moment_error: 0.01,
            gain: 2.7e9,
            opm_noise: 5e-10,
            nominal_position_error: 3e-3,
            nominal_angle_error: 3f64.to_radians(),
            mapping_placements: 200,
            mapping_radius: 0.085,
            mapping_noise: 5e-10,
            phantom_noise: 10e-15,
            seed: 12,
        }
    }
}

/// The simulated helmet, its OPMs and their data.
pub struct HaloLab {
    /// The parameters.
    pub config: HaloConfig,
    /// The coils as drawn (CAD).
    pub design: GeometricModel,
    /// The coils as built (the truth).
    pub truth: GeometricModel,
    /// Per coil, the build error: the pose of the built coil relative to the drawing.
    pub build_errors: Vec<Pose>,
    /// The OPM channels' true geometry.
    pub channels: Vec<TrueChannel>,
    /// Their nominal geometry and sensors (channels.tsv).
    pub channel_infos: Vec<ChannelInfo>,
    /// Their responses to every coil at 1 A (V/A), with standard errors.
    pub responses: Responses,
    /// The fluxgate mapping inside the helmet (T/A).
    pub mapping: Mapping,
    /// The phantom's dipoles: (name, position m, moment A·m).
    pub phantom: Vec<(String, Vec3, Vec3)>,
}

/// `n` points of a Fibonacci lattice on the unit sphere's cap z ≥ `zmin`.
fn fibonacci_cap(n: usize, zmin: f64) -> Vec<Vec3> {
    let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
    (0..n)
        .map(|i| {
            let z = 1.0 - (1.0 - zmin) * (i as f64 + 0.5) / n as f64;
            let r = (1.0 - z * z).max(0.0).sqrt();
            let phi = golden * i as f64;
            Vec3::new(r * phi.cos(), r * phi.sin(), z)
        })
        .collect()
}

/// Two unit vectors perpendicular to the unit `n` and to each other.
fn tangents(n: &Vec3) -> (Vec3, Vec3) {
    let a = if n.x.abs() < 0.9 {
        Vec3::x()
    } else {
        Vec3::y()
    };
    let u = a.cross(n).normalize();
    (u, n.cross(&u))
}

impl HaloLab {
    /// Builds the lab of `config`.
    pub fn new(config: HaloConfig) -> Result<Self, Error> {
        if config.coils == 0 || config.sensors == 0 {
            return Err(Error::InvalidOption(
                "the halo preset needs at least one coil and one sensor".into(),
            ));
        }
        let mut rng = lab::rng(config.seed);
        let unit = Normal::new(0.0, 1.0).expect("valid normal");
        let region = Region {
            centre: Vec3::zeros(),
            radius: config.helmet_radius,
        };
        let mut drawn = Vec::new();
        let mut built = Vec::new();
        let mut build_errors = Vec::new();
        for (c, dir) in fibonacci_cap(config.coils, -0.3).iter().enumerate() {
            let coil = Coil::new(
                &format!("h{:02}", c + 1),
                vec![Element::Loop {
                    centre: dir * config.helmet_radius,
                    normal: -dir,
                    radius: config.loop_radius,
                    turns: config.turns,
                }],
            )?;
            let random_unit = |rng: &mut rand_chacha::ChaCha8Rng| {
                Vec3::new(unit.sample(rng), unit.sample(rng), unit.sample(rng)).normalize()
            };
            let shift = random_unit(&mut rng) * config.position_error;
            let (u, v) = tangents(dir);
            let phi = Uniform::new(0.0, std::f64::consts::TAU)
                .expect("valid range")
                .sample(&mut rng);
            let tilt = (u * phi.cos() + v * phi.sin()) * config.angle_error;
            let pose = Pose {
                translation: shift,
                rotation: tilt,
                scale: 1.0 + config.moment_error * unit.sample(&mut rng),
            };
            built.push(coil.posed(&pose));
            drawn.push(coil);
            build_errors.push(pose);
        }
        let design = GeometricModel::new(drawn, Some(region))?;
        let truth = GeometricModel::new(built, Some(region))?;
        let uniform = Uniform::new(0.0, 1.0).expect("valid range");
        let mut channels = Vec::new();
        for (s, dir) in fibonacci_cap(config.sensors, 0.0).iter().enumerate() {
            let depth = config.sensor_depth.0
                + (config.sensor_depth.1 - config.sensor_depth.0) * uniform.sample(&mut rng);
            let position = dir * (config.helmet_radius - depth);
            let (u, v) = tangents(dir);
            for (k, axis) in [*dir, u, v].iter().enumerate() {
                channels.push(TrueChannel {
                    name: format!("opm{:02}_{}", s + 1, ["z", "x", "y"][k]),
                    sensor: format!("opm{:02}", s + 1),
                    position,
                    axis: *axis,
                    gain: config.gain * (1.0 + 0.05 * (2.0 * uniform.sample(&mut rng) - 1.0)),
                });
            }
        }
        let coil_set = coil_set(&truth);
        let noise = config.opm_noise * config.gain;
        let responses = lab::responses(&coil_set, None, &channels, noise, noise, config.seed + 1);
        let mut channel_infos = lab::channel_infos(&channels, 0.0, 0.0, config.seed + 2);
        // One nominal position per sensor (the helmet slot), off by the slot's error.
        let mut slot_rng = lab::rng(config.seed + 3);
        let mut offsets: std::collections::HashMap<String, (Vec3, Vec3)> = Default::default();
        for (info, ch) in channel_infos.iter_mut().zip(&channels) {
            let (dp, da) = *offsets.entry(ch.sensor.clone()).or_insert_with(|| {
                let mut g = || unit.sample(&mut slot_rng);
                (
                    Vec3::new(g(), g(), g()) * (config.nominal_position_error / 3f64.sqrt()),
                    Vec3::new(g(), g(), g()) * (config.nominal_angle_error / 3f64.sqrt()),
                )
            });
            info.nominal_position = Some(ch.position + dp);
            info.nominal_axis = Some((ch.axis + da.cross(&ch.axis)).normalize());
        }
        let mapping = lab::triaxial_mapping(
            &coil_set,
            config.mapping_placements,
            &Vec3::zeros(),
            config.mapping_radius,
            config.mapping_noise,
            config.seed + 4,
        );
        let phantom = [(0.04, 0.3, 0.5), (0.05, 1.2, 2.4), (0.06, 0.9, 4.2)]
            .iter()
            .enumerate()
            .map(|(i, &(r, theta, phi)): (usize, &(f64, f64, f64))| {
                let dir = Vec3::new(
                    theta.sin() * phi.cos(),
                    theta.sin() * phi.sin(),
                    theta.cos(),
                );
                let (u, _) = tangents(&dir);
                (format!("dip{}", i + 1), dir * r, u * 20e-9)
            })
            .collect();
        Ok(HaloLab {
            phantom,
            config,
            design,
            truth,
            build_errors,
            channels,
            channel_infos,
            responses,
            mapping,
        })
    }
}

impl HaloLab {
    /// The phantom recordings: (channels, sources, values V per channel and source).
    pub fn phantom_values(&self) -> (Vec<String>, Vec<String>, Vec<Vec<f64>>) {
        let mut rng = lab::rng(self.config.seed + 5);
        let noise = Normal::new(0.0, self.config.phantom_noise).expect("valid sd");
        let values = self
            .channels
            .iter()
            .map(|ch| {
                self.phantom
                    .iter()
                    .map(|(_, p, m)| {
                        ch.gain
                            * (ch.axis.dot(&Dipole::new(*p, *m).field(&ch.position))
                                + noise.sample(&mut rng))
                    })
                    .collect()
            })
            .collect();
        (
            self.channels.iter().map(|c| c.name.clone()).collect(),
            self.phantom.iter().map(|d| d.0.clone()).collect(),
            values,
        )
    }

    /// Stages the dataset into `dir` (which must exist) in `tx`: `geometry.json` (the drawing),
    /// `geometry_true.json` (as built), `mapping.tsv`, `responses.tsv` (+`_sd`), `channels.tsv`
    /// (sensors and nominal geometry), `truth.tsv`, `phantom.tsv`, `phantom_truth.tsv`.
    ///
    /// # Errors
    /// [`Error::File`] if a file cannot be staged.
    pub fn stage_dataset(&self, tx: &mut Outputs, dir: &Path) -> Result<(), Error> {
        let geometry = |m: &GeometricModel| GeometryFile {
            model: m.clone(),
            fit: Vec::new(),
        };
        tx.stage_geometry(&dir.join("geometry.json"), &geometry(&self.design))?;
        tx.stage_geometry(&dir.join("geometry_true.json"), &geometry(&self.truth))?;
        tx.stage_mapping(&dir.join("mapping.tsv"), &self.mapping)?;
        tx.stage_responses(&dir.join("responses.tsv"), &self.responses)?;
        tx.stage_channels(&dir.join("channels.tsv"), &self.channel_infos)?;
        tx.stage_calibration(
            &dir.join("truth.tsv"),
            &super::paper::truth_rows(&self.channels),
        )?;
        let (channels, sources, values) = self.phantom_values();
        super::paper::stage_phantom_values(
            tx,
            &dir.join("phantom.tsv"),
            channels,
            sources,
            &values,
        )?;
        super::paper::stage_dipole_table(tx, &dir.join("phantom_truth.tsv"), &self.phantom)?;
        Ok(())
    }
}

/// The coils of a geometric model as a simulator coil set (1 A each).
pub fn coil_set(model: &GeometricModel) -> CoilSet {
    CoilSet {
        names: model.coils.iter().map(|c| c.name.clone()).collect(),
        coils: model
            .coils
            .iter()
            .map(|c| Superposition::new().with(c.clone()))
            .collect(),
    }
}
