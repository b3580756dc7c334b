//! The lock-in job: each channel's response to each excitation from a raw recording.
//!
//! The steps:
//! 1. the options are checked ([`check_options`]): the correlation limit in −1 to 1 (the line
//!    frequency and the harmonics are checked by the lock-in itself);
//! 2. every excitation's window is fitted by least squares ([`lockin::lockin`]: the drive and the
//!    drives on with it, offset, drift, mains harmonics); a drive at the mains frequency or a
//!    fitted harmonic is refused ([`crate::Refused::LineCollision`]) unless
//!    [`Options::allow_line_collision`], and then it is a [`Warning`];
//! 3. with [`Options::min_correlation`], the responses whose fitted drive correlates less with
//!    the cleaned data are set to n/a (standard error and quadrature too), each a [`Warning`].
//!
//! A drive whose window runs past the end of the recording is fitted over the samples there are,
//! and said ([`Warning::PastEnd`]).

use std::fmt;

use crate::lockin::{self, AmplitudeSlope, LockinOptions, LockinResult};
use crate::num::fmt_num;
use crate::types::Recording;
use crate::{Refused, Result};

/// What is detected.
pub struct Input<'a> {
    /// The recording: samples and drive schedule.
    pub recording: &'a Recording,
}

/// How the responses are detected. The defaults: 50 Hz mains with 3 harmonics fitted, a linear
/// drift, amplitude slopes for multiplexed drives, drives at the mains refused, every response kept.
#[derive(Clone, Debug, PartialEq)]
pub struct Options {
    /// The mains frequency (Hz) fitted and removed; `None`: no mains terms.
    pub line_frequency: Option<f64>,
    /// Mains harmonics fitted (1: the fundamental only).
    pub harmonics: usize,
    /// A linear drift fitted over each window (else an offset only).
    pub slope: bool,
    /// When each drive's amplitude slope is fitted.
    pub amplitude_slope: AmplitudeSlope,
    /// Drives at the mains frequency or a fitted harmonic accepted (their responses include the
    /// mains pickup there).
    pub allow_line_collision: bool,
    /// Responses whose correlation with the drive is below this are set to n/a; `None`: all kept.
    pub min_correlation: Option<f64>,
}

impl Default for Options {
    fn default() -> Self {
        let l = LockinOptions::default();
        Options {
            line_frequency: l.line_frequency,
            harmonics: l.harmonics,
            slope: l.slope,
            amplitude_slope: l.amplitude_slope,
            allow_line_collision: l.allow_line_collision,
            min_correlation: None,
        }
    }
}

impl Options {
    /// The lock-in's own options.
    pub fn lockin(&self) -> LockinOptions {
        LockinOptions {
            line_frequency: self.line_frequency,
            harmonics: self.harmonics,
            slope: self.slope,
            allow_line_collision: self.allow_line_collision,
            amplitude_slope: self.amplitude_slope,
        }
    }
}

/// Something worth telling that did not stop the detection.
#[derive(Clone, Debug, PartialEq)]
pub enum Warning {
    /// A drive's window runs past the end of the recording: fitted over the samples there are.
    PastEnd {
        /// The excitation.
        excitation: String,
        /// Its stop (s).
        stop: f64,
        /// The recording's duration (s).
        duration: f64,
    },
    /// An excitation driven at the mains frequency or a fitted harmonic, accepted: its responses
    /// include the mains pickup there.
    LineCollision {
        /// The excitation.
        excitation: String,
        /// The mains frequencies it is at (Hz).
        at: Vec<f64>,
    },
    /// A response whose correlation with the drive is below the limit, set to n/a.
    LowCorrelation {
        /// The channel.
        channel: String,
        /// The excitation.
        excitation: String,
        /// The correlation of the zero-lag drive reference with the cleaned data.
        correlation: f64,
        /// The limit.
        min: f64,
    },
}

