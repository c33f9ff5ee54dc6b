"""The static world of one sample scene: primitives, traffic elements (TEs) and the ego's motion.

Frames:

- ``world``: the nuScenes global frame, z up; the ground is the plane z = 0.
- ``road``: x along the road in the driving direction, y to the left, z up; origin on the ground
  where the ego is at the scene's first LiDAR timestamp. ``world_SE3_road`` is a yaw (the scene
  heading) and an offset from the global origin.
- ``ego``: nuScenes ego frame (x forward, y left, z up), see ``sensors``.

Road cross-section (road frame y, metres): asphalt |y| <= 3.7 with the ego lane centred on y = 0
(dashed lines at +-1.85 separate the parking strips), sidewalks 3.7 <= |y| <= 11, buildings
beyond |y| >= 11.5.

Layout rules that keep the painter's renderer exact: the axis-aligned road-frame bounding boxes
of all paint groups (a TE with its pole and arm, a tree, a van, a building) are pairwise disjoint,
so any two groups are separated by an axis-aligned plane, which orders them for every camera
position (see ``render.painter_order``).

TEs:

- traffic lights: housings 0.35 x 0.90 x 0.30 m (+-5 %), centre 4-6.5 m high, on a post
  (sidewalk, |y| 4-10 m) or hanging from an arm over the road (|y| < 3 m, pole on the sidewalk);
  lamps top red, middle yellow, bottom green; ``unknown`` has all lamps dark.
- road signs: discs of diameter 0.75 m (+-5 %), centre 2-3.2 m high, |y| 4-9 m, on a post.
- every TE faces the ego (face normal along -x of the road, +-8 degrees of yaw jitter) and is
  placed 10-80 m (lights) or 8-60 m (signs) ahead of the camera of a reference frame of its
  scene, where it lies fully inside the image and is not hidden by trees or vans.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from te_label.foundation.geometry.se3 import SE3, rotation_from_rpy
from te_label.foundation.records.classes import LIGHT, te_class
from te_label.sample.raycast import ray_box_t, ray_disc_t
from te_label.sample.sensors import EGO_SE3_CAM_FRONT

RGB = tuple[int, int, int]

ROAD_HALF_WIDTH_M = 3.7
LANE_LINE_Y_M = 1.85
SIDEWALK_OUTER_M = 11.0
BUILDING_MIN_LATERAL_M = 11.5

HOUSING_SIZE_M = (0.35, 0.90, 0.30)  # width, height, depth
SIGN_DIAMETER_M = 0.75
LAMP_RADIUS_FRAC = 0.36  # lamp radius / housing width
LAMP_OFFSETS_FRAC = (0.3, 0.0, -0.3)  # lamp centres (red, yellow, green) / housing height, from the face centre

# LiDAR reflectivity (intensity 0..255) per primitive kind.
INTENSITY = {
    "ground": 6.0,
    "sidewalk": 18.0,
    "marking": 70.0,
    "building": 35.0,
    "pole": 45.0,
    "arm": 45.0,
    "housing": 12.0,
    "sign": 200.0,
    "sign_back": 30.0,
    "trunk": 14.0,
    "canopy": 9.0,
    "van": 55.0,
    "wall": 40.0,
    "backplate": 10.0,
}


@dataclass(frozen=True, eq=False)
class Primitive:
    """A convex solid in the world frame: an oriented box or a flat disc.

    ``world_R_prim`` has the local axes as columns. Boxes: ``half_size_m`` along them. Discs (and
    TE housings) use the local axes (right, normal, up): ``normal`` points to the side the TE
    faces; a disc has ``half_size_m = (radius, 0, radius)``.
    """

    prim_id: int
    shape: str  # "box" | "disc"
    kind: str
    center_world_m: np.ndarray
    world_R_prim: np.ndarray
    half_size_m: np.ndarray
    color_rgb: RGB
    group: int
    te_index: int = -1  # index into SceneWorld.tes for a TE's housing or disc

    @property
    def bounding_radius_m(self) -> float:
        return float(np.linalg.norm(self.half_size_m))

    def ray_t(self, origins: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        if self.shape == "box":
            return ray_box_t(origins, dirs, self.center_world_m, self.world_R_prim, self.half_size_m)
        return ray_disc_t(origins, dirs, self.center_world_m, self.world_R_prim[:, 1], float(self.half_size_m[0]))


@dataclass(frozen=True, eq=False)
class PaintGroup:
    """Primitives drawn together, in ``prim_ids`` order; ``aabb_road_m`` is (min, max) in the road frame."""

    group_id: int
    kind: str
    prim_ids: tuple[int, ...]
    aabb_road_m: np.ndarray


@dataclass(frozen=True, eq=False)
class TrafficElementSpec:
    """One physical TE. Its face: centre, outward normal, right and up unit vectors (world)."""

    element_id: int
    class_id: int
    prim_id: int
    group: int
    face_center_world_m: np.ndarray
    normal_world: np.ndarray
    right_world: np.ndarray
    up_world: np.ndarray
    width_m: float
    height_m: float
    mount: str  # "post" | "arm" | "sign" (realistic sample: also "side")
    reference_frame: int  # frame of the scene it was placed for (visible there)
    # the realistic sample (``realism="realistic"``); the defaults are the easy sample's elements
    element_type: str = ""  # e.g. "vertical-3-300", "sign-900" (see LIGHT_TYPES, SIGN_SIZES_M)
    lamp_count: int = 3
    lamp_axis: str = "up"  # "up": lamps stacked vertically, "right": a horizontal housing
    outline_pad_m: float = 0.0  # backplate border around the housing face (part of the visible element)

    @property
    def kind(self) -> str:
        return te_class(self.class_id).kind

    @property
    def outline_long_side_m(self) -> float:
        """The long side of the visible face (backplate included): what a size prior should know."""
        return max(self.width_m, self.height_m) + 2.0 * self.outline_pad_m

    def outline_world_m(self, n_disc: int = 64, with_backplate: bool = True) -> np.ndarray:
        """The visible outline: 4 housing-face corners (grown by the backplate border unless
        ``with_backplate`` is False), or ``n_disc`` points on the disc perimeter."""
        c, r, u = self.face_center_world_m, self.right_world, self.up_world
        if self.kind == LIGHT:
            pad = self.outline_pad_m if with_backplate else 0.0
            hw, hh = 0.5 * self.width_m + pad, 0.5 * self.height_m + pad
            s = np.array([[-1, 1], [1, 1], [1, -1], [-1, -1]], dtype=np.float64)
            return c + s[:, :1] * hw * r + s[:, 1:] * hh * u
        a = np.linspace(0.0, 2.0 * np.pi, n_disc, endpoint=False)[:, None]
        rad = 0.5 * self.width_m
        return c + rad * (np.cos(a) * r + np.sin(a) * u)


@dataclass(frozen=True)
class EgoMotion:
    """Ego on the road: constant speed along x, a gentle lateral sway and small pitch/roll."""

    start_us: int
    speed_mps: float
    sway_amp_m: float
    sway_rad_s: float
    sway_phase_rad: float
    pitch_amp_rad: float
    roll_amp_rad: float
    attitude_rad_s: float
    attitude_phase_rad: float

    def road_SE3_ego(self, t_us: int) -> SE3:
        t_s = (t_us - self.start_us) * 1e-6
        x = self.speed_mps * t_s
        arg = self.sway_rad_s * t_s + self.sway_phase_rad
        y = self.sway_amp_m * np.sin(arg)
        yaw = np.arctan2(self.sway_amp_m * self.sway_rad_s * np.cos(arg), self.speed_mps)
        att = self.attitude_rad_s * t_s + self.attitude_phase_rad
        pitch = self.pitch_amp_rad * np.sin(att)
        roll = self.roll_amp_rad * np.sin(1.37 * att + 0.5)
        return SE3(rotation_from_rpy(roll, pitch, yaw), np.array([x, y, 0.0]))


@dataclass(frozen=True)
class Intersection:
    """A cross street (road frame): asphalt over ``stop_x_m <= x <= stop_x_m + width_m`` on the open
    side(s), ``left`` (+y) and/or ``right`` (-y); the ego lane's stop line is at ``stop_x_m``."""

    stop_x_m: float
    width_m: float
    left: bool
    right: bool

    def contains_x(self, x: np.ndarray) -> np.ndarray:
        return (x >= self.stop_x_m) & (x <= self.stop_x_m + self.width_m)

    def open_side(self, y: np.ndarray) -> np.ndarray:
        """Whether a lateral position lies on an open side of the cross street."""
        return ((y > 0) & self.left) | ((y < 0) & self.right)


