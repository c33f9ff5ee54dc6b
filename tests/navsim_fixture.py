"""A small NAVSIM / OpenScene dataroot in the real layout, written by the tests.

``write_navsim_fixture(root)`` writes ``navsim_logs/mini/<log>.pkl`` (lists of frame dicts with
the keys OpenScene pickles carry, numpy arrays where they hold arrays), 1920x1080 JPEGs for all
eight cameras under ``sensor_blobs/mini/<log>/CAM_*/`` and ``MergedPointCloud/*.pcd`` written
with pypcd4 (fields x, y, z, intensity, ring, lidar_info; points in the ego frame, rear axle).

The pickles are built the way OpenScene's writer builds them (OpenDriveLab/OpenScene
DriveEngine/process_data/create_openscene_metadata.py and helpers/nuplan_cameras_utils.py):
- ``cams[C].sensor2lidar_rotation`` / ``_translation`` are nuPlan's camera table rotation (as a
  3x3 matrix) and translation copied unchanged (nuplan_cameras_utils.py:33-35, 90-91), i.e. the
  camera -> ego extrinsic; ``cam_intrinsic`` and ``distortion`` (k1, k2, p1, p2, k3) likewise
  (nuplan_cameras_utils.py:36, 92-93).
- ``lidar2ego_*`` come from nuPlan's lidar table (create_openscene_metadata.py:142-148) and are
  not the identity (a roof LiDAR); ``lidar2ego`` / ``lidar2global`` are the 4x4 matrices it derives
  (lines 181-199). NAVSIM never reads them: the merged cloud is in the ego frame.

Geometry (so tests can state golden numbers): CAM_F0 has fx = fy = 1500 px, cx = 960, cy = 540,
at ego (1.5, 0, 1.5) looking along ego +x. Ego point (21.5, 2.0, 3.5) is camera (-2, -2, 20):
pinhole pixel (810, 390); with the fixture's distortion it lands on ``LIGHT_PX`` (OpenCV's
``projectPoints``). A traffic light sits there (box 30 x 67.5 px around ``LIGHT_PX``, LiDAR points
on its face at z_cam = 20). A road sign at ego (31.5, -3.0, 2.5) is camera (3, -1, 30): pinhole
(1110, 490), distorted ``SIGN_PX``, box 37.5 px square, no LiDAR points on it (only the wall at
ego x = 70 m behind it; size prior: 1500 * 0.75 / 37.5 = 30 m).

``write_holdout_log(root, ...)`` writes one longer log with many lights at known positions,
LiDAR on most of them, and a boxes file: the hold-out-style check of the lift.
"""

from __future__ import annotations

import hashlib
import json
import pickle
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

SPLIT = "mini"
CAMERAS = ("CAM_F0", "CAM_L0", "CAM_L1", "CAM_L2", "CAM_R0", "CAM_R1", "CAM_R2", "CAM_B0")
W, H = 1920, 1080
FX = FY = 1500.0
CX, CY = 960.0, 540.0
K = np.array([[FX, 0.0, CX], [0.0, FY, CY], [0.0, 0.0, 1.0]])
# camera (OpenCV) -> ego for a camera looking along ego +x
R_EGO_CAM_FORWARD = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
T_EGO_CAM_F0 = np.array([1.5, 0.0, 1.5])
# nuPlan's lidar table for MergedPointCloud: a roof-mounted LiDAR (not the identity; NAVSIM ignores it)
LIDAR2EGO_T = np.array([1.52, 0.0, 1.91])
LIDAR2EGO_Q_WXYZ = np.array([np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)])  # yaw +90 deg
# radial-tangential (k1, k2, p1, p2, k3) of the size nuPlan's CAM_F0 has
DISTORTION = np.array([-0.356, 0.172, -0.00213, 0.000464, -0.0509])

LIGHT_EGO = np.array([21.5, 2.0, 3.5])
LIGHT_CAM = np.array([-2.0, -2.0, 20.0])
LIGHT_PINHOLE_PX = (810.0, 390.0)
SIGN_EGO = np.array([31.5, -3.0, 2.5])
SIGN_CAM = np.array([3.0, -1.0, 30.0])
SIGN_PINHOLE_PX = (1110.0, 490.0)


