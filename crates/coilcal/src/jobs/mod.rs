//! One library call per user job.
//!
//! Each submodule runs one job from typed inputs and typed options to a typed outcome, with the
//! checks the job needs and its structured warnings: the command-line tool and the Python package
//! parse their arguments, call it, and print or return what it gives. Warnings are enums with
//! `Display`; a front-end that wants to add its own hint (a flag to pass, a keyword to set) matches
//! on the variant, never on the text. No text here names a command-line flag or a Python keyword.
//!
//! - [`calibrate`]: gain, position and orientation of every channel from its coil responses, with
//!   the search for broken excitations or the coils' current scales.
//! - [`compare`]: position, orientation and gain errors of an estimate against a reference.
//! - [`currents`]: coil currents that make homogeneous and gradient fields (Eq. 7).
//! - [`design`]: the accuracy (Cramér–Rao) every channel would reach, before measuring.
//! - [`design_mapping`]: which placements of the reference magnetometer to map.
//! - [`export`]: a calibration into the files MNE-Python reads (FIL-OPMEG files, fine calibration).
//! - [`fit_geometry`]: a drawn geometric coil model refined from a mapping.
//! - [`fit_model`]: VSH models of the coils from a mapping, with the placements' poses refined or not.
//! - [`localize`]: a magnetic dipole fitted to each phantom source with the array's geometry.
//! - [`lockin`]: each channel's response to each excitation from a raw recording.
//! - [`self_calibrate`]: the coils' fields and every channel's geometry together, with a few references.
//! - [`track`]: every channel's position and gain window by window from a multiplexed recording.
//!
//! # Examples
//!
//! The paper's chain on its simulated lab: VSH models of the coils from the fluxgate mapping, then
//! the OPM array calibrated from its single-coil responses, starting from the CAD geometry.
//!
//! ```
//! use std::path::Path;
//! use coilcal::prelude::*;
//! use coilcal_sim::paper::{PaperConfig, PaperLab};
//!
//! let lab = PaperLab::new(&PaperConfig::default())?;
//! let input = fit_model::Input { mapping: &lab.mapping, source: Path::new("mapping.tsv") };
//! let fitted = fit_model::run(&input, &fit_model::Options::default())?;
//! let model = CoilModel::from_vsh(fitted.model, fitted.file);
//!
//! let responses = lab.opm_responses(None)?;
//! let input = calibrate::Input {
//!     model: &model,
//!     responses: &responses,
//!     excitations: None,
//!     channels: Some(&lab.opm_cad),
//! };
//! let outcome = calibrate::run(&input, &calibrate::Options::default())?;
//! assert_eq!(outcome.ok(), 48);
//! for w in &outcome.warnings {
//!     eprintln!("warning: {w}");
//! }
//! # Ok::<(), coilcal::Error>(())
//! ```
//!
//! Option values that front-ends spell as words (`--final-fit auto`, `final_fit="auto"`) implement
//! [`std::str::FromStr`] and [`std::fmt::Display`] with one spelling, given by [`Words`].

pub mod calibrate;
mod coil_model;
pub mod compare;
pub mod currents;
pub mod design;
pub mod design_mapping;
pub mod export;
pub mod fit_geometry;
pub mod fit_model;
pub mod localize;
pub mod lockin;
pub mod self_calibrate;
pub mod track;
mod words;

pub use coil_model::CoilModel;
pub use words::{UnknownWord, Words};
