//! The paper's simulated lab (`sim::paper`): configuration round trips and errors, counts, physics of
//! the shielded coil fields, the DAC, the Eq. 7 design, and the whole pipeline (coil models →
//! currents → calibration → phantom localization) against the simulator's truth.

use std::path::Path;

use coilcal::calibrate::{self, CalibrateParams, ChannelResult, Status};
use coilcal::currents::{self, CurrentsParams};
use coilcal::dipole::{self, DipoleParams, SearchRegion, SensorChannel};
use coilcal::error::Location;
use coilcal::field::biot_savart::FieldSource;
use coilcal::io;
use coilcal::model::{self, FitParams, Model};
use coilcal::types::{ChannelInfo, Excitations, Responses};
use coilcal::{Mat3, Vec3};
use coilcal_sim::lab::TrueChannel;
use coilcal_sim::paper::{PaperConfig, PaperLab, ValidationPlacement};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn config(seed: u64) -> PaperConfig {
    PaperConfig {
        seed,
        ..Default::default()
    }
}

fn lab(seed: u64) -> PaperLab {
    PaperLab::new(&config(seed)).expect("the default configuration is valid")
}

fn fit_model(lab: &PaperLab) -> (Model, Vec<f64>) {
    let (model, report) = model::fit(
        &lab.mapping,
        &FitParams {
            lmax: 5,
            origin: None,
        },
    )
    .expect("the mapping determines an lmax 5 model");
    (model, report.nrmse)
}

/// The Eq. 7 designs of the 3 homogeneous and 5 gradient fields at `peak` over the mapped volume,
/// and their purities.
fn design(model: &Model, lab: &PaperLab, peak: f64) -> (Excitations, Vec<f64>) {
    let report = currents::design(
        model,
        &lab.mapping.positions,
        &CurrentsParams {
            components: currents::parse_components("l1,l2", model.lmax()).unwrap(),
            peak,
            max_current: None,
        },
    )
    .expect("the coils make every l <= 2 component");
    let exc = report.excitations(&model.coils, 1.0);
    (exc, report.designs.iter().map(|d| d.purity).collect())
}

fn calibrate_channels(
    model: &Model,
    responses: &Responses,
    exc: &Excitations,
    info: &[ChannelInfo],
) -> Vec<ChannelResult> {
    let a = calibrate::assemble(model, responses, Some(exc), Some(info)).unwrap();
    calibrate::calibrate(
        model,
        &a.excitations,
        &a.channels,
        &CalibrateParams::default(),
    )
}

/// Per channel (position error m, angle error rad, relative gain error).
fn errors(results: &[ChannelResult], truth: &[TrueChannel]) -> Vec<(f64, f64, f64)> {
    results
        .iter()
        .zip(truth)
        .map(|(r, t)| {
            assert_eq!(r.channel, t.name);
            assert_eq!(r.status, Status::Ok, "{}: {:?}", r.channel, r.message);
            (
                (r.position - t.position).norm(),
                r.axis().dot(&t.axis).clamp(-1.0, 1.0).acos(),
                (r.gain() - t.gain).abs() / t.gain,
            )
        })
        .collect()
}

fn rms(v: impl Iterator<Item = f64>) -> f64 {
    let (s, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x * x, n + 1));
    (s / n as f64).sqrt()
}

/// What the pipeline reaches on one lab.
#[derive(Debug)]
struct Summary {
    nrmse_max: f64,
    purity: Vec<f64>,
    /// Fluxgate RMS errors: m, rad, relative.
    fluxgate: (f64, f64, f64),
    /// OPM RMS errors: m, rad, relative.
    opm: (f64, f64, f64),
    /// RMS distance of the CAD cell centres from the true magnetic centres (m).
    cad: f64,
    /// Per phantom dipole, the localization error with the true OPM geometry (m).
    phantom: Vec<f64>,
}

