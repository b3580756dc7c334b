//! The lab of the paper (Iivanainen et al. 2022, Sec. 3): a person-sized cylindrical magnetic shield
//! with 18 coils on its coil form (one broken), a nine-slot OPM sensor-array holder with six
//! four-cell OPMs (48 channels), a triaxial fluxgate that maps the coil fields (108 placements, 324
//! readings) and is then calibrated as a validation (6 placements, 18 channels), and a nine-dipole
//! phantom. Everything is configurable through [`PaperConfig`] (a TOML file), every default follows
//! the paper where it gives a number, and the whole lab is deterministic from [`PaperConfig::seed`].
//!
//! # Frame and geometry (SI units: m, T, A, V, s)
//!
//! The mapping frame has its origin at the centre of the shield and **z along the shield axis**
//! (horizontal in the room, along the subject's body); **+y is "up" from the head through the
//! middle sensor slot**.
//!
//! - **Shield**: an ideal cylinder of radius R_s = 0.40 m and length L = 1.50 m (|z| ≤ L/2), closed by
//!   end caps ([`ShieldConfig`]).
//! - **Coil form**: a cylinder of radius R_c = 0.37 m inside the shield. It carries 16 saddle coils,
//!   polylines that follow the cylinder: two axial runs at azimuths φ_c ± 40° joined by arcs, in 4
//!   axial rows (edges at z = −0.6, −0.3, 0, 0.3, 0.6 m) of 4 azimuths each; rows 1 and 3 are centred
//!   at φ_c = 0°, 90°, 180°, 270°, rows 2 and 4 turned by 45° so that both quadrupole orientations
//!   (∂B_x/∂x − ∂B_y/∂y and ∂B_x/∂y) are made. Then 2 coaxial circular coils (36-gons on the coil
//!   form) at z = ±0.2 m. Names `coil01`…`coil16` (saddles, row by row, azimuth by azimuth),
//!   `coil17`, `coil18` (loops). Every winding is displaced rigidly and at every vertex by a few mm
//!   ([`CoilsConfig::winding_error`]), as a hand-wound coil form is. `coil07` is broken (the paper:
//!   "one of the coils had a broken connector") and absent from every output: 17 coils are used.
//! - **Shield model**: image currents of each winding, so the field inside is the field of the
//!   winding plus that of sources *outside* the shield volume, hence exactly source-free (curl- and
//!   divergence-free) inside:
//!   1. the wall image: every vertex (ρ, φ, z) ↦ (R_s²/ρ, φ, z), carrying κ I. For an infinitely
//!      long line current inside a permeable cylinder this is the exact 2-D image with
//!      κ = (μ_r − 1)/(μ_r + 1) (same sign: a high-permeability wall enhances the field); for the
//!      azimuthal arcs and the loops the same construction is a heuristic with the right sign;
//!   2. the end-cap images: the mirror image of the winding in each end plane z = ±L/2, current κ I
//!      (for a μ → ∞ plane the exact image is the mirror image with the same current);
//!   3. the end-cap images of the wall image, current κ² I.
//!
//!   μ_r is an *effective* permeability ([`ShieldConfig::relative_permeability`], default 1000,
//!   κ ≈ 0.998); μ_r = 1 switches the shield off. The images roughly double the coil fields over the
//!   array (e.g. coil01: 2.7·10⁻⁷ T/A peak instead of 1.5·10⁻⁷) and change their shape, so a free-space Biot–Savart model of the windings
//!   ([`PaperLab::free_space_coils`]) is wrong: the fields must be mapped, as in the paper.
//! - **Sensor-array holder**: 9 slots on a sphere of radius 0.10 m (a head) whose top is the
//!   middle slot at [`ArrayConfig::centre`] = (0.01, 0.03, 0.05) m, off the shield centre. Slot
//!   (i, j), i, j ∈ {−1, 0, 1}, points along n = normalise(R ŷ + i p x̂ + j p ẑ), p = 4 cm pitch;
//!   its centre (the cell layer) is at head_centre + R n. Slots are numbered 1..9 with i fastest.
//!   Each slot has tangential axes e1 = normalise(x̂ − (x̂·n) n), e2 = n × e1. Slots 2, 6 and 7 are
//!   empty by default; OPMs `S1`…`S6` fill the others in order.
//! - **OPMs**: the optical (pump) axis is n; four cells A, B, C, D in a 2 × 2 pattern 1 cm apart on
//!   the sensor face, at (∓½, ∓½) cm along (e1, e2) in the order (−,−), (+,−), (−,+), (+,+). Each
//!   cell is read as B_x (along e1) and B_y (along e2): channels `S1A-bx`, `S1A-by`, sensor `S1A`
//!   (24 sensors of 2 channels, 48 channels). The CAD ([`PaperLab::opm_cad`]) puts the channel at the
//!   cell centre with the ideal tangential axes. The truth ([`PaperLab::opm`]): the magnetic centre
//!   is shifted 1 mm toward the pump side (+n; the paper's Discussion: the spin polarisation is
//!   larger where the pump enters) plus 0.3 mm scatter; each sensor sits in its slot with a 1 mm,
//!   1° seating error; each channel axis is off by ~2° (RMS, independently for B_x and B_y, so they
//!   are neither orthogonal nor tangential); gains 2.7 V/nT ± 10 % (uniform).
//! - **Fluxgate**: three elements along the probe axis, 2 cm apart (x at −2 cm, y at 0, z at +2 cm),
//!   the true element positions off by 0.5 mm (RMS), axes orthogonal within ±0.5°, gains
//!   0.1 V/µT ± 0.1 % (uniform); one instrument for the mapping and the validation. It is inserted
//!   with its axis along a slot's n and rolled about it.
//!   - *Mapping*: a jig holds the probe in every slot at 4 depths (probe centre −1, 0, 1, 2 cm along
//!     n from the cell layer) and 3 lateral offsets of 8 mm (at roll angles 0°, 120°, 240°, plus 30°
//!     per depth; the probe is rolled by the same angle): 9 × 4 × 3 = 108 placements, 324 readings.
//!     `mapping.tsv` records the *nominal* pose (the jig's), the readings are taken at the true pose
//!     (off by 1 mm RMS and 0.5° RMS per placement), with the true element geometry, and converted to
//!     T/A with the nominal gain and the nominal current amplitude.
//!   - *Validation*: 6 placements in the 3 empty slots — in slot 2 at depths 0 and 1.2 cm (rolls 0°,
//!     90°), in slots 6 and 7 at depth 0.5 cm rolled 0° and 90° — 18 channels `FG1-x` … `FG6-z`
//!     ([`PaperLab::fluxgate`], each its own sensor).
//! - **Phantom**: 9 point dipoles (the paper's 5-mm coils) on a 3 × 3 grid of 2 cm pitch in the plane
//!   4.5 cm below the middle cell (normal ŷ), moments 2·10⁻⁸ A m² (e.g. 10 turns of 5 mm diameter at
//!   0.1 mA; ~10–20 pT at the nearest cells) tangential (in the plane) at
//!   azimuths 0°, 90°, 45°, 135°, … from x̂ ([`PhantomConfig`]); driven one at a time. That grid
//!   is the phantom's CAD ([`PaperLab::phantom_cad`]); the true hand-wound coils
//!   ([`PaperLab::phantom`]) may sit off it by [`PhantomConfig::position_error`] and be tilted by
//!   [`PhantomConfig::moment_error_deg`] (0 by default).
//!
//! # Drive, lock-in and noise
//!
//! Coils are driven by sinusoids at 20 Hz for a lock-in window of T = 2 s. White sensor noise of
//! density S (T/√Hz) gives an in-phase amplitude of standard deviation S/√T (least-squares sine fit
//! over N samples at f_s: σ_sample √(2/N), σ_sample = S √(f_s/2)). Defaults: fluxgate 6 pT/√Hz
//! (→ 4.2 pT), OPM 15 fT/√Hz (→ 10.6 fT).
//!
//! Drive levels, as in the paper: every drive is scaled so that its true field peaks at 12.5 nT over
//! the mapped volume (the nominal mapping positions) for the fluxgate, and at 0.5 nT for the OPMs.
//! For a single coil that fixes the current amplitude A; the reported response is per ampere of A
//! (V/A; the mapping in T/A) with standard error σ/A. For a designed excitation (currents i from
//! `coilcal currents`) the drive is s·i with s = peak / max|B(s = 1)|, and the response reported is
//! the output divided by s, i.e. for the currents of `excitations.tsv` (V), standard error σ/s.
//!
//! **DAC quantization.** Each coil current is a sinusoid synthesised by a DAC of
//! [`DriveConfig::dac_bits`] bits over ±[`DriveConfig::dac_range`] A (default 16 bits, ±0.5 A:
//! LSB 15.3 µA; the fluxgate's gradient designs need up to ~0.2 A) at [`DriveConfig::dac_rate`] = 10 kS/s. The realised current is the fundamental
//! (in-phase) amplitude of the quantized waveform a_k = LSB·round(A sin(2πk/N)/LSB), k = 0..N−1,
//! N = rate/frequency: (2/N) Σ a_k sin(2πk/N). Responses follow the realised currents; the model,
//! the reported amplitudes and `excitations.tsv` keep the designed ones. Currents below half an LSB
//! vanish, which matters for the OPM drives (0.5 nT: 25 times smaller currents than for the fluxgate,
//! single-coil amplitudes of 0.2–2 mA, i.e. 10–150 LSB), as the paper's Discussion suspects.
//!
//! **Session drift.** The coil currents drift between measurement sessions, as a random walk from
//! the mapping session: session k (in time order, mapping = 0) has every coil's current multiplied
//! by 1 + Σ_{j ≤ k} (c_j + d_{j,coil}), with steps c_j ~ N(0, [`DriveConfig::drift_common`] = 0.4 %)
//! common to all coils and d_{j,coil} ~ N(0, [`DriveConfig::drift_per_coil`] = 0.05 %) per coil.
//! Voltage-driven copper coils change resistance by 0.39 %/K, so a coil or driver temperature that
//! wanders by ~1 K per session does this. When the mapping was made long before the other sessions
//! (the paper's: 2019 against 2021), [`DriveConfig::drift_since_mapping`] adds a further common step
//! c₀ ~ N(0, drift_since_mapping) to the first one, and [`DriveConfig::change_since_mapping`] a fixed
//! one (signed; a lab whose change is known, as the paper's is from its result). The model (from the mapping) does not know it: it shows up
//! as gain errors common to a session (the paper's fluxgate gains were off by 0.8 % on average, far
//! above the instrument's specified 0.1 %), and, where a channel's single-coil and excitation
//! responses come from different sessions, or joint channels from different sessions, as position
//! and angle errors. Sessions, in time order: fluxgate validation single coils (1) and excitations
//! (2); OPM B_x single coils (3) and excitations (4), B_y single coils (5) and excitations (6) — the
//! paper's "four measurements" of the OPMs ([`PaperLab::session_drift`]). The truths
//! (`truth.tsv`, [`PaperLab::opm`]) hold the sensors' own gains; a calibration finds gain × drift of
//! its sessions (seed 2022: +0.97 % on average over the OPMs), which is the error the drift models.
//!
//! **Cross-axis projection error** (Borna et al. 2021). A SERF cell pumped along n and read along a
//! tangential axis a answers, to first order in the fields, B_a + (B₀/Γ) B_b: a static residual field
//! B₀ along the pump axis (left by the field zeroing, up to a few nT) projects the other tangential
//! component B_b into the reading, Γ the resonance half-width in field units
//! ([`OpmConfig::linewidth`]). At the drive frequency the cross term lags the direct one by
//! [`OpmConfig::cross_axis_phase_deg`], and the lock-in's in-phase amplitude keeps its cosine. B₀ is
//! drawn per cell and per session ([`OpmConfig::residual_field`], 0 by default), so the effective
//! axis a + (B₀/Γ) cos φ b ([`PaperLab::opm_axis`]) differs between the B_x and B_y sessions, the
//! calibration's and the phantom's (session 7): the truths keep the cell's own axis a.
//!
//! # Random streams
//!
//! Every random part draws from its own ChaCha8 stream of `seed` ([`stream`]): coil windings,
//! fluxgate instrument, mapping poses, mapping noise, validation poses, validation noise, OPM
//! geometry, OPM noise (single coils and excitations separately), phantom noise. Changing the
//! configuration of one part does not reshuffle the others; noise is drawn excitation by excitation,
//! so adding excitations leaves the single-coil responses unchanged.

