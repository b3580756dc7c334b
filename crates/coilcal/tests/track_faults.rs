//! Faults while tracking (`coilcal::track::Session` on `sim::recording`'s faulty moving-array
//! recordings, against the simulator's truth): a coil that dies or whose current halves, a sidecar
//! that states a wrong amplitude or frequency, a channel that saturates, whose gain collapses or
//! whose polarity flips. None may leave `ok` rows far from the truth.

use coilcal::calibrate::Status;
use coilcal::track::{self, Flag, Session, Step, TrackParams, Update, Windowing};
use coilcal_sim::recording::Fault;
use coilcal_sim::tracking::MovingLab;

/// Seconds of the recordings, and when their faults start.
const DURATION: f64 = 8.0;
const ONSET: f64 = 4.0;

/// Per channel-window after `from` s: (ok, error against the truth in m).
fn errors(m: &MovingLab, steps: &[Step], from: f64) -> Vec<(bool, f64)> {
    let traj = &m.recording.1;
    steps
        .iter()
        .filter(|s| s.time >= from)
        .flat_map(|s| {
            let pose = traj.pose(s.time);
            s.channels.iter().enumerate().map(move |(i, c)| {
                let truth = pose.apply(&m.lab.opm[i].position);
                (c.status == Status::Ok, (c.position - truth).norm())
            })
        })
        .collect()
}

/// The largest coil misfit (and its coil) before and after `from`, and the windows flagging a coil.
fn coil_summary(steps: &[Step], from: f64) -> String {
    let top = |after: bool| {
        steps
            .iter()
            .filter(|s| (s.time >= from) == after)
            .flat_map(|s| s.coil_faults.first().map(|f| (f.misfit, f.coil, f.scale)))
            .fold((0.0, 0, 0.0), |a, b| if b.0 > a.0 { b } else { a })
    };
    let flagged = |after: bool| {
        steps
            .iter()
            .filter(|s| (s.time >= from) == after && !s.coil_faults.is_empty())
            .count()
    };
    let mut reasons = std::collections::BTreeMap::new();
    for s in steps.iter().filter(|s| s.time >= from) {
        for c in &s.channels {
            *reasons.entry(format!("{:?}", c.flag)).or_insert(0) += 1;
        }
    }
    format!(
        "coil top before {:?} after {:?}; windows flagged before {} after {}; {reasons:?}",
        top(false),
        top(true),
        flagged(false),
        flagged(true)
    )
}

fn summary(m: &MovingLab, steps: &[Step], from: f64) -> String {
    let e = errors(m, steps, from);
    let mut ok: Vec<f64> = e.iter().filter(|x| x.0).map(|x| x.1).collect();
    ok.sort_by(f64::total_cmp);
    let far = ok.iter().filter(|&&x| x > 5e-3).count();
    format!(
        "rows {} ok {} far(>5mm) {far} median {:.2} mm max {:.2} mm",
        e.len(),
        ok.len(),
        ok.get(ok.len() / 2).copied().unwrap_or(f64::NAN) * 1e3,
        ok.last().copied().unwrap_or(f64::NAN) * 1e3
    )
}

/// The recording's drive and channel that the faults below hit.
const DRIVE: usize = 3;
const CHANNEL: usize = 4;

/// Tracks a short recording of lab 2022 with `faults` (LM, the default, and first-order), and
/// returns per update the steps and the session's warnings.
/// One tracking: its steps and the session's warnings.
type Run = (Vec<Step>, Vec<track::Warning>);

fn tracked(faults: &[Fault]) -> (MovingLab, Vec<Run>) {
    let m = MovingLab::with_faults(2022, 2.0, DURATION, faults).unwrap();
    let out = [Update::Lm, Update::FirstOrder]
        .into_iter()
        .map(|update| run_update(&m, update))
        .collect();
    (m, out)
}

/// The moving lab of `seed`, its drives ideal: no drift of the coil currents between
/// sessions or since the mapping (a current error is not the models', and the tracker, told the
/// models' error alone, rightly finds a sensor whose residual it dominates poor-fit now and then).
fn ideal_drives(seed: u64) -> MovingLab {
    let mut config = coilcal_sim::paper::PaperConfig {
        seed,
        ..Default::default()
    };
    config.recording.multiplex_spacing = 2.0;
    config.recording.motion_duration = DURATION;
    coilcal_sim::acceptance::without_drift(&mut config);
    coilcal_sim::acceptance::without_dac(&mut config);
    MovingLab::with_config(&config, &[]).unwrap()
}

/// [`run`] with `update` and the other defaults, 1 s windows every 0.25 s.
fn run_update(m: &MovingLab, update: Update) -> Run {
    run(
        m,
        TrackParams {
            update,
            ..Default::default()
        },
        1.0,
        0.25,
    )
}

