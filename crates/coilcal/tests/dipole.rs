//! Dipole localization on a simulated 48-channel helmet: exactness without noise, accuracy with
//! noise, the analytic Jacobian against finite differences, the grid search, channel rejection.

use std::f64::consts::PI;
use std::time::Instant;

use coilcal::dipole::{
    array_centre_of_curvature, forward, grid_search, localize, localize_rejecting, DipoleParams,
    DipoleProblem, SearchRegion, SensorChannel, Side,
};
use coilcal::field::biot_savart::{Dipole, FieldSource};
use coilcal::{Error, Vec3};
use levenberg_marquardt::{differentiate_numerically, LeastSquaresProblem};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

const GAIN: f64 = 2.7e9;

/// 24 sensors on the upper hemisphere of radius 0.1 m (Fibonacci spiral), each with a radial and a
/// tangential channel: 48 channels, gains within ±5 % of 2.7e9 V/T.
fn helmet() -> Vec<SensorChannel> {
    let golden = PI * (3.0 - 5f64.sqrt());
    let mut out = Vec::new();
    for k in 0..24 {
        let z = (k as f64 + 0.5) / 24.0;
        let s = (1.0 - z * z).sqrt();
        let phi = golden * k as f64;
        let u = Vec3::new(s * phi.cos(), s * phi.sin(), z);
        let e_phi = Vec3::new(-phi.sin(), phi.cos(), 0.0);
        let e_theta = e_phi.cross(&u);
        let tangential = if k % 2 == 0 { e_phi } else { e_theta };
        let g = GAIN * (1.0 + 0.05 * (k as f64).sin());
        out.push(SensorChannel::new(u * 0.1, u, g));
        out.push(SensorChannel::new(u * 0.1, tangential, -g));
    }
    out
}

/// Dipoles 3–6 cm below the helmet, moments 1e-7..1e-6 A m² in random directions.
fn sources(rng: &mut ChaCha8Rng, n: usize) -> Vec<Dipole> {
    (0..n)
        .map(|_| {
            let depth = rng.random_range(0.03..0.06);
            let theta = rng.random_range(0.0..0.9f64);
            let phi = rng.random_range(0.0..2.0 * PI);
            let u = Vec3::new(
                theta.sin() * phi.cos(),
                theta.sin() * phi.sin(),
                theta.cos(),
            );
            let dir = Vec3::from_fn(|_, _| rng.sample::<f64, _>(StandardNormal)).normalize();
            let size = 10f64.powf(rng.random_range(-7.0..-6.0));
            Dipole::new(u * (0.1 - depth), dir * size)
        })
        .collect()
}

/// Outputs of the channels (V), computed with the Biot–Savart dipole.
fn data(channels: &[SensorChannel], d: &Dipole) -> Vec<f64> {
    channels
        .iter()
        .map(|c| c.gain * c.axis.normalize().dot(&d.field(&c.position)))
        .collect()
}

#[test]
fn forward_matches_biot_savart() {
    let ch = helmet();
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    for d in sources(&mut rng, 3) {
        let a = forward(&ch, &d.position, &d.moment);
        let b = data(&ch, &d);
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() <= 1e-14 * y.abs().max(1e-30));
        }
    }
}

#[test]
fn noise_free_data_give_exact_position_and_moment() {
    let ch = helmet();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let params = DipoleParams::default();
    let mut worst = (0.0f64, 0.0f64);
    for d in sources(&mut rng, 20) {
        let y = data(&ch, &d);
        let fit = localize(&ch, &y, &params).unwrap();
        let dr = (fit.position - d.position).norm();
        let dm = (fit.moment - d.moment).norm() / d.moment.norm();
        worst = (worst.0.max(dr), worst.1.max(dm));
        assert!(fit.converged);
        assert!(dr < 1e-9, "position error {dr} m");
        assert!(dm < 1e-9, "relative moment error {dm}");
        assert!(fit.gof > 1.0 - 1e-12, "gof {}", fit.gof);
        assert!(fit.used.iter().all(|&u| u));
    }
    println!(
        "noise-free: worst position error {:.2e} m, moment {:.2e}",
        worst.0, worst.1
    );
}

