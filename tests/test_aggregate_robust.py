"""Aggregation robust to wrong observations: votes not point counts, inconsistent tracks flagged, 90% bounds."""

import numpy as np
from test_aggregate_estimate import CFG, TARGET, _obs

from te_label.runs.aggregate.estimate import estimate_track
from te_label.runs.aggregate.records import METHOD_LIDAR, QUALITY_INCONSISTENT, QUALITY_MONO, QUALITY_OK, QUALITY_SINGLE


def _lidar(index, origin, depth_along_m=None, sigma_m=0.05):
    o = _obs(index, origin, depth_along_m, lidar=True)
    o.sigma_along_m = o.sigma_consensus_m = sigma_m
    return o


def _origins(n):
    return [np.array([30.0 + 4.0 * k, 0.0, 1.5]) for k in range(n)]


def _range(o):
    return float(np.linalg.norm(TARGET - o))


def test_a_precise_wrong_surface_does_not_outvote_agreeing_frames():
    # three frames see the element (one point each); one frame sees the wall 6 m behind with many points
    org = _origins(4)
    obs = [_lidar(k, org[k], sigma_m=0.08) for k in range(3)] + [_lidar(3, org[3], _range(org[3]) + 6.0, sigma_m=0.02)]
    e = estimate_track(obs, CFG)
    assert e.method == METHOD_LIDAR and np.linalg.norm(e.position_world_m - TARGET) < 0.1
    assert 3 in e.outliers and e.quality == QUALITY_OK
    assert e.error_bound_90_m > np.linalg.norm(e.position_world_m - TARGET)


def _straight_at_target(n):
    """Camera centres on the line to TARGET: every ray is the same line (no parallax), nothing but depths decides."""
    start = np.array([30.0, 0.0, 1.5])
    u = (TARGET - start) / np.linalg.norm(TARGET - start)
    return [start + 4.0 * k * u for k in range(n)]


def test_monocular_depths_break_a_tie_and_a_tie_is_flagged():
    org = _straight_at_target(6)  # with parallax the rays would settle it (test_aggregate_rays.py)
    wall = [_lidar(k, org[k], _range(org[k]) + 8.0, sigma_m=0.02) for k in (0, 1)]
    own = [_lidar(k, org[k], sigma_m=0.08) for k in (2, 3)]
    # a good network's reference (5%): near the element, not the wall
    mono = [_obs(k, org[k], 1.03 * _range(org[k]), mono_rel=0.05) for k in (4, 5)]
    e = estimate_track(wall + own + mono, CFG)
    assert np.linalg.norm(e.position_world_m - TARGET) < 0.1  # the monocular votes side with the element
    assert e.quality == QUALITY_INCONSISTENT  # but two frames said otherwise: flagged, not trusted
    assert e.error_bound_90_m >= 7.0  # the bound covers the rejected surface


def test_quality_of_single_and_mono_tracks():
    org = _origins(3)
    assert estimate_track([_lidar(0, org[0])], CFG).quality == QUALITY_SINGLE
    mono = [_obs(k, org[k], 1.2 * _range(org[k])) for k in range(3)]
    for o in mono:
        o.error_bound_90_m = 0.5 * o.range_m
    e = estimate_track(mono, CFG)
    assert e.quality == QUALITY_MONO
    # the size prior's bias is shared by every frame: the bound is no tighter than the best single frame
    assert e.error_bound_90_m >= min(o.error_bound_90_m for o in mono)
