"""Bench2Drive (CARLA) routes: cameras, LiDAR and the native 3D traffic lights and signs.

Layout: ``<dataroot>/<route>/anno/%05d.json.gz`` (the dataroot may also be the release's ``v1``
folder's parent, or one route), ``<route>/camera/rgb_front/%05d.jpg`` (``rgb_front_left``,
``rgb_front_right``, ``rgb_back``, ``rgb_back_left``, ``rgb_back_right`` for the other
cameras) and ``<route>/lidar/%05d.laz``. Frames are the annotation files, at 10 Hz:
``timestamp_us = index * 100000`` from the route's start (the files carry no clock).

Frames, converted here
----------------------
CARLA's world and vehicle frames are left-handed: x forward, y right, z up. te-label's are
right-handed (ego: x forward, y left, z up), so every CARLA vector is mirrored in y,
``F = diag(1, -1, 1)``, and every CARLA transform ``M`` becomes ``F M F``:

- ``world_SE3_ego = F inv(world2ego) F`` (``world2ego`` of the ``ego_vehicle`` box); the internal
  world is CARLA's world mirrored in y.
- cameras: ``world2cam`` maps the CARLA world to the camera's own UE frame (x forward, y right,
  z up); OpenCV axes are ``[y, -z, x]`` of it (``C``), so ``cam_SE3_world = C world2cam F``.
  ``ego_SE3_cam = F cam2ego C^T`` (the mount). The camera's ego pose (``CameraView.world_SE3_ego``)
  is the one ``world2cam`` implies, ``world_SE3_cam inv(ego_SE3_cam)``, so the image geometry is
  exactly the recorded ``world2cam``; LiDAR reaches the camera through the ego pose of
  ``world2ego`` (the usual lidar -> ego -> world -> ego(camera) -> camera chain, which absorbs any
  difference between the two records).
- ``intrinsic`` is the 3x3 pinhole matrix (CARLA: ``f = w / (2 tan(fov / 2))``, centre ``(w/2, h/2)``);
  images are undistorted.
- LiDAR: the ``.laz`` points are already in the (left-handed) ego frame; they are read with laspy
  (lazrs) and mirrored in y, so the sweep's own frame is the internal ego frame
  (``ego_SE3_lidar`` = identity).

Native traffic elements (``Frame.metadata['bench2drive.traffic_elements']``, ``NativeTE``)
------------------------------------------------------------------------------------------
Boxes of class ``traffic_light`` and ``traffic_sign`` (``location``/``center``, ``rotation``
[pitch, roll, yaw] in degrees, ``extent`` half sizes, ``state``, ``affects_ego``, trigger volume,
``type_id``), converted to the internal world and the frame's ego frame.

Light state -> OpenLane-V2 class id: CARLA ``TrafficLightState`` Red (0) -> 1 ``red``,
Yellow (1) -> 3 ``yellow``, Green (2) -> 2 ``green``, Off (3) and Unknown (4) -> 0 ``unknown``
(integers or the names, any case, e.g. ``"Red"``, ``"TrafficLightState.Green"``).

Signs: CARLA's sign types (``traffic.stop``, ``traffic.yield``, ``traffic.speed_limit.*``,
warning props) have no counterpart among OpenLane-V2's nine sign classes (arrows: go_straight,
turn_left, ... slight_right), so they keep ``class_id = None``: they are listed in the metadata
but never become boxes or TEs.

A light faces its trigger volume (the stretch of lane it controls): ``facing_world`` is the unit
bird's-eye vector from its location to its ``trigger_volume_location``.

How the native TEs enter the shards: ``Bench2DriveBoxes`` projects each light's 3D box into a
camera (the bounding rectangle of its 8 projected corners, clipped to the image; kept when the
box is in front of the camera, within 80 m, at least 4 px tall, its centre in the image and,
when the facing is known, its face towards the camera); ``export_native_boxes`` (CLI
``te-label bench2drive-boxes``) writes those boxes as a boxes file (``te_id`` = the CARLA actor
id), which ``te-label run --dataset bench2drive --boxes`` lifts like any detector's output, and a
truth table of the native centres (``center_ego_m`` in the camera's ego frame, ``depth_m``) that
``te-label eval-3d`` compares the lifted elements against.

Topology: the per-frame files carry no lane geometry and no lane graph. The ego vehicle's
``road_id``/``section_id``/``lane_id`` name its lane (``bench2drive.ego_lane_id``) and a TE with
``affects_ego`` governs it; that is what the ``topo`` stage can use. The HD map
(``maps/<Town>_HD_map.npz``, a pickled object array) holds lane polylines and their connections
but is not read: loading it executes code, and its layout is not documented by the dataset.
"""

