//! Geometric coil models: fields against magpylib and against VSH models of far coils, Maxwell,
//! the pose Jacobians by finite differences, and calibration with the exact geometry against the
//! Cramér–Rao bound.

use std::path::Path;

use coilcal::calibrate::{self, CalibrateParams, Excitation, Start, Status};
use coilcal::design::{self, DesignChannel, DesignStatus};
use coilcal::field::biot_savart::{FieldSource, MU0_CODATA};
use coilcal::field::{CoilField, ModelKind};
use coilcal::geometry::{Coil, Element, GeometricModel, Pose};
use coilcal::io;
use coilcal::model::{self, FitParams};
use coilcal::{Vec3, MU0};
use coilcal_sim::halo::{HaloConfig, HaloLab};
use coilcal_sim::jig::{self, random_perpendicular};
use coilcal_sim::lab::{self, CoilSet};

/// A conformance table of `../shared/conformance/`, copied with its provenance header into `tests/data/`
/// so that the tests run from a clone of this repository alone.
fn conformance(name: &str) -> String {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data")
        .join(name);
    std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// The small loops of `biot_savart_small_loops_magpylib.tsv`, read from a geometry.json text, against
/// magpylib (rescaled to μ0 = 4π·10⁻⁷): ≤ 1e-12 relative to the point's field.
#[test]
fn small_loops_match_magpylib() {
    let text = r#"{"format": "coilcal-geometry/1", "coils": [
      {"name": "tilted", "elements": [{"type": "loop", "centre": [0.12, 0.01, 0.03],
        "normal": [0.901624387163, 0.100180487463, 0.420758047343], "radius": 0.008, "turns": 10}]},
      {"name": "minus_z", "elements": [{"type": "loop", "centre": [0.0, 0.0, 0.13],
        "normal": [0.0, 0.0, -1.0], "radius": 0.008, "turns": 10}]},
      {"name": "oblique", "elements": [{"type": "loop", "centre": [-0.05, 0.08, 0.09],
        "normal": [-0.398014876084, 0.597022314126, 0.696526033147], "radius": 0.012, "turns": 5}]}
    ]}"#;
    let g = io::parse_geometry(Path::new("geometry.json"), text)
        .unwrap()
        .model;
    assert_eq!(g.kind(), ModelKind::Geometry);
    let data = conformance("biot_savart_small_loops_magpylib.tsv");
    let mut n = 0;
    let mut worst = 0.0f64;
    for line in data.lines().filter(|l| !l.starts_with('#')).skip(1) {
        let f: Vec<&str> = line.split('\t').collect();
        let v: Vec<f64> = f[1..].iter().map(|x| x.parse().unwrap()).collect();
        let c = g.coil_index(f[0]).unwrap();
        let r = Vec3::new(v[0], v[1], v[2]);
        let want = Vec3::new(v[3], v[4], v[5]) * (MU0 / MU0_CODATA);
        let (got, _) = g.coil_field_and_jacobian(c, &r);
        let rel = (got - want).norm() / want.norm();
        worst = worst.max(rel);
        n += 1;
    }
    assert!(n >= 40, "{n} points");
    // The normals in the file carry 12 digits: the field agrees to that.
    assert!(worst < 1e-10, "worst relative error {worst:e}");
}

/// The circle, square polyline and dipole of `biot_savart_magpylib.tsv` as geometry elements.
#[test]
fn loop_polyline_and_dipole_elements_match_magpylib() {
    let text = r#"{"format": "coilcal-geometry/1", "coils": [
      {"name": "circle", "elements": [{"type": "loop", "centre": [0.01, -0.02, 0.6], "normal": [0, 0, 1], "radius": 0.28}]},
      {"name": "square", "elements": [{"type": "polyline", "closed": true,
        "points": [[0.3, -0.1, -0.2], [0.3, 0.1, -0.2], [0.3, 0.1, 0.2], [0.3, -0.1, 0.2]]}]},
      {"name": "dipole", "elements": [{"type": "dipole", "position": [0.0, 0.01, -0.04], "moment": [1e-7, -2e-7, 3e-7]}]}
    ]}"#;
    let g = io::parse_geometry(Path::new("geometry.json"), text)
        .unwrap()
        .model;
    let data = conformance("biot_savart_magpylib.tsv");
    let mut n = 0;
    for line in data.lines().filter(|l| !l.starts_with('#')).skip(1) {
        let f: Vec<&str> = line.split('\t').collect();
        let v: Vec<f64> = f[1..].iter().map(|x| x.parse().unwrap()).collect();
        let c = g.coil_index(f[0]).unwrap();
        let r = Vec3::new(v[0], v[1], v[2]);
        let want = Vec3::new(v[3], v[4], v[5]) * (MU0 / MU0_CODATA);
        let (got, _) = g.coil_field_and_jacobian(c, &r);
        assert!(
            (got - want).norm() <= 1e-13 * want.norm(),
            "{} at {r:?}: {got:?} vs {want:?}",
            f[0]
        );
        n += 1;
    }
    assert!(n >= 90, "{n} points");
}

