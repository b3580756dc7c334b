//! `coilcal fit-model --refine-placements`: the options, and the report of
//! [`coilcal::model::refine`] printed for the user.

use std::path::PathBuf;

use anyhow::Result;
use coilcal::jobs::fit_model::RefineOptions;
use coilcal::model::refine::{self, RefineReport};

use crate::report::table;

/// The refinement options of `fit-model`.
pub struct RefineArgs {
    /// Prior sd of a correction's translation per axis (m).
    pub prior_position: f64,
    /// Prior sd of a correction's rotation per axis (rad).
    pub prior_angle: f64,
    /// The placement held at its nominal pose, if any.
    pub reference: Option<String>,
    /// Where to write the corrections table, if anywhere.
    pub table: Option<PathBuf>,
    /// `--refine-sensor`: the prior of the reference magnetometer's element corrections.
    pub sensor: Option<refine::SensorPrior>,
    /// Where to write the element corrections (`--sensor-output`), if anywhere.
    pub sensor_table: Option<PathBuf>,
}

/// `--sensor-prior POSITION,ANGLE,GAIN`: as `--pose-prior`, then the gain sd as a fraction or in %.
pub fn parse_sensor_prior(s: &str) -> Result<refine::SensorPrior, String> {
    let bad = || {
        format!("`{s}` is not POSITION,ANGLE,GAIN with units, e.g. 1mm,1deg,1% (the gain as a fraction or in %), all > 0")
    };
    let (head, gain) = s.rsplit_once(',').ok_or_else(bad)?;
    let (position, angle) = parse_pose_prior(head).map_err(|_| bad())?;
    let gain = gain.trim();
    let gain = match gain.strip_suffix('%') {
        Some(g) => g.trim().parse::<f64>().ok().map(|x| x / 100.0),
        None => gain.parse::<f64>().ok(),
    }
    .filter(|g| g.is_finite() && *g > 0.0)
    .ok_or_else(bad)?;
    Ok(refine::SensorPrior {
        position,
        angle,
        gain,
    })
}

/// `--pose-prior POSITION,ANGLE`, each with its unit: m, mm, um (or µm); rad, mrad, deg.
pub fn parse_pose_prior(s: &str) -> Result<(f64, f64), String> {
    let bad = || {
        format!("`{s}` is not POSITION,ANGLE with units, e.g. 1mm,1deg (positions in m, mm or um; angles in rad, mrad or deg), both > 0")
    };
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    if parts.len() != 2 {
        return Err(bad());
    }
    let value = |text: &str, units: &[(&str, f64)]| -> Option<f64> {
        // Longest unit first, so that `mrad` is not read as `rad` and `mm` not as `m`.
        let mut units = units.to_vec();
        units.sort_by_key(|(u, _)| std::cmp::Reverse(u.len()));
        units.iter().find_map(|(u, f)| {
            text.strip_suffix(u)
                .and_then(|n| n.trim().parse::<f64>().ok())
                .map(|x| x * f)
        })
    };
    let position = value(
        parts[0],
        &[("m", 1.0), ("mm", 1e-3), ("um", 1e-6), ("µm", 1e-6)],
    );
    let angle = value(
        parts[1],
        &[
            ("rad", 1.0),
            ("mrad", 1e-3),
            ("deg", std::f64::consts::PI / 180.0),
        ],
    );
    match (position, angle) {
        (Some(p), Some(a)) if p.is_finite() && p > 0.0 && a.is_finite() && a > 0.0 => Ok((p, a)),
        _ => Err(bad()),
    }
}

/// The job's refinement options from the command's.
pub fn options(args: &RefineArgs) -> RefineOptions {
    RefineOptions {
        prior_position: args.prior_position,
        prior_angle: args.prior_angle,
        reference: args.reference.clone(),
        sensor: args.sensor,
    }
}

