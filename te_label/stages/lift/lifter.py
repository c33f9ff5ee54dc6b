"""Lift one frame's 2D boxes to 3D traffic elements.

Per camera that has boxes (and only then): the sweep is culled to the frustum of the boxes'
union and projected once, the depth backend is asked once for all those cameras together (dense
networks batch them), each box's points are fused with its reference by the configured rule,
and the box centers are back-projected together. A frame without boxes never reaches the depth
backend.
"""

from __future__ import annotations

from typing import Optional, Sequence, Union

import numpy as np

from te_label.foundation.errors import FrameError
from te_label.foundation.records import BoxError, CameraView, Detection2D, Frame, TrafficElement3D, te_class
from te_label.foundation.records.te3d import UNLIFTED_NO_LIDAR, UnliftedTE
from te_label.io.datasets.images import FrameImages
from te_label.stages.depth import BoxDepth, DepthBackend, provides_reference
from te_label.stages.lift.fuse import FUSION_METHODS, NEEDS_CONTEXT, NEEDS_POINTS, NEEDS_REFERENCE, FusionParams
from te_label.stages.lift.project import ProjectedPoints, project_to_camera
from te_label.stages.lift.robust import BoxContext, reference_sigma_log
from te_label.stages.lift.uncertainty import box_center_sigma_px


def _vec3(p: list[float]) -> tuple[float, float, float]:
    return (p[0], p[1], p[2])


_NO_DEPTHS = np.zeros(0)
_NO_DEPTHS.setflags(write=False)


def _opt(x: Optional[float]) -> Optional[float]:
    return None if x is None else float(x)


def _references(
    frame: Frame, backend: DepthBackend, items: list[tuple[CameraView, list[Detection2D]]], images: Optional[FrameImages]
) -> list[list[Optional[BoxDepth]]]:
    """One reference per box, per camera; the backend is called once per frame when it can batch cameras."""
    if not provides_reference(backend):
        return [[None] * len(dets) for _, dets in items]
    estimate_views = getattr(backend, "estimate_views", None)
    if estimate_views is not None and images is not None and getattr(backend, "reads_images", False):
        refs = estimate_views(frame, items, images)
    elif estimate_views is not None:
        refs = estimate_views(frame, items)
    else:
        refs = [backend.estimate(frame, view, dets) for view, dets in items]
    for (view, dets), r in zip(items, refs):
        if len(r) != len(dets):
            raise FrameError(
                frame.key.frame_token,
                f"depth backend {backend.name} returned {len(r)} depths for {len(dets)} {view.name} boxes",
                view.image_path,
                "depth",
            )
    return [list(r) for r in refs]


def _region(dets: Sequence[Detection2D]) -> tuple[float, float, float, float]:
    return (
        min(d.box.x_min_px for d in dets),
        min(d.box.y_min_px for d in dets),
        max(d.box.x_max_px for d in dets),
        max(d.box.y_max_px for d in dets),
    )


