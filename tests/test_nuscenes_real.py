"""The real nuScenes keyframe in ../shared/data: calibration chain, projection, and a full run."""

import json
import re

import numpy as np
import pyarrow.parquet as pq
import pytest
from conftest import run_cli

from te_label.io.datasets.nuscenes import NuScenesAdapter
from te_label.io.shards.reader import shard_files
from te_label.stages.lift import project_to_camera


@pytest.fixture(scope="module")
def frame(nuscenes_mini):
    adapter = NuScenesAdapter(nuscenes_mini)
    keys = adapter.frame_keys()
    assert [k.frame_token for k in keys] == ["ca9a282c9e77460f8360f564131a8af5"]
    return adapter.load_frame(keys[0])


def test_keyframe_metadata(frame):
    assert frame.key.scene == "scene-0061"
    assert frame.key.log == "n015-2018-07-24-11-22-45+0800"
    view = frame.camera("CAM_FRONT")
    assert view.timestamp_us == 1532402927612460 and frame.lidar.timestamp_us == 1532402927647951
    # camera and LiDAR fire at different times: two distinct ego poses
    assert not view.world_SE3_ego.allclose(frame.lidar.world_SE3_ego, atol=1e-3)


def test_lidar_to_cam_front_projection(frame):
    points = frame.lidar.load()
    assert points.shape == (34688, 5)
    proj = project_to_camera(points, frame.cam_SE3_lidar("CAM_FRONT"), frame.camera("CAM_FRONT").camera, min_depth_m=1.0)
    assert 2500 <= len(proj) <= 3600  # "about 3k of the ~35k points land in CAM_FRONT"
    assert proj.depth_m.min() > 1.0
    # Hand-checked on an 8x zoom of the image: point 9623 lands on the rear of the dark SUV ahead
    # (between its tail lights, ~33 m), point 6649 on the parked truck's side panel between the
    # "PUKKA" and "LOGISTICS" lettering (~10 m).
    for index, uv, z in ((9623, (1049.67, 504.66), 32.96), (6649, (303.47, 404.19), 10.04)):
        row = np.flatnonzero(proj.index == index)
        assert row.size == 1, f"point {index} not projected"
        np.testing.assert_allclose(proj.uv_px[row[0]], uv, atol=0.5)
        assert proj.depth_m[row[0]] == pytest.approx(z, abs=0.05)


def test_single_ego_pose_chain_would_be_wrong(frame):
    """Using the LiDAR-time ego pose for the camera too moves points by pixels: both poses matter."""
    points = frame.lidar.load()
    cam = frame.camera("CAM_FRONT").camera
    right = project_to_camera(points, frame.cam_SE3_lidar("CAM_FRONT"), cam)
    naive = project_to_camera(points, cam.ego_SE3_cam.inverse().compose(frame.lidar.ego_SE3_lidar), cam)
    common, ia, ib = np.intersect1d(right.index, naive.index, return_indices=True)
    shift = np.linalg.norm(right.uv_px[ia] - naive.uv_px[ib], axis=1)
    assert np.median(shift) > 1.0


def test_run_on_real_keyframe(nuscenes_mini, nuscenes_mini_olv2, tmp_path):
    out = tmp_path / "run"
    proc = run_cli(
        "run",
        "--pipeline",
        "pipelines/nuscenes.yaml",
        "--dataroot",
        nuscenes_mini,
        "--openlanev2",
        nuscenes_mini_olv2,
        "--out",
        out,
        "--no-progress",
        check=True,
    )
    assert re.search(r"^TEs +5\b", proc.stdout, re.M)
    rows = pq.read_table(shard_files(out)[0]).to_pylist()
    assert len(rows) == 1 and rows[0]["status"] == "ok"
    tes = rows[0]["tes"]
    info = json.loads(next(nuscenes_mini_olv2.rglob("info/*.json")).read_text())
    truth_boxes = {te["id"]: te["points"] for te in info["annotation"]["traffic_element"]}
    assert sorted(te["te_id"] for te in tes) == sorted(truth_boxes)
    adapter = NuScenesAdapter(nuscenes_mini)
    frame = adapter.load_frame(adapter.frame_keys()[0])
    cam = frame.camera("CAM_FRONT").camera
    for te in tes:
        assert te["class_name"] in ("red", "green") and te["kind"] == "traffic_light"
        x, y, z = te["center_ego_m"]
        assert 20 < x < 150, "in front of the car"
        assert 2.0 < z < 9.0, "at a plausible traffic-light height"
        (x1, y1), (x2, y2) = truth_boxes[te["te_id"]]
        # re-projects onto its box center, from each of the three frames
        p_cam = cam.ego_SE3_cam.inverse().transform_points(np.array(te["center_ego_m"]))
        uv, _ = cam.project_cam(p_cam)
        np.testing.assert_allclose(uv[0], [(x1 + x2) / 2, (y1 + y2) / 2], atol=1e-6)
        p_cam_l = frame.cam_SE3_lidar("CAM_FRONT").transform_points(np.array(te["center_lidar_m"]))
        np.testing.assert_allclose(p_cam_l, te["center_cam_m"], atol=1e-9)
        assert te["depth_m"] == pytest.approx(te["center_cam_m"][2])


def test_every_point_lands_where_the_devkit_maps_it(nuscenes_mini, frame):
    """The real keyframe's sweep, projected by te-label and by the devkit's steps on the raw tables
    (``nuscenes_devkit.map_pointcloud_to_image``): the same points, on the same pixels."""
    from nuscenes_devkit import map_pointcloud_to_image

    tables = {
        n: json.loads((nuscenes_mini / "v1.0-mini" / f"{n}.json").read_text())
        for n in ("sample_data", "calibrated_sensor", "ego_pose", "sensor")
    }
    by_token = {n: {r["token"]: r for r in rows} for n, rows in tables.items()}
    channel = {c["token"]: by_token["sensor"][c["sensor_token"]]["channel"] for c in tables["calibrated_sensor"]}
    sd = {
        channel[r["calibrated_sensor_token"]]: r
        for r in tables["sample_data"]
        if r["sample_token"] == frame.key.frame_token and r["is_key_frame"]
    }
    cam, lidar = sd["CAM_FRONT"], sd["LIDAR_TOP"]
    chain = (
        by_token["calibrated_sensor"][lidar["calibrated_sensor_token"]],
        by_token["ego_pose"][lidar["ego_pose_token"]],
        by_token["ego_pose"][cam["ego_pose_token"]],
        by_token["calibrated_sensor"][cam["calibrated_sensor_token"]],
    )
    points = frame.lidar.load()
    d = map_pointcloud_to_image(points, *chain, cam["width"], cam["height"], min_dist=1.0)
    proj = project_to_camera(points, frame.cam_SE3_lidar("CAM_FRONT"), frame.camera("CAM_FRONT").camera, min_depth_m=1.0)
    kept = np.flatnonzero(d["kept"])
    assert 2500 <= len(kept) <= 3600
    # te-label keeps the devkit's 1 px border as well; otherwise the same points
    assert set(kept) <= set(proj.index) and len(set(proj.index) - set(kept)) <= 0.02 * len(kept)
    order = np.argsort(proj.index)
    sel = np.isin(proj.index[order], kept)
    np.testing.assert_allclose(proj.uv_px[order][sel], d["uv"][kept], atol=1e-3)
    np.testing.assert_allclose(proj.depth_m[order][sel], d["depth"][kept], atol=1e-4)