/// Tracks `m`'s recording in windows of `window` s every `step` s.
fn run(m: &MovingLab, params: TrackParams, window: f64, step: f64) -> Run {
    let r = &m.recording.0.recording;
    let driven = track::driven_model(&m.model, &r.excitations).unwrap();
    let start = m.start();
    let mut session = Session::new(
        &driven,
        &start,
        &r.channels,
        &r.excitations,
        r.sampling_frequency,
        Windowing {
            window,
            step,
            lockin: Default::default(),
        },
        params,
    )
    .unwrap();
    let mut steps = Vec::new();
    session
        .advance(r.data.view(), 0, |s, _| steps.push(s.clone()))
        .unwrap();
    (steps, session.warnings().to_vec())
}

/// The worst error (m) of an `ok` row in windows wholly after `from` s, and their count.
fn worst_ok(m: &MovingLab, steps: &[Step], from: f64) -> (f64, usize) {
    let e = errors(m, steps, from + 0.5);
    let ok: Vec<f64> = e.iter().filter(|x| x.0).map(|x| x.1).collect();
    (ok.iter().cloned().fold(0.0, f64::max), ok.len())
}

/// A coil that dies, or whose current halves, mid-recording: named in a warning from the window
/// that holds the onset on (where a neighbour in frequency may be named too), and every sensor
/// poor-fit after it (the first-order update left them
/// `ok` 60-90 mm off, the allowance scaled by the array taking a fault common to all sensors for
/// the models' error).
#[test]
fn a_coil_that_dies_or_halves_is_named_and_no_sensor_is_ok_after_it() {
    for factor in [0.0, 0.5] {
        let (m, runs) = tracked(&[Fault::Current {
            drive: DRIVE,
            factor,
            from: ONSET,
        }]);
        let coil = &m.recording.0.recording.excitations[DRIVE].name;
        for (steps, warnings) in &runs {
            let (worst, ok) = worst_ok(&m, steps, ONSET);
            eprintln!("current x{factor}: {ok} ok rows after the onset (worst {worst:.4} m); {warnings:?}");
            assert_eq!(ok, 0, "current x{factor}: {ok} ok rows, worst {worst} m");
            let named = warnings.iter().find_map(|w| match w {
                track::Warning::Coil {
                    coil: c,
                    first,
                    scale,
                    ..
                } if c == coil => Some((*first, *scale)),
                _ => None,
            });
            let (first, scale) = named.unwrap_or_else(|| panic!("{coil} not named: {warnings:?}"));
            assert!(
                (ONSET - 0.5..=ONSET + 0.5).contains(&first),
                "found at {first} s"
            );
            assert!(scale.0 < factor + 0.05, "scale {scale:?}");
            // A window that holds the onset sees the step leak into the neighbouring drive
            // frequencies; a neighbour may be named there, never after.
            for w in warnings {
                if let track::Warning::Coil { coil: c, last, .. } = w {
                    assert!(c == coil || *last < ONSET + 0.5, "{w}");
                }
            }
        }
    }
}

/// A sidecar stating a drive's amplitude 2× what ran, or its frequency 0.3 Hz off: the coil is named
/// and no `ok` row is more than 2 mm off (the models' own error is below 1 mm here); they were `ok`
/// up to 100 mm off.
#[test]
fn a_wrong_amplitude_or_frequency_in_the_sidecar_names_the_coil() {
    for fault in [
        Fault::StatedAmplitude {
            drive: DRIVE,
            factor: 2.0,
        },
        Fault::StatedFrequency {
            drive: DRIVE,
            offset: 0.3,
        },
    ] {
        let (m, runs) = tracked(&[fault]);
        let coil = &m.recording.0.recording.excitations[DRIVE].name;
        for (steps, warnings) in &runs {
            let (worst, ok) = worst_ok(&m, steps, 0.0);
            eprintln!("{fault:?}: {ok} ok rows, worst {worst:.4} m; {warnings:?}");
            assert!(worst < 2e-3, "{fault:?}: an ok row {worst} m off");
            assert!(
                warnings
                    .iter()
                    .any(|w| matches!(w, track::Warning::Coil { coil: c, .. } if c == coil)),
                "{fault:?}: {warnings:?}"
            );
        }
    }
}

