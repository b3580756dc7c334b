//! The jobs localize, compare, currents and lock-in against the truth of simulated data: the
//! simulated lab's phantom dipoles found where they are, known errors measured, designed fields
//! made, known responses detected; and each refusal and warning as its typed variant.

use std::f64::consts::TAU;

use coilcal::compare::{Alignment, Record};
use coilcal::dipole::{SensorChannel, Side};
use coilcal::jobs::localize::{self, Sensor, Status};
use coilcal::jobs::{compare, currents, lockin};
use coilcal::types::{Drive, Recording, Responses};
use coilcal::{Error, Refused, Vec3};
use coilcal_sim::paper::{PaperConfig, PaperLab};
use ndarray::Array2;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

/// The paper's lab: its OPM channels with their true geometry, and its phantom data.
fn phantom_lab() -> (PaperLab, Vec<Sensor>, Responses) {
    let lab = PaperLab::new(&PaperConfig::default()).unwrap();
    let sensors = lab
        .opm
        .iter()
        .map(|c| Sensor {
            name: c.name.clone(),
            channel: SensorChannel::new(c.position, c.axis, c.gain),
        })
        .collect();
    let (channels, sources, values) = lab.phantom();
    let phantom = Responses::complete(channels, sources, values);
    (lab, sensors, phantom)
}

fn refused(e: Error) -> Refused {
    match e {
        Error::Refused(r) => r,
        other => panic!("not a refusal: {other:?}"),
    }
}

#[test]
fn localize_finds_the_simulated_phantom_dipoles() {
    let (lab, sensors, phantom) = phantom_lab();
    let input = localize::Input {
        sensors: &sensors,
        phantom: &phantom,
    };
    let out = localize::run(&input, &localize::Options::default()).unwrap();
    assert_eq!(out.sources.len(), lab.phantom.len());
    assert_eq!((out.sensors, out.usable), (sensors.len(), sensors.len()));
    assert!(out.warnings.is_empty(), "{:?}", out.warnings);
    for (s, truth) in out.sources.iter().zip(&lab.phantom) {
        assert_eq!(s.name, truth.name);
        let l = s.result.as_ref().unwrap();
        assert_eq!(l.status, Status::Ok);
        let err = (l.fit.position - truth.position).norm();
        assert!(err < 1e-4, "{}: {err} m", s.name);
        let moment = (l.fit.moment - truth.moment).norm() / truth.moment.norm();
        assert!(moment < 0.01, "{}: moment off by {moment}", s.name);
    }
    let rows = out.rows();
    assert!(rows.iter().all(|r| r.status == "ok"));
    assert_eq!(out.localized(), lab.phantom.len());
}

#[test]
fn localize_warns_of_a_phantom_channel_without_a_sensor_and_of_an_unknown_exclusion() {
    let (lab, mut sensors, phantom) = phantom_lab();
    let gone = sensors.remove(7).name;
    let options = localize::Options {
        exclude: vec!["no-such-channel".into(), sensors[0].name.clone()],
        ..Default::default()
    };
    let input = localize::Input {
        sensors: &sensors,
        phantom: &phantom,
    };
    let out = localize::run(&input, &options).unwrap();
    assert_eq!(
        out.warnings,
        vec![
            localize::Warning::ExcludedUnknown("no-such-channel".into()),
            localize::Warning::NoSensor(vec![gone]),
        ]
    );
    assert_eq!(out.usable, sensors.len() - 1);
    for (s, truth) in out.sources.iter().zip(&lab.phantom) {
        let l = s.result.as_ref().unwrap();
        // The excluded and the missing channel are not used; the rest find the source.
        assert!(!l.fit.used[0]);
        assert_eq!(l.fit.used.iter().filter(|u| **u).count(), sensors.len() - 1);
        assert!((l.fit.position - truth.position).norm() < 2e-4);
    }
}

