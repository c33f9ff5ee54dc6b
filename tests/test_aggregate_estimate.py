"""Track positions: LiDAR fusion with outlier rejection, triangulation from rays, the degenerate-baseline guard."""

import numpy as np

from te_label.runs.aggregate.config import AggregateConfig
from te_label.runs.aggregate.estimate import Observation, estimate_track
from te_label.runs.aggregate.records import METHOD_LIDAR, METHOD_MONO, METHOD_SINGLE, METHOD_TRIANGULATED

CFG = AggregateConfig()
TARGET = np.array([100.0, 3.0, 5.0])


def _obs(index, origin, depth_along_m=None, lidar=False, sigma_perp_m=0.02, mono_rel=0.15, ray_offset_m=0.0):
    """An observation of TARGET from ``origin``; its point sits at ``depth_along_m`` on the ray (default: the truth)."""
    origin = np.asarray(origin, dtype=float)
    true_range = float(np.linalg.norm(TARGET - origin))
    d = (TARGET - origin) / true_range
    if ray_offset_m:
        side = np.cross(d, [0.0, 0.0, 1.0])
        d = TARGET + ray_offset_m * side / np.linalg.norm(side) - origin
        d /= np.linalg.norm(d)
    rng = depth_along_m if depth_along_m is not None else true_range
    p = origin + d * rng
    sigma_mono = mono_rel * rng
    return Observation(
        index=index,
        step=index,
        frame_index=index,
        te_index=0,
        time_s=0.5 * index,
        kind="traffic_light",
        class_id=1,
        te_id="0",
        p_world=p,
        p_mono_world=p,
        origin_world=origin,
        dir_world=d,
        range_m=rng,
        is_lidar=lidar,
        sigma_perp_m=sigma_perp_m,
        sigma_along_m=0.05 if lidar else sigma_mono,
        sigma_mono_m=sigma_mono,
        sigma_assoc_along_m=max(0.3 * rng, sigma_mono),
    )


def test_one_observation_is_single_frame():
    e = estimate_track([_obs(0, [40, 0, 1.5], depth_along_m=55.0)], CFG)
    assert e.method == METHOD_SINGLE and e.spread_m is None
    assert np.allclose(e.position_world_m, _obs(0, [40, 0, 1.5], depth_along_m=55.0).p_world)


def test_triangulation_beats_biased_monocular_depths():
    # a moving camera, every mono depth 12 % too long: rays still meet at the target
    obs = []
    for k, x in enumerate(np.arange(20.0, 80.0, 5.0)):
        o = np.array([x, 0.0, 1.5])
        obs.append(_obs(k, o, depth_along_m=1.12 * np.linalg.norm(TARGET - o)))
    e = estimate_track(obs, CFG)
    assert e.method == METHOD_TRIANGULATED
    single = np.median([np.linalg.norm(o.p_world - TARGET) for o in obs])
    err = np.linalg.norm(e.position_world_m - TARGET)
    assert err < 0.3 and single > 5.0, (err, single)
    assert e.baseline_m > 50 and e.parallax_deg > 3 and e.residual_m < 0.05


def test_a_degenerate_baseline_is_mono_fused_not_triangulated():
    origin = np.array([30.0, 0.0, 1.5])
    obs = [
        _obs(k, origin + [0.01 * k, 0, 0], depth_along_m=np.linalg.norm(TARGET - origin) * f)
        for k, f in enumerate([0.9, 1.1, 1.05, 0.95])
    ]
    e = estimate_track(obs, CFG)
    assert e.method == METHOD_MONO
    assert e.baseline_m < CFG.min_baseline_m
    assert np.all(np.isfinite(e.position_world_m))
    # the depth along the (single) viewing direction comes from the averaged priors
    assert abs(np.linalg.norm(e.position_world_m - origin) - np.linalg.norm(TARGET - origin)) < 3.0


def test_lidar_fusion_rejects_a_wrong_surface_and_uses_the_mono_ray_not_its_depth():
    obs = [
        _obs(0, [70, 0, 1.5], depth_along_m=35.0),  # mono, far off
        _obs(1, [75, 0, 1.5], lidar=True),
        _obs(2, [78, 0, 1.5], lidar=True),
        _obs(3, [80, 0, 1.5], depth_along_m=np.linalg.norm(TARGET - [80, 0, 1.5]) + 5.0, lidar=True),
    ]  # building behind
    e = estimate_track(obs, CFG)
    assert e.method == METHOD_LIDAR
    assert set(e.supporting) == {0, 1, 2} and e.outliers == (3,)  # 0: its ray (its depth is 65 m off)
    assert np.linalg.norm(e.position_world_m - TARGET) < 0.01
    assert e.num_lidar_supporting == 2 and e.uncertainty_m < 0.1


def test_a_ray_of_another_element_is_dropped():
    obs = [_obs(k, [x, 0.0, 1.5]) for k, x in enumerate([30.0, 40.0, 50.0, 60.0, 70.0])]
    obs.append(_obs(5, [45.0, 0.0, 1.5], ray_offset_m=1.5))  # the neighbour on the arm
    e = estimate_track(obs, CFG)
    assert 5 in e.outliers and np.linalg.norm(e.position_world_m - TARGET) < 0.05


def test_a_shared_box_bias_widens_the_bound_however_many_frames():
    # LiDAR views of one element from a camera driving by: with no shared bias the bound shrinks as frames add up;
    # a box bias one element's boxes share from frame to frame (a detector's) does not average out: the bound
    # stays at least its 90% across the ray, and the position is the same
    from te_label.runs.aggregate.estimate import BOUND_CALIBRATION, Z90, range_bin

    def track(n, bias_m):
        obs = [_obs(k, [20.0 + 4.0 * k, 0.0, 1.5], lidar=True) for k in range(n)]
        for o in obs:
            o.sigma_box_bias_m = bias_m
        return estimate_track(obs, CFG)

    for n in (3, 12):
        plain, biased = track(n, 0.0), track(n, 0.3)
        assert np.allclose(plain.position_world_m, biased.position_world_m)
        assert plain.method == biased.method == METHOD_LIDAR
        f = BOUND_CALIBRATION[(METHOD_LIDAR, range_bin(biased.mean_range_m))]
        assert biased.error_bound_90_m >= f * Z90 * 0.3 > 2 * plain.error_bound_90_m
    assert track(12, 0.0).error_bound_90_m < track(3, 0.0).error_bound_90_m
