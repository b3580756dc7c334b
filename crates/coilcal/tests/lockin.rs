//! Lock-in detection (`coilcal::lockin`) and raw recordings (`coilcal::io::raw`): recovered amplitudes
//! against synthetic truth, standard errors against the scatter over noise draws, and every malformed
//! input giving an error that names the file and the problem.

use std::f64::consts::{FRAC_PI_2, PI, TAU};
use std::path::{Path, PathBuf};

use coilcal::io::raw::{
    parse_recording, read_recording, write_recording, write_recording_as, NpyDtype, NpyOrder,
};
use coilcal::lockin::{lockin, AmplitudeSlope, LockinOptions};
use coilcal::types::{Drive, Recording};
use coilcal::{Error, Refused};
use ndarray::Array2;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

const FS: f64 = 1000.0;

fn drive(name: &str, start: f64, stop: f64, frequency: f64, amplitude: f64, phase: f64) -> Drive {
    Drive {
        name: name.into(),
        start,
        stop,
        frequency,
        amplitude,
        phase,
    }
}

/// Four sequential 2 s drives at 20 Hz, then two overlapping ones (23 Hz for 8–10 s, 27 Hz for 8.5–10 s).
fn drives() -> Vec<Drive> {
    vec![
        drive("coil01", 0.0, 2.0, 20.0, 0.012, 0.0),
        drive("coil02", 2.0, 4.0, 20.0, 0.010, PI),
        drive("coil03", 4.0, 6.0, 20.0, -0.008, 0.3),
        drive("coil04", 6.0, 8.0, 20.0, 0.015, -1.2),
        drive("mux23", 8.0, 10.0, 23.0, 0.011, 0.7),
        drive("mux27", 8.5, 10.0, 27.0, 0.009, 2.0),
    ]
}

struct Truth {
    /// gains[channel][excitation] (V/A)
    gains: Vec<Vec<f64>>,
    /// output lag behind the drive (rad), per channel
    lag: Vec<f64>,
}

/// Simulates a recording: each channel reads Σ_e g·A_e sin(θ_e − lag) over e's window, plus offset,
/// drift, 50/100/150 Hz mains and white noise of standard deviation `noise`.
fn simulate(drives: &[Drive], truth: &Truth, duration: f64, noise: f64, seed: u64) -> Recording {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let nch = truth.gains.len();
    let n = (duration * FS).round() as usize;
    let mut data = Array2::<f64>::zeros((nch, n));
    for c in 0..nch {
        // Fixed per channel (seeded by channel), so repeated noise draws share the deterministic part.
        let mut prng = ChaCha8Rng::seed_from_u64(1000 + c as u64);
        let dc: f64 = prng.random_range(-0.5..0.5);
        let drift: f64 = prng.random_range(-0.05..0.05);
        let mains: Vec<(f64, f64)> = (1..=3)
            .map(|h| (0.2 / h as f64, prng.random_range(0.0..TAU)))
            .collect();
        for i in 0..n {
            let t = i as f64 / FS;
            let mut y = dc + drift * t;
            for (h, (a, ph)) in mains.iter().enumerate() {
                y += a * (TAU * 50.0 * (h + 1) as f64 * t + ph).sin();
            }
            for (e, d) in drives.iter().enumerate() {
                if t >= d.start - 1e-9 && t < d.stop - 1e-9 {
                    let th = TAU * d.frequency * t + d.phase;
                    y += truth.gains[c][e] * d.amplitude * (th - truth.lag[c]).sin();
                }
            }
            let w: f64 = rng.sample(StandardNormal);
            data[(c, i)] = y + noise * w;
        }
    }
    Recording {
        sampling_frequency: FS,
        channels: (0..nch).map(|c| format!("S{c}-bx")).collect(),
        excitations: drives.to_vec(),
        data,
    }
}

fn truth3() -> Truth {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let gains = (0..3)
        .map(|_| {
            (0..6)
                .map(|_| {
                    let g: f64 = rng.random_range(20.0..100.0);
                    if rng.random_bool(0.5) {
                        g
                    } else {
                        -g
                    }
                })
                .collect()
        })
        .collect();
    Truth {
        gains,
        lag: vec![0.0; 3],
    }
}

fn value(r: &coilcal::types::Responses, c: usize, e: usize) -> f64 {
    r.values[c][e].unwrap()
}

fn sd(r: &coilcal::types::Responses, c: usize, e: usize) -> f64 {
    r.sd.as_ref().unwrap()[c][e].unwrap()
}