fn rms3(e: &[(f64, f64, f64)]) -> (f64, f64, f64) {
    (
        rms(e.iter().map(|x| x.0)),
        rms(e.iter().map(|x| x.1)),
        rms(e.iter().map(|x| x.2)),
    )
}

/// The paper's pipeline: fit-model (lmax 5) → Eq. 7 currents (12.5 nT) → calibrate the fluxgate
/// and the OPMs (joint sensors) → localize the phantom with the true OPM geometry.
fn pipeline(lab: &PaperLab) -> Summary {
    let (model, nrmse) = fit_model(lab);
    let (exc, purity) = design(&model, lab, 12.5e-9);
    let fg = lab.fluxgate_responses(Some(&exc)).unwrap();
    let res = calibrate_channels(
        &model,
        &fg,
        &exc,
        &coilcal_sim::lab::sensor_infos(&lab.fluxgate),
    );
    let fluxgate = rms3(&errors(&res, &lab.fluxgate));
    let opm = lab.opm_responses(Some(&exc)).unwrap();
    let res = calibrate_channels(&model, &opm, &exc, &lab.opm_cad);
    let opm = rms3(&errors(&res, &lab.opm));
    let cad = rms(lab
        .opm_cad
        .iter()
        .zip(&lab.opm)
        .map(|(c, t)| (c.nominal_position.unwrap() - t.position).norm()));
    let (_, _, values) = lab.phantom();
    let chans: Vec<SensorChannel> = lab
        .opm
        .iter()
        .map(|c| SensorChannel::new(c.position, c.axis, c.gain))
        .collect();
    // The grid covers the head below the array (as a head-model grid would).
    let c = Vec3::from(lab.config.array.centre);
    let params = DipoleParams {
        region: SearchRegion::Box {
            min: c - Vec3::new(0.07, 0.09, 0.07),
            max: c + Vec3::new(0.07, -0.01, 0.07),
        },
        ..Default::default()
    };
    let phantom = lab
        .phantom
        .iter()
        .enumerate()
        .map(|(s, src)| {
            let y: Vec<f64> = values.iter().map(|v| v[s]).collect();
            let fit = dipole::localize(&chans, &y, &params).unwrap();
            (fit.position - src.position).norm()
        })
        .collect();
    Summary {
        nrmse_max: nrmse.iter().copied().fold(0.0, f64::max),
        purity,
        fluxgate,
        opm,
        cad,
        phantom,
    }
}

fn print(seed: u64, s: &Summary) {
    println!(
        "seed {seed}: nRMSE max {:.2} %, purity min {:.4}; fluxgate RMS {:.2} mm, {:.3}°, {:.2} %; \
         OPM RMS {:.2} mm, {:.2}°, {:.2} % (CAD {:.2} mm); phantom max {:.4} mm",
        100.0 * s.nrmse_max,
        s.purity.iter().copied().fold(1.0, f64::min),
        1e3 * s.fluxgate.0,
        s.fluxgate.1.to_degrees(),
        100.0 * s.fluxgate.2,
        1e3 * s.opm.0,
        s.opm.1.to_degrees(),
        100.0 * s.opm.2,
        1e3 * s.cad,
        1e3 * s.phantom.iter().copied().fold(0.0, f64::max)
    );
}

// ------------------------------------------------------------------------------------------ config

#[test]
fn config_round_trips_through_toml() {
    let default = PaperConfig::default();
    let text = default.to_toml_string();
    let back = PaperConfig::from_toml_str(Path::new("config.toml"), &text).unwrap();
    assert_eq!(back, default);
    // A changed configuration, through a file.
    let mut changed = config(7);
    changed.coils.broken = vec!["coil03".into(), "coil12".into()];
    changed.shield.relative_permeability = 1.0;
    changed.fluxgate.validation = vec![ValidationPlacement {
        slot: 6,
        depth: 0.004,
        roll_deg: 33.0,
    }];
    changed.phantom.elevation_deg = 20.0;
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("lab.toml");
    std::fs::write(&path, changed.to_toml_string()).unwrap();
    let back = PaperConfig::from_toml_file(&path).unwrap();
    assert_eq!(back, changed);
    assert_ne!(back, default);
    // Missing keys take the defaults.
    let partial =
        PaperConfig::from_toml_str(Path::new("p.toml"), "seed = 5\n[opm]\nnoise = 1e-14\n")
            .unwrap();
    assert_eq!(partial.seed, 5);
    assert_eq!(partial.opm.noise, 1e-14);
    assert_eq!(partial.shield, default.shield);
    assert_eq!(partial.opm.gain, default.opm.gain);
}

