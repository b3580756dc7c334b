"""MNE-Python integration: put a coilcal calibration into an :class:`mne.io.Raw` or an :class:`mne.Info`.

Four routes lead from a calibration into MNE (docs/FORMATS.md, "MNE-Python"):

- :func:`apply_calibration_to_raw` (this module): everything :func:`apply_calibration` sets, **and the
  gains on the data**: each calibrated channel's samples are multiplied by nominal gain / calibrated
  gain, so that data scaled to tesla with the nominal gain read the calibrated field.
- :func:`apply_calibration` (this module): positions, axes, in-plane axes, coil type and bads of any
  ``Info`` (FIF, FIL, or any other reader). An ``Info`` holds no data: it changes no samples.
- :func:`coilcal.export_fil` / ``coilcal export --fil``: the files ``mne.io.read_raw_fil`` reads;
  positions and axes, and ``bad`` for failed channels, but no gains.
- :func:`coilcal.write_fine_calibration` / ``coilcal export --fine-cal``: axes and gains for
  ``mne.preprocessing.maxwell_filter(calibration=...)``, which never applies positions.

A channel whose calibration failed is marked bad on every route and keeps a finite position: the one
the ``Info`` already has, else its nominal (CAD) one from ``channels=`` (a :class:`coilcal.Channels`),
so that ``maxwell_filter``, ``interpolate_bads``, ``make_forward_solution`` and
``write_fine_calibration`` work.
"""

import numpy as _np

from . import _coilcal
from ._logging import logger as _logger, name_list as _name_list, use_log_level as _use_log_level

__all__ = ["OPM_COIL_TYPE", "apply_calibration", "apply_calibration_to_raw"]

#: Coil type given to the calibrated channels: QuSpin Gen2 zero-field OPM, the type MNE's FIL reader
#: gives its OPMs (``FIFF.FIFFV_COIL_QUSPIN_ZFOPM_MAG2``). Channels that already have an OPM coil type
#: (QuSpin, FieldLine, Kernel) keep theirs; any other (a SQUID magnetometer's, such as the Vectorview
#: type that ``mne.create_info(..., "mag")`` gives) is replaced.
OPM_COIL_TYPE = 8002

# FIFFV_COIL_QUSPIN_ZFOPM_MAG, _MAG2, FIFFV_COIL_FIELDLINE_OPM_MAG_GEN1, FIFFV_COIL_KERNEL_OPM_MAG_GEN1.
_OPM_COIL_TYPES = (8001, 8002, 8101, 8201)


def _renamed(names, rename):
    if rename is None:
        return list(names)
    if callable(rename):
        return [str(rename(n)) for n in names]
    if isinstance(rename, dict):
        return [str(rename.get(n, n)) for n in names]
    raise TypeError("rename must be None, a dict {calibration name: info name} or a callable")


def _valid_loc(loc):
    """A loc MNE can use: a finite position and a finite unit sensitive axis (ez)."""
    loc = _np.asarray(loc, float)
    return bool(_np.isfinite(loc[:12]).all() and abs(_np.linalg.norm(loc[9:12]) - 1) < 1e-6)


def _nominal_locs(calibration, channels):
    """loc (12) from the channels table's nominal geometry for each calibration channel, or None."""
    out = [None] * len(calibration.channels)
    if channels is None:
        return out
    from . import Channels

    if not isinstance(channels, Channels):
        raise TypeError("channels must be a coilcal.Channels (read_channels) with the nominal (CAD) geometry")
    row = {c: k for k, c in enumerate(channels.channels)}
    pos = _np.asarray(channels.positions, float)
    axes = _np.asarray(channels.orientations, float)
    sensors = [str(s) if s is not None else str(c) for s, c in zip(channels.sensors, channels.channels)]
    frames = _coilcal.frames(sensors, _np.ascontiguousarray(axes, float))
    for i, name in enumerate(calibration.channels):
        k = row.get(name)
        if k is None or not (_np.isfinite(pos[k]).all() and _np.isfinite(axes[k]).all()):
            continue
        out[i] = _np.concatenate([pos[k], frames[k][0], frames[k][1], frames[k][2]])
    return out


