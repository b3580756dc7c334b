//! Scale benchmarks: how `coilcal calibrate`'s work grows with the number of channels. Each benchmark
//! runs at 10,000 and 100,000 channels with `Throughput::Elements(channels)`, so criterion's
//! elements/s should be about the same at both sizes when the step is linear; a quadratic step shows
//! as a tenfold drop.
//!
//! - `scale/read_and_assemble`: parse responses.tsv + responses_sd.tsv and channels.tsv (two channels
//!   per sensor) from text, then [`calibrate::assemble`] them (the name look-ups and warnings).
//! - `scale/first_order_keep_all`: [`calibrate::calibrate_robust`] with the first-order stage and no
//!   exclusion search (`--stage first-order --keep-all-excitations`): everything but the LM fits.
//! - `scale/first_order_robust`: the same with the broken-excitation search of the CLI's default.
//!
//! The whole command (`coilcal calibrate` on `examples/scale_data.rs`'s files, robust search on, a
//! loaded 2-core machine, `/usr/bin/time -v`): 1,000 channels 0.30 s (0.13 s user, 11 MB peak),
//! 10,080 1.99 s (1.15 s, 41 MB), 100,800 20.2 s (12.0 s, 281 MB): linear, 119 µs of CPU per
//! channel; in a `perf` profile at 10,080 the LM fits take 35 % (their pivoted QR 16 %), the
//! shared-position test's hat matrices (an SVD and (JᵀJ)⁻¹ each) 11 %, malloc and free about 20 %.
//!
//! The set-up follows `core.rs` (a seeded 17-coil lmax-5 model, 25 excitations, noise-free
//! responses); the full fit's cost per channel is `core.rs`'s `calibrate/10000_channels`.

use std::hint::black_box;
use std::path::Path;
use std::time::Duration;

use coilcal::calibrate::{self, CalibrateParams, RobustParams, Stage};
use coilcal::currents::{self, CurrentsParams};
use coilcal::io;
use coilcal::model::Model;
use coilcal::types::{Excitations, Responses};
use coilcal_sim::lab;
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};

const SIZES: [usize; 2] = [10_000, 100_000];

/// The designed excitations of `lab::protocol_excitations`, as excitations.tsv records.
fn excitations_table(model: &Model) -> Excitations {
    let points = currents::sphere_points(&model.origin, model.reference_radius, 500);
    let components = currents::parse_components("l1,l2", model.lmax()).expect("l ≤ 2 components");
    let params = CurrentsParams {
        components,
        peak: 12.5e-9,
        max_current: None,
    };
    currents::design(model, &points, &params)
        .expect("designable excitations")
        .excitations(&model.coils, 1.0)
}

/// The text of responses.tsv, responses_sd.tsv and channels.tsv for `n` channels, two per sensor.
fn dataset(model: &Model, n: usize) -> (String, String, String) {
    let exc = lab::protocol_excitations(model, 12.5e-9).expect("designable excitations");
    let truth = lab::random_channels(n, 2, &model.origin, 0.07, 1e5, 3);
    let channels = lab::model_channels(model, &exc, &truth, 1e-13, 4);
    let values: Vec<Vec<Option<f64>>> = channels
        .iter()
        .map(|c| c.responses.iter().map(|r| Some(r.value)).collect())
        .collect();
    let sd = values
        .iter()
        .map(|row| row.iter().map(|_| Some(1e-8)).collect())
        .collect();
    let responses = Responses {
        channels: truth.iter().map(|t| t.name.clone()).collect(),
        excitations: exc.iter().map(|e| e.name.clone()).collect(),
        values,
        sd: Some(sd),
    };
    let dir = tempfile::tempdir().expect("a temporary folder");
    let path = dir.path().join("responses.tsv");
    io::write_responses(&path, &responses).expect("writable responses");
    let cpath = dir.path().join("channels.tsv");
    io::write_channels(&cpath, &lab::sensor_infos(&truth)).expect("writable channels");
    let read = |p: &Path| std::fs::read_to_string(p).expect("readable");
    (
        read(&path),
        read(&io::sidecar_path(&path, "sd")),
        read(&cpath),
    )
}

fn bench_scale(c: &mut Criterion) {
    let model = lab::synthetic_model(17, 5, 1).expect("valid synthetic model");
    let excitations = excitations_table(&model);
    let first_order = CalibrateParams {
        stage: Stage::FirstOrder,
        ..Default::default()
    };
    let mut group = c.benchmark_group("scale");
    group.sample_size(10);
    group.warm_up_time(Duration::from_secs(1));
    group.measurement_time(Duration::from_secs(10));
    for n in SIZES {
        let (responses, sd, channels) = dataset(&model, n);
        let read_and_assemble = || {
            let r = io::parse_responses(
                Path::new("responses.tsv"),
                &responses,
                Some((Path::new("responses_sd.tsv"), &sd)),
            )
            .expect("valid responses");
            let ch =
                io::parse_channels(Path::new("channels.tsv"), &channels).expect("valid channels");
            calibrate::assemble(&model, &r, Some(&excitations), Some(&ch))
                .expect("consistent inputs")
        };
        let assembled = read_and_assemble();
        assert_eq!(assembled.channels.len(), n);
        assert!(assembled.warnings.is_empty(), "{:?}", assembled.warnings);
        group.throughput(Throughput::Elements(n as u64));
        group.bench_function(BenchmarkId::new("read_and_assemble", n), |b| {
            b.iter(|| black_box(read_and_assemble()))
        });
        for (name, max_excluded) in [("first_order_keep_all", 0), ("first_order_robust", 3)] {
            let robust = RobustParams {
                max_excluded,
                ..Default::default()
            };
            group.bench_function(BenchmarkId::new(name, n), |b| {
                b.iter(|| {
                    calibrate::calibrate_robust(
                        black_box(&model),
                        &assembled.excitations,
                        black_box(&assembled.channels),
                        &first_order,
                        &robust,
                    )
                })
            });
        }
    }
    group.finish();
}

criterion_group!(benches, bench_scale);
criterion_main!(benches);
