//! A family of simulated labs that no constant of the library is tuned on: random coil sets (circular
//! and rectangular loops of random sizes, distances and tilts; 9 to 14 coils), a triaxial reference
//! probe of random element spacing mapped on a jittered grid or at random in a ball of random size,
//! the probe's true poses off its nominal ones by a chosen placement error, and fluxgate (3-axis) or
//! OPM (2-axis, on a shell) arrays inside the mapped volume. Every draw is seeded.
//!
//! Shared by `examples/independent_labs` (the sweep) and the integration test `independent_labs`.

#![allow(dead_code)]

use coilcal::calibrate::selfcal::{self, SelfCalParams, SelfCalibration, SelfStart};
use coilcal::calibrate::{self, CalibrateParams, ChannelResult, Status};
use coilcal::currents::{self, CurrentsParams};
use coilcal::field::biot_savart::{CircularLoop, Polyline, Superposition};
use coilcal::model::refine::{self, RefineParams};
use coilcal::model::{self, FitParams, Model};
use coilcal::types::{Excitations, Mapping, Responses};
use coilcal::{Mat3, Vec3};
use coilcal_sim::lab::{self, CoilSet, TrueChannel};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// The sensor array of a lab.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Array {
    /// Triaxial sensors anywhere in the volume.
    Fluxgate,
    /// Dual-axis sensors (radial and one tangential axis) on a shell.
    Opm,
}

/// One lab's settings.
#[derive(Clone, Copy, Debug)]
pub struct Case {
    pub seed: u64,
    pub array: Array,
    /// Placement error of the reference probe: sd per axis of translation (m) and rotation (rad).
    pub placement: (f64, f64),
    /// Responses' noise relative to their typical size.
    pub noise: f64,
}

/// A unit vector drawn uniformly on the sphere.
fn direction(rng: &mut ChaCha8Rng) -> Vec3 {
    loop {
        let v = Vec3::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        );
        let n = v.norm();
        if n > 0.1 && n <= 1.0 {
            return v / n;
        }
    }
}

fn gaussian3(rng: &mut ChaCha8Rng, sd: f64) -> Vec3 {
    use rand_distr::{Distribution, Normal};
    let n = Normal::new(0.0, sd).unwrap();
    Vec3::new(n.sample(rng), n.sample(rng), n.sample(rng))
}

/// A small rotation by the rotation vector `w`.
fn rotation(w: &Vec3) -> Mat3 {
    *nalgebra::Rotation3::new(*w).matrix()
}

/// A random coil set about the origin: 9 to 14 loops at 0.28–0.55 m, radius or half-side 0.06–0.22 m,
/// normals within ~40° of the radial direction.
pub fn coil_set(rng: &mut ChaCha8Rng) -> CoilSet {
    let n = rng.random_range(9..=14);
    let mut names = Vec::new();
    let mut coils = Vec::new();
    for c in 0..n {
        let u = direction(rng);
        let d = rng.random_range(0.28..0.55);
        let normal = (u + direction(rng) * rng.random_range(0.0..0.7)).normalize();
        let size = rng.random_range(0.06..0.22);
        let centre = u * d;
        let source = if c % 2 == 0 {
            Superposition::new().with(CircularLoop::new(centre, normal, size, 1.0).unwrap())
        } else {
            let a = normal.cross(&direction(rng)).normalize();
            let b = normal.cross(&a);
            let aspect = rng.random_range(0.5..1.5);
            Superposition::new().with(
                Polyline::rectangle(centre, a, b, 2.0 * size, 2.0 * size * aspect, 1.0).unwrap(),
            )
        };
        names.push(format!("k{:02}", c + 1));
        coils.push(source);
    }
    CoilSet { names, coils }
}

