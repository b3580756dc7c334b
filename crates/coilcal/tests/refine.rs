//! Placement refinement (`model::refine`) on the paper's simulated lab, whose true placements are
//! known: it moves the mapping's readings to their true poses, the models it fits calibrate the
//! fluxgate and the OPMs better, and it does no harm when the placements are exact.

use coilcal::model::refine::{self, RefineParams, SensorPrior};
use coilcal::model::{self, FitParams, Model};
use coilcal::types::Mapping;
use coilcal::{Error, Vec3};
use coilcal_sim::acceptance;
use coilcal_sim::lab::TrueChannel;
use coilcal_sim::paper::{PaperConfig, PaperLab};

/// The paper lab with placement errors of `size` mm and degrees (RMS); `clean`: no other error of
/// the mapping or the drives (no drift, ideal DAC, an exact fluxgate), so that the placements are
/// the mapping's only error.
fn lab(size: f64, clean: bool) -> PaperLab {
    let mut c = PaperConfig::default();
    c.fluxgate.placement_position_error = size * 1e-3;
    c.fluxgate.placement_angle_error_deg = size;
    if clean {
        coilcal_sim::acceptance::clean(&mut c);
    }
    PaperLab::new(&c).unwrap()
}

/// [`lab`] with every error of the mapping (placements of `size` mm and degrees, the fluxgate's own
/// element offsets, non-orthogonality and gains, noise) but ideal drives: no drift between sessions
/// and an ideal DAC. The coil currents' errors are not the models' and no calibration here states
/// them; with them, the central OPMs' `by` channels are rightly `poor-fit`
/// (`uncertainty::the_paper_lab_opm_residual_is_the_coil_currents_error_not_the_models`), and their
/// 0.2-0.3 mm position errors would hide the refinement's effect on the models.
fn lab_with_ideal_drives(size: f64) -> PaperLab {
    let mut c = PaperConfig::default();
    c.fluxgate.placement_position_error = size * 1e-3;
    c.fluxgate.placement_angle_error_deg = size;
    acceptance::without_drift(&mut c);
    acceptance::without_dac(&mut c);
    PaperLab::new(&c).unwrap()
}

fn params() -> RefineParams {
    RefineParams {
        folds: 0,
        ..Default::default()
    }
}

/// (fluxgate, OPM) relative RMS position errors with `model`; every channel calibrates `ok`. The
/// final fit is every response's (the acceptance's, measured before `FinalFit::Auto` became the
/// default: the refinement's effect on one fixed fit; `examples/final_fit_choice.rs` measures the
/// default's).
fn errors(lab: &PaperLab, model: &Model) -> (f64, f64) {
    let e = lab_errors(lab, model);
    (e.fluxgate.aligned, e.opm.aligned)
}

/// The fluxgate's and the OPMs' position errors with `model` ([`errors`]), in full.
fn lab_errors(lab: &PaperLab, model: &Model) -> acceptance::LabErrors {
    let all = coilcal::calibrate::CalibrateParams {
        final_fit: coilcal::calibrate::FinalFit::AllResponses,
        ..Default::default()
    };
    let e = acceptance::lab_errors_with(lab, model, &all).unwrap();
    for set in [&e.fluxgate, &e.opm] {
        assert!(set.not_ok.is_empty(), "not ok: {:?}", set.not_ok);
    }
    e
}

fn plain(lab: &PaperLab) -> Model {
    model::fit(
        &lab.mapping,
        &FitParams {
            lmax: 5,
            origin: None,
        },
    )
    .unwrap()
    .0
}

fn reading_errors(mapping: &Mapping, truth: &[TrueChannel]) -> (f64, f64) {
    acceptance::reading_errors(mapping, truth).unwrap()
}

