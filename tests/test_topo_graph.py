"""Ego-centric extraction, direction words, the sentence and geometric association on hand-built graphs."""

from __future__ import annotations

import math

import numpy as np
import pytest

from te_label.stages.topo.association import AssociationParams, TEPosition, agreement, associate
from te_label.stages.topo.graph import Lane, LaneGraph, LCTEEdge, TEInfo, direction_word, extract, find_ego_lane
from te_label.stages.topo.sentence import NO_LANE, topology_sentence

# The method's example sentence (issue 5), where backticks mark the filled slots (not part of it).
REFERENCE_EXAMPLE = (
    "There are a green traffic_light, a green traffic_light ahead controlling the current ego-lane, "
    "which connects 1 straight centerline."
)


def straight(lane_id: str, x0: float, x1: float, y: float = 0.0, n: int = 11) -> Lane:
    xs = np.linspace(x0, x1, n)
    return Lane(lane_id, np.stack([xs, np.full(n, y), np.zeros(n)], axis=1))


def arc(lane_id: str, x0: float, radius: float, left: bool, n: int = 11, sweep_deg: float = 90.0) -> Lane:
    """A turn starting at (x0, 0) heading +x, turning left (+y) or right by ``sweep_deg``."""
    phi = np.radians(np.linspace(0.0, sweep_deg, n))
    side = 1.0 if left else -1.0
    pts = np.stack([x0 + radius * np.sin(phi), side * radius * (1 - np.cos(phi)), np.zeros(n)], axis=1)
    return Lane(lane_id, pts, is_intersection_or_connector=True)


def ann(lane_id: str, te_id: str) -> LCTEEdge:
    return LCTEEdge(lane_id, te_id, "annotation")


def intersection_graph(tes=(), lcte=()) -> LaneGraph:
    lanes = (
        straight("ego", -20.0, 0.0),
        straight("far", 10.0, 40.0),
        arc("L", 0.0, 6.0, left=True),
        arc("R", 0.0, 3.0, left=False),
        Lane("S", np.array([[0.0, 0, 0], [10.0, 0, 0]]), True),
    )
    lclc = (("ego", "S"), ("ego", "L"), ("ego", "R"), ("S", "far"))
    return LaneGraph(lanes, lclc, tuple(tes), tuple(lcte))


def test_reference_example_byte_identical():
    g = LaneGraph(
        (straight("a", -15, 5), straight("b", 5, 40)),
        (("a", "b"),),
        (TEInfo("0", 2), TEInfo("1", 2)),
        (ann("a", "0"), ann("b", "1")),
    )
    sub = extract(g)
    assert sub.ego_lane_id == "a" and [c.lane_id for c in sub.connected] == ["b"]
    assert [c.direction for c in sub.connected] == ["straight"]
    assert topology_sentence(sub).encode() == REFERENCE_EXAMPLE.encode()


def test_straight_left_right_at_an_intersection():
    sub = extract(intersection_graph())
    by_id = {c.lane_id: c for c in sub.connected}
    assert sub.ego_lane_id == "ego" and set(by_id) == {"S", "L", "R"}  # depth 1: "far" is two hops away
    assert by_id["S"].direction == "straight" and abs(by_id["S"].heading_change_deg) < 1
    # end headings are chords over the last quarter of a short turn: within 12 degrees of the tangent
    assert by_id["L"].direction == "left" and by_id["L"].heading_change_deg == pytest.approx(90, abs=12)
    assert by_id["R"].direction == "right" and by_id["R"].heading_change_deg == pytest.approx(-90, abs=12)
    assert all(c.hops == 1 for c in sub.connected)
    assert topology_sentence(sub) == (
        "There is no traffic element controlling the current ego-lane, which connects 3 straight, left and right centerline."
    )
    deeper = extract(intersection_graph(), max_depth=2)
    assert {c.lane_id: c.hops for c in deeper.connected} == {"S": 1, "L": 1, "R": 1, "far": 2}


def test_lane_with_two_successors():
    g = LaneGraph(
        (straight("ego", -10, 0), straight("S", 0, 30), arc("L", 0.0, 8.0, left=True)),
        (("ego", "S"), ("ego", "L")),
        (TEInfo("t", 1),),
        (ann("ego", "t"),),
    )
    sub = extract(g)
    assert [c.lane_id for c in sub.connected] == ["S", "L"]
    assert topology_sentence(sub) == (
        "There are a red traffic_light ahead controlling the current ego-lane, which connects 2 straight and left centerline."
    )


def test_several_lights_and_a_sign_in_frame_order():
    tes = (TEInfo("a", 2), TEInfo("b", 1), TEInfo("c", 8), TEInfo("d", 3), TEInfo("e", 5))
    lcte = (ann("L", "c"), ann("ego", "a"), ann("S", "b"), ann("far", "d"), ann("ego", "c"))  # d: two hops; e: no edge
    sub = extract(intersection_graph(tes, lcte))
    assert [g.te_id for g in sub.governing] == ["a", "b", "c"]
    assert {g.te_id: g.lane_id for g in sub.governing} == {"a": "ego", "b": "S", "c": "ego"}  # the ego lane first
    assert topology_sentence(sub) == (
        "There are a green traffic_light, a red traffic_light, a no_right_turn road_sign ahead controlling the current "
        "ego-lane, which connects 3 straight, left and right centerline."
    )
    assert [g.te_id for g in extract(intersection_graph(tes, lcte), max_depth=2).governing] == ["a", "b", "c", "d"]


