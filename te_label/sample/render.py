"""Render CAM_FRONT images of a sample scene with PIL (painter's algorithm, 2x supersampling).

Order: sky gradient, ground (grass, sidewalks, road, a cross street where the scene has one, lane
markings, which stop across the intersection, and its stop line), then the paint groups of the
scene (buildings, trees, vans, TEs with their poles) far to near. Polygons are clipped against
the camera's near plane (z >= ``Z_NEAR_M`` in the camera frame) before projection, so primitives
partly behind the camera are drawn correctly and those fully behind it are skipped.

Pixel convention: a projected point ``(u, v) = K p / z`` is in output pixels with pixel centres
on integers (the convention of the written intrinsics). The supersampled canvas maps it to
``SS * u + (SS - 1) / 2``; ``Image.reduce(SS)`` averages each SS x SS block back to one pixel.
"""

from __future__ import annotations

import numpy as np
from PIL import Image, ImageDraw

from te_label.foundation.geometry import SE3, PinholeCamera
from te_label.sample.glyphs import SIGN_BACK, SIGN_FACES
from te_label.sample.world import (
    LAMP_OFFSETS_FRAC,
    LAMP_RADIUS_FRAC,
    LANE_LINE_Y_M,
    ROAD_HALF_WIDTH_M,
    SIDEWALK_OUTER_M,
    Primitive,
    SceneWorld,
)

SS = 2
Z_NEAR_M = 0.1
JPEG_QUALITY = 90

SKY_TOP_RGB = np.array([92.0, 140.0, 206.0])
SKY_HORIZON_RGB = np.array([204.0, 216.0, 228.0])
ROAD_RGB = (72, 72, 75)
SIDEWALK_RGB = (160, 157, 150)
MARKING_RGB = (232, 232, 226)
HOUSING_RGB = np.array([24.0, 24.0, 26.0])
LAMP_ON_RGB = ((255, 40, 28), (255, 196, 0), (30, 240, 120))  # red, yellow, green
LAMP_OFF_RGB = (52, 53, 50)
LIT_LAMP = {1: 0, 2: 2, 3: 1}  # class id -> lit lamp index (0 top/red, 1 middle/yellow, 2 bottom/green)
LIT_COLOR_INDEX = {1: 0, 2: 2, 3: 1}  # class id -> index into LAMP_ON_RGB
_SUN_ROAD = np.array([0.35, 0.45, 0.82]) / np.linalg.norm([0.35, 0.45, 0.82])


def painter_order(aabbs_lo: np.ndarray, aabbs_hi: np.ndarray, cam: np.ndarray) -> list[int]:
    """Back-to-front drawing order of convex groups with disjoint axis-aligned bounding boxes.

    Two disjoint boxes are separated by an axis-aligned plane; the one on the camera's side of
    such a plane can never be behind the other, so it is drawn later. Ties and (impossible for
    disjoint boxes in practice) cycles fall back to the distance of the nearest box point.
    """
    n = len(aabbs_lo)
    front = np.zeros((n, n), dtype=bool)  # front[i, j]: i is in front of j (draw j first)
    decided = np.eye(n, dtype=bool)
    for k in range(3):
        below = aabbs_hi[:, None, k] <= aabbs_lo[None, :, k]  # i entirely below j along axis k
        cam_i_side = (cam[k] <= aabbs_hi[:, k])[:, None]
        cam_j_side = (cam[k] >= aabbs_lo[:, k])[None, :]
        new = below & ~decided
        front |= new & cam_i_side
        front |= (new & ~cam_i_side & cam_j_side).T
        decided |= below | below.T
    dist = np.linalg.norm(np.clip(cam, aabbs_lo, aabbs_hi) - cam, axis=1)
    drawn = np.zeros(n, dtype=bool)
    order: list[int] = []
    for _ in range(n):
        waiting = (front & ~drawn[None, :]).any(axis=1)
        ready = ~drawn & ~waiting
        pool = ready if ready.any() else ~drawn
        cand = np.nonzero(pool)[0]
        pick = int(cand[np.argmax(dist[cand])])
        drawn[pick] = True
        order.append(pick)
    return order