use std::f64::consts::PI;
use std::path::Path;

use rand::Rng;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use super::lab::{CoilSet, TrueChannel};
use super::recording::SensorResponse;
use coilcal::error::FileError;
use coilcal::field::biot_savart::{Dipole, FieldSource, Polyline, Superposition};
use coilcal::io::Outputs;
use coilcal::num::fmt_num;
use coilcal::types::{CalibrationRow, ChannelInfo, Excitations, Mapping, Responses};
use coilcal::{Error, Mat3, Vec3};

// ------------------------------------------------------------------------------------------ config

/// The whole configuration of the paper's lab; every field defaults to the paper's value (module
/// docs). Read from TOML with [`PaperConfig::from_toml_file`]; unknown keys are errors.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PaperConfig {
    /// Seed of every random stream (TOML integers: at most 2⁶³ − 1).
    pub seed: u64,
    /// The magnetic shield.
    pub shield: ShieldConfig,
    /// The coils on the coil form.
    pub coils: CoilsConfig,
    /// The sensor-array holder.
    pub array: ArrayConfig,
    /// The OPM sensors.
    pub opm: OpmConfig,
    /// The reference fluxgate: mapping and validation.
    pub fluxgate: FluxgateConfig,
    /// Coil drive, lock-in and DAC.
    pub drive: DriveConfig,
    /// The dipole phantom.
    pub phantom: PhantomConfig,
    /// Raw recordings: sampling, interference and noise beyond the white level, multiplexed drives
    /// and motion (`sim::recording`).
    pub recording: super::recording::RecordingConfig,
}

/// The cylindrical shield (axis z, centred at the origin).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ShieldConfig {
    /// Inner radius R_s (m).
    pub radius: f64,
    /// Length L (m); the shield spans |z| ≤ L/2.
    pub length: f64,
    /// Effective relative permeability μ_r ≥ 1 of the walls; image strength κ = (μ_r − 1)/(μ_r + 1).
    pub relative_permeability: f64,
    /// Whether the shield has end caps (images in the planes z = ±L/2).
    pub end_caps: bool,
}

/// The coils on the coil form.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CoilsConfig {
    /// Radius of the coil form R_c < R_s (m).
    pub form_radius: f64,
    /// Axial edges of the saddle rows (m), increasing; n + 1 values make n rows.
    pub saddle_z_edges: Vec<f64>,
    /// Azimuthal offset of each row's saddles (degrees); one per row. Saddles of a row sit at
    /// offset + 0°, 90°, 180°, 270°.
    pub row_azimuth_deg: Vec<f64>,
    /// Azimuthal extent of a saddle (degrees).
    pub saddle_width_deg: f64,
    /// Segments per saddle arc (1 to [`MAX_SEGMENTS`]).
    pub arc_segments: usize,
    /// Axial positions of the coaxial circular coils (m).
    pub loop_z: Vec<f64>,
    /// Sides of the polygons that model the circular coils (3 to [`MAX_SEGMENTS`]).
    pub loop_sides: usize,
    /// Winding imperfection (m): RMS rigid displacement of each coil and RMS displacement of each vertex.
    pub winding_error: f64,
    /// Names of broken coils, absent from every output.
    pub broken: Vec<String>,
}

/// The sensor-array holder.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ArrayConfig {
    /// Cell-layer centre of the middle slot (m, mapping frame).
    pub centre: [f64; 3],
    /// Radius of the sphere the slots sit on (m).
    pub radius: f64,
    /// Slot pitch (m).
    pub pitch: f64,
    /// Empty slots (1..=9; the fluxgate validation goes there).
    pub empty_slots: Vec<usize>,
}

/// The OPM sensors.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OpmConfig {
    /// Nominal gain (V/T); 2.7 V/nT.
    pub gain: f64,
    /// True gains are gain·(1 + u), u uniform in ±gain_spread.
    pub gain_spread: f64,
    /// Distance between neighbouring cells (m).
    pub cell_spacing: f64,
    /// RMS angle between a channel's true and CAD axis (degrees), per channel.
    pub axis_error_deg: f64,
    /// RMS seating displacement of a sensor in its slot (m).
    pub seat_position_error: f64,
    /// RMS seating rotation of a sensor in its slot (degrees).
    pub seat_angle_error_deg: f64,
    /// Shift of the magnetic centre from the cell centre toward the pump side (+n, m).
    pub centre_shift: f64,
    /// RMS scatter of the magnetic centre (m, 3-D).
    pub centre_scatter: f64,
    /// White noise density (T/√Hz).
    pub noise: f64,
    /// Peak field of every drive over the mapped volume (T).
    pub drive_peak: f64,
    /// RMS static residual field along a cell's pump axis left by each session's field zeroing (T),
    /// drawn per cell and per measurement session: the cause of the cross-axis projection error
    /// (module docs). 0 switches it off.
    pub residual_field: f64,
    /// Half-width of the cells' zero-field resonance in field units (T): ε = B₀/linewidth.
    pub linewidth: f64,
    /// Phase of the cross-axis term against the direct response at the drive frequency (degrees);
    /// the lock-in's in-phase output keeps cos of it.
    pub cross_axis_phase_deg: f64,
    /// Nominal 3 dB bandwidth of the OPMs' first-order response (Hz); 0 (the default) for instant
    /// sensors. A zero-field OPM is a low-pass sensor: a channel with cut-off f_c reads a drive at f
    /// through H(f) = 1/(1 + i f/f_c), attenuated by |H| and lagging by atan(f/f_c) (10–33° at
    /// 23–89 Hz for 135 Hz; [`super::recording::SensorResponse`]). About 135 Hz is the figure
    /// usually quoted for QuSpin's zero-field OPMs (not checked against a datasheet here);
    /// `paper-realistic` uses it ([`PaperConfig::paper_realistic`]), the other presets keep instant
    /// sensors.
    pub bandwidth: f64,
    /// Per-channel cut-offs are bandwidth·(1 + u), u uniform in ±bandwidth_spread (each cell's
    /// linewidth and its electronics' filter differ; assumed ±30 %, 95–175 Hz about 135 Hz).
    pub bandwidth_spread: f64,
    /// Fixed latency of the acquisition chain (s), common to every channel: a further phase of
    /// −2πfτ at drive frequency f. 0 by default (assumed: a digital filter's group delay is of the
    /// order of a millisecond, a lab that knows it can set it).
    pub latency: f64,
}

/// One validation placement of the fluxgate.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ValidationPlacement {
    /// Slot (1..=9), normally an empty one.
    pub slot: usize,
    /// Probe centre along the slot normal from the cell layer (m).
    pub depth: f64,
    /// Roll of the probe about its axis (degrees).
    pub roll_deg: f64,
}

/// The reference fluxgate.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FluxgateConfig {
    /// Nominal gain (V/T); 0.1 V/µT.
    pub gain: f64,
    /// True gains are gain·(1 + u), u uniform in ±gain_error.
    pub gain_error: f64,
    /// Axes orthogonal within ± this (degrees).
    pub orthogonality_deg: f64,
    /// Element spacing along the probe axis (m).
    pub spacing: f64,
    /// RMS error of the true element positions (m, 3-D).
    pub element_position_error: f64,
    /// White noise density (T/√Hz).
    pub noise: f64,
    /// Peak field of every drive over the mapped volume (T).
    pub drive_peak: f64,
    /// RMS placement error of the probe (m, 3-D), mapping and validation.
    pub placement_position_error: f64,
    /// RMS placement rotation of the probe (degrees).
    pub placement_angle_error_deg: f64,
    /// Mapping: probe-centre depths along each slot normal (m).
    pub mapping_depths: Vec<f64>,
    /// Mapping: lateral placements per depth (1 to [`MAX_PLACEMENT_COUNT`]).
    pub mapping_offsets: usize,
    /// Mapping: lateral offset from the slot axis (m).
    pub mapping_offset_radius: f64,
    /// Validation placements.
    pub validation: Vec<ValidationPlacement>,
}

/// Coil drive, lock-in detection and DAC.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DriveConfig {
    /// Drive frequency (Hz).
    pub frequency: f64,
    /// Lock-in window per excitation (s).
    pub window: f64,
    /// DAC resolution (bits); 0 is an ideal DAC.
    pub dac_bits: u32,
    /// DAC full scale ± (A).
    pub dac_range: f64,
    /// DAC update rate (samples/s): an integer multiple, from 8 to [`MAX_DAC_SAMPLES_PER_PERIOD`],
    /// of `frequency`.
    pub dac_rate: f64,
    /// Relative change of every coil current from one measurement session to the next (RMS step of
    /// a random walk, common to all coils).
    pub drift_common: f64,
    /// Relative change of each coil's current from one session to the next (RMS step per coil, on
    /// top of the common part).
    pub drift_per_coil: f64,
    /// A further common change (RMS) of every coil current between the mapping and the first later
    /// session, when the mapping was made long before (0 by default).
    pub drift_since_mapping: f64,
    /// A further fixed common change (signed, relative) of every coil current between the mapping
    /// and the first later session, on top of `drift_since_mapping`'s random one (0 by default).
    pub change_since_mapping: f64,
}

/// The dipole phantom.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PhantomConfig {
    /// Distance of the dipole plane below the middle cell (m).
    pub depth: f64,
    /// Grid pitch (m); 3 × 3 dipoles.
    pub pitch: f64,
    /// Moment magnitude (A m²).
    pub moment: f64,
    /// Azimuth of each moment in the plane, from x̂ toward ẑ (degrees); one per dipole.
    pub azimuth_deg: Vec<f64>,
    /// Elevation of every moment out of the plane, toward +ŷ (degrees).
    pub elevation_deg: f64,
    /// Lock-in window per dipole (s).
    pub window: f64,
    /// RMS error of each hand-wound coil's true position against the phantom's CAD grid (m, 3-D).
    pub position_error: f64,
    /// RMS tilt of each coil's true moment from its CAD direction (degrees).
    pub moment_error_deg: f64,
}

impl Default for PaperConfig {
    fn default() -> Self {
        PaperConfig {
            seed: 2022,
            shield: ShieldConfig::default(),
            coils: CoilsConfig::default(),
            array: ArrayConfig::default(),
            opm: OpmConfig::default(),
            fluxgate: FluxgateConfig::default(),
            drive: DriveConfig::default(),
            phantom: PhantomConfig::default(),
            recording: Default::default(),
        }
    }
}

impl Default for ShieldConfig {
    fn default() -> Self {
        ShieldConfig {
            radius: 0.40,
            length: 1.50,
            relative_permeability: 1000.0,
            end_caps: true,
        }
    }
}

impl Default for CoilsConfig {
    fn default() -> Self {
        CoilsConfig {
            form_radius: 0.37,
            saddle_z_edges: vec![-0.6, -0.3, 0.0, 0.3, 0.6],
            row_azimuth_deg: vec![0.0, 45.0, 0.0, 45.0],
            saddle_width_deg: 80.0,
            arc_segments: 12,
            loop_z: vec![-0.2, 0.2],
            loop_sides: 36,
            winding_error: 2e-3,
            broken: vec!["coil07".into()],
        }
    }
}

impl Default for ArrayConfig {
    fn default() -> Self {
        ArrayConfig {
            centre: [0.01, 0.03, 0.05],
            radius: 0.10,
            pitch: 0.04,
            empty_slots: vec![2, 6, 7],
        }
    }
}

impl Default for OpmConfig {
    fn default() -> Self {
        OpmConfig {
            gain: 2.7e9,
            gain_spread: 0.10,
            cell_spacing: 0.01,
            axis_error_deg: 2.0,
            seat_position_error: 1e-3,
            seat_angle_error_deg: 1.0,
            centre_shift: 1e-3,
            centre_scatter: 0.3e-3,
            noise: 15e-15,
            drive_peak: 0.5e-9,
            residual_field: 0.0,
            linewidth: 15e-9,
            cross_axis_phase_deg: 0.0,
            bandwidth: 0.0,
            bandwidth_spread: 0.3,
            latency: 0.0,
        }
    }
}

