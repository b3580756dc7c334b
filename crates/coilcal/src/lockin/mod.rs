//! Lock-in detection of coil responses from raw recordings (DESIGN.md item 7; FORMATS.md "Raw
//! recordings").
//!
//! ## The model
//!
//! Excitation e drove the current I_e(t) = A_e sin(2πf_e t + φ_e) (A) for start_e ≤ t < stop_e, with t
//! counted from the first sample (t_i = i/f_s). Over the N_e samples of that window every channel is
//! fitted, by linear least squares, with
//!
//! ```text
//! y(t) = a sin θ_e(t) + b cos θ_e(t)                             the drive, θ_e = 2πf_e t + φ_e
//!      + c + d τ(t)                                             offset and drift, τ ∈ [−1, 1] across the window
//!      + Σ_h [p_h sin(2πh f_line t) + q_h cos(2πh f_line t)]   mains, h = 1..H
//!      + Σ_o w_o(t) [u_o sin θ_o(t) + v_o cos θ_o(t)]           other drives active in the window
//! ```
//!
//! where w_o is 1 while drive o is on and 0 otherwise (frequency multiplexing: drives that overlap in
//! time at other frequencies are fitted jointly, each only over the samples it is on). A mains harmonic is
//! left out when it is at or above the Nyquist frequency or within the frequency resolution 1/T_e
//! (T_e = N_e/f_s) of a drive frequency in the window: there it cannot be told from the drive, and the
//! drive wins. A drive closer than 1/T_e to e's own frequency while both are on is an error: the two
//! cannot be separated; so is a window with less than one cycle of f_e (f_e < 1/T_e), where the drive
//! cannot be told from the offset and drift.
//!
//! Excitations with the same window (all drives of a frequency-multiplexed recording, on together) are
//! one least-squares problem: they are fitted once, jointly, and every one of them is read from it.
//!
//! ## How it is computed: one factorization per window, streamed
//!
//! One design matrix X (N × p) per window serves all C channels, and the fit needs only its Gram
//! matrix G = XᵀX (p × p), the projections z = Xᵀy (p per channel) and ‖y‖², never X itself:
//!
//! - **G in closed form.** Every entry of G is a sum Σ_k τ_k^q cos(Ωk + ψ) or Σ_k τ_k^q sin(Ωk + ψ)
//!   (q = 0, 1, 2) over the samples where both columns are on, with Ω the sum or difference of the
//!   two angular frequencies (sin A sin B = ½[cos(A−B) − cos(A+B)], …; Ω = 0 for the offset and the
//!   drift, τ once for an amplitude slope or the drift, twice for two), and
//!   Σ_{k=a}^{a+n−1} e^{i(Ωk+ψ)} = e^{i(Ω(a+(n−1)/2)+ψ)} · sin(nΩ/2)/sin(Ω/2) (the Dirichlet kernel)
//!   and, for q = 1, 2, its derivatives ("A moving array", below). The three powers of τ of one pair
//!   of waves share one evaluation of the kernel and its derivatives. G depends on the terms only,
//!   not on the data, so it is formed and inverted while the samples stream, on another thread
//!   when there is one.
//! - **z and ‖y‖² streamed, one block design per window.** The window is cut into blocks of at most
//!   [`BLOCK`] samples, at every drive's switch-on and switch-off (so that in each block every wave
//!   is on throughout or off throughout) and into nearly equal pieces between. A wave in the block
//!   starting at sample k_b is sin(θ_b + Ωi), i = 0, 1, … with θ_b its exact phase at k_b, so its
//!   columns are those of the phase-0 block design X₀ (sin Ωi, cos Ωi) turned by θ_b:
//!   Σ_i y sin(θ_b + Ωi) = sin θ_b Σ_i y cos Ωi + cos θ_b Σ_i y sin Ωi, and the same for cos; and τ,
//!   affine in k, is across the block a_b + g·τ₀(i), with τ₀ the block's own τ, a_b the window's τ
//!   at the block's centre and g the ratio of the half-lengths, so an amplitude slope's column is
//!   a_b times the wave's plus g times X₀'s slope column, turned alike. So one X₀ (L × p, generated
//!   once per window by rotation recurrences: each sinusoid seeded exactly at i = 0, then stepped
//!   by a rotation of 8Ω in eight interleaved lanes) serves every block: the samples of each
//!   channel and block are shifted by the channel's first sample in the window, y₀ (the offset
//!   absorbs it), into one row of a buffer, zero-padded to L, in the pass that sums ‖y − y₀‖² (free
//!   of the cancellation a large DC level would cause); W = Y·X₀ is one matrix product for all
//!   channels and blocks of a task (`matrixmultiply`'s register-blocked kernel through `ndarray`),
//!   and each row of W is turned into its block's part of z at O(p) operations. Tasks of a fixed
//!   number of blocks are summed in order whatever the number of threads (rayon), so the result is
//!   bitwise the same on 1 or many cores, and windows are fitted in parallel too.
//! - **Solve.** With the columns scaled to unit norm (D = diag(G)^{-1/2}, G̃ = D G D), the extreme
//!   eigenvalues of G̃ give the condition number of the scaled X, κ = √(λ_max/λ_min) (G̃ reduced to
//!   tridiagonal form, then bisection on Sturm counts for λ_min and λ_max only, as accurate as the
//!   full QL iteration), and its Cholesky factor G̃⁻¹; β = D G̃⁻¹ D z, the residual sum of squares
//!   RSS = ‖y − y₀‖² − βᵀz, and Cov β = s² D G̃⁻¹ D. The normal equations square the condition
//!   number, so a window with κ > [`NORMAL_EQUATIONS_MAX_CONDITION`] is refitted from X itself by
//!   Householder QR (β = R⁻¹Qᵀy and the residual formed explicitly, the reference method), and
//!   κ ≥ 10¹⁰ is an error. For a well-conditioned window the relative error of RSS is about
//!   ε·κ²·(signal/noise)², far below the statistical error of s² for any signal-to-noise ratio below
//!   ~10⁵ per sample.
//!
//! Cost per window: the product, 2·C·p operations per sample, dominates; the buffer pass reads each
//! sample once, X₀ is generated once (~6 operations per sinusoid and sample of one block) and the
//! closed-form G takes ~p²/2 sin/cos evaluations, its reduction, Cholesky factor and inverse O(p³).
//! With amplitude slopes p grows from 42 to 76 for the paper lab's 17 drives: the product costs
//! ~1.8× as much and the per-window work ~5×, a few tenths of a millisecond, which dominates short
//! sliding windows (tracking). Windows of one length and terms share that work ([`lockin`] and
//! [`SlidingWindows`], below): each is then its streamed product and an O(p²) rotation.
//!
//! ## Sliding windows: [`SlidingWindows`]
//!
//! Windows of one length N over the same drives, every drive on throughout, differ only in their
//! first sample. In the window shifted by s samples each wave's phase is advanced by φ = Ω·s (the
//! change of its ψ), so its columns are (sin θ′, cos θ′) = (sin θ cos φ + cos θ sin φ, cos θ cos φ −
//! sin θ sin φ), and its amplitude slopes (τ is counted from the window's own first sample) turn the
//! same way; the offset and the drift do not change. So X′ = X R with R block-diagonal orthogonal
//! (a 2 × 2 rotation by the wave's φ on each wave pair and its slope pair, 1 on offset and drift),
//! and G′ = Rᵀ G R, (G′)⁻¹ = Rᵀ G⁻¹ R: O(p²) per window instead of the closed-form G, its
//! eigenvalues and its inverse (O(p³)). G depends on the terms and the window's first sample only,
//! not on the data, so [`SlidingWindows`] forms G and G⁻¹ once
//! per window length and terms for a window starting at sample 0 (the reference) and rotates them to
//! every window where all drives are on throughout; the result then does not depend on the order or
//! threads the windows are fitted in. z and ‖y − y₀‖² are streamed as before, so β, RSS, the standard
//! errors and the correlations equal [`fit_window`]'s to rounding, ~ε·κ (10⁻¹² relative in the
//! tests). The eigenvalues of G are shared, but not those of the column-scaled G̃ (the rotation
//! changes the column norms a little), so a rotated window reports the reference's condition; a
//! reference with κ above a tenth of [`NORMAL_EQUATIONS_MAX_CONDITION`] is not reused, and a window
//! with a drive switching inside it takes [`fit_window`]'s path.
//!
//! [`lockin`] shares references the same way among the windows of a recording: every window of one
//! length and terms (the same drive and mains frequencies, amplitude slopes and drift) where each
//! drive is on throughout is fitted from one reference, whatever its drives' amplitudes and phases
//! (a cHPI-style track of 240 windows of 0.25 s over 8 coils plans one). Its responses equal the
//! per-window fit's to rounding (~10⁻¹³ relative; the standard errors, from RSS = ‖y − y₀‖² − βᵀz,
//! a little more where the signal dominates); windows of one drive that switches on or off inside
//! another's keep their own G, as before.
//!
//! ## The window primitive: [`fit_window`]
//!
//! [`fit_window`] is the same fit over any range of samples, for given drives: `data` holds the
//! window's samples of every channel (channels × samples), `first_sample` is the index of its first
//! column in the recording (the drive phases refer to t = i/f_s from the recording's first sample),
//! and each [`Drive`] is fitted over the part of [start, stop) inside the window (a drive must be on
//! in the window). It returns, per channel and drive, the in-phase and quadrature amplitudes divided
//! by the drive amplitude (per ampere: V/A when the data are in V; set `amplitude` to 1 for volts),
//! their standard errors, the two correlations below and, per drive, a phase estimate over the
//! channels ([`WindowFit::phase_lag`]). [`lockin`] is this primitive applied to every excitation's
//! window; the tracker calls it on sliding windows of a multiplexed recording.
//!
//! ## A moving array: the amplitude slope
//!
//! The model above holds each amplitude constant over the window. When the array moves, an amplitude
//! κ_o that ramps across the window leaks into the fit of another drive e by up to
//! |dκ_o/dt| / (2π|f_o − f_e|) (the projection of t·sin θ_o on e's columns over whole beat cycles),
//! however long the window, and the ramp left in the residual inflates s² and so every standard
//! error: with multiplexed drives 2 Hz apart and a few mm/s of movement, ten times the noise error
//! of a 1 s window. So, with [`LockinOptions::amplitude_slope`], every drive on throughout the window
//! also gets an amplitude slope,
//!
//! ```text
//! y(t) = … + Σ_e [a_e + a′_e τ(t)] sin θ_e(t) + [b_e + b′_e τ(t)] cos θ_e(t) + …
//! ```
//!
//! with the drift's τ (−1 at the first sample, +1 at the last; columns τ·sin θ_e, τ·cos θ_e after
//! the waves'). A response linear in time over the window is then fitted exactly and a_e, b_e are
//! its values at the window's centre. What is left of a smooth motion is its curvature: a response
//! κ(t) = κ_c + κ̇(t − t_c) + ½κ̈(t − t_c)² reads, for its own drive, the window mean
//! κ_c + κ̈T²/24 (as without the slope), and leaks into another drive by ~|κ̈|/(2πΔf)² per
//! neighbour (∫ t² cos(2πΔf t) over whole beat cycles), a factor ~|κ̈/κ̇|/(2πΔf) below the
//! ramp's leak. For a static array the slope columns are nearly orthogonal to the constant ones
//! (Σ τ sin²θ = −½ Σ τ cos 2θ ≈ 0, τ odd about the centre), so the standard errors of a_e, b_e
//! barely change; the fit has 2 more terms per drive (p = 76 instead of 42 for the paper's 17
//! drives). The slopes need a longer window than the constant amplitudes: the slope of one drive is
//! nearly a combination of its neighbours' waves when they are close (17 drives 1/T apart: the design
//! is singular; 1.5/T: condition 4·10⁵; 2/T: 2.3), so they are fitted only for drives at least
//! [`RAMP_RESOLUTION`]/T = 2/T apart, a window of 2/Δf (1 s for the paper lab's 2 Hz spacing).
//! The default, [`AmplitudeSlope::Auto`], fits the slopes in windows with two or more drives on
//! throughout (multiplexed: the case of tracking) that far apart, and never with one drive at a
//! time, so sequential recordings are fitted as without it. Drives on for part of the window only (another
//! excitation's edge) keep constant amplitudes.
//!
//! G stays in closed form: an entry of a slope column against a wave, a slope or the offset is
//! Σ_k τ_k^q e^{i(Ωk+ψ)} (q = 1, 2) over the overlap r. About r's centre c (k = c + j, j =
//! −(n−1)/2, …, (n−1)/2), τ = (j + δ)/H with δ = c − (N−1)/2 and H = (N−1)/2, so the sums are
//! e^{i(Ωc+ψ)} (F₁ + δF₀)/H and e^{i(Ωc+ψ)} (F₂ + 2δF₁ + δ²F₀)/H², where F₀ = D(Ω) is the centred
//! Dirichlet kernel Σ_j cos Ωj = sin(nΩ/2)/sin(Ω/2), F₁ = Σ_j j e^{iΩj} = −i D′(Ω) and
//! F₂ = Σ_j j² e^{iΩj} = −D″(Ω): its derivatives in closed form where |nΩ/2| > 1, and its Taylor
//! series Σ_m (−1)^m Ω^{2m} Σ_j j^{2m}/(2m)! below (where the closed form would cancel).
//! The drift's entries are the same sums with one more power of τ.
//!
//! ## What is reported
//!
//! - **Response** (`responses.tsv`): the signed output amplitude divided by the drive amplitude (V/A
//!   when A_e is a current) on the channel's own phase at f_e (below): (a cos ψ + b sin ψ) / A_e,
//!   which is a / A_e itself when ψ is not significant. Because the reference carries the drive's
//!   phase φ_e, a sensor that reads +g·I(t) gives +g whatever φ_e (0 or π alike). The in-phase
//!   amplitudes a / A_e stay in [`LockinResult::in_phase`].
//!   This is |H(f_e)| times the DC response; the lock-in job ([`crate::jobs::lockin`]) divides the
//!   fitted |H| out ([`response`]).
//! - **The channel's phase** ([`LockinResult::phases`], `NAME_phase.tsv`): a sensor with a frequency
//!   response H reads g A |H| sin(θ + ψ), ψ = arg H(f) (a first-order OPM of cut-off f_c: ψ =
//!   −atan(f/f_c), |H| = cos ψ), so every excitation at f gives (a, b)/A = r (cos ψ, sin ψ) with r =
//!   |H|·g·(n·B) signed: the pairs lie on one line through the origin. ψ is, per channel and drive
//!   frequency, the direction of that line: the major axis of the weighted scatter Σ w (a, b)ᵀ(a, b)
//!   (w = 1/σ_a², the pairs of the strong drives dominate), ψ = ½ atan2(2S_ab, S_aa − S_bb) in
//!   (−π/2, π/2], with sd 1/√(λ₁ − λ₂) ≈ 1/√(Σ w r²) from the scatter's two eigenvalues (their
//!   difference is the signal: noise adds to both alike, so pure noise has no significant phase). Each response is then its projection a cos ψ + b sin ψ,
//!   whose sign is the projection's (a response opposite to the line reads negative), with sd
//!   √(σ_a² cos²ψ + σ_b² sin²ψ); the in-phase part alone would be r cos ψ, biased by cos ψ (and
//!   the response |H| r would read |H|² r: cos²ψ). Where |ψ| ≤ [`PHASE_SIGNIFICANCE`] sd (an
//!   instant sensor, or a channel with no signal at f) the in-phase amplitudes are kept exactly.
//!   χ² of the pairs across the line (`chi2`, n − 1 degrees of freedom) tests that every coil sees
//!   the channel at the same phase. With one excitation per frequency (multiplexed drives) the
//!   projection is sign(a)·√(a² + b²) for a significant phase.
//! - **Quadrature** (`NAME_quadrature.tsv`): b / A_e. A sensor lagging the drive by δ reads
//!   g A sin(θ − δ) = g A (cos δ sin θ − sin δ cos θ), so a = gA cos δ, b = −gA sin δ, and the lag is
//!   δ = atan2(−b, a) ([`Diagnostic::phase_lag`]).
//! - **Standard error** (`NAME_sd.tsv`): σ_a / |A_e| with σ_a² = s² [(XᵀX)⁻¹]_aa and
//!   s² = ‖r‖² / (N_e − p), the residual variance corrected for the p fitted terms. This assumes white
//!   noise within the window; with coloured noise near f_e it is optimistic.
//! - **Diagnostics** per channel and excitation ([`Diagnostic`]): in-phase and quadrature amplitudes (V),
//!   their ratio b/a, the lag δ, the residual RMS, and two correlations with the *cleaned* data
//!   y − (fitted nuisance terms): `correlation` with the fitted drive component a sin θ + b cos θ (the
//!   paper's "latency-adjusted" correlation with the reference; the paper dropped channels below 0.9,
//!   [`LockinResult::low_correlation`]), and `reference_correlation` with the zero-lag reference
//!   sign(A_e)·sin θ, which also falls with a phase lag. Both follow from G, β and RSS: the residual
//!   r is orthogonal to every column, so with d = a sin θ + b cos θ and V_d = Σd² − (Σd)²/N,
//!   corr(d, r + d) = √(V_d / (V_d + RSS)).
//! - **Window phase** ([`WindowInfo::phase_lag`], [`WindowFit::phase_lag`]): per drive, one lag over
//!   all channels, δ_w = atan2(−Σ_c sign(a_c) b_c, Σ_c |a_c|) — the amplitude-weighted mean lag, folded
//!   so that negative gains count alike. A phase problem in the drive chain or the sensors' filters
//!   (a common latency) shows as δ_w ≠ 0; one channel's lag is its [`Diagnostic::phase_lag`].