#[test]
fn recovers_amplitudes_to_noise_level() {
    let noise = 0.01;
    let truth = truth3();
    let rec = simulate(&drives(), &truth, 10.0, noise, 1);
    let out = lockin(&rec, &LockinOptions::default()).unwrap();
    assert_eq!(out.responses.excitations.len(), 6);
    let (mut worst_z, mut worst_rel) = (0.0f64, 0.0f64);
    for (e, d) in rec.excitations.iter().enumerate() {
        let n = rec.window(d).len() as f64;
        // White noise σ over N samples: σ_a ≈ σ·√(2/N), and the response is a / A.
        let expected_sd = noise * (2.0 / n).sqrt() / d.amplitude.abs();
        for c in 0..3 {
            let (g, est, s) = (
                truth.gains[c][e],
                value(&out.responses, c, e),
                sd(&out.responses, c, e),
            );
            assert!(
                (est - g).abs() < 4.0 * s,
                "{} {c}: {est} vs {g} (sd {s})",
                d.name
            );
            worst_z = worst_z.max((est - g).abs() / s);
            worst_rel = worst_rel.max((est / g - 1.0).abs());
            assert!(
                (s / expected_sd - 1.0).abs() < 0.15,
                "{} {c}: sd {s}, expected {expected_sd}",
                d.name
            );
            assert!(value(&out.quadrature, c, e).abs() < 4.0 * s);
            let diag = out.diagnostics[c][e];
            assert!(diag.correlation > 0.99, "{diag:?}");
            assert!(diag.reference_correlation.abs() > 0.99, "{diag:?}");
            assert_eq!(diag.reference_correlation.signum(), g.signum());
            assert!((diag.residual_rms / noise - 1.0).abs() < 0.1, "{diag:?}");
        }
    }
    eprintln!("worst error: {worst_z:.2} sd, {worst_rel:.2e} relative");
    // Multiplexed windows fit the other drive; the sequential ones do not.
    assert_eq!(out.windows[4].concurrent, vec!["mux27".to_string()]);
    assert_eq!(out.windows[5].concurrent, vec!["mux23".to_string()]);
    assert!(out.windows[0].concurrent.is_empty());
    assert_eq!(out.windows[0].line_harmonics, vec![50.0, 100.0, 150.0]);
    assert_eq!(out.windows[0].samples, 0..2000);
    assert!(out.low_correlation(0.9).is_empty());
}

#[test]
fn nuisance_terms_matter() {
    // Without the mains, drift and the concurrent drive the estimates are biased far beyond the noise:
    // the model terms are doing work, so this test (and the one above) can fail.
    let truth = truth3();
    let mut ds = drives();
    // 20.5 Hz drive: 50 Hz mains leaks a little; the drift term matters most.
    ds[0].frequency = 20.5;
    let rec = simulate(&ds, &truth, 10.0, 0.001, 2);
    let full = lockin(&rec, &LockinOptions::default()).unwrap();
    let bare = lockin(
        &rec,
        &LockinOptions {
            line_frequency: None,
            harmonics: 0,
            slope: false,
            allow_line_collision: false,
            amplitude_slope: AmplitudeSlope::Off,
        },
    )
    .unwrap();
    let worst = |r: &coilcal::types::Responses| {
        (0..3)
            .flat_map(|c| (0..6).map(move |e| (c, e)))
            .map(|(c, e)| ((value(r, c, e) - truth.gains[c][e]) / sd(&full.responses, c, e)).abs())
            .fold(0.0, f64::max)
    };
    assert!(worst(&full.responses) < 5.0, "{}", worst(&full.responses));
    assert!(worst(&bare.responses) > 20.0, "{}", worst(&bare.responses));
}

#[test]
fn sd_matches_scatter_over_noise_draws() {
    let truth = truth3();
    let draws = 150;
    let mut est = vec![vec![Vec::new(); 6]; 3];
    let mut sds = vec![vec![Vec::new(); 6]; 3];
    for k in 0..draws {
        let rec = simulate(&drives(), &truth, 10.0, 0.02, 100 + k);
        let out = lockin(&rec, &LockinOptions::default()).unwrap();
        for c in 0..3 {
            for e in 0..6 {
                est[c][e].push(value(&out.responses, c, e));
                sds[c][e].push(sd(&out.responses, c, e));
            }
        }
    }
    let mut ratios = Vec::new();
    for c in 0..3 {
        for e in 0..6 {
            let x = &est[c][e];
            let m = x.iter().sum::<f64>() / draws as f64;
            let scatter =
                (x.iter().map(|v| (v - m).powi(2)).sum::<f64>() / (draws - 1) as f64).sqrt();
            let mean_sd = sds[c][e].iter().sum::<f64>() / draws as f64;
            let ratio = scatter / mean_sd;
            ratios.push(ratio);
            assert!(
                (0.7..1.3).contains(&ratio),
                "channel {c}, excitation {e}: scatter/sd = {ratio}"
            );
            // And unbiased: the mean over draws within 4 standard errors of the mean.
            let bias = (m - truth.gains[c][e]) / (mean_sd / (draws as f64).sqrt());
            assert!(
                bias.abs() < 4.0,
                "channel {c}, excitation {e}: bias {bias} standard errors"
            );
        }
    }
    let lo = ratios.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = ratios.iter().copied().fold(0.0, f64::max);
    eprintln!("scatter/sd over {draws} draws: {lo:.3}..{hi:.3}");
}

#[test]
fn sign_follows_drive_phase_and_gain() {
    let ds = vec![
        drive("p0", 0.0, 2.0, 20.0, 0.01, 0.0),
        drive("pi", 2.0, 4.0, 20.0, 0.01, PI),
        drive("neg_amp", 4.0, 6.0, 20.0, -0.01, 0.0),
    ];
    let truth = Truth {
        gains: vec![vec![50.0; 3], vec![-50.0; 3]],
        lag: vec![0.0; 2],
    };
    let rec = simulate(&ds, &truth, 6.0, 0.01, 3);
    let out = lockin(&rec, &LockinOptions::default()).unwrap();
    for e in 0..3 {
        assert!((value(&out.responses, 0, e) - 50.0).abs() < 0.5, "{e}");
        assert!((value(&out.responses, 1, e) + 50.0).abs() < 0.5, "{e}");
        assert!(out.diagnostics[0][e].reference_correlation > 0.99);
        assert!(out.diagnostics[1][e].reference_correlation < -0.99);
    }
    // The raw in-phase amplitude for phase π has the gain's sign times the amplitude's.
    assert!(out.diagnostics[0][1].in_phase > 0.0);
    assert!(out.diagnostics[0][2].in_phase < 0.0);
}