impl fmt::Display for Warning {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Warning::PastEnd {
                excitation,
                stop,
                duration,
            } => write!(
                f,
                "excitation {excitation} stops at {} s, after the end of the recording ({} s): fitted \
                 over the samples up to the end",
                fmt_num(*stop),
                fmt_num(*duration)
            ),
            Warning::LineCollision { excitation, at } => write!(
                f,
                "excitation {excitation} is driven at the mains frequency {} Hz (accepted): its responses \
                 include the mains pickup there",
                at.iter().map(|f| fmt_num(*f)).collect::<Vec<_>>().join(", ")
            ),
            Warning::LowCorrelation {
                channel,
                excitation,
                correlation,
                min,
            } => write!(
                f,
                "{channel} / {excitation}: correlation {correlation:.3} with the drive reference is below \
                 the limit {min}; response set to n/a"
            ),
        }
    }
}

/// What the detection gives.
#[derive(Clone, Debug)]
pub struct Outcome {
    /// The responses (with those below the correlation limit set to n/a), their quadrature,
    /// diagnostics and windows.
    pub result: LockinResult,
    /// The (channel, excitation) index pairs set to n/a for their correlation.
    pub low_correlation: Vec<(usize, usize)>,
    /// What is worth telling: windows past the end, accepted line collisions, low correlations.
    pub warnings: Vec<Warning>,
}

/// Step 1.
pub fn check_options(options: &Options) -> Result<()> {
    if let Some(c) = options.min_correlation {
        if !(-1.0..=1.0).contains(&c) {
            return Err(Refused::MinCorrelationRange { given: c }.into());
        }
    }
    Ok(())
}

/// Detects every channel's response to every excitation (the module doc's steps).
///
/// # Examples
/// The paper lab's 48 OPM channels while every coil is driven at its own frequency:
/// ```
/// use coilcal::jobs::lockin::{run, Input, Options};
/// use coilcal_sim::paper::{PaperConfig, PaperLab};
///
/// let lab = PaperLab::new(&PaperConfig::default())?;
/// let sim = lab.multiplexed_recording()?;
/// let out = run(&Input { recording: &sim.recording }, &Options::default())?;
/// let responses = &out.result.responses;
/// assert_eq!(responses.channels.len(), 48);
/// assert_eq!(responses.excitations.len(), sim.recording.excitations.len());
/// assert!(responses.sd.is_some());
/// # Ok::<(), coilcal::Error>(())
/// ```
///
/// # Errors
/// A refused option or line collision ([`Refused`]); the lock-in's own ([`lockin::lockin`]).
pub fn run(input: &Input, options: &Options) -> Result<Outcome> {
    check_options(options)?;
    let rec = input.recording;
    let mut result = lockin::lockin(rec, &options.lockin())?;
    let mut warnings = past_end(rec);
    warnings.extend(
        result
            .windows
            .iter()
            .filter(|w| !w.line_collisions.is_empty())
            .map(|w| Warning::LineCollision {
                excitation: w.excitation.clone(),
                at: w.line_collisions.clone(),
            }),
    );
    let mut low_correlation = Vec::new();
    if let Some(min) = options.min_correlation {
        low_correlation = result.low_correlation(min);
        for &(c, e) in &low_correlation {
            warnings.push(Warning::LowCorrelation {
                channel: rec.channels[c].clone(),
                excitation: rec.excitations[e].name.clone(),
                correlation: result.diagnostics[c][e].reference_correlation,
                min,
            });
            result.responses.values[c][e] = None;
            if let Some(sd) = result.responses.sd.as_mut() {
                sd[c][e] = None;
            }
            result.quadrature.values[c][e] = None;
            result.in_phase.values[c][e] = None;
            if let Some(sd) = result.in_phase.sd.as_mut() {
                sd[c][e] = None;
            }
        }
    }
    Ok(Outcome {
        result,
        low_correlation,
        warnings,
    })
}

/// The drives whose window the end of the recording cuts (as [`Recording::window`] clips it).
fn past_end(rec: &Recording) -> Vec<Warning> {
    let n = rec.n_samples() as f64;
    rec.excitations
        .iter()
        .filter(|d| (d.stop * rec.sampling_frequency - 1e-6).ceil() > n)
        .map(|d| Warning::PastEnd {
            excitation: d.name.clone(),
            stop: d.stop,
            duration: rec.duration(),
        })
        .collect()
}
