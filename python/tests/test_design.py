"""Design from Python: the same jobs as ``coilcal design``, ``design-mapping`` and ``fit-geometry``,
row for row on the simulated datasets, and a refusal of each."""

import json

import numpy as np
import pytest

import coilcal


@pytest.fixture(scope="module")
def halo(tmp_path_factory, cli):
    d = tmp_path_factory.mktemp("halo") / "halo"
    cli("simulate", "--preset", "halo", "-o", d)
    return d


def _table(path):
    return np.genfromtxt(path, delimiter="\t", names=True, dtype=None, encoding="utf-8", missing_values="n/a")


def _numbers(column):
    """A column of numbers with ``n/a`` (read as NaN) for an infinite bound."""
    x = np.array([np.nan if str(v) == "n/a" else float(v) for v in column])
    return np.where(np.isnan(x), np.inf, x)


def test_design_equals_the_cli_row_for_row(dataset, cli_run, cli, tmp_path):
    out = tmp_path / "design.tsv"
    args = ["--model", cli_run / "model.json", "--channels", dataset / "channels.tsv", "--noise", "1e-13",
            "--peak", "1e-9"]
    printed = cli("design", *args, "--suggest", "-o", out).stdout
    model = coilcal.read_model(cli_run / "model.json")
    r = coilcal.design(model, coilcal.read_channels(dataset / "channels.tsv"), noise=1e-13, peak=1e-9, suggest=True)
    rows = _table(out)
    assert list(rows["channel"]) == r["channels"]
    assert list(rows["sensor"]) == r["sensors"]
    assert list(rows["status"]) == r["status"]
    xyz = np.stack([rows["x"], rows["y"], rows["z"]], axis=1)
    np.testing.assert_allclose(r["positions"], xyz, rtol=1e-9, atol=1e-12)
    for key in ("sd_pos", "sd_angle", "sd_gain", "condition"):
        np.testing.assert_allclose(r[key], _numbers(rows[key]), rtol=1e-6, err_msg=key)
    np.testing.assert_array_equal(r["rank"], rows["rank"])
    np.testing.assert_array_equal(r["params"], rows["params"])
    assert len(r["currents"]) == len(model.coils) and r["peak_points"] == "sphere"
    # The ranking printed by the command line: its ten best, in order.
    best = r["ranking"]["candidates"][:10]
    table = printed[printed.index("unidentifiable"):]
    places = [table.index(name) for name in best]
    assert places == sorted(places)
    assert f"{r['ranking']['worst_sd_pos'][0] * 1e3:.4f}" in printed


def test_design_refuses_a_grid_with_a_geometric_model_and_a_bad_noise(dataset, cli_run, halo):
    with pytest.raises(ValueError, match="geometric model has no VSH coefficients: grid"):
        coilcal.design(halo / "geometry.json", grid=0.02, noise=1e-13, peak=1e-9)
    model = coilcal.read_model(cli_run / "model.json")
    with pytest.raises(ValueError, match="^noise must be a positive field noise in T, got -1"):
        coilcal.design(model, coilcal.read_channels(dataset / "channels.tsv"), noise=-1.0, peak=1e-9)


def test_design_mapping_equals_the_cli(dataset, cli, tmp_path):
    out = tmp_path / "design_mapping.tsv"
    cli("design-mapping", "--candidates", dataset / "mapping.tsv", "--count", "12", "--lmax", "3",
        "--criterion", "d", "-o", out)
    r = coilcal.design_mapping(coilcal.read_mapping(dataset / "mapping.tsv"), count=12, lmax=3, criterion="d")
    rows = _table(out)
    assert [str(p) for p in rows["placement"]] == r["placements"]
    np.testing.assert_allclose(r["positions"], np.stack([rows["x"], rows["y"], rows["z"]], axis=1), rtol=1e-9)
    np.testing.assert_allclose(r["d_ratio"], rows["d_ratio"], rtol=1e-6)
    np.testing.assert_allclose(r["a_ratio"], _numbers(rows["a_ratio"]), rtol=1e-6)
    # A grid, and the default criterion (A-optimal, as the command line's).
    cli("design-mapping", "--grid", "0.02", "--radius", "0.05", "--count", "10", "--lmax", "2", "-o", out)
    g = coilcal.design_mapping(grid=0.02, radius=0.05, count=10, lmax=2)
    assert [str(p) for p in _table(out)["placement"]] == g["placements"]


def test_design_mapping_refuses_a_grid_without_radius_and_an_unknown_criterion():
    with pytest.raises(ValueError, match="grid needs radius"):
        coilcal.design_mapping(grid=0.02, count=4)
    with pytest.raises(ValueError, match='criterion must be one of "a", "d", got "e"'):
        coilcal.design_mapping(grid=0.02, radius=0.05, count=4, criterion="e")


def test_fit_geometry_writes_what_the_cli_writes(halo, cli, tmp_path):
    out = tmp_path / "refined.json"
    cli("fit-geometry", halo / "geometry.json", "--mapping", halo / "mapping.tsv", "-o", out)
    r = coilcal.fit_geometry(halo / "geometry.json", halo / "mapping.tsv")
    assert r["geometry"] == out.read_text()
    fit = json.loads(r["geometry"])
    assert r["refined"] == 24 and len(r["coils"]) == 24
    assert r["status"] == ["refined"] * 24
    assert np.all(r["nrmse_after"] < r["nrmse_before"])
    # The same from the mapping in memory, and the refined model usable by design.
    m = coilcal.fit_geometry(halo / "geometry.json", coilcal.read_mapping(halo / "mapping.tsv"))
    assert m["geometry"] == r["geometry"]
    path = tmp_path / "mine.json"
    path.write_text(r["geometry"])
    d = coilcal.design(path, coilcal.read_channels(halo / "channels.tsv"), noise=1e-13, peak=1e-9)
    assert d["peak_points"] == "channels" and len(d["channels"]) > 0
    assert [f["status"] for f in fit["fit"]] == r["status"]


def test_fit_geometry_refuses_a_mapping_in_the_wrong_unit(halo):
    mapping = coilcal.read_mapping(halo / "mapping.tsv")
    mapping.values = mapping.values * 1e9
    with pytest.raises(ValueError, match="look like nT/A"):
        coilcal.fit_geometry(halo / "geometry.json", mapping)