impl Default for FluxgateConfig {
    fn default() -> Self {
        let v = |slot, depth, roll_deg| ValidationPlacement {
            slot,
            depth,
            roll_deg,
        };
        FluxgateConfig {
            gain: 1e5,
            gain_error: 1e-3,
            orthogonality_deg: 0.5,
            spacing: 0.02,
            element_position_error: 0.5e-3,
            noise: 6e-12,
            drive_peak: 12.5e-9,
            placement_position_error: 1e-3,
            placement_angle_error_deg: 0.5,
            mapping_depths: vec![-0.01, 0.0, 0.01, 0.02],
            mapping_offsets: 3,
            mapping_offset_radius: 0.008,
            validation: vec![
                v(2, 0.0, 0.0),
                v(2, 0.012, 90.0),
                v(6, 0.005, 0.0),
                v(6, 0.005, 90.0),
                v(7, 0.005, 0.0),
                v(7, 0.005, 90.0),
            ],
        }
    }
}

impl Default for DriveConfig {
    fn default() -> Self {
        DriveConfig {
            frequency: 20.0,
            window: 2.0,
            dac_bits: 16,
            dac_range: 0.5,
            dac_rate: 10_000.0,
            drift_common: 0.004,
            drift_per_coil: 0.0005,
            drift_since_mapping: 0.0,
            change_since_mapping: 0.0,
        }
    }
}

impl Default for PhantomConfig {
    fn default() -> Self {
        PhantomConfig {
            depth: 0.045,
            pitch: 0.02,
            moment: 2e-8,
            azimuth_deg: vec![0.0, 90.0, 45.0, 135.0, 0.0, 90.0, 45.0, 135.0, 0.0],
            elevation_deg: 0.0,
            window: 2.0,
            position_error: 0.0,
            moment_error_deg: 0.0,
        }
    }
}

/// A named configuration of the lab to start from (`--preset`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[non_exhaustive]
pub enum Preset {
    /// [`PaperConfig::default`]: the paper's lab, its error sources at modest sizes.
    Paper,
    /// [`PaperConfig::paper_realistic`]: the error sources the paper names, at the sizes it gives or implies.
    PaperRealistic,
}

impl PaperConfig {
    /// The configuration of `preset`.
    pub fn preset(preset: Preset) -> Self {
        match preset {
            Preset::Paper => Self::default(),
            Preset::PaperRealistic => Self::paper_realistic(),
        }
    }

    /// The paper's lab with its error sources at the sizes the paper gives or implies; each value's
    /// source is beside it ("paper": Iivanainen et al. 2022; "assumed": the paper names the effect
    /// but gives no size, so the value is a plausible one for the hardware it describes; "inferred":
    /// no size is published, so the value is the one that reproduces the paper's own result, checked
    /// to stay plausible for the hardware).
    ///
    /// The inferred sizes are inferred on the paper's own pipeline (Sec. 2.3: the final fit on the
    /// single-coil responses, no tilt; the demo's rows with a paper value), not on coilcal's default
    /// fit. Over seeds 2022–2026 (`coilcal demo --preset paper-realistic --seeds 2022-2026`) the
    /// demo's means are: fluxgate 1.00 mm / 0.20° / 0.81 % by the paper's definition (each
    /// placement's channels against the probe's known geometry, gains against the nominal one;
    /// paper 1.0 mm / 0.2° / 0.8 %), OPM–CAD 2.20 mm (2.8 mm), the largest distance between a
    /// channel's joint and separate positions 3.32 mm (4.2 mm), phantom 2.98 mm joint and 3.40 mm
    /// separate against its CAD (3.3 and 4.0 mm): every one within ±30 % of the paper, the joint
    /// fit the better on every seed, and the coil-model nRMSE 1.3–1.9 % (paper: 1.0 % for its
    /// example coil, < 2 % for all). Over seeds 2022–2031 (the seeds the sizes were inferred on;
    /// the six sensors' seating draws make OPM–CAD scatter, 1.7–4.4 mm per seed): fluxgate 1.00 mm /
    /// 0.21° / 0.64 %, OPM–CAD 2.83 mm, joint–separate 3.37 mm, phantom 3.29 and 3.68 mm, the joint
    /// fit the better on each of the ten. The calibrated OPM positions are nearer the truth than the
    /// CAD (2.4 against 3.1 mm over 2022–2026), as the paper's Discussion expects.
    ///
    /// What sets the figures: the CAD's errors (seating, magnetic centres) give OPM–CAD; the DAC's
    /// resolution sets the separate fits apart from the joint ones (each coil's realised OPM current
    /// is off its designed one by a fixed 0–3 %, an error of that coil's model that pulls a B_x
    /// and a B_y channel at one place in different directions, and the joint fit averages); and
    /// the cross-axis projection error, which the single-coil fit takes up as each channel's axis,
    /// costs the phantom session, which reads along other tilts.
    /// coilcal's every-response fit (`FinalFit::AllResponses`) is worse on this lab (OPM–CAD
    /// 3.55 mm, 4.2 mm from the truth over 2022–2026): the designed sessions' cross-axis tilts and
    /// DAC errors enter it. Its default, `FinalFit::Auto`, sees that every OPM's designed sessions
    /// disagree with its single coils and fits them as the paper's pipeline does.
    pub fn paper_realistic() -> Self {
        let mut c = Self::default();
        // Fluxgate mapping and validation placements: the probe sits in the 3D-printed holder's slots
        // and a jig by hand; the paper's Discussion blames the mapping for the residual errors, and a
        // ~1 mm / ~1° pose error per placement is what a printed slot with a loose probe allows
        // (assumed; issue 11: "each placement off by about a millimetre and a degree"). Larger ones
        // (1.5°) push the coil-model nRMSE past the paper's "< 2 % for all coils".
        c.fluxgate.placement_position_error = 1.0e-3;
        c.fluxgate.placement_angle_error_deg = 1.0;
        // The fluxgate's elements: the paper gives their spacing (2 cm) but no tolerance on where
        // each element's magnetic centre sits. Its validation compares the calibrated channels with
        // that known spacing (Sec. 3.3), so the element offsets are part of its 1.0 mm relative
        // position error; 1.5 mm RMS (3-D; 0.9 mm per axis, for cores ~1-2 cm long in a hand-held
        // probe) reproduces it (inferred from that result; 0.5 mm gives 0.38 mm).
        c.fluxgate.element_position_error = 1.5e-3;
        // "orthogonal within ±0.5°" (paper Sec. 3.1), read as each axis within 0.5° of its nominal
        // direction (pairs then within ±1°); the relative orientation error 0.2° RMS (0.01-0.4°,
        // paper Sec. 4.2) is the triad's non-orthogonality as calibrated, and the stricter reading
        // (pairs within ±0.5°) gives 0.125° (inferred from that result).
        c.fluxgate.orthogonality_deg = 1.0;
        // The magnetic centre of a cell is shifted from the beam centre toward the pump side (paper,
        // Discussion: "shifting the center-of-mass of the channel towards the cell wall", which it
        // expects to inflate its OPM–CAD distances); the cells are a few mm deep along the pump
        // beam, so up to half of that (assumed 2 mm, half of a ~4 mm optical path).
        c.opm.centre_shift = 2e-3;
        c.opm.centre_scatter = 0.5e-3;
        // Sensor-holder seating and the cell's place inside the sensor housing: the OPMs sit in
        // printed slots (paper Sec. 2.3), and the Sandia sensors are hand-assembled, the cell on its
        // heater inside the housing; both move all four channels of a sensor together. The
        // calibrated positions scatter about the CAD by 0.9-5.4 mm, mean 2.8 mm (paper Fig. 5C).
        // On the paper's own pipeline (single coils last: the demo's paper rows) the calibrated
        // OPMs sit ~2.4 mm from the truth (the DAC, below; the CAD 3.7 mm), and the OPM-CAD
        // distance is mostly the CAD's own error: 3.5 mm RMS (3-D, ~2 mm per axis: ~1 mm of slot
        // play and ~1.7 mm of cell placement) with 1.5° reproduces it with the other sources (inferred from that result
        // over seeds 2022-2031, whose mean is 2.83 mm; the six sensors' draws scatter, so seeds
        // 2022-2026 alone give 2.20 and 2027-2031 3.45. 3 mm gives 2.49 over the ten seeds, 4 mm
        // 3.17 and 4.5 mm 3.52; 3° instead of 1.5° changes it by < 0.05 mm). Through coilcal's
        // every-response fit, which the paper rows came from before, 3 mm had been enough.
        c.opm.seat_position_error = 3.5e-3;
        c.opm.seat_angle_error_deg = 1.5;
        // Coil-current DAC: the paper suspects its bit resolution limited the OPM excitations and
        // the localization "compared to the fluxgate" (Discussion). 16 bits over ±3 A (a wider
        // driver range than the default; equally ~14.4 effective bits over ±1 A, a 16-bit DAC with
        // its driver's noise) give an LSB of 92 µA against OPM currents of 0.2-2 mA, whose realised
        // amplitudes are then off by a fixed 0-3 % (the same in every session). On the paper's
        // pipeline it is what sets the separate fits apart from the joint ones (a coil's current
        // error pulls a B_x and a B_y channel at one place differently): the largest distance
        // between a channel's joint and separate positions (paper 4.2 mm) is, over seeds
        // 2022-2031, 1.0, 1.9, 3.4 and 3.8 mm at ±1, ±2, ±3 and ±4 A (assumed size, chosen by that row: ±4 A puts the calibrated OPMs 3.8 mm from
        // the truth, as far as the CAD, against 2.4 mm at ±3 A and 0.8 mm at ±1 A). The phantom's
        // joint-over-separate advantage is small and not monotonic in it (separate minus joint
        // -0.03, 0.16, 0.39 and 0.08 mm at ±1-±4 A; at ±3 A the joint fit is the better on each of
        // the ten seeds).
        c.drive.dac_bits = 16;
        c.drive.dac_range = 3.0;
        // The phantom's nine 5-mm coils are hand-wound and glued into a 3D-printed phantom (paper
        // Sec. 2.5, Fig. 6A); the paper compares the fits with the phantom's CAD (3.3 mm, range
        // 1.1-5.7). A coil's magnetic centre is off its CAD place by its winding's eccentricity, its
        // depth in the printed hole and the glue (~1.7 mm per axis), its axis by a few degrees
        // (3 mm RMS 3-D inferred from that result, seeds 2022-2031 on the paper's pipeline: 3.29 mm
        // joint, 3.68 separate; 2.5 mm gives 3.07 / 3.48, 3.5 mm 3.54 / 3.90; 5° assumed).
        c.phantom.position_error = 3e-3;
        c.phantom.moment_error_deg = 5.0;
        // Cross-axis projection error (paper, Methods and Discussion, citing Borna et al. 2021):
        // SERF operation tolerates residual fields up to ±5 nT (Borna et al. 2021), and the paper
        // blames the effect for the phase offsets that made it discard phantom channels and for the
        // joint/separate difference (4.2 mm at most). Within one session it tilts each channel's
        // axis, which the paper's single-coil final fit takes up as the channel's own axis; the
        // phantom session then reads along another tilt, which costs the phantom fits. After each
        // session's field zeroing 3 nT RMS along the pump axis is left (inferred, within that
        // ±5 nT, from the phantom errors on the paper's pipeline over seeds 2022-2031: 2 nT gives
        // 2.74 / 3.15 mm joint / separate, 2.5 nT 3.00 / 3.38, 3 nT 3.29 / 3.68, 3.5 nT 3.64 /
        // 4.04), against a resonance half-width of 15 nT (assumed, typical of Rb SERF cells), with
        // the cross term lagging by 30° at 20 Hz (assumed; the paper discards channels whose phase
        // offset lowers their correlation with the drive below 0.9).
        c.opm.residual_field = 3e-9;
        c.opm.linewidth = 15e-9;
        c.opm.cross_axis_phase_deg = 30.0;
        // The coil fields were mapped in 2019 and the validation and OPM calibration made in 2021
        // (paper, Discussion), the shield opened and degaussed in between. The fluxgate's gains then
        // came out 0.8 % off on average (0.1-1.1 %, paper Sec. 4.2) against its specified 0.1 %: a
        // common change of the coil fields between the mapping and the later sessions explains it.
        // That 0.8 % is one lab's one realisation, so the change is a fixed one, not a draw (a draw
        // of RMS 0.8 % gives |c| ≈ 0.64 % on average, from ~0 to 2 % over seeds): +0.5 %, which with
        // the sessions' own 0.4 % steps (`drift_common`) gives the fluxgate's 0.8 % RMS (inferred
        // from that result, not measured independently).
        c.drive.drift_since_mapping = 0.0;
        c.drive.change_since_mapping = 0.005;
        // Sensor dynamics (issue 24): a zero-field OPM is a first-order low pass, which at the
        // 20 Hz drive and the multiplexed drives (up to ~90 Hz) lags by 8-34° and reads 1-15 % low.
        // 135 Hz is the 3 dB bandwidth the issue quotes for QuSpin's third-generation zero-field
        // OPMs; no datasheet giving it could be found to check it against, so it is that quoted
        // figure, not a verified datasheet value. The cells' linewidths and their electronics'
        // filters differ: ±30 % per channel (assumed, the default spread). No latency: the lock-in
        // reads the phases with none, and a lab that knows its chain's delay gives it.
        c.opm.bandwidth = 135.0;
        c.opm.bandwidth_spread = 0.3;
        c.opm.latency = 0.0;
        c
    }