fn cell(e: &coilcal::error::FileError) -> (usize, usize) {
    match &e.location {
        Some(Location::Cell { line, column, .. }) => (*line, *column),
        other => panic!("expected a line and column, got {other:?} in `{e}`"),
    }
}

#[test]
fn bad_keys_and_values_are_reported_with_line_and_column() {
    let p = Path::new("lab.toml");
    // An unknown key on line 3.
    let e = PaperConfig::from_toml_str(p, "seed = 1\n[shield]\nraduis = 0.3\n").unwrap_err();
    assert_eq!(cell(&e), (3, 1), "{e}");
    assert!(e.to_string().contains("raduis"), "{e}");
    assert!(e.to_string().starts_with("lab.toml:3:1"), "{e}");
    // An ill-typed value on line 2, column 10.
    let e = PaperConfig::from_toml_str(p, "[shield]\nradius = \"big\"\n").unwrap_err();
    assert_eq!(cell(&e), (2, 10), "{e}");
    // An unknown table.
    let e = PaperConfig::from_toml_str(p, "seed = 1\n\n[sheild]\n").unwrap_err();
    assert_eq!(cell(&e).0, 3, "{e}");
    // Well-formed but out of range: named by key, through the file reader.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bad.toml");
    std::fs::write(&path, "[shield]\nrelative_permeability = 0.5\n").unwrap();
    let e = PaperConfig::from_toml_file(&path).unwrap_err();
    assert!(
        e.to_string().contains("shield.relative_permeability"),
        "{e}"
    );
    let mut c = PaperConfig::default();
    c.coils.broken = vec!["coil99".into()];
    assert!(PaperLab::new(&c).is_err());
    let mut c = PaperConfig::default();
    c.array.empty_slots = vec![2, 2];
    assert!(PaperLab::new(&c).is_err());
}

/// Config values that size allocations or loops (issue 7: `arc_segments = 1e8` aborted out of memory)
/// are refused before the lab is built, at the value's line and column, with the allowed range.
#[test]
fn config_counts_that_size_allocations_are_bounded_and_placed() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("lab.toml");
    let cases = [
        (
            "[coils]\narc_segments = 100000000\n",
            "coils.arc_segments",
            (2, 16),
            "1 to 10000",
        ),
        (
            "coils.loop_sides = 2\n",
            "coils.loop_sides",
            (1, 20),
            "3 to 10000",
        ),
        (
            "# many offsets\n[fluxgate]\nmapping_offsets = 9223372036854775807\n",
            "fluxgate.mapping_offsets",
            (3, 19),
            "1 to 1000",
        ),
        (
            "[drive]\ndac_rate = 1e15\n",
            "drive.dac_rate",
            (2, 12),
            "at most 1000000",
        ),
        (
            "[coils]\nloop_z = [0.0, 1e9]\n",
            "coils.loop_z",
            (2, 10),
            "inside the shield",
        ),
        (
            "[opm]\ngain_spread = 1.5\n",
            "opm.gain_spread",
            (2, 15),
            "[0, 1)",
        ),
    ];
    for (text, key, at, range) in cases {
        std::fs::write(&path, text).unwrap();
        let e = PaperConfig::from_toml_file(&path).unwrap_err();
        assert_eq!(cell(&e), at, "{e}");
        let s = e.to_string();
        assert!(s.contains(key) && s.contains(range), "{s}");
        // The same bound holds for configurations built in code.
        let c = PaperConfig::from_toml_str(&path, text).unwrap();
        assert!(PaperLab::new(&c).is_err(), "{key}");
    }
    // Out-of-range values print as short numbers, never as 300-digit decimals.
    std::fs::write(&path, "[shield]\nradius = -1e300\n").unwrap();
    let e = PaperConfig::from_toml_file(&path).unwrap_err().to_string();
    assert!(e.contains("-1e300") && e.len() < 300, "{e}");
}

