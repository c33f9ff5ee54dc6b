"""A tiny Bench2Drive route and its town's HD map in the real file layouts, written by the tests.

``write_route(root)`` writes, as Bench2Drive ``tools/data_collect.py`` does (``save``):
``root/<ROUTE>/anno/%05d.json.gz`` (gzip JSON, ``indent=4``), ``camera/rgb_front/%05d.jpg``
(1600x900), ``camera/depth_front/%05d.png`` (planar depth: the CARLA depth camera's BGR code
decoded by ``convert_depth`` to float16 metres, then ``cv2.imwrite``: 8-bit, saturating at 255) and
``lidar/%05d.laz`` (laspy + lazrs, points in the ego frame). ``write_map(root)`` writes
``root/maps/Town03_HD_map.npz`` as ``tools/gen_hdmap.py`` does (``np.savez_compressed(arr=...)``
of ``np.array(list(lane_marking_dict.items()), dtype=object)``). Everything is in CARLA's
left-handed frames (x forward, y right, z up), built with CARLA's transform matrix, so the
adapter's conversion is what is tested.

The ego stands at CARLA world (100, 50, 0) with yaw 90 degrees (frame 0), 2 m further along its
heading in frame 1, and waits there in frame 2 (speed 0; upstream then no longer sets
``affects_ego`` on its light). CAM_FRONT is mounted 0.8 m ahead and 1.6 m above the ego origin,
1600x900, fov 70 degrees. All positions below are in the frame-0 ego frame (CARLA axes, metres).

Map (``LANES``): the ego's approach ``12:-1`` (y = 0) and ``12:-2`` (y = 3.5) run +x to the stop
line at x = 18, where a junction begins: ``100:-1`` straight on to ``13:-1``, ``102:-1`` a left
turn, ``101:-1`` (from ``12:-2``) a right turn. Oncoming: ``13:1`` (y = -3.5) runs -x to x = 38,
``103:1`` across the junction, ``12:1`` on. A cross road ``20:-1`` (x = 28) runs +y to its stop
line at y = -8, then ``104:-1`` crosses the junction.

Lights and a sign:

- ``101`` red, two heads (``light_boxes``): head 0 at (20, 3, 5) (the anno's own box, the golden
  light) and head 1 on the mast arm at (19.5, -1, 6); trigger volume on ``12:-1``: it governs the
  ego's approach (``affects_ego`` in frames 0 and 1 only);
- ``106`` red at (40, 2, 5), the far-side light of the same approach, hidden behind a truck
  (a plane at x = 14, y 0.2..1.2, z 1..3.2 in the depth images);
- ``102`` green at (50, -6, 5) governing the oncoming ``13:1``: seen from behind (about 173
  degrees), though its head -> trigger-volume proxy points at the ego;
- ``103`` yellow at (30, 8, 5) governing the cross road ``20:-1``: edge-on (about 75 degrees);
- ``104`` unknown at (-10, 2, 5), behind the ego;
- ``201`` a stop sign (``traffic.stop``) at (15, 5, 2).

LiDAR: returns on the front faces of both heads of 101 and a ground patch.
"""

from __future__ import annotations

import gzip
import json
import math
from pathlib import Path

import numpy as np
from PIL import Image

ROUTE = "TrafficLight_Town03_Route1_Weather0"
TOWN = "Town03"
IMAGE_W, IMAGE_H, FOV_DEG = 1600, 900, 70.0
CAM_MOUNT = (0.8, 0.0, 1.6)
EGO_LOCATION = np.array([100.0, 50.0, 0.0])
EGO_YAW_DEG = 90.0
EGO_X = (0.0, 2.0, 2.0)  # per frame, along the heading
EGO_SPEED = (4.0, 4.0, 0.0)
LIGHT_HALF_SIZE = [0.2, 0.2, 0.5]
# id: (heads (ego-frame-0 locations; the first is the anno's own box), state, affects_ego per frame, trigger volume location)
LIGHTS = {
    "101": ([(20.0, 3.0, 5.0), (19.5, -1.0, 6.0)], 0, (True, True, False), (12.0, 0.5, 0.0)),
    "106": ([(40.0, 2.0, 5.0)], 0, (False, False, False), (10.0, 1.0, 0.0)),
    "102": ([(50.0, -6.0, 5.0)], 2, (False, False, False), (45.0, -3.5, 0.0)),
    "103": ([(30.0, 8.0, 5.0)], 1, (False, False, False), (28.0, -14.0, 0.0)),
    "104": ([(-10.0, 2.0, 5.0)], 4, (False, False, False), (-4.0, -3.5, 0.0)),
}
SIGN = ("201", (15.0, 5.0, 2.0))
TRUCK = {"x": 14.0, "y": (0.2, 1.2), "z": (1.0, 3.2)}  # a plane facing the ego, hiding 106