#[test]
fn quadrature_measures_phase_lag() {
    let ds = vec![
        drive("a", 0.0, 2.0, 20.0, 0.01, 0.0),
        drive("b", 2.0, 4.0, 27.0, 0.01, 1.0),
    ];
    let lags = [0.0, FRAC_PI_2, 0.4];
    let truth = Truth {
        gains: vec![vec![80.0; 2]; 3],
        lag: lags.to_vec(),
    };
    let rec = simulate(&ds, &truth, 4.0, 0.01, 4);
    let out = lockin(&rec, &LockinOptions::default()).unwrap();
    for (c, &lag) in lags.iter().enumerate() {
        for e in 0..2 {
            let s = sd(&out.in_phase, c, e);
            let (i, q) = (value(&out.in_phase, c, e), value(&out.quadrature, c, e));
            assert!(
                (i - 80.0 * lag.cos()).abs() < 4.0 * s,
                "c{c} e{e}: in-phase {i}"
            );
            assert!(
                (q + 80.0 * lag.sin()).abs() < 4.0 * s,
                "c{c} e{e}: quadrature {q}"
            );
            let d = out.diagnostics[c][e];
            assert!((d.phase_lag - lag).abs() < 0.01, "{d:?}");
            // Latency-adjusted correlation stays high; the zero-lag one falls as cos(lag).
            assert!(d.correlation > 0.99);
            assert!((d.reference_correlation - lag.cos()).abs() < 0.02, "{d:?}");
        }
    }
    assert!(out.diagnostics[1][0].quadrature_ratio.abs() > 100.0);
}

#[test]
fn a_drive_at_the_mains_frequency_or_a_fitted_harmonic_is_refused_unless_allowed() {
    let truth = Truth {
        gains: vec![vec![10.0]],
        lag: vec![0.0],
    };
    // The line frequency and a fitted harmonic: refused, naming the drive and the mains frequency.
    for (f, what) in [
        (50.0, "line frequency (50 Hz)"),
        (100.0, "harmonic 2 (100 Hz)"),
    ] {
        let ds = vec![drive("atmains", 0.0, 2.0, f, 0.01, 0.0)];
        let rec = simulate(&ds, &truth, 2.0, 0.01, 5);
        match lockin(&rec, &LockinOptions::default()) {
            Err(Error::Refused(r @ Refused::LineCollision { .. })) => {
                let m = r.to_string();
                assert!(m.contains("`atmains`") && m.contains(what), "{m}");
                // The library names no front-end's spelling of the option.
                assert!(!m.contains("--") && !m.contains("allow_"), "{m}");
            }
            other => panic!("{other:?}"),
        }
    }
    // A harmonic that is not fitted (--harmonics 1) and a drive just outside the resolution pass.
    let ds = vec![drive("at100", 0.0, 2.0, 100.0, 0.01, 0.0)];
    let rec = simulate(&ds, &truth, 2.0, 0.01, 5);
    let one = LockinOptions {
        harmonics: 1,
        ..Default::default()
    };
    assert!(lockin(&rec, &one).is_ok());
    let ds = vec![drive("near50", 0.0, 2.0, 51.0, 0.01, 0.0)];
    assert!(lockin(
        &simulate(&ds, &truth, 2.0, 0.01, 5),
        &LockinOptions::default()
    )
    .is_ok());
    // Allowed: the harmonic is left out, the collision is listed, and the response carries the
    // pickup (0.2 V of 50 Hz mains on a 0.1 V drive response: off by ~0.2/0.01 = 20 V/A), which is
    // why it is refused by default.
    let ds = vec![drive("at50", 0.0, 2.0, 50.0, 0.01, 0.0)];
    let rec = simulate(&ds, &truth, 2.0, 0.01, 5);
    let allow = LockinOptions {
        allow_line_collision: true,
        ..Default::default()
    };
    let out = lockin(&rec, &allow).unwrap();
    assert_eq!(out.windows[0].skipped_harmonics, vec![50.0]);
    assert_eq!(out.windows[0].line_collisions, vec![50.0]);
    assert_eq!(out.windows[0].line_harmonics, vec![100.0, 150.0]);
    let err = (value(&out.in_phase, 0, 0) - 10.0).hypot(value(&out.quadrature, 0, 0));
    assert!((err - 20.0).abs() < 1.0, "{err}");
    let sixty = LockinOptions {
        line_frequency: Some(60.0),
        harmonics: 10,
        ..Default::default()
    };
    let out = lockin(&rec, &sixty).unwrap();
    // 60..=480 Hz fitted, 540 and 600 at or above Nyquist (500 Hz) skipped.
    assert_eq!(out.windows[0].line_harmonics.len(), 8);
    assert_eq!(out.windows[0].skipped_harmonics, vec![540.0, 600.0]);
}

/// An independent implementation: the design built sample by sample from the formula, solved per channel
/// by SVD of the full matrix; compared with the fast path on the multiplexed windows, with constant
/// amplitudes and with the default amplitude slopes ((t − t_mid)·sin, (t − t_mid)·cos of every drive
/// on throughout a window that two or more drives share: mux27's window, where mux23 is on too).
#[test]
fn matches_naive_reference() {
    let truth = truth3();
    let rec = simulate(&drives(), &truth, 10.0, 0.05, 6);
    for mode in [AmplitudeSlope::Off, AmplitudeSlope::Auto] {
        let opts = LockinOptions {
            amplitude_slope: mode,
            ..Default::default()
        };
        matches_naive_reference_with(&rec, &opts);
    }
}

