//! Arbitrary text → every typed table parser (mapping, excitations, responses with and without an `_sd`
//! sidecar, channels, calibration, points, dipoles), and the unit checks on what they accept.
//!
//! The input is decoded like a file; a form feed (`\x0c`) splits it into `responses.tsv` and its sidecar.
#![no_main]

use std::path::Path;

use coilcal::io::{
    decode_text, parse_calibration, parse_channels, parse_dipoles, parse_excitations,
    parse_mapping, parse_points, parse_responses, units,
};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = decode_text(Path::new("fuzz.tsv"), data.to_vec()) else {
        return;
    };
    let p = Path::new("fuzz.tsv");
    if let Ok(m) = parse_mapping(p, &text) {
        assert_eq!(m.positions.len(), m.values.len());
        assert!(m.values.iter().all(|v| v.len() == m.coils.len()));
        let _ = units::check_mapping(p, &m);
    }
    let _ = parse_excitations(p, &text);
    let _ = parse_responses(p, &text, None);
    if let Some((main, sd)) = text.split_once('\x0c') {
        let _ = parse_responses(p, main, Some((Path::new("fuzz_sd.tsv"), sd)));
    }
    if let Ok(c) = parse_channels(p, &text) {
        let pos: Vec<_> = c.iter().filter_map(|c| c.nominal_position).collect();
        let _ = units::check_positions(p, "positions", &pos);
    }
    let _ = parse_calibration(p, &text);
    if let Ok(pts) = parse_points(p, &text) {
        let _ = units::check_positions(p, "points", &pts);
    }
    let _ = parse_dipoles(p, &text);
});
