//! `coilcal lockin` on sensors that lag their drives: the responses come out at DC (or at the
//! frequency asked for) through each channel's fitted first-order response, which
//! `NAME_frequency_response.tsv` reports.

use std::f64::consts::TAU;

use coilcal::io;
use coilcal::types::{Drive, Recording};
use rand::{Rng, SeedableRng};

use crate::common::coilcal;

/// Two channels of cut-offs 100 and 150 Hz reading three coils at 20, 40 and 80 Hz (DC gains
/// in V/A per channel and coil), with mains, offset and white noise.
const CUTOFFS: [f64; 2] = [100.0, 150.0];
const GAINS: [[f64; 3]; 2] = [[120.0, -35.0, 80.0], [-40.0, 60.0, 210.0]];
const FREQUENCIES: [f64; 3] = [20.0, 40.0, 80.0];

fn lagging_recording() -> Recording {
    let fs = 1000.0;
    let drives: Vec<Drive> = (0..3)
        .map(|e| Drive {
            name: format!("coil0{}", e + 1),
            start: 2.0 * e as f64,
            stop: 2.0 * e as f64 + 2.0,
            frequency: FREQUENCIES[e],
            amplitude: 0.01,
            phase: 0.3 * e as f64,
        })
        .collect();
    let n = (6.0 * fs) as usize;
    let mut rng = rand::rngs::StdRng::seed_from_u64(2024);
    let data = ndarray::Array2::from_shape_fn((2, n), |(c, i)| {
        let t = i as f64 / fs;
        let mut y = 0.3 + 0.05 * (TAU * 50.0 * t).sin();
        for (e, d) in drives.iter().enumerate() {
            if t >= d.start && t < d.stop {
                let x = d.frequency / CUTOFFS[c];
                let (mag, lag) = (1.0 / (1.0 + x * x).sqrt(), x.atan());
                y +=
                    GAINS[c][e] * mag * d.amplitude * (TAU * d.frequency * t + d.phase - lag).sin();
            }
        }
        y + 1e-3 * rng.sample::<f64, _>(rand_distr::StandardNormal)
    });
    Recording {
        sampling_frequency: fs,
        channels: vec!["a".into(), "b".into()],
        excitations: drives,
        data,
    }
}

/// |H(f)| of channel `c`.
fn magnitude(c: usize, f: f64) -> f64 {
    1.0 / (1.0 + (f / CUTOFFS[c]).powi(2)).sqrt()
}

#[test]
fn lockin_reads_lagging_sensors_at_dc_and_reports_their_cut_off() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    io::write_recording(&d.join("run.npy"), &lagging_recording()).unwrap();
    let run = coilcal(d, ["lockin", "run.npy", "-o", "responses.tsv"]);
    run.assert_ok();
    assert!(run.stdout.contains("2 channels lag"), "{}", run.stdout);
    let r = io::read_responses(&d.join("responses.tsv")).unwrap();
    let sd = r.sd.clone().unwrap();
    for c in 0..2 {
        for e in 0..3 {
            let (got, s) = (r.values[c][e].unwrap(), sd[c][e].unwrap());
            assert!((got - GAINS[c][e]).abs() < 5.0 * s, "{c},{e}: {got} ± {s}");
        }
    }
    let table = std::fs::read_to_string(d.join("responses_frequency_response.tsv")).unwrap();
    let mut lines = table.lines();
    assert_eq!(
        lines.next().unwrap(),
        coilcal::schema::FREQUENCY_RESPONSE_COLUMNS.join("\t")
    );
    for (c, line) in lines.enumerate() {
        let cols: Vec<&str> = line.split('\t').collect();
        let (cutoff, sd): (f64, f64) = (cols[1].parse().unwrap(), cols[2].parse().unwrap());
        assert!((cutoff - CUTOFFS[c]).abs() < 5.0 * sd, "{line}");
        assert!(sd < 0.05 * CUTOFFS[c], "{line}");
        assert_eq!((cols[4], cols[6]), ("3", "yes"), "{line}");
    }

    // At 40 Hz instead of DC: each response times |H(40 Hz)|.
    coilcal(
        d,
        [
            "lockin",
            "run.npy",
            "--reference-frequency",
            "40",
            "-o",
            "at40.tsv",
        ],
    )
    .assert_ok();
    let at40 = io::read_responses(&d.join("at40.tsv")).unwrap();
    // Without the correction: each at its own drive's frequency, |H(f)| times the DC gain, and no
    // frequency-response table (a stale one is removed).
    std::fs::copy(
        d.join("responses_frequency_response.tsv"),
        d.join("raw_frequency_response.tsv"),
    )
    .unwrap();
    coilcal(
        d,
        [
            "lockin",
            "run.npy",
            "--no-frequency-response",
            "-o",
            "raw.tsv",
        ],
    )
    .assert_ok();
    assert!(!d.join("raw_frequency_response.tsv").exists());
    let raw = io::read_responses(&d.join("raw.tsv")).unwrap();
    let raw_sd = raw.sd.clone().unwrap();
    for c in 0..2 {
        for e in 0..3 {
            let dc = r.values[c][e].unwrap();
            let want = dc * magnitude(c, 40.0);
            assert!((at40.values[c][e].unwrap() - want).abs() < 1e-3 * want.abs());
            let want = GAINS[c][e] * magnitude(c, FREQUENCIES[e]);
            let got = raw.values[c][e].unwrap();
            assert!(
                (got - want).abs() < 5.0 * raw_sd[c][e].unwrap(),
                "{got} vs {want}"
            );
        }
    }
}

#[test]
fn lockin_refuses_a_latency_or_a_spread_out_of_range() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    io::write_recording(&d.join("run.npy"), &lagging_recording()).unwrap();
    for (flag, value, words) in [
        ("--latency", "-0.001", "latency from 0 to 1"),
        ("--latency", "nan", "latency from 0 to 1"),
        ("--max-phase-spread", "0", "above 0 and at most 90"),
        ("--reference-frequency", "1e9", "frequency from 0 to 1e6"),
    ] {
        let arg = format!("{flag}={value}");
        let run = coilcal(d, ["lockin", "run.npy", arg.as_str(), "-o", "x.tsv"]);
        run.check(2);
        assert!(run.stderr.contains(words), "{flag} {value}: {}", run.stderr);
        assert!(!d.join("x.tsv").exists());
    }
}
