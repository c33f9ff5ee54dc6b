"""Scale: worker processes, --shard slices, retries of failed units, and Ray."""

import os

import pytest
from conftest import run_cli, sample_config, shard_tables

from te_label.io.shards.reader import read_table
from te_label.pipeline import labeller as labeller_mod
from te_label.pipeline.runner import UnitsFailedError
from te_label.runs.job import run_job


def _cfg(sample, out, **over):
    return sample_config(sample, out, frames_per_shard=4, **over)


@pytest.fixture(scope="module")
def local1(sample20, tmp_path_factory):
    out = tmp_path_factory.mktemp("w1") / "run"
    run_job(_cfg(sample20, out), log=lambda m: None)
    return out


def test_two_workers_write_identical_shards(sample20, tmp_path, local1):
    out = tmp_path / "run"
    proc = run_cli(
        "run",
        "--dataroot",
        sample20 / "nuscenes",
        "--openlanev2",
        sample20 / "openlanev2",
        "--out",
        out,
        "--frames-per-shard",
        "4",
        "--workers",
        "2",
        "--no-progress",
        check=True,
        subprocess=True,  # worker processes of the real console script, not forks of pytest
    )
    assert "labelled 20 frame(s)" in proc.stdout
    a, b = shard_tables(local1), shard_tables(out)
    assert sorted(a) == sorted(b)
    for name in a:
        assert a[name].equals(b[name]) and a[name].schema.metadata == b[name].schema.metadata


def test_shard_slices_cover_every_frame_once(sample20, tmp_path, local1):
    out = tmp_path / "run"
    for i in range(3):
        s = run_job(_cfg(sample20, out, shard=f"{i}/3"), log=lambda m: None)
        assert s.shards_written == len(range(i, 5, 3))
        assert (out / f"run.{i}-of-3.json").is_file()
    tokens = read_table(out).column("frame_token").to_pylist()
    ref = read_table(local1).column("frame_token").to_pylist()
    assert sorted(tokens) == sorted(ref) and len(tokens) == len(set(tokens)) == 20
    assert sorted(shard_tables(out)) == sorted(shard_tables(local1))


def test_bad_shard_option(sample20, tmp_path):
    proc = run_cli(
        "run",
        "--dataroot",
        sample20 / "nuscenes",
        "--openlanev2",
        sample20 / "openlanev2",
        "--out",
        tmp_path / "o",
        "--shard",
        "3/3",
    )
    assert proc.returncode == 2 and "0 <= i < N" in proc.stderr


def test_failed_unit_is_retried_then_reported(sample20, tmp_path, monkeypatch, local1):
    keys = [r["frame_token"] for r in read_table(local1).to_pylist()]
    flaky, broken = keys[1], keys[9]  # in shards 0 and 2
    real = labeller_mod.Worker.label
    seen = {"flaky": 0}

    def label(self, key):
        if key.frame_token == flaky and seen["flaky"] == 0:
            seen["flaky"] += 1
            raise OSError("transient read failure")
        if key.frame_token == broken:
            raise RuntimeError("always fails")
        return real(self, key)

    monkeypatch.setattr(labeller_mod.Worker, "label", label)
    out = tmp_path / "run"
    logs = []
    with pytest.raises(UnitsFailedError, match="1 unit\\(s\\) failed.*always fails"):
        run_job(_cfg(sample20, out, retries=1), log=logs.append)
    assert any("retrying 1 failed unit(s)" in m for m in logs)  # the deterministic failure is not retried
    assert sum("always fails" in m for m in logs) == 1
    assert any(f"on frame {broken}" in m for m in logs)  # the unit-level failure names its frame
    written = shard_tables(out)
    assert len(written) == 4  # every unit but the broken one, the flaky one included
    ref = shard_tables(local1)
    for name, table in written.items():
        assert table.equals(ref[name])
    import json

    summary = json.loads((out / "run.json").read_text())
    assert len(summary["failed_units"]) == 1 and "always fails" in summary["failed_units"][0]["failed"]


@pytest.mark.slow  # starts a Ray cluster
def test_ray_executor_matches_local_run(sample20, tmp_path, local1):
    ray = pytest.importorskip("ray", reason="Ray is an optional extra (te-label[ray])")
    os.environ["RAY_USAGE_STATS_ENABLED"] = "0"
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        out = tmp_path / "run"
        s = run_job(_cfg(sample20, out, executor="ray", workers=2), log=lambda m: None)
        assert s.shards_written == 5 and s.frames_labelled == 20
        a, b = shard_tables(local1), shard_tables(out)
        assert sorted(a) == sorted(b)
        for name in a:
            assert a[name].equals(b[name])
        again = run_job(_cfg(sample20, out, executor="ray", workers=2), log=lambda m: None)
        assert again.shards_written == 0 and again.shards_skipped == 5
    finally:
        ray.shutdown()
    assert not ray.is_initialized()
