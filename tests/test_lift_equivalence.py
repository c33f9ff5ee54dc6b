"""The optimised lift (frustum cull, column-sorted box membership, median by sort) gives the rows of a plain one.

The reference below is the lift written the obvious way, as it was before the optimisations of
issue 17: every point of the sweep transformed to the camera and projected (no cull), a boolean
mask over all of them per box, ``np.median`` for the reference and lidar-median rules, and the
fusion rules applied to the box's points in sweep order. ``lift_frame`` must give the same
elements on generated frames (two cameras, one with lens distortion; boxes at the image border,
boxes without points; points exactly on box edges; float32 and float64 sweeps), every field:
strings and counts equal, floats within 1e-9 (the cull changes which rows go through one BLAS
product, which may round differently at 1e-15).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Optional

import numpy as np
import pytest

from te_label.foundation.geometry import SE3, PinholeCamera
from te_label.foundation.geometry.se3 import rotation_from_rpy
from te_label.foundation.records import CameraView, Detection2D, Frame, FrameKey, LidarSweep
from te_label.foundation.records.boxes import Box2D
from te_label.stages.depth.size_prior import SizePriorDepth
from te_label.stages.lift import FUSION_METHODS, FusionParams, lift_frame
from te_label.stages.lift import project as project_mod
from te_label.stages.lift.project import ProjectedPoints
from te_label.stages.lift.robust import BoxContext, reference_sigma_log

CAM_SE3_FORWARD = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])  # x forward, z up -> OpenCV


def _camera(name: str, yaw_rad: float, distortion: Optional[tuple] = None) -> PinholeCamera:
    ego_R_cam = rotation_from_rpy(0.0, 0.0, yaw_rad) @ CAM_SE3_FORWARD.T
    return PinholeCamera(name, 1100.0, 1090.0, 801.5, 452.25, 1600, 900, SE3(ego_R_cam, [1.5, 0.1 * yaw_rad, 1.6]), distortion)


def make_frame(seed: int, dtype) -> tuple[Frame, list[Detection2D], np.ndarray]:
    rng = np.random.default_rng(seed)
    cams = [_camera("CAM_A", 0.0), _camera("CAM_B", 0.9, (-0.05, 0.01, 0.001, -0.0005, 0.0))]
    world_SE3_ego_lidar = SE3(rotation_from_rpy(0.0, 0.0, rng.uniform(-3, 3)), [rng.uniform(-50, 50), rng.uniform(-50, 50), 0.0])
    world_SE3_ego_cam = world_SE3_ego_lidar.compose(SE3(rotation_from_rpy(0.0, 0.0, 0.003), [0.4, 0.02, 0.0]))
    ego_SE3_lidar = SE3(rotation_from_rpy(0.0, 0.01, 1.57), [0.9, 0.0, 1.8])
    views, dets, clouds = [], [], []
    for cam in cams:
        view = CameraView(cam, Path(f"/nonexistent/{cam.name}.jpg"), f"{cam.name}.jpg", 0, world_SE3_ego_cam)
        views.append(view)
        cam_SE3_lidar = world_SE3_ego_cam.compose(cam.ego_SE3_cam).inverse().compose(world_SE3_ego_lidar.compose(ego_SE3_lidar))
        for i in range(12):
            p = np.array([rng.uniform(-9, 9), rng.uniform(-5, 1), rng.uniform(6, 60)])
            on_element = p + rng.normal(0, 0.1, (int(rng.integers(0, 15)), 3))
            behind = p + [0, 0, rng.uniform(3, 15)] + rng.normal(0, 0.3, (int(rng.integers(0, 6)), 3))
            clouds.append(cam_SE3_lidar.inverse().transform_points(np.concatenate([on_element, behind]).reshape(-1, 3)))
            uv, _ = cam.project_cam(p[None])
            h = max(cam.fx_px * 0.9 / p[2], 5.0)
            x0, y0 = float(uv[0, 0] - 0.2 * h), float(uv[0, 1] - 0.5 * h)
            box = Box2D(max(x0, 0.0), max(y0, 0.0), min(x0 + 0.4 * h, 1600.0), min(y0 + h, 900.0))
            if box.width_px > 1 and box.height_px > 1:
                # every third box carries the source's kind (an OpenLane-V2 category), which overrides the class's
                kind = ("road_sign", "traffic_light")[i % 2] if i % 3 == 0 else None
                dets.append(Detection2D(cam.name, box, int(rng.integers(0, 5)), 0.9, f"{cam.name}-{i}", kind=kind))
        dets.append(Detection2D(cam.name, Box2D(0.0, 0.0, 30.0, 60.0), 1, 0.5, f"{cam.name}-corner"))  # at the border
    n = 20_000
    az, r = rng.uniform(-np.pi, np.pi, n), rng.uniform(2, 80, n)
    bulk = np.stack([r * np.cos(az), r * np.sin(az), rng.uniform(-1.8, 8.0, n)], axis=1)
    xyz = np.concatenate([bulk, *clouds])
    points = np.concatenate([xyz, rng.uniform(0, 255, (len(xyz), 2))], axis=1).astype(dtype)
    # points exactly on the edges of boxes of the pinhole camera (the tie cases of the box test)
    cam = cams[0]
    cam_SE3_lidar = world_SE3_ego_cam.compose(cam.ego_SE3_cam).inverse().compose(world_SE3_ego_lidar.compose(ego_SE3_lidar))
    p_cam = cam_SE3_lidar.transform_points(points[:, :3].astype(np.float64))
    front = np.flatnonzero(p_cam[:, 2] > 1.0)
    uv, _ = cam.project_cam(p_cam[front])
    ok = np.flatnonzero(cam.in_image(uv))[:4]
    for k in ok:
        u, v = uv[k]
        dets.append(Detection2D(cam.name, Box2D(float(u), float(v) - 5, float(u) + 8, float(v) + 5), 2, 1.0, f"edge-{k}"))
    lidar = LidarSweep("LIDAR", Path("/nonexistent.bin"), "x.bin", 0, ego_SE3_lidar, world_SE3_ego_lidar, load=lambda: points)
    return Frame(FrameKey("t", "log", "scene", "st", f"f{seed}", 0), tuple(views), lidar), dets, points


def reference_lift(frame: Frame, detections: list[Detection2D], backend, params: FusionParams, points: np.ndarray) -> list:
    """The plain lift: no cull, one mask per box over all projected points, np.median."""
    out = []
    refs = {}
    by_cam: dict[str, list[int]] = {}
    for i, d in enumerate(detections):
        by_cam.setdefault(d.camera, []).append(i)
    for cam_name, idx in by_cam.items():
        view = frame.camera(cam_name)
        dets = [
            Detection2D(
                d.camera, d.box.validated(view.camera.width_px, view.camera.height_px), d.class_id, d.score, d.te_id, kind=d.kind
            )
            for d in (detections[i] for i in idx)
        ]
        for i, r in zip(idx, backend.estimate(frame, view, dets)):
            refs[i] = r
    for i, det in enumerate(detections):
        view = frame.camera(det.camera)
        cam = view.camera
        box = det.box.validated(cam.width_px, cam.height_px)
        cam_SE3_lidar = frame.cam_SE3_lidar(det.camera)
        p_cam = cam_SE3_lidar.transform_points(np.asarray(points[:, :3], dtype=np.float64))
        front = np.flatnonzero(p_cam[:, 2] > params.min_depth_m)
        uv, z = cam.project_cam(p_cam[front])
        keep = cam.in_image(uv)
        proj = ProjectedPoints(uv[keep], z[keep], front[keep], p_cam[front[keep]])
        inside = proj.in_box(box.x_min_px, box.y_min_px, box.x_max_px, box.y_max_px)
        depths = proj.depth_m[inside]
        center = np.array([box.center_px])
        ray_z = float(cam.ray_dirs_cam(center)[0, 2])
        ref = refs[i]
        ref_z = ref.depth_m if ref.is_z_depth else ref.depth_m * ray_z
        if params.method == "reference":
            fused = _plain_reference_rule(depths, ref_z, params)
        elif params.method == "lidar-median":
            fused = (float(np.median(depths)), "lidar", int(depths.size)) if depths.size else (ref_z, "mono", 0)
        else:
            extra = {}
            if params.method == "robust":
                ctx = BoxContext(
                    (box.x_min_px, box.y_min_px, box.x_max_px, box.y_max_px),
                    proj.uv_px[inside],
                    cam.fx_px,
                    cam.fy_px,
                    det.element_kind,
                    reference_sigma_log(backend),
                    1.0 / ray_z,
                )
                extra["context"] = ctx
            f = FUSION_METHODS[params.method](depths, ref_z, params, points_cam_m=proj.points_cam_m[inside], **extra)
            fused = (f.depth_m, f.source, f.num_support_points)
        z_m, source, support = fused
        p = cam.backproject(center, np.array([z_m]))
        out.append(
            {
                "te_id": det.te_id,
                "kind": det.element_kind,
                "depth_m": float(z_m),
                "depth_source": source,
                "num_support_points": support,
                "num_lidar_points": int(depths.size),
                "center_ego_m": cam.ego_SE3_cam.transform_points(p).reshape(3).tolist(),
                "center_lidar_m": cam_SE3_lidar.inverse().transform_points(p).reshape(3).tolist(),
            }
        )
    return out


def _plain_reference_rule(depths: np.ndarray, ref_z: float, params: FusionParams) -> tuple[float, str, int]:
    if depths.size == 0:
        return ref_z, "mono", 0
    closest = depths[np.argmin(np.abs(depths - ref_z))]
    if abs(closest - ref_z) > max(params.tolerance_abs_m, params.tolerance_rel * ref_z):
        return ref_z, "mono", 0
    band = np.abs(depths - closest) <= params.band_m
    return float(np.median(depths[band])), "lidar", int(band.sum())


@pytest.mark.parametrize("method", ["reference", "robust", "lidar-median", "lidar-cluster", "mono"])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_lift_equals_the_plain_lift(method, dtype):
    backend, params = SizePriorDepth(), FusionParams(method=method)
    checked = with_points = 0
    for seed in range(3):
        frame, dets, points = make_frame(seed, dtype)
        got = lift_frame(frame, dets, backend, params, points)
        want = reference_lift(frame, dets, backend, params, points)
        assert len(got) == len(want)
        for g, w in zip(got, want):
            row = dataclasses.asdict(g)
            for k, v in w.items():
                if isinstance(v, float):
                    assert row[k] == pytest.approx(v, abs=1e-9), (method, k, g.te_id)
                elif isinstance(v, list):
                    assert np.allclose(row[k], v, rtol=0, atol=1e-9), (method, k, g.te_id)
                else:
                    assert row[k] == v, (method, k, g.te_id)
            checked += 1
            with_points += w["num_lidar_points"] > 0
    assert checked > 60 and with_points > 30  # the frames exercise boxes with and without points


_BROADCAST_MAX = project_mod.BROADCAST_MAX


@pytest.mark.parametrize("broadcast_max", [0, _BROADCAST_MAX])  # the column-sorted search; every box at once
def test_in_boxes_selects_what_in_box_selects(monkeypatch, broadcast_max):
    monkeypatch.setattr(project_mod, "BROADCAST_MAX", broadcast_max)
    rng = np.random.default_rng(7)
    uv = np.stack([rng.uniform(0, 1600, 5000), rng.uniform(0, 900, 5000)], axis=1)
    uv[:50, 0] = np.round(uv[:50, 0])  # integer columns: on the edges of integer boxes
    proj = ProjectedPoints(uv, rng.uniform(1, 80, 5000), np.arange(5000))
    boxes = [(float(x), float(y), float(x + w), float(y + h)) for x, y, w, h in rng.uniform(0, 700, (200, 4))]
    boxes += [(float(uv[k, 0]), 0.0, float(uv[k, 0]), 900.0) for k in range(10)]  # zero-width boxes on a point
    assert len(boxes) * len(uv) <= _BROADCAST_MAX  # the default takes the broadcast
    for box, rows in zip(boxes, proj.in_boxes(boxes)):
        np.testing.assert_array_equal(rows, np.flatnonzero(proj.in_box(*box)))
    assert proj.in_boxes([]) == []
