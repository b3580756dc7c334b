"""Design before measuring: predicted accuracy, the placements to map, a drawn coil model refined."""

import os

import numpy as np

from . import _coilcal
from ._logging import logger, step as _step, use_log_level


def _model_arg(model):
    from . import Model

    if isinstance(model, Model):
        return model._m
    if isinstance(model, (str, os.PathLike)):
        return os.fspath(model)
    raise TypeError("model must be a Model (read_model, fit_model) or the path of a model.json or geometry.json")


def _channels_arg(channels):
    """(names, sensors, positions, orientations, gains) of the channels to predict for, leaving out
    the bad ones (Channels) or those not ``ok`` (Calibration), as ``coilcal design`` does."""
    from . import Calibration, Channels

    if isinstance(channels, Calibration):
        keep = [str(s).lower() in ("", "ok", "good", "n/a") for s in channels.status]
        gains = np.asarray(channels.gains, float)
        sensors = list(channels.sensors)
    elif isinstance(channels, Channels):
        keep = [not b for b in channels.bad]
        gains = np.ones(len(channels.channels))
        sensors = list(channels.sensors)
    else:
        raise TypeError("channels must be a Channels (read_channels) or a Calibration (read_calibration)")
    names = list(channels.channels)
    left = [n for n, k in zip(names, keep) if not k]
    if left:
        logger.warning(f"warning: {len(left)} channels of {len(names)} are left out by their status: {', '.join(left)}")
    idx = [i for i, k in enumerate(keep) if k]
    if not idx:
        raise ValueError("no channel to predict for (every channel is left out by its status)")
    sensors = [sensors[i] if sensors[i] not in (None, "", "n/a") else names[i] for i in idx]
    pos = np.ascontiguousarray(np.asarray(channels.positions, float)[idx])
    ori = np.ascontiguousarray(np.asarray(channels.orientations, float)[idx])
    g = [float(x) if np.isfinite(x) else 1.0 for x in gains[idx]]
    return [names[i] for i in idx], sensors, pos, ori, g


def design(
    model,
    channels=None,
    *,
    grid=None,
    excitations=None,
    mapping=None,
    noise,
    peak,
    suggest=False,
    candidates=None,
    verbose=None,
):
    """Predict every channel's accuracy before measuring, as ``coilcal design``.

    The Cramér-Rao bound of each channel's position, axis and gain with the given coils driven one at
    a time (each scaled to peak at ``peak`` over the mapped volume), plus any designed excitations, and
    white noise ``noise`` on every response. Channels that the drives cannot identify are named with
    the missing components.

    Parameters
    ----------
    model : Model | path-like
        The coil models, or the path of a ``model.json`` or ``geometry.json`` (a geometric model
        needs ``channels`` and cannot rank candidates).
    channels : Channels | Calibration | None
        The geometry to predict for; bad channels (Channels) and channels not ``ok`` (Calibration) are
        left out. A Calibration's gains are used, a Channels' are 1 V/T (the relative uncertainties do
        not depend on them).
    grid : float | None
        Instead of ``channels``: triaxial sensors on a cubic grid of this spacing (m) over the mapped
        ball (VSH models only).
    excitations : Excitations | dict | None
        Designed excitations, used at their currents as given.
    mapping : Mapping | array-like, shape (n, 3) | None
        Where each single coil's peak is taken (the mapping's positions, or points in m); default the
        sphere bounding a VSH model's mapping, or the channels' positions for a geometric model.
    noise : float
        White field noise on every response (T, one sigma).
    peak : float
        Every single coil is driven so that its largest field over the peak points is this (T).
    suggest : bool
        Also rank the pure VSH components (l, m) by how much each, added alone, lowers the worst
        predicted sd.
    candidates : Model | None
        Rank the coils of this model (same origin, lmax at most the model's) instead of the VSH
        components (implies ``suggest``).
    verbose : bool | str | int | None
        Control verbosity of the logging output.

    Returns
    -------
    design : Design
        One entry per predicted channel, as ``design.tsv``'s columns but in SI units: ``channels``,
        ``sensors`` (lists of str), ``positions`` (m) and ``orientations`` (unit axes) (n, 3),
        ``gains`` (V/T), ``sd_pos`` (m, RMS per axis), ``sd_angle`` (rad), ``sd_gain`` (relative),
        ``condition`` (dimensionless, parameters in the solver's units: position in reference
        radii, gains relative) (arrays; ``inf`` where the bound is infinite), ``rank`` and
        ``params`` (int arrays), ``status`` (list of str: ``ok`` or ``unidentifiable``) and ``note``
        (list of str | None: why). Also ``currents`` (A, of each single coil at the peak),
        ``designed`` (how many designed excitations were added), ``peak_points`` (``"given"``,
        ``"sphere"`` or ``"channels"``) and ``worst`` (the worst ``ok`` sd_pos in m, sd_angle in
        rad, sd_gain relative). With ``suggest`` or ``candidates``, ``ranking``: a dict of
        ``candidates`` (names, best first), ``worst_sd_pos`` (m), ``worst_sd_angle`` (rad),
        ``worst_sd_gain`` (relative) (with that candidate added) and ``unidentifiable`` (how many
        channels it leaves unidentifiable), over every candidate.
    """
    from . import Excitations, Mapping, Model, _excitations_arg

    if channels is not None and grid is not None or channels is None and grid is None:
        raise ValueError("give exactly one of channels (a Channels or Calibration) and grid (a spacing in m)")
    m = _model_arg(model)
    with use_log_level(verbose):
        ch = _channels_arg(channels) if channels is not None else None
        exc = None
        if excitations is not None:
            if isinstance(excitations, dict) and not isinstance(model, Model):
                raise TypeError("excitations as a dict need a Model; give an Excitations with a model path")
            exc = _excitations_arg(excitations, model) if not isinstance(excitations, Excitations) else (
                list(excitations.names), list(excitations.coils),
                np.ascontiguousarray(excitations.currents, dtype=float))
        points = None
        if mapping is not None:
            points = mapping.positions if isinstance(mapping, Mapping) else mapping
            points = np.ascontiguousarray(points, dtype=float)
        if candidates is not None and not isinstance(candidates, Model):
            raise TypeError("candidates must be a Model (read_model) whose coils are ranked")
        with _step("Predicting the channels' accuracy"):
            r = _coilcal.design(
                m, ch, None if grid is None else float(grid), exc, points, float(noise), float(peak),
                bool(suggest), None if candidates is None else candidates._m,
            )
        ok = sum(s == "ok" for s in r["status"])
        logger.info(f"    {ok} of {len(r['status'])} channels identifiable")
    from ._results import Design

    return Design(**r)