use std::f64::consts::TAU;
use std::ops::Range;

use nalgebra::DMatrix;
use ndarray::{s, Array2, ArrayView2, ShapeBuilder};
use rayon::prelude::*;

use crate::num::fmt_num;
use crate::types::Responses;
use crate::types::{window_of, Drive, Recording};
use crate::{Error, Refused, Result};

pub mod response;

pub use response::FrequencyResponse;

/// The most samples per block of the streamed fit (module doc): the rows of the phase-0 block design
/// X₀ (76 terms: 0.6 MB), which stays in the core's cache while a task's blocks stream past it.
pub const BLOCK: usize = 1024;

/// Blocks per unit of parallel work (one product W = Y·X₀); units are summed in order, so results
/// do not depend on threads. Small enough that a 10-block window's units balance on two threads
/// against the window's G and inverse running beside them.
const BLOCKS_PER_TASK: usize = 2;

/// Above this condition number of the column-scaled design, a window is fitted by QR of the design
/// itself rather than by the normal equations (module doc).
pub const NORMAL_EQUATIONS_MAX_CONDITION: f64 = 1e4;

/// Condition number of the column-scaled design at or above which a window is refused as singular.
const SINGULAR_CONDITION: f64 = 1e10;

/// Options of [`lockin`].
#[derive(Debug, Clone, PartialEq)]
pub struct LockinOptions {
    /// Mains frequency (Hz), 50 or 60; `None` fits no mains terms.
    pub line_frequency: Option<f64>,
    /// Mains harmonics fitted: h = 1..=`harmonics` (0 for none).
    pub harmonics: usize,
    /// Fit a linear drift across each window (else only an offset).
    pub slope: bool,
    /// Accept a drive within the frequency resolution of the line frequency or of a fitted harmonic.
    /// The mains pickup there cannot be told from the drive and adds to its response, so by default
    /// such a recording is an error ([`lockin`]); with this set, the harmonic is left out and the
    /// collision is listed in [`WindowInfo::line_collisions`].
    pub allow_line_collision: bool,
    /// When to fit each drive's amplitude slope (module doc, "A moving array"): by default
    /// ([`AmplitudeSlope::Auto`]) in the windows of multiplexed drives only.
    pub amplitude_slope: AmplitudeSlope,
}

/// When the fit gives every drive on throughout a window an amplitude slope, τ·sin θ and τ·cos θ
/// (module doc, "A moving array"), so that a response that ramps across the window neither leaks into
/// the other drives nor inflates the residual, and the amplitude reported is the one at the window's
/// centre.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum AmplitudeSlope {
    /// In windows where two or more drives are on throughout (frequency multiplexing, where a ramp
    /// leaks into the neighbouring frequencies) and every two of them are at least
    /// [`RAMP_RESOLUTION`]/T apart (a window of 2/Δf or more: 1 s for drives 2 Hz apart); never with
    /// one drive at a time, so sequential recordings are fitted exactly as with
    /// [`AmplitudeSlope::Off`].
    #[default]
    Auto,
    /// In every window, for every drive on throughout it; a window whose drives are closer than
    /// [`RAMP_RESOLUTION`]/T is an error.
    On,
    /// Never: every amplitude is held constant over its window.
    Off,
}

/// Amplitude slopes are fitted only for drives at least this many times the frequency resolution 1/T
/// apart ([`AmplitudeSlope`]; module doc, "A moving array").
pub const RAMP_RESOLUTION: f64 = 2.0;

/// The most mains harmonics [`lockin`] fits (`LockinOptions::harmonics`); far above any useful value.
pub const MAX_HARMONICS: usize = 1000;

impl Default for LockinOptions {
    fn default() -> Self {
        LockinOptions {
            line_frequency: Some(50.0),
            harmonics: 3,
            slope: true,
            allow_line_collision: false,
            amplitude_slope: AmplitudeSlope::Auto,
        }
    }
}

/// Fit quality of one channel for one excitation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Diagnostic {
    /// In-phase amplitude a (V): the output component along sin θ_e.
    pub in_phase: f64,
    /// Quadrature amplitude b (V): the output component along cos θ_e.
    pub quadrature: f64,
    /// b / a; large in magnitude for a channel with a phase problem (∞ or NaN when a = 0).
    pub quadrature_ratio: f64,
    /// Lag of the output behind the drive, δ = atan2(−b, a) (rad, in (−π, π]).
    pub phase_lag: f64,
    /// RMS of the fit residual (V).
    pub residual_rms: f64,
    /// Pearson correlation of the fitted drive component a sin θ + b cos θ with the data after removing
    /// the fitted nuisance terms (0 when either has no variance).
    pub correlation: f64,
    /// Pearson correlation of the zero-lag drive reference sign(A_e)·sin θ_e with the same cleaned data;
    /// signed (negative for a negative gain), reduced by |cos δ| for a lag δ.
    pub reference_correlation: f64,
}

/// What was fitted for one excitation's window.
#[derive(Debug, Clone, PartialEq)]
pub struct WindowInfo {
    /// The excitation's name.
    pub excitation: String,
    /// Sample indices of the window.
    pub samples: Range<usize>,
    /// Number of fitted terms p.
    pub terms: usize,
    /// Mains harmonic frequencies fitted (Hz).
    pub line_harmonics: Vec<f64>,
    /// Mains harmonic frequencies left out, because at or above Nyquist or within 1/T of a concurrent
    /// drive or (with [`LockinOptions::allow_line_collision`]) of the excitation's own (Hz).
    pub skipped_harmonics: Vec<f64>,
    /// Mains frequencies (the line frequency or a fitted harmonic, Hz) at the excitation's own drive
    /// frequency, accepted with [`LockinOptions::allow_line_collision`]: its response includes the
    /// mains pickup there.
    pub line_collisions: Vec<f64>,
    /// Other drives fitted jointly because they were on during part of the window.
    pub concurrent: Vec<String>,
    /// Condition number of the column-normalised design matrix.
    pub condition: f64,
    /// Whether the excitation's amplitude slope was fitted ([`LockinOptions::amplitude_slope`]): its
    /// response is then the one at the window's centre.
    pub amplitude_slope: bool,
    /// The window's phase estimate for this excitation: the amplitude-weighted lag of the outputs
    /// behind the drive over all channels (rad; module doc, "Window phase"). Near 0 when the drive
    /// chain and the sensors have no latency at f_e; NaN when every in-phase amplitude is 0.
    pub phase_lag: f64,
}

/// The result of [`lockin`].
#[derive(Debug, Clone, PartialEq)]
pub struct LockinResult {
    /// Responses a/A_e, one row per channel and one column per excitation, with `sd` set (a standard
    /// error of exactly 0, from noise-free data, is `None`). Write with `io::write_responses`.
    pub responses: Responses,
    /// Quadrature amplitudes b/A_e in the same layout, `sd` unset; write to `NAME_quadrature.tsv`
    /// (`io::sidecar_path(path, "quadrature")`) with `io::write_responses`.
    pub quadrature: Responses,
    /// The in-phase amplitudes a/A_e with their sd, what `responses` held before the responses were
    /// read on the channel's phase (module doc, "The channel's phase"): biased by cos ψ for a
    /// channel whose output is ψ off the drive.
    pub in_phase: Responses,
    /// Per channel and drive frequency, the channel's phase (module doc, "The channel's phase"),
    /// channels in order, frequencies in order of first appearance.
    pub phases: Vec<ChannelPhase>,
    /// `diagnostics[channel][excitation]`.
    pub diagnostics: Vec<Vec<Diagnostic>>,
    /// One per excitation, in the recording's order.
    pub windows: Vec<WindowInfo>,
}

impl LockinResult {
    /// The rows of `NAME_phase.tsv` (FORMATS.md): per channel and drive frequency the channel's
    /// phase and its sd (degrees; `n/a` for an infinite sd), the number of excitations, whether the
    /// responses were read on it (`yes`/`no`) and χ² across it.
    pub fn phase_rows(&self) -> Vec<Vec<String>> {
        let num = crate::num::fmt_finite;
        self.phases
            .iter()
            .map(|p| {
                vec![
                    self.responses.channels[p.channel].clone(),
                    fmt_num(p.frequency),
                    num(p.phase.to_degrees()),
                    num(p.sd.to_degrees()),
                    p.excitations.len().to_string(),
                    if p.projected { "yes" } else { "no" }.to_string(),
                    num(p.chi2),
                ]
            })
            .collect()
    }

    /// `(channel, excitation)` index pairs whose [`Diagnostic::correlation`] is below `min` (the paper
    /// used 0.9).
    pub fn low_correlation(&self, min: f64) -> Vec<(usize, usize)> {
        let mut out = Vec::new();
        for (c, row) in self.diagnostics.iter().enumerate() {
            for (e, d) in row.iter().enumerate() {
                if d.correlation.is_nan() || d.correlation < min {
                    out.push((c, e));
                }
            }
        }
        out
    }
}

/// A channel's phase at one drive frequency of a recording (module doc, "The channel's phase").
#[derive(Debug, Clone, PartialEq)]
pub struct ChannelPhase {
    /// Channel index in the recording.
    pub channel: usize,
    /// The drive frequency (Hz).
    pub frequency: f64,
    /// The excitations at this frequency (indices in the recording).
    pub excitations: Vec<usize>,
    /// ψ, the angle of the output against the drive reference (rad, in (−π/2, π/2]; negative for a
    /// lag): the weighted common angle of the excitations' (I, Q) pairs.
    pub phase: f64,
    /// Standard error of ψ (rad; infinite with no signal, 0 for noise-free data).
    pub sd: f64,
    /// Whether the responses were read on ψ: false when |ψ| ≤ [`PHASE_SIGNIFICANCE`]·sd, where
    /// the in-phase amplitudes are kept as they are.
    pub projected: bool,
    /// χ² of the pairs' components across ψ, Σ_e (−I_e sin ψ + Q_e cos ψ)²/σ_e², with
    /// `excitations.len() − 1` degrees of freedom: large when the coils at this frequency see the
    /// channel at different phases (the paper's cross-axis case).
    pub chi2: f64,
}

/// A channel's phase is used (its responses read on it) only when it is this many standard errors
/// from 0 (module doc, "The channel's phase"): an instant sensor keeps its in-phase amplitudes
/// exactly, at a cost of at most ~PHASE_SIGNIFICANCE²·sd²/2 (relative) for a phase just below it.
pub const PHASE_SIGNIFICANCE: f64 = 4.0;

/// One channel's fit of one drive in a window ([`fit_window`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DriveAmplitude {
    /// In-phase amplitude divided by the drive amplitude, a / A (V/A for data in V and A in A).
    pub in_phase: f64,
    /// Quadrature amplitude divided by the drive amplitude, b / A.
    pub quadrature: f64,
    /// Standard error of `in_phase` (σ_a / |A|; 0 for noise-free data).
    pub sd_in_phase: f64,
    /// Standard error of `quadrature` (σ_b / |A|).
    pub sd_quadrature: f64,
    /// As [`Diagnostic::correlation`]; compare with 0.9 to apply the paper's rejection.
    pub correlation: f64,
    /// As [`Diagnostic::reference_correlation`].
    pub reference_correlation: f64,
}

impl DriveAmplitude {
    /// Lag of the output behind the drive, δ = atan2(−b, a) (rad), for the per-ampere amplitudes; for a
    /// negative amplitude A this is the lag of the output behind −I(t).
    pub fn phase_lag(&self) -> f64 {
        (-self.quadrature).atan2(self.in_phase)
    }
}

/// The fit of one window of samples ([`fit_window`]).
#[derive(Debug, Clone, PartialEq)]
pub struct WindowFit {
    /// The window's sample indices in the recording.
    pub samples: Range<usize>,
    /// Per drive, the samples over which it was fitted (inside `samples`).
    pub on: Vec<Range<usize>>,
    /// Number of fitted terms p.
    pub terms: usize,
    /// Condition number of the column-normalised design matrix.
    pub condition: f64,
    /// Per drive, whether its amplitude slope was fitted ([`LockinOptions::amplitude_slope`]; only
    /// drives on throughout the window have one): its amplitudes are then those at the window's
    /// centre.
    pub amplitude_slope: Vec<bool>,
    /// Mains harmonic frequencies fitted (Hz).
    pub line_harmonics: Vec<f64>,
    /// Mains harmonic frequencies left out (at or above Nyquist or within 1/T of a drive; Hz).
    pub skipped_harmonics: Vec<f64>,
    /// Per drive, the mains frequencies at its frequency accepted with
    /// [`LockinOptions::allow_line_collision`] (Hz).
    pub line_collisions: Vec<Vec<f64>>,
    /// `amplitudes[channel][drive]`.
    pub amplitudes: Vec<Vec<DriveAmplitude>>,
    /// Per channel, the RMS of the fit residual (data units).
    pub residual_rms: Vec<f64>,
    /// Per drive, the window's phase estimate over all channels (rad; module doc, "Window phase").
    pub phase_lag: Vec<f64>,
}

// ------------------------------------------------------------------------------------------- checks

fn check_options(opts: &LockinOptions) -> Result<()> {
    if let Some(f) = opts.line_frequency {
        if !(f.is_finite() && f > 0.0) {
            return Err(Error::InvalidOption(format!(
                "line frequency {} Hz; expected > 0 (50 or 60), or none",
                fmt_num(f)
            )));
        }
    }
    if opts.harmonics > MAX_HARMONICS {
        return Err(Error::InvalidOption(format!(
            "{} mains harmonics; expected 0 to {MAX_HARMONICS} (harmonics at or above the Nyquist \
             frequency are left out anyway)",
            opts.harmonics
        )));
    }
    Ok(())
}