    /// Reads a TOML file; missing keys take their defaults, unknown keys and ill-typed values are
    /// errors naming the file, line and column. The values are then checked ([`PaperConfig::validate`]);
    /// a value out of range is reported at its line and column, with the key and the allowed range.
    pub fn from_toml_file(path: &Path) -> Result<Self, FileError> {
        let text = coilcal::io::read_text(path)?;
        let config = Self::from_toml_str(path, &text)?;
        config.check().map_err(|(key, why)| {
            let mut err = FileError::new(path, format!("`{key}`: {why}"));
            match value_span(&text, &key) {
                Some(span) => {
                    let (line, column) = line_column(&text, span.start);
                    err = err.at_cell(line, column, None);
                }
                None => err
                    .message
                    .push_str(" (the default value, with the file's other values)"),
            }
            err.with_hint(
                "fix the value; the `PaperConfig` documentation gives the ranges and defaults",
            )
        })?;
        Ok(config)
    }

    /// Parses TOML text (`path` names it in errors), without [`PaperConfig::validate`].
    pub fn from_toml_str(path: &Path, text: &str) -> Result<Self, FileError> {
        toml::from_str(text).map_err(|e| {
            let mut err = FileError::new(path, e.message().trim().to_string());
            if let Some(span) = e.span() {
                let (line, column) = line_column(text, span.start);
                err = err.at_cell(line, column, None);
            }
            err.with_hint("see the `PaperConfig` documentation for the keys and their units")
        })
    }

    /// The configuration as TOML (every key, with its value).
    pub fn to_toml_string(&self) -> String {
        toml::to_string_pretty(self).expect("the configuration serialises to TOML")
    }

    /// Checks the values: positive sizes, coils inside the shield, slots in range, counts bounded (so
    /// that no value makes the simulation allocate or loop without end), and so on.
    pub fn validate(&self) -> Result<(), Error> {
        self.check()
            .map_err(|(key, why)| Error::InvalidOption(format!("`{key}`: {why}")))
    }

    /// [`PaperConfig::validate`]'s checks, in order; the error is (the offending key, what is
    /// wrong).
    fn check(&self) -> Result<(), (String, String)> {
        self.check_signs()?;
        self.check_ranges()?;
        self.check_coils()?;
        self.check_counts()?;
        self.check_choices()?;
        self.check_drive()?;
        self.recording.check(&self.drive)
    }

    /// The sizes that must be finite and positive, and the errors and spreads that must be
    /// finite and ≥ 0.
    fn check_signs(&self) -> Result<(), (String, String)> {
        let positive = [
            ("shield.radius", self.shield.radius),
            ("shield.length", self.shield.length),
            ("coils.form_radius", self.coils.form_radius),
            ("coils.saddle_width_deg", self.coils.saddle_width_deg),
            ("array.radius", self.array.radius),
            ("array.pitch", self.array.pitch),
            ("opm.gain", self.opm.gain),
            ("opm.cell_spacing", self.opm.cell_spacing),
            ("opm.drive_peak", self.opm.drive_peak),
            ("opm.linewidth", self.opm.linewidth),
            ("fluxgate.gain", self.fluxgate.gain),
            ("fluxgate.spacing", self.fluxgate.spacing),
            ("fluxgate.drive_peak", self.fluxgate.drive_peak),
            ("drive.frequency", self.drive.frequency),
            ("drive.window", self.drive.window),
            ("drive.dac_range", self.drive.dac_range),
            ("drive.dac_rate", self.drive.dac_rate),
            ("phantom.depth", self.phantom.depth),
            ("phantom.pitch", self.phantom.pitch),
            ("phantom.moment", self.phantom.moment),
            ("phantom.window", self.phantom.window),
        ];
        for (key, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return bad(
                    key,
                    format!("must be finite and positive, got {}", fmt_num(v)),
                );
            }
        }
        let non_negative = [
            ("coils.winding_error", self.coils.winding_error),
            ("opm.gain_spread", self.opm.gain_spread),
            ("drive.drift_common", self.drive.drift_common),
            ("drive.drift_per_coil", self.drive.drift_per_coil),
            ("drive.drift_since_mapping", self.drive.drift_since_mapping),
            ("opm.axis_error_deg", self.opm.axis_error_deg),
            ("opm.seat_position_error", self.opm.seat_position_error),
            ("opm.seat_angle_error_deg", self.opm.seat_angle_error_deg),
            ("opm.centre_scatter", self.opm.centre_scatter),
            ("opm.noise", self.opm.noise),
            ("opm.residual_field", self.opm.residual_field),
            ("opm.bandwidth", self.opm.bandwidth),
            ("opm.bandwidth_spread", self.opm.bandwidth_spread),
            ("opm.latency", self.opm.latency),
            ("phantom.position_error", self.phantom.position_error),
            ("phantom.moment_error_deg", self.phantom.moment_error_deg),
            ("fluxgate.gain_error", self.fluxgate.gain_error),
            (
                "fluxgate.orthogonality_deg",
                self.fluxgate.orthogonality_deg,
            ),
            (
                "fluxgate.element_position_error",
                self.fluxgate.element_position_error,
            ),
            ("fluxgate.noise", self.fluxgate.noise),
            (
                "fluxgate.placement_position_error",
                self.fluxgate.placement_position_error,
            ),
            (
                "fluxgate.placement_angle_error_deg",
                self.fluxgate.placement_angle_error_deg,
            ),
            (
                "fluxgate.mapping_offset_radius",
                self.fluxgate.mapping_offset_radius,
            ),
        ];
        for (key, v) in non_negative {
            if !(v.is_finite() && v >= 0.0) {
                return bad(key, format!("must be finite and ≥ 0, got {}", fmt_num(v)));
            }
        }
        Ok(())
    }

    /// The values with a range of their own: a finite cross-axis phase, a change since the
    /// mapping within ±0.5, a shield permeability ≥ 1, relative spreads below 1.
    fn check_ranges(&self) -> Result<(), (String, String)> {
        if !self.opm.cross_axis_phase_deg.is_finite() {
            return bad(
                "opm.cross_axis_phase_deg",
                format!(
                    "must be finite, got {}",
                    fmt_num(self.opm.cross_axis_phase_deg)
                ),
            );
        }
        if !(self.drive.change_since_mapping.is_finite()
            && self.drive.change_since_mapping.abs() < 0.5)
        {
            return bad(
                "drive.change_since_mapping",
                format!(
                    "must be finite and within ±0.5 (a relative change), got {}",
                    fmt_num(self.drive.change_since_mapping)
                ),
            );
        }
        if !(self.shield.relative_permeability.is_finite()
            && self.shield.relative_permeability >= 1.0)
        {
            return bad(
                "shield.relative_permeability",
                format!(
                    "must be ≥ 1, got {}",
                    fmt_num(self.shield.relative_permeability)
                ),
            );
        }
        for (key, v) in [
            ("opm.gain_spread", self.opm.gain_spread),
            ("opm.bandwidth_spread", self.opm.bandwidth_spread),
            ("fluxgate.gain_error", self.fluxgate.gain_error),
        ] {
            if v >= 1.0 {
                return bad(
                    key,
                    format!("must be in [0, 1) (a relative spread), got {}", fmt_num(v)),
                );
            }
        }
        Ok(())
    }

    /// The coils' geometry: inside the shield (radius and |z|), saddle edges increasing, one
    /// azimuth per saddle row, saddles of a row not overlapping.
    fn check_coils(&self) -> Result<(), (String, String)> {
        let c = &self.coils;
        let margin = 4.0 * c.winding_error + 1e-3;
        if c.form_radius + margin >= self.shield.radius {
            return bad(
                "coils.form_radius",
                format!(
                    "{} m leaves no room inside the shield radius {} m",
                    c.form_radius, self.shield.radius
                ),
            );
        }
        let half = 0.5 * self.shield.length - margin;
        if c.saddle_z_edges.len() < 2 || c.saddle_z_edges.windows(2).any(|w| w[1] <= w[0]) {
            return bad(
                "coils.saddle_z_edges",
                "needs at least 2 strictly increasing values".into(),
            );
        }
        for (key, zs) in [
            ("coils.saddle_z_edges", &c.saddle_z_edges),
            ("coils.loop_z", &c.loop_z),
        ] {
            if let Some(z) = zs.iter().find(|z| !z.is_finite() || z.abs() >= half) {
                return bad(
                    key,
                    format!(
                        "coils must lie inside the shield, |z| < {half:.3} m; got {} m",
                        fmt_num(*z)
                    ),
                );
            }
        }
        if c.row_azimuth_deg.len() != c.saddle_z_edges.len() - 1 {
            return bad(
                "coils.row_azimuth_deg",
                format!(
                    "needs one value per saddle row ({}), got {}",
                    c.saddle_z_edges.len() - 1,
                    c.row_azimuth_deg.len()
                ),
            );
        }
        if c.saddle_width_deg >= 90.0 {
            return bad(
                "coils.saddle_width_deg",
                "saddles of a row would overlap (must be below 90)".into(),
            );
        }
        Ok(())
    }

    /// The counts that size allocations and loops, bounded far above any useful value.
    fn check_counts(&self) -> Result<(), (String, String)> {
        let c = &self.coils;
        let counts = [
            ("coils.arc_segments", c.arc_segments, 1, MAX_SEGMENTS),
            ("coils.loop_sides", c.loop_sides, 3, MAX_SEGMENTS),
            (
                "coils.saddle_z_edges",
                c.saddle_z_edges.len(),
                2,
                MAX_SADDLE_ROWS + 1,
            ),
            ("coils.loop_z", c.loop_z.len(), 0, MAX_LOOPS),
            (
                "fluxgate.mapping_depths",
                self.fluxgate.mapping_depths.len(),
                1,
                MAX_PLACEMENT_COUNT,
            ),
            (
                "fluxgate.mapping_offsets",
                self.fluxgate.mapping_offsets,
                1,
                MAX_PLACEMENT_COUNT,
            ),
            (
                "fluxgate.validation",
                self.fluxgate.validation.len(),
                0,
                MAX_PLACEMENT_COUNT,
            ),
        ];
        for (key, n, lo, hi) in counts {
            if !(lo..=hi).contains(&n) {
                return bad(key, format!("must be from {lo} to {hi}, got {n}"));
            }
        }
        Ok(())
    }

    /// The names and slots chosen: broken coils that exist (not all of them), empty slots in
    /// 1..=9 without repeats (not all), validation placements in a slot with finite depth and
    /// roll, 9 phantom azimuths.
    fn check_choices(&self) -> Result<(), (String, String)> {
        let c = &self.coils;
        let names = coil_names(c);
        for b in &c.broken {
            if !names.contains(b) {
                return bad(
                    "coils.broken",
                    format!("no coil `{b}`; the coils are {}", names.join(", ")),
                );
            }
        }
        if names.len() <= c.broken.len() {
            return bad("coils.broken", "every coil is broken".into());
        }
        let mut seen = std::collections::HashSet::new();
        for &s in &self.array.empty_slots {
            if !(1..=9).contains(&s) || !seen.insert(s) {
                return bad(
                    "array.empty_slots",
                    format!("slot {s} is out of 1..=9 or repeated"),
                );
            }
        }
        if self.array.empty_slots.len() == 9 {
            return bad("array.empty_slots", "no slot left for an OPM".into());
        }

        for v in &self.fluxgate.validation {
            if !(1..=9).contains(&v.slot) || !v.depth.is_finite() || !v.roll_deg.is_finite() {
                return bad(
                    "fluxgate.validation",
                    format!(
                        "slot {} must be in 1..=9 with finite depth and roll",
                        v.slot
                    ),
                );
            }
        }
        if self.phantom.azimuth_deg.len() != 9 {
            return bad(
                "phantom.azimuth_deg",
                format!("needs 9 values, got {}", self.phantom.azimuth_deg.len()),
            );
        }
        Ok(())
    }

    /// The drive's DAC: at most 52 bits, an integer number (8 to
    /// [`MAX_DAC_SAMPLES_PER_PERIOD`]) of samples per drive period.
    fn check_drive(&self) -> Result<(), (String, String)> {
        if self.drive.dac_bits > 52 {
            return bad("drive.dac_bits", "at most 52".into());
        }
        let n = self.drive.dac_rate / self.drive.frequency;
        if !(n.round() >= 8.0 && (n - n.round()).abs() < 1e-9) {
            return bad(
                "drive.dac_rate",
                format!(
                    "must be an integer multiple (≥ 8) of drive.frequency, got {} samples per period",
                    fmt_num(n)
                ),
            );
        }
        if n > MAX_DAC_SAMPLES_PER_PERIOD as f64 {
            return bad(
                "drive.dac_rate",
                format!(
                    "makes {} DAC samples per drive period; at most {MAX_DAC_SAMPLES_PER_PERIOD} \
                     (lower drive.dac_rate or raise drive.frequency)",
                    fmt_num(n)
                ),
            );
        }
        Ok(())
    }
}

