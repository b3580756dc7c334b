"""Named results of the jobs: dataclasses, also readable as the dicts they were (``r["written"]``)."""

from dataclasses import dataclass, field, fields
from typing import NamedTuple, Optional

import numpy as np


class _Named:
    """Attribute access, and mapping access (``r["key"]``, ``"key" in r``, ``r.keys()``, ``r.get``) for
    the code that read these results as dicts."""

    def __getitem__(self, key):
        if key not in self.__dataclass_fields__:
            raise KeyError(key)
        return getattr(self, key)

    def __contains__(self, key):
        return key in self.__dataclass_fields__ and getattr(self, key) is not None

    def keys(self):
        return [f.name for f in fields(self) if getattr(self, f.name) is not None]

    def items(self):
        return [(k, getattr(self, k)) for k in self.keys()]

    def get(self, key, default=None):
        return getattr(self, key) if key in self else default


@dataclass(repr=False)
class ExportReport(_Named):
    """What :func:`coilcal.export_fil` wrote, as ``coilcal export --fil`` reports it.

    Attributes
    ----------
    positions : str
        The ``<root>_positions.tsv`` written.
    channels : str | None
        The ``<root>_channels.tsv`` rewritten, None when there is none.
    coordsystem : str | None
        The ``<root>_coordsystem.json`` written (with fiducials), else None.
    written : int
        Channels in ``<root>_positions.tsv``.
    nominal : list of str
        Failed channels written with their nominal (CAD) geometry (m).
    marked_bad : list of (str, str)
        (channel, why) set to status ``bad``.
    marked_good : list of str
        Channels set to status ``good``.
    changed : list of (str, str, str)
        (channel, status before, status now).
    renamed : list of (str, str)
        (ours, the recording's) names matched by the OPM suffix conventions.
    unmatched : list of str
        Our channels not in the recording.
    warnings : list of (str, str)
        (kind, message): ``"renamed"``, ``"not-in-recording"``, ``"no-channels-table"``,
        ``"bad-without-position"``.
    """

    positions: str
    channels: Optional[str]
    coordsystem: Optional[str]
    written: int
    nominal: list = field(default_factory=list)
    marked_bad: list = field(default_factory=list)
    marked_good: list = field(default_factory=list)
    changed: list = field(default_factory=list)
    renamed: list = field(default_factory=list)
    unmatched: list = field(default_factory=list)
    warnings: list = field(default_factory=list)

    def __repr__(self):
        return f"<ExportReport | {self.written} channels to {self.positions}>"


@dataclass(repr=False)
class FineCalibrationReport(_Named):
    """What :func:`coilcal.write_fine_calibration` wrote, as ``coilcal export --fine-cal`` reports it.

    Attributes
    ----------
    written : int
        Channels (lines) in the file.
    cad : list of (str, str)
        (channel, why) written with the recording's own geometry and factor 1.
    large : list of (str, float)
        (channel, factor nominal / calibrated gain, dimensionless) outside 0.5 to 2, written as
        allowed.
    renamed : list of (str, str)
        (ours, the recording's) names matched by the OPM suffix conventions.
    unmatched : list of str
        Our channels not in the recording.
    warnings : list of (str, str)
        (kind, message): ``"large-factors-written"``, ``"renamed"``, ``"not-in-recording"``,
        ``"calibrated-only"``.
    """

    written: int
    cad: list = field(default_factory=list)
    large: list = field(default_factory=list)
    renamed: list = field(default_factory=list)
    unmatched: list = field(default_factory=list)
    warnings: list = field(default_factory=list)

    def __repr__(self):
        return f"<FineCalibrationReport | {self.written} channels>"


