"""Dataset adapters: a small Protocol and an explicit name -> adapter registry (lazy imports).

Each adapter converts its dataset's conventions into the internal form (``te_label.foundation.records``)
before data leaves it: SE3 transforms named by frames, pinhole cameras, LiDAR points in the
sensor frame, timestamps in microseconds.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Protocol

from te_label.foundation.errors import ConfigError

if TYPE_CHECKING:
    from te_label.foundation.records import Frame, FrameKey


class DatasetAdapter(Protocol):
    name: str

    def frame_keys(self) -> list["FrameKey"]:
        """Every frame of the selection, in a stable order (scene, then time)."""

    def load_frame(self, key: "FrameKey") -> "Frame":
        """The typed frame for a key; sensors are not read until asked for."""


# name -> "module:Class"; imported only when asked for.
ADAPTERS: dict[str, str] = {
    "nuscenes": "te_label.io.datasets.nuscenes:NuScenesAdapter",
    "navsim": "te_label.io.datasets.navsim:NavsimAdapter",
    "openlanev2": "te_label.io.datasets.openlanev2:OpenLaneV2Adapter",
    "bench2drive": "te_label.io.datasets.bench2drive:Bench2DriveAdapter",
}


def open_adapter(name: str, dataroot: str, **options) -> DatasetAdapter:
    try:
        target = ADAPTERS[name]
    except KeyError:
        raise ConfigError(f"unknown dataset {name!r}; known: {sorted(ADAPTERS)}") from None
    module_name, cls_name = target.split(":")
    cls = getattr(importlib.import_module(module_name), cls_name)
    return cls(dataroot, **options)
