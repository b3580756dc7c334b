//! The model job: VSH models of every coil from a reference-magnetometer mapping (Eq. 4).
//!
//! The steps:
//! 1. the mapping's units are checked (positions in metres, fields in T/A: [`crate::io::units`]);
//! 2. the degree is the one asked for, or the one with the smallest held-out error over
//!    placements ([`model::cross_validate`]);
//! 3. the coefficients are fitted by least squares ([`model::fit`]), or jointly with each
//!    placement's pose correction ([`model::refine`], [`Options::refine`]);
//! 4. a model is judged by its error away from the mapped points: the cross-validated nRMSE of
//!    every coil must be known and at most [`Options::max_model_nrmse`], else the model is refused
//!    (an over-fitted model's in-sample nRMSE is small and says nothing).

use std::path::Path;

use crate::model::refine::{self, RefineParams, RefineReport, SensorPrior};
use crate::model::{self, CvReport, FitParams, FitReport, Model};
use crate::types::Mapping;
use crate::types::ModelFile;
use crate::{vsh, Refused, Result, Vec3};

/// What is fitted.
pub struct Input<'a> {
    /// The mapping.
    pub mapping: &'a Mapping,
    /// Where it came from (a path), for the messages of the unit check.
    pub source: &'a Path,
}

/// The degree of the expansion.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Lmax {
    /// This degree (1 to [`vsh::MAX_LMAX`]).
    Fixed(usize),
    /// The degree up to this one with the smallest cross-validated error.
    Auto(usize),
}

/// How the models are fitted. The defaults: lmax 5, 10 folds, the origin at the readings' mean,
/// models up to 5 % held-out nRMSE, units checked.
#[derive(Clone, Debug)]
pub struct Options {
    /// The degree.
    pub lmax: Lmax,
    /// Cross-validation folds (whole placements held out; single readings without placements).
    pub folds: usize,
    /// The expansion origin (m); `None`: the mean of the reading positions.
    pub origin: Option<Vec3>,
    /// Models whose cross-validated nRMSE (a fraction) is above this are refused.
    pub max_model_nrmse: f64,
    /// Each placement's pose estimated jointly with the coefficients.
    pub refine: Option<RefineOptions>,
    /// Whether positions must look like metres and fields like T/A.
    pub check_units: bool,
}

impl Default for Options {
    fn default() -> Self {
        Options {
            lmax: Lmax::Fixed(5),
            folds: 10,
            origin: None,
            max_model_nrmse: 0.05,
            refine: None,
            check_units: true,
        }
    }
}

/// The options of the placement refinement ([`model::refine`]).
#[derive(Clone, Debug)]
pub struct RefineOptions {
    /// Prior sd of a correction's translation per axis (m).
    pub prior_position: f64,
    /// Prior sd of a correction's rotation per axis (rad).
    pub prior_angle: f64,
    /// The placement held at its nominal pose (the gauge); `None`: mean correction zero.
    pub reference: Option<String>,
    /// The reference magnetometer's own element corrections too, with this prior.
    pub sensor: Option<SensorPrior>,
}

impl Default for RefineOptions {
    fn default() -> Self {
        RefineOptions {
            prior_position: 1e-3,
            prior_angle: 1f64.to_radians(),
            reference: None,
            sensor: None,
        }
    }
}

/// What the fit gives.
pub struct Outcome {
    /// The model.
    pub model: Model,
    /// Its fit statistics.
    pub report: FitReport,
    /// The degree.
    pub lmax: usize,
    /// The cross-validation that chose it, with [`Lmax::Auto`].
    pub cross_validation: Option<CvReport>,
    /// The placement refinement, with [`Options::refine`].
    pub refinement: Option<RefineReport>,
    /// model.json's record (with the refinement's, when refined).
    pub file: ModelFile,
}

