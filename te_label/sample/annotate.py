"""Ground truth of one frame: which TEs are annotated, their 2D boxes, 3D centres and LiDAR support.

A TE is annotated in a frame when its whole face outline lies at least 0.5 m in front of the
camera, its box lies fully inside the image, the box is at least ``MIN_BOX_HEIGHT_PX`` tall and
the camera ray to its face centre meets no other primitive (its own pole and arm excluded).

Box: the bounding box of the projected face outline (housing front face corners, or the disc
perimeter) grown by one random margin of 0-1.5 px on every side (easy setting; the realistic one,
the default, moves each edge on its own: see below), each edge rounded to the nearest integer
pixel (pixel centres on integers, as the intrinsics).

LiDAR support: ``num_lidar_hits`` counts the sweep's returns on the TE's housing or disc.
``has_background_points``: some return from another primitive (or the ground) projects inside
the box (through lidar -> ego(t_lidar) -> world -> ego(t_cam) -> camera, keeping points more
than 1 m in front of the camera) with a camera depth beyond the TE's by more than
``BACKGROUND_MARGIN_M``.

What makes the case hard (both settings; see ``te_label.sample.realism`` for the realistic one):
``size_ratio_to_prior`` (the long side of the visible face over the size-prior default of its kind),
``occluded_fraction`` (of a 9 x 9 grid on the visible face, the share whose camera ray meets another
group first), ``num_points_in_box`` / ``num_other_points_in_box`` (returns projecting into the box;
those not on the element's own face), ``num_foreground_points`` / ``num_background_points``
(returns of other surfaces more than ``BACKGROUND_MARGIN_M`` in front of / behind the element).
The realistic setting also jitters the box edges (``realism.box_offsets_px``) instead of the
easy 0-1.5 px margin.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from te_label.foundation.geometry import SE3, PinholeCamera
from te_label.sample.lidar import SimulatedSweep
from te_label.sample.raycast import NO_HIT, RayCaster
from te_label.sample.world import SceneWorld

MIN_BOX_HEIGHT_PX = 6
MAX_MARGIN_PX = 1.5
BACKGROUND_MARGIN_M = 0.5
MIN_POINT_DEPTH_M = 1.0

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class TETruth:
    te_index: int  # into SceneWorld.tes
    element_id: int
    class_id: int
    box_px: tuple[int, int, int, int]  # x_min, y_min, x_max, y_max
    center_world_m: Vec3
    center_ego_m: Vec3  # ego at the camera timestamp
    center_cam_m: Vec3
    center_lidar_m: Vec3  # LiDAR frame at the LiDAR timestamp
    num_lidar_hits: int
    has_background_points: bool
    element_type: str = ""
    mount: str = ""
    size_ratio_to_prior: float = 1.0
    occluded_fraction: float = 0.0
    num_points_in_box: int = 0
    num_other_points_in_box: int = 0
    num_foreground_points: int = 0
    num_background_points: int = 0

    @property
    def depth_m(self) -> float:
        return self.center_cam_m[2]

    @property
    def range_m(self) -> float:
        return float(np.linalg.norm(self.center_ego_m))


def _vec(v: np.ndarray) -> Vec3:
    return (float(v[0]), float(v[1]), float(v[2]))


def annotate_frame(
    scene: SceneWorld,
    caster: RayCaster,
    camera: PinholeCamera,
    world_SE3_ego_cam: SE3,
    world_SE3_ego_lidar: SE3,
    ego_SE3_lidar: SE3,
    sweep: SimulatedSweep,
    rng: np.random.Generator,
    realism: str = "realistic",
) -> list[TETruth]:
    """The annotated TEs of one frame, in the scene's TE order."""
    from te_label.foundation.records.classes import LIGHT
    from te_label.sample.realism import REALISM_REALISTIC, box_offsets_px
    from te_label.stages.depth.size_prior import DEFAULT_LIGHT_LONG_SIDE_M, DEFAULT_SIGN_LONG_SIDE_M

    world_SE3_cam = world_SE3_ego_cam.compose(camera.ego_SE3_cam)
    cam_SE3_world = world_SE3_cam.inverse()
    ego_cam_SE3_world = world_SE3_ego_cam.inverse()
    lidar_SE3_world = world_SE3_ego_lidar.compose(ego_SE3_lidar).inverse()
    margins = rng.uniform(0.0, MAX_MARGIN_PX, size=len(scene.tes))
    if realism == REALISM_REALISTIC:
        offsets = box_offsets_px(rng, len(scene.tes))
    else:
        offsets = np.repeat(margins[:, None], 4, axis=1)
    cam_pos = world_SE3_cam.translation

    candidates = []
    for k, te in enumerate(scene.tes):
        outline = cam_SE3_world.transform_points(te.outline_world_m())
        if np.any(outline[:, 2] < 0.5):
            continue
        if te.normal_world @ (cam_pos - te.face_center_world_m) <= 0:
            continue
        uv, _ = camera.project_cam(outline)
        lo, hi = uv.min(axis=0) - offsets[k, :2], uv.max(axis=0) + offsets[k, 2:]
        box = tuple(int(v) for v in np.floor(np.concatenate([lo, hi]) + 0.5))
        x0, y0, x1, y1 = box
        if x0 < 0 or y0 < 0 or x1 > camera.width_px - 1 or y1 > camera.height_px - 1:
            continue
        if y1 - y0 < MIN_BOX_HEIGHT_PX or x1 - x0 < 2:
            continue
        candidates.append((k, box))
    if not candidates:
        return []

    centers = np.array([scene.tes[k].face_center_world_m for k, _ in candidates])
    vec = centers - cam_pos
    dist = np.linalg.norm(vec, axis=1)
    groups = np.array([scene.tes[k].group for k, _ in candidates])
    _, hit = caster.cast(cam_pos, vec / dist[:, None], dist - 0.05, exclude_group=groups, with_ground=True)

    pts_lidar = sweep.points_lidar[:, :3].astype(np.float64)
    cam_SE3_lidar = cam_SE3_world.compose(lidar_SE3_world.inverse())
    pts_cam = cam_SE3_lidar.transform_points(pts_lidar)
    front = pts_cam[:, 2] > MIN_POINT_DEPTH_M
    uv_pts, _ = camera.project_cam(pts_cam[front])
    z_pts = pts_cam[front, 2]
    pid_pts = sweep.prim_ids[front]

    out = []
    for (k, box), h in zip(candidates, hit):
        if h != NO_HIT:
            continue
        te = scene.tes[k]
        c_world = te.face_center_world_m
        c_cam = cam_SE3_world.transform_points(c_world)
        x0, y0, x1, y1 = box
        inside = (uv_pts[:, 0] >= x0) & (uv_pts[:, 0] <= x1) & (uv_pts[:, 1] >= y0) & (uv_pts[:, 1] <= y1)
        other = inside & (pid_pts != te.prim_id)
        background = other & (z_pts > c_cam[2] + BACKGROUND_MARGIN_M)
        foreground = other & (z_pts < c_cam[2] - BACKGROUND_MARGIN_M)
        prior = DEFAULT_LIGHT_LONG_SIDE_M if te.kind == LIGHT else DEFAULT_SIGN_LONG_SIDE_M
        out.append(
            TETruth(
                te_index=k,
                element_id=te.element_id,
                class_id=te.class_id,
                box_px=box,
                center_world_m=_vec(c_world),
                center_ego_m=_vec(ego_cam_SE3_world.transform_points(c_world)),
                center_cam_m=_vec(c_cam),
                center_lidar_m=_vec(lidar_SE3_world.transform_points(c_world)),
                num_lidar_hits=int(np.count_nonzero(sweep.prim_ids == te.prim_id)),
                has_background_points=bool(background.any()),
                element_type=te.element_type or ("housing" if te.kind == LIGHT else "sign"),
                mount=te.mount,
                size_ratio_to_prior=float(te.outline_long_side_m / prior),
                occluded_fraction=_occluded_fraction(caster, te, cam_pos),
                num_points_in_box=int(inside.sum()),
                num_other_points_in_box=int(other.sum()),
                num_foreground_points=int(foreground.sum()),
                num_background_points=int(background.sum()),
            )
        )
    return out


def _occluded_fraction(caster: RayCaster, te, cam_pos: np.ndarray, n: int = 9) -> float:
    """Share of an n x n grid over the visible face whose ray from the camera meets another group first."""
    a = (np.arange(n) + 0.5) / n - 0.5
    uu, vv = np.meshgrid(a, a)
    uu, vv = uu.ravel(), vv.ravel()
    if te.kind != "traffic_light":
        keep = uu**2 + vv**2 <= 0.25
        uu, vv = uu[keep], vv[keep]
    w, h = te.width_m + 2 * te.outline_pad_m, te.height_m + 2 * te.outline_pad_m
    pts = te.face_center_world_m + uu[:, None] * w * te.right_world + vv[:, None] * h * te.up_world
    vec = pts - cam_pos
    dist = np.linalg.norm(vec, axis=1)
    _, hit = caster.cast(cam_pos, vec / dist[:, None], dist - 0.05, exclude_group=np.full(len(pts), te.group), with_ground=True)
    return float(np.mean(hit != NO_HIT))
