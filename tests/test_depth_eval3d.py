"""eval-3d on the generated sample: every fusion method, several runs, range bins, kinds, sources, JSON and the plot."""

import json

import pytest
import test_depth_support  # noqa: F401  (offline environment first)
from conftest import run_cli

from te_label.consumers.evaluation.lift3d import RANGE_BINS_M, range_bin_name
from te_label.pipeline import load_config
from te_label.runs.job import run_job

METHODS = ("robust", "reference", "lidar-cluster", "lidar-median", "mono")


@pytest.fixture(scope="module")
def size_prior_run(sample6, tmp_path_factory):
    out = tmp_path_factory.mktemp("eval3d") / "run"
    run_job(
        load_config(
            None,
            {
                "out": str(out),
                "dataroot": str(sample6 / "nuscenes"),
                "openlanev2": str(sample6 / "openlanev2"),
                "progress": False,
            },
        ),
        log=lambda m: None,
    )
    return out


def test_eval3d_reports_each_fusion_method(size_prior_run, sample6, tmp_path):
    report_path, plot = tmp_path / "cmp.json", tmp_path / "err.png"
    proc = run_cli(
        "eval-3d",
        size_prior_run,
        "--truth",
        sample6 / "truth.parquet",
        "--fusion",
        ",".join(METHODS),
        "--json",
        report_path,
        "--plot",
        plot,
        check=True,
    )
    report = json.loads(report_path.read_text())
    assert list(report["runs"]) == list(METHODS)
    for method in METHODS:
        r = report["runs"][method]
        assert r["fusion"] == method and r["depth_backend"] == "size-prior"
        rep = r["report"]
        assert rep["matched"] == rep["truth_elements"] > 50 and rep["unmatched_predictions"] == 0
        assert (
            list(rep["by_range"]) == [range_bin_name(lo, hi) for lo, hi in RANGE_BINS_M] == ["0-15m", "15-30m", "30-60m", "60m+"]
        )
        assert sum(s["n"] for s in rep["by_range"].values()) == rep["matched"]
        assert set(rep["by_kind"]) == {"traffic_light", "road_sign"}
        assert sum(s["n"] for s in rep["by_depth_source"].values()) == rep["matched"]
        assert rep["by_background_points"]["with"]["n"] >= 1
        assert method in proc.stdout
    runs = report["runs"]
    assert set(runs["mono"]["report"]["by_depth_source"]) == {"mono"}
    assert (
        runs["lidar-median"]["report"]["by_depth_source"]["lidar"]["n"]
        >= runs["reference"]["report"]["by_depth_source"]["lidar"]["n"]
    )
    # LiDAR picks the element's depth far better than the size prior alone
    assert runs["reference"]["report"]["overall"]["median_error_m"] < 0.5 * runs["mono"]["report"]["overall"]["median_error_m"]
    # the default rule (the run's own) states a 90% bound for every element; the others none
    assert runs["robust"]["report"]["overall"]["with_bound"] == runs["robust"]["report"]["matched"]
    assert "within_bound_90" not in runs["reference"]["report"]["overall"]
    assert (size_prior_run / "fusion" / "mono" / "shards").is_dir() and not (size_prior_run / "fusion" / "robust").exists()
    png = plot.read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    # a second comparison reuses the re-lifted runs (resumable), and several run folders compare directly
    again = run_cli(
        "eval-3d",
        size_prior_run,
        size_prior_run / "fusion" / "lidar-cluster",
        "--truth",
        sample6 / "truth.parquet",
        "--json",
        tmp_path / "two.json",
        check=True,
    )
    two = json.loads((tmp_path / "two.json").read_text())
    assert list(two["runs"]) == ["robust", "lidar-cluster"] and "lidar-cluster" in again.stdout
    assert two["runs"]["lidar-cluster"]["report"] == runs["lidar-cluster"]["report"]


def test_eval3d_single_run_and_errors(size_prior_run, sample6, tmp_path):
    proc = run_cli("eval-3d", size_prior_run, "--truth", sample6 / "truth.parquet", "--json", tmp_path / "one.json", check=True)
    one = json.loads((tmp_path / "one.json").read_text())
    assert one["matched"] == one["truth_elements"] and "range=60m+" in proc.stdout and "background_points=with" in proc.stdout
    bad = run_cli("eval-3d", size_prior_run, "--truth", sample6 / "truth.parquet", "--fusion", "nearest")
    assert bad.returncode == 2 and "unknown fusion method" in bad.stderr
    missing = run_cli("eval-3d", size_prior_run, "--truth", tmp_path / "none.parquet")
    assert missing.returncode == 2 and "none.parquet" in missing.stderr