@dataclass(frozen=True, eq=False)
class SceneWorld:
    scene_index: int
    world_SE3_road: SE3
    motion: EgoMotion
    prims: tuple[Primitive, ...]
    groups: tuple[PaintGroup, ...]
    tes: tuple[TrafficElementSpec, ...]
    window_rgb: RGB = (62, 72, 88)
    ground_rgb: RGB = (118, 122, 98)
    intersection: Optional[Intersection] = None  # set by ``lanes.add_lanes`` where a cross street fits
    lanes: Optional[object] = None  # ``lanes.LaneNetwork`` of the scene

    def road_SE3_ego(self, t_us: int) -> SE3:
        return self.motion.road_SE3_ego(t_us)

    def world_SE3_ego(self, t_us: int) -> SE3:
        return self.world_SE3_road.compose(self.motion.road_SE3_ego(t_us))

    @property
    def road_SE3_world(self) -> SE3:
        return self.world_SE3_road.inverse()


# ---------------------------------------------------------------------------------------------
# Layout


@dataclass
class _Part:
    shape: str
    kind: str
    center_road_m: np.ndarray
    road_R_prim: np.ndarray
    half_size_m: np.ndarray
    color_rgb: RGB
    te_index: int = -1

    def aabb(self) -> np.ndarray:
        if self.shape == "box":
            ext = np.abs(self.road_R_prim) @ self.half_size_m
        else:
            r = self.half_size_m[0]
            ext = (np.abs(self.road_R_prim[:, 0]) + np.abs(self.road_R_prim[:, 2])) * r
        return np.stack([self.center_road_m - ext, self.center_road_m + ext])


