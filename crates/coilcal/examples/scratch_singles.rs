use coilcal::calibrate::scales::ScaleParams;
use coilcal::io::Excitations;
use coilcal::model::{self, FitParams};
use coilcal::sim::acceptance::{design_excitations, position_errors, position_errors_with_scales};
use coilcal::sim::paper::{PaperConfig, PaperLab};

fn main() {
    let off = std::env::var("OFF").unwrap_or_default();
    let mut s = [0.0; 4];
    for seed in 0..3 {
        let mut config = PaperConfig::default();
        config.seed = 2022 + seed;
        if off.contains("dac") {
            config.drive.dac_bits = 0;
        }
        if off.contains("drift") {
            config.drive.drift_common = 0.0;
            config.drive.drift_per_coil = 0.0;
        }
        let lab = PaperLab::new(&config).unwrap();
        let (m, _) = model::fit(
            &lab.mapping,
            &FitParams {
                lmax: 5,
                origin: None,
            },
        )
        .unwrap();
        let exc = design_excitations(&m, &lab).unwrap();
        let full = lab.opm_responses(Some(&exc)).unwrap();
        let single = lab.opm_responses(None).unwrap();
        let none = Excitations {
            coils: exc.coils.clone(),
            names: vec![],
            currents: vec![],
        };
        let p = ScaleParams::default();
        let a = position_errors(&m, &full, &exc, &lab.opm_cad, &lab.opm).unwrap();
        let b = position_errors(&m, &single, &none, &lab.opm_cad, &lab.opm).unwrap();
        let c = position_errors_with_scales(
            &m,
            &full,
            &exc,
            &lab.opm_cad,
            &lab.opm,
            &lab.opm_sessions(),
            &p,
        )
        .unwrap()
        .0;
        let d = position_errors_with_scales(
            &m,
            &single,
            &none,
            &lab.opm_cad,
            &lab.opm,
            &lab.opm_sessions(),
            &p,
        )
        .unwrap()
        .0;
        for (k, e) in [a, b, c, d].iter().enumerate() {
            s[k] += e.aligned.powi(2);
        }
    }
    let r: Vec<String> = s
        .iter()
        .map(|x| format!("{:.3}", (x / 3.0f64).sqrt() * 1e3))
        .collect();
    println!(
        "OPM aligned RMS mm: full {} | singles {} | full+scales {} | singles+scales {}",
        r[0], r[1], r[2], r[3]
    );
}
