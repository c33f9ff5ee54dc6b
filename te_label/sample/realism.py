"""The realistic sample (``te-label sample``, the default; ``--realism realistic``): what makes real labels hard.

The easy sample draws every element at the size-prior's size (+-5%), on a plain pole, with
nothing close behind it and annotation boxes 0-1.5 px loose. Real data differs, and a labeller
tuned on the easy sample fails on it. This setting draws:

- **element sizes** from the kinds of heads and signs found on roads (``LIGHT_TYPES``: vertical
  3-lamp 200 mm and 300 mm heads, 4-lamp 300 mm heads, horizontal 3-lamp heads, 2-lamp pedestrian
  heads; about half of the vehicle heads carry a backplate 80-150 mm wide, part of the visible
  element; ``SIGN_SIZES_M``: discs of 600, 750, 900 and 1200 mm). The long side of the visible
  face is 0.76-1.7 m for lights (the size prior says 0.90 m) and 0.6-1.2 m for signs (0.75 m);
- **mounts**: heads under a mast arm, on top of a post, or on the side of a post; posts that go
  on above the head or sign (a pole through the box);
- **surfaces close behind**: walls (shelters, billboards, facades) 0.8-4 m behind sidewalk
  elements, so that the box holds points of a surface only a little deeper than the element;
- **foreground occluders**: trees and trucks placed so that they cover part of an element seen
  from the frame it was placed for (never its centre there: the centre must stay visible for
  the element to be annotated; other frames may hide more, or all, of it);
- **box jitter**: every box edge moves by a per-box bias of -1..+2 px (tight or loose) plus
  0.7 px of noise, clipped to -2..+3 px, as annotators and detectors do;
- **ego speed**: 15% of the scenes stand still (no parallax between frames), the others drive
  at 2-16 m/s.

None of these numbers is known to the labeller: the fusion and aggregation rules must not be
tuned to them (their parameters come from physical reasoning, see ``te_label.stages.lift.robust``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Optional

import numpy as np

from te_label.foundation.records.classes import te_class

if TYPE_CHECKING:
    from te_label.sample.world import _Builder, _Part

REALISM_EASY = "easy"
REALISM_REALISTIC = "realistic"
REALISMS = (REALISM_EASY, REALISM_REALISTIC)
# What ``te-label sample`` and ``generate_sample`` draw unless told otherwise: the realistic sample,
# so that the tests and the demo see the cases that make real labels hard. ``easy`` stays for
# exact geometry on perfect data (elements at the prior's size, no walls close behind, boxes only
# 0-1.5 px loose) and for comparing with figures measured on it.
DEFAULT_REALISM = REALISM_REALISTIC

# name, face width, face height, housing depth (m), lamps, lamp axis, weight, backplate probability
LIGHT_TYPES = (
    ("vertical-3-200", 0.30, 0.76, 0.24, 3, "up", 0.25, 0.5),
    ("vertical-3-300", 0.42, 1.06, 0.28, 3, "up", 0.30, 0.5),
    ("vertical-4-300", 0.42, 1.40, 0.28, 4, "up", 0.10, 0.5),
    ("horizontal-3-300", 1.06, 0.42, 0.28, 3, "right", 0.15, 0.5),
    ("pedestrian-2-300", 0.42, 0.78, 0.24, 2, "up", 0.20, 0.0),  # red and green (or dark) only
)
SIGN_SIZES_M = ((0.60, 0.20), (0.75, 0.35), (0.90, 0.30), (1.20, 0.15))  # diameter, weight
STOPPED_SCENE_SHARE = 0.15
BOX_BIAS_PX = (-1.0, 2.0)
BOX_NOISE_PX = 0.7
BOX_CLIP_PX = (-2.0, 3.0)
WALL_SHARE = 0.4
OCCLUDED_SHARE = 0.35
METAL_RGB = (72, 74, 78)


def check_realism(realism: str) -> str:
    if realism not in REALISMS:
        from te_label.foundation.errors import ConfigError

        raise ConfigError(f"unknown realism {realism!r}; known: {list(REALISMS)}")
    return realism


def motion_speed(rng: np.random.Generator) -> tuple[float, float]:
    """(speed m/s, lateral sway amplitude m) of a realistic scene."""
    if rng.random() < STOPPED_SCENE_SHARE:
        return 0.0, 0.0
    return float(rng.uniform(2.0, 16.0)), float(rng.uniform(0.05, 0.25))


def box_offsets_px(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 4) outward offsets of the edges (x_min, y_min, x_max, y_max) in pixels: > 0 loose, < 0 tight."""
    bias = rng.uniform(*BOX_BIAS_PX, size=(n, 1))
    return np.clip(bias + rng.normal(0.0, BOX_NOISE_PX, size=(n, 4)), *BOX_CLIP_PX)


def _pick(rng: np.random.Generator, weights: list[float]) -> int:
    w = np.asarray(weights, dtype=np.float64)
    return int(rng.choice(len(w), p=w / w.sum()))