# frame 0 golden pixel of light 101 head 0, by hand: f = 800 / tan(35 deg); the head is 19.2 m ahead of
# the camera, 3 m right, 3.4 m up: u = 800 + f * 3 / 19.2, v = 450 - f * 3.4 / 19.2
GOLDEN_PIXEL_101 = (978.5185008, 247.6790324)


def _line(a, b, step=0.05):
    a, b = np.asarray(a, float), np.asarray(b, float)
    n = int(round(np.linalg.norm(b - a) / step))
    return [tuple(a + (b - a) * t) for t in np.linspace(0.0, 1.0, n + 1)]


def _arc(center, radius, t0_deg, t1_deg, step=0.05):
    n = int(round(abs(math.radians(t1_deg - t0_deg)) * radius / step))
    return [
        (center[0] + radius * math.cos(t), center[1] + radius * math.sin(t))
        for t in np.radians(np.linspace(t0_deg, t1_deg, n + 1))
    ]


# (road, lane): (xy points in driving order, is_junction, Topology)
LANES = {
    (12, -1): (_line((-30, 0), (18, 0)), False, [(100, -1), (102, -1)]),
    (12, -2): (_line((-30, 3.5), (18, 3.5)), False, [(101, -1)]),
    (12, 1): (_line((18, -3.5), (-30, -3.5)), False, [None]),
    (100, -1): (_line((18, 0), (38, 0)), True, [(13, -1)]),
    (101, -1): (_arc((18, 15.5), 12.0, -90, 0), True, [(30, -1)]),  # road 30 is not in the map
    (102, -1): (_arc((18, -10), 10.0, 90, 0), True, []),
    (13, -1): (_line((38, 0), (90, 0)), False, []),
    (13, 1): (_line((90, -3.5), (38, -3.5)), False, [(103, 1)]),
    (103, 1): (_line((38, -3.5), (18, -3.5)), True, [(12, 1)]),
    (20, -1): (_line((28, -40), (28, -8)), False, [(104, -1)]),
    (104, -1): (_line((28, -8), (28, 8)), True, []),
}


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


WORLD_T_EGO0 = carla_matrix(EGO_LOCATION, [0.0, 0.0, EGO_YAW_DEG])


def world(p_ego0) -> np.ndarray:
    """A frame-0 ego-frame point (CARLA axes) in the CARLA world."""
    p = list(p_ego0) + [0.0] * (3 - len(p_ego0))
    return (WORLD_T_EGO0 @ np.array([*p, 1.0]))[:3]


def intrinsic() -> list:
    f = IMAGE_W / (2.0 * math.tan(math.radians(FOV_DEG / 2)))
    return [[f, 0.0, IMAGE_W / 2], [0.0, f, IMAGE_H / 2], [0.0, 0.0, 1.0]]


def _poses(index: int):
    forward = WORLD_T_EGO0[:3, 0]
    world_T_ego = carla_matrix(EGO_LOCATION + EGO_X[index] * forward, [0.0, 0.0, EGO_YAW_DEG])
    cam2ego = carla_matrix(CAM_MOUNT, [0.0, 0.0, 0.0])
    return world_T_ego, cam2ego


def _light_box(loc_ego0) -> dict:
    loc = world(loc_ego0)
    return {"location": list(loc), "rotation": [0.0, 0.0, EGO_YAW_DEG + 180.0], "center": list(loc), "extent": LIGHT_HALF_SIZE}


