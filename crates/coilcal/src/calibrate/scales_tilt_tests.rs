//! The joint estimate's normal equations with a designed-excitation tilt ([`super::Group::tilt`]):
//! V, b, U_g, b_g and W_g against JᵀJ and Jᵀρ by central differences, with the designed rows and
//! their per-coil parts read along the tilted gains; and the reduced scale block stays regular.

use super::tests::residuals;
use super::*;
use crate::calibrate::fixtures::{
    model_channels, protocol_excitations, random_channels, synthetic_model,
};

#[test]
fn tilted_normal_equations_match_finite_differences() {
    let model = synthetic_model(5, 2, 71).unwrap();
    let exc = protocol_excitations(&model, 1e-6).unwrap();
    let truth = random_channels(6, 2, &model.origin, 0.07, 2.0, 72);
    let chans = model_channels(&model, &exc, &truth, 1e-9, 73);
    // One session; single-coil scales and per-coil designed scales.
    let mut index = HashMap::new();
    for (e, x) in exc.iter().enumerate().filter(|(_, x)| x.is_single_coil()) {
        let n = index.len();
        index.insert(Key::Single(0, e), n);
        let n = index.len();
        index.insert(Key::Designed(0, ALL, x.single_coil().unwrap()), n);
    }
    let ns = index.len();
    // Groups 0 and 2 tilted (2 parameters per channel), group 1 not.
    let tilted = [true, false, true];
    let mk = || -> Vec<Group> {
        (0..3)
            .map(|s| {
                let m = vec![2 * s, 2 * s + 1];
                let cs: Vec<&Channel> = m.iter().map(|&i| &chans[i]).collect();
                let gains: Vec<Vec3> = m
                    .iter()
                    .map(|&i| (truth[i].axis + Vec3::new(0.03, -0.02, 0.01)) * truth[i].gain)
                    .collect();
                let mut g = Group::new(
                    &model,
                    &exc,
                    &cs,
                    &[0, 0],
                    RowScales {
                        index: &index,
                        designed: DesignedScales::PerCoil,
                    },
                    truth[m[0]].position + Vec3::new(0.002, -0.001, 0.003),
                    gains.clone(),
                );
                if tilted[s] {
                    let spec = fit::TiltSpec::new(g.tilt_rows(&exc), &gains);
                    // Every designed row and part is tilted, no single coil.
                    assert_eq!(
                        spec.rows.iter().filter(|r| **r).count(),
                        g.rows.len() - 5 + g.parts.len()
                    );
                    g.tilts = gains
                        .iter()
                        .zip(&spec.basis)
                        .map(|(v, b)| (b[0] * 0.06 - b[1] * 0.04) * v.norm())
                        .collect();
                    g.tilt = Some(spec);
                }
                g.members = m;
                g
            })
            .collect()
    };
    let sizes: Vec<usize> = tilted.iter().map(|&t| if t { 13 } else { 9 }).collect();
    let offsets: Vec<usize> = sizes
        .iter()
        .scan(ns, |o, &n| {
            let at = *o;
            *o += n;
            Some(at)
        })
        .collect();
    let theta = DVector::from_fn(ns, |k, _| 0.01 * ((k as f64) * 1.3).cos());
    let wp = 2.0;
    let mut groups = mk();
    let prior = DMatrix::identity(theta.len(), theta.len()) * (wp * wp);
    let nm = normal(&model, &exc, &theta, &mut groups, &prior).unwrap();
    let rho = residuals(&model, &exc, &theta, &mut mk(), &prior);
    assert!((rho.norm_squared() - nm.cost).abs() <= 1e-12 * nm.cost);
    let np = ns + sizes.iter().sum::<usize>();
    let h = 1e-6;
    let mut jac = DMatrix::zeros(rho.len(), np);
    for col in 0..np {
        let eval = |sign: f64| {
            let mut t = theta.clone();
            let mut dp: Vec<DVector<f64>> = sizes.iter().map(|&n| DVector::zeros(n)).collect();
            if col < ns {
                t[col] += sign * h;
            } else {
                let g = (0..3).rev().find(|&g| col >= offsets[g]).unwrap();
                dp[g][col - offsets[g]] = sign * h;
            }
            let mut gs = mk();
            for g in gs.iter_mut() {
                g.refresh(&exc, &theta);
            }
            let states = moved(&model, &gs, &dp);
            let mut gs: Vec<Group> = gs.iter().zip(states).map(|(g, s)| g.moved_to(s)).collect();
            residuals(&model, &exc, &t, &mut gs, &prior)
        };
        jac.set_column(col, &((eval(1.0) - eval(-1.0)) / (2.0 * h)));
    }
    let jtj = jac.transpose() * &jac;
    let jtr = jac.transpose() * &rho;
    let (sj, sr) = (jtj.amax(), jtr.amax());
    let close = |a: f64, b: f64, s: f64| (a - b).abs() <= 1e-6 * s;
    for k in 0..ns {
        assert!(close(nm.b[k], jtr[k], sr), "b[{k}]");
        for l in 0..ns {
            assert!(close(nm.v[(k, l)], jtj[(k, l)], sj), "V[{k},{l}]");
        }
    }
    for (g, (u, bg, w)) in nm.groups.iter().enumerate() {
        assert_eq!(u.nrows(), sizes[g]);
        let off = offsets[g];
        for a in 0..sizes[g] {
            assert!(close(bg[a], jtr[off + a], sr), "b_g[{g}][{a}]");
            for b in 0..sizes[g] {
                assert!(close(u[(a, b)], jtj[(off + a, off + b)], sj), "U[{g}]");
            }
            for k in 0..ns {
                assert!(close(w[(k, a)], jtj[(k, off + a)], sj), "W[{g}][{k},{a}]");
            }
        }
    }
    // The tilt changes the designed parts' derivatives: against the same groups without it.
    let mut plain = mk();
    for g in plain.iter_mut() {
        g.tilt = None;
        g.tilts.clear();
    }
    let prior = DMatrix::identity(theta.len(), theta.len()) * (wp * wp);
    let nm0 = normal(&model, &exc, &theta, &mut plain, &prior).unwrap();
    assert!((&nm0.v - &nm.v).amax() > 1e-6 * sj);
    // The reduced scale block in the gauge's null space stays regular with the tilts.
    let constraint: Vec<Option<usize>> = {
        let mut keys: Vec<(Key, usize)> = index.iter().map(|(k, v)| (*k, *v)).collect();
        keys.sort_by_key(|x| x.1);
        keys.iter()
            .map(|(k, _)| matches!(k, Key::Single(..)).then_some(0))
            .collect()
    };
    let z = gauge_basis(&constraint);
    let (s, _, _) = reduce(&nm, 0.0).unwrap();
    let (_, ev, _) = equilibrated(&(z.transpose() * &s * &z));
    assert!(ev.min() > 1e-8 * ev.max(), "{} / {}", ev.min(), ev.max());
}
