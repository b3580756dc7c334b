//! The coil currents' session scales, estimated jointly over the array with every sensor's
//! parameters (`coilcal calibrate --coil-scales`).
//!
//! ## Why
//!
//! A coil's current drifts between measurement sessions (the copper's resistance with temperature), and
//! a DAC realises each single-coil drive with a small relative error; for a single-coil excitation both
//! are a pure scale of that coil's field in that session:
//!
//! y_ce = s_{e,σ(c)} · **g**_c · B_e(r_c),
//!
//! σ(c) the session in which channel c recorded its single-coil responses (the `session` column of
//! channels.tsv; all one session by default). No coil model (mapped in another session) can know
//! s_{e,σ}, and no single channel can tell it from its own gain and position; but every channel of a
//! session sees the same s_{e,σ}, so the array can.
//!
//! ## The estimate
//!
//! One unknown θ_k = log s_k per (single-coil excitation, session) k, estimated with every sensor
//! group's position and gains (as in [`super::fit`]) by minimising
//!
//! Σ_{c,e} ρ_ce² + Σ_k (w_p θ_k)²,   ρ_ce = w_ce (y_ce − s_k(c,e) **g**_c · B_e(r_c))
//!
//! for a single-coil excitation e, with s_k(c,e) its scale in channel c's session; for a designed
//! excitation (a superposition from `coilcal currents`) the field is Σ_j s_{j,σ}^D i_ej B_j(r), each
//! coil's current in the session's designed excitations scaled by its own s_{j,σ}^D (see below).
//! The derivatives are those of `super::fit::GroupProblem` with the rows of the table scaled, and
//! ∂ρ_ce/∂θ_k = −w_ce ŷ_ce,k, ŷ_ce,k the part of the prediction that s_k multiplies: all of it for a
//! single coil, **g**_c · s_j^D i_ej B_j(r_c) for coil j of a designed excitation (the group's table
//! carries these parts as extra rows, predicted and not observed). The Gaussian prior on log s has
//! w_p = σ̂ / σ_p, σ_p the prior's relative size ([`ScaleParams::prior`]) and σ̂ the residual scale of
//! the weighted residuals (√(ρᵀρ/(n − p)), at least 1 for known standard errors; taken from the
//! fit without the prior's help first, then the fit is repeated), so that the prior term is θ²/σ_p²
//! in the units of the data's χ².
//!
//! The normal equations have the structure of a bundle adjustment: per sensor group g a small block
//! U_g = J_gᵀJ_g (3 + 3 channels, + 2 per channel with a designed-excitation tilt,
//! [`super::DesignedTilt`], whose designed rows and their per-coil parts then read along the tilted
//! gain), a sparse block V of the scales (each response depends on one
//! scale, or those of one session's designed coil currents) and couplings W_g = J_θᵀ J_g. Each Levenberg–Marquardt step eliminates the groups
//! (Schur complement S = V − Σ_g W_g U_g⁻¹ W_gᵀ), solves for δθ and back-substitutes
//! δp_g = −U_g⁻¹(b_g + W_gᵀ δθ). The start is the ordinary calibration ([`super::calibrate`], scales
//! 1); channels whose start is `ok`, or `poor-fit` by the misfit test alone (relative residual
//! within the calibration's limit: the scales may be what it misses), take part in the estimate.
//!
//! ## The designed excitations
//!
//! Designed excitations are recorded in a session of their own (the paper's lab: single coils, then
//! the designed fields), whose coil currents differ from the single-coil session's by a common drift
//! (and a per-coil part an order smaller). By default the designed excitations of a session's channels
//! give each coil's current in each of them a scale s_ej^D ([`DesignedScales::PerExcitation`]): their
//! field is Σ_j s_ej^D i_ej B_j(r), which the comparison with the single-coil responses determines. A
//! designed gradient field is a near-cancelling sum of coil fields, so a 0.05 % drift of one coil's
//! current, or a DAC's quantization of a small one (different in each excitation), changes it by much
//! more, and the positions with it. [`DesignedScales::PerCoil`] shares s_j^D between the session's
//! designed excitations (drift only); [`DesignedScales::Held`] keeps the given currents (s^D = 1). Per
//! excitation, the designed responses then add little of their own to the positions beyond the
//! single-coil ones; they no longer bias them.
//!
//! ## The prior
//!
//! With [`ScaleParams::prior`] the cost has the term σ̂² θᵀΛθ, Λ = P⁻¹ the inverse of the prior's
//! covariance P of θ = log s. A single-coil scale is a coil's drift since the mapping and the error
//! of realising its drive: independent, variance σ_p² + σ_I,e², σ_I,e the drive's relative
//! realisation error ([`ScaleParams::current_sd`] of the single-coil excitation, whose current is
//! 1: for a DAC of step LSB driving amplitude A, LSB/(√12 A); 0 where not known). A DAC's error is
//! absolute, so a small drive's scale is freer than a large one's: the paper-realistic lab's ±3 A
//! DAC (92 µA steps) realises the OPMs' single-coil drives of 0.2–2 mA with fixed errors of up to
//! 9 %, which a prior sized for drift alone (1 %) holds back. A designed scale of coil j in excitation e of session σ is the sum of three parts,
//!
//! θ_{σej} = c_σ + d_{σj} + δ_{σej},   sd σ_p, σ_c, σ_ej,
//!
//! the session's common drift c_σ, coil j's own drift d_σj ([`ScaleParams::coil_prior`], by default
//! σ_p / 10: a coil's own resistance change beside the others' in the same room) and the error of
//! realising that current in that excitation, σ_ej = σ_I,e / |i_ej| ([`ScaleParams::current_sd`]:
//! for a DAC of step LSB, σ_I = LSB/√12 referred to the excitation's currents, between 1 ppm and
//! 100 %), so that P_{(ej),(e'j')} = σ_p² + σ_c² [j = j'] + σ_ej² [e = e', j = j'] within a session.
//! A DAC's error is absolute, so a large current's own scale is held near its coil's and a small
//! one's is free: the designed excitations keep what their large currents tell about the positions,
//! and a small current's quantization (the OPMs' drives, 10–150 LSB) does not bias them. With an
//! exact DAC (σ_I = 0) the scales are those of [`DesignedScales::PerCoil`] with c and d apart.
//! [`DesignedScales::PerCoil`] has the first two parts (one d per coil and session) when
//! [`ScaleParams::current_sd`] is given. Where σ_I is not known, each designed scale has a prior
//! of its own, sd σ_p, as a single coil's (the estimate before this prior: the common part then
//! weighs with 1/√n, which on the simulated paper lab happened to suit the OPMs' scales without
//! refinement, 0.40× against 0.68× with c free).
//!
//! Why (`examples/scales_acceptance.rs`, 5 seeds): on the simulated lab with exact placements and no
//! drift or DAC error (coil-model truncation and noise its only errors), free per-excitation scales
//! absorb the designed fields' model error and, with placement refinement, cost the fluxgate
//! validation 1.14× of its 0.07 mm RMS position error (per coil at σ_c = 1 %: 1.07×; σ_c = 0.1 %:
//! 1.04×; held: 1.02×; the scales' errors were 2.7× their noise-only sd). Told its exact DAC the
//! estimate costs 1.04×; on the paper preset refined + scales goes from 0.31 / 0.33× (fluxgate /
//! OPM, 0 mm/°) and 0.36 / 0.45× (1 mm/°) to 0.30 / 0.32× and 0.34 / 0.45×, on `paper-realistic`
//! from 0.31 / 0.99× and 0.34 / 0.98× to 0.31 / 1.01× and 0.34 / 1.00×.
//!
//! ## The gauge
//!
//! A factor common to every scale of a session (its single-coil and designed scales), with every gain
//! of that session's channels divided by it, leaves the responses unchanged. It is fixed by the
//! constraint Σ θ_k = 0 over the session's single-coil scales (their geometric mean is 1): the gains
//! then refer to the mean coil current of the session's single-coil drives. With held designed
//! excitations, where the session's channels have designed responses those fix it instead (no
//! constraint), and the gains refer to the designed excitations' currents. Each step is taken in the constraint's null space, δθ = Z δφ
//! (Z orthonormal, ZᵀZ = I), and S is reduced to ZᵀSZ.
//!
//! ## Uncertainty
//!
//! At the minimum (S at λ = 0, prior included) let B = Z (ZᵀSZ)⁻¹ Zᵀ. A perturbation δρ of the
//! weighted residuals moves the scales by δθ = −B Rᵀ δρ, R the rows r_i = ∂ρ_i/∂θ − (∂ρ_i/∂p_g) U_g⁻¹W_gᵀ
//! of the groups eliminated (RᵀR = S − σ̂²Λ). Without a model error (a geometric model, or a VSH
//! model without [`crate::model::ModelError`]) Σ_θ = σ̂² B. With one, the sandwich of
//! [`super::fit`]'s "Uncertainty" over the whole array:
//!
//! Σ_θ = B [k (ν RᵀR + Rᵀ Ω_m R) + σ̂_p⁴ Λ] B,
//!
//! ν = 1 for known standard errors (else σ̂², residual-scaled), σ̂_p the σ̂ that weighted the prior,
//! Ω_m the coil models' error covariance of the residuals: Cov(δy_ae, δy_be') = (i_eᵀ C i_e')
//! **g**_aᵀ (W(r_a) G W(r_b)ᵀ + τ [a, b one sensor] I₃) **g**_b, the coefficients' error
//! (C ⊗ G, W the basis fields at each sensor) shared by all sensors, which a common scale cannot
//! average away, and the point share τ within each; k = max(1, ρᵀρ / E), E = (n − p) +
//! Σ_g ‖(I − H_g) L_g‖² (Ω_gg = L_g L_gᵀ), the chi-square inflation for known standard errors. On the
//! simulated lab with exact placements and no drift or DAC error the single-coil and designed
//! scales' RMS z against the truth go from 1.42 / 2.74 (σ̂² B) to 0.77 / 0.74.
//!
//! Reported as sd(s_k) = s_k √Σ_θ,kk. Too few channels in a session, or channels that do not see the fields in
//! enough different ways, make ZᵀSZ singular: refused ([`Error::Unidentifiable`], naming the
//! session), never an arbitrary answer. The channels' results are then those of the ordinary
//! calibration with the estimated scales applied to their single-coil excitations (so the status rules
//! and the per-group covariance are unchanged), with the share of the scales' uncertainty added to
//! each group's covariance: Σ_gg = Σ_gg|θ + U_g⁻¹ W_gᵀ Σ_θ W_g U_g⁻¹ (the marginal of the joint
//! covariance).

