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

echo
echo "Detection: a yolo26n trained here from random weights for a few CPU epochs on another generated"
echo "sample (it only knows generated scenes; real use needs weights trained on OpenLane-V2)."
"$TL" sample "$OUT/train-sample" --frames 20 --seed 5
"$TL" train-detector --sample "$OUT/train-sample" --out "$OUT/detector" --val-fraction 0 --model yolo26n.yaml \
  --epochs "${DEMO_DETECT_EPOCHS:-8}" --crop 128 --imgsz 128 --batch 8 --background-crops 4 --mixup 0.1 --workers 0 --preset cpu-tiny
"$TL" detect --dataroot "$OUT/sample/nuscenes" --model "$OUT/detector/model.pt" --out "$OUT/detections.jsonl" \
  --imgsz 1600 --no-progress
"$TL" eval-detect "$OUT/detections.jsonl" --truth "$OUT/sample/truth.parquet" --json "$OUT/eval_detect.json"
"$TL" lift --dataroot "$OUT/sample/nuscenes" --boxes "$OUT/detections.jsonl" --out "$OUT/run-detected" --no-progress
"$TL" inspect "$OUT/run-detected"
