//! The VSH basis against bfieldtools' values, Maxwell's equations, finite differences, and a slow
//! spherical-coordinate reference.

use coilcal::vsh::{self, Basis};
use coilcal::{Mat3, Vec3, MU0};
use proptest::prelude::*;

fn fields(basis: &Basis, r: Vec3) -> Vec<Vec3> {
    let mut w = vec![Vec3::zeros(); basis.len()];
    basis.fields(&r, &mut w);
    w
}

fn fields_and_jacobians(basis: &Basis, r: Vec3) -> (Vec<Vec3>, Vec<Mat3>) {
    let mut w = vec![Vec3::zeros(); basis.len()];
    let mut j = vec![Mat3::zeros(); basis.len()];
    basis.fields_and_jacobians(&r, &mut w, &mut j);
    (w, j)
}

/// Rows of the conformance file: (point, l, m, B).
fn conformance() -> Vec<(Vec3, usize, i32, Vec3)> {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/data/vsh_bfieldtools_energy.tsv"
    );
    let text = std::fs::read_to_string(path).expect("conformance file is in the repo");
    text.lines()
        .filter(|l| !l.starts_with('#') && !l.starts_with('x'))
        .map(|line| {
            let v: Vec<f64> = line.split('\t').map(|s| s.parse().unwrap()).collect();
            (
                Vec3::new(v[0], v[1], v[2]),
                v[3] as usize,
                v[4] as i32,
                Vec3::new(v[5], v[6], v[7]),
            )
        })
        .collect()
}

#[test]
fn matches_bfieldtools_energy_basis_to_1e_10() {
    let rows = conformance();
    let lmax = rows.iter().map(|r| r.1).max().unwrap();
    assert_eq!(lmax, 7);
    let basis = Basis::new(lmax).unwrap();
    // Largest |B| of each function over the file's points.
    let mut largest = vec![0.0f64; basis.len()];
    for (_, l, m, b) in &rows {
        let k = vsh::index(*l, *m);
        largest[k] = largest[k].max(b.norm());
    }
    let mut worst = 0.0f64;
    for (p, l, m, b) in &rows {
        let k = vsh::index(*l, *m);
        let w = fields(&basis, *p);
        let err = (w[k] - b).norm() / largest[k];
        worst = worst.max(err);
        assert!(
            err < 1e-10,
            "l={l} m={m} at {p:?}: ours {:?}, bfieldtools {b:?}",
            w[k]
        );
    }
    assert!(worst < 1e-10);
}

#[test]
fn unit_coefficient_carries_mu0_r_2l_plus_1_in_the_ball() {
    // ∫_{|r|<R} |w_lm|² dV = μ0 R^{2l+1}; check by a midpoint sum over a fine spherical grid.
    let basis = Basis::new(4).unwrap();
    let radius = 0.1;
    let (nr, nt, np) = (40, 40, 80);
    let mut integral = vec![0.0; basis.len()];
    for i in 0..nr {
        let r = radius * (i as f64 + 0.5) / nr as f64;
        for j in 0..nt {
            let t = std::f64::consts::PI * (j as f64 + 0.5) / nt as f64;
            for k in 0..np {
                let ph = 2.0 * std::f64::consts::PI * (k as f64 + 0.5) / np as f64;
                let p = Vec3::new(r * t.sin() * ph.cos(), r * t.sin() * ph.sin(), r * t.cos());
                let dv = r
                    * r
                    * t.sin()
                    * (radius / nr as f64)
                    * (std::f64::consts::PI / nt as f64)
                    * (2.0 * std::f64::consts::PI / np as f64);
                for (acc, w) in integral.iter_mut().zip(fields(&basis, p)) {
                    *acc += w.norm_squared() * dv;
                }
            }
        }
    }
    for (k, value) in integral.iter().enumerate() {
        let (l, _) = vsh::degree_order(k);
        let expected = MU0 * radius.powi(2 * l as i32 + 1);
        assert!(
            (value / expected - 1.0).abs() < 5e-3,
            "k={k}: {value} vs {expected}"
        );
    }
}