def design_mapping(
    candidates=None,
    *,
    grid=None,
    radius=None,
    centre=None,
    lmax=5,
    count,
    criterion="a",
    origin=None,
    verbose=None,
):
    """Choose the placements of the reference magnetometer to map, as ``coilcal design-mapping``.

    Placements are chosen greedily from the candidates so that the VSH models fitted to them are
    determined best: A-optimal (smallest summed coefficient variance, i.e. the model's field variance
    over the mapped ball) or D-optimal (largest determinant of the information).

    Parameters
    ----------
    candidates : Mapping | array-like, shape (n, 3) | None
        Candidate placements: a mapping (its readings; readings sharing a placement are one), or
        points (m) with a triaxial reading at each.
    grid : float | None
        Instead of ``candidates``: triaxial placements on a cubic grid of this spacing (m) over a ball.
    radius : float | None
        The grid's ball radius (m); needed with ``grid``.
    centre : array-like, shape (3,) | None
        The ball's centre (m); default the origin.
    lmax : int
        Highest VSH degree of the models to be fitted.
    count : int
        Number of placements to choose.
    criterion : "a" | "d"
        A- or D-optimal (the command line's default too).
    origin : array-like, shape (3,) | None
        Expansion origin (m); default the mean of the candidate readings.
    verbose : bool | str | int | None
        Control verbosity of the logging output.

    Returns
    -------
    design : MappingDesign
        ``order`` (indices into the candidate placements, in the order chosen), ``placements`` (their
        names), ``positions`` (count, 3; the mean position of each placement's readings, m),
        ``readings`` (per placement), ``d_ratio`` ((det M_k / det M_all)^(1/n) after each step k, 0
        while singular) and ``a_ratio`` (tr M_k^-1 / tr M_all^-1, ``inf`` while singular), both
        dimensionless, as ``design_mapping.tsv``; ``coefficients`` (how many per coil), ``origin``
        (m), ``radius`` (m: the largest distance of a candidate reading from the origin, which
        scales the information) and ``candidates`` (how many).
    """
    from . import Mapping

    if (candidates is None) == (grid is None):
        raise ValueError("give exactly one of candidates (points or a Mapping) and grid (a spacing in m, with radius)")
    cand, pts = None, None
    if isinstance(candidates, Mapping):
        pos = np.ascontiguousarray(candidates.positions, dtype=float)
        dirs = np.ascontiguousarray(candidates.directions, dtype=float)
        if candidates.placements is None:
            names = [f"r{i + 1:04}" for i in range(len(pos))]
        else:
            names = [str(p) for p in candidates.placements]
        order = list(dict.fromkeys(names))
        index = {n: i for i, n in enumerate(order)}
        cand = (order, pos, dirs, np.array([index[n] for n in names], dtype=np.int64))
    elif candidates is not None:
        pts = np.ascontiguousarray(candidates, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"candidates must be a Mapping or points of shape (n, 3), got shape {pts.shape}")
    c = None if centre is None else [float(x) for x in centre]
    o = None if origin is None else [float(x) for x in origin]
    with use_log_level(verbose):
        with _step(f"Choosing {count} placements"):
            r = _coilcal.design_mapping(
                cand, pts, None if grid is None else float(grid), None if radius is None else float(radius), c,
                int(lmax), int(count), str(criterion), o,
            )
        logger.info(f"    chose {len(r['order'])} of {r['candidates']} candidate placements")
    from ._results import MappingDesign

    return MappingDesign(**r)


