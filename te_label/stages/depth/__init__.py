"""Monocular depth backends behind one small interface, chosen by name.

A backend returns one reference depth per box and declares what it is: z-depth or ray
length, metric or relative. The lift stage converts ray lengths to z-depth and refuses
relative depth where metric depth is required.

Built in (``BACKENDS``): ``size-prior`` (``z = f * L / l_px``), the dense networks
``depth-anything`` (transformers), ``ultralytics-depth`` (Ultralytics' depth task) and
``unidepth`` (when the ``unidepth`` package imports), and ``none`` (LiDAR only: no reference,
boxes without LiDAR support are reported as unlifted). Dense backends share
``te_label.stages.depth.dense``: one ``DepthMap`` per camera image, sampled per box (the center and the
median over the inner box), optionally cached to disk.

Options come from ``DepthConfig`` (``te_label.pipeline.config``); every backend accepts and
ignores the options that are not its own (``**_``).
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import TYPE_CHECKING, Optional, Protocol, Sequence

from te_label.foundation.errors import ConfigError

if TYPE_CHECKING:
    from te_label.foundation.records import CameraView, Detection2D, Frame


@dataclass(frozen=True)
class BoxDepth:
    """The reference depth of one box, in metres unless ``is_metric`` is False.

    ``depth_m`` is the reference the fusion rule uses. Dense backends also give both samples of
    their map: ``center_depth_m`` at the box center and ``box_depth_m``, the median over the
    inner box (None for backends without a map).
    """

    depth_m: float
    is_z_depth: bool = True  # False: length of the viewing ray through the box center
    is_metric: bool = True
    center_depth_m: Optional[float] = None
    box_depth_m: Optional[float] = None


class DepthBackend(Protocol):
    name: str

    def estimate(self, frame: "Frame", view: "CameraView", detections: Sequence["Detection2D"]) -> list[BoxDepth]:
        """One reference depth per detection (same order)."""


class NoDepth:
    """``none``: no monocular reference (LiDAR only).

    The lifter never calls ``estimate``; a box is lifted only when the fusion rule finds LiDAR
    support, otherwise it is reported in the frame's ``unlifted`` list (never guessed). Use it
    with ``--fusion lidar-median`` or ``lidar-cluster`` (the rules that need no reference).
    """

    name = "none"
    provides_reference = False

    def __init__(self, **_: object) -> None:
        pass

    def estimate(self, frame: "Frame", view: "CameraView", detections: Sequence["Detection2D"]) -> list[BoxDepth]:
        raise ConfigError("depth backend 'none' gives no reference depth; the lift uses LiDAR only")


BACKENDS: dict[str, str] = {
    "size-prior": "te_label.stages.depth.size_prior:SizePriorDepth",
    "depth-anything": "te_label.stages.depth.depth_anything:DepthAnythingDepth",
    "ultralytics-depth": "te_label.stages.depth.ultralytics_depth:UltralyticsDepth",
    "unidepth": "te_label.stages.depth.unidepth:UniDepthDepth",
    "none": "te_label.stages.depth:NoDepth",
}

# backends whose output is a dense map (eval-depth needs one)
DENSE_BACKENDS = ("depth-anything", "ultralytics-depth", "unidepth")


def provides_reference(backend: object) -> bool:
    return bool(getattr(backend, "provides_reference", True))


def depth_backend_class(name: str) -> type:
    """The class of the depth backend registered as ``name`` (``BACKENDS``), imported, not instantiated."""
    try:
        target = BACKENDS[name]
    except KeyError:
        raise ConfigError(f"unknown depth backend {name!r}; known: {sorted(BACKENDS)}") from None
    module_name, cls_name = target.split(":")
    return getattr(importlib.import_module(module_name), cls_name)


def open_depth_backend(name: str, **options) -> DepthBackend:
    return depth_backend_class(name)(**options)
