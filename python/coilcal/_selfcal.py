"""Self-calibration: the coils' fields and the array's geometry together."""

from . import _coilcal
from ._logging import logger, step as _step, use_log_level


def self_calibrate(
    responses,
    references,
    *,
    channels=None,
    excitations=None,
    model=None,
    lmax=None,
    joint=True,
    separate_runs=False,
    sessions=False,
    common_drift=False,
    tail_degrees=3,
    current_sd=None,
    reference_check=7.0,
    check_units=True,
    mapping_information=True,
    verbose=None,
):
    """The coils' fields and every channel's gain, position and orientation together, as
    ``coilcal self-calibrate``.

    The responses of all channels to all coils determine the array and the coil fields up to a
    similarity and a common gain; a few reference channels of known geometry fix these.

    Parameters
    ----------
    responses : Responses
        Every channel's response to every coil (V/A; columns of designed excitations in V), with
        their standard errors (same units) in ``sd`` when known.
    references : Calibration
        The reference channels (rows whose status is not ``ok`` are not used): their geometry and
        gain are held.
    channels : Channels | None
        Sensors, nominal geometry (the start without ``model``), sessions and exclusions.
    excitations : Excitations | dict | None
        Designed current patterns that response columns refer to.
    model : Model | None
        A prior coil model (e.g. from a mapping) to start from; at an ``lmax`` of at least its
        degree, a model that carries its error estimate is also information (its coefficients, with
        their covariance, a prior of the fit).
    lmax : int | None
        Highest VSH degree of the estimated coil fields. None: the model's degree where it informs
        the coefficients (it carries its error estimate and ``mapping_information`` is true), else 3.
    joint : bool
        Channels of one sensor share a position.
    separate_runs : bool
        The single-coil and the designed responses are separate recordings: a scale per coil for the
        second.
    sessions : bool
        Each session of ``channels`` beyond the first gets its own scale per coil.
    common_drift : bool
        One drift scale per recording for all coils instead of one per coil.
    tail_degrees : int
        Degrees above ``lmax`` whose fields the sd count as model error (needs ``responses.sd``).
    current_sd : float | None
        The sd (in the excitations' current units, A) of every nonzero current of every designed
        excitation (a drive DAC's resolution): each such current is an unknown of the fit, its
        offset from the given value with a prior of this sd, common to all channels of the
        excitation; its remaining uncertainty is in the sd.
    reference_check : float | None
        Each reference sensor freed in turn must land within this many sd of its given geometry
        (dimensionless: the one-sided normal deviate of the chi-square of its position and vector
        gains against the given ones). A free channel is ``ok`` only when the check ran and
        passed: with None (not checked), or fewer than three reference sensors, those whose fit
        passed are ``unverified``.
    check_units : bool
        Refuse reference positions that do not look like metres.
    mapping_information : bool
        With ``model``: False takes its coefficients as the start only, not as information on the
        fit's (a mapping the coils may have changed since).
    verbose : bool | str | int | None
        Control verbosity of the logging output.

    Returns
    -------
    result : SelfCalibration
        A named tuple ``(calibration, model, report)``:
    calibration : Calibration
        One entry per channel of the responses; references at their given geometry.
    model : Model
        The estimated coil fields.
    report : SelfCalibrationReport
        ``iterations``, ``converged``, ``references``, ``fitted``, ``unknowns``, ``residual_sd`` (the
        sd of the weighted residuals, dimensionless), ``references_consistent`` (None where the
        references could not be checked), ``informed`` (coefficients the mapping model informed)
        ``prior_scale`` (the factor on its sd the responses asked) and ``fitted_currents`` (the
        designed currents fitted as unknowns, with ``current_sd``).
    """
    from . import Calibration, Channels, Model, Responses, _excitations_arg, _f2

    if not isinstance(responses, Responses):
        raise TypeError("responses must be a coilcal.Responses (read_responses, lockin)")
    if not isinstance(references, Calibration):
        raise TypeError("references must be a coilcal.Calibration (read_calibration)")
    if model is not None and not isinstance(model, Model):
        raise TypeError("model must be a coilcal.Model (fit_model or read_model) or None")
    info = None
    if channels is not None:
        if not isinstance(channels, Channels):
            raise TypeError("channels must be a coilcal.Channels (read_channels) or None")
        info = (
            list(channels.channels),
            list(channels.sensors),
            _f2(channels.positions, "positions", 3),
            _f2(channels.orientations, "orientations", 3),
            [bool(b) for b in channels.bad],
        )
    exc = None
    if excitations is not None:
        if model is None and isinstance(excitations, dict):
            raise ValueError("excitations as a dict need the model's coil order: give an Excitations")
        exc = _excitations_arg(excitations, model)
    sd = None if responses.sd is None else _f2(responses.sd, "responses.sd")
    names = list(responses.channels)
    with use_log_level(verbose):
        with _step(f"Self-calibrating {len(names)} channels with {int(references.ok.sum())} references"):
            out = _coilcal.self_calibrate(
                names, list(responses.excitations), _f2(responses.values, "responses"), sd, references,
                exc, info, None if model is None else model._m, None if lmax is None else int(lmax), bool(joint), bool(separate_runs),
                bool(sessions), bool(common_drift), int(tail_degrees),
                None if current_sd is None else float(current_sd),
                None if reference_check is None else float(reference_check), bool(check_units),
                bool(mapping_information),
            )
        for w in out.pop("warnings"):
            logger.warning(f"warning: {w}")
        fitted = Model(out.pop("model"))
        report = out.pop("report")
        cal = Calibration(**out)
        logger.info(f"    {int(cal.ok.sum())} of {len(cal)} channels ok")
    from ._results import SelfCalibration, SelfCalibrationReport

    return SelfCalibration(cal, fitted, SelfCalibrationReport(**report))