fn point() -> impl Strategy<Value = Vec3> {
    (-0.2f64..0.2, -0.2f64..0.2, -0.2f64..0.2).prop_map(|(x, y, z)| Vec3::new(x, y, z))
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 64, rng_seed: proptest::test_runner::RngSeed::Fixed(7), ..ProptestConfig::default() })]

    /// ∂w_i/∂x_j by central differences equals the analytic Jacobian, which is symmetric (curl-free)
    /// and traceless (divergence-free).
    #[test]
    fn jacobian_matches_central_differences_and_is_symmetric_traceless(r in point()) {
        let basis = Basis::new(8).unwrap();
        let (w, jac) = fields_and_jacobians(&basis, r);
        let plain = fields(&basis, r);
        let h = 1e-4 * r.norm().max(1e-3);
        for k in 0..basis.len() {
            prop_assert!((w[k] - plain[k]).norm() <= 1e-14 * plain[k].norm().max(1e-300));
            let scale = jac[k].norm().max(1e-30);
            let mut fd = Mat3::zeros();
            for j in 0..3 {
                let mut e = Vec3::zeros();
                e[j] = h;
                let d = (fields(&basis, r + e)[k] - fields(&basis, r - e)[k]) / (2.0 * h);
                fd.set_column(j, &d);
            }
            prop_assert!((fd - jac[k]).norm() <= 1e-6 * scale + 1e-18, "k={k} fd {fd} analytic {}", jac[k]);
            prop_assert!((jac[k] - jac[k].transpose()).norm() <= 1e-12 * scale);
            prop_assert!(jac[k].trace().abs() <= 1e-12 * scale);
        }
    }

    /// Divergence and curl of the field itself by central differences vanish.
    #[test]
    fn finite_difference_divergence_and_curl_vanish(r in point()) {
        let basis = Basis::new(6).unwrap();
        let h = 1e-4 * r.norm().max(1e-3);
        let d = |j: usize| {
            let mut e = Vec3::zeros();
            e[j] = h;
            let (a, b) = (fields(&basis, r + e), fields(&basis, r - e));
            a.iter().zip(&b).map(|(a, b)| (a - b) / (2.0 * h)).collect::<Vec<_>>()
        };
        let (dx, dy, dz) = (d(0), d(1), d(2));
        for k in 0..basis.len() {
            let scale = dx[k].norm() + dy[k].norm() + dz[k].norm() + 1e-30;
            let div = dx[k].x + dy[k].y + dz[k].z;
            let curl = Vec3::new(dy[k].z - dz[k].y, dz[k].x - dx[k].z, dx[k].y - dy[k].x);
            prop_assert!(div.abs() <= 1e-6 * scale, "k={k} div {div}");
            prop_assert!(curl.norm() <= 1e-6 * scale, "k={k} curl {curl}");
        }
    }
}

/// Slow reference: the potential −√(μ0/l) r^l Y_lm in spherical coordinates, differentiated by central
/// differences.
fn reference_potential(l: usize, m: i32, p: Vec3) -> f64 {
    let r = p.norm();
    let t = p.z / r;
    let phi = p.y.atan2(p.x);
    let am = m.unsigned_abs() as usize;
    // Associated Legendre P_l^|m|(t) without the Condon–Shortley phase, by the textbook recurrence in l.
    let s = (1.0 - t * t).sqrt();
    let mut pmm = 1.0;
    for i in 1..=am {
        pmm *= (2 * i - 1) as f64 * s;
    }
    let plm = if l == am {
        pmm
    } else {
        let mut a = pmm;
        let mut b = t * (2 * am + 1) as f64 * pmm;
        for ll in (am + 2)..=l {
            let c = ((2 * ll - 1) as f64 * t * b - (ll + am - 1) as f64 * a) / (ll - am) as f64;
            a = b;
            b = c;
        }
        b
    };
    let fact: f64 = ((l - am + 1)..=(l + am)).map(|i| i as f64).product();
    let mut n = ((2 * l + 1) as f64 / (4.0 * std::f64::consts::PI) / fact).sqrt();
    let angular = match m.cmp(&0) {
        std::cmp::Ordering::Less => {
            n *= std::f64::consts::SQRT_2;
            (am as f64 * phi).cos()
        }
        std::cmp::Ordering::Equal => 1.0,
        std::cmp::Ordering::Greater => {
            n *= std::f64::consts::SQRT_2;
            (-1f64).powi(m) * (m as f64 * phi).sin()
        }
    };
    -(MU0 / l as f64).sqrt() * r.powi(l as i32) * n * plm * angular
}

#[test]
fn fast_fields_match_the_spherical_reference_up_to_degree_12() {
    let lmax = 12;
    let basis = Basis::new(lmax).unwrap();
    let points = [
        Vec3::new(0.03, -0.05, 0.07),
        Vec3::new(-0.11, 0.02, -0.04),
        Vec3::new(0.08, 0.09, 0.01),
        Vec3::new(-0.02, -0.13, 0.10),
    ];
    for p in points {
        let w = fields(&basis, p);
        let h = 1e-6;
        for l in 1..=lmax {
            for m in -(l as i32)..=(l as i32) {
                let k = vsh::index(l, m);
                let mut g = Vec3::zeros();
                for j in 0..3 {
                    let mut e = Vec3::zeros();
                    e[j] = h;
                    g[j] = (reference_potential(l, m, p + e) - reference_potential(l, m, p - e))
                        / (2.0 * h);
                }
                assert!(
                    (g - w[k]).norm() <= 1e-6 * w[k].norm().max(g.norm()) + 1e-20,
                    "l={l} m={m} at {p:?}: fast {:?} reference {g:?}",
                    w[k]
                );
            }
        }
    }
}

