//! Honest sd on simulated labs that no constant is tuned on (`examples/independent_labs/lab.rs`:
//! random coil sets, mappings and arrays); the sweep over every case is that example.

#[path = "../examples/independent_labs/lab.rs"]
mod lab;

use lab::{Array, Case, Tally};

/// Placement-refined models on the hard labs (1 mm / 1° placement errors): the frame's pose, which
/// no reading tells, is in the sd. (Without it the angle's error / sd was 5.7–9 and the position's
/// 2.2–2.5 over 12 labs.)
#[test]
fn refined_models_sd_match_errors_on_independent_labs() {
    let mut failures = Vec::new();
    for array in [Array::Fluxgate, Array::Opm] {
        let mut t = [Tally::default(); 2];
        for seed in 1..=12 {
            let case = Case {
                seed,
                array,
                placement: (1e-3, 1f64.to_radians()),
                noise: 1e-5,
            };
            let m = lab::measure(&case, true);
            t[0].merge(&m[0]);
            t[1].merge(&m[1]);
        }
        for (k, known) in t.iter().zip(["known noise", "noise unknown"]) {
            let [pos, ang, _] = k.ratios();
            eprintln!("{array:?}, {known}: error/sd position {pos:.2}, angle {ang:.2}");
            for (what, r) in [("position", pos), ("angle", ang)] {
                if !(0.7..=1.4).contains(&r) || k.not_ok > 0 {
                    failures.push(format!(
                        "{array:?}, {known}: {what} {r:.2}, {} not ok",
                        k.not_ok
                    ));
                }
            }
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

/// Plain (unrefined) models on the easy and hard labs (0.3 mm / 0.3° and 1 mm / 1° placement
/// errors), the models' error dominating: the model error's point share, read off the mapping's
/// held-out split ([`coilcal::model::fit`]), makes the sd neither conservative nor optimistic.
/// (With the constant share τ = 0.1 and C scaled to the held-out mean square that `model::fit`
/// used before, error / sd was 0.74–0.83 over these labs.)
#[test]
fn plain_models_sd_match_errors_on_independent_labs() {
    let mut failures = Vec::new();
    for (placement, pname) in [(0.3e-3, "easy"), (1e-3, "hard")] {
        for array in [Array::Fluxgate, Array::Opm] {
            let mut t = [Tally::default(); 2];
            for seed in 1..=8 {
                let case = Case {
                    seed,
                    array,
                    placement: (placement, (placement * 1e3).to_radians()),
                    noise: 1e-5,
                };
                let m = lab::measure(&case, false);
                t[0].merge(&m[0]);
                t[1].merge(&m[1]);
            }
            for (k, known) in t.iter().zip(["known noise", "noise unknown"]) {
                let [pos, ang, _] = k.ratios();
                eprintln!("{pname} {array:?}, {known}: error/sd position {pos:.2}, angle {ang:.2}");
                for (what, r) in [("position", pos), ("angle", ang)] {
                    if !(0.85..=1.3).contains(&r) || k.not_ok > 0 {
                        failures.push(format!(
                            "{pname} {array:?}, {known}: {what} {r:.2}, {} not ok",
                            k.not_ok
                        ));
                    }
                }
            }
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

/// The model error a plain model states ([`coilcal::model::fit`]) against its actual error at
/// the sensors, B_c(r) − B̂_c(r) from the simulator's coils: the RMS over coils, sensors and field
/// components against the stated E|δB|²/3 = C_cc tr(τ I₃ + W G Wᵀ)/3, pooled over labs. The point
/// share it finds is small (under 0.09): the mapping's placement errors, not the truncation, make
/// most of its error. (The constant τ = 0.1 with C scaled to the held-out mean square, the rule
/// before, stated 1.15–1.6 times the actual error per lab.)
#[test]
fn stated_model_error_matches_the_actual_one_at_the_sensors() {
    use coilcal::model::{self, FitParams};
    use coilcal::Vec3;
    let mut failures = Vec::new();
    for (placement, pname) in [(0.3e-3, "easy"), (1e-3, "hard")] {
        for array in [Array::Fluxgate, Array::Opm] {
            let (mut actual, mut stated, mut tau) = (0.0, 0.0, 0.0f64);
            for seed in 1..=6 {
                let l = lab::lab(&Case {
                    seed,
                    array,
                    placement: (placement, (placement * 1e3).to_radians()),
                    noise: 1e-5,
                });
                let fit = FitParams {
                    lmax: 5,
                    origin: None,
                };
                let (m, _) = model::fit(&l.mapping, &fit).unwrap();
                let err = m.error.as_ref().unwrap();
                tau = tau.max(err.point_share);
                let mut sensors: Vec<Vec3> = l.truth.iter().map(|t| t.position).collect();
                sensors.dedup();
                let mut w = vec![Vec3::zeros(); m.basis().len()];
                for r in &sensors {
                    m.basis().fields(&(r - m.origin), &mut w);
                    let gamma = err.spatial_factor(&w);
                    for c in 0..m.coils.len() {
                        let fitted = m.field(m.coefficients.column(c).as_slice(), r);
                        actual += (l.coils.field(c, r) - fitted).norm_squared() / 3.0;
                        stated += err.covariance[(c, c)] * gamma.trace() / 3.0;
                    }
                }
            }
            let ratio = (actual / stated).sqrt();
            eprintln!("{pname} {array:?}: actual / stated model error {ratio:.2}, τ ≤ {tau:.3}");
            if !(0.85..=1.2).contains(&ratio) {
                failures.push(format!("{pname} {array:?}: ratio {ratio:.2}, τ {tau:.3}"));
            }
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

/// Plain models on the easy labs with the noise dominating (3 % of the responses) and no standard
/// errors given: the noise level fitted per channel and kind of response (`calibrate::fit`'s
/// module doc) makes the sd neither conservative nor optimistic. (One level pooled over a sensor's
/// residuals, whose 1/RMS weights leave the single-coil and designed responses at different
/// levels, gave position error / sd 1.24–1.26 over these labs; with known noise it is 0.94–0.95.)
#[test]
fn noise_unknown_sd_match_errors_when_noise_dominates() {
    let mut failures = Vec::new();
    for array in [Array::Fluxgate, Array::Opm] {
        let mut t = Tally::default();
        for seed in 1..=6 {
            let case = Case {
                seed,
                array,
                placement: (0.3e-3, 0.3f64.to_radians()),
                noise: 3e-2,
            };
            t.merge(&lab::measure(&case, false)[1]);
        }
        let [pos, ang, _] = t.ratios();
        eprintln!("{array:?}, noise unknown: error/sd position {pos:.2}, angle {ang:.2}");
        for (what, r) in [("position", pos), ("angle", ang)] {
            if !(0.85..=1.2).contains(&r) || t.not_ok > 0 {
                failures.push(format!("{array:?}: {what} {r:.2}, {} not ok", t.not_ok));
            }
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

/// Self-calibration from the mapping model as information, on three easy OPM labs (0.3 mm / 0.3°
/// placement errors; single coils and the l = 1, 2 designs), 6 reference cells at their truth, at
/// the model's degree. With an lmax-6 mapping model: the reference check passes on every lab, every
/// free channel is `ok`, the free channels are nearer the truth than `calibrate` with the same
/// model in position, angle and gain (pooled RMS 0.20 mm / 0.17° / 0.20 % against 0.65 / 0.40 /
/// 0.40), and the RMS error / sd is 1.25 in position and 1.18 in angle (per lab 0.89–1.87 and
/// 0.98–1.39). (With an lmax-5 model the self-calibration loses to the mapping on these labs: its
/// coefficients alias the fields above degree 5 as the mapping's volume samples them, not as the
/// array does, and the prior's misfit is 6–13 times its sd; `examples/selfcal_independent`.)
#[test]
#[ignore = "acceptance run (a minute in a debug build): scripts/test-slow.sh, which CI runs"]
fn self_calibration_from_an_lmax_6_mapping_model_beats_the_mapping_with_honest_sd() {
    use coilcal::calibrate::Status;
    use coilcal::model::{self, FitParams};
    let (mut e2, mut e2_map, mut z2, mut n) = ([0.0; 3], [0.0; 3], [0.0; 2], 0usize);
    for seed in 1..=3 {
        let case = Case {
            seed,
            array: Array::Opm,
            placement: (0.3e-3, 0.3f64.to_radians()),
            noise: 1e-5,
        };
        let l = lab::lab(&case);
        let fit = FitParams {
            lmax: 6,
            origin: None,
        };
        let (m, _) = model::fit(&l.mapping, &fit).unwrap();
        let (mapped, out, free) = lab::self_calibration(&case, &l, &m, 6, false);
        let out = out.unwrap();
        assert_eq!(out.report.references_consistent, Some(true), "seed {seed}");
        for &i in &free {
            let (r, q, t) = (&out.results[i], &mapped[i], &l.truth[i]);
            assert_eq!(
                r.status,
                Status::Ok,
                "seed {seed}, {}: {:?}",
                r.channel,
                r.message
            );
            for (sums, c) in [(&mut e2, r), (&mut e2_map, q)] {
                sums[0] += (c.position - t.position).norm_squared();
                sums[1] += c.axis().angle(&t.axis).powi(2);
                sums[2] += (c.gain() / t.gain - 1.0).powi(2);
            }
            z2[0] += (r.position - t.position).norm_squared() / (3.0 * r.sd_pos * r.sd_pos);
            z2[1] += (r.axis().angle(&t.axis) / r.sd_angle).powi(2);
            n += 1;
        }
    }
    let rms = |x: f64| (x / n as f64).sqrt();
    let (e, em) = (e2.map(rms), e2_map.map(rms));
    let z = z2.map(rms);
    eprintln!(
        "self-calibration {:.3} mm / {:.3} deg / {:.3} %, z {z:.2?}; the mapping's {:.3} / {:.3} / {:.3}",
        e[0] * 1e3,
        e[1].to_degrees(),
        e[2] * 100.0,
        em[0] * 1e3,
        em[1].to_degrees(),
        em[2] * 100.0
    );
    for q in 0..3 {
        assert!(e[q] < em[q], "{q}: {e:?} against the mapping's {em:?}");
    }
    for (what, zq) in [("position", z[0]), ("angle", z[1])] {
        assert!((0.7..=1.4).contains(&zq), "{what}: error / sd {zq:.2}");
    }
}
