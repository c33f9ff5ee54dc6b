"""Tiled inference, per-class thresholds from the model card, recall by box size.

The model is the built-in ``te-label-sample`` (a real yolo26n); the images are two frames of
``sample6`` (seed 3, never seen in training).
"""

import json
import shutil

import numpy as np
import pyarrow.parquet as pq
import pytest
from conftest import run_cli
from detect_common import boxes_rows

from te_label.consumers.evaluation.calibrate import bin_names, class_thresholds, recall_by_size
from te_label.consumers.evaluation.detect import Box
from te_label.foundation.errors import ConfigError
from te_label.stages.detect.tiling import Window, tile_windows, uncut


def test_windows_cover_the_image_with_the_overlap():
    wins = tile_windows(1600, 900, 640, 160)
    assert len(wins) == 3 * 2
    assert all(w.width == 640 and w.height == 640 for w in wins)
    assert {w.x0 for w in wins} == {0, 480, 960} and {w.y0 for w in wins} == {0, 260}
    cover = np.zeros((900, 1600), dtype=int)
    for w in wins:
        cover[w.y0 : w.y1, w.x0 : w.x1] += 1
    assert cover.min() >= 1
    assert tile_windows(500, 400, 640, 160) == [Window(0, 0, 500, 400)]  # smaller than a window: the image
    with pytest.raises(ConfigError):
        tile_windows(1600, 900, 640, 640)


def test_boxes_cut_by_an_inner_window_edge_are_dropped():
    win = Window(480, 0, 1120, 640)
    xyxy = np.array([[481.0, 10, 500, 40], [600, 10, 640, 40], [1100, 600, 1119.5, 639], [500, 0.0, 520, 20]])
    keep = uncut(xyxy, win, 1600, 900)
    # touches the left inner edge; well inside; touches right and bottom inner edges; top edge is the image's
    assert keep.tolist() == [False, True, False, True]


def _frames(sample, n):
    from te_label.stages.detect.yolo import decode_image_file

    truth = pq.read_table(sample / "truth.parquet").to_pylist()
    paths = sorted((sample / "nuscenes" / "samples" / "CAM_FRONT").glob("*.jpg"))[:n]
    return truth, paths, [decode_image_file(p) for p in paths]


def test_tiled_detection_keeps_the_whole_image_boxes_and_adds_window_boxes(sample6):
    from te_label.stages.detect.yolo import YoloDetector

    _, _, images = _frames(sample6, 1)
    plain = YoloDetector(None, conf=0.25)
    tiled = YoloDetector(None, conf=0.25, tile=640, tile_overlap=160)
    assert tiled.settings()["tile"] == 640 and tiled.tile_imgsz() == 640
    prepared = tiled.prepare(images[0])
    assert len(prepared) == 1 + 6 and prepared[1].window == Window(0, 0, 640, 640)
    a, b = plain.detect_images(images)[0], tiled.detect_images(images)[0]
    assert len(a) > 5 and len(b) >= len(a) - 1
    # every confident whole-image box survives the fusion (a box of the same class at IoU >= 0.5)
    from te_label.foundation.geometry.boxes import iou_matrix

    iou = iou_matrix(a.xyxy, b.xyxy)
    same = a.class_ids[:, None] == b.class_ids[None, :]
    strong = a.scores >= 0.5
    assert ((iou * same).max(axis=1)[strong] >= 0.5).all()
    assert b.xyxy[:, 2].max() <= 1600 and b.xyxy[:, 3].max() <= 900


def _box(im, c, x, s=1.0, w=20.0):
    return Box((im, "CAM_FRONT"), c, (x, 10.0, x + w, 10.0 + w), s)


def test_class_thresholds_reach_the_target_precision_on_validation():
    truth = [_box(f"f{i}", 1, 100.0) for i in range(10)] + [_box(f"f{i}", 5, 300.0) for i in range(4)]
    preds = []
    for i in range(10):  # class 1 (red): right boxes at 0.9, 0.85, ..., 0.45, false ones at 0.62, 0.5, 0.3
        preds.append(_box(f"f{i}", 1, 100.0, 0.9 - 0.05 * i))
    preds += [_box("f0", 1, 600.0, 0.62), _box("f1", 1, 700.0, 0.5), _box("f2", 1, 800.0, 0.3)]
    preds += [_box("f0", 5, 900.0, 0.8)]  # class 5: only a false box
    images = [(f"f{i}", "CAM_FRONT") for i in range(10)]
    rep = class_thresholds(truth, preds, images, target_precision=0.9)
    red = next(r for r in rep["per_class"] if r["class_name"] == "red")
    # at 0.65: 6 of 6 right; at 0.62: 6 of 7 (0.86): the lowest threshold with precision >= 0.9 is 0.65
    assert red["target_met"] and red["threshold"] == pytest.approx(0.65, abs=1e-5) and red["recall"] == pytest.approx(0.6)
    kept = [p for p in preds if p.class_id == 1 and p.score >= red["threshold"]]
    right = [p for p in kept if p.xyxy[0] == 100.0]
    assert len(right) / len(kept) == pytest.approx(red["precision"]) and len(right) / 10 == pytest.approx(red["recall"])
    lower = [p for p in preds if p.class_id == 1 and p.score < red["threshold"]]
    s = max(p.score for p in lower)  # one step lower misses the target
    k2 = [p for p in preds if p.class_id == 1 and p.score >= s]
    assert sum(p.xyxy[0] == 100.0 for p in k2) / len(k2) < 0.9
    turn_left = next(r for r in rep["per_class"] if r["class_name"] == "turn_left")
    assert turn_left["threshold"] == 1.0 and not turn_left["target_met"]  # never right: silenced
    assert set(rep["thresholds"]) == {r["class_name"] for r in rep["per_class"]} and len(rep["thresholds"]) == 13


