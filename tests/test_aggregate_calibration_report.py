"""The share of errors within the 90% bound per depth source / track method and range bin (issue 12, item 5)."""

from te_label.consumers.evaluation.lift3d import Matched, bound_calibration, format_bound_calibration


def _m(source, error_m, bound_m, truth_range_m, label_range_m):
    return Matched("f", "0", "traffic_light", source, error_m, 0.0, truth_range_m, error_bound_90_m=bound_m,
                   label_range_m=label_range_m)  # fmt: skip


def test_cells_count_errors_within_the_bound_by_the_labels_own_range():
    matched = [
        _m("lidar", 0.05, 0.1, 20.0, 20.0),
        _m("lidar", 0.50, 0.1, 20.0, 20.0),
        _m("lidar", 0.05, 0.1, 40.0, 40.0),
        # a monocular element 70 m away whose depth came out at 45 m: its cell is 30-60 m, where a user sees it
        _m("mono", 30.0, 20.0, 70.0, 45.0),
        _m("mono", 1.0, 20.0, 70.0, 65.0),
        _m("mono", 1.0, None, 70.0, 65.0),  # no bound: not counted
    ]
    cal = bound_calibration(matched)
    assert cal["lidar"]["15-30m"] == {"n": 2, "within_bound_90": 0.5}
    assert cal["lidar"]["30-60m"] == {"n": 1, "within_bound_90": 1.0}
    assert cal["lidar"]["60m+"] == {"n": 0, "within_bound_90": None}
    assert cal["mono"]["30-60m"] == {"n": 1, "within_bound_90": 0.0}
    assert cal["mono"]["60m+"] == {"n": 1, "within_bound_90": 1.0}
    lines = format_bound_calibration(cal, "title")
    assert lines[0] == "title" and "15-30m 50.0% (2)" in lines[1] and "60m+ - (0)" in lines[1]