from __future__ import annotations

import functools
import gzip
import json
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np

from te_label.foundation.errors import DatasetError, FrameError
from te_label.foundation.geometry import SE3, GeometryError, PinholeCamera
from te_label.foundation.records import LIGHT, SIGN, Box2D, CameraView, Detection2D, Frame, FrameKey, LidarSweep
from te_label.io.datasets.metadata import META_B2D_EGO_LANE, META_B2D_TES

CAMERA_FOLDERS = {
    "CAM_FRONT": "rgb_front",
    "CAM_FRONT_LEFT": "rgb_front_left",
    "CAM_FRONT_RIGHT": "rgb_front_right",
    "CAM_BACK": "rgb_back",
    "CAM_BACK_LEFT": "rgb_back_left",
    "CAM_BACK_RIGHT": "rgb_back_right",
}
LIDAR_NAME = "LIDAR_TOP"
FRAME_INTERVAL_US = 100_000  # 10 Hz
FLIP_Y = np.diag([1.0, -1.0, 1.0])  # CARLA (left-handed) <-> internal (right-handed)
CV_FROM_UE = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])  # [y, -z, x]
META_ANNO_PATH = "bench2drive.anno_path"
META_UNMAPPED = "bench2drive.unmapped_signs"

# CARLA TrafficLightState -> OpenLane-V2 attribute
LIGHT_STATE_CLASS = {"red": 1, "yellow": 3, "green": 2, "off": 0, "unknown": 0}
LIGHT_STATE_BY_INT = {0: "red", 1: "yellow", 2: "green", 3: "off", 4: "unknown"}

MAX_BOX_RANGE_M = 80.0
MIN_BOX_HEIGHT_PX = 4.0
MIN_DEPTH_M = 0.5

Vec3 = tuple[float, float, float]


def light_state(value: Any) -> str:
    """A CARLA light state (int or name) as one of red, yellow, green, off, unknown."""
    if isinstance(value, bool):
        raise ValueError(f"not a traffic light state: {value!r}")
    if isinstance(value, (int, np.integer)):
        try:
            return LIGHT_STATE_BY_INT[int(value)]
        except KeyError:
            raise ValueError(
                f"unknown CARLA traffic light state {value!r} (0 Red, 1 Yellow, 2 Green, 3 Off, 4 Unknown)"
            ) from None
    name = str(value).strip().split(".")[-1].lower()
    if name in LIGHT_STATE_CLASS:
        return name
    raise ValueError(f"unknown CARLA traffic light state {value!r}")


def carla_rotation_lh(pitch_deg: float, roll_deg: float, yaw_deg: float) -> np.ndarray:
    """The rotation matrix of a CARLA rotation in its left-handed frame (UE4: yaw about z, pitch
    about y, roll about x; the matrix of ``carla.Transform.get_matrix``)."""
    cy, sy = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    cp, sp = math.cos(math.radians(pitch_deg)), math.sin(math.radians(pitch_deg))
    cr, sr = math.cos(math.radians(roll_deg)), math.sin(math.radians(roll_deg))
    return np.array(
        [
            [cp * cy, cy * sp * sr - sy * cr, -cy * sp * cr - sy * sr],
            [cp * sy, sy * sp * sr + cy * cr, -sy * sp * cr + cy * sr],
            [sp, -cp * sr, cp * cr],
        ]
    )


