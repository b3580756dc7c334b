//! Umeyama alignment: exact recovery of known transforms, noise, reflections, degenerate sets.

use coilcal::align::{umeyama, Similarity};
use coilcal::{Error, Mat3, Vec3};
use nalgebra::{Quaternion, UnitQuaternion};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

fn random_rotation(rng: &mut ChaCha8Rng) -> Mat3 {
    let q = Quaternion::new(
        rng.sample::<f64, _>(StandardNormal),
        rng.sample(StandardNormal),
        rng.sample(StandardNormal),
        rng.sample(StandardNormal),
    );
    UnitQuaternion::from_quaternion(q)
        .to_rotation_matrix()
        .into_inner()
}

fn random_points(rng: &mut ChaCha8Rng, n: usize, size: f64) -> Vec<Vec3> {
    (0..n)
        .map(|_| {
            Vec3::new(
                rng.random_range(-size..size),
                rng.random_range(-size..size),
                rng.random_range(-size..size),
            )
        })
        .collect()
}

fn assert_proper(r: &Mat3) {
    assert!(
        (r.determinant() - 1.0).abs() < 1e-12,
        "det {}",
        r.determinant()
    );
    assert!((r.transpose() * r - Mat3::identity()).abs().max() < 1e-12);
}

#[test]
fn recovers_random_rigid_transforms() {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    for n in [3, 4, 10, 50] {
        for _ in 0..20 {
            let r = random_rotation(&mut rng);
            let t = Vec3::new(0.3, -0.2, 0.05) + random_points(&mut rng, 1, 0.1)[0];
            let src = random_points(&mut rng, n, 0.1);
            let dst: Vec<Vec3> = src.iter().map(|p| r * p + t).collect();
            let s = umeyama(&src, &dst, false).unwrap();
            assert_proper(&s.rotation);
            assert!((s.rotation - r).abs().max() < 1e-12, "n {n}");
            assert!((s.translation - t).norm() < 1e-13);
            assert_eq!(s.scale, 1.0);
            assert!(s.rms < 1e-14, "rms {}", s.rms);
        }
    }
}

#[test]
fn recovers_random_similarity_transforms() {
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    for _ in 0..20 {
        let r = random_rotation(&mut rng);
        let c = rng.random_range(0.5..2.0);
        let t = random_points(&mut rng, 1, 0.5)[0];
        let src = random_points(&mut rng, 8, 0.1);
        let dst: Vec<Vec3> = src.iter().map(|p| r * p * c + t).collect();
        let s = umeyama(&src, &dst, true).unwrap();
        assert_proper(&s.rotation);
        assert!((s.rotation - r).abs().max() < 1e-12);
        assert!((s.scale - c).abs() < 1e-12 * c);
        assert!((s.translation - t).norm() < 1e-13);
        assert!(s.rms < 1e-14);
        for (p, q) in src.iter().zip(&dst) {
            assert!((s.apply(p) - q).norm() < 1e-14);
        }
        let d = Vec3::new(0.0, 0.6, 0.8);
        assert!((s.rotate(&d) - r * d).norm() < 1e-12);
        // The inverse maps the target back onto the source.
        let inv = s.inverse();
        for (p, q) in src.iter().zip(&dst) {
            assert!((inv.apply(q) - p).norm() < 1e-14);
        }
    }
}

#[test]
fn noisy_points_give_small_residual_and_rotation_error() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let sd = 1e-4; // 0.1 mm
    let n = 30;
    let r = random_rotation(&mut rng);
    let t = Vec3::new(0.01, 0.02, -0.03);
    let src = random_points(&mut rng, n, 0.1);
    let dst: Vec<Vec3> = src
        .iter()
        .map(|p| {
            let e = Vec3::from_fn(|_, _| sd * rng.sample::<f64, _>(StandardNormal));
            r * p + t + e
        })
        .collect();
    let s = umeyama(&src, &dst, false).unwrap();
    assert_proper(&s.rotation);
    // E[rms²] = 3 sd² (n − 6)/n for a rigid fit.
    let expected = sd * (3.0 * (n as f64 - 6.0) / n as f64).sqrt();
    assert!(
        s.rms > 0.5 * expected && s.rms < 1.5 * expected,
        "rms {} expected {expected}",
        s.rms
    );
    let err = Similarity {
        rotation: s.rotation * r.transpose(),
        ..s
    };
    assert!(err.angle() < 5e-3, "rotation error {} rad", err.angle());
    assert!((s.translation - t).norm() < 1e-3);
    let d = s.distances(&src, &dst);
    let rms = (d.iter().map(|x| x * x).sum::<f64>() / n as f64).sqrt();
    assert!((rms - s.rms).abs() < 1e-15);
}

#[test]
fn reflected_target_gives_a_proper_rotation() {
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let mirror = Mat3::from_diagonal(&Vec3::new(-1.0, 1.0, 1.0));
    for with_scale in [false, true] {
        let r = random_rotation(&mut rng);
        let src = random_points(&mut rng, 12, 0.1);
        let dst: Vec<Vec3> = src.iter().map(|p| r * mirror * p).collect();
        let s = umeyama(&src, &dst, with_scale).unwrap();
        assert_proper(&s.rotation);
        // A mirror image of a 3D set cannot be matched by a rotation.
        assert!(s.rms > 1e-3, "rms {}", s.rms);
        // The unconstrained orthogonal optimum U Vᵀ would be the reflection r·mirror itself.
        assert!((s.rotation - r * mirror).abs().max() > 0.1);
    }
    // Coplanar points mirrored through their plane are matched exactly by a rotation (rank Σ = 2).
    let src = vec![
        Vec3::new(0.0, 0.0, 0.0),
        Vec3::new(0.1, 0.0, 0.0),
        Vec3::new(0.03, 0.07, 0.0),
        Vec3::new(-0.02, 0.05, 0.0),
    ];
    let r = random_rotation(&mut rng);
    let flip = Mat3::from_diagonal(&Vec3::new(1.0, 1.0, -1.0));
    let dst: Vec<Vec3> = src.iter().map(|p| r * flip * p).collect();
    let s = umeyama(&src, &dst, false).unwrap();
    assert_proper(&s.rotation);
    assert!(s.rms < 1e-15, "rms {}", s.rms);
}

