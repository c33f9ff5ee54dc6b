"""``aggregate_run``: the aggregate table of a finished run folder, streaming, resumable per file.

For every frames shard ``RUN/shards/<name>.parquet`` it writes ``RUN/aggregate/<name>.parquet``
(one row per frame, same order), atomically, with the frames shard's metadata (``config_hash``,
``shard_id``, ``config``) plus ``te_label.aggregate`` (the settings), ``te_label.aggregate_hash``
and ``te_label.source_rows``. A file is skipped when it exists with the same source and settings
(``force`` recomputes all); files of frames shards that are gone are removed.

Streaming: the shards are read in order, one at a time, and the rows of the current scene (the
nuScenes scene; the NAVSIM log) are buffered until the scene ends, so memory is bounded by one
scene plus one shard. Scenes may straddle files: a missing output file is recomputed together
with the neighbouring files its first and last scenes continue into (their rows are read, their
outputs, identical to the written ones, are not rewritten). Frames shards that are not there yet
(a gap in the shard indices, or fewer shards than ``RUN/run.json`` planned, e.g. a ``--shard i/N``
slice or a failed unit) leave the scenes that touch the gap incomplete: files holding such a scene
are deferred (reported, not written) until a later call finds the gap filled.
"""

from __future__ import annotations

import json
import math
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Optional

import pyarrow.parquet as pq

from te_label.foundation.errors import TELabelError
from te_label.io.shards.reader import read_shard_metadata
from te_label.io.shards.writer import TMP_SUFFIX, tmp_is_stale, write_records
from te_label.pipeline.run_folder import RunFolder
from te_label.runs.aggregate.calib import AdapterCalibration
from te_label.runs.aggregate.config import AggregateConfig
from te_label.runs.aggregate.records import AGGREGATE_DIR, AGGREGATE_SCHEMA, AGGREGATE_SCHEMA_VERSION, AggregateFrame
from te_label.runs.aggregate.scene import AggregateStats, ElementHook, aggregate_scene

_KEY_COLUMNS = ["dataset", "log", "scene", "scene_token"]
_SHARD_NAME = re.compile(r"^(?P<dataset>.+)-(?P<index>\d{5,})-(?P<digest>[0-9a-f]+)$")
SUMMARY_FILE = "aggregate.json"


def sequence_key(row: Mapping[str, Any]) -> tuple:
    """The unit of aggregation: the log for NAVSIM (a log is one drive), else the scene."""
    if row["dataset"] == "navsim":
        return (row["dataset"], row["log"])
    return (row["dataset"], row["log"], row["scene"], row["scene_token"])


@dataclass
class _File:
    path: Path
    meta: dict
    rows: int
    first: Optional[tuple]
    last: Optional[tuple]
    index: Optional[int]
    todo: bool = False
    deferred: bool = False
    needed: bool = False


def _output_is_current(path: Path, src: _File, agg_hash: str) -> bool:
    if not path.is_file():
        return False
    try:
        meta = read_shard_metadata(path)
    except Exception:  # unreadable: recompute
        return False
    return (
        meta.get("config_hash") == src.meta.get("config_hash")
        and meta.get("shard_id") == src.meta.get("shard_id")
        and meta.get("aggregate_hash") == agg_hash
        and meta.get("source_rows") == str(src.rows)
    )


def _open_calibration(folder: RunFolder, log: Callable[[str], None]) -> Optional[AdapterCalibration]:
    if not folder.config_values().get("dataroot"):
        log(f"note: {folder.config_path} names no dataroot; rays use the calibration fitted from the shards")
        return None
    try:
        adapter = folder.open_dataset()
    except (TELabelError, OSError) as exc:
        log(f"note: the run's dataset cannot be opened ({exc}); rays use the calibration fitted from the shards")
        return None
    return AdapterCalibration(adapter, log)