#[test]
fn localize_refuses_each_bad_option_with_its_variant() {
    let (_, sensors, phantom) = phantom_lab();
    let input = localize::Input {
        sensors: &sensors,
        phantom: &phantom,
    };
    let run = |options: localize::Options| refused(localize::run(&input, &options).unwrap_err());
    let base = localize::Options::default;
    assert_eq!(
        run(localize::Options {
            min_gof: 1.5,
            ..base()
        }),
        Refused::MinGofRange { given: 1.5 }
    );
    assert_eq!(
        run(localize::Options {
            gain: Some(-1.0),
            ..base()
        }),
        Refused::GainNotPositive { given: -1.0 }
    );
    assert_eq!(
        run(localize::Options {
            reject_outliers: Some(1.0),
            ..base()
        }),
        Refused::RejectionFactor { given: 1.0 }
    );
    assert_eq!(
        run(localize::Options {
            side: Side::Toward(Vec3::zeros()),
            ..base()
        }),
        Refused::SideDirection {
            direction: Vec3::zeros()
        }
    );
    assert_eq!(
        run(localize::Options {
            region: Some(vec![0.0; 5]),
            ..base()
        }),
        Refused::RegionBounds { count: 5 }
    );
    assert!(matches!(
        run(localize::Options {
            region: Some(vec![0.0, 0.0, f64::NAN, 1.0, 1.0, 1.0]),
            ..base()
        }),
        Refused::RegionNotFinite { .. }
    ));
    assert_eq!(
        run(localize::Options {
            region: Some(vec![-0.1, 0.2, -0.1, 0.1, 0.1, 0.1]),
            ..base()
        }),
        Refused::RegionOrder {
            axis: 1,
            min: 0.2,
            max: 0.1
        }
    );
    // Five channels left: a dipole's 6 parameters cannot be fitted, whatever the data.
    let keep = 5;
    assert_eq!(
        run(localize::Options {
            exclude: sensors[keep..].iter().map(|s| s.name.clone()).collect(),
            ..base()
        }),
        Refused::TooFewChannels { usable: keep }
    );
    // No refusal text names a front-end's spelling of an option.
    for r in [
        Refused::MinGofRange { given: 2.0 },
        Refused::RejectionFactor { given: 1.0 },
        Refused::TooFewChannels { usable: 3 },
        Refused::RegionBounds { count: 2 },
    ] {
        let text = r.to_string();
        assert!(!text.contains("--") && !text.contains('_'), "{text}");
    }
}

#[test]
fn localize_status_rule_no_dof_and_region_boundary() {
    let (lab, sensors, phantom) = phantom_lab();
    let input = localize::Input {
        sensors: &sensors,
        phantom: &phantom,
    };
    // Exactly six channels: every source fitted with no degree of freedom.
    let six = localize::Options {
        exclude: sensors[6..].iter().map(|s| s.name.clone()).collect(),
        ..Default::default()
    };
    let out = localize::run(&input, &six).unwrap();
    for s in &out.sources {
        if let Ok(l) = &s.result {
            assert_eq!((l.status, l.fit.dof), (Status::NoDof, 0));
        }
    }
    assert!(out
        .warnings
        .iter()
        .any(|w| matches!(w, localize::Warning::NoDof { .. })));
    // A search box 2 cm beside the first source: its fit ends on the box's boundary.
    let p = lab.phantom[0].position;
    let off = Vec3::new(0.02, 0.0, 0.0);
    let (min, max) = (p + off - Vec3::repeat(0.005), p + off + Vec3::repeat(0.005));
    let boxed = localize::Options {
        region: Some(vec![min.x, min.y, min.z, max.x, max.y, max.z]),
        ..Default::default()
    };
    let out = localize::run(&input, &boxed).unwrap();
    let first = &out.sources[0];
    assert_eq!(first.status(), Status::RegionBoundary);
    assert_eq!(first.row().status, "region-boundary");
    assert!(out.warnings.iter().any(|w| matches!(
        w,
        localize::Warning::RegionBoundary { source, .. } if *source == first.name
    )));
}

#[test]
fn localize_marks_a_source_it_cannot_fit_not_localized_and_fits_the_others() {
    let (lab, sensors, mut phantom) = phantom_lab();
    // The first source's data gone: nothing to fit; the others are untouched.
    for row in &mut phantom.values {
        row[0] = None;
    }
    let input = localize::Input {
        sensors: &sensors,
        phantom: &phantom,
    };
    let out = localize::run(&input, &localize::Options::default()).unwrap();
    assert_eq!(out.sources[0].status(), Status::NotLocalized);
    assert!(out.sources[0].row().position.x.is_nan());
    assert_eq!(out.localized(), lab.phantom.len() - 1);
}

