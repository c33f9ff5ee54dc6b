"""``robust``: a depth selection rule that uses what the box's LiDAR points say, not only the reference.

The ``reference`` rule trusts the monocular reference to within a fixed 20%: with a crude
reference (a size prior on an element 1.5x the prior's size) it rejects the element's own
surface, or accepts a neighbouring one. This rule instead:

1. **groups** the box's points into surfaces along the depth axis: sorted depths split where
   consecutive points are more than ``max(SURFACE_GAP_M, SURFACE_GAP_REL * z)`` apart (a traffic
   element, its backplate and its pole are one surface; a wall 1 m behind, a tree in front are
   others). 1D gaps, not DBSCAN in 3D: the points of one surface in a box are a few LiDAR
   columns wide, and it is their depth that separates element from background;
2. **scores** each surface (a log-likelihood, higher is better):

   - *agreement with the reference under the backend's own uncertainty*: a Gaussian in
     ``log(z / reference)`` with the backend's ``reference_sigma_log`` (a size prior is good to
     about 30%, real heads and signs being 0.6-2 m long; a network to its measured relative
     error, declared by the backend);
   - *the physical size the box implies at that depth*: ``L = z * l_px / f`` must lie within the
     range of real elements of the class kind (``PLAUSIBLE_LONG_SIDE_M``, widened by the box's
     annotation error of ``BOX_ERROR_PX``): a 20 px box at 10 m is a 0.16 m object, not a light;
   - *where the points sit in the box*: the element fills the box, so its points lie in the
     element's footprint (the box shrunk by the annotation margin; the inscribed ellipse for a
     sign disc); a wall behind shows only around the element, in the corners and the border; a
     pole is a thin vertical strip through the box; an occluder in front covers the box from one
     side, while the element is centred on the box. ``log((n_in + 0.5) / (n + 1))``, a strip
     penalty and ``-CENTER_WEIGHT |c|^2`` with ``c`` the surface's mean point position in units of
     the box's half sizes;
   - *the point count*: ``0.25 log n`` (more returns, more trust, but a wall has many);

3. **chooses** the best surface whose size is plausible and whose reference agreement lies within
   ``MAX_REFERENCE_SIGMAS``; its depth is the median of its points inside the footprint (all its
   points when none is). When no surface is plausible the reference is used and the element's
   ``depth_quality`` says ``mono-fallback`` (``mono`` when the box has no point at all).

The sizes, gaps and box error are physical or sensor properties (real elements, annotation error,
LiDAR range noise), not fitted to the built-in sample. The score weights (count 0.25, centre 1.0,
strip 1.0) are judgement calls; the centre weight was tried at 0, 0.5, 1 and 3 on a 40-frame
realistic sample (3 was worse, the others within one element). ``MAX_REFERENCE_SIGMAS`` 2.5 takes a
sign twice the prior's size (2.3 sigma) but not a wall 2.3x the reference's depth behind a sign
that has no returns of its own (2.75 sigma). The rule also gives each depth a 90% bound
(``te_label.stages.lift.uncertainty``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple, Optional

import numpy as np

from te_label.foundation.records import DEPTH_LIDAR, DEPTH_MONO

SURFACE_GAP_M = 0.3
SURFACE_GAP_REL = 0.01
# long side of the visible face of real elements (metres): pedestrian 200 mm 2-lamp heads (~0.5 m)
# to 4-5 lamp 300 mm heads with backplates (~2 m); regulatory signs 400-1500 mm
PLAUSIBLE_LONG_SIDE_M = {"traffic_light": (0.45, 2.2), "road_sign": (0.35, 1.6)}
BOX_ERROR_PX = 3.0  # annotators and detectors place box edges to within a few pixels
MAX_REFERENCE_SIGMAS = 2.5
DEFAULT_REFERENCE_SIGMA_LOG = 0.3
STRIP_PENALTY = 1.0
CENTER_WEIGHT = 1.0
COUNT_WEIGHT = 0.25
AMBIGUITY_SCORE = 2.0  # another plausible surface within this score of the best makes the choice ambiguous

QUALITY_LIDAR = "lidar"  # one plausible surface, or a clear winner
QUALITY_LIDAR_AMBIGUOUS = "lidar-ambiguous"  # another plausible surface scored close
QUALITY_MONO_FALLBACK = "mono-fallback"  # the box has points, none on a plausible surface: the reference
QUALITY_MONO = "mono"  # no point in the box (or a mono rule): the reference


@dataclass(frozen=True)
class BoxContext:
    """What the rule knows of a box besides its points' depths."""

    box_px: tuple[float, float, float, float]  # x_min, y_min, x_max, y_max
    uv_px: np.ndarray  # (N, 2) pixels of the box's points (same order as the depths)
    fx_px: float
    fy_px: float
    kind: str  # traffic_light | road_sign
    reference_sigma_log: float = DEFAULT_REFERENCE_SIGMA_LOG
    ray_scale: float = 1.0  # |ray| / z of the box center's viewing ray (3D error per metre of depth error)
    center_sigma_px: float = 1.0  # the box centre's 1-sigma error (uncertainty.box_center_sigma_px)


