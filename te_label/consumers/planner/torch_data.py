"""A torch ``Dataset`` of TE targets per frame, and its collate function.

``TEDataset(source, bev=None, ...)`` reads the shards once (``read_te_arrays``; the filters are
its keyword arguments) and yields per frame a dict:

- ``heatmap``: float32 (C, H, W) BEV targets (see ``te_label.consumers.planner.bev``; grid from ``bev`` or
  the run folder's ``config.json``, else the dataset's preset);
- ``centers_ego_m`` float32 (N, 3), ``class_ids`` int64 (N,), ``scores`` float32 (N,),
  ``in_grid`` bool (N,): the TE list for query-style targets (all TEs that pass the filters,
  inside the grid or not);
- ``topology_sentence`` (str or None) and ``topology_embedding`` (float32 (D,) or None), joined on
  ``frame_token`` from ``RUN/topology/*.parquet`` (columns ``sentence``, ``embedding``) when that
  table exists;
- ``frame_token`` and ``key`` (dataset, log, scene, scene_token, frame_token, timestamp_us).

``collate_tes`` stacks heatmaps to (B, C, H, W) and pads the TE lists to the batch's largest N:
``centers_ego_m`` (B, N, 3) zeros, ``class_ids`` (B, N) -1, ``scores`` (B, N) 0, ``te_mask`` and
``in_grid`` (B, N) bool; ``topology_embedding`` (B, D) zeros where absent with ``topology_mask``
(B,), or None when no frame of the batch has one.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from te_label.consumers.planner.arrays import FrameTEs, read_component, read_te_arrays, run_folder
from te_label.consumers.planner.bev import BevGrid, bev_grid

TOPOLOGY_TABLE = "topology"


class TEDataset(Dataset):
    def __init__(
        self, source: str | Path | Sequence[str | Path], bev: Any = None, *, topology: bool = True, **filters: Any
    ) -> None:
        self.frames: list[FrameTEs] = read_te_arrays(source, **filters)
        run = run_folder(source)
        dataset = self.frames[0].key.dataset if self.frames else None
        if bev is None and run is not None:
            self.grid: BevGrid = bev_grid(run, dataset)
        else:
            self.grid = bev_grid(bev, dataset)
        self.topology: dict[str, dict[str, Any]] = (
            read_component(run, TOPOLOGY_TABLE, ("sentence", "embedding")) if topology and run is not None else {}
        )

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, index: int) -> dict[str, Any]:
        f = self.frames[index]
        t = self.grid.targets(f.centers_ego_m, f.class_ids, f.kinds)
        topo = self.topology.get(f.key.frame_token) or {}
        emb = topo.get("embedding")
        return {
            "heatmap": torch.from_numpy(t.heatmap),
            "centers_ego_m": torch.from_numpy(np.ascontiguousarray(f.centers_ego_m, dtype=np.float32).reshape(-1, 3)),
            "class_ids": torch.from_numpy(np.asarray(f.class_ids, dtype=np.int64)),
            "scores": torch.from_numpy(np.asarray(f.scores, dtype=np.float32)),
            "in_grid": torch.from_numpy(t.drawn.copy()),
            "topology_sentence": topo.get("sentence"),
            "topology_embedding": None if emb is None else torch.as_tensor(np.asarray(emb, dtype=np.float32)),
            "frame_token": f.key.frame_token,
            "key": {
                "dataset": f.key.dataset,
                "log": f.key.log,
                "scene": f.key.scene,
                "scene_token": f.key.scene_token,
                "frame_token": f.key.frame_token,
                "timestamp_us": f.key.timestamp_us,
            },
        }


def collate_tes(batch: Sequence[dict[str, Any]]) -> dict[str, Any]:
    b = len(batch)
    n = max((len(s["class_ids"]) for s in batch), default=0)
    centers = torch.zeros((b, n, 3), dtype=torch.float32)
    classes = torch.full((b, n), -1, dtype=torch.int64)
    scores = torch.zeros((b, n), dtype=torch.float32)
    mask = torch.zeros((b, n), dtype=torch.bool)
    in_grid = torch.zeros((b, n), dtype=torch.bool)
    for k, s in enumerate(batch):
        m = len(s["class_ids"])
        centers[k, :m] = s["centers_ego_m"]
        classes[k, :m] = s["class_ids"]
        scores[k, :m] = s["scores"]
        mask[k, :m] = True
        in_grid[k, :m] = s["in_grid"]
    embs = [s["topology_embedding"] for s in batch]
    present = [e for e in embs if e is not None]
    emb: Optional[torch.Tensor] = None
    emb_mask = torch.tensor([e is not None for e in embs], dtype=torch.bool)
    if present:
        dims = {tuple(e.shape) for e in present}
        if len(dims) != 1:
            raise ValueError(f"topology embeddings of different shapes in one batch: {sorted(dims)}")
        emb = torch.zeros((b, *present[0].shape), dtype=torch.float32)
        for k, e in enumerate(embs):
            if e is not None:
                emb[k] = e
    return {
        "heatmap": torch.stack([s["heatmap"] for s in batch]) if batch else torch.zeros(0),
        "centers_ego_m": centers,
        "class_ids": classes,
        "scores": scores,
        "te_mask": mask,
        "in_grid": in_grid,
        "topology_sentence": [s["topology_sentence"] for s in batch],
        "topology_embedding": emb,
        "topology_mask": emb_mask,
        "frame_token": [s["frame_token"] for s in batch],
        "key": [s["key"] for s in batch],
    }
