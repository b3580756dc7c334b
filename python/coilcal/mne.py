"""MNE-Python integration: put a coilcal calibration into an :class:`mne.Info`.

Three routes lead from a calibration into MNE (docs/FORMATS.md, "MNE-Python"):

- :func:`apply_calibration` (this module): positions, axes, in-plane axes, coil type and gain into
  any ``Info`` (FIF, FIL, or any other reader); failed channels to ``info["bads"]``.
- :func:`coilcal.export_fil` / ``coilcal export --fil``: the files ``mne.io.read_raw_fil`` reads;
  positions and axes, and ``bad`` for failed channels, but no gains.
- :func:`coilcal.write_fine_calibration` / ``coilcal export --fine-cal``: axes and gains for
  ``mne.preprocessing.maxwell_filter(calibration=...)``, which never applies positions.
"""

import numpy as np

from . import _coilcal
from ._logging import logger, name_list, use_log_level

__all__ = ["apply_calibration"]

#: Coil type given to channels that are not yet magnetometers: QuSpin Gen2 zero-field OPM, the type
#: MNE's FIL reader uses (``FIFF.FIFFV_COIL_QUSPIN_ZFOPM_MAG2``).
OPM_COIL_TYPE = 8002


def _renamed(names, rename):
    if rename is None:
        return list(names)
    if callable(rename):
        return [str(rename(n)) for n in names]
    if isinstance(rename, dict):
        return [str(rename.get(n, n)) for n in names]
    raise TypeError("rename must be None, a dict {calibration name: info name} or a callable")


def apply_calibration(info, calibration, *, rename=None, nominal_gain=None, mark_bad=True, verbose=None):
    """Return a copy of ``info`` with the calibrated geometry and gains of its OPM channels.

    For each channel of ``info`` matched to a calibrated channel whose status is ``ok``:

    - ``loc`` = position (m) and a right-handed frame (ex, ey, ez) whose ez is the calibrated
      sensitive axis; the in-plane axes come from the sensor's other channel where there is one
      (ey in the plane of the two axes, ex = ey x ez), as MNE's OPM readers lay them out;
    - ``coord_frame`` = device (the calibration's frame is taken as the device frame);
    - ``kind`` MEG, unit T and coil type 8002 (QuSpin Gen2 OPM) unless it is already a magnetometer;
    - ``cal`` multiplied by ``nominal_gain / gain``, when ``nominal_gain`` is given: data scaled to
      tesla with the nominal gain then read the calibrated field.

    Channels whose status is not ``ok`` go to ``info["bads"]`` (when ``mark_bad``), the reason logged.
    Names are matched exactly, through ``rename``, or through the common OPM suffix conventions
    (``-bx``/``-X``/``[X]``, case-insensitive), with a warning listing what was matched how; channels
    left unmatched on either side are reported, never silently dropped.

    Parameters
    ----------
    info : mne.Info
        The measurement info (not modified).
    calibration : coilcal.Calibration
        The calibration.
    rename : dict | callable | None
        Calibration channel name -> info channel name, for names that no convention matches.
    nominal_gain : float | dict | None
        The gain (V/T) with which the recording's data were scaled to tesla, one for all or per
        calibration channel name. None leaves ``cal`` as it is (the gains are then not applied).
    mark_bad : bool
        Add the channels whose calibration failed to ``info["bads"]``.
    verbose : bool | str | int | None
        Control verbosity of the logging output. If None, use the ``coilcal`` logger's level.

    Returns
    -------
    info : mne.Info
        The calibrated copy.
    """
    import mne
    from mne.io.constants import FIFF

    with use_log_level(verbose):
        info = info.copy()
        cal = calibration
        ours = _renamed(cal.channels, rename)
        theirs = list(info["ch_names"])
        matched = _coilcal.match_channels(ours, theirs)
        by_suffix = [(cal.channels[i], theirs[m[0]]) for i, m in enumerate(matched) if m and m[1] == "suffix"]
        if by_suffix:
            logger.warning(
                f"warning: {len(by_suffix)} channels matched by the OPM suffix conventions: "
                + name_list(f"{a} -> {b}" for a, b in by_suffix)
            )
        if rename is not None:
            renamed = [(a, b) for a, b in zip(cal.channels, ours) if a != b]
            if renamed:
                logger.info("    renamed: " + ", ".join(f"{a} -> {b}" for a, b in renamed))
        unmatched = [cal.channels[i] for i, m in enumerate(matched) if m is None]
        if unmatched:
            logger.warning(
                f"warning: {len(unmatched)} calibrated channels are not in the info: " + name_list(unmatched)
            )
        hit = {m[0] for m in matched if m is not None}
        meg = mne.pick_types(info, meg=True, ref_meg=False, exclude=())
        missing = [theirs[j] for j in meg if j not in hit]
        if missing:
            logger.warning(
                f"warning: {len(missing)} MEG channels of the info have no calibration (left as they are): "
                + name_list(missing)
            )
        ok = np.asarray(cal.status) == "ok"
        axes = np.where(ok[:, None], cal.orientations, np.nan)
        frames = _coilcal.frames([str(s) for s in cal.sensors], np.ascontiguousarray(axes, float))
        if isinstance(nominal_gain, dict):
            gains_nominal = [nominal_gain.get(c) for c in cal.channels]
        else:
            gains_nominal = [nominal_gain] * len(cal.channels)
        bads = list(info["bads"])
        new_bads = []
        with info._unlock():
            for i, m in enumerate(matched):
                if m is None:
                    continue
                j = m[0]
                ch = info["chs"][j]
                if not ok[i]:
                    msg = cal.messages[i] if cal.messages[i] else ""
                    logger.warning(f"{theirs[j]}: calibration status {cal.status[i]}" + (f": {msg}" if msg else ""))
                    if mark_bad and theirs[j] not in bads:
                        bads.append(theirs[j])
                        new_bads.append(theirs[j])
                    continue
                loc = np.concatenate([cal.positions[i], frames[i][0], frames[i][1], frames[i][2]])
                ch["loc"] = loc
                ch["coord_frame"] = FIFF.FIFFV_COORD_DEVICE
                if mne.channel_type(info, j) != "mag":
                    ch["kind"] = FIFF.FIFFV_MEG_CH
                    ch["unit"] = FIFF.FIFF_UNIT_T
                    ch["coil_type"] = OPM_COIL_TYPE
                g = gains_nominal[i]
                if g is not None:
                    ch["cal"] = float(ch["cal"]) * float(g) / float(cal.gains[i])
            info["bads"] = bads
        if new_bads:
            logger.info(f"    marked bad: {', '.join(new_bads)}")
        if nominal_gain is None:
            logger.info("    nominal_gain not given: cal left as it was (gains not applied)")
        logger.info(f"    applied {int(sum(1 for i, m in enumerate(matched) if m and ok[i]))} calibrated channels")
    return info
