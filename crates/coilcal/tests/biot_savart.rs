//! Integration tests of `coilcal::field::biot_savart`: conformance with magpylib, closed forms, limits,
//! Jacobians against finite differences, and the behaviour on the axis and at singular points.

use coilcal::field::biot_savart::{
    CircularLoop, Dipole, FieldSource, Polyline, Segment, Superposition, MU0_CODATA,
};
use coilcal::{Mat3, Vec3, MU0};
use proptest::prelude::*;
use proptest::test_runner::RngSeed;

fn v(x: f64, y: f64, z: f64) -> Vec3 {
    Vec3::new(x, y, z)
}

/// The three sources described in the header of `tests/data/biot_savart_magpylib.tsv`.
fn magpylib_source(name: &str) -> Box<dyn FieldSource> {
    match name {
        "circle" => Box::new(CircularLoop::new(v(0.01, -0.02, 0.6), Vec3::z(), 0.28, 1.0).unwrap()),
        "square" => Box::new(Polyline::new(
            vec![
                v(0.3, -0.1, -0.2),
                v(0.3, 0.1, -0.2),
                v(0.3, 0.1, 0.2),
                v(0.3, -0.1, 0.2),
            ],
            true,
            1.0,
        )),
        "dipole" => Box::new(Dipole::new(v(0.0, 0.01, -0.04), v(1e-7, -2e-7, 3e-7))),
        other => panic!("unknown source {other}"),
    }
}

/// Per-point relative errors |B − B_ref| / |B_ref| and errors relative to max |B_ref| per source.
#[test]
fn matches_magpylib() {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/data/biot_savart_magpylib.tsv"
    );
    let text = std::fs::read_to_string(path).unwrap();
    let mut rows: Vec<(String, Vec3, Vec3)> = Vec::new();
    for line in text.lines() {
        if line.starts_with('#') || line.starts_with("source") || line.trim().is_empty() {
            continue;
        }
        let f: Vec<&str> = line.split('\t').collect();
        assert_eq!(f.len(), 7, "bad line {line}");
        let n: Vec<f64> = f[1..].iter().map(|s| s.parse().unwrap()).collect();
        rows.push((f[0].to_string(), v(n[0], n[1], n[2]), v(n[3], n[4], n[5])));
    }
    assert_eq!(rows.len(), 90);
    // magpylib multiplies by scipy's CODATA 2022 μ0; our sources use 4π·10⁻⁷.
    let scale = MU0_CODATA / MU0;
    for name in ["circle", "square", "dipole"] {
        let src = magpylib_source(name);
        let these: Vec<_> = rows.iter().filter(|r| r.0 == name).collect();
        assert_eq!(these.len(), 30);
        let bmax = these.iter().map(|r| r.2.norm()).fold(0.0, f64::max);
        let (mut worst_point, mut worst_max) = (0.0_f64, 0.0_f64);
        for (_, r, b_ref) in &these {
            let b = src.field(r) * scale;
            let (b2, _) = src.field_and_jacobian(r);
            assert!((b2 * scale - b).norm() <= 1e-15 * b.norm());
            let err = (b - b_ref).norm();
            worst_point = worst_point.max(err / b_ref.norm());
            worst_max = worst_max.max(err / bmax);
        }
        println!("{name}: worst per-point relative error {worst_point:.2e}, relative to max |B| {worst_max:.2e}");
        // Per-point relative error is the stricter criterion; it passes with a wide margin.
        assert!(worst_point <= 1e-9, "{name}: {worst_point:e}");
    }
}

#[test]
fn loop_on_axis_closed_form() {
    let (a, i) = (0.37, 2.5);
    let n = v(0.2, -0.4, 0.9).normalize();
    let c = v(0.1, 0.2, -0.3);
    let lp = CircularLoop::new(c, n * 3.0, a, i).unwrap();
    assert!((lp.normal - n).norm() < 1e-15);
    for &z in &[0.0, 1e-9, 0.01, -0.2, 0.37, 1.3, -7.0, 100.0] {
        let exact = MU0 * i * a * a / (2.0 * (a * a + z * z).powf(1.5));
        let (b, jac) = lp.field_and_jacobian(&(c + n * z));
        assert!(
            (b - n * exact).norm() <= 1e-14 * exact,
            "z {z}: {b} vs {exact}"
        );
        assert_eq!(b, lp.field(&(c + n * z)));
        // dB_z/dz on the axis, and the transverse part −½ dB_z/dz (I − nnᵀ).
        let dbz = -3.0 * MU0 * i * a * a * z / (2.0 * (a * a + z * z).powf(2.5));
        let expect =
            n * n.transpose() * dbz + (Mat3::identity() - n * n.transpose()) * (-0.5 * dbz);
        assert!(
            (jac - expect).norm() <= 1e-14 * (exact / a),
            "z {z}: {jac} vs {expect}"
        );
    }
}