fn check_sampling(fs: f64) -> Result<()> {
    if !(fs.is_finite() && fs > 0.0) {
        return Err(Error::Inconsistent(format!(
            "the sampling frequency {fs} Hz is not > 0"
        )));
    }
    Ok(())
}

fn check_drive(d: &Drive, fs: f64) -> Result<()> {
    let ok = [d.start, d.stop, d.frequency, d.amplitude, d.phase]
        .iter()
        .all(|x| x.is_finite())
        && d.frequency > 0.0
        && d.frequency < fs / 2.0
        && d.amplitude != 0.0
        && d.start >= 0.0
        && d.stop > d.start;
    if !ok {
        return Err(Error::Inconsistent(format!(
            "excitation `{}`: expected finite values, 0 < frequency < {} Hz (the Nyquist frequency), \
             amplitude ≠ 0, 0 ≤ start < stop; got frequency {} Hz, amplitude {}, start {} s, stop {} s",
            d.name,
            fmt_num(fs / 2.0),
            fmt_num(d.frequency),
            fmt_num(d.amplitude),
            fmt_num(d.start),
            fmt_num(d.stop)
        )));
    }
    Ok(())
}

fn check(rec: &Recording, opts: &LockinOptions) -> Result<()> {
    check_sampling(rec.sampling_frequency)?;
    if rec.channels.len() != rec.data.nrows() {
        return Err(Error::Inconsistent(format!(
            "{} channel names for {} data rows",
            rec.channels.len(),
            rec.data.nrows()
        )));
    }
    check_options(opts)?;
    for d in &rec.excitations {
        check_drive(d, rec.sampling_frequency)?;
    }
    Ok(())
}

fn overlap(a: &Range<usize>, b: &Range<usize>) -> Range<usize> {
    a.start.max(b.start)..a.end.min(b.end).max(a.start.max(b.start))
}

// --------------------------------------------------------------------------------------------- plan

/// A sinusoid pair of design columns (sin, cos), on over `on` (sample indices relative to the window).
#[derive(Clone, Debug)]
struct Wave {
    freq: f64,
    phase: f64,
    /// Angular frequency per sample, 2πf/f_s.
    omega: f64,
    /// Phase at the window's first sample, 2π·frac(f·first/f_s) + φ.
    psi: f64,
    on: Range<usize>,
}

/// The terms of one window: the drives' waves, then the mains waves (columns 2w, 2w + 1), then the
/// offset and, with the slope, the drift.
struct Plan {
    first: usize,
    n: usize,
    fs: f64,
    waves: Vec<Wave>,
    drives: usize,
    /// The waves (drives on throughout the window) with an amplitude slope: columns τ·sin, τ·cos
    /// after all the waves' own.
    ramps: Vec<usize>,
    slope: bool,
    line_harmonics: Vec<f64>,
    skipped_harmonics: Vec<f64>,
    line_collisions: Vec<Vec<f64>>,
    /// How the window is named in errors.
    label: String,
}

impl Plan {
    fn terms(&self) -> usize {
        2 * self.waves.len() + 2 * self.ramps.len() + 1 + usize::from(self.slope)
    }
    /// The τ·sin column of ramp `r` (τ·cos is the next).
    fn ramp_column(&self, r: usize) -> usize {
        2 * self.waves.len() + 2 * r
    }
    fn offset(&self) -> usize {
        2 * self.waves.len() + 2 * self.ramps.len()
    }
    /// The phase of a wave at sample `k` of the window, reduced as the recording's time base: θ =
    /// 2π·frac(f·i/f_s) + φ with i the sample index in the recording.
    fn theta(&self, w: &Wave, k: usize) -> f64 {
        TAU * (w.freq * ((self.first + k) as f64 / self.fs)).fract() + w.phase
    }
    /// τ at sample `k`: −1 at the first sample of the window, +1 at the last.
    fn tau(&self, k: usize) -> f64 {
        let mid = (self.n as f64 - 1.0) / 2.0;
        let half = mid.max(1.0);
        (k as f64 - mid) / half
    }
}

fn wave(freq: f64, phase: f64, on: Range<usize>, first: usize, fs: f64) -> Wave {
    Wave {
        freq,
        phase,
        omega: TAU * freq / fs,
        psi: TAU * (freq * (first as f64 / fs)).fract() + phase,
        on,
    }
}

/// The terms fitted in the window `first..first + n` for `drives`; `primary[d]` marks the drives whose
/// own window this is (they must hold a cycle and stay off the mains). In order: the drives' waves
/// ([`PlanWindow::waves`]), their separation ([`PlanWindow::check_separated`]), the mains
/// ([`PlanWindow::line_collisions`], [`PlanWindow::line_harmonics`]), the amplitude slopes
/// ([`PlanWindow::ramps`]), and more samples than terms.
fn plan_window(
    first: usize,
    n: usize,
    fs: f64,
    drives: &[Drive],
    primary: &[bool],
    opts: &LockinOptions,
) -> Result<Plan> {
    let w = PlanWindow {
        first,
        n,
        fs,
        drives,
        primary,
        resolution: fs / n.max(1) as f64, // 1/T
        label: window_label(first, n, fs, drives, primary),
    };
    let mut waves = w.waves()?;
    w.check_separated(&waves)?;
    let line_collisions = w.line_collisions(opts)?;
    let (line_harmonics, skipped_harmonics) = w.line_harmonics(opts, &mut waves);
    let ramps = w.ramps(opts, &waves)?;
    let plan = Plan {
        first,
        n,
        fs,
        waves,
        drives: drives.len(),
        ramps,
        slope: opts.slope,
        line_harmonics,
        skipped_harmonics,
        line_collisions,
        label: w.label,
    };
    let p = plan.terms();
    if n <= p {
        return Err(Error::NotEnoughData(format!(
            "{}: its window holds {n} sample(s), but {p} terms are fitted; \
             lengthen the window or fit fewer terms (harmonics, drift, amplitude slopes)",
            plan.label
        )));
    }
    Ok(plan)
}

/// How errors name the window `first..first + n`: by its primary drives' excitations, else by its
/// samples and times.
fn window_label(first: usize, n: usize, fs: f64, drives: &[Drive], primary: &[bool]) -> String {
    let win = first..first + n;
    let names: Vec<&str> = drives
        .iter()
        .zip(primary)
        .filter(|(_, p)| **p)
        .map(|(d, _)| d.name.as_str())
        .collect();
    match names.len() {
        0 => format!(
            "the window of samples {}..{} ({}..{} s)",
            win.start,
            win.end,
            fmt_num(win.start as f64 / fs),
            fmt_num(win.end as f64 / fs)
        ),
        1 => format!("excitation `{}`", names[0]),
        _ => format!("excitations `{}`", names.join("`, `")),
    }
}

/// What the steps of [`plan_window`] share: the window, its drives and which are its own, its
/// frequency resolution 1/T = f_s/n, and its name in errors.
struct PlanWindow<'a> {
    first: usize,
    n: usize,
    fs: f64,
    drives: &'a [Drive],
    primary: &'a [bool],
    resolution: f64,
    label: String,
}

impl PlanWindow<'_> {
    /// Each drive's wave over the part of the window it is on ([`check_drive`] first); an error
    /// for a drive not on in the window, or a primary one holding less than one cycle.
    fn waves(&self) -> Result<Vec<Wave>> {
        let (first, n, fs) = (self.first, self.n, self.fs);
        let (label, resolution) = (&self.label, self.resolution);
        let win = first..first + n;
        let mut waves = Vec::with_capacity(self.drives.len());
        for (d, &own) in self.drives.iter().zip(self.primary) {
            check_drive(d, fs)?;
            let on = overlap(&win, &window_of(d, fs, win.end));
            if on.is_empty() {
                return Err(Error::Inconsistent(format!(
                    "excitation `{}` ({}..{} s) is not on in {label}",
                    d.name,
                    fmt_num(d.start),
                    fmt_num(d.stop)
                )));
            }
            if own && d.frequency < resolution {
                return Err(Error::NotEnoughData(format!(
                    "excitation `{}`: its window of {} s holds less than one cycle of {} Hz, so the drive \
                     cannot be told from the offset and drift; lengthen the window",
                    d.name,
                    fmt_num(n as f64 / fs),
                    fmt_num(d.frequency)
                )));
            }
            waves.push(wave(
                d.frequency,
                d.phase,
                on.start - first..on.end - first,
                first,
                fs,
            ));
        }
        Ok(waves)
    }

    /// No two drives on at the same time at frequencies closer than the resolution 1/T (the
    /// error names the primary one first).
    fn check_separated(&self, waves: &[Wave]) -> Result<()> {
        let (drives, primary) = (self.drives, self.primary);
        let (label, resolution) = (&self.label, self.resolution);
        for (i, d) in drives.iter().enumerate() {
            for (j, o) in drives.iter().enumerate().skip(i + 1) {
                if overlap(&waves[i].on, &waves[j].on).is_empty()
                    || (o.frequency - d.frequency).abs() >= resolution
                {
                    continue;
                }
                let (d, o) = if primary[j] && !primary[i] {
                    (o, d)
                } else {
                    (d, o)
                };
                return Err(Error::Inconsistent(format!(
                    "excitations `{}` ({} Hz) and `{}` ({} Hz) are on at the same time at frequencies closer \
                     than the resolution 1/T = {resolution:.3} Hz of {label}'s window, so they cannot be told \
                     apart; drive them at different frequencies or at different times",
                    d.name,
                    fmt_num(d.frequency),
                    o.name,
                    fmt_num(o.frequency),
                )));
            }
        }
        Ok(())
    }

    /// Per drive, the mains frequencies (the line frequency and the fitted harmonics below f_s/2)
    /// within the resolution of a primary drive: the pickup there would be taken for the drive's
    /// response. An error unless [`LockinOptions::allow_line_collision`].
    fn line_collisions(&self, opts: &LockinOptions) -> Result<Vec<Vec<f64>>> {
        let (fs, drives, primary) = (self.fs, self.drives, self.primary);
        let resolution = self.resolution;
        // A drive at the line frequency or a fitted harmonic: the pickup there would be taken for the
        // drive's response (the fundamental is always checked: the mains is there whether fitted or not).
        let mut line_collisions = vec![Vec::new(); drives.len()];
        if let Some(fl) = opts.line_frequency {
            for (k, d) in drives.iter().enumerate().filter(|(k, _)| primary[*k]) {
                for h in 1..=opts.harmonics.max(1) {
                    let f = fl * h as f64;
                    if f >= fs / 2.0 {
                        break;
                    }
                    if (d.frequency - f).abs() < resolution {
                        if !opts.allow_line_collision {
                            return Err(Refused::LineCollision {
                                excitation: d.name.clone(),
                                frequency: d.frequency,
                                resolution,
                                harmonic: h,
                                mains: f,
                            }
                            .into());
                        }
                        line_collisions[k].push(f);
                    }
                }
            }
        }
        Ok(line_collisions)
    }

    /// The mains harmonics fitted (a wave each, added to `waves`) and those skipped: within the
    /// resolution of f_s/2 or of a drive.
    fn line_harmonics(&self, opts: &LockinOptions, waves: &mut Vec<Wave>) -> (Vec<f64>, Vec<f64>) {
        let (first, n, fs, drives) = (self.first, self.n, self.fs, self.drives);
        let resolution = self.resolution;
        let mut line_harmonics = Vec::new();
        let mut skipped_harmonics = Vec::new();
        if let Some(fl) = opts.line_frequency {
            for h in 1..=opts.harmonics {
                let f = fl * h as f64;
                if f >= fs / 2.0 - resolution
                    || drives.iter().any(|d| (d.frequency - f).abs() < resolution)
                {
                    skipped_harmonics.push(f);
                } else {
                    line_harmonics.push(f);
                    waves.push(wave(f, 0.0, 0..n, first, fs));
                }
            }
        }
        (line_harmonics, skipped_harmonics)
    }

    /// The drives whose amplitude slopes are fitted (module doc, "A moving array"): those on
    /// throughout the window, per [`LockinOptions::amplitude_slope`], where every two of them are
    /// at least [`RAMP_RESOLUTION`]/T apart (closer, their slopes are nearly collinear with the
    /// neighbours' waves); asked for ([`AmplitudeSlope::On`]) where they are not, an error.
    fn ramps(&self, opts: &LockinOptions, waves: &[Wave]) -> Result<Vec<usize>> {
        let (n, drives) = (self.n, self.drives);
        let (label, resolution) = (&self.label, self.resolution);
        // Amplitude slopes for the drives on throughout the window (module doc, "A moving array").
        let full: Vec<usize> = (0..drives.len())
            .filter(|&u| waves[u].on == (0..n))
            .collect();
        // Slopes of drives closer than 2/T are nearly collinear with the neighbours' waves (17 drives
        // 1/T apart: singular; 1.5/T: condition 4e5; 2/T: 2.3), so they need a window of 2/Δf.
        let closest = full
            .iter()
            .flat_map(|&u| full.iter().filter(move |&&v| v > u).map(move |&v| (u, v)))
            .min_by(|a, b| {
                let d = |(u, v): (usize, usize)| (drives[u].frequency - drives[v].frequency).abs();
                d(*a).total_cmp(&d(*b))
            });
        let resolved = match closest {
            Some((u, v)) => {
                (drives[u].frequency - drives[v].frequency).abs()
                    >= RAMP_RESOLUTION * resolution * (1.0 - 1e-9)
            }
            None => true,
        };
        Ok(match opts.amplitude_slope {
            AmplitudeSlope::Off => Vec::new(),
            AmplitudeSlope::Auto if full.len() < 2 || !resolved => Vec::new(),
            AmplitudeSlope::Auto => full,
            AmplitudeSlope::On => {
                if let (false, Some((u, v))) = (resolved, closest) {
                    return Err(Error::Inconsistent(format!(
                        "{label}: amplitude slopes need the drives on throughout the window at least                      {RAMP_RESOLUTION}/T = {} Hz apart, but `{}` ({} Hz) and `{}` ({} Hz) are closer;                      lengthen the window to {} s or more, or fit constant amplitudes (amplitude                      slope `auto` or `off`)",
                        fmt_num(RAMP_RESOLUTION * resolution),
                        drives[u].name,
                        fmt_num(drives[u].frequency),
                        drives[v].name,
                        fmt_num(drives[v].frequency),
                        fmt_num(RAMP_RESOLUTION / (drives[u].frequency - drives[v].frequency).abs())
                    )));
                }
                full
            }
        })
    }
}

// ------------------------------------------------------------------------------- the normal equations

