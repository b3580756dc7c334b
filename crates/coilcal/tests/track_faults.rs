//! Faults while tracking (`coilcal::track::Session` on `sim::recording`'s faulty moving-array
//! recordings, against the simulator's truth): a coil that dies or whose current halves, a sidecar
//! that states a wrong amplitude or frequency, a channel that saturates, whose gain collapses or
//! whose polarity flips. None may leave `ok` rows far from the truth.

use coilcal::calibrate::Status;
use coilcal::sim::recording::Fault;
use coilcal::sim::tracking::MovingLab;
use coilcal::track::{self, Session, Step, TrackParams, Update, Windowing};

/// Seconds of the recordings, and when their faults start.
const DURATION: f64 = 12.0;
const ONSET: f64 = 6.0;

fn run(m: &MovingLab, params: TrackParams, window: f64, step: f64) -> Vec<Step> {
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
    steps
}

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
            let steps = run(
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
