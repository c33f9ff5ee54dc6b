"""`te-label aggregate` as a subprocess on the generated sample: tables, resume, --force, association."""

import json

import pyarrow.parquet as pq
import pytest
from conftest import run_cli

from te_label.consumers.evaluation.aggregate import evaluate_aggregate
from te_label.io.shards.reader import shard_files


@pytest.fixture(scope="module")
def sample_run(sample20, tmp_path_factory):
    out = tmp_path_factory.mktemp("agg") / "run"
    run_cli(
        "run",
        "--pipeline",
        "pipelines/nuscenes.yaml",
        "--dataroot",
        sample20 / "nuscenes",
        "--openlanev2",
        sample20 / "openlanev2",
        "--out",
        out,
        "--frames-per-shard",
        "8",
        "--no-progress",
        "--no-aggregate",
        check=True,
    )
    proc = run_cli("aggregate", out, check=True)
    return out, proc


def test_the_command_writes_one_table_per_frames_shard(sample_run):
    out, proc = sample_run
    shards = shard_files(out)
    tables = sorted((out / "aggregate").glob("*.parquet"))
    assert [t.name for t in tables] == [s.name for s in shards] and len(tables) == 3
    assert f"aggregate: {len(shards)} file(s) written, 0 already present" in proc.stdout
    for s, t in zip(shards, tables):
        frames = pq.read_table(s, columns=["frame_token", "num_tes"]).to_pylist()
        agg = pq.read_table(t, columns=["frame_token", "num_tes"]).to_pylist()
        assert agg == frames
    summary = json.loads((out / "aggregate.json").read_text())
    assert summary["calibration"] == {"adapter": summary["calibration"]["adapter"]} and summary["tracks"] > 10


def test_track_ids_agree_with_the_generator_element_ids(sample_run, sample20):
    out, _ = sample_run
    report = evaluate_aggregate(out, sample20 / "truth.parquet")
    ident = report["identity"]
    assert report["unmatched_aggregate_elements"] == 0
    assert ident["observations"] >= 100
    assert ident["agreement"] >= 0.98, ident
    far = report["by_range"]["60m+"]
    assert far["aggregated_median_m"] * 5 <= far["single_median_m"], far


def test_rerun_skips_and_force_redoes(sample_run):
    out, _ = sample_run
    tables = sorted((out / "aggregate").glob("*.parquet"))
    mtimes = [t.stat().st_mtime_ns for t in tables]
    again = run_cli("aggregate", out, check=True)
    assert "aggregate: 0 file(s) written, 3 already present" in again.stdout
    assert [t.stat().st_mtime_ns for t in tables] == mtimes
    forced = run_cli("aggregate", out, "--force", "--json", check=True)
    summary = json.loads(forced.stdout)
    assert summary["files_written"] == 3 and summary["files_skipped"] == 0
    assert all(t.stat().st_mtime_ns != m for t, m in zip(tables, mtimes))


def test_the_command_compares_against_truth_and_refuses_an_empty_folder(sample_run, sample20, tmp_path):
    out, _ = sample_run
    proc = run_cli("aggregate", out, "--truth", sample20 / "truth.parquet", check=True)
    assert "60m+" in proc.stdout and "identity:" in proc.stdout
    empty = run_cli("aggregate", tmp_path)
    assert empty.returncode == 6 and "no frames shards" in empty.stderr


def test_eval_3d_shows_the_aggregated_errors_beside_the_single_frame_ones(sample_run, sample20, tmp_path):
    out, _ = sample_run
    proc = run_cli("eval-3d", out, "--truth", sample20 / "truth.parquet", "--json", tmp_path / "e.json", check=True)
    assert "depth_source=lidar" in proc.stdout  # the single-frame report
    assert "multi-frame aggregation" in proc.stdout and "60m+" in proc.stdout
    report = json.loads((tmp_path / "e.json").read_text())
    from te_label.consumers.evaluation.aggregate import evaluate_aggregate

    assert report["matched"] > 0 and report["aggregated"] == json.loads(
        json.dumps(evaluate_aggregate(out, sample20 / "truth.parquet"))
    )