@dataclass(repr=False)
class Track(_Named):
    """What :func:`coilcal.track` found, window by window (track.tsv's columns in SI units).

    Attributes
    ----------
    channels : list of str
        The tracked channels.
    time : ndarray, shape (n_windows,)
        Window centres (s from the first sample).
    positions, orientations : ndarray, shape (n_windows, n_channels, 3)
        Position (m) and unit sensitive axis of each channel.
    gains : ndarray, shape (n_windows, n_channels)
        Gain along the axis (the responses' unit per tesla: V/T).
    sd_pos : ndarray, shape (n_windows, n_channels)
        Position sd (m, RMS per axis).
    rel_residual, misfit, noise_ratio : ndarray, shape (n_windows, n_channels)
        Relative residual ``|y - y_hat| / |y|``, misfit (the window's chi-square over its
        prediction: about 1 for a good fit) and window noise over its running baseline (about 1
        in a steady recording); all dimensionless, NaN where not made.
    status, reason : list of list of str
        Per window and channel, as track.tsv's columns.
    head : ndarray, shape (n_windows, 7) | None
        With ``rigid``, the rigid motion p -> R p + t of the array, as head.tsv's columns but in m
        and rad: the displacement of the array's centroid c0, R c0 + t - c0 (m; not t), the
        rotation vector of R (axis x angle, rad) and the RMS distance of the sensors from the rigid
        fit (m); NaN where fewer than three sensors were updated.
    ok, updates : int
        Channel updates ``ok``, and in all.
    warnings : list of str
        Faulty coils and channels, a shortened track.
    """

    channels: list
    time: np.ndarray
    positions: np.ndarray
    orientations: np.ndarray
    gains: np.ndarray
    sd_pos: np.ndarray
    rel_residual: np.ndarray
    misfit: np.ndarray
    noise_ratio: np.ndarray
    status: list
    reason: list
    ok: int
    updates: int
    warnings: list = field(default_factory=list)
    head: Optional[np.ndarray] = None

    def __repr__(self):
        return f"<Track | {len(self.channels)} channels, {len(self.time)} windows, {self.ok} of {self.updates} ok>"


@dataclass(repr=False)
class Design(_Named):
    """What :func:`coilcal.design` predicts, per channel (design.tsv's columns in SI units).

    Attributes
    ----------
    channels, sensors : list of str
        The predicted channels and their sensors.
    positions : ndarray, shape (n, 3)
        Positions (m).
    orientations : ndarray, shape (n, 3)
        Unit sensitive axes.
    gains : ndarray, shape (n,)
        Gains (V/T).
    sd_pos : ndarray
        Cramér–Rao bound of the position (m, RMS per axis); ``inf`` where unbounded.
    sd_angle : ndarray
        Of the axis (rad).
    sd_gain : ndarray
        Of the gain (relative: 0.01 is 1 %).
    condition : ndarray
        Condition number of each channel's linearised problem (dimensionless; parameters in the
        solver's units: position in reference radii, gains relative).
    rank, params : ndarray of int
        Rank of its linearised system and its number of parameters (3 + 3 per channel).
    status : list of str
        ``ok`` or ``unidentifiable``.
    note : list of (str | None)
        Why.
    currents : ndarray
        Current (A) of each single coil at the peak field.
    designed : int
        How many designed excitations were added to the single coils.
    peak_points : str
        ``"given"``, ``"sphere"`` or ``"channels"``.
    worst : tuple
        The worst ``ok`` sd_pos (m), sd_angle (rad), sd_gain (relative).
    ranking : dict | None
        With ``suggest`` or ``candidates``: ``candidates`` (best first), ``worst_sd_pos`` (m),
        ``worst_sd_angle`` (rad), ``worst_sd_gain`` (relative), each with that candidate added, and
        ``unidentifiable`` (how many channels it leaves unidentifiable).
    """

    channels: list
    sensors: list
    positions: np.ndarray
    orientations: np.ndarray
    gains: np.ndarray
    sd_pos: np.ndarray
    sd_angle: np.ndarray
    sd_gain: np.ndarray
    condition: np.ndarray
    rank: np.ndarray
    params: np.ndarray
    status: list
    note: list
    currents: object = None
    designed: object = None
    peak_points: Optional[str] = None
    worst: object = None
    ranking: Optional[dict] = None

    def __repr__(self):
        return f"<Design | {sum(s == 'ok' for s in self.status)} of {len(self.status)} channels identifiable>"


