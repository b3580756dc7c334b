//! Simulation of the experiment: simulated labs and phantoms for synthetic experiments. The Biot–Savart
//! sources live in [`crate::field::biot_savart`] (real geometric coil models use them too); they are
//! re-exported here under their old path.

pub mod acceptance;
pub use crate::field::biot_savart;
pub mod halo;
pub mod lab;
pub mod paper;
pub mod recording;
pub mod tracking;