fn test_coils() -> Vec<Coil> {
    vec![
        Coil::new(
            "loops",
            vec![
                Element::Loop {
                    centre: Vec3::new(0.1, 0.02, 0.05),
                    normal: Vec3::new(-1.0, 0.1, 0.2),
                    radius: 0.01,
                    turns: 10.0,
                },
                Element::Loop {
                    centre: Vec3::new(0.1, 0.02, 0.05)
                        + Vec3::new(-1.0, 0.1, 0.2).normalize() * 0.004,
                    normal: Vec3::new(-1.0, 0.1, 0.2),
                    radius: 0.012,
                    turns: 5.0,
                },
            ],
        )
        .unwrap(),
        Coil::new(
            "figure",
            vec![
                Element::Polyline {
                    points: vec![
                        Vec3::new(-0.02, 0.09, 0.0),
                        Vec3::new(0.02, 0.09, 0.0),
                        Vec3::new(0.02, 0.1, 0.03),
                        Vec3::new(-0.02, 0.1, 0.04),
                    ],
                    closed: true,
                    turns: 3.0,
                },
                Element::Dipole {
                    position: Vec3::new(0.0, 0.1, -0.02),
                    moment: Vec3::new(1e-4, -2e-4, 5e-5),
                },
            ],
        )
        .unwrap(),
    ]
}

/// Away from the wires the field is curl- and divergence-free: every coil's Jacobian is symmetric and
/// traceless, and it is the derivative of the field (central differences).
#[test]
fn coil_jacobians_are_maxwell_and_match_finite_differences() {
    let g = GeometricModel::new(test_coils(), None).unwrap();
    let points = [
        Vec3::new(0.0, 0.0, 0.0),
        Vec3::new(0.05, 0.04, 0.03),
        Vec3::new(0.08, 0.02, 0.05),
        Vec3::new(-0.01, 0.06, 0.01),
    ];
    for c in 0..2 {
        for r in &points {
            let (b, j) = g.coil_field_and_jacobian(c, r);
            let scale = j.norm();
            assert!((j - j.transpose()).norm() <= 1e-10 * scale, "curl at {r:?}");
            assert!(j.trace().abs() <= 1e-10 * scale, "divergence at {r:?}");
            let h = 1e-6;
            for k in 0..3 {
                let e = Vec3::ith(k, h);
                let d = (g.coil_field_and_jacobian(c, &(r + e)).0
                    - g.coil_field_and_jacobian(c, &(r - e)).0)
                    / (2.0 * h);
                assert!(
                    (d - j.column(k)).norm() <= 1e-6 * scale,
                    "coil {c} at {r:?} column {k}: {d:?} vs {:?} (B {b:?})",
                    j.column(k)
                );
            }
        }
    }
}

/// The derivatives of the posed coil's field with respect to translation, rotation vector and scale
/// ([`Coil::pose_jacobian`]) against central differences, at a pose away from the identity (where
/// the left Jacobian of SO(3) matters).
#[test]
fn pose_jacobians_match_finite_differences() {
    let pose = Pose {
        translation: Vec3::new(1e-3, -2e-3, 0.5e-3),
        rotation: Vec3::new(0.05, -0.03, 0.08),
        scale: 1.07,
    };
    let params = |p: &Pose| {
        [
            p.translation.x,
            p.translation.y,
            p.translation.z,
            p.rotation.x,
            p.rotation.y,
            p.rotation.z,
            p.scale,
        ]
    };
    let from = |x: &[f64; 7]| Pose {
        translation: Vec3::new(x[0], x[1], x[2]),
        rotation: Vec3::new(x[3], x[4], x[5]),
        scale: x[6],
    };
    for coil in test_coils() {
        for r in [Vec3::new(0.0, 0.0, 0.0), Vec3::new(0.06, 0.05, 0.02)] {
            let posed = coil.posed(&pose);
            let (b, cols) = coil.pose_jacobian(&posed, &pose, &r);
            assert!((b - posed.field(&r)).norm() <= 1e-15 * b.norm());
            for k in 0..7 {
                let h = if k < 3 { 1e-7 } else { 1e-6 };
                let (mut xp, mut xm) = (params(&pose), params(&pose));
                xp[k] += h;
                xm[k] -= h;
                let d = (coil.posed(&from(&xp)).field(&r) - coil.posed(&from(&xm)).field(&r))
                    / (2.0 * h);
                let scale = cols.iter().map(|c| c.norm()).fold(0.0, f64::max);
                assert!(
                    (d - cols[k]).norm() <= 1e-6 * scale.max(d.norm()),
                    "{} at {r:?}, parameter {k}: {d:?} vs {:?}",
                    coil.name,
                    cols[k]
                );
            }
        }
    }
}

