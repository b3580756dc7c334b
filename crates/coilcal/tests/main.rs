//! The library's integration tests, one module per subject, in one test binary (one link, one set of
//! monomorphised generics, instead of one binary per file).

mod align;
mod biot_savart;
mod calibrate;
mod coil_scales;
mod design;
mod designed_tilt;
mod dipole;
mod final_fit_auto;
mod flagless;
mod fuzz_regressions;
mod gain_drift;
mod geometry;
mod growing;
mod independent_labs;
mod job_calibrate;
mod jobs;
mod joint_shared;
mod lockin;
mod model;
mod paper_sim;
mod presets;
mod recording;
mod refine;
mod relative_compare;
mod schema;
mod selfcal;
mod selfcal_dac;
mod sensor_dynamics;
mod track;
mod track_faults;
mod track_recording;
mod track_residual;
mod trust_calibrate;
mod uncertainty;
mod vsh;