class _Canvas:
    def __init__(self, scene: SceneWorld, camera: PinholeCamera, world_SE3_cam: SE3):
        self.scene = scene
        self.camera = camera
        self.cam_SE3_world = world_SE3_cam.inverse()
        self.cam_pos_world = world_SE3_cam.translation
        self.sun_world = scene.world_SE3_road.rotation @ _SUN_ROAD
        w, h = camera.width_px * SS, camera.height_px * SS
        horizon_v = self._horizon_v()
        rows = (np.arange(h) - (SS - 1) / 2) / SS
        frac = np.clip(rows / max(horizon_v, 1.0), 0.0, 1.0)[:, None] ** 0.7
        col = SKY_TOP_RGB * (1 - frac) + SKY_HORIZON_RGB * frac
        column = Image.fromarray(np.ascontiguousarray(col.astype(np.uint8)[:, None, :]), "RGB")
        self.image = column.resize((w, h), Image.NEAREST)
        self.draw = ImageDraw.Draw(self.image)

    def _horizon_v(self) -> float:
        fwd = self.cam_SE3_world.rotation.T @ np.array([0.0, 0.0, 1.0])
        fwd[2] = 0.0
        far = self.cam_pos_world + 1e5 * fwd / max(np.linalg.norm(fwd), 1e-9)
        uv, z = self.camera.project_cam(self.cam_SE3_world.transform_points(far[None, :]))
        return float(uv[0, 1]) if z[0] > 0 else 0.0

    # -- projection -----------------------------------------------------------------------
    def to_cam(self, points_world: np.ndarray) -> np.ndarray:
        return self.cam_SE3_world.transform_points(np.asarray(points_world, dtype=np.float64).reshape(-1, 3))

    def ss_coords(self, points_cam: np.ndarray) -> list[tuple[float, float]]:
        uv, _ = self.camera.project_cam(points_cam)
        s = uv * SS + (SS - 1) / 2
        return [(float(a), float(b)) for a, b in s]

    def polygon(self, points_world: np.ndarray, color) -> bool:
        p = _clip_near(self.to_cam(points_world))
        if p is None:
            return False
        self.draw.polygon(self.ss_coords(p), fill=tuple(int(c) for c in color))
        return True

    def shade(self, color, normal_world: np.ndarray, center_world: np.ndarray, ambient: float = 0.62) -> tuple[int, int, int]:
        lam = ambient + (1.0 - ambient) * max(0.0, float(normal_world @ self.sun_world))
        dist = float(np.linalg.norm(center_world - self.cam_pos_world))
        haze = 1.0 - np.exp(-dist / 700.0)
        c = np.asarray(color, dtype=np.float64) * lam * (1 - haze) + SKY_HORIZON_RGB * haze
        return tuple(int(v) for v in np.clip(c, 0, 255))

    # -- ground -----------------------------------------------------------------------------
    def ground(self) -> None:
        road_SE3_world = self.scene.road_SE3_world
        cx = float(road_SE3_world.transform_points(self.cam_pos_world)[0])
        world_SE3_road = self.scene.world_SE3_road

        def quad(x0, x1, y0, y1, color):
            q = np.array([[x0, y0, 0.0], [x1, y0, 0.0], [x1, y1, 0.0], [x0, y1, 0.0]])
            self.polygon(world_SE3_road.transform_points(q), color)

        far = cx + 3000.0
        quad(cx - 5.0, far, -3000.0, 3000.0, self.scene.ground_rgb)
        quad(cx - 5.0, far, ROAD_HALF_WIDTH_M, SIDEWALK_OUTER_M, SIDEWALK_RGB)
        quad(cx - 5.0, far, -SIDEWALK_OUTER_M, -ROAD_HALF_WIDTH_M, SIDEWALK_RGB)
        quad(cx - 5.0, far, -ROAD_HALF_WIDTH_M, ROAD_HALF_WIDTH_M, ROAD_RGB)
        inter = self.scene.intersection
        gap = None  # markings stop across the intersection
        if inter is not None and inter.stop_x_m + inter.width_m > cx - 5.0:
            x0, x1 = inter.stop_x_m, inter.stop_x_m + inter.width_m
            gap = (x0, x1)
            for side, is_open in ((1.0, inter.left), (-1.0, inter.right)):
                if is_open:
                    quad(max(x0, cx - 5.0), x1, side * ROAD_HALF_WIDTH_M, side * 400.0, ROAD_RGB)
            if x0 - 0.5 > cx - 5.0:
                quad(x0 - 0.5, x0, -LANE_LINE_Y_M, LANE_LINE_Y_M, MARKING_RGB)  # stop line
        for side in (-1.0, 1.0):
            y = side * (ROAD_HALF_WIDTH_M - 0.2)
            open_here = gap is not None and (inter.left if side > 0 else inter.right)
            for a, b in _pieces(cx - 5.0, cx + 600.0, gap if open_here else None):
                quad(a, b, y - 0.08, y + 0.08, MARKING_RGB)
            x = np.floor((cx - 5.0) / 9.0) * 9.0
            while x < cx + 150.0:
                if gap is None or x + 3.0 <= gap[0] or x >= gap[1]:
                    quad(x, x + 3.0, side * LANE_LINE_Y_M - 0.07, side * LANE_LINE_Y_M + 0.07, MARKING_RGB)
                x += 9.0

    # -- primitives -------------------------------------------------------------------------
    def box(self, prim: Primitive) -> None:
        axes, half, c = prim.world_R_prim, prim.half_size_m, prim.center_world_m
        for k in range(3):
            i, j = [a for a in range(3) if a != k]
            for s in (-1.0, 1.0):
                n = s * axes[:, k]
                fc = c + n * half[k]
                if n @ (self.cam_pos_world - fc) <= 0:
                    continue
                ei, ej = axes[:, i] * half[i], axes[:, j] * half[j]
                corners = np.array([fc + ei + ej, fc + ei - ej, fc - ei - ej, fc - ei + ej])
                color = HOUSING_RGB if prim.kind == "housing" else prim.color_rgb
                if not self.polygon(corners, self.shade(color, n, fc)):
                    continue
                if prim.kind == "building" and k != 2:
                    self.windows(fc, axes[:, i] if i != 2 else axes[:, j], half[i] if i != 2 else half[j], half[2], n)
                if prim.kind == "housing" and k == 1 and s > 0:
                    self.lamps(prim)

    def windows(self, face_center: np.ndarray, along: np.ndarray, half_along: float, half_z: float, normal: np.ndarray) -> None:
        """A grid of dark windows on a vertical building face (only when it is fully in front)."""
        base = face_center - np.array([0.0, 0.0, half_z]) + normal * 0.02
        cols = np.arange(-half_along + 1.6, half_along - 1.4, 3.0)
        rows = np.arange(1.4, 2 * half_z - 1.8, 3.2)
        if cols.size == 0 or rows.size == 0:
            return
        corners = base + np.array([[-half_along, 0, 0.0], [half_along, 0, 0.0]])[:, :1] * along
        if np.any(self.to_cam(np.vstack([corners, corners + [0, 0, 2 * half_z]]))[:, 2] < Z_NEAR_M):
            return
        color = self.shade(self.scene.window_rgb, normal, face_center)
        uu, vv = np.meshgrid(cols, rows)
        uu, vv = uu.ravel(), vv.ravel()
        quad = np.array([[0.0, 0.0], [1.4, 0.0], [1.4, 1.7], [0.0, 1.7]])
        pts = (
            base
            + (uu[:, None, None] + quad[None, :, :1]) * along
            + (vv[:, None, None] + quad[None, :, 1:]) * np.array([0.0, 0.0, 1.0])
        )
        pc = self.to_cam(pts.reshape(-1, 3))
        uv, _ = self.camera.project_cam(pc)
        s = (uv * SS + (SS - 1) / 2).reshape(-1, 4, 2)
        for q in s:
            self.draw.polygon([tuple(p) for p in q.tolist()], fill=color)

    def lamps(self, prim: Primitive) -> None:
        te = self.scene.tes[prim.te_index]
        c = te.face_center_world_m + te.normal_world * 0.004
        corners = self.to_cam(te.outline_world_m(with_backplate=False))
        if np.any(corners[:, 2] < Z_NEAR_M):
            return
        uv, _ = self.camera.project_cam(corners)
        face_w = (uv[:, 0].max() - uv[:, 0].min()) * SS
        face_h = (uv[:, 1].max() - uv[:, 1].min()) * SS
        horizontal = te.lamp_axis == "right"
        r_m = LAMP_RADIUS_FRAC * (te.height_m if horizontal else te.width_m)
        lit = LIT_LAMP.get(te.class_id, -1)
        n = te.lamp_count
        if n == 2 and lit == 2:  # a pedestrian head: red on top, green below
            lit = 1
        offsets = LAMP_OFFSETS_FRAC if n == 3 else tuple(0.45 * (1.0 - 2.0 * (k + 0.5) / n) for k in range(n))
        along_axis, along_m = (-te.right_world, te.width_m) if horizontal else (te.up_world, te.height_m)
        for idx, off in enumerate(offsets):
            lc = c + along_axis * off * along_m
            pts = self.to_cam(np.array([lc, lc + te.right_world * r_m, lc + te.up_world * r_m]))
            p2, _ = self.camera.project_cam(pts)
            p2 = p2 * SS + (SS - 1) / 2
            rx = max(float(np.linalg.norm(p2[1] - p2[0])), 1.6 * SS)
            ry = max(float(np.linalg.norm(p2[2] - p2[0])), 1.6 * SS)
            if horizontal:
                rx, ry = min(rx, 0.48 / n * face_w), min(ry, 0.47 * face_h)
            else:
                rx, ry = min(rx, 0.47 * face_w), min(ry, (0.16 if n == 3 else 0.48 / n) * face_h)
            u0, v0 = p2[0]
            if idx == lit:
                on = np.array(LAMP_ON_RGB[LIT_COLOR_INDEX.get(te.class_id, idx)], dtype=np.float64)
                halo = tuple(int(v) for v in 0.55 * on + 0.45 * HOUSING_RGB)
                hx, hy = (
                    (min(rx * 1.3, 0.5 / n * face_w), min(ry * 1.3, 0.5 * face_h))
                    if horizontal
                    else (min(rx * 1.3, 0.5 * face_w), min(ry * 1.3, (0.17 if n == 3 else 0.5 / n) * face_h))
                )
                self.draw.ellipse([u0 - hx, v0 - hy, u0 + hx, v0 + hy], fill=halo)
                self.draw.ellipse([u0 - rx, v0 - ry, u0 + rx, v0 + ry], fill=tuple(int(v) for v in on))
            else:
                self.draw.ellipse([u0 - rx, v0 - ry, u0 + rx, v0 + ry], fill=LAMP_OFF_RGB)

    def disc(self, prim: Primitive) -> None:
        te = self.scene.tes[prim.te_index]
        c, r_axis, u_axis, n = te.face_center_world_m, te.right_world, te.up_world, te.normal_world
        rad = 0.5 * te.width_m
        a = np.linspace(0.0, 2.0 * np.pi, 48, endpoint=False)[:, None]
        ring = np.cos(a) * r_axis + np.sin(a) * u_axis
        if n @ (self.cam_pos_world - c) <= 0:
            self.polygon(c + rad * ring, self.shade(SIGN_BACK, -n, c))
            return
        face = SIGN_FACES[te.class_id]  # retro-reflective faces: bright in any light
        for frac, color in face.discs:
            self.polygon(c + rad * frac * ring, self.shade(color, n, c, ambient=0.92))
        for poly, color in face.polygons:
            pts = c + rad * (poly[:, :1] * r_axis + poly[:, 1:] * u_axis)
            self.polygon(pts, self.shade(color, n, c, ambient=0.92))


