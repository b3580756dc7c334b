//! # coilcal-sim
//!
//! Simulation of the experiment: simulated labs and phantoms for synthetic experiments, whose truth
//! is known, for the tests, the examples, the benchmarks, `coilcal simulate` and `coilcal demo`. The
//! simulator is above the library [`coilcal`]: it uses coilcal's coil models, estimators and file
//! formats, and the library never uses it. The Biot–Savart sources live in
//! [`coilcal::field::biot_savart`] (real geometric coil models use them too). Units, frames and
//! conventions are coilcal's.
//!
//! - [`lab`]: a small lab of Biot–Savart coils, a reference-magnetometer mapping and channels of
//!   known geometry (the quick-start dataset, the tests and the benchmarks).
//! - [`paper`]: the paper's lab (Iivanainen et al. 2022, Sec. 3), configurable by TOML, and its
//!   dataset folder.
//! - [`halo`]: a head-mounted coil array (HALO-like) and its dataset folder.
//! - [`recording`]: raw recordings of the paper's lab (FORMATS.md "Raw recordings").
//! - [`acceptance`]: the errors of a coil model on the paper's lab, against the lab's truth.
//! - [`tracking`]: set-ups for tracking experiments.
//! - [`simulate`]: the `simulate` job, one call from typed options to the dataset folder written:
//!   what the command-line tool and the Python package call.

#![warn(missing_docs)]

pub mod acceptance;
pub mod halo;
pub mod jig;
pub mod lab;
pub mod paper;
pub mod recording;
pub mod simulate;
pub mod tracking;