def test_no_te_no_connected_no_lane_wordings():
    only = LaneGraph((straight("x", -5, 20),))
    assert (
        topology_sentence(extract(only))
        == "There is no traffic element controlling the current ego-lane, which connects no centerline."
    )
    lit = LaneGraph((straight("x", -5, 20),), (), (TEInfo("0", 0),), (ann("x", "0"),))
    assert (
        topology_sentence(extract(lit))
        == "There are a unknown traffic_light ahead controlling the current ego-lane, which connects no centerline."
    )
    nolane = LaneGraph((), (), (TEInfo("0", 2),), ())
    sub = extract(nolane)
    assert (
        sub.ego_lane_id is None
        and not sub.has_lanes
        and topology_sentence(sub) == NO_LANE == "There is no lane centerline around the ego vehicle."
    )
    unknown = LaneGraph((), (), (TEInfo("7", 1),), (ann("12:-1", "7"),), lane_graph_known=False, ego_lane_hint="12:-1")
    sub = extract(unknown)
    assert sub.ego_lane_id == "12:-1" and sub.ego_lane_distance_m is None
    assert topology_sentence(sub) == "There are a red traffic_light ahead controlling the current ego-lane."


def test_ego_lane_is_the_nearest_centerline():
    lanes = (straight("left", -30, 30, y=3.5), straight("mine", -30, 30, y=-0.4), straight("behind", -80, -31, y=0.0))
    found = find_ego_lane(lanes)
    assert found[0] == "mine" and found[1] == pytest.approx(0.4)
    # the ego stands on the node where "a" ends and "b" begins: the lane heading along +x wins the tie
    a = straight("a", -20, 0)
    cross = Lane("cross", np.array([[0.0, 0, 0], [0.0, 20.0, 0]]))
    assert find_ego_lane((cross, a))[0] == "a"
    # distance to the segments, not only to the polyline's points
    sparse = Lane("sparse", np.array([[-50.0, 1.0, 0], [50.0, 1.0, 0]]))
    assert find_ego_lane((sparse, straight("dense_far", -5, 5, y=2.0)))[0] == "sparse"


@pytest.mark.parametrize(
    "change,word",
    [
        (0.0, "straight"),
        (29.9, "straight"),
        (-30.0, "straight"),
        (30.1, "left"),
        (-31.0, "right"),
        (90.0, "left"),
        (-120.0, "right"),
        (180.0, "left"),
    ],
)
def test_direction_threshold(change, word):
    assert direction_word(change) == word


def test_slight_bend_stays_straight_and_threshold_is_configurable():
    g = LaneGraph((straight("ego", -10, 0), arc("bend", 0.0, 40.0, left=True, sweep_deg=20.0)), (("ego", "bend"),))
    sub = extract(g)
    assert sub.connected[0].direction == "straight" and sub.connected[0].heading_change_deg == pytest.approx(19, abs=3)
    assert extract(g, straight_threshold_deg=10.0).connected[0].direction == "left"


def test_geometric_association_rule():
    approach = straight("approach", -40, 20)
    upstream = straight("upstream", -80, -40)
    connector = Lane("conn", np.array([[20.0, 0, 0], [28.0, 0, 0]]), True)
    cross = Lane("cross_in", np.array([[24.0, 40.0, 0], [24.0, 5.0, 0]]))  # heading -y towards the intersection
    exit_lane = straight("exit", 28, 80)
    lanes = (upstream, approach, connector, cross, exit_lane)
    tes = [
        TEPosition("far_side", (30.0, 5.0)),  # beyond the stop line at x=20, on the right kerb
        TEPosition("too_wide", (30.0, 25.0)),  # 25 m to the side
        TEPosition("mid_block", (10.0, -6.0)),
    ]  # the approach ends after it: governs the upstream lane
    edges = associate(lanes, tes)
    got = {(e.lane_id, e.te_id) for e in edges}
    assert got == {("approach", "far_side"), ("upstream", "mid_block")}
    assert all(0 < e.score <= 1 and e.source == "geometric" for e in edges)
    # the cross street's lane would need the TE to face +y; with that facing it wins instead
    facing = associate(lanes, [TEPosition("cross_light", (30.0, 3.0), facing_xy=(0.0, 1.0))])
    assert {(e.lane_id, e.te_id) for e in facing} == {("cross_in", "cross_light")}
    with_conn = associate(lanes, tes[:1], AssociationParams(include_connectors=True))
    assert {e.lane_id for e in with_conn} == {"conn"}  # its end (x=28) is the stop position nearest before the TE
    tp, fp, fn = agreement(
        edges,
        [
            LCTEEdge("approach", "far_side", "annotation"),
            LCTEEdge("exit", "mid_block", "annotation"),
            LCTEEdge("exit", "unlifted", "annotation"),
        ],
        {"far_side", "too_wide", "mid_block"},
    )
    assert (tp, fp, fn) == (1, 1, 1)


def test_malformed_lane_is_refused():
    with pytest.raises(ValueError, match="lane 'x'"):
        Lane("x", np.zeros((1, 3)))
    with pytest.raises(ValueError, match="duplicate lane id"):
        LaneGraph((straight("a", 0, 1), straight("a", 1, 2)))
    assert math.isfinite(straight("a", 0, 1).end_heading_rad())
