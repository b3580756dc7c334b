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
//! One design matrix X (N_e × p) per window serves all channels: its columns are scaled to unit norm,
//! factored once as X = QR (Householder), and for each channel β = R⁻¹Qᵀy, residual r = y − QQᵀy.
//!
//! ## What is reported
//!
//! - **Response** (`responses.tsv`): a / A_e, the signed in-phase output amplitude divided by the drive
//!   amplitude (V/A when A_e is a current), exactly as FORMATS.md says. Because the reference carries the
//!   drive's phase φ_e, a sensor that reads +g·I(t) gives +g whatever φ_e (0 or π alike).
//! - **Quadrature** (`NAME_quadrature.tsv`): b / A_e. A sensor lagging the drive by δ reads
//!   g A sin(θ − δ) = g A (cos δ sin θ − sin δ cos θ), so a = gA cos δ, b = −gA sin δ, and the lag is
//!   δ = atan2(−b, a) ([`Diagnostic::phase_lag`]).
//! - **Standard error** (`NAME_sd.tsv`): σ_a / |A_e| with σ_a² = s² [(XᵀX)⁻¹]_aa and
//!   s² = ‖r‖² / (N_e − p), the residual variance corrected for the p fitted terms. This assumes white
//!   noise within the window; with coloured noise near f_e it is optimistic.
//! - **Diagnostics** per channel and excitation ([`Diagnostic`]): in-phase and quadrature amplitudes (V),
//!   their ratio b/a, the lag δ, the residual RMS, and two correlations with the *cleaned* data
//!   y − (fitted nuisance terms): `correlation` with the fitted drive component a sin θ + b cos θ (the
//!   paper's "latency-adjusted" correlation with the reference; the paper dropped channels below 0.9), and
//!   `reference_correlation` with the zero-lag reference sign(A_e)·sin θ, which also falls with a phase lag.

use std::ops::Range;

use nalgebra::DMatrix;
use rayon::prelude::*;

use crate::io::raw::{Drive, Recording};
use crate::io::{fmt_num, Responses};
use crate::{Error, Result};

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
}

/// The most mains harmonics [`lockin`] fits (`LockinOptions::harmonics`); far above any useful value.
pub const MAX_HARMONICS: usize = 1000;