fn matches_naive_reference_with(rec: &Recording, opts: &LockinOptions) {
    let out = lockin(rec, opts).unwrap();
    for (e, d) in rec.excitations.iter().enumerate() {
        let win = rec.window(d);
        let full: Vec<&Drive> = rec
            .excitations
            .iter()
            .filter(|o| o.start <= d.start && o.stop >= d.stop)
            .collect();
        let ramps = opts.amplitude_slope == AmplitudeSlope::Auto && full.len() >= 2;
        assert_eq!(out.windows[e].amplitude_slope, ramps, "{}", d.name);
        if opts.amplitude_slope == AmplitudeSlope::Auto {
            assert_eq!(ramps, d.name == "mux27");
        }
        let t_mid = (win.start as f64 + (win.len() as f64 - 1.0) / 2.0) / FS;
        let mut cols: Vec<Box<dyn Fn(f64) -> f64>> = Vec::new();
        let (f, ph) = (d.frequency, d.phase);
        cols.push(Box::new(move |t| (TAU * f * t + ph).sin()));
        cols.push(Box::new(move |t| (TAU * f * t + ph).cos()));
        cols.push(Box::new(|_| 1.0));
        cols.push(Box::new(|t| t));
        for h in 1..=3 {
            let fh = 50.0 * h as f64;
            cols.push(Box::new(move |t| (TAU * fh * t).sin()));
            cols.push(Box::new(move |t| (TAU * fh * t).cos()));
        }
        for o in rec.excitations.iter().filter(|o| o.name != d.name) {
            if o.stop <= d.start || o.start >= d.stop {
                continue;
            }
            let (fo, po, a, b) = (o.frequency, o.phase, o.start, o.stop);
            let on = move |t: f64| {
                if t >= a - 1e-9 && t < b - 1e-9 {
                    1.0
                } else {
                    0.0
                }
            };
            cols.push(Box::new(move |t| on(t) * (TAU * fo * t + po).sin()));
            cols.push(Box::new(move |t| on(t) * (TAU * fo * t + po).cos()));
        }
        if ramps {
            for o in &full {
                let (fo, po) = (o.frequency, o.phase);
                cols.push(Box::new(move |t| (t - t_mid) * (TAU * fo * t + po).sin()));
                cols.push(Box::new(move |t| (t - t_mid) * (TAU * fo * t + po).cos()));
            }
        }
        let n = win.len();
        let p = cols.len();
        let x = nalgebra::DMatrix::from_fn(n, p, |i, j| cols[j]((win.start + i) as f64 / FS));
        let svd = x.clone().svd(true, true);
        for c in 0..3 {
            let y = nalgebra::DVector::from_iterator(n, win.clone().map(|i| rec.data[(c, i)]));
            let beta = svd.solve(&y, 1e-12).unwrap();
            let r = &y - &x * &beta;
            let s2 = r.norm_squared() / (n - p) as f64;
            let cov = (x.transpose() * &x).try_inverse().unwrap() * s2;
            let a_ref = beta[0] / d.amplitude;
            let b_ref = beta[1] / d.amplitude;
            let sd_ref = cov[(0, 0)].sqrt() / d.amplitude.abs();
            assert!((value(&out.responses, c, e) - a_ref).abs() < 1e-9 * a_ref.abs().max(1.0));
            assert!((value(&out.quadrature, c, e) - b_ref).abs() < 1e-9 * a_ref.abs().max(1.0));
            assert!((sd(&out.responses, c, e) / sd_ref - 1.0).abs() < 1e-6);
        }
    }
}

#[test]
fn indistinguishable_or_too_short_windows_are_errors() {
    let truth = Truth {
        gains: vec![vec![1.0; 2]],
        lag: vec![0.0],
    };
    let same = vec![
        drive("a", 0.0, 2.0, 20.0, 0.01, 0.0),
        drive("b", 1.0, 2.0, 20.2, 0.01, 0.0),
    ];
    let rec = simulate(&same, &truth, 2.0, 0.01, 8);
    match lockin(&rec, &LockinOptions::default()) {
        Err(Error::Inconsistent(m)) => assert!(m.contains("`a`") && m.contains("`b`"), "{m}"),
        other => panic!("{other:?}"),
    }
    let short = vec![
        drive("a", 0.0, 0.005, 20.0, 0.01, 0.0),
        drive("b", 1.0, 2.0, 30.0, 0.01, 0.0),
    ];
    let rec = simulate(&short, &truth, 2.0, 0.01, 8);
    match lockin(&rec, &LockinOptions::default()) {
        Err(Error::NotEnoughData(m)) => {
            assert!(m.contains("`a`") && m.contains("one cycle"), "{m}")
        }
        other => panic!("{other:?}"),
    }
    let few = vec![drive("a", 0.0, 0.005, 400.0, 0.01, 0.0)];
    let rec = simulate(&few, &truth, 2.0, 0.01, 8);
    match lockin(&rec, &LockinOptions::default()) {
        Err(Error::NotEnoughData(m)) => {
            assert!(m.contains("5 sample(s)") && m.contains("10 terms"), "{m}")
        }
        other => panic!("{other:?}"),
    }
    let bad_line = LockinOptions {
        line_frequency: Some(-50.0),
        ..Default::default()
    };
    assert!(matches!(
        lockin(&rec, &bad_line),
        Err(Error::InvalidOption(_))
    ));
    // A harmonic count that would loop (and allocate) without end is refused before any work.
    for harmonics in [coilcal::lockin::MAX_HARMONICS + 1, usize::MAX] {
        let many = LockinOptions {
            harmonics,
            ..Default::default()
        };
        match lockin(&rec, &many) {
            Err(Error::InvalidOption(m)) => assert!(m.contains("0 to 1000"), "{m}"),
            other => panic!("{other:?}"),
        }
    }
}

