//! Honest sd on simulated labs that no constant is tuned on (`examples/independent_labs/lab.rs`:
//! random coil sets, mappings and arrays); the sweep over every case is that example.

#[path = "../examples/independent_labs/lab.rs"]
mod lab;

use lab::{Array, Case, Tally};

/// Placement-refined models on the hard labs (1 mm / 1° placement errors): the frame's pose, which
/// no reading tells, is in the sd. (Without it the angle's error / sd was 5.7–9 and the position's
/// 2.2–2.5 over 12 labs.)
#[test]
fn refined_models_sd_match_errors_on_independent_labs() {
    let mut failures = Vec::new();
    for array in [Array::Fluxgate, Array::Opm] {
        let mut t = [Tally::default(); 2];
        for seed in 1..=12 {
            let case = Case {
                seed,
                array,
                placement: (1e-3, 1f64.to_radians()),
                noise: 1e-5,
            };
            let m = lab::measure(&case, true);
            t[0].merge(&m[0]);
            t[1].merge(&m[1]);
        }
        for (k, known) in t.iter().zip(["known noise", "noise unknown"]) {
            let [pos, ang, _] = k.ratios();
            eprintln!("{array:?}, {known}: error/sd position {pos:.2}, angle {ang:.2}");
            for (what, r) in [("position", pos), ("angle", ang)] {
                if !(0.7..=1.4).contains(&r) || k.not_ok > 0 {
                    failures.push(format!(
                        "{array:?}, {known}: {what} {r:.2}, {} not ok",
                        k.not_ok
                    ));
                }
            }
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}