/// The demo lab's coils (square and circular loops 0.35 m from a 0.1 m volume) hold a VSH model: the
/// geometric model of the same coils and a VSH model fitted to a mapping of them agree inside the
/// mapped ball to the VSH model's own truncation error, field and Jacobian, through the same trait.
#[test]
fn geometric_and_vsh_models_agree_for_far_coils() {
    let set = CoilSet::demo();
    let mut coils = Vec::new();
    let axes = [Vec3::x(), Vec3::y(), Vec3::z()];
    for a in 0..3 {
        for sign in [1.0, -1.0] {
            let n = axes[a] * sign;
            let (u, v) = (axes[(a + 1) % 3], axes[(a + 2) % 3]);
            let centre = n * 0.35;
            let (hu, hv) = (u * 0.2, v * 0.2);
            let face = format!(
                "{}{}",
                if sign > 0.0 { "p" } else { "m" },
                ["x", "y", "z"][a]
            );
            coils.push(
                Coil::new(
                    &format!("sq_{face}"),
                    vec![Element::Polyline {
                        points: vec![
                            centre - hu - hv,
                            centre + hu - hv,
                            centre + hu + hv,
                            centre - hu + hv,
                        ],
                        closed: true,
                        turns: 1.0,
                    }],
                )
                .unwrap(),
            );
            let offset = if sign > 0.0 { u } else { v } * 0.15;
            coils.push(
                Coil::new(
                    &format!("lp_{face}"),
                    vec![Element::Loop {
                        centre: centre + offset,
                        normal: n,
                        radius: 0.12,
                        turns: 1.0,
                    }],
                )
                .unwrap(),
            );
        }
    }
    let geo = GeometricModel::new(coils, None).unwrap();
    assert_eq!(geo.coils().len(), set.names.len());
    // The geometric model is the simulator's coil set, exactly.
    for (c, name) in set.names.iter().enumerate() {
        assert_eq!(&geo.coils()[c], name);
        let r = Vec3::new(0.03, -0.02, 0.05);
        let (b, _) = geo.coil_field_and_jacobian(c, &r);
        assert!((b - set.field(c, &r)).norm() <= 1e-14 * b.norm());
    }
    let mapping = lab::triaxial_mapping(&set, 150, &Vec3::zeros(), 0.1, 0.0, 5);
    let (vsh, report) = model::fit(
        &mapping,
        &FitParams {
            lmax: 6,
            origin: Some(Vec3::zeros()),
        },
    )
    .unwrap();
    let worst_fit = report.nrmse.iter().fold(0.0f64, |a, b| a.max(*b));
    assert!(worst_fit < 1e-3, "VSH fit nRMSE {worst_fit}");
    let points = lab::random_channels(40, 1, &Vec3::zeros(), 0.07, 1.0, 3);
    let (mut db, mut nb, mut dj, mut nj) = (0.0, 0.0, 0.0, 0.0);
    let models: [&dyn CoilField; 2] = [&geo, &vsh];
    for p in &points {
        for c in 0..set.names.len() {
            let (bg, jg) = models[0].coil_field_and_jacobian(c, &p.position);
            let (bv, jv) = models[1].coil_field_and_jacobian(c, &p.position);
            db += (bg - bv).norm_squared();
            nb += bg.norm_squared();
            dj += (jg - jv).norm_squared();
            nj += jg.norm_squared();
        }
    }
    let (eb, ej) = ((db / nb).sqrt(), (dj / nj).sqrt());
    println!("geometric vs VSH (lmax 6) inside r = 7 cm: field {eb:.2e}, Jacobian {ej:.2e} (fit nRMSE {worst_fit:.2e})");
    assert!(eb < 2e-3, "fields differ by {eb:e}");
    assert!(ej < 2e-2, "Jacobians differ by {ej:e}");
}

fn design_channels(truth: &[lab::TrueChannel]) -> Vec<DesignChannel> {
    truth
        .iter()
        .map(|t| DesignChannel {
            name: t.name.clone(),
            sensor: t.sensor.clone(),
            position: t.position,
            axis: t.axis,
            gain: t.gain,
        })
        .collect()
}

/// With the exact geometry (responses from the built coils, white field noise of known sd), the
/// empirical RMS errors of `calibrate`, started by the coarse search (no nominal geometry), are
/// within 15 % of the Cramér–Rao bound of `design::predict` with the same geometric model, pooled
/// over the sensors, and every fit ends ok.
#[test]
fn calibrate_with_the_exact_geometry_reaches_the_cramer_rao_bound() {
    let lab = HaloLab::new(HaloConfig {
        sensors: 6,
        ..Default::default()
    })
    .unwrap();
    let model = &lab.truth;
    let exc = Excitation::single_coils(model);
    let noise = 1e-10;
    let truth = &lab.channels;
    let pred = design::predict(model, &exc, &design_channels(truth), noise).unwrap();
    for p in &pred {
        assert_eq!(p.status, DesignStatus::Ok, "{}: {:?}", p.channel, p.message);
    }
    let runs = 60;
    let mut sq = vec![[0.0f64; 3]; truth.len()];
    let mut reported = 0.0;
    for run in 0..runs {
        let mut channels = lab::model_channels(model, &exc, truth, noise, 500 + run);
        for (c, t) in channels.iter_mut().zip(truth) {
            for r in &mut c.responses {
                r.sd = Some(noise * t.gain);
            }
        }
        let res = calibrate::calibrate(model, &exc, &channels, &CalibrateParams::default());
        for ((r, t), acc) in res.iter().zip(truth).zip(sq.iter_mut()) {
            assert_eq!(r.status, Status::Ok, "{}: {:?}", r.channel, r.message);
            assert_eq!(r.start, Start::Search);
            acc[0] += (r.position - t.position).norm_squared() / 3.0;
            acc[1] += r.axis().dot(&t.axis).clamp(-1.0, 1.0).acos().powi(2);
            acc[2] += ((r.gain() - t.gain) / t.gain).powi(2);
        }
        for (r, p) in res.iter().zip(&pred) {
            reported += (r.sd_pos / p.sd_pos).powi(2) / (runs as f64 * truth.len() as f64);
        }
    }
    let names = ["position", "angle", "gain"];
    for k in 0..3 {
        let mut pooled = 0.0;
        for (acc, p) in sq.iter().zip(&pred) {
            let bound = [p.sd_pos, p.sd_angle, p.sd_gain][k];
            pooled += acc[k] / runs as f64 / (bound * bound) / truth.len() as f64;
        }
        let ratio = pooled.sqrt();
        println!(
            "{}: empirical RMS / CRB {ratio:.3} ({runs} runs, {} channels)",
            names[k],
            truth.len()
        );
        assert!((0.85..=1.15).contains(&ratio), "{}: {ratio:.3}", names[k]);
    }
    // calibrate's own sd (noise-only sandwich, known noise) is the bound.
    let rep = reported.sqrt();
    assert!((0.9..=1.1).contains(&rep), "reported sd_pos / CRB {rep:.3}");
}

