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
//!    the cleaned data are set to n/a (standard error and quadrature too), each a [`Warning`];
//! 4. a channel whose coils at one drive frequency disagree on its phase, significantly and by more
//!    than [`Options::max_phase_spread`], has its responses at that frequency set to n/a
//!    ([`Warning::PhaseInconsistent`]; [`lockin::response`], "A phase that depends on the coil");
//! 5. with [`Options::frequency_response`] (the default), each channel's first-order response is
//!    fitted to its phases ([`lockin::response`]) and every response is read at
//!    [`Options::reference_frequency`] (DC by default): multiplied by |H(f_ref)| / |H(f)|. Instant
//!    sensors keep their responses exactly.
//!
//! A drive whose window runs past the end of the recording is fitted over the samples there are,
//! and said ([`Warning::PastEnd`]).

use std::fmt;

use crate::lockin::response::{self, FrequencyResponse, PHASE_CONSISTENCY_P};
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
/// drift, amplitude slopes for multiplexed drives, drives at the mains refused, every response kept
/// but those whose coils disagree on the channel's phase by more than 2°, and the responses read at
/// DC through each channel's fitted first-order response, with no latency.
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
    /// The RMS angle (rad) by which a channel's coils at one frequency may leave its common phase
    /// before its responses there are set to n/a (when also significant).
    pub max_phase_spread: f64,
    /// Each channel's first-order response fitted and divided out (step 5); else the responses are
    /// read at each drive's own frequency.
    pub frequency_response: bool,
    /// The acquisition chain's latency (s), common to every channel, that the phases are read with.
    pub latency: f64,
    /// The frequency (Hz) at which the responses are given; 0: DC.
    pub reference_frequency: f64,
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
            max_phase_spread: 2f64.to_radians(),
            frequency_response: true,
            latency: 0.0,
            reference_frequency: 0.0,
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
#[non_exhaustive]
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
    /// A channel whose coils at one frequency see it at different phases (the cross-axis case):
    /// its responses at that frequency set to n/a.
    PhaseInconsistent {
        /// The channel.
        channel: String,
        /// The drive frequency (Hz).
        frequency: f64,
        /// The coils' weighted RMS angle from the common phase (rad).
        spread: f64,
        /// The p-value of their χ² across it.
        p: f64,
        /// The limit of the spread (rad).
        max: f64,
    },
    /// A channel whose phases across the drive frequencies do not follow a first-order response
    /// (p < 10⁻³): its responses are corrected by the fit all the same.
    NotFirstOrder {
        /// The channel.
        channel: String,
        /// χ² of its phases about the fit.
        chi2: f64,
        /// Its degrees of freedom.
        dof: usize,
    },
    /// Every drive at one frequency: the lagging channels' |H| follows from their phase only
    /// through the latency given.
    OneFrequency {
        /// The latency assumed (s).
        latency: f64,
        /// How many channels were corrected.
        channels: usize,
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
            Warning::PhaseInconsistent {
                channel,
                frequency,
                spread,
                p,
                max,
            } => write!(
                f,
                "{channel}: the coils driven at {} Hz see it at phases {:.2}° apart (RMS; p = {p:.1e}), \
                 more than {}°: it reads some coils through another response (a cross-axis projection \
                 error?); its responses at {} Hz set to n/a",
                fmt_num(*frequency),
                spread.to_degrees(),
                fmt_num(max.to_degrees()),
                fmt_num(*frequency)
            ),
            Warning::NotFirstOrder { channel, chi2, dof } => write!(
                f,
                "{channel}: its phases across the drive frequencies do not follow a first-order response \
                 (χ² {} on {dof} degrees of freedom); its responses are corrected by the fit all the same: \
                 check the latency and the drive phases",
                fmt_num(*chi2)
            ),
            Warning::OneFrequency { latency, channels } => write!(
                f,
                "every drive is at one frequency: the {channels} lagging channels' |H| is read off their \
                 phase with a latency of {} s, which one frequency cannot tell from the sensor's own lag; \
                 a wrong latency biases their gains",
                fmt_num(*latency)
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
    /// The (channel, frequency) pairs set to n/a for a phase that depends on the coil.
    pub inconsistent_phase: Vec<(usize, f64)>,
    /// Per channel, its fitted first-order response (empty without
    /// [`Options::frequency_response`]).
    pub frequency_response: Vec<FrequencyResponse>,
    /// What is worth telling: windows past the end, accepted line collisions, low correlations,
    /// inconsistent phases, the frequency response's caveats.
    pub warnings: Vec<Warning>,
}

impl Outcome {
    /// Each channel's fitted response by name, as tracking takes them
    /// ([`crate::jobs::track::Options::sensor_responses`]).
    pub fn sensor_responses(&self) -> Vec<(String, crate::types::FirstOrderResponse)> {
        self.frequency_response
            .iter()
            .map(|r| {
                (
                    self.result.responses.channels[r.channel].clone(),
                    r.first_order(),
                )
            })
            .collect()
    }
}

/// Step 1.
pub fn check_options(options: &Options) -> Result<()> {
    if let Some(c) = options.min_correlation {
        if !(-1.0..=1.0).contains(&c) {
            return Err(Refused::MinCorrelationRange { given: c }.into());
        }
    }
    let ranges = [
        (
            "largest phase spread (rad)",
            "above 0 and at most π/2",
            options.max_phase_spread,
            options.max_phase_spread > 0.0
                && options.max_phase_spread <= std::f64::consts::FRAC_PI_2,
        ),
        (
            "latency of the acquisition chain (s)",
            "from 0 to 1 s",
            options.latency,
            (0.0..=1.0).contains(&options.latency),
        ),
        (
            "reference frequency (Hz)",
            "from 0 to 10⁶ Hz",
            options.reference_frequency,
            (0.0..=1e6).contains(&options.reference_frequency),
        ),
    ];
    for (option, range, given, ok) in ranges {
        if !ok {
            return Err(Refused::ResponseOptionRange {
                option,
                range,
                given,
            }
            .into());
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
    let low_correlation = drop_low_correlation(&mut result, rec, options, &mut warnings);
    let inconsistent_phase = drop_inconsistent_phases(&mut result, options, &mut warnings);
    let mut frequency_response = Vec::new();
    if options.frequency_response {
        frequency_response = response::fit(&result, options.latency, &inconsistent_phase);
        response::correct(
            &mut result,
            &frequency_response,
            options.reference_frequency,
        );
        warnings.extend(response_caveats(&result, &frequency_response, options));
    }
    Ok(Outcome {
        result,
        low_correlation,
        inconsistent_phase,
        frequency_response,
        warnings,
    })
}

/// Step 3: the responses below the correlation limit set to n/a, each a warning.
fn drop_low_correlation(
    result: &mut LockinResult,
    rec: &Recording,
    options: &Options,
    warnings: &mut Vec<Warning>,
) -> Vec<(usize, usize)> {
    let Some(min) = options.min_correlation else {
        return Vec::new();
    };
    let low = result.low_correlation(min);
    for &(c, e) in &low {
        warnings.push(Warning::LowCorrelation {
            channel: rec.channels[c].clone(),
            excitation: rec.excitations[e].name.clone(),
            correlation: result.diagnostics[c][e].reference_correlation,
            min,
        });
        clear(result, c, e);
    }
    low
}

/// Step 4: a channel's responses at a frequency whose coils disagree on its phase set to n/a.
fn drop_inconsistent_phases(
    result: &mut LockinResult,
    options: &Options,
    warnings: &mut Vec<Warning>,
) -> Vec<(usize, f64)> {
    let mut out = Vec::new();
    let flagged: Vec<(usize, f64, Vec<usize>, f64, f64)> = result
        .phases
        .iter()
        .filter_map(|p| {
            let pv = response::consistency_p(p);
            if pv >= PHASE_CONSISTENCY_P {
                return None;
            }
            let spread = response::phase_spread(result, p);
            (spread > options.max_phase_spread)
                .then(|| (p.channel, p.frequency, p.excitations.clone(), spread, pv))
        })
        .collect();
    for (c, frequency, excitations, spread, p) in flagged {
        warnings.push(Warning::PhaseInconsistent {
            channel: result.responses.channels[c].clone(),
            frequency,
            spread,
            p,
            max: options.max_phase_spread,
        });
        for e in excitations {
            clear(result, c, e);
        }
        out.push((c, frequency));
    }
    out
}

/// The response of channel `c` to excitation `e` set to n/a in every table.
fn clear(result: &mut LockinResult, c: usize, e: usize) {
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

/// Step 5's caveats: channels whose phases are not first order, and a single drive frequency.
fn response_caveats(
    result: &LockinResult,
    fitted: &[FrequencyResponse],
    options: &Options,
) -> Vec<Warning> {
    let mut out: Vec<Warning> = fitted
        .iter()
        .filter(|r| r.misfit_p() < PHASE_CONSISTENCY_P)
        .map(|r| Warning::NotFirstOrder {
            channel: result.responses.channels[r.channel].clone(),
            chi2: r.chi2,
            dof: r.frequencies.len() - 1,
        })
        .collect();
    let first = result.phases.first().map(|p| p.frequency);
    let one_frequency = result.phases.iter().all(|p| Some(p.frequency) == first);
    let corrected = fitted.iter().filter(|r| r.corrected).count();
    if one_frequency && corrected > 0 {
        out.push(Warning::OneFrequency {
            latency: options.latency,
            channels: corrected,
        });
    }
    out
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
