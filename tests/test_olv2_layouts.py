"""OpenLane-V2 roots in the official subset_A and subset_B layouts (``olv2_fixture.py``): the adapter, the box
source, train-detector's dataset, ``topo`` and ``eval-detect`` agree on the frames and their statuses."""

from __future__ import annotations

import json
import shutil

import numpy as np
import olv2_fixture
import pytest
from conftest import run_cli

from te_label.foundation.errors import DatasetError, FrameError
from te_label.io.datasets.openlanev2 import OpenLaneV2Adapter
from te_label.io.datasets.openlanev2_files import annotation_of, subset_of
from te_label.stages.detect.openlanev2 import OpenLaneV2Boxes
from te_label.stages.topo.component import TopologyComponent
from te_label.stages.topo.sources import graph_from_openlanev2
from te_label.training.dataset import from_openlanev2


@pytest.fixture(scope="module", params=["A", "B"])
def layout(request, tmp_path_factory):
    root = tmp_path_factory.mktemp(f"olv2_{request.param}")
    frames = olv2_fixture.build(root, request.param)
    return request.param, root, frames


def _record(adapter, key, boxes):
    from te_label.pipeline.labeller import make_record

    frame = adapter.load_frame(key)
    return frame, make_record(key, frame, "ok" if boxes.boxes_for(frame) is not None else "no_annotation", None, ())


def test_adapter_box_source_dataset_and_topo_agree(layout):
    subset, root, frames = layout
    annotated = {f["token"] for f in frames if f["annotated"]}
    adapter = OpenLaneV2Adapter(root)
    keys = adapter.frame_keys()
    assert [k.frame_token for k in keys] == [f["token"] for f in frames]  # each -ls.json twin is not another frame
    boxes = OpenLaneV2Boxes(root)
    topo = TopologyComponent(options={"encoder": "none"})
    for key, f in zip(keys, frames):
        frame, record = _record(adapter, key, boxes)
        dets = boxes.boxes_for(frame)
        row = topo.compute(frame, record)
        if f["annotated"]:
            tes = f["info"]["annotation"]["traffic_element"]
            assert [d.te_id for d in dets] == [str(t["id"]) for t in tes] and all(d.skip_reason is None for d in dets)
            assert row.status == "ok" and [c.lane_id for c in row.centerlines] == [
                str(l["id"]) for l in f["info"]["annotation"]["lane_centerline"]
            ]
            assert row.ego_lane_id == str(f["info"]["annotation"]["lane_centerline"][0]["id"]) and row.governing_te_ids
        else:
            assert dets is None and frame.metadata["openlanev2.annotation"] is None
            assert row.status == "no_annotation" and row.error is None and row.source == "openlanev2"
    items = from_openlanev2(root)
    assert {f"{it.split}/{it.group}/{it.key.split('_')[-1]}" for it in items} == annotated
    assert all(len(it.boxes) == 2 for it in items)
    assert {subset_of(f["segment"]) for f in frames} == {subset}