#[test]
fn noisy_data_give_sub_0p05_mm_errors_and_consistent_sd() {
    let ch = helmet();
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    for noise_t in [10e-15, 100e-15, 1e-12] {
        let sd_v = noise_t * GAIN;
        let params = DipoleParams {
            noise_sd: Some(sd_v),
            ..DipoleParams::default()
        };
        let (mut max_err, mut sum2, mut sd2, mut n) = (0.0f64, 0.0, 0.0, 0);
        let mut z2 = 0.0;
        for d in sources(&mut rng, 20) {
            let y: Vec<f64> = data(&ch, &d)
                .iter()
                .map(|v| v + sd_v * rng.sample::<f64, _>(StandardNormal))
                .collect();
            let fit = localize(&ch, &y, &params).unwrap();
            let err = (fit.position - d.position).norm();
            let sd = fit.sd_position.unwrap();
            // Residual-scaled sd agrees with the known-noise one within sampling error.
            let rs = localize(
                &ch,
                &y,
                &DipoleParams {
                    noise_sd: None,
                    ..params.clone()
                },
            )
            .unwrap();
            let ratio = rs.sd_position.unwrap() / sd;
            assert!(ratio > 0.6 && ratio < 1.4, "sd ratio {ratio}");
            max_err = max_err.max(err);
            sum2 += err * err;
            sd2 += sd * sd;
            z2 += err * err / (3.0 * sd * sd);
            n += 1;
        }
        let rms = (sum2 / n as f64).sqrt();
        let sd_rms = (sd2 / n as f64).sqrt();
        println!(
            "noise {:.0} fT: position error RMS {:.2e} m, max {:.2e} m; predicted sd (RMS over \
             axes) {:.2e} m; mean err²/(3 sd²) {:.2}",
            noise_t * 1e15,
            rms,
            max_err,
            sd_rms,
            z2 / n as f64
        );
        if noise_t <= 100e-15 {
            assert!(max_err < 5e-5, "max position error {max_err} m");
        }
        // The predicted sd describes the scatter (chi-square with 3 dof per source, 20 sources).
        assert!(z2 / (n as f64) < 3.0, "errors exceed predicted sd");
    }
}

#[test]
fn jacobian_matches_finite_differences() {
    let ch = helmet();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for d in sources(&mut rng, 5) {
        let y = data(&ch, &d);
        let start = d.position + Vec3::new(0.004, -0.003, 0.002);
        let m0 = d.moment * 0.8 + Vec3::new(1e-8, 2e-8, -1e-8);
        let mut problem = DipoleProblem::new(&ch, &y, start, m0).unwrap();
        let analytic = problem.jacobian().unwrap();
        let numeric = differentiate_numerically(&mut problem).unwrap();
        let scale = analytic.abs().max();
        let diff = (&analytic - &numeric).abs().max();
        assert!(diff < 1e-7 * scale, "jacobian mismatch {diff} vs {scale}");
    }
}

#[test]
fn grid_search_is_within_one_step_of_the_truth() {
    let ch = helmet();
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let params = DipoleParams::default();
    let exhaustive = DipoleParams {
        coarse_spacing: 0.0,
        ..DipoleParams::default()
    };
    for (i, d) in sources(&mut rng, 20).iter().enumerate() {
        let y = data(&ch, d);
        let g = grid_search(&ch, &y, &params).unwrap();
        let dx = (g.position - d.position).abs().max();
        assert!(dx <= params.spacing + 1e-12, "grid error {dx} m");
        assert!(g.gof > 0.9, "grid gof {}", g.gof);
        if i < 8 {
            let full = grid_search(&ch, &y, &exhaustive).unwrap();
            assert_eq!(
                full.position, g.position,
                "coarse-to-fine missed the best point"
            );
            if i == 0 {
                println!(
                    "grid points: coarse-to-fine {}, exhaustive {}",
                    g.points, full.points
                );
            }
        }
    }
    // An explicit box works too, and one that excludes the source gives its best edge point.
    let d = sources(&mut rng, 1)[0];
    let y = data(&ch, &d);
    let boxed = DipoleParams {
        region: SearchRegion::Box {
            min: Vec3::new(-0.08, -0.08, 0.0),
            max: Vec3::new(0.08, 0.08, 0.09),
        },
        ..DipoleParams::default()
    };
    let fit = localize(&ch, &y, &boxed).unwrap();
    assert!((fit.position - d.position).norm() < 1e-9);
}