def _apply(info, calibration, rename, nominal_gain, mark_bad, channels):
    """Sets geometry, coil type and bads of ``info`` in place; returns {info index: nominal / gain}."""
    import mne
    from mne.io.constants import FIFF

    from . import Calibration

    if not isinstance(calibration, Calibration):
        raise TypeError("calibration must be a coilcal.Calibration (calibrate or read_calibration)")
    cal = calibration
    ours = _renamed(cal.channels, rename)
    theirs = list(info["ch_names"])
    matched = _coilcal.match_channels(ours, theirs)
    by_suffix = [(cal.channels[i], theirs[m[0]]) for i, m in enumerate(matched) if m and m[1] == "suffix"]
    if by_suffix:
        _logger.warning(
            f"warning: {len(by_suffix)} channels matched by the OPM suffix conventions: "
            + _name_list(f"{a} -> {b}" for a, b in by_suffix)
        )
    if rename is not None:
        renamed = [(a, b) for a, b in zip(cal.channels, ours) if a != b]
        if renamed:
            _logger.info("    renamed: " + ", ".join(f"{a} -> {b}" for a, b in renamed))
    unmatched = [cal.channels[i] for i, m in enumerate(matched) if m is None]
    if unmatched:
        _logger.warning(
            f"warning: {len(unmatched)} calibrated channels are not in the info: " + _name_list(unmatched)
        )
    hit = {m[0] for m in matched if m is not None}
    meg = mne.pick_types(info, meg=True, ref_meg=False, exclude=())
    missing = [theirs[j] for j in meg if j not in hit]
    if missing:
        _logger.warning(
            f"warning: {len(missing)} MEG channels of the info have no calibration (left as they are): "
            + _name_list(missing)
        )
    ok = cal.ok
    axes = _np.where(ok[:, None], cal.orientations, _np.nan)
    frames = _coilcal.frames([str(s) for s in cal.sensors], _np.ascontiguousarray(axes, float))
    nominal_locs = _nominal_locs(cal, channels)
    if isinstance(nominal_gain, dict):
        gains_nominal = [nominal_gain.get(c) for c in cal.channels]
    else:
        gains_nominal = [nominal_gain] * len(cal.channels)
    bads = list(info["bads"])
    new_bads, given, no_position = [], [], []
    factors = {}
    with info._unlock():
        for i, m in enumerate(matched):
            if m is None:
                continue
            j = m[0]
            ch = info["chs"][j]
            if mne.channel_type(info, j) != "mag":
                ch["kind"] = FIFF.FIFFV_MEG_CH
                ch["unit"] = FIFF.FIFF_UNIT_T
            if int(ch["coil_type"]) not in _OPM_COIL_TYPES:
                ch["coil_type"] = OPM_COIL_TYPE
            if not ok[i]:
                msg = cal.messages[i] if cal.messages[i] else ""
                _logger.warning(f"{theirs[j]}: calibration status {cal.status[i]}" + (f": {msg}" if msg else ""))
                if mark_bad and theirs[j] not in bads:
                    bads.append(theirs[j])
                    new_bads.append(theirs[j])
                if not _valid_loc(ch["loc"]):
                    if nominal_locs[i] is not None:
                        ch["loc"] = nominal_locs[i]
                        ch["coord_frame"] = FIFF.FIFFV_COORD_DEVICE
                        given.append(theirs[j])
                    else:
                        no_position.append(theirs[j])
                continue
            ch["loc"] = _np.concatenate([cal.positions[i], frames[i][0], frames[i][1], frames[i][2]])
            ch["coord_frame"] = FIFF.FIFFV_COORD_DEVICE
            g = gains_nominal[i]
            if g is not None:
                factors[j] = float(g) / float(cal.gains[i])
        info["bads"] = bads
    if new_bads:
        _logger.info(f"    marked bad: {', '.join(new_bads)}")
    if given:
        _logger.info(f"    failed channels given their nominal geometry from channels: {', '.join(given)}")
    if no_position:
        _logger.warning(
            f"warning: {len(no_position)} failed channels have no position (their loc is not finite), which "
            "maxwell_filter, interpolate_bads and forward models need even for a bad channel: pass "
            "channels=coilcal.read_channels('channels.tsv') for their nominal geometry: " + _name_list(no_position)
        )
    _logger.info(f"    applied {int(sum(1 for i, m in enumerate(matched) if m and ok[i]))} calibrated channels")
    return factors


