//! Core benchmarks: VSH basis evaluation, one-channel calibration (single-threaded), and a 10,000-channel
//! calibration on the global rayon pool.
//!
//! The set-up follows `tests/calibrate.rs`: a random but realistic 17-coil lmax-5 model, its 17 single-coil
//! excitations plus the 8 designed l ≤ 2 fields (25 responses per channel), and noise-free responses.
//! Every generator is seeded, so each run measures the same work.

use std::hint::black_box;
use std::time::Duration;

use coilcal::calibrate::{self, CalibrateParams, Channel, Excitation, Stage, Status};
use coilcal::model::Model;
use coilcal::vsh::Basis;
use coilcal::{Mat3, Vec3};
use coilcal_sim::lab::{self, TrueChannel};
use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use rand::Rng;

const LMAX: usize = 5;
const POINTS: usize = 1000;
const MANY_CHANNELS: usize = 10_000;

/// The shared synthetic model: 17 coils, lmax 5.
fn synthetic_model(seed: u64) -> Model {
    lab::synthetic_model(17, 5, seed).expect("valid synthetic model")
}

/// Excitations: every coil, plus the 8 designed l ≤ 2 fields at 12.5 nT.
fn excitations(model: &Model) -> Vec<Excitation> {
    lab::protocol_excitations(model, 12.5e-9).expect("designable excitations")
}

/// Noise-free responses of the true channels to every excitation.
fn channels_from(model: &Model, exc: &[Excitation], truth: &[TrueChannel]) -> Vec<Channel> {
    lab::model_channels(model, exc, truth, 0.0, 0)
}

/// `n` fixed pseudo-random points uniformly inside the ball of radius `radius` about the origin.
fn ball_points(n: usize, radius: f64, seed: u64) -> Vec<Vec3> {
    let mut rng = lab::rng(seed);
    let mut out = Vec::with_capacity(n);
    while out.len() < n {
        let v = Vec3::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        );
        if v.norm() <= 1.0 {
            out.push(v * radius);
        }
    }
    out
}

fn bench_vsh(c: &mut Criterion) {
    let basis = Basis::new(LMAX).expect("valid lmax");
    let points = ball_points(POINTS, 0.1, 100);
    let mut w = vec![Vec3::zeros(); basis.len()];
    let mut j = vec![Mat3::zeros(); basis.len()];

    let mut group = c.benchmark_group("vsh");
    group.throughput(Throughput::Elements(POINTS as u64));
    group.measurement_time(Duration::from_secs(4));
    group.bench_function("fields_lmax5", |b| {
        b.iter(|| {
            for p in &points {
                basis.fields(black_box(p), &mut w);
                black_box(&w);
            }
        })
    });
    group.bench_function("fields_and_jacobians_lmax5", |b| {
        b.iter(|| {
            for p in &points {
                basis.fields_and_jacobians(black_box(p), &mut w, &mut j);
                black_box((&w, &j));
            }
        })
    });
    group.finish();
}