def se3_from_lh(matrix_lh: np.ndarray) -> SE3:
    """A CARLA (left-handed) 4x4 rigid transform as an internal (right-handed) ``SE3``: ``F M F``."""
    m = np.asarray(matrix_lh, dtype=np.float64)
    if m.shape != (4, 4):
        raise GeometryError(f"expected a 4x4 matrix, got shape {m.shape}")
    return SE3(FLIP_Y @ m[:3, :3] @ FLIP_Y, FLIP_Y @ m[:3, 3])


def _vec(v: np.ndarray) -> Vec3:
    return (float(v[0]), float(v[1]), float(v[2]))


@dataclass(frozen=True, eq=False)
class NativeTE:
    """A Bench2Drive light or sign in te-label's frames (see the module docstring)."""

    te_id: str
    kind: str  # traffic_light | road_sign
    class_id: Optional[int]  # OpenLane-V2 class; None for signs without a counterpart
    type_id: str
    state: Optional[str]  # lights: red | yellow | green | off | unknown
    affects_ego: bool
    center_world_m: Vec3
    center_ego_m: Vec3  # ego frame of the frame's ego pose (world2ego)
    half_size_m: Vec3
    world_R_te: np.ndarray  # internal world
    facing_world: Optional[tuple[float, float]]

    def corners_world_m(self) -> np.ndarray:
        s = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)
        return np.asarray(self.center_world_m) + (s * np.asarray(self.half_size_m)) @ self.world_R_te.T


def _find_routes(root: Path) -> list[Path]:
    routes = []
    for cand in [root, *sorted(p for p in root.iterdir() if p.is_dir())]:
        if (cand / "anno").is_dir():
            routes.append(cand)
        elif cand is not root:
            routes.extend(sorted(c for c in cand.iterdir() if c.is_dir() and (c / "anno").is_dir()))
    return sorted(set(routes))


def read_anno(path: Path, frame_token: str) -> dict:
    try:
        with gzip.open(path, "rt", encoding="utf-8") as fh:
            anno = json.load(fh)
    except FileNotFoundError:
        raise FrameError(frame_token, "Bench2Drive annotation is missing", path, "load") from None
    except (OSError, EOFError, ValueError) as exc:
        raise FrameError(frame_token, f"Bench2Drive annotation cannot be read: {exc}", path, "load") from None
    if not isinstance(anno, dict):
        raise FrameError(frame_token, "Bench2Drive annotation is not a JSON object", path, "load")
    return anno


def load_laz(path: Path, frame_token: str) -> np.ndarray:
    """A Bench2Drive sweep in the internal ego frame: (N, 3) float64 (CARLA ego mirrored in y)."""
    try:
        import laspy
    except ImportError as exc:  # pragma: no cover
        raise FrameError(
            frame_token, f"reading .laz needs laspy and lazrs ({exc}); install te-label[pointcloud]", path, "lidar"
        ) from None
    try:
        las = laspy.read(str(path))
    except FileNotFoundError:
        raise FrameError(frame_token, "LiDAR file is missing", path, "lidar") from None
    except Exception as exc:  # laspy raises its own error types for truncated/corrupt files
        raise FrameError(frame_token, f"LiDAR file cannot be read: {exc}", path, "lidar") from None
    pts = np.stack(
        [np.asarray(las.x, dtype=np.float64), -np.asarray(las.y, dtype=np.float64), np.asarray(las.z, dtype=np.float64)], axis=1
    )
    bad = ~np.all(np.isfinite(pts), axis=1)
    if bad.any():
        raise FrameError(frame_token, f"LiDAR file has {int(bad.sum())} non-finite points", path, "lidar")
    return pts