#[test]
fn side_rule_words_round_trip_and_bad_ones_say_why() {
    for text in ["head", "away", "best-fit", "0,0,1", "-1,0.5,2"] {
        let side = localize::parse_side(text).unwrap();
        assert_eq!(localize::parse_side(&side.to_string()).unwrap(), side);
    }
    assert_eq!(
        localize::parse_side(" 1, 2 ,3").unwrap(),
        Side::Toward(Vec3::new(1.0, 2.0, 3.0))
    );
    use localize::SideText;
    assert!(matches!(
        localize::parse_side("up"),
        Err(SideText::NotUnderstood(_))
    ));
    assert!(matches!(
        localize::parse_side("1,2"),
        Err(SideText::NotThree(_))
    ));
    assert!(matches!(
        localize::parse_side("0,0,0"),
        Err(SideText::NoDirection(_))
    ));
}

#[test]
fn read_sensors_leaves_out_failed_rows_and_needs_a_gain_for_nominal_geometry() {
    let lab = PaperLab::new(&PaperConfig::default()).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let mut rows = coilcal_sim::paper::truth_rows(&lab.opm);
    rows[3].status = "poor-fit".into();
    let cal = dir.path().join("calibration.tsv");
    coilcal::io::write_calibration(&cal, &rows).unwrap();
    let (sensors, warnings) = localize::read_sensors(&cal, None).unwrap();
    assert_eq!(sensors.len(), rows.len() - 1);
    assert_eq!(
        warnings,
        vec![localize::Warning::NotOk(vec![rows[3].channel.clone()])]
    );
    assert_eq!(sensors[0].channel.gain, rows[0].gain);
    let (with_gain, _) = localize::read_sensors(&cal, Some(2.0e9)).unwrap();
    assert!(with_gain.iter().all(|s| s.channel.gain == 2.0e9));
    let channels = dir.path().join("channels.tsv");
    coilcal::io::write_channels(&channels, &lab.opm_cad).unwrap();
    let e = localize::read_sensors(&channels, None).unwrap_err();
    assert!(matches!(
        refused(e),
        Refused::NominalWithoutGain { table } if table.ends_with("channels.tsv")
    ));
    let (nominal, _) = localize::read_sensors(&channels, Some(2.0e9)).unwrap();
    assert_eq!(nominal.len(), lab.opm_cad.iter().filter(|c| !c.bad).count());
}

/// The truth of the lab's OPM channels as records, and an estimate moved by a known rigid motion.
fn moved_records() -> (Vec<Record>, Vec<Record>, Vec3) {
    let lab = PaperLab::new(&PaperConfig::default()).unwrap();
    let truth: Vec<Record> = lab.opm.iter().map(Record::from).collect();
    let shift = Vec3::new(1e-3, -2e-3, 0.5e-3);
    let estimate = truth
        .iter()
        .map(|r| Record {
            position: r.position + shift,
            status: Some("ok".into()),
            ..r.clone()
        })
        .collect();
    (estimate, truth, shift)
}

#[test]
fn compare_measures_a_known_shift_and_alignment_takes_it_out() {
    let (estimate, truth, shift) = moved_records();
    let input = compare::Input {
        estimated: &estimate,
        reference: &truth,
    };
    let plain = compare::run(&input, &compare::Options::default()).unwrap();
    assert!(plain.warnings.is_empty());
    for e in &plain.comparison.errors {
        assert!((e.position - shift.norm()).abs() < 1e-15);
        assert!(e.angle.unwrap() < 1e-7);
        assert!(e.gain.unwrap() < 1e-15);
    }
    let summary = plain.summary();
    assert_eq!(summary.position.count, truth.len());
    assert!((summary.position.rms - shift.norm()).abs() < 1e-15);
    let rigid = compare::run(
        &input,
        &compare::Options {
            alignment: Alignment::Rigid,
        },
    )
    .unwrap();
    assert!(rigid.summary().position.max < 1e-12);
    assert!((rigid.comparison.transform.translation + shift).norm() < 1e-12);
}

