"""coilcal: calibrate and localize magnetometers (OPMs) with electromagnetic coils.

The Python face of the coilcal Rust library (Iivanainen et al., Sensors 2022): the same readers,
writers and estimators as the ``coilcal`` command line, with NumPy arrays and MNE-Python objects in
and out. SI units everywhere (m, T, A, V, s, Hz; angles in rad, but in degrees where a name or
docstring says so: ``max_phase_spread``, ``*_deg``); positions and directions in the frame of the
coil mapping.

Typical use::

    import coilcal, coilcal.mne
    model = coilcal.fit_model(coilcal.read_mapping("mapping.tsv"), lmax=5)
    responses = coilcal.lockin(raw, coilcal.read_schedule("coils.json"), nominal_gain=2.7e9)
    cal = coilcal.calibrate(model, responses, sensors=coilcal.read_channels("channels.tsv"))
    raw = coilcal.mne.apply_calibration_to_raw(raw, cal, nominal_gain=2.7e9)

Every ``coilcal`` subcommand is a function of its name, dashes as underscores (``fit-model`` is
:func:`fit_model`, ``currents`` :func:`currents`, ``self-calibrate`` :func:`self_calibrate`, ...).

Bad input raises :class:`ValueError` with the command line's message (file, line, column and what to
do); a failed computation raises :class:`RuntimeError`; a channel that cannot be calibrated does not
raise: its ``status`` says why.
"""

from dataclasses import dataclass as _dataclass
import os as _os
from typing import Optional as _Optional

import numpy as _np

from . import _coilcal
from ._logging import logger as _logger, name_list as _name_list, set_log_level, step as _step, use_log_level as _use_log_level

__version__ = _coilcal.__version__

__all__ = [
    "Calibration",
    "CalibrationChannel",
    "Channels",
    "Comparison",
    "Design",
    "Dipoles",
    "Excitations",
    "ExportReport",
    "FineCalibrationReport",
    "GeometryFit",
    "LockinResponses",
    "Mapping",
    "MappingDesign",
    "Model",
    "Responses",
    "SelfCalibration",
    "SelfCalibrationReport",
    "Simulated",
    "Stats",
    "Track",
    "basis",
    "calibrate",
    "compare",
    "currents",
    "demo",
    "design",
    "design_currents",
    "design_mapping",
    "export",
    "export_fil",
    "fit_geometry",
    "fit_model",
    "localize",
    "lockin",
    "read_calibration",
    "read_channels",
    "read_dipoles",
    "read_excitations",
    "read_mapping",
    "read_model",
    "read_points",
    "read_recording",
    "read_responses",
    "read_schedule",
    "schedule",
    "self_calibrate",
    "set_log_level",
    "simulate",
    "track",
    "write_calibration",
    "write_channels",
    "write_excitations",
    "write_fine_calibration",
    "write_mapping",
    "write_positions",
    "write_responses",
    "mne",
]


def _path(p):
    return _os.fspath(p)


def _f2(a, name, cols=None):
    a = _np.ascontiguousarray(a, dtype=_np.float64)
    if a.ndim != 2 or (cols is not None and a.shape[1] != cols):
        want = f"(n, {cols})" if cols else "2-D"
        raise ValueError(f"{name} must be a {want} array, got shape {a.shape}")
    return a


# --------------------------------------------------------------------------------------------------
# Tables


@_dataclass
class Mapping:
    """A coil mapping (``mapping.tsv``): readings of a reference magnetometer.

    Attributes
    ----------
    positions : ndarray, shape (n_readings, 3)
        Position of each reading (m).
    directions : ndarray, shape (n_readings, 3)
        Unit sensitive axis of each reading.
    values : ndarray, shape (n_readings, n_coils)
        Field along the axis per ampere in each coil (T/A).
    coils : list of str
        Coil names, in coil order.
    placements : list of str | None
        Readings taken together by one rigid reference sensor share a value.
    """

    positions: _np.ndarray
    directions: _np.ndarray
    values: _np.ndarray
    coils: list
    placements: _Optional[list] = None


@_dataclass
class Responses:
    """Channel responses (``responses.tsv``, with ``responses_sd.tsv`` when present).

    Attributes
    ----------
    channels : list of str
        Channel names.
    excitations : list of str
        Excitation (or coil) name of each column.
    values : ndarray, shape (n_channels, n_excitations)
        Outputs (V, or V/A for a coil name); NaN where ``n/a``.
    sd : ndarray | None
        One-sigma standard errors in the same layout and unit (V or V/A; NaN where unknown).
    """

    channels: list
    excitations: list
    values: _np.ndarray
    sd: _Optional[_np.ndarray] = None


@_dataclass
class Excitations:
    """Named coil current patterns (``excitations.tsv``).

    Attributes
    ----------
    names : list of str
        Excitation names.
    coils : list of str
        Coil name of each column.
    currents : ndarray, shape (n_excitations, n_coils)
        Current in each coil (A).
    """

    names: list
    coils: list
    currents: _np.ndarray


@_dataclass
class Channels:
    """Channel metadata (``channels.tsv``): sensors, nominal (CAD) geometry and exclusions.

    Attributes
    ----------
    channels : list of str
        Channel names.
    sensors : list of (str | None)
        Channels of one sensor share a position in a joint fit.
    positions : ndarray, shape (n, 3)
        Nominal positions (m), NaN where not given.
    orientations : ndarray, shape (n, 3)
        Nominal unit axes, NaN where not given.
    bad : list of bool
        ``status bad``: excluded from the calibration.
    sessions : list of (str | None) | None
        The measurement session of each channel (``session``: channels recorded together), or
        None when the table has none.
    """

    channels: list
    sensors: list
    positions: _np.ndarray
    orientations: _np.ndarray
    bad: list
    sessions: list = None


def read_mapping(fname):
    """Read a ``mapping.tsv`` (the same parser as the command line).

    Parameters
    ----------
    fname : path-like
        The file.

    Returns
    -------
    mapping : Mapping
        The readings.
    """
    return Mapping(**_coilcal.read_mapping(_path(fname)))


def write_mapping(fname, mapping):
    """Write a ``mapping.tsv`` atomically.

    Parameters
    ----------
    fname : path-like
        The output.
    mapping : Mapping
        What to write.
    """
    _coilcal.write_mapping(
        _path(fname), _f2(mapping.positions, "positions", 3), _f2(mapping.directions, "directions", 3),
        _f2(mapping.values, "values"), list(mapping.coils),
        None if mapping.placements is None else [str(p) for p in mapping.placements],
    )


def read_points(fname):
    """Read a ``points.tsv`` (columns ``x y z``, m).

    Parameters
    ----------
    fname : path-like
        The file.

    Returns
    -------
    points : ndarray, shape (n, 3)
        The points.
    """
    return _coilcal.read_points(_path(fname))