// ------------------------------------------------------------------------------------------ counts

#[test]
fn the_lab_has_the_papers_counts() {
    let lab = lab(1);
    assert_eq!(lab.coils.names.len(), 17);
    assert!(!lab.coils.names.contains(&"coil07".to_string()));
    assert_eq!(lab.coils.names[0], "coil01");
    assert_eq!(lab.coils.names[16], "coil18");
    assert_eq!(lab.mapping.coils, lab.coils.names);
    assert_eq!(lab.mapping.positions.len(), 324);
    assert_eq!(lab.mapping.values.len(), 324);
    let placements = lab.mapping.placements.as_ref().unwrap();
    let distinct: std::collections::BTreeSet<_> = placements.iter().collect();
    assert_eq!(distinct.len(), 108);
    assert_eq!(lab.opm.len(), 48);
    assert_eq!(lab.opm_cad.len(), 48);
    let sensors: std::collections::BTreeSet<_> = lab.opm.iter().map(|c| &c.sensor).collect();
    assert_eq!(sensors.len(), 24);
    for s in &sensors {
        let members: Vec<&TrueChannel> = lab.opm.iter().filter(|c| &c.sensor == *s).collect();
        assert_eq!(members.len(), 2);
        assert_eq!(members[0].position, members[1].position);
        assert!(members[0].name.ends_with("-bx") && members[1].name.ends_with("-by"));
    }
    assert_eq!(lab.opm[0].name, "S1A-bx");
    assert_eq!(lab.fluxgate.len(), 18);
    assert!(lab.fluxgate.iter().all(|c| c.name == c.sensor));
    assert_eq!(lab.phantom.len(), 9);
    assert_eq!(lab.slots.iter().filter(|s| s.sensor.is_none()).count(), 3);
    // The fluxgate channels are 2 cm apart, orthogonal within ±0.5°, gains 1e5 ± 0.1 %.
    for fg in lab.fluxgate.chunks(3) {
        for (a, b) in [(0, 1), (1, 2)] {
            let d = (fg[a].position - fg[b].position).norm();
            assert!((d - 0.02).abs() < 3e-3, "spacing {d}");
        }
        for (a, b) in [(0, 1), (0, 2), (1, 2)] {
            let off = fg[a].axis.dot(&fg[b].axis).abs().asin().to_degrees();
            assert!(off <= 0.5 + 1e-9, "non-orthogonality {off}°");
        }
        assert!(fg.iter().all(|c| (c.gain / 1e5 - 1.0).abs() <= 1e-3));
    }
    // The OPM truth differs from the CAD by about a millimetre and a few degrees.
    for (t, c) in lab.opm.iter().zip(&lab.opm_cad) {
        let d = (t.position - c.nominal_position.unwrap()).norm();
        assert!(d > 1e-4 && d < 6e-3, "{}: {d} m from CAD", t.name);
        let a = t.axis.dot(&c.nominal_axis.unwrap()).acos().to_degrees();
        assert!(a < 10.0, "{}: {a}°", t.name);
        assert!((t.gain / 2.7e9 - 1.0).abs() <= 0.1);
    }
    // Another broken coil.
    let mut c = config(1);
    c.coils.broken = vec!["coil03".into()];
    let other = PaperLab::new(&c).unwrap();
    assert!(other.coils.names.contains(&"coil07".to_string()));
    assert!(!other.coils.names.contains(&"coil03".to_string()));
    let r = other.opm_responses(None).unwrap();
    assert_eq!(r.excitations, other.coils.names);
}

