//! # coilcal
//!
//! Calibration and localization of magnetic-field sensors (optically pumped magnetometers, fluxgates,
//! any vector-sensing channel) from their responses to the fields of a set of electromagnetic coils,
//! after Iivanainen et al., *Calibration and localization of optically pumped magnetometers using
//! electromagnetic coils*, Sensors 2022.
//!
//! ## Conventions, stated once
//!
//! - **Units.** SI everywhere: metres, tesla, ampere, volt, seconds. Gains are V/T, coil models T/A.
//! - **Frame.** All positions and directions are in the *mapping frame*, the frame of `mapping.tsv`.
//!   Coil models are expanded about an origin in that frame; [`vsh`] works in coordinates relative to it.
//! - **Coefficient order.** Vector spherical harmonic coefficients are ordered l = 1..lmax, and within a
//!   degree m = −l..l; index k = l² − 1 + (m + l) ([`vsh::index`]). l = 1 holds the three homogeneous
//!   fields, l = 2 the five independent first-order gradients.
//! - **Basis.** The regular VSH in the bfieldtools "energy" normalisation with R = 1 m:
//!   w_lm(r) = −√(μ0/l) ∇(r^l Y_lm), Y_lm real orthonormal (m < 0 ↔ cos|m|φ, m > 0 ↔ (−1)^m sin mφ).
//! - **Jacobians.** J_ij = ∂B_i/∂x_j. For a source-free field it is symmetric and traceless.
//! - **Sensor model.** A channel at r with unit axis n and gain g reads y = g·(n·B(r)); the vector gain
//!   **g** = g·n (V/T) is the parameter the fits use.
//!
//! ## Modules, one per method
//!
//! - [`vsh`]: regular solid harmonics and VSH basis fields and Jacobians, exact at the origin and on the axis.
//! - [`field`]: the one interface of coil models (field and Jacobian of coil c at r), Biot–Savart sources.
//! - [`geometry`]: geometric coil models (loops, polylines, dipoles) and their refinement from a mapping.
//! - [`model`]: least-squares VSH models of coil fields from a reference-magnetometer mapping (Eq. 4).
//! - [`currents`]: coil currents that make homogeneous and gradient fields (Eq. 7).
//! - [`design`]: predicted accuracy (Cramér–Rao) of a coil set before measuring, and mapping design.
//! - [`calibrate`]: first-order estimate (Eqs. 5–6), Levenberg–Marquardt fit (Eq. 2), uncertainty.
//! - [`align`]: Umeyama rigid and similarity alignment of estimated to known geometry.
//! - [`dipole`]: magnetic-dipole localization (phantom validation).
//! - [`compare`]: position, orientation and gain errors against a reference, after alignment.
//! - [`lockin`]: response amplitudes from raw recordings by least-squares lock-in detection.
//! - [`track`]: real-time tracking of a moving array from multiplexed drives (first-order or LM
//!   updates, Kalman motion priors, rigid head movement).
//! - [`types`]: the domain types that the files hold (mapping, excitations, responses, channels,
//!   calibration and dipole rows, recordings, the record of `model.json`).
//! - [`io`]: the file formats of `FORMATS.md`, on those types and the coil models.
//! - [`schema`]: the columns of every fixed-layout table written, once, for the writers, the readers
//!   and the tests.
//! - [`damped`]: the damped least-squares (Levenberg–Marquardt) solvers that the fits share.
//! - [`num`]: numbers as coilcal writes them, reading back bit for bit.
//! - [`error`]: the error type, and [`error::FileError`] for a place in a file.
//! - [`jobs`]: one call per user job (calibrate, ...), with typed options, outcomes and warnings:
//!   what the command-line tool and the Python package call; [`prelude`] brings them and the types
//!   they take into scope at once.

#![warn(missing_docs)]

pub mod align;
pub mod calibrate;
pub mod compare;
pub mod currents;
pub mod damped;
pub mod design;
pub mod dipole;
pub mod error;
pub mod field;
pub mod geometry;
pub mod io;
pub mod jobs;
pub mod lockin;
pub mod model;
pub mod num;
pub mod prelude;
pub mod schema;
pub mod track;
pub mod types;
pub mod vsh;

pub use error::{Error, Refused, Result};

/// A 3-vector in the mapping frame (m, T, or V/T, as the context says).
pub type Vec3 = nalgebra::Vector3<f64>;
/// A 3×3 matrix; for fields, the Jacobian J_ij = ∂B_i/∂x_j (T/m).
pub type Mat3 = nalgebra::Matrix3<f64>;

/// Vacuum permeability μ0 = 4π·10⁻⁷ T·m/A, the value bfieldtools uses for its "energy" normalisation.
pub const MU0: f64 = 4.0e-7 * std::f64::consts::PI;
