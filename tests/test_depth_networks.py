"""Depth networks behind the backend interface: a tiny Depth Anything, yolo26n-depth, the unidepth error, eval-depth.

Models are built here with random weights and saved locally; nothing is downloaded.
"""

import importlib.util
import json

import numpy as np
import pytest
import test_depth_support  # noqa: F401  (offline environment first)
from conftest import need, run_cli
from test_depth_support import build_tiny_depth_anything, build_tiny_yolo_depth

from te_label.consumers.evaluation.depth import evaluate_depth
from te_label.foundation.errors import ConfigError
from te_label.io.datasets.nuscenes import NuScenesAdapter
from te_label.pipeline.labeller import FrameLabeller
from te_label.pipeline.timers import StageTimers
from te_label.stages.depth import open_depth_backend
from te_label.stages.depth.dense import DenseDepthBackend, DepthMap, load_rgb
from te_label.stages.detect import open_box_source
from te_label.stages.lift import FusionParams, lift_frame, project_to_camera


@pytest.fixture(scope="module")
def tiny_da(tmp_path_factory):
    need("torch", "transformers", extra="models")
    return build_tiny_depth_anything(tmp_path_factory.mktemp("tiny-da") / "model")


@pytest.fixture(scope="module")
def tiny_yolo_pt(tmp_path_factory):
    need("torch", "ultralytics", extra="models")
    return build_tiny_yolo_depth(tmp_path_factory.mktemp("tiny-yolo") / "yolo26n-depth-cal.pt", cal_b=2.5)


def _frames_with_boxes(sample):
    adapter = NuScenesAdapter(sample / "nuscenes")
    boxes = open_box_source("openlanev2", str(sample / "openlanev2"))
    out = []
    for key in adapter.frame_keys():
        frame = adapter.load_frame(key)
        dets = boxes.boxes_for(frame)
        out.append((frame, dets))
    return adapter, boxes, out


class ForwardCounter:
    """Counts forward passes of a real torch module (a hook, the model itself untouched)."""

    def __init__(self, module):
        self.n = 0
        self.handle = module.register_forward_hook(lambda *a: self._count())

    def _count(self):
        self.n += 1


def test_depth_anything_from_a_saved_folder_lifts_a_frame(tiny_da, sample6):
    import torch

    backend = open_depth_backend("depth-anything", model=str(tiny_da), device="cpu")
    assert backend.name == "depth-anything" and backend.max_depth_m == 80.0
    _, _, frames = _frames_with_boxes(sample6)
    frame, dets = next((f, d) for f, d in frames if d)
    view = frame.camera("CAM_FRONT")
    (depth_map,) = backend.depth_maps(frame, [view])
    # the map is the network's own output for this image, unresized, declared metric z-depth
    inputs = backend.processor(images=[load_rgb(view, frame.key.frame_token)], return_tensors="pt")
    with torch.no_grad():
        expected = backend.model(**inputs).predicted_depth[0].numpy()
    np.testing.assert_array_equal(depth_map.depth_m, expected)
    assert depth_map.is_metric and depth_map.is_z_depth and (depth_map.source_width_px, depth_map.source_height_px) == (1600, 900)
    assert depth_map.depth_m.std() > 0.3  # a map that varies, so the samples below mean something

    tes = lift_frame(frame, dets, backend, FusionParams(), frame.lidar.load())
    assert len(tes) == len(dets)
    centers = np.array([te.box.center_px for te in tes])
    np.testing.assert_allclose([te.reference_center_depth_m for te in tes], depth_map.sample(centers), rtol=1e-12)
    for te in tes:
        assert te.reference_source == "depth-anything"
        assert te.reference_depth_m == te.reference_center_depth_m  # the method's reference: D(u, v)
        assert te.reference_box_depth_m is None or depth_map.depth_m.min() <= te.reference_box_depth_m <= depth_map.depth_m.max()
        if te.depth_source == "mono":
            assert te.depth_m == te.reference_depth_m
    assert any(te.reference_box_depth_m is not None for te in tes)


def test_depth_anything_refuses_relative_models_and_missing_folders(tmp_path):
    need("torch", "transformers", extra="models")
    rel = build_tiny_depth_anything(tmp_path / "relative", metric=False)
    with pytest.raises(ConfigError, match="relative"):
        open_depth_backend("depth-anything", model=str(rel))
    with pytest.raises(ConfigError, match="does not exist"):
        open_depth_backend("depth-anything", model=str(tmp_path / "no" / "such" / "model"))
    with pytest.raises(ConfigError, match="needs a model"):
        open_depth_backend("depth-anything")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ConfigError, match="cannot load"):
        open_depth_backend("depth-anything", model=str(tmp_path / "empty"))


