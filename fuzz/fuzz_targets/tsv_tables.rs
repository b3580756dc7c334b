//! Bytes → the generic table layer: UTF-8 decoding (BOM, UTF-16, bad bytes), `Table::parse`, and every
//! cell accessor. Checks that nothing panics, that errors name the file, and that every number accepted
//! reads back bit for bit from `fmt_num`.
#![no_main]

use std::path::Path;

use coilcal::io::{decode_text, Table};
use coilcal::num::fmt_num;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let path = Path::new("fuzz.tsv");
    let text = match decode_text(path, data.to_vec()) {
        Ok(t) => t,
        Err(e) => {
            assert_eq!(e.path, path);
            let _ = e.to_string();
            return;
        }
    };
    let _ = Table::parse_nonempty(path, &text);
    let t = match Table::parse(path, &text) {
        Ok(t) => t,
        Err(e) => {
            assert_eq!(e.path, path);
            let _ = e.to_string();
            return;
        }
    };
    for r in &t.rows {
        assert_eq!(r.cells.len(), t.columns.len());
    }
    let _ = t.require_all(&["x", "y", "z", "nx", "ny", "nz"]);
    let _ = t.require("channel");
    // Accessors, including one row and one column out of range.
    for row in 0..=t.rows.len() {
        for col in 0..=t.columns.len() {
            let _ = t.text(row, col);
            if let Ok(x) = t.number(row, col) {
                assert!(x.is_finite());
                let back: f64 = fmt_num(x).parse().expect("fmt_num output parses");
                assert_eq!(back.to_bits(), x.to_bits(), "{x} -> {}", fmt_num(x));
            }
            match t.optional_number(row, col) {
                Ok(Some(x)) => assert!(x.is_finite()),
                Ok(None) => {}
                Err(e) => {
                    let _ = e.to_string();
                }
            }
        }
    }
    for col in 0..=t.columns.len() {
        let _ = t.unique_names(col, "name");
    }
});
