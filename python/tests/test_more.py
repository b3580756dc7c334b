"""Excitation design, lock-in detection, dipole localization and comparison: the same results as
the command line on the same inputs, and the known truth recovered."""

import json

import numpy as np
import pytest

import coilcal


def test_design_currents_equals_cli(cli_run, cli, tmp_path):
    model = coilcal.read_model(cli_run / "model.json")
    exc = coilcal.design_currents(model, peak=0.5e-9)
    coilcal.write_excitations(tmp_path / "py.tsv", exc)
    cli("currents", cli_run / "model.json", "--peak", "0.5e-9", "-o", tmp_path / "cli.tsv")
    assert (tmp_path / "py.tsv").read_bytes() == (tmp_path / "cli.tsv").read_bytes()
    assert exc.names[:3] == ["vsh_l1_m-1", "vsh_l1_m0", "vsh_l1_m1"]
    # Each design makes its component: purity near 1, and the peak field over the sphere is `peak`.
    assert (exc.purity > 0.9).all()
    back = coilcal.read_excitations(tmp_path / "cli.tsv")
    np.testing.assert_array_equal(back.currents, exc.currents)


def test_localize_equals_cli_and_finds_the_phantom(dataset, cli_run, cli, tmp_path):
    cal = coilcal.read_calibration(cli_run / "calibration.tsv")
    phantom = coilcal.read_responses(dataset / "phantom.tsv")
    assert phantom.channels == cal.channels
    dips = coilcal.localize(cal, phantom.values, sources=phantom.excitations)
    cli("localize", "--sensors", cli_run / "calibration.tsv", "--phantom", dataset / "phantom.tsv",
        "-o", tmp_path / "dipoles.tsv")
    ref = coilcal.read_dipoles(tmp_path / "dipoles.tsv")
    assert ref.sources == dips.sources and ref.status == dips.status
    np.testing.assert_array_equal(ref.positions, dips.positions)
    np.testing.assert_array_equal(ref.moments, dips.moments)
    truth = coilcal.read_dipoles(dataset / "phantom_truth.tsv")
    err = np.linalg.norm(dips.positions - truth.positions, axis=1)
    assert np.median(err) < 2e-3, err
    c = coilcal.compare(dips, truth)
    np.testing.assert_allclose(c["position"], err, rtol=1e-15)


def test_reject_outliers_equals_cli_and_drops_the_broken_channel(dataset, cli_run, cli, tmp_path):
    """One channel's phantom data broken (sign flipped, offset): reject_outliers=4 drops it, as
    the command line's --reject-outliers 4 does, and the fits agree exactly."""
    cal = coilcal.read_calibration(cli_run / "calibration.tsv")
    phantom = coilcal.read_responses(dataset / "phantom.tsv")
    broken = cal.channels[5]
    values = phantom.values.copy()
    values[5] = -values[5] + 0.5 * np.abs(values).max(axis=0)
    phantom.values = values
    coilcal.write_responses(tmp_path / "phantom_broken.tsv", phantom)
    dips = coilcal.localize(cal, values, sources=phantom.excitations, reject_outliers=4)
    assert all(broken in r for r in dips.rejected), dips.rejected
    cli("localize", "--sensors", cli_run / "calibration.tsv", "--phantom",
        tmp_path / "phantom_broken.tsv", "--reject-outliers", "4", "-o", tmp_path / "dipoles.tsv")
    ref = coilcal.read_dipoles(tmp_path / "dipoles.tsv")
    assert ref.status == dips.status
    np.testing.assert_array_equal(ref.positions, dips.positions)
    truth = coilcal.read_dipoles(dataset / "phantom_truth.tsv")
    assert np.median(np.linalg.norm(dips.positions - truth.positions, axis=1)) < 2e-3
    with pytest.raises(ValueError, match="above 1"):
        coilcal.localize(cal, values, reject_outliers=1.0)


def test_compare_is_the_distance_and_angle(dataset, cli_run):
    cal = coilcal.read_calibration(cli_run / "calibration.tsv")
    truth = coilcal.read_calibration(dataset / "truth.tsv")
    c = coilcal.compare(cal, truth)
    assert c["names"] == cal.channels
    np.testing.assert_allclose(c["position"], np.linalg.norm(cal.positions - truth.positions, axis=1), rtol=1e-12)
    cosang = np.clip(np.sum(cal.orientations * truth.orientations, axis=1), -1, 1)
    np.testing.assert_allclose(c["angle"], np.arccos(cosang), rtol=1e-6, atol=1e-12)
    rigid = coilcal.compare(cal, truth, align="rigid")
    assert rigid["position_stats"][1] <= c["position_stats"][1] + 1e-12
    np.testing.assert_allclose(rigid["rotation"] @ rigid["rotation"].T, np.eye(3), atol=1e-12)