use std::collections::HashMap;

use levenberg_marquardt::LeastSquaresProblem;
use nalgebra::{DMatrix, DVector};

use super::fit::{self, Observation};
use super::{calibrate, CalibrateParams, Channel, ChannelResult, Excitation, GroupData};
use super::{Nominal, Status};
use crate::damped;
use crate::field::CoilField;
use crate::{Error, Vec3};

/// Options of [`calibrate_with_scales`].
#[derive(Clone, Debug)]
pub struct ScaleParams {
    /// Relative size σ_p of the Gaussian prior on log s (e.g. 0.01 for 1 %): of each single-coil
    /// scale, and of the factor common to a session's designed currents (module doc, "The prior");
    /// `None`: no prior at all.
    pub prior: Option<f64>,
    /// Relative size σ_c of the per-coil part of the designed currents' scales (a coil's own drift
    /// beside its session's common one); `None`: σ_p / 10.
    pub coil_prior: Option<f64>,
    /// Per excitation (index into the excitations), the standard deviation σ_I of a realised coil
    /// current about its given one, in the units of the excitation's currents (excitations.tsv's;
    /// for a DAC, LSB/√12 referred to them, i.e. divided by the drive's amplitude): the prior of a
    /// coil's current in a designed excitation has the relative size σ_I / |i_ej| about its
    /// per-coil scale, a single coil's (current 1) the variance σ_p² + σ_I² (module doc, "The
    /// prior"). Missing or non-finite: not known (a designed current's prior is then σ_p, a single
    /// coil's σ_p). With [`DesignedScales::PerCoil`] a non-empty list ties each coil's shared
    /// designed scale to its coil's own drift (no part of its own); the designed currents' sizes
    /// are ignored with [`DesignedScales::Held`], all of them without a prior (the CLI refuses
    /// those combinations).
    pub current_sd: Vec<f64>,
    /// What scales the designed excitations' currents get (module doc, "The designed excitations").
    pub designed: DesignedScales,
    /// Most LM iterations per pass.
    pub max_iterations: usize,
    /// Relative decrease of the cost below which a pass has converged.
    pub tolerance: f64,
    /// Relative eigenvalue of the equilibrated reduced scale block below which a scale is not
    /// determined.
    pub rank_tolerance: f64,
    /// The ordinary calibration of the start and of the result.
    pub calibrate: CalibrateParams,
}

impl Default for ScaleParams {
    fn default() -> Self {
        ScaleParams {
            prior: Some(0.01),
            coil_prior: None,
            current_sd: Vec::new(),
            designed: DesignedScales::PerExcitation,
            max_iterations: 200,
            tolerance: 1e-12,
            rank_tolerance: 1e-10,
            calibrate: CalibrateParams::default(),
        }
    }
}

/// What scales the currents of the designed excitations get.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DesignedScales {
    /// None: the currents as given (excitations.tsv).
    Held,
    /// One per coil and session, shared by the session's designed excitations.
    PerCoil,
    /// One per coil, designed excitation and session.
    PerExcitation,
}

/// The estimated scale of one coil's current in one session.
#[derive(Clone, Debug, PartialEq)]
pub struct CoilScale {
    /// The session, as in channels.tsv.
    pub session: String,
    /// The coil.
    pub coil: String,
    /// Whether this is the scale of the coil's current in the session's designed excitations
    /// (rather than in its single-coil excitation).
    pub designed: bool,
    /// The excitation: the coil's name for its single-coil drive, `designed` for the coil's current
    /// in all of the session's designed excitations ([`DesignedScales::PerCoil`]), or the designed
    /// excitation's name ([`DesignedScales::PerExcitation`]).
    pub excitation: String,
    /// s: the coil's field in that session over its model's.
    pub scale: f64,
    /// One-sigma uncertainty of s.
    pub sd: f64,
    /// Channels of the session that took part in the estimate.
    pub channels: usize,
}

impl CoilScale {
    /// Its row of scales.tsv, as [`crate::schema::SCALES_COLUMNS`].
    pub fn row(&self) -> Vec<String> {
        vec![
            self.session.clone(),
            self.coil.clone(),
            self.excitation.clone(),
            crate::num::fmt_num(self.scale),
            crate::num::fmt_num(self.sd),
            self.channels.to_string(),
        ]
    }
}

/// A session of the estimate.
#[derive(Clone, Debug, PartialEq)]
pub struct SessionReport {
    /// Its name.
    pub session: String,
    /// Channels that took part.
    pub channels: usize,
    /// Sensor groups that took part.
    pub sensors: usize,
    /// Whether its common factor was fixed by the constraint (geometric mean of its single-coil
    /// scales 1) rather than by designed excitations held at their currents.
    pub gauge_fixed: bool,
}

/// What the joint estimate did.
#[derive(Clone, Debug)]
pub struct ScaleReport {
    /// Per session.
    pub sessions: Vec<SessionReport>,
    /// LM iterations, over both passes.
    pub iterations: usize,
    /// Whether the last pass converged.
    pub converged: bool,
    /// Weighted cost (with the prior) at the start (all scales 1) and at the end.
    pub cost_start: f64,
    /// See `cost_start`.
    pub cost_end: f64,
    /// σ̂ of the weighted residuals at the end.
    pub residual_sd: f64,
    /// Condition number of the equilibrated reduced scale block ZᵀSZ.
    pub condition: f64,
}

/// The result of [`calibrate_with_scales`].
#[derive(Clone, Debug)]
pub struct ScaleCalibration {
    /// One result per input channel, in input order.
    pub results: Vec<ChannelResult>,
    /// One per (session, single-coil excitation) seen by the channels that took part.
    pub scales: Vec<CoilScale>,
    /// What was done.
    pub report: ScaleReport,
}

/// What scales a row of a group's table carries.
#[derive(Clone, Debug)]
enum Kind {
    /// None: the excitation as given.
    Plain,
    /// A single coil's: the scale's index.
    Single(usize),
    /// A designed excitation's: its per-coil parts, as rows of the table after the observed ones.
    Designed(Vec<usize>),
}

/// A scale in a session: of a single-coil excitation (its index), or of a coil's current (the coil's
/// index) in a designed excitation (its index, or [`ALL`] for all of the session's).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
enum Key {
    Single(usize, usize),
    Designed(usize, usize, usize),
}

/// [`Key::Designed`]'s excitation for a scale shared by all of a session's designed excitations.
const ALL: usize = usize::MAX;

impl Key {
    fn session(&self) -> usize {
        match self {
            Key::Single(s, _) | Key::Designed(s, _, _) => *s,
        }
    }

    /// The key of coil `c`'s current in designed excitation `e` of session `s`, if it has a scale.
    fn designed(mode: DesignedScales, s: usize, e: usize, c: usize) -> Option<Key> {
        match mode {
            DesignedScales::Held => None,
            DesignedScales::PerCoil => Some(Key::Designed(s, ALL, c)),
            DesignedScales::PerExcitation => Some(Key::Designed(s, e, c)),
        }
    }
}

/// A sensor group in the joint fit. Its table holds a row per (excitation, session) it observed,
/// then, for the designed ones, one row per driven coil (i_ec times the coil's terms), so that each
/// part's prediction **g** · i_ec s_c B_c(r), the derivative by θ_c, comes from the same
/// `super::fit::GroupProblem`.
struct Group {
    /// Indices into the channel list.
    members: Vec<usize>,
    data: GroupData,
    /// Per observed row: the excitation and its scales.
    rows: Vec<(usize, Kind)>,
    /// Per part row (after the observed rows): its terms at scale 1 and its scale.
    parts: Vec<(Vec<f64>, usize)>,
    position: Vec3,
    gains: Vec<Vec3>,
    /// The designed excitations' tilt, where the start calibration fitted one, and the tilts (V/T).
    tilt: Option<fit::TiltSpec>,
    tilts: Vec<Vec3>,
}

/// The scales a group's rows take: the index of each scale's key, and what scales the designed
/// excitations' currents get.
#[derive(Clone, Copy)]
struct RowScales<'a> {
    index: &'a HashMap<Key, usize>,
    designed: DesignedScales,
}

impl Group {
    /// The group of the channels `chans` (`sessions[c]` the session of `chans[c]`), its rows keyed
    /// by `scales`, at the start `position`, `gains`.
    fn new(
        model: &dyn CoilField,
        excitations: &[Excitation],
        chans: &[&Channel],
        sessions: &[usize],
        scales: RowScales,
        position: Vec3,
        gains: Vec<Vec3>,
    ) -> Group {
        let (index, mode) = (scales.index, scales.designed);
        let base = GroupData::new(excitations, chans);
        let mut row_of: HashMap<(usize, usize), usize> = HashMap::new();
        let mut rows: Vec<(usize, Kind)> = Vec::new();
        let mut designed: Vec<Vec<(usize, f64, usize)>> = Vec::new();
        let observations: Vec<Observation> = base
            .observations
            .iter()
            .map(|o| {
                let e = base.row_excitation[o.excitation];
                let s = sessions[o.channel];
                let row = *row_of.entry((e, s)).or_insert_with(|| {
                    let kind = if excitations[e].is_single_coil() {
                        index
                            .get(&Key::Single(s, e))
                            .map_or(Kind::Plain, |&k| Kind::Single(k))
                    } else {
                        let parts: Vec<(usize, f64, usize)> = excitations[e]
                            .currents
                            .iter()
                            .enumerate()
                            .filter(|(_, i)| **i != 0.0)
                            .filter_map(|(c, &i)| {
                                Key::designed(mode, s, e, c)
                                    .and_then(|key| index.get(&key))
                                    .map(|&k| (c, i, k))
                            })
                            .collect();
                        if parts.is_empty() {
                            Kind::Plain
                        } else {
                            designed.push(parts);
                            Kind::Designed(vec![designed.len() - 1])
                        }
                    };
                    rows.push((e, kind));
                    rows.len() - 1
                });
                Observation {
                    excitation: row,
                    ..*o
                }
            })
            .collect();
        // The part rows after the observed ones.
        let n = rows.len();
        let mut parts = Vec::new();
        for (_, kind) in rows.iter_mut() {
            if let Kind::Designed(d) = kind {
                let list = &designed[d[0]];
                let mut idx = Vec::with_capacity(list.len());
                for &(c, i, k) in list {
                    let mut unit = vec![0.0; excitations[0].currents.len()];
                    unit[c] = i;
                    idx.push(n + parts.len());
                    parts.push((model.terms_for(&unit), k));
                }
                *d = idx;
            }
        }
        let mut row_excitation: Vec<usize> = rows.iter().map(|r| r.0).collect();
        row_excitation.extend(std::iter::repeat_n(usize::MAX, parts.len()));
        Group {
            members: Vec::new(),
            data: GroupData {
                table: Vec::new(),
                observations,
                row_excitation,
                known_noise: base.known_noise,
            },
            rows,
            parts,
            position,
            gains,
            tilt: None,
            tilts: Vec::new(),
        }
    }

