//! What a program that runs coilcal's jobs needs, in one `use`:
//!
//! ```
//! use coilcal::prelude::*;
//! ```
//!
//! brings the jobs (each a module with `Input`, `Options`, `run` and its outcome: [`calibrate`],
//! [`fit_model`], [`lockin`], ...), the coil model they share ([`CoilModel`]), the domain types the
//! files hold ([`Mapping`], [`Responses`], [`ChannelInfo`], ...), the readers and writers of those
//! files ([`io`]), and the error type. The estimators' own modules (`coilcal::calibrate`,
//! `coilcal::model`, ...) are for what the jobs do not cover.

pub use crate::io;
pub use crate::jobs::{
    calibrate, compare, currents, design, design_mapping, export, fit_geometry, fit_model,
    localize, lockin, self_calibrate, track, CoilModel, Words,
};
pub use crate::types::{
    CalibrationRow, ChannelInfo, DipoleRow, Drive, Excitations, FirstOrderResponse, Mapping,
    Recording, Responses,
};
pub use crate::{Error, Mat3, Result, Vec3};
