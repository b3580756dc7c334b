//! The self-calibration job: the coils' fields and every channel's gain, position and orientation
//! together, from the responses of all channels to all coils and a few reference channels of known
//! geometry ([`selfcal`]).
//!
//! The steps:
//! 1. the references: rows of a calibration table whose status is `ok`, each with a finite
//!    position, a unit axis and a positive gain, in metres; references that name no channel of the
//!    responses are left out (all of them: refused), and a sensor's reference axes that look swapped
//!    (each more than 60° from its own nominal axis and within 30° of a sibling's) are refused;
//! 2. the coils: the prior model's, else every response column that is not a designed excitation;
//!    the inputs assembled as for a calibration;
//! 3. the joint fit ([`selfcal::self_calibrate`]) from the prior model (with its error estimate
//!    also information on the coefficients, where lmax is at least its degree) or the nominal
//!    geometry (a continuation from a low degree);
//! 4. a run that calibrates none of its free channels is refused: only the references have a
//!    geometry.

use std::collections::HashMap;
use std::path::Path;

use crate::calibrate::selfcal::{self, Reference, SelfCalParams, SelfCalReport, SelfStart};
use crate::calibrate::{self, CalibrateParams, Channel, ChannelResult};
use crate::model::{FitReport, Model};
use crate::types::ModelFile;
use crate::types::{CalibrationRow, ChannelInfo, Excitations, Responses};
use crate::{Refused, Result};

/// What is self-calibrated.
pub struct Input<'a> {
    /// Every channel's response to every coil (and designed excitation).
    pub responses: &'a Responses,
    /// The reference channels' rows (a calibration or a truth table).
    pub references: &'a [CalibrationRow],
    /// Where the references came from (a path), for the messages of the unit check.
    pub references_source: &'a Path,
    /// Sensors, nominal geometry (the start without a prior model), sessions, exclusions.
    pub channels: Option<&'a [ChannelInfo]>,
    /// The designed excitations' currents.
    pub excitations: Option<&'a Excitations>,
    /// A prior coil model (e.g. from a mapping) to start from.
    pub prior: Option<&'a Model>,
}

/// How the array is self-calibrated. The defaults: the degree of [`Options::degree`], channels of a
/// sensor sharing a position, three degrees of tail counted in the sd, the reference check at 7
/// sd, units checked.
#[derive(Clone, Debug)]
pub struct Options {
    /// Highest VSH degree of the estimated coil fields; `None`: [`Options::degree`]'s default.
    pub lmax: Option<usize>,
    /// Channels of one sensor fitted with a shared position.
    pub joint: bool,
    /// The single-coil and the designed responses are separate recordings: a scale per coil for
    /// the second.
    pub separate_runs: bool,
    /// Each session of the channel table beyond the first gets its own scale per coil.
    pub sessions: bool,
    /// One drift scale per recording for all coils instead of one per coil.
    pub common_drift: bool,
    /// Degrees above lmax whose fields the sd count as model error.
    pub tail_degrees: usize,
    /// The sd of every nonzero current of every designed excitation, in its units: each such
    /// current an unknown of the fit with a prior of this sd (`SelfCalParams::current_sd`).
    pub current_sd: Option<f64>,
    /// The reference check's limit in sd; `None`: not checked.
    pub reference_check: Option<f64>,
    /// Whether the references' positions must look like metres.
    pub check_units: bool,
    /// Whether a prior model that carries its error estimate is information on the coefficients
    /// (a Gaussian prior of the fit), not only the start ([`SelfCalParams::mapping_information`]).
    pub mapping_information: bool,
}

impl Default for Options {
    fn default() -> Self {
        Options {
            lmax: None,
            joint: true,
            separate_runs: false,
            sessions: false,
            common_drift: false,
            tail_degrees: 3,
            current_sd: None,
            reference_check: Some(7.0),
            check_units: true,
            mapping_information: true,
        }
    }
}