    /// The group's problem at its state.
    fn problem<'a>(&'a self, model: &'a dyn CoilField) -> fit::GroupProblem<'a> {
        let d = &self.data;
        match &self.tilt {
            Some(spec) => fit::GroupProblem::with_tilt(
                model,
                &d.table,
                &d.observations,
                self.position,
                &self.gains,
                spec,
                &self.tilts,
            ),
            None => d.problem(model, self.position, &self.gains),
        }
    }

    /// Per row of the table: whether it reads along a tilted gain (a designed excitation's
    /// observed row and its per-coil parts).
    fn tilt_rows(&self, excitations: &[Excitation]) -> Vec<bool> {
        let mut rows: Vec<bool> = self
            .rows
            .iter()
            .map(|(e, _)| !excitations[*e].is_single_coil())
            .collect();
        rows.extend(std::iter::repeat_n(true, self.parts.len()));
        rows
    }

    /// Reads the designed rows (and their per-coil parts) along the tilted gains of the start
    /// calibration `start` (one per member), where every member has one.
    fn take_tilt(&mut self, excitations: &[Excitation], start: &[&ChannelResult]) {
        let fitted: Option<Vec<([Vec3; 2], Vec3)>> = start
            .iter()
            .map(|r| match r.tilt {
                super::TiltOutcome::Fitted { tilt, basis, .. } => Some((basis, tilt)),
                _ => None,
            })
            .collect();
        let Some(fitted) = fitted else {
            return;
        };
        let rows = self.tilt_rows(excitations);
        let (basis, tilts) = fitted.into_iter().unzip();
        // Without the designed rows' gain part (a designed gain per channel and the designed
        // currents' scales share a factor: a gauge); the final calibration fits it.
        self.tilt = Some(fit::TiltSpec {
            rows,
            basis,
            gain: false,
        });
        self.tilts = tilts;
    }

    /// Sets the table's rows to the excitations' terms with their scales exp θ.
    fn refresh(&mut self, excitations: &[Excitation], theta: &DVector<f64>) {
        let table = &mut self.data.table;
        table.clear();
        let n = self.rows.len();
        for (e, kind) in &self.rows {
            match kind {
                Kind::Plain => table.extend_from_slice(&excitations[*e].beta),
                Kind::Single(k) => {
                    let s = theta[*k].exp();
                    table.extend(excitations[*e].beta.iter().map(|b| b * s));
                }
                Kind::Designed(idx) => {
                    let mut sum = vec![0.0; excitations[*e].beta.len()];
                    for &h in idx {
                        let (t, k) = &self.parts[h - n];
                        let s = theta[*k].exp();
                        for (a, b) in sum.iter_mut().zip(t) {
                            *a += b * s;
                        }
                    }
                    table.extend(sum);
                }
            }
        }
        for (t, k) in &self.parts {
            let s = theta[*k].exp();
            table.extend(t.iter().map(|b| b * s));
        }
    }

    /// The scales of observation `o`, each with the table row whose prediction is its part.
    fn scales_of(&self, o: &Observation) -> Vec<(usize, usize)> {
        match &self.rows[o.excitation].1 {
            Kind::Plain => Vec::new(),
            Kind::Single(k) => vec![(*k, o.excitation)],
            Kind::Designed(idx) => idx
                .iter()
                .map(|&h| (self.parts[h - self.rows.len()].1, h))
                .collect(),
        }
    }

    /// A copy at another state.
    fn moved_to(&self, (position, gains, tilts): (Vec3, Vec<Vec3>, Vec<Vec3>)) -> Group {
        Group {
            members: self.members.clone(),
            data: GroupData {
                table: self.data.table.clone(),
                observations: self.data.observations.clone(),
                row_excitation: self.data.row_excitation.clone(),
                known_noise: self.data.known_noise,
            },
            rows: self.rows.clone(),
            parts: self.parts.clone(),
            position,
            gains,
            tilt: self.tilt.clone(),
            tilts,
        }
    }
}

/// The cost and normal equations at one point.
struct Normal {
    cost: f64,
    /// The scales' block V.
    v: DMatrix<f64>,
    b: DVector<f64>,
    /// Per group: U_g, b_g, W_g (scales × group parameters).
    groups: Vec<(DMatrix<f64>, DVector<f64>, DMatrix<f64>)>,
}

/// The cost and normal equations of the joint problem (module doc), with the prior's weighted
/// precision `prior` (σ̂²Λ, module doc "The prior"; zero for none).
fn normal(
    model: &dyn CoilField,
    excitations: &[Excitation],
    theta: &DVector<f64>,
    groups: &mut [Group],
    prior: &DMatrix<f64>,
) -> Option<Normal> {
    let ns = theta.len();
    let mut v = DMatrix::zeros(ns, ns);
    let mut b = DVector::zeros(ns);
    let mut cost = 0.0;
    let mut out = Vec::with_capacity(groups.len());
    for g in groups.iter_mut() {
        g.refresh(excitations, theta);
        let p = g.problem(model);
        let rho = p.residuals()?;
        let jac = p.jacobian()?;
        cost += rho.norm_squared();
        let mut w = DMatrix::zeros(ns, jac.ncols());
        for (i, o) in g.data.observations.iter().enumerate() {
            // ∂ρ/∂θ_k = −w ŷ_k, ŷ_k the part of the prediction that scale k multiplies.
            let parts: Vec<(usize, f64)> = g
                .scales_of(o)
                .into_iter()
                .map(|(k, row)| {
                    let part = Observation {
                        excitation: row,
                        ..*o
                    };
                    (k, -o.weight * p.predict(&part))
                })
                .collect();
            for &(k, jk) in &parts {
                b[k] += jk * rho[i];
                for a in 0..jac.ncols() {
                    w[(k, a)] += jk * jac[(i, a)];
                }
                for &(l, jl) in &parts {
                    v[(k, l)] += jk * jl;
                }
            }
        }
        out.push((jac.transpose() * &jac, jac.transpose() * &rho, w));
    }
    let pt = prior * theta;
    cost += theta.dot(&pt);
    v += prior;
    b += pt;
    cost.is_finite().then_some(Normal {
        cost,
        v,
        b,
        groups: out,
    })
}

/// The reduced scale block S = V − Σ_g W_g U_g⁻¹ W_gᵀ and right-hand side −b + Σ_g W_g U_g⁻¹ b_g at
/// damping λ (relative to the diagonals), with U_g⁻¹W_gᵀ and U_g⁻¹b_g per group for the
/// back-substitution; `None` if a group block is not positive definite.
#[allow(clippy::type_complexity)]
fn reduce(
    nm: &Normal,
    lambda: f64,
) -> Option<(
    DMatrix<f64>,
    DVector<f64>,
    Vec<(DMatrix<f64>, DVector<f64>)>,
)> {
    let mut s = nm.v.clone();
    for i in 0..s.nrows() {
        let d = s[(i, i)];
        s[(i, i)] = d + lambda * d.max(1e-300);
    }
    let mut rhs = -nm.b.clone();
    let mut solved = Vec::with_capacity(nm.groups.len());
    for (u, bg, w) in &nm.groups {
        let mut u = u.clone();
        for i in 0..u.nrows() {
            let d = u[(i, i)];
            u[(i, i)] = d + lambda * d.max(1e-300);
        }
        let chol = u.cholesky()?;
        let uinv_wt = chol.solve(&w.transpose());
        let uinv_b = chol.solve(bg);
        s -= w * &uinv_wt;
        rhs += w * &uinv_b;
        solved.push((uinv_wt, uinv_b));
    }
    Some((s, rhs, solved))
}

/// Eigen-decomposition of the equilibrated reduced block ZᵀSZ: (D, eigenvalues, eigenvectors) with
/// ZᵀSZ = D⁻¹ Q Λ Qᵀ D⁻¹.
fn equilibrated(szz: &DMatrix<f64>) -> (Vec<f64>, DVector<f64>, DMatrix<f64>) {
    let d: Vec<f64> = (0..szz.nrows())
        .map(|i| {
            let x = szz[(i, i)];
            if x > 0.0 {
                1.0 / x.sqrt()
            } else {
                1.0
            }
        })
        .collect();
    let eq = DMatrix::from_fn(szz.nrows(), szz.ncols(), |i, j| szz[(i, j)] * d[i] * d[j]);
    let eig = eq.symmetric_eigen();
    (d, eig.eigenvalues, eig.eigenvectors)
}