/// A drive whose realised amplitude is 2.5 % below what the sidecar states for the whole recording
/// (a DAC's quantization of a small current): the first window measures its scale and divides it
/// out, so every sensor stays `ok` and close to the truth, and a warning names the drive and its
/// scale. Without that estimate the coil is faulty in every window and nothing is `ok`.
#[test]
fn a_drive_a_few_per_cent_off_its_stated_amplitude_is_scaled_not_faulty() {
    let fault = Fault::StatedAmplitude {
        drive: DRIVE,
        factor: 1.025,
    };
    let (m, runs) = tracked(&[fault]);
    let coil = &m.recording.0.recording.excitations[DRIVE].name;
    for (steps, warnings) in &runs {
        let e = errors(&m, steps, 0.0);
        let ok = e.iter().filter(|x| x.0).count();
        let worst = e.iter().map(|x| x.1).fold(0.0, f64::max);
        eprintln!(
            "{fault:?}: ok {ok}/{}, worst {worst:.5} m; {warnings:?}",
            e.len()
        );
        assert_eq!(ok, e.len(), "{}", summary(&m, steps, 0.0));
        assert!(worst < 1e-3, "{worst} m");
        let [track::Warning::DriveScales { drives }] = warnings.as_slice() else {
            panic!("{warnings:?}");
        };
        assert_eq!(drives.len(), 1, "{drives:?}");
        let (name, _, scale) = &drives[0];
        assert_eq!(name, coil);
        // Within the leave-one-coil-out estimate's scatter in one window (a few 0.1 %).
        assert!((scale * 1.025 - 1.0).abs() < 3e-3, "scale {scale}");
    }
    let (steps, warnings) = run(
        &m,
        TrackParams {
            max_drive_scale: 0.0,
            ..Default::default()
        },
        1.0,
        0.25,
    );
    assert!(
        errors(&m, &steps, 0.0).iter().all(|x| !x.0),
        "{}",
        summary(&m, &steps, 0.0)
    );
    assert!(
        warnings
            .iter()
            .any(|w| matches!(w, track::Warning::Coil { coil: c, .. } if c == coil)),
        "{warnings:?}"
    );
}

/// A channel that saturates at 30 % of its peak, whose gain collapses 10⁹× or whose polarity flips:
/// that channel is not `ok` (with the reason) from the onset on, and named in a warning; the others
/// stay `ok`.
#[test]
fn a_saturating_collapsing_or_flipped_channel_is_flagged() {
    for (fault, flag, from) in [
        (
            Fault::Saturation {
                channel: CHANNEL,
                level: 0.3,
            },
            Flag::Saturated,
            0.0,
        ),
        (
            Fault::Gain {
                channel: CHANNEL,
                factor: 1e-9,
                from: ONSET,
            },
            Flag::Gain,
            ONSET,
        ),
        (
            Fault::Gain {
                channel: CHANNEL,
                factor: -1.0,
                from: ONSET,
            },
            Flag::Axis,
            ONSET,
        ),
    ] {
        let (m, runs) = tracked(&[fault]);
        let name = &m.lab.opm[CHANNEL].name;
        for (steps, warnings) in &runs {
            let after = steps.iter().filter(|s| s.time >= from + 0.5);
            let mut others_ok = (0, 0);
            for s in after {
                let c = &s.channels[CHANNEL];
                assert!(
                    c.status != Status::Ok && c.flag == Some(flag),
                    "{fault:?} at {}: {c:?}",
                    s.time
                );
                // The other sensors' channels (two per sensor).
                for (_, c) in s
                    .channels
                    .iter()
                    .enumerate()
                    .filter(|(i, _)| *i / 2 != CHANNEL / 2)
                {
                    others_ok.0 += usize::from(c.status == Status::Ok);
                    others_ok.1 += 1;
                }
            }
            assert!(
                others_ok.0 * 100 >= others_ok.1 * 99,
                "{fault:?}: others ok {others_ok:?}"
            );
            assert!(
                warnings.iter().any(|w| matches!(w, track::Warning::Channel { channel, flag: f, .. } if channel == name && *f == flag)),
                "{fault:?}: {warnings:?}"
            );
        }
    }
}

/// No crying wolf: a clean recording of three labs (ideal drives: [`ideal_drives`]) is `ok` in every
/// row with either update, with no warning, and within the models' error of the truth (below 1 mm;
/// the first-order update lost the central sensor on lab 2022 and left `ok` rows 3-20 mm off).
#[test]
fn a_clean_recording_stays_ok_and_close_to_the_truth() {
    for seed in [2022, 21, 5] {
        let m = ideal_drives(seed);
        for update in [Update::Lm, Update::FirstOrder] {
            let (steps, warnings) = run_update(&m, update);
            let e = errors(&m, &steps, 0.0);
            let ok = e.iter().filter(|x| x.0).count();
            let worst = e.iter().map(|x| x.1).fold(0.0, f64::max);
            eprintln!(
                "lab {seed} {update:?}: ok {ok}/{}, worst {worst:.5} m",
                e.len()
            );
            assert!(warnings.is_empty(), "lab {seed} {update:?}: {warnings:?}");
            assert_eq!(ok, e.len(), "lab {seed} {update:?}");
            assert!(worst < 1e-3, "lab {seed} {update:?}: {worst} m");
        }
    }
}

