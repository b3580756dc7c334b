"""Sliding-window lock-in, schedules (built by coilcal.schedule or read from a sidecar) and lock-in
from an mne.io.Raw: each the command line's lock-in on the same recording and windows."""

import json
import os

import numpy as np
import pytest

import coilcal


def _windowed_recording(tmp_path, npy, sched, name):
    """The recording `npy` with the sidecar of `sched` beside a link to its samples."""
    link = tmp_path / f"{name}.npy"
    os.symlink(npy, link)
    side = json.loads(npy.with_suffix(".json").read_text())
    side["excitations"] = sched
    (tmp_path / f"{name}.json").write_text(json.dumps(side))
    return link


def _columns(r, cols):
    return coilcal.Responses(channels=r.channels, excitations=[r.excitations[j] for j in cols],
                             values=r.values[:, cols], sd=r.sd[:, cols])


def test_a_schedule_built_by_the_function_equals_the_sidecars(dataset):
    side = dataset / "recordings" / "multiplexed.json"
    read = coilcal.read_schedule(side)
    drives = [{k: d[k] for k in ("name", "frequency", "amplitude", "phase")} for d in read]
    assert coilcal.schedule(drives, duration=10.0) == read
    assert coilcal.schedule(side) == read
    assert coilcal.read_recording(side.with_suffix(".npy"))["schedule"] == read
    # The case: 8 coils for 60 s in 0.25 s windows, built by one call.
    eight = [dict(name=f"coil{c:02d}", frequency=11.0 + 4 * c, amplitude=0.01) for c in range(8)]
    s = coilcal.schedule(eight, duration=60.0, window=0.25)
    assert len(s) == 1920
    assert s[0] == dict(name="coil00@0", start=0.0, stop=0.25, frequency=11.0, amplitude=0.01, phase=0.0)
    assert s[239]["name"] == "coil00@239" and s[239]["stop"] == pytest.approx(60.0)
    assert len(coilcal.schedule(eight, duration=60.0, window=0.5, step=0.25)) == 8 * 239


def test_sliding_windows_equal_the_cli_on_the_same_windows(dataset, cli, tmp_path):
    npy = dataset / "recordings" / "multiplexed.npy"
    rec = coilcal.read_recording(npy)
    # Side by side (step = window): one pass, the CLI's lock-in of the windowed sidecar, byte for byte.
    r = coilcal.lockin(rec, window=2.0)
    assert r.excitations[:6] == [f"coil01@{k}" for k in range(5)] + ["coil02@0"]
    link = _windowed_recording(tmp_path, npy, coilcal.schedule(rec["schedule"], window=2.0), "side")
    cli("lockin", link, "-o", tmp_path / "cli.tsv")
    coilcal.write_responses(tmp_path / "py.tsv", r)
    assert (tmp_path / "py.tsv").read_bytes() == (tmp_path / "cli.tsv").read_bytes()
    assert (tmp_path / "py_sd.tsv").read_bytes() == (tmp_path / "cli_sd.tsv").read_bytes()
    np.testing.assert_allclose(r.time[:5], [1.0, 3.0, 5.0, 7.0, 9.0])
    assert r.drive[:6] == ["coil01"] * 5 + ["coil02"]
    # Overlapping windows of one coil (step < window): fitted in two passes of windows that do not
    # overlap, each the CLI's lock-in of that pass's windows.
    o = coilcal.lockin(rec["data"], rec["sfreq"], rec["schedule"], rec["channels"], window=2.0, step=1.0)
    assert len(o.excitations) == 17 * 9 and len(o.phases) == 2
    for p in (0, 1):
        cols = [j for j, k in enumerate(o.window_index) if k % 2 == p]
        sched = [dict(name=o.excitations[j], start=o.time[j] - 1.0, stop=o.time[j] + 1.0,
                      frequency=rec["schedule"][j // 9]["frequency"],
                      amplitude=rec["schedule"][j // 9]["amplitude"], phase=rec["schedule"][j // 9]["phase"])
                 for j in cols]
        link = _windowed_recording(tmp_path, npy, sched, f"pass{p}")
        cli("lockin", link, "-o", tmp_path / f"cli{p}.tsv")
        coilcal.write_responses(tmp_path / f"py{p}.tsv", _columns(o, cols))
        assert (tmp_path / f"py{p}.tsv").read_bytes() == (tmp_path / f"cli{p}.tsv").read_bytes()
    # The windows side by side are the overlapping set's even ones.
    even = [j for j, k in enumerate(o.window_index) if k % 2 == 0]
    np.testing.assert_array_equal(o.values[:, even], r.values)
    # Every drive's window k as the single coils' responses, under the drives' names.
    w = o.window(3)
    assert w.excitations == [d["name"] for d in rec["schedule"]]
    np.testing.assert_array_equal(w.values, o.values[:, o.window_index == 3])


def test_the_raw_path_equals_the_array_path(dataset):
    mne = pytest.importorskip("mne")
    rec = coilcal.read_recording(dataset / "recordings" / "multiplexed.npy")
    gain = 2.7e9  # V/T: the data in tesla, as a reader scaled them with the nominal gain
    info = mne.create_info(rec["channels"], rec["sfreq"], "mag")
    raw = mne.io.RawArray(rec["data"] / gain, info, verbose="error")
    a = coilcal.lockin(rec, window=5.0)
    b = coilcal.lockin(raw, rec["schedule"], window=5.0, nominal_gain=gain)
    assert b.channels == raw.ch_names and b.excitations == a.excitations
    np.testing.assert_allclose(b.values, a.values, rtol=1e-9)
    np.testing.assert_allclose(b.sd, a.sd, rtol=1e-6)
    # Without the nominal gain the tesla data give T/A; a Raw's own sfreq, and a sidecar as schedule.
    t = coilcal.lockin(raw, schedule=dataset / "recordings" / "multiplexed.json")
    whole = coilcal.lockin(rec)
    np.testing.assert_allclose(t.values * gain, whole.values, rtol=1e-9)
    with pytest.raises(ValueError, match="sfreq=500"):
        coilcal.lockin(raw, 500.0, rec["schedule"])


def test_window_errors_name_the_python_arguments(dataset):
    rec = coilcal.read_recording(dataset / "recordings" / "multiplexed.npy")
    with pytest.raises(ValueError, match=r"window=20 s is longer than drive coil01"):
        coilcal.lockin(rec, window=20.0)
    with pytest.raises(ValueError, match="step .* needs window"):
        coilcal.lockin(rec, step=1.0)
    with pytest.raises(ValueError, match="window must be a time in s above 0"):
        coilcal.schedule(rec["schedule"], window=-1.0)
    with pytest.raises(TypeError, match=r"schedule\[0\] must be a dict"):
        coilcal.lockin(rec["data"], rec["sfreq"], [("coil01", 0, 10, 11.0, 1e-3)])
    with pytest.raises(ValueError, match="give duration"):
        coilcal.schedule([dict(name="c", frequency=20.0, amplitude=1.0)], window=1.0)
    with pytest.raises(ValueError, match="nominal_gain scales the tesla channels"):
        coilcal.lockin(rec, nominal_gain=2.7e9)


def test_transposed_data_is_refused_with_a_hint():
    with pytest.raises(ValueError, match=r"data must be \(n_channels, n_samples\) \(transposed\? give data.T\)"):
        coilcal.lockin(np.zeros((2000, 2)), 1000.0, [dict(name="c", start=0, stop=2, frequency=20.0, amplitude=1.0)])