/// The LM step at damping λ: δθ (in the gauge's null space) and δp per group.
fn step(nm: &Normal, z: &DMatrix<f64>, lambda: f64) -> Option<(DVector<f64>, Vec<DVector<f64>>)> {
    let (s, rhs, solved) = reduce(nm, lambda)?;
    let szz = z.transpose() * &s * z;
    let (d, ev, q) = equilibrated(&szz);
    let top = ev.max();
    if top.is_nan() || top <= 0.0 || ev.min() <= 1e-14 * top {
        return None;
    }
    let r = DVector::from_fn(d.len(), |i, _| (z.transpose() * &rhs)[i] * d[i]);
    let y = &q * DVector::from_fn(ev.len(), |i, _| (q.column(i).dot(&r)) / ev[i]);
    let dphi = DVector::from_fn(d.len(), |i, _| y[i] * d[i]);
    let dtheta = z * dphi;
    let dp = solved
        .iter()
        .map(|(uinv_wt, uinv_b)| -(uinv_b + uinv_wt * &dtheta))
        .collect();
    Some((dtheta, dp))
}

/// The groups moved by `dp` (in `fit::GroupProblem`'s scaled parameters).
#[allow(clippy::type_complexity)]
fn moved(
    model: &dyn CoilField,
    groups: &[Group],
    dp: &[DVector<f64>],
) -> Vec<(Vec3, Vec<Vec3>, Vec<Vec3>)> {
    groups
        .iter()
        .zip(dp)
        .map(|(g, d)| {
            let mut p = g.problem(model);
            let q = p.params() + d;
            p.set_params(&q);
            let n = g.gains.len();
            let tilts = if g.tilt.is_some() {
                (0..n).map(|c| p.tilt(c)).collect()
            } else {
                Vec::new()
            };
            (p.position(), (0..n).map(|c| p.gain(c)).collect(), tilts)
        })
        .collect()
}

/// Z (module doc, "The gauge"): for the scales with `constraint[k] = Some(s)` an orthonormal basis
/// of the complement of the ones vector of each set s, and a unit vector for each free scale (`None`).
fn gauge_basis(constraint: &[Option<usize>]) -> DMatrix<f64> {
    let ns = constraint.len();
    let unit = |k: usize| {
        let mut c = DVector::zeros(ns);
        c[k] = 1.0;
        c
    };
    let mut cols: Vec<DVector<f64>> = (0..ns)
        .filter(|&k| constraint[k].is_none())
        .map(unit)
        .collect();
    let mut sets: Vec<usize> = constraint.iter().flatten().copied().collect();
    sets.sort_unstable();
    sets.dedup();
    for s in sets {
        let idx: Vec<usize> = (0..ns).filter(|&k| constraint[k] == Some(s)).collect();
        // The projector I − 11ᵀ/n on the session's indices: eigenvalue 1 on the wanted complement.
        let n = idx.len();
        let proj = DMatrix::from_fn(n, n, |i, j| f64::from(u8::from(i == j)) - 1.0 / n as f64);
        let eig = proj.symmetric_eigen();
        for (i, &lam) in eig.eigenvalues.iter().enumerate() {
            if lam > 0.5 {
                let mut c = DVector::zeros(ns);
                for (a, &k) in idx.iter().enumerate() {
                    c[k] = eig.eigenvectors[(a, i)];
                }
                cols.push(c);
            }
        }
    }
    if cols.is_empty() {
        return DMatrix::zeros(ns, 0);
    }
    DMatrix::from_columns(&cols)
}

/// The coil models' error share of the scales' covariance (module doc, "Uncertainty"), at the
/// minimum (`nm`, and `solved` of [`reduce`] at λ = 0): Rᵀ Ω_m R over all groups, R the rows
/// r_i = ∂ρ_i/∂θ − (∂ρ_i/∂p_g) U_g⁻¹ W_gᵀ, with the models' error correlated across groups through
/// their coefficients' (C ⊗ W(r) G W(r')ᵀ) and within each group through the point share (τ I₃);
/// and Σ_g ‖(I − H_g) L_g‖², the share of the residual the model error leaves (fit.rs's E(ρᵀρ)
/// term per group). `None` without a model error (a geometric model, or a VSH model fitted
/// without one) or when a group's Jacobian is singular.
fn model_error_share(
    model: &dyn CoilField,
    excitations: &[Excitation],
    groups: &[Group],
    nm: &Normal,
    solved: &[(DMatrix<f64>, DVector<f64>)],
    ns: usize,
) -> Option<(DMatrix<f64>, f64)> {
    let err = model.vsh()?.error.as_ref()?;
    let factor = fit::ModelErrorFactor::new(err);
    let u_exc: Vec<Vec<f64>> = excitations
        .iter()
        .map(|e| factor.project(&e.currents))
        .collect();
    let nk = u_exc.first().map_or(0, |u| u.len());
    let kk = model.terms();
    // G = V_G V_Gᵀ, the coefficients' share.
    let vg = fit::psd_factor(err.gram_inverse.clone());
    let ng = vg.ncols();
    let tau = err.point_share.max(0.0).sqrt();
    let mut global = DMatrix::<f64>::zeros(ns, nk * ng);
    let mut share = DMatrix::<f64>::zeros(ns, ns);
    let mut expected = 0.0;
    let mut w = vec![Vec3::zeros(); kk];
    let mut jw = vec![crate::Mat3::zeros(); kk];
    for (g, ((u, _, _), (uinv_wt, _))) in groups.iter().zip(nm.groups.iter().zip(solved)) {
        let p = g.problem(model);
        let jac = p.jacobian()?;
        model.term_fields_and_jacobians(&g.position, &mut w, &mut jw);
        // The vector gains the rows read with (g_c, or g_c + t_c on the rows of a designed tilt).
        let readers = p.readers();
        // Per reader, V_Gᵀ Wᵀ g (the coefficients' part) and Vᵀ g with Γ = V Vᵀ at r.
        let a: Vec<DVector<f64>> = readers
            .iter()
            .map(|gc| vg.transpose() * DVector::from_fn(kk, |k, _| w[k].dot(gc)))
            .collect();
        let gamma = err.spatial_factor(&w);
        let v = fit::psd_factor(DMatrix::from_iterator(3, 3, gamma.iter().copied()));
        let obs = &g.data.observations;
        // T_q = Σ_{i read by q} w_i r_i u_{e_i}ᵀ, and the local L_g.
        let mut t = vec![DMatrix::<f64>::zeros(ns, nk); readers.len()];
        let mut l_loc = DMatrix::<f64>::zeros(obs.len(), 3 * nk);
        for (i, o) in obs.iter().enumerate() {
            let mut r = -(jac.row(i) * uinv_wt).transpose();
            for (k, row) in g.scales_of(o) {
                let part = Observation {
                    excitation: row,
                    ..*o
                };
                r[k] -= o.weight * p.predict(&part);
            }
            let q = p.reader(o);
            let ue = DVector::from_column_slice(&u_exc[g.data.row_excitation[o.excitation]]);
            t[q].ger(o.weight, &r, &ue, 1.0);
            let vgc = v.transpose() * DVector::from_column_slice(readers[q].as_slice());
            for k in 0..nk {
                for m in 0..3 {
                    l_loc[(i, 3 * k + m)] = o.weight * ue[k] * vgc[m];
                }
            }
        }
        let mut point = DMatrix::<f64>::zeros(ns, 3 * nk);
        for (q, tq) in t.iter().enumerate() {
            for k in 0..nk {
                let col = tq.column(k);
                for (m, &gm) in readers[q].iter().enumerate() {
                    point.column_mut(3 * k + m).axpy(tau * gm, &col, 1.0);
                }
                for (m, &am) in a[q].iter().enumerate() {
                    global.column_mut(ng * k + m).axpy(am, &col, 1.0);
                }
            }
        }
        share += &point * point.transpose();
        let chol = u.clone().cholesky()?;
        let left = &l_loc - &jac * chol.solve(&(jac.transpose() * &l_loc));
        expected += left.norm_squared();
    }
    share += &global * global.transpose();
    Some((share, expected))
}

/// Runs LM on the joint problem from the current state; returns (iterations, converged, normal
/// equations at the end).
fn minimize(
    model: &dyn CoilField,
    excitations: &[Excitation],
    theta: &mut DVector<f64>,
    groups: &mut Vec<Group>,
    z: &DMatrix<f64>,
    prior: &DMatrix<f64>,
    params: &ScaleParams,
) -> Result<(usize, bool, Normal), Error> {
    let numerical = |what: &str| Error::Numerical(format!("coil scales: {what}"));
    let nm = normal(model, excitations, theta, groups, prior)
        .ok_or_else(|| numerical("non-finite residuals at the start"))?;
    let mut state = (theta.clone(), std::mem::take(groups), nm);
    let out = damped::minimize(
        &mut state,
        params.max_iterations,
        params.tolerance,
        |s| s.2.cost,
        |t: &(DVector<f64>, Vec<Group>, Normal)| t.2.cost,
        |s, lambda| {
            let (dt, dp) = step(&s.2, z, lambda)?;
            let nt = &s.0 + dt;
            let mut trial: Vec<Group> =
                s.1.iter()
                    .zip(moved(model, &s.1, &dp))
                    .map(|(g, state)| g.moved_to(state))
                    .collect();
            let tn = normal(model, excitations, &nt, &mut trial, prior)?;
            Some((nt, trial, tn))
        },
        |s, t| *s = t,
    );
    let nm;
    (*theta, *groups, nm) = state;
    // Leave the groups' tables at the final scales.
    for g in groups.iter_mut() {
        g.refresh(excitations, theta);
    }
    Ok((out.iterations, out.converged, nm))
}

/// Smallest relative size of a designed current's own prior (an exact DAC): 1 ppm, far below any
/// current's realisation, and keeping the prior's covariance invertible.
const MIN_CURRENT_PRIOR: f64 = 1e-6;

/// Largest: a current below its DAC's step may not be realised at all (s = 0), which no log-normal
/// prior describes; e^±1 is loose enough for any current the data can tell.
const MAX_CURRENT_PRIOR: f64 = 1.0;

/// The per-coil part of the designed currents' prior by default, relative to σ_p: a coil's own
/// drift (its copper's resistance against the others' in the same room) an order below the common
/// one.
const COIL_PRIOR_SHARE: f64 = 0.1;