def lift_frame(
    frame: Frame,
    detections: Sequence[Detection2D],
    backend: DepthBackend,
    params: FusionParams,
    points_lidar: Optional[np.ndarray] = None,
    images: Optional[FrameImages] = None,
) -> list[Union[TrafficElement3D, UnliftedTE]]:
    """3D elements for the detections of a frame, in detection order.

    ``points_lidar`` is the frame's sweep in its own frame (None: no LiDAR, mono only). ``images``:
    the frame's decoded camera images, shared with the detector, so a dense depth network reads
    nothing again (None: the backend reads what it needs). A box that
    the rule cannot lift (depth backend ``none`` and no LiDAR support) comes back as an
    ``UnliftedTE``, which ``FrameRecord`` files under ``unlifted``.
    """
    token = frame.key.frame_token
    try:
        fuse = FUSION_METHODS[params.method]
    except KeyError:
        raise FrameError(
            token, f"unknown fusion method {params.method!r} (known: {sorted(FUSION_METHODS)})", stage="lift"
        ) from None
    has_reference = provides_reference(backend)
    if not has_reference and params.method in NEEDS_REFERENCE:
        raise FrameError(
            token,
            f"fusion method {params.method} needs a reference depth, but depth backend {backend.name} gives none",
            stage="lift",
        )
    want_points = params.method in NEEDS_POINTS
    want_context = params.method in NEEDS_CONTEXT

    by_camera: dict[str, list[int]] = {}
    for i, det in enumerate(detections):
        by_camera.setdefault(det.camera, []).append(i)
    items: list[tuple[CameraView, list[Detection2D]]] = []
    for cam_name, indices in by_camera.items():
        try:
            view = frame.camera(cam_name)
        except KeyError as exc:
            raise FrameError(token, str(exc.args[0]), stage="lift") from None
        cam = view.camera
        dets = []
        for i in indices:
            det = detections[i]
            try:
                box = det.box.validated(cam.width_px, cam.height_px)
                te_class(det.class_id)
            except (BoxError, ValueError) as exc:
                raise FrameError(token, f"{cam_name} box {i} (te_id {det.te_id!r}): {exc}", view.image_path, "boxes") from None
            if box is det.box and det.te_id is not None:
                dets.append(det)  # valid as given: the same record
            else:
                te_id = det.te_id if det.te_id is not None else f"{cam_name}:{i}"
                dets.append(Detection2D(det.camera, box, det.class_id, det.score, te_id, kind=det.kind))
        items.append((view, dets))

    refs_per_camera = _references(frame, backend, items, images)
    results: dict[int, Union[TrafficElement3D, UnliftedTE]] = {}
    for (view, dets), indices, refs in zip(items, by_camera.values(), refs_per_camera):
        cam = view.camera
        cam_name = view.name
        projected: Optional[ProjectedPoints] = None
        lidar_SE3_cam = None
        boxes_px = [(d.box.x_min_px, d.box.y_min_px, d.box.x_max_px, d.box.y_max_px) for d in dets]
        if points_lidar is not None and frame.lidar is not None:
            cam_SE3_lidar = frame.cam_SE3_lidar(cam_name)
            lidar_SE3_cam = cam_SE3_lidar.inverse()
            # culled to the boxes' union: only their points are used below
            projected = project_to_camera(
                points_lidar,
                cam_SE3_lidar,
                cam,
                params.min_depth_m,
                region_px=_region(dets),
                keep_points_cam=want_points,
                boxes_px=boxes_px,
            )
        centers_uv = np.array([d.box.center_px for d in dets], dtype=np.float64).reshape(-1, 2)
        rays_z = cam.ray_dirs_cam(centers_uv)[:, 2]
        # each box's points by binary search over the points sorted by u, not a mask over all of them per box
        members = projected.in_boxes(boxes_px) if projected is not None else None
        sigma_log = reference_sigma_log(backend) if want_context else 0.0

        fused_list = []
        for j, (i, det, ref) in enumerate(zip(indices, dets, refs)):
            ref_z: Optional[float] = None
            if ref is not None:
                if not ref.is_metric:
                    raise FrameError(
                        token,
                        f"depth backend {backend.name} gives relative depth; a metric reference is needed",
                        view.image_path,
                        "depth",
                    )
                ref_z = ref.depth_m if ref.is_z_depth else ref.depth_m * rays_z[j]
                if not np.isfinite(ref_z) or ref_z <= 0:
                    raise FrameError(
                        token,
                        f"depth backend {backend.name} returned depth {ref_z} for {cam_name} box {i} (te_id {det.te_id!r})",
                        view.image_path,
                        "depth",
                    )
            inside: Optional[np.ndarray] = None
            if projected is not None and members is not None:
                inside = members[j]
                depths = projected.depth_m[inside]
                pts = projected.points_cam_m[inside] if projected.points_cam_m is not None else None
            else:
                depths, pts = _NO_DEPTHS, (np.zeros((0, 3)) if want_points else None)
            extra = {}
            if want_context:
                extra["context"] = BoxContext(
                    boxes_px[j],
                    projected.uv_px[inside] if projected is not None and inside is not None else np.zeros((0, 2)),
                    cam.fx_px,
                    cam.fy_px,
                    det.element_kind,  # the source's kind (OpenLane-V2 category), else the class's
                    sigma_log,
                    1.0 / float(rays_z[j]),
                    box_center_sigma_px(boxes_px[j], params.box_center_sigma_rel),
                )
            fused = fuse(depths, ref_z, params, points_cam_m=pts, **extra)
            fused_list.append((i, det, ref, ref_z, depths.size, fused))

        # back-project the lifted box centers together: p_cam = z K^-1 [u, v, 1]^T, then to ego and LiDAR
        lifted = [j for j, f in enumerate(fused_list) if f[5] is not None]
        row_of = {j: k for k, j in enumerate(lifted)}
        if lifted:
            z = np.array([f.depth_m for j in lifted if (f := fused_list[j][5]) is not None], dtype=np.float64)
            p_cam = cam.backproject(centers_uv[lifted], z)
            p_ego = cam.ego_SE3_cam.transform_points(p_cam).reshape(-1, 3)
            p_lidar = lidar_SE3_cam.transform_points(p_cam).reshape(-1, 3) if lidar_SE3_cam is not None else None
            # plain floats once per camera, not three numpy scalar reads per element and frame
            cam_rows = [_vec3(r) for r in p_cam.tolist()]
            ego_rows = [_vec3(r) for r in p_ego.tolist()]
            lidar_rows = [_vec3(r) for r in p_lidar.tolist()] if p_lidar is not None else None
        centers = centers_uv.tolist()
        for j, (i, det, ref, ref_z, n_points, fused) in enumerate(fused_list):
            cls = te_class(det.class_id)
            if fused is None:
                results[i] = UnliftedTE(
                    te_id=str(det.te_id),
                    camera=cam_name,
                    class_id=cls.class_id,
                    class_name=cls.name,
                    kind=det.element_kind,
                    score=float(det.score),
                    box=det.box,
                    num_lidar_points=int(n_points),
                    reason=UNLIFTED_NO_LIDAR,
                )
                continue
            k = row_of[j]
            results[i] = TrafficElement3D(
                te_id=str(det.te_id),
                camera=cam_name,
                class_id=cls.class_id,
                class_name=cls.name,
                kind=det.element_kind,
                score=float(det.score),
                box=det.box,
                center_u_px=centers[j][0],
                center_v_px=centers[j][1],
                depth_m=float(fused.depth_m),
                depth_source=fused.source,
                reference_depth_m=_opt(ref_z),
                reference_source=backend.name,
                lidar_depth_m=fused.lidar_depth_m,
                num_lidar_points=int(n_points),
                num_support_points=fused.num_support_points,
                center_cam_m=cam_rows[k],
                center_lidar_m=lidar_rows[k] if lidar_rows is not None else None,
                center_ego_m=ego_rows[k],
                reference_center_depth_m=_opt(ref.center_depth_m) if ref is not None else None,
                reference_box_depth_m=_opt(ref.box_depth_m) if ref is not None else None,
                error_bound_90_m=_opt(fused.error_bound_90_m),
                depth_quality=fused.quality,
            )
    return [results[i] for i in range(len(detections))]
