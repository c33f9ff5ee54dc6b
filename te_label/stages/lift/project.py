"""Project a LiDAR sweep into a camera image, culling to the camera frustum first.

A 360-degree sweep has most of its points outside a camera's view (about 5/6 for a front
camera). Before anything is transformed in double precision, the points are tested against the
view frustum, expressed in the LiDAR frame: the near plane ``z_cam = min_depth_m`` and the four
planes through the camera center and the image (or ``region_px``) borders. The test is five
linear functions of the points' float32 coordinates, with a safety margin (0.01 m on the near
plane, 2 px on the sides, far above float32 rounding), so it only ever keeps too many points;
the survivors then go through exactly the same double-precision transform, near test,
projection and image test as without the cull. The selected points are therefore the same, and their pixels and depths equal
to the last bit but for BLAS rounding differences of order 1e-15.

The lift passes its boxes too (``boxes_px``): of the frustum's survivors, only those whose float32
pixel lands in a coarse grid cell touched by a box (grown by the side margin) go on, so the points
between the boxes are never transformed in double precision; every point inside a box is kept, with
the same pixel and depth as without the cull.

A camera with lens distortion is culled by the same planes around the window of the ideal pinhole
image that holds the (region of the) stored image undistorted (``PinholeCamera.undistorted_region_px``,
a superset by construction); where that window cannot be found reliably the cull is skipped.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

from te_label.foundation.geometry import SE3, PinholeCamera

NEAR_MARGIN_M = 0.01
CULL_CHUNK = 32768  # points per step of the frustum test
# boxes x points up to which ``in_boxes`` tests every box against every point in one broadcast (~2 MB of masks)
BROADCAST_MAX = 1 << 21
SIDE_MARGIN_PX = 2.0


@dataclass(frozen=True, eq=False)
class ProjectedPoints:
    """LiDAR points that land in the image (or the region asked for) in front of the camera."""

    uv_px: np.ndarray  # (M, 2)
    depth_m: np.ndarray  # (M,) z in the camera frame
    index: np.ndarray  # (M,) row in the sweep
    points_cam_m: Optional[np.ndarray] = None  # (M, 3) in the camera frame

    def __len__(self) -> int:
        return len(self.depth_m)

    def in_box(self, x_min: float, y_min: float, x_max: float, y_max: float) -> np.ndarray:
        u, v = self.uv_px[:, 0], self.uv_px[:, 1]
        return (u >= x_min) & (u <= x_max) & (v >= y_min) & (v <= y_max)

    def in_boxes(self, boxes_px: Sequence[tuple[float, float, float, float]]) -> list[np.ndarray]:
        """Per box (x_min, y_min, x_max, y_max): the rows inside it, ascending (the points ``in_box`` selects, in order).

        The points are ordered by their pixel column once (a radix sort of small integers) and each
        box takes its columns by binary search, then tests only those points exactly: a box costs its
        own points, not a pass over all of them.
        """
        u, v = self.uv_px[:, 0], self.uv_px[:, 1]
        b = np.asarray(boxes_px, dtype=np.float64).reshape(-1, 4)
        if len(b) == 0:
            return []
        if len(b) * len(u) <= BROADCAST_MAX:
            # few points (the sweep culled to the boxes' union): every box against every point at once, in ~10
            # numpy calls, not ~10 per box; np.nonzero lists each box's points in ascending order
            inside = u >= b[:, 0:1]
            inside &= u <= b[:, 2:3]
            inside &= v >= b[:, 1:2]
            inside &= v <= b[:, 3:4]
            box_of, point = np.nonzero(inside)
            ends = np.searchsorted(box_of, np.arange(len(b) + 1)).tolist()  # slices, not np.split (5x its cost here)
            return [point[lo:hi] for lo, hi in zip(ends[:-1], ends[1:])]
        if len(u) == 0 or not (u.min() >= 0 and u.max() < 32767):  # not image pixels: one mask per box
            return [np.flatnonzero(self.in_box(*box)) for box in b.tolist()]
        col = u.astype(np.int16)  # floor(u) for u >= 0; u >= x_min gives col >= floor(x_min), likewise x_max
        order = np.argsort(col, kind="stable")  # radix sort for 16-bit keys: O(n)
        col_sorted = col[order]
        lo = np.searchsorted(col_sorted, np.floor(b[:, 0]), side="left")
        hi = np.searchsorted(col_sorted, np.floor(b[:, 2]), side="right")
        out = []
        for k, (x_min, y_min, x_max, y_max) in enumerate(b.tolist()):
            cand = order[lo[k] : hi[k]]
            u_c, v_c = u[cand], v[cand]
            out.append(np.sort(cand[(u_c >= x_min) & (u_c <= x_max) & (v_c >= y_min) & (v_c <= y_max)]))
        return out


def frustum_planes_lidar(
    cam_SE3_lidar: SE3, camera: PinholeCamera, min_depth_m: float, region_px: Optional[tuple[float, float, float, float]] = None
) -> tuple[np.ndarray, np.ndarray]:
    """(3, 5) normals and (5,) offsets: a LiDAR point p is inside when ``p @ G + g > 0`` for all 5.

    Planes, in the camera frame (q = R p + t), with the margins: near ``q_z - (min_depth_m - m)``,
    left ``fx q_x + (cx - u0 + s) q_z``, right ``(u1 - cx + s) q_z - fx q_x``, likewise top and bottom.
    ``region_px`` is a window of the ideal pinhole image (for a distorted camera, see ``frustum_cull``).
    """
    u0, v0, u1, v1 = region_px if region_px is not None else (0.0, 0.0, float(camera.width_px), float(camera.height_px))
    fx, fy, cx, cy, s = camera.fx_px, camera.fy_px, camera.cx_px, camera.cy_px, SIDE_MARGIN_PX
    a_cam = np.array(
        [
            [0.0, 0.0, 1.0],
            [fx, 0.0, cx - u0 + s],
            [-fx, 0.0, u1 - cx + s],
            [0.0, fy, cy - v0 + s],
            [0.0, -fy, v1 - cy + s],
        ]
    )
    d_cam = np.array([-(min_depth_m - NEAR_MARGIN_M), 0.0, 0.0, 0.0, 0.0])
    R, t = cam_SE3_lidar.rotation, cam_SE3_lidar.translation
    G = (a_cam @ R).T  # a . (R p + t) = (R^T a) . p + a . t
    g = a_cam @ t + d_cam
    return G, g


def frustum_cull(
    points_lidar: np.ndarray,
    cam_SE3_lidar: SE3,
    camera: PinholeCamera,
    min_depth_m: float,
    region_px: Optional[tuple[float, float, float, float]] = None,
    boxes_px: Optional[Sequence[tuple[float, float, float, float]]] = None,
) -> np.ndarray:
    """Rows of the sweep that may project into the image (or region) in front of the camera (a superset).

    ``boxes_px`` (x_min, y_min, x_max, y_max): keep (a superset of) the points in these boxes only (a
    pinhole camera; with distortion the region cull alone applies).
    """
    if camera.distortion is not None:
        region_px = camera.undistorted_region_px(region_px)
        if region_px is None:  # no reliable window: keep every point (the plain path decides)
            return np.arange(len(points_lidar))
    G, g = frustum_planes_lidar(cam_SE3_lidar, camera, min_depth_m, region_px)
    dtype = np.float32 if points_lidar.dtype == np.float32 else np.float64
    # The cost per point is what matters (a 200k-point sweep, ~5% of it survives). One transposed copy of
    # the coordinates (3, N), then one wide (5, 3) x (3, N) product for the five planes. Measured on the
    # 2-core machine, 200k points: with the sweep in cache 0.32 ms for the copy (three column copies: 0.47)
    # and 0.51 ms for the planes (column arithmetic: 0.82; an (N, 5) x (5, 5) product of the rows as
    # stored: 2.5); on benchmarks/bench_lift.py's frames, which come from memory, 1.64 ms in all against
    # 1.75 ms for column arithmetic: reading the sweep is most of it.
    Gt, gc = G.T.astype(dtype), g.astype(dtype)[:, None]
    found = []
    # in chunks whose temporaries stay in a core's cache (1 MiB here): 1.52 against 1.65 ms for 200k points
    for start in range(0, len(points_lidar), CULL_CHUNK):
        xyz: np.ndarray = np.ascontiguousarray(points_lidar[start : start + CULL_CHUNK, :3].T, dtype=dtype)
        f: np.ndarray = Gt @ xyz
        f += gc
        keep = f[0] > 0
        for plane in range(1, 5):
            keep &= f[plane] > 0
        found.append(np.flatnonzero(keep) + start)
    rows = np.concatenate(found) if found else np.zeros(0, dtype=np.intp)
    if boxes_px is None or camera.distortion is not None or not len(boxes_px) or min_depth_m <= 2 * NEAR_MARGIN_M:
        return rows
    # Then only the boxes' union: the survivors' pixels in float32 (good to ~1e-2 px, far inside the
    # SIDE_MARGIN_PX margin), tested against a coarse grid of cells that cover every box grown by the margin.
    # A point of a box always lands in a marked cell; points between the boxes mostly do not, and are not
    # transformed in double precision. On benchmarks/bench_lift.py's NAVSIM-size frames (20 boxes) ~5,000
    # region survivors become ~500.
    xyz = np.ascontiguousarray(np.take(points_lidar, rows, axis=0)[:, :3].T, dtype=dtype)
    q: np.ndarray = cam_SE3_lidar.rotation.astype(dtype) @ xyz
    q += cam_SE3_lidar.translation.astype(dtype)[:, None]
    inv_z = 1.0 / q[2]  # > 0: the near plane holds (z_cam > min_depth_m - NEAR_MARGIN_M > 0)
    grid = _box_cells(boxes_px, camera.width_px, camera.height_px)
    col = q[0] * inv_z
    col *= dtype(camera.fx_px / CELL_PX)
    col += dtype(camera.cx_px / CELL_PX)
    row = q[1] * inv_z
    row *= dtype(camera.fy_px / CELL_PX)
    row += dtype(camera.cy_px / CELL_PX)
    # a point outside the image falls in an edge cell when clipped (kept only where that cell is marked; the exact
    # test drops it); truncation is the floor for the clipped, non-negative values
    ci = np.clip(col, 0, grid.shape[1] - 1).astype(np.intp)
    ri = np.clip(row, 0, grid.shape[0] - 1).astype(np.intp)
    return rows[grid[ri, ci]]


CELL_PX = 8.0


def _box_cells(boxes_px: Sequence[tuple[float, float, float, float]], width_px: int, height_px: int) -> np.ndarray:
    """A boolean grid of CELL_PX cells over the image, True where a box (grown by SIDE_MARGIN_PX) overlaps the cell."""
    n_cols, n_rows = int(width_px // CELL_PX) + 1, int(height_px // CELL_PX) + 1
    grid = np.zeros((n_rows, n_cols), dtype=bool)
    m = SIDE_MARGIN_PX
    for x_min, y_min, x_max, y_max in boxes_px:
        c0, c1 = max(int((x_min - m) // CELL_PX), 0), min(int((x_max + m) // CELL_PX), n_cols - 1)
        r0, r1 = max(int((y_min - m) // CELL_PX), 0), min(int((y_max + m) // CELL_PX), n_rows - 1)
        grid[r0 : r1 + 1, c0 : c1 + 1] = True
    return grid


def project_to_camera(
    points_lidar: np.ndarray,
    cam_SE3_lidar: SE3,
    camera: PinholeCamera,
    min_depth_m: float = 1.0,
    region_px: Optional[tuple[float, float, float, float]] = None,
    keep_points_cam: bool = False,
    cull: bool = True,
    boxes_px: Optional[Sequence[tuple[float, float, float, float]]] = None,
) -> ProjectedPoints:
    """Points in front of the camera (z > min_depth_m) that land in the image.

    ``region_px`` (x_min, y_min, x_max, y_max) culls further to a window of the image (e.g. the union
    of the boxes): points outside it may be dropped, points inside are all kept. ``cull=False`` skips
    the frustum cull (the plain path; same result, slower). ``boxes_px``: only the points in these boxes
    are needed; others may be dropped (the lift's per-box membership is unchanged).
    """
    if cull and len(points_lidar):
        rows = frustum_cull(points_lidar, cam_SE3_lidar, camera, min_depth_m, region_px, boxes_px)
        xyz = np.asarray(np.take(points_lidar, rows, axis=0)[:, :3], dtype=np.float64)  # take: faster than [rows, :3]
    else:
        rows = None
        xyz = np.asarray(points_lidar[:, :3], dtype=np.float64)
    points_cam = cam_SE3_lidar.transform_points(xyz).reshape(-1, 3)
    front = points_cam[:, 2] > min_depth_m
    idx = np.flatnonzero(front)
    uv, z = camera.project_cam(points_cam[idx])
    keep = camera.in_image(uv)
    index = idx[keep] if rows is None else rows[idx[keep]]
    return ProjectedPoints(uv[keep], z[keep], index, points_cam[idx[keep]] if keep_points_cam else None)