/// The centred Dirichlet kernel D(w) = Σ_j cos(wj) over the n points j = −(n−1)/2, …, (n−1)/2, and
/// its first two derivatives in w: D′ = −Σ j sin(wj), D″ = −Σ j² cos(wj) (module doc, "A moving
/// array"). `w` is reduced to (−π, π].
///
/// With a = w/2 and x = n·a, D = sin x / sin a; for |x| > 1 its derivatives in closed form,
/// dD/da = P / sin²a with P = n cos x sin a − sin x cos a, and
/// d²D/da² = [(1 − n²) sin x sin²a − 2P cos a] / sin³a (no worse than a factor ~3 of cancellation
/// there); for |x| ≤ 1 the Taylor series in w, D = Σ_m (−1)^m w^{2m} Σ_j j^{2m} / (2m)!, summed with
/// the power sums of the points (exact to rounding, 13 terms for |x| ≤ 1).
fn dirichlet_derivatives(n: usize, w: f64, powers: &mut PowerSums) -> [f64; 3] {
    let nf = n as f64;
    if w == 0.0 {
        // Σ_j 1, −Σ_j j sin 0 and −Σ_j j² = −n(n² − 1)/12 (a column against itself, the offset).
        return [nf, 0.0, -nf * (nf * nf - 1.0) / 12.0];
    }
    let a = 0.5 * w;
    let x = nf * a;
    if x.abs() > 1.0 {
        let (sa, ca) = a.sin_cos();
        let (sx, cx) = x.sin_cos();
        let d0 = sx / sa;
        let pp = nf * cx * sa - sx * ca;
        let d1 = pp / (sa * sa);
        let d2 = ((1.0 - nf * nf) * sx * sa * sa - 2.0 * pp * ca) / (sa * sa * sa);
        // d/dw = ½ d/da.
        return [d0, 0.5 * d1, 0.25 * d2];
    }
    // Σ_j j^{2m} = h^{2m} Q_{2m} with h = n/2 and Q_q = Σ_j (j/h)^q ≤ n; y = w·h = x.
    let q = powers.get(n);
    let h = 0.5 * nf;
    let y = x;
    let (mut d0, mut d1, mut d2) = (0.0, 0.0, 0.0);
    // term_m = (−1)^m y^{2m} Q_{2m} / (2m)!, and its first two derivatives in y.
    let mut prev = 1.0; // y^{2m−2}
    let mut fact = 1.0; // (2m)!
    for (m, q2m) in q.iter().enumerate() {
        let sign = if m % 2 == 0 { 1.0 } else { -1.0 };
        let mf = m as f64;
        if m == 0 {
            d0 += q2m;
        } else {
            d0 += sign * prev * y * y * q2m / fact;
            d1 += sign * 2.0 * mf * prev * y * q2m / fact;
            d2 += sign * 2.0 * mf * (2.0 * mf - 1.0) * prev * q2m / fact;
            prev *= y * y;
        }
        fact *= (2.0 * mf + 1.0) * (2.0 * mf + 2.0);
    }
    [d0, h * d1, h * h * d2]
}

/// Terms of the Taylor series in [`dirichlet_derivatives`].
const POWER_TERMS: usize = 14;

/// Q_{2m} = Σ_j (j/h)^{2m}, m = 0..[`POWER_TERMS`], over the centred points of n samples (h = n/2),
/// per n, computed once.
#[derive(Default)]
struct PowerSums {
    cache: Vec<(usize, [f64; POWER_TERMS])>,
}

impl PowerSums {
    fn get(&mut self, n: usize) -> [f64; POWER_TERMS] {
        if let Some((_, q)) = self.cache.iter().find(|(m, _)| *m == n) {
            return *q;
        }
        let h = 0.5 * n as f64;
        let mut q = [0.0; POWER_TERMS];
        let c = 0.5 * (n as f64 - 1.0);
        for k in 0..n {
            let u2 = ((k as f64 - c) / h).powi(2);
            let mut p = 1.0;
            for v in q.iter_mut() {
                *v += p;
                p *= u2;
            }
        }
        self.cache.push((n, q));
        q
    }
}

/// Σ_{k∈r} τ_k^q e^{i(Ωk+ψ)} for q = 0, 1, 2, each as (re, im), with τ the window's drift variable
/// (k relative to the window; module doc): about the centre c of r, k = c + j and τ = (j + δ)/H
/// with δ = c − (N−1)/2 and H the window's half-length, so Σ e^{i(Ωk+ψ)} = e^{i(Ωc+ψ)} F₀,
/// Σ τ e^{i(Ωk+ψ)} = e^{i(Ωc+ψ)} (F₁ + δF₀)/H and Σ τ² e^{i(Ωk+ψ)} = e^{i(Ωc+ψ)} (F₂ + 2δF₁ + δ²F₀)/H²,
/// with F₀ = D (the Dirichlet kernel sin(nΩ/2)/sin(Ω/2)), F₁ = Σ j e^{iΩj} = −iD′ and
/// F₂ = Σ j² e^{iΩj} = −D″. Ω is reduced to (−π, π] (e^{iΩk} does not change at integer k).
fn moments(
    plan: &Plan,
    omega: f64,
    psi: f64,
    r: &Range<usize>,
    powers: &mut PowerSums,
) -> [(f64, f64); 3] {
    let n = r.len();
    if n == 0 {
        return [(0.0, 0.0); 3];
    }
    let w = omega - TAU * (omega / TAU).round();
    let [d0, d1, d2] = dirichlet_derivatives(n, w, powers);
    let mid = (plan.n as f64 - 1.0) / 2.0;
    let half = mid.max(1.0);
    let centre = r.start as f64 + 0.5 * (n as f64 - 1.0);
    let delta = centre - mid;
    // Σ (j + δ)^q e^{iwj} as (re, im): F₀ = (d0, 0), F₁ = (0, −d1), F₂ = (−d2, 0).
    let f = [
        (d0, 0.0),
        (delta * d0 / half, -d1 / half),
        (
            (-d2 + delta * delta * d0) / (half * half),
            -2.0 * delta * d1 / (half * half),
        ),
    ];
    let (s, c) = (w * centre + psi).sin_cos();
    f.map(|(re, im)| (re * c - im * s, re * s + im * c))
}

/// G = XᵀX in closed form (module doc): the wave, amplitude-slope, offset and drift columns. The
/// sums over two waves' common samples at the difference and at the sum of their frequencies are
/// formed once per pair of waves, for every power of τ their columns need.
fn gram(plan: &Plan) -> DMatrix<f64> {
    let p = plan.terms();
    let mut g = DMatrix::<f64>::zeros(p, p);
    let w = &plan.waves;
    let mut powers = PowerSums::default();
    // Each wave's column pairs: (power of τ, first column): its own, then its amplitude slope's.
    let pairs: Vec<Vec<(usize, usize)>> = (0..w.len())
        .map(|u| {
            let ramp = plan.ramps.iter().position(|&v| v == u);
            std::iter::once((0, 2 * u))
                .chain(ramp.map(|r| (1, plan.ramp_column(r))))
                .collect()
        })
        .collect();
    for u in 0..w.len() {
        for v in u..w.len() {
            let r = overlap(&w[u].on, &w[v].on);
            if r.is_empty() {
                continue;
            }
            let minus = moments(
                plan,
                w[u].omega - w[v].omega,
                w[u].psi - w[v].psi,
                &r,
                &mut powers,
            );
            let plus = moments(
                plan,
                w[u].omega + w[v].omega,
                w[u].psi + w[v].psi,
                &r,
                &mut powers,
            );
            for &(mu, cu0) in &pairs[u] {
                for &(mv, cv0) in &pairs[v] {
                    if u == v && mu > mv {
                        continue; // the transpose of (mv, mu)
                    }
                    let ((cm, sm), (cp, sp)) = (minus[mu + mv], plus[mu + mv]);
                    let (su, cu, sv, cv) = (cu0, cu0 + 1, cv0, cv0 + 1);
                    let ss = 0.5 * (cm - cp);
                    let sc = 0.5 * (sp + sm); // Σ sin θ_u cos θ_v
                    let cs = 0.5 * (sp - sm); // Σ cos θ_u sin θ_v
                    let cc = 0.5 * (cm + cp);
                    for (i, j, x) in [(su, sv, ss), (su, cv, sc), (cu, sv, cs), (cu, cv, cc)] {
                        g[(i, j)] = x;
                        g[(j, i)] = x;
                    }
                }
            }
        }
    }
    // The offset (Σ x_j) and the drift (Σ τ x_j: one power of τ above the column's own).
    let off = plan.offset();
    let drift = plan.slope.then_some(off + 1);
    for (u, wu) in w.iter().enumerate() {
        let m = moments(plan, wu.omega, wu.psi, &wu.on, &mut powers);
        for &(q, c0) in &pairs[u] {
            for (row, q) in [(Some(off), q), (drift, q + 1)] {
                let Some(row) = row else { continue };
                let (c, s) = m[q];
                for (j, x) in [(c0, s), (c0 + 1, c)] {
                    g[(row, j)] = x;
                    g[(j, row)] = x;
                }
            }
        }
    }
    g[(off, off)] = plan.n as f64;
    if let Some(drift) = drift {
        // Σ τ = 0 over the window (τ is odd about its centre); Σ τ² = Σ_k (k − (N−1)/2)²/H² =
        // N(N² − 1)/(12H²).
        let (nf, half) = (plan.n as f64, ((plan.n as f64 - 1.0) / 2.0).max(1.0));
        g[(drift, drift)] = nf * (nf * nf - 1.0) / (12.0 * half * half);
    }
    g
}

/// Writes rows `k0..k0 + rows` of the design into `x` (column-major, `rows` × p).
fn fill_design(plan: &Plan, k0: usize, rows: usize, x: &mut [f64]) {
    let off = plan.offset();
    for (u, w) in plan.waves.iter().enumerate() {
        let (sin_col, rest) = x[2 * u * rows..].split_at_mut(rows);
        let cos_col = &mut rest[..rows];
        let a = w.on.start.clamp(k0, k0 + rows);
        let e = w.on.end.clamp(a, k0 + rows);
        sin_col[..a - k0].fill(0.0);
        cos_col[..a - k0].fill(0.0);
        sin_col[e - k0..].fill(0.0);
        cos_col[e - k0..].fill(0.0);
        if e > a {
            rotate_into(
                plan.theta(w, a),
                w.omega,
                &mut sin_col[a - k0..e - k0],
                &mut cos_col[a - k0..e - k0],
            );
        }
    }
    // The amplitude slopes: τ times the wave's columns (τ affine in k, as `Plan::tau`).
    let mid = (plan.n as f64 - 1.0) / 2.0;
    let inv_half = 1.0 / mid.max(1.0);
    let base = k0 as f64 - mid;
    for (r, &u) in plan.ramps.iter().enumerate() {
        let (waves, ramp) = x.split_at_mut(plan.ramp_column(r) * rows);
        let (src_s, src_c) = waves[2 * u * rows..(2 * u + 2) * rows].split_at(rows);
        let (dst_s, dst_c) = ramp[..2 * rows].split_at_mut(rows);
        for i in 0..rows {
            let t = (base + i as f64) * inv_half;
            dst_s[i] = t * src_s[i];
            dst_c[i] = t * src_c[i];
        }
    }
    x[off * rows..(off + 1) * rows].fill(1.0);
    if plan.slope {
        for (i, v) in x[(off + 1) * rows..(off + 2) * rows].iter_mut().enumerate() {
            *v = plan.tau(k0 + i);
        }
    }
}

/// Interleaved lanes of [`rotate_into`]: independent recurrences, enough to hide the latency of
/// each step's multiply and add (four 128-bit vectors each of sin and cos: with the step's
/// constants they fit the portable build's sixteen SSE2 registers).
const ROTATION_LANES: usize = 8;

/// sin and cos of θ₀ + kΩ, k = 0.., by rotation in [`ROTATION_LANES`] interleaved lanes (seeded
/// exactly at θ₀, the lanes by successive rotations of Ω, then each stepped by L·Ω).
fn rotate_into(theta0: f64, omega: f64, sin: &mut [f64], cos: &mut [f64]) {
    const L: usize = ROTATION_LANES;
    let (s1, c1) = omega.sin_cos();
    let (s4, c4) = (L as f64 * omega).sin_cos();
    let mut ls = [0.0; L];
    let mut lc = [0.0; L];
    (ls[0], lc[0]) = theta0.sin_cos();
    for l in 1..L {
        ls[l] = ls[l - 1] * c1 + lc[l - 1] * s1;
        lc[l] = lc[l - 1] * c1 - ls[l - 1] * s1;
    }
    let mut sc = sin.chunks_exact_mut(L);
    let mut cc = cos.chunks_exact_mut(L);
    for (so, co) in (&mut sc).zip(&mut cc) {
        for l in 0..L {
            so[l] = ls[l];
            co[l] = lc[l];
            let (s, c) = (ls[l], lc[l]);
            ls[l] = s * c4 + c * s4;
            lc[l] = c * c4 - s * s4;
        }
    }
    for (l, (so, co)) in sc
        .into_remainder()
        .iter_mut()
        .zip(cc.into_remainder())
        .enumerate()
    {
        *so = ls[l];
        *co = lc[l];
    }
}

/// Independent accumulator lanes of the streamed sums: four vectors of four, enough to hide the
/// latency of the additions (a single vector accumulator waits on itself every step).
const LANES: usize = 16;

/// Writes y − y0 into `out` and returns Σ(y − y0)², in [`LANES`] lanes (one pass that vectorizes
/// and is not latency-bound).
fn shift_into(y: &[f64], y0: f64, out: &mut [f64]) -> f64 {
    let mut acc = [0.0f64; LANES];
    let mut yc = y.chunks_exact(LANES);
    let mut oc = out.chunks_exact_mut(LANES);
    for (v, o) in (&mut yc).zip(&mut oc) {
        let v: &[f64; LANES] = v.try_into().expect("a chunk of LANES");
        for l in 0..LANES {
            let d = v[l] - y0;
            o[l] = d;
            acc[l] += d * d;
        }
    }
    let mut tail = 0.0;
    for (v, o) in yc.remainder().iter().zip(oc.into_remainder()) {
        let d = v - y0;
        *o = d;
        tail += d * d;
    }
    reduce(&acc) + tail
}

/// The lanes' sum, pairwise.
fn reduce(acc: &[f64; LANES]) -> f64 {
    let mut h = *acc;
    let mut w = LANES / 2;
    while w > 0 {
        for l in 0..w {
            h[l] += h[l + w];
        }
        w /= 2;
    }
    h[0]
}

/// Partial sums over some blocks: Z = (Y − y₀) X (channels × p) and Σ(y − y₀)² per channel.
struct Sums {
    z: Array2<f64>,
    ss: Vec<f64>,
}

/// One thread's buffer of shifted samples: one row of [`BLOCK`] (or fewer) samples per channel
/// and block of its task, zero-padded (row-major).
struct Scratch {
    y: Vec<f64>,
}

thread_local! {
    /// Each thread's buffer, kept between windows (allocating and faulting it in per task costs a
    /// noticeable part of the fit).
    static SCRATCH: std::cell::RefCell<Scratch> = const {
        std::cell::RefCell::new(Scratch { y: Vec::new() })
    };
}

/// The window's blocks (module doc): its samples cut at every wave's switch-on and switch-off, each
/// piece into blocks of at most [`BLOCK`] samples of nearly equal length, so that every wave is on
/// throughout a block or off throughout it.
fn blocks(plan: &Plan) -> Vec<Range<usize>> {
    let mut edges: Vec<usize> = [0, plan.n]
        .into_iter()
        .chain(plan.waves.iter().flat_map(|w| [w.on.start, w.on.end]))
        .filter(|&k| k <= plan.n)
        .collect();
    edges.sort_unstable();
    edges.dedup();
    let mut out = Vec::new();
    for piece in edges.windows(2) {
        let (a, len) = (piece[0], piece[1] - piece[0]);
        let count = len.div_ceil(BLOCK);
        let size = len.div_ceil(count);
        out.extend((0..count).map(|i| a + i * size..(a + (i + 1) * size).min(piece[1])));
    }
    out
}

