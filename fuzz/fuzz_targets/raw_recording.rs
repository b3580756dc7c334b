//! Bytes → `parse_recording` (+ `lockin`). The input is a raw recording in one buffer: a 2-byte
//! little-endian length `n`, then `n` bytes of the JSON sidecar (decoded lossily as UTF-8), then the
//! `.npy` bytes (a shorter input is all `.npy`, with an empty sidecar; `n` is clipped to what is left).
//! Checks that nothing panics, that an error names the `.npy` or its sidecar, and that a recording
//! accepted holds what `parse_recording` promises; an accepted recording that is small enough (see
//! `lockin_is_cheap`) is also run through `lockin` with the default options, which may fail but must
//! not panic.
#![no_main]

use std::path::Path;

use coilcal::io::parse_recording;
use coilcal::io::raw::sidecar_json;
use coilcal::lockin::{lockin, LockinOptions};
use coilcal::types::Recording;
use libfuzzer_sys::fuzz_target;

/// Splits a fuzz input into (.npy bytes, JSON text), as described in the module doc.
fn split(data: &[u8]) -> (&[u8], String) {
    if data.len() < 2 {
        return (data, String::new());
    }
    let n = (u16::from_le_bytes([data[0], data[1]]) as usize).min(data.len() - 2);
    let (json, npy) = data[2..].split_at(n);
    (npy, String::from_utf8_lossy(json).into_owned())
}

/// A rough bound on lock-in's work (the QR of an N × p design per excitation, p ≤ 10 + 2·excitations,
/// then a fit per channel), so that executions stay fast.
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

fuzz_target!(|data: &[u8]| {
    let (npy, json) = split(data);
    let p = Path::new("rec.npy");
    match parse_recording(npy, &json, p) {
        Ok(rec) => {
            assert!(rec.sampling_frequency.is_finite() && rec.sampling_frequency > 0.0);
            assert_eq!(rec.channels.len(), rec.data.nrows());
            assert!(rec.data.ncols() > 0 && !rec.excitations.is_empty());
            assert!(rec.data.iter().all(|x| x.is_finite()));
            for d in &rec.excitations {
                let w = rec.window(d);
                assert!(!w.is_empty() && w.end <= rec.n_samples(), "{d:?}: {w:?}");
            }
            if lockin_is_cheap(&rec) {
                if let Ok(r) = lockin(&rec, &LockinOptions::default()) {
                    assert_eq!(r.responses.values.len(), rec.channels.len());
                    assert_eq!(r.windows.len(), rec.excitations.len());
                    assert!(r
                        .diagnostics
                        .iter()
                        .all(|d| d.len() == rec.excitations.len()));
                }
            }
        }
        Err(e) => {
            assert!(e.path == p || e.path == sidecar_json(p), "{e:?}");
            let _ = e.to_string();
        }
    }
});
