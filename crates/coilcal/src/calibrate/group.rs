//! One group's calibration ([`super`]'s module doc), step by step: [`screen`] the channels, then
//! for those that take part the identifiability ([`Group::identifiability`]), the start
//! ([`Group::start`]; without Eqs. 5–6 the rank at it, [`Group::rank_at_start`]), the plain fit
//! ([`Group::plain_fit`]), the final fit's choice ([`Group::choose_final_fit`]), the test of the
//! shared position against the channels fitted one by one ([`Group::shared_position`]), the designed
//! excitations' tilt ([`Group::fit_tilt`]), the uncertainty ([`Group::uncertainty`]) and the
//! judgement of each channel ([`Group::judge`]). A step that fails the group returns a
//! [`Failure`], which every channel of the group takes.

use levenberg_marquardt::LeastSquaresProblem;

use super::first_order::{self, LowOrder};
use super::fit::{self, GroupProblem, Observation, TiltSpec, Uncertainty};
use super::{channel_fault, choice, search, single_coil_channels};
use super::{
    CalibrateParams, Channel, ChannelResult, DesignedTilt, ErrorTerms, Excitation, FinalFit,
    FinalFitChoice, GroupData, Nominal, Response, Stage, Start, Status, TiltOutcome,
};
use crate::field::CoilField;
use crate::model::ModelError;
use crate::Vec3;

/// What every group's calibration reads, made once for all groups by [`super::calibrate`].
pub(super) struct Setup<'a> {
    model: &'a dyn CoilField,
    excitations: &'a [Excitation],
    params: &'a CalibrateParams,
    /// The l ≤ 2 part of a VSH model, which Eqs. 5–6 and their identifiability check need.
    low: Option<LowOrder>,
    /// The coarse search's grid, where some group may need it (a start without Eqs. 5–6, the
    /// global start): built when one first does.
    grid: Option<search::LazyGrid<'a>>,
    /// The coil models' own error, where the model states one.
    error_terms: Option<ErrorTerms<'a>>,
}

impl<'a> Setup<'a> {
    /// The setup of calibrating `excitations`' responses with `model` and `params`.
    pub fn new(
        model: &'a dyn CoilField,
        excitations: &'a [Excitation],
        params: &'a CalibrateParams,
    ) -> Self {
        // Eqs. 5-6 and the model error need a VSH model.
        let low = model.vsh().map(|m| LowOrder::new(m.reference_radius));
        // The search grid, once for all groups, where some group may need it (a start without
        // Eqs. 5-6, the global start).
        let grid = model
            .vsh()
            .is_none()
            .then(|| search::LazyGrid::new(model, &params.search));
        let error_terms = ErrorTerms::new(model, excitations);
        Setup {
            model,
            excitations,
            params,
            low,
            grid,
            error_terms,
        }
    }
}

/// Calibrates one group of channels sharing a position: a result per channel, in order.
pub(super) fn calibrate_group(setup: &Setup, channels: &[&Channel]) -> Vec<ChannelResult> {
    let (mut results, active) = screen(channels);
    if !active.is_empty() {
        let group = Group {
            setup,
            channels: active.iter().map(|&i| channels[i]).collect(),
        };
        let out = group.calibrate().unwrap_or_else(|f| group.fail(&f));
        for (&i, r) in active.iter().zip(out) {
            results[i] = Some(r);
        }
    }
    results
        .into_iter()
        .map(|r| r.expect("every channel has a status"))
        .collect()
}

/// Step 0, the screen: the indices of the channels that can take part, and the result of each
/// other one (excluded by the user, or with responses that cannot be calibrated,
/// [`channel_fault`]); `None` for those that take part.
fn screen(channels: &[&Channel]) -> (Vec<Option<ChannelResult>>, Vec<usize>) {
    let mut results: Vec<Option<ChannelResult>> = vec![None; channels.len()];
    let mut active = Vec::new();
    for (i, c) in channels.iter().enumerate() {
        let usable: Vec<&Response> = c.responses.iter().filter(|r| r.value.is_finite()).collect();
        let status = if c.excluded {
            Some((Status::Excluded, "marked bad in channels.tsv".to_string()))
        } else {
            channel_fault(&usable).map(|why| (Status::BadInput, why))
        };
        match status {
            Some((status, why)) => results[i] = Some(ChannelResult::failed(c, status, why)),
            None => active.push(i),
        }
    }
    (results, active)
}

/// Why a group cannot be calibrated: the status and message every channel of it takes.
#[derive(Clone, Debug, PartialEq)]
pub(super) struct Failure {
    status: Status,
    message: String,
}

impl Failure {
    fn new(status: Status, message: impl Into<String>) -> Self {
        Failure {
            status,
            message: message.into(),
        }
    }
}

/// What the steps of a group's calibration share: the [`Setup`] and the group's channels that take
/// part ([`screen`]).
pub(super) struct Group<'a> {
    setup: &'a Setup<'a>,
    channels: Vec<&'a Channel>,
}

/// Step 2's start: the shared position (m), a vector gain per channel (V/T), what they came from,
/// and further starts for the fit to try (a coarse search gives several).
#[derive(Clone, Debug)]
struct StartPoint {
    position: Vec3,
    gains: Vec<Vec3>,
    start: Start,
    more: Vec<(Vec3, Vec<Vec3>)>,
}

/// A fit of the group: its problem where the fit ended (or the start, for the first order only),
/// whether it converged, and the data it fitted.
struct Fitted<'d> {
    problem: GroupProblem<'d>,
    converged: bool,
    data: &'d GroupData,
}

