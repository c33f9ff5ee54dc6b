"""The robust fusion rule on the hard cases with a known answer, against the reference rule.

Each case is a box of a real element seen by a 1266 px focal-length camera, with the LiDAR
points of the surfaces in it placed where they would project: the element's own in its
footprint, a wall behind around it, a pole as a thin strip, a vehicle over part of the box.
"""

from __future__ import annotations

import numpy as np
import pytest

from te_label.stages.lift.fuse import FusionParams, fuse_reference, fuse_robust
from te_label.stages.lift.robust import (
    QUALITY_LIDAR,
    QUALITY_LIDAR_AMBIGUOUS,
    QUALITY_MONO,
    QUALITY_MONO_FALLBACK,
    BoxContext,
    _score_numpy,
    _score_small,
    split_surfaces,
)
from te_label.stages.lift.uncertainty import CALIBRATION, range_bin

F_PX = 1266.0
CX, CY = 800.0, 450.0
PRIOR = {"traffic_light": 0.90, "road_sign": 0.75}


def _box(width_m: float, height_m: float, depth_m: float) -> tuple[float, float, float, float]:
    w, h = width_m * F_PX / depth_m, height_m * F_PX / depth_m
    return (CX - w / 2 - 1.0, CY - h / 2 - 1.0, CX + w / 2 + 1.0, CY + h / 2 + 1.0)  # 1 px loose


def _size_prior(box, kind: str) -> float:
    w, h = box[2] - box[0], box[3] - box[1]
    return F_PX * PRIOR[kind] / max(w, h)


def _at(box, fu: np.ndarray, fv: np.ndarray) -> np.ndarray:
    """Pixels at fractions (0..1) of the box."""
    x0, y0, x1, y1 = box
    return np.stack([x0 + fu * (x1 - x0), y0 + fv * (y1 - y0)], axis=1)


def _case(parts, box, kind, rng):
    depths, uv = [], []
    for depth_m, pix in parts:
        depths.append(depth_m + rng.normal(0.0, 0.02, len(pix)))
        uv.append(pix)
    depths, uv = np.concatenate(depths), np.concatenate(uv)
    ctx = BoxContext(box, uv, F_PX, F_PX, kind, 0.30)
    return depths, ctx


def _both(depths, ctx):
    ref = _size_prior(ctx.box_px, ctx.kind)
    return fuse_reference(depths, ref, FusionParams()), fuse_robust(depths, ref, FusionParams(method="robust"), context=ctx), ref


def test_element_in_front_of_a_wall_1_5_m_behind():
    rng = np.random.default_rng(0)
    z = 30.0
    box = _box(0.42, 1.17, z)  # a 300 mm 3-lamp head 1.3x the prior's length: the reference is 23 m
    own = _at(box, np.array([0.45, 0.55, 0.5]), np.array([0.3, 0.5, 0.7]))
    wall = _at(
        box,
        np.array([0.02, 0.98, 0.03, 0.97, 0.01, 0.99, 0.5, 0.5, 0.02, 0.98]),
        np.array([0.02, 0.03, 0.97, 0.98, 0.5, 0.5, 0.01, 0.99, 0.3, 0.7]),
    )
    depths, ctx = _case([(z, own), (z + 1.5, wall)], box, "traffic_light", rng)
    ref_rule, robust, ref = _both(depths, ctx)
    assert ref < 0.8 * z
    assert abs(ref_rule.depth_m - z) > 5.0  # the fixed 20% tolerance rejects the element's own surface
    assert robust.source == "lidar" and abs(robust.depth_m - z) < 0.05
    assert robust.error_bound_90_m is not None and robust.error_bound_90_m < 1.5


def test_a_pole_through_the_box():
    rng = np.random.default_rng(1)
    z = 25.0
    box = _box(0.9, 0.9, z)  # a 900 mm disc: the reference says 20.8 m
    own = _at(box, np.array([0.4, 0.6, 0.5]), np.array([0.45, 0.55, 0.3]))
    pole = _at(box, np.full(7, 0.52), np.linspace(0.0, 1.0, 7))  # a street-lamp pole 2 m in front, top to bottom
    depths, ctx = _case([(z, own), (z - 2.0, pole)], box, "road_sign", rng)
    ref_rule, robust, _ = _both(depths, ctx)
    assert abs(ref_rule.depth_m - (z - 2.0)) < 0.1  # closest to the reference: the pole
    assert robust.source == "lidar" and abs(robust.depth_m - z) < 0.05


def test_a_vehicle_partly_in_front():
    rng = np.random.default_rng(2)
    z = 40.0
    box = _box(0.42, 1.06, z)  # a 300 mm head: the reference says 34 m
    own = _at(box, np.array([0.5, 0.45, 0.55]), np.array([0.2, 0.35, 0.45]))
    truck = _at(box, np.array([0.1, 0.3, 0.5, 0.7, 0.9, 0.2, 0.5, 0.8]), np.array([0.8, 0.85, 0.9, 0.85, 0.8, 0.97, 0.99, 0.97]))
    depths, ctx = _case([(z, own), (z - 12.0, truck)], box, "traffic_light", rng)
    _, robust, _ = _both(depths, ctx)
    assert robust.source == "lidar" and abs(robust.depth_m - z) < 0.05


