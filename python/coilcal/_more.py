"""Lock-in detection, excitation design, dipole localization and comparison."""

import os
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from . import Responses as _Responses, _coilcal
from ._logging import logger, step as _step, use_log_level


def _f2(a, name, cols=None):
    from . import _f2

    return _f2(a, name, cols)


_DRIVE_KEYS = ("name", "start", "stop", "frequency", "amplitude", "phase")

#: The most windows :func:`schedule` makes (a larger count is a unit slip: a step in ms for s).
MAX_WINDOWS = 1_000_000


def _drive_dicts(tuples):
    return [dict(zip(_DRIVE_KEYS, d)) for d in tuples]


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
        (list of dicts with ``name``, ``start`` and ``stop`` (s from the first sample),
        ``frequency`` (Hz), ``amplitude`` (A), ``phase`` (rad)), the arguments of :func:`lockin`
        (which also takes this dict whole as its ``data``).
    """
    r = _coilcal.read_recording(os.fspath(fname))
    r["schedule"] = _drive_dicts(r["schedule"])
    return r


def read_schedule(fname):
    """Read the drive schedule of a recording from its JSON sidecar alone (docs/FORMATS.md, "Raw recordings").

    The sidecar's own checks are made (those that need the samples aside), as ``coilcal calibrate
    --drives`` reads it; the ``.npy`` is not read.

    Parameters
    ----------
    fname : path-like
        ``NAME.json``, or the ``NAME.npy`` beside it.

    Returns
    -------
    schedule : list of dict
        One dict per excitation: ``name``, ``start`` and ``stop`` (s from the first sample),
        ``frequency`` (Hz), ``amplitude`` (A) and ``phase`` (rad), as :func:`read_recording`'s.
    """
    return _drive_dicts(_coilcal.read_drives(os.fspath(fname))[1])


def _number(d, key, where, default=None):
    if key not in d:
        if default is not None:
            return default
        raise ValueError(f"{where} has no {key!r} (a drive needs name, frequency and amplitude; start, stop "
                         f"and phase are optional)" if key in ("name", "frequency", "amplitude") else
                         f"{where} has no {key!r}")
    try:
        x = float(d[key])
    except (TypeError, ValueError):
        raise TypeError(f"{where}[{key!r}] must be a number, got {d[key]!r}") from None
    return x


def _drive_list(drives, name):
    """Drives as dicts, from a list of mappings or a sidecar path."""
    if isinstance(drives, (str, os.PathLike)):
        return read_schedule(drives)
    if isinstance(drives, dict) or not hasattr(drives, "__iter__"):
        raise TypeError(f"{name} must be a list of dicts (name, start, stop, frequency, amplitude, phase) or "
                        f"the path of a recording's sidecar, got {type(drives).__name__}")
    out = []
    for i, d in enumerate(drives):
        if not hasattr(d, "keys"):
            raise TypeError(f"{name}[{i}] must be a dict with name, start, stop, frequency, amplitude (and "
                            f"phase), got {type(d).__name__} {d!r}")
        out.append(d)
    return out


def _schedule_tuples(schedule, name="schedule"):
    out = []
    for i, d in enumerate(_drive_list(schedule, name)):
        where = f"{name}[{i}]"
        if "name" not in d:
            raise ValueError(f"{where} has no 'name'")
        out.append((str(d["name"]), _number(d, "start", where), _number(d, "stop", where),
                    _number(d, "frequency", where), _number(d, "amplitude", where),
                    _number(d, "phase", where, 0.0)))
    return out


def _seconds(x, name):
    try:
        x = float(x)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a time in s, got {x!r}") from None
    if not (np.isfinite(x) and 0 < x <= 86400):
        raise ValueError(f"{name} must be a time in s above 0 and at most 86400 (a day), got {x}")
    return x


def _windows(drives, duration, window, step, name="drives"):
    """(drive index, window index, (name, start, stop, frequency, amplitude, phase), drive name) per window."""
    drives = _drive_list(drives, name)
    if duration is not None:
        duration = _seconds(duration, "duration")
    if window is None:
        if step is not None:
            raise ValueError("step is the time between window starts and needs window (s)")
    else:
        window = _seconds(window, "window")
        step = window if step is None else _seconds(step, "step")
    out = []
    for i, d in enumerate(drives):
        where = f"{name}[{i}]"
        if "name" not in d:
            raise ValueError(f"{where} has no 'name'")
        nm = str(d["name"])
        f, a = _number(d, "frequency", where), _number(d, "amplitude", where)
        ph = _number(d, "phase", where, 0.0)
        t0 = _number(d, "start", where, 0.0)
        if "stop" in d:
            t1 = _number(d, "stop", where)
        elif duration is not None:
            t1 = duration
        else:
            raise ValueError(f"{where} ({nm}) has no 'stop': give duration (s), the recording's length")
        if window is None:
            out.append((i, 0, (nm, t0, t1, f, a, ph), nm))
            continue
        n = int(np.floor((t1 - t0 - window) / step + 1e-9)) + 1
        if n < 1:
            raise ValueError(f"window={window:g} s is longer than drive {nm}, on from {t0:g} to {t1:g} s")
        if len(out) + n > MAX_WINDOWS:
            raise ValueError(f"window={window:g} s every step={step:g} s makes more than {MAX_WINDOWS} windows: "
                             "are they in seconds?")
        for k in range(n):
            s0 = t0 + k * step
            out.append((i, k, (f"{nm}@{k}", s0, min(s0 + window, t1), f, a, ph), nm))
    return out


def schedule(drives, duration=None, *, window=None, step=None):
    """A drive schedule for :func:`lockin`, optionally cut into (sliding) windows.

    Parameters
    ----------
    drives : list of dict | path-like
        One dict per drive: ``name``, ``frequency`` (Hz), ``amplitude`` (A), ``phase`` (rad, default
        0) of the current ``amplitude * sin(2 pi frequency t + phase)``, t in s from the recording's
        first sample, and optionally ``start`` and ``stop`` (s; default 0 and ``duration``); or the
        path of a recording's sidecar (``NAME.json``), whose drives are read (:func:`read_schedule`).
    duration : float | None
        The recording's length (s): the ``stop`` of every drive that gives none.
    window : float | None
        Window length (s). None: one entry per drive over the time it is on (the sidecar's layout).
    step : float | None
        Time between the starts of one drive's windows (s); ``window`` when None (windows side by
        side). A step below ``window`` makes overlapping windows, which :func:`lockin` fits in turn.

    Returns
    -------
    schedule : list of dict
        ``name``, ``start``, ``stop`` (s), ``frequency`` (Hz), ``amplitude`` (A), ``phase`` (rad) per
        entry, drives in the order given, each drive's windows in time order. Window k of drive
        ``NAME`` is named ``NAME@k`` (k from 0) and runs from ``start + k * step`` for ``window`` s;
        its ``phase`` is the drive's (it refers to the recording's first sample). This is the list a
        sidecar's ``excitations`` holds: written as one, ``coilcal lockin`` reads the same windows
        (with ``step`` below ``window``, only windows that do not overlap may share a sidecar).

    Examples
    --------
    Eight coils driven together for 60 s, in 0.25 s windows (1920 entries)::

        drives = [dict(name=f"coil{c:02d}", frequency=11.0 + 4 * c, amplitude=0.01) for c in range(8)]
        sched = coilcal.schedule(drives, duration=60.0, window=0.25)
    """
    return _drive_dicts([w[2] for w in _windows(drives, duration, window, step)])


def _is_raw(x):
    return hasattr(x, "get_data") and hasattr(x, "info") and hasattr(x, "ch_names")


def _from_raw(raw, channels, nominal_gain):
    """(data, sfreq, names) of a Raw's channels: tesla channels times ``nominal_gain`` when given."""
    from mne.io.constants import FIFF

    names = list(raw.ch_names) if channels is None else [str(c) for c in channels]
    missing = [n for n in names if n not in raw.ch_names]
    if missing:
        raise ValueError(f"channels names channels that are not in the Raw: {missing[:10]}")
    picks = [raw.ch_names.index(n) for n in names]
    data = raw.get_data(picks=picks)
    if nominal_gain is not None:
        g = float(nominal_gain)
        if not (np.isfinite(g) and g > 0):
            raise ValueError(f"nominal_gain must be a positive gain in V/T, got {nominal_gain!r}")
        tesla = np.array([raw.info["chs"][p]["unit"] == FIFF.FIFF_UNIT_T for p in picks], bool)
        data[tesla] *= g
    return data, float(raw.info["sfreq"]), names


