"""Counts over written frames shards: the one summary behind ``te-label run``'s totals (``run.json``),
``te-label inspect`` and ``te-label stats``.

Counts over every frame row of the shards: frames and scenes (distinct ``scene_token``), frame
statuses, frames and scenes with at least one TE, TEs per class, the depth-source mix and the
errors. Shares of frames / scenes with a TE are given over the **labelled** frames (status
``ok``; a ``no_annotation`` frame has no labels, which is not "no TE") and over all frames. A
scene counts as labelled when at least one of its frames is; it has a TE when one of its frames has.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq

from te_label.foundation.errors import OutputError
from te_label.foundation.records import STATUS_ERROR, STATUS_OK, TE_CLASSES


@dataclass
class ShardSummary:
    shards: int = 0
    frames: int = 0
    frames_labelled: int = 0
    frames_with_te: int = 0
    scenes: int = 0
    scenes_labelled: int = 0
    scenes_with_te: int = 0
    status: Counter = field(default_factory=Counter)
    tes: int = 0
    tes_per_class: Counter = field(default_factory=Counter)
    depth_sources: Counter = field(default_factory=Counter)
    errors: list[str] = field(default_factory=list)
    datasets: Counter = field(default_factory=Counter)
    config_hashes: set = field(default_factory=set)
    lidar_status: Counter = field(default_factory=Counter)  # frames by FrameRecord.lidar_status (missing, empty, ok)

    def as_dict(self, max_errors: int = 100) -> dict[str, Any]:
        def share(a: int, b: int) -> float | None:
            return round(a / b, 6) if b else None

        return {
            "shards": self.shards,
            "datasets": dict(self.datasets),
            "frames": self.frames,
            "frames_labelled": self.frames_labelled,
            "frames_with_te": self.frames_with_te,
            "share_frames_with_te": share(self.frames_with_te, self.frames_labelled),
            "share_all_frames_with_te": share(self.frames_with_te, self.frames),
            "scenes": self.scenes,
            "scenes_labelled": self.scenes_labelled,
            "scenes_with_te": self.scenes_with_te,
            "share_scenes_with_te": share(self.scenes_with_te, self.scenes_labelled),
            "status": dict(sorted(self.status.items())),
            "tes": self.tes,
            "tes_per_frame_with_te": share(self.tes, self.frames_with_te),
            "tes_per_class": {c.name: self.tes_per_class.get(c.name, 0) for c in TE_CLASSES},
            "depth_sources": dict(sorted(self.depth_sources.items())),
            "depth_source_shares": {k: share(v, self.tes) for k, v in sorted(self.depth_sources.items())},
            "num_errors": self.status.get(STATUS_ERROR, 0),
            "errors": self.errors[:max_errors],
            "lidar_status": dict(self.lidar_status),
        }


def summarize_shards(files: Sequence[Path]) -> ShardSummary:
    """Counts over every frame row of ``files`` (frames shards)."""
    s = ShardSummary(shards=len(files))
    scenes, labelled_scenes, te_scenes = set(), set(), set()
    for f in files:
        try:
            _summarize_file(s, f, scenes, labelled_scenes, te_scenes)
        except OSError as exc:
            raise OutputError(f"{f}: {exc}") from None
        except Exception as exc:  # pyarrow's errors on garbled pages name no file
            raise OutputError(f"{f} cannot be read ({type(exc).__name__}: {exc}); rerun te-label run to relabel it") from None
    s.scenes, s.scenes_labelled, s.scenes_with_te = len(scenes), len(labelled_scenes), len(te_scenes)
    return s


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100.0 * x:.1f}%"


def _summarize_file(s: ShardSummary, f: Path, scenes: set, labelled_scenes: set, te_scenes: set) -> None:
    with pq.ParquetFile(f) as pf:
        schema = pf.schema_arrow
        s.config_hashes.add((schema.metadata or {}).get(b"te_label.config_hash", b"").decode())
        has_lidar_status = "lidar_status" in schema.names  # shards written before it have none
        # of the elements only the two fields counted below (ParquetFile.read takes nested leaf paths): reading all
        # ~25 of them was most of a run's serial tail (0.48 of 0.56 s for 20 shards of 100 frames)
        columns = ["dataset", "scene_token", "status", "error", "num_tes"] + (["lidar_status"] if has_lidar_status else [])
        columns += [f"tes.list.element.{name}" for name in ("class_name", "depth_source")]
        t = pf.read(columns=columns)
    if has_lidar_status:
        for v in t.column("lidar_status").to_pylist():
            if v:
                s.lidar_status[v] += 1
    status = t.column("status").to_pylist()
    scene = t.column("scene_token").to_pylist()
    num = t.column("num_tes").to_pylist()
    for ds in t.column("dataset").to_pylist():
        s.datasets[ds] += 1
    for err, st in zip(t.column("error").to_pylist(), status):
        if st == STATUS_ERROR and err:
            s.errors.append(err)
    for st, sc, n in zip(status, scene, num):
        s.frames += 1
        s.status[st] += 1
        scenes.add(sc)
        if st == STATUS_OK:
            s.frames_labelled += 1
            labelled_scenes.add(sc)
        if n:
            s.frames_with_te += 1
            te_scenes.add(sc)
    flat = pc.list_flatten(t.column("tes"))
    s.tes += len(flat)
    if len(flat):
        for name, count in zip(
            *np.unique(np.asarray(pc.struct_field(flat, "class_name").to_pylist(), dtype=object), return_counts=True)
        ):
            s.tes_per_class[name] += int(count)
        for name, count in zip(
            *np.unique(np.asarray(pc.struct_field(flat, "depth_source").to_pylist(), dtype=object), return_counts=True)
        ):
            s.depth_sources[name] += int(count)


def format_summary(s: ShardSummary) -> str:
    d = s.as_dict()
    rows = [
        ("shards", str(d["shards"])),
        ("frames", f"{d['frames']}  (" + ", ".join(f"{k}={v}" for k, v in d["status"].items()) + ")"),
        (
            "frames with >=1 TE",
            f"{d['frames_with_te']} = {_pct(d['share_frames_with_te'])} of {d['frames_labelled']} labelled, "
            f"{_pct(d['share_all_frames_with_te'])} of all",
        ),
        ("scenes", str(d["scenes"])),
        ("scenes with >=1 TE", f"{d['scenes_with_te']} = {_pct(d['share_scenes_with_te'])} of {d['scenes_labelled']} labelled"),
        (
            "TEs",
            f"{d['tes']}" + (f"  ({d['tes_per_frame_with_te']:.2f} per frame with a TE)" if d["tes_per_frame_with_te"] else ""),
        ),
    ]
    width = max(len(k) for k, _ in rows)
    lines = [f"{k:<{width}}  {v}" for k, v in rows]
    lines.append("")
    lines.append(f"{'class':<14}{'TEs':>8}{'share':>9}")
    for name, n in d["tes_per_class"].items():
        lines.append(f"{name:<14}{n:>8}{_pct(n / s.tes if s.tes else None):>9}")
    lines.append("")
    lines.append(f"{'depth source':<14}{'TEs':>8}{'share':>9}")
    for name, n in d["depth_sources"].items():
        lines.append(f"{name:<14}{n:>8}{_pct(d['depth_source_shares'][name]):>9}")
    flagged = {k: v for k, v in s.lidar_status.items() if k != "ok"}
    if flagged:
        lines.append("")
        lines.append(
            "LiDAR: " + ", ".join(f"{k}={v}" for k, v in sorted(flagged.items())) + " frame(s) lifted mono-only (lidar_status)"
        )
    lines.append("")
    lines.append(f"errors: {d['num_errors']}")
    lines.extend(f"  {e}" for e in s.errors[:20])
    if len(s.errors) > 20:
        lines.append(f"  ... and {len(s.errors) - 20} more (see --json)")
    return "\n".join(lines)
