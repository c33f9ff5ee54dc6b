"""Fusion rules: one depth per box from its LiDAR points and the monocular reference.

Every rule has the signature ``rule(lidar_depths_m, reference_m, params, points_cam_m=None)``
and returns a ``FusedDepth``, or None when it has no depth to give (only possible without a
reference, i.e. with the ``none`` depth backend, when LiDAR does not support the box: the box is
then reported as unlifted, never guessed). ``lidar_depths_m`` are the z-depths of the points that
project inside the box, ``points_cam_m`` the same points in the camera frame (N, 3).

- ``reference`` (the method): the points inside a box can belong to several surfaces (the element,
  its pole, the building behind, a tree in front). The monocular reference depth picks the one
  that belongs to the element: take the LiDAR depth closest to the reference; accept it when it
  lies within the tolerance ``max(tolerance_abs_m, tolerance_rel * reference)``, and then report
  the median of the points within ``band_m`` of it (the local surface, robust to one noisy
  return). Otherwise, or when no point supports the box, the reference itself is the depth and
  the source says ``mono``.
- ``lidar-cluster`` (the research's LiDAR-only variant): DBSCAN over the box's points in 3D
  (``cluster_eps_m``, ``cluster_min_points``), the cluster whose centroid is nearest the ego
  (measured from the camera, which rides on it) wins, its centroid's z is the depth. No cluster:
  the reference (``mono``), or nothing without one.
- ``lidar-median``: the median depth of all the box's points. No point: the reference, or nothing.
- ``mono``: the reference only (the LiDAR depth closest to it is still recorded, for studies).
- ``robust`` (``te_label.stages.lift.robust``): the box's points grouped into surfaces, each scored by
  its agreement with the reference under the backend's own uncertainty, the physical size the
  box implies at its depth, where its points sit in the box and their count; the best plausible
  one wins, else the reference (``mono-fallback``). It needs the box and its points' pixels
  (``context=BoxContext``, passed by the lifter to the rules in ``NEEDS_CONTEXT``).

``FusedDepth.lidar_depth_m`` is the LiDAR depth the rule looked at: the one closest to the
reference (``reference``, ``mono``), the median (``lidar-median``), the chosen cluster's centroid
depth (``lidar-cluster``); None without points.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np

from te_label.foundation.records import DEPTH_LIDAR, DEPTH_MONO
from te_label.stages.lift.robust import BoxContext, choose_depth


@dataclass(frozen=True)
class FusionParams:
    method: str = "robust"
    tolerance_rel: float = 0.2
    tolerance_abs_m: float = 1.0
    band_m: float = 0.5
    min_depth_m: float = 1.0  # LiDAR points closer to the camera than this are ignored
    cluster_eps_m: float = 0.6  # lidar-cluster: DBSCAN neighbourhood radius
    cluster_min_points: int = 2  # lidar-cluster: neighbours (the point included) that make a core point
    box_center_sigma_rel: float = 0.0  # robust: the box centre's extra 1-sigma error, share of its long side (detectors)


@dataclass(frozen=True)
class FusedDepth:
    depth_m: float
    source: str  # lidar | mono
    lidar_depth_m: Optional[float]  # the LiDAR depth the rule looked at (None: no point)
    num_support_points: int
    quality: Optional[str] = None  # robust rule: lidar | lidar-ambiguous | mono-fallback | mono
    error_bound_90_m: Optional[float] = None  # robust rule: 90% bound of the 3D center error (te_label.stages.lift.uncertainty)


def _median(values: np.ndarray) -> float:
    """``np.median`` of a 1D float array without NaN, to the bit (the mean of the middle pair is (a + b) / 2).

    A sort and two reads: ``np.median`` costs ~20-50 us per call on the few points of a box, a
    third of the lift's time per box with the ``reference`` rule.
    """
    s = np.sort(values)
    m = s.size
    return float(0.5 * (s[(m - 1) // 2] + s[m // 2]))


def _closest(depths: np.ndarray, reference_m: Optional[float]) -> Optional[float]:
    if depths.size == 0 or reference_m is None:
        return None
    return float(depths[np.argmin(np.abs(depths - reference_m))])


def _fallback(reference_m: Optional[float], lidar_depth_m: Optional[float]) -> Optional[FusedDepth]:
    return None if reference_m is None else FusedDepth(float(reference_m), DEPTH_MONO, lidar_depth_m, 0)


def fuse_reference(
    lidar_depths_m: np.ndarray, reference_m: Optional[float], params: FusionParams, points_cam_m: Optional[np.ndarray] = None
) -> Optional[FusedDepth]:
    if reference_m is None:
        raise ValueError("the reference fusion rule needs a monocular reference depth (depth backend 'none' gives none)")
    depths = np.asarray(lidar_depths_m, dtype=np.float64)
    if depths.size == 0:
        return FusedDepth(float(reference_m), DEPTH_MONO, None, 0)
    if depths.size <= SMALL_BOX_POINTS:
        return _fuse_reference_small(depths.tolist(), float(reference_m), params)
    closest = float(depths[np.argmin(np.abs(depths - reference_m))])  # the LiDAR depth closest to the reference
    tolerance = max(params.tolerance_abs_m, params.tolerance_rel * reference_m)
    if abs(closest - reference_m) > tolerance:
        return FusedDepth(float(reference_m), DEPTH_MONO, closest, 0)
    band = np.abs(depths - closest) <= params.band_m
    return FusedDepth(_median(depths[band]), DEPTH_LIDAR, closest, int(band.sum()))


SMALL_BOX_POINTS = 32  # up to this many points the reference rule runs in plain Python (numpy's per-call cost dominates)


def _fuse_reference_small(depths: list[float], reference_m: float, params: FusionParams) -> FusedDepth:
    """``fuse_reference`` on a few points, the same float64 arithmetic (the first closest point, as argmin)."""
    closest, off = depths[0], abs(depths[0] - reference_m)
    for d in depths:  # the first of the closest (a loop: ~2x faster than min() with a key function)
        e = abs(d - reference_m)
        if e < off:
            closest, off = d, e
    if off > max(params.tolerance_abs_m, params.tolerance_rel * reference_m):
        return FusedDepth(reference_m, DEPTH_MONO, closest, 0)
    band = sorted(d for d in depths if abs(d - closest) <= params.band_m)
    m = len(band)
    return FusedDepth(0.5 * (band[(m - 1) // 2] + band[m // 2]), DEPTH_LIDAR, closest, m)


def fuse_lidar_median(
    lidar_depths_m: np.ndarray, reference_m: Optional[float], params: FusionParams, points_cam_m: Optional[np.ndarray] = None
) -> Optional[FusedDepth]:
    depths = np.asarray(lidar_depths_m, dtype=np.float64)
    if depths.size == 0:
        return _fallback(reference_m, None)
    median = _median(depths)
    return FusedDepth(median, DEPTH_LIDAR, median, int(depths.size))


def fuse_mono(
    lidar_depths_m: np.ndarray, reference_m: Optional[float], params: FusionParams, points_cam_m: Optional[np.ndarray] = None
) -> Optional[FusedDepth]:
    if reference_m is None:
        raise ValueError("the mono fusion rule needs a monocular reference depth (depth backend 'none' gives none)")
    return FusedDepth(float(reference_m), DEPTH_MONO, _closest(np.asarray(lidar_depths_m, dtype=np.float64), reference_m), 0)


def dbscan(points: np.ndarray, eps_m: float, min_points: int) -> np.ndarray:
    """DBSCAN cluster labels (N,) of 3D points, -1 for noise.

    A core point has at least ``min_points`` points (itself included) within ``eps_m``; clusters
    are the core points connected through such neighbourhoods, plus the border points they reach.
    open3d's ``PointCloud.cluster_dbscan`` when open3d is installed (the ``pointcloud`` extra),
    else :func:`dbscan_scipy`. ``make bench-cluster`` (benchmarks/bench_cluster.py, 200 box-sized
    sets per size, 3-1,500 points, 2-core machine): the same clusters in every set and the same
    ``lidar-cluster`` depth, open3d 2-4x faster at every size (one OpenMP thread: 0.05 vs 0.10 ms
    at 3 points, 0.45 vs 1.3 ms at 100, 66 vs 228 ms at 1,500). Importing open3d costs ~2 s once
    per process, paid only by runs with ``lidar-cluster``.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(p) == 0 or len(p) < min_points:
        return np.full(len(p), -1, dtype=np.int64)
    try:  # function-local: open3d is an optional, heavy dependency (the pointcloud extra)
        import open3d as o3d
    except ImportError:
        return dbscan_scipy(p, eps_m, min_points)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
    return np.asarray(pcd.cluster_dbscan(eps=float(eps_m), min_points=int(min_points), print_progress=False), dtype=np.int64)


