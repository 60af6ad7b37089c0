#!/usr/bin/env bash
# The main job on a small default: simulate -> train -> export -> closed-loop evaluation.
# Sizes can be raised through the environment (defaults take ~5 min on an idle 2-core machine):
#   DEMO_FRAMES (600) DEMO_TRAIN_MIN (4) DEMO_REPEATS (1) DEMO_LENGTH_MM (40) DEMO_WORKERS (2)
set -euo pipefail
cd "$(dirname "$0")/.."
. .venv/bin/activate
OUT=${1:-outputs/demo}
FRAMES=${DEMO_FRAMES:-600}
TRAIN_MIN=${DEMO_TRAIN_MIN:-4}
REPEATS=${DEMO_REPEATS:-1}
LENGTH=${DEMO_LENGTH_MM:-40}
WORKERS=${DEMO_WORKERS:-2}
mkdir -p "$OUT"
echo "== 1/4 simulate $FRAMES phantom frames (radii 4 and 7.5 mm, the paper's acquisition ranges)"
usseg-data simulate --out "$OUT/data" --n "$FRAMES" --seed 0 --workers "$WORKERS"
echo "== 2/4 train the fast U-Net (the closed loop's preset) for $TRAIN_MIN min"
if [ -f "$OUT/run/last.pt" ]; then RESUME=--resume; else RESUME=; fi
usseg-train --data "$OUT/data" --out "$OUT/run" --preset fast --max-minutes "$TRAIN_MIN" --seed 0 $RESUME
echo "== 3/4 export to ONNX (self-verified against PyTorch)"
usseg-export onnx --checkpoint "$OUT/run/best.pt" --out "$OUT/model.onnx" --verify-data "$OUT/data"
echo "== 4/4 closed-loop phantom scans with the model in the loop"
usseg-eval closed-loop --model "$OUT/model.onnx" --protocol phantom --initial-error-deg 0,30 \
    --repeats "$REPEATS" --length-mm "$LENGTH" --steady-start-s 2 --workers "$WORKERS" --seed 0 --out "$OUT/closed_loop"
echo
echo "report folder: $OUT/closed_loop (metrics.json, plots, MCAP recordings); training curves: $OUT/run"
