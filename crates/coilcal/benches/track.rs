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

/// The whole tracking of a 60 s recording (paper lab: 48 OPM channels, 17 multiplexed coils, 1 kHz,
/// the array moving), as `coilcal track` does it: read the .npy and its sidecar, then lock-in on 1 s
/// windows every 0.1 s (591 windows) and a first-order update per window. Real time is 60 s.
fn bench_recording(c: &mut Criterion) {
    use coilcal::model::{self, FitParams};
    use coilcal::sim::paper::{PaperConfig, PaperLab};
    use coilcal::track::{self, Session, Windowing};
    let mut config = PaperConfig {
        seed: 5,
        ..Default::default()
    };
    config.recording.motion_duration = 60.0;
    let lab = PaperLab::new(&config).expect("the lab");
    let (m, _) = model::fit(
        &lab.mapping,
        &FitParams {
            lmax: 5,
            origin: None,
        },
    )
    .expect("a model");
    let (s, _) = lab.motion_recording().expect("a recording");
    let dir = tempfile::tempdir().expect("a temporary folder");
    let path = dir.path().join("motion.npy");
    coilcal::io::raw::write_recording_as(
        &path,
        &s.recording,
        coilcal::io::raw::NpyDtype::Float32,
        coilcal::io::raw::NpyOrder::C,
    )
    .expect("written");
    let start: Vec<StartChannel> = lab
        .opm
        .iter()
        .map(|c| StartChannel {
            name: c.name.clone(),
            sensor: c.sensor.clone(),
            position: c.position,
            gain_vector: c.axis * c.gain,
        })
        .collect();
    let mut group = c.benchmark_group("track_command");
    group.sample_size(10);
    group.measurement_time(Duration::from_secs(20));
    for (name, update) in [("first_order", Update::FirstOrder), ("lm", Update::Lm)] {
        group.bench_function(format!("60s_48_channels_{name}"), |b| {
            b.iter(|| {
                let rec = coilcal::io::read_recording(&path).expect("readable");
                let driven = track::driven_model(&m, &rec.excitations).expect("coils");
                let mut session = Session::new(
                    &driven,
                    &start,
                    &rec.channels,
                    &rec.excitations,
                    rec.sampling_frequency,
                    Windowing {
                        window: 1.0,
                        step: 0.1,
                        lockin: Default::default(),
                    },
                    TrackParams {
                        update,
                        ..Default::default()
                    },
                )
                .expect("a session");
                let mut n = 0;
                session
                    .advance(rec.data.view(), 0, |_, _| n += 1)
                    .expect("tracked");
                black_box(n)
            })
        });
    }
    group.finish();
}

criterion_group!(benches, bench_update, bench_recording);
criterion_main!(benches);