def dbscan_scipy(points: np.ndarray, eps_m: float, min_points: int) -> np.ndarray:
    """DBSCAN as :func:`dbscan` defines it, on scipy's cKDTree (used when open3d is not installed).

    Clusters numbered in order of discovery; a border point reachable from two clusters joins the
    first one found, scanning by index (as open3d does).
    """
    from scipy.spatial import cKDTree

    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    n = len(p)
    labels = np.full(n, -1, dtype=np.int64)
    if n == 0 or n < min_points:
        return labels
    neighbours = cKDTree(p).query_ball_point(p, r=eps_m)
    core = np.fromiter((len(nb) >= min_points for nb in neighbours), dtype=bool, count=n)
    cluster = 0
    for seed in range(n):
        if not core[seed] or labels[seed] != -1:
            continue
        labels[seed] = cluster
        stack = [seed]
        while stack:
            i = stack.pop()
            for j in neighbours[i]:
                if labels[j] == -1:
                    labels[j] = cluster
                    if core[j]:
                        stack.append(j)
        cluster += 1
    return labels


def fuse_lidar_cluster(
    lidar_depths_m: np.ndarray, reference_m: Optional[float], params: FusionParams, points_cam_m: Optional[np.ndarray] = None
) -> Optional[FusedDepth]:
    depths = np.asarray(lidar_depths_m, dtype=np.float64)
    if depths.size == 0:
        return _fallback(reference_m, None)
    if points_cam_m is None:
        raise ValueError("the lidar-cluster fusion rule needs the box's points in the camera frame")
    pts = np.asarray(points_cam_m, dtype=np.float64).reshape(-1, 3)
    labels = dbscan(pts, params.cluster_eps_m, params.cluster_min_points)
    if labels.max(initial=-1) < 0:
        return _fallback(reference_m, None)
    best: Optional[tuple[float, float, int]] = None
    for c in range(int(labels.max()) + 1):
        members = labels == c
        centroid = pts[members].mean(axis=0)
        dist = float(np.linalg.norm(centroid))
        if best is None or dist < best[0]:
            best = (dist, float(centroid[2]), int(members.sum()))
    assert best is not None  # labels.max() >= 0: at least one cluster
    _, depth, support = best
    return FusedDepth(depth, DEPTH_LIDAR, depth, support)


