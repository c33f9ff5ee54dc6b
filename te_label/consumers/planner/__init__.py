"""The planner side: read shards into arrays, BEV heatmap targets, a torch Dataset, and the
consumers behind ``te-label stats / render / report / corrupt``.

Importable without the CLI; torch is imported only when ``TEDataset`` / ``collate_tes`` are used::

    from te_label.consumers.planner import read_te_arrays, bev_grid, TEDataset, collate_tes
    grid = bev_grid("runs/nus")                      # the run's bev section, else the dataset preset
    frames = read_te_arrays("runs/nus", classes=["red", "green"], min_score=0.3, depth_sources={"lidar"})
    heat = grid.heatmap(frames[0].centers_ego_m, frames[0].class_ids)   # (C, H, W), ego x rows, y columns
    loader = torch.utils.data.DataLoader(TEDataset("runs/nus"), batch_size=4, num_workers=2, collate_fn=collate_tes)
"""

from __future__ import annotations

from typing import Any

from te_label.consumers.planner.arrays import FrameTEs, read_component, read_te_arrays, run_folder
from te_label.consumers.planner.bev import (
    GROUPED,
    KIND,
    PER_CLASS,
    BevGrid,
    BevTargets,
    ChannelMap,
    bev_from_section,
    bev_grid,
    channel_map,
    display_view,
)

__all__ = [
    "FrameTEs",
    "read_te_arrays",
    "read_component",
    "run_folder",
    "BevGrid",
    "BevTargets",
    "ChannelMap",
    "PER_CLASS",
    "GROUPED",
    "KIND",
    "bev_grid",
    "bev_from_section",
    "channel_map",
    "display_view",
    "TEDataset",
    "collate_tes",
]


def __getattr__(name: str) -> Any:  # torch only when asked for
    if name in ("TEDataset", "collate_tes"):
        from te_label.consumers.planner import torch_data

        return getattr(torch_data, name)
    raise AttributeError(f"module 'te_label.consumers.planner' has no attribute {name!r}")
