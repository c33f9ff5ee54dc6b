"""Lane centerlines and OpenLane-V2 topology (LCLC, LCTE) of a sample scene, consistent with its world.

Road frame (see ``world``): the ego lane is centred on y = 0 and runs along +x; it is one lane
between two parking strips, so there is one driving lane per scene plus, where a cross street
fits, the turn connectors and the cross street's exit lanes.

- **Nodes and segments**: the ego lane is cut into segments (lane ids 1000, 1001, ... in driving
  order) from 60 m behind the first camera to 160 m beyond the last. The TEs stand at stop
  positions: a segment ends 3 m before each cluster of TEs (TEs less than 12 m apart along the
  road form one cluster, at most 15 m long); gaps longer than 45 m get extra nodes every 25-45 m; no segment is
  shorter than 8 m.
- **Intersection** (``find_intersection``): a cross street 7.4 m wide (the main road's asphalt)
  is laid where its corridor, 1.5 m either side, holds no primitive on the open side(s) (TE poles,
  buildings, trees, parked vans), with the stop line 12-35 m ahead of the scene's first/last
  camera. Both sides free: a four-way intersection; one side: a T. No place: no intersection
  (the layout of TEs, buildings and occluders is never changed for it). At the stop line the
  approach lane has two or three successors: the straight connector across the intersection
  (``is_intersection_or_connector``), a left turn (quarter circle, radius 5.55 m, onto the cross
  street's +y lane at ``x_stop + 5.55``) and/or a right turn (radius 1.85 m onto the -y lane at
  ``x_stop + 1.85``), each followed by a 60 m exit lane; after the straight connector the main
  road continues.
- **LCTE**: every sample TE faces the ego's direction of travel (its normal is -x within 8
  degrees) and governs the lane it faces: the last main-road segment that ends before it, or at
  most 2 m after it (the stop position at or before the TE; at an intersection the approach lane,
  also for far-side signals), when that end is at most 50 m before it. Connectors and exit lanes are never governed.
- **Per frame** (``frame_annotation``): the lanes with a point inside the ego-frame range
  x in [-50, 50] m, |y| <= 25 m (the range real OpenLane-V2 annotations cover, so that topology
  and association figures measured on the sample carry over: a TE further ahead than its lane's
  start has no annotated lane, as in the real data), as unclipped 11-point polylines in the ego
  frame at the camera time;
  ``topology_lclc`` (M x M, row = predecessor) and ``topology_lcte`` (M x N over the frame's
  annotated TEs, in their order).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from te_label.foundation.geometry import SE3
from te_label.sample.world import LANE_LINE_Y_M, ROAD_HALF_WIDTH_M, Intersection, SceneWorld

LANE_ID_BASE = 1000
POINTS_PER_LANE = 11
NODE_SPACING_M = (25.0, 45.0)
MIN_SEGMENT_M = 8.0
TE_CLUSTER_GAP_M = 12.0
TE_CLUSTER_SPAN_M = 15.0
STOP_BEFORE_TE_M = 3.0
LANES_BEHIND_M = 60.0
LANES_AHEAD_M = 160.0
CROSS_WIDTH_M = 2.0 * ROAD_HALF_WIDTH_M
CORRIDOR_MARGIN_M = 1.5
CORRIDOR_SIDE_Y_M = 2.5  # a primitive reaching beyond this lateral offset blocks that side
STOP_AHEAD_M = (20.0, 40.0)  # beyond the scene's last camera: approached, never crossed
EXIT_LENGTH_M = 60.0
GOVERN_MAX_M = 50.0
STOP_SLACK_M = 2.0  # a TE up to 2 m before a stop position (e.g. at the stop line) governs the lane ending there
RANGE_X_M = (-50.0, 50.0)
RANGE_Y_M = 25.0


@dataclass(frozen=True, eq=False)
class SampleLane:
    lane_id: int
    points_road_m: np.ndarray  # (POINTS_PER_LANE, 3), driving order
    is_connector: bool
    main_road: bool  # a segment of the ego's road (the lanes TEs can govern)


@dataclass(frozen=True, eq=False)
class LaneNetwork:
    lanes: tuple[SampleLane, ...]
    lclc: tuple[tuple[int, int], ...]  # (from_lane_id, to_lane_id)
    governs: tuple[Optional[int], ...]  # per scene TE (index into SceneWorld.tes): the lane it governs


def _straight(x0: float, x1: float, y: float = 0.0) -> np.ndarray:
    xs = np.linspace(x0, x1, POINTS_PER_LANE)
    return np.stack([xs, np.full_like(xs, y), np.zeros_like(xs)], axis=1)


def _turn(x0: float, radius: float, side: float) -> np.ndarray:
    phi = np.linspace(0.0, 0.5 * np.pi, POINTS_PER_LANE)
    return np.stack([x0 + radius * np.sin(phi), side * radius * (1.0 - np.cos(phi)), np.zeros_like(phi)], axis=1)


def find_intersection(scene: SceneWorld, cam_x: np.ndarray, rng: np.random.Generator) -> Optional[Intersection]:
    """A cross street that fits the scene's layout (see the module docstring), or None."""
    lo = np.array([g.aabb_road_m[0] for g in scene.groups]).reshape(-1, 3)
    hi = np.array([g.aabb_road_m[1] for g in scene.groups]).reshape(-1, 3)
    xs = np.arange(cam_x[-1] + STOP_AHEAD_M[0], cam_x[-1] + STOP_AHEAD_M[1], 0.5)
    if xs.size == 0:
        return None
    c0 = xs[:, None] - CORRIDOR_MARGIN_M
    c1 = xs[:, None] + CROSS_WIDTH_M + CORRIDOR_MARGIN_M
    overlap = (lo[None, :, 0] < c1) & (hi[None, :, 0] > c0)
    left_free = ~np.any(overlap & (hi[None, :, 1] > CORRIDOR_SIDE_Y_M), axis=1)
    right_free = ~np.any(overlap & (lo[None, :, 1] < -CORRIDOR_SIDE_Y_M), axis=1)
    both = np.nonzero(left_free & right_free)[0]
    one = np.nonzero(left_free ^ right_free)[0]
    pool = both if both.size else one
    if pool.size == 0:
        return None
    k = int(pool[rng.integers(pool.size)])
    return Intersection(float(xs[k]), CROSS_WIDTH_M, bool(left_free[k]), bool(right_free[k]))


