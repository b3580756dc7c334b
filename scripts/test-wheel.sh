#!/usr/bin/env bash
# The Python package exactly as a user installs it: `pip install ./python` (maturin from PyPI builds
# the release wheel) into its own virtual environment (target/pyenv-wheel; COILCAL_WHEEL_PYENV
# overrides it), then the Python tests against that install and the binary scripts/test.sh built.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD

VENV=${COILCAL_WHEEL_PYENV:-$ROOT/target/pyenv-wheel}
if [ ! -x "$VENV/bin/python" ]; then
    "${PYTHON:-python3}" -m venv "$VENV"
fi
PY="$VENV/bin/python"
"$PY" -m pip install -q --disable-pip-version-check --upgrade pip
"$PY" -m pip install -q --disable-pip-version-check numpy mne pytest pandas
"$PY" -m pip install -q --disable-pip-version-check --force-reinstall --no-deps ./python

BIN="$ROOT/target/debug/coilcal"
[ -x "$BIN" ] || cargo build -p coilcal-cli
# From outside the source tree, so that `import coilcal` can only find the installed wheel.
cd "$ROOT/target"
COILCAL_BIN="$BIN" "$PY" -m pytest "$ROOT/python/tests" -q -p no:cacheprovider