def _cell_counts(calibration: dict) -> dict:
    return {(g, b): (c["n"], c.get("elements")) for g, cells in calibration.items() for b, c in cells.items() if c["n"]}


def test_pooled_evaluations_keep_each_sample_apart(sample_run, sample20):
    # the same run twice is two samples: twice the observations, the tracks and the calibration cells' elements
    # (a pool that let the second sample's elements fall onto the first's would count each element once)
    from te_label.consumers.evaluation.aggregate import evaluate_aggregate_pooled
    from te_label.consumers.evaluation.lift3d import evaluate, evaluate_pooled

    out, _ = sample_run
    truth = sample20 / "truth.parquet"
    one, two = evaluate_aggregate(out, truth), evaluate_aggregate_pooled([(out, truth), (out, truth)])
    assert evaluate_aggregate_pooled([(out, truth)]) == one
    assert two["matched"] == 2 * one["matched"] > 0
    assert two["by_track"]["n"] == 2 * one["by_track"]["n"]
    assert two["identity"]["observations"] == 2 * one["identity"]["observations"]
    assert two["identity"]["agreement"] == pytest.approx(one["identity"]["agreement"])
    assert two["lidar_supported"]["aggregated_median_m"] == pytest.approx(one["lidar_supported"]["aggregated_median_m"])
    c1, c2 = _cell_counts(one["bound_calibration"]), _cell_counts(two["bound_calibration"])
    assert c1 and c2 == {k: (2 * n, 2 * e) for k, (n, e) in c1.items()}

    s1, s2 = evaluate(out, truth), evaluate_pooled([(out, truth), (out, truth)])
    assert s2["matched"] == 2 * s1["matched"] and s2["truth_elements"] == 2 * s1["truth_elements"]
    assert s2["overall"]["median_error_m"] == pytest.approx(s1["overall"]["median_error_m"])
    c1, c2 = _cell_counts(s1["bound_calibration"]), _cell_counts(s2["bound_calibration"])
    assert c1 and c2 == {k: (2 * n, 2 * e) for k, (n, e) in c1.items()}


def test_on_element_sees_every_placed_element_with_its_tracks_estimate(sample_run, sample20, tmp_path):
    # the hook scripts/fit_bound_calibration.py records the uncalibrated bounds with, on a real run
    import shutil

    from te_label.runs.aggregate.records import METHOD_SINGLE
    from te_label.runs.aggregate.run import aggregate_run

    out, _ = sample_run
    copy = tmp_path / "run"
    shutil.copytree(out, copy)
    seen: dict = {}
    aggregate_run(copy, force=True, log=lambda _: None, on_element=lambda f, t, e: seen.setdefault((f, t), e))
    rows = [
        (row["frame_token"], te)
        for p in sorted((copy / "aggregate").glob("*.parquet"))
        for row in pq.read_table(p, columns=["frame_token", "tes"]).to_pylist()
        for te in row["tes"]
    ]
    assert rows and set(seen) == {(f, te["te_id"]) for f, te in rows}
    for f, te in rows:
        e = seen[(f, te["te_id"])]
        assert e.method == te["method"] and e.quality == te["quality"]
        if e.method != METHOD_SINGLE:  # a track seen once keeps its single-frame bound
            assert te["error_bound_90_m"] == pytest.approx(e.error_bound_90_m)
            assert e.error_bound_90_m >= e.bound_floor_m and e.bound_raw_m > 0
    # the tables are those of a run without the hook
    for p in sorted((out / "aggregate").glob("*.parquet")):
        assert pq.read_table(copy / "aggregate" / p.name).to_pylist() == pq.read_table(p).to_pylist()
