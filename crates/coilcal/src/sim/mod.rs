//! Simulation of the experiment: Biot–Savart sources for synthetic coil sets, phantoms and tests.

pub mod biot_savart;
pub mod lab;
pub mod paper;
pub mod recording;
