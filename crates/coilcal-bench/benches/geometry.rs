//! Benchmarks of geometric coil models on the simulated helmet (`sim::halo`: 24 loops, 16 triaxial
//! OPMs, 600 mapping readings): calibrate from the nominal geometry and from the coarse search,
//! fit-geometry of all coils, and the field and Jacobian of one coil against a VSH model's. Every
//! generator is seeded, so each run measures the same work.

use std::hint::black_box;
use std::time::Duration;

use coilcal::calibrate::{self, CalibrateParams};
use coilcal::field::CoilField;
use coilcal::geometry::refine::{self, RefineParams};
use coilcal::Vec3;
use coilcal_sim::halo::{HaloConfig, HaloLab};
use coilcal_sim::lab;
use criterion::{criterion_group, criterion_main, Criterion};

fn bench_geometry(c: &mut Criterion) {
    let lab = HaloLab::new(HaloConfig::default()).expect("default halo");
    let model = &lab.truth;
    let with_nominal = calibrate::assemble(model, &lab.responses, None, Some(&lab.channel_infos))
        .expect("consistent inputs");
    let sensors_only = lab::sensor_infos(&lab.channels);
    let without = calibrate::assemble(model, &lab.responses, None, Some(&sensors_only))
        .expect("consistent inputs");
    let params = CalibrateParams::default();
    let mut g = c.benchmark_group("geometry");
    g.measurement_time(Duration::from_secs(5)).sample_size(10);
    g.bench_function("calibrate_16_sensors_nominal_start", |b| {
        b.iter(|| {
            calibrate::calibrate(
                model,
                &with_nominal.excitations,
                black_box(&with_nominal.channels),
                &params,
            )
        })
    });
    g.bench_function("calibrate_16_sensors_search_start", |b| {
        b.iter(|| {
            calibrate::calibrate(
                model,
                &without.excitations,
                black_box(&without.channels),
                &params,
            )
        })
    });
    g.bench_function("fit_geometry_24_coils_600_readings", |b| {
        b.iter(|| {
            refine::refine(
                &lab.design,
                black_box(&lab.mapping),
                &RefineParams::default(),
            )
        })
    });
    let vsh = lab::synthetic_model(24, 5, 1).expect("valid synthetic model");
    let r = Vec3::new(0.02, -0.01, 0.07);
    g.bench_function("coil_field_and_jacobian_geometric_loop", |b| {
        b.iter(|| model.coil_field_and_jacobian(3, black_box(&r)))
    });
    g.bench_function("coil_field_and_jacobian_vsh_lmax5", |b| {
        b.iter(|| vsh.coil_field_and_jacobian(3, black_box(&r)))
    });
    g.finish();
}

criterion_group!(benches, bench_geometry);
criterion_main!(benches);