def fuse_robust(
    lidar_depths_m: np.ndarray,
    reference_m: Optional[float],
    params: FusionParams,
    points_cam_m: Optional[np.ndarray] = None,
    context: Optional[BoxContext] = None,
) -> Optional[FusedDepth]:
    if context is None:
        raise ValueError("the robust fusion rule needs the box context (box, points' pixels, focal lengths, kind)")
    if reference_m is None:
        raise ValueError("the robust fusion rule needs a monocular reference depth (depth backend 'none' gives none)")
    c = choose_depth(lidar_depths_m, reference_m, context)
    return FusedDepth(c.depth_m, c.source, c.lidar_depth_m, c.num_support_points, c.quality, c.bound_m)


FusionRule = Callable[..., Optional[FusedDepth]]

# method name -> fusion rule (depths in the box, reference depth, params, points_cam_m) -> FusedDepth | None
FUSION_METHODS: dict[str, FusionRule] = {
    "reference": fuse_reference,
    "lidar-cluster": fuse_lidar_cluster,
    "lidar-median": fuse_lidar_median,
    "mono": fuse_mono,
    "robust": fuse_robust,
}
# rules that cannot work without a monocular reference (refused with depth backend "none")
NEEDS_REFERENCE = ("reference", "mono", "robust")
# rules that look at the points' 3D positions, not only their depths
NEEDS_POINTS = ("lidar-cluster",)
# rules that look at the box itself: its size, where its points sit (``robust.BoxContext``)
NEEDS_CONTEXT = ("robust",)
