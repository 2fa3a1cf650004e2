#!/usr/bin/env bash
# The built-in demo (run by `make demo`): `sceneopt demo` renders a fresh multi-view scene of the
# built-in objects (1 scene x 5 views at 640x480: the mug with its handle hidden in some views, the
# symmetric box, bottle and plate), then detects, estimates every view, optimizes the scene, prints
# the single-view and the multi-view BOP19 scores side by side and writes OUT/run/scene.rrd.
#
# Usage: examples/demo.sh [OUT] [sceneopt demo options, e.g. --open, --cameras unknown]
set -euo pipefail
OUT=${1:-demo_out}
shift || true
BIN=${BIN:-.venv/bin}
"$BIN/sceneopt" demo --out "$OUT" "$@"
echo "Open the scene with: $BIN/sceneopt view $OUT/run/scene.rrd"
