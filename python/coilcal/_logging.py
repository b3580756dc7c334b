"""Logging the way MNE-Python does it: a package logger and a ``verbose`` argument."""

import contextlib
import logging
import time

logger = logging.getLogger("coilcal")
if not logger.handlers:
    _handler = logging.StreamHandler()
    _handler.setFormatter(logging.Formatter("%(message)s"))
    logger.addHandler(_handler)
    logger.setLevel(logging.INFO)
    logger.propagate = False

_LEVELS = {
    "debug": logging.DEBUG,
    "info": logging.INFO,
    "warning": logging.WARNING,
    "error": logging.ERROR,
    "critical": logging.CRITICAL,
}


def _level(verbose):
    if verbose is None:
        return None
    if isinstance(verbose, bool):
        return logging.INFO if verbose else logging.WARNING
    if isinstance(verbose, int):
        return verbose
    if isinstance(verbose, str) and verbose.lower() in _LEVELS:
        return _LEVELS[verbose.lower()]
    raise ValueError(
        f"verbose must be None, a bool, an int or one of {sorted(_LEVELS)}, got {verbose!r}"
    )


@contextlib.contextmanager
def use_log_level(verbose):
    """Set the ``coilcal`` logger's level for the duration of a call (as ``mne.use_log_level``)."""
    level = _level(verbose)
    if level is None:
        yield
        return
    old = logger.level
    logger.setLevel(level)
    try:
        yield
    finally:
        logger.setLevel(old)


def set_log_level(verbose):
    """Set the ``coilcal`` logger's level: ``True``/``"info"``, ``False``/``"warning"``, ... ."""
    logger.setLevel(_level(verbose) or logging.INFO)


@contextlib.contextmanager
def step(what):
    """Log ``what...`` before a long step and ``[done in x s]`` after it."""
    logger.info(f"{what}...")
    t0 = time.perf_counter()
    yield
    logger.info(f"    [done in {time.perf_counter() - t0:.2f} s]")


def name_list(items, shown=10):
    """At most ``shown`` items, then how many more: a warning about many channels stays one line."""
    items = list(items)
    text = ", ".join(items[:shown])
    return text + (f" and {len(items) - shown} more" if len(items) > shown else "")