def read_responses(fname):
    """Read a ``responses.tsv`` and, when present, the ``responses_sd.tsv`` beside it.

    Parameters
    ----------
    fname : path-like
        The file.

    Returns
    -------
    responses : Responses
        Values with NaN for ``n/a``, and the standard errors when the sidecar exists.
    """
    return Responses(**_coilcal.read_responses(_path(fname)))


def write_responses(fname, responses):
    """Write a ``responses.tsv`` (and ``_sd.tsv`` when ``responses.sd`` is set), atomically.

    Parameters
    ----------
    fname : path-like
        The output.
    responses : Responses
        What to write; NaN is written as ``n/a``.
    """
    sd = None if responses.sd is None else _f2(responses.sd, "sd")
    _coilcal.write_responses(
        _path(fname),
        list(responses.channels),
        list(responses.excitations),
        _f2(responses.values, "values"),
        sd,
    )


def read_excitations(fname):
    """Read an ``excitations.tsv``.

    Parameters
    ----------
    fname : path-like
        The file.

    Returns
    -------
    excitations : Excitations
        Names, coils and currents (A).
    """
    return Excitations(**_coilcal.read_excitations(_path(fname)))


def write_excitations(fname, excitations):
    """Write an ``excitations.tsv`` atomically.

    Parameters
    ----------
    fname : path-like
        The output.
    excitations : Excitations
        What to write.
    """
    _coilcal.write_excitations(
        _path(fname),
        list(excitations.names),
        list(excitations.coils),
        _f2(excitations.currents, "currents"),
    )


def read_channels(fname):
    """Read a ``channels.tsv``.

    Parameters
    ----------
    fname : path-like
        The file.

    Returns
    -------
    channels : Channels
        Sensors, nominal geometry (NaN where absent) and ``bad`` flags.
    """
    return Channels(**_coilcal.read_channels(_path(fname)))


def write_channels(fname, channels):
    """Write a ``channels.tsv`` atomically (NaN geometry is left out).

    Parameters
    ----------
    fname : path-like
        The output.
    channels : Channels
        What to write.
    """
    _coilcal.write_channels(_path(fname), (
        list(channels.channels), [None if s is None else str(s) for s in channels.sensors],
        _f2(channels.positions, "positions", 3), _f2(channels.orientations, "orientations", 3),
        [bool(b) for b in channels.bad],
    ), None if channels.sessions is None else [None if s is None else str(s) for s in channels.sessions])


# --------------------------------------------------------------------------------------------------
# Models


class Model:
    """Vector-spherical-harmonic models of a set of coils (``model.json``).

    Coil ``c`` makes the field ``B(r) = sum_k coefficients[k, c] w_k(r - origin)`` per ampere, ``w_k``
    the regular VSH basis in the bfieldtools "energy" normalisation (docs/FORMATS.md). Made by
    :func:`fit_model` or :func:`read_model`.

    Attributes
    ----------
    coils : list of str
        Coil names.
    lmax : int
        Highest degree.
    origin : ndarray, shape (3,)
        Expansion origin (m).
    reference_radius : float
        Radius of the mapped volume (m).
    coefficients : ndarray, shape (lmax * (lmax + 2), n_coils)
        Coefficients per ampere (1/A): times the basis fields (T per unit coefficient,
        :meth:`basis`) they give each coil's field per ampere (T/A).
    nrmse : ndarray, shape (n_coils,)
        In-sample normalised RMS error of each coil's fit, ``|m - S beta| / |m|`` over its
        readings (relative: 0.01 is 1 %).
    cv_nrmse : ndarray | None
        Cross-validated nRMSE (placements held out; relative), when known.
    refinement : dict | None
        With :func:`fit_model`'s ``refine_placements``, what ``coilcal fit-model
        --refine-placements`` reports and writes: ``placements`` (the columns of its
        ``--placements-output`` placements.tsv, docs/FORMATS.md: ``placement``, ``readings``, centre
        ``cx cy cz`` (m), translation ``tx ty tz`` (m), rotation vector ``wx wy wz`` (axis x
        angle, rad), their sizes ``translation`` (m) and ``angle`` (rad), posterior sd per axis
        ``sd_translation`` (m) and ``sd_angle`` (rad), ``residual_before``/``residual_after``
        (relative), one entry per placement), ``sensor`` (the columns of ``--sensor-output``'s
        sensor.tsv with ``refine_sensor``, else None: offsets ``ox oy oz`` and ``dx dy dz`` (m), axes
        ``ax ay az`` and ``nx ny nz`` (unit vectors), ``tilt`` (rad), ``gain`` (relative
        correction), ``sd_offset`` (m), ``sd_tilt`` (rad), ``sd_gain`` (relative)),
        ``nrmse_before``/``nrmse_after`` (per coil, relative), ``cv_nrmse_before``/``cv_nrmse_after``
        (relative, None when not computed), ``iterations``, ``converged``, ``prior_dominated`` (pose
        directions the readings determine less than the prior),
        ``rms_translation`` (m), ``rms_rotation`` (rad), ``scale_sd`` (relative sd of the frame's
        scale), ``frame_sd`` (sd per axis of the frame's translation, m, and rotation, rad, which no
        reading can tell, about ``frame_centre``, m), ``reference`` and ``warnings``. None otherwise (and for a model read from a file,
        whose ``fit.refinement`` in model.json keeps only the summary).
    """

    refinement = None

    def __init__(self, _inner, refinement=None):
        if not isinstance(_inner, _coilcal.Model):
            raise TypeError("make a Model with coilcal.fit_model or coilcal.read_model")
        self._m = _inner
        if refinement is not None:
            self.refinement = refinement

    coils = property(lambda self: self._m.coils)
    lmax = property(lambda self: self._m.lmax)
    origin = property(lambda self: self._m.origin)
    reference_radius = property(lambda self: self._m.reference_radius)
    coefficients = property(lambda self: self._m.coefficients)
    nrmse = property(lambda self: self._m.nrmse)
    cv_nrmse = property(lambda self: self._m.cv_nrmse)

    def field(self, points, currents=None):
        """Coil fields at points.

        Parameters
        ----------
        points : array-like, shape (n_points, 3)
            Where (m).
        currents : array-like, shape (n_coils,) | None
            If given, the field made by these currents (A) together.

        Returns
        -------
        field : ndarray, shape (n_points, n_coils, 3) or (n_points, 3)
            Field of each coil per ampere (T/A), or the field of ``currents`` (T).
        """
        f = self._m.field(_f2(points, "points", 3))
        if currents is None:
            return f
        currents = _np.asarray(currents, float)
        if currents.shape != (len(self.coils),):
            raise ValueError(f"currents must have shape ({len(self.coils)},), got {currents.shape}")
        return _np.einsum("pck,c->pk", f, currents)

    def basis(self, points):
        """The VSH basis fields at points.

        Parameters
        ----------
        points : array-like, shape (n_points, 3)
            Where (m, in the mapping frame; the origin is subtracted).

        Returns
        -------
        basis : ndarray, shape (n_points, lmax * (lmax + 2), 3)
            Basis field k at each point (T per unit coefficient), k = l**2 - 1 + (m + l).
        """
        return self._m.basis(_f2(points, "points", 3))

    def save(self, fname):
        """Write ``model.json`` atomically (the same bytes as ``coilcal fit-model``).

        Parameters
        ----------
        fname : path-like
            The output.
        """
        self._m.save(_path(fname))

    def to_json(self):
        """The ``model.json`` text."""
        return self._m.to_json()

    def __reduce__(self):
        # Pickles (and deep-copies) as its model.json text, which carries every field.
        return (_model_from_json, (self.to_json(), self.refinement))

    def __repr__(self):
        return (
            f"<Model | {len(self.coils)} coils, lmax {self.lmax}, "
            f"median nRMSE {_np.nanmedian(self.nrmse) * 100:.2f} %>"
        )


