"""The notebook-style example (examples/python/recording_to_dipoles.py) runs, and what it shows holds:
the calibration applied to the Raw makes MNE's dipole fits better than the CAD's."""

import runpy
import sys
from pathlib import Path

import numpy as np
import pytest

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "python" / "recording_to_dipoles.py"


def test_the_notebook_example_runs_and_the_calibration_improves_the_dipole_fits(tmp_path, monkeypatch):
    pytest.importorskip("matplotlib")
    pytest.importorskip("mne")
    monkeypatch.setattr(sys, "argv", [str(EXAMPLE), str(tmp_path)])
    g = runpy.run_path(str(EXAMPLE), run_name="__main__")
    assert (tmp_path / "dipole_errors.png").stat().st_size > 10_000
    cad, cal = (np.sqrt(np.mean(g["errors"][k] ** 2)) for k in ("CAD", "calibrated"))
    assert cal < 0.6e-3 and cal < cad / 2, (cad, cal)
    # The lock-in read the Raw's channels in its order, and the responses are V/A (nominal gain back on).
    assert g["responses"].channels == g["coils_raw"].ch_names
    assert np.nanmedian(np.abs(g["responses"].values)) > 1.0
    # The calibrated Raw's data carry the gains: nominal / calibrated, per channel.
    raw = g["raws"]["calibrated"]
    factor = raw.get_data()[:, 100] / g["brain_raw"].get_data()[:, 100]
    cal = g["cal"]
    want = np.array([g["NOMINAL_GAIN"] / cal[name].gain if cal[name].status == "ok" else 1.0
                     for name in raw.ch_names])
    np.testing.assert_allclose(factor, want, rtol=1e-9)
    assert all(ch["coil_type"] == 8002 for ch in raw.info["chs"])


def test_the_readme_python_example_runs_and_says_what_it_prints(tmp_path, monkeypatch, capsys):
    pytest.importorskip("mne")
    readme = (Path(__file__).resolve().parents[2] / "README.md").read_text()
    section = readme.split("## Python and MNE-Python")[1]
    code = section.split("```python\n")[1].split("```")[0]
    monkeypatch.chdir(tmp_path)
    g = {}
    exec(compile(code, "README.md", "exec"), g)
    printed = capsys.readouterr().out
    assert "<Calibration | 24 of 24 channels ok>" in printed
    assert g["cal"].ok.all() and float(printed.strip().splitlines()[-1]) < 1e-3
    assert all(ch["coil_type"] == 8002 for ch in g["raw"].info["chs"])