def _not_an_info(info):
    import mne

    if isinstance(info, mne.Info):
        return
    if isinstance(info, mne.io.BaseRaw):
        raise TypeError(
            "apply_calibration takes an mne.Info and changes no data; for a Raw use "
            "coilcal.mne.apply_calibration_to_raw(raw, calibration, nominal_gain=...), which also puts the "
            "gains on its data"
        )
    if hasattr(info, "info"):
        raise TypeError(
            f"apply_calibration takes an mne.Info, got {type(info).__name__}: pass its .info (geometry only; "
            "its data are not changed)"
        )
    raise TypeError(f"info must be an mne.Info, got {type(info).__name__}")


def apply_calibration(info, calibration, *, rename=None, nominal_gain=None, mark_bad=True, channels=None,
                      verbose=None):
    """Return a copy of ``info`` with the calibrated geometry of its OPM channels (no data are changed).

    An ``Info`` describes channels and holds no samples, so this sets where each channel is and what it
    measures, **not the gains on any data**: a Raw whose ``info`` is replaced by the result reads as it
    did. To calibrate a Raw's data too, use :func:`apply_calibration_to_raw`; for ``maxwell_filter``,
    :func:`coilcal.write_fine_calibration`.

    For each channel of ``info`` matched to a calibrated channel:

    - status ``ok``: ``loc`` = position (m) and a right-handed frame (ex, ey, ez) whose ez is the
      calibrated sensitive axis; the in-plane axes come from the sensor's other channel where there is
      one (ey in the plane of the two axes, ex = ey x ez), as MNE's OPM readers lay them out;
      ``coord_frame`` = device (the calibration's frame is taken as the device frame);
    - any status: ``kind`` MEG, unit T, and coil type :data:`OPM_COIL_TYPE` (8002, QuSpin Gen2 OPM, as
      MNE's FIL reader) unless it already has an OPM coil type;
    - status not ``ok``: added to ``info["bads"]`` (when ``mark_bad``), the reason logged; its ``loc``
      is kept where finite, else set to its nominal (CAD) geometry from ``channels``, else left (with a
      warning): MNE's later steps need a finite position even for a bad channel;
    - ``cal`` multiplied by ``nominal_gain / gain`` for ``ok`` channels when ``nominal_gain`` is given.
      ``cal`` is what a reader multiplies a file's numbers by to get tesla: MNE uses it only when it
      makes a Raw from a file, and ``Raw.save`` divides by it what it multiplies back on reading, so
      this changes no data a Raw holds or writes.

    Names are matched exactly, through ``rename``, or through the common OPM suffix conventions
    (``-bx``/``-X``/``[X]``, case-insensitive), with a warning listing what was matched how; channels
    left unmatched on either side are reported, never silently dropped.

    Parameters
    ----------
    info : mne.Info
        The measurement info (not modified). A Raw is refused (``TypeError``): see
        :func:`apply_calibration_to_raw`.
    calibration : coilcal.Calibration
        The calibration.
    rename : dict | callable | None
        Calibration channel name -> info channel name, for names that no convention matches.
    nominal_gain : float | dict | None
        The gain (V/T) with which the recording's data were scaled to tesla, one for all or per
        calibration channel name; only ``cal`` is changed (see above). None leaves ``cal`` as it is.
    mark_bad : bool
        Add the channels whose calibration failed to ``info["bads"]``.
    channels : coilcal.Channels | None
        The channels table (``channels.tsv``) whose nominal positions and axes are given to failed
        channels that have no finite ``loc`` (matched by the calibration's channel names).
    verbose : bool | str | int | None
        Control verbosity of the logging output. If None, use the ``coilcal`` logger's level.

    Returns
    -------
    info : mne.Info
        The calibrated copy.
    """
    _not_an_info(info)
    with _use_log_level(verbose):
        info = info.copy()
        factors = _apply(info, calibration, rename, nominal_gain, mark_bad, channels)
        with info._unlock():
            for j, f in factors.items():
                info["chs"][j]["cal"] = float(info["chs"][j]["cal"]) * f
        if nominal_gain is None:
            _logger.info("    nominal_gain not given: cal left as it was")
    return info