#[test]
fn refinement_finds_the_true_placements_and_lowers_the_calibration_errors() {
    let lab = lab(2.0, true);
    let (refined, _, corrected, report) = refine::refine(&lab.mapping, &params()).unwrap();
    assert!(report.converged, "{:?}", report.warnings);
    assert_eq!(report.prior_dominated, 0);
    assert_eq!(report.corrections.len(), 108);
    // The corrections are of the size of the errors (2 mm, 2° RMS) ...
    assert!(
        (1.5e-3..2.5e-3).contains(&report.rms_translation),
        "{}",
        report.rms_translation
    );
    // ... and put the readings where they were: 2 mm / 1.7° before, within 0.2 mm / 0.2° after.
    let (p0, a0) = reading_errors(&lab.mapping, &lab.mapping_truth);
    let (p1, a1) = reading_errors(&corrected, &lab.mapping_truth);
    assert!(p0 > 1.5e-3 && a0 > 1.2f64.to_radians(), "{p0} {a0}");
    assert!(
        p1 < 0.1 * p0 && a1 < 0.15 * a0,
        "reading errors {:.3} mm {:.3} deg -> {:.3} mm {:.3} deg",
        p0 * 1e3,
        a0.to_degrees(),
        p1 * 1e3,
        a1.to_degrees()
    );
    // The fit at the corrected poses explains the mapping to its noise and truncation.
    let pooled = |v: &[f64]| (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt();
    assert!(pooled(&report.nrmse_after) < 0.15 * pooled(&report.nrmse_before));
    // The calibrations with the refined models: the relative position errors fall by a third
    // (fluxgate) and by half (OPM).
    let (fp, op) = errors(&lab, &plain(&lab));
    let (fr, or) = errors(&lab, &refined);
    // (Three seeds at 2 mm / 2°: 0.42 and 0.38; at 1 mm / 1°: 0.53 and 0.44; this seed's fluxgate,
    // 18 channels, gains least.)
    assert!(
        fr <= 0.7 * fp && or <= 0.5 * op,
        "fluxgate {:.3} -> {:.3} mm, OPM {:.3} -> {:.3} mm",
        fp * 1e3,
        fr * 1e3,
        op * 1e3,
        or * 1e3
    );
}

#[test]
fn refinement_does_no_harm_when_the_placements_are_exact() {
    // The paper lab with every other error of the mapping (the fluxgate's own errors, noise) but
    // exact placements, and ideal drives ([`lab_with_ideal_drives`]): the corrections stay small,
    // and what they cost the calibrations is small against the calibrations' own sd. The poses
    // take up some of the probe's own errors (0.5 mm element offsets), which the pose refinement
    // does not model: 0.18 -> 0.22 mm (fluxgate) and 0.060 -> 0.079 mm (OPM), 0.24 and 0.17 of
    // their sd (0.14 and 0.11 mm). (With the drives' DAC and drift errors the OPMs' errors were
    // 0.28 mm either way, which hid this.)
    let lab = lab_with_ideal_drives(0.0);
    let (refined, _, _, report) = refine::refine(&lab.mapping, &params()).unwrap();
    assert!(
        report.rms_translation < 0.4e-3,
        "{}",
        report.rms_translation
    );
    assert!(
        report.rms_rotation < 0.3f64.to_radians(),
        "{}",
        report.rms_rotation
    );
    let (p, r) = (lab_errors(&lab, &plain(&lab)), lab_errors(&lab, &refined));
    for (what, p, r) in [
        ("fluxgate", &p.fluxgate, &r.fluxgate),
        ("OPM", &p.opm, &r.opm),
    ] {
        eprintln!(
            "{what}: {:.3} -> {:.3} mm, sd {:.3} mm",
            p.aligned * 1e3,
            r.aligned * 1e3,
            p.sd * 1e3
        );
        assert!(
            r.aligned - p.aligned < 0.5 * p.sd,
            "{what} {:.3} -> {:.3} mm, sd {:.3} mm",
            p.aligned * 1e3,
            r.aligned * 1e3,
            p.sd * 1e3
        );
    }
}

#[test]
fn refinement_refuses_what_it_cannot_identify() {
    let lab = lab(1.0, false);
    // No placement column.
    let mut m = lab.mapping.clone();
    m.placements = None;
    assert!(matches!(
        refine::refine(&m, &params()),
        Err(Error::InvalidOption(msg)) if msg.contains("placement")
    ));
    // Every reading its own placement, 45 readings: 45 × 17 data cannot hold 17 × 35 coefficients
    // and 6 × 44 poses.
    let single = |n: usize| {
        let mut m = lab.mapping.readings(&(0..n).collect::<Vec<_>>());
        m.placements = Some((0..n).map(|k| format!("r{k}")).collect());
        m
    };
    assert!(matches!(
        refine::refine(&single(45), &params()),
        Err(Error::NotEnoughData(msg)) if msg.contains("pose parameters")
    ));
    // 90 such placements are enough data, but a single reading cannot see a rotation about its own
    // axis through its own point: one direction per placement rests on the prior, and says so.
    let (_, _, _, report) = refine::refine(&single(90), &params()).unwrap();
    assert!(report.prior_dominated >= 90, "{}", report.prior_dominated);
    assert!(report.warnings.iter().any(|w| w.contains("prior")));
    // An unknown reference placement, and a prior of zero.
    let bad = RefineParams {
        reference: Some("p999".into()),
        ..params()
    };
    assert!(matches!(
        refine::refine(&lab.mapping, &bad),
        Err(Error::InvalidOption(_))
    ));
    let bad = RefineParams {
        prior_angle: 0.0,
        ..params()
    };
    assert!(matches!(
        refine::refine(&lab.mapping, &bad),
        Err(Error::InvalidOption(_))
    ));
}

#[test]
fn a_held_reference_placement_stays_nominal_and_the_model_file_records_the_refinement() {
    let lab = lab(1.0, false);
    let p = RefineParams {
        reference: Some("p050".into()),
        folds: 4,
        ..params()
    };
    let (model, fit, _, report) = refine::refine(&lab.mapping, &p).unwrap();
    let held = report
        .corrections
        .iter()
        .find(|c| c.placement == "p050")
        .unwrap();
    assert!(held.translation.norm() < 1e-12 && held.rotation.norm() < 1e-12);
    assert!(report.cv_nrmse_before.is_some() && report.cv_nrmse_after.is_some());
    let mut file = model.to_file(&fit);
    file.fit.refinement = Some(report.to_info(&p));
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("model.json");
    coilcal::io::write_model(&path, &file).unwrap();
    let back = coilcal::io::read_model(&path).unwrap();
    assert_eq!(back.fit.refinement, file.fit.refinement);
    assert_eq!(
        back.fit.refinement.unwrap().reference.as_deref(),
        Some("p050")
    );
    // The table has one row per placement, 17 columns.
    let (header, rows) = refine::correction_table(&report.corrections);
    assert_eq!(header.len(), 17);
    assert_eq!(rows.len(), 108);
    assert!(rows.iter().all(|r| r.len() == 17));
}

/// The pairwise distances of the three readings of placement `p` (3k, 3k+1, 3k+2), the pairwise
/// angles of their axes, and the ratios of their gains (from `values` against `truth` values):
/// the probe's own geometry, which no pose or gauge changes.
fn probe_invariants(positions: &[Vec3], axes: &[Vec3], p: usize) -> [f64; 6] {
    let k = 3 * p;
    let d = |a: usize, b: usize| (positions[k + a] - positions[k + b]).norm();
    let c = |a: usize, b: usize| axes[k + a].dot(&axes[k + b]);
    [d(0, 1), d(1, 2), d(0, 2), c(0, 1), c(1, 2), c(0, 2)]
}

#[test]
fn sensor_refinement_recovers_the_fluxgate_elements_and_lowers_the_errors_further() {
    // The paper lab at 1 mm / 1°: the fluxgate's elements are 0.5 mm (RMS) off their nominal places,
    // its axes non-orthogonal within ±0.5°, its gains within ±0.1 %; ideal drives
    // ([`lab_with_ideal_drives`]).
    let lab = lab_with_ideal_drives(1.0);
    let (poses, _, by_pose, _) = refine::refine(&lab.mapping, &params()).unwrap();
    let sensor_params = RefineParams {
        sensor: Some(SensorPrior::default()),
        ..params()
    };
    let (both, _, corrected, report) = refine::refine(&lab.mapping, &sensor_params).unwrap();
    assert!(report.converged, "{:?}", report.warnings);
    let sensor = report.sensor.as_ref().unwrap();
    assert_eq!((sensor.identifiable, sensor.prior_dominated), (11, 0));
    // The readings: 0.44 mm from their true places with the poses alone, 0.07 mm with the sensor.
    let (p_pose, _) = reading_errors(&by_pose, &lab.mapping_truth);
    let (p_both, a_both) = reading_errors(&corrected, &lab.mapping_truth);
    assert!(
        p_both < 0.25 * p_pose && p_both < 0.1e-3 && a_both < 0.1f64.to_radians(),
        "readings {:.3} mm (poses alone) -> {:.3} mm, {:.3} deg",
        p_pose * 1e3,
        p_both * 1e3,
        a_both.to_degrees()
    );
    // The probe's own geometry (element distances, axis angles): within 60 µm and 0.02°, where the
    // nominal one is off by up to 0.54 mm. (The distances are the weakest part: a dilation of the
    // probe alone is seen only through the field's variation over its 4 cm.)
    let tp: Vec<Vec3> = lab.mapping_truth.iter().map(|t| t.position).collect();
    let ta: Vec<Vec3> = lab.mapping_truth.iter().map(|t| t.axis).collect();
    let truth = probe_invariants(&tp, &ta, 0);
    let est = probe_invariants(&corrected.positions, &corrected.axes, 0);
    let nominal = probe_invariants(&lab.mapping.positions, &lab.mapping.axes, 0);
    for i in 0..3 {
        assert!(
            (est[i] - truth[i]).abs() < 60e-6,
            "distance {i}: {est:?} {truth:?}"
        );
        assert!(
            (est[i + 3] - truth[i + 3]).abs() < 0.02f64.to_radians(),
            "angle {i}: {est:?} {truth:?}"
        );
    }
    assert!((0..3).any(|i| (nominal[i] - truth[i]).abs() > 0.5e-3));
    // The relative gains: the corrected readings, divided by the true relative gains, agree across
    // the elements better than the uncorrected ones.
    let spread = |v: &[f64]| {
        v.iter().cloned().fold(f64::MIN, f64::max) / v.iter().cloned().fold(f64::MAX, f64::min)
            - 1.0
    };
    let ratio = |values: &[Vec<f64>]| -> Vec<f64> {
        (0..3)
            .map(|e| lab.mapping.values[e][0] / values[e][0] / lab.mapping_truth[e].gain)
            .collect()
    };
    let (g_est, g_nominal) = (
        spread(&ratio(&corrected.values)),
        spread(&ratio(&lab.mapping.values)),
    );
    assert!(
        g_est < 0.5 * g_nominal,
        "gain spread {g_nominal} -> {g_est}"
    );
    // And the calibrations are better than with the poses alone: the fluxgate's (0.22 -> 0.13 mm
    // after rigid alignment), and the OPM array's shape (0.080 -> 0.057 mm after alignment with a
    // scale). The OPM array as a whole is dilated by 0.3 % (0.11 -> 0.14 mm after rigid
    // alignment): the frame's scale, which no reading tells ("The gauge" of `model::refine`),
    // within two of the refinement's stated scale sd (0.23 % with the probe's geometry free: the
    // placements' and the elements' spread as the refinement estimates them).
    let (p, b) = (lab_errors(&lab, &poses), lab_errors(&lab, &both));
    eprintln!(
        "fluxgate {:.3} -> {:.3} mm; OPM shape {:.3} -> {:.3} mm, dilation {:+.3} % (scale sd {:.3} %)",
        p.fluxgate.aligned * 1e3,
        b.fluxgate.aligned * 1e3,
        p.opm.similar * 1e3,
        b.opm.similar * 1e3,
        b.opm.dilation * 100.0,
        report.scale_sd * 100.0
    );
    assert!(b.fluxgate.aligned < p.fluxgate.aligned);
    assert!(b.opm.similar < p.opm.similar);
    assert!(b.opm.dilation.abs() < 2.0 * report.scale_sd);
}

#[test]
fn cross_validation_passes_a_good_fit_and_flags_an_over_fitted_one() {
    let lab = lab(1.0, false);
    let cv = |lmax: usize| {
        let p = RefineParams {
            lmax,
            folds: 4,
            sensor: Some(SensorPrior::default()),
            ..Default::default()
        };
        refine::refine(&lab.mapping, &p).unwrap().3
    };
    // lmax 5: held-out placements (their poses refitted) are predicted as well as an honest fit of
    // that size predicts, and better than by the unrefined models.
    let good = cv(5);
    let (before, after) = (good.cv_nrmse_before.unwrap(), good.cv_nrmse_after.unwrap());
    assert!(!good.over_fitted, "{:?}", good.warnings);
    assert!(after < before, "{after} {before}");
    assert!(
        after < 1.2 * good.expected_held_out(),
        "{after} {}",
        good.expected_held_out()
    );
    // lmax 10: 120 coefficients per coil from 324 readings fit the mapping better in-sample and
    // predict held-out placements worse.
    let bad = cv(10);
    let pooled = |v: &[f64]| (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt();
    assert!(pooled(&bad.nrmse_after) < pooled(&good.nrmse_after));
    assert!(bad.cv_nrmse_after.unwrap() > after);
    assert!(bad.over_fitted, "{:?}", bad.warnings);
    assert!(bad
        .warnings
        .iter()
        .any(|w| w.contains("over-fits the mapping")));
}

/// The frame's scale, which no reading can tell (`model::refine` module doc, "The gauge"):
/// [`refine::RefineReport::scale_sd`], with priors of the lab's true sizes (placement translations
/// 1 mm RMS 3-D, the fluxgate's elements 0.5 mm), is the sd of the true placements' net dilation
/// against the nominal jig over independent labs; and the refined frame is dilated by that (its
/// readings' similarity scale against the truth follows the labs' own dilation).
#[test]
fn the_frames_scale_sd_is_the_spread_of_the_placements_dilation() {
    let base = PaperConfig::default();
    let fg = &base.fluxgate;
    let rp = RefineParams {
        prior_position: fg.placement_position_error / 3f64.sqrt(),
        sensor: Some(SensorPrior {
            position: fg.element_position_error / 3f64.sqrt(),
            ..SensorPrior::default()
        }),
        ..params()
    };
    let first = PaperLab::new(&base).unwrap();
    let (_, _, corrected, report) = refine::refine(&first.mapping, &rp).unwrap();
    let sd = report.scale_sd;
    // The refined readings' dilation is the lab's own (within a tenth of a per cent).
    let own = acceptance::placement_dilation(&first.mapping, &first.mapping_truth).unwrap();
    let tru: Vec<Vec3> = first.mapping_truth.iter().map(|t| t.position).collect();
    let refined = coilcal::align::umeyama(&corrected.positions, &tru, true)
        .unwrap()
        .scale
        - 1.0;
    eprintln!(
        "scale sd {:.4} %; seed 2022 dilated {:+.4} %, its refined frame {:+.4} %",
        sd * 100.0,
        own * 100.0,
        refined * 100.0
    );
    assert!((refined - own).abs() < 1e-3, "{refined} against {own}");
    // Over independent labs (their placements and probes redrawn), RMS z about 1.
    let rms_z = rms_over_labs(&base, |lab| {
        (acceptance::placement_dilation(&lab.mapping, &lab.mapping_truth).unwrap() / sd).powi(2)
    });
    eprintln!("RMS z of {LABS} labs' dilation {rms_z:.2}");
    assert!((0.7..1.35).contains(&rms_z), "RMS z {rms_z}");
}

/// The independent labs of the frame tests: `base` with seeds 7000.. (placements and probes
/// redrawn).
const LABS: u64 = 40;

/// The root of the mean of `z2` (a squared z-score) over [`LABS`] labs.
fn rms_over_labs(base: &PaperConfig, z2: impl Fn(&PaperLab) -> f64) -> f64 {
    let sum: f64 = (0..LABS)
        .map(|k| {
            let mut c = base.clone();
            c.seed = 7000 + k;
            z2(&PaperLab::new(&c).unwrap())
        })
        .sum();
    (sum / LABS as f64).sqrt()
}

/// The frame's translation, which no reading can tell (`model::refine` module doc, "The frame's
/// pose"), with the probe's elements refined: the elements' common offset δ̄ moves every placement
/// by F_p δ̄, so the refined frame is off by the mean of F_p δ̄, the mean offset of the true reading
/// positions from the nominal ones when the placements are exact. Its sd in
/// [`refine::RefineReport::frame_sd`] (per axis, from one lab's refinement: the elements' spread as
/// it estimates it) is the sd of that offset over independent labs (their probes redrawn). Without
/// the elements' term the frame sd is the placements' posterior alone, about a tenth of it.
#[test]
fn the_frames_translation_sd_counts_the_probe_elements_common_offset() {
    let mut base = PaperConfig::default();
    base.fluxgate.placement_position_error = 0.0;
    base.fluxgate.placement_angle_error_deg = 0.0;
    let rp = RefineParams {
        sensor: Some(SensorPrior::default()),
        ..params()
    };
    let first = PaperLab::new(&base).unwrap();
    let report = refine::refine(&first.mapping, &rp).unwrap().3;
    let sd = report.frame_sd[0];
    let rms_z = rms_over_labs(&base, |lab| {
        let offset = lab
            .mapping_truth
            .iter()
            .zip(&lab.mapping.positions)
            .map(|(t, nominal)| t.position - nominal)
            .sum::<Vec3>()
            / lab.mapping.positions.len() as f64;
        offset.norm_squared() / (3.0 * sd * sd)
    });
    eprintln!(
        "frame translation sd {:.4} mm; RMS z of {LABS} labs' frame offset {rms_z:.2}",
        sd * 1e3
    );
    assert!((0.7..1.35).contains(&rms_z), "RMS z {rms_z}");
}