class Surface(NamedTuple):
    depth_m: float  # median of its points in the footprint (all its points when none is)
    num_points: int
    num_in_footprint: int
    score: float
    plausible: bool
    depth_spread_m: float  # robust spread (interquartile range / 1.349) of the points that give depth_m


def split_surfaces(depths_m: np.ndarray) -> list[np.ndarray]:
    """Indices of the points of each surface, nearest first (1D gap clustering of the depths)."""
    order = np.argsort(depths_m, kind="stable")
    z = depths_m[order]
    if z.size == 0:
        return []
    gaps = np.diff(z) > np.maximum(SURFACE_GAP_M, SURFACE_GAP_REL * z[1:])
    cuts = np.flatnonzero(gaps) + 1
    return np.split(order, cuts)


def _footprint(ctx: BoxContext, uv: np.ndarray) -> np.ndarray:
    x0, y0, x1, y1 = ctx.box_px
    w, h = x1 - x0, y1 - y0
    mx, my = min(BOX_ERROR_PX, 0.25 * w), min(BOX_ERROR_PX, 0.25 * h)
    cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    ax, ay = max(0.5 * w - mx, 0.5), max(0.5 * h - my, 0.5)
    du, dv = (uv[:, 0] - cx) / ax, (uv[:, 1] - cy) / ay
    if ctx.kind == "road_sign":  # a disc: its corners show what is behind
        return du * du + dv * dv <= 1.0
    return (np.abs(du) <= 1.0) & (np.abs(dv) <= 1.0)


def _size_plausible(z: np.ndarray, ctx: BoxContext) -> np.ndarray:
    x0, y0, x1, y1 = ctx.box_px
    w, h = x1 - x0, y1 - y0
    long_px, f = (h, ctx.fy_px) if h >= w else (w, ctx.fx_px)
    lo, hi = PLAUSIBLE_LONG_SIDE_M.get(ctx.kind, (0.35, 2.2))
    size_lo = z * max(long_px - BOX_ERROR_PX, 1.0) / f
    size_hi = z * (long_px + BOX_ERROR_PX) / f
    return (size_hi >= lo) & (size_lo <= hi)


SMALL_BOX_POINTS = 48  # up to this many points a box is scored in plain Python (numpy's per-call cost dominates)


def score_surfaces(depths_m: np.ndarray, reference_m: float, ctx: BoxContext) -> list[Surface]:
    """The box's surfaces, nearest first, with their scores.

    Two implementations of the same arithmetic: plain Python for the usual few points of a box
    (``SMALL_BOX_POINTS``; numpy's cost per call would dominate, and the rule must keep the lift
    within 1.5x of the reference rule's cost), numpy vectorised over the surfaces above that.
    """
    depths_m = np.asarray(depths_m, dtype=np.float64)
    if depths_m.size == 0:
        return []
    if depths_m.size <= SMALL_BOX_POINTS:
        return _score_small(depths_m.tolist(), np.asarray(ctx.uv_px, dtype=np.float64).reshape(-1, 2).tolist(), reference_m, ctx)
    return _score_numpy(depths_m, reference_m, ctx)


