"""Writers of the sample: nuScenes v1.0 tables, OpenLane-V2 per-frame JSON, truth Parquet.

Layouts follow the real nuScenes v1.0 tables and the OpenLane-V2 subset_B info files field for
field (JSON with ``indent=1`` like the originals). Timestamps are integer microseconds; poses are
``world_SE3_ego`` (ego -> global) and calibrations ``ego_SE3_sensor`` (sensor -> ego), written as
translation (m) and a (w, x, y, z) quaternion (nuScenes) or a 3x3 rotation (OpenLane-V2).
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from te_label.foundation.geometry import SE3
from te_label.foundation.records.classes import te_class
from te_label.sample.annotate import TETruth
from te_label.sample.sensors import CAM_FRONT_K, CAM_NAME, IMAGE_HEIGHT_PX, IMAGE_WIDTH_PX, LIDAR_NAME

NUSCENES_VERSION = "v1.0-mini"
OPENLANEV2_SPLIT = "train"
EMPTY_TABLES = ("attribute", "category", "instance", "map", "sample_annotation", "visibility")

_VEC3 = pa.list_(pa.field("item", pa.float64(), nullable=False), 3)
TRUTH_SCHEMA = pa.schema(
    [
        pa.field("frame_token", pa.string(), nullable=False),
        pa.field("scene_token", pa.string(), nullable=False),
        pa.field("camera", pa.string(), nullable=False),
        pa.field("te_id", pa.string(), nullable=False),
        pa.field("element_id", pa.int64(), nullable=False),
        pa.field("class_id", pa.int64(), nullable=False),
        pa.field("x_min_px", pa.int64(), nullable=False),
        pa.field("y_min_px", pa.int64(), nullable=False),
        pa.field("x_max_px", pa.int64(), nullable=False),
        pa.field("y_max_px", pa.int64(), nullable=False),
        pa.field("center_world_m", _VEC3, nullable=False),
        pa.field("center_ego_m", _VEC3, nullable=False),
        pa.field("center_cam_m", _VEC3, nullable=False),
        pa.field("center_lidar_m", _VEC3, nullable=False),
        pa.field("depth_m", pa.float64(), nullable=False),
        pa.field("range_m", pa.float64(), nullable=False),
        pa.field("num_lidar_hits", pa.int64(), nullable=False),
        pa.field("has_background_points", pa.bool_(), nullable=False),
        pa.field("in_openlanev2", pa.bool_(), nullable=False),
        # what makes the case hard (``annotate`` module docstring)
        pa.field("element_type", pa.string(), nullable=False),
        pa.field("mount", pa.string(), nullable=False),
        pa.field("size_ratio_to_prior", pa.float64(), nullable=False),
        pa.field("occluded_fraction", pa.float64(), nullable=False),
        pa.field("num_points_in_box", pa.int64(), nullable=False),
        pa.field("num_other_points_in_box", pa.int64(), nullable=False),
        pa.field("num_foreground_points", pa.int64(), nullable=False),
        pa.field("num_background_points", pa.int64(), nullable=False),
    ],
    metadata={"te_label.sample": "synthetic ground truth: one row per annotated TE per frame"},
)


_HARDNESS = (
    "element_type",
    "mount",
    "size_ratio_to_prior",
    "occluded_fraction",
    "num_points_in_box",
    "num_other_points_in_box",
    "num_foreground_points",
    "num_background_points",
)


@dataclass(frozen=True)
class SensorCalib:
    token: str
    sensor_token: str
    channel: str
    modality: str
    ego_SE3_sensor: SE3
    camera_intrinsic: list  # [] for the LiDAR


@dataclass(frozen=True)
class SceneOut:
    token: str
    name: str
    segment_id: str
    log_token: str
    logfile: str
    date_captured: str
    calib_cam: SensorCalib
    calib_lidar: SensorCalib
    sample_tokens: tuple[str, ...]


@dataclass(frozen=True)
class FrameOut:
    scene_index: int
    sample_token: str
    lidar_sd_token: str
    cam_sd_token: str
    lidar_pose_token: str
    cam_pose_token: str
    t_lidar_us: int
    t_cam_us: int
    world_SE3_ego_lidar: SE3
    world_SE3_ego_cam: SE3
    cam_filename: str
    lidar_filename: str
    truths: tuple[TETruth, ...]
    in_openlanev2: bool
    lane_annotation: Optional[dict] = None  # lane_centerline, topology_lclc, topology_lcte (``lanes.frame_annotation``)


def _dump_json(path: Path, obj: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", encoding="utf-8") as f:
        json.dump(obj, f, indent=1)


def _floats(a: np.ndarray) -> list:
    return np.asarray(a, dtype=np.float64).tolist()


def write_nuscenes_tables(root: Path, scenes: Sequence[SceneOut], frames: Sequence[FrameOut], sensors: dict[str, str]) -> Path:
    """Write ``root/v1.0-mini/*.json``; ``sensors`` maps channel -> sensor token. Returns the table folder."""
    table_dir = root / NUSCENES_VERSION
    by_scene: dict[int, list[FrameOut]] = {}
    for f in frames:
        by_scene.setdefault(f.scene_index, []).append(f)

    scene_rows, log_rows, calib_rows = [], [], []
    sample_rows, sd_rows, pose_rows = [], [], []
    for s_idx, sc in enumerate(scenes):
        fs = by_scene.get(s_idx, [])
        scene_rows.append(
            {
                "token": sc.token,
                "log_token": sc.log_token,
                "nbr_samples": len(fs),
                "first_sample_token": fs[0].sample_token,
                "last_sample_token": fs[-1].sample_token,
                "name": sc.name,
                "description": "te_label synthetic sample scene (straight road, lights and signs)",
            }
        )
        log_rows.append(
            {
                "token": sc.log_token,
                "logfile": sc.logfile,
                "vehicle": "n015",
                "date_captured": sc.date_captured,
                "location": "singapore-onenorth",
            }
        )
        for cal in (sc.calib_lidar, sc.calib_cam):
            calib_rows.append(
                {
                    "token": cal.token,
                    "sensor_token": cal.sensor_token,
                    "translation": _floats(cal.ego_SE3_sensor.translation),
                    "rotation": _floats(cal.ego_SE3_sensor.quat_wxyz()),
                    "camera_intrinsic": cal.camera_intrinsic,
                }
            )
        for i, f in enumerate(fs):
            sample_rows.append(
                {
                    "token": f.sample_token,
                    "timestamp": f.t_lidar_us,
                    "prev": fs[i - 1].sample_token if i > 0 else "",
                    "next": fs[i + 1].sample_token if i + 1 < len(fs) else "",
                    "scene_token": sc.token,
                }
            )
            sd_rows.append(
                {
                    "token": f.lidar_sd_token,
                    "sample_token": f.sample_token,
                    "ego_pose_token": f.lidar_pose_token,
                    "calibrated_sensor_token": sc.calib_lidar.token,
                    "timestamp": f.t_lidar_us,
                    "fileformat": "pcd",
                    "is_key_frame": True,
                    "height": 0,
                    "width": 0,
                    "filename": f.lidar_filename,
                    "prev": "",
                    "next": "",
                }
            )
            sd_rows.append(
                {
                    "token": f.cam_sd_token,
                    "sample_token": f.sample_token,
                    "ego_pose_token": f.cam_pose_token,
                    "calibrated_sensor_token": sc.calib_cam.token,
                    "timestamp": f.t_cam_us,
                    "fileformat": "jpg",
                    "is_key_frame": True,
                    "height": IMAGE_HEIGHT_PX,
                    "width": IMAGE_WIDTH_PX,
                    "filename": f.cam_filename,
                    "prev": "",
                    "next": "",
                }
            )
            for tok, t_us, pose in (
                (f.lidar_pose_token, f.t_lidar_us, f.world_SE3_ego_lidar),
                (f.cam_pose_token, f.t_cam_us, f.world_SE3_ego_cam),
            ):
                pose_rows.append(
                    {
                        "token": tok,
                        "timestamp": t_us,
                        "rotation": _floats(pose.quat_wxyz()),
                        "translation": _floats(pose.translation),
                    }
                )

    sensor_rows = [
        {"token": sensors[LIDAR_NAME], "channel": LIDAR_NAME, "modality": "lidar"},
        {"token": sensors[CAM_NAME], "channel": CAM_NAME, "modality": "camera"},
    ]
    tables = {
        "scene": scene_rows,
        "sample": sample_rows,
        "sample_data": sd_rows,
        "calibrated_sensor": calib_rows,
        "ego_pose": pose_rows,
        "sensor": sensor_rows,
        "log": log_rows,
    }
    for name in EMPTY_TABLES:
        tables[name] = []
    for name in sorted(tables):
        _dump_json(table_dir / f"{name}.json", tables[name])
    return table_dir


def openlanev2_info(scene: SceneOut, frame: FrameOut) -> dict:
    """The OpenLane-V2 subset_B info dict of one frame (TEs in CAM_FRONT, lanes in the ego frame, LCLC, LCTE)."""
    cal = scene.calib_cam.ego_SE3_sensor
    seg = scene.segment_id
    lanes = frame.lane_annotation or {"lane_centerline": [], "topology_lclc": [], "topology_lcte": []}
    tes = [
        {
            "id": str(i),
            "category": te_class(t.class_id).category,
            "attribute": t.class_id,
            "points": [[t.box_px[0], t.box_px[1]], [t.box_px[2], t.box_px[3]]],
        }
        for i, t in enumerate(frame.truths)
    ]
    return {
        "version": "v2.0",
        "segment_id": seg,
        "meta_data": {"source": "nuscenes", "source_id": scene.token},
        "timestamp": frame.t_cam_us,
        "sensor": {
            CAM_NAME: {
                "image_path": f"{OPENLANEV2_SPLIT}/{seg}/image/{CAM_NAME}/{frame.t_cam_us}.jpg",
                "extrinsic": {"rotation": _floats(cal.rotation), "translation": _floats(cal.translation)},
                "intrinsic": {"K": _floats(CAM_FRONT_K), "distortion": [0.0, 0.0, 0.0]},
            }
        },
        "pose": {
            "rotation": _floats(frame.world_SE3_ego_cam.rotation),
            "translation": _floats(frame.world_SE3_ego_cam.translation),
        },
        "annotation": {
            "lane_centerline": lanes["lane_centerline"],
            "traffic_element": tes,
            "topology_lclc": lanes["topology_lclc"],
            "topology_lcte": lanes["topology_lcte"],
        },
    }


def write_openlanev2_frame(root: Path, scene: SceneOut, frame: FrameOut, image_path: Path) -> Path:
    """Write ``root/train/<segment>/info/<t_cam>.json`` and a copy of the CAM_FRONT image; returns the JSON path."""
    seg_dir = root / OPENLANEV2_SPLIT / scene.segment_id
    img = seg_dir / "image" / CAM_NAME / f"{frame.t_cam_us}.jpg"
    img.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(image_path, img)
    info = seg_dir / "info" / f"{frame.t_cam_us}.json"
    _dump_json(info, openlanev2_info(scene, frame))
    return info


def truth_table(scenes: Sequence[SceneOut], frames: Sequence[FrameOut]) -> pa.Table:
    cols: dict[str, list] = {f.name: [] for f in TRUTH_SCHEMA}
    for fr in frames:
        for i, t in enumerate(fr.truths):
            cols["frame_token"].append(fr.sample_token)
            cols["scene_token"].append(scenes[fr.scene_index].token)
            cols["camera"].append(CAM_NAME)
            cols["te_id"].append(str(i))
            cols["element_id"].append(t.element_id)
            cols["class_id"].append(t.class_id)
            for name, v in zip(("x_min_px", "y_min_px", "x_max_px", "y_max_px"), t.box_px):
                cols[name].append(v)
            cols["center_world_m"].append(list(t.center_world_m))
            cols["center_ego_m"].append(list(t.center_ego_m))
            cols["center_cam_m"].append(list(t.center_cam_m))
            cols["center_lidar_m"].append(list(t.center_lidar_m))
            cols["depth_m"].append(t.depth_m)
            cols["range_m"].append(t.range_m)
            cols["num_lidar_hits"].append(t.num_lidar_hits)
            cols["has_background_points"].append(t.has_background_points)
            cols["in_openlanev2"].append(fr.in_openlanev2)
            for name in _HARDNESS:
                cols[name].append(getattr(t, name))
    arrays = [pa.array(cols[f.name], type=f.type) for f in TRUTH_SCHEMA]
    return pa.Table.from_arrays(arrays, schema=TRUTH_SCHEMA)


def write_truth(path: Path, table: pa.Table) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path, compression="zstd")
    return path


def load_truth(path: str | Path) -> pa.Table:
    """Read a sample's ``truth.parquet`` (schema ``TRUTH_SCHEMA``)."""
    return pq.read_table(Path(path))
