"""Read shards back: files of a run folder, metadata, and frames as records or a table."""

from __future__ import annotations

from pathlib import Path
from typing import Iterator, Sequence

import pyarrow as pa
import pyarrow.parquet as pq

from te_label.foundation.errors import OutputError
from te_label.foundation.records import FrameRecord
from te_label.foundation.records.arrow import from_row
from te_label.io.shards.writer import META_PREFIX

SHARD_DIR = "shards"


def shard_files(paths: str | Path | Sequence[str | Path]) -> list[Path]:
    """Shard files of a run folder (or its shards/ folder), or the given files, sorted."""
    items = [paths] if isinstance(paths, (str, Path)) else list(paths)
    out: list[Path] = []
    for item in items:
        p = Path(item)
        if p.is_dir():
            folder = p / SHARD_DIR if (p / SHARD_DIR).is_dir() else p
            out.extend(sorted(f for f in folder.glob("*.parquet") if not f.name.startswith(".")))
        else:
            out.append(p)
    return out


def run_folder_shards(run_dir: str | Path) -> tuple[Path, list[Path]]:
    """A labelled run folder (given as itself or its shards/ folder) and its shard files, sorted.

    OutputError when it has no frames shards (the post-hoc stages need a labelled run).
    """
    run_dir = Path(run_dir)
    if run_dir.name == SHARD_DIR:
        run_dir = run_dir.parent
    files = shard_files(run_dir / SHARD_DIR) if (run_dir / SHARD_DIR).is_dir() else []
    if not files:
        raise OutputError(f"no frames shards in {run_dir / SHARD_DIR} (label the dataset first: te-label run)")
    return run_dir, files


def read_shard_metadata(path: Path) -> dict[str, str]:
    meta = pq.read_schema(path).metadata or {}
    return {k.decode()[len(META_PREFIX) :]: v.decode() for k, v in meta.items() if k.decode().startswith(META_PREFIX)}


def read_table(paths: str | Path | Sequence[str | Path], columns: Sequence[str] | None = None) -> pa.Table:
    files = shard_files(paths)
    if not files:
        raise FileNotFoundError(f"no shards found in {paths}")
    return pa.concat_tables([pq.read_table(f, columns=columns) for f in files])


def read_frames(paths: str | Path | Sequence[str | Path]) -> Iterator[FrameRecord]:
    """Frame records, one shard in memory at a time."""
    for f in shard_files(paths):
        for row in pq.read_table(f).to_pylist():
            yield from_row(FrameRecord, row)
