"""Project a LiDAR sweep into a camera image."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from te_label.geometry import SE3, PinholeCamera


@dataclass(frozen=True, eq=False)
class ProjectedPoints:
    """LiDAR points that land in the image in front of the camera."""

    uv_px: np.ndarray  # (M, 2)
    depth_m: np.ndarray  # (M,) z in the camera frame
    index: np.ndarray  # (M,) row in the sweep

    def __len__(self) -> int:
        return len(self.depth_m)

    def in_box(self, x_min: float, y_min: float, x_max: float, y_max: float) -> np.ndarray:
        u, v = self.uv_px[:, 0], self.uv_px[:, 1]
        return (u >= x_min) & (u <= x_max) & (v >= y_min) & (v <= y_max)


def project_to_camera(points_lidar: np.ndarray, cam_SE3_lidar: SE3, camera: PinholeCamera, min_depth_m: float = 1.0) -> ProjectedPoints:
    xyz = np.asarray(points_lidar[:, :3], dtype=np.float64)
    points_cam = cam_SE3_lidar.transform_points(xyz)
    front = points_cam[:, 2] > min_depth_m
    idx = np.flatnonzero(front)
    uv, z = camera.project_cam(points_cam[idx])
    keep = camera.in_image(uv)
    return ProjectedPoints(uv[keep], z[keep], idx[keep])
