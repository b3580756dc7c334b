"""Simulated labs written as dataset folders, as ``coilcal simulate``."""

from dataclasses import dataclass
import os
from pathlib import Path

from . import _coilcal
from ._logging import logger, step as _step, use_log_level


@dataclass(frozen=True)
class Simulated:
    """What :func:`simulate` wrote.

    Attributes
    ----------
    folder : pathlib.Path
        The dataset folder.
    paths : tuple of pathlib.Path
        Every file written (the folder joined with each file's name), in the order written.
    seed : int
        The lab's random seed.
    """

    folder: Path
    paths: tuple
    seed: int


def simulate(output, *, preset="paper", seed=None, config=None, excitations=None, motion=False, verbose=None):
    """Simulate a lab and write a dataset folder in the FORMATS.md layout, as ``coilcal simulate``.

    The same code as the command line: for the same arguments the files are byte for byte those of
    ``coilcal simulate``. The whole dataset is written or nothing (a failure leaves an old dataset as
    it was).

    Parameters
    ----------
    output : path-like
        The dataset folder (created when missing).
    preset : "paper" | "paper-realistic" | "halo"
        The lab: the experiment of Iivanainen et al. 2022; the same lab with the error sources the
        paper names; or a head-mounted array of 24 small loops around an OPM array (HALO-like).
        ``"paper_realistic"`` is taken too.
    seed : int | None
        Random seed; None keeps the configuration's (the preset's: 2022).
    config : path-like | None
        Lab configuration (TOML) for the paper's lab; every key it leaves out takes the ``"paper"``
        preset's value.
    excitations : path-like | None
        Also simulate the responses to these excitations (from ``coilcal currents`` or
        :func:`write_excitations`); the paper's lab only.
    motion : bool
        Also write ``recordings/motion.npy`` (the array moving along a smooth head movement, every
        coil driven at its own frequency) and its true pose, ``recordings/trajectory.tsv``; the
        paper's lab only.
    verbose : bool | str | int | None
        Control verbosity of the logging output.

    Returns
    -------
    simulated : Simulated
        The folder, the paths written and the seed.
    """
    if not isinstance(preset, str):
        raise TypeError(f"preset must be a str, got {type(preset).__name__}")
    word = preset.replace("_", "-")
    if seed is not None:
        if isinstance(seed, bool) or not hasattr(seed, "__index__"):
            raise TypeError(f"seed must be an int or None, got {type(seed).__name__}")
        seed = seed.__index__()
        if not 0 <= seed < 2**64:
            raise ValueError(f"seed must be from 0 to 2**64 - 1, got {seed}")
    # Refused here in the caller's own spelling and before the step is logged; the job refuses the
    # same combinations (for a direct call of the extension).
    if word == "halo" and (config is not None or excitations is not None or motion):
        raise ValueError(
            "preset='halo' takes no config, excitations or motion (its coils are driven one at a time)"
        )
    if config is not None and word == "paper-realistic":
        raise ValueError(
            f"config={os.fspath(config)!r} and preset={preset!r} together: the keys a configuration file "
            "leaves out take the 'paper' preset's values; start from the config.toml of a dataset simulated "
            "with that preset instead (it lists every key)"
        )
    fspath = lambda p: None if p is None else os.fspath(p)  # noqa: E731
    with use_log_level(verbose):
        with _step(f"Simulating the {word} lab"):
            r = _coilcal.simulate(os.fspath(output), word, seed, fspath(config), fspath(excitations), bool(motion))
        for line in r["report"]:
            logger.info(f"    {line}")
    return Simulated(folder=Path(r["folder"]), paths=tuple(Path(p) for p in r["paths"]), seed=int(r["seed"]))


def demo(output="coilcal-demo", *, preset="paper", seed=None, config=None, refine_placements=False,
         refine_sensor=False, self_calibrate=False):
    """Run the paper's whole experiment on the simulated lab, as ``coilcal demo``.

    The command line's own demo (the same code, run inside this package): models, excitations,
    fluxgate validation, OPM calibration, phantom localization; its report is printed and its
    figures, tables and ``report.html`` written into ``output``. It takes minutes.

    Parameters
    ----------
    output : path-like
        The output folder.
    preset : "paper" | "paper-realistic" | "halo"
        The lab (see :func:`simulate`).
    seed : int | None
        Random seed; None keeps the configuration's.
    config : path-like | None
        Lab configuration (TOML).
    refine_placements, refine_sensor, self_calibrate : bool
        Fit the coil models with placement refinement (and the fluxgate's own elements); also
        self-calibrate the OPM array.

    Returns
    -------
    folder : pathlib.Path
        The output folder.

    Raises
    ------
    ValueError
        For bad input (the command line's exit code 2); RuntimeError for a failed computation.
    """
    if not isinstance(preset, str):
        raise TypeError(f"preset must be a str, got {type(preset).__name__}")
    argv = ["coilcal", "demo", "--output", os.fspath(output), "--preset", preset.replace("_", "-")]
    if seed is not None:
        if isinstance(seed, bool) or not hasattr(seed, "__index__"):
            raise TypeError(f"seed must be an int or None, got {type(seed).__name__}")
        argv += ["--seed", str(seed.__index__())]
    if config is not None:
        argv += ["--config", os.fspath(config)]
    for flag, on in (("--refine-placements", refine_placements), ("--refine-sensor", refine_sensor),
                     ("--self-calibrate", self_calibrate)):
        if on:
            argv.append(flag)
    code = _coilcal.cli_main(argv)
    if code == 2:
        raise ValueError("the demo refused its input (its message is above)")
    if code != 0:
        raise RuntimeError(f"the demo failed (exit code {code}; its message is above)")
    return Path(output)