def te_parts(rng: np.random.Generator, class_id: int, cam_x: np.ndarray, x_cap: float) -> Optional[dict]:
    """One realistic TE with its support (road frame), or None when no frame can host it (as ``world._te_parts``)."""
    from te_label.foundation.records.classes import LIGHT
    from te_label.sample.world import _box, _mast_arm, _Part, _place_x, _sign_on_post, _te_record

    cls = te_class(class_id)
    light = cls.kind == LIGHT
    yaw = np.radians(rng.uniform(-8.0, 8.0))
    normal = np.array([-np.cos(yaw), -np.sin(yaw), 0.0])
    up = np.array([0.0, 0.0, 1.0])
    right = np.cross(-normal, up)
    road_R_face = np.column_stack([right, normal, up])
    extra: dict = {}
    if light:
        types = [t for t in LIGHT_TYPES if not (t[0].startswith("pedestrian") and cls.name == "yellow")]
        name, w, h, d, lamps, axis, _, p_plate = types[_pick(rng, [t[6] for t in types])]
        jit = rng.uniform(0.97, 1.03)
        w, h, d = w * jit, h * jit, d * jit
        pad = float(rng.uniform(0.08, 0.15)) if rng.random() < p_plate else 0.0
        r = rng.random()
        mount = "arm" if r < 0.4 else ("post" if r < 0.75 else "side")
        y = rng.uniform(-3.0, 3.0) if mount == "arm" else rng.choice([-1.0, 1.0]) * rng.uniform(4.0, 10.0)
        z = rng.uniform(4.0, 6.5) if mount == "arm" else rng.uniform(2.6, 4.5) + 0.5 * h
        ow, oh = w + 2 * pad, h + 2 * pad
        d_lo = max(10.0, (abs(y) + ow) / 0.58, (z + 0.5 * oh - 1.51) / 0.36) + 1.0
        d_hi = 80.0
        extra = dict(element_type=name, lamp_count=lamps, lamp_axis=axis, outline_pad=pad)
    else:
        k = _pick(rng, [s[1] for s in SIGN_SIZES_M])
        w = h = SIGN_SIZES_M[k][0] * rng.uniform(0.98, 1.02)
        d, pad, mount = 0.0, 0.0, "sign"
        y = rng.choice([-1.0, 1.0]) * rng.uniform(4.0, 9.0)
        z = rng.uniform(2.0, 3.2) + max(0.0, 0.5 * w - 0.375)
        ow = oh = w
        d_lo = max(8.0, (abs(y) + w) / 0.58, (z + 0.5 * h - 1.51) / 0.36) + 1.0
        d_hi = 60.0
        extra = dict(element_type=f"sign-{int(round(SIGN_SIZES_M[k][0] * 1000))}", lamp_count=0, lamp_axis="up", outline_pad=0.0)
    placed = _place_x(rng, d_lo, d_hi, cam_x, x_cap)
    if placed is None:
        return None
    x, j = placed
    face_center = np.array([x, y, z])
    top_above = float(rng.uniform(0.3, 1.5)) if rng.random() < 0.4 else 0.0  # the pole goes on above the element
    if light:
        housing_center = face_center - normal * 0.5 * d
        housing = _Part("box", "housing", housing_center, road_R_face, np.array([0.5 * w, 0.5 * d, 0.5 * h]), (24, 24, 26))
        parts: list[_Part] = []
        if mount == "post":
            c = face_center - normal * (d + 0.13)  # the post stands behind the head
            top = z + 0.5 * oh + top_above if top_above else z - 0.5 * h
            if not top_above:
                c = housing_center
            parts.append(_box("pole", [c[0] - 0.07, c[1] - 0.07, 0.0], [c[0] + 0.07, c[1] + 0.07, top], METAL_RGB))
        elif mount == "side":
            c = housing_center + right * np.sign(rng.standard_normal()) * (0.5 * ow + 0.1)
            top = z + 0.5 * oh + max(top_above, 0.3)
            parts.append(_box("pole", [c[0] - 0.07, c[1] - 0.07, 0.0], [c[0] + 0.07, c[1] + 0.07, top], METAL_RGB))
        else:
            parts += _mast_arm(rng, housing_center, y, z + 0.5 * oh + 0.075, METAL_RGB)
        if pad > 0:
            plate_c = face_center - normal * (d + 0.01)
            parts.append(_Part("box", "backplate", plate_c, road_R_face, np.array([0.5 * ow, 0.01, 0.5 * oh]), (20, 20, 22)))
        parts.append(housing)
        face_part = housing
    else:
        parts = _sign_on_post(face_center, road_R_face, normal, w, z + 0.5 * w + top_above if top_above else z, METAL_RGB)
        face_part = parts[-1]
    return _te_record(parts, face_part, face_center, normal, right, up, w, h, mount, j, **extra)


