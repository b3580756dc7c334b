//! The design job: the accuracy every channel would reach (its Cramér–Rao bound) with a coil
//! model, a drive and a noise level, before anything is measured ([`crate::design`]).
//!
//! The steps:
//! 1. the channels: the given geometry, or a grid over the mapped ball (a VSH model only);
//! 2. the drives: each single coil scaled to peak at [`Options::peak`] over the given points (the
//!    mapped points, else a VSH model's bounding sphere, else the channels' positions), then the
//!    designed excitations at their currents as given;
//! 3. every channel's bound and identifiability ([`design::predict`]);
//! 4. with candidates (coils of another model, or the pure VSH components), the ranking of each
//!    added alone by how much it lowers the worst bound ([`design::suggest`]; VSH models only).

use crate::calibrate::Excitation;
use crate::design::{self, Candidate, DesignChannel, Prediction, Suggestion};
use crate::field::CoilField;
use crate::model::Model;
use crate::types::Excitations;
use crate::{Refused, Result, Vec3};

/// Where the channels are.
pub enum Channels {
    /// This geometry.
    Given(Vec<DesignChannel>),
    /// A cubic grid of this step (m) over the mapped ball, three axes per point.
    Grid(f64),
}

/// What the candidates of the ranking are.
pub enum Candidates<'a> {
    /// No ranking.
    None,
    /// The pure VSH components.
    Components,
    /// The coils of another model.
    Coils(&'a Model),
}

/// What is designed for.
pub struct Input<'a> {
    /// The coils' fields.
    pub model: &'a dyn CoilField,
    /// The channels.
    pub channels: Channels,
    /// Designed excitations to add, at their currents as given.
    pub excitations: Option<&'a Excitations>,
    /// Where a single coil's peak is taken; `None`: a VSH model's bounding sphere, or the channels'
    /// positions for a geometric model.
    pub peak_points: Option<&'a [Vec3]>,
    /// The candidates to rank.
    pub candidates: Candidates<'a>,
}

/// The drive and the noise: a lab's own, so no defaults.
#[derive(Clone, Debug)]
pub struct Options {
    /// Each single coil's peak field over the peak points (T).
    pub peak: f64,
    /// White noise on every response (T, one sigma).
    pub noise: f64,
}

/// Where the peak was taken, for a report.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PeakPoints {
    /// The points given (the mapped points).
    Given,
    /// The sphere bounding a VSH model's mapping.
    Sphere,
    /// The channels' positions.
    Channels,
}

/// What the design gives.
pub struct Outcome {
    /// The channels predicted for.
    pub channels: Vec<DesignChannel>,
    /// One prediction per channel.
    pub predictions: Vec<Prediction>,
    /// The single coils' currents (A) that make the peak.
    pub currents: Vec<f64>,
    /// The designed excitations added.
    pub designed: usize,
    /// Where the peak was taken.
    pub peak_points: PeakPoints,
    /// The ranking of the candidates, best first.
    pub suggestions: Option<Vec<Suggestion>>,
}

/// The checks [`run`] makes first, for a front-end that wants them before it reads the rest of its
/// inputs: a geometric model where VSH coefficients are needed (`grid`: channels on a grid over the
/// mapped ball; `ranked`: candidates to rank) is refused.
pub fn check(model: &dyn CoilField, grid: bool, ranked: bool) -> Result<()> {
    if model.vsh().is_none() && (grid || ranked) {
        return Err(Refused::NeedsVsh.into());
    }
    Ok(())
}

/// Predicts every channel's accuracy (the module doc's steps).
pub fn run(input: &Input, options: &Options) -> Result<Outcome> {
    let model = input.model;
    let vsh = model.vsh();
    check(
        model,
        matches!(input.channels, Channels::Grid(_)),
        !matches!(input.candidates, Candidates::None),
    )?;
    let channels = match &input.channels {
        Channels::Given(c) => c.clone(),
        Channels::Grid(step) => design::grid_channels(vsh.expect("checked above"), *step)?,
    };
    let (points, peak_points) = match (input.peak_points, vsh) {
        (Some(p), _) => (p.to_vec(), PeakPoints::Given),
        (None, Some(m)) => (
            crate::currents::sphere_points(&m.origin, m.reference_radius, 2000),
            PeakPoints::Sphere,
        ),
        (None, None) => (
            channels.iter().map(|c| c.position).collect(),
            PeakPoints::Channels,
        ),
    };
    if !(options.peak > 0.0 && options.peak.is_finite()) {
        return Err(Refused::PeakNotPositive {
            given: options.peak,
        }
        .into());
    }
    let (mut excitations, currents) = design::peak_drives(model, &points, options.peak)?;
    let single = excitations.len();
    if let Some(exc) = input.excitations {
        excitations.extend(designed(model, exc)?);
    }
    let candidates: Option<Vec<Candidate>> = match input.candidates {
        Candidates::None => None,
        Candidates::Components => Some(design::component_candidates(
            vsh.expect("checked above"),
            &points,
            options.peak,
        )),
        Candidates::Coils(other) => Some(design::coil_candidates(
            vsh.expect("checked above"),
            other,
            &points,
            options.peak,
        )?),
    };
    if !(options.noise > 0.0 && options.noise.is_finite()) {
        return Err(Refused::NoiseNotPositive {
            given: options.noise,
        }
        .into());
    }
    let predictions = design::predict(model, &excitations, &channels, options.noise)?;
    let suggestions = candidates
        .map(|c| {
            design::suggest(
                vsh.expect("checked above"),
                &excitations,
                &channels,
                options.noise,
                &c,
            )
        })
        .transpose()?;
    Ok(Outcome {
        channels,
        predictions,
        currents,
        designed: excitations.len() - single,
        peak_points,
        suggestions,
    })
}

/// The designed excitations at their currents as given; a coil the model lacks is refused.
fn designed(model: &dyn CoilField, exc: &Excitations) -> Result<Vec<Excitation>> {
    let mut index = Vec::new();
    for coil in &exc.coils {
        match model.coils().iter().position(|c| c == coil) {
            Some(i) => index.push(i),
            None => {
                return Err(Refused::UnknownCoil {
                    coil: coil.clone(),
                    coils: model.coils().to_vec(),
                }
                .into())
            }
        }
    }
    Ok(exc
        .names
        .iter()
        .zip(&exc.currents)
        .map(|(name, row)| {
            let mut currents = vec![0.0; model.coils().len()];
            for (j, &i) in index.iter().enumerate() {
                currents[i] += row[j];
            }
            Excitation::from_currents(model, name, &currents)
        })
        .collect())
}
