"""BEV heatmap targets of traffic elements (CenterNet style), on a grid in the ego frame.

Axes and indexing. The grid lies in the ego frame: x forward (longitudinal), y left (lateral),
metres, origin at the ego origin (nuScenes: the rear axle projected to the ground; NAVSIM: the
rear axle). ``heatmap[c, i, j]`` is channel ``c`` of the cell whose row ``i`` counts along +x from
``longitudinal_range_m[0]`` and whose column ``j`` counts along +y (to the left) from
``lateral_range_m[0]``::

    cell (i, j) covers x in [x_min + i * res, x_min + (i + 1) * res)
                       y in [y_min + j * res, y_min + (j + 1) * res)

so the array has shape ``(C, H, W)`` with ``H = (x_max - x_min) / res`` rows and ``W = (y_max -
y_min) / res`` columns. :func:`display_view` flips it to the picture convention (forward up,
left on the left).

Drawing. A TE whose ego center ``(x, y)`` lies inside the half-open ranges lights its cell with
a 2D Gaussian ``exp(-(di^2 + dj^2) / (2 sigma^2))`` over the cells within ``radius_cells`` of it
(``sigma = (2 r + 1) / 6``, the CenterNet rule), so the center cell holds exactly 1; overlapping
Gaussians of one channel take the maximum. TEs outside the ranges are dropped (nothing is
drawn), as are classes that the channel map leaves out. The z coordinate is ignored.

Channels (``channels``): ``per-class`` (13, one per TE class), ``grouped`` (5: the four light
states ``light_unknown``, ``light_red``, ``light_green``, ``light_yellow``, and ``sign`` for all
nine sign classes), ``kind`` (2: ``traffic_light``, ``road_sign``), or a mapping
``{channel_name: [class ids or names]}``.

Grid configuration comes from the pipeline YAML's ``bev`` section (``lateral_range_m``,
``longitudinal_range_m``, ``resolution_m``, ``radius_cells``, ``channels``), or from a run folder's
``config.json``, or from the dataset's preset: nuScenes lateral [-15, 15] m x longitudinal
[0, 30] m at 0.5 m; NAVSIM [-32, 32] x [0, 32] at 0.25 m (the ranges the planners
trained with these targets use; the Gaussian radius of 2 cells is CenterNet's).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence, Union

import numpy as np

from te_label.foundation.errors import ConfigError, OutputError
from te_label.foundation.records import LIGHT, NUM_CLASSES, SIGN, TE_CLASSES, te_class, te_class_by_name
from te_label.pipeline.config import read_pipeline_yaml
from te_label.pipeline.run_folder import RunFolder


@dataclass(frozen=True)
class ChannelMap:
    """Which heatmap channel each TE class is drawn into (-1: not drawn)."""

    name: str
    channel_names: tuple[str, ...]
    class_to_channel: tuple[int, ...]  # indexed by class id (13 entries)
    # Kind-aware maps: the channel of an element whose kind (OpenLane-V2 ``category``) is not its
    # class's kind, e.g. an ``unknown`` element annotated as a road sign. Empty: by class only.
    kind_to_channel: tuple[tuple[str, int], ...] = ()

    @property
    def num_channels(self) -> int:
        return len(self.channel_names)


PER_CLASS = ChannelMap("per-class", tuple(c.name for c in TE_CLASSES), tuple(range(NUM_CLASSES)))
GROUPED = ChannelMap(
    "grouped",
    ("light_unknown", "light_red", "light_green", "light_yellow", "sign"),
    tuple(c.class_id if c.kind == LIGHT else 4 for c in TE_CLASSES),
    kind_to_channel=((LIGHT, 0), (SIGN, 4)),  # a light of a sign class: light_unknown
)
KIND = ChannelMap(
    "kind",
    ("traffic_light", "road_sign"),
    tuple(0 if c.kind == LIGHT else 1 for c in TE_CLASSES),
    kind_to_channel=((LIGHT, 0), (SIGN, 1)),
)
CHANNEL_PRESETS = {m.name: m for m in (PER_CLASS, GROUPED, KIND)}


def channel_map(spec: Union[str, ChannelMap, Mapping[str, Sequence[Union[int, str]]]]) -> ChannelMap:
    if isinstance(spec, ChannelMap):
        return spec
    if isinstance(spec, str):
        try:
            return CHANNEL_PRESETS[spec]
        except KeyError:
            raise ConfigError(
                f"unknown BEV channels {spec!r} (known: {sorted(CHANNEL_PRESETS)}, or a mapping channel -> classes)"
            ) from None
    if isinstance(spec, Mapping):
        lut = [-1] * NUM_CLASSES
        names = []
        for ch, (name, classes) in enumerate(spec.items()):
            names.append(str(name))
            for c in classes:
                try:
                    cid = (
                        te_class(c).class_id
                        if isinstance(c, int) and not isinstance(c, bool)
                        else te_class_by_name(str(c)).class_id
                    )
                except ValueError as exc:
                    raise ConfigError(f"BEV channel {name!r}: {exc}") from None
                if lut[cid] != -1:
                    raise ConfigError(f"BEV channels: class {TE_CLASSES[cid].name} is in two channels")
                lut[cid] = ch
        if not names:
            raise ConfigError("BEV channels: the mapping names no channel")
        return ChannelMap("custom", tuple(names), tuple(lut))
    raise ConfigError(f"BEV channels must be a preset name or a mapping, got {spec!r}")


@dataclass(frozen=True)
class BevTargets:
    heatmap: np.ndarray  # float32 (C, H, W)
    cells: np.ndarray  # int64 (N, 2): (i, j) of each TE's center cell; -1 where not drawn
    channels: np.ndarray  # int64 (N,): channel of each TE; -1 where not drawn
    drawn: np.ndarray  # bool (N,): inside the grid and in a channel


@dataclass(frozen=True)
class BevGrid:
    lateral_range_m: tuple[float, float] = (-15.0, 15.0)  # y (left positive)
    longitudinal_range_m: tuple[float, float] = (0.0, 30.0)  # x (forward positive)
    resolution_m: float = 0.5
    radius_cells: int = 2
    channels: ChannelMap = field(default=PER_CLASS)

    def __post_init__(self) -> None:
        lat = tuple(float(v) for v in self.lateral_range_m)
        lon = tuple(float(v) for v in self.longitudinal_range_m)
        object.__setattr__(self, "lateral_range_m", lat)
        object.__setattr__(self, "longitudinal_range_m", lon)
        object.__setattr__(self, "channels", channel_map(self.channels))
        res = float(self.resolution_m)
        object.__setattr__(self, "resolution_m", res)
        if len(lat) != 2 or len(lon) != 2 or not (lat[0] < lat[1] and lon[0] < lon[1]):
            raise ConfigError(f"BEV ranges must be (min, max) with min < max, got lateral {lat}, longitudinal {lon}")
        if not (res > 0 and math.isfinite(res)):
            raise ConfigError(f"BEV resolution_m must be > 0, got {self.resolution_m}")
        for name, (lo, hi) in (("lateral", lat), ("longitudinal", lon)):
            n = (hi - lo) / res
            if abs(n - round(n)) > 1e-6:
                raise ConfigError(f"BEV {name} range {lo}..{hi} m is not a whole number of {res} m cells")
        if isinstance(self.radius_cells, bool) or int(self.radius_cells) != self.radius_cells or self.radius_cells < 0:
            raise ConfigError(f"BEV radius_cells must be an integer >= 0, got {self.radius_cells}")
        object.__setattr__(self, "radius_cells", int(self.radius_cells))

    @property
    def shape(self) -> tuple[int, int, int]:
        """(C, H, W): channels, longitudinal cells (rows, +x), lateral cells (columns, +y)."""
        h = int(round((self.longitudinal_range_m[1] - self.longitudinal_range_m[0]) / self.resolution_m))
        w = int(round((self.lateral_range_m[1] - self.lateral_range_m[0]) / self.resolution_m))
        return (self.channels.num_channels, h, w)

    def cells_of(self, centers_ego_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Center cells (N, 2) of ego points (rows i along x, columns j along y) and the inside mask."""
        p = np.asarray(centers_ego_m, dtype=np.float64).reshape(-1, 3)[:, :2] if np.size(centers_ego_m) else np.zeros((0, 2))
        x0, x1 = self.longitudinal_range_m
        y0, y1 = self.lateral_range_m
        inside = (p[:, 0] >= x0) & (p[:, 0] < x1) & (p[:, 1] >= y0) & (p[:, 1] < y1) & np.all(np.isfinite(p), axis=1)
        _, h, w = self.shape
        with np.errstate(invalid="ignore"):
            i = np.floor((p[:, 0] - x0) / self.resolution_m)
            j = np.floor((p[:, 1] - y0) / self.resolution_m)
        i = np.where(inside, np.clip(i, 0, h - 1), -1).astype(np.int64)
        j = np.where(inside, np.clip(j, 0, w - 1), -1).astype(np.int64)
        return np.stack([i, j], axis=1), inside

    def cell_center_m(self, i: int, j: int) -> tuple[float, float]:
        """Ego (x, y) of the center of cell (i, j)."""
        return (
            self.longitudinal_range_m[0] + (i + 0.5) * self.resolution_m,
            self.lateral_range_m[0] + (j + 0.5) * self.resolution_m,
        )

    def gaussian(self) -> np.ndarray:
        r = self.radius_cells
        sigma = (2 * r + 1) / 6.0
        d = np.arange(-r, r + 1, dtype=np.float64)
        g = np.exp(-(d[:, None] ** 2 + d[None, :] ** 2) / (2 * sigma * sigma))
        g[g < np.finfo(np.float64).eps * g.max()] = 0.0
        return g

    def targets(self, centers_ego_m: np.ndarray, class_ids: np.ndarray, kinds: Optional[Sequence[str]] = None) -> BevTargets:
        """Heatmap of TEs at ``centers_ego_m`` (N, 3) of ``class_ids`` (N,).

        ``kinds`` (N,), optional: each element's kind (``traffic_light`` / ``road_sign``, the
        shards' ``kind`` field). With the ``grouped`` and ``kind`` channels, an element whose kind
        is not its class's (an OpenLane-V2 ``unknown`` annotated as a sign) is drawn in its kind's
        channel; ``per-class`` and custom maps go by class only.
        """
        c, h, w = self.shape
        heat = np.zeros((c, h, w), dtype=np.float32)
        cells, inside = self.cells_of(centers_ego_m)
        ids = np.asarray(class_ids, dtype=np.int64).reshape(-1)
        if len(ids) != len(cells):
            raise ValueError(f"{len(cells)} centers but {len(ids)} class ids")
        lut = np.asarray(self.channels.class_to_channel, dtype=np.int64)
        valid_id = (ids >= 0) & (ids < NUM_CLASSES)
        chans = np.where(valid_id, lut[np.clip(ids, 0, NUM_CLASSES - 1)], -1)
        if kinds is not None and self.channels.kind_to_channel:
            kind_arr = np.asarray(kinds, dtype=object).reshape(-1)
            if len(kind_arr) != len(ids):
                raise ValueError(f"{len(ids)} class ids but {len(kind_arr)} kinds")
            class_kind = np.array([TE_CLASSES[int(i)].kind if 0 <= i < NUM_CLASSES else None for i in ids], dtype=object)
            for kind, channel in self.channels.kind_to_channel:
                chans = np.where(valid_id & (kind_arr == kind) & (class_kind != kind), channel, chans)
        drawn = inside & (chans >= 0)
        g = self.gaussian().astype(np.float32)
        r = self.radius_cells
        for k in np.flatnonzero(drawn):
            i, j = cells[k]
            top, bottom = min(i, r), min(h - i, r + 1)
            left, right = min(j, r), min(w - j, r + 1)
            patch = heat[chans[k], i - top : i + bottom, j - left : j + right]
            np.maximum(patch, g[r - top : r + bottom, r - left : r + right], out=patch)
        cells = np.where(drawn[:, None], cells, -1)
        return BevTargets(heat, cells, np.where(drawn, chans, -1), drawn)

    def heatmap(self, centers_ego_m: np.ndarray, class_ids: np.ndarray, kinds: Optional[Sequence[str]] = None) -> np.ndarray:
        return self.targets(centers_ego_m, class_ids, kinds).heatmap

    def as_dict(self) -> dict[str, Any]:
        ch = self.channels
        return {
            "lateral_range_m": list(self.lateral_range_m),
            "longitudinal_range_m": list(self.longitudinal_range_m),
            "resolution_m": self.resolution_m,
            "radius_cells": self.radius_cells,
            "channels": ch.name
            if ch.name in CHANNEL_PRESETS
            else {
                n: [TE_CLASSES[c].name for c in range(NUM_CLASSES) if ch.class_to_channel[c] == i]
                for i, n in enumerate(ch.channel_names)
            },
            "channel_names": list(ch.channel_names),
            "shape": list(self.shape),
        }