/// Λ, the inverse of the prior's covariance P of θ (module doc, "The prior"), in the scales'
/// order `keys`; zero without a prior.
fn prior_precision(
    keys: &[Key],
    excitations: &[Excitation],
    params: &ScaleParams,
) -> Result<DMatrix<f64>, Error> {
    let ns = keys.len();
    let Some(sp) = params.prior else {
        return Ok(DMatrix::zeros(ns, ns));
    };
    let sc = params.coil_prior.unwrap_or(COIL_PRIOR_SHARE * sp);
    // The relative size of coil c's own part in designed excitation e (0 for a scale shared by the
    // session's designed excitations), if the designed currents' realisation is known.
    let own = |e: usize, c: usize| -> Option<f64> {
        if e == ALL {
            // Known if any designed excitation's realisation is (the single coils' say nothing of
            // the designed currents).
            let known = params.current_sd.iter().enumerate().any(|(f, x)| {
                x.is_finite() && excitations.get(f).is_some_and(|x| !x.is_single_coil())
            });
            return known.then_some(0.0);
        }
        match params.current_sd.get(e) {
            Some(&sd) if sd.is_finite() => Some(
                (sd / excitations[e].currents[c].abs()).clamp(MIN_CURRENT_PRIOR, MAX_CURRENT_PRIOR),
            ),
            _ => None,
        }
    };
    let mut cov = DMatrix::zeros(ns, ns);
    for (a, ka) in keys.iter().enumerate() {
        for (b, kb) in keys.iter().enumerate().skip(a) {
            let v = match (*ka, *kb) {
                // Structured: both of one session, their realisation known.
                (Key::Designed(s, e, c), Key::Designed(t, f, d))
                    if s == t && own(e, c).is_some() && own(f, d).is_some() =>
                {
                    let mut v = sp * sp;
                    if c == d {
                        v += sc * sc;
                        if e == f {
                            v += own(e, c).unwrap_or(0.0).powi(2);
                        }
                    }
                    v
                }
                // A single coil's drift since the mapping, and its drive's realisation where known
                // (its current is 1: σ_I is relative).
                (Key::Single(_, e), _) if a == b => {
                    sp * sp
                        + params
                            .current_sd
                            .get(e)
                            .filter(|x| x.is_finite())
                            .map_or(0.0, |&sd| {
                                sd.clamp(MIN_CURRENT_PRIOR, MAX_CURRENT_PRIOR).powi(2)
                            })
                }
                // Otherwise each scale on its own.
                _ if a == b => sp * sp,
                _ => 0.0,
            };
            cov[(a, b)] = v;
            cov[(b, a)] = v;
        }
    }
    let chol = cov.cholesky().ok_or_else(|| {
        Error::Numerical("coil scales: the prior's covariance is not positive definite".into())
    })?;
    Ok(chol.inverse())
}

/// Whether a channel's start calibration lets it take part in the scales' estimate: `ok`, or
/// `poor-fit` by the misfit test alone (its residual above what the noise and the models' errors
/// predict, as the scales themselves can make it) with a relative residual within
/// [`CalibrateParams::max_rel_residual`] and finite numbers; not a grossly broken channel.
fn takes_part(r: &ChannelResult, cp: &CalibrateParams) -> bool {
    let finite = r
        .position
        .iter()
        .chain(r.gain_vector.iter())
        .all(|v| v.is_finite());
    match r.status {
        Status::Ok => true,
        Status::PoorFit => finite && r.rel_residual <= cp.max_rel_residual,
        _ => false,
    }
}

/// Calibrates every channel with one scale per (single-coil excitation, session) estimated jointly
/// over the array (module doc). `sessions[i]` is the session of channel i's single-coil responses.
///
/// # Errors
/// - [`Error::Inconsistent`] when `sessions` does not match `channels`;
/// - [`Error::InvalidOption`] for a prior that is not positive and finite;
/// - [`Error::NotEnoughData`] when a session has fewer than two sensors whose start calibration is
///   `ok`, or no session has a single-coil response;
/// - [`Error::Unidentifiable`] when the channels cannot determine a session's scales;
/// - [`Error::Numerical`] if the fit fails.
pub fn calibrate_with_scales(
    model: &dyn CoilField,
    excitations: &[Excitation],
    channels: &[Channel],
    sessions: &[String],
    params: &ScaleParams,
) -> Result<ScaleCalibration, Error> {
    let inputs = Inputs {
        model,
        excitations,
        channels,
        sessions,
        params,
    };
    inputs.check()?;
    let start = calibrate(model, excitations, channels, &params.calibrate);
    let members = inputs.sensor_groups(&start);
    let set = inputs.scale_set(&members)?;
    let z = gauge_basis(&set.constraint());
    let mut groups = inputs.groups(&set, &members, &start);
    let fit = inputs.fit(&set, &z, &mut groups)?;
    let cov = inputs.covariance(&set, &z, &groups, &fit)?;
    let scales = set.coil_scales(model, excitations, &fit.theta, &cov.cov_theta);
    let mut results = inputs.recalibrate(&set, &groups, &fit.theta, start);
    add_scale_share(model, &groups, &cov.solved, &cov.cov_theta, &mut results);
    Ok(ScaleCalibration {
        results,
        scales,
        report: ScaleReport {
            sessions: set.reports,
            iterations: fit.iterations,
            converged: fit.converged,
            cost_start: fit.cost_start,
            cost_end: fit.nm.cost,
            residual_sd: fit.sigma,
            condition: cov.condition,
        },
    })
}

/// What the steps of [`calibrate_with_scales`] read: its inputs.
struct Inputs<'a> {
    model: &'a dyn CoilField,
    excitations: &'a [Excitation],
    channels: &'a [Channel],
    sessions: &'a [String],
    params: &'a ScaleParams,
}

/// The sessions of the channels that take part, and the scales to estimate ([`Inputs::scale_set`]).
struct ScaleSet {
    /// The sessions' names, in order of first appearance among the channels that take part.
    names: Vec<String>,
    /// Each session's index in `names`.
    session_index: HashMap<String, usize>,
    /// Per session, what took part in it.
    reports: Vec<SessionReport>,
    /// The scales θ_k, in order.
    keys: Vec<Key>,
    /// Each scale's index in `keys`.
    index: HashMap<Key, usize>,
}

/// The scales' covariance at the minimum ([`Inputs::covariance`]).
struct ScaleCovariance {
    /// Σ_θ.
    cov_theta: DMatrix<f64>,
    /// Per group, U_g⁻¹W_gᵀ and U_g⁻¹b_g at λ = 0 ([`reduce`]).
    solved: Vec<(DMatrix<f64>, DVector<f64>)>,
    /// The condition number of the equilibrated ZᵀSZ.
    condition: f64,
}

/// The joint fit's end ([`Inputs::fit`]).
struct ScaleFit {
    /// θ = log s.
    theta: DVector<f64>,
    /// LM iterations over both passes.
    iterations: usize,
    /// Whether the last pass converged.
    converged: bool,
    /// The normal equations at the end (the prior included).
    nm: Normal,
    /// The last pass's prior precision σ̂_p² Λ, and the σ̂_p it was weighted with.
    prior: DMatrix<f64>,
    pass_sigma: f64,
    /// σ̂ of the data alone at the end.
    sigma: f64,
    /// The cost at the start (all scales 1, without the prior).
    cost_start: f64,
    /// Whether every response has a known standard error.
    known_noise: bool,
    /// The residual's degrees of freedom, max(1, n − p).
    dof: usize,
}

