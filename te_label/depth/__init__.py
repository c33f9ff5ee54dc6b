"""Monocular depth backends behind one small interface, chosen by name.

A backend returns one reference depth per box and declares what it is: z-depth or ray
length, metric or relative. The lift stage converts ray lengths to z-depth and refuses
relative depth where metric depth is required.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol, Sequence

from te_label.errors import ConfigError

if TYPE_CHECKING:
    from te_label.records import CameraView, Detection2D, Frame


@dataclass(frozen=True)
class BoxDepth:
    """The reference depth of one box, in metres unless ``is_metric`` is False."""

    depth_m: float
    is_z_depth: bool = True  # False: length of the viewing ray through the box center
    is_metric: bool = True


class DepthBackend(Protocol):
    name: str

    def estimate(self, frame: "Frame", view: "CameraView", detections: Sequence["Detection2D"]) -> list[BoxDepth]:
        """One reference depth per detection (same order)."""


BACKENDS: dict[str, str] = {
    "size-prior": "te_label.depth.size_prior:SizePriorDepth",
}


def open_depth_backend(name: str, **options) -> DepthBackend:
    try:
        target = BACKENDS[name]
    except KeyError:
        raise ConfigError(f"unknown depth backend {name!r}; known: {sorted(BACKENDS)}") from None
    module_name, cls_name = target.split(":")
    return getattr(importlib.import_module(module_name), cls_name)(**options)