@dataclass(eq=False, repr=False)
class LockinResponses(_Responses):
    """The responses :func:`lockin` detects, and how the fit went.

    A :class:`coilcal.Responses` (its subclass: ``channels``, ``excitations``, ``values``, ``sd``: what
    :func:`coilcal.write_responses` writes and :func:`coilcal.calibrate` takes) with the fit's
    diagnostics; each array is (n_channels, n_excitations), one column per schedule entry.

    Attributes
    ----------
    in_phase, quadrature : ndarray
        The amplitudes in phase and in quadrature with the drive, per ampere of it (V/A for data in
        V, T/A for data in T), NaN where a response was set to n/a.
    correlation : ndarray
        Pearson correlation of the fitted drive with the cleaned data (dimensionless, -1 to 1).
    phase_lag : ndarray
        Lag of the channel behind the drive, atan2(-quadrature, in_phase), in **radians**, in
        (-pi, pi].
    residual_rms : ndarray
        RMS of the fit's residual over the window (the data's unit: V, or T; not per ampere).
    phases : dict | list of dict
        Per channel and drive frequency, the columns of ``NAME_phase.tsv`` (``frequency`` in Hz,
        ``phase_deg`` and ``phase_sd_deg`` in **degrees**, ``excitations`` a count, ``projected``
        bool, ``chi2`` dimensionless); with overlapping windows, one such dict per pass (see
        :func:`lockin`).
    frequency_response : dict | list of dict
        Per channel, the columns of ``NAME_frequency_response.tsv`` (``cutoff`` and ``cutoff_sd`` in
        Hz, NaN for an instant sensor; ``latency`` in s; ``frequencies`` a count, ``chi2``
        dimensionless, ``corrected`` bool); one per pass with overlapping windows.
    inconsistent_phase : list of (str, float)
        (channel, frequency in Hz) pairs set to NaN for a phase that depends on the coil.
    drive : list of str
        The drive of each column (its name without the ``@k`` of a window).
    window_index : ndarray of int
        The window of each column within its drive (0 without windows).
    time : ndarray
        The centre of each column's window (s from the first sample).
    """

    in_phase: np.ndarray = None
    quadrature: np.ndarray = None
    correlation: np.ndarray = None
    phase_lag: np.ndarray = None
    residual_rms: np.ndarray = None
    phases: object = None
    frequency_response: object = None
    inconsistent_phase: list = field(default_factory=list)
    drive: list = field(default_factory=list)
    window_index: np.ndarray = None
    time: np.ndarray = None

    def window(self, k):
        """The responses of every drive's window ``k``, as a :class:`coilcal.Responses` whose
        excitations are the drives' names (what :func:`coilcal.calibrate` takes for single coils).

        Parameters
        ----------
        k : int
            The window (0 is each drive's first); a drive with fewer windows is left out.

        Returns
        -------
        responses : Responses
            Values and sd (V/A or T/A) of those columns.
        """
        from . import Responses

        cols = np.flatnonzero(self.window_index == int(k))
        if cols.size == 0:
            raise IndexError(f"no drive has a window {k} (the most is {int(self.window_index.max()) + 1})")
        return Responses(channels=list(self.channels), excitations=[self.drive[j] for j in cols],
                         values=self.values[:, cols].copy(),
                         sd=None if self.sd is None else self.sd[:, cols].copy())

    def __repr__(self):
        n = int(self.window_index.max()) + 1 if self.window_index is not None and len(self.window_index) else 0
        return (f"<LockinResponses | {len(self.channels)} channels x {len(self.excitations)} excitations, "
                f"{len(dict.fromkeys(self.drive))} drives, up to {n} windows each>")