def _model_from_json(text, refinement=None):
    return Model(_coilcal.model_from_json(text), refinement)


def read_model(fname):
    """Read a ``model.json`` (checking every field as the command line does).

    Parameters
    ----------
    fname : path-like
        The file.

    Returns
    -------
    model : Model
        The coil models.
    """
    return Model(_coilcal.read_model(_path(fname)))


def fit_model(
    positions,
    directions=None,
    values=None,
    lmax=5,
    origin=None,
    placements=None,
    *,
    coils=None,
    max_model_nrmse=0.05,
    check_units=True,
    refine_placements=False,
    pose_prior=(1e-3, _np.deg2rad(1.0)),
    reference_placement=None,
    refine_sensor=False,
    sensor_prior=(1e-3, _np.deg2rad(1.0), 0.01),
    verbose=None,
):
    """Fit VSH models of the coils to a mapping (Eq. 4 of the paper), as ``coilcal fit-model``.

    Parameters
    ----------
    positions : array-like, shape (n_readings, 3) | Mapping
        Reading positions (m), or a :class:`Mapping` (then ``directions``, ``values``, ``coils`` and
        ``placements`` come from it).
    directions : array-like, shape (n_readings, 3)
        Sensitive axis of each reading (unit vectors; renormalised if slightly off).
    values : array-like, shape (n_readings, n_coils)
        Field along the axis per ampere in each coil (T/A).
    lmax : int
        Highest VSH degree (the paper used 5).
    origin : array-like, shape (3,) | None
        Expansion origin (m); the mean reading position when None.
    placements : list of str | None
        Readings of one rigid reference-sensor placement share a value; cross-validation holds out
        whole placements.
    coils : list of str | None
        Coil names; ``coil01``, ``coil02``, ... when None.
    max_model_nrmse : float | None
        Refuse (``ValueError``) models whose cross-validated nRMSE exceeds this (relative: 0.05 is
        5 %), as the command line's ``--max-model-nrmse``; None skips the check.
    check_units : bool
        Refuse (``ValueError``) positions that do not look like metres (spanning more than 3 m) and
        fields that do not look like T/A (above 0.1 T/A), as the command line does; False skips the
        check.
    refine_placements : bool
        As ``--refine-placements``: estimate each placement's pose error (3 translations, 3
        rotations) jointly with the coefficients; needs ``placements``. What it found is the
        model's ``refinement``.
    pose_prior : tuple of (float, float)
        As ``--pose-prior``: prior sd of a placement's correction per axis, (translation in m,
        rotation in rad); the default is 1 mm, 1 deg.
    reference_placement : str | None
        As ``--reference-placement``: hold this placement at its nominal pose (the gauge); None:
        the mean correction is zero.
    refine_sensor : bool
        As ``--refine-sensor``: also estimate the reference magnetometer's own element offsets, axis
        tilts and relative gains (the same probe, readings in the same order, in every placement).
    sensor_prior : tuple of (float, float, float)
        As ``--sensor-prior``: prior sd of an element's correction, (position in m, angle in rad,
        relative gain as a fraction); the default is 1 mm, 1 deg, 1 %.
    verbose : bool | str | int | None
        Control verbosity of the logging output. If None, use the ``coilcal`` logger's level.

    Returns
    -------
    model : Model
        The fitted models, with their fit statistics and error estimate (and the placement
        refinement in ``refinement``).
    """
    if isinstance(positions, Mapping):
        m = positions
        positions, directions, values = m.positions, m.directions, m.values
        coils = m.coils if coils is None else coils
        placements = m.placements if placements is None else placements
    if directions is None or values is None:
        raise ValueError("give directions and values, or a Mapping as the first argument")
    values = _f2(values, "values")
    if coils is None:
        coils = [f"coil{c + 1:02d}" for c in range(values.shape[1])]
    refine = None
    if refine_placements:
        if placements is None:
            raise ValueError("refine_placements needs placements (the mapping's placement of each reading)")
        prior = _positive_tuple(pose_prior, "pose_prior", 2, "(translation m, rotation rad)")
        sensor = None
        if refine_sensor:
            sensor = _positive_tuple(sensor_prior, "sensor_prior", 3, "(position m, angle rad, relative gain)")
        reference = None if reference_placement is None else str(reference_placement)
        if reference is not None and reference not in {str(p) for p in placements}:
            raise ValueError(f"reference_placement {reference!r} is not one of the mapping's placements")
        refine = (prior[0], prior[1], reference, sensor)
    elif refine_sensor or reference_placement is not None:
        raise ValueError("refine_sensor and reference_placement are options of refine_placements=True")
    with _use_log_level(verbose):
        with _step(f"Fitting VSH models of {len(coils)} coils, lmax {lmax}, to {len(values)} readings"):
            inner = _coilcal.fit_model(
                _f2(positions, "positions", 3),
                _f2(directions, "directions", 3),
                values,
                list(coils),
                int(lmax),
                None if origin is None else [float(x) for x in origin],
                None if placements is None else [str(p) for p in placements],
                max_model_nrmse,
                bool(check_units),
                refine,
            )
        inner, refinement = inner
        model = Model(inner, refinement)
        _logger.info(f"    {model!r}")
        if refinement is not None:
            t = refinement["placements"]
            _logger.info(
                f"    placement refinement: {len(t['placement'])} placements, {refinement['iterations']} "
                f"iterations{'' if refinement['converged'] else ' (not converged)'}; corrections RMS "
                f"{refinement['rms_translation'] * 1e3:.3f} mm, {_np.rad2deg(refinement['rms_rotation']):.3f} deg"
            )
            for w in refinement["warnings"]:
                _logger.warning(f"warning: {w}")
    return model


