//! Text → `parse_model`. Checks that nothing panics, and that every model accepted is written back
//! (`model_text`, what `write_model` writes) to text that reads back to the same model, bit for bit.
#![no_main]

use std::path::Path;

use coilcal::io::{model_text, parse_model};
use coilcal::types::ModelFile;
use libfuzzer_sys::fuzz_target;

fn bits(m: &ModelFile) -> Vec<u64> {
    m.origin
        .iter()
        .chain(m.coefficients.iter().flatten())
        .chain(&m.fit.nrmse)
        .chain(&m.fit.reference_radius)
        .chain(&m.fit.condition)
        .map(|x| x.to_bits())
        .collect()
}

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let p = Path::new("model.json");
    match parse_model(p, text) {
        Ok(m) => {
            let again =
                parse_model(p, &model_text(&m)).expect("a model read back from its own text");
            assert_eq!(again.coils, m.coils);
            assert_eq!((again.lmax, again.fit.points), (m.lmax, m.fit.points));
            assert_eq!(bits(&again), bits(&m));
        }
        Err(e) => {
            assert_eq!(e.path, p);
            let _ = e.to_string();
        }
    }
});
