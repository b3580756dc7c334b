//! Simulation of the experiment: simulated labs and phantoms for synthetic experiments. The Biot–Savart
//! sources live in [`crate::field::biot_savart`] (real geometric coil models use them too).

pub mod acceptance;
pub mod halo;
pub mod lab;
pub mod paper;
pub mod recording;
pub mod tracking;