impl Inputs<'_> {
    /// The options' and sessions' checks: one session per channel, no negative current sd, priors
    /// positive and finite.
    fn check(&self) -> Result<(), Error> {
        let (channels, sessions, params) = (self.channels, self.sessions, self.params);
        if sessions.len() != channels.len() {
            return Err(Error::Inconsistent(format!(
                "{} sessions for {} channels",
                sessions.len(),
                channels.len()
            )));
        }
        if let Some(x) = params.current_sd.iter().find(|x| **x < 0.0) {
            return Err(Error::InvalidOption(format!(
                "a designed current's standard deviation {x} is negative (give its size, or NaN for unknown)"
            )));
        }
        for p in params.prior.iter().chain(&params.coil_prior) {
            let p = *p;
            if !(p.is_finite() && p > 0.0) {
                return Err(Error::InvalidOption(format!(
                    "the scale prior {p} is not a positive relative size (e.g. 0.01 for 1 %)"
                )));
            }
        }
        Ok(())
    }

    /// The sensor groups (by sensor, or each channel alone without a joint fit) of the channels
    /// whose start calibration lets them take part ([`takes_part`]), in order of first appearance.
    fn sensor_groups(&self, start: &[ChannelResult]) -> Vec<Vec<usize>> {
        let (channels, cp) = (self.channels, &self.params.calibrate);
        let mut group_of: HashMap<&str, usize> = HashMap::new();
        let mut members: Vec<Vec<usize>> = Vec::new();
        for (i, r) in start.iter().enumerate() {
            if !takes_part(r, cp) {
                continue;
            }
            let key = if cp.joint {
                channels[i].sensor.as_str()
            } else {
                channels[i].name.as_str()
            };
            let g = *group_of.entry(key).or_insert_with(|| {
                members.push(Vec::new());
                members.len() - 1
            });
            members[g].push(i);
        }
        members
    }

    /// The sessions in order of first appearance among the channels that take part, what took
    /// part in each, and their scales ([`Key`]: a single coil's for each single-coil response, a
    /// designed current's per [`ScaleParams::designed`]); an error where no scale is a single
    /// coil's or a session has fewer than 2 sensors.
    fn scale_set(&self, members: &[Vec<usize>]) -> Result<ScaleSet, Error> {
        let (excitations, channels, params) = (self.excitations, self.channels, self.params);
        let taking_part: Vec<usize> = members.iter().flatten().copied().collect();
        let (part_session, names) = super::session_indices(
            &taking_part
                .iter()
                .map(|&i| self.sessions[i].as_str())
                .collect::<Vec<_>>(),
        );
        let session_index: HashMap<String, usize> = names
            .iter()
            .enumerate()
            .map(|(s, n)| (n.clone(), s))
            .collect();
        let session_of: HashMap<usize, usize> =
            taking_part.iter().copied().zip(part_session).collect();
        let mut reports: Vec<SessionReport> = names
            .iter()
            .map(|n| SessionReport {
                session: n.clone(),
                channels: 0,
                sensors: 0,
                gauge_fixed: true,
            })
            .collect();
        let mut scale_index: HashMap<Key, usize> = HashMap::new();
        let mut scale_key: Vec<Key> = Vec::new();
        for m in members {
            let mut seen = Vec::new();
            for &i in m {
                let s = session_of[&i];
                reports[s].channels += 1;
                if !seen.contains(&s) {
                    seen.push(s);
                    reports[s].sensors += 1;
                }
                for r in channels[i].responses.iter().filter(|r| r.value.is_finite()) {
                    let x = &excitations[r.excitation];
                    let keys: Vec<Key> = if x.is_single_coil() {
                        vec![Key::Single(s, r.excitation)]
                    } else if params.designed == DesignedScales::Held {
                        reports[s].gauge_fixed = false;
                        continue;
                    } else {
                        (0..x.currents.len())
                            .filter(|&c| x.currents[c] != 0.0)
                            .filter_map(|c| Key::designed(params.designed, s, r.excitation, c))
                            .collect()
                    };
                    for key in keys {
                        scale_index.entry(key).or_insert_with(|| {
                            scale_key.push(key);
                            scale_key.len() - 1
                        });
                    }
                }
            }
        }
        if !scale_key.iter().any(|k| matches!(k, Key::Single(..))) {
            return Err(Error::NotEnoughData(
                "no channel whose start calibration is ok (or poor-fit by the misfit test alone) has a single-coil \
                 response: there is no coil scale to estimate"
                    .into(),
            ));
        }
        if let Some(s) = reports.iter().find(|s| s.sensors < 2) {
            return Err(Error::NotEnoughData(format!(
                "session `{}` has {} sensor(s) with a usable start calibration ({} channels): its coil scales cannot be \
                 told from the sensors' own gains and positions; the scales need at least 2 sensors per session (many \
                 more for a useful estimate). Merge it with another session in channels.tsv's `session` column, or \
                 calibrate without coil scales",
                s.session, s.sensors, s.channels
            )));
        }
        // A session whose scales were all given no response cannot be: every session met above has one.
        Ok(ScaleSet {
            names,
            session_index,
            reports,
            keys: scale_key,
            index: scale_index,
        })
    }

    /// The sensor groups' data with their rows split by session ([`Group::new`]), at their start
    /// calibration, with its designed tilt where it fitted one.
    fn groups(
        &self,
        set: &ScaleSet,
        members: &[Vec<usize>],
        start: &[ChannelResult],
    ) -> Vec<Group> {
        let (model, excitations) = (self.model, self.excitations);
        members
            .iter()
            .map(|m| {
                let chans: Vec<&Channel> = m.iter().map(|&i| &self.channels[i]).collect();
                let ss: Vec<usize> = m
                    .iter()
                    .map(|&i| set.session_index[self.sessions[i].as_str()])
                    .collect();
                let mut g = Group::new(
                    model,
                    excitations,
                    &chans,
                    &ss,
                    RowScales {
                        index: &set.index,
                        designed: self.params.designed,
                    },
                    start[m[0]].position,
                    m.iter().map(|&i| start[i].gain_vector).collect(),
                );
                g.members = m.clone();
                g.take_tilt(
                    excitations,
                    &m.iter().map(|&i| &start[i]).collect::<Vec<_>>(),
                );
                g
            })
            .collect()
    }

    /// The joint fit (module doc, "The estimate"): pass 1 with the prior weighted by σ̂ from the
    /// start (all scales 1), pass 2 (with a prior) by σ̂ of pass 1's end, σ̂ = √(ρᵀρ/(n − p)) of
    /// the data alone (at least 1 for known standard errors).
    fn fit(
        &self,
        set: &ScaleSet,
        z: &DMatrix<f64>,
        groups: &mut Vec<Group>,
    ) -> Result<ScaleFit, Error> {
        let (model, excitations, params) = (self.model, self.excitations, self.params);
        let ns = set.keys.len();
        let known_noise = groups.iter().all(|g| g.data.known_noise);
        let n_obs: usize = groups.iter().map(|g| g.data.observations.len()).sum();
        let n_par: usize = groups
            .iter()
            .map(|g| 3 + 3 * g.gains.len() + 2 * g.tilts.len())
            .sum::<usize>()
            + z.ncols();
        let dof = n_obs.saturating_sub(n_par).max(1);
        let sigma_of = |rss: f64| {
            let s = (rss / dof as f64).sqrt();
            if known_noise {
                s.max(1.0)
            } else {
                s
            }
        };

        // Pass 1 without the prior's weight known: σ̂ from the start; pass 2 with σ̂ of pass 1's end.
        let mut theta = DVector::zeros(ns);
        let precision = prior_precision(&set.keys, excitations, params)?;
        let nm0 = normal(model, excitations, &theta, groups, &DMatrix::zeros(ns, ns)).ok_or_else(
            || Error::Numerical("coil scales: non-finite residuals at the start".into()),
        )?;
        let mut sigma = sigma_of(nm0.cost);
        let passes = if params.prior.is_some() { 2 } else { 1 };
        let mut iterations = 0;
        let mut last = None;
        let mut cost_start = f64::NAN;
        for pass in 0..passes {
            let prior = &precision * (sigma * sigma);
            let (it, conv, nm) =
                minimize(model, excitations, &mut theta, groups, z, &prior, params)?;
            if pass == 0 {
                cost_start = nm0.cost;
            }
            iterations += it;
            // σ̂ of the data alone.
            let prior_cost = theta.dot(&(&prior * &theta));
            let pass_sigma = sigma;
            sigma = sigma_of(nm.cost - prior_cost);
            last = Some((conv, nm, prior, pass_sigma));
        }
        let (converged, nm, prior, pass_sigma) = last.expect("at least one pass");
        Ok(ScaleFit {
            theta,
            iterations,
            converged,
            nm,
            prior,
            pass_sigma,
            sigma,
            cost_start,
            known_noise,
            dof,
        })
    }

    /// The scales' covariance at the minimum (module doc, "Uncertainty"): B = Z (ZᵀSZ)⁻¹ Zᵀ (S at
    /// λ = 0, prior included); Σ_θ = σ̂² B without a model error, else the sandwich B [k (ν RᵀR +
    /// Rᵀ Ω_m R) + σ̂_p⁴ Λ] B ([`model_error_share`]). Also U_g⁻¹W_gᵀ, U_g⁻¹b_g per group
    /// ([`reduce`]) and the condition of the equilibrated ZᵀSZ; an error, naming the sessions of
    /// its weakest direction, where ZᵀSZ is singular.
    fn covariance(
        &self,
        set: &ScaleSet,
        z: &DMatrix<f64>,
        groups: &[Group],
        fit: &ScaleFit,
    ) -> Result<ScaleCovariance, Error> {
        let (nm, theta, prior) = (&fit.nm, &fit.theta, &fit.prior);
        let ns = set.keys.len();
        // Uncertainty of the scales at λ = 0.
        let (s, _, solved) = reduce(nm, 0.0)
            .ok_or_else(|| Error::Numerical("coil scales: a sensor's block is singular".into()))?;
        let szz = z.transpose() * &s * z;
        let (d, ev, q) = equilibrated(&szz);
        let top = ev.max();
        let (imin, emin) = ev
            .iter()
            .copied()
            .enumerate()
            .fold(
                (0, f64::INFINITY),
                |a, (i, x)| if x < a.1 { (i, x) } else { a },
            );
        let condition = top / emin.max(f64::MIN_POSITIVE);
        if top.is_nan() || top <= 0.0 || emin <= self.params.rank_tolerance * top {
            // The sessions in the weakest direction.
            let dir = z * DVector::from_fn(d.len(), |i, _| q[(i, imin)] * d[i]);
            return Err(set.weak_sessions(&dir, condition));
        }
        let inv = {
            let lam = DMatrix::from_diagonal(&ev.map(|x| 1.0 / x));
            let e = &q * lam * q.transpose();
            DMatrix::from_fn(e.nrows(), e.ncols(), |i, j| e[(i, j)] * d[i] * d[j])
        };
        // B = Z (ZᵀSZ)⁻¹ Zᵀ; with the coil models' error, the sandwich (module doc, "Uncertainty").
        let bz = z * inv * z.transpose();
        let (model, excitations) = (self.model, self.excitations);
        let cov_theta = match model_error_share(model, excitations, groups, nm, &solved, ns) {
            Some((share, expected)) => {
                let (known_noise, dof) = (fit.known_noise, fit.dof);
                let rss = nm.cost - theta.dot(&(prior * theta));
                let nu = if known_noise { 1.0 } else { rss / dof as f64 };
                let k = if known_noise {
                    (rss / (dof as f64 + expected)).max(1.0)
                } else {
                    1.0
                };
                let mid =
                    ((&s - prior) * nu + share) * k + prior * (fit.pass_sigma * fit.pass_sigma);
                &bz * mid * &bz
            }
            None => bz * (fit.sigma * fit.sigma),
        };
        Ok(ScaleCovariance {
            cov_theta,
            solved,
            condition,
        })
    }

    /// The excitations with the estimated scales applied, appended to the given ones: per session,
    /// each single-coil excitation with a scale s (its terms times s, its currents 1 A) and each
    /// designed excitation whose currents have scales (i_ej s_ej), named `NAME@SESSION`; with the
    /// index of each (session, excitation)'s scaled one.
    fn scaled_excitations(
        &self,
        set: &ScaleSet,
        theta: &DVector<f64>,
    ) -> (Vec<Excitation>, HashMap<(usize, usize), usize>) {
        let (model, excitations, params) = (self.model, self.excitations, self.params);
        let scale_index = &set.index;
        let mut exc: Vec<Excitation> = excitations.to_vec();
        let mut scaled_index = HashMap::new();
        for (s, name) in set.names.iter().enumerate() {
            for (e, src) in excitations.iter().enumerate() {
                let scaled = if src.is_single_coil() {
                    let Some(&k) = scale_index.get(&Key::Single(s, e)) else {
                        continue;
                    };
                    let v = theta[k].exp();
                    Excitation {
                        name: format!("{}@{name}", src.name),
                        beta: src.beta.iter().map(|b| b * v).collect(),
                        // The currents stay 1 A: a single coil stays one (weighted by its kind), and
                        // the model error of s · coil is that of the coil within the scale's per cent.
                        currents: src.currents.clone(),
                    }
                } else {
                    let currents: Vec<f64> = src
                        .currents
                        .iter()
                        .enumerate()
                        .map(|(c, &i)| {
                            Key::designed(params.designed, s, e, c)
                                .and_then(|key| scale_index.get(&key))
                                .map_or(i, |&k| i * theta[k].exp())
                        })
                        .collect();
                    if currents == src.currents {
                        continue;
                    }
                    Excitation::from_currents(model, &format!("{}@{name}", src.name), &currents)
                };
                scaled_index.insert((s, e), exc.len());
                exc.push(scaled);
            }
        }
        (exc, scaled_index)
    }

    /// The channels' results: the ordinary calibration with the scaled excitations
    /// ([`Inputs::scaled_excitations`]), every channel with a finite `ok` or `poor-fit` start
    /// from the joint estimate (its session's scales applied; the others keep their start).
    fn recalibrate(
        &self,
        set: &ScaleSet,
        groups: &[Group],
        theta: &DVector<f64>,
        start: Vec<ChannelResult>,
    ) -> Vec<ChannelResult> {
        let (exc, scaled_index) = self.scaled_excitations(set, theta);
        let mut estimate: HashMap<usize, (Vec3, Vec3)> = HashMap::new();
        for g in groups {
            for (&i, gv) in g.members.iter().zip(&g.gains) {
                estimate.insert(i, (g.position, *gv));
            }
        }
        let mut redo = Vec::new();
        let mut chans = Vec::new();
        for (i, r) in start.iter().enumerate() {
            let finite = r
                .position
                .iter()
                .chain(r.gain_vector.iter())
                .all(|v| v.is_finite());
            if !(finite && matches!(r.status, Status::Ok | Status::PoorFit)) {
                continue;
            }
            let s = set.session_index.get(self.sessions[i].as_str()).copied();
            let mut c = self.channels[i].clone();
            for resp in c.responses.iter_mut() {
                if let Some(&j) = s.and_then(|s| scaled_index.get(&(s, resp.excitation))) {
                    resp.excitation = j;
                }
            }
            let (p, g) = estimate
                .get(&i)
                .copied()
                .unwrap_or((r.position, r.gain_vector));
            c.nominal = Some(Nominal {
                position: p,
                axis: g.normalize(),
            });
            redo.push(i);
            chans.push(c);
        }
        let mut cpn = self.params.calibrate.clone();
        cpn.prefer_nominal = true;
        let again = calibrate(self.model, &exc, &chans, &cpn);
        let mut results = start;
        for (&i, mut r) in redo.iter().zip(again) {
            // Started from the joint estimate, which started where the ordinary calibration did.
            r.start = results[i].start;
            results[i] = r;
        }
        results
    }
}