/// A failed check of `key`: (the key, what is wrong).
fn bad(key: &str, why: String) -> Result<(), (String, String)> {
    Err((key.to_string(), why))
}

/// Most segments of a saddle arc or sides of a circular coil's polygon.
pub const MAX_SEGMENTS: usize = 10_000;
/// Most saddle rows (4 saddles each).
pub const MAX_SADDLE_ROWS: usize = 64;
/// Most coaxial circular coils.
pub const MAX_LOOPS: usize = 256;
/// Most mapping depths, lateral offsets per depth, or validation placements.
pub const MAX_PLACEMENT_COUNT: usize = 1000;
/// Most DAC samples per drive period (`drive.dac_rate / drive.frequency`).
pub const MAX_DAC_SAMPLES_PER_PERIOD: usize = 1_000_000;

/// The byte range of the value of the dotted `key` (e.g. `coils.arc_segments`) in TOML `text`, if
/// the file sets it.
fn value_span(text: &str, key: &str) -> Option<std::ops::Range<usize>> {
    let root = toml::de::DeTable::parse(text).ok()?;
    let mut table = root.get_ref();
    let mut parts = key.split('.').peekable();
    while let Some(part) = parts.next() {
        let (_, value) = table.iter().find(|(k, _)| k.get_ref().as_ref() == part)?;
        if parts.peek().is_none() {
            return Some(value.span());
        }
        match value.get_ref() {
            toml::de::DeValue::Table(t) => table = t,
            _ => return None,
        }
    }
    None
}

/// 1-based line and character column of byte `offset` in `text`.
fn line_column(text: &str, offset: usize) -> (usize, usize) {
    let mut offset = offset.min(text.len());
    while !text.is_char_boundary(offset) {
        offset -= 1;
    }
    let before = &text[..offset];
    let line = before.matches('\n').count() + 1;
    let column = before.rsplit('\n').next().map_or(0, |l| l.chars().count()) + 1;
    (line, column)
}

/// Names of all coils the configuration makes (broken ones included), in order.
fn coil_names(c: &CoilsConfig) -> Vec<String> {
    let n = 4 * (c.saddle_z_edges.len().saturating_sub(1)) + c.loop_z.len();
    (1..=n).map(|i| format!("coil{i:02}")).collect()
}

// ---------------------------------------------------------------------------------------- randomness

/// Random stream `id` of `seed`: a ChaCha8 generator seeded by `seed` on its own stream.
pub fn stream(seed: u64, id: u64) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(id);
    rng
}

const STREAM_COILS: u64 = 1;
const STREAM_FLUXGATE: u64 = 2;
const STREAM_MAPPING_POSE: u64 = 3;
const STREAM_MAPPING_NOISE: u64 = 4;
const STREAM_VALIDATION_POSE: u64 = 5;
const STREAM_VALIDATION_NOISE: u64 = 6;
const STREAM_OPM: u64 = 7;
const STREAM_OPM_NOISE: u64 = 8;
const STREAM_PHANTOM_NOISE: u64 = 9;
const STREAM_PHANTOM: u64 = 10;
/// Session drift steps: stream STREAM_DRIFT + step.
const STREAM_DRIFT: u64 = 100;
/// Residual fields of the OPM cells in a session: stream STREAM_RESIDUAL + session.
const STREAM_RESIDUAL: u64 = 200;
/// The OPM channels' cut-off frequencies (a stream of its own, so that switching the dynamics on
/// changes no other draw).
const STREAM_DYNAMICS: u64 = 300;
/// The session of the phantom measurement (after the OPM calibration's four).
pub(crate) const PHANTOM_SESSION: u64 = 7;
/// Added to a noise stream for the excitations (the single coils use the stream itself).
const EXCITATION_STREAM_OFFSET: u64 = 1 << 32;

fn normal3(rng: &mut ChaCha8Rng, sd: f64) -> Vec3 {
    Vec3::from_fn(|_, _| rng.sample::<f64, _>(StandardNormal)) * sd
}

fn normal(rng: &mut ChaCha8Rng, sd: f64) -> f64 {
    rng.sample::<f64, _>(StandardNormal) * sd
}

/// A random rotation by a small angle: rotation vector with RMS length `rms` (rad, 3-D).
fn small_rotation(rng: &mut ChaCha8Rng, rms: f64) -> Mat3 {
    let v = normal3(rng, rms / 3f64.sqrt());
    *nalgebra::Rotation3::new(v).matrix()
}

/// `axis` tilted by a random angle: perpendicular Gaussian components of sd `rms/√2` (RMS angle `rms`).
fn tilt_gaussian(rng: &mut ChaCha8Rng, axis: &Vec3, rms: f64) -> Vec3 {
    let (u, v) = perpendicular(axis);
    let (a, b) = (
        normal(rng, rms / 2f64.sqrt()),
        normal(rng, rms / 2f64.sqrt()),
    );
    (axis + (u * a + v * b)).normalize()
}

/// `axis` tilted by an angle uniform in [0, max] (rad) in a uniform direction.
fn tilt_uniform(rng: &mut ChaCha8Rng, axis: &Vec3, max: f64) -> Vec3 {
    let (u, v) = perpendicular(axis);
    let angle = rng.random_range(0.0..=1.0) * max;
    let phi = rng.random_range(0.0..2.0 * PI);
    (axis * angle.cos() + (u * phi.cos() + v * phi.sin()) * angle.sin()).normalize()
}

fn perpendicular(n: &Vec3) -> (Vec3, Vec3) {
    let a = if n.x.abs() < 0.9 {
        Vec3::x()
    } else {
        Vec3::y()
    };
    let u = (a - n * n.dot(&a)).normalize();
    (u, n.cross(&u))
}

// ------------------------------------------------------------------------------------------- coils

/// Builds one winding with its shield images; `kappa` the image strength.
fn with_images(vertices: Vec<Vec3>, shield: &ShieldConfig) -> Superposition {
    let mu = shield.relative_permeability;
    let kappa = (mu - 1.0) / (mu + 1.0);
    let rs2 = shield.radius * shield.radius;
    let half = 0.5 * shield.length;
    let invert = |v: &Vec3| {
        let rho = v.x.hypot(v.y);
        let f = rs2 / (rho * rho);
        Vec3::new(v.x * f, v.y * f, v.z)
    };
    let mirror = |v: &Vec3, plane: f64| Vec3::new(v.x, v.y, 2.0 * plane - v.z);
    let mut s = Superposition::new();
    let wall: Vec<Vec3> = vertices.iter().map(invert).collect();
    if kappa > 0.0 {
        s.push(Polyline::new(wall.clone(), true, kappa));
        if shield.end_caps {
            for plane in [half, -half] {
                let cap: Vec<Vec3> = vertices.iter().map(|v| mirror(v, plane)).collect();
                s.push(Polyline::new(cap, true, kappa));
                let cap_wall: Vec<Vec3> = wall.iter().map(|v| mirror(v, plane)).collect();
                s.push(Polyline::new(cap_wall, true, kappa * kappa));
            }
        }
    }
    s.push(Polyline::new(vertices, true, 1.0));
    s
}

/// The windings of every coil (broken ones included), with their winding errors, as vertex lists.
fn windings(c: &CoilsConfig, rng: &mut ChaCha8Rng) -> Vec<Vec<Vec3>> {
    let r = c.form_radius;
    let half_width = 0.5 * c.saddle_width_deg.to_radians();
    let mut out = Vec::new();
    for (row, z) in c.saddle_z_edges.windows(2).enumerate() {
        for k in 0..4 {
            let phic = (c.row_azimuth_deg[row] + 90.0 * k as f64).to_radians();
            let (pa, pb) = (phic - half_width, phic + half_width);
            let at = |phi: f64, z: f64| Vec3::new(r * phi.cos(), r * phi.sin(), z);
            let n = c.arc_segments;
            let mut v = Vec::with_capacity(2 * n + 2);
            // Bottom arc φ_a → φ_b, up at φ_b, top arc back, down at φ_a (closing segment): the
            // moment points outward (+ρ̂ at φ_c).
            for i in 0..=n {
                v.push(at(pa + (pb - pa) * i as f64 / n as f64, z[0]));
            }
            for i in 0..=n {
                v.push(at(pb - (pb - pa) * i as f64 / n as f64, z[1]));
            }
            out.push(v);
        }
    }
    for &z in &c.loop_z {
        let n = c.loop_sides;
        out.push(
            (0..n)
                .map(|i| {
                    let phi = 2.0 * PI * i as f64 / n as f64;
                    Vec3::new(r * phi.cos(), r * phi.sin(), z)
                })
                .collect(),
        );
    }
    let sd = c.winding_error / 3f64.sqrt();
    for w in &mut out {
        let shift = normal3(rng, sd);
        for v in w.iter_mut() {
            *v += shift + normal3(rng, sd);
        }
    }
    out
}

// ------------------------------------------------------------------------------------------- array

/// One slot of the sensor-array holder.
#[derive(Clone, Debug, PartialEq)]
pub struct Slot {
    /// 1-based slot number.
    pub number: usize,
    /// Cell-layer centre (m).
    pub centre: Vec3,
    /// Outward normal (the OPM's optical axis, the fluxgate's axis).
    pub normal: Vec3,
    /// First tangential axis (OPM B_x).
    pub e1: Vec3,
    /// Second tangential axis e2 = n × e1 (OPM B_y).
    pub e2: Vec3,
    /// The OPM in it (`S1`…), or `None` if empty.
    pub sensor: Option<String>,
}

fn slots(a: &ArrayConfig) -> Vec<Slot> {
    let centre = Vec3::from(a.centre);
    let head = centre - Vec3::y() * a.radius;
    let mut out = Vec::new();
    let mut next = 1;
    for j in -1..=1 {
        for i in -1..=1 {
            let number = out.len() + 1;
            let n = (Vec3::y() * a.radius
                + Vec3::x() * (i as f64 * a.pitch)
                + Vec3::z() * (j as f64 * a.pitch))
                .normalize();
            let e1 = (Vec3::x() - n * n.x).normalize();
            let e2 = n.cross(&e1);
            let sensor = (!a.empty_slots.contains(&number)).then(|| {
                next += 1;
                format!("S{}", next - 1)
            });
            out.push(Slot {
                number,
                centre: head + n * a.radius,
                normal: n,
                e1,
                e2,
                sensor,
            });
        }
    }
    out
}

/// A phantom dipole.
#[derive(Clone, Debug, PartialEq)]
pub struct PhantomSource {
    /// Name (`dip1`…`dip9`).
    pub name: String,
    /// Position (m).
    pub position: Vec3,
    /// Moment (A m²).
    pub moment: Vec3,
}

// ---------------------------------------------------------------------------------------- fluxgate

/// The true fluxgate instrument, in its own frame (nominal: element k at (0, 0, (k − 1)·spacing)
/// with axis e_k).
#[derive(Clone, Debug)]
struct Probe {
    offsets: [Vec3; 3],
    axes: [Vec3; 3],
    gains: [f64; 3],
}

/// A rigid pose: frame → mapping frame, r ↦ rotation·r + translation.
#[derive(Clone, Copy, Debug)]
struct Pose {
    rotation: Mat3,
    translation: Vec3,
}

impl Pose {
    fn nominal(slot: &Slot, depth: f64, lateral: Vec3, roll: f64) -> Pose {
        let u = slot.e1 * roll.cos() + slot.e2 * roll.sin();
        let v = slot.normal.cross(&u);
        Pose {
            rotation: Mat3::from_columns(&[u, v, slot.normal]),
            translation: slot.centre + slot.normal * depth + lateral,
        }
    }

