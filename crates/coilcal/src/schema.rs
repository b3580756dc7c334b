//! The columns of every fixed-layout table coilcal writes, each defined once: the writers put these
//! names in the header row, the readers and the tests look the columns up by them, and a test checks
//! each list against its section of `docs/FORMATS.md`.
//!
//! A leaf module, below everything that writes a table: the formats (`io`) use it, and so do the
//! estimators and models that build a table's rows (`calibrate`, `model::refine`), which sit beside or
//! below `io` and may not import it (the library's modules import each other in no cycle).
//!
//! Tables whose columns depend on the data (`mapping.tsv`'s coils, `responses.tsv`'s excitations,
//! `excitations.tsv`'s coils, `seeds.tsv`'s seeds) are not listed whole: their fixed part is
//! ([`GEOMETRY_COLUMNS`]), and `io` writes the rest.

/// Nominal or estimated geometry, `x y z nx ny nz`: position (m) and unit axis. The fixed columns
/// of `mapping.tsv` and the optional geometry of `channels.tsv` (FORMATS.md, "`mapping.tsv`" and
/// "`channels.tsv`").
pub const GEOMETRY_COLUMNS: [&str; 6] = ["x", "y", "z", "nx", "ny", "nz"];

/// `calibration.tsv`, the result of `calibrate` (FORMATS.md, "`calibration.tsv` — the result").
pub const CALIBRATION_COLUMNS: [&str; 14] = [
    "channel",
    "sensor",
    "x",
    "y",
    "z",
    "nx",
    "ny",
    "nz",
    "gain",
    "sd_pos",
    "sd_angle",
    "sd_gain",
    "rel_residual",
    "status",
];

/// `fit.tsv`, how each channel's final fit was made, from `calibrate --fit-output` (FORMATS.md,
/// "`fit.tsv`").
pub const FIT_COLUMNS: [&str; 11] = [
    "channel",
    "final_fit",
    "final_fit_p",
    "tilt",
    "tilt_x",
    "tilt_y",
    "tilt_z",
    "tilt_angle",
    "tilt_gain",
    "tilt_p",
    "reason",
];

/// `scales.tsv`, coil-current scales, from `calibrate --coil-scales --scales-output` (FORMATS.md,
/// "`scales.tsv`").
pub const SCALES_COLUMNS: [&str; 6] = ["session", "coil", "excitation", "scale", "sd", "channels"];

/// `placements.tsv`, pose corrections, from `fit-model --refine-placements --placements-output`
/// (FORMATS.md, "`placements.tsv`").
pub const PLACEMENTS_COLUMNS: [&str; 17] = [
    "placement",
    "readings",
    "cx",
    "cy",
    "cz",
    "tx",
    "ty",
    "tz",
    "wx",
    "wy",
    "wz",
    "translation",
    "angle",
    "sd_translation",
    "sd_angle",
    "residual_before",
    "residual_after",
];

/// `sensor.tsv`, the reference magnetometer's elements, from `fit-model --refine-sensor
/// --sensor-output` (FORMATS.md, "`sensor.tsv`").
pub const SENSOR_COLUMNS: [&str; 18] = [
    "element",
    "ox",
    "oy",
    "oz",
    "dx",
    "dy",
    "dz",
    "ax",
    "ay",
    "az",
    "nx",
    "ny",
    "nz",
    "tilt",
    "gain",
    "sd_offset",
    "sd_tilt",
    "sd_gain",
];

/// `design.tsv`, predicted accuracy, from `design` (FORMATS.md, "`design.tsv`").
pub const DESIGN_COLUMNS: [&str; 17] = [
    "channel",
    "sensor",
    "x",
    "y",
    "z",
    "nx",
    "ny",
    "nz",
    "gain",
    "sd_pos",
    "sd_angle",
    "sd_gain",
    "rank",
    "params",
    "condition",
    "status",
    "note",
];

/// `design_mapping.tsv`, chosen mapping placements, from `design-mapping` (FORMATS.md,
/// "`design_mapping.tsv`").
pub const DESIGN_MAPPING_COLUMNS: [&str; 8] = [
    "order",
    "placement",
    "x",
    "y",
    "z",
    "readings",
    "d_ratio",
    "a_ratio",
];

/// `track.tsv`, tracked geometry, from `track` (FORMATS.md, "`track.tsv`").
pub const TRACK_COLUMNS: [&str; 16] = [
    "time",
    "channel",
    "sensor",
    "x",
    "y",
    "z",
    "nx",
    "ny",
    "nz",
    "gain",
    "sd_pos",
    "rel_residual",
    "misfit",
    "noise_ratio",
    "status",
    "reason",
];

/// `head.tsv`, rigid head movement, from `track --rigid` (FORMATS.md, "`head.tsv`").
pub const HEAD_COLUMNS: [&str; 14] = [
    "time",
    "dx_mm",
    "dy_mm",
    "dz_mm",
    "rx_deg",
    "ry_deg",
    "rz_deg",
    "translation_mm",
    "rotation_deg",
    "q1",
    "q2",
    "q3",
    "rms_mm",
    "sensors",
];

/// `trajectory.tsv`, the true pose of a moving array, from `simulate --motion` (FORMATS.md,
/// "`trajectory.tsv`").
pub const TRAJECTORY_COLUMNS: [&str; 7] = ["time", "tx", "ty", "tz", "rx", "ry", "rz"];

/// `dipoles.tsv`, localized sources (FORMATS.md, "`dipoles.tsv`"): the first eight, then the two
/// that `localize` adds and readers may miss.
pub const DIPOLES_COLUMNS: [&str; 10] = [
    "source", "x", "y", "z", "mx", "my", "mz", "gof", "sd_pos", "status",
];

/// `positions.tsv`, the layout `mne.io.read_raw_fil` reads beside an OPM recording (FORMATS.md,
/// "`positions.tsv`").
pub const POSITIONS_COLUMNS: [&str; 7] = ["name", "Px", "Py", "Pz", "Ox", "Oy", "Oz"];

/// The table `basis` writes: the basis fields at each point (FORMATS.md, "`points.tsv`").
pub const BASIS_COLUMNS: [&str; 8] = ["x", "y", "z", "l", "m", "Bx", "By", "Bz"];

/// The header row of a table: `columns` as owned strings, as `io`'s writers take them.
pub fn header(columns: &[&str]) -> Vec<String> {
    columns.iter().map(|c| c.to_string()).collect()
}

/// `NAME_phase.tsv`, each channel's phase per drive frequency, from `lockin` (FORMATS.md,
/// "`NAME_phase.tsv`").
pub const PHASE_COLUMNS: [&str; 7] = [
    "channel",
    "frequency",
    "phase_deg",
    "phase_sd_deg",
    "excitations",
    "projected",
    "chi2",
];

/// `NAME_frequency_response.tsv`, each channel's first-order response, from `lockin` (FORMATS.md,
/// "`NAME_frequency_response.tsv`").
pub const FREQUENCY_RESPONSE_COLUMNS: [&str; 7] = [
    "channel",
    "cutoff",
    "cutoff_sd",
    "latency",
    "frequencies",
    "chi2",
    "corrected",
];
