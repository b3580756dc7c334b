"""A calibration applied to an mne.io.Raw (gains on the data), and failed channels through MNE's later
steps (maxwell_filter, interpolate_bads, make_forward_solution, write_fine_calibration) on every route,
with the real mne."""

import runpy
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

import coilcal
import coilcal.mne

mne = pytest.importorskip("mne")

NOMINAL_GAIN = 2.7e9  # V/T: the simulated OPMs' nominal 2.7 V/nT
ORIGIN = (0.01, -0.12, 0.05)  # the phantom's sphere centre (m, device = head frame here)
FAILED = (5, 10)


def fil_name(name):
    stem, axis = name.rsplit("-b", 1)
    return f"{stem}-{axis.upper()}"


@pytest.fixture(scope="module")
def model(cli_run):
    return coilcal.read_model(cli_run / "model.json")


@pytest.fixture(scope="module")
def cad(dataset):
    return coilcal.read_channels(dataset / "channels.tsv")


@pytest.fixture(scope="module")
def truth(dataset):
    return coilcal.read_calibration(dataset / "truth.tsv")


@pytest.fixture(scope="module")
def calibration(dataset, model):
    return coilcal.calibrate(model, coilcal.read_responses(dataset / "responses.tsv"),
                             sensors=coilcal.read_channels(dataset / "channels.tsv"), verbose="error")


@pytest.fixture(scope="module")
def failed_calibration(dataset, model):
    """Channel 5 dead (no responses), channel 10 excluded: both have NaN geometry."""
    r = coilcal.read_responses(dataset / "responses.tsv")
    r.values[FAILED[0], :] = np.nan
    ch = coilcal.read_channels(dataset / "channels.tsv")
    ch.bad[FAILED[1]] = True
    cal = coilcal.calibrate(model, r, sensors=ch, verbose="error")
    assert list(np.flatnonzero(~cal.ok)) == list(FAILED)
    assert np.isnan(cal.positions[list(FAILED)]).all()
    return cal


def blank_info(names):
    info = mne.create_info(list(names), 1000.0, "mag")
    with info._unlock():
        info["dev_head_t"] = mne.transforms.Transform("meg", "head")
    return info


def recording(truth, names, n=500):
    """A Raw whose samples are a known true field (T) read with the true gains and scaled to tesla with
    the nominal gain, as a recording's are; and the true field."""
    rng = np.random.default_rng(23)
    field = rng.normal(scale=1e-12, size=(len(truth), n))
    data = field * (truth.gains / NOMINAL_GAIN)[:, None]
    return mne.io.RawArray(data, blank_info(names), verbose="error"), field


def test_apply_calibration_to_raw_puts_the_gains_on_the_data(calibration, truth, tmp_path):
    cal = calibration
    assert cal.ok.all()
    raw, field = recording(truth, [fil_name(n) for n in cal.channels])
    before = raw.get_data() / field
    assert np.abs(before - 1).max() > 0.01  # the nominal gain is some per cent off
    out = coilcal.mne.apply_calibration_to_raw(raw, cal, NOMINAL_GAIN, verbose="error")
    assert out is not raw
    np.testing.assert_array_equal(raw.get_data() / field, before)  # copy=True left the input alone
    # Each ok channel's samples times nominal / calibrated gain, exactly.
    np.testing.assert_allclose(out.get_data(), raw.get_data() * (NOMINAL_GAIN / cal.gains)[:, None], rtol=1e-12)
    # Against the true field: the estimated gains are within 1.2 % of the truth on this dataset (a bias
    # of 0.8 % on average, the calibration's own accuracy), where the nominal gain is 5 % off.
    ratio = out.get_data() / field
    assert np.abs(ratio - 1).max() < 0.015, np.abs(ratio - 1).max()
    assert np.abs(ratio - 1).max() < 0.5 * np.abs(before - 1).max()
    # With the true gains as the calibration, data / true field is 1 to well within 0.5 %.
    exact = coilcal.mne.apply_calibration_to_raw(raw, truth, NOMINAL_GAIN, verbose="error")
    assert np.abs(exact.get_data() / field - 1).max() < 0.005
    for i, ch in enumerate(out.info["chs"]):
        np.testing.assert_array_equal(ch["loc"][:3], cal.positions[i])
        assert ch["coil_type"] == coilcal.mne.OPM_COIL_TYPE
        assert ch["cal"] == raw.info["chs"][i]["cal"]
    # Saved and read back, the data stay calibrated.
    out.save(tmp_path / "cal_raw.fif", verbose="error")
    back = mne.io.read_raw_fif(tmp_path / "cal_raw.fif", preload=True, verbose="error")
    np.testing.assert_allclose(back.get_data(), out.get_data(), rtol=1e-6)
    np.testing.assert_allclose(back.info["chs"][3]["loc"], out.info["chs"][3]["loc"])
    # In place, as MNE's copy=False.
    same = coilcal.mne.apply_calibration_to_raw(raw, cal, NOMINAL_GAIN, copy=False, verbose="error")
    assert same is raw
    np.testing.assert_array_equal(raw.get_data(), out.get_data())
    # A per-channel nominal gain: a channel it lacks keeps its samples.
    gains = {c: NOMINAL_GAIN for c in cal.channels[1:]}
    raw2, _ = recording(truth, [fil_name(n) for n in cal.channels])
    part = coilcal.mne.apply_calibration_to_raw(raw2, cal, gains, verbose="error")
    np.testing.assert_array_equal(part.get_data()[0], raw2.get_data()[0])
    np.testing.assert_allclose(part.get_data()[1:], out.get_data()[1:], rtol=1e-12)