#[test]
fn exact_at_the_origin() {
    let basis = Basis::new(6).unwrap();
    let (w, j) = fields_and_jacobians(&basis, Vec3::zeros());
    let c = (MU0 * 3.0 / (4.0 * std::f64::consts::PI)).sqrt();
    // Only the homogeneous fields are non-zero at the origin, and only l = 2 has a Jacobian there.
    assert!((w[vsh::index(1, -1)] - Vec3::new(-c, 0.0, 0.0)).norm() < 1e-18);
    assert!((w[vsh::index(1, 0)] - Vec3::new(0.0, 0.0, -c)).norm() < 1e-18);
    assert!((w[vsh::index(1, 1)] - Vec3::new(0.0, c, 0.0)).norm() < 1e-18);
    for k in 3..basis.len() {
        assert_eq!(w[k], Vec3::zeros(), "k={k}");
        let (l, _) = vsh::degree_order(k);
        if l == 2 {
            assert!(j[k].norm() > 1e-5);
        } else {
            assert_eq!(j[k], Mat3::zeros(), "k={k}");
        }
    }
}

#[test]
fn on_the_z_axis_equals_the_limit_of_nearby_points() {
    let basis = Basis::new(10).unwrap();
    // Typical size of each degree's fields and Jacobians at radius ρ, from an off-axis point.
    let typical = |rho: f64| {
        let (w, j) = fields_and_jacobians(
            &basis,
            Vec3::new(rho, 0.0, 0.0) * 0.6 + Vec3::new(0.0, rho, 0.0) * 0.8,
        );
        let mut ws = vec![0.0f64; 11];
        let mut js = vec![0.0f64; 11];
        for k in 0..basis.len() {
            let (l, _) = vsh::degree_order(k);
            ws[l] = ws[l].max(w[k].norm());
            js[l] = js[l].max(j[k].norm());
        }
        (ws, js)
    };
    for z in [-0.15f64, -0.01, 0.0, 0.02, 0.12] {
        let (ws, js) = typical(f64::max(z.abs(), 1e-3));
        let on = fields_and_jacobians(&basis, Vec3::new(0.0, 0.0, z));
        for eps in [
            Vec3::new(1e-9, 0.0, 0.0),
            Vec3::new(0.0, -1e-9, 0.0),
            Vec3::new(7e-10, 7e-10, 0.0),
        ] {
            let near = fields_and_jacobians(&basis, Vec3::new(0.0, 0.0, z) + eps);
            for k in 0..basis.len() {
                let (l, _) = vsh::degree_order(k);
                assert!(on.0[k].iter().chain(on.1[k].iter()).all(|v| v.is_finite()));
                assert!(
                    (on.0[k] - near.0[k]).norm() <= 1e-5 * ws[l],
                    "field k={k} z={z}"
                );
                assert!(
                    (on.1[k] - near.1[k]).norm() <= 1e-5 * js[l],
                    "jacobian k={k} z={z}"
                );
            }
        }
    }
}

#[test]
fn basis_fields_are_homogeneous_of_degree_l_minus_1() {
    // w_lm(s r) = s^{l−1} w_lm(r): the property the coordinate scaling of the fits relies on.
    let basis = Basis::new(9).unwrap();
    let r = Vec3::new(0.04, -0.03, 0.05);
    let (a, b) = (fields(&basis, r), fields(&basis, r * 2.5));
    for k in 0..basis.len() {
        let (l, _) = vsh::degree_order(k);
        let expected = a[k] * 2.5f64.powi(l as i32 - 1);
        assert!((b[k] - expected).norm() <= 1e-12 * expected.norm());
    }
}

#[test]
fn projections_equal_dot_products_of_fields() {
    let basis = Basis::new(5).unwrap();
    let r = Vec3::new(0.01, 0.07, -0.02);
    let n = Vec3::new(0.3, -0.4, 0.5).normalize();
    let w = fields(&basis, r);
    let mut row = vec![0.0; basis.len()];
    basis.projections(&r, &n, &mut row);
    for k in 0..basis.len() {
        assert!((row[k] - n.dot(&w[k])).abs() <= 1e-15 * w[k].norm());
    }
}

#[test]
fn rejects_lmax_zero() {
    assert!(Basis::new(0).is_err());
}
