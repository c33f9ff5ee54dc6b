#!/usr/bin/env bash
# The main job on the built-in sample: generate it, label it, measure the 3D error against its truth.
set -euo pipefail
VENV=${VENV:-.venv}
OUT=${DEMO_OUT:-demo_out}
FRAMES=${DEMO_FRAMES:-40}
# the realistic sample (the default realism: real head and sign sizes, poles, walls close behind,
# occluders, box jitter); DEMO_REALISM=easy shows the easy one (elements at the size prior's size)
REALISM=${DEMO_REALISM:-realistic}
TL="$VENV/bin/te-label"
rm -rf "$OUT"
"$TL" sample "$OUT/sample" --frames "$FRAMES" --seed 0 --realism "$REALISM"
"$TL" run --pipeline pipelines/nuscenes.yaml \
  --dataroot "$OUT/sample/nuscenes" --openlanev2 "$OUT/sample/openlanev2" --out "$OUT/run" --no-progress
"$TL" inspect "$OUT/run"
echo
echo "3D error against the sample's ground truth ($REALISM sample, seed 0, $FRAMES frames, OpenLane-V2 boxes):"
"$TL" eval-3d "$OUT/run" --truth "$OUT/sample/truth.parquet" --json "$OUT/eval3d.json"

echo
echo "The same run re-lifted with each fusion rule (tails: share over 0.5 m and 2 m):"
"$TL" eval-3d "$OUT/run" --truth "$OUT/sample/truth.parquet" --fusion robust,reference,lidar-median \
  --json "$OUT/eval3d-fusion.json"

echo
echo "Detection with the built-in detector (te-label-sample: a yolo26n trained by te-label train-detector on"
echo "another generated sample; it only knows generated scenes, real use needs weights trained on OpenLane-V2):"
"$TL" detect --dataroot "$OUT/sample/nuscenes" --model te-label-sample --out "$OUT/detections.jsonl" --no-progress
"$TL" eval-detect "$OUT/detections.jsonl" --truth "$OUT/sample/truth.parquet" --json "$OUT/eval_detect.json"
"$TL" lift --dataroot "$OUT/sample/nuscenes" --boxes "$OUT/detections.jsonl" --box-center-sigma-rel 0.03 --out "$OUT/run-detected" --no-progress
"$TL" inspect "$OUT/run-detected"
echo
echo "The same as one job: te-label run with the detect stage (pipelines/detect.yaml, built-in model):"
"$TL" run --pipeline pipelines/detect.yaml --dataroot "$OUT/sample/nuscenes" --out "$OUT/run-detect-stage" --no-progress
"$TL" eval-3d "$OUT/run-detect-stage" --truth "$OUT/sample/truth.parquet" --json "$OUT/eval3d-detected.json"
