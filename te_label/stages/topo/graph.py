"""Lane graphs and the method's ego-centric extraction.

The extraction: the centerline nearest the ego origin is the ego lane; LCLC is followed from it
to the connected centerlines; the TEs that LCTE links to the ego lane and the connected ones are
collected (restricting to this ego-centric subgraph beats using the global graph).

A ``LaneGraph`` holds a frame's centerlines (3D polylines in the ego frame: x forward, y left,
z up; metres), the directed lane -> lane edges (LCLC) and the lane -> TE edges (LCTE), all keyed by
the source's ids.

Extraction (``extract``):

1. **Ego lane**: the centerline nearest the ego origin, by the bird's-eye (x, y) distance from
   (0, 0) to the polyline (its segments, not only its points). Ties (within 1 mm, e.g. the ego
   standing on the node where one lane ends and the next begins) go to the lane whose heading at
   the closest point is nearest the ego's x axis, then to list order.
2. **Connected centerlines**: breadth-first along LCLC successors from the ego lane, up to
   ``max_depth`` hops (default 1: the direct successors), each lane once, the ego lane excluded.
3. **Direction words**: each connected centerline's heading change is its end heading minus the
   ego lane's end heading, wrapped to (-180, 180] degrees, left (counter-clockwise) positive. For a
   direct successor, which starts where the ego lane ends, that is its own heading change.
   ``|change| <= straight_threshold_deg`` (default **30 degrees**) is ``straight``, a larger
   positive change ``left``, a larger negative one ``right``. 30 degrees keeps gentle bends and
   slight forks (road signs ``slight_left`` / ``slight_right``) straight and every intersection
   turn (about 90 degrees) a turn. A polyline's end heading is the direction of the chord over its
   last ``min(3 m, a quarter of its length)``, which is robust to a noisy last point (on a short
   90-degree turn it reads about 11 degrees short of the tangent).
4. **Governing TEs**: the TEs that LCTE links to the ego lane or a connected centerline, each
   once, in the frame's TE order.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Optional, Sequence

import numpy as np

STRAIGHT_THRESHOLD_DEG = 30.0
HEADING_CHORD_M = 3.0
TIE_TOLERANCE_M = 1e-3

STRAIGHT, LEFT, RIGHT = "straight", "left", "right"
DIRECTION_ORDER = (STRAIGHT, LEFT, RIGHT)


@dataclass(frozen=True, eq=False)
class Lane:
    lane_id: str
    points_ego_m: np.ndarray  # (n, 3), n >= 2, in driving order
    is_intersection_or_connector: bool = False

    def __post_init__(self) -> None:
        p = np.asarray(self.points_ego_m, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] < 2:
            raise ValueError(f"lane {self.lane_id!r}: points must be (n >= 2, 3), got shape {p.shape}")
        if not np.all(np.isfinite(p)):
            raise ValueError(f"lane {self.lane_id!r}: points are not finite")
        p.setflags(write=False)
        object.__setattr__(self, "points_ego_m", p)

    @property
    def length_m(self) -> float:
        return float(np.linalg.norm(np.diff(self.points_ego_m[:, :2], axis=0), axis=1).sum())

    def end_heading_rad(self) -> float:
        return _chord_heading(self.points_ego_m[:, :2][::-1], reverse=True)

    def start_heading_rad(self) -> float:
        return _chord_heading(self.points_ego_m[:, :2], reverse=False)

    def end_tangent(self) -> np.ndarray:
        h = self.end_heading_rad()
        return np.array([math.cos(h), math.sin(h)])


@dataclass(frozen=True)
class TEInfo:
    te_id: str
    class_id: int
    kind: Optional[str] = None  # traffic_light | road_sign where the source says (OpenLane-V2 category); None: the class's


@dataclass(frozen=True)
class LCTEEdge:
    lane_id: str
    te_id: str
    source: str  # annotation | geometric
    score: float = 1.0


@dataclass(frozen=True, eq=False)
class LaneGraph:
    lanes: tuple[Lane, ...]
    lclc: tuple[tuple[str, str], ...] = ()  # (from_lane_id, to_lane_id)
    tes: tuple[TEInfo, ...] = ()  # the frame's TEs in their list order
    lcte: tuple[LCTEEdge, ...] = ()
    lane_graph_known: bool = True  # False: successors are unknown (not: there are none)
    ego_lane_hint: Optional[str] = None  # a source that names the ego lane (Bench2Drive) sets it
    _by_id: dict = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        by_id = {}
        for lane in self.lanes:
            if lane.lane_id in by_id:
                raise ValueError(f"duplicate lane id {lane.lane_id!r}")
            by_id[lane.lane_id] = lane
        object.__setattr__(self, "_by_id", by_id)

    def lane(self, lane_id: str) -> Lane:
        return self._by_id[lane_id]

    def successors(self, lane_id: str) -> list[str]:
        return [b for a, b in self.lclc if a == lane_id]


@dataclass(frozen=True)
class Connected:
    lane_id: str
    hops: int
    direction: str
    heading_change_deg: float


@dataclass(frozen=True)
class Governing:
    te_id: str
    class_id: int
    lane_id: str
    edge_source: str
    kind: Optional[str] = None  # the TE's own kind (TEInfo.kind); None: the class's


@dataclass(frozen=True)
class EgoSubgraph:
    has_lanes: bool
    lane_graph_known: bool
    ego_lane_id: Optional[str]
    ego_lane_distance_m: Optional[float]
    connected: tuple[Connected, ...]
    governing: tuple[Governing, ...]


def _chord_heading(xy: np.ndarray, reverse: bool) -> float:
    """Heading (rad) of the chord from the first point to the point ``HEADING_CHORD_M`` along.

    ``xy`` runs away from the end of interest; with ``reverse`` the chord direction is flipped so
    that it points in driving order.
    """
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    total = float(seg.sum())
    if total <= 1e-9:
        raise ValueError("a lane polyline has zero length")
    target = min(HEADING_CHORD_M, 0.25 * total)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    k = int(np.searchsorted(cum, target))
    k = min(max(k, 1), len(xy) - 1)
    t = (target - cum[k - 1]) / max(seg[k - 1], 1e-12)
    far = xy[k - 1] + t * (xy[k] - xy[k - 1])
    d = (xy[0] - far) if reverse else (far - xy[0])
    return math.atan2(d[1], d[0])


def wrap_deg(angle_deg: float) -> float:
    """An angle wrapped to (-180, 180]."""
    a = math.fmod(angle_deg, 360.0)
    if a <= -180.0:
        a += 360.0
    elif a > 180.0:
        a -= 360.0
    return a


def direction_word(heading_change_deg: float, straight_threshold_deg: float = STRAIGHT_THRESHOLD_DEG) -> str:
    if abs(heading_change_deg) <= straight_threshold_deg:
        return STRAIGHT
    return LEFT if heading_change_deg > 0 else RIGHT


def point_polyline_distance(point_xy: np.ndarray, xy: np.ndarray) -> tuple[float, int, float]:
    """Distance from a point to a polyline, the index of the closest segment and its parameter."""
    a, b = xy[:-1], xy[1:]
    ab = b - a
    denom = np.einsum("ij,ij->i", ab, ab)
    t = np.where(denom > 0, np.einsum("ij,ij->i", point_xy - a, ab) / np.where(denom > 0, denom, 1.0), 0.0)
    t = np.clip(t, 0.0, 1.0)
    closest = a + t[:, None] * ab
    d = np.linalg.norm(closest - point_xy, axis=1)
    k = int(np.argmin(d))
    return float(d[k]), k, float(t[k])


def find_ego_lane(lanes: Sequence[Lane]) -> Optional[tuple[str, float]]:
    """The lane nearest the ego origin (see the module docstring) and its distance, or None."""
    best: Optional[tuple[float, float, int, str]] = None
    origin = np.zeros(2)
    for order, lane in enumerate(lanes):
        xy = lane.points_ego_m[:, :2]
        d, k, _ = point_polyline_distance(origin, xy)
        seg = xy[k + 1] - xy[k]
        misalign = abs(math.atan2(seg[1], seg[0])) if np.linalg.norm(seg) > 0 else math.pi
        key = (d, misalign, order, lane.lane_id)
        if (
            best is None
            or d < best[0] - TIE_TOLERANCE_M
            or (abs(d - best[0]) <= TIE_TOLERANCE_M and (misalign, order) < (best[1], best[2]))
        ):
            best = key
    if best is None:
        return None
    return best[3], best[0]


def connected_lanes(graph: LaneGraph, ego_lane_id: str, max_depth: int = 1) -> list[tuple[str, int]]:
    """(lane_id, hops) reached from the ego lane along LCLC, breadth first, each lane once."""
    if max_depth < 1:
        return []
    seen = {ego_lane_id}
    out: list[tuple[str, int]] = []
    queue = deque([(ego_lane_id, 0)])
    while queue:
        lane_id, hops = queue.popleft()
        if hops >= max_depth:
            continue
        for nxt in graph.successors(lane_id):
            if nxt in seen or nxt not in graph._by_id:
                continue
            seen.add(nxt)
            out.append((nxt, hops + 1))
            queue.append((nxt, hops + 1))
    return out


def extract(
    graph: LaneGraph,
    lcte: Optional[Sequence[LCTEEdge]] = None,
    max_depth: int = 1,
    straight_threshold_deg: float = STRAIGHT_THRESHOLD_DEG,
) -> EgoSubgraph:
    """The ego-centric subgraph of a frame (see the module docstring).

    ``lcte`` overrides the graph's own LCTE edges (e.g. geometric ones).
    """
    edges = graph.lcte if lcte is None else tuple(lcte)
    if graph.ego_lane_hint is not None:
        ego = (graph.ego_lane_hint, float("nan")) if graph.ego_lane_hint not in graph._by_id else None
        if ego is None:  # the hinted lane has geometry: measure its distance
            d, _, _ = point_polyline_distance(np.zeros(2), graph.lane(graph.ego_lane_hint).points_ego_m[:, :2])
            ego = (graph.ego_lane_hint, d)
    else:
        ego = find_ego_lane(graph.lanes)
    if ego is None:
        return EgoSubgraph(False, graph.lane_graph_known, None, None, (), ())
    ego_id, ego_d = ego
    connected: list[Connected] = []
    if graph.lane_graph_known and ego_id in graph._by_id:
        ego_heading = math.degrees(graph.lane(ego_id).end_heading_rad())
        for lane_id, hops in connected_lanes(graph, ego_id, max_depth):
            change = wrap_deg(math.degrees(graph.lane(lane_id).end_heading_rad()) - ego_heading)
            connected.append(Connected(lane_id, hops, direction_word(change, straight_threshold_deg), change))
    subgraph_lanes = [ego_id] + [c.lane_id for c in connected]
    first_lane: dict[str, tuple[int, LCTEEdge]] = {}
    rank = {lane_id: i for i, lane_id in enumerate(subgraph_lanes)}
    for e in edges:
        if e.lane_id in rank:
            prev = first_lane.get(e.te_id)
            if prev is None or rank[e.lane_id] < prev[0]:
                first_lane[e.te_id] = (rank[e.lane_id], e)
    infos = {t.te_id: t for t in graph.tes}
    order = {t.te_id: i for i, t in enumerate(graph.tes)}
    governing = []
    for te_id in sorted(first_lane, key=lambda t: (order.get(t, len(order)), t)):
        info = infos.get(te_id)
        if info is None:
            continue  # an edge to a TE the frame does not list (nothing to describe it with)
        _, e = first_lane[te_id]
        governing.append(Governing(te_id, info.class_id, e.lane_id, e.source, info.kind))
    d_out = None if ego_d != ego_d else ego_d  # NaN: the hinted lane has no geometry
    return EgoSubgraph(
        bool(graph.lanes) or graph.ego_lane_hint is not None,
        graph.lane_graph_known,
        ego_id,
        d_out,
        tuple(connected),
        tuple(governing),
    )


__all__ = [
    "Lane",
    "TEInfo",
    "LCTEEdge",
    "LaneGraph",
    "Connected",
    "Governing",
    "EgoSubgraph",
    "extract",
    "find_ego_lane",
    "connected_lanes",
    "direction_word",
    "wrap_deg",
    "point_polyline_distance",
    "STRAIGHT_THRESHOLD_DEG",
    "STRAIGHT",
    "LEFT",
    "RIGHT",
    "DIRECTION_ORDER",
]