def _pieces(x0: float, x1: float, gap: tuple[float, float] | None) -> list[tuple[float, float]]:
    """[x0, x1] without the gap (the parts that remain, in order)."""
    if gap is None or gap[1] <= x0 or gap[0] >= x1:
        return [(x0, x1)]
    out = []
    if gap[0] > x0:
        out.append((x0, gap[0]))
    if gap[1] < x1:
        out.append((gap[1], x1))
    return out


def _clip_near(p: np.ndarray) -> np.ndarray | None:
    """Sutherland-Hodgman clip of a camera-frame polygon (K, 3) to z >= Z_NEAR_M."""
    inside = p[:, 2] >= Z_NEAR_M
    if inside.all():
        return p
    if not inside.any():
        return None
    out = []
    k = len(p)
    for i in range(k):
        a, b = p[i], p[(i + 1) % k]
        ia, ib = inside[i], inside[(i + 1) % k]
        if ia:
            out.append(a)
        if ia != ib:
            t = (Z_NEAR_M - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out) if len(out) >= 3 else None


def render_frame(
    scene: SceneWorld, camera: PinholeCamera, world_SE3_cam: SE3, rng: np.random.Generator, noise_std: float = 2.0
) -> Image.Image:
    """The CAM_FRONT image (RGB, camera.width_px x camera.height_px) seen from ``world_SE3_cam``."""
    cv = _Canvas(scene, camera, world_SE3_cam)
    cv.ground()
    road_SE3_world = scene.road_SE3_world
    cam_road = road_SE3_world.transform_points(cv.cam_pos_world)
    lo = np.array([g.aabb_road_m[0] for g in scene.groups]).reshape(-1, 3)
    hi = np.array([g.aabb_road_m[1] for g in scene.groups]).reshape(-1, 3)
    for gi in painter_order(lo, hi, cam_road):
        g = scene.groups[gi]
        corners = np.array(
            [[x, y, z] for x in (lo[gi, 0], hi[gi, 0]) for y in (lo[gi, 1], hi[gi, 1]) for z in (lo[gi, 2], hi[gi, 2])]
        )
        if np.all(cv.to_cam(scene.world_SE3_road.transform_points(corners))[:, 2] < Z_NEAR_M):
            continue
        for pid in g.prim_ids:
            prim = scene.prims[pid]
            if prim.shape == "box":
                cv.box(prim)
            else:
                cv.disc(prim)
    img = cv.image.reduce(SS)
    if noise_std > 0:
        # Sensor noise: mostly luminance (one draw per pixel, shared by the channels).
        arr = np.asarray(img, dtype=np.float32)
        arr += (rng.standard_normal(arr.shape[:2], dtype=np.float32) * np.float32(noise_std))[:, :, None]
        np.clip(arr, 0.0, 255.0, out=arr)
        img = Image.fromarray(np.rint(arr).astype(np.uint8), "RGB")
    return img