class Bench2DriveAdapter:
    name = "bench2drive"

    def __init__(
        self,
        dataroot: str | Path,
        version: str | None = None,
        cameras: Sequence[str] = ("CAM_FRONT",),
        scenes: Sequence[str] | None = None,
        **_: object,
    ) -> None:
        self.dataroot = Path(dataroot).expanduser().resolve()
        if not self.dataroot.is_dir():
            raise DatasetError(f"Bench2Drive dataroot does not exist: {self.dataroot}")
        self.cameras = tuple(cameras)
        unknown = [c for c in self.cameras if c not in CAMERA_FOLDERS]
        if unknown or not self.cameras:
            raise DatasetError(f"unknown Bench2Drive cameras {unknown or list(self.cameras)} (known: {sorted(CAMERA_FOLDERS)})")
        routes = _find_routes(self.dataroot)
        if scenes:
            missing = sorted(set(scenes) - {r.name for r in routes})
            if missing:
                raise DatasetError(f"{self.dataroot}: unknown Bench2Drive routes {missing}")
            routes = [r for r in routes if r.name in scenes]
        self._files: dict[str, tuple[Path, int]] = {}
        keys = []
        for route in routes:
            for p in sorted((route / "anno").glob("*.json.gz")):
                m = re.fullmatch(r"(\d+)\.json\.gz", p.name)
                if not m:
                    continue
                idx = int(m.group(1))
                token = f"{route.name}/{idx:05d}"
                self._files[token] = (p, idx)
                keys.append(FrameKey(self.name, route.name, route.name, route.name, token, idx * FRAME_INTERVAL_US))
        if not keys:
            raise DatasetError(f"not a Bench2Drive dataroot: no <route>/anno/<index>.json.gz under {self.dataroot}")
        keys.sort(key=lambda k: (k.scene, k.timestamp_us))
        self._keys = keys

    def frame_keys(self) -> list[FrameKey]:
        return list(self._keys)

    def load_frame(self, key: FrameKey) -> Frame:
        token = key.frame_token
        try:
            path, idx = self._files[token]
        except KeyError:
            raise FrameError(token, "not a frame of this Bench2Drive dataroot", self.dataroot, "load") from None
        route = path.parent.parent
        anno = read_anno(path, token)
        boxes = anno.get("bounding_boxes")
        if not isinstance(boxes, list):
            raise FrameError(token, "annotation has no bounding_boxes list", path, "load")
        ego = next((b for b in boxes if isinstance(b, dict) and b.get("class") == "ego_vehicle"), None)
        if ego is None or "world2ego" not in ego:
            raise FrameError(token, "annotation has no ego_vehicle box with world2ego", path, "load")
        try:
            world_SE3_ego = se3_from_lh(np.asarray(ego["world2ego"], dtype=np.float64)).inverse()
        except (GeometryError, TypeError, ValueError) as exc:
            raise FrameError(token, f"ego_vehicle world2ego is not a rigid transform: {exc}", path, "load") from None
        sensors = anno.get("sensors") or {}
        views = []
        for name in self.cameras:
            s = sensors.get(name)
            if not isinstance(s, dict):
                raise FrameError(token, f"annotation has no sensors.{name}", path, "load")
            try:
                K = np.asarray(s["intrinsic"], dtype=np.float64)
                cam2ego = np.asarray(s["cam2ego"], dtype=np.float64)
                world2cam = np.asarray(s["world2cam"], dtype=np.float64)
                if cam2ego.shape != (4, 4) or world2cam.shape != (4, 4):
                    raise ValueError(f"cam2ego {cam2ego.shape} and world2cam {world2cam.shape} must be 4x4")
                ego_SE3_cam = SE3(FLIP_Y @ cam2ego[:3, :3] @ CV_FROM_UE.T, FLIP_Y @ cam2ego[:3, 3])
                cam_SE3_world = SE3(CV_FROM_UE @ world2cam[:3, :3] @ FLIP_Y, CV_FROM_UE @ world2cam[:3, 3])
                width = int(s.get("image_size_x") or round(2 * K[0, 2]))
                height = int(s.get("image_size_y") or round(2 * K[1, 2]))
                camera = PinholeCamera.from_K(name, K, width, height, ego_SE3_cam)
            except (KeyError, TypeError, ValueError, GeometryError) as exc:
                raise FrameError(
                    token, f"sensors.{name} calibration (intrinsic, cam2ego, world2cam) is invalid: {exc}", path, "load"
                ) from None
            cam_world_SE3_ego = cam_SE3_world.inverse().compose(ego_SE3_cam.inverse())
            relpath = f"camera/{CAMERA_FOLDERS[name]}/{idx:05d}.jpg"
            views.append(
                CameraView(
                    camera=camera,
                    image_path=route / relpath,
                    image_relpath=f"{route.name}/{relpath}",
                    timestamp_us=key.timestamp_us,
                    world_SE3_ego=cam_world_SE3_ego,
                )
            )
        lidar_path = route / "lidar" / f"{idx:05d}.laz"
        lidar = None
        if lidar_path.exists() or LIDAR_NAME in sensors:
            lidar = LidarSweep(
                name=LIDAR_NAME,
                path=lidar_path,
                relpath=f"{route.name}/lidar/{idx:05d}.laz",
                timestamp_us=key.timestamp_us,
                ego_SE3_lidar=SE3.identity(),
                world_SE3_ego=world_SE3_ego,
                load=functools.partial(load_laz, lidar_path, token),
            )
        tes, unmapped = self._native_tes(boxes, world_SE3_ego, token, path)
        ego_lane = None
        if ego.get("road_id") is not None and ego.get("lane_id") is not None:
            parts = [ego.get("road_id"), ego.get("section_id"), ego.get("lane_id")]
            ego_lane = ":".join(str(p) for p in parts if p is not None)
        metadata = {
            META_ANNO_PATH: str(path),
            META_B2D_TES: tuple(tes),
            META_B2D_EGO_LANE: ego_lane,
            META_UNMAPPED: tuple(unmapped),
            "bench2drive.town": (re.search(r"Town\d+\w*?(?=_|$)", route.name) or [None])[0],
        }
        return Frame(key=key, cameras=tuple(views), lidar=lidar, metadata=metadata)

    @staticmethod
    def _native_tes(boxes: list, world_SE3_ego: SE3, token: str, path: Path) -> tuple[list[NativeTE], list[str]]:
        ego_SE3_world = world_SE3_ego.inverse()
        tes, unmapped = [], []
        for i, b in enumerate(boxes):
            if not isinstance(b, dict):
                continue
            cls = b.get("class")
            type_id = str(b.get("type_id", ""))
            is_light = cls == "traffic_light"
            is_sign = cls == "traffic_sign" or (cls != "traffic_light" and "stop" in type_id and type_id.startswith("traffic."))
            if not (is_light or is_sign):
                continue
            te_id = str(b.get("id", i))
            try:
                center_lh = np.asarray(b.get("center", b.get("location")), dtype=np.float64).reshape(3)
                extent = np.abs(np.asarray(b.get("extent", [0.0, 0.0, 0.0]), dtype=np.float64).reshape(3))
                pitch, roll, yaw = (float(v) for v in b.get("rotation", [0.0, 0.0, 0.0]))
                state = light_state(b["state"]) if is_light else None
            except (KeyError, TypeError, ValueError) as exc:
                raise FrameError(token, f"bounding_boxes[{i}] ({cls} {te_id}) is malformed: {exc}", path, "load") from None
            if not np.all(np.isfinite(center_lh)) or not np.all(np.isfinite(extent)):
                raise FrameError(token, f"bounding_boxes[{i}] ({cls} {te_id}) has non-finite location or extent", path, "load")
            center = FLIP_Y @ center_lh
            R = FLIP_Y @ carla_rotation_lh(pitch, roll, yaw) @ FLIP_Y
            facing = None
            trig = b.get("trigger_volume_location")
            if trig is not None:
                try:
                    d = FLIP_Y @ (
                        np.asarray(trig, dtype=np.float64).reshape(3)
                        - np.asarray(b.get("location", center_lh), dtype=np.float64).reshape(3)
                    )
                except (TypeError, ValueError):
                    d = np.zeros(3)
                n = float(np.linalg.norm(d[:2]))
                if n > 1e-3 and np.all(np.isfinite(d)):
                    facing = (float(d[0] / n), float(d[1] / n))
            class_id = LIGHT_STATE_CLASS[state] if is_light else None
            if not is_light:
                unmapped.append(te_id)
            tes.append(
                NativeTE(
                    te_id=te_id,
                    kind=LIGHT if is_light else SIGN,
                    class_id=class_id,
                    type_id=type_id,
                    state=state,
                    affects_ego=bool(b.get("affects_ego", False)),
                    center_world_m=_vec(center),
                    center_ego_m=_vec(ego_SE3_world.transform_points(center)),
                    half_size_m=_vec(extent),
                    world_R_te=R,
                    facing_world=facing,
                )
            )
        return tes, unmapped