/// A large recording (48 channels × 60 s × 1 kHz, 30 sequential 2 s drives) of white noise alone:
/// every response is 0 within its standard error, mean z² = 1 within 4 of its standard errors
/// (√(2/N)) and none beyond 5 sd. (Its speed is a criterion benchmark, `benches/lockin.rs`
/// `lockin/sequential`, not a timed test.)
#[test]
fn large_noise_recording_gives_zero_within_the_standard_errors() {
    let nch = 48;
    let n = 60_000;
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let data = Array2::from_shape_fn((nch, n), |_| rng.sample::<f64, _>(StandardNormal));
    let excitations: Vec<Drive> = (0..30)
        .map(|k| {
            drive(
                &format!("e{k}"),
                2.0 * k as f64,
                2.0 * (k + 1) as f64,
                20.0,
                0.01,
                0.0,
            )
        })
        .collect();
    let rec = Recording {
        sampling_frequency: FS,
        channels: (0..nch).map(|c| format!("c{c}")).collect(),
        excitations,
        data,
    };
    let out = lockin(&rec, &LockinOptions::default()).unwrap();
    assert_eq!(out.responses.values.len(), nch);
    assert!(out
        .windows
        .iter()
        .all(|w| w.terms == 10 && !w.amplitude_slope));
    let mut z2 = Vec::new();
    for c in 0..nch {
        for e in 0..30 {
            z2.push((value(&out.responses, c, e) / sd(&out.responses, c, e)).powi(2));
        }
    }
    let m = z2.iter().sum::<f64>() / z2.len() as f64;
    let worst = z2.iter().cloned().fold(0.0, f64::max).sqrt();
    assert!(
        (m - 1.0).abs() < 4.0 * (2.0 / z2.len() as f64).sqrt(),
        "mean z² {m}"
    );
    assert!(worst < 5.0, "worst {worst} sd");
}

// ---------------------------------------------------------------------------------------------------
// Files.

fn tmp() -> tempfile::TempDir {
    tempfile::tempdir().unwrap()
}

#[test]
fn round_trips_float32_float64_c_and_fortran() {
    let truth = truth3();
    let rec = simulate(&drives(), &truth, 10.0, 0.01, 10);
    let dir = tmp();
    for dtype in [NpyDtype::Float64, NpyDtype::Float32] {
        for order in [NpyOrder::C, NpyOrder::Fortran] {
            let p = dir.path().join(format!("rec_{dtype:?}_{order:?}.npy"));
            write_recording_as(&p, &rec, dtype, order).unwrap();
            let back = read_recording(&p).unwrap();
            assert_eq!(back.channels, rec.channels);
            assert_eq!(back.excitations.len(), rec.excitations.len());
            for (a, b) in back.excitations.iter().zip(&rec.excitations) {
                assert_eq!(a.name, b.name);
                for (x, y) in [
                    (a.start, b.start),
                    (a.stop, b.stop),
                    (a.frequency, b.frequency),
                    (a.amplitude, b.amplitude),
                    (a.phase, b.phase),
                ] {
                    assert!((x - y).abs() <= 1e-15 * y.abs(), "{x} {y}");
                }
            }
            assert!(back.data.is_standard_layout());
            let tol = if dtype == NpyDtype::Float32 {
                1e-7
            } else {
                0.0
            };
            for (x, y) in back.data.iter().zip(rec.data.iter()) {
                assert!(
                    (x - y).abs() <= tol * y.abs(),
                    "{dtype:?} {order:?}: {x} vs {y}"
                );
            }
            // The header really says what was asked for; and ndarray-npy reads the same values.
            let bytes = std::fs::read(&p).unwrap();
            let header = String::from_utf8_lossy(&bytes[10..128]);
            let descr = if dtype == NpyDtype::Float32 {
                "'<f4'"
            } else {
                "'<f8'"
            };
            assert!(header.contains(descr), "{header}");
            let fortran = if order == NpyOrder::Fortran {
                "True"
            } else {
                "False"
            };
            assert!(
                header.contains(&format!("'fortran_order': {fortran}")),
                "{header}"
            );
            if dtype == NpyDtype::Float64 {
                let other: Array2<f64> = ndarray_npy::read_npy(&p).unwrap();
                assert_eq!(other, back.data);
            } else {
                let other: Array2<f32> = ndarray_npy::read_npy(&p).unwrap();
                assert_eq!(other.mapv(|x| x as f64), back.data);
            }
            // The lock-in of the file agrees with that of the recording.
            let a = lockin(&rec, &LockinOptions::default()).unwrap();
            let b = lockin(&back, &LockinOptions::default()).unwrap();
            for c in 0..3 {
                for e in 0..6 {
                    let d = (value(&a.responses, c, e) - value(&b.responses, c, e)).abs();
                    assert!(d < 0.01 * sd(&a.responses, c, e), "{d}");
                }
            }
        }
    }
    // The default writer is float64, C order.
    let p = dir.path().join("default.npy");
    write_recording(&p, &rec).unwrap();
    assert_eq!(read_recording(&p).unwrap().data, rec.data);
}