def _frame(index: int) -> dict:
    world_T_ego, cam2ego = _poses(index)
    world2cam = np.linalg.inv(world_T_ego @ cam2ego)
    lidar2ego = carla_matrix([-0.39, 0.0, 1.84], [0.0, 0.0, 0.0])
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
    for te_id, (heads, state, affects, trig) in LIGHTS.items():
        box = _light_box(heads[0])
        entry = {
            "class": "traffic_light",
            "id": te_id,
            "type_id": "traffic.traffic_light",
            **box,
            "state": state,
            "affects_ego": affects[index],
            "distance": float(np.linalg.norm(np.array(heads[0][:2]) - [EGO_X[index], 0.0])),
            "trigger_volume_location": list(world(trig)),
            "trigger_volume_rotation": [0.0, 0.0, EGO_YAW_DEG],
            "trigger_volume_extent": [2.0, 1.5, 2.0],
            "road_id": 12,
            "lane_id": -1,
            "section_id": 0,
        }
        if len(heads) > 1:
            entry["light_boxes"] = [_light_box(h) for h in heads]
        boxes.append(entry)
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
        "speed": EGO_SPEED[index],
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
    """Ego-frame (CARLA axes) returns of frame ``index``: the faces of 101's heads, and ground."""
    shift = EGO_X[index]
    pts = []
    for x, y, z in LIGHTS["101"][0]:
        ys, zs = np.meshgrid(np.linspace(y - 0.15, y + 0.15, 4), np.linspace(z - 0.4, z + 0.4, 6))
        pts.append(np.stack([np.full(ys.size, x - shift - LIGHT_HALF_SIZE[0]), ys.ravel(), zs.ravel()], axis=1))
    gx, gy = np.meshgrid(np.linspace(3, 30, 28), np.linspace(-6, 6, 13))
    pts.append(np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1))
    return np.concatenate(pts)


def _rect_px(corners_ego0: np.ndarray, index: int):
    """The pixel rectangle and planar depth range of frame-0 ego points seen by CAM_FRONT in frame ``index``."""
    cam_x = EGO_X[index] + CAM_MOUNT[0]
    p = np.asarray(corners_ego0, float)
    depth = p[:, 0] - cam_x  # the camera looks along the ego's x axis
    f = intrinsic()[0][0]
    u = IMAGE_W / 2 + f * p[:, 1] / depth
    v = IMAGE_H / 2 - f * (p[:, 2] - CAM_MOUNT[2]) / depth
    return u.min(), v.min(), u.max(), v.max(), depth.min()


def render_depth_m(index: int) -> np.ndarray:
    """The planar depth (metres) CAM_FRONT sees in frame ``index``: sky (1000 m), the light heads'
    faces, the truck in front of 106."""
    depth = np.full((IMAGE_H, IMAGE_W), 1000.0)
    hx, hy, hz = LIGHT_HALF_SIZE
    surfaces = []
    for heads, *_ in LIGHTS.values():
        for x, y, z in heads:
            if x - EGO_X[index] > 1.0:
                surfaces.append(np.array([[x - hx, y + sy * hy, z + sz * hz] for sy in (-1, 1) for sz in (-1, 1)]))
    t = TRUCK
    surfaces.append(np.array([[t["x"], y, z] for y in t["y"] for z in t["z"]]))
    for quad in surfaces:
        u0, v0, u1, v1, d = _rect_px(quad, index)
        iu0, iv0 = max(0, int(math.floor(u0))), max(0, int(math.floor(v0)))
        iu1, iv1 = min(IMAGE_W, int(math.ceil(u1))), min(IMAGE_H, int(math.ceil(v1)))
        if iu1 > iu0 and iv1 > iv0:
            region = depth[iv0:iv1, iu0:iu1]
            np.minimum(region, d, out=region)
    return depth


