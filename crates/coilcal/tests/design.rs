//! `design`: the Cramér–Rao bound against closed forms and against a Monte Carlo of `calibrate` with
//! exact models, identifiability and suggestions, and the mapping design on the paper's simulated lab.

use coilcal::calibrate::{self, CalibrateParams, Excitation, Status};
use coilcal::currents::{self, CurrentsParams};
use coilcal::design::mapping::{self, Criterion, MappingParams};
use coilcal::design::{self, DesignChannel, DesignStatus};
use coilcal::model::{self, FitParams, Model};
use coilcal::vsh;
use coilcal::Vec3;
use coilcal_sim::lab::{self, CoilSet, TrueChannel};
use coilcal_sim::paper::{PaperConfig, PaperLab};
use rand::seq::SliceRandom;

fn design_channels(truth: &[TrueChannel]) -> Vec<DesignChannel> {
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

/// Single coils at `peak` over the reference sphere, then the 8 Eq. 7 designs at `peak`.
fn protocol(model: &Model, peak: f64) -> Vec<Excitation> {
    let points = currents::sphere_points(&model.origin, model.reference_radius, 500);
    let (mut exc, _) = design::peak_drives(model, &points, peak).unwrap();
    let report = currents::design(
        model,
        &points,
        &CurrentsParams {
            components: currents::parse_components("l1,l2", model.lmax()).unwrap(),
            peak,
            max_current: None,
        },
    )
    .unwrap();
    exc.extend(
        report
            .designs
            .iter()
            .map(|d| Excitation::from_currents(model, &d.name, &d.currents)),
    );
    exc
}

/// The acceptance test of issue 8: with exact models (responses from the VSH model itself, white noise
/// only, its sd known), the empirical RMS errors of `calibrate` over 300 noise realizations are within
/// 10 % of the Cramér–Rao bound of `design::predict` at the true parameters (pooled over the channels),
/// and every channel's within 0.8–1.25.
#[test]
fn calibrate_reaches_the_cramer_rao_bound_with_exact_models() {
    let model = lab::synthetic_model(12, 5, 11).unwrap();
    let peak = 10e-9;
    let noise = 5e-13;
    let exc = protocol(&model, peak);
    let truth = lab::random_channels(12, 2, &model.origin, 0.06, 2.7e9, 3);
    let chans = design_channels(&truth);
    let pred = design::predict(&model, &exc, &chans, noise).unwrap();
    for p in &pred {
        assert_eq!(p.status, DesignStatus::Ok, "{}: {:?}", p.channel, p.message);
        assert_eq!(p.rank, p.params);
    }
    let runs = 300;
    let mut sq = vec![[0.0f64; 3]; truth.len()];
    // calibrate's own reported sd, squared, for the report (not asserted: its covariance has its own
    // tests).
    let mut reported = [0.0f64; 3];
    let mut not_ok = 0;
    for run in 0..runs {
        let mut channels = lab::model_channels(&model, &exc, &truth, noise, 1000 + run);
        for (c, t) in channels.iter_mut().zip(&truth) {
            for r in &mut c.responses {
                r.sd = Some(noise * t.gain);
            }
        }
        let res = calibrate::calibrate(&model, &exc, &channels, &CalibrateParams::default());
        for ((r, t), acc) in res.iter().zip(&truth).zip(sq.iter_mut()) {
            if r.status != Status::Ok {
                not_ok += 1;
                continue;
            }
            acc[0] += (r.position - t.position).norm_squared() / 3.0;
            acc[1] += r.axis().dot(&t.axis).clamp(-1.0, 1.0).acos().powi(2);
            acc[2] += ((r.gain() - t.gain) / t.gain).powi(2);
        }
        for (r, p) in res.iter().zip(&pred) {
            reported[0] += (r.sd_pos / p.sd_pos).powi(2);
            reported[1] += (r.sd_angle / p.sd_angle).powi(2);
            reported[2] += (r.sd_gain / p.sd_gain).powi(2);
        }
    }
    assert_eq!(not_ok, 0, "every fit of a noise-only exact model ends ok");
    let names = ["position", "angle", "gain"];
    let mut pooled = [0.0; 3];
    let mut range = [(f64::INFINITY, 0.0f64); 3];
    for (acc, p) in sq.iter().zip(&pred) {
        let bound = [p.sd_pos, p.sd_angle, p.sd_gain];
        for k in 0..3 {
            let ratio = (acc[k] / runs as f64).sqrt() / bound[k];
            pooled[k] += ratio * ratio / truth.len() as f64;
            range[k] = (range[k].0.min(ratio), range[k].1.max(ratio));
            assert!(
                (0.8..=1.25).contains(&ratio),
                "{} {}: empirical/CRB {ratio:.3}",
                p.channel,
                names[k]
            );
        }
    }
    for k in 0..3 {
        let ratio = pooled[k].sqrt();
        println!(
            "{}: empirical RMS / CRB pooled {ratio:.4}, per channel {:.3}..{:.3} ({runs} runs, {} channels); \
             calibrate's reported sd / CRB (RMS) {:.4}",
            names[k],
            range[k].0,
            range[k].1,
            truth.len(),
            (reported[k] / (runs as f64 * truth.len() as f64)).sqrt()
        );
        assert!(
            (0.9..=1.1).contains(&ratio),
            "{}: pooled empirical/CRB {ratio:.4} not within 10 %",
            names[k]
        );
    }
}

/// Closed form at the origin with pure components: three orthogonal homogeneous fields of magnitude B
/// give Σ_g = (σ/B)² I, so sd_gain = σ_B/B and sd_angle = √2 σ_B/B; the pure gradients make no field at
/// the origin, so position and gain decouple and Σ_r = σ² (Σ_e G_e g gᵀ G_e)⁻¹.
#[test]
fn bound_matches_the_closed_form_for_pure_components_at_the_origin() {
    let model = lab::synthetic_model(12, 3, 5).unwrap();
    let n = model.basis().len();
    let b = 2e-9;
    let noise = 1e-12;
    let exc: Vec<Excitation> = (0..8)
        .map(|k| {
            let mut beta = vec![0.0; n];
            beta[k] = 1.0;
            let (l, m) = vsh::degree_order(k);
            // Homogeneous: |H| = B; gradient: unit coefficient times B / (field of a unit l = 1).
            let unit_h = model
                .field(
                    &{
                        let mut e = vec![0.0; n];
                        e[0] = 1.0;
                        e
                    },
                    &model.origin,
                )
                .norm();
            beta[k] = b / unit_h * if l == 1 { 1.0 } else { 10.0 };
            Excitation {
                name: format!("l{l}m{m}"),
                beta,
                currents: vec![0.0; model.coils.len()],
            }
        })
        .collect();
    let gain = 3.0;
    let axis = Vec3::new(0.3, -0.5, 0.8).normalize();
    let ch = DesignChannel {
        name: "c".into(),
        sensor: "s".into(),
        position: model.origin,
        axis,
        gain,
    };
    let p = &design::predict(&model, &exc, &[ch], noise).unwrap()[0];
    assert!(
        (p.sd_gain / (noise / b) - 1.0).abs() < 1e-9,
        "{}",
        p.sd_gain
    );
    assert!(
        (p.sd_angle / (2f64.sqrt() * noise / b) - 1.0).abs() < 1e-9,
        "{}",
        p.sd_angle
    );
    let g = axis * gain;
    let mut info = coilcal::Mat3::zeros();
    for e in &exc[3..] {
        let (field, jac) = model.field_and_jacobian(&e.beta, &model.origin);
        assert!(field.norm() < 1e-20);
        let row = jac.transpose() * g;
        info += row * row.transpose();
    }
    let sigma = gain * noise;
    let cov = info.try_inverse().unwrap() * sigma * sigma;
    let expected = (cov.trace() / 3.0).sqrt();
    assert!(
        (p.sd_pos / expected - 1.0).abs() < 1e-9,
        "{} vs {expected}",
        p.sd_pos
    );
}

/// A three-axis Helmholtz set cannot locate a sensor: `predict` says unidentifiable and names the
/// missing transverse gradients (calibrate's message), and `suggest` puts a transverse gradient first.
#[test]
fn helmholtz_set_is_unidentifiable_and_suggest_adds_a_transverse_gradient() {
    let coils = CoilSet::helmholtz();
    let centre = Vec3::zeros();
    let m = lab::triaxial_mapping(&coils, 60, &centre, 0.1, 0.0, 4);
    let (model, _) = model::fit(
        &m,
        &FitParams {
            lmax: 3,
            origin: Some(centre),
        },
    )
    .unwrap();
    let points = currents::sphere_points(&model.origin, model.reference_radius, 500);
    let (exc, _) = design::peak_drives(&model, &points, 1e-8).unwrap();
    let truth = lab::random_channels(4, 2, &centre, 0.05, 1.0, 9);
    let chans = design_channels(&truth);
    let pred = design::predict(&model, &exc, &chans, 1e-12).unwrap();
    for p in &pred {
        assert_eq!(p.status, DesignStatus::Unidentifiable);
        let msg = p.message.as_deref().unwrap();
        assert!(msg.contains("transverse gradient"), "{msg}");
    }
    let cands = design::component_candidates(&model, &points, 1e-8);
    let s = design::suggest(&model, &exc, &chans, 1e-12, &cands).unwrap();
    let best = &s[0];
    assert!(best.name.starts_with("l=2,"), "{best:?}");
    assert!(best.name.contains("transverse"), "{best:?}");
    // Even with it added a single transverse gradient may not make every channel identifiable; it
    // must leave fewer unidentifiable channels than any l = 1 or l >= 3 component.
    let worst_other = s
        .iter()
        .filter(|x| !x.name.starts_with("l=2,"))
        .map(|x| x.unidentifiable)
        .min()
        .unwrap();
    assert!(best.unidentifiable < worst_other || best.unidentifiable == 0);
}

/// Greedy D-optimal placements beat random ones on det M, the ratios to all candidates are in range,
/// and A-optimal choices have a smaller summed variance than D-optimal ones or random ones.
#[test]
fn greedy_placements_beat_random_ones() {
    let cfg = PaperConfig::default();
    let lab = PaperLab::new(&cfg).unwrap();
    let cands = mapping::placements_of(&lab.mapping);
    assert_eq!(cands.len(), 108);
    let params = |criterion| MappingParams {
        lmax: 5,
        origin: None,
        count: 30,
        criterion,
    };
    let d = mapping::choose(&cands, &params(Criterion::D)).unwrap();
    let a = mapping::choose(&cands, &params(Criterion::A)).unwrap();
    let (dd, da) = (*d.d_ratio.last().unwrap(), *d.a_ratio.last().unwrap());
    let (ad, aa) = (*a.d_ratio.last().unwrap(), *a.a_ratio.last().unwrap());
    println!("D-optimal 30/108: d_ratio {dd:.3}, a_ratio {da:.3}; A-optimal: d_ratio {ad:.3}, a_ratio {aa:.3}");
    assert!(dd > 0.0 && dd < 1.0 && da > 1.0 && aa > 1.0);
    assert!(aa <= da * 1.0001, "A-optimal {aa} vs D-optimal {da}");
    // Random subsets of 30 (seeded), scored the same way.
    let mut rng = lab::rng(17);
    let mut idx: Vec<usize> = (0..cands.len()).collect();
    for _ in 0..20 {
        idx.shuffle(&mut rng);
        let (rd, ra) = mapping::ratios(&cands, &idx[..30], 5, None).unwrap();
        assert!(rd < dd, "random d_ratio {rd} vs greedy {dd}");
        assert!(ra > aa, "random a_ratio {ra} vs greedy A-optimal {aa}");
    }
    // The ratios of the greedy steps agree with scoring the chosen set afresh.
    let (rd, ra) = mapping::ratios(&cands, &d.chosen, 5, None).unwrap();
    assert!((rd / dd - 1.0).abs() < 1e-9 && (ra / da - 1.0).abs() < 1e-9);
}

/// RMS fluxgate-validation errors (position m, angle rad, relative gain) squared and summed over the
/// channels, and their count, of the paper pipeline with the coil models fitted to `m`.
fn validation_errors(
    lab: &PaperLab,
    m: &coilcal::types::Mapping,
    origin: Vec3,
) -> ([f64; 3], usize) {
    let (model, _) = model::fit(
        m,
        &FitParams {
            lmax: 5,
            origin: Some(origin),
        },
    )
    .unwrap();
    let report = currents::design(
        &model,
        &lab.mapping.positions,
        &CurrentsParams {
            components: currents::parse_components("l1,l2", 5).unwrap(),
            peak: 12.5e-9,
            max_current: None,
        },
    )
    .unwrap();
    let exc = report.excitations(&model.coils, 1.0);
    let fg = lab.fluxgate_responses(Some(&exc)).unwrap();
    let a = calibrate::assemble(
        &model,
        &fg,
        Some(&exc),
        Some(&lab::sensor_infos(&lab.fluxgate)),
    )
    .unwrap();
    // Every response's fit (the mapping design's acceptance was measured with it).
    let res = calibrate::calibrate(
        &model,
        &a.excitations,
        &a.channels,
        &CalibrateParams {
            final_fit: calibrate::FinalFit::AllResponses,
            ..Default::default()
        },
    );
    let mut e = [0.0; 3];
    for (r, t) in res.iter().zip(&lab.fluxgate) {
        assert_eq!(r.status, Status::Ok, "{}: {:?}", r.channel, r.message);
        e[0] += (r.position - t.position).norm_squared();
        e[1] += r.axis().dot(&t.axis).clamp(-1.0, 1.0).acos().powi(2);
        e[2] += ((r.gain() - t.gain) / t.gain).powi(2);
    }
    (e, res.len())
}

/// Issue 8: on the simulated lab, 30 placements chosen A-optimally (the default of `design-mapping`)
/// from the 108 of the fluxgate mapping give a fluxgate-validation calibration within 1.5× the
/// accuracy of the full mapping: RMS position and angle errors against the truth, pooled over 8 labs
/// (seeds 0..8; one lab's 18 validation channels are too few for a stable RMS), and better than 30
/// placements drawn at random.
#[test]
fn thirty_chosen_placements_calibrate_within_one_and_a_half_times_the_full_mapping() {
    let mut full = [0.0; 3];
    let mut chosen = [0.0; 3];
    let mut random = [0.0; 3];
    let mut count = 0;
    for seed in 0..8 {
        let lab = PaperLab::new(&PaperConfig {
            seed,
            ..Default::default()
        })
        .unwrap();
        let cands = mapping::placements_of(&lab.mapping);
        let design = mapping::choose(
            &cands,
            &MappingParams {
                lmax: 5,
                origin: None,
                count: 30,
                criterion: Criterion::A,
            },
        )
        .unwrap();
        let sub = mapping::subset(&lab.mapping, &cands, &design.chosen);
        assert_eq!(sub.positions.len(), 90);
        let mut idx: Vec<usize> = (0..cands.len()).collect();
        idx.shuffle(&mut lab::rng(seed));
        let rnd = mapping::subset(&lab.mapping, &cands, &idx[..30]);
        let (f, n) = validation_errors(&lab, &lab.mapping, design.origin);
        let (c, _) = validation_errors(&lab, &sub, design.origin);
        let (r, _) = validation_errors(&lab, &rnd, design.origin);
        for k in 0..3 {
            full[k] += f[k];
            chosen[k] += c[k];
            random[k] += r[k];
        }
        count += n;
        println!(
            "seed {seed}: position {:.3} / {:.3} / {:.3} mm, angle {:.3} / {:.3} / {:.3} deg (108 / 30 chosen / 30 random); \
             d_ratio {:.3}, a_ratio {:.3}",
            (f[0] / n as f64).sqrt() * 1e3,
            (c[0] / n as f64).sqrt() * 1e3,
            (r[0] / n as f64).sqrt() * 1e3,
            (f[1] / n as f64).sqrt().to_degrees(),
            (c[1] / n as f64).sqrt().to_degrees(),
            (r[1] / n as f64).sqrt().to_degrees(),
            design.d_ratio.last().unwrap(),
            design.a_ratio.last().unwrap()
        );
    }
    let rms = |e: &[f64; 3], k: usize| (e[k] / count as f64).sqrt();
    println!(
        "pooled: position {:.3} / {:.3} / {:.3} mm, angle {:.3} / {:.3} / {:.3} deg, gain {:.3} / {:.3} / {:.3} % \
         (108 / 30 chosen / 30 random)",
        rms(&full, 0) * 1e3,
        rms(&chosen, 0) * 1e3,
        rms(&random, 0) * 1e3,
        rms(&full, 1).to_degrees(),
        rms(&chosen, 1).to_degrees(),
        rms(&random, 1).to_degrees(),
        rms(&full, 2) * 100.0,
        rms(&chosen, 2) * 100.0,
        rms(&random, 2) * 100.0
    );
    for (k, what) in [(0, "position"), (1, "angle")] {
        let ratio = rms(&chosen, k) / rms(&full, k);
        assert!(ratio <= 1.5, "{what}: 30 chosen / 108 = {ratio:.3}");
        assert!(
            rms(&chosen, k) < rms(&random, k),
            "{what}: chosen {} vs random {}",
            rms(&chosen, k),
            rms(&random, k)
        );
    }
}

/// What `coilcal design` promises for the protocol as recorded: single-coil responses reported per
/// ampere (V/A, standard error σ/I_c at the peak-drive current I_c) and designed excitations at their
/// currents. The Monte Carlo of `calibrate` on such data (200 runs) matches the prediction made with
/// the peak-scaled drives within 0.8–1.25 per channel.
#[test]
fn design_agrees_with_calibrate_on_per_ampere_single_coil_responses() {
    let model = lab::synthetic_model(10, 4, 21).unwrap();
    let peak = 5e-9;
    let noise = 1e-12;
    let points = currents::sphere_points(&model.origin, model.reference_radius, 500);
    let scaled = protocol(&model, peak);
    let (_, current) = design::peak_drives(&model, &points, peak).unwrap();
    // The same excitations as calibrate sees them: single coils per ampere, then the designs.
    let mut per_ampere = Excitation::single_coils(&model);
    per_ampere.extend(scaled[model.coils.len()..].iter().cloned());
    let truth = lab::random_channels(6, 2, &model.origin, 0.07, 1e8, 8);
    let pred = design::predict(&model, &scaled, &design_channels(&truth), noise).unwrap();
    let runs = 200;
    let mut sq = vec![[0.0f64; 3]; truth.len()];
    for run in 0..runs {
        // Field noise σ_B at the drive I_c is σ_B / I_c per ampere.
        let unit = lab::model_channels(&model, &per_ampere, &truth, 0.0, 0);
        let noisy = lab::model_channels(&model, &scaled, &truth, noise, 5000 + run);
        let channels: Vec<calibrate::Channel> = unit
            .into_iter()
            .zip(&noisy)
            .zip(&truth)
            .map(|((mut c, n), t)| {
                for (e, r) in c.responses.iter_mut().enumerate() {
                    let s = if e < current.len() { current[e] } else { 1.0 };
                    let exact = r.value;
                    let err = n.responses[e].value - exact * s;
                    r.value = exact + err / s;
                    r.sd = Some(noise * t.gain / s);
                }
                c
            })
            .collect();
        let res = calibrate::calibrate(&model, &per_ampere, &channels, &CalibrateParams::default());
        for ((r, t), acc) in res.iter().zip(&truth).zip(sq.iter_mut()) {
            assert_eq!(r.status, Status::Ok);
            acc[0] += (r.position - t.position).norm_squared() / 3.0;
            acc[1] += r.axis().dot(&t.axis).clamp(-1.0, 1.0).acos().powi(2);
            acc[2] += ((r.gain() - t.gain) / t.gain).powi(2);
        }
    }
    for (acc, p) in sq.iter().zip(&pred) {
        let bound = [p.sd_pos, p.sd_angle, p.sd_gain];
        for k in 0..3 {
            let ratio = (acc[k] / runs as f64).sqrt() / bound[k];
            assert!(
                (0.8..=1.25).contains(&ratio),
                "{} param {k}: {ratio:.3}",
                p.channel
            );
        }
    }
}

/// The grid of `design --grid`: with spacing R/2, the integer points of norm ≤ 2 (33 of them, counted
/// directly), each a triaxial sensor at the origin + offset, inside the reference ball; the same count
/// for the candidate grid of `design-mapping`.
#[test]
fn grid_holds_the_lattice_points_of_the_ball() {
    let model = lab::synthetic_model(3, 2, 1).unwrap();
    let r = model.reference_radius;
    let expected = (-2i32..=2)
        .flat_map(|i| {
            (-2i32..=2).flat_map(move |j| (-2i32..=2).map(move |k| i * i + j * j + k * k))
        })
        .filter(|n| *n <= 4)
        .count();
    assert_eq!(expected, 33);
    let g = design::grid_channels(&model, r / 2.0).unwrap();
    assert_eq!(g.len(), 3 * expected);
    for c in &g {
        assert!((c.position - model.origin).norm() <= r * (1.0 + 1e-9));
        assert!((c.axis.norm() - 1.0).abs() < 1e-15);
    }
    let p = mapping::grid_points(&model.origin, r, r / 2.0).unwrap();
    assert_eq!(p.len(), expected);
    assert!(design::grid_channels(&model, 0.0).is_err());
    assert!(design::grid_channels(&model, r / 1000.0).is_err());
}