/// A version-`major` .npy file with the given header dictionary and payload.
fn npy_with(dict: &str, payload: &[u8], major: u8) -> Vec<u8> {
    let pre = if major == 1 { 10 } else { 12 };
    let mut h = dict.to_string();
    while (pre + h.len() + 1) % 64 != 0 {
        h.push(' ');
    }
    h.push('\n');
    let mut b = b"\x93NUMPY".to_vec();
    b.extend([major, 0]);
    if major == 1 {
        b.extend((h.len() as u16).to_le_bytes());
    } else {
        b.extend((h.len() as u32).to_le_bytes());
    }
    b.extend(h.as_bytes());
    b.extend(payload);
    b
}

fn small_json(nch: usize) -> serde_json::Value {
    serde_json::json!({
        "sampling_frequency": 1000.0,
        "channels": (0..nch).map(|c| format!("ch{c}")).collect::<Vec<_>>(),
        "excitations": [
            {"name": "coil01", "start": 0.0, "stop": 1.0, "frequency": 20.0, "amplitude": 0.01, "phase": 0.0},
            {"name": "coil02", "start": 1.0, "stop": 2.0, "frequency": 20.0, "amplitude": 0.01, "phase": 0.0},
            {"name": "coil03", "start": 0.5, "stop": 2.0, "frequency": 27.0, "amplitude": 0.01, "phase": 0.0},
        ]
    })
}

/// 2 channels × 2000 samples of float64, C order, as `.npy` bytes.
fn small_npy() -> Vec<u8> {
    let payload: Vec<u8> = (0..4000)
        .flat_map(|k| ((k as f64 * 0.1).sin()).to_le_bytes())
        .collect();
    npy_with(
        "{'descr': '<f8', 'fortran_order': False, 'shape': (2, 2000), }",
        &payload,
        1,
    )
}

fn err(npy: &[u8], json: &serde_json::Value) -> String {
    let e = parse_recording(npy, &json.to_string(), Path::new("dir/rec.npy")).unwrap_err();
    e.to_string()
}

fn err_text(npy: &[u8], json: &str) -> String {
    parse_recording(npy, json, Path::new("dir/rec.npy"))
        .unwrap_err()
        .to_string()
}

fn assert_has(msg: &str, parts: &[&str]) {
    for p in parts {
        assert!(msg.contains(p), "`{p}` not in:\n{msg}");
    }
}

#[test]
fn good_small_inputs_parse_in_every_layout() {
    let json = small_json(2).to_string();
    let r = parse_recording(&small_npy(), &json, Path::new("rec.npy")).unwrap();
    assert_eq!(r.data.dim(), (2, 2000));
    assert_eq!(r.data[(1, 3)], ((2003.0f64) * 0.1).sin());
    // Big-endian float32, Fortran order, format version 2.0: element (r, c) is at c·rows + r.
    let payload: Vec<u8> = (0..4000)
        .flat_map(|k| {
            let (c, rr) = (k / 2, k % 2);
            ((rr * 2000 + c) as f32).to_be_bytes()
        })
        .collect();
    let b = npy_with(
        "{'descr': '>f4', 'fortran_order': True, 'shape': (2, 2000), }",
        &payload,
        2,
    );
    let r = parse_recording(&b, &json, Path::new("rec.npy")).unwrap();
    assert_eq!(r.data[(1, 3)], 2003.0);
    assert_eq!(r.data[(0, 1999)], 1999.0);
    assert!(r.data.is_standard_layout());
}

#[test]
fn bad_npy_files_are_named_errors() {
    let j = small_json(2);
    let good = small_npy();
    let f8 = |n: usize| vec![0u8; 8 * n];
    // Wrong dtypes: say which.
    let cases = [
        ("'<i2'", "int16", "float64"),
        ("'<u1'", "uint8", "float64"),
        ("'<c16'", "complex128", "real"),
        ("'|b1'", "bool", "float64"),
        ("'<U8'", "string", "float64"),
        ("'<f2'", "float16", "float64"),
    ];
    for (descr, name, hint) in cases {
        let b = npy_with(
            &format!("{{'descr': {descr}, 'fortran_order': False, 'shape': (2, 4), }}"),
            &f8(8),
            1,
        );
        assert_has(
            &err(&b, &j),
            &[
                "dir/rec.npy",
                &format!("dtype {name}"),
                "expected float32 or float64",
                hint,
            ],
        );
    }
    let b = npy_with(
        "{'descr': [('a', '<f8'), ('b', '<f8')], 'fortran_order': False, 'shape': (2,), }",
        &f8(4),
        1,
    );
    assert_has(&err(&b, &j), &["dir/rec.npy", "structured"]);
    // An int16 array written by ndarray-npy.
    let dir = tmp();
    let p = dir.path().join("ints.npy");
    ndarray_npy::write_npy(&p, &Array2::<i16>::zeros((2, 2000))).unwrap();
    std::fs::write(dir.path().join("ints.json"), j.to_string()).unwrap();
    assert_has(
        &read_recording(&p).unwrap_err().to_string(),
        &["ints.npy", "int16", "convert it to float64"],
    );
    // Dimensions.
    let b = npy_with(
        "{'descr': '<f8', 'fortran_order': False, 'shape': (4000,), }",
        &f8(4000),
        1,
    );
    assert_has(
        &err(&b, &j),
        &[
            "dir/rec.npy",
            "1 dimension(s) (shape (4000,))",
            "expected 2",
            "reshape(1, -1)",
        ],
    );
    let b = npy_with(
        "{'descr': '<f8', 'fortran_order': False, 'shape': (2, 2, 1000), }",
        &f8(4000),
        1,
    );
    assert_has(&err(&b, &j), &["3 dimension(s) (shape (2, 2, 1000))"]);
    let b = npy_with(
        "{'descr': '<f8', 'fortran_order': False, 'shape': (2, 0), }",
        &[],
        1,
    );
    assert_has(&err(&b, &j), &["empty"]);
    // Truncated payload, truncated header, extra bytes.
    assert_has(
        &err(&good[..good.len() - 10], &j),
        &[
            "dir/rec.npy",
            "truncated",
            "32000 bytes of data",
            "31990 bytes",
        ],
    );
    assert_has(
        &err(&good[..40], &j),
        &["dir/rec.npy", "truncated", "header"],
    );
    assert_has(&err(&good[..9], &j), &["truncated"]);
    let mut extra = good.clone();
    extra.extend([0u8; 5]);
    assert_has(
        &err(&extra, &j),
        &["5 bytes after the end of the array data"],
    );
    // A header claiming an absurd shape must not allocate it.
    let b = npy_with(
        "{'descr': '<f8', 'fortran_order': False, 'shape': (100000000000, 100000000000), }",
        &[],
        1,
    );
    assert_has(&err(&b, &j), &["too large"]);
    let b = npy_with(
        "{'descr': '<f8', 'fortran_order': False, 'shape': (100000, 100000), }",
        &[],
        1,
    );
    assert_has(&err(&b, &j), &["truncated"]);
    // Not an .npy.
    assert_has(
        &err(b"hello, world", &j),
        &["dir/rec.npy", "not a NumPy .npy file", "numpy.save"],
    );
    assert_has(&err(b"PK\x03\x04 zip", &j), &[".npz"]);
    assert_has(&err(b"", &j), &["empty"]);
    let mut v9 = good.clone();
    v9[6] = 9;
    assert_has(&err(&v9, &j), &["version 9.0"]);
    let b = npy_with("{'descr': '<f8', 'shape': (2, 2000), }", &f8(4000), 1);
    assert_has(&err(&b, &j), &["malformed .npy header", "fortran_order"]);
    let b = npy_with("not a dict", &[], 1);
    assert_has(&err(&b, &j), &["malformed .npy header"]);
}