def lockin(
    data,
    sfreq=None,
    schedule=None,
    channels=None,
    *,
    window=None,
    step=None,
    nominal_gain=None,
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

    With ``window`` (and ``step``), every drive is cut into windows (:func:`schedule`), each one
    detected as an excitation of its own: a response per drive and window. Windows of one drive
    that overlap (``step < window``) cannot be one fit (two excitations at one frequency at once), so
    they are fitted in ``ceil(window / step)`` passes of windows that do not, each pass the lock-in
    of the command line on the schedule of its windows; every pass fits its own phases and frequency
    responses.

    Parameters
    ----------
    data : array-like, shape (n_channels, n_samples) | mne.io.Raw | dict
        The samples (V, or T), or an :class:`mne.io.Raw` (channel names from ``raw.ch_names``,
        ``sfreq`` from ``raw.info["sfreq"]``, the data in each channel's unit: T for magnetometers,
        V for others; see ``nominal_gain``), or a dict as :func:`read_recording` returns (``data``,
        ``sfreq``, ``channels``, ``schedule``).
    sfreq : float | None
        Sampling frequency (Hz); from the Raw or the dict when None. With a Raw, a list given here
        is taken as the ``schedule``.
    schedule : list of dict | path-like
        One dict per excitation: ``name``, ``start`` and ``stop`` (s from the first sample; default
        0 and the end of the data), ``frequency`` (Hz), ``amplitude`` (A) and ``phase`` (rad,
        default 0) of the drive current
        ``amplitude * sin(2 pi frequency t + phase)``, as :func:`schedule` builds; or the path of a
        recording's JSON sidecar, whose excitations are read (:func:`read_schedule`).
    channels : list of str | None
        Channel names; ``ch000``, ``ch001``, ... when None. With a Raw: the channels to read
        (default every channel).
    window : float | None
        Cut every drive into windows of this length (s); None: one response per schedule entry.
    step : float | None
        Time between the starts of one drive's windows (s; default ``window``).
    nominal_gain : float | None
        With a Raw, the gain (V/T) its tesla channels were scaled with: their data are multiplied by
        it, so that the responses are in V/A as from the recording's volts (and the calibration's
        gains in V/T). None: the responses of tesla channels are in T/A (gains near 1).
    line_frequency : float | None
        Mains frequency to fit and remove (Hz), or None.
    harmonics : int
        Mains harmonics fitted (1 = the fundamental only).
    slope : bool
        Fit a linear drift over each window.
    allow_line_collision : bool
        Accept drives at the mains frequency or a fitted harmonic (their responses include the pickup).
    min_correlation : float | None
        Set to NaN the responses whose correlation with the drive is below this (a Pearson
        correlation, dimensionless, from -1 to 1; the paper used 0.9).
    amplitude_slope : "auto" | "on" | "off"
        When each drive's amplitude slope is fitted, so that a response that changes across the
        window (a moving array) does not leak into the other drives (the response is then the one
        at the window's centre): ``"auto"`` in windows where several drives are on together only.
    max_phase_spread : float
        A channel whose coils at one drive frequency see it at phases more than this far apart (RMS,
        **degrees**, above 0 and at most 90) and significantly so has its responses there set to NaN
        (a cross-axis projection error).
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
    responses : LockinResponses
        Amplitudes per unit drive amplitude (V/A for single coils and data in V, T/A for data in
        T) with their standard errors (same unit) in ``sd``, a
        :class:`coilcal.Responses` in all but name (write it, calibrate with it), with the fit's
        diagnostics; ``window(k)`` gives every drive's window ``k`` under the drives' names.
    """
    if nominal_gain is not None and not _is_raw(data):
        raise ValueError("nominal_gain scales the tesla channels of an mne.io.Raw; scale an array of data yourself")
    if isinstance(data, dict):
        rec = data
        try:
            data = rec["data"]
        except KeyError:
            raise ValueError("a recording dict needs data, sfreq, channels and schedule (read_recording)") from None
        sfreq = rec.get("sfreq") if sfreq is None else sfreq
        schedule = rec.get("schedule") if schedule is None else schedule
        channels = rec.get("channels") if channels is None else channels
    elif _is_raw(data):
        if schedule is None and sfreq is not None and not isinstance(sfreq, (int, float, np.number)):
            sfreq, schedule = None, sfreq
        arr, fs, channels = _from_raw(data, channels, nominal_gain)
        if sfreq is not None and float(sfreq) != fs:
            raise ValueError(f"sfreq={sfreq} differs from the Raw's info['sfreq'] = {fs} Hz: leave sfreq out")
        data, sfreq = arr, fs
    if sfreq is None:
        raise ValueError("give sfreq (Hz) with an array of data")
    if schedule is None:
        raise ValueError("give the schedule: a list of dicts (coilcal.schedule) or a recording's sidecar path")
    data = _f2(data, "data")
    if data.shape[0] > data.shape[1]:
        raise ValueError(f"data has shape {data.shape}: more channels than samples; data must be "
                         f"(n_channels, n_samples) (transposed? give data.T)")
    if channels is None:
        channels = [f"ch{i:03d}" for i in range(data.shape[0])]
    channels = [str(c) for c in channels]
    if len(channels) != data.shape[0]:
        raise ValueError(f"data has {data.shape[0]} rows for {len(channels)} channels: data must be "
                         f"(n_channels, n_samples)")
    if window is None and step is not None:
        raise ValueError("step is the time between window starts and needs window (s)")
    entries = _windows(schedule, data.shape[1] / float(sfreq), window, step, name="schedule")
    passes = 1
    if window is not None:
        w, st = float(window), float(window if step is None else step)
        passes = max(1, int(np.ceil(w / st - 1e-9)))
    args = (line_frequency, int(harmonics), bool(slope), bool(allow_line_collision), min_correlation,
            str(amplitude_slope), float(max_phase_spread), bool(frequency_response), float(latency),
            float(reference_frequency))
    n_ch, n_ex = data.shape[0], len(entries)
    tables = {k: np.full((n_ch, n_ex), np.nan) for k in
              ("values", "sd", "in_phase", "quadrature", "correlation", "phase_lag", "residual_rms")}
    has_sd = True
    phases, responses, inconsistent, low, seen = [], [], [], 0, set()
    with use_log_level(verbose):
        what = f"{len(entries)} excitations" + (f" ({passes} passes)" if passes > 1 else "")
        with _step(f"Lock-in of {n_ch} channels, {what}"):
            for p in range(passes):
                cols = [j for j, e in enumerate(entries) if e[1] % passes == p]
                if not cols:
                    continue
                r = _coilcal.lockin(data, float(sfreq), channels, [entries[j][2] for j in cols], *args)
                for k, table in tables.items():
                    if k == "sd" and r["sd"] is None:
                        has_sd = False
                        continue
                    table[:, cols] = r[k]
                phases.append(r["phases"])
                responses.append(r["frequency_response"])
                inconsistent.extend(x for x in r["inconsistent_phase"] if tuple(x) not in seen)
                seen.update(tuple(x) for x in r["inconsistent_phase"])
                low += len(r["low_correlation"])
                for warning in r["warnings"]:
                    logger.warning(f"warning: {warning}")
        if low:
            logger.warning(f"warning: {low} responses below min_correlation set to NaN")
    one = passes == 1
    return LockinResponses(
        channels=channels, excitations=[e[2][0] for e in entries], values=tables["values"],
        sd=tables["sd"] if has_sd else None, in_phase=tables["in_phase"], quadrature=tables["quadrature"],
        correlation=tables["correlation"], phase_lag=tables["phase_lag"], residual_rms=tables["residual_rms"],
        phases=phases[0] if one else phases, frequency_response=responses[0] if one else responses,
        inconsistent_phase=inconsistent, drive=[e[3] for e in entries],
        window_index=np.array([e[1] for e in entries], int),
        time=np.array([(e[2][1] + e[2][2]) / 2 for e in entries], float),
    )


def currents(model, components=None, peak=0.5e-9, *, points=None, max_current=None, verbose=None):
    """Coil currents that make homogeneous and gradient fields (Eq. 7), as ``coilcal currents``.

    ``design_currents`` is another name of this function.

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
        One named pattern per component (``vsh_l1_m0``, ...), currents in A; ``purity`` (per
        pattern, the share of the field energy in the wanted component, 0 to 1), ``max_current``
        (per pattern, its largest absolute current, A) and ``condition`` (of the energy-scaled coil
        coefficient matrix, dimensionless) are attributes of it too.
    """
    from . import Excitations

    pts = None if points is None else _f2(points, "points", 3)
    with use_log_level(verbose):
        r = _coilcal.design_currents(model._m, components or "l1,l2", float(peak), pts, max_current)
        logger.info(f"    condition number of B: {r['condition']:.3e}")
    out = Excitations(names=r["names"], coils=r["coils"], currents=r["currents"])
    out.purity, out.max_current, out.condition = r["purity"], r["max_current"], r["condition"]
    return out


#: The former name of :func:`currents`.
design_currents = currents


def basis(points, lmax):
    """The VSH basis fields at points, as ``coilcal basis`` (bfieldtools "energy" convention, R = 1 m).

    Parameters
    ----------
    points : array-like, shape (n_points, 3)
        Where (m, relative to the expansion origin).
    lmax : int
        Highest degree l (1 to 60).

    Returns
    -------
    fields : ndarray, shape (n_points, lmax * (lmax + 2), 3)
        Basis field k at each point (T per unit coefficient), k = l**2 - 1 + (m + l).
    degrees : list of (int, int)
        (l, m) of each k.

    See Also
    --------
    Model.basis : the same about a model's origin.
    """
    if isinstance(lmax, bool) or not hasattr(lmax, "__index__"):
        raise TypeError(f"lmax must be an int, got {type(lmax).__name__}")
    return _coilcal.basis(_f2(points, "points", 3), int(lmax))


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
        Goodness of fit (dimensionless, 0..1).
    sd_pos : ndarray, shape (n,)
        One-sigma position uncertainty (m, RMS over axes); NaN with no degrees of freedom.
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
        Report a source as not localized below this goodness of fit (dimensionless, 0 to 1).
    exclude : list of str | None
        Channels to leave out.
    reject_outliers : float | None
        As ``coilcal localize --reject-outliers K``: after each fit, drop the channel with the
        largest residual if it exceeds K times the RMS residual, and fit again (down to 12
        channels). K (dimensionless) must be above 1; 3 to 5 is usual. The dropped channels are in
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
    """Summary of one error over the ``ok`` records of a :class:`Comparison`.

    Attributes
    ----------
    mean, rms, max : float
        Arithmetic mean, root mean square and largest value, in the error's unit (m for
        ``position_stats``, rad for ``angle_stats``, relative for ``gain_stats``); NaN with no
        values.
    count : int
        Number of values.
    """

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
        Position error ``|T(r_est) - r_ref|`` (m, T the alignment), NaN where unknown.
    angle : ndarray, shape (n,)
        Angle between the (aligned) estimated and the reference axis, or moment direction for
        dipoles (rad, 0 to pi); NaN where either has none.
    gain : ndarray, shape (n,)
        Relative gain error ``|g_est - g_ref| / |g_ref|`` (unsigned; the moment's size for
        dipoles); NaN where either has none.
    status : list of str
        The estimate's status of each record.
    position_stats, angle_stats, gain_stats : Stats
        (mean, rms, max, count) over the ``ok`` records (m, rad, relative).
    rotation : ndarray, shape (3, 3)
        The alignment's rotation (identity without ``align``).
    translation : ndarray, shape (3,)
        Its translation (m).
    scale : float
        Its scale (dimensionless; 1 without ``align="similarity"``).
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
        Per matched record ``names``, ``position`` (m), ``angle`` (rad), ``gain`` (relative,
        unsigned) errors and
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