/// Relative error of a regular N-gon against the loop, at points near and far (m on both sides of
/// the series / closed-form switch).
fn polygon_error(lp: &CircularLoop, sides: usize, points: &[Vec3]) -> f64 {
    let poly =
        Polyline::regular_polygon(lp.centre, lp.normal, lp.radius, sides, lp.current).unwrap();
    points
        .iter()
        .map(|p| {
            let (b, j) = lp.field_and_jacobian(p);
            let (bp, jp) = poly.field_and_jacobian(p);
            // J vanishes at the centre: compare it on the scale |B|/a.
            ((b - bp).norm() / b.norm()).max((j - jp).norm() / j.norm().max(b.norm() / lp.radius))
        })
        .fold(0.0, f64::max)
}

#[test]
fn loop_is_limit_of_polygons() {
    let lp = CircularLoop::new(v(0.05, -0.1, 0.2), v(1.0, 1.0, 0.5), 0.4, 1.5).unwrap();
    let (u, w) = {
        let a = lp.normal.cross(&Vec3::x()).normalize();
        (a, lp.normal.cross(&a))
    };
    // (ρ/a, z/a) pairs from near the wire (m ≈ 0.99) to the axis and far away.
    let rz = [
        (0.8, 0.1),
        (1.2, -0.15),
        (0.5, 0.3),
        (0.0, 0.0),
        (0.3, -1.0),
        (2.0, 2.0),
        (0.1, 5.0),
    ];
    let points: Vec<Vec3> = rz
        .iter()
        .enumerate()
        .map(|(k, &(r, z))| {
            let t = 0.7 * k as f64;
            lp.centre + (u * t.cos() + w * t.sin()) * (r * lp.radius) + lp.normal * (z * lp.radius)
        })
        .collect();
    let errs: Vec<f64> = [250, 500, 1000, 2000]
        .iter()
        .map(|&n| polygon_error(&lp, n, &points))
        .collect();
    println!("polygon errors {errs:?}");
    for w in errs.windows(2) {
        let ratio = w[0] / w[1];
        assert!(
            (3.9..4.1).contains(&ratio),
            "error ratio {ratio}, errors {errs:?}"
        );
    }
    assert!(errs[3] < 1e-5, "{errs:?}");
}

#[test]
fn small_loop_far_field_is_dipole() {
    let a = 1e-3;
    let lp = CircularLoop::new(v(0.01, 0.02, -0.03), v(-0.3, 0.5, 0.8), a, 3.0).unwrap();
    let m = lp.dipole_moment();
    assert!((m.norm() - 3.0 * std::f64::consts::PI * a * a).abs() < 1e-20);
    let dip = Dipole::new(lp.centre, m);
    for dir in [
        v(1.0, 0.0, 0.0),
        v(0.0, 0.0, 1.0),
        v(0.3, -0.7, 0.2),
        lp.normal,
        lp.normal.cross(&Vec3::y()),
    ] {
        let r = lp.centre + dir.normalize() * 1.0;
        let (b, j) = lp.field_and_jacobian(&r);
        let (bd, jd) = dip.field_and_jacobian(&r);
        // The next multipole is O((a/r)²) = 1e-6 relative.
        assert!((b - bd).norm() <= 5e-6 * bd.norm(), "{b} vs {bd}");
        assert!((j - jd).norm() <= 5e-6 * jd.norm(), "{j} vs {jd}");
    }
}

#[test]
fn long_segment_is_infinite_wire_and_zero_on_extension() {
    let i = 2.0;
    let s = Segment::new(v(0.0, 0.0, -1e4), v(0.0, 0.0, 1e4), i);
    let d = 0.05;
    let b = s.field(&v(d, 0.0, 0.3));
    let exact = MU0 * i / (2.0 * std::f64::consts::PI * d);
    assert!((b - v(0.0, exact, 0.0)).norm() <= 1e-8 * exact, "{b}");
    // On the line beyond the ends the field vanishes; finite Jacobian there.
    let (b, j) = s.field_and_jacobian(&v(0.0, 0.0, 2e4));
    assert_eq!(b, Vec3::zeros());
    assert!(j.iter().all(|x| x.is_finite()));
}

