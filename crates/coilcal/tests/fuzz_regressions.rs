//! Regressions found by fuzzing the file readers (`fuzz/` at the workspace root), and a replay of the
//! fuzz corpora and crash artifacts through every parser: each reader must return an error for bad
//! input, never panic.

use std::fs;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use coilcal::io::{
    decode_text, model_text, parse_calibration, parse_channels, parse_dipoles, parse_excitations,
    parse_mapping, parse_model, parse_points, parse_responses, units, Table,
};

/// Feeds `bytes` to every parser, as the fuzz targets do.
fn parse_everything(bytes: &[u8]) {
    let p = Path::new("fuzz.tsv");
    if let Ok(text) = std::str::from_utf8(bytes) {
        if let Ok(m) = parse_model(Path::new("model.json"), text) {
            parse_model(Path::new("model.json"), &model_text(&m)).expect("model reads back");
        }
    }
    let Ok(text) = decode_text(p, bytes.to_vec()) else {
        return;
    };
    if let Ok(t) = Table::parse(p, &text) {
        for row in 0..=t.rows.len() {
            for col in 0..=t.columns.len() {
                let _ = t.number(row, col);
                let _ = t.optional_number(row, col);
            }
        }
        for col in 0..=t.columns.len() {
            let _ = t.unique_names(col, "name");
        }
    }
    if let Ok(m) = parse_mapping(p, &text) {
        let _ = units::check_mapping(p, &m);
    }
    let _ = parse_excitations(p, &text);
    let _ = parse_responses(p, &text, None);
    if let Some((main, sd)) = text.split_once('\x0c') {
        let _ = parse_responses(p, main, Some((Path::new("fuzz_sd.tsv"), sd)));
    }
    let _ = parse_channels(p, &text);
    let _ = parse_calibration(p, &text);
    if let Ok(pts) = parse_points(p, &text) {
        let _ = units::check_positions(p, "points", &pts);
    }
    let _ = parse_dipoles(p, &text);
}

/// Files larger than this are skipped by the replay (the fuzzers run with `-max_len=8192`).
const MAX_REPLAY_BYTES: u64 = 64 * 1024;
/// At most this many files are replayed, so that the test stays fast.
const MAX_REPLAY_FILES: usize = 3000;

fn replay_files() -> Vec<PathBuf> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let fuzz = root.join("../../fuzz");
    let mut dirs = vec![root.join("tests/data/fuzz"), fuzz.join("artifacts")];
    for parent in [fuzz.join("corpus"), fuzz.join("artifacts")] {
        if let Ok(entries) = fs::read_dir(&parent) {
            dirs.extend(entries.flatten().map(|e| e.path()).filter(|p| p.is_dir()));
        }
    }
    let mut files: Vec<PathBuf> = dirs
        .iter()
        .filter_map(|d| fs::read_dir(d).ok())
        .flat_map(|entries| entries.flatten().map(|e| e.path()))
        .filter(|p| {
            p.metadata()
                .is_ok_and(|m| m.is_file() && m.len() <= MAX_REPLAY_BYTES)
        })
        .collect();
    files.sort();
    files.dedup();
    files.truncate(MAX_REPLAY_FILES);
    files
}

#[test]
fn corpus_and_artifacts_replay_without_panics() {
    let start = Instant::now();
    let files = replay_files();
    let mut failures = Vec::new();
    for f in &files {
        let bytes = fs::read(f).unwrap();
        if catch_unwind(AssertUnwindSafe(|| parse_everything(&bytes))).is_err() {
            failures.push(f.display().to_string());
        }
    }
    assert!(
        failures.is_empty(),
        "parsers panicked on {} of {} files:\n{}",
        failures.len(),
        files.len(),
        failures.join("\n")
    );
    // A slow replay is a hang in the making (or a corpus that needs `cargo fuzz cmin`).
    assert!(
        start.elapsed() < Duration::from_secs(20),
        "replaying {} files took {:?}",
        files.len(),
        start.elapsed()
    );
}

/// Found by review while writing the fuzz targets (the fuzzers' 8 KB inputs are too small to time out
/// on it): the `_sd` sidecar's channels and columns were looked up in the main table's with
/// `Vec::contains`, quadratic in the number of channels; 100 000 channels took seconds.
#[test]
fn responses_sidecar_with_many_channels_is_not_quadratic() {
    let n = 100_000;
    let mut main = String::from("channel\tBx\n");
    let mut sd = String::from("channel\tBx\n");
    for i in 0..n {
        main.push_str(&format!("c{i}\t{i}\n"));
        // The sidecar lists the channels in reverse order.
        sd.push_str(&format!("c{}\t0.5\n", n - 1 - i));
    }
    let start = Instant::now();
    let r = parse_responses(
        Path::new("r.tsv"),
        &main,
        Some((Path::new("r_sd.tsv"), &sd)),
    )
    .unwrap();
    assert_eq!(r.channels.len(), n);
    assert!(r.sd.unwrap().iter().all(|row| row == &[Some(0.5)]));
    assert!(
        start.elapsed() < Duration::from_secs(3),
        "{:?}",
        start.elapsed()
    );
}