def apply_calibration_to_raw(raw, calibration, nominal_gain, *, copy=True, rename=None, mark_bad=True,
                             channels=None, verbose=None):
    """Apply a calibration to a Raw: geometry, coil type and bads of its info, and gains on its data.

    The info is set as :func:`apply_calibration` sets it (positions, frames, coil type, failed channels
    bad with a finite position), and the samples of every ``ok`` channel are multiplied by
    ``nominal_gain / gain``: data scaled to tesla with the nominal gain then read the calibrated field.
    ``ch["cal"]`` is left as it is, so that ``raw.save`` and ``mne.io.read_raw_fif`` give back the
    calibrated data. Channels without an ``ok`` calibration keep their samples. Applying a calibration
    twice applies its gains twice.

    Parameters
    ----------
    raw : mne.io.Raw
        The recording, its MEG data in tesla scaled with ``nominal_gain``. With ``copy=False`` its data
        must be loaded (``preload=True`` or ``raw.load_data()``).
    calibration : coilcal.Calibration
        The calibration.
    nominal_gain : float | dict
        The gain (V/T) with which the recording's data were scaled to tesla (e.g. 2.7e9 for 2.7 V/nT),
        one for all or per calibration channel name (channels it lacks keep their samples).
    copy : bool
        Return a calibrated copy (data loaded), leaving ``raw`` as it was; False changes ``raw`` in
        place and returns it, as MNE's own ``copy=`` functions.
    rename : dict | callable | None
        Calibration channel name -> Raw channel name, for names that no convention matches.
    mark_bad : bool
        Add the channels whose calibration failed to ``raw.info["bads"]``.
    channels : coilcal.Channels | None
        The channels table whose nominal positions and axes are given to failed channels without a
        finite ``loc``.
    verbose : bool | str | int | None
        Control verbosity of the logging output. If None, use the ``coilcal`` logger's level.

    Returns
    -------
    raw : mne.io.Raw
        The calibrated Raw (a copy unless ``copy=False``).
    """
    import mne

    if not isinstance(raw, mne.io.BaseRaw):
        raise TypeError(f"raw must be an mne.io.Raw, got {type(raw).__name__}")
    if nominal_gain is None:
        raise TypeError(
            "nominal_gain is needed: the gain (V/T) with which the data were scaled to tesla (2.7 V/nT is 2.7e9)"
        )
    if not isinstance(nominal_gain, dict):
        nominal_gain = float(nominal_gain)
        if not (_np.isfinite(nominal_gain) and nominal_gain > 0):
            raise ValueError(f"nominal_gain must be a positive number of V/T, got {nominal_gain}")
    if copy:
        raw = raw.copy()
        if not raw.preload:
            raw.load_data(verbose=False)
    elif not raw.preload:
        raise RuntimeError(
            "apply_calibration_to_raw(copy=False) changes the data in place and needs them loaded: use "
            "preload=True when reading, or raw.load_data()"
        )
    with _use_log_level(verbose):
        factors = _apply(raw.info, calibration, rename, nominal_gain, mark_bad, channels)
        if factors:
            idx = _np.array(sorted(factors))
            f = _np.array([factors[j] for j in idx])
            raw._data[idx] *= f[:, None]
            _logger.info(
                f"    gains applied to the data of {len(idx)} channels (nominal / calibrated from "
                f"{f.min():.4f} to {f.max():.4f})"
            )
    return raw