#[test]
fn rectangle_and_superposition() {
    let r = Polyline::rectangle(
        v(0.0, 0.0, 0.1),
        v(2.0, 0.0, 0.0),
        v(0.3, 1.0, 0.0),
        0.4,
        0.2,
        1.0,
    )
    .unwrap();
    assert_eq!(r.vertices.len(), 4);
    assert_eq!(r.segments().count(), 4);
    assert!((r.vertices[0] - v(-0.2, -0.1, 0.1)).norm() < 1e-15);
    assert!((r.vertices[2] - v(0.2, 0.1, 0.1)).norm() < 1e-15);
    // Counter-clockwise seen from +z: field at the centre along +z.
    let b = r.field(&v(0.0, 0.0, 0.1));
    assert!(b.z > 0.0 && b.x.abs() < 1e-20 && b.y.abs() < 1e-20);
    // Bad input is an error, not a panic.
    assert!(Polyline::rectangle(Vec3::zeros(), Vec3::x(), Vec3::x() * 2.0, 1.0, 1.0, 1.0).is_err());
    assert!(Polyline::rectangle(Vec3::zeros(), Vec3::zeros(), Vec3::y(), 1.0, 1.0, 1.0).is_err());
    assert!(Polyline::rectangle(Vec3::zeros(), Vec3::x(), Vec3::y(), -1.0, 1.0, 1.0).is_err());
    assert!(CircularLoop::new(Vec3::zeros(), Vec3::zeros(), 1.0, 1.0).is_err());
    assert!(CircularLoop::new(Vec3::zeros(), Vec3::z(), 0.0, 1.0).is_err());
    assert!(CircularLoop::new(Vec3::zeros(), v(f64::NAN, 0.0, 1.0), 1.0, 1.0).is_err());
    assert!(Polyline::regular_polygon(Vec3::zeros(), Vec3::z(), 1.0, 2, 1.0).is_err());
    // An open polyline with < 2 vertices has no segments and no field.
    let empty = Polyline::new(vec![Vec3::x()], false, 1.0);
    assert_eq!(empty.segments().count(), 0);
    assert_eq!(empty.field(&Vec3::zeros()), Vec3::zeros());

    let lp = CircularLoop::new(v(0.0, 0.0, -0.5), Vec3::z(), 0.3, -1.0).unwrap();
    let dip = Dipole::new(v(0.2, 0.3, 0.4), v(0.0, 1e-3, 0.0));
    let seg = Segment::new(v(1.0, 0.0, 0.0), v(1.0, 1.0, 0.0), 0.7);
    let sum = Superposition::new()
        .with(lp)
        .with(dip)
        .with(seg)
        .with(r.clone());
    assert_eq!(sum.len(), 4);
    let p = v(0.05, -0.07, 0.02);
    let expect = lp.field(&p) + dip.field(&p) + seg.field(&p) + r.field(&p);
    assert!((sum.field(&p) - expect).norm() <= 1e-15 * expect.norm());
    let (b, j) = sum.field_and_jacobian(&p);
    let jexp = lp.jacobian(&p) + dip.jacobian(&p) + seg.jacobian(&p) + r.jacobian(&p);
    assert!((b - expect).norm() <= 1e-15 * expect.norm());
    assert!((j - jexp).norm() <= 1e-15 * jexp.norm());
    // Slices, vectors and references are sources too; the parallel helpers agree.
    let loops = vec![
        lp,
        CircularLoop::new(v(0.0, 0.0, 0.5), Vec3::z(), 0.3, 1.0).unwrap(),
    ];
    let s = loops[0].field(&p) + loops[1].field(&p);
    assert!((loops.field(&p) - s).norm() <= 1e-15 * s.norm());
    fn by_value<S: FieldSource>(src: S, p: &Vec3) -> Vec3 {
        src.field(p)
    }
    assert!((by_value(&loops[..], &p) - s).norm() <= 1e-15 * s.norm());
    let shared = std::sync::Arc::new(loops.clone());
    assert!((by_value(shared, &p) - s).norm() <= 1e-15 * s.norm());
    let pts = [p, v(0.1, 0.05, 0.13), Vec3::zeros()];
    let many = sum.fields_at(&pts);
    let many_j = sum.fields_and_jacobians_at(&pts);
    for (k, q) in pts.iter().enumerate() {
        assert_eq!(many[k], sum.field(q));
        assert_eq!(many_j[k], sum.field_and_jacobian(q));
    }
}