@dataclass(frozen=True)
class ProjectedTE:
    te: NativeTE
    box: Box2D
    center_cam_m: Vec3
    center_ego_m: Vec3  # the camera's ego frame


def project_native(frame: Frame, camera: str = "CAM_FRONT") -> list[ProjectedTE]:
    """The frame's native lights as boxes in a camera (see the module docstring for the rules)."""
    view = frame.camera(camera)
    cam = view.camera
    world_SE3_cam = view.world_SE3_ego.compose(cam.ego_SE3_cam)
    cam_SE3_world = world_SE3_cam.inverse()
    ego_SE3_world = view.world_SE3_ego.inverse()
    cam_pos = world_SE3_cam.translation
    out = []
    for te in frame.metadata.get(META_B2D_TES, ()):
        if te.class_id is None:
            continue
        center_cam = cam_SE3_world.transform_points(np.asarray(te.center_world_m))
        if center_cam[2] <= MIN_DEPTH_M or np.linalg.norm(center_cam) > MAX_BOX_RANGE_M:
            continue
        if te.facing_world is not None:
            to_cam = cam_pos[:2] - np.asarray(te.center_world_m)[:2]
            if float(np.dot(te.facing_world, to_cam)) <= 0:
                continue  # seen from behind
        corners = cam_SE3_world.transform_points(te.corners_world_m())
        if np.any(corners[:, 2] <= MIN_DEPTH_M):
            continue
        uv, _ = cam.project_cam(corners)
        c_uv, _ = cam.project_cam(center_cam[None, :])
        if not cam.in_image(c_uv)[0]:
            continue
        x0, y0 = np.clip(uv.min(axis=0), 0, [cam.width_px, cam.height_px])
        x1, y1 = np.clip(uv.max(axis=0), 0, [cam.width_px, cam.height_px])
        if y1 - y0 < MIN_BOX_HEIGHT_PX or x1 - x0 <= 0:
            continue
        out.append(
            ProjectedTE(
                te,
                Box2D(float(x0), float(y0), float(x1), float(y1)),
                _vec(center_cam),
                _vec(ego_SE3_world.transform_points(np.asarray(te.center_world_m))),
            )
        )
    return out