/// RMS over sensors of the position error of every estimate (ok or not: the drawn geometry's are
/// poor-fit), and how many are not ok.
fn rms_position_error(model: &dyn CoilField, lab: &HaloLab) -> (f64, usize) {
    let assembled =
        calibrate::assemble(model, &lab.responses, None, Some(&lab.channel_infos)).unwrap();
    let res = calibrate::calibrate(
        model,
        &assembled.excitations,
        &assembled.channels,
        &CalibrateParams::default(),
    );
    let (mut sum, mut n, mut bad) = (0.0, 0, 0);
    for (r, t) in res.iter().zip(&lab.channels) {
        if r.status != Status::Ok {
            bad += 1;
        }
        assert_eq!(r.start, Start::Nominal);
        sum += (r.position - t.position).norm_squared();
        n += 1;
    }
    ((sum / n.max(1) as f64).sqrt(), bad)
}

/// The acceptance test of issue 12: with 1 mm / 1° / 1 % of build error per coil, the calibration's
/// RMS position error with the geometry refined by `fit-geometry` from the fluxgate mapping is within
/// 2× of the exact geometry's, and at least 5× better than with the drawn geometry; the refinement
/// recovers each coil's displacement and tilt.
#[test]
fn fit_geometry_recovers_the_build_errors_and_the_calibration_accuracy() {
    use coilcal::geometry::refine::{self, RefineParams, RefineStatus};
    let lab = HaloLab::new(HaloConfig::default()).unwrap();
    let (refined, reports) =
        refine::refine(&lab.design, &lab.mapping, &RefineParams::default()).unwrap();
    let mut worst = [0.0f64; 2];
    for ((rep, truth), (built, drawn)) in reports
        .iter()
        .zip(&lab.build_errors)
        .zip(lab.truth.coils.iter().zip(&lab.design.coils))
    {
        assert_eq!(
            rep.status,
            RefineStatus::Refined,
            "{}: {:?}",
            rep.coil,
            rep.message
        );
        // What is left is the fluxgate's noise: the RMS residual is its sd.
        let j = lab
            .mapping
            .coils
            .iter()
            .position(|c| *c == rep.coil)
            .unwrap();
        let rms = (lab.mapping.values.iter().map(|v| v[j] * v[j]).sum::<f64>()
            / lab.mapping.values.len() as f64)
            .sqrt();
        let left = rep.nrmse_after * rms / lab.config.mapping_noise;
        assert!(
            (0.85..1.15).contains(&left),
            "{}: residual {left:.3} x the noise ({} -> {})",
            rep.coil,
            rep.nrmse_before,
            rep.nrmse_after
        );
        let r = refined.coils.iter().find(|c| c.name == rep.coil).unwrap();
        worst[0] = worst[0].max((r.anchor() - built.anchor()).norm());
        let (
            coilcal::geometry::Element::Loop { normal: a, .. },
            coilcal::geometry::Element::Loop { normal: b, .. },
        ) = (&r.elements[0], &built.elements[0])
        else {
            panic!("loops")
        };
        worst[1] = worst[1].max(a.dot(b).clamp(-1.0, 1.0).acos());
        assert!(truth.translation.norm() > 0.9e-3 && drawn.name == rep.coil);
    }
    println!(
        "fit-geometry: worst coil centre error {:.1} um, worst normal error {:.4} deg",
        worst[0] * 1e6,
        worst[1].to_degrees()
    );
    assert!(worst[0] < 0.1e-3 && worst[1] < 0.1f64.to_radians());
    let (exact, bad_exact) = rms_position_error(&lab.truth, &lab);
    let (drawn, bad_drawn) = rms_position_error(&lab.design, &lab);
    let (fitted, bad_fitted) = rms_position_error(&refined, &lab);
    println!(
        "RMS position error: exact geometry {:.1} um, drawn {:.1} um ({bad_drawn} not ok), refined {:.1} um; refined/exact {:.2}, drawn/refined {:.1}",
        exact * 1e6, drawn * 1e6, fitted * 1e6, fitted / exact, drawn / fitted
    );
    assert_eq!(bad_exact + bad_fitted, 0);
    assert!(
        fitted <= 2.0 * exact,
        "refined {fitted:e} vs exact {exact:e}"
    );
    assert!(
        drawn >= 5.0 * fitted,
        "drawn {drawn:e} vs refined {fitted:e}"
    );
}

