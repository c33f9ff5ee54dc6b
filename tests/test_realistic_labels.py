"""On the realistic sample: the robust rule against reference and lidar-median, calibrated bounds, planner filters.

Measured on the 20-frame realistic sample (seed 0); the README's figures come from larger samples.
"""

import numpy as np
import pyarrow.parquet as pq
import pytest
import test_depth_support  # noqa: F401  (offline environment first)

from te_label.consumers.evaluation.lift3d import evaluate
from te_label.consumers.planner import read_te_arrays
from te_label.pipeline import load_config
from te_label.runs.job import run_job


def _lift(sample, out, method):
    run_job(
        load_config(
            None,
            {
                "out": str(out),
                "dataroot": str(sample / "nuscenes"),
                "openlanev2": str(sample / "openlanev2"),
                "progress": False,
                "aggregate": False,
                "fusion": {"method": method},
            },
        ),
        log=lambda m: None,
    )
    return out


@pytest.fixture(scope="module")
def runs(sample_realistic, tmp_path_factory):
    root = tmp_path_factory.mktemp("realistic")
    return {m: _lift(sample_realistic, root / m, m) for m in ("reference", "lidar-median", "robust")}


def test_robust_rule_has_the_fewest_gross_errors(runs, sample_realistic):
    truth = sample_realistic / "truth.parquet"
    rep = {m: evaluate(path, truth) for m, path in runs.items()}
    sup = {m: r["by_truth_lidar_support"]["supported"] for m, r in rep.items()}
    assert sup["robust"]["n"] == sup["reference"]["n"] > 50
    # the reference rule's fixed tolerance fails on elements of real sizes; lidar-median takes walls
    assert sup["reference"]["share_over_0.5m"] > 0.3
    assert sup["robust"]["share_over_0.5m"] < 0.08
    assert sup["robust"]["share_over_0.5m"] < 0.5 * sup["lidar-median"]["share_over_0.5m"]
    assert sup["robust"]["p90_error_m"] < 0.3 and sup["robust"]["median_error_m"] <= sup["reference"]["median_error_m"] + 0.01
    # bounds: stated for every robust element, about 90% of the errors under them
    assert rep["robust"]["overall"]["with_bound"] == rep["robust"]["matched"]
    assert 0.8 <= rep["robust"]["overall"]["within_bound_90"] <= 0.97
    assert "within_bound_90" not in rep["reference"]["overall"]  # the other rules state none


def test_planner_filters_by_bound_and_quality(runs, sample_realistic):
    truth = {
        (t["frame_token"], t["te_id"]): np.asarray(t["center_ego_m"])
        for t in pq.read_table(sample_realistic / "truth.parquet").to_pylist()
    }

    def errors(frames):
        return np.array(
            [
                np.linalg.norm(c - truth[(f.key.frame_token, str(i))])
                for f in frames
                for c, i in zip(f.centers_ego_m, f.tes["te_id"])
            ]
        )

    fields = ("te_id", "error_bound_90_m", "depth_quality")
    every = read_te_arrays(runs["robust"], te_fields=fields)
    tight = read_te_arrays(runs["robust"], te_fields=fields, max_error_bound_m=0.5)
    lidar = read_te_arrays(runs["robust"], te_fields=fields, depth_qualities={"lidar"})
    assert sum(f.num_tes for f in tight) < sum(f.num_tes for f in every)
    assert all(np.all(f.tes["error_bound_90_m"] <= 0.5) for f in tight)
    assert all(set(f.tes["depth_quality"]) <= {"lidar"} for f in lidar)
    e_all, e_tight = errors(every), errors(tight)
    assert np.mean(e_tight > 0.5) < 0.1 < np.mean(e_all > 0.5)  # the bound separates good labels from bad
    # the reference rule states no bound: nothing passes a bound filter (never guessed)
    assert sum(f.num_tes for f in read_te_arrays(runs["reference"], max_error_bound_m=0.5)) == 0
