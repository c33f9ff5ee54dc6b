"""Monocular depth against projected LiDAR depth on the same pixels (``te-label eval-depth``).

For every frame of the selection and every selected camera, the dense depth backend's map
(``te_label.stages.depth.dense``; read from its cache when one is set) is sampled bilinearly, as
z-depth, at the pixels where the LiDAR points project (culled to the frustum, z in
``(min_depth_m, max_depth_m]``), and compared with the points' z-depth:

- AbsRel = mean(|d - d*| / d*),
- RMSE_log = sqrt(mean((log d - log d*)^2)),
- delta1 = fraction with max(d / d*, d* / d) < 1.25.

Reported per frame (all cameras of the frame together), overall (pooled over all points) and as
the mean of the per-frame values, and optionally split by a frame attribute: a ``FrameKey``
field (``scene``, ``log``, ...) or, for nuScenes, ``night`` (night / day) and ``rain``
(rain / dry) from the scene descriptions. ``align="median"`` scales each frame's prediction by
median(d*) / median(d) first (for relative models; the reported numbers are then scale-free).
A frame that cannot be read is listed under ``errors`` and skipped.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional, Sequence

import numpy as np

from te_label.foundation.errors import ConfigError, FrameError
from te_label.foundation.records import FrameKey
from te_label.io.datasets import open_adapter
from te_label.io.datasets.nuscenes import find_version
from te_label.stages.depth import open_depth_backend
from te_label.stages.lift.project import project_to_camera

ALIGN = ("none", "median")
DESCRIPTION_ATTRIBUTES = {"night": ("night", "day"), "rain": ("rain", "dry")}


@dataclass
class DepthAccumulator:
    """Sums for the pooled metrics."""

    n: int = 0
    abs_rel_sum: float = 0.0
    sq_log_sum: float = 0.0
    delta1_count: int = 0
    frames: list = field(default_factory=list)  # per-frame metric dicts

    def add(self, pred: np.ndarray, gt: np.ndarray) -> None:
        self.n += int(gt.size)
        self.abs_rel_sum += float(np.sum(np.abs(pred - gt) / gt))
        self.sq_log_sum += float(np.sum((np.log(pred) - np.log(gt)) ** 2))
        self.delta1_count += int(np.sum(np.maximum(pred / gt, gt / pred) < 1.25))

    def pooled(self) -> dict:
        if not self.n:
            return {"n_points": 0}
        return {
            "n_points": self.n,
            "abs_rel": self.abs_rel_sum / self.n,
            "rmse_log": float(np.sqrt(self.sq_log_sum / self.n)),
            "delta1": self.delta1_count / self.n,
        }

    def mean_over_frames(self) -> dict:
        rows = [f for f in self.frames if f.get("n_points")]
        if not rows:
            return {"n_frames": 0}
        return {"n_frames": len(rows), **{k: float(np.mean([r[k] for r in rows])) for k in ("abs_rel", "rmse_log", "delta1")}}


def depth_metrics(pred: np.ndarray, gt: np.ndarray) -> dict:
    """AbsRel, RMSE_log and delta1 of predictions against ground truth (positive, same shape)."""
    acc = DepthAccumulator()
    acc.add(np.asarray(pred, dtype=np.float64), np.asarray(gt, dtype=np.float64))
    return acc.pooled()


def scene_descriptions(dataroot: str | Path, version: Optional[str]) -> dict[str, str]:
    """nuScenes scene token -> description (e.g. "Night, rain, ...")."""

    root = Path(dataroot).expanduser().resolve()
    path = root / find_version(root, version) / "scene.json"
    try:
        rows = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ConfigError(f"cannot read scene descriptions from {path}: {exc}") from None
    return {r["token"]: str(r.get("description", "")) for r in rows}


def attribute_getter(name: str, dataset: str, dataroot: str | Path, version: Optional[str]) -> Callable:

    key_fields = {f.name for f in dataclasses.fields(FrameKey)}
    if name in key_fields:
        return lambda key: str(getattr(key, name))
    if name in DESCRIPTION_ATTRIBUTES:
        if dataset != "nuscenes":
            raise ConfigError(f"--split-by {name} reads nuScenes scene descriptions; dataset {dataset} has none")
        desc = scene_descriptions(dataroot, version)
        yes, no = DESCRIPTION_ATTRIBUTES[name]
        return lambda key: yes if name in desc.get(key.scene_token, "").lower() else no
    raise ConfigError(
        f"unknown frame attribute {name!r} for --split-by; known: {sorted(key_fields | set(DESCRIPTION_ATTRIBUTES))}"
    )


def frame_depth_pairs(
    backend, frame, points_lidar: np.ndarray, min_depth_m: float, max_depth_m: float, allow_relative: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """(prediction, LiDAR) z-depths at the LiDAR pixels of every camera of a frame (valid pairs only)."""

    maps = backend.depth_maps(frame, list(frame.cameras))
    preds, gts = [], []
    for view, depth_map in zip(frame.cameras, maps):
        if not depth_map.is_metric and not allow_relative:
            raise ConfigError(f"depth backend {backend.name} gives relative depth; evaluate it with --align median")
        proj = project_to_camera(points_lidar, frame.cam_SE3_lidar(view.name), view.camera, min_depth_m)
        keep = proj.depth_m <= max_depth_m
        gt = proj.depth_m[keep]
        pred = depth_map.sample_z(proj.uv_px[keep], view.camera)
        ok = np.isfinite(pred) & (pred > 0)
        preds.append(pred[ok])
        gts.append(gt[ok])
    return (np.concatenate(preds) if preds else np.zeros(0)), (np.concatenate(gts) if gts else np.zeros(0))


def evaluate_depth(
    dataroot: str | Path,
    backend_name: str,
    backend_options: Optional[dict] = None,
    dataset: str = "nuscenes",
    version: Optional[str] = None,
    cameras: Sequence[str] = ("CAM_FRONT",),
    scenes: Optional[Sequence[str]] = None,
    limit: Optional[int] = None,
    split_by: Optional[str] = None,
    min_depth_m: float = 1.0,
    max_depth_m: float = 80.0,
    align: str = "none",
    backend=None,
    progress: Callable[[int, int], None] = lambda i, n: None,
) -> dict:

    if align not in ALIGN:
        raise ConfigError(f"align must be one of {list(ALIGN)}, got {align!r}")
    if not 0 < min_depth_m < max_depth_m:
        raise ConfigError(f"need 0 < min depth < max depth, got {min_depth_m}, {max_depth_m}")
    if limit is not None and limit < 1:
        raise ConfigError(f"limit must be >= 1, got {limit}")
    adapter = open_adapter(dataset, str(dataroot), version=version, cameras=tuple(cameras), scenes=scenes)
    if backend is None:
        backend = open_depth_backend(backend_name, **(backend_options or {}))
    if not hasattr(backend, "depth_maps"):
        raise ConfigError(
            f"eval-depth needs a dense depth network; backend {backend_name!r} gives no depth map "
            "(use depth-anything, ultralytics-depth or unidepth)"
        )
    getter = attribute_getter(split_by, dataset, dataroot, version) if split_by else None
    keys = adapter.frame_keys()
    if limit is not None:
        keys = keys[:limit]
    overall = DepthAccumulator()
    groups: dict[str, DepthAccumulator] = {}
    errors: list[str] = []
    for n, key in enumerate(keys):
        progress(n, len(keys))
        try:
            frame = adapter.load_frame(key)
            if frame.lidar is None:
                raise FrameError(key.frame_token, "has no LiDAR sweep to evaluate against", stage="eval-depth")
            points = frame.lidar.load()
            pred, gt = frame_depth_pairs(backend, frame, points, min_depth_m, max_depth_m, allow_relative=align == "median")
        except FrameError as exc:
            errors.append(str(exc))
            continue
        scale = None
        if align == "median" and gt.size:
            scale = float(np.median(gt) / np.median(pred))
            pred = pred * scale
        row: dict = {"frame_token": key.frame_token, "scene": key.scene, **depth_metrics(pred, gt)}
        if scale is not None:
            row["scale"] = scale
        if getter is not None:
            row[split_by] = getter(key)
        overall.frames.append(row)
        if gt.size:
            overall.add(pred, gt)
        if getter is not None:
            acc = groups.setdefault(row[split_by], DepthAccumulator())
            acc.frames.append(row)
            if gt.size:
                acc.add(pred, gt)
    progress(len(keys), len(keys))
    report = {
        "backend": backend.name,
        "model": getattr(backend, "source", None),
        "cameras": list(cameras),
        "align": align,
        "depth_range_m": [min_depth_m, max_depth_m],
        "frames": len(keys),
        "frames_evaluated": sum(1 for f in overall.frames if f.get("n_points")),
        "overall": overall.pooled(),
        "mean_over_frames": overall.mean_over_frames(),
        "per_frame": overall.frames,
        "errors": errors,
    }
    if getter is not None:
        report["split_by"] = split_by
        report["by_attribute"] = {
            k: {"overall": a.pooled(), "mean_over_frames": a.mean_over_frames()} for k, a in sorted(groups.items())
        }
    return report


def _metric_row(name: str, s: dict, width: int) -> str:
    if not s.get("n_points"):
        return f"{name:<{width}}{0:>9}"
    return f"{name:<{width}}{s['n_points']:>9}{s['abs_rel']:>9.3f}{s['rmse_log']:>10.3f}{s['delta1']:>8.3f}"


def format_depth_report(report: dict, per_frame: bool = False) -> str:
    width = 36
    lines = [
        f"depth backend {report['backend']} ({report.get('model') or '-'}) against LiDAR, cameras {','.join(report['cameras'])}, "
        f"z in ({report['depth_range_m'][0]:g}, {report['depth_range_m'][1]:g}] m, align {report['align']}: "
        f"{report['frames_evaluated']} of {report['frames']} frame(s)",
        f"{'group':<{width}}{'points':>9}{'AbsRel':>9}{'RMSE_log':>10}{'delta1':>8}",
    ]
    lines.append(_metric_row("all (pooled)", report["overall"], width))
    m = report["mean_over_frames"]
    if m.get("n_frames"):
        lines.append(
            f"{'all (mean of ' + str(m['n_frames']) + ' frames)':<{width}}{'':>9}{m['abs_rel']:>9.3f}{m['rmse_log']:>10.3f}{m['delta1']:>8.3f}"
        )
    for k, g in report.get("by_attribute", {}).items():
        lines.append(_metric_row(f"{report['split_by']}={k}", g["overall"], width))
    if per_frame:
        for f in report["per_frame"]:
            lines.append(_metric_row(f"  {f['frame_token']}", f, width))
    if report["errors"]:
        lines.append(f"errors ({len(report['errors'])}):")
        lines.extend(f"  {e}" for e in report["errors"][:20])
    return "\n".join(lines)