/// fit-geometry refuses what the mapping cannot determine: readings at one point only (three numbers
/// for six parameters, however many axes) and too few readings leave the coil as given, named.
#[test]
fn fit_geometry_refuses_undetermined_coils() {
    use coilcal::geometry::refine::{self, RefineParams, RefineStatus};
    let lab = HaloLab::new(HaloConfig {
        coils: 4,
        sensors: 1,
        ..Default::default()
    })
    .unwrap();
    let mut one_point = lab.mapping.readings(&(0..30).collect::<Vec<_>>());
    let r0 = one_point.positions[0];
    let set = coilcal_sim::halo::coil_set(&lab.truth);
    for k in 0..30 {
        one_point.positions[k] = r0;
        for c in 0..4 {
            one_point.values[k][c] = set.field(c, &r0).dot(&one_point.axes[k]);
        }
    }
    let (refined, reports) =
        refine::refine(&lab.design, &one_point, &RefineParams::default()).unwrap();
    for (rep, (a, b)) in reports
        .iter()
        .zip(refined.coils.iter().zip(&lab.design.coils))
    {
        assert_eq!(rep.status, RefineStatus::NotDetermined, "{}", rep.coil);
        assert!(
            rep.message.as_deref().unwrap().contains("cannot determine"),
            "{:?}",
            rep.message
        );
        assert_eq!(a.elements, b.elements, "kept as given");
    }
    let few = lab.mapping.readings(&[0, 1, 2, 3, 4, 5]);
    let (_, reports) = refine::refine(&lab.design, &few, &RefineParams::default()).unwrap();
    assert!(reports
        .iter()
        .all(|r| r.status == RefineStatus::NotDetermined
            && r.message
                .as_deref()
                .unwrap()
                .contains("6 readings for 6 parameters")));
}

/// Shield images: with κ = 1 (μ_r → ∞) the tangential field vanishes on the wall, the images keep
/// the field curl- and divergence-free, and the pose Jacobian (images moving with the coil) matches
/// central differences.
#[test]
fn shield_images_satisfy_the_wall_condition_and_their_pose_jacobians() {
    use coilcal::geometry::{Plane, Shield};
    let plane = Plane {
        point: Vec3::new(0.0, 0.0, 0.15),
        normal: Vec3::new(0.1, -0.2, 1.0).normalize(),
    };
    let g = GeometricModel::new(test_coils(), None)
        .unwrap()
        .with_shield(Some(Shield {
            kappa: 1.0,
            planes: vec![plane],
        }))
        .unwrap();
    let (u, v) = {
        let a = plane.normal.cross(&Vec3::x()).normalize();
        (a, plane.normal.cross(&a))
    };
    for c in 0..2 {
        for (x, y) in [(0.0, 0.0), (0.05, -0.03), (-0.1, 0.08)] {
            let on = plane.point + u * x + v * y;
            let (b, j) = g.coil_field_and_jacobian(c, &on);
            let tangential = (b - plane.normal * plane.normal.dot(&b)).norm();
            assert!(
                tangential <= 1e-12 * b.norm(),
                "coil {c}: tangential {tangential:e} of {:e}",
                b.norm()
            );
            assert!(
                (j - j.transpose()).norm() <= 1e-10 * j.norm()
                    && j.trace().abs() <= 1e-10 * j.norm()
            );
        }
    }
    let pose = Pose {
        translation: Vec3::new(1e-3, 2e-3, -1e-3),
        rotation: Vec3::new(-0.04, 0.02, 0.06),
        scale: 0.95,
    };
    for coil in &g.coils {
        let r = Vec3::new(0.03, 0.04, 0.1);
        let posed = coil.posed(&pose);
        let (b, cols) = coil.pose_jacobian(&posed, &pose, &r);
        assert!((b - posed.field(&r)).norm() <= 1e-14 * b.norm());
        let base = [
            pose.translation.x,
            pose.translation.y,
            pose.translation.z,
            pose.rotation.x,
            pose.rotation.y,
            pose.rotation.z,
            pose.scale,
        ];
        let at = |x: &[f64; 7]| Pose {
            translation: Vec3::new(x[0], x[1], x[2]),
            rotation: Vec3::new(x[3], x[4], x[5]),
            scale: x[6],
        };
        let scale = cols.iter().map(|c| c.norm()).fold(0.0, f64::max);
        for k in 0..7 {
            let h = if k < 3 { 1e-7 } else { 1e-6 };
            let (mut xp, mut xm) = (base, base);
            xp[k] += h;
            xm[k] -= h;
            let d = (coil.posed(&at(&xp)).field(&r) - coil.posed(&at(&xm)).field(&r)) / (2.0 * h);
            assert!(
                (d - cols[k]).norm() <= 1e-6 * scale,
                "{} parameter {k}: {d:?} vs {:?}",
                coil.name,
                cols[k]
            );
        }
    }
}

// ---- Issue 21: a geometric model's calibration is judged as a VSH one is ----

use coilcal::calibrate::{Channel, ChannelResult, Nominal, Response};
use coilcal::geometry::{Plane, Shield};
use rand::Rng;
use rand_distr::StandardNormal;

/// How large a channel's noise is: a share of its largest response, or of its RMS response.
#[derive(Clone, Copy)]
enum Noise {
    OfLargest(f64),
    OfRms(f64),
}

/// The channels of `truth` reading the coils of `model` (1 A each, V/A), with white noise of sd
/// `noise`, that sd known (responses_sd.tsv), and each channel's nominal geometry `nominal[i]`.
fn noisy_channels(
    model: &dyn CoilField,
    truth: &[lab::TrueChannel],
    nominal: &[Nominal],
    noise: Noise,
    seed: u64,
) -> (Vec<Excitation>, Vec<Channel>) {
    let exc = Excitation::single_coils(model);
    let mut rng = lab::rng(seed);
    let channels = truth
        .iter()
        .zip(nominal)
        .map(|(t, n)| {
            let y: Vec<f64> = exc
                .iter()
                .map(|e| t.gain * model.excitation_field(&e.beta, &t.position).dot(&t.axis))
                .collect();
            let sd = match noise {
                Noise::OfLargest(k) => k * y.iter().fold(0.0f64, |a, v| a.max(v.abs())),
                Noise::OfRms(k) => {
                    k * (y.iter().map(|v| v * v).sum::<f64>() / y.len() as f64).sqrt()
                }
            };
            Channel {
                name: t.name.clone(),
                sensor: t.sensor.clone(),
                responses: y
                    .iter()
                    .enumerate()
                    .map(|(e, v)| Response {
                        excitation: e,
                        value: v + sd * rng.sample::<f64, _>(StandardNormal),
                        sd: Some(sd),
                    })
                    .collect(),
                nominal: Some(*n),
                excluded: false,
            }
        })
        .collect();
    (exc, channels)
}

