//! Tracking latency: one update of every sensor of an array from one window's lock-in amplitudes
//! (`coilcal::track::Tracker::update`), 48 and 500 channels (two channels per sensor), first-order and
//! LM, on one core. The goal is well under the window step: ≤ 1 ms for 48 channels, so that tracking
//! at 10 Hz and more runs in real time.
//!
//! Set-up as `tests/track.rs`: a random 17-coil lmax-5 model, responses from the model itself at the
//! calibrated pose with relative noise 1e-3; each iteration updates from the previous estimate.

use std::hint::black_box;
use std::time::Duration;

use coilcal::model::Model;
use coilcal::sim::lab::{self, TrueChannel};
use coilcal::track::{Amplitudes, StartChannel, TrackParams, Tracker, Update};
use criterion::{criterion_group, criterion_main, Criterion};
use nalgebra::DMatrix;
use rand::Rng;

fn amplitudes(model: &Model, truth: &[TrueChannel], rel: f64, seed: u64) -> Amplitudes {
    let mut rng = lab::rng(seed);
    let nc = model.coils.len();
    let mut values = DMatrix::zeros(truth.len(), nc);
    let mut sd = DMatrix::zeros(truth.len(), nc);
    for (i, c) in truth.iter().enumerate() {
        let y: Vec<f64> = (0..nc)
            .map(|e| {
                let beta: Vec<f64> = model.coefficients.column(e).iter().copied().collect();
                c.gain * model.field(&beta, &c.position).dot(&c.axis)
            })
            .collect();
        let rms = (y.iter().map(|v| v * v).sum::<f64>() / nc as f64).sqrt();
        for e in 0..nc {
            let n: f64 = rng.sample(rand_distr::StandardNormal);
            values[(i, e)] = y[e] + n * rel * rms;
            sd[(i, e)] = rel * rms;
        }
    }
    Amplitudes { values, sd }
}

fn bench_update(c: &mut Criterion) {
    let model = lab::synthetic_model(17, 5, 11).expect("valid model");
    let single = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .expect("a one-thread pool");
    let mut group = c.benchmark_group("track_update");
    group.measurement_time(Duration::from_secs(4));
    for n in [48usize, 500] {
        let truth = lab::random_channels(n, 2, &model.origin, 0.06, 1e9, 12);
        let start: Vec<StartChannel> = truth
            .iter()
            .map(|c| StartChannel {
                name: c.name.clone(),
                sensor: c.sensor.clone(),
                position: c.position,
                gain_vector: c.axis * c.gain,
            })
            .collect();
        let amp = amplitudes(&model, &truth, 1e-3, 13);
        for (name, update) in [("first_order", Update::FirstOrder), ("lm", Update::Lm)] {
            let params = TrackParams {
                update,
                ..Default::default()
            };
            let mut tracker = Tracker::new(&model, &start, params).expect("valid start");
            let mut t = 0.0;
            group.bench_function(format!("{n}_channels_{name}"), |b| {
                b.iter(|| {
                    t += 0.1;
                    single.install(|| black_box(tracker.update(t, &amp).expect("valid window")))
                })
            });
        }
    }
    group.finish();
}

criterion_group!(benches, bench_update);
criterion_main!(benches);
