//! Honesty of the reported sd on a family of simulated labs that no constant is tuned on
//! (`lab.rs`): RMS of error / sd per channel for position (per axis), axis angle and gain, per array
//! (fluxgate, OPM), placement error (easy 0.3 mm / 0.3°, hard 1 mm / 1° per axis), models plain or
//! placement-refined, noise known or not, model error dominating (noise 1e-5 of the responses) or
//! the noise (3e-2).
//! `cargo run --release -p coilcal --example independent_labs [SEEDS]` (`ONLY=all`: the
//! noise-dominated rows with placement-refined models too).

mod lab;

use lab::{Array, Case, Tally};

fn main() {
    let seeds: u64 = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(6);
    let only = std::env::var("ONLY").unwrap_or_default();
    println!("RMS error/sd over {seeds} labs: position | angle | gain  (ok / not ok)");
    println!("array    placement noise    model   | known noise          | noise unknown");
    for (noise, noise_name) in [(1e-5, "model"), (3e-2, "noise")] {
        for refined in [false, true] {
            if noise_name == "noise" && refined && !only.contains("all") {
                continue;
            }
            for (placement, pname) in [
                ((0.3e-3, 0.3f64.to_radians()), "easy"),
                ((1e-3, 1f64.to_radians()), "hard"),
            ] {
                for array in [Array::Fluxgate, Array::Opm] {
                    let mut t = [Tally::default(); 2];
                    for seed in 1..=seeds {
                        let case = Case {
                            seed,
                            array,
                            placement,
                            noise,
                        };
                        let m = lab::measure(&case, refined);
                        t[0].merge(&m[0]);
                        t[1].merge(&m[1]);
                    }
                    let f = |t: &Tally| {
                        let r = t.ratios();
                        format!(
                            "{:.2} | {:.2} | {:.2} ({}/{})",
                            r[0], r[1], r[2], t.n, t.not_ok
                        )
                    };
                    println!(
                        "{:8} {:9} {:8} {:7} | {} | {}",
                        format!("{array:?}"),
                        pname,
                        noise_name,
                        if refined { "refined" } else { "plain" },
                        f(&t[0]),
                        f(&t[1])
                    );
                }
            }
        }
    }
}