/// A mapping: a triaxial probe (elements `spacing` apart along its own axis `along`) at 40–90
/// placements within `radius`, on a jittered grid or at random; the readings are taken at the true
/// poses (nominal ones off by `placement`) with white noise `noise` (T/A), and recorded at the nominal.
pub fn mapping(
    coils: &CoilSet,
    rng: &mut ChaCha8Rng,
    radius: f64,
    placement: (f64, f64),
    noise: f64,
) -> Mapping {
    let spacing = rng.random_range(0.008..0.025);
    let along = rng.random_range(0..3usize);
    let count = rng.random_range(40..=90usize);
    let grid = rng.random_bool(0.5);
    let inner = radius - spacing;
    let mut centres = Vec::new();
    if grid {
        // A cubic grid of step h fitted to `count` points in the ball, jittered by h/4.
        let h = inner * (4.19 / count as f64).cbrt();
        let k = (inner / h).ceil() as i32;
        for i in -k..=k {
            for j in -k..=k {
                for l in -k..=k {
                    let p = Vec3::new(i as f64, j as f64, l as f64) * h + gaussian3(rng, h / 4.0);
                    if p.norm() <= inner {
                        centres.push(p);
                    }
                }
            }
        }
    } else {
        while centres.len() < count {
            let v = direction(rng) * rng.random_range(0.0f64..1.0).cbrt() * inner;
            centres.push(v);
        }
    }
    let mut m = Mapping {
        positions: vec![],
        axes: vec![],
        placements: Some(vec![]),
        coils: coils.names.clone(),
        values: vec![],
    };
    use rand_distr::{Distribution, Normal};
    let white = Normal::new(0.0, noise).unwrap();
    for (p, c) in centres.iter().enumerate() {
        let rot = lab::random_rotation(rng);
        let dt = gaussian3(rng, placement.0);
        let dr = rotation(&gaussian3(rng, placement.1));
        for e in 0..3 {
            let offset: Vec3 = rot.column(along) * (spacing * (e as f64 - 1.0));
            let n: Vec3 = rot.column(e).into();
            let x = c + offset;
            let (xt, nt) = (c + dt + dr * offset, dr * n);
            m.positions.push(x);
            m.axes.push(n);
            m.placements
                .as_mut()
                .unwrap()
                .push(format!("p{:03}", p + 1));
            m.values.push(
                (0..coils.names.len())
                    .map(|k| coils.field(k, &xt).dot(&nt) + white.sample(rng))
                    .collect(),
            );
        }
    }
    m
}

/// The true channels: fluxgates (3 orthogonal axes per sensor) anywhere within 0.8 `radius`, or OPMs
/// (a radial and a tangential axis) on a shell at 0.55–0.85 `radius`; gains ±5 % about `gain`.
pub fn channels(array: Array, rng: &mut ChaCha8Rng, radius: f64, gain: f64) -> Vec<TrueChannel> {
    let mut out = Vec::new();
    let (sensors, per) = match array {
        Array::Fluxgate => (rng.random_range(8..=14), 3),
        Array::Opm => (rng.random_range(16..=26), 2),
    };
    let shell = rng.random_range(0.55..0.85) * radius;
    for s in 0..sensors {
        let (pos, axes): (Vec3, Vec<Vec3>) = match array {
            Array::Fluxgate => {
                let p = direction(rng) * rng.random_range(0.0f64..1.0).cbrt() * 0.8 * radius;
                let r = lab::random_rotation(rng);
                (p, (0..3).map(|i| r.column(i).into()).collect())
            }
            Array::Opm => {
                let u = direction(rng);
                let u = Vec3::new(u.x, u.y, u.z.abs());
                let t = u.cross(&direction(rng)).normalize();
                (u * shell, vec![u, t])
            }
        };
        for (a, axis) in axes.iter().enumerate().take(per) {
            out.push(TrueChannel {
                name: format!("s{:02}{}", s + 1, ["x", "y", "z"][a]),
                sensor: format!("s{:02}", s + 1),
                position: pos,
                axis: *axis,
                gain: gain * (1.0 + 0.05 * rng.random_range(-1.0..1.0)),
            });
        }
    }
    out
}

/// A lab: its coils, nominal mapping, array and responses (with standard errors).
pub struct Lab {
    pub coils: CoilSet,
    pub mapping: Mapping,
    pub truth: Vec<TrueChannel>,
    pub radius: f64,
}