def test_a_sign_twice_the_prior():
    rng = np.random.default_rng(3)
    z = 30.0
    box = _box(1.5, 1.5, z)  # a 1.5 m disc: the size prior says 15 m
    own = _at(box, np.array([0.3, 0.5, 0.7, 0.4, 0.6, 0.5]), np.array([0.4, 0.3, 0.45, 0.6, 0.65, 0.5]))
    corners = _at(
        box, np.array([0.03, 0.97, 0.04, 0.96, 0.02, 0.98, 0.05, 0.95]), np.array([0.03, 0.04, 0.97, 0.96, 0.1, 0.1, 0.9, 0.9])
    )
    depths, ctx = _case([(z, own), (z + 15.0, corners)], box, "road_sign", rng)
    ref_rule, robust, ref = _both(depths, ctx)
    assert ref == pytest.approx(15.0, rel=0.05)
    assert ref_rule.source == "mono" and abs(ref_rule.depth_m - z) > 10.0
    assert robust.source == "lidar" and abs(robust.depth_m - z) < 0.05


def test_fallback_and_quality_say_what_happened():
    box = _box(0.42, 1.06, 30.0)
    ref = _size_prior(box, "traffic_light")
    # no point: the reference, quality mono, a bound from the prior's spread
    out = fuse_robust(np.zeros(0), ref, FusionParams(), context=BoxContext(box, np.zeros((0, 2)), F_PX, F_PX, "traffic_light"))
    assert out.source == "mono" and out.quality == QUALITY_MONO and out.depth_m == ref
    assert 0.4 * ref < out.error_bound_90_m < 0.9 * ref
    # only points 3 m away: at that depth the box is a 0.1 m object, not a light
    uv = _at(box, np.array([0.5, 0.4]), np.array([0.5, 0.6]))
    out = fuse_robust(np.array([3.0, 3.05]), ref, FusionParams(), context=BoxContext(box, uv, F_PX, F_PX, "traffic_light"))
    assert out.source == "mono" and out.quality == QUALITY_MONO_FALLBACK and out.depth_m == ref and out.lidar_depth_m == 3.05
    # two plausible surfaces with a close score: ambiguous, and the bound covers the other one
    uv = _at(box, np.array([0.5, 0.5, 0.5, 0.5]), np.array([0.3, 0.4, 0.6, 0.7]))
    out = fuse_robust(
        np.array([30.0, 30.0, 32.0, 32.0]), ref, FusionParams(), context=BoxContext(box, uv, F_PX, F_PX, "traffic_light")
    )
    # the other surface's distance (2 m) enters the bound before its range bin's calibration factor
    assert out.quality == QUALITY_LIDAR_AMBIGUOUS
    assert out.error_bound_90_m >= 2.0 * CALIBRATION[("lidar", range_bin(out.depth_m))]
    uv = _at(box, np.array([0.5, 0.5, 0.5]), np.array([0.3, 0.5, 0.7]))
    out = fuse_robust(
        np.array([30.0, 30.01, 29.99]), ref, FusionParams(), context=BoxContext(box, uv, F_PX, F_PX, "traffic_light")
    )
    assert out.quality == QUALITY_LIDAR and out.error_bound_90_m < 0.3
    with pytest.raises(ValueError):
        fuse_robust(np.zeros(0), ref, FusionParams())  # no context


def test_surfaces_split_by_depth_gaps_and_both_scorers_agree():
    assert [list(s) for s in split_surfaces(np.array([30.0, 10.0, 30.2, 10.1, 31.5]))] == [[1, 3], [0, 2], [4]]
    rng = np.random.default_rng(4)
    for t in range(200):
        n = int(rng.integers(1, 40))
        z = np.concatenate([rng.normal(30, 0.05, n // 2 + 1), rng.normal(rng.uniform(20, 40), 0.05, n - n // 2 - 1)])
        x0, y0 = rng.uniform(0, 500, 2)
        w, h = rng.uniform(3, 60, 2)
        uv = np.stack([rng.uniform(x0, x0 + w, z.size), rng.uniform(y0, y0 + h, z.size)], 1)
        ctx = BoxContext((x0, y0, x0 + w, y0 + h), uv, F_PX, F_PX, ("traffic_light", "road_sign")[t % 2])
        a, b = _score_small(z.tolist(), uv.tolist(), 28.0, ctx), _score_numpy(z, 28.0, ctx)
        assert len(a) == len(b)
        for p, q in zip(a, b):
            assert (p.num_points, p.num_in_footprint, p.plausible) == (q.num_points, q.num_in_footprint, q.plausible)
            assert p.depth_m == pytest.approx(q.depth_m, abs=1e-9) and p.score == pytest.approx(q.score, abs=1e-9)
            assert p.depth_spread_m == pytest.approx(q.depth_spread_m, abs=1e-9)


def test_a_detectors_box_centre_error_widens_the_lateral_bound():
    # the bound's lateral term is the box centre's error at the element's depth: 1 px for an annotation,
    # and a detector's share of the box's long side on top (in quadrature); the depth term is untouched
    from te_label.stages.lift import uncertainty
    from te_label.stages.lift.robust import BoxContext

    box = (100.0, 100.0, 140.0, 180.0)  # long side 80 px
    assert uncertainty.box_center_sigma_px(box) == pytest.approx(uncertainty.BOX_CENTER_SIGMA_PX)
    assert uncertainty.box_center_sigma_px(box, 0.05) == pytest.approx(np.hypot(1.0, 4.0))

    def bound(sigma_px: float) -> float:
        ctx = BoxContext(box, np.zeros((0, 2)), 1000.0, 1000.0, "traffic_light", 0.3, 1.0, sigma_px)
        return uncertainty.lidar_bound_m(40.0, 0.0, 20, [], 40.0, ctx)

    z90, f = uncertainty.Z90, uncertainty.CALIBRATION[("lidar", uncertainty.range_bin(40.0))]
    along = z90 * uncertainty.LIDAR_FLOOR_M
    for sigma_px in (1.0, np.hypot(1.0, 4.0)):
        assert bound(sigma_px) == pytest.approx(f * np.hypot(along, z90 * sigma_px * 40.0 / 1000.0))
