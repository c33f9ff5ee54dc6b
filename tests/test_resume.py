"""Resume: an interrupted run loses nothing and duplicates nothing; --force redoes; configs don't mix."""

import os
import signal
import subprocess
import time

import pyarrow.parquet as pq
import pytest
from conftest import TE_LABEL, run_cli, sample_config, shard_tables

from te_label.foundation.errors import OutputError
from te_label.io.shards.reader import shard_files
from te_label.pipeline import runner as runner_mod
from te_label.runs.job import run_job


def _cfg(sample, out, **over):
    return sample_config(sample, out, frames_per_shard=3, **over)


@pytest.fixture(scope="module")
def reference(sample20, tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "run"
    run_job(_cfg(sample20, out), log=lambda m: None)
    return shard_tables(out)


def _assert_same(out, reference):
    got = shard_tables(out)
    assert sorted(got) == sorted(reference)
    for name, table in got.items():
        assert table.equals(reference[name]), name
        assert table.schema.metadata == reference[name].schema.metadata
    tokens = [t for tab in got.values() for t in tab.column("frame_token").to_pylist()]
    assert len(tokens) == len(set(tokens)) == 20


def test_interrupt_inside_a_shard_then_resume(sample20, tmp_path, monkeypatch, reference):
    out = tmp_path / "run"
    real_call = runner_mod.FrameLabeller.label
    calls = {"n": 0}

    def interrupting(self, key):
        calls["n"] += 1
        if calls["n"] == 11:  # Ctrl-C in the middle of the fourth shard
            raise KeyboardInterrupt
        return real_call(self, key)

    monkeypatch.setattr(runner_mod.FrameLabeller, "label", interrupting)
    with pytest.raises(KeyboardInterrupt):
        run_job(_cfg(sample20, out), log=lambda m: None)
    assert len(shard_files(out)) == 3  # three complete shards of 3 frames, nothing partial
    assert not [p for p in (out / "shards").iterdir() if p.name.startswith(".")]
    monkeypatch.setattr(runner_mod.FrameLabeller, "label", real_call)
    summary = run_job(_cfg(sample20, out), log=lambda m: None)
    assert summary.shards_skipped == 3 and summary.frames_labelled == 20 - 9
    _assert_same(out, reference)
    again = run_job(_cfg(sample20, out), log=lambda m: None)
    assert again.frames_labelled == 0 and again.shards_written == 0
    forced = run_job(_cfg(sample20, out, force=True), log=lambda m: None)
    assert forced.frames_labelled == 20
    _assert_same(out, reference)


def test_sigkill_at_different_moments_then_resume(sample20, tmp_path, reference):
    args = [
        "run",
        "--dataroot",
        sample20 / "nuscenes",
        "--openlanev2",
        sample20 / "openlanev2",
        "--frames-per-shard",
        "3",
        "--no-progress",
    ]
    killed_midway = 0
    for attempt, wait_for in enumerate((1, 3, 5)):
        out = tmp_path / f"run{attempt}"
        proc = subprocess.Popen(
            [str(TE_LABEL), *map(str, args), "--out", str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
        )
        deadline = time.time() + 120
        while time.time() < deadline and proc.poll() is None:
            if (out / "shards").is_dir() and len(list((out / "shards").glob("*.parquet"))) >= wait_for:
                break
            time.sleep(0.005)
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            killed_midway += 1
        proc.wait()
        assert all(pq.read_table(f).num_rows for f in shard_files(out)), "every visible shard is complete"
        written_before = len(shard_files(out))
        res = run_cli(*args, "--out", out, check=True)
        assert res.returncode == 0
        if written_before:
            assert f"{written_before} of 7 shard(s) already written" in res.stderr
        _assert_same(out, reference)
    assert killed_midway >= 1, "the runs finished before any kill: the test did not exercise a crash"


def test_other_configuration_is_refused_in_the_same_folder(sample20, tmp_path):
    out = tmp_path / "run"
    run_job(_cfg(sample20, out, limit=4), log=lambda m: None)
    with pytest.raises(OutputError, match="another configuration"):
        run_job(_cfg(sample20, out, limit=4, fusion={"tolerance_rel": 0.5}), log=lambda m: None)
    proc = run_cli(
        "run",
        "--dataroot",
        sample20 / "nuscenes",
        "--openlanev2",
        sample20 / "openlanev2",
        "--out",
        out,
        "--frames-per-shard",
        "5",
        "--limit",
        "4",
        "--no-progress",
    )
    assert proc.returncode == 6 and "--force" in proc.stderr


@pytest.mark.parametrize("workers", [1, 2])
def test_a_run_opens_its_sources_once(sample20, tmp_path, monkeypatch, reference, workers):
    """The sources opened to index the frames label them too (in this process, or forked from it): tables read once,
    models loaded once. Same rows as the reference run; the collector is as it was afterwards."""
    from te_label.pipeline import labeller as labeller_mod

    real_open = runner_mod.open_sources
    opened = []

    def counting(cfg):
        opened.append(cfg.dataroot)
        return real_open(cfg)

    monkeypatch.setattr(runner_mod, "open_sources", counting)
    monkeypatch.setattr(labeller_mod, "open_sources", counting)
    import gc

    frozen_before = gc.get_freeze_count()
    run_job(_cfg(sample20, tmp_path / "run", workers=workers), log=lambda m: None)
    assert len(opened) == 1
    _assert_same(tmp_path / "run", reference)
    assert gc.get_freeze_count() == frozen_before  # the run's gc.freeze() is undone when it ends