def _recording(tmp_path):
    """Two channels, three drives (two at once), mains pickup and drift; known responses."""
    sfreq, n = 1000.0, 4000
    t = np.arange(n) / sfreq
    schedule = [
        dict(name="coil01", start=0.0, stop=2.0, frequency=20.0, amplitude=0.012, phase=0.0),
        dict(name="coil02", start=2.0, stop=4.0, frequency=20.0, amplitude=0.010, phase=0.3),
        dict(name="coil03", start=2.0, stop=4.0, frequency=33.0, amplitude=0.008, phase=0.0),
    ]
    truth = np.array([[150.0, -80.0, 40.0], [-30.0, 60.0, 210.0]])  # V/A
    rng = np.random.default_rng(3)
    data = np.zeros((2, n))
    for c in range(2):
        data[c] += 1e-3 * np.sin(2 * np.pi * 50 * t) + 2e-4 * t + rng.normal(scale=2e-4, size=n)
        for e, d in enumerate(schedule):
            on = (t >= d["start"]) & (t < d["stop"])
            drive = d["amplitude"] * np.sin(2 * np.pi * d["frequency"] * t + d["phase"])
            data[c] += np.where(on, truth[c, e] * drive, 0.0)
    npy = tmp_path / "rec.npy"
    np.save(npy, data)
    (tmp_path / "rec.json").write_text(json.dumps(
        {"sampling_frequency": sfreq, "channels": ["A-bx", "A-by"], "excitations": schedule}))
    return npy, truth


def test_lockin_equals_cli_and_recovers_the_responses(tmp_path, cli):
    npy, truth = _recording(tmp_path)
    rec = coilcal.read_recording(npy)
    r = coilcal.lockin(rec["data"], rec["sfreq"], rec["schedule"], rec["channels"])
    coilcal.write_responses(tmp_path / "py.tsv", r)
    cli("lockin", npy, "-o", tmp_path / "cli.tsv")
    assert (tmp_path / "py.tsv").read_bytes() == (tmp_path / "cli.tsv").read_bytes()
    assert (tmp_path / "py_sd.tsv").read_bytes() == (tmp_path / "cli_sd.tsv").read_bytes()
    err = np.abs(r.values - truth)
    assert (err < 5 * r.sd).all(), (err, r.sd)
    assert (r.correlation > 0.9).all()


def test_lockin_divides_out_a_lagging_sensors_response(tmp_path, cli):
    """Two first-order sensors (cut-offs 100 and 150 Hz) read three coils at 20, 40 and 80 Hz: the
    responses come out at DC, the cut-offs are fitted, as the command line gives them."""
    sfreq, n = 1000.0, 6000
    t = np.arange(n) / sfreq
    freqs, cutoffs = [20.0, 40.0, 80.0], [100.0, 150.0]
    schedule = [dict(name=f"coil0{e + 1}", start=2.0 * e, stop=2.0 * e + 2.0, frequency=f,
                     amplitude=0.01, phase=0.3 * e) for e, f in enumerate(freqs)]
    truth = np.array([[120.0, -35.0, 80.0], [-40.0, 60.0, 210.0]])  # V/A at DC
    rng = np.random.default_rng(5)
    data = rng.normal(scale=1e-3, size=(2, n)) + 0.3
    for c in range(2):
        for e, d in enumerate(schedule):
            x = d["frequency"] / cutoffs[c]
            on = (t >= d["start"]) & (t < d["stop"])
            wave = np.sin(2 * np.pi * d["frequency"] * t + d["phase"] - np.arctan(x))
            data[c] += np.where(on, truth[c, e] * d["amplitude"] * wave / np.hypot(1.0, x), 0.0)
    r = coilcal.lockin(data, sfreq, schedule, ["a", "b"])
    assert (np.abs(r.values - truth) < 5 * r.sd).all(), (r.values, r.sd)
    fr = r.frequency_response
    assert list(fr["corrected"]) == [True, True]
    assert (np.abs(fr["cutoff"] - cutoffs) < 5 * fr["cutoff_sd"]).all(), fr
    assert len(r.phases["channel"]) == 2 * len(freqs) and r.inconsistent_phase == []
    # The in-phase part alone is biased by cos^2 of the lag.
    x = np.array(freqs)[None, :] / np.array(cutoffs)[:, None]
    np.testing.assert_allclose(r.in_phase / truth, 1 / (1 + x**2), rtol=0.01)
    raw = coilcal.lockin(data, sfreq, schedule, ["a", "b"], frequency_response=False)
    np.testing.assert_allclose(raw.values / truth, 1 / np.hypot(1, x), rtol=0.01)
    with pytest.raises(ValueError, match="^latency must be from 0 to 1 s"):
        coilcal.lockin(data, sfreq, schedule, ["a", "b"], latency=-1e-3)
    np.save(tmp_path / "rec.npy", data)
    (tmp_path / "rec.json").write_text(json.dumps(
        {"sampling_frequency": sfreq, "channels": ["a", "b"], "excitations": schedule}))
    coilcal.write_responses(tmp_path / "py.tsv", r)
    cli("lockin", tmp_path / "rec.npy", "-o", tmp_path / "cli.tsv")
    assert (tmp_path / "py.tsv").read_bytes() == (tmp_path / "cli.tsv").read_bytes()