def _positive_tuple(value, name, n, what):
    """``value`` as a tuple of ``n`` positive finite floats, else a ValueError naming ``name``."""
    try:
        t = tuple(float(x) for x in value)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be {n} numbers {what}, got {value!r}") from None
    if len(t) != n or not all(_np.isfinite(x) and x > 0 for x in t):
        raise ValueError(f"{name} must be {n} positive finite numbers {what}, got {value!r}")
    return t


# --------------------------------------------------------------------------------------------------
# Calibration


@_dataclass
class CalibrationChannel:
    """One channel of a :class:`Calibration` (``cal["S1A-bx"]``, ``cal[3]``, ``for ch in cal``).

    Attributes
    ----------
    channel, sensor : str
        Names.
    position : ndarray, shape (3,)
        Position (m).
    orientation : ndarray, shape (3,)
        Unit sensitive axis.
    gain : float
        Gain (V/T: the responses' unit per tesla).
    sd_pos, sd_angle, sd_gain : float
        One-sigma uncertainties: position (m, RMS per axis), axis (rad), gain (relative: 0.01 is
        1 %).
    rel_residual : float
        ``|y - y_hat| / |y|`` of the final fit (relative).
    status : str
        ``ok`` or what went wrong.
    message : str | None
        Why, when not ``ok``.
    """

    channel: str
    sensor: str
    position: _np.ndarray
    orientation: _np.ndarray
    gain: float
    sd_pos: float
    sd_angle: float
    sd_gain: float
    rel_residual: float
    status: str
    message: _Optional[str] = None


class Calibration:
    """A calibration: per channel position, axis, gain, uncertainties and status.

    Made by :func:`calibrate` or :func:`read_calibration`; written by :func:`write_calibration`.

    Attributes
    ----------
    channels : list of str
        Channel names.
    sensors : list of str
        Sensor of each channel (channels of a sensor share a position in a joint fit).
    positions : ndarray, shape (n_channels, 3)
        Estimated positions (m); NaN where the status says they could not be computed.
    orientations : ndarray, shape (n_channels, 3)
        Estimated unit sensitive axes.
    gains : ndarray, shape (n_channels,)
        Estimated gains (V/T: the responses' unit per tesla, so T/T for responses in T/A).
    sd_pos, sd_angle, sd_gain : ndarray, shape (n_channels,)
        One-sigma uncertainties: position (m, RMS per axis), axis (rad), gain (relative: 0.01 is
        1 %).
    rel_residual : ndarray, shape (n_channels,)
        ``|y - y_hat| / |y|`` of the final fit (relative).
    status : list of str
        ``ok``, or what went wrong (``poor-fit``, ``unidentifiable``, ``bad-input``, ...).
    messages : list of (str | None)
        Why, for the channels that are not ``ok`` (None when read from a file).
    fit : dict | None
        How each channel's final fit was made, as ``calibrate --fit-output``'s fit.tsv
        (docs/FORMATS.md): ``final_fit`` (``all``, ``single-coils`` or ``-``), ``final_fit_p``,
        ``tilt`` (``fitted``, ``not-fitted`` or ``-``), ``tilt_x``/``tilt_y``/``tilt_z`` (V/T),
        ``tilt_angle`` (rad), ``tilt_gain`` (relative: the tilt's part along the gain over the
        gain's size), ``tilt_p`` (``final_fit_p`` and ``tilt_p`` are upper-tail probabilities;
        arrays, NaN where not made) and ``reason``. None when read from a file.
    coil_scales : dict | None
        With :func:`calibrate`'s ``coil_scales``, the estimated session scales of the coil
        currents, the columns of ``calibrate --scales-output``'s scales.tsv (docs/FORMATS.md):
        ``session``, ``coil``, ``excitation`` (lists), ``scale`` and ``sd`` (arrays: the coil's
        current in that session over the one its model and excitations assume, dimensionless, 1 =
        as given, and its one-sigma uncertainty), ``channels`` (counts). None otherwise.
    coil_scales_report : dict | None
        What that estimate did: ``iterations``, ``converged``, ``cost_start``, ``cost_end`` (the
        weighted cost with the prior, dimensionless), ``residual_sd`` (sd of the weighted
        residuals, dimensionless: in units of the responses' sd when they are known, and then at
        least 1; else relative to each channel's RMS response), ``condition`` and ``sessions``
        (session, channels, sensors, gauge fixed).

    Per-channel fields are NumPy arrays for numbers and lists for strings (``channels``, ``sensors``,
    ``status``, ``messages``). A calibration is indexed like a table of channels: ``cal["S1A-bx"]`` and
    ``cal[3]`` give one :class:`CalibrationChannel`; a boolean mask (``cal[cal.ok]``), a slice, or a
    list of names or indices gives a :class:`Calibration` of those channels; iterating gives the
    :class:`CalibrationChannel` of each channel in order. Calibrations pickle and deep-copy.
    """

    _columns = ("gains", "sd_pos", "sd_angle", "sd_gain", "rel_residual")

    def __init__(self, channels, sensors, positions, orientations, gains, sd_pos, sd_angle, sd_gain,
                 rel_residual, status, messages=None, fit=None, coil_scales=None, coil_scales_report=None):
        self.channels = list(channels)
        self.sensors = list(sensors)
        self.positions = _f2(positions, "positions", 3)
        self.orientations = _f2(orientations, "orientations", 3)
        for name, v in zip(self._columns, (gains, sd_pos, sd_angle, sd_gain, rel_residual)):
            setattr(self, name, _np.ascontiguousarray(v, dtype=_np.float64))
        self.status = [str(x) for x in status]
        self.messages = list(messages) if messages is not None else [None] * len(self.channels)
        self.fit = None if fit is None else dict(fit)
        self.coil_scales = None if coil_scales is None else dict(coil_scales)
        self.coil_scales_report = None if coil_scales_report is None else dict(coil_scales_report)
        n = len(self.channels)
        for name in ("sensors", "positions", "orientations", *self._columns, "status", "messages"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"{n} channels but {len(getattr(self, name))} {name}")

    @property
    def ok(self):
        """Boolean mask of the channels whose status is ``ok``."""
        return _np.array([x == "ok" for x in self.status], dtype=bool)

    def __len__(self):
        return len(self.channels)

    def _row(self, i):
        return CalibrationChannel(
            self.channels[i], self.sensors[i], self.positions[i].copy(), self.orientations[i].copy(),
            float(self.gains[i]), float(self.sd_pos[i]), float(self.sd_angle[i]), float(self.sd_gain[i]),
            float(self.rel_residual[i]), self.status[i], self.messages[i],
        )

    def _indices(self, key):
        n = len(self)
        if isinstance(key, slice):
            return list(range(n))[key]
        a = _np.asarray(key)
        if a.dtype == bool:
            if a.shape != (n,):
                raise IndexError(f"a boolean mask of a calibration needs shape ({n},), got {a.shape}")
            return list(_np.flatnonzero(a))
        out = []
        for k in a.ravel().tolist():
            out.append(self._index(k))
        return out

    def _index(self, key):
        if isinstance(key, str):
            try:
                return self.channels.index(key)
            except ValueError:
                raise KeyError(f"no channel {key!r} in the calibration") from None
        if isinstance(key, (int, _np.integer)) and not isinstance(key, bool):
            k = int(key)
            if not -len(self) <= k < len(self):
                raise IndexError(f"channel index {k} out of range for {len(self)} channels")
            return k % len(self)
        raise TypeError(
            "index a Calibration by channel name, integer, slice, boolean mask or list of names/indices, "
            f"got {type(key).__name__}"
        )

    def __getitem__(self, key):
        if isinstance(key, (str, int, _np.integer)) and not isinstance(key, bool):
            return self._row(self._index(key))
        idx = self._indices(key)
        fit = None
        if self.fit is not None:
            fit = {k: (v[idx] if isinstance(v, _np.ndarray) else [v[i] for i in idx]) for k, v in self.fit.items()}
        return Calibration(
            [self.channels[i] for i in idx], [self.sensors[i] for i in idx], self.positions[idx],
            self.orientations[idx], *(getattr(self, c)[idx] for c in self._columns),
            [self.status[i] for i in idx], [self.messages[i] for i in idx], fit,
        )

    def __iter__(self):
        return (self._row(i) for i in range(len(self)))

    def __contains__(self, name):
        return name in self.channels

    def __repr__(self):
        return f"<Calibration | {int(self.ok.sum())} of {len(self)} channels ok>"

    def to_dataframe(self):
        """The calibration as a :class:`pandas.DataFrame`, one row per channel (needs pandas).

        Returns
        -------
        df : pandas.DataFrame
            Columns as ``calibration.tsv``: channel, sensor, x, y, z, nx, ny, nz, gain, sd_pos,
            sd_angle, sd_gain, rel_residual, status (and message).
        """
        try:
            import pandas as pd
        except ImportError as e:  # pragma: no cover - depends on the environment
            raise ImportError("to_dataframe needs pandas: pip install pandas") from e
        p, o = self.positions, self.orientations
        return pd.DataFrame(
            {
                "channel": self.channels,
                "sensor": self.sensors,
                "x": p[:, 0], "y": p[:, 1], "z": p[:, 2],
                "nx": o[:, 0], "ny": o[:, 1], "nz": o[:, 2],
                "gain": self.gains,
                "sd_pos": self.sd_pos,
                "sd_angle": self.sd_angle,
                "sd_gain": self.sd_gain,
                "rel_residual": self.rel_residual,
                "status": self.status,
                "message": pd.Series(self.messages, dtype=object),
            }
        )


