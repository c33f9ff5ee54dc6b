"""Bench2Drive adapter: CARLA's left-handed frames converted, a known light on its pixel, states mapped,
route keys and paths relative to the dataroot, every head of a light."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
from bench2drive_fixture import GOLDEN_PIXEL_101, ROUTE, write_map, write_route
from conftest import need, run_cli

from te_label.foundation.errors import DatasetError, FrameError
from te_label.foundation.records import te_class
from te_label.io.datasets import open_adapter
from te_label.io.datasets.bench2drive import (
    LIGHT_STATE_CLASS,
    Bench2DriveAdapter,
    Bench2DriveBoxes,
    light_state,
    project_native,
)


@pytest.fixture(scope="module")
def b2d_root(tmp_path_factory):
    need("laspy", extra="pointcloud")  # the route's LiDAR is .laz
    root = tmp_path_factory.mktemp("b2d") / "v1_parent"
    write_route(root / "v1")
    write_map(root)
    return root


@pytest.fixture(scope="module")
def frames(b2d_root):
    adapter = open_adapter("bench2drive", str(b2d_root))
    return adapter, [adapter.load_frame(k) for k in adapter.frame_keys()]


def test_keys_layout_and_time(frames):
    adapter, fs = frames
    keys = adapter.frame_keys()
    # keyed by the route's path relative to the dataroot; recorded paths relative to the dataroot
    assert [k.frame_token for k in keys] == [f"v1/{ROUTE}/0000{i}" for i in range(3)]
    assert [k.timestamp_us for k in keys] == [0, 100_000, 200_000] and {k.scene for k in keys} == {f"v1/{ROUTE}"}
    f0 = fs[0]
    assert f0.cameras[0].image_relpath == f"v1/{ROUTE}/camera/rgb_front/00000.jpg" and f0.cameras[0].image_path.is_file()
    assert (adapter.dataroot / f0.cameras[0].image_relpath) == f0.cameras[0].image_path
    assert f0.lidar is not None and f0.lidar.relpath == f"v1/{ROUTE}/lidar/00000.laz"
    assert (adapter.dataroot / f0.lidar.relpath).is_file()
    assert f0.metadata["bench2drive.town"] == "Town03" and f0.metadata["bench2drive.ego_lane_id"] == "12:0:-1"


def test_golden_light_projects_onto_its_pixel(frames):
    _, fs = frames
    f0 = fs[0]
    te = {t.te_id: t for t in f0.metadata["bench2drive.traffic_elements"]}["101.0"]
    # CARLA ego (20 ahead, 3 right, 5 up) is (20, -3, 5) in the right-handed ego frame (y left)
    np.testing.assert_allclose(te.center_ego_m, (20.0, -3.0, 5.0), atol=1e-9)
    view = f0.camera("CAM_FRONT")
    p_cam = view.camera.ego_SE3_cam.inverse().transform_points(
        view.world_SE3_ego.inverse().transform_points(np.array(te.center_world_m))
    )
    np.testing.assert_allclose(p_cam, (3.0, -3.4, 19.2), atol=1e-9)  # OpenCV: right, down, forward
    uv, _ = view.camera.project_cam(p_cam[None, :])
    np.testing.assert_allclose(uv[0], GOLDEN_PIXEL_101, atol=1e-3)
    # Bench2Drive's own recipe on the raw record: world2cam, then axes [y, -z, x], then K
    anno = json.load(__import__("gzip").open(f0.metadata["bench2drive.anno_path"], "rt"))
    raw = next(b for b in anno["bounding_boxes"] if b["id"] == "101")  # the anno's own box is head 0
    s = anno["sensors"]["CAM_FRONT"]
    ue = (np.array(s["world2cam"]) @ np.array([*raw["location"], 1.0]))[:3]
    cv = np.array([ue[1], -ue[2], ue[0]])
    uv_ref = (np.array(s["intrinsic"]) @ cv)[:2] / cv[2]
    np.testing.assert_allclose(uv_ref, GOLDEN_PIXEL_101, atol=1e-3)
    # the projected box is centred there (the 3D box is symmetric about its centre, seen head-on)
    box = {p.te.te_id: p.box for p in project_native(f0)}["101.0"]
    assert abs(0.5 * (box.y_min_px + box.y_max_px) - GOLDEN_PIXEL_101[1]) < 1.5
    assert box.x_min_px < GOLDEN_PIXEL_101[0] < box.x_max_px and box.height_px > 40


def test_light_states_map_to_the_13_classes(frames):
    assert [light_state(v) for v in (0, 1, 2, 3, 4)] == ["red", "yellow", "green", "off", "unknown"]
    assert [light_state(v) for v in ("Red", "TrafficLightState.Green", "YELLOW", "Off")] == ["red", "green", "yellow", "off"]
    with pytest.raises(ValueError):
        light_state(7)
    assert {s: te_class(c).name for s, c in LIGHT_STATE_CLASS.items()} == {
        "red": "red",
        "yellow": "yellow",
        "green": "green",
        "off": "unknown",
        "unknown": "unknown",
    }
    _, fs = frames
    tes = {t.te_id: t for t in fs[0].metadata["bench2drive.traffic_elements"]}
    assert {k: tes[k].class_id for k in ("101.0", "101.1", "106", "102", "103", "104")} == {
        "101.0": 1,
        "101.1": 1,
        "106": 1,
        "102": 2,
        "103": 3,
        "104": 0,
    }
    assert all(t.kind == "traffic_light" for k, t in tes.items() if k != "201")
    stop = tes["201"]
    assert stop.kind == "road_sign" and stop.class_id is None and fs[0].metadata["bench2drive.unmapped_signs"] == ("201",)
    assert tes["101.0"].affects_ego and not tes["102"].affects_ego


def test_projection_keeps_visible_lights_facing_the_camera(frames):
    _, fs = frames
    for f in fs:
        dropped = {}
        got = {p.te.te_id for p in project_native(f, dropped=dropped)}
        # 106 is hidden by the truck, 102 seen from behind, 103 edge-on, 104 behind; the stop sign has no class
        assert got == {"101.0", "101.1"}
        assert dropped == {"occluded": 1, "facing_away": 2, "behind_or_far": 1}
    dets = Bench2DriveBoxes().boxes_for(fs[0])
    assert {(d.te_id, d.class_id) for d in dets} == {("101.0", 1), ("101.1", 1)}


def test_every_head_of_a_light_is_an_element_sharing_state_and_id(frames):
    _, fs = frames
    tes = {t.te_id: t for t in fs[0].metadata["bench2drive.traffic_elements"]}
    h0, h1 = tes["101.0"], tes["101.1"]
    assert (h0.actor_id, h0.head_index, h0.num_heads) == ("101", 0, 2) and (h1.actor_id, h1.head_index) == ("101", 1)
    assert h0.state == h1.state == "red" and h0.class_id == h1.class_id == 1 and h0.affects_ego and h1.affects_ego
    np.testing.assert_allclose(h1.center_ego_m, (19.5, 1.0, 6.0), atol=1e-9)  # CARLA y -1 (left) -> +1
    boxes = {p.te.te_id: p.box for p in project_native(fs[0])}
    # two separate boxes: the mast-arm head is left of and above the pole head
    assert boxes["101.1"].x_max_px < boxes["101.0"].x_min_px and boxes["101.1"].y_max_px < boxes["101.0"].y_min_px
    assert tes["106"].te_id == tes["106"].actor_id and tes["106"].num_heads == 1  # one box: the actor's id as it is


def test_lidar_is_read_and_mirrored_into_the_ego_frame(frames):
    _, fs = frames
    pts = fs[0].lidar.load()
    face = pts[(np.abs(pts[:, 0] - 19.8) < 0.01)]
    assert len(face) == 24
    np.testing.assert_allclose(face[:, 1].mean(), -3.0, atol=1e-3)  # CARLA y = +3 (right) -> -3 (y left)
    np.testing.assert_allclose(np.median(face[:, 2]), 5.0, atol=1e-3)
    # LiDAR reaches the camera through ego(t) -> world -> ego(camera) -> camera and lands on the light
    cam = fs[0].camera("CAM_FRONT").camera
    uv, z = cam.project_cam(fs[0].cam_SE3_lidar("CAM_FRONT").transform_points(face))
    f = cam.fx_px  # the face is 19.0 m from the camera (0.2 m before the light's centre)
    np.testing.assert_allclose(uv.mean(axis=0), (800 + f * 3 / 19.0, 450 - f * 3.4 / 19.0), atol=1e-3)
    assert np.allclose(z, 19.0, atol=1e-3)


def test_bad_input_names_the_file(b2d_root, tmp_path):
    with pytest.raises(DatasetError, match="no <route>/anno"):
        Bench2DriveAdapter(tmp_path)
    import shutil

    root = tmp_path / "copy"
    shutil.copytree(b2d_root, root)
    anno = root / "v1" / ROUTE / "anno" / "00001.json.gz"
    anno.write_bytes(b"\x1f\x8b not gzip")
    adapter = Bench2DriveAdapter(root)
    with pytest.raises(FrameError, match="cannot be read") as exc:
        adapter.load_frame(adapter.frame_keys()[1])
    assert str(anno) in str(exc.value) and f"v1/{ROUTE}/00001" in str(exc.value)


def test_native_boxes_lift_and_evaluate_against_native_truth(b2d_root, tmp_path):
    boxes = tmp_path / "native"
    proc = run_cli("bench2drive-boxes", b2d_root, "--out", boxes, check=True)
    assert "3 frame(s), 6 box(es)" in proc.stdout
    assert "dropped: 3 behind_or_far, 6 facing_away, 0 outside_image, 3 occluded" in proc.stdout
    assert "heads: 12 light(s) with the anno's one box" in proc.stdout and "3 with light_boxes" in proc.stdout
    truth = pq.read_table(boxes / "truth.parquet").to_pylist()
    t0 = next(t for t in truth if t["te_id"] == "101.0" and t["frame_token"].endswith("00000"))
    np.testing.assert_allclose(t0["center_ego_m"], (20.0, -3.0, 5.0), atol=1e-9)
    assert t0["depth_m"] == pytest.approx(19.2) and t0["state"] == "red" and t0["affects_ego"]
    assert t0["actor_id"] == "101" and t0["head_index"] == 0 and t0["visible_fraction"] == 1.0 and t0["facing_source"] == "hd_map"
    assert t0["facing_angle_deg"] == pytest.approx(np.degrees(np.arctan2(3.0, 19.2)), abs=0.5)

    from te_label.consumers.evaluation.lift3d import evaluate
    from te_label.io.shards.reader import read_table
    from te_label.pipeline import load_config
    from te_label.runs.job import run_job

    out = tmp_path / "run"
    cfg = load_config(
        None,
        {
            "out": str(out),
            "dataset": "bench2drive",
            "dataroot": str(b2d_root),
            "boxes": str(boxes / "boxes.jsonl"),
            "stages": ["lift", "topo"],
            "progress": False,
        },
    )
    run_job(cfg, log=lambda m: None)
    rows = read_table(out).to_pylist()
    assert [r["num_tes"] for r in rows] == [2, 2, 2]
    te = {t["te_id"]: t for t in rows[0]["tes"]}
    assert te["101.0"]["depth_source"] == "lidar" and te["101.0"]["num_lidar_points"] >= 20
    assert te["101.1"]["num_lidar_points"] >= 20  # the mast-arm head is labelled too, its LiDAR face inside its box
    assert rows[0]["lidar_path"] == f"v1/{ROUTE}/lidar/00000.laz"
    report = evaluate(out, boxes / "truth.parquet")
    assert report["matched"] == 6 and report["unmatched_predictions"] == 0
    assert report["by_depth_source"]["lidar"]["median_error_m"] < 0.35  # the face is 0.2 m before the box centre
    topo = sorted(pq.read_table(next((out / "topology").glob("*.parquet"))).to_pylist(), key=lambda r: r["frame_token"])
    # the HD map: the ego's approach lane, its two successors (straight, left), the lights at its stop line,
    # in all three frames (the ego moves, then waits at the red light with affects_ego no longer set)
    sentence = (
        "There are a red traffic_light, a red traffic_light, a red traffic_light ahead controlling the current ego-lane, "
        "which connects 2 straight and left centerline."
    )
    assert [r["sentence"] for r in topo] == [sentence] * 3
    for r in topo:
        assert r["ego_lane_id"] == "12:-1" and r["governing_te_ids"] == ["101.0", "101.1", "106"] and r["lane_graph_known"]
        assert r["source"] == "bench2drive" and r["embedding_dim"] == 384 and r["governing_source"] == "annotation"
        lifted = {g["te_id"]: g["lifted"] for g in r["governing"]}
        assert lifted == {"101.0": True, "101.1": True, "106": False}  # 106 is hidden: it governs, it is not labelled
        assert {(e["from_lane_id"], e["to_lane_id"]) for e in r["lclc"]} >= {("12:-1", "100:-1"), ("12:-1", "102:-1")}
