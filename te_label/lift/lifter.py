"""Lift one frame's 2D boxes to 3D traffic elements."""

from __future__ import annotations

from typing import Optional, Sequence

import numpy as np

from te_label.depth import DepthBackend
from te_label.errors import FrameError
from te_label.lift.fuse import FUSION_METHODS, FusionParams
from te_label.lift.project import ProjectedPoints, project_to_camera
from te_label.records import BoxError, Detection2D, Frame, TrafficElement3D, te_class


def _vec(p: np.ndarray) -> tuple[float, float, float]:
    return (float(p[0]), float(p[1]), float(p[2]))


def lift_frame(
    frame: Frame,
    detections: Sequence[Detection2D],
    backend: DepthBackend,
    params: FusionParams,
    points_lidar: Optional[np.ndarray] = None,
) -> list[TrafficElement3D]:
    """3D elements for the detections of a frame, in detection order.

    ``points_lidar`` is the frame's sweep in its own frame (None: no LiDAR, mono only).
    """
    token = frame.key.frame_token
    by_camera: dict[str, list[tuple[int, Detection2D]]] = {}
    for i, det in enumerate(detections):
        by_camera.setdefault(det.camera, []).append((i, det))
    results: dict[int, TrafficElement3D] = {}
    fuse = FUSION_METHODS[params.method]
    for cam_name, items in by_camera.items():
        try:
            view = frame.camera(cam_name)
        except KeyError as exc:
            raise FrameError(token, str(exc.args[0]), stage="lift") from None
        cam = view.camera
        dets = []
        for i, det in items:
            try:
                box = det.box.validated(cam.width_px, cam.height_px)
                te_class(det.class_id)
            except (BoxError, ValueError) as exc:
                raise FrameError(token, f"{cam_name} box {i} (te_id {det.te_id!r}): {exc}", view.image_path, "boxes") from None
            dets.append(Detection2D(det.camera, box, det.class_id, det.score, det.te_id if det.te_id is not None else f"{cam_name}:{i}"))

        projected: Optional[ProjectedPoints] = None
        lidar_SE3_cam = None
        if points_lidar is not None and frame.lidar is not None:
            cam_SE3_lidar = frame.cam_SE3_lidar(cam_name)
            lidar_SE3_cam = cam_SE3_lidar.inverse()
            projected = project_to_camera(points_lidar, cam_SE3_lidar, cam, params.min_depth_m)

        refs = backend.estimate(frame, view, dets)
        if len(refs) != len(dets):
            raise FrameError(token, f"depth backend {backend.name} returned {len(refs)} depths for {len(dets)} boxes", stage="depth")
        centers_uv = np.array([d.box.center_px for d in dets], dtype=np.float64).reshape(-1, 2)
        rays_z = cam.ray_dirs_cam(centers_uv)[:, 2] if len(dets) else np.zeros(0)
        for j, ((i, _), det, ref) in enumerate(zip(items, dets, refs)):
            if not ref.is_metric:
                raise FrameError(token, f"depth backend {backend.name} gives relative depth; a metric reference is needed", stage="depth")
            ref_z = ref.depth_m if ref.is_z_depth else ref.depth_m * rays_z[j]
            if not np.isfinite(ref_z) or ref_z <= 0:
                raise FrameError(token, f"depth backend {backend.name} returned depth {ref_z} for box {i}", stage="depth")
            if projected is not None:
                inside = projected.in_box(det.box.x_min_px, det.box.y_min_px, det.box.x_max_px, det.box.y_max_px)
                depths = projected.depth_m[inside]
            else:
                depths = np.zeros(0)
            fused = fuse(depths, ref_z, params)
            p_cam = cam.backproject(centers_uv[j : j + 1], np.array([fused.depth_m]))[0]
            p_ego = cam.ego_SE3_cam.transform_points(p_cam)
            p_lidar = lidar_SE3_cam.transform_points(p_cam) if lidar_SE3_cam is not None else None
            cls = te_class(det.class_id)
            results[i] = TrafficElement3D(
                te_id=str(det.te_id),
                camera=cam_name,
                class_id=cls.class_id,
                class_name=cls.name,
                kind=cls.kind,
                score=float(det.score),
                box=det.box,
                center_u_px=float(centers_uv[j, 0]),
                center_v_px=float(centers_uv[j, 1]),
                depth_m=float(fused.depth_m),
                depth_source=fused.source,
                reference_depth_m=float(ref_z),
                reference_source=backend.name,
                lidar_depth_m=fused.lidar_depth_m,
                num_lidar_points=int(depths.size),
                num_support_points=fused.num_support_points,
                center_cam_m=_vec(p_cam),
                center_lidar_m=_vec(p_lidar) if p_lidar is not None else None,
                center_ego_m=_vec(p_ego),
            )
    return [results[i] for i in range(len(detections))]