fn bench_calibrate(c: &mut Criterion) {
    let model = synthetic_model(1);
    let exc = excitations(&model);
    assert_eq!(exc.len(), 25, "17 coils + 8 designed excitations");
    let full = CalibrateParams::default();
    let first_order = CalibrateParams {
        stage: Stage::FirstOrder,
        ..Default::default()
    };

    // One channel, on a one-thread pool so that rayon adds no cross-thread hand-off.
    let one_truth = lab::random_channels(1, 1, &model.origin, 0.07, 1e5, 2);
    let one = channels_from(&model, &exc, &one_truth);
    let single = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .expect("one-thread pool");
    let check = single.install(|| calibrate::calibrate(&model, &exc, &one, &full));
    assert_eq!(check[0].status, Status::Ok, "{:?}", check[0].message);

    let mut group = c.benchmark_group("calibrate");
    group.throughput(Throughput::Elements(1));
    group.measurement_time(Duration::from_secs(4));
    group.bench_function("one_channel", |b| {
        b.iter(|| {
            single.install(|| {
                calibrate::calibrate(black_box(&model), black_box(&exc), black_box(&one), &full)
            })
        })
    });
    // The same with a model-error term (as every model `coilcal fit-model` writes has): the sandwich
    // covariance and the residual prediction on top of the fit.
    let mut with_error = model.clone();
    let k = with_error.basis().len();
    let nc = with_error.coils.len();
    with_error.error = Some(coilcal::model::ModelError {
        covariance: nalgebra::DMatrix::identity(nc, nc) * 1e-20,
        gram_inverse: nalgebra::DMatrix::identity(k, k) * 1e-6,
        cv_nrmse: vec![0.01; nc],
        point_share: coilcal::model::POINT_ERROR_SHARE,
    });
    group.bench_function("one_channel_model_error", |b| {
        b.iter(|| {
            single.install(|| {
                calibrate::calibrate(
                    black_box(&with_error),
                    black_box(&exc),
                    black_box(&one),
                    &full,
                )
            })
        })
    });
    group.bench_function("one_channel_first_order", |b| {
        b.iter(|| {
            single.install(|| {
                calibrate::calibrate(
                    black_box(&model),
                    black_box(&exc),
                    black_box(&one),
                    &first_order,
                )
            })
        })
    });
    group.finish();

    // 10,000 channels (one sensor each) on the default global pool.
    let many_truth = lab::random_channels(MANY_CHANNELS, 1, &model.origin, 0.07, 1e5, 3);
    let many = channels_from(&model, &exc, &many_truth);
    let mut group = c.benchmark_group("calibrate");
    group.throughput(Throughput::Elements(MANY_CHANNELS as u64));
    group.sample_size(10);
    group.warm_up_time(Duration::from_secs(1));
    group.measurement_time(Duration::from_secs(8));
    group.bench_function("10000_channels", |b| {
        b.iter(|| calibrate::calibrate(black_box(&model), black_box(&exc), black_box(&many), &full))
    });
    group.finish();
}

/// One phantom dipole from the paper lab's 48 OPM channels (true geometry), searched under the
/// array as `coilcal demo` does.
fn bench_dipole(c: &mut Criterion) {
    use coilcal::dipole::{self, DipoleParams, SearchRegion, SensorChannel};
    use coilcal_sim::paper::{PaperConfig, PaperLab};
    let lab = PaperLab::new(&PaperConfig::default()).expect("the paper lab builds");
    let (_, _, data) = lab.phantom();
    let channels: Vec<SensorChannel> = lab
        .opm
        .iter()
        .map(|t| SensorChannel::new(t.position, t.axis, t.gain))
        .collect();
    let (lo, hi) = channels.iter().fold(
        (Vec3::repeat(f64::INFINITY), Vec3::repeat(f64::NEG_INFINITY)),
        |(lo, hi), ch| (lo.inf(&ch.position), hi.sup(&ch.position)),
    );
    let params = DipoleParams {
        region: SearchRegion::Box {
            min: Vec3::new(lo.x - 0.05, lo.y - 0.08, lo.z - 0.05),
            max: Vec3::new(hi.x + 0.05, lo.y - 0.005, hi.z + 0.05),
        },
        ..Default::default()
    };
    let y: Vec<f64> = data.iter().map(|row| row[0]).collect();
    let mut group = c.benchmark_group("dipole");
    group.throughput(Throughput::Elements(1));
    group.bench_function("localize_48_channels", |b| {
        b.iter(|| {
            dipole::localize(black_box(&channels), black_box(&y), &params).expect("localizes")
        })
    });
    group.finish();
}

