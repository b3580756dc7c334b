"""Shared fixtures: the `coilcal` binary, a simulated dataset with known truth, and the CLI's results
on it (the reference the Python results must equal)."""

import os
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _binary():
    env = os.environ.get("COILCAL_BIN")
    if env:
        return Path(env)
    for profile in ("debug", "release"):
        p = ROOT / "target" / profile / "coilcal"
        if p.is_file():
            return p
    found = shutil.which("coilcal")
    if found:
        return Path(found)
    raise RuntimeError(
        "no coilcal binary: build it with `cargo build -p coilcal-cli` or set COILCAL_BIN"
    )


@pytest.fixture(scope="session")
def cli():
    """Run the coilcal command line; returns the CompletedProcess (check=True unless told)."""
    exe = _binary()

    def run(*args, check=True, cwd=None):
        r = subprocess.run([str(exe), *map(str, args)], capture_output=True, text=True, cwd=cwd)
        if check and r.returncode != 0:
            raise AssertionError(f"coilcal {' '.join(map(str, args))} failed ({r.returncode}):\n{r.stderr}")
        return r

    return run


@pytest.fixture(scope="session")
def dataset(tmp_path_factory, cli):
    """The paper's simulated lab (seed 2022): mapping, responses, channels (CAD), truth."""
    d = tmp_path_factory.mktemp("sim") / "dataset"
    cli("simulate", "-o", d)
    return d


@pytest.fixture(scope="session")
def cli_run(dataset, cli, tmp_path_factory):
    """The CLI's model.json and calibration.tsv on the dataset."""
    out = tmp_path_factory.mktemp("cli")
    cli("fit-model", dataset / "mapping.tsv", "--lmax", "5", "-o", out / "model.json")
    cli(
        "calibrate",
        "--model", out / "model.json",
        "--responses", dataset / "responses.tsv",
        "--channels", dataset / "channels.tsv",
        "-o", out / "calibration.tsv",
        "--positions", out / "positions.tsv",
    )
    return out