/// Prints what the placement refinement found: the fit before and after, the corrections, the
/// frame's scale and the reference magnetometer's elements; its warnings on stderr.
pub fn report(refined: &RefineReport, args: &RefineArgs) {
    let pooled = |v: &[f64]| (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt();
    crate::out!(
        "placement refinement: {} placements, prior {:.3} mm / {:.3} deg per axis, gauge {}; {} iterations{}",
        refined.corrections.len(),
        args.prior_position * 1e3,
        args.prior_angle.to_degrees(),
        match &refined.reference {
            Some(r) => format!("placement `{r}` held"),
            None => "mean correction zero".into(),
        },
        refined.iterations,
        if refined.converged { "" } else { " (not converged)" }
    );
    let cv = |x: Option<f64>| x.map_or("n/a".to_string(), |v| format!("{:.3}", v * 100.0));
    table(
        &["".into(), "before".into(), "after".into()],
        &[
            vec![
                "nRMSE % (RMS over coils)".into(),
                format!("{:.3}", pooled(&refined.nrmse_before) * 100.0),
                format!("{:.3}", pooled(&refined.nrmse_after) * 100.0),
            ],
            vec![
                "CV nRMSE % (placements held out)".into(),
                cv(refined.cv_nrmse_before),
                cv(refined.cv_nrmse_after),
            ],
        ],
    );
    crate::out!(
        "corrections: RMS {:.3} mm, {:.3} deg; largest {:.3} mm, {:.3} deg",
        refined.rms_translation * 1e3,
        refined.rms_rotation.to_degrees(),
        refined
            .corrections
            .iter()
            .map(|c| c.translation.norm())
            .fold(0.0, f64::max)
            * 1e3,
        refined
            .corrections
            .iter()
            .map(|c| c.rotation.norm())
            .fold(0.0, f64::max)
            .to_degrees()
    );
    if refined.scale_sd.is_finite() {
        crate::out!(
            "scale: the readings cannot tell a dilation of every placement, so the frame keeps the jig's \
             nominal scale; the placements' errors as the refinement finds them{} leave it uncertain by {:.3} % (sd): \
             {:.3} mm at 10 cm from the mapped placements' centre, the same dilation for every sensor \
             calibrated with this model",
            if refined.sensor.is_some() {
                " and a common offset of the probe's elements of their spread"
            } else {
                ""
            },
            refined.scale_sd * 100.0,
            refined.scale_sd * 0.1 * 1e3
        );
    }
    if let Some(sensor) = &refined.sensor {
        let rows: Vec<Vec<String>> = sensor
            .elements
            .iter()
            .map(|e| {
                vec![
                    e.element.to_string(),
                    format!("{:.3} ± {:.3}", e.offset.norm() * 1e3, e.sd_offset * 1e3),
                    format!(
                        "{:.3} ± {:.3}",
                        e.axis
                            .dot(&e.nominal_axis)
                            .clamp(-1.0, 1.0)
                            .acos()
                            .to_degrees(),
                        e.sd_tilt.to_degrees()
                    ),
                    format!("{:+.3} ± {:.3}", e.gain * 100.0, e.sd_gain * 100.0),
                ]
            })
            .collect();
        crate::out!(
            "reference magnetometer ({} elements; gauge: mean offset, common axis rotation and mean gain zero; {} of {} directions prior-dominated):",
            sensor.elements.len(),
            sensor.prior_dominated,
            sensor.identifiable
        );
        table(
            &[
                "element".into(),
                "offset mm".into(),
                "axis tilt deg".into(),
                "gain %".into(),
            ],
            &rows,
        );
    }
    for w in &refined.warnings {
        eprintln!("warning: {w}");
    }
}

#[cfg(test)]
mod tests {
    use super::{parse_pose_prior, parse_sensor_prior};

    #[test]
    fn sensor_prior_units() {
        let p = parse_sensor_prior("1mm,1deg,1%").unwrap();
        assert!((p.position - 1e-3).abs() < 1e-15 && (p.gain - 0.01).abs() < 1e-15);
        assert!((p.angle - 1f64.to_radians()).abs() < 1e-15);
        assert_eq!(parse_sensor_prior("0.5mm,2mrad,0.002").unwrap().gain, 0.002);
        for bad in [
            "1mm,1deg",
            "1mm,1deg,0",
            "1mm,1deg,-1%",
            "1mm,1deg,x",
            "1mm,1,1%",
        ] {
            assert!(parse_sensor_prior(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn pose_prior_units() {
        let (p, a) = parse_pose_prior("1mm,1deg").unwrap();
        assert!((p - 1e-3).abs() < 1e-15 && (a - 1f64.to_radians()).abs() < 1e-15);
        let (p, a) = parse_pose_prior(" 500um , 2mrad ").unwrap();
        assert!((p - 5e-4).abs() < 1e-15 && (a - 2e-3).abs() < 1e-15);
        assert_eq!(parse_pose_prior("0.002m,0.01rad").unwrap(), (0.002, 0.01));
        for bad in [
            "1,1",
            "1mm",
            "1mm,1deg,1",
            "-1mm,1deg",
            "0mm,1deg",
            "1mm,xdeg",
            "1in,1deg",
        ] {
            assert!(parse_pose_prior(bad).is_err(), "{bad}");
        }
    }
}