def test_apply_calibration_to_raw_needs_loaded_data_in_place(calibration, truth, tmp_path):
    cal = calibration
    raw, field = recording(truth, [fil_name(n) for n in cal.channels])
    raw.save(tmp_path / "rec_raw.fif", verbose="error")
    lazy = mne.io.read_raw_fif(tmp_path / "rec_raw.fif", preload=False, verbose="error")
    with pytest.raises(RuntimeError, match="load_data"):
        coilcal.mne.apply_calibration_to_raw(lazy, cal, NOMINAL_GAIN, copy=False)
    out = coilcal.mne.apply_calibration_to_raw(lazy, truth, NOMINAL_GAIN, verbose="error")
    assert np.abs(out.get_data() / field - 1).max() < 0.005
    assert not lazy.preload
    with pytest.raises(TypeError, match="nominal_gain"):
        coilcal.mne.apply_calibration_to_raw(raw, cal, None)
    with pytest.raises(ValueError, match="positive"):
        coilcal.mne.apply_calibration_to_raw(raw, cal, -1.0)
    with pytest.raises(TypeError, match="mne.io.Raw"):
        coilcal.mne.apply_calibration_to_raw(raw.info, cal, NOMINAL_GAIN)


def test_apply_calibration_refuses_a_raw_and_points_to_the_raw_function(calibration, truth):
    raw, _ = recording(truth, [fil_name(n) for n in calibration.channels])
    with pytest.raises(TypeError, match="apply_calibration_to_raw"):
        coilcal.mne.apply_calibration(raw, calibration)
    assert "no data" in coilcal.mne.apply_calibration.__doc__.splitlines()[0]


def test_apply_calibration_gives_the_opm_coil_type_of_mne_fil_reader(calibration):
    from mne.io.constants import FIFF

    assert coilcal.mne.OPM_COIL_TYPE == FIFF.FIFFV_COIL_QUSPIN_ZFOPM_MAG2
    info = blank_info([fil_name(n) for n in calibration.channels])
    assert info["chs"][0]["coil_type"] == FIFF.FIFFV_COIL_VV_MAG_T3  # a SQUID magnetometer
    out = coilcal.mne.apply_calibration(info, calibration, verbose="error")
    assert {ch["coil_type"] for ch in out["chs"]} == {FIFF.FIFFV_COIL_QUSPIN_ZFOPM_MAG2}
    # Another OPM coil type is kept.
    with info._unlock():
        info["chs"][0]["coil_type"] = FIFF.FIFFV_COIL_FIELDLINE_OPM_MAG_GEN1
    out = coilcal.mne.apply_calibration(info, calibration, verbose="error")
    assert out["chs"][0]["coil_type"] == FIFF.FIFFV_COIL_FIELDLINE_OPM_MAG_GEN1


def test_the_example_forward_model_uses_an_opm_coil_type(dataset, tmp_path, monkeypatch):
    from mne.io.constants import FIFF

    example = Path(__file__).resolve().parents[2] / "examples" / "python" / "calibrate_and_forward.py"
    data = tmp_path / "dataset"
    shutil.copytree(dataset, data)
    monkeypatch.setattr(sys, "argv", [str(example), str(data)])
    g = runpy.run_path(str(example), run_name="__main__")
    assert (data / "calibrated_sensors.png").is_file()
    for info in (g["info"], g["blank_info"]()):
        assert {ch["coil_type"] for ch in info["chs"]} == {FIFF.FIFFV_COIL_QUSPIN_ZFOPM_MAG2}
    fwd, _ = mne.make_forward_dipole(g["dipole"], g["sphere"], g["info"], verbose="error")
    assert {ch["coil_type"] for ch in fwd["info"]["chs"]} == {FIFF.FIFFV_COIL_QUSPIN_ZFOPM_MAG2}