#[test]
fn nan_and_masked_channels_are_excluded() {
    let ch = helmet();
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let d = sources(&mut rng, 1)[0];
    let mut y = data(&ch, &d);
    y[3] = f64::NAN;
    y[10] = f64::NAN;
    // Corrupt two channels and mask them out.
    y[20] *= 50.0;
    y[31] = -y[31];
    let mut mask = vec![true; ch.len()];
    mask[20] = false;
    mask[31] = false;
    let params = DipoleParams {
        mask: Some(mask),
        ..DipoleParams::default()
    };
    let fit = localize(&ch, &y, &params).unwrap();
    assert!((fit.position - d.position).norm() < 1e-9);
    assert_eq!(fit.used.iter().filter(|&&u| u).count(), 44);
    assert!(!fit.used[3] && !fit.used[10] && !fit.used[20] && !fit.used[31]);
    // Without the mask the corrupted channels spoil the fit, and min_gof rejects it.
    let strict = DipoleParams {
        min_gof: 0.999,
        ..DipoleParams::default()
    };
    assert!(matches!(
        localize(&ch, &y, &strict),
        Err(Error::Numerical(_))
    ));
}

#[test]
fn bad_inputs_are_errors() {
    let ch = helmet();
    let mut rng = ChaCha8Rng::seed_from_u64(6);
    let d = sources(&mut rng, 1)[0];
    let y = data(&ch, &d);
    let p = DipoleParams::default();
    assert!(matches!(
        localize(&ch, &y[..40], &p),
        Err(Error::Inconsistent(_))
    ));
    assert!(matches!(
        localize(&ch[..5], &y[..5], &p),
        Err(Error::NotEnoughData(_))
    ));
    assert!(matches!(
        localize(&ch, &vec![0.0; ch.len()], &p),
        Err(Error::NotEnoughData(_))
    ));
    let mut nan_y = y.clone();
    nan_y.iter_mut().skip(4).for_each(|v| *v = f64::NAN);
    assert!(matches!(
        localize(&ch, &nan_y, &p),
        Err(Error::NotEnoughData(_))
    ));
    let bad_mask = DipoleParams {
        mask: Some(vec![true; 3]),
        ..DipoleParams::default()
    };
    assert!(matches!(
        localize(&ch, &y, &bad_mask),
        Err(Error::Inconsistent(_))
    ));
    for bad in [
        DipoleParams {
            spacing: 0.0,
            ..DipoleParams::default()
        },
        DipoleParams {
            spacing: 1e-6,
            coarse_spacing: 0.0,
            ..DipoleParams::default()
        },
        DipoleParams {
            noise_sd: Some(-1.0),
            ..DipoleParams::default()
        },
        DipoleParams {
            region: SearchRegion::SensorBox { margin: -1.0 },
            ..DipoleParams::default()
        },
        DipoleParams {
            ambiguity_ratio: 0.5,
            ..DipoleParams::default()
        },
        DipoleParams {
            side: Side::Toward(Vec3::zeros()),
            ..DipoleParams::default()
        },
    ] {
        assert!(
            matches!(localize(&ch, &y, &bad), Err(Error::InvalidOption(_))),
            "{bad:?}"
        );
    }
    let mut bad_ch = ch.clone();
    bad_ch[7].axis = Vec3::zeros();
    assert!(matches!(
        localize(&bad_ch, &y, &p),
        Err(Error::InvalidOption(_))
    ));
}

/// Not an assertion: prints the time per dipole (run with `--release -- --nocapture`).
#[test]
fn timing_per_dipole() {
    let ch = helmet();
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let srcs = sources(&mut rng, 50);
    let ys: Vec<Vec<f64>> = srcs.iter().map(|d| data(&ch, d)).collect();
    let params = DipoleParams::default();
    let t = Instant::now();
    let mut evals = 0;
    for y in &ys {
        evals += localize(&ch, y, &params).unwrap().evaluations;
    }
    let per = t.elapsed().as_secs_f64() / ys.len() as f64;
    let t = Instant::now();
    for y in &ys {
        grid_search(&ch, y, &params).unwrap();
    }
    let grid = t.elapsed().as_secs_f64() / ys.len() as f64;
    println!(
        "localize: {:.3} ms per dipole (grid search {:.3} ms), {:.1} LM evaluations on average",
        per * 1e3,
        grid * 1e3,
        evals as f64 / ys.len() as f64
    );
}

