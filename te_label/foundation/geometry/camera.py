"""Pinhole camera model, optionally with radial-tangential lens distortion.

Camera frame: x right, y down, z forward (OpenCV). ``depth_z_m`` is the z coordinate of a
point in the camera frame (not the ray length).

Distortion (``distortion``, None: an ideal pinhole, the images are undistorted): the 5-coefficient
radial-tangential model (k1, k2, p1, p2, k3) that OpenCV's ``projectPoints`` uses and nuPlan's
camera table stores ("Caltech model (k1, k2, p1, p2, k3)", motional/nuplan-devkit
docs/nuplan_schema.md, table ``camera``). With normalised coordinates x = X/Z, y = Y/Z and
r^2 = x^2 + y^2::

    x_d = x (1 + k1 r^2 + k2 r^4 + k3 r^6) + 2 p1 x y + p2 (r^2 + 2 x^2)
    y_d = y (1 + k1 r^2 + k2 r^4 + k3 r^6) + p1 (r^2 + 2 y^2) + 2 p2 x y
    u = fx x_d + cx,  v = fy y_d + cy

Pixels (``u, v``) are always pixels of the image as stored (distorted where it is). ``project_cam``
distorts; ``backproject`` and ``ray_dirs_cam`` undistort first (OpenCV's iterative
``undistortPoints``, run to convergence). The polynomial folds back beyond the radius where the
radial factor stops growing (d r_d / d r = 0): points farther out than that would land on
wrong, in-image pixels, so ``project_cam`` gives them NaN pixels (never in the image).
With ``distortion=None`` every method computes exactly what it did before distortion existed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Optional, Sequence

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
    distortion: Optional[tuple[float, float, float, float, float]] = None  # (k1, k2, p1, p2, k3); None: pinhole

    def __post_init__(self) -> None:
        if self.distortion is not None:
            d = np.asarray(self.distortion, dtype=np.float64).reshape(-1)
            if d.shape != (5,) or not np.all(np.isfinite(d)):
                raise GeometryError(
                    f"camera {self.name}: distortion must be 5 finite numbers (k1, k2, p1, p2, k3), "
                    f"got {np.asarray(self.distortion).tolist()}"
                )
            # all zeros is the pinhole: keep the pinhole's exact arithmetic
            object.__setattr__(self, "distortion", None if not d.any() else tuple(float(x) for x in d))
        vals = [self.fx_px, self.fy_px, self.cx_px, self.cy_px]
        if not all(np.isfinite(v) for v in vals):
            raise GeometryError(f"camera {self.name}: intrinsics are not finite: {vals}")
        if self.fx_px <= 0 or self.fy_px <= 0:
            raise GeometryError(f"camera {self.name}: focal lengths must be positive (fx={self.fx_px}, fy={self.fy_px})")
        if self.width_px <= 0 or self.height_px <= 0:
            raise GeometryError(f"camera {self.name}: image size must be positive ({self.width_px}x{self.height_px})")

    @classmethod
    def from_K(
        cls,
        name: str,
        K: np.ndarray,
        width_px: int,
        height_px: int,
        ego_SE3_cam: SE3,
        distortion: Optional[Sequence[float]] = None,
    ) -> "PinholeCamera":
        k = np.asarray(K, dtype=np.float64)
        if k.shape != (3, 3):
            raise GeometryError(f"camera {name}: intrinsic matrix must be 3x3, got shape {k.shape}")
        if not np.all(np.isfinite(k)):
            raise GeometryError(f"camera {name}: intrinsic matrix is not finite: {k.tolist()}")
        if abs(np.linalg.det(k)) < 1e-9 or np.abs(k[2] - [0, 0, 1]).max() > 1e-9:
            raise GeometryError(f"camera {name}: intrinsic matrix is singular or malformed: {k.tolist()}")
        if abs(k[0, 1]) > 1e-6 or abs(k[1, 0]) > 1e-6:
            raise GeometryError(f"camera {name}: skewed intrinsics are not supported: {k.tolist()}")
        # its length (five coefficients) is checked by the constructor
        dist: Any = None if distortion is None else tuple(np.asarray(distortion, dtype=np.float64).reshape(-1).tolist())
        return cls(
            name, float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]), int(width_px), int(height_px), ego_SE3_cam, dist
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
        if self.distortion is None:
            uv[:, 0] = self.fx_px * p[:, 0] * inv_z + self.cx_px
            uv[:, 1] = self.fy_px * p[:, 1] * inv_z + self.cy_px
            return uv, z
        # the distortion polynomial in numpy (not cv2.projectPoints, which the tests compare against):
        # it needs the z <= 0 and fold-back masks, and runs on the points already culled
        with np.errstate(invalid="ignore"):
            x, y = p[:, 0] * inv_z, p[:, 1] * inv_z
            xd, yd = self._distort_normalised(x, y)
            bad = ~(z > 0) | ~(x * x + y * y < self.max_radius_sq)
        uv[:, 0] = self.fx_px * xd + self.cx_px
        uv[:, 1] = self.fy_px * yd + self.cy_px
        uv[bad] = np.nan
        return uv, z

    def distort_normalised(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distorted normalised coordinates of ideal ones (the identity for the pinhole)."""
        if self.distortion is None:
            return np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
        return self._distort_normalised(np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64))

    def _distort_normalised(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        k1, k2, p1, p2, k3 = self.distortion  # type: ignore[misc]
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xy = x * y
        return x * radial + 2.0 * p1 * xy + p2 * (r2 + 2.0 * x * x), y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * xy

    @property
    def max_radius_sq(self) -> float:
        """Squared normalised radius up to which the distortion is one-to-one (inf for the pinhole).

        The first positive root s of d(r_d)/dr = 1 + 3 k1 s + 5 k2 s^2 + 7 k3 s^3 (s = r^2), less 1 %.
        """
        if self.distortion is None:
            return float("inf")
        cached = self.__dict__.get("_max_radius_sq")
        if cached is None:
            k1, k2, _, _, k3 = self.distortion
            roots = np.roots([7.0 * k3, 5.0 * k2, 3.0 * k1, 1.0]) if (k1 or k2 or k3) else np.zeros(0)
            real = [r.real for r in np.atleast_1d(roots) if abs(r.imag) < 1e-12 and r.real > 0]
            cached = 0.99 * min(real) if real else float("inf")
            object.__setattr__(self, "_max_radius_sq", cached)
        return cached

    def undistort_px(self, uv_px: np.ndarray) -> np.ndarray:
        """Normalised pinhole coordinates (N, 2) (x = X/Z, y = Y/Z) of image pixels (N, 2)."""
        uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 2)
        if self.distortion is None:
            return np.stack([(uv[:, 0] - self.cx_px) / self.fx_px, (uv[:, 1] - self.cy_px) / self.fy_px], axis=1)
        if not len(uv):
            return np.zeros((0, 2))
        import cv2

        # OpenCV runs 5 iterations by default, which leaves ~1 px near the corners of a nuPlan image;
        # iterate to convergence instead (COUNT + EPS)
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14)
        out = cv2.undistortPoints(uv.reshape(-1, 1, 2), self.K, np.asarray(self.distortion), None, None, None, criteria)
        return np.asarray(out, dtype=np.float64).reshape(-1, 2)

    def undistorted_region_px(
        self, region_px: Optional[tuple[float, float, float, float]] = None, samples_per_edge: int = 64
    ) -> Optional[tuple[float, float, float, float]]:
        """A window of the ideal pinhole image (same K) that holds every point of ``region_px`` undistorted.

        ``region_px`` (x_min, y_min, x_max, y_max; None: the image) is a window of the stored image. The
        border is undistorted at ``samples_per_edge`` points per edge and the bounding box is widened by
        the largest gap between neighbouring samples, so it holds the whole undistorted border (and so
        its inside). None when the border cannot be undistorted reliably (beyond the one-to-one radius):
        then callers must not cull by it.
        """
        u0, v0, u1, v1 = region_px if region_px is not None else (0.0, 0.0, float(self.width_px), float(self.height_px))
        if self.distortion is None:
            return (float(u0), float(v0), float(u1), float(v1))
        t = np.linspace(0.0, 1.0, samples_per_edge + 1)
        us, vs = u0 + (u1 - u0) * t, v0 + (v1 - v0) * t
        border = np.concatenate(
            [
                np.column_stack([us, np.full_like(us, v0)]),
                np.column_stack([np.full_like(vs, u1), vs]),
                np.column_stack([us[::-1], np.full_like(us, v1)]),
                np.column_stack([np.full_like(vs, u0), vs[::-1]]),
            ]
        )
        xy = self.undistort_px(border)
        if not np.all(np.isfinite(xy)) or np.any(np.sum(xy * xy, axis=1) >= self.max_radius_sq):
            return None
        back = np.column_stack(self._distort_normalised(xy[:, 0], xy[:, 1])) * [self.fx_px, self.fy_px] + [self.cx_px, self.cy_px]
        if np.abs(back - border).max() > 1e-3:  # did not converge
            return None
        ideal = xy * [self.fx_px, self.fy_px] + [self.cx_px, self.cy_px]
        gap = float(np.linalg.norm(np.diff(ideal, axis=0), axis=1).max())
        lo, hi = ideal.min(axis=0) - gap, ideal.max(axis=0) + gap
        return (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))

    def backproject(self, uv_px: np.ndarray, depth_z_m: np.ndarray) -> np.ndarray:
        """Camera-frame points ``z * K^-1 [u, v, 1]^T`` of pixels (N, 2) at z-depths (N,), the pixels undistorted first."""
        uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 2)
        z = np.asarray(depth_z_m, dtype=np.float64).reshape(-1)
        if self.distortion is not None:  # pixels of a distorted image: undistort first
            xy = self.undistort_px(uv)
            return np.stack([xy[:, 0] * z, xy[:, 1] * z, z], axis=1)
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
