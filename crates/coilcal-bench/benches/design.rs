//! Benchmarks of `design`: the Cramér–Rao prediction for 1000 two-channel sensors (17-coil lmax-5
//! synthetic model, 25 excitations), and the greedy choice of 30 of the paper lab's 108 mapping
//! placements (lmax 5). Every generator is seeded, so each run measures the same work.

use std::hint::black_box;
use std::time::Duration;

use coilcal::design::mapping::{self, Criterion as Optimality, MappingParams};
use coilcal::design::{self, DesignChannel};
use coilcal_sim::lab;
use coilcal_sim::paper::{PaperConfig, PaperLab};
use criterion::{criterion_group, criterion_main, Criterion, Throughput};

fn bench_predict(c: &mut Criterion) {
    let model = lab::synthetic_model(17, 5, 1).expect("valid synthetic model");
    let exc = lab::protocol_excitations(&model, 12.5e-9).expect("designable excitations");
    let channels: Vec<DesignChannel> = lab::random_channels(2000, 2, &model.origin, 0.07, 2.7e9, 2)
        .into_iter()
        .map(|t| DesignChannel {
            name: t.name,
            sensor: t.sensor,
            position: t.position,
            axis: t.axis,
            gain: t.gain,
        })
        .collect();
    let mut g = c.benchmark_group("design");
    g.measurement_time(Duration::from_secs(5)).sample_size(20);
    g.throughput(Throughput::Elements(channels.len() as u64));
    g.bench_function("predict_1000_sensors_2000_channels", |b| {
        b.iter(|| design::predict(&model, &exc, black_box(&channels), 1e-13).expect("valid inputs"))
    });
    g.finish();
    let mut g = c.benchmark_group("design_mapping");
    g.measurement_time(Duration::from_secs(5)).sample_size(20);
    let lab = PaperLab::new(&PaperConfig::default()).expect("default lab");
    let cands = mapping::placements_of(&lab.mapping);
    for (name, criterion) in [
        ("choose_30_of_108_d", Optimality::D),
        ("choose_30_of_108_a", Optimality::A),
    ] {
        let params = MappingParams {
            lmax: 5,
            origin: None,
            count: 30,
            criterion,
        };
        g.bench_function(name, |b| {
            b.iter(|| mapping::choose(black_box(&cands), &params).expect("valid candidates"))
        });
    }
    g.finish();
}

criterion_group!(benches, bench_predict);
criterion_main!(benches);