/// The paper phantom (sim::paper) with the TRUE OPM geometry: channels and per-source data.
fn paper_phantom(
    seed: u64,
) -> (
    coilcal_sim::paper::PaperLab,
    Vec<SensorChannel>,
    Vec<Vec<f64>>,
) {
    let lab = coilcal_sim::paper::PaperLab::new(&coilcal_sim::paper::PaperConfig {
        seed,
        ..Default::default()
    })
    .unwrap();
    let chans: Vec<SensorChannel> = lab
        .opm
        .iter()
        .map(|c| SensorChannel::new(c.position, c.axis, c.gain))
        .collect();
    let (_, _, values) = lab.phantom();
    let ys = (0..lab.phantom.len())
        .map(|s| values.iter().map(|v| v[s]).collect())
        .collect();
    (lab, chans, ys)
}

/// Regression: with the default region, 4 of 9 dipoles landed ~10 cm away on the mirror side (gof
/// 0.96–0.99) because the 4 refined coarse points were neighbours in the mirror basin.
#[test]
fn paper_phantom_true_geometry_default_region_finds_the_global_best() {
    for seed in [1u64, 2, 7] {
        let (lab, chans, ys) = paper_phantom(seed);
        for (src, y) in lab.phantom.iter().zip(&ys) {
            let fit = localize(&chans, y, &DipoleParams::default()).unwrap();
            let truth = DipoleProblem::new(&chans, y, src.position, src.moment).unwrap();
            let y2: f64 = y.iter().map(|v| v * v).sum();
            let truth_gof = 1.0 - truth.residual_norm().powi(2) / y2;
            let err = (fit.position - src.position).norm();
            assert!(
                err < 5e-5,
                "seed {seed} {}: {err} m, gof {}",
                src.name,
                fit.gof
            );
            assert!(
                fit.gof >= truth_gof - 1e-12,
                "{} < truth {truth_gof}",
                fit.gof
            );
            // The curved array and the small noise single the true side out: no tie.
            assert!(fit.rivals.is_empty(), "{:?}", fit.rivals);
            assert!(!fit.at_region_boundary);
        }
    }
}

/// Channels measuring x and z on a 7 × 7 plane y = 0 of 1 cm pitch: the exact mirror case.
fn planar_tangential() -> Vec<SensorChannel> {
    let mut out = Vec::new();
    for i in -3..=3 {
        for j in -3..=3 {
            let p = Vec3::new(i as f64 * 0.01, 0.0, j as f64 * 0.01);
            out.push(SensorChannel::new(p, Vec3::x(), GAIN));
            out.push(SensorChannel::new(p, Vec3::z(), GAIN));
        }
    }
    out
}

#[test]
fn mirror_tie_of_a_planar_tangential_array_is_reported_and_the_side_rule_chooses() {
    let ch = planar_tangential();
    let d = Dipole::new(
        Vec3::new(0.005, -0.03, -0.004),
        Vec3::new(2e-7, 0.5e-7, -1e-7),
    );
    let mirror = Vec3::new(d.position.x, -d.position.y, d.position.z);
    let y = data(&ch, &d);
    let with = |side| DipoleParams {
        side,
        ..DipoleParams::default()
    };
    // Below the array (−y): the truth; above it: the mirror; each names the other as its rival.
    for (dir, want, other) in [(-1.0, d.position, mirror), (1.0, mirror, d.position)] {
        let fit = localize(&ch, &y, &with(Side::Toward(Vec3::y() * dir))).unwrap();
        assert!((fit.position - want).norm() < 1e-6, "{:?}", fit.position);
        assert_eq!(fit.rivals.len(), 1, "{:?}", fit.rivals);
        assert!((fit.rivals[0].position - other).norm() < 1e-6);
        assert!(fit.gof > 1.0 - 1e-9 && fit.rivals[0].gof > 1.0 - 1e-9);
    }
    // A flat array has no head side: the tie is an error that names both candidates.
    match localize(&ch, &y, &with(Side::Head)) {
        Err(Error::Unidentifiable(m)) => {
            assert!(m.contains("-0.0300") && m.contains("0.0300"), "{m}")
        }
        other => panic!("{other:?}"),
    }
    assert!(
        array_centre_of_curvature(&ch.iter().map(|c| c.position).collect::<Vec<_>>()).is_none()
    );
    // BestFit reports one of the two and the other as rival.
    let fit = localize(&ch, &y, &with(Side::BestFit)).unwrap();
    assert_eq!(fit.rivals.len(), 1);
}

