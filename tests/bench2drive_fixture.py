"""A tiny Bench2Drive route in the real file layout, written by the tests.

``write_route(root)`` writes ``root/<ROUTE>/anno/0000{0,1}.json.gz``, ``camera/rgb_front/*.jpg``
(1600x900) and ``lidar/*.laz`` (laspy + lazrs). Everything is in CARLA's left-handed frames
(x forward, y right, z up), built from locations and rotations with CARLA's transform matrix,
so the adapter's conversion is what is tested.

The ego stands at CARLA world (100, 50, 0) with yaw 90 degrees (frame 0), 2 m further along its
heading in frame 1. CAM_FRONT is mounted 0.8 m ahead and 1.6 m above the ego origin, 1600x900,
fov 70 degrees. Lights and a sign, given in the frame-0 ego frame (CARLA, metres):

- ``101`` red (state 0), affects the ego, at (20, 3, 5), facing the ego: the golden light;
- ``102`` green (state 2) at (40, -6, 5), facing the ego;
- ``103`` yellow (state 1) at (30, 8, 5), facing away (its trigger volume lies beyond it);
- ``104`` unknown (state 4) at (-10, 2, 5), behind the ego;
- ``201`` a stop sign (``traffic.stop``) at (15, 5, 2).

LiDAR: returns on the front face of 101 and 102 (ego frame, CARLA axes) and a ground patch.
"""

from __future__ import annotations

import gzip
import json
import math
from pathlib import Path

import numpy as np
from PIL import Image

ROUTE = "TrafficLight_Town03_Route1_Weather0"
IMAGE_W, IMAGE_H, FOV_DEG = 1600, 900, 70.0
CAM_MOUNT = (0.8, 0.0, 1.6)
EGO_LOCATION = np.array([100.0, 50.0, 0.0])
EGO_YAW_DEG = 90.0
LIGHT_HALF_SIZE = [0.2, 0.2, 0.5]
LIGHTS = {  # id: (ego-frame location at frame 0, state, affects_ego, facing the ego)
    "101": ((20.0, 3.0, 5.0), 0, True, True),
    "102": ((40.0, -6.0, 5.0), 2, False, True),
    "103": ((30.0, 8.0, 5.0), 1, False, False),
    "104": ((-10.0, 2.0, 5.0), 4, False, True),
}
SIGN = ("201", (15.0, 5.0, 2.0))

# frame 0 golden pixel of light 101, by hand: f = 800 / tan(35 deg); the light is 19.2 m ahead of
# the camera, 3 m right, 3.4 m up: u = 800 + f * 3 / 19.2, v = 450 - f * 3.4 / 19.2
GOLDEN_PIXEL_101 = (978.5185008, 247.6790324)


def carla_matrix(location, rotation_pyr_deg) -> np.ndarray:
    """CARLA's transform matrix (left-handed): rotation [pitch, roll, yaw] degrees, then location."""
    pitch, roll, yaw = (math.radians(v) for v in rotation_pyr_deg)
    cy, sy, cp, sp, cr, sr = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch), math.cos(roll), math.sin(roll)
    m = np.eye(4)
    m[:3, :3] = [
        [cp * cy, cy * sp * sr - sy * cr, -cy * sp * cr - sy * sr],
        [cp * sy, sy * sp * sr + cy * cr, -sy * sp * cr + cy * sr],
        [sp, -cp * sr, cp * cr],
    ]
    m[:3, 3] = location
    return m


def intrinsic() -> list:
    f = IMAGE_W / (2.0 * math.tan(math.radians(FOV_DEG / 2)))
    return [[f, 0.0, IMAGE_W / 2], [0.0, f, IMAGE_H / 2], [0.0, 0.0, 1.0]]


