#!/usr/bin/env bash
# The main job on a small default: simulate -> train -> export -> closed-loop evaluation.
set -euo pipefail
cd "$(dirname "$0")/.."
. .venv/bin/activate
OUT=${1:-outputs/demo}
mkdir -p "$OUT"
usseg-data simulate --out "$OUT/data" --n 200 --seed 0 --workers 2
echo "report folder: $OUT"