/// The degree of a self-calibration without a prior model that informs it: the paper lab's 48
/// channels carry lmax 4 alone, and converge from their CAD geometry at 3 ([`selfcal`], "What the data
/// determine, what the references fix").
pub const DEFAULT_LMAX: usize = 3;

impl Options {
    /// The degree fitted: `lmax` where given; else the prior model's degree where the model can
    /// inform the coefficients (it carries its error estimate and `mapping_information` is on),
    /// since its information enters only at a degree of at least its own (below it the mapping's
    /// coefficients are not the truncated fit's); else [`DEFAULT_LMAX`].
    pub fn degree(&self, prior: Option<&Model>) -> usize {
        match (self.lmax, prior) {
            (Some(l), _) => l,
            (None, Some(m)) if self.mapping_information && m.error.is_some() => m.lmax(),
            _ => DEFAULT_LMAX,
        }
    }
}

/// Something worth telling that did not stop the self-calibration.
#[non_exhaustive]
#[derive(Clone, Debug, PartialEq)]
pub enum Warning {
    /// Reference rows whose status is not `ok`, not used.
    ReferencesNotOk(usize),
    /// Reference channels without responses, not used.
    ReferencesWithoutResponses(Vec<String>),
    /// A note from assembling the inputs.
    Inputs(String),
    /// Sessions asked for, and every channel is in one: no drift between sessions is fitted.
    OneSession,
    /// The prior model was a start only, not information on the coefficients, and why.
    PriorStartOnly(String),
}

impl std::fmt::Display for Warning {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Warning::ReferencesNotOk(n) => write!(
                f,
                "{n} rows whose status is not `ok` are not used as references"
            ),
            Warning::ReferencesWithoutResponses(names) => write!(
                f,
                "{} reference channels have no responses and are not used: {}",
                names.len(),
                listed(names)
            ),
            Warning::Inputs(text) => f.write_str(text),
            Warning::PriorStartOnly(why) => write!(
                f,
                "the prior model informs only the start of the self-calibration, not its coefficients: {why}"
            ),
            Warning::OneSession => write!(
                f,
                "every channel is in one session (no `session` column, or one value): no drift between \
                 sessions is fitted"
            ),
        }
    }
}

/// The first six names, and "..." for more.
fn listed(names: &[String]) -> String {
    let head: Vec<&str> = names.iter().take(6).map(String::as_str).collect();
    format!(
        "{}{}",
        head.join(", "),
        if names.len() > 6 { ", ..." } else { "" }
    )
}

/// What the self-calibration gives.
pub struct Outcome {
    /// One result per channel of the responses; references at their given geometry.
    pub results: Vec<ChannelResult>,
    /// The estimated coil fields.
    pub model: Model,
    /// What the joint fit did.
    pub report: SelfCalReport,
    /// Whether each result is a reference's.
    pub is_reference: Vec<bool>,
    /// What is worth telling, in the order it was met.
    pub warnings: Vec<Warning>,
}

impl Outcome {
    /// The rows of calibration.tsv.
    pub fn rows(&self) -> Vec<CalibrationRow> {
        self.results.iter().map(CalibrationRow::from).collect()
    }

    /// model.json's record of the estimated coil fields.
    pub fn model_file(&self) -> ModelFile {
        let rep = &self.report;
        let report = FitReport {
            nrmse: rep.coil_nrmse.clone(),
            energy_share: (0..self.model.coils.len())
                .map(|c| {
                    let beta: Vec<f64> =
                        self.model.coefficients.column(c).iter().copied().collect();
                    self.model.energy_share(&beta)
                })
                .collect(),
            condition: rep.condition,
            points: rep.points,
            cv_nrmse: None,
        };
        self.model.to_file(&report)
    }
}

/// Self-calibrates the array (the module doc's steps).
pub fn run(input: &Input, options: &Options) -> Result<Outcome> {
    let prepared = prepare(input, options)?;
    let outcome = fit(input, &prepared, options)?;
    outcome.check()?;
    Ok(outcome)
}