def _score_small(depths: list[float], uv: list[list[float]], reference_m: float, ctx: BoxContext) -> list[Surface]:
    x0, y0, x1, y1 = ctx.box_px
    w, h = x1 - x0, y1 - y0
    mx, my = min(BOX_ERROR_PX, 0.25 * w), min(BOX_ERROR_PX, 0.25 * h)
    cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    ax, ay = max(0.5 * w - mx, 0.5), max(0.5 * h - my, 0.5)
    hw, hh = max(0.5 * w, 0.5), max(0.5 * h, 0.5)
    disc = ctx.kind == "road_sign"
    long_px, f = (h, ctx.fy_px) if h >= w else (w, ctx.fx_px)
    lo, hi = PLAUSIBLE_LONG_SIDE_M.get(ctx.kind, (0.35, 2.2))
    k_lo, k_hi = max(long_px - BOX_ERROR_PX, 1.0) / f, (long_px + BOX_ERROR_PX) / f
    sigma = max(float(ctx.reference_sigma_log), 1e-3)
    pts = sorted(zip(depths, range(len(depths))))
    groups: list[list[tuple[float, float, float]]] = [[]]  # (z, u, v) per surface
    prev = None
    for z, i in pts:
        gap = SURFACE_GAP_REL * z
        if prev is not None and z - prev > (gap if gap > SURFACE_GAP_M else SURFACE_GAP_M):
            groups.append([])
        p = uv[i]
        groups[-1].append((z, p[0], p[1]))
        prev = z
    out = []
    for g in groups:
        n = len(g)
        inside = []
        su = sv = 0.0
        for z, u, v in g:
            du, dv = (u - cx) / ax, (v - cy) / ay
            if (du * du + dv * dv <= 1.0) if disc else (-1.0 <= du <= 1.0 and -1.0 <= dv <= 1.0):
                inside.append(z)
            su += u
            sv += v
        zu = inside if inside else [z for z, _, _ in g]
        m = len(zu)
        depth = 0.5 * (zu[(m - 1) // 2] + zu[m // 2])
        spread = (zu[math.ceil(0.75 * (m - 1))] - zu[math.floor(0.25 * (m - 1))]) / 1.349
        r = math.log(depth / reference_m) / sigma
        c_u, c_v = (su / n - cx) / hw, (sv / n - cy) / hh
        score = (
            -0.5 * r * r
            + math.log((len(inside) + 0.5) / (n + 1.0))
            + COUNT_WEIGHT * math.log(n)
            - CENTER_WEIGHT * (c_u * c_u + c_v * c_v)
        )
        if w >= 8 and n >= 3:  # a pole: a thin vertical strip through the box
            us, vs = [q[1] for q in g], [q[2] for q in g]
            if max(us) - min(us) < 0.2 * w and max(vs) - min(vs) > 0.7 * h:
                score -= STRIP_PENALTY
        plausible = abs(r) <= MAX_REFERENCE_SIGMAS and depth * k_hi >= lo and depth * k_lo <= hi
        out.append(Surface(depth, n, len(inside), score, plausible, spread))
    return out


def _score_numpy(depths_m: np.ndarray, reference_m: float, ctx: BoxContext) -> list[Surface]:
    uv = np.asarray(ctx.uv_px, dtype=np.float64).reshape(-1, 2)
    order = np.argsort(depths_m, kind="stable")
    z = depths_m[order]
    uv = uv[order]
    ins = _footprint(ctx, uv)
    gaps = np.diff(z) > np.maximum(SURFACE_GAP_M, SURFACE_GAP_REL * z[1:])
    label = np.concatenate(([0], np.cumsum(gaps)))
    k = int(label[-1]) + 1
    starts = np.concatenate(([0], np.flatnonzero(gaps) + 1))
    n = np.diff(np.append(starts, z.size))
    n_in = np.bincount(label, weights=ins, minlength=k).astype(np.int64)
    # depth: median of the points in the footprint (all the surface's points when none is); z is sorted
    use = ins | (n_in[label] == 0)
    lu = label[use]
    zu = z[use]
    su = np.searchsorted(lu, np.arange(k))
    mu = np.bincount(lu, minlength=k)
    depth = 0.5 * (zu[su + (mu - 1) // 2] + zu[su + mu // 2])
    q25 = zu[su + np.floor(0.25 * (mu - 1)).astype(np.int64)]
    q75 = zu[su + np.ceil(0.75 * (mu - 1)).astype(np.int64)]
    spread = (q75 - q25) / 1.349  # the interquartile range of a Gaussian is 1.349 sigma
    x0, y0, x1, y1 = ctx.box_px
    w, h = x1 - x0, y1 - y0
    sigma = max(float(ctx.reference_sigma_log), 1e-3)
    r = np.log(depth / reference_m) / sigma
    cu = (np.bincount(label, weights=uv[:, 0], minlength=k) / n - 0.5 * (x0 + x1)) / max(0.5 * w, 0.5)
    cv = (np.bincount(label, weights=uv[:, 1], minlength=k) / n - 0.5 * (y0 + y1)) / max(0.5 * h, 0.5)
    score = -0.5 * r * r + np.log((n_in + 0.5) / (n + 1.0)) + COUNT_WEIGHT * np.log(n) - CENTER_WEIGHT * (cu * cu + cv * cv)
    if w >= 8:  # a pole: a thin vertical strip through the box
        u_ext = np.maximum.reduceat(uv[:, 0], starts) - np.minimum.reduceat(uv[:, 0], starts)
        v_ext = np.maximum.reduceat(uv[:, 1], starts) - np.minimum.reduceat(uv[:, 1], starts)
        score = score - STRIP_PENALTY * ((n >= 3) & (u_ext < 0.2 * w) & (v_ext > 0.7 * h))
    plausible = (np.abs(r) <= MAX_REFERENCE_SIGMAS) & _size_plausible(depth, ctx)
    return [
        Surface(float(depth[i]), int(n[i]), int(n_in[i]), float(score[i]), bool(plausible[i]), float(spread[i])) for i in range(k)
    ]


class RobustChoice(NamedTuple):
    depth_m: float
    source: str
    lidar_depth_m: Optional[float]
    num_support_points: int
    quality: str
    bound_m: float  # 90% bound of the 3D center error (metres), see ``te_label.stages.lift.uncertainty``
    surfaces: tuple["Surface", ...]
    chosen: Optional[int]  # index into surfaces


def choose_depth(depths_m: np.ndarray, reference_m: float, ctx: BoxContext) -> RobustChoice:
    """The robust rule's choice for one box (see the module docstring)."""
    from te_label.stages.lift.uncertainty import lidar_bound_m, mono_bound_m

    if reference_m is None:
        raise ValueError("the robust fusion rule needs a monocular reference depth (depth backend 'none' gives none)")
    reference_m = float(reference_m)
    n = len(depths_m)
    if n == 0:
        return RobustChoice(reference_m, DEPTH_MONO, None, 0, QUALITY_MONO, mono_bound_m(reference_m, ctx), (), None)
    surfaces = score_surfaces(depths_m, reference_m, ctx)
    cands = [k for k, s in enumerate(surfaces) if s.plausible]
    if not cands:
        d = np.asarray(depths_m, dtype=np.float64)
        closest = float(d[np.argmin(np.abs(d - reference_m))])
        return RobustChoice(
            reference_m, DEPTH_MONO, closest, 0, QUALITY_MONO_FALLBACK, mono_bound_m(reference_m, ctx), tuple(surfaces), None
        )
    best = max(cands, key=lambda k: surfaces[k].score)
    s = surfaces[best]
    # alternatives that a likelihood ratio below e^AMBIGUITY_SCORE cannot rule out
    alternatives = [surfaces[k].depth_m for k in cands if k != best and s.score - surfaces[k].score < AMBIGUITY_SCORE]
    quality = QUALITY_LIDAR_AMBIGUOUS if alternatives else QUALITY_LIDAR
    bound = lidar_bound_m(s.depth_m, s.depth_spread_m, s.num_in_footprint or s.num_points, alternatives, reference_m, ctx)
    return RobustChoice(
        s.depth_m, DEPTH_LIDAR, s.depth_m, s.num_in_footprint or s.num_points, quality, bound, tuple(surfaces), best
    )


def reference_sigma_log(backend: object) -> float:
    """The backend's declared uncertainty of its reference (``reference_sigma_log``), else the default."""
    v = getattr(backend, "reference_sigma_log", None)
    return float(v) if v is not None else DEFAULT_REFERENCE_SIGMA_LOG