def _nodes(
    scene: SceneWorld, cam_x: np.ndarray, rng: np.random.Generator, intersection: Optional[Intersection]
) -> tuple[list[float], list[float]]:
    """Segment boundaries along the ego lane: before the stop line (or all) and after the intersection."""
    x0, x_end = float(cam_x[0] - LANES_BEHIND_M), float(cam_x[-1] + LANES_AHEAD_M)
    road_SE3_world = scene.road_SE3_world
    xs_te = sorted(float(road_SE3_world.transform_points(t.face_center_world_m)[0]) for t in scene.tes)
    stops = []  # a stop position STOP_BEFORE_TE_M before each cluster of TEs
    start = None
    for k, x in enumerate(xs_te):
        if k == 0 or x - xs_te[k - 1] > TE_CLUSTER_GAP_M or x - start > TE_CLUSTER_SPAN_M:
            start = x
            stops.append(x - STOP_BEFORE_TE_M)
    fixed = [x0]
    if intersection is not None:
        lo, hi = intersection.stop_x_m - MIN_SEGMENT_M, intersection.stop_x_m + intersection.width_m + TE_CLUSTER_GAP_M
        stops = [x for x in stops if not lo <= x <= hi]  # TEs there govern the approach (far-side signals)
    for x in stops:
        if x - fixed[-1] >= MIN_SEGMENT_M:
            fixed.append(x)
    if intersection is not None:
        a = intersection.stop_x_m
        b = a + intersection.width_m
        before = [x for x in fixed if x <= a - MIN_SEGMENT_M] + [a]
        after = [b] + [x for x in fixed if x >= b + MIN_SEGMENT_M]
    else:
        before, after = fixed, []

    def filled(points: list[float], last: Optional[float]) -> list[float]:
        """The nodes with fillers in gaps over 45 m; a filler never lands within 8 m before a
        stop position (which would leave the TEs behind it mid-segment)."""
        out = [points[0]]
        for x in points[1:] + ([last] if last is not None else []):
            while x - out[-1] > NODE_SPACING_M[1]:
                out.append(out[-1] + min(rng.uniform(*NODE_SPACING_M), x - out[-1] - MIN_SEGMENT_M))
            out.append(x)
        return out

    if intersection is None:
        return filled(before, x_end), []
    return filled(before, None), filled(after, x_end)


