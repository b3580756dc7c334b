//! The lab presets: `paper-realistic` is a valid configuration that survives its own TOML, and its
//! larger error sources show where they should (the OPMs sit farther from their CAD, the mapping's
//! placements are farther from their nominal poses).

use std::path::Path;

use coilcal_sim::paper::{PaperConfig, PaperLab, Preset};

fn rms(v: impl Iterator<Item = f64>) -> f64 {
    let (s, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x * x, n + 1));
    (s / n as f64).sqrt()
}

#[test]
fn paper_realistic_is_valid_and_round_trips() {
    let c = PaperConfig::preset(Preset::PaperRealistic);
    c.validate().unwrap();
    assert_eq!(c, PaperConfig::paper_realistic());
    assert_eq!(PaperConfig::preset(Preset::Paper), PaperConfig::default());
    assert_ne!(c, PaperConfig::default());
    let back = PaperConfig::from_toml_str(Path::new("x.toml"), &c.to_toml_string()).unwrap();
    assert_eq!(back, c);
}

#[test]
fn paper_realistic_errors_are_larger_where_configured() {
    let paper = PaperLab::new(&PaperConfig::default()).unwrap();
    let real = PaperLab::new(&PaperConfig::paper_realistic()).unwrap();
    let cad_distance = |lab: &PaperLab| {
        rms(lab
            .opm_cad
            .iter()
            .zip(&lab.opm)
            .map(|(c, t)| (c.nominal_position.unwrap() - t.position).norm()))
    };
    // Seating (3-D RMS, all cells of a sensor together), centre shift along the pump axis and its
    // scatter add in quadrature: 2.5, 1.5 and 0.5 mm against 1, 1 and 0.3 mm. Six sensors' seating
    // draws: within 40 %.
    let expected = |c: &PaperConfig| {
        (c.opm.seat_position_error.powi(2)
            + c.opm.centre_shift.powi(2)
            + c.opm.centre_scatter.powi(2))
        .sqrt()
    };
    let (a, b) = (cad_distance(&paper), cad_distance(&real));
    assert!(b > 1.5 * a, "CAD-truth RMS {a} -> {b}");
    for (lab, got) in [(&paper, a), (&real, b)] {
        let e = expected(&lab.config);
        assert!(
            (0.6 * e..1.4 * e).contains(&got),
            "CAD-truth RMS {got}, configured {e}"
        );
    }
    // Mapping placements: 1° instead of 0.5° RMS, so the reading axes are off by about twice as much.
    let axis_error = |lab: &PaperLab| {
        rms(lab
            .mapping
            .axes
            .iter()
            .zip(&lab.mapping_truth)
            .map(|(n, t)| n.dot(&t.axis).clamp(-1.0, 1.0).acos()))
    };
    let (a, b) = (axis_error(&paper), axis_error(&real));
    assert!(b > 1.6 * a && b < 2.4 * a, "mapping axis RMS {a} -> {b}");
}

#[test]
fn hand_wound_phantom_coils_sit_off_their_cad_by_the_configured_errors() {
    let paper = PaperLab::new(&PaperConfig::default()).unwrap();
    assert_eq!(paper.phantom, paper.phantom_cad);
    let real = PaperLab::new(&PaperConfig::paper_realistic()).unwrap();
    let pos = rms(real
        .phantom
        .iter()
        .zip(&real.phantom_cad)
        .map(|(t, c)| (t.position - c.position).norm()));
    let tilt = rms(real.phantom.iter().zip(&real.phantom_cad).map(|(t, c)| {
        t.moment
            .normalize()
            .dot(&c.moment.normalize())
            .clamp(-1.0, 1.0)
            .acos()
    }));
    // The configured RMS (2.5 mm and 5°), from nine draws: within a factor of two.
    let e = real.config.phantom.position_error;
    assert!((0.5 * e..2.0 * e).contains(&pos), "{pos} against {e}");
    assert!(
        (2.5f64.to_radians()..10f64.to_radians()).contains(&tilt),
        "{tilt}"
    );
    for (t, c) in real.phantom.iter().zip(&real.phantom_cad) {
        assert_eq!(t.name, c.name);
        assert!((t.moment.norm() - c.moment.norm()).abs() < 1e-20);
    }
}

