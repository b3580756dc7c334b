"""Lock-in detection, excitation design, dipole localization and comparison."""

import os
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from . import _coilcal
from ._logging import logger, step as _step, use_log_level


def _f2(a, name, cols=None):
    from . import _f2

    return _f2(a, name, cols)


def read_recording(fname):
    """Read a raw recording ``NAME.npy`` with its ``NAME.json`` sidecar (as ``coilcal lockin``).

    Parameters
    ----------
    fname : path-like
        The ``.npy`` file.

    Returns
    -------
    recording : dict
        ``data`` (n_channels, n_samples; V), ``sfreq`` (Hz), ``channels`` (names) and ``schedule``
        (list of dicts with ``name``, ``start``, ``stop``, ``frequency``, ``amplitude``, ``phase``),
        the arguments of :func:`lockin`.
    """
    r = _coilcal.read_recording(os.fspath(fname))
    keys = ("name", "start", "stop", "frequency", "amplitude", "phase")
    r["schedule"] = [dict(zip(keys, d)) for d in r["schedule"]]
    return r


def lockin(
    data,
    sfreq,
    schedule,
    channels=None,
    *,
    line_frequency=50.0,
    harmonics=3,
    slope=True,
    allow_line_collision=False,
    min_correlation=None,
    amplitude_slope="auto",
    max_phase_spread=2.0,
    frequency_response=True,
    latency=0.0,
    reference_frequency=0.0,
    verbose=None,
):
    """Response amplitudes from a raw recording by least-squares lock-in detection, as ``coilcal lockin``.

    Over each drive's window, fits sin and cos at the drive frequency (and any drive on at the same
    time), an offset, a linear drift and mains harmonics. Each response is the amplitude read on the
    channel's own phase at the drive frequency (common to the coils driven there), divided by the
    drive amplitude, and, for a channel that lags its drives, divided by its fitted first-order
    response |H(f)| (read at ``reference_frequency``, DC by default).

    Parameters
    ----------
    data : array-like, shape (n_channels, n_samples)
        The samples (V).
    sfreq : float
        Sampling frequency (Hz).
    schedule : list of dict
        One dict per excitation: ``name``, ``start`` and ``stop`` (s from the first sample),
        ``frequency`` (Hz), ``amplitude`` (A) and ``phase`` (rad, default 0) of the drive current
        ``amplitude * sin(2 pi frequency t + phase)``.
    channels : list of str | None
        Channel names; ``ch000``, ``ch001``, ... when None.
    line_frequency : float | None
        Mains frequency to fit and remove (Hz), or None.
    harmonics : int
        Mains harmonics fitted (1 = the fundamental only).
    slope : bool
        Fit a linear drift over each window.
    allow_line_collision : bool
        Accept drives at the mains frequency or a fitted harmonic (their responses include the pickup).
    min_correlation : float | None
        Set to NaN the responses whose correlation with the drive is below this (the paper used 0.9);
        from -1 to 1.
    amplitude_slope : "auto" | "on" | "off"
        When each drive's amplitude slope is fitted, so that a response that changes across the
        window (a moving array) does not leak into the other drives (the response is then the one
        at the window's centre): ``"auto"`` in windows where several drives are on together only.
    max_phase_spread : float
        A channel whose coils at one drive frequency see it at phases more than this far apart (RMS,
        degrees) and significantly so has its responses there set to NaN (a cross-axis projection
        error).
    frequency_response : bool
        Fit each channel's first-order response (cut-off) to its phases and divide |H(f)| out; False
        keeps the responses at each drive's own frequency.
    latency : float
        The acquisition chain's latency (s), common to every channel, with which the phases are read;
        from 0 to 1.
    reference_frequency : float
        The frequency (Hz) at which the responses are given; 0 is DC.
    verbose : bool | str | int | None
        Control verbosity of the logging output.

    Returns
    -------
    responses : Responses
        Amplitudes (V/A for single coils) with their standard errors in ``sd``; the fit's
        ``in_phase``, ``quadrature``, ``correlation``, ``phase_lag`` and ``residual_rms`` (channels x
        excitations) are attributes of it too, and so are ``phases`` (per channel and drive
        frequency, the columns of ``NAME_phase.tsv``), ``frequency_response`` (per channel, the
        columns of ``NAME_frequency_response.tsv``, cut-off in Hz, NaN for an instant sensor) and
        ``inconsistent_phase`` ((channel, frequency) pairs set to NaN).
    """
    from . import Responses

    data = _f2(data, "data")
    if channels is None:
        channels = [f"ch{i:03d}" for i in range(data.shape[0])]
    sched = []
    for d in schedule:
        try:
            sched.append((str(d["name"]), float(d["start"]), float(d["stop"]), float(d["frequency"]),
                          float(d["amplitude"]), float(d.get("phase", 0.0))))
        except KeyError as e:
            raise ValueError(f"schedule entry {d!r} has no {e}") from None
    with use_log_level(verbose):
        with _step(f"Lock-in of {data.shape[0]} channels, {len(sched)} excitations"):
            r = _coilcal.lockin(data, float(sfreq), [str(c) for c in channels], sched,
                                line_frequency, int(harmonics), bool(slope), bool(allow_line_collision),
                                min_correlation, str(amplitude_slope), float(max_phase_spread),
                                bool(frequency_response), float(latency), float(reference_frequency))
        for w in r["warnings"]:
            logger.warning(f"warning: {w}")
        if r["low_correlation"]:
            logger.warning(f"warning: {len(r['low_correlation'])} responses below min_correlation set to NaN")
    out = Responses(channels=r["channels"], excitations=r["excitations"], values=r["values"], sd=r["sd"])
    for k in ("in_phase", "quadrature", "correlation", "phase_lag", "residual_rms", "phases",
              "frequency_response", "inconsistent_phase"):
        setattr(out, k, r[k])
    return out