def test_recall_by_size_bins():
    truth = [_box("a", 1, 0.0, w=10.0), _box("a", 1, 100.0, w=20.0), _box("a", 2, 200.0, w=40.0)]
    preds = [_box("a", 1, 0.0, 0.9, w=10.0), _box("a", 3, 200.0, 0.9, w=40.0)]  # small right; big with the wrong class
    r = recall_by_size(truth, preds, [("a", "CAM_FRONT")])
    assert list(r) == bin_names() == ["<16", "16-32", ">=32"]
    assert r["<16"] == {"gt": 1, "recall": 1.0, "recall_agnostic": 1.0}
    assert r["16-32"]["recall"] == 0.0 and r[">=32"]["recall"] == 0.0 and r[">=32"]["recall_agnostic"] == 1.0


def test_calibrate_writes_the_card_and_detect_uses_it(sample6, tmp_path):
    from te_label.stages.detect.yolo import builtin_model_path, card_path

    model = tmp_path / "m.pt"
    shutil.copyfile(builtin_model_path("te-label-sample"), model)
    # the built-in card without its thresholds (the shipped card has them since the rebuild)
    card0 = json.loads(card_path(builtin_model_path("te-label-sample")).read_text())
    card0.pop("class_thresholds", None)
    card0.pop("class_thresholds_calibration", None)
    card_path(model).write_text(json.dumps(card0))
    boxes = tmp_path / "val.jsonl"
    common = ["--dataroot", sample6 / "nuscenes", "--model", model, "--no-progress", "--limit", "2"]
    run_cli("detect", *common, "--out", boxes, "--conf", "0.05", check=True)
    # a card without thresholds is refused before any image is read
    proc = run_cli("detect", *common, "--out", tmp_path / "x.jsonl", "--threshold", "card")
    assert proc.returncode == 2 and "class_thresholds" in proc.stderr
    run_cli(
        "calibrate-detect",
        boxes,
        "--truth",
        sample6 / "truth.parquet",
        "--target-precision",
        "0.9",
        "--card",
        card_path(model),
        check=True,
    )
    card = json.loads(card_path(model).read_text())
    th = card["class_thresholds"]
    assert len(th) == 13 and card["class_thresholds_calibration"]["target_precision"] == 0.9
    out, summary = tmp_path / "card.jsonl", tmp_path / "s.json"
    run_cli("detect", *common, "--out", out, "--threshold", "card", "--summary-json", summary, check=True)
    rows = [r for r in boxes_rows(out) if r["class_id"] is not None]
    assert all(r["score"] >= th[r["class_name"]] - 1e-9 for r in rows)
    val = [r for r in boxes_rows(boxes) if r["class_id"] is not None]
    assert len(rows) == sum(r["score"] >= th[r["class_name"]] for r in val)  # the same boxes, filtered per class
    assert json.loads(summary.read_text())["settings"]["threshold"] == "card"
    ev = run_cli("eval-detect", out, "--truth", sample6 / "truth.parquet", "--predicted-only", check=True)
    assert "all" in ev.stdout


def test_copy_paste_puts_small_elements_on_background_windows(sample6, tmp_path):
    from te_label.training.dataset import build_yolo_dataset, from_sample, read_label

    items = from_sample(sample6)
    ds = build_yolo_dataset(items, [], tmp_path / "ds", crop=128, background_crops=3, seed=0, copy_paste=2, log=lambda *_: None)
    assert ds.counts["copy_pasted_instances"] > 10
    plain = build_yolo_dataset(items, [], tmp_path / "ds0", crop=128, background_crops=3, seed=0, log=lambda *_: None)
    assert plain.counts["copy_pasted_instances"] == 0
    sides = []
    for lbl in sorted((tmp_path / "ds" / "labels" / "train").glob("*_c*.txt")):
        plain_lbl = tmp_path / "ds0" / "labels" / "train" / lbl.name
        if plain_lbl.is_file() and not plain_lbl.read_text().strip() and lbl.read_text().strip():
            sides += [max(b[3] - b[1], b[4] - b[2]) for b in read_label(lbl, 128, 128)]
    assert sides and min(sides) >= 9 and max(sides) <= 41  # pasted boxes at 10-40 px


def test_box_center_error_of_matched_detections():
    from te_label.consumers.evaluation.calibrate import RADIUS90_PER_SIGMA, box_center_error

    # ten 40 px boxes, their detections shifted right by 0, 1, ..., 9 px (IoU >= 0.63: all match)
    truth = [_box(f"f{i}", 1, 100.0, w=40.0) for i in range(10)]
    preds = [_box(f"f{i}", 1, 100.0 + i, 0.9, w=40.0) for i in range(10)]
    # not counted: below the score, the wrong class, and a box too far off to match (IoU < 0.5)
    truth += [_box("g", 1, 300.0), _box("h", 2, 300.0), _box("k", 1, 300.0)]
    preds += [_box("g", 1, 303.0, 0.1), _box("h", 3, 300.0, 0.9), _box("k", 1, 312.0, 0.9)]
    images = sorted({b.image for b in truth})
    r = box_center_error(truth, preds, images, conf=0.25)
    shifts = np.arange(10.0)
    assert r["matched"] == 10
    assert r["median_px"] == pytest.approx(np.median(shifts)) and r["p90_px"] == pytest.approx(np.percentile(shifts, 90))
    assert r["median_rel"] == pytest.approx(np.median(shifts) / 40.0)
    assert r["sigma_rel"] == pytest.approx(np.percentile(shifts / 40.0, 90) / RADIUS90_PER_SIGMA)
    assert box_center_error(truth, [], images)["matched"] == 0