def read_calibration(fname):
    """Read a ``calibration.tsv``.

    Parameters
    ----------
    fname : path-like
        The file.

    Returns
    -------
    calibration : Calibration
        The calibration (``messages`` are None: the file does not carry them).
    """
    return Calibration(**_coilcal.read_calibration(_path(fname)))


def write_calibration(fname, calibration):
    """Write a ``calibration.tsv`` atomically (the same bytes as ``coilcal calibrate``).

    Parameters
    ----------
    fname : path-like
        The output.
    calibration : Calibration
        What to write; NaN is written as ``n/a``.
    """
    _coilcal.write_calibration(_path(fname), calibration)


def write_positions(fname, calibration, units="m"):
    """Write the ``ok`` channels as ``positions.tsv`` (``name Px Py Pz Ox Oy Oz``).

    This is the layout of FIL's ``<root>_positions.tsv``; :func:`export_fil` writes it under that
    name and also marks failed channels bad in ``<root>_channels.tsv``.

    Parameters
    ----------
    fname : path-like
        The output.
    calibration : Calibration
        The calibration.
    units : "m" | "mm"
        Unit of the positions.

    Returns
    -------
    n : int
        Channels written.
    """
    return _coilcal.write_positions(_path(fname), calibration, units)


def _channels_args(channels):
    """A Channels table as the extension takes it."""
    return (
        list(channels.channels),
        [None if s is None else str(s) for s in channels.sensors],
        _f2(channels.positions, "positions", 3),
        _f2(channels.orientations, "orientations", 3),
        [bool(b) for b in channels.bad],
    )


def _scale_args(coil_scales, scale_prior, designed_scales, current_sd, drives):
    """The ``coil_scales`` options as the extension takes them (None without ``coil_scales``)."""
    if not coil_scales:
        if scale_prior != 0.01 or designed_scales != "per-excitation" or current_sd is not None or drives:
            raise ValueError(
                "scale_prior, designed_scales, current_sd and drives are options of coil_scales=True"
            )
        return None
    if scale_prior is not None:
        scale_prior = float(scale_prior)
        if not (_np.isfinite(scale_prior) and scale_prior > 0):
            raise ValueError(f"scale_prior must be a relative sd > 0 (0.01 is 1 %) or None, got {scale_prior!r}")
    if current_sd is not None:
        current_sd = float(current_sd)
        if not (_np.isfinite(current_sd) and 0 <= current_sd <= 10):
            raise ValueError(f"current_sd must be a current sd in A from 0 to 10 (e.g. 30e-6), got {current_sd!r}")
    drives = [] if drives is None else [_path(p) for p in drives]
    if drives and current_sd is None:
        raise ValueError("drives refer current_sd to each excitation: give current_sd (A) with them")
    return (scale_prior, str(designed_scales), current_sd, drives)


def _excitations_arg(excitations, model):
    if excitations is None:
        return None
    if isinstance(excitations, dict):
        names = list(excitations)
        currents = _np.array([_np.asarray(excitations[n], float) for n in names])
        return names, list(model.coils), _f2(currents, "excitation currents", len(model.coils))
    if isinstance(excitations, Excitations):
        return list(excitations.names), list(excitations.coils), _f2(excitations.currents, "currents")
    raise TypeError(
        "excitations must be an Excitations (read_excitations, design_currents) or a dict "
        "{name: currents per coil of the model (A)}"
    )


def _is_dataframe(x):
    return hasattr(x, "to_numpy") and hasattr(x, "index") and hasattr(x, "columns")