def test_the_network_runs_only_for_frames_with_boxes(tiny_da, sample20):
    backend = open_depth_backend("depth-anything", model=str(tiny_da))
    counter = ForwardCounter(backend.model)
    adapter, boxes, frames = _frames_with_boxes(sample20)
    labeller = FrameLabeller(adapter, boxes, backend, FusionParams(), StageTimers())
    seen = {"with": 0, "without": 0}
    for frame, dets in frames:
        before = counter.n
        record = labeller(frame.key)
        ran = counter.n - before
        if dets:
            assert ran == 1 and record.num_tes == len(dets), frame.key.frame_token
            seen["with"] += 1
        else:  # no annotation, or an annotation without any TE
            assert ran == 0, frame.key.frame_token
            seen["without"] += 1
    assert seen["with"] >= 5 and seen["without"] >= 2
    assert backend.images_predicted == seen["with"]


def test_cached_maps_let_another_fusion_rule_skip_the_network(tiny_da, sample6, tmp_path):
    cache = tmp_path / "cache"
    _, _, frames = _frames_with_boxes(sample6)
    first = open_depth_backend("depth-anything", model=str(tiny_da), cache_dir=str(cache))
    a = [lift_frame(f, d, first, FusionParams("reference"), f.lidar.load()) for f, d in frames if d]
    files = sorted(cache.rglob("*.npz"))
    assert first.images_predicted == len(a) == len(files) >= 4
    assert all(f.parent.parent.name == "nuscenes" and f.name.endswith(".CAM_FRONT.npz") for f in files)
    stamps = [f.stat().st_mtime_ns for f in files]
    again = open_depth_backend("depth-anything", model=str(tiny_da), cache_dir=str(cache))
    counter = ForwardCounter(again.model)
    b = [lift_frame(f, d, again, FusionParams("mono"), f.lidar.load()) for f, d in frames if d]
    assert counter.n == 0 and again.images_predicted == 0
    assert [f.stat().st_mtime_ns for f in sorted(cache.rglob("*.npz"))] == stamps
    ref_a = [(te.reference_depth_m, te.reference_box_depth_m) for tes in a for te in tes]
    ref_b = [(te.reference_depth_m, te.reference_box_depth_m) for tes in b for te in tes]
    assert ref_a == ref_b  # the first lift sampled the same float16 map the cache holds
    assert all(te.depth_source == "mono" and te.depth_m == te.reference_depth_m for tes in b for te in tes)


def test_ultralytics_depth_from_yaml_and_weights(tiny_yolo_pt, sample6, tmp_path):
    import torch
    import torch.nn.functional as F
    from ultralytics import YOLO

    with pytest.raises(ConfigError, match="not calibrated"):
        open_depth_backend("ultralytics-depth", model="yolo26n-depth.yaml")  # random yaml model: no absolute scale
    with pytest.raises(ConfigError, match="does not exist"):
        open_depth_backend("ultralytics-depth", model=str(tmp_path / "missing-depth.pt"))
    declared = open_depth_backend("ultralytics-depth", model="yolo26n-depth.yaml", metric=True, imgsz=320)
    assert declared.is_metric and not declared.calibrated and declared.imgsz == 320
    _, _, frames = _frames_with_boxes(sample6)
    frame, dets = next((f, d) for f, d in frames if d)
    tes = lift_frame(frame, dets, declared, FusionParams(), frame.lidar.load())
    assert len(tes) == len(dets) and all(te.reference_source == "ultralytics-depth" for te in tes)
    assert all(te.reference_center_depth_m > 0 and te.reference_box_depth_m is not None for te in tes)

    calibrated = open_depth_backend("ultralytics-depth", model=str(tiny_yolo_pt))
    assert calibrated.calibrated and calibrated.is_metric  # cal_b != 0: metric without a declaration
    view = frame.camera("CAM_FRONT")
    rgb = load_rgb(view, frame.key.frame_token)
    (m,) = calibrated.depth_maps(frame, [view])
    assert m.shape == (160, 160) and m.depth_m.std() > 0.01
    # the same map as Ultralytics' own predictor, once upsampled the way it does (align_corners=True)
    result = YOLO(str(tiny_yolo_pt)).predict([rgb[..., ::-1].copy()], imgsz=640, verbose=False)[0]
    theirs = result.depth.data.cpu().numpy()
    t = torch.from_numpy(m.depth_m)[None, None]
    t = F.interpolate(
        F.interpolate(t, size=(640, 640), mode="bilinear", align_corners=True),
        size=theirs.shape,
        mode="bilinear",
        align_corners=True,
    )[0, 0].numpy()
    np.testing.assert_allclose(t, theirs, rtol=1e-4)
    rng = np.random.default_rng(0)
    uv = np.floor(rng.uniform([50, 50], [1550, 850], (500, 2))) + 0.5
    ours = m.sample(uv)
    np.testing.assert_allclose(ours, theirs[uv[:, 1].astype(int), uv[:, 0].astype(int)], rtol=0.02)


