//! The mapping-design job: which placements of the reference magnetometer to map, chosen greedily
//! from candidates for a D- or A-optimal VSH fit ([`mapping::choose`]).
//!
//! The candidates are given, or triaxial readings at the points of a cubic grid over a ball.

use crate::design::mapping::{self, MappingDesign, MappingParams, Placement};
use crate::Result;
use crate::Vec3;

/// The candidate placements.
pub enum Candidates {
    /// These placements.
    Given(Vec<Placement>),
    /// A triaxial reading at each point of a cubic grid of `step` (m) over the ball of `radius` (m)
    /// about `centre`.
    Grid {
        /// The ball's centre (m).
        centre: Vec3,
        /// Its radius (m).
        radius: f64,
        /// The grid's step (m).
        step: f64,
    },
}

/// What the design gives.
pub struct Outcome {
    /// The candidates.
    pub placements: Vec<Placement>,
    /// The choice among them.
    pub design: MappingDesign,
}

/// Chooses the placements.
pub fn run(candidates: Candidates, params: &MappingParams) -> Result<Outcome> {
    let placements = match candidates {
        Candidates::Given(p) => p,
        Candidates::Grid {
            centre,
            radius,
            step,
        } => mapping::triaxial_placements(&mapping::grid_points(&centre, radius, step)?),
    };
    let design = mapping::choose(&placements, params)?;
    Ok(Outcome { placements, design })
}