/// What the judgement ([`Group::judge`]) reads: the final fit and what became of it.
struct Estimate<'d> {
    fit: Fitted<'d>,
    /// Whether every response of the group (not only those fitted) has a known standard error.
    known_noise: bool,
    /// The fit's covariance ([`Group::uncertainty`]; `None` for the first order only).
    unc: Option<Uncertainty>,
    /// The upper tail of the group's residual test against its model's stated coil errors (NaN
    /// where it is not made).
    group_p: f64,
    start: Start,
    tilt: TiltOutcome,
    final_fit: FinalFitChoice,
    /// Whether the group's channels share a position ([`Group::shared_position`]; `None` where
    /// it is not tested).
    shared: Option<SharedPosition>,
}

/// The test of a group's shared position ([`Group::shared_position`]): how much its residual
/// falls when its channels are fitted one by one, against what the noise and the models' error
/// predict.
#[derive(Clone, Copy, Debug)]
struct SharedPosition {
    /// The drop of the weighted residual sum of squares, RSS_joint − RSS_separate.
    drop: f64,
    /// The drop over its expectation (about 1 where the channels share a position).
    ratio: f64,
    /// The upper tail of the drop's law, scaled by [`CalibrateParams::misfit_allowance`].
    p_value: f64,
}

/// A channel's residual as the judgement weighs it ([`Group::status`]).
struct ChannelResidual {
    /// ‖y − ŷ‖ / ‖y‖ over the fitted responses.
    relative: f64,
    /// Its weighted residual sum of squares over its prediction (NaN where not judged by it).
    misfit: f64,
    /// The largest relative residual accepted (∞ where the misfit judges).
    max_relative: f64,
}

/// The weighted residual sum of squares ρᵀρ of `p` (∞ where the residuals cannot be computed): of
/// several fits, the one that ends lowest.
fn cost(p: &GroupProblem) -> f64 {
    p.residuals().map_or(f64::INFINITY, |r| r.norm_squared())
}

impl<'a> Group<'a> {
    /// Steps 1–3 and the judgement, or the failure of the step that stopped the group.
    fn calibrate(&self) -> Result<Vec<ChannelResult>, Failure> {
        let Setup { model, params, .. } = self.setup;
        self.identifiability()?;
        let (data, final_fit) = self.data();
        let start = self.start(&data)?;
        self.rank_at_start(&data, &start)?;
        let known_noise = data.known_noise;
        if params.stage == Stage::FirstOrder {
            // Just evaluate the start.
            let fit = Fitted {
                problem: data.problem(*model, start.position, &start.gains),
                converged: true,
                data: &data,
            };
            return Ok(self.judge(&Estimate {
                fit,
                known_noise,
                unc: None,
                group_p: f64::NAN,
                start: start.start,
                tilt: TiltOutcome::NotAsked,
                final_fit,
                shared: None,
            }));
        }
        let plain = self.plain_fit(&data, &start);
        // The single coils' data where [`FinalFit::Auto`] may choose them.
        let single: Option<GroupData>;
        let (fit, final_fit) = match (params.final_fit, params.designed_tilt) {
            (FinalFit::Auto, DesignedTilt::Off) => {
                single = self.single_coil_data();
                self.choose_final_fit(plain, single.as_ref(), &start)
            }
            // The tilt reads the designed responses along their own session's axis, which is
            // what the test would find wanting; asked for, it gets every response to read.
            (FinalFit::Auto, _) => (
                plain,
                FinalFitChoice::AllResponses {
                    reason: "a tilt of the designed responses was asked for, which needs \
                             them in the fit: the sessions were not compared"
                        .into(),
                    p_value: f64::NAN,
                },
            ),
            _ => (plain, final_fit),
        };
        // Before the tilt: whether the channels share a position is a question of the plain fit.
        let shared = self.shared_position(&fit);
        let spec: TiltSpec;
        let (fit, tilt) = match self.tilt_spec(&fit) {
            None => (fit, TiltOutcome::NotAsked),
            Some(Err(reason)) => (
                fit,
                TiltOutcome::NotFitted {
                    reason,
                    p_value: f64::NAN,
                },
            ),
            Some(Ok(s)) => {
                spec = s;
                self.fit_tilt(fit, &spec)
            }
        };
        let (unc, group_p) = self.uncertainty(&fit, known_noise);
        Ok(self.judge(&Estimate {
            fit,
            known_noise,
            unc,
            group_p,
            start: start.start,
            tilt,
            final_fit,
            shared,
        }))
    }

    /// Every channel of the group failed by `failure`.
    fn fail(&self, failure: &Failure) -> Vec<ChannelResult> {
        self.channels
            .iter()
            .map(|c| ChannelResult::failed(c, failure.status, failure.message.clone()))
            .collect()
    }

    /// The vector gains **g**_c of `p` (V/T), one per channel.
    fn gains(&self, p: &GroupProblem) -> Vec<Vec3> {
        (0..self.channels.len()).map(|c| p.gain(c)).collect()
    }

    /// Step 1, the identifiability, per channel over its own excitations (where the model has
    /// Eqs. 5–6; without them it is the rank at the start, [`Group::rank_at_start`]): their terms
    /// must span the homogeneous fields and enough gradients ([`first_order::identifiability`]),
    /// else the group is `unidentifiable`, with the missing components named.
    fn identifiability(&self) -> Result<(), Failure> {
        let Some(low) = &self.setup.low else {
            return Ok(());
        };
        for c in &self.channels {
            let betas: Vec<&[f64]> = c
                .responses
                .iter()
                .filter(|r| r.value.is_finite())
                .map(|r| self.setup.excitations[r.excitation].beta.as_slice())
                .collect();
            let g = c.nominal.map(|n| n.axis);
            first_order::identifiability(low, &betas, g)
                .map_err(|why| Failure::new(Status::Unidentifiable, why))?;
        }
        Ok(())
    }