def _aabb_union(parts: list[_Part]) -> np.ndarray:
    boxes = np.stack([p.aabb() for p in parts])
    return np.stack([boxes[:, 0].min(axis=0), boxes[:, 1].max(axis=0)])


def _box(kind: str, lo: list[float], hi: list[float], color: RGB) -> _Part:
    lo_a, hi_a = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    return _Part("box", kind, 0.5 * (lo_a + hi_a), np.eye(3), 0.5 * (hi_a - lo_a), color)


class _Builder:
    def __init__(self, world_SE3_road: SE3):
        self.world_SE3_road = world_SE3_road
        self.prims: list[Primitive] = []
        self.groups: list[PaintGroup] = []
        self.group_parts: list[list[_Part]] = []
        self.tes: list[TrafficElementSpec] = []

    def fits(self, aabb: np.ndarray, clearance_m: float) -> bool:
        for g in self.groups:
            if np.all(aabb[0] - clearance_m < g.aabb_road_m[1]) and np.all(g.aabb_road_m[0] < aabb[1] + clearance_m):
                return False
        return True

    def add_group(self, kind: str, parts: list[_Part]) -> int:
        gid = len(self.groups)
        ids = []
        rot = self.world_SE3_road.rotation
        for p in parts:
            pid = len(self.prims)
            self.prims.append(
                Primitive(
                    prim_id=pid,
                    shape=p.shape,
                    kind=p.kind,
                    center_world_m=self.world_SE3_road.transform_points(p.center_road_m),
                    world_R_prim=rot @ p.road_R_prim,
                    half_size_m=np.asarray(p.half_size_m, dtype=np.float64),
                    color_rgb=p.color_rgb,
                    group=gid,
                    te_index=p.te_index,
                )
            )
            ids.append(pid)
        self.groups.append(PaintGroup(gid, kind, tuple(ids), _aabb_union(parts)))
        self.group_parts.append(parts)
        return gid