def _expected_files(folder: RunFolder, files: list[_File]) -> Optional[int]:
    run = folder.read_summary()
    cfg = folder.config_values()
    planned, per_shard = run.get("frames_planned"), cfg.get("frames_per_shard")
    if isinstance(planned, int) and isinstance(per_shard, int) and per_shard > 0:
        return math.ceil(planned / per_shard)
    indices = [f.index for f in files]
    return None if any(i is None for i in indices) else max(indices) + 1


def _plan(folder: RunFolder, files: list[_File], force: bool, agg_hash: str, out_dir: Path, log: Callable[[str], None]) -> None:
    for f in files:
        f.todo = force or not _output_is_current(out_dir / f.path.name, f, agg_hash)
    incomplete: set[tuple] = set()
    expected = _expected_files(folder, files)
    if expected is not None and all(f.index is not None for f in files):
        by_index = {f.index: f for f in files}
        missing = sorted(set(range(expected)) - set(by_index))
        if missing:
            log(
                f"note: frames shard(s) with index {missing[:5]}{'...' if len(missing) > 5 else ''} are not written yet; "
                "files whose scenes continue into them are deferred"
            )
        for m in missing:
            before, after = by_index.get(m - 1), by_index.get(m + 1)
            if before is not None and before.last is not None:
                incomplete.add(before.last)
            if after is not None and after.first is not None:
                incomplete.add(after.first)
    for f in files:
        if f.first in incomplete or f.last in incomplete:
            f.deferred = True
    # files to read: the todo ones and, transitively, the neighbours their boundary scenes continue into
    for f in files:
        f.needed = f.todo and not f.deferred
    changed = True
    while changed:
        changed = False
        for k in range(len(files) - 1):
            a, b = files[k], files[k + 1]
            shared = a.last is not None and a.last == b.first
            if shared and a.needed != b.needed:
                a.needed = b.needed = True
                changed = True


def _box_center_sigma_rel(files: list[_File]) -> float:
    """The run's ``fusion.box_center_sigma_rel`` (a detector's box-centre error; 0 for annotated boxes)."""
    for f in files:
        try:
            fusion = json.loads(f.meta.get("config", "{}")).get("fusion", {})
        except (ValueError, AttributeError):
            continue
        return float(fusion.get("box_center_sigma_rel", 0.0) or 0.0)
    return 0.0


def _segments(files: list[_File]) -> Iterator[list[tuple[int, _File]]]:
    seg: list[tuple[int, _File]] = []
    for k, f in enumerate(files):
        if f.needed:
            seg.append((k, f))
        elif seg:
            yield seg
            seg = []
    if seg:
        yield seg