def write_depth_png(path: Path, depth_m: np.ndarray) -> None:
    """As data_collect.py: the CARLA depth camera's BGR code, ``convert_depth``, ``cv2.imwrite``."""
    code = np.rint(np.clip(depth_m / 1000.0, 0.0, 1.0) * (256**3 - 1)).astype(np.int64)  # R + G*256 + B*65536
    bgr = np.stack([(code // 65536) % 256, (code // 256) % 256, code % 256], axis=-1).astype(np.uint8)
    gray = (bgr.astype(np.float16) @ np.array([65536.0, 256.0, 1.0])) / (256 * 256 * 256 - 1) * 1000  # convert_depth
    gray = gray.astype(np.float16)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        import cv2
    except ImportError:  # cv2.imwrite converts a float image to 8 bits with rounding and saturation
        Image.fromarray(np.clip(np.rint(gray.astype(np.float64)), 0, 255).astype(np.uint8)).save(path)
        return
    cv2.imwrite(str(path), gray)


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


def map_dict() -> dict:
    """The town's ``lane_marking_dict`` as gen_hdmap.py builds it (world coordinates, CARLA axes)."""
    d: dict = {}
    for (road, lane), (xy, junction, topo) in LANES.items():
        pts = []
        for k, (x, y) in enumerate(xy):
            (ax, ay), (bx, by) = (xy[k], xy[k + 1]) if k + 1 < len(xy) else (xy[k - 1], xy[k])
            heading = math.degrees(math.atan2(by - ay, bx - ax))  # ego-frame-0 yaw; + the ego's yaw = world yaw
            w = world((x, y, 0.0))
            pts.append(((float(w[0]), float(w[1]), float(w[2])), (0.0, 0.0, (heading + EGO_YAW_DEG) % 360.0), junction))
        center = {
            "Points": pts,
            "Type": "Center",
            "Color": "White",
            "Topology": list(topo),
            "TopologyType": "Junction" if junction else "Normal",
            "Left": (None, None),
            "Right": (None, None),
        }
        marking = {"Points": [(p[0], p[1]) for p in pts[::20]], "Type": "Broken", "Color": "White", "Topology": list(topo)}
        d.setdefault(road, {}).setdefault(lane, []).extend([marking, center])
    # trigger volume of 101 (get_traffic_light_trigger_volume): per lane of the approach two points
    # 0.4 lane widths either side of the stop-line waypoint, then the same 0.5 m earlier, reversed
    close, far = [], []
    for y in (0.0, 3.5):
        close += [list(world((18.0, y - 1.4, 0.0))), list(world((18.0, y + 1.4, 0.0)))]
        far += [list(world((17.5, y - 1.4, 0.0))), list(world((17.5, y + 1.4, 0.0)))]
    d[12]["Trigger_Volumes"] = [
        {"Points": close + far[::-1], "Type": "TrafficLight", "ParentActor_Location": list(world((20.0, 8.0, 0.0)))}
    ]
    d[20]["Trigger_Volumes"] = [
        {
            "Points": [list(world((28 + s, -8.0, 0.0))) for s in (-1.4, 1.4)],
            "Type": "TrafficLight",
            "ParentActor_Location": list(world((30.0, 8.0, 0.0))),
        },
        {
            "Points": [list(world((27.0, -20.0, 0.0)))],
            "Type": "StopSign",
            "ParentActor_Location": list(world((26.0, -20.0, 0.0))),
        },
    ]
    return d


def write_map(root: Path, town: str = TOWN, lane_marking_dict: dict | None = None) -> Path:
    path = Path(root) / "maps" / f"{town}_HD_map.npz"
    path.parent.mkdir(parents=True, exist_ok=True)
    arr = np.array(list((lane_marking_dict or map_dict()).items()), dtype=object)
    np.savez_compressed(path, arr=arr)
    return path


def write_route(root: Path, frames: int = 3, name: str = ROUTE) -> Path:
    route = Path(root) / name
    for i in range(frames):
        anno = route / "anno" / f"{i:05d}.json.gz"
        anno.parent.mkdir(parents=True, exist_ok=True)
        with gzip.open(anno, "wt", encoding="utf-8") as fh:
            json.dump(_frame(i), fh, indent=4)
        img = route / "camera" / "rgb_front" / f"{i:05d}.jpg"
        img.parent.mkdir(parents=True, exist_ok=True)
        Image.new("RGB", (IMAGE_W, IMAGE_H), (90, 100, 110)).save(img, quality=20)
        write_depth_png(route / "camera" / "depth_front" / f"{i:05d}.png", render_depth_m(i))
        write_laz(route / "lidar" / f"{i:05d}.laz", _lidar_points(i))
    return route
