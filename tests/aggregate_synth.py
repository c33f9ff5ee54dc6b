"""A synthetic driving log for the aggregation: a car drives toward traffic elements.

``synth_log(out_dir)`` writes, deterministically for a seed:

- ``out_dir/run/``: a finished run folder as ``te-label run`` leaves it: frames shards written with
  the project's writer (``FrameRecord`` rows, ``frames_per_shard`` per file, so the main scene
  straddles files), ``config.json`` (dataset nuscenes, the dataroot below) and ``run.json``;
- ``out_dir/nuscenes/v1.0-mini/``: the matching minimal nuScenes tables (scene, sample, sample_data,
  calibrated_sensor, ego_pose, sensor, log; no sensor files), so the adapter gives the calibration;
- ``out_dir/truth.parquet``: per observation its ``frame_token``, ``te_id``, ``element_id``, the true
  and observed class, and the true center in the world, ego and camera frames.

The main scene (``scene-0001``): the ego drives along a straight road (10 m/s, a gentle sway and
pitch) at 2 Hz; the elements (``default_elements``) stand 85-135 m ahead and are observed while
their range is 20-80 m. Boxes are the exact projections of the element faces (0.35 x 0.9 m housings,
0.75 m discs) with 0.4 px noise per edge; the monocular depth is the true z-depth times
``1 + b + e`` with ``b ~ N(0, 4 %)`` per element (a size-prior bias) and ``e`` per frame with a sigma
growing from 5 % at 20 m to 15 % at 80 m; LiDAR supports an element (if it can be hit at all) within
``lidar_max_range_m`` with probability 0.9, ``n = clip(4000 / r^2, 1, 40)`` points, 2 cm noise, and
in 8 % of the cases the points of a surface 2.5-8 m behind; the lift's reference rule (1 m / 20 %
tolerance) then decides the depth source, as in ``te-label run``. Two lights hang 1.5 m apart on one
pole arm; one light switches red -> green once; two show a one-frame flicker; one light and one
sign are never hit by LiDAR. Frame ``no_pose_frame`` has no ``world_SE3_ego`` in its row, and a
second scene (``scene-0002``) has one frame.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from te_label.foundation.geometry import SE3
from te_label.foundation.geometry.se3 import rotation_from_rpy, rotation_to_quat_wxyz
from te_label.foundation.records import Box2D, CameraRef, FrameRecord, TrafficElement3D
from te_label.foundation.records.classes import LIGHT, SIGN, te_class
from te_label.io.shards.schema import FRAME_SCHEMA
from te_label.io.shards.writer import write_records

CAMERA = "CAM_FRONT"
LIDAR = "LIDAR_TOP"
WIDTH_PX, HEIGHT_PX = 1600, 900
K = np.array([[1266.417, 0.0, 816.267], [0.0, 1266.417, 491.507], [0.0, 0.0, 1.0]])
# camera: x right, y down, z forward; ego: x forward, y left, z up (columns: camera axes in the ego frame)
EGO_SE3_CAM = SE3(
    np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]) @ rotation_from_rpy(0.0, 0.0, 0.0),
    np.array([1.70079, 0.01595, 1.51096]),
)
# LiDAR: x right, y forward, z up
EGO_SE3_LIDAR = SE3(np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]), np.array([0.94371, 0.0, 1.84023]))
VERSION = "v1.0-mini"
T0_US = 1_600_000_000_000_000
FRAME_INTERVAL_US = 500_000
CAMERA_LEAD_US = 30_000  # the camera fires this long before the LiDAR (sample) time
HOUSING_W_M, HOUSING_H_M, SIGN_D_M = 0.35, 0.9, 0.75
_TOL_ABS_M, _TOL_REL = 1.0, 0.2


@dataclass(frozen=True)
class SynthElement:
    element_id: int
    class_id: int  # lights: the state before any change
    position_road_m: tuple[float, float, float]  # face center: x along the road, y left, z up
    lidar: bool = True  # LiDAR can hit it (at short range)
    switch: Optional[tuple[int, int]] = None  # (frame, new class): the state from that frame on
    flicker: Optional[tuple[int, int]] = None  # (frame, class): observed for that one frame only

    @property
    def kind(self) -> str:
        return te_class(self.class_id).kind

    def true_class(self, frame: int) -> int:
        if self.switch is not None and frame >= self.switch[0]:
            return self.switch[1]
        return self.class_id

    def observed_class(self, frame: int) -> int:
        if self.flicker is not None and frame == self.flicker[0]:
            return self.flicker[1]
        return self.true_class(frame)


def default_elements() -> tuple[SynthElement, ...]:
    return (
        SynthElement(0, 1, (110.0, 0.75, 5.6), flicker=(11, 2)),  # red; a one-frame green flicker
        SynthElement(1, 1, (110.0, -0.75, 5.6)),  # its neighbour on the arm, 1.5 m to the right
        SynthElement(2, 1, (100.0, -6.0, 4.5), switch=(9, 2)),  # red -> green at frame 9
        SynthElement(3, 2, (85.0, 5.0, 4.8), flicker=(6, 3)),  # green; a one-frame yellow flicker
        SynthElement(4, 0, (135.0, -2.0, 6.5), lidar=False),  # high: never hit by LiDAR
        SynthElement(5, 7, (92.0, 5.5, 2.5), lidar=False),  # a flat sign LiDAR misses
        SynthElement(6, 4, (120.0, -5.0, 2.8)),
    )


@dataclass(frozen=True)
class SynthLog:
    out_dir: Path
    run_dir: Path
    dataroot: Path
    truth_path: Path
    num_frames: int
    num_observations: int
    shard_paths: tuple[Path, ...]


def _token(seed: int, *parts: object) -> str:
    return hashlib.md5("|".join(["te_label.runs.aggregate.synth", str(seed), *map(str, parts)]).encode()).hexdigest()


def _road_SE3_ego(t_s: float, speed_mps: float) -> SE3:
    y = 0.3 * np.sin(0.4 * t_s)
    yaw = np.arctan2(0.3 * 0.4 * np.cos(0.4 * t_s), speed_mps)
    pitch = 0.002 * np.sin(1.3 * t_s)
    return SE3(rotation_from_rpy(0.0, pitch, yaw), np.array([speed_mps * t_s, y, 0.0]))


def _outline_road(e: SynthElement) -> np.ndarray:
    c = np.asarray(e.position_road_m, dtype=np.float64)
    if e.kind == LIGHT:
        s = np.array([[-1, 1], [1, 1], [1, -1], [-1, -1]], dtype=np.float64)
        return (
            c
            + s[:, :1] * 0.5 * HOUSING_W_M * np.array([0.0, 1.0, 0.0])
            + s[:, 1:] * 0.5 * HOUSING_H_M * np.array([0.0, 0.0, 1.0])
        )
    a = np.linspace(0, 2 * np.pi, 24, endpoint=False)[:, None]
    return c + 0.5 * SIGN_D_M * (np.cos(a) * np.array([0.0, 1.0, 0.0]) + np.sin(a) * np.array([0.0, 0.0, 1.0]))


def _mono_sigma_rel(range_m: float) -> float:
    return 0.05 + 0.10 * float(np.clip((range_m - 20.0) / 60.0, 0.0, 1.0))


def _write_tables(root: Path, scenes: list[dict], seed: int) -> None:
    tables: dict[str, list] = {
        k: [] for k in ("scene", "sample", "sample_data", "calibrated_sensor", "ego_pose", "sensor", "log")
    }
    cam_sensor, lidar_sensor = _token(seed, "sensor", CAMERA), _token(seed, "sensor", LIDAR)
    tables["sensor"] = [
        {"token": cam_sensor, "channel": CAMERA, "modality": "camera"},
        {"token": lidar_sensor, "channel": LIDAR, "modality": "lidar"},
    ]
    cam_calib, lidar_calib = _token(seed, "calib", CAMERA), _token(seed, "calib", LIDAR)
    tables["calibrated_sensor"] = [
        {
            "token": cam_calib,
            "sensor_token": cam_sensor,
            "translation": EGO_SE3_CAM.translation.tolist(),
            "rotation": rotation_to_quat_wxyz(EGO_SE3_CAM.rotation).tolist(),
            "camera_intrinsic": K.tolist(),
        },
        {
            "token": lidar_calib,
            "sensor_token": lidar_sensor,
            "translation": EGO_SE3_LIDAR.translation.tolist(),
            "rotation": rotation_to_quat_wxyz(EGO_SE3_LIDAR.rotation).tolist(),
            "camera_intrinsic": [],
        },
    ]
    for sc in scenes:
        tables["log"].append(
            {
                "token": sc["log_token"],
                "logfile": sc["log"],
                "vehicle": "synth",
                "date_captured": "2020-09-13",
                "location": "synth",
            }
        )
        tokens = [f["token"] for f in sc["frames"]]
        tables["scene"].append(
            {
                "token": sc["token"],
                "log_token": sc["log_token"],
                "nbr_samples": len(tokens),
                "first_sample_token": tokens[0],
                "last_sample_token": tokens[-1],
                "name": sc["name"],
                "description": "synthetic",
            }
        )
        for i, f in enumerate(sc["frames"]):
            tables["sample"].append(
                {
                    "token": f["token"],
                    "timestamp": f["t_lidar_us"],
                    "scene_token": sc["token"],
                    "prev": tokens[i - 1] if i else "",
                    "next": tokens[i + 1] if i + 1 < len(tokens) else "",
                }
            )
            for channel, calib, t_us, pose, filename in (
                (CAMERA, cam_calib, f["t_cam_us"], f["world_SE3_ego_cam"], f["image_path"]),
                (LIDAR, lidar_calib, f["t_lidar_us"], f["world_SE3_ego_lidar"], f["lidar_path"]),
            ):
                pose_token = _token(seed, "pose", f["token"], channel)
                tables["ego_pose"].append(
                    {
                        "token": pose_token,
                        "timestamp": t_us,
                        "translation": pose.translation.tolist(),
                        "rotation": rotation_to_quat_wxyz(pose.rotation).tolist(),
                    }
                )
                tables["sample_data"].append(
                    {
                        "token": _token(seed, "sd", f["token"], channel),
                        "sample_token": f["token"],
                        "ego_pose_token": pose_token,
                        "calibrated_sensor_token": calib,
                        "timestamp": t_us,
                        "fileformat": "jpg" if channel == CAMERA else "pcd",
                        "is_key_frame": True,
                        "height": HEIGHT_PX if channel == CAMERA else 0,
                        "width": WIDTH_PX if channel == CAMERA else 0,
                        "filename": filename,
                        "prev": "",
                        "next": "",
                    }
                )
    folder = root / VERSION
    folder.mkdir(parents=True, exist_ok=True)
    for name, rows in tables.items():
        (folder / f"{name}.json").write_text(json.dumps(rows, indent=1))


def synth_log(
    out_dir: Path,
    *,
    seed: int = 0,
    frames: int = 24,
    speed_mps: float = 10.0,
    elements: Optional[Sequence[SynthElement]] = None,
    frames_per_shard: int = 10,
    min_range_m: float = 20.0,
    max_range_m: float = 80.0,
    lidar_max_range_m: float = 35.0,
    pixel_noise_px: float = 0.4,
    drop_rate: float = 0.03,
    no_pose_frame: Optional[int] = 14,
    one_frame_scene: bool = True,
    stable_ids: bool = False,
) -> SynthLog:
    """Write the synthetic log (see the module docstring); returns where everything is."""
    out_dir = Path(out_dir)
    elements = tuple(elements) if elements is not None else default_elements()
    rng = np.random.default_rng([seed, 8])
    world_SE3_road = SE3(rotation_from_rpy(0.0, 0.0, 0.7), np.array([512.3, 1733.1, 3.0]))
    cam = dict(fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2])
    bias: dict[int, float] = {}
    events = {(e.element_id, ev[0]) for e in elements for ev in (e.switch, e.flicker) if ev is not None}

    def frame_obs(
        frame_i: int, t_cam_s: float, t_lidar_s: float, elems: Sequence[SynthElement], drop: float
    ) -> tuple[dict, list, list]:
        world_SE3_ego_cam = world_SE3_road.compose(_road_SE3_ego(t_cam_s, speed_mps))
        world_SE3_ego_lidar = world_SE3_road.compose(_road_SE3_ego(t_lidar_s, speed_mps))
        world_SE3_cam = world_SE3_ego_cam.compose(EGO_SE3_CAM)
        cam_SE3_world = world_SE3_cam.inverse()
        lidar_SE3_cam = world_SE3_ego_lidar.compose(EGO_SE3_LIDAR).inverse().compose(world_SE3_cam)
        tes, truth = [], []
        for e in elems:
            c_world = world_SE3_road.transform_points(np.asarray(e.position_road_m, dtype=np.float64))
            c_cam = cam_SE3_world.transform_points(c_world)
            r = float(np.linalg.norm(c_cam))
            if not (min_range_m <= r <= max_range_m) or c_cam[2] <= 1.0:
                continue
            pts = cam_SE3_world.transform_points(world_SE3_road.transform_points(_outline_road(e)))
            u = cam["fx"] * pts[:, 0] / pts[:, 2] + cam["cx"]
            v = cam["fy"] * pts[:, 1] / pts[:, 2] + cam["cy"]
            box = np.array([u.min(), v.min(), u.max(), v.max()]) + rng.normal(0.0, pixel_noise_px, 4)
            if box[0] < 2 or box[1] < 2 or box[2] > WIDTH_PX - 2 or box[3] > HEIGHT_PX - 2:
                continue
            if (e.element_id, frame_i) not in events and rng.random() < drop:
                continue
            uc, vc = 0.5 * (box[0] + box[2]), 0.5 * (box[1] + box[3])
            z_true = float(c_cam[2])
            if e.element_id not in bias:
                bias[e.element_id] = float(rng.normal(0.0, 0.04))
            ref = z_true * max(0.2, 1.0 + bias[e.element_id] + rng.normal(0.0, _mono_sigma_rel(r)))
            depth, source, n_support, lidar_depth, n_lidar = ref, "mono", 0, None, 0
            if e.lidar and r <= lidar_max_range_m and rng.random() < 0.9:
                n_lidar = int(np.clip(4000.0 / r**2, 1, 40))
                lidar_depth = z_true + (rng.uniform(2.5, 8.0) if rng.random() < 0.08 else rng.normal(0.0, 0.02))
                if abs(lidar_depth - ref) <= max(_TOL_ABS_M, _TOL_REL * ref):
                    depth, source, n_support = lidar_depth, "lidar", n_lidar
            p_cam = np.array([(uc - cam["cx"]) / cam["fx"] * depth, (vc - cam["cy"]) / cam["fy"] * depth, depth])
            p_ego = EGO_SE3_CAM.transform_points(p_cam)
            p_lidar = lidar_SE3_cam.transform_points(p_cam)
            cls = e.observed_class(frame_i)
            info = te_class(cls)
            te_id = f"e{e.element_id}" if stable_ids else str(len(tes))
            tes.append(
                TrafficElement3D(
                    te_id=te_id,
                    camera=CAMERA,
                    class_id=cls,
                    class_name=info.name,
                    kind=info.kind,
                    score=1.0,
                    box=Box2D(*(float(b) for b in box)),
                    center_u_px=float(uc),
                    center_v_px=float(vc),
                    depth_m=float(depth),
                    depth_source=source,
                    reference_depth_m=float(ref),
                    reference_source="synthetic-mono",
                    lidar_depth_m=None if lidar_depth is None else float(lidar_depth),
                    num_lidar_points=n_lidar,
                    num_support_points=n_support,
                    center_cam_m=tuple(float(x) for x in p_cam),
                    center_lidar_m=tuple(float(x) for x in p_lidar),
                    center_ego_m=tuple(float(x) for x in p_ego),
                )
            )
            truth.append(
                {
                    "te_id": te_id,
                    "element_id": e.element_id,
                    "class_id": cls,
                    "true_class_id": e.true_class(frame_i),
                    "kind": e.kind,
                    "center_world_m": c_world.tolist(),
                    "center_ego_m": EGO_SE3_CAM.transform_points(c_cam).tolist(),
                    "center_cam_m": c_cam.tolist(),
                    "depth_m": z_true,
                    "range_m": r,
                    "depth_source": source,
                }
            )
        poses = {"world_SE3_ego_cam": world_SE3_ego_cam, "world_SE3_ego_lidar": world_SE3_ego_lidar}
        return poses, tes, truth

    scenes = []
    specs = [("scene-0001", frames, elements, drop_rate)]
    if one_frame_scene:
        specs.append(("scene-0002", 1, (SynthElement(100, 2, (32.0, -3.0, 5.0)), SynthElement(101, 9, (28.0, 4.5, 2.4))), 0.0))
    for s, (name, n_frames, elems, drop) in enumerate(specs):
        sc = {
            "name": name,
            "token": _token(seed, "scene", s),
            "log_token": _token(seed, "log", s),
            "log": f"synth-log-{seed}-{s}",
            "frames": [],
        }
        for i in range(n_frames):
            t_lidar_us = T0_US + s * 60_000_000 + i * FRAME_INTERVAL_US
            t_cam_us = t_lidar_us - CAMERA_LEAD_US
            poses, tes, truth = frame_obs(
                i, (t_cam_us - T0_US - s * 60_000_000) / 1e6, (t_lidar_us - T0_US - s * 60_000_000) / 1e6, elems, drop
            )
            token = _token(seed, "sample", s, i)
            sc["frames"].append(
                {
                    "token": token,
                    "t_lidar_us": t_lidar_us,
                    "t_cam_us": t_cam_us,
                    "tes": tes,
                    "truth": truth,
                    "image_path": f"samples/{CAMERA}/{sc['log']}__{CAMERA}__{t_cam_us}.jpg",
                    "lidar_path": f"samples/{LIDAR}/{sc['log']}__{LIDAR}__{t_lidar_us}.pcd.bin",
                    "no_pose": s == 0 and no_pose_frame == i,
                    **poses,
                }
            )
        scenes.append(sc)

    dataroot = out_dir / "nuscenes"
    _write_tables(dataroot, scenes, seed)
    records, truth_rows = [], []
    for sc in scenes:
        for f in sc["frames"]:
            pose = None if f["no_pose"] else tuple(float(x) for x in f["world_SE3_ego_cam"].matrix.reshape(-1))
            records.append(
                FrameRecord(
                    dataset="nuscenes",
                    log=sc["log"],
                    scene=sc["name"],
                    scene_token=sc["token"],
                    frame_token=f["token"],
                    timestamp_us=f["t_lidar_us"],
                    status="ok",
                    error=None,
                    cameras=(CameraRef(CAMERA, f["image_path"], f["t_cam_us"]),),
                    lidar_path=f["lidar_path"],
                    lidar_timestamp_us=f["t_lidar_us"],
                    world_SE3_ego=pose,
                    num_tes=len(f["tes"]),
                    tes=tuple(f["tes"]),
                )
            )
            for t in f["truth"]:
                truth_rows.append(
                    {"frame_token": f["token"], "scene_token": sc["token"], "frame_index": sc["frames"].index(f), **t}
                )
    run_dir = out_dir / "run"
    config = {
        "dataset": "nuscenes",
        "dataroot": str(dataroot),
        "version": None,
        "cameras": [CAMERA],
        "scenes": None,
        "frames_per_shard": frames_per_shard,
        "box_source": "synthetic",
    }
    config_hash = hashlib.sha256(json.dumps(config, sort_keys=True).encode()).hexdigest()[:16]
    paths = []
    for index, start in enumerate(range(0, len(records), frames_per_shard)):
        chunk = records[start : start + frames_per_shard]
        digest = hashlib.sha1((config_hash + "\n" + "\n".join(r.frame_token for r in chunk)).encode()).hexdigest()[:10]
        shard_id = f"nuscenes-{index:05d}-{digest}"
        paths.append(
            write_records(
                run_dir / "shards" / f"{shard_id}.parquet", chunk, FRAME_SCHEMA, config_hash, shard_id, {"config": config}
            )
        )
    (run_dir / "config.json").write_text(json.dumps({"config_hash": config_hash, "config": config}, indent=2) + "\n")
    (run_dir / "run.json").write_text(json.dumps({"config_hash": config_hash, "frames_planned": len(records)}, indent=2) + "\n")
    vec3 = pa.list_(pa.field("item", pa.float64(), nullable=False), 3)
    schema = pa.schema(
        [
            ("frame_token", pa.string()),
            ("scene_token", pa.string()),
            ("frame_index", pa.int64()),
            ("te_id", pa.string()),
            ("element_id", pa.int64()),
            ("class_id", pa.int64()),
            ("true_class_id", pa.int64()),
            ("kind", pa.string()),
            ("center_world_m", vec3),
            ("center_ego_m", vec3),
            ("center_cam_m", vec3),
            ("depth_m", pa.float64()),
            ("range_m", pa.float64()),
            ("depth_source", pa.string()),
        ]
    )
    truth_path = out_dir / "truth.parquet"
    pq.write_table(pa.Table.from_pylist(truth_rows, schema=schema), truth_path)
    return SynthLog(out_dir, run_dir, dataroot, truth_path, len(records), len(truth_rows), tuple(paths))


__all__ = ["SynthElement", "SynthLog", "default_elements", "synth_log", "LIGHT", "SIGN"]