/// The design of one block of `len` samples at phase 0 (module doc): `plan`'s terms with every wave
/// on throughout, θ_u(i) = Ω_u i and τ across the block.
fn block_plan(plan: &Plan, len: usize) -> Plan {
    Plan {
        first: 0,
        n: len,
        fs: plan.fs,
        waves: plan
            .waves
            .iter()
            .map(|w| Wave {
                freq: w.freq,
                phase: 0.0,
                omega: w.omega,
                psi: 0.0,
                on: 0..len,
            })
            .collect(),
        drives: plan.drives,
        ramps: plan.ramps.clone(),
        slope: plan.slope,
        line_harmonics: Vec::new(),
        skipped_harmonics: Vec::new(),
        line_collisions: Vec::new(),
        label: plan.label.clone(),
    }
}

/// The sums over `blocks` of the window (module doc): each block's samples are shifted by y₀ into a
/// row of the buffer in the pass that sums their squares, one product W = Y X₀ with the phase-0
/// block design `x0` (`len0` × p, column-major) serves every channel and block, and each block's
/// row of W is turned into its part of z by the rotations to the block's phases and τ's affine map.
fn stream_sums(
    plan: &Plan,
    data: &ArrayView2<f64>,
    y0: &[f64],
    blocks: &[Range<usize>],
    x0: &[f64],
    len0: usize,
    scratch: &mut Scratch,
) -> Sums {
    let (nch, nb, p) = (data.nrows(), blocks.len(), plan.terms());
    let y = &mut scratch.y;
    y.resize(nch * nb * len0, 0.0);
    let mut ss = vec![0.0; nch];
    for (c, (row, (&y0, ss))) in data
        .rows()
        .into_iter()
        .zip(y0.iter().zip(&mut ss))
        .enumerate()
    {
        for (b, r) in blocks.iter().enumerate() {
            let out = &mut y[(c * nb + b) * len0..(c * nb + b + 1) * len0];
            let (head, pad) = out.split_at_mut(r.len());
            let v = row.slice(s![r.clone()]);
            *ss += match v.as_slice() {
                Some(v) => shift_into(v, y0, head),
                None => shift_into(&v.to_vec(), y0, head),
            };
            pad.fill(0.0);
        }
    }
    let yv = ArrayView2::from_shape((nch * nb, len0), &y[..]).expect("block buffer shape");
    let xv = ArrayView2::from_shape((len0, p).f(), x0).expect("block design shape");
    let mut w = Array2::<f64>::zeros((nch * nb, p));
    ndarray::linalg::general_mat_mul(1.0, &yv, &xv, 0.0, &mut w);
    // τ(k_b + i) = a_b + g τ₀(i), τ₀ the block design's: a_b is τ at the block's centre, g the
    // ratio of the half-lengths.
    let (mid, mid0) = ((plan.n as f64 - 1.0) / 2.0, (len0 as f64 - 1.0) / 2.0);
    let half = mid.max(1.0);
    let g = mid0.max(1.0) / half;
    let off = plan.offset();
    let mut z = Array2::<f64>::zeros((nch, p));
    for (b, r) in blocks.iter().enumerate() {
        let a = (r.start as f64 + mid0 - mid) / half;
        // (sin, cos) of each wave's phase at the block's first sample; None where it is off.
        let phases: Vec<Option<(f64, f64)>> = plan
            .waves
            .iter()
            .map(|wv| {
                (wv.on.start <= r.start && r.end <= wv.on.end)
                    .then(|| plan.theta(wv, r.start).sin_cos())
            })
            .collect();
        for c in 0..nch {
            let wr = w.row(c * nb + b);
            let mut zr = z.row_mut(c);
            // sin(θ_b + Ωi) = sin θ_b cos Ωi + cos θ_b sin Ωi, cos(θ_b + Ωi) = cos θ_b cos Ωi − sin θ_b sin Ωi.
            let turn = |j: usize, (sn, cs): (f64, f64)| {
                (sn * wr[j + 1] + cs * wr[j], cs * wr[j + 1] - sn * wr[j])
            };
            for (u, ph) in phases.iter().enumerate() {
                if let Some(ph) = *ph {
                    let (zs, zc) = turn(2 * u, ph);
                    zr[2 * u] += zs;
                    zr[2 * u + 1] += zc;
                }
            }
            for (k, &u) in plan.ramps.iter().enumerate() {
                if let Some(ph) = phases[u] {
                    let (ws, wc) = turn(2 * u, ph);
                    let j = plan.ramp_column(k);
                    let (rs, rc) = turn(j, ph);
                    zr[j] += a * ws + g * rs;
                    zr[j + 1] += a * wc + g * rc;
                }
            }
            zr[off] += wr[off];
            if plan.slope {
                zr[off + 1] += a * wr[off] + g * wr[off + 1];
            }
        }
    }
    Sums { z, ss }
}

/// The streamed sums of a window (module doc): z of the shifted data and ‖y − y₀‖², checked finite.
fn streamed(
    plan: &Plan,
    data: &ArrayView2<f64>,
    y0: &[f64],
    names: Option<&[String]>,
) -> Result<(Array2<f64>, Vec<f64>)> {
    let nch = data.nrows();
    let p = plan.terms();
    let blocks = blocks(plan);
    let len0 = blocks.iter().map(|r| r.len()).max().unwrap_or(0);
    let mut x0 = vec![0.0; len0 * p];
    fill_design(&block_plan(plan, len0), 0, len0, &mut x0);
    let parts: Vec<Sums> = blocks
        .par_chunks(BLOCKS_PER_TASK)
        .map(|task| {
            SCRATCH.with(|s| {
                let mut scratch = s.borrow_mut();
                stream_sums(plan, data, y0, task, &x0, len0, &mut scratch)
            })
        })
        .collect();
    let mut z = Array2::<f64>::zeros((nch, p));
    let mut ss = vec![0.0; nch];
    for part in &parts {
        z += &part.z;
        for (a, b) in ss.iter_mut().zip(&part.ss) {
            *a += b;
        }
    }
    if let Some(c) = ss.iter().position(|s| !s.is_finite()) {
        return Err(non_finite(plan, data, c, names));
    }
    Ok((z, ss))
}

/// The fitted coefficients of one window: `beta[(channel, term)]`, the residual sums of squares, the
/// unscaled covariance (XᵀX)⁻¹, G = XᵀX and the condition number of the column-scaled X.
struct Solved {
    beta: DMatrix<f64>,
    rss: Vec<f64>,
    cov: DMatrix<f64>,
    g: DMatrix<f64>,
    condition: f64,
}

fn singular(plan: &Plan, condition: f64) -> Error {
    Error::Numerical(format!(
        "{}: the lock-in design matrix is singular (condition {condition:.3e}); \
         two fitted frequencies (drives or mains harmonics) cannot be told apart in this window",
        plan.label
    ))
}

/// The first non-finite sample of channel `c` in the window, as an error.
fn non_finite(plan: &Plan, data: &ArrayView2<f64>, c: usize, names: Option<&[String]>) -> Error {
    let name = names
        .and_then(|n| n.get(c))
        .map_or(format!("row {c}"), |n| format!("`{n}`"));
    match data.row(c).iter().position(|x| !x.is_finite()) {
        Some(k) => {
            let i = plan.first + k;
            Error::Inconsistent(format!(
                "channel {name} has the non-finite value {} at sample {i} (t = {} s), in {}; remove or \
                 interpolate the bad samples before lock-in, or leave the channel out",
                data[(c, k)],
                fmt_num(i as f64 / plan.fs),
                plan.label
            ))
        }
        None => Error::Inconsistent(format!(
            "channel {name}: its samples in {} are too large to square (|y| > 1e154); rescale the data",
            plan.label
        )),
    }
}

/// The fit by the normal equations (module doc); `None` when the design is too ill-conditioned for
/// them.
fn solve_normal(
    plan: &Plan,
    data: &ArrayView2<f64>,
    y0: &[f64],
    names: Option<&[String]>,
) -> Result<Option<Solved>> {
    // G depends on the terms only: it is formed and inverted while the samples stream.
    let (sums, inverse) = rayon::join(
        || streamed(plan, data, y0, names),
        || {
            let g = gram(plan);
            invert(plan, &g).map(|inv| inv.map(|inv| (inv, g)))
        },
    );
    let (z, ss) = sums?;
    let Some(((cov, condition), g)) = inverse? else {
        return Ok(None);
    };
    Ok(Some(solved_from(&z, &ss, cov, g, condition)))
}

/// (XᵀX)⁻¹ and the scaled condition κ from G (module doc, "Solve"); `None` when κ is too large for
/// the normal equations.
fn invert(plan: &Plan, g: &DMatrix<f64>) -> Result<Option<(DMatrix<f64>, f64)>> {
    let p = g.nrows();
    let scale: Vec<f64> = (0..p).map(|j| g[(j, j)]).collect();
    if scale.iter().any(|v| !(v.is_finite() && *v > 0.0)) {
        return Err(singular(plan, f64::INFINITY));
    }
    let d: Vec<f64> = scale.iter().map(|v| 1.0 / v.sqrt()).collect();
    let gn = DMatrix::from_fn(p, p, |i, j| g[(i, j)] * d[i] * d[j]);
    let tri = nalgebra::linalg::SymmetricTridiagonal::new(gn.clone());
    let (lmin, lmax) =
        extreme_eigenvalues(tri.diagonal().as_slice(), tri.off_diagonal().as_slice());
    let condition = if lmin > 0.0 {
        (lmax / lmin).sqrt()
    } else {
        f64::INFINITY
    };
    if condition.is_nan() || condition > NORMAL_EQUATIONS_MAX_CONDITION {
        return Ok(None);
    }
    let Some(chol) = gn.cholesky() else {
        return Ok(None);
    };
    let gn_inv = chol.inverse();
    let cov = DMatrix::from_fn(p, p, |i, j| gn_inv[(i, j)] * d[i] * d[j]);
    Ok(Some((cov, condition)))
}

/// The smallest and the largest eigenvalue of the symmetric tridiagonal matrix with diagonal `a` and
/// off-diagonal `b`, by bisection on Sturm counts (the number of eigenvalues below x is the number
/// of negative pivots of T − xI = LDLᵀ) inside the Gershgorin interval, to the last bit of their
/// interval: as accurate as a full QL iteration (an absolute error of a few ε‖T‖), at O(p) per step.
/// NaN when an entry is not finite.
fn extreme_eigenvalues(a: &[f64], b: &[f64]) -> (f64, f64) {
    let n = a.len();
    if n == 0 || a.iter().chain(b).any(|v| !v.is_finite()) {
        return (f64::NAN, f64::NAN);
    }
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for i in 0..n {
        let r = if i > 0 { b[i - 1].abs() } else { 0.0 } + b.get(i).map_or(0.0, |v| v.abs());
        lo = lo.min(a[i] - r);
        hi = hi.max(a[i] + r);
    }
    let norm = lo.abs().max(hi.abs());
    // A pivot of exactly 0 is replaced by a tiny one of the same sign convention (LAPACK's dstebz).
    let tiny = f64::MIN_POSITIVE / f64::EPSILON;
    // The number of eigenvalues below each of two points: two independent chains of divisions in
    // one loop, so that one's latency hides the other's.
    let below = |x: [f64; 2]| {
        let mut count = [0usize; 2];
        let mut q = [1.0f64; 2];
        for i in 0..n {
            let e2 = if i > 0 { b[i - 1] * b[i - 1] } else { 0.0 };
            for l in 0..2 {
                q[l] = a[i] - x[l] - e2 / q[l];
                if q[l].abs() < tiny {
                    q[l] = -tiny;
                }
                count[l] += usize::from(q[l] < 0.0);
            }
        }
        count
    };
    // The smallest eigenvalue is where the count passes from 0 to 1, the largest from n − 1 to n:
    // both intervals are halved together until each is down to its last bits.
    let (mut l, mut h) = ([lo; 2], [hi; 2]);
    let mut done = [false; 2];
    loop {
        let m = [0.5 * (l[0] + h[0]), 0.5 * (l[1] + h[1])];
        for k in 0..2 {
            done[k] = done[k]
                || m[k] <= l[k]
                || m[k] >= h[k]
                || h[k] - l[k] <= 2.0 * f64::EPSILON * (m[k].abs() + f64::EPSILON * norm);
        }
        if done[0] && done[1] {
            return (m[0], m[1]);
        }
        let count = below(m);
        for (k, want) in [(0, 1), (1, n)] {
            if !done[k] {
                if count[k] >= want {
                    h[k] = m[k];
                } else {
                    l[k] = m[k];
                }
            }
        }
    }
}

/// β = z (XᵀX)⁻¹ and RSS = ‖y − y₀‖² − βᵀz per channel, from the streamed sums and the inverse.
fn solved_from(
    z: &Array2<f64>,
    ss: &[f64],
    cov: DMatrix<f64>,
    g: DMatrix<f64>,
    condition: f64,
) -> Solved {
    let (nch, p) = (z.nrows(), z.ncols());
    let zm = DMatrix::from_fn(nch, p, |c, j| z[(c, j)]);
    let beta = &zm * &cov; // cov is symmetric: βᵀ = zᵀ cov
    let rss = (0..nch)
        .map(|c| {
            let fit: f64 = (0..p).map(|j| beta[(c, j)] * zm[(c, j)]).sum();
            (ss[c] - fit).max(0.0)
        })
        .collect();
    Solved {
        beta,
        rss,
        cov,
        g,
        condition,
    }
}

/// The reference fit: X formed explicitly, columns scaled to unit norm, Householder QR, β = R⁻¹Qᵀy and
/// the residual formed per channel.
fn solve_qr(plan: &Plan, data: &ArrayView2<f64>, y0: &[f64]) -> Result<Solved> {
    let (n, p, nch) = (plan.n, plan.terms(), data.nrows());
    let mut x = DMatrix::<f64>::zeros(n, p);
    fill_design(plan, 0, n, x.as_mut_slice());
    let g = x.transpose() * &x;
    let mut norms = Vec::with_capacity(p);
    for mut c in x.column_iter_mut() {
        let nrm = c.norm();
        if nrm > 0.0 {
            c /= nrm;
        }
        norms.push(nrm);
    }
    let qr = x.qr();
    let q = qr.q();
    let r = qr.unpack_r();
    let sv = r.singular_values();
    let (smax, smin) = (sv.max(), sv.min());
    let condition = if smin > 0.0 {
        smax / smin
    } else {
        f64::INFINITY
    };
    if condition.is_nan() || condition >= SINGULAR_CONDITION || norms.contains(&0.0) {
        return Err(singular(plan, condition));
    }
    let rinv = r.try_inverse().ok_or_else(|| singular(plan, condition))?;
    let rr = &rinv * rinv.transpose();
    let cov = DMatrix::from_fn(p, p, |i, j| rr[(i, j)] / (norms[i] * norms[j]));
    let mut beta = DMatrix::<f64>::zeros(nch, p);
    let mut rss = vec![0.0; nch];
    for c in 0..nch {
        let y = nalgebra::DVector::from_iterator(n, data.row(c).iter().map(|v| v - y0[c]));
        let zq = q.tr_mul(&y);
        let b = &rinv * &zq;
        for j in 0..p {
            beta[(c, j)] = b[j] / norms[j];
        }
        rss[c] = (&y - &q * &zq).norm_squared();
    }
    Ok(Solved {
        beta,
        rss,
        cov,
        g,
        condition,
    })
}

/// Pearson correlation from its sums, 0 when either variance is not positive, clamped to [−1, 1].
fn correlation_of(cov: f64, var_a: f64, var_b: f64) -> f64 {
    if var_a > 0.0 && var_b > 0.0 {
        (cov / (var_a * var_b).sqrt()).clamp(-1.0, 1.0)
    } else {
        0.0
    }
}

