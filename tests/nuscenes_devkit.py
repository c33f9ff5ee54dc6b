"""The nuScenes devkit's LiDAR -> image mapping, written out step by step for the tests (the devkit is the
specification, and it pins numpy < 2, so it is not installed here).

nuscenes-devkit python-sdk/nuscenes/nuscenes.py, NuScenesExplorer.map_pointcloud_to_image: l.885-903
rotate then translate by the LiDAR's calibrated_sensor, then by its ego_pose; translate by minus, then
rotate by the transpose of, the camera's ego_pose, then of the camera's calibrated_sensor; l.961
view_points(..., camera_intrinsic, normalize=True) (utils/geometry_utils.py); l.967-971 the mask: depth
> min_dist and the pixel more than 1 px inside the image. The rotation of a unit quaternion (w, x, y, z) is
what pyquaternion's ``rotation_matrix`` gives, written here independently of te-label's SE3.
Records are the tables' rows: ``rotation``, ``translation`` and, for the camera, ``camera_intrinsic``.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np


def rotation(q) -> np.ndarray:
    """Rotation matrix of a quaternion (w, x, y, z), normalised first."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _t(record: Mapping) -> np.ndarray:
    return np.asarray(record["translation"], dtype=np.float64)[:, None]


def map_pointcloud_to_image(
    points_lidar: np.ndarray,
    cs_lidar: Mapping,
    pose_lidar: Mapping,
    pose_cam: Mapping,
    cs_cam: Mapping,
    width_px: int,
    height_px: int,
    min_dist: float = 1.0,
) -> dict[str, np.ndarray]:
    """(N, >=3) LiDAR points -> ``uv`` (N, 2), ``depth`` (N,), ``ego_cam`` and ``cam`` (N, 3: the point in the
    camera's ego frame at the image's time and in the camera frame), ``front`` (depth > min_dist) and ``kept``
    (the devkit's whole mask)."""
    pc = np.asarray(points_lidar, dtype=np.float64)[:, :3].T  # the devkit keeps points as (dims, N)
    pc = rotation(cs_lidar["rotation"]) @ pc + _t(cs_lidar)  # first step: ego at the sweep's time
    pc = rotation(pose_lidar["rotation"]) @ pc + _t(pose_lidar)  # second: global
    pc = rotation(pose_cam["rotation"]).T @ (pc - _t(pose_cam))  # third: ego at the image's time
    ego_cam = pc.copy()
    pc = rotation(cs_cam["rotation"]).T @ (pc - _t(cs_cam))  # fourth: the camera
    depth = pc[2]
    view = np.asarray(cs_cam["camera_intrinsic"], dtype=np.float64) @ pc
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (view[:2] / view[2:3]).T
    front = depth > min_dist
    kept = front & (uv[:, 0] > 1) & (uv[:, 0] < width_px - 1) & (uv[:, 1] > 1) & (uv[:, 1] < height_px - 1)
    return {"uv": uv, "depth": depth, "ego_cam": ego_cam.T, "cam": pc.T, "front": front, "kept": kept}


def lidar_point_of(point_cam, cs_lidar: Mapping, pose_lidar: Mapping, pose_cam: Mapping, cs_cam: Mapping) -> np.ndarray:
    """The four steps backwards: where in the LiDAR frame a camera-frame point lies."""
    p = np.asarray(point_cam, dtype=np.float64)[:, None]
    p = rotation(cs_cam["rotation"]) @ p + _t(cs_cam)
    p = rotation(pose_cam["rotation"]) @ p + _t(pose_cam)
    p = rotation(pose_lidar["rotation"]).T @ (p - _t(pose_lidar))
    return (rotation(cs_lidar["rotation"]).T @ (p - _t(cs_lidar)))[:, 0]
