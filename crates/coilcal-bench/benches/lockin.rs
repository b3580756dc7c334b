//! Lock-in benchmarks (`coilcal::lockin`), each beside a plain sum over the same array so that the
//! ratio of samples/s says how close the fit comes to reading memory. All run with
//! `Throughput::Elements(channels × samples)`, on a rayon pool of 1 thread (`1_thread`) and of 2.
//!
//! - `lockin/sum_sequential`, `lockin/sum_multiplexed`: Σ y over the recording's array, element by
//!   element in order (one dependent addition per sample: the plain loop anyone would write).
//! - `lockin/sum4_*`: the same sum in four independent lanes (vectorizable; near the memory/cache
//!   bandwidth), a stricter yardstick.
//! - `lockin/sequential`: [`lockin::lockin`] on the paper lab's sequential recording, 48 channels
//!   (the B_x and B_y sessions side by side), 17 coils one after another for 2 s each at 20 Hz,
//!   34 s at 1 kHz, 10 terms per window.
//! - `lockin/multiplexed`: [`lockin::lockin`] on the 17-drive multiplexed recording (48 channels,
//!   10 s at 1 kHz, all drives at once: one window of 76 terms, the default with the drives'
//!   amplitude slopes).
//! - `lockin/multiplexed_constant`: the same with constant amplitudes
//!   (`AmplitudeSlope::Off`: 42 terms).
//!
//! - `lockin/windows_8_coils_60s`: the lock-in job ([`coilcal::jobs::lockin::run`], what `coilcal
//!   lockin` runs between reading the recording and writing its tables) on a cHPI-style amplitude
//!   track: 48 channels, 60 s at 1 kHz, 8 coils at once, 240 windows of 0.25 s (1920 excitations;
//!   `PaperLab::windowed_recording`, the recording `examples/lockin_data.rs` writes for the
//!   command's own timing). Measured on a loaded 2-core machine, medians of four runs each, old and
//!   new in turn: 22–36 ms on 1 thread and 24–43 ms on 2 since the windows share one planned Gram
//!   matrix (35–59 and 35–50 ms before; 2 threads gain little while other builds hold a core);
//!   `coilcal lockin` on the same files 0.20 s whole process (0.10 s CPU), MNE-Python's
//!   `compute_chpi_amplitudes` (numba) 54 ms on 1 thread and 237 ms at its default threads, and
//!   `coilcal.lockin` from Python 47 and 50 ms, on the same recording
//!   (`scripts/peers/mne_chpi.py`, which also compares their accuracy).
//!
//! The large sequential recording that `tests/lockin.rs` once timed is `lockin/sequential` here.
//!
//! The recordings come from `sim::recording` (white and 1/f OPM noise, mains, offsets, drift).

use std::hint::black_box;
use std::time::Duration;

use coilcal::lockin::{self, AmplitudeSlope, LockinOptions};
use coilcal::types::Recording;
use coilcal_sim::paper::{PaperConfig, PaperLab};
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use ndarray::{concatenate, Axis};

fn recordings() -> Vec<(&'static str, Recording)> {
    let lab = PaperLab::new(&PaperConfig::default()).expect("the paper lab");
    let seq = lab.opm_recordings(None).expect("sequential recordings");
    let (bx, by) = (&seq[0].1.recording, &seq[1].1.recording);
    let sequential = Recording {
        sampling_frequency: bx.sampling_frequency,
        channels: bx.channels.iter().chain(&by.channels).cloned().collect(),
        excitations: bx.excitations.clone(),
        data: concatenate(Axis(0), &[bx.data.view(), by.data.view()]).expect("same length"),
    };
    let multiplexed = lab.multiplexed_recording().expect("multiplexed").recording;
    vec![
        ("sequential", sequential),
        ("multiplexed", multiplexed.clone()),
        ("multiplexed_constant", multiplexed),
        (
            "windows_8_coils_60s",
            lab.windowed_recording().expect("windowed"),
        ),
    ]
}

/// Σ y in order: one dependent addition per sample.
fn plain_sum(data: &[f64]) -> f64 {
    let mut s = 0.0;
    for x in data {
        s += x;
    }
    s
}

/// Σ y in four lanes.
fn sum4(data: &[f64]) -> f64 {
    let mut acc = [0.0; 4];
    let mut chunks = data.chunks_exact(4);
    for c in &mut chunks {
        for l in 0..4 {
            acc[l] += c[l];
        }
    }
    (acc[0] + acc[1]) + (acc[2] + acc[3]) + chunks.remainder().iter().sum::<f64>()
}

fn bench(c: &mut Criterion) {
    let recs = recordings();
    let constant = LockinOptions {
        amplitude_slope: AmplitudeSlope::Off,
        ..Default::default()
    };
    let mut g = c.benchmark_group("lockin");
    g.measurement_time(Duration::from_secs(4));
    g.sample_size(30);
    for threads in [1usize, 2] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .expect("a rayon pool");
        let tag = format!("{threads}_thread");
        for (name, rec) in &recs {
            let data = rec.data.as_slice().expect("standard layout");
            g.throughput(Throughput::Elements(data.len() as u64));
            let opts = if *name == "multiplexed_constant" {
                constant.clone()
            } else {
                LockinOptions::default()
            };
            if *name == "windows_8_coils_60s" {
                let job = coilcal::jobs::lockin::Options::default();
                g.bench_function(BenchmarkId::new(*name, &tag), |b| {
                    b.iter(|| {
                        pool.install(|| {
                            coilcal::jobs::lockin::run(
                                &coilcal::jobs::lockin::Input {
                                    recording: black_box(rec),
                                },
                                &job,
                            )
                            .expect("lock-in")
                        })
                    })
                });
                continue;
            }
            if threads == 1 && *name != "multiplexed_constant" {
                g.bench_function(BenchmarkId::new(format!("sum_{name}"), &tag), |b| {
                    b.iter(|| plain_sum(black_box(data)))
                });
                g.bench_function(BenchmarkId::new(format!("sum4_{name}"), &tag), |b| {
                    b.iter(|| sum4(black_box(data)))
                });
            }
            g.bench_function(BenchmarkId::new(*name, &tag), |b| {
                b.iter(|| pool.install(|| lockin::lockin(black_box(rec), &opts).expect("lock-in")))
            });
        }
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
