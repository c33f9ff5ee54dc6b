"""Pinhole camera model (undistorted images).

Camera frame: x right, y down, z forward (OpenCV). ``depth_z_m`` is the z coordinate of a
point in the camera frame (not the ray length).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from te_label.foundation.geometry.se3 import SE3, GeometryError


@dataclass(frozen=True, eq=False)
class PinholeCamera:
    """Intrinsics in pixels, image size, and the camera's pose in the ego frame."""

    name: str
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    width_px: int
    height_px: int
    ego_SE3_cam: SE3

    def __post_init__(self) -> None:
        vals = [self.fx_px, self.fy_px, self.cx_px, self.cy_px]
        if not all(np.isfinite(v) for v in vals):
            raise GeometryError(f"camera {self.name}: intrinsics are not finite: {vals}")
        if self.fx_px <= 0 or self.fy_px <= 0:
            raise GeometryError(f"camera {self.name}: focal lengths must be positive (fx={self.fx_px}, fy={self.fy_px})")
        if self.width_px <= 0 or self.height_px <= 0:
            raise GeometryError(f"camera {self.name}: image size must be positive ({self.width_px}x{self.height_px})")

    @classmethod
    def from_K(cls, name: str, K: np.ndarray, width_px: int, height_px: int, ego_SE3_cam: SE3) -> "PinholeCamera":
        k = np.asarray(K, dtype=np.float64)
        if k.shape != (3, 3):
            raise GeometryError(f"camera {name}: intrinsic matrix must be 3x3, got shape {k.shape}")
        if not np.all(np.isfinite(k)):
            raise GeometryError(f"camera {name}: intrinsic matrix is not finite: {k.tolist()}")
        if abs(np.linalg.det(k)) < 1e-9 or np.abs(k[2] - [0, 0, 1]).max() > 1e-9:
            raise GeometryError(f"camera {name}: intrinsic matrix is singular or malformed: {k.tolist()}")
        if abs(k[0, 1]) > 1e-6 or abs(k[1, 0]) > 1e-6:
            raise GeometryError(f"camera {name}: skewed intrinsics are not supported: {k.tolist()}")
        return cls(
            name, float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]), int(width_px), int(height_px), ego_SE3_cam
        )

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0.0, 0.0, 1.0]])

    def project_cam(self, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (N, 2) and z-depths (N,) of camera-frame points. Points with z <= 0 give inf."""
        p = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
        z = p[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            inv_z = np.where(z > 0, 1.0 / z, np.inf)
        uv = np.empty((p.shape[0], 2))
        uv[:, 0] = self.fx_px * p[:, 0] * inv_z + self.cx_px
        uv[:, 1] = self.fy_px * p[:, 1] * inv_z + self.cy_px
        return uv, z

    def backproject(self, uv_px: np.ndarray, depth_z_m: np.ndarray) -> np.ndarray:
        """Camera-frame points ``z * K^-1 [u, v, 1]^T`` of pixels (N, 2) at z-depths (N,)."""
        uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 2)
        z = np.asarray(depth_z_m, dtype=np.float64).reshape(-1)
        x = (uv[:, 0] - self.cx_px) / self.fx_px * z
        y = (uv[:, 1] - self.cy_px) / self.fy_px * z
        return np.stack([x, y, z], axis=1)

    def ray_dirs_cam(self, uv_px: np.ndarray) -> np.ndarray:
        """Unit viewing rays (N, 3) of pixels, in the camera frame."""
        d = self.backproject(uv_px, np.ones(len(np.asarray(uv_px).reshape(-1, 2))))
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    def in_image(self, uv_px: np.ndarray) -> np.ndarray:
        uv = np.asarray(uv_px).reshape(-1, 2)
        return (uv[:, 0] >= 0) & (uv[:, 0] < self.width_px) & (uv[:, 1] >= 0) & (uv[:, 1] < self.height_px)
