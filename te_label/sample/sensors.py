"""Sensor rig of the sample: the real nuScenes CAM_FRONT and LIDAR_TOP geometry.

Frames (nuScenes conventions):

- ego: x forward, y left, z up; origin on the ground under the rear axle.
- CAM_FRONT: x right, y down, z forward (OpenCV); images are undistorted.
- LIDAR_TOP: x right, y forward, z up.

``EGO_SE3_CAM_FRONT`` and ``EGO_SE3_LIDAR_TOP`` map sensor coordinates to ego coordinates.
Quaternions are (w, x, y, z) and are normalised here; the normalised values are what the
nuScenes ``calibrated_sensor`` table of the sample holds.
"""

from __future__ import annotations

import numpy as np

from te_label.foundation.geometry import SE3, PinholeCamera

CAM_NAME = "CAM_FRONT"
LIDAR_NAME = "LIDAR_TOP"

IMAGE_WIDTH_PX = 1600
IMAGE_HEIGHT_PX = 900

_CAM_FX_PX = 1266.417
_CAM_CX_PX = 816.267
_CAM_CY_PX = 491.507
CAM_FRONT_K = np.array([[_CAM_FX_PX, 0.0, _CAM_CX_PX], [0.0, _CAM_FX_PX, _CAM_CY_PX], [0.0, 0.0, 1.0]])


def _unit(q: list[float]) -> np.ndarray:
    v = np.asarray(q, dtype=np.float64)
    return v / np.linalg.norm(v)


CAM_FRONT_QUAT_WXYZ = _unit([0.49980, -0.50303, 0.49978, -0.49737])
CAM_FRONT_TRANSLATION_M = np.array([1.70079, 0.01595, 1.51096])
LIDAR_TOP_QUAT_WXYZ = _unit([0.70780, -0.00649, 0.01065, -0.70631])
LIDAR_TOP_TRANSLATION_M = np.array([0.94371, 0.0, 1.84023])

EGO_SE3_CAM_FRONT = SE3.from_quat_wxyz(CAM_FRONT_QUAT_WXYZ, CAM_FRONT_TRANSLATION_M)
EGO_SE3_LIDAR_TOP = SE3.from_quat_wxyz(LIDAR_TOP_QUAT_WXYZ, LIDAR_TOP_TRANSLATION_M)

# Simulated LiDAR: a 32-beam spinning sensor like the nuScenes HDL-32E (ring 0 = lowest beam).
LIDAR_ELEVATIONS_DEG = np.linspace(-30.67, 10.67, 32)
LIDAR_AZIMUTH_STEPS = 1084
LIDAR_MAX_RANGE_M = 100.0
LIDAR_RANGE_NOISE_M = 0.02
LIDAR_DROPOUT_RATE = 0.03


def cam_front() -> PinholeCamera:
    """The CAM_FRONT pinhole model (1600x900) with its pose in the ego frame."""
    return PinholeCamera.from_K(CAM_NAME, CAM_FRONT_K, IMAGE_WIDTH_PX, IMAGE_HEIGHT_PX, EGO_SE3_CAM_FRONT)


def lidar_ray_dirs_lidar(azimuth_offset_rad: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Unit ray directions (32 * 1084, 3) in the LiDAR frame, ring-major, and their ring index.

    Azimuth is measured in the LiDAR x-y plane from +x (right) towards +y (forward).
    """
    el = np.radians(LIDAR_ELEVATIONS_DEG)[:, None]
    az = azimuth_offset_rad + 2.0 * np.pi * np.arange(LIDAR_AZIMUTH_STEPS)[None, :] / LIDAR_AZIMUTH_STEPS
    dirs = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el) * np.ones_like(az)], axis=-1).reshape(-1, 3)
    ring = np.repeat(np.arange(len(LIDAR_ELEVATIONS_DEG)), LIDAR_AZIMUTH_STEPS)
    return dirs, ring
