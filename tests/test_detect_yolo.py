"""The detector end to end with a yolo26n trained here, from random weights, on a generated sample.

Training (module fixture, through ``te-label train-detector``): the easy sample (seed 0, 20
frames, two scenes, all 13 classes) as 128 px windows around its TEs at native pixel scale plus
background windows, 12 epochs with the recipe (mosaic + mixup, no HSV, no flip, repeat factors, cls
gain 1.0) and ``--preset cpu-tiny``: about 2 min on one CPU core. Detection runs on the full
1600x900 frames of an easy 6-frame sample (seed 3: another generated world, never seen in
training) at imgsz 1600 (native scale).

Both samples pin ``realism="easy"`` (the default is realistic): what this module tests is
train-detector's recipe and the detect -> eval -> lift chain on the model it writes, and its
recall floor asks whether a two-minute training learned anything that carries to another world.
That needs a look such a training can learn: on the realistic samples (five head types,
backplates, occluders, 200 mm heads at 80 m) the same training reached a class-agnostic recall of
0.13, too close to nothing to tell a working pipeline from a broken one. Detection on realistic
scenes is measured with the shipped model (``test_detect_builtin.py``).

The recall bound is class-agnostic (a TE counts when one predicted box overlaps it at IoU >= 0.5,
one-to-one, conf 0.25): a from-scratch model after two CPU minutes localises TEs far
better than it names them. The class-aware recall is bounded lower. Measured when the test was
written (8 epochs, torch 2.14.1 CPU, Ultralytics 8.4.190): 91 held-out TEs, 177 boxes, class-agnostic
recall 0.42, class-aware 0.24; with TTA (0.8, 1.0, 1.25) 0.62 and 0.31. A model this small
trained on ten frames of one world instead did not generalise (0.17), hence two scenes.

Why 12 epochs: so short a training from scratch is chaotic. With the packages a fresh install got
on 2026-12-24 (OpenCV 5.1.0.95, which draws and encodes the sample's pixels a little differently)
8 epochs gave a class-agnostic recall of 0.17 / 0.43 / 0.34 / 0.18 for training seeds 0-3 (seed 0,
the test's, failed the floor; with OpenCV 5.0.0.93 0.23), 12 epochs 0.40 / 0.52 / 0.69 / 0.47
(class-aware 0.20 / 0.30 / 0.46 / 0.28, at most 0.85 boxes per TE): the floors are unchanged and
now hold over seeds, not on one lucky draw.
"""

import json
import shutil

import numpy as np
import pyarrow.parquet as pq
import pytest
import yaml
from conftest import REPO, need, run_cli
from detect_common import boxes_rows as _rows
from detect_common import recall as _recall

from te_label.foundation.records.classes import TE_CLASSES
from te_label.io.shards.reader import read_table

# trains a detector (minutes on CPU); the module fixture's training counts against the first test's
# timeout, so the suite-wide 600 s would fail it on a loaded 2-core machine (seen at load 5-6)
pytestmark = [pytest.mark.slow, pytest.mark.timeout(1500)]
need("torch", "ultralytics", extra="models")

RECALL_BOUND = 0.3  # class-agnostic, IoU >= 0.5, conf 0.25, on the held-out sample (measured 0.42)
CLASS_RECALL_BOUND = 0.15  # class-aware, same matching (measured 0.24)
BOXES_PER_TE_BOUND = 3.0  # the recall must not come from a carpet of boxes (measured 1.9)
EPOCHS = 12  # see the module docstring
TRAIN_ARGS = [
    "--model",
    "yolo26n.yaml",
    "--epochs",
    str(EPOCHS),
    "--crop",
    "128",
    "--imgsz",
    "128",
    "--batch",
    "8",
    "--background-crops",
    "4",
    "--val-fraction",
    "0",
    "--mixup",
    "0.1",
    "--workers",
    "0",
    "--preset",
    "cpu-tiny",
]


@pytest.fixture(scope="module")
def train_sample(sample20_easy):
    """Seed 0, 20 frames, easy realism (see the module docstring for why easy)."""
    return sample20_easy


