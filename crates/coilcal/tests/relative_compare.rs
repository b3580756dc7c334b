//! The fluxgate validation's relative comparison (`compare::compare_per_body`), the paper's metric
//! (Sec. 3.3: "the known gains and relative positions/orientations of the fluxgate channels"):
//! each placement's pose drops out, and what is left is the error of the channels' geometry within
//! the probe.

use coilcal::compare::{compare, compare_per_body, Alignment, Record};
use coilcal_sim::lab::TrueChannel;
use coilcal_sim::paper::{PaperConfig, PaperLab};

fn records(channels: &[TrueChannel]) -> Vec<Record> {
    channels.iter().map(Record::from).collect()
}

fn placement(name: &str) -> String {
    name.rsplit_once('-').map_or(name, |(p, _)| p).to_string()
}

/// The true validation channels against the nominal ones: every placement holds the same probe, so
/// every placement shows the same relative errors (the probe's own element offsets and axes), though
/// their poses are off by ~1 mm and 1° each, which an absolute comparison shows instead.
#[test]
fn every_placement_of_one_probe_shows_the_probe_s_own_relative_errors() {
    let mut config = PaperConfig::paper_realistic();
    config.fluxgate.gain_error = 0.0;
    let lab = PaperLab::new(&config).unwrap();
    let truth = records(&lab.fluxgate);
    let nominal = records(&lab.fluxgate_nominal);
    let (rel, transforms) = compare_per_body(&truth, &nominal, placement, 1.0).unwrap();
    assert_eq!(transforms.len(), config.fluxgate.validation.len());
    assert_eq!(rel.errors.len(), 18);
    assert!(rel.excluded.is_empty());
    // Per element (x, y, z), the same errors at all six placements.
    for k in 0..3 {
        let e: Vec<_> = rel.errors.iter().skip(k).step_by(3).collect();
        for other in &e[1..] {
            assert!(
                (other.position - e[0].position).abs() < 1e-9,
                "{other:?} vs {:?}",
                e[0]
            );
            assert!((other.angle.unwrap() - e[0].angle.unwrap()).abs() < 1e-9);
        }
        // Gains exact here: the nominal gain is the true one.
        assert!(e[0].gain.unwrap() < 1e-12);
    }
    // The relative errors are the element offsets' (1.5 mm RMS, 3-D) with the common part removed,
    // far below the placements' 1 mm / 1° seen without the per-placement alignment at the ±2 cm ends.
    let rms_rel = rel.position().rms;
    assert!(rms_rel > 0.2e-3 && rms_rel < 3e-3, "{rms_rel}");
    // The angles: each axis within 0.5° of nominal (fluxgate.orthogonality_deg 1.0).
    assert!(rel.angle().max < 0.5f64.to_radians(), "{:?}", rel.angle());
    let abs = compare(&truth, &nominal, Alignment::None).unwrap();
    assert!(
        abs.angle().rms > 2.0 * rel.angle().rms,
        "{:?} {:?}",
        abs.angle(),
        rel.angle()
    );
}

/// A body left with one channel cannot be aligned: its record is excluded (`unaligned`), the rest
/// are compared; a non-ok estimate keeps its status.
#[test]
fn a_body_with_one_usable_channel_is_left_out_not_an_error() {
    let lab = PaperLab::new(&PaperConfig::default()).unwrap();
    let mut est = records(&lab.fluxgate);
    est.retain(|r| !r.name.starts_with("FG1-") || r.name == "FG1-x");
    est[3].status = Some("poor-fit".into());
    let (rel, transforms) =
        compare_per_body(&est, &records(&lab.fluxgate_nominal), placement, 1.0).unwrap();
    assert_eq!(transforms.len(), 5);
    let statuses: Vec<(&str, &str)> = rel
        .errors
        .iter()
        .filter(|e| e.status != "ok")
        .map(|e| (e.name.as_str(), e.status.as_str()))
        .collect();
    assert_eq!(
        statuses,
        [("FG1-x", "unaligned"), (est[3].name.as_str(), "poor-fit")]
    );
    assert_eq!(rel.position().count, est.len() - 2);
}
