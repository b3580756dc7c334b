//! Benchmarks of geometric coil models on the simulated helmet (`sim::halo`: 24 loops, 16 triaxial
//! OPMs, 600 mapping readings): calibrate from the nominal geometry and from the coarse search,
//! fit-geometry of all coils, and the field and Jacobian of one coil against a VSH model's. Every
//! generator is seeded, so each run measures the same work.
//!
//! `jig/…`: a dipole-coil jig (37 dipole coils on a hemisphere of radius 66 mm in rings of
//! 1 + 6 + 12 + 18, tangential moments 2.06e-4 A·m² per ampere; 16 single-axis OPMs at 87–96 mm
//! from the centre, each 2–5 mm and 2–5° off its nominal pose; noise 0.1 % of each sensor's largest
//! response, its sd known), calibrated as `coilcal calibrate` does by default (the broken-coil search
//! on), from the nominal poses: with the coils as dipoles (`jig/dipoles_16_sensors_37_coils`) and
//! as finite loops, 2 layers × 5 turns of radius 3 mm per coil (`jig/loops_16_sensors_370_loops`).
//! Divide by 16 for the time per sensor. The bench also writes the dipole jig's files
//! (geometry.json, responses.tsv, responses_sd.tsv, channels.tsv) into `jig_dataset/` under the
//! bench's target scratch folder, for timing the whole `coilcal calibrate --model geometry.json`
//! process.

use std::hint::black_box;
use std::time::Duration;

use coilcal::calibrate::{
    self, CalibrateParams, Channel, Excitation, Nominal, Response, RobustParams,
};
use coilcal::field::CoilField;
use coilcal::geometry::refine::{self, RefineParams};
use coilcal::geometry::{Element, GeometricModel};
use coilcal::io;
use coilcal::types::{ChannelInfo, Responses};
use coilcal::Vec3;
use coilcal_sim::halo::{HaloConfig, HaloLab};
use coilcal_sim::jig::{self, random_perpendicular};
use coilcal_sim::lab;
use criterion::{criterion_group, criterion_main, Criterion};
use rand::Rng;
use rand_distr::StandardNormal;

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

/// The jig's 37 coils: point dipoles (`loops: None`), or each coil as `layers` × `turns` coaxial
/// loops of radius `a` (m), `pitch` (m) apart along the axis, with the dipole's moment in all.
fn jig(loops: Option<(usize, usize, f64, f64)>) -> GeometricModel {
    let Some((layers, turns, a, pitch)) = loops else {
        return jig::dipoles();
    };
    jig::coils(|position, along, moment| {
        let n = (layers * turns) as f64;
        (0..layers * turns)
            .map(|j| Element::Loop {
                centre: position
                    + along * (pitch * (j % turns) as f64 - 0.5 * pitch * (turns - 1) as f64),
                normal: along,
                radius: a * (1.0 + 0.1 * (j / turns) as f64),
                turns: moment / (n * std::f64::consts::PI * a * a),
            })
            .collect()
    })
    .expect("valid jig")
}

/// The jig's 16 radial single-axis OPMs: each sensor's nominal pose on its layout (a golden-angle
/// spiral over the upper sphere at 87–96 mm) and its true pose 2–5 mm and 2–5° off it; and the
/// channels reading `model`'s single coils with noise 0.1 % of the sensor's largest response.
fn jig_channels(model: &GeometricModel, seed: u64) -> (Vec<Excitation>, Vec<Channel>) {
    let mut rng = lab::rng(seed);
    let exc = Excitation::single_coils(model);
    let channels = (0..jig::SENSORS)
        .map(|s| {
            let dir = jig::sensor_direction(s);
            let nominal = dir * rng.random_range(0.087..0.096);
            let shift = random_perpendicular(&dir, &mut rng) * rng.random_range(2e-3..5e-3);
            let turn =
                random_perpendicular(&dir, &mut rng) * rng.random_range(2f64..5.0).to_radians();
            let (position, axis) = (nominal + shift, nalgebra::Rotation3::new(turn) * dir);
            let y: Vec<f64> = exc
                .iter()
                .map(|e| 2.7e9 * model.excitation_field(&e.beta, &position).dot(&axis))
                .collect();
            let sd = 1e-3 * y.iter().fold(0.0f64, |a, v| a.max(v.abs()));
            Channel {
                name: format!("s{:02}", s + 1),
                sensor: format!("s{:02}", s + 1),
                responses: y
                    .iter()
                    .enumerate()
                    .map(|(e, v)| Response {
                        excitation: e,
                        value: v + sd * rng.sample::<f64, _>(StandardNormal),
                        sd: Some(sd),
                    })
                    .collect(),
                nominal: Some(Nominal {
                    position: nominal,
                    axis: dir,
                }),
                excluded: false,
            }
        })
        .collect();
    (exc, channels)
}

/// Writes the jig's geometry.json, responses.tsv (+ responses_sd.tsv) and channels.tsv into `dir`.
fn write_jig_dataset(dir: &std::path::Path, model: &GeometricModel, channels: &[Channel]) {
    std::fs::create_dir_all(dir).expect("a writable folder");
    io::write_geometry(
        &dir.join("geometry.json"),
        &io::GeometryFile {
            model: model.clone(),
            fit: Vec::new(),
        },
    )
    .expect("writable geometry");
    let responses = Responses {
        channels: channels.iter().map(|c| c.name.clone()).collect(),
        excitations: model.coils().to_vec(),
        values: channels
            .iter()
            .map(|c| c.responses.iter().map(|r| Some(r.value)).collect())
            .collect(),
        sd: Some(
            channels
                .iter()
                .map(|c| c.responses.iter().map(|r| r.sd).collect())
                .collect(),
        ),
    };
    io::write_responses(&dir.join("responses.tsv"), &responses).expect("writable responses");
    let infos: Vec<ChannelInfo> = channels
        .iter()
        .map(|c| ChannelInfo {
            channel: c.name.clone(),
            sensor: Some(c.sensor.clone()),
            nominal_position: c.nominal.map(|n| n.position),
            nominal_axis: c.nominal.map(|n| n.axis),
            bad: false,
            session: None,
        })
        .collect();
    io::write_channels(&dir.join("channels.tsv"), &infos).expect("writable channels");
}

fn bench_jig(c: &mut Criterion) {
    let params = CalibrateParams::default();
    let robust = RobustParams::default();
    let mut g = c.benchmark_group("jig");
    g.measurement_time(Duration::from_secs(5)).sample_size(20);
    let dipoles = jig(None);
    let (exc, channels) = jig_channels(&dipoles, 2021);
    write_jig_dataset(
        &std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("jig_dataset"),
        &dipoles,
        &channels,
    );
    g.bench_function("dipoles_16_sensors_37_coils", |b| {
        b.iter(|| {
            calibrate::calibrate_robust(&dipoles, &exc, black_box(&channels), &params, &robust)
        })
    });
    let loops = jig(Some((2, 5, 3e-3, 0.4e-3)));
    let (exc, channels) = jig_channels(&loops, 2021);
    g.sample_size(10);
    g.bench_function("loops_16_sensors_370_loops", |b| {
        b.iter(|| calibrate::calibrate_robust(&loops, &exc, black_box(&channels), &params, &robust))
    });
    g.finish();
}

criterion_group!(benches, bench_geometry, bench_jig);
criterion_main!(benches);