#[test]
fn compare_warns_of_unmatched_unpositioned_and_failed_rows() {
    let (mut estimate, mut truth, _) = moved_records();
    let extra = Record {
        name: "extra".into(),
        ..estimate[0].clone()
    };
    let dropped = truth.remove(1).name;
    estimate.push(extra);
    estimate[2].status = Some("poor-fit".into());
    estimate[3].position = Vec3::repeat(f64::NAN);
    truth[4].position = Vec3::repeat(f64::NAN);
    let input = compare::Input {
        estimated: &estimate,
        reference: &truth,
    };
    let out = compare::run(&input, &compare::Options::default()).unwrap();
    use compare::{Side, Warning};
    assert_eq!(
        out.warnings,
        vec![
            Warning::Unmatched {
                missing_from: Side::Reference,
                names: vec![dropped, "extra".into()]
            },
            Warning::NoPosition {
                side: Side::Estimate,
                names: vec![estimate[3].name.clone()]
            },
            Warning::NoPosition {
                side: Side::Reference,
                names: vec![truth[4].name.clone()]
            },
            Warning::NotOk(vec![(estimate[2].name.clone(), "poor-fit".into())]),
        ]
    );
    assert_eq!(out.without_position(), 2);
    assert_eq!(out.ok(), out.comparison.errors.len() - 1);
    assert_eq!(out.summary().position.count, out.ok());
}

#[test]
fn currents_make_each_field_at_the_peak_and_refuse_what_the_limit_forbids() {
    let model = coilcal_sim::lab::synthetic_model(12, 2, 5).unwrap();
    let input = currents::Input {
        model: &model,
        points: currents::PeakPoints::Sphere,
    };
    let peak = 1e-9;
    let options = currents::Options {
        peak,
        ..Default::default()
    };
    let out = currents::run(&input, &options).unwrap();
    assert_eq!(out.report.designs.len(), 8);
    assert_eq!(out.excitations.names[0], "vsh_l1_m-1");
    let sphere = coilcal::currents::sphere_points(&model.origin, model.reference_radius, 2000);
    for (d, currents) in out.report.designs.iter().zip(&out.excitations.currents) {
        // The field of the currents is the wanted component, its peak over the sphere `peak`.
        let beta = model.coefficients_for(currents);
        let largest = sphere
            .iter()
            .map(|p| model.field(beta.as_slice(), p).norm())
            .fold(0.0, f64::max);
        assert!(
            (largest - peak).abs() < 1e-9 * peak,
            "{}: {largest}",
            d.name
        );
        assert!(d.purity > 0.999, "{}: purity {}", d.name, d.purity);
    }
    // A limit below the largest design current: refused, with the peak that keeps within it.
    let largest = out
        .report
        .designs
        .iter()
        .map(|d| d.max_current)
        .fold(0.0, f64::max);
    let limit = 0.5 * largest;
    let over = currents::run(
        &input,
        &currents::Options {
            max_current: Some(limit),
            ..options.clone()
        },
    )
    .unwrap_err();
    let within = match refused(over) {
        Refused::OverCurrent {
            over,
            of,
            limit: l,
            peak_within_limit,
        } => {
            assert_eq!((of, l), (8, limit));
            assert!(!over.is_empty() && over.iter().all(|(_, i)| *i > limit));
            peak_within_limit
        }
        other => panic!("{other:?}"),
    };
    assert!((within - 0.5 * peak).abs() < 1e-12 * peak);
    let fits = currents::Options {
        peak: within * (1.0 - 1e-9),
        max_current: Some(limit),
        ..options.clone()
    };
    assert!(currents::run(&input, &fits).is_ok());
    for (bad, want) in [
        (
            currents::Options {
                peak: -1.0,
                ..Default::default()
            },
            Refused::PeakNotPositive { given: -1.0 },
        ),
        (
            currents::Options {
                max_current: Some(0.0),
                ..Default::default()
            },
            Refused::MaxCurrentNotPositive { given: 0.0 },
        ),
    ] {
        assert_eq!(refused(currents::run(&input, &bad).unwrap_err()), want);
    }
}