#[test]
fn degenerate_inputs_are_errors() {
    let line: Vec<Vec3> = (0..5)
        .map(|i| Vec3::new(1.0, 2.0, 3.0) * (0.01 * i as f64))
        .collect();
    let other: Vec<Vec3> = (0..5)
        .map(|i| Vec3::new(i as f64, (i * i) as f64, 1.0))
        .collect();
    assert!(matches!(
        umeyama(&line, &other, false),
        Err(Error::Unidentifiable(_))
    ));
    assert!(matches!(
        umeyama(&other, &line, true),
        Err(Error::Unidentifiable(_))
    ));
    let same = vec![Vec3::new(1.0, 1.0, 1.0); 4];
    assert!(matches!(
        umeyama(&same, &other[..4], false),
        Err(Error::Unidentifiable(_))
    ));
    assert!(matches!(
        umeyama(&other[..2], &other[..2], false),
        Err(Error::NotEnoughData(_))
    ));
    assert!(matches!(
        umeyama(&other[..4], &other, false),
        Err(Error::Inconsistent(_))
    ));
    let mut bad = other.clone();
    bad[2].y = f64::NAN;
    assert!(matches!(
        umeyama(&bad, &other, false),
        Err(Error::InvalidOption(_))
    ));
}

/// A triaxial probe: three channels on one line (collinear, so positions alone leave the roll free)
/// with orthogonal axes.
fn probe() -> (Vec<Vec3>, Vec<Vec3>) {
    (
        [-0.02, 0.0, 0.02].map(|z| Vec3::new(0.0, 0.0, z)).to_vec(),
        vec![Vec3::x(), Vec3::y(), Vec3::z()],
    )
}

#[test]
fn rigid_with_axes_recovers_a_collinear_probe_pose_that_positions_alone_cannot() {
    use coilcal::align::rigid_with_axes;
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let (points, axes) = probe();
    assert!(matches!(
        umeyama(&points, &points, false),
        Err(Error::Unidentifiable(_))
    ));
    for _ in 0..20 {
        let r = random_rotation(&mut rng);
        let t = Vec3::new(
            rng.random_range(-0.1..0.1),
            rng.random_range(-0.1..0.1),
            rng.random_range(-0.1..0.1),
        );
        let target: Vec<Vec3> = points.iter().map(|p| r * p + t).collect();
        let target_axes: Vec<Vec3> = axes.iter().map(|a| r * a).collect();
        for length in [0.01, 1.0] {
            let fit = rigid_with_axes(&points, &axes, &target, &target_axes, length).unwrap();
            assert_proper(&fit.rotation);
            assert!((fit.rotation - r).abs().max() < 1e-12);
            assert!((fit.translation - t).norm() < 1e-12);
            assert!(fit.rms < 1e-12);
        }
    }
}

#[test]
fn rigid_with_axes_minimises_its_stated_cost() {
    use coilcal::align::rigid_with_axes;
    // Perturbed targets: the returned pose is a minimum of Σ|y − (R x + t)|² + ℓ² Σ|m − R n|²; any
    // small rotation or translation away from it costs more.
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    let (points, axes) = probe();
    let noise = |rng: &mut ChaCha8Rng, s: f64| {
        Vec3::new(
            rng.sample::<f64, _>(StandardNormal),
            rng.sample(StandardNormal),
            rng.sample(StandardNormal),
        ) * s
    };
    let target: Vec<Vec3> = points.iter().map(|p| p + noise(&mut rng, 1e-3)).collect();
    let target_axes: Vec<Vec3> = axes
        .iter()
        .map(|a| (a + noise(&mut rng, 0.01)).normalize())
        .collect();
    let length = 0.05;
    let cost = |r: &Mat3, t: &Vec3| {
        points
            .iter()
            .zip(&target)
            .map(|(x, y)| (y - (r * x + t)).norm_squared())
            .sum::<f64>()
            + length
                * length
                * axes
                    .iter()
                    .zip(&target_axes)
                    .map(|(n, m)| (m - r * n).norm_squared())
                    .sum::<f64>()
    };
    let fit = rigid_with_axes(&points, &axes, &target, &target_axes, length).unwrap();
    let best = cost(&fit.rotation, &fit.translation);
    for k in 0..3 {
        let mut w = Vec3::zeros();
        w[k] = 1e-4;
        for sign in [-1.0, 1.0] {
            let dr = nalgebra::Rotation3::new(w * sign).into_inner();
            assert!(cost(&(dr * fit.rotation), &fit.translation) > best);
            assert!(cost(&fit.rotation, &(fit.translation + w * sign)) > best);
        }
    }
}

#[test]
fn rigid_with_axes_refuses_what_does_not_fix_a_rotation() {
    use coilcal::align::rigid_with_axes;
    let p = [Vec3::zeros()];
    let a = [Vec3::z()];
    assert!(matches!(
        rigid_with_axes(&p, &a, &p, &a, 1.0),
        Err(Error::Unidentifiable(_))
    ));
    assert!(matches!(
        rigid_with_axes(&p, &a, &p, &a, 0.0),
        Err(Error::InvalidOption(_))
    ));
    assert!(matches!(
        rigid_with_axes(&p, &a, &[], &a, 1.0),
        Err(Error::Inconsistent(_))
    ));
}
