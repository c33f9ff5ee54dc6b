"""The method's fusion rule: the LiDAR depth closest to the monocular reference.

The points inside a box can belong to several surfaces (the element, its pole, the building
behind, a tree in front). The monocular reference depth picks the one that belongs to the
element: take the LiDAR depth closest to the reference; accept it when it lies within the
tolerance ``max(tolerance_abs_m, tolerance_rel * reference)``, and then report the median of the
points within ``band_m`` of it (the local surface, robust to one noisy return). Otherwise, or
when no point supports the box, the reference itself is the depth and the source says ``mono``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from te_label.records import DEPTH_LIDAR, DEPTH_MONO


@dataclass(frozen=True)
class FusionParams:
    method: str = "reference"
    tolerance_rel: float = 0.2
    tolerance_abs_m: float = 1.0
    band_m: float = 0.5
    min_depth_m: float = 1.0  # LiDAR points closer to the camera than this are ignored


@dataclass(frozen=True)
class FusedDepth:
    depth_m: float
    source: str  # lidar | mono
    lidar_depth_m: Optional[float]  # closest LiDAR depth to the reference (None: no point)
    num_support_points: int


def fuse_reference(lidar_depths_m: np.ndarray, reference_m: float, params: FusionParams) -> FusedDepth:
    depths = np.asarray(lidar_depths_m, dtype=np.float64)
    if depths.size == 0:
        return FusedDepth(float(reference_m), DEPTH_MONO, None, 0)
    closest = float(depths[np.argmin(np.abs(depths - reference_m))])
    tolerance = max(params.tolerance_abs_m, params.tolerance_rel * reference_m)
    if abs(closest - reference_m) > tolerance:
        return FusedDepth(float(reference_m), DEPTH_MONO, closest, 0)
    band = np.abs(depths - closest) <= params.band_m
    return FusedDepth(float(np.median(depths[band])), DEPTH_LIDAR, closest, int(band.sum()))


# method name -> fusion function (depths in the box, reference depth, params) -> FusedDepth
FUSION_METHODS = {"reference": fuse_reference}
