"""MNE-Python integration with the real mne: apply_calibration into an Info, the FIL files read by
mne.io.read_raw_fil, and the fine-calibration file read by mne.preprocessing.read_fine_calibration."""

import json
import logging

import numpy as np
import pytest

import coilcal
import coilcal.mne

mne = pytest.importorskip("mne")

NOMINAL_GAIN = 2.7e9  # V/T: the simulated OPMs' nominal 2.7 V/nT


def fil_name(name):
    """The FIL convention for our `S1A-bx` names: `S1A-X`."""
    stem, axis = name.rsplit("-b", 1)
    return f"{stem}-{axis.upper()}"


@pytest.fixture(scope="module")
def calibration(dataset, cli_run):
    """A calibration with two failed channels: one dead (no responses), one excluded."""
    model = coilcal.read_model(cli_run / "model.json")
    r = coilcal.read_responses(dataset / "responses.tsv")
    r.values[5, :] = np.nan
    ch = coilcal.read_channels(dataset / "channels.tsv")
    ch.bad[10] = True
    cal = coilcal.calibrate(model, r, sensors=ch, joint=False)
    assert list(np.flatnonzero(~cal.ok)) == [5, 10], list(cal.status)
    return cal


def opm_info(names, positions=None, orientations=None, sensors=None):
    info = mne.create_info([fil_name(n) for n in names], 1000.0, "mag")
    with info._unlock():
        info["dev_head_t"] = mne.transforms.Transform("meg", "head")  # device frame = head frame
    if positions is not None:
        frames = coilcal._coilcal.frames(list(sensors), np.ascontiguousarray(orientations, float))
        with info._unlock():
            for ch, p, f in zip(info["chs"], positions, frames):
                ch["loc"] = np.concatenate([p, f[0], f[1], f[2]])
                ch["coil_type"] = coilcal.mne.OPM_COIL_TYPE
    return info


def test_apply_calibration_sets_loc_frame_cal_and_bads(calibration, caplog):
    cal = calibration
    info = opm_info(cal.channels)
    with caplog.at_level(logging.INFO, logger="coilcal"):
        coilcal._logging.logger.propagate = True
        try:
            out = coilcal.mne.apply_calibration(info, cal, nominal_gain=NOMINAL_GAIN)
        finally:
            coilcal._logging.logger.propagate = False
    assert "matched by the OPM suffix conventions" in caplog.text
    assert "S1A-bx -> S1A-X" in caplog.text
    assert sorted(out["bads"]) == sorted(fil_name(cal.channels[i]) for i in (5, 10))
    assert "bad-input" in caplog.text and "excluded" in caplog.text
    for i, ch in enumerate(out["chs"]):
        if not cal.ok[i]:
            continue
        loc = ch["loc"]
        np.testing.assert_array_equal(loc[:3], cal.positions[i])
        ex, ey, ez = loc[3:6], loc[6:9], loc[9:12]
        np.testing.assert_allclose(ez, cal.orientations[i], atol=1e-15)
        np.testing.assert_allclose(np.cross(ex, ey), ez, atol=1e-14)
        np.testing.assert_allclose([ex @ ey, ey @ ez, ex @ ez], 0, atol=1e-14)
        # The in-plane axis lies in the plane of the sensor's two channels.
        j = i + 1 if i % 2 == 0 else i - 1
        if cal.ok[j]:
            assert abs(ey @ np.cross(cal.orientations[i], cal.orientations[j])) < 1e-14
        assert ch["coord_frame"] == mne.io.constants.FIFF.FIFFV_COORD_DEVICE
        assert ch["cal"] == pytest.approx(NOMINAL_GAIN / cal.gains[i], rel=1e-15)


def test_apply_calibration_reports_unmatched_and_renames(calibration, caplog):
    cal = calibration
    names = [fil_name(n) for n in cal.channels]
    info = mne.create_info(names[:-2] + ["misc1"], 1000.0, ["mag"] * (len(names) - 2) + ["misc"])
    coilcal._logging.logger.propagate = True
    try:
        with caplog.at_level(logging.INFO, logger="coilcal"):
            out = coilcal.mne.apply_calibration(info, cal, rename={cal.channels[-2]: "misc1"})
    finally:
        coilcal._logging.logger.propagate = False
    assert f"1 calibrated channels are not in the info: {cal.channels[-1]}" in caplog.text
    k = out["ch_names"].index("misc1")
    assert mne.channel_type(out, k) == "mag"
    assert out["chs"][k]["coil_type"] == coilcal.mne.OPM_COIL_TYPE
    np.testing.assert_array_equal(out["chs"][k]["loc"][:3], cal.positions[-2])


