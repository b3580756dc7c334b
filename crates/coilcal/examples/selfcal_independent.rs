//! Self-calibration on the family of independent simulated labs (`independent_labs/lab.rs`: random
//! coil sets, probes and OPM arrays that no constant is tuned on), beside the mapping-based
//! calibration of the same responses: RMS position, angle and gain errors of the free channels
//! against the truth, the RMS z-score of position (per axis) and angle (error / sd; 1 is honest),
//! the free channels `ok` more than 1 mm, 1° or 1 % off, and the reference check's outcome, per
//! number of reference cells (sensors, at their truth). The model is fitted from each lab's
//! mapping (lmax 5, `SCI_LMAX`) and is the self-calibration's start and information, at its degree; the
//! responses are the single coils and the l = 1, 2 designs (exact currents), noise 1e-5 of the
//! responses (the models' error dominates).
//!
//! `cargo run --release -p coilcal --example selfcal_independent [SEEDS]` (default 6 labs per row).
//! `SCI_REFS=2,3,4,6` the numbers of reference cells; `SCI_SINGLE=1` the single-coil responses only;
//! `SCI_LMAX` the mapping model's degree (5), at which the self-calibration fits; `SCI_VERBOSE=1`
//! a line per lab.

#[path = "independent_labs/lab.rs"]
mod lab;

use coilcal::calibrate::{ChannelResult, Status};
use coilcal_sim::lab::TrueChannel;
use lab::{Array, Case};

/// Sums over the free channels of one row: squared errors (position, angle, gain), squared
/// z-scores (position per axis, angle), counts.
#[derive(Default, Clone, Copy)]
struct Score {
    e2: [f64; 3],
    z2: [f64; 2],
    n: usize,
    ok: usize,
    far: usize,
}

impl Score {
    fn add(&mut self, r: &ChannelResult, t: &TrueChannel) {
        if !r.status.is_estimated() {
            return;
        }
        let d = r.position - t.position;
        let da = r.axis().dot(&t.axis).clamp(-1.0, 1.0).acos();
        let dg = r.gain() / t.gain - 1.0;
        self.e2[0] += d.norm_squared();
        self.e2[1] += da * da;
        self.e2[2] += dg * dg;
        self.z2[0] += d.norm_squared() / (3.0 * r.sd_pos * r.sd_pos);
        self.z2[1] += (da / r.sd_angle).powi(2);
        self.n += 1;
        if r.status == Status::Ok {
            self.ok += 1;
            if d.norm() > 1e-3 || da > 1f64.to_radians() || dg.abs() > 0.01 {
                self.far += 1;
            }
        }
    }

    fn line(&self, free: usize) -> String {
        let n = self.n.max(1) as f64;
        let rms = |x: f64| (x / n).sqrt();
        format!(
            "{:6.3} mm {:6.3} deg {:6.3} % | z {:5.2} {:5.2} | ok {:3}/{:3}, far {:2}",
            rms(self.e2[0]) * 1e3,
            rms(self.e2[1]).to_degrees(),
            rms(self.e2[2]) * 100.0,
            rms(self.z2[0]),
            rms(self.z2[1]),
            self.ok,
            free,
            self.far
        )
    }
}

fn main() {
    let seeds: u64 = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(6);
    let refs: Vec<usize> = std::env::var("SCI_REFS")
        .unwrap_or_else(|_| "2,3,4,6".into())
        .split(',')
        .filter_map(|s| s.trim().parse().ok())
        .collect();
    let single = std::env::var("SCI_SINGLE").is_ok_and(|v| v == "1");
    let degree: usize = std::env::var("SCI_LMAX")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(5);
    println!(
        "self-calibration on {seeds} independent OPM labs per row ({} responses); free channels' RMS errors, \
         RMS z (position per axis, angle), ok and ok beyond 1 mm/1 deg/1 %, reference check",
        if single { "single-coil" } else { "single-coil and designed" }
    );
    for (placement, pname) in [
        ((0.3e-3, 0.3f64.to_radians()), "easy"),
        ((1e-3, 1f64.to_radians()), "hard"),
    ] {
        let mut mapping = vec![Score::default(); refs.len()];
        let mut selfcal = vec![Score::default(); refs.len()];
        let mut free_n = vec![0; refs.len()];
        let mut checks = vec![(0, 0, 0); refs.len()];
        for seed in 1..=seeds {
            let case = Case {
                seed,
                array: Array::Opm,
                placement,
                noise: 1e-5,
            };
            let l = lab::lab(&case);
            let (model, _) = coilcal::model::fit(
                &l.mapping,
                &coilcal::model::FitParams {
                    lmax: degree,
                    origin: None,
                },
            )
            .expect("the mapping's model");
            for (k, &cells) in refs.iter().enumerate() {
                let (mapped, out, free) = lab::self_calibration(&case, &l, &model, cells, single);
                free_n[k] += free.len();
                for &i in &free {
                    mapping[k].add(&mapped[i], &l.truth[i]);
                }
                match out {
                    Ok(o) => {
                        if std::env::var("SCI_VERBOSE").is_ok() {
                            let mut one = Score::default();
                            let mut base = Score::default();
                            for &i in &free {
                                one.add(&o.results[i], &l.truth[i]);
                                base.add(&mapped[i], &l.truth[i]);
                            }
                            println!(
                                "  {pname} seed {seed} {cells} cells: {} coils, {} channels; informed {}, prior scale {:.2}, chi2 {:.0}, {} iterations{}; self-cal {} ; mapping {}",
                                model.coils.len(),
                                l.truth.len(),
                                o.report.informed,
                                o.report.prior_scale,
                                o.report.prior_chi2,
                                o.report.iterations,
                                if o.report.converged { "" } else { " NOT converged" },
                                one.line(free.len()),
                                base.line(free.len())
                            );
                        }
                        for &i in &free {
                            selfcal[k].add(&o.results[i], &l.truth[i]);
                        }
                        match o.report.references_consistent {
                            Some(true) => checks[k].0 += 1,
                            Some(false) => checks[k].1 += 1,
                            None => checks[k].2 += 1,
                        }
                    }
                    Err(e) => println!("  {pname} seed {seed}, {cells} reference cells: {e}"),
                }
            }
        }
        for (k, cells) in refs.iter().enumerate() {
            println!(
                "{pname:4} {cells} ref cells | mapping  {}",
                mapping[k].line(free_n[k])
            );
            println!(
                "               | self-cal {} | references agree {}, disagree {}, not judged {}",
                selfcal[k].line(free_n[k]),
                checks[k].0,
                checks[k].1,
                checks[k].2
            );
        }
    }
}