def build_lanes(
    scene: SceneWorld, cam_x: np.ndarray, rng: np.random.Generator, intersection: Optional[Intersection]
) -> LaneNetwork:
    before, after = _nodes(scene, cam_x, rng, intersection)
    lanes: list[SampleLane] = []
    lclc: list[tuple[int, int]] = []

    def add(points: np.ndarray, connector: bool, main: bool) -> int:
        lane_id = LANE_ID_BASE + len(lanes)
        lanes.append(SampleLane(lane_id, points, connector, main))
        return lane_id

    prev = None
    for a, b in zip(before[:-1], before[1:]):
        lid = add(_straight(a, b), False, True)
        if prev is not None:
            lclc.append((prev, lid))
        prev = lid
    if intersection is not None:
        approach = prev
        xs, w = intersection.stop_x_m, intersection.width_m
        straight_id = add(_straight(xs, xs + w), True, True)
        lclc.append((approach, straight_id))
        for side, enabled, radius in (
            (1.0, intersection.left, 0.5 * w + LANE_LINE_Y_M),
            (-1.0, intersection.right, 0.5 * w - LANE_LINE_Y_M),
        ):
            if not enabled:
                continue
            turn = _turn(xs, radius, side)
            turn_id = add(turn, True, False)
            lclc.append((approach, turn_id))
            end = turn[-1]
            exit_pts = np.stack(
                [
                    np.full(POINTS_PER_LANE, end[0]),
                    np.linspace(end[1], side * EXIT_LENGTH_M, POINTS_PER_LANE),
                    np.zeros(POINTS_PER_LANE),
                ],
                axis=1,
            )
            exit_id = add(exit_pts, False, False)
            lclc.append((turn_id, exit_id))
        prev = straight_id
        for a, b in zip(after[:-1], after[1:]):
            lid = add(_straight(a, b), False, True)
            lclc.append((prev, lid))
            prev = lid

    governable = [(l.points_road_m[-1, 0], l.lane_id) for l in lanes if l.main_road and not l.is_connector]
    governs: list[Optional[int]] = []
    road_SE3_world = scene.road_SE3_world
    for te in scene.tes:
        x_te = float(road_SE3_world.transform_points(te.face_center_world_m)[0])
        ends = [(end_x, lid) for end_x, lid in governable if end_x <= x_te + STOP_SLACK_M]
        if ends:
            end_x, lid = max(ends)
            governs.append(lid if x_te - end_x <= GOVERN_MAX_M else None)
        else:
            governs.append(None)
    return LaneNetwork(tuple(lanes), tuple(lclc), tuple(governs))


def frame_annotation(network: LaneNetwork, road_SE3_ego_cam: SE3, te_indices: list[int]) -> dict:
    """``lane_centerline``, ``topology_lclc``, ``topology_lcte`` of one frame (see the module docstring).

    ``te_indices`` are the scene TE indices of the frame's annotated TEs, in their list order.
    """
    ego_SE3_road = road_SE3_ego_cam.inverse()
    chosen = []
    for lane in network.lanes:
        pts = ego_SE3_road.transform_points(lane.points_road_m)
        inside = (pts[:, 0] >= RANGE_X_M[0]) & (pts[:, 0] <= RANGE_X_M[1]) & (np.abs(pts[:, 1]) <= RANGE_Y_M)
        if inside.any():
            chosen.append((lane, pts))
    index = {lane.lane_id: i for i, (lane, _) in enumerate(chosen)}
    m = len(chosen)
    lclc = [[0] * m for _ in range(m)]
    for a, b in network.lclc:
        if a in index and b in index:
            lclc[index[a]][index[b]] = 1
    lcte = [[0] * len(te_indices) for _ in range(m)]
    for k, te_index in enumerate(te_indices):
        lid = network.governs[te_index]
        if lid is not None and lid in index:
            lcte[index[lid]][k] = 1
    centerlines = [
        {
            "id": lane.lane_id,
            "points": np.asarray(pts, dtype=np.float64).round(4).tolist(),
            "is_intersection_or_connector": lane.is_connector,
        }
        for lane, pts in chosen
    ]
    return {"lane_centerline": centerlines, "topology_lclc": lclc, "topology_lcte": lcte}
