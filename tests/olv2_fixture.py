"""OpenLane-V2 roots in the official layouts (the devkit's ``data/README.md``, "Hierarchy", "Meta Data",
"Annotations", "Map Element Bucket"), written the way the released files are:

- subset_A (Argoverse 2): segments 00xxx (train), 10xxx (val), 20xxx (test); seven ring cameras,
  ``ring_front_center`` portrait 1550 x 2048 and the six others landscape 2048 x 1550, each image
  named by its own nanosecond timestamp (the front camera's is the frame's); string ids, float
  points; ``meta_data.source_id`` the Argoverse 2 log id.
- subset_B (nuScenes): segments 01xxx / 11xxx / 21xxx; six cameras of 1600 x 900, microsecond
  timestamps (the frame's is CAM_FRONT's), integer ids; ``source_id`` the nuScenes scene token.

Per frame ``<split>/<segment>/info/<timestamp>.json`` and beside it ``<timestamp>-ls.json`` (the Map
Element Bucket: the same meta data, annotation with ``lane_segment`` / ``traffic_element`` / ``area`` /
``topology_lsls`` / ``topology_lste``). The test split's info files carry no ``annotation``.
Lanes lie within the annotated range (x +-50 m, y +-25 m); TEs are boxes in the front image.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from PIL import Image

A_CAMERAS = (
    "ring_front_center",
    "ring_front_left",
    "ring_front_right",
    "ring_side_left",
    "ring_side_right",
    "ring_rear_left",
    "ring_rear_right",
)
A_YAW_DEG = (0, 45, -45, 100, -100, 150, -150)
B_CAMERAS = ("CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK_RIGHT", "CAM_BACK")
B_YAW_DEG = (0, 55, -55, 110, -110, 180)


def _ego_R_cam(yaw_deg: float) -> list[list[float]]:
    """Camera (x right, y down, z forward) -> ego (x forward, y left, z up) for a camera looking at ``yaw``."""
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    # columns: the camera's x (right), y (down), z (forward) axes in the ego frame
    return [[s, 0.0, c], [-c, 0.0, s], [0.0, -1.0, 0.0]]


def _annotation(k: int, str_ids: bool, size: tuple[int, int]) -> dict:
    ident = (lambda v: f"{v}") if str_ids else (lambda v: v)
    w, h = size
    lanes = [  # ego lane ahead, its continuation, a lane to the left; within x +-50, y +-25
        {
            "id": ident(100 + k),
            "points": [[-10.5 + 0.25 * j, -0.25, 0.0] for j in range(0, 81, 10)],
            "is_intersection_or_connector": False,
        },
        {
            "id": ident(200 + k),
            "points": [[9.5 + 2.5 * j, -0.25 + 0.5 * j, 0.1] for j in range(9)],
            "is_intersection_or_connector": True,
        },
        {"id": ident(300 + k), "points": [[-20.0 + 5.0 * j, 3.5, 0.0] for j in range(9)], "is_intersection_or_connector": False},
    ]
    tes = [  # a red light and a go-straight sign above the road, in the front image
        {
            "id": ident(1000 + k),
            "category": 1,
            "attribute": 1,
            "points": [[0.48 * w + 0.5, 0.30 * h + 0.25], [0.48 * w + 20.75, 0.30 * h + 48.5]],
        },
        {
            "id": ident(2000 + k),
            "category": 2,
            "attribute": 4,
            "points": [[0.60 * w + 0.125, 0.35 * h], [0.60 * w + 40.5, 0.35 * h + 40.25]],
        },
    ]
    return {
        "lane_centerline": lanes,
        "traffic_element": tes,
        "topology_lclc": [[0, 1, 0], [0, 0, 0], [0, 0, 0]],
        "topology_lcte": [[1, 1], [0, 0], [0, 0]],
    }


def _ls_annotation(ann: dict) -> dict:
    """The Map Element Bucket form of the same frame: lane segments with left/right lane lines, areas."""
    segs = []
    for lc in ann["lane_centerline"]:
        c = lc["points"]
        segs.append(
            {
                "id": lc["id"],
                "centerline": c,
                "left_laneline": [[x, y + 1.75, z] for x, y, z in c],
                "left_laneline_type": 1,
                "right_laneline": [[x, y - 1.75, z] for x, y, z in c],
                "right_laneline_type": 2,
                "is_intersection_or_connector": lc["is_intersection_or_connector"],
            }
        )
    return {
        "lane_segment": segs,
        "traffic_element": ann["traffic_element"],
        "area": [{"id": "a0", "category": 1, "points": [[15.0, -5.0, 0.0], [15.0, 5.0, 0.0], [18.0, 5.0, 0.0]]}],
        "topology_lsls": ann["topology_lclc"],
        "topology_lste": ann["topology_lcte"],
    }


def build(root: Path, subset: str = "A", images: bool = True) -> list[dict]:
    """Write a root with frames of a train, a val and a test segment; returns their descriptions."""
    if subset == "A":
        cams, yaws = A_CAMERAS, A_YAW_DEG
        segments = [("train", "00042", 2), ("val", "10007", 1), ("test", "20003", 1)]
        t0, step, unit = 315967376899927209, 500_000_000, 1_000_000  # ns; 1 ms in ns
        source, source_id, str_ids = "av2", "0a0a2bb7-c4f4-44cd-958a-9ee15cb34aca", True
    else:
        cams, yaws = B_CAMERAS, B_YAW_DEG
        segments = [("train", "01007", 2), ("val", "11004", 1), ("test", "21003", 1)]
        t0, step, unit = 1531883530412470, 500_000, 1_000  # us; 1 ms in us
        source, source_id, str_ids = "nuscenes", "cc8c0bf57f984915a77078b10eb33198", False
    frames = []
    k = 0
    for split, segment, n in segments:
        for j in range(n):
            ts = t0 + k * 20 * step + j * step
            sensor = {}
            for ci, (cam, yaw) in enumerate(zip(cams, yaws)):
                size = (1550, 2048) if cam == "ring_front_center" else (2048, 1550) if subset == "A" else (1600, 900)
                cam_ts = ts if ci == 0 else ts + ci * 7 * unit + 3  # every camera fires at its own time
                rel = f"{split}/{segment}/image/{cam}/{cam_ts}.jpg"
                f = 1770.0 if subset == "A" else 1266.4
                sensor[cam] = {
                    "image_path": rel,
                    "extrinsic": {"rotation": _ego_R_cam(yaw), "translation": [1.52, 0.01 * ci, 1.64]},
                    "intrinsic": {
                        "K": [[f, 0.0, size[0] / 2 - 0.5], [0.0, f, size[1] / 2 + 0.25], [0.0, 0.0, 1.0]],
                        "distortion": [0.0, 0.0, 0.0],
                    },
                }
                if images:
                    path = root / rel
                    path.parent.mkdir(parents=True, exist_ok=True)
                    Image.new("RGB", size, (70 + 10 * ci, 80, 90)).save(path, quality=60)
            info = {
                "version": "v2.1.0",
                "segment_id": segment,
                "meta_data": {"source": source, "source_id": source_id},
                "timestamp": ts,
                "sensor": sensor,
                "pose": {
                    "rotation": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
                    "translation": [100.5 + 7 * k, -20.25, 3.0],
                },
            }
            ls = dict(info)
            annotated = split != "test"
            if annotated:
                front = (1550, 2048) if subset == "A" else (1600, 900)
                info["annotation"] = _annotation(k, str_ids, front)
                ls["annotation"] = _ls_annotation(info["annotation"])
            d = root / split / segment / "info"
            d.mkdir(parents=True, exist_ok=True)
            (d / f"{ts}.json").write_text(json.dumps(info))
            (d / f"{ts}-ls.json").write_text(json.dumps(ls))
            frames.append(
                {
                    "split": split,
                    "segment": segment,
                    "timestamp": ts,
                    "token": f"{split}/{segment}/{ts}",
                    "annotated": annotated,
                    "info": info,
                }
            )
            k += 1
    return frames