#[test]
fn bad_sidecars_are_named_errors() {
    let npy = small_npy();
    let j = small_json(2);
    let at = |k: &str| format!("dir/rec.json, at `{k}`");
    // JSON syntax: line and column.
    let text = "{\n  \"sampling_frequency\": 1000.0,\n  \"channels\": [\"a\" \"b\"]\n}";
    assert_has(
        &err_text(&npy, text),
        &["dir/rec.json:3:", "not valid JSON"],
    );
    assert_has(
        &err_text(&npy, "{\"sampling_frequency\": 1000.0,"),
        &["dir/rec.json:1:", "ends before"],
    );
    assert_has(&err_text(&npy, ""), &["dir/rec.json", "empty"]);
    assert_has(
        &err_text(&npy, "[1, 2]"),
        &["dir/rec.json", "expected an object"],
    );
    // Missing and mistyped keys, with their JSON path.
    let mut m = j.clone();
    m["excitations"][2]
        .as_object_mut()
        .unwrap()
        .remove("frequency");
    assert_has(
        &err(&npy, &m),
        &[&at("excitations[2].frequency"), "missing"],
    );
    let mut m = j.clone();
    m.as_object_mut().unwrap().remove("channels");
    assert_has(&err(&npy, &m), &[&at("channels"), "missing"]);
    let mut m = j.clone();
    m["sampling_frequency"] = "1000".into();
    assert_has(
        &err(&npy, &m),
        &[&at("sampling_frequency"), "string", "remove the quotes"],
    );
    let mut m = j.clone();
    m["channels"][1] = 3.into();
    assert_has(&err(&npy, &m), &[&at("channels[1]"), "a number"]);
    let mut m = j.clone();
    m["excitations"][1]["phase"] = serde_json::Value::Null;
    assert_has(&err(&npy, &m), &[&at("excitations[1].phase"), "null"]);
    let mut m = j.clone();
    m["excitations"] = serde_json::json!([]);
    assert_has(&err(&npy, &m), &[&at("excitations"), "empty"]);
    // Values.
    for fs in [0.0, -1000.0] {
        let mut m = j.clone();
        m["sampling_frequency"] = fs.into();
        assert_has(&err(&npy, &m), &[&at("sampling_frequency"), "expected > 0"]);
    }
    assert_has(
        &err(&npy, &small_json(3)),
        &[&at("channels"), "3 channel name(s)", "2 row(s)"],
    );
    let mut m = small_json(2);
    m["channels"] = serde_json::json!(["x", "x"]);
    assert_has(&err(&npy, &m), &[&at("channels[1]"), "`x` appears twice"]);
    let mut m = j.clone();
    m["excitations"][2]["name"] = "coil01".into();
    assert_has(
        &err(&npy, &m),
        &[&at("excitations[2].name"), "`coil01` appears twice"],
    );
    let mut m = j.clone();
    m["channels"][0] = "a\tb".into();
    assert_has(&err(&npy, &m), &[&at("channels[0]"), "tab"]);
    let mut m = j.clone();
    m["excitations"][0]["start"] = (-0.5).into();
    assert_has(
        &err(&npy, &m),
        &[&at("excitations[0].start"), "before the first sample"],
    );
    let mut m = j.clone();
    m["excitations"][1]["stop"] = 2.5.into();
    assert_has(
        &err(&npy, &m),
        &[
            &at("excitations[1].stop"),
            "after the end of the recording at 2 s",
        ],
    );
    let mut m = j.clone();
    m["excitations"][1]["stop"] = 1.0.into();
    assert_has(
        &err(&npy, &m),
        &[&at("excitations[1].stop"), "not after its start"],
    );
    for f in [500.0, 700.0] {
        let mut m = j.clone();
        m["excitations"][2]["frequency"] = f.into();
        assert_has(
            &err(&npy, &m),
            &[&at("excitations[2].frequency"), "Nyquist frequency 500 Hz"],
        );
    }
    let mut m = j.clone();
    m["excitations"][2]["frequency"] = 0.0.into();
    assert_has(
        &err(&npy, &m),
        &[&at("excitations[2].frequency"), "expected > 0"],
    );
    let mut m = j.clone();
    m["excitations"][0]["amplitude"] = 0.0.into();
    assert_has(&err(&npy, &m), &[&at("excitations[0].amplitude"), "0 A"]);
    // A transposed array gets a hint.
    let payload = vec![0u8; 8 * 4000];
    let t = npy_with(
        "{'descr': '<f8', 'fortran_order': False, 'shape': (2000, 2), }",
        &payload,
        1,
    );
    assert_has(&err(&t, &j), &["transposed"]);
}

