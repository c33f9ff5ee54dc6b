"""Geometric lane -> TE association, for datasets with lanes but no LCTE (and to check LCTE).

A TE governs the approach it faces: the lanes that end at the stop position before it. For a TE
at bird's-eye position ``p`` (ego frame, metres) that faces the direction ``f`` (unit, pointing
from the TE towards the traffic it addresses), and a lane with end point ``e``, end tangent ``t``
(driving direction, see ``graph``) and left normal ``n``:

- ``s = (p - e) . t``, how far the TE stands beyond the lane's end; ``d = (p - e) . n``, its
  lateral offset; ``c = -f . t``, how squarely it faces the lane's traffic.
- The lane is a **candidate** when ``ahead_min_m <= s <= ahead_max_m`` (-2 m to 60 m),
  ``|d| <= lateral_max_m`` (12 m: a post on the far kerb of a wide approach, or an arm over the
  road) and ``c >= cos(facing_max_deg)`` (45 degrees), and the lane is not inside an intersection
  (``is_intersection_or_connector``: connectors are governed through the lane that enters them).
- Among a TE's candidates, the ones whose ``s`` lies within ``group_tolerance_m`` (5 m) of the
  smallest ``s`` win: the stop position just before the TE (parallel lanes of one approach end
  there together); lanes ending further back are upstream segments of the same approach.
- **Score** ``c * (1 - |d| / lateral_max_m) * (1 - max(s, 0) / ahead_max_m)`` in (0, 1].

Facing: a Bench2Drive light's face points from its pole towards its trigger volume; a TE seen by
the front camera (every lifted TE) faces the camera, so ``f = -p / |p|`` (the camera sits near the
ego origin).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

from te_label.stages.topo.graph import Lane, LCTEEdge
from te_label.stages.topo.records import EDGE_GEOMETRIC


@dataclass(frozen=True)
class AssociationParams:
    ahead_min_m: float = -2.0
    ahead_max_m: float = 60.0
    lateral_max_m: float = 12.0
    facing_max_deg: float = 45.0
    group_tolerance_m: float = 5.0
    include_connectors: bool = False


@dataclass(frozen=True)
class TEPosition:
    te_id: str
    xy_ego_m: tuple[float, float]
    facing_xy: Optional[tuple[float, float]] = None  # None: faces the ego origin


def associate(
    lanes: Sequence[Lane], tes: Sequence[TEPosition], params: AssociationParams = AssociationParams()
) -> list[LCTEEdge]:
    """Geometric LCTE edges (``source = geometric``), in TE order then lane order."""
    cos_facing = math.cos(math.radians(params.facing_max_deg))
    ends = []
    for lane in lanes:
        if lane.is_intersection_or_connector and not params.include_connectors:
            continue
        t = lane.end_tangent()
        ends.append((lane.lane_id, lane.points_ego_m[-1, :2], t, np.array([-t[1], t[0]])))
    out: list[LCTEEdge] = []
    for te in tes:
        p = np.asarray(te.xy_ego_m, dtype=np.float64)
        if te.facing_xy is not None:
            f = np.asarray(te.facing_xy, dtype=np.float64)
        else:
            f = -p
        norm = float(np.linalg.norm(f))
        if norm < 1e-9:
            continue
        f = f / norm
        cands = []
        for lane_id, e, t, n in ends:
            s = float((p - e) @ t)
            d = float((p - e) @ n)
            c = float(-(f @ t))
            if params.ahead_min_m <= s <= params.ahead_max_m and abs(d) <= params.lateral_max_m and c >= cos_facing:
                score = c * (1.0 - abs(d) / params.lateral_max_m) * (1.0 - max(s, 0.0) / params.ahead_max_m)
                cands.append((s, lane_id, score))
        if not cands:
            continue
        s_min = min(c[0] for c in cands)
        for s, lane_id, score in cands:
            if s <= s_min + params.group_tolerance_m and score > 0:
                out.append(LCTEEdge(lane_id, te.te_id, EDGE_GEOMETRIC, float(score)))
    return out


def agreement(geometric: Sequence[LCTEEdge], annotated: Sequence[LCTEEdge], te_ids: set[str]) -> tuple[int, int, int]:
    """(true positives, false positives, false negatives) of geometric edges against annotated
    ones, counting only TEs in ``te_ids`` (those with a 3D position)."""
    g = {(e.lane_id, e.te_id) for e in geometric if e.te_id in te_ids}
    a = {(e.lane_id, e.te_id) for e in annotated if e.te_id in te_ids}
    return len(g & a), len(g - a), len(a - g)


__all__ = ["AssociationParams", "TEPosition", "associate", "agreement"]