class Bench2DriveBoxes:
    """A box source: the native lights of Bench2Drive frames projected into the cameras
    (``te_id`` = the CARLA actor id). Register as kind ``bench2drive`` in ``te_label.stages.detect``."""

    name = "bench2drive"

    def __init__(self, cameras: Sequence[str] = ("CAM_FRONT",), **_: object) -> None:
        self.cameras = tuple(cameras)

    def boxes_for(self, frame: Frame) -> Optional[list[Detection2D]]:
        if META_B2D_TES not in frame.metadata:
            return None
        return [
            Detection2D(cam, p.box, int(p.te.class_id), 1.0, p.te.te_id)
            for cam in self.cameras
            for p in project_native(frame, cam)
        ]


TRUTH_COLUMNS = (
    "frame_token",
    "scene_token",
    "camera",
    "te_id",
    "class_id",
    "state",
    "affects_ego",
    "x_min_px",
    "y_min_px",
    "x_max_px",
    "y_max_px",
    "center_world_m",
    "center_ego_m",
    "center_cam_m",
    "depth_m",
    "range_m",
)


def export_native_boxes(
    dataroot: str | Path, out_dir: str | Path, camera: str = "CAM_FRONT", scenes: Sequence[str] | None = None
) -> dict:
    """Write ``out_dir/boxes.jsonl`` (one row per projected light; a null-box row for a frame with
    none) and ``out_dir/truth.parquet`` (the native centres, for ``eval-3d``)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    adapter = Bench2DriveAdapter(dataroot, cameras=(camera,), scenes=scenes)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows, truth = [], {c: [] for c in TRUTH_COLUMNS}
    frames = 0
    for key in adapter.frame_keys():
        frame = adapter.load_frame(key)
        frames += 1
        projected = project_native(frame, camera)
        if not projected:
            rows.append(
                {"frame_token": key.frame_token, "camera": camera, "x_min": None, "y_min": None, "x_max": None, "y_max": None}
            )
        for p in projected:
            b = p.box
            rows.append(
                {
                    "frame_token": key.frame_token,
                    "camera": camera,
                    "x_min": b.x_min_px,
                    "y_min": b.y_min_px,
                    "x_max": b.x_max_px,
                    "y_max": b.y_max_px,
                    "class_id": int(p.te.class_id),
                    "score": 1.0,
                    "te_id": p.te.te_id,
                }
            )
            for col, val in zip(
                TRUTH_COLUMNS,
                (
                    key.frame_token,
                    key.scene_token,
                    camera,
                    p.te.te_id,
                    int(p.te.class_id),
                    p.te.state,
                    p.te.affects_ego,
                    b.x_min_px,
                    b.y_min_px,
                    b.x_max_px,
                    b.y_max_px,
                    list(p.te.center_world_m),
                    list(p.center_ego_m),
                    list(p.center_cam_m),
                    p.center_cam_m[2],
                    float(np.linalg.norm(p.center_ego_m)),
                ),
            ):
                truth[col].append(val)
    boxes_path = out / "boxes.jsonl"
    with boxes_path.open("w") as fh:
        for r in rows:
            fh.write(json.dumps(r) + "\n")
    vec3 = pa.list_(pa.float64(), 3)
    types = {
        "center_world_m": vec3,
        "center_ego_m": vec3,
        "center_cam_m": vec3,
        "class_id": pa.int64(),
        "affects_ego": pa.bool_(),
    }
    table = pa.table({c: pa.array(truth[c], type=types.get(c)) for c in TRUTH_COLUMNS})
    truth_path = out / "truth.parquet"
    pq.write_table(table, truth_path)
    return {"frames": frames, "boxes": table.num_rows, "boxes_path": str(boxes_path), "truth_path": str(truth_path)}


__all__ = [
    "Bench2DriveAdapter",
    "Bench2DriveBoxes",
    "NativeTE",
    "ProjectedTE",
    "project_native",
    "export_native_boxes",
    "light_state",
    "carla_rotation_lh",
    "se3_from_lh",
    "load_laz",
    "LIGHT_STATE_CLASS",
    "CAMERA_FOLDERS",
]