/// A result against its truth: position error (m), axis error (rad), relative gain error, and the
/// position error over its reported sd per axis, |Δr| / (√3 sd_pos).
fn errors(r: &ChannelResult, t: &lab::TrueChannel) -> (f64, f64, f64, f64) {
    let dp = (r.position - t.position).norm();
    (
        dp,
        r.axis().dot(&t.axis).clamp(-1.0, 1.0).acos(),
        (r.gain() - t.gain) / t.gain,
        dp / (3f64.sqrt() * r.sd_pos),
    )
}

/// The halo lab's nominal geometry per channel (channels.tsv).
fn halo_nominal(lab: &HaloLab) -> Vec<Nominal> {
    lab.channel_infos
        .iter()
        .map(|i| Nominal {
            position: i.nominal_position.unwrap(),
            axis: i.nominal_axis.unwrap(),
        })
        .collect()
}

/// The ok results' largest error / sd and how many are ok, printed with `label`.
fn ok_summary(label: &str, res: &[ChannelResult], truth: &[lab::TrueChannel]) -> (usize, f64) {
    let (mut n, mut worst, mut far) = (0, 0.0f64, 0.0f64);
    for (r, t) in res.iter().zip(truth) {
        if r.status == Status::Ok {
            let (dp, _, _, z) = errors(r, t);
            if std::env::var("SHOW").is_ok() {
                println!(
                    "  {} {:.3} mm z {z:.2} misfit {:.2} rel {:.2e} {:?}",
                    r.channel,
                    dp * 1e3,
                    r.misfit,
                    r.rel_residual,
                    r.message
                );
            }
            n += 1;
            worst = worst.max(z);
            far = far.max(dp);
        }
    }
    // What `rel_residual <= 0.2` alone (the rule before issue 21) would have passed.
    let (mut old, mut old_worst) = (0, 0.0f64);
    for (r, t) in res.iter().zip(truth) {
        if r.rel_residual <= 0.2 && r.position.iter().all(|x| x.is_finite()) {
            old += 1;
            old_worst = old_worst.max(errors(r, t).0);
        }
    }
    println!(
        "{label}: {n} of {} ok, worst ok error {:.3} mm, {worst:.2} sd (rel_residual <= 0.2: {old}, worst {:.1} mm)",
        res.len(),
        far * 1e3,
        old_worst * 1e3
    );
    (n, worst)
}

/// Issue 21: with the shield wall that the geometry puts 13.5 cm from the centre along x in truth
/// along z, and the noise at 0.6 % of each channel's RMS response (known), no channel is `ok` with
/// an error far beyond its sd (before, by `rel_residual <= 0.2`: all 30 `ok`, up to 3.7 mm off),
/// and with the right wall every channel is.
#[test]
fn a_wrong_shield_plane_is_not_ok() {
    let lab = HaloLab::new(HaloConfig {
        sensors: 10,
        ..Default::default()
    })
    .unwrap();
    let shield = |normal: Vec3| {
        Some(Shield {
            kappa: 1.0,
            planes: vec![Plane {
                point: normal * 0.135,
                normal,
            }],
        })
    };
    let truth = lab.truth.clone().with_shield(shield(Vec3::z())).unwrap();
    let wrong = lab.truth.clone().with_shield(shield(Vec3::x())).unwrap();
    let (exc, channels) = noisy_channels(
        &truth,
        &lab.channels,
        &halo_nominal(&lab),
        Noise::OfRms(0.006),
        7,
    );
    let res = calibrate::calibrate(&wrong, &exc, &channels, &CalibrateParams::default());
    let (_, worst) = ok_summary("wrong shield plane", &res, &lab.channels);
    assert!(worst < 4.0, "an ok channel {worst:.1} sd off");
    let right = calibrate::calibrate(&truth, &exc, &channels, &CalibrateParams::default());
    let (n, worst) = ok_summary("right shield plane", &right, &lab.channels);
    assert!(n == right.len() && worst < 4.0);
}

/// Issue 21: the halo demo's calibration with the drawn geometry (1 mm / 1° / 1 % build errors,
/// which it does not state) has no `ok` channel far beyond its sd (before: `ok` channels 7 sd off).
#[test]
fn the_drawn_halo_geometry_gives_no_ok_channel_far_off() {
    let lab = HaloLab::new(HaloConfig::default()).unwrap();
    let assembled =
        calibrate::assemble(&lab.design, &lab.responses, None, Some(&lab.channel_infos)).unwrap();
    let res = calibrate::calibrate(
        &lab.design,
        &assembled.excitations,
        &assembled.channels,
        &CalibrateParams::default(),
    );
    let (_, worst) = ok_summary("drawn halo geometry", &res, &lab.channels);
    assert!(worst < 4.0, "an ok channel {worst:.1} sd off");
}

