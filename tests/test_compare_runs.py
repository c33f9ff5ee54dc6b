"""scripts/compare_runs.py: the check that a refactor leaves the labels as they were."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "compare_runs.py"


def _table(depth: float, version: str = "0.1.0", config_hash: str = "abc") -> pa.Table:
    t = pa.table({"frame_token": ["a", "b"], "depth_m": [12.5, depth]})
    return t.replace_schema_metadata({b"te_label.version": version.encode(), b"te_label.config_hash": config_hash.encode()})


def _run(tmp_path: Path, name: str, table: pa.Table) -> Path:
    run = tmp_path / name
    (run / "shards").mkdir(parents=True)
    pq.write_table(table, run / "shards" / "nuscenes-00000-x.parquet")
    return run


def _compare(a: Path, b: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), str(a), str(b)], capture_output=True, text=True, timeout=60)


def test_equal_runs_pass_and_the_software_version_is_ignored(tmp_path):
    a = _run(tmp_path, "a", _table(30.0))
    b = _run(tmp_path, "b", _table(30.0, version="0.2.0"))
    proc = _compare(a, b)
    assert proc.returncode == 0 and "equal: 1 table(s)" in proc.stdout


def test_a_changed_row_a_changed_hash_and_a_missing_table_fail(tmp_path):
    a = _run(tmp_path, "a", _table(30.0))
    proc = _compare(a, _run(tmp_path, "row", _table(30.5)))
    assert proc.returncode == 1 and "1 row(s) differ, first at 1" in proc.stdout
    proc = _compare(a, _run(tmp_path, "hash", _table(30.0, config_hash="def")))
    assert proc.returncode == 1 and "config hash" in proc.stdout
    c = tmp_path / "c"
    shutil.copytree(a, c)
    (c / "aggregate").mkdir()
    pq.write_table(_table(1.0), c / "aggregate" / "x.parquet")
    proc = _compare(a, c)
    assert proc.returncode == 1 and "only in" in proc.stdout and "aggregate/x.parquet" in proc.stdout