impl ScaleSet {
    /// Per scale, its set of the gauge's constraint (module doc, "The gauge"): a single coil's
    /// scale in a session whose gauge the constraint fixes, that session; else `None`.
    fn constraint(&self) -> Vec<Option<usize>> {
        self.keys
            .iter()
            .map(|k| match *k {
                Key::Single(s, _) if self.reports[s].gauge_fixed => Some(s),
                _ => None,
            })
            .collect()
    }

    /// The estimated scales s = exp θ with sd(s) = s √Σ_θ,kk.
    fn coil_scales(
        &self,
        model: &dyn CoilField,
        excitations: &[Excitation],
        theta: &DVector<f64>,
        cov_theta: &DMatrix<f64>,
    ) -> Vec<CoilScale> {
        self.keys
            .iter()
            .enumerate()
            .map(|(k, key)| {
                let v = theta[k].exp();
                let (coil, designed, excitation) = match *key {
                    Key::Single(_, e) => (
                        excitations[e].name.clone(),
                        false,
                        excitations[e].name.clone(),
                    ),
                    Key::Designed(_, e, c) => (
                        model.coils()[c].clone(),
                        true,
                        if e == ALL {
                            "designed".to_string()
                        } else {
                            excitations[e].name.clone()
                        },
                    ),
                };
                let s = key.session();
                CoilScale {
                    session: self.names[s].clone(),
                    coil,
                    designed,
                    excitation,
                    scale: v,
                    sd: v * cov_theta[(k, k)].max(0.0).sqrt(),
                    channels: self.reports[s].channels,
                }
            })
            .collect()
    }

    /// The refusal of scales the channels cannot determine: the sessions of the scales with more
    /// than a tenth of the largest component of the weakest direction `dir`.
    fn weak_sessions(&self, dir: &DVector<f64>, condition: f64) -> Error {
        let big = dir.amax();
        let mut weak: Vec<&str> = Vec::new();
        for (k, key) in self.keys.iter().enumerate() {
            let s = key.session();
            if dir[k].abs() > 0.1 * big && !weak.contains(&self.names[s].as_str()) {
                weak.push(&self.names[s]);
            }
        }
        Error::Unidentifiable(format!(
            "the channels cannot determine the coil scales of session(s) {} (condition of the reduced scale \
             block {condition:.1e}): their sensors do not see the coils' fields in enough different ways to tell a \
             coil's current from their gains and positions; add sensors to the session, give a prior on the scales, or \
             calibrate without coil scales",
            weak.join(", ")
        ))
    }
}

/// The scales' share of each group's covariance (module doc, "Uncertainty"): U_g⁻¹ W_gᵀ Σ_θ W_g
/// U_g⁻¹ in physical units, its sd added in quadrature to each member's.
fn add_scale_share(
    model: &dyn CoilField,
    groups: &[Group],
    solved: &[(DMatrix<f64>, DVector<f64>)],
    cov_theta: &DMatrix<f64>,
    results: &mut [ChannelResult],
) {
    for (g, (uinv_wt, _)) in groups.iter().zip(solved) {
        let p = g.problem(model);
        let units = p.units();
        let c = uinv_wt * cov_theta * uinv_wt.transpose();
        let c = DMatrix::from_fn(c.nrows(), c.ncols(), |a, b| c[(a, b)] * units[a] * units[b]);
        for (ci, &i) in g.members.iter().enumerate() {
            let r = &mut results[i];
            let (dp, da, dg) = fit::standard_deviations(&c, ci, &r.gain_vector);
            let add = |x: &mut f64, y: f64| *x = (*x * *x + y * y).sqrt();
            add(&mut r.sd_pos, dp);
            add(&mut r.sd_angle, da);
            add(&mut r.sd_gain, dg);
        }
    }
}

