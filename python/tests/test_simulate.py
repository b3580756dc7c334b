"""`coilcal.simulate` and the `coilcal` command installed with the package: the same code as the
command line, so the same files byte for byte, and a dataset the estimators recover the truth from."""

import hashlib
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import coilcal


def _tree(folder):
    """Every file under `folder` (relative path) with its SHA-256."""
    folder = Path(folder)
    return {
        p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="session")
def py_dataset(tmp_path_factory):
    """The paper's lab simulated in Python (seed 2022, as the CLI's `dataset`)."""
    out = tmp_path_factory.mktemp("pysim") / "dataset"
    return coilcal.simulate(out, verbose=False)


def test_simulate_writes_the_cli_dataset_byte_for_byte(py_dataset, dataset):
    assert py_dataset.seed == 2022
    assert _tree(py_dataset.folder) == _tree(dataset)
    # The paths it returns are every file it wrote, and only those.
    assert sorted(p.relative_to(py_dataset.folder).as_posix() for p in py_dataset.paths) == sorted(
        _tree(py_dataset.folder)
    )
    assert all(p.is_file() for p in py_dataset.paths)
    assert py_dataset.folder / "mapping.tsv" in py_dataset.paths


def test_simulated_in_python_calibration_recovers_the_truth(py_dataset, cli_run, tmp_path):
    d = py_dataset.folder
    model = coilcal.fit_model(coilcal.read_mapping(d / "mapping.tsv"), lmax=5)
    model.save(tmp_path / "model.json")
    assert (tmp_path / "model.json").read_bytes() == (cli_run / "model.json").read_bytes()
    cal = coilcal.calibrate(
        model, coilcal.read_responses(d / "responses.tsv"), sensors=coilcal.read_channels(d / "channels.tsv")
    )
    coilcal.write_calibration(tmp_path / "calibration.tsv", cal)
    assert (tmp_path / "calibration.tsv").read_bytes() == (cli_run / "calibration.tsv").read_bytes()
    assert cal.ok.all()
    c = coilcal.compare(cal, coilcal.read_calibration(d / "truth.tsv"))
    assert c["position_stats"][1] < 1e-3
    assert np.median(np.abs(c["gain"])) < 0.01


@pytest.mark.parametrize(
    "kwargs, args",
    [
        (dict(seed=7, motion=True), ["--seed", "7", "--motion"]),
        (dict(preset="paper_realistic", seed=3), ["--preset", "paper-realistic", "--seed", "3"]),
        (dict(preset="halo", seed=5), ["--preset", "halo", "--seed", "5"]),
    ],
)
def test_simulate_options_equal_the_cli(kwargs, args, cli, tmp_path):
    s = coilcal.simulate(tmp_path / "py", verbose=False, **kwargs)
    cli("simulate", "-o", tmp_path / "cli", *args)
    assert s.seed == kwargs["seed"]
    assert _tree(tmp_path / "py") == _tree(tmp_path / "cli")


def test_simulate_with_a_config_and_excitations_equals_the_cli(dataset, cli, cli_run, tmp_path):
    config = tmp_path / "config.toml"
    config.write_text("seed = 11\n")
    cli("currents", cli_run / "model.json", "--peak", "0.5e-9", "-o", tmp_path / "exc.tsv")
    s = coilcal.simulate(tmp_path / "py", config=config, excitations=tmp_path / "exc.tsv", verbose=False)
    cli("simulate", "-o", tmp_path / "cli", "--config", config, "--excitations", tmp_path / "exc.tsv")
    assert s.seed == 11
    assert _tree(tmp_path / "py") == _tree(tmp_path / "cli")


def test_simulate_refuses_in_python_words(tmp_path):
    with pytest.raises(ValueError, match="preset='halo' takes no config, excitations or motion"):
        coilcal.simulate(tmp_path / "x", preset="halo", motion=True)
    with pytest.raises(ValueError, match='preset must be one of "paper", "paper-realistic", "halo"'):
        coilcal.simulate(tmp_path / "x", preset="lab")
    with pytest.raises(ValueError, match="config=.* and preset='paper-realistic' together"):
        coilcal.simulate(tmp_path / "x", preset="paper-realistic", config=tmp_path / "c.toml")
    with pytest.raises(ValueError, match="seed must be from 0"):
        coilcal.simulate(tmp_path / "x", seed=-1)
    with pytest.raises(TypeError, match="seed must be an int"):
        coilcal.simulate(tmp_path / "x", seed=1.5)
    (tmp_path / "file").write_text("x")
    with pytest.raises(ValueError, match="is a file, not a folder"):
        coilcal.simulate(tmp_path / "file")
    with pytest.raises(ValueError, match="file not found"):
        coilcal.simulate(tmp_path / "x", excitations=tmp_path / "missing.tsv")
    assert not (tmp_path / "x").exists(), "nothing is written when the input is bad"