    /// The data of the fit ([`GroupData`]) and the final fit's choice as asked: with
    /// [`FinalFit::SingleCoils`] the single-coil responses only, where they can determine the
    /// group's parameters ([`single_coil_channels`]), else every response. ([`FinalFit::Auto`]
    /// may switch to the single coils after the plain fit, [`Group::choose_final_fit`].)
    fn data(&self) -> (GroupData, FinalFitChoice) {
        let Setup {
            excitations,
            params,
            ..
        } = self.setup;
        let single_only: Option<Vec<Channel>> = (params.final_fit == FinalFit::SingleCoils
            && params.stage == Stage::Full)
            .then(|| single_coil_channels(excitations, &self.channels))
            .flatten();
        let data = match &single_only {
            Some(chans) => GroupData::new(excitations, &chans.iter().collect::<Vec<_>>()),
            None => GroupData::new(excitations, &self.channels),
        };
        let final_fit = match (params.stage, params.final_fit, single_only.is_some()) {
            (Stage::FirstOrder, ..) => FinalFitChoice::NotAsked,
            (_, FinalFit::SingleCoils, true) => FinalFitChoice::SingleCoils {
                reason: "asked for".into(),
                p_value: f64::NAN,
            },
            (_, FinalFit::SingleCoils, false) => FinalFitChoice::AllResponses {
                reason: "the single-coil responses alone cannot determine the group's parameters"
                    .into(),
                p_value: f64::NAN,
            },
            (_, FinalFit::AllResponses, _) => FinalFitChoice::AllResponses {
                reason: "asked for".into(),
                p_value: f64::NAN,
            },
            (_, FinalFit::Auto, _) => FinalFitChoice::AllResponses {
                reason: "the sessions were not compared".into(),
                p_value: f64::NAN,
            },
        };
        (data, final_fit)
    }

    /// The group's channels' single-coil responses as data ([`single_coil_channels`]), `None`
    /// where they cannot determine the group's parameters.
    fn single_coil_data(&self) -> Option<GroupData> {
        let excitations = self.setup.excitations;
        single_coil_channels(excitations, &self.channels)
            .map(|chans| GroupData::new(excitations, &chans.iter().collect::<Vec<_>>()))
    }

    /// The closed-form first-order estimate (Eqs. 5–6, [`first_order::estimate`]) on each
    /// channel's finite responses, where the model has them and the nominal geometry is not
    /// preferred ([`CalibrateParams::prefer_nominal`], with every channel's given).
    fn first_order(&self) -> Option<first_order::FirstOrder> {
        let Setup {
            model,
            excitations,
            params,
            ..
        } = self.setup;
        let readings: Vec<Vec<(&[f64], f64)>> = self
            .channels
            .iter()
            .map(|c| {
                c.responses
                    .iter()
                    .filter(|r| r.value.is_finite())
                    .map(|r| (excitations[r.excitation].beta.as_slice(), r.value))
                    .collect()
            })
            .collect();
        let all_nominal = self.channels.iter().all(|c| c.nominal.is_some());
        match &self.setup.low {
            Some(low) if !(params.prefer_nominal && all_nominal) => {
                first_order::estimate(low, &model.centre(), &params.first_order, &readings)
            }
            _ => None,
        }
    }

    /// Step 2, the start: the first-order estimate ([`Group::first_order`]); else the nominal
    /// geometry, every channel's (the mean position, each gain along its axis fitted linearly,
    /// [`nominal_gain`]); else, for a model without Eqs. 5–6, the best points of the coarse search
    /// over its region ([`search::starts`]); else `no-start`.
    fn start(&self, data: &GroupData) -> Result<StartPoint, Failure> {
        let Setup {
            model,
            excitations,
            params,
            ..
        } = self.setup;
        let point = |position, gains, start| StartPoint {
            position,
            gains,
            start,
            more: Vec::new(),
        };
        if let Some(f) = self.first_order() {
            let start = if f.virtual_excitations {
                Start::VirtualFirstOrder
            } else {
                Start::FirstOrder
            };
            return Ok(point(f.position, f.gains, start));
        }
        let nominal: Option<Vec<Nominal>> = self.channels.iter().map(|c| c.nominal).collect();
        if let Some(n) = nominal {
            let position = n.iter().map(|n| n.position).sum::<Vec3>() / n.len() as f64;
            let gains = self
                .channels
                .iter()
                .zip(&n)
                .map(|(c, n)| nominal_gain(*model, excitations, c, n))
                .collect();
            return Ok(point(position, gains, Start::Nominal));
        }
        let Some(grid) = &self.setup.grid else {
            return Err(Failure::new(
                Status::NoStart,
                "no first-order estimate (the excitations lack homogeneous and gradient fields \
                 pure enough for Eqs. 5-6) and no nominal geometry in channels.tsv to start from; \
                 record the vsh_l1_*/vsh_l2_* excitations of `coilcal currents`, or give x y z nx ny nz",
            ));
        };
        let mut starts =
            search::starts(grid.get(), data, self.channels.len(), params.search.starts);
        if starts.is_empty() {
            return Err(Failure::new(
                Status::NoStart,
                "the coarse search over the model's region found no point where the responses can be fitted",
            ));
        }
        let (position, gains) = starts.remove(0);
        Ok(StartPoint {
            more: starts,
            ..point(position, gains, Start::Search)
        })
    }

    /// The identifiability without Eqs. 5–6: the fit's Jacobian at the start must have full rank
    /// (3 + 3 per channel), else the group is `unidentifiable`.
    fn rank_at_start(&self, data: &GroupData, start: &StartPoint) -> Result<(), Failure> {
        if self.setup.low.is_some() {
            return Ok(());
        }
        let model = self.setup.model;
        let (rank, p) = data.problem(model, start.position, &start.gains).rank();
        if rank < p {
            return Err(Failure::new(
                Status::Unidentifiable,
                format!(
                    "the excitations cannot determine every parameter with this {}: the fit's Jacobian at the start \
                     has rank {rank} of {p}; record more coils, or coils whose fields differ more at the sensor",
                    model.kind().as_str()
                ),
            ));
        }
        Ok(())
    }

