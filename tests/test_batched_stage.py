"""The batched model path (decode workers, detector and depth network over several frames) and bench-gpu's smoke mode."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import test_depth_support  # noqa: F401  (offline environment first)
from test_depth_support import build_tiny_depth_anything

from te_label.io.datasets.nuscenes import NuScenesAdapter
from te_label.pipeline.batched import BatchedModelStage
from te_label.stages.depth import open_depth_backend
from te_label.stages.detect import open_box_source
from te_label.stages.lift import FusionParams, lift_frame

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("batch, workers", [(1, 1), (4, 2)])
def test_batched_stage_labels_as_the_per_frame_path(sample6, tmp_path, batch, workers):
    adapter = NuScenesAdapter(sample6 / "nuscenes")
    detector = open_box_source("detector", "te-label-sample", cameras=adapter.cameras, imgsz=640, conf=0.05)
    depth = open_depth_backend("depth-anything", model=str(build_tiny_depth_anything(tmp_path / "da")))
    keys = adapter.frame_keys()
    expected = []
    for key in keys:
        frame = adapter.load_frame(key)
        dets = detector.boxes_for(frame)
        expected.append((dets, lift_frame(frame, dets, depth, FusionParams(), frame.lidar.load()) if dets else []))
    predicted_before = depth.images_predicted
    stage = BatchedModelStage(adapter.load_frame, detector, depth, FusionParams(), batch=batch, decode_workers=workers)
    results = list(stage.run(keys))
    assert [r.key for r in results] == keys  # in order
    assert depth.images_predicted == predicted_before  # the stage calls predict_maps itself, not the per-frame path
    lifted = 0
    for r, (dets, tes) in zip(results, expected):
        assert r.error is None
        assert [(d.camera, d.class_id) for d in r.detections] == [(d.camera, d.class_id) for d in dets]
        np.testing.assert_allclose([d.box.center_px for d in r.detections], [d.box.center_px for d in dets], atol=1e-3)
        assert [te.te_id for te in r.elements] == [te.te_id for te in tes]
        # batched network passes agree with single-image ones to float rounding
        np.testing.assert_allclose([te.depth_m for te in r.elements], [te.depth_m for te in tes], rtol=1e-4)
        lifted += len(tes)
    assert lifted >= 5
    assert stage.seconds.detect > 0 and stage.seconds.depth > 0 and stage.seconds.decode > 0


def test_a_missing_image_fails_its_frame_only(sample6_copy, tmp_path):
    adapter = NuScenesAdapter(sample6_copy / "nuscenes")
    keys = adapter.frame_keys()
    broken = adapter.load_frame(keys[1]).camera("CAM_FRONT").image_path
    broken.unlink()
    detector = open_box_source("detector", "te-label-sample", cameras=adapter.cameras, imgsz=320)
    depth = open_depth_backend("depth-anything", model=str(build_tiny_depth_anything(tmp_path / "da")))
    results = list(BatchedModelStage(adapter.load_frame, detector, depth, FusionParams(), batch=4).run(keys))
    assert [r.error is not None for r in results] == [i == 1 for i in range(len(keys))]
    assert str(broken) in results[1].error and keys[1].frame_token in results[1].error


@pytest.mark.slow  # runs the GPU benchmark end to end on the CPU (about 20 s): make test runs it, test-fast does not
def test_bench_gpu_smoke_mode_on_the_cpu(tmp_path):
    out = tmp_path / "bench_gpu.json"
    cmd = [sys.executable, str(REPO / "benchmarks" / "bench_gpu.py"), "--device", "cpu", "--frames", "4", "--batches", "1,4"]
    proc = subprocess.run([*cmd, "--decode-workers", "2", "--json", str(out)], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    report = json.loads(out.read_text())
    assert report["smoke"] and report["device"] == "cpu"
    runs = report["sizes"]["1600x900"]
    assert set(runs) == {"bare_loop", "batch1_workers2", "batch4_workers2"}
    for name, r in runs.items():
        assert r["frames_per_s"] > 0 and r["gpu_util_pct"] is None, name
        assert r["boxes"] == runs["bare_loop"]["boxes"] > 0, name  # the same boxes batched or not
    assert set(runs["batch4_workers2"]["split_s"]) == {"decode", "detect", "depth", "lift", "wait"}
    assert "frames/s" in proc.stdout
