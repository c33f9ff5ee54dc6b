import numpy as np

from te_label.stages.lift import FusionParams, fuse_reference

P = FusionParams()


def test_reference_picks_the_surface_nearest_the_reference():
    # a tree in front at 12 m, the light at 30 m, a building behind at 45 m
    depths = np.array([12.1, 11.9, 30.2, 29.9, 30.05, 45.0, 45.3, 44.8, 45.1])
    fused = fuse_reference(depths, 28.0, P)
    assert fused.source == "lidar"
    assert abs(fused.depth_m - 30.05) < 0.2
    assert fused.num_support_points == 3
    assert fused.lidar_depth_m == 29.9


def test_only_background_points_fall_back_to_reference():
    fused = fuse_reference(np.array([45.0, 45.2]), 30.0, P)  # 15 m > max(1, 0.2 * 30)
    assert fused.source == "mono" and fused.depth_m == 30.0
    assert fused.lidar_depth_m == 45.0 and fused.num_support_points == 0


def test_no_points_gives_reference():
    fused = fuse_reference(np.zeros(0), 17.5, P)
    assert (fused.source, fused.depth_m, fused.lidar_depth_m) == ("mono", 17.5, None)


def test_tolerance_has_an_absolute_floor():
    assert fuse_reference(np.array([4.8]), 4.0, P).source == "lidar"  # 0.8 m < 1 m floor
    assert fuse_reference(np.array([5.2]), 4.0, P).source == "mono"