def design_currents(model, components=None, peak=0.5e-9, *, points=None, max_current=None, verbose=None):
    """Coil currents that make homogeneous and gradient fields (Eq. 7), as ``coilcal currents``.

    Parameters
    ----------
    model : Model
        The coil models.
    components : str | None
        Wanted VSH components, e.g. ``"l1,l2"`` (default: the 3 homogeneous and 5 gradient fields)
        or ``"l1m0,l2m-1"``.
    peak : float
        Largest field magnitude (T) over ``points``.
    points : array-like, shape (n, 3) | None
        Where the peak is taken (m); 2000 points on the sphere bounding the mapped volume when None.
    max_current : float | None
        Refuse designs needing more than this current (A) in any coil.
    verbose : bool | str | int | None
        Control verbosity of the logging output.

    Returns
    -------
    excitations : Excitations
        One named pattern per component (``vsh_l1_m0``, ...); ``purity`` (share of the field energy in
        the wanted component), ``max_current`` and ``condition`` (of the coil coefficient matrix) are
        attributes of it too.
    """
    from . import Excitations

    pts = None if points is None else _f2(points, "points", 3)
    with use_log_level(verbose):
        r = _coilcal.design_currents(model._m, components or "l1,l2", float(peak), pts, max_current)
        logger.info(f"    condition number of B: {r['condition']:.3e}")
    out = Excitations(names=r["names"], coils=r["coils"], currents=r["currents"])
    out.purity, out.max_current, out.condition = r["purity"], r["max_current"], r["condition"]
    return out


class Dipoles:
    """Localized dipoles (``dipoles.tsv``).

    Attributes
    ----------
    sources : list of str
        Source names.
    positions : ndarray, shape (n, 3)
        Positions (m); NaN where not localized.
    moments : ndarray, shape (n, 3)
        Moments (A m^2).
    gof : ndarray, shape (n,)
        Goodness of fit, 0..1.
    sd_pos : ndarray, shape (n,)
        One-sigma position uncertainty (m).
    status : list of str
        ``ok``, ``side-rule``, ``region-boundary``, ``no-dof`` or ``not-localized``.
    messages : list of (str | None)
        Why a source was not localized.
    rejected : list of list of str
        Per source, the channels rejected as outliers (``localize(reject_outliers=K)``), in the
        order they were dropped; empty lists otherwise.
    """

    def __init__(self, sources, positions, moments, gof, sd_pos, status, messages=None,
                 rejected=None):
        self.sources = list(sources)
        self.positions, self.moments = np.asarray(positions), np.asarray(moments)
        self.gof, self.sd_pos = np.asarray(gof), np.asarray(sd_pos)
        self.status = list(status)
        self.messages = list(messages) if messages is not None else [None] * len(self.sources)
        self.rejected = ([list(r) for r in rejected] if rejected is not None
                         else [[] for _ in self.sources])

    def __len__(self):
        return len(self.sources)

    def __repr__(self):
        return f"<Dipoles | {sum(s == 'ok' for s in self.status)} of {len(self)} ok>"