fn assemble(plan: &Plan, drives: &[Drive], s: &Solved) -> WindowFit {
    let (n, p) = (plan.n as f64, plan.terms());
    let nch = s.beta.nrows();
    let off = plan.offset();
    let dof = (plan.n - p) as f64;
    let mut amplitudes = vec![Vec::with_capacity(plan.drives); nch];
    for (c, amps) in amplitudes.iter_mut().enumerate() {
        let s2 = s.rss[c] / dof;
        for (e, d) in drives.iter().enumerate() {
            let (js, jc) = (2 * e, 2 * e + 1);
            let (a, b) = (s.beta[(c, js)], s.beta[(c, jc)]);
            let g = |i: usize, j: usize| s.g[(i, j)];
            // The drive component d = a x_s + b x_c and the cleaned data r + d (module doc).
            let sum_d = a * g(off, js) + b * g(off, jc);
            let sum_dd = a * a * g(js, js) + 2.0 * a * b * g(js, jc) + b * b * g(jc, jc);
            let var_d = sum_dd - sum_d * sum_d / n;
            let var_clean = s.rss[c] + var_d;
            let sign = d.amplitude.signum();
            let var_ref = g(js, js) - g(off, js).powi(2) / n;
            let cov_ref = sign * (a * g(js, js) + b * g(js, jc)) - sign * g(off, js) * sum_d / n;
            let amp = d.amplitude;
            amps.push(DriveAmplitude {
                in_phase: a / amp,
                quadrature: b / amp,
                sd_in_phase: (s2 * s.cov[(js, js)]).max(0.0).sqrt() / amp.abs(),
                sd_quadrature: (s2 * s.cov[(jc, jc)]).max(0.0).sqrt() / amp.abs(),
                correlation: correlation_of(var_d, var_d, var_clean),
                reference_correlation: correlation_of(cov_ref, var_ref, var_clean),
            });
        }
    }
    let phase_lag = (0..plan.drives)
        .map(|e| {
            let (mut sa, mut sb) = (0.0, 0.0);
            for amps in &amplitudes {
                let x = &amps[e];
                sa += x.in_phase.abs();
                sb -= x.in_phase.signum() * x.quadrature;
            }
            if sa > 0.0 {
                sb.atan2(sa)
            } else {
                f64::NAN
            }
        })
        .collect();
    WindowFit {
        samples: plan.first..plan.first + plan.n,
        on: plan.waves[..plan.drives]
            .iter()
            .map(|w| plan.first + w.on.start..plan.first + w.on.end)
            .collect(),
        terms: p,
        condition: s.condition,
        amplitude_slope: (0..plan.drives).map(|e| plan.ramps.contains(&e)).collect(),
        line_harmonics: plan.line_harmonics.clone(),
        skipped_harmonics: plan.skipped_harmonics.clone(),
        line_collisions: plan.line_collisions.clone(),
        residual_rms: s.rss.iter().map(|r| (r / n).sqrt()).collect(),
        amplitudes,
        phase_lag,
    }
}

/// Each channel's first sample in the window, y₀ (0 where it is not finite: the streamed sums then
/// report the channel): the shift that the offset term absorbs.
fn first_samples(data: &ArrayView2<f64>) -> Vec<f64> {
    (0..data.nrows())
        .map(|c| {
            let v = data[(c, 0)];
            if v.is_finite() {
                v
            } else {
                0.0
            }
        })
        .collect()
}

/// The fit of a planned window: the normal equations, or QR where they are too ill-conditioned.
fn solve(
    plan: &Plan,
    data: &ArrayView2<f64>,
    y0: &[f64],
    names: Option<&[String]>,
) -> Result<Solved> {
    match solve_normal(plan, data, y0, names)? {
        Some(s) => Ok(s),
        None => solve_qr(plan, data, y0),
    }
}

fn fit_planned(
    plan: &Plan,
    data: &ArrayView2<f64>,
    drives: &[Drive],
    names: Option<&[String]>,
) -> Result<WindowFit> {
    let y0 = first_samples(data);
    Ok(assemble(plan, drives, &solve(plan, data, &y0, names)?))
}

/// Fits `drives` and the nuisance terms (offset, drift, mains harmonics; module doc) to every channel
/// over one window of samples: the primitive behind [`lockin`], for sliding windows (tracking).
///
/// `data` holds the window's samples, channels × samples (any memory layout); `first_sample` is the
/// index in the recording of its first column, so sample k is at t = (first_sample + k)/f_s and the
/// drive phases refer to t = 0. Each drive is fitted over the part of its [start, stop) inside the
/// window; a drive on for the whole window must hold one cycle and stay off the mains frequencies
/// (as in [`lockin`]); two drives on together must differ in frequency by at least the resolution
/// 1/T of the window. Amplitudes are per unit of [`Drive::amplitude`] (set it to 1 for data units).
///
/// Errors: [`Error::Inconsistent`] for a drive not on in the window, invalid drive fields, two drives
/// on together at indistinguishable frequencies, a drive at a mains frequency (unless allowed) or a
/// non-finite sample (naming channel row and sample); [`Error::InvalidOption`] for bad options;
/// [`Error::NotEnoughData`] for a window with no more samples than terms or less than one cycle of a
/// drive; [`Error::Numerical`] for a singular design.
pub fn fit_window(
    data: ArrayView2<f64>,
    first_sample: usize,
    sampling_frequency: f64,
    drives: &[Drive],
    opts: &LockinOptions,
) -> Result<WindowFit> {
    let plan = plan_of(&data, first_sample, sampling_frequency, drives, opts)?;
    fit_planned(&plan, &data, drives, None)
}

/// The checks and the plan of [`fit_window`].
fn plan_of(
    data: &ArrayView2<f64>,
    first_sample: usize,
    sampling_frequency: f64,
    drives: &[Drive],
    opts: &LockinOptions,
) -> Result<Plan> {
    check_sampling(sampling_frequency)?;
    check_options(opts)?;
    if drives.is_empty() {
        return Err(Error::Inconsistent(
            "no drives to fit in the window; give at least one".into(),
        ));
    }
    let n = data.ncols();
    let win = first_sample..first_sample + n;
    let primary: Vec<bool> = drives
        .iter()
        .map(|d| {
            d.start.is_finite()
                && d.stop.is_finite()
                && window_of(d, sampling_frequency, win.end).start <= win.start
                && window_of(d, sampling_frequency, win.end).end >= win.end
        })
        .collect();
    plan_window(first_sample, n, sampling_frequency, drives, &primary, opts)
}

/// Above this condition number of the column-scaled design, [`SlidingWindows`] does not reuse a
/// window's inverse: a tenth of [`NORMAL_EQUATIONS_MAX_CONDITION`], so that a shifted window (whose
/// scaled condition differs from the reference's only through its columns' norms) would also have
/// been fitted by the normal equations.
const REUSE_MAX_CONDITION: f64 = NORMAL_EQUATIONS_MAX_CONDITION / 10.0;

/// [`fit_window`] on sliding windows of one length over the same drives (module doc, "Sliding
/// windows"): for the windows where every drive is on throughout, the Gram matrix and its inverse are
/// formed once per window length and terms, for a window starting at sample 0 (the reference; it
/// depends on nothing else, so results do not depend on the order or the threads the windows are
/// fitted in), and rotated to each window; other windows (a drive switching inside) and an
/// ill-conditioned reference take [`fit_window`]'s path. `fit` takes `&self` and may be called from
/// several threads.
pub struct SlidingWindows {
    fs: f64,
    drives: Vec<Drive>,
    opts: LockinOptions,
    references: References,
}

/// The [`Reference`]s of one set of windows, made on first use: one per window length and terms,
/// shared by every window of that length and terms where each wave is on throughout (module doc,
/// "Sliding windows"). Safe to use from several threads.
#[derive(Default)]
struct References(std::sync::Mutex<Vec<std::sync::Arc<Reference>>>);

impl References {
    /// The reference for `plan`'s terms, made on first use.
    fn get(&self, plan: &Plan) -> Result<std::sync::Arc<Reference>> {
        let find =
            |refs: &[std::sync::Arc<Reference>]| refs.iter().find(|r| r.matches(plan)).cloned();
        // A poisoned lock only means another thread panicked; the list itself is always whole.
        if let Some(r) = find(&self.0.lock().unwrap_or_else(|e| e.into_inner())) {
            return Ok(r);
        }
        let made = std::sync::Arc::new(Reference::new(plan)?);
        let mut refs = self.0.lock().unwrap_or_else(|e| e.into_inner());
        Ok(match find(&refs) {
            Some(r) => r,
            None => {
                refs.push(made.clone());
                made
            }
        })
    }

    /// The fit of the planned window `data`: by the reference's G and (XᵀX)⁻¹ rotated to the
    /// window where every wave is on throughout and the reference is well-conditioned, else
    /// [`fit_window`]'s own path (`fit_planned`).
    fn fit(
        &self,
        plan: &Plan,
        data: &ArrayView2<f64>,
        drives: &[Drive],
        names: Option<&[String]>,
    ) -> Result<WindowFit> {
        if plan.waves.iter().all(|w| w.on == (0..plan.n)) {
            let r = self.get(plan)?;
            if let Some((cov, condition)) = &r.inverse {
                let y0 = first_samples(data);
                let (z, ss) = streamed(plan, data, &y0, names)?;
                let solved = solved_from(
                    &z,
                    &ss,
                    r.rotated(cov, plan),
                    r.rotated(&r.g, plan),
                    *condition,
                );
                return Ok(assemble(plan, drives, &solved));
            }
        }
        fit_planned(plan, data, drives, names)
    }
}

/// The window at sample 0 whose G and (XᵀX)⁻¹ are reused; `inverse` is `None` when it is too
/// ill-conditioned to be reused.
struct Reference {
    n: usize,
    freqs: Vec<f64>,
    psi: Vec<f64>,
    ramps: Vec<usize>,
    slope: bool,
    g: DMatrix<f64>,
    inverse: Option<(DMatrix<f64>, f64)>,
}

impl Reference {
    /// The reference for the terms of `plan` (every wave on throughout).
    fn new(plan: &Plan) -> Result<Self> {
        let mut at0 = Plan {
            first: 0,
            n: plan.n,
            fs: plan.fs,
            waves: plan.waves.clone(),
            drives: plan.drives,
            ramps: plan.ramps.clone(),
            slope: plan.slope,
            line_harmonics: Vec::new(),
            skipped_harmonics: Vec::new(),
            line_collisions: Vec::new(),
            label: plan.label.clone(),
        };
        for w in &mut at0.waves {
            *w = wave(w.freq, w.phase, 0..plan.n, 0, plan.fs);
        }
        let g = gram(&at0);
        let inverse = invert(&at0, &g)?.filter(|(_, k)| *k <= REUSE_MAX_CONDITION);
        Ok(Self {
            n: plan.n,
            freqs: plan.waves.iter().map(|w| w.freq).collect(),
            psi: at0.waves.iter().map(|w| w.psi).collect(),
            ramps: plan.ramps.clone(),
            slope: plan.slope,
            g,
            inverse,
        })
    }

    fn matches(&self, plan: &Plan) -> bool {
        self.n == plan.n
            && self.slope == plan.slope
            && self.ramps == plan.ramps
            && self.freqs.len() == plan.waves.len()
            && self
                .freqs
                .iter()
                .zip(&plan.waves)
                .all(|(f, w)| f.to_bits() == w.freq.to_bits())
    }

    /// Rᵀ M R for the window `plan` (module doc): each wave's (sin, cos) pair and its slope pair
    /// rotated by the wave's phase advance since the reference.
    fn rotated(&self, m: &DMatrix<f64>, plan: &Plan) -> DMatrix<f64> {
        let mut m = m.clone();
        let p = m.nrows();
        let mut pairs: Vec<(usize, f64)> = (0..plan.waves.len())
            .map(|u| (2 * u, plan.waves[u].psi - self.psi[u]))
            .collect();
        for (r, &u) in plan.ramps.iter().enumerate() {
            pairs.push((plan.ramp_column(r), plan.waves[u].psi - self.psi[u]));
        }
        for &(j, phi) in &pairs {
            let (sn, cs) = phi.sin_cos();
            // Columns: M R (new sin column = cos φ·sin + sin φ·cos, new cos = cos φ·cos − sin φ·sin).
            for i in 0..p {
                let (a, b) = (m[(i, j)], m[(i, j + 1)]);
                m[(i, j)] = cs * a + sn * b;
                m[(i, j + 1)] = cs * b - sn * a;
            }
            // Rows: Rᵀ (M R), the same combination.
            for i in 0..p {
                let (a, b) = (m[(j, i)], m[(j + 1, i)]);
                m[(j, i)] = cs * a + sn * b;
                m[(j + 1, i)] = cs * b - sn * a;
            }
        }
        m
    }
}

impl SlidingWindows {
    /// Windows of a recording sampled at `sampling_frequency` (Hz), fitting `drives` with `opts` as
    /// [`fit_window`] does.
    pub fn new(sampling_frequency: f64, drives: &[Drive], opts: &LockinOptions) -> Self {
        Self {
            fs: sampling_frequency,
            drives: drives.to_vec(),
            opts: opts.clone(),
            references: References::default(),
        }
    }

    /// [`fit_window`]`(data, first_sample, …)` with this set's drives and options: the same result to
    /// rounding (the reported [`WindowFit::condition`] of a window fitted by rotation is the
    /// reference's), and the same errors.
    pub fn fit(&self, data: ArrayView2<f64>, first_sample: usize) -> Result<WindowFit> {
        let plan = plan_of(&data, first_sample, self.fs, &self.drives, &self.opts)?;
        self.references.fit(&plan, &data, &self.drives, None)
    }
}

/// Lock-in amplitudes of every channel for every excitation of a recording (see the module doc).
///
/// Only the samples inside some drive's window are read. The excitations with one window are
/// fitted together (`fit_shared_window`), the windows in parallel; the tables collect each
/// excitation's amplitudes from its window's fit (`LockinTables::new`).
///
/// Errors: [`Error::Inconsistent`] for a recording whose fields do not fit together (as
/// `io::parse_recording` would reject), for a non-finite sample in a window, or for two drives on at
/// once at indistinguishable frequencies; [`Error::InvalidOption`] for a line frequency ≤ 0;
/// [`Error::NotEnoughData`] for a window with no more samples than fitted terms; [`Error::Numerical`]
/// for a singular design.
pub fn lockin(rec: &Recording, opts: &LockinOptions) -> Result<LockinResult> {
    check(rec, opts)?;
    let own: Vec<Range<usize>> = rec.excitations.iter().map(|d| rec.window(d)).collect();
    // Excitations with the same window are one fit (a multiplexed recording: all of them).
    let mut groups: Vec<(Range<usize>, Vec<usize>)> = Vec::new();
    for (e, w) in own.iter().enumerate() {
        match groups.iter_mut().find(|(gw, _)| gw == w) {
            Some((_, members)) => members.push(e),
            None => groups.push((w.clone(), vec![e])),
        }
    }
    // Windows of one length and terms share their G and (XᵀX)⁻¹ (cHPI-style tracks: hundreds of
    // windows of one length over the same drives).
    let references = References::default();
    let fits: Vec<Result<(Vec<usize>, WindowFit)>> = groups
        .par_iter()
        .map(|(win, members)| fit_shared_window(rec, &own, win, members, opts, &references))
        .collect();
    let fits = fits.into_iter().collect::<Result<Vec<_>>>()?;
    // Each window's excitations and their places among its fitted drives.
    let places: Vec<Vec<(usize, usize)>> = groups
        .iter()
        .zip(&fits)
        .map(|((_, members), (fitted, _))| {
            let k = |e| fitted.iter().position(|&o| o == e).expect("member fitted");
            members.iter().map(|&e| (e, k(e))).collect()
        })
        .collect();
    let tables = LockinTables::new(rec, &places, &fits);
    Ok(tables.result(rec))
}