/// Two channels, three drives (two at once), mains pickup, drift and noise of sd `noise` (V);
/// the known responses (V/A).
fn recording(frequency: f64, noise: f64) -> (Recording, [[f64; 3]; 2]) {
    let fs = 1000.0;
    let n = 4000;
    let drives = vec![
        Drive {
            name: "coil01".into(),
            start: 0.0,
            stop: 2.0,
            frequency,
            amplitude: 0.012,
            phase: 0.0,
        },
        Drive {
            name: "coil02".into(),
            start: 2.0,
            stop: 4.0,
            frequency: 20.0,
            amplitude: 0.010,
            phase: 0.3,
        },
        Drive {
            name: "coil03".into(),
            start: 2.0,
            stop: 4.0,
            frequency: 33.0,
            amplitude: 0.008,
            phase: 0.0,
        },
    ];
    let truth = [[150.0, -80.0, 40.0], [-30.0, 60.0, 210.0]];
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let normal = Normal::new(0.0, noise).unwrap();
    let data = Array2::from_shape_fn((2, n), |(c, i)| {
        let t = i as f64 / fs;
        let mut y = 1e-3 * (TAU * 50.0 * t).sin() + 2e-4 * t + normal.sample(&mut rng);
        for (e, d) in drives.iter().enumerate() {
            if t >= d.start && t < d.stop {
                y += truth[c][e] * d.amplitude * (TAU * d.frequency * t + d.phase).sin();
            }
        }
        y
    });
    let rec = Recording {
        sampling_frequency: fs,
        channels: vec!["A-bx".into(), "A-by".into()],
        excitations: drives,
        data,
    };
    (rec, truth)
}

#[test]
fn lockin_detects_the_known_responses() {
    let (rec, truth) = recording(20.0, 2e-4);
    let out = lockin::run(
        &lockin::Input { recording: &rec },
        &lockin::Options::default(),
    )
    .unwrap();
    assert!(out.warnings.is_empty(), "{:?}", out.warnings);
    let r = &out.result.responses;
    let sd = r.sd.as_ref().unwrap();
    for c in 0..2 {
        for e in 0..3 {
            let (v, s) = (r.values[c][e].unwrap(), sd[c][e].unwrap());
            assert!((v - truth[c][e]).abs() < 5.0 * s, "{c} {e}: {v} ± {s}");
        }
    }
}

#[test]
fn lockin_refuses_a_drive_at_the_mains_unless_accepted_then_says_so() {
    let (rec, _) = recording(50.0, 2e-4);
    let input = lockin::Input { recording: &rec };
    match refused(lockin::run(&input, &lockin::Options::default()).unwrap_err()) {
        Refused::LineCollision {
            excitation,
            harmonic,
            mains,
            ..
        } => assert_eq!((excitation.as_str(), harmonic, mains), ("coil01", 1, 50.0)),
        other => panic!("{other:?}"),
    }
    let accepted = lockin::Options {
        allow_line_collision: true,
        ..Default::default()
    };
    let out = lockin::run(&input, &accepted).unwrap();
    assert_eq!(
        out.warnings,
        vec![lockin::Warning::LineCollision {
            excitation: "coil01".into(),
            at: vec![50.0]
        }]
    );
}

#[test]
fn lockin_sets_low_correlations_to_na_and_refuses_a_limit_outside_minus_one_to_one() {
    let (rec, _) = recording(20.0, 2e-4);
    let input = lockin::Input { recording: &rec };
    let bad = lockin::Options {
        min_correlation: Some(1.5),
        ..Default::default()
    };
    assert_eq!(
        refused(lockin::run(&input, &bad).unwrap_err()),
        Refused::MinCorrelationRange { given: 1.5 }
    );
    // Noise far above the responses of one channel's window: its correlation is low.
    let (noisy, _) = recording(20.0, 2.0);
    let input = lockin::Input { recording: &noisy };
    let strict = lockin::Options {
        min_correlation: Some(0.9),
        ..Default::default()
    };
    let out = lockin::run(&input, &strict).unwrap();
    assert!(!out.low_correlation.is_empty());
    for &(c, e) in &out.low_correlation {
        assert_eq!(out.result.responses.values[c][e], None);
        assert_eq!(out.result.quadrature.values[c][e], None);
    }
    let warned = out
        .warnings
        .iter()
        .filter(|w| matches!(w, lockin::Warning::LowCorrelation { .. }))
        .count();
    assert_eq!(warned, out.low_correlation.len());
}

#[test]
fn lockin_says_when_a_window_runs_past_the_end() {
    let (mut rec, _) = recording(20.0, 2e-4);
    rec.excitations[2].stop = 4.5;
    let out = lockin::run(
        &lockin::Input { recording: &rec },
        &lockin::Options::default(),
    )
    .unwrap();
    assert_eq!(
        out.warnings,
        vec![lockin::Warning::PastEnd {
            excitation: "coil03".into(),
            stop: 4.5,
            duration: 4.0
        }]
    );
}
