#!/usr/bin/env bash
# Train EPRO-GDR (phase 1, optionally a second phase-1 cycle, then phase 2), export the inference checkpoint
# and fit its coordinate scale and temperatures on the validation scenes.
#
#   examples/train_estimator.sh CONFIG DATASET RUN_DIR OUT_CKPT [FINETUNE_CONFIG]
#
# CONFIG: a training config (configs/demo.yaml for the demo model, configs/tiny.yaml for a smoke run);
# DATASET: a BOP dataset with a train_pbr split (e.g. made by `eprogdr synth DATASET --split train_pbr ...`);
# RUN_DIR: receives the run folders (resumed if they exist); OUT_CKPT: the exported model.
# FINETUNE_CONFIG (optional; the demo model has none): phase 1 runs a second cycle with it from the first
# one's last.pt (RUN_DIR/phase1b), and phase 2 uses it too.
# Multi-process: prefix the train commands with `torchrun --nproc_per_node N -m eprogdr.cli` (docs/training.md).
set -euo pipefail
if [ $# -ne 4 ] && [ $# -ne 5 ]; then
    echo "usage: $0 CONFIG DATASET RUN_DIR OUT_CKPT [FINETUNE_CONFIG]" >&2
    exit 2
fi
config=$1 dataset=$2 run=$3 out=$4 finetune=${5:-}
bin=$(dirname "$0")/../.venv/bin
eprogdr=$bin/eprogdr
[ -x "$eprogdr" ] || eprogdr=eprogdr

resume() { [ -f "$1/last.pt" ] && echo --resume || true; }
"$eprogdr" train --config "$config" --dataset "$dataset" --phase 1 --out "$run/phase1" $(resume "$run/phase1")
phase1=$run/phase1
if [ -n "$finetune" ]; then
    "$eprogdr" train --config "$finetune" --dataset "$dataset" --phase 1 --init "$run/phase1/last.pt" \
        --out "$run/phase1b" $(resume "$run/phase1b")
    phase1=$run/phase1b config=$finetune
fi
# Phase 2 starts from phase 1's last checkpoint: the end of its schedule (or where early stopping
# stopped it), whose coordinates are the most trained; best.pt is chosen on the Patch-PnP pose, which
# phase 2 does not use.
"$eprogdr" train --config "$config" --dataset "$dataset" --phase 2 --init "$phase1/last.pt" \
    --out "$run/phase2" $(resume "$run/phase2")
"$eprogdr" export --checkpoint "$run/phase2/best.pt" --out "$run/phase2/export.pt" --overwrite
# The coordinate scale and the temperatures (RGB only, RGB-D) are fitted on the validation scenes phase 2
# validated on, with the exported (float16) weights that ship, and carried by the checkpoint
# (docs/estimator.md).
"$eprogdr" calibrate --estimator "$run/phase2/export.pt" --dataset "$dataset" --out "$out" --overwrite