// ---------------------------------------------------------------------------------------- physics

#[test]
fn shielded_coil_fields_are_curl_and_divergence_free_inside() {
    let lab = lab(3);
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let h = 2e-5;
    let mut worst = (0.0f64, 0.0f64);
    for _ in 0..20 {
        // Inside the coil form, away from the windings: ρ < 0.3 m, |z| < 0.6 m.
        let rho = 0.3 * rng.random::<f64>().sqrt();
        let phi = rng.random_range(0.0..std::f64::consts::TAU);
        let r = Vec3::new(
            rho * phi.cos(),
            rho * phi.sin(),
            rng.random_range(-0.6..0.6),
        );
        for c in 0..lab.coils.names.len() {
            let coil = &lab.coils.coils[c];
            let mut j = Mat3::zeros();
            for k in 0..3 {
                let mut d = Vec3::zeros();
                d[k] = h;
                j.set_column(
                    k,
                    &((coil.field(&(r + d)) - coil.field(&(r - d))) / (2.0 * h)),
                );
            }
            let scale = j.norm();
            assert!(scale > 0.0);
            let div = j.trace().abs() / scale;
            let curl = (j - j.transpose()).norm() / scale;
            worst = (worst.0.max(div), worst.1.max(curl));
            assert!(div < 1e-6, "coil {c} at {r:?}: |div|/|J| = {div:e}");
            assert!(curl < 1e-6, "coil {c} at {r:?}: |curl|/|J| = {curl:e}");
        }
    }
    println!(
        "worst |div B|/|J| {:.1e}, |curl B|/|J| {:.1e}",
        worst.0, worst.1
    );
    // The check sees a curl where there is one: an open segment (current not conserved).
    let seg = coilcal::field::biot_savart::Segment::new(
        Vec3::new(0.35, 0.0, -0.1),
        Vec3::new(0.35, 0.0, 0.1),
        1.0,
    );
    let r = Vec3::new(0.1, 0.05, 0.2);
    let mut j = Mat3::zeros();
    for k in 0..3 {
        let mut d = Vec3::zeros();
        d[k] = h;
        j.set_column(
            k,
            &((seg.field(&(r + d)) - seg.field(&(r - d))) / (2.0 * h)),
        );
    }
    assert!((j - j.transpose()).norm() / j.norm() > 1e-3);
    // The shield matters: the mapped fields are not the free-space Biot-Savart ones.
    let p = Vec3::from(lab.config.array.centre);
    for c in 0..lab.coils.names.len() {
        let (shielded, free) = (lab.coils.field(c, &p), lab.free_space_coils.field(c, &p));
        let change = (shielded - free).norm() / free.norm();
        assert!(
            change > 0.2,
            "coil {c}: the shield changes the field by only {change}"
        );
    }
    // Without the shield the two agree.
    let mut cfg = config(3);
    cfg.shield.relative_permeability = 1.0;
    let bare = PaperLab::new(&cfg).unwrap();
    for c in 0..bare.coils.names.len() {
        let (a, b) = (bare.coils.field(c, &p), bare.free_space_coils.field(c, &p));
        assert!((a - b).norm() <= 1e-12 * b.norm());
    }
}

#[test]
fn dac_quantizes_the_drive_currents() {
    let lab = lab(4);
    let d = &lab.config.drive;
    let lsb = 2.0 * d.dac_range / 2f64.powi(d.dac_bits as i32);
    assert_eq!(
        lab.dac(0.4 * lsb).unwrap(),
        0.0,
        "below half an LSB nothing is driven"
    );
    let big = lab.dac(0.05).unwrap();
    assert!((big - 0.05).abs() < 0.2 * lsb && big != 0.05, "{big}");
    let small = lab.dac(3.3 * lsb).unwrap();
    assert!(
        (small / (3.3 * lsb) - 1.0).abs() > 1e-4,
        "coarse at a few LSB"
    );
    assert!(lab.dac(2.0 * d.dac_range).is_err());
    let mut cfg = config(4);
    cfg.drive.dac_bits = 0;
    let ideal = PaperLab::new(&cfg).unwrap();
    assert_eq!(ideal.dac(1.234e-5).unwrap(), 1.234e-5);
}

