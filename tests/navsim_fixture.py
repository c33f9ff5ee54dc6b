"""A small NAVSIM / OpenScene dataroot in the real layout, written by the tests.

``write_navsim_fixture(root)`` writes ``navsim_logs/mini/<log>.pkl`` (lists of frame dicts with
the keys OpenScene pickles carry, numpy arrays where they hold arrays), 1920x1080 JPEGs for all
eight cameras under ``sensor_blobs/mini/<log>/CAM_*/`` and ``MergedPointCloud/*.pcd`` written
with pypcd4 (fields x, y, z, intensity, ring, lidar_id; points in the ego frame, rear axle).

Geometry (exact, so tests can state golden numbers):
- CAM_F0: fx = fy = 1500 px, cx = 960, cy = 540, at ego (1.5, 0, 1.5) looking along ego +x
  (no rotation beyond the axis swap). The pickle stores it as NAVSIM does: ``sensor2lidar`` relative
  to a "lidar" frame with a non-identity ``lidar2ego`` (translation (0.5, 0, 1.9), yaw 90 deg),
  so an adapter that skipped ``lidar2ego`` would project wrongly.
- Ego point (21.5, 2.0, 3.5) is camera (-2, -2, 20): pixel (810, 390). A traffic light sits
  there (box 30 x 67.5 px, LiDAR points on its face at z_cam = 20). A road sign at ego
  (31.5, -3.0, 2.5) is camera (3, -1, 30): pixel (1110, 490), box 37.5 px square, no LiDAR
  points on it (only the wall at ego x = 70 m behind it; size prior: 1500 * 0.75 / 37.5 = 30 m).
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
LIDAR2EGO_T = np.array([0.5, 0.0, 1.9])
LIDAR2EGO_Q_WXYZ = np.array([np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)])  # yaw +90 deg

LIGHT_EGO = np.array([21.5, 2.0, 3.5])
LIGHT_PX = (810.0, 390.0)
LIGHT_BOX = (795.0, 356.25, 825.0, 423.75)  # 30 x 67.5 px: size prior 1500 * 0.9 / 67.5 = 20 m
SIGN_EGO = np.array([31.5, -3.0, 2.5])
SIGN_PX = (1110.0, 490.0)
SIGN_BOX = (1091.25, 471.25, 1128.75, 508.75)  # 37.5 px: size prior 30 m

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
                x0, y0, x1, y1 = LIGHT_BOX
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
                x0, y0, x1, y1 = SIGN_BOX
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


def _image(path: Path, seed: int, draw_te: bool) -> None:
    im = Image.new("RGB", (W, H), (90 + seed % 40, 110, 130))
    d = ImageDraw.Draw(im)
    d.rectangle([0, 700, W, H], fill=(70, 70, 70))
    if draw_te:
        d.rectangle(LIGHT_BOX, fill=(30, 30, 30))
        d.ellipse([LIGHT_BOX[0] + 5, LIGHT_BOX[1] + 5, LIGHT_BOX[2] - 5, LIGHT_BOX[1] + 25], fill=(230, 20, 20))
        d.rectangle(SIGN_BOX, fill=(20, 60, 200))
    path.parent.mkdir(parents=True, exist_ok=True)
    im.save(path, quality=80)


def write_navsim_fixture(root: Path, seed: int = 0) -> NavsimFixture:
    from pypcd4 import PointCloud

    rng = np.random.default_rng(seed)
    root = Path(root)
    r_ego_lidar = _quat_to_rot(LIDAR2EGO_Q_WXYZ)
    lidar2ego = np.eye(4)
    lidar2ego[:3, :3], lidar2ego[:3, 3] = r_ego_lidar, LIDAR2EGO_T
    poses = camera_poses()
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
                r_ego_cam, t_ego_cam = poses[cam]
                # sensor2lidar = lidar_SE3_cam = inv(ego_SE3_lidar) o ego_SE3_cam
                s2l_r = r_ego_lidar.T @ r_ego_cam
                s2l_t = r_ego_lidar.T @ (t_ego_cam - LIDAR2EGO_T)
                rel = f"{log}/{cam}/{token}.jpg"
                _image(root / "sensor_blobs" / SPLIT / rel, log_i * 10 + i, cam == "CAM_F0" and has_light)
                cams[cam] = {
                    "data_path": rel,
                    "sensor2lidar_rotation": s2l_r,
                    "sensor2lidar_translation": s2l_t,
                    "cam_intrinsic": K.copy(),
                    "distortion": np.array([-0.356, 0.172, -0.00213, 0.000464, -0.0509]),
                }
            lidar_rel = f"{log}/MergedPointCloud/{token}.pcd"
            pcd_path = root / "sensor_blobs" / SPLIT / lidar_rel
            pcd_path.parent.mkdir(parents=True, exist_ok=True)
            cloud = _cloud(rng, has_light)
            PointCloud.from_points(cloud, ("x", "y", "z", "intensity", "ring", "lidar_id"), (np.float32,) * 6).save(pcd_path)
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
                    "lidar2ego_translation": LIDAR2EGO_T.copy(),
                    "lidar2ego_rotation": LIDAR2EGO_Q_WXYZ.copy(),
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
    return NavsimFixture(root, tuple(frames_out), lights_by_token)
