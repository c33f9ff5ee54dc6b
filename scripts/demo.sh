#!/usr/bin/env bash
# The main job on the built-in sample: generate it, label it, measure the 3D error against its truth.
set -euo pipefail
VENV=${VENV:-.venv}
OUT=${DEMO_OUT:-demo_out}
FRAMES=${DEMO_FRAMES:-40}
TL="$VENV/bin/te-label"
rm -rf "$OUT"
"$TL" sample "$OUT/sample" --frames "$FRAMES" --seed 0
"$TL" run --pipeline pipelines/nuscenes.yaml \
  --dataroot "$OUT/sample/nuscenes" --openlanev2 "$OUT/sample/openlanev2" --out "$OUT/run" --no-progress
"$TL" inspect "$OUT/run"
echo
echo "3D error against the sample's ground truth:"
"$TL" eval-3d "$OUT/run" --truth "$OUT/sample/truth.parquet" --json "$OUT/eval3d.json"
