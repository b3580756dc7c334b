"""Tracking of a moving array from a multiplexed recording."""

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
    recording : dict
        ``data`` (n_channels, n_samples; V), ``sfreq`` (Hz), ``channels`` and ``schedule`` (a list of
        dicts with ``name``, ``start``, ``stop``, ``frequency``, ``amplitude``, ``phase``), as
        :func:`read_recording` returns.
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
        False-alarm probability of each window's residual test.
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
    verbose : bool | str | int | None
        Control verbosity of the logging output.

    Returns
    -------
    track : Track
        ``channels`` (the tracked ones), ``time`` (n_windows,; s, window centres), ``positions`` and
        ``orientations`` (n_windows, n_channels, 3), ``gains``, ``sd_pos``, ``rel_residual``,
        ``misfit``, ``noise_ratio`` (n_windows, n_channels), ``status`` and ``reason`` (lists of lists
        of str, as track.tsv's columns), ``warnings`` (list of str), ``ok`` and ``updates`` (counts);
        with ``rigid``, ``head`` (n_windows, 7): translation (m), rotation vector (rad) and RMS
        residual (m), NaN where fewer than three sensors were updated.
    """
    sched = []
    for d in recording["schedule"]:
        try:
            sched.append((str(d["name"]), float(d["start"]), float(d["stop"]), float(d["frequency"]),
                          float(d["amplitude"]), float(d.get("phase", 0.0))))
        except KeyError as e:
            raise ValueError(f"schedule entry {d!r} has no {e}") from None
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
