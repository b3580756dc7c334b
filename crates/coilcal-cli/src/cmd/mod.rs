//! The subcommands, one module each: read the inputs, call the library, print the report, write the
//! outputs. `scales` holds the coil-scale options of `calibrate` and `self-calibrate`, `refine` the
//! placement refinement of `fit-model`.

pub mod basis;
pub mod calibrate;
pub mod compare;
pub mod currents;
pub mod design;
pub mod design_mapping;
pub mod export;
pub mod fit_geometry;
pub mod fit_model;
pub mod localize;
pub mod lockin;
pub mod options;
pub mod refine;
pub mod scales;
pub mod self_calibrate;
pub mod simulate;
pub mod track;
