"""Every observation's ray in the robust fit: triangulation where parallax allows, known answers (issue 12, item 4)."""

import numpy as np
from test_aggregate_estimate import CFG, TARGET, _obs

from te_label.runs.aggregate.estimate import Z90, estimate_track
from te_label.runs.aggregate.records import (
    METHOD_LIDAR,
    METHOD_TRIANGULATED,
    QUALITY_INCONSISTENT,
    QUALITY_MONO,
    QUALITY_OK,
)


def _range(origin):
    return float(np.linalg.norm(TARGET - np.asarray(origin, dtype=float)))


def _lidar(index, origin, depth_m, sigma_m=0.1):
    o = _obs(index, origin, depth_m, lidar=True)
    o.sigma_along_m = o.sigma_consensus_m = sigma_m
    return o


def _drive_by(n, x0=20.0, step_m=6.0):
    """Camera centres along the road (x), the element 3 m to the side and 3.5 m up: the bearing changes."""
    return [np.array([x0 + step_m * k, 0.0, 1.5]) for k in range(n)]


def _straight_at_target(n):
    start = np.array([30.0, 0.0, 1.5])
    u = (TARGET - start) / np.linalg.norm(TARGET - start)
    return [start + 5.0 * k * u for k in range(n)]


def test_biased_lidar_depths_lose_to_rays_that_meet_at_the_truth():
    # every frame's LiDAR depth is the wall 4 m behind the element (consistent, precise), but the box centres' rays,
    # seen while driving by (parallax 3.6 degrees), all pass through the element
    obs = [_lidar(k, o, _range(o) + 4.0) for k, o in enumerate(_drive_by(8))]
    e = estimate_track(obs, CFG)
    single = min(np.linalg.norm(o.p_world - TARGET) for o in obs)
    assert single > 3.9
    assert np.linalg.norm(e.position_world_m - TARGET) < 0.1, e.position_world_m
    assert e.method == METHOD_TRIANGULATED and e.quality == QUALITY_MONO
    assert set(e.outliers) == set(range(8)) and e.num_lidar_supporting == 0  # their depths, not their rays
    assert e.parallax_deg > 3.0
    assert e.error_bound_90_m >= np.linalg.norm(e.position_world_m - TARGET)


def test_without_parallax_the_rays_cannot_tell_and_the_lidar_depths_decide():
    # the same wall, the camera driving straight at the element: every ray is one line, no triangulation
    obs = [_lidar(k, o, _range(o) + 4.0) for k, o in enumerate(_straight_at_target(8))]
    e = estimate_track(obs, CFG)
    assert e.method == METHOD_LIDAR and e.num_lidar_supporting == 8
    assert abs(np.linalg.norm(e.position_world_m - TARGET) - 4.0) < 0.1  # the limit of any aggregation: stated here


def test_mono_rays_support_a_lidar_fit_and_tighten_it_across():
    org = _drive_by(9)
    lidar = [_lidar(k, org[k], _range(org[k]), sigma_m=0.05) for k in (0, 4, 8)]
    mono = [_obs(k, org[k], 1.3 * _range(org[k])) for k in (1, 2, 3, 5, 6, 7)]  # sizes 30% off: depths far off
    alone = estimate_track(lidar, CFG)
    both = estimate_track(lidar + mono, CFG)
    assert both.method == METHOD_LIDAR and both.quality == QUALITY_OK
    assert {1, 2, 3, 5, 6, 7} <= set(both.supporting)  # their rays
    assert np.linalg.norm(both.position_world_m - TARGET) < 0.02
    assert np.linalg.eigvalsh(both.cov_m2).max() < np.linalg.eigvalsh(alone.cov_m2).max()


def test_a_wrong_surface_repeated_in_most_frames_loses_to_the_one_the_rays_confirm():
    # an occluder plane 8 m in front of the element: 5 frames pick it (their points lie on it, where each ray
    # crosses it), 2 frames pick the element; votes by count alone would choose the occluder
    org = _drive_by(7)
    obs = []
    for k, o in enumerate(org):
        d = (TARGET - o) / _range(o)
        occluder_depth = (TARGET[0] - 8.0 - o[0]) / d[0]  # where the ray crosses the plane x = TARGET_x - 8
        obs.append(_lidar(k, o, _range(o) if k in (1, 5) else occluder_depth))
    e = estimate_track(obs, CFG)
    assert np.linalg.norm(e.position_world_m - TARGET) < 0.1
    assert set(e.outliers) == {0, 2, 3, 4, 6} and e.method == METHOD_LIDAR


def test_a_true_tie_is_flagged_and_the_bound_reaches_past_the_rival():
    # no parallax, two frames on the element, two on a wall 2 m behind, equally precise, no monocular help
    org = _straight_at_target(4)
    obs = [_lidar(k, org[k], _range(org[k]) + (2.0 if k in (0, 2) else 0.0), sigma_m=0.1) for k in range(4)]
    for o in obs:
        o.has_reference = False
    e = estimate_track(obs, CFG)
    assert e.quality == QUALITY_INCONSISTENT
    err = np.linalg.norm(e.position_world_m - TARGET)
    assert err < 0.1 or abs(err - 2.0) < 0.1
    assert e.error_bound_90_m > 2.0 + Z90 * 0.05  # the rival's distance plus its own spread
    assert e.error_bound_90_m >= err