def _commands():
    """The package's command line run by `python -m coilcal._cli`, and the `coilcal` console script
    when the package is installed (beside this interpreter)."""
    out = [("module", [sys.executable, "-m", "coilcal._cli"])]
    script = Path(sys.executable).parent / ("coilcal.exe" if os.name == "nt" else "coilcal")
    if script.is_file():
        out.append(("script", [str(script)]))
    return out


@pytest.mark.parametrize("name, command", _commands(), ids=[n for n, _ in _commands()])
def test_the_package_command_is_the_cli(name, command, cli, dataset, tmp_path):
    env = dict(os.environ)
    run = lambda *a: subprocess.run([*command, *map(str, a)], capture_output=True, text=True, env=env)  # noqa: E731
    for args in (["--help"], ["simulate", "--help"], ["--version"]):
        got, want = run(*args), cli(*args)
        assert (got.returncode, got.stdout, got.stderr) == (0, want.stdout, want.stderr), args
    # Exit codes and messages as the binary's: a usage error (2), bad input (2).
    for args in (["simulate"], ["fit-model", tmp_path / "missing.tsv", "-o", tmp_path / "m.json"]):
        got, want = run(*args), cli(*args, check=False)
        assert (got.returncode, got.stdout, got.stderr) == (want.returncode, want.stdout, want.stderr), args
        assert got.returncode == 2
    r = run("simulate", "-o", tmp_path / "dataset")
    assert r.returncode == 0, r.stderr
    assert "wrote the dataset to" in r.stdout
    assert _tree(tmp_path / "dataset") == _tree(dataset)


def _package_command(*args):
    return subprocess.Popen(
        [sys.executable, "-m", "coilcal._cli", *map(str, args)],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )


@pytest.mark.skipif(os.name == "nt", reason="POSIX signals")
@pytest.mark.parametrize("signame, code", [("SIGINT", 130), ("SIGTERM", 143)])
def test_the_package_command_exits_128_plus_the_signal(signame, code, tmp_path):
    import errno
    import signal
    import time

    # The command reads its mapping from a FIFO: it waits there until it is signalled, however fast
    # the machine. A writer's non-blocking open succeeds only once the reader has opened the FIFO,
    # so the signal comes when the command's own code is running, past the interpreter's start.
    fifo = tmp_path / "mapping.tsv"
    os.mkfifo(fifo)
    p = _package_command("fit-model", fifo, "-o", tmp_path / "model.json")
    deadline = time.monotonic() + 60
    while True:
        try:
            writer = os.open(fifo, os.O_WRONLY | os.O_NONBLOCK)
            break
        except OSError as e:
            assert e.errno == errno.ENXIO, e
        assert p.poll() is None, "the command ended before it read its input"
        assert time.monotonic() < deadline, "the command never opened its input"
        time.sleep(0.005)
    try:
        p.send_signal(getattr(signal, signame))
        assert p.wait(timeout=60) == code
    finally:
        os.close(writer)
    assert not (tmp_path / "model.json").exists()


@pytest.mark.skipif(os.name == "nt", reason="POSIX signals")
@pytest.mark.parametrize("signame, code", [("SIGINT", 130), ("SIGTERM", 143)])
def test_a_signal_while_the_package_command_writes_leaves_no_temporaries(signame, code, tmp_path):
    import signal
    import time

    # Signalled as soon as an output's temporary appears; the demo may also have committed that
    # file just before (exit 0), or finished first on a fast machine: no temporary remains either way.
    p = _package_command("demo", "-o", tmp_path / "demo")
    deadline = time.monotonic() + 120
    while p.poll() is None and time.monotonic() < deadline:
        if any(".tmp-" in f.name for f in tmp_path.rglob("*")):
            p.send_signal(getattr(signal, signame))
            break
        time.sleep(0.001)
    assert p.wait(timeout=60) in (0, code)
    left = [f.name for f in tmp_path.rglob("*") if ".tmp-" in f.name]
    assert not left, left