def read_dipoles(fname):
    """Read a ``dipoles.tsv`` (written by ``coilcal localize``).

    Parameters
    ----------
    fname : path-like
        The file.

    Returns
    -------
    dipoles : Dipoles
        The sources.
    """
    return Dipoles(**_coilcal.read_dipoles(os.fspath(fname)))


def localize(calibration, data, sources=None, *, gain=None, region=None, side="head", min_gof=0.0,
             exclude=None, reject_outliers=None, verbose=None):
    """Fit one magnetic dipole to each column of ``data``, as ``coilcal localize``.

    A grid search over the region, then Levenberg-Marquardt (moment solved linearly).

    Parameters
    ----------
    calibration : Calibration | Channels
        The sensor geometry: the ``ok`` channels of a calibration (its gains), or a channels table's
        nominal geometry (then ``gain`` is required).
    data : array-like, shape (n_channels, n_sources)
        Channel outputs (V) per source, rows in the order of ``calibration``.
    sources : list of str | None
        Source names; ``dip1``, ``dip2``, ... when None.
    gain : float | None
        One gain (V/T) for every channel, overriding the calibrated ones.
    region : array-like, shape (6,) | None
        Search box xmin, ymin, zmin, xmax, ymax, zmax (m); the sensors' box grown by 5 cm when None.
    side : str
        Which of two mirror-image candidates to report: ``"head"``, ``"away"``, ``"best-fit"``, or a
        direction ``"x,y,z"``.
    min_gof : float
        Report a source as not localized below this goodness of fit (0 to 1).
    exclude : list of str | None
        Channels to leave out.
    reject_outliers : float | None
        As ``coilcal localize --reject-outliers K``: after each fit, drop the channel with the
        largest residual if it exceeds K times the RMS residual, and fit again (down to 12
        channels). K must be above 1; 3 to 5 is usual. The dropped channels are in
        ``Dipoles.rejected``.
    verbose : bool | str | int | None
        Control verbosity of the logging output.

    Returns
    -------
    dipoles : Dipoles
        One per source.

    Raises
    ------
    ValueError
        For an option out of range, or fewer than 6 usable channels (a dipole has 6 parameters).
    """
    from . import Calibration, Channels

    data = _f2(data, "data")
    if isinstance(calibration, Calibration):
        names, pos, ori = calibration.channels, calibration.positions, calibration.orientations
        gains = calibration.gains if gain is None else np.full(len(names), float(gain))
        usable = calibration.ok
    elif isinstance(calibration, Channels):
        if gain is None:
            raise ValueError("localizing with a channels table's nominal geometry needs gain=")
        names, pos, ori = calibration.channels, calibration.positions, calibration.orientations
        gains = np.full(len(names), float(gain))
        usable = ~np.asarray(calibration.bad, bool) & np.isfinite(pos).all(1) & np.isfinite(ori).all(1)
    else:
        raise TypeError("calibration must be a Calibration or a Channels table")
    if data.shape[0] != len(names):
        raise ValueError(f"data has {data.shape[0]} rows for {len(names)} channels")
    excluded = set(exclude or ())
    unknown = excluded - set(names)
    if unknown:
        raise ValueError(f"exclude names channels that are not in the geometry: {sorted(unknown)}")
    keep = np.array([u and n not in excluded for n, u in zip(names, usable)], bool)
    if sources is None:
        sources = [f"dip{k + 1}" for k in range(data.shape[1])]
    kept = [n for n, k in zip(names, keep) if k]
    with use_log_level(verbose):
        with _step(f"Localizing {data.shape[1]} sources with {int(keep.sum())} channels"):
            r = _coilcal.localize(
                kept, np.ascontiguousarray(pos[keep]), np.ascontiguousarray(ori[keep]),
                [float(g) for g in gains[keep]], np.ascontiguousarray(data[keep]),
                [str(s) for s in sources],
                None if region is None else [float(x) for x in region], side, float(min_gof),
                None if gain is None else float(gain),
                None if reject_outliers is None else float(reject_outliers),
            )
        for s, st, msg, rej in zip(sources, r["status"], r["messages"], r["rejected"]):
            if rej:
                logger.info(f"{s}: rejected outlier channels {', '.join(rej)}")
            if st != "ok":
                logger.warning(f"{s}: status {st}" + (f": {msg}" if msg else ""))
    return Dipoles(**r)