def distorted_px(p_cam: np.ndarray, distortion=DISTORTION) -> np.ndarray:
    """Pixels of camera-frame points under OpenCV's model (the reference, not te-label's code)."""
    import cv2

    d = np.zeros(5) if distortion is None else np.asarray(distortion, dtype=np.float64)
    uv, _ = cv2.projectPoints(np.asarray(p_cam, dtype=np.float64).reshape(-1, 3), np.zeros(3), np.zeros(3), K, d)
    return uv.reshape(-1, 2)


def face_box(center_cam: np.ndarray, width_m: float, height_m: float, distortion=DISTORTION) -> tuple:
    """The image box of a fronto-parallel face: the bounding box of its outline, distorted (as an
    annotator would draw it on the raw image)."""
    t = np.linspace(-0.5, 0.5, 101)
    c = np.asarray(center_cam, dtype=np.float64)
    edges = [np.column_stack([t * width_m, np.full_like(t, s * height_m / 2), np.zeros_like(t)]) for s in (-1, 1)]
    edges += [np.column_stack([np.full_like(t, s * width_m / 2), t * height_m, np.zeros_like(t)]) for s in (-1, 1)]
    uv = distorted_px(np.concatenate(edges) + c, distortion)
    return (float(uv[:, 0].min()), float(uv[:, 1].min()), float(uv[:, 0].max()), float(uv[:, 1].max()))


LIGHT_PX = tuple(distorted_px(LIGHT_CAM)[0])
LIGHT_BOX = face_box(LIGHT_CAM, 0.4, 0.9)  # ~30 x 67.5 px: size prior ~ 1500 * 0.9 / 67.5 = 20 m
SIGN_PX = tuple(distorted_px(SIGN_CAM)[0])
SIGN_BOX = face_box(SIGN_CAM, 0.75, 0.75)  # ~37.5 px: size prior ~30 m

LOGS = {
    "2021.05.12.22.00.38_veh-35_01008_01518": 3,
    "2021.06.07.12.54.00_veh-35_01843_02314": 2,
}
BASE_TS_US = 1620857010000000


def _tok(*parts: object) -> str:
    return hashlib.md5("/".join(map(str, parts)).encode()).hexdigest()[:16]