#[test]
fn eq7_designs_are_pure_for_all_eight_components() {
    let lab = lab(5);
    let (model, nrmse) = fit_model(&lab);
    assert!(nrmse.iter().all(|e| *e < 0.02), "nRMSE {nrmse:?}");
    let (exc, purity) = design(&model, &lab, 12.5e-9);
    println!("nRMSE {nrmse:.4?}");
    for (n, p) in exc.names.iter().zip(&purity) {
        println!("{n}: purity {:.4} %", 100.0 * p);
    }
    assert_eq!(purity.len(), 8);
    assert!(purity.iter().all(|p| *p > 0.85), "{purity:?}");
}

// --------------------------------------------------------------------------------------- pipeline

#[test]
fn pipeline_reaches_the_papers_accuracy() {
    let t = std::time::Instant::now();
    let lab = lab(2022);
    let s = pipeline(&lab);
    print(2022, &s);
    println!("pipeline in {:?}", t.elapsed());
    assert!(s.purity.iter().all(|p| *p > 0.85));
    assert!(
        s.fluxgate.0 < 3e-3,
        "fluxgate position RMS {} m",
        s.fluxgate.0
    );
    assert!(
        s.fluxgate.1 < 1f64.to_radians(),
        "fluxgate angle RMS {} rad",
        s.fluxgate.1
    );
    assert!(s.fluxgate.2 < 0.03, "fluxgate gain RMS {}", s.fluxgate.2);
    assert!(
        s.opm.0 < s.cad,
        "OPM calibration {} m vs CAD {} m",
        s.opm.0,
        s.cad
    );
    assert!(
        s.phantom.iter().all(|e| *e < 5e-5),
        "phantom errors with the true geometry {:?} m",
        s.phantom
    );
}

/// The same across seeds (slow in debug builds: `cargo test --release -- --ignored`).
#[test]
#[ignore]
fn pipeline_across_seeds() {
    for seed in 1..=8 {
        let s = pipeline(&lab(seed));
        print(seed, &s);
        assert!(s.fluxgate.0 < 3e-3 && s.fluxgate.1 < 1f64.to_radians() && s.fluxgate.2 < 0.03);
        assert!(s.opm.0 < s.cad);
    }
}

// ---------------------------------------------------------------------------------- reproducibility

fn outputs(lab: &PaperLab) -> (Responses, Responses, Vec<Vec<f64>>) {
    let (model, _) = fit_model(lab);
    let (exc, _) = design(&model, lab, 12.5e-9);
    (
        lab.fluxgate_responses(Some(&exc)).unwrap(),
        lab.opm_responses(Some(&exc)).unwrap(),
        lab.phantom().2,
    )
}

#[test]
fn same_seed_same_outputs_different_seed_different() {
    let (a, b) = (lab(11), lab(11));
    assert_eq!(a.mapping, b.mapping);
    assert_eq!(outputs(&a), outputs(&b));
    let c = lab(12);
    assert_ne!(a.mapping.values, c.mapping.values);
    assert_ne!(a.opm[0].position, c.opm[0].position);
    assert_ne!(outputs(&a).2, outputs(&c).2);
    // Separate streams: changing the OPMs leaves the mapping and the fluxgate alone.
    let mut cfg = config(11);
    cfg.opm.noise = 30e-15;
    cfg.opm.axis_error_deg = 3.0;
    let d = PaperLab::new(&cfg).unwrap();
    assert_eq!(a.mapping, d.mapping);
    assert_eq!(
        a.fluxgate_responses(None).unwrap(),
        d.fluxgate_responses(None).unwrap()
    );
    assert_ne!(
        a.opm_responses(None).unwrap(),
        d.opm_responses(None).unwrap()
    );
    // Adding excitations leaves the single-coil responses unchanged.
    let (_, opm, _) = outputs(&a);
    let single = a.opm_responses(None).unwrap();
    for (row, s) in opm.values.iter().zip(&single.values) {
        assert_eq!(&row[..s.len()], &s[..]);
    }
}

