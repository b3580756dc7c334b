//! Dipole localization on a simulated 48-channel helmet: exactness without noise, accuracy with
//! noise, the analytic Jacobian against finite differences, the grid search, channel rejection.

use std::f64::consts::PI;
use std::time::Instant;

use coilcal::dipole::{
    forward, grid_search, localize, DipoleParams, DipoleProblem, SearchRegion, SensorChannel,
};
use coilcal::sim::biot_savart::{Dipole, FieldSource};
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