/// The fit of the window `win` shared by the excitations `members`: with every excitation on in
/// it (the members primary), the fitted excitations' indices and the fit.
fn fit_shared_window(
    rec: &Recording,
    own: &[Range<usize>],
    win: &Range<usize>,
    members: &[usize],
    opts: &LockinOptions,
    references: &References,
) -> Result<(Vec<usize>, WindowFit)> {
    let fs = rec.sampling_frequency;
    let fitted: Vec<usize> = (0..rec.excitations.len())
        .filter(|&o| !overlap(win, &own[o]).is_empty() || members.contains(&o))
        .collect();
    let drives: Vec<Drive> = fitted.iter().map(|&o| rec.excitations[o].clone()).collect();
    let primary: Vec<bool> = fitted.iter().map(|o| members.contains(o)).collect();
    let plan = plan_window(win.start, win.len(), fs, &drives, &primary, opts)?;
    let data = rec.data.slice(s![.., win.clone()]);
    let fit = references.fit(&plan, &data, &drives, Some(&rec.channels))?;
    Ok((fitted, fit))
}

/// The tables of a [`LockinResult`] as they fill: `[channel][excitation]` in-phase and
/// quadrature amplitudes, sd and diagnostics, and each excitation's window.
struct LockinTables {
    values: Vec<Vec<Option<f64>>>,
    sds: Vec<Vec<Option<f64>>>,
    quad: Vec<Vec<Option<f64>>>,
    quad_sds: Vec<Vec<Option<f64>>>,
    diagnostics: Vec<Vec<Diagnostic>>,
    windows: Vec<WindowInfo>,
}

/// One channel's row of every table of [`LockinTables`].
struct Row {
    values: Vec<Option<f64>>,
    sds: Vec<Option<f64>>,
    quad: Vec<Option<f64>>,
    quad_sds: Vec<Option<f64>>,
    diagnostics: Vec<Diagnostic>,
}

/// Channels per task of [`LockinTables::new`].
const ROWS_PER_TASK: usize = 8;

impl Row {
    /// The rows of the channels `cs` (`LockinTables::new`).
    fn block(
        cs: Range<usize>,
        rec: &Recording,
        places: &[Vec<(usize, usize)>],
        fits: &[(Vec<usize>, WindowFit)],
    ) -> Vec<Row> {
        let nex = rec.excitations.len();
        let nan = Diagnostic {
            in_phase: f64::NAN,
            quadrature: f64::NAN,
            quadrature_ratio: f64::NAN,
            phase_lag: f64::NAN,
            residual_rms: f64::NAN,
            correlation: f64::NAN,
            reference_correlation: f64::NAN,
        };
        let mut rows: Vec<Row> = cs
            .clone()
            .map(|_| Row {
                values: vec![None; nex],
                sds: vec![None; nex],
                quad: vec![None; nex],
                quad_sds: vec![None; nex],
                diagnostics: vec![nan; nex],
            })
            .collect();
        let positive = |s: f64| (s > 0.0 && s.is_finite()).then_some(s);
        for ((_, fit), places) in fits.iter().zip(places) {
            for &(e, k) in places {
                let amp = rec.excitations[e].amplitude;
                for (r, c) in rows.iter_mut().zip(cs.clone()) {
                    let x = &fit.amplitudes[c][k];
                    r.values[e] = Some(x.in_phase);
                    r.quad[e] = Some(x.quadrature);
                    r.sds[e] = positive(x.sd_in_phase);
                    r.quad_sds[e] = positive(x.sd_quadrature);
                    let (a, b) = (x.in_phase * amp, x.quadrature * amp);
                    r.diagnostics[e] = Diagnostic {
                        in_phase: a,
                        quadrature: b,
                        quadrature_ratio: b / a,
                        phase_lag: (-b).atan2(a),
                        residual_rms: fit.residual_rms[c],
                        correlation: x.correlation,
                        reference_correlation: x.reference_correlation,
                    };
                }
            }
        }
        rows
    }
}

/// Excitation `e`'s window, from the fit `fit` of the excitations `fitted` (e the `k`-th).
fn window_info(
    rec: &Recording,
    e: usize,
    k: usize,
    fitted: &[usize],
    fit: &WindowFit,
) -> WindowInfo {
    WindowInfo {
        excitation: rec.excitations[e].name.clone(),
        samples: fit.samples.clone(),
        terms: fit.terms,
        line_harmonics: fit.line_harmonics.clone(),
        skipped_harmonics: fit.skipped_harmonics.clone(),
        line_collisions: fit.line_collisions[k].clone(),
        concurrent: fitted
            .iter()
            .filter(|&&o| o != e)
            .map(|&o| rec.excitations[o].name.clone())
            .collect(),
        condition: fit.condition,
        amplitude_slope: fit.amplitude_slope[k],
        phase_lag: fit.phase_lag[k],
    }
}

impl LockinTables {
    /// The tables from the windows' fits `fits` (each with its fitted excitations), the `k`-th
    /// drive of fit g being excitation e for every (e, k) in `places[g]`: the amplitudes a/A_e,
    /// b/A_e (a zero or non-finite sd left out), the diagnostics of a, b (phase lag atan2(−b, a)),
    /// and the windows. Filled [`ROWS_PER_TASK`] channels at a time, window by window, so that
    /// the rows being written stay in cache (the tables are large; a task's in parallel).
    fn new(
        rec: &Recording,
        places: &[Vec<(usize, usize)>],
        fits: &[(Vec<usize>, WindowFit)],
    ) -> Self {
        let nch = rec.channels.len();
        let blocks: Vec<Range<usize>> = (0..nch)
            .step_by(ROWS_PER_TASK)
            .map(|c| c..(c + ROWS_PER_TASK).min(nch))
            .collect();
        let rows: Vec<Vec<Row>> = blocks
            .into_par_iter()
            .map(|cs| Row::block(cs, rec, places, fits))
            .collect();
        let mut t = LockinTables {
            values: Vec::with_capacity(nch),
            sds: Vec::with_capacity(nch),
            quad: Vec::with_capacity(nch),
            quad_sds: Vec::with_capacity(nch),
            diagnostics: Vec::with_capacity(nch),
            windows: Vec::new(),
        };
        for r in rows.into_iter().flatten() {
            t.values.push(r.values);
            t.sds.push(r.sds);
            t.quad.push(r.quad);
            t.quad_sds.push(r.quad_sds);
            t.diagnostics.push(r.diagnostics);
        }
        let mut windows = vec![None; rec.excitations.len()];
        for (g, (fitted, fit)) in fits.iter().enumerate() {
            for &(e, k) in &places[g] {
                windows[e] = Some(window_info(rec, e, k, fitted, fit));
            }
        }
        t.windows = windows.into_iter().flatten().collect();
        t
    }

    /// The result: the responses (with their sd), the quadrature amplitudes, the diagnostics and
    /// the windows of `rec`'s channels and excitations.
    fn result(self, rec: &Recording) -> LockinResult {
        let names: Vec<String> = rec.excitations.iter().map(|d| d.name.clone()).collect();
        let (projected, projected_sd, phases) = self.project(rec);
        LockinResult {
            responses: Responses {
                channels: rec.channels.clone(),
                excitations: names.clone(),
                values: projected,
                sd: Some(projected_sd),
            },
            in_phase: Responses {
                channels: rec.channels.clone(),
                excitations: names.clone(),
                values: self.values,
                sd: Some(self.sds),
            },
            phases,
            quadrature: Responses {
                channels: rec.channels.clone(),
                excitations: names,
                values: self.quad,
                sd: None,
            },
            diagnostics: self.diagnostics,
            windows: self.windows,
        }
    }
}

/// Table of `[channel][excitation]` values or standard errors.
type Table = Vec<Vec<Option<f64>>>;

/// An excitation's in-phase and quadrature amplitudes and their sd: (e, a, b, σ_a, σ_b).
type Pair = (usize, f64, f64, Option<f64>, Option<f64>);

impl LockinTables {
    /// The responses read on each channel's phase at each drive frequency, their sd, and the
    /// phases (module doc, "The channel's phase").
    fn project(&self, rec: &Recording) -> (Table, Table, Vec<ChannelPhase>) {
        let mut groups: Vec<(f64, Vec<usize>)> = Vec::new();
        for (e, d) in rec.excitations.iter().enumerate() {
            match groups.iter_mut().find(|(f, _)| *f == d.frequency) {
                Some((_, members)) => members.push(e),
                None => groups.push((d.frequency, vec![e])),
            }
        }
        let (mut values, mut sds) = (self.values.clone(), self.sds.clone());
        let mut phases = Vec::new();
        for c in 0..rec.channels.len() {
            for (frequency, members) in &groups {
                // (excitation, a, b, σ_a, σ_b)
                let pairs: Vec<Pair> = members
                    .iter()
                    .filter_map(|&e| {
                        let (i, q) = (self.values[c][e]?, self.quad[c][e]?);
                        Some((e, i, q, self.sds[c][e], self.quad_sds[c][e]))
                    })
                    .collect();
                if pairs.is_empty() {
                    continue;
                }
                // Weights 1/σ², or 1 each for noise-free data.
                let exact = pairs.iter().any(|p| p.3.is_none());
                let weight = |sd: Option<f64>| {
                    if exact {
                        1.0
                    } else {
                        sd.map_or(1.0, |s| s.powi(-2))
                    }
                };
                let (mut sxx, mut syy, mut sxy) = (0.0, 0.0, 0.0);
                for &(_, i, q, sd, _) in &pairs {
                    let w = weight(sd);
                    sxx += w * i * i;
                    syy += w * q * q;
                    sxy += w * i * q;
                }
                // The major axis of the weighted scatter of (I, Q): the common angle, in (−π/2, π/2].
                let phase = 0.5 * (2.0 * sxy).atan2(sxx - syy);
                let (cs, sn) = (phase.cos(), phase.sin());
                // The scatter along and across the line: in units of the noise, each pair adds 1 to
                // both on average, so the signal is their difference, Σ w r².
                let along: f64 = sxx * cs * cs + 2.0 * sxy * cs * sn + syy * sn * sn;
                let across: f64 = sxx * sn * sn - 2.0 * sxy * cs * sn + syy * cs * cs;
                let sd = if exact {
                    0.0
                } else {
                    (along - across).max(0.0).sqrt().recip()
                };
                let chi2 = if exact {
                    0.0
                } else {
                    pairs
                        .iter()
                        .map(|&(_, i, q, sd, _)| weight(sd) * (q * cs - i * sn).powi(2))
                        .sum()
                };
                let projected = phase != 0.0 && phase.abs() > PHASE_SIGNIFICANCE * sd;
                if projected {
                    for &(e, i, q, sd_i, sd_q) in &pairs {
                        values[c][e] = Some(i * cs + q * sn);
                        sds[c][e] = match (sd_i, sd_q) {
                            (Some(a), Some(b)) => Some((a * cs).hypot(b * sn)),
                            (a, _) => a,
                        };
                    }
                }
                phases.push(ChannelPhase {
                    channel: c,
                    frequency: *frequency,
                    excitations: pairs.iter().map(|p| p.0).collect(),
                    phase,
                    sd,
                    projected,
                    chi2,
                });
            }
        }
        (values, sds, phases)
    }
}

