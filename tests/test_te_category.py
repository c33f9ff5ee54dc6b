"""An element's kind (traffic_light / road_sign) from its source, not only from its class.

OpenLane-V2 gives every traffic element a ``category`` (1 traffic_light, 2 road_sign) beside its
``attribute``, so an ``unknown`` (attribute 0) element may be a sign: it must be lifted with the sign
size prior and the sign rules of the robust depth selection, and its row must say ``road_sign``.
Files without ``category`` (and detectors) keep the class's kind: ``unknown`` is a light.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import olv2_fixture
import pytest

from te_label.foundation.geometry import SE3, PinholeCamera
from te_label.foundation.records import Box2D, CameraView, Detection2D, Frame, FrameKey, LidarSweep
from te_label.stages.depth.size_prior import DEFAULT_LIGHT_LONG_SIDE_M, DEFAULT_SIGN_LONG_SIDE_M, SizePriorDepth
from te_label.stages.lift import FusionParams, lift_frame

PRIOR_RATIO = DEFAULT_SIGN_LONG_SIDE_M / DEFAULT_LIGHT_LONG_SIDE_M


def _info_path(root, f):
    return root / f["split"] / f["segment"] / "info" / f"{f['timestamp']}.json"


def _edit(root, f, change):
    path = _info_path(root, f)
    info = json.loads(path.read_text())
    change(info["annotation"]["traffic_element"])
    path.write_text(json.dumps(info))
    return path


def _unknowns(w: int, h: int, categories: tuple) -> list[dict]:
    """Unknown (attribute 0) elements of one box size (24 x 36 px) side by side, one per category (None: no key)."""
    out = []
    for i, cat in enumerate(categories):
        x0, y0 = 0.2 * w + 60.0 * i, 0.25 * h
        te = {"id": f"u{i}", "attribute": 0, "points": [[x0, y0], [x0 + 24.0, y0 + 36.0]]}
        if cat is not None:
            te["category"] = cat
        out.append(te)
    return out


def _run(root, out, **over):
    from te_label.io.shards.reader import read_table
    from te_label.pipeline import load_config
    from te_label.runs.job import run_job

    values = {
        "out": str(out),
        "dataset": "openlanev2",
        "dataroot": str(root),
        "openlanev2": str(root),
        "stages": ["lift"],
        "progress": False,
        **over,
    }
    run_job(load_config(None, values), log=lambda m: None)
    return {r["frame_token"]: r for r in read_table(out).to_pylist()}


@pytest.mark.parametrize("subset", ["A", "B"])
def test_openlanev2_category_gives_an_unknown_element_its_kind(tmp_path, subset):
    root = tmp_path / "olv2"
    frames = olv2_fixture.build(root, subset)
    train = [f for f in frames if f["split"] == "train"]
    w, h = (1550, 2048) if subset == "A" else (1600, 900)
    # frame 0: an unknown sign, an unknown light, an unknown sign of zero area (kept, not lifted)
    _edit(root, train[0], lambda tes: tes.extend(_unknowns(w, h, (2, 1)) + [{**_unknowns(w, h, (2,))[0], "id": "z"}]))
    _edit(root, train[0], lambda tes: tes[-1].update(points=[[10.0, 10.0], [10.0, 40.0]]))
    # frame 1: a category that is neither 1 nor 2: that frame is an error naming the element and the file
    bad_path = _edit(
        root, train[1], lambda tes: tes.append({"id": "b", "category": 3, "attribute": 0, "points": [[5, 5], [20, 30]]})
    )

    rows = _run(root, tmp_path / "run")
    row = rows[train[0]["token"]]
    assert row["status"] == "ok", row["error"]
    tes = {t["te_id"]: t for t in row["tes"]}
    assert (tes["u0"]["class_name"], tes["u0"]["kind"]) == ("unknown", "road_sign")
    assert (tes["u1"]["class_name"], tes["u1"]["kind"]) == ("unknown", "traffic_light")
    # the annotated red light and go-straight sign keep their kinds
    ids = [str(t["id"]) for t in train[0]["info"]["annotation"]["traffic_element"]]
    assert (tes[ids[0]]["kind"], tes[ids[1]]["kind"]) == ("traffic_light", "road_sign")
    # same box size: the sign prior gives the sign the depth of the light times the prior ratio (no LiDAR: mono)
    assert tes["u0"]["depth_source"] == tes["u1"]["depth_source"] == "mono"
    assert tes["u0"]["depth_m"] / tes["u1"]["depth_m"] == pytest.approx(PRIOR_RATIO, rel=1e-9)
    f_px = 1770.0 if subset == "A" else 1266.4
    assert tes["u0"]["depth_m"] == pytest.approx(f_px * DEFAULT_SIGN_LONG_SIDE_M / 36.0, rel=1e-9)
    assert [(u["te_id"], u["kind"], u["reason"]) for u in row["unlifted"]] == [("z", "road_sign", "box_zero_area")]

    bad = rows[train[1]["token"]]
    assert bad["status"] == "error" and not bad["tes"]
    assert "traffic_element 2 (id 'b')" in bad["error"] and "category 3 is not 1 (traffic_light) or 2 (road_sign)" in bad["error"]
    assert str(bad_path) in bad["error"]
    assert {t: r["status"] for t, r in rows.items() if t != train[1]["token"]} == {
        f["token"]: "ok" if f["annotated"] else "no_annotation" for f in frames if f is not train[1]
    }


def test_without_category_the_class_decides_as_before(tmp_path):
    root = tmp_path / "olv2"
    frames = olv2_fixture.build(root, "B")
    f = frames[0]

    def strip(tes):
        tes.extend(_unknowns(1600, 900, (None, None)))
        for te in tes:
            te.pop("category", None)

    _edit(root, f, strip)
    row = _run(root, tmp_path / "run")[f["token"]]
    assert row["status"] == "ok", row["error"]
    tes = {t["te_id"]: t for t in row["tes"]}
    assert tes["u0"]["kind"] == tes["u1"]["kind"] == "traffic_light"
    assert tes["u0"]["depth_m"] == tes["u1"]["depth_m"]  # both with the light prior
    assert tes["u0"]["depth_m"] == pytest.approx(1266.4 * DEFAULT_LIGHT_LONG_SIDE_M / 36.0, rel=1e-9)
    ids = [str(t["id"]) for t in f["info"]["annotation"]["traffic_element"]]
    assert (tes[ids[0]]["kind"], tes[ids[1]]["kind"]) == ("traffic_light", "road_sign")  # red, go_straight


def test_a_boxes_file_row_may_carry_the_kind(tmp_path):
    root = tmp_path / "olv2"
    frames = olv2_fixture.build(root, "B")
    first, second = frames[0]["token"], frames[1]["token"]
    box = {"camera": "CAM_FRONT", "x_min": 300.0, "y_min": 200.0, "x_max": 324.0, "y_max": 236.0}
    lines = [
        {"frame_token": first, **box, "class_id": 0, "te_id": "sign", "kind": "road_sign"},
        {"frame_token": first, **box, "class_id": 0, "te_id": "plain"},
        {"frame_token": first, **box, "class_name": "unknown", "te_id": "null", "kind": None},
        {"frame_token": first, **box, "class_id": 4, "te_id": "light", "kind": "traffic_light"},
        {"frame_token": second, **box, "class_id": 0, "te_id": "bad", "kind": "sign"},
    ]
    boxes = tmp_path / "boxes.jsonl"
    boxes.write_text("".join(json.dumps(r) + "\n" for r in lines))
    rows = _run(root, tmp_path / "run", openlanev2=None, boxes=str(boxes))
    tes = {t["te_id"]: t for t in rows[first]["tes"]}
    assert {k: t["kind"] for k, t in tes.items()} == {
        "sign": "road_sign",
        "plain": "traffic_light",
        "null": "traffic_light",
        "light": "traffic_light",  # the row's kind wins over the class's
    }
    assert tes["sign"]["depth_m"] / tes["plain"]["depth_m"] == pytest.approx(PRIOR_RATIO, rel=1e-9)
    assert tes["light"]["depth_m"] == tes["plain"]["depth_m"]
    bad = rows[second]
    assert bad["status"] == "error" and "row 5: kind 'sign' is not one of traffic_light, road_sign" in bad["error"]
    assert str(boxes.resolve()) in bad["error"]


def test_a_detection_kind_must_be_a_known_kind():
    box = Box2D(0.0, 0.0, 10.0, 10.0)
    assert Detection2D("CAM_FRONT", box, 0).element_kind == "traffic_light"  # a detector's unknown: the class's kind
    assert Detection2D("CAM_FRONT", box, 0, kind="road_sign").element_kind == "road_sign"
    with pytest.raises(ValueError, match="detection kind 'sign'"):
        Detection2D("CAM_FRONT", box, 0, kind="sign")


def _synthetic_frame(patches: list[tuple[tuple[float, float, float, float], float]]) -> Frame:
    """One pinhole camera and a LiDAR at the camera (all poses identity), points on a plane per box.

    ``patches``: (box, depth) pairs; each box gets a 7 x 7 grid of points at that depth over its whole extent.
    """
    f_px = 1000.0
    cam = PinholeCamera("CAM_FRONT", f_px, f_px, 800.0, 450.0, 1600, 900, SE3.identity())
    pts = []
    for (x0, y0, x1, y1), z in patches:
        for u in np.linspace(x0 + 0.5, x1 - 0.5, 7):
            for v in np.linspace(y0 + 0.5, y1 - 0.5, 7):
                pts.append(((u - 800.0) / f_px * z, (v - 450.0) / f_px * z, z, 1.0))
    points = np.array(pts, dtype=np.float32)
    key = FrameKey("synthetic", "log", "scene", "scene-token", "frame-0", 0)
    view = CameraView(cam, Path("/nonexistent/cam.jpg"), "cam.jpg", 0, SE3.identity())
    lidar = LidarSweep(
        "LIDAR_TOP", Path("/nonexistent/lidar.bin"), "lidar.bin", 0, SE3.identity(), SE3.identity(), lambda: points
    )
    return Frame(key, (view,), lidar)


def test_the_robust_rule_uses_the_detection_kind():
    """A surface whose implied size (1.8 m) is a plausible light but not a plausible sign: an unknown of
    category sign falls back to its (sign) prior exactly like a sign class; without a kind it is a light."""
    long_px, f_px, size_m = 60.0, 1000.0, 1.8
    z = f_px * size_m / long_px  # 30 m
    boxes = [Box2D(200.0 + 120.0 * i, 300.0, 240.0 + 120.0 * i, 300.0 + long_px) for i in range(2)]
    frame = _synthetic_frame([((b.x_min_px, b.y_min_px, b.x_max_px, b.y_max_px), z) for b in boxes])
    points = frame.lidar.load()

    def lift(first: tuple, second: tuple) -> list:
        dets = [Detection2D("CAM_FRONT", b, c, te_id=str(i), kind=k) for i, (b, (c, k)) in enumerate(zip(boxes, (first, second)))]
        return lift_frame(frame, dets, SizePriorDepth(), FusionParams("robust"), points)

    by_kind = lift((0, "road_sign"), (0, None))  # unknown of category sign, unknown without a category
    by_class = lift((4, None), (1, None))  # go_straight (a sign), red (a light)
    assert [t.kind for t in by_kind] == [t.kind for t in by_class] == ["road_sign", "traffic_light"]
    sign, light = by_kind
    sign_ref = f_px * DEFAULT_SIGN_LONG_SIDE_M / long_px
    assert (sign.depth_source, sign.depth_quality) == ("mono", "mono-fallback")  # 1.8 m is no sign: its prior
    assert sign.depth_m == pytest.approx(sign_ref, rel=1e-9) and sign.num_lidar_points == 49
    assert (light.depth_source, light.depth_quality) == ("lidar", "lidar")  # 1.8 m is a light: the surface
    assert light.depth_m == pytest.approx(z, rel=1e-5)
    assert sign.reference_depth_m / light.reference_depth_m == pytest.approx(PRIOR_RATIO, rel=1e-9)
    # the kind, not the class id, decides: each is lifted exactly like the class of its kind
    for a, b in zip(by_kind, by_class):
        assert dataclasses.replace(a, class_id=b.class_id, class_name=b.class_name) == b


@pytest.mark.parametrize("with_category", [True, False])
def test_topology_describes_an_unknown_sign_as_a_sign(tmp_path, with_category):
    """The topo stage reads the same ``category``: the governing element's kind and its sentence phrase agree with
    the frames table; without ``category`` both say traffic_light, as before."""
    import pyarrow.parquet as pq

    root = tmp_path / "olv2"
    frames = olv2_fixture.build(root, "B")
    f = frames[0]
    path = _info_path(root, f)
    info = json.loads(path.read_text())
    ann = info["annotation"]
    ann["traffic_element"] = ann["traffic_element"][:1] + _unknowns(1600, 900, (2 if with_category else None,))
    if not with_category:
        for te in ann["traffic_element"]:
            te.pop("category", None)
    ann["topology_lcte"] = [[1, 1], [0, 0], [0, 0]]  # both govern the ego lane
    path.write_text(json.dumps(info))
    rows = _run(root, tmp_path / "run", stages=["lift", "topo"], topo={"encoder": "none"})
    topo = {
        r["frame_token"]: r
        for p in sorted((tmp_path / "run" / "topology").glob("*.parquet"))
        for r in pq.read_table(p).to_pylist()
    }
    row = topo[f["token"]]
    assert row["status"] == "ok", row["error"]
    kind = "road_sign" if with_category else "traffic_light"
    assert [(g["te_id"], g["class_name"], g["kind"], g["lifted"]) for g in row["governing"]] == [
        (str(ann["traffic_element"][0]["id"]), "red", "traffic_light", True),
        ("u0", "unknown", kind, True),
    ]
    assert row["sentence"].startswith(f"There are a red traffic_light, a unknown {kind} ahead controlling the current ego-lane")
    assert {t["te_id"]: t["kind"] for t in rows[f["token"]]["tes"]}["u0"] == kind  # the frames table agrees