def _place_x(rng: np.random.Generator, d_lo: float, d_hi: float, cam_x: np.ndarray, x_cap: float) -> Optional[tuple[float, int]]:
    """A road x and a reference frame j with ``d_lo <= x - cam_x[j] <= d_hi`` and ``x <= x_cap``."""
    hi = np.minimum(d_hi, x_cap - cam_x)
    feasible = np.nonzero(hi >= d_lo)[0]
    if feasible.size == 0:
        return None
    j = int(feasible[rng.integers(feasible.size)])
    return float(cam_x[j] + rng.uniform(d_lo, hi[j])), j


def _te_parts(
    rng: np.random.Generator, class_id: int, cam_x: np.ndarray, x_cap: float, size_scale: float = 1.0
) -> Optional[dict]:
    """One random TE with its support (road frame), or None when no frame can host it.

    ``size_scale`` multiplies the element's size (housing or sign diameter; 1: the nominal size).
    """
    light = te_class(class_id).kind == LIGHT
    jitter = rng.uniform(0.95, 1.05, size=3) * size_scale
    if light:
        mount = "arm" if rng.random() < 0.45 else "post"
        y = rng.uniform(-3.0, 3.0) if mount == "arm" else rng.choice([-1.0, 1.0]) * rng.uniform(4.0, 10.0)
        z = rng.uniform(4.0, 6.5)
        w, h, d = (HOUSING_SIZE_M[i] * jitter[i] for i in range(3))
        d_lo = max(10.0, (abs(y) + w) / 0.58, (z + 0.5 * h - 1.51) / 0.36) + 1.0
        d_hi = 80.0
    else:
        mount = "sign"
        y = rng.choice([-1.0, 1.0]) * rng.uniform(4.0, 9.0)
        z = rng.uniform(2.0, 3.2)
        w = h = SIGN_DIAMETER_M * jitter[0]
        d = 0.0
        d_lo = max(8.0, (abs(y) + w) / 0.58, (z + 0.5 * h - 1.51) / 0.36) + 1.0
        d_hi = 60.0
    placed = _place_x(rng, d_lo, d_hi, cam_x, x_cap)
    if placed is None:
        return None
    x, j = placed
    yaw = np.radians(rng.uniform(-8.0, 8.0))
    normal = np.array([-np.cos(yaw), -np.sin(yaw), 0.0])
    up = np.array([0.0, 0.0, 1.0])
    right = np.cross(-normal, up)
    road_R_face = np.column_stack([right, normal, up])
    face_center = np.array([x, y, z])
    metal = (72, 74, 78)
    if light:
        housing_center = face_center - normal * 0.5 * d
        housing = _Part("box", "housing", housing_center, road_R_face, np.array([0.5 * w, 0.5 * d, 0.5 * h]), (24, 24, 26))
        bottom = z - 0.5 * h
        if mount == "post":
            c = housing_center
            pole = _box("pole", [c[0] - 0.07, c[1] - 0.07, 0.0], [c[0] + 0.07, c[1] + 0.07, bottom], metal)
            parts = [housing, pole]
        else:
            parts = [*_mast_arm(rng, housing_center, y, z + 0.5 * h + 0.075, metal), housing]
        face_part = housing
    else:
        parts = _sign_on_post(face_center, road_R_face, normal, w, z, metal)
        face_part = parts[-1]
    return _te_record(parts, face_part, face_center, normal, right, up, w, h, mount, j)


def _mast_arm(rng: np.random.Generator, head: np.ndarray, y: float, arm_z: float, color: RGB) -> list[_Part]:
    """A pole beside the road (on the element's side, 4.2-5 m out) and the arm from it to the head at ``head``."""
    side = np.sign(y) if abs(y) > 0.5 else rng.choice([-1.0, 1.0])
    pole_y = side * rng.uniform(4.2, 5.0)
    pole = _box("pole", [head[0] - 0.09, pole_y - 0.09, 0.0], [head[0] + 0.09, pole_y + 0.09, arm_z + 0.075], color)
    y0, y1 = sorted([pole_y, head[1]])
    arm = _box("arm", [head[0] - 0.075, y0, arm_z - 0.075], [head[0] + 0.075, y1, arm_z + 0.075], color)
    return [pole, arm]


