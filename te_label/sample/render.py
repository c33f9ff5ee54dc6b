"""Render CAM_FRONT images of a sample scene with PIL (painter's algorithm, 2x supersampling).

Order: sky gradient, ground (grass, sidewalks, road, a cross street where the scene has one, lane
markings, which stop across the intersection, and its stop line), then the paint groups of the
scene (buildings, trees, vans, TEs with their poles) far to near. Polygons are clipped against
the camera's near plane (z >= ``Z_NEAR_M`` in the camera frame) before projection, so primitives
partly behind the camera are drawn correctly and those fully behind it are skipped.

Pixel convention: a projected point ``(u, v) = K p / z`` is in output pixels with pixel centres
on integers (the convention of the written intrinsics). The supersampled canvas maps it to
``SS * u + (SS - 1) / 2``; ``Image.reduce(SS)`` averages each SS x SS block back to one pixel.

Colours, lamp looks, sign artwork and camera effects come from a ``style.SceneStyle`` and a
``style.CameraLook`` (the default ones: the constants below, the look the tests measure).
"""

from __future__ import annotations

import numpy as np
from PIL import Image, ImageDraw

from te_label.foundation.geometry import SE3, PinholeCamera
from te_label.sample import style as st
from te_label.sample.glyphs import SIGN_BACK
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
JPEG_QUALITY = st.JPEG_QUALITY

