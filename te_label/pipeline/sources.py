"""Open what a run reads: the dataset adapter, the box source and the depth backend."""

from __future__ import annotations

from typing import Any, Optional, Sequence

from te_label.foundation.errors import ConfigError
from te_label.io.datasets import DatasetAdapter, open_adapter
from te_label.pipeline.config import RunConfig
from te_label.stages.depth import DepthBackend, open_depth_backend
from te_label.stages.detect import BoxSource, open_box_source


def open_dataset(
    dataset: str,
    dataroot: str,
    version: Optional[str] = None,
    cameras: Optional[Sequence[str]] = None,
    scenes: Optional[Sequence[str]] = None,
    logs: Optional[Sequence[str]] = None,
    tokens: Optional[Sequence[str]] = None,
    subset: Optional[str] = None,
    **options: Any,
) -> DatasetAdapter:
    """The one way to open a run's dataset: without cameras the adapter's own front camera; NAVSIM's
    logs/tokens passed only when set (the other adapters do not take them)."""
    selection: dict[str, Any] = {"cameras": tuple(cameras)} if cameras else {}
    selection.update({k: tuple(v) for k, v in (("logs", logs), ("tokens", tokens)) if v})
    if subset:  # OpenLane-V2 only (validated)
        selection["subset"] = subset
    return open_adapter(dataset, dataroot, version=version, scenes=tuple(scenes) if scenes else None, **selection, **options)


# what a run reads, opened: (dataset adapter, box source, depth backend)
Sources = tuple[DatasetAdapter, BoxSource, DepthBackend]


def open_sources(cfg: RunConfig) -> Sources:
    adapter = open_dataset(
        cfg.dataset, cfg.dataroot, cfg.version, cfg.cameras, cfg.scenes, cfg.logs, cfg.tokens, subset=cfg.subset
    )
    cameras = tuple(adapter.cameras)
    if cfg.box_source == "detector":
        boxes = open_box_source(
            "detector", cfg.detect.model, cameras=cameras, **{k: v for k, v in vars(cfg.detect).items() if k != "model"}
        )
    elif cfg.box_source == "openlanev2":
        boxes = open_box_source("openlanev2", cfg.openlanev2)
        missing = [c for c in boxes.cameras if c not in cameras]
        if missing:
            raise ConfigError(f"OpenLane-V2 boxes are in {missing}, which is not among the selected cameras {list(cameras)}")
    else:
        boxes = open_box_source("boxes", cfg.boxes, cameras=cameras)
    depth = open_depth_backend(cfg.depth.backend, **{k: v for k, v in vars(cfg.depth).items() if k != "backend"})
    return adapter, boxes, depth
