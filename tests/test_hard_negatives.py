"""train-detector's hard-negative mining: confident false detections become background windows."""

import json
import random

import pytest

from te_label.foundation.errors import ConfigError, DatasetError
from te_label.training.dataset import LabelledImage, _crops, build_yolo_dataset, from_sample, read_hard_negatives
from te_label.training.train import TrainSettings


def _item(key, boxes, token=None):
    return LabelledImage(key, f"/nonexistent/{key}.jpg", "scene", tuple(boxes), None, "truth", token or f"tok-{key}")


def _row(token, xyxy, score, cls=0):
    x0, y0, x1, y1 = xyxy
    return {"frame_token": token, "camera": "CAM_FRONT", "x_min": x0, "y_min": y0, "x_max": x1, "y_max": y1,
            "class_id": cls, "class_name": "unknown", "score": score, "error": None}  # fmt: skip


def _write(path, rows):
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return path


def test_only_confident_detections_away_from_every_annotation(tmp_path):
    items = [_item("a", [(1, 100.0, 100.0, 120.0, 140.0)]), _item("b", [])]
    rows = [
        _row("tok-a", (400, 50, 420, 90), 0.9),  # far from the light: a hard negative
        _row("tok-a", (102, 102, 121, 141), 0.95, cls=2),  # on the annotated light (wrong class): not background
        _row("tok-a", (600, 50, 620, 90), 0.1),  # below the score
        _row("tok-other", (10, 10, 30, 30), 0.9),  # a frame that is not a training image
        {"frame_token": "tok-b", "camera": "CAM_FRONT", "error": "image cannot be decoded"},
        {**_row("tok-b", (0, 0, 0, 0), 0.9), "x_min": float("nan")},  # a frame without detections (pandas' NaN)
        *[_row("tok-b", (50 * k, 10, 50 * k + 20, 40), 0.3 + 0.1 * k) for k in range(6)],
    ]
    hard = read_hard_negatives(_write(tmp_path / "det.jsonl", rows), items, min_score=0.25, per_image=4)
    assert hard.boxes["a"] == ((400.0, 50.0, 420.0, 90.0),)
    # the four best-scoring of image b, best first
    assert hard.boxes["b"] == tuple((50.0 * k, 10.0, 50.0 * k + 20, 40.0) for k in (5, 4, 3, 2))
    assert (hard.count, hard.frames_matched, hard.frames_unmatched, hard.rows) == (5, 2, 1, 10)


def test_a_file_of_other_frames_is_named(tmp_path):
    path = _write(tmp_path / "det.jsonl", [_row("elsewhere", (0, 0, 10, 10), 0.9)])
    with pytest.raises(DatasetError, match="none of its 1 frame"):
        read_hard_negatives(path, [_item("a", [])])
    with pytest.raises(DatasetError, match="does not exist"):
        read_hard_negatives(tmp_path / "missing.jsonl", [_item("a", [])])
    with pytest.raises(ConfigError, match="hard negatives need crop"):
        TrainSettings(hard_negatives=str(path), crop=None).validate()


def test_each_hard_negative_gets_a_window_that_holds_it(sample6):
    item = from_sample(sample6)[0]
    width = 1600
    # a box on the far side of the image from every TE of the frame
    te_x = [(b[1] + b[3]) / 2 for b in item.boxes]
    x0 = 40.0 if min(te_x) > width / 2 else width - 80.0
    hard = [(x0, 30.0, x0 + 24.0, 70.0)]
    out = list(_crops(item, 128, random.Random(0), 0, 0.9, hard))
    plain = list(_crops(item, 128, random.Random(0), 0, 0.9))
    assert len(out) == len(plain) + 1
    flagged = [w for w, _, _, is_hard in out if is_hard]
    assert len(flagged) == 1
    wx0, wy0, wx1, wy1 = flagged[0]
    assert wx0 <= hard[0][0] and hard[0][2] <= wx1 and wy0 <= hard[0][1] and hard[0][3] <= wy1
    assert not any(is_hard for *_, is_hard in plain)


def test_hard_windows_stay_background_under_copy_paste(sample6, tmp_path):
    items = from_sample(sample6)
    # a hard negative in the top-left corner of every frame that has no TE there
    hard_rows = [
        _row(it.frame_token, (8, 8, 30, 40), 0.8) for it in items if not any(b[1] < 170 and b[2] < 170 for b in it.boxes)
    ]
    assert hard_rows
    hard = read_hard_negatives(_write(tmp_path / "det.jsonl", hard_rows), items)
    kw = dict(crop=128, background_crops=2, seed=0, copy_paste=2, log=lambda *_: None)
    ds = build_yolo_dataset(items, [], tmp_path / "ds", hard_negatives=hard, **kw)
    assert len(ds.hard_windows) == len(hard_rows)
    assert ds.pasted > 0  # the background windows got elements pasted on
    for key in ds.hard_windows:  # the hard windows none: the look-alike stays background
        assert (tmp_path / "ds" / "labels" / "train" / f"{key}.txt").read_text().strip() == ""
    plain = build_yolo_dataset(items, [], tmp_path / "ds0", **kw)
    assert plain.hard_windows == []
    with pytest.raises(ConfigError, match="hard negatives need windows"):
        build_yolo_dataset(items, [], tmp_path / "ds1", hard_negatives=hard, log=lambda *_: None)