#[test]
fn dataset_is_written_and_reads_back() {
    let lab = lab(6);
    let (model, _) = fit_model(&lab);
    let (exc, _) = design(&model, &lab, 12.5e-9);
    let dir = tempfile::tempdir().unwrap();
    lab.write_dataset(dir.path(), Some(&exc)).unwrap();
    let p = |n: &str| dir.path().join(n);
    assert_eq!(io::read_mapping(&p("mapping.tsv")).unwrap(), lab.mapping);
    let r = io::read_responses(&p("responses.tsv")).unwrap();
    assert_eq!(r, lab.opm_responses(Some(&exc)).unwrap());
    assert!(r.sd.is_some());
    let f = io::read_responses(&p("fluxgate_responses.tsv")).unwrap();
    assert_eq!(f.channels.len(), 18);
    assert_eq!(f.excitations.len(), 17 + 8);
    assert_eq!(io::read_channels(&p("channels.tsv")).unwrap(), lab.opm_cad);
    assert_eq!(
        io::read_channels(&p("fluxgate_channels.tsv"))
            .unwrap()
            .len(),
        18
    );
    assert_eq!(io::read_excitations(&p("excitations.tsv")).unwrap(), exc);
    let truth = io::read_calibration(&p("truth.tsv")).unwrap();
    assert_eq!(truth.len(), 48);
    assert_eq!(truth[5].position, lab.opm[5].position);
    assert_eq!(truth[5].gain, lab.opm[5].gain);
    assert_eq!(
        io::read_calibration(&p("fluxgate_truth.tsv"))
            .unwrap()
            .len(),
        18
    );
    let phantom = io::Table::read(&p("phantom.tsv")).unwrap();
    assert_eq!(phantom.rows.len(), 48);
    assert_eq!(phantom.columns.len(), 10);
    let pt = io::Table::read(&p("phantom_truth.tsv")).unwrap();
    assert_eq!(
        pt.columns,
        ["source", "x", "y", "z", "mx", "my", "mz", "gof"]
    );
    assert_eq!(pt.rows.len(), 9);
    assert_eq!(
        PaperConfig::from_toml_file(&p("config.toml")).unwrap(),
        lab.config
    );
}

/// The check of designed against single-coil responses tolerates the simulated lab's realistic
/// imperfections (0.4 % session drift, 16-bit DAC quantization, noise): no excitation is flagged,
/// for the fluxgate nor the OPMs, on three labs.
#[test]
fn session_drift_and_dac_quantization_do_not_trip_the_designed_excitation_check() {
    for seed in [1, 2, 3] {
        let lab = lab(seed);
        let (model, _) = fit_model(&lab);
        let (exc, _) = design(&model, &lab, 12.5e-9);
        let params = calibrate::RobustParams::default();
        let sets = [
            (
                lab.fluxgate_responses(Some(&exc)).unwrap(),
                coilcal_sim::lab::sensor_infos(&lab.fluxgate),
            ),
            (lab.opm_responses(Some(&exc)).unwrap(), lab.opm_cad.clone()),
        ];
        for (responses, info) in &sets {
            let a = calibrate::assemble(&model, responses, Some(&exc), Some(info)).unwrap();
            let flagged = calibrate::robust::consistency(&a.excitations, &a.channels, &params);
            assert!(
                flagged.is_empty(),
                "seed {seed}: {:?}",
                flagged.iter().map(|x| &x.1).collect::<Vec<_>>()
            );
        }
    }
}