@pytest.fixture(scope="module")
def held_out_sample(tmp_path_factory):
    """Seed 3, 6 frames in one scene, easy realism: another world than the training one."""
    from te_label.sample import generate_sample

    out = tmp_path_factory.mktemp("sample6_easy")
    generate_sample(out, frames=6, seed=3, frames_per_scene=6, realism="easy")
    return out


@pytest.fixture(scope="module")
def trained(train_sample, tmp_path_factory):
    out = tmp_path_factory.mktemp("detector")
    # a process of its own: training seeds the global RNGs and sets torch's thread count and deterministic mode
    proc = run_cli(
        "train-detector", "--sample", train_sample, "--out", out, *TRAIN_ARGS, timeout=1400, check=True, subprocess=True
    )
    return out, proc


@pytest.fixture(scope="module")
def held_out(held_out_sample):
    """(frame tokens, truth rows) of held_out_sample: another seed's world, never seen in training."""
    from te_label.io.datasets.nuscenes import NuScenesAdapter

    truth = pq.read_table(held_out_sample / "truth.parquet").to_pylist()
    frames = {k.frame_token for k in NuScenesAdapter(held_out_sample / "nuscenes").frame_keys()}
    assert len(frames) == 6 and len(truth) >= 60
    return frames, truth


@pytest.fixture(scope="module")
def detected(trained, held_out_sample, tmp_path_factory):
    out_dir, _ = trained
    out = tmp_path_factory.mktemp("detect") / "boxes.jsonl"
    summary = out.with_name("summary.json")
    # no --imgsz: the model card train-detector wrote beside the weights gives 1600 (native scale)
    proc = run_cli(
        "detect",
        "--dataroot",
        held_out_sample / "nuscenes",
        "--model",
        out_dir / "model.pt",
        "--out",
        out,
        "--conf",
        "0.25",
        "--no-progress",
        "--summary-json",
        summary,
        check=True,
    )
    return out, json.loads(summary.read_text()), proc


def test_training_follows_the_recipe(trained, train_sample, held_out):
    out, proc = trained
    report = json.loads((out / "train_report.json").read_text())
    recipe = report["recipe"]
    assert recipe["mosaic"] == 1.0 and recipe["mixup"] == 0.1 and recipe["cls"] == 1.0
    assert recipe["hsv_h"] == recipe["hsv_s"] == recipe["hsv_v"] == 0.0 and recipe["fliplr"] == 0.0
    # what Ultralytics was actually given
    args = yaml.safe_load((out / "runs" / "round1" / "args.yaml").read_text())
    assert (args["hsv_h"], args["hsv_s"], args["hsv_v"], args["fliplr"]) == (0.0, 0.0, 0.0, 0.0)
    assert args["mosaic"] == 1.0 and args["mixup"] == 0.1 and args["cls"] == 1.0 and args["close_mosaic"] == EPOCHS // 5
    # class-balanced resampling: unknown down, rare signs up, printed and saved
    factors = report["repeat_factors"]
    assert factors["unknown"] == 0.5 and max(factors.values()) > 1.0 and factors["green"] >= 1.0
    assert json.loads((out / "repeat_factors.json").read_text())["factors"] == factors
    assert "repeat factors" in proc.stderr and "unknown 0.5" in proc.stderr
    ds = report["dataset"]
    assert ds["train_images_after"] != ds["train_images_before"]
    data = yaml.safe_load((out / "dataset" / "data.yaml").read_text())
    assert [data["names"][i] for i in range(13)][:4] == ["unknown", "red", "green", "yellow"] and len(data["names"]) == 13
    # the training images are windows of the training sample's frames only
    frames, _ = held_out
    from te_label.io.datasets.nuscenes import NuScenesAdapter

    train_frames = {k.frame_token for k in NuScenesAdapter(train_sample / "nuscenes").frame_keys()}
    train_images = [p.name for p in (out / "dataset" / "images" / "train").iterdir()]
    assert train_images and {name.split("_c")[0] for name in train_images} <= train_frames
    assert not train_frames & frames
    assert (out / "model.pt").is_file() and report["weights"] == str(out / "model.pt")
    # the model card: 128 px windows at 128 px saw TEs at 1x, so 1600 px frames are detected at 1600
    card = json.loads((out / "model.json").read_text())
    assert card["te_label_model_card"] == 1 and card["detect_imgsz"] == 1600 and card["te_scale"] == 1.0
    assert card["train_image_width_px"] == 1600 and card["recipe"] == recipe