def _forward(info, positions, moments):
    """MNE's forward field (T) of the dipoles, in a sphere model (Sarvas)."""
    sphere = mne.make_sphere_model(r0=(0.01, -0.12, 0.05), head_radius=None)
    n = len(positions)
    amp = np.linalg.norm(moments, axis=1)
    dip = mne.Dipole(np.zeros(n), positions, amp, moments / amp[:, None], np.ones(n))
    fwd, _ = mne.make_forward_dipole(dip, sphere, info, verbose="error")
    # Fixed orientation along each moment: the field per unit moment, times the moment.
    return fwd["sol"]["data"] * amp


def test_calibrated_forward_matches_the_truth_better_than_the_cad(dataset, cli_run):
    model = coilcal.read_model(cli_run / "model.json")
    cal = coilcal.calibrate(model, coilcal.read_responses(dataset / "responses.tsv"),
                            sensors=coilcal.read_channels(dataset / "channels.tsv"))
    truth = coilcal.read_calibration(dataset / "truth.tsv")
    cad = coilcal.read_channels(dataset / "channels.tsv")
    dips = coilcal.read_dipoles(dataset / "phantom_truth.tsv")
    names = cal.channels
    blank = opm_info(names)
    f_true = _forward(coilcal.mne.apply_calibration(blank, truth, verbose="error"), dips.positions, dips.moments)
    f_cal = _forward(coilcal.mne.apply_calibration(blank, cal, verbose="error"), dips.positions, dips.moments)
    f_cad = _forward(opm_info(names, cad.positions, cad.orientations, cad.sensors), dips.positions, dips.moments)
    err_cal = np.linalg.norm(f_cal - f_true) / np.linalg.norm(f_true)
    err_cad = np.linalg.norm(f_cad - f_true) / np.linalg.norm(f_true)
    print(f"\nforward error against the truth: calibrated {err_cal:.4%}, CAD {err_cad:.4%}")
    assert err_cal < 0.2 * err_cad, (err_cal, err_cad)
    # Moving one channel's calibrated position changes only that channel's row.
    moved = coilcal.read_calibration(dataset / "truth.tsv")
    moved.positions[7] += [0.0, 0.002, 0.0]
    f_moved = _forward(coilcal.mne.apply_calibration(blank, moved, verbose="error"), dips.positions, dips.moments)
    changed = np.flatnonzero(np.abs(f_moved - f_true).max(axis=1) > 0)
    assert list(changed) == [7]


def write_fil_recording(root, names, n_samples=200, sfreq=1000.0):
    """A small FIL-OPMEG recording: big-endian float32 samples (sample-major), _meg.json and
    _channels.tsv with FIL's names and a trigger channel."""
    rng = np.random.default_rng(9)
    all_names = list(names) + ["TRIG1"]
    data = rng.normal(size=(n_samples, len(all_names))).astype(">f4")
    root.parent.mkdir(parents=True, exist_ok=True)
    (root.parent / (root.name + "_meg.bin")).write_bytes(data.tobytes())
    (root.parent / (root.name + "_meg.json")).write_text(json.dumps(
        {"SamplingFrequency": sfreq, "PowerLineFrequency": 50, "TaskName": "calibration"}))
    rows = ["name\ttype\tunits\tstatus\tstatus_description"]
    rows += [f"{n}\tMEGMAG\tfT\tgood\tn/a" for n in names] + ["TRIG1\tTRIG\tV\tgood\tn/a"]
    (root.parent / (root.name + "_channels.tsv")).write_text("\n".join(rows) + "\n")
    return root.parent / (root.name + "_meg.bin")


