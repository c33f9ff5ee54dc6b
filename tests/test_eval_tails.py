"""Tails next to the median: p90 and the shares over 0.5 m and 2 m, per group and per track."""

from __future__ import annotations

import numpy as np
import pytest

from te_label.consumers.evaluation.aggregate import _track_stats
from te_label.consumers.evaluation.lift3d import Matched, format_report, report_of, tail_shares


def _m(err: float, source: str = "lidar", rng_m: float = 20.0, hits: int = 3) -> Matched:
    return Matched("f", "t", "traffic_light", source, err, err / 20.0, rng_m, None, hits)


def test_tail_shares_and_groups():
    assert tail_shares([0.1, 0.3, 0.6, 3.0]) == {"share_over_0.5m": 0.5, "share_over_2m": 0.25}
    assert tail_shares([]) == {"share_over_0.5m": None, "share_over_2m": None}
    matched = [_m(0.1), _m(0.2), _m(0.6, "mono", hits=0), _m(5.0, "mono", 70.0, hits=0), _m(1.0, rng_m=40.0)]
    rep = report_of(matched, 5, 0)
    assert rep["overall"]["share_over_0.5m"] == pytest.approx(0.6)
    assert rep["overall"]["share_over_2m"] == pytest.approx(0.2)
    assert rep["overall"]["p90_error_m"] == pytest.approx(np.percentile([0.1, 0.2, 0.6, 5.0, 1.0], 90))
    assert rep["by_depth_source"]["lidar"]["share_over_0.5m"] == pytest.approx(1 / 3)
    assert rep["by_range"]["60m+"]["share_over_2m"] == 1.0
    assert rep["by_truth_lidar_support"]["supported"]["n"] == 3
    assert rep["by_truth_lidar_support"]["unsupported"]["share_over_0.5m"] == 1.0
    text = format_report(rep)
    assert ">0.5 m" in text and ">2 m" in text and "truth_lidar_support=supported" in text


def test_track_stats_show_a_track_placed_off():
    errors = {("s", 0): [0.01, 0.02, 0.03], ("s", 1): [3.0, 3.1], ("s", 2): [0.05]}
    t = _track_stats(errors, flagged={("s", 1)})
    assert t["n"] == 3 and t["flagged"] == 1
    assert t["share_over_2m"] == pytest.approx(1 / 3)
    assert t["unflagged"]["n"] == 2 and t["unflagged"]["share_over_0.5m"] == 0.0