/// Steps 1 and 2's result: what the joint fit takes.
pub struct Prepared {
    /// The coils (the prior model, or a template of the coils without coefficients).
    pub template: Model,
    /// The excitations and channels as the fits take them.
    pub assembled: calibrate::Assembled,
    /// Each channel's reference, if it is one.
    pub references: Vec<Option<Reference>>,
    /// What is worth telling so far.
    pub warnings: Vec<Warning>,
}

/// Steps 1 and 2: the references and the coils, the inputs assembled.
pub fn prepare(input: &Input, options: &Options) -> Result<Prepared> {
    if options.current_sd.is_some() && input.responses.sd.is_none() {
        return Err(Refused::CurrentSdWithoutNoise.into());
    }
    let mut warnings = Vec::new();
    let references = references(input, options, &mut warnings)?;
    let template = match input.prior {
        Some(m) => m.clone(),
        None => selfcal::coil_template(coils_of(input)?)?,
    };
    let assembled = calibrate::assemble(
        &template,
        input.responses,
        input.excitations,
        input.channels,
    )?;
    warnings.extend(assembled.warnings.iter().cloned().map(Warning::Inputs));
    check_names(&references, input.responses, &mut warnings)?;
    check_axes(&references, &assembled.channels)?;
    let refs: Vec<Option<Reference>> = assembled
        .channels
        .iter()
        .map(|c| references.get(&c.name).copied())
        .collect();
    Ok(Prepared {
        template,
        assembled,
        references: refs,
        warnings,
    })
}

/// Step 3: the joint fit (the outcome's warnings are the prepared ones and the fit's).
pub fn fit(input: &Input, prepared: &Prepared, options: &Options) -> Result<Outcome> {
    let mut warnings = prepared.warnings.clone();
    let assembled = &prepared.assembled;
    let sessions = if options.sessions {
        let names = super::calibrate::sessions(assembled, input.channels);
        calibrate::session_indices(&names).0
    } else {
        Vec::new()
    };
    if options.sessions && sessions.iter().all(|&s| s == 0) {
        warnings.push(Warning::OneSession);
    }
    let params = SelfCalParams {
        lmax: options.degree(input.prior),
        calibrate: CalibrateParams {
            joint: options.joint,
            ..Default::default()
        },
        sessions,
        separate_runs: options.separate_runs,
        common_drift: options.common_drift,
        tail_degrees: options.tail_degrees,
        current_sd: options.current_sd.map_or_else(Vec::new, |sd| {
            selfcal::designed_current_sd(&assembled.excitations, sd)
        }),
        reference_check: options.reference_check,
        mapping_information: options.mapping_information,
        ..Default::default()
    };
    let start = match input.prior {
        Some(m) => SelfStart::Prior(m),
        None => SelfStart::Nominal,
    };
    let out = selfcal::self_calibrate(
        &prepared.template.coils,
        &assembled.excitations,
        &assembled.channels,
        &prepared.references,
        start,
        &params,
    )?;
    if let Some(why) = &out.report.prior_unused {
        warnings.push(Warning::PriorStartOnly(why.clone()));
    }
    Ok(Outcome {
        results: out.results,
        model: out.model,
        report: out.report,
        is_reference: prepared.references.iter().map(Option::is_some).collect(),
        warnings,
    })
}

impl Outcome {
    /// Step 4: the refusal of a run that calibrated none of its free channels (a failed reference
    /// check leaves them `poor-fit`, one that could not run `unverified`, with sd: they count).
    pub fn check(&self) -> Result<()> {
        let calibrated = self
            .results
            .iter()
            .zip(&self.is_reference)
            .filter(|(r, reference)| !**reference && r.status.is_estimated())
            .count();
        if calibrated == 0 {
            return Err(Refused::NoFreeChannel.into());
        }
        Ok(())
    }
}

