"""BEV heatmap targets: cells, Gaussian values, ranges, channels, configuration."""

import json
import math
from pathlib import Path

import numpy as np
import pytest

from te_label.consumers.planner import GROUPED, KIND, BevGrid, bev_grid, display_view
from te_label.foundation.errors import ConfigError

REPO = Path(__file__).resolve().parents[1]
NUS = BevGrid()  # nuScenes preset: lateral [-15, 15), longitudinal [0, 30), 0.5 m, radius 2


def g(d2: float, radius: int = 2) -> float:
    sigma = (2 * radius + 1) / 6
    return math.exp(-d2 / (2 * sigma * sigma))


def test_one_te_lights_its_cell_with_1_and_the_gaussian_neighbours():
    # ego (10.2, 3.1): row floor(10.2 / 0.5) = 20, column floor((3.1 + 15) / 0.5) = 36
    t = NUS.targets(np.array([[10.2, 3.1, 2.0]]), np.array([2]))
    heat = t.heatmap
    assert heat.shape == (13, 60, 60) and heat.dtype == np.float32
    assert t.cells.tolist() == [[20, 36]] and t.drawn.tolist() == [True] and t.channels.tolist() == [2]
    assert heat[2, 20, 36] == 1.0 and heat.max() == 1.0
    assert heat[2, 21, 36] == pytest.approx(g(1)) and heat[2, 20, 35] == pytest.approx(g(1))
    assert heat[2, 19, 37] == pytest.approx(g(2)) and heat[2, 22, 38] == pytest.approx(g(8))
    assert heat[2, 18, 36] == pytest.approx(g(4))
    assert heat[2, 23, 36] == 0 and heat[2, 20, 39] == 0  # beyond the radius
    assert np.count_nonzero(heat[2]) == 25 and np.count_nonzero(np.delete(heat, 2, axis=0)) == 0
    x, y = NUS.cell_center_m(20, 36)
    assert (x, y) == (10.25, 3.25)


def test_forward_is_rows_and_left_is_columns():
    a = NUS.targets(np.array([[1.0, 0.0, 0.0], [29.0, 0.0, 0.0], [10.0, 14.0, 0.0], [10.0, -14.0, 0.0]]), np.array([1, 1, 1, 1]))
    assert a.cells.tolist() == [[2, 30], [58, 30], [20, 58], [20, 2]]
    shown = display_view(a.heatmap[1])  # forward up, left on the left
    assert shown[60 - 1 - 58, 60 - 1 - 30] == 1.0  # far ahead: near the top
    assert shown[60 - 1 - 20, 60 - 1 - 58] == 1.0  # to the left: near the left edge


def test_out_of_range_tes_are_dropped_and_borders_clip():
    centers = np.array(
        [[30.0, 0.0, 0.0], [-0.01, 0.0, 0.0], [5.0, 15.0, 0.0], [5.0, -15.01, 0.0], [np.nan, 0.0, 0.0], [0.0, -15.0, 1.0]]
    )
    t = NUS.targets(centers, np.array([0, 1, 2, 3, 4, 5]))
    assert t.drawn.tolist() == [False, False, False, False, False, True]
    assert t.cells[:5].tolist() == [[-1, -1]] * 5 and t.channels[:5].tolist() == [-1] * 5
    assert np.count_nonzero(t.heatmap[:5]) == 0
    corner = t.heatmap[5]
    assert corner[0, 0] == 1.0 and np.count_nonzero(corner) == 9  # the 3 x 3 quarter of the 5 x 5 Gaussian inside
    assert corner[2, 2] == pytest.approx(g(8))


def test_classes_go_to_their_channels():
    centers = np.array([[5.0, 0.0, 0.0], [10.0, 0.0, 0.0], [15.0, 0.0, 0.0], [20.0, 0.0, 0.0]])
    classes = np.array([7, 1, 9, 2])
    per_class = NUS.targets(centers, classes)
    assert per_class.channels.tolist() == [7, 1, 9, 2]
    for (i, j), c in zip(per_class.cells, classes):
        assert per_class.heatmap[c, i, j] == 1.0
    grouped = BevGrid(channels="grouped").targets(centers, classes)
    assert GROUPED.channel_names == ("light_unknown", "light_red", "light_green", "light_yellow", "sign")
    assert grouped.heatmap.shape == (5, 60, 60) and grouped.channels.tolist() == [4, 1, 4, 2]
    assert grouped.heatmap[4].max() == 1.0 and np.count_nonzero(grouped.heatmap[4]) == 50  # two signs
    kind = BevGrid(channels="kind").targets(centers, classes)
    assert KIND.channel_names == ("traffic_light", "road_sign") and kind.channels.tolist() == [1, 0, 1, 0]
    custom = BevGrid(channels={"stop": ["red"], "go": [2]}).targets(centers, classes)
    assert custom.heatmap.shape == (2, 60, 60) and custom.channels.tolist() == [-1, 0, -1, 1]
    assert custom.drawn.tolist() == [False, True, False, True]
    with pytest.raises(ConfigError, match="unknown traffic-element class name 'purple'"):
        BevGrid(channels={"x": ["purple"]})


