"""3D center error of lifted traffic elements against a truth table.

Truth: a Parquet table with ``frame_token``, ``te_id``, ``center_ego_m`` (ego frame at camera
time) and ``depth_m`` (camera z), e.g. the built-in sample's ``truth.parquet``. Elements are
matched by (frame_token, te_id).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import pyarrow.parquet as pq

from te_label.shards.reader import shard_files

RANGE_BINS_M = ((0.0, 15.0), (15.0, 30.0), (30.0, 60.0), (60.0, float("inf")))


@dataclass(frozen=True)
class Matched:
    frame_token: str
    te_id: str
    kind: str
    depth_source: str
    error_m: float
    rel_depth_error: float
    range_m: float


def match_truth(shards: str | Path | Sequence[Path], truth_path: str | Path) -> tuple[list[Matched], int, int]:
    """Matched elements, the number of truth elements in labelled frames, and unmatched predictions."""
    truth = pq.read_table(truth_path, columns=["frame_token", "te_id", "center_ego_m", "depth_m"]).to_pylist()
    by_key = {(t["frame_token"], str(t["te_id"])): t for t in truth}
    matched: list[Matched] = []
    labelled_frames: set[str] = set()
    unmatched = 0
    for f in shard_files(shards):
        for row in pq.read_table(f, columns=["frame_token", "status", "tes"]).to_pylist():
            if row["status"] != "ok":
                continue
            labelled_frames.add(row["frame_token"])
            for te in row["tes"]:
                t = by_key.get((row["frame_token"], te["te_id"]))
                if t is None:
                    unmatched += 1
                    continue
                p, q = np.asarray(te["center_ego_m"]), np.asarray(t["center_ego_m"])
                matched.append(
                    Matched(row["frame_token"], te["te_id"], te["kind"], te["depth_source"], float(np.linalg.norm(p - q)),
                            abs(te["depth_m"] - t["depth_m"]) / t["depth_m"], float(np.linalg.norm(q)))
                )
    n_truth = sum(1 for t in truth if t["frame_token"] in labelled_frames)
    return matched, n_truth, unmatched


def _stats(items: list[Matched]) -> dict:
    if not items:
        return {"n": 0}
    err = np.array([m.error_m for m in items])
    rel = np.array([m.rel_depth_error for m in items])
    return {
        "n": len(items),
        "median_error_m": float(np.median(err)),
        "p90_error_m": float(np.percentile(err, 90)),
        "median_rel_depth_error": float(np.median(rel)),
        "p90_rel_depth_error": float(np.percentile(rel, 90)),
    }


def evaluate(shards: str | Path | Sequence[Path], truth_path: str | Path) -> dict:
    matched, n_truth, unmatched = match_truth(shards, truth_path)
    report = {
        "truth_elements": n_truth,
        "matched": len(matched),
        "unmatched_predictions": unmatched,
        "overall": _stats(matched),
        "by_depth_source": {s: _stats([m for m in matched if m.depth_source == s]) for s in sorted({m.depth_source for m in matched})},
        "by_kind": {k: _stats([m for m in matched if m.kind == k]) for k in sorted({m.kind for m in matched})},
        "by_range": {},
    }
    for lo, hi in RANGE_BINS_M:
        name = f"{lo:.0f}-{hi:.0f}m" if hi != float("inf") else f"{lo:.0f}m+"
        report["by_range"][name] = _stats([m for m in matched if lo <= m.range_m < hi])
    return report


def format_report(report: dict) -> str:
    lines = [f"matched {report['matched']} of {report['truth_elements']} truth elements ({report['unmatched_predictions']} predictions unmatched)"]
    header = f"{'group':<22}{'n':>6}{'median m':>11}{'p90 m':>9}{'med rel z':>11}{'p90 rel z':>11}"
    lines.append(header)

    def row(name: str, s: dict) -> str:
        if not s.get("n"):
            return f"{name:<22}{0:>6}"
        return (f"{name:<22}{s['n']:>6}{s['median_error_m']:>11.3f}{s['p90_error_m']:>9.3f}"
                f"{100 * s['median_rel_depth_error']:>10.1f}%{100 * s['p90_rel_depth_error']:>10.1f}%")

    lines.append(row("all", report["overall"]))
    for group in ("by_depth_source", "by_kind", "by_range"):
        for k, s in report[group].items():
            lines.append(row(f"{group[3:]}={k}", s))
    return "\n".join(lines)