/// Scale of `localize`: one dipole from 10,000 and from 100,000 channels (a spherical cap of
/// radius 0.1 m, two tangential channels per site, the default region), and the name matching of
/// phantom rows to sensors that `coilcal localize` does. Per-element throughput equal at both sizes
/// is a linear slope.
fn bench_dipole_scale(c: &mut Criterion) {
    use coilcal::dipole::{self, DipoleParams, SensorChannel};
    use coilcal::field::biot_savart::{Dipole, FieldSource};
    let cap = |n: usize| -> Vec<SensorChannel> {
        let sites = n / 2;
        let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
        let mut out = Vec::with_capacity(n);
        for k in 0..sites {
            let y = 1.0 - (1.0 - 0.6f64.cos()) * (k as f64 + 0.5) / sites as f64;
            let s = (1.0 - y * y).sqrt();
            let phi = golden * k as f64;
            let u = Vec3::new(s * phi.cos(), y, s * phi.sin());
            let e1 = (Vec3::x() - u * u.x).normalize();
            let e2 = u.cross(&e1);
            out.push(SensorChannel::new(u * 0.1, e1, 2.7e9));
            out.push(SensorChannel::new(u * 0.1, e2, 2.7e9));
        }
        out
    };
    let source = Dipole::new(Vec3::new(0.005, 0.055, 0.003), Vec3::new(2e-8, 0.0, 1e-8));
    let mut group = c.benchmark_group("dipole_scale");
    group.sample_size(10);
    group.measurement_time(Duration::from_secs(8));
    for n in [10_000usize, 100_000] {
        let channels = cap(n);
        let y: Vec<f64> = channels
            .iter()
            .map(|c| c.gain * c.axis.dot(&source.field(&c.position)))
            .collect();
        let names: Vec<String> = (0..n).map(|i| format!("C{i}")).collect();
        let mut shuffled = names.clone();
        shuffled.reverse();
        group.throughput(Throughput::Elements(n as u64));
        group.bench_function(format!("localize_{n}_channels"), |b| {
            b.iter(|| {
                dipole::localize(
                    black_box(&channels),
                    black_box(&y),
                    &DipoleParams::default(),
                )
                .expect("localizes")
            })
        });
        group.bench_function(format!("match_names_{n}_channels"), |b| {
            b.iter(|| coilcal::io::export::match_names(black_box(&names), black_box(&shuffled)))
        });
    }
    group.finish();
}

criterion_group!(
    benches,
    bench_vsh,
    bench_calibrate,
    bench_dipole,
    bench_dipole_scale,
    bench_robust
);
criterion_main!(benches);

/// The broken-excitation search (`calibrate_robust`) against the number of excitations: 17 single
/// coils, random current patterns up to E in all, one of them broken (one exclusion, then the check
/// of the rest), 16 single-channel sensors. Linear in E: one fit of the sample per round.
fn bench_robust(c: &mut Criterion) {
    use calibrate::{calibrate_robust, RobustParams};
    let model = synthetic_model(5);
    let truth = lab::random_channels(16, 1, &model.origin, 0.07, 1e5, 6);
    let params = CalibrateParams::default();
    let mut group = c.benchmark_group("calibrate_robust");
    group.sample_size(10);
    group.warm_up_time(Duration::from_secs(1));
    group.measurement_time(Duration::from_secs(6));
    for n in [100, 500, 2000] {
        let mut rng = lab::rng(7);
        let mut exc = Excitation::single_coils(&model);
        while exc.len() < n {
            let currents: Vec<f64> = (0..model.coils.len())
                .map(|_| rng.random_range(-1.0..1.0))
                .collect();
            let name = format!("pattern{}", exc.len());
            exc.push(Excitation::from_currents(&model, &name, &currents));
        }
        let mut channels = lab::model_channels(&model, &exc, &truth, 1e-4 * 12.5e-9, 8);
        for ch in &mut channels {
            for r in ch.responses.iter_mut().filter(|r| r.excitation == 3) {
                r.value = -r.value * 3.0;
            }
        }
        let check = calibrate_robust(&model, &exc, &channels, &params, &RobustParams::default());
        assert_eq!(check.excluded.len(), 1, "{:?}", check.excluded);
        group.throughput(Throughput::Elements(n as u64));
        group.bench_function(format!("{n}_excitations"), |b| {
            b.iter(|| {
                calibrate_robust(
                    black_box(&model),
                    black_box(&exc),
                    black_box(&channels),
                    &params,
                    &RobustParams::default(),
                )
            })
        });
    }
    group.finish();
}
