//! The excitation-design job: coil currents that make chosen homogeneous and gradient fields
//! (Eq. 7), each scaled to a peak field over the mapped volume.
//!
//! The steps:
//! 1. the wanted components are read against the model's degree ([`currents::parse_components`]);
//! 2. the points where the peak is taken are the mapping's reading positions (unit-checked), given
//!    points, or 2000 points on the sphere bounding the mapped points ([`PeakPoints`]);
//! 3. each component's currents are designed and scaled ([`currents::design`]), the peak field and
//!    the current limit checked first ([`crate::Refused::PeakNotPositive`],
//!    [`crate::Refused::MaxCurrentNotPositive`]);
//! 4. designs that need more current than the limit in some coil are refused
//!    ([`crate::Refused::OverCurrent`], with the largest peak that keeps within it).

use std::path::Path;

use crate::currents::{self, CurrentsParams, CurrentsReport};
use crate::io;
use crate::model::Model;
use crate::types::Excitations;
use crate::{Result, Vec3};

/// Where the peak field is taken.
#[derive(Clone, Copy, Debug)]
pub enum PeakPoints<'a> {
    /// 2000 points on the sphere bounding the mapped points (the model's reference sphere).
    Sphere,
    /// The reading positions of this mapping.tsv.
    Mapping(&'a Path),
    /// These points (m).
    Points(&'a [Vec3]),
}

/// What is designed.
pub struct Input<'a> {
    /// The coil models.
    pub model: &'a Model,
    /// Where the peak field is taken.
    pub points: PeakPoints<'a>,
}

/// How the currents are designed. The defaults: the 3 homogeneous and 5 gradient fields, 0.5 nT,
/// no current limit, a mapping's units checked.
#[derive(Clone, Debug, PartialEq)]
pub struct Options {
    /// The wanted components: degrees `l1,l2` or pairs `1:-1,2:0`.
    pub components: String,
    /// The largest field magnitude of each excitation over the points (T).
    pub peak: f64,
    /// Designs that need more than this current in any coil (A) are refused; `None`: no limit.
    pub max_current: Option<f64>,
    /// Whether a mapping's positions must look like metres.
    pub check_units: bool,
}

impl Default for Options {
    fn default() -> Self {
        Options {
            components: "l1,l2".into(),
            peak: 0.5e-9,
            max_current: None,
            check_units: true,
        }
    }
}

/// What the design gives.
#[derive(Clone, Debug)]
pub struct Outcome {
    /// The designs and the coil set's condition.
    pub report: CurrentsReport,
    /// The designs as excitations.tsv's record.
    pub excitations: Excitations,
}

/// Step 2: the points where the peak field is taken.
///
/// # Errors
/// A mapping that cannot be read, or (with `check_units`) whose positions do not look like metres.
pub fn peak_points(model: &Model, points: PeakPoints, check_units: bool) -> Result<Vec<Vec3>> {
    Ok(match points {
        PeakPoints::Sphere => currents::sphere_points(&model.origin, model.reference_radius, 2000),
        PeakPoints::Mapping(path) => mapping_points(path, check_units)?,
        PeakPoints::Points(p) => p.to_vec(),
    })
}

/// The reading positions of a mapping.tsv, with `check_units` checked to look like metres.
///
/// # Errors
/// A mapping that cannot be read, or whose positions do not look like metres.
pub fn mapping_points(path: &Path, check_units: bool) -> Result<Vec<Vec3>> {
    let positions = io::read_mapping(path)?.positions;
    if check_units {
        io::units::check_positions(path, "reading positions", &positions)?;
    }
    Ok(positions)
}

/// Designs the excitations (the module doc's steps).
///
/// # Examples
/// The three homogeneous and five gradient fields of a 12-coil model, each peaking at 1 nT on the
/// model's reference sphere:
/// ```
/// use coilcal::jobs::currents::{run, Input, Options, PeakPoints};
///
/// let model = coilcal_sim::lab::synthetic_model(12, 2, 5)?;
/// let input = Input { model: &model, points: PeakPoints::Sphere };
/// let out = run(&input, &Options { peak: 1e-9, ..Default::default() })?;
/// assert_eq!(out.excitations.names.len(), 8);
/// assert_eq!(out.excitations.names[0], "vsh_l1_m-1");
/// assert!(out.report.designs.iter().all(|d| d.purity > 0.999));
/// # Ok::<(), coilcal::Error>(())
/// ```
///
/// # Errors
/// A refused option or design ([`crate::Refused`]), components that are not understood or above
/// the model's degree, points that cannot be read, a component the coils cannot make.
pub fn run(input: &Input, options: &Options) -> Result<Outcome> {
    let model = input.model;
    let components = currents::parse_components(&options.components, model.lmax())?;
    let points = peak_points(model, input.points, options.check_units)?;
    let report = currents::design(
        model,
        &points,
        &CurrentsParams {
            components,
            peak: options.peak,
            max_current: options.max_current,
        },
    )?;
    let excitations = report.excitations(&model.coils, 1.0);
    Ok(Outcome {
        report,
        excitations,
    })
}
