"""Shards into per-frame numpy arrays, for training code (no CLI, no torch needed).

``read_te_arrays(source, ...)`` reads a run folder (or its ``shards/`` folder, or a list of shard
files) one shard at a time and returns one :class:`FrameTEs` per frame, in shard order: the frame
key, its status, the requested frame columns, and its traffic elements as arrays (one entry per
TE, after the filters).

TE fields (``te_fields``) come out as:

- ``center_ego_m``, ``center_cam_m``, ``center_lidar_m``: float64 (N, 3); a missing
  ``center_lidar_m`` is NaN;
- ``box``: float64 (N, 4) ``x_min, y_min, x_max, y_max`` in pixels;
- numbers (``class_id``, ``score``, ``depth_m``, ...): int64 / float64 (N,), a null float is NaN;
- strings (``te_id``, ``camera``, ``class_name``, ``depth_source``, ...): object (N,).

``class_id``, ``kind``, ``score``, ``depth_source`` and ``center_ego_m`` are always present (the filters
use them). Centers are in metres in the ego frame of the frame's first camera time: x forward,
y left, z up (nuScenes: rear axle projected to the ground; NAVSIM: rear axle).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Optional, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from te_label.foundation.errors import ConfigError
from te_label.foundation.records import STATUS_OK, FrameKey, te_class, te_class_by_name
from te_label.io.shards.reader import SHARD_DIR, shard_files

KEY_COLUMNS = ("dataset", "log", "scene", "scene_token", "frame_token", "timestamp_us")
BASE_TE_FIELDS = ("class_id", "kind", "score", "depth_source", "center_ego_m")
DEFAULT_TE_FIELDS = ("te_id", "camera", *BASE_TE_FIELDS)
BOX_FIELDS = ("x_min_px", "y_min_px", "x_max_px", "y_max_px")


@dataclass(frozen=True, eq=False)
class FrameTEs:
    """One frame: key, status, extra frame columns, and per-TE arrays (``tes[field]``)."""

    key: FrameKey
    status: str
    tes: Mapping[str, np.ndarray]
    columns: Mapping[str, Any] = field(default_factory=dict)

    @property
    def num_tes(self) -> int:
        return int(len(self.tes["class_id"]))

    @property
    def centers_ego_m(self) -> np.ndarray:
        return self.tes["center_ego_m"]

    @property
    def class_ids(self) -> np.ndarray:
        return self.tes["class_id"]

    @property
    def kinds(self) -> np.ndarray:
        """``traffic_light`` / ``road_sign`` per TE (OpenLane-V2 ``category`` where annotated, else the class's)."""
        return self.tes["kind"]

    @property
    def scores(self) -> np.ndarray:
        return self.tes["score"]

    @property
    def depth_sources(self) -> np.ndarray:
        return self.tes["depth_source"]


def class_id_set(classes: Iterable[int | str] | None) -> Optional[set[int]]:
    """Class ids of ids or names (``[1, "green"]``); None stays None (no filter)."""
    if classes is None:
        return None
    out = set()
    for c in classes:
        try:
            out.add(
                te_class(c).class_id
                if isinstance(c, (int, np.integer)) and not isinstance(c, bool)
                else te_class_by_name(str(c)).class_id
            )
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
    return out


def _field_to_numpy(arr: pa.Array, name: str) -> np.ndarray:
    t = arr.type
    n = len(arr)
    if pa.types.is_fixed_size_list(t):
        size = t.list_size
        if arr.null_count:
            out = np.full((n, size), np.nan)
            valid = ~np.asarray(arr.is_null().to_numpy(zero_copy_only=False), dtype=bool)
            vals = arr.filter(pa.array(valid)).flatten().to_numpy(zero_copy_only=False)
            out[valid] = np.asarray(vals, dtype=np.float64).reshape(-1, size)
            return out
        return np.asarray(arr.flatten().to_numpy(zero_copy_only=False), dtype=np.float64).reshape(n, size)
    if pa.types.is_struct(t):
        names = [t.field(i).name for i in range(t.num_fields)]
        if name == "box" or names == list(BOX_FIELDS):
            return (
                np.column_stack([np.asarray(arr.field(f).to_numpy(zero_copy_only=False), dtype=np.float64) for f in names])
                if n
                else np.zeros((0, len(names)))
            )
        raise ConfigError(f"TE field {name!r} is a struct the reader does not flatten")
    if pa.types.is_floating(t):
        return np.asarray(arr.fill_null(np.nan).to_numpy(zero_copy_only=False), dtype=np.float64)
    if pa.types.is_integer(t):
        if arr.null_count:
            return np.asarray(arr.cast(pa.float64()).fill_null(np.nan).to_numpy(zero_copy_only=False))
        return np.asarray(arr.to_numpy(zero_copy_only=False), dtype=np.int64)
    if pa.types.is_boolean(t):
        return np.asarray(arr.to_numpy(zero_copy_only=False), dtype=bool)
    return np.asarray(arr.to_numpy(zero_copy_only=False), dtype=object)


def _frames_of_table(
    table: pa.Table,
    te_fields: Sequence[str],
    frame_columns: Sequence[str],
    class_ids: Optional[set[int]],
    min_score: Optional[float],
    depth_sources: Optional[set[str]],
    distance_range_m: Optional[tuple[float, float]],
    statuses: Optional[set[str]],
    where: str,
    max_error_bound_m: Optional[float] = None,
    depth_qualities: Optional[set[str]] = None,
) -> list[FrameTEs]:
    tes = table.column("tes").combine_chunks()
    counts = np.asarray(pc.list_value_length(tes).fill_null(0).to_numpy(zero_copy_only=False), dtype=np.int64)
    flat = tes.flatten()
    struct_names = {flat.type.field(i).name for i in range(flat.type.num_fields)}
    missing = [f for f in te_fields if f not in struct_names]
    if missing:
        raise ConfigError(f"{where}: TE field(s) {missing} are not in the shard (fields: {sorted(struct_names)})")
    arrays = {f: _field_to_numpy(flat.field(f), f) for f in te_fields}
    keep = np.ones(len(flat), dtype=bool)
    if class_ids is not None:
        keep &= np.isin(arrays["class_id"], list(class_ids))
    if min_score is not None:
        keep &= arrays["score"] >= float(min_score)
    if depth_sources is not None:
        keep &= np.isin(arrays["depth_source"].astype(str), list(depth_sources))
    if distance_range_m is not None:
        d = np.hypot(arrays["center_ego_m"][:, 0], arrays["center_ego_m"][:, 1]) if len(flat) else np.zeros(0)
        keep &= (d >= distance_range_m[0]) & (d <= distance_range_m[1])
    if max_error_bound_m is not None:  # NaN (no bound stated) never passes
        keep &= arrays["error_bound_90_m"] <= float(max_error_bound_m)
    if depth_qualities is not None:
        keep &= np.isin(arrays["depth_quality"].astype(str), list(depth_qualities))
    starts = np.concatenate([[0], np.cumsum(counts)])
    cols = {c: table.column(c).to_pylist() for c in (*KEY_COLUMNS, "status", *frame_columns)}
    out = []
    for i in range(len(counts)):
        status = cols["status"][i]
        if statuses is not None and status not in statuses:
            continue
        sel = starts[i] + np.flatnonzero(keep[starts[i] : starts[i + 1]])
        key = FrameKey(*(cols[c][i] for c in KEY_COLUMNS))
        out.append(FrameTEs(key, status, {f: a[sel] for f, a in arrays.items()}, {c: cols[c][i] for c in frame_columns}))
    return out


def read_te_arrays(
    source: str | Path | Sequence[str | Path],
    *,
    te_fields: Sequence[str] = DEFAULT_TE_FIELDS,
    frame_columns: Sequence[str] = (),
    classes: Iterable[int | str] | None = None,
    min_score: Optional[float] = None,
    depth_sources: Iterable[str] | None = None,
    distance_range_m: Optional[tuple[float, float]] = None,
    statuses: Iterable[str] | None = (STATUS_OK,),
    max_error_bound_m: Optional[float] = None,
    depth_qualities: Iterable[str] | None = None,
) -> list[FrameTEs]:
    """Per-frame TE arrays of the shards in ``source``, filtered.

    ``classes``: class ids or names to keep; ``min_score``: keep ``score >= min_score``;
    ``depth_sources``: e.g. ``{"lidar"}``; ``distance_range_m``: ``(min, max)`` horizontal distance
    ``hypot(x, y)`` of ``center_ego_m`` from the ego origin. ``statuses``: frames to return (default
    only ``ok``: a ``no_annotation`` frame has no labels, which is not "no TE"; ``None`` returns all).
    ``frame_columns``: extra frame-level columns (e.g. ``world_SE3_ego``, ``cameras``).
    ``max_error_bound_m``: keep elements whose 90% error bound (``error_bound_90_m``, stated by the
    ``robust`` fusion rule) is at most this, e.g. 0.5 for a 0.5 m BEV cell; elements without a bound
    are dropped. ``depth_qualities``: e.g. ``{"lidar"}`` (not ``lidar-ambiguous``, ``mono-fallback``, ``mono``).
    """
    files = shard_files(source)
    if not files:
        raise FileNotFoundError(f"no shards in {source} (expected a run folder with {SHARD_DIR}/*.parquet, or shard files)")
    extra = (["error_bound_90_m"] if max_error_bound_m is not None else []) + (
        ["depth_quality"] if depth_qualities is not None else []
    )
    fields = list(dict.fromkeys([*BASE_TE_FIELDS, *te_fields, *extra]))
    quality_set = set(depth_qualities) if depth_qualities is not None else None
    frame_columns = [c for c in dict.fromkeys(frame_columns) if c not in (*KEY_COLUMNS, "status", "tes")]
    class_set = class_id_set(classes)
    src_set = set(depth_sources) if depth_sources is not None else None
    status_set = set(statuses) if statuses is not None else None
    if distance_range_m is not None:
        lo, hi = (float(x) for x in distance_range_m)
        if not lo <= hi:
            raise ConfigError(f"distance_range_m must be (min, max) with min <= max, got {distance_range_m}")
        distance_range_m = (lo, hi)
    out: list[FrameTEs] = []
    for f in files:
        names = pq.read_schema(f).names
        missing = [c for c in (*KEY_COLUMNS, "status", "tes", *frame_columns) if c not in names]
        if missing:
            raise ConfigError(f"shard {f}: no column(s) {missing} (columns: {names})")
        table = pq.read_table(f, columns=[*KEY_COLUMNS, "status", *frame_columns, "tes"])
        out.extend(
            _frames_of_table(
                table,
                fields,
                frame_columns,
                class_set,
                min_score,
                src_set,
                distance_range_m,
                status_set,
                str(f),
                max_error_bound_m,
                quality_set,
            )
        )
    return out


def run_folder(source: str | Path | Sequence[str | Path]) -> Optional[Path]:
    """The run folder (the one holding ``shards/``) of a source, when it has one."""
    if isinstance(source, (str, Path)):
        p = Path(source)
    else:
        items = list(source)
        if not items:
            return None
        p = Path(items[0])
    if p.is_file():
        p = p.parent
    if p.name == SHARD_DIR:
        p = p.parent
    return p if (p / SHARD_DIR).is_dir() else None


def read_component(run_dir: str | Path, table: str, columns: Sequence[str]) -> dict[str, dict[str, Any]]:
    """Rows of a component table ``RUN/<table>/*.parquet`` keyed by ``frame_token``.

    Tolerant: an absent folder gives ``{}``; columns a file lacks are None in its rows.
    """
    folder = Path(run_dir) / table
    if not folder.is_dir():
        return {}
    out: dict[str, dict[str, Any]] = {}
    for f in sorted(p for p in folder.glob("*.parquet") if not p.name.startswith(".")):
        names = pq.read_schema(f).names
        if "frame_token" not in names:
            continue
        have = [c for c in columns if c in names]
        t = pq.read_table(f, columns=["frame_token", *have]).to_pylist()
        for row in t:
            out[row["frame_token"]] = {c: row.get(c) for c in columns}
    return out