/// Step 1: the usable reference rows, by channel.
fn references(
    input: &Input,
    options: &Options,
    warnings: &mut Vec<Warning>,
) -> Result<HashMap<String, Reference>> {
    let mut out = HashMap::new();
    let mut skipped = 0;
    for (i, r) in input.references.iter().enumerate() {
        if r.status != "ok" {
            skipped += 1;
            continue;
        }
        let finite = r
            .position
            .iter()
            .chain(r.axis.iter())
            .all(|v| v.is_finite());
        let length = r.axis.norm();
        if !(finite && r.gain.is_finite() && r.gain > 0.0) || (length - 1.0).abs() > 0.1 {
            return Err(Refused::BadReference {
                channel: r.channel.clone(),
                row: i + 1,
                position: [r.position.x, r.position.y, r.position.z],
                axis_length: length,
                gain: r.gain,
            }
            .into());
        }
        out.insert(
            r.channel.clone(),
            Reference {
                position: r.position,
                axis: r.axis.normalize(),
                gain: r.gain,
            },
        );
    }
    if skipped > 0 {
        warnings.push(Warning::ReferencesNotOk(skipped));
    }
    if options.check_units {
        let points: Vec<crate::Vec3> = out.values().map(|r| r.position).collect();
        crate::io::units::check_positions(input.references_source, "reference positions", &points)?;
    }
    Ok(out)
}

/// Step 2's coils without a prior model: every response column that is not a designed excitation,
/// then the coils the excitations name.
fn coils_of(input: &Input) -> Result<Vec<String>> {
    let designed: Vec<&String> = input.excitations.iter().flat_map(|e| &e.names).collect();
    let mut coils: Vec<String> = input
        .responses
        .excitations
        .iter()
        .filter(|n| !designed.contains(n))
        .cloned()
        .collect();
    for c in input.excitations.iter().flat_map(|e| &e.coils) {
        if !coils.contains(c) {
            coils.push(c.clone());
        }
    }
    if coils.is_empty() {
        return Err(Refused::NoSingleCoil.into());
    }
    Ok(coils)
}

/// Refuses references none of which is a channel of the responses, and warns of those that are not.
fn check_names(
    references: &HashMap<String, Reference>,
    responses: &Responses,
    warnings: &mut Vec<Warning>,
) -> Result<()> {
    let mut unknown: Vec<String> = references
        .keys()
        .filter(|k| !responses.channels.contains(k))
        .cloned()
        .collect();
    if unknown.is_empty() {
        return Ok(());
    }
    unknown.sort_unstable();
    if unknown.len() == references.len() {
        return Err(Refused::NoReferenceMatches {
            references: unknown,
            examples: responses.channels.iter().take(3).cloned().collect(),
        }
        .into());
    }
    warnings.push(Warning::ReferencesWithoutResponses(unknown));
    Ok(())
}

/// Refuses reference channels whose axis is far from their own nominal axis and close to that of
/// another channel of their sensor: the axes of a sensor's reference rows swapped, which would
/// otherwise show only as a fit that cannot determine the coil fields.
fn check_axes(references: &HashMap<String, Reference>, channels: &[Channel]) -> Result<()> {
    let near = 30f64.to_radians().cos();
    let far = 60f64.to_radians().cos();
    let mut swapped: Vec<String> = Vec::new();
    for c in channels {
        let (Some(r), Some(own)) = (references.get(&c.name), c.nominal) else {
            continue;
        };
        if r.axis.dot(&own.axis) > far {
            continue;
        }
        let sibling = channels.iter().find(|o| {
            o.name != c.name
                && o.sensor == c.sensor
                && o.nominal.is_some_and(|n| r.axis.dot(&n.axis) > near)
        });
        if let Some(o) = sibling {
            swapped.push(format!("{} reads along {}'s nominal axis", c.name, o.name));
        }
    }
    if swapped.is_empty() {
        Ok(())
    } else {
        Err(Refused::SwappedReferenceAxes(swapped).into())
    }
}