def fit_geometry(geometry_path, mapping, *, max_condition=1e6, fixed_moment=False, check_units=True, verbose=None):
    """Refine a drawn geometric coil model from a mapping, as ``coilcal fit-geometry``.

    Each coil's centre and normal (and its turns x area, unless ``fixed_moment``) are fitted to the
    reference magnetometer's readings. A coil the mapping determines poorly is kept as drawn; one
    whose residual stays far above the others' is ``poor-fit``, its model error recorded.

    Parameters
    ----------
    geometry_path : path-like
        The coils as drawn (``geometry.json``).
    mapping : Mapping | path-like
        Reference-magnetometer readings of the coils (a ``mapping.tsv`` path names the file in the
        unit check's message).
    max_condition : float
        A coil whose pose the mapping determines worse than this condition number (dimensionless)
        is kept as drawn.
    fixed_moment : bool
        Keep each coil's turns x area; fit only its centre and normal.
    check_units : bool
        Refuse a mapping whose positions do not look like metres or fields like T/A.
    verbose : bool | str | int | None
        Control verbosity of the logging output.

    Returns
    -------
    refined : GeometryFit
        One entry per coil, in the model's order: ``coils``, ``status`` (``refined``, ``poor-fit``
        or why it was kept), ``messages`` (str | None), ``readings`` (int), and arrays ``shift`` (m,
        the length of the coil's translation), ``tilt`` (rad, its rotation angle),
        ``moment_change`` (relative), ``sd_shift`` (m, RMS over axes), ``sd_tilt`` (rad),
        ``nrmse_before``, ``nrmse_after``, ``model_error`` (all three relative) and ``condition``
        (dimensionless); the counts
        ``refined`` and ``poor``; and ``geometry``: the refined model as the text of
        ``geometry.json``, the same bytes ``coilcal fit-geometry -o`` writes. Write it with
        ``pathlib.Path("geometry.json").write_text(refined["geometry"])``; :func:`design` and
        ``coilcal calibrate`` take that path as their model.

    Raises
    ------
    ValueError
        When no coil could be refined (the message gives every coil's reason).
    """
    from . import Mapping

    if isinstance(mapping, Mapping):
        m = {
            "positions": np.ascontiguousarray(mapping.positions, dtype=float),
            "directions": np.ascontiguousarray(mapping.directions, dtype=float),
            "values": np.ascontiguousarray(mapping.values, dtype=float),
            "coils": list(mapping.coils),
            "placements": None if mapping.placements is None else list(mapping.placements),
        }
    elif isinstance(mapping, (str, os.PathLike)):
        m = os.fspath(mapping)
    else:
        raise TypeError("mapping must be a Mapping (read_mapping) or the path of a mapping.tsv")
    with use_log_level(verbose):
        with _step(f"Refining the coils of {os.fspath(geometry_path)}"):
            r = _coilcal.fit_geometry(
                os.fspath(geometry_path), m, float(max_condition), bool(fixed_moment), bool(check_units)
            )
        for coil, status, msg in zip(r["coils"], r["status"], r["messages"]):
            if status != "refined":
                logger.warning(f"{status}: {coil}: {msg or ''}")
        logger.info(f"    refined {r['refined']} of {len(r['coils'])} coils; {r['poor']} poor-fit")
    from ._results import GeometryFit

    return GeometryFit(**r)