def add_close_walls(
    b: "_Builder", rng: np.random.Generator, te_info: list, te_cams_road: np.ndarray, te_centers_road: np.ndarray
) -> None:
    """Walls 0.8-4 m behind sidewalk TEs (``WALL_SHARE`` of them), never hiding a TE's centre."""
    from te_label.sample.world import SIDEWALK_OUTER_M, _aabb_union, _box, _segment_blocked

    for k in rng.permutation(len(te_info)):
        te = te_info[k][3]
        p = te["face_center"]
        if abs(p[1]) < 4.0 or rng.random() > WALL_SHARE:
            continue
        side = float(np.sign(p[1]))
        top_te = p[2] + 0.5 * te["height"] + te.get("outline_pad", 0.0)
        for _attempt in range(6):
            x0 = p[0] + rng.uniform(0.8, 4.0)
            x1 = x0 + rng.uniform(0.2, 1.5)
            y_in = max(3.9, abs(p[1]) - rng.uniform(1.0, 3.0))
            y_out = min(SIDEWALK_OUTER_M, abs(p[1]) + rng.uniform(1.0, 3.0))
            lo, hi = sorted([side * y_in, side * y_out])
            color = tuple(int(v) for v in rng.integers([110, 100, 90], [200, 190, 180]))
            wall = _box("wall", [x0, lo, 0.0], [x1, hi, top_te + rng.uniform(0.5, 5.0)], color)
            if b.fits(_aabb_union([wall]), clearance_m=0.2) and not _segment_blocked([wall], te_cams_road, te_centers_road):
                b.add_group("wall", [wall])
                break


def _outline_points(te: dict) -> np.ndarray:
    c, r, u = te["face_center"], te["right"], te["up"]
    hw = 0.5 * te["width"] + te.get("outline_pad", 0.0)
    hh = 0.5 * te["height"] + te.get("outline_pad", 0.0)
    s = np.array([[-1, 1], [1, 1], [1, -1], [-1, -1], [0, 1], [0, -1], [1, 0], [-1, 0]], dtype=np.float64)
    return c + s[:, :1] * hw * 0.9 * r + s[:, 1:] * hh * 0.9 * u


def add_partial_occluders(
    b: "_Builder", rng: np.random.Generator, te_info: list, te_cams_road: np.ndarray, te_centers_road: np.ndarray
) -> None:
    """Trees and trucks that cover part of ``OCCLUDED_SHARE`` of the TEs, seen from their reference camera.

    A proposal is kept when it fits the layout, hides no TE's centre from its reference camera and
    hides at least one point of the target's outline.
    """
    from te_label.sample.world import ROAD_HALF_WIDTH_M, SIDEWALK_OUTER_M, _aabb_union, _box, _segment_blocked

    for k in rng.permutation(len(te_info)):
        if rng.random() > OCCLUDED_SHARE:
            continue
        te = te_info[k][3]
        cam, p = te_cams_road[k], te["face_center"]
        outline = _outline_points(te)
        for _attempt in range(25):
            f = rng.uniform(0.25, 0.8)
            q = cam + f * (p - cam)
            if abs(q[1]) > ROAD_HALF_WIDTH_M + 1.0:  # over the sidewalk: a tree whose canopy edge grazes the line
                half = rng.uniform(1.0, 1.7)
                ang = rng.uniform(0.0, 2.0 * np.pi)
                off = half + rng.uniform(-0.2, 0.3) * max(te["width"], te["height"])
                cy, cz = q[1] + off * np.cos(ang), q[2] + off * np.sin(ang)
                if not (ROAD_HALF_WIDTH_M + 0.5 + half <= abs(cy) <= SIDEWALK_OUTER_M + 0.3 - half) or cz - half < 1.8:
                    continue
                green = tuple(int(v) for v in rng.integers([40, 85, 30], [75, 130, 60]))
                canopy = _box("canopy", [q[0] - half, cy - half, cz - half], [q[0] + half, cy + half, cz + half], green)
                trunk = _box("trunk", [q[0] - 0.15, cy - 0.15, 0.0], [q[0] + 0.15, cy + 0.15, cz - half], (92, 66, 44))
                parts, kind = [canopy, trunk], "tree"
            else:  # over the road: a truck in the parking strip, its roof cutting the line of sight
                y = np.sign(q[1] if abs(q[1]) > 0.1 else rng.standard_normal()) * rng.uniform(2.7, 2.85)
                fy = (y - cam[1]) / (p[1] - cam[1]) if abs(p[1] - cam[1]) > 1e-6 else f
                if not 0.05 < fy < 0.95:
                    continue
                line_z = cam[2] + fy * (p[2] - cam[2])
                x = cam[0] + fy * (p[0] - cam[0])
                top = line_z + rng.uniform(-0.6, 0.4) * max(te["width"], te["height"]) * fy
                if not 2.6 <= top <= 4.2:
                    continue
                color = [(225, 226, 222), (176, 180, 186), (52, 82, 140), (150, 30, 32)][int(rng.integers(4))]
                parts = [_box("van", [x - rng.uniform(2.0, 4.5), y - 1.1, 0.0], [x + rng.uniform(2.0, 4.5), y + 1.1, top], color)]
                kind = "van"
            if not b.fits(_aabb_union(parts), clearance_m=0.3):
                continue
            if _segment_blocked(parts, te_cams_road, te_centers_road):
                continue
            if not _segment_blocked(parts, np.repeat(cam[None], len(outline), axis=0), outline):
                continue
            b.add_group(kind, parts)
            break
