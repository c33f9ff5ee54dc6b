"""Reliability: the run folder never loses finished labels nor keeps stale ones (issue 19; `make test-reliability`).

Each test replays one case of the probe on the generated sample: a rerun over another selection or
dataroot, changed inputs, a concurrent run, a corrupted or deleted table, a full disk, and bad values
in the dataset; each counts the frames kept, flagged and lost (lost is always 0).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from conftest import TE_LABEL, run_cli, sample_config, shard_tables

from te_label.foundation.errors import OutputError
from te_label.io.shards.reader import shard_files
from te_label.pipeline.folder_guard import LOCK_FILE, RunLock
from te_label.runs.job import run_job

QUIET = {"log": lambda m: None}


def _cfg(sample, out, **over):
    over.setdefault("aggregate", False)
    return sample_config(sample, out, frames_per_shard=3, **over)


def _counts(out: Path, planned: int) -> dict:
    """Frames kept (ok / no annotation), flagged (error rows) and lost (planned, in no row) of a run folder."""
    rows = [r for f in shard_files(out) for r in pq.read_table(f, columns=["frame_token", "status"]).to_pylist()]
    tokens = [r["frame_token"] for r in rows]
    assert len(tokens) == len(set(tokens)), "a frame is in the folder twice"
    flagged = sum(r["status"] == "error" for r in rows)
    return {"kept": len(rows) - flagged, "flagged": flagged, "lost": planned - len(rows)}


@pytest.fixture
def sample(sample20, tmp_path) -> Path:
    dst = tmp_path / "sample"
    shutil.copytree(sample20, dst)
    return dst


def _mtimes(out: Path) -> dict:
    return {f.name: f.stat().st_mtime_ns for f in shard_files(out)}


# -- item 1: a rerun over another selection or dataroot deletes nothing --------------------------
def test_rerun_with_limit_or_other_dataroot_deletes_nothing(sample, tmp_path):
    out = tmp_path / "run"
    run_job(_cfg(sample, out), **QUIET)
    before = shard_tables(out)
    with pytest.raises(OutputError, match="does not plan.*Nothing was deleted.*--prune"):
        run_job(_cfg(sample, out, limit=4), **QUIET)
    assert shard_tables(out).keys() == before.keys()
    other = tmp_path / "copy"
    shutil.copytree(sample, other)
    with pytest.raises(OutputError, match="inputs changed.*dataroot"):
        run_job(_cfg(other, out), **QUIET)
    assert shard_tables(out).keys() == before.keys()
    assert _counts(out, 20) == {"kept": 20, "flagged": 0, "lost": 0}
    # the same command as before still resumes; --prune removes only what the selection leaves out
    assert run_job(_cfg(sample, out), **QUIET).frames_labelled == 0
    run_job(_cfg(sample, out, limit=4, prune=True), **QUIET)
    assert _counts(out, 4) == {"kept": 4, "flagged": 0, "lost": 0}


def test_cli_limit_rerun_is_refused_with_the_reason(sample, tmp_path):
    out = tmp_path / "run"
    args = ["run", "--dataroot", sample / "nuscenes", "--openlanev2", sample / "openlanev2", "--out", out]
    args += ["--frames-per-shard", "3", "--no-progress", "--no-aggregate"]
    run_cli(*args, check=True)
    n = len(shard_files(out))
    proc = run_cli(*args, "--limit", "4")
    assert proc.returncode == 6 and "Nothing was deleted" in proc.stderr and "--prune" in proc.stderr
    assert len(shard_files(out)) == n == 7


# -- item 2: the run's identity covers its inputs; --retry-errors -------------------------------
def test_changed_box_annotations_are_refused_not_kept_stale(sample, tmp_path):
    out = tmp_path / "run"
    run_job(_cfg(sample, out), **QUIET)
    info = sorted((sample / "openlanev2").rglob("info/*.json"))[0]
    doc = json.loads(info.read_text())
    info.write_text(json.dumps(doc) + "\n")  # corrected (rewritten) annotation
    with pytest.raises(OutputError, match="inputs changed.*openlanev2"):
        run_job(_cfg(sample, out), **QUIET)
    assert run_job(_cfg(sample, out, force=True), **QUIET).frames_labelled == 20


def test_config_hash_is_unchanged_by_the_inputs(sample, tmp_path):
    other = tmp_path / "copy"
    shutil.copytree(sample, other)
    assert _cfg(sample, tmp_path / "a").config_hash() == _cfg(other, tmp_path / "b").config_hash()


def test_retry_errors_relabels_only_the_error_frames(sample, tmp_path):
    out = tmp_path / "run"
    images = sorted((sample / "nuscenes" / "samples" / "CAM_FRONT").glob("*.jpg"))
    victim = images[4]
    good = victim.read_bytes()
    victim.write_bytes(good[: len(good) // 3])  # cut to a third
    run_job(_cfg(sample, out), **QUIET)
    assert _counts(out, 20) == {"kept": 19, "flagged": 1, "lost": 0}
    before = shard_tables(out)
    victim.write_bytes(good)  # repaired
    assert run_job(_cfg(sample, out), **QUIET).frames_labelled == 0  # a plain rerun keeps the error row
    summary = run_job(_cfg(sample, out, retry_errors=True), **QUIET)
    assert summary.frames_labelled == 1
    assert _counts(out, 20) == {"kept": 20, "flagged": 0, "lost": 0}
    after = shard_tables(out)
    changed = [n for n in after if not after[n].equals(before[n])]
    assert len(changed) == 1  # only the unit holding the repaired frame was rewritten
    old_rows, new_rows = before[changed[0]].to_pylist(), after[changed[0]].to_pylist()
    assert [r["frame_token"] for r in old_rows] == [r["frame_token"] for r in new_rows]
    assert sum(o != n for o, n in zip(old_rows, new_rows)) == 1


# -- item 3: one run at a time -------------------------------------------------------------------
def test_a_second_run_on_a_locked_folder_is_refused(sample, tmp_path):
    out = tmp_path / "run"
    holder = RunLock(out)
    holder.acquire(False, "x", lambda: None)
    holder.prepared()  # a run past its folder check, labelling
    try:
        with pytest.raises(OutputError, match="in use by another te-label run"):
            run_job(_cfg(sample, out), **QUIET)
        with pytest.raises(OutputError, match="in use"):
            run_job(_cfg(sample, out, fusion={"tolerance_rel": 0.5}, shard="0/2"), **QUIET)
    finally:
        holder.release()
    assert not shard_files(out)
    assert run_job(_cfg(sample, out), **QUIET).frames_labelled == 20


def test_two_concurrent_runs_of_different_configurations(sample, tmp_path):
    out = tmp_path / "run"
    base = ["run", "--dataroot", sample / "nuscenes", "--openlanev2", sample / "openlanev2", "--out", out]
    base += ["--frames-per-shard", "1", "--no-progress", "--no-aggregate"]
    env = dict(os.environ)
    procs = [
        subprocess.Popen(
            [str(TE_LABEL), *map(str, base), *extra], stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, env=env
        )
        for extra in ([], ["--fusion", "lidar-median"])
    ]
    results = [(p.wait(timeout=300), p.stderr.read()) for p in procs]
    codes = sorted(rc for rc, _ in results)
    assert codes[0] == 0 and codes[1] == 6, results  # one labels, the other is refused (in use / other config)
    hashes = {pq.read_schema(f).metadata[b"te_label.config_hash"] for f in shard_files(out)}
    assert len(hashes) == 1
    assert _counts(out, 20) == {"kept": 20, "flagged": 0, "lost": 0}
    assert (out / LOCK_FILE).exists()


# -- items 6 and 11: resume verifies every table it skips ----------------------------------------
def _garble_pages(path: Path) -> None:
    data = bytearray(path.read_bytes())
    footer_len = int.from_bytes(data[-8:-4], "little")
    lo, hi = 4, len(data) - 8 - footer_len
    for i in range(lo + (hi - lo) // 4, lo + 3 * (hi - lo) // 4):
        data[i] ^= 0x5A
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("damage", ["garbled", "truncated", "deleted-side-table", "truncated-side-table"])
def test_resume_relabels_only_the_damaged_unit(sample, tmp_path, damage):
    out = tmp_path / "run"
    cfg = _cfg(sample, out, stages=("lift", "topo"), topo={"encoder": "none"})
    run_job(cfg, **QUIET)
    names = sorted(_mtimes(out))
    victim = names[2]
    side = out / "topology" / victim
    assert side.is_file()
    if damage == "garbled":
        _garble_pages(out / "shards" / victim)
    elif damage == "truncated":
        p = out / "shards" / victim
        p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    elif damage == "deleted-side-table":
        side.unlink()
    else:
        side.write_bytes(side.read_bytes()[:100])
    before = _mtimes(out)
    logs: list[str] = []
    summary = run_job(cfg, log=logs.append)
    assert summary.shards_written == 1 and summary.frames_labelled == 3
    assert any("resume check" in m and victim in m for m in logs), logs
    after = _mtimes(out)
    assert [n for n in names if after[n] != before.get(n)] == [victim]
    assert pq.read_table(side).num_rows == 3
    assert _counts(out, 20) == {"kept": 20, "flagged": 0, "lost": 0}


# -- item 10: a full disk ----------------------------------------------------------------------
def test_disk_full_names_the_path_exits_7_and_leaves_no_temp_file(sample, tmp_path):
    if os.geteuid() != 0:
        pytest.skip("needs root to mount a small tmpfs (a real full disk; a mock would not show the OS's errors)")
    mnt = tmp_path / "small"
    mnt.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=48k", "tmpfs", str(mnt)], capture_output=True).returncode:
        pytest.skip("mount -t tmpfs failed (no CAP_SYS_ADMIN in this container)")
    try:
        out = mnt / "run"
        args = ["run", "--dataroot", sample / "nuscenes", "--openlanev2", sample / "openlanev2", "--out", out]
        proc = run_cli(*args, "--frames-per-shard", "3", "--no-progress", "--no-aggregate")
        assert proc.returncode == 7, proc.stderr
        assert "No space left on device" in proc.stderr and str(out) in proc.stderr
        assert "Traceback" not in proc.stderr
        assert not [p for p in out.rglob("*") if p.name.endswith(".tmp")]
        kept = len(shard_files(out))
        assert all(pq.read_table(f).num_rows == 3 for f in shard_files(out))  # what was written is whole
    finally:
        subprocess.run(["umount", str(mnt)], check=False)
    assert kept < 7
