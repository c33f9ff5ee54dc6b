"""nuScenes golden test: a LiDAR point lands on the pixel the nuScenes devkit gives (runs without real data).

The dataroot is written by hand the way the devkit's tables are (v1.0-*/<table>.json lists; quaternions
w, x, y, z; calibrated_sensor = sensor -> ego; ego_pose = ego -> global at that sample_data's
timestamp; LIDAR_TOP .pcd.bin = float32 records of 5), with a LiDAR and a camera that see the world at
different times (35 ms apart; the ego moved 0.9 m and turned 0.6 deg between them, a fast car in a
bend: more than the usual offsets, so a pose taken at the wrong time shows).

The expected pixels follow the devkit's NuScenesExplorer.map_pointcloud_to_image step by step
(``nuscenes_devkit.py``, which quotes its lines), independently of te-label's SE3. The devkit's image
mask keeps points 1 px inside the border; te-label keeps the whole image, so only that border differs.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from nuscenes_devkit import lidar_point_of, map_pointcloud_to_image
from PIL import Image

from te_label.io.datasets.nuscenes import NuScenesAdapter
from te_label.stages.lift.project import project_to_camera

W, H = 1600, 900
K = [[1266.417, 0.0, 816.267], [0.0, 1266.417, 491.507], [0.0, 0.0, 1.0]]  # a nuScenes CAM_FRONT's, rounded


def _unit(q):
    q = np.asarray(q, dtype=np.float64)
    return (q / np.linalg.norm(q)).tolist()


def _yaw_quat(deg: float, tilt_deg: float = 0.0) -> list[float]:
    """w, x, y, z of a yaw about z, then a small roll about x (so that no axis is trivial)."""
    a, b = math.radians(deg) / 2, math.radians(tilt_deg) / 2
    yaw = np.array([math.cos(a), 0.0, 0.0, math.sin(a)])
    roll = np.array([math.cos(b), math.sin(b), 0.0, 0.0])
    w1, x1, y1, z1 = yaw
    w2, x2, y2, z2 = roll
    return _unit([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                  w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])  # fmt: skip


# a CAM_FRONT as nuScenes mounts it (z forward along the ego's x, x to the ego's right, y down), slightly
# pitched and yawed; a LIDAR_TOP turned ~90 deg (its x points to the ego's left, as nuScenes' does)
CAM_ROTATION = _unit([0.4998, -0.5031, 0.4998, -0.4972])
CAM_TRANSLATION = [1.70, 0.016, 1.51]
LIDAR_ROTATION = _yaw_quat(-89.6, 0.3)
LIDAR_TRANSLATION = [0.94, 0.0, 1.84]
POSE_LIDAR = {"rotation": _yaw_quat(37.0, 0.4), "translation": [411.3, 1180.9, 0.0], "timestamp": 1_532_402_927_647_951}
POSE_CAM = {"rotation": _yaw_quat(37.6, 0.4), "translation": [412.02, 1181.44, 0.02], "timestamp": 1_532_402_927_612_460}


CS_LIDAR = {"rotation": LIDAR_ROTATION, "translation": LIDAR_TRANSLATION}
CS_CAM = {"rotation": CAM_ROTATION, "translation": CAM_TRANSLATION, "camera_intrinsic": K}
CHAIN = (CS_LIDAR, POSE_LIDAR, POSE_CAM, CS_CAM)  # the records the devkit reads, in its order


def _write_dataroot(root: Path, points: np.ndarray) -> Path:
    """A one-keyframe nuScenes dataroot, laid out as the devkit reads it (v1.0-mini tables, samples/ files)."""
    tables = root / "v1.0-mini"
    tables.mkdir(parents=True)
    (root / "samples" / "CAM_FRONT").mkdir(parents=True)
    (root / "samples" / "LIDAR_TOP").mkdir(parents=True)
    cam_file = "samples/CAM_FRONT/n015-2018-07-24-11-22-45+0800__CAM_FRONT__1532402927612460.jpg"
    lidar_file = "samples/LIDAR_TOP/n015-2018-07-24-11-22-45+0800__LIDAR_TOP__1532402927647951.pcd.bin"
    Image.new("RGB", (W, H), (90, 90, 90)).save(root / cam_file, quality=90)
    ring = np.zeros((len(points), 1), dtype=np.float32)
    intensity = np.full((len(points), 1), 12.0, dtype=np.float32)
    np.hstack([points.astype(np.float32), intensity, ring]).tofile(root / lidar_file)
    t_cam, t_lidar = POSE_CAM["timestamp"], POSE_LIDAR["timestamp"]
    data = {
        "log": [{"token": "log0", "logfile": "n015-2018-07-24-11-22-45+0800", "vehicle": "n015",
                 "date_captured": "2018-07-24", "location": "singapore-onenorth"}],
        "scene": [{"token": "scene0", "log_token": "log0", "nbr_samples": 1, "first_sample_token": "s0",
                   "last_sample_token": "s0", "name": "scene-0061", "description": "golden"}],
        "sample": [{"token": "s0", "timestamp": t_lidar, "prev": "", "next": "", "scene_token": "scene0"}],
        "sensor": [{"token": "sen_cam", "channel": "CAM_FRONT", "modality": "camera"},
                   {"token": "sen_lidar", "channel": "LIDAR_TOP", "modality": "lidar"}],
        "calibrated_sensor": [
            {"token": "cs_cam", "sensor_token": "sen_cam", "translation": CAM_TRANSLATION,
             "rotation": CAM_ROTATION, "camera_intrinsic": K},
            {"token": "cs_lidar", "sensor_token": "sen_lidar", "translation": LIDAR_TRANSLATION,
             "rotation": LIDAR_ROTATION, "camera_intrinsic": []},
        ],
        "ego_pose": [{"token": "ep_cam", **POSE_CAM}, {"token": "ep_lidar", **POSE_LIDAR}],
        "sample_data": [
            {"token": "sd_cam", "sample_token": "s0", "ego_pose_token": "ep_cam", "calibrated_sensor_token": "cs_cam",
             "timestamp": t_cam, "fileformat": "jpg", "is_key_frame": True, "height": H, "width": W,
             "filename": cam_file, "prev": "", "next": ""},
            {"token": "sd_lidar", "sample_token": "s0", "ego_pose_token": "ep_lidar",
             "calibrated_sensor_token": "cs_lidar", "timestamp": t_lidar, "fileformat": "pcd", "is_key_frame": True,
             "height": 0, "width": 0, "filename": lidar_file, "prev": "", "next": ""},
        ],
    }  # fmt: skip
    for name, rows in data.items():
        (tables / f"{name}.json").write_text(json.dumps(rows, indent=0))
    return root


# camera-frame points with a known pixel: (x, y, z) = z * ((u - cx) / fx, (v - cy) / fy, 1)
KNOWN = [(816.267 + 126.6417, 491.507 - 63.32085, 20.0), (100.0, 80.0, 45.0), (1500.0, 700.0, 8.0)]


@pytest.fixture
def frame(tmp_path):
    fx, fy, cx, cy = K[0][0], K[1][1], K[0][2], K[1][2]
    known_cam = np.array([[(u - cx) / fx * z, (v - cy) / fy * z, z] for u, v, z in KNOWN])
    rng = np.random.default_rng(7)
    scattered = rng.uniform([-30, -30, -2], [30, 30, 6], size=(400, 3))  # LiDAR frame, all around the car
    near = lidar_point_of([0.1, 0.2, 0.8], *CHAIN)  # in front of the camera, closer than min_dist
    points = np.vstack([np.array([lidar_point_of(p, *CHAIN) for p in known_cam]), near[None], scattered])
    root = _write_dataroot(tmp_path / "nuscenes", points)
    adapter = NuScenesAdapter(root)
    (key,) = adapter.frame_keys()
    return adapter.load_frame(key), points.astype(np.float32)


def test_known_points_land_on_their_pixels(frame):
    f, points = frame
    assert f.key.frame_token == "s0" and f.key.scene == "scene-0061"
    proj = project_to_camera(f.lidar.load(), f.cam_SE3_lidar("CAM_FRONT"), f.camera("CAM_FRONT").camera)
    for i, (u, v, z) in enumerate(KNOWN):
        row = np.flatnonzero(proj.index == i)
        assert row.size == 1, f"point {i} not projected"
        np.testing.assert_allclose(proj.uv_px[row[0]], (u, v), atol=2e-3)  # float32 storage of the sweep
        assert proj.depth_m[row[0]] == pytest.approx(z, abs=1e-4)
    assert 3 not in proj.index  # 0.8 m in front of the camera: under the devkit's min_dist of 1 m


def test_every_point_as_the_devkit_maps_it(frame):
    f, points = frame
    view = f.camera("CAM_FRONT")
    proj = project_to_camera(f.lidar.load(), f.cam_SE3_lidar("CAM_FRONT"), view.camera, min_depth_m=1.0)
    d = map_pointcloud_to_image(points, *CHAIN, W, H, min_dist=1.0)
    uv, inside = d["uv"], d["kept"]
    border = d["front"] & ~inside & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    assert inside.sum() >= 20  # the scatter puts a fair share in front of the camera
    assert set(proj.index) - set(np.flatnonzero(border)) == set(np.flatnonzero(inside))
    order = np.argsort(proj.index)
    sel = np.isin(proj.index[order], np.flatnonzero(inside))
    np.testing.assert_allclose(proj.uv_px[order][sel], uv[inside], atol=1e-3)
    np.testing.assert_allclose(proj.depth_m[order][sel], d["depth"][inside], atol=1e-5)
    # the frames between: the camera's ego frame (at the image's time) and the camera frame itself
    ego_SE3_cam = view.camera.ego_SE3_cam
    np.testing.assert_allclose(ego_SE3_cam.transform_points(d["cam"][inside]).reshape(-1, 3), d["ego_cam"][inside], atol=1e-6)
    # one pose for both sensors (the LiDAR's for the camera too) is off by pixels: the adapter kept both
    naive = map_pointcloud_to_image(points, CS_LIDAR, POSE_LIDAR, POSE_LIDAR, CS_CAM, W, H)
    assert np.median(np.linalg.norm(naive["uv"][inside] - uv[inside], axis=1)) > 5.0
