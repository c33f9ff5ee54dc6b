"""Camera models for the viewing rays: from the run's dataset adapter, else fitted from the shard.

The frames shard holds, per element, ``center_cam_m`` and ``center_ego_m = ego_SE3_cam * center_cam_m``,
so the ray direction in the camera frame is ``center_cam_m / |center_cam_m|`` without any intrinsics;
what a ray needs besides is the camera's pose, ``world_SE3_cam``. Sources, in order of preference:

1. ``adapter``: the run's dataset adapter (``RUN/config.json``: dataset, dataroot, version, cameras):
   per camera its own ``ego_SE3_cam``, intrinsics and ego pose at the camera's time, and the LiDAR
   pose at the sweep's time. Used for a frame only when it reproduces the shard (the frame's pose and
   every element's ``center_ego_m`` within 1 mm), so a dataroot that is not the labelled one is never
   trusted.
2. ``shard-fit``: per scene and camera, ``ego_SE3_cam`` fitted (Kabsch) to all the scene's
   ``(center_cam_m, center_ego_m)`` pairs (exact, the lift is rigid: accepted when the residual is
   under 1 mm and the points are not collinear), the focal length fitted to ``center_u_px``; the
   world pose is the row's ``world_SE3_ego`` (at the first camera's time, so other cameras are off by
   the ego motion between camera times); the LiDAR frame only where the frame has three or more
   non-collinear elements to fit ``lidar_SE3_cam`` to (else the aggregated LiDAR center is null).
3. ``none``: no rays; elements are put in the world with the row pose and associated by 3D proximity.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Mapping, Optional, Sequence

import numpy as np

from te_label.foundation.errors import TELabelError
from te_label.foundation.geometry import SE3, GeometryError
from te_label.foundation.records import FrameKey

FIT_TOLERANCE_M = 1e-3
MIN_SPREAD_M = 0.05  # second singular value of the centered points: not collinear


@dataclass(frozen=True, eq=False)
class CameraPose:
    """One camera of one frame: its pose in the world and the frames to re-express a point in."""

    world_SE3_cam: SE3
    ego_SE3_world: SE3  # ego at the camera's time
    lidar_SE3_world: Optional[SE3]  # the sweep's frame at its time; None when unknown
    fx_px: float
    source: str  # adapter | shard-fit


def pose_from_row(values: Optional[Sequence[float]]) -> Optional[SE3]:
    """The row's world_SE3_ego (4x4 row-major), or None when absent or not a rigid transform."""
    if values is None:
        return None
    m = np.asarray(values, dtype=np.float64)
    if m.shape != (16,) or not np.all(np.isfinite(m)):
        return None
    try:
        return SE3.from_matrix(m.reshape(4, 4))
    except GeometryError:
        return None


def fit_rigid(src: np.ndarray, dst: np.ndarray) -> Optional[tuple[SE3, float]]:
    """``dst_SE3_src`` fitted to point pairs (Kabsch), with the largest residual; None when the
    points are too few or collinear."""
    src = np.asarray(src, dtype=np.float64).reshape(-1, 3)
    dst = np.asarray(dst, dtype=np.float64).reshape(-1, 3)
    if len(src) < 3:
        return None
    cs, cd = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - cs, dst - cd
    if np.linalg.svd(a, compute_uv=False)[1] < MIN_SPREAD_M:
        return None
    u, _, vt = np.linalg.svd(a.T @ b)
    sign = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    r = vt.T @ np.diag([1.0, 1.0, sign]) @ u.T
    t = cd - r @ cs
    try:
        se3 = SE3(r, t)
    except GeometryError:
        return None
    resid = float(np.linalg.norm(se3.transform_points(src) - dst, axis=1).max())
    return se3, resid


def fit_focal(u_px: np.ndarray, x_over_z: np.ndarray) -> Optional[float]:
    """fx from ``u = fx * x/z + cx`` (least squares), or None when the points do not spread."""
    u, x = np.asarray(u_px, dtype=np.float64), np.asarray(x_over_z, dtype=np.float64)
    if len(u) < 2 or np.ptp(x) < 1e-3:
        return None
    a = np.stack([x, np.ones_like(x)], axis=1)
    (fx, _), *_ = np.linalg.lstsq(a, u, rcond=None)
    return float(fx) if fx > 0 else None


def _tes_of(row: Mapping[str, Any], camera: str) -> list[Mapping[str, Any]]:
    return [t for t in row.get("tes") or () if t["camera"] == camera]


