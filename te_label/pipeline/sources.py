"""Open what a run reads: the dataset adapter, the box source and the depth backend."""

from __future__ import annotations

from te_label.datasets import DatasetAdapter, open_adapter
from te_label.depth import DepthBackend, open_depth_backend
from te_label.detect import BoxSource, open_box_source
from te_label.errors import ConfigError
from te_label.pipeline.config import RunConfig


def open_sources(cfg: RunConfig) -> tuple[DatasetAdapter, BoxSource, DepthBackend]:
    selection = {"cameras": cfg.cameras} if cfg.cameras is not None else {}  # else the adapter's front camera
    selection.update({k: v for k, v in (("logs", cfg.logs), ("tokens", cfg.tokens)) if v})  # NAVSIM only (validated)
    adapter = open_adapter(cfg.dataset, cfg.dataroot, version=cfg.version, scenes=cfg.scenes, **selection)
    cameras = tuple(adapter.cameras)
    if cfg.box_source == "detector":
        boxes = open_box_source("detector", cfg.detect.model, cameras=cameras, **{k: v for k, v in vars(cfg.detect).items() if k != "model"})
    elif cfg.box_source == "openlanev2":
        boxes = open_box_source("openlanev2", cfg.openlanev2)
        missing = [c for c in boxes.cameras if c not in cameras]
        if missing:
            raise ConfigError(f"OpenLane-V2 boxes are in {missing}, which is not among the selected cameras {list(cameras)}")
    else:
        boxes = open_box_source("boxes", cfg.boxes, cameras=cameras)
    depth = open_depth_backend(cfg.depth.backend, **{k: v for k, v in vars(cfg.depth).items() if k != "backend"})
    return adapter, boxes, depth
