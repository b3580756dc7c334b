//! The subcommands, one module each: its options (`Args`, the clap flags and their `--help` text)
//! and its `run`, which reads the inputs, calls the library, prints the report and writes the
//! outputs (`demo`, above these, is in `crate::demo`). Beside them: `options`, the value parsers and
//! option words several subcommands share; `scales`, the coil-scale options of `calibrate` and
//! `self-calibrate`; `refine`, the placement refinement of `fit-model`.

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