def test_detect_finds_the_held_out_tes(detected, held_out, capsys):
    out, summary, proc = detected
    frames, truth = held_out
    rows = _rows(out)
    assert {r["frame_token"] for r in rows} == frames  # every frame seen, boxes or a null row
    assert not any(r["error"] for r in rows)
    preds = [
        (r["frame_token"], r["class_id"], (r["x_min"], r["y_min"], r["x_max"], r["y_max"]), r["score"])
        for r in rows
        if r["x_min"] is not None
    ]
    assert all(0.25 <= p[3] <= 1.0 and 0 <= p[1] <= 12 for p in preds)
    agnostic = _recall(truth, preds, class_aware=False)
    aware = _recall(truth, preds, class_aware=True)
    with capsys.disabled():
        print(
            f"\n[detect] easy sample6 TEs {len(truth)}, boxes {len(preds)}: class-agnostic recall {agnostic:.3f}, "
            f"class-aware {aware:.3f}"
        )
    assert agnostic >= RECALL_BOUND
    assert aware >= CLASS_RECALL_BOUND
    assert len(preds) <= BOXES_PER_TE_BOUND * len(truth)
    assert summary["frames"] == len(frames) and summary["boxes"] == len(preds) and summary["frames_with_errors"] == 0
    assert summary["settings"]["imgsz"] == 1600 and summary["settings"]["tta_scales"] is None


def test_eval_detect_on_the_detections(detected, held_out, held_out_sample, tmp_path, capsys):
    out, _, _ = detected
    _, truth = held_out
    report_path = tmp_path / "eval.json"
    proc = run_cli("eval-detect", out, "--truth", held_out_sample / "truth.parquet", "--json", report_path, check=True)
    report = json.loads(report_path.read_text())
    o = report["overall"]
    with capsys.disabled():
        print(
            f"\n[eval-detect] mAP50 {o['mAP50']:.3f} mAP50:95 {o['mAP50_95']:.3f} P {o['precision']:.3f} "
            f"R {o['recall']:.3f} DET_t {o['DET_t']:.3f}"
        )
    assert report["images"] == 6 and o["gt"] == len(truth)
    assert 0.0 < o["mAP50"] <= 1.0 and o["mAP50_95"] <= o["mAP50"] and o["recall"] > 0
    assert 0.0 < o["DET_t"] <= 1.0
    assert "DET_t" in proc.stdout


def test_detect_then_lift(detected, held_out, held_out_sample, tmp_path):
    """`te-label detect ... && te-label lift --boxes ...`: the boxes are lifted with their scores."""
    out, _, _ = detected
    frames, _ = held_out
    rows = _rows(out)
    run = tmp_path / "run"
    run_cli("lift", "--dataroot", held_out_sample / "nuscenes", "--boxes", out, "--out", run, "--no-progress", check=True)
    got = {r["frame_token"]: r for r in read_table(run).to_pylist()}
    for token in frames:
        assert got[token]["status"] == "ok", got[token]["error"]
    lifted = [te for t in frames for te in got[t]["tes"]]
    boxes = [r for r in rows if r["x_min"] is not None]
    assert len(lifted) == len(boxes)
    assert sorted(te["score"] for te in lifted) == pytest.approx(sorted(r["score"] for r in boxes))
    assert all(np.isfinite(te["center_ego_m"]).all() and te["depth_m"] > 0 for te in lifted)
    assert set(got) == frames  # the detector saw every frame: none is "no annotation"


def test_run_with_the_detect_stage(trained, held_out_sample, tmp_path):
    out_dir, _ = trained
    pipeline = yaml.safe_load((REPO / "pipelines" / "detect.yaml").read_text())
    pipeline["detect"].update({"model": str(out_dir / "model.pt"), "imgsz": 640})
    path = tmp_path / "detect.yaml"
    path.write_text(yaml.safe_dump(pipeline))
    run = tmp_path / "run"
    proc = run_cli(
        "run", "--pipeline", path, "--dataroot", held_out_sample / "nuscenes", "--out", run, "--limit", "3", "--no-progress"
    )
    assert proc.returncode == 0, proc.stderr
    rows = read_table(run).to_pylist()
    assert len(rows) == 3 and all(r["status"] == "ok" for r in rows)
    assert all(te["score"] < 1.0 and te["te_id"].startswith("CAM_FRONT:") for r in rows for te in r["tes"])


