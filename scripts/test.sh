#!/usr/bin/env bash
# Every test of the project, from one build: the Rust workspace (library, binary and the Python
# extension share one dependency resolution, so each crate is compiled once), then the Python package
# (python/) with that extension, tested by pytest against the real MNE-Python from PyPI in a virtual
# environment (target/pyenv, made when missing; COILCAL_PYENV overrides it).
#
# The wheel a user installs (`pip install ./python`, a release build by maturin) is tested by
# scripts/test-wheel.sh, which CI runs after this.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD

# One build of every test, example, the binary and the extension (the `--lib` of the workspace is
# what builds the extension; `cargo test` alone would not, and a later `cargo build -p` would resolve
# other features and compile the library again).
cargo build --workspace --lib --bins --tests --examples
if cargo nextest --version >/dev/null 2>&1; then
    # Runs the test binaries side by side (cargo test runs them one after another).
    cargo nextest run --workspace --no-fail-fast
else
    cargo test --workspace --lib --bins --tests --examples
fi
# The same selection as the build (a `-p` would resolve other features and compile the library again).
cargo test --workspace --doc

VENV=${COILCAL_PYENV:-$ROOT/target/pyenv}
if [ ! -x "$VENV/bin/python" ]; then
    "${PYTHON:-python3}" -m venv "$VENV"
fi
PY="$VENV/bin/python"
"$PY" -m pip install -q --disable-pip-version-check numpy mne pytest pandas

# The package as the build left it: the Python sources beside the extension cargo built.
PKG="$ROOT/target/pytest-package"
rm -rf "$PKG"
mkdir -p "$PKG"
cp -r python/coilcal "$PKG/coilcal"
rm -f "$PKG"/coilcal/*.so
cp target/debug/lib_coilcal.so "$PKG/coilcal/_coilcal.abi3.so"

BIN="$ROOT/target/debug/coilcal"
[ -x "$BIN" ] || { echo "the build left no $BIN" >&2; exit 1; }
set +e
PYTHONPATH="$PKG" COILCAL_BIN="$BIN" "$PY" -m pytest python/tests -q -p no:cacheprovider
rc=$?
set -e
if [ "$rc" -eq 5 ]; then
    echo "pytest collected no tests from python/tests: the Python tests are missing" >&2
    exit 1
fi
exit "$rc"
