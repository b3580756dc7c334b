"""Tracking of a moving array from a multiplexed recording."""

import os

import numpy as np

from . import _coilcal
from ._logging import logger, step as _step, use_log_level


def track(
    model,
    calibration,
    recording,
    *,
    window=1.0,
    step=0.1,
    update="lm",
    prior="none",
    process_noise=1e-3,
    axis_noise=1e-2,
    false_alarm=1e-3,
    line_frequency=50.0,
    harmonics=3,
    rigid=False,
    frequency_response=None,
    schedule=None,
    nominal_gain=None,
    verbose=None,
):
    """Track every calibrated channel window by window, as ``coilcal track``.

    Every coil is driven at once at its own frequency; each window's lock-in gives the responses, and
    each sensor's position and vector gains are updated from the previous estimate. Every window is
    checked against the calibration and the drives: a faulty coil or channel is named in the
    warnings and its rows are not ``ok``.

    Parameters
    ----------
    model : Model
        The coil models.
    calibration : Calibration
        The array's calibration (the start of every channel; channels not ``ok`` are not tracked).
    recording : dict | mne.io.Raw | path-like
        ``data`` (n_channels, n_samples; V), ``sfreq`` (Hz), ``channels`` and ``schedule`` (a list of
        dicts with ``name``, ``start`` and ``stop`` in s, ``frequency`` in Hz, ``amplitude`` in A,
        ``phase`` in rad), as :func:`read_recording` returns; or the path of the ``.npy``; or an
        :class:`mne.io.Raw` (names from ``raw.ch_names``, ``sfreq`` from its info) with ``schedule``.
    window, step : float
        Window length and the step between windows (s).
    update : "lm" | "first-order"
        Levenberg-Marquardt iterations of the full models, or Eqs. 5-6 about the previous position.
    prior : "none" | "position" | "velocity"
        The motion prior (a Kalman filter per sensor).
    process_noise : float
        The prior's q (m/sqrt(s) for a random walk, m/s^(3/2) for white acceleration).
    axis_noise : float
        The random walk of every vector gain relative to its size (rad/sqrt(s)).
    false_alarm : float
        False-alarm probability of each window's residual test (0 to 1).
    line_frequency : float | None
        Mains frequency fitted out of every window (Hz), or None.
    harmonics : int
        Its harmonics fitted too.
    rigid : bool
        Also return the rigid head movement after every window.
    frequency_response : path-like | dict | None
        Each channel's first-order response, so that sensors that lag their drives are read at DC as
        the calibration's gains are: a ``NAME_frequency_response.tsv`` from ``coilcal lockin``, or the
        ``frequency_response`` of :func:`lockin`'s result (``channel``, ``cutoff`` in Hz with NaN for
        an instant sensor, ``latency`` in s). None: instant sensors.
    schedule : list of dict | path-like | None
        The drives (as :func:`lockin` takes them, e.g. a sidecar's path); needed with a Raw, and
        replaces a dict's own.
    nominal_gain : float | None
        With a Raw, the gain (V/T) its tesla channels were scaled with: their data are multiplied by
        it, so that the gains tracked are in V/T as the calibration's.
    verbose : bool | str | int | None
        Control verbosity of the logging output.

    Returns
    -------
    track : Track
        ``channels`` (the tracked ones), ``time`` (n_windows,; s, window centres), ``positions`` (m)
        and ``orientations`` (unit axes) (n_windows, n_channels, 3), ``gains`` (V/T), ``sd_pos`` (m,
        RMS per axis), ``rel_residual``, ``misfit``, ``noise_ratio`` (dimensionless) (n_windows,
        n_channels), ``status`` and ``reason`` (lists of lists of str, as track.tsv's columns),
        ``warnings`` (list of str), ``ok`` and ``updates`` (counts); with ``rigid``, ``head``
        (n_windows, 7): the displacement of the array's centroid R c0 + t - c0 (m, not the
        translation t of p -> R p + t), the rotation vector of R (axis x angle, rad) and the RMS
        distance of the sensors from the rigid fit (m), as head.tsv's columns but in m and rad; NaN
        where fewer than three sensors were updated.
    """
    from ._more import _from_raw, _is_raw, _schedule_tuples, read_recording

    if isinstance(recording, (str, os.PathLike)):
        recording = read_recording(recording)
    if _is_raw(recording):
        if schedule is None:
            raise ValueError("tracking from an mne.io.Raw needs schedule= (the drives, or a sidecar's path)")
        data, sfreq, names = _from_raw(recording, None, nominal_gain)
        recording = dict(data=data, sfreq=sfreq, channels=names, schedule=schedule)
    elif nominal_gain is not None:
        raise ValueError("nominal_gain scales the tesla channels of an mne.io.Raw; scale an array of data yourself")
    elif not isinstance(recording, dict):
        raise TypeError(f"recording must be a dict (read_recording), an mne.io.Raw or a .npy path, got "
                        f"{type(recording).__name__}")
    sched = _schedule_tuples(recording["schedule"] if schedule is None else schedule)
    data = np.ascontiguousarray(recording["data"], dtype=float)
    if frequency_response is None or isinstance(frequency_response, dict):
        fr = frequency_response
        if fr is not None:
            try:
                fr = ([str(c) for c in fr["channel"]], [float(x) for x in fr["cutoff"]],
                      [float(x) for x in fr["latency"]])
            except KeyError as e:
                raise ValueError(f"frequency_response has no {e}: give channel, cutoff and latency") from None
    else:
        fr = _coilcal.read_frequency_response(str(frequency_response))
    with use_log_level(verbose):
        with _step(f"Tracking {data.shape[0]} channels with {len(sched)} drives"):
            r = _coilcal.track(
                model._m, calibration, data, float(recording["sfreq"]), [str(c) for c in recording["channels"]],
                sched, float(window), float(step), str(update), str(prior), float(process_noise),
                float(axis_noise), float(false_alarm), line_frequency, int(harmonics), bool(rigid), fr,
            )
        for w in r["warnings"]:
            logger.warning(f"warning: {w}")
        logger.info(f"    {r['ok']} of {r['updates']} channel updates ok over {len(r['time'])} windows")
    from ._results import Track

    return Track(**r)