def test_lockin_refuses_a_drive_at_the_mains_frequency():
    data = np.zeros((1, 2000))
    with pytest.raises(ValueError, match="mains|line") as e:
        coilcal.lockin(data, 1000.0, [dict(name="c", start=0, stop=2, frequency=50.0, amplitude=1.0)])
    # The message names this package's keyword, not the command line's flag.
    assert "allow_line_collision=True" in str(e.value) and "--" not in str(e.value)


def test_refusals_name_python_keywords(cli_run, dataset):
    model = coilcal.read_model(cli_run / "model.json")
    with pytest.raises(ValueError, match="max_current") as e:
        coilcal.design_currents(model, peak=0.5e-9, max_current=1e-9)
    assert "--" not in str(e.value)
    with pytest.raises(ValueError, match="^peak must be a positive"):
        coilcal.design_currents(model, peak=-1.0)
    cal = coilcal.read_calibration(cli_run / "calibration.tsv")
    data = coilcal.read_responses(dataset / "phantom.tsv").values
    with pytest.raises(ValueError, match="^min_gof must be between 0 and 1"):
        coilcal.localize(cal, data, min_gof=2.0)
    with pytest.raises(ValueError, match="region takes six numbers"):
        coilcal.localize(cal, data, region=[0.0] * 5)
    # As on the command line: fewer channels than a dipole's 6 parameters is refused.
    with pytest.raises(ValueError, match="share 5 usable channels"):
        coilcal.localize(cal, data, exclude=[c for c in np.asarray(cal.channels)[np.asarray(cal.ok)][5:]])
    with pytest.raises(ValueError, match="^min_correlation must be between -1 and 1"):
        coilcal.lockin(np.ones((1, 2000)), 1000.0, [dict(name="c", start=0, stop=2, frequency=20.0, amplitude=1.0)],
                       min_correlation=2.0)


def test_the_example_runs_on_the_demo_dataset(dataset, tmp_path):
    import shutil
    import subprocess
    import sys
    from pathlib import Path

    data = tmp_path / "dataset"
    shutil.copytree(dataset, data)
    example = Path(__file__).resolve().parents[2] / "examples" / "python" / "calibrate_and_forward.py"
    r = subprocess.run([sys.executable, str(example), str(data)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert (data / "calibrated_sensors.png").stat().st_size > 10_000
    cad, cal = (float(line.split("forward error ")[1].rstrip("%")) for line in r.stdout.splitlines()
                if "forward error" in line)
    assert cal < 0.2 * cad


def test_long_work_releases_the_gil(dataset, cli_run):
    """While localize runs in a thread, the main thread keeps running Python code (with the GIL held
    it could run none until the call returned)."""
    import threading

    cal = coilcal.read_calibration(cli_run / "calibration.tsv")
    data = np.tile(coilcal.read_responses(dataset / "phantom.tsv").values, (1, 40))
    out = []
    t = threading.Thread(target=lambda: out.append(coilcal.localize(cal, data, verbose=False)))
    t.start()
    count = 0
    while t.is_alive():
        count += 1
    t.join()
    assert len(out[0]) == data.shape[1]
    assert count > 100, count
