#!/usr/bin/env bash
# Multi-view fusion of simulated pose distributions, end to end on synthetic data (no network):
#  1. render a small multi-view BOP dataset of the demo objects;
#  2. score its ground truth (must be AR = 1.0: the data and the metrics agree);
#  3. simulate ambiguous single-view pose distributions for every detection;
#  4. fuse them per scene with mixture factors in a GTSAM graph (scene.json, results.csv, scene.rrd);
#  5. score the single-view baseline (each detection's mode, in its own image) and the fused scene
#     with the BOP metrics, and say how to read the counts.
set -euo pipefail
OUT=${1:-demo_out}
BIN=${BIN:-.venv/bin}
DATA="$OUT/dataset"

"$BIN/eprogdr" synth "$DATA" --split test --scenes 2 --views 5 --seed 0 --width 320 --height 240
"$BIN/eprogdr" gt-results --dataset "$DATA" --split test --out "$OUT/gt_results.csv" --overwrite
echo "== ground truth as results =="
"$BIN/eprogdr" eval --dataset "$DATA" --split test --results "$OUT/gt_results.csv" --out "$OUT/gt_scores.json" --overwrite

"$BIN/sceneopt" simulate --dataset "$DATA" --split test --preset ambiguous --seed 0 --out "$OUT/distributions.npz" \
    --overwrite
echo "== single-view baseline (each detection's mode alone) =="
"$BIN/python" examples/single_view_results.py "$OUT/distributions.npz" "$OUT/single_view_results.csv"
"$BIN/eprogdr" eval --dataset "$DATA" --split test --results "$OUT/single_view_results.csv" \
    --out "$OUT/single_view_scores.json" --overwrite
"$BIN/sceneopt" optimize --dataset "$DATA" --split test --distributions "$OUT/distributions.npz" \
    --cameras known --method max-sum --out "$OUT/sceneopt" --overwrite
echo "== multi-view fusion (sceneopt max-sum) =="
"$BIN/eprogdr" eval --dataset "$DATA" --split test --results "$OUT/sceneopt/results.csv" \
    --out "$OUT/sceneopt_scores.json" --overwrite
cat <<EOF
How to read this:
- The simulator writes one distribution per detection: every visible instance in every view,
  plus outlier detections (wrong label or random pose, 10 % with --preset ambiguous), so there are
  more distributions than ground-truth targets.
- Fused objects are physical objects (one per instance, seen from several views); the support
  policy (--min-views, default 2) drops the ones only one view saw, usually outliers. They are
  compared with the ground-truth instances per scene, not per image.
- results.csv reprojects every fused object into every view it is visible in, so the fused scene
  is scored image by image like the single-view baseline above (AR: higher is better).
- "error" in the table is the factor graph's final error, a fit measure within one scene.
EOF
echo "Open the fused scene with: $BIN/sceneopt view $OUT/sceneopt/scene.rrd"