pub fn lab(case: &Case) -> Lab {
    // One stream for the coils and the mapping, so that both arrays and every noise level of a seed
    // share them; another for the array.
    let mut rng = lab::rng(0x1d3a_0000 + case.seed);
    let coils = coil_set(&mut rng);
    let radius = rng.random_range(0.08..0.12);
    // Mapping noise: 1e-4 of a typical coil field at the centre.
    let typical = (0..coils.names.len())
        .map(|c| coils.field(c, &Vec3::zeros()).norm_squared())
        .sum::<f64>()
        .sqrt()
        / (coils.names.len() as f64).sqrt();
    let mapping = mapping(&coils, &mut rng, radius, case.placement, 1e-4 * typical);
    let mut rng = lab::rng(0x1d3b_0000 + case.seed * 2 + u64::from(case.array == Array::Opm));
    let gain = match case.array {
        Array::Fluxgate => 1e5,
        Array::Opm => 2.7e9,
    };
    let truth = channels(case.array, &mut rng, radius, gain);
    Lab {
        coils,
        mapping,
        truth,
        radius,
    }
}

/// The Eq. 7 designs of the 3 homogeneous and 5 gradient fields at `peak` (T).
pub fn design(model: &Model, positions: &[Vec3], peak: f64) -> Excitations {
    currents::design(
        model,
        positions,
        &CurrentsParams {
            components: currents::parse_components("l1,l2", model.lmax()).unwrap(),
            peak,
            max_current: None,
        },
    )
    .unwrap()
    .excitations(&model.coils, 1.0)
}

/// The responses of the lab's array to every coil and to `exc`, with noise `noise` relative to the
/// typical single-coil response and to the excitations' peak response.
pub fn responses(l: &Lab, exc: &Excitations, peak: f64, noise: f64, seed: u64) -> Responses {
    let gain = l.truth[0].gain;
    let typical = (0..l.coils.names.len())
        .flat_map(|c| l.truth.iter().map(move |t| (c, t)))
        .map(|(c, t)| l.coils.field(c, &t.position).dot(&t.axis).powi(2))
        .sum::<f64>()
        / (l.coils.names.len() * l.truth.len()) as f64;
    lab::responses(
        &l.coils,
        Some(exc),
        &l.truth,
        noise * gain * typical.sqrt(),
        noise * gain * peak,
        seed,
    )
}

/// Pooled and per-channel error/sd.
#[derive(Default, Debug, Clone, Copy)]
pub struct Tally {
    pub n: usize,
    pub not_ok: usize,
    /// Σ (e/sd)² per quantity: position (per axis), angle, gain.
    pub z2: [f64; 3],
}

impl Tally {
    pub fn add(&mut self, results: &[ChannelResult], truth: &[TrueChannel]) {
        for (r, t) in results.iter().zip(truth) {
            assert_eq!(r.channel, t.name);
            if r.status != Status::Ok {
                self.not_ok += 1;
                continue;
            }
            self.n += 1;
            let e_pos = (r.position - t.position).norm_squared() / 3.0;
            let e_ang = r.axis().dot(&t.axis).clamp(-1.0, 1.0).acos().powi(2);
            let e_gain = ((r.gain() - t.gain) / t.gain).powi(2);
            self.z2[0] += e_pos / (r.sd_pos * r.sd_pos);
            self.z2[1] += e_ang / (r.sd_angle * r.sd_angle);
            self.z2[2] += e_gain / (r.sd_gain * r.sd_gain);
        }
    }

    /// RMS of error / sd: position (per axis), angle, gain.
    pub fn ratios(&self) -> [f64; 3] {
        self.z2.map(|z| (z / self.n.max(1) as f64).sqrt())
    }

    pub fn merge(&mut self, o: &Tally) {
        self.n += o.n;
        self.not_ok += o.not_ok;
        for i in 0..3 {
            self.z2[i] += o.z2[i];
        }
    }
}

/// One lab's model (plain or refined) and, when refined, the frame's scale and pose sd.
pub type Frame = ((f64, Vec3), ([f64; 2], Vec3));

pub fn models(l: &Lab, refined: bool) -> (Model, Option<Frame>) {
    if refined {
        let (m, _, _, report) = refine::refine(
            &l.mapping,
            &RefineParams {
                folds: 0,
                ..Default::default()
            },
        )
        .unwrap();
        let frame = (
            (report.scale_sd, report.scale_centre),
            (report.frame_sd, report.frame_centre),
        );
        (m, Some(frame))
    } else {
        let (m, _) = model::fit(
            &l.mapping,
            &FitParams {
                lmax: 5,
                origin: None,
            },
        )
        .unwrap();
        (m, None)
    }
}