    /// Step 3, the plain fit: Levenberg–Marquardt on Eq. 2 over `data` from the start, and from
    /// each further start, the converged fit of the lowest cost ρᵀρ kept. The global start
    /// ([`search`]): where a fit from the nominal geometry fails its residual test, or no test can
    /// be made, from the coarse search's starts too.
    fn plain_fit<'d>(&self, data: &'d GroupData, start: &StartPoint) -> Fitted<'d>
    where
        'a: 'd,
    {
        let Setup {
            model,
            params,
            error_terms,
            ..
        } = self.setup;
        let problem = data.problem(*model, start.position, &start.gains);
        let (mut p, mut converged, _) = fit::minimize(problem, &params.lm);
        let mut global = Vec::new();
        if let (Start::Nominal, Some(grid)) = (start.start, &self.setup.grid) {
            let at = error_terms.as_ref().map(|t| t.at(*model, &p.position()));
            let pv = residual_p_value(&p, data, at.as_ref(), params);
            if !(converged && data.known_noise && pv >= params.residual_test_p) {
                global =
                    search::starts(grid.get(), data, self.channels.len(), params.search.starts);
            }
        }
        // A start from the search has its further starts, one from the nominal geometry the
        // global ones: never both.
        for (position, gains) in start.more.iter().chain(&global) {
            let (q, c, _) = fit::minimize(data.problem(*model, *position, gains), &params.lm);
            if c && cost(&q) < cost(&p) {
                (p, converged) = (q, c);
            }
        }
        Fitted {
            problem: p,
            converged,
            data,
        }
    }

    /// The final fit's choice with [`FinalFit::Auto`] ([`choice`]'s module doc): the group's
    /// single-coil responses (`single`) fitted alone, from the fit of every response (`all`)
    /// where it converged, else from the start; then the chi-square test of whether the designed
    /// responses are what that fit predicts ([`choice::designed_against_single`]). The single
    /// coils' fit where the test's upper tail is below [`CalibrateParams::tilt_test_p`] (the
    /// sessions disagree) or only it converged; else the fit of every response.
    fn choose_final_fit<'d>(
        &self,
        all: Fitted<'d>,
        single: Option<&'d GroupData>,
        start: &StartPoint,
    ) -> (Fitted<'d>, FinalFitChoice)
    where
        'a: 'd,
    {
        let Setup {
            model,
            excitations,
            params,
            error_terms,
            ..
        } = self.setup;
        let Some(single_data) = single else {
            let reason = "the sessions cannot be compared: the single-coil responses alone cannot \
                          determine the group's parameters";
            let choice = FinalFitChoice::AllResponses {
                reason: reason.into(),
                p_value: f64::NAN,
            };
            return (all, choice);
        };
        // From the fit of every response where it converged, else from the start.
        let (from, g): (Vec3, Vec<Vec3>) = if all.converged {
            (all.problem.position(), self.gains(&all.problem))
        } else {
            (start.position, start.gains.clone())
        };
        let (q, cq, _) = fit::minimize(single_data.problem(*model, from, &g), &params.lm);
        let cq = cq && cost(&q).is_finite();
        let at = error_terms.as_ref().map(|t| t.at(*model, &q.position()));
        let test = if cq {
            choice::designed_against_single(
                *model,
                excitations,
                all.data,
                &q,
                single_data.observations.len(),
                at.as_ref().map(|(e, u)| (*e, u.as_ref())),
            )
        } else {
            Err("the fit of the single coils alone did not converge".into())
        };
        let all_converged = all.converged;
        let single = |reason: String, p_value: f64| {
            let fit = Fitted {
                problem: q,
                converged: true,
                data: single_data,
            };
            (fit, FinalFitChoice::SingleCoils { reason, p_value })
        };
        match test {
            Ok((p_value, stat, own)) if p_value < params.tilt_test_p => single(
                format!(
                    "the sessions disagree: the designed responses are not what the single \
                     coils predict (chi2/n = {stat:.2}, p = {p_value:.2e}, below {:.0e}; the \
                     single coils' own residual {own:.2} x its prediction)",
                    params.tilt_test_p
                ),
                p_value,
            ),
            test if !all_converged && cq => {
                let p_value = test.as_ref().map_or(f64::NAN, |t| t.0);
                single(
                    "the fit of every response did not converge; the single coils' fit did".into(),
                    p_value,
                )
            }
            Err(why) => (
                all,
                FinalFitChoice::AllResponses {
                    reason: format!("the sessions cannot be compared: {why}"),
                    p_value: f64::NAN,
                },
            ),
            Ok((p_value, stat, own)) => (
                all,
                FinalFitChoice::AllResponses {
                    reason: format!(
                        "the sessions agree: the designed responses are what the single coils \
                         predict (chi2/n = {stat:.2}, p = {p_value:.2e}; the single coils' own \
                         residual {own:.2} x its prediction)"
                    ),
                    p_value,
                },
            ),
        }
    }

    /// The designed excitations' tilt where one is asked for ([`CalibrateParams::designed_tilt`]):
    /// its rows and directions at `fit`'s minimum, tangents ⊥ its gains ([`GroupData::tilt_spec`]),
    /// or why it cannot be fitted; `None` where none is asked for.
    fn tilt_spec(&self, fit: &Fitted) -> Option<Result<TiltSpec, String>> {
        let Setup {
            model,
            excitations,
            params,
            ..
        } = self.setup;
        let g = self.gains(&fit.problem);
        (params.designed_tilt != DesignedTilt::Off).then(|| {
            fit.data.tilt_spec(
                *model,
                excitations,
                fit.problem.position(),
                &g,
                params.tilt_gain,
            )
        })
    }

    /// The tilted fit ([`fit`]'s module doc), from the plain one's minimum with zero tilts, and
    /// whether it is kept: where it converged and, with [`DesignedTilt::Auto`], where the F-test
    /// of its residual reduction ([`tilt_test`], the module doc's F = ((RSS₀ − RSS₁)/kC) /
    /// (RSS₁/(n − p₁))) has an upper tail below [`CalibrateParams::tilt_test_p`]. The outcome's
    /// tilts are filled in per channel by the judgement.
    fn fit_tilt<'d>(&self, plain: Fitted<'d>, spec: &'d TiltSpec) -> (Fitted<'d>, TiltOutcome)
    where
        'a: 'd,
    {
        let Setup { model, params, .. } = self.setup;
        let n_ch = self.channels.len();
        let g = self.gains(&plain.problem);
        let start = GroupProblem::with_tilt(
            *model,
            &plain.data.table,
            &plain.data.observations,
            plain.problem.position(),
            &g,
            spec,
            &vec![Vec3::zeros(); n_ch],
        );
        let (q, cq, _) = fit::minimize(start, &params.lm);
        let p_value = tilt_test(
            cost(&plain.problem),
            cost(&q),
            plain.data.observations.len(),
            n_ch,
            spec.per_channel(),
        );
        let reason = if !cq || !cost(&q).is_finite() {
            Some("the fit with the tilt did not converge".to_string())
        } else if params.designed_tilt == DesignedTilt::Auto
            && (p_value.is_nan() || p_value >= params.tilt_test_p)
        {
            Some(format!(
                "the tilt does not reduce the residual significantly (F-test p = {p_value:.2e}, at most {:.0e} taken)",
                params.tilt_test_p
            ))
        } else {
            None
        };
        match reason {
            Some(reason) => (plain, TiltOutcome::NotFitted { reason, p_value }),
            None => {
                let fit = Fitted {
                    problem: q,
                    converged: cq,
                    data: plain.data,
                };
                let outcome = TiltOutcome::Fitted {
                    tilt: Vec3::zeros(),
                    basis: [Vec3::zeros(); 2],
                    gain: false,
                    p_value,
                };
                (fit, outcome)
            }
        }
    }

    /// The covariance of the final fit ([`GroupProblem::uncertainty`]: the residual-scaled or,
    /// with `known_noise`, the noise's, with the model error's share of each fitted row,
    /// [`ErrorTerms::at`]), and for a model that states its coils' errors with known noise the
    /// upper tail of the group's residual test ([`residual_p_value`]; NaN where it is not made).
    fn uncertainty(&self, fit: &Fitted, known_noise: bool) -> (Option<Uncertainty>, f64) {
        let Setup {
            model,
            params,
            error_terms,
            ..
        } = self.setup;
        // The table's rows in order, with their excitations' shares of the model error.
        let at = error_terms
            .as_ref()
            .map(|t| t.at(*model, &fit.problem.position()));
        let u_rows = at
            .as_ref()
            .map(|(err, u)| (*err, table_shares(fit.data, u)));
        let term = u_rows.as_ref().map(|(err, u)| (*err, u.as_slice()));
        let unc = fit
            .problem
            .uncertainty(known_noise, term, self.channels.len());
        let group_p = if known_noise && model.coil_errors().is_some() {
            residual_p_value(&fit.problem, fit.data, at.as_ref(), params)
        } else {
            f64::NAN
        };
        (unc, group_p)
    }

    /// Whether the group's channels share a position, from `fit` (a plain fit of every channel at
    /// one position; `None` where the test cannot be made: one channel, a fit that did not
    /// converge, a tilted one, separate fits without a degree of freedom or that the data cannot
    /// determine). Each channel is fitted on its own from the joint estimate, over the same
    /// responses, and the drop of the weighted residual sum of squares, D = RSS_joint −
    /// RSS_separate, is tested as the group's residual is ([`fit::ResidualTest`], the law scaled by
    /// [`CalibrateParams::misfit_allowance`]): to first order at the joint estimate
    /// D = ρᵀ Q ρ with Q = H_s − H_j, the difference of the two fits' hat matrices (the joint fit is
    /// the separate one with every position equal, so Q is a projection of rank 3(C − 1)), whence
    /// E(D) = tr(Q Ω) and Var(D) = 2 tr(Q Ω Q Ω) with Ω = σ² I + Ω_m the covariance of ρ: σ² = 1 with
    /// known noise, else the separate fits' RSS_separate / (n − 6C) (the residual-scaled noise of the
    /// uncertainty, [`GroupProblem::uncertainty`]), and Ω_m the coil models' error
    /// ([`ErrorTerms::at`]). Channels of two sensors given one name fail it: no position explains
    /// both.
    fn shared_position(&self, fit: &Fitted) -> Option<SharedPosition> {
        let Setup {
            model,
            params,
            error_terms,
            ..
        } = self.setup;
        let (data, joint) = (fit.data, &fit.problem);
        let obs = &data.observations;
        let nc = self.channels.len();
        let (n, ps) = (obs.len(), 6 * nc);
        if nc < 2 || !fit.converged || n <= ps || joint.tilt_spec().is_some() {
            return None;
        }
        let position = joint.position();
        // Each channel on its own, from the joint estimate (LM never ends above its start).
        let mut rss_separate = 0.0;
        for c in 0..nc {
            let own: Vec<Observation> = obs
                .iter()
                .filter(|o| o.channel == c)
                .map(|o| Observation { channel: 0, ..*o })
                .collect();
            let start = GroupProblem::new(*model, &data.table, &own, position, &[joint.gain(c)]);
            let at_start = cost(&start);
            let (q, _, _) = fit::minimize(start, &params.lm);
            rss_separate += cost(&q).min(at_start);
        }
        let rss_joint = cost(joint);
        if !(rss_joint.is_finite() && rss_separate.is_finite()) {
            return None;
        }
        // The separate fits' Jacobian at the joint estimate: channel c's rows read its own
        // position (the joint one's position columns) and its own gain.
        let jj = joint.jacobian()?;
        let js = nalgebra::DMatrix::from_fn(n, ps, |i, k| {
            let c = obs[i].channel;
            match (k / 6 == c, k % 6) {
                (false, _) => 0.0,
                (true, a) if a < 3 => jj[(i, a)],
                (true, a) => jj[(i, 3 + 3 * c + a - 3)],
            }
        });
        let hs = hat(&js)?;
        let q = &hs - hat(&jj)?;
        let noise = if data.known_noise {
            1.0
        } else {
            rss_separate / (n - ps) as f64
        };
        let mut omega = nalgebra::DMatrix::identity(n, n) * noise;
        if let Some(terms) = error_terms {
            let (err, u) = terms.at(*model, &position);
            omega += joint.model_error_covariance(err, &table_shares(data, &u));
        }
        let qo = &q * &omega;
        // As the uncertainty's inflation: never less than the separate fits' own misfit supports
        // (errors that neither noise nor the models' error accounts for, which the separate fits
        // leave as the joint one does).
        let expected_separate = (&omega - &hs * &omega).trace();
        let inflation = (rss_separate / expected_separate).max(1.0);
        let test = fit::ResidualTest {
            chi2: (rss_joint - rss_separate).max(0.0),
            dof: 3 * (nc - 1),
            mean: qo.trace(),
            variance: 2.0 * (&qo * &qo).trace(),
        };
        Some(SharedPosition {
            drop: test.chi2,
            ratio: test.misfit() / inflation,
            p_value: test.p_value_scaled(params.misfit_allowance * inflation),
        })
    }

    /// The judgement: each channel's result from the estimate ([`Group::judge_channel`]).
    fn judge(&self, est: &Estimate) -> Vec<ChannelResult> {
        (0..self.channels.len())
            .map(|c| self.judge_channel(est, c))
            .collect()
    }

    /// Channel `c`'s result: its gain, its sd from the covariance
    /// ([`fit::standard_deviations`]), its relative residual ‖y − ŷ‖/‖y‖ over the fitted
    /// responses, its misfit (weighted residual sum of squares over its prediction, where that
    /// judges it), its status ([`Group::status`]), and its tilt.
    fn judge_channel(&self, est: &Estimate, c: usize) -> ChannelResult {
        let Setup {
            model,
            params,
            error_terms,
            ..
        } = self.setup;
        let problem = &est.fit.problem;
        let cov = est.unc.as_ref().map(|u| &u.covariance);
        let position = problem.position();
        let g = problem.gain(c);
        let (mut num, mut den) = (0.0, 0.0);
        for o in est.fit.data.observations.iter().filter(|o| o.channel == c) {
            num += (o.y - problem.predict(o)).powi(2);
            den += o.y * o.y;
        }
        let (sd_pos, sd_angle, sd_gain) = match cov {
            Some(cov) => fit::standard_deviations(cov, c, &g),
            None => (f64::NAN, f64::NAN, f64::NAN),
        };
        let finite = position.iter().chain(g.iter()).all(|v| v.is_finite());
        let rel_residual = (num / den).sqrt();
        // The residual against its prediction is a test only where the prediction stands on its own:
        // known noise and a model with an error estimate. Without known noise the noise level is fitted
        // to the same residual, so only the relative residual can judge the fit.
        // A model that states its coils' errors (a geometric one) claims to be exact to within them:
        // it is judged against them and the noise even where they are all zero.
        let states_errors = error_terms.is_some() || model.coil_errors().is_some();
        let judged_by_misfit = est.known_noise && states_errors && params.stage == Stage::Full;
        let misfit = est
            .unc
            .as_ref()
            .filter(|_| judged_by_misfit)
            .map_or(f64::NAN, |u| u.misfit(c));
        let max_rel = match params.stage {
            Stage::Full if judged_by_misfit => f64::INFINITY,
            Stage::Full => params.max_rel_residual,
            Stage::FirstOrder => params.max_rel_residual_first_order,
        };
        let residual = ChannelResidual {
            relative: rel_residual,
            misfit,
            max_relative: max_rel,
        };
        let (status, message) = self.status(est, finite, &residual);
        let channel = self.channels[c];
        ChannelResult {
            channel: channel.name.clone(),
            sensor: channel.sensor.clone(),
            position,
            gain_vector: g,
            sd_pos,
            sd_angle,
            sd_gain,
            rel_residual,
            misfit,
            status,
            message,
            start: est.start,
            tilt: match (&est.tilt, problem.tilt_spec()) {
                (TiltOutcome::Fitted { p_value, .. }, Some(spec)) => TiltOutcome::Fitted {
                    tilt: problem.tilt(c),
                    basis: spec.basis[c],
                    gain: spec.gain,
                    p_value: *p_value,
                },
                (other, _) => other.clone(),
            },
            final_fit: est.final_fit.clone(),
        }
    }

    /// A channel's status, and why where it is not `ok`, in this order: `not-converged` (the fit,
    /// or non-finite numbers), `outside-model` (a position further than
    /// [`CalibrateParams::max_radius`] model scales from its centre), `poor-fit` by the relative
    /// residual, by the group's residual test, or by the misfit ([`CalibrateParams::max_misfit`]).
    fn status(
        &self,
        est: &Estimate,
        finite: bool,
        residual: &ChannelResidual,
    ) -> (Status, Option<String>) {
        let Setup { model, params, .. } = self.setup;
        let position = est.fit.problem.position();
        let outside = (position - model.centre()).norm() > params.max_radius * model.scale();
        let (rel_residual, misfit, max_rel) =
            (residual.relative, residual.misfit, residual.max_relative);
        let group_p = est.group_p;
        if !finite || !est.fit.converged {
            (
                Status::NotConverged,
                Some("Levenberg-Marquardt did not converge".to_string()),
            )
        } else if outside {
            (Status::OutsideModel, Some(self.outside_message(&position)))
        } else if let Some(s) = est.shared.filter(|s| s.p_value < params.residual_test_p) {
            (Status::PoorFit, Some(self.shared_message(&s)))
        } else if rel_residual > max_rel || rel_residual.is_nan() {
            (
                Status::PoorFit,
                Some(format!(
                    "the {} leaves {:.0} % of the responses unexplained (relative residual {:.3}, at most {} accepted): \
                     check the responses, the excitations and the coil models",
                    match params.stage {
                        Stage::Full => "fit",
                        Stage::FirstOrder => "first-order estimate",
                    },
                    100.0 * rel_residual.min(9.99),
                    rel_residual,
                    max_rel
                )),
            )
        } else if group_p < params.residual_test_p {
            (
                Status::PoorFit,
                Some(format!(
                    "the sensor's residual fails the chi-square test against the noise and the {}'s stated \
                     error (p = {group_p:.1e} below {:.0e}, with {}x allowance; the residual is {:.1} times in RMS \
                     what they predict, relative residual {rel_residual:.2e}): the model does not hold here \
                     (state its error as model_error, or refine it from a mapping); the numbers are not to be trusted",
                    model.kind().as_str(),
                    params.residual_test_p,
                    params.misfit_allowance,
                    misfit.sqrt()
                )),
            )
        } else if misfit > params.max_misfit {
            (
                Status::PoorFit,
                Some(format!(
                    "the residual is {:.0} times (in RMS) what the noise and the coil models' errors predict \
                     (relative residual {rel_residual:.2e}): a broken coil, wrong excitation currents or a wrong \
                     model; the numbers are not to be trusted",
                    misfit.sqrt()
                )),
            )
        } else {
            (Status::Ok, None)
        }
    }

    /// Why the group is `poor-fit` by its shared-position test ([`Group::shared_position`]).
    fn shared_message(&self, s: &SharedPosition) -> String {
        let params = self.setup.params;
        format!(
            "the {} channels of sensor {} do not share a position: fitted one by one they explain their \
             responses far better than at one position (the residual falls by {:.3e}, {:.0} times what the \
             noise and the coil models' errors predict; p = {:.1e} below {:.0e}, with {}x allowance): check the \
             sensor column of channels.tsv (two sensors given one name?), or fit the channels separately; \
             the numbers are not to be trusted",
            self.channels.len(),
            self.channels[0].sensor,
            s.drop,
            s.ratio,
            s.p_value,
            params.residual_test_p,
            params.misfit_allowance
        )
    }

    /// Why a fitted `position` (m) is `outside-model`.
    fn outside_message(&self, position: &Vec3) -> String {
        let Setup { model, params, .. } = self.setup;
        match model.kind() {
            crate::field::ModelKind::Vsh => format!(
                "fitted position is {:.1} mm from the model origin, beyond {:.2} x the mapped radius ({:.1} mm): the coil models do not hold there",
                (position - model.centre()).norm() * 1e3,
                params.max_radius,
                model.scale() * 1e3
            ),
            crate::field::ModelKind::Geometry => format!(
                "fitted position is {:.1} mm from the centre of the geometric model's region, beyond {:.2} x its radius ({:.1} mm): not where the sensors are meant to be",
                (position - model.centre()).norm() * 1e3,
                params.max_radius,
                model.scale() * 1e3
            ),
        }
    }
}

