"""The share of errors within the 90% bound per depth source / track method and range bin (issue 12, item 5)."""

import numpy as np
import pytest

from te_label.consumers.evaluation.lift3d import Matched, bound_calibration, format_bound_calibration, miscalibrated_cells


def _m(source, error_m, bound_m, truth_range_m, label_range_m, element=None):
    return Matched("f", "0", "traffic_light", source, error_m, 0.0, truth_range_m, error_bound_90_m=bound_m,
                   label_range_m=label_range_m, element=element)  # fmt: skip


def _share(c):
    return {k: c[k] for k in ("n", "within_bound_90")}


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
    assert _share(cal["lidar"]["15-30m"]) == {"n": 2, "within_bound_90": 0.5}
    assert _share(cal["lidar"]["30-60m"]) == {"n": 1, "within_bound_90": 1.0}
    assert cal["lidar"]["60m+"] == {"n": 0, "within_bound_90": None}
    assert _share(cal["mono"]["30-60m"]) == {"n": 1, "within_bound_90": 0.0}
    assert _share(cal["mono"]["60m+"]) == {"n": 1, "within_bound_90": 1.0}
    lines = format_bound_calibration(cal, "title")
    assert lines[0] == "title" and "15-30m 50.0% [" in lines[1] and "(2; 2 el)" in lines[1] and "60m+ - (0)" in lines[1]


def _cell_of(within_per_element):
    """One lidar 15-30 m cell: element k has the observations ``within_per_element[k]`` (True: within its bound)."""
    matched = [
        _m("lidar", 0.1 if w else 1.0, 0.5, 20.0, 20.0, element=f"s:{k}") for k, obs in enumerate(within_per_element) for w in obs
    ]
    return bound_calibration(matched)


def test_the_interval_is_over_elements_and_the_verdict_reads_it():
    # 90% of 400 elements within: in the band, a narrow interval around it
    cal = _cell_of([[True]] * 360 + [[False]] * 40)
    c = cal["lidar"]["15-30m"]
    assert c["verdict"] == "in band" and c["elements"] == 400
    assert 0.86 < c["interval_95"][0] < 0.9 < c["interval_95"][1] < 0.94
    assert miscalibrated_cells(cal) == []
    # 4 elements, all within: 100% but four elements cannot tell 90% from 100%
    c = _cell_of([[True] * 10] * 4)["lidar"]["15-30m"]
    assert (c["n"], c["elements"], c["verdict"]) == (40, 4, "consistent")
    assert c["interval_95"][0] < 0.85 and c["interval_95"][1] == 1.0
    # 150 elements, all within: the bound is too wide there
    cal = _cell_of([[True]] * 150)
    assert cal["lidar"]["15-30m"]["verdict"] == "over-covered" and miscalibrated_cells(cal) == ["lidar 15-30m"]
    # 60% within over 200 elements: too narrow
    c = _cell_of([[True]] * 120 + [[False]] * 80)["lidar"]["15-30m"]
    assert c["verdict"] == "under-covered" and c["interval_95"][1] < 0.85


def test_frames_of_one_element_widen_the_interval():
    # the same 600 observations, 80% within, as 600 independent elements or as 30 elements of 20 frames
    independent = _cell_of([[True]] * 480 + [[False]] * 120)["lidar"]["15-30m"]
    grouped = _cell_of([[True] * 20] * 24 + [[False] * 20] * 6)["lidar"]["15-30m"]
    assert independent["within_bound_90"] == pytest.approx(grouped["within_bound_90"]) == pytest.approx(0.8)
    width = lambda c: np.subtract(*c["interval_95"][::-1])  # noqa: E731
    assert width(grouped) > 3 * width(independent)
    assert independent["verdict"] == "under-covered" and grouped["verdict"] == "consistent"
    lines = format_bound_calibration({"lidar": {"15-30m": grouped}}, "t")
    assert "80.0% [" in lines[1] and "(600; 30 el) consistent" in lines[1]
    assert lines[-1].endswith("outside 85-95%: none")


def test_lidar_labels_are_also_binned_by_their_agreement_with_the_reference():
    import math

    from te_label.consumers.evaluation.lift3d import bound_calibration_by_reference, reference_sigmas

    # z = log(depth / reference) / the backend's sigma: 0.30 for the size prior, 0.25 for a network
    assert reference_sigmas({"depth_m": 60.0, "reference_depth_m": 50.0, "reference_source": "size-prior"}) == pytest.approx(
        math.log(1.2) / 0.30
    )
    assert reference_sigmas({"depth_m": 60.0, "reference_depth_m": 50.0, "reference_source": "depth-anything"}) == pytest.approx(
        math.log(1.2) / 0.25
    )
    assert reference_sigmas({"depth_m": 60.0, "reference_depth_m": None, "reference_source": "size-prior"}) is None

    def m(z, within, source="lidar", element=None):
        return Matched("f", "0", "traffic_light", source, 0.1 if within else 1.0, 0.0, 40.0, error_bound_90_m=0.5,
                       label_range_m=40.0, element=element, reference_z=z)  # fmt: skip

    matched = [m(-2.0, False), m(-1.5, True), m(0.0, True), m(0.9, True), m(1.2, False), m(1.64, True), m(3.0, True)]
    matched += [m(0.0, False, source="mono"), m(None, False)]  # a monocular label, a label without a reference: out
    cells = bound_calibration_by_reference(matched)["lidar"]
    assert list(cells) == ["z<-1", "-1..1", "1..1.64", "z>1.64"]
    assert [(c["n"], c["within_bound_90"]) for c in cells.values()] == [(2, 0.5), (2, 1.0), (2, 0.5), (1, 1.0)]
    assert bound_calibration_by_reference([m(0.0, True, source="mono")]) == {}
    # 120 elements in front of their reference, 60% within: miscalibrated there, and named
    cal = bound_calibration_by_reference([m(-2.0, k < 72, element=f"s:{k}") for k in range(120)])
    assert cal["lidar"]["z<-1"]["verdict"] == "under-covered" and miscalibrated_cells(cal) == ["lidar z<-1"]
