"""Every subcommand of the command line has a Python function of its name (dashes as underscores),
and the named results still read as the dicts they were."""

import re

import numpy as np

import coilcal


def test_every_cli_subcommand_has_a_python_function_of_its_name(cli):
    text = cli("--help").stdout
    commands = re.findall(r"^  ([a-z][a-z-]*)  ", text.split("Commands:")[1].split("Options:")[0], re.M)
    assert "fit-model" in commands and "self-calibrate" in commands
    for name in commands:
        if name == "help":
            continue
        py = name.replace("-", "_")
        assert py in coilcal.__all__ and callable(getattr(coilcal, py)), name
    assert coilcal.design_currents is coilcal.currents


def test_basis_equals_the_cli(cli, tmp_path):
    pts = np.array([[0.01, -0.02, 0.03], [0.1, 0.05, -0.07]])
    (tmp_path / "points.tsv").write_text("x\ty\tz\n" + "".join(f"{a}\t{b}\t{c}\n" for a, b, c in pts))
    cli("basis", "--points", tmp_path / "points.tsv", "--lmax", "3", "-o", tmp_path / "basis.tsv")
    rows = [line.split("\t") for line in (tmp_path / "basis.tsv").read_text().splitlines()[1:]]
    fields, degrees = coilcal.basis(pts, 3)
    assert fields.shape == (2, 15, 3)
    assert [(int(r[3]), int(r[4])) for r in rows[:15]] == degrees
    np.testing.assert_allclose(np.array([[float(x) for x in r[5:8]] for r in rows]).reshape(2, 15, 3),
                               fields, rtol=1e-12, atol=0)


def test_export_gives_named_reports_that_still_read_as_dicts(cli_run, cli, tmp_path):
    cal = coilcal.read_calibration(cli_run / "calibration.tsv")
    fil, fine = coilcal.export(cal, fil=tmp_path / "rec", fine_cal=tmp_path / "fine.dat", nominal_gain=2.7e9)
    assert isinstance(fil, coilcal.ExportReport) and isinstance(fine, coilcal.FineCalibrationReport)
    assert fil.written == fil["written"] == int(cal.ok.sum()) and fine["written"] == fine.written
    assert "written" in fil and fil.get("coordsystem") is None and "coordsystem" not in fil
    cli("export", cli_run / "calibration.tsv", "--fine-cal", tmp_path / "cli.dat", "--nominal-gain", "2.7e9")
    assert (tmp_path / "fine.dat").read_bytes() == (tmp_path / "cli.dat").read_bytes()


def test_the_stubs_declare_every_exported_name():
    from pathlib import Path

    stub = (Path(coilcal.__file__).parent / "__init__.pyi").read_text()
    for name in coilcal.__all__:
        assert re.search(rf"^(def|class) {name}\b|^{name} = |\b{name} as {name}\b|^{name}:", stub, re.M), name


def test_demo_refuses_bad_input_as_a_value_error(tmp_path):
    import pytest

    with pytest.raises(ValueError, match="refused"):
        coilcal.demo(tmp_path / "demo", preset="no-such-lab")
    with pytest.raises(TypeError, match="seed must be an int"):
        coilcal.demo(tmp_path / "demo", seed="1")
