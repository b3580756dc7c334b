//! Plausibility of units: files must be in SI (metres, tesla per ampere), and a table exported in
//! millimetres or nanotesla would otherwise give a calibration that looks fine and is wrong.
//!
//! The checks are deliberately coarse, made for head-sized arrays in person-sized coil sets:
//! - positions spanning more than 3 m are not metres: 3–50 look like centimetres, above 50 like
//!   millimetres;
//! - coil fields above 0.1 T/A are not tesla per ampere (a 1 A coil makes micro- to millitesla): up to
//!   1e2 look like µT/A, above like nT/A.
//!
//! Each failure names the file, the likely unit and the conversion, and is marked as made by
//! [`Check::Units`], which a front-end lets the user turn off in its own words.

use std::path::Path;

use super::FileError;
use crate::error::Check;
use crate::types::Mapping;
use crate::Vec3;

/// Largest distance between any two points (m); 0 for fewer than two.
fn spread(points: &[Vec3]) -> f64 {
    let (mut lo, mut hi) = (Vec3::repeat(f64::INFINITY), Vec3::repeat(f64::NEG_INFINITY));
    for p in points {
        lo = lo.inf(p);
        hi = hi.sup(p);
    }
    if points.len() < 2 {
        0.0
    } else {
        (hi - lo).norm()
    }
}

/// Checks that `points` read from `path` look like metres.
pub fn check_positions(path: &Path, what: &str, points: &[Vec3]) -> Result<(), FileError> {
    let s = spread(points);
    let far = points.iter().map(|p| p.norm()).fold(0.0, f64::max);
    let size = s.max(far);
    if size <= 3.0 {
        return Ok(());
    }
    let (unit, factor) = if size > 50.0 {
        ("millimetres", "1000")
    } else {
        ("centimetres", "100")
    };
    Err(FileError::new(
        path,
        format!("the {what} span {size:.4} (largest distance between them, or from the origin); coilcal files are in metres, and this looks like {unit}"),
    )
    .with_hint(format!("divide the positions by {factor} to convert them to metres"))
    .by_check(Check::Units))
}

/// Checks that a mapping's positions are metres and its fields tesla per ampere.
pub fn check_mapping(path: &Path, mapping: &Mapping) -> Result<(), FileError> {
    check_positions(path, "reading positions", &mapping.positions)?;
    let largest = mapping
        .values
        .iter()
        .flatten()
        .fold(0.0f64, |a, v| a.max(v.abs()));
    if largest > 0.1 {
        let (unit, factor) = if largest > 1e2 {
            ("nT/A", "1e-9")
        } else {
            ("µT/A", "1e-6")
        };
        return Err(FileError::new(
            path,
            format!("the coil fields reach {largest:.4e}; coilcal mappings are in tesla per ampere (a 1 A coil makes µT to mT), and these look like {unit}"),
        )
        .with_hint(format!("multiply the coil columns by {factor}"))
        .by_check(Check::Units));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mapping(scale: f64, field: f64) -> Mapping {
        Mapping {
            positions: vec![
                Vec3::new(0.1, 0.0, 0.0) * scale,
                Vec3::new(-0.1, 0.05, 0.02) * scale,
            ],
            axes: vec![Vec3::x(), Vec3::y()],
            placements: None,
            coils: vec!["c".into()],
            values: vec![vec![field], vec![-field]],
        }
    }

    #[test]
    fn metres_and_tesla_pass_millimetres_and_nanotesla_do_not() {
        let p = Path::new("mapping.tsv");
        assert!(check_mapping(p, &mapping(1.0, 2e-6)).is_ok());
        let mm = check_mapping(p, &mapping(1000.0, 2e-6))
            .unwrap_err()
            .to_string();
        assert!(
            mm.contains("millimetres")
                && mm.contains("1000")
                && mm.contains("turn the unit check off"),
            "{mm}"
        );
        let cm = check_mapping(p, &mapping(100.0, 2e-6))
            .unwrap_err()
            .to_string();
        assert!(cm.contains("centimetres"), "{cm}");
        let nt = check_mapping(p, &mapping(1.0, 2e3))
            .unwrap_err()
            .to_string();
        assert!(nt.contains("nT/A") && nt.contains("1e-9"), "{nt}");
        let ut = check_mapping(p, &mapping(1.0, 2.0))
            .unwrap_err()
            .to_string();
        assert!(ut.contains("µT/A"), "{ut}");
    }
}
