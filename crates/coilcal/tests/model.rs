//! Coil-model fits (Eq. 4) and excitation design (Eq. 7) against known truth.

use coilcal::currents::{self, CurrentsParams};
use coilcal::model::{self, FitParams, Model};
use coilcal::types::Mapping;
use coilcal::vsh;
use coilcal::{Error, Vec3};
use coilcal_sim::lab::{self, CoilSet};
use nalgebra::DMatrix;
use rand::Rng;

fn random_model(coils: usize, lmax: usize, seed: u64) -> Model {
    let mut rng = lab::rng(seed);
    let n = vsh::n_coeffs(lmax);
    let coefficients = DMatrix::from_fn(n, coils, |k, _| {
        let (l, _) = vsh::degree_order(k);
        rng.random_range(-1.0..1.0) * 1e-3 * 3f64.powi(l as i32 - 1)
    });
    Model::new(
        Vec3::new(0.01, -0.02, 0.03),
        (0..coils).map(|i| format!("c{i}")).collect(),
        coefficients,
        0.1,
    )
    .unwrap()
}

/// A triaxial mapping of `model`'s exact fields at random placements, with Gaussian noise `noise` (T/A).
fn mapping_of(model: &Model, placements: usize, noise: f64, seed: u64) -> Mapping {
    let mut rng = lab::rng(seed);
    let mut m = Mapping {
        positions: vec![],
        axes: vec![],
        placements: Some(vec![]),
        coils: model.coils.clone(),
        values: vec![],
    };
    for p in 0..placements {
        let pos = model.origin
            + Vec3::new(
                rng.random_range(-0.06..0.06),
                rng.random_range(-0.06..0.06),
                rng.random_range(-0.06..0.06),
            );
        let rot = lab::random_rotation(&mut rng);
        for ch in 0..3 {
            let n: Vec3 = rot.column(ch).into();
            m.positions.push(pos);
            m.axes.push(n);
            m.placements.as_mut().unwrap().push(format!("p{p}"));
            m.values.push(
                (0..model.coils.len())
                    .map(|c| {
                        let beta: Vec<f64> = model.coefficients.column(c).iter().copied().collect();
                        model.field(&beta, &pos).dot(&n)
                            + noise * rng.sample::<f64, _>(rand_distr::StandardNormal)
                    })
                    .collect(),
            );
        }
    }
    m
}

#[test]
fn exact_data_give_back_the_coefficients() {
    let truth = random_model(5, 5, 1);
    let mapping = mapping_of(&truth, 60, 0.0, 2);
    let (fitted, report) = model::fit(
        &mapping,
        &FitParams {
            lmax: 5,
            origin: Some(truth.origin),
        },
    )
    .unwrap();
    let rel = (&fitted.coefficients - &truth.coefficients).norm() / truth.coefficients.norm();
    assert!(rel < 1e-9, "relative coefficient error {rel}");
    assert!(
        report.nrmse.iter().all(|e| *e < 1e-10),
        "{:?}",
        report.nrmse
    );
    assert!(report.condition < 1e3, "condition {}", report.condition);
}

#[test]
fn another_origin_reproduces_the_same_field() {
    // Translating a harmonic polynomial of degree <= L gives degree <= L: the refit about another
    // origin must reproduce the field everywhere, not only at the mapped points.
    let truth = random_model(3, 4, 3);
    let mapping = mapping_of(&truth, 40, 0.0, 4);
    let (fitted, _) = model::fit(
        &mapping,
        &FitParams {
            lmax: 4,
            origin: None,
        },
    )
    .unwrap();
    assert!((fitted.origin - model::mean(&mapping.positions)).norm() < 1e-15);
    for p in [Vec3::new(0.05, 0.0, -0.02), Vec3::new(-0.03, 0.04, 0.06)] {
        for c in 0..3 {
            let bt: Vec<f64> = truth.coefficients.column(c).iter().copied().collect();
            let bf: Vec<f64> = fitted.coefficients.column(c).iter().copied().collect();
            let (a, b) = (truth.field(&bt, &p), fitted.field(&bf, &p));
            assert!((a - b).norm() < 1e-9 * a.norm(), "{a} vs {b}");
        }
    }
}

#[test]
fn cross_validation_finds_the_true_degree() {
    let truth = random_model(4, 3, 5);
    let mapping = mapping_of(&truth, 80, 1e-8, 6);
    let cv = model::cross_validate(&mapping, 7, 10, Some(truth.origin)).unwrap();
    assert!(cv.by_placement);
    assert_eq!(cv.best, 3, "{:?}", cv.points);
    // Below the true degree the held-out error is large; above it the in-sample error keeps falling.
    assert!(
        cv.points[1].cv_nrmse > 2.0 * cv.points[2].cv_nrmse,
        "{:?}",
        cv.points
    );
    assert!(cv.points[5].fit_nrmse <= cv.points[2].fit_nrmse);
}