def calibrate(
    model,
    responses,
    excitations=None,
    sensors=None,
    nominal=None,
    joint=True,
    responses_sd=None,
    *,
    channels=None,
    excitation_names=None,
    bad=None,
    stage="full",
    keep_all_excitations=False,
    max_excluded=3,
    max_model_nrmse=0.05,
    final_fit="auto",
    designed_tilt="off",
    tilt_gain=False,
    coil_scales=False,
    scale_prior=0.01,
    designed_scales="per-excitation",
    current_sd=None,
    drives=None,
    verbose=None,
):
    """Estimate gain, position and orientation of every channel, as ``coilcal calibrate``.

    The first-order estimate (Eqs. 5-6 of the paper) starts a Levenberg-Marquardt fit of the full
    coil models (Eq. 2); broken excitations are found and left out (at most ``max_excluded``) and
    designed excitations whose responses disagree with the single-coil responses are dropped. The
    work runs in parallel with the GIL released.

    Parameters
    ----------
    model : Model
        The coil models.
    responses : Responses | pandas.DataFrame | array-like, shape (n_channels, n_excitations)
        Channel outputs (V; V/A for single coils), NaN where missing. An array needs ``channels``
        and, unless its columns are the model's coils in order, ``excitation_names``; a DataFrame
        has the channels as its index and the excitations as its columns.
    excitations : Excitations | dict | None
        Named current patterns that response columns refer to (coil names are implicit
        excitations: 1 A in that coil).
    sensors : Channels | list of str | None
        A :class:`Channels` table (sensors, nominal geometry, ``bad``), or the sensor of each channel.
        Channels of one sensor share a position when ``joint``.
    nominal : tuple of (ndarray, ndarray) | None
        Nominal (CAD) positions (m) and axes, shape (n_channels, 3) each, NaN rows where unknown: a
        fallback start. Only with ``sensors`` given as a list (a :class:`Channels` carries its own).
    joint : bool
        Fit the channels of one sensor with a shared position.
    responses_sd : array-like | None
        One-sigma standard errors of the responses (same shape and unit, NaN where unknown); taken
        from ``responses.sd`` when None.
    channels : list of str | None
        Channel names, for an array ``responses`` (a ``Responses`` table has its own: refused with
        one).
    excitation_names : list of str | None
        Column names of an array ``responses`` (refused with a ``Responses`` table).
    bad : array-like of bool | None
        Channels to exclude, with ``sensors`` given as a list.
    stage : "full" | "first-order"
        Stop after the closed-form first-order estimate with ``"first-order"``.
    keep_all_excitations : bool
        No search for broken excitations, no consistency check of designed ones.
    max_excluded : int
        Most excitations left out as broken.
    max_model_nrmse : float | None
        Refuse models whose nRMSE (relative: 0.05 is 5 %) exceeds this: the larger of the
        cross-validated and the in-sample nRMSE where the model has an error estimate, else the
        in-sample one; None skips.
    final_fit : "auto" | "all" | "single-coils"
        The responses of the final fit, as ``--final-fit``: per sensor every response where the
        designed responses are what the single coils predict and the single coils alone where
        not (``"auto"``; needs ``responses_sd`` and the model's error estimate, which
        :func:`fit_model` makes, else every response, as with a ``designed_tilt``), every response,
        or the single-coil ones only (the paper's step 4; the designed excitations give the start).
        How each channel's fit was made is in the result's ``fit``.
    designed_tilt : "off" | "on" | "auto"
        As ``--designed-tilt``: read each channel's designed-excitation responses (another session)
        along its gain plus a fitted tilt, for an OPM whose effective axis differs between sessions
        (cross-axis projection error); ``"auto"`` only where an F-test says the sessions differ.
    tilt_gain : bool
        As ``--tilt-gain``: the tilt also changes the gain along the axis (3 parameters, not 2).
    coil_scales : bool
        As ``--coil-scales``: estimate one scale of each coil's current per session (the
        ``sessions`` of a :class:`Channels` table; one session without it) jointly over the array;
        the result's ``coil_scales`` holds them (the CLI's scales.tsv).
    scale_prior : float | None
        As ``--scale-prior``: relative sd of the Gaussian prior on log s (0.01 is 1 %); None: no
        prior.
    designed_scales : "per-excitation" | "per-coil" | "held"
        As ``--designed-scales``: the scales of the designed excitations' currents, one per coil in
        each designed excitation and session, one per coil and session, or none.
    current_sd : float | None
        As ``--current-sd``: the sd (A) of a realised coil current about its set value (e.g. a DAC's
        LSB / sqrt(12)), at least 0 and at most 10 A; None: not known.
    drives : list of path-like | None
        As ``--drives``: the recordings (``.npy`` or their ``.json`` sidecar) the responses came
        from, whose drive amplitudes refer ``current_sd`` to each excitation; needs ``current_sd``.
    verbose : bool | str | int | None
        Control verbosity of the logging output. If None, use the ``coilcal`` logger's level.

    Returns
    -------
    calibration : Calibration
        One entry per channel, in the order of the responses. Channels that failed have a status
        other than ``ok`` and a message; they never raise.
    """
    if not isinstance(model, Model):
        raise TypeError("model must be a coilcal.Model (fit_model or read_model)")
    if stage not in ("full", "first-order"):
        raise ValueError(f'stage must be "full" or "first-order", got {stage!r}')
    exc = _excitations_arg(excitations, model)
    if _is_dataframe(responses):
        if channels is not None or excitation_names is not None:
            raise ValueError("a DataFrame of responses names its rows (channels) and columns (excitations): "
                             "do not give channels or excitation_names too")
        responses = Responses(channels=[str(c) for c in responses.index],
                              excitations=[str(e) for e in responses.columns],
                              values=responses.to_numpy(dtype=float, na_value=_np.nan))
    if _is_dataframe(responses_sd):
        responses_sd = responses_sd.to_numpy(dtype=float, na_value=_np.nan)
    if isinstance(responses, Responses):
        if channels is not None or excitation_names is not None:
            raise ValueError(
                "channels and excitation_names name the columns of an array of responses; a Responses "
                "table has its own (responses.channels, responses.excitations): do not give them too"
            )
        names, columns = list(responses.channels), list(responses.excitations)
        values = _f2(responses.values, "responses")
        if responses_sd is None:
            responses_sd = responses.sd
    else:
        values = _f2(responses, "responses")
        if channels is None:
            raise ValueError("give the channel names (channels=...) with an array of responses")
        names = [str(c) for c in channels]
        if excitation_names is not None:
            columns = [str(e) for e in excitation_names]
        elif values.shape[1] == len(model.coils):
            columns = list(model.coils)
        elif exc is not None and values.shape[1] == len(exc[0]):
            columns = list(exc[0])
        else:
            raise ValueError(
                f"the responses have {values.shape[1]} columns: give excitation_names (the model has "
                f"{len(model.coils)} coils)"
            )
    sd = None if responses_sd is None else _f2(responses_sd, "responses_sd")
    scales = _scale_args(coil_scales, scale_prior, designed_scales, current_sd, drives)
    info = None
    sessions = None
    if isinstance(sensors, Channels):
        if sensors.sessions is not None:
            sessions = [None if x is None else str(x) for x in sensors.sessions]
        if nominal is not None or bad is not None:
            raise ValueError("nominal and bad come from the Channels table; do not give them too")
        info = _channels_args(sensors)
    elif sensors is not None or nominal is not None or bad is not None:
        n = len(names)
        s = [None] * n if sensors is None else [None if x is None else str(x) for x in sensors]
        nan = _np.full((n, 3), _np.nan)
        pos, axes = (nan, nan) if nominal is None else (_f2(nominal[0], "nominal positions", 3),
                                                        _f2(nominal[1], "nominal axes", 3))
        b = [False] * n if bad is None else [bool(x) for x in bad]
        if not (len(s) == len(pos) == len(axes) == len(b) == n):
            raise ValueError(f"sensors, nominal and bad need one entry per channel ({n})")
        info = (names, s, pos, axes, b)
    with _use_log_level(verbose):
        with _step(f"Calibrating {len(names)} channels from {len(columns)} excitations"):
            out = _coilcal.calibrate(
                model._m, names, columns, values, sd, exc, info, bool(joint), stage == "first-order",
                bool(keep_all_excitations), int(max_excluded), max_model_nrmse,
                str(final_fit), str(designed_tilt), bool(tilt_gain), scales, sessions,
            )
        for w in out.pop("warnings") + out.pop("drive_warnings"):
            _logger.warning(f"warning: {w}")
        scale_table = out.pop("coil_scales")
        if scale_table is not None:
            out["coil_scales"], out["coil_scales_report"] = scale_table
            dev = _np.abs(out["coil_scales"]["scale"] - 1)
            _logger.info(
                f"    coil scales: {len(dev)} over {len(out['coil_scales_report']['sessions'])} session(s), "
                f"largest |s - 1| {dev.max(initial=0) * 100:.3f} %"
            )
        for name, score in out.pop("excluded"):
            _logger.warning(
                f"warning: excitation {name} looks broken and was left out (the others predict its "
                f"responses with a median error of {score * 100:.2g} %)"
            )
        for name, ratio, tol in out.pop("inconsistent"):
            _logger.warning(
                f"warning: excitation {name} reads {ratio:.3f} x what the single-coil responses predict "
                f"(within {tol * 100:.1f} % expected): left out"
            )
        limit = out.pop("limit_reached")
        if limit is not None:
            _logger.warning(
                f"warning: excitation {limit[0]} also looks broken but was kept: max_excluded reached"
            )
        cal = Calibration(**out)
        _logger.info(f"    calibrated {int(cal.ok.sum())} of {len(cal)} channels")
        reasons = {}
        for ch, st, msg in zip(cal.channels, cal.status, cal.messages):
            if st != "ok":
                reasons.setdefault((st, msg), []).append(ch)
        for (st, msg), chans in reasons.items():
            shown = ", ".join(chans[:6]) + (f" and {len(chans) - 6} more" if len(chans) > 6 else "")
            _logger.warning(f"{st}: {shown}: {msg}")
    return cal