def _rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _quat_to_rot(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def camera_poses() -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """(R_ego_cam, t_ego_cam) of the eight cameras (yaw of each about ego z)."""
    yaws = {
        "CAM_F0": 0.0,
        "CAM_L0": 0.96,
        "CAM_L1": 1.92,
        "CAM_L2": 2.6,
        "CAM_R0": -0.96,
        "CAM_R1": -1.92,
        "CAM_R2": -2.6,
        "CAM_B0": np.pi,
    }
    out = {}
    for name, yaw in yaws.items():
        r = _rot_z(yaw) @ R_EGO_CAM_FORWARD
        t = T_EGO_CAM_F0 if name == "CAM_F0" else _rot_z(yaw) @ np.array([1.0, 0.0, 1.6])
        out[name] = (r, t)
    return out


@dataclass(frozen=True)
class FixtureFrame:
    log: str
    token: str
    index: int  # within the log
    has_light: bool
    has_sign: bool


@dataclass(frozen=True)
class NavsimFixture:
    root: Path
    frames: tuple[FixtureFrame, ...]
    traffic_lights: dict  # token -> list of (lane_connector_id, is_red)
    light_box: tuple = LIGHT_BOX  # where the light and the sign are in CAM_F0's (distorted) image
    sign_box: tuple = SIGN_BOX

    def boxes_rows(self) -> list[dict]:
        """A boxes file for the fixture: the light and the sign where present; one frame declares no TE,
        the last frame of the second log has no row at all (no_annotation)."""
        rows = []
        for f in self.frames:
            if f.log == list(LOGS)[1] and f.index == LOGS[f.log] - 1:
                continue
            if not (f.has_light or f.has_sign):
                rows.append(
                    {"frame_token": f.token, "camera": "CAM_F0", "x_min": None, "y_min": None, "x_max": None, "y_max": None}
                )
            if f.has_light:
                x0, y0, x1, y1 = self.light_box
                rows.append(
                    {
                        "frame_token": f.token,
                        "camera": "CAM_F0",
                        "x_min": x0,
                        "y_min": y0,
                        "x_max": x1,
                        "y_max": y1,
                        "class_id": 1,
                        "score": 0.9,
                        "te_id": f"{f.token}-light",
                    }
                )
            if f.has_sign:
                x0, y0, x1, y1 = self.sign_box
                rows.append(
                    {
                        "frame_token": f.token,
                        "camera": "CAM_F0",
                        "x_min": x0,
                        "y_min": y0,
                        "x_max": x1,
                        "y_max": y1,
                        "class_name": "turn_left",
                        "score": 0.8,
                        "te_id": f"{f.token}-sign",
                    }
                )
        return rows

    def write_boxes(self, path: Path) -> Path:
        path.write_text("".join(json.dumps(r) + "\n" for r in self.boxes_rows()))
        return path


def _cloud(rng: np.random.Generator, has_light: bool) -> np.ndarray:
    """Merged cloud in the ego frame: ground, a wall far ahead, and the light's face."""
    ground = np.column_stack([rng.uniform(-20, 60, 3000), rng.uniform(-30, 30, 3000), np.zeros(3000)])
    wall = np.column_stack([np.full(800, 70.0), rng.uniform(-20, 20, 800), rng.uniform(0, 12, 800)])
    parts = [ground, wall]
    if has_light:
        # a 0.3 x 0.8 m patch on the housing's face: camera z = 20 exactly, i.e. ego x = 21.5
        face = np.column_stack(
            [np.full(40, LIGHT_EGO[0]), LIGHT_EGO[1] + rng.uniform(-0.1, 0.1, 40), LIGHT_EGO[2] + rng.uniform(-0.3, 0.3, 40)]
        )
        parts.append(face)
    xyz = np.concatenate(parts).astype(np.float32)
    n = len(xyz)
    intensity = rng.uniform(0, 255, n).astype(np.float32)
    ring = rng.integers(0, 64, n).astype(np.float32)
    lidar_id = rng.integers(0, 5, n).astype(np.float32)
    return np.column_stack([xyz, intensity, ring, lidar_id])


def _image(path: Path, seed: int, draw_te: bool, light_box=LIGHT_BOX, sign_box=SIGN_BOX) -> None:
    im = Image.new("RGB", (W, H), (90 + seed % 40, 110, 130))
    d = ImageDraw.Draw(im)
    d.rectangle([0, 700, W, H], fill=(70, 70, 70))
    if draw_te:
        d.rectangle(light_box, fill=(30, 30, 30))
        d.ellipse([light_box[0] + 5, light_box[1] + 5, light_box[2] - 5, light_box[1] + 25], fill=(230, 20, 20))
        d.rectangle(sign_box, fill=(20, 60, 200))
    path.parent.mkdir(parents=True, exist_ok=True)
    im.save(path, quality=80)


PCD_FIELDS = ("x", "y", "z", "intensity", "ring", "lidar_info")


def write_pcd(path: Path, cloud: np.ndarray) -> None:
    from pypcd4 import PointCloud

    path.parent.mkdir(parents=True, exist_ok=True)
    PointCloud.from_points(cloud, PCD_FIELDS, (np.float32,) * 6).save(path)


def _lidar2ego(identity: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(translation, rotation w x y z, 4x4) as OpenScene writes them."""
    t = np.zeros(3) if identity else LIDAR2EGO_T.copy()
    q = np.array([1.0, 0.0, 0.0, 0.0]) if identity else LIDAR2EGO_Q_WXYZ.copy()
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = _quat_to_rot(q), t
    return t, q, m


def _cam_entry(rel: str, cam: str, distortion) -> dict:
    """``cams[C]`` as nuplan_cameras_utils.get_cam_info_from_lidar_pc fills it: the camera -> ego
    extrinsic of nuPlan's camera table, unchanged, under the name sensor2lidar."""
    r_ego_cam, t_ego_cam = camera_poses()[cam]
    d = np.zeros(5) if distortion is None else np.asarray(distortion, dtype=np.float64).copy()
    return {
        "data_path": rel,
        "sensor2lidar_rotation": r_ego_cam.copy(),
        "sensor2lidar_translation": t_ego_cam.copy(),
        "cam_intrinsic": K.copy(),
        "distortion": d,
    }


def write_navsim_fixture(root: Path, seed: int = 0, distortion=DISTORTION, identity_lidar2ego: bool = False) -> NavsimFixture:
    """The fixture dataroot; ``distortion=None`` writes zero coefficients (an undistorted camera),
    and then the boxes and images are where the pinhole puts them."""
    rng = np.random.default_rng(seed)
    root = Path(root)
    l2e_t, l2e_q, lidar2ego = _lidar2ego(identity_lidar2ego)
    light_box = face_box(LIGHT_CAM, 0.4, 0.9, distortion)
    sign_box = face_box(SIGN_CAM, 0.75, 0.75, distortion)
    frames_out, lights_by_token = [], {}
    for log_i, (log, n) in enumerate(LOGS.items()):
        frame_dicts = []
        scene_token = _tok(seed, log, "scene")
        for i in range(n):
            token = _tok(seed, log, i)
            ts = BASE_TS_US + log_i * 3_600_000_000 + i * 500_000
            has_light = not (log_i == 0 and i == 1)  # frame 1 of the first log: no TE at all
            has_sign = has_light and i % 2 == 0
            yaw = 0.3 * log_i + 0.02 * i
            ego2global_t = np.array([664000.0 + 4.0 * i, 3997000.0 + 1.0 * log_i, 606.0])
            ego2global_q = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
            ego2global = np.eye(4)
            ego2global[:3, :3], ego2global[:3, 3] = _quat_to_rot(ego2global_q), ego2global_t
            cams = {}
            for cam in CAMERAS:
                # nuPlan names each image by its own token, not the frame's (lidar_pc) token
                rel = f"{log}/{cam}/{_tok(seed, log, i, cam)}.jpg"
                _image(root / "sensor_blobs" / SPLIT / rel, log_i * 10 + i, cam == "CAM_F0" and has_light, light_box, sign_box)
                cams[cam] = _cam_entry(rel, cam, distortion)
            lidar_rel = f"{log}/MergedPointCloud/{_tok(seed, log, i, 'lidar')}.pcd"
            write_pcd(root / "sensor_blobs" / SPLIT / lidar_rel, _cloud(rng, has_light))
            lights = [(int(1000 + 17 * i + log_i), bool(i % 2 == 0)), (int(2000 + i), False)]
            lights_by_token[token] = lights
            frame_dicts.append(
                {
                    "token": token,
                    "frame_idx": i,
                    "timestamp": ts,
                    "log_name": log,
                    "log_token": _tok(seed, log, "log"),
                    "scene_name": f"{log}-scene-0",
                    "scene_token": scene_token,
                    "map_location": "us-nv-las-vegas-strip",
                    "roadblock_ids": ["16124", "16125"],
                    "vehicle_name": "veh-35",
                    "can_bus": np.zeros(18),
                    "lidar_path": lidar_rel,
                    "lidar2ego_translation": l2e_t,
                    "lidar2ego_rotation": [
                        float(x) for x in l2e_q
                    ],  # a list of w, x, y, z (create_openscene_metadata.py:143-148)
                    "ego2global_translation": ego2global_t,
                    "ego2global_rotation": ego2global_q,
                    "ego_dynamic_state": [4.0, 0.0, 0.1, 0.0],
                    "traffic_lights": lights,
                    "driving_command": np.array([0, 1, 0, 0]),
                    "cams": cams,
                    "sample_prev": None if i == 0 else _tok(seed, log, i - 1),
                    "sample_next": None if i == n - 1 else _tok(seed, log, i + 1),
                    "ego2global": ego2global,
                    "lidar2ego": lidar2ego.copy(),
                    "lidar2global": ego2global @ lidar2ego,
                    "anns": {
                        "gt_boxes": rng.normal(size=(3, 7)),
                        "gt_names": np.array(["vehicle", "pedestrian", "traffic_cone"]),
                        "gt_velocity_3d": np.zeros((3, 3)),
                        "instance_tokens": [_tok(seed, log, i, "inst", k) for k in range(3)],
                        "track_tokens": [_tok(seed, log, "track", k) for k in range(3)],
                    },
                    "occ_gt_final_path": None,
                    "flow_gt_final_path": None,
                }
            )
            frames_out.append(FixtureFrame(log, token, i, has_light, has_sign))
        pkl = root / "navsim_logs" / SPLIT / f"{log}.pkl"
        pkl.parent.mkdir(parents=True, exist_ok=True)
        with pkl.open("wb") as fh:
            pickle.dump(frame_dicts, fh, protocol=4)
    return NavsimFixture(root, tuple(frames_out), lights_by_token, light_box, sign_box)


# -- the hold-out-style log ------------------------------------------------------------------------

HOLDOUT_LOG = "2021.09.09.17.18.43_veh-48_00180_00560"


@dataclass(frozen=True)
class HoldoutLog:
    root: Path
    boxes: Path
    truth_ego: dict  # te_id -> (3,) element face center in the ego frame
    has_lidar: dict  # te_id -> bool (LiDAR points on its face)


def write_holdout_log(
    root: Path,
    distortion=DISTORTION,
    identity_lidar2ego: bool = False,
    frames: int = 8,
    per_frame: int = 10,
    seed: int = 7,
    noise_m: float = 0.02,
) -> HoldoutLog:
    """One NAVSIM log with ``per_frame`` traffic lights per frame at known positions spread over CAM_F0's
    image (to its borders, where the distortion is strongest), LiDAR on 3 of 4 faces (``noise_m`` of
    range noise), their boxes drawn around the distorted outlines, and a boxes file. Only CAM_F0 images
    are written (the pickle names all eight cameras, as OpenScene's does)."""
    rng = np.random.default_rng(seed)
    root = Path(root)
    l2e_t, l2e_q, lidar2ego = _lidar2ego(identity_lidar2ego)
    r_ego_cam, t_ego_cam = camera_poses()["CAM_F0"]
    # a 5 x 3 grid of directions (normalised x, y), one element per cell, so that no two boxes overlap
    cells = [(x, y) for x in np.linspace(-0.5, 0.5, 5) for y in (-0.3, -0.17, -0.04)]
    frame_dicts, rows, truth, lidar_on = [], [], {}, {}
    for i in range(frames):
        token = _tok(seed, HOLDOUT_LOG, i)
        ego2global_t = np.array([664000.0 + 5.0 * i, 3997000.0, 606.0])
        ego2global_q = np.array([1.0, 0.0, 0.0, 0.0])
        ego2global = np.eye(4)
        ego2global[:3, 3] = ego2global_t
        cams = {cam: _cam_entry(f"{HOLDOUT_LOG}/{cam}/{_tok(seed, HOLDOUT_LOG, i, cam)}.jpg", cam, distortion) for cam in CAMERAS}
        img = root / "sensor_blobs" / SPLIT / cams["CAM_F0"]["data_path"]
        img.parent.mkdir(parents=True, exist_ok=True)
        Image.new("RGB", (W, H), (100, 110, 120)).save(img, quality=50)
        parts = [
            np.column_stack([rng.uniform(-20, 80, 3000), rng.uniform(-40, 40, 3000), np.zeros(3000)]),
            np.column_stack([np.full(1500, 90.0), rng.uniform(-60, 60, 1500), rng.uniform(0, 25, 1500)]),
        ]
        for j, c in enumerate(rng.choice(len(cells), per_frame, replace=False)):
            nx, ny = cells[c]
            nx, ny = nx + rng.uniform(-0.03, 0.03), ny + rng.uniform(-0.03, 0.03)
            z = rng.uniform(12.0, 60.0)
            center_cam = np.array([nx * z, ny * z, z])
            x0, y0, x1, y1 = face_box(center_cam, 0.35, 0.9, distortion)
            if x0 < 0 or y0 < 0 or x1 > W or y1 > H:
                continue
            te_id = f"{token}-{j}"
            truth[te_id] = r_ego_cam @ center_cam + t_ego_cam
            lidar_on[te_id] = bool(rng.uniform() < 0.75)
            rows.append(
                {
                    "frame_token": token,
                    "camera": "CAM_F0",
                    "x_min": x0,
                    "y_min": y0,
                    "x_max": x1,
                    "y_max": y1,
                    "class_id": 1,
                    "score": 0.9,
                    "te_id": te_id,
                }
            )
            if lidar_on[te_id]:
                face = np.column_stack([rng.uniform(-0.15, 0.15, 25), rng.uniform(-0.4, 0.4, 25), rng.normal(0.0, noise_m, 25)])
                parts.append((r_ego_cam @ (center_cam + face).T).T + t_ego_cam)
        xyz = np.concatenate(parts)
        n = len(xyz)
        cloud = np.column_stack([xyz, rng.uniform(0, 255, n), rng.integers(0, 64, n), rng.integers(0, 5, n)]).astype(np.float32)
        lidar_rel = f"{HOLDOUT_LOG}/MergedPointCloud/{_tok(seed, HOLDOUT_LOG, i, 'lidar')}.pcd"
        write_pcd(root / "sensor_blobs" / SPLIT / lidar_rel, cloud)
        frame_dicts.append(
            {
                "token": token,
                "frame_idx": i,
                "timestamp": BASE_TS_US + i * 500_000,
                "log_name": HOLDOUT_LOG,
                "log_token": _tok(seed, HOLDOUT_LOG, "log"),
                "scene_name": f"{HOLDOUT_LOG}-scene-0",
                "scene_token": _tok(seed, HOLDOUT_LOG, "scene"),
                "map_location": "us-pa-pittsburgh-hazelwood",
                "roadblock_ids": [],
                "vehicle_name": "veh-48",
                "can_bus": np.zeros(18),
                "lidar_path": lidar_rel,
                "lidar2ego_translation": l2e_t,
                "lidar2ego_rotation": [float(x) for x in l2e_q],
                "ego2global_translation": ego2global_t,
                "ego2global_rotation": ego2global_q,
                "ego_dynamic_state": [5.0, 0.0, 0.0, 0.0],
                "traffic_lights": [],
                "driving_command": np.array([0, 1, 0, 0]),
                "cams": cams,
                "sample_prev": None,
                "sample_next": None,
                "ego2global": ego2global,
                "lidar2ego": lidar2ego.copy(),
                "lidar2global": ego2global @ lidar2ego,
            }
        )
    pkl = root / "navsim_logs" / SPLIT / f"{HOLDOUT_LOG}.pkl"
    pkl.parent.mkdir(parents=True, exist_ok=True)
    with pkl.open("wb") as fh:
        pickle.dump(frame_dicts, fh, protocol=pickle.HIGHEST_PROTOCOL)
    boxes = root / "boxes.jsonl"
    boxes.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return HoldoutLog(root, boxes, truth, lidar_on)


def run_argv(dataroot: Path, boxes: Path, out: Path, *extra: object) -> list:
    """`te-label run` of pipelines/navsim.yaml on a fixture with its boxes file, no aggregation."""
    pipeline = Path(__file__).resolve().parents[1] / "pipelines" / "navsim.yaml"
    return [
        "run",
        "--pipeline",
        pipeline,
        "--dataroot",
        dataroot,
        "--boxes",
        boxes,
        "--out",
        out,
        "--no-progress",
        "--no-aggregate",
        *extra,
    ]