def display_view(heatmap: np.ndarray) -> np.ndarray:
    """``(..., H, W)`` grid in picture orientation: forward (+x) up, left (+y) on the left."""
    return np.asarray(heatmap)[..., ::-1, ::-1]


# -- configuration -----------------------------------------------------------------------------

BEV_KEYS = ("lateral_range_m", "longitudinal_range_m", "resolution_m", "radius_cells", "channels")
BEV_PRESETS: dict[str, dict[str, Any]] = {
    "nuscenes": {"lateral_range_m": (-15.0, 15.0), "longitudinal_range_m": (0.0, 30.0), "resolution_m": 0.5},
    "navsim": {"lateral_range_m": (-32.0, 32.0), "longitudinal_range_m": (0.0, 32.0), "resolution_m": 0.25},
}


def bev_from_section(section: Optional[Mapping[str, Any]], dataset: Optional[str] = None, where: str = "bev") -> BevGrid:
    """A grid from a ``bev`` section; keys it leaves out come from the dataset's preset."""
    values: dict[str, Any] = dict(BEV_PRESETS.get(dataset or "nuscenes", BEV_PRESETS["nuscenes"]))
    if section is not None:
        if not isinstance(section, Mapping):
            raise ConfigError(f"{where}: the bev section must be a mapping, got {section!r}")
        unknown = sorted(set(section) - set(BEV_KEYS))
        if unknown:
            raise ConfigError(f"{where}: unknown bev option(s) {unknown}; known: {list(BEV_KEYS)}")
        values.update({k: v for k, v in section.items() if v is not None})
    try:
        return BevGrid(**values)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {exc}") from None


def bev_grid(source: Union[None, str, Path, Mapping[str, Any], BevGrid] = None, dataset: Optional[str] = None) -> BevGrid:
    """The BEV grid of a run folder (its ``config.json``), a pipeline YAML, a ``bev`` mapping, or a preset.

    ``source`` None: the preset of ``dataset`` (default nuScenes). A run folder without a ``bev``
    entry in its config uses its dataset's preset.
    """
    if isinstance(source, BevGrid):
        return source
    if source is None:
        return bev_from_section(None, dataset)
    if isinstance(source, Mapping):
        return bev_from_section(source, dataset)
    p = Path(source)
    if p.is_dir():
        folder = RunFolder(p)
        if not folder.has_config():
            return bev_from_section(None, dataset)
        try:
            cfg = folder.config_values()
        except OutputError as exc:
            raise ConfigError(str(exc)) from None
        return bev_from_section(cfg.get("bev"), dataset or cfg.get("dataset"), str(folder.config_path))
    if p.suffix.lower() in (".yaml", ".yml"):
        data = read_pipeline_yaml(p)
        return bev_from_section(data.get("bev"), dataset or data.get("dataset"), str(p))
    raise ConfigError(f"BEV grid source {source} is neither a run folder nor a pipeline YAML")