/// Per row of `data`'s excitation table, its excitation's share of the model error (from `shares`,
/// one per excitation).
fn table_shares<'s>(data: &GroupData, shares: &'s [Vec<f64>]) -> Vec<&'s [f64]> {
    data.row_excitation
        .iter()
        .map(|&e| shares[e].as_slice())
        .collect()
}

/// The upper tail of the chi-square test of the fit `p` of `data` (weights 1/σ of known standard
/// errors) against the noise and the model error `error` (per excitation, [`ErrorTerms::at`]), the
/// predicted law scaled by [`CalibrateParams::misfit_allowance`] ([`fit::ResidualTest`]); NaN where
/// it cannot be made.
fn residual_p_value(
    p: &GroupProblem,
    data: &GroupData,
    error: Option<&(&ModelError, std::borrow::Cow<[Vec<f64>]>)>,
    params: &CalibrateParams,
) -> f64 {
    let rows = error.map(|(err, u)| (*err, table_shares(data, u)));
    let term = rows.as_ref().map(|(err, u)| (*err, u.as_slice()));
    p.residual_test(term)
        .map_or(f64::NAN, |t| t.p_value_scaled(params.misfit_allowance))
}

/// The hat matrix H = J (JᵀJ)⁻¹ Jᵀ of a Jacobian `j` of full column rank (its singular values
/// above [`fit::RANK_TOL`] of the largest), `None` otherwise.
fn hat(j: &nalgebra::DMatrix<f64>) -> Option<nalgebra::DMatrix<f64>> {
    let sv = j.singular_values();
    let largest = sv.max();
    if largest.is_nan() || largest <= 0.0 || sv.iter().any(|&s| s <= fit::RANK_TOL * largest) {
        return None;
    }
    let inv = (j.transpose() * j).try_inverse()?;
    Some(j * inv * j.transpose())
}

