#!/usr/bin/env bash
# Real-data model: simulation pre-training on in-vivo-like scenes, then
# fine-tuning on labelled carotid recordings; writes OUT/carotid.onnx.
#
#   bash scripts/train_carotid.sh [DATA [OUT]]
#
# DATA: a usseg dataset folder or a real folder with images/, masks/ and a
# manifest.csv naming recordings (default: ../shared/data/carotid_momot_dev).
# Sizes (environment): PRE_FRAMES (1600), PRE_STEPS (800), FT_STEPS (600),
# FT_AFFINE (0.8,0.2,0.7:1.3, usseg-train --affine), FT_BATCH (10), SEED (0), NEG_STEPS (150: a last
# dice + BCE stage with vessel-free views, so that the model reports no vessel where there is none; 0: none); step budgets, so
# the result does not depend on machine load. About 9 minutes on a 2-core CPU; cross-validation by recording
# numbers in README ("Real in-vivo data") come from benchmarks/carotid_cv.py.
set -euo pipefail
cd "$(dirname "$0")/.."
DATA=${1:-../shared/data/carotid_momot_dev}
OUT=${2:-outputs/carotid}
PRE_FRAMES=${PRE_FRAMES:-1600}
PRE_STEPS=${PRE_STEPS:-800}
FT_STEPS=${FT_STEPS:-600}
SEED=${SEED:-0}
FT_AFFINE=${FT_AFFINE:-0.8,0.2,0.7:1.3}
FT_BATCH=${FT_BATCH:-10}
NEG_STEPS=${NEG_STEPS:-150}
BIN=.venv/bin
[ -x "$BIN/usseg-train" ] || { echo "error: run 'bash scripts/setup.sh' first (no .venv/bin/usseg-train)" >&2; exit 2; }
[ -d "$DATA/images" ] || { echo "error: $DATA: no images/ folder; give a dataset folder as the first argument" >&2; exit 2; }
[[ "$FT_BATCH" =~ ^[1-9][0-9]*$ ]] || { echo "error: FT_BATCH=$FT_BATCH: expected a whole number >= 1" >&2; exit 2; }
[[ "$NEG_STEPS" =~ ^[0-9]+$ ]] || { echo "error: NEG_STEPS=$NEG_STEPS: expected a whole number (0: no vessel-free stage)" >&2; exit 2; }
# 0. the real data holds at least one fine-tuning batch (checked before minutes of simulation and pre-training;
#    usseg-train --split frame keeps 10 % of the frames, at least one, for validation)
"$BIN/python" - "$DATA" "$FT_BATCH" <<'PY' || exit 2
import sys

from usseg.dataset import open_dataset
from usseg.errors import UssegError

data, batch = sys.argv[1], int(sys.argv[2])
try:
    n = len(open_dataset(data).names)
except (UssegError, OSError) as e:
    print(f"error: {e}", file=sys.stderr)
    sys.exit(2)
n_train = n - max(1, int(round(0.1 * n))) if n > 1 else n
if n_train < batch:
    fix = f"label more frames or set FT_BATCH={n_train}" if n_train else "label more frames"
    print(f"error: {data}: {n} frames leave {n_train} to fine-tune on, fewer than one batch ({batch}); {fix}", file=sys.stderr)
    sys.exit(2)
PY
mkdir -p "$OUT"
NECK=(--scene neck --appearance scanner --workers 2 --radius-mm 2.5:5.5 --gain-db=-20:4 --dynamic-range-db 55:95
  --tilt-deg 0:25 --quiet)
# 1. transverse neck views (skin, fat, striated muscle, a jugular vein beside the carotid) in a random
#    scanner look per frame, 10 % of the frames beside the artery
if [ ! -f "$OUT/sim/dataset.json" ]; then
  "$BIN/usseg-data" simulate --out "$OUT/sim" "${NECK[@]}" --n "$PRE_FRAMES" --frames-per-sweep 8 --seed 11 \
    --no-vessel-rate 0.1
fi
# 1b. negatives: vessel-free views cut from the labelled frames, and simulated neck views 20-26 mm beside the
#     artery (a jugular vein may be in view)
if [ "$NEG_STEPS" -gt 0 ]; then
  [ -f "$OUT/vessel_free/dataset.json" ] || "$BIN/usseg-data" vessel-free --data "$DATA" --out "$OUT/vessel_free"
  [ -f "$OUT/sim_free/dataset.json" ] || "$BIN/usseg-data" simulate --out "$OUT/sim_free" "${NECK[@]}" --n 60 \
    --frames-per-sweep 4 --seed 902 --no-vessel-rate 1
fi
# 2. pre-train the real-time U-Net on them
[ -f "$OUT/pretrain/last.pt" ] || "$BIN/usseg-train" --data "$OUT/sim" --out "$OUT/pretrain" --max-steps "$PRE_STEPS" --val-every 100 --seed "$SEED"
# 3. fine-tune on the real recordings (every frame; the validation split only monitors), with wide
#    shifts and scales: a handful of recordings show the artery at a handful of places, and a net
#    fine-tuned on them with the default +-6 % takes any dark blob there for it (README, carotid)
[ -f "$OUT/finetune/last.pt" ] || "$BIN/usseg-train" --data "$DATA" --out "$OUT/finetune" --init "$OUT/pretrain/best.pt" \
  --split frame --max-steps "$FT_STEPS" --val-every 100 --seed "$SEED" --affine "$FT_AFFINE" --batch-size "$FT_BATCH"
MODEL="$OUT/finetune/last.pt"
# 3b. teach "no vessel here": a short dice + BCE stage on the same frames plus the negatives at a lower rate (dice
#     alone gets no gradient from an empty frame once the net draws a blob; trained from the start with BCE and
#     negatives, the net misses faint lumens: README, presence)
if [ "$NEG_STEPS" -gt 0 ]; then
  [ -f "$OUT/negatives/last.pt" ] || "$BIN/usseg-train" --data "$DATA" --data "$OUT/vessel_free" --data "$OUT/sim_free" \
    --out "$OUT/negatives" --init "$MODEL" --split frame --max-steps "$NEG_STEPS" --val-every 50 --seed "$SEED" \
    --affine "$FT_AFFINE" --batch-size "$FT_BATCH" --lr 3e-4 --loss dice_bce
  MODEL="$OUT/negatives/last.pt"
fi
# 4. export, verified against PyTorch on real frames (the synthetic default includes near-constant
#    frames where fp32 GroupNorm alone differs by ~1e-4 for a net with |logits| ~ 60), and score on
#    the training recordings (optimistic by construction)
"$BIN/usseg-export" onnx --checkpoint "$MODEL" --out "$OUT/carotid.onnx" --verify-data "$DATA"
"$BIN/usseg-eval" segment --model "$OUT/carotid.onnx" --data "$DATA" --json "$OUT/eval_training_data.json" --no-progress
echo "model: $OUT/carotid.onnx"