@pytest.mark.parametrize("units", ["m", "mm"])
def test_read_raw_fil_reads_our_positions_and_bads(calibration, tmp_path, cli, units):
    cal = calibration
    names = [fil_name(n) for n in cal.channels]
    # The CLI and Python write the same files.
    fiducials = np.array([[0.01, -0.09, 0.05], [-0.06, -0.02, 0.05], [0.08, -0.02, 0.05]])
    roots = []
    for how in ("cli", "py"):
        root = tmp_path / how / "sub-01_task-cal"
        binfile = write_fil_recording(root, names)
        if how == "py":
            r = coilcal.export_fil(root, cal, units=units, fiducials=fiducials)
            assert sorted(r["marked_bad"]) == sorted(
                (names[i], f"coilcal calibration: {cal.status[i]}") for i in (5, 10))
            assert len(r["renamed"]) == len(names) and r["unmatched"] == []
        else:
            coilcal.write_calibration(tmp_path / "calibration.tsv", cal)
            dip = tmp_path / "fid.tsv"
            dip.write_text("source\tx\ty\tz\tmx\tmy\tmz\tgof\n" + "".join(
                f"{n}\t{p[0]}\t{p[1]}\t{p[2]}\t0\t0\t1e-9\t1\n" for n, p in zip(("hpi1", "hpi2", "hpi3"), fiducials)))
            cli("export", tmp_path / "calibration.tsv", "--fil", root, "--units", units,
                "--dipoles", dip, "--fiducials", "nas=hpi1,lpa=hpi2,rpa=hpi3")
        roots.append((root, binfile))
    for suffix in ("_positions.tsv", "_channels.tsv", "_coordsystem.json"):
        a, b = (r.parent / (r.name + suffix) for r, _ in roots)
        assert a.read_bytes() == b.read_bytes(), suffix
    raw = mne.io.read_raw_fil(roots[1][1], verbose="error")
    info = raw.info
    assert sorted(info["bads"]) == sorted(names[i] for i in (5, 10))
    for i, name in enumerate(names):
        ch = info["chs"][info["ch_names"].index(name)]
        if cal.ok[i]:
            np.testing.assert_allclose(ch["loc"][:3], cal.positions[i], rtol=0, atol=1e-15)
            np.testing.assert_allclose(ch["loc"][9:12], cal.orientations[i], rtol=0, atol=1e-15)
        else:
            assert np.isnan(ch["loc"][:3]).all()
    # The fiducials set dev_head_t: nasion on +y, the ears on the x axis of the head frame.
    t = info["dev_head_t"]["trans"]
    assert not np.allclose(t, np.eye(4))
    nas = t[:3, :3] @ fiducials[0] + t[:3, 3]
    lpa = t[:3, :3] @ fiducials[1] + t[:3, 3]
    np.testing.assert_allclose(nas[[0, 2]], 0, atol=1e-12)
    np.testing.assert_allclose(lpa[1:], 0, atol=1e-12)


def test_fine_calibration_round_trip(calibration, tmp_path, dataset, cli):
    cal = calibration
    cad = coilcal.read_channels(dataset / "channels.tsv")
    info = opm_info(cal.channels, cad.positions, cad.orientations, cad.sensors)
    fname = tmp_path / "sss_cal.dat"
    r = coilcal.write_fine_calibration(fname, cal, NOMINAL_GAIN, info=info)
    assert sorted(n for n, _ in r["cad"]) == sorted(fil_name(cal.channels[i]) for i in (5, 10))
    fc = mne.preprocessing.read_fine_calibration(fname)
    assert fc["ch_names"] == info["ch_names"]
    frames = coilcal._coilcal.frames(list(cal.sensors), np.where(cal.ok[:, None], cal.orientations, np.nan))
    for i, name in enumerate(fc["ch_names"]):
        if cal.ok[i]:
            want = np.concatenate([cal.positions[i], *frames[i]])
            np.testing.assert_allclose(fc["locs"][i], want, rtol=0, atol=5e-7)
            np.testing.assert_allclose(fc["imb_cals"][i], [NOMINAL_GAIN / cal.gains[i]], rtol=0, atol=5e-7)
        else:
            np.testing.assert_allclose(fc["locs"][i], info["chs"][i]["loc"][:12], rtol=0, atol=5e-7)
            np.testing.assert_array_equal(fc["imb_cals"][i], [1.0])
    # MNE writes back exactly our bytes: the same format to the character.
    mne.preprocessing.write_fine_calibration(tmp_path / "mne.dat", fc)
    assert (tmp_path / "mne.dat").read_bytes() == fname.read_bytes()
    # The CLI, given the CAD channels table, writes every channel too.
    coilcal.write_calibration(tmp_path / "calibration.tsv", cal)
    cli("export", tmp_path / "calibration.tsv", "--fine-cal", tmp_path / "cli.dat",
        "--nominal-gain", NOMINAL_GAIN, "--info", dataset / "channels.tsv")
    fc_cli = mne.preprocessing.read_fine_calibration(tmp_path / "cli.dat")
    assert fc_cli["ch_names"] == cal.channels
    np.testing.assert_allclose(np.array(fc_cli["locs"]), np.array(fc["locs"]), rtol=0, atol=1e-6)
