//! Tracking latency: one update of every sensor of an array from one window's lock-in amplitudes
//! (`coilcal::track::Tracker::update`), 48 and 500 channels (two channels per sensor) and one channel
//! alone (a single-axis sensor: position and gain from its 17 responses), first-order and LM, on one
//! core. The goal is well under the window step: ≤ 1 ms for 48 channels and ≤ 20 µs for one, so that
//! tracking at 10 Hz and more runs in real time. Measured on a 2-core machine loaded by other
//! builds, criterion medians of two runs: 1 channel 20–22 µs first-order, 17–21 µs LM; 48 channels
//! 1.00–1.09 ms and 0.71–0.92 ms. The load moved the medians by a third from run to run; the
//! fastest samples of three runs interleaved with the previous build's (the least disturbed) were
//! 19 µs and 17 µs, 0.70 ms and 0.64 ms, against 28 µs and 18.5 µs, 0.90 ms and 0.63 ms before the
//! first-order step's small matrices moved to the stack and the excitation table was built once
//! per tracker (whose medians, one run under the same load, were 44 µs, 27 µs, 1.51 ms, 0.87 ms). The
//! residual test and the coil deletions share the estimate's projection (J, (JᵀJ)⁻¹, A); their n × n
//! part is P Ω_m = Ω_m − J (A Ω_m) and P Ω_m J, 3 n²p = 31 k multiply-adds for a two-channel sensor
//! (n = 34, p = 9). With the coil fields and Jacobians (9 k), the spatial factor of the models'
//! error (4 k) and the Jacobian's products (6 k), a sensor's update is about 60 k multiply-adds, a
//! 48-channel update 1.5 M (0.3–0.5 ms at the 3–5 G/s a core reaches on such small matrices) and a
//! single channel's 25 k (5–8 µs): the rest is the small matrices' overheads (allocations; in the
//! first-order step the Cholesky factor of an 8 × 8 Gram matrix and 3 × 3 decompositions). Each
//! iteration runs on the one-thread pool already: handing an update over to it costs a thread
//! wake-up (about 23 µs here) that a caller on one thread does not pay.
//!
//! Set-up as `tests/track.rs`: a random 17-coil lmax-5 model, responses from the model itself at the
//! calibrated pose with relative noise 1e-3 (the model stating that it is exact, so that each
//! update runs the residual test); each iteration updates from the previous estimate.

use std::hint::black_box;
use std::time::Duration;

use coilcal::track::{TrackParams, Tracker, Update};
use coilcal_sim::lab;
use coilcal_sim::tracking::{self, MovingLab};
use criterion::{criterion_group, criterion_main, Criterion};

fn bench_update(c: &mut Criterion) {
    let mut model = lab::synthetic_model(17, 5, 11).expect("valid model");
    // An exact model that says so: the residual test runs in every update.
    model.error = Some(tracking::pointwise_error(&model, 0.0));
    let single = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .expect("a one-thread pool");
    let mut group = c.benchmark_group("track_update");
    group.measurement_time(Duration::from_secs(4));
    for n in [1usize, 48, 500] {
        let per_sensor = if n == 1 { 1 } else { 2 };
        let truth = lab::random_channels(n, per_sensor, &model.origin, 0.06, 1e9, 12);
        let start = tracking::start_channels(&truth);
        let amp = tracking::model_amplitudes(&model, &truth, 1e-3, &mut lab::rng(13));
        for (name, update) in [("first_order", Update::FirstOrder), ("lm", Update::Lm)] {
            let params = TrackParams {
                update,
                ..Default::default()
            };
            let mut tracker = Tracker::new(&model, &start, params).expect("valid start");
            let mut t = 0.0;
            let label = if n == 1 {
                "1_channel".to_string()
            } else {
                format!("{n}_channels")
            };
            // The whole measurement on the pool's one thread: handing each update over to it
            // costs a thread wake-up (about 20 µs on a loaded machine) that a caller on one
            // thread does not pay.
            group.bench_function(format!("{label}_{name}"), |b| {
                single.install(|| {
                    b.iter(|| {
                        t += 0.1;
                        black_box(tracker.update(t, &amp).expect("valid window"))
                    })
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
    use coilcal::track::{self, Session, Windowing};
    let moving = MovingLab::new(5, 2.0, 60.0).expect("the lab");
    let (m, (s, _)) = (&moving.model, &moving.recording);
    let dir = tempfile::tempdir().expect("a temporary folder");
    let path = dir.path().join("motion.npy");
    coilcal::io::raw::write_recording_as(
        &path,
        &s.recording,
        coilcal::io::raw::NpyDtype::Float32,
        coilcal::io::raw::NpyOrder::C,
    )
    .expect("written");
    let start = moving.start();
    let mut group = c.benchmark_group("track_command");
    group.sample_size(10);
    group.measurement_time(Duration::from_secs(20));
    for (name, update) in [("first_order", Update::FirstOrder), ("lm", Update::Lm)] {
        group.bench_function(format!("60s_48_channels_{name}"), |b| {
            b.iter(|| {
                let rec = coilcal::io::read_recording(&path).expect("readable");
                let driven = track::driven_model(m, &rec.excitations).expect("coils");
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