/// The calibration of `responses` with `model` (every response's fit), the refined frame's scale and
/// pose sd added (not the pose's with `NO_FRAME_POSE` set: the library before it had them).
pub fn run(
    model: &Model,
    frame: Option<Frame>,
    responses: &Responses,
    exc: &Excitations,
    l: &Lab,
    seed: u64,
) -> Vec<ChannelResult> {
    let info = lab::channel_infos(&l.truth, 1e-3, 0.03, seed);
    let a = calibrate::assemble(model, responses, Some(exc), Some(&info)).unwrap();
    let mut res = calibrate::calibrate(
        model,
        &a.excitations,
        &a.channels,
        &CalibrateParams {
            final_fit: calibrate::FinalFit::AllResponses,
            ..Default::default()
        },
    );
    if let Some(((sd, centre), (pose_sd, pose_centre))) = frame {
        calibrate::add_frame_scale(&mut res, sd, &centre);
        if std::env::var("NO_FRAME_POSE").is_err() {
            calibrate::add_frame_pose(&mut res, pose_sd, &pose_centre);
        }
    }
    res
}

/// Tallies of one lab with known and unknown noise.
pub fn measure(case: &Case, refined: bool) -> [Tally; 2] {
    let l = lab(case);
    let (model, frame) = models(&l, refined);
    measure_with(case, &l, &model, frame)
}

/// Tallies of lab `l` calibrated with `model` (and `frame`, [`run`]), known and unknown noise.
pub fn measure_with(case: &Case, l: &Lab, model: &Model, frame: Option<Frame>) -> [Tally; 2] {
    let peak = 10e-9;
    let exc = design(model, &l.mapping.positions, peak);
    let r = responses(l, &exc, peak, case.noise, case.seed + 77);
    let mut t = [Tally::default(); 2];
    t[0].add(&run(model, frame, &r, &exc, l, case.seed), &l.truth);
    let mut stripped = r;
    stripped.sd = None;
    t[1].add(&run(model, frame, &stripped, &exc, l, case.seed), &l.truth);
    t
}

/// Lab `l`'s responses (its coils and the l = 1, 2 designs of `model`, or with `single` its coils
/// alone), calibrated with `model`, and self-calibrated from `model` as start and information at
/// its degree, with the sensors of `cells` reference cells (spread over the array) at their truth:
/// the calibration, the self-calibration (or why it failed) and the free channels.
pub fn self_calibration(
    case: &Case,
    l: &Lab,
    model: &Model,
    cells: usize,
    single: bool,
) -> (
    Vec<ChannelResult>,
    Result<SelfCalibration, coilcal::Error>,
    Vec<usize>,
) {
    let peak = 10e-9;
    let exc = design(model, &l.mapping.positions, peak);
    let mut r = responses(l, &exc, peak, case.noise, case.seed + 77);
    if single {
        let keep: Vec<usize> = (0..r.excitations.len())
            .filter(|&e| model.coils.contains(&r.excitations[e]))
            .collect();
        let pick = |rows: &Vec<Vec<Option<f64>>>| -> Vec<Vec<Option<f64>>> {
            rows.iter()
                .map(|row| keep.iter().map(|&e| row[e]).collect())
                .collect()
        };
        r = Responses {
            channels: r.channels.clone(),
            excitations: keep.iter().map(|&e| r.excitations[e].clone()).collect(),
            values: pick(&r.values),
            sd: r.sd.as_ref().map(pick),
        };
    }
    let info = lab::sensor_infos(&l.truth);
    let a = calibrate::assemble(model, &r, (!single).then_some(&exc), Some(&info)).unwrap();
    let mapped = calibrate::calibrate(
        model,
        &a.excitations,
        &a.channels,
        &CalibrateParams::default(),
    );
    let (references, free) = lab::reference_cells(&l.truth, cells);
    let out = selfcal::self_calibrate(
        &model.coils,
        &a.excitations,
        &a.channels,
        &references,
        SelfStart::Prior(model),
        &SelfCalParams {
            lmax: model.lmax(),
            ..Default::default()
        },
    );
    (mapped, out, free)
}
