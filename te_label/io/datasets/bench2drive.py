"""Bench2Drive (CARLA) routes: cameras, LiDAR and the native 3D traffic lights and signs.

Layout (Bench2Drive ``docs/anno.md``, "Data structure"): a route (clip) folder holds
``anno/%05d.json.gz``, ``camera/rgb_front/%05d.jpg`` (``rgb_front_left``, ``rgb_front_right``,
``rgb_back``, ``rgb_back_left``, ``rgb_back_right`` for the other cameras),
``camera/depth_<cam>/%05d.png`` and ``lidar/%05d.laz``. The dataroot may be the route itself or
any folder up to three levels above it: ``<clip>``, ``v1/<clip>``, ``v1/<Scenario>/<clip>``.
Frames are the annotation files, at 10 Hz: ``timestamp_us = index * 100000`` from the route's
start (the files carry no clock). A route is keyed by its path relative to the dataroot (its
name when it is the dataroot): frame tokens are ``<key>/<index:05d>``, so two clips of the same
name under different parents stay apart; two anno files of one index in a route (``00012.json.gz``
beside ``12.json.gz``; the collector writes ``f"{frame:05}.json.gz"``, ``tools/data_collect.py`` L820)
are a dataset error naming both, and two light/sign boxes of one actor ``id`` in a frame (CARLA
actor ids are unique) are that frame's error; recorded image and LiDAR paths are relative to the
dataroot. The town's HD map ``<Town>_HD_map.npz`` (town from the clip name) is found in the
nearest ``maps/`` folder among the route's parents, or in the folder the adapter's ``maps``
option names; without one the adapter works as before (see "Facing" and "Topology").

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

Every head: Bench2Drive's ``tools/data_collect.py`` (``get_bounding_boxes``, L1421-1438 at commit 7ec25d1)
matches each light actor to the one level box (``world.get_level_bbs(CityObjectLabel.TrafficLight)``)
nearest the actor within 20 m and removes it from the pool, so an anno carries one head per actor
and the other heads of a mast-arm light are not in the file. Where a light's entry carries
``light_boxes`` (a list of boxes with the same ``location``/``center``, ``rotation``, ``extent``
fields, world frame: e.g. ``carla.TrafficLight.get_light_boxes()`` recorded by a collector that
keeps them), each head becomes one element, ``te_id = "<actor id>.<k>"``, sharing the actor's
state, trigger volume and facing; otherwise the actor's one box is its element, ``te_id`` = the
actor id.

Light state -> OpenLane-V2 class id: CARLA ``TrafficLightState`` Red (0) -> 1 ``red``,
Yellow (1) -> 3 ``yellow``, Green (2) -> 2 ``green``, Off (3) and Unknown (4) -> 0 ``unknown``
(integers or the names, any case, e.g. ``"Red"``, ``"TrafficLightState.Green"``).

Signs: CARLA's sign types (``traffic.stop``, ``traffic.yield``, ``traffic.speed_limit.*``,
warning props) have no counterpart among OpenLane-V2's nine sign classes (arrows: go_straight,
turn_left, ... slight_right), so they keep ``class_id = None``: they are listed in the metadata
but never become boxes or TEs.

Facing (``facing_world``, ``facing_source``): with the HD map, a light faces the traffic of the
lane it controls: the opposite of that lane's driving direction at its stop line, the lane found
from the light's ``trigger_volume_location`` (``bench2drive_map.TownMap.stop_lanes``;
``hd_map``). Without a map, the proxy is the bird's-eye direction from the head to its trigger
volume (``trigger_volume``), which only tells the side the face is on.

How the native TEs enter the shards: ``Bench2DriveBoxes`` / ``project_native`` projects each
head's 3D box into a camera (the bounding rectangle of its 8 projected corners, clipped to the
image) and keeps it when the box is in front of the camera, within 80 m, at least 4 px tall, its
centre in the image, its face turned towards the camera (HD-map facing: within
``max_facing_deg``, default 60 degrees, of the direction to the camera; the proxy: within 90) and
at least ``min_visible_fraction`` (default 0.3) of its box unhidden in the clip's depth image
(``bench2drive_visibility``; 0 skips the test). ``export_native_boxes`` (CLI
``te-label bench2drive-boxes``) writes those boxes as a boxes file, which
``te-label run --dataset bench2drive --boxes`` lifts like any detector's output, and a truth
table of the native centres (``center_ego_m`` in the camera's ego frame, ``depth_m``, the visible
fraction and facing angle) that ``te-label eval-3d`` compares the lifted elements against; the
lights left out are counted by reason.

Topology (``bench2drive.map_graph``, ``te_label.stages.topo.sources.graph_from_bench2drive``): with the
HD map, the frame's centerlines within ``map_range_m`` (50 m) in the ego frame, LCLC from the
map's ``Topology``, the ego lane from the ego box's ``road_id``/``lane_id`` and LCTE from each
light's trigger volume to the lanes ending at its stop line (``bench2drive_map``), whether or not
upstream set ``affects_ego`` (it does for one light only, and not while the ego waits at it).
Without a map: the ego vehicle's ``road_id``/``section_id``/``lane_id`` name its lane
(``bench2drive.ego_lane_id``) and a TE with ``affects_ego`` governs it; no centerlines.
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
from te_label.io.datasets.bench2drive_map import DEFAULT_RANGE_M, bev_angle_deg, load_town_map
from te_label.io.datasets.bench2drive_visibility import read_depth_png, visible_fraction
from te_label.io.datasets.metadata import META_B2D_EGO_LANE, META_B2D_MAP_GRAPH, META_B2D_TES
from te_label.io.datasets.values import duplicate_token

CAMERA_FOLDERS = {
    "CAM_FRONT": "rgb_front",
    "CAM_FRONT_LEFT": "rgb_front_left",
    "CAM_FRONT_RIGHT": "rgb_front_right",
    "CAM_BACK": "rgb_back",
    "CAM_BACK_LEFT": "rgb_back_left",
    "CAM_BACK_RIGHT": "rgb_back_right",
}
DEPTH_FOLDERS = {cam: folder.replace("rgb_", "depth_") for cam, folder in CAMERA_FOLDERS.items()}
LIDAR_NAME = "LIDAR_TOP"
FRAME_INTERVAL_US = 100_000  # 10 Hz
FLIP_Y = np.diag([1.0, -1.0, 1.0])  # CARLA (left-handed) <-> internal (right-handed)
CV_FROM_UE = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])  # [y, -z, x]
META_ANNO_PATH = "bench2drive.anno_path"
META_UNMAPPED = "bench2drive.unmapped_signs"
META_DEPTH_PATHS = "bench2drive.depth_paths"  # camera -> camera/depth_<cam>/%05d.png
META_MAP_PATH = "bench2drive.map_path"  # the town's HD map file, or None
FACING_HD_MAP = "hd_map"  # opposite the driving direction of the lane the light controls
FACING_TRIGGER = "trigger_volume"  # proxy: from the head towards its trigger volume

# CARLA TrafficLightState -> OpenLane-V2 attribute
LIGHT_STATE_CLASS = {"red": 1, "yellow": 3, "green": 2, "off": 0, "unknown": 0}
LIGHT_STATE_BY_INT = {0: "red", 1: "yellow", 2: "green", 3: "off", 4: "unknown"}

MAX_BOX_RANGE_M = 80.0
MIN_BOX_HEIGHT_PX = 4.0
MIN_DEPTH_M = 0.5
MIN_VISIBLE_FRACTION = 0.3  # of the box's pixels not hidden by something nearer in the depth image
MAX_FACING_DEG = 60.0  # between the light's face (HD-map facing) and the direction to the camera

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
    facing_world: Optional[tuple[float, float]]  # unit bird's-eye vector the light faces (internal world)
    actor_id: str = ""  # the CARLA actor; te_id is it, or "<actor_id>.<head_index>" for an actor with several heads
    head_index: int = 0
    num_heads: int = 1
    trigger_world_m: Optional[Vec3] = None  # trigger volume location, internal world
    facing_source: Optional[str] = None  # hd_map | trigger_volume | None (unknown)

    def corners_world_m(self) -> np.ndarray:
        s = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)
        return np.asarray(self.center_world_m) + (s * np.asarray(self.half_size_m)) @ self.world_R_te.T


ROUTE_SEARCH_DEPTH = 3  # dataroot / v1 / <Scenario> / <clip>


def _find_routes(root: Path) -> list[Path]:
    """Route folders (those holding ``anno/``) at or below ``root``, at most ``ROUTE_SEARCH_DEPTH``
    levels down: the root itself, ``<clip>``, ``v1/<clip>``, ``v1/<Scenario>/<clip>`` (the nested
    layout of Bench2Drive ``docs/anno.md``, "Data structure": ``scenario_name/Town[id]_weather[id]_route[id]/anno``)."""
    routes: list[Path] = []
    frontier = [root]
    for _ in range(ROUTE_SEARCH_DEPTH + 1):
        nxt = []
        for d in frontier:
            if (d / "anno").is_dir():
                routes.append(d)  # a route: not searched further
                continue
            try:
                nxt.extend(sorted(c for c in d.iterdir() if c.is_dir() and not c.name.startswith(".")))
            except OSError:
                continue
        frontier = nxt
    return sorted(set(routes))


def route_key(dataroot: Path, route: Path) -> str:
    """A route's key: its path relative to the dataroot (posix), or its name when it is the dataroot.
    Frame tokens are ``<key>/<index:05d>``, so same-named clips under different parents stay apart."""
    rel = route.relative_to(dataroot).as_posix()
    return route.name if rel in ("", ".") else rel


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
    """Bench2Drive routes (see the module docstring). ``maps``: the folder of ``<Town>_HD_map.npz``
    (default: the nearest ``maps/`` among the route's parents, see ``map_path``);
    ``map_range_m``: the radius of the centerlines kept per frame."""

    name = "bench2drive"

    def __init__(
        self,
        dataroot: str | Path,
        version: str | None = None,
        cameras: Sequence[str] = ("CAM_FRONT",),
        scenes: Sequence[str] | None = None,
        maps: str | Path | None = None,
        map_range_m: float = DEFAULT_RANGE_M,
        **_: object,
    ) -> None:
        self.dataroot = Path(dataroot).expanduser().resolve()
        if not self.dataroot.is_dir():
            raise DatasetError(f"Bench2Drive dataroot does not exist: {self.dataroot}")
        self.cameras = tuple(cameras)
        unknown = [c for c in self.cameras if c not in CAMERA_FOLDERS]
        if unknown or not self.cameras:
            raise DatasetError(f"unknown Bench2Drive cameras {unknown or list(self.cameras)} (known: {sorted(CAMERA_FOLDERS)})")
        self.maps = None if maps is None else Path(maps).expanduser().resolve()
        if self.maps is not None and not self.maps.is_dir():
            raise DatasetError(f"Bench2Drive maps folder does not exist: {self.maps}")
        self.map_range_m = float(map_range_m)
        routes = _find_routes(self.dataroot)
        if scenes:
            wanted = set(scenes)
            found = {route_key(self.dataroot, r) for r in routes} | {r.name for r in routes}
            missing = sorted(wanted - found)
            if missing:
                raise DatasetError(f"{self.dataroot}: unknown Bench2Drive routes {missing}")
            routes = [r for r in routes if r.name in wanted or route_key(self.dataroot, r) in wanted]
        self._files: dict[str, tuple[Path, int]] = {}
        keys = []
        for route in routes:
            rkey = route_key(self.dataroot, route)
            for p in sorted((route / "anno").glob("*.json.gz")):
                m = re.fullmatch(r"(\d+)\.json\.gz", p.name)
                if not m:
                    continue
                idx = int(m.group(1))
                token = f"{rkey}/{idx:05d}"
                if token in self._files:  # data_collect.py L820 writes f"{frame:05}.json.gz": one file per frame
                    raise duplicate_token(p, "frame", token, self._files[token][0], "remove one of the anno files")
                self._files[token] = (p, idx)
                keys.append(FrameKey(self.name, rkey, rkey, rkey, token, idx * FRAME_INTERVAL_US))
        if not keys:
            raise DatasetError(f"not a Bench2Drive dataroot: no <route>/anno/<index>.json.gz under {self.dataroot}")
        keys.sort(key=lambda k: (k.scene, k.timestamp_us))
        self._keys = keys

    def frame_keys(self) -> list[FrameKey]:
        return list(self._keys)

    def _relpath(self, route: Path, rel: str) -> str:
        """A path under the route, relative to the dataroot."""
        return (route / rel).relative_to(self.dataroot).as_posix()

    def map_path(self, route: Path, town: Optional[str]) -> Optional[Path]:
        """``<Town>_HD_map.npz`` for a route: in ``maps`` when given, else in the nearest ``maps/``
        folder among the route's parents (up to ``ROUTE_SEARCH_DEPTH + 1`` levels up: the folder
        above ``v1/<Scenario>/<clip>``, whatever the dataroot); None when absent."""
        if not town:
            return None
        name = f"{town}_HD_map.npz"
        if self.maps is not None:
            return self.maps / name if (self.maps / name).is_file() else None
        for d in list(route.parents)[: ROUTE_SEARCH_DEPTH + 1]:
            if (d / "maps" / name).is_file():
                return d / "maps" / name
        return None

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
        depth_paths = {}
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
                    image_relpath=self._relpath(route, relpath),
                    timestamp_us=key.timestamp_us,
                    world_SE3_ego=cam_world_SE3_ego,
                )
            )
            depth_paths[name] = route / "camera" / DEPTH_FOLDERS[name] / f"{idx:05d}.png"
        lidar_path = route / "lidar" / f"{idx:05d}.laz"
        lidar = None
        if lidar_path.exists() or LIDAR_NAME in sensors:
            lidar = LidarSweep(
                name=LIDAR_NAME,
                path=lidar_path,
                relpath=self._relpath(route, f"lidar/{idx:05d}.laz"),
                timestamp_us=key.timestamp_us,
                ego_SE3_lidar=SE3.identity(),
                world_SE3_ego=world_SE3_ego,
                load=functools.partial(load_laz, lidar_path, token),
            )
        town = (re.search(r"Town\d+\w*?(?=_|$)", route.name) or [None])[0]
        map_path = self.map_path(route, town)
        town_map = None
        if map_path is not None:
            try:
                town_map = load_town_map(map_path)
            except DatasetError as exc:
                raise FrameError(token, str(exc), map_path, "load") from None
        tes, unmapped = self._native_tes(boxes, world_SE3_ego, token, path, town_map)
        ego_lane = None
        if ego.get("road_id") is not None and ego.get("lane_id") is not None:
            parts = [ego.get("road_id"), ego.get("section_id"), ego.get("lane_id")]
            ego_lane = ":".join(str(p) for p in parts if p is not None)
        metadata = {
            META_ANNO_PATH: str(path),
            META_B2D_TES: tuple(tes),
            META_B2D_EGO_LANE: ego_lane,
            META_UNMAPPED: tuple(unmapped),
            "bench2drive.town": town,
            META_DEPTH_PATHS: depth_paths,
            META_MAP_PATH: None if map_path is None else str(map_path),
            "bench2drive.speed_mps": anno.get("speed"),
        }
        if town_map is not None:
            try:
                ego_ids = (
                    (int(ego["road_id"]), int(ego["lane_id"]))
                    if ego.get("road_id") is not None and ego.get("lane_id") is not None
                    else None
                )
            except (TypeError, ValueError):
                ego_ids = None
            actors: dict[str, tuple[list[str], Optional[np.ndarray]]] = {}
            for te in tes:
                if te.kind == LIGHT:
                    entry = actors.setdefault(
                        te.actor_id, ([], None if te.trigger_world_m is None else np.asarray(te.trigger_world_m))
                    )
                    entry[0].append(te.te_id)
            metadata[META_B2D_MAP_GRAPH] = town_map.frame_graph(
                world_SE3_ego.inverse(), world_SE3_ego.translation, ego_ids, actors.values(), self.map_range_m
            )
        return Frame(key=key, cameras=tuple(views), lidar=lidar, metadata=metadata)

    @staticmethod
    def _native_tes(
        boxes: list, world_SE3_ego: SE3, token: str, path: Path, town_map: Any = None
    ) -> tuple[list[NativeTE], list[str]]:
        ego_SE3_world = world_SE3_ego.inverse()
        tes, unmapped = [], []
        actor_at: dict[str, int] = {}  # actor id -> its box's index (a light's or sign's id is unique in a frame)
        for i, b in enumerate(boxes):
            if not isinstance(b, dict):
                continue
            cls = b.get("class")
            type_id = str(b.get("type_id", ""))
            is_light = cls == "traffic_light"
            is_sign = cls == "traffic_sign" or (cls != "traffic_light" and "stop" in type_id and type_id.startswith("traffic."))
            if not (is_light or is_sign):
                continue
            actor_id = str(b.get("id", i))
            # the id is the CARLA actor's (npc_id = str(npc.id), data_collect.py L1439 and L1456 for lights, L1516
            # for signs), unique in a world: a second box of one id would give two elements of one te_id
            first = actor_at.setdefault(actor_id, i) if "id" in b else i
            if first != i:
                raise FrameError(
                    token,
                    f"bounding_boxes[{i}] ({cls}) has actor id {actor_id}, the id of bounding_boxes[{first}] "
                    "(an actor id appears more than once in the frame)",
                    path,
                    "load",
                )
            # heads: the actor's light boxes where the anno carries them (``light_boxes``), else the one
            # box Bench2Drive matched to the actor (tools/data_collect.py L1428-1438: the nearest
            # level box of CityObjectLabel.TrafficLight within 20 m, removed from the pool)
            heads = b.get("light_boxes") if is_light else None
            if heads is not None and (not isinstance(heads, list) or not heads or not all(isinstance(h, dict) for h in heads)):
                raise FrameError(
                    token, f"bounding_boxes[{i}] ({cls} {actor_id}): light_boxes must be a non-empty list of boxes", path, "load"
                )
            head_boxes = heads if heads else [b]
            try:
                state = light_state(b["state"]) if is_light else None
                trig = b.get("trigger_volume_location")
                trig_lh = None if trig is None else np.asarray(trig, dtype=np.float64).reshape(3)
            except (KeyError, TypeError, ValueError) as exc:
                raise FrameError(token, f"bounding_boxes[{i}] ({cls} {actor_id}) is malformed: {exc}", path, "load") from None
            trig_world = None if trig_lh is None or not np.all(np.isfinite(trig_lh)) else FLIP_Y @ trig_lh
            lane_facing = None
            if is_light and town_map is not None and trig_world is not None:
                _, lane_dir = town_map.stop_lanes(trig_world)
                if (
                    lane_dir is not None
                ):  # a light faces the traffic of the lane it controls (its stop line: data_collect.py L944-958)
                    lane_facing = (float(-lane_dir[0]), float(-lane_dir[1]))
            class_id = LIGHT_STATE_CLASS[state] if is_light else None
            if not is_light:
                unmapped.append(actor_id)
            for k, hb in enumerate(head_boxes):
                te_id = actor_id if len(head_boxes) == 1 else f"{actor_id}.{k}"
                try:
                    center_lh = np.asarray(hb.get("center", hb.get("location")), dtype=np.float64).reshape(3)
                    extent = np.abs(np.asarray(hb.get("extent", [0.0, 0.0, 0.0]), dtype=np.float64).reshape(3))
                    pitch, roll, yaw = (float(v) for v in hb.get("rotation", [0.0, 0.0, 0.0]))
                except (KeyError, TypeError, ValueError) as exc:
                    raise FrameError(
                        token, f"bounding_boxes[{i}] ({cls} {actor_id}) head {k} is malformed: {exc}", path, "load"
                    ) from None
                if not np.all(np.isfinite(center_lh)) or not np.all(np.isfinite(extent)):
                    raise FrameError(
                        token, f"bounding_boxes[{i}] ({cls} {actor_id}) head {k} has non-finite location or extent", path, "load"
                    )
                center = FLIP_Y @ center_lh
                R = FLIP_Y @ carla_rotation_lh(pitch, roll, yaw) @ FLIP_Y
                facing, facing_source = lane_facing, (FACING_HD_MAP if lane_facing is not None else None)
                if facing is None and trig_world is not None:
                    d = trig_world - center
                    n = float(np.linalg.norm(d[:2]))
                    if n > 1e-3:
                        facing, facing_source = (float(d[0] / n), float(d[1] / n)), FACING_TRIGGER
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
                        actor_id=actor_id,
                        head_index=k,
                        num_heads=len(head_boxes),
                        trigger_world_m=None if trig_world is None else _vec(trig_world),
                        facing_source=facing_source,
                    )
                )
        return tes, unmapped


@dataclass(frozen=True)
class ProjectedTE:
    te: NativeTE
    box: Box2D
    center_cam_m: Vec3
    center_ego_m: Vec3  # the camera's ego frame
    visible_fraction: Optional[float] = None  # None: not tested (threshold 0)
    facing_angle_deg: Optional[float] = None  # between the light's face and the direction to the camera


DROP_BEHIND, DROP_FACING, DROP_OUTSIDE, DROP_OCCLUDED = "behind_or_far", "facing_away", "outside_image", "occluded"
DROP_REASONS = (DROP_BEHIND, DROP_FACING, DROP_OUTSIDE, DROP_OCCLUDED)


def project_native(
    frame: Frame,
    camera: str = "CAM_FRONT",
    min_visible_fraction: float = MIN_VISIBLE_FRACTION,
    max_facing_deg: float = MAX_FACING_DEG,
    dropped: Optional[dict[str, int]] = None,
) -> list[ProjectedTE]:
    """The frame's native lights (every head) as boxes in a camera (see the module docstring for
    the rules). ``dropped`` (optional) counts the lights left out, by reason (``DROP_REASONS``)."""
    view = frame.camera(camera)
    cam = view.camera
    world_SE3_cam = view.world_SE3_ego.compose(cam.ego_SE3_cam)
    cam_SE3_world = world_SE3_cam.inverse()
    ego_SE3_world = view.world_SE3_ego.inverse()
    cam_pos = world_SE3_cam.translation
    depth = None
    out = []

    def drop(reason: str) -> None:
        if dropped is not None:
            dropped[reason] = dropped.get(reason, 0) + 1

    for te in frame.metadata.get(META_B2D_TES, ()):
        if te.class_id is None:
            continue
        center_cam = cam_SE3_world.transform_points(np.asarray(te.center_world_m))
        if center_cam[2] <= MIN_DEPTH_M or np.linalg.norm(center_cam) > MAX_BOX_RANGE_M:
            drop(DROP_BEHIND)
            continue
        angle = None
        if te.facing_world is not None:
            to_cam = cam_pos[:2] - np.asarray(te.center_world_m)[:2]
            angle = bev_angle_deg(np.asarray(te.facing_world), to_cam)
            # the HD map's lane direction is the light's facing: the angle limit applies; the
            # trigger-volume proxy is only good for a side (its face within 90 degrees)
            limit = max_facing_deg if te.facing_source == FACING_HD_MAP else 90.0
            if not math.isnan(angle) and angle >= limit:
                drop(DROP_FACING)
                continue
        corners = cam_SE3_world.transform_points(te.corners_world_m())
        if np.any(corners[:, 2] <= MIN_DEPTH_M):
            drop(DROP_BEHIND)
            continue
        uv, _ = cam.project_cam(corners)
        c_uv, _ = cam.project_cam(center_cam[None, :])
        if not cam.in_image(c_uv)[0]:
            drop(DROP_OUTSIDE)
            continue
        x0, y0 = np.clip(uv.min(axis=0), 0, [cam.width_px, cam.height_px])
        x1, y1 = np.clip(uv.max(axis=0), 0, [cam.width_px, cam.height_px])
        if y1 - y0 < MIN_BOX_HEIGHT_PX or x1 - x0 <= 0:
            drop(DROP_OUTSIDE)
            continue
        fraction = None
        if min_visible_fraction > 0:
            if depth is None:
                path = (frame.metadata.get(META_DEPTH_PATHS) or {}).get(camera)
                if path is None:
                    raise FrameError(
                        frame.key.frame_token, f"no depth image path for {camera}", frame.metadata.get(META_ANNO_PATH), "boxes"
                    )
                depth = read_depth_png(Path(path), frame.key.frame_token, cam.width_px, cam.height_px)
            u0, v0 = uv.min(axis=0)
            u1, v1 = uv.max(axis=0)
            fraction = visible_fraction((float(u0), float(v0), float(u1), float(v1)), float(corners[:, 2].min()), depth)
            if fraction < min_visible_fraction:
                drop(DROP_OCCLUDED)
                continue
        out.append(
            ProjectedTE(
                te,
                Box2D(float(x0), float(y0), float(x1), float(y1)),
                _vec(center_cam),
                _vec(ego_SE3_world.transform_points(np.asarray(te.center_world_m))),
                fraction,
                angle,
            )
        )
    return out


class Bench2DriveBoxes:
    """A box source: the native lights of Bench2Drive frames projected into the cameras
    (``te_id`` = the CARLA actor id, ``<actor>.<head>`` for an actor with several heads)."""

    name = "bench2drive"

    def __init__(
        self,
        cameras: Sequence[str] = ("CAM_FRONT",),
        min_visible_fraction: float = MIN_VISIBLE_FRACTION,
        max_facing_deg: float = MAX_FACING_DEG,
        **_: object,
    ) -> None:
        self.cameras = tuple(cameras)
        self.min_visible_fraction = float(min_visible_fraction)
        self.max_facing_deg = float(max_facing_deg)

    def boxes_for(self, frame: Frame) -> Optional[list[Detection2D]]:
        if META_B2D_TES not in frame.metadata:
            return None
        return [
            Detection2D(cam, p.box, int(p.te.class_id), 1.0, p.te.te_id)
            for cam in self.cameras
            for p in project_native(frame, cam, self.min_visible_fraction, self.max_facing_deg)
        ]


TRUTH_COLUMNS = (
    "frame_token",
    "scene_token",
    "camera",
    "te_id",
    "actor_id",
    "head_index",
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
    "visible_fraction",
    "facing_angle_deg",
    "facing_source",
)


def export_native_boxes(
    dataroot: str | Path,
    out_dir: str | Path,
    camera: str = "CAM_FRONT",
    scenes: Sequence[str] | None = None,
    min_visible_fraction: float = MIN_VISIBLE_FRACTION,
    max_facing_deg: float = MAX_FACING_DEG,
    maps: str | Path | None = None,
) -> dict:
    """Write ``out_dir/boxes.jsonl`` (one row per projected light head; a null-box row for a frame
    with none) and ``out_dir/truth.parquet`` (the native centres, for ``eval-3d``). A frame that
    fails (e.g. a missing depth image) is counted and named in ``errors`` and skipped."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    if not 0.0 <= min_visible_fraction <= 1.0:
        raise DatasetError(f"min_visible_fraction must lie in [0, 1], got {min_visible_fraction}")
    if not 0.0 < max_facing_deg <= 180.0:
        raise DatasetError(f"max_facing_deg must lie in (0, 180], got {max_facing_deg}")
    adapter = Bench2DriveAdapter(dataroot, cameras=(camera,), scenes=scenes, maps=maps)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows, truth = [], {c: [] for c in TRUTH_COLUMNS}
    frames = 0
    dropped: dict[str, int] = {r: 0 for r in DROP_REASONS}
    errors: list[str] = []
    heads = {"with_light_boxes": 0, "one_box": 0}  # light actors (per frame) by what the anno gives of their heads
    for key in adapter.frame_keys():
        try:
            frame = adapter.load_frame(key)
            projected = project_native(frame, camera, min_visible_fraction, max_facing_deg, dropped)
        except FrameError as exc:
            errors.append(str(exc))
            continue
        frames += 1
        for te in frame.metadata.get(META_B2D_TES, ()):
            if te.class_id is not None and te.head_index == 0:
                heads["with_light_boxes" if te.num_heads > 1 else "one_box"] += 1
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
                    p.te.actor_id,
                    p.te.head_index,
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
                    p.visible_fraction,
                    p.facing_angle_deg,
                    p.te.facing_source,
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
        "head_index": pa.int64(),
        "visible_fraction": pa.float64(),
        "facing_angle_deg": pa.float64(),
        "facing_source": pa.string(),
        "actor_id": pa.string(),
    }
    table = pa.table({c: pa.array(truth[c], type=types.get(c)) for c in TRUTH_COLUMNS})
    truth_path = out / "truth.parquet"
    pq.write_table(table, truth_path)
    return {
        "frames": frames,
        "boxes": table.num_rows,
        "boxes_path": str(boxes_path),
        "truth_path": str(truth_path),
        "dropped": dropped,
        "errors": errors,
        "heads": heads,
        "min_visible_fraction": min_visible_fraction,
        "max_facing_deg": max_facing_deg,
    }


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
    "DEPTH_FOLDERS",
    "route_key",
    "DROP_REASONS",
    "MIN_VISIBLE_FRACTION",
    "MAX_FACING_DEG",
]