/// A recording that drives one coil cannot determine any sensor: an error, not a file of
/// `unidentifiable` rows; a drive that stops early is a warning of the session (the track would end
/// there).
#[test]
fn one_drive_is_refused_and_an_early_stop_is_reported() {
    let m = MovingLab::with_faults(
        2022,
        2.0,
        4.0,
        &[Fault::Stops {
            drive: DRIVE,
            at: 2.5,
        }],
    )
    .unwrap();
    let r = &m.recording.0.recording;
    let windowing = || Windowing {
        window: 1.0,
        step: 0.25,
        lockin: Default::default(),
    };
    let one = &r.excitations[..1];
    let driven = track::driven_model(&m.model, one).unwrap();
    let start = m.start();
    let refused = Session::new(
        &driven,
        &start,
        &r.channels,
        one,
        r.sampling_frequency,
        windowing(),
        TrackParams::default(),
    );
    assert!(
        matches!(&refused, Err(coilcal::Error::Unidentifiable(msg)) if msg.contains("cannot determine")),
        "{:?}",
        refused.err()
    );
    let driven = track::driven_model(&m.model, &r.excitations).unwrap();
    let session = Session::new(
        &driven,
        &start,
        &r.channels,
        &r.excitations,
        r.sampling_frequency,
        windowing(),
        TrackParams::default(),
    )
    .unwrap();
    let coil = &r.excitations[DRIVE].name;
    assert!(
        matches!(session.warnings(), [track::Warning::Shortened { drive, to, .. }] if drive == coil && *to == 2.5),
        "{:?}",
        session.warnings()
    );
}

fn env(name: &str, default: f64) -> f64 {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// The cases of the issue, printed (`--ignored --nocapture`; SEED, DUR, ONSET, STEP, DRIVES, CH in
/// the environment).
#[test]
#[ignore]
fn measure_faults() {
    let (seed, dur, onset, step) = (
        env("SEED", 21.0) as u64,
        env("DUR", DURATION),
        env("ONSET", ONSET),
        env("STEP", 0.25),
    );
    let drives: Vec<usize> = std::env::var("DRIVES")
        .unwrap_or("3".into())
        .split(',')
        .map(|d| d.parse().unwrap())
        .collect();
    let ch = env("CH", 4.0) as usize;
    let only = std::env::var("CASES").unwrap_or_default();
    let mut cases: Vec<(String, Vec<Fault>)> = vec![("clean".into(), vec![])];
    for &drive in &drives {
        cases.extend([
            (
                format!("dead coil {drive}"),
                vec![Fault::Current {
                    drive,
                    factor: 0.0,
                    from: onset,
                }],
            ),
            (
                format!("halved coil {drive}"),
                vec![Fault::Current {
                    drive,
                    factor: 0.5,
                    from: onset,
                }],
            ),
            (
                format!("scaled coil {drive}"),
                vec![Fault::Current {
                    drive,
                    factor: env("FACTOR", 0.95),
                    from: onset,
                }],
            ),
            (
                format!("amplitude 2x {drive}"),
                vec![Fault::StatedAmplitude { drive, factor: 2.0 }],
            ),
            (
                format!("frequency +0.3 {drive}"),
                vec![Fault::StatedFrequency { drive, offset: 0.3 }],
            ),
        ]);
    }
    cases.extend([
        (
            format!("saturation {ch}"),
            vec![Fault::Saturation {
                channel: ch,
                level: 0.3,
            }],
        ),
        (
            format!("gain 1e-9 {ch}"),
            vec![Fault::Gain {
                channel: ch,
                factor: 1e-9,
                from: onset,
            }],
        ),
        (
            format!("polarity {ch}"),
            vec![Fault::Gain {
                channel: ch,
                factor: -1.0,
                from: onset,
            }],
        ),
    ]);
    for (name, faults) in cases {
        if !only.is_empty() && !only.split(',').any(|c| name.starts_with(c)) {
            continue;
        }
        let m = MovingLab::with_faults(seed, 2.0, dur, &faults).unwrap();
        for update in [Update::FirstOrder, Update::Lm] {
            let (steps, _) = run(
                &m,
                TrackParams {
                    update,
                    max_coil_misfit: env("COILT", 10.0),
                    coil_scale_tolerance: env("TOL", 0.01),
                    ..Default::default()
                },
                env("WINDOW", 1.0),
                step,
            );
            eprintln!(
                "{name} {update:?}: after onset {}\n    {}",
                summary(&m, &steps, onset),
                coil_summary(&steps, onset)
            );
        }
    }
}