def aggregate_run(
    run_dir: Path,
    *,
    force: bool = False,
    log: Callable[[str], None] = print,
    config: Optional[AggregateConfig] = None,
    on_element: Optional[ElementHook] = None,
) -> dict:
    """Write ``RUN/aggregate/`` for a labelled run folder; returns the summary (also in ``RUN/aggregate.json``).

    ``on_element(frame_token, te_id, estimate)``, when given, is called for every element placed, with its
    track's ``Estimate`` (what the table keeps of it is the position, method, quality and calibrated bound;
    ``scripts/fit_bound_calibration.py`` needs the uncalibrated bound and floor too).
    """
    t0 = time.perf_counter()
    folder = RunFolder(run_dir)
    paths = folder.require_shards()
    out_dir = folder.table_dir(AGGREGATE_DIR)
    out_dir.mkdir(parents=True, exist_ok=True)
    for tmp in out_dir.glob(f".*{TMP_SUFFIX}"):
        if tmp_is_stale(tmp):
            tmp.unlink(missing_ok=True)
    names = {p.name for p in paths}
    removed = 0
    for p in out_dir.glob("*.parquet"):
        if p.name not in names:  # its frames shard is gone (relabelled, another selection)
            p.unlink(missing_ok=True)
            removed += 1

    files: list[_File] = []
    for p in paths:
        keys = pq.read_table(p, columns=_KEY_COLUMNS).to_pylist()
        m = _SHARD_NAME.match(p.stem)
        files.append(
            _File(
                p,
                read_shard_metadata(p),
                len(keys),
                sequence_key(keys[0]) if keys else None,
                sequence_key(keys[-1]) if keys else None,
                int(m["index"]) if m else None,
            )
        )
    cfg = config or AggregateConfig(box_bias_sigma_rel=_box_center_sigma_rel(files))
    agg_hash = cfg.config_hash()
    _plan(folder, files, force, agg_hash, out_dir, log)
    stats = AggregateStats()
    written = 0
    if any(f.needed for f in files):
        calibration = _open_calibration(folder, log)
        for seg in _segments(files):
            written += _run_segment(seg, out_dir, cfg, agg_hash, calibration, stats, on_element)
        if calibration is not None and calibration.rejected:
            log(f"note: {calibration.rejected} frame(s) did not match the run's dataset; their rays came from the shard fit")
    skipped = sum(1 for f in files if not f.todo)
    deferred = [f.path.name for f in files if f.todo and f.deferred]
    summary = {
        "folder": str(out_dir),
        "files": len(files),
        "files_written": written,
        "files_skipped": skipped,
        "files_deferred": deferred,
        "files_removed": removed,
        "aggregate_hash": agg_hash,
        "elapsed_s": round(time.perf_counter() - t0, 3),
        **stats.as_dict(),
    }
    folder.write_json(SUMMARY_FILE, summary)
    return summary


def _run_segment(
    seg: list[tuple[int, _File]],
    out_dir: Path,
    cfg: AggregateConfig,
    agg_hash: str,
    calibration: Optional[AdapterCalibration],
    stats: AggregateStats,
    on_element: Optional[ElementHook] = None,
) -> int:
    """Stream the files of one contiguous segment; returns the number of files written."""
    results: dict[int, dict[int, AggregateFrame]] = {k: {} for k, _ in seg}
    files = dict(seg)
    written = 0
    scene_rows: list[tuple[int, int, dict]] = []
    scene_key: Optional[tuple] = None

    def flush_scene() -> None:
        if not scene_rows:
            return
        frames = aggregate_scene([r for _, _, r in scene_rows], cfg, calibration, stats, on_element)
        for (k, i, _), frame in zip(scene_rows, frames):
            results[k][i] = frame
        scene_rows.clear()

    def write_done() -> int:
        n = 0
        for k in list(results):
            f = files[k]
            if len(results[k]) == f.rows and k in done_reading:
                if f.todo and not f.deferred:
                    frames = [results[k][i] for i in range(f.rows)]
                    extra = {
                        "config": f.meta.get("config", "{}"),
                        "aggregate": cfg.hashed(),
                        "aggregate_hash": agg_hash,
                        "source_rows": str(f.rows),
                        "source_file": f.path.name,
                    }
                    write_records(
                        out_dir / f.path.name,
                        frames,
                        AGGREGATE_SCHEMA,
                        f.meta.get("config_hash", ""),
                        f.meta.get("shard_id", f.path.stem),
                        extra,
                        AGGREGATE_SCHEMA_VERSION,
                    )
                    n += 1
                del results[k]
        return n

    done_reading: set[int] = set()
    for k, f in seg:
        rows = pq.read_table(f.path).to_pylist()
        for i, row in enumerate(rows):
            key = sequence_key(row)
            if key != scene_key:
                flush_scene()
                written += write_done()
                scene_key = key
            scene_rows.append((k, i, row))
        done_reading.add(k)
        del rows
    flush_scene()
    written += write_done()
    if results:
        raise RuntimeError(f"internal error: aggregate rows of {[files[k].path.name for k in results]} were not completed")
    return written


__all__ = ["aggregate_run", "sequence_key", "SUMMARY_FILE"]