def test_monocular_depths_are_one_vote_and_do_not_outvote_a_lidar_depth():
    # one LiDAR depth on the element and eight monocular depths of an element 1.5x the prior (all 33% short),
    # the camera driving straight at it: the monocular depths agree with each other, not with the truth
    org = _straight_at_target(9)
    obs = [_lidar(0, org[0], _range(org[0]), sigma_m=0.2)]
    obs += [_obs(k, org[k], _range(org[k]) / 1.5) for k in range(1, 9)]
    e = estimate_track(obs, CFG)
    assert e.method == METHOD_LIDAR
    assert np.linalg.norm(e.position_world_m - TARGET) < 0.3


def test_two_rays_of_neighbouring_elements_crossing_near_the_cameras_are_not_a_triangulation():
    # an association error: two frames 5 m apart, each sees a different sign 60 m ahead (LiDAR on each); their rays
    # cross 12 m from the cameras, at a fifth of either reference depth: no point there, whichever depth is kept
    from te_label.runs.aggregate.estimate import Observation

    def obs(index, origin, element):
        origin, element = np.asarray(origin, dtype=float), np.asarray(element, dtype=float)
        r = float(np.linalg.norm(element - origin))
        return Observation(
            index=index, step=index, frame_index=index, te_index=0, time_s=0.5 * index, kind="road_sign",
            class_id=8, te_id=str(index), p_world=element, p_mono_world=element, origin_world=origin,
            dir_world=(element - origin) / r, range_m=r, is_lidar=True, sigma_perp_m=0.09, sigma_along_m=0.2,
            sigma_mono_m=0.15 * r, sigma_assoc_along_m=0.3 * r, sigma_consensus_m=0.2,
        )  # fmt: skip

    a, b = np.array([60.0, 10.0, 3.0]), np.array([60.0, -10.0, 3.0])
    e = estimate_track([obs(0, [0.0, -2.5, 3.0], a), obs(1, [0.0, 2.5, 3.0], b)], CFG)
    assert e.method == METHOD_LIDAR
    assert min(np.linalg.norm(e.position_world_m - a), np.linalg.norm(e.position_world_m - b)) < 0.01
    assert e.quality == QUALITY_INCONSISTENT and e.error_bound_90_m > 20.0


def test_a_view_of_the_neighbour_on_the_arm_is_split_off_into_a_track_of_its_own():
    from te_label.runs.aggregate.scene import AggregateStats, _split_missed, _Track

    obs = [_obs(k, [x, 0.0, 1.5]) for k, x in enumerate([30.0, 40.0, 50.0, 60.0, 70.0])]
    obs.append(_obs(5, [45.0, 0.0, 1.5], ray_offset_m=1.5))  # the light 1.5 m along the arm, in one frame
    track = _Track("traffic_light", obs, {o.step for o in obs}, estimate_track(obs, CFG))
    assert track.estimate.missed == (5,)
    stats = AggregateStats()
    tracks = _split_missed([track], CFG, stats)
    assert sorted(len(t.obs) for t in tracks) == [1, 5] and stats.split_observations == 1
    main = next(t for t in tracks if len(t.obs) == 5)
    assert np.linalg.norm(main.estimate.position_world_m - TARGET) < 0.05
    # a ray just outside its gate but within the association floor stays: the tail of this element's noise
    near = obs[:5] + [_obs(5, [45.0, 0.0, 1.5], ray_offset_m=0.1)]
    e_near = estimate_track(near, CFG)
    assert 5 in e_near.outliers and e_near.missed == ()


def test_a_view_whose_lidar_hit_an_occluder_rejoins_its_element_by_its_ray():
    """A pole 40 m in front of the light holds the only returns in the box in one frame: that view's
    point lies 40 m short on its ray, off the other views' rays, so association gives it a track of
    its own; its ray passes through the light's track, which it joins (its depth rejected)."""
    from dataclasses import replace

    from te_label.runs.aggregate.scene import AggregateStats, _associate, _rejoin_single_views, _Track

    cams = _drive_by(6, x0=20.0, step_m=8.0)
    good = [_lidar(k, c, _range(c)) for k, c in enumerate(cams) if k != 1]
    occluded = _lidar(1, cams[1], _range(cams[1]) - 40.0)
    plain = _associate(good + [occluded], replace(CFG, rejoin_single_views=False), AggregateStats())
    assert sorted(len(t.obs) for t in plain) == [1, 5]  # what association alone does
    stats = AggregateStats()
    tracks = _associate(good + [occluded], CFG, stats)
    assert [len(t.obs) for t in tracks] == [6] and stats.rejoined == 1
    est = tracks[0].estimate
    assert 1 in est.outliers  # its depth is not used
    assert np.linalg.norm(est.position_world_m - TARGET) < 0.05
    # another element on the same ray from that camera (15 m behind the light), seen in the other frames:
    # which of the two the view belongs to is not clear, it stays alone
    far = TARGET + 15.0 * (TARGET - cams[1]) / _range(cams[1])
    behind = []
    for k, c in enumerate(cams):
        if k != 1:
            r = float(np.linalg.norm(far - c))
            o = replace(_lidar(10 + k, c, _range(c)), p_world=far.copy(), p_mono_world=far.copy(), dir_world=(far - c) / r)
            behind.append(replace(o, step=k, range_m=r, sigma_mono_m=0.15 * r, sigma_assoc_along_m=0.3 * r))
    both = _associate(good + behind + [occluded], CFG, AggregateStats())
    assert sorted(len(t.obs) for t in both) == [1, 5, 5]
    # a view of a step in which the track's element was seen already is another element's: it stays alone
    main = next(t for t in plain if len(t.obs) == 5)
    twin = replace(occluded, step=good[0].step)
    kept = _rejoin_single_views([main, _Track(twin.kind, [twin], {twin.step}, None)], CFG, AggregateStats())
    assert sorted(len(t.obs) for t in kept) == [1, 5]
