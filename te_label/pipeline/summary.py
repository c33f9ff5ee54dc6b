"""Summaries of written shards (used by ``run`` and ``inspect``)."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import pyarrow.parquet as pq

from te_label.foundation.errors import OutputError
from te_label.foundation.records import STATUS_ERROR, TE_CLASSES


@dataclass
class ShardSummary:
    frames: int = 0
    scenes: int = 0
    status: Counter = field(default_factory=Counter)
    frames_with_te: int = 0
    tes: int = 0
    tes_per_class: Counter = field(default_factory=Counter)
    depth_sources: Counter = field(default_factory=Counter)
    errors: list[str] = field(default_factory=list)
    config_hashes: set = field(default_factory=set)
    lidar_status: Counter = field(default_factory=Counter)  # frames by FrameRecord.lidar_status (missing, empty, ok)

    def as_dict(self, max_errors: int = 100) -> dict:
        return {
            "frames": self.frames,
            "scenes": self.scenes,
            "status": dict(self.status),
            "frames_with_te": self.frames_with_te,
            "tes": self.tes,
            "tes_per_class": {c.name: self.tes_per_class.get(c.name, 0) for c in TE_CLASSES},
            "depth_sources": dict(self.depth_sources),
            "errors": self.errors[:max_errors],
            "num_errors": self.status.get(STATUS_ERROR, 0),
            "lidar_status": dict(self.lidar_status),
        }


def summarize_shards(files: Sequence[Path]) -> ShardSummary:
    s = ShardSummary()
    scenes = set()
    for f in files:
        try:
            _summarize_file(s, scenes, f)
        except OSError as exc:
            raise OutputError(f"{f}: {exc}") from None
        except Exception as exc:  # pyarrow's errors on garbled pages name no file
            raise OutputError(f"{f} cannot be read ({type(exc).__name__}: {exc}); rerun te-label run to relabel it") from None
    s.scenes = len(scenes)
    return s


def _summarize_file(s: "ShardSummary", scenes: set, f: Path) -> None:
    """Add one frames shard to ``s`` (``scenes``: the scene tokens seen)."""
    meta = pq.read_schema(f).metadata or {}
    s.config_hashes.add(meta.get(b"te_label.config_hash", b"").decode())
    columns = ["scene_token", "frame_token", "status", "error", "num_tes", "tes"]
    has_lidar_status = "lidar_status" in pq.read_schema(f).names  # shards written before it have none
    t = pq.read_table(f, columns=columns + (["lidar_status"] if has_lidar_status else [])).to_pylist()
    for row in t:
        if row.get("lidar_status"):
            s.lidar_status[row["lidar_status"]] += 1
        s.frames += 1
        scenes.add(row["scene_token"])
        s.status[row["status"]] += 1
        if row["status"] == STATUS_ERROR and row["error"]:
            s.errors.append(row["error"])
        if row["num_tes"]:
            s.frames_with_te += 1
        for te in row["tes"]:
            s.tes += 1
            s.tes_per_class[te["class_name"]] += 1
            s.depth_sources[te["depth_source"]] += 1


def format_summary(s: ShardSummary) -> str:
    lines = [
        f"frames: {s.frames}  scenes: {s.scenes}  status: " + ", ".join(f"{k}={v}" for k, v in sorted(s.status.items())),
        f"frames with >=1 TE: {s.frames_with_te} ({100.0 * s.frames_with_te / max(s.frames, 1):.1f}%)  TEs: {s.tes}",
        "TEs per class: " + ", ".join(f"{c.name}={s.tes_per_class[c.name]}" for c in TE_CLASSES if s.tes_per_class[c.name]),
        "depth sources: " + (", ".join(f"{k}={v}" for k, v in sorted(s.depth_sources.items())) or "-"),
    ]
    flagged = {k: v for k, v in s.lidar_status.items() if k != "ok"}
    if flagged:
        lines.append(
            "LiDAR: " + ", ".join(f"{k}={v}" for k, v in sorted(flagged.items())) + " frame(s) lifted mono-only (lidar_status)"
        )
    if s.errors:
        lines.append(f"errors ({len(s.errors)}):")
        lines.extend(f"  {e}" for e in s.errors[:20])
        if len(s.errors) > 20:
            lines.append(f"  ... and {len(s.errors) - 20} more")
    return "\n".join(lines)
