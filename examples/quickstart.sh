#!/usr/bin/env bash
# The README's quick start: fit coil models to the shipped fluxgate mapping, design homogeneous and
# gradient excitations, and calibrate 16 simulated OPM channels from their responses.
# Usage: bash examples/quickstart.sh [OUTPUT_DIR]   (default: target/quickstart)
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release --quiet -p coilcal-cli
coilcal=target/release/coilcal
data=examples/quickstart
out=${1:-target/quickstart}
mkdir -p "$out"
set -x
"$coilcal" fit-model "$data/mapping.tsv" --lmax 5 -o "$out/model.json"
"$coilcal" currents "$out/model.json" --peak 0.5e-9 -o "$out/excitations.tsv"
"$coilcal" calibrate --model "$out/model.json" --responses "$data/responses.tsv" \
    --excitations "$out/excitations.tsv" --channels "$data/channels.tsv" \
    -o "$out/calibration.tsv" --positions "$out/positions.tsv"
{ set +x; } 2>/dev/null
echo
echo "Result: $out/calibration.tsv; the simulated truth is $data/truth.tsv."