/// The upper tail of the F-test of a tilt's residual reduction (module doc): `rss0`, `rss1` without
/// and with it, `n` observations of `channels` channels; NaN where there is no degree of freedom
/// left or the reduction is not finite.
fn tilt_test(rss0: f64, rss1: f64, n: usize, channels: usize, per_channel: usize) -> f64 {
    use statrs::distribution::{ContinuousCDF, FisherSnedecor};
    let p1 = 3 + (3 + per_channel) * channels;
    if n <= p1 || !(rss0.is_finite() && rss1.is_finite() && rss1 > 0.0) {
        return f64::NAN;
    }
    let (d1, d2) = ((per_channel * channels) as f64, (n - p1) as f64);
    let f = ((rss0 - rss1).max(0.0) / d1) / (rss1 / d2);
    match FisherSnedecor::new(d1, d2) {
        Ok(law) => law.sf(f),
        Err(_) => f64::NAN,
    }
}

/// The gain vector along the nominal axis that best fits the responses at the nominal position.
fn nominal_gain(
    model: &dyn CoilField,
    excitations: &[Excitation],
    channel: &Channel,
    nominal: &Nominal,
) -> Vec3 {
    let (mut num, mut den) = (0.0, 0.0);
    for r in channel.responses.iter().filter(|r| r.value.is_finite()) {
        let b = model
            .excitation_field(&excitations[r.excitation].beta, &nominal.position)
            .dot(&nominal.axis);
        num += b * r.value;
        den += b * b;
    }
    let g = if den > 0.0 { num / den } else { 1.0 };
    nominal.axis * g
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calibrate::fixtures::TrueChannel;
    use crate::calibrate::fixtures::{
        model_channels, protocol_excitations, random_channels, synthetic_model,
    };
    use crate::model::Model;

    /// An exact synthetic model with the paper's protocol, and two sensors of two channels whose
    /// responses are the model's own (no noise).
    fn lab() -> (Model, Vec<Excitation>, Vec<TrueChannel>, Vec<Channel>) {
        let model = synthetic_model(8, 3, 7).unwrap();
        let exc = protocol_excitations(&model, 1e-9).unwrap();
        let truth = random_channels(4, 2, &model.origin, 0.05, 2.0, 8);
        let chans = model_channels(&model, &exc, &truth, 0.0, 9);
        (model, exc, truth, chans)
    }

    #[test]
    fn the_screen_settles_excluded_and_unusable_channels_and_keeps_the_rest() {
        let (_, _, _, mut chans) = lab();
        chans[0].excluded = true;
        chans[1].responses.truncate(5);
        let refs: Vec<&Channel> = chans.iter().collect();
        let (results, active) = screen(&refs);
        assert_eq!(active, vec![2, 3]);
        assert_eq!(
            results[0].as_ref().map(|r| r.status),
            Some(Status::Excluded)
        );
        assert_eq!(
            results[1].as_ref().map(|r| r.status),
            Some(Status::BadInput)
        );
        assert!(results[2].is_none() && results[3].is_none());
    }

    #[test]
    fn a_failure_is_every_channel_s_result() {
        let (model, exc, _, chans) = lab();
        let params = CalibrateParams::default();
        let setup = Setup::new(&model, &exc, &params);
        let group = Group {
            setup: &setup,
            channels: vec![&chans[0], &chans[1]],
        };
        let out = group.fail(&Failure::new(Status::NoStart, "no start"));
        assert_eq!(out.len(), 2);
        for (r, c) in out.iter().zip(&chans) {
            assert_eq!(
                (r.status, r.channel.as_str()),
                (Status::NoStart, c.name.as_str())
            );
            assert_eq!(r.message.as_deref(), Some("no start"));
            assert!(r.position.iter().all(|v| v.is_nan()));
        }
    }

    /// The steps one by one on an exact model: identifiable, every response as asked, the
    /// first-order start, and a plain fit that lands on the truth.
    #[test]
    fn the_steps_from_the_first_order_start_recover_an_exact_model_s_geometry() {
        let (model, exc, truth, chans) = lab();
        let params = CalibrateParams::default();
        let setup = Setup::new(&model, &exc, &params);
        let group = Group {
            setup: &setup,
            channels: vec![&chans[0], &chans[1]],
        };
        assert_eq!(chans[0].sensor, chans[1].sensor);
        group.identifiability().unwrap();
        let (data, choice) = group.data();
        assert_eq!(choice.as_str(), "all");
        assert_eq!(data.observations.len(), 2 * exc.len());
        let start = group.start(&data).unwrap();
        assert_eq!(start.start, Start::FirstOrder);
        assert!(start.more.is_empty());
        group.rank_at_start(&data, &start).unwrap();
        let fit = group.plain_fit(&data, &start);
        assert!(fit.converged);
        let moved = (fit.problem.position() - truth[0].position).norm();
        assert!(moved < 1e-7, "{moved:e} m from the truth");
        for (c, t) in truth.iter().enumerate().take(2) {
            let g = t.axis * t.gain;
            let off = (fit.problem.gain(c) - g).norm() / g.norm();
            assert!(off < 1e-7, "gain {c} off by {off:e}");
        }
        // Without standard errors no residual test is made.
        let (unc, group_p) = group.uncertainty(&fit, data.known_noise);
        assert!(unc.is_some() && group_p.is_nan());
    }

    #[test]
    fn single_coils_asked_for_are_the_fit_s_only_rows() {
        let (model, exc, _, chans) = lab();
        let params = CalibrateParams {
            final_fit: FinalFit::SingleCoils,
            ..CalibrateParams::default()
        };
        let setup = Setup::new(&model, &exc, &params);
        let group = Group {
            setup: &setup,
            channels: vec![&chans[0], &chans[1]],
        };
        let (data, choice) = group.data();
        assert_eq!(choice.as_str(), "single-coils");
        assert_eq!(data.observations.len(), 2 * model.coils.len());
        assert!(data.row_excitation.iter().all(|&e| exc[e].is_single_coil()));
    }

    #[test]
    fn the_tilt_f_test_needs_a_degree_of_freedom_and_falls_with_the_reduction() {
        // 3 + (3 + 2) parameters for one channel with a 2-parameter tilt.
        assert!(tilt_test(2.0, 1.0, 8, 1, 2).is_nan());
        assert!(tilt_test(2.0, f64::NAN, 20, 1, 2).is_nan());
        assert!(tilt_test(2.0, 0.0, 20, 1, 2).is_nan());
        assert!((tilt_test(1.0, 1.0, 20, 1, 2) - 1.0).abs() < 1e-12);
        let (small, large) = (
            tilt_test(1.1, 1.0, 20, 1, 2),
            tilt_test(10.0, 1.0, 20, 1, 2),
        );
        assert!(
            large < small && small < 1.0 && large > 0.0,
            "{small} {large}"
        );
    }
}