/// The NIH MEG Core's dipole jig: 37 coils on a hemisphere of radius 66 mm in rings of 1, 6, 12 and
/// 18 (polar angles 0, 25°, 50°, 75°), tangential moments (alternately along the ring and the
/// meridian) of 2.06·10⁻⁴ A·m² per A; as point dipoles, or with `loop_radius` as the finite loops
/// of that moment, the coil's axis along it. The region is the ball of 110 mm about the centre.
fn jig(loop_radius: Option<f64>) -> GeometricModel {
    match loop_radius {
        None => jig::dipoles(),
        Some(a) => jig::coils(|centre, normal, moment| {
            vec![Element::Loop {
                centre,
                normal,
                radius: a,
                turns: moment / (std::f64::consts::PI * a * a),
            }]
        })
        .unwrap(),
    }
}

/// The jig's 16 single-axis (radial) OPMs 21–30 mm above the coils (87–96 mm from the centre), each
/// 2–5 mm and 2–5° off its layout position, and a nominal geometry `offset` (m) and `tilt` (rad) off
/// the truth in random directions: the start of the fits.
fn jig_sensors(offset: f64, tilt: f64, seed: u64) -> (Vec<lab::TrueChannel>, Vec<Nominal>) {
    let mut rng = lab::rng(seed);
    let mut truth = Vec::new();
    let mut nominal = Vec::new();
    for s in 0..jig::SENSORS {
        let dir = jig::sensor_direction(s);
        let radius = rng.random_range(0.087..0.096);
        let shift = random_perpendicular(&dir, &mut rng) * rng.random_range(2e-3..5e-3);
        let turn = random_perpendicular(&dir, &mut rng) * rng.random_range(2f64..5.0).to_radians();
        let axis = nalgebra::Rotation3::new(turn) * dir;
        let t = lab::TrueChannel {
            name: format!("s{:02}", s + 1),
            sensor: format!("s{:02}", s + 1),
            position: dir * radius + shift,
            axis,
            gain: 2.7e9,
        };
        let off = random_perpendicular(&Vec3::new(0.3, -0.5, 0.8).normalize(), &mut rng);
        let rot = random_perpendicular(&axis, &mut rng) * tilt;
        nominal.push(Nominal {
            position: t.position + off * offset,
            axis: nalgebra::Rotation3::new(rot) * axis,
        });
        truth.push(t);
    }
    (truth, nominal)
}

/// Issue 21: the dipole jig, fitted with its exact model from nominal geometries 30 mm / 45° and
/// 40 mm / 60° off, noise 0.1 % of each sensor's largest response: every fit that is `ok` is at
/// the truth to within a few sd (before: 5 and 10 of 160 fits `ok` 31–54 mm away, relative
/// residuals 2–11 % against 0.4 % at the truth); and the global start finds the truth for nearly all.
#[test]
fn far_starts_on_the_dipole_jig_converge_to_the_truth_or_are_flagged() {
    let model = jig(None);
    for (offset, tilt) in [(0.03, 45f64), (0.04, 60.0)] {
        let (mut ok, mut far_ok, mut z2) = (0, 0, 0.0);
        for seed in 0..10 {
            let (truth, nominal) = jig_sensors(offset, tilt.to_radians(), 100 + seed);
            let (exc, channels) =
                noisy_channels(&model, &truth, &nominal, Noise::OfLargest(1e-3), 200 + seed);
            let res = calibrate::calibrate(&model, &exc, &channels, &CalibrateParams::default());
            for (r, t) in res.iter().zip(&truth) {
                if std::env::var("SHOW").is_ok() && errors(r, t).0 > 5e-3 {
                    println!(
                        "  far: {} {:.1} mm rel {:.3} {:?}",
                        r.channel,
                        errors(r, t).0 * 1e3,
                        r.rel_residual,
                        r.status
                    );
                }
                if r.status == Status::Ok {
                    let (dp, _, _, z) = errors(r, t);
                    ok += 1;
                    z2 += z * z;
                    if z > 5.0 {
                        far_ok += 1;
                        println!(
                            "  {} {:.1} mm, {z:.1} sd, rel {:.2e}",
                            r.channel,
                            dp * 1e3,
                            r.rel_residual
                        );
                    }
                }
            }
        }
        let z = (z2 / ok.max(1) as f64).sqrt();
        println!(
            "jig from {:.0} mm / {tilt:.0} deg: {ok} of 160 ok, {far_ok} of them > 5 sd off, RMS z {z:.2}",
            offset * 1e3
        );
        assert_eq!(far_ok, 0);
        assert!(ok >= 150, "{ok} of 160 ok");
    }
}

/// The RMS relative error of `model`'s coil fields against `truth`'s at the sensors `at`: the
/// relative model error ε a user states for it (geometry.json `model_error`).
fn relative_error(model: &GeometricModel, truth: &GeometricModel, at: &[lab::TrueChannel]) -> f64 {
    let (mut num, mut den) = (0.0, 0.0);
    for t in at {
        for c in 0..model.coils.len() {
            let (a, _) = model.coil_field_and_jacobian(c, &t.position);
            let (b, _) = truth.coil_field_and_jacobian(c, &t.position);
            num += (a - b).norm_squared();
            den += b.norm_squared();
        }
    }
    (num / den).sqrt()
}

