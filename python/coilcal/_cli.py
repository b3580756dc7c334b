"""The ``coilcal`` command installed with the package: the command line of the ``coilcal`` binary,
run inside the extension (the same code), so that no separate build of it is needed."""

import sys

from . import _coilcal


def main():
    """Run ``coilcal`` with ``sys.argv`` and exit with its exit code (0 success, 1 a computation that
    failed, 2 bad input or options; 130 and 143 after SIGINT and SIGTERM)."""
    argv = list(sys.argv) or ["coilcal"]
    if argv[0].endswith(".py"):
        # `python -m coilcal._cli`: the usage lines name the command, not this file.
        argv[0] = "coilcal"
    sys.stdout.flush()
    sys.exit(_coilcal.cli_main(argv))


if __name__ == "__main__":
    main()