#[test]
fn loop_axis_and_centre_are_finite_and_continuous() {
    let a = 0.25;
    let lp = CircularLoop::new(v(0.3, -0.1, 0.2), v(0.0, 0.6, 0.8), a, 1.2).unwrap();
    let side = lp.normal.cross(&Vec3::x()).normalize();
    for &z in &[0.0, 0.1, -0.3, 2.0] {
        let on = lp.centre + lp.normal * z;
        let (b0, j0) = lp.field_and_jacobian(&on);
        assert!(b0.iter().chain(j0.iter()).all(|x| x.is_finite()));
        for &off in &[1e-300, 1e-12, 1e-8 * a] {
            let (b1, j1) = lp.field_and_jacobian(&(on + side * off));
            // B and J are smooth in ρ: the differences are O(ρ/a) relative to |B| and |B|/a
            // (J vanishes at the centre, so it is compared on the scale |B|/a).
            let tol = 1e-15 + 10.0 * off / a;
            assert!(
                (b1 - b0).norm() <= tol * b0.norm(),
                "z {z} off {off}: {b1} vs {b0}"
            );
            assert!(
                (j1 - j0).norm() <= tol * b0.norm() / a,
                "z {z} off {off}: {j1} vs {j0}"
            );
        }
    }
}

#[test]
fn singular_points_do_not_panic() {
    let lp = CircularLoop::new(Vec3::zeros(), Vec3::z(), 1.0, 1.0).unwrap();
    let on_wire = v(1.0, 0.0, 0.0);
    assert!(lp.field(&on_wire).iter().any(|x| !x.is_finite()));
    let (b, j) = lp.field_and_jacobian(&on_wire);
    assert!(b.iter().chain(j.iter()).any(|x| !x.is_finite()));
    // Very close to (but not on) the wire the field is finite and ≈ that of a straight wire.
    let d = 1e-9;
    let b = lp.field(&v(1.0 + d, 0.0, 0.0));
    let wire = MU0 / (2.0 * std::f64::consts::PI * d);
    assert!((b.norm() - wire).abs() <= 1e-6 * wire, "{b} vs {wire}");
    // Far away and at infinity: no NaN.
    assert!(lp
        .field(&v(1e200, 0.0, 1e200))
        .iter()
        .all(|x| x.is_finite()));
    let seg = Segment::new(Vec3::zeros(), Vec3::x(), 1.0);
    assert!(seg.field(&v(0.5, 0.0, 0.0)).iter().any(|x| !x.is_finite()));
    assert!(seg
        .field_and_jacobian(&Vec3::x())
        .0
        .iter()
        .any(|x| !x.is_finite()));
    let dip = Dipole::new(Vec3::zeros(), Vec3::z());
    assert!(dip.field(&Vec3::zeros()).iter().any(|x| !x.is_finite()));
    let _ = lp.field_and_jacobian(&v(f64::NAN, 0.0, 0.0));
}

/// Central finite differences of B, with step h.
fn fd_jacobian(src: &dyn FieldSource, r: &Vec3, h: f64) -> Mat3 {
    let mut j = Mat3::zeros();
    for k in 0..3 {
        let mut e = Vec3::zeros();
        e[k] = h;
        let col = (src.field(&(r + e)) - src.field(&(r - e))) / (2.0 * h);
        j.set_column(k, &col);
    }
    j
}

/// J against finite differences, field consistent, traceless, and symmetric if `closed`.
fn check_jacobian_opt(
    src: &dyn FieldSource,
    r: &Vec3,
    h: f64,
    closed: bool,
) -> Result<(), TestCaseError> {
    let (b, j) = src.field_and_jacobian(r);
    let jn = j.norm();
    prop_assert!(
        (b - src.field(r)).norm() <= 1e-14 * b.norm(),
        "field mismatch at {}",
        r
    );
    let jfd = fd_jacobian(src, r, h);
    prop_assert!(
        (j - jfd).norm() <= 1e-6 * jn,
        "J {} vs FD {} at {}",
        j,
        jfd,
        r
    );
    if closed {
        prop_assert!(
            (j - j.transpose()).norm() <= 1e-11 * jn,
            "asymmetric {} at {}",
            j,
            r
        );
    }
    prop_assert!(
        j.trace().abs() <= 1e-11 * jn,
        "trace {} of {} at {}",
        j.trace(),
        j,
        r
    );
    Ok(())
}

/// [`check_jacobian_opt`] for closed circuits and dipoles (∇·B = 0 and ∇×B = 0).
fn check_jacobian(src: &dyn FieldSource, r: &Vec3, h: f64) -> Result<(), TestCaseError> {
    check_jacobian_opt(src, r, h, true)
}

