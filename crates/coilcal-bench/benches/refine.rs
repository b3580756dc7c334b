//! Placement refinement (`coilcal::model::refine`) on the paper's simulated lab (108 placements,
//! 324 readings, 17 coils, lmax 5, 1 mm / 1° placement errors): the poses alone, and the poses with
//! the reference magnetometer's elements (`--refine-sensor`), without cross-validation; and the
//! whole `fit-model --refine-placements --refine-sensor` (10-fold cross-validation with each
//! held-out pose refitted, and the final fit with its error estimate).

use std::hint::black_box;
use std::time::Duration;

use coilcal::model::refine::{self, RefineParams, SensorPrior};
use coilcal_sim::paper::{PaperConfig, PaperLab};
use criterion::{criterion_group, criterion_main, Criterion};

fn bench_refine(c: &mut Criterion) {
    let mut config = PaperConfig::default();
    config.fluxgate.placement_position_error = 1e-3;
    config.fluxgate.placement_angle_error_deg = 1.0;
    let lab = PaperLab::new(&config).expect("the paper lab");
    let poses = RefineParams {
        folds: 0,
        ..Default::default()
    };
    let sensor = RefineParams {
        sensor: Some(SensorPrior::default()),
        ..poses.clone()
    };
    let full = RefineParams {
        folds: 10,
        ..sensor.clone()
    };
    let mut group = c.benchmark_group("refine_paper_lab");
    group.sample_size(10);
    group.measurement_time(Duration::from_secs(20));
    for (name, params) in [("poses", &poses), ("poses_and_sensor", &sensor)] {
        group.bench_function(name, |b| {
            b.iter(|| refine::refine(black_box(&lab.mapping), params).expect("refines"))
        });
    }
    group.bench_function("poses_and_sensor_with_cv10", |b| {
        b.iter(|| refine::refine(black_box(&lab.mapping), &full).expect("refines"))
    });
    group.finish();
}

criterion_group!(benches, bench_refine);
criterion_main!(benches);
