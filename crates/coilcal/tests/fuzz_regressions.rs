//! Regressions found by fuzzing the file readers (`fuzz/` at the workspace root), and a replay of the
//! fuzz corpora and crash artifacts through every parser (and accepted raw recordings through lock-in):
//! each reader must return an error for bad input, never panic.

use std::fs;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use coilcal::io::{
    decode_text, model_text, parse_calibration, parse_channels, parse_dipoles, parse_excitations,
    parse_mapping, parse_model, parse_points, parse_recording, parse_responses, units, Table,
};
use coilcal::lockin::{lockin, LockinOptions, LockinResult};
use coilcal::types::Recording;

/// Splits a `raw_recording` fuzz input into (.npy bytes, JSON text), as `fuzz_targets/raw_recording.rs`
/// does: a 2-byte little-endian length `n`, `n` bytes of JSON (decoded lossily), then the `.npy` bytes.
fn split_recording(data: &[u8]) -> (&[u8], String) {
    if data.len() < 2 {
        return (data, String::new());
    }
    let n = (u16::from_le_bytes([data[0], data[1]]) as usize).min(data.len() - 2);
    let (json, npy) = data[2..].split_at(n);
    (npy, String::from_utf8_lossy(json).into_owned())
}

/// The fuzz target's bound on lock-in's work (QR of an N × p design per excitation, then one fit per
/// channel).
fn lockin_is_cheap(rec: &Recording) -> bool {
    let (n, nch, nex) = (rec.n_samples(), rec.channels.len(), rec.excitations.len());
    let p = 10 + 2 * nex;
    n <= 20_000
        && nex <= 16
        && nex
            .saturating_mul(n)
            .saturating_mul(p * p + nch.saturating_mul(p))
            <= 50_000_000
}

/// `parse_recording` on a `raw_recording` fuzz input, then lock-in (default options) if the recording
/// was accepted and is small enough: `None` when not parsed or not run.
fn parse_and_lockin(bytes: &[u8]) -> Option<Result<LockinResult, coilcal::Error>> {
    let (npy, json) = split_recording(bytes);
    let rec = parse_recording(npy, &json, Path::new("rec.npy")).ok()?;
    lockin_is_cheap(&rec).then(|| lockin(&rec, &LockinOptions::default()))
}

/// Feeds `bytes` to every parser, as the fuzz targets do.
fn parse_everything(bytes: &[u8]) {
    let _ = parse_and_lockin(bytes);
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

/// Files larger than this are skipped by the replay (the fuzzers run with `-max_len=8192`, or 65536
/// for `raw_recording`).
const MAX_REPLAY_BYTES: u64 = 64 * 1024;
/// At most this many files are replayed, so that the test stays fast.
const MAX_REPLAY_FILES: usize = 5000;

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

/// The `raw_recording` corpus must keep inputs that `parse_recording` accepts and lock-in fits (its
/// seeds, written by `write_recording_as`), else the replay would test only the error paths, e.g. after
/// a change of the input encoding in the fuzz target that this file did not follow.
#[test]
fn raw_recording_corpus_holds_recordings_that_lock_in() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fuzz/corpus/raw_recording");
    let locked_in = fs::read_dir(&dir)
        .unwrap()
        .flatten()
        .filter(|e| e.metadata().is_ok_and(|m| m.len() <= MAX_REPLAY_BYTES))
        .filter(|e| matches!(parse_and_lockin(&fs::read(e.path()).unwrap()), Some(Ok(_))))
        .count();
    assert!(locked_in > 0, "no input of {} locks in", dir.display());
}

/// Found by fuzzing (`raw_recording`): a `.npy` descr `<f536870912` (float, 536 870 912 bytes per
/// item) overflowed `u32` when `parse_npy` turned the item size into bits for its error message
/// (a panic in debug builds, a wrong "float0" in release). Kept as
/// `tests/data/fuzz/raw_recording_dtype_item_size_overflow` (fuzz input encoding: empty sidecar, then
/// the `.npy`).
#[test]
fn npy_dtype_item_size_overflow() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let bytes =
        fs::read(root.join("tests/data/fuzz/raw_recording_dtype_item_size_overflow")).unwrap();
    let (npy, json) = split_recording(&bytes);
    assert!(json.is_empty());
    let e = parse_recording(npy, &json, Path::new("rec.npy")).unwrap_err();
    assert!(
        e.message.contains("dtype float4294967296 (`<f536870912`)"),
        "{e}"
    );
    for (descr, name) in [
        ("<i4294967295", "int34359738360"),
        (">u4294967295", "uint34359738360"),
        ("<c4294967295", "complex34359738360"),
        ("<f4294967295", "float34359738360"),
    ] {
        let h = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': (1, 1), }}\n");
        let mut npy = b"\x93NUMPY\x01\x00".to_vec();
        npy.extend_from_slice(&(h.len() as u16).to_le_bytes());
        npy.extend_from_slice(h.as_bytes());
        npy.extend_from_slice(&[0; 8]);
        let e = parse_recording(&npy, "{}", Path::new("rec.npy")).unwrap_err();
        assert!(
            e.message.contains(&format!("dtype {name} (`{descr}`)")),
            "{e}"
        );
    }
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