    /// This pose disturbed by a rotation about its origin and a displacement.
    fn disturbed(&self, rng: &mut ChaCha8Rng, position_rms: f64, angle_rms: f64) -> Pose {
        let r = small_rotation(rng, angle_rms);
        Pose {
            rotation: r * self.rotation,
            translation: self.translation + normal3(rng, position_rms / 3f64.sqrt()),
        }
    }
}

/// The working coils (the broken ones left out), each at 1 A: with the shield's images, and the
/// same windings in free space.
fn coil_sets(config: &PaperConfig) -> (CoilSet, CoilSet) {
    let all_names = coil_names(&config.coils);
    let wind = windings(&config.coils, &mut stream(config.seed, STREAM_COILS));
    let mut names = Vec::new();
    let mut shielded = Vec::new();
    let mut free = Vec::new();
    for (name, w) in all_names.iter().zip(wind) {
        if config.coils.broken.contains(name) {
            continue;
        }
        names.push(name.clone());
        free.push(Superposition::new().with(Polyline::new(w.clone(), true, 1.0)));
        shielded.push(with_images(w, &config.shield));
    }
    let coils = CoilSet {
        names: names.clone(),
        coils: shielded,
    };
    (coils, CoilSet { names, coils: free })
}

impl Probe {
    /// The instrument as built: element k at (k − 1)·spacing along z, off by its position error;
    /// its axis e_k tilted by up to half the orthogonality error; its gain off by up to the gain
    /// error.
    fn built(fg: &FluxgateConfig, rng: &mut ChaCha8Rng) -> Probe {
        let mut p = Probe {
            offsets: [Vec3::zeros(); 3],
            axes: [Vec3::x(), Vec3::y(), Vec3::z()],
            gains: [fg.gain; 3],
        };
        for k in 0..3 {
            p.offsets[k] = Vec3::z() * (fg.spacing * (k as f64 - 1.0))
                + normal3(rng, fg.element_position_error / 3f64.sqrt());
            p.axes[k] = tilt_uniform(rng, &p.axes[k], 0.5 * fg.orthogonality_deg.to_radians());
            p.gains[k] = fg.gain * (1.0 + fg.gain_error * rng.random_range(-1.0..=1.0));
        }
        p
    }

    /// The probe's three channels `NAME-x`, `NAME-y`, `NAME-z` at `pose`, their gains times
    /// `gain_scale`.
    fn placed(&self, pose: &Pose, name: &str, gain_scale: f64) -> Vec<TrueChannel> {
        (0..3)
            .map(|k| TrueChannel {
                name: format!("{name}-{}", ["x", "y", "z"][k]),
                sensor: format!("{name}-{}", ["x", "y", "z"][k]),
                position: pose.rotation * self.offsets[k] + pose.translation,
                axis: pose.rotation * self.axes[k],
                gain: self.gains[k] * gain_scale,
            })
            .collect()
    }
}

/// The probe's nominal elements: offsets (k − 1)·spacing along z, axes e_k.
fn nominal_elements(fg: &FluxgateConfig) -> ([Vec3; 3], [Vec3; 3]) {
    (
        [-1.0, 0.0, 1.0].map(|k| Vec3::z() * (fg.spacing * k)),
        [Vec3::x(), Vec3::y(), Vec3::z()],
    )
}

/// The mapping's placements of the probe, per slot, depth and offset (rolled by 2π o / offsets +
/// 30° per depth, off the slot's axis by the offset radius): each element's nominal (position,
/// axis, placement name), and the true channels of each placement disturbed by the placement
/// errors (gains relative to the nominal one).
fn mapping_poses(
    fg: &FluxgateConfig,
    slots: &[Slot],
    probe: &Probe,
    rng: &mut ChaCha8Rng,
) -> (Vec<(Vec3, Vec3, String)>, Vec<TrueChannel>) {
    let (nominal_offsets, nominal_axes) = nominal_elements(fg);
    let angle_rms = fg.placement_angle_error_deg.to_radians();
    let mut nominal_readings: Vec<(Vec3, Vec3, String)> = Vec::new();
    let mut mapping_truth = Vec::new();
    let mut p = 0;
    for slot in slots {
        for (d, &depth) in fg.mapping_depths.iter().enumerate() {
            for o in 0..fg.mapping_offsets {
                p += 1;
                let roll = 2.0 * PI * o as f64 / fg.mapping_offsets as f64
                    + (30.0f64).to_radians() * d as f64;
                let lateral =
                    (slot.e1 * roll.cos() + slot.e2 * roll.sin()) * fg.mapping_offset_radius;
                let nominal = Pose::nominal(slot, depth, lateral, roll);
                let truth = nominal.disturbed(rng, fg.placement_position_error, angle_rms);
                let name = format!("p{p:03}");
                for k in 0..3 {
                    nominal_readings.push((
                        nominal.rotation * nominal_offsets[k] + nominal.translation,
                        nominal.rotation * nominal_axes[k],
                        name.clone(),
                    ));
                }
                mapping_truth.extend(probe.placed(&truth, &name, 1.0 / fg.gain));
            }
        }
    }
    (nominal_readings, mapping_truth)
}

/// The validation placements `FG1`, `FG2`, …: the probe's true channels (disturbed by the
/// placement errors) and where the holder and the probe's specification put them (nominal pose,
/// elements and gain).
fn validation_placements(
    fg: &FluxgateConfig,
    slots: &[Slot],
    probe: &Probe,
    rng: &mut ChaCha8Rng,
) -> (Vec<TrueChannel>, Vec<TrueChannel>) {
    let (nominal_offsets, nominal_axes) = nominal_elements(fg);
    let angle_rms = fg.placement_angle_error_deg.to_radians();
    let mut fluxgate = Vec::new();
    let mut fluxgate_nominal = Vec::new();
    for (i, v) in fg.validation.iter().enumerate() {
        let nominal = Pose::nominal(
            &slots[v.slot - 1],
            v.depth,
            Vec3::zeros(),
            v.roll_deg.to_radians(),
        );
        let truth = nominal.disturbed(rng, fg.placement_position_error, angle_rms);
        fluxgate.extend(probe.placed(&truth, &format!("FG{}", i + 1), 1.0));
        fluxgate_nominal.extend((0..3).map(|k| TrueChannel {
            name: format!("FG{}-{}", i + 1, ["x", "y", "z"][k]),
            sensor: format!("FG{}-{}", i + 1, ["x", "y", "z"][k]),
            position: nominal.rotation * nominal_offsets[k] + nominal.translation,
            axis: nominal.rotation * nominal_axes[k],
            gain: fg.gain,
        }));
    }
    (fluxgate, fluxgate_nominal)
}

/// The phantom's dipoles where the drawing puts them: a 3 × 3 grid of pitch `phantom.pitch`,
/// `phantom.depth` below the array's centre, each moment at its azimuth and the common elevation.
fn phantom_cad(config: &PaperConfig) -> Vec<PhantomSource> {
    let ph = &config.phantom;
    let centre = Vec3::from(config.array.centre) - Vec3::y() * ph.depth;
    let el = ph.elevation_deg.to_radians();
    (0..9)
        .map(|s| {
            let (i, j) = ((s % 3) as f64 - 1.0, (s / 3) as f64 - 1.0);
            let az = ph.azimuth_deg[s].to_radians();
            let dir =
                (Vec3::x() * az.cos() + Vec3::z() * az.sin()) * el.cos() + Vec3::y() * el.sin();
            PhantomSource {
                name: format!("dip{}", s + 1),
                position: centre + (Vec3::x() * i + Vec3::z() * j) * ph.pitch,
                moment: dir * ph.moment,
            }
        })
        .collect()
}

/// Hand-wound coils glued into a printed phantom: each of `cad` off its place and tilted.
fn phantom_as_built(
    ph: &PhantomConfig,
    cad: &[PhantomSource],
    rng: &mut ChaCha8Rng,
) -> Vec<PhantomSource> {
    cad.iter()
        .map(|c| {
            let shift = normal3(rng, ph.position_error / 3f64.sqrt());
            let axis = c.moment.normalize();
            let tilted = tilt_gaussian(rng, &axis, ph.moment_error_deg.to_radians());
            PhantomSource {
                name: c.name.clone(),
                position: c.position + shift,
                moment: tilted * c.moment.norm(),
            }
        })
        .collect()
}

// --------------------------------------------------------------------------------------------- lab

/// The simulated lab of the paper (module docs).
pub struct PaperLab {
    /// The configuration it was built from.
    pub config: PaperConfig,
    /// The working coils (broken ones left out), each with its shield images, at 1 A.
    pub coils: CoilSet,
    /// The same windings in free space: what a Biot–Savart CAD model would predict.
    pub free_space_coils: CoilSet,
    /// The nine slots of the holder.
    pub slots: Vec<Slot>,
    /// The fluxgate mapping (nominal positions and axes, fields at the true ones; T/A).
    pub mapping: Mapping,
    /// The true geometry of each mapping reading (gain relative to the nominal one, so 1 ± 0.1 %).
    pub mapping_truth: Vec<TrueChannel>,
    /// The 18 fluxgate validation channels (truth; gains in V/T).
    pub fluxgate: Vec<TrueChannel>,
    /// The 18 fluxgate validation channels where the holder and the probe's specification put them
    /// (nominal pose, elements 2 cm apart with orthogonal axes, nominal gain): the "known" geometry
    /// a lab can compare its calibration with, off the truth by the placement and probe errors.
    pub fluxgate_nominal: Vec<TrueChannel>,
    /// The 48 OPM channels (truth).
    pub opm: Vec<TrueChannel>,
    /// The OPM CAD geometry and sessions (channels.tsv rows).
    pub opm_cad: Vec<ChannelInfo>,
    /// Each OPM channel's frequency response, in the order of `opm` (all instant when
    /// `opm.bandwidth` is 0): what every raw recording of the channel is read through.
    pub opm_response: Vec<SensorResponse>,
    /// The phantom dipoles (truth).
    pub phantom: Vec<PhantomSource>,
    /// The phantom's CAD: the dipoles where the drawing puts them (equal to `phantom` when
    /// `phantom.position_error` and `phantom.moment_error_deg` are 0).
    pub phantom_cad: Vec<PhantomSource>,
    /// Field of each coil at each nominal mapping position, for the drive levels: `[coil][point]`.
    drive_fields: Vec<Vec<Vec3>>,
}

/// A current pattern: name, per-coil currents in the lab's coil order, and whether it is a single coil.
pub(crate) struct Pattern {
    pub(crate) name: String,
    pub(crate) currents: Vec<f64>,
}

/// How an instrument's responses are drawn ([`PaperLab::fluxgate_responses`],
/// [`PaperLab::opm_responses`]): the drives' peak field at it (T), its noise density (T/√Hz), and
/// the random stream of its noise.
#[derive(Clone, Copy)]
struct Readout {
    peak: f64,
    noise_density: f64,
    noise_stream: u64,
}

impl PaperLab {
    /// Builds the lab, deterministic from `config.seed`: the coils (with the shield's images, and
    /// in free space), the holder's slots, the fluxgate probe as built, its mapping and validation
    /// placements, the OPMs, the phantom, and the mapping's readings.
    ///
    /// # Errors
    /// [`Error::InvalidOption`] if the configuration fails [`PaperConfig::validate`].
    pub fn new(config: &PaperConfig) -> Result<Self, Error> {
        config.validate()?;
        let seed = config.seed;
        let (coils, free_space_coils) = coil_sets(config);
        let slots = slots(&config.array);
        let fg = &config.fluxgate;
        let probe = Probe::built(fg, &mut stream(seed, STREAM_FLUXGATE));
        let (nominal_readings, mapping_truth) =
            mapping_poses(fg, &slots, &probe, &mut stream(seed, STREAM_MAPPING_POSE));
        let drive_points: Vec<Vec3> = nominal_readings.iter().map(|r| r.0).collect();
        let drive_fields: Vec<Vec<Vec3>> = (0..coils.names.len())
            .map(|c| drive_points.iter().map(|p| coils.field(c, p)).collect())
            .collect();
        let (fluxgate, fluxgate_nominal) = validation_placements(
            fg,
            &slots,
            &probe,
            &mut stream(seed, STREAM_VALIDATION_POSE),
        );
        let (opm, opm_cad) = opm_channels(&config.opm, &slots, &mut stream(seed, STREAM_OPM));
        let opm_response =
            opm_responses(&config.opm, opm.len(), &mut stream(seed, STREAM_DYNAMICS));
        let phantom_cad = phantom_cad(config);
        let phantom = phantom_as_built(
            &config.phantom,
            &phantom_cad,
            &mut stream(seed, STREAM_PHANTOM),
        );
        let mut lab = PaperLab {
            config: config.clone(),
            coils,
            free_space_coils,
            slots,
            mapping: Mapping {
                positions: vec![],
                axes: vec![],
                placements: None,
                coils: vec![],
                values: vec![],
            },
            mapping_truth,
            fluxgate,
            fluxgate_nominal,
            opm,
            opm_cad,
            opm_response,
            phantom,
            phantom_cad,
            drive_fields,
        };
        lab.mapping = lab.make_mapping(nominal_readings)?;
        let sessions = lab.opm_sessions();
        for (c, s) in lab.opm_cad.iter_mut().zip(sessions) {
            c.session = Some(s);
        }
        Ok(lab)
    }