/// Issue 21: the jig's finite coils (loops of 5 mm radius) modelled as point dipoles. With the
/// dipoles' relative error stated (geometry.json `model_error`) they are `ok` and their sd honest: position
/// error / sd within 0.7–1.4 in RMS (before: 1.40, every channel `ok`).
#[test]
fn a_stated_model_error_gives_honest_sd_for_finite_coils_drawn_as_dipoles() {
    let truth = jig(Some(0.005));
    let drawn = jig(None);
    let (sensors, _) = jig_sensors(0.0, 0.0, 1);
    let eps = relative_error(&drawn, &truth, &sensors);
    let stated = drawn
        .clone()
        .with_model_errors(vec![eps; drawn.coils.len()])
        .unwrap();
    let (mut z2, mut ok, mut flagged, mut z2_exact, mut ok_exact) = (0.0, 0, 0, 0.0, 0);
    for seed in 0..10 {
        let (t, nominal) = jig_sensors(0.005, 5f64.to_radians(), 300 + seed);
        let (exc, channels) =
            noisy_channels(&truth, &t, &nominal, Noise::OfLargest(1e-3), 400 + seed);
        let exact = calibrate::calibrate(&drawn, &exc, &channels, &CalibrateParams::default());
        flagged += exact.iter().filter(|r| r.status == Status::PoorFit).count();
        for (r, t) in exact.iter().zip(&t).filter(|(r, _)| r.status == Status::Ok) {
            ok_exact += 1;
            z2_exact += errors(r, t).3.powi(2);
        }
        let res = calibrate::calibrate(&stated, &exc, &channels, &CalibrateParams::default());
        for (r, t) in res.iter().zip(&t) {
            if r.status == Status::Ok {
                ok += 1;
                z2 += errors(r, t).3.powi(2);
            }
        }
    }
    let z = (z2 / ok.max(1) as f64).sqrt();
    let z_exact = (z2_exact / ok_exact.max(1) as f64).sqrt();
    println!(
        "point dipoles for 5 mm loops: stated model error {:.2} %, {ok} of 160 ok, RMS z {z:.2}; \
         without it {flagged} of 160 poor-fit, {ok_exact} ok with RMS z {z_exact:.2}",
        eps * 100.0
    );
    assert!(ok >= 150 && (0.7..=1.4).contains(&z), "{ok} ok, z {z:.2}");
}

/// Issue 21, no crying wolf: the halo chain (fit-geometry, then calibrate with the refined geometry
/// and the model errors it records) over seeds: nearly every channel `ok`, position error / sd
/// within 0.7–1.4 in RMS.
#[test]
fn the_refined_halo_geometry_stays_ok_with_honest_sd() {
    use coilcal::geometry::refine::{self, RefineParams};
    let (mut ok, mut n, mut z2) = (0, 0, 0.0);
    for seed in [12, 13, 14] {
        let lab = HaloLab::new(HaloConfig {
            seed,
            ..Default::default()
        })
        .unwrap();
        let (refined, _) =
            refine::refine(&lab.design, &lab.mapping, &RefineParams::default()).unwrap();
        assert!(refined.model_errors().iter().all(|&e| e > 0.0));
        let assembled =
            calibrate::assemble(&refined, &lab.responses, None, Some(&lab.channel_infos)).unwrap();
        let res = calibrate::calibrate(
            &refined,
            &assembled.excitations,
            &assembled.channels,
            &CalibrateParams::default(),
        );
        for (r, t) in res.iter().zip(&lab.channels) {
            n += 1;
            if r.status == Status::Ok {
                ok += 1;
                z2 += errors(r, t).3.powi(2);
            }
        }
    }
    let z = (z2 / ok.max(1) as f64).sqrt();
    println!("refined halo, 3 seeds: {ok} of {n} ok, RMS z {z:.2}");
    assert!(ok as f64 >= 0.95 * n as f64 && (0.7..=1.4).contains(&z));
}

/// Issue 21: fit-geometry names a coil whose residual stays far above the others' (one coil built
/// with an extra loop): `poor-fit`, its residual's ratio in the message, its model error its whole
/// residual; the others refined (before: "refined 24 of 24").
#[test]
fn fit_geometry_flags_a_coil_with_an_extra_loop() {
    use coilcal::geometry::refine::{self, RefineParams, RefineStatus};
    let lab = HaloLab::new(HaloConfig::default()).unwrap();
    let mut coils = lab.truth.coils.clone();
    let Element::Loop {
        centre,
        normal,
        radius,
        ..
    } = coils[4].elements[0]
    else {
        panic!("a loop")
    };
    let mut elements = coils[4].elements.clone();
    // An extra loop of 5 turns 3 cm beside the winding, in its plane (a lead's loop).
    let aside = normal.cross(&Vec3::new(0.3, 0.4, 0.5)).normalize();
    elements.push(Element::Loop {
        centre: centre + aside * 0.03,
        normal,
        radius: radius * 0.5,
        turns: 5.0,
    });
    coils[4] = Coil::new(&coils[4].name, elements).unwrap();
    let built = GeometricModel::new(coils, lab.truth.region).unwrap();
    let set = coilcal_sim::halo::coil_set(&built);
    let mapping = lab::triaxial_mapping(&set, 200, &Vec3::zeros(), 0.085, 5e-10, 16);
    let (refined, reports) =
        refine::refine(&lab.design, &mapping, &RefineParams::default()).unwrap();
    for (c, r) in reports.iter().enumerate() {
        let want = if c == 4 {
            RefineStatus::PoorFit
        } else {
            RefineStatus::Refined
        };
        assert_eq!(
            r.status, want,
            "{}: {:?} {:.2e}",
            r.coil, r.message, r.nrmse_after
        );
    }
    let r = &reports[4];
    println!("extra loop: {}: {}", r.coil, r.message.as_deref().unwrap());
    assert!(r
        .message
        .as_deref()
        .unwrap()
        .contains("x the median coil's"));
    assert_eq!(refined.model_errors()[4], r.nrmse_after);
}