#[test]
fn head_side_rule_picks_the_concave_side_of_a_curved_array_when_noise_ties_the_mirror() {
    let (lab, chans, _) = paper_phantom(3);
    let centre = array_centre_of_curvature(&chans.iter().map(|c| c.position).collect::<Vec<_>>())
        .expect("the paper array is curved");
    // The slots sit on a sphere of radius 0.1 m about the head centre.
    let head = Vec3::from(lab.config.array.centre) - Vec3::y() * lab.config.array.radius;
    assert!((centre - head).norm() < 0.01, "{centre:?} vs {head:?}");
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let mut ties = 0;
    for src in &lab.phantom {
        let d = Dipole::new(src.position, src.moment);
        let clean = data(&chans, &d);
        let rms = (clean.iter().map(|v| v * v).sum::<f64>() / clean.len() as f64).sqrt();
        // Noise of 20 % of the signal RMS: the weak curvature no longer decides.
        let y: Vec<f64> = clean
            .iter()
            .map(|v| v + 0.2 * rms * rng.sample::<f64, _>(StandardNormal))
            .collect();
        let fit = localize(&chans, &y, &DipoleParams::default()).unwrap();
        assert!(
            (fit.position - src.position).norm() < 0.02,
            "{}: {:?}",
            src.name,
            fit.position
        );
        if let Some(r) = fit.rivals.first() {
            ties += 1;
            // The rival is on the far side of the array and farther from the head centre.
            assert!((r.position - centre).norm() > (fit.position - centre).norm());
            let away = localize(
                &chans,
                &y,
                &DipoleParams {
                    side: Side::Away,
                    ..DipoleParams::default()
                },
            )
            .unwrap();
            assert!((away.position - r.position).norm() < 1e-6);
        }
    }
    assert!(
        ties >= 3,
        "only {ties} of 9 sources tied; the test needs ties"
    );
}

#[test]
fn region_bounds_the_result_and_flags_the_boundary() {
    let ch = helmet();
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    let d = sources(&mut rng, 1)[0];
    let y = data(&ch, &d);
    // A box that stops 1 cm short of the source in z.
    let top = d.position.z - 0.01;
    let (min, max) = (Vec3::new(-0.1, -0.1, -0.05), Vec3::new(0.1, 0.1, top));
    let fit = localize(
        &ch,
        &y,
        &DipoleParams {
            region: SearchRegion::Box { min, max },
            ..DipoleParams::default()
        },
    )
    .unwrap();
    assert!(
        (0..3).all(|k| min[k] <= fit.position[k] && fit.position[k] <= max[k]),
        "{:?}",
        fit.position
    );
    assert!(fit.at_region_boundary);
    assert!((fit.position.z - top).abs() < 1e-4, "{:?}", fit.position);
    assert!(fit.gof < 1.0 - 1e-6);
    // The free fit, in a region that holds the source, is not flagged.
    let free = localize(&ch, &y, &DipoleParams::default()).unwrap();
    assert!(!free.at_region_boundary && (free.position - d.position).norm() < 1e-9);
}

#[test]
fn six_channels_give_zero_dof_and_no_uncertainty() {
    let ch = helmet();
    let mut rng = ChaCha8Rng::seed_from_u64(13);
    let d = sources(&mut rng, 1)[0];
    let y = data(&ch, &d);
    let mut mask = vec![false; ch.len()];
    for i in [0, 9, 17, 26, 35, 47] {
        mask[i] = true;
    }
    let fit = localize(
        &ch,
        &y,
        &DipoleParams {
            mask: Some(mask),
            ..DipoleParams::default()
        },
    )
    .unwrap();
    assert_eq!(fit.dof, 0);
    assert!(fit.sd_position.is_none());
    assert_eq!(localize(&ch, &y, &DipoleParams::default()).unwrap().dof, 42);
}

#[test]
fn array_centre_of_curvature_recovers_a_sphere() {
    let ch = helmet();
    let pts: Vec<Vec3> = ch
        .iter()
        .map(|c| c.position + Vec3::new(0.01, -0.02, 0.03))
        .collect();
    let c = array_centre_of_curvature(&pts).unwrap();
    assert!((c - Vec3::new(0.01, -0.02, 0.03)).norm() < 1e-12, "{c:?}");
}