    /// The mapping: per reading and coil, (fluxgate output / nominal gain) / nominal current (T/A).
    fn make_mapping(&self, nominal: Vec<(Vec3, Vec3, String)>) -> Result<Mapping, Error> {
        let fg = &self.config.fluxgate;
        let singles = self.single_patterns();
        let noise_t = fg.noise / self.config.drive.window.sqrt();
        let mut rng = stream(self.config.seed, STREAM_MAPPING_NOISE);
        let fields = self.fields_at(&self.mapping_truth);
        let mut values = vec![vec![0.0; singles.len()]; self.mapping_truth.len()];
        for (c, p) in singles.iter().enumerate() {
            let (scale, realised) = self.drive(p, fg.drive_peak)?;
            for (r, ch) in self.mapping_truth.iter().enumerate() {
                let b: Vec3 = fields[r].iter().zip(&realised).map(|(f, i)| f * *i).sum();
                values[r][c] = ch.gain * ch.axis.dot(&b) + normal(&mut rng, noise_t / scale);
            }
        }
        Ok(Mapping {
            positions: nominal.iter().map(|r| r.0).collect(),
            axes: nominal.iter().map(|r| r.1).collect(),
            placements: Some(nominal.into_iter().map(|r| r.2).collect()),
            coils: self.coils.names.clone(),
            values,
        })
    }

    pub(crate) fn single_patterns(&self) -> Vec<Pattern> {
        let n = self.coils.names.len();
        (0..n)
            .map(|c| Pattern {
                name: self.coils.names[c].clone(),
                currents: (0..n).map(|j| if j == c { 1.0 } else { 0.0 }).collect(),
            })
            .collect()
    }

    pub(crate) fn excitation_patterns(&self, exc: &Excitations) -> Result<Vec<Pattern>, Error> {
        let mut index = Vec::new();
        for coil in &exc.coils {
            match self.coils.names.iter().position(|n| n == coil) {
                Some(i) => index.push(i),
                None => {
                    return Err(Error::Inconsistent(format!(
                    "excitations name coil `{coil}`, which this lab does not drive (its coils: {})",
                    self.coils.names.join(", ")
                )))
                }
            }
        }
        Ok(exc
            .names
            .iter()
            .zip(&exc.currents)
            .map(|(name, row)| {
                let mut currents = vec![0.0; self.coils.names.len()];
                for (j, &i) in index.iter().enumerate() {
                    currents[i] += row[j];
                }
                Pattern {
                    name: name.clone(),
                    currents,
                }
            })
            .collect())
    }

    /// The drive of a pattern at `peak`: the scale s (pattern · s is driven), and the realised
    /// currents divided by s (what the reported response corresponds to).
    pub(crate) fn drive(&self, p: &Pattern, peak: f64) -> Result<(f64, Vec<f64>), Error> {
        let max = (0..self.drive_fields[0].len())
            .map(|k| {
                p.currents
                    .iter()
                    .zip(&self.drive_fields)
                    .map(|(i, f)| f[k] * *i)
                    .sum::<Vec3>()
                    .norm()
            })
            .fold(0.0, f64::max);
        if !(max > 0.0 && max.is_finite()) {
            return Err(Error::InvalidOption(format!(
                "excitation `{}` makes no field",
                p.name
            )));
        }
        let s = peak / max;
        let realised = p
            .currents
            .iter()
            .enumerate()
            .map(|(c, &i)| {
                self.dac(i * s).map(|a| a / s).map_err(|why| {
                    Error::InvalidOption(format!(
                        "excitation `{}` at {peak:e} T needs {:.4} A in {}: {why}",
                        p.name,
                        i * s,
                        self.coils.names[c]
                    ))
                })
            })
            .collect::<Result<_, _>>()?;
        Ok((s, realised))
    }

    /// What the lab knows of its DAC for `excitations` and the single coils driven at `peak` (T): per
    /// excitation (by name; a single coil by its coil's), the standard deviation of a realised coil
    /// current about its designed one, in the units of the excitation's currents (excitations.tsv's;
    /// a single coil's relative to its drive amplitude): LSB/√12 over the drive scale s (the pattern
    /// is driven as s·i; a single coil's s is its amplitude), 0 for an ideal DAC. LSB/√12 is the rounding error of one sample; the
    /// fundamental of N rounded samples has less (≈ √(2/N) of it) when the current spans many LSB,
    /// and up to the whole current when it is below one LSB, so this is a conservative size for
    /// all but sub-LSB currents ([`coilcal::calibrate::scales::ScaleParams::current_sd`]).
    ///
    /// # Errors
    /// As [`PaperLab::fluxgate_responses`].
    pub fn dac_current_sd(
        &self,
        excitations: &Excitations,
        peak: f64,
    ) -> Result<Vec<(String, f64)>, Error> {
        let d = &self.config.drive;
        let lsb = if d.dac_bits == 0 {
            0.0
        } else {
            2.0 * d.dac_range / 2f64.powi(d.dac_bits as i32)
        };
        self.excitation_patterns(excitations)?
            .iter()
            .chain(&self.single_patterns())
            .map(|p| {
                let (s, _) = self.drive(p, peak)?;
                Ok((p.name.clone(), lsb / 12f64.sqrt() / s))
            })
            .collect()
    }

    /// The fundamental amplitude of a sine of `amplitude` (A) synthesised by the DAC (module docs).
    pub fn dac(&self, amplitude: f64) -> Result<f64, String> {
        let d = &self.config.drive;
        if amplitude.abs() > d.dac_range {
            return Err(format!("beyond the DAC range ±{} A", d.dac_range));
        }
        if d.dac_bits == 0 || amplitude == 0.0 {
            return Ok(amplitude);
        }
        let lsb = 2.0 * d.dac_range / 2f64.powi(d.dac_bits as i32);
        let n = (d.dac_rate / d.frequency).round() as usize;
        let sum: f64 = (0..n)
            .map(|k| {
                let s = (2.0 * PI * k as f64 / n as f64).sin();
                (amplitude * s / lsb).round() * lsb * s
            })
            .sum();
        Ok(2.0 * sum / n as f64)
    }

    /// Per channel, the field of every coil at its position (`[channel][coil]`, T/A).
    fn fields_at(&self, channels: &[TrueChannel]) -> Vec<Vec<Vec3>> {
        channels
            .iter()
            .map(|ch| {
                (0..self.coils.names.len())
                    .map(|c| self.coils.field(c, &ch.position))
                    .collect()
            })
            .collect()
    }

    /// Per working coil, the factor by which its current in `session` (0 = the mapping, then in
    /// time order) differs from the mapping session's (module docs).
    pub fn session_drift(&self, session: u64) -> Vec<f64> {
        let d = &self.config.drive;
        let all = coil_names(&self.config.coils);
        let mut total = vec![1.0; all.len()];
        for step in 1..=session {
            let mut rng = stream(self.config.seed, STREAM_DRIFT + step);
            let common = normal(&mut rng, d.drift_common);
            for t in &mut total {
                *t += common + normal(&mut rng, d.drift_per_coil);
            }
            if step == 1 && d.drift_since_mapping > 0.0 {
                // Drawn after the step's own parts, so that 0 leaves every other draw as it was.
                let since = normal(&mut rng, d.drift_since_mapping);
                for t in &mut total {
                    *t += since;
                }
            }
            if step == 1 {
                for t in &mut total {
                    *t += d.change_since_mapping;
                }
            }
        }
        self.coils
            .names
            .iter()
            .map(|n| total[all.iter().position(|a| a == n).expect("a known coil")])
            .collect()
    }

    /// `session(channel, group)` numbers the measurement session of a channel's single-coil
    /// (group 0) and excitation (group 1) responses; `axis(channel, session)` is the channel's
    /// effective sensitive axis in that session.
    fn responses(
        &self,
        channels: &[TrueChannel],
        excitations: Option<&Excitations>,
        readout: Readout,
        session: impl Fn(usize, usize) -> u64,
        axis: impl Fn(usize, u64) -> Vec3,
    ) -> Result<Responses, Error> {
        let Readout {
            peak,
            noise_density,
            noise_stream,
        } = readout;
        let fields = self.fields_at(channels);
        let window = self.config.drive.window.sqrt();
        let mut groups = vec![(self.single_patterns(), noise_stream)];
        if let Some(exc) = excitations {
            groups.push((
                self.excitation_patterns(exc)?,
                noise_stream + EXCITATION_STREAM_OFFSET,
            ));
        }
        let mut names = Vec::new();
        let mut values = vec![Vec::new(); channels.len()];
        let mut sd = vec![Vec::new(); channels.len()];
        for (group, (patterns, id)) in groups.into_iter().enumerate() {
            let mut rng = stream(self.config.seed, id);
            let drifts: Vec<Vec<f64>> = (0..channels.len())
                .map(|k| self.session_drift(session(k, group)))
                .collect();
            let axes: Vec<Vec3> = (0..channels.len())
                .map(|k| axis(k, session(k, group)))
                .collect();
            for p in &patterns {
                names.push(p.name.clone());
                let (scale, realised) = self.drive(p, peak)?;
                for (k, ch) in channels.iter().enumerate() {
                    let b: Vec3 = fields[k]
                        .iter()
                        .zip(&realised)
                        .zip(&drifts[k])
                        .map(|((f, i), d)| f * (*i * *d))
                        .sum();
                    let sigma = ch.gain * noise_density / window / scale;
                    values[k].push(Some(ch.gain * axes[k].dot(&b) + normal(&mut rng, sigma)));
                    sd[k].push(Some(sigma));
                }
            }
        }
        let with_sd = sd.iter().flatten().all(|s| s.is_some_and(|s| s > 0.0));
        Ok(Responses {
            channels: channels.iter().map(|c| c.name.clone()).collect(),
            excitations: names,
            values,
            sd: with_sd.then_some(sd),
        })
    }

    /// Responses of the 18 fluxgate validation channels to every working coil (V/A) and to
    /// `excitations` (V, for the tabulated currents), driven at the fluxgate's peak field and
    /// quantized by the DAC, with their standard errors (`sd`; `None` if the noise is 0).
    ///
    /// # Errors
    /// [`Error::Inconsistent`] if an excitation names a coil the lab does not drive;
    /// [`Error::InvalidOption`] if a drive exceeds the DAC range or makes no field.
    pub fn fluxgate_responses(
        &self,
        excitations: Option<&Excitations>,
    ) -> Result<Responses, Error> {
        let fg = &self.config.fluxgate;
        self.responses(
            &self.fluxgate,
            excitations,
            Readout {
                peak: fg.drive_peak,
                noise_density: fg.noise,
                noise_stream: STREAM_VALIDATION_NOISE,
            },
            |k, group| self.fluxgate_session(k, group),
            |k, _| self.fluxgate[k].axis,
        )
    }

    /// Responses of the 48 OPM channels, as [`PaperLab::fluxgate_responses`] at the OPM's peak field.
    ///
    /// # Errors
    /// As [`PaperLab::fluxgate_responses`].
    pub fn opm_responses(&self, excitations: Option<&Excitations>) -> Result<Responses, Error> {
        let o = &self.config.opm;
        self.responses(
            &self.opm,
            excitations,
            Readout {
                peak: o.drive_peak,
                noise_density: o.noise,
                noise_stream: STREAM_OPM_NOISE,
            },
            |k, group| self.opm_session(k, group),
            |k, session| self.opm_axis(k, session),
        )
    }

