"""Whole units in forked workers (``--workers 2`` without models): each worker labels and writes its units.

The same shards as one worker, the same retry rule (a transient failure retried, a deterministic one
reported once, naming its frame), and the unit-level exceptions survive the trip back from the
worker (they are pickled). The runs are made in a fresh Python process: a test process in which an
earlier test loaded torch spawns its workers instead of forking them, and then sends frames, not units.
"""

import json
import os
import pickle
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import sample_config, shard_tables

from te_label.io.shards.reader import read_table
from te_label.pipeline.executors import LocalExecutor
from te_label.pipeline.runner import OutputWriteError, UnitFrameError
from te_label.runs.job import run_job


def _cfg(sample, out, **over):
    return sample_config(sample, out, frames_per_shard=4, aggregate=False, **over)


@pytest.fixture(scope="module")
def local1(sample20, tmp_path_factory):
    out = tmp_path_factory.mktemp("u1") / "run"
    run_job(_cfg(sample20, out), log=lambda m: None)
    return out


def test_units_go_to_workers_only_when_there_are_enough(sample20, tmp_path, monkeypatch):
    monkeypatch.delitem(sys.modules, "torch", raising=False)  # as in a fresh `te-label lift` process
    ex = LocalExecutor(_cfg(sample20, tmp_path / "o", workers=2), 2)
    assert ex.writes_units(4) and ex.writes_units(5)
    assert not ex.writes_units(3)  # fewer than two units a worker: frames are spread one by one
    assert not LocalExecutor(_cfg(sample20, tmp_path / "o"), 1).writes_units(10)
    monkeypatch.setitem(sys.modules, "torch", object())  # torch loaded: the pool spawns, units are not sent whole
    assert not ex.writes_units(10)


# run in a fresh interpreter: argv = sample, out, flaky token ("" for none), broken token, flag file, error token
_RUN = r"""
import json, sys
from pathlib import Path
sys.path.insert(0, "tests")
from conftest import sample_config
from te_label.pipeline import labeller as labeller_mod
from te_label.pipeline.executors import LocalExecutor
from te_label.runs.job import run_job

sample, out, flaky, broken, flag = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3], sys.argv[4], Path(sys.argv[5])
flagged = sys.argv[6]
real = labeller_mod.Worker.label
def label(self, key):
    if key.frame_token == flagged:  # reported as a frame error (its row unchanged): the writer logs it
        r = real(self, key)
        r.status, r.error = "error", f"frame {flagged}: injected for the log"
        return r
    if key.frame_token == flaky and not flag.exists():
        flag.touch()  # a file: the worker processes share no memory
        raise OSError("transient read failure")
    if key.frame_token == broken:
        raise RuntimeError("always fails")
    return real(self, key)
labeller_mod.Worker.label = label  # the forked workers inherit it
modes = []
real_units = LocalExecutor.imap_units
def imap_units(self, plans, write_unit):
    modes.append(len(plans))
    return real_units(self, plans, write_unit)
LocalExecutor.imap_units = imap_units
cfg = sample_config(sample, out, frames_per_shard=4, aggregate=False, workers=2, retries=1)
logs = []
try:
    s = run_job(cfg, log=logs.append)
    result = {"ok": True, "shards_written": s.shards_written, "frames": s.frames_labelled}
except Exception as exc:
    result = {"ok": False, "error": f"{type(exc).__name__}: {exc}"}
print(json.dumps({**result, "logs": logs, "unit_calls": modes}))
"""


def _run_fresh(sample, out, tmp_path, flaky="", broken="", flagged=""):
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(Path(__file__).resolve().parents[1]), os.environ.get("PYTHONPATH", "")]),
    }
    proc = subprocess.run(
        [sys.executable, "-c", _RUN, str(sample), str(out), flaky, broken, str(tmp_path / "flaky-failed-once"), flagged],
        capture_output=True,
        text=True,
        env=env,
        cwd=Path(__file__).resolve().parents[1],
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_two_workers_writing_units_give_the_shards_of_one(sample20, tmp_path, local1):
    out = tmp_path / "run"
    flagged = read_table(local1).column("frame_token").to_pylist()[6]
    r = _run_fresh(sample20, out, tmp_path, flagged=flagged)
    assert r["ok"] and r["shards_written"] == 5 and r["frames"] == 20
    assert r["unit_calls"] == [5]  # the five units went to the workers whole
    # what a worker's unit writer logged reaches the caller's log, once
    assert sum(f"error: frame {flagged}: injected for the log" in m for m in r["logs"]) == 1
    a, b = shard_tables(local1), shard_tables(out)
    assert sorted(a) == sorted(b)
    for name in a:
        assert a[name].equals(b[name]) and a[name].schema.metadata == b[name].schema.metadata
    timers = json.loads((out / "run.json").read_text())["timers"]
    assert timers["lift"]["calls"] == 20 and timers["write"]["seconds"] > 0  # the workers' timings came back


def test_failed_unit_in_a_worker_is_retried_then_reported(sample20, tmp_path, local1):
    keys = [r["frame_token"] for r in read_table(local1).to_pylist()]
    flaky, broken = keys[1], keys[9]  # in units 0 and 2
    out = tmp_path / "run"
    r = _run_fresh(sample20, out, tmp_path, flaky, broken)
    assert not r["ok"] and "1 unit(s) failed" in r["error"] and "always fails" in r["error"]
    assert (tmp_path / "flaky-failed-once").exists() and r["unit_calls"] == [5]
    logs = r["logs"]
    assert any("retrying 1 failed unit(s)" in m for m in logs)  # the deterministic failure is not retried
    assert sum("always fails" in m for m in logs) == 1 and any(f"on frame {broken}" in m for m in logs)
    written = shard_tables(out)
    assert len(written) == 4  # every unit but the broken one, the flaky one included
    ref = shard_tables(local1)
    for name, table in written.items():
        assert table.equals(ref[name])


def test_unit_errors_survive_pickling():
    e = pickle.loads(pickle.dumps(UnitFrameError("tok", OSError(5, "Input/output error"))))
    assert e.frame_token == "tok" and isinstance(e.cause, OSError) and "on frame tok" in str(e)
    w = pickle.loads(pickle.dumps(OutputWriteError(Path("/x/a.parquet"), OSError(28, "No space left on device"))))
    assert w.path == Path("/x/a.parquet") and "No space left on device" in str(w)
