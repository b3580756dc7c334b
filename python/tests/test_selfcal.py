"""Self-calibration from Python: the same job as ``coilcal self-calibrate``, and its refusals."""

import numpy as np
import pytest

import coilcal


@pytest.fixture(scope="module")
def references(dataset, tmp_path_factory):
    """Four sensors' truth rows as the references."""
    truth = (dataset / "truth.tsv").read_text().splitlines()
    sensor = truth[0].split("\t").index("sensor")
    keep = {r.split("\t")[sensor] for r in truth[1:]}
    keep = sorted(keep)[:4]
    rows = [truth[0]] + [r for r in truth[1:] if r.split("\t")[sensor] in keep]
    p = tmp_path_factory.mktemp("refs") / "references.tsv"
    p.write_text("\n".join(rows) + "\n")
    return p


def _args(dataset):
    exc = dataset / "excitations.tsv"
    return (["--excitations", exc] if exc.exists() else []), (coilcal.read_excitations(exc) if exc.exists() else None)


def test_self_calibrate_equals_the_cli(dataset, cli_run, cli, references, tmp_path):
    extra, exc = _args(dataset)
    cli("self-calibrate", "--responses", dataset / "responses.tsv", "--references", references,
        "--channels", dataset / "channels.tsv", "--model", cli_run / "model.json", *extra,
        "-o", tmp_path / "cal.tsv", check=False)
    want = coilcal.read_calibration(tmp_path / "cal.tsv")
    cal, model, report = coilcal.self_calibrate(
        coilcal.read_responses(dataset / "responses.tsv"), coilcal.read_calibration(references),
        channels=coilcal.read_channels(dataset / "channels.tsv"), excitations=exc,
        model=coilcal.read_model(cli_run / "model.json"),
    )
    assert cal.channels == want.channels
    assert list(cal.status) == list(want.status)
    np.testing.assert_allclose(cal.positions, want.positions, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(cal.gains, want.gains, rtol=1e-6)
    # The model informs the coefficients, so the degree is its own.
    assert model.lmax == 5
    assert report["references"] == 8 and report["fitted"] > 0
    # The references are held where they were given.
    given = coilcal.read_calibration(references)
    i = [cal.channels.index(c) for c in given.channels]
    np.testing.assert_allclose(cal.positions[i], given.positions, atol=1e-12)


def test_self_calibrate_refuses_references_not_in_metres(dataset, cli_run, references):
    refs = coilcal.read_calibration(references)
    refs.positions = refs.positions * 1e3
    with pytest.raises(ValueError, match="coilcal files are in metres"):
        coilcal.self_calibrate(coilcal.read_responses(dataset / "responses.tsv"), refs,
                               channels=coilcal.read_channels(dataset / "channels.tsv"),
                               excitations=_args(dataset)[1], model=coilcal.read_model(cli_run / "model.json"))