#[test]
fn cross_axis_projection_tilts_each_sessions_axis_by_the_residual_field_over_the_linewidth() {
    use coilcal::field::biot_savart::{Dipole, FieldSource};
    let mut c = PaperConfig::default();
    c.opm.residual_field = 1e-9;
    c.opm.linewidth = 10e-9;
    c.opm.cross_axis_phase_deg = 60.0;
    c.opm.noise = 0.0;
    let lab = PaperLab::new(&c).unwrap();
    let mut tilts = Vec::new();
    for k in 0..lab.opm.len() {
        let a = lab.opm[k].axis;
        let b = lab.opm[k ^ 1].axis;
        assert_eq!(lab.opm[k].sensor, lab.opm[k ^ 1].sensor);
        for session in [3, 5, 7] {
            let d = lab.opm_axis(k, session) - a;
            // Along the cell's other channel, of size |B0| / linewidth · cos 60°.
            assert!(d.cross(&b).norm() <= 1e-12 * d.norm().max(1e-30));
            tilts.push(d.norm() / 0.5 * c.opm.linewidth);
        }
        // The two channels of a cell see the same residual field in a session.
        let e = (lab.opm_axis(k ^ 1, 3) - b).norm();
        assert!((e - (lab.opm_axis(k, 3) - a).norm()).abs() < 1e-12);
        // A new session zeroes the field anew.
        assert_ne!(lab.opm_axis(k, 3), lab.opm_axis(k, 5));
    }
    // |B0| is half-normal with sd 1 nT: RMS 1 nT.
    let b0 = rms(tilts.into_iter());
    assert!((0.8e-9..1.2e-9).contains(&b0), "{b0}");
    // The phantom (session 7) reads along the session's effective axis, exactly (no noise).
    let (_, _, values) = lab.phantom();
    for (k, ch) in lab.opm.iter().enumerate() {
        let src = &lab.phantom[0];
        let field = Dipole::new(src.position, src.moment).field(&ch.position);
        let expected = ch.gain * lab.opm_axis(k, 7).dot(&field);
        assert!((values[k][0] - expected).abs() <= 1e-12 * expected.abs().max(1e-30));
    }
    // Off by default.
    let plain = PaperLab::new(&PaperConfig::default()).unwrap();
    assert_eq!(plain.opm_axis(0, 3), plain.opm[0].axis);
}

/// The fixed change since the mapping (`drive.change_since_mapping`) multiplies every coil's current
/// from the first later session on by exactly 1 + c more than without it, and leaves the mapping
/// session and every random draw as they were.
#[test]
fn change_since_mapping_is_a_fixed_common_step_after_the_mapping() {
    let mut plain = PaperConfig::default();
    plain.drive.drift_common = 0.004;
    let mut changed = plain.clone();
    changed.drive.change_since_mapping = 0.005;
    changed.validate().unwrap();
    let (a, b) = (
        PaperLab::new(&plain).unwrap(),
        PaperLab::new(&changed).unwrap(),
    );
    assert_eq!(a.session_drift(0), b.session_drift(0));
    for session in 1..=7 {
        for (x, y) in a
            .session_drift(session)
            .iter()
            .zip(b.session_drift(session))
        {
            assert!((y - x - 0.005).abs() < 1e-15, "session {session}: {x} {y}");
        }
    }
    for (x, y) in a.opm.iter().zip(&b.opm) {
        assert_eq!((x.position, x.axis, x.gain), (y.position, y.axis, y.gain));
    }
    assert_eq!(a.mapping.values, b.mapping.values);
    let mut bad = changed.clone();
    bad.drive.change_since_mapping = f64::NAN;
    assert!(bad.validate().is_err());
}
