#!/usr/bin/env bash
# The Python package exactly as a user installs it: `pip install ./python` (maturin from PyPI builds
# the release wheel) into its own virtual environment (target/pyenv-wheel; COILCAL_WHEEL_PYENV
# overrides it), then the `coilcal` command it installs and the Python tests against that install and
# the binary scripts/test.sh built.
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
# The `coilcal` command the wheel installs runs the command line (the tests compare it with the
# binary too: test_simulate.py).
"$VENV/bin/coilcal" --help >/dev/null
WHEEL_SIM=$(mktemp -d)
trap 'rm -rf "$WHEEL_SIM"' EXIT
"$VENV/bin/coilcal" simulate -o "$WHEEL_SIM/dataset"
"$BIN" simulate -o "$WHEEL_SIM/cli" >/dev/null
diff -r "$WHEEL_SIM/dataset" "$WHEEL_SIM/cli" >/dev/null || {
    echo "the wheel's coilcal simulate and the binary's wrote different datasets" >&2
    exit 1
}
COILCAL_BIN="$BIN" "$PY" -m pytest "$ROOT/python/tests" -q -p no:cacheprovider
