//! The subcommands, one module each: read the inputs, call the library, print the report, write the
//! outputs. `scales` holds the coil-scale options of `calibrate` and `self-calibrate`, `refine` the
//! placement refinement of `fit-model`.

pub mod design;
pub mod export;
pub mod fit_geometry;
pub mod refine;
pub mod scales;
pub mod self_calibrate;
pub mod track;
