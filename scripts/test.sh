#!/usr/bin/env bash
# Every test of the project: the Rust workspace, then the Python package (python/) built from source
# with maturin and tested with pytest against the real MNE-Python from PyPI, in a virtual environment
# (target/pyenv, made when missing; COILCAL_PYENV overrides it).
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD

cargo test --workspace
# The binary the Python tests compare against (cargo test has built it; this is a no-op then).
cargo build -p coilcal-cli

VENV=${COILCAL_PYENV:-$ROOT/target/pyenv}
if [ ! -x "$VENV/bin/python" ]; then
    "${PYTHON:-python3}" -m venv "$VENV"
fi
PY="$VENV/bin/python"
"$PY" -m pip install -q --disable-pip-version-check --upgrade pip
"$PY" -m pip install -q --disable-pip-version-check maturin numpy mne pytest pandas
# Exactly what a user runs (`pip install ./python`: maturin from PyPI builds the wheel), sharing the
# workspace's target folder so that the library's release build is reused.
CARGO_TARGET_DIR="$ROOT/target" "$PY" -m pip install -q --disable-pip-version-check --force-reinstall --no-deps ./python

set +e
COILCAL_BIN="$ROOT/target/debug/coilcal" "$PY" -m pytest python/tests -q -p no:cacheprovider
rc=$?
set -e
if [ "$rc" -eq 5 ]; then
    echo "pytest collected no tests from python/tests: the Python tests are missing" >&2
    exit 1
fi
exit "$rc"