def _sign_on_post(
    face_center: np.ndarray, road_R_face: np.ndarray, normal: np.ndarray, w: float, top_z: float, color: RGB
) -> list[_Part]:
    """A round sign of diameter ``w`` and its post (6 cm behind, up to ``top_z``): [post, disc]."""
    disc = _Part("disc", "sign", face_center, road_R_face, np.array([0.5 * w, 0.0, 0.5 * w]), (0, 0, 0))
    c = face_center - normal * 0.06
    return [_box("pole", [c[0] - 0.035, c[1] - 0.035, 0.0], [c[0] + 0.035, c[1] + 0.035, top_z], color), disc]


def _te_record(
    parts: list[_Part],
    face_part: _Part,
    face_center: np.ndarray,
    normal: np.ndarray,
    right: np.ndarray,
    up: np.ndarray,
    w: float,
    h: float,
    mount: str,
    reference_frame: int,
    **extra: object,
) -> dict:
    """What a TE builder returns: its parts, the face (the part the box outlines) and the face's frame."""
    return dict(
        parts=parts,
        face_part=face_part,
        face_center=face_center,
        normal=normal,
        right=right,
        up=up,
        width=w,
        height=h,
        mount=mount,
        reference_frame=reference_frame,
        **extra,
    )


def _segment_blocked(parts: list[_Part], starts: np.ndarray, ends: np.ndarray) -> bool:
    """Whether any segment start->end (road frame) passes through one of the boxes/discs."""
    if len(starts) == 0:
        return False
    vec = ends - starts
    length = np.linalg.norm(vec, axis=1)
    dirs = vec / length[:, None]
    for p in parts:
        if p.shape == "box":
            t = ray_box_t(starts, dirs, p.center_road_m, p.road_R_prim, p.half_size_m)
        else:
            t = ray_disc_t(starts, dirs, p.center_road_m, p.road_R_prim[:, 1], float(p.half_size_m[0]))
        if np.any(t < length - 0.05):
            return True
    return False


def _te_unblocked(te: dict, te_info: list, b: "_Builder", cam_road: np.ndarray) -> bool:
    """The new TE's centre is visible from its reference camera, and it hides no placed TE's centre."""
    others = [p for parts in b.group_parts for p in parts]
    cam = cam_road[te["reference_frame"]][None, :]
    if _segment_blocked(others, cam, te["face_center"][None, :]):
        return False
    if not te_info:
        return True
    centers = np.array([t[3]["face_center"] for t in te_info])
    cams = np.array([cam_road[t[3]["reference_frame"]] for t in te_info])
    return not _segment_blocked(te["parts"], cams, centers)


