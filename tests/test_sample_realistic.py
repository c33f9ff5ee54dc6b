"""The realistic sample: real element sizes, mounts, walls close behind, occluders, box jitter; hardness in the truth."""

from __future__ import annotations

import numpy as np
import pyarrow.parquet as pq
import pytest

from te_label.sample import TRUTH_SCHEMA, SampleOptionError, generate_sample
from te_label.sample.sensors import CAM_FRONT_K


@pytest.fixture(scope="module")
def truth(sample_realistic) -> list[dict]:
    return pq.read_table(sample_realistic / "truth.parquet").to_pylist()


def test_schema_and_determinism(sample_realistic, tmp_path):
    assert pq.read_table(sample_realistic / "truth.parquet").schema.equals(TRUTH_SCHEMA)
    a, b = tmp_path / "a", tmp_path / "b"
    generate_sample(a, frames=3, seed=5, realism="realistic")
    generate_sample(b, frames=3, seed=5, realism="realistic")
    assert pq.read_table(a / "truth.parquet").equals(pq.read_table(b / "truth.parquet"))
    la = sorted((a / "nuscenes" / "samples" / "LIDAR_TOP").iterdir())
    lb = sorted((b / "nuscenes" / "samples" / "LIDAR_TOP").iterdir())
    assert [p.read_bytes() for p in la] == [p.read_bytes() for p in lb]
    with pytest.raises(SampleOptionError):
        generate_sample(tmp_path / "c", frames=2, realism="hard")


def test_sizes_mounts_and_hard_cases_occur(truth):
    ratios = np.array([t["size_ratio_to_prior"] for t in truth])
    types = {t["element_type"] for t in truth}
    assert ratios.min() < 0.9 and ratios.max() > 1.4, "sizes span the real heads and signs, not the prior's"
    assert {"vertical-3-300", "horizontal-3-300", "pedestrian-2-300", "sign-600", "sign-750"} <= types
    assert {"arm", "post", "side", "sign"} <= {t["mount"] for t in truth}
    n = len(truth)
    assert sum(t["num_background_points"] > 0 for t in truth) > 0.1 * n  # walls and buildings behind
    assert sum(0 < t["occluded_fraction"] < 1 for t in truth) > 0.05 * n  # partly hidden
    assert sum(t["num_foreground_points"] > 0 for t in truth) > 0  # points of an occluder in front
    for t in truth:
        assert t["num_other_points_in_box"] >= t["num_foreground_points"] + t["num_background_points"]
        assert t["num_points_in_box"] >= t["num_other_points_in_box"]


def test_boxes_jittered_but_hold_the_center(truth):
    K = np.asarray(CAM_FRONT_K)
    offsets = []
    for t in truth:
        c = np.asarray(t["center_cam_m"])
        u, v = (K @ c)[:2] / c[2]
        assert t["x_min_px"] - 0.5 <= u <= t["x_max_px"] + 0.5 and t["y_min_px"] - 0.5 <= v <= t["y_max_px"] + 0.5
        offsets.append((t["x_min_px"] + t["x_max_px"]) / 2 - u)
    # edges move independently, so box centers are off the true center by up to a few pixels
    assert 0.3 < np.std(offsets) < 3.0


def test_easy_sample_keeps_the_prior_sizes(sample20_easy):
    truth = pq.read_table(sample20_easy / "truth.parquet").to_pylist()
    ratios = np.array([t["size_ratio_to_prior"] for t in truth])
    assert ratios.min() > 0.94 and ratios.max() < 1.06
    assert {t["element_type"] for t in truth} == {"housing", "sign"}


def test_cli_realism_option(tmp_path):
    from conftest import run_cli

    def truth_of(name, *realism):
        proc = run_cli("sample", tmp_path / name, "--frames", "2", "--seed", "4", *realism, check=True)
        assert "wrote 2 frame(s)" in proc.stdout
        return pq.read_table(tmp_path / name / "truth.parquet")

    realistic = truth_of("r", "--realism", "realistic")
    types = {t["element_type"] for t in realistic.to_pylist()}
    assert types and not types & {"housing", "sign"}  # realistic element types, not the easy ones
    assert truth_of("default").equals(realistic)  # realistic is the default
    assert {t["element_type"] for t in truth_of("e", "--realism", "easy").to_pylist()} <= {"housing", "sign"}
    bad = run_cli("sample", tmp_path / "b", "--frames", "2", "--realism", "hard")
    assert bad.returncode == 2 and "realism" in (bad.stdout + bad.stderr)
