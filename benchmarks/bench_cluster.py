"""DBSCAN for ``lidar-cluster``: te-label's own (scipy cKDTree) against open3d's ``cluster_dbscan``.

``make bench-cluster``; the lift uses open3d's where it is installed (it measured faster, with the
same clusters), the own one otherwise.

    .venv/bin/python benchmarks/bench_cluster.py [--sets 300] [--json bench_out/bench_cluster.json]

Box-sized point sets as the lift sees them (the points of one box, camera frame): a sign or
light face (a small plane), its pole, a wall or tree behind, a few stray returns; 3 to 1,500
points. For each set both implementations run with the lift's defaults (eps 0.6 m, min 2
points) and the benchmark checks that they give the same clusters (the same partition of the
points, labels up to renumbering) and the same ``lidar-cluster`` depth, then times both (the
open3d time includes building its point cloud, as the lift would have to). open3d is the
``pointcloud`` extra; without it the benchmark says so and exits 0.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

from te_label.stages.lift.fuse import FusionParams, dbscan_scipy, fuse_lidar_cluster


def box_points(rng: np.random.Generator, n: int) -> np.ndarray:
    """Points of one box in the camera frame: face, pole, background, strays (z forward, metres)."""
    z = rng.uniform(8.0, 70.0)
    parts = []
    n_face = max(1, int(n * rng.uniform(0.2, 0.6)))
    face = np.c_[rng.normal(0, 0.25, n_face), rng.normal(0, 0.35, n_face), z + rng.normal(0, 0.03, n_face)]
    parts.append(face)
    n_pole = max(0, int(n * rng.uniform(0.0, 0.2)))
    parts.append(np.c_[rng.normal(0.1, 0.04, n_pole), rng.uniform(0.4, 3.0, n_pole), z + 0.1 + rng.normal(0, 0.03, n_pole)])
    n_bg = max(0, n - n_face - n_pole - 3)
    bg_z = z + rng.uniform(3.0, 25.0)
    parts.append(np.c_[rng.uniform(-1.5, 1.5, n_bg), rng.uniform(-1.5, 1.5, n_bg), bg_z + rng.normal(0, 0.1, n_bg)])
    parts.append(np.c_[rng.uniform(-2, 2, 3), rng.uniform(-2, 2, 3), rng.uniform(2.0, z + 30, 3)])  # strays
    pts = np.concatenate(parts)[:n]
    return pts[rng.permutation(len(pts))]


def open3d_dbscan(points: np.ndarray, eps_m: float, min_points: int) -> np.ndarray:
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    return np.asarray(pcd.cluster_dbscan(eps=eps_m, min_points=min_points, print_progress=False), dtype=np.int64)


def same_partition(a: np.ndarray, b: np.ndarray) -> bool:
    """The same clusters (noise the same points), labels up to renumbering."""
    if not np.array_equal(a < 0, b < 0):
        return False
    pairs = {(int(x), int(y)) for x, y in zip(a, b) if x >= 0}
    return len(pairs) == len({x for x, _ in pairs}) == len({y for _, y in pairs})


def cluster_depth(points: np.ndarray, labels: np.ndarray) -> float | None:
    """The ``lidar-cluster`` choice from given labels: the cluster centroid nearest the camera, its z."""
    best = None
    for c in range(int(labels.max(initial=-1)) + 1):
        m = labels == c
        if not m.any():
            continue
        centroid = points[m].mean(axis=0)
        d = float(np.linalg.norm(centroid))
        if best is None or d < best[0]:
            best = (d, float(centroid[2]))
    return None if best is None else best[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sets", type=int, default=300, help="point sets per size")
    ap.add_argument("--sizes", default="3,10,30,100,300,1500")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    try:
        import open3d as o3d
    except ImportError as exc:
        print(f"skipped: open3d is not installed (pip install 'te-label[pointcloud]'): {exc}")
        return
    params = FusionParams(method="lidar-cluster")
    eps, min_pts = params.cluster_eps_m, params.cluster_min_points
    rng = np.random.default_rng(0)
    report: dict = {
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}",
        "load_average": os.getloadavg(),
        "open3d": o3d.__version__,
        "eps_m": eps,
        "min_points": min_pts,
        "sizes": {},
    }
    warm = box_points(rng, 50)  # warm-up: scipy's import, open3d's thread pool
    open3d_dbscan(warm, eps, min_pts), dbscan_scipy(warm, eps, min_pts)
    print(f"{'points':>6} {'sets':>5} {'same clusters':>13} {'same depth':>10} {'own ms':>8} {'open3d ms':>9} {'open3d/own':>10}")
    for n in (int(s) for s in a.sizes.split(",")):
        sets = [box_points(rng, n) for _ in range(a.sets)]
        t0 = time.perf_counter()
        own = [dbscan_scipy(p, eps, min_pts) for p in sets]
        t1 = time.perf_counter()
        o3 = [open3d_dbscan(p, eps, min_pts) for p in sets]
        t2 = time.perf_counter()
        same = sum(same_partition(x, y) for x, y in zip(own, o3))
        same_depth = 0
        for p, x, y in zip(sets, own, o3):
            mine, theirs = cluster_depth(p, x), cluster_depth(p, y)
            fused = fuse_lidar_cluster(p[:, 2], None, params, points_cam_m=p)  # the rule as the lift runs it
            assert (None if fused is None else fused.depth_m) == theirs
            same_depth += (mine is None and theirs is None) or (
                mine is not None and theirs is not None and abs(mine - theirs) < 1e-9
            )
        own_ms, o3_ms = 1e3 * (t1 - t0) / a.sets, 1e3 * (t2 - t1) / a.sets
        report["sizes"][n] = {
            "sets": a.sets,
            "same_clusters": same,
            "same_depth": int(same_depth),
            "own_ms": round(own_ms, 4),
            "open3d_ms": round(o3_ms, 4),
            "open3d_over_own": round(o3_ms / own_ms, 3),
        }
        print(f"{n:>6} {a.sets:>5} {same:>13} {int(same_depth):>10} {own_ms:>8.3f} {o3_ms:>9.3f} {o3_ms / own_ms:>10.2f}")
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(report, indent=2) + "\n")
        print(f"saved {a.json}")


if __name__ == "__main__":
    main()