#[test]
fn non_finite_samples_name_channel_and_sample() {
    let j = small_json(2);
    for (bad, word) in [
        (f64::NAN, "NaN"),
        (f64::INFINITY, "inf"),
        (f64::NEG_INFINITY, "-inf"),
    ] {
        let mut b = small_npy();
        let start = b.len() - 32000;
        let k = 2000 + 1234; // row 1, sample 1234
        b[start + 8 * k..start + 8 * k + 8].copy_from_slice(&bad.to_le_bytes());
        assert_has(
            &err(&b, &j),
            &[
                "dir/rec.npy",
                &format!("at byte {}", start + 8 * k),
                "channel `ch1`",
                "sample 1234",
                word,
            ],
        );
    }
    // Fortran order: the same element is elsewhere in the file, but the message names the same sample.
    let mut payload = vec![0u8; 8 * 4000];
    let k = 1234 * 2 + 1;
    payload[8 * k..8 * k + 8].copy_from_slice(&f64::NAN.to_le_bytes());
    let b = npy_with(
        "{'descr': '<f8', 'fortran_order': True, 'shape': (2, 2000), }",
        &payload,
        1,
    );
    assert_has(&err(&b, &j), &["channel `ch1`", "sample 1234"]);
}

#[test]
fn missing_sidecar_is_named() {
    let dir = tmp();
    let p: PathBuf = dir.path().join("lonely.npy");
    std::fs::write(&p, small_npy()).unwrap();
    let msg = read_recording(&p).unwrap_err().to_string();
    assert_has(&msg, &["lonely.json", "sidecar", "missing", "hint"]);
    let msg = read_recording(&dir.path().join("absent.npy"))
        .unwrap_err()
        .to_string();
    assert_has(&msg, &["absent.npy", "not found"]);
}

#[test]
fn write_refuses_what_would_not_read_back() {
    let dir = tmp();
    let p = dir.path().join("r.npy");
    let truth = Truth {
        gains: vec![vec![1.0]],
        lag: vec![0.0],
    };
    let mut rec = simulate(
        &[drive("a", 0.0, 1.0, 20.0, 0.01, 0.0)],
        &truth,
        1.0,
        0.01,
        11,
    );
    rec.excitations[0].frequency = 600.0;
    assert_has(
        &write_recording(&p, &rec).unwrap_err().to_string(),
        &["cannot write", "Nyquist"],
    );
    assert!(!p.exists());
    rec.excitations[0].frequency = 20.0;
    rec.data[(0, 5)] = f64::NAN;
    assert_has(
        &write_recording(&p, &rec).unwrap_err().to_string(),
        &["cannot write", "sample 5"],
    );
}

/// Seeded mutation fuzzing: random byte flips, truncations and insertions in both files never panic, and
/// whatever parses also runs through the lock-in without panicking.
#[test]
fn mutated_inputs_never_panic() {
    let npy = small_npy();
    let json = small_json(2).to_string();
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    let mut parsed = 0;
    for _ in 0..3000 {
        let mut b = npy.clone();
        let mut t = json.clone().into_bytes();
        let target_npy = rng.random_bool(0.5);
        let buf = if target_npy { &mut b } else { &mut t };
        for _ in 0..rng.random_range(1..4) {
            let focus = if target_npy {
                128.min(buf.len())
            } else {
                buf.len()
            };
            match rng.random_range(0..4) {
                0 if !buf.is_empty() => {
                    let i = rng.random_range(0..focus.max(1)).min(buf.len() - 1);
                    buf[i] = rng.random();
                }
                1 => {
                    let i = rng.random_range(0..=buf.len());
                    buf.truncate(i);
                }
                2 => {
                    let i = rng.random_range(0..=focus.min(buf.len()));
                    let chars = b"0123456789-.eE,:[]{}()'\"TF \n";
                    buf.insert(i, chars[rng.random_range(0..chars.len())]);
                }
                _ if !buf.is_empty() => {
                    let i = rng.random_range(0..buf.len());
                    buf.remove(i);
                }
                _ => {}
            }
        }
        let text = String::from_utf8_lossy(&t).into_owned();
        if let Ok(rec) = parse_recording(&b, &text, Path::new("fuzz.npy")) {
            parsed += 1;
            let _ = lockin(&rec, &LockinOptions::default());
        }
    }
    assert!(parsed > 0);
}
