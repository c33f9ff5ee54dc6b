"""train-detector's conversion: OpenLane-V2 subset_A/B layouts -> YOLO labels, splits, repeat factors."""

import json
import math

import numpy as np
import pytest
import yaml
from PIL import Image

from te_label.training.dataset import (
    LabelledImage,
    RepeatConfig,
    build_yolo_dataset,
    class_repeat_factors,
    from_openlanev2,
    read_label,
    repeat_counts,
    split_items,
)


def _olv2_frame(root, split, segment, ts, camera, tes, size=(320, 200)):
    seg = root / split / segment
    (seg / "info").mkdir(parents=True, exist_ok=True)
    (seg / "image" / camera).mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.full((size[1], size[0], 3), 90, np.uint8)).save(seg / "image" / camera / f"{ts}.jpg")
    info = {
        "segment_id": segment,
        "timestamp": ts,
        "meta_data": {"source": "av2", "source_id": segment},
        "sensor": {camera: {"image_path": f"{split}/{segment}/image/{camera}/{ts}.jpg"}},
        "annotation": {"lane_centerline": [], "traffic_element": tes, "topology_lclc": [], "topology_lcte": []},
    }
    (seg / "info" / f"{ts}.json").write_text(json.dumps(info))


def test_subset_a_layout_with_its_val_split(tmp_path):
    root = tmp_path / "olv2"
    te = lambda i, attr, pts: {"id": f"t{i}", "category": 1 if attr < 4 else 2, "attribute": attr, "points": pts}  # noqa: E731
    _olv2_frame(
        root, "train", "seg-a", 100, "ring_front_center", [te(0, 2, [[10, 20], [30, 60]]), te(1, 7, [[200, 50], [180, 30]])]
    )
    _olv2_frame(root, "train", "seg-a", 200, "ring_front_center", [])
    _olv2_frame(root, "val", "seg-b", 300, "ring_front_center", [te(0, 0, [[5, 5], [15, 25]])])
    items = from_openlanev2(root)
    assert [it.key for it in items] == ["seg-a_100", "seg-a_200", "seg-b_300"]
    assert items[0].boxes == ((2, 10.0, 20.0, 30.0, 60.0), (7, 180.0, 30.0, 200.0, 50.0))  # corners in any order
    train, val = split_items(items, 0.5)
    assert [it.key for it in train] == ["seg-a_100", "seg-a_200"] and [it.key for it in val] == ["seg-b_300"]
    ds = build_yolo_dataset(train, val, tmp_path / "ds", repeat=RepeatConfig(enabled=False), log=lambda m: None)
    lines = (ds.root / "labels" / "train" / "seg-a_100.txt").read_text().split("\n")
    c, cx, cy, w, h = lines[0].split()
    assert c == "2" and math.isclose(float(cx), 20 / 320) and math.isclose(float(cy), 40 / 200)
    assert math.isclose(float(w), 20 / 320) and math.isclose(float(h), 40 / 200)
    assert (ds.root / "labels" / "train" / "seg-a_200.txt").read_text() == ""  # an image without TE: background
    assert read_label(ds.root / "labels" / "val" / "seg-b_300.txt", 320, 200) == [pytest.approx((0, 5, 5, 15, 25))]
    data = yaml.safe_load(ds.data_yaml.read_text())
    assert data["nc"] == 13 and data["names"][7] == "no_left_turn" and data["val"] == "images/val"


def test_malformed_traffic_element_is_named(tmp_path):
    root = tmp_path / "olv2"
    _olv2_frame(root, "train", "s", 1, "CAM_FRONT", [{"id": "x", "attribute": 13, "points": [[0, 0], [5, 5]]}])
    from te_label.foundation.errors import DatasetError

    with pytest.raises(DatasetError, match=r"info/1.json: traffic_element 0 \(id 'x'\)"):
        from_openlanev2(root)


def test_the_real_subset_b_file(nuscenes_mini_olv2):
    items = from_openlanev2(nuscenes_mini_olv2)
    assert items and all(it.image_path.is_file() for it in items)
    assert all(0 <= b[0] <= 12 and b[3] > b[1] and b[4] > b[2] for it in items for b in it.boxes)


def test_repeat_factors_down_sample_unknown_and_over_sample_rare_classes():
    def img(i, classes):
        return LabelledImage(f"i{i}", None, "g", tuple((c, 0, 0, 10, 10) for c in classes))

    items = [img(i, [0]) for i in range(6)] + [img(10 + i, [2, 0]) for i in range(3)] + [img(20, [9])] + [img(21, [])]
    f = class_repeat_factors(items, RepeatConfig(threshold=0.3, max_repeat=4.0, unknown_factor=0.5))
    assert f[0] == 0.5  # unknown: down-sampled whatever its frequency
    assert f[2] == pytest.approx(max(1.0, math.sqrt(0.3 / (3 / 10))))  # in 3 of 10 labelled images: 1
    assert f[9] == pytest.approx(min(4.0, math.sqrt(0.3 / (1 / 10))))  # in 1 of 10: sqrt(3)
    assert f[5] == 1.0  # absent
    counts = repeat_counts(items, f, seed=0)
    assert counts[10] == 1 and counts[-1] == 1  # an image of a frequent class once; a background image once
    assert counts[9] in (1, 2)  # sqrt(3) = 1.73, rounded stochastically
    only_unknown = counts[:6]
    assert set(only_unknown) <= {0, 1} and 0 < sum(only_unknown) < 6  # kept with probability 0.5
    many = repeat_counts([img(i, [0]) for i in range(2000)], f, seed=1)
    assert abs(np.mean(many) - 0.5) < 0.05