@pytest.mark.skipif(importlib.util.find_spec("unidepth") is not None, reason="the unidepth package is installed here")
def test_unidepth_without_its_package_says_how_to_install_it(sample6, tmp_path):
    with pytest.raises(ConfigError) as exc:
        open_depth_backend("unidepth", model="lpiccinelli/unidepth-v2-vitl14")
    msg = str(exc.value)
    assert "unidepth" in msg and "pip install" in msg and "github.com/lpiccinelli-eth/UniDepth" in msg
    proc = run_cli(
        "lift",
        "--dataroot",
        sample6 / "nuscenes",
        "--openlanev2",
        sample6 / "openlanev2",
        "--out",
        tmp_path / "u",
        "--depth-backend",
        "unidepth",
        "--depth-model",
        "lpiccinelli/unidepth-v2-vitl14",
        "--no-progress",
    )
    assert proc.returncode == 2 and "pip install" in proc.stderr and not (tmp_path / "u" / "shards").exists()


class ConstantDepth(DenseDepthBackend):
    """Test-only dense backend: every pixel at the same depth (metres)."""

    name = "constant"

    def __init__(self, depth_m: float = 20.0, **options):
        super().__init__(**options)
        self.depth_m = depth_m
        self.model_key = f"constant-{depth_m}"

    def predict_maps(self, images, views):
        return [DepthMap(np.full((9, 16), self.depth_m), True, True, img.shape[1], img.shape[0]) for img in images]


def test_eval_depth_metrics_against_projected_lidar(sample6):
    adapter = NuScenesAdapter(sample6 / "nuscenes")
    keys = adapter.frame_keys()[:3]
    gts = []
    for key in keys:
        frame = adapter.load_frame(key)
        p = project_to_camera(frame.lidar.load(), frame.cam_SE3_lidar("CAM_FRONT"), frame.camera("CAM_FRONT").camera, 1.0)
        gts.append(p.depth_m[p.depth_m <= 80.0])
    gt = np.concatenate(gts)
    report = evaluate_depth(sample6 / "nuscenes", "constant", backend=ConstantDepth(20.0), limit=3, split_by="scene")
    o = report["overall"]
    assert o["n_points"] == gt.size > 1000 and report["frames_evaluated"] == 3
    assert o["abs_rel"] == pytest.approx(np.mean(np.abs(20.0 - gt) / gt))
    assert o["rmse_log"] == pytest.approx(np.sqrt(np.mean((np.log(20.0) - np.log(gt)) ** 2)))
    assert o["delta1"] == pytest.approx(np.mean(np.maximum(20.0 / gt, gt / 20.0) < 1.25))
    assert [f["n_points"] for f in report["per_frame"]] == [g.size for g in gts]
    assert sum(g["overall"]["n_points"] for g in report["by_attribute"].values()) == gt.size
    aligned = evaluate_depth(sample6 / "nuscenes", "constant", backend=ConstantDepth(7.0), limit=3, align="median")
    scales = [f["scale"] for f in aligned["per_frame"]]
    assert scales == pytest.approx([np.median(g) / 7.0 for g in gts])
    with pytest.raises(ConfigError, match="dense depth network"):
        evaluate_depth(sample6 / "nuscenes", "size-prior", limit=1)
    with pytest.raises(ConfigError, match="unknown frame attribute"):
        evaluate_depth(sample6 / "nuscenes", "constant", backend=ConstantDepth(), limit=1, split_by="weather")


def test_eval_depth_command_with_a_network(sample6, tmp_path):
    need("torch", "ultralytics", extra="models")
    pipeline = tmp_path / "depth.yaml"
    pipeline.write_text("depth:\n  backend: ultralytics-depth\n  model: yolo26n-depth.yaml\n  metric: true\n  imgsz: 256\n")
    out = tmp_path / "eval-depth.json"
    proc = run_cli(
        "eval-depth",
        "--dataroot",
        sample6 / "nuscenes",
        "--pipeline",
        pipeline,
        "--limit",
        "2",
        "--split-by",
        "night",
        "--json",
        out,
        "--per-frame",
        check=True,
    )
    report = json.loads(out.read_text())
    assert report["backend"] == "ultralytics-depth" and report["frames_evaluated"] == 2
    assert set(report["overall"]) == {"n_points", "abs_rel", "rmse_log", "delta1"} and 0 <= report["overall"]["delta1"] <= 1
    groups = report["by_attribute"]
    assert (
        set(groups) <= {"day", "night"}
        and sum(g["overall"]["n_points"] for g in groups.values()) == report["overall"]["n_points"]
    )
    assert all(f["night"] in groups for f in report["per_frame"])
    assert "AbsRel" in proc.stdout and f"night={next(iter(groups))}" in proc.stdout
    assert report["per_frame"][0]["frame_token"] in proc.stdout
    bad = run_cli("eval-depth", "--dataroot", sample6 / "nuscenes", "--depth-backend", "size-prior")
    assert bad.returncode == 2 and "dense depth network" in bad.stderr