fn config() -> ProptestConfig {
    ProptestConfig {
        cases: 300,
        rng_seed: RngSeed::Fixed(0x000b_105a_7a27),
        failure_persistence: None,
        max_global_rejects: 100_000,
        ..ProptestConfig::default()
    }
}

/// Distance from `p` to the segment a–b.
fn dist_to_segment(p: &Vec3, a: &Vec3, b: &Vec3) -> f64 {
    let l = b - a;
    let t = ((p - a).dot(&l) / l.norm_squared()).clamp(0.0, 1.0);
    (p - (a + l * t)).norm()
}

fn vec3(lim: f64) -> impl Strategy<Value = Vec3> {
    (-lim..lim, -lim..lim, -lim..lim).prop_map(|(x, y, z)| Vec3::new(x, y, z))
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn loop_jacobian(
        centre in vec3(0.3),
        normal in vec3(1.0),
        radius in 0.1..1.0_f64,
        current in -3.0..3.0_f64,
        p in vec3(1.5),
    ) {
        prop_assume!(normal.norm() > 0.1 && current.abs() > 1e-3);
        let lp = CircularLoop::new(centre, normal, radius, current).unwrap();
        let d = p - lp.centre;
        let z = lp.normal.dot(&d);
        let rho = (d - lp.normal * z).norm();
        prop_assume!(((rho - radius).powi(2) + z * z).sqrt() > 0.1 * radius);
        check_jacobian(&lp, &p, 1e-5 * radius)?;
    }

    #[test]
    fn loop_jacobian_near_axis(
        z in -2.0..2.0_f64,
        log_rho in -12.0..-1.0_f64,
        phi in 0.0..6.3_f64,
    ) {
        let lp = CircularLoop::new(Vec3::zeros(), Vec3::z(), 1.0, 1.0).unwrap();
        let rho = 10f64.powf(log_rho);
        let p = Vec3::new(rho * phi.cos(), rho * phi.sin(), z);
        check_jacobian(&lp, &p, 1e-5)?;
    }

    #[test]
    fn segment_jacobian(a in vec3(1.0), b in vec3(1.0), current in -3.0..3.0_f64, p in vec3(1.5)) {
        prop_assume!((b - a).norm() > 0.1 && current.abs() > 1e-3);
        prop_assume!(dist_to_segment(&p, &a, &b) > 0.1);
        let s = Segment::new(a, b, current);
        // An open segment violates current continuity at its ends: ∇·B = 0 still holds but
        // ∇×B ≠ 0 off the wire, so J is traceless but not symmetric.
        check_jacobian_opt(&s, &p, 1e-5, false)?;
    }

    #[test]
    fn polyline_jacobian(
        centre in vec3(0.3),
        u in vec3(1.0),
        w in vec3(1.0),
        width in 0.2..1.0_f64,
        height in 0.2..1.0_f64,
        p in vec3(1.5),
    ) {
        prop_assume!(u.norm() > 0.1 && w.norm() > 0.1 && u.normalize().cross(&w.normalize()).norm() > 0.1);
        let r = Polyline::rectangle(centre, u, w, width, height, 1.3).unwrap();
        prop_assume!(r.segments().all(|s| dist_to_segment(&p, &s.start, &s.end) > 0.1));
        check_jacobian(&r, &p, 1e-5)?;
    }

    #[test]
    fn dipole_jacobian(pos in vec3(0.3), m in vec3(1.0), p in vec3(1.5)) {
        prop_assume!(m.norm() > 0.05 && (p - pos).norm() > 0.1);
        check_jacobian(&Dipole::new(pos, m), &p, 1e-5)?;
    }

    #[test]
    fn superposition_jacobian(p in vec3(1.5)) {
        let lp = CircularLoop::new(Vec3::new(0.0, 0.0, 0.2), Vec3::new(0.1, 0.2, 1.0), 0.5, 1.0).unwrap();
        let seg = Segment::new(Vec3::new(-1.0, 2.0, 0.0), Vec3::new(1.0, 2.0, 0.0), 0.5);
        let sum = Superposition::new().with(lp).with(seg).with(Dipole::new(Vec3::new(3.0, 0.0, 0.0), Vec3::z()));
        let d = p - lp.centre;
        let z = lp.normal.dot(&d);
        let rho = (d - lp.normal * z).norm();
        prop_assume!(((rho - lp.radius).powi(2) + z * z).sqrt() > 0.05);
        check_jacobian_opt(&sum, &p, 1e-5, false)?;
    }
}