def test_a_bad_image_gives_an_error_row_and_the_rest_are_detected(trained, held_out_sample, tmp_path):
    from te_label.io.datasets.nuscenes import NuScenesAdapter

    out_dir, _ = trained
    sample = tmp_path / "sample"
    shutil.copytree(held_out_sample, sample)
    adapter = NuScenesAdapter(sample / "nuscenes")
    keys = adapter.frame_keys()
    corrupt = adapter.load_frame(keys[1]).camera("CAM_FRONT").image_path
    missing = adapter.load_frame(keys[3]).camera("CAM_FRONT").image_path
    data = corrupt.read_bytes()
    corrupt.write_bytes(data[: len(data) // 3])  # truncated JPEG
    missing.unlink()
    boxes = tmp_path / "boxes.parquet"
    proc = run_cli(
        "detect",
        "--dataroot",
        sample / "nuscenes",
        "--model",
        out_dir / "model.pt",
        "--out",
        boxes,
        "--imgsz",
        "640",
        "--conf",
        "0.05",
        "--no-progress",
        "--decode-workers",
        "2",
    )
    assert proc.returncode == 0, proc.stderr
    rows = pq.read_table(boxes).to_pylist()
    by_frame = {}
    for r in rows:
        by_frame.setdefault(r["frame_token"], []).append(r)
    assert list(by_frame) == [k.frame_token for k in keys]  # frame order kept
    bad1, bad2 = by_frame[keys[1].frame_token], by_frame[keys[3].frame_token]
    assert len(bad1) == 1 and "image cannot be decoded" in bad1[0]["error"] and str(corrupt) in bad1[0]["error"]
    assert len(bad2) == 1 and "image is missing" in bad2[0]["error"] and str(missing) in bad2[0]["error"]
    assert bad1[0]["x_min"] is None and bad2[0]["class_id"] is None
    good = [k.frame_token for i, k in enumerate(keys) if i not in (1, 3)]
    assert all(r["error"] is None for t in good for r in by_frame[t])
    assert sum(1 for t in good for r in by_frame[t] if r["x_min"] is not None) > 0
    assert f"frame {keys[1].frame_token}" in proc.stderr and "2 frame error(s)" in proc.stdout
    # lift turns the error rows into error frames naming the frame, the image and the boxes file
    run = tmp_path / "run"
    run_cli("lift", "--dataroot", sample / "nuscenes", "--boxes", boxes, "--out", run, "--no-progress", check=True)
    got = {r["frame_token"]: r for r in read_table(run).to_pylist()}
    for key, path in ((keys[1], corrupt), (keys[3], missing)):
        err = got[key.frame_token]["error"]
        assert got[key.frame_token]["status"] == "error"
        assert key.frame_token in err and "detection failed" in err and str(path) in err and str(boxes) in err
    assert all(got[t]["status"] == "ok" for t in good)


def _detector(trained, **kw):
    from te_label.stages.detect.yolo import YoloDetector

    out_dir, _ = trained
    return YoloDetector(str(out_dir / "model.pt"), **kw)


def _held_out_images(held_out_sample, held_out):
    from te_label.io.datasets.nuscenes import NuScenesAdapter
    from te_label.stages.detect.yolo import decode_bgr

    frames, _ = held_out
    adapter = NuScenesAdapter(held_out_sample / "nuscenes")
    out = []
    for k in adapter.frame_keys():
        if k.frame_token in frames:
            view = adapter.load_frame(k).camera("CAM_FRONT")
            out.append((k.frame_token, decode_bgr(view, k.frame_token)))
    return out


def test_tta_fused_boxes_are_well_formed(trained, held_out_sample, held_out):
    from te_label.foundation.geometry.boxes import iou_matrix
    from te_label.stages.detect.yolo import fuse_boxes, scaled_imgsz

    scales = (0.7, 1.0, 1.4)
    det = _detector(trained, imgsz=960, conf=0.1, tta_scales=scales)
    assert [scaled_imgsz(960, s) for s in scales] == [672, 960, 1344]
    ((token, image),) = _held_out_images(held_out_sample, held_out)[:1]
    h, w = image.shape[:2]
    per_scale = det.predict_scales([image], scales)[0]
    assert sum(len(b) for b in per_scale) > 0
    for method in ("wbf", "nms"):
        fused = fuse_boxes(per_scale, w, h, method, det.tta_iou, det.conf, det.max_det)
        assert 0 < len(fused) <= sum(len(b) for b in per_scale)
        x = fused.xyxy
        assert np.isfinite(x).all() and (x[:, 2] > x[:, 0]).all() and (x[:, 3] > x[:, 1]).all()
        assert (x[:, [0, 2]] >= 0).all() and (x[:, [0, 2]] <= w).all() and (x[:, [1, 3]] >= 0).all() and (x[:, [1, 3]] <= h).all()
        assert ((fused.scores >= det.conf) & (fused.scores <= 1.0)).all() and np.all(np.diff(fused.scores) <= 0)
        assert set(fused.class_ids.tolist()) <= set(range(13))
        all_boxes = np.concatenate([b.xyxy for b in per_scale])
        all_cls = np.concatenate([b.class_ids for b in per_scale])
        for c in set(fused.class_ids.tolist()):
            fc = x[fused.class_ids == c]
            ious = iou_matrix(fc, fc)
            np.fill_diagonal(ious, 0)
            # one box per cluster: NMS keeps no pair above its IoU; WBF's averaged boxes no near-duplicates
            assert ious.max(initial=0) <= (det.tta_iou if method == "nms" else 0.8) + 1e-6, (method, c)
            # every fused box lies on boxes of its class from the scales
            assert (iou_matrix(fc, all_boxes[all_cls == c]).max(axis=1) >= (0.999 if method == "nms" else 0.5)).all()
    # detect_images gives the WBF result, clipped and as TE ids
    out = det.detect_images([image])[0]
    assert len(out) == len(fuse_boxes(per_scale, w, h, "wbf", det.tta_iou, det.conf, det.max_det))


def test_tta_upscaling_recalls_small_tes_that_one_scale_misses(trained, held_out_sample, held_out):
    """Constructed case: at imgsz 960 (0.6 of the native 1600) small TEs (<= 40 px tall) fall below
    what the model learned to see; adding the 1.4x scale (imgsz 1344) recovers them (measured:
    2 of 71 at 1.0x, 18 with TTA)."""
    from te_label.foundation.geometry.boxes import iou_matrix
    from te_label.stages.detect.yolo import fuse_boxes

    _, truth = held_out
    images = _held_out_images(held_out_sample, held_out)
    tokens = {token for token, _ in images}
    small = [t for t in truth if t["frame_token"] in tokens and t["y_max_px"] - t["y_min_px"] <= 40]
    assert len(small) >= 15
    det = _detector(trained, imgsz=960, conf=0.25)
    found_1, found_tta, found_by_14 = set(), set(), set()
    for token, image in images:
        h, w = image.shape[:2]
        at_1, at_14 = det.predict_scales([image], (1.0, 1.4))[0]
        fused = fuse_boxes([at_1, at_14], w, h, "wbf", det.tta_iou, det.conf, det.max_det)
        for i, t in enumerate(small):
            if t["frame_token"] != token:
                continue
            g = np.array([[t["x_min_px"], t["y_min_px"], t["x_max_px"], t["y_max_px"]]], dtype=float)
            for found, boxes in ((found_1, at_1), (found_tta, fused), (found_by_14, at_14)):
                if len(boxes) and iou_matrix(g, boxes.xyxy).max() >= 0.5:
                    found.add(i)
    gained = found_tta - found_1
    assert len(found_tta) >= len(found_1) + 5, (len(found_1), len(found_tta))
    assert len(gained - found_by_14) <= len(gained) // 5  # what TTA adds comes from the upscaled pass
    assert len(found_1 - found_tta) <= 1  # fusion keeps what one scale found


def test_a_model_whose_names_are_not_te_classes_is_refused(trained, held_out_sample, tmp_path):
    from te_label.foundation.errors import ConfigError
    from te_label.stages.detect.yolo import class_map, te_model_yaml

    path = te_model_yaml("yolo26n.yaml", tmp_path)
    d = yaml.safe_load(path.read_text())
    d["names"] = [
        "unknown",
        "red",
        "green",
        "yellow",
        "car",
        "Turn-Left",
        "turn_right",
        "no_left_turn",
        "no_right_turn",
        "u_turn",
        "no_u_turn",
        "Person",
        "slight_right",
    ]
    bad = tmp_path / "te-bad-yolo26n.yaml"
    bad.write_text(yaml.safe_dump(d))
    out = tmp_path / "boxes.jsonl"
    proc = run_cli("detect", "--dataroot", held_out_sample / "nuscenes", "--model", bad, "--out", out, "--no-progress")
    assert proc.returncode == 2
    assert "'car'" in proc.stderr and "'Person'" in proc.stderr and "4: " in proc.stderr and "11: " in proc.stderr
    assert "Turn-Left" not in proc.stderr  # case and hyphens aside, it is turn_left
    assert not out.exists() and not out.with_name(out.name + ".partial").exists()  # refused before any work
    # a yaml without names has Ultralytics' placeholders: refused with a hint
    with pytest.raises(ConfigError, match="placeholder names"):
        class_map({i: str(i) for i in range(13)}, "yolo26n.yaml")
    # the trained model maps all 13 by name
    out_dir, _ = trained
    det = _detector(trained, imgsz=320)
    assert det.class_ids == {i: i for i in range(13)}
    # a model file that is not on disk is refused, never downloaded
    from te_label.stages.detect.yolo import resolve_model

    with pytest.raises(ConfigError, match="does not exist on disk"):
        resolve_model("yolo26n.pt")
    with pytest.raises(ConfigError, match="does not download"):
        resolve_model("https://example.org/yolo26n.pt")
    assert resolve_model("yolo26n.yaml") == "yolo26n.yaml"  # an Ultralytics model yaml: random weights


def test_pseudo_labels_add_confident_boxes_that_no_label_covers(trained, tmp_path):
    """The pseudo-label step on the trained model: with the labels of some windows removed, its
    confident boxes come back as labels on the real TEs; boxes a label already covers are not added."""
    from PIL import Image

    from te_label.foundation.geometry.boxes import iou_matrix
    from te_label.training.dataset import read_label
    from te_label.training.train import TrainSettings, pseudo_label

    out_dir, _ = trained
    src = out_dir / "dataset"
    images = sorted(p for p in (src / "images" / "train").glob("*.jpg") if "__r" not in p.name and "_c00" in p.name)[:8]
    assert images
    base, truth = [], {}
    for img in images:
        label = tmp_path / f"{img.stem}.txt"
        dup = tmp_path / f"{img.stem}__dup.txt"
        w, h = Image.open(img).size
        truth[img.stem] = read_label(src / "labels" / "train" / f"{img.stem}.txt", w, h)
        label.write_text("")  # the annotators "missed" every TE here
        dup.write_text("")
        base.append((img, label, [dup]))
    s = TrainSettings(imgsz=128, crop=128, pseudo_conf=0.3, pseudo_iou=0.3)
    added = pseudo_label(out_dir / "model.pt", base, s, "cpu")
    assert sum(added.values()) > 0 and set(added) <= {c.name for c in TE_CLASSES}
    on_real, total = 0, 0
    for img, label, (dup,) in base:
        w, h = Image.open(img).size
        got = read_label(label, w, h)
        assert dup.read_text() == label.read_text()  # repeats of an image get the same labels
        total += len(got)
        gt = np.array([b[1:] for b in truth[img.stem]], dtype=float).reshape(-1, 4)
        for b in got:
            if len(gt) and iou_matrix(np.array([b[1:]]), gt).max() >= 0.5:
                on_real += 1
    assert total == sum(added.values()) and on_real >= 0.5 * total
    # second pass over the merged labels: what a label covers is not added again
    again = pseudo_label(out_dir / "model.pt", base, s, "cpu")
    assert sum(again.values()) == 0
