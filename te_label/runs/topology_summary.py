"""Summaries of written topology tables (``te-label inspect`` and ``te-label topo``)."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Sequence

import pyarrow.parquet as pq

from te_label.pipeline.run_folder import TOPOLOGY_DIR, RunFolder

_COLUMNS = [
    "status",
    "error",
    "source",
    "centerlines",
    "lclc",
    "lcte",
    "ego_lane_id",
    "connected",
    "governing_te_ids",
    "governing_source",
    "association",
    "sentence",
    "encoder",
    "embedding_dim",
]


@dataclass
class TopologySummary:
    files: int = 0
    frames: int = 0
    status: Counter = field(default_factory=Counter)
    sources: Counter = field(default_factory=Counter)
    frames_with_lanes: int = 0
    frames_with_ego_lane: int = 0
    centerlines: int = 0
    lclc_edges: int = 0
    lcte_edges: Counter = field(default_factory=Counter)  # by edge source
    connected: int = 0
    directions: Counter = field(default_factory=Counter)
    frames_with_governing: int = 0
    governing: int = 0
    governing_sources: Counter = field(default_factory=Counter)
    sentences: int = 0
    distinct_sentences: int = 0
    encoders: Counter = field(default_factory=Counter)  # "name (dim)" -> frames
    association_tp: int = 0
    association_fp: int = 0
    association_fn: int = 0
    errors: list[str] = field(default_factory=list)
    examples: list[str] = field(default_factory=list)

    @property
    def association_precision(self) -> Optional[float]:
        n = self.association_tp + self.association_fp
        return self.association_tp / n if n else None

    @property
    def association_recall(self) -> Optional[float]:
        n = self.association_tp + self.association_fn
        return self.association_tp / n if n else None

    def as_dict(self) -> dict:
        return {
            "files": self.files,
            "frames": self.frames,
            "status": dict(self.status),
            "sources": dict(self.sources),
            "frames_with_lanes": self.frames_with_lanes,
            "frames_with_ego_lane": self.frames_with_ego_lane,
            "centerlines": self.centerlines,
            "lclc_edges": self.lclc_edges,
            "lcte_edges": dict(self.lcte_edges),
            "connected": self.connected,
            "directions": dict(self.directions),
            "frames_with_governing": self.frames_with_governing,
            "governing": self.governing,
            "governing_sources": dict(self.governing_sources),
            "sentences": self.sentences,
            "distinct_sentences": self.distinct_sentences,
            "encoders": dict(self.encoders),
            "association": {
                "true_positives": self.association_tp,
                "false_positives": self.association_fp,
                "false_negatives": self.association_fn,
                "precision": self.association_precision,
                "recall": self.association_recall,
            },
            "errors": self.errors[:100],
            "examples": self.examples,
        }


def topology_dir(run_dir: Path) -> Optional[Path]:
    """The topology folder of a run folder (or of its shards/ folder), if there is one."""
    folder = RunFolder(run_dir)
    return folder.table_dir(TOPOLOGY_DIR) if folder.table_files(TOPOLOGY_DIR) else None


def summarize_topology(files: Sequence[Path], max_examples: int = 3) -> TopologySummary:
    s = TopologySummary()
    distinct = set()
    for f in files:
        s.files += 1
        for row in pq.read_table(f, columns=_COLUMNS).to_pylist():
            s.frames += 1
            s.status[row["status"]] += 1
            s.sources[row["source"]] += 1
            if row["error"]:
                s.errors.append(row["error"])
            if row["centerlines"]:
                s.frames_with_lanes += 1
            s.centerlines += len(row["centerlines"])
            s.lclc_edges += len(row["lclc"])
            for e in row["lcte"]:
                s.lcte_edges[e["source"]] += 1
            if row["ego_lane_id"] is not None:
                s.frames_with_ego_lane += 1
            s.connected += len(row["connected"])
            for c in row["connected"]:
                s.directions[c["direction"]] += 1
            if row["governing_te_ids"]:
                s.frames_with_governing += 1
                s.governing += len(row["governing_te_ids"])
                s.governing_sources[row["governing_source"]] += 1
            if row["sentence"]:
                s.sentences += 1
                if (
                    row["sentence"] not in distinct
                    and len(s.examples) < max_examples
                    and row["connected"]
                    and row["governing_te_ids"]
                ):
                    s.examples.append(row["sentence"])
                distinct.add(row["sentence"])
            if row["encoder"]:
                s.encoders[f"{row['encoder']} ({row['embedding_dim']}-d)"] += 1
            a = row["association"]
            if a:
                s.association_tp += a["true_positives"]
                s.association_fp += a["false_positives"]
                s.association_fn += a["false_negatives"]
    s.distinct_sentences = len(distinct)
    return s


def _pct(x: Optional[float]) -> str:
    return "-" if x is None else f"{100 * x:.1f}%"


def format_topology(s: TopologySummary) -> str:
    lines = [
        f"topology: {s.frames} frame(s) in {s.files} file(s)  status: "
        + ", ".join(f"{k}={v}" for k, v in sorted(s.status.items()))
        + "  sources: "
        + ", ".join(f"{k}={v}" for k, v in sorted(s.sources.items())),
        f"  lanes: {s.centerlines} centerline(s) in {s.frames_with_lanes} frame(s), LCLC edges {s.lclc_edges}, LCTE edges "
        + (", ".join(f"{k}={v}" for k, v in sorted(s.lcte_edges.items())) or "0"),
        f"  ego lane in {s.frames_with_ego_lane} frame(s); connected centerlines {s.connected} ("
        + (", ".join(f"{k}={v}" for k, v in sorted(s.directions.items())) or "-")
        + ")",
        f"  governing TEs {s.governing} in {s.frames_with_governing} frame(s) ("
        + (", ".join(f"{k}={v}" for k, v in sorted(s.governing_sources.items())) or "-")
        + ")",
        f"  sentences {s.sentences} ({s.distinct_sentences} distinct); encoder: " + (", ".join(s.encoders) or "none"),
        f"  geometric association vs annotated LCTE: precision {_pct(s.association_precision)}, recall {_pct(s.association_recall)} "
        f"(tp {s.association_tp}, fp {s.association_fp}, fn {s.association_fn})",
    ]
    for e in s.examples:
        lines.append(f"  e.g. {e}")
    if s.errors:
        lines.append(f"  topology messages ({len(s.errors)}):")
        lines.extend(f"    {e}" for e in s.errors[:10])
    return "\n".join(lines)


__all__ = ["TopologySummary", "summarize_topology", "format_topology", "topology_dir", "TOPOLOGY_DIR"]