def _maxwell_interpolate_forward(raw, tmp_path, cal):
    """maxwell_filter, interpolate_bads, make_forward_solution and write_fine_calibration on a Raw with
    failed channels bad: every output finite."""
    bads = list(raw.info["bads"])
    assert len(bads) == len(FAILED)
    for b in bads:
        loc = raw.info["chs"][raw.ch_names.index(b)]["loc"]
        assert np.isfinite(loc[:12]).all()
    sss = mne.preprocessing.maxwell_filter(raw, origin=ORIGIN, int_order=4, ext_order=2, coord_frame="meg",
                                           verbose="error")
    assert np.isfinite(sss.get_data()).all()
    interp = raw.copy().interpolate_bads(origin=ORIGIN, verbose="error")
    assert np.isfinite(interp.get_data()).all()
    assert interp.info["bads"] == []
    sphere = mne.make_sphere_model(r0=ORIGIN, head_radius=None, verbose="error")
    rr = np.array(ORIGIN) + np.array([[0.0, 0.0, 0.02], [0.02, 0.0, 0.0], [0.0, 0.02, 0.0]])
    nn = np.tile([0.0, 0.0, 1.0], (3, 1))
    src = mne.setup_volume_source_space(pos=dict(rr=rr, nn=nn), verbose="error")
    fwd = mne.make_forward_solution(raw.info, trans=None, src=src, bem=sphere, eeg=False, verbose="error")
    assert fwd["sol"]["data"].shape[0] == len(raw.ch_names)
    assert np.isfinite(fwd["sol"]["data"]).all()
    r = coilcal.write_fine_calibration(tmp_path / "sss_cal.dat", cal, NOMINAL_GAIN, info=raw.info, verbose="error")
    assert sorted(n for n, _ in r["cad"]) == sorted(bads)
    fc = mne.preprocessing.read_fine_calibration(tmp_path / "sss_cal.dat")
    assert np.isfinite(np.array(fc["locs"])).all()
    sss = mne.preprocessing.maxwell_filter(raw, origin=ORIGIN, int_order=4, ext_order=2, coord_frame="meg",
                                           calibration=str(tmp_path / "sss_cal.dat"), verbose="error")
    assert np.isfinite(sss.get_data()).all()


def test_failed_channels_through_the_raw_route(failed_calibration, truth, cad, tmp_path):
    cal = failed_calibration
    names = [fil_name(n) for n in cal.channels]
    raw, _ = recording(truth, names)
    out = coilcal.mne.apply_calibration_to_raw(raw, cal, NOMINAL_GAIN, channels=cad, verbose="error")
    assert sorted(out.info["bads"]) == sorted(names[i] for i in FAILED)
    for i in FAILED:
        np.testing.assert_array_equal(out.info["chs"][i]["loc"][:3], cad.positions[i])
        np.testing.assert_allclose(out.info["chs"][i]["loc"][9:12], cad.orientations[i], atol=1e-12)
        np.testing.assert_array_equal(out.get_data()[i], raw.get_data()[i])  # no gain for them
    _maxwell_interpolate_forward(out, tmp_path, cal)
    # The Info route does the same.
    info = coilcal.mne.apply_calibration(raw.info, cal, channels=cad, verbose="error")
    for i in FAILED:
        np.testing.assert_array_equal(info["chs"][i]["loc"], out.info["chs"][i]["loc"])
    # Without the channels table, the failed channel's loc stays NaN and a warning says what to give;
    # write_fine_calibration then says it in Python's terms.
    bare = coilcal.mne.apply_calibration(raw.info, cal, verbose="error")
    assert np.isnan(bare["chs"][FAILED[0]]["loc"]).all()
    with pytest.raises(ValueError, match="channels=coilcal.read_channels"):
        coilcal.write_fine_calibration(tmp_path / "x.dat", cal, NOMINAL_GAIN, info=bare)
    assert not (tmp_path / "x.dat").exists()


def test_failed_channels_through_the_fil_route(failed_calibration, cad, dataset, tmp_path, cli):
    from test_mne import write_fil_recording

    cal = failed_calibration
    names = [fil_name(n) for n in cal.channels]
    roots = []
    for how in ("py", "cli"):
        root = tmp_path / how / "sub-01_task-cal"
        binfile = write_fil_recording(root, names)
        if how == "py":
            r = coilcal.export_fil(root, cal, channels=cad, verbose="error")
            assert sorted(r["nominal"]) == sorted(names[i] for i in FAILED)
            assert r["written"] == len(names)
        else:
            coilcal.write_calibration(tmp_path / "calibration.tsv", cal)
            cli("export", tmp_path / "calibration.tsv", "--fil", root, "--channels", dataset / "channels.tsv")
        roots.append((root, binfile))
    for suffix in ("_positions.tsv", "_channels.tsv"):
        a, b = (r.parent / (r.name + suffix) for r, _ in roots)
        assert a.read_bytes() == b.read_bytes(), suffix
    raw = mne.io.read_raw_fil(roots[0][1], preload=True, verbose="error")
    raw.pick("meg")
    assert sorted(raw.info["bads"]) == sorted(names[i] for i in FAILED)
    for i in FAILED:
        ch = raw.info["chs"][raw.ch_names.index(names[i])]
        np.testing.assert_allclose(ch["loc"][:3], cad.positions[i], rtol=0, atol=1e-15)
    with raw.info._unlock():
        raw.info["dev_head_t"] = mne.transforms.Transform("meg", "head")
    _maxwell_interpolate_forward(raw, tmp_path, cal)