/// Fits the models and judges them (the module doc's steps).
///
/// # Examples
/// The paper lab's fluxgate mapping, with the degree chosen by cross-validation up to 6:
/// ```
/// use std::path::Path;
/// use coilcal::jobs::fit_model::{run, Input, Lmax, Options};
/// use coilcal_sim::paper::{PaperConfig, PaperLab};
///
/// let lab = PaperLab::new(&PaperConfig::default())?;
/// let input = Input { mapping: &lab.mapping, source: Path::new("mapping.tsv") };
/// let fitted = run(&input, &Options { lmax: Lmax::Auto(6), ..Default::default() })?;
/// assert!((2..=6).contains(&fitted.lmax));
/// assert_eq!(fitted.model.coils.len(), 17);
/// # Ok::<(), coilcal::Error>(())
/// ```
pub fn run(input: &Input, options: &Options) -> Result<Outcome> {
    let outcome = fit(input, options)?;
    judge(&outcome, options.max_model_nrmse)?;
    Ok(outcome)
}

/// Steps 1–3 (for a front-end that reports the fit before [`judge`] refuses it).
pub fn fit(input: &Input, options: &Options) -> Result<Outcome> {
    let (lmax, cross_validation) = choose_lmax(input, options)?;
    fit_at(input, options, lmax, cross_validation)
}

/// Steps 1 and 2: the units checked, and the degree (with the cross-validation that chose it).
pub fn choose_lmax(input: &Input, options: &Options) -> Result<(usize, Option<CvReport>)> {
    if options.check_units {
        crate::io::units::check_mapping(input.source, input.mapping)?;
    }
    Ok(match options.lmax {
        Lmax::Fixed(l) => {
            if !(1..=vsh::MAX_LMAX).contains(&l) {
                return Err(crate::Error::InvalidOption(format!(
                    "lmax must be a degree from 1 to {}, got {l}",
                    vsh::MAX_LMAX
                )));
            }
            (l, None)
        }
        Lmax::Auto(max) => {
            let cv = model::cross_validate(input.mapping, max, options.folds, options.origin)?;
            (cv.best, Some(cv))
        }
    })
}

/// Step 3 at degree `lmax`: the least-squares fit, or the fit with the placements refined.
pub fn fit_at(
    input: &Input,
    options: &Options,
    lmax: usize,
    cross_validation: Option<CvReport>,
) -> Result<Outcome> {
    let fitted = match &options.refine {
        None => {
            let (model, report) = model::fit(
                input.mapping,
                &FitParams {
                    lmax,
                    origin: options.origin,
                },
            )?;
            let file = model.to_file(&report);
            (model, report, None, file)
        }
        Some(r) => {
            let params = RefineParams {
                lmax,
                origin: options.origin,
                prior_position: r.prior_position,
                prior_angle: r.prior_angle,
                reference: r.reference.clone(),
                folds: options.folds,
                sensor: r.sensor,
                ..Default::default()
            };
            let (model, report, _, refined) = refine::refine(input.mapping, &params)?;
            let mut file = model.to_file(&report);
            file.fit.refinement = Some(refined.to_info(&params));
            (model, report, Some(refined), file)
        }
    };
    let (model, report, refinement, file) = fitted;
    Ok(Outcome {
        model,
        report,
        lmax,
        cross_validation,
        refinement,
        file,
    })
}

/// Step 4: the refusal of a model whose held-out error is unknown or above `max`.
pub fn judge(outcome: &Outcome, max: f64) -> Result<()> {
    let coils = &outcome.model.coils;
    match &outcome.report.cv_nrmse {
        None => Err(Refused::CannotHoldOut {
            lmax: outcome.lmax,
            coefficients: vsh::n_coeffs(outcome.lmax),
        }
        .into()),
        Some(cv) => {
            let poor = model::poor_models(coils, cv, max);
            if poor.is_empty() {
                Ok(())
            } else {
                Err(Refused::PoorHeldOut {
                    coils: poor,
                    of: coils.len(),
                    max,
                    lmax: outcome.lmax,
                }
                .into())
            }
        }
    }
}