/// Responses of several recordings as one table (e.g. the B_x and B_y sessions of an OPM array, single
/// coils and designed excitations recorded apart): channels in order of first appearance, then
/// excitations likewise; a pair not in any part is `n/a`. Standard errors are kept when every part
/// has them.
///
/// Errors: [`Error::Inconsistent`] when two parts both give a channel's response to one excitation.
pub fn merge(parts: &[Responses]) -> Result<Responses> {
    let mut channels: Vec<String> = Vec::new();
    let mut excitations: Vec<String> = Vec::new();
    for r in parts {
        for c in &r.channels {
            if !channels.contains(c) {
                channels.push(c.clone());
            }
        }
        for e in &r.excitations {
            if !excitations.contains(e) {
                excitations.push(e.clone());
            }
        }
    }
    let with_sd = parts.iter().all(|r| r.sd.is_some());
    let mut values = vec![vec![None; excitations.len()]; channels.len()];
    let mut sd = vec![vec![None; excitations.len()]; channels.len()];
    let mut given = vec![vec![false; excitations.len()]; channels.len()];
    for r in parts {
        let cols: Vec<usize> = r
            .excitations
            .iter()
            .map(|e| excitations.iter().position(|x| x == e).unwrap_or(0))
            .collect();
        for (i, c) in r.channels.iter().enumerate() {
            let row = channels.iter().position(|x| x == c).unwrap_or(0);
            for (j, &col) in cols.iter().enumerate() {
                if given[row][col] {
                    return Err(Error::Inconsistent(format!(
                        "the response of channel `{c}` to `{}` is given by two recordings; \
                         keep one of them",
                        excitations[col]
                    )));
                }
                given[row][col] = true;
                values[row][col] = r.values[i][j];
                if let Some(s) = &r.sd {
                    sd[row][col] = s[i][j];
                }
            }
        }
    }
    Ok(Responses {
        channels,
        excitations,
        values,
        sd: with_sd.then_some(sd),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn drive(name: &str, start: f64, stop: f64, f: f64, amplitude: f64, phase: f64) -> Drive {
        Drive {
            name: name.into(),
            start,
            stop,
            frequency: f,
            amplitude,
            phase,
        }
    }

    /// A window 1000..3500 at 1 kHz with a drive on throughout, one on part of it, mains and slope.
    fn test_plan() -> (Plan, Vec<Drive>) {
        let drives = vec![
            drive("a", 1.0, 3.5, 23.0, 0.01, 0.4),
            drive("b", 1.7, 3.1, 31.0, -0.02, 2.0),
            drive("c", 0.5, 9.0, 97.3, 0.01, -1.0),
        ];
        let plan = plan_window(
            1000,
            2500,
            1000.0,
            &drives,
            &[true, false, false],
            &LockinOptions::default(),
        )
        .unwrap();
        (plan, drives)
    }

    #[test]
    fn closed_form_gram_matches_the_explicit_design() {
        let (plan, _) = test_plan();
        let (n, p) = (plan.n, plan.terms());
        let mut x = vec![0.0; n * p];
        fill_design(&plan, 0, n, &mut x);
        let x = DMatrix::from_column_slice(n, p, &x);
        let explicit = x.transpose() * &x;
        let g = gram(&plan);
        // Every entry, the drift row/column included, against the explicit XᵀX.
        for i in 0..p {
            for j in 0..p {
                assert!(
                    (g[(i, j)] - explicit[(i, j)]).abs() < 1e-9 * n as f64,
                    "G[{i},{j}] = {} vs {}",
                    g[(i, j)],
                    explicit[(i, j)]
                );
            }
        }
        // The recurrences against sin/cos evaluated at each sample.
        for (u, w) in plan.waves.iter().enumerate() {
            for k in w.on.clone() {
                let (s, c) = plan.theta(w, k).sin_cos();
                assert!((x[(k, 2 * u)] - s).abs() < 1e-12 && (x[(k, 2 * u + 1)] - c).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn dirichlet_derivatives_match_direct_sums() {
        let mut powers = PowerSums::default();
        for n in [1usize, 2, 7, 8, 1000, 1001, 30_000] {
            let c = 0.5 * (n as f64 - 1.0);
            // Both branches (|n w/2| below and above 1), near the switch and near ±π.
            for x in [0.0, 1e-9, 1e-3, 0.3, 0.999, 1.001, 2.0, 7.5, 40.0] {
                for w in [
                    2.0 * x / n as f64,
                    -2.0 * x / n as f64,
                    3.1,
                    -(std::f64::consts::PI - 1e-3),
                ] {
                    if w.abs() > std::f64::consts::PI {
                        continue;
                    }
                    let (mut d0, mut d1, mut d2) = (0.0, 0.0, 0.0);
                    for k in 0..n {
                        let j = k as f64 - c;
                        let (s, co) = (w * j).sin_cos();
                        d0 += co;
                        d1 -= j * s;
                        d2 -= j * j * co;
                    }
                    let got = dirichlet_derivatives(n, w, &mut powers);
                    let nf = n as f64;
                    let scale = [nf, nf * nf, nf * nf * nf];
                    for (q, want) in [d0, d1, d2].into_iter().enumerate() {
                        assert!(
                            (got[q] - want).abs() <= 1e-12 * scale[q] * (1.0 + nf.sqrt() * 1e-3),
                            "n {n}, w {w}: D^({q}) = {} vs {want}",
                            got[q]
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn closed_form_gram_with_amplitude_slopes_matches_the_explicit_design() {
        // Drives a and c are on throughout the window (amplitude slopes), b on part of it.
        let drives = vec![
            drive("a", 1.0, 3.5, 23.0, 0.01, 0.4),
            drive("b", 1.7, 3.1, 31.0, -0.02, 2.0),
            drive("c", 0.5, 9.0, 97.3, 0.01, -1.0),
            drive("d", 0.0, 9.0, 26.0, 0.01, 0.1),
        ];
        for (n, mode) in [(2500, AmplitudeSlope::On), (2501, AmplitudeSlope::Auto)] {
            let opts = LockinOptions {
                amplitude_slope: mode,
                ..Default::default()
            };
            let plan = plan_window(
                1000,
                n,
                1000.0,
                &drives,
                &[true, false, false, false],
                &opts,
            )
            .unwrap();
            // With 2501 samples drive a stops one sample before the window's end: no slope.
            let ramps = if n == 2500 { vec![0, 2, 3] } else { vec![2, 3] };
            assert_eq!(plan.ramps, ramps);
            let p = plan.terms();
            assert_eq!(p, 2 * 4 + 2 * 3 + 2 * ramps.len() + 2);
            let mut x = vec![0.0; n * p];
            fill_design(&plan, 0, n, &mut x);
            let x = DMatrix::from_column_slice(n, p, &x);
            // The slope columns are τ times the wave's.
            for (r, &u) in plan.ramps.iter().enumerate() {
                for k in [0, 17, n - 1] {
                    let t = plan.tau(k);
                    let j = plan.ramp_column(r);
                    assert!((x[(k, j)] - t * x[(k, 2 * u)]).abs() < 1e-12);
                    assert!((x[(k, j + 1)] - t * x[(k, 2 * u + 1)]).abs() < 1e-12);
                }
            }
            let explicit = x.transpose() * &x;
            let g = gram(&plan);
            for i in 0..p {
                for j in 0..p {
                    assert!(
                        (g[(i, j)] - explicit[(i, j)]).abs() < 1e-10 * n as f64,
                        "n {n}: G[{i},{j}] = {} vs {}",
                        g[(i, j)],
                        explicit[(i, j)]
                    );
                }
            }
        }
        // Auto: only with two drives on throughout; Off: never.
        let one = [drive("a", 1.0, 3.5, 23.0, 0.01, 0.4)];
        let plan = plan_window(1000, 2500, 1000.0, &one, &[true], &Default::default()).unwrap();
        assert!(plan.ramps.is_empty());
        let off = LockinOptions {
            amplitude_slope: AmplitudeSlope::Off,
            ..Default::default()
        };
        let plan = plan_window(1000, 2500, 1000.0, &drives, &[true; 4], &off);
        assert!(plan.unwrap().ramps.is_empty());
    }

    #[test]
    fn amplitude_slopes_remove_a_ramp_and_report_the_centre() {
        // Three drives 2 Hz apart over 1 s, each amplitude ramping linearly: without the slope the
        // ramps leak into the neighbours by ~|dκ/dt|/(2πΔf); with it the centre amplitude is exact.
        let (fs, first, n) = (1000.0, 3000, 1000);
        let drives = vec![
            drive("a", 0.0, 10.0, 21.0, 0.5, 0.3),
            drive("b", 0.0, 10.0, 23.0, 1.0, 1.1),
            drive("c", 0.0, 10.0, 25.0, 2.0, 2.0),
        ];
        let kappa = [(1.0, 3.0), (-2.0, -4.0), (0.5, 2.5)]; // (at the centre, per second)
        let t_mid = (first as f64 + (n as f64 - 1.0) / 2.0) / fs;
        let data = Array2::from_shape_fn((1, n), |(_, k)| {
            let t = (first + k) as f64 / fs;
            let mut y = 0.7 + 0.01 * t;
            for (d, (k0, k1)) in drives.iter().zip(kappa) {
                let th = TAU * (d.frequency * t).fract() + d.phase;
                y += (k0 + k1 * (t - t_mid)) * d.amplitude * th.sin();
            }
            y
        });
        let fit = |mode| {
            let opts = LockinOptions {
                amplitude_slope: mode,
                ..Default::default()
            };
            fit_window(data.view(), first, fs, &drives, &opts).unwrap()
        };
        let with = fit(AmplitudeSlope::Auto);
        let without = fit(AmplitudeSlope::Off);
        assert_eq!(with.amplitude_slope, vec![true; 3]);
        assert_eq!(without.amplitude_slope, vec![false; 3]);
        assert_eq!(with.terms, without.terms + 6);
        let mut worst_without = 0.0f64;
        for (e, (k0, _)) in kappa.iter().enumerate() {
            let a = with.amplitudes[0][e];
            assert!((a.in_phase - k0).abs() < 1e-9, "{e}: {}", a.in_phase);
            assert!(a.quadrature.abs() < 1e-9);
            worst_without = worst_without.max((without.amplitudes[0][e].in_phase - k0).abs());
        }
        // The leak is of the order of |dκ/dt|/(2π·2 Hz) ≈ 0.2: far above the exact fit.
        assert!(worst_without > 0.02, "{worst_without}");
        assert!(with.residual_rms[0] < 1e-4 * without.residual_rms[0]);
    }

    /// Relative agreement of two numbers to `tol` (absolute below 1e-300).
    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol * a.abs().max(b.abs()).max(1e-300)
    }

    #[test]
    fn sliding_windows_match_fit_window_and_fall_back_where_a_drive_switches() {
        // Four multiplexed drives 2.4 Hz apart (slopes fitted in 1 s windows), one of them switched
        // off at 4.2 s; mains at 50 and 100 Hz, offsets, drift, ramping amplitudes and noise.
        let fs = 1000.0;
        let drives = vec![
            drive("a", 0.0, 8.0, 11.3, 0.02, 0.3),
            drive("b", 0.0, 8.0, 13.7, -0.05, 1.1),
            drive("c", 0.0, 4.2, 16.1, 0.03, -0.7),
            drive("d", 0.0, 8.0, 18.5, 0.04, 2.9),
        ];
        let nch = 5;
        let mut rng = ChaCha8Rng::seed_from_u64(21);
        let data = Array2::from_shape_fn((nch, 8000), |(c, k)| {
            let t = k as f64 / fs;
            let mut y = 3.0 * c as f64 + 0.05 * t + 0.2 * (TAU * 50.0 * t + 0.1).sin();
            for (e, d) in drives.iter().enumerate() {
                if t >= d.start && t < d.stop {
                    let gain = (1.0 + c as f64 + e as f64) * (1.0 + 0.03 * t);
                    y += gain * d.amplitude * (TAU * d.frequency * t + d.phase).sin();
                }
            }
            y + rng.random_range(-0.01..0.01)
        });
        let opts = LockinOptions {
            line_frequency: Some(50.0),
            harmonics: 2,
            ..Default::default()
        };
        let sliding = SlidingWindows::new(fs, &drives, &opts);
        let len = 1000;
        let (mut reused, mut fallback) = (0, 0);
        for first in (0..4200).step_by(101) {
            let v = data.slice(s![.., first..first + len]);
            let want = fit_window(v, first, fs, &drives, &opts).unwrap();
            let rotatable = want.on.iter().all(|r| *r == (first..first + len));
            let got = sliding.fit(v, first).unwrap();
            if !rotatable {
                assert_eq!(
                    got, want,
                    "window at {first}: the fallback is fit_window itself"
                );
                fallback += 1;
                continue;
            }
            reused += 1;
            assert_eq!(got.samples, want.samples);
            assert_eq!(got.on, want.on);
            assert_eq!(got.terms, want.terms);
            assert_eq!(got.amplitude_slope, want.amplitude_slope);
            assert!(got.amplitude_slope.iter().all(|&x| x), "slopes fitted");
            assert_eq!(got.line_harmonics, want.line_harmonics);
            // The reference's condition: the shifted windows' differs through the column norms only.
            assert!(close(got.condition, want.condition, 0.05));
            for c in 0..nch {
                assert!(close(got.residual_rms[c], want.residual_rms[c], 1e-9));
                for e in 0..drives.len() {
                    let (g, w) = (got.amplitudes[c][e], want.amplitudes[c][e]);
                    for (x, y) in [
                        (g.in_phase, w.in_phase),
                        (g.quadrature, w.quadrature),
                        (g.sd_in_phase, w.sd_in_phase),
                        (g.sd_quadrature, w.sd_quadrature),
                        (g.correlation, w.correlation),
                        (g.reference_correlation, w.reference_correlation),
                    ] {
                        assert!(
                            close(x, y, 1e-9),
                            "window at {first}, channel {c}, drive {e}: {x} vs {y}"
                        );
                    }
                }
            }
            for e in 0..drives.len() {
                assert!((got.phase_lag[e] - want.phase_lag[e]).abs() < 1e-9);
            }
        }
        // Windows across c's switch-off take fit_window's path.
        assert!(
            reused > 20 && fallback >= 8,
            "{reused} reused, {fallback} fallback"
        );
        // The reference depends only on the terms: fitting the windows in parallel, in any order,
        // from a fresh set gives the same bits as one after another.
        let firsts: Vec<usize> = (0..4200).step_by(101).rev().collect();
        let fresh = SlidingWindows::new(fs, &drives, &opts);
        let two = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap();
        let parallel: Vec<WindowFit> = two.install(|| {
            firsts
                .par_iter()
                .map(|&f| fresh.fit(data.slice(s![.., f..f + len]), f).unwrap())
                .collect()
        });
        for (&f, got) in firsts.iter().zip(&parallel) {
            assert_eq!(
                *got,
                sliding.fit(data.slice(s![.., f..f + len]), f).unwrap()
            );
        }
    }

    #[test]
    fn normal_equations_match_qr_and_threads_do_not_change_bits() {
        let (plan, drives) = test_plan();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let nch = 7;
        let data = Array2::from_shape_fn((nch, plan.n), |(c, k)| {
            let t = (plan.first + k) as f64 / 1000.0;
            1e3 * c as f64
                + (TAU * 23.0 * t + 0.4).sin() * (c as f64 - 3.0)
                + 0.3 * (TAU * 50.0 * t).cos()
                + rng.random_range(-0.1..0.1)
        });
        let v = data.view();
        let y0: Vec<f64> = (0..nch).map(|c| data[(c, 0)]).collect();
        let ne = solve_normal(&plan, &v, &y0, None).unwrap().unwrap();
        let qr = solve_qr(&plan, &v, &y0).unwrap();
        assert!((ne.condition / qr.condition - 1.0).abs() < 1e-8);
        for c in 0..nch {
            assert!((ne.rss[c] / qr.rss[c] - 1.0).abs() < 1e-8);
            for j in 0..plan.terms() {
                assert!(
                    (ne.beta[(c, j)] - qr.beta[(c, j)]).abs()
                        < 1e-9 * (1.0 + qr.beta[(c, j)].abs())
                );
            }
        }
        for i in 0..plan.terms() {
            for j in 0..plan.terms() {
                assert!((ne.cov[(i, j)] - qr.cov[(i, j)]).abs() < 1e-9 * qr.cov[(i, i)]);
            }
        }
        let one = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        let two = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap();
        let opts = LockinOptions::default();
        let a = one.install(|| fit_window(v, 1000, 1000.0, &drives, &opts).unwrap());
        let b = two.install(|| fit_window(v, 1000, 1000.0, &drives, &opts).unwrap());
        assert_eq!(a, b);
        assert_eq!(a.on, vec![1000..3500, 1700..3100, 1000..3500]);
        // The per-ampere amplitude of drive a: (c − 3) / 0.01.
        for c in 0..nch {
            let x = a.amplitudes[c][0];
            assert!((x.in_phase - (c as f64 - 3.0) / 0.01).abs() < 5.0 * x.sd_in_phase + 1e-9);
        }
    }

    #[test]
    fn extreme_eigenvalues_match_the_full_eigendecomposition() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for (p, spread) in [(1usize, 1.0f64), (2, 1.0), (7, 1e-3), (40, 1.0), (76, 1e-6)] {
            // A symmetric positive definite matrix with eigenvalues from `spread` to ~1.
            let q = DMatrix::from_fn(p, p, |_, _| rng.random_range(-1.0..1.0))
                .qr()
                .q();
            let lambda: Vec<f64> = (0..p)
                .map(|i| spread.powf(i as f64 / (p.max(2) - 1) as f64))
                .collect();
            let m =
                &q * DMatrix::from_diagonal(&nalgebra::DVector::from_vec(lambda)) * q.transpose();
            let m = (&m + m.transpose()) * 0.5;
            let want = m.symmetric_eigenvalues();
            let tri = nalgebra::linalg::SymmetricTridiagonal::new(m);
            let (lo, hi) =
                extreme_eigenvalues(tri.diagonal().as_slice(), tri.off_diagonal().as_slice());
            let (wlo, whi) = (want.min(), want.max());
            assert!((lo - wlo).abs() <= 1e-13 * whi, "p {p}: λmin {lo} vs {wlo}");
            assert!((hi - whi).abs() <= 1e-13 * whi, "p {p}: λmax {hi} vs {whi}");
        }
        // A diagonal matrix, a zero eigenvalue, and a non-finite entry.
        let (lo, hi) = extreme_eigenvalues(&[3.0, -1.0, 2.0], &[0.0, 0.0]);
        assert!((lo + 1.0).abs() < 1e-15 && (hi - 3.0).abs() < 1e-15);
        let (lo, hi) = extreme_eigenvalues(&[1.0, 1.0], &[1.0]);
        assert!(lo.abs() < 1e-15 && (hi - 2.0).abs() < 1e-15);
        assert!(extreme_eigenvalues(&[1.0, f64::NAN], &[0.0]).0.is_nan());
    }

    #[test]
    fn a_drive_off_in_the_window_is_an_error() {
        let data = Array2::<f64>::zeros((2, 1000));
        let d = [drive("late", 5.0, 6.0, 20.0, 1.0, 0.0)];
        match fit_window(data.view(), 0, 1000.0, &d, &LockinOptions::default()) {
            Err(Error::Inconsistent(m)) => assert!(m.contains("`late`") && m.contains("not on")),
            other => panic!("{other:?}"),
        }
    }
}