SKY_TOP_RGB = np.array(st.SKY_TOP_RGB)
SKY_HORIZON_RGB = np.array(st.SKY_HORIZON_RGB)
ROAD_RGB = st.ROAD_RGB
SIDEWALK_RGB = st.SIDEWALK_RGB
MARKING_RGB = st.MARKING_RGB
HOUSING_RGB = np.array(st.HOUSING_RGB, dtype=np.float64)
LAMP_ON_RGB = st.LAMP_ON_RGB  # red, yellow, green
LAMP_OFF_RGB = st.LAMP_OFF_RGB
LIT_LAMP = {1: 0, 2: 2, 3: 1}  # class id -> lit lamp index (0 top/red, 1 middle/yellow, 2 bottom/green)
LIT_COLOR_INDEX = {1: 0, 2: 2, 3: 1}  # class id -> index into LAMP_ON_RGB
_SUN_ROAD = np.array(st.SUN_ROAD) / np.linalg.norm(st.SUN_ROAD)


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
    def __init__(self, scene: SceneWorld, camera: PinholeCamera, world_SE3_cam: SE3, style: st.SceneStyle = st.DEFAULT_STYLE):
        self.scene = scene
        self.style = style
        self.camera = camera
        self.cam_SE3_world = world_SE3_cam.inverse()
        self.cam_pos_world = world_SE3_cam.translation
        default = style is st.DEFAULT_STYLE
        sun = _SUN_ROAD if default else np.array(style.sun_road) / np.linalg.norm(style.sun_road)
        self.sun_world = scene.world_SE3_road.rotation @ sun
        self.sky_horizon = SKY_HORIZON_RGB if default else np.array(style.sky_horizon_rgb)
        sky_top = SKY_TOP_RGB if default else np.array(style.sky_top_rgb)
        self.ground_rgb = style.ground_rgb or scene.ground_rgb
        self.window_rgb = style.window_rgb or scene.window_rgb
        w, h = camera.width_px * SS, camera.height_px * SS
        horizon_v = self._horizon_v()
        rows = (np.arange(h) - (SS - 1) / 2) / SS
        frac = np.clip(rows / max(horizon_v, 1.0), 0.0, 1.0)[:, None] ** 0.7
        col = sky_top * (1 - frac) + self.sky_horizon * frac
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
        c = np.asarray(color, dtype=np.float64) * lam * (1 - haze) + self.sky_horizon * haze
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
        ROAD_RGB, SIDEWALK_RGB, MARKING_RGB = self.style.road_rgb, self.style.sidewalk_rgb, self.style.marking_rgb
        quad(cx - 5.0, far, -3000.0, 3000.0, self.ground_rgb)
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
                color = self.housing_rgb(prim) if prim.kind == "housing" else prim.color_rgb
                if prim.kind == "building" and self.style.building_tint != (1.0, 1.0, 1.0):
                    color = np.clip(np.asarray(color, dtype=np.float64) * self.style.building_tint, 0, 255)
                if not self.polygon(corners, self.shade(color, n, fc)):
                    continue
                if prim.kind == "building" and k != 2:
                    self.windows(fc, axes[:, i] if i != 2 else axes[:, j], half[i] if i != 2 else half[j], half[2], n)
                if prim.kind == "housing" and k == 1 and s > 0:
                    look = self.style.light(prim.te_index)
                    # a realistic head with its own backplate (a real part, in the truth box) gets no painted one
                    if look.backplate is not None and self.scene.tes[prim.te_index].outline_pad_m <= 0.0:
                        self.backplate(prim, look, corners, n, fc)
                    self.lamps(prim)

    def housing_rgb(self, prim: Primitive):
        if self.style is st.DEFAULT_STYLE:
            return HOUSING_RGB
        return np.array(self.style.light(prim.te_index).housing_rgb, dtype=np.float64)

    def backplate(self, prim: Primitive, look: st.LightLook, face: np.ndarray, n: np.ndarray, fc: np.ndarray) -> None:
        """A plate behind the housing face (1.5x its width, 1.15x its height), then the face again."""
        te = self.scene.tes[prim.te_index]
        behind = fc - n * 0.01
        for grow, color in ((1.0, look.backplate_border), (0.88, look.backplate)):
            if color is None:
                continue
            hw, hh = 0.75 * te.width_m * grow, 0.5 * te.height_m * (1.0 + 0.15 * grow)
            plate = np.array(
                [behind + s1 * hw * te.right_world + s2 * hh * te.up_world for s1, s2 in ((-1, 1), (1, 1), (1, -1), (-1, -1))]
            )
            self.polygon(plate, self.shade(color, n, fc))
        self.polygon(face, self.shade(self.housing_rgb(prim), n, fc))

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
        # the realistic layout (n lamps, vertical or horizontal) drawn in the style's look
        sty = self.style
        look = sty.light(prim.te_index)
        housing = self.housing_rgb(prim)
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
                on = np.array(sty.lamp_on_rgb[LIT_COLOR_INDEX.get(te.class_id, idx)], dtype=np.float64)
                halo = tuple(int(v) for v in sty.glow * on + sty.halo_housing_weight * housing)
                hs = sty.halo_scale
                hx, hy = (
                    (min(rx * hs, 0.5 / n * face_w), min(ry * hs, 0.5 * face_h))
                    if horizontal
                    else (min(rx * hs, 0.5 * face_w), min(ry * hs, (0.17 if n == 3 else 0.5 / n) * face_h))
                )
                self.lamp(look, u0, v0, hx, hy, halo, plain=True)
                if look.shape != "circle" and look.shape != "square":
                    self.draw.ellipse([u0 - rx, v0 - ry, u0 + rx, v0 + ry], fill=sty.lamp_off_rgb)
                self.lamp(look, u0, v0, rx, ry, tuple(int(v) for v in on))
            else:
                self.lamp(look, u0, v0, rx, ry, sty.lamp_off_rgb, plain=True)

    def lamp(self, look: st.LightLook, u0: float, v0: float, rx: float, ry: float, fill, plain: bool = False) -> None:
        """One lamp (supersampled pixels): a circle, a rounded square, or a lit arrow / pedestrian."""
        if look.shape == "square":
            self.draw.rounded_rectangle([u0 - rx, v0 - ry, u0 + rx, v0 + ry], radius=0.35 * min(rx, ry), fill=fill)
        elif plain or look.shape == "circle":
            self.draw.ellipse([u0 - rx, v0 - ry, u0 + rx, v0 + ry], fill=fill)
        elif look.shape == "arrow":
            d = look.arrow_dir
            pts = [(-0.75, -0.2), (0.1, -0.2), (0.1, -0.6), (0.85, 0.0), (0.1, 0.6), (0.1, 0.2), (-0.75, 0.2)]
            if d == 0:  # up: rotate (x, y) -> (y, -x)
                pts = [(y, -x) for x, y in pts]
            elif d < 0:
                pts = [(-x, y) for x, y in pts]
            self.draw.polygon([(u0 + x * rx, v0 + y * ry) for x, y in pts], fill=fill)
        else:  # pedestrian: a head and a body
            self.draw.ellipse([u0 - 0.22 * rx, v0 - 0.8 * ry, u0 + 0.22 * rx, v0 - 0.38 * ry], fill=fill)
            body = [(-0.3, -0.3), (0.3, -0.3), (0.38, 0.3), (0.15, 0.3), (0.25, 0.85), (-0.25, 0.85), (-0.15, 0.3), (-0.38, 0.3)]
            self.draw.polygon([(u0 + x * rx, v0 + y * ry) for x, y in body], fill=fill)

    def disc(self, prim: Primitive) -> None:
        te = self.scene.tes[prim.te_index]
        c, r_axis, u_axis, n = te.face_center_world_m, te.right_world, te.up_world, te.normal_world
        rad = 0.5 * te.width_m
        a = np.linspace(0.0, 2.0 * np.pi, 48, endpoint=False)[:, None]
        ring = np.cos(a) * r_axis + np.sin(a) * u_axis
        if n @ (self.cam_pos_world - c) <= 0:
            self.polygon(c + rad * ring, self.shade(SIGN_BACK, -n, c))
            return
        face = self.style.sign_faces[te.class_id]  # retro-reflective faces: bright in any light
        wear = self.style.sign(prim.te_index)
        for frac, color in face.discs:
            self.polygon(c + rad * frac * ring, self.shade(st.worn(color, wear), n, c, ambient=0.92))
        for poly, color in face.polygons:
            pts = c + rad * (poly[:, :1] * r_axis + poly[:, 1:] * u_axis)
            self.polygon(pts, self.shade(st.worn(color, wear), n, c, ambient=0.92))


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
    scene: SceneWorld,
    camera: PinholeCamera,
    world_SE3_cam: SE3,
    rng: np.random.Generator,
    noise_std: float = 2.0,
    *,
    style: st.SceneStyle = st.DEFAULT_STYLE,
    look: st.CameraLook | None = None,
    occlude_boxes: list[tuple[int, int, int, int]] | None = None,
    style_rng: np.random.Generator | None = None,
) -> Image.Image:
    """The CAM_FRONT image (RGB, camera.width_px x camera.height_px) seen from ``world_SE3_cam``.

    ``style`` and ``look`` set the scene's look and the camera effects (default: the fixed look,
    luminance noise of ``noise_std``); ``occlude_boxes`` are the annotated boxes the style's
    occluders may cover partly (drawn with ``style_rng``).
    """
    cv = _Canvas(scene, camera, world_SE3_cam, style)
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
    if occlude_boxes and style.occlusion_prob > 0 and style_rng is not None:
        img = st.draw_occluders(img, occlude_boxes, style.occlusion_prob, style_rng)
    # Sensor noise: mostly luminance (one draw per pixel, shared by the channels), from ``rng``.
    return st.apply_camera(img, look if look is not None else st.CameraLook(noise_std=noise_std), rng)