def _frame(index: int) -> dict:
    world_T_ego0 = carla_matrix(EGO_LOCATION, [0.0, 0.0, EGO_YAW_DEG])
    forward = world_T_ego0[:3, 0]
    world_T_ego = carla_matrix(EGO_LOCATION + 2.0 * index * forward, [0.0, 0.0, EGO_YAW_DEG])
    cam2ego = carla_matrix(CAM_MOUNT, [0.0, 0.0, 0.0])
    world2cam = np.linalg.inv(world_T_ego @ cam2ego)
    lidar2ego = carla_matrix([-0.39, 0.0, 1.84], [0.0, 0.0, 0.0])

    def world(p_ego0):
        return (world_T_ego0 @ np.array([*p_ego0, 1.0]))[:3]

    boxes = [
        {
            "class": "ego_vehicle",
            "id": "1",
            "type_id": "vehicle.lincoln.mkz_2020",
            "location": list(world_T_ego[:3, 3]),
            "rotation": [0.0, 0.0, EGO_YAW_DEG],
            "center": list(world_T_ego[:3, 3] + [0, 0, 0.7]),
            "extent": [2.4, 1.0, 0.75],
            "world2ego": np.linalg.inv(world_T_ego).tolist(),
            "road_id": 12,
            "section_id": 0,
            "lane_id": -1,
        }
    ]
    for te_id, (p, state, affects, facing) in LIGHTS.items():
        loc = world(p)
        trig_ego0 = (p[0] - 12.0, p[1], 0.0) if facing else (p[0] + 12.0, p[1], 0.0)
        boxes.append(
            {
                "class": "traffic_light",
                "id": te_id,
                "type_id": "traffic.traffic_light",
                "location": list(loc),
                "rotation": [0.0, 0.0, EGO_YAW_DEG + 180.0],
                "center": list(loc),
                "extent": LIGHT_HALF_SIZE,
                "state": state,
                "affects_ego": affects,
                "distance": float(np.linalg.norm(p[:2])),
                "trigger_volume_location": list(world(trig_ego0)),
                "trigger_volume_rotation": [0.0, 0.0, EGO_YAW_DEG],
                "trigger_volume_extent": [2.0, 1.5, 2.0],
                "road_id": 12,
                "lane_id": -1,
                "section_id": 0,
            }
        )
    sid, sp = SIGN
    boxes.append(
        {
            "class": "traffic_sign",
            "id": sid,
            "type_id": "traffic.stop",
            "location": list(world(sp)),
            "rotation": [0.0, 0.0, EGO_YAW_DEG + 180.0],
            "center": list(world(sp)),
            "extent": [0.05, 0.4, 0.4],
            "affects_ego": True,
            "trigger_volume_location": list(world((sp[0] - 5, sp[1], 0.0))),
            "road_id": 12,
            "lane_id": -1,
        }
    )
    return {
        "x": float(world_T_ego[0, 3]),
        "y": float(world_T_ego[1, 3]),
        "theta": math.radians(EGO_YAW_DEG),
        "speed": 4.0,
        "bounding_boxes": boxes,
        "sensors": {
            "CAM_FRONT": {
                "location": list((world_T_ego @ cam2ego)[:3, 3]),
                "rotation": [0.0, 0.0, EGO_YAW_DEG],
                "intrinsic": intrinsic(),
                "world2cam": world2cam.tolist(),
                "cam2ego": cam2ego.tolist(),
                "fov": FOV_DEG,
                "image_size_x": IMAGE_W,
                "image_size_y": IMAGE_H,
            },
            "LIDAR_TOP": {
                "location": list((world_T_ego @ lidar2ego)[:3, 3]),
                "rotation": [0.0, 0.0, EGO_YAW_DEG],
                "world2lidar": np.linalg.inv(world_T_ego @ lidar2ego).tolist(),
                "lidar2ego": lidar2ego.tolist(),
            },
        },
    }


def _lidar_points(index: int) -> np.ndarray:
    """Ego-frame (CARLA axes) returns of frame ``index``: the faces of 101 and 102, and ground."""
    shift = 2.0 * index  # the ego moved forward
    pts = []
    for te_id in ("101", "102"):
        (x, y, z), *_ = LIGHTS[te_id]
        ys, zs = np.meshgrid(np.linspace(y - 0.15, y + 0.15, 4), np.linspace(z - 0.4, z + 0.4, 6))
        pts.append(np.stack([np.full(ys.size, x - shift - LIGHT_HALF_SIZE[0]), ys.ravel(), zs.ravel()], axis=1))
    gx, gy = np.meshgrid(np.linspace(3, 30, 28), np.linspace(-6, 6, 13))
    pts.append(np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1))
    return np.concatenate(pts)


def write_laz(path: Path, points: np.ndarray) -> None:
    import laspy

    header = laspy.LasHeader(point_format=0)
    header.offsets = np.min(points, axis=0)
    header.scales = np.array([0.001, 0.001, 0.001])
    path.parent.mkdir(parents=True, exist_ok=True)
    with laspy.open(str(path), mode="w", header=header) as writer:
        rec = laspy.ScaleAwarePointRecord.zeros(points.shape[0], header=header)
        rec.x, rec.y, rec.z = points[:, 0], points[:, 1], points[:, 2]
        writer.write_points(rec)


def write_route(root: Path, frames: int = 2) -> Path:
    route = Path(root) / ROUTE
    for i in range(frames):
        anno = route / "anno" / f"{i:05d}.json.gz"
        anno.parent.mkdir(parents=True, exist_ok=True)
        with gzip.open(anno, "wt", encoding="utf-8") as fh:
            json.dump(_frame(i), fh, indent=4)
        img = route / "camera" / "rgb_front" / f"{i:05d}.jpg"
        img.parent.mkdir(parents=True, exist_ok=True)
        Image.new("RGB", (IMAGE_W, IMAGE_H), (90, 100, 110)).save(img, quality=60)
        write_laz(route / "lidar" / f"{i:05d}.laz", _lidar_points(i))
    return route
