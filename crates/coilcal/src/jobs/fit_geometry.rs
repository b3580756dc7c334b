//! The geometry job: a geometric coil model (loops, polylines, dipoles as drawn) refined from a
//! mapping of the coils ([`crate::geometry::refine`]).
//!
//! The steps:
//! 1. the mapping's units are checked (positions in metres, fields in T/A);
//! 2. each coil's centre and normal (and its turns × area, unless held) are fitted to the readings
//!    ([`refine::refine`]); a coil the mapping determines poorly is kept as drawn, one
//!    whose residual stays far above the others' is `poor-fit` with its model error recorded;
//! 3. a run that refines no coil is refused.

use std::path::Path;

use crate::geometry::refine::{self, CoilRefinement, RefineParams, RefineStatus};
use crate::geometry::GeometricModel;
use crate::io::{CoilFitInfo, GeometryFile};
use crate::types::Mapping;
use crate::{Refused, Result};

/// What is refined.
pub struct Input<'a> {
    /// The coils as drawn.
    pub geometry: &'a GeometricModel,
    /// Reference-magnetometer readings of the coils.
    pub mapping: &'a Mapping,
    /// Where the mapping came from (a path), for the messages of the unit check.
    pub source: &'a Path,
}

/// How the coils are refined. The defaults: poses refined where the condition number is at most
/// 10⁶, turns × area fitted too, units checked.
#[derive(Clone, Debug)]
pub struct Options {
    /// A coil whose pose the mapping determines worse than this condition number is kept as drawn.
    pub max_condition: f64,
    /// Each coil's turns × area held; only its centre and normal fitted.
    pub fixed_moment: bool,
    /// Whether the mapping must look like metres and T/A.
    pub check_units: bool,
}

impl Default for Options {
    fn default() -> Self {
        Options {
            max_condition: 1e6,
            fixed_moment: false,
            check_units: true,
        }
    }
}

/// What the refinement gives.
pub struct Outcome {
    /// The refined coils.
    pub model: GeometricModel,
    /// One report per coil, in the model's order.
    pub reports: Vec<CoilRefinement>,
}

impl Outcome {
    /// Coils refined, and coils refined with a poor fit.
    pub fn counts(&self) -> (usize, usize) {
        let count = |s: RefineStatus| self.reports.iter().filter(|r| r.status == s).count();
        (count(RefineStatus::Refined), count(RefineStatus::PoorFit))
    }

    /// Step 3: a refinement that refined no coil is refused.
    pub fn check(&self) -> Result<()> {
        if self.counts() == (0, 0) {
            return Err(Refused::NothingRefined.into());
        }
        Ok(())
    }

    /// geometry.json's record: the refined coils and each one's refinement.
    pub fn file(&self) -> GeometryFile {
        GeometryFile {
            model: self.model.clone(),
            fit: self
                .reports
                .iter()
                .map(|r| CoilFitInfo {
                    coil: r.coil.clone(),
                    status: r.status.as_str().into(),
                    nrmse_before: r.nrmse_before,
                    nrmse_after: r.nrmse_after,
                })
                .collect(),
        }
    }
}

/// Refines the coils (the module doc's steps): [`refine()`], then [`Outcome::check`].
///
/// # Examples
/// A head-mounted array's 24 coils as drawn, refined from a fluxgate mapping of them as built:
/// ```
/// use std::path::Path;
/// use coilcal::jobs::fit_geometry::{run, Input, Options};
/// use coilcal_sim::halo::{HaloConfig, HaloLab};
///
/// let lab = HaloLab::new(HaloConfig::default())?;
/// let input = Input { geometry: &lab.design, mapping: &lab.mapping, source: Path::new("mapping.tsv") };
/// let out = run(&input, &Options::default())?;
/// let (refined, poor) = out.counts();
/// assert_eq!((refined, poor), (lab.design.coils.len(), 0));
/// # Ok::<(), coilcal::Error>(())
/// ```
pub fn run(input: &Input, options: &Options) -> Result<Outcome> {
    let outcome = refine(input, options)?;
    outcome.check()?;
    Ok(outcome)
}

/// Steps 1 and 2: the unit check and the refinement of every coil, with no judgement of the
/// result, for a front-end that reports the coils before [`Outcome::check`] refuses.
pub fn refine(input: &Input, options: &Options) -> Result<Outcome> {
    if options.check_units {
        crate::io::units::check_mapping(input.source, input.mapping)?;
    }
    let params = RefineParams {
        max_condition: options.max_condition,
        fit_moment: !options.fixed_moment,
        ..Default::default()
    };
    let (model, reports) = refine::refine(input.geometry, input.mapping, &params)?;
    Ok(Outcome { model, reports })
}