def _side(x, what):
    from . import Calibration, Channels

    if isinstance(x, Calibration):
        return (list(x.channels), x.positions, x.orientations, [float(g) for g in x.gains], list(x.status))
    if isinstance(x, Channels):
        return (list(x.channels), x.positions, x.orientations, None, None)
    if isinstance(x, Dipoles):
        m = np.linalg.norm(x.moments, axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            axes = x.moments / m[:, None]
        return (list(x.sources), x.positions, axes, [float(v) for v in m], list(x.status))
    raise TypeError(f"{what} must be a Calibration, Channels or Dipoles")


class Stats(NamedTuple):
    """Summary of one error over the ``ok`` records of a :class:`Comparison`."""

    mean: float
    rms: float
    max: float
    count: int


@dataclass
class Comparison:
    """What :func:`compare` found, per matched record and summarised.

    Also readable as a mapping (``c["position_stats"]``), as before it was a class.

    Attributes
    ----------
    names : list of str
        The matched records.
    position : ndarray, shape (n,)
        Position error (m), NaN where unknown.
    angle : ndarray, shape (n,)
        Axis error (rad).
    gain : ndarray, shape (n,)
        Relative gain error (estimated / reference - 1).
    status : list of str
        The estimate's status of each record.
    position_stats, angle_stats, gain_stats : Stats
        (mean, rms, max, count) over the ``ok`` records (m, rad, relative).
    rotation : ndarray, shape (3, 3)
        The alignment's rotation (identity without ``align``).
    translation : ndarray, shape (3,)
        Its translation (m).
    scale : float
        Its scale.
    unmatched, excluded : list of str
        Records with no counterpart, and those left out (status not ``ok``, or no position).
    """

    names: list
    position: np.ndarray
    angle: np.ndarray
    gain: np.ndarray
    status: list
    position_stats: Stats
    angle_stats: Stats
    gain_stats: Stats
    rotation: np.ndarray
    translation: np.ndarray
    scale: float
    unmatched: list = field(default_factory=list)
    excluded: list = field(default_factory=list)

    def __getitem__(self, key):
        if key not in self.__dataclass_fields__:
            raise KeyError(key)
        return getattr(self, key)


def compare(estimated, reference, align="none"):
    """Position, orientation and gain errors of an estimate against a reference, as ``coilcal compare``.

    Records are matched by name; those whose status is not ``ok`` are left out of the alignment and
    the statistics.

    Parameters
    ----------
    estimated : Calibration | Channels | Dipoles
        The estimate.
    reference : Calibration | Channels | Dipoles
        The reference (e.g. the truth, or the CAD).
    align : "none" | "rigid" | "similarity"
        Align the estimate to the reference first (Umeyama).

    Returns
    -------
    comparison : Comparison
        Per matched record ``names``, ``position`` (m), ``angle`` (rad), ``gain`` (relative) errors and
        ``status``; ``position_stats``, ``angle_stats``, ``gain_stats`` as :class:`Stats` (mean, rms,
        max, count) of the ``ok`` records; the alignment ``rotation``, ``translation``, ``scale``;
        ``unmatched`` and ``excluded`` names.
    """
    def arr(side):
        n, p, o, g, s = side
        return (n, np.ascontiguousarray(p, float), None if o is None else np.ascontiguousarray(o, float), g, s)

    r = _coilcal.compare(arr(_side(estimated, "estimated")), arr(_side(reference, "reference")), align)
    for k in ("position_stats", "angle_stats", "gain_stats"):
        mean, rms, mx, count = r[k]
        r[k] = Stats(mean, rms, mx, int(count))
    r["status"] = list(r["status"])
    return Comparison(**r)