#[test]
fn too_many_coefficients_for_the_readings_is_an_error_that_says_what_to_do() {
    let truth = random_model(2, 2, 7);
    let mapping = mapping_of(&truth, 5, 0.0, 8); // 15 readings
    match model::fit(
        &mapping,
        &FitParams {
            lmax: 4,
            origin: None,
        },
    ) {
        Err(Error::NotEnoughData(msg)) => assert!(
            msg.contains("lower lmax") && msg.contains("15 readings") && !msg.contains("--"),
            "{msg}"
        ),
        other => panic!("expected NotEnoughData, got {other:?}"),
    }
}

#[test]
fn biot_savart_coil_fits_improve_with_lmax() {
    let coils = CoilSet::demo();
    let mapping = lab::triaxial_mapping(&coils, 100, &Vec3::zeros(), 0.1, 0.0, 9);
    let mut previous = f64::INFINITY;
    for lmax in 1..=6 {
        let (_, report) = model::fit(&mapping, &FitParams { lmax, origin: None }).unwrap();
        let worst = report.nrmse.iter().cloned().fold(0.0, f64::max);
        assert!(worst < previous, "lmax {lmax}: {worst} vs {previous}");
        previous = worst;
    }
    assert!(previous < 1e-3);
}

#[test]
fn designs_are_pure_when_the_coils_span_every_component() {
    // 40 coils > 35 coefficients: Eq. 7 can make any single component exactly.
    let model = random_model(40, 5, 10);
    let points = currents::sphere_points(&model.origin, model.reference_radius, 800);
    let components = currents::parse_components("l1,l2", 5).unwrap();
    let report = currents::design(
        &model,
        &points,
        &CurrentsParams {
            components,
            peak: 12.5e-9,
            max_current: None,
        },
    )
    .unwrap();
    assert_eq!(report.designs.len(), 8);
    for d in &report.designs {
        assert!(d.purity > 1.0 - 1e-12, "{} purity {}", d.name, d.purity);
        let beta = model.coefficients_for(&d.currents);
        let peak = points
            .iter()
            .map(|p| model.field(beta.as_slice(), p).norm())
            .fold(0.0, f64::max);
        assert!((peak / 12.5e-9 - 1.0).abs() < 1e-9);
        // Only the wanted coefficient is non-zero.
        let k = vsh::index(d.l, d.m);
        for (j, b) in beta.iter().enumerate() {
            if j != k {
                assert!(b.abs() < 1e-9 * beta[k].abs());
            }
        }
    }
    assert!(report.designs[0].name == "vsh_l1_m-1" && report.designs[7].name == "vsh_l2_m2");
}

#[test]
fn homogeneous_design_of_a_real_coil_set_is_nearly_homogeneous() {
    let coils = CoilSet::demo();
    let mapping = lab::triaxial_mapping(&coils, 100, &Vec3::zeros(), 0.1, 0.0, 11);
    let (model, _) = model::fit(
        &mapping,
        &FitParams {
            lmax: 5,
            origin: None,
        },
    )
    .unwrap();
    let report = currents::design(
        &model,
        &mapping.positions,
        &CurrentsParams {
            components: vec![(1, 0)],
            peak: 1e-9,
            max_current: None,
        },
    )
    .unwrap();
    let d = &report.designs[0];
    // The true Biot–Savart field of the design points along -z everywhere, transverse part under 10 %
    // (the 0.3 % of its energy above l = 1 is a few per cent in amplitude at the rim).
    for p in &mapping.positions {
        let b = coils.field_of(&d.currents, p);
        assert!(
            b.z < 0.0 && b.xy().norm() < 0.1 * b.norm() && b.norm() <= 1.02e-9,
            "{b}"
        );
    }
}

#[test]
fn max_current_limit_rejects_with_the_peak_that_would_fit() {
    let model = random_model(20, 3, 12);
    let points = currents::sphere_points(&model.origin, model.reference_radius, 200);
    let err = currents::design(
        &model,
        &points,
        &CurrentsParams {
            components: vec![(1, 1), (2, 0)],
            peak: 1e-6,
            max_current: Some(1e-9),
        },
    )
    .unwrap_err();
    match err {
        coilcal::Error::Refused(coilcal::Refused::OverCurrent {
            over,
            of,
            limit,
            peak_within_limit,
        }) => {
            assert_eq!((of, limit), (2, 1e-9));
            assert!(over.iter().any(|(name, _)| name == "vsh_l1_m1"), "{over:?}");
            // At the peak it names, the largest design current is the limit.
            let worst = over.iter().map(|(_, i)| *i).fold(0.0, f64::max);
            assert!((worst * peak_within_limit / 1e-6 - limit).abs() < 1e-12 * limit);
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn component_lists_parse_and_bad_ones_say_why() {
    assert_eq!(
        currents::parse_components("l1", 3).unwrap(),
        vec![(1, -1), (1, 0), (1, 1)]
    );
    assert_eq!(
        currents::parse_components("1:-1, 2:0", 3).unwrap(),
        vec![(1, -1), (2, 0)]
    );
    for bad in ["l0", "l4", "2:3", "x", "1:1,1:1", ""] {
        assert!(currents::parse_components(bad, 3).is_err(), "{bad}");
    }
}