# --------------------------------------------------------------------------------------------------
# Export


def export_fil(root, calibration, *, units="m", fiducials=None, channels=None, verbose=None):
    """Write the FIL-OPMEG files that :func:`mne.io.read_raw_fil` reads beside ``<root>_meg.bin``.

    Writes ``<root>_positions.tsv`` (the ``ok`` channels); when ``<root>_channels.tsv`` exists, rewrites
    it (atomically, every other cell kept) with the ``status`` of every calibrated or MEG channel:
    ``good`` for an ``ok`` calibration, ``bad`` for the channels whose calibration failed or that have
    none (so that ``read_raw_fil`` marks them bad), and our names matched to its
    names (exactly, else by the OPM suffix conventions ``-bx``/``-X``/``[X]``); with ``fiducials``,
    ``<root>_coordsystem.json``, from which ``read_raw_fil`` sets ``dev_head_t``. All files or none
    are written. With ``channels`` (the channels table), the channels whose calibration failed are
    written to ``<root>_positions.tsv`` too, with their nominal (CAD) position and axis, so that MNE
    gives them a finite location (``maxwell_filter``, ``interpolate_bads`` and forward models need one
    even for a bad channel); only when ``<root>_channels.tsv`` exists to mark them bad. Gains are not
    carried by these files: use :func:`coilcal.mne.apply_calibration_to_raw` or
    :func:`write_fine_calibration` for them.

    Parameters
    ----------
    root : path-like
        The recording's name without ``_meg.bin``, e.g. ``data/sub-01_task-rest``.
    calibration : Calibration
        The calibration.
    units : "m" | "mm"
        Length unit of the files (FIL's own use mm). MNE guesses the unit from the spread of the
        positions; a unit it would misread is refused.
    fiducials : array-like, shape (3, 3) | dict | None
        Nasion, LPA and RPA (m whatever ``units``, in the calibration's frame), e.g. from
        :func:`localize` of the HPI coils; a dict with keys ``nas``, ``lpa``, ``rpa`` also works.
        Fiducials that define no head frame (two within 1 mm, or the three on one line) are
        refused.
    channels : Channels | None
        The nominal (CAD) geometry written for the failed channels (matched by our channel names).
    verbose : bool | str | int | None
        Control verbosity of the logging output.

    Returns
    -------
    report : ExportReport
        ``positions``, ``channels``, ``coordsystem`` (paths written or None), ``written`` (channels),
        ``nominal`` (failed channels written with their nominal geometry),
        ``marked_bad`` (name, why), ``marked_good`` (names), ``changed`` (name, status before, status
        now), ``renamed`` (ours, theirs), ``unmatched`` (ours left out), ``warnings`` (kind, message)
        of the export job (``coilcal::jobs::export``, the same as ``coilcal export --fil``), kinds
        ``"renamed"``, ``"not-in-recording"``, ``"no-channels-table"``, ``"bad-without-position"``.
    """
    if isinstance(fiducials, dict):
        fiducials = [fiducials[k] for k in ("nas", "lpa", "rpa")]
    fid = None if fiducials is None else _f2(fiducials, "fiducials", 3)
    with _use_log_level(verbose):
        nominal = None
        if channels is not None:
            if not isinstance(channels, Channels):
                raise TypeError("channels must be a coilcal.Channels (read_channels) with the nominal geometry")
            nominal = _channels_args(channels)
        r = _coilcal.export_fil(_path(root), calibration, units, fid, nominal)
        _log_warnings(r, notes=("bad-without-position",))
        if r["nominal"]:
            _logger.info(f"    failed channels written with their nominal geometry: {', '.join(r['nominal'])}")
        for name, why in r["marked_bad"]:
            _logger.info(f"    {name}: status bad ({why})")
        for name, before, now in r["changed"]:
            _logger.info(f"    {name}: status {before} -> {now}")
        if r["channels"] is not None:
            _logger.info(f"    {len(r['marked_good'])} channels set to status good, {len(r['marked_bad'])} to bad")
        _logger.info(f"    wrote {r['written']} channels to {r['positions']}")
    return ExportReport(**r)


