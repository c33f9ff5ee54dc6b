"""LiDAR file readers. Each returns (N, >=3) float points in the sensor frame or raises FrameError."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from te_label.foundation.errors import FrameError
from te_label.io.datasets.values import MAX_LIDAR_BYTES, regular_file

NUSCENES_BIN_FIELDS = 5  # x, y, z, intensity, ring (float32)


def load_nuscenes_bin(path: Path, frame_token: str) -> np.ndarray:
    """A nuScenes ``.pcd.bin`` sweep: float32 records of (x, y, z, intensity, ring)."""
    path = Path(path)
    record_bytes = 4 * NUSCENES_BIN_FIELDS
    size = regular_file(path, frame_token, "lidar", "LiDAR file", MAX_LIDAR_BYTES)
    if size % record_bytes:
        raise FrameError(
            frame_token,
            f"LiDAR file size {size} B is not a multiple of the {record_bytes} B record "
            f"(float32 x{NUSCENES_BIN_FIELDS}); the file is truncated or not a nuScenes sweep",
            path,
            "lidar",
        )
    try:
        points = np.fromfile(path, dtype=np.float32).reshape(-1, NUSCENES_BIN_FIELDS)
    except OSError as exc:
        raise FrameError(frame_token, f"LiDAR file cannot be read: {exc}", path, "lidar") from None
    return check_points(points, frame_token, path)


def check_points(points: np.ndarray, frame_token: str, path: Path) -> np.ndarray:
    xyz = points[:, :3]
    # fast path: NaN and inf propagate through a sum. Of every field of a contiguous array (one SIMD pass: 0.04
    # against 0.16 ms for a float64 sum of the strided x, y, z of 27k points); a non-finite intensity, or an
    # overflow of the float32 sum, only sends the sweep to the exact test of x, y, z below
    whole = points if points.flags.c_contiguous else xyz
    if np.isfinite(whole.sum()):
        return points
    bad = ~np.all(np.isfinite(xyz), axis=1)
    if bad.any():
        first = int(np.argmax(bad))
        raise FrameError(
            frame_token,
            f"LiDAR file has {int(bad.sum())} non-finite (NaN/inf) points, first at index {first}",
            path,
            "lidar",
        )
    return points