#[cfg(test)]
#[path = "scales_tilt_tests.rs"]
mod tilt_tests;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calibrate::fixtures::{
        model_channels, protocol_excitations, random_channels, synthetic_model,
    };
    use rand::Rng;

    /// All weighted residuals (each group's own problem, with its designed tilt if it has one),
    /// with the prior's rows last (also the tilt tests').
    pub(super) fn residuals(
        model: &dyn CoilField,
        exc: &[Excitation],
        theta: &DVector<f64>,
        groups: &mut [Group],
        prior: &DMatrix<f64>,
    ) -> DVector<f64> {
        let mut out = Vec::new();
        for g in groups.iter_mut() {
            g.refresh(exc, theta);
            out.extend(g.problem(model).residuals().unwrap().iter());
        }
        // θᵀ prior θ = ‖Lᵀθ‖², prior = L Lᵀ.
        let l = prior.clone().cholesky().unwrap().unpack();
        out.extend((l.transpose() * theta).iter());
        DVector::from_vec(out)
    }

    /// V (diagonal), b, U_g, b_g and W_g against JᵀJ and Jᵀρ with J by central differences of the
    /// residuals in the solver's parameters (θ, then each group's scaled parameters), and the cost.
    #[test]
    fn normal_equations_match_finite_differences() {
        let model = synthetic_model(5, 2, 61).unwrap();
        let exc = protocol_excitations(&model, 1e-6).unwrap();
        let truth = random_channels(6, 2, &model.origin, 0.07, 2.0, 62);
        let chans = model_channels(&model, &exc, &truth, 1e-9, 63);
        // Two sessions: sensors 1, 2 in 0 and sensor 3 in 1 (whose designed excitations are held).
        let session = [0usize, 0, 0, 0, 1, 1];
        // Scales: session 0's single coils and designed currents, session 1's single coils.
        let mut index = HashMap::new();
        for (e, x) in exc.iter().enumerate().filter(|(_, x)| x.is_single_coil()) {
            for sess in 0..2 {
                let n = index.len();
                index.insert(Key::Single(sess, e), n);
            }
            let c = x.single_coil().unwrap();
            let n = index.len();
            index.insert(Key::Designed(0, ALL, c), n);
        }
        let ns = index.len();
        let mk = || -> Vec<Group> {
            (0..3)
                .map(|s| {
                    let m = vec![2 * s, 2 * s + 1];
                    let cs: Vec<&Channel> = m.iter().map(|&i| &chans[i]).collect();
                    let ss: Vec<usize> = m.iter().map(|&i| session[i]).collect();
                    let mut g = Group::new(
                        &model,
                        &exc,
                        &cs,
                        &ss,
                        RowScales {
                            index: &index,
                            designed: DesignedScales::PerCoil,
                        },
                        // Off the truth, so that the residuals are not small.
                        truth[m[0]].position + Vec3::new(0.002, -0.001, 0.003),
                        m.iter()
                            .map(|&i| {
                                (truth[i].axis + Vec3::new(0.03, -0.02, 0.01)) * truth[i].gain
                            })
                            .collect(),
                    );
                    g.members = m;
                    g
                })
                .collect()
        };
        let theta = DVector::from_fn(ns, |k, _| 0.01 * ((k as f64) * 1.7).sin());
        // The structured prior (single-coil scales apart, the designed ones correlated), weighted.
        let mut keys = vec![Key::Single(0, 0); ns];
        for (k, &i) in &index {
            keys[i] = *k;
        }
        let pp = ScaleParams {
            coil_prior: Some(0.003),
            current_sd: vec![1e-7; exc.len()],
            ..Default::default()
        };
        let prior = prior_precision(&keys, &exc, &pp).unwrap() * 9e-4;
        assert!(
            prior[(
                index[&Key::Designed(0, ALL, 0)],
                index[&Key::Designed(0, ALL, 1)]
            )] != 0.0
        );
        let mut groups = mk();
        let nm = normal(&model, &exc, &theta, &mut groups, &prior).unwrap();
        let rho = residuals(&model, &exc, &theta, &mut mk(), &prior);
        assert!((rho.norm_squared() - nm.cost).abs() <= 1e-12 * nm.cost);
        let np = ns + 9 * 3;
        let h = 1e-6;
        let mut jac = DMatrix::zeros(rho.len(), np);
        for col in 0..np {
            let eval = |sign: f64| {
                let mut t = theta.clone();
                let mut dp = vec![DVector::zeros(9); 3];
                if col < ns {
                    t[col] += sign * h;
                } else {
                    dp[(col - ns) / 9][(col - ns) % 9] = sign * h;
                }
                let mut gs = mk();
                for g in gs.iter_mut() {
                    g.refresh(&exc, &theta);
                }
                let states = moved(&model, &gs, &dp);
                for (g, (p, gains, _)) in gs.iter_mut().zip(states) {
                    g.position = p;
                    g.gains = gains;
                }
                residuals(&model, &exc, &t, &mut gs, &prior)
            };
            jac.set_column(col, &((eval(1.0) - eval(-1.0)) / (2.0 * h)));
        }
        let jtj = jac.transpose() * &jac;
        let jtr = jac.transpose() * &rho;
        let (sj, sr) = (jtj.amax(), jtr.amax());
        let close = |a: f64, b: f64, s: f64| (a - b).abs() <= 1e-6 * s;
        for k in 0..ns {
            assert!(
                close(nm.b[k], jtr[k], sr),
                "b[{k}] {} vs {}",
                nm.b[k],
                jtr[k]
            );
            for l in 0..ns {
                assert!(close(nm.v[(k, l)], jtj[(k, l)], sj), "V[{k},{l}]");
            }
        }
        // The designed parts couple the designed scales: V is not diagonal.
        let k = index[&Key::Designed(0, ALL, 0)];
        let l = index[&Key::Designed(0, ALL, 1)];
        assert!(
            nm.v[(k, l)].abs() > 1e-6 * sj,
            "V[{k},{l}] = {}",
            nm.v[(k, l)]
        );
        for (g, (u, bg, w)) in nm.groups.iter().enumerate() {
            let off = ns + 9 * g;
            for a in 0..9 {
                assert!(close(bg[a], jtr[off + a], sr), "b_g[{g}][{a}]");
                for b in 0..9 {
                    assert!(close(u[(a, b)], jtj[(off + a, off + b)], sj), "U[{g}]");
                }
                for k in 0..ns {
                    assert!(close(w[(k, a)], jtj[(k, off + a)], sj), "W[{g}][{k},{a}]");
                }
            }
        }
    }

    /// The models' error share of the scales' covariance against Rᵀ Ω R formed densely: R = (I − H)J_θ
    /// with the groups' hat matrices H_g, Ω_ij = w_i w_j (u_i · u_j) g_iᵀ (W(r_a) G W(r_b)ᵀ + τ δ_ab I) g_j
    /// from the model error's definition (C ⊗ the coefficients' covariance G, and the point share τ
    /// within a group), and the expected residual share Σ_g tr(P_g Ω_gg P_g).
    #[test]
    fn model_error_share_is_the_dense_sandwich() {
        // 8 coils: a two-channel sensor's 9 parameters need more than 4 coil fields.
        let mut model = synthetic_model(8, 2, 71).unwrap();
        let exc = protocol_excitations(&model, 1e-6).unwrap();
        let truth = random_channels(6, 2, &model.origin, 0.07, 2.0, 72);
        let chans = model_channels(&model, &exc, &truth, 1e-9, 73);
        let nc = model.coils.len();
        let kk = model.terms();
        let mut r = crate::calibrate::fixtures::rng(74);
        let mut psd = |n: usize, size: f64| {
            let a = DMatrix::from_fn(n, n, |_, _| r.random_range(-1.0..1.0));
            (&a * a.transpose() + DMatrix::identity(n, n) * 0.1) * size
        };
        model.error = Some(crate::model::ModelError {
            covariance: psd(nc, 1e-18),
            gram_inverse: psd(kk, 1e6),
            cv_nrmse: Vec::new(),
            point_share: 0.1,
        });
        let mut index = HashMap::new();
        for (e, x) in exc.iter().enumerate() {
            if x.is_single_coil() {
                let n = index.len();
                index.insert(Key::Single(0, e), n);
            } else {
                for (c, &i) in x.currents.iter().enumerate() {
                    if i != 0.0 {
                        let n = index.len();
                        index.insert(Key::Designed(0, e, c), n);
                    }
                }
            }
        }
        let ns = index.len();
        let mut groups: Vec<Group> = (0..3)
            .map(|s| {
                let m = vec![2 * s, 2 * s + 1];
                let cs: Vec<&Channel> = m.iter().map(|&i| &chans[i]).collect();
                let mut g = Group::new(
                    &model,
                    &exc,
                    &cs,
                    &[0, 0],
                    RowScales {
                        index: &index,
                        designed: DesignedScales::PerExcitation,
                    },
                    truth[m[0]].position + Vec3::new(0.001, -0.002, 0.001),
                    m.iter().map(|&i| truth[i].axis * truth[i].gain).collect(),
                );
                g.members = m;
                g
            })
            .collect();
        let theta = DVector::from_fn(ns, |k, _| 0.005 * ((k as f64) * 0.9).cos());
        let nm = normal(&model, &exc, &theta, &mut groups, &DMatrix::zeros(ns, ns)).unwrap();
        let (_, _, solved) = reduce(&nm, 0.0).unwrap();
        let (share, expected) = model_error_share(&model, &exc, &groups, &nm, &solved, ns).unwrap();

        let err = model.error.as_ref().unwrap();
        let factor = fit::ModelErrorFactor::new(err);
        // Per observation: its group, its channel's gain, weight, u and row of R.
        type Row = (usize, Vec3, f64, DVector<f64>, DVector<f64>);
        let mut rows: Vec<Row> = Vec::new();
        let mut w_at = Vec::new();
        let mut trace = 0.0;
        for (gi, g) in groups.iter().enumerate() {
            let p = g.data.problem(&model, g.position, &g.gains);
            let jac = p.jacobian().unwrap();
            let n = g.data.observations.len();
            let mut jt = DMatrix::zeros(n, ns);
            for (i, o) in g.data.observations.iter().enumerate() {
                for (k, row) in g.scales_of(o) {
                    let part = Observation {
                        excitation: row,
                        ..*o
                    };
                    jt[(i, k)] -= o.weight * p.predict(&part);
                }
            }
            let hat = &jac * (jac.transpose() * &jac).try_inverse().unwrap() * jac.transpose();
            let proj = DMatrix::identity(n, n) - hat;
            let rg = &proj * &jt;
            let mut w = vec![Vec3::zeros(); kk];
            let mut j = vec![crate::Mat3::zeros(); kk];
            model.term_fields_and_jacobians(&g.position, &mut w, &mut j);
            let gamma = err.spatial_factor(&w);
            // Ω_gg and tr(P Ω_gg P).
            let mut omega = DMatrix::zeros(n, n);
            let obs = &g.data.observations;
            let u = |o: &Observation| {
                DVector::from_vec(
                    factor.project(&exc[g.data.row_excitation[o.excitation]].currents),
                )
            };
            for (a, oa) in obs.iter().enumerate() {
                for (b, ob) in obs.iter().enumerate() {
                    omega[(a, b)] = oa.weight
                        * ob.weight
                        * u(oa).dot(&u(ob))
                        * g.gains[oa.channel].dot(&(gamma * g.gains[ob.channel]));
                }
            }
            trace += (&proj * omega * &proj).trace();
            for (i, o) in obs.iter().enumerate() {
                rows.push((
                    gi,
                    g.gains[o.channel],
                    o.weight,
                    u(o),
                    rg.row(i).transpose(),
                ));
            }
            w_at.push(w);
        }
        let mut dense = DMatrix::zeros(ns, ns);
        for (ga, gva, wa, ua, ra) in &rows {
            for (gb, gvb, wb, ub, rb) in &rows {
                let wa_g = DVector::from_fn(kk, |k, _| w_at[*ga][k].dot(gva));
                let wb_g = DVector::from_fn(kk, |k, _| w_at[*gb][k].dot(gvb));
                let mut spatial = wa_g.dot(&(&err.gram_inverse * wb_g));
                if ga == gb {
                    spatial += err.point_share * gva.dot(gvb);
                }
                let om = wa * wb * ua.dot(ub) * spatial;
                dense += ra * rb.transpose() * om;
            }
        }
        let scale = dense.amax();
        assert!(scale > 0.0);
        assert!(
            (&share - &dense).amax() <= 1e-9 * scale,
            "share differs from the dense sandwich by {:e} of {scale:e}",
            (&share - &dense).amax()
        );
        assert!(
            (expected - trace).abs() <= 1e-9 * trace,
            "{expected} vs {trace}"
        );
    }

    /// Z spans exactly the directions that keep each gauge-fixed session's Σθ, orthonormally.
    #[test]
    fn gauge_basis_is_the_orthonormal_complement_of_the_session_sums() {
        let z = gauge_basis(&[Some(0), Some(0), None, None, None, Some(2), Some(2)]);
        assert_eq!(z.ncols(), 1 + 3 + 1);
        let ztz = z.transpose() * &z;
        assert!((ztz - DMatrix::identity(5, 5)).amax() < 1e-12);
        for (s, idx) in [(0, vec![0, 1]), (2, vec![5, 6])] {
            for c in 0..z.ncols() {
                let sum: f64 = idx.iter().map(|&k| z[(k, c)]).sum();
                assert!(sum.abs() < 1e-12, "session {s} column {c}: {sum}");
            }
        }
    }
}