@dataclass(repr=False)
class MappingDesign(_Named):
    """The placements :func:`coilcal.design_mapping` chose (design_mapping.tsv's columns).

    Attributes
    ----------
    order : list of int
        Indices into the candidate placements, in the order chosen.
    placements : list of str
        Their names.
    positions : ndarray, shape (count, 3)
        Each placement's centre: the mean position of its readings (m).
    readings : list of int
        Readings per placement.
    d_ratio, a_ratio : ndarray
        (det M_k / det M_all)^(1/n) (0 while singular) and tr M_k^-1 / tr M_all^-1 (``inf`` while
        singular) after each step; dimensionless.
    coefficients : int
        Coefficients per coil, n = lmax (lmax + 2).
    origin : ndarray, shape (3,)
        Expansion origin (m).
    radius : float
        The largest distance of a candidate reading from the origin (m), by which the information
        is scaled.
    candidates : int
        How many candidate placements.
    """

    order: list
    placements: list
    positions: np.ndarray
    readings: list
    d_ratio: np.ndarray
    a_ratio: np.ndarray
    coefficients: object = None
    origin: object = None
    radius: object = None
    candidates: object = None

    def __repr__(self):
        return f"<MappingDesign | {len(self.order)} of {self.candidates} placements>"


@dataclass(repr=False)
class GeometryFit(_Named):
    """What :func:`coilcal.fit_geometry` refined, per coil in the model's order.

    Attributes
    ----------
    coils, status : list of str
        Coils and ``refined``, ``poor-fit`` or why it was kept.
    messages : list of (str | None)
        Why.
    readings : list of int
        Readings used per coil.
    shift, sd_shift : ndarray
        Length of the coil's translation and its sd (m, the sd RMS over axes); NaN sd where not
        refined.
    tilt, sd_tilt : ndarray
        Rotation angle of the coil and its sd (rad).
    moment_change : ndarray
        Relative change of turns x area (0.01 is 1 %).
    nrmse_before, nrmse_after : ndarray
        Normalised RMS error of the coil's model against the mapping (relative).
    model_error : ndarray
        Relative RMS error of the coil's field model as refined (``model_error`` of geometry.json,
        0.01 is 1 %).
    condition : ndarray
        Condition number of each coil's fit (dimensionless).
    refined, poor : int
        Counts.
    geometry : str
        The refined model as the text of ``geometry.json`` (the bytes ``coilcal fit-geometry -o``
        writes).
    describe : str
        One line saying what the refined model is.
    """

    coils: list
    status: list
    messages: list
    readings: object
    shift: np.ndarray
    tilt: np.ndarray
    moment_change: np.ndarray
    sd_shift: np.ndarray
    sd_tilt: np.ndarray
    nrmse_before: np.ndarray
    nrmse_after: np.ndarray
    model_error: np.ndarray
    condition: np.ndarray
    refined: int
    poor: int
    geometry: str
    describe: Optional[str] = None

    def __repr__(self):
        return f"<GeometryFit | {self.refined} of {len(self.coils)} coils refined>"


@dataclass(repr=False)
class SelfCalibrationReport(_Named):
    """How :func:`coilcal.self_calibrate`'s fit went.

    Attributes
    ----------
    iterations : int
        Levenberg-Marquardt iterations.
    converged : bool
        Whether the cost stopped decreasing within the tolerance.
    references, fitted, unknowns : int
        Reference channels, channels fitted, and the unknowns of the joint fit.
    residual_sd : float
        The sd of the weighted residuals, sqrt(rho' rho / (n - p)): dimensionless, in units of the
        responses' sd when they are known (about 1 for a fit at the noise), else relative to each
        channel's RMS response of its kind.
    references_consistent : bool | None
        Whether each reference freed in turn landed within its given geometry; None where not checked.
    informed : int
        Coefficients the mapping model's covariance informed (0: the model, if any, was a start only).
    prior_scale : float
        The factor on the mapping model's sd that the array's responses asked (nan when none informed).
    fitted_currents : int
        The designed excitations' coil currents fitted as unknowns (with ``current_sd``; 0 otherwise).
    """

    iterations: int
    converged: bool
    references: int
    fitted: int
    unknowns: int
    residual_sd: float
    references_consistent: Optional[bool] = None
    informed: int = 0
    prior_scale: float = float("nan")
    fitted_currents: int = 0

    def __repr__(self):
        return f"<SelfCalibrationReport | {self.iterations} iterations, converged {self.converged}>"


class SelfCalibration(NamedTuple):
    """:func:`coilcal.self_calibrate`'s result (unpacks as ``cal, model, report``)."""

    calibration: object
    model: object
    report: SelfCalibrationReport