def export(calibration, *, fil=None, fine_cal=None, nominal_gain=None, units="m", fiducials=None,
           channels=None, info=None, allow_large_factors=False, verbose=None):
    """Export a calibration for MNE-Python, as ``coilcal export``: the FIL-OPMEG files and/or a
    fine-calibration file.

    :func:`export_fil` with ``fil``, then :func:`write_fine_calibration` with ``fine_cal`` (each
    writes all its files or none).

    Parameters
    ----------
    calibration : Calibration | path-like
        The calibration, or its ``calibration.tsv``.
    fil : path-like | None
        The FIL recording's root (``<root>_meg.bin``): see :func:`export_fil`.
    fine_cal : path-like | None
        The fine-calibration file (``.dat``) to write: see :func:`write_fine_calibration`.
    nominal_gain : float | None
        With ``fine_cal``: the gain (V/T) the recording's data were scaled to tesla with.
    units : "m" | "mm"
        With ``fil``: the length unit of the FIL files.
    fiducials : array-like, shape (3, 3) | dict | None
        With ``fil``: nasion, LPA, RPA (m whatever ``units``).
    channels : Channels | None
        With ``fil``: the nominal (CAD) geometry of the failed channels.
    info : mne.Info | None
        With ``fine_cal``: the recording, so that every MEG channel is written.
    allow_large_factors : bool
        With ``fine_cal``: write factors outside 0.5 to 2.
    verbose : bool | str | int | None
        Control verbosity of the logging output.

    Returns
    -------
    fil, fine_cal : ExportReport | None, FineCalibrationReport | None
        What each export wrote (None for the one not asked for).
    """
    if fil is None and fine_cal is None:
        raise ValueError("give fil (a FIL recording's root) and/or fine_cal (a .dat to write)")
    if fine_cal is None and (nominal_gain is not None or info is not None or allow_large_factors):
        raise ValueError("nominal_gain, info and allow_large_factors are for fine_cal: give fine_cal too")
    if fine_cal is not None and nominal_gain is None:
        raise ValueError("fine_cal needs nominal_gain (V/T): the gain the recording's data were scaled with")
    if fil is None and (fiducials is not None or channels is not None or units != "m"):
        raise ValueError("units, fiducials and channels are for fil: give fil too")
    if isinstance(calibration, (str, _os.PathLike)):
        calibration = read_calibration(calibration)
    a = None if fil is None else export_fil(fil, calibration, units=units, fiducials=fiducials,
                                            channels=channels, verbose=verbose)
    b = None if fine_cal is None else write_fine_calibration(
        fine_cal, calibration, nominal_gain, info, allow_large_factors=allow_large_factors, verbose=verbose)
    return a, b


def _log_warnings(r, notes=()):
    """Log the export job's warnings (kind, message): as warnings, those of ``notes`` as info."""
    for kind, text in r["warnings"]:
        if kind in notes:
            _logger.info(f"    {text}")
        else:
            _logger.warning(f"warning: {text}")


def write_fine_calibration(fname, calibration, nominal_gain, info=None, *, allow_large_factors=False, verbose=None):
    """Write an MNE/MaxFilter fine-calibration file (``.dat``).

    One line per channel: name, position (m), ex, ey, ez (ez the calibrated sensitive axis, the
    in-plane axes from the sensor's other channel), and the factor nominal gain / calibrated gain,
    with six decimals as :func:`mne.preprocessing.write_fine_calibration`. ``maxwell_filter`` applies
    orientation and factor only, never positions: positions go in through
    :func:`coilcal.mne.apply_calibration` or :func:`export_fil`.

    Parameters
    ----------
    fname : path-like
        The output (``.dat``).
    calibration : Calibration
        The calibration.
    nominal_gain : float
        The gain (V/T) with which the recording's data were scaled to tesla.
    info : mne.Info | None
        The recording: then every MEG channel of it is written (``maxwell_filter`` needs them all),
        in its order, with its own ``loc`` and factor 1 where there is no ``ok`` calibration (logged).
        Without it, only the ``ok`` channels.
    allow_large_factors : bool
        Write factors outside 0.5 to 2, which are refused otherwise (``ValueError`` naming the
        channels): such a factor is most often a nominal gain in the wrong unit (2.7 V/nT is 2.7e9
        V/T). A gain that is not positive and finite, a factor that six decimals cannot carry, and
        two names that are one without whitespace are always refused. Nothing is written on refusal.
    verbose : bool | str | int | None
        Control verbosity of the logging output.

    Returns
    -------
    report : FineCalibrationReport
        ``written``, ``cad`` (name, why: written with the recording's values), ``renamed``,
        ``unmatched``, ``large`` (name, factor: outside 0.5 to 2, written as allowed), ``warnings``
        (kind, message) of the export job (the same as ``coilcal export --fine-cal``), kinds
        ``"large-factors-written"``, ``"renamed"``, ``"not-in-recording"``, ``"calibrated-only"``.
    """
    rec = None
    if info is not None:
        import mne

        picks = mne.pick_types(info, meg=True, ref_meg=True, exclude=())
        names = [info["ch_names"][p] for p in picks]
        locs = _np.array([info["chs"][p]["loc"][:12] for p in picks], float).reshape(len(picks), 12)
        rec = (names, locs)
    with _use_log_level(verbose):
        r = _coilcal.write_fine_calibration(
            _path(fname), calibration, float(nominal_gain), rec, bool(allow_large_factors)
        )
        _log_warnings(r, notes=("calibrated-only",))
        if r["cad"]:
            _logger.warning(
                f"warning: {len(r['cad'])} channels written with the recording's own geometry and factor 1: "
                + ", ".join(f"{n} ({why})" for n, why in r["cad"])
            )
        _logger.info(f"    wrote {r['written']} channels to {fname}")
    return FineCalibrationReport(**r)


from ._results import (  # noqa: E402
    Design,
    ExportReport,
    FineCalibrationReport,
    GeometryFit,
    MappingDesign,
    SelfCalibration,
    SelfCalibrationReport,
    Track,
)
from ._more import (  # noqa: E402
    Comparison,
    Dipoles,
    LockinResponses,
    Stats,
    basis,
    compare,
    currents,
    design_currents,
    localize,
    lockin,
    read_dipoles,
    read_recording,
    read_schedule,
    schedule,
)
from ._design import design, design_mapping, fit_geometry  # noqa: E402
from ._selfcal import self_calibrate  # noqa: E402
from ._simulate import Simulated, demo, simulate  # noqa: E402
from ._track import track  # noqa: E402
from . import mne  # noqa: E402,F401


def __dir__():
    return sorted(__all__ + ["__version__"])