    /// The measurement session (module docs, "Session drift") of fluxgate-validation channel `k`'s
    /// single-coil (`group` 0) or designed-excitation (1) responses.
    pub fn fluxgate_session(&self, _k: usize, group: usize) -> u64 {
        1 + group as u64
    }

    /// The measurement session of OPM channel `k`'s single-coil (`group` 0) or designed-excitation
    /// (1) responses: B_x and B_y channels in sessions of their own.
    pub fn opm_session(&self, k: usize, group: usize) -> u64 {
        3 + 2 * u64::from(self.opm[k].name.ends_with("-by")) + group as u64
    }

    /// channels.tsv's `session` of each fluxgate-validation channel: the session of its single-coil
    /// responses, `session<k>` ([`PaperLab::fluxgate_session`]).
    pub fn fluxgate_sessions(&self) -> Vec<String> {
        (0..self.fluxgate.len())
            .map(|k| format!("session{}", self.fluxgate_session(k, 0)))
            .collect()
    }

    /// channels.tsv's `session` of each OPM channel ([`PaperLab::opm_session`]), as
    /// [`PaperLab::fluxgate_sessions`].
    pub fn opm_sessions(&self) -> Vec<String> {
        (0..self.opm.len())
            .map(|k| format!("session{}", self.opm_session(k, 0)))
            .collect()
    }

    /// The frequency response of the channel called `name`: an OPM's from
    /// [`PaperLab::opm_response`], instant for any other channel (the fluxgate's).
    pub fn sensor_response(&self, name: &str) -> SensorResponse {
        self.opm
            .iter()
            .position(|c| c.name == name)
            .and_then(|k| self.opm_response.get(k).copied())
            .unwrap_or(SensorResponse::INSTANT)
    }

    /// The effective sensitive axis of OPM channel `k` in `session`, with the cross-axis projection
    /// error (module docs): a + ε cos φ b, ε = B₀/linewidth, B₀ the cell's residual field along its
    /// pump axis in that session, b the axis of the cell's other channel.
    pub fn opm_axis(&self, k: usize, session: u64) -> Vec3 {
        let o = &self.config.opm;
        let ch = &self.opm[k];
        if o.residual_field == 0.0 {
            return ch.axis;
        }
        // Channels come in pairs per cell (B_x, B_y), cells in order.
        let cell = k / 2;
        let mut rng = stream(self.config.seed, STREAM_RESIDUAL + session);
        let b0 = (0..=cell)
            .map(|_| normal(&mut rng, o.residual_field))
            .last()
            .unwrap_or(0.0);
        let partner = &self.opm[k ^ 1];
        ch.axis + partner.axis * (b0 / o.linewidth * o.cross_axis_phase_deg.to_radians().cos())
    }

    /// Phantom data: OPM channel names, source names, and `values[channel][source]`, the signed
    /// output (V) for each dipole driven alone, with noise of standard deviation
    /// [`PaperLab::phantom_noise`].
    pub fn phantom(&self) -> (Vec<String>, Vec<String>, Vec<Vec<f64>>) {
        let mut rng = stream(self.config.seed, STREAM_PHANTOM_NOISE);
        let sd = self.config.opm.noise / self.config.phantom.window.sqrt();
        let mut values = vec![vec![0.0; self.phantom.len()]; self.opm.len()];
        for (s, src) in self.phantom.iter().enumerate() {
            let dip = Dipole::new(src.position, src.moment);
            for (k, ch) in self.opm.iter().enumerate() {
                let axis = self.opm_axis(k, PHANTOM_SESSION);
                values[k][s] =
                    ch.gain * (axis.dot(&dip.field(&ch.position)) + normal(&mut rng, sd));
            }
        }
        (
            self.opm.iter().map(|c| c.name.clone()).collect(),
            self.phantom.iter().map(|s| s.name.clone()).collect(),
            values,
        )
    }

    /// The phantom noise of each OPM channel (V, one-sigma), in channel order.
    pub fn phantom_noise(&self) -> Vec<f64> {
        let sd = self.config.opm.noise / self.config.phantom.window.sqrt();
        self.opm.iter().map(|c| c.gain * sd).collect()
    }

    /// Writes the dataset into `dir` (created if needed), all files or none: `mapping.tsv`; `responses.tsv` (+`_sd`) and
    /// `channels.tsv` (CAD) of the OPMs; `fluxgate_responses.tsv` (+`_sd`) and `fluxgate_channels.tsv`;
    /// `phantom.tsv`; the truths `truth.tsv` (OPMs) and `fluxgate_truth.tsv` (calibration.tsv layout)
    /// and `phantom_truth.tsv` (dipoles.tsv layout, gof 1), and the phantom's CAD `phantom_cad.tsv`; `config.toml`; and, when `excitations`
    /// are given, `excitations.tsv` (the designed currents the responses refer to).
    ///
    /// # Errors
    /// As the response functions, and [`Error::File`] if a file cannot be written.
    pub fn write_dataset(
        &self,
        dir: &Path,
        excitations: Option<&Excitations>,
    ) -> Result<(), Error> {
        let mut tx = Outputs::new();
        tx.create_folder(dir)?;
        self.stage_dataset(&mut tx, dir, excitations)?;
        Ok(tx.commit()?)
    }

    /// Stages the files of [`write_dataset`](Self::write_dataset) into `dir` (which must exist) in the
    /// transaction `tx`: nothing is visible until `tx` is committed.
    ///
    /// # Errors
    /// As [`write_dataset`](Self::write_dataset).
    pub fn stage_dataset(
        &self,
        tx: &mut Outputs,
        dir: &Path,
        excitations: Option<&Excitations>,
    ) -> Result<(), Error> {
        tx.stage_mapping(&dir.join("mapping.tsv"), &self.mapping)?;
        tx.stage_responses(
            &dir.join("responses.tsv"),
            &self.opm_responses(excitations)?,
        )?;
        tx.stage_channels(&dir.join("channels.tsv"), &self.opm_cad)?;
        tx.stage_responses(
            &dir.join("fluxgate_responses.tsv"),
            &self.fluxgate_responses(excitations)?,
        )?;
        let mut fg_info = super::lab::sensor_infos(&self.fluxgate);
        for (c, s) in fg_info.iter_mut().zip(self.fluxgate_sessions()) {
            c.session = Some(s);
        }
        tx.stage_channels(&dir.join("fluxgate_channels.tsv"), &fg_info)?;
        if let Some(exc) = excitations {
            tx.stage_excitations(&dir.join("excitations.tsv"), exc)?;
        }
        let (channels, sources, values) = self.phantom();
        stage_phantom_values(tx, &dir.join("phantom.tsv"), channels, sources, &values)?;
        tx.stage_calibration(&dir.join("truth.tsv"), &truth_rows(&self.opm))?;
        tx.stage_calibration(&dir.join("fluxgate_truth.tsv"), &truth_rows(&self.fluxgate))?;
        let dipoles = |sources: &[PhantomSource]| -> Vec<(String, Vec3, Vec3)> {
            sources
                .iter()
                .map(|s| (s.name.clone(), s.position, s.moment))
                .collect()
        };
        stage_dipole_table(tx, &dir.join("phantom_truth.tsv"), &dipoles(&self.phantom))?;
        stage_dipole_table(
            tx,
            &dir.join("phantom_cad.tsv"),
            &dipoles(&self.phantom_cad),
        )?;
        let text = self.config.to_toml_string();
        let path = dir.join("config.toml");
        tx.stage(&path, |w| w.write_all(text.as_bytes()))?;
        Ok(())
    }
}

/// Stages a phantom recording table (`phantom.tsv`): a `channel` column, then one column per
/// source, one row per channel, values in T. Shared by the paper lab and the halo dataset.
pub(crate) fn stage_phantom_values(
    tx: &mut Outputs,
    path: &Path,
    channels: Vec<String>,
    sources: Vec<String>,
    values: &[Vec<f64>],
) -> Result<(), FileError> {
    let mut header = vec!["channel".to_string()];
    header.extend(sources);
    let rows: Vec<Vec<String>> = channels
        .into_iter()
        .zip(values)
        .map(|(ch, v)| {
            std::iter::once(ch)
                .chain(v.iter().map(|x| fmt_num(*x)))
                .collect()
        })
        .collect();
    tx.stage_table(path, &header, &rows)
}

/// Stages a dipole table (`phantom_truth.tsv`, `phantom_cad.tsv`): `source x y z mx my mz gof`,
/// one row per `(name, position [m], moment [A m²])`, goodness of fit 1. Shared by the paper lab
/// and the halo dataset.
pub(crate) fn stage_dipole_table(
    tx: &mut Outputs,
    path: &Path,
    dipoles: &[(String, Vec3, Vec3)],
) -> Result<(), FileError> {
    let header: Vec<String> = ["source", "x", "y", "z", "mx", "my", "mz", "gof"]
        .map(String::from)
        .to_vec();
    let rows: Vec<Vec<String>> = dipoles
        .iter()
        .map(|(name, p, m)| {
            std::iter::once(name.clone())
                .chain(p.iter().chain(m.iter()).map(|x| fmt_num(*x)))
                .chain(std::iter::once("1".to_string()))
                .collect()
        })
        .collect();
    tx.stage_table(path, &header, &rows)
}

/// calibration.tsv rows of a truth: zero uncertainties and residual, status ok.
pub fn truth_rows(channels: &[TrueChannel]) -> Vec<CalibrationRow> {
    channels
        .iter()
        .map(|c| CalibrationRow {
            channel: c.name.clone(),
            sensor: c.sensor.clone(),
            position: c.position,
            axis: c.axis,
            gain: c.gain,
            sd_pos: 0.0,
            sd_angle: 0.0,
            sd_gain: 0.0,
            rel_residual: 0.0,
            status: "ok".into(),
        })
        .collect()
}

/// The OPM channels (truth) and their CAD rows (module docs).
/// The frequency response of each of `count` OPM channels: instant when `o.bandwidth` is 0, else
/// a first-order cut-off bandwidth·(1 + u), u uniform in ±bandwidth_spread, and the common latency.
fn opm_responses(o: &OpmConfig, count: usize, rng: &mut ChaCha8Rng) -> Vec<SensorResponse> {
    (0..count)
        .map(|_| {
            let cutoff = if o.bandwidth > 0.0 {
                let u = if o.bandwidth_spread > 0.0 {
                    rng.random_range(-o.bandwidth_spread..=o.bandwidth_spread)
                } else {
                    0.0
                };
                o.bandwidth * (1.0 + u)
            } else {
                f64::INFINITY
            };
            SensorResponse {
                cutoff,
                latency: o.latency,
            }
        })
        .collect()
}

fn opm_channels(
    o: &OpmConfig,
    slots: &[Slot],
    rng: &mut ChaCha8Rng,
) -> (Vec<TrueChannel>, Vec<ChannelInfo>) {
    let mut truth = Vec::new();
    let mut cad = Vec::new();
    let h = 0.5 * o.cell_spacing;
    for slot in slots {
        let Some(sensor) = &slot.sensor else { continue };
        let seat_r = small_rotation(rng, o.seat_angle_error_deg.to_radians());
        let seat_t = normal3(rng, o.seat_position_error / 3f64.sqrt());
        for (c, (u, v)) in [(-1.0, -1.0), (1.0, -1.0), (-1.0, 1.0), (1.0, 1.0)]
            .into_iter()
            .enumerate()
        {
            let cell = format!("{sensor}{}", ["A", "B", "C", "D"][c]);
            let local = slot.e1 * (u * h) + slot.e2 * (v * h);
            let magnetic =
                local + slot.normal * o.centre_shift + normal3(rng, o.centre_scatter / 3f64.sqrt());
            let position = slot.centre + seat_t + seat_r * magnetic;
            for (axis, label) in [(slot.e1, "bx"), (slot.e2, "by")] {
                let name = format!("{cell}-{label}");
                let true_axis = seat_r * tilt_gaussian(rng, &axis, o.axis_error_deg.to_radians());
                let gain = o.gain * (1.0 + o.gain_spread * rng.random_range(-1.0..=1.0));
                truth.push(TrueChannel {
                    name: name.clone(),
                    sensor: cell.clone(),
                    position,
                    axis: true_axis,
                    gain,
                });
                cad.push(ChannelInfo {
                    channel: name,
                    sensor: Some(cell.clone()),
                    nominal_position: Some(slot.centre + local),
                    nominal_axis: Some(axis),
                    bad: false,
                    session: None,
                });
            }
        }
    }
    (truth, cad)
}