/// `sites` sensors on a spherical cap of radius 0.1 m (polar angle up to 0.6 rad about +y,
/// Fibonacci spiral), each with two tangential channels.
fn dense_cap(sites: usize) -> Vec<SensorChannel> {
    let golden = PI * (3.0 - 5f64.sqrt());
    let mut out = Vec::with_capacity(2 * sites);
    for k in 0..sites {
        let y = 1.0 - (1.0 - 0.6f64.cos()) * (k as f64 + 0.5) / sites as f64;
        let s = (1.0 - y * y).sqrt();
        let phi = golden * k as f64;
        let u = Vec3::new(s * phi.cos(), y, s * phi.sin());
        let e1 = (Vec3::x() - u * u.x).normalize();
        out.push(SensorChannel::new(u * 0.1, e1, GAIN));
        out.push(SensorChannel::new(u * 0.1, u.cross(&e1), GAIN));
    }
    out
}

/// The sums over channels run in parallel in fixed chunks of 4096 channels added in order: with
/// more channels than one chunk, the fit on one thread and on two is the same to the last bit,
/// and it recovers the source.
#[test]
fn localize_on_many_channels_is_bitwise_identical_on_one_and_two_threads() {
    let ch = dense_cap(5000);
    let d = Dipole::new(Vec3::new(0.005, 0.055, 0.003), Vec3::new(2e-8, 0.0, 1e-8));
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let sd = 20e-15 * GAIN;
    let y: Vec<f64> = data(&ch, &d)
        .iter()
        .map(|v| v + sd * rng.sample::<f64, _>(StandardNormal))
        .collect();
    let params = DipoleParams {
        noise_sd: Some(sd),
        ..DipoleParams::default()
    };
    let on = |threads: usize| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| localize(&ch, &y, &params).unwrap())
    };
    let (one, two) = (on(1), on(2));
    assert_eq!(one, two);
    let err = (one.position - d.position).norm();
    let sd_pos = one.sd_position.unwrap();
    assert!(err < 5.0 * sd_pos.max(1e-9), "error {err} m, sd {sd_pos} m");
    assert!(one.converged && one.rivals.is_empty());
}

/// Outlier rejection drops exactly the channels whose data were corrupted (a dead and a mis-wired
/// one), recovers the noise-limited position, keeps every channel of clean data, and refuses K ≤ 1.
#[test]
fn outlier_rejection_drops_the_corrupted_channels_and_only_them() {
    let ch = helmet();
    let mut rng = ChaCha8Rng::seed_from_u64(31);
    let sd_v = 20e-15 * GAIN;
    let params = DipoleParams::default();
    for d in sources(&mut rng, 6) {
        let clean: Vec<f64> = data(&ch, &d)
            .iter()
            .map(|v| v + sd_v * rng.sample::<f64, _>(StandardNormal))
            .collect();
        let (fit, rejected) = localize_rejecting(&ch, &clean, &params, 5.0).unwrap();
        assert!(rejected.is_empty(), "clean data lost channels {rejected:?}");
        assert!((fit.position - d.position).norm() < 5e-5);

        let peak = clean.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        let mut bad = clean.clone();
        bad[7] = 0.0; // a dead channel
        bad[30] = -bad[30] + 0.5 * peak; // a sign flip plus an offset
        let plain = localize(&ch, &bad, &params).unwrap();
        let (fit, rejected) = localize_rejecting(&ch, &bad, &params, 5.0).unwrap();
        // A corruption far above the noise must go; nothing but the corrupted channels may.
        for i in [7, 30] {
            if (clean[i] - bad[i]).abs() > 20.0 * sd_v {
                assert!(
                    rejected.contains(&i),
                    "channel {i} kept: rejected {rejected:?}"
                );
                assert!(!fit.used[i]);
            }
        }
        assert!(rejected.iter().all(|i| [7, 30].contains(i)), "{rejected:?}");
        let e_plain = (plain.position - d.position).norm();
        let e_rej = (fit.position - d.position).norm();
        assert!(
            e_rej < 5e-5,
            "after rejection {e_rej} m (without {e_plain} m)"
        );
    }
    for k in [1.0, 0.5, f64::INFINITY, f64::NAN] {
        assert!(matches!(
            localize_rejecting(&ch, &data(&ch, &sources(&mut rng, 1)[0]), &params, k),
            Err(Error::InvalidOption(_))
        ));
    }
}