def build_scene(
    scene_index: int,
    rng: np.random.Generator,
    start_us: int,
    cam_times_us: list[int],
    te_classes: list[int],
    empty_last_frame: bool,
    element_id_base: int,
    size_rng: Optional[np.random.Generator] = None,
    size_range: tuple[float, float] = (1.0, 1.0),
    realism: str = "realistic",
) -> tuple[SceneWorld, list[int]]:
    """Lay out one scene. Returns the world and the TE classes that could not be placed.

    ``cam_times_us`` are the scene's CAM_FRONT timestamps (one per frame); every TE is placed
    where it is visible from one of those cameras. With ``empty_last_frame`` all TEs stay behind
    the last frame's camera, so that frame shows no TE. ``realism="realistic"`` draws the elements,
    walls, occluders and ego speed of ``te_label.sample.realism``. With ``size_rng`` (easy realism
    only: the realistic elements draw their own real sizes), every placement try draws a size
    factor from ``size_range`` (log-uniform) from that stream, so element sizes vary like real
    ones; without it (the default) sizes are the nominal ones and ``rng`` sees the same draws as
    before.
    """
    from te_label.sample import realism as _realism

    realistic = _realism.check_realism(realism) == _realism.REALISM_REALISTIC
    speed_sway = _realism.motion_speed(rng) if realistic else None
    motion = EgoMotion(
        start_us=start_us,
        speed_mps=rng.uniform(8.0, 12.0) if speed_sway is None else speed_sway[0],
        sway_amp_m=rng.uniform(0.05, 0.25) if speed_sway is None else speed_sway[1],
        sway_rad_s=rng.uniform(0.3, 0.8),
        sway_phase_rad=rng.uniform(0, 2 * np.pi),
        pitch_amp_rad=rng.uniform(0.001, 0.006),
        roll_amp_rad=rng.uniform(0.001, 0.004),
        attitude_rad_s=rng.uniform(0.5, 1.5),
        attitude_phase_rad=rng.uniform(0, 2 * np.pi),
    )
    heading = rng.uniform(-np.pi, np.pi)
    offset = np.array([rng.uniform(300.0, 1700.0), rng.uniform(300.0, 1700.0), 0.0])
    world_SE3_road = SE3(rotation_from_rpy(0.0, 0.0, heading), offset)
    cam_road = np.array([motion.road_SE3_ego(t).compose(EGO_SE3_CAM_FRONT).translation for t in cam_times_us])
    cam_x = cam_road[:, 0]
    x_cap = float(cam_x[-1] + 0.5) if empty_last_frame else np.inf
    b = _Builder(world_SE3_road)

    # Traffic elements.
    unplaced: list[int] = []
    te_info = []
    for class_id in te_classes:
        for _ in range(40):
            if realistic:
                te = _realism.te_parts(rng, class_id, cam_x, x_cap)
            else:
                scale = 1.0 if size_rng is None else float(np.exp(size_rng.uniform(*np.log(size_range))))
                te = _te_parts(rng, class_id, cam_x, x_cap, scale)
            if te is None:
                break
            if b.fits(_aabb_union(te["parts"]), clearance_m=0.4) and _te_unblocked(te, te_info, b, cam_road):
                break
            te = None
        if te is None:
            unplaced.append(class_id)
            continue
        te_index = len(te_info)
        te["face_part"].te_index = te_index
        gid = b.add_group("te", te["parts"])
        prim_id = b.groups[gid].prim_ids[te["parts"].index(te["face_part"])]
        te_info.append((class_id, gid, prim_id, te))

    tes = []
    for te_index, (class_id, gid, prim_id, te) in enumerate(te_info):
        tes.append(
            TrafficElementSpec(
                element_id=element_id_base + te_index,
                class_id=class_id,
                prim_id=prim_id,
                group=gid,
                face_center_world_m=world_SE3_road.transform_points(te["face_center"]),
                normal_world=world_SE3_road.rotation @ te["normal"],
                right_world=world_SE3_road.rotation @ te["right"],
                up_world=world_SE3_road.rotation @ te["up"],
                width_m=float(te["width"]),
                height_m=float(te["height"]),
                mount=te["mount"],
                reference_frame=te["reference_frame"],
                **(
                    {}
                    if "element_type" not in te
                    else dict(
                        element_type=te["element_type"],
                        lamp_count=te["lamp_count"],
                        lamp_axis=te["lamp_axis"],
                        outline_pad_m=float(te["outline_pad"]),
                    )
                ),
            )
        )
    te_centers_road = np.array([t[3]["face_center"] for t in te_info]).reshape(-1, 3)
    te_cams_road = np.array([cam_road[t[3]["reference_frame"]] for t in te_info]).reshape(-1, 3)

    # Buildings: first behind roadside TEs (5-25 m further along the camera ray), then fillers.
    def building_parts(side: float, inner: float, x0: float, x1: float, depth: float, height: float) -> list[_Part]:
        color = tuple(int(v) for v in rng.integers([140, 125, 105], [215, 200, 185]))
        lo, hi = sorted([side * inner, side * (inner + depth)])
        return [_box("building", [x0, lo, 0.0], [x1, hi, height], color)]

    order = rng.permutation(len(te_info))
    for k in order:
        p, cam = te_centers_road[k], te_cams_road[k]
        if abs(p[1]) < 4.0 or rng.random() > 0.8:
            continue
        ray = (p - cam) / np.linalg.norm(p - cam)
        if abs(ray[1]) < 1e-3:
            continue
        # lateral of the ray point at b metres behind the TE: |p_y| + |ray_y| * b
        b_lo = max(5.0, (BUILDING_MIN_LATERAL_M - abs(p[1])) / abs(ray[1]))
        b_hi = min(25.0, (16.0 - abs(p[1])) / abs(ray[1]))
        if b_hi < b_lo:
            continue
        hit = p + ray * rng.uniform(b_lo, b_hi)
        side = float(np.sign(p[1]))
        parts = building_parts(
            side,
            abs(hit[1]),
            hit[0] - rng.uniform(4.0, 12.0),
            hit[0] + rng.uniform(4.0, 12.0),
            rng.uniform(8.0, 15.0),
            rng.uniform(max(8.0, hit[2] + 3.0), max(25.0, hit[2] + 5.0)),
        )
        if b.fits(_aabb_union(parts), clearance_m=1.0):
            b.add_group("building", parts)
    for _ in range(int(rng.integers(2, 6))):
        side = float(rng.choice([-1.0, 1.0]))
        x0 = rng.uniform(cam_x[0] - 10.0, cam_x[-1] + 140.0)
        parts = building_parts(
            side,
            rng.uniform(BUILDING_MIN_LATERAL_M, 14.0),
            x0,
            x0 + rng.uniform(10.0, 30.0),
            rng.uniform(8.0, 15.0),
            rng.uniform(7.0, 28.0),
        )
        if b.fits(_aabb_union(parts), clearance_m=1.0):
            b.add_group("building", parts)

    if realistic:  # surfaces close behind, and occluders that cover part of an element
        _realism.add_close_walls(b, rng, te_info, te_cams_road, te_centers_road)
        _realism.add_partial_occluders(b, rng, te_info, te_cams_road, te_centers_road)

    # Occluders in front of the ego's view: trees on the sidewalk, vans parked beside the lane.
    # They may cover TEs, but never the centre of a TE seen from its reference frame's camera.
    def try_occluder(parts: list[_Part], kind: str) -> None:
        if b.fits(_aabb_union(parts), clearance_m=0.3) and not _segment_blocked(parts, te_cams_road, te_centers_road):
            b.add_group(kind, parts)

    for _ in range(int(rng.integers(2, 5))):
        for _attempt in range(20):
            half = rng.uniform(1.0, 1.7)
            y = rng.choice([-1.0, 1.0]) * rng.uniform(5.0, SIDEWALK_OUTER_M + 0.3 - half)
            x = rng.uniform(cam_x[0] + 5.0, cam_x[-1] + 70.0)
            z0 = rng.uniform(2.0, 2.8)
            z1 = z0 + 2.0 * rng.uniform(1.2, 2.0)
            green = tuple(int(v) for v in rng.integers([40, 85, 30], [75, 130, 60]))
            canopy = _box("canopy", [x - half, y - half, z0], [x + half, y + half, z1], green)
            trunk = _box("trunk", [x - 0.15, y - 0.15, 0.0], [x + 0.15, y + 0.15, z0], (92, 66, 44))
            n_before = len(b.groups)
            try_occluder([canopy, trunk], "tree")
            if len(b.groups) > n_before:
                break
    for _ in range(int(rng.integers(1, 3))):
        for _attempt in range(20):
            y = rng.choice([-1.0, 1.0]) * rng.uniform(2.7, 2.85)
            x = rng.uniform(cam_x[0] + 8.0, cam_x[-1] + 60.0)
            color = [(225, 226, 222), (176, 180, 186), (52, 82, 140), (150, 30, 32)][int(rng.integers(4))]
            van = _box("van", [x - 2.5, y - 0.95, 0.0], [x + 2.5, y + 0.95, 2.2], color)
            n_before = len(b.groups)
            try_occluder([van], "van")
            if len(b.groups) > n_before:
                break

    world = SceneWorld(
        scene_index=scene_index,
        world_SE3_road=world_SE3_road,
        motion=motion,
        prims=tuple(b.prims),
        groups=tuple(b.groups),
        tes=tuple(tes),
    )
    return world, unplaced
