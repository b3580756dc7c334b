"""Tracking from Python: the same job as ``coilcal track``, row for row, and its refusals."""

import numpy as np
import pytest

import coilcal


@pytest.fixture(scope="module")
def moving(tmp_path_factory, cli):
    """A simulated lab with a moving-array recording, its model, and the truth at t = 0 as the
    calibration."""
    d = tmp_path_factory.mktemp("moving")
    cli("simulate", "--motion", "-o", d / "lab")
    cli("fit-model", d / "lab" / "mapping.tsv", "--lmax", "5", "-o", d / "model.json")
    return d


def _recording(d):
    found = sorted((d / "lab").rglob("motion.npy"))
    assert found, "simulate --motion writes motion.npy"
    return found[0]


def test_track_equals_the_cli_row_for_row(moving, cli):
    d = moving
    rec = _recording(d)
    truth = d / "lab" / "truth.tsv"
    cli("track", rec, "--model", d / "model.json", "--calibration", truth, "--step", "1",
        "--rigid", d / "head.tsv", "-o", d / "track.tsv")
    model = coilcal.read_model(d / "model.json")
    cal = coilcal.read_calibration(truth)
    r = coilcal.track(model, cal, coilcal.read_recording(rec), step=1.0, rigid=True)
    rows = np.genfromtxt(d / "track.tsv", delimiter="\t", names=True, dtype=None, encoding="utf-8")
    n, c = r["gains"].shape
    assert len(rows) == n * c
    assert list(rows["channel"][:c]) == r["channels"]
    xyz = np.stack([rows["x"], rows["y"], rows["z"]], axis=1).reshape(n, c, 3)
    np.testing.assert_allclose(r["positions"], xyz, rtol=1e-5, atol=1e-9)
    np.testing.assert_allclose(r["time"], rows["time"][::c], rtol=1e-9)
    assert [s for row in r["status"] for s in row] == list(rows["status"])
    head = np.genfromtxt(d / "head.tsv", delimiter="\t", names=True, dtype=None, encoding="utf-8")
    np.testing.assert_allclose(r["head"][:, 0] * 1e3, head["dx_mm"], rtol=1e-5, atol=1e-6)
    assert r["ok"] > 0.9 * r["updates"]


def test_track_refuses_a_calibration_without_the_recordings_channels(moving):
    d = moving
    model = coilcal.read_model(d / "model.json")
    cal = coilcal.read_calibration(d / "lab" / "truth.tsv")
    rec = coilcal.read_recording(_recording(d))
    rec["channels"] = ["nonsense"] + list(rec["channels"][1:])
    with pytest.raises(ValueError, match="nonsense"):
        coilcal.track(model, cal, rec)
    with pytest.raises(ValueError, match="update must be one of"):
        coilcal.track(model, cal, coilcal.read_recording(_recording(d)), update="kalman")


def test_track_from_a_raw_equals_track_from_the_array(moving):
    mne = pytest.importorskip("mne")
    d = moving
    rec = coilcal.read_recording(_recording(d))
    model = coilcal.read_model(d / "model.json")
    cal = coilcal.read_calibration(d / "lab" / "truth.tsv")
    gain = 2.7e9
    raw = mne.io.RawArray(rec["data"] / gain, mne.create_info(rec["channels"], rec["sfreq"], "mag"),
                          verbose="error")
    raw.crop(tmax=4.0)
    rec["data"] = rec["data"][:, : raw.n_times]
    sched = [dict(d, stop=min(d["stop"], raw.n_times / rec["sfreq"])) for d in rec["schedule"]]
    a = coilcal.track(model, cal, dict(rec, schedule=sched), step=1.0)
    b = coilcal.track(model, cal, raw, schedule=sched, nominal_gain=gain, step=1.0)
    assert isinstance(b, coilcal.Track) and b.channels == a.channels
    np.testing.assert_allclose(b.positions, a.positions, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(b.gains, a.gains, rtol=1e-6)
    with pytest.raises(ValueError, match="needs schedule="):
        coilcal.track(model, cal, raw)