class AdapterCalibration:
    """Camera poses of a frame from the dataset adapter, checked against the shard row."""

    def __init__(self, adapter: Any, log: Callable[[str], None]) -> None:
        self.adapter, self.log = adapter, log
        self.rejected = 0
        self._warned = False

    def views(self, row: Mapping[str, Any], row_pose: SE3) -> Optional[dict[str, CameraPose]]:

        key = FrameKey(row["dataset"], row["log"], row["scene"], row["scene_token"], row["frame_token"], int(row["timestamp_us"]))
        try:
            frame = self.adapter.load_frame(key)
        except (TELabelError, KeyError, GeometryError, OSError) as exc:
            return self._reject(row, f"the adapter cannot load it ({exc})")
        if not frame.cameras:
            return self._reject(row, "the adapter gives no camera")
        if not frame.cameras[0].world_SE3_ego.allclose(row_pose, atol=FIT_TOLERANCE_M):
            return self._reject(row, "the adapter's ego pose differs from the shard's")
        lidar_SE3_world = None
        if frame.lidar is not None:
            lidar_SE3_world = frame.lidar.world_SE3_ego.compose(frame.lidar.ego_SE3_lidar).inverse()
        out: dict[str, CameraPose] = {}
        for view in frame.cameras:
            ego_SE3_cam = view.camera.ego_SE3_cam
            tes = _tes_of(row, view.name)
            if tes:
                cam = np.array([t["center_cam_m"] for t in tes], dtype=np.float64)
                ego = np.array([t["center_ego_m"] for t in tes], dtype=np.float64)
                if np.abs(ego_SE3_cam.transform_points(cam) - ego).max() > FIT_TOLERANCE_M:
                    return self._reject(row, f"the adapter's {view.name} calibration does not reproduce the shard's centers")
            world_SE3_cam = view.world_SE3_ego.compose(ego_SE3_cam)
            out[view.name] = CameraPose(
                world_SE3_cam, view.world_SE3_ego.inverse(), lidar_SE3_world, view.camera.fx_px, "adapter"
            )
        missing = {t["camera"] for t in row.get("tes") or ()} - set(out)
        if missing:
            return self._reject(row, f"the adapter has no camera {sorted(missing)}")
        return out

    def _reject(self, row: Mapping[str, Any], why: str) -> None:
        self.rejected += 1
        if not self._warned:
            self.log(f"note: frame {row['frame_token']}: {why}; such frames use the calibration fitted from the shard")
            self._warned = True
        return None


class SceneFit:
    """``ego_SE3_cam`` and fx per camera fitted to one scene's rows (the shard-fit source)."""

    def __init__(self, rows: Sequence[Mapping[str, Any]]) -> None:
        pairs: dict[str, tuple[list, list, list]] = {}
        for row in rows:
            for t in row.get("tes") or ():
                cam, ego, uv = pairs.setdefault(t["camera"], ([], [], []))
                cam.append(t["center_cam_m"])
                ego.append(t["center_ego_m"])
                uv.append(t["center_u_px"])
        self.ego_SE3_cam: dict[str, SE3] = {}
        self.fx_px: dict[str, Optional[float]] = {}
        for camera, (cam, ego, u) in pairs.items():
            cam_a = np.asarray(cam, dtype=np.float64)
            fit = fit_rigid(cam_a, np.asarray(ego, dtype=np.float64))
            if fit is None or fit[1] > FIT_TOLERANCE_M:
                continue
            self.ego_SE3_cam[camera] = fit[0]
            with np.errstate(divide="ignore", invalid="ignore"):
                self.fx_px[camera] = fit_focal(np.asarray(u), cam_a[:, 0] / cam_a[:, 2])

    def views(self, row: Mapping[str, Any], row_pose: SE3, default_focal_px: float) -> Optional[dict[str, CameraPose]]:
        tes = list(row.get("tes") or ())
        cameras = {t["camera"] for t in tes}
        if not cameras or not cameras <= set(self.ego_SE3_cam):
            return None
        out = {}
        for camera in cameras:
            ego_SE3_cam = self.ego_SE3_cam[camera]
            lidar_SE3_world = None
            with_lidar = [t for t in tes if t["camera"] == camera and t.get("center_lidar_m") is not None]
            fit = fit_rigid(
                np.array([t["center_cam_m"] for t in with_lidar]).reshape(-1, 3),
                np.array([t["center_lidar_m"] for t in with_lidar]).reshape(-1, 3),
            )
            world_SE3_cam = row_pose.compose(ego_SE3_cam)
            if fit is not None and fit[1] <= FIT_TOLERANCE_M:
                lidar_SE3_world = fit[0].compose(world_SE3_cam.inverse())
            out[camera] = CameraPose(
                world_SE3_cam, row_pose.inverse(), lidar_SE3_world, self.fx_px.get(camera) or default_focal_px, "shard-fit"
            )
        return out


__all__ = ["CameraPose", "AdapterCalibration", "SceneFit", "fit_rigid", "fit_focal", "pose_from_row"]
