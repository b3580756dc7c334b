//! The command line's end-to-end tests: the real `coilcal` binary in temporary folders, one module per
//! subject, in one test binary; `common` holds the helpers they share.

mod cli;
mod coil_scales_cli;
mod common;
mod demo_pipeline_cli;
mod design_cli;
mod designed_tilt_cli;
mod export_cli;
mod final_fit_cli;
mod geometry_cli;
mod layers;
mod localize_compare;
mod lockin_response_cli;
mod refine_cli;
mod reliability;
mod selfcal_cli;
mod selfcal_dac_cli;
mod track_cli;