def test_overlapping_gaussians_take_the_maximum():
    t = NUS.targets(np.array([[10.1, 0.1, 0.0], [10.6, 0.1, 0.0]]), np.array([3, 3]))
    (i0, j0), (i1, j1) = t.cells
    assert (i1 - i0, j1 - j0) == (1, 0)
    h = t.heatmap[3]
    assert h[i0, j0] == 1.0 and h[i1, j1] == 1.0 and h.max() == 1.0
    assert h[i0 - 1, j0] == pytest.approx(g(1)) and h[i0, j0 + 2] == pytest.approx(g(4))


def test_radius_and_resolution_change_the_footprint():
    t = BevGrid(resolution_m=0.25, radius_cells=1).targets(np.array([[10.0, 0.0, 0.0]]), np.array([0]))
    assert t.heatmap.shape == (13, 120, 120) and t.cells.tolist() == [[40, 60]]
    assert np.count_nonzero(t.heatmap[0]) == 9 and t.heatmap[0, 41, 60] == pytest.approx(g(1, 1))
    zero = BevGrid(radius_cells=0).targets(np.array([[10.0, 0.0, 0.0]]), np.array([0]))
    assert np.count_nonzero(zero.heatmap) == 1
    with pytest.raises(ConfigError, match="whole number"):
        BevGrid(resolution_m=0.7)
    with pytest.raises(ConfigError, match="radius_cells"):
        BevGrid(radius_cells=-1)


def test_grids_from_the_pipeline_files(tmp_path):
    nus = bev_grid(REPO / "pipelines" / "nuscenes.yaml")
    assert nus.shape == (13, 60, 60) and nus.lateral_range_m == (-15.0, 15.0) and nus.longitudinal_range_m == (0.0, 30.0)
    nav = bev_grid(REPO / "pipelines" / "navsim.yaml")
    assert nav.lateral_range_m == (-32.0, 32.0) and nav.longitudinal_range_m == (0.0, 32.0)
    assert nav.shape == (13, 128, 256) and nav.radius_cells == 2
    assert bev_grid(None, "navsim").shape == nav.shape  # the dataset preset
    partial = tmp_path / "p.yaml"
    partial.write_text("dataset: navsim\nbev: {channels: grouped}\n")
    assert bev_grid(partial).shape == (5, 128, 256)
    bad = tmp_path / "b.yaml"
    bad.write_text("bev: {lateral_range: [-1, 1]}\n")
    with pytest.raises(ConfigError, match=r"b.yaml: unknown bev option\(s\) \['lateral_range'\]"):
        bev_grid(bad)
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(
        json.dumps(
            {
                "config": {
                    "dataset": "nuscenes",
                    "bev": {
                        "lateral_range_m": [-10, 10],
                        "longitudinal_range_m": [0, 20],
                        "resolution_m": 1.0,
                        "radius_cells": 2,
                        "channels": "kind",
                    },
                }
            }
        )
    )
    assert bev_grid(run).shape == (2, 20, 20)


def test_the_pipeline_yaml_bev_section_is_accepted_by_the_run_config():
    from te_label.pipeline.config import load_config

    for name in ("nuscenes.yaml", "navsim.yaml"):
        values = {"out": "/tmp/x", "dataroot": "/tmp/d", "boxes": "b.jsonl", "box_source": "boxes", "stages": ["lift"]}
        cfg = load_config(REPO / "pipelines" / name, values)
        assert tuple(cfg.bev.lateral_range_m) == bev_grid(REPO / "pipelines" / name).lateral_range_m


def test_kind_aware_channels_follow_the_annotated_category():
    """An OpenLane-V2 ``unknown`` (class 0, a light class) annotated as a road sign is drawn in the
    sign channel of the ``grouped`` and ``kind`` maps; ``per-class`` stays by class."""
    centers = np.array([[10.0, 0.0, 0.0], [20.0, 5.0, 0.0], [5.0, -5.0, 0.0]])
    classes = np.array([0, 0, 4])  # unknown, unknown, go_straight (a sign class)
    kinds = ["traffic_light", "road_sign", "road_sign"]
    for channels, sign_channel, light_channel in (("grouped", 4, 0), ("kind", 1, 0)):
        grid = BevGrid(channels=channels)
        by_class = grid.targets(centers, classes)
        by_kind = grid.targets(centers, classes, kinds)
        assert by_class.channels.tolist() == [light_channel, light_channel, sign_channel]
        assert by_kind.channels.tolist() == [light_channel, sign_channel, sign_channel]
        i, j = by_kind.cells[1]
        assert by_kind.heatmap[sign_channel, i, j] == 1.0 and by_kind.heatmap[light_channel, i, j] == 0.0
    per_class = BevGrid(channels="per-class").targets(centers, classes, kinds)
    assert per_class.channels.tolist() == [0, 0, 4]
    with pytest.raises(ValueError, match="kinds"):
        BevGrid(channels="kind").targets(centers, classes, kinds[:2])