def test_cameras_sizes_and_own_timestamps(layout):
    subset, root, frames = layout
    cams = olv2_fixture.A_CAMERAS if subset == "A" else olv2_fixture.B_CAMERAS
    adapter = OpenLaneV2Adapter(root, cameras=("CAM_FRONT",) + cams[1:])
    key = adapter.frame_keys()[0]
    frame = adapter.load_frame(key)
    front = frame.cameras[0]
    size = (1550, 2048) if subset == "A" else (1600, 900)
    assert (front.camera.width_px, front.camera.height_px) == size
    assert front.timestamp_us == key.timestamp_us == (frames[0]["timestamp"] // 1000 if subset == "A" else frames[0]["timestamp"])
    for view, cam in zip(frame.cameras[1:], cams[1:]):
        own = int(frames[0]["info"]["sensor"][cam]["image_path"].rsplit("/", 1)[1].split(".")[0])
        assert view.timestamp_us == (own // 1000 if subset == "A" else own) != front.timestamp_us
        if subset == "A":
            assert (view.camera.width_px, view.camera.height_px) == (2048, 1550)


def test_subset_selection_by_the_official_segment_ranges(tmp_path):
    olv2_fixture.build(tmp_path, "A", images=False)
    olv2_fixture.build(tmp_path, "B", images=False)
    a = OpenLaneV2Adapter(tmp_path, subset="A").frame_keys()
    b = OpenLaneV2Adapter(tmp_path, subset="subset_B").frame_keys()
    assert (
        len(a) == len(b) == 4
        and {k.scene for k in a} == {"00042", "10007", "20003"}
        and {k.scene for k in b} == {"01007", "11004", "21003"}
    )
    assert [k.scene for k in OpenLaneV2Adapter(tmp_path, subset="A", version="val").frame_keys()] == ["10007"]
    with pytest.raises(DatasetError, match="subset must be A or B"):
        OpenLaneV2Adapter(tmp_path, subset="C")


def test_a_map_element_bucket_only_root(layout, tmp_path):
    """Only the -ls.json files: lanes from lane_segment centerlines, topology from topology_lsls / topology_lste."""
    _, root, frames = layout
    mb = tmp_path / "mb"
    shutil.copytree(root, mb)
    for p in mb.rglob("info/*.json"):
        if not p.stem.endswith("-ls"):
            p.unlink()
    adapter = OpenLaneV2Adapter(mb)
    assert [k.frame_token for k in adapter.frame_keys()] == [f["token"] for f in frames]
    boxes = OpenLaneV2Boxes(mb)
    topo = TopologyComponent(options={"encoder": "none"})
    for key, f in zip(adapter.frame_keys(), frames):
        frame, record = _record(adapter, key, boxes)
        assert frame.metadata["openlanev2.info_path"].endswith("-ls.json")
        row = topo.compute(frame, record)
        if f["annotated"]:
            ann = f["info"]["annotation"]
            assert [d.te_id for d in boxes.boxes_for(frame)] == [str(t["id"]) for t in ann["traffic_element"]]
            assert [c.lane_id for c in row.centerlines] == [str(l["id"]) for l in ann["lane_centerline"]]
            assert [(e.from_lane_id, e.to_lane_id) for e in row.lclc] == [
                (str(ann["lane_centerline"][0]["id"]), str(ann["lane_centerline"][1]["id"]))
            ]
            assert row.status == "ok" and row.governing_te_ids
        else:
            assert row.status == "no_annotation" and boxes.boxes_for(frame) is None
    assert len(from_openlanev2(mb)) == sum(f["annotated"] for f in frames)


def test_degenerate_centerline_is_a_frame_error_naming_the_lane():
    ann = {
        "lane_centerline": [
            {"id": "l0", "points": [[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]]},
            {"id": "l1", "points": [[5.0, 2.0, 0.0], [5.0, 2.0, 0.5], [5.0, 2.0, 1.0]]},
        ],
        "traffic_element": [],
        "topology_lclc": [[0, 1], [0, 0]],
        "topology_lcte": [],
    }
    with pytest.raises(FrameError, match=r"lane_centerline 1 \(id 'l1'\) has zero length") as exc:
        graph_from_openlanev2(ann, "val/10007/1", "/x/info/1.json")
    assert "/x/info/1.json" in str(exc.value)


def test_annotation_of_tells_absent_from_empty():
    assert annotation_of({"sensor": {}}, "info/1.json") is None
    empty = {"lane_centerline": [], "traffic_element": [], "topology_lclc": [], "topology_lcte": []}
    assert annotation_of({"annotation": empty}, "info/1.json") == empty


def _truth_boxes_as_predictions(frames, camera, skip=(), extra_on_test=True):
    rows = []
    for f in frames:
        if f["token"] in skip:
            continue
        rows.append({"frame_token": f["token"], "camera": camera, "x_min": None, "y_min": None, "x_max": None, "y_max": None})
        if f["annotated"]:
            for k, te in enumerate(f["info"]["annotation"]["traffic_element"]):
                (x1, y1), (x2, y2) = te["points"]
                rows.append(
                    {
                        "frame_token": f["token"],
                        "camera": camera,
                        "x_min": x1 + 2,
                        "y_min": y1,
                        "x_max": x2 + 2,
                        "y_max": y2,
                        "class_id": te["attribute"],
                        "score": 0.5 + 0.1 * k,
                    }
                )
        elif extra_on_test:  # predictions on a frame without annotation: not counted
            rows.append(
                {
                    "frame_token": f["token"],
                    "camera": camera,
                    "x_min": 10,
                    "y_min": 10,
                    "x_max": 40,
                    "y_max": 40,
                    "class_id": 1,
                    "score": 0.9,
                }
            )
    return rows


def test_eval_detect_on_the_layout(layout, tmp_path):
    from test_olv2_det_parity import transcribe_det_t

    subset, root, frames = layout
    camera = "ring_front_center" if subset == "A" else "CAM_FRONT"  # the real name: the alias maps it
    preds = tmp_path / "p.jsonl"
    preds.write_text("".join(json.dumps(r) + "\n" for r in _truth_boxes_as_predictions(frames, camera)))
    out = tmp_path / "r.json"
    run_cli("eval-detect", preds, "--truth", root, "--dataroot", root, "--dataset", "openlanev2", "--json", out, check=True)
    report = json.loads(out.read_text())
    annotated = [f for f in frames if f["annotated"]]
    assert report["images"] == len(annotated) and report["predicted_images_not_annotated"] == 1
    case = []
    for f in annotated:
        tes = f["info"]["annotation"]["traffic_element"]
        case.append(
            {
                "gt": [(*te["points"][0], *te["points"][1], te["attribute"]) for te in tes],
                "pred": [
                    (
                        te["points"][0][0] + 2,
                        te["points"][0][1],
                        te["points"][1][0] + 2,
                        te["points"][1][1],
                        te["attribute"],
                        0.5 + 0.1 * k,
                    )
                    for k, te in enumerate(tes)
                ],
            }
        )
    assert report["overall"]["DET_t"] == pytest.approx(transcribe_det_t(case)[0], abs=1e-6)
    # an annotated frame without a row counts with no detections (its truth are misses), unless --predicted-only
    preds.write_text(
        "".join(json.dumps(r) + "\n" for r in _truth_boxes_as_predictions(frames, camera, skip={annotated[0]["token"]}))
    )
    run_cli("eval-detect", preds, "--truth", root, "--dataroot", root, "--dataset", "openlanev2", "--json", out, check=True)
    missed = json.loads(out.read_text())
    assert missed["annotated_images_not_in_predictions"] == 1 and missed["annotated_images_not_in_predictions_counted"]
    assert missed["images"] == len(annotated) and missed["overall"]["gt"] == report["overall"]["gt"]
    case[0]["pred"] = []
    assert missed["overall"]["DET_t"] == pytest.approx(transcribe_det_t(case)[0], abs=1e-6)
    assert missed["overall"]["DET_t"] < report["overall"]["DET_t"]
    run_cli(
        "eval-detect",
        preds,
        "--truth",
        root,
        "--dataroot",
        root,
        "--dataset",
        "openlanev2",
        "--json",
        out,
        "--predicted-only",
        check=True,
    )
    only = json.loads(out.read_text())
    assert only["images"] == len(annotated) - 1 and not only["annotated_images_not_in_predictions_counted"]


def test_truth_is_used_as_given_and_unliftable_boxes_are_kept_for_eval(tmp_path):
    root = tmp_path / "olv2"
    frames = olv2_fixture.build(root, "A")
    f = frames[0]
    info_path = root / f["split"] / f["segment"] / "info" / f"{f['timestamp']}.json"
    info = json.loads(info_path.read_text())
    tes = info["annotation"]["traffic_element"]
    tes[0]["points"] = [[760.5, 700.25], [740.0, 650.0]]  # corners swapped: used as given by the evaluation
    tes[1]["points"] = [[900.0, 700.0], [900.0, 760.0]]  # zero area
    info_path.write_text(json.dumps(info))
    adapter = OpenLaneV2Adapter(root)
    boxes = OpenLaneV2Boxes(root)
    frame = adapter.load_frame(adapter.frame_keys()[0])
    truth = boxes.truth_for(frame)
    assert [t[1] for t in truth] == [(760.5, 700.25, 740.0, 650.0), (900.0, 700.0, 900.0, 760.0)]
    dets = boxes.boxes_for(frame)
    assert dets[0].skip_reason is None and (dets[0].box.x_min_px, dets[0].box.y_max_px) == (740.0, 700.25)
    assert dets[1].skip_reason == "box_zero_area"
    from te_label.consumers.evaluation.detect import read_openlanev2_truth

    got = read_openlanev2_truth(root, root, "openlanev2")
    assert [b.xyxy for b in got.boxes if b.image[0] == f["token"]] == [t[1] for t in truth]


def test_run_on_the_subset_a_root(tmp_path):
    """``run`` with the lift and topo stages: the frames table and the topology table agree on the statuses."""
    import pyarrow.parquet as pq

    from te_label.io.shards.reader import read_table
    from te_label.pipeline import load_config
    from te_label.runs.job import run_job

    root = tmp_path / "olv2"
    frames = olv2_fixture.build(root, "A")
    out = tmp_path / "run"
    run_job(
        load_config(
            None,
            {
                "out": str(out),
                "dataset": "openlanev2",
                "dataroot": str(root),
                "openlanev2": str(root),
                "stages": ["lift", "topo"],
                "topo": {"encoder": "none"},
                "progress": False,
            },
        ),
        log=lambda m: None,
    )
    rows = {r["frame_token"]: r for r in read_table(out).to_pylist()}
    topo = {r["frame_token"]: r for f in sorted((out / "topology").glob("*.parquet")) for r in pq.read_table(f).to_pylist()}
    want = {f["token"]: "ok" if f["annotated"] else "no_annotation" for f in frames}
    assert {t: r["status"] for t, r in rows.items()} == want == {t: r["status"] for t, r in topo.items()}
    for f in frames:
        if f["annotated"]:
            row = rows[f["token"]]
            assert sorted(t["te_id"] for t in row["tes"]) == sorted(t["id"] for t in f["info"]["annotation"]["traffic_element"])
            assert all(t["depth_source"] == "mono" for t in row["tes"]) and not row["unlifted"]


def test_subset_pipeline_key_and_flag(tmp_path):
    from te_label.foundation.errors import ConfigError
    from te_label.pipeline import load_config
    from te_label.pipeline.sources import open_sources

    root = tmp_path / "olv2"
    olv2_fixture.build(root, "A", images=False)
    olv2_fixture.build(root, "B", images=False)
    base = {
        "out": str(tmp_path / "o"),
        "dataset": "openlanev2",
        "dataroot": str(root),
        "openlanev2": str(root),
        "progress": False,
    }
    adapter, _, _ = open_sources(load_config(None, {**base, "subset": "B"}))
    assert {k.scene for k in adapter.frame_keys()} == {"01007", "11004", "21003"}
    plain = load_config(None, base)
    assert load_config(None, {**base, "subset": "A"}).config_hash() != plain.config_hash()
    assert "subset" not in plain.hashed_dict()  # runs made before the key keep their hash
    with pytest.raises(ConfigError, match="subset selects OpenLane-V2 subset A or B"):
        load_config(None, {**base, "subset": "C"})
    with pytest.raises(ConfigError, match="dataset nuscenes"):
        load_config(None, {**base, "dataset": "nuscenes", "subset": "A"})
    proc = run_cli(
        "run", "--dataset", "openlanev2", "--dataroot", root, "--openlanev2", root, "--subset", "Z", "--out", tmp_path / "o2"
    )
    assert proc.returncode == 2 and "subset selects OpenLane-V2" in proc.stderr  # a configuration error


def _devkit_project(points_ego, intrinsic, extrinsic):
    """openlanev2/centerline/visualization/pv.py l.43-57 (_project), written out: the camera-frame points are
    pinv(extrinsic.rotation) @ (p - extrinsic.translation) (extrinsic: camera -> ego), those with z > 0 are kept
    and go through intrinsic.K, divided by their last row. Returns the pixels and the kept mask."""
    cam = np.linalg.pinv(np.array(extrinsic["rotation"])) @ (points_ego.T - np.array(extrinsic["translation"]).reshape(3, -1))
    kept = cam[2] > 0
    img = np.array(intrinsic["K"]) @ cam[:, kept]
    return (img / img[-1:])[:2].T, kept


def test_lanes_land_where_the_devkit_draws_them(layout):
    """Golden: every camera of both subsets puts the lane centerlines (ego frame) on the pixels the devkit's
    perspective-view drawing computes; a camera -> ego extrinsic read the other way round fails it."""
    subset, root, frames = layout
    cams = olv2_fixture.A_CAMERAS if subset == "A" else olv2_fixture.B_CAMERAS
    adapter = OpenLaneV2Adapter(root, cameras=("CAM_FRONT",) + cams[1:])
    f = next(f for f in frames if f["annotated"])
    key = next(k for k in adapter.frame_keys() if k.frame_token == f["token"])
    frame = adapter.load_frame(key)
    points = np.array([p for lane in f["info"]["annotation"]["lane_centerline"] for p in lane["points"]], dtype=float)
    seen = 0
    for view, cam in zip(frame.cameras, cams):
        sensor = f["info"]["sensor"][cam]
        expected, kept = _devkit_project(points, sensor["intrinsic"], sensor["extrinsic"])
        points_cam = view.camera.ego_SE3_cam.inverse().transform_points(points).reshape(-1, 3)
        assert np.array_equal(points_cam[:, 2] > 0, kept), cam
        uv, _ = view.camera.project_cam(points_cam[kept])
        ahead = points_cam[kept, 2] > 0.1  # not the points in the camera's plane (z ~ 1e-16: pixels ~ 1e19)
        np.testing.assert_allclose(uv[ahead], expected[ahead], atol=1e-6, err_msg=cam)
        seen += int(ahead.sum())
    assert seen >= len(points)  # the front cameras see the lanes ahead
