//! Diagnostic: the paper lab's true coil fields' VSH spectrum about the self-calibration's origin,
//! per degree, against the geometric extrapolation of degrees 2..=lmax that the truncation term
//! of `calibrate::selfcal` assumes. `cargo run --release -p coilcal --example selfcal_tail [SEED]`.

use coilcal::model::{self, FitParams};
use coilcal::types::Mapping;
use coilcal::vsh;
use coilcal::Vec3;
use coilcal_sim::lab;
use coilcal_sim::paper::{PaperConfig, PaperLab};
use rand::Rng;

fn main() {
    let seed: u64 = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(2022);
    let lab = PaperLab::new(&PaperConfig {
        seed,
        ..Default::default()
    })
    .unwrap();
    let (mapped, _) = model::fit(
        &lab.mapping,
        &FitParams {
            lmax: 5,
            origin: None,
        },
    )
    .unwrap();
    let o = mapped.origin;
    let radius = lab
        .opm
        .iter()
        .map(|c| (c.position - o).norm())
        .fold(0.0, f64::max);
    let lx = 10;
    // Dense true fields in the ball of the array's radius.
    let mut rng = lab::rng(1);
    let mut positions = Vec::new();
    let mut axes = Vec::new();
    while positions.len() < 3 * 1500 {
        let p = Vec3::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        );
        if p.norm() > 1.0 {
            continue;
        }
        for a in 0..3 {
            positions.push(o + p * radius);
            axes.push(Vec3::ith(a, 1.0));
        }
    }
    let values: Vec<Vec<f64>> = positions
        .iter()
        .zip(&axes)
        .map(|(p, a)| {
            (0..lab.coils.names.len())
                .map(|c| a.dot(&lab.coils.field(c, p)))
                .collect()
        })
        .collect();
    let mapping = Mapping {
        positions,
        axes,
        placements: None,
        coils: lab.coils.names.clone(),
        values,
    };
    let (truth, rep) = model::fit(
        &mapping,
        &FitParams {
            lmax: lx,
            origin: Some(o),
        },
    )
    .unwrap();
    println!(
        "origin {o:?}, array radius {:.1} mm, fit lmax {lx} nRMSE {:?}",
        radius * 1e3,
        rep.nrmse
            .iter()
            .map(|x| format!("{x:.1e}"))
            .collect::<Vec<_>>()
    );
    let lmax = std::env::var("LMAX")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(4usize);
    println!("per coil: v_l = mean_m (x_lm R^(l-1))^2 relative to v_lmax (lmax {lmax}); extrapolated q^(l-lmax)");
    for (j, name) in truth.coils.iter().enumerate() {
        let mut v = vec![0.0; lx + 1];
        for k in 0..vsh::n_coeffs(lx) {
            let l = vsh::degree_order(k).0;
            v[l] += (truth.coefficients[(k, j)] * radius.powi(l as i32 - 1)).powi(2)
                / (2 * l + 1) as f64;
        }
        let pts: Vec<(f64, f64)> = (2..=lmax).map(|l| (l as f64, v[l].ln())).collect();
        let mx = pts.iter().map(|p| p.0).sum::<f64>() / pts.len() as f64;
        let my = pts.iter().map(|p| p.1).sum::<f64>() / pts.len() as f64;
        let sxy: f64 = pts.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
        let sxx: f64 = pts.iter().map(|p| (p.0 - mx).powi(2)).sum();
        let q = (sxy / sxx).min(0.0).exp();
        let row: Vec<String> = (1..=lx)
            .map(|l| format!("{:.1e}", v[l] / v[lmax]))
            .collect();
        let ext: Vec<String> = (lmax + 1..=lmax + 3)
            .map(|l| format!("{:.1e}", q.powi((l - lmax) as i32)))
            .collect();
        println!(
            "{name:>6}: true {}  | extrap {}",
            row.join(" "),
            ext.join(" ")
        );
    }
    if let Ok(path) = std::env::var("ORACLE_OUT") {
        let mut text = String::new();
        for (j, name) in truth.coils.iter().enumerate() {
            for k in 0..vsh::n_coeffs(lx) {
                text += &format!("{name} {k} {:e}\n", truth.coefficients[(k, j)]);
            }
        }
        std::fs::write(path, text).unwrap();
    }
    // m-structure of degree lmax+1 vs lmax for the first few coils.
    for j in 0..truth.coils.len().min(4) {
        for l in [lmax, lmax + 1] {
            let row: Vec<String> = (0..vsh::n_coeffs(lx))
                .filter(|&k| vsh::degree_order(k).0 == l)
                .map(|k| {
                    format!(
                        "{:+.1e}",
                        truth.coefficients[(k, j)] * radius.powi(l as i32 - 1)
                    )
                })
                .collect();
            println!("{} l={l}: {}", truth.coils[j], row.join(" "));
        }
    }
}
