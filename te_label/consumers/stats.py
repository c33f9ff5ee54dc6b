"""``te-label inspect`` / ``te-label stats``: what a labelled run folder holds.

The frames shards are counted by ``te_label.pipeline.summary`` (the same summary ``te-label run``
writes into ``run.json``); the topology table, when the run has one, is summarised by
``te_label.runs.topology_summary``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional, Sequence

from te_label.io.shards.reader import shard_files
from te_label.pipeline.summary import ShardSummary, format_summary, summarize_shards
from te_label.runs.topology_summary import TopologySummary, format_topology, summarize_topology, topology_dir

# the names this module has always offered
DatasetStats = ShardSummary
format_stats = format_summary


def compute_stats(source: str | Path | Sequence[str | Path]) -> ShardSummary:
    """The summary of a run folder's (or its shards/ folder's, or the given files') frames shards."""
    files = shard_files(source)
    if not files:
        raise FileNotFoundError(f"no shards in {source}")
    return summarize_shards(files)


def inspect_run(source: str | Path | Sequence[str | Path]) -> tuple[ShardSummary, Optional[TopologySummary]]:
    """The frames summary and, when the run folder has a topology table, its summary."""
    s = compute_stats(source)
    topo = topology_dir(Path(source)) if isinstance(source, (str, Path)) else None
    t = summarize_topology(sorted(topo.glob("*.parquet"))) if topo is not None else None
    return s, t


def inspect_json(s: ShardSummary, t: Optional[TopologySummary]) -> dict[str, Any]:
    return {**s.as_dict(), **({"topology": t.as_dict()} if t is not None else {})}


def format_inspect(s: ShardSummary, t: Optional[TopologySummary]) -> str:
    return format_summary(s) + ("\n\n" + format_topology(t) if t is not None else "")