impl Default for LockinOptions {
    fn default() -> Self {
        LockinOptions {
            line_frequency: Some(50.0),
            harmonics: 3,
            slope: true,
            allow_line_collision: false,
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
    /// `diagnostics[channel][excitation]`.
    pub diagnostics: Vec<Vec<Diagnostic>>,
    /// One per excitation, in the recording's order.
    pub windows: Vec<WindowInfo>,
}

impl LockinResult {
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

/// One column family of the design: a sinusoid at `freq` with phase `phase`, on over `on` (absolute
/// sample indices), or the offset/drift.
#[derive(Clone)]
enum Term {
    Offset,
    Drift,
    Sin {
        freq: f64,
        phase: f64,
        on: Range<usize>,
    },
    Cos {
        freq: f64,
        phase: f64,
        on: Range<usize>,
    },
}

fn check(rec: &Recording, opts: &LockinOptions) -> Result<()> {
    let fs = rec.sampling_frequency;
    if !(fs.is_finite() && fs > 0.0) {
        return Err(Error::Inconsistent(format!(
            "the sampling frequency {fs} Hz is not > 0"
        )));
    }
    if rec.channels.len() != rec.data.nrows() {
        return Err(Error::Inconsistent(format!(
            "{} channel names for {} data rows",
            rec.channels.len(),
            rec.data.nrows()
        )));
    }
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
    for d in &rec.excitations {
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
    }
    if rec.data.iter().any(|x| !x.is_finite()) {
        return Err(Error::Inconsistent(
            "the recording holds non-finite samples".into(),
        ));
    }
    Ok(())
}

fn overlap(a: &Range<usize>, b: &Range<usize>) -> Range<usize> {
    a.start.max(b.start)..a.end.min(b.end).max(a.start.max(b.start))
}

/// The terms fitted in the window of excitation `e`, and the window's bookkeeping.
fn plan(rec: &Recording, e: usize, opts: &LockinOptions) -> Result<(Vec<Term>, WindowInfo)> {
    let fs = rec.sampling_frequency;
    let n_all = rec.n_samples();
    let d = &rec.excitations[e];
    let win = rec.window(d);
    let n = win.len();
    let resolution = fs / n.max(1) as f64; // 1/T
    if d.frequency < resolution {
        return Err(Error::NotEnoughData(format!(
            "excitation `{}`: its window of {} s holds less than one cycle of {} Hz, so the drive \
             cannot be told from the offset and drift; lengthen the window",
            d.name,
            fmt_num(n as f64 / fs),
            fmt_num(d.frequency)
        )));
    }
    let mut terms = vec![
        Term::Sin {
            freq: d.frequency,
            phase: d.phase,
            on: win.clone(),
        },
        Term::Cos {
            freq: d.frequency,
            phase: d.phase,
            on: win.clone(),
        },
        Term::Offset,
    ];
    if opts.slope {
        terms.push(Term::Drift);
    }
    let mut drive_freqs = vec![d.frequency];
    let mut concurrent = Vec::new();
    for (o, od) in rec.excitations.iter().enumerate() {
        if o == e {
            continue;
        }
        let on = overlap(&win, &crate::io::raw::window_of(od, fs, n_all));
        if on.is_empty() {
            continue;
        }
        if (od.frequency - d.frequency).abs() < resolution {
            return Err(Error::Inconsistent(format!(
                "excitations `{}` ({} Hz) and `{}` ({} Hz) are on at the same time at frequencies closer \
                 than the resolution 1/T = {resolution:.3} Hz of `{}`'s window, so they cannot be told apart; \
                 drive them at different frequencies or at different times",
                d.name,
                fmt_num(d.frequency),
                od.name,
                fmt_num(od.frequency),
                d.name
            )));
        }
        drive_freqs.push(od.frequency);
        concurrent.push(od.name.clone());
        terms.push(Term::Sin {
            freq: od.frequency,
            phase: od.phase,
            on: on.clone(),
        });
        terms.push(Term::Cos {
            freq: od.frequency,
            phase: od.phase,
            on,
        });
    }
    // The drive at the line frequency or a fitted harmonic: the pickup there would be taken for the
    // drive's response (the fundamental is always checked: the mains is there whether fitted or not).
    let mut line_collisions = Vec::new();
    if let Some(fl) = opts.line_frequency {
        for h in 1..=opts.harmonics.max(1) {
            let f = fl * h as f64;
            if f >= fs / 2.0 {
                break;
            }
            if (d.frequency - f).abs() < resolution {
                if !opts.allow_line_collision {
                    return Err(Error::Inconsistent(format!(
                        "excitation `{}` is driven at {} Hz, within the frequency resolution 1/T = {} Hz \
                         of its window of the mains {} ({} Hz): the mains pickup cannot be told from the \
                         drive there and would be added to the response; drive the coils at a frequency \
                         away from the line frequency and its harmonics (the paper used 20 Hz), or accept \
                         the bias explicitly (--allow-line-collision)",
                        d.name,
                        fmt_num(d.frequency),
                        fmt_num(resolution),
                        if h == 1 { "line frequency".to_string() } else { format!("harmonic {h}") },
                        fmt_num(f)
                    )));
                }
                line_collisions.push(f);
            }
        }
    }
    let mut line_harmonics = Vec::new();
    let mut skipped_harmonics = Vec::new();
    if let Some(fl) = opts.line_frequency {
        for h in 1..=opts.harmonics {
            let f = fl * h as f64;
            if f >= fs / 2.0 - resolution || drive_freqs.iter().any(|&g| (g - f).abs() < resolution)
            {
                skipped_harmonics.push(f);
            } else {
                line_harmonics.push(f);
                terms.push(Term::Sin {
                    freq: f,
                    phase: 0.0,
                    on: win.clone(),
                });
                terms.push(Term::Cos {
                    freq: f,
                    phase: 0.0,
                    on: win.clone(),
                });
            }
        }
    }
    let p = terms.len();
    if n <= p {
        return Err(Error::NotEnoughData(format!(
            "excitation `{}`: its window holds {n} sample(s), but {p} terms are fitted; \
             lengthen the window or fit fewer terms (harmonics, slope)",
            d.name
        )));
    }
    let info = WindowInfo {
        excitation: d.name.clone(),
        samples: win,
        terms: p,
        line_harmonics,
        skipped_harmonics,
        line_collisions,
        concurrent,
        condition: f64::NAN,
    };
    Ok((terms, info))
}

/// The design matrix (N × p, column-major) of a window.
fn design(terms: &[Term], win: &Range<usize>, fs: f64) -> DMatrix<f64> {
    let n = win.len();
    let mid = (win.start as f64 + (win.end as f64 - 1.0)) / 2.0;
    let half = ((n as f64 - 1.0) / 2.0).max(1.0);
    let mut x = DMatrix::<f64>::zeros(n, terms.len());
    let tau = std::f64::consts::TAU;
    for (j, term) in terms.iter().enumerate() {
        let mut col = x.column_mut(j);
        match term {
            Term::Offset => col.fill(1.0),
            Term::Drift => {
                for (k, v) in col.iter_mut().enumerate() {
                    *v = ((win.start + k) as f64 - mid) / half;
                }
            }
            Term::Sin { freq, phase, on } | Term::Cos { freq, phase, on } => {
                let is_sin = matches!(term, Term::Sin { .. });
                for i in on.clone() {
                    // Reduce f·t modulo 1 before multiplying by 2π, for accuracy on long recordings.
                    let cycles = (freq * (i as f64 / fs)).fract();
                    let (s, c) = (tau * cycles + phase).sin_cos();
                    col[i - win.start] = if is_sin { s } else { c };
                }
            }
        }
    }
    x
}

/// Per-window factorisation: Q (N × p), R⁻¹ (p × p) in normalised columns, column norms.
struct Factor {
    q: DMatrix<f64>,
    rinv: DMatrix<f64>,
    norms: Vec<f64>,
    condition: f64,
}

fn factor(mut x: DMatrix<f64>, name: &str) -> Result<Factor> {
    let p = x.ncols();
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
    let smax = sv.max();
    let smin = sv.min();
    let condition = if smin > 0.0 {
        smax / smin
    } else {
        f64::INFINITY
    };
    if condition.is_nan() || condition >= 1e10 || norms.contains(&0.0) {
        return Err(Error::Numerical(format!(
            "excitation `{name}`: the lock-in design matrix is singular (condition {condition:.3e}); \
             two fitted frequencies (drives or mains harmonics) cannot be told apart in this window"
        )));
    }
    let rinv = r.try_inverse().ok_or_else(|| {
        Error::Numerical(format!(
            "excitation `{name}`: the lock-in design matrix is singular"
        ))
    })?;
    Ok(Factor {
        q,
        rinv,
        norms,
        condition,
    })
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

fn pearson(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len() as f64;
    let ma = a.iter().sum::<f64>() / n;
    let mb = b.iter().sum::<f64>() / n;
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (x, y) in a.iter().zip(b) {
        let (dx, dy) = (x - ma, y - mb);
        sab += dx * dy;
        saa += dx * dx;
        sbb += dy * dy;
    }
    if saa > 0.0 && sbb > 0.0 {
        (sab / (saa * sbb).sqrt()).clamp(-1.0, 1.0)
    } else {
        0.0
    }
}

/// One channel in one window: (a, b, σ_a, diagnostic).
fn fit_channel(
    y: &[f64],
    f: &Factor,
    sin_e: &[f64],
    cos_e: &[f64],
    sign: f64,
) -> (f64, f64, f64, Diagnostic) {
    let n = y.len();
    let p = f.q.ncols();
    let qcol = |j: usize| &f.q.as_slice()[j * n..(j + 1) * n];
    let z: Vec<f64> = (0..p).map(|j| dot(qcol(j), y)).collect();
    // β in original column units: β_j = (R⁻¹ z)_j / norm_j.
    let beta =
        |j: usize| -> f64 { (0..p).map(|k| f.rinv[(j, k)] * z[k]).sum::<f64>() / f.norms[j] };
    let (a, b) = (beta(0), beta(1));
    // Residual r = y − Q z; cleaned data = r + a sin + b cos.
    let mut resid = y.to_vec();
    for (j, &zj) in z.iter().enumerate() {
        for (r, q) in resid.iter_mut().zip(qcol(j)) {
            *r -= zj * q;
        }
    }
    let rss: f64 = resid.iter().map(|r| r * r).sum();
    let s2 = rss / (n - p) as f64;
    let row0: f64 = (0..p).map(|k| f.rinv[(0, k)].powi(2)).sum();
    let sd_a = (s2 * row0).sqrt() / f.norms[0];
    let drive: Vec<f64> = sin_e
        .iter()
        .zip(cos_e)
        .map(|(s, c)| a * s + b * c)
        .collect();
    let clean: Vec<f64> = resid.iter().zip(&drive).map(|(r, d)| r + d).collect();
    let reference: Vec<f64> = sin_e.iter().map(|s| sign * s).collect();
    let diag = Diagnostic {
        in_phase: a,
        quadrature: b,
        quadrature_ratio: b / a,
        phase_lag: (-b).atan2(a),
        residual_rms: (rss / n as f64).sqrt(),
        correlation: pearson(&drive, &clean),
        reference_correlation: pearson(&reference, &clean),
    };
    (a, b, sd_a, diag)
}

/// Lock-in amplitudes of every channel for every excitation of a recording (see the module doc).
///
/// Errors: [`Error::Inconsistent`] for a recording whose fields do not fit together (as
/// `io::parse_recording` would reject) or for two drives on at once at indistinguishable frequencies;
/// [`Error::InvalidOption`] for a line frequency ≤ 0; [`Error::NotEnoughData`] for a window with no more
/// samples than fitted terms; [`Error::Numerical`] for a singular design.
pub fn lockin(rec: &Recording, opts: &LockinOptions) -> Result<LockinResult> {
    check(rec, opts)?;
    let fs = rec.sampling_frequency;
    let nch = rec.channels.len();
    let nex = rec.excitations.len();
    let data = rec.data.as_standard_layout();
    let mut values = vec![vec![None; nex]; nch];
    let mut sds = vec![vec![None; nex]; nch];
    let mut quad = vec![vec![None; nex]; nch];
    let mut diagnostics = vec![Vec::with_capacity(nex); nch];
    let mut windows = Vec::with_capacity(nex);
    for (e, d) in rec.excitations.iter().enumerate() {
        let (terms, mut info) = plan(rec, e, opts)?;
        let win = info.samples.clone();
        let x = design(&terms, &win, fs);
        let sin_e: Vec<f64> = x.column(0).iter().copied().collect();
        let cos_e: Vec<f64> = x.column(1).iter().copied().collect();
        let f = factor(x, &d.name)?;
        info.condition = f.condition;
        let sign = d.amplitude.signum();
        let fits: Vec<(f64, f64, f64, Diagnostic)> = (0..nch)
            .into_par_iter()
            .map(|c| {
                let row = data.row(c);
                let y = match row.as_slice() {
                    Some(s) => s[win.clone()].to_vec(),
                    None => row
                        .iter()
                        .skip(win.start)
                        .take(win.len())
                        .copied()
                        .collect(),
                };
                fit_channel(&y, &f, &sin_e, &cos_e, sign)
            })
            .collect();
        let amp = d.amplitude;
        for (c, (a, b, sd, diag)) in fits.into_iter().enumerate() {
            values[c][e] = Some(a / amp);
            quad[c][e] = Some(b / amp);
            let s = sd / amp.abs();
            sds[c][e] = (s > 0.0 && s.is_finite()).then_some(s);
            diagnostics[c].push(diag);
        }
        windows.push(info);
    }
    let names: Vec<String> = rec
        .excitations
        .iter()
        .map(|d: &Drive| d.name.clone())
        .collect();
    Ok(LockinResult {
        responses: Responses {
            channels: rec.channels.clone(),
            excitations: names.clone(),
            values,
            sd: Some(sds),
        },
        quadrature: Responses {
            channels: rec.channels.clone(),
            excitations: names,
            values: quad,
            sd: None,
        },
        diagnostics,
        windows,
    })
}
